//! The public SDS-EF as its authors run it on LASA (Rana et al., L4DC 2020, code at
//! mrana6/euclideanizing_flows), rebuilt here: the `lasa bench --method sdsef-velocity`
//! baseline.
//!
//! Read from the reference's `main.py`, `data_utils.py`, `flows.py`, `train_utils.py` and
//! `plot_utils.py` (not copied; every line here is written for this project) and matched
//! setting by setting:
//!
//! | | the reference | here |
//! |---|---|---|
//! | data | all 7 demos, every 4th sample; Savitzky-Golay (order 3, window `2 (25 n / 150 div 2) + 1`, 41 for 250 samples, edges by a polynomial fit of the first / last window); the first 10 and last 5 samples cut; then cut to the samples whose speed exceeds `150 / n` mm/s (plus one); smoothed again; shifted to end at the origin | [`prepare`], the same steps ([`savgol`]) |
//! | normalisation | per axis into [-0.5, 0.5] over all demos (`x s + b`), so the goal sits at `b`, not 0 | the same ([`ReferenceData::scaling`], [`ReferenceData::translation`]) |
//! | time step | `round(4 dt_0, 2)` s, `dt_0` the first demo's sample time | the same ([`ReferenceData::dt`]) |
//! | velocities | forward differences of the smoothed, normalised positions over that step, 0 at each demo's last sample | the same |
//! | `G` | 10 affine coupling layers, the first transforming coordinate 0 from coordinate 1, alternating; `s` and `t` both `cos(a z + b)^T w` with 200 random features each, `a ~ N(0, 0.45^-2)`, `b ~ U(0, 2 pi)`, no `sqrt(2/m)` factor; `w` zero at the start (`G` = identity) | [`ReferenceEf`], the same |
//! | dynamics | `xd = (exp(f(x)) + 1e-12) J_G(x)^{-1} (-y / max(|y|, 1e-12))`, `y = G(x) - G(goal)`, `f` a 2-100-100-1 leaky-ReLU (slope 0.01) network with PyTorch's default initialisation | the same ([`ReferenceEf::velocity`]) |
//! | loss | SmoothL1 (beta 1), mean over samples and axes | the same |
//! | optimiser | Adam, lr 1e-4, L2 weight decay 1e-10, full batch, the gradient clipped to norm 0.1 (`+1e-6`), a step skipped when the loss exceeds 1e3; 5000 epochs; the weights after the step of the epoch with the lowest loss kept, stopping 250 epochs after it | the same ([`train_reference`], [`ReferenceConfig::default`]) |
//! | rollout | explicit Euler at the time step from the (trimmed) demo starts | explicit Euler at the time step ([`ReferenceEf::rollout`]) |
//!
//! Differences kept on purpose:
//! - f64 throughout (the reference computes in f32): the gradient is hand-written (forward
//!   tangents for `J_G`, closed-form 2x2 inverse, reverse mode through all of it; checked
//!   against central finite differences in the tests) and f64 costs nothing extra here;
//! - the random numbers (features, speed-network initialisation) come from this project's
//!   seeded generator, not NumPy's / PyTorch's: the same distributions, different draws
//!   (the reference is unseeded, so its own runs differ from each other too);
//! - scored like every method of `lasa bench` ([`score_lasa`]): from each raw demo's first
//!   sample (before the reference's cuts), at the raw samples, sample `k` read at model time
//!   `k dt / 4` (the reference's clock: one downsampled step per 4 raw samples) by linear
//!   interpolation between the Euler nodes. The reference's own plots start at the trimmed
//!   starts; the README's side-by-side runs the reference's own code through this same
//!   protocol (and a Python port of `metrics.rs`);
//! - 2-D only (the closed-form 2x2 inverse), like the reference's LASA script.
//!
//! Side by side at 1000 epochs (README, "The SDS-EF baseline"): DTW / SEA within 8 % of the
//! reference's own run on Angle and Sshape, +13 % / +24 % on GShape at the same final loss;
//! over eight seeds of each on GShape -0.2 % / -3 % on the means (+7 % / +4 % on the
//! medians), the draws of features and initialisation spreading more than that (three seeds
//! on Angle: 9 % better).
//!
//! The model is a velocity field, not a [`super::LatentMotion`] (its speed is learned
//! apart from `G` and it is integrated numerically), so it serves `lasa bench` only, with
//! and without `--protocol v1` ([`crate::protocol::score_reference`]): it neither saves as
//! a [`super::model::MotionModel`] nor takes via points or obstacles.

use std::ops::Range;
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};

use super::coupling::{
    LayerRec, Rounded, coupling_backward, coupling_forward, exp_fast, sin_cos_fast,
    solve_transposed_with_tangents, solve_with_tangents,
};
use super::train::{TrainError, TrainReport};
use crate::lasa::LasaShape;

/// Downsampling of the raw LASA samples.
pub const REF_DOWNSAMPLE: usize = 4;
/// Downsampled samples cut from the start and the end of each smoothed demo.
pub const REF_START_CUT: usize = 10;
pub const REF_END_CUT: usize = 5;
/// Savitzky-Golay polynomial order.
pub const REF_SAVGOL_ORDER: usize = 3;
/// Speed threshold of the slow-start / slow-end cut, times `150 / n` (mm per model second).
pub const REF_TOL_CUTTING: f64 = 1.0;
pub const REF_LAYERS: usize = 10;
pub const REF_FEATURES: usize = 200;
pub const REF_LENGTH_SCALE: f64 = 0.45;
/// Hidden width of the two hidden layers of the speed network.
pub const REF_SPEED_HIDDEN: usize = 100;
/// Negative slope of PyTorch's `LeakyReLU`.
pub const LEAKY_SLOPE: f64 = 0.01;
pub const REF_LR: f64 = 1e-4;
pub const REF_WEIGHT_DECAY: f64 = 1e-10;
pub const REF_EPOCHS: usize = 5000;
pub const REF_CLIP_GRAD_NORM: f64 = 0.1;
/// Stop this many epochs after the lowest loss.
pub const REF_PATIENCE: usize = 250;
/// No step is taken on a loss above this.
pub const REF_LOSS_CLIP: f64 = 1e3;
/// The `eps` of the speed (`exp(f) + eps`) and of the normalised potential gradient.
pub const REF_EPS: f64 = 1e-12;

/// Settings of [`train_reference`]; `Default` is the reference's.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ReferenceConfig {
    pub layers: usize,
    pub features: usize,
    pub length_scale: f64,
    pub speed_hidden: usize,
    pub epochs: usize,
    pub lr: f64,
    pub patience: usize,
    pub seed: u64,
    /// Worker threads of the gradient.
    pub threads: usize,
}

impl Default for ReferenceConfig {
    fn default() -> Self {
        Self {
            layers: REF_LAYERS,
            features: REF_FEATURES,
            length_scale: REF_LENGTH_SCALE,
            speed_hidden: REF_SPEED_HIDDEN,
            epochs: REF_EPOCHS,
            lr: REF_LR,
            patience: REF_PATIENCE,
            seed: 0,
            threads: 2,
        }
    }
}

