//! `impedance-lfd sim --headless`: scripted co-manipulation runs of the simulator, one
//! per controller mode, each recorded, with a summary (effort, goal distance, obstacle
//! clearance, torques, limiter clips, real-time factor).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use bevy::prelude::*;
use impedance_lfd::app::frame::base_from_world;
use impedance_lfd::app::human::{VirtualHuman, VirtualTeacher};
use impedance_lfd::app::physics::PHYSICS_HZ;
use impedance_lfd::app::recording::Recorder;
use impedance_lfd::app::robot::RobotArm;
use impedance_lfd::app::scene_edit::transport_scene;
use impedance_lfd::app::skill::{SkillSource, default_skill_dir};
use impedance_lfd::app::state::{
    ActiveSkill, ControlMode, EndEffectorState, HumanChannel, HumanEffort, JointState,
    LimiterStatus, PassivityStatus, RobotControl, SceneLayout,
};
use impedance_lfd::app::{SimSystems, headless_app, prime_headless};
use impedance_lfd_core::comanipulation_figure::write_comanipulation_figure;
use impedance_lfd_core::phase_reference::distance_to_polyline;
use impedance_lfd_core::recording::{Recording, TaskScene, load_recording};
use impedance_lfd_core::robot::control::LEARNED_ORIENTATION_HOLD_NM_PER_RAD;
use impedance_lfd_core::robot::{Chain, ControllerKind, position_ik};
use impedance_lfd_core::skill::{PlanRequest, Skill, plan_points};
use serde::{Deserialize, Serialize};

use super::output::{Table, print_json};

#[derive(Debug, clap::Args)]
pub struct SimArgs {
    /// Run without a window (required: the windowed app is the bare command).
    #[arg(long)]
    headless: bool,
    /// A built-in scenario (`transport`) or a scenario JSON file.
    #[arg(long, default_value = "transport")]
    scenario: String,
    /// Run only this mode: zero-gravity, fixed, learned or learned-avoid.
    #[arg(long)]
    mode: Option<String>,
    /// Directory for the recordings (default: a fresh directory under the system's temp).
    #[arg(long)]
    out: Option<PathBuf>,
    #[arg(long)]
    json: bool,
    /// The skill the learned modes run (default: the shipped `assets/skills/transport`).
    #[arg(long, value_name = "DIR")]
    skill: Option<PathBuf>,
    /// Run the learned modes on the stand-ins (straight line, constant stiffness).
    #[arg(long, conflicts_with = "skill")]
    stand_ins: bool,
    /// Also draw the runs as a PNG, like the paper's Fig. 11: progress along the task,
    /// the partner's force and the stiffness against time, one line per mode.
    #[arg(long, value_name = "FILE.png")]
    figure: Option<PathBuf>,
    /// The arm (default: the shipped Panda).
    #[command(flatten)]
    robot: super::robot::RobotArgs,
    /// Replace recordings of the same names in --out.
    #[arg(long)]
    force: bool,
    /// Run the learned modes without the energy tank (to compare; README "Passivity").
    #[arg(long)]
    no_energy_tank: bool,
    /// Instead of --scenario: N transports drawn at random (partner pace and arm, start and
    /// goal, an obstacle or none), each in zero-gravity, learned and, with an obstacle,
    /// learned-avoid, with their totals (tank budget, safety stops, effort ordering).
    #[arg(long, value_name = "N", conflicts_with_all = ["scenario", "mode", "figure"])]
    randomised: Option<usize>,
    /// The seed of --randomised.
    #[arg(long, default_value_t = 1, requires = "randomised")]
    seed: u64,
}

