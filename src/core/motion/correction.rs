//! A local correction map `L(z) = z + delta(z)` in front of the flow (`G' = G o L`), fitted
//! after training to the residuals of the path loss, near the demonstrations only.
//!
//! `delta` is a kernel regression of the residuals `r_j = G^{-1}(c_j y0) - z_j` (the rollout
//! point at a demo sample's phase minus the sample, normalised units): `delta(z) = m(z) sum_j
//! K_j(z) r_j / (sum_j K_j(z) + kappa)`, `K_j` a Gaussian of bandwidth `h` about sample `z_j`,
//! `kappa` fading it out away from the data, `m(z) = 1 - exp(-|z|^2 / (2 h^2))` keeping the
//! goal fixed. Then `G'(z_j) = G(z_j + delta(z_j))`, about `c_j y0`: the sample sits on its
//! demo's latent ray. `delta` is scaled down until its Jacobian's spectral norm is at most
//! [`MAX_LIPSCHITZ`] on the data and a grid about it, so `L` is a diffeomorphism (a
//! contraction perturbation of the identity) and `G'` keeps the stability of `G`. The
//! Gaussians are cut beyond 6 h (a step of at most `exp(-18)` of a residual).
//!
//! Why (README, "Local correction"): the smooth flow rounds off the demonstrations' sharp
//! turns by a few mm, and more capacity or steps to follow them bends the field away from
//! the data too; the correction follows them at a few mm and is the identity elsewhere.

use serde::{Deserialize, Serialize};

use super::model::{Flow, MAX_DIM};

/// The largest spectral norm of `d delta / dz` allowed after fitting.
pub const MAX_LIPSCHITZ: f64 = 0.5;

/// A loaded correction is refused above this Lipschitz bound (below 1, `L` is invertible).
const MAX_LOADED_LIPSCHITZ: f64 = 0.9;

/// Every this many training samples of a demo is a kernel centre.
pub const CENTRE_STRIDE: usize = 4;

/// The fade-out `kappa` of the kernel regression: about half a kernel's weight, so the
/// correction is near its full size where a demo passes and fades within about 2 h.
pub const FADE: f64 = 0.5;

/// The most kernel centres a correction may have: a fit thins its centres to stay within
/// it, and a loaded one with more is refused, so checking one on load stays cheap (the
/// LASA shapes have 1750).
pub const MAX_CENTRES: usize = 20_000;

/// The fitted correction, normalised units.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LocalCorrection {
    dim: usize,
    /// Kernel centres, row-major `n x dim`.
    centres: Vec<f64>,
    /// Residual at each centre, row-major `n x dim` (already scaled).
    residuals: Vec<f64>,
    bandwidth: f64,
    fade: f64,
}

impl LocalCorrection {
    /// Fits the correction of `flow` to the demos `pos` (per demo, row-major normalised
    /// samples relative to the goal), every `stride`-th sample a centre (every more, if
    /// that would exceed [`MAX_CENTRES`]).
    pub fn fit(flow: &Flow, pos: &[Vec<f64>], bandwidth: f64, fade: f64, stride: usize) -> Self {
        let mut out = Self::residuals_of(flow, pos, bandwidth, fade, stride);
        let worst = out.lipschitz_bound(120);
        if worst > MAX_LIPSCHITZ {
            let k = MAX_LIPSCHITZ / worst;
            for r in &mut out.residuals {
                *r *= k;
            }
        }
        out
    }

    /// The unscaled kernel regression of the path loss's residuals.
    fn residuals_of(
        flow: &Flow,
        pos: &[Vec<f64>],
        bandwidth: f64,
        fade: f64,
        stride: usize,
    ) -> Self {
        let d = flow.dim();
        let samples: usize = pos.iter().map(|demo| demo.len() / d).sum();
        // At most ceil(n / stride) centres a demo: within the budget plus one per demo.
        let budget = MAX_CENTRES.saturating_sub(pos.len()).max(1);
        let stride = stride.max(1).max(samples.div_ceil(budget));
        let mut centres = Vec::new();
        let mut residuals = Vec::new();
        for demo in pos {
            let mut y0 = [0.0; MAX_DIM];
            y0[..d].copy_from_slice(&demo[..d]);
            flow.forward_point(&mut y0[..d]);
            let r0sq: f64 = y0[..d].iter().map(|v| v * v).sum();
            if r0sq <= 0.0 {
                continue;
            }
            for x in demo.chunks_exact(d).step_by(stride) {
                let mut y = [0.0; MAX_DIM];
                y[..d].copy_from_slice(x);
                flow.forward_point(&mut y[..d]);
                let c = (y[..d].iter().zip(&y0[..d]).map(|(a, b)| a * b).sum::<f64>() / r0sq)
                    .clamp(0.0, 1.0);
                let mut p = [0.0; MAX_DIM];
                for a in 0..d {
                    p[a] = c * y0[a];
                }
                flow.inverse_point(&mut p[..d]);
                centres.extend_from_slice(x);
                residuals.extend((0..d).map(|a| p[a] - x[a]));
            }
        }
        Self {
            dim: d,
            centres,
            residuals,
            bandwidth,
            fade,
        }
    }

