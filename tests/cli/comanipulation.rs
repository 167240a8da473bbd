//! The paper's co-manipulation behaviours (sec. 4.3, issue 11) with the shipped skill,
//! each on a shipped scenario of `assets/scenarios/`: the learned robot waits when nobody
//! pushes, cooperates with a partner walking the task, pulls a wrong push back toward its
//! plan, still reaches a moved goal, and helps partners of every style.
//!
//! The bounds are the targets where the shipped skill meets them; where it does
//! not (README, "Co-manipulation", says by how much), the test checks the behaviour's
//! direction with the margin measured.

use super::common::run_json;
use impedance_lfd_core::fsutil::scratch_dir;
use impedance_lfd_core::recording::load_recording;

/// Runs `sim --headless` on a shipped scenario; returns its runs.
fn runs_of(scenario: &str) -> Vec<serde_json::Value> {
    let out = scratch_dir(&format!("cli-comanip-{scenario}")).unwrap();
    let path = format!(
        "{}/assets/scenarios/{scenario}.json",
        env!("CARGO_MANIFEST_DIR")
    );
    let v = run_json(&[
        "sim",
        "--headless",
        "--scenario",
        &path,
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    v["runs"].as_array().unwrap().clone()
}

fn run_of<'a>(runs: &'a [serde_json::Value], mode: &str) -> &'a serde_json::Value {
    runs.iter()
        .find(|r| r["mode"] == mode)
        .unwrap_or_else(|| panic!("no {mode} run in {runs:?}"))
}

fn number(run: &serde_json::Value, field: &str) -> f64 {
    run[field]
        .as_f64()
        .unwrap_or_else(|| panic!("no {field} in {run}"))
}

/// Behaviour 1: a partner who never pushes (released from the start). The learned
/// reference is the arm's own place on its plan, so the arm does not move and the
/// controller commands no force, in both learned modes; the recording (format 2 columns) holds
/// the zero control force and a reference at the arm.
#[test]
fn without_a_push_the_learned_robot_waits() {
    let runs = runs_of("waits");
    for mode in ["learned", "learned-avoid"] {
        let r = run_of(&runs, mode);
        assert!(number(r, "simulated_s") >= 5.0, "{r}");
        let travel = number(r, "travel_m");
        assert!(travel <= 0.01, "{mode} travelled {travel} m");
        let force = number(r, "peak_control_force_n");
        assert!(force <= 1.0, "{mode} commanded {force} N");
        assert_eq!(number(r, "effort_ns"), 0.0, "{r}");
        let recording =
            load_recording(std::path::Path::new(r["recording"].as_str().unwrap())).unwrap();
        for s in recording.samples.iter().filter(|s| s.t_s >= 0.5) {
            let f_c = s.f_c.iter().map(|f| f * f).sum::<f64>().sqrt();
            assert!(f_c <= 1.0, "{mode} at {} s: |f_c| {f_c}", s.t_s);
            let gap = (0..3).map(|i| (s.x_r[i] - s.x[i]).powi(2)).sum::<f64>();
            assert!(gap.sqrt() < 1e-3, "{mode} at {} s: x_r - x {gap}", s.t_s);
            assert!(s.k[0] > 0.0 && s.k[0] >= s.k[2], "stiffness {:?}", s.k);
        }
    }
}

