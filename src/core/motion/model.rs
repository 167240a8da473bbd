//! The invertible coupling-layer network G (eq. 6-10) and the trained motion model.
//!
//! [`Flow`] is `G` on normalised coordinates: `k` affine coupling layers (eq. 6)
//!
//! ```text
//! z_k^a = z_{k-1}^a,    z_k^b = z_{k-1}^b * exp(s_k(z_{k-1}^a)) + t_k(z_{k-1}^a)
//! ```
//!
//! with the halves alternating from layer to layer (even layers: `a = [0, h)`, `b = [h, d)`,
//! odd layers the other way round, `h = d / 2`). `s_k(z) = c phi(z)^T W_s` uses random
//! Fourier features `phi_i(z) = cos(a_i^T z + b_i)` (eq. 7-8), `t_k(z) = c zeta(z)^T W_t`
//! swish features `zeta_{i,c}(z) = sigmoid(g_i^T z) z_c` (eq. 9-10), `c = sqrt(2/m)`,
//! `a_i, g_i ~ N(0, l^-2 I)`, `b_i ~ U(0, 2 pi)` fixed; only `W_s`, `W_t` are trained.
//! Since `t_k(0) = 0` and `s_k` only scales, `G(0) = 0`. The layer's math itself (features,
//! `s`, `t`, their derivatives, the coupling step) is [`super::coupling`]'s.
//!
//! [`MotionModel`] adds the normalisation (goal shift and scale) and the latent rate
//! `alpha`, implements [`LatentMotion`] in data units (mm for LASA) with the goal at the
//! origin, and saves / loads as safetensors plus a JSON sidecar. For inference it holds
//! cubic Hermite tables of the 1-D `s` and `t` functions of every layer whose `a` half is
//! one-dimensional (all layers in 2-D); points outside a table fall back to the exact sum,
//! so the tables change speed, not the domain. The table error is measured in a test.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::LatentMotion;
use super::coupling::StdMath;
pub use super::coupling::{Coupling, sigmoid};

/// Largest supported task-space dimension (stack buffers of the allocation-free paths).
pub const MAX_DIM: usize = 6;

/// Version of the on-disk model format (`model.json` + `model.safetensors`).
pub const FORMAT_VERSION: u32 = 1;

/// File names inside a model directory.
pub const WEIGHTS_FILE: &str = "model.safetensors";
pub const SIDECAR_FILE: &str = "model.json";

/// An error building, loading or saving a motion model.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ModelError {
    #[error("invalid model configuration: {field} = {value}: {reason}")]
    BadConfig {
        field: &'static str,
        value: String,
        reason: &'static str,
    },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not a valid model sidecar: {source}")]
    Json {
        path: PathBuf,
        source: serde_json::Error,
    },
    #[error("{path}: cannot read the weights: {source}")]
    Weights {
        path: PathBuf,
        source: candle_core::Error,
    },
    #[error(
        "{path}: model format version {found}, this build reads version {expected}; retrain with `lasa train`"
    )]
    FormatVersion {
        path: PathBuf,
        found: u32,
        expected: u32,
    },
    #[error("{path}: tensor '{name}' is missing")]
    MissingTensor { path: PathBuf, name: String },
    #[error(
        "{path}: tensor '{name}' has shape {found:?}, the sidecar's architecture needs {expected:?}"
    )]
    TensorShape {
        path: PathBuf,
        name: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },
    #[error("{path}: the model was trained for {what} '{found}', but '{expected}' was asked for")]
    Mismatch {
        path: PathBuf,
        what: &'static str,
        expected: String,
        found: String,
    },
}

/// Architecture of `G`: everything needed to rebuild it besides the trained weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FlowConfig {
    /// Task / latent dimension (2 for LASA, 3 for the robot).
    pub dim: usize,
    /// Number of coupling layers `k` (paper: 8).
    pub layers: usize,
    /// Number of random features `m` per `s` and per `t` net (paper: 128).
    pub features: usize,
    /// Length scale `l` of the feature frequencies, in normalised units.
    pub length_scale: f64,
    /// Length scale of the swish gate directions `g_i` (eq. 9), normalised units: the
    /// width of the ramps `sigmoid(g^T z) z` the translations are made of. `None` (models
    /// saved before it existed, and the paper's reading): [`FlowConfig::length_scale`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gate_length_scale: Option<f64>,
    /// Seed of the random feature frequencies and phases.
    pub seed: u64,
}

impl Default for FlowConfig {
    fn default() -> Self {
        Self {
            dim: 2,
            layers: 8,
            features: 128,
            length_scale: 0.45,
            gate_length_scale: None,
            seed: 0,
        }
    }
}

impl FlowConfig {
    /// Checks the fields; every error names the field.
    pub fn validate(&self) -> Result<(), ModelError> {
        let bad = |field, value: String, reason| {
            Err(ModelError::BadConfig {
                field,
                value,
                reason,
            })
        };
        if self.dim < 2 || self.dim > MAX_DIM {
            return bad("dim", self.dim.to_string(), "must be between 2 and 6");
        }
        if self.layers == 0 || self.layers > 64 {
            return bad(
                "layers",
                self.layers.to_string(),
                "must be between 1 and 64",
            );
        }
        if self.features == 0 || self.features > 4096 {
            return bad(
                "features",
                self.features.to_string(),
                "must be between 1 and 4096",
            );
        }
        if !(self.length_scale.is_finite() && self.length_scale > 0.0) {
            return bad(
                "length_scale",
                self.length_scale.to_string(),
                "must be finite and positive",
            );
        }
        if let Some(g) = self.gate_length_scale
            && !(g.is_finite() && g > 0.0)
        {
            return bad(
                "gate_length_scale",
                g.to_string(),
                "must be finite and positive",
            );
        }
        Ok(())
    }

    /// The length scale of the gate directions: [`FlowConfig::gate_length_scale`], else
    /// [`FlowConfig::length_scale`].
    pub fn gate_length(&self) -> f64 {
        self.gate_length_scale.unwrap_or(self.length_scale)
    }
}

/// `G` on normalised coordinates: the coupling layers and the flat vector of trained weights.
#[derive(Debug, Clone, PartialEq)]
pub struct Flow {
    pub config: FlowConfig,
    pub layers: Vec<Coupling>,
    /// All trained weights, layer after layer `[W_s, W_t]`. Zero is the identity map.
    pub theta: Vec<f64>,
}

