//! Screenshots of the window: `--screenshot PATH --frames N` renders N frames, saves
//! the window as PNG and exits; F12 saves it as `screenshot-NNN.png` (the next free
//! number) beside the recordings and goes on.

use bevy::prelude::*;
use bevy::render::view::screenshot::{Screenshot, ScreenshotCaptured};

use super::recording::Recorder;
use super::state::UiCapture;
use super::{FrameSystems, ScreenshotRequest};
use impedance_lfd_core::fsutil;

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
    app.add_systems(
        Update,
        (
            count_frames_and_capture
                .run_if(resource_exists::<PendingScreenshot>)
                .after(FrameSystems::Ui),
            capture_on_f12.in_set(FrameSystems::Input),
        ),
    );
}

/// The first `screenshot-NNN.png` in `dir` that does not exist yet.
pub fn next_free_screenshot(dir: &std::path::Path) -> std::path::PathBuf {
    (1u32..)
        .map(|n| dir.join(format!("screenshot-{n:03}.png")))
        .find(|p| !p.exists())
        .expect("fewer than 2^32 screenshots")
}

/// F12: the window as a PNG beside the recordings.
fn capture_on_f12(
    mut commands: Commands,
    keys: Res<ButtonInput<KeyCode>>,
    capture: Res<UiCapture>,
    recorder: Res<Recorder>,
) {
    if capture.keyboard || !keys.just_pressed(KeyCode::F12) {
        return;
    }
    let path = next_free_screenshot(&recorder.dir);
    commands.spawn(Screenshot::primary_window()).observe(
        move |captured: On<ScreenshotCaptured>| match std::fs::create_dir_all(fsutil::parent_dir(
            &path,
        ))
        .map_err(|e| e.to_string())
        .and_then(|()| save_png(&captured.image, &path))
        {
            Ok(()) => info!("screenshot saved to {}", path.display()),
            Err(reason) => error!("cannot save screenshot to {}: {reason}", path.display()),
        },
    );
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
