//! The original SDS-EF baseline: velocity matching through the Jacobian of G.
//!
//! The reference implementation (METHOD.md section 2) fits `xd_hat = J_G(x)^{-1} (-alpha
//! G(x))` to the demonstrated velocities with a SmoothL1 loss, full batch, data downsampled
//! x4 and scaled into [-0.5, 0.5], 10 coupling layers x 200 random features, length scale
//! 0.45, Adam with lr 1e-4, up to 5000 epochs. Here the same network type as the modified
//! model is used (swish `t` nets, so `G(0) = 0` and the result is a [`MotionModel`] like
//! any other), with these differences, all forced or chosen for practicality:
//!
//! - scaling: one factor for both axes, `x / (2 max |x - goal|)`, so the goal stays at the
//!   origin (a per-axis min-max would move it);
//! - `alpha` follows the same rule as the modified model (`e^{-alpha T} = 1e-3`);
//! - epochs are capped ([`BaselineConfig::epochs`], default 300). A candle epoch (the
//!   Jacobian carried as two tangents, 10 x 200 features, 1750 samples) costs about 1 s
//!   here, so one shape takes 280-420 s (measured on the shared 2-core machine) and the
//!   reference's 5000 epochs would take well over an hour per shape;
//! - f32 on candle, the Jacobian carried forward as two tangent vectors through the layers
//!   and inverted in closed form (2-D only).

use std::time::Instant;

use candle_core::{DType, Device, Result as CResult, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};

use super::model::{Coupling, Flow, FlowConfig, ModelKind, ModelMeta, MotionModel};
use super::train::{Demos, TrainError, TrainReport};

/// Settings of the velocity baseline; `Default` is the reference's, with the epoch cap.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BaselineConfig {
    pub flow: FlowConfig,
    pub epochs: usize,
    pub lr: f64,
    /// Keep every `stride`-th sample (reference: 4).
    pub stride: usize,
    pub end_ratio: f64,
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
            epochs: 300,
            lr: 1e-4,
            stride: 4,
            end_ratio: 1e-3,
        }
    }
}

/// Constant feature tensors of one layer.
struct LayerConsts {
    freq_t: Tensor,
    phase: Tensor,
    gate_t: Tensor,
}

fn consts(l: &Coupling, dev: &Device) -> CResult<LayerConsts> {
    let m = l.phase.len();
    let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
    Ok(LayerConsts {
        freq_t: Tensor::from_vec(f32s(&l.freq), (m, l.a_len), dev)?
            .t()?
            .contiguous()?,
        phase: Tensor::from_vec(f32s(&l.phase), (1, m), dev)?,
        gate_t: Tensor::from_vec(f32s(&l.gate), (m, l.a_len), dev)?
            .t()?
            .contiguous()?,
    })
}

fn join(l: &Coupling, za: Tensor, zb: Tensor) -> CResult<Tensor> {
    if l.a_off == 0 {
        Tensor::cat(&[za, zb], 1)
    } else {
        Tensor::cat(&[zb, za], 1)
    }
}

/// The velocity loss (SmoothL1, mean over samples and axes) on a batch: positions `x` and
/// velocities `v`, `n x 2`, normalised units.
fn velocity_loss(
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
    let one = Tensor::ones((n, 1), DType::F32, dev)?;
    let zero = Tensor::zeros((n, 1), DType::F32, dev)?;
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
        let arg = za.matmul(&k.freq_t)?.broadcast_add(&k.phase)?;
        let s = (arg.cos()? * c)?.matmul(&ws)?;
        let sin = arg.sin()?;
        let sig = candle_nn::ops::sigmoid(&za.matmul(&k.gate_t)?)?;
        let dsig = (&sig * sig.affine(-1.0, 1.0)?)?;
        let t = (sig.broadcast_mul(&za)? * c)?.matmul(&wt)?;
        let es = s.exp()?;
        for tan in tangents.iter_mut() {
            let va = tan.narrow(1, l.a_off, al)?;
            let vb = tan.narrow(1, l.b_off, bl)?;
            let ds = ((&sin * va.matmul(&k.freq_t)?)? * (-c))?.matmul(&ws)?;
            let dzeta =
                ((&dsig * va.matmul(&k.gate_t)?)?.broadcast_mul(&za)? + sig.broadcast_mul(&va)?)?;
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
    let small = r.clamp(0f32, 1f32)?;
    // SmoothL1 (beta 1): 0.5 min(r,1)^2 + (r - min(r,1))
    let l = ((small.sqr()? * 0.5)? + (r - &small)?)?;
    l.mean_all()
}

/// Trains the velocity baseline on `demos` (2-D). `progress(epoch, loss)` after each epoch.
pub fn train_velocity(
    demos: &Demos,
    config: &BaselineConfig,
    mut progress: impl FnMut(usize, f64),
) -> Result<(MotionModel, TrainReport), TrainError> {
    config.flow.validate()?;
    if demos.dim != 2 || config.flow.dim != 2 {
        return Err(TrainError::BadOption {
            field: "dim",
            value: demos.dim.to_string(),
            reason: "the velocity baseline inverts the Jacobian in closed form in 2-D only",
        });
    }
    if config.epochs == 0 || !(config.lr.is_finite() && config.lr > 0.0) {
        return Err(TrainError::BadOption {
            field: "epochs / lr",
            value: format!("{} / {}", config.epochs, config.lr),
            reason: "must be positive",
        });
    }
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
    let xs: Vec<f32> = demos
        .pos
        .iter()
        .flat_map(|p| p.chunks_exact(2).step_by(config.stride).flatten())
        .map(|&v| v as f32)
        .collect();
    let vs: Vec<f32> = demos
        .vel
        .iter()
        .flat_map(|p| p.chunks_exact(2).step_by(config.stride).flatten())
        .map(|&v| v as f32)
        .collect();
    let n = xs.len() / 2;
    let x = Tensor::from_vec(xs, (n, 2), &dev)?;
    let v = Tensor::from_vec(vs, (n, 2), &dev)?;
    let layer_consts: Vec<LayerConsts> = flow
        .layers
        .iter()
        .map(|l| consts(l, &dev))
        .collect::<CResult<_>>()?;
    let theta = Var::zeros(flow.theta.len(), DType::F32, &dev)?;
    let mut opt = AdamW::new(
        vec![theta.clone()],
        ParamsAdamW {
            lr: config.lr,
            weight_decay: 0.0,
            ..ParamsAdamW::default()
        },
    )?;
    let mut last = f64::NAN;
    for epoch in 0..config.epochs {
        let loss = velocity_loss(&flow, &layer_consts, theta.as_tensor(), &x, &v, alpha)?;
        last = loss.to_dtype(DType::F64)?.to_scalar::<f64>()?;
        if !last.is_finite() {
            return Err(TrainError::Diverged {
                step: epoch,
                loss: last,
            });
        }
        opt.backward_step(&loss)?;
        progress(epoch, last);
    }
    flow.theta = theta.as_tensor().to_dtype(DType::F64)?.to_vec1()?;
    let seconds = started.elapsed().as_secs_f64();
    let mut info = demos.info.clone();
    info.samples_used = demos
        .t
        .iter()
        .map(|t| t.len().div_ceil(config.stride))
        .max()
        .unwrap_or(0);
    let meta = ModelMeta {
        format_version: super::model::FORMAT_VERSION,
        kind: ModelKind::SdsefVelocity,
        flow: config.flow.clone(),
        goal: demos.goal.clone(),
        scale: demos.scale,
        alpha,
        data: info,
        training: serde_json::json!({
            "config": config,
            "final_loss": last,
            "seconds": seconds,
        }),
    };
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