impl ReferenceConfig {
    /// Checks the fields; every error names the field.
    pub fn validate(&self) -> Result<(), TrainError> {
        let bad = |field, value: String, reason| {
            Err(TrainError::BadOption {
                field,
                value,
                reason,
            })
        };
        if !(1..=64).contains(&self.layers) {
            return bad("layers", self.layers.to_string(), "must be 1 to 64");
        }
        if !(1..=4096).contains(&self.features) {
            return bad("features", self.features.to_string(), "must be 1 to 4096");
        }
        if !(1..=1024).contains(&self.speed_hidden) {
            return bad("speed_hidden", self.speed_hidden.to_string(), "1 to 1024");
        }
        if !(self.length_scale.is_finite() && self.length_scale > 0.0) {
            return bad(
                "length_scale",
                self.length_scale.to_string(),
                "must be finite and positive",
            );
        }
        if self.epochs == 0 || !(self.lr.is_finite() && self.lr > 0.0) {
            return bad(
                "epochs / lr",
                format!("{} / {}", self.epochs, self.lr),
                "must be positive",
            );
        }
        if !(1..=64).contains(&self.threads) {
            return bad("threads", self.threads.to_string(), "must be 1 to 64");
        }
        Ok(())
    }
}

/// Savitzky-Golay smoothing of `x` with an odd `window` and polynomial `order`, edges as
/// SciPy's `mode='interp'`: the first and last `window / 2` samples are the values of the
/// least-squares polynomial over the first / last window. `None` if `x` is shorter than
/// the window or the window is even or not above the order.
pub fn savgol(x: &[f64], window: usize, order: usize) -> Option<Vec<f64>> {
    let n = x.len();
    if window.is_multiple_of(2) || window <= order || n < window {
        return None;
    }
    let half = window / 2;
    // Positions scaled into [-1, 1] for conditioning; coefficient row for position p:
    // a(p)^T (A^T A)^{-1} A^T.
    let k = order + 1;
    let pos = |i: usize| (i as f64 - half as f64) / half.max(1) as f64;
    let powers = |u: f64| (0..k).map(|e| u.powi(e as i32)).collect::<Vec<f64>>();
    let rows: Vec<Vec<f64>> = (0..window).map(|i| powers(pos(i))).collect();
    let mut gram = nalgebra::DMatrix::<f64>::zeros(k, k);
    for r in &rows {
        for a in 0..k {
            for b in 0..k {
                gram[(a, b)] += r[a] * r[b];
            }
        }
    }
    let inv = gram.try_inverse()?;
    let coefficients = |p: usize| -> Vec<f64> {
        let ap = nalgebra::DVector::from_vec(powers(pos(p)));
        let w = &inv * ap;
        rows.iter()
            .map(|r| r.iter().zip(w.iter()).map(|(a, b)| a * b).sum())
            .collect()
    };
    let apply = |c: &[f64], lo: usize| c.iter().zip(&x[lo..lo + window]).map(|(a, b)| a * b).sum();
    let centre = coefficients(half);
    let mut out = vec![0.0; n];
    for (i, o) in out.iter_mut().enumerate().take(n - half).skip(half) {
        *o = apply(&centre, i - half);
    }
    for p in 0..half {
        out[p] = apply(&coefficients(p), 0);
        out[n - half + p] = apply(&coefficients(half + 1 + p), n - window);
    }
    Some(out)
}

/// The training data as the reference prepares it (see the module documentation).
#[derive(Debug, Clone, PartialEq)]
pub struct ReferenceData {
    /// Normalised positions and velocities, row-major `n x 2`, all demos in turn.
    pub x: Vec<f64>,
    pub xd: Vec<f64>,
    /// Rows of each demo.
    pub demos: Vec<Range<usize>>,
    /// Time step, model seconds.
    pub dt: f64,
    /// Normalised = mm * scaling + translation, per axis.
    pub scaling: [f64; 2],
    pub translation: [f64; 2],
    /// Mean raw sample time of the demos, s (maps seconds to the model clock).
    pub raw_dt: f64,
}

impl ReferenceData {
    pub fn normalise(&self, mm: &[f64]) -> [f64; 2] {
        [
            mm[0] * self.scaling[0] + self.translation[0],
            mm[1] * self.scaling[1] + self.translation[1],
        ]
    }
    pub fn denormalise(&self, x: &[f64]) -> [f64; 2] {
        [
            (x[0] - self.translation[0]) / self.scaling[0],
            (x[1] - self.translation[1]) / self.scaling[1],
        ]
    }
    /// The goal, normalised: where every demo ends (the translation).
    pub fn goal(&self) -> [f64; 2] {
        self.translation
    }
}

/// The reference's data pipeline on a LASA shape (2-D).
pub fn prepare(shape: &LasaShape) -> Result<ReferenceData, TrainError> {
    let bad = |msg: String| TrainError::BadData(format!("{}: {msg}", shape.path.display()));
    let first = shape.demos.first().ok_or_else(|| bad("no demos".into()))?;
    if first.t.len() < 2 {
        return Err(bad("demo 1 has fewer than 2 samples".into()));
    }
    let dt_old = first.t[1] - first.t[0];
    let dt = (dt_old * REF_DOWNSAMPLE as f64 * 100.0).round() / 100.0;
    if !(dt.is_finite() && dt > 0.0) {
        return Err(bad(format!(
            "demo 1's sample time {dt_old} s gives the time step {dt} s"
        )));
    }
    let mut demos_mm: Vec<[Vec<f64>; 2]> = Vec::new();
    for (i, demo) in shape.demos.iter().enumerate() {
        let axes: [Vec<f64>; 2] = [
            demo.pos
                .iter()
                .step_by(REF_DOWNSAMPLE)
                .map(|p| p.x)
                .collect(),
            demo.pos
                .iter()
                .step_by(REF_DOWNSAMPLE)
                .map(|p| p.y)
                .collect(),
        ];
        let n = axes[0].len();
        let window = 2 * ((25.0 * n as f64 / 150.0) / 2.0).floor() as usize + 1;
        let short = || bad(format!("demo {}: {n} downsampled samples, too few", i + 1));
        let smooth = |v: &[f64]| savgol(v, window, REF_SAVGOL_ORDER).ok_or_else(short);
        if n < REF_START_CUT + REF_END_CUT + 2 {
            return Err(short());
        }
        let cut: Vec<Vec<f64>> = axes
            .iter()
            .map(|a| smooth(a).map(|s| s[REF_START_CUT..n - REF_END_CUT].to_vec()))
            .collect::<Result<_, _>>()?;
        let m = cut[0].len();
        let threshold = REF_TOL_CUTTING * 150.0 / n as f64;
        let fast: Vec<usize> = (0..m - 1)
            .filter(|&k| {
                let vx = (cut[0][k + 1] - cut[0][k]) / dt;
                let vy = (cut[1][k + 1] - cut[1][k]) / dt;
                vx.hypot(vy) > threshold
            })
            .collect();
        let (lo, hi) = match (fast.first(), fast.last()) {
            (Some(&lo), Some(&hi)) => (lo, (hi + 2).min(m)),
            _ => return Err(bad(format!("demo {}: never moves", i + 1))),
        };
        let mut out: [Vec<f64>; 2] = [smooth(&cut[0][lo..hi])?, smooth(&cut[1][lo..hi])?];
        for a in &mut out {
            let last = a[a.len() - 1];
            a.iter_mut().for_each(|v| *v -= last);
        }
        demos_mm.push(out);
    }
    let mut scaling = [0.0; 2];
    let mut translation = [0.0; 2];
    for a in 0..2 {
        let all = demos_mm.iter().flat_map(|d| d[a].iter().copied());
        let (lo, hi) = all.fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), v| {
            (l.min(v), h.max(v))
        });
        if hi.partial_cmp(&lo) != Some(std::cmp::Ordering::Greater) {
            return Err(bad(format!("axis {a} has no extent")));
        }
        scaling[a] = 1.0 / (hi - lo);
        translation[a] = -lo / (hi - lo) - 0.5;
    }
    let (mut x, mut xd, mut ranges) = (Vec::new(), Vec::new(), Vec::new());
    for d in &demos_mm {
        let start = x.len() / 2;
        let len = d[0].len();
        let norm = |k: usize, a: usize| d[a][k] * scaling[a] + translation[a];
        for k in 0..len {
            x.extend([norm(k, 0), norm(k, 1)]);
            if k + 1 < len {
                xd.extend([
                    (norm(k + 1, 0) - norm(k, 0)) / dt,
                    (norm(k + 1, 1) - norm(k, 1)) / dt,
                ]);
            } else {
                xd.extend([0.0, 0.0]);
            }
        }
        ranges.push(start..start + len);
    }
    let raw_dt = shape.demos.iter().map(|d| d.dt).sum::<f64>() / shape.demos.len() as f64;
    Ok(ReferenceData {
        x,
        xd,
        demos: ranges,
        dt,
        scaling,
        translation,
        raw_dt,
    })
}

