//! The frozen LASA benchmark protocol, `lasa-protocol v1`: one split, every metric in each
//! convention the field uses, a start grid for spurious attractors, and the units.
//!
//! Everything a number depends on is a constant here, and [`ProtocolSpec`] (written into
//! every `lasa bench --protocol v1 --json`) repeats it, so results carrying the same
//! [`PROTOCOL_NAME`] and [`PROTOCOL_VERSION`] are comparable across releases. Changing any
//! constant or definition means a new version; v1 stays as it is.
//!
//! - **Split.** A method is trained on demonstrations 1-4 of a shape ([`TRAIN_DEMOS`],
//!   1-based) and scored on them and, separately, on the held-out demonstrations 5-7
//!   ([`TEST_DEMOS`]): the split of LPV-DS's evaluation (Figueroa and Billard, CoRL 2018;
//!   `evaluation-scripts/evaluate_LPVDS.m` of nbfigueroa/ds-opt trains on `l=1:4` and
//!   tests on `l=5:7`). One training per shape keeps a 30-shape run affordable (leave-one-
//!   out would train 7 models per shape).
//! - **Reproductions.** Each scored demonstration is reproduced from its own first sample at
//!   its own sample times (1000 samples); a time-indexed method (KMP) maps the demo's
//!   duration onto its phase, a dynamical system ignores it.
//! - **Metrics per demonstration**, then the mean over the split's demonstrations:
//!   [`SplitScores`] documents each one and its convention.
//! - **Start grid.** `GRID_N x GRID_N` starts over the bounding box of all 7 demonstrations,
//!   enlarged by [`GRID_MARGIN`] of its extent on each side, each rolled out for
//!   [`ROLLOUT_CAP_FACTOR`] x the mean duration `T` of the training demonstrations, sampled
//!   at [`ROLLOUT_SAMPLES`] uniform times from 0 (a time-indexed method runs its motion over
//!   `T`, as demonstrated, and holds its last point after). A rollout ending within [`GOAL_TOL_MM`] of the
//!   goal converged; one ending farther away at a speed (over the last sample interval) of
//!   at most [`STALL_SPEED_MM_S`] is a spurious attractor; the rest are still moving at the
//!   cap ([`crate::metrics::classify_endings`]).
//! - **Units.** LASA's `.mat` files carry no unit field; positions are read as mm (velocities
//!   mm/s, areas mm^2, times s), the reading of the dataset's MATLAB tools (for example
//!   the 1 mm goal ball of the LASA evaluation code) and of this repository. Shapes span
//!   about 50 mm in 1.6-5 s, as handwriting on a tablet does.

use serde::Serialize;

use crate::lasa::{LasaDemo, LasaShape};
use crate::metrics::{self, EndingCounts, MetricError};

/// The protocol's name, as written into the JSON.
pub const PROTOCOL_NAME: &str = "lasa-protocol";
/// The protocol's version. v1 is frozen.
pub const PROTOCOL_VERSION: u32 = 1;
/// Demonstrations a method is trained on, 0-based (LASA's demos 1-4).
pub const TRAIN_DEMOS: [usize; 4] = [0, 1, 2, 3];
/// Held-out demonstrations, 0-based (LASA's demos 5-7).
pub const TEST_DEMOS: [usize; 3] = [4, 5, 6];
/// Starts per axis of the start grid.
pub const GRID_N: usize = 16;
/// Enlargement of the demonstrations' bounding box on each side, share of its extent.
pub const GRID_MARGIN: f64 = 0.1;
/// Grid rollouts last this many mean demonstration durations.
pub const ROLLOUT_CAP_FACTOR: f64 = 5.0;
/// Samples of a grid rollout, uniformly from 0 to the cap.
pub const ROLLOUT_SAMPLES: usize = 501;
/// A rollout ending this close to the goal converged, mm.
pub const GOAL_TOL_MM: f64 = 1.0;
/// A rollout ending farther than [`GOAL_TOL_MM`] at most this fast is stuck, mm/s (every
/// LASA demonstration peaks above 13 mm/s).
pub const STALL_SPEED_MM_S: f64 = 1.0;

