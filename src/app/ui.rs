//! The tool panel (bevy_egui): mode, channel, scene tool, recording and replay, readouts
//! of `f_e`, `f_c`, effort and the limiter, and live plots of force, stiffness and effort
//! over the last seconds. Windowed only.

use std::collections::VecDeque;

use bevy::ecs::system::SystemParam;
use bevy::gizmos::config::GizmoConfigStore;
use bevy::prelude::*;
use bevy_egui::input::EguiWantsInput;
use bevy_egui::{EguiContexts, EguiPlugin, EguiPrimaryContextPass, egui};
use egui_plot::{Legend, Line, Plot};
use impedance_lfd_core::robot::PassivityReading;
use impedance_lfd_core::robot::control::{ControllerKind, LEARNED_ORIENTATION_HOLD_NM_PER_RAD};
use nalgebra::Matrix3;

use super::frame::world_vector_from_base;
use super::human::{
    KeyboardHand, Replay, VirtualHuman, VirtualTeacher, toggle_replay, toggle_virtual_companion,
};
use super::recording::{Recorder, RecordingSystems, toggle_recording};
use super::robot::RobotArm;
use super::scene_edit::{SceneEditor, SceneTool, load_scene_now, save_scene_now};
use super::skill::{SkillTraining, TrainingProgress, start_training_on_recordings};
use super::state::{
    ActiveSkill, ControlMode, EndEffectorState, HumanChannel, HumanEffort, HumanIntent, JointState,
    LimiterStatus, PassivityStatus, PlannedReference, RobotControl, SceneLayout, UiCapture,
};
use super::{FrameSystems, SimSystems};

/// How many seconds the live plots show.
pub const PLOT_WINDOW_S: f64 = 10.0;
/// Rate of the plotted samples, Hz.
pub const PLOT_RATE_HZ: f64 = 50.0;

/// One plotted instant.
#[derive(Debug, Clone, Copy)]
pub struct TraceSample {
    pub t_s: f64,
    pub f_e_n: f64,
    pub f_c_n: f64,
    pub f_teacher_n: f64,
    /// Principal stiffnesses, N/m, ascending.
    pub stiffness_n_per_m: [f64; 3],
    pub effort_ns: f64,
    /// The energy tank's level and the variable stiffness's injected energy, J (`None`:
    /// no tank / no variable stiffness).
    pub tank_j: Option<f64>,
    pub injected_j: Option<f64>,
}

/// The last [`PLOT_WINDOW_S`] seconds of readouts.
#[derive(Resource, Debug, Default)]
pub struct LiveTraces {
    pub samples: VecDeque<TraceSample>,
}

/// The eigenvalues of a symmetric 3x3 stiffness (N/m), ascending.
pub fn principal_stiffnesses(k: &[[f64; 3]; 3]) -> [f64; 3] {
    let m = Matrix3::from_fn(|i, j| 0.5 * (k[i][j] + k[j][i]));
    let mut values: Vec<f64> = m.symmetric_eigenvalues().iter().copied().collect();
    values.sort_by(f64::total_cmp);
    [values[0], values[1], values[2]]
}

pub(super) fn plugin(app: &mut App) {
    if !app.is_plugin_added::<EguiPlugin>() {
        app.add_plugins(EguiPlugin::default());
    }
    app.init_resource::<LiveTraces>()
        .add_systems(
            FixedUpdate,
            collect_traces
                .in_set(SimSystems::Record)
                .after(RecordingSystems::Sample),
        )
        .add_systems(Update, capture_input.before(FrameSystems::Input))
        .add_systems(EguiPrimaryContextPass, panel)
        .add_systems(
            Update,
            draw_stiffness_ellipsoid
                .in_set(FrameSystems::Ui)
                .run_if(resource_exists::<GizmoConfigStore>),
        );
}

