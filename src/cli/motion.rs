//! `impedance-lfd lasa train|bench` (and, from other files' variants, reproduce|figures):
//! the motion model on LASA.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::{Args, Subcommand};
use serde::Serialize;

use impedance_lfd::core_lib::lasa::{self, LASA_SHAPES, LasaShape};
use impedance_lfd::core_lib::metrics::ShapeScores;
use impedance_lfd::core_lib::motion::baseline::{self, BaselineConfig};
use impedance_lfd::core_lib::motion::model::MotionModel;
use impedance_lfd::core_lib::motion::train::{self, Demos, LossKind, TrainConfig};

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
        #[command(flatten)]
        model: ModelArgs,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Train and score one method on several shapes: every metric and the training time.
    Bench {
        /// `all` or a comma-separated list of shape names.
        #[arg(long, default_value = "all")]
        shapes: String,
        #[command(flatten)]
        model: ModelArgs,
        /// Print JSON: {"method", "shapes": [{"name", "dtw_mm", ...}], "mean": {...}}.
        #[arg(long)]
        json: bool,
    },
}

/// Method and model options shared by `train` and `bench`; unset options take the method's
/// defaults (sdsef: 8 layers x 128 features, 1500 steps of 128 samples, lr 1e-3;
/// sdsef-velocity: 10 x 200, 300 full-batch epochs, lr 1e-4).
#[derive(Debug, Clone, Args)]
pub struct ModelArgs {
    /// sdsef (this project's modified SDS-EF), sdsef-velocity (the original's velocity
    /// loss, baseline) or kmp.
    #[arg(long, default_value = "sdsef")]
    pub method: String,
    /// Coupling layers.
    #[arg(long)]
    pub layers: Option<usize>,
    /// Random features per s / t net.
    #[arg(long)]
    pub features: Option<usize>,
    /// Length scale of the features, normalised units.
    #[arg(long)]
    pub length_scale: Option<f64>,
    /// Seed of the features and of the mini-batches.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Optimiser steps (sdsef) or epochs (sdsef-velocity).
    #[arg(long)]
    pub steps: Option<usize>,
    /// Mini-batch size (sdsef).
    #[arg(long)]
    pub batch: Option<usize>,
    /// Learning rate.
    #[arg(long)]
    pub lr: Option<f64>,
    /// Loss (sdsef): trajectory or latent.
    #[arg(long)]
    pub loss: Option<String>,
    /// Weight of the start-energy constraint (sdsef), 0 = off.
    #[arg(long)]
    pub energy_weight: Option<f64>,
    /// alpha is set so that e^(-alpha T) equals this at the mean demo duration T.
    #[arg(long)]
    pub end_ratio: Option<f64>,
    /// Gradient threads (sdsef).
    #[arg(long)]
    pub threads: Option<usize>,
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
        if let Some(v) = &self.loss {
            c.loss = v.parse::<LossKind>().map_err(anyhow::Error::msg)?;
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
        c.validate()?;
        Ok(c)
    }

    fn baseline_config(&self) -> anyhow::Result<BaselineConfig> {
        let mut c = BaselineConfig::default();
        if self.loss.is_some() || self.batch.is_some() || self.energy_weight.is_some() {
            anyhow::bail!(
                "--loss, --batch and --energy-weight apply to --method sdsef only (sdsef-velocity is full-batch velocity matching)"
            );
        }
        if let Some(v) = self.layers {
            c.flow.layers = v;
        }
        if let Some(v) = self.features {
            c.flow.features = v;
        }
        if let Some(v) = finite("length-scale", self.length_scale)? {
            c.flow.length_scale = v;
        }
        if let Some(v) = self.seed {
            c.flow.seed = v;
        }
        if let Some(v) = self.steps {
            c.epochs = v;
        }
        if let Some(v) = finite("lr", self.lr)? {
            c.lr = v;
        }
        if let Some(v) = finite("end-ratio", self.end_ratio)? {
            c.end_ratio = v;
        }
        c.flow.validate()?;
        Ok(c)
    }
}

/// A progress bar on stderr when it is a terminal, hidden otherwise.
fn progress_bar(len: usize, label: &str) -> indicatif::ProgressBar {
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
        Method::SdsefVelocity => {
            let config = args.baseline_config()?;
            let demos = Demos::from_lasa(shape, 1)?;
            let bar = progress_bar(config.epochs, &shape.name);
            let (model, _) = baseline::train_velocity(&demos, &config, |epoch, loss| {
                bar.set_position(epoch as u64 + 1);
                bar.set_message(format!("{loss:.3e}"));
            })
            .with_context(|| format!("training the velocity baseline on {}", shape.name))?;
            bar.finish_and_clear();
            model
        }
        Method::Kmp => return Err(kmp_unavailable()),
    };
    Ok((model, started.elapsed().as_secs_f64()))
}

/// The KMP hook of `lasa bench --method kmp`: `motion::kmp` (Table 1 baseline) is written
/// separately; until it provides a scorer this build says so instead of printing numbers.
fn kmp_scores(_shape: &LasaShape) -> anyhow::Result<(ShapeScores, f64)> {
    Err(kmp_unavailable())
}

fn kmp_unavailable() -> anyhow::Error {
    anyhow::anyhow!(
        "method 'kmp' is not available in this build: motion::kmp provides no LASA scorer yet; use sdsef or sdsef-velocity"
    )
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
        format!("{:.3}", s.converged_fraction),
        format!("{seconds:.2}"),
    ]
}

const COLUMNS: [&str; 8] = [
    "shape",
    "dtw_mm",
    "sea_mm2",
    "vel_rmse_mm_s",
    "final_error_mm",
    "smoothness_cp",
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
    let dir = impedance_lfd::lasa_dir();
    match command {
        MotionCommand::Train {
            shape,
            out,
            model,
            json,
        } => {
            let method = Method::parse(&model.method)?;
            if method == Method::Kmp {
                anyhow::bail!(
                    "lasa train trains a flow model (sdsef or sdsef-velocity); KMP has nothing to save"
                );
            }
            let shape = lasa::load_shape(&shape, &dir)?;
            let (trained, seconds) = train_shape(&shape, method, &model)?;
            let out = out.unwrap_or_else(|| {
                PathBuf::from("models").join(format!("{}-{}", shape.name, method.name()))
            });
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
        MotionCommand::Bench {
            shapes,
            model,
            json,
        } => {
            let method = Method::parse(&model.method)?;
            let names = parse_shapes(&shapes)?;
            // Validate the options once, before the first (long) training run.
            match method {
                Method::Sdsef => drop(model.train_config()?),
                Method::SdsefVelocity => drop(model.baseline_config()?),
                Method::Kmp => {}
            }
            let loaded: Vec<LasaShape> = names
                .iter()
                .map(|n| lasa::load_shape(n, &dir))
                .collect::<Result<_, _>>()?;
            let mut rows = Vec::new();
            for shape in &loaded {
                let (scores, seconds) = match method {
                    Method::Kmp => kmp_scores(shape)?,
                    _ => {
                        let (trained, seconds) = train_shape(shape, method, &model)?;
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
                train_seconds: rows.iter().map(|r| r.train_seconds).sum::<f64>()
                    / rows.len().max(1) as f64,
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
            Ok(())
        }
    }
}
