//! Spawning the arm: the fixed base and one kinematic body per moving joint, each with
//! its URDF link shapes as children (colliders from `<collision>`, meshes from `<visual>`
//! when the render plugins are present), and the carried object on the last link.

use std::f32::consts::FRAC_PI_2;

use bevy::platform::collections::HashMap;
use bevy::prelude::*;
use bevy_rapier3d::prelude::*;
use nalgebra::{Isometry3, Vector3};

use super::{ArmCollider, ArmLink, CARRIED_SIZE_M, CarriedObject, RobotArm};
use crate::app::frame;
use crate::app::palette;
use impedance_lfd_core::robot::Shape;
use impedance_lfd_core::robot::model::LinkGeometry;

/// Spawns the base (fixed) and one kinematic body per moving joint, each with its link
/// shapes as children: colliders from `<collision>`, meshes from `<visual>` when the
/// render plugins are present, and the carried object on the last link.
pub(super) fn spawn_arm(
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
            .or_insert_with(|| match impedance_lfd_core::robot::mesh::load_mesh(path) {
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
fn bevy_mesh_of(
    mesh: &impedance_lfd_core::robot::mesh::TriangleMesh,
    scale: &Vector3<f64>,
) -> Mesh {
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A mesh file is read once per scale, drawn scaled; a format we cannot read
    /// (COLLADA) falls back to the primitive stand-in.
    #[test]
    fn visual_meshes_load_once_scaled_and_dae_falls_back() {
        let dir = impedance_lfd_core::fsutil::scratch_dir("app-meshes").unwrap();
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
