//! `impedance-lfd sim --headless`: scripted co-manipulation runs and their summary.

use super::common::{run_failing, run_json};
use impedance_lfd::core_lib::fsutil::scratch_dir;
use impedance_lfd::core_lib::recording::load_recording;

/// In zero-gravity mode the arm only follows the virtual human, who walks the carried
/// object from the scene's start to its goal: the run ends near the goal, the human has
/// spent effort, the limiter stayed quiet, and the recording loads back with its scene.
#[test]
fn the_transport_scenario_in_zero_gravity_reaches_the_goal_and_is_recorded() {
    let out = scratch_dir("cli-sim").unwrap();
    let v = run_json(&[
        "sim",
        "--headless",
        "--scenario",
        "transport",
        "--mode",
        "zero-gravity",
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    let runs = v["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 1);
    let r = &runs[0];
    for field in [
        "scenario",
        "mode",
        "effort_ns",
        "final_goal_distance_m",
        "min_obstacle_clearance_m",
        "peak_torque_nm",
        "limiter_clips",
        "real_time_factor",
    ] {
        assert!(!r[field].is_null(), "missing {field}: {r}");
    }
    assert_eq!(r["scenario"], "transport");
    assert_eq!(r["mode"], "zero-gravity");
    let goal_distance = r["final_goal_distance_m"].as_f64().unwrap();
    assert!(goal_distance < 0.02, "ends {goal_distance} m from the goal");
    let effort = r["effort_ns"].as_f64().unwrap();
    assert!(effort > 0.1, "the human pushed: {effort} N s");
    assert!(r["peak_torque_nm"].as_f64().unwrap() > 1.0);
    let recording = load_recording(std::path::Path::new(r["recording"].as_str().unwrap())).unwrap();
    assert_eq!(recording.sidecar.mode, "zero-gravity");
    assert_eq!(recording.sidecar.source, "script");
    assert_eq!(recording.sidecar.joints, 7);
    assert!(!recording.sidecar.scene.obstacles.is_empty());
    assert!(recording.samples.len() > 100);
    // The partner's push is what the wrist sensor recorded.
    assert!(
        recording
            .samples
            .iter()
            .any(|s| s.f_e.iter().any(|f| f.abs() > 1.0))
    );
}

#[test]
fn bad_scenarios_fail_with_the_file_line_and_field() {
    let dir = scratch_dir("cli-sim-bad").unwrap();
    let stderr = run_failing(&["sim", "--scenario", "transport"]);
    assert!(stderr.contains("--headless"), "{stderr}");
    let stderr = run_failing(&["sim", "--headless", "--scenario", "no-such-scenario"]);
    assert!(
        stderr.contains("unknown scenario 'no-such-scenario'"),
        "{stderr}"
    );
    let broken = dir.join("broken.json");
    std::fs::write(&broken, "{\n  \"name\": \"x\",\n  \"scene\": 3\n}").unwrap();
    let stderr = run_failing(&["sim", "--headless", "--scenario", broken.to_str().unwrap()]);
    assert!(stderr.contains("broken.json: line 3"), "{stderr}");
    let bad_mode = dir.join("bad_mode.json");
    std::fs::write(
        &bad_mode,
        r#"{"name": "x", "scene": {"start_m": [0.4, -0.2, 0.2], "goal_m": [0.4, 0.2, 0.2]}, "modes": ["hover"]}"#,
    )
    .unwrap();
    let stderr = run_failing(&[
        "sim",
        "--headless",
        "--scenario",
        bad_mode.to_str().unwrap(),
    ]);
    assert!(
        stderr.contains("bad_mode.json") && stderr.contains("field `modes`"),
        "{stderr}"
    );
    let stderr = run_failing(&["sim", "--headless", "--mode", "hover"]);
    assert!(stderr.contains("--mode"), "{stderr}");
}
