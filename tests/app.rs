//! Headless app tests: the builder every app test uses, and the physics it steps.

use bevy::prelude::*;
use bevy_rapier3d::prelude::*;
use impedance_lfd::app::{headless_app, physics, prime_headless};

#[derive(Resource, Default)]
struct FixedSteps(u32);

fn count_fixed_steps(mut steps: ResMut<FixedSteps>) {
    steps.0 += 1;
}

#[derive(Component)]
struct Probe;

/// A 5 cm ball, free to fall, at `at` (world, m).
fn spawn_probe_ball(app: &mut App, at: Vec3) {
    app.world_mut().spawn((
        Probe,
        Transform::from_translation(at),
        RigidBody::Dynamic,
        Collider::ball(0.05),
    ));
}

fn probe_height(app: &mut App) -> f32 {
    app.world_mut()
        .query_filtered::<&Transform, With<Probe>>()
        .single(app.world())
        .unwrap()
        .translation
        .y
}

/// rapier's TGS solver splits each step into `s = num_solver_iterations` substeps of
/// `h = dt / s`, each a semi-implicit Euler step (v += g h, then x += v h), so a free body
/// falls `g h^2 m (m + 1) / 2` in `n` steps, `m = n s` substeps.
fn rapier_free_fall_m(app: &mut App, steps: f64) -> f64 {
    let substeps = app
        .world_mut()
        .query::<&RapierContextSimulation>()
        .single(app.world())
        .unwrap()
        .integration_parameters
        .num_solver_iterations as f64;
    let h = physics::PHYSICS_DT as f64 / substeps;
    let m = steps * substeps;
    physics::GRAVITY as f64 * h * h * m * (m + 1.0) / 2.0
}

/// Each `update()` of the primed headless app runs exactly `steps_per_update` physics
/// steps, and a free body falls the distance rapier's integration predicts
/// ([`rapier_free_fall_m`]).
#[test]
fn a_dropped_ball_falls_the_distance_physics_predicts() {
    for steps_per_update in [1u32, 10] {
        let mut app = headless_app(steps_per_update);
        app.init_resource::<FixedSteps>()
            .add_systems(FixedUpdate, count_fixed_steps);
        let start = Vec3::new(0.3, 2.0, 0.0);
        spawn_probe_ball(&mut app, start);
        prime_headless(&mut app);
        assert_eq!(
            app.world().resource::<FixedSteps>().0,
            0,
            "first update runs no step"
        );

        let updates = 400 / steps_per_update;
        for _ in 0..updates {
            app.update();
        }
        let n = app.world().resource::<FixedSteps>().0;
        assert_eq!(
            n,
            updates * steps_per_update,
            "one update = {steps_per_update} steps"
        );

        let y = probe_height(&mut app);
        let predicted = rapier_free_fall_m(&mut app, n as f64);
        let dt = physics::PHYSICS_DT as f64;
        let fallen = (start.y - y) as f64;
        // f32 positions: each of the m additions rounds by up to 2^-23 * 2 m.
        assert!(
            (fallen - predicted).abs() < 2e-5,
            "fell {fallen} m in {n} steps, rapier's integration predicts {predicted} m"
        );
        let n = n as f64;
        // Sanity: close to the continuous 1/2 g t^2 as well (differs by g dt t / 2).
        let t = n * dt;
        assert!((fallen - 0.5 * 9.81 * t * t).abs() < 0.01);
    }
}

/// A ball dropped on the table comes to rest on it instead of falling through.
#[test]
fn a_ball_lands_on_the_table() {
    let mut app = headless_app(10);
    spawn_probe_ball(&mut app, Vec3::new(0.3, 0.3, 0.0));
    prime_headless(&mut app);
    for _ in 0..150 {
        app.update();
    }
    let y = probe_height(&mut app);
    assert!(
        (y - 0.05).abs() < 0.01,
        "ball rests at y = {y}, table top is at 0"
    );
}

#[derive(Resource, Default)]
struct RapierRuns(u32);

fn count_rapier_runs(mut runs: ResMut<RapierRuns>) {
    runs.0 += 1;
}

