//! The velocity loss of SDS-EF on this project's flow: the model `lasa train / reproduce /
//! figures --method sdsef-velocity` save and modulate.
//!
//! The public reference itself (its data pipeline, RFF `t` nets, learned speed network and
//! Euler rollout) is rebuilt in [`super::reference_ef`], and that is what `lasa bench
//! --method sdsef-velocity` runs and what the README's baseline figures are. This module
//! keeps the reference's loss and optimiser settings (SmoothL1 on velocities `J_G(x)^{-1}
//! (-alpha G(x))`, full batch, data downsampled x4, 10 coupling layers x 200 random
//! features, length scale 0.45, Adam lr 1e-4, gradient clipped to norm 0.1, the best epoch
//! kept with patience 250) on the same network type as the modified model (swish `t` nets,
//! `G(0) = 0`), so that the result is a [`MotionModel`] with a closed-form rollout that the
//! modulation (via points, obstacles) works on. It is therefore not the reference: its latent
//! law is eq. (4) with `e^{-alpha T} = 1e-3` instead of a learned speed, its data are neither
//! smoothed nor trimmed, one scale serves both axes (`x / (2 max |x - goal|)`, keeping the
//! goal at the origin), and the epochs are capped at 2000 ([`DEFAULT_EPOCHS`]). On GShape it
//! is 14 x the reference's DTW (issue 15), which is why the bench no longer uses it.
//!
//! The gradient is hand-written ([`VelocityEngine`]: the Jacobian carried forward as two
//! tangents through the layers, inverted in closed form, then reverse mode through all of
//! it, f64 on two threads, the feature loops vectorised with AVX2 where available), 20-33 ms
//! per epoch on the 2-core machine (10 x 200 features, 1750 samples); the candle autograd
//! graph of the same loss ([`reference::velocity_loss`], [`BaselineGradient::Candle`]) is
//! kept as the reference the tests check it against. 2-D only (the closed-form 2x2 inverse).

use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};

use super::coupling::{
    FastMath, LayerRec, coupling_backward, coupling_forward, solve_transposed_with_tangents,
    solve_with_tangents,
};
use super::model::{Flow, FlowConfig, ModelKind, ModelMeta, MotionModel};
use super::train::{Demos, TrainError, TrainReport};

/// How the baseline's gradient is computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BaselineGradient {
    /// [`VelocityEngine`]: hand-written reverse mode, f64, on [`BaselineConfig::threads`].
    #[default]
    Analytic,
    /// candle autograd through [`reference::velocity_loss`] (f64): the slow reference.
    Candle,
}

/// Settings of the velocity baseline; `Default` is the reference's, with the epoch cap.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BaselineConfig {
    pub flow: FlowConfig,
    pub epochs: usize,
    pub lr: f64,
    /// Keep every `stride`-th sample (reference: 4).
    pub stride: usize,
    pub end_ratio: f64,
    #[serde(default)]
    pub gradient: BaselineGradient,
    /// Worker threads of the analytic gradient.
    #[serde(default = "default_threads")]
    pub threads: usize,
    /// The gradient is scaled down to at most this Euclidean norm before each step, as
    /// the reference's `clip_grad_norm_(..., 0.1)` (0 = no clipping).
    #[serde(default = "default_clip")]
    pub clip_grad_norm: f64,
    /// Keep the weights of the epoch with the lowest loss, and stop after this many
    /// epochs without a new lowest, as the reference (`stop_threshold = 250`); 0 = keep the
    /// last epoch's weights and run all epochs.
    #[serde(default = "default_patience")]
    pub patience: usize,
}

fn default_clip() -> f64 {
    0.1
}

fn default_patience() -> usize {
    250
}

fn default_threads() -> usize {
    2
}

impl Default for BaselineConfig {
    fn default() -> Self {
        Self {
            flow: FlowConfig {
                dim: 2,
                layers: 10,
                features: 200,
                length_scale: 0.45,
                seed: 0,
            },
            epochs: DEFAULT_EPOCHS,
            lr: 1e-4,
            stride: 4,
            end_ratio: 1e-3,
            gradient: BaselineGradient::Analytic,
            threads: default_threads(),
            clip_grad_norm: default_clip(),
            patience: default_patience(),
        }
    }
}

/// Epoch cap of [`BaselineConfig::default`] (see the module documentation).
pub const DEFAULT_EPOCHS: usize = 2000;