impl Flow {
    /// A flow with features drawn from `config.seed` and zero weights (`G` = identity).
    pub fn new(config: FlowConfig) -> Result<Self, ModelError> {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal, Uniform};
        config.validate()?;
        let mut rng = rand::rngs::StdRng::seed_from_u64(config.seed);
        let normal =
            Normal::new(0.0, 1.0 / config.length_scale).map_err(|_| ModelError::BadConfig {
                field: "length_scale",
                value: config.length_scale.to_string(),
                reason: "must be finite and positive",
            })?;
        let gate_normal =
            Normal::new(0.0, 1.0 / config.gate_length()).map_err(|_| ModelError::BadConfig {
                field: "gate_length_scale",
                value: config.gate_length().to_string(),
                reason: "must be finite and positive",
            })?;
        let uniform = Uniform::new(0.0, std::f64::consts::TAU).expect("valid range");
        let m = config.features;
        let d = config.dim;
        let h = d / 2;
        let mut layers = Vec::with_capacity(config.layers);
        let mut offset = 0;
        for k in 0..config.layers {
            let (a_off, a_len, b_off, b_len) = if k % 2 == 0 {
                (0, h, h, d - h)
            } else {
                (h, d - h, 0, h)
            };
            let freq = (0..m * a_len).map(|_| normal.sample(&mut rng)).collect();
            let phase = (0..m).map(|_| uniform.sample(&mut rng)).collect();
            let gate = (0..m * a_len)
                .map(|_| gate_normal.sample(&mut rng))
                .collect();
            let ws_off = offset;
            let wt_off = ws_off + m * b_len;
            offset = wt_off + m * a_len * b_len;
            layers.push(Coupling {
                a_off,
                a_len,
                b_off,
                b_len,
                freq,
                phase,
                gate,
                ws_off,
                wt_off,
            });
        }
        Ok(Self {
            config,
            layers,
            theta: vec![0.0; offset],
        })
    }

    /// Dimension.
    pub fn dim(&self) -> usize {
        self.config.dim
    }

    /// Feature normaliser `c = sqrt(2 / m)` of eq. (8) and (10).
    pub fn feature_scale(&self) -> f64 {
        (2.0 / self.config.features as f64).sqrt()
    }

    /// `s_k(z^a)` and `t_k(z^a)` of layer `l` (exact sums), written to `s`, `t` (`b_len`):
    /// [`Coupling::st`] with this flow's weights.
    #[inline]
    pub fn layer_st(&self, l: &Coupling, za: &[f64], s: &mut [f64], t: &mut [f64]) {
        l.st::<StdMath, ()>(&self.theta, za, s, t, &mut ());
    }

    /// Layer `l` on the point `z` in place, forward or (`inverse`) backward.
    #[inline]
    fn layer_point(&self, l: &Coupling, z: &mut [f64], inverse: bool) {
        let mut s = [0.0; MAX_DIM];
        let mut t = [0.0; MAX_DIM];
        let mut za = [0.0; MAX_DIM];
        za[..l.a_len].copy_from_slice(&z[l.a_off..l.a_off + l.a_len]);
        self.layer_st(l, &za[..l.a_len], &mut s, &mut t);
        l.step(z, &s, &t, inverse);
    }

    /// `G(x)` in place on one point (exact, allocation-free).
    pub fn forward_point(&self, z: &mut [f64]) {
        for l in &self.layers {
            self.layer_point(l, z, false);
        }
    }

    /// `G^{-1}(y)` in place on one point (exact, allocation-free).
    pub fn inverse_point(&self, z: &mut [f64]) {
        for l in self.layers.iter().rev() {
            self.layer_point(l, z, true);
        }
    }

    /// `G` on a batch of points, row-major `n x dim`, in place.
    pub fn forward_batch(&self, points: &mut [f64]) {
        for p in points.chunks_exact_mut(self.dim()) {
            self.forward_point(p);
        }
    }

    /// `G^{-1}` on a batch of points, row-major `n x dim`, in place.
    pub fn inverse_batch(&self, points: &mut [f64]) {
        for p in points.chunks_exact_mut(self.dim()) {
            self.inverse_point(p);
        }
    }

    /// `ds/dz^a` and `dt/dz^a` of layer `l` at `za` (exact), row-major `b_len x a_len`:
    /// [`Coupling::st_jacobian`] with this flow's weights.
    pub fn layer_st_jacobian(&self, l: &Coupling, za: &[f64], ds: &mut [f64], dt: &mut [f64]) {
        l.st_jacobian(&self.theta, za, ds, dt);
    }

    /// Jacobian `dG/dx` at `x` (row-major `dim x dim`), by forward-mode through the layers.
    pub fn jacobian(&self, x: &[f64], jac: &mut [f64]) {
        let d = self.dim();
        let mut z = [0.0; MAX_DIM];
        z[..d].copy_from_slice(x);
        jac[..d * d].fill(0.0);
        for i in 0..d {
            jac[i * d + i] = 1.0;
        }
        let mut s = [0.0; MAX_DIM];
        let mut t = [0.0; MAX_DIM];
        let mut ds = [0.0; MAX_DIM * MAX_DIM];
        let mut dtj = [0.0; MAX_DIM * MAX_DIM];
        for l in &self.layers {
            let za: Vec<f64> = z[l.a_off..l.a_off + l.a_len].to_vec();
            self.layer_st(l, &za, &mut s, &mut t);
            self.layer_st_jacobian(l, &za, &mut ds, &mut dtj);
            // rows b of the new Jacobian: e^s * J_b + (z_b e^s ds + dt) J_a
            for j in 0..l.b_len {
                let es = s[j].exp();
                let zb = z[l.b_off + j];
                let mut row = [0.0; MAX_DIM];
                for col in 0..d {
                    let mut v = es * jac[(l.b_off + j) * d + col];
                    for q in 0..l.a_len {
                        let coef = zb * es * ds[j * l.a_len + q] + dtj[j * l.a_len + q];
                        v += coef * jac[(l.a_off + q) * d + col];
                    }
                    row[col] = v;
                }
                jac[(l.b_off + j) * d..(l.b_off + j) * d + d].copy_from_slice(&row[..d]);
            }
            l.step(&mut z[..d], &s, &t, false);
        }
    }
}

/// Cubic Hermite tables of `s_k` and `t_k` for the layers with a one-dimensional `a` half.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct FastTables {
    /// Per layer: `None` (exact evaluation) or the table.
    layers: Vec<Option<LayerTable>>,
    /// The local correction's table (2-D), if the model has one.
    correction: Option<super::correction::CorrectionTable>,
}

#[derive(Debug, Clone, PartialEq)]
struct LayerTable {
    lo: f64,
    inv_h: f64,
    h: f64,
    nodes: usize,
    b_len: usize,
    /// Per node, per output `j`: `[s, ds/dz, t, dt/dz]`.
    data: Vec<f64>,
}

/// Nodes per table.
const TABLE_NODES: usize = 2048;

