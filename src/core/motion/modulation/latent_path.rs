//! The latent path of a modulated motion: a chain of straight eq. (13) pieces in closed
//! form toward each target in turn (with the shaping references before a via point), then
//! the nominal law of eq. (5) to the goal.

use super::{FinishOptions, RolloutOptions, Trajectory, ViaSwitch, dist, dot, latent, norm, task};
use crate::motion::LatentMotion;

/// One straight piece of eq. (13) in closed form.
#[derive(Debug, Clone)]
struct Line {
    start: Vec<f64>,
    u: Vec<f64>,
    w0: f64,
    r0: f64,
    h2: f64,
    /// Duration in units of `alpha t`.
    tau: f64,
}

impl Line {
    /// `w(tau) = w0 cosh(tau) + r0 sinh(tau)`, written without cancellation for `w0 < 0`.
    fn w(&self, tau: f64) -> f64 {
        let plus = if self.w0 < 0.0 {
            self.h2 / (self.r0 - self.w0)
        } else {
            self.w0 + self.r0
        };
        0.5 * (plus * tau.exp() + (self.w0 - self.r0) * (-tau).exp())
    }
    fn eval(&self, tau: f64, y: &mut [f64]) {
        let s = self.w(tau) - self.w0;
        for ((yi, start), u) in y.iter_mut().zip(&self.start).zip(&self.u) {
            *yi = start + s * u;
        }
    }
}

/// `alpha (t1 - t0)` to go from `w0` to `w1 >= w0` under `dw/dt = alpha sqrt(w^2 + h^2)`;
/// infinite if the line passes through the origin before `w1`.
fn tau_between(w0: f64, w1: f64, h2: f64) -> f64 {
    let r = |w: f64| (w * w + h2).sqrt();
    if w1 <= w0 {
        return 0.0;
    }
    if w1 <= 0.0 {
        let den = -w1 + r(w1);
        if den <= 0.0 {
            return f64::INFINITY;
        }
        ((-w0 + r(w0)) / den).ln()
    } else if w0 >= 0.0 {
        ((w1 + r(w1)) / (w0 + r(w0))).ln()
    } else {
        if h2 <= 0.0 {
            return f64::INFINITY;
        }
        ((-w0 + r(w0)) * (w1 + r(w1)) / h2).ln()
    }
}

/// The straight piece of eq. (13) from `anchor` toward the reference `(1 - alpha beta) y_v`,
/// up to where `switch` moves on past the target `y_v`; `None` if the motion stays put.
/// The flag is true when the target cannot be reached this way (energy already below it, or
/// the line runs into the goal first).
fn line_toward(
    anchor: &[f64],
    y_v: &[f64],
    alpha_beta: f64,
    switch: ViaSwitch,
) -> (Option<Line>, bool) {
    let yr: Vec<f64> = y_v.iter().map(|v| v * (1.0 - alpha_beta)).collect();
    let d: Vec<f64> = yr.iter().zip(anchor).map(|(r, a)| r - a).collect();
    let len = norm(&d);
    let r0 = norm(anchor);
    if len <= 1e-12 * r0.max(1e-300) {
        return (None, false);
    }
    let u: Vec<f64> = d.iter().map(|v| v / len).collect();
    let w0 = dot(anchor, &u);
    let h2 = (r0 * r0 - w0 * w0).max(0.0);
    let w_ref = w0 + len;
    let mut missed_energy = false;
    let w_event = match switch {
        ViaSwitch::Passing => dot(y_v, &u).min(w_ref),
        ViaSwitch::Energy => {
            let rv = norm(y_v);
            if rv >= r0 {
                missed_energy = true;
                w0
            } else {
                -(rv * rv - h2).max(0.0).sqrt()
            }
        }
    }
    .max(w0);
    let tau = tau_between(w0, w_event, h2);
    if !tau.is_finite() {
        // The straight latent line runs into the goal first: stop there.
        return (None, true);
    }
    if tau <= 0.0 {
        return (None, missed_energy);
    }
    let line = Line {
        start: anchor.to_vec(),
        u,
        w0,
        r0,
        h2,
        tau,
    };
    (Some(line), missed_energy)
}

