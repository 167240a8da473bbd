//! ECS tests of the teleoperation plugins on the headless builder: input -> intent ->
//! force for each source and channel, clipping, the scripted human's formula, recording
//! round trip and crash safety, replay, and scene editing by simulated clicks.
//!
//! The end effector is whatever writes `EndEffectorState` (the robot plugin, or nothing
//! here); the tests read the state each source saw and compare the force with the formula
//! evaluated independently on it, so they hold whether or not the arm moves.

use std::path::PathBuf;

use bevy::input::ButtonState;
use bevy::input::keyboard::{Key, KeyboardInput};
use bevy::input::mouse::MouseButtonInput;
use bevy::prelude::*;
use impedance_lfd::app::frame::{base_from_world, base_vector_from_world, world_from_base};
use impedance_lfd::app::human::Replay;
use impedance_lfd::app::human::{
    KeyboardHand, MouseDrag, MouseSpring, TimedWaypoint, VirtualHuman, spring_force,
};
use impedance_lfd::app::recording::{Recorder, RecordingSystems, recover_stale_recordings};
use impedance_lfd::app::scene_edit::{
    SceneEditor, SceneItem, SceneTool, load_scene, save_scene, transport_scene,
};
use impedance_lfd::app::state::{
    EndEffectorState, ForceSource, HumanChannel, HumanEffort, HumanIntent, JointState, PointerRay,
    SceneLayout,
};
use impedance_lfd::app::{SimSystems, headless_app, prime_headless};
use impedance_lfd_core::fsutil::scratch_dir;
use impedance_lfd_core::recording::{
    FLUSH_INTERVAL, load_recording, read_samples, recover_partial,
};

mod common;
use common::teaching::{
    TAKE_SWINGS_M, check_key_take, check_taught_skill_in_sim, check_two_person_take,
    measure_learned_run, take_legs,
};

const DT: f64 = 0.001;

fn key_message(key_code: KeyCode, logical_key: Key, state: ButtonState) -> KeyboardInput {
    KeyboardInput {
        key_code,
        logical_key,
        state,
        text: None,
        repeat: false,
        window: Entity::PLACEHOLDER,
    }
}

/// Presses and releases a key through the input messages, as a window would.
fn tap_key(app: &mut App, key_code: KeyCode, logical_key: Key) {
    app.world_mut().write_message(key_message(
        key_code,
        logical_key.clone(),
        ButtonState::Pressed,
    ));
    app.update();
    app.world_mut()
        .write_message(key_message(key_code, logical_key, ButtonState::Released));
    app.update();
}

fn mouse(app: &mut App, state: ButtonState) {
    app.world_mut().write_message(MouseButtonInput {
        button: MouseButton::Left,
        state,
        window: Entity::PLACEHOLDER,
    });
}

fn keys(app: &mut App) -> Mut<'_, ButtonInput<KeyCode>> {
    app.world_mut().resource_mut::<ButtonInput<KeyCode>>()
}

fn intent(app: &App) -> HumanIntent {
    app.world().resource::<HumanIntent>().clone()
}

fn assert_close(a: Vec3, b: Vec3, tolerance: f32, what: &str) {
    assert!(
        a.distance(b) <= tolerance,
        "{what}: {a} vs {b} (tolerance {tolerance})"
    );
}

/// The spring of the keyboard's hand on the end effector the source saw.
fn hand_spring(app: &App, hand: Vec3, seen: &EndEffectorState) -> Vec3 {
    let spring = app.world().resource::<MouseSpring>().clone();
    spring_force(
        spring.stiffness_n_per_m,
        spring.effective_mass_kg,
        hand,
        seen.position,
        seen.velocity,
    )
}

/// A held key moves the keyboard's hand at the set speed along its base-frame axis
/// (Right = +y, Up = +x, PageUp = +z; two keys keep the speed, opposite ones cancel);
/// the hand pulls the grip through the mouse's spring, on the teacher channel; after
/// release it holds still, then lets go.
#[test]
fn held_keys_move_the_hand_at_the_set_speed_along_the_base_axes() {
    let mut app = headless_app(1);
    prime_headless(&mut app);
    let speed = app.world().resource::<KeyboardHand>().speed_m_per_s;
    let start = app.world().resource::<EndEffectorState>().position;
    let base = |v: [f64; 3]| impedance_lfd::app::frame::world_vector_from_base(v);
    keys(&mut app).press(KeyCode::ArrowRight);
    let steps = 20;
    for _ in 0..steps - 1 {
        app.update();
    }
    // The sources of the last step see the end effector the step before published.
    let seen = app.world().resource::<EndEffectorState>().clone();
    app.update();
    let hand = app.world().resource::<KeyboardHand>().target.unwrap();
    assert_close(
        hand - start,
        base([0.0, 1.0, 0.0]) * speed * steps as f32 * DT as f32,
        1e-5,
        "right arrow moves the hand along base +y",
    );
    let i = intent(&app);
    assert_eq!(i.source, ForceSource::Keyboard);
    assert_eq!(i.active_channel, HumanChannel::Teacher);
    assert_close(
        i.teacher_force,
        hand_spring(&app, hand, &seen),
        1e-3,
        "spring",
    );
    assert_eq!(i.partner_force, Vec3::ZERO);

    // Two axes at once keep the speed; the opposite key cancels one.
    keys(&mut app).press(KeyCode::ArrowUp);
    app.update();
    let moved = app.world().resource::<KeyboardHand>().target.unwrap() - hand;
    let diagonal = base([1.0, 1.0, 0.0]).normalize() * speed * DT as f32;
    assert_close(moved, diagonal, 1e-6, "right + up");
    keys(&mut app).press(KeyCode::ArrowDown);
    let before = app.world().resource::<KeyboardHand>().target.unwrap();
    app.update();
    let moved = app.world().resource::<KeyboardHand>().target.unwrap() - before;
    assert_close(
        moved,
        base([0.0, 1.0, 0.0]) * speed * DT as f32,
        1e-6,
        "cancel",
    );
    keys(&mut app).release_all();
    keys(&mut app).press(KeyCode::PageUp);
    let before = app.world().resource::<KeyboardHand>().target.unwrap();
    app.update();
    let moved = app.world().resource::<KeyboardHand>().target.unwrap() - before;
    assert_close(
        moved,
        base([0.0, 0.0, 1.0]) * speed * DT as f32,
        1e-6,
        "page up",
    );

    // Released: the hand holds still for its hold time, then lets go.
    keys(&mut app).release_all();
    let held = app.world().resource::<KeyboardHand>().target.unwrap();
    for _ in 0..(KeyboardHand::HOLD_AFTER_RELEASE_S * 1000.0) as usize - 5 {
        app.update();
    }
    assert_eq!(app.world().resource::<KeyboardHand>().target, Some(held));
    for _ in 0..10 {
        app.update();
    }
    assert_eq!(app.world().resource::<KeyboardHand>().target, None);
    app.update();
    let i = intent(&app);
    assert_eq!(i.teacher_force, Vec3::ZERO);
    assert_eq!(i.source, ForceSource::None);
}

/// The runaway of a constant key force is gone: holding Right for 3 s in zero-gravity
/// moves the grip steadily at the hand's speed (0.1 m/s) along base +y, never faster,
/// and after the keys are released the arm settles and stays (a frictionless arm that
/// the hand lets go of at rest).
#[test]
fn a_held_key_moves_the_zero_gravity_arm_steadily_and_it_settles_after_release() {
    let mut app = headless_app(100);
    prime_headless(&mut app);
    let speed = app.world().resource::<KeyboardHand>().speed_m_per_s;
    let start = app.world().resource::<EndEffectorState>().position;
    keys(&mut app).press(KeyCode::ArrowRight);
    let along = impedance_lfd::app::frame::world_vector_from_base([0.0, 1.0, 0.0]);
    let mut peak_speed = 0.0f32;
    for _ in 0..30 {
        app.update();
        let v = app.world().resource::<EndEffectorState>().velocity;
        peak_speed = peak_speed.max(v.length());
    }
    let ee = app.world().resource::<EndEffectorState>().clone();
    let travelled = (ee.position - start).dot(along);
    assert!(
        (travelled - 3.0 * speed).abs() < 0.03,
        "3 s at {speed} m/s moved the grip {travelled} m"
    );
    assert!(peak_speed < 1.3 * speed, "peak speed {peak_speed} m/s");
    assert_eq!(
        ee.f_e,
        Vec3::ZERO,
        "the teacher's hand is not on the sensor"
    );
    keys(&mut app).release_all();
    for _ in 0..10 {
        app.update();
    }
    let settled = app.world().resource::<EndEffectorState>().clone();
    assert!(settled.velocity.length() < 0.01, "{}", settled.velocity);
    for _ in 0..10 {
        app.update();
    }
    let later = app.world().resource::<EndEffectorState>().position;
    assert!(
        later.distance(settled.position) < 0.01,
        "it crept {}",
        later.distance(settled.position)
    );
}