impl FastTables {
    /// Tables covering the layer inputs seen when `region` (normalised points, `n x dim`)
    /// is pushed through `G`, widened by 50 % of the range on each side.
    fn build(flow: &Flow, region: &[f64]) -> Self {
        let d = flow.dim();
        let mut lo = vec![f64::INFINITY; flow.layers.len()];
        let mut hi = vec![f64::NEG_INFINITY; flow.layers.len()];
        let mut s = [0.0; MAX_DIM];
        let mut t = [0.0; MAX_DIM];
        for p in region.chunks_exact(d) {
            let mut z = [0.0; MAX_DIM];
            z[..d].copy_from_slice(p);
            for (k, l) in flow.layers.iter().enumerate() {
                let za = &z[l.a_off..l.a_off + l.a_len];
                if l.a_len == 1 && za[0].is_finite() {
                    lo[k] = lo[k].min(za[0]);
                    hi[k] = hi[k].max(za[0]);
                }
                let zac: Vec<f64> = za.to_vec();
                flow.layer_st(l, &zac, &mut s, &mut t);
                l.step(&mut z, &s, &t, false);
            }
        }
        let layers = flow
            .layers
            .iter()
            .enumerate()
            .map(|(k, l)| {
                if l.a_len != 1 || !(lo[k].is_finite() && hi[k].is_finite()) {
                    return None;
                }
                let span = (hi[k] - lo[k]).max(1e-3);
                let a = lo[k] - 0.5 * span;
                let b = hi[k] + 0.5 * span;
                let h = (b - a) / (TABLE_NODES - 1) as f64;
                let mut data = Vec::with_capacity(TABLE_NODES * 4 * l.b_len);
                let mut ds = [0.0; MAX_DIM * MAX_DIM];
                let mut dt = [0.0; MAX_DIM * MAX_DIM];
                for n in 0..TABLE_NODES {
                    let z = [a + n as f64 * h];
                    flow.layer_st(l, &z, &mut s, &mut t);
                    flow.layer_st_jacobian(l, &z, &mut ds, &mut dt);
                    for j in 0..l.b_len {
                        data.extend_from_slice(&[s[j], ds[j], t[j], dt[j]]);
                    }
                }
                Some(LayerTable {
                    lo: a,
                    inv_h: 1.0 / h,
                    h,
                    nodes: TABLE_NODES,
                    b_len: l.b_len,
                    data,
                })
            })
            .collect();
        Self {
            layers,
            correction: None,
        }
    }
}

impl LayerTable {
    /// Interpolated `s`, `t` at `z`; `false` if `z` lies outside the table.
    #[inline]
    fn eval(&self, z: f64, s: &mut [f64], t: &mut [f64]) -> bool {
        let u = (z - self.lo) * self.inv_h;
        if !(u >= 0.0 && u < (self.nodes - 1) as f64) {
            return false;
        }
        let i = u as usize;
        let f = u - i as f64;
        let f2 = f * f;
        let f3 = f2 * f;
        let h00 = 2.0 * f3 - 3.0 * f2 + 1.0;
        let h10 = (f3 - 2.0 * f2 + f) * self.h;
        let h01 = -2.0 * f3 + 3.0 * f2;
        let h11 = (f3 - f2) * self.h;
        let stride = 4 * self.b_len;
        let p = &self.data[i * stride..i * stride + stride];
        let q = &self.data[(i + 1) * stride..(i + 1) * stride + stride];
        for j in 0..self.b_len {
            let (p, q) = (&p[4 * j..4 * j + 4], &q[4 * j..4 * j + 4]);
            s[j] = h00 * p[0] + h10 * p[1] + h01 * q[0] + h11 * q[1];
            t[j] = h00 * p[2] + h10 * p[3] + h01 * q[2] + h11 * q[3];
        }
        true
    }
}

/// The kind of training that produced a model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ModelKind {
    /// This project's modified SDS-EF (trajectory / latent losses, hand-written gradients).
    Sdsef,
    /// The earlier velocity baseline: the original SDS-EF's velocity loss on this project's
    /// flow. No longer trained (`lasa bench --method sdsef-velocity` runs the public SDS-EF
    /// rebuilt, [`super::reference_ef`]); models saved with it still load.
    SdsefVelocity,
}

/// Where the training data came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DataInfo {
    /// Shape name (file stem for LASA).
    pub name: String,
    /// Source file.
    pub path: String,
    /// Number of demonstrations used.
    pub demos: usize,
    /// Samples per demonstration used for training (after downsampling).
    pub samples_used: usize,
    /// Bounding box of the demonstrations in data units: `[min per axis, max per axis]`.
    pub bbox_min: Vec<f64>,
    pub bbox_max: Vec<f64>,
    /// Mean demonstration duration, s.
    pub duration_s: f64,
}

/// The JSON sidecar of a saved model: everything besides the tensors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelMeta {
    pub format_version: u32,
    pub kind: ModelKind,
    pub flow: FlowConfig,
    /// Goal in data units; the model works relative to it.
    pub goal: Vec<f64>,
    /// Data units per normalised unit.
    pub scale: f64,
    /// Latent convergence rate, 1/s.
    pub alpha: f64,
    /// Latent offset of the finite-time law ([`super::latent_scale`]); 0 (and absent in
    /// older sidecars): eq. (4) as in the paper.
    #[serde(default)]
    pub latent_offset: f64,
    /// The local correction in front of `G` ([`super::correction`]; absent: none, as in
    /// older sidecars).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub correction: Option<super::correction::LocalCorrection>,
    pub data: DataInfo,
    /// Training settings and outcome (loss name, steps, seconds...), free-form.
    pub training: serde_json::Value,
}

/// A trained motion model: `G` plus normalisation and `alpha`, in data units.
#[derive(Debug, Clone)]
pub struct MotionModel {
    pub flow: Flow,
    pub meta: ModelMeta,
    pub(crate) fast: Option<FastTables>,
}

impl MotionModel {
    /// Wraps a trained flow; builds the inference tables over the data's bounding box
    /// (plus 50 %) and the demonstrations.
    pub fn new(flow: Flow, meta: ModelMeta) -> Self {
        let mut model = Self {
            flow,
            meta,
            fast: None,
        };
        model.rebuild_tables();
        model
    }

    /// Rebuilds the inference tables (call after changing `flow.theta`).
    pub fn rebuild_tables(&mut self) {
        let d = self.flow.dim();
        if self.flow.layers.iter().all(|l| l.a_len != 1) {
            self.fast = None;
            return;
        }
        // A 33^d grid (capped) over the bounding box plus 50 %, normalised.
        let n: usize = if d == 2 { 33 } else { 9 };
        let mut region = Vec::new();
        let total = n.pow(d as u32);
        for idx in 0..total {
            let mut rem = idx;
            for a in 0..d {
                let i = rem % n;
                rem /= n;
                let (lo, hi) = (self.meta.data.bbox_min[a], self.meta.data.bbox_max[a]);
                let span = hi - lo;
                let v = lo - 0.5 * span + 2.0 * span * i as f64 / (n - 1) as f64;
                region.push((v - self.meta.goal[a]) / self.meta.scale);
            }
        }
        let mut fast = FastTables::build(&self.flow, &region);
        fast.correction = self
            .meta
            .correction
            .as_ref()
            .and_then(super::correction::CorrectionTable::build);
        self.fast = Some(fast);
    }

