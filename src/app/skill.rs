//! The learned skill in the app: loads the shipped (or a given) skill at start-up and
//! makes it the `learned` / `learned-avoid` controllers' parts, re-plans and draws the
//! learned reference when the scene or the mode changes (on a worker thread in the
//! window), and trains a new skill from the recordings in the background (T),
//! hot-swapping the controller when it is done.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use bevy::gizmos::config::GizmoConfigStore;
use bevy::prelude::*;
use nalgebra::Vector3;

use crate::core_lib::recording::load_recordings;
use crate::core_lib::robot::ControllerKind;
use crate::core_lib::skill::{PlanRequest, Skill, SkillOptions, plan_points, train_skill};

use super::FrameSystems;
use super::recording::Recorder;
use super::robot::LearnedPartsFactory;
use super::scene_edit::palette;
use super::state::{ControlMode, SceneLayout, UiCapture, world_from_base};

/// The shipped skill: `IMPEDANCE_LFD_SKILL` if set, otherwise `assets/skills/transport`
/// (trained by `impedance-lfd train --demos demos --out assets/skills/transport`).
pub fn default_skill_dir() -> PathBuf {
    std::env::var_os("IMPEDANCE_LFD_SKILL")
        .map(PathBuf::from)
        .unwrap_or_else(|| crate::assets_dir().join("skills").join("transport"))
}

/// The skill the learned modes run, where it came from, and the last error.
#[derive(Resource, Default)]
pub struct ActiveSkill {
    pub skill: Option<Arc<Skill>>,
    pub source: Option<PathBuf>,
    pub error: Option<String>,
}

/// A background training run started from the app.
#[derive(Resource, Default)]
pub struct SkillTraining {
    pub progress: Option<Arc<Mutex<TrainingProgress>>>,
}

/// What the training thread reports.
#[derive(Debug, Clone, Default)]
pub struct TrainingProgress {
    pub stage: String,
    pub step: usize,
    pub loss: f64,
    /// The motion model's optimiser steps in all (its stage reports `step` of these).
    pub motion_steps: usize,
    /// When the run started.
    pub started: Option<Instant>,
    /// `Some(Ok(dir))` when the new skill is saved in `dir`, `Some(Err)` on failure.
    pub finished: Option<Result<PathBuf, String>>,
}

impl TrainingProgress {
    /// The share of the motion model's steps done, or `None` in the stages that report
    /// no steps (loading, the gate fit and the encoder-decoder).
    pub fn motion_fraction(&self) -> Option<f32> {
        (self.stage == "motion" && self.motion_steps > 0 && self.step < self.motion_steps)
            .then(|| self.step as f32 / self.motion_steps as f32)
    }

    /// One line for the panel: the stage, the step and loss when there are steps, and
    /// the seconds since the start.
    pub fn describe(&self) -> String {
        let elapsed = self.started.map_or(0.0, |t| t.elapsed().as_secs_f64());
        match self.motion_fraction() {
            Some(_) => format!(
                "training the motion model: step {} / {}, loss {:.2e} ({elapsed:.0} s)",
                self.step, self.motion_steps, self.loss
            ),
            None if self.stage == "motion" => {
                format!("fitting the gate and the encoder-decoder ({elapsed:.0} s)")
            }
            None => format!("training: {} ({elapsed:.0} s)", self.stage),
        }
    }
}

/// The learned reference from the scene's start for the current mode (base frame), with
/// the tangent points of the obstacle wraps, re-planned on every scene or mode change.
#[derive(Resource, Debug, Default, Clone)]
pub struct PlannedPath {
    pub points: Vec<Vector3<f64>>,
    pub tangent_points: Vec<Vector3<f64>>,
    pub min_clearance_m: Option<f64>,
    pub error: Option<String>,
    planned_for: Option<PlanKey>,
}

/// What a drawn plan depends on: the scene's revision, the mode and the skill (by
/// identity: a hot-swapped skill is a new allocation while the old one is still alive,
/// so the address changes).
type PlanKey = (u64, ControllerKind, usize);

/// Where [`PlannedPath`] is computed. On the frame's thread (the default, headless): a
/// test or run sees the new plan after the update that changed the scene. On a worker
/// thread (the window): a plan takes tens of ms (`learned-avoid` wraps it up to four
/// times), so dragging an obstacle stays smooth and the drawn plan follows a few frames
/// behind.
#[derive(Resource, Debug, Default, Clone, Copy)]
pub struct PlanInBackground(pub bool);

