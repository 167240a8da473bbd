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
//!   (`latent_path::shaping_points`), each tracked by eq. (13) with `Passing` switching: the motion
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
//!
//! # Layout
//!
//! - `request`: what is asked ([`ModulationRequest`], [`ModulationOptions`], the
//!   [`DataRegion`]) and its checks;
//! - `rollout`: the nominal motion of eq. (5), the [`Trajectory`] samples, [`GoalShift`];
//! - `latent_path`: the chain of eq. (13) pieces and its closed-form evaluation;
//! - `via_points`: energies and order (eq. 11), the refinement of `beta`, [`ViaOutcome`];
//! - `obstacles`: the wraps of eq. (14) and Algorithm 1, [`ObstacleOutcome`];
//! - `reproduction`: `lasa reproduce` ([`reproduce`]);
//! - here: the error type, slice helpers and [`modulate`], which chains those steps.

mod latent_path;
mod obstacles;
mod reproduction;
mod request;
mod rollout;
mod via_points;

pub use latent_path::SHAPING_POINTS;
pub use obstacles::{Obstacle, ObstacleOptions, ObstacleOutcome};
pub use reproduction::{
    REPRODUCE_FINISH_FACTOR, REPRODUCE_FINISH_MM, ReproduceReport, ReproduceRequest,
    TrajectoryReport, reproduce,
};
pub use request::{DataRegion, ModulationOptions, ModulationRequest, RegionPolicy};
pub use rollout::{FinishOptions, GoalShift, RolloutOptions, Trajectory, rollout, rollout_into};
pub use via_points::{ViaOptions, ViaOutcome, ViaSwitch};

#[cfg(test)]
use latent_path::{LatentPath, Target, TargetSource};

use super::LatentMotion;
use crate::metrics::dist;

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
// Small vector helpers on slices (the distance is `crate::metrics::dist`, imported above).

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}
fn norm(a: &[f64]) -> f64 {
    dot(a, a).sqrt()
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
    let options = &request.options;
    // The goal is wherever the model maps the latent origin (the origin unless the motion
    // is a [`GoalShift`]).
    let goal = task(model, &vec![0.0; model.dim()]);
    let mut warnings = request::check_request(model, request, &goal)?;
    let y0 = latent(model, request.start);
    if y0.iter().any(|v| !v.is_finite()) {
        return Err(ModulationError::LatentNotFinite {
            what: "start".into(),
            point: request.start.to_vec(),
        });
    }
    let v0 = 0.5 * dot(&y0, &y0);
    let (mut via, mut targets) = via_points::targets_by_energy(
        model,
        request.via_points,
        v0,
        options.via.switch,
        &mut warnings,
    )?;

    // Plan: pass the via points, then wrap the first obstacle entered and plan again.
    let mut keep_out: Vec<Vec<f64>> = vec![request.start.to_vec(), goal.clone()];
    keep_out.extend(request.via_points.iter().cloned());
    let mut wraps = obstacles::Wraps::new(request.obstacles, &options.obstacle, &keep_out);
    let mut beta = options.via.beta_s;
    let (path, mut trajectory) = loop {
        let (path, trajectory) =
            via_points::path_passing_targets(model, &y0, &targets, &mut beta, options);
        if !wraps.wrap_first_entry(model, &path, &trajectory, &y0, &mut targets) {
            break (path, trajectory);
        }
    };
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
    via_points::record_passes(&mut via, &targets, &path.events, &trajectory, &mut warnings);
    let obstacles = wraps.outcomes(request.obstacles, &trajectory, &targets, &mut warnings);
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

#[cfg(test)]
mod tests;