    /// Dimension.
    pub fn dim(&self) -> usize {
        self.flow.dim()
    }

    /// The goal in data units.
    pub fn goal(&self) -> &[f64] {
        &self.meta.goal
    }

    /// The local correction `L` (or with `inverse`, `L^{-1}`) in place on normalised `z`:
    /// through its table when the inference tables have one, else exactly; nothing without
    /// a correction.
    fn apply_correction(&self, z: &mut [f64], inverse: bool) {
        let table = self.fast.as_ref().and_then(|f| f.correction.as_ref());
        match (table, &self.meta.correction, inverse) {
            (Some(t), _, false) => t.forward(z),
            (Some(t), _, true) => t.inverse(z),
            (None, Some(c), false) => c.forward(z),
            (None, Some(c), true) => c.inverse(z),
            (None, None, _) => {}
        }
    }

    fn st(&self, k: usize, za: &[f64], s: &mut [f64], t: &mut [f64]) {
        let l = &self.flow.layers[k];
        if let Some(Some(table)) = self.fast.as_ref().map(|f| &f.layers[k])
            && table.eval(za[0], s, t)
        {
            return;
        }
        self.flow.layer_st(l, za, s, t);
    }

    /// Rolls out from `start` (data units) at `times` (s): `x(t) = G^{-1}(G(x0) e^{-alpha t})`
    /// (eq. 5; with a latent offset, [`super::latent_scale`] in place of `e^{-alpha t}`), written row-major into `out` (`times.len() x dim`, data units). No allocation.
    pub fn generate(&self, start: &[f64], times: &[f64], out: &mut [f64]) {
        let d = self.dim();
        let mut x = [0.0; MAX_DIM];
        let mut y0 = [0.0; MAX_DIM];
        for a in 0..d {
            x[a] = start[a] - self.meta.goal[a];
        }
        self.to_latent(&x[..d], &mut y0[..d]);
        let mut y = [0.0; MAX_DIM];
        for (k, &t) in times.iter().enumerate() {
            self.latent_at(&y0[..d], t, &mut y[..d]);
            let row = &mut out[k * d..k * d + d];
            self.from_latent(&y[..d], row);
            for (r, g) in row.iter_mut().zip(&self.meta.goal) {
                *r += g;
            }
        }
    }

    /// The learned vector field at `x` (data units), written into `v` (data units per s):
    /// `xd = scale J_G(z)^{-1} yd`, `z = (x - goal) / scale`, `y = G(z)`, with the latent law
    /// `yd = -alpha (y + eps y / |y|)` (eq. 4 for `eps = 0`) that [`MotionModel::generate`]
    /// follows along its latent rays, so `generate`'s motions are the integral curves of
    /// this field. Exact `G` and Jacobian (no inference tables); 0 at the goal.
    pub fn velocity(&self, x: &[f64], v: &mut [f64]) {
        let d = self.dim();
        let mut z = [0.0; MAX_DIM];
        for a in 0..d {
            z[a] = (x[a] - self.meta.goal[a]) / self.meta.scale;
        }
        let mut jac = [0.0; MAX_DIM * MAX_DIM];
        let mut jac_l = [0.0; MAX_DIM * MAX_DIM];
        for a in 0..d {
            jac_l[a * d + a] = 1.0;
        }
        if let Some(c) = &self.meta.correction {
            let mut dz = [0.0; MAX_DIM];
            let mut dj = [0.0; MAX_DIM * MAX_DIM];
            c.displacement(&z[..d], &mut dz[..d], Some(&mut dj[..d * d]));
            for a in 0..d {
                z[a] += dz[a];
                for b in 0..d {
                    jac_l[a * d + b] += dj[a * d + b];
                }
            }
        }
        let mut jg = [0.0; MAX_DIM * MAX_DIM];
        self.flow.jacobian(&z[..d], &mut jg);
        for a in 0..d {
            for b in 0..d {
                jac[a * d + b] = (0..d).map(|k| jg[a * d + k] * jac_l[k * d + b]).sum();
            }
        }
        let mut y = z;
        self.flow.forward_point(&mut y[..d]);
        let r = y[..d].iter().map(|c| c * c).sum::<f64>().sqrt();
        if r == 0.0 {
            v[..d].fill(0.0);
            return;
        }
        let gain = -self.meta.alpha * (1.0 + self.meta.latent_offset.max(0.0) / r);
        let jacobian = nalgebra::DMatrix::from_row_slice(d, d, &jac[..d * d]);
        let latent_velocity = nalgebra::DVector::from_iterator(d, y[..d].iter().map(|c| gain * c));
        // G is a diffeomorphism (every coupling layer scales by exp(s) > 0), so J is regular.
        let zd = jacobian
            .lu()
            .solve(&latent_velocity)
            .unwrap_or_else(|| nalgebra::DVector::from_element(d, f64::NAN));
        for a in 0..d {
            v[a] = self.meta.scale * zd[a];
        }
    }

    /// Saves `model.safetensors` and `model.json` into `dir` (created if missing).
    pub fn save(&self, dir: &Path) -> Result<(), ModelError> {
        use candle_core::{Device, Tensor};
        let io = |path: &Path| {
            let path = path.to_owned();
            move |source| ModelError::Io { path, source }
        };
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let weights = dir.join(WEIGHTS_FILE);
        let mut tensors = std::collections::HashMap::new();
        let dev = Device::Cpu;
        let m = self.flow.config.features;
        let tensor = |v: &[f64], shape: &[usize]| {
            Tensor::from_slice(v, shape, &dev).expect("shape matches length")
        };
        for (k, l) in self.flow.layers.iter().enumerate() {
            let th = &self.flow.theta;
            tensors.insert(format!("layer{k}.freq"), tensor(&l.freq, &[m, l.a_len]));
            tensors.insert(format!("layer{k}.phase"), tensor(&l.phase, &[m]));
            tensors.insert(format!("layer{k}.gate"), tensor(&l.gate, &[m, l.a_len]));
            tensors.insert(
                format!("layer{k}.ws"),
                tensor(&th[l.ws_off..l.ws_off + l.ws_len()], &[m, l.b_len]),
            );
            tensors.insert(
                format!("layer{k}.wt"),
                tensor(
                    &th[l.wt_off..l.wt_off + l.wt_len()],
                    &[l.a_len * m, l.b_len],
                ),
            );
        }
        let tmp = dir.join(format!(".{WEIGHTS_FILE}.tmp-{}", std::process::id()));
        candle_core::safetensors::save(&tensors, &tmp).map_err(|source| ModelError::Weights {
            path: weights.clone(),
            source,
        })?;
        std::fs::rename(&tmp, &weights).map_err(io(&weights))?;
        let sidecar = dir.join(SIDECAR_FILE);
        let json = serde_json::to_vec_pretty(&self.meta).map_err(|source| ModelError::Json {
            path: sidecar.clone(),
            source,
        })?;
        crate::fsutil::write_atomic(&sidecar, &json).map_err(io(&sidecar))
    }

