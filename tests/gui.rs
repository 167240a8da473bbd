//! GUI tests: the real binary opens its window under X (Xvfb with Mesa's software Vulkan
//! in CI), renders frames, saves a screenshot and exits; the PNG must show the scene. One
//! test drives the window with X key events (xdotool) through a whole teaching session.
//!
//! Without a display the test is skipped with a printed reason, unless
//! `IMPEDANCE_LFD_REQUIRE_GUI=1` (set by `.ci/run`), which turns the skip into a failure.

use std::process::Command;
use std::time::{Duration, Instant};

use impedance_lfd_core::recording::{Recording, RecordingSample, load_recording, read_samples};
use impedance_lfd_core::{fsutil, plot};

mod common;
use common::teaching::{
    TAKE_SWINGS_M, check_key_take, check_taught_skill_in_sim, check_two_person_take,
    measure_learned_run, take_legs,
};

/// The X display the tests share, one window at a time: the teaching test's key events go
/// to the focused window, and another test's window opening meanwhile took the focus (in
/// `.ci/run`, where the tests run in parallel, its first T never reached its window).
static DISPLAY: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// The display for `test`, held until the guard drops; `None` (the test skips) without an
/// X display, unless `IMPEDANCE_LFD_REQUIRE_GUI=1` makes that a failure.
fn display_for(test: &str) -> Option<std::sync::MutexGuard<'static, ()>> {
    if std::env::var_os("DISPLAY").is_some() {
        return Some(
            DISPLAY
                .lock()
                .unwrap_or_else(|poisoned| poisoned.into_inner()),
        );
    }
    let reason = format!("{test}: skipped: no X display (DISPLAY is unset); run under xvfb-run");
    if std::env::var("IMPEDANCE_LFD_REQUIRE_GUI").as_deref() == Ok("1") {
        panic!("{reason}, but IMPEDANCE_LFD_REQUIRE_GUI=1 requires rendering");
    }
    eprintln!("{reason}");
    None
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

/// Runs the window with `args`, renders 20 frames into a screenshot at `path`, asserts
/// that it exited cleanly, and returns its stderr.
fn screenshot_with(args: &[&str], path: &std::path::Path) -> String {
    let mut all = args.to_vec();
    all.extend(["--screenshot", path.to_str().unwrap(), "--frames", "20"]);
    let (ok, stderr) = run_with_timeout(&all, Duration::from_secs(180));
    assert!(ok, "the app failed: {stderr}");
    stderr
}

/// Whether pixel `p` is within `tolerance` (per channel) of `rgb`.
fn near(p: &[u8], rgb: [u8; 3], tolerance: i32) -> bool {
    (0..3).all(|c| (p[c] as i32 - rgb[c] as i32).abs() <= tolerance)
}

/// Share of pixels within `tolerance` (per channel) of `rgb`.
fn share_near(pixels: &[u8], rgb: [u8; 3], tolerance: i32) -> f64 {
    let count = pixels
        .chunks_exact(3)
        .filter(|p| near(p, rgb, tolerance))
        .count();
    count as f64 / (pixels.len() / 3) as f64
}

#[test]
fn the_window_renders_the_scene_into_a_screenshot() {
    let Some(_display) = display_for("the_window_renders_the_scene_into_a_screenshot") else {
        return;
    };
    let dir = fsutil::scratch_dir("gui-screenshot").unwrap();
    let path = dir.join("scene.png");
    screenshot_with(&[], &path);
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
    let Some(_display) = display_for("the_learned_mode_draws_its_plan_around_the_obstacle") else {
        return;
    };
    let dir = fsutil::scratch_dir("gui-learned").unwrap();
    let path = dir.join("learned-avoid.png");
    let stderr = screenshot_with(&["--mode", "learned-avoid", "--virtual-human"], &path);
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
    // The panel: the dark egui window covers a good part of the left side, and leaves
    // the arm free.
    let dark = share_near(&pixels, [27, 27, 27], 12);
    assert!(dark > 0.05, "panel colour covers {dark:.3} of the image");
    assert_panel_leaves_the_arm_free(&path);
}

