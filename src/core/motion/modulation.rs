//! Via points (eq. 11-13) and obstacle avoidance (eq. 14, Algorithm 1) without retraining.
//!
//! Everything works through [`LatentMotion`]: with `y = G(x)` the nominal motion is the
//! straight latent line `y(t) = G(x0) e^{-alpha t}` (eq. 5). Modulation replaces it by a
//! chain of straight latent pieces (eq. 13), each evaluated in closed form, so generation
//! needs no ODE integration and its accuracy does not depend on the time step.
//!
//! # Readings we chose (docs/method.md#via-points and docs/method.md#obstacles)
//!
//! - `y_s = G(x_v)` (the point of energy `V_v` on the latent ray through `G(x_v)`) and the
//!   tracked reference is `y_r = y_s - alpha beta y_s` (eq. 12).
//! - Eq. (13), `yd = alpha |y| (y_r - y) / |y_r - y|`, moves `y` on the straight line to `y_r`
//!   at latent speed `alpha |y|`. With `w = y . u` (`u` the unit direction) and `h` the
//!   distance of the line from the origin, `dw/dt = alpha sqrt(w^2 + h^2)`, whose solution is
//!   `w(t) = w0 cosh(alpha t) + |y_0| sinh(alpha t)`: that is what we evaluate.
//! - Switching ([`ViaSwitch`]): `Energy` switches when `V(y) <= V_v`
//!   (docs/method.md#via-points); `Passing`
//!   switches at the point of the line closest to `G(x_v)`, i.e. when the motion passes it.
//!   With `Energy` the latent miss is about `alpha beta |y_v| tan(theta)`, `theta` the angle
//!   between the approach and the ray through `y_v`; it fails when `theta >= 90 deg` (the
//!   line reaches the energy level away from the via point). `Passing` misses by at most
//!   `alpha beta |y_v|` for any approach, so it is the default. Either way `beta` is reduced
//!   (x 0.1, up to [`ViaOptions::max_refinements`] times) until every targeted via point is
//!   passed within [`ViaOptions::pass_tolerance`].
//! - Shaping (our addition): a single straight latent line from `G(x_0)` to `G(x_v)` maps
//!   to a task-space curve that can swing far from the nominal motion where `G` bends
//!   strongly (the shipped transport skill swung 20.6 cm off for a via point 10 cm beside
//!   the path). So a via point is approached through [`SHAPING_POINTS`] intermediate
//!   references on the nominal motion bent smoothly toward it in task space
//!   ([`shaping_points`]), each tracked by eq. (13) with `Passing` switching: the motion
//!   leaves the nominal one tangentially and deviates from it by about the via point's own
//!   offset (at most 1.3 x on the transport skill, tested).
//! - Several via points are sorted by energy, highest first. A via point with `V_v >= V_0`
//!   is reported unreachable ([`ViaOutcome::reachable`] false) and not targeted.
//! - After the last via point the motion returns to the model's nominal law: `yd = -alpha y`,
//!   or the finite-time law of [`super::latent_scale`], which ends exactly at the goal.
//!
//! Obstacles (our reading of Algorithm 1; the algorithm is missing from the text): roll out;
//! find the first sample segment that enters a safety ball; on a slightly inflated boundary
//! (radius `r (1 + margin)`) solve eq. (14) for the *exit* tangent points, where the flow
//! toward the next target is tangent (`< G^{-1}(y + (1 - gamma)(y_next - y)) - x, x - x_o > =
//! 0`; with `y_next = 0` this is exactly eq. 14), and the same condition for the *entry*
//! tangent points of the straight latent line from the current anchor. Root finding is 1-D
//! on the angle of a circle: in 2-D the boundary itself; in 3-D the great circle of the
//! sphere in the plane spanned by the nominal path's direction and its deviation from the
//! centre at its deepest point (the plane in which the nominal motion would be deflected
//! least). The wrap passes the entry tangent point, arc points on the side the nominal path
//! deviates least to (the side of its deepest point), and the exit tangent point, all as
//! via points (`Passing` switching). The result is checked; if the path still enters the
//! ball, the wrap is recomputed with a doubled margin and halved arc step (up to
//! [`ObstacleOptions::max_refinements`] times). Several obstacles are handled in the order
//! the motion meets them, which is decreasing energy. Boundaries that overlap (inflated) are
//! planned around as one, the smallest ball enclosing them, unless that ball would contain
//! the start, the goal or a via point. The minimum clearance achieved over
//! all samples is reported, negative if the motion still enters a ball.

use serde::Serialize;

use super::LatentMotion;
use crate::lasa::LasaShape;

/// The largest dimension a [`GoalShift`] supports (it uses stack buffers).
pub const MAX_DIM: usize = 8;

/// An error of the modulation layer. Every variant names the offending input.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ModulationError {
    #[error("{what}: has {got} coordinates, the motion model is {expected}-D")]
    Dimension {
        what: String,
        expected: usize,
        got: usize,
    },
    #[error("{what}: coordinate {index} is {value}, not a finite number")]
    NotFinite {
        what: String,
        index: usize,
        value: f64,
    },
    #[error("obstacle {index}: radius {radius} must be a positive finite length")]
    BadRadius { index: usize, radius: f64 },
    #[error("obstacles need a 2-D (circles) or 3-D (spheres) model, this one is {dim}-D")]
    ObstacleDimension { dim: usize },
    #[error("option {field} = {value}: {reason}")]
    BadOption {
        field: &'static str,
        value: f64,
        reason: &'static str,
    },
    #[error(
        "{what} {point:?} is outside the data region (min {min:?}, max {max:?}): the learned \
         motion is not defined by data there (RegionPolicy::Warn, `--allow-outside` on the \
         command line, accepts it with a warning)"
    )]
    OutsideDataRegion {
        what: String,
        point: Vec<f64>,
        min: Vec<f64>,
        max: Vec<f64>,
    },
    #[error(
        "{what} {point:?} lies inside the safety boundary of obstacle {obstacle} (centre {center:?}, radius {radius})"
    )]
    InsideObstacle {
        what: String,
        point: Vec<f64>,
        obstacle: usize,
        center: Vec<f64>,
        radius: f64,
    },
    #[error("the model maps {what} {point:?} to a non-finite latent point")]
    LatentNotFinite { what: String, point: Vec<f64> },
    #[error("goal shift: dimension {dim} exceeds the supported {MAX_DIM}")]
    GoalDimension { dim: usize },
}

fn check_point(what: &str, p: &[f64], dim: usize) -> Result<(), ModulationError> {
    if p.len() != dim {
        return Err(ModulationError::Dimension {
            what: what.to_owned(),
            expected: dim,
            got: p.len(),
        });
    }
    if let Some((index, &value)) = p.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(ModulationError::NotFinite {
            what: what.to_owned(),
            index,
            value,
        });
    }
    Ok(())
}

