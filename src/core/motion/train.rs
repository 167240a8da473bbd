//! Training the flow on demonstrations (AdamW from candle), and the loss candidates.
//!
//! The loss is not stated in the paper (docs/method.md#training-loss, our reading). Selectable:
//!
//! - [`LossKind::Path`] (default): the path without the timing, then the timing along
//!   the latent rays. A sample `x_k` of demo `n` gets its phase on the demo's latent ray,
//!   `c_k = <G(x_k), y0> / |y0|^2` clipped to `[0, 1]` (`y0 = G(x_0)`), and the rollout
//!   point at that phase, `G^{-1}(c_k y0)`, is fitted to `x_k`; the gradient flows through
//!   `c_k` too. Since the clock does not shape the paths, `G` need not bend them to fit
//!   the timing, as it must under the trajectory loss. The timing is fitted along the rays
//!   by a clock term ([`TrainConfig::clock_weight`], `c_k` against the latent clock at
//!   `t_k`) and a velocity term ([`TrainConfig::path_velocity_weight`], the latent law run
//!   on from `c_k` to the next sample's time, against the demonstrated velocity; without it
//!   the reproductions' speed peaked at up to 2.2 x the demos'). The phases only mean
//!   something once the rays follow the demonstrations, so the first
//!   [`TrainConfig::path_warmup`] of the steps are trajectory steps (without it GShape's
//!   rays took short cuts); [`TrainConfig::path_step_share`] below 1 keeps trajectory steps
//!   interleaved after it (measured worse; README, "Measured").
//! - [`LossKind::Trajectory`], eq. (5) rolled out: `x_hat(t_k) =
//!   G^{-1}(G(x_0) e^{-alpha t_k})` against the demonstration `x_k`, mean squared error in
//!   normalised units over a random mini-batch of samples.
//! - [`LossKind::Latent`], latent straightness: `G(x_k)` against `e^{-alpha t_k} G(x_0)`,
//!   divided by the mean latent start energy `D = mean_n |G(x_0^n)|^2` so that shrinking
//!   `G` does not lower it, plus the anti-collapse guard `(ln(D / D_id))^2`, `D_id` the
//!   value of the identity map.
//! - The original SDS-EF's velocity loss (with its learned speed) is rebuilt in
//!   [`super::reference_ef`].
//! - The latent clock of the trajectory loss: eq. (5)'s `e^{-alpha t}`, or by default the
//!   finite-time law of [`super::latent_scale`] ([`TrainConfig::finite_time`]), under which
//!   the rollouts reach the goal at about the demonstrations' duration.
//! - Optional start-energy constraint (sec. 4.1, Fig. 7), weight `energy_weight`: the
//!   spread of the latent start energies `V_n = 1/2 |G(x_0^n)|^2`,
//!   `mean_n (V_n - mean V)^2 / (mean V)^2`.
//!
//! A naive candle graph costs about 71 ms per full-batch step here
//! (docs/method.md#training-speed), so the
//! gradients of these losses are written by hand ([`LossEngine`], checked against candle
//! autograd in the tests) and computed on two threads; candle's `AdamW` updates one flat
//! parameter tensor. Everything is seeded: the same config gives the same model.
//!
//! Why path matching is the default: like trajectory matching it optimises the reproduced
//! positions themselves, which is what DTW / SEA / final error measure, but without asking
//! the paths to absorb the demonstrations' timing; over the 30 LASA shapes and two seeds it
//! lowered mean DTW from 1.47 to 1.36 mm and SEA from 138.0 to 133.2 mm^2 (both at about
//! 1500 steps), and kept every turn between samples under 6 degrees (README, "Measured").

use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use super::coupling::{FastMath, FeatureSink};
use super::model::{DataInfo, Flow, FlowConfig, ModelError, ModelKind, ModelMeta, MotionModel};
use crate::lasa::LasaShape;

/// A training error.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum TrainError {
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error("invalid training option {field} = {value}: {reason}")]
    BadOption {
        field: &'static str,
        value: String,
        reason: &'static str,
    },
    #[error("training data: {0}")]
    BadData(String),
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    #[error("training diverged at step {step}: loss {loss}")]
    Diverged { step: usize, loss: f64 },
}

/// Which loss drives training.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LossKind {
    Trajectory,
    Latent,
    Path,
}

impl std::str::FromStr for LossKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "trajectory" => Ok(Self::Trajectory),
            "latent" => Ok(Self::Latent),
            "path" => Ok(Self::Path),
            other => Err(format!(
                "unknown loss '{other}': expected trajectory, latent or path"
            )),
        }
    }
}

/// End weight of [`TrainConfig::default`].
pub const DEFAULT_END_WEIGHT: f64 = 0.0;

/// Latent law of [`TrainConfig::default`] ([`TrainConfig::finite_time`]).
pub const DEFAULT_FINITE_TIME: bool = true;

/// Arrival fraction of [`TrainConfig::default`] ([`TrainConfig::arrival_fraction`]).
pub const DEFAULT_ARRIVAL_FRACTION: f64 = 0.95;

fn default_arrival_fraction() -> f64 {
    1.0
}

/// End ratio of [`TrainConfig::default`] ([`TrainConfig::end_ratio`]).
pub const DEFAULT_END_RATIO: f64 = 0.05;

/// Velocity weight of [`TrainConfig::default`].
pub const DEFAULT_VELOCITY_WEIGHT: f64 = 1.0;

/// Bandwidth of the local correction of [`TrainConfig::default`]
/// ([`TrainConfig::local_correction`]), normalised units: 2.7-5.0 mm on the LASA shapes
/// (README, "Local correction").
pub const DEFAULT_LOCAL_CORRECTION: f64 = 0.1;

/// Clock weight of [`TrainConfig::default`] ([`TrainConfig::clock_weight`]).
pub const DEFAULT_CLOCK_WEIGHT: f64 = 1.0;

/// Path warm-up of [`TrainConfig::default`] ([`TrainConfig::path_warmup`]).
pub const DEFAULT_PATH_WARMUP: f64 = 0.3;

/// Share of path steps after the warm-up, [`TrainConfig::default`]
/// ([`TrainConfig::path_step_share`]).
pub const DEFAULT_PATH_STEP_SHARE: f64 = 1.0;

/// Weight of the path loss's velocity term, [`TrainConfig::default`]
/// ([`TrainConfig::path_velocity_weight`]).
pub const DEFAULT_PATH_VELOCITY_WEIGHT: f64 = 0.3;

fn default_path_step_share() -> f64 {
    DEFAULT_PATH_STEP_SHARE
}

/// Onset trimming of [`TrainConfig::default`] (see [`Demos::with_onset`]).
pub const DEFAULT_ONSET_FRACTION: f64 = 0.0;

/// Optimiser steps of [`TrainConfig::default`]: 3000. The number of updates is what the
/// fit gains most from (README, "Measured": 3000 steps of 128 samples beat 1500 of 256, and
/// a larger or deeper flow at the same cost); the tape's vectorised features made the
/// steps cheap enough for 3000 within the 10 s per shape, and with fused multiply-adds they
/// take about half that. 6000 steps keep the reproductions' c_p within 10 % of the demos'
/// on more shapes but twist the field away from the demonstrations, and 6000 steps of 64
/// features generalise worse to held-out starts (README, "Why c_p stays short").
pub const DEFAULT_STEPS: usize = 3000;

/// Feature length scale of [`TrainConfig::default`], normalised units.
pub const DEFAULT_LENGTH_SCALE: f64 = 0.8;

/// Length scale of the swish gates of [`TrainConfig::default`]
/// ([`FlowConfig::gate_length_scale`]), normalised units. Sharper ramps than the cosine
/// features' 0.8 let the translations bend the paths close to the goal, where LASA shapes
/// such as Snake turn about it (README, "Measured").
pub const DEFAULT_GATE_LENGTH_SCALE: f64 = 0.25;

/// Learning rate of [`TrainConfig::default`]: 3e-3, three times the paper's 1e-3. With the
/// sharper gates of [`DEFAULT_GATE_LENGTH_SCALE`] the fit at 3000 steps gains from larger
/// steps up to about 3e-3 and loses a little at 4e-3; a cosine decay from 2e-3 or 3e-3
/// gains less than the constant rate (README, "Measured").
pub const DEFAULT_LR: f64 = 3e-3;

/// Training settings. `Default` is the paper's LASA setting (8 layers, 128 features,
/// AdamW) with this project's path loss, [`DEFAULT_STEPS`] steps, learning rate
/// [`DEFAULT_LR`], gate length scale [`DEFAULT_GATE_LENGTH_SCALE`] and feature length
/// scale 0.8 (the
/// reference's 0.45 gives the same DTW / SEA within 5 % but spiky reproductions near the
/// starts, where `G` has to stretch most; see the README).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    pub flow: FlowConfig,
    pub loss: LossKind,
    /// Weight of the start-energy constraint (0 = off).
    pub energy_weight: f64,
    /// Weight of the velocity term of the trajectory loss (0 = off): the rollout's
    /// velocity from each sample to the next (its difference quotient) against the mean of
    /// the two samples' demonstrated velocities, times `1 / alpha`, squared.
    #[serde(default)]
    pub velocity_weight: f64,
    /// Weight of the clock term of the path loss ([`LossKind::Path`]): the squared
    /// difference between a sample's phase on its latent ray and the latent clock's at
    /// the sample's time.
    #[serde(default)]
    pub clock_weight: f64,
    /// With [`LossKind::Path`]: this share of the steps, first, are trajectory steps (the
    /// phases of the path loss need a `G` whose rays already follow the demonstrations).
    #[serde(default)]
    pub path_warmup: f64,
    /// With [`LossKind::Path`]: after the warm-up, this share of the steps are path steps,
    /// the others trajectory steps, interleaved ([`TrainConfig::loss_at`]).
    #[serde(default = "default_path_step_share")]
    pub path_step_share: f64,
    /// Weight of the velocity term of the path loss (0 = off): from the rollout point at
    /// a sample's phase, the latent law run on to the next sample's time; the difference
    /// quotient against the demonstrated velocity, as in [`TrainConfig::velocity_weight`].
    #[serde(default)]
    pub path_velocity_weight: f64,
    /// Bandwidth of the local correction fitted after training ([`super::correction`]),
    /// normalised units; 0 = none (and absent in older configs).
    #[serde(default)]
    pub local_correction: f64,
    /// Weight of the end term of the trajectory loss (0 = off): per demonstration, the
    /// rollout at its last time against its last sample, squared, mean over demos.
    #[serde(default)]
    pub end_weight: f64,
    /// The finite-time latent law (trajectory loss only): `yd = -alpha (y + eps y / |y|)`
    /// ([`super::latent_scale`]) with `eps = end_ratio / (1 - end_ratio)` times the mean
    /// latent start radius of the untrained flow, so a mean start arrives at the mean demo
    /// duration; false: eq. (4), `yd = -alpha y`, which never arrives (see the README).
    #[serde(default)]
    pub finite_time: bool,
    /// With [`TrainConfig::finite_time`]: a start of the mean latent radius arrives at this
    /// fraction of the mean demo duration (`eps` is `q / (1 - q)` times the mean radius,
    /// `q = end_ratio^fraction`). Below 1 so that the shorter demonstrations of a shape
    /// (LASA's last 5-10 % longer or shorter than the mean) are reached at their own end.
    #[serde(default = "default_arrival_fraction")]
    pub arrival_fraction: f64,
    /// Optimiser steps.
    pub steps: usize,
    /// Samples per mini-batch.
    pub batch: usize,
    pub lr: f64,
    /// How the learning rate moves over the steps (absent in older sidecars: constant).
    #[serde(default)]
    pub lr_schedule: LrSchedule,
    pub weight_decay: f64,
    /// Seed of the mini-batch sampling (the features use `flow.seed`).
    pub seed: u64,
    /// `alpha` is set so that `e^{-alpha T} = end_ratio`, `T` the mean demo duration.
    pub end_ratio: f64,
    /// Use every `stride`-th sample of each demonstration.
    pub stride: usize,
    /// Onset trimming (0 = off): each demonstration's clock starts when its speed first
    /// reaches this share of its peak speed, samples before map to `t = 0` (see
    /// [`Demos::with_onset`]); `alpha` then uses the trimmed durations.
    #[serde(default)]
    pub onset_fraction: f64,
    /// Independent draws trained side by side, the `k`-th with `seed + k` for the batches
    /// and `flow.seed + k` for the features, `threads / draws` threads each; the draw of
    /// lowest [`TrainReport::tail_loss`] is kept (a draw now and then goes astray; README,
    /// "Why c_p stays short"). 1 = one draw.
    #[serde(default = "default_draws")]
    pub draws: usize,
    /// Keep the parameters at the end of the window of [`TAIL_SHARE`] of the steps, in the
    /// second half, whose mean mini-batch loss is lowest, rather than the last step's (a
    /// constant learning rate now and then throws the fit off in its last hundreds of
    /// steps; README, "Why c_p stays short"). Absent in older sidecars: false.
    #[serde(default)]
    pub keep_best: bool,
    /// Gradient guard (0 = off): after [`CLIP_WARMUP_STEPS`] steps, a mini-batch gradient
    /// whose norm exceeds this many times the running mean of the norms seen is scaled down
    /// to that bound (a step off a cliff of the loss otherwise throws the fit out of its
    /// basin; README, "Why c_p stays short"). Absent in older sidecars: off.
    #[serde(default)]
    pub clip_ratio: f64,
    /// Worker threads for the gradient.
    pub threads: usize,
}

/// Steps before the gradient guard ([`TrainConfig::clip_ratio`]) acts, while its running
/// mean of the gradient norms settles.
pub const CLIP_WARMUP_STEPS: usize = 50;

/// The running mean's weight on the newest gradient norm ([`TrainConfig::clip_ratio`]).
const CLIP_NORM_SMOOTHING: f64 = 0.01;

/// The gradient guard of [`TrainConfig::clip_ratio`]: an exponential running mean of the
/// gradient norms (each clipped norm enters as its bound), and the steps it clipped.
#[derive(Debug, Clone)]
struct GradientGuard {
    ratio: f64,
    norm_mean: f64,
    clipped_steps: usize,
}

impl GradientGuard {
    fn new(ratio: f64) -> Self {
        Self {
            ratio,
            norm_mean: 0.0,
            clipped_steps: 0,
        }
    }

    /// Scales `grad` of step `step` down to `ratio` times the running mean of the norms
    /// if it is longer and the warm-up is over; off (`ratio` 0): leaves it.
    fn apply(&mut self, step: usize, grad: &mut [f64]) {
        if self.ratio <= 0.0 {
            return;
        }
        let norm = grad.iter().map(|g| g * g).sum::<f64>().sqrt();
        let bound = self.ratio * self.norm_mean;
        let seen = if step >= CLIP_WARMUP_STEPS && norm > bound {
            grad.iter_mut().for_each(|g| *g *= bound / norm);
            self.clipped_steps += 1;
            bound
        } else {
            norm
        };
        self.norm_mean = if step == 0 {
            seen
        } else {
            self.norm_mean + CLIP_NORM_SMOOTHING * (seen - self.norm_mean)
        };
    }
}

