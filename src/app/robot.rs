//! The robot in the app: the shipped Panda spawned from its URDF (one primitive per visual
//! and collision shape), its torque dynamics stepped by the core at 1 kHz under the
//! selected controller behind the safety limiter, and its links mirrored as rapier
//! kinematic bodies so they touch the table, the carried object's obstacles and anything
//! else with a collider.
//!
//! Coupling with rapier (our choice; a rapier multibody takes no joint torques,
//! docs/method.md#rapier-joint-torques): the core integrates
//! the arm (RNEA/CRBA, RK4 at 1 kHz); rapier only detects contacts of the arm's link
//! colliders. After each physics step [`read_arm_contacts`] turns every contact point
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
//!   ([`Friction`](crate::core_lib::robot::Friction)). (rapier's own narrow phase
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

use std::f32::consts::FRAC_PI_2;

use bevy::platform::cell::SyncCell;
use bevy::platform::collections::HashMap;
use bevy::prelude::*;
use bevy_rapier3d::parry::bounding_volume::{Aabb, BoundingVolume};
use bevy_rapier3d::parry::query::{
    ContactManifold, ContactManifoldsWorkspace, DefaultQueryDispatcher, PersistentQueryDispatcher,
};
use bevy_rapier3d::prelude::*;
use bevy_rapier3d::rapier::math::Pose;
use nalgebra::{Isometry3, Vector3};

use crate::core_lib::robot::control::LEARNED_ORIENTATION_HOLD_NM_PER_RAD;
use crate::core_lib::robot::model::LinkGeometry;
use crate::core_lib::robot::{
    ArmSim, CartesianGains, Chain, ClipStats, ConstantImpedance, ControllerKind, ExternalWrench,
    Integrator, LearnedParts, PANDA_ARMATURE_KG_M2, PANDA_READY, Payload, PenaltyContact,
    SafeController, SafetyLimits, Shape, StraightLineReference, build_controller,
};

use super::physics::{PHYSICS_HZ, RapierWork};
use super::recording::RecordingSystems;
use super::scene::palette;
use super::state::{
    ControlMode, EndEffectorState, HumanIntent, JointState, LimiterStatus, SceneLayout,
};
use super::{FrameSystems, SimSystems};
use crate::core_lib::recording::TaskScene;

/// Conversions between the URDF root frame (Z-up, metres, f64) and the app's world
/// (Y-up, f32): world = (x, z, -y) of the root, a rotation of -90 deg about x, with the
/// root at [`frame::BASE_IN_WORLD`].
pub mod frame {
    use bevy::prelude::*;
    use nalgebra::{Isometry3, UnitQuaternion, Vector3};

    /// Where the robot's root link stands: the world origin on the table top.
    pub const BASE_IN_WORLD: Vec3 = crate::app::state::ROBOT_BASE_IN_WORLD;

    /// The rotation taking root-frame vectors to world vectors.
    pub fn root_to_world_rotation() -> Quat {
        Quat::from_rotation_x(-std::f32::consts::FRAC_PI_2)
    }

    pub fn vector_to_world(v: &Vector3<f64>) -> Vec3 {
        Vec3::new(v.x as f32, v.z as f32, -v.y as f32)
    }

    pub fn vector_to_root(v: Vec3) -> Vector3<f64> {
        Vector3::new(v.x as f64, -v.z as f64, v.y as f64)
    }

    pub fn point_to_world(p: &Vector3<f64>) -> Vec3 {
        BASE_IN_WORLD + vector_to_world(p)
    }

    pub fn point_to_root(p: Vec3) -> Vector3<f64> {
        vector_to_root(p - BASE_IN_WORLD)
    }

    /// A root-frame pose as a world transform.
    pub fn pose_to_world(pose: &Isometry3<f64>) -> Transform {
        let q = pose.rotation;
        let rotation = Quat::from_xyzw(q.i as f32, q.j as f32, q.k as f32, q.w as f32);
        Transform::from_translation(point_to_world(&pose.translation.vector))
            .with_rotation(root_to_world_rotation() * rotation)
    }

    /// A pose inside a body (no frame change, only f64 -> f32).
    pub fn local_transform(pose: &Isometry3<f64>) -> Transform {
        let t = pose.translation.vector;
        let q: UnitQuaternion<f64> = pose.rotation;
        Transform::from_xyz(t.x as f32, t.y as f32, t.z as f32).with_rotation(Quat::from_xyzw(
            q.i as f32, q.j as f32, q.k as f32, q.w as f32,
        ))
    }
}

/// The carried object: a box held between the fingers, centred on the TCP.
pub const CARRIED_MASS_KG: f64 = 0.5;
/// Its size along the tip frame's x, y, z (m); z is the approach axis.
pub const CARRIED_SIZE_M: [f64; 3] = [0.04, 0.04, 0.10];

