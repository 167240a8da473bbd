//! Real-time inference of a trained stiffness network for the 1 kHz controller: fixed-size
//! nalgebra matrices, no allocation per call, plus saving and loading the weights (one
//! JSON file).
//!
//! The public surface for the robot controller is [`RealtimeStiffness3::control_force`]:
//! `(x, xd, f_e, x_r) -> (f_c, K)` with `f_c = K (x_r - x) - zeta sqrtm(K) xd`.

use std::path::{Path, PathBuf};

use nalgebra::{SMatrix, SVector};
use serde::{Deserialize, Serialize};

use super::network::{HIDDEN, StiffnessNet, decoder_forward, encoder_forward, head_forward};

/// Errors of loading, saving or converting a stiffness network.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RealtimeError {
    #[error("{path}: {reason}")]
    Io { path: PathBuf, reason: String },
    #[error("{path}: line {line}, column {column}: not a stiffness model: {reason}")]
    Parse {
        path: PathBuf,
        line: usize,
        column: usize,
        reason: String,
    },
    #[error(
        "{path}: format `{found}` version {version}, expected `{FORMAT}` version {FORMAT_VERSION}"
    )]
    Version {
        path: PathBuf,
        found: String,
        version: u32,
    },
    #[error("stiffness model: field `{field}` is {found}, expected {expected}")]
    Shape {
        field: &'static str,
        expected: String,
        found: String,
    },
    #[error("stiffness model: field `{field}` has a non-finite value")]
    NonFinite { field: &'static str },
}

/// Name of the on-disk format.
pub const FORMAT: &str = "impedance-lfd-stiffness";
/// Version of the on-disk format.
pub const FORMAT_VERSION: u32 = 1;

#[derive(Serialize, Deserialize)]
struct ModelFile {
    format: String,
    version: u32,
    net: StiffnessNet,
}

