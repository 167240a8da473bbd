//! Physics: rapier stepping in `FixedUpdate` at 1 kHz, with the simulator's system sets
//! ordered around the step.

use bevy::prelude::*;
use bevy_rapier3d::prelude::*;

use super::SimSystems;

/// The physics and control rate, Hz.
pub const PHYSICS_HZ: f64 = 1000.0;
/// One physics step, s.
pub const PHYSICS_DT: f32 = (1.0 / PHYSICS_HZ) as f32;
/// Gravity, m/s^2, along Bevy's -Y (world Y is up).
pub const GRAVITY: f32 = 9.81;

pub(super) fn plugin(app: &mut App) {
    app.insert_resource(Time::<Fixed>::from_hz(PHYSICS_HZ))
        .insert_resource(TimestepMode::Fixed {
            dt: PHYSICS_DT,
            substeps: 1,
        })
        .add_plugins(RapierPhysicsPlugin::<NoUserData>::default().in_fixed_schedule())
        .configure_sets(
            FixedUpdate,
            (SimSystems::ReadInput, SimSystems::Plan, SimSystems::Control)
                .chain()
                .before(PhysicsSet::SyncBackend),
        )
        .configure_sets(FixedUpdate, SimSystems::Record.after(PhysicsSet::Writeback))
        .add_systems(Startup, set_gravity)
        .add_systems(
            FixedUpdate,
            step_only_with_dynamic_bodies
                .after(SimSystems::Control)
                .before(PhysicsSet::SyncBackend),
        );
}

/// rapier's solver only matters for dynamic bodies: the arm is integrated by the core
/// and its contacts with fixed bodies are computed by the robot plugin from the shapes.
/// Without a dynamic body the pipeline step is skipped (rapier still moves the
/// colliders with their bodies), which made the headless transport run about 1.3x
/// faster; a dynamic body (a box to push, the falling ball of the tests) switches it on
/// again in the same step.
fn step_only_with_dynamic_bodies(
    bodies: Query<&RigidBody>,
    mut configs: Query<&mut RapierConfiguration>,
) {
    let active = bodies.iter().any(|b| matches!(b, RigidBody::Dynamic));
    for mut config in &mut configs {
        if config.physics_pipeline_active != active {
            config.physics_pipeline_active = active;
        }
    }
}

fn set_gravity(mut configs: Query<&mut RapierConfiguration>) {
    for mut config in &mut configs {
        config.gravity = Vec3::new(0.0, -GRAVITY, 0.0);
    }
}
