//! `impedance-lfd lasa train|reproduce|bench|figures`: the motion model on LASA.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::{Args, Subcommand};
use serde::Serialize;

use impedance_lfd_core::lasa::{self, LASA_SHAPES, LasaShape};
use impedance_lfd_core::metrics::ShapeScores;
use impedance_lfd_core::motion::figures;
use impedance_lfd_core::motion::kmp::{self, DemoKmp, KmpDemoOptions};
use impedance_lfd_core::motion::model::MotionModel;
use impedance_lfd_core::motion::modulation::{
    self, ModulationOptions, RegionPolicy, ReproduceReport, ReproduceRequest, RolloutOptions,
};
use impedance_lfd_core::motion::reference_ef::{self, ReferenceConfig};
use impedance_lfd_core::motion::train::{self, Demos, LossKind, LrSchedule, TrainConfig};
use impedance_lfd_core::protocol::{self, ProtocolMean, ProtocolScores, SplitScores};

use super::output::{Table, print_json};

/// The motion-model subcommands of `lasa`. New variants go here with a match arm in [`run`].
#[derive(Debug, Subcommand)]
pub enum MotionCommand {
    /// Train the motion model on one shape, save it and print its metrics.
    Train {
        /// A shape name (see `lasa list`) or a path to a LASA .mat file.
        #[arg(long)]
        shape: String,
        /// Directory to save the model in (default: models/<shape>-<method>).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Replace a model already in the output directory.
        #[arg(long)]
        force: bool,
        #[command(flatten)]
        model: ModelArgs,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Train and score one method on several shapes: every metric and the training time.
    /// With `--protocol v1`, the frozen benchmark protocol `lasa-protocol v1`: train on
    /// demos 1-4, score on them and on the held-out demos 5-7 (DTW as a sum, per point and
    /// per matched pair; SEA; position RMSE; velocity RMSE on demo states and along the
    /// reproduction; discrete Fréchet; final error), count spurious attractors on a 16x16
    /// start grid; mm, mm/s, mm^2 (README: "Benchmark protocol").
    Bench {
        /// `all` or a comma-separated list of shape names.
        #[arg(long, default_value = "all")]
        shapes: String,
        /// Score under a frozen benchmark protocol instead: `v1` (the only version).
        #[arg(long, value_name = "VERSION")]
        protocol: Option<String>,
        #[command(flatten)]
        model: ModelArgs,
        /// Print JSON: {"method", "shapes": [{"name", "dtw_mm", ...}], "mean": {...}}.
        #[arg(long)]
        json: bool,
    },
    /// Generate motions from a saved model (or train one first with --shape), passing via
    /// points and avoiding circular obstacles without retraining (eq. 11-14).
    Reproduce(ReproduceArgs),
    /// Write the motion figures (Fig. 6-8 style PNGs) and Table 1 (markdown) into a directory.
    Figures {
        /// Output directory (created if missing).
        #[arg(long)]
        out: PathBuf,
        /// Comma-separated shapes to draw; Table 1 uses the first.
        #[arg(long, default_value = "GShape,Angle,Sine")]
        shapes: String,
        /// Use this saved model (one shape only) instead of training.
        #[arg(long = "model", value_name = "DIR")]
        model_dir: Option<PathBuf>,
        #[command(flatten)]
        train: ModelArgs,
        /// Print JSON: {"files": [...], "table1": {...}} (sdsef-velocity: {"files": [...]}).
        #[arg(long)]
        json: bool,
        /// Write over the figures and tables already in --out.
        #[arg(long)]
        force: bool,
    },
}

// The options of `lasa reproduce`; its help is the doc comment of `MotionCommand::Reproduce`.
#[derive(Debug, Args)]
pub struct ReproduceArgs {
    /// A model directory written by `lasa train`.
    #[arg(long = "model", value_name = "DIR")]
    model_dir: Option<PathBuf>,
    /// The shape: trains a model first when no --model is given, else checks the model
    /// was trained on it.
    #[arg(long)]
    shape: Option<String>,
    /// A start `x,y` in mm (repeatable); default: the demonstrations' starts.
    #[arg(long = "start", value_name = "X,Y", allow_hyphen_values = true)]
    starts: Vec<String>,
    /// A via point `x,y` in mm (repeatable); passed in order of energy.
    #[arg(long = "via", value_name = "X,Y", allow_hyphen_values = true)]
    vias: Vec<String>,
    /// A circular obstacle `x,y,r` in mm (repeatable): its safety boundary.
    #[arg(long = "obstacle", value_name = "X,Y,R", allow_hyphen_values = true)]
    obstacles: Vec<String>,
    /// A new goal `x,y` in mm (default: the demonstrations' goal).
    #[arg(long, value_name = "X,Y", allow_hyphen_values = true)]
    goal: Option<String>,
    /// Samples per trajectory (default: as the demonstrations, 1000 for LASA).
    #[arg(long)]
    samples: Option<usize>,
    /// Accept starts and via points outside the data region (+10 %) with a warning
    /// instead of an error.
    #[arg(long)]
    allow_outside: bool,
    /// Save the model trained for --shape here.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Replace a model already in --out.
    #[arg(long)]
    force: bool,
    #[command(flatten)]
    train: ModelArgs,
    /// Print JSON: {"trajectories": [{"start", "points", "via_pass_mm", "via_unreachable",
    /// "min_clearance_mm", ...}]}.
    #[arg(long)]
    json: bool,
}

/// Parses `x,y` (finite numbers).
fn parse_point(text: &str) -> Result<[f64; 2], String> {
    let v = parse_numbers(text, 2, "x,y")?;
    Ok([v[0], v[1]])
}

/// Parses `x,y,r` (finite numbers; the radius is checked by the modulation).
fn parse_circle(text: &str) -> Result<[f64; 3], String> {
    let v = parse_numbers(text, 3, "x,y,r")?;
    Ok([v[0], v[1], v[2]])
}

/// Without `force`, an error if `dir` already holds a saved model (checked before
/// training, so no time is lost).
fn refuse_to_replace_model(dir: &std::path::Path, force: bool) -> anyhow::Result<()> {
    if force {
        return Ok(());
    }
    let existing: Vec<PathBuf> = [
        impedance_lfd_core::motion::model::SIDECAR_FILE,
        impedance_lfd_core::motion::model::WEIGHTS_FILE,
    ]
    .iter()
    .map(|f| dir.join(f))
    .filter(|p| p.symlink_metadata().is_ok())
    .collect();
    super::output::replace_or_refuse(&existing, false)
}

/// Largest coordinate or radius accepted on the command line, mm (LASA spans about 50 mm).
pub(super) const MAX_COORDINATE_MM: f64 = 1e4;
/// Most samples per reproduced trajectory (LASA demonstrations have 1000).
const MAX_SAMPLES: usize = 1_000_000;

pub(super) fn parse_numbers(text: &str, n: usize, form: &str) -> Result<Vec<f64>, String> {
    let parts: Vec<&str> = text.split(',').map(str::trim).collect();
    if parts.len() != n {
        return Err(format!(
            "'{text}': expected {form} ({n} comma-separated numbers)"
        ));
    }
    parts
        .iter()
        .map(|p| match p.parse::<f64>() {
            Ok(v) if v.is_finite() && v.abs() <= MAX_COORDINATE_MM => Ok(v),
            Ok(v) if v.is_finite() => {
                Err(format!("'{text}': {v} is beyond +-{MAX_COORDINATE_MM} mm"))
            }
            Ok(v) => Err(format!("'{text}': {v} is not a finite number")),
            Err(_) => Err(format!("'{text}': '{p}' is not a number (expected {form})")),
        })
        .collect()
}

/// Method and model options shared by `train` and `bench`; unset options take the method's
/// defaults (sdsef: 8 layers x 128 features, length scale 0.8, gate length scale 0.25, path loss, 3000 steps of 128 samples, lr 3e-3;
/// sdsef-velocity, `bench` only: the public reference's pipeline and model, 10 x 200, length
/// scale 0.45, lr 1e-4, full batch, 5000 epochs).
#[derive(Debug, Clone, Args, Serialize)]
pub struct ModelArgs {
    /// sdsef (this project's modified SDS-EF), sdsef-velocity (the public SDS-EF rebuilt,
    /// `bench` only) or kmp (`bench` only).
    #[arg(long, default_value = "sdsef")]
    pub method: String,
    /// Coupling layers.
    #[arg(long)]
    pub layers: Option<usize>,
    /// Random features per s / t net.
    #[arg(long)]
    pub features: Option<usize>,
    /// Length scale of the features, normalised units.
    #[arg(long, allow_hyphen_values = true)]
    pub length_scale: Option<f64>,
    /// Length scale of the swish gates of the translations (sdsef), normalised units
    /// (default 0.25; the length scale's value gives the paper's one scale).
    #[arg(long, allow_hyphen_values = true)]
    pub gate_length_scale: Option<f64>,
    /// Seed of the features and of the mini-batches.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Optimiser steps (sdsef) or epochs (sdsef-velocity).
    #[arg(long)]
    pub steps: Option<usize>,
    /// Mini-batch size (sdsef).
    #[arg(long)]
    pub batch: Option<usize>,
    /// Learning rate (sdsef: default 3e-3; sdsef-velocity: 1e-4).
    #[arg(long, allow_hyphen_values = true)]
    pub lr: Option<f64>,
    /// AdamW's decoupled weight decay (sdsef), >= 0.
    #[arg(long, allow_hyphen_values = true)]
    pub weight_decay: Option<f64>,
    /// Learning-rate schedule (sdsef): constant or cosine (decay to 1 % of --lr at the
    /// last step).
    #[arg(long)]
    pub lr_schedule: Option<String>,
    /// Loss (sdsef): path (default), trajectory or latent.
    #[arg(long)]
    pub loss: Option<String>,
    /// Weight of the clock term of the path loss (sdsef), 0 = off.
    #[arg(long, allow_hyphen_values = true)]
    pub clock_weight: Option<f64>,
    /// Path loss (sdsef): this share of the steps, first, are trajectory steps, in [0, 1].
    #[arg(long, allow_hyphen_values = true)]
    pub path_warmup: Option<f64>,
    /// Path loss (sdsef): after the warm-up, this share of the steps are path steps, the
    /// others trajectory steps, interleaved, in [0, 1].
    #[arg(long, allow_hyphen_values = true)]
    pub path_step_share: Option<f64>,
    /// Weight of the velocity term of the path loss (sdsef), 0 = off.
    #[arg(long, allow_hyphen_values = true)]
    pub path_velocity_weight: Option<f64>,
    /// Bandwidth of the local correction fitted after training (sdsef), normalised units
    /// (the data divided by its largest distance from the goal); 0 = none. Default 0.1.
    #[arg(long, allow_hyphen_values = true)]
    pub local_correction: Option<f64>,
    /// Weight of the start-energy constraint (sdsef), 0 = off.
    #[arg(long, allow_hyphen_values = true)]
    pub energy_weight: Option<f64>,
    /// alpha is set so that e^(-alpha T) equals this at the mean demo duration T.
    #[arg(long, allow_hyphen_values = true)]
    pub end_ratio: Option<f64>,
    /// Gradient threads.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Independent draws (sdsef) trained side by side, seeds `seed`, `seed + 1`, ..., the
    /// threads shared among them; the one whose kept window (its last 5 % of the steps, or
    /// with --keep-best its best) has the lowest mean loss is kept. 1 to 16, default 1.
    #[arg(long)]
    pub draws: Option<usize>,
    /// Keep the parameters at the end of the lowest-loss window (5 % of the steps) of the
    /// second half, not the last step's (sdsef).
    #[arg(long)]
    pub keep_best: bool,
    /// Gradient guard (sdsef): after 50 steps, a gradient longer than this many times the
    /// running mean of the norms is scaled down to that bound; 0 (the default) = off, else
    /// above 1 (README, "Why c_p stays short": 10 rescues a draw that goes astray).
    #[arg(long)]
    pub clip_ratio: Option<f64>,
    /// Onset trimming (sdsef): each demo's clock starts when its speed reaches this share
    /// of its peak; 0 = off.
    #[arg(long)]
    pub onset_fraction: Option<f64>,
    /// Weight of the velocity term of the trajectory loss (sdsef), 0 = off.
    #[arg(long)]
    pub velocity_weight: Option<f64>,
    /// Weight of the end term of the trajectory loss (sdsef), 0 = off.
    #[arg(long)]
    pub end_weight: Option<f64>,
    /// Latent law (sdsef, trajectory loss): finite-time (default; `yd = -alpha (y + eps
    /// y/|y|)`, arrives at the goal) or exponential (eq. 4, `yd = -alpha y`).
    #[arg(long)]
    pub latent_law: Option<String>,
    /// Finite-time law (sdsef): a start of the mean latent radius arrives at this fraction
    /// of the mean demo duration, in (0, 1].
    #[arg(long)]
    pub arrival_fraction: Option<f64>,
}

/// Which method a bench or train runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Method {
    Sdsef,
    SdsefVelocity,
    Kmp,
}

