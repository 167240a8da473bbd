//! A co-manipulation skill learned from recorded demonstrations (docs/method.md#co-manipulation):
//! the 3-D motion model (modified SDS-EF) and the encoder-decoder stiffness, trained
//! together on recordings, saved in one directory, planned for a scene and handed to the
//! `learned` / `learned-avoid` controllers.
//!
//! # Readings we chose
//!
//! - **The force to learn is the teacher's.** A recording holds the teacher's guiding
//!   force `f_teacher` (the motion being taught) and the partner's push `f_e` on the
//!   object (the wrist sensor). The robot replaces the teacher, so the encoder-decoder is
//!   trained on `f_c = f_teacher`, as the unit-mass model of eq. (1) would see it:
//!   the demonstration's `xdd` is set to `f_teacher + f_e`, so `xdd - f_e = f_teacher`.
//! - **The reference follows the person.** The controller's reference is the skill's plan
//!   at the arm's own phase on it plus a lead that the partner's push along the path opens
//!   ([`crate::phase_reference`]): no push, no guiding, as in the demonstrations, whose
//!   teacher follows the partner by the same rule. Training fits the gate's largest lead
//!   `lead_m` (0 to 15 cm along the path, steps of 5 mm) and its full-lead push
//!   `full_push_n` (0.5 to 8 N)
//!   as the pair whose best isotropic stiffness explains the recorded teacher forces with
//!   the least squared error, then trains the encoder-decoder on the references that gate
//!   gives along the recordings.
//! - **Trimming.** Each recording is cut to its motion: from the sample before the speed
//!   first exceeds [`ONSET_FRACTION`] of its peak to the first sample within 1 mm of
//!   where it ends. The first-order motion of eq. (5) moves fastest at its start, so it
//!   cannot start at rest; a minimum-jerk reach covers under 1 % of its length before
//!   reaching 20 % of its peak speed, and cutting that part made the plans from the
//!   demonstrations' starts 2-3 cm truer across the path (measured on the shipped demos).
//! - **A diagonal model frame.** The demonstrations of a transport are near-straight
//!   lines, mostly along one axis. Along a line where the other two coordinates are
//!   constant, a coupling layer can only scale the moving coordinate linearly, so the flow
//!   cannot learn the time warp of the reach without bending the path sideways (we
//!   measured 3 cm). The motion model therefore works in a rotated frame in which the
//!   demonstrations' mean direction is the diagonal `(1, 1, 1)/sqrt 3`, so every
//!   coordinate moves along the path. [`SkillMeta::model_rotation`] holds the rotation.
//! - **Planning** is the motion model's eq. (5) rollout from the start, with the scene's
//!   via points (eq. 11-13) and, for `learned-avoid`, around its obstacles' safety spheres,
//!   and the goal moved by [`GoalShift`] when the scene's goal differs. Obstacles: the
//!   wrap's tangent and arc points are found in task space on the nominal plan (see
//!   `wrap_points`) and passed as via points. Algorithm 1 as the LASA code implements it
//!   (tangency of the flow, eq. 14) finds them through the flow, which for this strongly
//!   warped 3-D model put the entry tangent beyond the obstacle and the arc on the wrong
//!   side (measured on the shipped skill); the task-space construction does not.

use std::path::{Path, PathBuf};
use std::time::Instant;

use nalgebra::{DVector, Matrix3, Rotation3, Vector3};
use serde::{Deserialize, Serialize};

use crate::impedance::demo::Demonstration;
use crate::impedance::network::{
    StiffnessNet, TrainOptions as StiffnessOptions, isotropic_stiffness, train_encoder_decoder,
};
use crate::impedance::realtime::{RealtimeStiffness3, load_net, save_net};
use crate::motion::LatentMotion;
use crate::motion::model::MotionModel;
use crate::motion::modulation::{
    GoalShift, ModulatedMotion, ModulationOptions, ModulationRequest, Obstacle, ObstacleOutcome,
    RegionPolicy, RolloutOptions, modulate,
};
use crate::motion::train::{Demos, LossKind, LrSchedule, TrainConfig, train};
use crate::phase_reference::{PhaseGate, PhaseReference, distance_to_polyline};
use crate::recording::{Recording, TaskScene};
use crate::robot::control::{
    BoundedPolicy, FRANKA_STIFFNESS_FILTER_PER_MS, ImpedancePolicy, LearnedParts, ReferenceSource,
    SmoothedPolicy,
};
use crate::robot::force_limit_from_demonstrations;
use crate::robot::passivity::{EnergyTank, TankParams, damping_removal_w, variable_power_w};

/// Version of `skill.json` (2: the person-gated reference, [`SkillMeta::full_push_n`];
/// 3: its lead a distance along the path, [`SkillMeta::lead_m`]).
pub const SKILL_FORMAT_VERSION: u32 = 3;
/// The largest lead training considers, m along the path.
const MAX_LEAD_M: f64 = 0.15;
/// The steps of lead training compares, m.
const LEAD_STEP_M: f64 = 0.005;
/// A plan runs this long past three demonstration durations, s (so that it has come to
/// rest at the goal, test `the_shipped_skill_plans_end_within_half_a_millimetre_of_the_goal`).
const PLAN_TAIL_S: f64 = 1.0;

/// How many samples, every [`PLAN_DT_S`], a plan of the skill takes: three demonstration
/// durations (`duration_s`, [`SkillMeta::duration_s`]) plus [`PLAN_TAIL_S`].
pub(crate) fn plan_samples(duration_s: f64) -> usize {
    ((3.0 * duration_s + PLAN_TAIL_S) / PLAN_DT_S).ceil() as usize + 2
}
/// A recording's motion starts where its speed first exceeds this fraction of its peak.
pub const ONSET_FRACTION: f64 = 0.2;
/// ... and never before the speed exceeds this, m/s.
const MOTION_ONSET_M_PER_S: f64 = 0.005;
/// A recording has ended its motion within this distance of its last sample, m.
const MOTION_END_M: f64 = 1e-3;
/// Planned rollouts sample every this many seconds.
pub(crate) const PLAN_DT_S: f64 = 0.01;
/// Obstacle wraps run on the safety sphere inflated by this fraction ...
const WRAP_MARGIN: f64 = 0.05;
/// ... doubled up to this many times while the plan still enters a sphere.
const WRAP_REFINEMENTS: usize = 3;
/// A way closer than this to an obstacle's centre, across the motion, goes through it,
/// m (the scripted partner's `detour_path` uses the same).
pub const CENTRED_ON_WAY_M: f64 = 1e-4;
/// Angles of the wrap's via points from the deepest point's direction, degrees.
const WRAP_ANGLES_DEG: [f64; 5] = [-60.0, -30.0, 0.0, 30.0, 60.0];

/// The samples of a planned trajectory as points (base frame, m).
pub fn plan_points(plan: &ModulatedMotion) -> Vec<Vector3<f64>> {
    (0..plan.trajectory.len())
        .map(|k| plan_point(plan, k))
        .collect()
}

/// Sample point `k` of a planned trajectory (base frame).
fn plan_point(plan: &ModulatedMotion, k: usize) -> Vector3<f64> {
    let p = plan.trajectory.point(k);
    Vector3::new(p[0], p[1], p[2])
}

/// Smallest `|x_k - c| - r` over the plan's samples.
fn clearance(plan: &ModulatedMotion, c: &Vector3<f64>, r: f64) -> f64 {
    (0..plan.trajectory.len())
        .map(|k| (plan_point(plan, k) - c).norm() - r)
        .fold(f64::INFINITY, f64::min)
}

/// Time of the plan's sample closest to `p`, s.
fn closest_time(plan: &ModulatedMotion, p: &Vector3<f64>) -> f64 {
    (0..plan.trajectory.len())
        .min_by(|a, b| {
            (plan_point(plan, *a) - p)
                .norm()
                .total_cmp(&(plan_point(plan, *b) - p).norm())
        })
        .map_or(0.0, |k| plan.trajectory.t[k])
}

/// The via points that take a nominal plan around a sphere of radius `radius` it enters
/// (our 3-D reading of Algorithm 1, with the tangent points found in task space): in the
/// plane spanned by the nominal direction `m` at its deepest point and the side `n` on
/// which the scene's `way` (the arm's start, the via points, the goal: the straight way
/// the person is asked to go) passes the centre, across `m`, the points
/// `c + radius (n cos a + m sin a)` for a in [`WRAP_ANGLES_DEG`]; `n` is horizontal (a way
/// below or above the centre is passed at the side), and a way through the centre, or
/// straight above or below it (within [`CENTRED_ON_WAY_M`]), is passed on the horizontal
/// side `m x z`. The
/// outer two are where the wrap meets the nominal path's direction at 60 degrees, the
/// middle one is the point of least deflection. Each comes with the nominal time at which
/// it is passed, so the wrap keeps the plan's timing. Empty if the plan stays outside.
///
/// Why the side comes from the way and not from the plan: the partner judges it from the
/// way too, with the same threshold and fallback (the app's `detour_path`), so both go
/// round the same side. Taken from the plan, which runs a few millimetres off the way, an
/// obstacle centred on the way was passed on opposite sides by the wrap and the scripted
/// partner, who then fought each other to a standstill (learned-avoid 25 x
/// zero-gravity's effort, 35 cm short of the goal, with the shipped skill's 168 N/m
/// stiffness; README, "Co-manipulation").
fn wrap_points(
    nominal: &ModulatedMotion,
    way: &[Vector3<f64>],
    centre: &Vector3<f64>,
    radius: f64,
) -> Vec<(f64, Vector3<f64>)> {
    let n_samples = nominal.trajectory.len();
    let Some(deepest) = (0..n_samples).min_by(|a, b| {
        (plan_point(nominal, *a) - centre)
            .norm()
            .total_cmp(&(plan_point(nominal, *b) - centre).norm())
    }) else {
        return Vec::new();
    };
    let p = plan_point(nominal, deepest);
    if (p - centre).norm() >= radius {
        return Vec::new();
    }
    let before = plan_point(nominal, deepest.saturating_sub(5));
    let after = plan_point(nominal, (deepest + 5).min(n_samples - 1));
    let m = (after - before)
        .try_normalize(1e-9)
        .unwrap_or_else(|| (centre - plan_point(nominal, 0)).normalize());
    let off_way = crate::phase_reference::closest_point_on_polyline(centre, way) - centre;
    let mut deviation = off_way - m * off_way.dot(&m);
    // Round at the side, never under or over: the arm is above its tip, so a wrap below
    // the sphere takes the hand and wrist through it (the shipped Panda's jammed there
    // with its hand held upright), and the carried object hangs 5 cm below the tip, so a
    // wrap over the top at the safety radius drags it through the sphere (way 0.4-1.8 cm
    // above the centre in the randomised runs: 4-59 N s of contact, 184-952 limiter clips,
    // up to 7.3 x zero-gravity's effort).
    if deviation.z != 0.0 {
        deviation.z = 0.0;
        // Across the motion again: with the tangent slightly tilted, the clipped
        // deviation keeps a residue along the motion, which normalised would put the
        // wrap's points on the plan itself.
        deviation -= m * deviation.dot(&m);
    }
    let n = deviation
        .try_normalize(CENTRED_ON_WAY_M)
        .unwrap_or_else(|| {
            // The way through the centre (or straight below it): deflect horizontally (base
            // z up), else any normal.
            m.cross(&Vector3::z())
                .try_normalize(1e-6)
                .unwrap_or_else(|| m.cross(&Vector3::x()).normalize())
        });
    let t_deep = nominal.trajectory.t[deepest];
    let speed = ((after - before).norm()
        / (nominal.trajectory.t[(deepest + 5).min(n_samples - 1)]
            - nominal.trajectory.t[deepest.saturating_sub(5)])
        .max(1e-9))
    .max(1e-3);
    WRAP_ANGLES_DEG
        .iter()
        .map(|deg| {
            let a = deg.to_radians();
            let point = centre + (n * a.cos() + m * a.sin()) * radius;
            (t_deep + radius * a.sin() / speed, point)
        })
        .collect()
}