fn positive(field: &'static str, value: f64) -> Result<(), ModulationError> {
    if !(value.is_finite() && value > 0.0) {
        return Err(ModulationError::BadOption {
            field,
            value,
            reason: "must be a positive finite number",
        });
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------
// Small vector helpers on slices.

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}
fn norm(a: &[f64]) -> f64 {
    dot(a, a).sqrt()
}
fn dist(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f64>()
        .sqrt()
}
fn latent(model: &dyn LatentMotion, x: &[f64]) -> Vec<f64> {
    let mut y = vec![0.0; model.dim()];
    model.to_latent(x, &mut y);
    y
}
fn task(model: &dyn LatentMotion, y: &[f64]) -> Vec<f64> {
    let mut x = vec![0.0; model.dim()];
    model.from_latent(y, &mut x);
    x
}
/// Distance from `p` to the segment `a b`.
fn point_segment_distance(p: &[f64], a: &[f64], b: &[f64]) -> f64 {
    let ab: Vec<f64> = a.iter().zip(b).map(|(a, b)| b - a).collect();
    let ap: Vec<f64> = a.iter().zip(p).map(|(a, p)| p - a).collect();
    let l2 = dot(&ab, &ab);
    let s = if l2 > 0.0 {
        (dot(&ap, &ab) / l2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let mut d2 = 0.0;
    for i in 0..p.len() {
        let c = a[i] + s * ab[i] - p[i];
        d2 += c * c;
    }
    d2.sqrt()
}

// ---------------------------------------------------------------------------------------
// Rollout.

/// Sampling of a generated trajectory.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RolloutOptions {
    /// Time step between samples, s.
    pub dt_s: f64,
    /// Number of samples, including the start.
    pub samples: usize,
}

impl Default for RolloutOptions {
    fn default() -> Self {
        Self {
            dt_s: 0.01,
            samples: 1000,
        }
    }
}

impl RolloutOptions {
    /// The sampling of a shape's first demonstration (LASA: 1000 samples).
    pub fn for_shape(shape: &LasaShape) -> Self {
        match shape.demos.first() {
            Some(d) if d.len() >= 2 => Self {
                dt_s: d.dt,
                samples: d.len(),
            },
            _ => Self::default(),
        }
    }

    fn validate(&self) -> Result<(), ModulationError> {
        positive("dt_s", self.dt_s)?;
        if self.samples < 2 {
            return Err(ModulationError::BadOption {
                field: "samples",
                value: self.samples as f64,
                reason: "a trajectory needs at least 2 samples",
            });
        }
        Ok(())
    }
}

/// A generated trajectory: samples at `t[k] = k dt` in task space and latent space.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    pub dim: usize,
    /// Sample times, s.
    pub t: Vec<f64>,
    /// Task-space samples, row-major (`samples x dim`), data units.
    pub x: Vec<f64>,
    /// Latent samples `y = G(x)`, row-major.
    pub y: Vec<f64>,
}

impl Trajectory {
    pub fn len(&self) -> usize {
        self.t.len()
    }
    pub fn is_empty(&self) -> bool {
        self.t.is_empty()
    }
    /// Task-space sample `k`.
    pub fn point(&self, k: usize) -> &[f64] {
        &self.x[k * self.dim..(k + 1) * self.dim]
    }
    /// Latent sample `k`.
    pub fn latent_point(&self, k: usize) -> &[f64] {
        &self.y[k * self.dim..(k + 1) * self.dim]
    }
    /// Task-space samples as rows.
    pub fn points(&self) -> Vec<Vec<f64>> {
        self.x.chunks(self.dim).map(<[f64]>::to_vec).collect()
    }
    /// Task-space samples of a 2-D trajectory as `[x, y]` pairs.
    pub fn points_2d(&self) -> Vec<[f64; 2]> {
        self.x
            .chunks(self.dim)
            .map(|p| [p[0], p.get(1).copied().unwrap_or(0.0)])
            .collect()
    }
    /// Latent samples of a 2-D trajectory as pairs.
    pub fn latent_2d(&self) -> Vec<[f64; 2]> {
        self.y
            .chunks(self.dim)
            .map(|p| [p[0], p.get(1).copied().unwrap_or(0.0)])
            .collect()
    }
    /// Smallest distance from `p` to the polyline through the samples.
    pub fn distance_to(&self, p: &[f64]) -> f64 {
        if self.len() == 1 {
            return dist(self.point(0), p);
        }
        (0..self.len() - 1)
            .map(|k| point_segment_distance(p, self.point(k), self.point(k + 1)))
            .fold(f64::INFINITY, f64::min)
    }
    /// Distance of the last sample to the goal (the origin), data units.
    pub fn final_error(&self) -> f64 {
        norm(self.point(self.len() - 1))
    }
    /// Distance of the last sample to `goal`, data units.
    pub fn final_distance_to(&self, goal: &[f64]) -> f64 {
        dist(self.point(self.len() - 1), goal)
    }
}

/// The nominal motion `x(t) = G^{-1}(G(x0) e^{-alpha t})` (eq. 5) from any start.
pub fn rollout(
    model: &dyn LatentMotion,
    x0: &[f64],
    options: &RolloutOptions,
) -> Result<Trajectory, ModulationError> {
    let dim = model.dim();
    check_point("start", x0, dim)?;
    options.validate()?;
    let mut x = vec![0.0; options.samples * dim];
    let mut y = vec![0.0; options.samples * dim];
    rollout_into(model, x0, options.dt_s, &mut x, Some(&mut y))?;
    Ok(Trajectory {
        dim,
        t: (0..options.samples)
            .map(|k| k as f64 * options.dt_s)
            .collect(),
        x,
        y,
    })
}

/// The allocation-free nominal rollout: fills `x_out` (`samples x dim`, row-major) with
/// `G^{-1}(G(x0) e^{-alpha k dt})` ([`LatentMotion::latent_at`]), and `y_out` with the latent samples if given.
pub fn rollout_into(
    model: &dyn LatentMotion,
    x0: &[f64],
    dt_s: f64,
    x_out: &mut [f64],
    mut y_out: Option<&mut [f64]>,
) -> Result<(), ModulationError> {
    let dim = model.dim();
    check_point("start", x0, dim)?;
    positive("dt_s", dt_s)?;
    if dim == 0 || dim > MAX_DIM || x_out.len() % dim != 0 {
        return Err(ModulationError::Dimension {
            what: "output buffer".into(),
            expected: dim,
            got: x_out.len() % dim.max(1),
        });
    }
    let mut y0 = [0.0; MAX_DIM];
    model.to_latent(x0, &mut y0[..dim]);
    if y0[..dim].iter().any(|v| !v.is_finite()) {
        return Err(ModulationError::LatentNotFinite {
            what: "start".into(),
            point: x0.to_vec(),
        });
    }
    let mut y = [0.0; MAX_DIM];
    for (k, xk) in x_out.chunks_mut(dim).enumerate() {
        model.latent_at(&y0[..dim], k as f64 * dt_s, &mut y[..dim]);
        model.from_latent(&y[..dim], xk);
        if let Some(ys) = y_out.as_deref_mut() {
            ys[k * dim..(k + 1) * dim].copy_from_slice(&y[..dim]);
        }
    }
    Ok(())
}

/// A motion with its goal moved to `goal`: `G'(x) = G(x - goal)`, so every modulation works
/// unchanged for a new goal (the data-frame goal of `inner` is its origin).
pub struct GoalShift<'a> {
    inner: &'a dyn LatentMotion,
    goal: [f64; MAX_DIM],
}