fn collect_traces(
    effort: Res<HumanEffort>,
    end_effector: Res<EndEffectorState>,
    intent: Res<HumanIntent>,
    passivity: Res<PassivityStatus>,
    mut traces: ResMut<LiveTraces>,
) {
    let t = effort.elapsed_s;
    if traces
        .samples
        .back()
        .is_some_and(|last| t - last.t_s < 1.0 / PLOT_RATE_HZ - 1e-9)
    {
        return;
    }
    traces.samples.push_back(TraceSample {
        t_s: t,
        f_e_n: end_effector.f_e.length() as f64,
        f_c_n: end_effector.f_c.length() as f64,
        f_teacher_n: intent.teacher_force.length() as f64,
        stiffness_n_per_m: principal_stiffnesses(&end_effector.stiffness),
        effort_ns: effort.effort_ns,
        tank_j: passivity.0.tank.map(|t| t.level_j),
        injected_j: passivity.0.injected_j(),
    });
    while traces
        .samples
        .front()
        .is_some_and(|first| t - first.t_s > PLOT_WINDOW_S)
    {
        traces.samples.pop_front();
    }
}

/// Semi-axis length of the drawn stiffness ellipsoid per N/m of principal stiffness, m.
pub const ELLIPSOID_M_PER_N_PER_M: f32 = 0.00025;

/// The principal stiffnesses (N/m, ascending) and their unit axes in the world frame.
pub fn stiffness_axes_world(k: &[[f64; 3]; 3]) -> [(f64, Vec3); 3] {
    let m = Matrix3::from_fn(|i, j| 0.5 * (k[i][j] + k[j][i]));
    let eigen = m.symmetric_eigen();
    let mut axes: Vec<(f64, Vec3)> = (0..3)
        .map(|i| {
            let v = eigen.eigenvectors.column(i);
            (
                eigen.eigenvalues[i],
                world_vector_from_base([v[0], v[1], v[2]]).normalize_or_zero(),
            )
        })
        .collect();
    axes.sort_by(|a, b| a.0.total_cmp(&b.0));
    [axes[0], axes[1], axes[2]]
}

/// The stiffness ellipsoid at the end effector: its three principal sections, each
/// semi-axis [`ELLIPSOID_M_PER_N_PER_M`] per N/m along a principal direction.
fn draw_stiffness_ellipsoid(mut gizmos: Gizmos, end_effector: Res<EndEffectorState>) {
    let axes = stiffness_axes_world(&end_effector.stiffness);
    if axes.iter().all(|(k, _)| k.abs() < 1e-6) {
        return;
    }
    let color = Color::srgba(0.1, 0.6, 0.9, 0.9);
    for (a, b) in [(0, 1), (1, 2), (2, 0)] {
        let (ka, ea) = axes[a];
        let (kb, eb) = axes[b];
        let normal = ea.cross(eb);
        if normal.length_squared() < 0.5 {
            continue;
        }
        let rotation = Quat::from_mat3(&Mat3::from_cols(ea, eb, normal.normalize()));
        let half = Vec2::new(ka.max(0.0) as f32, kb.max(0.0) as f32) * ELLIPSOID_M_PER_N_PER_M;
        gizmos
            .ellipse(
                Isometry3d::new(end_effector.position, rotation),
                half,
                color,
            )
            .resolution(48);
    }
}

fn capture_input(wants: Option<Res<EguiWantsInput>>, mut capture: ResMut<UiCapture>) {
    if let Some(wants) = wants {
        capture.pointer = wants.wants_any_pointer_input();
        capture.keyboard = wants.wants_any_keyboard_input();
    }
}

/// The panel's width in points: fixed, so that a long readout or a filled plot wraps or
/// scrolls instead of widening the panel over the arm (at the default camera the arm's
/// leftmost pixel is at about x = 500 of the 1280-wide window).
pub const PANEL_WIDTH: f32 = 360.0;
/// The panel's distance from the window's top-left corner, points.
pub const PANEL_MARGIN: f32 = 8.0;
/// The colour of a problem shown in the panel.
pub const PROBLEM_COLOR: egui::Color32 = egui::Color32::from_rgb(230, 70, 60);

/// The latest progress of the training run, if one was started.
fn progress_of(training: &SkillTraining) -> Option<TrainingProgress> {
    training
        .progress
        .as_ref()
        .and_then(|p| p.lock().ok().map(|p| p.clone()))
}