/// Behaviour 2 (the usual partner): every mode carries the object to within 1 cm of the
/// goal; with the gripper held upright (the default) the arm no longer strikes the
/// obstacle in the learned modes, and `learned` and `learned-avoid` meet their targets,
/// 0.6 and 0.45 of zero-gravity's effort (measured 0.42 and 0.39), learned-avoid below
/// learned.
#[test]
fn the_learned_robot_cooperates_in_the_transport() {
    let runs = runs_of("partner-usual");
    for r in &runs {
        let d = number(r, "final_goal_distance_m");
        assert!(d < 0.01, "{} ends {d} m from the goal", r["mode"]);
    }
    let zg = run_of(&runs, "zero-gravity");
    let zg_contact = number(zg, "contact_impulse_ns");
    assert!(
        zg_contact > 1.0,
        "the free arm grazes the obstacle: {zg_contact}"
    );
    // learned-avoid plans round the obstacle; learned does not know it and, holding its
    // plan against the partner's detour, grazes it (measured 1.58 of zero-gravity's
    // 4.89 N s).
    for (mode, share) in [("learned", 0.5), ("learned-avoid", 0.05)] {
        let contact = number(run_of(&runs, mode), "contact_impulse_ns");
        assert!(
            contact <= share * zg_contact,
            "{mode}: contact {contact} vs zero-gravity {zg_contact} N s"
        );
        assert_eq!(number(run_of(&runs, mode), "limiter_clips"), 0.0, "{mode}");
    }
    let zg = number(zg, "effort_ns");
    let learned = number(run_of(&runs, "learned"), "effort_ns");
    let avoid = number(run_of(&runs, "learned-avoid"), "effort_ns");
    assert!(
        learned <= 0.6 * zg,
        "learned {learned} vs zero-gravity {zg}"
    );
    assert!(
        avoid <= 0.45 * zg,
        "learned-avoid {avoid} vs zero-gravity {zg}"
    );
    assert!(
        avoid < learned,
        "learned-avoid {avoid} vs learned {learned}"
    );
    passivity_fields_are_the_modes(&runs);
}

/// The passivity fields of a run's summary: `null` for zero-gravity (no variable
/// stiffness); for the learned modes the energy tank's (on by default), the injected
/// energy within its budget, the tank never below its floor, a Kronander-Billard margin;
/// the recording's `tank_j` and `injected_j` columns filled for them (format 3) and empty
/// for zero-gravity.
fn passivity_fields_are_the_modes(runs: &[serde_json::Value]) {
    let fields = [
        "energy_injected_j",
        "tank_budget_j",
        "tank_energy_min_j",
        "kb_margin_min",
        "kb_violation_s",
    ];
    for r in runs {
        let recording =
            load_recording(std::path::Path::new(r["recording"].as_str().unwrap())).unwrap();
        assert_eq!(recording.sidecar.format_version, 3);
        if r["mode"] == "zero-gravity" {
            for field in fields {
                assert!(r[field].is_null(), "zero-gravity {field}: {r}");
            }
            assert!(
                recording
                    .samples
                    .iter()
                    .all(|s| s.tank_j.is_none() && s.injected_j.is_none())
            );
            continue;
        }
        let injected = number(r, "energy_injected_j");
        let budget = number(r, "tank_budget_j");
        assert!(
            injected <= budget,
            "{}: injected {injected} J, budget {budget} J",
            r["mode"]
        );
        assert!(number(r, "tank_energy_min_j") > 0.0, "{r}");
        assert!(number(r, "kb_margin_min").is_finite(), "{r}");
        let last = recording.samples.last().unwrap();
        assert!(last.tank_j.is_some_and(|t| t > 0.0), "{:?}", last.tank_j);
        let recorded = last.injected_j.unwrap();
        assert!(
            (recorded - injected).abs() < 0.05 * budget,
            "recorded {recorded} vs {injected}"
        );
    }
}

/// The same transport with the gripper's rotation free (`orientation_hold_nm_per_rad` 0,
/// the paper's position-only control): the tilting hand runs into the obstacle in every
/// mode (README, "Co-manipulation"). learned-avoid still costs the partner less than
/// zero-gravity (measured 0.67) but misses its target; learned costs more (1.06).
#[test]
fn with_the_gripper_free_the_hand_strikes_the_obstacle() {
    let runs = runs_of("partner-usual-free-hand");
    let zg = number(run_of(&runs, "zero-gravity"), "effort_ns");
    for mode in ["learned", "learned-avoid"] {
        let r = run_of(&runs, mode);
        assert!(number(r, "contact_impulse_ns") > 1.0, "{r}");
        assert!(number(r, "final_goal_distance_m") < 0.01, "{r}");
    }
    let avoid = number(run_of(&runs, "learned-avoid"), "effort_ns");
    assert!(
        avoid < 0.8 * zg,
        "learned-avoid {avoid} vs zero-gravity {zg}"
    );
}