impl Method {
    fn parse(s: &str) -> anyhow::Result<Self> {
        match s {
            "sdsef" => Ok(Self::Sdsef),
            "sdsef-velocity" => Ok(Self::SdsefVelocity),
            "kmp" => Ok(Self::Kmp),
            other => {
                anyhow::bail!("unknown method '{other}': expected sdsef, sdsef-velocity or kmp")
            }
        }
    }

    fn name(self) -> &'static str {
        match self {
            Self::Sdsef => "sdsef",
            Self::SdsefVelocity => "sdsef-velocity",
            Self::Kmp => "kmp",
        }
    }
}

fn finite(name: &str, v: Option<f64>) -> anyhow::Result<Option<f64>> {
    match v {
        Some(x) if !x.is_finite() => anyhow::bail!("--{name} {x}: must be a finite number"),
        other => Ok(other),
    }
}

impl ModelArgs {
    fn train_config(&self) -> anyhow::Result<TrainConfig> {
        let mut c = TrainConfig::default();
        if let Some(v) = self.layers {
            c.flow.layers = v;
        }
        if let Some(v) = self.features {
            c.flow.features = v;
        }
        if let Some(v) = finite("length-scale", self.length_scale)? {
            c.flow.length_scale = v;
        }
        if let Some(v) = finite("gate-length-scale", self.gate_length_scale)? {
            c.flow.gate_length_scale = Some(v);
        }
        if let Some(v) = self.seed {
            c.flow.seed = v;
            c.seed = v;
        }
        if let Some(v) = self.steps {
            c.steps = v;
        }
        if let Some(v) = self.batch {
            c.batch = v;
        }
        if let Some(v) = finite("lr", self.lr)? {
            c.lr = v;
        }
        if let Some(v) = finite("weight-decay", self.weight_decay)? {
            c.weight_decay = v;
        }
        if let Some(v) = &self.loss {
            c.loss = v.parse::<LossKind>().map_err(anyhow::Error::msg)?;
        }
        if let Some(v) = &self.lr_schedule {
            c.lr_schedule = v
                .parse::<LrSchedule>()
                .map_err(|e| anyhow::anyhow!("--lr-schedule: {e}"))?;
        }
        if let Some(v) = finite("energy-weight", self.energy_weight)? {
            c.energy_weight = v;
        }
        if let Some(v) = finite("end-ratio", self.end_ratio)? {
            c.end_ratio = v;
        }
        if let Some(v) = self.threads {
            c.threads = v;
        }
        if let Some(v) = self.draws {
            c.draws = v;
        }
        if self.keep_best {
            c.keep_best = true;
        }
        if let Some(v) = finite("clip-ratio", self.clip_ratio)? {
            c.clip_ratio = v;
        }
        if let Some(v) = finite("onset-fraction", self.onset_fraction)? {
            c.onset_fraction = v;
        }
        if let Some(v) = finite("velocity-weight", self.velocity_weight)? {
            c.velocity_weight = v;
        }
        if let Some(v) = finite("end-weight", self.end_weight)? {
            c.end_weight = v;
        }
        if let Some(v) = finite("clock-weight", self.clock_weight)? {
            c.clock_weight = v;
        }
        if let Some(v) = finite("path-warmup", self.path_warmup)? {
            c.path_warmup = v;
        }
        if let Some(v) = finite("path-step-share", self.path_step_share)? {
            c.path_step_share = v;
        }
        if let Some(v) = finite("path-velocity-weight", self.path_velocity_weight)? {
            c.path_velocity_weight = v;
        }
        if let Some(v) = finite("local-correction", self.local_correction)? {
            c.local_correction = v;
        }
        if let Some(v) = finite("arrival-fraction", self.arrival_fraction)? {
            c.arrival_fraction = v;
        }
        if let Some(v) = &self.latent_law {
            c.finite_time = match v.as_str() {
                "finite-time" => true,
                "exponential" => false,
                other => anyhow::bail!("--latent-law {other}: expected finite-time or exponential"),
            };
        }
        c.validate()?;
        Ok(c)
    }