/// Scratch of one worker: gradient accumulator and the per-sample tape.
struct Workspace {
    grad: Vec<f64>,
    recs: Vec<LayerRec>,
    /// Per layer `4 m`: `cos`, `sin * freq`, `sigmoid`, `sigmoid' * gate` of the features.
    feats: Vec<f64>,
}

/// The hand-written velocity loss and its gradient (f64, 2-D): forward tangent propagation
/// of the Jacobian through the layers, closed-form 2x2 inverse, SmoothL1, then reverse mode
/// through all of it. The same loss as the candle graph [`reference::velocity_loss`]
/// (checked in the tests); workspaces are allocated once and reused every epoch.
pub struct VelocityEngine {
    /// Positions and velocities, row-major `n x 2`, normalised units.
    x: Vec<f64>,
    v: Vec<f64>,
    alpha: f64,
    workspaces: Vec<Workspace>,
    /// Run the AVX2 build of the per-sample kernel (same results, faster).
    avx2: bool,
}

impl VelocityEngine {
    /// An engine for `flow` (2-D) on samples `x`, `v` (row-major `n x 2`), `threads` workers.
    pub fn new(flow: &Flow, x: Vec<f64>, v: Vec<f64>, alpha: f64, threads: usize) -> Self {
        assert_eq!(flow.dim(), 2, "the velocity engine is 2-D");
        assert_eq!(x.len(), v.len());
        let n = x.len() / 2;
        let threads = threads.clamp(1, n.max(1));
        let m = flow.config.features;
        let workspaces = (0..threads)
            .map(|_| Workspace {
                grad: vec![0.0; flow.theta.len()],
                recs: vec![LayerRec::default(); flow.layers.len()],
                feats: vec![0.0; 4 * m * flow.layers.len()],
            })
            .collect();
        Self {
            x,
            v,
            alpha,
            workspaces,
            avx2: have_avx2(),
        }
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.x.len() / 2
    }

    /// True without samples.
    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }

    /// The velocity loss (SmoothL1, mean over samples and axes) at `flow.theta`, and its
    /// gradient written to `grad`. Deterministic for a given number of threads.
    pub fn loss_and_grad(&mut self, flow: &Flow, grad: &mut [f64]) -> f64 {
        let n = self.len();
        let chunk = n.div_ceil(self.workspaces.len()).max(1);
        let inv = 1.0 / (2 * n) as f64;
        let alpha = self.alpha;
        let (x, v) = (&self.x, &self.v);
        let avx2 = self.avx2;
        let losses: Vec<f64> = std::thread::scope(|scope| {
            let handles: Vec<_> = self
                .workspaces
                .iter_mut()
                .enumerate()
                .map(|(w, ws)| {
                    let lo = (w * chunk).min(n);
                    let hi = ((w + 1) * chunk).min(n);
                    let (xs, vs) = (&x[2 * lo..2 * hi], &v[2 * lo..2 * hi]);
                    scope.spawn(move || {
                        ws.grad.fill(0.0);
                        let mut loss = 0.0;
                        for (xp, vp) in xs.chunks_exact(2).zip(vs.chunks_exact(2)) {
                            loss += sample_dispatch(avx2, flow, ws, xp, vp, alpha, inv);
                        }
                        loss
                    })
                })
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().expect("velocity gradient worker"))
                .collect()
        });
        grad.fill(0.0);
        for ws in &self.workspaces {
            for (a, b) in grad.iter_mut().zip(&ws.grad) {
                *a += b;
            }
        }
        losses.iter().sum()
    }
}

/// [`sample_loss_grad`] compiled for AVX2 (the feature loops run four lanes wide). Rust
/// never contracts to FMA, so the results are bit-identical to the baseline build.
///
/// # Safety
/// The CPU must support AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn sample_loss_grad_avx2(
    flow: &Flow,
    ws: &mut Workspace,
    x: &[f64],
    v: &[f64],
    alpha: f64,
    inv: f64,
) -> f64 {
    sample_loss_grad(flow, ws, x, v, alpha, inv)
}

