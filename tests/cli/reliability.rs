//! The adversarial set of issue 13, kept: every input that once panicked, aborted, ran out
//! of memory, hung, was silently accepted or damaged user data, run against the binary
//! under a 60 s timeout. Each must now exit 1 with a message naming the file (or option)
//! and field, or, for output integrity, leave the user's files as they were. Every child's
//! peak resident memory stays under 1 GB.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use impedance_lfd_core::fsutil::{copy_tree, scratch_dir};
use impedance_lfd_core::matfile::MatValue;
use impedance_lfd_core::matfile::test_writer::{encode, raw_array, tagged, zlib};

/// Longest a case may run.
const TIMEOUT: Duration = Duration::from_secs(60);
/// Largest resident memory of any child, bytes.
const MEMORY_CAP: u64 = 1 << 30;

/// Runs the binary with `args` under [`TIMEOUT`], killing it (and failing) on a hang.
fn run_bounded(args: &[&str]) -> Output {
    let mut child = Command::new(env!("CARGO_BIN_EXE_impedance-lfd"))
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("the binary runs");
    let mut stdout = child.stdout.take().unwrap();
    let mut stderr = child.stderr.take().unwrap();
    let out_reader = std::thread::spawn(move || {
        let mut v = Vec::new();
        let _ = stdout.read_to_end(&mut v);
        v
    });
    let err_reader = std::thread::spawn(move || {
        let mut v = Vec::new();
        let _ = stderr.read_to_end(&mut v);
        v
    });
    let started = Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if started.elapsed() > TIMEOUT {
            let _ = child.kill();
            let _ = child.wait();
            panic!("{args:?} hung (killed after {TIMEOUT:?})");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    check_children_memory(args);
    Output {
        status,
        stdout: out_reader.join().unwrap(),
        stderr: err_reader.join().unwrap(),
    }
}

/// The peak resident memory of the largest child so far stays under [`MEMORY_CAP`].
fn check_children_memory(args: &[&str]) {
    #[cfg(unix)]
    {
        let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
        // SAFETY: `usage` is a valid rusage to fill.
        let rc = unsafe { libc::getrusage(libc::RUSAGE_CHILDREN, &mut usage) };
        assert_eq!(rc, 0);
        let peak = usage.ru_maxrss as u64 * 1024;
        assert!(
            peak < MEMORY_CAP,
            "{args:?}: a child reached {peak} bytes resident"
        );
    }
}

/// Runs `args`, which must fail cleanly (exit 1, no panic) with a message containing
/// every one of `needles`; returns the message.
fn refused(args: &[&str], needles: &[&str]) -> String {
    let out = run_bounded(args);
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(
        out.status.code(),
        Some(1),
        "{args:?}: {:?} {stderr}",
        out.status
    );
    assert!(!stderr.contains("panicked"), "{args:?} panicked: {stderr}");
    for needle in needles {
        assert!(
            stderr.contains(needle),
            "{args:?}: no {needle:?} in {stderr}"
        );
    }
    stderr
}

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn write(dir: &Path, name: &str, bytes: impl AsRef<[u8]>) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, bytes).unwrap();
    path
}

/// A change to a JSON document.
type Edit = Box<dyn FnOnce(&mut serde_json::Value)>;

/// The transport scenario as JSON with `edit` applied.
fn scenario(dir: &Path, name: &str, edit: impl FnOnce(&mut serde_json::Value)) -> PathBuf {
    let mut v = serde_json::json!({
        "name": "adversarial",
        "scene": {
            "start_m": [0.45, -0.3, 0.2],
            "goal_m": [0.45, 0.3, 0.2],
            "obstacles": [{"center_m": [0.47, 0.0, 0.2], "radius_m": 0.04, "safety_radius_m": 0.07}],
            "via_points_m": []
        },
        "modes": ["zero-gravity"]
    });
    edit(&mut v);
    write(dir, name, v.to_string())
}

/// `sim --headless --scenario PATH --out OUT`.
fn sim_args<'a>(path: &'a Path, out: &'a Path) -> [&'a str; 6] {
    ["sim", "--headless", "--scenario", s(path), "--out", s(out)]
}

