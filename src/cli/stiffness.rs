//! `impedance-lfd stiffness bench|figures`: stiffness learning (Table 2, Figure 9).

use clap::Subcommand;

#[derive(Debug, Subcommand)]
pub enum StiffnessCommand {
    /// Print Table 2.
    Bench {
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
}

pub fn run(command: StiffnessCommand) -> anyhow::Result<()> {
    match command {
        StiffnessCommand::Bench { .. } => anyhow::bail!("stiffness bench: not built yet"),
    }
}
