//! CLI tests of the motion subcommands (`lasa train|reproduce|bench|figures`), at small
//! sizes (few layers, features and steps) so they stay cheap in CI.

use super::common::{TINY_REFERENCE, run, run_failing, run_json};

const METRIC_KEYS: [&str; 16] = [
    "dtw_mm",
    "sea_mm2",
    "vel_rmse_mm_s",
    "final_error_mm",
    "smoothness_cp",
    "converged_fraction",
    "train_seconds",
    "demo_smoothness_cp",
    "peak_speed_ratio",
    "max_turn_deg",
    "demo_max_turn_deg",
    "path_length_ratio",
    "cp_ratio_lowest",
    "cp_ratio_highest",
    "nearest_demo_cp_ratio_lowest",
    "nearest_demo_cp_ratio_highest",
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
    // The default finite-time law stores its latent offset.
    assert!(
        sidecar["latent_offset"].as_f64().unwrap() > 0.0,
        "{sidecar}"
    );

    // Training into the same directory again needs --force.
    let mut args = vec!["lasa", "train", "--shape", "Angle", "--out", out_s];
    args.extend(SMALL);
    let err = run_failing(&args);
    assert!(
        err.contains("model.json") && err.contains("--force"),
        "{err}"
    );
    // The table form.
    args.push("--force");
    let text = String::from_utf8(run(&args).stdout).unwrap();
    assert!(text.contains("dtw_mm") && text.contains("Angle"), "{text}");
    // Two draws, each kept at its best window: the sidecar says which draw was kept, and
    // its features' seed is that draw's.
    args.extend(["--draws", "2", "--keep-best", "--seed", "4"]);
    run(&args);
    let sidecar: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("model.json")).unwrap()).unwrap();
    let draws = &sidecar["training"]["draws"];
    assert_eq!(draws["count"], 2, "{sidecar}");
    let kept = draws["kept"].as_u64().unwrap();
    assert_eq!(sidecar["flow"]["seed"], 4 + kept, "{sidecar}");
    assert_eq!(
        sidecar["training"]["config"]["keep_best"], true,
        "{sidecar}"
    );
    assert_eq!(draws["tail_losses"].as_array().unwrap().len(), 2);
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
    let value = run_json(
        &[
            ["lasa", "bench", "--shapes", "Line", "--json"].as_slice(),
            &TINY_REFERENCE,
        ]
        .concat(),
    );
    assert_eq!(value["method"], "sdsef-velocity");
    assert!(value["shapes"][0]["dtw_mm"].as_f64().unwrap().is_finite());
}

#[test]
fn bad_motion_input_is_a_clear_error() {
    let err = run_failing(&["lasa", "bench", "--shapes", "Angle", "--method", "gmr"]);
    assert!(err.contains("unknown method 'gmr'"), "{err}");
    let err = run_failing(&["lasa", "train", "--shape", "Angle", "--method", "kmp"]);
    assert!(err.contains("KMP"), "{err}");
    // The public SDS-EF rebuilt saves no motion model: bench only, said before any work.
    for verb in [
        ["lasa", "train", "--shape"],
        ["lasa", "reproduce", "--shape"],
    ] {
        let err =
            run_failing(&[verb.as_slice(), &["Angle", "--method", "sdsef-velocity"]].concat());
        assert!(
            err.contains("sdsef-velocity") && err.contains("lasa bench"),
            "{err}"
        );
    }
    let err = run_failing(&["lasa", "train", "--shape", "Angle", "--lr-schedule", "step"]);
    assert!(
        err.contains("--lr-schedule") && err.contains("cosine"),
        "{err}"
    );
    let err = run_failing(&["lasa", "train", "--shape", "Angle", "--lr", "NaN"]);
    assert!(err.contains("--lr") && err.contains("finite"), "{err}");
    let err = run_failing(&["lasa", "train", "--shape", "NoSuchShape"]);
    assert!(err.contains("unknown LASA shape"), "{err}");
    let err = run_failing(&["lasa", "train", "--shape", "Angle", "--loss", "l1"]);
    assert!(err.contains("unknown loss"), "{err}");
    let err = run_failing(&["lasa", "train", "--shape", "Angle", "--layers", "0"]);
    assert!(err.contains("layers"), "{err}");
    let err = run_failing(&[
        "lasa",
        "train",
        "--shape",
        "Angle",
        "--latent-law",
        "linear",
    ]);
    assert!(err.contains("--latent-law linear"), "{err}");
    let err = run_failing(&[
        "lasa",
        "train",
        "--shape",
        "Angle",
        "--arrival-fraction",
        "1.5",
    ]);
    assert!(err.contains("arrival_fraction"), "{err}");
    // The path loss's options are checked at the boundary, naming the field.
    for (option, field) in [
        (["--path-warmup", "1.5"], "path_warmup"),
        (["--path-step-share", "-0.1"], "path_step_share"),
        (["--clock-weight", "-1"], "clock_weight"),
        (["--path-velocity-weight", "inf"], "--path-velocity-weight"),
        (["--weight-decay", "-0.5"], "weight_decay"),
        (["--weight-decay", "NaN"], "--weight-decay"),
        (["--gate-length-scale", "0"], "gate_length_scale"),
        (["--gate-length-scale", "inf"], "--gate-length-scale"),
        (["--draws", "0"], "draws"),
        (["--draws", "17"], "draws"),
    ] {
        let err =
            run_failing(&[["lasa", "train", "--shape", "Angle"].as_slice(), &option].concat());
        assert!(err.contains(field), "{err}");
    }
    // Options of sdsef only are refused for the reference, naming them.
    for option in [
        ["--latent-law", "exponential"],
        ["--lr-schedule", "cosine"],
        ["--clock-weight", "2"],
        ["--path-warmup", "0.5"],
        ["--weight-decay", "0.1"],
        ["--gate-length-scale", "0.3"],
        ["--draws", "2"],
    ] {
        let bench = [
            "lasa",
            "bench",
            "--shapes",
            "Angle",
            "--method",
            "sdsef-velocity",
        ];
        let err = run_failing(&[bench.as_slice(), &option].concat());
        assert!(err.contains(option[0]), "{err}");
    }
    let err = run_failing(&["lasa", "bench", "--shapes", ","]);
    assert!(err.contains("--shapes"), "{err}");
    let err = run_failing(&["lasa", "bench", "--shapes", "Angle,Nope", "--steps", "1"]);
    assert!(err.contains("Nope"), "{err}");
}

