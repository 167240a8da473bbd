//! Tests of via points and obstacle avoidance on hand-made analytic diffeomorphisms.

use nalgebra::DMatrix;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use super::*;
use crate::motion::analytic::{CouplingMap, IdentityMap, LinearMap, TanhMap};

fn maps_2d() -> Vec<(&'static str, Box<dyn LatentMotion>)> {
    let a = DMatrix::from_row_slice(2, 2, &[1.5, 0.4, 0.4, 0.8]);
    let b = DMatrix::from_row_slice(2, 2, &[0.9, -0.6, 0.3, 1.1]);
    vec![
        ("identity", Box::new(IdentityMap::new(2, 1.0).unwrap())),
        ("linear spd", Box::new(LinearMap::new(&a, 1.5).unwrap())),
        ("tanh", Box::new(TanhMap::new(&b, 0.6, 40.0, 1.0).unwrap())),
        (
            "coupling",
            Box::new(CouplingMap::example_2d(50.0, 1.0).unwrap()),
        ),
    ]
}

fn request<'a>(
    start: &'a [f64],
    vias: &'a [Vec<f64>],
    obstacles: &'a [Obstacle],
) -> ModulationRequest<'a> {
    ModulationRequest {
        start,
        via_points: vias,
        obstacles,
        region: None,
        options: ModulationOptions {
            rollout: RolloutOptions {
                dt_s: 0.01,
                samples: 1200,
            },
            ..ModulationOptions::default()
        },
    }
}

fn energy(model: &dyn LatentMotion, x: &[f64]) -> f64 {
    let y = latent(model, x);
    0.5 * dot(&y, &y)
}

#[test]
fn nominal_rollout_is_the_closed_form() {
    let m = IdentityMap::new(2, 2.0).unwrap();
    let traj = rollout(
        &m,
        &[30.0, -40.0],
        &RolloutOptions {
            dt_s: 0.01,
            samples: 300,
        },
    )
    .unwrap();
    for k in [0, 1, 57, 299] {
        let s = (-2.0 * 0.01 * k as f64).exp();
        assert!((traj.point(k)[0] - 30.0 * s).abs() < 1e-12);
        assert!((traj.point(k)[1] + 40.0 * s).abs() < 1e-12);
    }
    // The modulated path with nothing to do is the nominal one.
    let c = CouplingMap::example_2d(50.0, 1.0).unwrap();
    let start = [-120.0, 60.0];
    let opts = RolloutOptions {
        dt_s: 0.01,
        samples: 500,
    };
    let nominal = rollout(&c, &start, &opts).unwrap();
    let mut req = request(&start, &[], &[]);
    req.options.rollout = opts;
    let same = modulate(&c, &req).unwrap();
    let worst = nominal
        .x
        .iter()
        .zip(&same.trajectory.x)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(worst < 1e-9, "{worst}");
}

#[test]
fn a_shifted_goal_moves_the_attractor() {
    let c = CouplingMap::example_2d(50.0, 1.0).unwrap();
    let goal = [25.0, -10.0];
    let shifted = GoalShift::new(&c, &goal).unwrap();
    let traj = rollout(
        &shifted,
        &[-100.0, 80.0],
        &RolloutOptions {
            dt_s: 0.01,
            samples: 1500,
        },
    )
    .unwrap();
    let end = traj.point(traj.len() - 1);
    assert!(dist(end, &goal) < 1e-3, "{end:?}");
    // And it is the original motion translated.
    let orig = rollout(
        &c,
        &[-125.0, 90.0],
        &RolloutOptions {
            dt_s: 0.01,
            samples: 1500,
        },
    )
    .unwrap();
    for k in [0, 100, 700] {
        assert!((traj.point(k)[0] - orig.point(k)[0] - 25.0).abs() < 1e-9);
        assert!((traj.point(k)[1] - orig.point(k)[1] + 10.0).abs() < 1e-9);
    }
}