fn default_draws() -> usize {
    1
}

/// Largest [`TrainConfig::draws`].
pub const MAX_DRAWS: usize = 16;

/// The share of the steps in one window of mean mini-batch losses, which ranks the draws
/// ([`TrainConfig::draws`]) and the kept parameters ([`TrainConfig::keep_best`],
/// [`TrainReport::tail_loss`]).
pub const TAIL_SHARE: f64 = 0.05;

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            flow: FlowConfig {
                length_scale: DEFAULT_LENGTH_SCALE,
                gate_length_scale: Some(DEFAULT_GATE_LENGTH_SCALE),
                ..FlowConfig::default()
            },
            loss: LossKind::Path,
            energy_weight: 0.0,
            velocity_weight: DEFAULT_VELOCITY_WEIGHT,
            clock_weight: DEFAULT_CLOCK_WEIGHT,
            path_warmup: DEFAULT_PATH_WARMUP,
            path_step_share: DEFAULT_PATH_STEP_SHARE,
            path_velocity_weight: DEFAULT_PATH_VELOCITY_WEIGHT,
            local_correction: DEFAULT_LOCAL_CORRECTION,
            end_weight: DEFAULT_END_WEIGHT,
            finite_time: DEFAULT_FINITE_TIME,
            arrival_fraction: DEFAULT_ARRIVAL_FRACTION,
            steps: DEFAULT_STEPS,
            batch: 128,
            lr: DEFAULT_LR,
            lr_schedule: LrSchedule::Constant,
            weight_decay: 0.01,
            seed: 0,
            end_ratio: DEFAULT_END_RATIO,
            stride: 1,
            onset_fraction: DEFAULT_ONSET_FRACTION,
            draws: 1,
            keep_best: false,
            clip_ratio: 0.0,
            threads: 2,
        }
    }
}

/// The learning rate over the optimiser steps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LrSchedule {
    /// `lr` at every step.
    #[default]
    Constant,
    /// Cosine decay from `lr` at the first step to [`COSINE_FINAL_FRACTION`] `lr` at the last.
    Cosine,
}

/// The share of `lr` that [`LrSchedule::Cosine`] ends at.
pub const COSINE_FINAL_FRACTION: f64 = 0.01;

impl LrSchedule {
    /// The factor on `lr` at step `step` of `steps`.
    pub fn factor(self, step: usize, steps: usize) -> f64 {
        match self {
            Self::Constant => 1.0,
            Self::Cosine => {
                let progress = step as f64 / (steps.max(2) - 1) as f64;
                let cosine = 0.5 * (1.0 + (std::f64::consts::PI * progress.min(1.0)).cos());
                COSINE_FINAL_FRACTION + (1.0 - COSINE_FINAL_FRACTION) * cosine
            }
        }
    }
}

impl std::str::FromStr for LrSchedule {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "constant" => Ok(Self::Constant),
            "cosine" => Ok(Self::Cosine),
            other => Err(format!(
                "unknown learning-rate schedule '{other}': expected constant or cosine"
            )),
        }
    }
}

/// Largest mini-batch (LASA shapes hold 7000 samples).
pub const MAX_BATCH: usize = 65_536;

impl TrainConfig {
    /// The loss of optimiser step `step`: with [`LossKind::Path`], the trajectory loss
    /// during the warm-up ([`TrainConfig::path_warmup`]) and then on the steps the
    /// interleaving of [`TrainConfig::path_step_share`] leaves to it (step `k` is a path
    /// step when `floor((k + 1) share) > floor(k share)`); otherwise the configured loss.
    pub fn loss_at(&self, step: usize) -> LossKind {
        let share = self.path_step_share;
        let path_step = ((step + 1) as f64 * share).floor() > (step as f64 * share).floor();
        if self.loss == LossKind::Path
            && ((step as f64) < self.path_warmup * self.steps as f64 || !path_step)
        {
            LossKind::Trajectory
        } else {
            self.loss
        }
    }

    pub fn validate(&self) -> Result<(), TrainError> {
        self.flow.validate()?;
        let bad = |field, value: String, reason| {
            Err(TrainError::BadOption {
                field,
                value,
                reason,
            })
        };
        if self.steps == 0 {
            return bad("steps", "0".into(), "must be positive");
        }
        if self.batch == 0 || self.batch > MAX_BATCH {
            return bad(
                "batch",
                self.batch.to_string(),
                "must be between 1 and 65536",
            );
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return bad("lr", self.lr.to_string(), "must be finite and positive");
        }
        if !(self.clip_ratio == 0.0 || (self.clip_ratio.is_finite() && self.clip_ratio > 1.0)) {
            return bad(
                "clip_ratio",
                self.clip_ratio.to_string(),
                "must be 0 (off) or finite and above 1",
            );
        }
        if !(self.weight_decay.is_finite() && self.weight_decay >= 0.0) {
            return bad(
                "weight_decay",
                self.weight_decay.to_string(),
                "must be finite and >= 0",
            );
        }
        if !(self.end_weight.is_finite() && self.end_weight >= 0.0) {
            return bad(
                "end_weight",
                self.end_weight.to_string(),
                "must be finite and >= 0",
            );
        }
        if !(self.velocity_weight.is_finite() && self.velocity_weight >= 0.0) {
            return bad(
                "velocity_weight",
                self.velocity_weight.to_string(),
                "must be finite and >= 0",
            );
        }
        for (field, value) in [
            ("clock_weight", self.clock_weight),
            ("path_velocity_weight", self.path_velocity_weight),
            ("local_correction", self.local_correction),
        ] {
            if !(value.is_finite() && value >= 0.0) {
                return bad(field, value.to_string(), "must be finite and >= 0");
            }
        }
        for (field, value) in [
            ("path_warmup", self.path_warmup),
            ("path_step_share", self.path_step_share),
        ] {
            if !(value.is_finite() && (0.0..=1.0).contains(&value)) {
                return bad(field, value.to_string(), "must lie in [0, 1]");
            }
        }
        if !(self.energy_weight.is_finite() && self.energy_weight >= 0.0) {
            return bad(
                "energy_weight",
                self.energy_weight.to_string(),
                "must be finite and >= 0",
            );
        }
        if !(self.end_ratio.is_finite() && self.end_ratio > 0.0 && self.end_ratio < 1.0) {
            return bad(
                "end_ratio",
                self.end_ratio.to_string(),
                "must lie strictly between 0 and 1",
            );
        }
        if !(self.arrival_fraction.is_finite()
            && self.arrival_fraction > 0.0
            && self.arrival_fraction <= 1.0)
        {
            return bad(
                "arrival_fraction",
                self.arrival_fraction.to_string(),
                "must lie in (0, 1]",
            );
        }
        if self.stride == 0 {
            return bad("stride", "0".into(), "must be positive");
        }
        if self.draws == 0 || self.draws > MAX_DRAWS {
            return bad("draws", self.draws.to_string(), "must be between 1 and 16");
        }
        if !(self.onset_fraction.is_finite() && (0.0..1.0).contains(&self.onset_fraction)) {
            return bad(
                "onset_fraction",
                self.onset_fraction.to_string(),
                "must lie in [0, 1)",
            );
        }
        if self.threads == 0 || self.threads > 64 {
            return bad(
                "threads",
                self.threads.to_string(),
                "must be between 1 and 64",
            );
        }
        Ok(())
    }
}

/// Demonstrations prepared for training: normalised positions and times.
#[derive(Debug, Clone)]
pub struct Demos {
    pub dim: usize,
    /// Goal in data units (mean of the demonstrations' last samples).
    pub goal: Vec<f64>,
    /// Data units per normalised unit: the largest coordinate of `x - goal`.
    pub scale: f64,
    /// Per demo: normalised positions (row-major `n x dim`).
    pub pos: Vec<Vec<f64>>,
    /// Per demo: normalised velocities, 1/s (row-major `n x dim`).
    pub vel: Vec<Vec<f64>>,
    /// Per demo: times, s.
    pub t: Vec<Vec<f64>>,
    pub info: DataInfo,
}

impl Demos {
    /// Prepares N-D demonstrations given in data units: `pos[n]`, `vel[n]` row-major
    /// `len x dim`, `t[n]` in s from 0; every `stride`-th sample is kept.
    pub fn new(
        dim: usize,
        pos: &[Vec<f64>],
        vel: &[Vec<f64>],
        t: &[Vec<f64>],
        stride: usize,
        name: &str,
        path: &str,
    ) -> Result<Self, TrainError> {
        let bad = |s: String| Err(TrainError::BadData(format!("{name}: {s}")));
        if pos.is_empty() {
            return bad("no demonstrations".into());
        }
        if pos.len() != vel.len() || pos.len() != t.len() {
            return bad("positions, velocities and times differ in count".into());
        }
        let mut goal = vec![0.0; dim];
        let mut bbox_min = vec![f64::INFINITY; dim];
        let mut bbox_max = vec![f64::NEG_INFINITY; dim];
        for (n, p) in pos.iter().enumerate() {
            let len = t[n].len();
            if len < 2 || p.len() != len * dim || vel[n].len() != len * dim {
                return bad(format!(
                    "demo {n}: needs at least 2 samples of dimension {dim} in pos, vel and t"
                ));
            }
            if let Some(k) = p
                .iter()
                .chain(&vel[n])
                .chain(&t[n])
                .position(|v| !v.is_finite())
            {
                return bad(format!("demo {n}: value {k} is not finite"));
            }
            for a in 0..dim {
                goal[a] += p[(len - 1) * dim + a] / pos.len() as f64;
            }
            for row in p.chunks_exact(dim) {
                for a in 0..dim {
                    bbox_min[a] = bbox_min[a].min(row[a]);
                    bbox_max[a] = bbox_max[a].max(row[a]);
                }
            }
        }
        let scale = pos
            .iter()
            .flat_map(|p| p.chunks_exact(dim))
            .flat_map(|row| row.iter().zip(&goal).map(|(x, g)| (x - g).abs()))
            .fold(0.0, f64::max);
        if scale <= 0.0 {
            return bad("all samples coincide with the goal".into());
        }
        let goal_ref = &goal;
        let mut npos = Vec::new();
        let mut nvel = Vec::new();
        let mut nt = Vec::new();
        for (n, p) in pos.iter().enumerate() {
            let len = t[n].len();
            let mut keep: Vec<usize> = (0..len).step_by(stride).collect();
            if *keep.last().unwrap() != len - 1 {
                keep.push(len - 1);
            }
            npos.push(
                keep.iter()
                    .flat_map(|&k| (0..dim).map(move |a| (p[k * dim + a] - goal_ref[a]) / scale))
                    .collect(),
            );
            nvel.push(
                keep.iter()
                    .flat_map(|&k| (0..dim).map(move |a| vel[n][k * dim + a] / scale))
                    .collect(),
            );
            nt.push(keep.iter().map(|&k| t[n][k]).collect());
        }
        let duration_s = t.iter().map(|t| t[t.len() - 1]).sum::<f64>() / t.len() as f64;
        if duration_s <= 0.0 {
            return bad("demonstrations have zero duration".into());
        }
        let samples_used = nt.iter().map(Vec::len).max().unwrap_or(0);
        Ok(Self {
            dim,
            goal,
            scale,
            pos: npos,
            vel: nvel,
            t: nt,
            info: DataInfo {
                name: name.to_owned(),
                path: path.to_owned(),
                demos: pos.len(),
                samples_used,
                bbox_min,
                bbox_max,
                duration_s,
            },
        })
    }

    /// The demonstrations of a LASA shape.
    pub fn from_lasa(shape: &LasaShape, stride: usize) -> Result<Self, TrainError> {
        let pos: Vec<Vec<f64>> = shape.demos.iter().map(|d| d.pos_row_major()).collect();
        let vel: Vec<Vec<f64>> = shape.demos.iter().map(|d| d.vel_row_major()).collect();
        let t: Vec<Vec<f64>> = shape.demos.iter().map(|d| d.t.clone()).collect();
        Self::new(
            2,
            &pos,
            &vel,
            &t,
            stride,
            &shape.name,
            &shape.path.display().to_string(),
        )
    }

    /// `alpha` with `e^{-alpha T} = end_ratio`, `T` the mean of the demonstrations' last
    /// times.
    pub fn alpha_for(&self, end_ratio: f64) -> f64 {
        let mean_end = self.t.iter().map(|t| t[t.len() - 1]).sum::<f64>() / self.t.len() as f64;
        -end_ratio.ln() / mean_end
    }

    /// The demonstrations with their rest before the onset trimmed from the clock: with
    /// `t_on` the first time a demo's speed reaches `fraction` of its peak, its times become
    /// `max(0, t - t_on)` (positions unchanged). The motion of eq. (5) is fastest at its
    /// start, so matching a demonstration that starts at rest forces `G` to stretch without
    /// bound at the start, and the fit hooks and loops there; the reference implementation
    /// cuts the slow start off its data for the same reason.
    pub fn with_onset(&self, fraction: f64) -> Demos {
        let mut out = self.clone();
        if fraction <= 0.0 {
            return out;
        }
        let d = self.dim;
        for (n, t) in out.t.iter_mut().enumerate() {
            let speed: Vec<f64> = self.vel[n]
                .chunks_exact(d)
                .map(|v| v.iter().map(|c| c * c).sum::<f64>().sqrt())
                .collect();
            let peak = speed.iter().copied().fold(0.0, f64::max);
            let on = speed
                .iter()
                .position(|&v| v >= fraction * peak)
                .unwrap_or(0);
            let t_on = t[on];
            for tk in t.iter_mut() {
                *tk = (*tk - t_on).max(0.0);
            }
        }
        out
    }

    /// Normalised start points, row-major `demos x dim`.
    pub fn starts(&self) -> Vec<f64> {
        self.pos
            .iter()
            .flat_map(|p| p[..self.dim].to_vec())
            .collect()
    }
}

/// One training sample: demo index and sample index.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Sample {
    pub demo: usize,
    pub k: usize,
}

/// Per-point record of one pass through the layers, for the backward pass.
struct Tape {
    /// Per layer (in the order applied): `z` entering it (`dim`), then `s` (`b_len`),
    /// then `cos`, `sin`, `sigmoid` of the features (`3 m`).
    buf: Vec<f64>,
    stride: usize,
    /// The pass output.
    out: [f64; super::model::MAX_DIM],
}

impl Tape {
    fn new(flow: &Flow) -> Self {
        let m = flow.config.features;
        let d = flow.dim();
        let stride = 2 * d + 3 * m;
        Self {
            buf: vec![0.0; stride * flow.layers.len()],
            stride,
            out: [0.0; super::model::MAX_DIM],
        }
    }
}

/// The tape's share of [`super::coupling::Coupling::st`]: every feature's `cos`, `sin` and
/// `sigmoid`.
struct TapeFeatures<'a> {
    cos: &'a mut [f64],
    sin: &'a mut [f64],
    sigmoid: &'a mut [f64],
}