/// A scripted co-manipulation: the task scene, the modes to compare and the virtual
/// human, who behaves the same in every mode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    pub name: String,
    /// Base frame (Z up), m.
    pub scene: TaskScene,
    pub modes: Vec<String>,
    /// `partner` (pushes the carried object; measured as `f_e`) or `teacher`.
    #[serde(default = "default_channel")]
    pub channel: String,
    /// The human's walking speed along the path, m/s.
    #[serde(default = "default_speed")]
    pub speed_m_per_s: f64,
    /// Time held at the start before walking, s.
    #[serde(default = "default_hold")]
    pub hold_s: f64,
    /// Time simulated after the human has arrived, s.
    #[serde(default = "default_settle")]
    pub settle_s: f64,
    /// Human arm stiffness and damping (isotropic), N/m and N s/m.
    #[serde(default = "default_human_stiffness")]
    pub human_stiffness_n_per_m: f64,
    #[serde(default = "default_human_damping")]
    pub human_damping_n_s_per_m: f64,
    /// The partner walks these points (base frame, m) in order and then the scene's goal,
    /// instead of the scene's own path (a wrong push and a return, say).
    #[serde(default)]
    pub human_waypoints_m: Vec<[f64; 3]>,
    /// From this many seconds after the walk starts (after `hold_s`) the partner lets go
    /// and applies no force; 0: the partner never pushes.
    #[serde(default)]
    pub human_release_s: Option<f64>,
    /// Orientation hold of the `learned` modes, N m/rad (default
    /// `LEARNED_ORIENTATION_HOLD_NM_PER_RAD`, 10; 0: none, the paper's position-only
    /// control). See `CartesianGains::learned_orientation_nm_per_rad`.
    #[serde(default = "default_orientation_hold")]
    pub orientation_hold_nm_per_rad: f64,
}

fn default_channel() -> String {
    "partner".into()
}
fn default_speed() -> f64 {
    0.15
}
fn default_hold() -> f64 {
    0.0
}
fn default_orientation_hold() -> f64 {
    LEARNED_ORIENTATION_HOLD_NM_PER_RAD
}
fn default_settle() -> f64 {
    1.0
}
fn default_human_stiffness() -> f64 {
    150.0
}
fn default_human_damping() -> f64 {
    20.0
}

impl Scenario {
    /// The paper's comparison: carry the object past one obstacle from start to goal.
    pub fn transport() -> Self {
        Self {
            name: "transport".into(),
            scene: transport_scene(),
            modes: vec![
                "zero-gravity".into(),
                "learned".into(),
                "learned-avoid".into(),
            ],
            channel: default_channel(),
            speed_m_per_s: default_speed(),
            hold_s: default_hold(),
            settle_s: default_settle(),
            human_stiffness_n_per_m: default_human_stiffness(),
            human_damping_n_s_per_m: default_human_damping(),
            human_waypoints_m: Vec::new(),
            human_release_s: None,
            orientation_hold_nm_per_rad: default_orientation_hold(),
        }
    }

