//! `impedance-lfd robot inspect`: kinematics and dynamics of a URDF chain.

use clap::Subcommand;

#[derive(Debug, Subcommand)]
pub enum RobotCommand {
    /// Print the end-effector pose, Jacobian, mass matrix and gravity torques at q.
    Inspect {
        /// The URDF file.
        #[arg(long)]
        urdf: std::path::PathBuf,
    },
}

pub fn run(command: RobotCommand) -> anyhow::Result<()> {
    match command {
        RobotCommand::Inspect { urdf } => {
            anyhow::bail!("robot inspect {}: not built yet", urdf.display())
        }
    }
}
