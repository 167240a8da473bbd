//! Demonstration recordings: a CSV file of samples plus a JSON sidecar (format described
//! in `demos/README.md`).
//!
//! Writes are crash-safe: samples go to `NAME.csv.part` (created exclusively, beside the
//! provisional sidecar `NAME.json.part` with the scene at the start), flushed to the
//! operating system at least every 100 ms of wall time; [`RecordingWriter::finish`] syncs
//! the file, writes the sidecar atomically and only then gives the CSV its name, never
//! replacing an existing recording. A recording killed mid-way keeps every sample up to
//! its last flush in the `.part` file, which [`recover_partial`] turns into a normal
//! recording with the killed run's own scene.

use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

/// Version of the recording format written by this build (2 adds the controller's `f_c`,
/// its reference `x_r` and the stiffness eigenvalues `k1..k3`; 3 the energy tank's level
/// `tank_j` and the variable stiffness's injected energy `injected_j`); versions 1 and 2
/// still load.
pub const RECORDING_FORMAT_VERSION: u32 = 3;
/// The columns of format 3 that may be empty: the controller has no tank, or no variable
/// stiffness.
const OPTIONAL_COLUMNS: [&str; 2] = ["tank_j", "injected_j"];
/// Longest wall time between two flushes of a recording in progress.
pub const FLUSH_INTERVAL: Duration = Duration::from_millis(100);

/// An error while writing or reading a recording, naming the file (and line and field).
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: line {line}: {reason}")]
    Parse {
        path: PathBuf,
        line: usize,
        reason: String,
    },
    #[error("{path}: line {line}, field '{field}': value '{value}' {reason}")]
    BadField {
        path: PathBuf,
        line: usize,
        field: String,
        value: String,
        reason: String,
    },
    #[error("{path}: sidecar: {reason}")]
    Sidecar { path: PathBuf, reason: String },
    #[error("recording sample {index}: {reason}")]
    BadSample { index: usize, reason: String },
}

/// A spherical obstacle with its safety radius (m, in the robot base frame).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneObstacle {
    pub center_m: [f64; 3],
    /// Radius of the physical sphere, m.
    pub radius_m: f64,
    /// Radius of the safety boundary the motion keeps out of, m (>= `radius_m`).
    pub safety_radius_m: f64,
}

/// The task scene saved with each recording: start, goal, obstacles and via points, in
/// the robot base frame (m).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct TaskScene {
    pub start_m: [f64; 3],
    pub goal_m: [f64; 3],
    #[serde(default)]
    pub obstacles: Vec<SceneObstacle>,
    #[serde(default)]
    pub via_points_m: Vec<[f64; 3]>,
}

/// The transport task of the paper's co-manipulation experiment (base frame, m): carry
/// the object 0.6 m across the table in front of the robot, past one obstacle.
pub fn transport_scene() -> TaskScene {
    TaskScene {
        start_m: [0.45, -0.3, 0.2],
        goal_m: [0.45, 0.3, 0.2],
        obstacles: vec![SceneObstacle {
            center_m: [0.47, 0.0, 0.2],
            radius_m: 0.04,
            safety_radius_m: 0.07,
        }],
        via_points_m: Vec::new(),
    }
}

/// The JSON sidecar of a recording (`NAME.json` next to `NAME.csv`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecordingSidecar {
    pub format_version: u32,
    pub name: String,
    /// Nominal sampling rate, Hz.
    pub rate_hz: f64,
    /// Number of robot joints (columns `q*`, `qd*`, `tau*`).
    pub joints: usize,
    /// Controller mode while recording (`zero-gravity`, `fixed`, `learned`, ...).
    pub mode: String,
    /// Where the human force came from (`mouse`, `keyboard`, `script`, `replay`).
    pub source: String,
    pub samples: usize,
    pub duration_s: f64,
    pub scene: TaskScene,
    /// The CSV header, for readers that do not know this format version.
    pub columns: Vec<String>,
}