    /// The largest spectral norm of `d delta / dz` over the centres and, in 2-D and 3-D, an
    /// `n`-per-side grid (`n / 4` in 3-D) over their bounding box plus 3 h.
    pub fn lipschitz_bound(&self, n: usize) -> f64 {
        let d = self.dim;
        let (lo, hi) = self.support_box(3.0);
        let mut worst: f64 = 0.0;
        let mut jac = [0.0; MAX_DIM * MAX_DIM];
        let mut dz = [0.0; MAX_DIM];
        let mut probe = |p: &[f64]| {
            self.displacement(p, &mut dz[..d], Some(&mut jac[..d * d]));
            worst = worst.max(spectral_norm(&jac[..d * d], d));
        };
        for c in self.centres.chunks_exact(d) {
            probe(c);
        }
        let side = match d {
            2 => n,
            3 => (n / 4).max(2),
            _ => 0,
        };
        if side > 0 && !self.centres.is_empty() {
            let mut p = [0.0; MAX_DIM];
            for idx in 0..(side + 1).pow(d as u32) {
                let mut rem = idx;
                for a in 0..d {
                    p[a] = lo[a] + (hi[a] - lo[a]) * (rem % (side + 1)) as f64 / side as f64;
                    rem /= side + 1;
                }
                probe(&p[..d]);
            }
        }
        worst
    }

    /// The centres' bounding box widened by `bandwidths` times the bandwidth on each side
    /// (per axis; the first `dim` entries).
    fn support_box(&self, bandwidths: f64) -> ([f64; MAX_DIM], [f64; MAX_DIM]) {
        let reach = bandwidths * self.bandwidth;
        let mut lo = [f64::INFINITY; MAX_DIM];
        let mut hi = [f64::NEG_INFINITY; MAX_DIM];
        for c in self.centres.chunks_exact(self.dim) {
            for a in 0..self.dim {
                lo[a] = lo[a].min(c[a] - reach);
                hi[a] = hi[a].max(c[a] + reach);
            }
        }
        (lo, hi)
    }

