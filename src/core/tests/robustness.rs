//! Robustness of every file reader of the core: byte-level mutations of valid `.mat`,
//! URDF, recording (CSV + sidecar, and a killed run's `.part`) and `skill.json` files
//! (a fixed seed, a few thousand cases) must each give `Ok` or a typed error: no panic,
//! and no allocation beyond a cap (a counting allocator watches the peak of each case).
//! Then the hand-made hostile inputs of issue 13 (headers claiming terabytes, deep
//! nesting, inverted bounds, huge counts), each of which once crashed, hung or was
//! silently accepted.

use std::alloc::{GlobalAlloc, Layout, System};
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use impedance_lfd_core::fsutil::{copy_tree, scratch_dir};
use impedance_lfd_core::matfile::test_writer::{encode, raw_array, tagged, zlib};
use impedance_lfd_core::matfile::{MatValue, memory_budget, parse_mat};
use impedance_lfd_core::mutation::{SplitMix64, mutate};
use impedance_lfd_core::recording::{
    RecordingSample, RecordingWriter, load_recording, recover_partial, transport_scene,
};
use impedance_lfd_core::robot::Chain;
use impedance_lfd_core::skill::{PlanRequest, PolicyOptions, Skill};
use nalgebra::Vector3;

/// The system allocator, counting the bytes in use and their peak.
struct Counting;

static IN_USE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            let now = IN_USE.fetch_add(layout.size(), Ordering::Relaxed) + layout.size();
            PEAK.fetch_max(now, Ordering::Relaxed);
        }
        p
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) };
        IN_USE.fetch_sub(layout.size(), Ordering::Relaxed);
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

/// The tests share the allocator's counters, so they run one at a time.
static SERIAL: Mutex<()> = Mutex::new(());

/// Most a case may allocate above what was in use before it, bytes. A reader's own
/// limit for these small inputs is the `.mat` budget's 16 MiB floor; the cap leaves room
/// for the skill's models.
const CASE_CAP: usize = 96 << 20;

/// Runs `case`, failing on a panic or on a peak allocation above [`CASE_CAP`]; returns
/// whether it gave `Ok`.
fn guarded<T, E: std::fmt::Display>(label: &str, case: impl FnOnce() -> Result<T, E>) -> bool {
    guarded_within(label, CASE_CAP, case)
}

/// As [`guarded`] with the cap `cap`, bytes.
fn guarded_within<T, E: std::fmt::Display>(
    label: &str,
    cap: usize,
    case: impl FnOnce() -> Result<T, E>,
) -> bool {
    let before = IN_USE.load(Ordering::Relaxed);
    PEAK.store(before, Ordering::Relaxed);
    let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(case));
    let peak = PEAK.load(Ordering::Relaxed).saturating_sub(before);
    assert!(peak <= cap, "{label}: allocated {peak} bytes at peak");
    match outcome {
        Ok(Ok(_)) => true,
        Ok(Err(e)) => {
            assert!(!e.to_string().is_empty(), "{label}: an empty error");
            false
        }
        Err(_) => panic!("{label}: panicked"),
    }
}

/// Runs `cases` mutations of `valid` through `read`; returns how many were `Ok`.
fn fuzz<T, E: std::fmt::Display>(
    what: &str,
    valid: &[u8],
    seed: u64,
    cases: usize,
    mut read: impl FnMut(&[u8]) -> Result<T, E>,
) -> usize {
    assert!(guarded(&format!("{what}: the valid input"), || read(valid)));
    let mut rng = SplitMix64::new(seed);
    let mut ok = 0;
    for case in 0..cases {
        let bytes = mutate(valid, &mut rng);
        if guarded(&format!("{what} case {case}"), || read(&bytes)) {
            ok += 1;
        }
    }
    ok
}

fn numeric(rows: usize, cols: usize, data: Vec<f64>) -> MatValue {
    MatValue::Numeric {
        dims: vec![rows, cols],
        data,
    }
}

