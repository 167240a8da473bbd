//! Contact forces on the arm from contact geometry found elsewhere (the app's collision
//! engine, or a plane in headless runs): a compliant normal contact, turned into an
//! [`ExternalWrench`] on the touching body.
//!
//! The arm's own dynamics are integrated here, not by the collision engine, so a contact
//! with a static body (table, fixed obstacle) has no solver impulse to read back. It is
//! modelled as a spring-damper along the contact normal (Hunt-Crossley without the
//! exponent): `f_n = max(0, k d + c d_dot)`, `d` the penetration depth, `d_dot` its rate.
//! Friction is not modelled.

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
}

impl Default for PenaltyContact {
    fn default() -> Self {
        Self {
            stiffness_n_per_m: 1.0e4,
            damping_n_s_per_m: 100.0,
        }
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

    /// The wrench on moving body `body` of a contact at `point` (root frame) whose unit
    /// normal `normal_on_arm` points out of the other object, into the arm; `velocity`
    /// is the arm's velocity at the point (the other object is at rest). `share` splits
    /// the stiffness over the points of one manifold (1 / number of points).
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
    /// The contact wrench of point `point` (root frame) on body `body` moving at
    /// `velocity`, if it is below the plane.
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