#[test]
fn tab_switches_the_keyboard_to_the_partner_channel_and_back() {
    let mut app = headless_app(1);
    prime_headless(&mut app);
    tap_key(&mut app, KeyCode::Tab, Key::Tab);
    assert_eq!(intent(&app).active_channel, HumanChannel::Partner);

    keys(&mut app).press(KeyCode::ArrowDown);
    for _ in 0..10 {
        app.update();
    }
    let i = intent(&app);
    assert!(i.partner_force.length() > 0.0, "partner push");
    assert_eq!(
        i.teacher_force,
        Vec3::ZERO,
        "the teacher channel stays free"
    );
    keys(&mut app).release_all();

    tap_key(&mut app, KeyCode::Tab, Key::Tab);
    assert_eq!(intent(&app).active_channel, HumanChannel::Teacher);
}

#[test]
fn an_absurd_keyboard_spring_is_clipped_once_per_step_and_counted() {
    let steps = 5;
    let mut app = headless_app(steps);
    prime_headless(&mut app);
    keys(&mut app).press(KeyCode::ArrowLeft);
    app.update();
    // A hand 0.1 m ahead on a spring of 1e5 N/m asks for far more than the clip.
    app.world_mut()
        .resource_mut::<MouseSpring>()
        .stiffness_n_per_m = 1e5;
    app.world_mut().resource_mut::<KeyboardHand>().target = Some(
        app.world().resource::<EndEffectorState>().position
            + impedance_lfd::app::frame::world_vector_from_base([0.0, -0.1, 0.0]),
    );
    let before = intent(&app).clipped_count;
    app.update();
    let i = intent(&app);
    assert!(
        (i.teacher_force.length() - HumanIntent::MAX_FORCE_N).abs() < 1e-2,
        "clipped to {}",
        i.teacher_force.length()
    );
    assert_eq!(
        i.clipped_count - before,
        steps as u64,
        "one clip per physics step"
    );
    assert!(i.max_requested_n > 1000.0);
}

/// The minimum-jerk point between `a` and `b` at fraction `u`, written out independently
/// of the app's implementation: `a + (b - a) (6 u^5 - 15 u^4 + 10 u^3)`.
fn minimum_jerk_reference(a: Vec3, b: Vec3, u: f64) -> Vec3 {
    let s = 6.0 * u.powi(5) - 15.0 * u.powi(4) + 10.0 * u.powi(3);
    a + (b - a) * s as f32
}

#[test]
fn the_virtual_human_pushes_with_its_arm_impedance_toward_the_intended_path() {
    let mut app = headless_app(1);
    let a = Vec3::new(0.45, 0.3, 0.3);
    let b = Vec3::new(0.45, 0.3, -0.3);
    let (k_h, d_h) = (150.0_f32, 20.0_f32);
    app.insert_resource(VirtualHuman::new(
        vec![
            TimedWaypoint {
                t_s: 0.0,
                position: a,
            },
            TimedWaypoint {
                t_s: 0.2,
                position: b,
            },
        ],
        k_h,
        d_h,
        HumanChannel::Partner,
    ));
    prime_headless(&mut app);
    {
        // Without an arm the end effector stays where it is told to be.
        let mut ee = app.world_mut().resource_mut::<EndEffectorState>();
        ee.position = Vec3::new(0.4, 0.32, 0.25);
        ee.velocity = Vec3::new(0.0, 0.0, -0.1);
    }
    let mut checked = 0;
    for step in 0..300 {
        let seen = app.world().resource::<EndEffectorState>().clone();
        app.update();
        let t = step as f64 * DT;
        let desired = if t >= 0.2 {
            b
        } else {
            minimum_jerk_reference(a, b, t / 0.2)
        };
        let expected = k_h * (desired - seen.position) - d_h * seen.velocity;
        let i = intent(&app);
        assert_eq!(i.source, ForceSource::Script);
        assert_eq!(i.teacher_force, Vec3::ZERO);
        if expected.length() < HumanIntent::MAX_FORCE_N {
            assert_close(i.partner_force, expected, 1e-3, &format!("t = {t}"));
            checked += 1;
        }
    }
    assert!(checked > 100, "only {checked} steps were below the clip");
    let human = app.world().resource::<VirtualHuman>();
    assert!((human.elapsed_s - 0.3).abs() < 1e-9);
    assert!(human.finished());
}

/// The mouse spring, applied alone to a free point mass, is critically damped: the mass
/// released at rest 0.1 m from the target follows `e(t) = e0 (1 + w t) exp(-w t)` with
/// `w = sqrt(k / m)`, and never overshoots.
#[test]
fn the_mouse_spring_is_critically_damped_on_its_effective_mass() {
    let spring = MouseSpring::default();
    let (k, m) = (spring.stiffness_n_per_m, spring.effective_mass_kg);
    let target = Vec3::new(0.3, 0.5, 0.0);
    let e0 = 0.1_f32;
    let mut p = target + Vec3::X * e0;
    let mut v = Vec3::ZERO;
    let h = 1e-5_f32;
    let w = (k / m).sqrt();
    for step in 1..=100_000 {
        let a = spring_force(k, m, target, p, v) / m;
        v += a * h;
        p += v * h;
        let t = step as f32 * h;
        let exact = e0 * (1.0 + w * t) * (-w * t).exp();
        let e = p.x - target.x;
        assert!(e > -1e-6, "overshoot at t = {t}: {e}");
        assert!((e - exact).abs() < 2e-4, "t = {t}: {e} vs {exact}");
        assert!((p.y - target.y).abs() < 1e-7 && p.z.abs() < 1e-7);
    }
}

/// A camera looking along `forward` with the cursor on the end effector, and a left
/// press there (one update); returns the cursor ray through a point for that camera.
fn press_on_grip(app: &mut App, forward: Vec3) -> impl Fn(Vec3) -> Ray3d + use<> {
    let ray_through = move |p: Vec3| Ray3d::new(p - forward * 2.0, Dir3::new(forward).unwrap());
    let ee = app.world().resource::<EndEffectorState>().position;
    app.world_mut().insert_resource(PointerRay {
        ray: Some(ray_through(ee)),
        camera_forward: Some(forward),
    });
    mouse(app, ButtonState::Pressed);
    app.update();
    ray_through
}

/// A drag started without Shift moves the target on the horizontal plane through the
/// grabbed point: a cursor ray from above and in front lands at the grip's height.
#[test]
fn dragging_without_shift_moves_the_target_on_the_horizontal_plane_of_the_grip() {
    let mut app = headless_app(1);
    prime_headless(&mut app);
    let ee = app.world().resource::<EndEffectorState>().position;
    let forward = Vec3::new(0.0, -1.0, -1.0).normalize();
    let ray_through = press_on_grip(&mut app, forward);
    // The cursor ray passes 0.1 m right of and 0.05 m above a point 0.2 m further away.
    let aim = ee + Vec3::new(0.1, 0.05, -0.2);
    app.world_mut().resource_mut::<PointerRay>().ray = Some(ray_through(aim));
    app.update();
    let grab = app.world().resource::<MouseDrag>().grab.unwrap();
    assert_eq!(grab.plane_normal, Vec3::Y);
    assert!(
        (grab.target.y - ee.y).abs() < 1e-5,
        "height {} vs {}",
        grab.target.y,
        ee.y
    );
    // Where the ray through `aim` meets the plane y = ee.y: 0.05 m further along it.
    let expected = aim + forward * (0.05 / -forward.y);
    assert_close(grab.target, expected, 1e-4, "target on the table plane");
    mouse(&mut app, ButtonState::Released);
    app.update();
}

