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
        .add_systems(Startup, set_gravity);
}

fn set_gravity(mut configs: Query<&mut RapierConfiguration>) {
    for mut config in &mut configs {
        config.gravity = Vec3::new(0.0, -GRAVITY, 0.0);
    }
}
