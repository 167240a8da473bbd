//! The person-gated reference of a learned co-manipulation skill: a phase along the
//! skill's planned path that advances only as far as the arm has been moved along it, and
//! a lead ahead of that phase that opens with the partner's push along the path.
//!
//! # Why (issue 11, the paper's sec. 4.3)
//!
//! The paper's robot waits when nobody pushes ("the calculated stiffness is small and the
//! output control torques are also small, which cannot drive the robot to move"),
//! cooperates with a push toward the goal and pulls a wrong push back toward its motion.
//! A time-indexed reference `x_r(t) = plan(t + lead)` can do none of this: it runs ahead
//! of the arm on its own clock and drags whoever holds the object (measured before this
//! change: a partner walking at 0.08 m/s paid 5.7 times the zero-gravity effort, and with
//! no partner at all the arm went to the goal by itself). The SDS-EF rollout of eq. (5) is
//! the solution of an *autonomous* system: its path and timing are learned, its clock is
//! not. Here the reference is indexed by a phase `s` instead of the clock:
//!
//! - `s` is the arc length (m) of the point of the plan closest to the arm, searched
//!   forward from the current phase over [`SEARCH_WINDOW_M`], and never decreasing: a push
//!   back along the path does not move the reference back, so the spring pulls the arm
//!   forward to where it was;
//! - the reference is the plan at `s + lead`, with [`PhaseGate::lead_m`]
//!   `lead = lead_m * clamp(f / full_push_n, 0, 1)` and `f = f_e . t` the partner's
//!   push along the plan's direction `t` at `s` (toward `plan(s + lead_m)`).
//!
//! With no push, `x_r` is the arm's own foot on the plan: the control force of eq. (2) is
//! a spring back to the path, zero on it, and the arm waits whatever the stiffness (on a
//! frictionless simulated arm a small stiffness alone would not do: any residual spring
//! force integrates into a creep). A push toward the goal opens the lead, and the spring
//! adds about `K * lead` to the push, a force amplification of `1 + K lead_m /
//! full_push_n` up to the lead's saturation. A push across the path or against it opens
//! no lead, and the spring pulls the arm back to its plan.
//!
//! # Why the lead is a distance along the path, not plan time
//!
//! The phase was first plan time, and the lead `lead_s` of plan time. The plan's pace is
//! eq. (5)'s clock, fastest at the start and slowing toward the goal, so a lead of fixed
//! plan time put the reference 0-27 cm ahead of the arm in the shipped skill: one gate
//! could not match a person whose lead is a stretch of the way, and training explained
//! the teacher's forces with a compromise (lead 0.95 s, stiffness 65 N/m against the
//! teacher's 200 N/m, README "The learned skill"). A person who follows the partner
//! keeps their hand some distance ahead along the way, at whatever pace the partner
//! walks; the path is the learned part and its clock is not, so the lead is measured in
//! the path's own length. The scripted teacher of the demonstrations (`demos generate`)
//! guides the arm by this rule along their own path, and training fits `lead_m` and
//! `full_push_n` to the recorded teacher forces, so the learned controller reproduces what
//! it was shown.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// How far ahead of the current phase the projection looks for the arm, m of path.
pub const SEARCH_WINDOW_M: f64 = 0.15;

/// Spacing of the path's points after resampling by arc length, m.
pub const ARC_STEP_M: f64 = 0.002;

/// Distance from `p` to the polyline through `points` (to its one point; infinity
/// without points), m.
pub fn distance_to_polyline(p: &Vector3<f64>, points: &[Vector3<f64>]) -> f64 {
    if let [only] = points {
        return (p - only).norm();
    }
    points
        .windows(2)
        .map(|ab| segment_foot(p, &ab[0], &ab[1]).1)
        .fold(f64::INFINITY, f64::min)
        .sqrt()
}

/// The point of the polyline through `points` closest to `p` (`p` itself without points).
pub fn closest_point_on_polyline(p: &Vector3<f64>, points: &[Vector3<f64>]) -> Vector3<f64> {
    if let [only] = points {
        return *only;
    }
    points
        .windows(2)
        .map(|ab| {
            let (w, d2) = segment_foot(p, &ab[0], &ab[1]);
            (ab[0] + (ab[1] - ab[0]) * w, d2)
        })
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map_or(*p, |(foot, _)| foot)
}