impl<'a> GoalShift<'a> {
    pub fn new(inner: &'a dyn LatentMotion, goal: &[f64]) -> Result<Self, ModulationError> {
        let dim = inner.dim();
        if dim > MAX_DIM {
            return Err(ModulationError::GoalDimension { dim });
        }
        check_point("goal", goal, dim)?;
        let mut g = [0.0; MAX_DIM];
        g[..dim].copy_from_slice(goal);
        Ok(Self { inner, goal: g })
    }
}

impl LatentMotion for GoalShift<'_> {
    fn dim(&self) -> usize {
        self.inner.dim()
    }
    fn alpha(&self) -> f64 {
        self.inner.alpha()
    }
    fn latent_offset(&self) -> f64 {
        self.inner.latent_offset()
    }
    fn to_latent(&self, x: &[f64], y: &mut [f64]) {
        let d = self.dim();
        let mut shifted = [0.0; MAX_DIM];
        for i in 0..d {
            shifted[i] = x[i] - self.goal[i];
        }
        self.inner.to_latent(&shifted[..d], y);
    }
    fn from_latent(&self, y: &[f64], x: &mut [f64]) {
        self.inner.from_latent(y, x);
        for (xi, gi) in x.iter_mut().zip(&self.goal) {
            *xi += gi;
        }
    }
}

// ---------------------------------------------------------------------------------------
// The latent path: a chain of eq. (13) lines, then eq. (5).

/// When the reference switches to the next via point (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ViaSwitch {
    /// When `V(y) <= V_v` (the first reading, docs/method.md#via-points).
    Energy,
    /// At the point of the latent line closest to `G(x_v)` (default).
    Passing,
}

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
        for i in 0..y.len() {
            y[i] = self.start[i] + s * self.u[i];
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

/// Shaping references per via point (see [`shaping_points`]).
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
struct Target {
    x: Vec<f64>,
    y: Vec<f64>,
    switch: ViaSwitch,
    source: TargetSource,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum TargetSource {
    User(usize),
    Obstacle(usize),
}

/// Where the path passes each target.
#[derive(Debug, Clone)]
struct Event {
    t: f64,
    x: Vec<f64>,
    y: Vec<f64>,
    missed_energy: bool,
}

struct LatentPath {
    alpha: f64,
    /// [`LatentMotion::latent_offset`] of the radial piece.
    latent_offset: f64,
    /// (start time s, piece); the last piece is radial.
    pieces: Vec<(f64, Piece)>,
    /// Per piece: the index of the target it runs toward (`targets.len()` for the radial
    /// piece); the shaping pieces before a via point count as running toward it.
    target_of: Vec<usize>,
    events: Vec<Event>,
}

impl LatentPath {
    fn build(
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

    fn eval(&self, t: f64, y: &mut [f64]) {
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
                let s = super::latent_scale(1.0, self.latent_offset, r0, tau);
                for (yi, si) in y.iter_mut().zip(start) {
                    *yi = si * s;
                }
            }
        }
    }

    /// Index of the target the motion runs toward at time `t` (`targets.len()` after the
    /// last one).
    fn target_at(&self, t: f64) -> usize {
        let piece = self
            .pieces
            .partition_point(|(t0, _)| *t0 <= t)
            .saturating_sub(1);
        self.target_of[piece]
    }

    fn sample(&self, model: &dyn LatentMotion, options: &RolloutOptions) -> Trajectory {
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
    fn finish(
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

    fn end_time(&self) -> f64 {
        self.pieces.last().map(|(t, _)| *t).unwrap_or(0.0)
    }
}

// ---------------------------------------------------------------------------------------
// Public modulation API.

/// A spherical safety boundary: a circle in 2-D, a sphere in 3-D (data units).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Obstacle {
    pub center: Vec<f64>,
    pub radius: f64,
}

/// The box where the model was trained: the data's bounding box plus a margin.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DataRegion {
    pub min: Vec<f64>,
    pub max: Vec<f64>,
}

impl DataRegion {
    /// The bounding box of `points` grown on each side by `margin_fraction` of its extent in
    /// that axis (at least `margin_fraction / 2` of the largest extent, so a flat shape keeps
    /// some room across it).
    pub fn from_points<'p>(
        points: impl IntoIterator<Item = &'p [f64]>,
        margin_fraction: f64,
    ) -> Option<Self> {
        let mut min: Vec<f64> = Vec::new();
        let mut max: Vec<f64> = Vec::new();
        for p in points {
            if min.is_empty() {
                min = p.to_vec();
                max = p.to_vec();
            }
            for i in 0..p.len().min(min.len()) {
                min[i] = min[i].min(p[i]);
                max[i] = max[i].max(p[i]);
            }
        }
        if min.is_empty() {
            return None;
        }
        let largest = min.iter().zip(&max).map(|(a, b)| b - a).fold(0.0, f64::max);
        for i in 0..min.len() {
            let m = (margin_fraction * (max[i] - min[i])).max(0.5 * margin_fraction * largest);
            min[i] -= m;
            max[i] += m;
        }
        Some(Self { min, max })
    }

    /// The demonstrations' bounding box plus 10 % on each side (the box of the convergence
    /// grid of the metrics).
    pub fn from_shape(shape: &LasaShape) -> Option<Self> {
        let pts: Vec<[f64; 2]> = shape.all_positions().map(|p| [p.x, p.y]).collect();
        Self::from_points(pts.iter().map(|p| &p[..]), 0.1)
    }

    pub fn contains(&self, p: &[f64]) -> bool {
        p.len() == self.min.len()
            && p.iter()
                .zip(self.min.iter().zip(&self.max))
                .all(|(v, (a, b))| *v >= *a && *v <= *b)
    }
}

/// What to do with a start or via point outside the [`DataRegion`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum RegionPolicy {
    /// A clear error ([`ModulationError::OutsideDataRegion`]).
    #[default]
    Reject,
    /// Go on and list the point in [`ModulatedMotion::warnings`].
    Warn,
}