/// An error of the protocol: a shape it cannot split, a metric's input or the method.
#[derive(Debug, thiserror::Error)]
pub enum ProtocolError {
    #[error(
        "{path}: {PROTOCOL_NAME} v{PROTOCOL_VERSION} needs 7 demonstrations (trains on 1-4, tests on 5-7), the file has {found}"
    )]
    TooFewDemos { path: String, found: usize },
    #[error("{shape}: {source}")]
    Metric {
        shape: String,
        #[source]
        source: MetricError,
    },
    #[error("{shape}: {reason}")]
    Method { shape: String, reason: String },
}

/// Everything the numbers depend on, as written into the JSON.
#[derive(Debug, Clone, Serialize)]
pub struct ProtocolSpec {
    pub name: &'static str,
    pub version: u32,
    /// 1-based, as LASA numbers them.
    pub train_demos: Vec<usize>,
    pub test_demos: Vec<usize>,
    pub units: Units,
    pub grid_n: usize,
    pub grid_margin: f64,
    pub rollout_cap_factor: f64,
    pub rollout_samples: usize,
    pub goal_tol_mm: f64,
    pub stall_speed_mm_s: f64,
}

/// The units of every number.
#[derive(Debug, Clone, Serialize)]
pub struct Units {
    pub position: &'static str,
    pub velocity: &'static str,
    pub area: &'static str,
    pub time: &'static str,
}

/// The protocol's constants.
pub fn spec() -> ProtocolSpec {
    let one_based = |d: &[usize]| d.iter().map(|i| i + 1).collect();
    ProtocolSpec {
        name: PROTOCOL_NAME,
        version: PROTOCOL_VERSION,
        train_demos: one_based(&TRAIN_DEMOS),
        test_demos: one_based(&TEST_DEMOS),
        units: Units {
            position: "mm",
            velocity: "mm/s",
            area: "mm^2",
            time: "s",
        },
        grid_n: GRID_N,
        grid_margin: GRID_MARGIN,
        rollout_cap_factor: ROLLOUT_CAP_FACTOR,
        rollout_samples: ROLLOUT_SAMPLES,
        goal_tol_mm: GOAL_TOL_MM,
        stall_speed_mm_s: STALL_SPEED_MM_S,
    }
}

/// The demonstrations a method is trained on under the protocol (demos 1-4).
pub fn training_shape(shape: &LasaShape) -> Result<LasaShape, ProtocolError> {
    check_demos(shape)?;
    Ok(shape
        .with_demos(&TRAIN_DEMOS)
        .expect("checked: the shape has 7 demonstrations"))
}

fn check_demos(shape: &LasaShape) -> Result<(), ProtocolError> {
    let needed = TRAIN_DEMOS.len() + TEST_DEMOS.len();
    if shape.demos.len() < needed {
        return Err(ProtocolError::TooFewDemos {
            path: shape.path.display().to_string(),
            found: shape.demos.len(),
        });
    }
    Ok(())
}

/// The metrics of one split, each the mean over its demonstrations.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct SplitScores {
    /// DTW as a sum: the minimal summed Euclidean distance over warping paths
    /// ([`metrics::dtw_sum`]); the `DTWD` of public LASA evaluation code (a MATLAB
    /// `Compute_DTWD` returns the accumulated cost unnormalised), mm.
    pub dtw_sum_mm: f64,
    /// DTW per point: the sum divided by the demonstration's number of samples (1000); the
    /// `dtw_mm` of plain `lasa bench`, mm.
    pub dtw_per_point_mm: f64,
    /// DTW normalised by the warping path: the sum divided by the number of matched pairs
    /// on the minimal path ([`metrics::DtwAlignment::per_pair`]), the mean matched
    /// distance, mm.
    pub dtw_per_pair_mm: f64,
    /// Swept error area between time-aligned samples ([`metrics::swept_error_area`],
    /// Khansari-Zadeh and Billard's SEA, summed, not per sample), mm^2.
    pub sea_mm2: f64,
    /// Time-indexed position RMSE: `sqrt(1/N sum_k |x_rep(t_k) - x_demo(t_k)|^2)`, mm.
    pub position_rmse_mm: f64,
    /// Velocity RMSE on demonstration states: the method's vector field evaluated at the
    /// demonstration's recorded positions against its recorded velocities,
    /// `sqrt(1/N sum_k |f(x_k) - v_k|^2)` (the "prediction RMSE" of LPV-DS's evaluation,
    /// here as the root of the mean squared Euclidean error), mm/s. `None` for a
    /// time-indexed method, which has no vector field.
    pub field_velocity_rmse_mm_s: Option<f64>,
    /// Velocity RMSE along the reproduction: its finite-difference velocity at the demo's
    /// times against the recorded velocities (the `vel_rmse_mm_s` of plain `lasa bench`),
    /// mm/s.
    pub rollout_velocity_rmse_mm_s: f64,
    /// Discrete Fréchet distance between reproduction and demonstration
    /// ([`metrics::discrete_frechet`]), mm.
    pub frechet_mm: f64,
    /// Distance of the reproduction's last sample (at the demo's duration) to the goal, mm.
    pub final_error_mm: f64,
}

