//! GUI test: the real binary opens its window under X (Xvfb with Mesa's software Vulkan
//! in CI), renders frames, saves a screenshot and exits; the PNG must show the scene.
//!
//! Without a display the test is skipped with a printed reason, unless
//! `IMPEDANCE_LFD_REQUIRE_GUI=1` (set by `.ci/run`), which turns the skip into a failure.

use std::process::Command;
use std::time::{Duration, Instant};

use impedance_lfd::core_lib::{fsutil, plot};

fn display_or_skip(test: &str) -> bool {
    if std::env::var_os("DISPLAY").is_some() {
        return true;
    }
    let reason = format!("{test}: skipped: no X display (DISPLAY is unset); run under xvfb-run");
    if std::env::var("IMPEDANCE_LFD_REQUIRE_GUI").as_deref() == Ok("1") {
        panic!("{reason}, but IMPEDANCE_LFD_REQUIRE_GUI=1 requires rendering");
    }
    eprintln!("{reason}");
    false
}

/// Runs the binary with `args`, killing it after `limit`.
fn run_with_timeout(args: &[&str], limit: Duration) -> (bool, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_impedance-lfd"))
        .args(args)
        .env("RUST_LOG", "warn")
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("the binary starts");
    let start = Instant::now();
    loop {
        if let Some(status) = child.try_wait().expect("wait on the binary") {
            let mut stderr = String::new();
            if let Some(mut pipe) = child.stderr.take() {
                use std::io::Read;
                let _ = pipe.read_to_string(&mut stderr);
            }
            return (status.success(), stderr);
        }
        if start.elapsed() > limit {
            let _ = child.kill();
            panic!("{args:?} did not exit within {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Share of pixels within `tolerance` (per channel) of `rgb`.
fn share_near(pixels: &[u8], rgb: [u8; 3], tolerance: i32) -> f64 {
    let near = pixels
        .chunks_exact(3)
        .filter(|p| (0..3).all(|c| (p[c] as i32 - rgb[c] as i32).abs() <= tolerance))
        .count();
    near as f64 / (pixels.len() / 3) as f64
}

#[test]
fn the_window_renders_the_scene_into_a_screenshot() {
    if !display_or_skip("the_window_renders_the_scene_into_a_screenshot") {
        return;
    }
    let dir = fsutil::scratch_dir("gui-screenshot").unwrap();
    let path = dir.join("scene.png");
    let (ok, stderr) = run_with_timeout(
        &["--screenshot", path.to_str().unwrap(), "--frames", "20"],
        Duration::from_secs(180),
    );
    assert!(ok, "the app failed: {stderr}");
    let (width, height, pixels) = plot::read_png_rgb(&path).expect("a PNG was written");
    assert_eq!((width, height), (1280, 800), "window size");

    // The clear colour (sky) fills the background.
    let sky = share_near(&pixels, [204, 217, 230], 12);
    assert!(sky > 0.05, "sky colour covers {sky:.3} of the image");
    // The lit wooden table: reddish-brown pixels, red clearly above blue.
    let wood = pixels
        .chunks_exact(3)
        .filter(|p| p[0] as i32 - p[2] as i32 > 40 && p[0] > 60 && p[1] < p[0])
        .count() as f64
        / (pixels.len() / 3) as f64;
    assert!(wood > 0.02, "table colour covers {wood:.3} of the image");
    // Bright arm links.
    let arm = share_near(&pixels, [235, 235, 240], 25);
    assert!(arm > 0.001, "arm colour covers {arm:.4} of the image");
    // Not a flat image: shading gives many distinct colours.
    let mut distinct: Vec<[u8; 3]> = pixels.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect();
    distinct.sort_unstable();
    distinct.dedup();
    assert!(
        distinct.len() > 200,
        "only {} distinct colours",
        distinct.len()
    );
}

/// The learned mode as a new user first sees it: the shipped skill's planned reference
/// (teal) bends around the obstacle (purple sphere), the virtual human pushes, and the
/// panel shows the readouts.
#[test]
fn the_learned_mode_draws_its_plan_around_the_obstacle() {
    if !display_or_skip("the_learned_mode_draws_its_plan_around_the_obstacle") {
        return;
    }
    let dir = fsutil::scratch_dir("gui-learned").unwrap();
    let path = dir.join("learned-avoid.png");
    let (ok, stderr) = run_with_timeout(
        &[
            "--mode",
            "learned-avoid",
            "--virtual-human",
            "--screenshot",
            path.to_str().unwrap(),
            "--frames",
            "20",
        ],
        Duration::from_secs(180),
    );
    assert!(ok, "the app failed: {stderr}");
    assert!(
        !stderr.contains("skill:"),
        "the shipped skill did not load: {stderr}"
    );
    let (_, _, pixels) = plot::read_png_rgb(&path).expect("a PNG was written");
    // The planned reference, drawn in the plan colour sRGB (0.0, 0.8, 0.8), which
    // nothing else uses.
    let plan = pixels
        .chunks_exact(3)
        .filter(|p| p[0] < 60 && p[1] > 160 && p[2] > 160)
        .count();
    assert!(plan > 150, "only {plan} plan-coloured pixels");
    // The obstacle sphere: purple, red and blue well above green.
    let obstacle = pixels
        .chunks_exact(3)
        .filter(|p| p[0] as i32 - p[1] as i32 > 40 && p[2] as i32 - p[1] as i32 > 40)
        .count();
    assert!(obstacle > 300, "only {obstacle} obstacle-coloured pixels");
    // The panel: the dark egui window covers a good part of the left side.
    let dark = share_near(&pixels, [27, 27, 27], 12);
    assert!(dark > 0.05, "panel colour covers {dark:.3} of the image");
}