impl FeatureSink for TapeFeatures<'_> {
    const SIN: bool = true;
    #[inline(always)]
    fn slots(&mut self, start: usize, n: usize) -> Option<[&mut [f64]; 3]> {
        let range = start..start + n;
        Some([
            &mut self.cos[range.clone()],
            &mut self.sin[range.clone()],
            &mut self.sigmoid[range],
        ])
    }
}

/// Runs layer `l` on `z` in place (forward or inverse), recording into `rec`: the
/// features with [`FastMath`] (within a few ulp of the std library's), on the AVX2 and FMA
/// build where the CPU has them.
#[inline]
fn layer_recorded(flow: &Flow, k: usize, z: &mut [f64], rec: &mut [f64], inverse: bool) {
    #[cfg(target_arch = "x86_64")]
    if super::coupling::have_avx2_fma() {
        // SAFETY: the CPU has AVX2 and FMA (checked just above).
        return unsafe { layer_recorded_avx2(flow, k, z, rec, inverse) };
    }
    layer_recorded_with(flow, k, z, rec, inverse);
}

/// [`layer_recorded_with`] compiled for AVX2 and FMA (the same results: `f64::mul_add` is
/// one rounding on every build; a faster feature loop).
///
/// # Safety
/// The CPU must support AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn layer_recorded_avx2(
    flow: &Flow,
    k: usize,
    z: &mut [f64],
    rec: &mut [f64],
    inverse: bool,
) {
    layer_recorded_with(flow, k, z, rec, inverse);
}

/// The body of [`layer_recorded`].
#[inline(always)]
fn layer_recorded_with(flow: &Flow, k: usize, z: &mut [f64], rec: &mut [f64], inverse: bool) {
    let l = &flow.layers[k];
    let d = flow.dim();
    let m = l.phase.len();
    let bl = l.b_len;
    rec[..d].copy_from_slice(&z[..d]);
    let (head, feats) = rec.split_at_mut(2 * d);
    let (cos, rest) = feats.split_at_mut(m);
    let (sin, sigmoid) = rest.split_at_mut(m);
    let mut s = [0.0; super::model::MAX_DIM];
    let mut t = [0.0; super::model::MAX_DIM];
    let mut sink = TapeFeatures { cos, sin, sigmoid };
    l.st::<FastMath, _>(
        &flow.theta,
        &z[l.a_off..l.a_off + l.a_len],
        &mut s,
        &mut t,
        &mut sink,
    );
    head[d..d + bl].copy_from_slice(&s[..bl]);
    l.step(z, &s, &t, inverse);
}

/// Backward through layer `k`: `gz` holds dL/d(layer output) on entry and dL/d(layer input)
/// on exit; `zout` is the layer output; parameter gradients are added to `grad`.
#[inline(always)]
fn layer_backward(
    flow: &Flow,
    k: usize,
    rec: &[f64],
    zout: &[f64],
    gz: &mut [f64],
    grad: &mut [f64],
    inverse: bool,
) {
    let l = &flow.layers[k];
    let d = flow.dim();
    let m = l.phase.len();
    let (al, bl) = (l.a_len, l.b_len);
    let zin = &rec[..d];
    let s = &rec[d..d + bl];
    let cs = &rec[2 * d..2 * d + m];
    let sn = &rec[2 * d + m..2 * d + 2 * m];
    let sg = &rec[2 * d + 2 * m..2 * d + 3 * m];
    let za = &zin[l.a_off..l.a_off + al];
    let mut gs = [0.0; super::model::MAX_DIM];
    let mut gt = [0.0; super::model::MAX_DIM];
    l.step_backward(zin, zout, s, gz, &mut gs, &mut gt, inverse);
    let mut gza = [0.0; super::model::MAX_DIM];
    l.st_backward(&flow.theta, za, [cs, sn, sg], &gs, &gt, grad, &mut gza);
    for q in 0..al {
        gz[l.a_off + q] += gza[q];
    }
}

/// A recorded pass through all layers of `flow` (forward `G` or inverse `G^{-1}`).
fn pass_recorded(flow: &Flow, input: &[f64], tape: &mut Tape, inverse: bool) {
    let d = flow.dim();
    let mut z = [0.0; super::model::MAX_DIM];
    z[..d].copy_from_slice(input);
    let stride = tape.stride;
    let n = flow.layers.len();
    for step in 0..n {
        let k = if inverse { n - 1 - step } else { step };
        let rec = &mut tape.buf[step * stride..(step + 1) * stride];
        layer_recorded(flow, k, &mut z[..d], rec, inverse);
    }
    tape.out[..d].copy_from_slice(&z[..d]);
}

/// Backward through a recorded pass: `g` is dL/d(output) on entry, dL/d(input) on exit;
/// on the AVX2 and FMA build where the CPU has them.
fn pass_backward(flow: &Flow, tape: &Tape, g: &mut [f64], grad: &mut [f64], inverse: bool) {
    #[cfg(target_arch = "x86_64")]
    if super::coupling::have_avx2_fma() {
        // SAFETY: the CPU has AVX2 and FMA (checked just above).
        return unsafe { pass_backward_avx2(flow, tape, g, grad, inverse) };
    }
    pass_backward_with(flow, tape, g, grad, inverse);
}

/// [`pass_backward_with`] compiled for AVX2 and FMA (the same results: it has no fused
/// multiply-adds, and Rust never forms them on its own; a vectorised loop).
///
/// # Safety
/// The CPU must support AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn pass_backward_avx2(
    flow: &Flow,
    tape: &Tape,
    g: &mut [f64],
    grad: &mut [f64],
    inverse: bool,
) {
    pass_backward_with(flow, tape, g, grad, inverse);
}

/// The body of [`pass_backward`].
#[inline(always)]
fn pass_backward_with(flow: &Flow, tape: &Tape, g: &mut [f64], grad: &mut [f64], inverse: bool) {
    let d = flow.dim();
    let n = flow.layers.len();
    let stride = tape.stride;
    for step in (0..n).rev() {
        let k = if inverse { n - 1 - step } else { step };
        let rec = &tape.buf[step * stride..(step + 1) * stride];
        let zout: &[f64] = if step + 1 < n {
            &tape.buf[(step + 1) * stride..(step + 1) * stride + d]
        } else {
            &tape.out[..d]
        };
        layer_backward(flow, k, rec, zout, g, grad, inverse);
    }
}

/// The hand-written loss and gradient of the losses of this module.
pub struct LossEngine<'a> {
    pub flow: &'a Flow,
    pub demos: &'a Demos,
    pub alpha: f64,
    pub loss: LossKind,
    pub energy_weight: f64,
    /// [`TrainConfig::velocity_weight`] (trajectory loss only).
    pub velocity_weight: f64,
    /// [`TrainConfig::clock_weight`] (path loss only).
    pub clock_weight: f64,
    /// [`TrainConfig::path_velocity_weight`] (path loss only).
    pub path_velocity_weight: f64,
    /// [`TrainConfig::end_weight`] (trajectory loss only).
    pub end_weight: f64,
    /// The finite-time law's offset `eps` as a multiple of the mean latent start radius
    /// (trajectory loss only; 0 = eq. 4). `eps` follows the starts' radii during training,
    /// so a start of the mean radius keeps arriving at the same time.
    pub offset_ratio: f64,
    pub threads: usize,
}

impl<'a> LossEngine<'a> {
    /// The engine of training step `step` under `config` (its loss kind, weights and
    /// threads) on `flow` and `demos`.
    pub fn at_step(
        config: &TrainConfig,
        step: usize,
        flow: &'a Flow,
        demos: &'a Demos,
        alpha: f64,
        offset_ratio: f64,
    ) -> Self {
        Self {
            flow,
            demos,
            alpha,
            loss: config.loss_at(step),
            energy_weight: config.energy_weight,
            velocity_weight: config.velocity_weight,
            clock_weight: config.clock_weight,
            path_velocity_weight: config.path_velocity_weight,
            end_weight: config.end_weight,
            offset_ratio,
            threads: config.threads,
        }
    }
}

/// The latent rollout at time `t` from the latent start `y0`: the scale `c` of
/// [`super::latent_scale`], `dc / d|y0|`, `dc / d eps` and `|y0|`.
#[derive(Debug, Clone, Copy)]
struct RolloutScale {
    c: f64,
    dc_dr0: f64,
    dc_deps: f64,
    r0: f64,
}

impl RolloutScale {
    fn at(alpha: f64, eps: f64, y0: &[f64], t: f64) -> Self {
        let r0 = y0.iter().map(|v| v * v).sum::<f64>().sqrt();
        let c = super::latent_scale(alpha, eps, r0, t);
        // c = e + (eps / r0) (e - 1) until arrival, with e = e^{-alpha t}.
        let dc_deps = if eps > 0.0 && r0 > 0.0 && c > 0.0 {
            ((-alpha * t).exp() - 1.0) / r0
        } else {
            0.0
        };
        Self {
            c,
            dc_dr0: super::latent_scale_d_r0(alpha, eps, r0, t),
            dc_deps,
            r0,
        }
    }

    /// Adds `dL/dy0` (through `c` and `r0`) to `gy0` given `g = dL/dy` at `y = c y0`;
    /// returns `dL/d eps`.
    fn add_start_gradient(&self, y0: &[f64], g: &[f64], gy0: &mut [f64]) -> f64 {
        let g_dot_y0 = g.iter().zip(y0).map(|(a, b)| a * b).sum::<f64>();
        let radial = if self.dc_dr0 != 0.0 {
            g_dot_y0 * self.dc_dr0 / self.r0
        } else {
            0.0
        };
        for a in 0..g.len() {
            gy0[a] += self.c * g[a] + radial * y0[a];
        }
        g_dot_y0 * self.dc_deps
    }
}

/// Loss value and its parts.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct LossParts {
    pub total: f64,
    pub fit: f64,
    pub energy: f64,
}

