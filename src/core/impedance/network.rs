//! The stiffness encoder and the encoder-decoder (sec. 3.3), trained with a hand-written
//! forward/backward pass and AdamW.
//!
//! Encoder: three linear layers (32 hidden units, ReLU after the first two) from the
//! standardised input `(x, xd, f_e)` to the `d(d+1)/2` entries of a lower-triangular `L`:
//! `L_ii = c softplus(o_ii)`, `L_ij = c o_ij`, `K = L L^T + eps I` (SPD by construction),
//! with `c = sqrt(stiffness_scale)` fixed from the data so that the initial `K` is about
//! `stiffness_scale * I`.
//!
//! Decoder: the interaction model, `f_c = K (x_r - x) - zeta sqrtm(K) xd` (eq. 2 with
//! `K_v = zeta sqrtm(K)`); `sqrtm` is the 2-D closed form or 3-D Newton-Schulz of
//! [`super::spd::sqrtm_fixed`], differentiated through the Lyapunov equation
//! ([`super::spd::sqrtm_backward`]).
//!
//! Training is full batch in f64 on nalgebra matrices: for networks this small a candle
//! step is dominated by per-op overhead (docs/method.md#training-speed). The gradients
//! are checked against
//! candle autograd in [`super::candle_model`]. Everything is seeded and single-threaded,
//! so a run is bit-for-bit repeatable.

use std::time::Instant;

use nalgebra::allocator::Allocator;
use nalgebra::{DMatrix, DVector, DefaultAllocator, Dim, OMatrix, OVector, SMatrix, SVector};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use super::demo::{DemoError, Demonstration, require_2d_or_3d, validate};
use super::spd::{sqrtm_backward, sqrtm_fixed};

/// Hidden units per layer (the paper's 32).
pub const HIDDEN: usize = 32;

/// Errors of building or training a stiffness network.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum NetworkError {
    #[error(transparent)]
    Demo(#[from] DemoError),
    #[error("training option `{field}`: {reason}")]
    BadOption {
        field: &'static str,
        reason: &'static str,
    },
    #[error("{labels} stiffness labels given for demonstrations of up to {steps} samples")]
    LabelCount { labels: usize, steps: usize },
    #[error("singular data: {what} has zero variance in dimension {dim}")]
    Singular { what: &'static str, dim: usize },
    #[error("training diverged: the loss became non-finite at step {step}")]
    Diverged { step: usize },
}

/// Weights of the three-layer MLP: `o = W3 relu(W2 relu(W1 u + b1) + b2) + b3`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MlpWeights {
    pub w1: DMatrix<f64>,
    pub b1: DVector<f64>,
    pub w2: DMatrix<f64>,
    pub b2: DVector<f64>,
    pub w3: DMatrix<f64>,
    pub b3: DVector<f64>,
}

impl MlpWeights {
    /// PyTorch's default `Linear` initialisation, `U(-1/sqrt(fan_in), 1/sqrt(fan_in))`,
    /// seeded; the output layer is shrunk by `output_gain` so the net starts near its
    /// bias, and the diagonal biases start at `softplus^-1(1)`.
    fn init(inputs: usize, outputs: usize, dim: usize, seed: u64, output_gain: f64) -> Self {
        let mut rng = StdRng::seed_from_u64(seed);
        let mut uniform = |rows: usize, cols: usize, fan_in: usize| {
            let bound = 1.0 / (fan_in as f64).sqrt();
            DMatrix::from_fn(rows, cols, |_, _| rng.random_range(-bound..bound))
        };
        let w1 = uniform(HIDDEN, inputs, inputs);
        let b1 = uniform(HIDDEN, 1, inputs).column(0).into_owned();
        let w2 = uniform(HIDDEN, HIDDEN, HIDDEN);
        let b2 = uniform(HIDDEN, 1, HIDDEN).column(0).into_owned();
        let w3 = uniform(outputs, HIDDEN, HIDDEN) * output_gain;
        let mut b3 = DVector::zeros(outputs);
        for (p, (i, j)) in lower_triangle(dim).enumerate() {
            if i == j {
                b3[p] = (std::f64::consts::E - 1.0).ln();
            }
        }
        Self {
            w1,
            b1,
            w2,
            b2,
            w3,
            b3,
        }
    }

    fn slices_mut(&mut self) -> [&mut [f64]; 6] {
        [
            self.w1.as_mut_slice(),
            self.b1.as_mut_slice(),
            self.w2.as_mut_slice(),
            self.b2.as_mut_slice(),
            self.w3.as_mut_slice(),
            self.b3.as_mut_slice(),
        ]
    }