/// [`sample_loss_grad`], in its AVX2 build if `avx2` (from [`have_avx2`]).
#[inline]
fn sample_dispatch(
    avx2: bool,
    flow: &Flow,
    ws: &mut Workspace,
    x: &[f64],
    v: &[f64],
    alpha: f64,
    inv: f64,
) -> f64 {
    #[cfg(target_arch = "x86_64")]
    if avx2 {
        // SAFETY: `avx2` comes from `have_avx2`, true only if the CPU has AVX2.
        return unsafe { sample_loss_grad_avx2(flow, ws, x, v, alpha, inv) };
    }
    let _ = avx2;
    sample_loss_grad(flow, ws, x, v, alpha, inv)
}

/// Whether [`sample_loss_grad_avx2`] may run here.
pub(super) fn have_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Loss of one sample (already divided by `2 n` through `inv`), gradient added to
/// `ws.grad`.
#[inline(always)]
fn sample_loss_grad(
    flow: &Flow,
    ws: &mut Workspace,
    x: &[f64],
    v: &[f64],
    alpha: f64,
    inv: f64,
) -> f64 {
    let m = flow.config.features;
    let mut z = [x[0], x[1]];
    // Tangent e = column e of the Jacobian.
    let mut u = [[1.0, 0.0], [0.0, 1.0]];
    for (k, l) in flow.layers.iter().enumerate() {
        let (p, q) = (l.a_off, l.b_off);
        let feats = &mut ws.feats[4 * m * k..4 * m * (k + 1)];
        let (cs, rest) = feats.split_at_mut(m);
        let (sf, rest) = rest.split_at_mut(m);
        let (sg, hg) = rest.split_at_mut(m);
        let (za, zb) = (z[p], z[q]);
        let [s, sp, spp, t, tp, tpp] =
            l.st_derivatives_1d::<FastMath>(&flow.theta, za, cs, sf, sg, hg);
        let e = s.exp();
        ws.recs[k] = LayerRec {
            za,
            zb,
            ua: [u[0][p], u[1][p]],
            ub: [u[0][q], u[1][q]],
            e,
            sp,
            spp,
            tp,
            tpp,
        };
        coupling_forward(&mut z, &mut u, p, q, [e, sp, t, tp]);
    }
    // xd = J^{-1} (-alpha z).
    let xd = solve_with_tangents(&u, [-alpha * z[0], -alpha * z[1]]);
    let mut loss = 0.0;
    let mut g = [0.0; 2];
    for a in 0..2 {
        let r = xd[a] - v[a];
        let ar = r.abs();
        loss += if ar < 1.0 { 0.5 * r * r } else { ar - 0.5 };
        g[a] = r.clamp(-1.0, 1.0) * inv;
    }
    // lambda = J^{-T} g; dL/dJ = -lambda xd^T; dL/d(yd) = lambda.
    let lam = solve_transposed_with_tangents(&u, g);
    let mut gz = [-alpha * lam[0], -alpha * lam[1]];
    let mut gu = [
        [-lam[0] * xd[0], -lam[1] * xd[0]],
        [-lam[0] * xd[1], -lam[1] * xd[1]],
    ];
    for (k, l) in flow.layers.iter().enumerate().rev() {
        let (p, q) = (l.a_off, l.b_off);
        let r = ws.recs[k];
        let adjoints = coupling_backward(&r, p, q, &mut gz, &mut gu);
        let feats = &ws.feats[4 * m * k..4 * m * (k + 1)];
        let (cs, rest) = feats.split_at(m);
        let (sf, rest) = rest.split_at(m);
        let (sg, hg) = rest.split_at(m);
        let (gws, gwt) = {
            let (lo, hi) = ws.grad.split_at_mut(l.wt_off);
            (&mut lo[l.ws_off..l.ws_off + m], &mut hi[..m])
        };
        l.weight_grad_1d(r.za, [cs, sf, sg, hg], adjoints, gws, gwt);
    }
    loss * inv
}

/// candle graph of the velocity loss: the autograd reference of [`VelocityEngine`] (tests)
/// and the optional candle training path ([`BaselineGradient::Candle`]).
pub mod reference {
    use candle_core::{Result as CResult, Tensor};

    use super::super::model::Flow;
    pub use super::super::train::reference::{LayerConsts, consts};
    use super::super::train::reference::{join, layer_terms};