/// rapier's systems run once per update while no dynamic body exists, every physics step
/// once one does, and a ball spawned after a second without one falls the distance
/// rapier's integration predicts ([`rapier_free_fall_m`]) from where it was put.
#[test]
fn rapier_runs_every_step_only_while_a_dynamic_body_exists() {
    let mut app = headless_app(10);
    app.init_resource::<RapierRuns>()
        .add_systems(FixedUpdate, count_rapier_runs.in_set(PhysicsSet::Writeback));
    prime_headless(&mut app);
    for _ in 0..100 {
        app.update();
    }
    assert_eq!(
        app.world().resource::<RapierRuns>().0,
        100,
        "1000 steps without a dynamic body: one rapier sync per update"
    );

    let start = Vec3::new(0.3, 2.0, 0.0);
    spawn_probe_ball(&mut app, start);
    app.world_mut().resource_mut::<RapierRuns>().0 = 0;
    for _ in 0..20 {
        app.update();
    }
    // rapier runs in every step from the one in which the dynamic body appears.
    assert_eq!(app.world().resource::<RapierRuns>().0, 200);
    let fallen = (start.y - probe_height(&mut app)) as f64;
    // The body enters rapier in the first of the 200 steps; the solver may or may not
    // integrate it in that same step.
    let mut predicted = |n: f64| rapier_free_fall_m(&mut app, n);
    let (p200, p199) = (predicted(200.0), predicted(199.0));
    assert!(
        (fallen - p200).abs() < 2e-5 || (fallen - p199).abs() < 2e-5,
        "fell {fallen} m; 200 steps predict {p200} m, 199 predict {p199} m"
    );
}

mod robot {
    //! The arm in the app: the core dynamics stepped at 1 kHz in `FixedUpdate`, the links
    //! mirrored as rapier kinematic bodies, contacts fed back as wrenches.

    use bevy::prelude::*;
    use impedance_lfd::app::frame;
    use impedance_lfd::app::robot::{ArmLink, RobotArm};
    use impedance_lfd::app::state::RobotControl;
    use impedance_lfd::app::{headless_app, prime_headless};
    use impedance_lfd_core::robot::{ControllerKind, PANDA_READY};

    fn run_seconds(app: &mut App, seconds: u32) {
        // 100 physics steps per update: 10 updates per simulated second.
        for _ in 0..seconds * 10 {
            app.update();
        }
    }

    fn tip(app: &mut App) -> Vec3 {
        app.world_mut().resource_mut::<RobotArm>().tip_world()
    }

    /// Under zero-gravity (the default) with no push, the payload-carrying Panda stays at
    /// the ready pose for 1 s of 1 kHz steps, and the link bodies sit where the core's
    /// forward kinematics puts them, converted Z-up -> Y-up: world = (x, z, -y).
    #[test]
    fn the_arm_holds_its_pose_under_zero_gravity_for_one_second() {
        let mut app = headless_app(100);
        prime_headless(&mut app);
        let start = tip(&mut app);
        run_seconds(&mut app, 1);
        let end = tip(&mut app);
        let mut arm = app.world_mut().resource_mut::<RobotArm>();
        assert!(
            (arm.sim.state.time_s - 1.0).abs() < 1e-9,
            "t = {}",
            arm.sim.state.time_s
        );
        assert_eq!(arm.controller().controller_name(), "zero-gravity");
        let drift = arm
            .sim
            .state
            .q
            .iter()
            .zip(&PANDA_READY)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(drift < 1e-6, "joint drift {drift:e} rad");
        assert!(
            (end - start).length() < 1e-5,
            "tip moved {} m",
            (end - start).length()
        );
        assert_eq!(
            arm.contact_points, 0,
            "nothing touches the arm at the ready pose"
        );
        assert_eq!(arm.clip_stats().total(), 0);
        assert!(arm.last_stop.is_none(), "{:?}", arm.last_stop);
        let root = arm.sim.tip_pose().translation.vector;
        assert!((end - Vec3::new(root.x as f32, root.z as f32, -root.y as f32)).length() < 1e-6);
        assert!(end.y > 0.4, "the TCP is above the table: {end}");
        let poses = arm.sim.body_poses().to_vec();
        let mut links = app.world_mut().query::<(&ArmLink, &Transform)>();
        let mut seen = 0;
        for (link, transform) in links.iter(app.world()) {
            if link.body > 0 {
                let expected = frame::pose_to_world(&poses[link.body - 1]);
                assert!((transform.translation - expected.translation).length() < 1e-6);
                seen += 1;
            }
        }
        assert_eq!(seen, 7, "one kinematic body per joint");
    }