/// Errors of training, loading or planning a skill.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SkillError {
    #[error("no recordings to learn from")]
    NoRecordings,
    #[error("recording `{name}`: {reason}")]
    BadRecording { name: String, reason: String },
    #[error("motion model: {0}")]
    Motion(#[from] crate::motion::train::TrainError),
    #[error("motion model: {0}")]
    Model(#[from] crate::motion::model::ModelError),
    #[error("stiffness: {0}")]
    Stiffness(#[from] crate::impedance::network::NetworkError),
    #[error("stiffness model: {0}")]
    Realtime(#[from] crate::impedance::realtime::RealtimeError),
    #[error("planning: {0}")]
    Plan(#[from] crate::motion::modulation::ModulationError),
    #[error("{path}: {reason}")]
    File { path: PathBuf, reason: String },
    #[error("{0}")]
    Tank(String),
    /// Training finished but its outcome says the skill would not run safely.
    #[error("the skill trained on {recordings} would not run safely, so it was not kept: {reason}")]
    Untrustworthy { recordings: String, reason: String },
}

/// Settings of [`train_skill`].
#[derive(Debug, Clone, PartialEq)]
pub struct SkillOptions {
    /// The motion model (its `flow.dim` is forced to 3).
    pub motion: TrainConfig,
    /// The encoder-decoder.
    pub stiffness: StiffnessOptions,
    /// Refuse a trained skill whose outcome marks it as unsafe to run (see
    /// `check_trained`); off only for experiments such as a few optimiser steps.
    pub refuse_untrusted: bool,
}

/// The isotropy prior of the skill's encoder-decoder
/// ([`StiffnessOptions::isotropy_prior`]). The demonstrations of a transport excite the
/// stiffness mostly along the path; without the prior the learned stiffness across it
/// fell to 1-20 N/m (eigenvalues 45, 20, 1 N/m at rest on the shipped demonstrations),
/// so a person could push the object sideways with no resistance. With 0.02 the
/// eigenvalues stay within about x2 of each other and the force error on the
/// demonstrations stays at about 1 % of its variance (README, "Co-manipulation").
pub const SKILL_ISOTROPY_PRIOR: f64 = 0.02;

impl Default for SkillOptions {
    fn default() -> Self {
        let mut motion = TrainConfig::default();
        motion.flow.dim = 3;
        // The skill's plans and phase reference are built on eq. (4), `yd = -alpha y`.
        motion.finite_time = false;
        motion.end_ratio = 1e-3;
        // The shipped skill was trained with the trajectory loss (its phase reference
        // follows the demonstrations' clock) at a constant learning rate for 1500 steps.
        motion.loss = LossKind::Trajectory;
        motion.lr = 1e-3;
        motion.lr_schedule = LrSchedule::Constant;
        motion.steps = 1500;
        // It was also trained with one length scale for its cosine features and its gates,
        // and without the local correction of the LASA motions (its plans and phase
        // reference were measured on the flow alone).
        motion.flow.gate_length_scale = None;
        motion.local_correction = 0.0;
        Self {
            motion,
            stiffness: StiffnessOptions {
                isotropy_prior: SKILL_ISOTROPY_PRIOR,
                ..StiffnessOptions::default()
            },
            refuse_untrusted: true,
        }
    }
}

/// Everything about a trained skill besides the networks (`skill.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SkillMeta {
    pub format_version: u32,
    /// The recordings it was trained on.
    pub recordings: Vec<String>,
    /// The reference's largest lead over the arm's phase on the plan, m along the plan
    /// (see [`crate::phase_reference`]).
    pub lead_m: f64,
    /// The partner's push along the path that opens the full lead, N.
    pub full_push_n: f64,
    /// Mean duration of the trimmed demonstrations, s.
    pub duration_s: f64,
    /// Row-major rotation from the base frame into the motion model's frame.
    pub model_rotation: [[f64; 3]; 3],
    /// Cartesian force limit for the safety limiter, from the teacher forces, N.
    pub force_limit_n: f64,
    /// The stiffness eigenvalue range the controller allows (N/m): the range the network
    /// produced on the training data, widened by x0.5 / x1.5.
    pub stiffness_range_n_per_m: [f64; 2],
    /// Per-axis boxes `[min, max]` of the velocities (m/s) and partner forces (N) of the
    /// training data, widened by 20 % of their extent; network inputs are kept inside.
    pub xd_box: [[f64; 3]; 2],
    pub f_e_box: [[f64; 3]; 2],
    /// The same box of the positions (m, base frame): a start or goal away from the
    /// demonstrations' asks the network for a stiffness where it has seen no data (a
    /// start moved 10 cm got 420-650 N/m).
    pub x_box: [[f64; 3]; 2],
    /// The scene of the first recording (base frame), the skill's default scene.
    pub scene: TaskScene,
    /// The energy tank of the learned modes ([`crate::robot::passivity`]), from the
    /// demonstrations (`tank_from_demonstrations`, `tank_capacity_j`); a skill trained before it had one
    /// gets [`fallback_tank`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub energy_tank: Option<TankParams>,
    /// Training outcomes (seconds, losses, errors), free-form.
    pub training: serde_json::Value,
}

impl SkillMeta {
    /// The lead of the person-gated reference.
    pub fn gate(&self) -> PhaseGate {
        PhaseGate {
            lead_m: self.lead_m,
            full_push_n: self.full_push_n,
        }
    }
}

/// A trained skill: the motion model, the stiffness network and [`SkillMeta`].
#[derive(Debug, Clone)]
pub struct Skill {
    pub motion: MotionModel,
    pub stiffness: StiffnessNet,
    pub meta: SkillMeta,
}

/// One recording cut to its motion, in the forms the two learners need.
#[derive(Clone)]
struct TrimmedDemo {
    t: Vec<f64>,
    x: Vec<Vector3<f64>>,
    xd: Vec<Vector3<f64>>,
    f_e: Vec<Vector3<f64>>,
    f_teacher: Vec<Vector3<f64>>,
}

fn trim(recording: &Recording) -> Result<TrimmedDemo, SkillError> {
    let name = &recording.sidecar.name;
    let s = &recording.samples;
    let bad = |reason: String| SkillError::BadRecording {
        name: name.clone(),
        reason,
    };
    if s.len() < 10 {
        return Err(bad(format!("{} samples, at least 10 needed", s.len())));
    }
    let v3 = |a: [f64; 3]| Vector3::new(a[0], a[1], a[2]);
    let peak = s.iter().map(|p| v3(p.xd).norm()).fold(0.0, f64::max);
    let threshold = (ONSET_FRACTION * peak).max(MOTION_ONSET_M_PER_S);
    let onset = s
        .iter()
        .position(|p| v3(p.xd).norm() > threshold)
        .ok_or_else(|| bad("the end effector never moves faster than 5 mm/s".into()))?;
    let first = onset.saturating_sub(1);
    let end = v3(s[s.len() - 1].x);
    let last = (first..s.len())
        .find(|&k| k > onset && (v3(s[k].x) - end).norm() <= MOTION_END_M)
        .unwrap_or(s.len() - 1);
    if last < first + 10 {
        return Err(bad("fewer than 10 samples of motion".into()));
    }
    let part = &s[first..=last];
    let t0 = part[0].t_s;
    Ok(TrimmedDemo {
        t: part.iter().map(|p| p.t_s - t0).collect(),
        x: part.iter().map(|p| v3(p.x)).collect(),
        xd: part.iter().map(|p| v3(p.xd)).collect(),
        f_e: part.iter().map(|p| v3(p.f_e)).collect(),
        f_teacher: part.iter().map(|p| v3(p.f_teacher)).collect(),
    })
}

/// A take moving slower than this fraction of its peak speed has paused ...
pub const PAUSE_FRACTION: f64 = 0.05;

/// ... and the motion model learns it without the pause: the samples of a pause in the
/// middle of the motion (a run below [`PAUSE_FRACTION`] of the peak speed that the take
/// leaves again faster than [`ONSET_FRACTION`] of it) are left out but the first, and the
/// later time stamps are moved back by the pause's length. The first-order motion of
/// eq. (5) cannot stop on its way; since the takes are fitted on the plan's clock
/// ([`on_the_plan_clock`]), where a pause changes no time, what this still does is keep
/// the pause out of the takes' mean duration (the plan's `T`) and drop the pause's
/// repeated samples. The stiffness and the gate still see every sample. Takes without a
/// pause (the scripted demonstrations) pass unchanged.
fn without_pauses(d: &TrimmedDemo) -> TrimmedDemo {
    let speed: Vec<f64> = d.xd.iter().map(|v| v.norm()).collect();
    let peak = speed.iter().copied().fold(0.0, f64::max);
    let (slow, moving) = (PAUSE_FRACTION * peak, ONSET_FRACTION * peak);
    let n = speed.len();
    // Whether the take moves faster than `moving` after sample k.
    let mut moves_later = vec![false; n];
    for k in (0..n.saturating_sub(1)).rev() {
        moves_later[k] = moves_later[k + 1] || speed[k + 1] > moving;
    }
    let mut out = TrimmedDemo {
        t: Vec::with_capacity(n),
        x: Vec::with_capacity(n),
        xd: Vec::with_capacity(n),
        f_e: Vec::with_capacity(n),
        f_teacher: Vec::with_capacity(n),
    };
    let mut removed_s = 0.0;
    for k in 0..n {
        let paused = k > 0 && speed[k] < slow && speed[k - 1] < slow && moves_later[k];
        if paused {
            removed_s += d.t[k] - d.t[k - 1];
            continue;
        }
        out.t.push(d.t[k] - removed_s);
        out.x.push(d.x[k]);
        out.xd.push(d.xd[k]);
        out.f_e.push(d.f_e[k]);
        out.f_teacher.push(d.f_teacher[k]);
    }
    out
}

/// The take re-timed on eq. (5)'s own clock: sample k gets the time `tau_k` at which
/// `e^(-alpha tau)` equals the share `s_k` of the take's path still ahead of it (arc
/// length), `tau_k = T ln(max(s_k, end_ratio)) / ln(end_ratio)`, `T` the takes' mean
/// duration, and the velocity `dx/dtau = alpha L s_k u_k` (`L` the path's length, `u_k`
/// its direction). Positions are unchanged.
///
/// Why: eq. (5) moves fastest at its start, a person starts from rest, pauses and
/// changes pace. Fitted against the takes' own clock, `G` has to squeeze space where the
/// take is slow, and the squeeze bends the path: on the shipped demonstrations the plans
/// from the takes' starts hooked within 2 cm of the start and cut 2-3 cm toward the
/// middle take (mean distance of the takes from their plans 10.4 mm, largest 33 mm);
/// on this clock the identity map already has the right pace on a straight take, and the
/// distance is 1.6 mm (largest 6.4 mm). The skill loses nothing: its reference follows
/// the plan by distance, gated by the person ([`crate::phase_reference`]), never by the
/// plan's clock.
fn on_the_plan_clock(d: &TrimmedDemo, duration_s: f64, end_ratio: f64) -> TrimmedDemo {
    let n = d.x.len();
    let mut ahead = vec![0.0; n];
    for k in (0..n.saturating_sub(1)).rev() {
        ahead[k] = ahead[k + 1] + (d.x[k + 1] - d.x[k]).norm();
    }
    let length = ahead.first().copied().unwrap_or(0.0);
    let mut out = d.clone();
    if length <= 0.0 {
        return out;
    }
    let alpha = -end_ratio.ln() / duration_s;
    for (k, ahead_m) in ahead.iter().enumerate() {
        let share = (ahead_m / length).max(end_ratio);
        out.t[k] = duration_s * share.ln() / end_ratio.ln();
        let (a, b) = (d.x[k.saturating_sub(1)], d.x[(k + 1).min(n - 1)]);
        let step = b - a;
        out.xd[k] = if step.norm() > 0.0 {
            step.normalize() * (alpha * length * share)
        } else {
            Vector3::zeros()
        };
    }
    out
}

#[cfg(test)]
mod pause_tests {
    use super::*;

    /// A take along x at `speed(t)` m/s, sampled every 10 ms for `n` samples.
    fn take(n: usize, speed: impl Fn(f64) -> f64) -> TrimmedDemo {
        let mut d = TrimmedDemo {
            t: Vec::new(),
            x: Vec::new(),
            xd: Vec::new(),
            f_e: Vec::new(),
            f_teacher: Vec::new(),
        };
        let mut x = 0.0;
        for k in 0..n {
            let t = k as f64 * 0.01;
            let v = speed(t);
            x += v * 0.01;
            d.t.push(t);
            d.x.push(Vector3::new(x, 0.0, 0.0));
            d.xd.push(Vector3::new(v, 0.0, 0.0));
            d.f_e.push(Vector3::new(k as f64, 0.0, 0.0));
            d.f_teacher.push(Vector3::zeros());
        }
        d
    }

    #[test]
    fn a_mid_way_pause_is_cut_out_of_the_motion_time_and_nothing_else() {
        // Moving at 0.2 m/s, at rest from 1 s to 1.5 s, moving again, slowing to the end.
        let paused = take(300, |t| {
            if (1.0..1.5).contains(&t) {
                0.0
            } else {
                0.2 * (1.0 - t / 3.0)
            }
        });
        let cut = without_pauses(&paused);
        // The 50 samples at rest but the first are gone and the later times move back
        // by their 0.49 s; the positions, forces and the end are the take's own.
        assert_eq!(cut.t.len(), 300 - 49);
        assert!((cut.t[cut.t.len() - 1] - (2.99 - 0.49)).abs() < 1e-9);
        assert!(cut.t.windows(2).all(|w| w[1] > w[0]));
        assert_eq!(cut.x[cut.x.len() - 1], paused.x[299]);
        assert_eq!(cut.f_e[101], paused.f_e[150]);
        // A take that only slows down to its end (the scripted demonstrations) is kept.
        let smooth = take(300, |t| 0.2 * (1.0 - t / 3.0).powi(3));
        let kept = without_pauses(&smooth);
        assert_eq!(kept.t, smooth.t);
        assert_eq!(kept.x, smooth.x);
    }

    /// On the plan's clock a take's time is fixed by where it is along its path, never
    /// by its pace: `e^(-alpha tau_k)` is the share of the path ahead (closed form), the
    /// clock never runs back, ends at `T`, and the velocity is `dx/dtau`; two takes of
    /// one path at different paces (one slowing, one with a slow start and a burst) get
    /// the same time at the same place.
    #[test]
    fn on_the_plan_clock_a_takes_time_is_its_share_of_the_path_whatever_its_pace() {
        let (duration_s, end_ratio) = (4.0, 1e-3);
        let alpha = -f64::ln(end_ratio) / duration_s;
        let slowing = take(400, |t| 0.25 * (1.0 - t / 4.0).powi(2));
        let length = slowing.x[399].x;
        let bursty = take(4000, |t| {
            let v = if t < 1.0 { 0.01 } else { 0.3 };
            if t * 0.01 + (t - 1.0).max(0.0) * 0.29 >= length {
                0.0
            } else {
                v
            }
        });
        for d in [&slowing, &bursty] {
            let on = on_the_plan_clock(d, duration_s, end_ratio);
            let total = d.x[d.x.len() - 1].x - d.x[0].x;
            assert!(on.t.windows(2).all(|w| w[1] >= w[0]));
            assert!(on.t[0].abs() < 1e-12);
            assert!((on.t[on.t.len() - 1] - duration_s).abs() < 1e-9);
            assert_eq!(on.x, d.x);
            for k in 0..d.x.len() {
                let share = ((d.x[d.x.len() - 1].x - d.x[k].x) / total).max(end_ratio);
                assert!(
                    ((-alpha * on.t[k]).exp() - share).abs() < 1e-9,
                    "sample {k}"
                );
                if d.x[(k + 1).min(d.x.len() - 1)] != d.x[k.saturating_sub(1)] {
                    assert!((on.xd[k].x - alpha * total * share).abs() < 1e-9);
                }
            }
        }
        // The same place gets the same time on both clocks.
        let (a, b) = (
            on_the_plan_clock(&slowing, duration_s, end_ratio),
            on_the_plan_clock(&bursty, duration_s, end_ratio),
        );
        let share_time = |on: &TrimmedDemo, d: &TrimmedDemo, x: f64| {
            let k = d.x.iter().position(|p| p.x >= x).unwrap();
            on.t[k]
        };
        for x in [0.05, 0.2, 0.4, 0.6] {
            let x = x * length;
            let (ta, tb) = (share_time(&a, &slowing, x), share_time(&b, &bursty, x));
            // Within one sample's step of either take along the path.
            assert!((ta - tb).abs() < 0.05, "at {x} m: {ta} vs {tb}");
        }
    }
}

/// The mean of the takes' durations (their last time stamps), s.
fn mean_duration_s(takes: &[TrimmedDemo]) -> f64 {
    takes.iter().map(|d| d.t[d.t.len() - 1]).sum::<f64>() / takes.len() as f64
}

/// The rotation taking the demonstrations' mean direction (start to end) onto the
/// diagonal `(1, 1, 1)/sqrt 3`.
fn diagonal_rotation(demos: &[TrimmedDemo]) -> Matrix3<f64> {
    let mean: Vector3<f64> = demos
        .iter()
        .map(|d| d.x[d.x.len() - 1] - d.x[0])
        .sum::<Vector3<f64>>();
    let diagonal = Vector3::new(1.0, 1.0, 1.0).normalize();
    match mean.try_normalize(1e-9) {
        Some(direction) => Rotation3::rotation_between(&direction, &diagonal)
            .unwrap_or_else(|| {
                // Opposite directions: a half turn about an axis normal to the diagonal.
                Rotation3::from_axis_angle(
                    &nalgebra::Unit::new_normalize(Vector3::new(1.0, -1.0, 0.0)),
                    std::f64::consts::PI,
                )
            })
            .into_inner(),
        None => Matrix3::identity(),
    }
}

/// The full-lead pushes training compares, N (steps of about x1.4).
const FULL_PUSH_N: [f64; 9] = [0.5, 0.7, 1.0, 1.4, 2.0, 2.8, 4.0, 5.6, 8.0];

/// The gates training compares: leads of 0 to [`MAX_LEAD_M`] in steps of
/// [`LEAD_STEP_M`], each with a full-lead push of 0.5 to 8 N (in steps of about x1.4).
fn gate_candidates() -> impl Iterator<Item = PhaseGate> {
    let steps = (MAX_LEAD_M / LEAD_STEP_M).round() as usize;
    (0..=steps).flat_map(|i| {
        FULL_PUSH_N.iter().map(move |&full_push_n| PhaseGate {
            lead_m: LEAD_STEP_M * i as f64,
            full_push_n,
        })
    })
}

/// What [`train_skill`] reports besides the skill.
#[derive(Debug, Clone, Serialize)]
pub struct SkillReport {
    pub demos: usize,
    pub samples: usize,
    pub motion_seconds: f64,
    pub motion_final_loss: f64,
    /// Mean distance between the planned motion from each demo's start and the demo
    /// re-timed on the plan's clock (`on_the_plan_clock`), m: the fit of eq. (5) itself.
    pub motion_mean_error_m: f64,
    /// Mean distance of the demos' positions from the path planned from their start, m
    /// (the geometry alone, which is what the person-gated reference follows).
    pub path_mean_error_m: f64,
    pub lead_m: f64,
    pub full_push_n: f64,
    pub stiffness_seconds: f64,
    /// Control-force MSE on the training recordings over the force variance.
    pub stiffness_nmse: f64,
    /// Mean and range of the learned stiffness's largest eigenvalue on the data, N/m.
    pub stiffness_mean_n_per_m: f64,
    pub stiffness_min_n_per_m: f64,
    pub stiffness_max_n_per_m: f64,
    /// The partner's mean push along the motion over the trimmed recordings' moving
    /// samples, N (`mean_push_along_motion_n`).
    pub mean_push_n: f64,
    /// Along the recordings, with the learned stiffness and the gate's references
    /// (`tank_from_demonstrations`): the most energy the damping dissipated in one
    /// recording and the most the variable stiffness injected over
    /// any stretch of one, J (what a tank must hold to never cut the demonstrated
    /// stiffness); the tank's capacity is the larger (`tank_capacity_j`).
    pub demo_dissipated_max_j: f64,
    pub demo_injected_rise_max_j: f64,
}

/// Each demo's nominal plan, along which the gate search replays the recording, runs this
/// many of the demo's own durations plus [`PLAN_TAIL_S`].
const DEMO_PLAN_DURATIONS: f64 = 2.0;
/// The gate with no lead (its push then opens nothing): the plans' arc-length resampling
/// is built once with it, and it is the search's fallback.
const NO_LEAD_GATE: PhaseGate = PhaseGate {
    lead_m: 0.0,
    full_push_n: 1.0,
};
/// The boxes of the network's inputs ([`SkillMeta::x_box`], [`SkillMeta::xd_box`],
/// [`SkillMeta::f_e_box`]) are the training data's, widened on each side by this fraction of
/// their extent.
const INPUT_BOX_MARGIN: f64 = 0.2;
/// [`SkillMeta::stiffness_range_n_per_m`]: the smallest eigenvalue on the training data
/// times the first factor, the largest times the second.
const STIFFNESS_RANGE_FACTORS: [f64; 2] = [0.5, 1.5];
/// [`SkillMeta::force_limit_n`]: this quantile of the teacher's force norms ...
const FORCE_LIMIT_QUANTILE: f64 = 0.99;
/// ... times this margin ([`force_limit_from_demonstrations`]) ...
const FORCE_LIMIT_MARGIN: f64 = 1.5;
/// ... and at least this, N.
const MIN_FORCE_LIMIT_N: f64 = 10.0;
/// [`SkillReport::stiffness_nmse`] divides by the forces' variance, or by this if that is
/// smaller, N^2.
const MIN_FORCE_VARIANCE_N2: f64 = 1e-12;

/// Trains the motion model on the positions of `recordings` and then the encoder-decoder
/// on their teacher forces (see the module docs). `progress(stage, step, loss)` reports.
pub fn train_skill(
    recordings: &[Recording],
    options: &SkillOptions,
    mut progress: impl FnMut(&str, usize, f64),
) -> Result<(Skill, SkillReport), SkillError> {
    if recordings.is_empty() {
        return Err(SkillError::NoRecordings);
    }
    let demos: Vec<TrimmedDemo> = recordings.iter().map(trim).collect::<Result<_, _>>()?;
    check_consistency(recordings, &demos)?;
    let names: Vec<String> = recordings.iter().map(|r| r.sidecar.name.clone()).collect();
    let rotation = diagonal_rotation(&demos);
    let motion_fit = train_motion(&demos, &names, rotation, options, &mut progress)?;
    let motion = motion_fit.motion;

    let goal = motion.goal().to_vec();
    let shifted = GoalShift::new(&motion, &goal)?;
    let demo_plans: Vec<Vec<Vector3<f64>>> = demos
        .iter()
        .map(|d| demo_plan(&shifted, &rotation, d))
        .collect();
    let (gate, references) = fit_gate(&demos, &demo_plans, options.stiffness.zeta);
    let scene = &recordings[0].sidecar.scene;
    let scene_plan = scene_plan_excursion(&motion, rotation, scene, &demos)?;
    let path_errors = PathErrors::of(&demos, &demo_plans);
    let stiffness_demos = stiffness_demonstrations(&demos, &references);

    let started = Instant::now();
    let (stiffness, stiffness_report) =
        train_encoder_decoder(&stiffness_demos, &options.stiffness)?;
    progress(
        "stiffness",
        options.stiffness.steps,
        stiffness_report.final_loss,
    );
    let stiffness_seconds = started.elapsed().as_secs_f64();
    let stiffness_fit = StiffnessFit::measure(&stiffness, &stiffness_demos, path_errors.samples)?;

    let force_limit_n = teacher_force_limit_n(&demos, &names)?;
    let stiffness_floor_n_per_m = STIFFNESS_RANGE_FACTORS[0] * stiffness_fit.eigenvalue_min;
    let tank = tank_from_demonstrations(
        &stiffness,
        &stiffness_demos,
        &demos,
        stiffness_floor_n_per_m,
    )?;
    let samples = path_errors.samples;
    let report = SkillReport {
        demos: demos.len(),
        samples,
        motion_seconds: motion_fit.report.seconds,
        motion_final_loss: motion_fit.report.final_loss,
        motion_mean_error_m: motion_fit.mean_error_m,
        path_mean_error_m: path_errors.sum_m / samples as f64,
        lead_m: gate.lead_m,
        full_push_n: gate.full_push_n,
        stiffness_seconds,
        stiffness_nmse: stiffness_fit.nmse,
        stiffness_mean_n_per_m: stiffness_fit.top_eigenvalue_sum / samples as f64,
        stiffness_min_n_per_m: stiffness_fit.top_eigenvalue_min,
        stiffness_max_n_per_m: stiffness_fit.top_eigenvalue_max,
        mean_push_n: mean_push_along_motion_n(&demos),
        demo_dissipated_max_j: tank.dissipated_max_j,
        demo_injected_rise_max_j: tank.injected_rise_max_j,
    };
    if options.refuse_untrusted {
        check_trained(&names, &report, &path_errors.per_take_mean_m, &scene_plan)?;
    }
    let meta = SkillMeta {
        format_version: SKILL_FORMAT_VERSION,
        recordings: names,
        lead_m: gate.lead_m,
        full_push_n: gate.full_push_n,
        duration_s: mean_duration_s(&demos),
        model_rotation: [
            [rotation[(0, 0)], rotation[(0, 1)], rotation[(0, 2)]],
            [rotation[(1, 0)], rotation[(1, 1)], rotation[(1, 2)]],
            [rotation[(2, 0)], rotation[(2, 1)], rotation[(2, 2)]],
        ],
        force_limit_n,
        stiffness_range_n_per_m: [
            stiffness_floor_n_per_m,
            STIFFNESS_RANGE_FACTORS[1] * stiffness_fit.top_eigenvalue_max,
        ],
        xd_box: stiffness_fit.xd_box,
        f_e_box: stiffness_fit.f_e_box,
        x_box: stiffness_fit.x_box,
        scene: recordings[0].sidecar.scene.clone(),
        energy_tank: Some(TankParams::full(tank_capacity_j(&tank))),
        training: serde_json::to_value(&report).unwrap_or_default(),
    };
    Ok((
        Skill {
            motion,
            stiffness,
            meta,
        },
        report,
    ))
}

/// The trained motion model and how well its plans follow the takes.
struct MotionFit {
    motion: MotionModel,
    report: crate::motion::train::TrainReport,
    /// [`SkillReport::motion_mean_error_m`].
    mean_error_m: f64,
}

/// Trains the motion model (3-D, in the frame `rotation` maps the base frame to) on the
/// takes without their pauses and on the plan's clock, and measures the plan from each
/// take's start against the take on that clock.
fn train_motion(
    demos: &[TrimmedDemo],
    names: &[String],
    rotation: Matrix3<f64>,
    options: &SkillOptions,
    progress: &mut impl FnMut(&str, usize, f64),
) -> Result<MotionFit, SkillError> {
    let flat = |v: &[Vector3<f64>]| {
        v.iter()
            .flat_map(|p| {
                let q = rotation * p;
                [q.x, q.y, q.z]
            })
            .collect::<Vec<_>>()
    };
    let motion_takes: Vec<TrimmedDemo> = demos.iter().map(without_pauses).collect();
    let motion_duration_s = mean_duration_s(&motion_takes);
    // The flow learns the path only (the person-gated reference ignores the plan's
    // clock): each take is re-timed so eq. (5) covers its path at the pace it covers any
    // path, and `G` need not stretch to fit a person's pace (`on_the_plan_clock`).
    let motion_takes: Vec<TrimmedDemo> = motion_takes
        .iter()
        .map(|d| on_the_plan_clock(d, motion_duration_s, options.motion.end_ratio))
        .collect();
    let pos: Vec<Vec<f64>> = motion_takes.iter().map(|d| flat(&d.x)).collect();
    let vel: Vec<Vec<f64>> = motion_takes.iter().map(|d| flat(&d.xd)).collect();
    let times: Vec<Vec<f64>> = motion_takes.iter().map(|d| d.t.clone()).collect();
    let motion_demos = Demos::new(3, &pos, &vel, &times, 1, "recordings", &names.join(","))?;
    let mut motion_config = options.motion.clone();
    motion_config.flow.dim = 3;
    let (motion, report) = train(&motion_demos, &motion_config, |step, loss| {
        progress("motion", step, loss)
    })?;

    // The plan from each take's start against the take on the plan's clock.
    let goal = motion.goal().to_vec();
    let shifted = GoalShift::new(&motion, &goal)?;
    let alpha = shifted.alpha();
    let (mut motion_error, mut motion_samples) = (0.0, 0usize);
    for d in &motion_takes {
        motion_error +=
            latent_rollout(&shifted, &rotation, &d.x[0], d.t.iter().map(|t| -alpha * t))
                .iter()
                .zip(&d.x)
                .map(|(p, x)| (p - x).norm())
                .sum::<f64>();
        motion_samples += d.x.len();
    }
    Ok(MotionFit {
        motion,
        report,
        mean_error_m: motion_error / motion_samples.max(1) as f64,
    })
}

/// A demo's nominal plan from its start (base frame), sampled every [`PLAN_DT_S`] over
/// [`DEMO_PLAN_DURATIONS`] of its durations plus [`PLAN_TAIL_S`], for the person-gated
/// reference.
fn demo_plan(
    shifted: &GoalShift<'_>,
    rotation: &Matrix3<f64>,
    d: &TrimmedDemo,
) -> Vec<Vector3<f64>> {
    let alpha = shifted.alpha();
    let horizon = d.t[d.t.len() - 1] * DEMO_PLAN_DURATIONS + PLAN_TAIL_S;
    let samples = (horizon / PLAN_DT_S).ceil() as usize + 1;
    latent_rollout(
        shifted,
        rotation,
        &d.x[0],
        (0..samples).map(|k| -alpha * k as f64 * PLAN_DT_S),
    )
}

/// The gate search (module docs): of [`gate_candidates`], the gate whose references along
/// the recordings, with the best isotropic stiffness (damping ratio `zeta`), explain the
/// teacher forces with the least squared error; with those references.
fn fit_gate(
    demos: &[TrimmedDemo],
    demo_plans: &[Vec<Vector3<f64>>],
    zeta: f64,
) -> (PhaseGate, Vec<Vec<Vector3<f64>>>) {
    // Each plan resampled by arc length once, for every gate the search tries.
    let demo_references: Vec<PhaseReference> = demo_plans
        .iter()
        .map(|plan| PhaseReference::new(plan, NO_LEAD_GATE))
        .collect();
    // The references the gate would have given along each recording.
    let gated_references = |gate: PhaseGate| -> Vec<Vec<Vector3<f64>>> {
        demos
            .iter()
            .zip(&demo_references)
            .map(|(d, along_plan)| {
                let mut reference = along_plan.with_gate(gate);
                d.x.iter()
                    .zip(&d.f_e)
                    .map(|(x, f_e)| reference.next(x, f_e))
                    .collect()
            })
            .collect()
    };
    let fit = |gate: PhaseGate| -> f64 {
        let (mut dd, mut vv, mut ff) = (Vec::new(), Vec::new(), Vec::new());
        for (d, x_r) in demos.iter().zip(gated_references(gate)) {
            for (k, x_r) in x_r.iter().enumerate() {
                dd.extend((x_r - d.x[k]).iter());
                vv.extend(d.xd[k].iter());
                ff.extend(d.f_teacher[k].iter());
            }
        }
        let k = isotropic_stiffness(&dd, &vv, &ff, zeta);
        dd.iter()
            .zip(&vv)
            .zip(&ff)
            .map(|((d, v), f)| (k * d - zeta * k.sqrt() * v - f).powi(2))
            .sum()
    };
    let gate = gate_candidates()
        .map(|gate| (gate, fit(gate)))
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map_or(NO_LEAD_GATE, |(gate, _)| gate);
    (gate, gated_references(gate))
}

/// How far the demos' positions lie from the paths planned from their starts.
struct PathErrors {
    /// The sum over every sample of every demo, m.
    sum_m: f64,
    /// Per demo, the mean over its samples, m.
    per_take_mean_m: Vec<f64>,
    /// The samples of all demos.
    samples: usize,
}

impl PathErrors {
    fn of(demos: &[TrimmedDemo], demo_plans: &[Vec<Vector3<f64>>]) -> Self {
        let mut errors = Self {
            sum_m: 0.0,
            per_take_mean_m: Vec::with_capacity(demos.len()),
            samples: 0,
        };
        for (d, plan) in demos.iter().zip(demo_plans) {
            let take_error =
                d.x.iter()
                    .map(|x| distance_to_polyline(x, plan))
                    .sum::<f64>();
            errors.sum_m += take_error;
            errors.per_take_mean_m.push(take_error / d.x.len() as f64);
            errors.samples += d.x.len();
        }
        errors
    }
}

/// The encoder-decoder's training data: each demo with the gate's `references` along it,
/// its `xdd` set to `f_teacher + f_e` so that the control force is the teacher's (module
/// docs).
fn stiffness_demonstrations(
    demos: &[TrimmedDemo],
    references: &[Vec<Vector3<f64>>],
) -> Vec<Demonstration> {
    let dv = |v: &Vector3<f64>| DVector::from_column_slice(v.as_slice());
    demos
        .iter()
        .zip(references)
        .map(|(d, x_r)| Demonstration {
            x: d.x.iter().map(dv).collect(),
            xd: d.xd.iter().map(dv).collect(),
            xdd: d
                .f_teacher
                .iter()
                .zip(&d.f_e)
                .map(|(t, e)| dv(&(t + e)))
                .collect(),
            f_e: d.f_e.iter().map(dv).collect(),
            x_r: x_r.iter().map(dv).collect(),
        })
        .collect()
}

/// The trained stiffness on its own training data, with the real-time evaluator: the
/// control-force error, the eigenvalue range and the input boxes.
struct StiffnessFit {
    /// [`SkillReport::stiffness_nmse`].
    nmse: f64,
    /// Sum, smallest and largest of the largest eigenvalue over the samples, N/m.
    top_eigenvalue_sum: f64,
    top_eigenvalue_min: f64,
    top_eigenvalue_max: f64,
    /// The smallest eigenvalue over the samples, N/m.
    eigenvalue_min: f64,
    /// The boxes of [`SkillMeta`], widened by [`INPUT_BOX_MARGIN`].
    x_box: [[f64; 3]; 2],
    xd_box: [[f64; 3]; 2],
    f_e_box: [[f64; 3]; 2],
}

impl StiffnessFit {
    /// `samples`: the number of samples of `demos`.
    fn measure(
        stiffness: &StiffnessNet,
        demos: &[Demonstration],
        samples: usize,
    ) -> Result<Self, SkillError> {
        let realtime = RealtimeStiffness3::from_net(stiffness)?;
        let (mut err2, mut var) = (0.0, 0.0);
        let mut mean_f = Vector3::zeros();
        for d in demos {
            for k in 0..d.len() {
                mean_f += Vector3::from_column_slice(d.control_force(k).as_slice());
            }
        }
        mean_f /= samples as f64;
        let (mut k_sum, mut k_min, mut k_max) = (0.0, f64::INFINITY, 0.0f64);
        let mut eig_min = f64::INFINITY;
        let mut x_box = [[f64::INFINITY; 3], [f64::NEG_INFINITY; 3]];
        let mut xd_box = [[f64::INFINITY; 3], [f64::NEG_INFINITY; 3]];
        let mut f_e_box = [[f64::INFINITY; 3], [f64::NEG_INFINITY; 3]];
        let widen = |b: &mut [[f64; 3]; 2], v: &DVector<f64>| {
            for i in 0..3 {
                b[0][i] = b[0][i].min(v[i]);
                b[1][i] = b[1][i].max(v[i]);
            }
        };
        for d in demos {
            for k in 0..d.len() {
                let v = |a: &DVector<f64>| Vector3::from_column_slice(a.as_slice());
                let (f, stiff) =
                    realtime.control_force(&v(&d.x[k]), &v(&d.xd[k]), &v(&d.f_e[k]), &v(&d.x_r[k]));
                let target = v(&d.control_force(k));
                err2 += (f - target).norm_squared();
                var += (target - mean_f).norm_squared();
                let eig = stiff.symmetric_eigenvalues();
                let top = eig.max();
                eig_min = eig_min.min(eig.min());
                widen(&mut x_box, &d.x[k]);
                widen(&mut xd_box, &d.xd[k]);
                widen(&mut f_e_box, &d.f_e[k]);
                k_sum += top;
                k_min = k_min.min(top);
                k_max = k_max.max(top);
            }
        }
        for [lo, hi] in [&mut x_box, &mut xd_box, &mut f_e_box] {
            for (lo, hi) in lo.iter_mut().zip(hi.iter_mut()) {
                let margin = INPUT_BOX_MARGIN * (*hi - *lo);
                *lo -= margin;
                *hi += margin;
            }
        }
        Ok(Self {
            nmse: err2 / var.max(MIN_FORCE_VARIANCE_N2),
            top_eigenvalue_sum: k_sum,
            top_eigenvalue_min: k_min,
            top_eigenvalue_max: k_max,
            eigenvalue_min: eig_min,
            x_box,
            xd_box,
            f_e_box,
        })
    }
}

/// The energies of the tank along the recordings ([`tank_from_demonstrations`]), J.
struct DemoEnergies {
    dissipated_max_j: f64,
    injected_rise_max_j: f64,
}

/// The smallest tank capacity, J: a recording with no motion dissipates nothing, and a
/// tank of zero would freeze the stiffness at its floor.
const MIN_TANK_CAPACITY_J: f64 = 1e-3;

/// The energies that set the tank's capacity, from the recordings (Ferraguti et al. 2013
/// leave the bound to the designer). Along each trimmed recording, with the trained
/// stiffness `K` (the real-time evaluator), its damping `zeta sqrtm(K)` and the gate's
/// references `x_r`: the damping removes `max(0, x~'^T K_v xd)` and the variable part
/// `K - k_min I` injects `((K - k_min I)(x_r - x))^T x~'`, `x~' = xd - xd_r` (the tank's own
/// accounting, [`crate::robot::passivity`]). Returned: the largest dissipation of one
/// recording and the largest rise of the running injection over any stretch of one
/// recording (the energy the demonstrated stiffness needed at once);
/// [`tank_capacity_j`] takes the larger.
fn tank_from_demonstrations(
    stiffness: &StiffnessNet,
    stiffness_demos: &[Demonstration],
    demos: &[TrimmedDemo],
    floor_n_per_m: f64,
) -> Result<DemoEnergies, SkillError> {
    let realtime = RealtimeStiffness3::from_net(stiffness)?;
    let v = |a: &DVector<f64>| Vector3::from_column_slice(a.as_slice());
    let k_min = Matrix3::identity() * floor_n_per_m;
    let (mut dissipated_max_j, mut injected_rise_max_j) = (0.0f64, 0.0f64);
    for (d, take) in stiffness_demos.iter().zip(demos) {
        let (mut dissipated, mut injected, mut injected_low) = (0.0, 0.0, 0.0f64);
        for k in 1..d.len().min(take.t.len()) {
            let dt = take.t[k] - take.t[k - 1];
            if dt <= 0.0 {
                continue;
            }
            let (x, xd, x_r) = (v(&d.x[k]), v(&d.xd[k]), v(&d.x_r[k]));
            let error_velocity = xd - (x_r - v(&d.x_r[k - 1])) / dt;
            let (_, k_p) = realtime.control_force(&x, &xd, &v(&d.f_e[k]), &x_r);
            let k_v = crate::robot::damping_from_stiffness(&k_p, stiffness.zeta);
            dissipated += damping_removal_w(&k_v, &error_velocity, &xd) * dt;
            injected += variable_power_w(&(k_p - k_min), &x_r, &x, &error_velocity) * dt;
            injected_low = injected_low.min(injected);
            injected_rise_max_j = injected_rise_max_j.max(injected - injected_low);
        }
        dissipated_max_j = dissipated_max_j.max(dissipated);
    }
    Ok(DemoEnergies {
        dissipated_max_j,
        injected_rise_max_j,
    })
}

/// The tank's capacity, J: the larger of the largest energy the damping dissipated in one
/// demonstration (the reading) and the most the demonstrated stiffness injected at
/// once (a smaller tank would cut the demonstrated stiffness itself; on the shipped
/// demonstrations 0.123 and 0.183 J), at least [`MIN_TANK_CAPACITY_J`].
fn tank_capacity_j(energies: &DemoEnergies) -> f64 {
    energies
        .dissipated_max_j
        .max(energies.injected_rise_max_j)
        .max(MIN_TANK_CAPACITY_J)
}

/// The tank of a skill trained before skills had one: the energy the variable stiffness
/// holds when the reference leads by the full lead at the top of the range,
/// `(k_max - k_min) lead^2 / 2` (at least 1 mJ, `MIN_TANK_CAPACITY_J`).
pub fn fallback_tank(meta: &SkillMeta) -> TankParams {
    let [low, high] = meta.stiffness_range_n_per_m;
    TankParams::full((0.5 * (high - low) * meta.lead_m.powi(2)).max(MIN_TANK_CAPACITY_J))
}

/// [`SkillMeta::force_limit_n`] from the demos' teacher forces: [`FORCE_LIMIT_MARGIN`]
/// times their [`FORCE_LIMIT_QUANTILE`], at least [`MIN_FORCE_LIMIT_N`].
fn teacher_force_limit_n(demos: &[TrimmedDemo], names: &[String]) -> Result<f64, SkillError> {
    let teacher: Vec<Vector3<f64>> = demos.iter().flat_map(|d| d.f_teacher.clone()).collect();
    Ok(
        force_limit_from_demonstrations(&teacher, FORCE_LIMIT_QUANTILE, FORCE_LIMIT_MARGIN)
            .map_err(|e| SkillError::BadRecording {
                name: names.join(","),
                reason: e.to_string(),
            })?
            .max(MIN_FORCE_LIMIT_N),
    )
}

/// How the plan the skill runs for its own scene (the first recording's: start to goal,
/// the goal moved there by [`GoalShift`]) keeps to the recordings.
struct ScenePlanExcursion {
    /// The largest distance of a planned point from the nearest recording's path, m; each
    /// path is taken from the scene's start through the recording to the scene's goal, so
    /// a plan that only closes the gap between where the takes end and the goal is not
    /// counted as straying.
    largest_m: f64,
    /// The largest distance between a recording's end and the scene's goal, m.
    farthest_end_m: f64,
}

/// The rollout of eq. (5) from `x0` (base frame) on `shifted` in the model frame that
/// `rotation` maps the base frame to: `y0 e^(-alpha t)` for each exponent `-alpha t`
/// given, back in the base frame.
fn latent_rollout(
    shifted: &GoalShift<'_>,
    rotation: &Matrix3<f64>,
    x0: &Vector3<f64>,
    exponents: impl Iterator<Item = f64>,
) -> Vec<Vector3<f64>> {
    let mut y0 = [0.0; 3];
    shifted.to_latent((rotation * x0).as_slice(), &mut y0);
    exponents
        .map(|e| {
            let decay = e.exp();
            let y = [y0[0] * decay, y0[1] * decay, y0[2] * decay];
            let mut x = [0.0; 3];
            shifted.from_latent(&y, &mut x);
            rotation.transpose() * Vector3::from(x)
        })
        .collect()
}

/// See [`ScenePlanExcursion`]. The plan is eq. (5)'s rollout over three demonstration
/// durations plus [`PLAN_TAIL_S`], as [`Skill::plan`] samples it ([`plan_samples`]).
fn scene_plan_excursion(
    motion: &MotionModel,
    rotation: Matrix3<f64>,
    scene: &TaskScene,
    demos: &[TrimmedDemo],
) -> Result<ScenePlanExcursion, SkillError> {
    let (start, goal) = (Vector3::from(scene.start_m), Vector3::from(scene.goal_m));
    let shifted = GoalShift::new(motion, (rotation * goal).as_slice())?;
    let samples = plan_samples(mean_duration_s(demos));
    let paths: Vec<Vec<Vector3<f64>>> = demos
        .iter()
        .map(|d| {
            let mut path = Vec::with_capacity(d.x.len() + 2);
            path.push(start);
            path.extend(&d.x);
            path.push(goal);
            path
        })
        .collect();
    let alpha = shifted.alpha();
    let plan = latent_rollout(
        &shifted,
        &rotation,
        &start,
        (0..samples).map(|k| -alpha * k as f64 * PLAN_DT_S),
    );
    let mut largest_m = 0.0f64;
    for p in &plan {
        let nearest = paths
            .iter()
            .map(|path| distance_to_polyline(p, path))
            .fold(f64::INFINITY, f64::min);
        largest_m = largest_m.max(nearest);
    }
    let farthest_end_m = demos
        .iter()
        .map(|d| (d.x[d.x.len() - 1] - goal).norm())
        .fold(0.0, f64::max);
    Ok(ScenePlanExcursion {
        largest_m,
        farthest_end_m,
    })
}

/// Refuses recordings that do not teach one task ([`crate::take_check`]), naming the
/// inconsistent one.
fn check_consistency(recordings: &[Recording], demos: &[TrimmedDemo]) -> Result<(), SkillError> {
    let takes: Vec<crate::take_check::Take<'_>> = recordings
        .iter()
        .zip(demos)
        .map(|(r, d)| crate::take_check::Take {
            name: &r.sidecar.name,
            x: &d.x,
            f_e: &d.f_e,
        })
        .collect();
    crate::take_check::check_takes(&takes).map_err(|e| SkillError::BadRecording {
        name: e.name,
        reason: format!("inconsistent with the other recordings: {}", e.reason),
    })
}

/// A mean partner push along the motion below this, N, is no push at all (the key takes'
/// is 0.2 N).
const NO_PUSH_N: f64 = 0.05;

/// The partner's mean push along the motion, N: `f_e . xd / |xd|` averaged over the
/// samples moving faster than [`MOTION_ONSET_M_PER_S`].
fn mean_push_along_motion_n(demos: &[TrimmedDemo]) -> f64 {
    let (mut sum, mut count) = (0.0, 0usize);
    for d in demos {
        for (f, v) in d.f_e.iter().zip(&d.xd) {
            let speed = v.norm();
            if speed > MOTION_ONSET_M_PER_S {
                sum += f.dot(v) / speed;
                count += 1;
            }
        }
    }
    sum / count.max(1) as f64
}

/// The largest force error (over the force variance) a kept skill may have on its own
/// training data; the shipped skill's is 0.0045.
pub const MAX_TRUSTED_FORCE_NMSE: f64 = 0.1;
/// The largest mean distance of a recording from the path planned from its start, m
/// (the shipped demos' mean is 1.6 mm).
pub const MAX_TRUSTED_PATH_ERROR_M: f64 = 0.03;

/// The farthest a kept skill's plan for its own scene may stray from the recordings, m
/// (see `ScenePlanExcursion`).
pub const MAX_TRUSTED_PLAN_EXCURSION_M: f64 = 0.05;

/// Refuses a trained skill whose training outcome marks it as one that would thrash: a
/// plan that strays from the recordings, a recording the motion model does not follow,
/// or a force fit much worse than the shipped skill's (with the plan-time lead the four
/// hand takes of `tests/cli/sim.rs` fitted 0.20-0.25 and ran into 605 and 2246 limiter
/// clips; the skill of issue 12 that thrashed with 3362 clips had its lead at the edge of
/// the search). A poor fit is refused with the session's likely mistake: no partner push
/// along the motion, a teacher whom no lead explains (one who kept their own pace, as the
/// keyboard's hand does), or unsteady takes. A gate at the edges alone is no reason:
/// three scripted demonstrations trained for 300 steps fit it there with a force error
/// of 0.04.
fn check_trained(
    names: &[String],
    report: &SkillReport,
    per_take_path_error_m: &[f64],
    scene_plan: &ScenePlanExcursion,
) -> Result<(), SkillError> {
    let refuse = |reason: String| SkillError::Untrustworthy {
        recordings: names.join(", "),
        reason,
    };
    if scene_plan.largest_m > MAX_TRUSTED_PLAN_EXCURSION_M {
        return Err(refuse(format!(
            "the plan from the scene's start to its goal strays {:.1} cm from every recording (at most {:.1} cm; the recordings end up to {:.1} cm from the goal, and the motion model learned from them does not carry that far): record takes that end at the goal, or from a few starts around the scene's start",
            scene_plan.largest_m * 100.0,
            MAX_TRUSTED_PLAN_EXCURSION_M * 100.0,
            scene_plan.farthest_end_m * 100.0
        )));
    }
    if let Some((k, e)) = per_take_path_error_m
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))
        && *e > MAX_TRUSTED_PATH_ERROR_M
    {
        return Err(refuse(format!(
            "the motion model does not follow recording `{}`: it is {:.1} cm from the path planned from its start on average (at most {:.1} cm): leave it out or record it again",
            names[k],
            e * 100.0,
            MAX_TRUSTED_PATH_ERROR_M * 100.0
        )));
    }
    let at_edge = report.lead_m >= MAX_LEAD_M - 1e-9;
    let push_at_edge = report.full_push_n <= FULL_PUSH_N[0] + 1e-9
        || report.full_push_n >= FULL_PUSH_N[FULL_PUSH_N.len() - 1] - 1e-9;
    if report.stiffness_nmse > MAX_TRUSTED_FORCE_NMSE && report.mean_push_n < NO_PUSH_N {
        return Err(refuse(format!(
            "the recordings show no partner push along the motion (mean {:.2} N): a skill of this kind opens its reference with the partner's push; record with a partner pushing the object toward the goal (alone at the window: Tab, then H, and a virtual teacher follows your push)",
            report.mean_push_n
        )));
    }
    // Lead 0 is the first gate candidate, so a fit that no lead improves lands there.
    if report.stiffness_nmse > MAX_TRUSTED_FORCE_NMSE && report.lead_m < 0.5 * LEAD_STEP_M {
        // The partner pushed along the motion, yet no lead explains the teacher.
        return Err(refuse(format!(
            "the teacher's force does not follow the partner's push (mean push {:.2} N along the motion, but no lead explains the teacher: force error {:.2} of its variance, at most {MAX_TRUSTED_FORCE_NMSE}): the teacher kept their own pace instead of following the partner, as the keyboard's hand does when you teach as the teacher with H's virtual partner; teach as the partner instead (Tab, then H: the virtual teacher follows your push)",
            report.mean_push_n, report.stiffness_nmse
        )));
    }
    if report.stiffness_nmse > MAX_TRUSTED_FORCE_NMSE {
        return Err(refuse(format!(
            "the teacher's forces are not explained by the partner's push (force error {:.2} of its variance, at most {MAX_TRUSTED_FORCE_NMSE}; lead {:.1} cm from a {:.1} N push{}): record steadier takes, each with the partner pushing the object from the start to the goal",
            report.stiffness_nmse,
            report.lead_m * 100.0,
            report.full_push_n,
            if at_edge && push_at_edge {
                ", both at the edge of their search range"
            } else {
                ""
            }
        )));
    }
    Ok(())
}

/// A planning problem in the robot base frame (m).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PlanRequest {
    pub start: Vector3<f64>,
    pub goal: Vector3<f64>,
    pub via_points: Vec<Vector3<f64>>,
    /// Safety spheres `(centre, radius)` to avoid (empty for `learned`).
    pub obstacles: Vec<(Vector3<f64>, f64)>,
}