    /// `lasa bench --method sdsef-velocity`: the public SDS-EF's settings
    /// ([`ReferenceConfig::default`]) with the architecture, seed, epochs, lr and threads
    /// given.
    fn reference_config(&self) -> anyhow::Result<ReferenceConfig> {
        if self.loss.is_some()
            || self.batch.is_some()
            || self.lr_schedule.is_some()
            || self.weight_decay.is_some()
            || self.energy_weight.is_some()
            || self.onset_fraction.is_some()
            || self.velocity_weight.is_some()
            || self.end_weight.is_some()
            || self.clock_weight.is_some()
            || self.path_warmup.is_some()
            || self.path_step_share.is_some()
            || self.path_velocity_weight.is_some()
            || self.local_correction.is_some()
            || self.latent_law.is_some()
            || self.arrival_fraction.is_some()
            || self.gate_length_scale.is_some()
            || self.draws.is_some()
            || self.keep_best
            || self.clip_ratio.is_some()
        {
            anyhow::bail!(
                "--loss, --batch, --lr-schedule, --weight-decay, --energy-weight, --onset-fraction, --velocity-weight, --end-weight, --clock-weight, --path-warmup, --path-step-share, --path-velocity-weight, --local-correction, --latent-law, --arrival-fraction, --gate-length-scale, --draws, --keep-best and --clip-ratio apply to --method sdsef only (sdsef-velocity is the reference's full-batch velocity matching)"
            );
        }
        if self.end_ratio.is_some() {
            anyhow::bail!(
                "--end-ratio does not apply to `lasa bench --method sdsef-velocity` (the reference learns its speed)"
            );
        }
        let mut c = ReferenceConfig::default();
        if let Some(v) = self.layers {
            c.layers = v;
        }
        if let Some(v) = self.features {
            c.features = v;
        }
        if let Some(v) = finite("length-scale", self.length_scale)? {
            c.length_scale = v;
        }
        if let Some(v) = self.seed {
            c.seed = v;
        }
        if let Some(v) = self.steps {
            c.epochs = v;
        }
        if let Some(v) = finite("lr", self.lr)? {
            c.lr = v;
        }
        if let Some(v) = self.threads {
            c.threads = v;
        }
        c.validate()?;
        Ok(c)
    }
}