#[test]
fn hostile_scenarios_are_refused_by_field() {
    let dir = scratch_dir("adv-scenario").unwrap();
    let out = dir.join("out");
    let cases: Vec<(&str, Edit, &str)> = vec![
        (
            "via_far.json",
            Box::new(|v| v["scene"]["via_points_m"] = serde_json::json!([[1e30, 0.0, 0.2]])),
            "scene.via_points_m[0]",
        ),
        (
            "via_1e4.json",
            Box::new(|v| v["scene"]["via_points_m"] = serde_json::json!([[1e4, 0.0, 0.2]])),
            "scene.via_points_m[0]",
        ),
        (
            "settle.json",
            Box::new(|v| v["settle_s"] = serde_json::json!(1e12)),
            "settle_s",
        ),
        (
            "hold.json",
            Box::new(|v| v["hold_s"] = serde_json::json!(1e300)),
            "hold_s",
        ),
        (
            "slow.json",
            Box::new(|v| v["speed_m_per_s"] = serde_json::json!(1e-9)),
            "speed_m_per_s",
        ),
        (
            "stiff.json",
            Box::new(|v| v["human_stiffness_n_per_m"] = serde_json::json!(1e39)),
            "human_stiffness_n_per_m",
        ),
        (
            "radius.json",
            Box::new(|v| v["scene"]["obstacles"][0]["radius_m"] = serde_json::json!(-0.04)),
            "scene.obstacles[0].radius_m",
        ),
        (
            "safety.json",
            Box::new(|v| v["scene"]["obstacles"][0]["safety_radius_m"] = serde_json::json!(0.02)),
            "scene.obstacles[0].safety_radius_m",
        ),
        (
            "name.json",
            Box::new(|v| v["name"] = serde_json::json!("../../x")),
            "field `name`",
        ),
        (
            "twice.json",
            Box::new(|v| v["modes"] = serde_json::json!(["fixed", "fixed"])),
            "field `modes`",
        ),
    ];
    for (file, edit, field) in cases {
        let path = scenario(&dir, file, edit);
        refused(&sim_args(&path, &out), &[file, field]);
    }
    // A number beyond f64 is a parse error with its line.
    let path = scenario(&dir, "overflow.json", |_| {});
    let text = std::fs::read_to_string(&path)
        .unwrap()
        .replace("0.45", "1e400");
    std::fs::write(&path, text).unwrap();
    refused(&sim_args(&path, &out), &["overflow.json", "line 1"]);
    // Nothing was written, inside or outside --out.
    assert!(std::fs::read_dir(&out).map_or(true, |mut d| d.next().is_none()));
    assert!(
        !dir.parent()
            .unwrap()
            .join("x-zero-gravity.csv.part")
            .exists()
    );
    // A hands-off human (stiffness 0) is legal.
    let path = scenario(&dir, "hands_off.json", |v| {
        v["human_stiffness_n_per_m"] = serde_json::json!(0.0);
        v["settle_s"] = serde_json::json!(0.2);
    });
    let ok = run_bounded(&[
        "sim",
        "--headless",
        "--scenario",
        s(&path),
        "--out",
        s(&out),
        "--json",
    ]);
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
}

/// Overwrites the first value of tensor `name` in a safetensors file with NaN.
fn poison_tensor(path: &Path, name: &str) {
    let mut bytes = std::fs::read(path).unwrap();
    let header_len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + header_len]).unwrap();
    let start = header[name]["data_offsets"][0].as_u64().unwrap() as usize + 8 + header_len;
    match header[name]["dtype"].as_str().unwrap() {
        "F64" => bytes[start..start + 8].copy_from_slice(&f64::NAN.to_le_bytes()),
        "F32" => bytes[start..start + 4].copy_from_slice(&f32::NAN.to_le_bytes()),
        other => panic!("dtype {other}"),
    }
    std::fs::write(path, bytes).unwrap();
}