/// The closed-form pieces solve eq. (13): finite differences of the latent samples against
/// `alpha |y| (y_r - y) / |y_r - y|`.
#[test]
fn latent_pieces_solve_eq_13() {
    let m = IdentityMap::new(2, 1.3).unwrap();
    let y0 = vec![80.0, 30.0];
    let target = Target {
        x: vec![10.0, 40.0],
        y: vec![10.0, 40.0],
        switch: ViaSwitch::Passing,
        source: TargetSource::User(0),
    };
    let ab = 0.05;
    // Without shaping: the one straight piece toward the via point.
    let path = LatentPath::build(&m, &y0, std::slice::from_ref(&target), ab, false);
    let yr: Vec<f64> = target.y.iter().map(|v| v * (1.0 - ab)).collect();
    let t_event = path.events[0].t;
    let h = 1e-6;
    for frac in [0.05, 0.3, 0.6, 0.9] {
        let t = frac * t_event;
        let (mut a, mut b, mut y) = (vec![0.0; 2], vec![0.0; 2], vec![0.0; 2]);
        path.eval(t - h, &mut a);
        path.eval(t + h, &mut b);
        path.eval(t, &mut y);
        let fd: Vec<f64> = a.iter().zip(&b).map(|(a, b)| (b - a) / (2.0 * h)).collect();
        let d: Vec<f64> = yr.iter().zip(&y).map(|(r, y)| r - y).collect();
        let scale = 1.3 * norm(&y) / norm(&d);
        for i in 0..2 {
            let expected = scale * d[i];
            assert!(
                (fd[i] - expected).abs() < 1e-5 * expected.abs().max(1.0),
                "t {t}: {fd:?} vs {expected}"
            );
        }
    }
    // After the event: yd = -alpha y.
    let t = t_event + 0.4;
    let (mut a, mut b, mut y) = (vec![0.0; 2], vec![0.0; 2], vec![0.0; 2]);
    path.eval(t - h, &mut a);
    path.eval(t + h, &mut b);
    path.eval(t, &mut y);
    for i in 0..2 {
        assert!(((b[i] - a[i]) / (2.0 * h) + 1.3 * y[i]).abs() < 1e-5);
    }
}

#[test]
fn reachable_via_points_are_passed_within_a_micrometre_on_every_map() {
    let mut rng = StdRng::seed_from_u64(7);
    let mut tried = 0;
    for (name, m) in maps_2d() {
        for _ in 0..40 {
            let start = vec![
                rng.random_range(-150.0..150.0),
                rng.random_range(-150.0..150.0),
            ];
            let via = vec![
                rng.random_range(-120.0..120.0),
                rng.random_range(-120.0..120.0),
            ];
            if energy(m.as_ref(), &via) >= 0.95 * energy(m.as_ref(), &start) || norm(&via) < 5.0 {
                continue;
            }
            tried += 1;
            let vias = vec![via.clone()];
            // Tracking a via point takes time (eq. 13 moves at latent speed alpha |y| on a
            // line that is not radial): roll out long enough to see the motion converge.
            let mut req = request(&start, &vias, &[]);
            req.options.rollout.samples = 2500;
            let out = modulate(m.as_ref(), &req).unwrap();
            assert!(out.via[0].reachable);
            assert!(
                out.via[0].pass_distance < 1e-3,
                "{name}: {start:?} -> {via:?}: {}",
                out.via[0].pass_distance
            );
            // Independent check: the sampled polyline passes it within 1 mm, and a dense
            // resampling finds it within the reported distance plus chord error.
            let polyline = out.trajectory.distance_to(&via);
            assert!(polyline < 1.0, "{name}: polyline passes at {polyline}");
            assert!(
                out.trajectory.final_error() < 0.1,
                "{name}: ends {}",
                out.trajectory.final_error()
            );
        }
    }
    assert!(tried > 60, "only {tried} cases");
}