impl LossEngine<'_> {
    /// Loss on `batch` and its gradient with respect to `flow.theta` (written to `grad`).
    pub fn loss_and_grad(&self, batch: &[Sample], grad: &mut [f64]) -> LossParts {
        let flow = self.flow;
        let d = flow.dim();
        let nd = self.demos.pos.len();
        grad.fill(0.0);
        // Latent starts with tapes.
        let mut start_tapes: Vec<Tape> = (0..nd).map(|_| Tape::new(flow)).collect();
        let mut y0 = vec![0.0; nd * d];
        for n in 0..nd {
            pass_recorded(flow, &self.demos.pos[n][..d], &mut start_tapes[n], false);
            y0[n * d..n * d + d].copy_from_slice(&start_tapes[n].out[..d]);
        }
        let radii: Vec<f64> = (0..nd)
            .map(|n| {
                y0[n * d..n * d + d]
                    .iter()
                    .map(|v| v * v)
                    .sum::<f64>()
                    .sqrt()
            })
            .collect();
        // The finite-time law's offset applies to the losses that roll the latent law out.
        let rolled_out = matches!(self.loss, LossKind::Trajectory | LossKind::Path);
        let eps = if rolled_out && self.offset_ratio > 0.0 {
            self.offset_ratio * radii.iter().sum::<f64>() / nd as f64
        } else {
            0.0
        };
        let b = batch.len() as f64;
        let chunk = batch.len().div_ceil(self.threads).max(1);
        let results: Vec<(f64, Vec<f64>, Vec<f64>, f64)> = std::thread::scope(|scope| {
            let handles: Vec<_> = batch
                .chunks(chunk)
                .map(|part| {
                    let y0 = &y0;
                    scope.spawn(move || self.chunk_grad(part, y0, b, eps))
                })
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().expect("gradient worker"))
                .collect()
        });
        let mut fit = 0.0;
        let mut gy0 = vec![0.0; nd * d];
        let mut g_eps = 0.0;
        for (l, g, gy, ge) in &results {
            fit += l;
            g_eps += ge;
            for (a, b) in grad.iter_mut().zip(g) {
                *a += b;
            }
            for (a, b) in gy0.iter_mut().zip(gy) {
                *a += b;
            }
        }
        // Latent loss: fit = N / D plus the guard, N accumulated above (unscaled).
        let norms: Vec<f64> = (0..nd)
            .map(|n| y0[n * d..n * d + d].iter().map(|v| v * v).sum())
            .collect();
        let dmean = norms.iter().sum::<f64>() / nd as f64;
        if self.loss == LossKind::Latent {
            let d_id = (0..nd)
                .map(|n| self.demos.pos[n][..d].iter().map(|v| v * v).sum::<f64>())
                .sum::<f64>()
                / nd as f64;
            let numerator = fit;
            fit = numerator / dmean;
            for g in grad.iter_mut() {
                *g /= dmean;
            }
            let log_ratio = (dmean / d_id).ln();
            fit += log_ratio * log_ratio;
            // dL/dD = -N/D^2 + 2 ln(D/D_id)/D; dD/dy0_n = 2 y0_n / nd.
            let dl_dd = -numerator / (dmean * dmean) + 2.0 * log_ratio / dmean;
            for n in 0..nd {
                for a in 0..d {
                    gy0[n * d + a] =
                        gy0[n * d + a] / dmean + dl_dd * 2.0 * y0[n * d + a] / nd as f64;
                }
            }
        }
        // End term: the rollout at each demo's last time against its last sample.
        if self.end_weight > 0.0 && self.loss == LossKind::Trajectory {
            let end = self.end_term(&y0, eps, grad, &mut gy0, &mut g_eps);
            fit += self.end_weight * end;
        }
        // Start-energy constraint: mean (V_n - Vbar)^2 / Vbar^2.
        let energy = if self.energy_weight > 0.0 && nd > 1 {
            self.start_energy_term(&norms, &y0, &mut gy0)
        } else {
            0.0
        };
        // eps = ratio * mean_n |y0_n|: d eps / d y0_n = ratio y0_n / (|y0_n| nd).
        if eps > 0.0 {
            for n in 0..nd {
                if radii[n] > 0.0 {
                    let k = g_eps * self.offset_ratio / (radii[n] * nd as f64);
                    for a in 0..d {
                        gy0[n * d + a] += k * y0[n * d + a];
                    }
                }
            }
        }
        // Back through G at the starts.
        for n in 0..nd {
            let mut g = [0.0; super::model::MAX_DIM];
            g[..d].copy_from_slice(&gy0[n * d..n * d + d]);
            pass_backward(flow, &start_tapes[n], &mut g[..d], grad, false);
        }
        LossParts {
            total: fit + self.energy_weight * energy,
            fit,
            energy,
        }
    }

    /// The end term of [`Self::loss_and_grad`]: the mean squared distance of the rollout
    /// at each demo's last time from its last sample. Adds `end_weight` times its gradient
    /// to `grad` and, through the rollout's start, to `gy0` and `g_eps`.
    fn end_term(
        &self,
        y0: &[f64],
        eps: f64,
        grad: &mut [f64],
        gy0: &mut [f64],
        g_eps: &mut f64,
    ) -> f64 {
        let flow = self.flow;
        let d = flow.dim();
        let nd = self.demos.pos.len();
        let mut end = 0.0;
        let mut tape = Tape::new(flow);
        for n in 0..nd {
            let (pos, t) = (&self.demos.pos[n], &self.demos.t[n]);
            let last = t.len() - 1;
            let y0n = &y0[n * d..n * d + d];
            let scale = RolloutScale::at(self.alpha, eps, y0n, t[last]);
            let mut y = [0.0; super::model::MAX_DIM];
            for a in 0..d {
                y[a] = y0n[a] * scale.c;
            }
            pass_recorded(flow, &y[..d], &mut tape, true);
            let mut g = [0.0; super::model::MAX_DIM];
            for a in 0..d {
                let r = tape.out[a] - pos[last * d + a];
                end += r * r / nd as f64;
                g[a] = self.end_weight * 2.0 * r / nd as f64;
            }
            pass_backward(flow, &tape, &mut g[..d], grad, true);
            *g_eps += scale.add_start_gradient(y0n, &g[..d], &mut gy0[n * d..n * d + d]);
        }
        end
    }

    /// The start-energy term of [`Self::loss_and_grad`], `mean (V_n - Vbar)^2 / Vbar^2`
    /// with `V_n = |y0_n|^2 / 2` (`norms` holds `|y0_n|^2`); adds `energy_weight` times
    /// its gradient to `gy0`.
    fn start_energy_term(&self, norms: &[f64], y0: &[f64], gy0: &mut [f64]) -> f64 {
        let d = self.flow.dim();
        let nd = self.demos.pos.len();
        let v: Vec<f64> = norms.iter().map(|q| 0.5 * q).collect();
        let vbar = v.iter().sum::<f64>() / nd as f64;
        let spread = v.iter().map(|x| (x - vbar).powi(2)).sum::<f64>() / nd as f64;
        let energy = spread / (vbar * vbar);
        for n in 0..nd {
            let dl_dv = 2.0 * (v[n] - vbar) / nd as f64 / (vbar * vbar)
                - 2.0 * spread / (vbar * vbar * vbar) / nd as f64;
            for a in 0..d {
                // dV_n/dy0_n = y0_n
                gy0[n * d + a] += self.energy_weight * dl_dv * y0[n * d + a];
            }
        }
        energy
    }

    /// The velocity term of sample `s` (see [`TrainConfig::velocity_weight`]): the rollout
    /// at the next sample time (the previous one at a demo's end) through a second pass
    /// (recorded on `next_tape`), the difference quotient from the sample's own rollout
    /// point `x_k` (the caller's pass) against the mean of the two samples' demonstrated
    /// velocities (the derivative at the midpoint, to second order). Adds the neighbour's
    /// gradients to `grad`, `gy0` (this demo's latent start first) and `g_eps`, and
    /// `dL/dx_k` to `g_k`; returns the loss share.
    #[expect(
        clippy::too_many_arguments,
        reason = "the sample, its rollout point, the neighbour's tape, its latent start, the blend, the step and the four gradients it adds to are separate"
    )]
    fn velocity_term(
        &self,
        s: &Sample,
        x_k: &[f64],
        next_tape: &mut Tape,
        y0n: &[f64],
        b: f64,
        eps: f64,
        grad: &mut [f64],
        gy0: &mut [f64],
        g_eps: &mut f64,
        g_k: &mut [f64],
    ) -> f64 {
        let flow = self.flow;
        let d = flow.dim();
        let Some((next, span)) = self.neighbour(s) else {
            return 0.0;
        };
        let tape = next_tape;
        let scale = RolloutScale::at(self.alpha, eps, y0n, self.demos.t[s.demo][next]);
        let mut g_next = [0.0; super::model::MAX_DIM];
        let loss = self.velocity_fit(
            s,
            (next, span),
            [self.velocity_weight, b],
            (x_k, scale.c, y0n),
            tape,
            grad,
            g_k,
            &mut g_next[..d],
        );
        *g_eps += scale.add_start_gradient(y0n, &g_next[..d], &mut gy0[..d]);
        loss
    }

    /// The sample after `s` in its demonstration (the one before at its end) and the time
    /// from `s` to it; `None` if no time passes.
    fn neighbour(&self, s: &Sample) -> Option<(usize, f64)> {
        let t = &self.demos.t[s.demo];
        let next = if s.k + 1 < t.len() {
            s.k + 1
        } else {
            s.k.saturating_sub(1)
        };
        let span = t[next] - t[s.k];
        (span != 0.0).then_some((next, span))
    }

    /// The fit both velocity terms share: the rollout point `to = G^{-1}(c y0)` (a pass
    /// recorded on `tape`), the difference quotient `(to - from) / span` against the mean
    /// of the demonstrated velocities at samples `s` and `next`, squared, times `weight /
    /// alpha^2`, over the batch size `b`. Subtracts `dL/d to` from `g_from`, adds the
    /// parameters' share to `grad` and writes `dL/d(c y0)` to `g_to`; returns the loss.
    #[expect(
        clippy::too_many_arguments,
        reason = "the sample, its neighbour, the weights, the two ends, a tape and three gradients"
    )]
    fn velocity_fit(
        &self,
        s: &Sample,
        (next, span): (usize, f64),
        [weight, b]: [f64; 2],
        (from, c, y0n): (&[f64], f64, &[f64]),
        tape: &mut Tape,
        grad: &mut [f64],
        g_from: &mut [f64],
        g_to: &mut [f64],
    ) -> f64 {
        let flow = self.flow;
        let d = flow.dim();
        let mut y = [0.0; super::model::MAX_DIM];
        for a in 0..d {
            y[a] = y0n[a] * c;
        }
        pass_recorded(flow, &y[..d], tape, true);
        let to = &tape.out[..d];
        let vel = &self.demos.vel[s.demo];
        let w = weight / (self.alpha * self.alpha);
        let mut loss = 0.0;
        for a in 0..d {
            let demonstrated = 0.5 * (vel[s.k * d + a] + vel[next * d + a]);
            let r = (to[a] - from[a]) / span - demonstrated;
            loss += w * r * r / b;
            g_to[a] = 2.0 * w * r / b / span;
            g_from[a] -= g_to[a];
        }
        pass_backward(flow, tape, g_to, grad, true);
        loss
    }

    /// The path loss of sample `s`: its phase on its demo's latent ray, `c = <G(x), y0> /
    /// |y0|^2` clipped to `[0, 1]`, the rollout point `G^{-1}(c y0)` against `x` (squared),
    /// plus `clock_weight` times `(c - c(t))^2`, `c(t)` the latent clock
    /// ([`super::latent_scale`]), plus the velocity term of [`Self::phase_velocity_term`].
    /// The first term fits the path whatever the timing; the others fit the timing along
    /// the ray. The tapes record the pass at `x`, at `c` and ahead of `c`. Adds the
    /// gradients to `grad`, `gy0` (this demo's start) and `g_eps`; returns the loss share.
    #[expect(
        clippy::too_many_arguments,
        reason = "the sample, its latent start, the blend, the offset, three tapes and three gradients"
    )]
    fn path_sample(
        &self,
        s: &Sample,
        y0n: &[f64],
        b: f64,
        eps: f64,
        tapes: [&mut Tape; 3],
        grad: &mut [f64],
        gy0: &mut [f64],
        g_eps: &mut f64,
    ) -> f64 {
        let flow = self.flow;
        let d = flow.dim();
        let [fwd, inv, ahead] = tapes;
        let r0sq = y0n.iter().map(|v| v * v).sum::<f64>();
        if r0sq <= 0.0 {
            return 0.0;
        }
        let x = &self.demos.pos[s.demo][s.k * d..s.k * d + d];
        let t = self.demos.t[s.demo][s.k];
        pass_recorded(flow, x, fwd, false);
        let raw = fwd.out[..d]
            .iter()
            .zip(y0n)
            .map(|(a, b)| a * b)
            .sum::<f64>()
            / r0sq;
        let c = raw.clamp(0.0, 1.0);
        let mut y = [0.0; super::model::MAX_DIM];
        for a in 0..d {
            y[a] = y0n[a] * c;
        }
        pass_recorded(flow, &y[..d], inv, true);
        let mut loss = 0.0;
        let mut g = [0.0; super::model::MAX_DIM];
        for a in 0..d {
            let r = inv.out[a] - x[a];
            loss += r * r / b;
            g[a] = 2.0 * r / b;
        }
        let unclipped = raw > 0.0 && raw < 1.0;
        let mut g_raw = 0.0;
        if self.path_velocity_weight > 0.0 {
            loss += self.phase_velocity_term(
                s, c, unclipped, y0n, b, eps, &inv.out, ahead, grad, gy0, g_eps, &mut g, &mut g_raw,
            );
        }
        pass_backward(flow, inv, &mut g[..d], grad, true);
        // y = c y0: dL/dy0 += c g; dL/dc = <g, y0> while c is not clipped.
        for a in 0..d {
            gy0[a] += c * g[a];
        }
        if unclipped {
            g_raw += g[..d].iter().zip(y0n).map(|(a, b)| a * b).sum::<f64>();
        }
        // The clock term.
        if self.clock_weight > 0.0 {
            let clock = RolloutScale::at(self.alpha, eps, y0n, t);
            let e = raw - clock.c;
            loss += self.clock_weight * e * e / b;
            let ge = 2.0 * self.clock_weight * e / b;
            g_raw += ge;
            // d(-c(t))/dy0 through r0 and eps.
            let k = -ge * clock.dc_dr0 / clock.r0;
            if clock.dc_dr0 != 0.0 {
                for a in 0..d {
                    gy0[a] += k * y0n[a];
                }
            }
            *g_eps += -ge * clock.dc_deps;
        }
        // raw = <G(x), y0> / |y0|^2.
        let mut gyk = [0.0; super::model::MAX_DIM];
        for a in 0..d {
            gyk[a] = g_raw * y0n[a] / r0sq;
            gy0[a] += g_raw * (fwd.out[a] - 2.0 * raw * y0n[a]) / r0sq;
        }
        pass_backward(flow, fwd, &mut gyk[..d], grad, false);
        loss
    }

    /// The velocity term of the path loss: from the rollout point at the sample's phase
    /// `c` (`x_c`), the latent law runs on for the time to the next sample (to phase `c'`,
    /// through a pass recorded on `ahead`), and the difference quotient is fitted to the
    /// mean of the two samples' demonstrated velocities, times `1 / alpha`, squared,
    /// weighted by `path_velocity_weight`. Adds `dL/dx_c` to `g_c`, `dL/dc` to `g_c_phase`
    /// (when `c` is not clipped) and the rest to `grad`, `gy0` and `g_eps`.
    #[expect(
        clippy::too_many_arguments,
        reason = "the sample, its phase, the rollout point, a tape and the gradients it adds to"
    )]
    fn phase_velocity_term(
        &self,
        s: &Sample,
        c: f64,
        unclipped: bool,
        y0n: &[f64],
        b: f64,
        eps: f64,
        x_c: &[f64],
        ahead: &mut Tape,
        grad: &mut [f64],
        gy0: &mut [f64],
        g_eps: &mut f64,
        g_c: &mut [f64],
        g_c_phase: &mut f64,
    ) -> f64 {
        let flow = self.flow;
        let d = flow.dim();
        // `path_sample` only calls this with `|y0| > 0`.
        let r0 = y0n.iter().map(|v| v * v).sum::<f64>().sqrt();
        let Some((next, span)) = self.neighbour(s) else {
            return 0.0;
        };
        // |y| = c r0 runs to ((c r0 + eps) e - eps): c' = c e + (eps / r0) (e - 1).
        let e = (-self.alpha * span).exp();
        let q = eps / r0;
        let ahead_raw = c * e + q * (e - 1.0);
        let c_ahead = ahead_raw.max(0.0);
        let mut g_ahead = [0.0; super::model::MAX_DIM];
        let loss = self.velocity_fit(
            s,
            (next, span),
            [self.path_velocity_weight, b],
            (x_c, c_ahead, y0n),
            ahead,
            grad,
            g_c,
            &mut g_ahead[..d],
        );
        let g_dot_y0 = g_ahead[..d]
            .iter()
            .zip(y0n)
            .map(|(a, b)| a * b)
            .sum::<f64>();
        for a in 0..d {
            gy0[a] += c_ahead * g_ahead[a];
        }
        if ahead_raw > 0.0 {
            if unclipped {
                *g_c_phase += g_dot_y0 * e;
            }
            // dc'/dr0 = -eps (e - 1) / r0^2, dr0/dy0 = y0 / r0; dc'/d eps = (e - 1) / r0.
            let k = -g_dot_y0 * eps * (e - 1.0) / (r0 * r0 * r0);
            for a in 0..d {
                gy0[a] += k * y0n[a];
            }
            *g_eps += g_dot_y0 * (e - 1.0) / r0;
        }
        loss
    }

    /// Fit loss and gradients of one share of the batch: (loss, d/dtheta, d/dy0, d/d eps).
    fn chunk_grad(
        &self,
        part: &[Sample],
        y0: &[f64],
        b: f64,
        eps: f64,
    ) -> (f64, Vec<f64>, Vec<f64>, f64) {
        let flow = self.flow;
        let d = flow.dim();
        let mut grad = vec![0.0; flow.theta.len()];
        let mut gy0 = vec![0.0; y0.len()];
        let mut tape = Tape::new(flow);
        // The velocity term's second pass, at the neighbouring sample.
        let mut next_tape = Tape::new(flow);
        // The path loss's velocity term's pass, ahead of the sample's phase.
        let mut ahead_tape = Tape::new(flow);
        let mut loss = 0.0;
        let mut g_eps = 0.0;
        for s in part {
            let x = &self.demos.pos[s.demo][s.k * d..s.k * d + d];
            let t = self.demos.t[s.demo][s.k];
            let decay = (-self.alpha * t).exp();
            let y0n = &y0[s.demo * d..s.demo * d + d];
            let mut g = [0.0; super::model::MAX_DIM];
            match self.loss {
                LossKind::Trajectory => {
                    let scale = RolloutScale::at(self.alpha, eps, y0n, t);
                    let mut y = [0.0; super::model::MAX_DIM];
                    for a in 0..d {
                        y[a] = y0n[a] * scale.c;
                    }
                    pass_recorded(flow, &y[..d], &mut tape, true);
                    for a in 0..d {
                        let r = tape.out[a] - x[a];
                        loss += r * r / b;
                        g[a] = 2.0 * r / b;
                    }
                    if self.velocity_weight > 0.0 {
                        loss += self.velocity_term(
                            s,
                            &tape.out[..d],
                            &mut next_tape,
                            y0n,
                            b,
                            eps,
                            &mut grad,
                            &mut gy0[s.demo * d..],
                            &mut g_eps,
                            &mut g[..d],
                        );
                    }
                    pass_backward(flow, &tape, &mut g[..d], &mut grad, true);
                    g_eps += scale.add_start_gradient(
                        y0n,
                        &g[..d],
                        &mut gy0[s.demo * d..s.demo * d + d],
                    );
                }
                LossKind::Path => {
                    loss += self.path_sample(
                        s,
                        y0n,
                        b,
                        eps,
                        [&mut tape, &mut next_tape, &mut ahead_tape],
                        &mut grad,
                        &mut gy0[s.demo * d..s.demo * d + d],
                        &mut g_eps,
                    );
                }
                LossKind::Latent => {
                    pass_recorded(flow, x, &mut tape, false);
                    for a in 0..d {
                        let r = tape.out[a] - decay * y0n[a];
                        loss += r * r / b;
                        g[a] = 2.0 * r / b;
                        gy0[s.demo * d + a] -= decay * g[a];
                    }
                    pass_backward(flow, &tape, &mut g[..d], &mut grad, false);
                }
            }
        }
        (loss, grad, gy0, g_eps)
    }
}