#[test]
fn hostile_skills_are_refused_before_they_reach_the_controller() {
    let dir = scratch_dir("adv-skill").unwrap();
    let shipped = repo().join("assets/skills/transport");
    let meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(shipped.join("skill.json")).unwrap()).unwrap();
    let cases: [(&str, serde_json::Value, &str); 5] = [
        (
            "/stiffness_range_n_per_m",
            serde_json::json!([500.0, 10.0]),
            "stiffness_range_n_per_m",
        ),
        (
            "/xd_box",
            serde_json::json!([[0.5, 0.5, 0.5], [-0.5, -0.5, -0.5]]),
            "xd_box",
        ),
        ("/duration_s", serde_json::json!(1e15), "duration_s"),
        (
            "/model_rotation",
            serde_json::json!([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]),
            "model_rotation",
        ),
        (
            "/scene/obstacles",
            serde_json::json!([{"center_m": [0.5, 0.0, 0.2], "radius_m": -1.0, "safety_radius_m": 0.1}]),
            "radius_m",
        ),
    ];
    for (i, (pointer, value, field)) in cases.into_iter().enumerate() {
        let skill = dir.join(format!("skill-{i}"));
        copy_tree(&shipped, &skill).unwrap();
        let mut bad = meta.clone();
        *bad.pointer_mut(pointer).unwrap() = value;
        write(&skill, "skill.json", bad.to_string());
        refused(&["plan", "--skill", s(&skill)], &["skill.json", field]);
        refused(
            &[
                "sim",
                "--headless",
                "--mode",
                "learned",
                "--skill",
                s(&skill),
                "--out",
                s(&dir.join("o")),
            ],
            &["skill.json", field],
        );
    }
    // NaN in the motion model's random-feature frequencies.
    let skill = dir.join("nan-freq");
    copy_tree(&shipped, &skill).unwrap();
    poison_tensor(&skill.join("motion/model.safetensors"), "layer0.freq");
    refused(&["plan", "--skill", s(&skill)], &["layer0.freq", "finite"]);
}

/// A recording directory holding one valid demonstration (from the shipped ones).
fn demos_with(dir: &Path, edit: impl FnOnce(&mut serde_json::Value)) -> PathBuf {
    let demos = dir.join("demos");
    std::fs::create_dir_all(&demos).unwrap();
    std::fs::copy(repo().join("demos/demo-00.csv"), demos.join("demo-00.csv")).unwrap();
    let mut sidecar: serde_json::Value =
        serde_json::from_slice(&std::fs::read(repo().join("demos/demo-00.json")).unwrap()).unwrap();
    edit(&mut sidecar);
    write(&demos, "demo-00.json", sidecar.to_string());
    demos
}

#[test]
fn hostile_sidecars_are_refused_by_field() {
    let root = scratch_dir("adv-sidecar").unwrap();
    let cases: Vec<(&str, Edit, &str)> = vec![
        (
            "joints",
            Box::new(|v| v["joints"] = serde_json::json!(1_000_000_000u64)),
            "joints",
        ),
        (
            "rate",
            Box::new(|v| v["rate_hz"] = serde_json::json!(-5.0)),
            "rate_hz",
        ),
        (
            "mode",
            Box::new(|v| v["mode"] = serde_json::json!("nonsense")),
            "mode",
        ),
        (
            "radius",
            Box::new(
                |v| v["scene"]["obstacles"] = serde_json::json!([{"center_m": [0.5, 0.0, 0.2], "radius_m": -0.1, "safety_radius_m": 0.1}]),
            ),
            "scene.obstacles[0].radius_m",
        ),
        (
            "name",
            Box::new(|v| v["name"] = serde_json::json!("../evil")),
            "name",
        ),
    ];
    for (case, edit, field) in cases {
        let dir = root.join(case);
        let demos = demos_with(&dir, edit);
        refused(
            &[
                "train",
                "--demos",
                s(&demos),
                "--out",
                s(&dir.join("skill")),
            ],
            &["demo-00.json", field],
        );
        assert!(!dir.join("skill").exists());
    }
    // One bad file among good ones: training stops and names it.
    let dir = root.join("one-bad");
    let demos = demos_with(&dir, |_| {});
    std::fs::copy(repo().join("demos/demo-01.csv"), demos.join("demo-01.csv")).unwrap();
    std::fs::copy(
        repo().join("demos/demo-01.json"),
        demos.join("demo-01.json"),
    )
    .unwrap();
    let text = std::fs::read_to_string(demos.join("demo-01.csv")).unwrap();
    let mut lines: Vec<&str> = text.lines().collect();
    lines[5] = "garbage";
    write(&demos, "demo-01.csv", lines.join("\n") + "\n");
    refused(
        &[
            "train",
            "--demos",
            s(&demos),
            "--out",
            s(&dir.join("skill")),
        ],
        &["demo-01.csv", "line 6"],
    );
}

fn numeric(rows: usize, cols: usize, data: Vec<f64>) -> MatValue {
    MatValue::Numeric {
        dims: vec![rows, cols],
        data,
    }
}