/// Each problem in `problems` as a red, wrapped line.
fn show_problems(ui: &mut egui::Ui, problems: impl IntoIterator<Item = Option<String>>) {
    for problem in problems.into_iter().flatten() {
        ui.colored_label(PROBLEM_COLOR, problem);
    }
}

/// A fixed live plot of `height` points: no drag, zoom or scroll, y from 0 to at least
/// `y_top` (an arm at rest reads forces of 1e-14 N, which would otherwise label the axis
/// with fourteen zeros).
fn live_plot(id: &str, height: f32, y_top: f64) -> Plot<'_> {
    Plot::new(id)
        .height(height)
        .allow_drag(false)
        .allow_zoom(false)
        .allow_scroll(false)
        .include_y(0.0)
        .include_y(y_top)
}

fn vector_label(v: Vec3) -> String {
    format!(
        "{:5.2} N ({:+5.2}, {:+5.2}, {:+5.2})",
        v.length(),
        v.x,
        v.y,
        v.z
    )
}

/// What the panel shows and switches.
#[derive(SystemParam)]
struct PanelResources<'w> {
    mode: ResMut<'w, ControlMode>,
    control: ResMut<'w, RobotControl>,
    intent: ResMut<'w, HumanIntent>,
    keyboard: ResMut<'w, KeyboardHand>,
    human: ResMut<'w, VirtualHuman>,
    teacher: ResMut<'w, VirtualTeacher>,
    editor: ResMut<'w, SceneEditor>,
    layout: ResMut<'w, SceneLayout>,
    recorder: ResMut<'w, Recorder>,
    replay: ResMut<'w, Replay>,
    joints: Res<'w, JointState>,
    end_effector: Res<'w, EndEffectorState>,
    effort: Res<'w, HumanEffort>,
    limiter: Res<'w, LimiterStatus>,
    passivity: Res<'w, PassivityStatus>,
    traces: Res<'w, LiveTraces>,
    skill: Res<'w, ActiveSkill>,
    training: ResMut<'w, SkillTraining>,
    planned: Res<'w, PlannedReference>,
    arm: Res<'w, RobotArm>,
}

/// The tool panel: the controller and the skill, the readouts, the human inputs, the
/// scene, the recording and the live plots.
fn panel(mut contexts: EguiContexts, mut p: PanelResources) -> Result {
    let ctx = contexts.ctx_mut()?;
    let focused_before = ctx.memory(|m| m.focused());
    let screen = ctx.content_rect();
    let height = (screen.height() - 2.0 * PANEL_MARGIN).max(200.0);
    egui::Window::new("impedance-lfd")
        .default_pos([PANEL_MARGIN, PANEL_MARGIN])
        .fixed_size([PANEL_WIDTH, height])
        .collapsible(true)
        .vscroll(true)
        .show(ctx, |ui| {
            controller_section(ui, &mut p);
            ui.separator();
            readouts_section(ui, &p);
            ui.separator();
            human_section(ui, &mut p);
            ui.separator();
            scene_section(ui, &mut p);
            ui.separator();
            recording_section(ui, &mut p);
            live_plots(ui, &p.traces);
        });
    keep_tab_for_the_channel(ctx, focused_before);
    Ok(())
}

