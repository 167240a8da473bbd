//! `--screenshot PATH --frames N`: render N frames, save the window as PNG, then exit.

use bevy::prelude::*;
use bevy::render::view::screenshot::{Screenshot, ScreenshotCaptured};

use super::{FrameSystems, ScreenshotRequest};

/// The screenshot still to take, and the frames rendered so far.
#[derive(Resource, Debug)]
pub struct PendingScreenshot {
    request: ScreenshotRequest,
    frames_rendered: u32,
    requested: bool,
}

impl PendingScreenshot {
    pub fn new(request: ScreenshotRequest) -> Self {
        Self {
            request,
            frames_rendered: 0,
            requested: false,
        }
    }
}

pub(super) fn plugin(app: &mut App) {
    app.add_systems(Update, count_frames_and_capture.after(FrameSystems::Ui));
}

fn count_frames_and_capture(mut commands: Commands, mut pending: ResMut<PendingScreenshot>) {
    pending.frames_rendered += 1;
    if pending.requested || pending.frames_rendered < pending.request.frames.max(1) {
        return;
    }
    pending.requested = true;
    let path = pending.request.path.clone();
    commands.spawn(Screenshot::primary_window()).observe(
        move |captured: On<ScreenshotCaptured>, mut exit: MessageWriter<AppExit>| match save_png(
            &captured.image,
            &path,
        ) {
            Ok(()) => {
                info!("screenshot saved to {}", path.display());
                exit.write(AppExit::Success);
            }
            Err(reason) => {
                error!("cannot save screenshot to {}: {reason}", path.display());
                exit.write(AppExit::error());
            }
        },
    );
}

fn save_png(image: &Image, path: &std::path::Path) -> Result<(), String> {
    let rgb = image
        .clone()
        .try_into_dynamic()
        .map_err(|e| e.to_string())?
        .to_rgb8();
    let (width, height) = rgb.dimensions();
    impedance_lfd_core::plot::write_png_rgb(path, width, height, rgb.as_raw())
        .map_err(|e| e.to_string())
}