/// One coupling layer: `z[out] <- z[out] exp(s(z[cond])) + t(z[cond])`.
#[derive(Debug, Clone, PartialEq)]
pub struct RefCoupling {
    pub cond: usize,
    pub out: usize,
    pub s_freq: Vec<f64>,
    pub s_phase: Vec<f64>,
    pub t_freq: Vec<f64>,
    pub t_phase: Vec<f64>,
    /// Offsets of `w_s`, `w_t` (`m` each) in [`ReferenceEf::theta`].
    pub ws_off: usize,
    pub wt_off: usize,
}

/// The reference model: `G` (coupling layers) and the speed network, all trained weights
/// in one flat vector, with the data normalisation it was trained in.
#[derive(Debug, Clone, PartialEq)]
pub struct ReferenceEf {
    pub layers: Vec<RefCoupling>,
    pub features: usize,
    pub hidden: usize,
    /// Offset of the speed network in `theta`: `W1 (h x 2), b1 (h), W2 (h x h), b2 (h),
    /// w3 (h), b3 (1)`.
    pub speed_off: usize,
    pub theta: Vec<f64>,
    pub data_dt: f64,
    pub scaling: [f64; 2],
    pub translation: [f64; 2],
    pub raw_dt: f64,
}

/// `U(-1/sqrt(fan_in), 1/sqrt(fan_in))`: PyTorch's default `nn.Linear` initialisation of
/// weights (Kaiming-uniform with `a = sqrt(5)`) and biases.
fn torch_linear_init(rng: &mut impl Rng, fan_in: usize, n: usize) -> Vec<f64> {
    let bound = 1.0 / (fan_in as f64).sqrt();
    (0..n).map(|_| rng.random_range(-bound..bound)).collect()
}

impl ReferenceEf {
    /// A fresh model: features drawn from `config.seed`, `G` the identity, the speed
    /// network at PyTorch's default initialisation.
    pub fn new(config: &ReferenceConfig, data: &ReferenceData) -> Result<Self, TrainError> {
        config.validate()?;
        let mut rng = rand::rngs::StdRng::seed_from_u64(config.seed);
        let normal =
            Normal::new(0.0, 1.0 / config.length_scale).map_err(|_| TrainError::BadOption {
                field: "length_scale",
                value: config.length_scale.to_string(),
                reason: "must be finite and positive",
            })?;
        let m = config.features;
        let draw = |rng: &mut rand::rngs::StdRng| -> (Vec<f64>, Vec<f64>) {
            let freq = (0..m).map(|_| normal.sample(rng)).collect();
            let phase = (0..m)
                .map(|_| rng.random_range(0.0..std::f64::consts::TAU))
                .collect();
            (freq, phase)
        };
        let mut layers = Vec::with_capacity(config.layers);
        for k in 0..config.layers {
            // The reference's first mask keeps coordinate 1: layer 0 writes coordinate 0.
            let (cond, out) = if k % 2 == 0 { (1, 0) } else { (0, 1) };
            let (s_freq, s_phase) = draw(&mut rng);
            let (t_freq, t_phase) = draw(&mut rng);
            layers.push(RefCoupling {
                cond,
                out,
                s_freq,
                s_phase,
                t_freq,
                t_phase,
                ws_off: 2 * m * k,
                wt_off: 2 * m * k + m,
            });
        }
        let speed_off = 2 * m * config.layers;
        let h = config.speed_hidden;
        let mut theta = vec![0.0; speed_off];
        theta.extend(torch_linear_init(&mut rng, 2, 2 * h));
        theta.extend(torch_linear_init(&mut rng, 2, h));
        theta.extend(torch_linear_init(&mut rng, h, h * h));
        theta.extend(torch_linear_init(&mut rng, h, h));
        theta.extend(torch_linear_init(&mut rng, h, h));
        theta.extend(torch_linear_init(&mut rng, h, 1));
        Ok(Self {
            layers,
            features: m,
            hidden: h,
            speed_off,
            theta,
            data_dt: data.dt,
            scaling: data.scaling,
            translation: data.translation,
            raw_dt: data.raw_dt,
        })
    }

    fn speed_parts(&self) -> SpeedParts {
        SpeedParts::new(self.speed_off, self.hidden)
    }

    /// `G(x)` of a normalised point (exact).
    pub fn forward(&self, x: [f64; 2]) -> [f64; 2] {
        let mut z = x;
        for l in &self.layers {
            let (s, t) = self.layer_st(l, z[l.cond]);
            z[l.out] = z[l.out] * s.exp() + t;
        }
        z
    }

    fn layer_st(&self, l: &RefCoupling, za: f64) -> (f64, f64) {
        let m = self.features;
        let ws = &self.theta[l.ws_off..l.ws_off + m];
        let wt = &self.theta[l.wt_off..l.wt_off + m];
        let (mut s, mut t) = (0.0, 0.0);
        for i in 0..m {
            s += (l.s_freq[i] * za + l.s_phase[i]).cos() * ws[i];
            t += (l.t_freq[i] * za + l.t_phase[i]).cos() * wt[i];
        }
        (s, t)
    }

    /// The velocity at a normalised point, normalised units per model second.
    pub fn velocity(&self, x: [f64; 2]) -> [f64; 2] {
        let m = self.features;
        let mut z = x;
        let mut u = [[1.0, 0.0], [0.0, 1.0]];
        for l in &self.layers {
            let (p, q) = (l.cond, l.out);
            let za = z[p];
            let ws = &self.theta[l.ws_off..l.ws_off + m];
            let wt = &self.theta[l.wt_off..l.wt_off + m];
            let (mut s, mut sp, mut t, mut tp) = (0.0, 0.0, 0.0, 0.0);
            for i in 0..m {
                let (sn, co) = (l.s_freq[i] * za + l.s_phase[i]).sin_cos();
                s += co * ws[i];
                sp -= sn * l.s_freq[i] * ws[i];
                let (sn, co) = (l.t_freq[i] * za + l.t_phase[i]).sin_cos();
                t += co * wt[i];
                tp -= sn * l.t_freq[i] * wt[i];
            }
            coupling_forward(&mut z, &mut u, p, q, [s.exp(), sp, t, tp]);
        }
        let z0 = self.forward(self.translation);
        let y = [z[0] - z0[0], z[1] - z0[1]];
        let r = y[0].hypot(y[1]).max(REF_EPS);
        let xh = solve_with_tangents(&u, [-y[0] / r, -y[1] / r]);
        let speed = self.speed_parts().value(&self.theta, x).exp() + REF_EPS;
        [speed * xh[0], speed * xh[1]]
    }