impl SplitScores {
    /// Field-wise mean; an optional field is the mean of the values present (`None` if
    /// none is).
    pub fn mean(all: &[SplitScores]) -> SplitScores {
        let n = all.len().max(1) as f64;
        let sum = |f: fn(&SplitScores) -> f64| all.iter().map(f).sum::<f64>() / n;
        let present: Vec<f64> = all
            .iter()
            .filter_map(|s| s.field_velocity_rmse_mm_s)
            .collect();
        SplitScores {
            dtw_sum_mm: sum(|s| s.dtw_sum_mm),
            dtw_per_point_mm: sum(|s| s.dtw_per_point_mm),
            dtw_per_pair_mm: sum(|s| s.dtw_per_pair_mm),
            sea_mm2: sum(|s| s.sea_mm2),
            position_rmse_mm: sum(|s| s.position_rmse_mm),
            field_velocity_rmse_mm_s: (!present.is_empty())
                .then(|| present.iter().sum::<f64>() / present.len() as f64),
            rollout_velocity_rmse_mm_s: sum(|s| s.rollout_velocity_rmse_mm_s),
            frechet_mm: sum(|s| s.frechet_mm),
            final_error_mm: sum(|s| s.final_error_mm),
        }
    }
}

/// The protocol's scores of one method on one shape.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ProtocolScores {
    /// On the training demonstrations 1-4.
    pub train: SplitScores,
    /// On the held-out demonstrations 5-7.
    pub test: SplitScores,
    /// How the start-grid rollouts end.
    pub start_grid: EndingCounts,
}

/// The mean of [`ProtocolScores`] over shapes (grid counts as mean counts per shape).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ProtocolMean {
    pub train: SplitScores,
    pub test: SplitScores,
    pub start_grid: EndingMeans,
}

/// Mean counts per shape of [`EndingCounts`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct EndingMeans {
    pub starts: f64,
    pub converged: f64,
    pub spurious: f64,
    pub moving: f64,
}

impl ProtocolMean {
    /// The mean over `all` (one entry per shape).
    pub fn of(all: &[ProtocolScores]) -> ProtocolMean {
        let n = all.len().max(1) as f64;
        let count = |f: fn(&EndingCounts) -> usize| {
            all.iter().map(|s| f(&s.start_grid)).sum::<usize>() as f64 / n
        };
        ProtocolMean {
            train: SplitScores::mean(&all.iter().map(|s| s.train).collect::<Vec<_>>()),
            test: SplitScores::mean(&all.iter().map(|s| s.test).collect::<Vec<_>>()),
            start_grid: EndingMeans {
                starts: count(|c| c.starts),
                converged: count(|c| c.converged),
                spurious: count(|c| c.spurious),
                moving: count(|c| c.moving),
            },
        }
    }
}

/// `rollout(start, times, duration, out)` of [`Method`].
pub type Rollout<'a> = Box<dyn FnMut(&[f64], &[f64], f64, &mut [f64]) -> Result<(), String> + 'a>;
/// `field(x, v)` of [`Method`].
pub type Field<'a> = Box<dyn Fn(&[f64], &mut [f64]) + 'a>;

/// A motion generator under test. `rollout(start, times, duration, out)` writes the motion
/// from `start` at `times` (s from 0) into `out` (`times.len() x dim`); `duration` is the
/// motion's nominal duration (the scored demo's, or for the grid the training demos' mean),
/// which only a time-indexed method uses. `field(x, v)`, if the method has one, writes its
/// velocity at `x`.
pub struct Method<'a> {
    pub rollout: Rollout<'a>,
    pub field: Option<Field<'a>>,
}

