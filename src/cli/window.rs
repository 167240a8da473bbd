//! The default command: open the simulator window (optionally render N frames, save a
//! screenshot and exit).

use super::WindowArgs;

pub fn open(args: &WindowArgs) -> anyhow::Result<()> {
    let options = impedance_lfd::app::WindowOptions {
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