    /// The velocity at `x_mm` (mm) in mm/s, on the clock of [`Self::generate`] (one Euler
    /// step of [`Self::data_dt`] model seconds per 4 raw samples of the shape's mean raw
    /// sample time): `v_mm_s = v dt / (4 dt_raw s)` per axis, `s` the scaling.
    pub fn velocity_mm_s(&self, x_mm: &[f64], v: &mut [f64]) {
        let x = [
            x_mm[0] * self.scaling[0] + self.translation[0],
            x_mm[1] * self.scaling[1] + self.translation[1],
        ];
        let vn = self.velocity(x);
        let per_real_second = self.data_dt / (REF_DOWNSAMPLE as f64 * self.raw_dt);
        for a in 0..2 {
            v[a] = vn[a] * per_real_second / self.scaling[a];
        }
    }

    /// Explicit Euler from the normalised `start`: `steps + 1` nodes spaced [`Self::data_dt`]
    /// (model seconds), row-major.
    pub fn rollout(&self, start: [f64; 2], steps: usize) -> Vec<f64> {
        let mut x = start;
        let mut out = Vec::with_capacity(2 * (steps + 1));
        out.extend(x);
        for _ in 0..steps {
            let v = self.velocity(x);
            x = [x[0] + self.data_dt * v[0], x[1] + self.data_dt * v[1]];
            out.extend(x);
        }
        out
    }

    /// Positions in mm at `times` (s, from 0) from `start_mm`: model time `t dt / (4 dt_raw)`
    /// with `dt_raw` the raw sample time (`times[1] - times[0]`, or the shape's mean for a
    /// single time), read off the Euler nodes by linear interpolation.
    pub fn generate(&self, start_mm: &[f64], times: &[f64], out: &mut [f64]) {
        let raw_dt = match times {
            [a, b, ..] if b > a => b - a,
            _ => self.raw_dt,
        };
        let per_second = 1.0 / (REF_DOWNSAMPLE as f64 * raw_dt);
        let last = times.iter().copied().fold(0.0, f64::max);
        let steps = (last * per_second).ceil() as usize + 1;
        let start = [
            start_mm[0] * self.scaling[0] + self.translation[0],
            start_mm[1] * self.scaling[1] + self.translation[1],
        ];
        let nodes = self.rollout(start, steps);
        for (k, &t) in times.iter().enumerate() {
            let u = (t * per_second).max(0.0);
            let j = (u.floor() as usize).min(steps);
            let jn = (j + 1).min(steps);
            let f = u - j as f64;
            for a in 0..2 {
                let v = nodes[2 * j + a] * (1.0 - f) + nodes[2 * jn + a] * f;
                out[2 * k + a] = (v - self.translation[a]) / self.scaling[a];
            }
        }
    }
}

impl ReferenceEf {
    /// The motion from `start_mm` sampled like `rollout` (every `dt_s`, `samples` samples)
    /// and on, at the same step, until within `finish.tolerance` mm of the goal (the
    /// origin, where the reference shifts every demonstration's end) or `finish.max_samples`
    /// samples: what `lasa reproduce` and the figures do for the flows.
    pub fn reproduce(
        &self,
        start_mm: &[f64],
        rollout: &super::modulation::RolloutOptions,
        finish: &super::modulation::FinishOptions,
    ) -> Vec<[f64; 2]> {
        let cap = finish.max_samples.max(rollout.samples).max(1);
        let times: Vec<f64> = (0..cap).map(|k| k as f64 * rollout.dt_s).collect();
        let mut out = vec![0.0; 2 * cap];
        self.generate(start_mm, &times, &mut out);
        let points: Vec<[f64; 2]> = out.chunks_exact(2).map(|p| [p[0], p[1]]).collect();
        let arrived = (rollout.samples.max(1) - 1..cap)
            .find(|&k| points[k][0].hypot(points[k][1]) <= finish.tolerance)
            .map_or(cap, |k| k + 1);
        points[..arrived].to_vec()
    }
}

/// Offsets of the speed network's tensors.
#[derive(Debug, Clone, Copy)]
struct SpeedParts {
    h: usize,
    w1: usize,
    b1: usize,
    w2: usize,
    b2: usize,
    w3: usize,
    b3: usize,
}

#[inline]
fn leaky(x: f64) -> f64 {
    if x > 0.0 { x } else { LEAKY_SLOPE * x }
}

impl SpeedParts {
    fn new(off: usize, h: usize) -> Self {
        let w1 = off;
        let b1 = w1 + 2 * h;
        let w2 = b1 + h;
        let b2 = w2 + h * h;
        let w3 = b2 + h;
        let b3 = w3 + h;
        Self {
            h,
            w1,
            b1,
            w2,
            b2,
            w3,
            b3,
        }
    }

    /// `f(x)` (before the exponential), writing the pre-activations into `h1`, `h2`.
    fn forward(&self, th: &[f64], x: [f64; 2], h1: &mut [f64], h2: &mut [f64]) -> f64 {
        let h = self.h;
        for i in 0..h {
            h1[i] = th[self.w1 + 2 * i] * x[0] + th[self.w1 + 2 * i + 1] * x[1] + th[self.b1 + i];
        }
        for i in 0..h {
            let row = &th[self.w2 + i * h..self.w2 + (i + 1) * h];
            let mut acc = th[self.b2 + i];
            for (w, v) in row.iter().zip(&h1[..h]) {
                acc += w * leaky(*v);
            }
            h2[i] = acc;
        }
        let mut f = th[self.b3];
        for i in 0..h {
            f += th[self.w3 + i] * leaky(h2[i]);
        }
        f
    }

    fn value(&self, th: &[f64], x: [f64; 2]) -> f64 {
        let mut h1 = vec![0.0; self.h];
        let mut h2 = vec![0.0; self.h];
        self.forward(th, x, &mut h1, &mut h2)
    }

    /// Adds `gf * df/dtheta` to `grad`; `g2` is scratch (`h`).
    #[expect(
        clippy::too_many_arguments,
        reason = "the weights, the point, the two hidden activations, the upstream gradient, the scratch and the gradient are separate"
    )]
    fn backward(
        &self,
        th: &[f64],
        x: [f64; 2],
        h1: &[f64],
        h2: &[f64],
        gf: f64,
        g2: &mut [f64],
        grad: &mut [f64],
    ) {
        let h = self.h;
        let slope = |v: f64| if v > 0.0 { 1.0 } else { LEAKY_SLOPE };
        grad[self.b3] += gf;
        for i in 0..h {
            grad[self.w3 + i] += gf * leaky(h2[i]);
            g2[i] = gf * th[self.w3 + i] * slope(h2[i]);
            grad[self.b2 + i] += g2[i];
        }
        // g1 = W2^T g2, accumulated row by row; W2's gradient g2 a1^T.
        let mut g1 = [0.0f64; 1024];
        let g1 = &mut g1[..h];
        for i in 0..h {
            let gi = g2[i];
            let row = &th[self.w2 + i * h..self.w2 + (i + 1) * h];
            let grow = &mut grad[self.w2 + i * h..self.w2 + (i + 1) * h];
            for j in 0..h {
                grow[j] += gi * leaky(h1[j]);
                g1[j] += gi * row[j];
            }
        }
        for j in 0..h {
            let gj = g1[j] * slope(h1[j]);
            grad[self.b1 + j] += gj;
            grad[self.w1 + 2 * j] += gj * x[0];
            grad[self.w1 + 2 * j + 1] += gj * x[1];
        }
    }
}