impl PlanRequest {
    /// The scene's via points and goal from `start`; obstacles (their safety spheres)
    /// only when `avoid`.
    pub fn from_scene(scene: &TaskScene, start: Vector3<f64>, avoid: bool) -> Self {
        Self {
            start,
            goal: Vector3::from(scene.goal_m),
            via_points: scene
                .via_points_m
                .iter()
                .map(|v| Vector3::from(*v))
                .collect(),
            obstacles: if avoid {
                scene
                    .obstacles
                    .iter()
                    .map(|o| (Vector3::from(o.center_m), o.safety_radius_m))
                    .collect()
            } else {
                Vec::new()
            },
        }
    }
}

impl Skill {
    /// Saves `skill.json`, `stiffness.json` and the motion model in `motion/` as the
    /// directory `dir`, atomically: written and synced beside it, then renamed into place
    /// (replacing a previous skill there). A `dir` that exists but holds files and no
    /// `skill.json` is refused, so a mistyped path never replaces other data.
    pub fn save(&self, dir: &Path) -> Result<(), SkillError> {
        let file_err = |path: &Path, e: &dyn std::fmt::Display| SkillError::File {
            path: path.to_owned(),
            reason: e.to_string(),
        };
        if dir.exists() && !dir.is_dir() {
            return Err(file_err(dir, &"exists and is not a directory"));
        }
        if let Ok(mut entries) = std::fs::read_dir(dir)
            && entries.next().is_some()
            && !dir.join("skill.json").exists()
        {
            return Err(file_err(
                dir,
                &"exists and is not a skill directory (no skill.json); choose another --out",
            ));
        }
        crate::fsutil::replace_dir_with(
            dir,
            |p, e| file_err(p, &e),
            |tmp| {
                self.motion.save(&tmp.join("motion"))?;
                save_net(&self.stiffness, &tmp.join("stiffness.json"))?;
                let path = tmp.join("skill.json");
                let text =
                    serde_json::to_string_pretty(&self.meta).map_err(|e| file_err(&path, &e))?;
                crate::fsutil::write_atomic(&path, text.as_bytes()).map_err(|e| file_err(&path, &e))
            },
        )
    }