#[test]
fn dragging_the_end_effector_with_shift_pulls_it_toward_the_cursor_on_a_camera_facing_plane() {
    let mut app = headless_app(1);
    prime_headless(&mut app);
    keys(&mut app).press(KeyCode::ShiftLeft);
    let ee = app.world().resource::<EndEffectorState>().position;
    // The camera looks along -Z; the cursor ray passes through the end effector.
    let ray_through = press_on_grip(&mut app, Vec3::NEG_Z);
    // The cursor moves 0.1 m right and 0.05 m up; the target stays on the plane z = ee.z.
    let cursor = ee + Vec3::new(0.1, 0.05, 0.7);
    app.world_mut().resource_mut::<PointerRay>().ray = Some(ray_through(cursor));
    app.update();
    // A moving end effector (unless an arm overwrites it), so the damping term counts.
    app.world_mut().resource_mut::<EndEffectorState>().velocity = Vec3::new(0.2, -0.1, 0.05);
    let spring = app.world().resource::<MouseSpring>().clone();
    let target = Vec3::new(cursor.x, cursor.y, ee.z);
    for _ in 0..5 {
        let seen = app.world().resource::<EndEffectorState>().clone();
        app.update();
        let critical = 2.0 * (spring.stiffness_n_per_m * spring.effective_mass_kg).sqrt();
        let expected =
            spring.stiffness_n_per_m * (target - seen.position) - critical * seen.velocity;
        let i = intent(&app);
        assert_eq!(i.source, ForceSource::Mouse);
        assert_close(i.teacher_force, expected, 1e-3, "spring force");
    }
    mouse(&mut app, ButtonState::Released);
    app.update();
    app.update();
    let i = intent(&app);
    assert_eq!(i.teacher_force, Vec3::ZERO, "released");
    assert_eq!(i.source, ForceSource::None);
}

// ---------------------------------------------------------------------------------------
// Recording

/// A scripted end effector (used only while nothing else writes one): a known motion and
/// a known wrist force, plus a 7-joint state.
#[derive(Resource, Default)]
struct ScriptedArm {
    steps: u64,
}

fn drive_end_effector(
    mut arm: ResMut<ScriptedArm>,
    mut ee: ResMut<EndEffectorState>,
    mut joints: ResMut<JointState>,
) {
    let t = arm.steps as f32 * DT as f32;
    arm.steps += 1;
    ee.position = Vec3::new(0.4 + 0.1 * t, 0.3 + 0.05 * t * t, -0.1);
    ee.velocity = Vec3::new(0.1, 0.1 * t, 0.0);
    ee.f_e = Vec3::new(3.0, 4.0 * (5.0 * t).cos(), 0.0);
    joints.q = (0..7).map(|j| j as f64 * 0.1 + t as f64).collect();
    joints.qd = vec![1.0; 7];
    joints.tau = (0..7).map(|j| -(j as f64)).collect();
}

/// What the recorder saw in each physics step (read after it, so it is the same state).
#[derive(Resource, Default)]
struct Seen {
    steps: Vec<(EndEffectorState, JointState, Vec3)>,
}

fn log_what_the_recorder_saw(
    ee: Res<EndEffectorState>,
    joints: Res<JointState>,
    intent: Res<HumanIntent>,
    mut seen: ResMut<Seen>,
) {
    seen.steps
        .push((ee.clone(), joints.clone(), intent.teacher_force));
}

fn recording_app(dir: PathBuf, steps_per_update: u32) -> App {
    let mut app = headless_app(steps_per_update);
    app.insert_resource(Recorder::new(dir, 100.0))
        .init_resource::<ScriptedArm>()
        .init_resource::<Seen>()
        .add_systems(
            FixedUpdate,
            (
                drive_end_effector
                    .in_set(SimSystems::Record)
                    .before(RecordingSystems::Sample),
                log_what_the_recorder_saw
                    .in_set(SimSystems::Record)
                    .after(RecordingSystems::Sample),
            ),
        );
    prime_headless(&mut app);
    app
}

fn assert_close3(a: [f64; 3], b: [f64; 3], tolerance: f64, what: &str) {
    for i in 0..3 {
        assert!(
            (a[i] - b[i]).abs() <= tolerance,
            "{what}: {a:?} vs {b:?} (tolerance {tolerance})"
        );
    }
}

/// Checks recorded samples against the per-step log, `first_step` being the step at which
/// the recording started: sample `i` is step `first_step + 10 i`.
fn check_samples_against_log(
    samples: &[impedance_lfd_core::recording::RecordingSample],
    seen: &Seen,
    first_step: usize,
) {
    for (i, s) in samples.iter().enumerate() {
        let step = first_step + 10 * i;
        let (ee, joints, teacher) = &seen.steps[step];
        assert!((s.t_s - i as f64 * 0.01).abs() < 1e-12, "t of sample {i}");
        assert_close3(s.x, base_from_world(ee.position), 1e-7, "x");
        assert_close3(s.xd, base_vector_from_world(ee.velocity), 1e-7, "xd");
        assert_close3(s.f_e, base_vector_from_world(ee.f_e), 1e-6, "f_e");
        assert_close3(
            s.f_teacher,
            base_vector_from_world(*teacher),
            1e-6,
            "f_teacher",
        );
        // xdd: the backward difference of the velocity over one physics step (zero at the
        // first sample, which has no previous step).
        let xdd = if i == 0 {
            [0.0; 3]
        } else {
            let before = base_vector_from_world(seen.steps[step - 1].0.velocity);
            let now = base_vector_from_world(ee.velocity);
            [0, 1, 2].map(|k| (now[k] - before[k]) / DT)
        };
        assert_close3(s.xdd, xdd, 1e-3, &format!("xdd of sample {i}"));
        assert_eq!(s.q, joints.q);
        assert_eq!(s.qd, joints.qd);
        assert_eq!(s.tau, joints.tau);
        assert_eq!(s.mode, "zero-gravity");
    }
}

#[test]
fn a_recording_started_and_stopped_with_r_round_trips_and_replays_its_forces() {
    let dir = scratch_dir("teleop-roundtrip").unwrap();
    let mut app = recording_app(dir.clone(), 1);
    keys(&mut app).press(KeyCode::ArrowRight);
    app.update();
    // R starts the recording in this frame's Update, after this frame's physics step.
    tap_key(&mut app, KeyCode::KeyR, Key::Character("r".into()));
    // The first recorded step is the one of the release frame, the last one logged.
    let first_step = app.world().resource::<Seen>().steps.len() - 1;
    assert!(app.world().resource::<Recorder>().is_recording());
    for _ in 0..248 {
        app.update();
    }
    tap_key(&mut app, KeyCode::KeyR, Key::Character("r".into()));
    keys(&mut app).release_all();
    let recorder = app.world().resource::<Recorder>();
    assert!(!recorder.is_recording());
    let csv = recorder.last_saved.clone().expect("a recording was saved");
    assert_eq!(csv, dir.join("demo-001.csv"));
    assert!(!dir.join("demo-001.csv.part").exists());

    let recording = load_recording(&csv).unwrap();
    let seen = app.world().resource::<Seen>();
    let recorded_steps = seen.steps.len() - first_step - 1;
    assert_eq!(recording.samples.len(), recorded_steps.div_ceil(10));
    assert!(recording.samples.len() >= 25);
    assert_eq!(recording.sidecar.joints, 7);
    assert_eq!(recording.sidecar.mode, "zero-gravity");
    assert_eq!(recording.sidecar.rate_hz, 100.0);
    assert_eq!(recording.sidecar.scene, transport_scene());
    check_samples_against_log(&recording.samples, seen, first_step);
    let pushed = recording.samples[3].f_teacher;
    assert!(
        pushed.iter().map(|f| f * f).sum::<f64>().sqrt() > 0.1,
        "the key push was recorded: {pushed:?}"
    );

    // Replay: the recorded forces come back as the human's intent (once the keyboard's
    // hand has let go).
    for _ in 0..(KeyboardHand::HOLD_AFTER_RELEASE_S * 1000.0) as usize + 10 {
        app.update();
    }
    app.world_mut().resource_mut::<Replay>().play(&csv).unwrap();
    for i in 0..20 {
        app.update();
        let intent = intent(&app);
        assert_eq!(intent.source, ForceSource::Replay, "step {i}");
        let t = i as f64 * DT;
        let (a, b) = (&recording.samples[i / 10], &recording.samples[i / 10 + 1]);
        let u = (t - a.t_s) / (b.t_s - a.t_s);
        let teacher = [0, 1, 2].map(|k| a.f_teacher[k] + (b.f_teacher[k] - a.f_teacher[k]) * u);
        assert_close(
            intent.teacher_force,
            impedance_lfd::app::frame::world_vector_from_base(teacher),
            1e-3,
            "replayed teacher",
        );
        let f_e = [0, 1, 2].map(|k| a.f_e[k] + (b.f_e[k] - a.f_e[k]) * u);
        let world = impedance_lfd::app::frame::world_vector_from_base(f_e);
        assert_close(intent.partner_force, world, 1e-4, "replayed f_e");
    }
}