    fn zeros_like(&self) -> Self {
        Self {
            w1: DMatrix::zeros(self.w1.nrows(), self.w1.ncols()),
            b1: DVector::zeros(self.b1.len()),
            w2: DMatrix::zeros(self.w2.nrows(), self.w2.ncols()),
            b2: DVector::zeros(self.b2.len()),
            w3: DMatrix::zeros(self.w3.nrows(), self.w3.ncols()),
            b3: DVector::zeros(self.b3.len()),
        }
    }
}

/// `(row, column)` of the lower triangle, row by row: `(0,0), (1,0), (1,1), (2,0), ...`,
/// the order of the encoder's outputs.
pub fn lower_triangle(dim: usize) -> impl Iterator<Item = (usize, usize)> {
    (0..dim).flat_map(|i| (0..=i).map(move |j| (i, j)))
}

/// Numerically stable `ln(1 + e^x)`.
pub fn softplus(x: f64) -> f64 {
    x.max(0.0) + (-x.abs()).exp().ln_1p()
}

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// Which decoder a network was trained with (stored with the weights).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NetworkKind {
    /// Trained on stiffness labels ("convex optimisation plus encoder").
    Encoder,
    /// Trained end to end on the control force.
    EncoderDecoder,
}

/// A trained stiffness network: encoder weights, input standardisation and the decoder's
/// constants. Serialisable; [`super::realtime`] evaluates it allocation-free.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StiffnessNet {
    pub kind: NetworkKind,
    /// 2 or 3.
    pub dim: usize,
    pub mlp: MlpWeights,
    /// Standardisation of the `3 dim` inputs: `u = (input - mean) / scale`.
    pub input_mean: Vec<f64>,
    pub input_scale: Vec<f64>,
    /// `c^2` in `L = c (softplus diag, raw off-diagonal)`.
    pub stiffness_scale: f64,
    /// Lower bound added to `K` (`K = L L^T + eps I`).
    pub eps: f64,
    /// Damping ratio of the decoder, `K_v = zeta sqrtm(K)`.
    pub zeta: f64,
}

/// The activations `(h1, h2, o)` of [`encoder_forward`] on `N` columns.
pub type EncoderActivations<H, O, N> = (OMatrix<f64, H, N>, OMatrix<f64, H, N>, OMatrix<f64, O, N>);

/// The encoder's three layers on the columns of `u` (standardised inputs, `3 D x N`):
/// `h1 = relu(W1 u + b1)`, `h2 = relu(W2 h1 + b2)`, `o = W3 h2 + b3`, returned as
/// `(h1, h2, o)`. The one definition of the MLP: generic over nalgebra's dimensions, so the
/// trainer runs it on its dynamic batch and [`super::realtime`] on one fixed-size column
/// (the products are nalgebra's for each storage, so each path rounds as it always did).
#[inline(always)]
pub fn encoder_forward<I: Dim, H: Dim, O: Dim, N: Dim>(
    w1: &OMatrix<f64, H, I>,
    b1: &OVector<f64, H>,
    w2: &OMatrix<f64, H, H>,
    b2: &OVector<f64, H>,
    w3: &OMatrix<f64, O, H>,
    b3: &OVector<f64, O>,
    u: &OMatrix<f64, I, N>,
) -> EncoderActivations<H, O, N>
where
    DefaultAllocator: Allocator<H, I>
        + Allocator<H>
        + Allocator<H, H>
        + Allocator<O, H>
        + Allocator<O>
        + Allocator<I, N>
        + Allocator<H, N>
        + Allocator<O, N>,
{
    let mut h1 = w1 * u;
    add_bias(&mut h1, b1, true);
    let mut h2 = w2 * &h1;
    add_bias(&mut h2, b2, true);
    let mut o = w3 * &h2;
    add_bias(&mut o, b3, false);
    (h1, h2, o)
}

/// `z + b` on every column of `z` in place, then `relu` if asked (fused: a separate `map`
/// costs the real-time evaluator 15 % more instructions).
#[inline(always)]
fn add_bias<R: Dim, N: Dim>(z: &mut OMatrix<f64, R, N>, b: &OVector<f64, R>, relu: bool)
where
    DefaultAllocator: Allocator<R, N> + Allocator<R>,
{
    let b = b.as_slice();
    for col in z.as_mut_slice().chunks_exact_mut(b.len()) {
        for (v, bias) in col.iter_mut().zip(b) {
            let sum = *v + bias;
            *v = if relu { sum.max(0.0) } else { sum };
        }
    }
}

