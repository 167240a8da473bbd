//! The learned skill in the app: loads the shipped (or a given) skill at start-up into
//! [`ActiveSkill`], plans the learned reference in `SimSystems::Plan` whenever what it
//! depends on changes (on a worker thread in the window) into [`PlannedReference`], which
//! the robot's controller and the drawn path both consume, draws it, and trains a new
//! skill from the recordings in the background (T), hot-swapping it when it is done.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use bevy::gizmos::config::GizmoConfigStore;
use bevy::prelude::*;
use nalgebra::Vector3;

use impedance_lfd_core::recording::{TaskScene, load_recordings};
use impedance_lfd_core::robot::ControllerKind;
use impedance_lfd_core::skill::{PlanRequest, Skill, SkillOptions, plan_points, train_skill};

use super::frame;
use super::palette;
use super::recording::Recorder;
use super::robot::RobotArm;
use super::state::{
    ActiveSkill, ControllerPlanKey, PlanPurpose, PlannedReference, PreviewPlanKey, RobotControl,
    SceneLayout, UiCapture,
};
use super::{FrameSystems, SimSystems};

/// The shipped skill: `IMPEDANCE_LFD_SKILL` if set, otherwise `assets/skills/transport`
/// (trained by `impedance-lfd train --demos demos --out assets/skills/transport`).
pub fn default_skill_dir() -> PathBuf {
    std::env::var_os("IMPEDANCE_LFD_SKILL")
        .map(PathBuf::from)
        .unwrap_or_else(|| crate::assets_dir().join("skills").join("transport"))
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

/// Where [`PlannedReference`] is computed. In the physics step (the default, headless):
/// a test or run sees the new plan, and the controller built on it, in the step that
/// changed what it depends on. On a worker thread (the window): a plan takes tens of ms
/// (`learned-avoid` wraps it up to four times), so dragging an obstacle stays smooth; the
/// drawn plan follows a few frames behind, and a learned controller switches (or
/// re-plans) when its plan arrives.
#[derive(Resource, Debug, Default, Clone, Copy)]
pub struct PlanInBackground(pub bool);

/// The plan being computed on the worker thread, and for what.
#[derive(Default)]
struct PlanInFlight(Option<(PlanPurpose, std::sync::mpsc::Receiver<PlannedReference>)>);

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
    app.init_resource::<SkillTraining>()
        .init_resource::<PlanInBackground>()
        .init_resource::<SkillSource>()
        .add_systems(Startup, load_skill_at_startup)
        .add_systems(
            Update,
            (start_training_key, poll_training)
                .chain()
                .in_set(FrameSystems::Input),
        )
        .add_systems(FixedUpdate, plan_reference.in_set(SimSystems::Plan))
        .add_systems(
            Update,
            draw_planned_reference
                .run_if(resource_exists::<GizmoConfigStore>)
                .in_set(FrameSystems::Ui),
        );
}

/// Makes `skill` the one the learned modes run (the planner re-plans for it, and a
/// running learned controller is rebuilt on the new plan).
pub fn install_skill(skill: Skill, source: PathBuf, active: &mut ActiveSkill) {
    active.skill = Some(Arc::new(skill));
    active.source = Some(source);
    active.error = None;
}