    /// Checks a loaded correction for `dim` dimensions: sizes, finite values, a positive
    /// bandwidth and a Lipschitz bound below 1 (so `L` is invertible).
    pub fn validate(&self, dim: usize) -> Result<(), &'static str> {
        if self.dim != dim {
            return Err("its dim differs from the flow's");
        }
        if self.centres.len() != self.residuals.len() || !self.centres.len().is_multiple_of(dim) {
            return Err("centres and residuals must both hold dim numbers per centre");
        }
        if self.len() > MAX_CENTRES {
            return Err("more than 20000 centres");
        }
        if !(self.bandwidth.is_finite() && self.bandwidth > 0.0) {
            return Err("bandwidth must be finite and positive");
        }
        if !(self.fade.is_finite() && self.fade >= 0.0) {
            return Err("fade must be finite and >= 0");
        }
        if self
            .centres
            .iter()
            .chain(&self.residuals)
            .any(|v| !v.is_finite())
        {
            return Err("every centre and residual must be finite");
        }
        if self.lipschitz_bound(60) > MAX_LOADED_LIPSCHITZ {
            return Err("its Jacobian's norm exceeds 0.9 (the map would not be invertible)");
        }
        Ok(())
    }

    /// Number of kernel centres.
    pub fn len(&self) -> usize {
        self.centres.len() / self.dim.max(1)
    }

    /// Whether there are no centres.
    pub fn is_empty(&self) -> bool {
        self.centres.is_empty()
    }

    /// `delta(z)` into `out`; with `jac`, also `d delta / dz` (row-major).
    pub fn displacement(&self, z: &[f64], out: &mut [f64], jac: Option<&mut [f64]>) {
        let d = self.dim;
        let inv2h2 = 1.0 / (2.0 * self.bandwidth * self.bandwidth);
        let cut = 36.0; // exp(-18): beyond 6 h.
        let mut sum_k = 0.0;
        let mut num = [0.0; MAX_DIM];
        let mut dsum = [0.0; MAX_DIM];
        let mut dnum = [0.0; MAX_DIM * MAX_DIM];
        let want_jac = jac.is_some();
        for (c, r) in self
            .centres
            .chunks_exact(d)
            .zip(self.residuals.chunks_exact(d))
        {
            let mut q = 0.0;
            for a in 0..d {
                q += (z[a] - c[a]).powi(2);
            }
            let e = q * inv2h2;
            if e > cut {
                continue;
            }
            let k = (-e).exp();
            sum_k += k;
            for a in 0..d {
                num[a] += k * r[a];
            }
            if want_jac {
                // dK/dz_b = -K (z_b - c_b) / h^2
                for b in 0..d {
                    let g = -k * (z[b] - c[b]) * 2.0 * inv2h2;
                    dsum[b] += g;
                    for a in 0..d {
                        dnum[a * d + b] += g * r[a];
                    }
                }
            }
        }
        let den = sum_k + self.fade;
        let r2: f64 = z[..d].iter().map(|v| v * v).sum();
        let em = (-r2 * inv2h2).exp();
        let m = 1.0 - em;
        for a in 0..d {
            out[a] = m * num[a] / den;
        }
        if let Some(jac) = jac {
            for a in 0..d {
                let f = num[a] / den;
                for b in 0..d {
                    // d(num/den)/dz_b = (dnum_ab den - num_a dsum_b) / den^2
                    let df = (dnum[a * d + b] * den - num[a] * dsum[b]) / (den * den);
                    let dm = em * z[b] * 2.0 * inv2h2;
                    jac[a * d + b] = m * df + dm * f;
                }
            }
        }
    }

    /// `L(z) = z + delta(z)` in place.
    pub fn forward(&self, z: &mut [f64]) {
        let d = self.dim;
        let mut dz = [0.0; MAX_DIM];
        self.displacement(&z[..d], &mut dz[..d], None);
        for a in 0..d {
            z[a] += dz[a];
        }
    }

    /// `L^{-1}(y)` in place, by Newton's method from `y` (a fixed-point step `z = y -
    /// delta(z)` where `I + d delta / dz` cannot be solved); `delta` is a contraction.
    pub fn inverse(&self, y: &mut [f64]) {
        let d = self.dim;
        let mut target = [0.0; MAX_DIM];
        target[..d].copy_from_slice(&y[..d]);
        let mut z = target;
        let mut dz = [0.0; MAX_DIM];
        let mut jac = [0.0; MAX_DIM * MAX_DIM];
        for _ in 0..60 {
            self.displacement(&z[..d], &mut dz[..d], Some(&mut jac[..d * d]));
            let mut res = [0.0; MAX_DIM];
            let mut norm = 0.0;
            for a in 0..d {
                res[a] = z[a] + dz[a] - target[a];
                norm += res[a] * res[a];
            }
            if norm < 1e-26 {
                break;
            }
            for a in 0..d {
                jac[a * d + a] += 1.0;
            }
            let m = nalgebra::DMatrix::from_row_slice(d, d, &jac[..d * d]);
            let rhs = nalgebra::DVector::from_row_slice(&res[..d]);
            match m.lu().solve(&rhs) {
                Some(step) => {
                    for a in 0..d {
                        z[a] -= step[a];
                    }
                }
                None => {
                    for a in 0..d {
                        z[a] = target[a] - dz[a];
                    }
                }
            }
        }
        y[..d].copy_from_slice(&z[..d]);
    }
}

/// Grid spacing of [`CorrectionTable`] per bandwidth.
const TABLE_STEPS_PER_BANDWIDTH: f64 = 6.0;

/// The most nodes per side of a [`CorrectionTable`].
const TABLE_MAX_SIDE: usize = 400;