/// The controller selection, switched live: change `kind` or `target_world` and the
/// next physics step applies it.
#[derive(Resource, Debug, Clone, Copy, PartialEq)]
pub struct RobotControl {
    pub kind: ControllerKind,
    /// `fixed`: the equilibrium of the TCP (world, m); `None` keeps the pose at the
    /// switch. `learned` / `learned-avoid`: the goal handed to the
    /// [`LearnedPartsFactory`]; `None` is the TCP position at the switch.
    pub target_world: Option<Vec3>,
    /// `learned` / `learned-avoid`: the gripper's orientation hold, N m/rad (on by
    /// default, [`LEARNED_ORIENTATION_HOLD_NM_PER_RAD`]; 0: none, the paper's position-only
    /// control; see `CartesianGains::learned_orientation_nm_per_rad`).
    pub orientation_hold_nm_per_rad: f64,
}

impl Default for RobotControl {
    fn default() -> Self {
        Self {
            kind: ControllerKind::ZeroGravity,
            target_world: None,
            orientation_hold_nm_per_rad: LEARNED_ORIENTATION_HOLD_NM_PER_RAD,
        }
    }
}

/// What a `learned` / `learned-avoid` controller is built for.
pub struct PartsRequest<'a> {
    pub kind: ControllerKind,
    /// The goal (root frame, m): [`RobotControl::target_world`] or the scene's goal.
    pub goal_root: Vector3<f64>,
    /// The task scene (base frame = root frame) with its obstacles and via points, the
    /// goal replaced by `goal_root`.
    pub scene: &'a TaskScene,
}

/// Builds the learning parts of `learned` / `learned-avoid`. The default is the
/// stand-in: a straight-line reference at 0.1 m/s and a constant 300 N/m stiffness with
/// `K_v = 2 sqrt(K_p)`; the skill plugin replaces it with the trained models.
#[derive(Resource)]
pub struct LearnedPartsFactory {
    pub build: Box<dyn Fn(&Chain, &PartsRequest) -> Result<LearnedParts, String> + Send + Sync>,
    /// What the parts are, for readouts and run summaries.
    pub description: String,
}

impl Default for LearnedPartsFactory {
    fn default() -> Self {
        Self {
            build: Box::new(|_chain, request| {
                Ok(LearnedParts {
                    reference: Box::new(StraightLineReference::new(request.goal_root, 0.1)),
                    policy: Box::new(ConstantImpedance::new(
                        nalgebra::Matrix3::identity() * 300.0,
                        2.0,
                    )),
                    modulation: None,
                    max_force_n: None,
                })
            }),
            description: "stand-in: straight-line reference to the goal, constant 300 N/m".into(),
        }
    }
}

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
    /// The scene revision the learned controller was planned for.
    planned_revision: Option<u64>,
    /// The rest pose: where the arm starts and the seed of the start IK.
    pub ready_q: Vec<f64>,
}

impl RobotArm {
    /// The shipped Panda at its ready pose, holding the carried object, under
    /// zero-gravity.
    pub fn panda() -> Self {
        Self::new(crate::core_lib::robot::panda(), &PANDA_READY).expect("the Panda is valid")
    }

    /// Any arm loaded from URDF, at its ready pose
    /// ([`default_ready_pose`](crate::core_lib::robot::default_ready_pose)). Joints
    /// without a reflected rotor inertia get the Menagerie
    /// Panda's (URDF cannot carry it; without it a light wrist joint limit-cycles under
    /// the 1 kHz damping).
    pub fn for_chain(mut chain: Chain) -> Result<Self, String> {
        if chain.joints.iter().all(|j| j.armature == 0.0) {
            chain
                .set_armature(PANDA_ARMATURE_KG_M2)
                .map_err(|e| e.to_string())?;
        }
        let ready_q = crate::core_lib::robot::default_ready_pose(&chain).map_err(|e| {
            format!(
                "the arm '{}' ({} joints) cannot reach its ready point {:?}: {e}",
                chain.name,
                chain.dof(),
                crate::core_lib::robot::READY_POINT_M
            )
        })?;
        Self::new(chain, &ready_q)
    }