/// Shaping references before a via point `x_v` approached from the latent point `anchor`
/// (our addition to eq. 13, see the module docs): with `x_n(s)` the nominal motion from
/// `anchor` and `s_v` its closest approach to `x_v`, the task points `x_n(s_j) + b(s_j / s_v)
/// (x_v - x_n(s_v))`, `b` the smoothstep `3 u^2 - 2 u^3`, at [`SHAPING_POINTS`] equally
/// spaced `s_j < s_v`, mapped to latent space. Tracking them one after the other bends the
/// motion away from the nominal one by at most about the via point's own offset, where a
/// single straight latent line to `G(x_v)` can swing much farther in task space.
fn shaping_points(model: &dyn LatentMotion, anchor: &[f64], x_v: &[f64]) -> Vec<Vec<f64>> {
    // The nominal motion from the anchor at `s = alpha t`.
    let nominal = |s: f64| -> Vec<f64> {
        let mut y = vec![0.0; anchor.len()];
        model.latent_at(anchor, s / model.alpha(), &mut y);
        task(model, &y)
    };
    let gap = |s: f64| dist(&nominal(s), x_v);
    let (s_max, grid) = (SHAPING_HORIZON, 600);
    let h = s_max / grid as f64;
    let mut best = (0.0, gap(0.0));
    for i in 1..=grid {
        let g = gap(i as f64 * h);
        if g < best.1 {
            best = (i as f64 * h, g);
        }
    }
    // Golden-section refinement on the bracketing cells.
    let (mut a, mut b) = ((best.0 - h).max(0.0), (best.0 + h).min(s_max));
    let phi = 0.5 * (5f64.sqrt() - 1.0);
    for _ in 0..40 {
        let (c, d) = (b - phi * (b - a), a + phi * (b - a));
        if gap(c) < gap(d) {
            b = d;
        } else {
            a = c;
        }
    }
    let s_v = 0.5 * (a + b);
    if s_v <= 0.0 {
        return Vec::new();
    }
    let closest = nominal(s_v);
    let offset: Vec<f64> = x_v.iter().zip(&closest).map(|(v, c)| v - c).collect();
    (1..=SHAPING_POINTS)
        .map(|j| {
            let u = j as f64 / (SHAPING_POINTS + 1) as f64;
            let blend = u * u * (3.0 - 2.0 * u);
            let x: Vec<f64> = nominal(u * s_v)
                .iter()
                .zip(&offset)
                .map(|(n, o)| n + blend * o)
                .collect();
            latent(model, &x)
        })
        .filter(|y| y.iter().all(|v| v.is_finite()))
        .collect()
}

/// Shaping references per via point (see `shaping_points`).
pub const SHAPING_POINTS: usize = 12;
/// The closest approach of the nominal motion to a via point is searched for up to this
/// `alpha t` (the latent distance to the goal shrinks by `e^-12`, about 6e-6).
const SHAPING_HORIZON: f64 = 12.0;

#[derive(Debug, Clone)]
enum Piece {
    Line(Line),
    /// A target passed where the motion already is (zero duration).
    Hold(Vec<f64>),
    Radial(Vec<f64>),
}

/// A via point the path is planned to pass, in latent space.
#[derive(Debug, Clone)]
pub(super) struct Target {
    pub(super) x: Vec<f64>,
    pub(super) y: Vec<f64>,
    pub(super) switch: ViaSwitch,
    pub(super) source: TargetSource,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum TargetSource {
    User(usize),
    Obstacle(usize),
}

/// Where the path passes each target.
#[derive(Debug, Clone)]
pub(super) struct Event {
    pub(super) t: f64,
    pub(super) x: Vec<f64>,
    pub(super) y: Vec<f64>,
    pub(super) missed_energy: bool,
}

pub(super) struct LatentPath {
    alpha: f64,
    /// [`LatentMotion::latent_offset`] of the radial piece.
    latent_offset: f64,
    /// (start time s, piece); the last piece is radial.
    pieces: Vec<(f64, Piece)>,
    /// Per piece: the index of the target it runs toward (`targets.len()` for the radial
    /// piece); the shaping pieces before a via point count as running toward it.
    target_of: Vec<usize>,
    pub(super) events: Vec<Event>,
}

impl LatentPath {
    pub(super) fn build(
        model: &dyn LatentMotion,
        y0: &[f64],
        targets: &[Target],
        alpha_beta: f64,
        shaping: bool,
    ) -> LatentPath {
        let alpha = model.alpha();
        let mut pieces = Vec::with_capacity(targets.len() + 1);
        let mut target_of = Vec::with_capacity(targets.len() + 1);
        let mut events = Vec::with_capacity(targets.len());
        let mut anchor = y0.to_vec();
        let mut t = 0.0;
        for (index, target) in targets.iter().enumerate() {
            if shaping && matches!(target.source, TargetSource::User(_)) {
                // The approach follows the nominal motion, bent smoothly toward the via point.
                for y_shape in shaping_points(model, &anchor, &target.x) {
                    if let (Some(line), _) =
                        line_toward(&anchor, &y_shape, alpha_beta, ViaSwitch::Passing)
                    {
                        let mut end = vec![0.0; anchor.len()];
                        line.eval(line.tau, &mut end);
                        let tau = line.tau;
                        pieces.push((t, Piece::Line(line)));
                        target_of.push(index);
                        t += tau / alpha;
                        anchor = end;
                    }
                }
            }
            target_of.push(index);
            let (line, missed_energy) = line_toward(&anchor, &target.y, alpha_beta, target.switch);
            match line {
                Some(line) => {
                    let mut end = vec![0.0; anchor.len()];
                    line.eval(line.tau, &mut end);
                    let tau = line.tau;
                    pieces.push((t, Piece::Line(line)));
                    t += tau / alpha;
                    anchor = end;
                }
                None => pieces.push((t, Piece::Hold(anchor.clone()))),
            }
            events.push(Event {
                t,
                x: task(model, &anchor),
                y: anchor.clone(),
                missed_energy,
            });
        }
        pieces.push((t, Piece::Radial(anchor)));
        target_of.push(targets.len());
        LatentPath {
            alpha,
            latent_offset: model.latent_offset(),
            pieces,
            target_of,
            events,
        }
    }