    /// Another arm from its URDF (six joints, a gripper with fingers, inconsistent
    /// inertias balanced) replaces the Panda: one kinematic body per joint, at rest at its
    /// ready pose under zero-gravity, the carried object's weight compensated.
    #[test]
    fn another_urdf_arm_holds_its_ready_pose_under_zero_gravity() {
        let path = format!("{}/assets/robots/cad_arm.urdf", env!("CARGO_MANIFEST_DIR"));
        let chain =
            impedance_lfd_core::robot::Chain::from_urdf_file(std::path::Path::new(&path), None)
                .unwrap();
        let mut app = headless_app(100);
        app.insert_resource(RobotArm::for_chain(chain).unwrap());
        prime_headless(&mut app);
        let start = tip(&mut app);
        run_seconds(&mut app, 1);
        let end = tip(&mut app);
        assert!(
            (end - start).length() < 1e-5,
            "tip moved {}",
            (end - start).length()
        );
        let mut arm = app.world_mut().resource_mut::<RobotArm>();
        assert_eq!(arm.sim.chain.name, "cad_arm");
        assert!(arm.sim.chain.payload.is_some());
        assert_eq!(arm.clip_stats().total(), 0);
        assert!(arm.last_stop.is_none(), "{:?}", arm.last_stop);
        let mut links = app.world_mut().query::<&ArmLink>();
        let bodies = links.iter(app.world()).filter(|l| l.body > 0).count();
        assert_eq!(bodies, 6);
    }

    /// Switching live to the fixed-stiffness controller with a target 10 cm away pulls
    /// the TCP there (K = 200 N/m, D = 2 sqrt K), the payload's weight compensated.
    #[test]
    fn the_fixed_controller_pulls_the_end_effector_to_its_target() {
        let mut app = headless_app(100);
        prime_headless(&mut app);
        run_seconds(&mut app, 1);
        let target = tip(&mut app) + Vec3::new(0.05, -0.06, 0.06);
        *app.world_mut().resource_mut::<RobotControl>() = RobotControl {
            kind: ControllerKind::Fixed,
            target_world: Some(target),
            ..RobotControl::default()
        };
        run_seconds(&mut app, 3);
        let end = tip(&mut app);
        let mut arm = app.world_mut().resource_mut::<RobotArm>();
        assert_eq!(arm.controller().controller_name(), "fixed");
        assert!(
            (end - target).length() < 0.005,
            "TCP {end} vs target {target}: {} m",
            (end - target).length()
        );
        assert!(arm.last_stop.is_none(), "{:?}", arm.last_stop);
    }

    /// The fixed controller pulls the TCP 3 cm into the table: the carried box (10 cm
    /// long, centred on the TCP) lands on the table top (y = 0) and rapier's contacts,
    /// fed back as compliant wrenches, hold it there against the controller's pull of
    /// K (0.05 + 0.03) m = 16 N.
    #[test]
    fn the_carried_object_rests_on_the_table_when_pulled_into_it() {
        let mut app = headless_app(100);
        prime_headless(&mut app);
        let start = tip(&mut app);
        let target = Vec3::new(start.x, -0.03, start.z);
        *app.world_mut().resource_mut::<RobotControl>() = RobotControl {
            kind: ControllerKind::Fixed,
            target_world: Some(target),
            ..RobotControl::default()
        };
        run_seconds(&mut app, 4);
        let end = tip(&mut app);
        let arm = app.world().resource::<RobotArm>();
        assert!(arm.contact_points > 0, "the box touches the table");
        assert!(
            (0.04..0.052).contains(&end.y),
            "TCP at y = {} (box bottom at {})",
            end.y,
            end.y - 0.05
        );
        // The table pushes back what the controller's spring pulls: down through the
        // normal force, sideways (where the box landed off the target) through friction
        // inside its cone.
        let f = arm.contact_force_world;
        let pull = 200.0 * (target - end);
        assert!(
            (f.y + pull.y).abs() < 0.3
                && (f.x + pull.x).abs() < 0.3
                && (f.z + pull.z).abs() < 0.3
                && f.xz().length() <= 0.4 * f.y * 1.01,
            "contact force {f} N against a pull of {pull} N"
        );
        // At rest on its face the box is carried by the manifold's four corners and the
        // force is steady (one deepest point per pair rocked between the corners: the
        // normal force chattered by about 1.4 %).
        assert_eq!(arm.contact_points, 4, "four corners on the table");
        let f = arm.contact_force_world;
        run_seconds(&mut app, 3); // the landing's sway has died down
        let mut normal = Vec::new();
        for _ in 0..10 {
            app.update();
            normal.push(app.world().resource::<RobotArm>().contact_force_world.y);
        }
        let (lo, hi) = normal
            .iter()
            .fold((f32::MAX, f32::MIN), |(lo, hi), &v| (lo.min(v), hi.max(v)));
        assert!(
            hi - lo < 1e-3 * f.y,
            "normal force between {lo} and {hi} N from 7 to 8 s"
        );
    }

