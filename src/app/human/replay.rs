//! Replay, one of the human's force sources: a recording played back, its teacher force
//! on the teacher channel and its measured `f_e` as the partner's push, interpolated
//! between samples; P starts the last recording (or stops a replay).

use std::path::{Path, PathBuf};

use bevy::prelude::*;
use impedance_lfd_core::recording::{Recording, RecordingError, load_recording};

use super::add_to_channel;
use crate::app::frame::{world_from_base, world_vector_from_base};
use crate::app::recording::Recorder;
use crate::app::state::{ForceSource, HumanChannel, HumanIntent, UiCapture};

/// A recording played back as a human force source: its teacher force on the teacher
/// channel and its measured `f_e` as the partner's push, interpolated linearly between
/// samples.
#[derive(Resource, Default)]
pub struct Replay {
    pub recording: Option<Recording>,
    pub path: Option<PathBuf>,
    pub playing: bool,
    /// Replay time, s.
    pub elapsed_s: f64,
    pub last_error: Option<String>,
}

/// What a recording says at one instant (world frame).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReplayFrame {
    pub position: Vec3,
    pub teacher_force: Vec3,
    pub partner_force: Vec3,
}

fn lerp3(a: [f64; 3], b: [f64; 3], u: f64) -> [f64; 3] {
    [0, 1, 2].map(|i| a[i] + (b[i] - a[i]) * u)
}

/// The recording's state at `t_s`, linearly interpolated; `None` past its end or for an
/// empty recording.
pub fn replay_frame(recording: &Recording, t_s: f64) -> Option<ReplayFrame> {
    let samples = &recording.samples;
    let last = samples.last()?;
    if t_s > last.t_s {
        return None;
    }
    let next = samples.partition_point(|s| s.t_s < t_s);
    let (a, b, u) = if next == 0 {
        (&samples[0], &samples[0], 0.0)
    } else {
        let (a, b) = (&samples[next - 1], &samples[next]);
        (a, b, (t_s - a.t_s) / (b.t_s - a.t_s))
    };
    Some(ReplayFrame {
        position: world_from_base(lerp3(a.x, b.x, u)),
        teacher_force: world_vector_from_base(lerp3(a.f_teacher, b.f_teacher, u)),
        partner_force: world_vector_from_base(lerp3(a.f_e, b.f_e, u)),
    })
}

impl Replay {
    /// Loads the recording at `csv` and starts playing it.
    pub fn play(&mut self, csv: &Path) -> Result<(), RecordingError> {
        let recording = load_recording(csv)?;
        self.recording = Some(recording);
        self.path = Some(csv.to_owned());
        self.playing = true;
        self.elapsed_s = 0.0;
        self.last_error = None;
        Ok(())
    }
}

/// P replays the last recording (or stops a replay).
pub(super) fn replay_key(
    keys: Res<ButtonInput<KeyCode>>,
    capture: Res<UiCapture>,
    recorder: Res<Recorder>,
    mut replay: ResMut<Replay>,
) {
    if !capture.keyboard && keys.just_pressed(KeyCode::KeyP) {
        toggle_replay(&mut replay, &recorder);
    }
}

pub(super) fn replay_force(
    time: Res<Time>,
    mut replay: ResMut<Replay>,
    mut intent: ResMut<HumanIntent>,
) {
    if !replay.playing {
        return;
    }
    let frame = replay
        .recording
        .as_ref()
        .and_then(|r| replay_frame(r, replay.elapsed_s));
    let Some(frame) = frame else {
        replay.playing = false;
        return;
    };
    add_to_channel(
        &mut intent,
        HumanChannel::Teacher,
        frame.teacher_force,
        ForceSource::Replay,
    );
    add_to_channel(
        &mut intent,
        HumanChannel::Partner,
        frame.partner_force,
        ForceSource::Replay,
    );
    replay.elapsed_s += time.delta_secs_f64();
}

/// Replays the last finished recording, or stops the replay in progress.
pub fn toggle_replay(replay: &mut Replay, recorder: &Recorder) {
    if replay.playing {
        replay.playing = false;
        return;
    }
    let newest_in_dir = || {
        std::fs::read_dir(&recorder.dir)
            .ok()?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "csv"))
            .max()
    };
    let Some(path) = recorder
        .last_saved
        .clone()
        .or_else(|| replay.path.clone())
        .or_else(newest_in_dir)
    else {
        replay.last_error = Some(format!("no recording in {}", recorder.dir.display()));
        return;
    };
    if let Err(e) = replay.play(&path) {
        replay.last_error = Some(e.to_string());
    }
}

pub(super) fn draw_replay(mut gizmos: Gizmos, replay: Res<Replay>) {
    if !replay.playing {
        return;
    }
    let Some(recording) = replay.recording.as_ref() else {
        return;
    };
    let ghost = Color::srgba(0.2, 0.2, 0.9, 0.6);
    gizmos.linestrip(
        recording.samples.iter().map(|s| world_from_base(s.x)),
        ghost,
    );
    if let Some(frame) = replay_frame(recording, replay.elapsed_s) {
        gizmos.sphere(frame.position, 0.02, ghost);
    }
}
