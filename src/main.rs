//! The `impedance-lfd` binary: parses the command line and hands off to the core or the
//! app. With no subcommand it opens the simulator window.

mod cli;

fn main() -> std::process::ExitCode {
    cli::run()
}