/// Outcome of a training run.
#[derive(Debug, Clone, Serialize)]
pub struct TrainReport {
    pub steps: usize,
    pub final_loss: f64,
    pub seconds: f64,
    /// `trajectory`, `latent` or `velocity`.
    pub loss: String,
    /// The mean mini-batch loss over the window of [`TAIL_SHARE`] of the steps at whose end
    /// the parameters were kept ([`TrainConfig::keep_best`]; else the last window), of the
    /// draw kept ([`TrainConfig::draws`]); the rebuilt reference SDS-EF: its best epoch's.
    pub tail_loss: f64,
    /// Steps whose gradient the guard scaled down ([`TrainConfig::clip_ratio`]).
    pub clipped_steps: usize,
}

/// Draws the mini-batch of step `step` (uniform over all samples of all demos).
pub fn sample_batch(demos: &Demos, batch: usize, rng: &mut impl Rng) -> Vec<Sample> {
    (0..batch)
        .map(|_| {
            let demo = rng.random_range(0..demos.pos.len());
            let k = rng.random_range(0..demos.t[demo].len());
            Sample { demo, k }
        })
        .collect()
}

/// The mean latent radius `mean_n |G(x0_n)|` of the demonstrations' starts. With
/// [`TrainConfig::finite_time`] the latent offset is `end_ratio / (1 - end_ratio)` times it,
/// so that under [`super::latent_scale`] a start of the mean radius arrives when eq. (5)
/// would have shrunk it to `end_ratio` (the mean demo duration).
pub fn mean_start_radius(flow: &Flow, demos: &Demos) -> f64 {
    let d = demos.dim;
    let mut tape = Tape::new(flow);
    demos
        .pos
        .iter()
        .map(|p| {
            pass_recorded(flow, &p[..d], &mut tape, false);
            tape.out[..d].iter().map(|v| v * v).sum::<f64>().sqrt()
        })
        .sum::<f64>()
        / demos.pos.len() as f64
}

/// Trains the modified SDS-EF on `demos`. `progress(step, loss)` is called after every step
/// (of the first draw, with [`TrainConfig::draws`]).
pub fn train(
    demos: &Demos,
    config: &TrainConfig,
    mut progress: impl FnMut(usize, f64),
) -> Result<(MotionModel, TrainReport), TrainError> {
    config.validate()?;
    if config.draws == 1 {
        return train_draw(demos, config, progress);
    }
    let started = Instant::now();
    let configs: Vec<TrainConfig> = (0..config.draws as u64)
        .map(|k| TrainConfig {
            flow: FlowConfig {
                seed: config.flow.seed.wrapping_add(k),
                ..config.flow.clone()
            },
            seed: config.seed.wrapping_add(k),
            threads: (config.threads / config.draws).max(1),
            draws: 1,
            ..config.clone()
        })
        .collect();
    let results: Vec<_> = std::thread::scope(|scope| {
        let others: Vec<_> = configs[1..]
            .iter()
            .map(|c| scope.spawn(move || train_draw(demos, c, |_, _| {})))
            .collect();
        let first = train_draw(demos, &configs[0], &mut progress);
        std::iter::once(first)
            .chain(others.into_iter().map(|h| h.join().expect("training draw")))
            .collect()
    });
    let tails: Vec<f64> = results
        .iter()
        .map(|r| r.as_ref().map_or(f64::INFINITY, |(_, rep)| rep.tail_loss))
        .collect();
    let kept = (0..tails.len())
        .min_by(|&a, &b| tails[a].total_cmp(&tails[b]))
        .unwrap_or(0);
    let mut results = results;
    let (mut model, mut report) = results.swap_remove(kept)?;
    report.seconds = started.elapsed().as_secs_f64();
    if let serde_json::Value::Object(training) = &mut model.meta.training {
        training.insert(
            "draws".into(),
            serde_json::json!({
                "count": config.draws,
                "kept": kept,
                "tail_losses": tails.iter().map(|t| t.is_finite().then_some(*t)).collect::<Vec<_>>(),
            }),
        );
        training.insert("seconds".into(), serde_json::json!(report.seconds));
    }
    Ok((model, report))
}

/// One draw of [`train`] (`config.draws` is not read).
fn train_draw(
    demos: &Demos,
    config: &TrainConfig,
    mut progress: impl FnMut(usize, f64),
) -> Result<(MotionModel, TrainReport), TrainError> {
    if config.flow.dim != demos.dim {
        return Err(TrainError::BadOption {
            field: "dim",
            value: config.flow.dim.to_string(),
            reason: "differs from the dimension of the demonstrations",
        });
    }
    let started = Instant::now();
    let mut flow = Flow::new(config.flow.clone())?;
    let trimmed = demos.with_onset(config.onset_fraction);
    let demos = &trimmed;
    let alpha = demos.alpha_for(config.end_ratio);
    let offset_ratio = if config.finite_time && config.loss != LossKind::Latent {
        let q = config.end_ratio.powf(config.arrival_fraction);
        q / (1.0 - q)
    } else {
        0.0
    };
    let dev = Device::Cpu;
    let var = Var::from_slice(&flow.theta, flow.theta.len(), &dev)?;
    let mut opt = AdamW::new(
        vec![var.clone()],
        ParamsAdamW {
            lr: config.lr,
            weight_decay: config.weight_decay,
            ..ParamsAdamW::default()
        },
    )?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(config.seed);
    let mut grad = vec![0.0; flow.theta.len()];
    let mut last = f64::NAN;
    // Windows of `window` steps, the last ending at the last step; with `keep_best`, the
    // parameters at the end of the second half's window of lowest mean loss are kept.
    let window = ((config.steps as f64 * TAIL_SHARE).ceil() as usize).clamp(1, config.steps);
    let (mut window_sum, mut window_len) = (0.0, 0usize);
    let mut kept_loss = f64::INFINITY;
    let mut kept_theta: Option<Vec<f64>> = None;
    let mut guard = GradientGuard::new(config.clip_ratio);
    for step in 0..config.steps {
        let batch = sample_batch(demos, config.batch, &mut rng);
        let engine = LossEngine::at_step(config, step, &flow, demos, alpha, offset_ratio);
        let parts = engine.loss_and_grad(&batch, &mut grad);
        if !parts.total.is_finite() || grad.iter().any(|g| !g.is_finite()) {
            return Err(TrainError::Diverged {
                step,
                loss: parts.total,
            });
        }
        last = parts.total;
        guard.apply(step, &mut grad);
        let mut store = candle_core::backprop::GradStore::default();
        store.insert(
            var.as_tensor(),
            Tensor::from_slice(&grad, grad.len(), &dev)?,
        );
        opt.set_learning_rate(config.lr * config.lr_schedule.factor(step, config.steps));
        opt.step(&store)?;
        flow.theta = var.as_tensor().to_dtype(DType::F64)?.to_vec1()?;
        window_sum += last;
        window_len += 1;
        let last_step = step + 1 == config.steps;
        if (config.steps - 1 - step).is_multiple_of(window) {
            let mean = window_sum / window_len as f64;
            (window_sum, window_len) = (0.0, 0);
            let candidate = last_step || (config.keep_best && 2 * (step + 1) >= config.steps);
            if candidate && (mean < kept_loss || !config.keep_best) {
                kept_loss = mean;
                // The last window's parameters are the ones training ends with.
                kept_theta = (!last_step).then(|| flow.theta.clone());
            }
        }
        progress(step, last);
    }
    if let Some(theta) = kept_theta {
        flow.theta = theta;
    }
    let latent_offset = offset_ratio * mean_start_radius(&flow, demos);
    let correction = local_correction(config, &flow, demos);
    let seconds = started.elapsed().as_secs_f64();
    let report = TrainReport {
        steps: config.steps,
        final_loss: last,
        seconds,
        loss: serde_json::to_value(config.loss)
            .ok()
            .and_then(|v| v.as_str().map(str::to_owned))
            .unwrap_or_default(),
        tail_loss: kept_loss,
        clipped_steps: guard.clipped_steps,
    };
    let meta = ModelMeta {
        format_version: super::model::FORMAT_VERSION,
        kind: ModelKind::Sdsef,
        flow: config.flow.clone(),
        goal: demos.goal.clone(),
        scale: demos.scale,
        alpha,
        latent_offset,
        correction,
        data: demos.info.clone(),
        training: serde_json::json!({
            "config": config,
            "final_loss": last,
            "seconds": seconds,
        }),
    };
    Ok((MotionModel::new(flow, meta), report))
}

/// The local correction of `flow` on `demos` that `config` asks for (none at bandwidth 0).
fn local_correction(
    config: &TrainConfig,
    flow: &Flow,
    demos: &Demos,
) -> Option<super::correction::LocalCorrection> {
    (config.local_correction > 0.0).then(|| {
        super::correction::LocalCorrection::fit(
            flow,
            &demos.pos,
            config.local_correction,
            super::correction::FADE,
            super::correction::CENTRE_STRIDE,
        )
    })
}

/// Rollouts of the convergence grid run for this many mean demonstration durations.
pub const CONVERGENCE_HORIZON_FACTOR: f64 = 2.0;
/// Side of the convergence grid (16 x 16 starts in 2-D).
pub const CONVERGENCE_GRID: usize = 16;
/// A grid rollout converged if it ends this close to the goal, data units (mm).
pub const CONVERGENCE_TOL: f64 = 1.0;

/// Every metric of [`crate::metrics`] for `model` on the demonstrations of `shape`:
/// reproductions from each demo's start at its sample times, and the 16x16 grid rolled out
/// to [`CONVERGENCE_HORIZON_FACTOR`] x the mean demo duration.
pub fn score_lasa(
    model: &MotionModel,
    shape: &LasaShape,
) -> Result<crate::metrics::ShapeScores, crate::metrics::MetricError> {
    let horizon = CONVERGENCE_HORIZON_FACTOR * model.meta.data.duration_s;
    score_lasa_rollout(shape, model.goal(), horizon, |start, times, out| {
        model.generate(start, times, out)
    })
}

/// [`crate::metrics::score`] on the demonstrations of `shape` with any method's
/// `rollout(start, times, out)` (data units), the grid rolled out to `horizon_s`: the one
/// scoring every `lasa bench` method shares.
pub fn score_lasa_rollout(
    shape: &LasaShape,
    goal: &[f64],
    horizon_s: f64,
    rollout: impl FnMut(&[f64], &[f64], &mut [f64]),
) -> Result<crate::metrics::ShapeScores, crate::metrics::MetricError> {
    let pos: Vec<Vec<f64>> = shape.demos.iter().map(|d| d.pos_row_major()).collect();
    let vel: Vec<Vec<f64>> = shape.demos.iter().map(|d| d.vel_row_major()).collect();
    let demos: Vec<crate::metrics::ScoredDemo<'_>> = shape
        .demos
        .iter()
        .enumerate()
        .map(|(n, d)| crate::metrics::ScoredDemo {
            pos: &pos[n],
            vel: &vel[n],
            t: &d.t,
        })
        .collect();
    crate::metrics::score(
        &demos,
        goal,
        CONVERGENCE_GRID,
        horizon_s,
        CONVERGENCE_TOL,
        rollout,
    )
}

/// candle versions of `G`, `G^{-1}` and the trajectory loss: the autograd reference for the
/// hand-written gradients (tests).
pub mod reference {
    use candle_core::{D, DType, Device, Result, Tensor};

    use super::super::model::{Coupling, Flow};

    /// Constant feature tensors of one layer: frequencies and gates transposed
    /// (`a_len x m`), phases (`1 x m`).
    pub struct LayerConsts {
        pub freq_t: Tensor,
        pub phase: Tensor,
        pub gate_t: Tensor,
    }

    /// The constant tensors of layer `l`, in `dtype`.
    pub fn layer_consts(l: &Coupling, dtype: DType, dev: &Device) -> Result<LayerConsts> {
        let m = l.phase.len();
        let t = |v: &[f64], shape: (usize, usize)| -> Result<Tensor> {
            Tensor::from_slice(v, shape, dev)?.to_dtype(dtype)
        };
        Ok(LayerConsts {
            freq_t: t(&l.freq, (m, l.a_len))?.t()?.contiguous()?,
            phase: t(&l.phase, (1, m))?,
            gate_t: t(&l.gate, (m, l.a_len))?.t()?.contiguous()?,
        })
    }

    /// The constant tensors of every layer of `flow`, in `dtype`.
    pub fn consts(flow: &Flow, dtype: DType, dev: &Device) -> Result<Vec<LayerConsts>> {
        flow.layers
            .iter()
            .map(|l| layer_consts(l, dtype, dev))
            .collect()
    }

    /// One layer's graph at `z^a` (`n x a_len`): the feature arguments `a_i^T z + b_i`,
    /// `s`, the gates `sigmoid(g_i^T z)` and `t` (`s`, `t`: `n x b_len`), weights from the flat
    /// `theta` tensor. The candle twin of [`super::super::coupling::Coupling::st`].
    pub struct LayerTerms {
        pub arg: Tensor,
        pub s: Tensor,
        pub sigmoid: Tensor,
        pub t: Tensor,
    }

    /// [`LayerTerms`] of layer `l` with its constants `k`.
    pub fn layer_terms(
        l: &Coupling,
        k: &LayerConsts,
        theta: &Tensor,
        za: &Tensor,
    ) -> Result<LayerTerms> {
        let m = l.phase.len();
        let (al, bl) = (l.a_len, l.b_len);
        let c = l.feature_scale();
        let ws = theta.narrow(0, l.ws_off, m * bl)?.reshape((m, bl))?;
        let wt = theta
            .narrow(0, l.wt_off, m * al * bl)?
            .reshape((al * m, bl))?;
        let arg = za.matmul(&k.freq_t)?.broadcast_add(&k.phase)?;
        let s = (arg.cos()? * c)?.matmul(&ws)?;
        let sigmoid = candle_nn::ops::sigmoid(&za.matmul(&k.gate_t)?)?;
        let parts: Vec<Tensor> = (0..al)
            .map(|q| sigmoid.broadcast_mul(&za.narrow(D::Minus1, q, 1)?))
            .collect::<Result<_>>()?;
        let t = (Tensor::cat(&parts, 1)? * c)?.matmul(&wt)?;
        Ok(LayerTerms { arg, s, sigmoid, t })
    }

