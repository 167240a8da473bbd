//! `impedance-lfd sim --headless`: scripted co-manipulation runs and their summary.

use super::common::{run_failing, run_json};
use impedance_lfd_core::fsutil::scratch_dir;
use impedance_lfd_core::recording::load_recording;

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
        "first_update_ms",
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
    // A scenario over the same scene with `extra` fields, refused naming its file.
    let refused = |file: &str, extra: &str| {
        let path = dir.join(file);
        std::fs::write(
            &path,
            format!(
                r#"{{"name": "x", "scene": {{"start_m": [0.4, -0.2, 0.2], "goal_m": [0.4, 0.2, 0.2]}}, {extra}}}"#
            ),
        )
        .unwrap();
        let stderr = run_failing(&["sim", "--headless", "--scenario", path.to_str().unwrap()]);
        assert!(stderr.contains(file), "{stderr}");
        stderr
    };
    let stderr = refused("bad_mode.json", r#""modes": ["hover"]"#);
    assert!(stderr.contains("field `modes`"), "{stderr}");
    let stderr = run_failing(&["sim", "--headless", "--mode", "hover"]);
    assert!(stderr.contains("--mode"), "{stderr}");
    let stderr = refused(
        "early_release.json",
        r#""modes": ["fixed"], "human_release_s": -1"#,
    );
    assert!(stderr.contains("human_release_s"), "{stderr}");
    let stderr = refused(
        "rigid_hold.json",
        r#""modes": ["learned"], "orientation_hold_nm_per_rad": 1e9"#,
    );
    assert!(stderr.contains("orientation_hold_nm_per_rad"), "{stderr}");
}