#[test]
fn a_killed_recording_keeps_every_sample_up_to_its_last_flush() {
    let dir = scratch_dir("teleop-crash").unwrap();
    let mut app = recording_app(dir.clone(), 10);
    let joints = 7;
    {
        let world = app.world_mut();
        let scene = world.resource::<SceneLayout>().scene.clone();
        let mut recorder = world.resource_mut::<Recorder>();
        recorder
            .start("killed", joints, "zero-gravity", "script", &scene)
            .unwrap();
    }
    let first_step = app.world().resource::<Seen>().steps.len();
    for _ in 0..5 {
        app.update();
    }
    // Let the flush interval pass, so the next sample flushes everything before it.
    std::thread::sleep(FLUSH_INTERVAL + std::time::Duration::from_millis(20));
    app.update();
    let flushed = app.world().resource::<Recorder>().samples();
    assert_eq!(flushed, 6, "one sample per update of 10 steps");
    for _ in 0..3 {
        app.update();
    }
    let written = app.world().resource::<Recorder>().samples();
    let (writer, sidecar) = app
        .world_mut()
        .resource_mut::<Recorder>()
        .abandon()
        .unwrap();
    let part = writer.partial_path().to_owned();
    // A crash: the buffered tail never reaches the file.
    std::mem::forget(writer);
    let on_disk = read_samples(&part, joints, true).unwrap();
    assert!(
        on_disk.len() >= flushed && on_disk.len() <= written,
        "{} samples on disk, {flushed} flushed, {written} written",
        on_disk.len()
    );

    let csv = recover_partial(&part, sidecar).unwrap();
    assert!(!part.exists());
    let recovered = load_recording(&csv).unwrap();
    assert_eq!(recovered.samples, on_disk);
    assert_eq!(recovered.sidecar.samples, on_disk.len());
    assert_eq!(recovered.sidecar.source, "script");
    check_samples_against_log(
        &recovered.samples,
        app.world().resource::<Seen>(),
        first_step,
    );

    // A second killed recording, left for the next start of the app to find.
    let scene = app.world().resource::<SceneLayout>().scene.clone();
    app.world_mut()
        .resource_mut::<Recorder>()
        .start("left-behind", joints, "zero-gravity", "keyboard", &scene)
        .unwrap();
    for _ in 0..4 {
        app.update();
    }
    let (mut writer, _) = app
        .world_mut()
        .resource_mut::<Recorder>()
        .abandon()
        .unwrap();
    writer.flush().unwrap();
    std::mem::forget(writer);
    let (found, failed) = recover_stale_recordings(&dir, &scene);
    assert!(failed.is_empty(), "{failed:?}");
    assert_eq!(found, vec![dir.join("left-behind.csv")]);
    let left = load_recording(&found[0]).unwrap();
    assert_eq!(left.samples.len(), 4);
    assert_eq!(left.sidecar.joints, joints);
    assert!((left.sidecar.rate_hz - 100.0).abs() < 1e-9);
    assert_eq!(left.sidecar.mode, "zero-gravity");
    assert_eq!(left.sidecar.source, "recovered");
}

#[test]
fn the_effort_is_the_time_integral_of_the_wrist_force() {
    let dir = scratch_dir("teleop-effort").unwrap();
    let mut app = recording_app(dir, 10);
    for _ in 0..30 {
        app.update();
    }
    let seen = app.world().resource::<Seen>();
    let expected: f64 = seen
        .steps
        .iter()
        .map(|s| s.0.f_e.length() as f64 * DT)
        .sum();
    let effort = app.world().resource::<HumanEffort>();
    assert!((effort.elapsed_s - 0.3).abs() < 1e-9);
    assert!(
        (effort.effort_ns - expected).abs() < 1e-9,
        "{} vs {expected}",
        effort.effort_ns
    );
    assert!(expected > 1.0, "the scripted wrist force is about 3-5 N");
}

// ---------------------------------------------------------------------------------------
// Scene editing

fn ray_down_at(x: f32, z: f32) -> PointerRay {
    PointerRay {
        ray: Some(Ray3d::new(Vec3::new(x, 2.0, z), Dir3::NEG_Y)),
        camera_forward: Some(Vec3::NEG_Y),
    }
}

#[test]
fn clicking_the_table_places_an_obstacle_dragging_moves_it_delete_removes_it() {
    let mut app = headless_app(1);
    prime_headless(&mut app);
    let layout = app.world().resource::<SceneLayout>().clone();
    assert_eq!(
        layout.scene,
        transport_scene(),
        "the app starts with the transport task"
    );
    let revision = layout.revision;
    let height = app.world().resource::<SceneEditor>().placement_height_m;
    assert_eq!(
        app.world().resource::<SceneEditor>().tool,
        SceneTool::Obstacle
    );

    app.world_mut().insert_resource(ray_down_at(0.3, 0.4));
    mouse(&mut app, ButtonState::Pressed);
    app.update();
    let layout = app.world().resource::<SceneLayout>().clone();
    assert_eq!(layout.revision, revision + 1, "a click bumps the revision");
    assert_eq!(layout.scene.obstacles.len(), 2);
    let placed = layout.scene.obstacles[1].clone();
    // World (0.3, 0, 0.4) on the table is base (0.3, -0.4, 0), lifted by the height.
    assert_close3(placed.center_m, [0.3, -0.4, height], 1e-6, "placed");
    assert!(placed.safety_radius_m > placed.radius_m);

    // Held and moved: the obstacle follows at its height.
    app.world_mut().insert_resource(ray_down_at(0.35, 0.45));
    app.update();
    let layout = app.world().resource::<SceneLayout>().clone();
    assert_eq!(layout.revision, revision + 2);
    assert_close3(
        layout.scene.obstacles[1].center_m,
        [0.35, -0.45, height],
        1e-6,
        "dragged",
    );
    // Off the table it stays where it was.
    app.world_mut().insert_resource(ray_down_at(3.0, 0.45));
    app.update();
    let layout = app.world().resource::<SceneLayout>().clone();
    assert_eq!(layout.revision, revision + 2);
    mouse(&mut app, ButtonState::Released);
    app.update();

    // Hover it and press Delete.
    app.world_mut().insert_resource(ray_down_at(0.35, 0.45));
    app.update();
    assert_eq!(
        app.world().resource::<SceneEditor>().hovered,
        Some(SceneItem::Obstacle(1))
    );
    tap_key(&mut app, KeyCode::Delete, Key::Delete);
    let layout = app.world().resource::<SceneLayout>().clone();
    assert_eq!(layout.revision, revision + 3);
    assert_eq!(layout.scene.obstacles.len(), 1);

    // G then a click moves the goal.
    tap_key(&mut app, KeyCode::KeyG, Key::Character("g".into()));
    app.world_mut().insert_resource(ray_down_at(0.6, -0.2));
    mouse(&mut app, ButtonState::Pressed);
    app.update();
    mouse(&mut app, ButtonState::Released);
    app.update();
    let layout = app.world().resource::<SceneLayout>().clone();
    assert_eq!(layout.revision, revision + 4);
    assert_close3(layout.scene.goal_m, [0.6, 0.2, height], 1e-6, "goal");
}