/// One recorded sample. Cartesian quantities are the end effector's in the robot base
/// frame (m, m/s, m/s^2, N); joint quantities in rad, rad/s, N m.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RecordingSample {
    pub t_s: f64,
    pub x: [f64; 3],
    pub xd: [f64; 3],
    pub xdd: [f64; 3],
    /// Interaction force on the carried object, read by the wrist sensor, N.
    pub f_e: [f64; 3],
    /// Teacher's guiding force on the end effector, N.
    pub f_teacher: [f64; 3],
    /// The controller's Cartesian force `f_c` of eq. (2), N (zero for zero-gravity; format
    /// 2, zero when read from version 1).
    pub f_c: [f64; 3],
    /// The controller's reference `x_r`, m (`x` itself for a controller without one;
    /// format 2, `x` when read from version 1).
    pub x_r: [f64; 3],
    /// The commanded stiffness's eigenvalues, largest first, N/m (format 2; zero when read
    /// from version 1 or for zero-gravity).
    pub k: [f64; 3],
    /// The energy tank's level, J (format 3; `None` without a tank, as in older formats).
    pub tank_j: Option<f64>,
    /// The energy the variable stiffness injected so far, J (format 3; `None` for a
    /// controller without a variable stiffness).
    pub injected_j: Option<f64>,
    pub q: Vec<f64>,
    pub qd: Vec<f64>,
    pub tau: Vec<f64>,
    pub mode: String,
}

/// The CSV column names this build writes for a robot with `joints` joints.
pub fn columns(joints: usize) -> Vec<String> {
    columns_of_version(RECORDING_FORMAT_VERSION, joints)
}

/// The CSV column names of format `version` (1 to 3).
fn columns_of_version(version: u32, joints: usize) -> Vec<String> {
    let mut cols = vec!["t_s".to_owned()];
    let groups: &[&str] = if version >= 2 {
        &["x", "xd", "xdd", "f_e", "f_teacher", "f_c", "x_r"]
    } else {
        &["x", "xd", "xdd", "f_e", "f_teacher"]
    };
    for group in groups {
        for axis in ["x", "y", "z"] {
            cols.push(format!("{group}_{axis}"));
        }
    }
    if version >= 2 {
        cols.extend(["k1", "k2", "k3"].map(String::from));
    }
    if version >= 3 {
        cols.extend(OPTIONAL_COLUMNS.map(String::from));
    }
    for group in ["q", "qd", "tau"] {
        for j in 0..joints {
            cols.push(format!("{group}{j}"));
        }
    }
    cols.push("mode".to_owned());
    cols
}

/// A complete recording in memory.
#[derive(Debug, Clone, PartialEq)]
pub struct Recording {
    pub sidecar: RecordingSidecar,
    pub samples: Vec<RecordingSample>,
}

/// The CSV and sidecar paths of recording `name` in `dir`.
pub fn recording_paths(dir: &Path, name: &str) -> (PathBuf, PathBuf) {
    (
        dir.join(format!("{name}.csv")),
        dir.join(format!("{name}.json")),
    )
}

fn partial_path(csv: &Path) -> PathBuf {
    let mut s = csv.as_os_str().to_owned();
    s.push(".part");
    PathBuf::from(s)
}

/// Writes a recording sample by sample, crash-safely (see the module docs).
pub struct RecordingWriter {
    dir: PathBuf,
    name: String,
    part: PathBuf,
    file: BufWriter<File>,
    joints: usize,
    rate_hz: f64,
    mode: String,
    source: String,
    scene: TaskScene,
    samples: usize,
    last_t: f64,
    last_flush: Instant,
    line: String,
}

impl RecordingWriter {
    /// Starts recording `name` into `dir` (created if needed).
    pub fn create(
        dir: &Path,
        name: &str,
        joints: usize,
        rate_hz: f64,
        mode: &str,
        source: &str,
        scene: TaskScene,
    ) -> Result<Self, RecordingError> {
        let io = |path: &Path| {
            let path = path.to_owned();
            move |source| RecordingError::Io { path, source }
        };
        check_new_recording(dir, name, joints)?;
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let (csv, _) = recording_paths(dir, name);
        let part = partial_path(&csv);
        let file = crate::fsutil::create_new(&part).map_err(|source| {
            if source.kind() == std::io::ErrorKind::AlreadyExists {
                RecordingError::Sidecar {
                    path: part.clone(),
                    reason: "exists: a recording in progress or a killed one (recover it or remove it first)".into(),
                }
            } else {
                io(&part)(source)
            }
        })?;
        let mut file = BufWriter::new(file);
        writeln!(file, "{}", columns(joints).join(",")).map_err(io(&part))?;
        file.flush().map_err(io(&part))?;
        let provisional = RecordingSidecar::at_start(name, joints, rate_hz, mode, source, &scene);
        write_sidecar(&partial_sidecar_path(&part), &provisional)?;
        Ok(Self {
            dir: dir.to_owned(),
            name: name.to_owned(),
            part,
            file,
            joints,
            rate_hz,
            mode: mode.to_owned(),
            source: source.to_owned(),
            scene,
            samples: 0,
            last_t: f64::NEG_INFINITY,
            last_flush: Instant::now(),
            line: String::with_capacity(512),
        })
    }