/// The plan being computed on the worker thread, and for what.
#[derive(Default)]
struct PlanInFlight(Option<(PlanKey, std::sync::mpsc::Receiver<PlannedPath>)>);

/// Where the skill a run loads comes from (set before the app starts to override
/// [`default_skill_dir`]; `None` runs the stand-ins).
#[derive(Resource, Debug, Clone)]
pub struct SkillSource(pub Option<PathBuf>);

impl Default for SkillSource {
    fn default() -> Self {
        Self(Some(default_skill_dir()))
    }
}

pub(super) fn plugin(app: &mut App) {
    app.init_resource::<ActiveSkill>()
        .init_resource::<SkillTraining>()
        .init_resource::<PlannedPath>()
        .init_resource::<PlanInBackground>()
        .init_resource::<SkillSource>()
        .add_systems(Startup, load_skill_at_startup)
        .add_systems(
            Update,
            (start_training_key, poll_training)
                .chain()
                .in_set(FrameSystems::Input),
        )
        .add_systems(
            Update,
            (
                replan_path,
                draw_planned_path.run_if(resource_exists::<GizmoConfigStore>),
            )
                .chain()
                .in_set(FrameSystems::Ui),
        );
}

/// Makes `skill` the learned modes' parts (the robot plugin rebuilds the controller).
pub fn install_skill(
    skill: Skill,
    source: PathBuf,
    active: &mut ActiveSkill,
    factory: &mut LearnedPartsFactory,
) {
    let skill = Arc::new(skill);
    let for_factory = skill.clone();
    *factory = LearnedPartsFactory {
        build: Box::new(move |_chain, request| {
            for_factory
                .parts(request.scene, request.kind == ControllerKind::LearnedAvoid)
                .map_err(|e| e.to_string())
        }),
        description: format!(
            "skill {} ({} demonstrations, lead {:.1} cm from a {:.1} N push)",
            source.display(),
            skill.meta.recordings.len(),
            skill.meta.lead_m * 100.0,
            skill.meta.full_push_n
        ),
    };
    active.skill = Some(skill);
    active.source = Some(source);
    active.error = None;
}

fn load_skill_at_startup(
    source: Res<SkillSource>,
    mut active: ResMut<ActiveSkill>,
    mut factory: ResMut<LearnedPartsFactory>,
) {
    let Some(dir) = source.0.clone() else {
        return;
    };
    match Skill::load(&dir) {
        Ok(skill) => install_skill(skill, dir, &mut active, &mut factory),
        Err(e) => {
            warn!("skill: {e}; the learned modes run the stand-ins");
            active.error = Some(e.to_string());
        }
    }
}

/// T trains a new skill on the recordings in the recorder's directory.
fn start_training_key(
    keys: Res<ButtonInput<KeyCode>>,
    capture: Res<UiCapture>,
    recorder: Res<Recorder>,
    mut training: ResMut<SkillTraining>,
) {
    if !capture.keyboard && keys.just_pressed(KeyCode::KeyT) {
        start_training_on_recordings(&mut training, &recorder);
    }
}

/// Trains on the recordings in `recorder`'s directory (where R saves them) and saves the
/// skill in its `skill` subdirectory.
pub fn start_training_on_recordings(training: &mut SkillTraining, recorder: &Recorder) {
    let demos = recorder.dir.clone();
    let out = demos.join("skill");
    start_training(training, demos, out);
}

/// Starts training on the recordings in `demos` in a background thread (no-op while one
/// runs); the skill is saved to `out` and installed when done.
pub fn start_training(training: &mut SkillTraining, demos: PathBuf, out: PathBuf) {
    if training
        .progress
        .as_ref()
        .is_some_and(|p| p.lock().is_ok_and(|p| p.finished.is_none()))
    {
        return;
    }
    let options = SkillOptions::default();
    let progress = Arc::new(Mutex::new(TrainingProgress {
        stage: "loading recordings".into(),
        motion_steps: options.motion.steps,
        started: Some(Instant::now()),
        ..default()
    }));
    info!("skill: training on the recordings in {}", demos.display());
    training.progress = Some(progress.clone());
    std::thread::spawn(move || {
        let report = |stage: &str, step: usize, loss: f64| {
            if let Ok(mut p) = progress.lock() {
                p.stage = stage.to_owned();
                p.step = step;
                p.loss = loss;
            }
        };
        let result = (|| -> Result<PathBuf, String> {
            let recordings = load_recordings(&demos).map_err(|e| e.to_string())?;
            let (skill, _) = train_skill(&recordings, &options, report)
                .map_err(|e| format!("{e} (the recordings in {})", demos.display()))?;
            skill.save(&out).map_err(|e| e.to_string())?;
            Ok(out)
        })();
        if let Ok(mut p) = progress.lock() {
            p.finished = Some(result);
        }
    });
}

