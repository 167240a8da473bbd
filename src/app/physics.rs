//! Physics: rapier stepping in `FixedUpdate` at 1 kHz, its sets inside
//! [`SimSystems::Physics`], and only while it has work.

use bevy::prelude::*;
use bevy_rapier3d::prelude::*;

use super::SimSystems;

pub use super::state::{GRAVITY, PHYSICS_DT, PHYSICS_HZ, RapierWork};

pub(super) fn plugin(app: &mut App) {
    app.insert_resource(Time::<Fixed>::from_hz(PHYSICS_HZ))
        .insert_resource(TimestepMode::Fixed {
            dt: PHYSICS_DT,
            substeps: 1,
        })
        .init_resource::<RapierWork>()
        .add_plugins(RapierPhysicsPlugin::<NoUserData>::default().in_fixed_schedule())
        .configure_sets(
            FixedUpdate,
            (
                PhysicsSet::SyncBackend,
                PhysicsSet::StepSimulation,
                PhysicsSet::Writeback,
            )
                .in_set(SimSystems::Physics)
                .run_if(rapier_has_work),
        )
        .add_systems(Startup, set_gravity)
        .add_systems(First, sync_rapier_once_this_frame)
        .add_systems(
            FixedUpdate,
            (
                decide_rapier_work.before(PhysicsSet::SyncBackend),
                rapier_synced.after(PhysicsSet::Writeback),
            )
                .in_set(SimSystems::Physics),
        );
}

fn rapier_has_work(work: Res<RapierWork>) -> bool {
    work.solving || work.sync_due
}

fn sync_rapier_once_this_frame(mut work: ResMut<RapierWork>) {
    work.sync_due = true;
}

fn rapier_synced(mut work: ResMut<RapierWork>) {
    work.sync_due = false;
}

/// Turns rapier's solver on exactly while a dynamic body exists (in the same step that
/// one appears); skipping the solver made the headless transport run about 1.3x faster.
fn decide_rapier_work(
    bodies: Query<&RigidBody>,
    mut configs: Query<&mut RapierConfiguration>,
    mut work: ResMut<RapierWork>,
) {
    let solving = bodies.iter().any(|b| matches!(b, RigidBody::Dynamic));
    work.solving = solving;
    for mut config in &mut configs {
        if config.physics_pipeline_active != solving {
            config.physics_pipeline_active = solving;
        }
    }
}

fn set_gravity(mut configs: Query<&mut RapierConfiguration>) {
    for mut config in &mut configs {
        config.gravity = Vec3::new(0.0, -GRAVITY, 0.0);
    }
}