/// A progress bar on stderr when it is a terminal, hidden otherwise.
pub(super) fn progress_bar(len: usize, label: &str) -> indicatif::ProgressBar {
    if !std::io::stderr().is_terminal() {
        return indicatif::ProgressBar::hidden();
    }
    let bar = indicatif::ProgressBar::new(len as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{prefix} [{elapsed_precise}] {bar:30} {pos}/{len} loss {msg}",
        )
        .expect("valid template"),
    );
    bar.set_prefix(label.to_owned());
    bar
}

/// Trains `method` on `shape` (with a progress bar): the model and the wall seconds.
fn train_shape(
    shape: &LasaShape,
    method: Method,
    args: &ModelArgs,
) -> anyhow::Result<(MotionModel, f64)> {
    let started = Instant::now();
    let model = match method {
        Method::Sdsef => {
            let config = args.train_config()?;
            let demos = Demos::from_lasa(shape, config.stride)?;
            let bar = progress_bar(config.steps, &shape.name);
            let (model, _) = train::train(&demos, &config, |step, loss| {
                if step % 10 == 0 {
                    bar.set_position(step as u64);
                    bar.set_message(format!("{loss:.3e}"));
                }
            })
            .with_context(|| format!("training {}", shape.name))?;
            bar.finish_and_clear();
            model
        }
        Method::SdsefVelocity => return Err(reference_unavailable()),
        Method::Kmp => return Err(kmp_unavailable()),
    };
    Ok((model, started.elapsed().as_secs_f64()))
}

/// `lasa bench --method kmp`: KMP fitted to the shape's demonstrations (GMR reference,
/// docs/method.md#kmp-baseline settings), scored like the flows; the fit time counts as training.
fn kmp_scores(shape: &LasaShape) -> anyhow::Result<(ShapeScores, f64)> {
    let started = Instant::now();
    let model = DemoKmp::fit_lasa(shape, &KmpDemoOptions::default())
        .with_context(|| format!("fitting KMP to {}", shape.name))?;
    let seconds = started.elapsed().as_secs_f64();
    let scores =
        kmp::score_lasa(&model, shape).with_context(|| format!("scoring KMP on {}", shape.name))?;
    Ok((scores, seconds))
}

/// `lasa bench --method sdsef-velocity`: the public SDS-EF rebuilt
/// ([`reference_ef`]), trained and scored like the flows.
fn reference_scores(shape: &LasaShape, args: &ModelArgs) -> anyhow::Result<(ShapeScores, f64)> {
    let (model, report) = train_reference_shape(shape, &args.reference_config()?, "")?;
    let scores = reference_ef::score_lasa(&model, shape)
        .with_context(|| format!("scoring the SDS-EF reference on {}", shape.name))?;
    Ok((scores, report.seconds))
}

/// Trains the public SDS-EF rebuilt on `shape` (with a progress bar); `which` names the
/// demonstrations used in an error (empty: all of them).
fn train_reference_shape(
    shape: &LasaShape,
    config: &ReferenceConfig,
    which: &str,
) -> anyhow::Result<(reference_ef::ReferenceEf, train::TrainReport)> {
    let bar = progress_bar(config.epochs, &shape.name);
    let trained = reference_ef::train_reference(shape, config, |epoch, loss| {
        bar.set_position(epoch as u64 + 1);
        bar.set_message(format!("{loss:.3e}"));
    })
    .with_context(|| format!("training the SDS-EF reference on {}{which}", shape.name))?;
    bar.finish_and_clear();
    Ok(trained)
}

fn kmp_unavailable() -> anyhow::Error {
    anyhow::anyhow!(
        "method 'kmp' fits no flow model to save or modulate: use sdsef here (kmp works with `lasa bench`)"
    )
}

fn reference_unavailable() -> anyhow::Error {
    anyhow::anyhow!(
        "method 'sdsef-velocity' is the public SDS-EF rebuilt, a velocity field with a learned speed integrated step by step: it neither saves as a motion model nor takes via points or obstacles, so it runs in `lasa bench` only (with or without --protocol v1); use sdsef here"
    )
}

/// The shapes of a bench, loaded, after the method's options were checked (before the first
/// long training run).
fn bench_shapes(list: &str, method: Method, model: &ModelArgs) -> anyhow::Result<Vec<LasaShape>> {
    let names = parse_shapes(list)?;
    match method {
        Method::Sdsef => {
            model.train_config()?;
        }
        Method::SdsefVelocity => {
            model.reference_config()?;
        }
        Method::Kmp => {}
    }
    let dir = impedance_lfd::lasa_dir();
    Ok(names
        .iter()
        .map(|n| lasa::load_shape(n, &dir))
        .collect::<Result<_, _>>()?)
}