    /// A built-in name or a JSON file; errors name the file, line and field.
    pub fn resolve(name_or_path: &str) -> anyhow::Result<Self> {
        if name_or_path == "transport" {
            return Ok(Self::transport());
        }
        let path = Path::new(name_or_path);
        if !path.exists() {
            anyhow::bail!(
                "unknown scenario '{name_or_path}': not a built-in (transport) and no such file"
            );
        }
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("{}: cannot read the scenario", path.display()))?;
        let scenario: Scenario = serde_json::from_str(&text).map_err(|e| {
            anyhow::anyhow!(
                "{}: line {}, column {}: {e}",
                path.display(),
                e.line(),
                e.column()
            )
        })?;
        scenario
            .validate()
            .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        Ok(scenario)
    }

    /// Checks every field against its practical range (`core_lib::limits`); the error
    /// names the field. New fields get their check here.
    fn validate(&self) -> anyhow::Result<()> {
        use impedance_lfd_core::limits::{
            MAX_DURATION_S, check_file_name, check_range, check_scene,
        };
        check_file_name("name", &self.name)?;
        check_scene("scene", &self.scene)?;
        check_range("speed_m_per_s", self.speed_m_per_s, 0.01, 2.0, "m/s")?;
        check_range("hold_s", self.hold_s, 0.0, MAX_DURATION_S, "s")?;
        check_range("settle_s", self.settle_s, 0.0, MAX_DURATION_S, "s")?;
        // 0 is "hands off"; a human arm is a few hundred N/m.
        check_range(
            "human_stiffness_n_per_m",
            self.human_stiffness_n_per_m,
            0.0,
            1e4,
            "N/m",
        )?;
        check_range(
            "human_damping_n_s_per_m",
            self.human_damping_n_s_per_m,
            0.0,
            1e3,
            "N s/m",
        )?;
        if self.human_waypoints_m.len() > impedance_lfd_core::limits::MAX_SCENE_ITEMS {
            anyhow::bail!(
                "field `human_waypoints_m`: {} points, at most {}",
                self.human_waypoints_m.len(),
                impedance_lfd_core::limits::MAX_SCENE_ITEMS
            );
        }
        for (i, p) in self.human_waypoints_m.iter().enumerate() {
            impedance_lfd_core::limits::check_point(&format!("human_waypoints_m[{i}]"), p)?;
        }
        if let Some(release) = self.human_release_s {
            check_range("human_release_s", release, 0.0, MAX_DURATION_S, "s")?;
        }
        // franka_ros allows 0-30 N m/rad of rotational stiffness.
        check_range(
            "orientation_hold_nm_per_rad",
            self.orientation_hold_nm_per_rad,
            0.0,
            30.0,
            "N m/rad",
        )?;
        let walk_s = self.corner_path_length_m() / self.speed_m_per_s;
        let total_s = self.hold_s + walk_s + self.settle_s;
        if total_s > MAX_DURATION_S {
            anyhow::bail!(
                "fields `hold_s`, `speed_m_per_s`, `settle_s`: the run would last at least {total_s:.0} s ({walk_s:.0} s walking), more than {MAX_DURATION_S} s"
            );
        }
        if self.modes.is_empty() {
            anyhow::bail!("field `modes`: lists no mode");
        }
        for (i, mode) in self.modes.iter().enumerate() {
            mode.parse::<ControllerKind>()
                .map_err(|e| anyhow::anyhow!("field `modes`: {e}"))?;
            if self.modes[..i].contains(mode) {
                anyhow::bail!("field `modes`: '{mode}' is listed twice");
            }
        }
        self.channel()?;
        Ok(())
    }

    /// The points the partner walks between the start and the goal: `human_waypoints_m`,
    /// or the scene's via points without them.
    fn partner_waypoints(&self) -> &[[f64; 3]] {
        if self.human_waypoints_m.is_empty() {
            &self.scene.via_points_m
        } else {
            &self.human_waypoints_m
        }
    }

    /// Length of the polyline start - partner's waypoints - goal, m (the walk without
    /// detours).
    fn corner_path_length_m(&self) -> f64 {
        let corners: Vec<&[f64; 3]> = std::iter::once(&self.scene.start_m)
            .chain(self.partner_waypoints())
            .chain(std::iter::once(&self.scene.goal_m))
            .collect();
        corners.windows(2).map(|w| distance_m(*w[0], *w[1])).sum()
    }

    fn channel(&self) -> anyhow::Result<HumanChannel> {
        match self.channel.as_str() {
            "partner" => Ok(HumanChannel::Partner),
            "teacher" => Ok(HumanChannel::Teacher),
            other => anyhow::bail!("field `channel`: '{other}', expected partner or teacher"),
        }
    }
}