    /// The path of the file being written (`NAME.csv.part`).
    pub fn partial_path(&self) -> &Path {
        &self.part
    }

    /// Samples written so far.
    pub fn samples(&self) -> usize {
        self.samples
    }

    /// Appends one sample; flushes if the last flush is 100 ms old or more. A sample with
    /// non-finite values, the wrong joint count or a time that does not increase is
    /// refused (and nothing is written).
    pub fn push(&mut self, sample: &RecordingSample) -> Result<(), RecordingError> {
        let bad = |reason: String| RecordingError::BadSample {
            index: self.samples,
            reason,
        };
        if sample.q.len() != self.joints
            || sample.qd.len() != self.joints
            || sample.tau.len() != self.joints
        {
            return Err(bad(format!(
                "expected {} joints, got q {}, qd {}, tau {}",
                self.joints,
                sample.q.len(),
                sample.qd.len(),
                sample.tau.len()
            )));
        }
        let names = columns(self.joints);
        let numbers = names
            .iter()
            .filter(|n| !OPTIONAL_COLUMNS.contains(&n.as_str()));
        let optional = OPTIONAL_COLUMNS
            .iter()
            .zip([sample.tank_j, sample.injected_j])
            .filter_map(|(n, v)| v.map(|v| (*n, v)));
        if let Some((name, v)) = numbers
            .map(String::as_str)
            .zip(sample_values(sample))
            .chain(optional)
            .find(|(_, v)| !v.is_finite())
        {
            return Err(bad(format!("column '{name}' is {v}")));
        }
        if sample.t_s <= self.last_t {
            return Err(bad(format!(
                "time {} s does not increase (previous {} s)",
                sample.t_s, self.last_t
            )));
        }
        if sample.mode.contains([',', '\n', '"']) {
            return Err(bad(format!("mode '{}' contains a separator", sample.mode)));
        }
        self.line.clear();
        format_sample_line(sample, &mut self.line);
        let part = self.part.clone();
        self.file
            .write_all(self.line.as_bytes())
            .map_err(|source| RecordingError::Io { path: part, source })?;
        self.samples += 1;
        self.last_t = sample.t_s;
        if self.last_flush.elapsed() >= FLUSH_INTERVAL {
            self.flush()?;
        }
        Ok(())
    }

    /// Hands everything written so far to the operating system.
    pub fn flush(&mut self) -> Result<(), RecordingError> {
        self.file.flush().map_err(|source| RecordingError::Io {
            path: self.part.clone(),
            source,
        })?;
        self.last_flush = Instant::now();
        Ok(())
    }

    /// Finalises the recording: syncs the samples, writes the sidecar atomically, then
    /// renames `NAME.csv.part` to `NAME.csv` (in that order, see below). Returns the CSV
    /// path.
    pub fn finish(mut self) -> Result<PathBuf, RecordingError> {
        self.flush()?;
        let part = self.part.clone();
        self.file
            .get_ref()
            .sync_all()
            .map_err(|source| RecordingError::Io {
                path: part.clone(),
                source,
            })?;
        let (csv, json) = recording_paths(&self.dir, &self.name);
        let sidecar = RecordingSidecar {
            format_version: RECORDING_FORMAT_VERSION,
            name: self.name.clone(),
            rate_hz: self.rate_hz,
            joints: self.joints,
            mode: self.mode.clone(),
            source: self.source.clone(),
            samples: self.samples,
            duration_s: if self.samples > 0 { self.last_t } else { 0.0 },
            scene: self.scene.clone(),
            columns: columns(self.joints),
        };
        // The sidecar first: a crash before the CSV has its name leaves a recoverable
        // `.part` and a sidecar no reader looks at, never a CSV without its sidecar.
        let text = serde_json::to_string_pretty(&sidecar).map_err(|e| RecordingError::Sidecar {
            path: json.clone(),
            reason: e.to_string(),
        })?;
        crate::fsutil::write_atomic_new(&json, text.as_bytes()).map_err(|source| {
            RecordingError::Io {
                path: json.clone(),
                source,
            }
        })?;
        crate::fsutil::rename_new(&part, &csv).map_err(|source| RecordingError::Io {
            path: csv.clone(),
            source,
        })?;
        let _ = std::fs::remove_file(partial_sidecar_path(&part));
        Ok(csv)
    }
}

