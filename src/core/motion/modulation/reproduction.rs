//! `lasa reproduce`: the request, one modulated motion per start on a LASA shape's model,
//! and the JSON report the CLI prints.

use serde::Serialize;

use super::{
    DataRegion, FinishOptions, GoalShift, ModulationError, ModulationOptions, ModulationRequest,
    Obstacle, RolloutOptions, modulate,
};
use crate::lasa::LasaShape;
use crate::motion::LatentMotion;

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

impl FinishOptions {
    /// How `lasa reproduce` and the figures finish a rollout sampled like `rollout`: within
    /// [`REPRODUCE_FINISH_MM`] of the goal, at most [`REPRODUCE_FINISH_FACTOR`] x its samples.
    pub fn for_reproduction(rollout: &RolloutOptions) -> Self {
        Self::within(REPRODUCE_FINISH_MM, rollout, REPRODUCE_FINISH_FACTOR)
    }
}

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
            options.finish = Some(FinishOptions::for_reproduction(&options.rollout));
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
