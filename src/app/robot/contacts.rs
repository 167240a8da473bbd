//! The arm's contacts, read back after each physics step: every contact point of an arm
//! collider becomes a wrench on its body for the next step (the module docs of
//! [`super`] describe the two kinds: compliant contacts against fixed bodies, rapier's
//! solver impulses against dynamic ones).

use bevy::platform::collections::HashMap;
use bevy::prelude::*;
use bevy_rapier3d::parry::bounding_volume::{Aabb, BoundingVolume};
use bevy_rapier3d::parry::query::{
    ContactManifold, ContactManifoldsWorkspace, DefaultQueryDispatcher, PersistentQueryDispatcher,
};
use bevy_rapier3d::prelude::*;
use bevy_rapier3d::rapier::math::Pose;
use nalgebra::Vector3;

use super::{ArmCollider, RobotArm};
use crate::app::frame;
use crate::app::state::{PHYSICS_HZ, RapierWork};
use impedance_lfd_core::robot::ExternalWrench;

/// The arm's colliders: entity, body, pose in the body, shape.
type ArmColliders<'w, 's> = Query<
    'w,
    's,
    (
        Entity,
        &'static ArmCollider,
        &'static Transform,
        &'static Collider,
    ),
>;

/// Every other collider, with what tells whether it is fixed.
type OtherColliders<'w, 's> = Query<
    'w,
    's,
    (
        Entity,
        &'static Collider,
        &'static GlobalTransform,
        Option<&'static RigidBody>,
        Option<&'static ChildOf>,
    ),
    Without<ArmCollider>,
>;

/// Any other collider that was moved or changed since the last step.
type MovedColliders<'w, 's> = Query<
    'w,
    's,
    (),
    (
        Without<ArmCollider>,
        Or<(
            Changed<GlobalTransform>,
            Changed<Collider>,
            Changed<RigidBody>,
        )>,
    ),
>;

/// The fixed colliders with their poses and boxes, and how many colliders there were when
/// they were found.
#[derive(Default)]
pub(super) struct FixedColliders {
    colliders: Vec<(Entity, Pose, Aabb)>,
    seen: usize,
}

/// After the physics step: every contact of an arm collider becomes a wrench on its body
/// for the next step.
#[expect(
    clippy::too_many_arguments,
    reason = "a Bevy system's parameters are its queries"
)]
pub(super) fn read_arm_contacts(
    context: ReadRapierContext,
    mut arm: ResMut<RobotArm>,
    arm_colliders: ArmColliders,
    others: OtherColliders,
    bodies: Query<&RigidBody>,
    globals: Query<&GlobalTransform>,
    moved: MovedColliders,
    rapier: Res<RapierWork>,
    mut fixed_colliders: Local<FixedColliders>,
    mut fixed_pairs: Local<FixedPairs>,
) {
    fixed_pairs.step += 1;
    let arm = &mut *arm;
    arm.wrenches.clear();
    arm.contact_points = 0;
    arm.contact_force_world = Vec3::ZERO;
    // rapier's narrow phase holds contacts with dynamic bodies only while it solves.
    let context = if rapier.solving {
        context.single().ok()
    } else {
        None
    };
    {
        let RobotArm {
            sim, body_world, ..
        } = &mut *arm;
        for (world, pose) in body_world.iter_mut().zip(sim.body_poses()) {
            *world = frame::pose_to_world(pose);
        }
    }
    refresh_fixed_colliders(&mut fixed_colliders, &others, &moved);
    for (entity, collider, local, shape) in &arm_colliders {
        if collider.body == 0 {
            continue; // the base cannot move
        }
        let body = collider.body - 1;
        let world = arm.body_world[body] * *local;
        let pose = Pose::from_parts(world.translation, world.rotation);
        // The broad phase on the shape's bounding sphere: one point to move, where the
        // shape's own box would take six support queries for a cylinder.
        let sphere = shape.raw.compute_local_bounding_sphere();
        let reach = Vec3::splat(sphere.radius);
        let center = world.transform_point(sphere.center);
        let aabb = Aabb::new(center - reach, center + reach);
        let step = fixed_pairs.step;
        for (other_entity, other_pose, other_aabb) in fixed_colliders.colliders.iter() {
            if !aabb.intersects(other_aabb) {
                continue;
            }
            let Ok((_, other, ..)) = others.get(*other_entity) else {
                continue;
            };
            let pair = fixed_pairs
                .pairs
                .entry((entity, *other_entity))
                .or_default();
            pair.step = step;
            fixed_pair_contacts(arm, body, &pose, other_pose, (shape, other), pair);
        }
        if let Some(context) = context.as_ref() {
            let first_pose = |c1: Entity| -> Option<Transform> {
                if c1 == entity {
                    Some(world)
                } else {
                    globals.get(c1).ok().map(|g| g.compute_transform())
                }
            };
            let is_dynamic =
                |b: Entity| bodies.get(b).is_ok_and(|b| matches!(b, RigidBody::Dynamic));
            let is_arm = |c: Entity| arm_colliders.contains(c);
            dynamic_body_contacts(
                arm,
                context,
                entity,
                body,
                (&first_pose, &is_dynamic, &is_arm),
            );
        }
    }
    // A pair whose boxes no longer overlap forgets its manifolds and springs.
    let step = fixed_pairs.step;
    fixed_pairs.pairs.retain(|_, pair| pair.step == step);
}

