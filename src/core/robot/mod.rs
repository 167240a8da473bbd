//! The robot: URDF model, kinematics, dynamics, controllers and the safety limiter.