fn load_skill_at_startup(source: Res<SkillSource>, mut active: ResMut<ActiveSkill>) {
    let Some(dir) = source.0.clone() else {
        return;
    };
    match Skill::load(&dir) {
        Ok(skill) => install_skill(skill, dir, &mut active),
        Err(e) => {
            warn!("skill: {e}; the learned modes run the stand-ins");
            active.error = Some(Arc::new(e));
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
                    install_skill(skill, dir, &mut active);
                }
                Err(e) => {
                    error!("skill: the trained skill does not load: {e}");
                    active.error = Some(Arc::new(e));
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

/// What the plan must be made for now: a learned controller's reference, unless the
/// scene is being dragged (the controller then keeps its plan until the drag ends) or
/// no learned mode is selected; otherwise a drawn preview.
fn wanted_plan(
    control: &RobotControl,
    layout: &SceneLayout,
    active: &ActiveSkill,
    arm: &RobotArm,
) -> PlanPurpose {
    if control.kind.is_learned() && !layout.editing {
        PlanPurpose::Controller(ControllerPlanKey {
            control: *control,
            scene_revision: layout.revision,
            skill: active.identity(),
            arm_placements: arm.placements(),
        })
    } else {
        PlanPurpose::Preview(PreviewPlanKey {
            scene_revision: layout.revision,
            kind: control.kind,
            skill: active.identity(),
        })
    }
}

/// The one planning system: keeps [`PlannedReference`] planned for [`wanted_plan`]. A
/// finished background plan is stored even if what it was for has moved on since (the
/// controller only takes a plan made for what it runs); the next one starts at once (one
/// in flight at a time, the newest wins).
fn plan_reference(
    layout: Res<SceneLayout>,
    control: Res<RobotControl>,
    active: Res<ActiveSkill>,
    background: Res<PlanInBackground>,
    mut arm: ResMut<RobotArm>,
    mut planned: ResMut<PlannedReference>,
    mut in_flight: Local<PlanInFlight>,
) {
    if let Some((purpose, receiver)) = &in_flight.0 {
        match receiver.try_recv() {
            Ok(done) => {
                *planned = done;
                in_flight.0 = None;
            }
            Err(std::sync::mpsc::TryRecvError::Empty) => return,
            Err(std::sync::mpsc::TryRecvError::Disconnected) => {
                // Not retried: the same request would stop it again.
                *planned = PlannedReference {
                    error: Some("the planning thread stopped".into()),
                    purpose: *purpose,
                    ..default()
                };
                in_flight.0 = None;
            }
        }
    }
    let wanted = wanted_plan(&control, &layout, &active, &arm);
    if planned.purpose == wanted {
        return;
    }
    let tip = arm.sim.tip_pose().translation.vector;
    let (request, planned_from) = plan_request(wanted, &control, &layout.scene, tip);
    let Some(skill) = active.skill.clone() else {
        // The stand-ins' plan: the straight line to the goal (nothing to preview).
        let points = match wanted {
            PlanPurpose::Controller(_) => vec![planned_from, request.goal],
            _ => Vec::new(),
        };
        *planned = PlannedReference {
            points,
            planned_from,
            purpose: wanted,
            ..default()
        };
        return;
    };
    if background.0 {
        let (sender, receiver) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            // The app may have closed the receiver: nothing to report then.
            let _ = sender.send(plan_for(&skill, &request, planned_from, wanted));
        });
        in_flight.0 = Some((wanted, receiver));
    } else {
        *planned = plan_for(&skill, &request, planned_from, wanted);
    }
}

/// The request a purpose plans: a learned controller's from the tip through the scene
/// to its goal ([`RobotControl::target_world`], else the scene's goal, else, in an empty
/// scene, the tip), with the obstacles in `learned-avoid`; a preview from the scene's
/// start (from the tip while a learned mode's scene is dragged).
fn plan_request(
    purpose: PlanPurpose,
    control: &RobotControl,
    scene: &TaskScene,
    tip: Vector3<f64>,
) -> (PlanRequest, Vector3<f64>) {
    let avoid = control.kind == ControllerKind::LearnedAvoid;
    match purpose {
        PlanPurpose::Controller(_) => {
            let goal = control
                .target_world
                .map(frame::point_to_root)
                .unwrap_or_else(|| {
                    if *scene == TaskScene::default() {
                        tip
                    } else {
                        Vector3::from(scene.goal_m)
                    }
                });
            let mut scene = scene.clone();
            scene.goal_m = goal.into();
            (PlanRequest::from_scene(&scene, tip, avoid), tip)
        }
        PlanPurpose::Preview(_) | PlanPurpose::None => {
            let start = if control.kind.is_learned() {
                tip
            } else {
                Vector3::from(scene.start_m)
            };
            (PlanRequest::from_scene(scene, start, avoid), start)
        }
    }
}

/// The plan for `request`, as [`PlannedReference`] holds it.
fn plan_for(
    skill: &Skill,
    request: &PlanRequest,
    planned_from: Vector3<f64>,
    purpose: PlanPurpose,
) -> PlannedReference {
    match skill.plan(request) {
        Ok(plan) => PlannedReference {
            points: plan_points(&plan),
            planned_from,
            tangent_points: plan
                .obstacles
                .iter()
                .flat_map(|o| o.wrap_points.iter())
                .map(|p| Vector3::new(p[0], p[1], p[2]))
                .collect(),
            min_clearance_m: plan.min_clearance,
            error: None,
            purpose,
        },
        Err(e) => PlannedReference {
            planned_from,
            error: Some(e.to_string()),
            purpose,
            ..default()
        },
    }
}

fn draw_planned_reference(mut gizmos: Gizmos, planned: Res<PlannedReference>) {
    let world = |p: &Vector3<f64>| frame::world_from_base([p.x, p.y, p.z]);
    if planned.points.len() >= 2 {
        gizmos.linestrip(planned.points.iter().map(world), palette::PLAN);
    }
    for p in &planned.tangent_points {
        gizmos.sphere(world(p), 0.008, palette::PLAN);
    }
}