/// One worker's scratch.
struct Work {
    grad: Vec<f64>,
    /// Adjoint of `G(goal)` accumulated over this worker's samples.
    g_goal: [f64; 2],
    recs: Vec<LayerRec>,
    /// Per layer `4 m`: `cos_s`, `sin_s f_s`, `cos_t`, `sin_t f_t`.
    feats: Vec<f64>,
    h1: Vec<f64>,
    h2: Vec<f64>,
    g2: Vec<f64>,
}

/// Features of one layer at `za` into `feats` (`4 m`); returns `s, s', s'', t, t', t''`.
#[inline(always)]
fn features(model: &ReferenceEf, l: &RefCoupling, za: f64, feats: &mut [f64]) -> [f64; 6] {
    let m = model.features;
    let (cs, rest) = feats.split_at_mut(m);
    let (ss, rest) = rest.split_at_mut(m);
    let (ct, st) = rest.split_at_mut(m);
    let ws = &model.theta[l.ws_off..l.ws_off + m];
    let wt = &model.theta[l.wt_off..l.wt_off + m];
    let (sf, sph, tf, tph) = (
        &l.s_freq[..m],
        &l.s_phase[..m],
        &l.t_freq[..m],
        &l.t_phase[..m],
    );
    let mut acc = [0.0f64; 6];
    for i in 0..m {
        let (sn, co) = sin_cos_fast::<Rounded>(sf[i] * za + sph[i]);
        cs[i] = co;
        ss[i] = sn * sf[i];
        let (tn, tc) = sin_cos_fast::<Rounded>(tf[i] * za + tph[i]);
        ct[i] = tc;
        st[i] = tn * tf[i];
    }
    for i in 0..m {
        acc[0] += cs[i] * ws[i];
        acc[1] -= ss[i] * ws[i];
        acc[2] -= cs[i] * sf[i] * sf[i] * ws[i];
        acc[3] += ct[i] * wt[i];
        acc[4] -= st[i] * wt[i];
        acc[5] -= ct[i] * tf[i] * tf[i] * wt[i];
    }
    acc
}

/// Adds the weight gradients of one layer: `gs, gs', gt, gt'` the adjoints of `s, s', t, t'`.
#[inline(always)]
fn layer_weight_grad(m: usize, l: &RefCoupling, feats: &[f64], adj: [f64; 4], grad: &mut [f64]) {
    let (cs, rest) = feats.split_at(m);
    let (ss, rest) = rest.split_at(m);
    let (ct, st) = rest.split_at(m);
    let [gs, gsp, gt, gtp] = adj;
    let (gws, gwt) = {
        let (lo, hi) = grad.split_at_mut(l.wt_off);
        (&mut lo[l.ws_off..l.ws_off + m], &mut hi[..m])
    };
    for i in 0..m {
        gws[i] += gs * cs[i] - gsp * ss[i];
        gwt[i] += gt * ct[i] - gtp * st[i];
    }
}

