//! Recording demonstrations and replaying them. R starts and stops a recording at a fixed
//! rate into `demos/NAME.csv` (plus its JSON sidecar) through the core's crash-safe
//! [`RecordingWriter`]; P replays the last recording as a human force source. After every
//! physics step the human's effort (the integral of `|f_e|`) is accumulated.
//!
//! A sample holds the end effector in the robot base frame: `x` and `xd` from
//! [`EndEffectorState`], `xdd` the backward difference of the velocity over one physics
//! step, `f_e` the wrist sensor, `f_teacher` the teacher channel of [`HumanIntent`], and
//! `q, qd, tau` from [`JointState`].

use std::path::{Path, PathBuf};

use bevy::prelude::*;
use impedance_lfd_core::recording::{
    RECORDING_FORMAT_VERSION, RecordingError, RecordingSample, RecordingSidecar, RecordingWriter,
    columns,
};

use super::frame::{base_from_world, base_vector_from_world};
use super::state::PHYSICS_HZ;
use super::state::{
    ControlMode, EndEffectorState, ForceSource, HumanEffort, HumanIntent, JointState,
    PassivityStatus, SceneLayout, UiCapture,
};
use super::{FrameSystems, SimSystems};

/// Where recordings go: `IMPEDANCE_LFD_DEMOS` if set, otherwise `demos/` in the source
/// tree this binary was built from (where the shipped demonstrations are).
pub fn default_demos_dir() -> PathBuf {
    std::env::var_os("IMPEDANCE_LFD_DEMOS")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/demos")))
}

/// The default recording rate, Hz.
pub const DEFAULT_RATE_HZ: f64 = 100.0;

/// Systems of this plugin inside [`SimSystems::Record`]. Whatever writes
/// [`EndEffectorState`] and [`JointState`] after the physics step must run before
/// [`RecordingSystems::Sample`].
#[derive(SystemSet, Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum RecordingSystems {
    Sample,
}

/// A recording in progress.
struct Session {
    writer: RecordingWriter,
    name: String,
    sidecar: RecordingSidecar,
    /// Physics steps since the start.
    steps: u64,
    /// One sample every `decimation` physics steps.
    decimation: u64,
    previous_velocity: Option<Vec3>,
}

/// The recorder: where it writes, at what rate, and the recording in progress.
#[derive(Resource)]
pub struct Recorder {
    pub dir: PathBuf,
    pub rate_hz: f64,
    session: Option<Session>,
    /// The last finished recording.
    pub last_saved: Option<PathBuf>,
    /// The last error (start, sample or finish), for the panel.
    pub last_error: Option<String>,
}

impl Default for Recorder {
    fn default() -> Self {
        Self::new(default_demos_dir(), DEFAULT_RATE_HZ)
    }
}

impl Recorder {
    pub fn new(dir: PathBuf, rate_hz: f64) -> Self {
        Self {
            dir,
            rate_hz,
            session: None,
            last_saved: None,
            last_error: None,
        }
    }

    pub fn is_recording(&self) -> bool {
        self.session.is_some()
    }

    /// The name of the recording in progress.
    pub fn current_name(&self) -> Option<&str> {
        self.session.as_ref().map(|s| s.name.as_str())
    }

    /// Samples written so far by the recording in progress.
    pub fn samples(&self) -> usize {
        self.session.as_ref().map_or(0, |s| s.writer.samples())
    }

    /// The first `demo-NNN` with no recording (finished or partial, or a sidecar left
    /// alone by a crash) in the directory: the writer never replaces one.
    pub fn next_free_name(&self) -> String {
        (1..)
            .map(|i| format!("demo-{i:03}"))
            .find(|name| {
                ["csv", "csv.part", "json", "json.part"].iter().all(|ext| {
                    let path = self.dir.join(format!("{name}.{ext}"));
                    path.symlink_metadata().is_err()
                })
            })
            .expect("some name is free")
    }

    /// Starts recording `name` with `joints` joints; the mode, source and scene go into
    /// the sidecar.
    pub fn start(
        &mut self,
        name: &str,
        joints: usize,
        mode: &str,
        source: &str,
        scene: &impedance_lfd_core::recording::TaskScene,
    ) -> Result<(), RecordingError> {
        if self.session.is_some() {
            self.stop()?;
        }
        let writer = RecordingWriter::create(
            &self.dir,
            name,
            joints,
            self.rate_hz,
            mode,
            source,
            scene.clone(),
        )?;
        let decimation = (PHYSICS_HZ / self.rate_hz).round().max(1.0) as u64;
        self.session = Some(Session {
            writer,
            name: name.to_owned(),
            sidecar: RecordingSidecar::at_start(
                name,
                joints,
                PHYSICS_HZ / decimation as f64,
                mode,
                source,
                scene,
            ),
            steps: 0,
            decimation,
            previous_velocity: None,
        });
        self.last_error = None;
        Ok(())
    }

