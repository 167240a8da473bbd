//! Motion learning: the modified SDS-EF flow (eq. 3-10), its modulation by via points and
//! obstacles (eq. 11-14), and the baselines (original SDS-EF, KMP).
//!
//! Everything that shapes a motion without retraining works through [`LatentMotion`], so
//! it can be tested with a hand-made diffeomorphism as well as a trained network.

pub mod analytic;
pub mod baseline;
pub mod figures;
pub mod kmp;
pub mod model;
pub mod modulation;
pub mod train;

/// A learned stable point-to-point motion: a diffeomorphism `G` from task space, in the
/// data's own units with the goal at the origin, to a latent space where the motion is
/// `yd = -alpha y` (eq. 4), so `y(t) = G(x0) e^{-alpha t}` (eq. 5) and `G(0) = 0`.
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
    fn from_latent(&self, y: &[f64], x: &mut [f64]);
}
