//! CLI tests of `lasa list`, `lasa show` and the benchmark protocol (`lasa bench --protocol`).

use super::common::{TINY_REFERENCE, run, run_failing, run_json};

#[test]
fn lasa_list_json_lists_thirty_shapes_with_their_fields() {
    let value = run_json(&["lasa", "list", "--json"]);
    let shapes = value["shapes"].as_array().expect("shapes array");
    assert_eq!(shapes.len(), 30);
    for shape in shapes {
        assert_eq!(shape["demos"], 7, "{shape}");
        assert_eq!(shape["samples"], 1000, "{shape}");
        let duration = shape["duration_s"].as_f64().unwrap();
        assert!(duration > 0.5 && duration < 30.0, "{shape}");
        assert!(shape["name"].is_string());
    }
    assert!(shapes.iter().any(|s| s["name"] == "Multi_Models_4"));
}

#[test]
fn lasa_list_prints_a_table() {
    let out = run(&["lasa", "list"]);
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.lines().next().unwrap().starts_with("shape"));
    assert_eq!(
        text.lines().count(),
        32,
        "header, rule and 30 rows:\n{text}"
    );
}

#[test]
fn lasa_show_accepts_a_name_or_a_path() {
    let by_name = run_json(&["lasa", "show", "Angle", "--json"]);
    let path = format!("{}/assets/lasa/Angle.mat", env!("CARGO_MANIFEST_DIR"));
    let by_path = run_json(&["lasa", "show", &path, "--json"]);
    assert_eq!(by_name["demos"], by_path["demos"]);
    let demos = by_name["demos"].as_array().unwrap();
    assert_eq!(demos.len(), 7);
    assert_eq!(demos[0]["end_mm"], serde_json::json!([0.0, 0.0]));
    assert!((demos[0]["start_mm"][0].as_f64().unwrap() + 43.7931).abs() < 1e-3);
}

#[test]
fn bad_shapes_fail_with_a_clear_message() {
    let stderr = run_failing(&["lasa", "show", "NoSuchShape"]);
    assert!(
        stderr.contains("unknown LASA shape 'NoSuchShape'"),
        "{stderr}"
    );
    let stderr = run_failing(&["lasa", "show", "/nonexistent/x.mat"]);
    assert!(stderr.contains("/nonexistent/x.mat"), "{stderr}");
    let not_mat = format!("{}/Cargo.toml", env!("CARGO_MANIFEST_DIR"));
    let stderr = run_failing(&["lasa", "show", &not_mat]);
    assert!(
        stderr.contains("Cargo.toml: not a MATLAB 5 MAT-file"),
        "{stderr}"
    );
}

/// The split, metric and grid fields of one `lasa-protocol v1` split.
const PROTOCOL_SPLIT_KEYS: [&str; 9] = [
    "dtw_sum_mm",
    "dtw_per_point_mm",
    "dtw_per_pair_mm",
    "sea_mm2",
    "position_rmse_mm",
    "field_velocity_rmse_mm_s",
    "rollout_velocity_rmse_mm_s",
    "frechet_mm",
    "final_error_mm",
];

/// `lasa bench --protocol v1 --method kmp`.
const KMP_PROTOCOL: [&str; 6] = ["lasa", "bench", "--protocol", "v1", "--method", "kmp"];