#[test]
fn several_via_points_are_passed_in_order_of_energy() {
    for (name, m) in maps_2d() {
        let start = vec![-140.0, 100.0];
        // Three points spread over the way, given out of order.
        let vias = vec![vec![-30.0, 20.0], vec![-110.0, 40.0], vec![-70.0, 90.0]];
        let out = modulate(m.as_ref(), &request(&start, &vias, &[])).unwrap();
        let mut order: Vec<(f64, f64)> = out
            .via
            .iter()
            .filter(|v| v.reachable)
            .map(|v| (v.energy, v.pass_time_s.unwrap()))
            .collect();
        order.sort_by(|a, b| b.0.total_cmp(&a.0));
        assert!(
            order.windows(2).all(|w| w[0].1 <= w[1].1),
            "{name}: {order:?}"
        );
        for v in out.via.iter().filter(|v| v.reachable) {
            assert!(
                v.pass_distance < 1e-3,
                "{name}: {:?} passed at {}",
                v.point,
                v.pass_distance
            );
        }
    }
}

#[test]
fn the_energy_switch_reading_passes_via_points_ahead_of_the_motion() {
    // The energy switching rule of docs/method.md#via-points, V(y) <= V_v, with via points
    // near the nominal path.
    for (name, m) in maps_2d() {
        let start = vec![-130.0, 70.0];
        let nominal = rollout(
            m.as_ref(),
            &start,
            &RolloutOptions {
                dt_s: 0.01,
                samples: 1000,
            },
        )
        .unwrap();
        let p = nominal.point(60).to_vec();
        let via = vec![p[0] + 6.0, p[1] - 4.0];
        let vias = vec![via.clone()];
        let mut req = request(&start, &vias, &[]);
        req.options.via.switch = ViaSwitch::Energy;
        let out = modulate(m.as_ref(), &req).unwrap();
        assert!(out.via[0].reachable);
        assert!(
            out.via[0].pass_distance < 1e-2,
            "{name}: {}",
            out.via[0].pass_distance
        );
    }
}

#[test]
fn a_via_point_above_the_start_energy_is_reported_unreachable() {
    for (name, m) in maps_2d() {
        let start = vec![-40.0, 30.0];
        let far = vec![140.0, -130.0];
        let near = vec![-20.0, 10.0];
        assert!(
            energy(m.as_ref(), &far) > energy(m.as_ref(), &start),
            "{name}"
        );
        let vias = vec![far.clone(), near.clone()];
        let out = modulate(m.as_ref(), &request(&start, &vias, &[])).unwrap();
        assert_eq!(out.unreachable(), vec![0], "{name}");
        assert!(!out.via[0].reachable && out.via[0].pass_time_s.is_none());
        assert!(
            out.via[0].pass_distance > 50.0,
            "{name}: reported {}",
            out.via[0].pass_distance
        );
        assert!(out.via[1].reachable && out.via[1].pass_distance < 1e-3);
        assert!(
            out.warnings
                .iter()
                .any(|w| w.contains("via point 0") && w.contains("unreachable"))
        );
    }
}

fn clearance_of(out: &ModulatedMotion, obstacles: &[Obstacle]) -> f64 {
    let t = &out.trajectory;
    let mut worst = f64::INFINITY;
    for k in 0..t.len() {
        for o in obstacles {
            worst = worst.min(dist(t.point(k), &o.center) - o.radius);
        }
    }
    worst
}

#[test]
fn one_obstacle_on_the_nominal_path_is_avoided() {
    for (name, m) in maps_2d() {
        let start = vec![-140.0, 90.0];
        let nominal = rollout(
            m.as_ref(),
            &start,
            &RolloutOptions {
                dt_s: 0.01,
                samples: 1200,
            },
        )
        .unwrap();
        let c = nominal.point(70).to_vec();
        let obstacles = vec![Obstacle {
            center: c,
            radius: 12.0,
        }];
        let out = modulate(m.as_ref(), &request(&start, &[], &obstacles)).unwrap();
        let clearance = clearance_of(&out, &obstacles);
        assert!(out.obstacles[0].modulated, "{name}");
        assert!(
            clearance >= 0.0,
            "{name}: clearance {clearance}, warnings {:?}",
            out.warnings
        );
        assert!((out.min_clearance.unwrap() - clearance).abs() < 1e-12);
        // Not a wild detour: it stays within a few radii.
        assert!(clearance < 12.0, "{name}: clearance {clearance}");
        assert!(out.trajectory.final_error() < 0.1, "{name}");
    }
}