/// The table ends with the c_p bound's three counts. From the data alone: Snake's demos,
/// each taken as the reproduction of the demo starting nearest to it, keep 0.916-1.092 of
/// its c_p (within 10 %), Line's 0.766-1.306 (not).
#[test]
fn lasa_bench_counts_the_cp_bound_in_each_reading() {
    let out = run(&["lasa", "bench", "--shapes", "Snake,Line", "--method", "kmp"]);
    assert!(out.status.success(), "{out:?}");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("nearest demo cp/demo"), "{stdout}");
    assert!(stdout.contains("0.916-1.092"), "{stdout}");
    let summary = stdout.lines().last().unwrap();
    assert!(
        summary.starts_with("c_p within 10 % of the demos' on "),
        "{summary}"
    );
    assert!(
        summary.ends_with("the nearest other demo, as a reproduction of each demo, on 1 of 2"),
        "{summary}"
    );
}

#[test]
fn lasa_bench_runs_kmp() {
    let value = run_json(&[
        "lasa", "bench", "--shapes", "Line", "--method", "kmp", "--json",
    ]);
    assert_eq!(value["method"], "kmp");
    let row = &value["shapes"][0];
    for key in METRIC_KEYS {
        assert!(row[key].as_f64().unwrap().is_finite(), "{key}: {row}");
    }
}

/// Trains a tiny model on Angle and returns its directory.
fn tiny_model(name: &str) -> std::path::PathBuf {
    let out = scratch(name);
    let mut args = vec![
        "lasa",
        "train",
        "--shape",
        "Angle",
        "--out",
        out.to_str().unwrap(),
        "--json",
    ];
    args.extend(SMALL);
    run_json(&args);
    out
}