/// Via-point settings (eq. 12-13).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ViaOptions {
    /// `beta` of eq. (12), s: the reference is `(1 - alpha beta) G(x_v)`.
    pub beta_s: f64,
    pub switch: ViaSwitch,
    /// A targeted via point passed farther than this (data units) makes `beta` shrink.
    pub pass_tolerance: f64,
    /// How often `beta` may be divided by 10.
    pub max_refinements: usize,
    /// Approach each via point through its [`shaping_points`] (default); `false` is the
    /// single straight latent line of eq. (13).
    pub shaping: bool,
}

impl Default for ViaOptions {
    fn default() -> Self {
        Self {
            beta_s: 0.01,
            switch: ViaSwitch::Passing,
            pass_tolerance: 1e-3,
            max_refinements: 6,
            shaping: true,
        }
    }
}

/// Obstacle settings (eq. 14, Algorithm 1).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObstacleOptions {
    /// `gamma` of eq. (14), in (0, 1): the flow direction at `x` is `G^{-1}(gamma G(x)) - x`.
    pub gamma: f64,
    /// The wrap runs on a boundary of radius `r (1 + margin)`.
    pub margin: f64,
    /// Largest angle between consecutive wrap points, rad.
    pub arc_step_rad: f64,
    /// Samples of the angle when bracketing the roots of eq. (14).
    pub angle_samples: usize,
    /// How often a failed wrap is recomputed with doubled margin and halved step.
    pub max_refinements: usize,
}

impl Default for ObstacleOptions {
    fn default() -> Self {
        Self {
            gamma: 0.999,
            margin: 0.05,
            arc_step_rad: 15f64.to_radians(),
            angle_samples: 720,
            max_refinements: 4,
        }
    }
}

/// Rollouts that finish: sample on past [`RolloutOptions::samples`] (same time step) until
/// the motion is within `tolerance` of the goal, or `max_samples` in all.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FinishOptions {
    /// Data units (mm for LASA, m for a skill).
    pub tolerance: f64,
    /// The cap on the number of samples, including the start.
    pub max_samples: usize,
}

impl FinishOptions {
    /// Within `tolerance`, at most `factor` x the rollout's samples.
    pub fn within(tolerance: f64, rollout: &RolloutOptions, factor: usize) -> Self {
        Self {
            tolerance,
            max_samples: rollout.samples.saturating_mul(factor.max(1)),
        }
    }
}

/// All settings of [`modulate`].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ModulationOptions {
    pub rollout: RolloutOptions,
    pub via: ViaOptions,
    pub obstacle: ObstacleOptions,
    pub region_policy: RegionPolicy,
    /// `None`: exactly `rollout.samples` samples.
    pub finish: Option<FinishOptions>,
}

impl ModulationOptions {
    fn validate(&self) -> Result<(), ModulationError> {
        self.rollout.validate()?;
        if let Some(f) = &self.finish {
            positive("finish.tolerance", f.tolerance)?;
            if f.max_samples < self.rollout.samples {
                return Err(ModulationError::BadOption {
                    field: "finish.max_samples",
                    value: f.max_samples as f64,
                    reason: "must be at least rollout.samples",
                });
            }
        }
        positive("beta_s", self.via.beta_s)?;
        positive("pass_tolerance", self.via.pass_tolerance)?;
        let o = &self.obstacle;
        if !(o.gamma > 0.0 && o.gamma < 1.0) {
            return Err(ModulationError::BadOption {
                field: "gamma",
                value: o.gamma,
                reason: "eq. (14) needs 0 < gamma < 1 (close to 1)",
            });
        }
        if !(o.margin.is_finite() && o.margin > 0.0 && o.margin < 1.0) {
            return Err(ModulationError::BadOption {
                field: "margin",
                value: o.margin,
                reason: "must lie in (0, 1)",
            });
        }
        if !(o.arc_step_rad > 0.0 && o.arc_step_rad <= std::f64::consts::FRAC_PI_2) {
            return Err(ModulationError::BadOption {
                field: "arc_step_rad",
                value: o.arc_step_rad,
                reason: "must lie in (0, pi/2]",
            });
        }
        if o.angle_samples < 16 {
            return Err(ModulationError::BadOption {
                field: "angle_samples",
                value: o.angle_samples as f64,
                reason: "at least 16 samples are needed to bracket the roots",
            });
        }
        Ok(())
    }
}

/// A modulation problem: a start, via points and obstacles, in data units.
#[derive(Debug, Clone, Default)]
pub struct ModulationRequest<'a> {
    pub start: &'a [f64],
    pub via_points: &'a [Vec<f64>],
    pub obstacles: &'a [Obstacle],
    /// Where starts and via points must lie; `None` accepts anything.
    pub region: Option<&'a DataRegion>,
    pub options: ModulationOptions,
}

/// The outcome for one via point, in the order given.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ViaOutcome {
    pub point: Vec<f64>,
    /// `V_v = 1/2 |G(x_v)|^2` (eq. 11).
    pub energy: f64,
    /// False when `V_v >= V_0`: not targeted (and usually not passed).
    pub reachable: bool,
    /// Smallest distance between the generated motion and the via point, data units.
    pub pass_distance: f64,
    /// Time at which the reference switched past it, s (`None` if not targeted).
    pub pass_time_s: Option<f64>,
}

/// The outcome for one obstacle, in the order given.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ObstacleOutcome {
    pub obstacle: Obstacle,
    /// Smallest `|x_k - x_o| - r` over the samples, data units (negative: inside).
    pub clearance: f64,
    /// Whether the nominal motion entered the boundary and a wrap was planned.
    pub modulated: bool,
    /// The wrap's via points (entry tangent, arc points, exit tangent), data units.
    pub wrap_points: Vec<Vec<f64>>,
}

/// A modulated motion and what was achieved.
#[derive(Debug, Clone, PartialEq)]
pub struct ModulatedMotion {
    pub trajectory: Trajectory,
    /// `V_0 = 1/2 |G(x_0)|^2`.
    pub start_energy: f64,
    pub via: Vec<ViaOutcome>,
    pub obstacles: Vec<ObstacleOutcome>,
    /// Smallest clearance over all obstacles, `None` without obstacles.
    pub min_clearance: Option<f64>,
    /// The `beta` of eq. (12) finally used, s.
    pub beta_s: f64,
    pub warnings: Vec<String>,
}

impl ModulatedMotion {
    /// Indices of the via points that could not be targeted.
    pub fn unreachable(&self) -> Vec<usize> {
        self.via
            .iter()
            .enumerate()
            .filter(|(_, v)| !v.reachable)
            .map(|(i, _)| i)
            .collect()
    }
}