    /// Friction between the carried box and the table: the fixed controller presses the
    /// box down (`f_n` = K x 8 cm, about 16 N) wherever it lands, then pulls it sideways
    /// from there. A pull inside the cone (`K e < mu f_n`) leaves the box where it is; a
    /// pull outside it drags the box until the pull falls back to the cone, so the box
    /// stops with `K e = mu f_n` and the table holds it with `mu f_n`. A frictionless
    /// table would let the box reach the target in both cases.
    #[test]
    fn the_table_holds_the_box_inside_the_friction_cone_and_lets_it_slide_outside() {
        let mut app = headless_app(100);
        prime_headless(&mut app);
        let start = tip(&mut app);
        let pull_to = |app: &mut App, x: f32, seconds: u32| {
            *app.world_mut().resource_mut::<RobotControl>() = RobotControl {
                kind: ControllerKind::Fixed,
                target_world: Some(Vec3::new(x, -0.03, start.z)),
                ..RobotControl::default()
            };
            run_seconds(app, seconds);
            let end = tip(app);
            let arm = app.world().resource::<RobotArm>();
            (end, arm.contact_force_world, arm.contact_points)
        };
        let (pressed, f, points) = pull_to(&mut app, start.x, 3);
        assert!(points > 0, "the box touches the table");
        let (k, mu) = (200.0, 0.4);
        assert!((14.0..18.0).contains(&f.y), "pressed with {f} N");
        let (held, f, _) = pull_to(&mut app, pressed.x, 2);
        let cone = mu * f.y;

        // 2 cm: 4 N against a cone of about 6.4 N.
        assert!(k * 0.02 < 0.8 * cone);
        let (held_pulled, f, _) = pull_to(&mut app, pressed.x + 0.02, 2);
        // The box gives a little: the stick spring (0.4 mm at 4 N) and the box tilting on
        // its contact springs under the pull's moment; it does not slide.
        assert!(
            (held_pulled.x - held.x).abs() < 2e-3,
            "held: moved {} m under a {} N pull",
            held_pulled.x - held.x,
            k * 0.02
        );
        assert!(f.x.abs() <= mu * f.y * 1.01, "inside the cone: {f}");

        // 6 cm: 12 N, outside the cone.
        let target = pressed.x + 0.06;
        let (slid, f, _) = pull_to(&mut app, target, 3);
        assert!(
            slid.x - held.x > 0.01,
            "slid {} m under a {} N pull",
            slid.x - held.x,
            k * 0.06
        );
        let cone = mu * f.y;
        let pull = k * (target - slid.x);
        assert!(
            (pull - cone).abs() < 0.15 * cone,
            "stopped with the pull {pull} N, the cone is {cone} N"
        );
        assert!(
            (-f.x - cone).abs() < 0.15 * cone,
            "the table holds it back with {} N (cone {cone} N)",
            f.x
        );
    }
}