/// `lasa bench --protocol v1`: the versioned header, both splits per shape with every
/// metric, the grid counts and the mean row; KMP has no vector field (null), a flow has.
#[test]
fn lasa_bench_protocol_v1_reports_both_splits_in_every_convention() {
    let kmp = run_json(
        &[
            KMP_PROTOCOL.as_slice(),
            &["--shapes", "Angle,Line", "--json"],
        ]
        .concat(),
    );
    let protocol = &kmp["protocol"];
    assert_eq!(protocol["name"], "lasa-protocol");
    assert_eq!(protocol["version"], 1);
    assert_eq!(protocol["train_demos"], serde_json::json!([1, 2, 3, 4]));
    assert_eq!(protocol["test_demos"], serde_json::json!([5, 6, 7]));
    assert_eq!(protocol["units"]["position"], "mm");
    assert_eq!(kmp["method"], "kmp");
    let shapes = kmp["shapes"].as_array().unwrap();
    assert_eq!(shapes.len(), 2);
    for shape in shapes.iter().chain([&kmp["mean"]]) {
        for split in ["train", "test"] {
            let s = shape[split].as_object().unwrap();
            assert_eq!(s.len(), PROTOCOL_SPLIT_KEYS.len(), "{shape}");
            for key in PROTOCOL_SPLIT_KEYS {
                if key == "field_velocity_rmse_mm_s" {
                    assert!(s[key].is_null(), "KMP has no vector field");
                } else {
                    assert!(s[key].as_f64().unwrap().is_finite(), "{key}");
                }
            }
            let per_point = s["dtw_per_point_mm"].as_f64().unwrap();
            let sum = s["dtw_sum_mm"].as_f64().unwrap();
            assert!(
                (per_point * 1000.0 - sum).abs() < 1e-6 * sum,
                "1000 samples a demo"
            );
        }
        let grid = &shape["start_grid"];
        let total = ["converged", "spurious", "moving"]
            .iter()
            .map(|k| grid[k].as_f64().unwrap())
            .sum::<f64>();
        assert_eq!(total, grid["starts"].as_f64().unwrap());
        assert!(shape["train_seconds"].as_f64().unwrap() >= 0.0);
    }
    let held_out_dtw = |v: &serde_json::Value| v["test"]["dtw_per_point_mm"].as_f64().unwrap();
    let mean = (held_out_dtw(&shapes[0]) + held_out_dtw(&shapes[1])) / 2.0;
    assert!((held_out_dtw(&kmp["mean"]) - mean).abs() < 1e-9);

    // A flow (tiny, a few steps) has a vector field; its options are recorded.
    let flow = run_json(&[
        "lasa",
        "bench",
        "--protocol",
        "v1",
        "--shapes",
        "Line",
        "--layers",
        "2",
        "--features",
        "16",
        "--steps",
        "20",
        "--json",
    ]);
    assert_eq!(flow["model_options"]["steps"], 20);
    assert!(flow["model_options"]["lr"].is_null());
    let field = flow["shapes"][0]["test"]["field_velocity_rmse_mm_s"].as_f64();
    assert!(field.is_some_and(|v| v.is_finite() && v > 0.0), "{flow}");

    // So has the public SDS-EF rebuilt (tiny, a few epochs).
    let reference = run_json(
        &[
            [
                "lasa",
                "bench",
                "--protocol",
                "v1",
                "--shapes",
                "Line",
                "--json",
            ]
            .as_slice(),
            &TINY_REFERENCE,
        ]
        .concat(),
    );
    assert_eq!(reference["method"], "sdsef-velocity");
    for split in ["train", "test"] {
        let field = reference["shapes"][0][split]["field_velocity_rmse_mm_s"].as_f64();
        assert!(
            field.is_some_and(|v| v.is_finite() && v > 0.0),
            "{reference}"
        );
        let dtw = reference["shapes"][0][split]["dtw_per_point_mm"].as_f64();
        assert!(dtw.is_some_and(f64::is_finite), "{reference}");
    }

    // The table form names the protocol and both splits.
    let out = run(&[KMP_PROTOCOL.as_slice(), &["--shapes", "Line"]].concat());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.starts_with("lasa-protocol v1") && text.contains("held-out"),
        "{text}"
    );
}

#[test]
fn an_unknown_protocol_version_is_refused() {
    let stderr = run_failing(&["lasa", "bench", "--protocol", "v2", "--shapes", "Line"]);
    assert!(
        stderr.contains("--protocol v2") && stderr.contains("v1"),
        "{stderr}"
    );
}
