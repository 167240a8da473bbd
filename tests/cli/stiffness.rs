//! CLI tests of the stiffness subcommands: a small, quick `stiffness bench --json` run with
//! its fields checked, a saved model, the figures, and bad input failing cleanly.

use crate::common::{run_failing, run_json};

const QUICK: [&str; 6] = ["--seed", "2", "--samples", "60", "--train-steps", "150"];

#[test]
fn bench_json_has_table_2_fields() {
    let dir = std::env::temp_dir().join(format!("stiffness-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let model = dir.join("ed.json");
    let model_arg = model.to_str().unwrap();
    let mut args = vec!["stiffness", "bench", "--json", "--save-model", model_arg];
    args.extend(QUICK);
    let json = run_json(&args);
    let methods = json["methods"].as_array().expect("methods array");
    let names: Vec<&str> = methods
        .iter()
        .map(|m| m["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["gmr", "convex_encoder", "encoder_decoder"]);
    for m in methods {
        let per = m["mse_per_trajectory"].as_array().unwrap();
        assert_eq!(per.len(), 5);
        for row in per {
            let row = row.as_array().unwrap();
            assert_eq!(row.len(), 2);
            assert!(row.iter().all(|v| v.as_f64().unwrap() >= 0.0));
        }
        for field in ["mean_mse", "mean_nmse"] {
            let v = m[field].as_array().unwrap();
            assert_eq!(v.len(), 2, "{field}");
            assert!(v.iter().all(|x| x.as_f64().unwrap().is_finite()));
        }
        // The mean is the mean of the rows.
        let mean0: f64 = per.iter().map(|r| r[0].as_f64().unwrap()).sum::<f64>() / 5.0;
        assert!((mean0 - m["mean_mse"][0].as_f64().unwrap()).abs() < 1e-9);
        assert!(m["train_seconds"].as_f64().unwrap() >= 0.0);
    }
    let text = std::fs::read_to_string(&model).unwrap();
    assert!(text.contains("\"format\":\"impedance-lfd-stiffness\""));

    let out = dir.join("figures");
    let mut args = vec!["stiffness", "figures", "--out", out.to_str().unwrap()];
    args.extend(QUICK);
    let output = crate::common::run(&args);
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    for name in [
        "stiffness_ellipses.png",
        "training_loss.png",
        "force_error.png",
    ] {
        assert!(out.join(name).metadata().unwrap().len() > 1000, "{name}");
    }
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn bad_input_fails_cleanly() {
    let err = run_failing(&["stiffness", "bench", "--samples", "1"]);
    assert!(err.contains("steps") && err.contains("at least 3"), "{err}");
    let err = run_failing(&["stiffness", "bench", "--dim", "4", "--samples", "10"]);
    assert!(err.contains("dim") && err.contains("2 or 3"), "{err}");
    let err = run_failing(&[
        "stiffness",
        "bench",
        "--train-steps",
        "0",
        "--samples",
        "10",
    ]);
    assert!(err.contains("steps"), "{err}");
    let err = run_failing(&[
        "stiffness",
        "figures",
        "--dim",
        "3",
        "--out",
        "/tmp/unused-stiffness-figures",
    ]);
    assert!(err.contains("2-D"), "{err}");
}

/// `stiffness figures` refuses to write over the figures already in `--out` unless told.
#[test]
fn stiffness_figures_keep_existing_figures_without_force() {
    let out = impedance_lfd_core::fsutil::scratch_dir("cli-stiffness-figures-keep").unwrap();
    std::fs::write(out.join("mine.png"), b"not a figure").unwrap();
    let err = super::common::run_failing(&["stiffness", "figures", "--out", out.to_str().unwrap()]);
    assert!(err.contains("mine.png") && err.contains("--force"), "{err}");
    assert_eq!(
        std::fs::read(out.join("mine.png")).unwrap(),
        b"not a figure"
    );
}