/// The mode, the orientation hold, the skill, its problems and its training.
fn controller_section(ui: &mut egui::Ui, p: &mut PanelResources) {
    ui.heading("Controller");
    egui::ComboBox::from_label("mode")
        .selected_text(p.mode.0.name())
        .show_ui(ui, |ui| {
            for kind in ControllerKind::ALL {
                ui.selectable_value(&mut p.mode.0, kind, kind.name());
            }
        });
    let mut upright = p.control.orientation_hold_nm_per_rad > 0.0;
    if ui
        .checkbox(&mut upright, "hold the gripper upright (learned modes)")
        .on_hover_text(
            "Holds the start orientation without pushing the tip; off: position only, as in the paper (README, Co-manipulation)",
        )
        .changed()
    {
        p.control.orientation_hold_nm_per_rad = if upright {
            LEARNED_ORIENTATION_HOLD_NM_PER_RAD
        } else {
            0.0
        };
    }
    ui.checkbox(
        &mut p.control.energy_tank,
        "energy tank (learned modes with a skill)",
    )
    .on_hover_text(
        "The stiffness above its floor is paid from a tank filled by the damping, so it injects no more energy than the tank's budget (README, Passivity); off: the paper's controller",
    );

    match (&p.skill.skill, &p.skill.source) {
        (Some(s), Some(source)) => ui.label(format!(
            "skill: {} ({} demos, lead {:.1} cm from {:.1} N, limit {:.0} N)",
            source.file_name().map_or_else(
                || source.display().to_string(),
                |n| n.to_string_lossy().into_owned()
            ),
            s.meta.recordings.len(),
            s.meta.lead_m * 100.0,
            s.meta.full_push_n,
            s.meta.force_limit_n
        )),
        _ => ui.label("skill: stand-ins (no trained skill loaded)"),
    };
    let training_failed = progress_of(&p.training)
        .and_then(|p| p.finished)
        .and_then(Result::err);
    show_problems(
        ui,
        [
            p.skill.error.as_ref().map(|e| format!("skill: {e}")),
            training_failed.map(|e| format!("training failed: {e}")),
            p.planned.error.as_ref().map(|e| format!("plan: {e}")),
            p.arm
                .last_stop
                .as_ref()
                .map(|e| format!("robot: {e} (Home resets the arm)")),
        ],
    );
    if let Some(c) = p.planned.min_clearance_m {
        ui.small(format!(
            "planned reference: {} points, clearance {:.3} m",
            p.planned.points.len(),
            c
        ));
    }
    match progress_of(&p.training) {
        Some(p) if p.finished.is_none() => {
            // The stages without steps: the loading before the motion model, the
            // gate fit and the encoder-decoder after it.
            let bar = match p.motion_fraction() {
                Some(fraction) => egui::ProgressBar::new(fraction).show_percentage(),
                None if p.stage == "motion" => egui::ProgressBar::new(1.0).animate(true),
                None => egui::ProgressBar::new(0.0).animate(true),
            };
            ui.add(bar.desired_width(PANEL_WIDTH - 24.0));
            ui.small(p.describe());
            // The bar moves while the thread trains: draw the next frame too.
            ui.ctx().request_repaint();
        }
        progress => {
            if ui.button("train on the recordings (T)").clicked() {
                start_training_on_recordings(&mut p.training, &p.recorder);
            }
            if let Some(Ok(dir)) = progress.and_then(|p| p.finished) {
                ui.small(format!("trained: {}", dir.display()));
            }
        }
    }
}

/// The forces, the effort, the limiter and the stiffness in use.
fn readouts_section(ui: &mut egui::Ui, p: &PanelResources) {
    ui.heading("Readouts");
    egui::Grid::new("readouts").num_columns(2).show(ui, |ui| {
        ui.label("f_e");
        ui.monospace(vector_label(p.end_effector.f_e));
        ui.end_row();
        ui.label("f_c");
        ui.monospace(vector_label(p.end_effector.f_c));
        ui.end_row();
        ui.label("effort");
        ui.monospace(format!(
            "{:.3} N s over {:.1} s",
            p.effort.effort_ns, p.effort.elapsed_s
        ));
        ui.end_row();
        ui.label("limiter");
        ui.monospace(format!(
            "{}, {} clips, peak {:.1} N m",
            if p.limiter.active { "LIMITING" } else { "ok" },
            p.limiter.clips,
            p.limiter.peak_torque_nm,
        ));
        ui.end_row();
        let k = principal_stiffnesses(&p.end_effector.stiffness);
        ui.label("stiffness");
        ui.monospace(format!("{:.0} / {:.0} / {:.0} N/m", k[0], k[1], k[2]));
        ui.end_row();
        passivity_rows(ui, &p.passivity.0);
    });
    if !p.limiter.reason.is_empty() {
        ui.small(format!("limited: {}", p.limiter.reason));
    }
}