/// One shape of `lasa bench --protocol v1 --json`.
#[derive(Debug, Serialize)]
struct ProtocolRow {
    name: String,
    #[serde(flatten)]
    scores: ProtocolScores,
    train_seconds: f64,
}

#[derive(Debug, Serialize)]
struct ProtocolMeanRow {
    #[serde(flatten)]
    scores: ProtocolMean,
    train_seconds: f64,
}

#[derive(Debug, Serialize)]
struct ProtocolOutput {
    protocol: protocol::ProtocolSpec,
    method: String,
    /// The model options given on the command line (null: the method's default).
    model_options: ModelArgs,
    shapes: Vec<ProtocolRow>,
    mean: ProtocolMeanRow,
}

/// `lasa bench --protocol VERSION`: every shape trained on its demos 1-4 and scored under
/// `lasa-protocol v1`.
fn protocol_bench(version: &str, list: &str, model: &ModelArgs, json: bool) -> anyhow::Result<()> {
    if !matches!(version, "v1" | "1") {
        anyhow::bail!(
            "--protocol {version}: unknown version; the protocol versions are: v1 ({} v{})",
            protocol::PROTOCOL_NAME,
            protocol::PROTOCOL_VERSION
        );
    }
    let method = Method::parse(&model.method)?;
    let shapes = bench_shapes(list, method, model)?;
    let mut rows = Vec::with_capacity(shapes.len());
    for shape in &shapes {
        let training = protocol::training_shape(shape)?;
        let started = Instant::now();
        let (scores, seconds) = match method {
            Method::Kmp => {
                let fitted = DemoKmp::fit_lasa(&training, &KmpDemoOptions::default())
                    .with_context(|| format!("fitting KMP to {} (demos 1-4)", shape.name))?;
                let seconds = started.elapsed().as_secs_f64();
                (protocol::score_kmp(&fitted, shape)?, seconds)
            }
            Method::SdsefVelocity => {
                let config = model.reference_config()?;
                let (trained, report) = train_reference_shape(&training, &config, " (demos 1-4)")?;
                (protocol::score_reference(&trained, shape)?, report.seconds)
            }
            Method::Sdsef => {
                let (trained, seconds) = train_shape(&training, method, model)?;
                (protocol::score_flow(&trained, shape)?, seconds)
            }
        };
        if !json {
            eprintln!(
                "{}: held-out dtw {:.3} mm/point, frechet {:.2} mm, spurious {}, {seconds:.2} s",
                shape.name,
                scores.test.dtw_per_point_mm,
                scores.test.frechet_mm,
                scores.start_grid.spurious
            );
        }
        rows.push(ProtocolRow {
            name: shape.name.clone(),
            scores,
            train_seconds: seconds,
        });
    }
    let all: Vec<ProtocolScores> = rows.iter().map(|r| r.scores).collect();
    let mean = ProtocolMeanRow {
        scores: ProtocolMean::of(&all),
        train_seconds: rows.iter().map(|r| r.train_seconds).sum::<f64>() / rows.len().max(1) as f64,
    };
    if json {
        return print_json(&ProtocolOutput {
            protocol: protocol::spec(),
            method: method.name().into(),
            model_options: model.clone(),
            shapes: rows,
            mean,
        });
    }
    print_protocol_table(method, &rows, &mean);
    Ok(())
}

/// The table of `lasa bench --protocol`: a train and a held-out row per shape, then the
/// mean.
fn print_protocol_table(method: Method, rows: &[ProtocolRow], mean: &ProtocolMeanRow) {
    println!(
        "{} v{}, method {}: trained on demos 1-4, scored on 1-4 (train) and 5-7 (held out); mm, mm/s, mm^2",
        protocol::PROTOCOL_NAME,
        protocol::PROTOCOL_VERSION,
        method.name()
    );
    let mut table = Table::new([
        "shape",
        "split",
        "dtw_sum",
        "dtw/point",
        "dtw/pair",
        "sea",
        "pos_rmse",
        "field_vel_rmse",
        "rollout_vel_rmse",
        "frechet",
        "final",
        "grid conv/spur/moving",
        "train_s",
    ]);
    let split_cells = |s: &SplitScores| {
        vec![
            format!("{:.1}", s.dtw_sum_mm),
            format!("{:.3}", s.dtw_per_point_mm),
            format!("{:.3}", s.dtw_per_pair_mm),
            format!("{:.1}", s.sea_mm2),
            format!("{:.3}", s.position_rmse_mm),
            s.field_velocity_rmse_mm_s
                .map_or_else(|| "n/a".to_owned(), |v| format!("{v:.3}")),
            format!("{:.3}", s.rollout_velocity_rmse_mm_s),
            format!("{:.3}", s.frechet_mm),
            format!("{:.3}", s.final_error_mm),
        ]
    };
    let mut add = |name: &str, train: &SplitScores, test: &SplitScores, grid: String, secs: f64| {
        for (split, s) in [("train", train), ("held-out", test)] {
            let mut row = vec![name.to_owned(), split.to_owned()];
            row.extend(split_cells(s));
            row.push(grid.clone());
            row.push(format!("{secs:.2}"));
            table.row(row);
        }
    };
    for r in rows {
        let g = r.scores.start_grid;
        add(
            &r.name,
            &r.scores.train,
            &r.scores.test,
            format!("{}/{}/{}", g.converged, g.spurious, g.moving),
            r.train_seconds,
        );
    }
    let g = mean.scores.start_grid;
    add(
        "mean",
        &mean.scores.train,
        &mean.scores.test,
        format!("{:.1}/{:.2}/{:.2}", g.converged, g.spurious, g.moving),
        mean.train_seconds,
    );
    table.print();
}