    /// Finishes the recording in progress (atomic rename plus sidecar); returns its CSV.
    pub fn stop(&mut self) -> Result<PathBuf, RecordingError> {
        let Some(session) = self.session.take() else {
            return Err(RecordingError::BadSample {
                index: 0,
                reason: "no recording in progress".into(),
            });
        };
        let csv = session.writer.finish()?;
        self.last_saved = Some(csv.clone());
        Ok(csv)
    }

    /// Takes the recording in progress away without finishing it, with the sidecar that
    /// [`impedance_lfd_core::recording::recover_partial`] needs: what a crash leaves
    /// behind (drop the writer to flush it, or forget it to lose its unflushed tail).
    pub fn abandon(&mut self) -> Option<(RecordingWriter, RecordingSidecar)> {
        self.session.take().map(|s| (s.writer, s.sidecar))
    }

    /// One physics step: writes a sample every `decimation` steps.
    fn step(
        &mut self,
        end_effector: &EndEffectorState,
        intent: &HumanIntent,
        joints: &JointState,
        passivity: &PassivityStatus,
        mode: &str,
    ) {
        let Some(session) = self.session.as_mut() else {
            return;
        };
        let dt = 1.0 / PHYSICS_HZ;
        let velocity = end_effector.velocity;
        let acceleration = session
            .previous_velocity
            .map_or(Vec3::ZERO, |v| (velocity - v) / dt as f32);
        session.previous_velocity = Some(velocity);
        let step = session.steps;
        session.steps += 1;
        if step % session.decimation != 0 {
            return;
        }
        let sample = RecordingSample {
            t_s: step as f64 * dt,
            x: base_from_world(end_effector.position),
            xd: base_vector_from_world(velocity),
            xdd: base_vector_from_world(acceleration),
            f_e: base_vector_from_world(end_effector.f_e),
            f_teacher: base_vector_from_world(intent.teacher_force),
            f_c: base_vector_from_world(end_effector.f_c),
            x_r: base_from_world(end_effector.reference.unwrap_or(end_effector.position)),
            k: stiffness_eigenvalues(&end_effector.stiffness),
            tank_j: passivity.0.tank.map(|t| t.level_j),
            injected_j: passivity.0.injected_j(),
            q: joints.q.clone(),
            qd: joints.qd.clone(),
            tau: joints.tau.clone(),
            mode: mode.to_owned(),
        };
        if let Err(e) = session.writer.push(&sample) {
            // A bad sample (a NaN from the simulation, a joint count that changed) ends
            // the recording, keeping everything before it.
            let name = session.name.clone();
            self.last_error = Some(format!("recording {name} stopped: {e}"));
            if let Err(e) = self.stop() {
                self.last_error = Some(format!("recording {name}: {e}"));
            }
        }
    }
}

/// The eigenvalues of a symmetric stiffness (row-major), largest first, N/m.
pub fn stiffness_eigenvalues(stiffness: &[[f64; 3]; 3]) -> [f64; 3] {
    let k = nalgebra::Matrix3::from_fn(|r, c| stiffness[r][c]);
    let mut eig: [f64; 3] = k.symmetric_eigenvalues().into();
    eig.sort_by(|a, b| b.total_cmp(a));
    eig
}

/// Turns every `NAME.csv.part` left in `dir` by a killed recording into a complete
/// recording, with a sidecar rebuilt from what the file holds: the joint count from its
/// header, the rate from its first two samples, the mode from its last sample; source
/// `recovered` and the given scene. Returns the recovered CSVs; a file that cannot be
/// recovered is reported by name and left in place.
pub fn recover_stale_recordings(
    dir: &Path,
    scene: &impedance_lfd_core::recording::TaskScene,
) -> (Vec<PathBuf>, Vec<String>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return (Vec::new(), Vec::new());
    };
    let mut parts: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.to_string_lossy().ends_with(".csv.part"))
        .collect();
    parts.sort();
    let (mut recovered, mut failed) = (Vec::new(), Vec::new());
    for part in parts {
        match recover_one(&part, scene) {
            Ok(csv) => recovered.push(csv),
            Err(e) => failed.push(e.to_string()),
        }
    }
    (recovered, failed)
}