/// Fixed bodies (and colliders without a body), with their poses and boxes: found again
/// only when one was added, removed, moved or changed.
fn refresh_fixed_colliders(
    fixed: &mut FixedColliders,
    others: &OtherColliders,
    moved: &MovedColliders,
) {
    let count = others.iter().len();
    if moved.is_empty() && count == fixed.seen {
        return;
    }
    fixed.seen = count;
    fixed.colliders.clear();
    for (other, collider, global, rigid_body, parent) in others {
        let is_fixed = match rigid_body {
            Some(RigidBody::Dynamic) => false,
            Some(_) => true,
            None => parent.is_none(),
        };
        if is_fixed {
            let t = global.compute_transform();
            let pose = Pose::from_parts(t.translation, t.rotation);
            fixed
                .colliders
                .push((other, pose, collider.raw.compute_aabb(&pose)));
        }
    }
}

/// One arm collider against one fixed collider whose boxes overlap: parry's contact
/// manifold at the link's current pose (kept per pair, so parry tracks its features from
/// step to step), a compliant normal force at each penetrating point, and friction.
fn fixed_pair_contacts(
    arm: &mut RobotArm,
    body: usize,
    pose: &Pose,
    other_pose: &Pose,
    (shape, other): (&Collider, &Collider),
    pair: &mut FixedPair,
) {
    let found = DefaultQueryDispatcher.contact_manifolds(
        &pose.inv_mul(other_pose),
        &*shape.raw,
        &*other.raw,
        0.0,
        &mut pair.manifolds,
        &mut pair.workspace,
    );
    if found.is_err() {
        return;
    }
    for stuck in &mut pair.stuck {
        stuck.touching = false;
    }
    for (m, manifold) in pair.manifolds.iter().enumerate() {
        let penetrating = manifold.points.iter().filter(|p| p.dist < 0.0).count();
        let share = 1.0 / penetrating as f64;
        // local_n1 points out of the link towards the other body.
        let n_root = frame::vector_to_root(-(pose.rotation * manifold.local_n1));
        for point in manifold.points.iter().filter(|p| p.dist < 0.0) {
            let touch = Touch {
                body,
                key: (m, point.fid1.0, point.fid2.0),
                p_world: pose.transform_point(point.local_p1),
                depth_m: -point.dist as f64,
                n_root,
                share,
            };
            touch_with_friction(arm, &touch, other_pose, &mut pair.stuck);
        }
    }
    // A point that stopped touching forgets where it stuck.
    pair.stuck.retain(|s| s.touching);
}

/// One penetrating point of a fixed contact.
struct Touch {
    body: usize,
    /// The manifold and the two features that touch there.
    key: (usize, u32, u32),
    p_world: Vec3,
    depth_m: f64,
    /// The contact normal on the link (root frame).
    n_root: Vector3<f64>,
    /// The point's share of the manifold's stiffness.
    share: f64,
}

