//! `impedance-lfd lasa train|reproduce|bench|figures`: the motion model on LASA.

use clap::Subcommand;

#[derive(Debug, Subcommand)]
pub enum MotionCommand {
    /// Train the motion model on one shape.
    Train {
        /// A shape name or a path to a LASA .mat file.
        #[arg(long)]
        shape: String,
    },
}

pub fn run(command: MotionCommand) -> anyhow::Result<()> {
    match command {
        MotionCommand::Train { shape } => anyhow::bail!("lasa train {shape}: not built yet"),
    }
}