#[test]
fn two_obstacles_and_a_via_point_together() {
    for (name, m) in maps_2d() {
        let start = vec![-140.0, 90.0];
        let nominal = rollout(
            m.as_ref(),
            &start,
            &RolloutOptions {
                dt_s: 0.01,
                samples: 1200,
            },
        )
        .unwrap();
        let obstacles = vec![
            Obstacle {
                center: nominal.point(40).to_vec(),
                radius: 10.0,
            },
            Obstacle {
                center: nominal.point(140).to_vec(),
                radius: 8.0,
            },
        ];
        let out = modulate(m.as_ref(), &request(&start, &[], &obstacles)).unwrap();
        let clearance = clearance_of(&out, &obstacles);
        assert!(clearance >= 0.0, "{name}: {clearance} {:?}", out.warnings);
        assert!(out.obstacles.iter().all(|o| o.modulated));
    }
}

/// Property: for many random starts and obstacles on four maps, no sample is inside a
/// safety circle (unless the configuration is invalid, which must be an error).
#[test]
fn random_obstacles_are_never_entered() {
    let mut rng = StdRng::seed_from_u64(2024);
    let mut cases = 0;
    let mut failures = Vec::new();
    for (name, m) in maps_2d() {
        for _ in 0..60 {
            let start = vec![
                rng.random_range(-150.0..150.0),
                rng.random_range(-150.0..150.0),
            ];
            if norm(&start) < 60.0 {
                continue;
            }
            let n_obs = rng.random_range(1..=2);
            let nominal = rollout(
                m.as_ref(),
                &start,
                &RolloutOptions {
                    dt_s: 0.01,
                    samples: 1200,
                },
            )
            .unwrap();
            let obstacles: Vec<Obstacle> = (0..n_obs)
                .map(|_| {
                    let k = rng.random_range(20..200);
                    let p = nominal.point(k);
                    Obstacle {
                        center: vec![
                            p[0] + rng.random_range(-8.0..8.0),
                            p[1] + rng.random_range(-8.0..8.0),
                        ],
                        radius: rng.random_range(3.0..15.0),
                    }
                })
                .collect();
            match modulate(m.as_ref(), &request(&start, &[], &obstacles)) {
                Err(ModulationError::InsideObstacle { .. }) => continue,
                Err(e) => panic!("{name}: {e}"),
                Ok(out) => {
                    cases += 1;
                    let c = clearance_of(&out, &obstacles);
                    if c < 0.0 {
                        failures.push(format!(
                            "{name}: start {start:?} obstacles {obstacles:?}: {c}"
                        ));
                    }
                }
            }
        }
    }
    assert!(cases > 150, "only {cases} valid cases");
    assert!(
        failures.is_empty(),
        "{} of {cases} entered:\n{}",
        failures.len(),
        failures.join("\n")
    );
}

#[test]
fn spheres_are_avoided_in_3d() {
    let maps: Vec<Box<dyn LatentMotion>> = vec![
        Box::new(IdentityMap::new(3, 1.0).unwrap()),
        Box::new(CouplingMap::example_3d(50.0, 1.0).unwrap()),
    ];
    for m in &maps {
        for start in [vec![-120.0, 60.0, 40.0], vec![100.0, -80.0, 90.0]] {
            let nominal = rollout(
                m.as_ref(),
                &start,
                &RolloutOptions {
                    dt_s: 0.01,
                    samples: 1200,
                },
            )
            .unwrap();
            // Exactly on the path: the deflection direction is a free choice.
            let obstacles = vec![
                Obstacle {
                    center: nominal.point(60).to_vec(),
                    radius: 10.0,
                },
                Obstacle {
                    center: nominal.point(160).to_vec(),
                    radius: 6.0,
                },
            ];
            let vias = vec![];
            let out = modulate(m.as_ref(), &request(&start, &vias, &obstacles)).unwrap();
            let c = clearance_of(&out, &obstacles);
            assert!(c >= 0.0, "3-D clearance {c}, {:?}", out.warnings);
            assert!(out.trajectory.final_error() < 0.1);
        }
    }
}