/// The normal force at one penetrating point and its friction, between two material
/// points each kept in its body's frame (so a fixed body moved by the editor drags the
/// point it holds): the link's point that first touched there and the point of the other
/// body it stuck to. A point is known by the features that touch (the same corner on the
/// same face).
fn touch_with_friction(
    arm: &mut RobotArm,
    touch: &Touch,
    other_pose: &Pose,
    stuck: &mut Vec<StuckContact>,
) {
    let RobotArm {
        sim,
        contact,
        wrenches,
        contact_points,
        contact_force_world,
        ..
    } = arm;
    let body = touch.body;
    let body_pose = sim.body_poses()[body];
    let p_root = frame::point_to_root(touch.p_world);
    let v = sim.point_velocity(body, &p_root);
    let Some(normal) = contact.wrench(body, p_root, touch.n_root, touch.depth_m, &v, touch.share)
    else {
        return;
    };
    let index = match stuck.iter().position(|s| s.key == touch.key && !s.touching) {
        Some(i) => i,
        None => {
            stuck.push(StuckContact {
                key: touch.key,
                on_link: body_pose.inverse_transform_point(&p_root.into()).coords,
                on_other: other_pose.inverse_transform_point(touch.p_world),
                touching: false,
            });
            stuck.len() - 1
        }
    };
    let stuck = &mut stuck[index];
    stuck.touching = true;
    let material = (body_pose * nalgebra::Point3::from(stuck.on_link)).coords;
    let material_velocity = sim.point_velocity(body, &material);
    let anchor = frame::point_to_root(other_pose.transform_point(stuck.on_other));
    let (friction, anchor) = contact.friction.tangential_force(
        normal.force.norm(),
        &touch.n_root,
        &material,
        &material_velocity,
        &anchor,
        touch.share,
    );
    stuck.on_other = other_pose.inverse_transform_point(frame::point_to_world(&anchor));
    for w in [
        normal,
        ExternalWrench {
            body,
            point: material,
            force: friction,
            moment: Vector3::zeros(),
        },
    ] {
        *contact_force_world += frame::vector_to_world(&w.force);
        wrenches.push(w);
    }
    *contact_points += 1;
}

/// What [`dynamic_body_contacts`] asks of the world: the pose of a contact pair's first
/// collider, whether a body is dynamic, whether a collider is the arm's.
type ContactLookups<'a> = (
    &'a dyn Fn(Entity) -> Option<Transform>,
    &'a dyn Fn(Entity) -> bool,
    &'a dyn Fn(Entity) -> bool,
);

/// Dynamic bodies: the impulses of rapier's solver on arm collider `entity`, from its
/// narrow phase, divided by the step.
fn dynamic_body_contacts(
    arm: &mut RobotArm,
    context: &RapierContext,
    entity: Entity,
    body: usize,
    (first_pose, is_dynamic, is_arm): ContactLookups,
) {
    let dt = 1.0 / PHYSICS_HZ;
    for pair in context.contact_pairs_with(entity) {
        if !pair.has_any_active_contact() {
            continue;
        }
        let (Some(c1), Some(c2)) = (pair.collider1(), pair.collider2()) else {
            continue;
        };
        let arm_is_first = c1 == entity;
        let other = if arm_is_first { c2 } else { c1 };
        if is_arm(other) {
            continue;
        }
        // The pose of the first collider, in which rapier gives the contact points.
        let Some(first) = first_pose(c1) else {
            continue;
        };
        for manifold in pair.manifolds() {
            let other_body = if arm_is_first {
                manifold.rigid_body2()
            } else {
                manifold.rigid_body1()
            };
            if !other_body.is_some_and(is_dynamic) {
                continue;
            }
            let normal = manifold.normal();
            let normal_on_arm = if arm_is_first { -normal } else { normal };
            let n_root = frame::vector_to_root(normal_on_arm);
            for point in manifold.points() {
                let f = point.impulse() as f64 / dt;
                if f <= 0.0 {
                    continue;
                }
                let p_root = frame::point_to_root(first.transform_point(point.local_p1()));
                let w = ExternalWrench {
                    body,
                    point: p_root,
                    force: n_root * f,
                    moment: Vector3::zeros(),
                };
                arm.contact_points += 1;
                arm.contact_force_world += frame::vector_to_world(&w.force);
                arm.wrenches.push(w);
            }
        }
    }
}

/// The fixed colliders whose boxes an arm collider's overlaps, by pair (arm collider,
/// fixed collider): their contact manifolds and friction (see
/// [`Friction`](impedance_lfd_core::robot::Friction)).
#[derive(Default)]
pub(super) struct FixedPairs {
    pairs: HashMap<(Entity, Entity), FixedPair>,
    step: u64,
}

/// One arm collider near one fixed collider.
#[derive(Default)]
pub(super) struct FixedPair {
    manifolds: Vec<ContactManifold<(), ()>>,
    workspace: Option<ContactManifoldsWorkspace>,
    /// The friction springs of the points that touch.
    stuck: Vec<StuckContact>,
    /// The last step that saw their boxes overlap.
    step: u64,
}

/// The two material points of a contact point's friction spring.
struct StuckContact {
    /// The manifold and the two features that touch there.
    key: (usize, u32, u32),
    /// Seen in this step.
    touching: bool,
    /// The link's point, in the link's body frame (the core's, Z-up, m).
    on_link: Vector3<f64>,
    /// The other body's point, in its collider's frame (Bevy's).
    on_other: Vec3,
}