    /// Loads a model saved by [`MotionModel::save`], checking the format version and that
    /// every tensor matches the sidecar's architecture.
    pub fn load(dir: &Path) -> Result<Self, ModelError> {
        let sidecar = dir.join(SIDECAR_FILE);
        let meta = read_model_meta(&sidecar)?;
        check_model_meta(&meta, &sidecar)?;
        let flow = read_flow_weights(&dir.join(WEIGHTS_FILE), &meta)?;
        Ok(Self::new(flow, meta))
    }

    /// Loads a model and checks it was trained on `shape` (by name) in `dim` dimensions.
    pub fn load_for(dir: &Path, shape: &str, dim: usize) -> Result<Self, ModelError> {
        let model = Self::load(dir)?;
        let path = dir.join(SIDECAR_FILE);
        if model.dim() != dim {
            return Err(ModelError::Mismatch {
                path,
                what: "dimension",
                expected: dim.to_string(),
                found: model.dim().to_string(),
            });
        }
        if !model.meta.data.name.eq_ignore_ascii_case(shape) {
            return Err(ModelError::Mismatch {
                path,
                what: "shape",
                expected: shape.to_owned(),
                found: model.meta.data.name.clone(),
            });
        }
        Ok(model)
    }
}

/// The sidecar `model.json` at `sidecar`, its format version checked before the rest of
/// the schema (so an old or new file says so).
fn read_model_meta(sidecar: &Path) -> Result<ModelMeta, ModelError> {
    let text = std::fs::read(sidecar).map_err(|source| ModelError::Io {
        path: sidecar.to_path_buf(),
        source,
    })?;
    let raw: serde_json::Value =
        serde_json::from_slice(&text).map_err(|source| ModelError::Json {
            path: sidecar.to_path_buf(),
            source,
        })?;
    let found = raw
        .get("format_version")
        .and_then(serde_json::Value::as_u64)
        .unwrap_or(0) as u32;
    if found != FORMAT_VERSION {
        return Err(ModelError::FormatVersion {
            path: sidecar.to_path_buf(),
            found,
            expected: FORMAT_VERSION,
        });
    }
    let meta: ModelMeta = serde_json::from_value(raw).map_err(|source| ModelError::Json {
        path: sidecar.to_path_buf(),
        source,
    })?;
    Ok(meta)
}

/// The sidecar's values: a valid flow, the goal and the data box in its dimension, every
/// coordinate finite, a positive scale and rate, a non-negative latent offset.
fn check_model_meta(meta: &ModelMeta, sidecar: &Path) -> Result<(), ModelError> {
    meta.flow.validate()?;
    let d = meta.flow.dim;
    if meta.goal.len() != d || meta.data.bbox_min.len() != d || meta.data.bbox_max.len() != d {
        return Err(ModelError::Mismatch {
            path: sidecar.to_path_buf(),
            what: "dimension of goal / bounding box",
            expected: d.to_string(),
            found: meta.goal.len().to_string(),
        });
    }
    let coordinates = meta
        .goal
        .iter()
        .chain(&meta.data.bbox_min)
        .chain(&meta.data.bbox_max);
    if let Some(v) = coordinates.copied().find(|v| !v.is_finite()) {
        return Err(ModelError::BadConfig {
            field: "goal / data.bbox_min / data.bbox_max",
            value: format!("{}: {v}", sidecar.display()),
            reason: "every coordinate must be finite",
        });
    }
    if !(meta.scale.is_finite() && meta.scale > 0.0 && meta.alpha.is_finite() && meta.alpha > 0.0) {
        return Err(ModelError::BadConfig {
            field: "scale / alpha",
            value: format!("{} / {}", meta.scale, meta.alpha),
            reason: "must be finite and positive",
        });
    }
    if let Some(c) = &meta.correction
        && let Err(reason) = c.validate(d)
    {
        return Err(ModelError::BadConfig {
            field: "correction",
            value: sidecar.display().to_string(),
            reason,
        });
    }
    if !(meta.latent_offset.is_finite() && meta.latent_offset >= 0.0) {
        return Err(ModelError::BadConfig {
            field: "latent_offset",
            value: format!("{}: {}", sidecar.display(), meta.latent_offset),
            reason: "must be finite and >= 0",
        });
    }
    Ok(())
}

/// The flow of `meta`, its weights read from the safetensors file at `weights`, every
/// tensor checked for its name, shape and finiteness.
fn read_flow_weights(weights: &Path, meta: &ModelMeta) -> Result<Flow, ModelError> {
    let tensors =
        candle_core::safetensors::load(weights, &candle_core::Device::Cpu).map_err(|source| {
            ModelError::Weights {
                path: weights.to_path_buf(),
                source,
            }
        })?;
    let mut flow = Flow::new(meta.flow.clone())?;
    let m = meta.flow.features;
    let get = |name: String, shape: Vec<usize>| -> Result<Vec<f64>, ModelError> {
        let t = tensors
            .get(&name)
            .ok_or_else(|| ModelError::MissingTensor {
                path: weights.to_path_buf(),
                name: name.clone(),
            })?;
        if t.dims() != shape.as_slice() {
            return Err(ModelError::TensorShape {
                path: weights.to_path_buf(),
                name,
                expected: shape,
                found: t.dims().to_vec(),
            });
        }
        t.flatten_all()
            .and_then(|t| t.to_dtype(candle_core::DType::F64))
            .and_then(|t| t.to_vec1::<f64>())
            .map_err(|source| ModelError::Weights {
                path: weights.to_path_buf(),
                source,
            })
    };
    let expected_layers = meta.flow.layers;
    let extra = format!("layer{expected_layers}.ws");
    if tensors.contains_key(&extra) {
        return Err(ModelError::Mismatch {
            path: weights.to_path_buf(),
            what: "number of layers",
            expected: expected_layers.to_string(),
            found: format!("more than {expected_layers}"),
        });
    }
    let mut theta = std::mem::take(&mut flow.theta);
    for (k, l) in flow.layers.iter_mut().enumerate() {
        l.freq = get(format!("layer{k}.freq"), vec![m, l.a_len])?;
        l.phase = get(format!("layer{k}.phase"), vec![m])?;
        l.gate = get(format!("layer{k}.gate"), vec![m, l.a_len])?;
        let ws = get(format!("layer{k}.ws"), vec![m, l.b_len])?;
        let wt = get(format!("layer{k}.wt"), vec![l.a_len * m, l.b_len])?;
        theta[l.ws_off..l.ws_off + ws.len()].copy_from_slice(&ws);
        theta[l.wt_off..l.wt_off + wt.len()].copy_from_slice(&wt);
    }
    for (k, l) in flow.layers.iter().enumerate() {
        for (name, values) in [("freq", &l.freq), ("phase", &l.phase), ("gate", &l.gate)] {
            if let Some(i) = values.iter().position(|v| !v.is_finite()) {
                return Err(ModelError::BadConfig {
                    field: "weights",
                    value: format!(
                        "{}: layer{k}.{name} entry {i} = {}",
                        weights.display(),
                        values[i]
                    ),
                    reason: "every weight must be finite",
                });
            }
        }
    }
    if let Some(bad) = theta.iter().position(|v| !v.is_finite()) {
        return Err(ModelError::BadConfig {
            field: "weights",
            value: format!("entry {bad} = {}", theta[bad]),
            reason: "every weight must be finite",
        });
    }
    flow.theta = theta;
    Ok(flow)
}

