//! The Bevy app: one plugin per file, composed here, with one ordered system-set
//! pipeline. The same plugins run in a window or headless; only the window and render
//! plugins differ.
//!
//! Per physics step (`FixedUpdate`, 1 kHz), configured once, here, in bevy_rapier's
//! shape: [`SimSystems::ReadInput`] -> [`SimSystems::Plan`] -> [`SimSystems::Control`] ->
//! [`SimSystems::Integrate`] -> [`SimSystems::Physics`] (rapier's own sets inside) ->
//! [`SimSystems::Writeback`] -> [`SimSystems::Record`]. Per rendered frame (`Update`):
//! [`FrameSystems::Input`] -> [`FrameSystems::Camera`] -> [`FrameSystems::Ui`].
//!
//! The modules are layered, and a module only names those below it: [`frame`] (the frame
//! conversions) and [`palette`] (the colours), then [`physics`] and [`scene`], then [`state`] (the resources the
//! plugins share), then the plugins that write it ([`human`], [`recording`], [`robot`],
//! [`scene_edit`], [`skill`]), then those that only show and switch ([`ui`],
//! [`session_keys`], [`screenshot`], [`camera`]). `tests/app.rs` checks that no two app
//! modules name each other.

pub mod camera;
pub mod frame;
pub mod human;
pub mod palette;
pub mod physics;
pub mod recording;
pub mod robot;
pub mod scene;
pub mod scene_edit;
pub mod screenshot;
pub mod session_keys;
pub mod skill;
pub mod state;
pub mod ui;

use std::path::PathBuf;

use bevy::app::FixedMainScheduleOrder;
use bevy::ecs::schedule::{InternedScheduleLabel, ScheduleLabel, SingleThreadedExecutor};
use bevy::prelude::*;
use bevy::time::TimeUpdateStrategy;

/// The time-critical pipeline, run once per physics step in `FixedUpdate`, in this order.
#[derive(SystemSet, Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SimSystems {
    /// The inputs are read: the human's force sources (keyboard, mouse, script, replay)
    /// write the intent, the selected mode becomes the controller selection.
    ReadInput,
    /// The learned reference is planned (once, for the controller and the drawn path).
    Plan,
    /// The controller is (re)built on the plan when its selection changed, and computes
    /// this step's torque behind the safety limiter.
    Control,
    /// The core integrates the arm one step under that torque and the external forces.
    Integrate,
    /// rapier: its bodies are synced, its solver steps (only while a dynamic body
    /// exists), its results are written back.
    Physics,
    /// The arm's contacts are read back and its new state is published.
    Writeback,
    /// The new state is recorded and traced.
    Record,
}

/// The per-frame pipeline, run once per rendered frame in `Update`.
#[derive(SystemSet, Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum FrameSystems {
    /// Mouse and keyboard are read.
    Input,
    /// The camera follows the input.
    Camera,
    /// Panels, readouts and gizmos are drawn.
    Ui,
}

/// The composition root: every plugin of the simulator, in a window or headless.
pub fn plugin(app: &mut App) {
    app.configure_sets(
        FixedUpdate,
        (
            SimSystems::ReadInput,
            SimSystems::Plan,
            SimSystems::Control,
            SimSystems::Integrate,
            SimSystems::Physics,
            SimSystems::Writeback,
            SimSystems::Record,
        )
            .chain(),
    )
    .configure_sets(
        Update,
        (FrameSystems::Input, FrameSystems::Camera, FrameSystems::Ui).chain(),
    );
    app.add_plugins((
        state::plugin,
        physics::plugin,
        scene::plugin,
        robot::plugin,
        human::plugin,
        scene_edit::plugin,
        recording::plugin,
        skill::plugin,
        session_keys::plugin,
    ));
}

/// A headless app that every app test and experiment uses: Bevy's minimal plugins,
/// rapier at 1 kHz in `FixedUpdate`, and deterministic time, so that after
/// [`prime_headless`] every `update()` runs exactly `steps_per_update` physics steps.
pub fn headless_app(steps_per_update: u32) -> App {
    let mut app = App::new();
    app.add_plugins(MinimalPlugins)
        .add_plugins((bevy::transform::TransformPlugin, bevy::input::InputPlugin))
        .insert_resource(TimeUpdateStrategy::FixedTimesteps(steps_per_update))
        .add_plugins(plugin);
    // A 1 kHz step is a few microseconds of work per system: waking worker threads for
    // each of them costs more than the systems (measured 3-4x slower multi-threaded in
    // `cargo bench --bench controller`), and one thread is deterministic by construction.
    for label in [
        Main.intern(),
        First.intern(),
        PreUpdate.intern(),
        RunFixedMainLoop.intern(),
        FixedFirst.intern(),
        FixedPreUpdate.intern(),
        FixedUpdate.intern(),
        FixedPostUpdate.intern(),
        FixedLast.intern(),
        Update.intern(),
        PostUpdate.intern(),
        Last.intern(),
    ] {
        single_threaded(&mut app, label);
    }
    app
}

fn single_threaded(app: &mut App, schedule: impl ScheduleLabel) {
    app.edit_schedule(schedule, |s| {
        s.set_executor(SingleThreadedExecutor::new());
    });
}