/// Forward pass of the head for one sample: raw outputs `o` to `(L, K)`.
pub fn head_forward<const D: usize>(
    o: &[f64],
    c: f64,
    eps: f64,
) -> (SMatrix<f64, D, D>, SMatrix<f64, D, D>) {
    let mut l = SMatrix::<f64, D, D>::zeros();
    let mut p = 0;
    for i in 0..D {
        for j in 0..=i {
            l[(i, j)] = if i == j { c * softplus(o[p]) } else { c * o[p] };
            p += 1;
        }
    }
    let k = l * l.transpose() + SMatrix::<f64, D, D>::identity() * eps;
    (l, k)
}

/// The decoder for one sample: `(f_c, sqrtm K)` with `f_c = K d - zeta sqrtm(K) xd`.
pub fn decoder_forward<const D: usize>(
    k: &SMatrix<f64, D, D>,
    d: &SVector<f64, D>,
    xd: &SVector<f64, D>,
    zeta: f64,
) -> (SVector<f64, D>, SMatrix<f64, D, D>) {
    let s = sqrtm_fixed(k);
    (k * d - s * xd * zeta, s)
}

/// Backward pass of the head: gradient with respect to `K` to gradient with respect to `o`.
fn head_backward<const D: usize>(
    o: &[f64],
    c: f64,
    l: &SMatrix<f64, D, D>,
    gk: &SMatrix<f64, D, D>,
    go: &mut [f64],
) {
    let gl = (gk + gk.transpose()) * l;
    let mut p = 0;
    for i in 0..D {
        for j in 0..=i {
            go[p] = if i == j {
                gl[(i, j)] * c * sigmoid(o[p])
            } else {
                gl[(i, j)] * c
            };
            p += 1;
        }
    }
}

/// The training targets of one sample.
#[derive(Debug, Clone)]
enum Targets {
    /// Stiffness labels, column-major `D x D` per sample.
    Labels(Vec<f64>),
    /// Displacement `x_r - x`, velocity and control force per sample (each `D` values)
    /// and the per-dimension variance of the control force.
    ControlForce {
        d: Vec<f64>,
        xd: Vec<f64>,
        f_c: Vec<f64>,
        variance: Vec<f64>,
        /// [`TrainOptions::isotropy_prior`].
        isotropy_prior: f64,
    },
}

/// Options of training.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainOptions {
    /// Full-batch AdamW steps.
    pub steps: usize,
    /// Peak learning rate (cosine decay to `learning_rate * final_lr_fraction`).
    pub learning_rate: f64,
    pub final_lr_fraction: f64,
    /// Decoupled weight decay on the weight matrices (not the biases).
    pub weight_decay: f64,
    pub seed: u64,
    /// `K >= eps I`.
    pub eps: f64,
    /// Damping ratio of the decoder (encoder-decoder only).
    pub zeta: f64,
    /// Weight of a prior pulling `K` toward the isotropic stiffness that best explains the
    /// data, `w mean ||K - k_iso I||^2 / k_iso^2`, added to the force loss
    /// (encoder-decoder only; 0 = none). Where the data excite a direction the force loss
    /// decides; where they do not (across a near-straight path, say), the stiffness stays
    /// near `k_iso` instead of wherever the initialisation and weight decay leave it.
    pub isotropy_prior: f64,
    /// Record the loss every this many steps.
    pub log_every: usize,
}

impl Default for TrainOptions {
    fn default() -> Self {
        Self {
            steps: 3000,
            learning_rate: 3e-3,
            final_lr_fraction: 0.01,
            weight_decay: 1e-4,
            seed: 0,
            eps: 1e-3,
            zeta: 2.0,
            isotropy_prior: 0.0,
            log_every: 10,
        }
    }
}

/// What training produced besides the network.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TrainReport {
    /// `(step, loss)` every `log_every` steps and at the end. Loss: the mean squared
    /// Frobenius error over `stiffness_scale^2` (encoder) or the control-force MSE over
    /// its variance, averaged over dimensions (encoder-decoder).
    pub loss_curve: Vec<(usize, f64)>,
    pub final_loss: f64,
    pub seconds: f64,
    pub samples: usize,
}

/// The stacked training set: standardised inputs (`3 D x N`) and targets.
struct Batch {
    inputs: DMatrix<f64>,
    targets: Targets,
}

impl StiffnessNet {
    /// Raw encoder outputs for a batch of standardised inputs (`3 D x N`), with the
    /// pre-activations needed by the backward pass.
    fn forward_batch(&self, u: &DMatrix<f64>) -> (DMatrix<f64>, DMatrix<f64>, DMatrix<f64>) {
        let mlp = &self.mlp;
        encoder_forward(&mlp.w1, &mlp.b1, &mlp.w2, &mlp.b2, &mlp.w3, &mlp.b3, u)
    }

    /// Standardised input of one raw `(x, xd, f_e)` row.
    pub fn standardise(&self, input: &[f64]) -> Vec<f64> {
        input
            .iter()
            .zip(&self.input_mean)
            .zip(&self.input_scale)
            .map(|((v, m), s)| (v - m) / s)
            .collect()
    }