    /// `s(z^a)`, `t(z^a)` of layer `l` with weights taken from the flat `theta` tensor.
    pub fn layer_st(
        _flow: &Flow,
        l: &Coupling,
        theta: &Tensor,
        za: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        let k = layer_consts(l, theta.dtype(), za.device())?;
        let terms = layer_terms(l, &k, theta, za)?;
        Ok((terms.s, terms.t))
    }

    /// `z^a` and the new `z^b` of layer `l` side by side again.
    pub fn join(l: &Coupling, za: Tensor, zb: Tensor) -> Result<Tensor> {
        if l.a_off == 0 {
            Tensor::cat(&[za, zb], 1)
        } else {
            Tensor::cat(&[zb, za], 1)
        }
    }

    /// `G` on a batch `n x dim`.
    pub fn forward(flow: &Flow, theta: &Tensor, x: &Tensor) -> Result<Tensor> {
        let mut z = x.clone();
        for l in &flow.layers {
            let za = z.narrow(1, l.a_off, l.a_len)?;
            let zb = z.narrow(1, l.b_off, l.b_len)?;
            let (s, t) = layer_st(flow, l, theta, &za)?;
            let zb = ((zb * s.exp()?)? + t)?;
            z = join(l, za, zb)?;
        }
        Ok(z)
    }

    /// `G^{-1}` on a batch `n x dim`.
    pub fn inverse(flow: &Flow, theta: &Tensor, y: &Tensor) -> Result<Tensor> {
        let mut z = y.clone();
        for l in flow.layers.iter().rev() {
            let za = z.narrow(1, l.a_off, l.a_len)?;
            let zb = z.narrow(1, l.b_off, l.b_len)?;
            let (s, t) = layer_st(flow, l, theta, &za)?;
            let zb = ((zb - t)? * s.neg()?.exp()?)?;
            z = join(l, za, zb)?;
        }
        Ok(z)
    }

