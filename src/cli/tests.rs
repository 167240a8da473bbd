//! Unit tests of the CLI's own parsers: byte mutations of a scenario file (a fixed seed)
//! must give a scenario or an error naming the file, never a panic; the numeric option
//! parsers are checked as properties over generated values (exact round trip inside the
//! range, an error naming the option outside it).

use impedance_lfd_core::mutation::{SplitMix64, mutate};

use super::motion::{MAX_COORDINATE_MM, parse_numbers};
use super::robot::{parse_list, parse_vec3};
use super::sim::Scenario;

/// A float spread over every magnitude (with sign), or one of the special values.
fn any_f64(rng: &mut SplitMix64) -> f64 {
    match rng.below(10) {
        0 => *rng.pick(&[
            0.0,
            -0.0,
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::MAX,
            f64::MIN_POSITIVE,
            5e-324,
        ]),
        _ => {
            let exponent = rng.below(600) as i32 - 300;
            let sign = if rng.below(2) == 0 { 1.0 } else { -1.0 };
            sign * (1.0 + rng.unit()) * 10f64.powi(exponent)
        }
    }
}

/// A float in the practical range of coordinates, most of them small.
fn coordinate(rng: &mut SplitMix64) -> f64 {
    let scale = 10f64.powi(rng.below(5) as i32);
    (rng.unit() * 2.0 - 1.0) * scale
}

/// Joins `values` with commas and random spaces, formatted as Rust prints them (the
/// shortest text that reads back exactly) or in scientific notation.
fn join(values: &[f64], rng: &mut SplitMix64) -> String {
    values
        .iter()
        .map(|v| {
            let pad = " ".repeat(rng.below(3));
            if rng.below(2) == 0 {
                format!("{pad}{v}{pad}")
            } else {
                format!("{pad}{v:e}")
            }
        })
        .collect::<Vec<_>>()
        .join(",")
}

#[test]
fn coordinates_in_range_read_back_exactly_and_others_are_refused() {
    let mut rng = SplitMix64::new(11);
    for _ in 0..5000 {
        let n = 2 + rng.below(2);
        let inside: Vec<f64> = (0..n).map(|_| coordinate(&mut rng)).collect();
        let text = join(&inside, &mut rng);
        assert_eq!(parse_numbers(&text, n, "x,y").unwrap(), inside, "{text}");
        // The wrong count is refused.
        assert!(parse_numbers(&text, n + 1, "x,y").is_err(), "{text}");
        let mut values = inside.clone();
        let v = any_f64(&mut rng);
        values[rng.below(n)] = v;
        let text = join(&values, &mut rng);
        let parsed = parse_numbers(&text, n, "x,y");
        if v.is_finite() && v.abs() <= MAX_COORDINATE_MM {
            assert_eq!(parsed.unwrap(), values, "{text}");
        } else {
            let err = parsed.unwrap_err();
            assert!(err.contains(&text), "{text}: {err}");
        }
    }
}

#[test]
fn joint_and_vector_lists_read_back_exactly_and_name_the_bad_entry() {
    let mut rng = SplitMix64::new(12);
    for _ in 0..5000 {
        let n = 1 + rng.below(9);
        let values: Vec<f64> = (0..n).map(|_| any_f64(&mut rng)).collect();
        let text = join(&values, &mut rng);
        let parsed = parse_list("--q", &text).unwrap();
        for (a, b) in parsed.iter().zip(&values) {
            assert!(a == b || (a.is_nan() && b.is_nan()), "{text}");
        }
        let three: Vec<f64> = values.iter().copied().cycle().take(3).collect();
        let text = join(&three, &mut rng);
        match parse_vec3("--push", &text) {
            Ok(v) => assert_eq!(v.as_slice(), three.as_slice()),
            Err(e) => {
                assert!(three.iter().any(|v| !v.is_finite()), "{text}: {e}");
                assert!(e.to_string().contains("--push"), "{e}");
            }
        }
        // A word among the numbers is named by its position.
        let bad = rng.below(n);
        let mut words: Vec<String> = values.iter().map(f64::to_string).collect();
        words[bad] = "abc".into();
        let err = parse_list("--q", &words.join(",")).unwrap_err().to_string();
        assert!(err.contains(&format!("entry {}", bad + 1)), "{err}");
    }
}

#[test]
fn mutated_scenario_files_give_scenarios_or_errors_naming_the_file() {
    let dir = impedance_lfd_core::fsutil::scratch_dir("fuzz-scenario").unwrap();
    let valid = serde_json::to_vec_pretty(&Scenario::transport()).unwrap();
    let path = dir.join("scenario.json");
    let mut rng = SplitMix64::new(13);
    let mut accepted = 0;
    for case in 0..1500 {
        let bytes = if case == 0 {
            valid.clone()
        } else {
            mutate(&valid, &mut rng)
        };
        std::fs::write(&path, &bytes).unwrap();
        let result = std::panic::catch_unwind(|| Scenario::resolve(path.to_str().unwrap()));
        match result {
            Ok(Ok(scenario)) => {
                accepted += 1;
                // What the run would build from it stays bounded.
                let human = impedance_lfd::app::human::VirtualHuman::new(
                    Vec::new(),
                    scenario.human_stiffness_n_per_m as f32,
                    scenario.human_damping_n_s_per_m as f32,
                    impedance_lfd::app::state::HumanChannel::Partner,
                )
                .along_scene(
                    &scenario.scene,
                    scenario.speed_m_per_s,
                    scenario.hold_s,
                    impedance_lfd::app::state::HumanChannel::Partner,
                );
                let script_s = human.path.last().map_or(0.0, |w| w.t_s);
                assert!(
                    script_s + scenario.settle_s < 700.0,
                    "case {case}: {script_s} s"
                );
            }
            Ok(Err(e)) => assert!(e.to_string().contains("scenario.json"), "case {case}: {e}"),
            Err(_) => panic!("case {case} panicked: {}", String::from_utf8_lossy(&bytes)),
        }
    }
    assert!(accepted > 0 && accepted < 1500, "{accepted} accepted");
}