    /// Loads what [`Skill::save`] wrote; errors name the file, line and field.
    pub fn load(dir: &Path) -> Result<Self, SkillError> {
        let path = dir.join("skill.json");
        let text = std::fs::read_to_string(&path).map_err(|e| SkillError::File {
            path: path.clone(),
            reason: format!("cannot read the skill ({e})"),
        })?;
        let parse_error = |e: serde_json::Error| SkillError::File {
            path: path.clone(),
            reason: format!("line {}, column {}: {e}", e.line(), e.column()),
        };
        /// The version alone, read first: another version's fields may differ.
        #[derive(Deserialize)]
        struct Version {
            format_version: u32,
        }
        let version: Version = serde_json::from_str(&text).map_err(parse_error)?;
        if version.format_version != SKILL_FORMAT_VERSION {
            let hint = if version.format_version < SKILL_FORMAT_VERSION {
                " (a skill trained by an older build, with a clock-driven reference: \
                 retrain it with `impedance-lfd train`)"
            } else {
                ""
            };
            return Err(SkillError::File {
                path,
                reason: format!(
                    "format_version {}, this build reads {SKILL_FORMAT_VERSION}{hint}",
                    version.format_version
                ),
            });
        }
        let meta: SkillMeta = serde_json::from_str(&text).map_err(parse_error)?;
        crate::limits::check_skill_meta(&meta).map_err(|e| SkillError::File {
            path: path.clone(),
            reason: e.to_string(),
        })?;
        let motion = MotionModel::load(&dir.join("motion"))?;
        if motion.dim() != 3 {
            return Err(SkillError::File {
                path: dir.join("motion"),
                reason: format!("a {}-D motion model, a skill needs 3-D", motion.dim()),
            });
        }
        let stiffness = load_net(&dir.join("stiffness.json"))?;
        RealtimeStiffness3::from_net(&stiffness)?;
        Ok(Self {
            motion,
            stiffness,
            meta,
        })
    }

