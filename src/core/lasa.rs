//! The LASA handwriting dataset (Khansari-Zadeh and Billard, IEEE T-RO 27(5), 2011),
//! read from its original MATLAB `.mat` files.
//!
//! Each file holds `demos`, a 1x7 cell of structs with `pos` (2xN, mm), `vel` (mm/s),
//! `acc` (mm/s^2), `t` (1xN, s, from 0) and `dt` (s). Every demonstration ends at (0, 0).

use std::path::{Path, PathBuf};

use nalgebra::Vector2;
use serde::Serialize;

use crate::matfile::{self, MatError, MatValue};

/// The 30 shapes shipped in `assets/lasa/`, by file stem.
pub const LASA_SHAPES: [&str; 30] = [
    "Angle",
    "BendedLine",
    "CShape",
    "DoubleBendedLine",
    "GShape",
    "heee",
    "JShape",
    "JShape_2",
    "Khamesh",
    "Leaf_1",
    "Leaf_2",
    "Line",
    "LShape",
    "Multi_Models_1",
    "Multi_Models_2",
    "Multi_Models_3",
    "Multi_Models_4",
    "NShape",
    "PShape",
    "RShape",
    "Saeghe",
    "Sharpc",
    "Sine",
    "Snake",
    "Spoon",
    "Sshape",
    "Trapezoid",
    "Worm",
    "WShape",
    "Zshape",
];

/// An error while loading a LASA shape; every variant names the file or the name asked for.
#[derive(Debug, thiserror::Error)]
pub enum LasaError {
    #[error(transparent)]
    Mat(#[from] MatError),
    #[error("unknown LASA shape '{name}': expected a path to a .mat file or one of: {}", LASA_SHAPES.join(", "))]
    UnknownShape { name: String },
    #[error(
        "{path}: no variable 'demos' (the file holds: {found}); a LASA file has a 1xN cell 'demos' of structs with pos, vel, acc, t, dt"
    )]
    MissingDemos { path: PathBuf, found: String },
    #[error("{path}: {what}: {reason}")]
    BadLayout {
        path: PathBuf,
        what: String,
        reason: String,
    },
    #[error(
        "{path}: demo {demo}, field '{field}': value {value} at sample {sample} (row {row}) is not finite"
    )]
    NotFinite {
        path: PathBuf,
        demo: usize,
        field: String,
        sample: usize,
        row: usize,
        value: f64,
    },
}

/// One demonstration: N samples of position, velocity, acceleration and time.
#[derive(Debug, Clone, PartialEq)]
pub struct LasaDemo {
    /// Positions in mm.
    pub pos: Vec<Vector2<f64>>,
    /// Velocities in mm/s.
    pub vel: Vec<Vector2<f64>>,
    /// Accelerations in mm/s^2.
    pub acc: Vec<Vector2<f64>>,
    /// Sample times in s, starting at 0.
    pub t: Vec<f64>,
    /// Sampling period in s.
    pub dt: f64,
}

impl LasaDemo {
    /// Number of samples.
    pub fn len(&self) -> usize {
        self.pos.len()
    }

    /// Whether the demo has no samples.
    pub fn is_empty(&self) -> bool {
        self.pos.is_empty()
    }

    /// Duration in s (time of the last sample).
    pub fn duration_s(&self) -> f64 {
        self.t.last().copied().unwrap_or(0.0)
    }

    /// Positions flattened row-major (`len x 2`: x0, y0, x1, y1, ...), mm.
    pub fn pos_row_major(&self) -> Vec<f64> {
        self.pos.iter().flat_map(|p| [p.x, p.y]).collect()
    }

    /// Velocities flattened row-major (`len x 2`), mm/s.
    pub fn vel_row_major(&self) -> Vec<f64> {
        self.vel.iter().flat_map(|p| [p.x, p.y]).collect()
    }
}

/// One LASA shape: its name, source file and demonstrations.
#[derive(Debug, Clone, PartialEq)]
pub struct LasaShape {
    pub name: String,
    pub path: PathBuf,
    pub demos: Vec<LasaDemo>,
}

/// A one-line summary of a shape, as `lasa list` prints it.
#[derive(Debug, Clone, Serialize)]
pub struct ShapeSummary {
    pub name: String,
    pub demos: usize,
    /// Samples per demonstration (the largest, if they differ).
    pub samples: usize,
    /// Duration of the longest demonstration, s.
    pub duration_s: f64,
}

