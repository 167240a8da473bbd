//! The static scene: floor, table and lighting (the arm is `robot.rs`), with rapier colliders for contact. Meshes
//! and materials are added only when the render plugins are present, so the same plugin
//! runs headless.

use bevy::prelude::*;

use super::palette;
use bevy_rapier3d::prelude::*;

/// Height of the table top above the floor, m. The world origin is on the table top,
/// where the robot base stands.
pub const TABLE_HEIGHT: f32 = 0.75;
/// Table top size along world X and Z, m.
pub const TABLE_SIZE: Vec2 = Vec2::new(1.6, 1.2);
/// Table top thickness, m.
pub const TABLE_THICKNESS: f32 = 0.04;

/// Marks the table top (the surface obstacles and via points are placed on).
#[derive(Component, Debug)]
pub struct TableTop;

/// Marks the floor.
#[derive(Component, Debug)]
pub struct Floor;

pub(super) fn plugin(app: &mut App) {
    app.add_systems(Startup, spawn_scene);
}

fn spawn_scene(
    mut commands: Commands,
    mut meshes: Option<ResMut<Assets<Mesh>>>,
    mut materials: Option<ResMut<Assets<StandardMaterial>>>,
) {
    let mut visual = |commands: &mut EntityCommands, mesh: Mesh, color: Color| {
        if let (Some(meshes), Some(materials)) = (meshes.as_deref_mut(), materials.as_deref_mut()) {
            commands.insert((
                Mesh3d(meshes.add(mesh)),
                MeshMaterial3d(materials.add(StandardMaterial {
                    base_color: color,
                    perceptual_roughness: 0.8,
                    ..default()
                })),
            ));
        }
    };

    let top = Vec3::new(TABLE_SIZE.x, TABLE_THICKNESS, TABLE_SIZE.y);
    let mut table = commands.spawn((
        Name::new("table top"),
        TableTop,
        Transform::from_xyz(0.2, -TABLE_THICKNESS / 2.0, 0.0),
        RigidBody::Fixed,
        Collider::cuboid(top.x / 2.0, top.y / 2.0, top.z / 2.0),
    ));
    visual(&mut table, Cuboid::from_size(top).into(), palette::TABLE);

    for (x, z) in [(-0.5, -0.5), (0.9, -0.5), (-0.5, 0.5), (0.9, 0.5)] {
        let leg = Vec3::new(0.05, TABLE_HEIGHT - TABLE_THICKNESS, 0.05);
        let mut entity = commands.spawn((
            Name::new("table leg"),
            Transform::from_xyz(x, -TABLE_THICKNESS - leg.y / 2.0, z),
            RigidBody::Fixed,
            Collider::cuboid(leg.x / 2.0, leg.y / 2.0, leg.z / 2.0),
        ));
        visual(&mut entity, Cuboid::from_size(leg).into(), palette::TABLE);
    }

    let floor = Vec3::new(8.0, 0.1, 8.0);
    let mut entity = commands.spawn((
        Name::new("floor"),
        Floor,
        Transform::from_xyz(0.0, -TABLE_HEIGHT - floor.y / 2.0, 0.0),
        RigidBody::Fixed,
        Collider::cuboid(floor.x / 2.0, floor.y / 2.0, floor.z / 2.0),
    ));
    visual(&mut entity, Cuboid::from_size(floor).into(), palette::FLOOR);

    if materials.is_some() {
        commands.spawn((
            Name::new("sun"),
            DirectionalLight {
                illuminance: 8000.0,
                shadow_maps_enabled: true,
                ..default()
            },
            Transform::from_xyz(2.0, 4.0, 3.0).looking_at(Vec3::ZERO, Vec3::Y),
        ));
        commands.insert_resource(GlobalAmbientLight {
            color: Color::WHITE,
            brightness: 400.0,
            ..default()
        });
    }
}