impl LatentMotion for MotionModel {
    fn dim(&self) -> usize {
        self.flow.dim()
    }

    fn alpha(&self) -> f64 {
        self.meta.alpha
    }

    fn latent_offset(&self) -> f64 {
        self.meta.latent_offset
    }

    /// `y = G((x) / scale)`, `x` relative to the goal in data units.
    fn to_latent(&self, x: &[f64], y: &mut [f64]) {
        let d = self.dim();
        let inv = 1.0 / self.meta.scale;
        for a in 0..d {
            y[a] = x[a] * inv;
        }
        self.apply_correction(&mut y[..d], false);
        let mut s = [0.0; MAX_DIM];
        let mut t = [0.0; MAX_DIM];
        let mut za = [0.0; MAX_DIM];
        for (k, l) in self.flow.layers.iter().enumerate() {
            za[..l.a_len].copy_from_slice(&y[l.a_off..l.a_off + l.a_len]);
            self.st(k, &za[..l.a_len], &mut s, &mut t);
            l.step(y, &s, &t, false);
        }
    }

    /// `x = scale * G^{-1}(y)`, relative to the goal in data units.
    fn from_latent(&self, y: &[f64], x: &mut [f64]) {
        let d = self.dim();
        x[..d].copy_from_slice(&y[..d]);
        let mut s = [0.0; MAX_DIM];
        let mut t = [0.0; MAX_DIM];
        let mut za = [0.0; MAX_DIM];
        for (k, l) in self.flow.layers.iter().enumerate().rev() {
            za[..l.a_len].copy_from_slice(&x[l.a_off..l.a_off + l.a_len]);
            self.st(k, &za[..l.a_len], &mut s, &mut t);
            l.step(x, &s, &t, true);
        }
        self.apply_correction(&mut x[..d], true);
        for v in &mut x[..d] {
            *v *= self.meta.scale;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// A flow with random (not trained) weights, large enough to bend space visibly.
    pub(crate) fn random_flow(dim: usize, layers: usize, features: usize, seed: u64) -> Flow {
        let mut flow = Flow::new(FlowConfig {
            dim,
            layers,
            features,
            length_scale: 0.5,
            gate_length_scale: None,
            seed,
        })
        .unwrap();
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed + 100);
        for w in &mut flow.theta {
            *w = rng.random_range(-0.3..0.3);
        }
        flow
    }

    fn meta_for(flow: &Flow) -> ModelMeta {
        let d = flow.dim();
        ModelMeta {
            format_version: FORMAT_VERSION,
            kind: ModelKind::Sdsef,
            flow: flow.config.clone(),
            goal: vec![0.0; d],
            scale: 40.0,
            alpha: 2.0,
            latent_offset: 0.0,
            correction: None,
            data: DataInfo {
                name: "Angle".into(),
                path: "Angle.mat".into(),
                demos: 7,
                samples_used: 1000,
                bbox_min: vec![-40.0; d],
                bbox_max: vec![10.0; d],
                duration_s: 3.0,
            },
            training: serde_json::Value::Null,
        }
    }

    /// `model.velocity(x)` against central differences of `model.generate` about `t = 0`.
    fn assert_field_is_the_rollouts_derivative(model: &MotionModel, x: &[f64], label: &str) {
        let dim = model.dim();
        let h = 1e-5;
        let mut out = vec![0.0; 2 * dim];
        model.generate(x, &[-h, h], &mut out);
        let mut v = vec![0.0; dim];
        model.velocity(x, &mut v);
        for a in 0..dim {
            let fd = (out[dim + a] - out[a]) / (2.0 * h);
            assert!(
                (fd - v[a]).abs() <= 1e-5 * (1.0 + fd.abs()),
                "dim {dim} {label} axis {a}: {fd} vs {}",
                v[a]
            );
        }
    }

    /// The field is the time derivative of `generate` (central differences of the exact
    /// rollout, tables off), under eq. (4) and the finite-time law, in 2-D and 3-D.
    #[test]
    fn velocity_field_is_the_derivative_of_the_rollout() {
        for dim in [2, 3] {
            for eps in [0.0, 0.05] {
                let flow = random_flow(dim, 6, 32, 10 + dim as u64);
                let mut meta = meta_for(&flow);
                meta.goal = (0..dim).map(|a| 1.5 * a as f64 - 2.0).collect();
                meta.latent_offset = eps;
                let mut model = MotionModel::new(flow, meta);
                model.fast = None;
                let mut rng = rand::rngs::StdRng::seed_from_u64(3);
                for _ in 0..20 {
                    let x: Vec<f64> = (0..dim).map(|_| rng.random_range(-40.0..10.0)).collect();
                    assert_field_is_the_rollouts_derivative(&model, &x, &format!("eps {eps}"));
                }
                let mut v = vec![1.0; dim];
                let goal = model.meta.goal.clone();
                model.velocity(&goal, &mut v);
                assert!(v.iter().all(|c| *c == 0.0));
            }
        }
    }

    #[test]
    fn inverse_undoes_forward_on_random_points_in_2d_and_3d() {
        for dim in [2, 3] {
            let flow = random_flow(dim, 8, 64, dim as u64);
            let mut rng = rand::rngs::StdRng::seed_from_u64(1);
            for _ in 0..200 {
                let x: Vec<f64> = (0..dim).map(|_| rng.random_range(-2.0..2.0)).collect();
                let mut z = x.clone();
                flow.forward_point(&mut z);
                let moved: f64 = z.iter().zip(&x).map(|(a, b)| (a - b).abs()).sum();
                assert!(moved > 1e-3, "the random flow must not be the identity");
                flow.inverse_point(&mut z);
                for (a, b) in z.iter().zip(&x) {
                    assert!((a - b).abs() < 1e-10, "dim {dim}: {z:?} vs {x:?}");
                }
            }
            // Batched passes agree with the point passes.
            let xs: Vec<f64> = (0..10 * dim).map(|_| rng.random_range(-1.0..1.0)).collect();
            let mut batch = xs.clone();
            flow.forward_batch(&mut batch);
            for (k, p) in xs.chunks_exact(dim).enumerate() {
                let mut z = p.to_vec();
                flow.forward_point(&mut z);
                assert_eq!(&batch[k * dim..(k + 1) * dim], &z[..]);
            }
            flow.inverse_batch(&mut batch);
            for (a, b) in batch.iter().zip(&xs) {
                assert!((a - b).abs() < 1e-10);
            }
        }
    }

    #[test]
    fn the_goal_maps_to_the_latent_origin() {
        for dim in [2, 3] {
            let flow = random_flow(dim, 8, 64, 5);
            let mut z = vec![0.0; dim];
            flow.forward_point(&mut z);
            assert!(z.iter().all(|v| v.abs() < 1e-15), "G(0) = {z:?}");
        }
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        for dim in [2, 3] {
            let flow = random_flow(dim, 6, 32, 9);
            let x: Vec<f64> = (0..dim).map(|a| 0.3 - 0.2 * a as f64).collect();
            let mut jac = vec![0.0; dim * dim];
            flow.jacobian(&x, &mut jac);
            let h = 1e-6;
            for col in 0..dim {
                let (mut p, mut m) = (x.clone(), x.clone());
                p[col] += h;
                m[col] -= h;
                flow.forward_point(&mut p);
                flow.forward_point(&mut m);
                for row in 0..dim {
                    let fd = (p[row] - m[row]) / (2.0 * h);
                    assert!((fd - jac[row * dim + col]).abs() < 1e-6, "{fd} vs {jac:?}");
                }
            }
        }
    }

    #[test]
    fn inference_tables_agree_with_the_exact_flow() {
        let flow = random_flow(2, 8, 128, 3);
        let model = MotionModel::new(flow.clone(), meta_for(&flow));
        let mut rng = rand::rngs::StdRng::seed_from_u64(2);
        let mut worst: f64 = 0.0;
        for _ in 0..2000 {
            // In and well outside the table region (the latter uses the exact fallback).
            let x = [
                rng.random_range(-150.0..80.0),
                rng.random_range(-150.0..80.0),
            ];
            let mut y = [0.0; 2];
            model.to_latent(&x, &mut y);
            let mut exact = [x[0] / 40.0, x[1] / 40.0];
            flow.forward_point(&mut exact);
            let mut back = [0.0; 2];
            model.from_latent(&y, &mut back);
            for a in 0..2 {
                worst = worst.max((y[a] - exact[a]).abs());
                assert!((back[a] - x[a]).abs() < 1e-5, "{back:?} vs {x:?}");
            }
        }
        assert!(worst < 1e-7, "table error {worst}");
    }

    /// A random flow's local correction fitted to three bent synthetic demos (normalised,
    /// relative to the goal), in `dim` dimensions.
    fn corrected_model(dim: usize) -> MotionModel {
        let flow = random_flow(dim, 6, 32, 20 + dim as u64);
        let demos: Vec<Vec<f64>> = (0..3)
            .map(|n| {
                (0..200)
                    .flat_map(|k| {
                        let s = k as f64 / 199.0;
                        (0..dim)
                            .map(move |a| {
                                let start = -0.8 + 0.3 * n as f64 + 0.2 * a as f64;
                                (1.0 - s) * start + 0.1 * (std::f64::consts::PI * s).sin()
                            })
                            .collect::<Vec<_>>()
                    })
                    .collect()
            })
            .collect();
        let correction = super::super::correction::LocalCorrection::fit(
            &flow,
            &demos,
            0.1,
            super::super::correction::FADE,
            super::super::correction::CENTRE_STRIDE,
        );
        let mut meta = meta_for(&flow);
        meta.goal = (0..dim).map(|a| 1.5 * a as f64 - 2.0).collect();
        meta.correction = Some(correction);
        let mut model = MotionModel::new(flow, meta);
        model.fast = None;
        model
    }

    /// With a local correction the field is still the rollout's derivative, the goal
    /// still maps to the latent origin, the map still inverts, and the correction is saved
    /// with the model and checked when loaded.
    #[test]
    fn a_local_correction_keeps_the_field_the_rollouts_derivative_and_saves_with_the_model() {
        for dim in [2, 3] {
            let model = corrected_model(dim);
            let c = model.meta.correction.as_ref().unwrap();
            assert!(!c.is_empty());
            let bound = c.lipschitz_bound(60);
            assert!(bound <= 0.5 + 1e-9 && bound > 0.0, "{bound}");
            let mut rng = rand::rngs::StdRng::seed_from_u64(5);
            let mut moved: f64 = 0.0;
            for _ in 0..40 {
                // Within the demos' region (data units: goal + 40 x normalised).
                let x: Vec<f64> = (0..dim)
                    .map(|a| model.meta.goal[a] + 40.0 * rng.random_range(-0.8..0.2))
                    .collect();
                assert_field_is_the_rollouts_derivative(&model, &x, "corrected");
                let rel: Vec<f64> = (0..dim).map(|a| x[a] - model.meta.goal[a]).collect();
                let mut y = vec![0.0; dim];
                model.to_latent(&rel, &mut y);
                let mut back = vec![0.0; dim];
                model.from_latent(&y, &mut back);
                for a in 0..dim {
                    assert!(
                        (back[a] - rel[a]).abs() < 1e-9,
                        "dim {dim}: {back:?} vs {rel:?}"
                    );
                }
                let mut plain = rel.iter().map(|v| v / model.meta.scale).collect::<Vec<_>>();
                model.flow.forward_point(&mut plain);
                moved = moved.max(plain.iter().zip(&y).map(|(a, b)| (a - b).abs()).sum());
            }
            assert!(
                moved > 1e-4,
                "dim {dim}: the correction must move some points"
            );
            // With the inference tables (the correction's too, in 2-D) the rollouts stay
            // within 0.01 mm of the exact ones.
            let mut tabled = model.clone();
            tabled.rebuild_tables();
            assert_eq!(
                tabled.fast.as_ref().is_some_and(|f| f.correction.is_some()),
                dim == 2
            );
            let times: Vec<f64> = (0..100).map(|k| k as f64 * 0.03).collect();
            let start: Vec<f64> = (0..dim).map(|a| model.meta.goal[a] - 25.0).collect();
            let (mut a, mut b) = (vec![0.0; 100 * dim], vec![0.0; 100 * dim]);
            model.generate(&start, &times, &mut a);
            tabled.generate(&start, &times, &mut b);
            let gap = a
                .iter()
                .zip(&b)
                .map(|(p, q)| (p - q).abs())
                .fold(0.0, f64::max);
            assert!(gap < 0.01, "dim {dim}: {gap} mm");
            let mut y = vec![1.0; dim];
            model.to_latent(&vec![0.0; dim], &mut y);
            assert!(y.iter().all(|v| v.abs() < 1e-15), "{y:?}");

            let dir = crate::fsutil::scratch_dir("motion-model-correction").unwrap();
            model.save(&dir).unwrap();
            let back = MotionModel::load(&dir).unwrap();
            assert_eq!(back.meta, model.meta);
            // A correction that would not invert is refused, naming the file and field.
            let sidecar = dir.join(SIDECAR_FILE);
            let mut raw: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(&sidecar).unwrap()).unwrap();
            for r in raw["correction"]["residuals"].as_array_mut().unwrap() {
                *r = serde_json::json!(r.as_f64().unwrap() * 50.0);
            }
            std::fs::write(&sidecar, raw.to_string()).unwrap();
            let err = MotionModel::load(&dir).unwrap_err().to_string();
            assert!(
                err.contains("correction") && err.contains(SIDECAR_FILE),
                "{err}"
            );
            raw["correction"]["bandwidth"] = serde_json::json!(-1.0);
            std::fs::write(&sidecar, raw.to_string()).unwrap();
            let err = MotionModel::load(&dir).unwrap_err().to_string();
            assert!(err.contains("bandwidth"), "{err}");
        }
    }