    /// The velocity loss (SmoothL1, mean over samples and axes) on a batch: positions `x`
    /// and velocities `v`, `n x 2`, normalised units, in the dtype of `theta`.
    pub fn velocity_loss(
        flow: &Flow,
        consts: &[LayerConsts],
        theta: &Tensor,
        x: &Tensor,
        v: &Tensor,
        alpha: f64,
    ) -> CResult<Tensor> {
        let n = x.dim(0)?;
        let dev = x.device();
        let c = flow.feature_scale();
        let one = Tensor::ones((n, 1), x.dtype(), dev)?;
        let zero = Tensor::zeros((n, 1), x.dtype(), dev)?;
        let mut z = x.clone();
        let mut tangents = [
            Tensor::cat(&[&one, &zero], 1)?,
            Tensor::cat(&[&zero, &one], 1)?,
        ];
        for (l, k) in flow.layers.iter().zip(consts) {
            let m = l.phase.len();
            let (al, bl) = (l.a_len, l.b_len);
            let ws = theta.narrow(0, l.ws_off, m * bl)?.reshape((m, bl))?;
            let wt = theta
                .narrow(0, l.wt_off, m * al * bl)?
                .reshape((al * m, bl))?;
            let za = z.narrow(1, l.a_off, al)?;
            let zb = z.narrow(1, l.b_off, bl)?;
            let terms = layer_terms(l, k, theta, &za)?;
            let (s, sig, t) = (terms.s, terms.sigmoid, terms.t);
            let sin = terms.arg.sin()?;
            let dsig = (&sig * sig.affine(-1.0, 1.0)?)?;
            let es = s.exp()?;
            for tan in tangents.iter_mut() {
                let va = tan.narrow(1, l.a_off, al)?;
                let vb = tan.narrow(1, l.b_off, bl)?;
                let ds = ((&sin * va.matmul(&k.freq_t)?)? * (-c))?.matmul(&ws)?;
                let dzeta = ((&dsig * va.matmul(&k.gate_t)?)?.broadcast_mul(&za)?
                    + sig.broadcast_mul(&va)?)?;
                let dt = (dzeta * c)?.matmul(&wt)?;
                let vb = ((&vb * &es)? + (((&zb * &es)? * ds)? + dt)?)?;
                *tan = join(l, va, vb)?;
            }
            let zb = ((&zb * &es)? + t)?;
            z = join(l, za, zb)?;
        }
        // J[r][e] = tangent_e[:, r]
        let col = |t: &Tensor, r: usize| t.narrow(1, r, 1);
        let (j00, j10) = (col(&tangents[0], 0)?, col(&tangents[0], 1)?);
        let (j01, j11) = (col(&tangents[1], 0)?, col(&tangents[1], 1)?);
        let det = ((&j00 * &j11)? - (&j01 * &j10)?)?;
        let yd = (z * (-alpha))?;
        let (yd0, yd1) = (col(&yd, 0)?, col(&yd, 1)?);
        let xd0 = (((&j11 * &yd0)? - (&j01 * &yd1)?)? / &det)?;
        let xd1 = (((&j00 * &yd1)? - (&j10 * &yd0)?)? / &det)?;
        let xd = Tensor::cat(&[xd0, xd1], 1)?;
        let r = (xd - v)?.abs()?;
        let small = r.clamp(0.0, 1.0)?;
        // SmoothL1 (beta 1): 0.5 min(r,1)^2 + (r - min(r,1))
        let l = ((small.sqr()? * 0.5)? + (r - &small)?)?;
        l.mean_all()
    }
}

/// The velocity baseline's options: a valid 2-D flow on 2-D demonstrations, 1-64
/// threads, a positive stride, epoch count and learning rate.
fn check_baseline_options(demos: &Demos, config: &BaselineConfig) -> Result<(), TrainError> {
    config.flow.validate()?;
    if demos.dim != 2 || config.flow.dim != 2 {
        return Err(TrainError::BadOption {
            field: "dim",
            value: demos.dim.to_string(),
            reason: "the velocity baseline inverts the Jacobian in closed form in 2-D only",
        });
    }
    if config.threads == 0 || config.threads > 64 || config.stride == 0 {
        return Err(TrainError::BadOption {
            field: "threads / stride",
            value: format!("{} / {}", config.threads, config.stride),
            reason: "threads must be between 1 and 64, stride positive",
        });
    }
    if config.epochs == 0 || !(config.lr.is_finite() && config.lr > 0.0) {
        return Err(TrainError::BadOption {
            field: "epochs / lr",
            value: format!("{} / {}", config.epochs, config.lr),
            reason: "must be positive",
        });
    }
    Ok(())
}