/// Generates a motion from `request.start` that passes the reachable via points (eq. 11-13)
/// and avoids the obstacles (eq. 14, Algorithm 1), without retraining. See the module docs.
pub fn modulate(
    model: &dyn LatentMotion,
    request: &ModulationRequest<'_>,
) -> Result<ModulatedMotion, ModulationError> {
    let dim = model.dim();
    let options = &request.options;
    options.validate()?;
    check_point("start", request.start, dim)?;
    for (i, v) in request.via_points.iter().enumerate() {
        check_point(&format!("via point {i}"), v, dim)?;
    }
    if !request.obstacles.is_empty() && !(dim == 2 || dim == 3) {
        return Err(ModulationError::ObstacleDimension { dim });
    }
    for (i, o) in request.obstacles.iter().enumerate() {
        check_point(&format!("obstacle {i} centre"), &o.center, dim)?;
        if !(o.radius.is_finite() && o.radius > 0.0) {
            return Err(ModulationError::BadRadius {
                index: i,
                radius: o.radius,
            });
        }
    }
    let mut warnings = Vec::new();
    if let Some(region) = request.region {
        let mut check = |what: String, p: &[f64]| -> Result<(), ModulationError> {
            if region.contains(p) {
                return Ok(());
            }
            match options.region_policy {
                RegionPolicy::Reject => Err(ModulationError::OutsideDataRegion {
                    what,
                    point: p.to_vec(),
                    min: region.min.clone(),
                    max: region.max.clone(),
                }),
                RegionPolicy::Warn => {
                    warnings.push(format!(
                        "{what} {p:?} is outside the data region; the motion there is extrapolated"
                    ));
                    Ok(())
                }
            }
        };
        check("start".into(), request.start)?;
        for (i, v) in request.via_points.iter().enumerate() {
            check(format!("via point {i}"), v)?;
        }
    }
    // The goal is wherever the model maps the latent origin (the origin unless the motion
    // is a [`GoalShift`]).
    let goal = task(model, &vec![0.0; dim]);
    for (j, o) in request.obstacles.iter().enumerate() {
        let inside = |what: String, p: &[f64]| -> Result<(), ModulationError> {
            if dist(p, &o.center) <= o.radius {
                return Err(ModulationError::InsideObstacle {
                    what,
                    point: p.to_vec(),
                    obstacle: j,
                    center: o.center.clone(),
                    radius: o.radius,
                });
            }
            Ok(())
        };
        inside("the start".into(), request.start)?;
        inside("the goal".into(), &goal)?;
        for (i, v) in request.via_points.iter().enumerate() {
            inside(format!("via point {i}"), v)?;
        }
    }

    let y0 = latent(model, request.start);
    if y0.iter().any(|v| !v.is_finite()) {
        return Err(ModulationError::LatentNotFinite {
            what: "start".into(),
            point: request.start.to_vec(),
        });
    }
    let v0 = 0.5 * dot(&y0, &y0);

    // Via points, eq. (11): energies, reachability, order by energy (highest first).
    let mut via: Vec<ViaOutcome> = Vec::with_capacity(request.via_points.len());
    let mut user_targets = Vec::new();
    for (i, xv) in request.via_points.iter().enumerate() {
        let yv = latent(model, xv);
        if yv.iter().any(|v| !v.is_finite()) {
            return Err(ModulationError::LatentNotFinite {
                what: format!("via point {i}"),
                point: xv.clone(),
            });
        }
        let energy = 0.5 * dot(&yv, &yv);
        let reachable = energy < v0;
        if !reachable {
            warnings.push(format!(
                "via point {i} {xv:?} is unreachable: its energy {energy:.4e} is not below the start's {v0:.4e}"
            ));
        } else {
            user_targets.push((
                energy,
                Target {
                    x: xv.clone(),
                    y: yv,
                    switch: options.via.switch,
                    source: TargetSource::User(i),
                },
            ));
        }
        via.push(ViaOutcome {
            point: xv.clone(),
            energy,
            reachable,
            pass_distance: f64::NAN,
            pass_time_s: None,
        });
    }
    user_targets.sort_by(|a, b| b.0.total_cmp(&a.0));
    let mut targets: Vec<Target> = user_targets.into_iter().map(|(_, t)| t).collect();

    let alpha = model.alpha();
    let mut beta = options.via.beta_s;
    // Overlapping boundaries are planned around as one enclosing ball.
    let mut keep_out: Vec<Vec<f64>> = vec![request.start.to_vec(), goal.clone()];
    keep_out.extend(request.via_points.iter().cloned());
    let (planning, cluster_of) =
        merge_overlapping(request.obstacles, options.obstacle.margin, &keep_out);
    let mut obstacle_level = vec![0usize; planning.len()];
    let mut obstacle_failed = vec![false; planning.len()];
    let mut obstacle_wrapped = vec![false; planning.len()];
    let max_rounds = 4 + planning.len() * (options.obstacle.max_refinements + 2) * 2;

    let mut rounds = 0usize;
    let (path, trajectory) = 'plan: loop {
        let alpha_beta = |beta: f64| (alpha * beta).min(0.5);
        let mut path =
            LatentPath::build(model, &y0, &targets, alpha_beta(beta), options.via.shaping);
        let mut trajectory = path.sample(model, &options.rollout);
        // Refine beta until every targeted via point is passed within tolerance.
        for _ in 0..options.via.max_refinements {
            let worst = targets
                .iter()
                .zip(&path.events)
                .filter(|(_, e)| !e.missed_energy)
                .map(|(t, e)| dist(&t.x, &e.x))
                .fold(0.0, f64::max);
            if worst <= options.via.pass_tolerance {
                break;
            }
            beta *= 0.1;
            path = LatentPath::build(model, &y0, &targets, alpha_beta(beta), options.via.shaping);
            trajectory = path.sample(model, &options.rollout);
        }
        loop {
            let Some((k, j)) = first_violation(&trajectory, &planning, &obstacle_failed) else {
                break 'plan (path, trajectory);
            };
            rounds += 1;
            if rounds > max_rounds {
                break 'plan (path, trajectory);
            }
            obstacle_wrapped[j] = true;
            // The piece in which the violation happens runs from target p-1 to target p.
            let p = path.target_at(trajectory.t[k]);
            let (lo, hi) = group_around(&targets, p, j);
            if lo < hi {
                obstacle_level[j] += 1;
            }
            let level = obstacle_level[j];
            if level > options.obstacle.max_refinements {
                obstacle_failed[j] = true;
                continue;
            }
            let anchor_y = if lo == 0 {
                y0.clone()
            } else {
                path.events[lo - 1].y.clone()
            };
            let next_y = targets
                .get(hi)
                .map(|t| t.y.clone())
                .unwrap_or_else(|| vec![0.0; dim]);
            let wrap = plan_wrap(
                model,
                &trajectory,
                &planning[j],
                &anchor_y,
                &next_y,
                level,
                &options.obstacle,
            );
            match wrap {
                Some(points) => {
                    let new: Vec<Target> = points
                        .into_iter()
                        .map(|x| Target {
                            y: latent(model, &x),
                            x,
                            switch: ViaSwitch::Passing,
                            source: TargetSource::Obstacle(j),
                        })
                        .collect();
                    targets.splice(lo..hi, new);
                    continue 'plan;
                }
                None => obstacle_failed[j] = true,
            }
        }
    };

    let mut trajectory = trajectory;
    if let Some(finish) = &options.finish {
        path.finish(model, &mut trajectory, &goal, finish, options.rollout.dt_s);
        let left = trajectory.final_distance_to(&goal);
        if left > finish.tolerance {
            warnings.push(format!(
                "the motion is still {left:.4} from the goal after {} samples (the cap)",
                trajectory.len()
            ));
        }
    }

    // Outcomes.
    for (target, event) in targets.iter().zip(&path.events) {
        if let TargetSource::User(i) = target.source {
            via[i].pass_time_s = Some(event.t);
            via[i].pass_distance = dist(&event.x, &target.x);
            if event.missed_energy {
                warnings.push(format!(
                    "via point {i}: the motion's energy fell below the via point's before reaching it"
                ));
            }
        }
    }
    for v in &mut via {
        let along = trajectory.distance_to(&v.point);
        v.pass_distance = if v.pass_distance.is_nan() {
            along
        } else {
            v.pass_distance.min(along)
        };
    }
    let obstacles: Vec<ObstacleOutcome> = request
        .obstacles
        .iter()
        .enumerate()
        .map(|(j, o)| ObstacleOutcome {
            obstacle: o.clone(),
            clearance: (0..trajectory.len())
                .map(|k| dist(trajectory.point(k), &o.center) - o.radius)
                .fold(f64::INFINITY, f64::min),
            modulated: obstacle_wrapped[cluster_of[j]],
            wrap_points: targets
                .iter()
                .filter(|t| t.source == TargetSource::Obstacle(cluster_of[j]))
                .map(|t| t.x.clone())
                .collect(),
        })
        .collect();
    for (j, o) in obstacles.iter().enumerate() {
        if o.clearance < 0.0 {
            warnings.push(format!(
                "obstacle {j}: the motion enters the safety boundary by {:.4} (no valid wrap found)",
                -o.clearance
            ));
        }
    }
    let end = trajectory.t.last().copied().unwrap_or(0.0);
    if path.end_time() > end {
        warnings.push(format!(
            "the rollout ({end:.3} s) ends before the last via point is passed at {:.3} s; use more samples",
            path.end_time()
        ));
    }
    let min_clearance = obstacles.iter().map(|o| o.clearance).reduce(f64::min);
    Ok(ModulatedMotion {
        trajectory,
        start_energy: v0,
        via,
        obstacles,
        min_clearance,
        beta_s: beta,
        warnings,
    })
}