/// A 2-D correction tabulated on a grid over its support (the centres' box plus 6 h, where
/// `delta` is exactly 0 beyond), bilinear between nodes: for fast rollouts, as the flow's
/// inference tables are. At `h / 6` spacing it is within 0.2 % of the largest residual (test
/// `the_table_agrees_with_the_exact_correction`).
#[derive(Debug, Clone, PartialEq)]
pub struct CorrectionTable {
    lo: [f64; 2],
    step: f64,
    side: [usize; 2],
    /// Row-major over `(i, j)`, `i` along axis 0: `delta` at the nodes.
    values: Vec<[f64; 2]>,
}

impl CorrectionTable {
    /// The table of a 2-D correction (`None` in other dimensions or without centres).
    pub fn build(c: &LocalCorrection) -> Option<Self> {
        if c.dim != 2 || c.is_empty() {
            return None;
        }
        let (lo, hi) = c.support_box(6.0);
        let (lo, hi) = ([lo[0], lo[1]], [hi[0], hi[1]]);
        let span = (hi[0] - lo[0]).max(hi[1] - lo[1]);
        let step = (c.bandwidth / TABLE_STEPS_PER_BANDWIDTH).max(span / TABLE_MAX_SIDE as f64);
        let side = [0, 1].map(|a| ((hi[a] - lo[a]) / step).ceil() as usize + 1);
        let mut values = Vec::with_capacity(side[0] * side[1]);
        for i in 0..side[0] {
            for j in 0..side[1] {
                let z = [lo[0] + i as f64 * step, lo[1] + j as f64 * step];
                let mut out = [0.0; 2];
                c.displacement(&z, &mut out, None);
                values.push(out);
            }
        }
        Some(Self {
            lo,
            step,
            side,
            values,
        })
    }

    /// `delta(z)`, bilinear; 0 outside the grid.
    pub fn displacement(&self, z: &[f64]) -> [f64; 2] {
        let u = (z[0] - self.lo[0]) / self.step;
        let v = (z[1] - self.lo[1]) / self.step;
        if !(u >= 0.0 && v >= 0.0) {
            return [0.0; 2];
        }
        let (i, j) = (u.floor() as usize, v.floor() as usize);
        if i + 1 >= self.side[0] || j + 1 >= self.side[1] {
            return [0.0; 2];
        }
        let (fu, fv) = (u - i as f64, v - j as f64);
        let at = |i: usize, j: usize| self.values[i * self.side[1] + j];
        let (a, b, c, d) = (at(i, j), at(i + 1, j), at(i, j + 1), at(i + 1, j + 1));
        [0, 1].map(|k| {
            (1.0 - fu) * ((1.0 - fv) * a[k] + fv * c[k]) + fu * ((1.0 - fv) * b[k] + fv * d[k])
        })
    }

    /// `L(z)` in place.
    pub fn forward(&self, z: &mut [f64]) {
        let dz = self.displacement(z);
        z[0] += dz[0];
        z[1] += dz[1];
    }

    /// `L^{-1}(y)` in place, by the fixed-point iteration `z = y - delta(z)` (a contraction).
    pub fn inverse(&self, y: &mut [f64]) {
        let target = [y[0], y[1]];
        let mut z = target;
        for _ in 0..80 {
            let dz = self.displacement(&z);
            let next = [target[0] - dz[0], target[1] - dz[1]];
            let moved = (next[0] - z[0]).abs() + (next[1] - z[1]).abs();
            z = next;
            if moved < 1e-14 {
                break;
            }
        }
        y[0] = z[0];
        y[1] = z[1];
    }
}