/// One row of `lasa bench --json`.
#[derive(Debug, Clone, Serialize)]
struct BenchRow {
    name: String,
    #[serde(flatten)]
    scores: ShapeScores,
    train_seconds: f64,
}

#[derive(Debug, Serialize)]
struct BenchMean {
    #[serde(flatten)]
    scores: ShapeScores,
    train_seconds: f64,
}

#[derive(Debug, Serialize)]
struct BenchOutput {
    method: String,
    shapes: Vec<BenchRow>,
    mean: BenchMean,
}

#[derive(Debug, Serialize)]
struct TrainOutput {
    shape: String,
    method: String,
    model_dir: String,
    #[serde(flatten)]
    scores: ShapeScores,
    train_seconds: f64,
    alpha: f64,
    scale_mm: f64,
    training: serde_json::Value,
}

fn score_cells(s: &ShapeScores, seconds: f64) -> Vec<String> {
    vec![
        format!("{:.3}", s.dtw_mm),
        format!("{:.1}", s.sea_mm2),
        format!("{:.3}", s.vel_rmse_mm_s),
        format!("{:.4}", s.final_error_mm),
        format!("{:.5}", s.smoothness_cp),
        format!("{:.3}", s.cp_ratio()),
        format!("{:.3}-{:.3}", s.cp_ratio_lowest, s.cp_ratio_highest),
        match (
            s.nearest_demo_cp_ratio_lowest,
            s.nearest_demo_cp_ratio_highest,
        ) {
            (Some(lo), Some(hi)) => format!("{lo:.3}-{hi:.3}"),
            _ => "-".to_owned(),
        },
        format!("{:.3}", s.path_length_ratio),
        format!("{:.2}", s.peak_speed_ratio),
        format!("{:.1}/{:.1}", s.max_turn_deg, s.demo_max_turn_deg),
        format!("{:.3}", s.converged_fraction),
        format!("{seconds:.2}"),
    ]
}

const COLUMNS: [&str; 14] = [
    "shape",
    "dtw_mm",
    "sea_mm2",
    "vel_rmse_mm_s",
    "final_error_mm",
    "smoothness_cp",
    "cp/demo",
    "cp/demo per start",
    "nearest demo cp/demo",
    "length/demo",
    "peak_speed/demo",
    "turn_deg rep/demo",
    "converged",
    "train_s",
];

fn parse_shapes(list: &str) -> anyhow::Result<Vec<String>> {
    if list.trim().eq_ignore_ascii_case("all") {
        return Ok(LASA_SHAPES.iter().map(|s| s.to_string()).collect());
    }
    let names: Vec<String> = list
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(str::to_owned)
        .collect();
    if names.is_empty() {
        anyhow::bail!("--shapes '{list}': expected 'all' or a comma-separated list of shape names");
    }
    Ok(names)
}

pub fn run(command: MotionCommand) -> anyhow::Result<()> {
    match command {
        MotionCommand::Train {
            shape,
            out,
            force,
            model,
            json,
        } => train_command(&shape, out, force, &model, json),
        MotionCommand::Bench {
            shapes,
            protocol: Some(version),
            model,
            json,
        } => protocol_bench(&version, &shapes, &model, json),
        MotionCommand::Bench {
            shapes,
            protocol: None,
            model,
            json,
        } => bench_command(&shapes, &model, json),
        MotionCommand::Reproduce(args) => reproduce_command(args),
        MotionCommand::Figures {
            out,
            shapes,
            model_dir,
            train,
            json,
            force,
        } => {
            if !force {
                super::output::replace_or_refuse(&super::output::existing_figures(&out), false)?;
            }
            figures_command(&out, &shapes, model_dir.as_deref(), &train, json)
        }
    }
}

/// `lasa train`: trains a flow model on one shape, saves it and prints its scores.
fn train_command(
    shape: &str,
    out: Option<PathBuf>,
    force: bool,
    model: &ModelArgs,
    json: bool,
) -> anyhow::Result<()> {
    let dir = impedance_lfd::lasa_dir();
    let method = Method::parse(&model.method)?;
    if method == Method::Kmp {
        anyhow::bail!("lasa train trains a flow model (sdsef); KMP has nothing to save");
    }
    if method == Method::SdsefVelocity {
        return Err(reference_unavailable());
    }
    let shape = lasa::load_shape(shape, &dir)?;
    let out = out.unwrap_or_else(|| {
        PathBuf::from("models").join(format!("{}-{}", shape.name, method.name()))
    });
    refuse_to_replace_model(&out, force)?;
    let (trained, seconds) = train_shape(&shape, method, model)?;
    trained
        .save(&out)
        .with_context(|| format!("saving the model to {}", out.display()))?;
    let scores = train::score_lasa(&trained, &shape)?;
    if json {
        return print_json(&TrainOutput {
            shape: shape.name.clone(),
            method: method.name().into(),
            model_dir: out.display().to_string(),
            scores,
            train_seconds: seconds,
            alpha: trained.meta.alpha,
            scale_mm: trained.meta.scale,
            training: trained.meta.training.clone(),
        });
    }
    println!(
        "{} ({}): trained in {seconds:.2} s, saved to {}",
        shape.name,
        method.name(),
        out.display()
    );
    let mut table = Table::new(COLUMNS);
    let mut row = vec![shape.name.clone()];
    row.extend(score_cells(&scores, seconds));
    table.row(row);
    table.print();
    Ok(())
}