fn poll_training(
    mut training: ResMut<SkillTraining>,
    mut active: ResMut<ActiveSkill>,
    mut factory: ResMut<LearnedPartsFactory>,
    mut installed: Local<bool>,
) {
    let Some(progress) = training.progress.clone() else {
        return;
    };
    let finished = progress.lock().ok().and_then(|p| p.finished.clone());
    match finished {
        None => *installed = false,
        Some(Ok(dir)) if !*installed => {
            *installed = true;
            match Skill::load(&dir) {
                Ok(skill) => {
                    info!("skill: trained and installed {}", dir.display());
                    install_skill(skill, dir, &mut active, &mut factory);
                }
                Err(e) => {
                    error!("skill: the trained skill does not load: {e}");
                    active.error = Some(e.to_string());
                }
            }
            training.set_changed();
        }
        Some(Err(e)) if !*installed => {
            // The skill in use stays; the panel shows the failure from the progress.
            *installed = true;
            error!("skill: training failed: {e}");
        }
        Some(_) => {}
    }
}

fn replan_path(
    layout: Res<SceneLayout>,
    mode: Res<ControlMode>,
    active: Res<ActiveSkill>,
    background: Res<PlanInBackground>,
    mut planned: ResMut<PlannedPath>,
    mut in_flight: Local<PlanInFlight>,
) {
    // A finished background plan is shown, even if the scene has moved on since: the
    // next one starts below (one in flight at a time, the newest scene wins).
    if let Some((key, receiver)) = &in_flight.0 {
        match receiver.try_recv() {
            Ok(mut done) => {
                done.planned_for = Some(*key);
                *planned = done;
                in_flight.0 = None;
            }
            Err(std::sync::mpsc::TryRecvError::Empty) => return,
            Err(std::sync::mpsc::TryRecvError::Disconnected) => {
                // Not retried: the same scene would stop it again.
                *planned = PlannedPath {
                    error: Some("the planning thread stopped".into()),
                    planned_for: Some(*key),
                    ..default()
                };
                in_flight.0 = None;
            }
        }
    }
    let skill_id = active.skill.as_ref().map_or(0, |s| Arc::as_ptr(s) as usize);
    let key = (layout.revision, mode.0, skill_id);
    if planned.planned_for == Some(key) {
        return;
    }
    let Some(skill) = active.skill.clone() else {
        *planned = PlannedPath {
            planned_for: Some(key),
            ..default()
        };
        return;
    };
    let avoid = mode.0 == ControllerKind::LearnedAvoid;
    let start = Vector3::from(layout.scene.start_m);
    let request = PlanRequest::from_scene(&layout.scene, start, avoid);
    if background.0 {
        let (sender, receiver) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            // The app may have closed the receiver: nothing to report then.
            let _ = sender.send(draw_plan(&skill, &request));
        });
        in_flight.0 = Some((key, receiver));
    } else {
        *planned = draw_plan(&skill, &request);
        planned.planned_for = Some(key);
    }
}

/// The plan for `request` in the form [`PlannedPath`] draws.
fn draw_plan(skill: &Skill, request: &PlanRequest) -> PlannedPath {
    match skill.plan(request) {
        Ok(plan) => PlannedPath {
            points: plan_points(&plan),
            tangent_points: plan
                .obstacles
                .iter()
                .flat_map(|o| o.wrap_points.iter())
                .map(|p| Vector3::new(p[0], p[1], p[2]))
                .collect(),
            min_clearance_m: plan.min_clearance,
            error: None,
            planned_for: None,
        },
        Err(e) => PlannedPath {
            error: Some(e.to_string()),
            ..default()
        },
    }
}

fn draw_planned_path(mut gizmos: Gizmos, planned: Res<PlannedPath>) {
    let world = |p: &Vector3<f64>| world_from_base([p.x, p.y, p.z]);
    if planned.points.len() >= 2 {
        gizmos.linestrip(planned.points.iter().map(world), palette::PLAN);
    }
    for p in &planned.tangent_points {
        gizmos.sphere(world(p), 0.008, palette::PLAN);
    }
}
