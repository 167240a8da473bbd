//! The robot in the app: the arm (the shipped Panda or any URDF) spawned with one
//! primitive or mesh per visual and collision shape (`spawn.rs`), its torque dynamics
//! stepped by the core at 1 kHz under the selected controller behind the safety limiter
//! (`step.rs`: the controller in `SimSystems::Control`, the integration in
//! `SimSystems::Integrate`), and its links mirrored as rapier kinematic bodies so they
//! touch the table, the obstacles and anything else with a collider (`contacts.rs`, then
//! `publish.rs`, in `SimSystems::Writeback`). The plugin reads only the shared state
//! ([`super::state`]) and names no other plugin.
//!
//! Coupling with rapier (our choice; a rapier multibody takes no joint torques,
//! docs/method.md#rapier-joint-torques): the core integrates the arm (RNEA/CRBA, one
//! semi-implicit Euler step per 1 ms); rapier only detects contacts of the arm's link
//! colliders. After each physics step
//! `contacts::read_arm_contacts` turns every contact point
//! into an external wrench on the touching link for the next step:
//! - against a *dynamic* body (a box the arm pushes), rapier's solver impulse (from its
//!   narrow phase, the only contacts it computes for the arm), divided by
//!   the step, is the force the arm feels (rapier treats the kinematic links as infinitely
//!   heavy, so the arm is slowed by the reaction, the box by the solver);
//! - against a *fixed* body (table, fixed obstacles), which rapier does not solve against
//!   a kinematic body, a compliant normal contact ([`PenaltyContact`]) at each
//!   penetrating point of parry's contact manifold (rapier's geometry; up to four points
//!   for a box face on the table, the stiffness split between them) between the link
//!   collider at its current pose and the fixed collider, after a bounding-box test, plus
//!   Coulomb friction at each point with a stick spring between the link's point that
//!   first touched there and the point of the fixed body it stuck to
//!   ([`Friction`](impedance_lfd_core::robot::Friction)). (rapier's own narrow phase
//!   reported kinematic-fixed pairs only intermittently here: a box pressed on the table
//!   sank 2 cm before a contact showed up; the link colliders therefore keep rapier's
//!   default collision types and its narrow phase skips them.)
//!
//! Friction against dynamic bodies is rapier's (it acts on the body; the arm feels only
//! the normal impulses).
//! The wrenches are found after the step and act during the next one (a 1 ms lag).
//!
//! Frames: the URDF is Z-up in its root frame; the app's world is Y-up with the table top
//! at y = 0 and the robot base at the world origin. [`frame`] is the one place that
//! converts between them; the link entities carry world transforms and their shape
//! children are in the URDF body frames, so nothing else converts.

mod contacts;
mod publish;
mod spawn;
mod step;

use bevy::platform::cell::SyncCell;
use bevy::prelude::*;
use nalgebra::Vector3;

use impedance_lfd_core::recording::TaskScene;
use impedance_lfd_core::robot::{
    ArmSim, CartesianGains, Chain, ClipStats, ControllerKind, ExternalWrench, Integrator,
    LearnedParts, PANDA_ARMATURE_KG_M2, PANDA_READY, PassivityMonitor, Payload, PenaltyContact,
    SafeController, SafetyLimits, build_controller,
};

use super::frame;
use super::state::PHYSICS_HZ;
use super::state::{ControllerPlanKey, RobotControl};
use super::{FrameSystems, SimSystems};

/// The carried object: a box held between the fingers, centred on the TCP.
pub const CARRIED_MASS_KG: f64 = 0.5;
/// Its size along the tip frame's x, y, z (m); z is the approach axis.
pub const CARRIED_SIZE_M: [f64; 3] = [0.04, 0.04, 0.10];

/// The simulated arm: the core's dynamics and the limited controller, with the contact
/// wrenches read back from rapier.
#[derive(Resource)]
pub struct RobotArm {
    pub sim: ArmSim,
    controller: SyncCell<SafeController>,
    /// The contact model against fixed bodies.
    pub contact: PenaltyContact,
    /// Contact wrenches for the next step (root frame), preallocated.
    wrenches: Vec<ExternalWrench>,
    /// Body frames in the world after the last step, preallocated.
    body_world: Vec<Transform>,
    /// Contact points that pushed on the arm after the last step.
    pub contact_points: usize,
    /// Sum of the contact forces on the arm after the last step (N, world).
    pub contact_force_world: Vec3,
    /// The last safe stop or dynamics failure, if any.
    pub last_stop: Option<String>,
    /// The selection that is in effect.
    active: RobotControl,
    /// What the running learned controller's plan was made for.
    built_for: Option<ControllerPlanKey>,
    /// Times the arm was put somewhere ([`Self::place_at`], or a reset after a dynamics
    /// failure): a learned controller is re-planned from the new place.
    placements: u64,
    /// The rest pose: where the arm starts and the seed of the start IK.
    pub ready_q: Vec<f64>,
    /// Watches the running controller's variable stiffness (restarted with each
    /// controller built).
    passivity: PassivityMonitor,
}