    #[test]
    fn save_and_load_round_trip() {
        let flow = random_flow(2, 4, 16, 11);
        let model = MotionModel::new(flow.clone(), meta_for(&flow));
        let dir = crate::fsutil::scratch_dir("motion-model-save").unwrap();
        model.save(&dir).unwrap();
        let back = MotionModel::load(&dir).unwrap();
        assert_eq!(back.flow, model.flow);
        assert_eq!(back.meta, model.meta);
        let back = MotionModel::load_for(&dir, "angle", 2).unwrap();
        let times: Vec<f64> = (0..50).map(|k| k as f64 * 0.05).collect();
        let (mut a, mut b) = (vec![0.0; 100], vec![0.0; 100]);
        model.generate(&[-30.0, 5.0], &times, &mut a);
        back.generate(&[-30.0, 5.0], &times, &mut b);
        assert_eq!(a, b);
    }

    #[test]
    fn the_gate_length_scale_draws_only_the_gates_and_saves_with_the_model() {
        let config = |gate| FlowConfig {
            dim: 2,
            layers: 4,
            features: 16,
            length_scale: 0.8,
            gate_length_scale: gate,
            seed: 3,
        };
        // Absent (models saved before the field) is the one length scale, draw for draw.
        let one = Flow::new(config(None)).unwrap();
        assert_eq!(one.layers, Flow::new(config(Some(0.8))).unwrap().layers);
        // A sharper gate scale scales the gates and nothing else.
        let sharp = Flow::new(config(Some(0.2))).unwrap();
        for (a, b) in one.layers.iter().zip(&sharp.layers) {
            assert_eq!((&a.freq, &a.phase), (&b.freq, &b.phase));
            for (ga, gb) in a.gate.iter().zip(&b.gate) {
                assert!(
                    (gb - ga * 4.0).abs() <= 1e-12 * gb.abs().max(1.0),
                    "{ga} {gb}"
                );
            }
        }
        let model = MotionModel::new(sharp.clone(), meta_for(&sharp));
        let dir = crate::fsutil::scratch_dir("motion-model-gate-scale").unwrap();
        model.save(&dir).unwrap();
        assert_eq!(MotionModel::load(&dir).unwrap().flow, sharp);
        for bad in [0.0, -1.0, f64::NAN] {
            let err = Flow::new(config(Some(bad))).unwrap_err().to_string();
            assert!(err.contains("gate_length_scale"), "{err}");
        }
    }