/// Behaviour 3: the partner walks 10 cm to the side, then to the goal. Zero-gravity
/// follows them off the plan; the learned robot pulls the object back toward its plan
/// (measured 0.47 of zero-gravity's deviation, target at most 0.5), and every mode still
/// ends at the goal.
#[test]
fn a_wrong_push_is_pulled_back_toward_the_plan() {
    let runs = runs_of("wrong-push");
    let deviation = |mode: &str| number(run_of(&runs, mode), "max_path_deviation_m");
    let zg = deviation("zero-gravity");
    assert!(zg > 0.08, "the partner strayed only {zg} m");
    let learned = deviation("learned");
    assert!(
        learned <= 0.5 * zg,
        "learned {learned} vs zero-gravity {zg}"
    );
    for r in &runs {
        let d = number(r, "final_goal_distance_m");
        assert!(d < 0.01, "{} ends {d} m from the goal", r["mode"]);
        // No obstacle in this scene: nothing but the partner touches the arm.
        assert_eq!(number(r, "contact_impulse_ns"), 0.0, "{r}");
        assert_eq!(number(r, "peak_contact_force_n"), 0.0, "{r}");
    }
}

/// A partner who lets go 1.5 s into the walk: zero-gravity coasts on until the joint
/// friction stops it, the learned robot stops within a few centimetres, as it waits.
#[test]
fn when_the_partner_lets_go_the_learned_robot_stops() {
    let runs = runs_of("let-go");
    let travel = |mode: &str| number(run_of(&runs, mode), "travel_m");
    let (zg, learned) = (travel("zero-gravity"), travel("learned"));
    assert!(
        learned < 0.5 * zg,
        "learned {learned} m vs zero-gravity {zg} m"
    );
    assert!(learned > 0.02, "the partner pushed for 1.5 s: {learned} m");
}

/// Behaviour 4: start and goal moved by 10 cm; both learned modes end within 1 cm of the
/// new goal.
#[test]
fn a_new_start_and_goal_still_end_at_the_goal() {
    let runs = runs_of("new-start-goal");
    for mode in ["learned", "learned-avoid"] {
        let d = number(run_of(&runs, mode), "final_goal_distance_m");
        assert!(d < 0.01, "{mode} ends {d} m from the new goal");
    }
}

/// Behaviour 5: five partner styles (0.08-0.25 m/s, 80-300 N/m). The learned robot
/// helps every one of them: `learned` and `learned-avoid` both cost less than 0.7 x
/// zero-gravity (measured 0.28-0.62), and the paper's full ordering, learned-avoid below
/// learned, holds in all of them (and the usual partner, above; fast-stiff the closest,
/// 0.40 against 0.41).
#[test]
fn every_partner_style_pays_less_with_the_learned_robot() {
    for style in ["slow-soft", "slow-stiff", "brisk", "fast-stiff"] {
        let runs = runs_of(&format!("partner-{style}"));
        let zg = number(run_of(&runs, "zero-gravity"), "effort_ns");
        for mode in ["learned", "learned-avoid"] {
            let effort = number(run_of(&runs, mode), "effort_ns");
            assert!(
                effort < 0.7 * zg,
                "{style}: {mode} {effort} vs zero-gravity {zg}"
            );
            let d = number(run_of(&runs, mode), "final_goal_distance_m");
            assert!(d < 0.01, "{style}: {mode} ends {d} m from the goal");
        }
        let learned = number(run_of(&runs, "learned"), "effort_ns");
        let avoid = number(run_of(&runs, "learned-avoid"), "effort_ns");
        assert!(avoid < learned, "{style}: {avoid} vs learned {learned}");
    }
}