/// A one-demo LASA file whose time starts at `t0` and whose first x is `x0`.
fn lasa_file(t0: f64, x0: f64) -> Vec<u8> {
    let n = 10;
    let mut pos: Vec<f64> = (0..n).flat_map(|k| [9.0 - k as f64, 0.0]).collect();
    pos[0] = x0;
    let demo = MatValue::Struct {
        dims: vec![1, 1],
        field_names: ["pos", "t", "vel", "acc", "dt"].map(String::from).to_vec(),
        elements: vec![vec![
            numeric(2, n, pos),
            numeric(1, n, (0..n).map(|k| t0 + k as f64 * 0.1).collect()),
            numeric(2, n, vec![0.0; 2 * n]),
            numeric(2, n, vec![0.0; 2 * n]),
            numeric(1, 1, vec![0.1]),
        ]],
    };
    encode(&[(
        "demos",
        MatValue::Cell {
            dims: vec![1, 1],
            items: vec![demo],
        },
    )])
}

#[test]
fn hostile_mat_files_are_refused_within_memory() {
    let dir = scratch_dir("adv-mat").unwrap();
    let valid = write(&dir, "Valid.mat", lasa_file(0.0, 9.0));
    assert!(run_bounded(&["lasa", "show", s(&valid)]).status.success());
    let late = write(&dir, "Late.mat", lasa_file(1e6, 9.0));
    refused(&["lasa", "show", s(&late)], &["Late.mat", "field 't'"]);
    let far = write(&dir, "Far.mat", lasa_file(0.0, 1e300));
    refused(&["lasa", "show", s(&far)], &["Far.mat", "field 'pos'"]);

    let header = &lasa_file(0.0, 0.0)[..128];
    let element = tagged;
    let array = |class: u32, dims: &[i32], rest: &[u8]| raw_array(class, dims, "demos", rest);
    // 208 bytes claiming (2^31-1)^2 struct elements.
    let names = [element(5, &32i32.to_le_bytes()), element(1, &[b'p'; 32])].concat();
    let huge = [header, &array(2, &[i32::MAX, i32::MAX], &names)].concat();
    let huge = write(&dir, "Huge.mat", huge);
    refused(&["lasa", "show", s(&huge)], &["Huge.mat"]);
    // 20 000 nested cells.
    let mut nested = array(6, &[0, 0], &element(9, &[]));
    for _ in 0..20_000 {
        nested = array(1, &[1, 1], &nested);
    }
    let deep = write(&dir, "Deep.mat", [header, nested.as_slice()].concat());
    refused(&["lasa", "show", s(&deep)], &["Deep.mat", "nested"]);
    // Eight compressed variables of 200 MB of doubles each, 1.6 MB on disk.
    let mut matrix = array(6, &[1, 25_000_000], &[]);
    matrix.extend(9u32.to_le_bytes());
    matrix.extend(200_000_000u32.to_le_bytes());
    let mut stream = matrix.clone();
    stream.resize(matrix.len() + 200_000_000, 0);
    let packed = zlib(&stream);
    drop(stream);
    let mut bombs = header.to_vec();
    for _ in 0..8 {
        bombs.extend(15u32.to_le_bytes());
        bombs.extend((packed.len() as u32).to_le_bytes());
        bombs.extend(&packed);
    }
    let bombs = write(&dir, "Bombs.mat", bombs);
    refused(&["lasa", "show", s(&bombs)], &["Bombs.mat", "limit"]);
}

#[test]
fn hostile_numeric_options_are_refused_by_option() {
    let cases: &[(&[&str], &str)] = &[
        (
            &[
                "lasa",
                "reproduce",
                "--shape",
                "Angle",
                "--samples",
                "9223372036854775807",
            ],
            "--samples",
        ),
        (
            &[
                "lasa",
                "reproduce",
                "--shape",
                "Angle",
                "--goal=1e300,1e300",
            ],
            "--goal",
        ),
        (
            &["lasa", "reproduce", "--shape", "Angle", "--start", "NaN,0"],
            "--start",
        ),
        (
            &[
                "lasa",
                "train",
                "--shape",
                "Angle",
                "--batch",
                "100000000000",
            ],
            "batch",
        ),
        (&["robot", "simulate", "--q", "1e300,0,0,0,0,0,0"], "--q"),
        (
            &["robot", "simulate", "--q", "0,0,0,0,0,0,0"],
            "panda_joint4",
        ),
        (&["robot", "simulate", "--push", "1e9,0,0"], "--push"),
        (&["robot", "simulate", "--seconds", "-1"], "--seconds"),
        (&["robot", "simulate", "--seconds", "1e300"], "--seconds"),
        (&["robot", "simulate", "--payload-kg", "-2"], "--payload-kg"),
        (
            &[
                "demos",
                "generate",
                "--out",
                "/nonexistent/x",
                "--count",
                "1000000",
            ],
            "--count",
        ),
        (
            &["stiffness", "bench", "--samples", "1000000000000"],
            "--samples",
        ),
        (&["lasa", "train", "--shape", "Angle", "--lr", "-1"], "lr"),
        (&["robot", "simulate", "--armature", "-1"], "armature"),
    ];
    for (args, needle) in cases {
        refused(args, &[needle]);
    }
}