/// The closest point to `p` on the segment `a b`: its fraction `w` along the segment (0 at
/// `a`) and its squared distance from `p`.
fn segment_foot(p: &Vector3<f64>, a: &Vector3<f64>, b: &Vector3<f64>) -> (f64, f64) {
    let ab = b - a;
    let len2 = ab.norm_squared();
    let w = if len2 > 0.0 {
        ((p - a).dot(&ab) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (w, (a + ab * w - p).norm_squared())
}

/// The polyline through `points` resampled every `step` m of its length, its last point
/// kept (so the last segment may be shorter); one point if the polyline has no length.
pub fn resample_by_arc_length(points: &[Vector3<f64>], step: f64) -> Vec<Vector3<f64>> {
    let Some(first) = points.first() else {
        return Vec::new();
    };
    let mut out = vec![*first];
    // Distance already walked past the last emitted point.
    let mut walked = 0.0;
    for ab in points.windows(2) {
        let (a, b) = (ab[0], ab[1]);
        let len = (b - a).norm();
        let mut at = step - walked;
        while at <= len {
            out.push(a + (b - a) * (at / len));
            at += step;
        }
        walked = len - (at - step);
    }
    let last = points[points.len() - 1];
    if walked > 1e-12 || out.len() == 1 && (last - first).norm() > 0.0 {
        out.push(last);
    }
    out
}

/// The lead of the reference as a function of the partner's push along the path.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PhaseGate {
    /// The largest lead, m along the path.
    pub lead_m: f64,
    /// The push along the path (N) that opens the full lead; a smaller push opens a
    /// proportional part of it.
    pub full_push_n: f64,
}

impl PhaseGate {
    /// The lead for a push of `push_along_n` N along the path: zero for no push or a push
    /// backward, `lead_m` from `full_push_n` on.
    pub fn lead_m(&self, push_along_n: f64) -> f64 {
        if self.full_push_n.is_nan() || self.full_push_n <= 0.0 {
            return 0.0;
        }
        self.lead_m * (push_along_n / self.full_push_n).clamp(0.0, 1.0)
    }
}

/// A planned path resampled every [`ARC_STEP_M`] of its length, with a phase that follows
/// the arm (see the module docs). Allocation-free after construction and between
/// restarts.
#[derive(Debug, Clone, PartialEq)]
pub struct PhaseReference {
    points: Vec<Vector3<f64>>,
    /// The path's length, m (the last segment may be shorter than [`ARC_STEP_M`]).
    length_m: f64,
    phase_m: f64,
    gate: PhaseGate,
}

impl PhaseReference {
    /// A reference along the polyline through `points`, at phase 0.
    pub fn new(points: &[Vector3<f64>], gate: PhaseGate) -> Self {
        let mut reference = Self {
            points: Vec::new(),
            length_m: 0.0,
            phase_m: 0.0,
            gate,
        };
        reference.restart(Some(points));
        reference
    }

    /// The same path, at phase 0, with `gate` (no resampling).
    pub fn with_gate(&self, gate: PhaseGate) -> Self {
        Self {
            points: self.points.clone(),
            length_m: self.length_m,
            phase_m: 0.0,
            gate,
        }
    }

    /// The path's points, every [`ARC_STEP_M`].
    pub fn points(&self) -> &[Vector3<f64>] {
        &self.points
    }

    /// The current phase, m along the path.
    pub fn phase_m(&self) -> f64 {
        self.phase_m
    }

    pub fn gate(&self) -> PhaseGate {
        self.gate
    }

    /// The path's length, m.
    pub fn length_m(&self) -> f64 {
        self.length_m
    }

    /// The length of segment `k` (from point `k` to `k + 1`), m.
    fn segment_length(&self, k: usize) -> f64 {
        if k + 2 < self.points.len() {
            ARC_STEP_M
        } else {
            self.length_m - k as f64 * ARC_STEP_M
        }
    }

    /// The path at arc length `s_m`, linearly interpolated, held at its ends.
    pub fn at(&self, s_m: f64) -> Vector3<f64> {
        let n = self.points.len();
        if n < 2 {
            return self.points.first().copied().unwrap_or_else(Vector3::zeros);
        }
        let s = s_m.clamp(0.0, self.length_m);
        let k = ((s / ARC_STEP_M).floor() as usize).min(n - 2);
        let len = self.segment_length(k);
        let w = if len > 0.0 {
            ((s - k as f64 * ARC_STEP_M) / len).clamp(0.0, 1.0)
        } else {
            1.0
        };
        self.points[k] + (self.points[k + 1] - self.points[k]) * w
    }

    /// The unit direction of the path ahead of the current phase (toward the path one
    /// full lead ahead, or one step ahead without a lead); zero at the path's end.
    pub fn direction(&self) -> Vector3<f64> {
        let ahead = self.gate.lead_m.max(ARC_STEP_M);
        (self.at(self.phase_m + ahead) - self.at(self.phase_m))
            .try_normalize(1e-9)
            .unwrap_or_else(Vector3::zeros)
    }

    /// Moves the phase forward to the path point closest to `x` within the search window
    /// (never back).
    pub fn follow(&mut self, x: &Vector3<f64>) {
        if self.points.len() < 2 {
            return;
        }
        let first = ((self.phase_m / ARC_STEP_M).floor() as usize).min(self.points.len() - 2);
        let window = (SEARCH_WINDOW_M / ARC_STEP_M).ceil() as usize;
        let last = (first + window).min(self.points.len() - 2);
        let mut best = (f64::INFINITY, self.phase_m);
        for k in first..=last {
            let (w, d2) = segment_foot(x, &self.points[k], &self.points[k + 1]);
            if d2 < best.0 {
                best = (d2, k as f64 * ARC_STEP_M + w * self.segment_length(k));
            }
        }
        self.phase_m = self.phase_m.max(best.1);
    }

    /// One tick: follows the arm at `x`, then returns the reference for the partner's
    /// force `f_e` (base frame, N).
    pub fn next(&mut self, x: &Vector3<f64>, f_e: &Vector3<f64>) -> Vector3<f64> {
        self.follow(x);
        let lead = self.gate.lead_m(f_e.dot(&self.direction()));
        self.at(self.phase_m + lead)
    }

    /// Back to phase 0 (on the path through new points, if given, resampled by arc
    /// length).
    pub fn restart(&mut self, points: Option<&[Vector3<f64>]>) {
        if let Some(points) = points {
            self.points = resample_by_arc_length(points, ARC_STEP_M);
            self.length_m = points.windows(2).map(|ab| (ab[1] - ab[0]).norm()).sum();
        }
        self.phase_m = 0.0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const GATE: PhaseGate = PhaseGate {
        lead_m: 0.04,
        full_push_n: 2.0,
    };

    /// A straight plan 0.5 m along +y, sampled every millimetre.
    fn line() -> PhaseReference {
        let points: Vec<_> = (0..=500)
            .map(|k| Vector3::new(0.0, 0.001 * k as f64, 0.0))
            .collect();
        PhaseReference::new(&points, GATE)
    }

    #[test]
    fn the_gate_opens_with_the_push_along_the_path_only() {
        assert_eq!(GATE.lead_m(0.0), 0.0);
        assert_eq!(GATE.lead_m(-5.0), 0.0);
        assert!((GATE.lead_m(1.0) - 0.02).abs() < 1e-12);
        assert_eq!(GATE.lead_m(10.0), 0.04);
        let closed = PhaseGate {
            lead_m: 0.04,
            full_push_n: 0.0,
        };
        assert_eq!(closed.lead_m(5.0), 0.0);
    }

    #[test]
    fn without_a_push_the_reference_is_the_arms_foot_on_the_plan() {
        let mut r = line();
        // On the path (within the 15 cm search window): the reference is the arm.
        let x = Vector3::new(0.0, 0.0734, 0.0);
        let x_r = r.next(&x, &Vector3::zeros());
        assert!((x_r - x).norm() < 1e-12, "{x_r}");
        // Beside it: the foot, so the spring pulls straight back across the path.
        let beside = Vector3::new(0.05, 0.15, 0.0);
        let x_r = r.next(&beside, &Vector3::new(3.0, 0.0, 0.0));
        assert!((x_r - Vector3::new(0.0, 0.15, 0.0)).norm() < 1e-12, "{x_r}");
    }

    #[test]
    fn a_push_along_the_path_leads_and_a_push_back_does_not_move_the_phase_back() {
        let mut r = line();
        let x = Vector3::new(0.0, 0.1, 0.0);
        // A half push: half the lead, 2 cm ahead.
        let x_r = r.next(&x, &Vector3::new(0.0, 1.0, 0.0));
        assert!((x_r.y - 0.12).abs() < 1e-9, "{x_r}");
        // The arm pushed back 5 cm: the phase stays, the reference pulls forward.
        let back = Vector3::new(0.0, 0.05, 0.0);
        let x_r = r.next(&back, &Vector3::new(0.0, -4.0, 0.0));
        assert!((x_r.y - 0.1).abs() < 1e-9, "{x_r}");
        assert!((r.phase_m() - 0.1).abs() < 1e-9);
    }

    #[test]
    fn the_projection_is_the_brute_force_closest_point_within_the_window() {
        // A curved plan: a quarter circle of radius 0.3 m in 300 points.
        let points: Vec<Vector3<f64>> = (0..=300)
            .map(|k| {
                let a = std::f64::consts::FRAC_PI_2 * k as f64 / 300.0;
                Vector3::new(0.3 * a.cos(), 0.3 * a.sin(), 0.0)
            })
            .collect();
        let mut seed = 7u64;
        let mut uniform = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        for _ in 0..200 {
            let mut r = PhaseReference::new(&points, GATE);
            let a = std::f64::consts::FRAC_PI_2 * 0.3 * uniform();
            let radius = 0.25 + 0.1 * uniform();
            let x = Vector3::new(radius * a.cos(), radius * a.sin(), 0.02 * uniform());
            r.follow(&x);
            // Brute force on a fine resampling of the polyline (0.47 m long).
            let brute = (0..=5_000)
                .map(|i| i as f64 * 1e-4)
                .min_by(|s, t| (r.at(*s) - x).norm().total_cmp(&(r.at(*t) - x).norm()))
                .unwrap();
            assert!(
                (r.phase_m() - brute).abs() < 2e-4,
                "{} vs {brute}",
                r.phase_m()
            );
        }
    }

    #[test]
    fn the_polyline_distance_is_the_closed_form_on_a_corner() {
        let corner = [
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(1.0, 0.0, 0.0),
            Vector3::new(1.0, 1.0, 0.0),
        ];
        let d = |x: f64, y: f64, z: f64| distance_to_polyline(&Vector3::new(x, y, z), &corner);
        assert!((d(0.5, -0.3, 0.0) - 0.3).abs() < 1e-12);
        assert!((d(1.2, 0.5, 0.4) - (0.04f64 + 0.16).sqrt()).abs() < 1e-12);
        assert!((d(-3.0, 4.0, 0.0) - 5.0).abs() < 1e-12);
        assert!(
            (distance_to_polyline(&Vector3::new(1.0, 2.0, 2.0), &corner[..1]) - 3.0).abs() < 1e-12
        );
        assert_eq!(distance_to_polyline(&Vector3::zeros(), &[]), f64::INFINITY);
    }

    #[test]
    fn at_the_end_of_the_plan_the_reference_rests_at_its_last_point() {
        let mut r = line();
        let x = Vector3::new(0.0, 0.6, 0.0);
        for _ in 0..10 {
            r.next(&x, &Vector3::new(0.0, 5.0, 0.0));
        }
        let x_r = r.next(&x, &Vector3::new(0.0, 5.0, 0.0));
        assert!((x_r - Vector3::new(0.0, 0.5, 0.0)).norm() < 1e-12, "{x_r}");
        assert_eq!(r.direction(), Vector3::zeros());
    }

    #[test]
    fn resampling_by_arc_length_keeps_the_path_and_spaces_its_points_evenly() {
        // An uneven polyline: a fast leg, a corner, slow steps and repeated points.
        let mut points = vec![Vector3::zeros(), Vector3::new(0.1, 0.0, 0.0)];
        points.push(Vector3::new(0.1, 0.0, 0.0));
        for k in 1..=37 {
            points.push(Vector3::new(0.1, 0.0013 * k as f64, 0.0));
        }
        let length = 0.1 + 0.0013 * 37.0;
        let resampled = resample_by_arc_length(&points, ARC_STEP_M);
        assert_eq!(resampled.len(), (length / ARC_STEP_M).floor() as usize + 2);
        assert_eq!(resampled[0], points[0]);
        assert_eq!(resampled.last(), points.last());
        for p in &resampled {
            assert!(distance_to_polyline(p, &points) < 1e-12, "{p}");
        }
        // Away from the corner every step is the arc step.
        for ab in resampled[..49].windows(2) {
            assert!(((ab[1] - ab[0]).norm() - ARC_STEP_M).abs() < 1e-12);
        }
        let r = PhaseReference::new(&points, GATE);
        assert!((r.length_m() - length).abs() < 1e-12);
        assert!((r.at(0.1) - Vector3::new(0.1, 0.0, 0.0)).norm() < 1e-12);
        assert!((r.at(0.12) - Vector3::new(0.1, 0.02, 0.0)).norm() < 1e-12);
        assert_eq!(r.at(1.0), *points.last().unwrap());
        // A point, and nothing.
        assert_eq!(resample_by_arc_length(&points[1..3], ARC_STEP_M).len(), 1);
        assert!(resample_by_arc_length(&[], ARC_STEP_M).is_empty());
    }

    #[test]
    fn the_lead_is_the_same_distance_whatever_the_pace_the_path_was_sampled_at() {
        // The same straight path, sampled at an even pace and at eq. (5)'s slowing one.
        let even: Vec<_> = (0..=400)
            .map(|k| Vector3::new(0.0, 0.001 * k as f64, 0.0))
            .collect();
        let slowing: Vec<_> = (0..=2000)
            .map(|k| Vector3::new(0.0, 0.4 * (1.0 - (-(k as f64) / 300.0).exp()), 0.0))
            .collect();
        for points in [even, slowing] {
            let mut r = PhaseReference::new(&points, GATE);
            for y in [0.05, 0.2, 0.3] {
                let x_r = r.next(&Vector3::new(0.0, y, 0.0), &Vector3::new(0.0, 5.0, 0.0));
                assert!((x_r.y - (y + 0.04)).abs() < 1e-9, "{y}: {x_r}");
            }
        }
    }
}
