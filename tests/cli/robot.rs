//! CLI tests of `robot inspect` and `robot simulate`: the published Panda geometry, the
//! dynamics' symmetry, the non-Panda fixture with a prismatic joint and a finger branch,
//! and clean failures on bad input.

use super::common::{run, run_failing, run_json};

fn asset(name: &str) -> String {
    format!("{}/assets/robots/{name}", env!("CARGO_MANIFEST_DIR"))
}

fn matrix(value: &serde_json::Value) -> Vec<Vec<f64>> {
    value
        .as_array()
        .expect("rows")
        .iter()
        .map(|r| {
            r.as_array()
                .expect("row")
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect()
        })
        .collect()
}

#[test]
fn inspect_panda_at_zero_matches_the_published_kinematics() {
    let panda = asset("panda.urdf");
    let v = run_json(&[
        "robot",
        "inspect",
        "--urdf",
        &panda,
        "--q",
        "0,0,0,0,0,0,0",
        "--json",
    ]);
    let p: Vec<f64> = v["ee_position"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    // a7 = 0.088; d1 + d3 + d5 - d_flange - d_tcp = 0.333 + 0.316 + 0.384 - 0.107 - 0.1034.
    assert!(
        (p[0] - 0.088).abs() < 1e-9 && p[1].abs() < 1e-9 && (p[2] - 0.8226).abs() < 1e-9,
        "{p:?}"
    );
    let quat = v["ee_quaternion_xyzw"].as_array().unwrap();
    assert_eq!(quat.len(), 4);
    let jac = matrix(&v["jacobian"]);
    assert_eq!(jac.len(), 6);
    assert!(jac.iter().all(|r| r.len() == 7));
    // Joint 1 turns about +z of the root: angular row z = 1, linear x = -y_ee = 0, y = x_ee.
    assert!((jac[5][0] - 1.0).abs() < 1e-12 && (jac[1][0] - 0.088).abs() < 1e-12);
    let m = matrix(&v["mass_matrix"]);
    assert_eq!(m.len(), 7);
    assert!(m.iter().all(|r| r.len() == 7));
    for (i, row) in m.iter().enumerate() {
        assert!(row[i] > 0.0);
        for (j, entry) in row.iter().enumerate() {
            assert!((entry - m[j][i]).abs() < 1e-12);
        }
    }
    let g: Vec<f64> = v["gravity_torques"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    assert_eq!(g.len(), 7);
    assert!(
        g[0].abs() < 1e-9,
        "gravity does not load the vertical axis: {g:?}"
    );
    assert_eq!(v["tip_link"], "panda_hand_tcp");
}

#[test]
fn inspect_defaults_to_the_shipped_panda_and_accepts_negative_q() {
    let v = run_json(&[
        "robot",
        "inspect",
        "--q",
        "0,-0.785,0,-2.356,0,1.571,0.785",
        "--json",
    ]);
    assert_eq!(v["robot"], "panda");
    let g = v["gravity_torques"].as_array().unwrap();
    // At the ready pose the arm's centre of mass is almost above the shoulder (joint 2
    // carries under 1 N m); the elbow (joint 4) holds the forearm and hand.
    assert!(
        g[3].as_f64().unwrap().abs() > 10.0,
        "the elbow carries the forearm: {g:?}"
    );
}

#[test]
fn inspect_fixture_with_a_prismatic_joint_and_a_finger_branch() {
    let urdf = asset("test_arm.urdf");
    let v = run_json(&[
        "robot",
        "inspect",
        "--urdf",
        &urdf,
        "--q",
        "0.1,0.05,-0.3,1.0",
        "--json",
    ]);
    assert_eq!(v["tip_link"], "tcp");
    assert_eq!(matrix(&v["jacobian"])[0].len(), 4);
    assert!(
        v["warnings"]
            .as_array()
            .unwrap()
            .iter()
            .any(|w| w.as_str().unwrap().contains("turntable.stl"))
    );
    let finger = run_json(&[
        "robot",
        "inspect",
        "--urdf",
        &urdf,
        "--tip",
        "finger",
        "--q",
        "0,0,0,0,0.01",
        "--json",
    ]);
    assert_eq!(matrix(&finger["mass_matrix"]).len(), 5);
}

#[test]
fn inspect_rejects_bad_input_cleanly() {
    let dir = impedance_lfd_core::fsutil::scratch_dir("robot-cli").unwrap();
    let not_xml = dir.join("not_xml.urdf");
    std::fs::write(&not_xml, "robot: panda\njoints: 7\n").unwrap();
    let err = run_failing(&["robot", "inspect", "--urdf", not_xml.to_str().unwrap()]);
    assert!(
        err.contains("not XML") && err.contains("not_xml.urdf"),
        "{err}"
    );

    let err = run_failing(&["robot", "inspect", "--urdf", "/nonexistent/arm.urdf"]);
    assert!(err.contains("/nonexistent/arm.urdf"), "{err}");

    let missing_link = dir.join("missing_link.urdf");
    let text = std::fs::read_to_string(asset("test_arm.urdf"))
        .unwrap()
        .replace(r#"<child link="column"/>"#, r#"<child link="colum"/>"#);
    std::fs::write(&missing_link, text).unwrap();
    let err = run_failing(&["robot", "inspect", "--urdf", missing_link.to_str().unwrap()]);
    assert!(err.contains("'lift'") && err.contains("'colum'"), "{err}");

    let panda = asset("panda.urdf");
    let err = run_failing(&["robot", "inspect", "--urdf", &panda, "--q", "0,0,0"]);
    assert!(
        err.contains("expected 7") && err.contains("panda_joint1"),
        "{err}"
    );
    let err = run_failing(&[
        "robot",
        "inspect",
        "--urdf",
        &panda,
        "--q",
        "0,0,NaN,0,0,0,0",
    ]);
    assert!(err.contains("--q[2]") && err.contains("NaN"), "{err}");
    let err = run_failing(&["robot", "inspect", "--urdf", &panda, "--q", "0,0,x,0,0,0,0"]);
    assert!(err.contains("entry 3"), "{err}");
    let err = run_failing(&["robot", "inspect", "--urdf", &panda, "--tip", "nowhere"]);
    assert!(err.contains("nowhere"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn simulate_runs_each_controller_behind_the_limiter() {
    for controller in ["zero-gravity", "fixed", "learned", "learned-avoid"] {
        let v = run_json(&[
            "robot",
            "simulate",
            "--controller",
            controller,
            "--seconds",
            "0.5",
            "--json",
        ]);
        assert_eq!(v["controller"], controller);
        assert_eq!(v["steps"], 500);
        assert!(v["safe_stop"].is_null(), "{v}");
    }
    let err = run_failing(&["robot", "simulate", "--controller", "stiff"]);
    assert!(err.contains("stiff"), "{err}");
}

#[test]
fn inconsistent_inertias_load_with_a_warning_balanced_as_is_or_are_refused() {
    let cad = asset("cad_arm.urdf");
    let out = run(&["robot", "inspect", "--urdf", &cad, "--json"]);
    assert!(out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    for link in ["link2", "link3", "link5"] {
        assert!(
            stderr.contains(&format!("cad_arm.urdf: link '{link}' <inertial><inertia>")),
            "{stderr}"
        );
    }
    assert!(stderr.contains("nearest consistent tensor"), "{stderr}");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["warnings"].as_array().unwrap().len(), 3);
    let balanced = matrix(&v["mass_matrix"]);
    let mut other = Vec::new();
    for policy in ["as-is", "pybullet"] {
        let v = run_json(&[
            "robot",
            "inspect",
            "--urdf",
            &cad,
            "--inertia",
            policy,
            "--json",
        ]);
        other.push(matrix(&v["mass_matrix"]));
    }
    assert_ne!(balanced, other[0]);
    assert_ne!(other[0], other[1]);
    for args in [vec!["--strict"], vec!["--inertia", "strict"]] {
        let mut all = vec!["robot", "inspect", "--urdf", &cad];
        all.extend(args);
        let err = run_failing(&all);
        assert!(
            err.contains("cad_arm.urdf: bad number in link 'link2'") && err.contains("triangle"),
            "{err}"
        );
    }
    let err = run_failing(&[
        "robot",
        "inspect",
        "--urdf",
        &cad,
        "--strict",
        "--inertia",
        "as-is",
    ]);
    assert!(err.contains("--strict contradicts"), "{err}");
    let err = run_failing(&["robot", "inspect", "--urdf", &cad, "--inertia", "fix"]);
    assert!(err.contains("balance, as-is, pybullet or strict"), "{err}");
    let err = run_failing(&["robot", "inspect", "--urdf", &cad, "--tip", "nowhere"]);
    assert!(err.contains("cad_arm.urdf: tip link 'nowhere'"), "{err}");
}

fn fixture(path: &str) -> String {
    format!("{}/tests/fixtures/{path}", env!("CARGO_MANIFEST_DIR"))
}

/// Another vendor's arm (the KUKA iiwa of PyBullet's data, without its meshes) runs the
/// transport: placed by IK at the scene's start from its own ready pose, the object at its
/// tip, the limiter's torque limits from its file.
#[test]
fn sim_runs_the_transport_on_a_vendor_urdf() {
    let out = impedance_lfd_core::fsutil::scratch_dir("cli-sim-urdf").unwrap();
    let iiwa = fixture("vendor/kuka_iiwa/model.urdf");
    for (mode, within_m) in [("zero-gravity", 0.02), ("fixed", 1.0)] {
        let v = run_json(&[
            "sim",
            "--headless",
            "--urdf",
            &iiwa,
            "--mode",
            mode,
            "--out",
            out.to_str().unwrap(),
            "--json",
        ]);
        let r = &v["runs"][0];
        let goal = r["final_goal_distance_m"].as_f64().unwrap();
        assert!(goal < within_m, "{mode}: {goal} m from the goal");
        assert_eq!(r["limiter_clips"], 0, "{r}");
        let recording = impedance_lfd_core::recording::load_recording(std::path::Path::new(
            r["recording"].as_str().unwrap(),
        ))
        .unwrap();
        assert_eq!(recording.sidecar.joints, 7);
    }
    // A six-joint arm with a gripper (its recording replaces the iiwa's of the same name).
    let v = run_json(&[
        "sim",
        "--headless",
        "--urdf",
        &asset("cad_arm.urdf"),
        "--mode",
        "zero-gravity",
        "--out",
        out.to_str().unwrap(),
        "--force",
        "--json",
    ]);
    assert!(
        v["runs"][0]["final_goal_distance_m"].as_f64().unwrap() < 0.02,
        "{v}"
    );
    // A scene out of the arm's reach is a clear error.
    let far = out.join("far.json");
    std::fs::write(
        &far,
        r#"{"name": "far", "modes": ["zero-gravity"],
            "scene": {"start_m": [1.8, 0.0, 0.2], "goal_m": [1.8, 0.3, 0.2], "obstacles": []}}"#,
    )
    .unwrap();
    let err = run_failing(&[
        "sim",
        "--headless",
        "--urdf",
        &iiwa,
        "--scenario",
        far.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(
        err.contains("cannot place the arm 'lbr_iiwa'") && err.contains("out of its reach"),
        "{err}"
    );
    std::fs::remove_dir_all(&out).ok();
}