/// The passivity monitor's rows of the readouts: the energy the variable stiffness
/// injected, the tank and the Kronander-Billard margin (now and worst).
fn passivity_rows(ui: &mut egui::Ui, reading: &PassivityReading) {
    if !reading.variable {
        ui.label("passivity");
        ui.monospace("constant stiffness");
        ui.end_row();
        return;
    }
    ui.label("injected");
    ui.monospace(match reading.tank {
        Some(tank) => format!(
            "{:.4} J of {:.3} J budget",
            reading.energy_injected_j, tank.budget_j
        ),
        None => format!("{:.4} J (no tank)", reading.energy_injected_j),
    });
    ui.end_row();
    if let Some(tank) = reading.tank {
        ui.label("tank");
        ui.monospace(format!(
            "{:.3} J (min {:.3}), K_var x{:.2}",
            tank.level_j,
            reading.tank_energy_min_j.unwrap_or(tank.level_j),
            tank.scale
        ));
        ui.end_row();
    }
    ui.label("KB margin");
    let or_dash = |m: Option<f64>| m.map_or("-".to_owned(), |m| format!("{m:+.1}"));
    ui.monospace(format!(
        "{} /s (worst {}, {:.2} s < 0)",
        or_dash(reading.kb_margin_per_s),
        or_dash(reading.kb_margin_min_per_s),
        reading.kb_violation_s
    ));
    ui.end_row();
}

/// The channel, the keyboard hand's speed and the virtual companion.
fn human_section(ui: &mut egui::Ui, p: &mut PanelResources) {
    ui.heading("Human");
    ui.horizontal(|ui| {
        ui.label("channel (Tab):");
        for channel in [HumanChannel::Teacher, HumanChannel::Partner] {
            ui.radio_value(&mut p.intent.active_channel, channel, channel.name());
        }
    });
    let (low, high) = KeyboardHand::RANGE_M_PER_S;
    ui.add(
        egui::Slider::new(&mut p.keyboard.speed_m_per_s, low..=high)
            .text("key hand speed m/s (+/-)"),
    );
    let mut scripted = p.human.active || p.teacher.0.active;
    let companion = match p.intent.active_channel {
        HumanChannel::Teacher => "virtual partner walks the scene (H)",
        HumanChannel::Partner => "virtual teacher follows you (H)",
    };
    if ui.checkbox(&mut scripted, companion).changed() {
        let channel = p.intent.active_channel;
        toggle_virtual_companion(&mut p.human, &mut p.teacher, &p.layout.scene, channel);
    }
    ui.label(format!(
        "source: {}   clipped: {} (max {:.0} N requested)",
        p.intent.source.name(),
        p.intent.clipped_count,
        p.intent.max_requested_n
    ));
}

/// The scene tools, the placement sizes, save and load.
fn scene_section(ui: &mut egui::Ui, p: &mut PanelResources) {
    ui.heading("Scene");
    ui.horizontal_wrapped(|ui| {
        for tool in SceneTool::ALL {
            ui.radio_value(&mut p.editor.tool, tool, tool.name());
        }
    });
    ui.add(
        egui::Slider::new(&mut p.editor.placement_height_m, 0.05..=0.8).text("placement height m"),
    );
    ui.add(
        egui::Slider::new(&mut p.editor.obstacle_radius_m, 0.01..=0.2).text("obstacle radius m"),
    );
    ui.horizontal(|ui| {
        if ui.button("save (F5)").clicked() {
            save_scene_now(&mut p.editor, &p.layout);
        }
        if ui.button("load (F9)").clicked() {
            load_scene_now(&mut p.editor, &mut p.layout);
        }
        ui.label(format!(
            "{} obstacles, {} via points, rev {}",
            p.layout.scene.obstacles.len(),
            p.layout.scene.via_points_m.len(),
            p.layout.revision
        ));
    });
    if !p.editor.status.is_empty() {
        ui.small(p.editor.status.as_str());
    }
}