/// A small LASA-like file: a cell of two demo structs.
fn lasa_like_mat() -> Vec<u8> {
    let demo = |shift: f64| {
        let n = 20;
        let pos: Vec<f64> = (0..n)
            .flat_map(|k| [shift - k as f64, 10.0 - 0.5 * k as f64])
            .collect();
        MatValue::Struct {
            dims: vec![1, 1],
            field_names: ["pos", "t", "vel", "acc", "dt"].map(String::from).to_vec(),
            elements: vec![vec![
                numeric(2, n, pos),
                numeric(1, n, (0..n).map(|k| k as f64 * 0.1).collect()),
                numeric(2, n, vec![1.0; 2 * n]),
                numeric(2, n, vec![0.0; 2 * n]),
                numeric(1, 1, vec![0.1]),
            ]],
        }
    };
    encode(&[(
        "demos",
        MatValue::Cell {
            dims: vec![1, 2],
            items: vec![demo(19.0), demo(25.0)],
        },
    )])
}

/// The same file with its variable in one zlib-compressed element (MATLAB 7's default).
fn compressed(mat: &[u8]) -> Vec<u8> {
    let mut out = mat[..128].to_vec();
    let packed = zlib(&mat[128..]);
    out.extend_from_slice(&15u32.to_le_bytes());
    out.extend_from_slice(&(packed.len() as u32).to_le_bytes());
    out.extend_from_slice(&packed);
    out
}

fn write_temp(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, bytes).unwrap();
    path
}

#[test]
fn mutated_mat_files_give_values_or_errors() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch_dir("fuzz-mat").unwrap();
    let plain = lasa_like_mat();
    let ok = fuzz("mat", &plain, 1, 1500, |b| parse_mat(b, Path::new("m.mat")));
    assert!(ok > 0 && ok < 1500, "{ok} of 1500 parsed");
    fuzz("compressed mat", &compressed(&plain), 2, 500, |b| {
        parse_mat(b, Path::new("z.mat"))
    });
    // Through the LASA reader too (layout and value checks).
    fuzz("lasa", &plain, 3, 500, |b| {
        impedance_lfd_core::lasa::load_shape_file(&write_temp(&dir, "Fuzz.mat", b))
    });
}

#[test]
fn mutated_urdf_files_give_chains_or_errors() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let robots = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/robots");
    for (seed, file, cases) in [(4, "test_arm.urdf", 800), (5, "panda.urdf", 200)] {
        let text = std::fs::read(robots.join(file)).unwrap();
        fuzz(file, &text, seed, cases, |b| {
            let text = String::from_utf8_lossy(b);
            Chain::from_urdf_str(&text, file, None, None)
        });
    }
}

fn sample(i: usize) -> RecordingSample {
    let t = i as f64 * 0.01;
    RecordingSample {
        t_s: t,
        x: [0.45, -0.3 + 0.01 * i as f64, 0.2],
        xd: [0.0, 1.0, 0.0],
        xdd: [0.0, 0.0, 0.0],
        f_e: [0.5, 1.5, -0.25],
        f_teacher: [0.0, 2.0, 0.0],
        f_c: [0.25, -1.0, 0.0],
        x_r: [0.45, -0.29 + 0.01 * i as f64, 0.2],
        k: [120.0, 80.0, 40.0],
        tank_j: Some(0.5),
        injected_j: Some(0.01 * i as f64),
        q: vec![0.1; 7],
        qd: vec![0.0; 7],
        tau: vec![1.0; 7],
        mode: "zero-gravity".into(),
    }
}