/// The smallest ball enclosing balls `a` and `b`.
fn enclose(a: &Obstacle, b: &Obstacle) -> Obstacle {
    let d = dist(&a.center, &b.center);
    if d + b.radius <= a.radius {
        return a.clone();
    }
    if d + a.radius <= b.radius {
        return b.clone();
    }
    let radius = 0.5 * (d + a.radius + b.radius);
    let shift = (radius - a.radius) / d;
    Obstacle {
        center: a
            .center
            .iter()
            .zip(&b.center)
            .map(|(a, b)| a + shift * (b - a))
            .collect(),
        radius,
    }
}

/// Groups obstacles whose inflated boundaries overlap and replaces each group by a ball
/// enclosing it, unless that ball would swallow one of `keep_out` (start, goal, via points):
/// then the group stays separate. Returns the planning balls and, per obstacle, its ball.
fn merge_overlapping(
    obstacles: &[Obstacle],
    margin: f64,
    keep_out: &[Vec<f64>],
) -> (Vec<Obstacle>, Vec<usize>) {
    let mut balls: Vec<(Obstacle, Vec<usize>)> = obstacles
        .iter()
        .cloned()
        .enumerate()
        .map(|(i, o)| (o, vec![i]))
        .collect();
    'merge: loop {
        for a in 0..balls.len() {
            for b in a + 1..balls.len() {
                let (oa, ob) = (&balls[a].0, &balls[b].0);
                let gap =
                    dist(&oa.center, &ob.center) - (oa.radius + ob.radius) * (1.0 + 2.0 * margin);
                if gap >= 0.0 {
                    continue;
                }
                let merged = enclose(oa, ob);
                if keep_out
                    .iter()
                    .any(|p| dist(p, &merged.center) <= merged.radius * (1.0 + margin))
                {
                    continue;
                }
                let members: Vec<usize> = balls[a].1.iter().chain(&balls[b].1).copied().collect();
                balls.remove(b);
                balls[a] = (merged, members);
                continue 'merge;
            }
        }
        break;
    }
    let mut cluster_of = vec![0; obstacles.len()];
    for (k, (_, members)) in balls.iter().enumerate() {
        for &m in members {
            cluster_of[m] = k;
        }
    }
    (balls.into_iter().map(|(o, _)| o).collect(), cluster_of)
}

/// The first sample segment (ending at sample `k`) that touches a safety ball not yet given
/// up on, with the obstacle's index.
fn first_violation(
    trajectory: &Trajectory,
    obstacles: &[Obstacle],
    failed: &[bool],
) -> Option<(usize, usize)> {
    for k in 1..trajectory.len() {
        let a = trajectory.point(k - 1);
        let b = trajectory.point(k);
        for (j, o) in obstacles.iter().enumerate() {
            if !failed[j] && point_segment_distance(&o.center, a, b) < o.radius {
                return Some((k, j));
            }
        }
    }
    None
}

/// The targets to replace for obstacle `j` hit in piece `p` (which runs from target `p-1` to
/// target `p`): an existing wrap of `j` next to the piece (to be refined), or the empty
/// range `p..p` (insert a new wrap).
fn group_around(targets: &[Target], p: usize, j: usize) -> (usize, usize) {
    let is_j = |i: usize| {
        targets
            .get(i)
            .is_some_and(|t| t.source == TargetSource::Obstacle(j))
    };
    let seed = if is_j(p) {
        Some(p)
    } else if p > 0 && is_j(p - 1) {
        Some(p - 1)
    } else {
        None
    };
    match seed {
        None => (p, p),
        Some(s) => {
            let mut lo = s;
            while lo > 0 && is_j(lo - 1) {
                lo -= 1;
            }
            let mut hi = s + 1;
            while is_j(hi) {
                hi += 1;
            }
            (lo, hi)
        }
    }
}