    /// The planned reference for `request`: the rollout (with via points and obstacles)
    /// over three demonstration durations plus the lead, sampled every 10 ms, in the base
    /// frame. Obstacles: see `wrap_points`; each refinement wraps the same nominal plan
    /// with a doubled margin.
    pub fn plan(&self, request: &PlanRequest) -> Result<ModulatedMotion, SkillError> {
        let nominal = self.plan_through(request, &request.via_points)?;
        if request.obstacles.is_empty() {
            return Ok(nominal);
        }
        let mut vias: Vec<(f64, Vector3<f64>)> = Vec::new();
        let mut plan = nominal.clone();
        let mut margin = WRAP_MARGIN;
        let mut outcomes = Vec::new();
        let mut way = vec![request.start];
        way.extend(&request.via_points);
        way.push(request.goal);
        for _ in 0..=WRAP_REFINEMENTS {
            vias.clear();
            outcomes.clear();
            for (centre, radius) in &request.obstacles {
                let wrap = wrap_points(&nominal, &way, centre, radius * (1.0 + margin));
                outcomes.push((
                    *centre,
                    *radius,
                    wrap.iter().map(|(_, p)| *p).collect::<Vec<_>>(),
                ));
                vias.extend(wrap);
            }
            // The scene's via points keep their place in time along the nominal motion.
            for v in &request.via_points {
                vias.push((closest_time(&nominal, v), *v));
            }
            vias.sort_by(|a, b| a.0.total_cmp(&b.0));
            let points: Vec<Vector3<f64>> = vias.iter().map(|(_, p)| *p).collect();
            plan = self.plan_through(request, &points)?;
            let clear = request
                .obstacles
                .iter()
                .all(|(c, r)| clearance(&plan, c, *r) >= 0.0);
            if clear {
                break;
            }
            margin *= 2.0;
        }
        plan.obstacles = outcomes
            .into_iter()
            .map(|(c, r, wrap)| ObstacleOutcome {
                obstacle: Obstacle {
                    center: c.as_slice().to_vec(),
                    radius: r,
                },
                clearance: clearance(&plan, &c, r),
                modulated: !wrap.is_empty(),
                wrap_points: wrap.iter().map(|p| p.as_slice().to_vec()).collect(),
            })
            .collect();
        plan.min_clearance = plan
            .obstacles
            .iter()
            .map(|o| o.clearance)
            .min_by(f64::total_cmp);
        if plan.min_clearance.is_some_and(|c| c < 0.0) {
            plan.warnings
                .push("the plan still enters a safety sphere after the wrap refinements".into());
        }
        Ok(plan)
    }