impl RobotArm {
    /// The shipped Panda at its ready pose, holding the carried object, under
    /// zero-gravity.
    pub fn panda() -> Self {
        Self::new(impedance_lfd_core::robot::panda(), &PANDA_READY).expect("the Panda is valid")
    }

    /// Any arm loaded from URDF, at its ready pose
    /// ([`default_ready_pose`](impedance_lfd_core::robot::default_ready_pose)). Joints
    /// without a reflected rotor inertia get the Menagerie
    /// Panda's (URDF cannot carry it; without it a light wrist joint limit-cycles under
    /// the 1 kHz damping).
    pub fn for_chain(mut chain: Chain) -> Result<Self, ArmError> {
        if chain.joints.iter().all(|j| j.armature == 0.0) {
            chain.set_armature(PANDA_ARMATURE_KG_M2)?;
        }
        let ready_q = impedance_lfd_core::robot::default_ready_pose(&chain).map_err(|source| {
            ArmError::ReadyPointOutOfReach {
                arm: chain.name.clone(),
                joints: chain.dof(),
                source,
            }
        })?;
        Self::new(chain, &ready_q)
    }

    /// Any arm at rest at `ready_q`, holding the carried object at its tip, under
    /// zero-gravity, the limiter's torque limits from the file's effort limits.
    pub fn new(mut chain: Chain, ready_q: &[f64]) -> Result<Self, ArmError> {
        chain.check_joints("the ready pose", ready_q)?;
        let [x, y, z] = CARRIED_SIZE_M;
        chain.set_payload(Some(Payload::solid_box(
            CARRIED_MASS_KG,
            Vector3::new(x, y, z),
            Vector3::zeros(),
        )))?;
        let controller = build_controller(
            ControllerKind::ZeroGravity,
            &chain,
            CartesianGains::default(),
            None,
        )?;
        let controller = SafeController::new(
            &chain,
            controller,
            SafetyLimits::from_chain(&chain),
            ready_q,
        )?;
        let n = chain.dof();
        let passivity = PassivityMonitor::new(&chain);
        let mut sim = ArmSim::new(chain, ready_q, 1.0 / PHYSICS_HZ)?;
        // One dynamics evaluation per 1 ms step instead of RK4's four: the app's fastest
        // time scale (contact springs, ~100 rad/s with the armature) is well resolved, and
        // joint friction absorbs the integrator's slight energy drift.
        sim.integrator = Integrator::SemiImplicitEuler;
        Ok(Self {
            sim,
            controller: SyncCell::new(controller),
            contact: PenaltyContact::default(),
            wrenches: Vec::with_capacity(64),
            body_world: vec![Transform::IDENTITY; n],
            contact_points: 0,
            contact_force_world: Vec3::ZERO,
            last_stop: None,
            active: RobotControl::default(),
            built_for: None,
            placements: 0,
            ready_q: ready_q.to_vec(),
            passivity,
        })
    }

    /// The TCP position (world, m).
    pub fn tip_world(&mut self) -> Vec3 {
        frame::point_to_world(&self.sim.tip_pose().translation.vector)
    }

    /// The scene revision the running learned controller was planned for.
    pub fn planned_revision(&self) -> Option<u64> {
        self.built_for.map(|key| key.scene_revision)
    }

    /// Times the arm was put somewhere (see [`ControllerPlanKey::arm_placements`]).
    pub fn placements(&self) -> u64 {
        self.placements
    }

    /// What the passivity monitor has seen of the running controller.
    pub fn passivity(&self) -> &impedance_lfd_core::robot::PassivityReading {
        self.passivity.reading()
    }

    /// The limited controller (name, clip statistics, last torques).
    pub fn controller(&mut self) -> &mut SafeController {
        self.controller.get()
    }

    /// Clip counts since the start.
    pub fn clip_stats(&mut self) -> ClipStats {
        self.controller.get().stats().clone()
    }

    /// Puts the arm at rest at `q` (initial conditions of a run; the motion itself is
    /// always integrated) and restarts the controller there.
    pub fn place_at(&mut self, q: &[f64]) -> Result<(), ArmError> {
        self.sim.chain.check_joints("q", q)?;
        self.sim.state.q.copy_from_slice(q);
        self.sim.state.qd.fill(0.0);
        let chain = &self.sim.chain;
        // The reset also releases a latched safe stop.
        self.controller.get().reset(chain, q);
        self.passivity.reset();
        self.last_stop = None;
        self.placements += 1;
        Ok(())
    }