#[test]
fn mutated_recordings_give_recordings_or_errors() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch_dir("fuzz-rec").unwrap();
    let mut writer = RecordingWriter::create(
        &dir,
        "valid",
        7,
        100.0,
        "zero-gravity",
        "script",
        transport_scene(),
    )
    .unwrap();
    for i in 0..30 {
        writer.push(&sample(i)).unwrap();
    }
    let csv = writer.finish().unwrap();
    let csv_bytes = std::fs::read(&csv).unwrap();
    let json_bytes = std::fs::read(csv.with_extension("json")).unwrap();
    let case_dir = dir.join("case");
    std::fs::create_dir_all(&case_dir).unwrap();
    let load = |csv: &[u8], json: &[u8]| {
        write_temp(&case_dir, "r.json", json);
        load_recording(&write_temp(&case_dir, "r.csv", csv))
    };
    fuzz("recording csv", &csv_bytes, 6, 700, |b| {
        load(b, &json_bytes)
    });
    fuzz("recording sidecar", &json_bytes, 7, 700, |b| {
        load(&csv_bytes, b)
    });
    // A killed run's `.part`, recovered with its provisional sidecar.
    let original = load_recording(&csv).unwrap().sidecar;
    fuzz("partial recording", &csv_bytes, 8, 300, |b| {
        let part = write_temp(&case_dir, "p.csv.part", b);
        let _ = std::fs::remove_file(case_dir.join("p.csv"));
        let _ = std::fs::remove_file(case_dir.join("p.json"));
        let mut sidecar = original.clone();
        sidecar.name = "p".into();
        recover_partial(&part, sidecar)
    });
}

fn shipped_skill() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/skills/transport")
}

#[test]
fn mutated_skill_files_give_skills_or_errors() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch_dir("fuzz-skill").unwrap().join("skill");
    copy_tree(&shipped_skill(), &dir).unwrap();
    let valid = std::fs::read(dir.join("skill.json")).unwrap();
    let mut planned = 0;
    let ok = fuzz("skill.json", &valid, 9, 400, |b| {
        write_temp(&dir, "skill.json", b);
        let skill = std::sync::Arc::new(Skill::load(&dir).map_err(|e| e.to_string())?);
        // What the control loop gets from it must not panic either.
        let x = Vector3::from(skill.meta.scene.start_m);
        let plan = skill
            .plan_points_from(&skill.meta.scene, x, true)
            .map_err(|e| e.to_string())?;
        let mut parts = skill
            .parts(&plan, x, &PolicyOptions::default())
            .map_err(|e| e.to_string())?;
        for v in [0.0, 1e3, -1e3, f64::NAN] {
            let k = parts
                .policy
                .impedance(&x, &x, &Vector3::repeat(v), &Vector3::repeat(v));
            assert!(
                k.stiffness_n_per_m
                    .iter()
                    .all(|k| k.is_finite() || v.is_nan())
            );
        }
        if planned < 10 {
            planned += 1;
            skill
                .plan(&PlanRequest::from_scene(&skill.meta.scene, x, true))
                .map_err(|e| e.to_string())?;
        }
        Ok::<(), String>(())
    });
    assert!(ok > 0, "no mutation of skill.json loaded");
}