/// Loss of one sample (divided by `2 n` through `inv`), its gradient added to `ws` (the
/// goal term through `ws.g_goal`).
fn sample_loss_grad(
    model: &ReferenceEf,
    ws: &mut Work,
    x: [f64; 2],
    v: [f64; 2],
    z0: [f64; 2],
    inv: f64,
) -> f64 {
    let m = model.features;
    let mut z = x;
    let mut u = [[1.0, 0.0], [0.0, 1.0]];
    for (k, l) in model.layers.iter().enumerate() {
        let (p, q) = (l.cond, l.out);
        let feats = &mut ws.feats[4 * m * k..4 * m * (k + 1)];
        let [s, sp, spp, t, tp, tpp] = features(model, l, z[p], feats);
        let e = exp_fast::<Rounded>(s);
        let zb = z[q];
        ws.recs[k] = LayerRec {
            za: z[p],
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
    let y = [z[0] - z0[0], z[1] - z0[1]];
    let norm = y[0].hypot(y[1]);
    let r = norm.max(REF_EPS);
    let yd = [-y[0] / r, -y[1] / r];
    let xh = solve_with_tangents(&u, yd);
    let sp_parts = model.speed_parts();
    let f = sp_parts.forward(&model.theta, x, &mut ws.h1, &mut ws.h2);
    let ef = f.exp();
    let speed = ef + REF_EPS;
    let xd = [speed * xh[0], speed * xh[1]];
    let mut loss = 0.0;
    let mut g = [0.0; 2];
    for a in 0..2 {
        let res = xd[a] - v[a];
        let ar = res.abs();
        loss += if ar < 1.0 { 0.5 * res * res } else { ar - 0.5 };
        g[a] = res.clamp(-1.0, 1.0) * inv;
    }
    // Speed network.
    let gf = (g[0] * xh[0] + g[1] * xh[1]) * ef;
    sp_parts.backward(
        &model.theta,
        x,
        &ws.h1,
        &ws.h2,
        gf,
        &mut ws.g2,
        &mut ws.grad,
    );
    let gx = [speed * g[0], speed * g[1]];
    // lambda = J^{-T} gx; dL/dJ = -lambda xh^T; dL/d(yd) = lambda.
    let lam = solve_transposed_with_tangents(&u, gx);
    let gy = if norm > REF_EPS {
        let d = [y[0] / norm, y[1] / norm];
        let dl = d[0] * lam[0] + d[1] * lam[1];
        [-(lam[0] - d[0] * dl) / norm, -(lam[1] - d[1] * dl) / norm]
    } else {
        [-lam[0] / REF_EPS, -lam[1] / REF_EPS]
    };
    ws.g_goal[0] -= gy[0];
    ws.g_goal[1] -= gy[1];
    let mut gz = gy;
    let mut gu = [
        [-lam[0] * xh[0], -lam[1] * xh[0]],
        [-lam[0] * xh[1], -lam[1] * xh[1]],
    ];
    for (k, l) in model.layers.iter().enumerate().rev() {
        let (p, q) = (l.cond, l.out);
        let [gs, gsp, gt, gtp] = coupling_backward(&ws.recs[k], p, q, &mut gz, &mut gu);
        let feats = &ws.feats[4 * m * k..4 * m * (k + 1)];
        layer_weight_grad(m, l, feats, [gs, gsp, gt, gtp], &mut ws.grad);
    }
    loss * inv
}

/// [`sample_loss_grad`] compiled for AVX2 (same results, faster feature loops).
///
/// # Safety
/// The CPU must support AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn sample_loss_grad_avx2(
    model: &ReferenceEf,
    ws: &mut Work,
    x: [f64; 2],
    v: [f64; 2],
    z0: [f64; 2],
    inv: f64,
) -> f64 {
    sample_loss_grad(model, ws, x, v, z0, inv)
}

fn sample_dispatch(
    avx2: bool,
    model: &ReferenceEf,
    ws: &mut Work,
    x: [f64; 2],
    v: [f64; 2],
    z0: [f64; 2],
    inv: f64,
) -> f64 {
    #[cfg(target_arch = "x86_64")]
    if avx2 {
        // SAFETY: `avx2` is true only if the CPU has AVX2 (`super::coupling::have_avx2`).
        return unsafe { sample_loss_grad_avx2(model, ws, x, v, z0, inv) };
    }
    let _ = avx2;
    sample_loss_grad(model, ws, x, v, z0, inv)
}

/// The full-batch SmoothL1 velocity loss and its gradient (f64, hand-written reverse mode)
/// on `threads` workers.
pub struct ReferenceEngine {
    x: Vec<f64>,
    v: Vec<f64>,
    work: Vec<Work>,
    avx2: bool,
}

impl ReferenceEngine {
    pub fn new(model: &ReferenceEf, x: Vec<f64>, v: Vec<f64>, threads: usize) -> Self {
        let n = x.len() / 2;
        let threads = threads.clamp(1, n.max(1));
        let m = model.features;
        let h = model.hidden;
        let work = (0..threads)
            .map(|_| Work {
                grad: vec![0.0; model.theta.len()],
                g_goal: [0.0; 2],
                recs: vec![LayerRec::default(); model.layers.len()],
                feats: vec![0.0; 4 * m * model.layers.len()],
                h1: vec![0.0; h],
                h2: vec![0.0; h],
                g2: vec![0.0; h],
            })
            .collect();
        Self {
            x,
            v,
            work,
            avx2: super::coupling::have_avx2(),
        }
    }

    /// The loss at `model.theta`, its gradient written to `grad`.
    pub fn loss_and_grad(&mut self, model: &ReferenceEf, grad: &mut [f64]) -> f64 {
        let n = self.x.len() / 2;
        let chunk = n.div_ceil(self.work.len()).max(1);
        let inv = 1.0 / (2 * n) as f64;
        // G(goal), recorded for its own backward pass.
        let m = model.features;
        let mut goal_feats = vec![0.0; 4 * m * model.layers.len()];
        let mut goal_recs = vec![(0.0, 0.0, 0.0, 0.0); model.layers.len()];
        let mut z0 = model.translation;
        for (k, l) in model.layers.iter().enumerate() {
            let feats = &mut goal_feats[4 * m * k..4 * m * (k + 1)];
            let [s, sp, _, t, tp, _] = features(model, l, z0[l.cond], feats);
            let e = exp_fast::<Rounded>(s);
            goal_recs[k] = (z0[l.out], e, sp, tp);
            z0[l.out] = z0[l.out] * e + t;
        }
        let (x, v, avx2) = (&self.x, &self.v, self.avx2);
        let losses: Vec<f64> = std::thread::scope(|scope| {
            let handles: Vec<_> = self
                .work
                .iter_mut()
                .enumerate()
                .map(|(w, ws)| {
                    let lo = (w * chunk).min(n);
                    let hi = ((w + 1) * chunk).min(n);
                    let (xs, vs) = (&x[2 * lo..2 * hi], &v[2 * lo..2 * hi]);
                    scope.spawn(move || {
                        ws.grad.fill(0.0);
                        ws.g_goal = [0.0; 2];
                        let mut loss = 0.0;
                        for (xp, vp) in xs.chunks_exact(2).zip(vs.chunks_exact(2)) {
                            let (xp, vp) = ([xp[0], xp[1]], [vp[0], vp[1]]);
                            loss += sample_dispatch(avx2, model, ws, xp, vp, z0, inv);
                        }
                        loss
                    })
                })
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().expect("reference gradient worker"))
                .collect()
        });
        grad.fill(0.0);
        let mut gz = [0.0; 2];
        for ws in &self.work {
            for (a, b) in grad.iter_mut().zip(&ws.grad) {
                *a += b;
            }
            gz[0] += ws.g_goal[0];
            gz[1] += ws.g_goal[1];
        }
        for (k, l) in model.layers.iter().enumerate().rev() {
            let (zb, e, sp, tp) = goal_recs[k];
            let gzb = gz[l.out];
            let gs = gzb * zb * e;
            gz[l.out] = gzb * e;
            gz[l.cond] += gs * sp + gzb * tp;
            let feats = &goal_feats[4 * m * k..4 * m * (k + 1)];
            layer_weight_grad(m, l, feats, [gs, 0.0, gzb, 0.0], grad);
        }
        losses.iter().sum()
    }
}

/// PyTorch's `Adam` (with its coupled L2 weight decay) on a flat vector.
struct Adam {
    lr: f64,
    weight_decay: f64,
    m: Vec<f64>,
    v: Vec<f64>,
    t: i32,
}

impl Adam {
    fn new(n: usize, lr: f64, weight_decay: f64) -> Self {
        Self {
            lr,
            weight_decay,
            m: vec![0.0; n],
            v: vec![0.0; n],
            t: 0,
        }
    }

    fn step(&mut self, theta: &mut [f64], grad: &[f64]) {
        const B1: f64 = 0.9;
        const B2: f64 = 0.999;
        const EPS: f64 = 1e-8;
        self.t += 1;
        let c1 = 1.0 - B1.powi(self.t);
        let c2 = (1.0 - B2.powi(self.t)).sqrt();
        for i in 0..theta.len() {
            let g = grad[i] + self.weight_decay * theta[i];
            self.m[i] = B1 * self.m[i] + (1.0 - B1) * g;
            self.v[i] = B2 * self.v[i] + (1.0 - B2) * g * g;
            theta[i] -= self.lr / c1 * self.m[i] / (self.v[i].sqrt() / c2 + EPS);
        }
    }
}

/// Trains the reference on `shape` as its `train()` does (see the module documentation).
/// `progress(epoch, loss)` after each epoch. Returns the model with the kept weights.
pub fn train_reference(
    shape: &LasaShape,
    config: &ReferenceConfig,
    mut progress: impl FnMut(usize, f64),
) -> Result<(ReferenceEf, TrainReport), TrainError> {
    config.validate()?;
    let started = Instant::now();
    let data = prepare(shape)?;
    let mut model = ReferenceEf::new(config, &data)?;
    let mut engine = ReferenceEngine::new(&model, data.x.clone(), data.xd.clone(), config.threads);
    let mut grad = vec![0.0; model.theta.len()];
    let mut adam = Adam::new(model.theta.len(), config.lr, REF_WEIGHT_DECAY);
    let (mut best_loss, mut best_epoch) = (f64::INFINITY, 0usize);
    let mut best_theta = model.theta.clone();
    let mut epochs_run = 0;
    for epoch in 0..config.epochs {
        let loss = engine.loss_and_grad(&model, &mut grad);
        if !loss.is_finite() || grad.iter().any(|g| !g.is_finite()) {
            return Err(TrainError::Diverged { step: epoch, loss });
        }
        if loss <= REF_LOSS_CLIP {
            let norm = grad.iter().map(|g| g * g).sum::<f64>().sqrt();
            let coef = REF_CLIP_GRAD_NORM / (norm + 1e-6);
            if coef < 1.0 {
                grad.iter_mut().for_each(|g| *g *= coef);
            }
            adam.step(&mut model.theta, &grad);
        }
        epochs_run = epoch + 1;
        progress(epoch, loss);
        if config.patience > 0 && epoch - best_epoch >= config.patience {
            break;
        }
        if loss < best_loss {
            best_loss = loss;
            best_epoch = epoch;
            best_theta.clone_from(&model.theta);
        }
    }
    model.theta = best_theta;
    Ok((
        model,
        TrainReport {
            steps: epochs_run,
            final_loss: best_loss,
            seconds: started.elapsed().as_secs_f64(),
            loss: "velocity".into(),
            tail_loss: best_loss,
            clipped_steps: 0,
        },
    ))
}

