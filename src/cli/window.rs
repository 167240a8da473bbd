//! The default command: open the simulator window (optionally render N frames, save a
//! screenshot and exit).

use super::WindowArgs;

pub fn open(args: &WindowArgs) -> anyhow::Result<()> {
    let mode = args
        .mode
        .as_deref()
        .map(str::parse)
        .transpose()
        .map_err(|e| anyhow::anyhow!("--mode: {e}"))?;
    let arm = args.robot.load_chosen()?;
    if let Some(chain) = &arm {
        // Fails here, with its message, rather than inside the app.
        impedance_lfd::app::robot::RobotArm::for_chain(chain.clone())
            .map_err(|e| anyhow::anyhow!(e))?;
    }
    let options = impedance_lfd::app::WindowOptions {
        arm,
        mode,
        virtual_human: args.virtual_human,
        energy_tank: !args.no_energy_tank,
        screenshot: args
            .screenshot
            .clone()
            .map(|path| impedance_lfd::app::ScreenshotRequest {
                path,
                frames: args.frames,
            }),
    };
    impedance_lfd::app::run_windowed(options)
}