/// Refuses a recording whose name would leave its directory, whose joint count is out of
/// range, or whose `NAME.csv` or `NAME.json` already exists.
fn check_new_recording(dir: &Path, name: &str, joints: usize) -> Result<(), RecordingError> {
    let (csv, json) = recording_paths(dir, name);
    let bad = |reason: String| RecordingError::Sidecar {
        path: csv.clone(),
        reason,
    };
    crate::limits::check_file_name("name", name).map_err(|e| bad(e.to_string()))?;
    if joints == 0 || joints > crate::limits::MAX_JOINTS {
        return Err(bad(format!(
            "{joints} joints, expected 1 to {}",
            crate::limits::MAX_JOINTS
        )));
    }
    for path in [&csv, &json] {
        if path.symlink_metadata().is_ok() {
            return Err(RecordingError::Sidecar {
                path: path.clone(),
                reason: "exists; a recording is never replaced (remove it first)".into(),
            });
        }
    }
    Ok(())
}

/// The provisional sidecar written when a recording starts (`NAME.json.part` beside
/// `NAME.csv.part`): what recovery of a killed run uses for its scene, mode and source.
pub fn partial_sidecar_path(part: &Path) -> PathBuf {
    let text = part.to_string_lossy();
    match text.strip_suffix(".csv.part") {
        Some(stem) => PathBuf::from(format!("{stem}.json.part")),
        None => PathBuf::from(format!("{text}.json")),
    }
}

impl RecordingSidecar {
    /// The sidecar of a recording that starts now (no samples yet).
    pub fn at_start(
        name: &str,
        joints: usize,
        rate_hz: f64,
        mode: &str,
        source: &str,
        scene: &TaskScene,
    ) -> Self {
        Self {
            format_version: RECORDING_FORMAT_VERSION,
            name: name.to_owned(),
            rate_hz,
            joints,
            mode: mode.to_owned(),
            source: source.to_owned(),
            samples: 0,
            duration_s: 0.0,
            scene: scene.clone(),
            columns: columns(joints),
        }
    }
}

/// The sample's values in column order, the optional columns left out.
fn sample_values(s: &RecordingSample) -> impl Iterator<Item = f64> + Clone + '_ {
    cartesian_values(s).chain(joint_values(s))
}

/// The values up to `k3`.
fn cartesian_values(s: &RecordingSample) -> impl Iterator<Item = f64> + Clone + '_ {
    std::iter::once(s.t_s)
        .chain(s.x)
        .chain(s.xd)
        .chain(s.xdd)
        .chain(s.f_e)
        .chain(s.f_teacher)
        .chain(s.f_c)
        .chain(s.x_r)
        .chain(s.k)
}

/// The joint values (`q*`, `qd*`, `tau*`).
fn joint_values(s: &RecordingSample) -> impl Iterator<Item = f64> + Clone + '_ {
    s.q.iter()
        .copied()
        .chain(s.qd.iter().copied())
        .chain(s.tau.iter().copied())
}

fn write_sidecar(path: &Path, sidecar: &RecordingSidecar) -> Result<(), RecordingError> {
    let text = serde_json::to_string_pretty(sidecar).map_err(|e| RecordingError::Sidecar {
        path: path.to_owned(),
        reason: e.to_string(),
    })?;
    crate::fsutil::write_atomic(path, text.as_bytes()).map_err(|source| RecordingError::Io {
        path: path.to_owned(),
        source,
    })
}

/// Reads the sidecar at `path`, checking its format version.
pub fn read_sidecar(path: &Path) -> Result<RecordingSidecar, RecordingError> {
    let text = std::fs::read_to_string(path).map_err(|source| RecordingError::Io {
        path: path.to_owned(),
        source,
    })?;
    let sidecar: RecordingSidecar =
        serde_json::from_str(&text).map_err(|e| RecordingError::Sidecar {
            path: path.to_owned(),
            reason: format!("line {}, column {}: {e}", e.line(), e.column()),
        })?;
    if !(1..=RECORDING_FORMAT_VERSION).contains(&sidecar.format_version) {
        return Err(RecordingError::Sidecar {
            path: path.to_owned(),
            reason: format!(
                "format version {} is not one this build reads (1 to {})",
                sidecar.format_version, RECORDING_FORMAT_VERSION
            ),
        });
    }
    crate::limits::check_sidecar(&sidecar).map_err(|e| RecordingError::Sidecar {
        path: path.to_owned(),
        reason: e.to_string(),
    })?;
    Ok(sidecar)
}