/// A headless app in `learned-avoid` with the shipped skill, one update after the switch
/// (the drawn plan on the frame's thread, or on the worker thread as in the window).
fn learned_avoid_app(plan_in_background: bool) -> App {
    use impedance_lfd::app::skill::PlanInBackground;
    use impedance_lfd::app::state::ControlMode;
    use impedance_lfd_core::robot::ControllerKind;

    let mut app = headless_app(10);
    app.insert_resource(PlanInBackground(plan_in_background));
    prime_headless(&mut app);
    arm_at_the_scenes_start(&mut app);
    app.world_mut().resource_mut::<ControlMode>().0 = ControllerKind::LearnedAvoid;
    app.update();
    app
}

/// The arm at rest with its tip at the scene's start, as the window starts it: a learned
/// mode's plan (drawn and run) starts where the arm is.
fn arm_at_the_scenes_start(app: &mut App) {
    use impedance_lfd::app::robot::{RobotArm, place_arm_at_start};
    let scene = app.world().resource::<SceneLayout>().scene.clone();
    let world = app.world_mut();
    assert!(place_arm_at_start(
        &mut world.resource_mut::<RobotArm>(),
        &scene
    ));
}

/// The mean base-frame y of the drawn plan's wrap points: where the wrap is centred
/// along the transport (NaN without wrap points).
fn mean_wrap_y(path: &impedance_lfd::app::state::PlannedReference) -> f64 {
    path.tangent_points.iter().map(|p| p.y).sum::<f64>() / path.tangent_points.len() as f64
}

/// Dragging an obstacle in `learned-avoid`: the drawn plan follows every frame of the
/// drag, the controller keeps its plan until the obstacle is let go and then re-plans
/// once, around the new place.
#[test]
fn a_dragged_obstacle_re_plans_the_controller_once_when_let_go() {
    use impedance_lfd::app::robot::RobotArm;
    use impedance_lfd::app::state::PlannedReference;

    let mut app = learned_avoid_app(false);
    let before = app.world().resource::<SceneLayout>().revision;
    assert_eq!(
        app.world().resource::<RobotArm>().planned_revision(),
        Some(before)
    );
    let centre = app.world().resource::<SceneLayout>().scene.obstacles[0].center_m;

    // Grab the obstacle from above (base (x, y) is world (x, -y)) and drag it 3 and 6 cm.
    app.world_mut()
        .insert_resource(ray_down_at(centre[0] as f32, -centre[1] as f32));
    app.update();
    mouse(&mut app, ButtonState::Pressed);
    app.update();
    for dy in [0.03, 0.06] {
        app.world_mut()
            .insert_resource(ray_down_at(centre[0] as f32, -(centre[1] + dy) as f32));
        app.update();
        app.update();
        let layout = app.world().resource::<SceneLayout>().clone();
        assert!(layout.editing, "dragging");
        assert!(layout.revision > before);
        assert!((layout.scene.obstacles[0].center_m[1] - (centre[1] + dy)).abs() < 1e-4);
        let mean_y = mean_wrap_y(app.world().resource::<PlannedReference>());
        assert!(
            (mean_y - (centre[1] + dy)).abs() < 0.05,
            "the drawn wrap follows the drag: y {mean_y}"
        );
        assert_eq!(
            app.world().resource::<RobotArm>().planned_revision(),
            Some(before),
            "the controller waits for the drag to end"
        );
    }
    mouse(&mut app, ButtonState::Released);
    app.update();
    app.update();
    let layout = app.world().resource::<SceneLayout>().clone();
    assert!(!layout.editing);
    assert_eq!(
        app.world().resource::<RobotArm>().planned_revision(),
        Some(layout.revision),
        "re-planned once the obstacle was let go"
    );
}

/// The window plans the drawn path on a worker thread: it arrives a few frames later and
/// equals the frame-thread plan, and of two edits made while a plan is in flight the
/// newest is the one drawn in the end.
#[test]
fn the_drawn_plan_computed_in_the_background_matches_and_the_newest_edit_wins() {
    use impedance_lfd::app::state::PlannedReference;

    let on_frame = learned_avoid_app(false);
    let expected = on_frame.world().resource::<PlannedReference>().clone();
    assert_eq!(expected.tangent_points.len(), 5);

    let mut app = learned_avoid_app(true);
    let settle = |app: &mut App, until: &dyn Fn(&PlannedReference) -> bool| {
        for _ in 0..500 {
            app.update();
            if until(app.world().resource::<PlannedReference>()) {
                return;
            }
            std::thread::sleep(std::time::Duration::from_millis(10));
        }
        panic!("no background plan within 5 s");
    };
    settle(&mut app, &|p| !p.tangent_points.is_empty());
    let drawn = app.world().resource::<PlannedReference>().clone();
    assert_eq!(drawn.points, expected.points);
    assert_eq!(drawn.tangent_points, expected.tangent_points);
    assert_eq!(drawn.min_clearance_m, expected.min_clearance_m);

    // Two moves in quick succession (one update apart): the second one is drawn.
    let y0 = app.world().resource::<SceneLayout>().scene.obstacles[0].center_m[1];
    for dy in [0.05, 0.1] {
        {
            let mut layout = app.world_mut().resource_mut::<SceneLayout>();
            layout.scene.obstacles[0].center_m[1] = y0 + dy;
            layout.revision += 1;
        }
        app.update();
    }
    let near_last = |p: &PlannedReference| (mean_wrap_y(p) - (y0 + 0.1)).abs() < 0.03;
    settle(&mut app, &near_last);
    // And it stays: nothing older arrives afterwards.
    for _ in 0..20 {
        app.update();
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    assert!(near_last(app.world().resource::<PlannedReference>()));
}

#[test]
fn a_scene_saved_as_json_loads_back_and_bad_files_name_the_problem() {
    let dir = scratch_dir("teleop-scene").unwrap();
    let path = dir.join("scene.json");
    let mut scene = transport_scene();
    scene.via_points_m.push([0.5, 0.1, 0.35]);
    save_scene(&path, &scene).unwrap();
    assert_eq!(load_scene(&path).unwrap(), scene);

    std::fs::write(&path, "{\n  \"start_m\": [0, 0,\n").unwrap();
    let err = load_scene(&path).unwrap_err().to_string();
    assert!(err.contains("scene.json: line 3"), "{err}");

    let text = serde_json::to_string(&scene)
        .unwrap()
        .replace("\"safety_radius_m\":0.07", "\"safety_radius_m\":0.01");
    std::fs::write(&path, text).unwrap();
    let err = load_scene(&path).unwrap_err().to_string();
    assert!(err.contains("scene.json: obstacles[0]"), "{err}");
}

#[test]
fn the_virtual_human_walks_the_scene_from_start_to_goal_at_its_speed() {
    let mut scene = transport_scene();
    scene.obstacles.clear();
    let speed = 0.15;
    let human = VirtualHuman::default().along_scene(&scene, speed, 1.0, HumanChannel::Teacher);
    let start = impedance_lfd::app::frame::world_from_base(scene.start_m);
    let goal = impedance_lfd::app::frame::world_from_base(scene.goal_m);
    let travel = start.distance(goal) as f64 / speed;
    assert!(human.active && human.channel == HumanChannel::Teacher);
    assert_close(human.desired_position(0.5).unwrap(), start, 1e-6, "holding");
    assert_close(human.desired_position(1.0).unwrap(), start, 1e-6, "leaving");
    // The minimum-jerk move is symmetric: half way in time is half way in space.
    // (The path is sampled every 20 ms and interpolated linearly in between.)
    let middle = human.desired_position(1.0 + travel / 2.0).unwrap();
    assert_close(middle, (start + goal) / 2.0, 1e-4, "middle");
    let quarter = human.desired_position(1.0 + travel / 4.0).unwrap();
    assert_close(
        quarter,
        minimum_jerk_reference(start, goal, 0.25),
        1e-4,
        "quarter",
    );
    assert_close(
        human.desired_position(1.0 + travel).unwrap(),
        goal,
        1e-6,
        "arrived",
    );
    assert_close(human.desired_position(100.0).unwrap(), goal, 1e-6, "stays");
}

/// With the obstacle in the way, the scripted person walks around its safety sphere, on
/// the side where the straight line passes it, and still arrives at the goal.
#[test]
fn the_virtual_human_walks_around_the_obstacle() {
    let scene = transport_scene();
    let o = &scene.obstacles[0];
    let centre = impedance_lfd::app::frame::world_from_base(o.center_m);
    let human = VirtualHuman::default().along_scene(&scene, 0.15, 0.0, HumanChannel::Partner);
    let closest = human
        .path
        .iter()
        .map(|w| w.position.distance(centre))
        .fold(f32::INFINITY, f32::min);
    assert!(
        closest >= o.safety_radius_m as f32,
        "passes {closest} m from the centre, safety radius {}",
        o.safety_radius_m
    );
    // The straight line runs at base x = 0.45, the centre at 0.47: the detour is on the
    // robot's side (smaller base x = world x).
    let min_x = human
        .path
        .iter()
        .map(|w| w.position.x)
        .fold(f32::INFINITY, f32::min);
    assert!(min_x < 0.45 - 0.02, "detour reaches world x {min_x}");
    let goal = impedance_lfd::app::frame::world_from_base(scene.goal_m);
    assert_close(human.path.last().unwrap().position, goal, 1e-6, "arrives");
}

/// The drawn stiffness ellipsoid's axes are the eigenvectors of `K` (base frame) mapped to
/// the world: `K v = k v` holds for each axis mapped back to the base frame.
#[test]
fn the_stiffness_ellipsoid_axes_are_the_principal_directions_in_the_world() {
    use impedance_lfd::app::ui::{principal_stiffnesses, stiffness_axes_world};
    // K = R diag(100, 200, 400) R^T with R a rotation of 0.5 rad about base z.
    let (c, s) = (0.5f64.cos(), 0.5f64.sin());
    let r = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]];
    let d = [100.0, 200.0, 400.0];
    let mut k = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            k[i][j] = (0..3).map(|m| r[i][m] * d[m] * r[j][m]).sum();
        }
    }
    let values = principal_stiffnesses(&k);
    for (v, e) in values.iter().zip(d) {
        assert!((v - e).abs() < 1e-9, "{values:?}");
    }
    let axes = stiffness_axes_world(&k);
    for (value, axis_world) in axes {
        let v = base_vector_from_world(axis_world);
        let kv: Vec<f64> = (0..3)
            .map(|i| (0..3).map(|j| k[i][j] * v[j]).sum())
            .collect();
        for i in 0..3 {
            assert!(
                (kv[i] - value * v[i]).abs() < 1e-3,
                "K v != k v for k = {value}"
            );
        }
    }
    // The stiffest direction is base z, the world's up.
    assert!(axes[2].1.y.abs() > 0.999);
}