#[test]
fn bad_input_gives_clear_errors() {
    let m = IdentityMap::new(2, 1.0).unwrap();
    let ok_obstacle = vec![Obstacle {
        center: vec![50.0, 50.0],
        radius: 5.0,
    }];
    let start = [100.0, 100.0];
    let nan = [f64::NAN, 1.0];
    let err = modulate(&m, &request(&nan, &[], &[])).unwrap_err();
    assert!(
        matches!(err, ModulationError::NotFinite { index: 0, .. }),
        "{err}"
    );
    assert!(err.to_string().contains("start"));
    let err = modulate(&m, &request(&start, &[vec![1.0, 2.0, 3.0]], &[])).unwrap_err();
    assert!(
        matches!(err, ModulationError::Dimension { got: 3, .. })
            && err.to_string().contains("via point 0")
    );
    let err = modulate(&m, &request(&start, &[vec![1.0, f64::INFINITY]], &[])).unwrap_err();
    assert!(matches!(err, ModulationError::NotFinite { index: 1, .. }));
    for radius in [0.0, -3.0, f64::NAN] {
        let obs = vec![
            ok_obstacle[0].clone(),
            Obstacle {
                center: vec![10.0, 10.0],
                radius,
            },
        ];
        let err = modulate(&m, &request(&start, &[], &obs)).unwrap_err();
        assert!(
            matches!(err, ModulationError::BadRadius { index: 1, .. }),
            "{err}"
        );
    }
    let around_start = vec![Obstacle {
        center: vec![98.0, 99.0],
        radius: 5.0,
    }];
    let err = modulate(&m, &request(&start, &[], &around_start)).unwrap_err();
    assert!(
        matches!(err, ModulationError::InsideObstacle { .. }) && err.to_string().contains("start")
    );
    let around_goal = vec![Obstacle {
        center: vec![1.0, 1.0],
        radius: 5.0,
    }];
    let err = modulate(&m, &request(&start, &[], &around_goal)).unwrap_err();
    assert!(err.to_string().contains("goal"), "{err}");
    let err = modulate(&m, &request(&start, &[vec![51.0, 50.0]], &ok_obstacle)).unwrap_err();
    assert!(err.to_string().contains("via point 0"), "{err}");
    // Options.
    let mut req = request(&start, &[], &[]);
    req.options.rollout.dt_s = 0.0;
    assert!(matches!(
        modulate(&m, &req),
        Err(ModulationError::BadOption { field: "dt_s", .. })
    ));
    let mut req = request(&start, &[], &[]);
    req.options.obstacle.gamma = 1.0;
    assert!(matches!(
        modulate(&m, &req),
        Err(ModulationError::BadOption { field: "gamma", .. })
    ));
    // Outside the data region: an error by default, a warning on request.
    let region = DataRegion {
        min: vec![-10.0, -10.0],
        max: vec![120.0, 120.0],
    };
    let vias = vec![vec![130.0, 0.0]];
    let mut req = request(&start, &vias, &[]);
    req.region = Some(&region);
    let err = modulate(&m, &req).unwrap_err();
    assert!(
        matches!(err, ModulationError::OutsideDataRegion { .. })
            && err.to_string().contains("via point 0"),
        "{err}"
    );
    req.options.region_policy = RegionPolicy::Warn;
    let out = modulate(&m, &req).unwrap();
    assert!(
        out.warnings
            .iter()
            .any(|w| w.contains("outside the data region"))
    );
    // 1-D models cannot take obstacles.
    let one = IdentityMap::new(1, 1.0).unwrap();
    let obs = vec![Obstacle {
        center: vec![5.0],
        radius: 1.0,
    }];
    assert!(matches!(
        modulate(&one, &request(&[10.0], &[], &obs)),
        Err(ModulationError::ObstacleDimension { dim: 1 })
    ));
}