/// The sidecar of a velocity-baseline model trained on `demos` (rescaled) with `config`.
fn velocity_model_meta(
    demos: &Demos,
    config: &BaselineConfig,
    alpha: f64,
    final_loss: f64,
    seconds: f64,
) -> ModelMeta {
    let mut info = demos.info.clone();
    info.samples_used = demos
        .t
        .iter()
        .map(|t| t.len().div_ceil(config.stride))
        .max()
        .unwrap_or(0);
    ModelMeta {
        format_version: super::model::FORMAT_VERSION,
        kind: ModelKind::SdsefVelocity,
        flow: config.flow.clone(),
        goal: demos.goal.clone(),
        scale: demos.scale,
        alpha,
        latent_offset: 0.0,
        data: info,
        training: serde_json::json!({
            "config": config,
            "final_loss": final_loss,
            "seconds": seconds,
        }),
    }
}

/// Trains the velocity baseline on `demos` (2-D). `progress(epoch, loss)` after each epoch.
pub fn train_velocity(
    demos: &Demos,
    config: &BaselineConfig,
    mut progress: impl FnMut(usize, f64),
) -> Result<(MotionModel, TrainReport), TrainError> {
    check_baseline_options(demos, config)?;
    let started = Instant::now();
    let dev = Device::Cpu;
    // Rescale into [-0.5, 0.5].
    let mut demos = demos.clone();
    let factor = 0.5;
    for p in demos.pos.iter_mut().chain(demos.vel.iter_mut()) {
        for v in p.iter_mut() {
            *v *= factor;
        }
    }
    demos.scale /= factor;
    let alpha = demos.alpha_for(config.end_ratio);
    let mut flow = Flow::new(config.flow.clone())?;
    let samples = |data: &[Vec<f64>]| -> Vec<f64> {
        data.iter()
            .flat_map(|p| p.chunks_exact(2).step_by(config.stride).flatten())
            .copied()
            .collect()
    };
    let (xs, vs) = (samples(&demos.pos), samples(&demos.vel));
    let n = xs.len() / 2;
    let theta = Var::zeros(flow.theta.len(), DType::F64, &dev)?;
    let mut opt = AdamW::new(
        vec![theta.clone()],
        ParamsAdamW {
            lr: config.lr,
            weight_decay: 0.0,
            ..ParamsAdamW::default()
        },
    )?;
    let mut last = f64::NAN;
    let diverged = |epoch, loss: f64| TrainError::Diverged { step: epoch, loss };
    match config.gradient {
        BaselineGradient::Analytic => {
            let mut engine = VelocityEngine::new(&flow, xs, vs, alpha, config.threads);
            let mut grad = vec![0.0; flow.theta.len()];
            let mut best = (f64::INFINITY, 0usize, flow.theta.clone());
            for epoch in 0..config.epochs {
                last = engine.loss_and_grad(&flow, &mut grad);
                if !last.is_finite() || grad.iter().any(|g| !g.is_finite()) {
                    return Err(diverged(epoch, last));
                }
                if config.patience > 0 {
                    // The loss belongs to the weights before this step, as in the reference.
                    if last < best.0 {
                        best = (last, epoch, flow.theta.clone());
                    } else if epoch - best.1 >= config.patience {
                        break;
                    }
                }
                let norm = grad.iter().map(|g| g * g).sum::<f64>().sqrt();
                if config.clip_grad_norm > 0.0 && norm > config.clip_grad_norm {
                    let k = config.clip_grad_norm / norm;
                    grad.iter_mut().for_each(|g| *g *= k);
                }
                let mut store = candle_core::backprop::GradStore::default();
                store.insert(
                    theta.as_tensor(),
                    Tensor::from_slice(&grad, grad.len(), &dev)?,
                );
                opt.step(&store)?;
                flow.theta = theta.as_tensor().to_vec1()?;
                progress(epoch, last);
            }
            if config.patience > 0 && best.0.is_finite() {
                last = best.0;
                flow.theta = best.2;
            }
        }
        BaselineGradient::Candle => {
            let x = Tensor::from_vec(xs, (n, 2), &dev)?;
            let v = Tensor::from_vec(vs, (n, 2), &dev)?;
            let consts = reference::consts(&flow, DType::F64, &dev)?;
            for epoch in 0..config.epochs {
                let loss =
                    reference::velocity_loss(&flow, &consts, theta.as_tensor(), &x, &v, alpha)?;
                last = loss.to_scalar::<f64>()?;
                if !last.is_finite() {
                    return Err(diverged(epoch, last));
                }
                opt.backward_step(&loss)?;
                progress(epoch, last);
            }
            flow.theta = theta.as_tensor().to_vec1()?;
        }
    }
    let seconds = started.elapsed().as_secs_f64();
    let meta = velocity_model_meta(&demos, config, alpha, last, seconds);
    Ok((
        MotionModel::new(flow, meta),
        TrainReport {
            steps: config.epochs,
            final_loss: last,
            seconds,
            loss: "velocity".into(),
        },
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn random_flow(layers: usize, features: usize, seed: u64) -> Flow {
        let mut flow = Flow::new(FlowConfig {
            dim: 2,
            layers,
            features,
            length_scale: 0.45,
            seed,
        })
        .unwrap();
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed + 7);
        for w in &mut flow.theta {
            *w = rng.random_range(-0.15..0.15);
        }
        flow
    }

    /// Velocities `J_G(x)^{-1} (-alpha G(x))` through [`Flow::jacobian`], the independent
    /// forward reference.
    fn velocities(flow: &Flow, x: &[f64], alpha: f64) -> Vec<f64> {
        x.chunks_exact(2)
            .flat_map(|p| {
                let mut jac = [0.0; 4];
                flow.jacobian(p, &mut jac);
                let mut y = [p[0], p[1]];
                flow.forward_point(&mut y);
                let det = jac[0] * jac[3] - jac[1] * jac[2];
                let (y0, y1) = (-alpha * y[0], -alpha * y[1]);
                [
                    (jac[3] * y0 - jac[1] * y1) / det,
                    (jac[0] * y1 - jac[2] * y0) / det,
                ]
            })
            .collect()
    }

    /// Samples around the model's own velocities, off by up to +-2 so that both branches of
    /// SmoothL1 (|r| < 1 and |r| > 1) occur.
    fn samples(flow: &Flow, n: usize, alpha: f64, seed: u64) -> (Vec<f64>, Vec<f64>) {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let x: Vec<f64> = (0..2 * n).map(|_| rng.random_range(-0.5..0.5)).collect();
        let v: Vec<f64> = velocities(flow, &x, alpha)
            .iter()
            .map(|xd| xd + rng.random_range(-2.0..2.0))
            .collect();
        let xd = velocities(flow, &x, alpha);
        let big = xd.iter().zip(&v).filter(|(a, b)| (*a - *b).abs() > 1.0);
        let big = big.count();
        assert!(
            big > 0 && big < 2 * n,
            "{big} of {} residuals above 1",
            2 * n
        );
        (x, v)
    }

    fn candle_loss_grad(
        flow: &Flow,
        x: &[f64],
        v: &[f64],
        alpha: f64,
        dtype: DType,
    ) -> (f64, Vec<f64>) {
        let dev = Device::Cpu;
        let n = x.len() / 2;
        let theta = Var::from_tensor(
            &Tensor::from_slice(&flow.theta, flow.theta.len(), &dev)
                .unwrap()
                .to_dtype(dtype)
                .unwrap(),
        )
        .unwrap();
        let t = |d: &[f64]| {
            Tensor::from_slice(d, (n, 2), &dev)
                .unwrap()
                .to_dtype(dtype)
                .unwrap()
        };
        let consts = reference::consts(flow, dtype, &dev).unwrap();
        let loss = reference::velocity_loss(flow, &consts, theta.as_tensor(), &t(x), &t(v), alpha)
            .unwrap();
        let grads = loss.backward().unwrap();
        let g = grads
            .get(theta.as_tensor())
            .unwrap()
            .to_dtype(DType::F64)
            .unwrap()
            .to_vec1()
            .unwrap();
        let l = loss
            .to_dtype(DType::F64)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap();
        (l, g)
    }

    /// The hand-written loss and gradient against candle autograd of the same graph, in f64
    /// (tight) and in f32 (the original baseline's precision, loose), at a small and at the
    /// reference architecture, on one and on two threads; plus central finite differences.
    #[test]
    fn analytic_velocity_gradient_matches_candle_autograd() {
        for (layers, features, n, seed) in [(4, 24, 37, 1), (10, 200, 23, 2)] {
            let flow = random_flow(layers, features, seed);
            let alpha = 2.3;
            let (x, v) = samples(&flow, n, alpha, seed + 3);
            let mut grads = Vec::new();
            let mut losses = Vec::new();
            for threads in [1, 2] {
                let mut engine = VelocityEngine::new(&flow, x.clone(), v.clone(), alpha, threads);
                let mut grad = vec![0.0; flow.theta.len()];
                losses.push(engine.loss_and_grad(&flow, &mut grad));
                grads.push(grad);
            }
            let (loss, grad) = (losses[0], &grads[0]);
            assert!((losses[1] - loss).abs() < 1e-14 * loss.abs().max(1.0));
            let scale = grad.iter().fold(0.0f64, |m, g| m.max(g.abs()));
            assert!(scale > 1e-4, "gradient {scale}");
            for (a, b) in grads[1].iter().zip(grad) {
                assert!((a - b).abs() < 1e-13 * scale);
            }

            let (l64, g64) = candle_loss_grad(&flow, &x, &v, alpha, DType::F64);
            assert!((l64 - loss).abs() < 1e-12 * loss.abs(), "{l64} vs {loss}");
            let mut worst64 = 0.0f64;
            for (a, b) in grad.iter().zip(&g64) {
                worst64 = worst64.max((a - b).abs() / scale);
            }
            eprintln!("{layers}x{features}: worst |analytic - candle| / max|g|: f64 {worst64:.2e}");
            assert!(
                worst64 < 1e-10,
                "f64 candle: worst relative error {worst64}"
            );

            let (l32, g32) = candle_loss_grad(&flow, &x, &v, alpha, DType::F32);
            assert!((l32 - loss).abs() < 1e-4 * loss.abs(), "{l32} vs {loss}");
            let mut worst32 = 0.0f64;
            for (a, b) in grad.iter().zip(&g32) {
                worst32 = worst32.max((a - b).abs() / scale);
            }
            eprintln!("{layers}x{features}: worst |analytic - candle| / max|g|: f32 {worst32:.2e}");
            assert!(worst32 < 1e-3, "f32 candle: worst relative error {worst32}");

            let h = 1e-6;
            let mut engine = VelocityEngine::new(&flow, x.clone(), v.clone(), alpha, 1);
            let mut scratch = vec![0.0; flow.theta.len()];
            for i in (0..flow.theta.len()).step_by(flow.theta.len() / 40) {
                let mut f = flow.clone();
                f.theta[i] += h;
                let up = engine.loss_and_grad(&f, &mut scratch);
                f.theta[i] -= 2.0 * h;
                let down = engine.loss_and_grad(&f, &mut scratch);
                let fd = (up - down) / (2.0 * h);
                assert!(
                    (fd - grad[i]).abs() < 1e-6 * scale,
                    "theta[{i}]: finite difference {fd} vs {}",
                    grad[i]
                );
            }
        }
    }

    fn angle() -> Demos {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/lasa");
        let shape = crate::lasa::load_shape("Angle", &dir).unwrap();
        Demos::from_lasa(&shape, 1).unwrap()
    }

    /// Training with the analytic gradient is deterministic, lowers the loss, and follows
    /// the candle-autograd training step for step.
    #[test]
    fn analytic_training_is_deterministic_and_follows_candle() {
        let demos = angle();
        let config = BaselineConfig {
            flow: FlowConfig {
                layers: 4,
                features: 32,
                ..BaselineConfig::default().flow
            },
            epochs: 20,
            lr: 1e-3,
            // The candle path has neither clipping nor best-epoch selection.
            clip_grad_norm: 0.0,
            patience: 0,
            ..BaselineConfig::default()
        };
        let mut losses = Vec::new();
        let (a, _) = train_velocity(&demos, &config, |_, l| losses.push(l)).unwrap();
        let (b, _) = train_velocity(&demos, &config, |_, _| {}).unwrap();
        assert_eq!(a.flow.theta, b.flow.theta);
        assert!(losses[19] < losses[0], "{losses:?}");
        let candle = BaselineConfig {
            gradient: BaselineGradient::Candle,
            ..config.clone()
        };
        let mut candle_losses = Vec::new();
        let (c, _) = train_velocity(&demos, &candle, |_, l| candle_losses.push(l)).unwrap();
        for (x, y) in losses.iter().zip(&candle_losses) {
            assert!((x - y).abs() < 1e-9 * x.abs(), "{x} vs {y}");
        }
        for (x, y) in a.flow.theta.iter().zip(&c.flow.theta) {
            assert!((x - y).abs() < 1e-8, "{x} vs {y}");
        }
    }
}

/// Timing of the reference architecture (run by hand: `cargo test --release -p
/// impedance-lfd-core velocity_epoch_timing -- --ignored --nocapture`), `VELOCITY_EPOCHS`
/// epochs (default 50) on `VELOCITY_SHAPE` (default Angle), `VELOCITY_THREADS` (default 2).
#[cfg(test)]
mod timing {
    use super::*;

    #[test]
    #[ignore]
    fn velocity_epoch_timing() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/lasa");
        let name = std::env::var("VELOCITY_SHAPE").unwrap_or_else(|_| "Angle".into());
        let epochs = std::env::var("VELOCITY_EPOCHS")
            .map(|v| v.parse().unwrap())
            .unwrap_or(50);
        let shape = crate::lasa::load_shape(&name, &dir).unwrap();
        let demos = Demos::from_lasa(&shape, 1).unwrap();
        let threads = std::env::var("VELOCITY_THREADS")
            .map(|v| v.parse().unwrap())
            .unwrap_or(2);
        let config = BaselineConfig {
            epochs,
            threads,
            ..BaselineConfig::default()
        };
        let (model, report) = train_velocity(&demos, &config, |_, _| {}).unwrap();
        let scores = super::super::train::score_lasa(&model, &shape).unwrap();
        println!(
            "{name}: {epochs} epochs {:.2} s ({:.1} ms/epoch), loss {:.4e}, dtw {:.3} sea {:.1} conv {:.3}",
            report.seconds,
            1e3 * report.seconds / epochs as f64,
            report.final_loss,
            scores.dtw_mm,
            scores.sea_mm2,
            scores.converged_fraction
        );
    }

    /// What `impedance-lfd lasa bench --json` computes per shape, without the CLI binary
    /// (run by hand, `--ignored --nocapture`): `VELOCITY_BENCH_METHOD` (`sdsef-velocity`,
    /// default, or `sdsef`) on `VELOCITY_BENCH_SHAPES` (comma list, default all 30), one
    /// JSON line per shape in the bench's row format, `VELOCITY_EPOCHS` overriding the
    /// baseline's epochs.
    #[test]
    #[ignore]
    fn velocity_bench_rows() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/lasa");
        let method =
            std::env::var("VELOCITY_BENCH_METHOD").unwrap_or_else(|_| "sdsef-velocity".into());
        let names: Vec<String> = match std::env::var("VELOCITY_BENCH_SHAPES") {
            Ok(list) => list.split(',').map(str::to_owned).collect(),
            Err(_) => crate::lasa::LASA_SHAPES
                .iter()
                .map(|s| s.to_string())
                .collect(),
        };
        for name in names {
            let shape = crate::lasa::load_shape(&name, &dir).unwrap();
            let started = Instant::now();
            let model = match method.as_str() {
                "sdsef-velocity" => {
                    let mut config = BaselineConfig::default();
                    if let Ok(v) = std::env::var("VELOCITY_EPOCHS") {
                        config.epochs = v.parse().unwrap();
                    }
                    let demos = Demos::from_lasa(&shape, 1).unwrap();
                    train_velocity(&demos, &config, |_, _| {}).unwrap().0
                }
                "sdsef" => {
                    let config = super::super::train::TrainConfig::default();
                    let demos = Demos::from_lasa(&shape, config.stride).unwrap();
                    super::super::train::train(&demos, &config, |_, _| {})
                        .unwrap()
                        .0
                }
                other => panic!("unknown method {other}"),
            };
            let seconds = started.elapsed().as_secs_f64();
            let scores = super::super::train::score_lasa(&model, &shape).unwrap();
            let mut row = serde_json::to_value(scores).unwrap();
            row["name"] = name.clone().into();
            row["train_seconds"] = seconds.into();
            println!("BENCHROW {row}");
        }
    }
}
