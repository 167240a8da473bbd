//! The robot's writeback: after each physics step, the arm's end effector, joints and
//! limiter are published into the shared state that the other plugins read.

use bevy::prelude::*;

use super::RobotArm;
use crate::app::frame;
use crate::app::state::{
    EndEffectorState, HumanIntent, JointState, LimiterStatus, PassivityStatus,
};

/// After the step: the end effector, the joints and the limiter as the other plugins
/// (recording, readouts, the mouse spring) see them.
pub(super) fn publish_arm_state(
    mut arm: ResMut<RobotArm>,
    intent: Res<HumanIntent>,
    mut end_effector: ResMut<EndEffectorState>,
    mut joints: ResMut<JointState>,
    mut limiter: ResMut<LimiterStatus>,
    mut passivity: ResMut<PassivityStatus>,
) {
    let arm = &mut *arm;
    passivity.0 = *arm.passivity();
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