#[test]
fn the_reproduce_report_has_the_issue_fields() {
    let shape = crate::lasa::load_shape(
        "GShape",
        &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/lasa"),
    )
    .unwrap();
    let m = CouplingMap::example_2d(50.0, 1.0).unwrap();
    let start = shape.demos[0].pos[0];
    let req = ReproduceRequest {
        starts: vec![[start.x, start.y]],
        via_points: vec![[start.x * 0.5, start.y * 0.5]],
        obstacles: vec![],
        goal: None,
        options: ModulationOptions {
            rollout: RolloutOptions::for_shape(&shape),
            ..ModulationOptions::default()
        },
    };
    let report = reproduce(&m, &shape, &req).unwrap();
    let json = serde_json::to_value(&report).unwrap();
    let t = &json["trajectories"][0];
    for key in [
        "start",
        "points",
        "via_pass_mm",
        "via_unreachable",
        "min_clearance_mm",
    ] {
        assert!(t.get(key).is_some(), "missing {key}");
    }
    assert!(t["min_clearance_mm"].is_null());
    assert_eq!(t["points"].as_array().unwrap().len(), 1000);
    // A start far outside the shape's region is a clear error.
    let far = ReproduceRequest {
        starts: vec![[5000.0, 0.0]],
        ..req.clone()
    };
    assert!(matches!(
        reproduce(&m, &shape, &far),
        Err(ModulationError::OutsideDataRegion { .. })
    ));

    // A new goal: the default starts and the region move with it, the motion ends there.
    let goal = [12.0, -7.0];
    let moved = ReproduceRequest {
        starts: vec![],
        via_points: vec![],
        goal: Some(goal),
        ..req.clone()
    };
    let report = reproduce(&m, &shape, &moved).unwrap();
    let unmoved = reproduce(
        &m,
        &shape,
        &ReproduceRequest {
            goal: None,
            ..moved.clone()
        },
    )
    .unwrap();
    assert_eq!(report.trajectories.len(), shape.demos.len());
    for ((t, u), d) in report
        .trajectories
        .iter()
        .zip(&unmoved.trajectories)
        .zip(&shape.demos)
    {
        assert!((t.start[0] - d.pos[0].x - goal[0]).abs() < 1e-12);
        // The same motion, translated.
        for (p, q) in t.points.iter().zip(&u.points) {
            assert!((p[0] - q[0] - goal[0]).abs() < 1e-9 && (p[1] - q[1] - goal[1]).abs() < 1e-9);
        }
        let last = t.points[t.points.len() - 1];
        let miss = ((last[0] - goal[0]).powi(2) + (last[1] - goal[1]).powi(2)).sqrt();
        assert!(
            (miss - t.final_error_mm).abs() < 1e-9,
            "{miss} vs {}",
            t.final_error_mm
        );
        assert!((miss - u.final_error_mm).abs() < 1e-9);
    }
}

/// The shipped transport skill (whatever `assets/skills/transport` holds today).
fn shipped_transport_skill() -> crate::skill::Skill {
    let dir =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/skills/transport");
    crate::skill::Skill::load(&dir).expect("the shipped transport skill loads")
}

/// The skill's plan through one via point as `Skill::plan` makes it, but with the single
/// straight latent line of eq. (13) (no shaping), in the base frame.
fn unshaped_plan(
    skill: &crate::skill::Skill,
    start: &nalgebra::Vector3<f64>,
    via: &nalgebra::Vector3<f64>,
) -> Trajectory {
    let r = skill.rotation();
    let into = |v: &nalgebra::Vector3<f64>| (r * v).as_slice().to_vec();
    let goal = into(&nalgebra::Vector3::from(
        crate::recording::transport_scene().goal_m,
    ));
    let shifted = GoalShift::new(&skill.motion, &goal).unwrap();
    let dt_s = crate::skill::PLAN_DT_S;
    let samples = crate::skill::plan_samples(skill.meta.duration_s);
    let mut options = ModulationOptions {
        rollout: RolloutOptions { dt_s, samples },
        region_policy: RegionPolicy::Warn,
        ..ModulationOptions::default()
    };
    options.via.shaping = false;
    let start = into(start);
    let vias = [into(via)];
    let mut plan = modulate(
        &shifted,
        &ModulationRequest {
            start: &start,
            via_points: &vias,
            obstacles: &[],
            region: None,
            options,
        },
    )
    .unwrap()
    .trajectory;
    for p in plan.x.chunks_exact_mut(3) {
        let q = r.transpose() * nalgebra::Vector3::new(p[0], p[1], p[2]);
        p.copy_from_slice(q.as_slice());
    }
    plan
}