#[test]
fn lasa_reproduce_reports_points_via_points_and_clearances() {
    let model = tiny_model("reproduce");
    let model_s = model.to_str().unwrap();
    // Angle starts near (-43.8, 8.5) and ends at the origin.
    let value = run_json(&[
        "lasa",
        "reproduce",
        "--model",
        model_s,
        "--start",
        "-40,10",
        "--start=-30,-5",
        "--via",
        "-20,5",
        "--via",
        "-45,30",
        "--obstacle",
        "-10,2,3",
        "--json",
    ]);
    let trajectories = value["trajectories"].as_array().unwrap();
    assert_eq!(trajectories.len(), 2);
    let t = &trajectories[0];
    assert_eq!(t["start"], serde_json::json!([-40.0, 10.0]));
    // Sampled like the demos (1000 samples) and on until within 0.5 mm of the goal, at
    // most 4 x as many.
    let points = t["points"].as_array().unwrap().len();
    assert!((1000..=4000).contains(&points), "{points} samples");
    let final_error = t["final_error_mm"].as_f64().unwrap();
    assert!(
        final_error <= 0.5 || points == 4000,
        "{final_error} mm after {points}"
    );
    assert_eq!(t["points"][0].as_array().unwrap().len(), 2);
    let pass = t["via_pass_mm"].as_array().unwrap();
    assert_eq!(pass.len(), 2);
    let unreachable: Vec<u64> = t["via_unreachable"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect();
    for (i, d) in pass.iter().enumerate() {
        if !unreachable.contains(&(i as u64)) {
            assert!(d.as_f64().unwrap() < 1.0, "via {i} passed at {d}");
        }
    }
    // (-45, 30) lies farther from the goal than the start: unreachable for this start.
    assert!(unreachable.contains(&1), "{t}");
    let clearance = t["min_clearance_mm"].as_f64().unwrap();
    assert!(clearance >= 0.0, "enters the obstacle: {clearance}");

    // The default starts are the demonstrations', and the text form is a table.
    let value = run_json(&["lasa", "reproduce", "--model", model_s, "--json"]);
    assert_eq!(value["trajectories"].as_array().unwrap().len(), 7);
    assert!(value["trajectories"][0]["min_clearance_mm"].is_null());
    let text = String::from_utf8(run(&["lasa", "reproduce", "--model", model_s]).stdout).unwrap();
    assert!(text.contains("final_error_mm"), "{text}");

    // --shape trains first.
    let mut args = vec![
        "lasa",
        "reproduce",
        "--shape",
        "Line",
        "--start",
        "30,40",
        "--json",
    ];
    args.extend(SMALL);
    let value = run_json(&args);
    assert!(value["train_seconds"].as_f64().unwrap() > 0.0);
    assert_eq!(value["trajectories"].as_array().unwrap().len(), 1);
}

#[test]
fn bad_reproduce_input_is_a_clear_error() {
    let model = tiny_model("reproduce-bad");
    let m = model.to_str().unwrap();
    let err = run_failing(&["lasa", "reproduce", "--model", m, "--obstacle", "-10,2,0"]);
    assert!(err.contains("radius"), "{err}");
    let err = run_failing(&["lasa", "reproduce", "--model", m, "--obstacle", "-10,2,-3"]);
    assert!(err.contains("radius"), "{err}");
    let err = run_failing(&["lasa", "reproduce", "--model", m, "--via", "NaN,1"]);
    assert!(err.contains("finite"), "{err}");
    let err = run_failing(&["lasa", "reproduce", "--model", m, "--start", "1,2,3"]);
    assert!(err.contains("x,y"), "{err}");
    let err = run_failing(&["lasa", "reproduce", "--model", m, "--start", "5000,0"]);
    assert!(err.contains("outside the data region"), "{err}");
    let err = run_failing(&["lasa", "reproduce", "--model", m, "--via", "900,900"]);
    assert!(err.contains("outside the data region"), "{err}");
    let err = run_failing(&["lasa", "reproduce", "--model", m, "--shape", "Sine"]);
    assert!(err.contains("Angle") && err.contains("Sine"), "{err}");
    let err = run_failing(&["lasa", "reproduce"]);
    assert!(err.contains("--model") && err.contains("--shape"), "{err}");
    let err = run_failing(&["lasa", "reproduce", "--model", "/nonexistent/model"]);
    assert!(err.contains("/nonexistent/model"), "{err}");
    // A start outside the region is accepted with a warning on request.
    let value = run_json(&[
        "lasa",
        "reproduce",
        "--model",
        m,
        "--start",
        "-80,10",
        "--allow-outside",
        "--json",
    ]);
    let warnings = value["trajectories"][0]["warnings"].as_array().unwrap();
    assert!(
        warnings
            .iter()
            .any(|w| w.as_str().unwrap().contains("outside")),
        "{value}"
    );
}

#[test]
fn lasa_figures_writes_pngs_and_table1() {
    let out = scratch("figures");
    let out_s = out.to_str().unwrap();
    let mut args = vec![
        "lasa", "figures", "--out", out_s, "--shapes", "Angle", "--json",
    ];
    args.extend(SMALL);
    let value = run_json(&args);
    let files = value["files"].as_array().unwrap();
    assert_eq!(files.len(), 5);
    for f in files {
        let path = std::path::Path::new(f.as_str().unwrap());
        let bytes = std::fs::read(path).unwrap();
        assert_eq!(&bytes[1..4], b"PNG", "{}", path.display());
        assert!(bytes.len() > 10_000, "{} is almost empty", path.display());
    }
    let table = std::fs::read_to_string(out.join("table1.md")).unwrap();
    assert!(
        table.contains("c_p of KMP") && table.contains("| mean |"),
        "{table}"
    );
    assert_eq!(value["table1"]["rows"].as_array().unwrap().len(), 4);
}

/// `lasa figures --method sdsef-velocity`: the public SDS-EF rebuilt draws its reproduction
/// figure (the only one it has); a saved model is refused.
#[test]
fn lasa_figures_draws_the_reference_reproductions() {
    let out = scratch("figures-reference");
    let out_s = out.to_str().unwrap();
    let value = run_json(
        &[
            [
                "lasa", "figures", "--out", out_s, "--shapes", "Line", "--json",
            ]
            .as_slice(),
            &TINY_REFERENCE,
        ]
        .concat(),
    );
    let files = value["files"].as_array().unwrap();
    assert_eq!(files.len(), 1, "{value}");
    let path = std::path::Path::new(files[0].as_str().unwrap());
    assert!(
        path.ends_with("Line_reproduction.png"),
        "{}",
        path.display()
    );
    let bytes = std::fs::read(path).unwrap();
    assert_eq!(&bytes[1..4], b"PNG");
    assert!(bytes.len() > 10_000, "{} is almost empty", path.display());
    let err = run_failing(&[
        "lasa",
        "figures",
        "--out",
        out_s,
        "--force",
        "--method",
        "sdsef-velocity",
        "--model",
        out_s,
    ]);
    assert!(
        err.contains("--model") && err.contains("saves no model"),
        "{err}"
    );
}