/// `lasa bench` (without `--protocol`): trains and scores one method on each shape.
fn bench_command(shapes: &str, model: &ModelArgs, json: bool) -> anyhow::Result<()> {
    let method = Method::parse(&model.method)?;
    let loaded = bench_shapes(shapes, method, model)?;
    let mut rows = Vec::new();
    for shape in &loaded {
        let (scores, seconds) = match method {
            Method::Kmp => kmp_scores(shape)?,
            Method::SdsefVelocity => reference_scores(shape, model)?,
            _ => {
                let (trained, seconds) = train_shape(shape, method, model)?;
                (train::score_lasa(&trained, shape)?, seconds)
            }
        };
        if !json {
            eprintln!(
                "{}: dtw {:.3} mm, sea {:.1} mm^2, converged {:.3}, {seconds:.2} s",
                shape.name, scores.dtw_mm, scores.sea_mm2, scores.converged_fraction
            );
        }
        rows.push(BenchRow {
            name: shape.name.clone(),
            scores,
            train_seconds: seconds,
        });
    }
    let all: Vec<ShapeScores> = rows.iter().map(|r| r.scores).collect();
    let mean = BenchMean {
        scores: ShapeScores::mean(&all),
        train_seconds: rows.iter().map(|r| r.train_seconds).sum::<f64>() / rows.len().max(1) as f64,
    };
    if json {
        return print_json(&BenchOutput {
            method: method.name().into(),
            shapes: rows,
            mean,
        });
    }
    println!("method: {}", method.name());
    let mut table = Table::new(COLUMNS);
    for r in &rows {
        let mut row = vec![r.name.clone()];
        row.extend(score_cells(&r.scores, r.train_seconds));
        table.row(row);
    }
    let mut row = vec!["mean".to_owned()];
    row.extend(score_cells(&mean.scores, mean.train_seconds));
    table.row(row);
    table.print();
    println!("{}", cp_bound_summary(&all));
    Ok(())
}

/// The c_p bound's tolerance ([`cp_bound_summary`]): within 10 % of the demonstrations'.
const CP_TOLERANCE: f64 = 0.1;

/// How many shapes meet the c_p bound (within [`CP_TOLERANCE`] of the demonstrations') in
/// each reading: the ratio of the means, every demo start, and, as the demonstrator's own
/// repeatability, every demo start with the nearest other demo as its reproduction.
fn cp_bound_summary(all: &[ShapeScores]) -> String {
    let within = |r: f64| (r - 1.0).abs() <= CP_TOLERANCE;
    let per_shape = all.iter().filter(|s| within(s.cp_ratio())).count();
    let per_start = all
        .iter()
        .filter(|s| within(s.cp_ratio_lowest) && within(s.cp_ratio_highest))
        .count();
    let nearest = all
        .iter()
        .filter(|s| {
            s.nearest_demo_cp_ratio_lowest.is_some_and(within)
                && s.nearest_demo_cp_ratio_highest.is_some_and(within)
        })
        .count();
    format!(
        "c_p within {:.0} % of the demos' on {per_shape} of {n} shapes (ratio of the means), \
         {per_start} of {n} from every demo start; the nearest other demo, as a reproduction \
         of each demo, on {nearest} of {n}",
        CP_TOLERANCE * 100.0,
        n = all.len()
    )
}

/// `lasa reproduce`: motions from a saved (or freshly trained) model through via points
/// and around obstacles.
fn reproduce_command(args: ReproduceArgs) -> anyhow::Result<()> {
    let ReproduceArgs {
        model_dir,
        shape,
        starts,
        vias,
        obstacles,
        goal,
        samples,
        allow_outside,
        out,
        force,
        train,
        json,
    } = args;
    // Points are parsed here (not by clap) so that bad input is an error like any
    // other: exit code 1 and a message naming the option.
    let points = |option: &str, values: &[String]| -> anyhow::Result<Vec<[f64; 2]>> {
        values
            .iter()
            .map(|v| parse_point(v).map_err(|e| anyhow::anyhow!("--{option} {e}")))
            .collect()
    };
    let starts = points("start", &starts)?;
    let vias = points("via", &vias)?;
    let goal = points("goal", goal.as_slice())?.first().copied();
    let obstacles: Vec<[f64; 3]> = obstacles
        .iter()
        .map(|v| parse_circle(v).map_err(|e| anyhow::anyhow!("--obstacle {e}")))
        .collect::<anyhow::Result<_>>()?;
    if let Some(n) = samples
        && !(2..=MAX_SAMPLES).contains(&n)
    {
        anyhow::bail!("--samples {n}: a trajectory needs 2 to {MAX_SAMPLES} samples");
    }
    if let Some(out) = &out {
        refuse_to_replace_model(out, force)?;
    }
    let (model, shape, trained) = model_for(model_dir.as_deref(), shape.as_deref(), &train)?;
    if let (Some(out), Some(_)) = (&out, trained) {
        model
            .save(out)
            .with_context(|| format!("saving the model to {}", out.display()))?;
    }
    let mut rollout = RolloutOptions::for_shape(&shape);
    if let Some(n) = samples {
        rollout.samples = n;
    }
    let request = ReproduceRequest {
        starts,
        via_points: vias,
        obstacles,
        goal,
        options: ModulationOptions {
            rollout,
            region_policy: if allow_outside {
                RegionPolicy::Warn
            } else {
                RegionPolicy::Reject
            },
            ..ModulationOptions::default()
        },
    };
    let report = modulation::reproduce(&model, &shape, &request)
        .with_context(|| format!("reproducing {}", shape.name))?;
    if json {
        return print_json(&ReproduceOutput {
            shape: shape.name.clone(),
            model_dir: model_dir.map(|d| d.display().to_string()),
            train_seconds: trained,
            report,
        });
    }
    print_reproduce(&shape.name, &report);
    Ok(())
}