/// The hostile `.mat` files of issue 13, built by hand: each must be a typed error, fast
/// and within the allocation cap.
#[test]
fn hostile_mat_headers_are_errors_within_the_budget() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let header = &lasa_like_mat()[..128];
    let element = tagged;
    let array = |class: u32, dims: &[i32], rest: &[u8]| raw_array(class, dims, "v", rest);
    let max = i32::MAX;
    // A struct claiming (2^31-1)^2 elements of one field, in 208 bytes.
    let mut huge_struct = header.to_vec();
    let names = [element(5, &32i32.to_le_bytes()), element(1, &[b'a'; 32])].concat();
    huge_struct.extend(array(2, &[max, max], &names));
    // The same with no fields at all (nothing to read per element).
    let mut fieldless = header.to_vec();
    let no_names = [element(5, &32i32.to_le_bytes()), element(1, &[])].concat();
    fieldless.extend(array(2, &[max, max], &no_names));
    // A cell claiming 2^62 items.
    let mut huge_cell = header.to_vec();
    huge_cell.extend(array(1, &[max, max], &[]));
    // 20 000 nested cells.
    let mut nested = array(6, &[0, 0], &element(9, &[]));
    for _ in 0..20_000 {
        nested = array(1, &[1, 1], &nested);
    }
    let deep = [header, nested.as_slice()].concat();
    // A numeric array claiming 4 GB of doubles.
    let mut huge_numeric = header.to_vec();
    let mut lie = 9u32.to_le_bytes().to_vec();
    lie.extend_from_slice(&u32::MAX.to_le_bytes());
    huge_numeric.extend(array(6, &[max, 2], &lie));
    // A zip bomb: 300 MB of zeros compressed into about 300 kB.
    let zeros_matrix = {
        let mut m = array(6, &[1, 37_500_000], &[]);
        m.extend(9u32.to_le_bytes());
        m.extend(300_000_000u32.to_le_bytes());
        m
    };
    let mut bomb = header.to_vec();
    let mut stream = zeros_matrix.clone();
    stream.resize(zeros_matrix.len() + 300_000_000, 0);
    let packed = zlib(&stream);
    drop(stream);
    assert!(packed.len() < 1 << 20, "the bomb is {} bytes", packed.len());
    bomb.extend(15u32.to_le_bytes());
    bomb.extend((packed.len() as u32).to_le_bytes());
    bomb.extend(&packed);
    for (name, bytes) in [
        ("huge struct", &huge_struct),
        ("fieldless struct", &fieldless),
        ("huge cell", &huge_cell),
        ("20 000 nested cells", &deep),
        ("huge numeric", &huge_numeric),
        ("zip bomb", &bomb),
    ] {
        let started = std::time::Instant::now();
        // The reader's budget for the file's length, plus the test's own margin.
        let cap = memory_budget(bytes.len()) + (1 << 20);
        let parsed = guarded_within(name, cap, || parse_mat(bytes, Path::new("hostile.mat")));
        assert!(!parsed, "{name} parsed");
        let err = parse_mat(bytes, Path::new("hostile.mat"))
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("hostile.mat: "), "{name}: {err}");
        assert!(
            started.elapsed().as_secs() < 10,
            "{name} took {:?}",
            started.elapsed()
        );
    }
}

/// The hostile `skill.json` values of issue 13: each is refused at load, naming the field.
#[test]
fn hostile_skill_values_are_refused_by_field() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch_dir("hostile-skill").unwrap().join("skill");
    copy_tree(&shipped_skill(), &dir).unwrap();
    let valid: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("skill.json")).unwrap()).unwrap();
    let cases: [(&str, serde_json::Value, &str); 10] = [
        (
            "/stiffness_range_n_per_m",
            serde_json::json!([300.0, 10.0]),
            "stiffness_range_n_per_m[1]",
        ),
        (
            "/xd_box",
            serde_json::json!([[1.0, 1.0, 1.0], [-1.0, -1.0, -1.0]]),
            "xd_box[1][0]",
        ),
        (
            "/f_e_box",
            serde_json::json!([[0.0, 0.0, 0.0], [1e300, 1.0, 1.0]]),
            "f_e_box[1][0]",
        ),
        (
            "/x_box",
            serde_json::json!([[0.0, 0.0, 0.0], [5.0, 1.0, 1.0]]),
            "x_box[1][0]",
        ),
        ("/duration_s", serde_json::json!(1e15), "duration_s"),
        ("/lead_m", serde_json::json!(-1.0), "lead_m"),
        (
            "/model_rotation",
            serde_json::json!([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]),
            "model_rotation",
        ),
        ("/force_limit_n", serde_json::json!(0.0), "force_limit_n"),
        (
            "/scene/via_points_m",
            serde_json::json!([[1e4, 0.0, 0.0]]),
            "scene.via_points_m[0]",
        ),
        (
            "/scene/obstacles",
            serde_json::json!([{"center_m": [0.5, 0.0, 0.2], "radius_m": -0.1, "safety_radius_m": 0.1}]),
            "scene.obstacles[0].radius_m",
        ),
    ];
    for (pointer, value, field) in cases {
        let mut meta = valid.clone();
        *meta.pointer_mut(pointer).unwrap() = value;
        std::fs::write(dir.join("skill.json"), meta.to_string()).unwrap();
        let err = Skill::load(&dir).unwrap_err().to_string();
        assert!(
            err.contains("skill.json") && err.contains(field),
            "{pointer}: {err}"
        );
    }
    std::fs::write(dir.join("skill.json"), valid.to_string()).unwrap();
    Skill::load(&dir).unwrap();
}