/// A partner of stiffness 0 has hands off: a legitimate scenario, with no force and no
/// effort.
#[test]
fn a_hands_off_partner_applies_no_force() {
    let dir = scratch_dir("cli-sim-hands-off").unwrap();
    let run = |name: &str, extra: &str| {
        let path = dir.join(format!("{name}.json"));
        std::fs::write(
            &path,
            format!(
                r#"{{"name": "{name}", "scene": {{"start_m": [0.45, -0.3, 0.2], "goal_m": [0.45, 0.3, 0.2]}}, "modes": ["zero-gravity"], {extra}}}"#
            ),
        )
        .unwrap();
        let v = run_json(&[
            "sim",
            "--headless",
            "--scenario",
            path.to_str().unwrap(),
            "--out",
            dir.to_str().unwrap(),
            "--json",
        ]);
        v["runs"][0].clone()
    };
    let off = run("off", r#""human_stiffness_n_per_m": 0"#);
    assert_eq!(off["effort_ns"].as_f64(), Some(0.0), "{off}");
    assert!(off["travel_m"].as_f64().unwrap() < 1e-6, "{off}");
}

/// Determinism: the same scenario twice gives byte-identical recordings.
#[test]
fn the_same_scenario_twice_gives_identical_recordings() {
    let mut texts = Vec::new();
    for _ in 0..2 {
        let out = scratch_dir("cli-sim-determinism").unwrap();
        let v = run_json(&[
            "sim",
            "--headless",
            "--mode",
            "learned-avoid",
            "--out",
            out.to_str().unwrap(),
            "--json",
        ]);
        let path = v["runs"][0]["recording"].as_str().unwrap().to_owned();
        texts.push(std::fs::read(path).unwrap());
    }
    assert!(texts[0].len() > 10_000);
    assert!(texts[0] == texts[1], "the two recordings differ");
}

/// `demos generate` then `train --demos` then `plan`: a skill trained from scratch on
/// three scripted demonstrations (short training) plans a reference from the start to
/// the goal, and with `--avoid` one that keeps out of the safety sphere.
#[test]
fn demos_train_and_plan_round_trip() {
    let demos = scratch_dir("cli-demos").unwrap();
    let v = run_json(&[
        "demos",
        "generate",
        "--out",
        demos.to_str().unwrap(),
        "--count",
        "3",
        "--json",
    ]);
    assert_eq!(v["demos"].as_array().unwrap().len(), 3);
    let skill = scratch_dir("cli-skill").unwrap();
    let t = run_json(&[
        "train",
        "--demos",
        demos.to_str().unwrap(),
        "--out",
        skill.to_str().unwrap(),
        "--motion-steps",
        "300",
        "--stiffness-steps",
        "300",
        "--json",
    ]);
    assert_eq!(t["report"]["demos"], 3);
    assert!(t["force_limit_n"].as_f64().unwrap() > 0.0);
    for avoid in [false, true] {
        let mut args = vec!["plan", "--skill", skill.to_str().unwrap(), "--json"];
        if avoid {
            args.push("--avoid");
        }
        let p = run_json(&args);
        let points = p["points"].as_array().unwrap();
        assert!(points.len() > 100);
        let start: Vec<f64> = points[0]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert!((start[1] + 0.3).abs() < 1e-6, "starts at {start:?}");
        assert!(p["final_goal_distance_m"].as_f64().unwrap() < 0.01, "{p}");
        if avoid {
            assert!(p["min_clearance_m"].as_f64().unwrap() >= 0.0, "{p}");
            assert_eq!(p["tangent_points"].as_array().unwrap().len(), 5);
        }
    }
    // Bad input: an empty directory and a missing skill are clear errors.
    let empty = scratch_dir("cli-empty").unwrap();
    let err = run_failing(&[
        "train",
        "--demos",
        empty.to_str().unwrap(),
        "--out",
        skill.to_str().unwrap(),
    ]);
    assert!(err.contains("no recordings"), "{err}");
    let err = run_failing(&["plan", "--skill", empty.to_str().unwrap()]);
    assert!(err.contains("skill.json"), "{err}");
}

/// `--figure` draws the runs (a PNG) and, like the recordings, never replaces an existing
/// file without `--force`.
#[test]
fn the_figure_is_drawn_and_never_replaced_without_force() {
    let out = scratch_dir("cli-sim-figure").unwrap();
    let figure = out.join("fig.png");
    let args = |force: bool| {
        let mut a = vec![
            "sim".to_owned(),
            "--headless".into(),
            "--mode".into(),
            "zero-gravity".into(),
            "--out".into(),
            out.to_str().unwrap().into(),
            "--figure".into(),
            figure.to_str().unwrap().into(),
            "--json".into(),
        ];
        if force {
            a.push("--force".into());
        }
        a
    };
    let first = args(false);
    run_json(&first.iter().map(String::as_str).collect::<Vec<_>>());
    let (w, h, _) = impedance_lfd_core::plot::read_png_rgb(&figure).unwrap();
    assert!(w > 500 && h > 500, "{w} x {h}");
    let err = run_failing(&first.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(err.contains("fig.png") && err.contains("--force"), "{err}");
    let forced = args(true);
    run_json(&forced.iter().map(String::as_str).collect::<Vec<_>>());
}

/// Three hand-like takes (`demos generate --hand --count 3`: speed changes, a pause,
/// 1-2 cm of wobble) train a skill (force error 0.087 of its variance, at most 0.1) that
/// keeps every `sim --headless` mode inside issue 12's limits (see
/// [`assert_every_mode_runs_inside_the_hand_data_limits`]).
#[test]
fn three_hand_takes_train_a_skill_that_runs_inside_its_limits() {
    let demos = scratch_dir("cli-hand3-demos").unwrap();
    run_json(&[
        "demos",
        "generate",
        "--hand",
        "--out",
        demos.to_str().unwrap(),
        "--count",
        "3",
        "--json",
    ]);
    let skill = scratch_dir("cli-hand3-skill").unwrap();
    run_json(&[
        "train",
        "--demos",
        demos.to_str().unwrap(),
        "--out",
        skill.to_str().unwrap(),
        "--force",
        "--json",
    ]);
    assert_every_mode_runs_inside_the_hand_data_limits(&skill, "cli-hand3-sim");
}

/// Issue 12, training that survives hand data: `demos generate --hand --bad-take` makes
/// five hand-like takes (pace changes, a pause, 1-2 cm wobble, an overshoot, different
/// speeds and lengths), the last a bad one whose person lets go 40 % of the way.
/// `train` refuses the set and names the bad take; the four good takes train a skill
/// (force error 0.0071 of its variance) that keeps every `sim --headless` mode inside
/// its limits. It never writes a skill that thrashes: the skill of issue 12, trained
/// with one mouse take, ran into 3362 limiter clips.
#[test]
fn hand_takes_train_a_safe_skill_or_are_refused_by_name() {
    let demos = scratch_dir("cli-hand-demos").unwrap();
    let v = run_json(&[
        "demos",
        "generate",
        "--hand",
        "--bad-take",
        "--out",
        demos.to_str().unwrap(),
        "--count",
        "5",
        "--json",
    ]);
    assert_eq!(v["demos"].as_array().unwrap().len(), 5);
    let skill = scratch_dir("cli-hand-skill").unwrap();
    let train = |extra: &[&'static str]| {
        let mut args = vec![
            "train",
            "--demos",
            demos.to_str().unwrap(),
            "--out",
            skill.to_str().unwrap(),
            "--force",
        ];
        args.extend_from_slice(extra);
        args
    };
    let err = run_failing(&train(&[]));
    assert!(
        err.contains("hand-04") && err.contains("inconsistent"),
        "the bad take is named: {err}"
    );
    assert!(!skill.join("skill.json").exists());
    for ext in ["csv", "json"] {
        std::fs::remove_file(demos.join(format!("hand-04.{ext}"))).unwrap();
    }
    run_json(&train(&["--json"]));
    assert_every_mode_runs_inside_the_hand_data_limits(&skill, "cli-hand-sim");
}

/// Runs `sim --headless` with `skill` (its recordings in the scratch directory `scratch`)
/// and checks issue 12's limits: on the takes' own task (the transport without its
/// obstacle) every mode runs with no safety stop, fewer than 50 limiter clips and ends
/// within 2 cm of the goal; in the transport with the obstacle so do zero-gravity and
/// learned-avoid, and learned (which does not know the obstacle, and is held against it
/// by its plan: 112-334 clips measured with hand-take skills) still ends at the goal
/// without a safety stop and with fewer than 500 clips (the skill of issue 12 that
/// thrashed: 3362).
fn assert_every_mode_runs_inside_the_hand_data_limits(skill: &std::path::Path, scratch: &str) {
    let out = scratch_dir(scratch).unwrap();
    let free = out.join("transport-without-obstacle.json");
    let mut scenario: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(format!(
            "{}/assets/scenarios/partner-usual.json",
            env!("CARGO_MANIFEST_DIR")
        ))
        .unwrap(),
    )
    .unwrap();
    scenario["scene"]["obstacles"] = serde_json::json!([]);
    std::fs::write(&free, scenario.to_string()).unwrap();
    let sim = |scenario: Option<&std::path::Path>| {
        let mut args = vec![
            "sim",
            "--headless",
            "--skill",
            skill.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--force",
            "--json",
        ];
        if let Some(path) = scenario {
            args.extend(["--scenario", path.to_str().unwrap()]);
        }
        run_json(&args)["runs"].as_array().unwrap().clone()
    };
    for (runs, obstacle) in [(sim(Some(&free)), false), (sim(None), true)] {
        for r in &runs {
            assert!(r["safety_stop"].is_null(), "{r}");
            assert!(r["final_goal_distance_m"].as_f64().unwrap() < 0.02, "{r}");
            let max_clips = if obstacle && r["mode"] == "learned" {
                500
            } else {
                50
            };
            assert!(r["limiter_clips"].as_u64().unwrap() < max_clips, "{r}");
        }
    }
}

/// `--randomised N` draws N transports (partner, start and goal, an obstacle or none) and
/// runs each mode on them: the totals count the runs with a tank, none over its budget,
/// and no safety stop; the same seed draws the same scenarios. Without the tank
/// (`--no-energy-tank`) the learned runs report their injected energy and no tank.
#[test]
fn randomised_runs_stay_within_the_tanks_budget() {
    let out = scratch_dir("cli-sim-randomised").unwrap();
    let run = |extra: &[&str]| {
        let mut args = vec![
            "sim",
            "--headless",
            "--randomised",
            "3",
            "--seed",
            "7",
            "--out",
            out.to_str().unwrap(),
            "--force",
            "--json",
        ];
        args.extend_from_slice(extra);
        run_json(&args)
    };
    let with = run(&[]);
    let totals = &with["totals"];
    assert_eq!(totals["scenarios"], 3, "{totals}");
    assert!(totals["tank_runs"].as_u64().unwrap() >= 3, "{totals}");
    assert_eq!(totals["over_budget"], 0, "{totals}");
    assert_eq!(totals["safety_stops"], 0, "{totals}");
    let without = run(&["--no-energy-tank"]);
    for (a, b) in with["scenarios"]
        .as_array()
        .unwrap()
        .iter()
        .zip(without["scenarios"].as_array().unwrap())
    {
        assert_eq!(
            a["scenario"], b["scenario"],
            "the same seed, the same draws"
        );
        for r in b["runs"].as_array().unwrap() {
            assert!(r["tank_budget_j"].is_null(), "{r}");
            if r["mode"] != "zero-gravity" {
                assert!(r["energy_injected_j"].is_f64(), "{r}");
            }
        }
    }
    assert_eq!(without["totals"]["tank_runs"], 0);
}