/// The model `reproduce` works with: loaded from `model_dir` (checked against `shape` if
/// given) or trained on `shape`. Returns the model, its shape and the training seconds.
fn model_for(
    model_dir: Option<&std::path::Path>,
    shape: Option<&str>,
    train: &ModelArgs,
) -> anyhow::Result<(MotionModel, LasaShape, Option<f64>)> {
    let dir = impedance_lfd::lasa_dir();
    match (model_dir, shape) {
        (Some(model_dir), shape) => {
            let model = match shape {
                Some(name) => {
                    let shape = lasa::load_shape(name, &dir)?;
                    MotionModel::load_for(model_dir, &shape.name, 2)?
                }
                None => MotionModel::load(model_dir)?,
            };
            if model.dim() != 2 {
                anyhow::bail!(
                    "{}: a {}-D model; lasa reproduce needs a 2-D LASA model",
                    model_dir.display(),
                    model.dim()
                );
            }
            let name = model.meta.data.name.clone();
            let shape = lasa::load_shape(&name, &dir)
                .or_else(|_| lasa::load_shape(&model.meta.data.path, &dir))
                .with_context(|| {
                    format!(
                        "{}: the model's shape '{name}' cannot be loaded",
                        model_dir.display()
                    )
                })?;
            Ok((model, shape, None))
        }
        (None, Some(name)) => {
            let method = Method::parse(&train.method)?;
            let shape = lasa::load_shape(name, &dir)?;
            let (model, seconds) = train_shape(&shape, method, train)?;
            Ok((model, shape, Some(seconds)))
        }
        (None, None) => {
            anyhow::bail!("give --model DIR (a trained model) or --shape NAME (train one first)")
        }
    }
}

#[derive(Serialize)]
struct ReproduceOutput {
    shape: String,
    model_dir: Option<String>,
    /// Seconds spent training when --shape trained the model, else null.
    train_seconds: Option<f64>,
    #[serde(flatten)]
    report: ReproduceReport,
}

fn print_reproduce(shape: &str, report: &ReproduceReport) {
    println!("{shape}: {} trajectories", report.trajectories.len());
    let mut table = Table::new([
        "start_mm",
        "samples",
        "final_error_mm",
        "via_pass_mm",
        "via_unreachable",
        "min_clearance_mm",
    ]);
    for t in &report.trajectories {
        let via: Vec<String> = t.via_pass_mm.iter().map(|d| format!("{d:.2e}")).collect();
        let unreachable: Vec<String> = t.via_unreachable.iter().map(usize::to_string).collect();
        table.row([
            format!("({:.2}, {:.2})", t.start[0], t.start[1]),
            t.points.len().to_string(),
            format!("{:.4}", t.final_error_mm),
            if via.is_empty() {
                "-".into()
            } else {
                via.join(" ")
            },
            if unreachable.is_empty() {
                "-".into()
            } else {
                unreachable.join(" ")
            },
            t.min_clearance_mm.map_or("-".into(), |c| format!("{c:.3}")),
        ]);
    }
    table.print();
    for (i, t) in report.trajectories.iter().enumerate() {
        for w in &t.warnings {
            eprintln!("trajectory {i}: {w}");
        }
    }
}

/// `lasa figures --method sdsef-velocity`: per shape the public SDS-EF rebuilt, trained
/// at the given settings, and its reproduction figure (from each demonstration's start,
/// sampled like it and on until within 0.5 mm of the goal, at most 4 x its samples, as for
/// the flows). The other figures need a latent space or via points, which it has not.
fn reference_figures(
    out: &std::path::Path,
    names: &[String],
    train: &ModelArgs,
    json: bool,
) -> anyhow::Result<()> {
    let config = train.reference_config()?;
    let dir = impedance_lfd::lasa_dir();
    let mut files = Vec::new();
    for name in names {
        let shape = lasa::load_shape(name, &dir)?;
        let (model, _) = train_reference_shape(&shape, &config, "")?;
        let rollout = RolloutOptions::for_shape(&shape);
        let finish = modulation::FinishOptions::for_reproduction(&rollout);
        let reproductions: Vec<Vec<[f64; 2]>> = shape
            .demos
            .iter()
            .filter_map(|d| d.pos.first())
            .map(|p| model.reproduce(&[p.x, p.y], &rollout, &finish))
            .collect();
        let path = figures::write_reproduction_figure(&shape, &reproductions, out)
            .with_context(|| format!("drawing the reproduction figure of {}", shape.name))?;
        files.push(path.display().to_string());
    }
    if json {
        return print_json(&serde_json::json!({ "files": files }));
    }
    for f in &files {
        println!("{f}");
    }
    Ok(())
}

#[derive(Serialize)]
struct FiguresOutput {
    files: Vec<String>,
    table1: figures::Table1,
    table1_file: String,
}

/// `lasa figures`: per shape the five PNGs of [`figures::write_motion_figures`], then Table 1
/// on the first shape (four trajectories) as `table1.md`.
fn figures_command(
    out: &std::path::Path,
    shapes: &str,
    model_dir: Option<&std::path::Path>,
    train: &ModelArgs,
    json: bool,
) -> anyhow::Result<()> {
    let names = parse_shapes(shapes)?;
    if Method::parse(&train.method)? == Method::SdsefVelocity {
        if model_dir.is_some() {
            anyhow::bail!(
                "--model: the SDS-EF reference (sdsef-velocity) saves no model; its figures train it"
            );
        }
        return reference_figures(out, &names, train, json);
    }
    let models: Vec<(MotionModel, LasaShape)> = match model_dir {
        Some(dir) => {
            let (model, shape, _) = model_for(Some(dir), None, train)?;
            vec![(model, shape)]
        }
        None => names
            .iter()
            .map(|n| model_for(None, Some(n), train).map(|(m, s, _)| (m, s)))
            .collect::<anyhow::Result<_>>()?,
    };
    let mut files = Vec::new();
    for (model, shape) in &models {
        let set = figures::write_motion_figures(model, shape, out)
            .with_context(|| format!("drawing the figures of {}", shape.name))?;
        files.extend(set.files.iter().map(|f| f.display().to_string()));
    }
    let (model, shape) = &models[0];
    let table =
        figures::table1(model, shape, 4).with_context(|| format!("Table 1 on {}", shape.name))?;
    let table_path = out.join("table1.md");
    impedance_lfd_core::fsutil::write_atomic(&table_path, table.to_markdown().as_bytes())
        .with_context(|| format!("writing {}", table_path.display()))?;
    if json {
        return print_json(&FiguresOutput {
            files,
            table1: table,
            table1_file: table_path.display().to_string(),
        });
    }
    for f in &files {
        println!("{f}");
    }
    println!("{}", table_path.display());
    print!("{}", table.to_markdown());
    Ok(())
}
