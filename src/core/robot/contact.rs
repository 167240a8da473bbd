//! Contact forces on the arm from contact geometry found elsewhere (the app's collision
//! engine, or a plane in headless runs): a compliant normal contact, turned into an
//! [`ExternalWrench`] on the touching body.
//!
//! The arm's own dynamics are integrated here, not by the collision engine, so a contact
//! with a static body (table, fixed obstacle) has no solver impulse to read back. It is
//! modelled as a spring-damper along the contact normal (Hunt-Crossley without the
//! exponent): `f_n = max(0, k d + c d_dot)`, `d` the penetration depth, `d_dot` its rate.
//!
//! Friction is Coulomb's law with a stick spring ([`Friction`]): while a contact sticks,
//! a tangential spring-damper pulls its point back to where it first touched (its
//! anchor); once that force would exceed `mu f_n` the point slips, the force stays on the
//! cone at `mu f_n` against the slip, and the anchor follows the point. Unlike a
//! velocity-regularised law, a sticking contact holds a sub-cone load without creeping.

use nalgebra::Vector3;

use super::sim::ExternalWrench;

/// A compliant normal contact. The defaults keep the contact frequency of a 2 kg
/// effective mass near 11 Hz x 2 pi = 70 rad/s, so `omega dt = 0.07` at 1 kHz: stable
/// with the one-step lag of reading contacts after the collision step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PenaltyContact {
    /// N/m per contact manifold (split over its points).
    pub stiffness_n_per_m: f64,
    /// N s/m per contact manifold.
    pub damping_n_s_per_m: f64,
    /// The tangential law, for callers that keep each contact's anchor.
    pub friction: Friction,
}

impl Default for PenaltyContact {
    fn default() -> Self {
        Self {
            stiffness_n_per_m: 1.0e4,
            damping_n_s_per_m: 100.0,
            friction: Friction::default(),
        }
    }
}

/// Coulomb friction with a stick spring (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Friction {
    /// `mu`: the largest tangential force is `mu f_n`. 0.4 is a painted box on a wooden
    /// or plastic table top.
    pub coefficient: f64,
    /// N/m of the stick spring per contact manifold; the normal stiffness, so the stick
    /// frequency is the contact frequency the normal defaults were chosen for.
    pub stiffness_n_per_m: f64,
    /// N s/m of the stick damper per contact manifold.
    pub damping_n_s_per_m: f64,
}

impl Default for Friction {
    fn default() -> Self {
        Self {
            coefficient: 0.4,
            stiffness_n_per_m: 1.0e4,
            damping_n_s_per_m: 100.0,
        }
    }
}

impl Friction {
    /// The tangential force (root frame) on the arm at `point`, moving at `velocity`, of
    /// a contact with unit normal `normal` and normal force `normal_force` (N), and the
    /// new anchor. `point` is a material point of the arm (it moves with its body) and
    /// `anchor` the point of the other object it stuck to; a new contact starts with both
    /// where it touched. `share` splits the stick stiffness as [`PenaltyContact::wrench`]
    /// does.
    pub fn tangential_force(
        &self,
        normal_force: f64,
        normal: &Vector3<f64>,
        point: &Vector3<f64>,
        velocity: &Vector3<f64>,
        anchor: &Vector3<f64>,
        share: f64,
    ) -> (Vector3<f64>, Vector3<f64>) {
        let tangential = |v: Vector3<f64>| v - normal * normal.dot(&v);
        let stretch = tangential(point - anchor);
        let slip_velocity = tangential(*velocity);
        let k = share * self.stiffness_n_per_m;
        let c = share * self.damping_n_s_per_m;
        let stick = -k * stretch - c * slip_velocity;
        let limit = self.coefficient * normal_force.max(0.0);
        let magnitude = stick.norm();
        if magnitude <= limit || k <= 0.0 {
            return (stick, *anchor);
        }
        // Slipping: the force on the cone, and the anchor moved so that the spring and
        // damper give exactly that force at this point.
        let force = stick * (limit / magnitude);
        let stretch_on_cone = -(force + c * slip_velocity) / k;
        (force, point - stretch_on_cone)
    }
}

impl PenaltyContact {
    /// Normal force magnitude (N, >= 0: a contact pushes, never pulls) for a penetration
    /// `depth_m` (> 0 when penetrating) growing at `depth_rate_m_per_s`.
    pub fn normal_force(&self, depth_m: f64, depth_rate_m_per_s: f64) -> f64 {
        if depth_m <= 0.0 {
            return 0.0;
        }
        (self.stiffness_n_per_m * depth_m + self.damping_n_s_per_m * depth_rate_m_per_s).max(0.0)
    }

    /// The normal wrench on moving body `body` of a contact at `point` (root frame)
    /// whose unit normal `normal_on_arm` points out of the other object, into the arm;
    /// `velocity` is the arm's velocity at the point (the other object is at rest).
    /// `share` splits the stiffness over the points of one manifold (1 / number of
    /// points). Friction, which needs the contact's history, is [`Friction`]'s.
    pub fn wrench(
        &self,
        body: usize,
        point: Vector3<f64>,
        normal_on_arm: Vector3<f64>,
        depth_m: f64,
        velocity: &Vector3<f64>,
        share: f64,
    ) -> Option<ExternalWrench> {
        let depth_rate = -velocity.dot(&normal_on_arm);
        let f = share * self.normal_force(depth_m, depth_rate);
        (f > 0.0).then(|| ExternalWrench {
            body,
            point,
            force: normal_on_arm * f,
            moment: Vector3::zeros(),
        })
    }
}

/// A horizontal plane `z = height_m` (root frame) that a set of points on the arm
/// touches: the headless stand-in for the table, used by the benches and tests.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlaneContact {
    pub height_m: f64,
    pub model: PenaltyContact,
}

impl PlaneContact {
    /// The (frictionless) contact wrench of point `point` (root frame) on body `body`
    /// moving at `velocity`, if it is below the plane.
    pub fn wrench(
        &self,
        body: usize,
        point: Vector3<f64>,
        velocity: &Vector3<f64>,
    ) -> Option<ExternalWrench> {
        self.model.wrench(
            body,
            point,
            Vector3::z(),
            self.height_m - point.z,
            velocity,
            1.0,
        )
    }
}