/// The summary of one run. Field names are part of the CLI's contract.
#[derive(Debug, Clone, Serialize)]
pub struct RunSummary {
    pub scenario: String,
    pub mode: String,
    /// Integral of `|f_e|` over the run, N s.
    pub effort_ns: f64,
    pub final_goal_distance_m: f64,
    /// Path length of the end effector over the run, m.
    pub travel_m: f64,
    /// Largest distance of the end effector from the skill's nominal plan (from the
    /// scene's start, no obstacle avoidance; the straight path through the via points
    /// without a skill), m.
    pub max_path_deviation_m: f64,
    /// Largest `|f_c|` the controller commanded after the first 0.5 s, N.
    pub peak_control_force_n: f64,
    /// Smallest distance between the end effector and an obstacle's surface, m
    /// (negative inside); `null` without obstacles.
    pub min_obstacle_clearance_m: Option<f64>,
    /// The same to the safety sphere, m.
    pub min_safety_clearance_m: Option<f64>,
    /// Integral over the run of the net force the arm's and the carried object's
    /// colliders took from contacts (obstacles, table), N s: 0 when nothing but the
    /// person touched the arm. The clearance above is the tip's only; this is the whole
    /// arm's.
    pub contact_impulse_ns: f64,
    /// Largest net contact force in one step, N.
    pub peak_contact_force_n: f64,
    pub peak_torque_nm: f64,
    pub limiter_clips: u64,
    /// The safety stop that halted the arm, if one did (`null`: none).
    pub safety_stop: Option<String>,
    /// Largest eigenvalue of the commanded stiffness: its peak and its mean over the run
    /// (N/m; 0 for zero-gravity).
    pub peak_stiffness_n_per_m: f64,
    pub mean_stiffness_n_per_m: f64,
    /// Simulated over wall time of the physics steps after the first update.
    pub real_time_factor: f64,
    /// Wall time of the first update, ms: where the learned modes plan their reference
    /// and build their controller (tens of ms), which would otherwise dominate the speed
    /// of a short run.
    pub first_update_ms: f64,
    pub simulated_s: f64,
    pub recording: PathBuf,
    /// What `learned` / `learned-avoid` ran: the skill's directory or the stand-ins.
    pub learned_parts: String,
    /// The energy the variable stiffness injected over the run, `int P_var dt`, J (net;
    /// `null` for a mode without a variable stiffness: zero-gravity, fixed, the stand-ins).
    pub energy_injected_j: Option<f64>,
    /// The energy tank's initial energy plus all it stored, J: the most the variable part
    /// may inject (`null` without a tank).
    pub tank_budget_j: Option<f64>,
    /// The tank's lowest level over the run, J (`null` without a tank).
    pub tank_energy_min_j: Option<f64>,
    /// The worst Kronander-Billard margin, 1/s, and the time with a negative one, s
    /// (`null` without a variable stiffness).
    pub kb_margin_min: Option<f64>,
    pub kb_violation_s: Option<f64>,
}

/// Per-step tracking of the run's clearances, travel, deviation and forces.
#[derive(Resource, Debug, Default)]
struct RunTracker {
    obstacles: Vec<([f64; 3], f64, f64)>,
    /// The nominal plan the deviation is measured from (base frame).
    nominal: Vec<nalgebra::Vector3<f64>>,
    last_position: Option<nalgebra::Vector3<f64>>,
    travel_m: f64,
    max_path_deviation_m: f64,
    peak_control_force_n: f64,
    min_clearance_m: f64,
    min_safety_clearance_m: f64,
    contact_impulse_ns: f64,
    peak_contact_force_n: f64,
    /// Largest and summed (per step) largest stiffness eigenvalue, N/m.
    peak_stiffness_n_per_m: f64,
    stiffness_sum: f64,
    steps: u64,
}

/// Physics steps between two samples of the path deviation (100 Hz, as the recordings).
const DEVIATION_EVERY_STEPS: u64 = 10;

/// The control force is judged from this time on, s (the first instants may carry the
/// start's transient).
const CONTROL_FORCE_FROM_S: f64 = 0.5;

fn track_run(
    end_effector: Res<EndEffectorState>,
    arm: Res<RobotArm>,
    mut tracker: ResMut<RunTracker>,
) {
    let x = base_from_world(end_effector.position);
    let tracker = &mut *tracker;
    let contact_n = arm.contact_force_world.length() as f64;
    tracker.contact_impulse_ns += contact_n / PHYSICS_HZ;
    tracker.peak_contact_force_n = tracker.peak_contact_force_n.max(contact_n);
    let p = nalgebra::Vector3::from(x);
    if let Some(last) = tracker.last_position {
        tracker.travel_m += (p - last).norm();
    }
    tracker.last_position = Some(p);
    // The deviation is a search over the whole plan (about a thousand segments): at the
    // recordings' 100 Hz, not every step (every step it halved the run's speed).
    if tracker.steps.is_multiple_of(DEVIATION_EVERY_STEPS) {
        tracker.max_path_deviation_m = tracker
            .max_path_deviation_m
            .max(distance_to_polyline(&p, &tracker.nominal));
    }
    if tracker.steps as f64 / PHYSICS_HZ >= CONTROL_FORCE_FROM_S {
        tracker.peak_control_force_n = tracker
            .peak_control_force_n
            .max(end_effector.f_c.length() as f64);
    }
    let k = nalgebra::Matrix3::from_fn(|r, c| end_effector.stiffness[r][c]);
    let top = k.symmetric_eigenvalues().max();
    tracker.peak_stiffness_n_per_m = tracker.peak_stiffness_n_per_m.max(top);
    tracker.stiffness_sum += top;
    tracker.steps += 1;
    for (centre, radius, safety) in &tracker.obstacles {
        let d = distance_m(x, *centre);
        tracker.min_clearance_m = tracker.min_clearance_m.min(d - radius);
        tracker.min_safety_clearance_m = tracker.min_safety_clearance_m.min(d - safety);
    }
}

