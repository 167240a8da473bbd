//! A teaching session by keys, shared by the window test (X key events, `tests/gui.rs`)
//! and the headless one (`ButtonInput`, `tests/teleop.rs`): the legs of each take, and
//! the checks of the takes and of the learned run.

// Each test crate that includes `tests/common` uses a part of it (an outer `expect` would
// go unfulfilled in the crates that do use an item).
#![allow(dead_code, reason = "each test crate uses only a part of tests/common")]

use std::path::Path;

use impedance_lfd_core::recording::{Recording, RecordingSample, TaskScene};

/// An arrow key of the keyboard's hand.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Arrow {
    Up,
    Down,
    Right,
}

impl Arrow {
    /// The X keysym (for xdotool).
    pub fn keysym(self) -> &'static str {
        match self {
            Arrow::Up => "Up",
            Arrow::Down => "Down",
            Arrow::Right => "Right",
        }
    }

    /// Bevy's key code (for `ButtonInput`).
    pub fn key_code(self) -> bevy::prelude::KeyCode {
        use bevy::prelude::KeyCode;
        match self {
            Arrow::Up => KeyCode::ArrowUp,
            Arrow::Down => KeyCode::ArrowDown,
            Arrow::Right => KeyCode::ArrowRight,
        }
    }
}

/// One leg of a take: hold `keys` until the grip (base frame, m) satisfies `until`.
pub struct Leg {
    pub keys: &'static [Arrow],
    pub until: Box<dyn Fn([f64; 3]) -> bool>,
}

/// How far toward the base (-x) each take swings to pass the obstacle on the straight
/// line from start to goal: a person's takes differ.
pub const TAKE_SWINGS_M: [f64; 3] = [0.085, 0.095, 0.075];

/// How long ahead of the grip the keyboard's hand runs, plus a frame's travel in a slow
/// window, s: each leg lets go of its keys this long early, as a person who sees the
/// object trail the hand does (3.5 cm at 0.156 m/s; a fixed 3.5 cm left the takes at the
/// default 0.1 m/s 3.6-4.4 cm short of the goal, and training refused them).
const RELEASE_LEAD_S: f64 = 0.224;

/// How far a take's swing may fall short of `swing_m` (the release lead at 0.156 m/s), m.
const SWING_TOLERANCE_M: f64 = 0.035;

/// The legs of a take from the scene's start at the keyboard hand's `speed_m_per_s`:
/// Down + Right (diagonal) until the grip has swung `swing_m` toward the base, Right past
/// the obstacle, Up + Right back onto the line at the goal.
pub fn take_legs(scene: &TaskScene, swing_m: f64, speed_m_per_s: f64) -> Vec<Leg> {
    let lead_m = RELEASE_LEAD_S * speed_m_per_s;
    let [start_x, _, _] = scene.start_m;
    let goal_y = scene.goal_m[1];
    let swing_x = start_x - swing_m;
    vec![
        Leg {
            keys: &[Arrow::Down, Arrow::Right],
            until: Box::new(move |x| x[0] <= swing_x + lead_m),
        },
        Leg {
            keys: &[Arrow::Right],
            until: Box::new(move |x| x[1] >= goal_y - swing_m - lead_m),
        },
        Leg {
            keys: &[Arrow::Up, Arrow::Right],
            until: Box::new(move |x| x[0] >= start_x - lead_m || x[1] >= goal_y - lead_m),
        },
    ]
}

fn distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>().sqrt()
}

/// A take recorded by holding the legs' keys in zero-gravity: it starts at rest at the
/// scene's start (Home), runs along the keys (+y all the way, out toward -x by at least
/// `swing_m` less the lead and back, no z key so no z motion) and ends at rest near the
/// goal. Returns a one-line summary.
pub fn check_key_take(take: &Recording, scene: &TaskScene, swing_m: f64) -> String {
    let name = &take.sidecar.name;
    let first = &take.samples[0];
    let last = take.samples.last().unwrap();
    assert_eq!(take.sidecar.mode, "zero-gravity", "{name}");
    let from_start = distance(first.x, scene.start_m);
    assert!(from_start < 0.01, "{name} starts at {:?} (Home)", first.x);
    let travel_y = last.x[1] - first.x[1];
    let [start_x, _, start_z] = scene.start_m;
    assert!(travel_y > 0.5, "{name}: {travel_y:.3} m along +y");
    let lowest_x = take
        .samples
        .iter()
        .map(|s| s.x[0])
        .fold(f64::INFINITY, f64::min);
    assert!(
        lowest_x < start_x - swing_m + SWING_TOLERANCE_M,
        "{name}: swung out only to x = {lowest_x:.3}"
    );
    assert!(
        lowest_x > start_x - swing_m - 2.0 * SWING_TOLERANCE_M,
        "{name}: swung out to x = {lowest_x:.3}"
    );
    let drift_z = take
        .samples
        .iter()
        .map(|s| (s.x[2] - start_z).abs())
        .fold(0.0, f64::max);
    assert!(drift_z < 0.03, "{name}: strayed {drift_z:.3} m in z");
    let to_goal = distance(last.x, scene.goal_m);
    assert!(to_goal < 0.08, "{name}: ends {to_goal:.3} m from the goal");
    let end_speed = last.xd.iter().map(|v| v * v).sum::<f64>().sqrt();
    assert!(
        end_speed < 0.02,
        "{name}: still moving at {end_speed:.3} m/s"
    );
    format!(
        "{name}: {:.1} s, swung to x = {lowest_x:.3}, ends {to_goal:.3} m from the goal, z within {drift_z:.3} m",
        last.t_s
    )
}

