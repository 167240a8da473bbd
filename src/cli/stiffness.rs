//! `impedance-lfd stiffness bench|figures`: stiffness learning on the synthetic
//! mass-spring-damper set (Table 2, Figure 9).

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, Subcommand};

use impedance_lfd_core::impedance::benchmark::{BenchmarkOptions, BenchmarkOutcome, run_benchmark};
use impedance_lfd_core::impedance::figures::write_figures;
use impedance_lfd_core::impedance::realtime::save_net;

use super::output::{Table, print_json};

#[derive(Debug, Subcommand)]
pub enum StiffnessCommand {
    /// Train the three methods (GMR [25], convex optimisation + encoder, encoder-decoder)
    /// and print Table 2: control-force MSE per test trajectory and dimension.
    Bench {
        #[command(flatten)]
        run: RunArgs,
        /// Print JSON: {"methods": [{"name", "mse_per_trajectory", "mean_mse",
        /// "mean_nmse", "train_seconds", ...}], ...}.
        #[arg(long)]
        json: bool,
        /// Also save the trained encoder-decoder (JSON weights) to this file.
        #[arg(long, value_name = "PATH")]
        save_model: Option<PathBuf>,
        /// Replace the file at --save-model if it exists.
        #[arg(long, requires = "save_model")]
        force: bool,
    },
    /// Train as `bench` does and write the Figure 9 PNGs (stiffness ellipses, training
    /// loss, force error over time) into DIR.
    Figures {
        #[command(flatten)]
        run: RunArgs,
        /// Output directory (created if missing).
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
        /// Write over the figures already in --out.
        #[arg(long)]
        force: bool,
    },
}

/// Most samples per synthetic trajectory (the paper's set has 200).
const MAX_SAMPLES: usize = 100_000;

/// Options shared by `bench` and `figures`.
#[derive(Debug, Clone, Args)]
pub struct RunArgs {
    /// Seed of the data, the GMM and both networks.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Dimension of the synthetic set: 2 (the paper's) or 3 (the robot's variant).
    #[arg(long, default_value_t = 2)]
    dim: usize,
    /// Samples per trajectory (default 200, dt 0.02 s).
    #[arg(long)]
    samples: Option<usize>,
    /// AdamW steps for the encoder-decoder (default 3000); the encoder gets 2/3 of it.
    #[arg(long)]
    train_steps: Option<usize>,
}

impl RunArgs {
    fn options(&self) -> BenchmarkOptions {
        let mut options = BenchmarkOptions::seeded(self.seed);
        options.data.dim = self.dim;
        if let Some(samples) = self.samples {
            options.data.steps = samples;
        }
        if let Some(steps) = self.train_steps {
            options.encoder_decoder.steps = steps;
            options.encoder.steps = (2 * steps).div_ceil(3);
        }
        options
    }

    fn run(&self) -> anyhow::Result<BenchmarkOutcome> {
        if let Some(n) = self.samples {
            anyhow::ensure!(
                n <= MAX_SAMPLES,
                "--samples {n}: at most {MAX_SAMPLES} samples per trajectory"
            );
        }
        run_benchmark(&self.options()).context("stiffness benchmark")
    }
}

pub fn run(command: StiffnessCommand) -> anyhow::Result<()> {
    match command {
        StiffnessCommand::Bench {
            run,
            json,
            save_model,
            force,
        } => {
            if let Some(path) = &save_model
                && !force
            {
                let existing: Vec<PathBuf> = std::iter::once(path.clone())
                    .filter(|p| p.symlink_metadata().is_ok())
                    .collect();
                super::output::replace_or_refuse(&existing, false)?;
            }
            let outcome = run.run()?;
            if let Some(path) = &save_model {
                save_net(&outcome.encoder_decoder, path).context("saving the encoder-decoder")?;
            }
            if json {
                return print_json(&outcome.table);
            }
            print_table(&outcome);
            if let Some(path) = save_model {
                println!("encoder-decoder saved to {}", path.display());
            }
            Ok(())
        }
        StiffnessCommand::Figures { run, out, force } => {
            if !force {
                super::output::replace_or_refuse(&super::output::existing_figures(&out), false)?;
            }
            if run.dim != 2 {
                anyhow::bail!(
                    "stiffness figures: only the 2-D set is drawn (got --dim {})",
                    run.dim
                );
            }
            let outcome = run.run()?;
            for path in write_figures(&outcome, &out).context("writing the stiffness figures")? {
                println!("{}", path.display());
            }
            Ok(())
        }
    }
}

fn print_table(outcome: &BenchmarkOutcome) {
    let table2 = &outcome.table;
    let dims = table2.dim;
    let cell = |v: &[f64]| {
        v.iter()
            .map(|x| format!("{x:.3}"))
            .collect::<Vec<_>>()
            .join(" / ")
    };
    let mut header = vec!["trajectory".to_owned()];
    header.extend(table2.methods.iter().map(|m| m.name.to_owned()));
    let mut table = Table::new(header);
    for t in 0..table2.test_trajectories {
        let mut row = vec![format!("test {}", t + 1)];
        row.extend(
            table2
                .methods
                .iter()
                .map(|m| cell(&m.mse_per_trajectory[t])),
        );
        table.row(row);
    }
    let mut row = vec!["mean MSE".to_owned()];
    row.extend(table2.methods.iter().map(|m| cell(&m.mean_mse)));
    table.row(row);
    let mut row = vec!["mean NMSE".to_owned()];
    let fine = |v: &[f64]| {
        v.iter()
            .map(|x| format!("{x:.4}"))
            .collect::<Vec<_>>()
            .join(" / ")
    };
    row.extend(table2.methods.iter().map(|m| fine(&m.mean_nmse)));
    table.row(row);
    if dims == 2 {
        let paper = &table2.paper_mean_mse;
        table.row([
            "paper mean MSE".to_owned(),
            cell(&paper.gmr),
            cell(&paper.convex_encoder),
            cell(&paper.encoder_decoder),
        ]);
    }
    let mut row = vec!["train seconds".to_owned()];
    row.extend(
        table2
            .methods
            .iter()
            .map(|m| format!("{:.2}", m.train_seconds)),
    );
    table.row(row);
    let mut row = vec!["mean |K - K_true|_F".to_owned()];
    row.extend(
        table2
            .methods
            .iter()
            .map(|m| format!("{:.2}", m.mean_stiffness_error)),
    );
    table.row(row);
    println!(
        "Table 2: control-force MSE per dimension ({dims}-D, seed {}, {} test trajectories x {} samples)",
        table2.seed, table2.test_trajectories, table2.samples_per_trajectory
    );
    table.print();
    println!(
        "NMSE = MSE / variance of the true control force ({}); gmr and convex_encoder use the known damping, encoder_decoder K_v = zeta sqrtm(K).",
        cell(&table2.force_variance)
    );
}