/// The spectral norm of a `d x d` row-major matrix.
fn spectral_norm(m: &[f64], d: usize) -> f64 {
    let a = nalgebra::DMatrix::from_row_slice(d, d, m);
    a.singular_values().max()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> LocalCorrection {
        LocalCorrection {
            dim: 2,
            centres: vec![0.3, 0.1, 0.35, 0.12, 0.4, 0.15, -0.2, 0.5],
            residuals: vec![0.01, -0.02, 0.015, -0.01, 0.02, 0.0, -0.01, 0.01],
            bandwidth: 0.05,
            fade: 0.5,
        }
    }

    /// `inverse(forward(z)) = z` to 1e-12 at each point.
    fn assert_round_trip(
        forward: impl Fn(&mut [f64]),
        inverse: impl Fn(&mut [f64]),
        points: &[[f64; 2]],
    ) {
        for z in points {
            let mut y = *z;
            forward(&mut y);
            inverse(&mut y);
            let gap = (y[0] - z[0]).abs().max((y[1] - z[1]).abs());
            assert!(gap < 1e-12, "{z:?} -> {y:?}");
        }
    }

    #[test]
    fn a_fit_thins_its_centres_to_the_bound() {
        let flow = Flow::new(super::super::model::FlowConfig {
            dim: 2,
            layers: 2,
            features: 8,
            ..super::super::model::FlowConfig::default()
        })
        .unwrap();
        // Eleven demos of 9001 samples: 24761 centres at stride 4, more than the bound.
        let pos: Vec<Vec<f64>> = (0..11)
            .map(|n| {
                (0..9001)
                    .flat_map(|k| {
                        let s = 1.0 - k as f64 / 9000.0;
                        [s * (0.5 + 0.01 * n as f64), s * 0.3]
                    })
                    .collect()
            })
            .collect();
        let c = LocalCorrection::residuals_of(&flow, &pos, 0.1, FADE, CENTRE_STRIDE);
        assert!(
            c.len() <= MAX_CENTRES && c.len() > MAX_CENTRES / 2,
            "{}",
            c.len()
        );
    }

    #[test]
    fn the_displacement_jacobian_matches_central_differences() {
        let c = sample();
        for z in [
            [0.32, 0.11],
            [0.0, 0.0],
            [0.05, -0.03],
            [-0.18, 0.47],
            [0.9, 0.9],
        ] {
            let mut jac = [0.0; 4];
            let mut out = [0.0; 2];
            c.displacement(&z, &mut out, Some(&mut jac));
            for b in 0..2 {
                let h = 1e-6;
                let (mut zp, mut zm) = (z, z);
                zp[b] += h;
                zm[b] -= h;
                let (mut p, mut m) = ([0.0; 2], [0.0; 2]);
                c.displacement(&zp, &mut p, None);
                c.displacement(&zm, &mut m, None);
                for a in 0..2 {
                    let fd = (p[a] - m[a]) / (2.0 * h);
                    assert!(
                        (fd - jac[a * 2 + b]).abs() < 1e-7,
                        "{z:?} {a}{b}: {fd} vs {}",
                        jac[a * 2 + b]
                    );
                }
            }
        }
    }

    #[test]
    fn the_table_agrees_with_the_exact_correction() {
        let c = sample();
        let table = CorrectionTable::build(&c).unwrap();
        let peak = c.residuals.iter().fold(0.0f64, |m, r| m.max(r.abs()));
        let mut worst: f64 = 0.0;
        for i in 0..200 {
            for j in 0..200 {
                let z = [-0.6 + 1.4 * i as f64 / 199.0, -0.3 + 1.2 * j as f64 / 199.0];
                let mut exact = [0.0; 2];
                c.displacement(&z, &mut exact, None);
                let tab = table.displacement(&z);
                worst = worst.max((exact[0] - tab[0]).abs().max((exact[1] - tab[1]).abs()));
            }
        }
        println!("table: worst {worst:.3e} of the largest residual {peak:.3e}");
        assert!(worst < 0.01 * peak, "{worst} of {peak}");
        assert_round_trip(
            |z| table.forward(z),
            |y| table.inverse(y),
            &[[0.32, 0.11], [0.05, -0.03], [-0.18, 0.47], [3.0, 3.0]],
        );
        // The goal is not a node: it stays fixed to rounding.
        let at_goal = table.displacement(&[0.0, 0.0]);
        assert!(
            at_goal[0].abs() < 1e-20 && at_goal[1].abs() < 1e-20,
            "{at_goal:?}"
        );
    }

    #[test]
    fn the_inverse_undoes_the_map_and_the_goal_stays() {
        let c = sample();
        assert_round_trip(
            |z| c.forward(z),
            |y| c.inverse(y),
            &[[0.32, 0.11], [0.05, -0.03], [-0.18, 0.47], [0.37, 0.13]],
        );
        let mut g = [0.0, 0.0];
        c.forward(&mut g);
        assert_eq!(g, [0.0, 0.0]);
    }
}