/// Scene edits re-plan: in `learned-avoid` the shipped skill's reference from the start
/// wraps the obstacle (tangent points, positive clearance); moving the obstacle onto the
/// path elsewhere re-plans around it, removing it gives the plain learned motion; the
/// controller is re-planned for each revision, and each obstacle is a fixed collider.
#[test]
fn scene_edits_re_plan_the_learned_reference_and_the_controller() {
    use impedance_lfd::app::robot::RobotArm;
    use impedance_lfd::app::scene_edit::ObstacleBody;
    use impedance_lfd::app::state::ControlMode;
    use impedance_lfd::app::state::{ActiveSkill, PlannedReference};
    use impedance_lfd_core::robot::ControllerKind;

    let mut app = headless_app(10);
    prime_headless(&mut app);
    arm_at_the_scenes_start(&mut app);
    assert!(
        app.world().resource::<ActiveSkill>().skill.is_some(),
        "the shipped skill loads: {:?}",
        app.world().resource::<ActiveSkill>().error
    );
    app.world_mut().resource_mut::<ControlMode>().0 = ControllerKind::LearnedAvoid;
    app.update();
    let planned = app.world().resource::<PlannedReference>().clone();
    assert!(planned.error.is_none(), "{:?}", planned.error);
    assert_eq!(planned.tangent_points.len(), 5);
    assert!(planned.min_clearance_m.unwrap() >= 0.0);
    let bodies = app
        .world_mut()
        .query::<&ObstacleBody>()
        .iter(app.world())
        .count();
    assert_eq!(bodies, 1, "one fixed collider per obstacle");
    assert_eq!(
        app.world_mut()
            .resource_mut::<RobotArm>()
            .controller()
            .controller_name(),
        "learned-avoid"
    );

    // Move the obstacle 10 cm towards the goal: a new wrap, around the new place.
    let moved = {
        let mut layout = app.world_mut().resource_mut::<SceneLayout>();
        layout.scene.obstacles[0].center_m[1] += 0.1;
        layout.revision += 1;
        layout.scene.obstacles[0].center_m
    };
    app.update();
    let replanned = app.world().resource::<PlannedReference>().clone();
    assert_eq!(replanned.tangent_points.len(), 5);
    let mean_y = mean_wrap_y(&replanned);
    assert!(
        (mean_y - moved[1]).abs() < 0.05,
        "the wrap is centred at y {mean_y}, the obstacle at {}",
        moved[1]
    );
    for p in &replanned.points {
        let d = (p - nalgebra::Vector3::from(moved)).norm();
        assert!(
            d >= transport_scene().obstacles[0].safety_radius_m - 1e-9,
            "{p} is {d} m from the centre"
        );
    }

    // Without obstacles the reference is the learned motion itself.
    {
        let mut layout = app.world_mut().resource_mut::<SceneLayout>();
        layout.scene.obstacles.clear();
        layout.revision += 1;
    }
    app.update();
    let free = app.world().resource::<PlannedReference>().clone();
    assert!(free.tangent_points.is_empty() && free.min_clearance_m.is_none());
    assert_ne!(free.points, replanned.points);
    let bodies = app
        .world_mut()
        .query::<&ObstacleBody>()
        .iter(app.world())
        .count();
    assert_eq!(bodies, 0);
}