/// Largest distance of the samples of `plan` from the polyline of `nominal`.
fn largest_deviation(plan: &Trajectory, nominal: &Trajectory) -> f64 {
    (0..plan.len())
        .map(|k| nominal.distance_to(plan.point(k)))
        .fold(0.0, f64::max)
}

/// Issue 11: one via point 5-15 cm beside the nominal transport path bends the plan by at
/// most 1.3 x the via point's own distance from the nominal plan, on both sides and at
/// several places along the path, and the plan passes the via point. (The unshaped
/// eq. (13) line is measured alongside, for the record.)
#[test]
fn a_via_point_beside_the_transport_path_bends_the_plan_by_at_most_its_offset() {
    use nalgebra::Vector3;
    let skill = shipped_transport_skill();
    let scene = crate::recording::transport_scene();
    let start = Vector3::from(scene.start_m);
    let request = |vias: Vec<Vector3<f64>>| crate::skill::PlanRequest {
        start,
        goal: Vector3::from(scene.goal_m),
        via_points: vias,
        obstacles: Vec::new(),
    };
    let nominal = skill
        .plan(&request(Vec::new()))
        .expect("the plan")
        .trajectory;
    // Arc-length positions along the nominal plan.
    let mut arc = vec![0.0];
    for k in 1..nominal.len() {
        let step = dist(nominal.point(k - 1), nominal.point(k));
        arc.push(arc[k - 1] + step);
    }
    let total = *arc.last().unwrap();
    let mut worst: f64 = 0.0;
    let mut rows = Vec::new();
    for fraction in [0.3, 0.5, 0.75] {
        let k = arc.partition_point(|&s| s < fraction * total);
        let on_path = Vector3::from_column_slice(nominal.point(k));
        // Beside the path: horizontal and perpendicular to its local direction.
        let ahead = Vector3::from_column_slice(nominal.point((k + 5).min(nominal.len() - 1)));
        let along = (ahead - on_path).normalize();
        let side = along.cross(&Vector3::z()).normalize();
        for offset_m in [0.05, 0.10, 0.15, -0.05, -0.10, -0.15] {
            let via = on_path + side * offset_m;
            let offset = nominal.distance_to(via.as_slice());
            let plan = skill.plan(&request(vec![via])).expect("the plan");
            let deviation = largest_deviation(&plan.trajectory, &nominal);
            let unshaped = largest_deviation(&unshaped_plan(&skill, &start, &via), &nominal);
            let ratio = deviation / offset;
            rows.push(format!(
                "at {fraction:.2} of the path, offset {offset_m:+.2} m (own distance {offset:.4} m): \
                 pass {:.2} mm, largest deviation {deviation:.4} m = {ratio:.3} x \
                 (unshaped: {:.4} m = {:.3} x)",
                plan.via[0].pass_distance * 1e3,
                unshaped,
                unshaped / offset
            ));
            assert!(plan.via[0].reachable, "{}", rows.last().unwrap());
            assert!(plan.via[0].pass_distance < 2e-3, "{}", rows.last().unwrap());
            worst = worst.max(ratio);
        }
    }
    eprintln!("{}", rows.join("\n"));
    assert!(worst <= 1.3, "worst ratio {worst:.3}:\n{}", rows.join("\n"));
}

/// A map with the finite-time latent law (offset `eps`, latent units).
struct FiniteTime<'a>(&'a dyn LatentMotion, f64);

impl LatentMotion for FiniteTime<'_> {
    fn dim(&self) -> usize {
        self.0.dim()
    }
    fn alpha(&self) -> f64 {
        self.0.alpha()
    }
    fn latent_offset(&self) -> f64 {
        self.1
    }
    fn to_latent(&self, x: &[f64], y: &mut [f64]) {
        self.0.to_latent(x, y)
    }
    fn from_latent(&self, y: &[f64], x: &mut [f64]) {
        self.0.from_latent(y, x)
    }
}