/// The plan the path deviation is measured from: the skill's nominal plan from the
/// scene's start (no obstacle avoidance), or the straight path start -> via points ->
/// goal without a skill (stand-ins) or if the plan fails.
fn nominal_plan(skill: Option<&Skill>, scene: &TaskScene) -> Vec<nalgebra::Vector3<f64>> {
    let start = nalgebra::Vector3::from(scene.start_m);
    skill
        .and_then(|s| s.plan(&PlanRequest::from_scene(scene, start, false)).ok())
        .map(|plan| plan_points(&plan))
        .unwrap_or_else(|| {
            std::iter::once(scene.start_m)
                .chain(scene.via_points_m.iter().copied())
                .chain(std::iter::once(scene.goal_m))
                .map(nalgebra::Vector3::from)
                .collect()
        })
}

/// Euclidean distance of two base-frame points, m.
fn distance_m(a: [f64; 3], b: [f64; 3]) -> f64 {
    (nalgebra::Vector3::from(a) - nalgebra::Vector3::from(b)).norm()
}

/// Steps per `update()` of the headless app: every update also runs the per-frame
/// schedules, so fewer, longer updates are faster (a 30 s zero-gravity run, measured
/// before rapier idled without dynamic bodies: 45-67x real time with 10 steps per
/// update, 82-96x with 100). Runs last a whole number of updates.
const STEPS_PER_UPDATE: u32 = 100;

/// One scripted run of the headless simulator: the arm starts at rest at the scene's
/// start, the scripted people act, the controller `kind` runs, and everything is
/// recorded in `out` as `name`.
pub struct ScriptedRun<'a> {
    pub name: String,
    pub scenario: String,
    pub scene: &'a TaskScene,
    pub kind: ControllerKind,
    /// The virtual human (partner or teacher channel), timed from the start.
    pub human: VirtualHuman,
    /// A second person guiding the arm (demonstration runs).
    pub teacher: Option<VirtualHuman>,
    /// Simulated time, s.
    pub duration_s: f64,
    pub out: &'a Path,
    /// The skill for the learned modes (`None`: the stand-ins).
    pub skill: Option<PathBuf>,
    /// The learned modes' orientation hold, N m/rad (0: none).
    pub orientation_hold_nm_per_rad: f64,
    /// The learned modes' energy tank (on by default).
    pub energy_tank: bool,
}

/// The headless app of a scripted run, primed: `arm` (default: the shipped Panda) at
/// rest with its tip at the scene's start, the recorder, the skill and the run's tracker
/// in place, the controller mode not yet switched to `run.kind`.
fn scripted_app(run: &ScriptedRun<'_>, arm: Option<&Chain>) -> anyhow::Result<App> {
    let mut app = headless_app(STEPS_PER_UPDATE);
    if let Some(chain) = arm {
        let arm = RobotArm::for_chain(chain.clone()).map_err(|e| anyhow::anyhow!(e))?;
        app.insert_resource(arm);
    }
    {
        let world = app.world_mut();
        let mut control = world.resource_mut::<RobotControl>();
        control.orientation_hold_nm_per_rad = run.orientation_hold_nm_per_rad;
        control.energy_tank = run.energy_tank;
    }
    app.insert_resource(Recorder::new(run.out.to_owned(), 100.0))
        .insert_resource(SkillSource(run.skill.clone()))
        .insert_resource(RunTracker {
            obstacles: run
                .scene
                .obstacles
                .iter()
                .map(|o| (o.center_m, o.radius_m, o.safety_radius_m))
                .collect(),
            min_clearance_m: f64::INFINITY,
            min_safety_clearance_m: f64::INFINITY,
            ..RunTracker::default()
        })
        .add_systems(FixedUpdate, track_run.in_set(SimSystems::Record));
    let world = app.world_mut();
    {
        let mut layout = world.resource_mut::<SceneLayout>();
        layout.scene = run.scene.clone();
        layout.revision += 1;
    }
    // Initial conditions: the arm at rest with its tip at the scene's start.
    {
        let mut arm = world.resource_mut::<RobotArm>();
        let start = nalgebra::Vector3::from(run.scene.start_m);
        let q = position_ik(&arm.sim.chain, &start, &arm.ready_q, 1e-5).with_context(|| {
            format!(
                "cannot place the arm '{}' at the scene's start {:?} (out of its reach?)",
                arm.sim.chain.name, run.scene.start_m
            )
        })?;
        arm.place_at(&q).map_err(|e| anyhow::anyhow!(e))?;
    }
    prime_headless(&mut app);
    let world = app.world_mut();
    if run.kind.is_learned()
        && let Some(error) = world.resource::<ActiveSkill>().error.clone()
    {
        anyhow::bail!("{error} (pass --stand-ins to run the stand-ins)");
    }
    let nominal = nominal_plan(world.resource::<ActiveSkill>().skill.as_deref(), run.scene);
    world.resource_mut::<RunTracker>().nominal = nominal;
    Ok(app)
}

