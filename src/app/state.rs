//! Resources shared between the plugins: the human's intent, the arm's end-effector
//! state, the task scene, the controller mode and selection, the skill in use and its
//! planned reference. Each has one writer and any number of readers, so the plugins never
//! reach into each other.
//!
//! Positions and forces here are in the app's world frame unless a field says otherwise;
//! [`super::frame`] converts.

use std::path::PathBuf;
use std::sync::Arc;

use bevy::prelude::*;
use impedance_lfd_core::recording::TaskScene;
use impedance_lfd_core::robot::PassivityReading;
use impedance_lfd_core::robot::control::{ControllerKind, LEARNED_ORIENTATION_HOLD_NM_PER_RAD};
use impedance_lfd_core::skill::{Skill, SkillError};
use nalgebra::Vector3;

/// The physics and control rate, Hz.
pub const PHYSICS_HZ: f64 = 1000.0;
/// One physics step, s.
pub const PHYSICS_DT: f32 = (1.0 / PHYSICS_HZ) as f32;
/// Gravity, m/s^2, along Bevy's -Y (world Y is up).
pub const GRAVITY: f32 = 9.81;

/// Whether rapier runs in this physics step, and whether its solver steps.
///
/// rapier's solver only matters for dynamic bodies: the arm is integrated by the core,
/// and its contacts with fixed bodies are computed by the robot plugin from the shapes,
/// so nothing reads rapier's state unless a dynamic body exists (a box to push, the
/// falling ball of the tests). Without one, rapier's ~18 systems run once per frame
/// (keeping its bodies and colliders at most a frame behind, so that a dynamic body
/// spawned later starts from current poses) instead of at 1 kHz.
#[derive(Resource, Debug, Default)]
pub struct RapierWork {
    /// A dynamic body exists: rapier syncs, solves and writes back every step.
    pub solving: bool,
    /// No step of this frame has synced rapier yet.
    pub sync_due: bool,
}

/// Which of the two human channels an input drives (section 5 of the paper: one person
/// guides the arm, another holds the object).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Hash)]
pub enum HumanChannel {
    /// Kinesthetic guidance of the end effector: the motion being taught.
    #[default]
    Teacher,
    /// A push or pull on the carried object, read as `f_e` by the wrist sensor.
    Partner,
}

/// Where the current human force comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Hash)]
pub enum ForceSource {
    #[default]
    None,
    Mouse,
    Keyboard,
    Script,
    Replay,
}

impl ForceSource {
    /// The name used in recordings' sidecars.
    pub fn name(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Mouse => "mouse",
            Self::Keyboard => "keyboard",
            Self::Script => "script",
            Self::Replay => "replay",
        }
    }
}

/// The human's intent for the next physics step: one force per channel, world frame, N.
/// Every source (mouse, keyboard, script, replay) writes this and only this; the robot
/// plugin applies it and never knows which source wrote it.
#[derive(Resource, Debug, Clone, Default)]
pub struct HumanIntent {
    /// Force on the end effector (teacher channel), N, world frame.
    pub teacher_force: Vec3,
    /// Force on the carried object (partner channel), N, world frame.
    pub partner_force: Vec3,
    /// The source that wrote this step's forces.
    pub source: ForceSource,
    /// The channel keyboard and mouse currently drive.
    pub active_channel: HumanChannel,
    /// How many times a requested force was above [`HumanIntent::MAX_FORCE_N`] and was
    /// clipped to it.
    pub clipped_count: u64,
    /// The largest force magnitude requested so far, N (before clipping).
    pub max_requested_n: f32,
}

impl HumanIntent {
    /// Forces above this magnitude are clipped and counted (N). A person pushing a
    /// co-manipulated object rarely exceeds 50 N; 150 N is "absurd".
    pub const MAX_FORCE_N: f32 = 150.0;

    /// Clips `force` to [`Self::MAX_FORCE_N`], counting the clip; returns the force to use.
    pub fn clip(&mut self, force: Vec3) -> Vec3 {
        let magnitude = force.length();
        if !magnitude.is_finite() {
            self.clipped_count += 1;
            return Vec3::ZERO;
        }
        self.max_requested_n = self.max_requested_n.max(magnitude);
        if magnitude > Self::MAX_FORCE_N {
            self.clipped_count += 1;
            force * (Self::MAX_FORCE_N / magnitude)
        } else {
            force
        }
    }
}

/// The end effector as the app sees it after each physics step, written by the robot
/// plugin. World frame (m, m/s, m/s^2) plus the base-frame values that go into
/// recordings and the learning code.
#[derive(Resource, Debug, Clone, Default)]
pub struct EndEffectorState {
    pub position: Vec3,
    pub rotation: Quat,
    pub velocity: Vec3,
    /// Measured interaction force on the carried object (wrist sensor), N, world frame.
    pub f_e: Vec3,
    /// Commanded Cartesian control force `f_c`, N, world frame.
    pub f_c: Vec3,
    /// The controller's reference `x_r`, world frame (`None` for zero-gravity).
    pub reference: Option<Vec3>,
    /// The stiffness in use, N/m, base frame, row-major.
    pub stiffness: [[f64; 3]; 3],
}