fn recover_one(
    part: &Path,
    scene: &impedance_lfd_core::recording::TaskScene,
) -> Result<PathBuf, RecordingError> {
    use std::io::BufRead as _;
    let file = std::fs::File::open(part).map_err(|source| RecordingError::Io {
        path: part.to_owned(),
        source,
    })?;
    let mut header = String::new();
    std::io::BufReader::new(file)
        .read_line(&mut header)
        .map_err(|source| RecordingError::Io {
            path: part.to_owned(),
            source,
        })?;
    let joints = header
        .trim_end()
        .split(',')
        .filter(|c| {
            c.strip_prefix("tau")
                .is_some_and(|n| n.parse::<usize>().is_ok())
        })
        .count();
    let samples = impedance_lfd_core::recording::read_samples(part, joints, true)?;
    let rate_hz = match samples.as_slice() {
        [a, b, ..] if b.t_s > a.t_s => 1.0 / (b.t_s - a.t_s),
        _ => DEFAULT_RATE_HZ,
    };
    let file_name = part.file_name().map(|n| n.to_string_lossy().into_owned());
    let name = file_name
        .as_deref()
        .and_then(|n| n.strip_suffix(".csv.part"))
        .unwrap_or("recovered")
        .to_owned();
    let sidecar = RecordingSidecar {
        format_version: RECORDING_FORMAT_VERSION,
        name,
        rate_hz,
        joints,
        mode: samples.last().map_or_else(String::new, |s| s.mode.clone()),
        source: "recovered".into(),
        samples: samples.len(),
        duration_s: 0.0,
        scene: scene.clone(),
        columns: columns(joints),
    };
    impedance_lfd_core::recording::recover_partial(part, sidecar)
}

/// At start-up, recordings a crash left behind become complete recordings.
fn recover_at_startup(mut recorder: ResMut<Recorder>, layout: Res<SceneLayout>) {
    let (recovered, failed) = recover_stale_recordings(&recorder.dir, &layout.scene);
    for csv in &recovered {
        info!("recovered the interrupted recording {}", csv.display());
    }
    if let Some(csv) = recovered.last() {
        recorder.last_saved = Some(csv.clone());
    }
    if !failed.is_empty() {
        let message = format!("cannot recover: {}", failed.join("; "));
        warn!("{message}");
        recorder.last_error = Some(message);
    }
}

pub(super) fn plugin(app: &mut App) {
    app.init_resource::<Recorder>()
        .add_systems(PostStartup, recover_at_startup)
        .configure_sets(
            FixedUpdate,
            RecordingSystems::Sample.in_set(SimSystems::Record),
        )
        .add_systems(
            FixedUpdate,
            (accumulate_effort, sample_recording)
                .chain()
                .in_set(RecordingSystems::Sample),
        )
        .add_systems(Update, recording_key.in_set(FrameSystems::Input));
}

fn accumulate_effort(
    time: Res<Time>,
    end_effector: Res<EndEffectorState>,
    mut effort: ResMut<HumanEffort>,
) {
    effort.accumulate(end_effector.f_e, time.delta_secs_f64());
}

fn sample_recording(
    end_effector: Res<EndEffectorState>,
    intent: Res<HumanIntent>,
    joints: Res<JointState>,
    passivity: Res<PassivityStatus>,
    mode: Res<ControlMode>,
    mut recorder: ResMut<Recorder>,
) {
    if recorder.is_recording() {
        recorder.step(&end_effector, &intent, &joints, &passivity, mode.0.name());
    }
}

/// R toggles recording.
fn recording_key(
    keys: Res<ButtonInput<KeyCode>>,
    capture: Res<UiCapture>,
    mut recorder: ResMut<Recorder>,
    intent: Res<HumanIntent>,
    joints: Res<JointState>,
    mode: Res<ControlMode>,
    layout: Res<SceneLayout>,
) {
    if capture.keyboard {
        return;
    }
    if keys.just_pressed(KeyCode::KeyR) {
        toggle_recording(&mut recorder, &intent, &joints, &mode, &layout);
    }
}

/// Starts a recording under the next free name, or stops the one in progress.
pub fn toggle_recording(
    recorder: &mut Recorder,
    intent: &HumanIntent,
    joints: &JointState,
    mode: &ControlMode,
    layout: &SceneLayout,
) {
    if recorder.is_recording() {
        if let Err(e) = recorder.stop() {
            recorder.last_error = Some(e.to_string());
        }
        return;
    }
    let name = recorder.next_free_name();
    let source = match intent.source {
        ForceSource::None => "manual",
        other => other.name(),
    };
    if let Err(e) = recorder.start(&name, joints.q.len(), mode.0.name(), source, &layout.scene) {
        recorder.last_error = Some(e.to_string());
    }
}
