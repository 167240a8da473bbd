//! Headless app tests: the builder every app test uses, and the physics it steps.

use bevy::prelude::*;
use bevy_rapier3d::prelude::*;
use impedance_lfd::app::{headless_app, physics, prime_headless};

#[derive(Resource, Default)]
struct FixedSteps(u32);

fn count_fixed_steps(mut steps: ResMut<FixedSteps>) {
    steps.0 += 1;
}

#[derive(Component)]
struct Probe;

/// Each `update()` of the primed headless app runs exactly `steps_per_update` physics
/// steps, and a free body falls the distance rapier's integration predicts. Rapier's TGS
/// solver splits each step into `s = num_solver_iterations` substeps of `h = dt / s`, each
/// a semi-implicit Euler step (v += g h, then x += v h), so after n steps, m = n s
/// substeps: `drop = g h^2 m (m + 1) / 2`.
#[test]
fn a_dropped_ball_falls_the_distance_physics_predicts() {
    for steps_per_update in [1u32, 10] {
        let mut app = headless_app(steps_per_update);
        app.init_resource::<FixedSteps>()
            .add_systems(FixedUpdate, count_fixed_steps);
        let start = Vec3::new(0.3, 2.0, 0.0);
        app.world_mut().spawn((
            Probe,
            Transform::from_translation(start),
            RigidBody::Dynamic,
            Collider::ball(0.05),
        ));
        prime_headless(&mut app);
        assert_eq!(
            app.world().resource::<FixedSteps>().0,
            0,
            "first update runs no step"
        );

        let updates = 400 / steps_per_update;
        for _ in 0..updates {
            app.update();
        }
        let n = app.world().resource::<FixedSteps>().0;
        assert_eq!(
            n,
            updates * steps_per_update,
            "one update = {steps_per_update} steps"
        );

        let y = app
            .world_mut()
            .query_filtered::<&Transform, With<Probe>>()
            .single(app.world())
            .unwrap()
            .translation
            .y;
        let substeps = app
            .world_mut()
            .query::<&RapierContextSimulation>()
            .single(app.world())
            .unwrap()
            .integration_parameters
            .num_solver_iterations as f64;
        let dt = physics::PHYSICS_DT as f64;
        let h = dt / substeps;
        let m = n as f64 * substeps;
        let predicted = physics::GRAVITY as f64 * h * h * m * (m + 1.0) / 2.0;
        let fallen = (start.y - y) as f64;
        // f32 positions: each of the m additions rounds by up to 2^-23 * 2 m.
        assert!(
            (fallen - predicted).abs() < 2e-5,
            "fell {fallen} m in {n} steps of {substeps} substeps, rapier's integration predicts {predicted} m"
        );
        let n = n as f64;
        // Sanity: close to the continuous 1/2 g t^2 as well (differs by g dt t / 2).
        let t = n * dt;
        assert!((fallen - 0.5 * 9.81 * t * t).abs() < 0.01);
    }
}

/// A ball dropped on the table comes to rest on it instead of falling through.
#[test]
fn a_ball_lands_on_the_table() {
    let mut app = headless_app(10);
    app.world_mut().spawn((
        Probe,
        Transform::from_xyz(0.3, 0.3, 0.0),
        RigidBody::Dynamic,
        Collider::ball(0.05),
    ));
    prime_headless(&mut app);
    for _ in 0..150 {
        app.update();
    }
    let y = app
        .world_mut()
        .query_filtered::<&Transform, With<Probe>>()
        .single(app.world())
        .unwrap()
        .translation
        .y;
    assert!(
        (y - 0.05).abs() < 0.01,
        "ball rests at y = {y}, table top is at 0"
    );
}