/// Runs `run` on the shipped Panda and summarises it.
pub fn run_scripted(run: ScriptedRun<'_>) -> anyhow::Result<RunSummary> {
    run_scripted_on(run, None)
}

/// Runs `run` on `arm` (default: the shipped Panda) and summarises it.
pub fn run_scripted_on(run: ScriptedRun<'_>, arm: Option<&Chain>) -> anyhow::Result<RunSummary> {
    let mut app = scripted_app(&run, arm)?;
    let world = app.world_mut();
    world.resource_mut::<ControlMode>().0 = run.kind;
    world.insert_resource(run.human);
    if let Some(teacher) = run.teacher {
        world.insert_resource(VirtualTeacher(teacher));
    }
    let joints = world.resource::<JointState>().q.len();
    world
        .resource_mut::<Recorder>()
        .start(&run.name, joints, run.kind.name(), "script", run.scene)
        .with_context(|| format!("cannot start the recording in {}", run.out.display()))?;

    // At least two: the first update's time is reported apart from the rest.
    let updates = ((run.duration_s * 1000.0 / STEPS_PER_UPDATE as f64).ceil() as usize).max(2);
    let started = Instant::now();
    app.update();
    let first_update_ms = started.elapsed().as_secs_f64() * 1e3;
    let steady = Instant::now();
    for _ in 1..updates {
        if super::interrupted() {
            break;
        }
        app.update();
    }
    let steady_s = steady.elapsed().as_secs_f64();
    let world = app.world_mut();
    let recording = world
        .resource_mut::<Recorder>()
        .stop()
        .with_context(|| format!("cannot finish the recording in {}", run.out.display()))?;
    if super::interrupted() {
        anyhow::bail!("interrupted; {} holds the run so far", recording.display());
    }
    let goal = run.scene.goal_m;
    let x = base_from_world(world.resource::<EndEffectorState>().position);
    let final_goal_distance_m = distance_m(x, goal);
    let limiter = world.resource::<LimiterStatus>();
    let tracker = world.resource::<RunTracker>();
    let has_obstacles = !tracker.obstacles.is_empty();
    let passivity = world.resource::<PassivityStatus>().0;
    let variable = passivity.variable.then_some(passivity);
    Ok(RunSummary {
        scenario: run.scenario,
        mode: run.kind.name().into(),
        effort_ns: world.resource::<HumanEffort>().effort_ns,
        final_goal_distance_m,
        travel_m: tracker.travel_m,
        max_path_deviation_m: tracker.max_path_deviation_m,
        peak_control_force_n: tracker.peak_control_force_n,
        min_obstacle_clearance_m: has_obstacles.then_some(tracker.min_clearance_m),
        min_safety_clearance_m: has_obstacles.then_some(tracker.min_safety_clearance_m),
        contact_impulse_ns: tracker.contact_impulse_ns,
        peak_contact_force_n: tracker.peak_contact_force_n,
        peak_torque_nm: limiter.peak_torque_nm,
        limiter_clips: limiter.clips,
        safety_stop: world.resource::<RobotArm>().last_stop.clone(),
        peak_stiffness_n_per_m: tracker.peak_stiffness_n_per_m,
        mean_stiffness_n_per_m: tracker.stiffness_sum / tracker.steps.max(1) as f64,
        real_time_factor: (updates - 1) as f64 * STEPS_PER_UPDATE as f64
            / PHYSICS_HZ
            / steady_s.max(1e-9),
        first_update_ms,
        simulated_s: updates as f64 * STEPS_PER_UPDATE as f64 / PHYSICS_HZ,
        recording,
        learned_parts: if run.kind.is_learned() {
            world.resource::<ActiveSkill>().description()
        } else {
            "-".into()
        },
        energy_injected_j: passivity.injected_j(),
        tank_budget_j: passivity.tank.map(|t| t.budget_j),
        tank_energy_min_j: passivity.tank_energy_min_j,
        kb_margin_min: variable.and_then(|p| p.kb_margin_min_per_s),
        kb_violation_s: variable.map(|p| p.kb_violation_s),
    })
}