#[test]
fn urdf_errors_name_the_file() {
    let dir = scratch_dir("adv-urdf").unwrap();
    let urdf = write(
        &dir,
        "broken_arm.urdf",
        r#"<robot name="r"><link name="a"/><joint name="j" type="revolute"><parent link="a"/><child link="nowhere"/><axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint></robot>"#,
    );
    refused(
        &["robot", "inspect", "--urdf", s(&urdf)],
        &["broken_arm.urdf", "nowhere"],
    );
}

#[test]
fn a_closed_pipe_ends_the_output_quietly() {
    let mut child = Command::new(env!("CARGO_BIN_EXE_impedance-lfd"))
        .args(["lasa", "list", "--json"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Close the reading end before the child writes (`| head -c0`).
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.is_empty(), "{stderr}");
    #[cfg(unix)]
    {
        use std::os::unix::process::ExitStatusExt;
        assert!(
            out.status.success() || out.status.signal() == Some(libc::SIGPIPE),
            "{:?}",
            out.status
        );
    }
}

/// Output integrity: nothing is replaced without `--force` (and the message lists what
/// would be), `--force` leaves exactly the new set, a planted symlink is never followed.
#[test]
fn existing_outputs_are_replaced_only_with_force() {
    let dir = scratch_dir("adv-outputs").unwrap();
    let demos = dir.join("demos");
    let gen_args = |count: &str, force: bool| {
        let mut v = vec![
            "demos",
            "generate",
            "--out",
            s(&demos),
            "--count",
            count,
            "--json",
        ];
        if force {
            v.push("--force");
        }
        v.into_iter().map(str::to_owned).collect::<Vec<_>>()
    };
    fn as_refs(v: &[String]) -> Vec<&str> {
        v.iter().map(String::as_str).collect()
    }
    assert!(
        run_bounded(&as_refs(&gen_args("3", false)))
            .status
            .success()
    );
    let first = std::fs::read(demos.join("demo-01.csv")).unwrap();
    let same = |path: &Path, bytes: &[u8]| std::fs::read(path).unwrap() == bytes;
    let snapshot = |dir: &Path| {
        let mut files: Vec<(String, Vec<u8>)> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| {
                let e = e.unwrap();
                (
                    e.file_name().to_string_lossy().into_owned(),
                    std::fs::read(e.path()).unwrap(),
                )
            })
            .collect();
        files.sort();
        files
    };
    let generated = snapshot(&demos);
    assert_eq!(generated.len(), 6);
    // A second run into the same directory is refused and changes nothing ...
    refused(&as_refs(&gen_args("3", false)), &["demo-00.csv", "--force"]);
    assert!(same(&demos.join("demo-01.csv"), &first));
    // ... with --force it regenerates byte-identical files ...
    assert!(run_bounded(&as_refs(&gen_args("3", true))).status.success());
    assert!(
        snapshot(&demos) == generated,
        "regenerating changed the files"
    );
    // ... and the directory holds exactly the new set (no stale demo-02 for `train`).
    assert!(run_bounded(&as_refs(&gen_args("2", true))).status.success());
    let mut names: Vec<String> = std::fs::read_dir(&demos)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(
        names,
        ["demo-00.csv", "demo-00.json", "demo-01.csv", "demo-01.json"]
    );
    let first = std::fs::read(demos.join("demo-01.csv")).unwrap();

    // train --out onto an existing skill needs --force; onto other data it is refused.
    let skill = dir.join("skill");
    let train = |out: &Path, force: bool| {
        let mut v = vec![
            "train",
            "--demos",
            s(&demos),
            "--out",
            s(out),
            "--motion-steps",
            "20",
            "--stiffness-steps",
            "20",
            "--allow-untrusted",
            "--json",
        ];
        if force {
            v.push("--force");
        }
        run_bounded(&v)
    };
    assert!(train(&skill, false).status.success());
    let saved = std::fs::read(skill.join("stiffness.json")).unwrap();
    let saved_motion = std::fs::read(skill.join("motion/model.safetensors")).unwrap();
    let meta_without_timings = |dir: &Path| {
        let mut v: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.join("skill.json")).unwrap()).unwrap();
        v.as_object_mut().unwrap().remove("training");
        v
    };
    let saved_meta = meta_without_timings(&skill);
    refused(
        &[
            "train",
            "--demos",
            s(&demos),
            "--out",
            s(&skill),
            "--motion-steps",
            "20",
        ],
        &["skill.json", "--force"],
    );
    assert!(train(&skill, true).status.success());
    // Training is deterministic: the same command gives the same networks.
    assert!(
        same(&skill.join("stiffness.json"), &saved),
        "retraining changed the skill"
    );
    assert!(same(&skill.join("motion/model.safetensors"), &saved_motion));
    assert_eq!(meta_without_timings(&skill), saved_meta);
    refused(
        &["train", "--demos", s(&demos), "--out", s(&demos), "--force"],
        &["not a skill directory"],
    );
    let file = write(&dir, "notes.txt", "keep");
    refused(
        &["train", "--demos", s(&demos), "--out", s(&file), "--force"],
        &["notes.txt", "not a directory"],
    );
    assert_eq!(std::fs::read_to_string(&file).unwrap(), "keep");
    assert!(same(&demos.join("demo-01.csv"), &first));

    // A file at --save-model is kept unless --force (refused before training).
    let weights = write(&dir, "ed.json", "mine");
    refused(
        &["stiffness", "bench", "--save-model", s(&weights)],
        &["ed.json", "--force"],
    );
    assert_eq!(std::fs::read_to_string(&weights).unwrap(), "mine");

    // A symlink planted where sim writes its recording: refused without --force; with
    // it, the link is removed, never the file it points to.
    let out = dir.join("sim");
    std::fs::create_dir_all(&out).unwrap();
    let victim = write(&dir, "victim.txt", "precious");
    #[cfg(unix)]
    std::os::unix::fs::symlink(&victim, out.join("transport-zero-gravity.csv.part")).unwrap();
    let sim = |force: bool| {
        let mut v = vec![
            "sim",
            "--headless",
            "--mode",
            "zero-gravity",
            "--out",
            s(&out),
            "--json",
        ];
        if force {
            v.push("--force");
        }
        run_bounded(&v)
    };
    #[cfg(unix)]
    refused(
        &[
            "sim",
            "--headless",
            "--mode",
            "zero-gravity",
            "--out",
            s(&out),
        ],
        &["transport-zero-gravity.csv.part", "--force"],
    );
    assert!(sim(true).status.success());
    assert_eq!(std::fs::read_to_string(&victim).unwrap(), "precious");
    refused(
        &[
            "sim",
            "--headless",
            "--mode",
            "zero-gravity",
            "--out",
            s(&out),
        ],
        &["transport-zero-gravity.csv", "--force"],
    );
}