/// `lasa bench`'s scores of a trained reference model on its shape (the same metrics, grid
/// and horizon as [`super::train::score_lasa`]).
pub fn score_lasa(
    model: &ReferenceEf,
    shape: &LasaShape,
) -> Result<crate::metrics::ShapeScores, crate::metrics::MetricError> {
    let count = shape.demos.len() as f64;
    let ends = shape.demos.iter().map(|d| d.pos[d.len() - 1]);
    let goal = ends.fold([0.0, 0.0], |g, p| [g[0] + p.x / count, g[1] + p.y / count]);
    let duration = shape.demos.iter().map(|d| d.duration_s()).sum::<f64>() / count;
    super::train::score_lasa_rollout(
        shape,
        &goal,
        super::train::CONVERGENCE_HORIZON_FACTOR * duration,
        |start, times, out| model.generate(start, times, out),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shape(name: &str) -> LasaShape {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/lasa");
        crate::lasa::load_shape(name, &dir).unwrap()
    }

    /// Savitzky-Golay against its closed form: the window-5 cubic smoother's centre weights
    /// are (-3, 12, 17, 12, -3) / 35, and any cubic passes unchanged, edges included.
    #[test]
    fn savgol_matches_the_closed_form_and_keeps_cubics() {
        let mut impulse = vec![0.0; 9];
        impulse[4] = 1.0;
        let out = savgol(&impulse, 5, 3).unwrap();
        let expected = [-3.0, 12.0, 17.0, 12.0, -3.0].map(|v| v / 35.0);
        for (k, e) in expected.iter().enumerate() {
            assert!((out[6 - k] - e).abs() < 1e-14, "{out:?}");
        }
        let cubic: Vec<f64> = (0..60)
            .map(|i| {
                let x = i as f64 * 0.1;
                0.3 - 1.2 * x + 0.5 * x * x - 0.07 * x * x * x
            })
            .collect();
        let smoothed = savgol(&cubic, 41, 3).unwrap();
        for (a, b) in smoothed.iter().zip(&cubic) {
            assert!((a - b).abs() < 1e-9, "{a} vs {b}");
        }
        assert!(savgol(&cubic[..40], 41, 3).is_none());
        assert!(savgol(&cubic, 40, 3).is_none());
    }

    /// The settings are the reference's (`main.py`, `data_utils.py`, `train_utils.py`).
    #[test]
    fn defaults_are_the_reference_settings() {
        let c = ReferenceConfig::default();
        assert_eq!((c.layers, c.features, c.speed_hidden), (10, 200, 100));
        assert_eq!(
            (c.length_scale, c.lr, c.epochs, c.patience),
            (0.45, 1e-4, 5000, 250)
        );
        assert_eq!((REF_DOWNSAMPLE, REF_START_CUT, REF_END_CUT), (4, 10, 5));
        assert_eq!((REF_SAVGOL_ORDER, REF_TOL_CUTTING), (3, 1.0));
        assert_eq!(
            (REF_CLIP_GRAD_NORM, REF_LOSS_CLIP, REF_WEIGHT_DECAY),
            (0.1, 1e3, 1e-10)
        );
        assert_eq!((LEAKY_SLOPE, REF_EPS), (0.01, 1e-12));
    }

    /// The data as the reference prepares it on Angle: 41-sample windows, dt 0.01 s, every
    /// demo ends at the goal, both axes span [-0.5, 0.5], velocities are forward differences.
    #[test]
    fn prepared_angle_data_follows_the_reference_pipeline() {
        let data = prepare(&shape("Angle")).unwrap();
        assert_eq!(data.dt, 0.01);
        assert_eq!(data.demos.len(), 7);
        for a in 0..2 {
            let col = data.x.iter().skip(a).step_by(2);
            let (lo, hi) = col.fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &v| {
                (l.min(v), h.max(v))
            });
            assert!((lo + 0.5).abs() < 1e-12 && (hi - 0.5).abs() < 1e-12);
        }
        for r in &data.demos {
            let last = r.end - 1;
            assert!((data.x[2 * last] - data.goal()[0]).abs() < 1e-12);
            assert!((data.x[2 * last + 1] - data.goal()[1]).abs() < 1e-12);
            assert_eq!(&data.xd[2 * last..2 * last + 2], &[0.0, 0.0]);
            let k = r.start;
            let fd = (data.x[2 * k + 2] - data.x[2 * k]) / data.dt;
            assert!((data.xd[2 * k] - fd).abs() < 1e-12);
            // 250 downsampled samples, 15 cut, then the slow ends.
            assert!(r.len() <= 235 && r.len() > 100, "{}", r.len());
        }
    }

    fn small(shape: &LasaShape, seed: u64) -> (ReferenceEf, ReferenceData) {
        let data = prepare(shape).unwrap();
        let config = ReferenceConfig {
            layers: 4,
            features: 12,
            speed_hidden: 6,
            seed,
            ..ReferenceConfig::default()
        };
        let mut model = ReferenceEf::new(&config, &data).unwrap();
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed + 5);
        for w in &mut model.theta[..model.speed_off] {
            *w = rng.random_range(-0.2..0.2);
        }
        (model, data)
    }

    /// The field in mm/s is the rollout's own velocity: [`ReferenceEf::generate`]'s first
    /// Euler node, one step of 4 raw samples after the start, is `x0 + 4 dt_raw v(x0)`
    /// exactly.
    #[test]
    fn the_field_in_mm_per_second_is_the_first_euler_step_of_the_rollout() {
        let sh = shape("Angle");
        let (model, _) = small(&sh, 4);
        let raw = model.raw_dt;
        let times: Vec<f64> = (0..=REF_DOWNSAMPLE).map(|k| k as f64 * raw).collect();
        for demo in [0, 3, 6] {
            let start = sh.demos[demo].pos[40];
            let start = [start.x, start.y];
            let mut out = vec![0.0; 2 * times.len()];
            model.generate(&start, &times, &mut out);
            let mut v = [0.0; 2];
            model.velocity_mm_s(&start, &mut v);
            let step = times[REF_DOWNSAMPLE];
            for a in 0..2 {
                let moved = (out[2 * REF_DOWNSAMPLE + a] - start[a]) / step;
                assert!(
                    (moved - v[a]).abs() < 1e-9 * (1.0 + v[a].abs()),
                    "demo {demo} axis {a}: the rollout moved at {moved} mm/s, the field says {}",
                    v[a]
                );
            }
            assert!(v[0].hypot(v[1]) > 0.0);
        }
    }

    /// A reproduction keeps the demonstration's sampling and goes on past its duration
    /// until within the tolerance of the goal, or stops at the cap.
    #[test]
    fn reproductions_finish_within_the_tolerance_or_at_the_cap() {
        let sh = shape("Line");
        let config = ReferenceConfig {
            layers: 2,
            features: 16,
            epochs: 40,
            threads: 1,
            ..ReferenceConfig::default()
        };
        let (model, _) = train_reference(&sh, &config, |_, _| {}).unwrap();
        let rollout = super::super::modulation::RolloutOptions::for_shape(&sh);
        let start = [sh.demos[0].pos[0].x, sh.demos[0].pos[0].y];
        // Far: arrived at the demo's duration; 1e-9 mm: never, the cap; 0.5 mm: either.
        let far = super::super::modulation::FinishOptions::within(1e3, &rollout, 4);
        assert_eq!(
            model.reproduce(&start, &rollout, &far).len(),
            rollout.samples
        );
        let never = super::super::modulation::FinishOptions::within(1e-9, &rollout, 2);
        assert_eq!(
            model.reproduce(&start, &rollout, &never).len(),
            2 * rollout.samples
        );
        for (tolerance, factor) in [(0.5, 4), (1e-9, 2)] {
            let finish =
                super::super::modulation::FinishOptions::within(tolerance, &rollout, factor);
            let points = model.reproduce(&start, &rollout, &finish);
            assert!(points.len() >= rollout.samples && points.len() <= finish.max_samples);
            let last = points[points.len() - 1];
            if points.len() < finish.max_samples {
                assert!(last[0].hypot(last[1]) <= tolerance, "{last:?}");
                let before = points[points.len() - 2];
                assert!(points.len() == rollout.samples || before[0].hypot(before[1]) > tolerance);
            }
            assert_eq!(points[0], start);
        }
    }

    /// The hand-written gradient against central finite differences of the loss, on every
    /// kind of weight (s, t, every speed-network tensor), on one and two threads; and the
    /// engine's velocities against [`ReferenceEf::velocity`].
    #[test]
    fn reference_gradient_matches_finite_differences() {
        let (model, data) = small(&shape("Sshape"), 3);
        let take = 90;
        let x = data.x[..2 * take].to_vec();
        let v: Vec<f64> = data.xd[..2 * take].iter().map(|c| c * 1.3 + 0.05).collect();
        let mut grads = Vec::new();
        let mut loss = 0.0;
        for threads in [1, 2] {
            let mut engine = ReferenceEngine::new(&model, x.clone(), v.clone(), threads);
            let mut g = vec![0.0; model.theta.len()];
            loss = engine.loss_and_grad(&model, &mut g);
            grads.push(g);
        }
        let scale = grads[0].iter().fold(0.0f64, |a, g| a.max(g.abs()));
        assert!(scale > 1e-6);
        for (a, b) in grads[0].iter().zip(&grads[1]) {
            assert!((a - b).abs() < 1e-12 * scale);
        }
        // The loss from the plain forward velocity.
        let mut direct = 0.0;
        for (p, w) in x.chunks_exact(2).zip(v.chunks_exact(2)) {
            let xd = model.velocity([p[0], p[1]]);
            for a in 0..2 {
                let r = (xd[a] - w[a]).abs();
                direct += if r < 1.0 { 0.5 * r * r } else { r - 0.5 };
            }
        }
        direct /= x.len() as f64;
        assert!(
            (direct - loss).abs() < 1e-12 * loss.max(1e-12),
            "{direct} vs {loss}"
        );
        let mut engine = ReferenceEngine::new(&model, x, v, 1);
        let mut scratch = vec![0.0; model.theta.len()];
        let h = 1e-6;
        let n = model.theta.len();
        let picks: Vec<usize> = (0..n).step_by(7).chain([n - 1, model.speed_off]).collect();
        for i in picks {
            let mut f = model.clone();
            f.theta[i] += h;
            let up = engine.loss_and_grad(&f, &mut scratch);
            f.theta[i] -= 2.0 * h;
            let down = engine.loss_and_grad(&f, &mut scratch);
            let fd = (up - down) / (2.0 * h);
            assert!(
                (fd - grads[0][i]).abs() < 1e-6 * scale,
                "theta[{i}]: finite difference {fd} vs {}",
                grads[0][i]
            );
        }
    }

    /// A small reference model trained on Line converges: the loss falls by half, the
    /// reproductions follow the demonstrations and every grid start reaches the goal.
    #[test]
    fn small_reference_training_converges_on_line() {
        let line = shape("Line");
        let config = ReferenceConfig {
            layers: 2,
            features: 20,
            speed_hidden: 16,
            epochs: 300,
            lr: 1e-3,
            ..ReferenceConfig::default()
        };
        let mut losses = Vec::new();
        let (model, report) = train_reference(&line, &config, |_, l| losses.push(l)).unwrap();
        assert!(report.final_loss < 0.5 * losses[0], "{losses:?}");
        let scores = score_lasa(&model, &line).unwrap();
        assert!(scores.dtw_mm < 5.0, "{scores:?}");
        assert!(scores.converged_fraction > 0.9, "{scores:?}");
    }
}