/// The budget is not in the way of real data: every shipped LASA file loads, well inside
/// its budget (which scales with its length).
#[test]
fn shipped_lasa_files_load_within_their_budget() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/lasa");
    let mut worst: f64 = 0.0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_none_or(|e| e != "mat") {
            continue;
        }
        let len = std::fs::metadata(&path).unwrap().len() as usize;
        let before = IN_USE.load(Ordering::Relaxed);
        PEAK.store(before, Ordering::Relaxed);
        impedance_lfd_core::lasa::load_shape_file(&path).unwrap();
        let peak = PEAK.load(Ordering::Relaxed) - before;
        assert!(
            peak < memory_budget(len) / 2,
            "{}: {peak} bytes",
            path.display()
        );
        worst = worst.max(peak as f64 / len as f64);
    }
    println!("LASA: peak allocation at most {worst:.1} x the file's length");
}

/// A killed recording is recovered with the scene it was recorded in, not the scene of
/// whoever recovers it; a crash after the sidecar and before the CSV's rename leaves
/// nothing a reader trips over; a recording is never written over another one or
/// through a planted symlink.
#[test]
fn recordings_are_published_whole_and_never_replaced() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch_dir("rec-integrity").unwrap();
    let mut killed_scene = transport_scene();
    killed_scene.goal_m = [0.5, 0.25, 0.3];
    let mut writer = RecordingWriter::create(
        &dir,
        "killed",
        7,
        100.0,
        "fixed",
        "mouse",
        killed_scene.clone(),
    )
    .unwrap();
    for i in 0..20 {
        writer.push(&sample(i)).unwrap();
    }
    writer.flush().unwrap();
    let part = writer.partial_path().to_owned();
    std::mem::forget(writer);
    // The recoverer knows only the scene on screen now.
    let mut now = load_recording_sidecar_template();
    now.name = "killed".into();
    now.scene = transport_scene();
    let csv = recover_partial(&part, now).unwrap();
    let recovered = load_recording(&csv).unwrap();
    assert_eq!(recovered.sidecar.scene, killed_scene);
    assert_eq!(recovered.sidecar.mode, "fixed");
    assert_eq!(recovered.samples.len(), 20);
    assert!(!part.exists() && !dir.join("killed.json.part").exists());

    // A second recording of the same name is refused, the first left intact.
    let before = std::fs::read(&csv).unwrap();
    let again = RecordingWriter::create(
        &dir,
        "killed",
        7,
        100.0,
        "fixed",
        "mouse",
        transport_scene(),
    );
    let err = again
        .err()
        .expect("a second recording of the same name")
        .to_string();
    assert!(
        err.contains("killed.csv") && err.contains("exists"),
        "{err}"
    );
    assert_eq!(std::fs::read(&csv).unwrap(), before);

    // Names never leave the directory.
    for name in ["../escape", "/tmp/abs", "a/b", ".."] {
        let err =
            RecordingWriter::create(&dir, name, 7, 100.0, "fixed", "mouse", transport_scene())
                .err()
                .unwrap_or_else(|| panic!("{name} accepted"))
                .to_string();
        assert!(err.contains("not a plain file name"), "{name}: {err}");
    }
    assert!(!dir.parent().unwrap().join("escape.csv.part").exists());

    // A symlink planted at the `.part` name is not followed.
    #[cfg(unix)]
    {
        let victim = dir.join("victim.txt");
        std::fs::write(&victim, "keep").unwrap();
        std::os::unix::fs::symlink(&victim, dir.join("trap.csv.part")).unwrap();
        assert!(
            RecordingWriter::create(&dir, "trap", 7, 100.0, "fixed", "mouse", transport_scene())
                .is_err()
        );
        assert_eq!(std::fs::read_to_string(&victim).unwrap(), "keep");
    }

    // The sidecar is written before the CSV takes its name: a finished recording has
    // both, and a crash between them leaves a `.part` (recoverable) and a sidecar that
    // no reader looks at, so the directory still loads.
    let mut writer =
        RecordingWriter::create(&dir, "late", 7, 100.0, "fixed", "mouse", transport_scene())
            .unwrap();
    writer.push(&sample(0)).unwrap();
    writer.flush().unwrap();
    std::fs::write(
        dir.join("late.json"),
        std::fs::read(csv.with_extension("json")).unwrap(),
    )
    .unwrap();
    std::mem::forget(writer);
    let loaded = impedance_lfd_core::recording::load_recordings(&dir).unwrap();
    assert_eq!(loaded.len(), 1, "only the finished recording is read");
}

