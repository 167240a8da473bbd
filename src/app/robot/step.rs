//! The robot's physics step: the selected controller is built on the planned reference,
//! ticks once per step behind the safety limiter, and the core integrates the arm under
//! its torque, the partner's force at the tip and last step's contact wrenches.

use bevy::prelude::*;
use nalgebra::Vector3;

use impedance_lfd_core::robot::{
    ConstantImpedance, ControllerKind, ExternalWrench, LearnedParts, StraightLineReference,
};
use impedance_lfd_core::skill::PolicyOptions;

use super::{ArmError, ArmLink, RobotArm};
use crate::app::frame;
use crate::app::state::{
    ActiveSkill, ControlMode, ControllerPlanKey, HumanIntent, PlanPurpose, PlannedReference,
    RobotControl, SceneLayout,
};
use crate::app::state::{PHYSICS_HZ, RapierWork};

/// The stand-ins' speed along the straight line to the goal, m/s.
const STAND_IN_SPEED_M_PER_S: f64 = 0.1;
/// The stand-ins' constant stiffness, N/m, with `K_v = 2 sqrt(K_p)`.
const STAND_IN_STIFFNESS_N_PER_M: f64 = 300.0;

/// The mode picked in the panel or by a scenario ([`ControlMode`]) selects the
/// controller; a test or bench may also set [`RobotControl`] directly.
pub(super) fn follow_control_mode(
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

/// Applies a changed [`RobotControl`] to the limited controller. A learned controller is
/// (re)built once the planner's [`PlannedReference`] is the plan for what it must run
/// now (its key: the selection, the scene, the skill, the arm's placements); until then
/// the running controller stays (in the window, while the plan is computed; during a
/// drag, until it ends).
pub(super) fn apply_control_selection(
    control: Res<RobotControl>,
    skill: Res<ActiveSkill>,
    planned: Res<PlannedReference>,
    layout: Res<SceneLayout>,
    mut arm: ResMut<RobotArm>,
) {
    let learned = if control.kind.is_learned() {
        let PlanPurpose::Controller(key) = planned.purpose else {
            return;
        };
        let current = ControllerPlanKey {
            control: *control,
            scene_revision: layout.revision,
            skill: skill.identity(),
            arm_placements: arm.placements(),
        };
        if key != current || arm.built_for == Some(key) {
            return;
        }
        match learned_parts(&skill, &planned, &control) {
            Ok(parts) => Some((key, parts)),
            Err(e) => {
                warn!("robot: cannot build {}: {e}", control.kind);
                arm.last_stop = Some(e.to_string());
                arm.built_for = Some(key);
                return;
            }
        }
    } else {
        if arm.active == *control {
            return;
        }
        None
    };
    if let Err(e) = arm.apply(&control, learned) {
        warn!("robot: cannot switch to {}: {e}", control.kind);
        arm.last_stop = Some(e.to_string());
    }
}

/// The learning parts of `learned` / `learned-avoid`: the skill's on its plan, or without
/// a skill the stand-ins (a straight line to the plan's goal at 0.1 m/s, a constant
/// 300 N/m).
fn learned_parts(
    skill: &ActiveSkill,
    planned: &PlannedReference,
    control: &RobotControl,
) -> Result<LearnedParts, ArmError> {
    if let Some(error) = &planned.error {
        warn!("robot: the plan failed ({error}); the learned reference holds still");
    }
    match &skill.skill {
        Some(skill) => {
            let options = PolicyOptions {
                energy_tank: control.energy_tank,
                control_period_s: 1.0 / PHYSICS_HZ,
            };
            Ok(skill.parts(&planned.points, planned.planned_from, &options)?)
        }
        None => Ok(LearnedParts {
            reference: Box::new(StraightLineReference::new(
                planned
                    .points
                    .last()
                    .copied()
                    .unwrap_or(planned.planned_from),
                STAND_IN_SPEED_M_PER_S,
            )),
            policy: Box::new(ConstantImpedance::new(
                nalgebra::Matrix3::identity() * STAND_IN_STIFFNESS_N_PER_M,
                2.0,
            )),
            modulation: None,
            max_force_n: None,
        }),
    }
}

/// The limited controller's torque for this step, from the state and the partner's force
/// on the carried object (the wrist sensor's `f_e`); the passivity monitor reads the
/// controller's command (not the brake's after a stop).
pub(super) fn tick_controller(intent: Res<HumanIntent>, mut arm: ResMut<RobotArm>) {
    let arm = &mut *arm;
    let force = frame::vector_to_root(intent.partner_force);
    let controller = arm.controller.get();
    match arm.sim.tick_controller(controller, &force) {
        Some(stop) => {
            if arm.last_stop.is_none() {
                warn!("robot: {stop}");
            }
            arm.last_stop = Some(stop.to_string());
        }
        None => arm.passivity.observe(
            &arm.sim.chain,
            &arm.sim.state.q,
            controller.raw_output(),
            arm.sim.dt_s,
        ),
    }
}

/// One 1 kHz step of the arm: the controller's torque, the partner's force at the tip, the
/// teacher's hand and last step's contact wrenches drive the core dynamics; the link
/// bodies follow while rapier solves.
pub(super) fn integrate_arm(
    intent: Res<HumanIntent>,
    mut arm: ResMut<RobotArm>,
    links: Query<(&ArmLink, &mut Transform, &mut GlobalTransform)>,
    rapier: Res<RapierWork>,
) {
    let arm = &mut *arm;
    // The partner pushes on the carried object, held rigidly at the tip: the arm feels it.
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
    let controller = arm.controller.get();
    if let Err(e) = arm
        .sim
        .advance_commanded(controller.torque(), &force, &arm.wrenches)
    {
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
        arm.placements += 1;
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
pub(super) fn mirror_link_bodies(
    mut arm: ResMut<RobotArm>,
    links: Query<(&ArmLink, &mut Transform, &mut GlobalTransform)>,
) {
    write_link_transforms(&mut arm, links);
}