/// Reads the samples of a recording CSV with `joints` joints. With `allow_partial_tail`
/// (a `.part` file of a killed recording) a last line without its newline is dropped.
pub fn read_samples(
    path: &Path,
    joints: usize,
    allow_partial_tail: bool,
) -> Result<Vec<RecordingSample>, RecordingError> {
    let file = File::open(path).map_err(|source| RecordingError::Io {
        path: path.to_owned(),
        source,
    })?;
    let mut reader = BufReader::new(file);
    // The header tells the version: this build's columns, or an older version's.
    let mut expected = columns(joints);
    let mut version = RECORDING_FORMAT_VERSION;
    let mut samples = Vec::new();
    let mut raw = String::new();
    let mut line_no = 0;
    loop {
        raw.clear();
        let n = reader
            .read_line(&mut raw)
            .map_err(|source| RecordingError::Io {
                path: path.to_owned(),
                source,
            })?;
        if n == 0 {
            break;
        }
        line_no += 1;
        if !raw.ends_with('\n') && allow_partial_tail {
            break;
        }
        let line = raw.trim_end_matches(['\n', '\r']);
        if line_no == 1 {
            let header: Vec<&str> = line.split(',').collect();
            if let Some(older) =
                (1..RECORDING_FORMAT_VERSION).find(|&v| header == columns_of_version(v, joints))
            {
                expected = columns_of_version(older, joints);
                version = older;
            } else if header != expected {
                return Err(RecordingError::Parse {
                    path: path.to_owned(),
                    line: 1,
                    reason: format!(
                        "header does not match a {joints}-joint recording: expected {}",
                        expected.join(",")
                    ),
                });
            }
            continue;
        }
        if line.is_empty() {
            continue;
        }
        samples.push(parse_sample(
            path, line_no, line, &expected, joints, version,
        )?);
        if let [.., a, b] = samples.as_slice()
            && b.t_s <= a.t_s
        {
            return Err(RecordingError::BadField {
                path: path.to_owned(),
                line: line_no,
                field: "t_s".into(),
                value: b.t_s.to_string(),
                reason: format!("does not increase (previous {})", a.t_s),
            });
        }
    }
    if line_no == 0 {
        return Err(RecordingError::Parse {
            path: path.to_owned(),
            line: 1,
            reason: "the file is empty (no header)".into(),
        });
    }
    Ok(samples)
}

fn parse_sample(
    path: &Path,
    line_no: usize,
    line: &str,
    columns: &[String],
    joints: usize,
    version: u32,
) -> Result<RecordingSample, RecordingError> {
    let fields: Vec<&str> = line.split(',').collect();
    if fields.len() != columns.len() {
        return Err(RecordingError::Parse {
            path: path.to_owned(),
            line: line_no,
            reason: format!("{} fields, expected {}", fields.len(), columns.len()),
        });
    }
    let mut values = Vec::with_capacity(fields.len() - 1);
    for (field, name) in fields[..fields.len() - 1].iter().zip(columns) {
        let bad = |reason: &str| RecordingError::BadField {
            path: path.to_owned(),
            line: line_no,
            field: name.clone(),
            value: (*field).to_owned(),
            reason: reason.to_owned(),
        };
        if field.trim().is_empty() && OPTIONAL_COLUMNS.contains(&name.as_str()) {
            // Empty: none (NaN stands for it until the sample is built).
            values.push(f64::NAN);
            continue;
        }
        let v: f64 = field.trim().parse().map_err(|_| bad("is not a number"))?;
        if !v.is_finite() {
            return Err(bad("is not finite"));
        }
        let limit = column_limit(name);
        if v.abs() > limit {
            return Err(bad(&format!("is outside the practical range +/-{limit:e}")));
        }
        values.push(v);
    }
    let v3 = |i: usize| [values[i], values[i + 1], values[i + 2]];
    let (f_c, x_r, k, mut first_joint) = if version >= 2 {
        (v3(16), v3(19), v3(22), 25)
    } else {
        ([0.0; 3], v3(1), [0.0; 3], 16)
    };
    let (mut tank_j, mut injected_j) = (None, None);
    if version >= 3 {
        let some = |v: f64| (!v.is_nan()).then_some(v);
        (tank_j, injected_j) = (some(values[25]), some(values[26]));
        first_joint = 27;
    }
    let joint = |group: usize| {
        values[first_joint + group * joints..first_joint + (group + 1) * joints].to_vec()
    };
    Ok(RecordingSample {
        t_s: values[0],
        x: v3(1),
        xd: v3(4),
        xdd: v3(7),
        f_e: v3(10),
        f_teacher: v3(13),
        f_c,
        x_r,
        k,
        tank_j,
        injected_j,
        q: joint(0),
        qd: joint(1),
        tau: joint(2),
        mode: fields[fields.len() - 1].to_owned(),
    })
}