    /// Stiffness for one raw input `(x, xd, f_e)` (allocating; for batch evaluation).
    pub fn stiffness(&self, input: &[f64]) -> DMatrix<f64> {
        let u = DMatrix::from_column_slice(input.len(), 1, &self.standardise(input));
        let (_, _, o) = self.forward_batch(&u);
        let c = self.stiffness_scale.sqrt();
        match self.dim {
            2 => DMatrix::from_column_slice(
                2,
                2,
                head_forward::<2>(o.as_slice(), c, self.eps).1.as_slice(),
            ),
            _ => DMatrix::from_column_slice(
                3,
                3,
                head_forward::<3>(o.as_slice(), c, self.eps).1.as_slice(),
            ),
        }
    }

    /// Control force of the decoder, `K (x_r - x) - zeta sqrtm(K) xd`, and `K` for
    /// sample `k` of `demo`.
    pub fn control_force(&self, demo: &Demonstration, k: usize) -> (DVector<f64>, DMatrix<f64>) {
        let stiffness = self.stiffness(&demo.input(k));
        let d = demo.displacement(k);
        let f = match self.dim {
            2 => {
                let kk = SMatrix::<f64, 2, 2>::from_column_slice(stiffness.as_slice());
                let (f, _) = decoder_forward(
                    &kk,
                    &SVector::<f64, 2>::from_column_slice(d.as_slice()),
                    &SVector::<f64, 2>::from_column_slice(demo.xd[k].as_slice()),
                    self.zeta,
                );
                DVector::from_column_slice(f.as_slice())
            }
            _ => {
                let kk = SMatrix::<f64, 3, 3>::from_column_slice(stiffness.as_slice());
                let (f, _) = decoder_forward(
                    &kk,
                    &SVector::<f64, 3>::from_column_slice(d.as_slice()),
                    &SVector::<f64, 3>::from_column_slice(demo.xd[k].as_slice()),
                    self.zeta,
                );
                DVector::from_column_slice(f.as_slice())
            }
        };
        (f, stiffness)
    }

    /// Loss and (optionally) its gradient with respect to every weight on a batch.
    fn loss_and_gradient(&self, batch: &Batch, want_gradient: bool) -> (f64, Option<MlpWeights>) {
        match self.dim {
            2 => self.loss_and_gradient_dim::<2>(batch, want_gradient),
            _ => self.loss_and_gradient_dim::<3>(batch, want_gradient),
        }
    }

    fn loss_and_gradient_dim<const D: usize>(
        &self,
        batch: &Batch,
        want_gradient: bool,
    ) -> (f64, Option<MlpWeights>) {
        let u = &batch.inputs;
        let n = u.ncols();
        let (h1, h2, o) = self.forward_batch(u);
        let m = o.nrows();
        let c = self.stiffness_scale.sqrt();
        let mut go = DMatrix::zeros(m, n);
        let mut loss = 0.0;
        for s in 0..n {
            let os = o.column(s);
            let os = os.as_slice();
            let (l, k) = head_forward::<D>(os, c, self.eps);
            let gk = match &batch.targets {
                Targets::Labels(labels) => {
                    let target = SMatrix::<f64, D, D>::from_column_slice(
                        &labels[s * D * D..(s + 1) * D * D],
                    );
                    let norm = 1.0 / (self.stiffness_scale * self.stiffness_scale * n as f64);
                    let e = k - target;
                    loss += e.norm_squared() * norm;
                    e * (2.0 * norm)
                }
                Targets::ControlForce {
                    d,
                    xd,
                    f_c,
                    variance,
                    isotropy_prior,
                } => {
                    let ds = SVector::<f64, D>::from_column_slice(&d[s * D..(s + 1) * D]);
                    let vs = SVector::<f64, D>::from_column_slice(&xd[s * D..(s + 1) * D]);
                    let fs = SVector::<f64, D>::from_column_slice(&f_c[s * D..(s + 1) * D]);
                    let (f, sq) = decoder_forward(&k, &ds, &vs, self.zeta);
                    let mut gf = SVector::<f64, D>::zeros();
                    for i in 0..D {
                        let w = 1.0 / (variance[i] * D as f64 * n as f64);
                        let e = f[i] - fs[i];
                        loss += e * e * w;
                        gf[i] = 2.0 * e * w;
                    }
                    let gs = gf * vs.transpose() * (-self.zeta);
                    let mut gk = gf * ds.transpose() + sqrtm_backward(&sq, &gs);
                    if *isotropy_prior > 0.0 {
                        let k_iso = self.stiffness_scale;
                        let w = isotropy_prior / (k_iso * k_iso * n as f64);
                        let e = k - SMatrix::<f64, D, D>::identity() * k_iso;
                        loss += e.norm_squared() * w;
                        gk += e * (2.0 * w);
                    }
                    gk
                }
            };
            if want_gradient {
                let mut col = [0.0; 6];
                head_backward::<D>(os, c, &l, &gk, &mut col[..m]);
                go.column_mut(s).copy_from_slice(&col[..m]);
            }
        }
        if !want_gradient {
            return (loss, None);
        }
        let mut grad = self.mlp.zeros_like();
        grad.w3 = &go * h2.transpose();
        grad.b3 = go.column_sum();
        let mut g2 = self.mlp.w3.transpose() * &go;
        g2.zip_apply(&h2, |g, h| {
            if h <= 0.0 {
                *g = 0.0
            }
        });
        grad.w2 = &g2 * h1.transpose();
        grad.b2 = g2.column_sum();
        let mut g1 = self.mlp.w2.transpose() * &g2;
        g1.zip_apply(&h1, |g, h| {
            if h <= 0.0 {
                *g = 0.0
            }
        });
        grad.w1 = &g1 * u.transpose();
        grad.b1 = g1.column_sum();
        (loss, Some(grad))
    }
}