    #[test]
    fn loading_a_mismatched_model_is_a_clear_error() {
        let flow = random_flow(2, 4, 16, 11);
        let model = MotionModel::new(flow.clone(), meta_for(&flow));
        let dir = crate::fsutil::scratch_dir("motion-model-mismatch").unwrap();
        model.save(&dir).unwrap();
        let err = MotionModel::load_for(&dir, "Sine", 2).unwrap_err();
        assert!(
            matches!(err, ModelError::Mismatch { what: "shape", .. }),
            "{err}"
        );
        assert!(err.to_string().contains("Angle") && err.to_string().contains("Sine"));
        let err = MotionModel::load_for(&dir, "Angle", 3).unwrap_err();
        assert!(
            matches!(
                err,
                ModelError::Mismatch {
                    what: "dimension",
                    ..
                }
            ),
            "{err}"
        );

        // Another format version.
        let sidecar = dir.join(SIDECAR_FILE);
        let text = std::fs::read_to_string(&sidecar).unwrap();
        let mut json: serde_json::Value = serde_json::from_str(&text).unwrap();
        json["format_version"] = 99.into();
        std::fs::write(&sidecar, json.to_string()).unwrap();
        let err = MotionModel::load(&dir).unwrap_err();
        assert!(
            matches!(err, ModelError::FormatVersion { found: 99, .. }),
            "{err}"
        );

        // A sidecar claiming another architecture than the weights.
        json["format_version"] = FORMAT_VERSION.into();
        json["flow"]["features"] = 32.into();
        std::fs::write(&sidecar, json.to_string()).unwrap();
        let err = MotionModel::load(&dir).unwrap_err();
        assert!(matches!(err, ModelError::TensorShape { .. }), "{err}");
        json["flow"]["features"] = 16.into();
        json["flow"]["layers"] = 3.into();
        std::fs::write(&sidecar, json.to_string()).unwrap();
        let err = MotionModel::load(&dir).unwrap_err();
        assert!(matches!(err, ModelError::Mismatch { .. }), "{err}");

        // Missing and garbage files.
        std::fs::write(&sidecar, "{not json").unwrap();
        assert!(matches!(
            MotionModel::load(&dir).unwrap_err(),
            ModelError::Json { .. }
        ));
        let empty = crate::fsutil::scratch_dir("motion-model-empty").unwrap();
        assert!(matches!(
            MotionModel::load(&empty).unwrap_err(),
            ModelError::Io { .. }
        ));
    }
}