/// Scores `method` (trained on [`training_shape`]) on `shape` under the protocol.
pub fn score(shape: &LasaShape, mut method: Method<'_>) -> Result<ProtocolScores, ProtocolError> {
    check_demos(shape)?;
    let metric = |source: MetricError| ProtocolError::Metric {
        shape: shape.name.clone(),
        source,
    };
    let failed = |reason: String| ProtocolError::Method {
        shape: shape.name.clone(),
        reason,
    };
    let dim = 2;
    let goal = mean_goal(&shape.demos);
    let mut split = |indices: &[usize]| -> Result<SplitScores, ProtocolError> {
        let mut all = Vec::with_capacity(indices.len());
        for &i in indices {
            all.push(
                score_demo(&shape.demos[i], &goal, &mut method).map_err(|e| match e {
                    DemoError::Metric(m) => metric(m),
                    DemoError::Method(r) => failed(format!("demo {}: {r}", i + 1)),
                })?,
            );
        }
        Ok(SplitScores::mean(&all))
    };
    let train = split(&TRAIN_DEMOS)?;
    let test = split(&TEST_DEMOS)?;

    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in shape.all_positions() {
        for a in 0..dim {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    let mean_duration = TRAIN_DEMOS
        .iter()
        .map(|&i| shape.demos[i].duration_s())
        .sum::<f64>()
        / TRAIN_DEMOS.len() as f64;
    let cap = ROLLOUT_CAP_FACTOR * mean_duration;
    let times: Vec<f64> = (0..ROLLOUT_SAMPLES)
        .map(|k| cap * k as f64 / (ROLLOUT_SAMPLES - 1) as f64)
        .collect();
    let last_interval = times[ROLLOUT_SAMPLES - 1] - times[ROLLOUT_SAMPLES - 2];
    let starts = metrics::grid_starts(&lo, &hi, GRID_N, GRID_MARGIN);
    let mut finals = Vec::with_capacity(starts.len());
    let mut speeds = Vec::with_capacity(starts.len() / dim);
    let mut out = vec![0.0; ROLLOUT_SAMPLES * dim];
    for start in starts.chunks_exact(dim) {
        (method.rollout)(start, &times, mean_duration, &mut out)
            .map_err(|r| failed(format!("grid start ({}, {}): {r}", start[0], start[1])))?;
        let last = &out[(ROLLOUT_SAMPLES - 1) * dim..];
        let before = &out[(ROLLOUT_SAMPLES - 2) * dim..(ROLLOUT_SAMPLES - 1) * dim];
        finals.extend_from_slice(last);
        speeds.push(metrics::final_distance(last, before).map_err(metric)? / last_interval);
    }
    let start_grid =
        metrics::classify_endings(&finals, &speeds, &goal, GOAL_TOL_MM, STALL_SPEED_MM_S)
            .map_err(metric)?;
    Ok(ProtocolScores {
        train,
        test,
        start_grid,
    })
}

/// The goal: the mean of the demonstrations' last samples (the origin for LASA).
fn mean_goal(demos: &[LasaDemo]) -> Vec<f64> {
    let mut goal = vec![0.0; 2];
    for d in demos {
        let last = d.pos[d.len() - 1];
        goal[0] += last.x / demos.len() as f64;
        goal[1] += last.y / demos.len() as f64;
    }
    goal
}

enum DemoError {
    Metric(MetricError),
    Method(String),
}

impl From<MetricError> for DemoError {
    fn from(e: MetricError) -> Self {
        DemoError::Metric(e)
    }
}

fn score_demo(
    demo: &LasaDemo,
    goal: &[f64],
    method: &mut Method<'_>,
) -> Result<SplitScores, DemoError> {
    let dim = 2;
    let n = demo.len();
    let pos = demo.pos_row_major();
    let vel = demo.vel_row_major();
    let mut rep = vec![0.0; n * dim];
    (method.rollout)(&pos[..dim], &demo.t, demo.duration_s(), &mut rep)
        .map_err(DemoError::Method)?;
    let dt = (demo.t[n - 1] - demo.t[0]) / (n - 1) as f64;
    let alignment = metrics::dtw_alignment(&pos, &rep, dim)?;
    let field_velocity_rmse_mm_s = match &method.field {
        Some(field) => {
            let mut predicted = vec![0.0; n * dim];
            for (x, v) in pos.chunks_exact(dim).zip(predicted.chunks_exact_mut(dim)) {
                field(x, v);
            }
            Some(metrics::rmse(&vel, &predicted, dim)?)
        }
        None => None,
    };
    Ok(SplitScores {
        dtw_sum_mm: alignment.sum,
        dtw_per_point_mm: alignment.sum / n as f64,
        dtw_per_pair_mm: alignment.per_pair(),
        sea_mm2: metrics::swept_error_area(&pos, &rep, dim)?,
        position_rmse_mm: metrics::rmse(&pos, &rep, dim)?,
        field_velocity_rmse_mm_s,
        rollout_velocity_rmse_mm_s: metrics::rmse(
            &vel,
            &metrics::finite_difference_velocity(&rep, dim, dt)?,
            dim,
        )?,
        frechet_mm: metrics::discrete_frechet(&pos, &rep, dim)?,
        final_error_mm: metrics::final_distance(&rep, goal)?,
    })
}

/// A dynamical system under the protocol: its motion from a start at given times
/// (`generate(start, times, out)`) and its vector field (`field(x, v)`, mm/s).
fn score_dynamical_system(
    shape: &LasaShape,
    generate: impl Fn(&[f64], &[f64], &mut [f64]),
    field: impl Fn(&[f64], &mut [f64]),
) -> Result<ProtocolScores, ProtocolError> {
    score(
        shape,
        Method {
            rollout: Box::new(|start, times, _, out| {
                generate(start, times, out);
                Ok(())
            }),
            field: Some(Box::new(field)),
        },
    )
}

/// A trained flow model (sdsef) under the protocol: rollouts by
/// [`MotionModel::generate`], the field by [`MotionModel::velocity`].
///
/// [`MotionModel::generate`]: crate::motion::model::MotionModel::generate
/// [`MotionModel::velocity`]: crate::motion::model::MotionModel::velocity
pub fn score_flow(
    model: &crate::motion::model::MotionModel,
    shape: &LasaShape,
) -> Result<ProtocolScores, ProtocolError> {
    score_dynamical_system(
        shape,
        |start, times, out| model.generate(start, times, out),
        |x, v| model.velocity(x, v),
    )
}

/// The public SDS-EF rebuilt ([`crate::motion::reference_ef`]) under the protocol: rollouts
/// by its explicit Euler ([`ReferenceEf::generate`]), the field by
/// [`ReferenceEf::velocity_mm_s`] on the same clock.
///
/// [`ReferenceEf::generate`]: crate::motion::reference_ef::ReferenceEf::generate
/// [`ReferenceEf::velocity_mm_s`]: crate::motion::reference_ef::ReferenceEf::velocity_mm_s
pub fn score_reference(
    model: &crate::motion::reference_ef::ReferenceEf,
    shape: &LasaShape,
) -> Result<ProtocolScores, ProtocolError> {
    score_dynamical_system(
        shape,
        |start, times, out| model.generate(start, times, out),
        |x, v| model.velocity_mm_s(x, v),
    )
}

/// KMP under the protocol: the start is a via point at phase 0 and the nominal duration is
/// mapped onto KMP's phase, held at its end after; KMP is time-indexed and has no vector
/// field.
pub fn score_kmp(
    model: &crate::motion::kmp::DemoKmp,
    shape: &LasaShape,
) -> Result<ProtocolScores, ProtocolError> {
    score(
        shape,
        Method {
            rollout: Box::new(|start, times, duration, out| {
                let kmp = model
                    .adapted(&[(0.0, start.to_vec())])
                    .map_err(|e| e.to_string())?;
                let phase: Vec<f64> = times
                    .iter()
                    .map(|t| model.duration_s * (t / duration).clamp(0.0, 1.0))
                    .collect();
                model
                    .predict_into(&kmp, &phase, out)
                    .map_err(|e| e.to_string())
            }),
            field: None,
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector2;

    /// A synthetic 7-demo shape: straight lines from `starts` to the origin at a
    /// minimum-jerk pace, 200 samples over 2 s, velocities exact.
    fn line_shape(starts: &[[f64; 2]]) -> LasaShape {
        let n = 200;
        let duration = 2.0;
        let demos = starts
            .iter()
            .map(|s| {
                let s = Vector2::new(s[0], s[1]);
                let t: Vec<f64> = (0..n)
                    .map(|k| duration * k as f64 / (n - 1) as f64)
                    .collect();
                let phase = |t: f64| {
                    let u = t / duration;
                    (10.0 * u.powi(3) - 15.0 * u.powi(4) + 6.0 * u.powi(5), {
                        (30.0 * u.powi(2) - 60.0 * u.powi(3) + 30.0 * u.powi(4)) / duration
                    })
                };
                LasaDemo {
                    pos: t.iter().map(|&t| s * (1.0 - phase(t).0)).collect(),
                    vel: t.iter().map(|&t| -s * phase(t).1).collect(),
                    acc: vec![Vector2::zeros(); n],
                    dt: duration / (n - 1) as f64,
                    t,
                }
            })
            .collect();
        LasaShape {
            name: "lines".into(),
            path: "lines.mat".into(),
            demos,
        }
    }

    fn seven_starts() -> Vec<[f64; 2]> {
        (0..7)
            .map(|i| [-40.0 + 3.0 * i as f64, 20.0 - 2.0 * i as f64])
            .collect()
    }

    /// A method that replays the demonstration exactly (a lookup of the demo by its start)
    /// scores 0 on every distance, and its field (the recorded velocities) 0 velocity error.
    #[test]
    fn replaying_the_demonstrations_scores_zero() {
        let shape = line_shape(&seven_starts());
        let lookup = |start: &[f64]| {
            shape
                .demos
                .iter()
                .find(|d| d.pos[0].x == start[0] && d.pos[0].y == start[1])
        };
        let scores = score(
            &shape,
            Method {
                rollout: Box::new(|start, times, _, out| {
                    match lookup(start) {
                        Some(d) if times.len() == d.len() => {
                            out.copy_from_slice(&d.pos_row_major())
                        }
                        // Grid starts: straight to the goal, arriving at rest.
                        _ => {
                            for (k, &t) in times.iter().enumerate() {
                                let f = (-(t * 4.0)).exp();
                                out[2 * k] = start[0] * f;
                                out[2 * k + 1] = start[1] * f;
                            }
                        }
                    }
                    Ok(())
                }),
                field: None,
            },
        )
        .unwrap();
        for split in [scores.train, scores.test] {
            assert_eq!(split.dtw_sum_mm, 0.0);
            assert_eq!(split.frechet_mm, 0.0);
            assert_eq!(split.sea_mm2, 0.0);
            assert_eq!(split.position_rmse_mm, 0.0);
            assert_eq!(split.final_error_mm, 0.0);
            assert_eq!(split.field_velocity_rmse_mm_s, None);
        }
        assert_eq!(scores.start_grid.converged, GRID_N * GRID_N);
    }

    /// The linear system `xd = -k x` (closed form): its field matches the demos' velocity
    /// where they agree with it; a second attractor at (10, 10) for starts right of x = 0
    /// is counted as spurious on exactly those grid starts; a slow drift as still moving.
    #[test]
    fn a_second_attractor_is_counted_on_exactly_its_basin() {
        let shape = line_shape(&seven_starts());
        let k = 3.0;
        let attractor = [10.0, 10.0];
        let scores = score(
            &shape,
            Method {
                rollout: Box::new(|start, times, _, out| {
                    let target = if start[0] > 0.0 {
                        attractor
                    } else {
                        [0.0, 0.0]
                    };
                    for (i, &t) in times.iter().enumerate() {
                        let f = (-k * t).exp();
                        for a in 0..2 {
                            out[2 * i + a] = target[a] + (start[a] - target[a]) * f;
                        }
                    }
                    Ok(())
                }),
                field: Some(Box::new(|x, v| {
                    v[0] = -k * x[0];
                    v[1] = -k * x[1];
                })),
            },
        )
        .unwrap();
        // The grid: bounding box x in [-40, -22] (the starts) and [.., 0] (the goal),
        // enlarged by 10 %; the columns with x > 0 are those right of the goal.
        let lo = -40.0 - 0.1 * 40.0;
        let hi = 0.0 + 0.1 * 40.0;
        let right = (0..GRID_N)
            .filter(|i| lo + (hi - lo) * *i as f64 / (GRID_N - 1) as f64 > 0.0)
            .count();
        assert_eq!(scores.start_grid.spurious, right * GRID_N);
        assert_eq!(scores.start_grid.converged, (GRID_N - right) * GRID_N);
        assert_eq!(scores.start_grid.moving, 0);
        // The field's velocity error by brute force over the test demos.
        let mut expected = 0.0;
        for &i in &TEST_DEMOS {
            let d = &shape.demos[i];
            let sq: f64 = d
                .pos
                .iter()
                .zip(&d.vel)
                .map(|(p, v)| (-k * p - v).norm_squared())
                .sum();
            expected += (sq / d.len() as f64).sqrt() / TEST_DEMOS.len() as f64;
        }
        let got = scores.test.field_velocity_rmse_mm_s.unwrap();
        assert!(
            (got - expected).abs() < 1e-9 * expected,
            "{got} vs {expected}"
        );
    }

    /// A rollout that is still crawling at the cap is "moving", not spurious; one that stops
    /// short is spurious.
    #[test]
    fn slow_and_stopped_rollouts_are_told_apart() {
        let shape = line_shape(&seven_starts());
        let run = |speed: f64| {
            score(
                &shape,
                Method {
                    rollout: Box::new(move |start, times, _, out| {
                        // A constant-speed walk toward the goal, stopping 5 mm short.
                        for (i, &t) in times.iter().enumerate() {
                            let p = Vector2::new(start[0], start[1]);
                            let r = p.norm();
                            let left = (r - speed * t).max(5.0_f64.min(r));
                            let q = if r > 0.0 { p * (left / r) } else { p };
                            out[2 * i] = q.x;
                            out[2 * i + 1] = q.y;
                        }
                        Ok(())
                    }),
                    field: None,
                },
            )
            .unwrap()
            .start_grid
        };
        // Fast: every start farther than 5 mm stops 5 mm short (spurious).
        let fast = run(1000.0);
        assert_eq!(fast.moving, 0);
        assert_eq!(fast.spurious + fast.converged, GRID_N * GRID_N);
        assert!(fast.spurious > 200, "{fast:?}");
        // 2 mm/s over the 10 s cap: far starts are still moving at the end.
        let slow = run(2.0);
        assert!(slow.moving > 100 && slow.spurious > 0, "{slow:?}");
    }

    /// The stall speed is small next to LASA's motions: every demonstration of the 30
    /// shapes peaks at more than 10 x [`STALL_SPEED_MM_S`] (the slowest at 13.4 mm/s).
    #[test]
    fn the_stall_speed_is_a_small_share_of_every_demos_peak_speed() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/lasa");
        let mut slowest = f64::INFINITY;
        for shape in crate::lasa::load_all_shapes(&dir).unwrap() {
            for d in &shape.demos {
                let peak = d.vel.iter().map(|v| v.norm()).fold(0.0, f64::max);
                slowest = slowest.min(peak);
            }
        }
        eprintln!("slowest demo peak speed {slowest:.1} mm/s");
        assert!(slowest > 10.0 * STALL_SPEED_MM_S, "{slowest}");
    }

    #[test]
    fn a_shape_with_fewer_than_seven_demos_is_refused_naming_the_file() {
        let shape = line_shape(&seven_starts()[..5]);
        let err = training_shape(&shape).unwrap_err().to_string();
        assert!(err.contains("lines.mat"), "{err}");
        assert!(
            err.contains("needs 7 demonstrations") && err.contains("has 5"),
            "{err}"
        );
    }

    /// The protocol on a trained KMP and on LASA's Angle: held-out scores exist, KMP has no
    /// field, and the training split is demos 1-4.
    #[test]
    fn kmp_on_angle_is_scored_on_both_splits() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/lasa");
        let shape = crate::lasa::load_shape("Angle", &dir).unwrap();
        let train = training_shape(&shape).unwrap();
        assert_eq!(train.demos.len(), 4);
        assert_eq!(train.demos[3], shape.demos[3]);
        let model = crate::motion::kmp::DemoKmp::fit_lasa(
            &train,
            &crate::motion::kmp::KmpDemoOptions::default(),
        )
        .unwrap();
        let s = score_kmp(&model, &shape).unwrap();
        for split in [s.train, s.test] {
            assert!(split.field_velocity_rmse_mm_s.is_none());
            assert!(split.dtw_per_point_mm > 0.0 && split.dtw_per_point_mm < 10.0);
            // Conventions relate: per point = sum / 1000, per pair <= per point (pairs >= 1000).
            assert!((split.dtw_per_point_mm - split.dtw_sum_mm / 1000.0).abs() < 1e-9);
            assert!(split.dtw_per_pair_mm <= split.dtw_per_point_mm + 1e-12);
            // Fréchet couples the last samples, so it bounds the final error from above.
            assert!(split.frechet_mm >= split.final_error_mm - 1e-9);
        }
        assert_eq!(s.start_grid.starts, GRID_N * GRID_N);
        assert_eq!(
            s.start_grid.converged + s.start_grid.spurious + s.start_grid.moving,
            GRID_N * GRID_N
        );
    }
}