    /// The trajectory loss of [`super::LossKind::Trajectory`] on a batch: `starts`
    /// (`demos x dim`), per sample its demo index, decay `e^{-alpha t}` and target.
    pub fn trajectory_loss(
        flow: &Flow,
        theta: &Tensor,
        starts: &Tensor,
        demo_index: &Tensor,
        decay: &Tensor,
        target: &Tensor,
    ) -> Result<Tensor> {
        let y0 = forward(flow, theta, starts)?;
        let y = y0.index_select(demo_index, 0)?.broadcast_mul(decay)?;
        let x = inverse(flow, theta, &y)?;
        let n = target.dim(0)? as f64;
        (x - target)?.sqr()?.sum_all()? / n
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::motion::LatentMotion;
    use rand::Rng;

    fn lasa(name: &str) -> LasaShape {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/lasa");
        crate::lasa::load_shape(name, &dir).unwrap()
    }

    /// Synthetic N-D demos: two curved paths ending at the origin.
    fn synthetic(dim: usize) -> Demos {
        let n = 40;
        let mut pos = Vec::new();
        let mut vel = Vec::new();
        let mut t = Vec::new();
        for demo in 0..2 {
            let ts: Vec<f64> = (0..n).map(|k| k as f64 * 0.05).collect();
            let mut p = Vec::new();
            for &tk in &ts {
                let s = 1.0 - tk / ts[n - 1];
                for a in 0..dim {
                    let phase = (a + demo) as f64;
                    p.push(30.0 * s * (1.0 + 0.5 * (3.0 * s + phase).sin()));
                }
            }
            vel.push(vec![0.0; p.len()]);
            pos.push(p);
            t.push(ts);
        }
        Demos::new(dim, &pos, &vel, &t, 1, "synthetic", "-").unwrap()
    }

    fn random_theta(flow: &mut Flow, seed: u64) {
        let mut rng = <rand::rngs::StdRng as SeedableRng>::seed_from_u64(seed);
        for w in &mut flow.theta {
            *w = rng.random_range(-0.2..0.2);
        }
    }

    /// The training tape's passes (the features with `FastMath`, in chunks and blocks) agree
    /// with the exact flow (the std library's functions) to 1e-13, forward and inverse, in
    /// 2-D and 3-D, with feature counts that leave a partial block and a partial chunk;
    /// where the CPU has AVX2 and FMA, its build records the same tape, and its backward pass
    /// gives the same gradients, bit for bit.
    #[test]
    fn the_recorded_passes_agree_with_the_exact_flow_on_every_build() {
        for (dim, features) in [(2, 37), (2, 150), (3, 37)] {
            let mut flow = Flow::new(FlowConfig {
                dim,
                layers: 4,
                features,
                length_scale: 0.5,
                gate_length_scale: None,
                seed: 9,
            })
            .unwrap();
            random_theta(&mut flow, 10);
            let mut rng = <rand::rngs::StdRng as SeedableRng>::seed_from_u64(11);
            for _ in 0..20 {
                let x: Vec<f64> = (0..dim).map(|_| rng.random_range(-2.0..2.0)).collect();
                for inverse in [false, true] {
                    let mut tape = Tape::new(&flow);
                    pass_recorded(&flow, &x, &mut tape, inverse);
                    let mut exact = x.clone();
                    if inverse {
                        flow.inverse_point(&mut exact);
                    } else {
                        flow.forward_point(&mut exact);
                    }
                    for (a, b) in tape.out[..dim].iter().zip(&exact) {
                        assert!((a - b).abs() <= 1e-13 * (1.0 + b.abs()), "{a} vs {b}");
                    }
                    // The portable build, layer by layer, against the dispatched one.
                    let mut z = x.clone();
                    let mut portable = Tape::new(&flow);
                    let n = flow.layers.len();
                    for step in 0..n {
                        let k = if inverse { n - 1 - step } else { step };
                        let rec = &mut portable.buf[step * portable.stride..][..portable.stride];
                        layer_recorded_with(&flow, k, &mut z, rec, inverse);
                    }
                    let same = portable
                        .buf
                        .iter()
                        .zip(&tape.buf)
                        .all(|(a, b)| a.to_bits() == b.to_bits());
                    assert!(
                        same,
                        "dim {dim}: the AVX2 tape differs from the portable one"
                    );
                    assert!(
                        z.iter()
                            .zip(&tape.out)
                            .all(|(a, b)| a.to_bits() == b.to_bits())
                    );
                    // And the backward pass, dispatched and portable.
                    let seed: Vec<f64> = (0..dim).map(|a| 0.5 - a as f64).collect();
                    let (mut g, mut g_portable) = (seed.clone(), seed);
                    let mut grad = vec![0.0; flow.theta.len()];
                    let mut grad_portable = grad.clone();
                    pass_backward(&flow, &tape, &mut g, &mut grad, inverse);
                    pass_backward_with(&flow, &tape, &mut g_portable, &mut grad_portable, inverse);
                    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                    assert_eq!(bits(&g), bits(&g_portable), "dim {dim}: dL/dx");
                    assert_eq!(bits(&grad), bits(&grad_portable), "dim {dim}: dL/dtheta");
                }
            }
        }
    }

    /// The path loss's schedule: the warm-up's steps are trajectory steps, then the share
    /// of path steps is interleaved evenly (every step at share 1, none at 0); the other
    /// losses are never switched.
    #[test]
    fn the_path_schedule_warms_up_on_the_trajectory_loss_then_interleaves() {
        let mut c = TrainConfig {
            steps: 200,
            path_warmup: 0.3,
            ..TrainConfig::default()
        };
        assert_eq!(c.loss, LossKind::Path);
        let count = |c: &TrainConfig, range: std::ops::Range<usize>| {
            range.filter(|&k| c.loss_at(k) == LossKind::Path).count()
        };
        for (share, expected) in [(1.0, 140), (0.75, 105), (0.5, 70), (0.0, 0)] {
            c.path_step_share = share;
            assert_eq!(count(&c, 0..60), 0, "{share}");
            let path = count(&c, 60..200);
            assert!(path.abs_diff(expected) <= 1, "{share}: {path}");
            // Evenly: any 20 consecutive steps after the warm-up hold 20 share +- 1.
            for start in 60..180 {
                let here = count(&c, start..start + 20) as f64;
                assert!((here - 20.0 * share).abs() <= 1.0, "{share} {start}");
            }
        }
        for loss in [LossKind::Trajectory, LossKind::Latent] {
            c.loss = loss;
            assert!((0..200).all(|k| c.loss_at(k) == loss));
        }
    }

    /// The path loss without its clock and velocity terms sees the path only: warping the
    /// demonstrations' clock leaves it unchanged to rounding, while the trajectory loss,
    /// which compares at the sample times, changes.
    #[test]
    fn the_path_loss_without_its_clock_ignores_the_timing() {
        let demos = synthetic(2);
        let mut warped = demos.clone();
        for t in &mut warped.t {
            let end = *t.last().unwrap();
            for tk in t.iter_mut() {
                *tk = end * (*tk / end).powi(2);
            }
        }
        let mut flow = Flow::new(FlowConfig {
            dim: 2,
            layers: 4,
            features: 16,
            length_scale: 0.7,
            gate_length_scale: None,
            seed: 3,
        })
        .unwrap();
        random_theta(&mut flow, 11);
        let batch: Vec<Sample> = (0..2)
            .flat_map(|demo| (0..40).map(move |k| Sample { demo, k }))
            .collect();
        let loss = |demos: &Demos, kind: LossKind| {
            let mut grad = vec![0.0; flow.theta.len()];
            LossEngine {
                flow: &flow,
                demos,
                alpha: 2.0,
                loss: kind,
                energy_weight: 0.0,
                velocity_weight: 0.0,
                clock_weight: 0.0,
                path_velocity_weight: 0.0,
                end_weight: 0.0,
                offset_ratio: 0.05,
                threads: 1,
            }
            .loss_and_grad(&batch, &mut grad)
            .total
        };
        let (path, path_warped) = (loss(&demos, LossKind::Path), loss(&warped, LossKind::Path));
        assert!(path > 1e-4);
        assert!(
            (path - path_warped).abs() <= 1e-12 * path,
            "{path} {path_warped}"
        );
        let (traj, traj_warped) = (
            loss(&demos, LossKind::Trajectory),
            loss(&warped, LossKind::Trajectory),
        );
        assert!(
            (traj - traj_warped).abs() > 0.05 * traj,
            "{traj} {traj_warped}"
        );
    }

    /// The cosine schedule starts at `lr`, halves at mid-run, ends at
    /// [`COSINE_FINAL_FRACTION`] `lr` and never rises; constant is 1 throughout.
    #[test]
    fn the_cosine_schedule_falls_from_one_to_its_final_fraction() {
        let steps = 1501;
        let f: Vec<f64> = (0..steps)
            .map(|k| LrSchedule::Cosine.factor(k, steps))
            .collect();
        assert!((f[0] - 1.0).abs() < 1e-15);
        assert!((f[steps - 1] - COSINE_FINAL_FRACTION).abs() < 1e-15);
        let half = 0.5 * (1.0 + COSINE_FINAL_FRACTION);
        assert!((f[steps / 2] - half).abs() < 1e-12, "{}", f[steps / 2]);
        assert!(f.windows(2).all(|w| w[1] <= w[0]));
        assert_eq!(LrSchedule::Constant.factor(700, steps), 1.0);
        assert_eq!(LrSchedule::Cosine.factor(0, 1), 1.0);
        assert_eq!("cosine".parse(), Ok(LrSchedule::Cosine));
        assert!("step".parse::<LrSchedule>().is_err());
    }

    #[test]
    fn trajectory_gradient_matches_candle_autograd() {
        for dim in [2, 3] {
            let demos = synthetic(dim);
            let mut flow = Flow::new(FlowConfig {
                dim,
                layers: 4,
                features: 24,
                length_scale: 0.5,
                gate_length_scale: None,
                seed: 3,
            })
            .unwrap();
            random_theta(&mut flow, 4);
            let alpha = demos.alpha_for(1e-2);
            let mut rng = <rand::rngs::StdRng as SeedableRng>::seed_from_u64(5);
            let batch = sample_batch(&demos, 33, &mut rng);
            let engine = LossEngine {
                flow: &flow,
                demos: &demos,
                alpha,
                loss: LossKind::Trajectory,
                energy_weight: 0.0,
                velocity_weight: 0.0,
                clock_weight: 0.0,
                path_velocity_weight: 0.0,
                end_weight: 0.0,
                offset_ratio: 0.0,
                threads: 2,
            };
            let mut grad = vec![0.0; flow.theta.len()];
            let parts = engine.loss_and_grad(&batch, &mut grad);

            let dev = Device::Cpu;
            let theta = Var::from_slice(&flow.theta, flow.theta.len(), &dev).unwrap();
            let starts = Tensor::from_vec(demos.starts(), (demos.pos.len(), dim), &dev).unwrap();
            let idx: Vec<u32> = batch.iter().map(|s| s.demo as u32).collect();
            let idx = Tensor::from_vec(idx, batch.len(), &dev).unwrap();
            let decay: Vec<f64> = batch
                .iter()
                .map(|s| (-alpha * demos.t[s.demo][s.k]).exp())
                .collect();
            let decay = Tensor::from_vec(decay, (batch.len(), 1), &dev).unwrap();
            let target: Vec<f64> = batch
                .iter()
                .flat_map(|s| demos.pos[s.demo][s.k * dim..(s.k + 1) * dim].to_vec())
                .collect();
            let target = Tensor::from_vec(target, (batch.len(), dim), &dev).unwrap();
            let loss = reference::trajectory_loss(
                &flow,
                theta.as_tensor(),
                &starts,
                &idx,
                &decay,
                &target,
            )
            .unwrap();
            let reference_loss = loss.to_scalar::<f64>().unwrap();
            assert!((reference_loss - parts.total).abs() < 1e-12 * (1.0 + reference_loss));
            let grads = loss.backward().unwrap();
            let g: Vec<f64> = grads.get(theta.as_tensor()).unwrap().to_vec1().unwrap();
            let scale = g.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            assert!(scale > 1e-6);
            for (i, (a, b)) in grad.iter().zip(&g).enumerate() {
                assert!(
                    (a - b).abs() < 1e-9 * (1.0 + scale),
                    "dim {dim} theta[{i}]: {a} vs {b}"
                );
            }
        }
    }

    /// The latent loss with its guard and the energy constraint have no candle twin here;
    /// central finite differences are the reference.
    #[test]
    fn latent_and_energy_gradients_match_finite_differences() {
        let demos = synthetic(2);
        let mut flow = Flow::new(FlowConfig {
            dim: 2,
            layers: 3,
            features: 12,
            length_scale: 0.5,
            gate_length_scale: None,
            seed: 8,
        })
        .unwrap();
        random_theta(&mut flow, 9);
        let mut rng = <rand::rngs::StdRng as SeedableRng>::seed_from_u64(5);
        let batch = sample_batch(&demos, 20, &mut rng);
        // With the finite-time law (last three) some samples have arrived (c = 0) before
        // their time, the rest see the terms of dc/d|y0| and dc/d eps.
        for (loss, energy_weight, velocity_weight, end_weight, offset_ratio) in [
            (LossKind::Latent, 0.0, 0.0, 0.0, 0.0),
            (LossKind::Trajectory, 0.7, 0.0, 0.0, 0.0),
            (LossKind::Latent, 0.3, 0.0, 0.0, 0.0),
            (LossKind::Trajectory, 0.0, 0.8, 0.0, 0.0),
            (LossKind::Trajectory, 0.4, 0.5, 2.0, 0.0),
            (LossKind::Trajectory, 0.0, 0.0, 0.0, 0.05),
            (LossKind::Trajectory, 0.4, 0.5, 2.0, 0.05),
            (LossKind::Trajectory, 0.0, 0.5, 2.0, 0.5),
            (LossKind::Path, 0.0, 0.0, 0.0, 0.0),
            (LossKind::Path, 0.4, 0.7, 0.0, 0.05),
            (LossKind::Path, 0.0, 2.0, 0.0, 0.5),
            (LossKind::Path, 0.0, 0.5, 0.8, 0.0),
            (LossKind::Path, 0.3, 1.0, 0.6, 0.5),
        ] {
            let eval = |flow: &Flow, grad: &mut [f64]| {
                LossEngine {
                    flow,
                    demos: &demos,
                    alpha: 3.0,
                    loss,
                    energy_weight,
                    velocity_weight,
                    clock_weight: velocity_weight,
                    path_velocity_weight: end_weight,
                    end_weight,
                    offset_ratio,
                    threads: 1,
                }
                .loss_and_grad(&batch, grad)
                .total
            };
            let mut grad = vec![0.0; flow.theta.len()];
            eval(&flow, &mut grad);
            let mut scratch = grad.clone();
            let h = 1e-6;
            for i in (0..flow.theta.len()).step_by(5) {
                let mut f = flow.clone();
                f.theta[i] += h;
                let up = eval(&f, &mut scratch);
                f.theta[i] -= 2.0 * h;
                let down = eval(&f, &mut scratch);
                let fd = (up - down) / (2.0 * h);
                assert!(
                    (fd - grad[i]).abs() < 1e-6 * (1.0 + fd.abs()),
                    "{loss:?} {energy_weight} {velocity_weight} {end_weight} {offset_ratio} theta[{i}]: {fd} vs {}",
                    grad[i]
                );
            }
        }
    }

    /// Issue 15: with the default loss the GShape reproductions from every demo start have
    /// no hooks or spikes (they had peak speeds 10.5 x the demos' and turns of 102 degrees
    /// between samples without the velocity term) and are no rougher than the demos.
    #[test]
    fn gshape_reproductions_are_smooth_from_every_demo_start() {
        let shape = lasa("GShape");
        let demos = Demos::from_lasa(&shape, 1).unwrap();
        let (model, _) = train(&demos, &TrainConfig::default(), |_, _| {}).unwrap();
        let s = score_lasa(&model, &shape).unwrap();
        let report = format!("{s:?}");
        assert!(s.peak_speed_ratio <= 1.5, "{report}");
        assert!(s.max_turn_deg <= s.demo_max_turn_deg.max(20.0), "{report}");
        assert!(s.cp_ratio() <= 1.1 && s.cp_ratio() >= 0.75, "{report}");
        assert!(s.dtw_mm < 3.0, "{report}");
    }

    /// The guard leaves gradients alone during its warm-up and below the bound, and scales
    /// a long one to exactly `ratio` times the running mean, which a constant norm holds at
    /// that norm (closed form); off, it never acts.
    #[test]
    fn gradient_guard_clips_only_outliers_after_its_warm_up() {
        let mut guard = GradientGuard::new(10.0);
        // Norm 5 (3-4-5) for every step but outliers.
        let unit = [3.0, 4.0];
        let mut g = [300.0, 400.0];
        guard.apply(0, &mut g);
        assert_eq!(g, [300.0, 400.0], "step 0 sets the mean");
        let mut guard = GradientGuard::new(10.0);
        for step in 0..CLIP_WARMUP_STEPS {
            let mut g = unit;
            guard.apply(step, &mut g);
            assert_eq!(g, unit);
        }
        let mut early = GradientGuard::new(10.0);
        let mut g = unit;
        early.apply(0, &mut g);
        let mut g = [3000.0, 4000.0];
        early.apply(CLIP_WARMUP_STEPS - 1, &mut g);
        assert_eq!(g, [3000.0, 4000.0], "no clipping in the warm-up");
        let mut g = [30.0, 40.0];
        guard.apply(CLIP_WARMUP_STEPS, &mut g);
        assert_eq!(
            g,
            [30.0, 40.0],
            "norm 50 = 10 x 5 is at the bound, not over it"
        );
        assert_eq!(guard.clipped_steps, 0);
        let mean = guard.norm_mean;
        let mut g = [3000.0, 4000.0];
        guard.apply(CLIP_WARMUP_STEPS + 1, &mut g);
        let norm = (g[0] * g[0] + g[1] * g[1]).sqrt();
        assert!((norm - 10.0 * mean).abs() < 1e-9, "{norm} {mean}");
        assert!((g[0] / g[1] - 0.75).abs() < 1e-12, "the direction is kept");
        assert_eq!(guard.clipped_steps, 1);
        let mut off = GradientGuard::new(0.0);
        for step in 0..200 {
            let mut g = [3.0 * (step as f64 + 1.0).powi(3), 4.0];
            let before = g;
            off.apply(step, &mut g);
            assert_eq!(g, before);
        }
        assert_eq!(off.clipped_steps, 0);
    }

    /// A guard that never trips leaves training bit for bit as without it; one that trips
    /// on every step after the warm-up says so in the report.
    #[test]
    fn an_untripped_gradient_guard_changes_nothing() {
        let demos = synthetic(2);
        let off = small_config();
        let loose = TrainConfig {
            clip_ratio: 1e12,
            ..small_config()
        };
        let (a, ra) = train(&demos, &off, |_, _| {}).unwrap();
        let (b, rb) = train(&demos, &loose, |_, _| {}).unwrap();
        assert_eq!(a.flow.theta, b.flow.theta);
        assert_eq!((ra.clipped_steps, rb.clipped_steps), (0, 0));
        let tight = TrainConfig {
            clip_ratio: 1.0 + 1e-9,
            ..small_config()
        };
        let (_, rt) = train(&demos, &tight, |_, _| {}).unwrap();
        assert!(rt.clipped_steps > 0, "{rt:?}");
    }

    fn small_config() -> TrainConfig {
        TrainConfig {
            flow: FlowConfig {
                dim: 2,
                layers: 4,
                features: 32,
                length_scale: 0.45,
                gate_length_scale: None,
                seed: 1,
            },
            steps: 150,
            batch: 64,
            ..TrainConfig::default()
        }
    }

    #[test]
    fn training_draws_keep_the_independent_draw_of_lowest_tail_loss() {
        let demos = Demos::from_lasa(&lasa("Angle"), 1).unwrap();
        let config = TrainConfig {
            draws: 3,
            threads: 3,
            seed: 5,
            ..small_config()
        };
        let mut steps = 0;
        let (kept, report) = train(&demos, &config, |_, _| steps += 1).unwrap();
        assert_eq!(steps, config.steps, "progress follows the first draw");
        // Each draw alone: seeds 5 + k and 1 + k, one thread each.
        let alone: Vec<(MotionModel, TrainReport)> = (0..3)
            .map(|k| {
                let mut c = TrainConfig {
                    draws: 1,
                    threads: 1,
                    seed: 5 + k,
                    ..small_config()
                };
                c.flow.seed = 1 + k;
                train(&demos, &c, |_, _| {}).unwrap()
            })
            .collect();
        let best = (0..3)
            .min_by(|&a, &b| alone[a].1.tail_loss.total_cmp(&alone[b].1.tail_loss))
            .unwrap();
        assert_eq!(kept.flow.theta, alone[best].0.flow.theta);
        assert_eq!(
            kept.meta.flow.seed,
            1 + best as u64,
            "the kept draw's features"
        );
        assert_eq!(report.tail_loss, alone[best].1.tail_loss);
        assert_eq!(kept.meta.training["draws"]["kept"], best);
        assert_eq!(kept.meta.training["draws"]["count"], 3);
        let tails = alone.iter().map(|(_, r)| r.tail_loss).collect::<Vec<_>>();
        assert_eq!(
            kept.meta.training["draws"]["tail_losses"],
            serde_json::json!(tails)
        );
        assert!(tails.iter().all(|t| *t >= report.tail_loss));
        // Without `keep_best` the tail loss is the mean of the last 5 % of the steps' losses.
        let mut losses = Vec::new();
        let c = TrainConfig {
            draws: 1,
            threads: 1,
            seed: 5,
            keep_best: false,
            ..small_config()
        };
        let (_, r) = train(&demos, &c, |_, l| losses.push(l)).unwrap();
        let tail = &losses[losses.len() - 8..];
        assert_eq!(r.tail_loss, tail.iter().sum::<f64>() / 8.0);
        for draws in [0, MAX_DRAWS + 1] {
            let bad = TrainConfig {
                draws,
                ..small_config()
            };
            let err = train(&demos, &bad, |_, _| {}).unwrap_err().to_string();
            assert!(err.contains("draws"), "{err}");
        }
    }

    #[test]
    fn keeping_the_best_window_keeps_the_parameters_at_its_end() {
        let demos = Demos::from_lasa(&lasa("Angle"), 1).unwrap();
        // The trajectory loss at a constant rate: the first `k` steps of a run are a run of
        // `k` steps.
        let base = TrainConfig {
            loss: LossKind::Trajectory,
            lr_schedule: LrSchedule::Constant,
            keep_best: true,
            threads: 1,
            steps: 200,
            ..small_config()
        };
        let mut losses = Vec::new();
        let (kept, report) = train(&demos, &base, |_, l| losses.push(l)).unwrap();
        // Windows of 10 steps; those ending in the second half are candidates.
        let (end, best) = (10..=20)
            .map(|w| {
                (
                    w * 10,
                    losses[w * 10 - 10..w * 10].iter().sum::<f64>() / 10.0,
                )
            })
            .fold(
                (0, f64::INFINITY),
                |a, (e, m)| if m < a.1 { (e, m) } else { a },
            );
        assert_eq!(report.tail_loss, best);
        let prefix = TrainConfig {
            steps: end,
            keep_best: false,
            ..base.clone()
        };
        let (at_end, _) = train(&demos, &prefix, |_, _| {}).unwrap();
        assert_eq!(
            kept.flow.theta, at_end.flow.theta,
            "the parameters after {end} steps"
        );
        let last = losses[190..].iter().sum::<f64>() / 10.0;
        assert!(report.tail_loss <= last);
        let (ended, plain) = train(
            &demos,
            &TrainConfig {
                keep_best: false,
                ..base
            },
            |_, _| {},
        )
        .unwrap();
        assert_eq!(plain.tail_loss, last);
        if end < 200 {
            assert_ne!(ended.flow.theta, kept.flow.theta);
        }
    }

    #[test]
    fn training_is_deterministic_and_lowers_the_loss() {
        let demos = Demos::from_lasa(&lasa("Angle"), 1).unwrap();
        let config = small_config();
        let mut losses = Vec::new();
        let (a, _) = train(&demos, &config, |_, l| losses.push(l)).unwrap();
        let (b, _) = train(&demos, &config, |_, _| {}).unwrap();
        assert_eq!(a.flow.theta, b.flow.theta);
        let head: f64 = losses[..10].iter().sum::<f64>() / 10.0;
        let tail: f64 = losses[losses.len() - 10..].iter().sum::<f64>() / 10.0;
        assert!(tail < 0.5 * head, "loss {head} -> {tail}");
    }

    #[test]
    fn every_grid_start_of_a_trained_model_converges_to_the_goal() {
        let shape = lasa("Sine");
        let demos = Demos::from_lasa(&shape, 1).unwrap();
        let (model, _) = train(&demos, &small_config(), |_, _| {}).unwrap();
        let scores = score_lasa(&model, &shape).unwrap();
        assert_eq!(scores.converged_fraction, 1.0, "{scores:?}");
        assert!(
            scores.dtw_mm.is_finite() && scores.dtw_mm < 20.0,
            "{scores:?}"
        );
        // The latent energy falls monotonically along a rollout (eq. 11).
        let times: Vec<f64> = (0..200).map(|k| k as f64 * 0.05).collect();
        let mut out = vec![0.0; 400];
        model.generate(&[-60.0, 30.0], &times, &mut out);
        let mut last = f64::INFINITY;
        for p in out.chunks_exact(2) {
            let mut y = [0.0; 2];
            model.to_latent(p, &mut y);
            let v = 0.5 * (y[0] * y[0] + y[1] * y[1]);
            assert!(v <= last * (1.0 + 1e-9), "{v} after {last}");
            last = v;
        }
    }

    /// The robot's motion model is 3-D: train on synthetic 3-D demonstrations, generate,
    /// check the fit beats the untrained identity map, convergence from a grid of starts,
    /// and a save / load round trip.
    #[test]
    fn a_3d_model_trains_generates_and_round_trips() {
        let demos = synthetic(3);
        let config = TrainConfig {
            flow: FlowConfig {
                dim: 3,
                layers: 4,
                features: 32,
                length_scale: 0.45,
                gate_length_scale: None,
                seed: 2,
            },
            steps: 300,
            batch: 64,
            ..TrainConfig::default()
        };
        let mut losses = Vec::new();
        let (model, _) = train(&demos, &config, |_, l| losses.push(l)).unwrap();
        assert_eq!(model.dim(), 3);
        let identity =
            MotionModel::new(Flow::new(config.flow.clone()).unwrap(), model.meta.clone());
        // Reproduction error against the demonstrations, data units.
        let error = |m: &MotionModel| -> f64 {
            let mut total = 0.0;
            for n in 0..demos.pos.len() {
                let t = &demos.t[n];
                let start: Vec<f64> = (0..3)
                    .map(|a| demos.pos[n][a] * demos.scale + demos.goal[a])
                    .collect();
                let mut out = vec![0.0; t.len() * 3];
                m.generate(&start, t, &mut out);
                for (k, p) in out.chunks_exact(3).enumerate() {
                    let d: f64 = (0..3)
                        .map(|a| {
                            (p[a] - demos.pos[n][k * 3 + a] * demos.scale - demos.goal[a]).powi(2)
                        })
                        .sum();
                    total += d.sqrt() / t.len() as f64;
                }
            }
            total / demos.pos.len() as f64
        };
        let (trained, untrained) = (error(&model), error(&identity));
        assert!(
            trained < 0.5 * untrained,
            "mean error {trained} vs identity {untrained}"
        );
        // Every start of a 5^3 grid over the data box (+10 %) reaches the goal.
        let starts = crate::metrics::grid_starts(
            &model.meta.data.bbox_min,
            &model.meta.data.bbox_max,
            5,
            0.1,
        );
        let horizon = [CONVERGENCE_HORIZON_FACTOR * 4.0 * model.meta.data.duration_s];
        for s in starts.chunks_exact(3) {
            let mut end = [0.0; 3];
            model.generate(s, &horizon, &mut end);
            let miss = crate::metrics::final_distance(&end, &model.meta.goal).unwrap();
            assert!(
                miss < CONVERGENCE_TOL,
                "start {s:?} ends {miss} from the goal"
            );
        }
        let dir = crate::fsutil::scratch_dir("motion-3d").unwrap();
        model.save(&dir).unwrap();
        let back = MotionModel::load_for(&dir, "synthetic", 3).unwrap();
        let times = [0.0, 0.3, 1.0];
        let (mut a, mut b) = ([0.0; 9], [0.0; 9]);
        model.generate(&[10.0, -5.0, 20.0], &times, &mut a);
        back.generate(&[10.0, -5.0, 20.0], &times, &mut b);
        assert_eq!(a, b);
    }

    #[test]
    fn bad_options_and_data_are_errors() {
        let demos = synthetic(2);
        let mut config = small_config();
        config.lr = f64::NAN;
        assert!(matches!(
            train(&demos, &config, |_, _| {}),
            Err(TrainError::BadOption { field: "lr", .. })
        ));
        let mut config = small_config();
        config.flow.dim = 3;
        assert!(matches!(
            train(&demos, &config, |_, _| {}),
            Err(TrainError::BadOption { field: "dim", .. })
        ));
        for (field, set) in [
            (
                "clock_weight",
                (|c: &mut TrainConfig| c.clock_weight = -1.0) as fn(&mut _),
            ),
            ("path_velocity_weight", |c| {
                c.path_velocity_weight = f64::INFINITY
            }),
            ("path_warmup", |c| c.path_warmup = 1.5),
            ("path_step_share", |c| c.path_step_share = f64::NAN),
            ("clip_ratio", |c| c.clip_ratio = 0.5),
            ("clip_ratio", |c| c.clip_ratio = f64::NAN),
        ] {
            let mut config = small_config();
            set(&mut config);
            match train(&demos, &config, |_, _| {}) {
                Err(TrainError::BadOption { field: f, .. }) => assert_eq!(f, field),
                other => panic!("{field}: {:?}", other.map(|_| ())),
            }
        }
        let nan = vec![vec![f64::NAN, 0.0, 0.0, 0.0]];
        let err = Demos::new(2, &nan, &[vec![0.0; 4]], &[vec![0.0, 0.1]], 1, "x", "-").unwrap_err();
        assert!(err.to_string().contains("not finite"), "{err}");
    }
}

/// Experiments behind the defaults (run by hand, `--ignored --nocapture`); `MOTION_EXP`
/// selects configurations, `MOTION_EXP_SHAPES` the shapes.
#[cfg(test)]
mod experiments {
    use super::*;

