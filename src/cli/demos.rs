//! `impedance-lfd demos generate`: the shipped demonstrations of the transport task,
//! recorded in the headless simulator with two scripted people, a teacher guiding the
//! arm under zero-gravity and a partner pushing the carried object.
//!
//! The causality is the paper's (sec. 4.3): the partner at the object leads, walking the
//! task at their own pace; the teacher holding the arm follows. The teacher's hand aims at
//! the path at the arm's own place on it plus a lead that opens with the partner's push
//! along the path ([`following_teacher`], the rule of `impedance_lfd_core::phase_reference`):
//! no push, no guiding; a push, and the teacher helps carry. The teacher also stiffens as
//! the partner pushes harder. Ten partners of growing strength and different paces push.
//!
//! `demos generate --hand` records takes as a person teaching by hand makes them (the
//! window's H on the partner channel: the user pushes the object, the virtual teacher
//! follows): the pace changes, the hand pauses mid-way, wobbles 1-2 cm across the path
//! and overshoots the goal before settling on it, and the takes differ in speed and
//! length ([`hand_take`]). `--bad-take` makes the last take an outlier, one whose person
//! lets go 40 % of the way, which `train` must refuse by name.

use std::path::PathBuf;

use anyhow::Context;
use impedance_lfd::app::frame::world_from_base;
use impedance_lfd::app::human::{
    PathBlend, TimedWaypoint, VirtualHuman, following_teacher, minimum_jerk,
};
use impedance_lfd::app::scene_edit::transport_scene;
use impedance_lfd::app::state::HumanChannel;
use impedance_lfd_core::recording::TaskScene;
use impedance_lfd_core::robot::ControllerKind;

use super::output::{Table, print_json};
use super::sim::{ScriptedRun, run_scripted};

#[derive(Debug, clap::Subcommand)]
pub enum DemosCommand {
    /// Record scripted demonstrations of the transport task (no obstacle; varied starts).
    Generate(GenerateArgs),
}

#[derive(Debug, clap::Args)]
pub struct GenerateArgs {
    /// Directory for the recordings (`demo-00.csv` ... and their sidecars).
    #[arg(long)]
    out: PathBuf,
    /// Number of demonstrations (1 to 100).
    #[arg(long, default_value_t = 10)]
    count: usize,
    /// Replace the recordings already in --out (all of them: the directory becomes
    /// exactly the generated set, so no stale demo is trained on).
    #[arg(long)]
    force: bool,
    /// Hand-like takes (`hand-00` ...): pace changes, a pause, 1-2 cm wobble and an
    /// overshoot of the goal, as a person pushing the object makes them.
    #[arg(long)]
    hand: bool,
    /// With --hand: make the last take a bad one (the person lets go 40 % of the way).
    #[arg(long, requires = "hand")]
    bad_take: bool,
    #[arg(long)]
    json: bool,
}

/// The fraction of the way after which the person of `--hand --bad-take`'s bad take stops
/// pushing (the teacher follows the push, so the arm stops there too).
pub const BAD_TAKE_FRACTION: f64 = 0.4;
/// Sampling of a hand take's intended path, s.
const HAND_PATH_DT_S: f64 = 0.01;