    /// The rollout from `request.start` to `request.goal` through `via_points` (eq. 11-13,
    /// `Passing` switching), in the base frame.
    fn plan_through(
        &self,
        request: &PlanRequest,
        via_points: &[Vector3<f64>],
    ) -> Result<ModulatedMotion, SkillError> {
        let r = self.rotation();
        let into = |v: &Vector3<f64>| (r * v).as_slice().to_vec();
        let goal = into(&request.goal);
        let shifted = GoalShift::new(&self.motion, &goal)?;
        let samples = plan_samples(self.meta.duration_s);
        let via: Vec<Vec<f64>> = via_points.iter().map(into).collect();
        let start = into(&request.start);
        let mut plan = modulate(
            &shifted,
            &ModulationRequest {
                start: &start,
                via_points: &via,
                obstacles: &[],
                region: None,
                options: ModulationOptions {
                    rollout: RolloutOptions {
                        dt_s: PLAN_DT_S,
                        samples,
                    },
                    region_policy: RegionPolicy::Warn,
                    ..ModulationOptions::default()
                },
            },
        )?;
        // Back into the base frame (distances are unchanged).
        let back = |p: &mut [f64]| {
            let q = r.transpose() * Vector3::new(p[0], p[1], p[2]);
            p.copy_from_slice(q.as_slice());
        };
        for p in plan.trajectory.x.chunks_exact_mut(3) {
            back(p);
        }
        for v in &mut plan.via {
            back(&mut v.point);
        }
        Ok(plan)
    }