/// A box of half-sizes `h` as OBJ text (quads) and as binary STL bytes (triangles).
fn box_meshes(h: [f32; 3]) -> (String, Vec<u8>) {
    let corner = |i: usize| {
        [
            if i & 1 == 0 { -h[0] } else { h[0] },
            if i & 2 == 0 { -h[1] } else { h[1] },
            if i & 4 == 0 { -h[2] } else { h[2] },
        ]
    };
    let faces = [
        [0, 2, 3, 1],
        [4, 5, 7, 6],
        [0, 1, 5, 4],
        [2, 6, 7, 3],
        [0, 4, 6, 2],
        [1, 3, 7, 5],
    ];
    let mut obj = String::new();
    for i in 0..8 {
        let c = corner(i);
        obj.push_str(&format!("v {} {} {}\n", c[0], c[1], c[2]));
    }
    let mut stl = vec![0u8; 80];
    stl.extend(12u32.to_le_bytes());
    for f in &faces {
        obj.push_str(&format!(
            "f {} {} {} {}\n",
            f[0] + 1,
            f[1] + 1,
            f[2] + 1,
            f[3] + 1
        ));
        for tri in [[f[0], f[1], f[2]], [f[0], f[2], f[3]]] {
            stl.extend([0u8; 12]);
            for v in tri {
                for x in corner(v) {
                    stl.extend(x.to_le_bytes());
                }
            }
            stl.extend([0u8; 2]);
        }
    }
    (obj, stl)
}

/// The window on another arm (`--urdf`), two of its visuals OBJ and binary STL meshes
/// found through `--package-path`: it renders, and every mesh was found and read.
#[test]
fn the_window_runs_another_urdf_with_its_meshes() {
    let Some(_display) = display_for("the_window_runs_another_urdf_with_its_meshes") else {
        return;
    };
    let dir = fsutil::scratch_dir("gui-urdf").unwrap();
    let meshes = dir.join("parts").join("meshes");
    std::fs::create_dir_all(&meshes).unwrap();
    let (obj, stl) = box_meshes([0.05, 0.12, 0.05]);
    std::fs::write(meshes.join("link2.obj"), obj).unwrap();
    std::fs::write(meshes.join("link3.stl"), stl).unwrap();
    let cad = std::fs::read_to_string(format!(
        "{}/assets/robots/cad_arm.urdf",
        env!("CARGO_MANIFEST_DIR")
    ))
    .unwrap();
    let capsule = r#"<geometry><capsule radius="0.05" length="0.2"/></geometry></visual>"#;
    assert!(cad.contains(capsule));
    let text = cad
        .replacen(
            capsule,
            r#"<geometry><mesh filename="package://parts/meshes/link2.obj"/></geometry></visual>"#,
            1,
        )
        .replacen(
            r#"<geometry><capsule radius="0.045" length="0.25"/></geometry></visual>"#,
            r#"<geometry><mesh filename="package://parts/meshes/link3.stl" scale="0.9 1.2 0.9"/></geometry></visual>"#,
            1,
        );
    let elsewhere = fsutil::scratch_dir("gui-urdf-file").unwrap();
    let urdf = elsewhere.join("arm.urdf");
    std::fs::write(&urdf, text).unwrap();
    let path = dir.join("arm.png");
    let args = [
        "--urdf",
        urdf.to_str().unwrap(),
        "--package-path",
        dir.to_str().unwrap(),
    ];
    let stderr = screenshot_with(&args, &path);
    assert!(!stderr.contains("not found"), "{stderr}");
    assert!(!stderr.contains("mesh "), "a mesh was not read: {stderr}");
    assert!(
        stderr.contains("link 'link2'"),
        "the inertia warning: {stderr}"
    );
    let (_, _, pixels) = plot::read_png_rgb(&path).expect("a PNG was written");
    let arm = share_near(&pixels, [235, 235, 240], 25);
    assert!(arm > 0.001, "arm colour covers {arm:.4} of the image");
    std::fs::remove_dir_all(&dir).ok();
    std::fs::remove_dir_all(&elsewhere).ok();
}

// ---------------------------------------------------------------------------------------
// Teaching by hand: X key events into the real window