/// Finishes plugin setup and runs the first update (which never runs `FixedUpdate`), so
/// that from here on each `update()` is a known number of physics steps. Call it after
/// adding any extra plugins or systems to a [`headless_app`].
pub fn prime_headless(app: &mut App) {
    app.finish();
    app.cleanup();
    skip_empty_fixed_schedules(app);
    app.update();
}

/// An empty fixed schedule still costs a schedule lookup and an executor run in every
/// physics step; the headless app drops those that have no systems once its plugins are
/// built (FixedFirst, FixedPreUpdate and FixedLast here).
fn skip_empty_fixed_schedules(app: &mut App) {
    let world = app.world_mut();
    let schedules = world.resource::<Schedules>();
    let order = world.resource::<FixedMainScheduleOrder>();
    let kept: Vec<InternedScheduleLabel> = order
        .labels
        .iter()
        .copied()
        .filter(|label| schedules.get(*label).is_some_and(|s| s.systems_len() > 0))
        .collect();
    world.resource_mut::<FixedMainScheduleOrder>().labels = kept;
}

/// A screenshot to take after rendering a number of frames.
#[derive(Debug, Clone)]
pub struct ScreenshotRequest {
    pub path: PathBuf,
    pub frames: u32,
}

/// Options of the windowed app.
#[derive(Debug, Clone)]
pub struct WindowOptions {
    /// Render N frames, save a PNG and exit.
    pub screenshot: Option<ScreenshotRequest>,
    /// Start in this controller mode instead of zero-gravity.
    pub mode: Option<impedance_lfd_core::robot::ControllerKind>,
    /// Start the virtual human (partner channel) along the scene.
    pub virtual_human: bool,
    /// The learned modes' energy tank (on by default).
    pub energy_tank: bool,
    /// The arm (default: the shipped Panda).
    pub arm: Option<impedance_lfd_core::robot::Chain>,
}

impl Default for WindowOptions {
    fn default() -> Self {
        Self {
            screenshot: None,
            mode: None,
            virtual_human: false,
            energy_tank: true,
            arm: None,
        }
    }
}

/// What the window starts with, applied once after start-up.
#[derive(Resource, Debug, Clone)]
struct InitialSetup {
    mode: Option<impedance_lfd_core::robot::ControllerKind>,
    virtual_human: bool,
    energy_tank: bool,
}

/// The window starts with the arm at rest at the scene's start (when it can reach it),
/// the chosen mode and, if asked, the virtual human.
fn apply_initial_setup(
    setup: Res<InitialSetup>,
    layout: Res<state::SceneLayout>,
    mut arm: ResMut<robot::RobotArm>,
    mut end_effector: ResMut<state::EndEffectorState>,
    mut mode: ResMut<state::ControlMode>,
    mut control: ResMut<state::RobotControl>,
    mut human: ResMut<human::VirtualHuman>,
) {
    control.energy_tank = setup.energy_tank;
    if robot::place_arm_at_start(&mut arm, &layout.scene) {
        // The sources of the first physics step read where the tip is now.
        end_effector.position = arm.tip_world();
        end_effector.velocity = Vec3::ZERO;
    }
    if let Some(kind) = setup.mode {
        mode.0 = kind;
    }
    if setup.virtual_human && !human.active {
        human::toggle_virtual_human_along(&mut human, &layout.scene, state::HumanChannel::Partner);
    }
}

/// Builds the windowed app: Bevy's default plugins (as far as our features enable them),
/// the camera, and the simulator.
pub fn windowed_app(options: WindowOptions) -> App {
    let mut app = App::new();
    app.add_plugins(DefaultPlugins.set(WindowPlugin {
        primary_window: Some(Window {
            title: "impedance-lfd".into(),
            resolution: (1280u32, 800u32).into(),
            ..default()
        }),
        ..default()
    }))
    .insert_resource(ClearColor(Color::srgb(0.80, 0.85, 0.90)));
    if let Some(chain) = options.arm {
        match robot::RobotArm::for_chain(chain) {
            Ok(arm) => {
                app.insert_resource(arm);
            }
            Err(e) => error!("robot: {e}; running the shipped Panda"),
        }
    }
    app.add_plugins((plugin, camera::plugin, ui::plugin))
        .insert_resource(skill::PlanInBackground(true))
        .insert_resource(InitialSetup {
            mode: options.mode,
            virtual_human: options.virtual_human,
            energy_tank: options.energy_tank,
        })
        .add_systems(PostStartup, apply_initial_setup);
    if let Some(request) = options.screenshot {
        app.insert_resource(screenshot::PendingScreenshot::new(request));
    }
    app.add_plugins(screenshot::plugin);
    app
}

/// Runs the windowed app until the window is closed (or the screenshot is saved).
pub fn run_windowed(options: WindowOptions) -> anyhow::Result<()> {
    let exit = windowed_app(options).run();
    match exit {
        AppExit::Success => Ok(()),
        AppExit::Error(code) => anyhow::bail!("the simulator exited with code {code}"),
    }
}