/// The task scene the motion is planned in (base frame, m): start, goal, obstacles and via
/// points. Scene editing writes it; the planner and the recorder read it.
#[derive(Resource, Debug, Clone, Default)]
pub struct SceneLayout {
    pub scene: TaskScene,
    /// Bumped on every edit, so readers can tell that they must re-plan.
    pub revision: u64,
    /// An item is being dragged: the revision changes every frame until it is let go,
    /// so the controller re-plans once at the end instead of at every step of the drag
    /// (the drawn plan still follows the drag).
    pub editing: bool,
}

/// The controller the arm runs, switchable live.
#[derive(Resource, Debug, Clone, Copy, PartialEq, Eq)]
pub struct ControlMode(pub ControllerKind);

impl Default for ControlMode {
    fn default() -> Self {
        Self(ControllerKind::ZeroGravity)
    }
}

/// The controller selection, switched live: change `kind` or `target_world` and the
/// next physics step applies it. Written from [`ControlMode`] by the robot plugin (or
/// directly by a test or bench); read by the planner and the robot.
#[derive(Resource, Debug, Clone, Copy, PartialEq)]
pub struct RobotControl {
    pub kind: ControllerKind,
    /// `fixed`: the equilibrium of the TCP (world, m); `None` keeps the pose at the
    /// switch. `learned` / `learned-avoid`: the goal the plan goes to; `None` is the
    /// scene's goal (or, in an empty scene, the TCP position at the switch).
    pub target_world: Option<Vec3>,
    /// `learned` / `learned-avoid`: the gripper's orientation hold, N m/rad (on by
    /// default, [`LEARNED_ORIENTATION_HOLD_NM_PER_RAD`]; 0: none, the paper's position-only
    /// control; see `CartesianGains::learned_orientation_nm_per_rad`).
    pub orientation_hold_nm_per_rad: f64,
    /// `learned` / `learned-avoid` with a skill: pay the stiffness above its floor from
    /// the skill's energy tank (on by default; off to compare,
    /// `impedance_lfd_core::robot::passivity`).
    pub energy_tank: bool,
}

impl Default for RobotControl {
    fn default() -> Self {
        Self {
            kind: ControllerKind::ZeroGravity,
            target_world: None,
            orientation_hold_nm_per_rad: LEARNED_ORIENTATION_HOLD_NM_PER_RAD,
            energy_tank: true,
        }
    }
}

/// The skill the learned modes run, where it came from, and why the last one failed to
/// load. Without a skill the learned modes run the stand-ins (a straight line at
/// 0.1 m/s, a constant 300 N/m). Written by the skill plugin.
#[derive(Resource, Default)]
pub struct ActiveSkill {
    pub skill: Option<Arc<Skill>>,
    pub source: Option<PathBuf>,
    pub error: Option<Arc<SkillError>>,
}

impl ActiveSkill {
    /// The skill's identity for plan keys: a hot-swapped skill is a new allocation while
    /// the old one is still alive, so the address changes; 0 for the stand-ins.
    pub fn identity(&self) -> usize {
        self.skill.as_ref().map_or(0, |s| Arc::as_ptr(s) as usize)
    }

    /// What the learned modes' parts are, for readouts and run summaries.
    pub fn description(&self) -> String {
        match (&self.skill, &self.source) {
            (Some(skill), source) => format!(
                "skill {} ({} demonstrations, lead {:.1} cm from a {:.1} N push)",
                source
                    .as_deref()
                    .map_or("(in memory)".into(), |p| p.display().to_string()),
                skill.meta.recordings.len(),
                skill.meta.lead_m * 100.0,
                skill.meta.full_push_n
            ),
            (None, _) => "stand-in: straight-line reference to the goal, constant 300 N/m".into(),
        }
    }
}

/// What a learned controller's plan is made for: the selection, the scene's revision,
/// the skill, and the arm's placements (a placement restarts the controller where the
/// arm now is). A new key means the controller must be re-planned and rebuilt.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControllerPlanKey {
    pub control: RobotControl,
    pub scene_revision: u64,
    pub skill: usize,
    pub arm_placements: u64,
}

/// What a plan that only is drawn is made for (no learned controller runs, or the scene
/// is being dragged): the scene's revision, the mode and the skill.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PreviewPlanKey {
    pub scene_revision: u64,
    pub kind: ControllerKind,
    pub skill: usize,
}

/// What [`PlannedReference`] holds a plan for.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum PlanPurpose {
    /// Nothing planned yet.
    #[default]
    None,
    /// The learned controller's reference, from the tip where the arm was.
    Controller(ControllerPlanKey),
    /// A preview: the skill's plan from the scene's start (or, while a learned mode's
    /// scene is dragged, from the tip), drawn but not run.
    Preview(PreviewPlanKey),
}