/// What a learned run did: travel toward the goal (+y), the final goal distance, peak
/// `|f_c|` and peak stiffness eigenvalue (the tests print them).
#[derive(Debug, Clone, Copy)]
pub struct LearnedRun {
    pub travel_y_m: f64,
    pub goal_distance_m: f64,
    pub peak_f_c_n: f64,
    pub peak_k_n_per_m: f64,
}

/// Measures a recorded learned run.
pub fn measure_learned_run(run: &Recording, scene: &TaskScene) -> LearnedRun {
    let first = &run.samples[0];
    let last = run.samples.last().unwrap();
    let norm = |v: [f64; 3]| v.iter().map(|c| c * c).sum::<f64>().sqrt();
    LearnedRun {
        travel_y_m: last.x[1] - first.x[1],
        goal_distance_m: distance(last.x, scene.goal_m),
        peak_f_c_n: run.samples.iter().map(|s| norm(s.f_c)).fold(0.0, f64::max),
        peak_k_n_per_m: run.samples.iter().map(|s| s.k[0]).fold(0.0, f64::max),
    }
}

/// A take of the paper's two-person demonstration made by keys: the user pushes the
/// object as the partner (Tab) and the virtual teacher follows (H). While the arm moves
/// (faster than 2 cm/s), the partner pushes along the motion and the teacher helps along
/// it; at rest, neither does. Returns a one-line summary (mean push and help along the
/// motion, N).
pub fn check_two_person_take(take: &Recording) -> String {
    let name = &take.sidecar.name;
    let norm = |v: [f64; 3]| v.iter().map(|c| c * c).sum::<f64>().sqrt();
    let dot = |a: [f64; 3], b: [f64; 3]| (0..3).map(|i| a[i] * b[i]).sum::<f64>();
    let moving: Vec<_> = take.samples.iter().filter(|s| norm(s.xd) > 0.02).collect();
    assert!(
        moving.len() > 100,
        "{name}: {} moving samples",
        moving.len()
    );
    let along = |f: fn(&RecordingSample) -> [f64; 3]| {
        moving
            .iter()
            .map(|s| dot(f(s), s.xd) / norm(s.xd))
            .sum::<f64>()
            / moving.len() as f64
    };
    let push = along(|s| s.f_e);
    let help = along(|s| s.f_teacher);
    assert!(
        push > 0.05,
        "{name}: the partner pushes {push:.2} N along the motion"
    );
    assert!(
        help > 0.05,
        "{name}: the teacher helps {help:.2} N along the motion"
    );
    let last = take.samples.last().unwrap();
    assert!(
        norm(last.f_e) < 0.1 && norm(last.f_teacher) < 0.1,
        "{name}: at rest the partner pushes {:?} and the teacher {:?}",
        last.f_e,
        last.f_teacher
    );
    format!("{name}: push {push:.2} N and teacher's help {help:.2} N along the motion")
}

/// `impedance-lfd sim --headless --skill DIR --json` on `scenario` (a built-in name or a
/// file): the runs' JSON objects.
pub fn sim_headless(skill: &Path, scenario: &str, out: &Path) -> Vec<serde_json::Value> {
    let output = std::process::Command::new(env!("CARGO_BIN_EXE_impedance-lfd"))
        .args(["sim", "--headless", "--json", "--force", "--skill"])
        .arg(skill)
        .args(["--scenario", scenario, "--out"])
        .arg(out)
        .output()
        .expect("the binary runs");
    assert!(
        output.status.success(),
        "sim on {scenario}: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    let summary: serde_json::Value =
        serde_json::from_slice(&output.stdout).expect("sim --json prints JSON");
    summary["runs"].as_array().expect("runs").clone()
}

/// The skill taught by keys, in `sim --headless` (issue 12's bar and issue 11's first
/// behaviour): in the transport every mode ends within 2 cm of the goal with no safety
/// stop and, given `max_clips`, fewer limiter clips than that; with a partner who never
/// pushes the learned modes travel at most 1 cm. Returns the transport's table, one line
/// per mode.
pub fn check_taught_skill_in_sim(skill: &Path, out: &Path, max_clips: Option<u64>) -> String {
    let mut lines = Vec::new();
    for run in sim_headless(skill, "transport", out) {
        let mode = run["mode"].as_str().unwrap().to_owned();
        let goal = run["final_goal_distance_m"].as_f64().unwrap();
        let clips = run["limiter_clips"].as_u64().unwrap();
        assert!(
            run["safety_stop"].is_null(),
            "{mode}: {}",
            run["safety_stop"]
        );
        assert!(
            max_clips.is_none_or(|max| clips < max),
            "{mode}: {clips} limiter clips"
        );
        assert!(goal < 0.02, "{mode} ends {goal:.3} m from the goal");
        lines.push(format!(
            "{mode}: effort {:.2} N s, goal {:.4} m, {clips} clips",
            run["effort_ns"].as_f64().unwrap(),
            goal
        ));
    }
    let waits = concat!(env!("CARGO_MANIFEST_DIR"), "/assets/scenarios/waits.json");
    for run in sim_headless(skill, waits, out) {
        let mode = run["mode"].as_str().unwrap().to_owned();
        let travel = run["travel_m"].as_f64().unwrap();
        assert!(run["safety_stop"].is_null(), "waits, {mode}");
        if mode.starts_with("learned") {
            assert!(travel <= 0.01, "waits, {mode}: travelled {travel:.3} m");
            lines.push(format!("waits, {mode}: travel {travel:.4} m"));
        }
    }
    lines.join("; ")
}