impl LasaShape {
    /// The summary `lasa list` prints.
    pub fn summary(&self) -> ShapeSummary {
        ShapeSummary {
            name: self.name.clone(),
            demos: self.demos.len(),
            samples: self.demos.iter().map(LasaDemo::len).max().unwrap_or(0),
            duration_s: self
                .demos
                .iter()
                .map(LasaDemo::duration_s)
                .fold(0.0, f64::max),
        }
    }

    /// The same shape with only the demonstrations at `indices` (0-based, in that order);
    /// `None` if an index is out of range.
    pub fn with_demos(&self, indices: &[usize]) -> Option<LasaShape> {
        let demos = indices
            .iter()
            .map(|&i| self.demos.get(i).cloned())
            .collect::<Option<Vec<_>>>()?;
        Some(LasaShape {
            name: self.name.clone(),
            path: self.path.clone(),
            demos,
        })
    }

    /// All positions of all demos, mm.
    pub fn all_positions(&self) -> impl Iterator<Item = &Vector2<f64>> {
        self.demos.iter().flat_map(|d| d.pos.iter())
    }
}

/// Resolves a shape name or a path to a `.mat` file. A name is looked up in `lasa_dir`
/// (case-insensitively); anything ending in `.mat` or containing a path separator is a path.
pub fn resolve_shape(name_or_path: &str, lasa_dir: &Path) -> Result<PathBuf, LasaError> {
    let looks_like_path = name_or_path.ends_with(".mat")
        || name_or_path.contains(std::path::MAIN_SEPARATOR)
        || name_or_path.contains('/');
    if looks_like_path {
        return Ok(PathBuf::from(name_or_path));
    }
    LASA_SHAPES
        .iter()
        .find(|s| s.eq_ignore_ascii_case(name_or_path))
        .map(|s| lasa_dir.join(format!("{s}.mat")))
        .ok_or_else(|| LasaError::UnknownShape {
            name: name_or_path.to_owned(),
        })
}

/// Loads a shape by name (from `lasa_dir`) or from a `.mat` path.
pub fn load_shape(name_or_path: &str, lasa_dir: &Path) -> Result<LasaShape, LasaError> {
    let path = resolve_shape(name_or_path, lasa_dir)?;
    load_shape_file(&path)
}

/// Loads every shipped shape from `lasa_dir`, in the order of [`LASA_SHAPES`].
pub fn load_all_shapes(lasa_dir: &Path) -> Result<Vec<LasaShape>, LasaError> {
    LASA_SHAPES
        .iter()
        .map(|name| load_shape(name, lasa_dir))
        .collect()
}

/// Loads a LASA shape from a `.mat` file.
pub fn load_shape_file(path: &Path) -> Result<LasaShape, LasaError> {
    let variables = matfile::read_mat_file(path)?;
    let Some(demos_var) = variables.iter().find(|v| v.name == "demos") else {
        let found = if variables.is_empty() {
            "no variables".to_owned()
        } else {
            variables
                .iter()
                .map(|v| format!("'{}' ({})", v.name, v.value.describe()))
                .collect::<Vec<_>>()
                .join(", ")
        };
        return Err(LasaError::MissingDemos {
            path: path.to_owned(),
            found,
        });
    };
    let bad = |what: &str, reason: String| LasaError::BadLayout {
        path: path.to_owned(),
        what: what.to_owned(),
        reason,
    };
    let MatValue::Cell { items, .. } = &demos_var.value else {
        return Err(bad(
            "variable 'demos'",
            format!(
                "is a {}, expected a cell of structs",
                demos_var.value.describe()
            ),
        ));
    };
    if items.is_empty() {
        return Err(bad("variable 'demos'", "is an empty cell".into()));
    }
    let mut demos = Vec::with_capacity(items.len());
    for (index, item) in items.iter().enumerate() {
        demos.push(read_demo(path, index, item)?);
    }
    let name = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    Ok(LasaShape {
        name,
        path: path.to_owned(),
        demos,
    })
}

/// Largest coordinate a demonstration may hold, mm (velocities: x100 per s,
/// accelerations: x1e4 per s^2).
const MAX_POSITION_MM: f64 = 1e4;
/// A demonstration's time starts within this of 0, s ...
const MAX_START_TIME_S: f64 = 1.0;
/// ... and lasts at most this long, s.
const MAX_DURATION_S: f64 = 1e3;