/// The plane of the wrap: an orthonormal pair `(b1, b2)` with `b1` along the nominal path at
/// its deepest point inside the ball and `b2` from the centre toward that point, so that
/// angle `pi/2` is the side the nominal path deviates least to.
fn wrap_plane(trajectory: &Trajectory, o: &Obstacle) -> (Vec<f64>, Vec<f64>) {
    let dim = trajectory.dim;
    let n = trajectory.len();
    // The deepest point of the polyline.
    let mut best = (f64::INFINITY, 0usize, vec![0.0; dim]);
    for k in 1..n {
        let a = trajectory.point(k - 1);
        let b = trajectory.point(k);
        let ab: Vec<f64> = a.iter().zip(b).map(|(a, b)| b - a).collect();
        let l2 = dot(&ab, &ab);
        let s = if l2 > 0.0 {
            (a.iter()
                .zip(&o.center)
                .zip(&ab)
                .map(|((a, c), d)| (c - a) * d)
                .sum::<f64>()
                / l2)
                .clamp(0.0, 1.0)
        } else {
            0.0
        };
        let q: Vec<f64> = a.iter().zip(&ab).map(|(a, d)| a + s * d).collect();
        let d = dist(&q, &o.center);
        if d < best.0 {
            best = (d, k, q);
        }
    }
    let k = best.1;
    let v: Vec<f64> = trajectory
        .point(k)
        .iter()
        .zip(trajectory.point(k - 1))
        .map(|(b, a)| b - a)
        .collect();
    let vn = norm(&v);
    let b1: Vec<f64> = if vn > 0.0 {
        v.iter().map(|x| x / vn).collect()
    } else {
        let mut e = vec![0.0; dim];
        e[0] = 1.0;
        e
    };
    let off: Vec<f64> = best.2.iter().zip(&o.center).map(|(q, c)| q - c).collect();
    let mut b2: Vec<f64> = {
        let s = dot(&off, &b1);
        off.iter().zip(&b1).map(|(o, b)| o - s * b).collect()
    };
    if norm(&b2) < 1e-9 * o.radius {
        // The path runs through the centre: turn left (2-D) or toward the axis least aligned
        // with the path (3-D).
        b2 = if dim == 2 {
            vec![-b1[1], b1[0]]
        } else {
            let axis = (0..dim)
                .min_by(|&a, &b| b1[a].abs().total_cmp(&b1[b].abs()))
                .unwrap_or(0);
            let mut e = vec![0.0; dim];
            e[axis] = 1.0;
            let s = dot(&e, &b1);
            e.iter().zip(&b1).map(|(e, b)| e - s * b).collect()
        };
    }
    let n2 = norm(&b2);
    let b2 = b2.iter().map(|x| x / n2).collect();
    (b1, b2)
}

/// Roots of a periodic function sampled at `n` angles, refined by bisection.
fn angle_roots(f: &dyn Fn(f64) -> f64, n: usize) -> Vec<f64> {
    let tau = std::f64::consts::TAU;
    let values: Vec<f64> = (0..n).map(|i| f(tau * i as f64 / n as f64)).collect();
    let mut roots = Vec::new();
    for i in 0..n {
        let (a, b) = (tau * i as f64 / n as f64, tau * (i + 1) as f64 / n as f64);
        let (fa, fb) = (values[i], values[(i + 1) % n]);
        if !(fa.is_finite() && fb.is_finite()) {
            continue;
        }
        if fa == 0.0 {
            roots.push(a);
            continue;
        }
        if fa * fb < 0.0 {
            let (mut lo, mut hi, mut flo) = (a, b, fa);
            for _ in 0..60 {
                let mid = 0.5 * (lo + hi);
                let fm = f(mid);
                if fm == 0.0 {
                    lo = mid;
                    hi = mid;
                    break;
                }
                if (fm < 0.0) == (flo < 0.0) {
                    lo = mid;
                    flo = fm;
                } else {
                    hi = mid;
                }
            }
            roots.push(0.5 * (lo + hi));
        }
    }
    roots
}

/// Solves eq. (14) on the inflated boundary and returns the wrap's via points (entry tangent,
/// arc points, exit tangent), or `None` if no tangent points exist on the circle.
#[allow(clippy::too_many_arguments)]
fn plan_wrap(
    model: &dyn LatentMotion,
    trajectory: &Trajectory,
    o: &Obstacle,
    anchor_y: &[f64],
    next_y: &[f64],
    level: usize,
    options: &ObstacleOptions,
) -> Option<Vec<Vec<f64>>> {
    use std::f64::consts::{FRAC_PI_2, TAU};
    let dim = model.dim();
    let anchor_x = task(model, anchor_y);
    let next_x = task(model, next_y);
    // Inflate, but keep the anchor and the next target outside the inflated boundary.
    let margin = (options.margin * 2f64.powi(level as i32)).min(0.5);
    let room = |p: &[f64]| 0.5 * (dist(p, &o.center) - o.radius);
    let inflated = (o.radius * (1.0 + margin))
        .min(o.radius + room(&anchor_x))
        .min(o.radius + room(&next_x));
    if inflated <= o.radius {
        return None;
    }
    let (b1, b2) = wrap_plane(trajectory, o);
    let point = |theta: f64| -> Vec<f64> {
        let (s, c) = theta.sin_cos();
        (0..dim)
            .map(|i| o.center[i] + inflated * (c * b1[i] + s * b2[i]))
            .collect()
    };
    let eps = 1.0 - options.gamma;
    // eq. (14), generalised to the line toward `next_y` (exit) and from the anchor (entry).
    let tangency = |theta: f64, entry: bool| -> f64 {
        let x = point(theta);
        let y = latent(model, &x);
        let ahead: Vec<f64> = if entry {
            y.iter()
                .zip(anchor_y)
                .map(|(y, a)| y + eps * (y - a))
                .collect()
        } else {
            y.iter()
                .zip(next_y)
                .map(|(y, n)| y + eps * (n - y))
                .collect()
        };
        let xa = task(model, &ahead);
        let d: Vec<f64> = xa.iter().zip(&x).map(|(a, x)| a - x).collect();
        let nrm: Vec<f64> = x.iter().zip(&o.center).map(|(x, c)| x - c).collect();
        let dn = norm(&d);
        if dn == 0.0 {
            return 0.0;
        }
        dot(&d, &nrm) / (dn * inflated)
    };
    let samples = options.angle_samples;
    let entry = angle_roots(&|t| tangency(t, true), samples);
    let exit = angle_roots(&|t| tangency(t, false), samples);
    if entry.is_empty() || exit.is_empty() {
        return None;
    }
    let energy = |theta: f64| {
        let y = latent(model, &point(theta));
        0.5 * dot(&y, &y)
    };
    let anchor_energy = 0.5 * dot(anchor_y, anchor_y);
    // Angular distance from pi/2 to a root in direction `dir`, in (0, 2 pi].
    let along = |root: f64, dir: f64| -> f64 {
        let d = (dir * (root - FRAC_PI_2)).rem_euclid(TAU);
        if d == 0.0 { TAU } else { d }
    };
    let mut best: Option<(bool, f64, f64, f64)> = None; // (energy ok, total, q, p)
    for dir in [1.0, -1.0] {
        let q = entry
            .iter()
            .copied()
            .min_by(|a, b| along(*a, dir).total_cmp(&along(*b, dir)))?;
        let p = exit
            .iter()
            .copied()
            .min_by(|a, b| along(*a, -dir).total_cmp(&along(*b, -dir)))?;
        let total = along(q, dir) + along(p, -dir);
        if total >= TAU {
            continue;
        }
        let ok = energy(p) < anchor_energy && energy(q) < anchor_energy;
        let better = match best {
            None => true,
            Some((bok, btotal, _, _)) => (ok && !bok) || (ok == bok && total < btotal),
        };
        if better {
            best = Some((
                ok,
                total,
                FRAC_PI_2 + dir * along(q, dir),
                FRAC_PI_2 - dir * along(p, -dir),
            ));
        }
    }
    let (_, total, q, p) = best?;
    // Arc from q to p: consecutive chords on the inflated circle must stay outside the true
    // one (identity case: cos(step / 2) >= r / r'), with a safety factor.
    let chord_limit = 2.0 * (o.radius / inflated).acos() * 0.6;
    let step = (options.arc_step_rad / 2f64.powi(level as i32)).min(chord_limit);
    let pieces = (total / step).ceil().max(1.0) as usize;
    let dir = (p - q).signum();
    Some(
        (0..=pieces)
            .map(|i| point(q + dir * total * i as f64 / pieces as f64))
            .collect(),
    )
}