/// Checks shapes and values of a network (after loading or before conversion).
pub fn check_net(net: &StiffnessNet) -> Result<(), RealtimeError> {
    let d = net.dim;
    if d != 2 && d != 3 {
        return Err(RealtimeError::Shape {
            field: "dim",
            expected: "2 or 3".into(),
            found: d.to_string(),
        });
    }
    let (inputs, outputs) = (3 * d, d * (d + 1) / 2);
    let mlp = &net.mlp;
    type Shape = (usize, usize);
    let shapes: [(&'static str, Shape, Shape); 6] = [
        ("mlp.w1", mlp.w1.shape(), (HIDDEN, inputs)),
        ("mlp.b1", mlp.b1.shape(), (HIDDEN, 1)),
        ("mlp.w2", mlp.w2.shape(), (HIDDEN, HIDDEN)),
        ("mlp.b2", mlp.b2.shape(), (HIDDEN, 1)),
        ("mlp.w3", mlp.w3.shape(), (outputs, HIDDEN)),
        ("mlp.b3", mlp.b3.shape(), (outputs, 1)),
    ];
    for (field, found, expected) in shapes {
        if found != expected {
            return Err(RealtimeError::Shape {
                field,
                expected: format!("{expected:?}"),
                found: format!("{found:?}"),
            });
        }
    }
    for (field, len) in [
        ("input_mean", net.input_mean.len()),
        ("input_scale", net.input_scale.len()),
    ] {
        if len != inputs {
            return Err(RealtimeError::Shape {
                field,
                expected: format!("{inputs} values"),
                found: format!("{len} values"),
            });
        }
    }
    let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
    let checks: [(&'static str, bool); 9] = [
        ("mlp.w1", finite(mlp.w1.as_slice())),
        ("mlp.b1", finite(mlp.b1.as_slice())),
        ("mlp.w2", finite(mlp.w2.as_slice())),
        ("mlp.b2", finite(mlp.b2.as_slice())),
        ("mlp.w3", finite(mlp.w3.as_slice())),
        ("mlp.b3", finite(mlp.b3.as_slice())),
        ("input_mean", finite(&net.input_mean)),
        (
            "input_scale",
            finite(&net.input_scale) && net.input_scale.iter().all(|s| *s > 0.0),
        ),
        (
            "stiffness_scale/eps/zeta",
            net.stiffness_scale > 0.0
                && finite(&[net.stiffness_scale, net.eps, net.zeta])
                && net.eps >= 0.0,
        ),
    ];
    match checks.iter().find(|(_, ok)| !ok) {
        Some((field, _)) => Err(RealtimeError::NonFinite { field }),
        None => Ok(()),
    }
}

/// Checks and saves a network as JSON (atomically).
pub fn save_net(net: &StiffnessNet, path: &Path) -> Result<(), RealtimeError> {
    check_net(net)?;
    let io = |reason: String| RealtimeError::Io {
        path: path.to_owned(),
        reason,
    };
    let file = ModelFile {
        format: FORMAT.into(),
        version: FORMAT_VERSION,
        net: net.clone(),
    };
    let text = serde_json::to_string(&file).map_err(|e| io(e.to_string()))?;
    crate::fsutil::write_atomic(path, text.as_bytes()).map_err(|e| io(e.to_string()))
}

/// Loads and checks a network saved by [`save_net`].
pub fn load_net(path: &Path) -> Result<StiffnessNet, RealtimeError> {
    let text = std::fs::read_to_string(path).map_err(|e| RealtimeError::Io {
        path: path.to_owned(),
        reason: e.to_string(),
    })?;
    let file: ModelFile = serde_json::from_str(&text).map_err(|e| RealtimeError::Parse {
        path: path.to_owned(),
        line: e.line(),
        column: e.column(),
        reason: e.to_string(),
    })?;
    if file.format != FORMAT || file.version != FORMAT_VERSION {
        return Err(RealtimeError::Version {
            path: path.to_owned(),
            found: file.format,
            version: file.version,
        });
    }
    check_net(&file.net)?;
    Ok(file.net)
}

/// A trained encoder-decoder in fixed-size matrices: `D` the dimension, `IN = 3 D`
/// inputs, `M = D (D + 1) / 2` Cholesky entries. Use the aliases
/// [`RealtimeStiffness2`] and [`RealtimeStiffness3`].
#[derive(Debug, Clone, PartialEq)]
pub struct RealtimeStiffness<const D: usize, const IN: usize, const M: usize> {
    w1: SMatrix<f64, HIDDEN, IN>,
    b1: SVector<f64, HIDDEN>,
    w2: SMatrix<f64, HIDDEN, HIDDEN>,
    b2: SVector<f64, HIDDEN>,
    w3: SMatrix<f64, M, HIDDEN>,
    b3: SVector<f64, M>,
    mean: SVector<f64, IN>,
    inv_scale: SVector<f64, IN>,
    c: f64,
    eps: f64,
    zeta: f64,
}

/// The 2-D evaluator (the synthetic benchmark).
pub type RealtimeStiffness2 = RealtimeStiffness<2, 6, 3>;
/// The 3-D evaluator (the robot's Cartesian translation).
pub type RealtimeStiffness3 = RealtimeStiffness<3, 9, 6>;

impl<const D: usize, const IN: usize, const M: usize> RealtimeStiffness<D, IN, M> {
    /// Copies a trained network; errors if its dimension is not `D` or a shape is off.
    pub fn from_net(net: &StiffnessNet) -> Result<Self, RealtimeError> {
        check_net(net)?;
        if net.dim != D || IN != 3 * D || M != D * (D + 1) / 2 {
            return Err(RealtimeError::Shape {
                field: "dim",
                expected: D.to_string(),
                found: net.dim.to_string(),
            });
        }
        let mlp = &net.mlp;
        Ok(Self {
            w1: SMatrix::from_column_slice(mlp.w1.as_slice()),
            b1: SVector::from_column_slice(mlp.b1.as_slice()),
            w2: SMatrix::from_column_slice(mlp.w2.as_slice()),
            b2: SVector::from_column_slice(mlp.b2.as_slice()),
            w3: SMatrix::from_column_slice(mlp.w3.as_slice()),
            b3: SVector::from_column_slice(mlp.b3.as_slice()),
            mean: SVector::from_column_slice(&net.input_mean),
            inv_scale: SVector::from_iterator(net.input_scale.iter().map(|s| 1.0 / s)),
            c: net.stiffness_scale.sqrt(),
            eps: net.eps,
            zeta: net.zeta,
        })
    }

    /// Loads a network file and converts it.
    pub fn load(path: &Path) -> Result<Self, RealtimeError> {
        Self::from_net(&load_net(path)?)
    }

    /// The stiffness `K(x, xd, f_e)` (SPD, `>= eps I`).
    pub fn stiffness(
        &self,
        x: &SVector<f64, D>,
        xd: &SVector<f64, D>,
        f_e: &SVector<f64, D>,
    ) -> SMatrix<f64, D, D> {
        let mut u = SVector::<f64, IN>::zeros();
        for i in 0..D {
            u[i] = x[i];
            u[D + i] = xd[i];
            u[2 * D + i] = f_e[i];
        }
        let u = (u - self.mean).component_mul(&self.inv_scale);
        let (_, _, o) = encoder_forward(
            &self.w1, &self.b1, &self.w2, &self.b2, &self.w3, &self.b3, &u,
        );
        head_forward::<D>(o.as_slice(), self.c, self.eps).1
    }

    /// The stiffness `K` and the damping `K_v = zeta sqrtm(K)` the decoder pairs with it,
    /// for controllers that form `f_c = K (x_r - x) - K_v xd` themselves.
    pub fn impedance(
        &self,
        x: &SVector<f64, D>,
        xd: &SVector<f64, D>,
        f_e: &SVector<f64, D>,
    ) -> (SMatrix<f64, D, D>, SMatrix<f64, D, D>) {
        let k = self.stiffness(x, xd, f_e);
        let (_, sqrt_k) = decoder_forward(&k, &SVector::zeros(), xd, self.zeta);
        (k, sqrt_k * self.zeta)
    }

    /// The control force `f_c = K (x_r - x) - zeta sqrtm(K) xd` and the stiffness `K`.
    pub fn control_force(
        &self,
        x: &SVector<f64, D>,
        xd: &SVector<f64, D>,
        f_e: &SVector<f64, D>,
        x_r: &SVector<f64, D>,
    ) -> (SVector<f64, D>, SMatrix<f64, D, D>) {
        let k = self.stiffness(x, xd, f_e);
        let (f, _) = decoder_forward(&k, &(x_r - x), xd, self.zeta);
        (f, k)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::impedance::candle_model::{CandleStiffnessNet, rows};
    use crate::impedance::network::{TrainOptions, train_encoder_decoder};
    use crate::impedance::synthetic::{SyntheticConfig, SyntheticSet};

    fn trained(dim: usize) -> (StiffnessNet, SyntheticSet) {
        let set = SyntheticSet::generate(&SyntheticConfig {
            dim,
            steps: 40,
            ..Default::default()
        })
        .unwrap();
        let (net, _) = train_encoder_decoder(
            &set.train,
            &TrainOptions {
                steps: 100,
                ..Default::default()
            },
        )
        .unwrap();
        (net, set)
    }

    fn agree<const D: usize, const IN: usize, const M: usize>(
        net: &StiffnessNet,
        set: &SyntheticSet,
    ) {
        let rt = RealtimeStiffness::<D, IN, M>::from_net(net).unwrap();
        let model = CandleStiffnessNet::from_net(net).unwrap();
        let demo = &set.test[2];
        let n = demo.len();
        let flat = |f: &dyn Fn(usize) -> Vec<f64>| (0..n).flat_map(f).collect::<Vec<f64>>();
        let inputs = rows(&flat(&|k| demo.input(k)), 3 * D).unwrap();
        let disp = rows(&flat(&|k| demo.displacement(k).as_slice().to_vec()), D).unwrap();
        let vel = rows(&flat(&|k| demo.xd[k].as_slice().to_vec()), D).unwrap();
        let (k_ref, f_ref) = model.forward(&inputs, &disp, &vel).unwrap();
        let k_ref: Vec<Vec<Vec<f64>>> = k_ref.to_vec3().unwrap();
        let f_ref: Vec<Vec<f64>> = f_ref.to_vec2().unwrap();
        let v = |a: &nalgebra::DVector<f64>| SVector::<f64, D>::from_column_slice(a.as_slice());
        let mut worst: f64 = 0.0;
        for k in 0..n {
            let (f, kk) = rt.control_force(
                &v(&demo.x[k]),
                &v(&demo.xd[k]),
                &v(&demo.f_e[k]),
                &v(&demo.x_r[k]),
            );
            for i in 0..D {
                worst = worst.max((f[i] - f_ref[k][i]).abs());
                for j in 0..D {
                    worst = worst.max((kk[(i, j)] - k_ref[k][i][j]).abs());
                }
            }
            // And the batch path of the trainer.
            let (f_batch, _) = net.control_force(demo, k);
            assert!((f_batch - nalgebra::DVector::from_column_slice(f.as_slice())).amax() < 1e-10);
        }
        assert!(worst < 1e-5, "{D}-D real-time vs candle: {worst}");
    }

    #[test]
    fn realtime_agrees_with_the_candle_model() {
        let (net, set) = trained(2);
        agree::<2, 6, 3>(&net, &set);
        let (net, set) = trained(3);
        agree::<3, 9, 6>(&net, &set);
        assert!(matches!(
            RealtimeStiffness2::from_net(&net),
            Err(RealtimeError::Shape { field: "dim", .. })
        ));
    }

    /// The robot controller's view of the network (`ImpedancePolicy`) gives the same
    /// control force as the decoder it was trained through, and `K_v^2 = zeta^2 K`.
    #[test]
    fn the_controller_policy_reproduces_the_decoder() {
        use crate::robot::control::ImpedancePolicy;
        let (net, set) = trained(3);
        let mut rt = RealtimeStiffness3::from_net(&net).unwrap();
        let demo = &set.test[1];
        let v = |a: &nalgebra::DVector<f64>| nalgebra::Vector3::from_column_slice(a.as_slice());
        for k in (0..demo.len()).step_by(7) {
            let (x, xd, f_e, x_r) = (
                v(&demo.x[k]),
                v(&demo.xd[k]),
                v(&demo.f_e[k]),
                v(&demo.x_r[k]),
            );
            let (f_decoder, stiffness) = rt.control_force(&x, &xd, &f_e, &x_r);
            let imp = ImpedancePolicy::impedance(&mut rt, &x_r, &x, &xd, &f_e);
            assert!((imp.stiffness_n_per_m - stiffness).amax() < 1e-12);
            let f_policy = imp.force(&x_r, &x, &xd);
            assert!((f_policy - f_decoder).amax() < 1e-9 * (1.0 + f_decoder.amax()));
            let k_v = imp.damping_n_s_per_m;
            let zeta2_k = stiffness * net.zeta * net.zeta;
            assert!(
                (k_v * k_v - zeta2_k).amax() < 1e-6 * zeta2_k.amax(),
                "K_v^2 = zeta^2 K"
            );
        }
    }

    #[test]
    fn save_and_load_round_trip_with_clear_errors() {
        let (net, _) = trained(3);
        let dir = crate::fsutil::scratch_dir("stiffness-model").unwrap();
        let path = dir.join("ed.json");
        save_net(&net, &path).unwrap();
        assert_eq!(load_net(&path).unwrap(), net);
        RealtimeStiffness3::load(&path).unwrap();
        assert!(matches!(
            load_net(&dir.join("missing.json")),
            Err(RealtimeError::Io { .. })
        ));
        std::fs::write(
            &path,
            "{\"format\": \"impedance-lfd-stiffness\",\n \"version\": 1, \"net\": 3}",
        )
        .unwrap();
        match load_net(&path) {
            Err(RealtimeError::Parse { line: 2, .. }) => {}
            other => panic!("{other:?}"),
        }
        let mut bad = net.clone();
        bad.mlp.w2[(3, 4)] = f64::NAN;
        assert!(matches!(
            save_net(&bad, &path),
            Err(RealtimeError::NonFinite { field: "mlp.w2" })
        ));
        bad = net.clone();
        bad.input_mean.pop();
        assert!(matches!(
            check_net(&bad),
            Err(RealtimeError::Shape {
                field: "input_mean",
                ..
            })
        ));
        let _ = std::fs::remove_dir_all(dir);
    }
}