    /// `MOTION_DUMP=FILE MOTION_EXP_SHAPES=NAME`: the demonstrations and the reproductions
    /// (from the demo starts at their times, with and without the inference tables) as JSON.
    #[test]
    #[ignore]
    fn dump_reproductions() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/lasa");
        let name = std::env::var("MOTION_EXP_SHAPES").unwrap_or_else(|_| "GShape".into());
        let out = std::env::var("MOTION_DUMP").expect("MOTION_DUMP=FILE");
        let shape = crate::lasa::load_shape(&name, &dir).unwrap();
        let mut c = TrainConfig::default();
        if let Ok(v) = std::env::var("MOTION_ONSET") {
            c.onset_fraction = v.parse().unwrap();
        }
        let demos = Demos::from_lasa(&shape, 1).unwrap();
        let (model, _) = train(&demos, &c, |_, _| {}).unwrap();
        let mut exact = model.clone();
        exact.fast = None;
        let mut rows = Vec::new();
        for d in &shape.demos {
            let pos = d.pos_row_major();
            let mut fast = vec![0.0; pos.len()];
            let mut slow = vec![0.0; pos.len()];
            model.generate(&pos[..2], &d.t, &mut fast);
            exact.generate(&pos[..2], &d.t, &mut slow);
            rows.push(serde_json::json!({"demo": pos, "tables": fast, "exact": slow}));
        }
        std::fs::write(out, serde_json::to_string(&rows).unwrap()).unwrap();
    }

    #[test]
    #[ignore]
    fn compare_configurations() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/lasa");
        let shapes = std::env::var("MOTION_EXP_SHAPES")
            .unwrap_or_else(|_| "Angle,Sine,GShape,Multi_Models_1".into());
        let spec = std::env::var("MOTION_EXP").unwrap_or_default();
        for item in spec.split(';').filter(|s| !s.is_empty()) {
            let mut c = TrainConfig::default();
            // `aniso=1`: train on the shape with each axis stretched to the larger extent
            // (per-axis normalisation, as the public SDS-EF does), score back in mm.
            let mut aniso = false;
            // `warp=D`: train on the shape under the radial map
            // `x (|x|^2 + D^2)^(-1/4) D^(1/2)` (D in mm; nearly the identity within D of the
            // goal, a square root beyond; velocities by its Jacobian), score back in mm.
            let mut warp = 0.0f64;
            // `proto=1`: train on demos 1-4 and score under `lasa-protocol v1`
            // (`crate::protocol::score_flow`), as `lasa bench --protocol v1` does.
            let mut proto = false;
            // `rot=DEG`: train on the shape turned by DEG about the goal, score turned back.
            let mut rot = 0.0f64;
            // `corr=H`: the local correction at a bandwidth of H mm (per shape, over its
            // normalisation), where `lc=` gives it in normalised units.
            let mut corr = 0.0f64;
            for kv in item.split(',') {
                let (k, v) = kv.split_once('=').unwrap();
                match k {
                    "steps" => c.steps = v.parse().unwrap(),
                    "batch" => c.batch = v.parse().unwrap(),
                    "lr" => c.lr = v.parse().unwrap(),
                    "l" => c.flow.length_scale = v.parse().unwrap(),
                    "gl" => c.flow.gate_length_scale = Some(v.parse().unwrap()),
                    "loss" => c.loss = v.parse().unwrap(),
                    "energy" => c.energy_weight = v.parse().unwrap(),
                    "end" => c.end_ratio = v.parse().unwrap(),
                    "layers" => c.flow.layers = v.parse().unwrap(),
                    "features" => c.flow.features = v.parse().unwrap(),
                    "threads" => c.threads = v.parse().unwrap(),
                    "wd" => c.weight_decay = v.parse().unwrap(),
                    "onset" => c.onset_fraction = v.parse().unwrap(),
                    "ft" => c.finite_time = v.parse().unwrap(),
                    "arrive" => c.arrival_fraction = v.parse().unwrap(),
                    "vel" => c.velocity_weight = v.parse().unwrap(),
                    "clock" => c.clock_weight = v.parse().unwrap(),
                    "warm" => c.path_warmup = v.parse().unwrap(),
                    "share" => c.path_step_share = v.parse().unwrap(),
                    "pvel" => c.path_velocity_weight = v.parse().unwrap(),
                    "lc" => c.local_correction = v.parse().unwrap(),
                    "endw" => c.end_weight = v.parse().unwrap(),
                    "sched" => c.lr_schedule = v.parse().unwrap(),
                    "draws" => c.draws = v.parse().unwrap(),
                    "best" => c.keep_best = v == "1",
                    "clip" => c.clip_ratio = v.parse().unwrap(),
                    "seed" => {
                        c.seed = v.parse().unwrap();
                        c.flow.seed = c.seed;
                    }
                    "aniso" => aniso = v == "1",
                    "warp" => warp = v.parse().unwrap(),
                    "proto" => proto = v == "1",
                    "rot" => rot = v.parse::<f64>().unwrap().to_radians(),
                    "corr" => corr = v.parse().unwrap(),
                    other => panic!("{other}"),
                }
            }
            let mut all = Vec::new();
            let mut all_proto = Vec::new();
            let mut secs = 0.0;
            for name in shapes.split(',') {
                let shape = crate::lasa::load_shape(name, &dir).unwrap();
                let t = Instant::now();
                let k = if aniso {
                    let extent = |a: usize| {
                        shape
                            .demos
                            .iter()
                            .flat_map(|d| d.pos.iter().map(move |p| p[a].abs()))
                            .fold(0.0f64, f64::max)
                    };
                    let (ex, ey) = (extent(0), extent(1));
                    [ex.max(ey) / ex, ex.max(ey) / ey]
                } else {
                    [1.0, 1.0]
                };
                // Stretched, then turned (the warp below is radial, so it commutes with the
                // turn).
                let turn = nalgebra::Rotation2::new(rot);
                let turn_back = turn.inverse();
                let mut stretched = shape.clone();
                for d in &mut stretched.demos {
                    for p in d
                        .pos
                        .iter_mut()
                        .chain(d.vel.iter_mut())
                        .chain(d.acc.iter_mut())
                    {
                        *p = turn * nalgebra::Vector2::new(p.x * k[0], p.y * k[1]);
                    }
                }
                let warp_point = |x: [f64; 2]| -> ([f64; 2], [[f64; 2]; 2]) {
                    if warp <= 0.0 {
                        return (x, [[1.0, 0.0], [0.0, 1.0]]);
                    }
                    let q = x[0] * x[0] + x[1] * x[1] + warp * warp;
                    let g = warp.sqrt() * q.powf(-0.25);
                    let h = -0.5 * warp.sqrt() * q.powf(-1.25);
                    let j = [
                        [g + h * x[0] * x[0], h * x[0] * x[1]],
                        [h * x[0] * x[1], g + h * x[1] * x[1]],
                    ];
                    ([g * x[0], g * x[1]], j)
                };
                let unwarp = |p: &mut [f64]| {
                    if warp <= 0.0 {
                        return;
                    }
                    let f2 = p[0] * p[0] + p[1] * p[1];
                    if f2 == 0.0 {
                        return;
                    }
                    let f4 = f2 * f2;
                    let d2 = warp * warp;
                    let u = (f4 + (f4 * f4 + 4.0 * d2 * d2 * f4).sqrt()) / (2.0 * d2);
                    let k = u.sqrt() / f2.sqrt();
                    p[0] *= k;
                    p[1] *= k;
                };
                for d in &mut stretched.demos {
                    for i in 0..d.pos.len() {
                        let (p, j) = warp_point([d.pos[i].x, d.pos[i].y]);
                        let mv = |v: &mut nalgebra::Vector2<f64>| {
                            let (a, b) = (v.x, v.y);
                            v.x = j[0][0] * a + j[0][1] * b;
                            v.y = j[1][0] * a + j[1][1] * b;
                        };
                        mv(&mut d.vel[i]);
                        mv(&mut d.acc[i]);
                        d.pos[i].x = p[0];
                        d.pos[i].y = p[1];
                    }
                }
                if proto {
                    assert!(
                        !aniso && warp <= 0.0 && rot == 0.0,
                        "proto=1 scores the shape as recorded"
                    );
                    stretched = crate::protocol::training_shape(&stretched).unwrap();
                }
                let demos = Demos::from_lasa(&stretched, c.stride).unwrap();
                // `MOTION_CURVE=N`: print the mean loss of every N steps.
                let window: usize = std::env::var("MOTION_CURVE")
                    .ok()
                    .and_then(|v| v.parse().ok())
                    .unwrap_or(0);
                let mut sum = 0.0;
                let mut curve = Vec::new();
                let mut c = c.clone();
                if corr > 0.0 {
                    c.local_correction = corr / demos.scale;
                }
                let (model, rep) = train(&demos, &c, |step, l| {
                    sum += l;
                    if window > 0 && (step + 1).is_multiple_of(window) {
                        curve.push(format!("{:.2e}", sum / window as f64));
                        sum = 0.0;
                    }
                })
                .unwrap();
                if window > 0 {
                    println!("  curve {item} {name}: {}", curve.join(" "));
                }
                let s = t.elapsed().as_secs_f64();
                secs += s;
                if proto {
                    let p = crate::protocol::score_flow(&model, &shape).unwrap();
                    println!(
                        "  {item} {name}: proto train dtw {:.3} held-out dtw {:.3} sea {:.1} frechet {:.2} spurious {} moving {} loss {:.2e} clipped {} {s:.2}s",
                        p.train.dtw_per_point_mm,
                        p.test.dtw_per_point_mm,
                        p.test.sea_mm2,
                        p.test.frechet_mm,
                        p.start_grid.spurious,
                        p.start_grid.moving,
                        rep.final_loss,
                        rep.clipped_steps
                    );
                    all_proto.push(p);
                    continue;
                }
                let horizon = CONVERGENCE_HORIZON_FACTOR * model.meta.data.duration_s;
                let goal = turn_back * nalgebra::Vector2::new(model.goal()[0], model.goal()[1]);
                let mut goal = [goal.x, goal.y];
                unwarp(&mut goal);
                let goal = [goal[0] / k[0], goal[1] / k[1]];
                let sc = score_lasa_rollout(&shape, &goal, horizon, |start, times, out| {
                    let (st, _) = warp_point([start[0] * k[0], start[1] * k[1]]);
                    let st = turn * nalgebra::Vector2::from(st);
                    model.generate(st.as_slice(), times, out);
                    for p in out.chunks_exact_mut(2) {
                        let back = turn_back * nalgebra::Vector2::new(p[0], p[1]);
                        (p[0], p[1]) = (back.x, back.y);
                        unwarp(p);
                        p[0] /= k[0];
                        p[1] /= k[1];
                    }
                })
                .unwrap();
                println!(
                    "  {item} {name}: dtw {:.3} sea {:.1} vel {:.2} fin {:.3} conv {:.3} cp/demo {:.3} per start {:.3}-{:.3} len/demo {:.3} peak {:.2} turn {:.1}/{:.1} loss {:.2e} clipped {} {s:.2}s",
                    sc.dtw_mm,
                    sc.sea_mm2,
                    sc.vel_rmse_mm_s,
                    sc.final_error_mm,
                    sc.converged_fraction,
                    sc.cp_ratio(),
                    sc.cp_ratio_lowest,
                    sc.cp_ratio_highest,
                    sc.path_length_ratio,
                    sc.peak_speed_ratio,
                    sc.max_turn_deg,
                    sc.demo_max_turn_deg,
                    rep.final_loss,
                    rep.clipped_steps
                );
                all.push(sc);
            }
            if proto {
                let m = crate::protocol::ProtocolMean::of(&all_proto);
                println!(
                    "{item}: MEAN proto train dtw {:.3} held-out dtw {:.3} sea {:.1} frechet {:.2} spurious {:.2} time {:.2}s",
                    m.train.dtw_per_point_mm,
                    m.test.dtw_per_point_mm,
                    m.test.sea_mm2,
                    m.test.frechet_mm,
                    m.start_grid.spurious,
                    secs / all_proto.len().max(1) as f64
                );
                continue;
            }
            let m = crate::metrics::ShapeScores::mean(&all);
            println!(
                "{item}: MEAN dtw {:.3} sea {:.1} vel {:.2} fin {:.3} conv {:.3} time {:.2}s",
                m.dtw_mm,
                m.sea_mm2,
                m.vel_rmse_mm_s,
                m.final_error_mm,
                m.converged_fraction,
                secs / all.len() as f64
            );
        }
    }
}