/// Ctrl-C during a scripted run finishes its recording: a complete CSV and sidecar that
/// load, no `.part` left, exit code 1.
#[cfg(unix)]
#[test]
fn ctrl_c_during_a_run_leaves_a_complete_recording() {
    let dir = scratch_dir("adv-interrupt").unwrap();
    let path = scenario(&dir, "long.json", |v| {
        v["settle_s"] = serde_json::json!(500.0)
    });
    let out = dir.join("out");
    let mut child = Command::new(env!("CARGO_BIN_EXE_impedance-lfd"))
        .args(sim_args(&path, &out))
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let part = out.join("adversarial-zero-gravity.csv.part");
    let started = Instant::now();
    while !part.exists() {
        assert!(started.elapsed() < TIMEOUT, "the run never started");
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(300));
    // SAFETY: signalling our own child.
    assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGINT) }, 0);
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        assert!(started.elapsed() < TIMEOUT, "Ctrl-C did not stop the run");
        std::thread::sleep(Duration::from_millis(20));
    };
    let mut stderr = String::new();
    child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut stderr)
        .unwrap();
    assert_eq!(status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("interrupted"), "{stderr}");
    let csv = out.join("adversarial-zero-gravity.csv");
    let recording = impedance_lfd_core::recording::load_recording(&csv).unwrap();
    assert!(!recording.samples.is_empty());
    assert!(!part.exists());
}
