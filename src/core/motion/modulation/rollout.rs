//! The nominal motion of eq. (5) sampled in time, the trajectory type every modulation
//! returns, rollouts that sample on until the goal, and the goal shift that moves a motion's
//! goal without retraining.

use super::{MAX_DIM, ModulationError, check_point, dist, norm, point_segment_distance, positive};
use crate::lasa::LasaShape;
use crate::motion::LatentMotion;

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

    pub(super) fn validate(&self) -> Result<(), ModulationError> {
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
    if dim == 0 || dim > MAX_DIM || !x_out.len().is_multiple_of(dim) {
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