/// Loads the recording whose CSV is at `csv` (its sidecar is the `.json` beside it).
pub fn load_recording(csv: &Path) -> Result<Recording, RecordingError> {
    let sidecar_path = csv.with_extension("json");
    let sidecar = read_sidecar(&sidecar_path)?;
    let samples = read_samples(csv, sidecar.joints, false)?;
    if samples.len() != sidecar.samples {
        return Err(RecordingError::Sidecar {
            path: sidecar_path,
            reason: format!(
                "says {} samples, but {} holds {}",
                sidecar.samples,
                csv.display(),
                samples.len()
            ),
        });
    }
    Ok(Recording { sidecar, samples })
}

/// Loads every recording (`*.csv` with a sidecar) in `dir`, sorted by name.
pub fn load_recordings(dir: &Path) -> Result<Vec<Recording>, RecordingError> {
    let entries = std::fs::read_dir(dir).map_err(|source| RecordingError::Io {
        path: dir.to_owned(),
        source,
    })?;
    let mut paths: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "csv"))
        .collect();
    paths.sort();
    paths.iter().map(|p| load_recording(p)).collect()
}

/// Turns the `.part` file of a killed recording into a complete recording, keeping every
/// whole line that reached the file. `sidecar` describes the recording (its sample count
/// and duration are recomputed from the samples); the scene, mode and rate of the
/// provisional `NAME.json.part` written at the start take precedence, so the recording
/// keeps the scene it was made in. Returns the recovered CSV path.
pub fn recover_partial(
    part: &Path,
    mut sidecar: RecordingSidecar,
) -> Result<PathBuf, RecordingError> {
    // The killed run's own scene, mode and rate, written when it started (the source
    // stays the caller's: `recovered` marks a rebuilt recording).
    let provisional = partial_sidecar_path(part);
    if let Ok(started) = read_sidecar(&provisional)
        && started.joints == sidecar.joints
    {
        sidecar.scene = started.scene;
        sidecar.mode = started.mode;
        sidecar.rate_hz = started.rate_hz;
    }
    crate::limits::check_sidecar(&sidecar).map_err(|e| RecordingError::Sidecar {
        path: part.to_owned(),
        reason: e.to_string(),
    })?;
    let samples = read_samples(part, sidecar.joints, true)?;
    let dir = part.parent().unwrap_or(Path::new("."));
    let (csv, json) = recording_paths(dir, &sidecar.name);
    let mut text = columns(sidecar.joints).join(",");
    text.push('\n');
    for sample in &samples {
        format_sample_line(sample, &mut text);
    }
    sidecar.format_version = RECORDING_FORMAT_VERSION;
    sidecar.samples = samples.len();
    sidecar.duration_s = samples.last().map_or(0.0, |s| s.t_s);
    sidecar.columns = columns(sidecar.joints);
    // The sidecar before the CSV, as in `finish`.
    write_sidecar(&json, &sidecar)?;
    crate::fsutil::write_atomic(&csv, text.as_bytes()).map_err(|source| RecordingError::Io {
        path: csv.clone(),
        source,
    })?;
    std::fs::remove_file(part).map_err(|source| RecordingError::Io {
        path: part.to_owned(),
        source,
    })?;
    let _ = std::fs::remove_file(provisional);
    Ok(csv)
}

/// The largest magnitude a value of column `name` may have in a file: generous bounds
/// far beyond any arm (positions within 100 m, speeds 1 km/s, forces 1 MN), so that a
/// corrupt or hostile file is refused instead of feeding 1e300 into training.
fn column_limit(name: &str) -> f64 {
    let group = name.rsplit_once('_').map_or(name, |(g, _)| g);
    match group {
        "t" => 1e6,
        "x" | "x_r" => 100.0,
        "xd" => 1e3,
        "xdd" => 1e6,
        "f_e" | "f_teacher" | "f_c" => 1e6,
        // Energies, J: a run without a tank may inject without bound.
        _ if OPTIONAL_COLUMNS.contains(&name) => 1e12,
        _ if name.starts_with('k') => 1e9,
        _ if name.starts_with("qd") => 1e4,
        _ if name.starts_with("tau") => 1e6,
        _ => 1e4,
    }
}