    /// The rotation from the base frame into the motion model's frame.
    pub fn rotation(&self) -> Matrix3<f64> {
        let m = &self.meta.model_rotation;
        Matrix3::new(
            m[0][0], m[0][1], m[0][2], m[1][0], m[1][1], m[1][2], m[2][0], m[2][1], m[2][2],
        )
    }

    /// The plan from `start` through `scene` (its via points and goal; its obstacles'
    /// safety spheres when `avoid`) as the points a [`PlanFollower`] follows (base frame,
    /// m).
    pub fn plan_points_from(
        &self,
        scene: &TaskScene,
        start: Vector3<f64>,
        avoid: bool,
    ) -> Result<Vec<Vector3<f64>>, SkillError> {
        let request = PlanRequest::from_scene(scene, start, avoid);
        self.plan(&request).map(|plan| plan_points(&plan))
    }

    /// The controller's learning parts: a [`PlanFollower`] on `plan` (planned from
    /// `planned_from`, see [`Self::plan_points_from`]) and the bounded, smoothed
    /// encoder-decoder, paid from the skill's energy tank unless `options` turn it off.
    /// Planning is the caller's: the app plans once, in its planning step, for both the
    /// controller and the drawn path.
    pub fn parts(
        &self,
        plan: &[Vector3<f64>],
        planned_from: Vector3<f64>,
        options: &PolicyOptions,
    ) -> Result<LearnedParts, SkillError> {
        let v = |a: [f64; 3]| Vector3::from(a);
        let floor_n_per_m = self.meta.stiffness_range_n_per_m[0];
        let policy = BoundedPolicy {
            inner: RealtimeStiffness3::from_net(&self.stiffness)?,
            min_n_per_m: floor_n_per_m,
            max_n_per_m: self.meta.stiffness_range_n_per_m[1],
            x_box: (v(self.meta.x_box[0]), v(self.meta.x_box[1])),
            xd_box: (v(self.meta.xd_box[0]), v(self.meta.xd_box[1])),
            f_e_box: (v(self.meta.f_e_box[0]), v(self.meta.f_e_box[1])),
            damping_factor: self.stiffness.zeta,
        };
        let policy =
            SmoothedPolicy::new(policy, FRANKA_STIFFNESS_FILTER_PER_MS, self.stiffness.zeta);
        let policy: Box<dyn ImpedancePolicy> = if options.energy_tank {
            Box::new(
                EnergyTank::new(policy, self.tank(), floor_n_per_m, options.control_period_s)
                    .map_err(SkillError::Tank)?,
            )
        } else {
            Box::new(policy)
        };
        Ok(LearnedParts {
            reference: Box::new(PlanFollower::new(plan, planned_from, self.meta.gate())),
            policy,
            modulation: None,
            max_force_n: Some(self.meta.force_limit_n),
        })
    }

    /// The skill's energy tank: the one trained with it, or [`fallback_tank`].
    pub fn tank(&self) -> TankParams {
        self.meta
            .energy_tank
            .unwrap_or_else(|| fallback_tank(&self.meta))
    }
}

/// How [`Skill::parts`] builds the policy.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PolicyOptions {
    /// Pay the stiffness above its floor from the energy tank ([`crate::robot::passivity`]);
    /// on by default.
    pub energy_tank: bool,
    /// The controller's period, s (the tank integrates power over it).
    pub control_period_s: f64,
}

impl Default for PolicyOptions {
    fn default() -> Self {
        Self {
            energy_tank: true,
            control_period_s: 1e-3,
        }
    }
}

/// The learned reference on a given plan: each tick, the plan at the arm's phase plus
/// the lead its partner's push opens ([`PhaseReference`], the module docs of
/// [`crate::phase_reference`]). A reset where the plan was planned from starts at phase 0;
/// a reset anywhere else (the arm was put elsewhere before a new plan came) follows a
/// path that joins the plan from there, so the reference never jumps. Allocation-free
/// between resets.
pub struct PlanFollower {
    plan: Vec<Vector3<f64>>,
    planned_from: Vector3<f64>,
    phase: PhaseReference,
}

impl PlanFollower {
    /// Follows `plan` (base frame, m), planned from `planned_from`, with `gate`.
    pub fn new(plan: &[Vector3<f64>], planned_from: Vector3<f64>, gate: PhaseGate) -> Self {
        let plan = if plan.is_empty() {
            vec![planned_from]
        } else {
            plan.to_vec()
        };
        Self {
            phase: PhaseReference::new(&plan, gate),
            plan,
            planned_from,
        }
    }

    /// The followed points (base frame, m, every [`crate::phase_reference::ARC_STEP_M`]
    /// of its length).
    pub fn points(&self) -> &[Vector3<f64>] {
        self.phase.points()
    }

    /// The arm's phase on the plan, m along it.
    pub fn phase_m(&self) -> f64 {
        self.phase.phase_m()
    }
}

impl ReferenceSource for PlanFollower {
    fn reset(&mut self, x0: &Vector3<f64>) {
        if *x0 == self.planned_from {
            self.phase.restart(None);
        } else {
            let mut joined = Vec::with_capacity(self.plan.len() + 1);
            joined.push(*x0);
            joined.extend_from_slice(&self.plan);
            self.phase.restart(Some(&joined));
        }
    }