    pub(super) fn eval(&self, t: f64, y: &mut [f64]) {
        let idx = self
            .pieces
            .partition_point(|(t0, _)| *t0 <= t)
            .saturating_sub(1);
        let (t0, piece) = &self.pieces[idx];
        let tau = self.alpha * (t - t0);
        match piece {
            Piece::Line(line) => line.eval(tau.min(line.tau), y),
            Piece::Hold(p) => y.copy_from_slice(p),
            Piece::Radial(start) => {
                let r0 = start.iter().map(|v| v * v).sum::<f64>().sqrt();
                let s = crate::motion::latent_scale(1.0, self.latent_offset, r0, tau);
                for (yi, si) in y.iter_mut().zip(start) {
                    *yi = si * s;
                }
            }
        }
    }

    /// Index of the target the motion runs toward at time `t` (`targets.len()` after the
    /// last one).
    pub(super) fn target_at(&self, t: f64) -> usize {
        let piece = self
            .pieces
            .partition_point(|(t0, _)| *t0 <= t)
            .saturating_sub(1);
        self.target_of[piece]
    }

    pub(super) fn sample(&self, model: &dyn LatentMotion, options: &RolloutOptions) -> Trajectory {
        let dim = model.dim();
        let mut x = vec![0.0; options.samples * dim];
        let mut y = vec![0.0; options.samples * dim];
        let t: Vec<f64> = (0..options.samples)
            .map(|k| k as f64 * options.dt_s)
            .collect();
        for (k, &tk) in t.iter().enumerate() {
            let yk = &mut y[k * dim..(k + 1) * dim];
            self.eval(tk, yk);
            model.from_latent(yk, &mut x[k * dim..(k + 1) * dim]);
        }
        Trajectory { dim, t, x, y }
    }

    /// Appends samples every `dt_s` until the last is within `finish.tolerance` of `goal`
    /// or the trajectory holds `finish.max_samples`, and only after the last piece began.
    pub(super) fn finish(
        &self,
        model: &dyn LatentMotion,
        trajectory: &mut Trajectory,
        goal: &[f64],
        finish: &FinishOptions,
        dt_s: f64,
    ) {
        let dim = model.dim();
        let mut y = vec![0.0; dim];
        let mut x = vec![0.0; dim];
        while trajectory.len() < finish.max_samples
            && (trajectory.final_distance_to(goal) > finish.tolerance
                || trajectory.t.last().is_some_and(|&t| t < self.end_time()))
        {
            let t = trajectory.len() as f64 * dt_s;
            self.eval(t, &mut y);
            model.from_latent(&y, &mut x);
            trajectory.t.push(t);
            trajectory.x.extend_from_slice(&x);
            trajectory.y.extend_from_slice(&y);
        }
    }

    pub(super) fn end_time(&self) -> f64 {
        self.pieces.last().map(|(t, _)| *t).unwrap_or(0.0)
    }
}