// ---------------------------------------------------------------------------------------
// `lasa reproduce`: the request and the JSON report the CLI prints.

/// What `lasa reproduce` asks for (2-D, mm).
#[derive(Debug, Clone, Default)]
pub struct ReproduceRequest {
    /// Starts; empty means the demonstrations' starts.
    pub starts: Vec<[f64; 2]>,
    pub via_points: Vec<[f64; 2]>,
    /// `(x, y, r)` circles.
    pub obstacles: Vec<[f64; 3]>,
    /// A new goal (mm); `None` keeps the demonstrations' goal. The motion, the default
    /// starts and the data region move with it.
    pub goal: Option<[f64; 2]>,
    pub options: ModulationOptions,
}

/// One trajectory of `lasa reproduce --json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TrajectoryReport {
    pub start: [f64; 2],
    pub points: Vec<[f64; 2]>,
    /// Per via point (in the order given): the smallest distance the motion passes it, mm.
    pub via_pass_mm: Vec<f64>,
    /// Indices of via points whose energy is not below the start's.
    pub via_unreachable: Vec<usize>,
    /// Smallest clearance to any safety circle over the samples, mm; null without obstacles.
    pub min_clearance_mm: Option<f64>,
    /// Per obstacle (in the order given): clearance, mm.
    pub obstacle_clearance_mm: Vec<f64>,
    /// Distance of the last sample to the goal, mm.
    pub final_error_mm: f64,
    /// Sampling period, s.
    pub dt_s: f64,
    pub warnings: Vec<String>,
}

/// `lasa reproduce --json`: `{"trajectories": [...]}`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ReproduceReport {
    pub trajectories: Vec<TrajectoryReport>,
}

/// `lasa reproduce` samples on until the motion is this close to the goal, mm ...
pub const REPRODUCE_FINISH_MM: f64 = 0.5;
/// ... or this many times the demonstrations' samples.
pub const REPRODUCE_FINISH_FACTOR: usize = 4;

/// Runs `lasa reproduce` on a 2-D model of `shape`: one modulated motion per start, starts
/// and via points checked against the shape's [`DataRegion`], sampled like its demos and on
/// until within [`REPRODUCE_FINISH_MM`] of the goal (unless `request.options.finish` says
/// otherwise).
pub fn reproduce(
    model: &dyn LatentMotion,
    shape: &LasaShape,
    request: &ReproduceRequest,
) -> Result<ReproduceReport, ModulationError> {
    if model.dim() != 2 {
        return Err(ModulationError::Dimension {
            what: "the LASA model".into(),
            expected: 2,
            got: model.dim(),
        });
    }
    // The demonstrations' goal (the mean of their last samples; the origin for LASA) and the
    // requested one: the model works relative to the goal, so it is shifted to the new one.
    let ends: Vec<[f64; 2]> = shape
        .demos
        .iter()
        .filter_map(|d| d.pos.last())
        .map(|p| [p.x, p.y])
        .collect();
    let n_ends = ends.len().max(1) as f64;
    let data_goal = [
        ends.iter().map(|p| p[0]).sum::<f64>() / n_ends,
        ends.iter().map(|p| p[1]).sum::<f64>() / n_ends,
    ];
    let goal = request.goal.unwrap_or(data_goal);
    let shifted = GoalShift::new(model, &goal)?;
    let model: &dyn LatentMotion = &shifted;
    let offset = [goal[0] - data_goal[0], goal[1] - data_goal[1]];
    let region = DataRegion::from_shape(shape).map(|r| DataRegion {
        min: vec![r.min[0] + offset[0], r.min[1] + offset[1]],
        max: vec![r.max[0] + offset[0], r.max[1] + offset[1]],
    });
    let starts: Vec<[f64; 2]> = if request.starts.is_empty() {
        shape
            .demos
            .iter()
            .filter_map(|d| d.pos.first())
            .map(|p| [p.x + offset[0], p.y + offset[1]])
            .collect()
    } else {
        request.starts.clone()
    };
    let vias: Vec<Vec<f64>> = request.via_points.iter().map(|p| p.to_vec()).collect();
    let obstacles: Vec<Obstacle> = request
        .obstacles
        .iter()
        .map(|o| Obstacle {
            center: vec![o[0], o[1]],
            radius: o[2],
        })
        .collect();
    let mut trajectories = Vec::with_capacity(starts.len());
    for start in &starts {
        let mut options = request.options;
        if options.finish.is_none() {
            options.finish = Some(FinishOptions::within(
                REPRODUCE_FINISH_MM,
                &options.rollout,
                REPRODUCE_FINISH_FACTOR,
            ));
        }
        let motion = modulate(
            model,
            &ModulationRequest {
                start,
                via_points: &vias,
                obstacles: &obstacles,
                region: region.as_ref(),
                options,
            },
        )?;
        trajectories.push(TrajectoryReport {
            start: *start,
            points: motion.trajectory.points_2d(),
            via_pass_mm: motion.via.iter().map(|v| v.pass_distance).collect(),
            via_unreachable: motion.unreachable(),
            min_clearance_mm: motion.min_clearance,
            obstacle_clearance_mm: motion.obstacles.iter().map(|o| o.clearance).collect(),
            final_error_mm: motion.trajectory.final_distance_to(&goal),
            dt_s: request.options.rollout.dt_s,
            warnings: motion.warnings,
        });
    }
    Ok(ReproduceReport { trajectories })
}

#[cfg(test)]
#[path = "modulation_tests.rs"]
mod tests;