    fn next_reference(
        &mut self,
        x: &Vector3<f64>,
        f_e: &Vector3<f64>,
        _time_s: f64,
        _dt_s: f64,
    ) -> Vector3<f64> {
        self.phase.next(x, f_e)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::recording::{RecordingSample, RecordingSidecar, transport_scene};

    const K_TEACHER: f64 = 200.0;
    /// The synthetic teacher's gate: up to 4 cm ahead, fully open from a 2 N push.
    const TEACHER_GATE: PhaseGate = PhaseGate {
        lead_m: 0.04,
        full_push_n: 2.0,
    };
    /// The partner's push along the path at the reach's peak speed, N.
    const PEAK_PUSH_N: f64 = 4.0;

    fn minimum_jerk(u: f64) -> (f64, f64) {
        let u = u.clamp(0.0, 1.0);
        (
            u * u * u * (10.0 + u * (-15.0 + 6.0 * u)),
            30.0 * u * u * (1.0 - u) * (1.0 - u),
        )
    }

    /// A straight minimum-jerk reach from `start` to `goal` in `duration` s at 100 Hz,
    /// held 1 s at each end, with a partner whose push along the path grows with the speed
    /// (`PEAK_PUSH_N` at the peak) and a teacher who is a spring of `K_TEACHER`
    /// (critically damped for a unit mass) towards the path as far ahead along it as
    /// `TEACHER_GATE` opens for that push.
    fn recording(name: &str, start: Vector3<f64>, goal: Vector3<f64>, duration: f64) -> Recording {
        let total = duration + 2.0;
        let position = |t: f64| start + (goal - start) * minimum_jerk((t - 1.0) / duration).0;
        let samples: Vec<RecordingSample> = (0..=(total * 100.0) as usize)
            .map(|k| {
                let t = k as f64 * 0.01;
                let x = position(t);
                let speed = minimum_jerk((t - 1.0) / duration).1 / duration;
                let xd = (goal - start) * speed;
                let push = PEAK_PUSH_N * speed * duration / 1.875;
                let f_e = (goal - start).normalize() * push;
                let lead = TEACHER_GATE.lead_m(push).min((goal - x).norm());
                let ahead = x + (goal - start).normalize() * lead;
                let f_teacher = (ahead - x) * K_TEACHER - xd * (2.0 * K_TEACHER.sqrt());
                RecordingSample {
                    t_s: t,
                    x: x.into(),
                    xd: xd.into(),
                    f_e: f_e.into(),
                    f_teacher: f_teacher.into(),
                    ..RecordingSample::default()
                }
            })
            .collect();
        Recording {
            sidecar: RecordingSidecar {
                format_version: 1,
                name: name.into(),
                rate_hz: 100.0,
                joints: 0,
                mode: "zero-gravity".into(),
                source: "script".into(),
                samples: samples.len(),
                duration_s: total,
                scene: TaskScene {
                    start_m: start.into(),
                    goal_m: goal.into(),
                    ..TaskScene::default()
                },
                columns: Vec::new(),
            },
            samples,
        }
    }

    fn trained() -> (Skill, SkillReport) {
        let goal = Vector3::new(0.45, 0.3, 0.2);
        let recordings: Vec<Recording> = (0..6)
            .map(|i| {
                let a = std::f64::consts::TAU * i as f64 / 6.0;
                let start = Vector3::new(0.45 + 0.03 * a.cos(), -0.3, 0.2 + 0.03 * a.sin());
                recording(&format!("r{i}"), start, goal, 4.0)
            })
            .collect();
        let mut options = SkillOptions::default();
        options.stiffness.steps = 600;
        train_skill(&recordings, &options, |_, _, _| {}).unwrap()
    }

    /// Trained on recordings made by a known spring teacher, the skill explains the
    /// teacher's force with a leading reference and a stiffness of the teacher's size,
    /// plans back to the demonstrated path, and its learned-avoid plan keeps out of a
    /// safety sphere on the path.
    #[test]
    fn a_skill_learned_from_a_spring_teacher_recovers_it_and_plans_around_obstacles() {
        let (skill, report) = trained();
        assert_eq!(report.demos, 6);
        assert!(report.motion_mean_error_m < 0.02, "{report:?}");
        // The gate and stiffness are the generating teacher's (measured: lead 4.0 cm,
        // 204 N/m mean, the recordings 0.02 mm from their plans). Before the takes were
        // fitted on the plan's clock the plans ran off the teacher's line and the fit
        // traded stiffness for lead: 6.5 cm and 119 N/m.
        assert!(
            (report.lead_m - TEACHER_GATE.lead_m).abs() <= 0.0051,
            "lead {}: {report:?}",
            report.lead_m
        );
        assert!(report.path_mean_error_m < 1e-3, "{report:?}");
        assert!(
            report.full_push_n >= 0.7 && report.full_push_n <= 5.6,
            "full push {}",
            report.full_push_n
        );
        assert!(
            (report.stiffness_mean_n_per_m / K_TEACHER - 1.0).abs() < 0.2,
            "{report:?}"
        );
        assert!(report.stiffness_nmse < 0.1, "{report:?}");
        // The diagonal model frame is a rotation.
        let r = skill.rotation();
        assert!((r * r.transpose() - Matrix3::identity()).norm() < 1e-9);
        assert!((r.determinant() - 1.0).abs() < 1e-9);

        let scene = transport_scene();
        let start = Vector3::from(scene.start_m);
        let nominal = skill
            .plan(&PlanRequest::from_scene(&scene, start, false))
            .unwrap();
        let avoid = skill
            .plan(&PlanRequest::from_scene(&scene, start, true))
            .unwrap();
        let obstacle = &scene.obstacles[0];
        let centre = Vector3::from(obstacle.center_m);
        assert!(
            clearance(&nominal, &centre, obstacle.safety_radius_m) < 0.0,
            "the nominal plan crosses"
        );
        assert!(
            avoid.min_clearance.unwrap() >= 0.0,
            "{:?}",
            avoid.min_clearance
        );
        assert_eq!(avoid.obstacles[0].wrap_points.len(), WRAP_ANGLES_DEG.len());
        // An obstacle 2 cm above the path: the plan passes below its centre, and the wrap
        // goes round at the side, never under (the arm is above its tip).
        let mut raised = scene.clone();
        raised.obstacles[0].center_m[2] += 0.02;
        let raised_centre = Vector3::from(raised.obstacles[0].center_m);
        let around = skill
            .plan(&PlanRequest::from_scene(&raised, start, true))
            .unwrap();
        let wraps = &around.obstacles[0].wrap_points;
        assert_eq!(wraps.len(), WRAP_ANGLES_DEG.len());
        for w in wraps {
            assert!(
                w[2] >= raised_centre.z - 0.2 * obstacle.safety_radius_m,
                "wrap point {w:?} under the centre {raised_centre}"
            );
        }
        // 2 cm below the path: round at the side again, never over (the carried object
        // hangs below the tip).
        let mut lowered = scene.clone();
        lowered.obstacles[0].center_m[2] -= 0.02;
        let lowered_centre = Vector3::from(lowered.obstacles[0].center_m);
        let around = skill
            .plan(&PlanRequest::from_scene(&lowered, start, true))
            .unwrap();
        for w in &around.obstacles[0].wrap_points {
            assert!(
                w[2] <= lowered_centre.z + 0.2 * obstacle.safety_radius_m,
                "wrap point {w:?} over the centre {lowered_centre}"
            );
        }
        for plan in [&nominal, &avoid] {
            let end = plan_point(plan, plan.trajectory.len() - 1);
            assert!(
                (end - Vector3::from(scene.goal_m)).norm() < 5e-3,
                "ends at {end}"
            );
        }
    }

    /// Without a push the planned reference is the arm's own place on the plan (the arm
    /// waits); a push along the path opens the skill's lead; a push back opens none.
    #[test]
    fn the_planned_reference_waits_without_a_push_and_leads_with_one() {
        let (mut skill, _) = trained();
        skill.meta.lead_m = 0.04;
        skill.meta.full_push_n = 2.0;

        let scene = TaskScene {
            start_m: [0.45, -0.3, 0.2],
            goal_m: [0.45, 0.3, 0.2],
            ..TaskScene::default()
        };
        let x0 = Vector3::new(0.45, -0.3, 0.2);
        let plan = skill.plan_points_from(&scene, x0, false).unwrap();
        let mut reference = PlanFollower::new(&plan, x0, skill.meta.gate());
        reference.reset(&x0);
        let points = reference.points().to_vec();
        let none = Vector3::zeros();
        for _ in 0..1000 {
            let x_r = reference.next_reference(&x0, &none, 0.0, 0.001);
            assert!((x_r - x0).norm() < 1e-9, "{x_r} vs {x0}");
        }
        let toward = (points[20] - points[0]).normalize();
        let back = reference.next_reference(&x0, &(toward * -5.0), 0.0, 0.001);
        assert!((back - x0).norm() < 1e-9, "{back}");
        let half = reference.next_reference(&x0, &(toward * 1.0), 0.0, 0.001);
        assert!(
            (half - points[10]).norm() < 1e-9,
            "{half} vs {}",
            points[10]
        );
        let full = reference.next_reference(&x0, &(toward * 7.0), 0.0, 0.001);
        assert!(
            (full - points[20]).norm() < 1e-9,
            "{full} vs {}",
            points[20]
        );
    }

    /// The training outcome of three takes that `check_trained` keeps.
    fn trusted_report() -> SkillReport {
        SkillReport {
            demos: 3,
            samples: 300,
            motion_seconds: 1.0,
            motion_final_loss: 0.01,
            motion_mean_error_m: 0.01,
            path_mean_error_m: 0.006,
            lead_m: 0.05,
            full_push_n: 1.0,
            stiffness_seconds: 1.0,
            stiffness_nmse: 0.04,
            stiffness_mean_n_per_m: 45.0,
            stiffness_min_n_per_m: 25.0,
            stiffness_max_n_per_m: 300.0,
            mean_push_n: 0.3,
            demo_dissipated_max_j: 0.1,
            demo_injected_rise_max_j: 0.01,
        }
    }

    /// A plan for the skill's own scene that leaves the recordings is refused, with the
    /// distance and where the recordings end (the three key takes at the keyboard's 0.1
    /// m/s ended 3.6-4.4 cm short of the goal, and their plan from the start swung 47 cm
    /// away before it came back: 3368 limiter clips in `sim --headless`).
    #[test]
    fn a_plan_that_strays_from_the_recordings_is_refused() {
        let report = trusted_report();
        let names: Vec<String> = ["a", "b", "c"].map(String::from).to_vec();
        let plan = |largest_m| ScenePlanExcursion {
            largest_m,
            farthest_end_m: 0.044,
        };
        let err = check_trained(&names, &report, &[0.006; 3], &plan(0.47))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("a, b, c") && err.contains("strays 47.0 cm") && err.contains("4.4 cm"),
            "{err}"
        );
        assert!(check_trained(&names, &report, &[0.006; 3], &plan(0.025)).is_ok());
    }

    /// A poor fit is refused with the session's mistake: no partner push along the
    /// motion, or a teacher whom no lead explains, who kept their own pace against the
    /// push (the user teaching as the teacher with H's virtual partner: force error 0.83,
    /// lead 0, measured in the headless app); other poor fits keep the general advice.
    #[test]
    fn takes_no_lead_explains_are_refused_with_the_sessions_mistake() {
        let names: Vec<String> = ["a", "b", "c"].map(String::from).to_vec();
        let plan = ScenePlanExcursion {
            largest_m: 0.01,
            farthest_end_m: 0.01,
        };
        let refusal = |lead_m: f64, mean_push_n: f64| {
            let report = SkillReport {
                lead_m,
                full_push_n: 0.5,
                stiffness_nmse: 0.83,
                mean_push_n,
                ..trusted_report()
            };
            check_trained(&names, &report, &[0.006; 3], &plan)
                .unwrap_err()
                .to_string()
        };
        let own_pace = refusal(0.0, 0.4);
        assert!(
            own_pace.contains("own pace") && own_pace.contains("Tab, then H"),
            "{own_pace}"
        );
        // Without a push every gate fits alike; whatever lead the tie gives, the
        // refusal names the missing push.
        for lead_m in [0.0, 0.05, MAX_LEAD_M] {
            let no_push = refusal(lead_m, 0.01);
            assert!(
                no_push.contains("no partner push") && no_push.contains("Tab, then H"),
                "{no_push}"
            );
        }
        let poor = refusal(0.05, 0.4);
        assert!(
            poor.contains("not explained by the partner's push") && !poor.contains("own pace"),
            "{poor}"
        );
    }

    #[test]
    fn loading_names_the_missing_or_bad_file() {
        let dir = crate::fsutil::scratch_dir("skill-load").unwrap();
        let err = Skill::load(&dir).unwrap_err().to_string();
        assert!(err.contains("skill.json"), "{err}");
        std::fs::write(
            dir.join("skill.json"),
            "{\"format_version\": 3,\n \"lead_m\": \"x\"}",
        )
        .unwrap();
        let err = Skill::load(&dir).unwrap_err().to_string();
        assert!(
            err.contains("skill.json") && err.contains("line 2"),
            "{err}"
        );
        std::fs::write(dir.join("skill.json"), "{\"format_version\": 1}").unwrap();
        let err = Skill::load(&dir).unwrap_err().to_string();
        assert!(
            err.contains("format_version 1") && err.contains("retrain"),
            "{err}"
        );
        assert!(matches!(
            train_skill(&[], &SkillOptions::default(), |_, _, _| {}),
            Err(SkillError::NoRecordings)
        ));
    }
}