/// Appends one CSV line (with its newline) for `sample` to `line`.
fn format_sample_line(sample: &RecordingSample, line: &mut String) {
    use std::fmt::Write as _;
    // `{}` prints the shortest representation that reads back exactly.
    for (i, v) in cartesian_values(sample).enumerate() {
        if i > 0 {
            line.push(',');
        }
        let _ = write!(line, "{v}");
    }
    for v in [sample.tank_j, sample.injected_j] {
        line.push(',');
        if let Some(v) = v {
            let _ = write!(line, "{v}");
        }
    }
    for v in joint_values(sample) {
        let _ = write!(line, ",{v}");
    }
    line.push(',');
    line.push_str(&sample.mode);
    line.push('\n');
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fsutil::scratch_dir;

    fn sample(i: usize, joints: usize) -> RecordingSample {
        let t = i as f64 * 0.01;
        RecordingSample {
            t_s: t,
            x: [0.4 + t, -0.1 * t, 0.3 + 1e-17 * i as f64],
            xd: [1.0, -0.1, 0.0],
            xdd: [0.0, 0.0, -1.0 / 3.0],
            f_e: [t.sin(), t.cos(), 0.0],
            f_teacher: [0.0, 2.5, -7.25],
            f_c: [1.5 * t, -0.25, 3.0],
            x_r: [0.41 + t, -0.1 * t, 0.3],
            k: [300.0, 120.5 - t, 0.125],
            tank_j: i.is_multiple_of(2).then_some(0.25 - 1e-3 * t),
            injected_j: i.is_multiple_of(3).then_some(-0.125 * t),
            q: (0..joints).map(|j| j as f64 * 0.1 + t).collect(),
            qd: vec![0.5; joints],
            tau: (0..joints)
                .map(|j| -(j as f64) * std::f64::consts::PI)
                .collect(),
            mode: "zero-gravity".into(),
        }
    }

    fn scene() -> TaskScene {
        TaskScene {
            start_m: [0.5, -0.3, 0.2],
            goal_m: [0.5, 0.3, 0.2],
            obstacles: vec![SceneObstacle {
                center_m: [0.5, 0.0, 0.2],
                radius_m: 0.05,
                safety_radius_m: 0.08,
            }],
            via_points_m: vec![[0.45, 0.1, 0.25]],
        }
    }

    #[test]
    fn a_recording_reads_back_exactly() {
        let dir = scratch_dir("rec-roundtrip").unwrap();
        let mut writer =
            RecordingWriter::create(&dir, "demo_01", 7, 100.0, "zero-gravity", "script", scene())
                .unwrap();
        let written: Vec<_> = (0..250).map(|i| sample(i, 7)).collect();
        for s in &written {
            writer.push(s).unwrap();
        }
        let csv = writer.finish().unwrap();
        assert!(!partial_path(&csv).exists());
        let rec = load_recording(&csv).unwrap();
        assert_eq!(rec.samples, written);
        assert_eq!(rec.sidecar.samples, 250);
        assert_eq!(rec.sidecar.scene, scene());
        assert_eq!(rec.sidecar.duration_s, written[249].t_s);
        assert_eq!(load_recordings(&dir).unwrap().len(), 1);
    }

    #[test]
    fn a_killed_recording_keeps_every_sample_up_to_its_last_flush() {
        let dir = scratch_dir("rec-killed").unwrap();
        let mut writer =
            RecordingWriter::create(&dir, "killed", 7, 100.0, "fixed", "mouse", scene()).unwrap();
        for i in 0..120 {
            writer.push(&sample(i, 7)).unwrap();
        }
        writer.flush().unwrap();
        for i in 120..130 {
            writer.push(&sample(i, 7)).unwrap();
        }
        let part = writer.partial_path().to_owned();
        // A kill: the process dies without finishing or dropping the writer.
        std::mem::forget(writer);
        // Simulate a half-written last line as well.
        {
            let mut f = std::fs::OpenOptions::new()
                .append(true)
                .open(&part)
                .unwrap();
            f.write_all(b"1.3,0.4,0.").unwrap();
        }
        let sidecar = RecordingSidecar {
            format_version: RECORDING_FORMAT_VERSION,
            name: "killed".into(),
            rate_hz: 100.0,
            joints: 7,
            mode: "fixed".into(),
            source: "mouse".into(),
            samples: 0,
            duration_s: 0.0,
            scene: scene(),
            columns: vec![],
        };
        let csv = recover_partial(&part, sidecar).unwrap();
        let rec = load_recording(&csv).unwrap();
        assert!(rec.samples.len() >= 120, "kept {}", rec.samples.len());
        for (i, s) in rec.samples.iter().enumerate() {
            assert_eq!(*s, sample(i, 7));
        }
        assert!(!part.exists());
    }

    /// A version 1 file (no `f_c`, `x_r`, `k` columns) loads, with `x_r = x` and zeros.
    #[test]
    fn a_version_1_recording_still_loads() {
        let dir = scratch_dir("rec-v1").unwrap();
        let csv = dir.join("old.csv");
        let mut text = columns_of_version(1, 1).join(",");
        text.push_str("\n0,0.4,0.1,0.2,0,0,0,0,0,0,1,2,3,4,5,6,0.5,0,0,zero-gravity\n");
        text.push_str("0.01,0.41,0.1,0.2,1,0,0,0,0,0,1,2,3,4,5,6,0.5,0,0,zero-gravity\n");
        std::fs::write(&csv, text).unwrap();
        let sidecar = RecordingSidecar {
            format_version: 1,
            name: "old".into(),
            rate_hz: 100.0,
            joints: 1,
            mode: "zero-gravity".into(),
            source: "script".into(),
            samples: 2,
            duration_s: 0.01,
            scene: scene(),
            columns: columns_of_version(1, 1),
        };
        write_sidecar(&csv.with_extension("json"), &sidecar).unwrap();
        let rec = load_recording(&csv).unwrap();
        assert_eq!(rec.samples.len(), 2);
        let s = &rec.samples[1];
        assert_eq!(s.x_r, s.x);
        assert_eq!((s.f_c, s.k), ([0.0; 3], [0.0; 3]));
        assert_eq!((s.f_e, s.f_teacher), ([1.0, 2.0, 3.0], [4.0, 5.0, 6.0]));
        assert_eq!(s.q, vec![0.5]);
    }

    /// A value far outside any arm's range (a corrupt or hostile file) is refused by
    /// name, and every column has such a bound.
    #[test]
    fn values_outside_the_practical_range_are_refused() {
        for name in columns(7) {
            if name != "mode" {
                assert!(column_limit(&name) >= 100.0, "{name}");
            }
        }
        let dir = scratch_dir("rec-range").unwrap();
        let mut writer =
            RecordingWriter::create(&dir, "range", 2, 100.0, "fixed", "script", scene()).unwrap();
        writer.push(&sample(0, 2)).unwrap();
        let csv = writer.finish().unwrap();
        let text = std::fs::read_to_string(&csv).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        let mut fields: Vec<String> = lines[1].split(',').map(String::from).collect();
        fields[1] = "1e300".into();
        std::fs::write(&csv, format!("{}\n{}\n", lines[0], fields.join(","))).unwrap();
        let err = load_recording(&csv).unwrap_err().to_string();
        assert!(
            err.contains("line 2, field 'x_x': value '1e300' is outside"),
            "{err}"
        );
    }

    #[test]
    fn bad_samples_are_refused_and_bad_files_name_line_and_field() {
        let dir = scratch_dir("rec-bad").unwrap();
        let mut writer =
            RecordingWriter::create(&dir, "bad", 2, 100.0, "fixed", "script", scene()).unwrap();
        let mut nan = sample(0, 2);
        nan.f_e[1] = f64::NAN;
        let err = writer.push(&nan).unwrap_err().to_string();
        assert!(err.contains("f_e_y"), "{err}");
        writer.push(&sample(1, 2)).unwrap();
        assert!(writer.push(&sample(1, 2)).is_err(), "time must increase");
        assert!(writer.push(&sample(2, 3)).is_err(), "joint count");
        let csv = writer.finish().unwrap();

        let text = std::fs::read_to_string(&csv).unwrap();
        let corrupt = text.replacen("0.5,0.5", "0.5,NaN", 1);
        std::fs::write(&csv, corrupt).unwrap();
        let err = load_recording(&csv).unwrap_err().to_string();
        assert!(
            err.contains("bad.csv: line 2, field 'qd1': value 'NaN' is not finite"),
            "{err}"
        );

        std::fs::write(&csv, text.replacen(",zero-gravity", ",1,zero-gravity", 1)).unwrap();
        let err = load_recording(&csv).unwrap_err().to_string();
        assert!(err.contains("line 2: 35 fields, expected 34"), "{err}");

        // An optional column holds a number or nothing; anything else is named.
        let header_and_first: Vec<&str> = text.lines().take(2).collect();
        let mut fields: Vec<&str> = header_and_first[1].split(',').collect();
        fields[25] = "full";
        let bad_tank = format!("{}\n{}\n", header_and_first[0], fields.join(","));
        std::fs::write(&csv, bad_tank).unwrap();
        let err = load_recording(&csv).unwrap_err().to_string();
        assert!(
            err.contains("line 2, field 'tank_j': value 'full' is not a number"),
            "{err}"
        );

        std::fs::write(&csv, &text).unwrap();
        std::fs::write(csv.with_extension("json"), "{\"format_version\": 1,").unwrap();
        let err = load_recording(&csv).unwrap_err().to_string();
        assert!(err.contains("bad.json: sidecar: line 1"), "{err}");
    }
}
