//! CLI tests of the motion subcommands (`lasa train`, `lasa bench`), at small sizes.

use super::common::{run, run_failing, run_json};

const METRIC_KEYS: [&str; 7] = [
    "dtw_mm",
    "sea_mm2",
    "vel_rmse_mm_s",
    "final_error_mm",
    "smoothness_cp",
    "converged_fraction",
    "train_seconds",
];

const SMALL: [&str; 6] = ["--layers", "2", "--features", "16", "--steps", "40"];

fn scratch(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("cli-motion-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

#[test]
fn lasa_train_saves_a_model_and_reports_its_metrics() {
    let out = scratch("train");
    let out_s = out.to_str().unwrap();
    let mut args = vec![
        "lasa", "train", "--shape", "Angle", "--out", out_s, "--json",
    ];
    args.extend(SMALL);
    let value = run_json(&args);
    assert_eq!(value["shape"], "Angle");
    assert_eq!(value["method"], "sdsef");
    for key in METRIC_KEYS {
        assert!(value[key].as_f64().unwrap().is_finite(), "{key}: {value}");
    }
    assert_eq!(value["converged_fraction"], 1.0, "{value}");
    assert!(out.join("model.safetensors").is_file());
    let sidecar: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("model.json")).unwrap()).unwrap();
    assert_eq!(sidecar["format_version"], 1);
    assert_eq!(sidecar["flow"]["layers"], 2);
    assert_eq!(sidecar["data"]["name"], "Angle");

    // The table form.
    let mut args = vec!["lasa", "train", "--shape", "Angle", "--out", out_s];
    args.extend(SMALL);
    let text = String::from_utf8(run(&args).stdout).unwrap();
    assert!(text.contains("dtw_mm") && text.contains("Angle"), "{text}");
}

#[test]
fn lasa_bench_json_has_exactly_the_documented_fields() {
    let mut args = vec!["lasa", "bench", "--shapes", "Angle,Line", "--json"];
    args.extend(SMALL);
    let value = run_json(&args);
    assert_eq!(value["method"], "sdsef");
    let shapes = value["shapes"].as_array().unwrap();
    assert_eq!(shapes.len(), 2);
    assert_eq!(shapes[1]["name"], "Line");
    for s in shapes {
        let obj = s.as_object().unwrap();
        assert_eq!(obj.len(), 1 + METRIC_KEYS.len(), "{s}");
        for key in METRIC_KEYS {
            assert!(obj[key].as_f64().unwrap().is_finite(), "{key}");
        }
    }
    let mean = value["mean"].as_object().unwrap();
    assert_eq!(mean.len(), METRIC_KEYS.len());
    let dtw: f64 = shapes
        .iter()
        .map(|s| s["dtw_mm"].as_f64().unwrap())
        .sum::<f64>()
        / 2.0;
    assert!((mean["dtw_mm"].as_f64().unwrap() - dtw).abs() < 1e-9);
}

#[test]
fn lasa_bench_runs_the_velocity_baseline() {
    let value = run_json(&[
        "lasa",
        "bench",
        "--shapes",
        "Line",
        "--method",
        "sdsef-velocity",
        "--layers",
        "2",
        "--features",
        "16",
        "--steps",
        "3",
        "--json",
    ]);
    assert_eq!(value["method"], "sdsef-velocity");
    assert!(value["shapes"][0]["dtw_mm"].as_f64().unwrap().is_finite());
}

#[test]
fn bad_motion_input_is_a_clear_error() {
    let err = run_failing(&["lasa", "bench", "--shapes", "Angle", "--method", "gmr"]);
    assert!(err.contains("unknown method 'gmr'"), "{err}");
    let err = run_failing(&["lasa", "bench", "--shapes", "Angle", "--method", "kmp"]);
    assert!(err.contains("not available"), "{err}");
    let err = run_failing(&["lasa", "train", "--shape", "Angle", "--lr", "NaN"]);
    assert!(err.contains("--lr") && err.contains("finite"), "{err}");
    let err = run_failing(&["lasa", "train", "--shape", "NoSuchShape"]);
    assert!(err.contains("unknown LASA shape"), "{err}");
    let err = run_failing(&["lasa", "train", "--shape", "Angle", "--loss", "l1"]);
    assert!(err.contains("unknown loss"), "{err}");
    let err = run_failing(&["lasa", "train", "--shape", "Angle", "--layers", "0"]);
    assert!(err.contains("layers"), "{err}");
    let err = run_failing(&["lasa", "bench", "--shapes", ","]);
    assert!(err.contains("--shapes"), "{err}");
    let err = run_failing(&["lasa", "bench", "--shapes", "Angle,Nope", "--steps", "1"]);
    assert!(err.contains("Nope"), "{err}");
}