/// A teaching session through the keys alone (`ButtonInput`), as the window test drives
/// it with X events: T with no takes (refused), `=` twice (a brisker hand), Tab and H
/// (the user pushes as the partner, the virtual teacher follows), then for each of three
/// takes Home, R, the arrows held along the legs around the obstacle, R; H and Tab; T
/// trains on them in the background while the app keeps stepping and reports progress,
/// writes the skill and installs it; `sim --headless` runs it in every mode within issue
/// 12's limits and it waits with no push; Home, 3 and H then run it in the app with the
/// virtual partner walking the scene, recorded (R), without a safe stop.
#[test]
fn a_teaching_session_by_keys_records_is_judged_and_runs_the_learned_skill() {
    use impedance_lfd::app::human::VirtualTeacher;
    use impedance_lfd::app::robot::RobotArm;
    use impedance_lfd::app::state::ActiveSkill;
    use impedance_lfd::app::state::{ControlMode, LimiterStatus};
    use impedance_lfd_core::robot::ControllerKind;

    let dir = scratch_dir("teleop-teaching").unwrap();
    let mut app = headless_app(100);
    app.insert_resource(Recorder::new(dir.clone(), 100.0));
    prime_headless(&mut app);
    let scene = app.world().resource::<SceneLayout>().scene.clone();
    let r = |app: &mut App| tap_key(app, KeyCode::KeyR, Key::Character("r".into()));
    // T before any take is refused, naming the directory; the shipped skill stays.
    let shipped = app.world().resource::<ActiveSkill>().source.clone();
    tap_key(&mut app, KeyCode::KeyT, Key::Character("t".into()));
    let refusal = await_training(&mut app, 60, |_| {}).expect_err("no recordings to train on");
    assert!(
        refusal.contains("no recordings") && refusal.contains(dir.to_str().unwrap()),
        "{refusal}"
    );
    assert_eq!(app.world().resource::<ActiveSkill>().source, shipped);

    let before = app.world().resource::<KeyboardHand>().speed_m_per_s;
    tap_key(&mut app, KeyCode::Equal, Key::Character("=".into()));
    tap_key(&mut app, KeyCode::Equal, Key::Character("=".into()));
    let speed = app.world().resource::<KeyboardHand>().speed_m_per_s;
    assert!(
        (speed / before - 1.5625).abs() < 1e-5,
        "{before} -> {speed}"
    );
    // `-` twice: back to the default 0.1 m/s, at which the takes are made (as in the window
    // test).
    tap_key(&mut app, KeyCode::Minus, Key::Character("-".into()));
    tap_key(&mut app, KeyCode::Minus, Key::Character("-".into()));
    let speed = app.world().resource::<KeyboardHand>().speed_m_per_s;
    assert!((speed - before).abs() < 1e-5, "{before} -> {speed}");

    // The paper's two-person demonstration with one user: the user pushes the object as
    // the partner (Tab), the virtual teacher follows their push (H).
    tap_key(&mut app, KeyCode::Tab, Key::Tab);
    tap_key(&mut app, KeyCode::KeyH, Key::Character("h".into()));
    assert!(app.world().resource::<VirtualTeacher>().0.active);
    for (take, swing_m) in TAKE_SWINGS_M.into_iter().enumerate() {
        tap_key(&mut app, KeyCode::Home, Key::Home);
        r(&mut app);
        for leg in take_legs(&scene, swing_m, f64::from(speed)) {
            for key in leg.keys {
                keys(&mut app).press(key.key_code());
            }
            let mut updates = 0;
            while !(leg.until)(base_from_world(
                app.world().resource::<EndEffectorState>().position,
            )) {
                app.update();
                updates += 1;
                assert!(updates < 100, "take {take}: {:?} for 10 s", leg.keys);
            }
            keys(&mut app).release_all();
        }
        for _ in 0..15 {
            app.update();
        }
        r(&mut app);
        let csv = dir.join(format!("demo-{:03}.csv", take + 1));
        let recording = load_recording(&csv).unwrap();
        eprintln!("{}", check_key_take(&recording, &scene, swing_m));
        eprintln!("{}", check_two_person_take(&recording));
    }
    // H stops the teacher; Tab gives the keys back to the teacher channel.
    tap_key(&mut app, KeyCode::KeyH, Key::Character("h".into()));
    tap_key(&mut app, KeyCode::Tab, Key::Tab);

    // T trains on the three takes in the background and installs the skill.
    tap_key(&mut app, KeyCode::KeyT, Key::Character("t".into()));
    let mut saw_progress = false;
    let trained = await_training(&mut app, 900, |p| {
        saw_progress |= p.motion_fraction().is_some_and(|f| f > 0.0);
    })
    .expect("the two-person takes train into a skill");
    app.update();
    assert!(saw_progress, "no progress was reported");
    assert_eq!(trained, dir.join("skill"));
    let skill = impedance_lfd_core::skill::Skill::load(&trained).unwrap();
    assert_eq!(skill.meta.recordings, ["demo-001", "demo-002", "demo-003"]);
    eprintln!("trained: {}", skill.meta.training);
    let active = app.world().resource::<ActiveSkill>();
    assert_eq!(active.source.as_deref(), Some(trained.as_path()));
    eprintln!(
        "sim: {}",
        check_taught_skill_in_sim(&trained, &dir.join("sim"), Some(50))
    );

    // 3 runs it from the start with the virtual partner walking the scene (H).
    tap_key(&mut app, KeyCode::Home, Key::Home);
    tap_key(&mut app, KeyCode::Digit3, Key::Character("3".into()));
    tap_key(&mut app, KeyCode::KeyH, Key::Character("h".into()));
    assert_eq!(
        app.world().resource::<ControlMode>().0,
        ControllerKind::Learned
    );
    assert!(app.world().resource::<VirtualHuman>().active);
    let clips_before = app.world().resource::<LimiterStatus>().clips;
    r(&mut app);
    for _ in 0..60 {
        app.update();
    }
    r(&mut app);
    let learned = load_recording(&dir.join("demo-004.csv")).unwrap();
    assert_eq!(learned.sidecar.mode, "learned");
    let stop = app.world().resource::<RobotArm>().last_stop.clone();
    assert!(stop.is_none(), "the learned mode stopped: {stop:?}");
    let clips = app.world().resource::<LimiterStatus>().clips - clips_before;
    let run = measure_learned_run(&learned, &scene);
    eprintln!("learned: {clips} clips, {run:?}");
    assert!(clips < 50, "{clips} limiter clips");
    assert!(
        run.travel_y_m > 0.3,
        "the partner and the learned arm moved only {:.3} m toward the goal",
        run.travel_y_m
    );
}