/// Issue 15: with the finite-time law every motion ends *at* the goal, also after via
/// points and around obstacles, where eq. (4) only approaches it; via points are still
/// passed within a micrometre and safety circles kept.
#[test]
fn the_finite_time_law_ends_at_the_goal_with_via_points_and_obstacles() {
    for (name, base) in maps_2d() {
        let start = vec![-140.0, 90.0];
        let eps = 0.05 * norm(&latent(base.as_ref(), &start));
        let m = FiniteTime(base.as_ref(), eps);
        let nominal = rollout(
            &m,
            &start,
            &RolloutOptions {
                dt_s: 0.01,
                samples: 1200,
            },
        )
        .unwrap();
        assert_eq!(nominal.final_error(), 0.0, "{name}: nominal");
        // It follows eq. (5)'s path: the same latent ray, only the clock differs.
        let exponential = rollout(
            base.as_ref(),
            &start,
            &RolloutOptions {
                dt_s: 0.01,
                samples: 1200,
            },
        )
        .unwrap();
        let k = 40;
        let y_ft = latent(&m, nominal.point(k));
        let y_exp = latent(base.as_ref(), exponential.point(k));
        let cos = dot(&y_ft, &y_exp) / (norm(&y_ft) * norm(&y_exp));
        assert!((cos - 1.0).abs() < 1e-9, "{name}: {cos}");

        let via = vec![nominal.point(60)[0] + 6.0, nominal.point(60)[1] - 4.0];
        let vias = [via.clone()];
        let obstacles = [Obstacle {
            center: nominal.point(25).to_vec(),
            radius: 8.0,
        }];
        for (vs, obs) in [
            (&vias[..], &[][..]),
            (&[][..], &obstacles[..]),
            (&vias[..], &obstacles[..]),
        ] {
            let mut req = request(&start, vs, obs);
            req.options.rollout.samples = 2500;
            let out = modulate(&m, &req).unwrap();
            assert_eq!(
                out.trajectory.final_error(),
                0.0,
                "{name}: {} via, {} obstacles",
                vs.len(),
                obs.len()
            );
            for v in &out.via {
                assert!(
                    v.pass_distance < 1e-3,
                    "{name}: via passed at {}",
                    v.pass_distance
                );
            }
            if !obs.is_empty() {
                assert!(clearance_of(&out, obs) >= 0.0, "{name}: {:?}", out.warnings);
            }
        }
    }
}

/// Issue 15: the shipped skill's plans (eq. 4, three demo durations plus the lead) end
/// within 0.5 mm of the goal: nominal, with the scene's via points, around its obstacles,
/// and through a via point 15 cm beside the path.
#[test]
fn the_shipped_skill_plans_end_within_half_a_millimetre_of_the_goal() {
    use nalgebra::Vector3;
    let skill = shipped_transport_skill();
    let scene = crate::recording::transport_scene();
    let start = Vector3::from(scene.start_m);
    let goal = Vector3::from(scene.goal_m);
    let mut requests = vec![
        crate::skill::PlanRequest::from_scene(&scene, start, false),
        crate::skill::PlanRequest::from_scene(&scene, start, true),
    ];
    let nominal = skill.plan(&requests[0]).unwrap().trajectory;
    let mid = Vector3::from_column_slice(nominal.point(nominal.len() / 6));
    requests.push(crate::skill::PlanRequest {
        start,
        goal,
        via_points: vec![mid + Vector3::new(0.0, 0.0, 0.15)],
        obstacles: Vec::new(),
    });
    for (i, request) in requests.iter().enumerate() {
        let plan = skill.plan(request).unwrap();
        let end = plan.trajectory.point(plan.trajectory.len() - 1);
        let error = dist(end, goal.as_slice());
        assert!(
            error < 0.5e-3,
            "request {i}: ends {:.3} mm from the goal",
            error * 1e3
        );
    }
}