    /// Any arm at rest at `ready_q`, holding the carried object at its tip, under
    /// zero-gravity, the limiter's torque limits from the file's effort limits.
    pub fn new(mut chain: Chain, ready_q: &[f64]) -> Result<Self, String> {
        chain
            .check_joints("the ready pose", ready_q)
            .map_err(|e| e.to_string())?;
        let [x, y, z] = CARRIED_SIZE_M;
        chain
            .set_payload(Some(Payload::solid_box(
                CARRIED_MASS_KG,
                Vector3::new(x, y, z),
                Vector3::zeros(),
            )))
            .map_err(|e| e.to_string())?;
        let controller = build_controller(
            ControllerKind::ZeroGravity,
            &chain,
            CartesianGains::default(),
            None,
        )
        .map_err(|e| e.to_string())?;
        let controller = SafeController::new(
            &chain,
            controller,
            SafetyLimits::from_chain(&chain),
            ready_q,
        )
        .map_err(|e| e.to_string())?;
        let n = chain.dof();
        let mut sim = ArmSim::new(chain, ready_q, 1.0 / PHYSICS_HZ).map_err(|e| e.to_string())?;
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
            planned_revision: None,
            ready_q: ready_q.to_vec(),
        })
    }

    /// The TCP position (world, m).
    pub fn tip_world(&mut self) -> Vec3 {
        frame::point_to_world(&self.sim.tip_pose().translation.vector)
    }

    /// The scene revision the learned controller last planned for.
    pub fn planned_revision(&self) -> Option<u64> {
        self.planned_revision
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
    pub fn place_at(&mut self, q: &[f64]) -> Result<(), String> {
        self.sim
            .chain
            .check_joints("q", q)
            .map_err(|e| e.to_string())?;
        self.sim.state.q.copy_from_slice(q);
        self.sim.state.qd.fill(0.0);
        let chain = &self.sim.chain;
        // The reset also releases a latched safe stop.
        self.controller.get().reset(chain, q);
        self.last_stop = None;
        Ok(())
    }

    /// Applies a new selection: switches the controller (smoothly, under the rate limit)
    /// or moves its target. A learned controller is rebuilt, i.e. re-planned from where
    /// the arm is, when its goal or the scene changes.
    fn apply(
        &mut self,
        control: &RobotControl,
        factory: &LearnedPartsFactory,
        layout: &SceneLayout,
    ) -> Result<(), String> {
        let tip = self.sim.tip_pose().translation.vector;
        let target = control.target_world.map(frame::point_to_root);
        let learned = control.kind.is_learned();
        let rebuild = control.kind != self.active.kind
            || (learned
                && (control.target_world != self.active.target_world
                    || control.orientation_hold_nm_per_rad
                        != self.active.orientation_hold_nm_per_rad
                    || self.planned_revision != Some(layout.revision)));
        let chain = &self.sim.chain;
        let controller = self.controller.get();
        if rebuild {
            let mut max_force_n = f64::INFINITY;
            let parts = if learned {
                let goal_root = target.unwrap_or_else(|| {
                    if layout.scene == TaskScene::default() {
                        tip
                    } else {
                        Vector3::from(layout.scene.goal_m)
                    }
                });
                let mut scene = layout.scene.clone();
                scene.goal_m = [goal_root.x, goal_root.y, goal_root.z];
                let request = PartsRequest {
                    kind: control.kind,
                    goal_root,
                    scene: &scene,
                };
                let parts = (factory.build)(chain, &request)?;
                max_force_n = parts.max_force_n.unwrap_or(f64::INFINITY);
                Some(parts)
            } else {
                None
            };
            let gains = CartesianGains {
                learned_orientation_nm_per_rad: control.orientation_hold_nm_per_rad,
                ..CartesianGains::default()
            };
            let built =
                build_controller(control.kind, chain, gains, parts).map_err(|e| e.to_string())?;
            controller.switch(chain, built, &self.sim.state.q);
            controller
                .set_max_force(max_force_n)
                .map_err(|e| e.to_string())?;
            self.planned_revision = learned.then_some(layout.revision);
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

/// Puts the arm at rest with its tip at the scene's start (position IK from the ready
/// pose, orientation kept); warns and leaves it where it is if the start is out of reach.
pub fn place_arm_at_start(arm: &mut RobotArm, scene: &TaskScene) -> bool {
    let start = Vector3::from(scene.start_m);
    let placed = crate::core_lib::robot::position_ik(&arm.sim.chain, &start, &arm.ready_q, 1e-5)
        .map_err(|e| e.to_string())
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
    app.init_resource::<RobotControl>()
        .init_resource::<LearnedPartsFactory>()
        .add_systems(Startup, (spawn_arm, publish_arm_state).chain())
        .add_systems(
            FixedUpdate,
            (follow_control_mode, apply_control_selection, step_arm)
                .chain()
                .in_set(SimSystems::Control),
        )
        .add_systems(
            FixedUpdate,
            (read_arm_contacts, publish_arm_state)
                .chain()
                .in_set(RobotSystems::Publish)
                .in_set(SimSystems::Record)
                .before(RecordingSystems::Sample),
        )
        .add_systems(Update, mirror_link_bodies.before(FrameSystems::Input));
}

/// The robot's systems after the physics step, for plugins and tests that must run
/// after the arm's state is published.
#[derive(SystemSet, Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum RobotSystems {
    /// Contacts read back and [`EndEffectorState`], [`JointState`], [`LimiterStatus`]
    /// written.
    Publish,
}

/// The mode picked in the panel or by a scenario ([`ControlMode`]) selects the
/// controller; a test or bench may also set [`RobotControl`] directly.
fn follow_control_mode(
    mode: Res<ControlMode>,
    mut control: ResMut<RobotControl>,
    mut last_seen: Local<Option<ControllerKind>>,
) {
    let last = last_seen.get_or_insert(ControlMode::default().0);
    if *last != mode.0 {
        *last = mode.0;
        control.kind = mode.0;
    }
}

/// After the step: the end effector, the joints and the limiter as the other plugins
/// (recording, readouts, the mouse spring) see them.
fn publish_arm_state(
    mut arm: ResMut<RobotArm>,
    intent: Res<HumanIntent>,
    mut end_effector: ResMut<EndEffectorState>,
    mut joints: ResMut<JointState>,
    mut limiter: ResMut<LimiterStatus>,
) {
    let arm = &mut *arm;
    let tip = arm.sim.tip_pose();
    let last_body = arm.sim.chain.dof() - 1;
    let velocity = arm.sim.point_velocity(last_body, &tip.translation.vector);
    end_effector.position = frame::point_to_world(&tip.translation.vector);
    end_effector.rotation = frame::pose_to_world(&tip).rotation;
    end_effector.velocity = frame::vector_to_world(&velocity);
    // The wrist sensor reads what acts on the carried object: the partner's force, not
    // the teacher's hand on the arm.
    end_effector.f_e = intent.partner_force;
    let controller = arm.controller.get();
    let output = controller.raw_output();
    end_effector.f_c = frame::vector_to_world(&output.force_n);
    end_effector.reference = output.reference_m.map(|x_r| frame::point_to_world(&x_r));
    end_effector.stiffness = output
        .stiffness_n_per_m
        .map(|k| std::array::from_fn(|r| std::array::from_fn(|c| k[(r, c)])))
        .unwrap_or_default();
    let n = arm.sim.state.q.len();
    joints.q.resize(n, 0.0);
    joints.qd.resize(n, 0.0);
    joints.tau.resize(n, 0.0);
    joints.q.copy_from_slice(&arm.sim.state.q);
    joints.qd.copy_from_slice(&arm.sim.state.qd);
    joints.tau.copy_from_slice(controller.torque());
    let clips = controller.last_clips();
    limiter.active = !clips.is_empty() || controller.stopped().is_some();
    if limiter.active {
        limiter.clips += 1;
    }
    for tau in controller.torque() {
        limiter.peak_torque_nm = limiter.peak_torque_nm.max(tau.abs());
    }
    limiter.reason.clear();
    if let Some(stop) = controller.stopped() {
        use std::fmt::Write;
        let _ = write!(limiter.reason, "safe stop: {stop}");
    } else if let Some(clip) = clips.first() {
        use std::fmt::Write;
        let _ = match clip.joint {
            Some(j) => write!(
                limiter.reason,
                "{:?} joint {} by {:.2}",
                clip.kind,
                j + 1,
                clip.amount
            ),
            None => write!(limiter.reason, "{:?} by {:.2}", clip.kind, clip.amount),
        };
    }
}

/// Spawns the base (fixed) and one kinematic body per moving joint, each with its link
/// shapes as children: colliders from `<collision>`, meshes from `<visual>` when the
/// render plugins are present, and the carried object on the last link.
fn spawn_arm(
    mut commands: Commands,
    mut arm: ResMut<RobotArm>,
    mut meshes: Option<ResMut<Assets<Mesh>>>,
    mut materials: Option<ResMut<Assets<StandardMaterial>>>,
) {
    let poses: Vec<Isometry3<f64>> = arm.sim.body_poses().to_vec();
    let chain = &arm.sim.chain;
    let n = chain.dof();
    let arm_material = materials.as_deref_mut().map(|m| {
        m.add(StandardMaterial {
            base_color: palette::ARM,
            perceptual_roughness: 0.5,
            ..default()
        })
    });
    let mut bodies = Vec::with_capacity(n + 1);
    let mut body_world = Vec::with_capacity(n + 1);
    for body in 0..=n {
        let (transform, rigid_body) = if body == 0 {
            (
                frame::pose_to_world(&Isometry3::identity()),
                RigidBody::Fixed,
            )
        } else {
            (
                frame::pose_to_world(&poses[body - 1]),
                RigidBody::KinematicPositionBased,
            )
        };
        let entity = commands
            .spawn((
                Name::new(format!("arm body {body}")),
                ArmLink { body },
                transform,
                rigid_body,
                Visibility::default(),
            ))
            .id();
        bodies.push(entity);
        body_world.push(transform);
    }
    let mut loaded = LoadedMeshes::default();
    for link in chain.links.iter() {
        spawn_link_shapes(
            &mut commands,
            (bodies[link.body], body_world[link.body]),
            link,
            meshes.as_deref_mut().map(|m| (m, &mut loaded)),
            arm_material.clone(),
        );
    }
    // The carried object, centred on the TCP, riding on the last body.
    let [x, y, z] = CARRIED_SIZE_M;
    let size = Vec3::new(x as f32, y as f32, z as f32);
    let in_tip = frame::local_transform(&chain.tip_offset);
    let mut object = commands.spawn((
        Name::new("carried object"),
        CarriedObject,
        ArmCollider { body: n },
        in_tip,
        GlobalTransform::from(body_world[n] * in_tip),
        Collider::cuboid(size.x / 2.0, size.y / 2.0, size.z / 2.0),
        ChildOf(bodies[n]),
    ));
    if let (Some(meshes), Some(materials)) = (meshes.as_deref_mut(), materials.as_deref_mut()) {
        object.insert((
            Mesh3d(meshes.add(Cuboid::from_size(size))),
            MeshMaterial3d(materials.add(StandardMaterial {
                base_color: Color::srgb(0.2, 0.45, 0.8),
                ..default()
            })),
        ));
    }
}

/// URDF cylinders and capsules run along z; rapier's and the mesh primitives along y.
fn z_axis_shape_rotation() -> Quat {
    Quat::from_rotation_x(FRAC_PI_2)
}

/// The collider of a primitive, with the rotation that aligns its axis to the URDF's.
fn collider_of(shape: &Shape) -> Option<(Collider, Quat)> {
    Some(match shape {
        Shape::Box { size } => (
            Collider::cuboid(
                size.x as f32 / 2.0,
                size.y as f32 / 2.0,
                size.z as f32 / 2.0,
            ),
            Quat::IDENTITY,
        ),
        Shape::Cylinder { radius, length } => (
            Collider::cylinder(*length as f32 / 2.0, *radius as f32),
            z_axis_shape_rotation(),
        ),
        Shape::Capsule { radius, length } => (
            Collider::capsule_y(*length as f32 / 2.0, *radius as f32),
            z_axis_shape_rotation(),
        ),
        Shape::Sphere { radius } => (Collider::ball(*radius as f32), Quat::IDENTITY),
        Shape::Mesh { approx, .. } => return collider_of(approx),
    })
}

/// The mesh primitive of a shape, with the same axis rotation as [`collider_of`].
fn mesh_of(shape: &Shape) -> (Mesh, Quat) {
    match shape {
        Shape::Box { size } => (
            Cuboid::new(size.x as f32, size.y as f32, size.z as f32).into(),
            Quat::IDENTITY,
        ),
        Shape::Cylinder { radius, length } => (
            Cylinder::new(*radius as f32, *length as f32).into(),
            z_axis_shape_rotation(),
        ),
        Shape::Capsule { radius, length } => (
            Capsule3d::new(*radius as f32, *length as f32).into(),
            z_axis_shape_rotation(),
        ),
        Shape::Sphere { radius } => (Sphere::new(*radius as f32).into(), Quat::IDENTITY),
        Shape::Mesh { approx, .. } => mesh_of(approx),
    }
}

/// The visual mesh files read so far, each once: its asset, or `None` if it could not be
/// read (then the primitive stand-in is drawn, with one warning per file).
#[derive(Default)]
struct LoadedMeshes(HashMap<(std::path::PathBuf, [u64; 3]), Option<Handle<Mesh>>>);

impl LoadedMeshes {
    /// The asset of a mesh file at `scale`, read on first use.
    fn get(
        &mut self,
        path: &std::path::Path,
        scale: &Vector3<f64>,
        assets: &mut Assets<Mesh>,
    ) -> Option<Handle<Mesh>> {
        let key = (
            path.to_owned(),
            [scale.x.to_bits(), scale.y.to_bits(), scale.z.to_bits()],
        );
        self.0
            .entry(key)
            .or_insert_with(|| match crate::core_lib::robot::mesh::load_mesh(path) {
                Ok(mesh) => Some(assets.add(bevy_mesh_of(&mesh, scale))),
                Err(e) => {
                    warn!("robot: {e}; drawing a primitive stand-in");
                    None
                }
            })
            .clone()
    }
}

/// A Bevy mesh of a file's triangles, scaled per axis (normals by the inverse scale).
fn bevy_mesh_of(mesh: &crate::core_lib::robot::mesh::TriangleMesh, scale: &Vector3<f64>) -> Mesh {
    use bevy::asset::RenderAssetUsages;
    use bevy::mesh::{Indices, PrimitiveTopology};
    let s = [scale.x as f32, scale.y as f32, scale.z as f32];
    let positions: Vec<[f32; 3]> = mesh
        .positions
        .iter()
        .map(|p| [p[0] * s[0], p[1] * s[1], p[2] * s[2]])
        .collect();
    let normals: Vec<[f32; 3]> = mesh
        .normals
        .iter()
        .map(|n| {
            let v = Vec3::new(n[0] / s[0], n[1] / s[1], n[2] / s[2]).normalize_or(Vec3::Z);
            [v.x, v.y, v.z]
        })
        .collect();
    Mesh::new(
        PrimitiveTopology::TriangleList,
        RenderAssetUsages::default(),
    )
    .with_inserted_attribute(Mesh::ATTRIBUTE_POSITION, positions)
    .with_inserted_attribute(Mesh::ATTRIBUTE_NORMAL, normals)
    .with_inserted_indices(Indices::U32(mesh.indices.clone()))
}

fn spawn_link_shapes(
    commands: &mut Commands,
    (parent, parent_world): (Entity, Transform),
    link: &LinkGeometry,
    mut meshes: Option<(&mut Assets<Mesh>, &mut LoadedMeshes)>,
    material: Option<Handle<StandardMaterial>>,
) {
    for shape in &link.collisions {
        let Some((collider, axis)) = collider_of(&shape.shape) else {
            continue;
        };
        let mut transform = frame::local_transform(&(link.link_in_body * shape.origin));
        transform.rotation *= axis;
        commands.spawn((
            Name::new(format!("{} collider", link.name)),
            ArmCollider { body: link.body },
            transform,
            // Set now: rapier places a child collider on its body from this at creation.
            GlobalTransform::from(parent_world * transform),
            collider,
            ChildOf(parent),
        ));
    }
    let (Some((meshes, loaded)), Some(material)) = (meshes.as_mut(), material) else {
        return;
    };
    for shape in &link.visuals {
        let file_mesh = match &shape.shape {
            Shape::Mesh { path, scale, .. } => loaded.get(path, scale, meshes),
            _ => None,
        };
        let (handle, axis) = match file_mesh {
            Some(handle) => (handle, Quat::IDENTITY),
            None => {
                let (mesh, axis) = mesh_of(&shape.shape);
                (meshes.add(mesh), axis)
            }
        };
        let mut transform = frame::local_transform(&(link.link_in_body * shape.origin));
        transform.rotation *= axis;
        let material = material.clone();
        commands.spawn((
            Name::new(format!("{} visual", link.name)),
            transform,
            Mesh3d(handle),
            MeshMaterial3d(material),
            ChildOf(parent),
        ));
    }
}

/// Applies a changed [`RobotControl`] to the limited controller.
fn apply_control_selection(
    control: Res<RobotControl>,
    factory: Res<LearnedPartsFactory>,
    layout: Res<SceneLayout>,
    mut arm: ResMut<RobotArm>,
) {
    // A drag re-plans once, when it ends.
    let replan = control.kind.is_learned()
        && arm.planned_revision != Some(layout.revision)
        && !layout.editing;
    if arm.active == *control && !factory.is_changed() && !replan {
        return;
    }
    if let Err(e) = arm.apply(&control, &factory, &layout) {
        warn!("robot: cannot switch to {}: {e}", control.kind);
        arm.last_stop = Some(e);
    }
}

/// One 1 kHz step: the limited controller's torque, the tip force and last step's
/// contact wrenches drive the core dynamics; the link bodies follow.
fn step_arm(
    intent: Res<HumanIntent>,
    mut arm: ResMut<RobotArm>,
    links: Query<(&ArmLink, &mut Transform, &mut GlobalTransform)>,
    rapier: Res<RapierWork>,
) {
    let arm = &mut *arm;
    // The partner pushes on the carried object, held rigidly at the tip: the wrist sensor
    // measures it (the controllers' `f_e`) and the arm feels it.
    let force = frame::vector_to_root(intent.partner_force);
    // The teacher's hand guides the arm itself: felt at the tip, not measured.
    if intent.teacher_force != Vec3::ZERO {
        let tip = arm.sim.tip_pose().translation.vector;
        arm.wrenches.push(ExternalWrench {
            body: arm.sim.chain.dof() - 1,
            point: tip,
            force: frame::vector_to_root(intent.teacher_force),
            moment: Vector3::zeros(),
        });
    }
    match arm
        .sim
        .step_controlled(arm.controller.get(), &force, &arm.wrenches)
    {
        Ok(None) => {}
        Ok(Some(stop)) => {
            if arm.last_stop.is_none() {
                warn!("robot: {stop}");
            }
            arm.last_stop = Some(stop.to_string());
        }
        Err(e) => {
            // The dynamics failed (a NaN state): restart at rest where the arm was, or at
            // the ready pose if that is not finite.
            warn!("robot: dynamics failed ({e}); resetting the arm");
            arm.last_stop = Some(e.to_string());
            let q = if arm.sim.state.q.iter().all(|v| v.is_finite()) {
                arm.sim.state.q.clone()
            } else {
                arm.ready_q.clone()
            };
            arm.sim.state.q.copy_from_slice(&q);
            arm.sim.state.qd.fill(0.0);
            let chain = &arm.sim.chain;
            arm.controller.get().reset(chain, &q);
        }
    }
    // rapier needs the link bodies every step only while it solves (a dynamic body
    // exists); otherwise [`mirror_link_bodies`] moves them once per frame.
    if rapier.solving {
        write_link_transforms(arm, links);
    }
}

/// Writes the link entities' transforms from the simulated poses.
fn write_link_transforms(
    arm: &mut RobotArm,
    mut links: Query<(&ArmLink, &mut Transform, &mut GlobalTransform)>,
) {
    let poses = arm.sim.body_poses();
    for (link, mut transform, mut global) in &mut links {
        if link.body > 0 {
            // The bodies are root entities: their global transform is their transform.
            // Writing both tells rapier the new kinematic target whether or not the
            // engine's transform propagation runs between fixed steps.
            *transform = frame::pose_to_world(&poses[link.body - 1]);
            *global = GlobalTransform::from(*transform);
        }
    }
}

/// Once per frame (after the frame's physics steps): the link entities follow the arm
/// for drawing and for everything that reads them between updates.
fn mirror_link_bodies(
    mut arm: ResMut<RobotArm>,
    links: Query<(&ArmLink, &mut Transform, &mut GlobalTransform)>,
) {
    write_link_transforms(&mut arm, links);
}

/// After the physics step: every contact of an arm collider becomes a wrench on its body
/// for the next step (see the module docs for the two kinds of contact).
fn read_arm_contacts(
    context: ReadRapierContext,
    mut arm: ResMut<RobotArm>,
    arm_colliders: Query<(Entity, &ArmCollider, &Transform, &Collider)>,
    others: Query<
        (
            Entity,
            &Collider,
            &GlobalTransform,
            Option<&RigidBody>,
            Option<&ChildOf>,
        ),
        Without<ArmCollider>,
    >,
    bodies: Query<&RigidBody>,
    globals: Query<&GlobalTransform>,
    moved: Query<
        (),
        (
            Without<ArmCollider>,
            Or<(
                Changed<GlobalTransform>,
                Changed<Collider>,
                Changed<RigidBody>,
            )>,
        ),
    >,
    rapier: Res<RapierWork>,
    mut fixed_colliders: Local<(Vec<(Entity, Pose, Aabb)>, usize)>,
    mut fixed_pairs: Local<FixedPairs>,
) {
    fixed_pairs.step += 1;
    let arm = &mut *arm;
    arm.wrenches.clear();
    arm.contact_points = 0;
    arm.contact_force_world = Vec3::ZERO;
    // rapier's narrow phase holds contacts with dynamic bodies only while it solves.
    let context = if rapier.solving {
        context.single().ok()
    } else {
        None
    };
    let dt = 1.0 / PHYSICS_HZ;
    {
        let RobotArm {
            sim, body_world, ..
        } = &mut *arm;
        for (world, pose) in body_world.iter_mut().zip(sim.body_poses()) {
            *world = frame::pose_to_world(pose);
        }
    }
    // Fixed bodies (and colliders without a body), with their poses and boxes: found
    // again only when one was added, removed, moved or changed.
    let (fixed_colliders, seen) = &mut *fixed_colliders;
    let count = others.iter().len();
    if !moved.is_empty() || count != *seen {
        *seen = count;
        fixed_colliders.clear();
        for (other, collider, global, rigid_body, parent) in &others {
            let fixed = match rigid_body {
                Some(RigidBody::Dynamic) => false,
                Some(_) => true,
                None => parent.is_none(),
            };
            if fixed {
                let t = global.compute_transform();
                let pose = Pose::from_parts(t.translation, t.rotation);
                fixed_colliders.push((other, pose, collider.raw.compute_aabb(&pose)));
            }
        }
    }
    for (entity, collider, local, shape) in &arm_colliders {
        if collider.body == 0 {
            continue; // the base cannot move
        }
        let body = collider.body - 1;
        let world = arm.body_world[body] * *local;
        let pose = Pose::from_parts(world.translation, world.rotation);
        // The broad phase on the shape's bounding sphere: one point to move, where the
        // shape's own box would take six support queries for a cylinder.
        let sphere = shape.raw.compute_local_bounding_sphere();
        let reach = Vec3::splat(sphere.radius);
        let center = world.transform_point(sphere.center);
        let aabb = Aabb::new(center - reach, center + reach);
        // Fixed bodies: parry's contact manifold at the link's current pose (kept per pair,
        // so parry tracks its features from step to step), a compliant normal force at
        // each penetrating point, and friction.
        let step = fixed_pairs.step;
        for (other_entity, other_pose, other_aabb) in fixed_colliders.iter() {
            if !aabb.intersects(other_aabb) {
                continue;
            }
            let Ok((_, other, ..)) = others.get(*other_entity) else {
                continue;
            };
            let pair = fixed_pairs
                .pairs
                .entry((entity, *other_entity))
                .or_default();
            pair.step = step;
            let found = DefaultQueryDispatcher.contact_manifolds(
                &pose.inv_mul(other_pose),
                &*shape.raw,
                &*other.raw,
                0.0,
                &mut pair.manifolds,
                &mut pair.workspace,
            );
            if found.is_err() {
                continue;
            }
            let RobotArm {
                sim,
                contact,
                wrenches,
                contact_points,
                contact_force_world,
                ..
            } = &mut *arm;
            let body_pose = sim.body_poses()[body];
            for stuck in &mut pair.stuck {
                stuck.touching = false;
            }
            for (m, manifold) in pair.manifolds.iter().enumerate() {
                let penetrating = manifold.points.iter().filter(|p| p.dist < 0.0).count();
                let share = 1.0 / penetrating as f64;
                // local_n1 points out of the link towards the other body.
                let n_root = frame::vector_to_root(-(pose.rotation * manifold.local_n1));
                for point in manifold.points.iter().filter(|p| p.dist < 0.0) {
                    let p_world = pose.transform_point(point.local_p1);
                    let p_root = frame::point_to_root(p_world);
                    let v = sim.point_velocity(body, &p_root);
                    let Some(normal) =
                        contact.wrench(body, p_root, n_root, -point.dist as f64, &v, share)
                    else {
                        continue;
                    };
                    // Friction at each point, between two material points each kept in
                    // its body's frame (so a fixed body moved by the editor drags the
                    // point it holds): the link's point that first touched there and the
                    // point of the other body it stuck to. A point is known by the
                    // features that touch (the same corner on the same face).
                    let key = (m, point.fid1.0, point.fid2.0);
                    let index = match pair.stuck.iter().position(|s| s.key == key && !s.touching) {
                        Some(i) => i,
                        None => {
                            pair.stuck.push(StuckContact {
                                key,
                                on_link: body_pose.inverse_transform_point(&p_root.into()).coords,
                                on_other: other_pose.inverse_transform_point(p_world),
                                touching: false,
                            });
                            pair.stuck.len() - 1
                        }
                    };
                    let stuck = &mut pair.stuck[index];
                    stuck.touching = true;
                    let material = (body_pose * nalgebra::Point3::from(stuck.on_link)).coords;
                    let material_velocity = sim.point_velocity(body, &material);
                    let anchor = frame::point_to_root(other_pose.transform_point(stuck.on_other));
                    let (friction, anchor) = contact.friction.tangential_force(
                        normal.force.norm(),
                        &n_root,
                        &material,
                        &material_velocity,
                        &anchor,
                        share,
                    );
                    stuck.on_other =
                        other_pose.inverse_transform_point(frame::point_to_world(&anchor));
                    for w in [
                        normal,
                        ExternalWrench {
                            body,
                            point: material,
                            force: friction,
                            moment: Vector3::zeros(),
                        },
                    ] {
                        *contact_force_world += frame::vector_to_world(&w.force);
                        wrenches.push(w);
                    }
                    *contact_points += 1;
                }
            }
            // A point that stopped touching forgets where it stuck.
            pair.stuck.retain(|s| s.touching);
        }
        // Dynamic bodies: the impulses of rapier's solver, from its narrow phase.
        let Some(context) = context.as_ref() else {
            continue;
        };
        for pair in context.contact_pairs_with(entity) {
            if !pair.has_any_active_contact() {
                continue;
            }
            let (Some(c1), Some(c2)) = (pair.collider1(), pair.collider2()) else {
                continue;
            };
            let arm_is_first = c1 == entity;
            let other = if arm_is_first { c2 } else { c1 };
            if arm_colliders.contains(other) {
                continue;
            }
            // The pose of the first collider, in which rapier gives the contact points.
            let first = if arm_is_first {
                world
            } else {
                match globals.get(c1) {
                    Ok(global) => global.compute_transform(),
                    Err(_) => continue,
                }
            };
            for manifold in pair.manifolds() {
                let other_body = if arm_is_first {
                    manifold.rigid_body2()
                } else {
                    manifold.rigid_body1()
                };
                let dynamic = other_body
                    .and_then(|b| bodies.get(b).ok())
                    .is_some_and(|b| matches!(b, RigidBody::Dynamic));
                if !dynamic {
                    continue;
                }
                let normal = manifold.normal();
                let normal_on_arm = if arm_is_first { -normal } else { normal };
                let n_root = frame::vector_to_root(normal_on_arm);
                for point in manifold.points() {
                    let f = point.impulse() as f64 / dt;
                    if f <= 0.0 {
                        continue;
                    }
                    let p_root = frame::point_to_root(first.transform_point(point.local_p1()));
                    let w = ExternalWrench {
                        body,
                        point: p_root,
                        force: n_root * f,
                        moment: Vector3::zeros(),
                    };
                    arm.contact_points += 1;
                    arm.contact_force_world += frame::vector_to_world(&w.force);
                    arm.wrenches.push(w);
                }
            }
        }
    }
    // A pair whose boxes no longer overlap forgets its manifolds and springs.
    let step = fixed_pairs.step;
    fixed_pairs.pairs.retain(|_, pair| pair.step == step);
}

/// The fixed colliders whose boxes an arm collider's overlaps, by pair (arm collider,
/// fixed collider): their contact manifolds and friction (see
/// [`Friction`](crate::core_lib::robot::Friction)).
#[derive(Default)]
struct FixedPairs {
    pairs: HashMap<(Entity, Entity), FixedPair>,
    step: u64,
}

/// One arm collider near one fixed collider.
#[derive(Default)]
struct FixedPair {
    manifolds: Vec<ContactManifold<(), ()>>,
    workspace: Option<ContactManifoldsWorkspace>,
    /// The friction springs of the points that touch.
    stuck: Vec<StuckContact>,
    /// The last step that saw their boxes overlap.
    step: u64,
}

/// The two material points of a contact point's friction spring.
struct StuckContact {
    /// The manifold and the two features that touch there.
    key: (usize, u32, u32),
    /// Seen in this step.
    touching: bool,
    /// The link's point, in the link's body frame (the core's, Z-up, m).
    on_link: Vector3<f64>,
    /// The other body's point, in its collider's frame (Bevy's).
    on_other: Vec3,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A mesh file is read once per scale, drawn scaled; a format we cannot read
    /// (COLLADA) falls back to the primitive stand-in.
    #[test]
    fn visual_meshes_load_once_scaled_and_dae_falls_back() {
        let dir = crate::core_lib::fsutil::scratch_dir("app-meshes").unwrap();
        let obj = dir.join("part.obj");
        std::fs::write(&obj, "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n").unwrap();
        let dae = dir.join("part.dae");
        std::fs::write(&dae, "<COLLADA/>").unwrap();
        let mut assets = Assets::<Mesh>::default();
        let mut loaded = LoadedMeshes::default();
        let scale = Vector3::new(2.0, 1.0, 0.5);
        let a = loaded.get(&obj, &scale, &mut assets).unwrap();
        let b = loaded.get(&obj, &scale, &mut assets).unwrap();
        assert_eq!(a, b, "read once");
        let c = loaded
            .get(&obj, &Vector3::repeat(1.0), &mut assets)
            .unwrap();
        assert_ne!(a, c, "another scale is another mesh");
        let mesh = assets.get(&a).unwrap();
        assert_eq!(mesh.count_vertices(), 6, "two triangles");
        let positions = mesh
            .attribute(Mesh::ATTRIBUTE_POSITION)
            .and_then(|p| p.as_float3())
            .unwrap();
        assert!(positions.contains(&[2.0, 1.0, 0.0]), "{positions:?}");
        assert!(loaded.get(&dae, &scale, &mut assets).is_none());
        assert!(loaded.0.contains_key(&(
            dae.clone(),
            [scale.x.to_bits(), scale.y.to_bits(), scale.z.to_bits()]
        )));
        std::fs::remove_dir_all(&dir).ok();
    }
}
