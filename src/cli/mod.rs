//! Command-line interface: one file per subcommand group, dispatched from here.

mod demos;
mod lasa;
mod motion;
mod output;
mod randomised;
mod robot;
mod sim;
mod stiffness;
mod train;
mod window;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// Teach a robot arm a co-manipulation skill by demonstration: learned motion and
/// variable stiffness (Neural-network variable impedance skills learning from
/// demonstrations). With no subcommand, opens the simulator.
#[derive(Debug, Parser)]
#[command(name = "impedance-lfd", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    window: WindowArgs,
}

/// Options of the simulator window (the default command).
#[derive(Debug, Clone, clap::Args)]
pub struct WindowArgs {
    /// Render this many frames, save a screenshot to PATH and exit.
    #[arg(long, value_name = "PATH")]
    pub screenshot: Option<PathBuf>,
    /// Frames to render before the screenshot.
    #[arg(long, default_value_t = 30, requires = "screenshot")]
    pub frames: u32,
    /// Start in this mode: zero-gravity, fixed, learned or learned-avoid.
    #[arg(long)]
    pub mode: Option<String>,
    /// Start the virtual human pushing the object along the scene (as H does).
    #[arg(long)]
    pub virtual_human: bool,
    /// Start with the learned modes' energy tank off (the panel switches it).
    #[arg(long)]
    pub no_energy_tank: bool,
    /// The arm (default: the shipped Panda).
    #[command(flatten)]
    pub robot: robot::RobotArgs,
}

#[derive(Debug, Subcommand)]
#[expect(
    clippy::large_enum_variant,
    reason = "parsed once per run and matched once; boxing would only add indirection"
)]
enum Command {
    /// The LASA handwriting dataset and the motion model trained on it.
    #[command(subcommand)]
    Lasa(lasa::LasaCommand),
    /// Stiffness learning on the synthetic mass-spring-damper data (Table 2, Figure 9).
    #[command(subcommand)]
    Stiffness(stiffness::StiffnessCommand),
    /// Robot models loaded from URDF.
    #[command(subcommand)]
    Robot(robot::RobotCommand),
    /// Scripted co-manipulation runs of the simulator, one per controller mode, with
    /// recordings and a summary (effort, goal distance, clearance, torques, clips).
    Sim(sim::SimArgs),
    /// Train a co-manipulation skill (3-D motion model + encoder-decoder) on recordings.
    Train(train::TrainArgs),
    /// The reference a trained skill plans for a scene (with --avoid: around its obstacles).
    Plan(train::PlanArgs),
    /// Scripted demonstrations of the transport task for the shipped skill.
    #[command(subcommand)]
    Demos(demos::DemosCommand),
}

/// Parses the command line, runs it, and turns an error into a message and exit code 1.
pub fn run() -> ExitCode {
    let cli = Cli::parse();
    if cli.command.is_some() {
        quiet_on_closed_pipe();
    }
    if matches!(cli.command, Some(Command::Sim(_) | Command::Demos(_))) {
        finish_recordings_on_interrupt();
    }
    let result = match cli.command {
        None => window::open(&cli.window),
        Some(Command::Lasa(command)) => lasa::run(command),
        Some(Command::Stiffness(command)) => stiffness::run(command),
        Some(Command::Robot(command)) => robot::run(command),
        Some(Command::Sim(args)) => sim::run(args),
        Some(Command::Train(args)) => train::run(args),
        Some(Command::Plan(args)) => train::plan(args),
        Some(Command::Demos(command)) => demos::run(command),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("error: {error:#}");
            ExitCode::FAILURE
        }
    }
}

/// Output into a closed pipe (`impedance-lfd lasa list | head -1`) ends the process
/// quietly, as it does other Unix tools: Rust ignores SIGPIPE, so `println!` would panic
/// on the write error instead. Not for the window, whose connections must not kill it.
fn quiet_on_closed_pipe() {
    #[cfg(unix)]
    // SAFETY: called once at start-up, before any thread exists; SIG_DFL is a valid
    // disposition for SIGPIPE.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

static INTERRUPTED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Whether Ctrl-C (SIGINT) was pressed since the command started.
pub(crate) fn interrupted() -> bool {
    INTERRUPTED.load(std::sync::atomic::Ordering::Relaxed)
}

/// The first Ctrl-C asks the scripted runs to stop: the recording in progress is
/// finished (complete CSV and sidecar) and the command ends with an error. A second one
/// kills the process as usual.
fn finish_recordings_on_interrupt() {
    #[cfg(unix)]
    {
        extern "C" fn on_interrupt(_: libc::c_int) {
            INTERRUPTED.store(true, std::sync::atomic::Ordering::Relaxed);
            // SAFETY: signal() is async-signal-safe; SIG_DFL is valid for SIGINT.
            unsafe {
                libc::signal(libc::SIGINT, libc::SIG_DFL);
            }
        }
        // SAFETY: installed once at start-up; the handler only stores an atomic and
        // resets the disposition, both async-signal-safe.
        unsafe {
            libc::signal(
                libc::SIGINT,
                on_interrupt as extern "C" fn(libc::c_int) as libc::sighandler_t,
            );
        }
    }
}

#[cfg(test)]
mod tests;
