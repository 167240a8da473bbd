//! Via points (eq. 11-13): their settings and outcomes, their energies and order, and the
//! refinement of `beta` until every targeted via point is passed.

use serde::Serialize;

use super::latent_path::{Event, LatentPath, Target, TargetSource};
use super::{ModulationError, ModulationOptions, Trajectory, dist, dot, latent};
use crate::motion::LatentMotion;

/// When the reference switches to the next via point (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ViaSwitch {
    /// When `V(y) <= V_v` (the first reading, docs/method.md#via-points).
    Energy,
    /// At the point of the latent line closest to `G(x_v)` (default).
    Passing,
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
    /// Approach each via point through its shaping references (`shaping_points` of the
    /// latent path; default); `false` is the single straight latent line of eq. (13).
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

/// Each refinement multiplies `beta` by this (see [`ViaOptions::max_refinements`]).
const BETA_REFINEMENT: f64 = 0.1;
/// The largest `alpha beta` of eq. (12): the reference never lies closer to the goal than
/// half the via point's latent radius.
const MAX_ALPHA_BETA: f64 = 0.5;

/// Eq. (11) for each via point: its energy `V_v` and whether it lies below the start's
/// energy `v0` (reachable; an unreachable one is listed in `warnings`). Returns the outcomes
/// in the order given, to be completed after the rollout, and the reachable via points as
/// targets, highest energy first.
pub(super) fn targets_by_energy(
    model: &dyn LatentMotion,
    via_points: &[Vec<f64>],
    v0: f64,
    switch: ViaSwitch,
    warnings: &mut Vec<String>,
) -> Result<(Vec<ViaOutcome>, Vec<Target>), ModulationError> {
    let mut via: Vec<ViaOutcome> = Vec::with_capacity(via_points.len());
    let mut user_targets = Vec::new();
    for (i, xv) in via_points.iter().enumerate() {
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
                    switch,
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
    Ok((via, user_targets.into_iter().map(|(_, t)| t).collect()))
}

/// The latent path from `y0` through `targets` and its samples, with `beta` (s, eq. 12)
/// multiplied by [`BETA_REFINEMENT`] (at most [`ViaOptions::max_refinements`] times) until
/// every targeted via point the path reaches is passed within [`ViaOptions::pass_tolerance`].
/// `beta` keeps the value finally used.
pub(super) fn path_passing_targets(
    model: &dyn LatentMotion,
    y0: &[f64],
    targets: &[Target],
    beta: &mut f64,
    options: &ModulationOptions,
) -> (LatentPath, Trajectory) {
    let alpha = model.alpha();
    let alpha_beta = |beta: f64| (alpha * beta).min(MAX_ALPHA_BETA);
    let mut path = LatentPath::build(model, y0, targets, alpha_beta(*beta), options.via.shaping);
    let mut trajectory = path.sample(model, &options.rollout);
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
        *beta *= BETA_REFINEMENT;
        path = LatentPath::build(model, y0, targets, alpha_beta(*beta), options.via.shaping);
        trajectory = path.sample(model, &options.rollout);
    }
    (path, trajectory)
}

/// Completes the outcomes of [`targets_by_energy`] from the final path and its samples: when
/// the reference switched past each via point and how close the motion passed it; a via
/// point whose energy fell below before it was reached is listed in `warnings`.
pub(super) fn record_passes(
    via: &mut [ViaOutcome],
    targets: &[Target],
    events: &[Event],
    trajectory: &Trajectory,
    warnings: &mut Vec<String>,
) {
    for (target, event) in targets.iter().zip(events) {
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
    for v in via.iter_mut() {
        let along = trajectory.distance_to(&v.point);
        v.pass_distance = if v.pass_distance.is_nan() {
            along
        } else {
            v.pass_distance.min(along)
        };
    }
}
