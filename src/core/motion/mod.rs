//! Motion learning: the modified SDS-EF flow (eq. 3-10), its modulation by via points and
//! obstacles (eq. 11-14), and the baselines (original SDS-EF, KMP).
//!
//! Everything that shapes a motion without retraining works through [`LatentMotion`], so
//! it can be tested with a hand-made diffeomorphism as well as a trained network.

pub mod analytic;
pub mod correction;
pub mod coupling;
pub mod figures;
pub mod kmp;
pub mod model;
pub mod modulation;
pub mod reference_ef;
pub mod train;

/// A learned stable point-to-point motion: a diffeomorphism `G` from task space, in the
/// data's own units with the goal at the origin, to a latent space where the motion is
/// `yd = -alpha y` (eq. 4), so `y(t) = G(x0) e^{-alpha t}` (eq. 5) and `G(0) = 0`; or, with a
/// positive [`LatentMotion::latent_offset`] `eps`, the finite-time law
/// `yd = -alpha (y + eps y / |y|)` along the same latent rays (see [`latent_scale`]).
///
/// Slices have length [`LatentMotion::dim`]; implementations must not allocate.
pub trait LatentMotion: Send + Sync {
    /// Dimension of task and latent space (2 for LASA, 3 for the robot).
    fn dim(&self) -> usize;
    /// Latent convergence rate `alpha`, 1/s.
    fn alpha(&self) -> f64;
    /// `y = G(x)`.
    fn to_latent(&self, x: &[f64], y: &mut [f64]);
    /// `x = G^{-1}(y)`.
    #[expect(
        clippy::wrong_self_convention,
        reason = "the inverse map of `to_latent`, named for its direction, not a constructor"
    )]
    fn from_latent(&self, y: &[f64], x: &mut [f64]);
    /// The latent offset `eps` of the finite-time law (0: eq. 4 as in the paper), latent
    /// units.
    fn latent_offset(&self) -> f64 {
        0.0
    }
    /// The nominal latent motion from `y0` at time `t`: `y0` times [`latent_scale`].
    fn latent_at(&self, y0: &[f64], t: f64, y: &mut [f64]) {
        let r0 = y0.iter().map(|v| v * v).sum::<f64>().sqrt();
        let c = latent_scale(self.alpha(), self.latent_offset(), r0, t);
        for (yi, v) in y.iter_mut().zip(y0) {
            *yi = v * c;
        }
    }
}

/// `c(t)` with `y(t) = c(t) y0` for the latent law `yd = -alpha (y + eps y / |y|)`, `r0 =
/// |y0|`: the radius `r(t) = (r0 + eps) e^{-alpha t} - eps` falls to 0 at `t* = ln(1 + r0 /
/// eps) / alpha` and stays there, so `c = max(0, (1 + eps / r0) e^{-alpha t} - eps / r0)`.
/// `eps = 0` is eq. (5), `c = e^{-alpha t}`. `V = |y|^2 / 2` falls at least as fast as under
/// eq. (4) (`dV/dt = -alpha (|y|^2 + eps |y|)`), so every start still converges, and reaches
/// the goal at `t*` instead of never; the latent speed drops from `alpha eps` to 0 there.
pub fn latent_scale(alpha: f64, eps: f64, r0: f64, t: f64) -> f64 {
    let decay = (-alpha * t).exp();
    if eps <= 0.0 {
        return decay;
    }
    if r0 <= 0.0 {
        return 0.0;
    }
    let q = eps / r0;
    ((1.0 + q) * decay - q).max(0.0)
}

/// `d c / d r0` of [`latent_scale`] (0 once the motion has arrived, and for `eps = 0`).
pub fn latent_scale_d_r0(alpha: f64, eps: f64, r0: f64, t: f64) -> f64 {
    if eps <= 0.0 || r0 <= 0.0 || latent_scale(alpha, eps, r0, t) <= 0.0 {
        return 0.0;
    }
    eps / (r0 * r0) * (1.0 - (-alpha * t).exp())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The closed form against RK4 integration of `rd = -alpha (r + eps)` (clipped at the
    /// origin), its arrival time, the eq. (5) limit and `dc/dr0` against finite differences.
    #[test]
    fn latent_scale_is_the_finite_time_law_in_closed_form() {
        let (alpha, eps) = (1.3, 0.07);
        for r0 in [0.05, 0.5, 2.0] {
            let dt = 1e-4;
            let mut r: f64 = r0;
            let f = |r: f64| -alpha * (r + eps);
            for k in 1..=40_000 {
                let (k1, k2) = (f(r), f(r + 0.5 * dt * f(r)));
                let k3 = f(r + 0.5 * dt * k2);
                let k4 = f(r + dt * k3);
                r = (r + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)).max(0.0);
                let t = k as f64 * dt;
                let closed = latent_scale(alpha, eps, r0, t) * r0;
                // One step of slack across the arrival, where the RK4 clip lands.
                assert!(
                    (closed - r).abs() < 1e-9 + 2.0 * alpha * eps * dt,
                    "{r0} {t}"
                );
            }
            let arrival = (1.0 + r0 / eps).ln() / alpha;
            assert!(latent_scale(alpha, eps, r0, arrival - 1e-6) > 0.0);
            assert_eq!(latent_scale(alpha, eps, r0, arrival + 1e-6), 0.0);
            assert_eq!(latent_scale(alpha, eps, r0, 10.0 * arrival), 0.0);
            for t in [0.0, 0.3, 0.6 * arrival] {
                assert_eq!(latent_scale(alpha, 0.0, r0, t), (-alpha * t).exp());
                let h = 1e-6;
                let fd = (latent_scale(alpha, eps, r0 + h, t)
                    - latent_scale(alpha, eps, r0 - h, t))
                    / (2.0 * h);
                assert!(
                    (fd - latent_scale_d_r0(alpha, eps, r0, t)).abs() < 1e-6 * (1.0 + fd.abs())
                );
            }
        }
    }
}