/// The learned reference, planned once by the skill plugin in `SimSystems::Plan` (on a
/// worker thread in the window, in the step headless) and consumed by both the robot's
/// controller and the drawn path. Base frame, m.
#[derive(Resource, Debug, Default, Clone)]
pub struct PlannedReference {
    /// The plan's points (empty without a skill or after a planning error).
    pub points: Vec<Vector3<f64>>,
    /// Where it was planned from.
    pub planned_from: Vector3<f64>,
    /// The tangent points of the obstacle wraps.
    pub tangent_points: Vec<Vector3<f64>>,
    /// Smallest clearance of the plan from an avoided obstacle's safety sphere, m.
    pub min_clearance_m: Option<f64>,
    /// Why the plan failed, if it did.
    pub error: Option<String>,
    pub purpose: PlanPurpose,
}

/// The arm's joint state after each physics step, written by the robot plugin (joint
/// order of the URDF chain): positions rad, velocities rad/s, applied torques N m. Empty
/// until the robot plugin fills it; recordings take their joint count from it.
#[derive(Resource, Debug, Clone, Default)]
pub struct JointState {
    pub q: Vec<f64>,
    pub qd: Vec<f64>,
    pub tau: Vec<f64>,
}

/// The torque/force limiter's state for the readouts, written by the robot plugin.
#[derive(Resource, Debug, Clone, Default)]
pub struct LimiterStatus {
    /// True when the last command was clipped by any limit.
    pub active: bool,
    /// Physics steps in which the limiter clipped a command so far.
    pub clips: u64,
    /// Largest absolute commanded joint torque so far, N m.
    pub peak_torque_nm: f64,
    /// Short description of what limited the last command (e.g. "tau4 87 N m"), empty if
    /// nothing.
    pub reason: String,
}

/// The passivity monitor's reading of the running controller (since it was built),
/// written by the robot plugin after each physics step: the energy its variable stiffness
/// injected, the energy tank and the Kronander-Billard margin.
#[derive(Resource, Debug, Clone, Default)]
pub struct PassivityStatus(pub PassivityReading);

/// The human's effort: the integral of `|f_e|` over time (section 4.3 of the paper), N s,
/// accumulated after every physics step.
#[derive(Resource, Debug, Clone, Default)]
pub struct HumanEffort {
    pub effort_ns: f64,
    /// Simulated time integrated so far, s.
    pub elapsed_s: f64,
}

impl HumanEffort {
    /// Adds one step of `dt_s` seconds with interaction force `f_e` (N).
    pub fn accumulate(&mut self, f_e: Vec3, dt_s: f64) {
        let magnitude = f_e.length() as f64;
        if magnitude.is_finite() {
            self.effort_ns += magnitude * dt_s;
        }
        self.elapsed_s += dt_s;
    }
}

/// The ray under the mouse cursor (world frame), written each frame in a window; `None`
/// when the cursor is outside the 3-D view. Headless tests write it directly to simulate
/// a pointer.
#[derive(Resource, Debug, Clone, Copy, Default)]
pub struct PointerRay {
    pub ray: Option<Ray3d>,
    /// The camera's forward direction (world), for camera-facing drag planes.
    pub camera_forward: Option<Vec3>,
}

/// Whether the tool panel holds the pointer or the keyboard this frame, so scene editing
/// and the human inputs leave them alone. Written by the UI plugin; false headless.
#[derive(Resource, Debug, Clone, Copy, Default)]
pub struct UiCapture {
    pub pointer: bool,
    pub keyboard: bool,
}

pub(super) fn plugin(app: &mut App) {
    app.init_resource::<HumanIntent>()
        .init_resource::<EndEffectorState>()
        .init_resource::<SceneLayout>()
        .init_resource::<ControlMode>()
        .init_resource::<RobotControl>()
        .init_resource::<ActiveSkill>()
        .init_resource::<PlannedReference>()
        .init_resource::<JointState>()
        .init_resource::<LimiterStatus>()
        .init_resource::<PassivityStatus>()
        .init_resource::<HumanEffort>()
        .init_resource::<PointerRay>()
        .init_resource::<UiCapture>();
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn absurd_forces_are_clipped_and_counted() {
        let mut intent = HumanIntent::default();
        assert_eq!(
            intent.clip(Vec3::new(10.0, 0.0, 0.0)),
            Vec3::new(10.0, 0.0, 0.0)
        );
        assert_eq!(intent.clipped_count, 0);
        let clipped = intent.clip(Vec3::new(0.0, 1000.0, 0.0));
        assert!((clipped.length() - HumanIntent::MAX_FORCE_N).abs() < 1e-3);
        assert_eq!(intent.clipped_count, 1);
        assert_eq!(intent.max_requested_n, 1000.0);
        assert_eq!(intent.clip(Vec3::new(f32::NAN, 0.0, 0.0)), Vec3::ZERO);
        assert_eq!(intent.clipped_count, 2);
    }
}