/// Stacks the raw inputs and fits the standardisation (a constant column keeps scale 1).
fn standardised_inputs(demos: &[Demonstration], dim: usize) -> (DMatrix<f64>, Vec<f64>, Vec<f64>) {
    let n: usize = demos.iter().map(Demonstration::len).sum();
    let mut raw = DMatrix::zeros(3 * dim, n);
    let mut col = 0;
    for demo in demos {
        for k in 0..demo.len() {
            raw.column_mut(col).copy_from_slice(&demo.input(k));
            col += 1;
        }
    }
    let mean: Vec<f64> = raw.row_iter().map(|r| r.mean()).collect();
    let scale: Vec<f64> = raw
        .row_iter()
        .zip(&mean)
        .map(|(r, m)| {
            let sd = (r.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / n as f64).sqrt();
            if sd > 1e-12 { sd } else { 1.0 }
        })
        .collect();
    for mut c in raw.column_iter_mut() {
        for i in 0..c.len() {
            c[i] = (c[i] - mean[i]) / scale[i];
        }
    }
    (raw, mean, scale)
}

fn check_options(options: &TrainOptions) -> Result<(), NetworkError> {
    let bad = |field, reason| Err(NetworkError::BadOption { field, reason });
    if options.steps == 0 {
        return bad("steps", "must be at least 1");
    }
    if !(options.learning_rate > 0.0 && options.learning_rate.is_finite()) {
        return bad("learning_rate", "must be positive and finite");
    }
    if !(options.final_lr_fraction > 0.0 && options.final_lr_fraction <= 1.0) {
        return bad("final_lr_fraction", "must be in (0, 1]");
    }
    if !(options.weight_decay >= 0.0 && options.weight_decay.is_finite()) {
        return bad("weight_decay", "must be finite and >= 0");
    }
    if !(options.eps >= 0.0 && options.eps.is_finite()) {
        return bad("eps", "must be finite and >= 0");
    }
    if !(options.zeta >= 0.0 && options.zeta.is_finite()) {
        return bad("zeta", "must be finite and >= 0");
    }
    if !(options.isotropy_prior >= 0.0 && options.isotropy_prior.is_finite()) {
        return bad("isotropy_prior", "must be finite and >= 0");
    }
    Ok(())
}