/// The recording of `kind`'s run of `scenario`.
fn recording_name(scenario: &Scenario, kind: ControllerKind) -> String {
    format!("{}-{}", scenario.name, kind.name())
}

/// What a scenario's runs use besides the scenario: the recordings' directory, the skill
/// (`None`: the stand-ins), the arm (`None`: the shipped Panda) and the energy tank.
pub struct RunSetup<'a> {
    pub out: &'a Path,
    pub skill: Option<PathBuf>,
    pub arm: Option<&'a Chain>,
    pub energy_tank: bool,
}

pub(super) fn run_mode(
    scenario: &Scenario,
    kind: ControllerKind,
    setup: &RunSetup<'_>,
) -> anyhow::Result<RunSummary> {
    let channel = scenario.channel()?;
    let mut human = VirtualHuman::new(
        Vec::new(),
        scenario.human_stiffness_n_per_m as f32,
        scenario.human_damping_n_s_per_m as f32,
        channel,
    )
    .along_waypoints(
        &scenario.scene,
        scenario.partner_waypoints(),
        scenario.speed_m_per_s,
        scenario.hold_s,
        channel,
    );
    // A partner of stiffness 0 has hands off: no force at all, not even damping.
    human.release_at_s = if scenario.human_stiffness_n_per_m == 0.0 {
        Some(0.0)
    } else {
        scenario.human_release_s.map(|t| scenario.hold_s + t)
    };
    let script_s = human.path.last().map_or(0.0, |w| w.t_s);
    let run = ScriptedRun {
        name: recording_name(scenario, kind),
        scenario: scenario.name.clone(),
        scene: &scenario.scene,
        kind,
        human,
        teacher: None,
        duration_s: script_s + scenario.settle_s,
        out: setup.out,
        skill: setup.skill.clone(),
        orientation_hold_nm_per_rad: scenario.orientation_hold_nm_per_rad,
        energy_tank: setup.energy_tank,
    };
    run_scripted_on(run, setup.arm)
}

/// The recordings' directory: `--out`, or a fresh one under the system's temp named after
/// `name`; created if missing.
fn recordings_dir(args: &SimArgs, name: &str) -> anyhow::Result<PathBuf> {
    let out = match &args.out {
        Some(dir) => dir.clone(),
        None => impedance_lfd_core::fsutil::scratch_dir(&format!("sim-{name}"))
            .context("cannot create a directory for the recordings")?,
    };
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    Ok(out)
}

/// The skill the learned modes run: `--skill`, the shipped one, or none with `--stand-ins`.
fn chosen_skill(args: &SimArgs) -> Option<PathBuf> {
    (!args.stand_ins).then(|| args.skill.clone().unwrap_or_else(default_skill_dir))
}

/// The most scenarios `--randomised` draws.
const MAX_RANDOMISED: usize = 10_000;

/// `sim --headless --randomised N`: the drawn scenarios' recordings go where a scenario's
/// would (replaced only with --force).
fn run_randomised(args: &SimArgs, count: usize) -> anyhow::Result<()> {
    if count == 0 || count > MAX_RANDOMISED {
        anyhow::bail!("--randomised: {count} scenarios, expected 1 to {MAX_RANDOMISED}");
    }
    let scenarios = super::randomised::draw_scenarios(count, args.seed);
    let out = recordings_dir(args, "randomised")?;
    let names: Vec<String> = scenarios
        .iter()
        .flat_map(|s| {
            s.modes
                .iter()
                .filter_map(|m| m.parse().ok())
                .map(move |kind| recording_name(s, kind))
        })
        .collect();
    super::output::clear_recordings(&out, &names, args.force)?;
    let arm = args.robot.load_chosen()?;
    let setup = RunSetup {
        out: &out,
        skill: chosen_skill(args),
        arm: arm.as_ref(),
        energy_tank: !args.no_energy_tank,
    };
    if !args.json {
        println!("recordings in {}", out.display());
    }
    super::randomised::run(scenarios, args.seed, &setup, args.json)
}