/// Runs `xdotool` with `args` and returns its output; a failure names the command.
fn xdotool(args: &[&str]) -> String {
    let out = Command::new("xdotool")
        .args(args)
        .output()
        .unwrap_or_else(|e| {
            panic!("xdotool {args:?} does not run ({e}); install it (scripts/install-deps.sh)")
        });
    assert!(
        out.status.success(),
        "xdotool {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).trim().to_owned()
}

/// The app's window driven by X input events: the binary as a child writing into a
/// scratch demonstrations directory, its log collected line by line.
struct DrivenWindow {
    child: std::process::Child,
    log: std::sync::Arc<std::sync::Mutex<String>>,
    demos: std::path::PathBuf,
}

impl DrivenWindow {
    /// Starts the window, waits for it to map, points the mouse at the scene (not the
    /// panel) and gives it the keyboard focus.
    fn open(demos: &std::path::Path) -> Self {
        let mut child = Command::new(env!("CARGO_BIN_EXE_impedance-lfd"))
            .env("IMPEDANCE_LFD_DEMOS", demos)
            .env("RUST_LOG", "warn,impedance_lfd=info")
            .stderr(std::process::Stdio::piped())
            .spawn()
            .expect("the binary starts");
        let log = std::sync::Arc::new(std::sync::Mutex::new(String::new()));
        let stderr = child.stderr.take().unwrap();
        let sink = log.clone();
        std::thread::spawn(move || {
            use std::io::BufRead;
            for line in std::io::BufReader::new(stderr)
                .lines()
                .map_while(Result::ok)
            {
                let mut log = sink.lock().unwrap();
                log.push_str(&line);
                log.push('\n');
            }
        });
        let window = Self {
            child,
            log,
            demos: demos.to_owned(),
        };
        let started = Instant::now();
        let id = loop {
            let out = Command::new("xdotool")
                .args(["search", "--onlyvisible", "--name", "^impedance-lfd$"])
                .output()
                .expect("xdotool runs (scripts/install-deps.sh installs it)");
            if let Some(id) = String::from_utf8_lossy(&out.stdout).lines().next() {
                break id.to_owned();
            }
            assert!(
                started.elapsed() < Duration::from_secs(120),
                "no window within 120 s: {}",
                window.log()
            );
            std::thread::sleep(Duration::from_millis(200));
        };
        // Over the sky, right of the panel: egui does not hold the keyboard there.
        xdotool(&["mousemove", "--window", &id, "1150", "120"]);
        xdotool(&["windowfocus", "--sync", &id]);
        window.wait_until_rendered();
        window
    }

    /// Waits until the window shows the rendered scene: a window maps before its first
    /// frame is presented, and a screenshot then is black (in one `.ci/run` the first T's
    /// refusal came so fast that its screenshot was). Takes F12 screenshots until one is
    /// not mostly black and removes them, so the test's own still start at
    /// `screenshot-001`.
    fn wait_until_rendered(&self) {
        let started = Instant::now();
        loop {
            let path = self.screenshot(1);
            let (_, _, pixels) = plot::read_png_rgb(&path).expect("a PNG was written");
            std::fs::remove_file(&path).unwrap();
            if share_near(&pixels, [0, 0, 0], 8) < 0.5 {
                return;
            }
            assert!(
                started.elapsed() < Duration::from_secs(120),
                "the window stayed black for 120 s"
            );
            std::thread::sleep(Duration::from_millis(500));
        }
    }

    fn log(&self) -> String {
        self.log.lock().unwrap().clone()
    }

    /// Taps `key` (an X keysym name).
    fn tap(&self, key: &str) {
        xdotool(&["key", key]);
    }

    /// Waits until `ready` holds, polling every 100 ms, at most `limit`.
    fn wait_until(&self, what: &str, limit: Duration, mut ready: impl FnMut() -> bool) {
        let started = Instant::now();
        while !ready() {
            assert!(
                started.elapsed() < limit,
                "{what}: not within {limit:?}; the app's log:\n{}",
                self.log()
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// Waits for a line of the log containing `needle`.
    fn wait_for_log(&self, needle: &str, limit: Duration) {
        self.wait_until(&format!("log line '{needle}'"), limit, || {
            self.log().contains(needle)
        });
    }

    /// The samples of the recording in progress so far (its `.part` file, flushed every
    /// 100 ms).
    fn live_samples(&self, name: &str) -> Vec<RecordingSample> {
        let part = self.demos.join(format!("{name}.csv.part"));
        read_samples(&part, 7, true).unwrap_or_default()
    }

    /// Holds `keys` down until the recording `name` shows `arrived` on its last sample.
    fn hold_until(&self, name: &str, keys: &[&str], arrived: impl Fn(&RecordingSample) -> bool) {
        for key in keys {
            xdotool(&["keydown", key]);
        }
        self.wait_until(
            &format!("{name}: holding {keys:?}"),
            Duration::from_secs(180),
            || self.live_samples(name).last().is_some_and(&arrived),
        );
        for key in keys {
            xdotool(&["keyup", key]);
        }
    }

    /// Starts recording (R) and waits until the file `name` is being written.
    fn start_recording(&self, name: &str) {
        self.tap("r");
        self.wait_until(&format!("{name} starts"), Duration::from_secs(60), || {
            !self.live_samples(name).is_empty()
        });
    }

    /// Lets `seconds` of simulated time pass in the recording `name`, then stops it (R)
    /// and loads it.
    fn stop_recording_after(&self, name: &str, seconds: f64) -> Recording {
        let from = self.live_samples(name).last().map_or(0.0, |s| s.t_s);
        self.wait_until(
            &format!("{name}: {seconds} s more"),
            Duration::from_secs(180),
            || {
                self.live_samples(name)
                    .last()
                    .is_some_and(|s| s.t_s >= from + seconds)
            },
        );
        self.tap("r");
        let csv = self.demos.join(format!("{name}.csv"));
        // The recorder writes the sidecar first and then renames the CSV into place, so
        // both must be there.
        self.wait_until(&format!("{name} is saved"), Duration::from_secs(60), || {
            self.demos.join(format!("{name}.json")).exists() && csv.exists()
        });
        load_recording(&csv).unwrap_or_else(|e| panic!("{name}: {e}"))
    }

    /// F12, and the screenshot it saved.
    fn screenshot(&self, number: u32) -> std::path::PathBuf {
        let path = self.demos.join(format!("screenshot-{number:03}.png"));
        // A new line: an earlier screenshot of the same name may have been removed.
        let needle = format!("screenshot saved to {}", path.display());
        let before = self.log().matches(&needle).count();
        self.tap("F12");
        self.wait_until(
            &format!("log line '{needle}'"),
            Duration::from_secs(60),
            || self.log().matches(&needle).count() > before,
        );
        path
    }
}

impl Drop for DrivenWindow {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The panel's right edge (the last column mostly of its dark fill) and the first
/// column right of it showing the arm's light grey, in a `width`-wide screenshot.
fn panel_edge_and_arm_start(width: usize, pixels: &[u8]) -> (usize, Option<usize>) {
    let height = pixels.len() / 3 / width;
    let column_share = |x: usize, test: &dyn Fn(&[u8]) -> bool| {
        (0..height)
            .filter(|&y| test(&pixels[3 * (y * width + x)..3 * (y * width + x) + 3]))
            .count()
    };
    let panel_right = (0..width)
        .filter(|&x| column_share(x, &|p| near(p, [27, 27, 27], 12)) > height / 2)
        .max()
        .unwrap_or(0);
    let arm_start =
        (panel_right + 1..width).find(|&x| column_share(x, &|p| near(p, [235, 235, 240], 25)) >= 5);
    (panel_right, arm_start)
}

/// The panel in the screenshot at `png` keeps its fixed width (360 points and its frame)
/// and ends well left of the arm.
fn assert_panel_leaves_the_arm_free(png: &std::path::Path) {
    let (width, _, pixels) = plot::read_png_rgb(png).expect("a PNG was written");
    let (panel_right, arm_start) = panel_edge_and_arm_start(width as usize, &pixels);
    assert!(
        (340..=390).contains(&panel_right),
        "{}: the panel ends at x = {panel_right}",
        png.display()
    );
    let arm_start = arm_start.expect("the arm is in view");
    assert!(
        arm_start > panel_right + 20,
        "{}: the arm starts at x = {arm_start}, the panel ends at {panel_right}",
        png.display()
    );
}

/// The acceptance test of teaching by hand (issue 12), through the real window and X
/// key events only: T with no recordings (refused, in red in the panel); Tab and H (the
/// user pushes the object as the partner, the virtual teacher follows), Home and three
/// takes recorded (R) by holding the arrow keys from the start around the obstacle to
/// the goal; H and Tab; T until training ends (its progress drawn in the panel
/// meanwhile); 3 (learned) with the virtual partner (H) walking the scene. The recordings
/// must show the arm moving the keys' way with both people's forces; training must write
/// a skill from the takes and install it; the learned mode must run it without a safe
/// stop. The scratch demonstrations directory keeps the shipped data out of reach.
#[test]
fn a_session_taught_by_keys_in_the_window_is_recorded_judged_and_run() {
    const KEY_SPEED_M_PER_S: f64 = 0.1;
    let Some(_display) =
        display_for("a_session_taught_by_keys_in_the_window_is_recorded_judged_and_run")
    else {
        return;
    };
    let demos = fsutil::scratch_dir("gui-teaching").unwrap();
    let scene = impedance_lfd_core::recording::transport_scene();
    let started = Instant::now();
    let window = DrivenWindow::open(&demos);
    // The takes are made at the keyboard hand's default speed (KEY_SPEED_M_PER_S): T before
    // any take is refused (the panel says so in red).
    window.tap("t");
    window.wait_for_log("skill: training failed", Duration::from_secs(120));
    let refused = window.screenshot(1);
    let (width, _, pixels) = plot::read_png_rgb(&refused).expect("a PNG was written");
    let red_in_panel = pixels
        .chunks_exact(3)
        .enumerate()
        .filter(|(i, p)| i % width as usize <= 370 && near(p, [230, 70, 60], 40))
        .count();
    assert!(red_in_panel > 100, "{red_in_panel} red pixels in the panel");

    // The paper's two-person demonstration with one user: the keys push the object as
    // the partner (Tab) and the virtual teacher follows their push (H).
    window.tap("Tab");
    window.tap("h");
    for (take, swing_m) in TAKE_SWINGS_M.into_iter().enumerate() {
        let name = format!("demo-{:03}", take + 1);
        window.tap("Home");
        window.start_recording(&name);
        for leg in take_legs(&scene, swing_m, KEY_SPEED_M_PER_S) {
            let keys: Vec<&str> = leg.keys.iter().map(|k| k.keysym()).collect();
            window.hold_until(&name, &keys, |s| (leg.until)(s.x));
        }
        // The hand holds still, then lets go: the arm settles.
        let recording = window.stop_recording_after(&name, 1.5);
        let summary = check_key_take(&recording, &scene, swing_m);
        eprintln!("{summary} (at {:.0} s)", started.elapsed().as_secs_f64());
        eprintln!("{}", check_two_person_take(&recording));
    }
    // H stops the teacher; Tab gives the keys back to the teacher channel.
    window.tap("h");
    window.tap("Tab");

    // T: training on the three takes in the background; the app keeps running. The
    // skill is written to the demonstrations' `skill/` and installed.
    window.tap("t");
    window.wait_for_log("skill: training on", Duration::from_secs(60));
    let training_shot = window.screenshot(2);
    window.wait_until("the training ends", Duration::from_secs(900), || {
        let log = window.log();
        assert_eq!(log.matches("training failed").count(), 1, "{log}");
        log.contains("skill: trained and installed")
    });
    let skill_dir = demos.join("skill");
    let skill = impedance_lfd_core::skill::Skill::load(&skill_dir)
        .expect("a skill was written from the takes");
    assert_eq!(skill.meta.recordings, ["demo-001", "demo-002", "demo-003"]);
    eprintln!(
        "at {:.0} s, trained: {}",
        started.elapsed().as_secs_f64(),
        skill.meta.training
    );
    // The window's takes vary with its frame timing (they end 3-6 cm short of the goal
    // here), so the clip bar is the headless test's; in the window's skill `learned`
    // clipped 135 ticks at 10.5 N where it passes the obstacle (the shipped skill clips
    // 70 there; `learned-avoid` 1).
    eprintln!(
        "sim: {}",
        check_taught_skill_in_sim(&skill_dir, &demos.join("sim"), None)
    );

    // 3 (learned, the skill just taught) from the start, the virtual partner walking the
    // scene (H), recorded.
    window.tap("Home");
    window.tap("3");
    window.tap("h");
    // The screenshot is taken after the frame that read the keys above: R comes later.
    let learned_shot = window.screenshot(3);
    window.start_recording("demo-004");
    let learned = window.stop_recording_after("demo-004", 6.0);
    let log = window.log();
    assert!(
        !log.contains("safe stop"),
        "the learned mode stopped:\n{log}"
    );
    assert!(
        !log.contains("cannot switch"),
        "the learned mode did not start:\n{log}"
    );
    assert_eq!(learned.sidecar.mode, "learned");
    let run = measure_learned_run(&learned, &scene);
    eprintln!(
        "at {:.0} s, learned: {:.1} s, {run:?}",
        started.elapsed().as_secs_f64(),
        learned.samples.last().unwrap().t_s
    );
    assert!(
        run.travel_y_m > 0.3,
        "the partner and the learned arm moved only {:.3} m toward the goal",
        run.travel_y_m
    );

    // The panel, with its plots filled and the skill trained, leaves the arm free.
    let shot = window.screenshot(4);
    assert_panel_leaves_the_arm_free(&shot);
    drop(window);
    eprintln!(
        "screenshots {}, {}, {} and {}, recordings in {}",
        refused.display(),
        training_shot.display(),
        learned_shot.display(),
        shot.display(),
        demos.display()
    );
}