/// Recording and replay.
fn recording_section(ui: &mut egui::Ui, p: &mut PanelResources) {
    ui.heading("Recording");
    ui.horizontal(|ui| {
        let label = if p.recorder.is_recording() {
            "stop (R)"
        } else {
            "record (R)"
        };
        if ui.button(label).clicked() {
            toggle_recording(&mut p.recorder, &p.intent, &p.joints, &p.mode, &p.layout);
        }
        let label = if p.replay.playing {
            "stop replay (P)"
        } else {
            "replay (P)"
        };
        if ui.button(label).clicked() {
            toggle_replay(&mut p.replay, &p.recorder);
        }
    });
    match p.recorder.current_name() {
        Some(name) => ui.label(format!(
            "recording {name}: {} samples at {:.0} Hz",
            p.recorder.samples(),
            p.recorder.rate_hz
        )),
        None => ui.label(match &p.recorder.last_saved {
            Some(path) => format!("saved {}", path.display()),
            None => format!("idle; files go to {}", p.recorder.dir.display()),
        }),
    };
    show_problems(
        ui,
        [p.recorder.last_error.clone(), p.replay.last_error.clone()],
    );
}

/// The live plots of the last 10 s.
fn live_plots(ui: &mut egui::Ui, traces: &LiveTraces) {
    let series = |f: &dyn Fn(&TraceSample) -> f64| -> Vec<[f64; 2]> {
        traces.samples.iter().map(|s| [s.t_s, f(s)]).collect()
    };
    egui::CollapsingHeader::new("live plots (last 10 s)")
        .default_open(true)
        .show(ui, |ui| {
            ui.label("force (N)");
            live_plot("force plot", 70.0, 1.0)
                .legend(Legend::default())
                .show(ui, |plot| {
                    plot.line(Line::new("|f_e|", series(&|s| s.f_e_n)));
                    plot.line(Line::new("|f_c|", series(&|s| s.f_c_n)));
                    plot.line(Line::new("|f_teacher|", series(&|s| s.f_teacher_n)));
                });
            ui.label("principal stiffness (N/m)");
            live_plot("stiffness plot", 70.0, 10.0)
                .legend(Legend::default())
                .show(ui, |plot| {
                    for (i, name) in ["k1", "k2", "k3"].into_iter().enumerate() {
                        plot.line(Line::new(name, series(&|s| s.stiffness_n_per_m[i])));
                    }
                });
            ui.label("effort (N s)");
            live_plot("effort plot", 60.0, 0.1).show(ui, |plot| {
                plot.line(Line::new("effort", series(&|s| s.effort_ns)));
            });
            if traces.samples.iter().any(|s| s.injected_j.is_some()) {
                let optional = |f: &dyn Fn(&TraceSample) -> Option<f64>| -> Vec<[f64; 2]> {
                    traces
                        .samples
                        .iter()
                        .filter_map(|s| f(s).map(|v| [s.t_s, v]))
                        .collect()
                };
                ui.label("energy (J): tank and injected by K_var");
                live_plot("energy plot", 60.0, 0.01)
                    .legend(Legend::default())
                    .show(ui, |plot| {
                        plot.line(Line::new("tank", optional(&|s| s.tank_j)));
                        plot.line(Line::new("injected", optional(&|s| s.injected_j)));
                    });
            }
        });
}

/// Tab is the channel key (`human.rs`), but with no widget focused egui gives the panel's
/// first widget the keyboard focus on Tab, and from then on the panel captures every key
/// ([`UiCapture::keyboard`]): the arrows would move the focus instead of the keyboard's
/// hand. So a Tab that finds no widget focused (`focused_before`, read before the panel
/// is drawn) leaves none focused; a Tab inside a focused text field keeps egui's meaning.
fn keep_tab_for_the_channel(ctx: &egui::Context, focused_before: Option<egui::Id>) {
    if focused_before.is_none()
        && ctx.input(|i| i.key_pressed(egui::Key::Tab))
        && let Some(id) = ctx.memory(|m| m.focused())
    {
        ctx.memory_mut(|m| m.surrender_focus(id));
    }
}
