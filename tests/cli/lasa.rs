//! CLI tests of `lasa list` and `lasa show`.

use super::common::{run, run_failing, run_json};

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
    let readme = format!("{}/README.md", env!("CARGO_MANIFEST_DIR"));
    let stderr = run_failing(&["lasa", "show", &format!("{readme}/../Cargo.toml")]);
    assert!(stderr.contains("Cargo.toml"), "{stderr}");
}