/// Full-batch AdamW (`beta = (0.9, 0.999)`, decoupled decay on weight matrices) with a
/// cosine learning-rate decay.
fn train(
    mut net: StiffnessNet,
    batch: &Batch,
    options: &TrainOptions,
) -> Result<(StiffnessNet, TrainReport), NetworkError> {
    let start = Instant::now();
    let (beta1, beta2, adam_eps): (f64, f64, f64) = (0.9, 0.999, 1e-8);
    let mut m = net.mlp.zeros_like();
    let mut v = net.mlp.zeros_like();
    let mut curve = Vec::new();
    for step in 0..options.steps {
        let (l, grad) = net.loss_and_gradient(batch, true);
        if !l.is_finite() {
            return Err(NetworkError::Diverged { step });
        }
        if step % options.log_every.max(1) == 0 {
            curve.push((step, l));
        }
        let Some(mut grad) = grad else {
            unreachable!("gradient requested")
        };
        let progress = step as f64 / options.steps as f64;
        let floor = options.final_lr_fraction;
        let lr = options.learning_rate
            * (floor + (1.0 - floor) * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos()));
        let t = (step + 1) as i32;
        let (c1, c2) = (1.0 - beta1.powi(t), 1.0 - beta2.powi(t));
        let decays = [true, false, true, false, true, false];
        for (((w, g), (mm, vv)), decay) in net
            .mlp
            .slices_mut()
            .into_iter()
            .zip(grad.slices_mut())
            .zip(m.slices_mut().into_iter().zip(v.slices_mut()))
            .zip(decays)
        {
            for i in 0..w.len() {
                mm[i] = beta1 * mm[i] + (1.0 - beta1) * g[i];
                vv[i] = beta2 * vv[i] + (1.0 - beta2) * g[i] * g[i];
                if decay {
                    w[i] -= lr * options.weight_decay * w[i];
                }
                w[i] -= lr * (mm[i] / c1) / ((vv[i] / c2).sqrt() + adam_eps);
            }
        }
    }
    let (final_loss, _) = net.loss_and_gradient(batch, false);
    if !final_loss.is_finite() {
        return Err(NetworkError::Diverged {
            step: options.steps,
        });
    }
    curve.push((options.steps, final_loss));
    let report = TrainReport {
        loss_curve: curve,
        final_loss,
        seconds: start.elapsed().as_secs_f64(),
        samples: batch.inputs.ncols(),
    };
    Ok((net, report))
}

fn new_net(
    kind: NetworkKind,
    dim: usize,
    mean: Vec<f64>,
    scale: Vec<f64>,
    stiffness_scale: f64,
    options: &TrainOptions,
) -> StiffnessNet {
    let outputs = dim * (dim + 1) / 2;
    StiffnessNet {
        kind,
        dim,
        mlp: MlpWeights::init(3 * dim, outputs, dim, options.seed, 0.1),
        input_mean: mean,
        input_scale: scale,
        stiffness_scale,
        eps: options.eps,
        zeta: options.zeta,
    }
}

/// "Convex optimisation plus encoder": trains the encoder on per-step stiffness labels
/// (`labels[t]` for step `t` of every demonstration). The decoder constants (`zeta`)
/// are stored but the encoder is meant to be used with the damping the labels assumed.
pub fn train_encoder(
    demos: &[Demonstration],
    labels: &[DMatrix<f64>],
    options: &TrainOptions,
) -> Result<(StiffnessNet, TrainReport), NetworkError> {
    check_options(options)?;
    let dim = validate(demos, 2)?;
    require_2d_or_3d(dim)?;
    let steps = demos.iter().map(Demonstration::len).max().unwrap_or(0);
    if labels.len() < steps
        || labels
            .iter()
            .any(|k| k.nrows() != dim || k.ncols() != dim || k.iter().any(|v| !v.is_finite()))
    {
        return Err(NetworkError::LabelCount {
            labels: labels.len(),
            steps,
        });
    }
    let (inputs, mean, scale) = standardised_inputs(demos, dim);
    let mut flat = Vec::with_capacity(inputs.ncols() * dim * dim);
    let mut trace = 0.0;
    for demo in demos {
        for label in labels.iter().take(demo.len()) {
            flat.extend_from_slice(label.as_slice());
            trace += label.trace();
        }
    }
    let stiffness_scale = (trace / (inputs.ncols() * dim) as f64).max(options.eps.max(1e-9));
    let net = new_net(
        NetworkKind::Encoder,
        dim,
        mean,
        scale,
        stiffness_scale,
        options,
    );
    train(
        net,
        &Batch {
            inputs,
            targets: Targets::Labels(flat),
        },
        options,
    )
}

/// The best isotropic stiffness `k I` for the decoder, `f_c ~ k d - zeta sqrt(k) xd`, by
/// a log-spaced search refined by golden sections: the scale of the encoder-decoder's
/// initial stiffness.
pub fn isotropic_stiffness(d: &[f64], xd: &[f64], f_c: &[f64], zeta: f64) -> f64 {
    let cost = |log_k: f64| {
        let k = log_k.exp();
        d.iter()
            .zip(xd)
            .zip(f_c)
            .map(|((d, v), f)| (k * d - zeta * k.sqrt() * v - f).powi(2))
            .sum::<f64>()
    };
    let grid: Vec<f64> = (0..=120)
        .map(|i| (1e-3f64).ln() + (1e9f64).ln() * i as f64 / 120.0)
        .collect();
    let best = grid
        .iter()
        .copied()
        .min_by(|a, b| cost(*a).total_cmp(&cost(*b)))
        .unwrap_or(0.0);
    let step = grid[1] - grid[0];
    let (mut a, mut b) = (best - step, best + step);
    let g = 0.5 * (5f64.sqrt() - 1.0);
    for _ in 0..60 {
        let (c, e) = (b - g * (b - a), a + g * (b - a));
        if cost(c) < cost(e) { b = e } else { a = c }
    }
    (0.5 * (a + b)).exp()
}