/// A sidecar to recover with (its scene, mode and source are what the recoverer knows).
fn load_recording_sidecar_template() -> impedance_lfd_core::recording::RecordingSidecar {
    impedance_lfd_core::recording::RecordingSidecar::at_start(
        "recovered",
        7,
        100.0,
        "zero-gravity",
        "recovered",
        &transport_scene(),
    )
}

/// The skill's energy tank from `skill.json`: a bad one is refused naming the file and the
/// field (a band past the capacity, a floor at the initial level, a capacity that is not
/// a number), a skill without one loads with the fallback tank, and the parts run the
/// tank, or not, as asked.
#[test]
fn a_bad_energy_tank_is_refused_by_field_and_a_missing_one_falls_back() {
    let dir = scratch_dir("robust-tank").unwrap();
    copy_tree(&shipped_skill(), &dir).unwrap();
    let valid: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("skill.json")).unwrap()).unwrap();
    // The load's error as text, `None` if it loaded.
    let with_tank = |tank: serde_json::Value| {
        let mut meta = valid.clone();
        meta["energy_tank"] = tank;
        std::fs::write(dir.join("skill.json"), meta.to_string()).unwrap();
        Skill::load(&dir).err().map(|e| e.to_string())
    };
    let tank = valid["energy_tank"].clone();
    for (field, value) in [
        ("cut_band_j", serde_json::json!(10.0)),
        ("floor_j", tank["initial_j"].clone()),
        ("capacity_j", serde_json::json!("full")),
    ] {
        let mut bad = tank.clone();
        bad[field] = value;
        let err = with_tank(bad).expect("refused");
        assert!(err.contains("skill.json"), "{field}: {err}");
        // A value of the wrong type is serde's (file, line and column); a bad number the
        // tank's check (the field).
        assert!(
            err.contains("energy_tank") || err.contains("line 1, column"),
            "{field}: {err}"
        );
    }
    let mut meta = valid.clone();
    meta.as_object_mut().unwrap().remove("energy_tank");
    std::fs::write(dir.join("skill.json"), meta.to_string()).unwrap();
    let skill = Skill::load(&dir).unwrap();
    assert!(skill.meta.energy_tank.is_none());
    let fallback = skill.tank();
    assert!(
        fallback.check().is_ok() && fallback.capacity_j > 0.0,
        "{fallback:?}"
    );
    let x = Vector3::from(skill.meta.scene.start_m);
    let plan = skill.plan_points_from(&skill.meta.scene, x, false).unwrap();
    for energy_tank in [true, false] {
        let options = PolicyOptions {
            energy_tank,
            ..PolicyOptions::default()
        };
        let parts = skill.parts(&plan, x, &options).unwrap();
        assert_eq!(parts.policy.tank().is_some(), energy_tank);
        assert!(parts.policy.stiffness_floor_n_per_m().is_some());
    }
}