/// The intended path (base frame, m, against time from 0 s) of hand-like take `i`, from
/// `scene`'s start to its goal: three minimum-jerk strokes of different pace (to a point
/// 35-55 % of the way, to 1.5-3.5 cm past the goal, back onto the goal) with a pause of
/// 0.5-0.7 s after the first, and a wobble across the path of 1-2 cm at about 1 Hz that
/// vanishes at the start and at the goal. `bad` ends the take [`BAD_TAKE_FRACTION`] of
/// the way instead. Deterministic in `i`.
pub fn hand_take(scene: &TaskScene, i: usize, bad: bool) -> Vec<(f64, [f64; 3])> {
    let v = |a: [f64; 3]| nalgebra::Vector3::from(a);
    let start = v(scene.start_m);
    let mut goal = v(scene.goal_m);
    if bad {
        goal = start + (goal - start) * BAD_TAKE_FRACTION;
    }
    let path = goal - start;
    let length = path.norm().max(1e-6);
    let along = path / length;
    // Two directions across the path for the wobble.
    let side = along
        .cross(&nalgebra::Vector3::z())
        .try_normalize(1e-9)
        .unwrap_or_else(nalgebra::Vector3::x);
    let up = side.cross(&along);
    let k = i as f64;
    let pause_at = 0.35 + 0.1 * (i % 3) as f64;
    let overshoot_m = if bad {
        0.0
    } else {
        0.015 + 0.01 * (i % 3) as f64
    };
    let pace_m_per_s = 0.09 + 0.025 * (i % 4) as f64;
    let wobble_m = 0.01 + 0.0033 * (i % 4) as f64;
    let wobble_hz = 0.9 + 0.15 * (i % 3) as f64;
    // (arc length at the stroke's end, duration) of the three strokes, and the pause.
    let first = pause_at * length;
    let far = length + overshoot_m;
    let strokes = [
        (first, first / (0.8 * pace_m_per_s)),
        (far, (far - first) / (1.3 * pace_m_per_s)),
        (length, 0.4 + overshoot_m / 0.05),
    ];
    let pause_s = 0.5 + 0.1 * (i % 3) as f64;
    let mut points = Vec::new();
    let (mut t0, mut s0) = (0.0, 0.0);
    for (n, &(s1, duration)) in strokes.iter().enumerate() {
        let steps = (duration / HAND_PATH_DT_S).ceil().max(1.0) as usize;
        for step in 0..=steps {
            let u = step as f64 / steps as f64;
            points.push((t0 + u * duration, s0 + (s1 - s0) * minimum_jerk(u)));
        }
        t0 += duration;
        s0 = s1;
        if n == 0 {
            t0 += pause_s;
        }
    }
    points.dedup_by(|b, a| a.0 == b.0);
    let phase = 0.7 * k;
    points
        .into_iter()
        .map(|(t, s)| {
            let envelope = (std::f64::consts::PI * (s / length).clamp(0.0, 1.0)).sin();
            let w = std::f64::consts::TAU * wobble_hz * t + phase;
            let p = start
                + along * s
                + (side * w.sin() + up * (0.6 * (1.3 * w).cos())) * (wobble_m * envelope);
            (t, [p.x, p.y, p.z])
        })
        .collect()
}

/// A person pushing the object along [`hand_take`] `i` (partner channel; an arm of
/// 120 N/m, 15 N s/m).
fn hand_partner(scene: &TaskScene, i: usize, bad: bool) -> VirtualHuman {
    let path = hand_take(scene, i, bad)
        .into_iter()
        .map(|(t_s, p)| TimedWaypoint {
            t_s,
            position: world_from_base(p),
        })
        .collect();
    let mut partner = VirtualHuman::new(path, 120.0, 15.0, HumanChannel::Partner);
    partner.blend = PathBlend::Linear;
    partner
}

/// The partners' walking speeds, m/s: from the slowest to the fastest demonstration.
const PARTNER_SPEEDS_M_PER_S: (f64, f64) = (0.10, 0.20);
/// Most demonstrations one `generate` records.
const MAX_DEMOS: usize = 100;

/// The scene of demonstration `i` of `count`: the transport task without its obstacle
/// (it is placed afterwards, where the skill must avoid it). The first starts at the
/// task's start; the others on a circle of [`DEMO_START_SPREAD_M`] around it, across the
/// path (base x and z).
pub fn demo_scene(i: usize, count: usize) -> TaskScene {
    let mut scene = transport_scene();
    scene.obstacles.clear();
    if i > 0 {
        let angle = std::f64::consts::TAU * (i - 1) as f64 / (count - 1).max(1) as f64;
        scene.start_m[0] += DEMO_START_SPREAD_M * angle.cos();
        scene.start_m[2] += DEMO_START_SPREAD_M * angle.sin();
    }
    scene
}

/// Radius of the circle of demonstration starts, m.
const DEMO_START_SPREAD_M: f64 = 0.05;
/// How far the partner strays sideways from the teacher's path at mid-walk, m: people
/// do not walk one line, and the teacher pulls the object back toward theirs.
const PARTNER_STRAY_M: f64 = 0.03;