/// The reference side by side (run by hand: `cargo test --release -p impedance-lfd-core
/// reference_bench_rows -- --ignored --nocapture`): `REF_SHAPES` (comma list, default Angle,
/// GShape, Sshape), `REF_EPOCHS` (default the reference's 5000), `REF_SEED` (default 0);
/// per shape the prepared data's size and scaling, then the bench row.
#[cfg(test)]
mod timing {
    use super::*;

    #[test]
    #[ignore]
    fn reference_bench_rows() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/lasa");
        let names = std::env::var("REF_SHAPES").unwrap_or_else(|_| "Angle,GShape,Sshape".into());
        let var = |k: &str, d: u64| std::env::var(k).map_or(d, |v| v.parse().unwrap());
        let config = ReferenceConfig {
            epochs: var("REF_EPOCHS", REF_EPOCHS as u64) as usize,
            seed: var("REF_SEED", 0),
            ..ReferenceConfig::default()
        };
        for name in names.split(',') {
            let shape = crate::lasa::load_shape(name, &dir).unwrap();
            let data = prepare(&shape).unwrap();
            println!(
                "{name}: n {} dt {} scaling {:?} translation {:?}",
                data.x.len() / 2,
                data.dt,
                data.scaling,
                data.translation
            );
            let (model, report) = train_reference(&shape, &config, |_, _| {}).unwrap();
            let scores = score_lasa(&model, &shape).unwrap();
            if let Ok(path) = std::env::var("REF_DUMP") {
                // The reproductions from the demo starts, for checking a metric port.
                let reps: Vec<Vec<f64>> = shape
                    .demos
                    .iter()
                    .map(|d| {
                        let mut out = vec![0.0; 2 * d.len()];
                        model.generate(&d.pos_row_major()[..2], &d.t, &mut out);
                        out
                    })
                    .collect();
                let json = serde_json::json!({"name": name, "reps": reps});
                std::fs::write(format!("{path}-{name}.json"), json.to_string()).unwrap();
            }
            let mut row = serde_json::to_value(scores).unwrap();
            row["name"] = name.into();
            row["train_seconds"] = report.seconds.into();
            row["epochs_run"] = report.steps.into();
            row["best_loss"] = report.final_loss.into();
            println!("REFROW {row}");
        }
    }
}
