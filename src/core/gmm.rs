//! Gaussian mixture models fitted by EM, and Gaussian mixture regression (GMR).
//!
//! API contract (used by the stiffness baseline [25] and by KMP):
//! `Gmm::fit(&[DVector<f64>], k, &GmmOptions) -> Result<Gmm, GmmError>` and
//! `Gmm::regress(&self, input: &[f64]) -> Result<Gaussian, GmmError>`, conditioning on the
//! first `input.len()` dimensions and returning mean and covariance of the rest.
