//! The robot: URDF model, kinematics, dynamics, controllers and the safety limiter.
//!
//! - [`model`]: loading a URDF into a serial [`Chain`] (tip selection, lumped branches,
//!   mesh resolution, typed errors).
//! - [`dynamics`]: FK, geometric Jacobian, RNEA, CRBA, forward dynamics (allocation-free).
//! - [`ik`]: damped least-squares IK, to place the arm at a start point or a ready pose.
//! - [`mesh`]: STL and OBJ visual meshes.
//! - [`sim`]: the 1 kHz headless arm simulation.
//! - [`contact`]: compliant contact forces from contact geometry, as external wrenches.
//! - [`control`]: the controllers (`zero-gravity`, `fixed`, `learned`, `learned-avoid`)
//!   and the narrow interfaces to the learning parts.
//! - [`passivity`]: the energy tank that pays for a variable stiffness, and the monitor of
//!   its injected energy and Kronander-Billard margin.
//! - [`safety`]: the limiter every controller is wrapped in.

pub mod contact;
pub mod control;
pub mod dynamics;
pub mod ik;
pub mod mesh;
pub mod model;
pub mod passivity;
pub mod safety;
pub mod sim;

#[cfg(test)]
mod tests;

pub use contact::{Friction, PenaltyContact, PlaneContact};
pub use control::{
    BoundedPolicy, CartesianGains, ConstantImpedance, ControlError, ControlInput, ControlOutput,
    Controller, ControllerKind, FixedImpedance, Impedance, ImpedancePolicy, LearnedImpedance,
    LearnedParts, ReferenceModulation, ReferenceSource, SphereModulation, StraightLineReference,
    ZeroGravity, build_controller, damping_from_stiffness,
};
pub use dynamics::{DynamicsError, Workspace};
pub use ik::{IkError, READY_POINT_M, default_ready_pose, position_ik, ready_pose};
pub use model::{
    Chain, ChainJoint, InertiaPolicy, JointKind, Payload, RigidInertia, RobotError, Shape,
    ShapeInstance, UrdfOptions,
};
pub use passivity::{EnergyTank, PassivityMonitor, PassivityReading, TankParams, TankReading};
pub use safety::{
    ClipEvent, ClipKind, ClipStats, SafeController, SafetyError, SafetyLimits,
    force_limit_from_demonstrations, torque_limits_from_demonstrations,
};
pub use sim::{ArmSim, ArmState, ExternalWrench, Integrator};

/// The shipped Panda-like URDF (`assets/robots/panda.urdf`), for tests and defaults.
pub const PANDA_URDF: &str = include_str!("../../../assets/robots/panda.urdf");

/// A comfortable Panda posture (rad): the franka_ros "ready" pose.
pub const PANDA_READY: [f64; 7] = [
    0.0,
    -std::f64::consts::FRAC_PI_4,
    0.0,
    -3.0 * std::f64::consts::FRAC_PI_4,
    0.0,
    std::f64::consts::FRAC_PI_2,
    std::f64::consts::FRAC_PI_4,
];

/// Reflected rotor inertia of the Panda's joints (kg m^2): the `armature="0.1"` of the
/// MuJoCo Menagerie Panda model. The URDF cannot carry it.
pub const PANDA_ARMATURE_KG_M2: f64 = 0.1;

/// The shipped Panda as a [`Chain`] (tip: `panda_hand_tcp`), with
/// [`PANDA_ARMATURE_KG_M2`] on every joint.
pub fn panda() -> Chain {
    let mut chain = panda_rigid();
    chain
        .set_armature(PANDA_ARMATURE_KG_M2)
        .expect("a valid armature");
    chain
}

/// The shipped Panda exactly as its URDF describes it: rigid links, no armature.
pub fn panda_rigid() -> Chain {
    Chain::from_urdf_str(PANDA_URDF, "panda.urdf", None, None)
        .expect("the shipped panda.urdf loads")
}