/// The encoder-decoder: trains the encoder end to end through the decoder on the control
/// force `f_c = xdd - f_e`, with no stiffness labels.
pub fn train_encoder_decoder(
    demos: &[Demonstration],
    options: &TrainOptions,
) -> Result<(StiffnessNet, TrainReport), NetworkError> {
    check_options(options)?;
    let dim = validate(demos, 2)?;
    require_2d_or_3d(dim)?;
    let (inputs, mean, scale) = standardised_inputs(demos, dim);
    let n = inputs.ncols();
    let (mut d, mut xd, mut f_c) = (
        Vec::with_capacity(n * dim),
        Vec::with_capacity(n * dim),
        Vec::with_capacity(n * dim),
    );
    for demo in demos {
        for k in 0..demo.len() {
            d.extend_from_slice(demo.displacement(k).as_slice());
            xd.extend_from_slice(demo.xd[k].as_slice());
            f_c.extend_from_slice(demo.control_force(k).as_slice());
        }
    }
    let mut variance = vec![0.0; dim];
    for (i, var) in variance.iter_mut().enumerate() {
        let mean = f_c.iter().skip(i).step_by(dim).sum::<f64>() / n as f64;
        *var = f_c
            .iter()
            .skip(i)
            .step_by(dim)
            .map(|v| (v - mean).powi(2))
            .sum::<f64>()
            / n as f64;
        if var.is_nan() || *var <= 1e-12 {
            return Err(NetworkError::Singular {
                what: "the control force xdd - f_e",
                dim: i,
            });
        }
        let spread = d.iter().skip(i).step_by(dim).map(|v| v * v).sum::<f64>();
        if spread.is_nan() || spread <= 1e-24 {
            return Err(NetworkError::Singular {
                what: "the displacement x_r - x",
                dim: i,
            });
        }
    }
    let stiffness_scale =
        isotropic_stiffness(&d, &xd, &f_c, options.zeta).max(options.eps.max(1e-9));
    let net = new_net(
        NetworkKind::EncoderDecoder,
        dim,
        mean,
        scale,
        stiffness_scale,
        options,
    );
    train(
        net,
        &Batch {
            inputs,
            targets: Targets::ControlForce {
                d,
                xd,
                f_c,
                variance,
                isotropy_prior: options.isotropy_prior,
            },
        },
        options,
    )
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::impedance::synthetic::{SyntheticConfig, SyntheticSet};

    /// A small set for gradient checks: a few samples of the synthetic data.
    pub(crate) fn small_set(dim: usize) -> Vec<Demonstration> {
        let set = SyntheticSet::generate(&SyntheticConfig {
            dim,
            steps: 12,
            ..Default::default()
        })
        .unwrap();
        set.train[..2].to_vec()
    }

    /// Loss and gradient of a freshly initialised network on a small batch, for both
    /// objectives (used by the candle cross-check too).
    pub(crate) fn loss_and_gradient_for(
        net: &StiffnessNet,
        demos: &[Demonstration],
        labels: Option<&[DMatrix<f64>]>,
        isotropy_prior: f64,
    ) -> (f64, MlpWeights) {
        let dim = net.dim;
        let (inputs, _, _) = standardised_inputs(demos, dim);
        let targets = match labels {
            Some(labels) => Targets::Labels(
                demos
                    .iter()
                    .flat_map(|d| {
                        labels
                            .iter()
                            .take(d.len())
                            .flat_map(|k| k.as_slice().to_vec())
                    })
                    .collect(),
            ),
            None => {
                let collect = |f: &dyn Fn(&Demonstration, usize) -> DVector<f64>| -> Vec<f64> {
                    demos
                        .iter()
                        .flat_map(|demo| {
                            (0..demo.len())
                                .flat_map(|k| f(demo, k).as_slice().to_vec())
                                .collect::<Vec<_>>()
                        })
                        .collect()
                };
                let f_c = collect(&|demo, k| demo.control_force(k));
                Targets::ControlForce {
                    d: collect(&|demo, k| demo.displacement(k)),
                    xd: collect(&|demo, k| demo.xd[k].clone()),
                    variance: (0..dim).map(|i| 1.0 + i as f64).collect(),
                    f_c,
                    isotropy_prior,
                }
            }
        };
        let (loss, grad) = net.loss_and_gradient(&Batch { inputs, targets }, true);
        (loss, grad.unwrap())
    }

    pub(crate) fn random_net(
        kind: NetworkKind,
        dim: usize,
        demos: &[Demonstration],
        seed: u64,
    ) -> StiffnessNet {
        let (_, mean, scale) = standardised_inputs(demos, dim);
        let options = TrainOptions {
            seed,
            zeta: 1.3,
            eps: 0.01,
            ..Default::default()
        };
        let mut net = new_net(kind, dim, mean, scale, 4.0, &options);
        // Full-size output layer so the head's off-diagonals matter.
        net.mlp = MlpWeights::init(3 * dim, dim * (dim + 1) / 2, dim, seed, 1.0);
        net
    }

    #[test]
    fn gradient_matches_finite_differences() {
        for dim in [2, 3] {
            let demos = small_set(dim);
            let labels: Vec<DMatrix<f64>> = (0..12)
                .map(|t| DMatrix::identity(dim, dim) * (3.0 + t as f64 * 0.1))
                .collect();
            for use_labels in [true, false] {
                let net = random_net(NetworkKind::Encoder, dim, &demos, 7);
                let labels_opt = use_labels.then_some(labels.as_slice());
                // The force loss is checked with the isotropy prior on, so its gradient is too.
                let prior = if use_labels { 0.0 } else { 0.3 };
                let (_, mut grad) = loss_and_gradient_for(&net, &demos, labels_opt, prior);
                let h = 1e-6;
                let mut probe = net.clone();
                let blocks = grad.slices_mut();
                for (b, g) in blocks.into_iter().enumerate() {
                    for i in [0, g.len() / 2, g.len() - 1] {
                        let original = probe.mlp.slices_mut()[b][i];
                        probe.mlp.slices_mut()[b][i] = original + h;
                        let (lp, _) = loss_and_gradient_for(&probe, &demos, labels_opt, prior);
                        probe.mlp.slices_mut()[b][i] = original - h;
                        let (lm, _) = loss_and_gradient_for(&probe, &demos, labels_opt, prior);
                        probe.mlp.slices_mut()[b][i] = original;
                        let fd = (lp - lm) / (2.0 * h);
                        assert!(
                            (fd - g[i]).abs() < 1e-6 * (1.0 + fd.abs()),
                            "dim {dim} labels {use_labels} block {b}[{i}]: fd {fd} vs {}",
                            g[i]
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn training_is_seeded_and_fits() {
        let set = SyntheticSet::generate(&SyntheticConfig {
            steps: 60,
            ..Default::default()
        })
        .unwrap();
        let options = TrainOptions {
            steps: 300,
            ..Default::default()
        };
        let (a, ra) = train_encoder_decoder(&set.train, &options).unwrap();
        let (b, rb) = train_encoder_decoder(&set.train, &options).unwrap();
        assert_eq!(a, b);
        assert_eq!(ra.final_loss, rb.final_loss);
        let first = ra.loss_curve[0].1;
        assert!(ra.final_loss < 0.2 * first, "{first} -> {}", ra.final_loss);
        for demo in &set.train {
            let (_, k) = a.control_force(demo, 30);
            assert!(k.symmetric_eigen().eigenvalues.min() >= options.eps * 0.999);
        }
    }

    #[test]
    fn bad_input_is_an_error() {
        let set = SyntheticSet::generate(&SyntheticConfig {
            steps: 20,
            ..Default::default()
        })
        .unwrap();
        let options = TrainOptions {
            steps: 5,
            ..Default::default()
        };
        let mut zero = set.train.clone();
        for demo in &mut zero {
            for k in 0..demo.len() {
                demo.xdd[k] = demo.f_e[k].clone();
            }
        }
        assert!(matches!(
            train_encoder_decoder(&zero, &options),
            Err(NetworkError::Singular { .. })
        ));
        let mut nan = set.train.clone();
        nan[1].x[3][0] = f64::INFINITY;
        assert!(matches!(
            train_encoder_decoder(&nan, &options),
            Err(NetworkError::Demo(DemoError::NonFinite { .. }))
        ));
        assert!(matches!(
            train_encoder(&set.train, &[], &options),
            Err(NetworkError::LabelCount { .. })
        ));
        let short: Vec<_> = set
            .train
            .iter()
            .map(|d| Demonstration {
                x: d.x[..1].to_vec(),
                xd: d.xd[..1].to_vec(),
                xdd: d.xdd[..1].to_vec(),
                f_e: d.f_e[..1].to_vec(),
                x_r: d.x_r[..1].to_vec(),
            })
            .collect();
        assert!(matches!(
            train_encoder_decoder(&short, &options),
            Err(NetworkError::Demo(DemoError::TooFewSamples { .. }))
        ));
        let bad = TrainOptions {
            learning_rate: -1.0,
            ..options
        };
        assert!(matches!(
            train_encoder_decoder(&set.train, &bad),
            Err(NetworkError::BadOption {
                field: "learning_rate",
                ..
            })
        ));
    }
}
