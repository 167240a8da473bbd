//! A modulation request (start, via points, obstacles, the data region, the options) and
//! its checks before any planning, each naming the offending input.

use serde::Serialize;

use super::{
    FinishOptions, ModulationError, Obstacle, ObstacleOptions, RolloutOptions, ViaOptions,
    check_point, dist, positive,
};
use crate::lasa::LasaShape;
use crate::motion::LatentMotion;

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
    /// Go on and list the point in [`ModulatedMotion::warnings`](super::ModulatedMotion::warnings).
    Warn,
}

/// All settings of [`modulate`](super::modulate).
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
    pub(super) fn validate(&self) -> Result<(), ModulationError> {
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

/// Checks `request` before any planning: the options, every point's dimension and
/// finiteness, the obstacles' radii, the data region (an error or a warning, per
/// [`RegionPolicy`]) and that no safety ball holds the start, the `goal` or a via point.
/// Returns the region warnings.
pub(super) fn check_request(
    model: &dyn LatentMotion,
    request: &ModulationRequest<'_>,
    goal: &[f64],
) -> Result<Vec<String>, ModulationError> {
    request.options.validate()?;
    check_points(model.dim(), request)?;
    let warnings = check_region(request)?;
    check_clear_of_obstacles(request, goal)?;
    Ok(warnings)
}

/// Dimensions and finiteness of the start, the via points and the obstacles' centres, and
/// the obstacles' radii (obstacles need a 2-D or 3-D model).
fn check_points(dim: usize, request: &ModulationRequest<'_>) -> Result<(), ModulationError> {
    check_point("start", request.start, dim)?;
    for (i, v) in request.via_points.iter().enumerate() {
        check_point(&format!("via point {i}"), v, dim)?;
    }
    if !request.obstacles.is_empty() && dim != 2 && dim != 3 {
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
    Ok(())
}

/// The start and via points against the request's [`DataRegion`]: per
/// [`ModulationOptions::region_policy`] an error, or a warning returned.
fn check_region(request: &ModulationRequest<'_>) -> Result<Vec<String>, ModulationError> {
    let mut warnings = Vec::new();
    let Some(region) = request.region else {
        return Ok(warnings);
    };
    let mut check = |what: String, p: &[f64]| -> Result<(), ModulationError> {
        if region.contains(p) {
            return Ok(());
        }
        match request.options.region_policy {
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
    Ok(warnings)
}

/// No safety ball may hold the start, the goal or a via point.
fn check_clear_of_obstacles(
    request: &ModulationRequest<'_>,
    goal: &[f64],
) -> Result<(), ModulationError> {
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
        inside("the goal".into(), goal)?;
        for (i, v) in request.via_points.iter().enumerate() {
            inside(format!("via point {i}"), v)?;
        }
    }
    Ok(())
}
