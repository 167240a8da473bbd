//! Frame conversions, the bottom layer of the app: between the URDF root frame (Z-up,
//! metres, f64; also the core's, the recordings' and the scenes' "base frame") and the
//! app's world (Y-up, f32, the table top at `y = 0`): world = (x, z, -y) of the root, a
//! rotation of -90 deg about x, with the root at [`BASE_IN_WORLD`]. Every conversion in
//! the app goes through here; this module names no other app module.

use bevy::prelude::*;
use nalgebra::{Isometry3, UnitQuaternion, Vector3};

/// Where the robot's root link stands: the world origin on the table top.
pub const BASE_IN_WORLD: Vec3 = Vec3::new(0.0, 0.0, 0.0);

/// The rotation taking root-frame vectors to world vectors.
pub fn root_to_world_rotation() -> Quat {
    Quat::from_rotation_x(-std::f32::consts::FRAC_PI_2)
}

pub fn vector_to_world(v: &Vector3<f64>) -> Vec3 {
    Vec3::new(v.x as f32, v.z as f32, -v.y as f32)
}

pub fn vector_to_root(v: Vec3) -> Vector3<f64> {
    Vector3::new(v.x as f64, -v.z as f64, v.y as f64)
}

pub fn point_to_world(p: &Vector3<f64>) -> Vec3 {
    BASE_IN_WORLD + vector_to_world(p)
}

pub fn point_to_root(p: Vec3) -> Vector3<f64> {
    vector_to_root(p - BASE_IN_WORLD)
}

/// A root-frame pose as a world transform.
pub fn pose_to_world(pose: &Isometry3<f64>) -> Transform {
    let q = pose.rotation;
    let rotation = Quat::from_xyzw(q.i as f32, q.j as f32, q.k as f32, q.w as f32);
    Transform::from_translation(point_to_world(&pose.translation.vector))
        .with_rotation(root_to_world_rotation() * rotation)
}

/// A pose inside a body (no frame change, only f64 -> f32).
pub fn local_transform(pose: &Isometry3<f64>) -> Transform {
    let t = pose.translation.vector;
    let q: UnitQuaternion<f64> = pose.rotation;
    Transform::from_xyz(t.x as f32, t.y as f32, t.z as f32).with_rotation(Quat::from_xyzw(
        q.i as f32, q.j as f32, q.k as f32, q.w as f32,
    ))
}

/// Maps a point of the robot base frame (Z up, m) to the world (Y up): base x -> world x,
/// base y -> world -z, base z -> world y.
pub fn world_from_base(p: [f64; 3]) -> Vec3 {
    point_to_world(&Vector3::from(p))
}

/// The inverse of [`world_from_base`].
pub fn base_from_world(p: Vec3) -> [f64; 3] {
    point_to_root(p).into()
}

/// Maps a free vector (a force, a velocity) from the world to the base frame.
pub fn base_vector_from_world(v: Vec3) -> [f64; 3] {
    vector_to_root(v).into()
}

/// Maps a free vector from the base frame to the world.
pub fn world_vector_from_base(v: [f64; 3]) -> Vec3 {
    vector_to_world(&Vector3::from(v))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_round_trip_and_base_z_is_world_up() {
        let p = [0.4, -0.2, 0.7];
        let w = world_from_base(p);
        assert_eq!(w.y, 0.7);
        let back = base_from_world(w);
        for i in 0..3 {
            assert!((back[i] - p[i]).abs() < 1e-6);
        }
        let v = [1.0, 2.0, 3.0];
        let bv = base_vector_from_world(world_vector_from_base(v));
        assert_eq!(bv, v);
    }
}