/// The point halfway along demonstration `i`'s path that its partner walks through:
/// [`PARTNER_STRAY_M`] off the straight path, in a direction across it (base x and z)
/// that turns from one demonstration to the next.
pub fn partner_waypoint(scene: &TaskScene, i: usize, count: usize) -> [f64; 3] {
    let angle = std::f64::consts::TAU * (i as f64 + 0.5) / count.max(1) as f64;
    let mid = |k: usize| 0.5 * (scene.start_m[k] + scene.goal_m[k]);
    [
        mid(0) + PARTNER_STRAY_M * angle.cos(),
        mid(1),
        mid(2) + PARTNER_STRAY_M * angle.sin(),
    ]
}

pub fn run(command: DemosCommand) -> anyhow::Result<()> {
    let DemosCommand::Generate(args) = command;
    if args.count == 0 || args.count > MAX_DEMOS {
        anyhow::bail!("--count {}: must be 1 to {MAX_DEMOS}", args.count);
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let prefix = if args.hand { "hand" } else { "demo" };
    let names: Vec<String> = (0..args.count)
        .map(|i| format!("{prefix}-{i:02}"))
        .collect();
    let mut existing = super::output::all_recordings(&args.out)?;
    for name in &names {
        // A sidecar left without its CSV by a crash is replaced too.
        let json = args.out.join(format!("{name}.json"));
        if json.symlink_metadata().is_ok() && !existing.contains(&json) {
            existing.push(json);
        }
    }
    super::output::replace_or_refuse(&existing, args.force)
        .with_context(|| format!("{} already holds recordings", args.out.display()))?;
    let mut runs = Vec::new();
    for (i, name) in names.iter().enumerate() {
        let scene = demo_scene(i, args.count);
        let teacher = following_teacher(&scene);
        if args.hand {
            let bad = args.bad_take && i + 1 == args.count;
            let partner = hand_partner(&scene, i, bad);
            let script_s = partner.path.last().map_or(0.0, |w| w.t_s);
            runs.push(run_scripted(ScriptedRun {
                name: name.clone(),
                scenario: "transport-hand".into(),
                scene: &scene,
                kind: ControllerKind::ZeroGravity,
                human: partner,
                teacher: Some(teacher),
                duration_s: script_s + 1.5,
                out: &args.out,
                skill: None,
                orientation_hold_nm_per_rad: 0.0,
                energy_tank: true,
            })?);
            continue;
        }
        // Ten partners of different strength and pace: the push grows from demo to demo,
        // and the pace alternates between slow and fast.
        let fraction = i as f64 / (args.count.max(2) - 1) as f64;
        let partner_k = 20.0 + 120.0 * fraction as f32;
        let (slow, fast) = PARTNER_SPEEDS_M_PER_S;
        let pace = if i % 2 == 0 { fraction } else { 1.0 - fraction };
        let partner = VirtualHuman::new(
            Vec::new(),
            partner_k,
            0.15 * partner_k,
            HumanChannel::Partner,
        )
        .along_waypoints(
            &scene,
            &[partner_waypoint(&scene, i, args.count)],
            slow + (fast - slow) * pace,
            0.0,
            HumanChannel::Partner,
        );
        let script_s = partner.path.last().map_or(0.0, |w| w.t_s);
        let summary = run_scripted(ScriptedRun {
            name: name.clone(),
            scenario: "transport-demo".into(),
            scene: &scene,
            kind: ControllerKind::ZeroGravity,
            human: partner,
            teacher: Some(teacher),
            duration_s: script_s + 1.0,
            out: &args.out,
            skill: None,
            orientation_hold_nm_per_rad: 0.0,
            energy_tank: true,
        })?;
        runs.push(summary);
    }
    if args.json {
        return print_json(&serde_json::json!({ "demos": runs }));
    }
    let mut table = Table::new([
        "recording",
        "partner_effort_ns",
        "goal_dist_m",
        "x_real_time",
    ]);
    for r in &runs {
        table.row(vec![
            r.recording.display().to_string(),
            format!("{:.3}", r.effort_ns),
            format!("{:.4}", r.final_goal_distance_m),
            format!("{:.1}", r.real_time_factor),
        ]);
    }
    table.print();
    Ok(())
}