fn read_demo(path: &Path, index: usize, item: &MatValue) -> Result<LasaDemo, LasaError> {
    let what = format!("demo {index}");
    let bad = |reason: String| LasaError::BadLayout {
        path: path.to_owned(),
        what: what.clone(),
        reason,
    };
    if !matches!(item, MatValue::Struct { .. }) {
        return Err(bad(format!("is a {}, expected a struct", item.describe())));
    }
    let field = |name: &str| -> Result<(&Vec<usize>, &Vec<f64>), LasaError> {
        match item.field(0, name) {
            Some(MatValue::Numeric { dims, data }) => {
                if let Some((i, &value)) = data.iter().enumerate().find(|(_, v)| !v.is_finite()) {
                    let rows = dims.first().copied().unwrap_or(1).max(1);
                    return Err(LasaError::NotFinite {
                        path: path.to_owned(),
                        demo: index,
                        field: name.to_owned(),
                        sample: i / rows,
                        row: i % rows,
                        value,
                    });
                }
                Ok((dims, data))
            }
            Some(other) => Err(bad(format!(
                "field '{name}' is a {}, expected numeric",
                other.describe()
            ))),
            None => Err(bad(format!("has no field '{name}'"))),
        }
    };
    let planar = |name: &str| -> Result<Vec<Vector2<f64>>, LasaError> {
        let (dims, data) = field(name)?;
        if dims.len() != 2 || dims[0] != 2 {
            return Err(bad(format!(
                "field '{name}' has size {dims:?}, expected 2xN"
            )));
        }
        Ok(data
            .chunks_exact(2)
            .map(|c| Vector2::new(c[0], c[1]))
            .collect())
    };
    let pos = planar("pos")?;
    let vel = planar("vel")?;
    let acc = planar("acc")?;
    let (_, t) = field("t")?;
    let (_, dt) = field("dt")?;
    let n = pos.len();
    if n < 2 {
        return Err(bad(format!("has {n} samples, need at least 2")));
    }
    if vel.len() != n || acc.len() != n || t.len() != n {
        return Err(bad(format!(
            "fields differ in length: pos {n}, vel {}, acc {}, t {}",
            vel.len(),
            acc.len(),
            t.len()
        )));
    }
    let dt = match dt.as_slice() {
        [dt] if *dt > 0.0 => *dt,
        other => {
            return Err(bad(format!(
                "field 'dt' is {other:?}, expected one positive number"
            )));
        }
    };
    if t.windows(2).any(|w| w[1] <= w[0]) {
        return Err(bad("field 't' is not strictly increasing".into()));
    }
    // Practical ranges of handwriting in mm and s (the dataset spans about 50 mm and 4 s).
    for (name, values, limit) in [
        ("pos", &pos, MAX_POSITION_MM),
        ("vel", &vel, MAX_POSITION_MM * 100.0),
        ("acc", &acc, MAX_POSITION_MM * 1e4),
    ] {
        if let Some((sample, v)) = values.iter().enumerate().find(|(_, v)| v.amax() > limit) {
            return Err(bad(format!(
                "field '{name}' sample {sample} is ({}, {}), beyond the {limit} limit of this reader",
                v.x, v.y
            )));
        }
    }
    if !(t[0].abs() <= MAX_START_TIME_S
        && t[n - 1] - t[0] <= MAX_DURATION_S
        && dt <= MAX_DURATION_S)
    {
        return Err(bad(format!(
            "field 't' runs from {} s to {} s (dt {dt} s); a demonstration starts within {MAX_START_TIME_S} s of 0 and lasts at most {MAX_DURATION_S} s",
            t[0],
            t[n - 1]
        )));
    }
    Ok(LasaDemo {
        pos,
        vel,
        acc,
        t: t.clone(),
        dt,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::matfile::test_writer::encode;

    fn lasa_dir() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/lasa")
    }

    /// Reference values read independently with SciPy 1.x:
    /// ```python
    /// m = scipy.io.loadmat(name + '.mat'); s = m['demos'][0, i][0, 0]
    /// s['pos'][:, 0], s['pos'][:, -1], s['vel'][:, 0], s['t'][0, -1], s['dt'], s['acc'][:, 3]
    /// ```
    /// Shape, demo, first position, first velocity, last time, `dt` and `acc[:, 3]`.
    type ReaderCase = (&'static str, usize, [f64; 2], [f64; 2], f64, f64, [f64; 2]);

    #[test]
    fn samples_match_an_independent_reader() {
        let cases: [ReaderCase; 6] = [
            (
                "Angle",
                0,
                [-43.79310344827582, -3.10344827586205],
                [-1.4477664689549334e-12, 0.27029443417725313],
                2.451473384159569,
                0.00245393,
                [5.899793617305844e-10, 144.4724273325905],
            ),
            (
                "Angle",
                6,
                [-48.96551724137929, -1.724137931034484],
                [9.058348320408278, 14.66467007165317],
                3.1252057248807317,
                0.00312833,
                [-336.6940029750134, -177.54015852467208],
            ),
            (
                "heee",
                0,
                [-31.414643271422364, 18.078238109026103],
                [0.05789840038051614, 0.07683460213148618],
                3.909976966059584,
                0.00391389,
                [25.472082929343543, 28.379236478265387],
            ),
            (
                "Multi_Models_1",
                6,
                [-2.018633540372665, 13.198757763975152],
                [-2.2155475356369744e-12, -0.07309537286743607],
                1.6019340176789796,
                0.00160354,
                [0.0, -56.430141669637294],
            ),
            (
                "Zshape",
                0,
                [-39.58583824474815, 38.87894827609195],
                [21.849302309498707, -4.172829056993732e-12],
                3.4021628172601477,
                0.00340557,
                [169.19612731793296, 0.0],
            ),
            (
                "Zshape",
                6,
                [-39.58583824474816, 45.240957993997895],
                [1.0198886665888935, 0.0],
                3.9723778399544214,
                0.00397635,
                [180.15592743925882, 3.141956736298861],
            ),
        ];
        for (name, demo, pos0, vel0, t_last, dt, acc3) in cases {
            let shape = load_shape(name, &lasa_dir()).unwrap();
            let d = &shape.demos[demo];
            let close = |a: f64, b: f64, tol: f64| (a - b).abs() <= tol * (1.0 + b.abs());
            assert!(
                close(d.pos[0].x, pos0[0], 1e-12) && close(d.pos[0].y, pos0[1], 1e-12),
                "{name} {demo} pos"
            );
            assert!(
                close(d.vel[0].x, vel0[0], 1e-12) && close(d.vel[0].y, vel0[1], 1e-12),
                "{name} {demo} vel"
            );
            assert!(
                close(d.acc[3].x, acc3[0], 1e-12) && close(d.acc[3].y, acc3[1], 1e-12),
                "{name} {demo} acc"
            );
            assert!(close(d.duration_s(), t_last, 1e-12), "{name} {demo} t");
            // SciPy printed dt rounded to 6 significant digits.
            assert!(close(d.dt, dt, 1e-5), "{name} {demo} dt {}", d.dt);
        }
    }

    #[test]
    fn all_thirty_shapes_have_seven_demos_ending_at_the_origin() {
        let shapes = load_all_shapes(&lasa_dir()).unwrap();
        assert_eq!(shapes.len(), 30);
        for shape in &shapes {
            assert_eq!(shape.demos.len(), 7, "{}", shape.name);
            for (i, d) in shape.demos.iter().enumerate() {
                assert_eq!(d.len(), 1000, "{} demo {i}", shape.name);
                assert_eq!(
                    *d.pos.last().unwrap(),
                    Vector2::zeros(),
                    "{} demo {i}",
                    shape.name
                );
                assert_eq!(d.t[0], 0.0);
            }
        }
    }

    /// What the per-start reading of the c_p bound asks on JShape_2: its demos 3 and 7
    /// (1-based) start at the same sample, yet their c_p differ by more than 1.1 / 0.9 times
    /// the ratio of their sample times. A motion from that start that has come to rest within
    /// both demos' durations has, sampled at their times, c_p about in the ratio of the
    /// sample times (c_p is about `dt` times the integral of the squared speed over K), so it
    /// cannot be within 10 % of both (figures checked with SciPy: c_p 0.0095640 and
    /// 0.0134744 mm^2, sample times 3.7119 and 4.2054 ms).
    #[test]
    fn two_jshape_2_demos_share_their_start_but_not_their_cp() {
        let shape = load_shape("JShape_2", &lasa_dir()).unwrap();
        let (a, b) = (&shape.demos[2], &shape.demos[6]);
        assert_eq!(a.pos[0], b.pos[0]);
        let cp = |d: &LasaDemo| crate::metrics::smoothness_cp(&d.pos_row_major(), 2).unwrap();
        let (cp_a, cp_b) = (cp(a), cp(b));
        assert!((cp_a - 0.0095640).abs() < 1e-6, "{cp_a}");
        assert!((cp_b - 0.0134744).abs() < 1e-6, "{cp_b}");
        assert!((a.dt - 3.7119e-3).abs() < 1e-7 && (b.dt - 4.2054e-3).abs() < 1e-7);
        assert!(cp_b / cp_a > 1.1 / 0.9 * (b.dt / a.dt), "{cp_a} {cp_b}");
    }

    #[test]
    fn names_resolve_case_insensitively_and_unknown_names_are_errors() {
        assert!(
            resolve_shape("sshape", &lasa_dir())
                .unwrap()
                .ends_with("Sshape.mat")
        );
        let err = load_shape("Circle", &lasa_dir()).unwrap_err();
        assert!(matches!(err, LasaError::UnknownShape { .. }));
        assert!(err.to_string().contains("'Circle'") && err.to_string().contains("Angle"));
    }

    #[test]
    fn a_truncated_file_is_an_error_naming_it() {
        let dir = crate::fsutil::scratch_dir("lasa-truncated").unwrap();
        let bytes = std::fs::read(lasa_dir().join("Angle.mat")).unwrap();
        for len in [10, 128, 1000, bytes.len() / 2, bytes.len() - 1] {
            let path = dir.join("Angle_cut.mat");
            std::fs::write(&path, &bytes[..len]).unwrap();
            let err = load_shape(path.to_str().unwrap(), &lasa_dir()).unwrap_err();
            let message = err.to_string();
            assert!(message.contains("Angle_cut.mat"), "{message}");
            assert!(
                message.contains("truncated") || message.contains("inflate"),
                "{message}"
            );
        }
    }

    #[test]
    fn a_file_with_other_variables_is_an_error_listing_them() {
        let dir = crate::fsutil::scratch_dir("lasa-other").unwrap();
        let path = dir.join("other.mat");
        let value = MatValue::Numeric {
            dims: vec![1, 2],
            data: vec![1.0, 2.0],
        };
        std::fs::write(&path, encode(&[("weights", value)])).unwrap();
        let err = load_shape_file(&path).unwrap_err();
        let message = err.to_string();
        assert!(matches!(err, LasaError::MissingDemos { .. }), "{message}");
        assert!(
            message.contains("other.mat") && message.contains("'weights' (1x2 numeric)"),
            "{message}"
        );
    }

    fn demo_struct(pos: Vec<f64>) -> MatValue {
        let n = pos.len() / 2;
        let num = |rows: usize, data: Vec<f64>| MatValue::Numeric {
            dims: vec![rows, data.len() / rows],
            data,
        };
        MatValue::Struct {
            dims: vec![1, 1],
            field_names: ["pos", "t", "vel", "acc", "dt"].map(String::from).to_vec(),
            elements: vec![vec![
                num(2, pos),
                num(1, (0..n).map(|i| i as f64 * 0.01).collect()),
                num(2, vec![0.0; 2 * n]),
                num(2, vec![0.0; 2 * n]),
                num(1, vec![0.01]),
            ]],
        }
    }

    #[test]
    fn nan_in_the_data_is_an_error_naming_demo_field_and_sample() {
        let dir = crate::fsutil::scratch_dir("lasa-nan").unwrap();
        let path = dir.join("nan.mat");
        let good = demo_struct(vec![1.0, 2.0, 0.5, 0.5, 0.0, 0.0]);
        let bad = demo_struct(vec![1.0, 2.0, 0.5, f64::NAN, 0.0, 0.0]);
        let demos = MatValue::Cell {
            dims: vec![1, 2],
            items: vec![good, bad],
        };
        std::fs::write(&path, encode(&[("demos", demos)])).unwrap();
        let err = load_shape_file(&path).unwrap_err();
        let message = err.to_string();
        assert!(
            matches!(
                err,
                LasaError::NotFinite {
                    demo: 1,
                    sample: 1,
                    row: 1,
                    ..
                }
            ),
            "{message}"
        );
        assert!(
            message.contains("nan.mat") && message.contains("'pos'"),
            "{message}"
        );
    }

    #[test]
    fn a_missing_file_is_an_error_naming_it() {
        let err = load_shape("/nonexistent/dir/Foo.mat", &lasa_dir()).unwrap_err();
        assert!(err.to_string().contains("/nonexistent/dir/Foo.mat"));
    }
}