    /// Applies a new selection: switches the controller (smoothly, under the rate limit)
    /// or moves its target. A learned controller is built on `parts` (its plan, made for
    /// `plan_key`) whenever that key is new; the other controllers when their kind
    /// changes.
    fn apply(
        &mut self,
        control: &RobotControl,
        learned: Option<(ControllerPlanKey, LearnedParts)>,
    ) -> Result<(), ArmError> {
        let target = control.target_world.map(frame::point_to_root);
        let chain = &self.sim.chain;
        let controller = self.controller.get();
        let rebuild = learned.is_some() || control.kind != self.active.kind;
        if rebuild {
            let (plan_key, parts) = learned.unzip();
            let max_force_n = parts
                .as_ref()
                .and_then(|p| p.max_force_n)
                .unwrap_or(f64::INFINITY);
            let gains = CartesianGains {
                learned_orientation_nm_per_rad: control.orientation_hold_nm_per_rad,
                ..CartesianGains::default()
            };
            let built = build_controller(control.kind, chain, gains, parts)?;
            controller.switch(chain, built, &self.sim.state.q);
            controller.set_max_force(max_force_n)?;
            self.built_for = plan_key;
            self.passivity.reset();
        }
        if control.kind == ControllerKind::Fixed
            && let Some(target) = target
        {
            controller.set_target_position(&target);
        }
        self.active = *control;
        Ok(())
    }
}

/// Why the arm could not be built, placed or switched.
#[derive(Debug, thiserror::Error)]
pub enum ArmError {
    #[error("the arm '{arm}' ({joints} joints) cannot reach its ready point {point:?}: {source}", point = impedance_lfd_core::robot::READY_POINT_M)]
    ReadyPointOutOfReach {
        arm: String,
        joints: usize,
        source: impedance_lfd_core::robot::IkError,
    },
    #[error(transparent)]
    Model(#[from] impedance_lfd_core::robot::RobotError),
    #[error(transparent)]
    Dynamics(#[from] impedance_lfd_core::robot::DynamicsError),
    #[error(transparent)]
    Control(#[from] impedance_lfd_core::robot::ControlError),
    #[error(transparent)]
    Safety(#[from] impedance_lfd_core::robot::SafetyError),
    #[error(transparent)]
    Ik(#[from] impedance_lfd_core::robot::IkError),
    #[error("the learned skill: {0}")]
    Skill(Box<impedance_lfd_core::skill::SkillError>),
}

impl From<impedance_lfd_core::skill::SkillError> for ArmError {
    fn from(e: impedance_lfd_core::skill::SkillError) -> Self {
        Self::Skill(Box::new(e))
    }
}

/// Puts the arm at rest with its tip at the scene's start (position IK from the ready
/// pose, orientation kept); warns and leaves it where it is if the start is out of reach.
pub fn place_arm_at_start(arm: &mut RobotArm, scene: &TaskScene) -> bool {
    let start = Vector3::from(scene.start_m);
    let placed = impedance_lfd_core::robot::position_ik(&arm.sim.chain, &start, &arm.ready_q, 1e-5)
        .map_err(ArmError::from)
        .and_then(|q| arm.place_at(&q));
    if let Err(e) = &placed {
        warn!("robot: cannot start at the scene's start: {e}");
    }
    placed.is_ok()
}

/// A moving body of the arm (`body` = index of its joint + 1) or the fixed base (0).
#[derive(Component, Debug, Clone, Copy)]
pub struct ArmLink {
    pub body: usize,
}

/// A collider riding on arm body `body` (see [`ArmLink`]).
#[derive(Component, Debug, Clone, Copy)]
pub struct ArmCollider {
    pub body: usize,
}

/// The carried object's collider (a child of the last link).
#[derive(Component, Debug)]
pub struct CarriedObject;

pub(super) fn plugin(app: &mut App) {
    // rapier propagates transforms in its own sync step, which needs this resource; the
    // headless app has no TransformPlugin to provide it (a no-op when there is one). The
    // arm does not rely on that propagation: it writes its bodies' global transforms and
    // gives its child colliders theirs at spawn.
    app.init_resource::<bevy::transform::StaticTransformOptimizations>();
    // A caller that chose another arm has inserted it already.
    if !app.world().contains_resource::<RobotArm>() {
        app.insert_resource(RobotArm::panda());
    }
    app.add_systems(
        Startup,
        (spawn::spawn_arm, publish::publish_arm_state).chain(),
    )
    .add_systems(
        FixedUpdate,
        (
            step::follow_control_mode.in_set(SimSystems::ReadInput),
            (step::apply_control_selection, step::tick_controller)
                .chain()
                .in_set(SimSystems::Control),
            step::integrate_arm.in_set(SimSystems::Integrate),
            (contacts::read_arm_contacts, publish::publish_arm_state)
                .chain()
                .in_set(SimSystems::Writeback),
        ),
    )
    .add_systems(Update, step::mirror_link_bodies.before(FrameSystems::Input));
}