/// The fixed-step pipeline leaves no two of the simulator's systems with conflicting data
/// access in an undetermined order (Bevy's ambiguity check, on the schedule as the
/// learned mode runs it; rapier's own systems among themselves are rapier's business).
#[test]
fn the_fixed_schedule_orders_every_conflicting_pair_of_our_systems() {
    use bevy::ecs::schedule::ScheduleBuildSettings;
    use impedance_lfd::app::state::ControlMode;
    use impedance_lfd_core::robot::ControllerKind;

    #[derive(Resource, Default)]
    struct Probe(u32);
    fn probe_one(mut probe: ResMut<Probe>) {
        probe.0 += 1;
    }
    fn probe_two(mut probe: ResMut<Probe>) {
        probe.0 *= 2;
    }

    let mut app = headless_app(2);
    app.edit_schedule(FixedUpdate, |schedule| {
        schedule.set_build_settings(ScheduleBuildSettings {
            use_shortnames: false,
            ..default()
        });
    });
    // Two unordered writers of one resource: the check must see them (it is not vacuous).
    app.init_resource::<Probe>().add_systems(
        FixedUpdate,
        (probe_one, probe_two).in_set(impedance_lfd::app::SimSystems::Record),
    );
    prime_headless(&mut app);
    app.world_mut().resource_mut::<ControlMode>().0 = ControllerKind::LearnedAvoid;
    app.update();
    let world = app.world();
    let schedule = world
        .resource::<Schedules>()
        .get(FixedUpdate)
        .expect("the fixed schedule");
    // After the build the systems live in the executable schedule, not the graph.
    let names: std::collections::HashMap<_, String> = schedule
        .systems()
        .expect("the schedule ran")
        .map(|(key, system)| (key, system.name().to_string()))
        .collect();
    let conflicts: Vec<(String, String)> = schedule
        .graph()
        .conflicting_systems()
        .iter()
        .map(|(a, b, on)| {
            let component = |id: &bevy::ecs::component::ComponentId| {
                world.components().get_name(*id).map(|n| n.to_string())
            };
            let on: Vec<_> = on.iter().filter_map(component).collect();
            let (a, b) = (&names[a], &names[b]);
            (format!("{a} and {b} on {on:?}"), format!("{a} {b}"))
        })
        .collect();
    assert!(
        conflicts
            .iter()
            .any(|(_, names)| names.contains("probe_one") && names.contains("probe_two")),
        "the check sees the probe's pair: {conflicts:?}"
    );
    let ambiguous: Vec<&String> = conflicts
        .iter()
        .filter(|(_, names)| names.contains("impedance_lfd"))
        .map(|(pair, _)| pair)
        .collect();
    assert!(
        ambiguous.is_empty(),
        "{} ambiguous pairs:\n{}",
        ambiguous.len(),
        ambiguous
            .iter()
            .map(|p| p.as_str())
            .collect::<Vec<_>>()
            .join("\n")
    );
}

/// The app's modules are layered: no two of them name each other, directly or through
/// others (the composition root, `app/mod.rs`, names every plugin and is left out).
#[test]
fn no_app_module_names_a_module_that_names_it_back() {
    use std::collections::{BTreeMap, BTreeSet};

    let app_dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src/app");
    let mut names: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    let mut files = Vec::new();
    for entry in std::fs::read_dir(&app_dir).unwrap() {
        let path = entry.unwrap().path();
        let module = path.file_stem().unwrap().to_string_lossy().into_owned();
        if path.is_dir() {
            for inner in std::fs::read_dir(&path).unwrap() {
                let inner = inner.unwrap().path();
                // In `dir/mod.rs`, `super::` is the app; in `dir/x.rs`, the module itself.
                let nested = inner.file_name().is_some_and(|n| n != "mod.rs");
                files.push((module.clone(), inner, nested));
            }
        } else if module != "mod" {
            files.push((module, path, false));
        }
    }
    let modules: BTreeSet<String> = files.iter().map(|(m, ..)| m.clone()).collect();
    for (module, path, nested) in &files {
        let text = std::fs::read_to_string(path).unwrap();
        let named = names.entry(module.clone()).or_default();
        // `super::x` in a top-level file and `crate::app::x` anywhere name module x.
        let mut prefixes = vec!["crate::app::"];
        if !nested {
            prefixes.push("super::");
        }
        for prefix in prefixes {
            for (at, _) in text.match_indices(prefix) {
                let rest = &text[at + prefix.len()..];
                let mut words = vec![rest];
                if let Some(group) = rest.strip_prefix('{') {
                    let end = group.find('}').unwrap_or(group.len());
                    words = group[..end].split(',').map(str::trim).collect();
                }
                for word in words {
                    let name: String = word
                        .chars()
                        .take_while(|c| c.is_ascii_lowercase() || *c == '_')
                        .collect();
                    if name != *module && modules.contains(&name) {
                        named.insert(name);
                    }
                }
            }
        }
    }
    // Depth-first search for a cycle.
    fn reaches(
        from: &str,
        target: &str,
        names: &BTreeMap<String, BTreeSet<String>>,
        seen: &mut BTreeSet<String>,
    ) -> bool {
        names.get(from).into_iter().flatten().any(|next| {
            next == target || (seen.insert(next.clone()) && reaches(next, target, names, seen))
        })
    }
    let cycles: Vec<&String> = names
        .keys()
        .filter(|m| reaches(m, m, &names, &mut BTreeSet::new()))
        .collect();
    assert!(
        cycles.is_empty(),
        "modules in a naming cycle: {cycles:?}; {names:#?}"
    );
}