pub fn run(args: SimArgs) -> anyhow::Result<()> {
    if !args.headless {
        anyhow::bail!(
            "sim runs headless only (pass --headless); the bare command opens the window"
        );
    }
    if let Some(count) = args.randomised {
        return run_randomised(&args, count);
    }
    let scenario = Scenario::resolve(&args.scenario)?;
    let modes: Vec<ControllerKind> = match &args.mode {
        Some(mode) => vec![mode.parse().map_err(|e| anyhow::anyhow!("--mode: {e}"))?],
        None => scenario
            .modes
            .iter()
            .map(|m| m.parse())
            .collect::<Result<_, _>>()
            .map_err(|e| anyhow::anyhow!("scenario modes: {e}"))?,
    };
    let out = recordings_dir(&args, &scenario.name)?;
    let names: Vec<String> = modes
        .iter()
        .map(|k| recording_name(&scenario, *k))
        .collect();
    if let Some(figure) = &args.figure
        && !args.force
        && figure.symlink_metadata().is_ok()
    {
        super::output::replace_or_refuse(std::slice::from_ref(figure), false)?;
    }
    super::output::clear_recordings(&out, &names, args.force)?;
    let arm = args.robot.load_chosen()?;
    let setup = RunSetup {
        out: &out,
        skill: chosen_skill(&args),
        arm: arm.as_ref(),
        energy_tank: !args.no_energy_tank,
    };
    let mut runs = Vec::new();
    for kind in modes {
        runs.push(run_mode(&scenario, kind, &setup)?);
    }
    if let Some(figure) = &args.figure {
        let recordings = runs
            .iter()
            .map(|r| load_recording(&r.recording).map(|rec| (r.mode.clone(), rec)))
            .collect::<Result<Vec<_>, _>>()?;
        let labelled: Vec<(String, &Recording)> =
            recordings.iter().map(|(m, r)| (m.clone(), r)).collect();
        write_comanipulation_figure(&labelled, figure)?;
    }
    if args.json {
        print_json(&serde_json::json!({ "runs": runs }))?;
        return Ok(());
    }
    let mut table = Table::new([
        "mode",
        "effort_ns",
        "goal_dist_m",
        "clearance_m",
        "contact_ns",
        "peak_tau_nm",
        "clips",
        "K_mean/peak",
        "injected_J",
        "tank_min_J",
        "kb_min_1/s",
        "x_real_time",
        "first_update_ms",
    ]);
    for r in &runs {
        table.row(vec![
            r.mode.clone(),
            format!("{:.3}", r.effort_ns),
            format!("{:.4}", r.final_goal_distance_m),
            r.min_obstacle_clearance_m
                .map_or("-".into(), |c| format!("{c:.4}")),
            format!("{:.2}", r.contact_impulse_ns),
            format!("{:.1}", r.peak_torque_nm),
            r.limiter_clips.to_string(),
            format!(
                "{:.0}/{:.0}",
                r.mean_stiffness_n_per_m, r.peak_stiffness_n_per_m
            ),
            r.energy_injected_j
                .map_or("-".into(), |e| format!("{e:.4}")),
            r.tank_energy_min_j
                .map_or("-".into(), |e| format!("{e:.3}")),
            r.kb_margin_min.map_or("-".into(), |m| format!("{m:.1}")),
            format!("{:.1}", r.real_time_factor),
            format!("{:.1}", r.first_update_ms),
        ]);
    }
    println!(
        "scenario {} ({} channel), recordings in {}",
        scenario.name,
        scenario.channel,
        out.display()
    );
    table.print();
    if let Some(r) = runs.iter().find(|r| r.learned_parts != "-") {
        println!("learned modes: {}", r.learned_parts);
    }
    Ok(())
}