/// Steps `app` while the training that T started runs on its thread (the app stays live),
/// showing `watch` every progress report, until it finishes: its result (the skill's
/// directory or the refusal). Fails if it takes more than `limit_s` of wall time.
fn await_training(
    app: &mut App,
    limit_s: u64,
    mut watch: impl FnMut(&impedance_lfd::app::skill::TrainingProgress),
) -> Result<PathBuf, String> {
    use impedance_lfd::app::skill::SkillTraining;
    let started = std::time::Instant::now();
    loop {
        app.update();
        let progress = app.world().resource::<SkillTraining>().progress.clone();
        let p = progress.expect("T started a run").lock().unwrap().clone();
        watch(&p);
        if let Some(result) = p.finished {
            return result;
        }
        assert!(
            started.elapsed().as_secs() < limit_s,
            "training did not finish within {limit_s} s"
        );
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
}

/// The paper's other two-person role with one user: the user teaches (keys on the
/// teacher channel) while H's virtual partner walks the scene. The takes are recorded,
/// and T refuses them with the reason and the way out: the keyboard's hand keeps its own
/// pace against the partner (measured: mean push 15.8 N, force error 0.83, no lead),
/// the opposite of the teacher the skill learns, who follows the partner's push.
#[test]
fn teaching_as_the_teacher_with_the_virtual_partner_is_recorded_and_refused_with_the_reason() {
    let dir = scratch_dir("teleop-user-teacher").unwrap();
    let mut app = headless_app(100);
    app.insert_resource(Recorder::new(dir.clone(), 100.0));
    prime_headless(&mut app);
    let scene = app.world().resource::<SceneLayout>().scene.clone();
    let r = |app: &mut App| tap_key(app, KeyCode::KeyR, Key::Character("r".into()));
    let speed = app.world().resource::<KeyboardHand>().speed_m_per_s;
    for (take, swing_m) in TAKE_SWINGS_M.into_iter().enumerate() {
        tap_key(&mut app, KeyCode::Home, Key::Home);
        // H on the teacher channel: the virtual partner walks the scene.
        tap_key(&mut app, KeyCode::KeyH, Key::Character("h".into()));
        assert!(app.world().resource::<VirtualHuman>().active);
        r(&mut app);
        for leg in take_legs(&scene, swing_m, f64::from(speed)) {
            for key in leg.keys {
                keys(&mut app).press(key.key_code());
            }
            // The partner may hold the arm back: each leg gets at most 10 s.
            for _ in 0..100 {
                if (leg.until)(base_from_world(
                    app.world().resource::<EndEffectorState>().position,
                )) {
                    break;
                }
                app.update();
            }
            keys(&mut app).release_all();
        }
        for _ in 0..15 {
            app.update();
        }
        r(&mut app);
        tap_key(&mut app, KeyCode::KeyH, Key::Character("h".into()));
        let take = load_recording(&dir.join(format!("demo-{:03}.csv", take + 1))).unwrap();
        assert!(take.samples.len() > 300, "{} samples", take.samples.len());
    }
    tap_key(&mut app, KeyCode::KeyT, Key::Character("t".into()));
    let refusal =
        await_training(&mut app, 900, |_| {}).expect_err("the teacher-role takes are refused");
    assert!(
        refusal.contains("own pace") && refusal.contains("teach as the partner"),
        "{refusal}"
    );
    assert!(!dir.join("skill").join("skill.json").exists());
}

// ---------------------------------------------------------------------------------------
// Session keys

/// Home after a keyboard push puts the arm back at rest at the scene's start and lets go
/// of the hand; 1-4 select the four controllers.
#[test]
fn home_resets_the_arm_at_the_start_and_number_keys_select_the_mode() {
    let mut app = headless_app(100);
    prime_headless(&mut app);
    let start = world_from_base(app.world().resource::<SceneLayout>().scene.start_m);
    keys(&mut app).press(KeyCode::ArrowUp);
    for _ in 0..10 {
        app.update();
    }
    keys(&mut app).release_all();
    let pushed = app.world().resource::<EndEffectorState>().position;
    assert!(pushed.distance(start) > 0.05, "the hand moved the arm");
    tap_key(&mut app, KeyCode::Home, Key::Home);
    let ee = app.world().resource::<EndEffectorState>().clone();
    assert!(
        ee.position.distance(start) < 1e-3,
        "{} vs {start}",
        ee.position
    );
    assert!(ee.velocity.length() < 1e-3, "{}", ee.velocity);
    assert_eq!(app.world().resource::<KeyboardHand>().target, None);
    app.update();
    let still = app.world().resource::<EndEffectorState>().position;
    assert!(still.distance(start) < 1e-3, "after Home it stays: {still}");

    use impedance_lfd::app::state::ControlMode;
    use impedance_lfd_core::robot::ControllerKind;
    for (key, digit, kind) in [
        (KeyCode::Digit3, "3", ControllerKind::Learned),
        (KeyCode::Digit4, "4", ControllerKind::LearnedAvoid),
        (KeyCode::Digit2, "2", ControllerKind::Fixed),
        (KeyCode::Digit1, "1", ControllerKind::ZeroGravity),
    ] {
        tap_key(&mut app, key, Key::Character(digit.into()));
        assert_eq!(app.world().resource::<ControlMode>().0, kind, "{key:?}");
    }
}

/// H gives a user teaching alone the other person of the paper's demonstration: on the
/// teacher channel a virtual partner walks the scene; on the partner channel a virtual
/// teacher follows the user's push, guiding along the way the arm moves while the user
/// pushes and not at all while they do not.
#[test]
fn h_starts_a_virtual_partner_for_the_teacher_and_a_following_teacher_for_the_partner() {
    use impedance_lfd::app::human::VirtualTeacher;
    let mut app = headless_app(100);
    prime_headless(&mut app);
    tap_key(&mut app, KeyCode::KeyH, Key::Character("h".into()));
    {
        let human = app.world().resource::<VirtualHuman>();
        assert!(human.active);
        assert_eq!(human.channel, HumanChannel::Partner);
        assert!(!app.world().resource::<VirtualTeacher>().0.active);
    }
    tap_key(&mut app, KeyCode::KeyH, Key::Character("h".into()));
    assert!(
        !app.world().resource::<VirtualHuman>().active,
        "H again stops it"
    );

    tap_key(&mut app, KeyCode::Home, Key::Home);
    tap_key(&mut app, KeyCode::Tab, Key::Tab);
    tap_key(&mut app, KeyCode::KeyH, Key::Character("h".into()));
    {
        let teacher = &app.world().resource::<VirtualTeacher>().0;
        assert!(teacher.active && teacher.follow.is_some());
        assert_eq!(teacher.channel, HumanChannel::Teacher);
        assert!(!app.world().resource::<VirtualHuman>().active);
    }
    // No push: the teacher holds the arm where it is.
    let start = app.world().resource::<EndEffectorState>().position;
    app.update();
    let idle = intent(&app).teacher_force;
    assert!(idle.length() < 0.5, "an idle teacher pulls {idle}");
    // The user pushes toward the goal (base +y) with the keyboard's hand for 2 s (short of
    // the obstacle: this teacher follows the user's way, not the scene's detour): the arm
    // goes with them (the teacher follows, neither holding back nor running ahead)...
    let toward = impedance_lfd::app::frame::world_vector_from_base([0.0, 1.0, 0.0]);
    let speed = app.world().resource::<KeyboardHand>().speed_m_per_s;
    keys(&mut app).press(KeyCode::ArrowRight);
    let mut guided = false;
    for _ in 0..20 {
        app.update();
        guided |= intent(&app).teacher_force.length() > 0.5;
    }
    keys(&mut app).release_all();
    assert!(guided, "the teacher took part");
    let pushed = app.world().resource::<EndEffectorState>().position;
    let travelled = (pushed - start).dot(toward);
    assert!(
        (travelled - 2.0 * speed).abs() < 0.05,
        "2 s at {speed} m/s moved the arm {travelled} m"
    );
    // ... and once the user lets go, the teacher stops guiding: the arm stays.
    for _ in 0..10 {
        app.update();
    }
    let settled = app.world().resource::<EndEffectorState>().position;
    for _ in 0..20 {
        app.update();
    }
    let later = app.world().resource::<EndEffectorState>().position;
    assert!(
        later.distance(settled) < 0.02,
        "it moved on by {}",
        later.distance(settled)
    );
    keys(&mut app).release_all();
}

/// A scripted person's detour keeps every sample out of every sphere it bends around, and
/// goes round at the side, never under or over one (world Y up: the arm is above what it
/// carries, which hangs below the hand), for segments and spheres drawn at random, the
/// segment through, beside, above and below the centre.
#[test]
fn a_detour_keeps_out_of_the_spheres_and_goes_round_at_the_side() {
    use impedance_lfd::app::human::detour_path;
    use rand::{Rng, SeedableRng, rngs::StdRng};
    let mut rng = StdRng::seed_from_u64(7);
    for _ in 0..200 {
        let a = Vec3::new(rng.random_range(-0.1..0.1), 0.2, -0.3);
        let b = Vec3::new(rng.random_range(-0.1..0.1), 0.2, 0.3);
        let r = rng.random_range(0.03..0.1);
        let centre = Vec3::new(
            rng.random_range(-0.1..0.1),
            0.2 + rng.random_range(-0.06..0.06),
            rng.random_range(-0.1..0.1),
        );
        let path = detour_path(&[a, b], &[(centre, r)]);
        for p in &path {
            assert!(
                p.distance(centre) >= r * 0.999,
                "{p} is {} m from the centre {centre}, radius {r}",
                p.distance(centre)
            );
            assert!(
                (p.y - 0.2).abs() < 1e-5,
                "{p} went under or over (segment at y 0.2)"
            );
        }
    }
}

/// The scripted partner's detour and the learned-avoid wrap go round an obstacle on the
/// same side, and at the side (never over or under), for obstacles on the transport's way
/// (centred, and 2 cm above and below it), 2 cm to either side of it and diagonally off
/// it: both judge the side from the scene's way with the same rule. (Judged from the plan, a few millimetres off the way,
/// the wrap took the other side around an obstacle centred on the way, and the partner
/// and the robot fought to a standstill.)
#[test]
fn the_partner_and_the_wrap_pass_an_obstacle_on_the_same_side() {
    use impedance_lfd::app::human::detour_path;
    use impedance_lfd_core::recording::transport_scene;
    use impedance_lfd_core::skill::{PlanRequest, Skill};
    use nalgebra::Vector3;
    let skill = Skill::load(std::path::Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/assets/skills/transport"
    )))
    .unwrap();
    let scene = transport_scene();
    let (start, goal) = (Vector3::from(scene.start_m), Vector3::from(scene.goal_m));
    let radius = 0.07;
    for (dx, dz) in [
        (0.0, 0.0),
        (0.0, 0.02),
        (0.0, -0.02),
        (0.02, 0.0),
        (-0.02, 0.0),
        (0.02, 0.02),
        (-0.02, -0.02),
    ] {
        let centre = Vector3::new(0.45 + dx, 0.0, 0.2 + dz);
        let plan = skill
            .plan(&PlanRequest {
                start,
                goal,
                via_points: Vec::new(),
                obstacles: vec![(centre, radius)],
            })
            .unwrap();
        // Where each passes the obstacle's plane y = 0, off the centre.
        let plan_side = (0..plan.trajectory.len())
            .map(|k| Vector3::from_column_slice(plan.trajectory.point(k)))
            .min_by(|a, b| a.y.abs().total_cmp(&b.y.abs()))
            .unwrap()
            - centre;
        let detour = detour_path(
            &[
                world_from_base(scene.start_m),
                world_from_base(scene.goal_m),
            ],
            &[(world_from_base(centre.into()), radius as f32)],
        );
        let partner_side = detour
            .iter()
            .map(|p| Vector3::from(base_from_world(*p)))
            .min_by(|a, b| a.y.abs().total_cmp(&b.y.abs()))
            .unwrap()
            - centre;
        let across = |v: Vector3<f64>| Vector3::new(v.x, 0.0, v.z);
        assert!(
            across(plan_side).dot(&across(partner_side)) > 0.0,
            "obstacle at {centre:?}: the wrap passes at {plan_side:?}, the partner at \
             {partner_side:?} from its centre"
        );
        // At the side, not over or under (the carried object hangs below the hand).
        for (who, side) in [("wrap", plan_side), ("partner", partner_side)] {
            assert!(
                side.x.abs() > 0.5 * radius,
                "obstacle at {centre:?}: the {who} passes at {side:?} from its centre"
            );
        }
    }
}
