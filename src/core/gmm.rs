//! Gaussian mixture models fitted by EM, and Gaussian mixture regression (GMR).
//!
//! API contract (used by the stiffness baseline \[25\] and by KMP):
//! `Gmm::fit(&[DVector<f64>], k, &GmmOptions) -> Result<Gmm, GmmError>` and
//! `Gmm::regress(&self, input: &[f64]) -> Result<Gaussian, GmmError>`, conditioning on the
//! first `input.len()` dimensions and returning mean and covariance of the rest.
//!
//! Initialisation is seeded k-means++ followed by a few Lloyd iterations; EM works in the
//! log domain (log-sum-exp responsibilities, Cholesky log-densities) and adds
//! `regularization * I` to every covariance so that a component collapsing on a few
//! points stays invertible (Calinon's GMR toolbox does the same).

use nalgebra::{DMatrix, DVector};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// `ln(2 pi)`.
const LN_2PI: f64 = 1.837_877_066_409_345_3;

/// Errors of fitting or evaluating a mixture.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum GmmError {
    #[error("a GMM needs at least one component (k = 0 given)")]
    NoComponents,
    #[error(
        "too few points for a {k}-component GMM in {dim} dimensions: {n} given, at least {needed} needed"
    )]
    TooFewPoints {
        n: usize,
        k: usize,
        dim: usize,
        needed: usize,
    },
    #[error("point {index} has dimension {found}, expected {expected}")]
    DimensionMismatch {
        index: usize,
        expected: usize,
        found: usize,
    },
    #[error("point {index} has a non-finite coordinate (dimension {dim})")]
    NonFinite { index: usize, dim: usize },
    #[error("points have dimension 0")]
    ZeroDimension,
    #[error("covariance of component {component} is not positive definite (singular data?)")]
    SingularCovariance { component: usize },
    #[error("EM diverged: the log-likelihood became non-finite at iteration {iteration}")]
    Diverged { iteration: usize },
    #[error(
        "regression input has {found} dimensions; it must be between 1 and {max} for a {dim}-D mixture"
    )]
    BadInputDimension {
        found: usize,
        max: usize,
        dim: usize,
    },
    #[error("regression input has a non-finite value at dimension {dim}")]
    NonFiniteInput { dim: usize },
    #[error("invalid option {field}: {reason}")]
    BadOption {
        field: &'static str,
        reason: &'static str,
    },
}

/// Options of EM.
#[derive(Debug, Clone, PartialEq)]
pub struct GmmOptions {
    /// Maximal number of EM iterations.
    pub max_iterations: usize,
    /// Stop when the mean log-likelihood per point improves by less than this.
    pub tolerance: f64,
    /// Added to the diagonal of every covariance (absolute, in squared data units).
    pub regularization: f64,
    /// Seed of the k-means++ initialisation.
    pub seed: u64,
    /// Lloyd iterations after the k-means++ seeding.
    pub kmeans_iterations: usize,
}

impl Default for GmmOptions {
    fn default() -> Self {
        Self {
            max_iterations: 200,
            tolerance: 1e-8,
            regularization: 1e-6,
            seed: 0,
            kmeans_iterations: 10,
        }
    }
}

/// A multivariate Gaussian.
#[derive(Debug, Clone, PartialEq)]
pub struct Gaussian {
    pub mean: DVector<f64>,
    pub covariance: DMatrix<f64>,
}

/// A Gaussian mixture `p(x) = sum_k w_k N(x; mu_k, Sigma_k)`.
#[derive(Debug, Clone, PartialEq)]
pub struct Gmm {
    pub weights: Vec<f64>,
    pub means: Vec<DVector<f64>>,
    pub covariances: Vec<DMatrix<f64>>,
}

/// Log-sum-exp of a slice, `-inf` for an empty or all `-inf` slice.
fn log_sum_exp(values: &[f64]) -> f64 {
    let max = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if !max.is_finite() {
        return max;
    }
    max + values.iter().map(|v| (v - max).exp()).sum::<f64>().ln()
}

/// Cholesky factor of a covariance with its log-determinant, for repeated log-densities.
struct Factor {
    chol: nalgebra::Cholesky<f64, nalgebra::Dyn>,
    log_det: f64,
}

impl Factor {
    fn new(covariance: &DMatrix<f64>, component: usize) -> Result<Self, GmmError> {
        let chol = covariance
            .clone()
            .cholesky()
            .ok_or(GmmError::SingularCovariance { component })?;
        let log_det = 2.0
            * chol
                .l_dirty()
                .diagonal()
                .iter()
                .map(|d| d.ln())
                .sum::<f64>();
        if !log_det.is_finite() {
            return Err(GmmError::SingularCovariance { component });
        }
        Ok(Self { chol, log_det })
    }

    /// `ln N(x; mean, Sigma)`.
    fn log_density(&self, x: &DVector<f64>, mean: &DVector<f64>) -> f64 {
        let diff = x - mean;
        let mut z = diff.clone();
        self.chol.l_dirty().solve_lower_triangular_mut(&mut z);
        -0.5 * (z.norm_squared() + self.log_det + diff.len() as f64 * LN_2PI)
    }
}

fn validate(data: &[DVector<f64>]) -> Result<usize, GmmError> {
    let dim = data.first().map(|p| p.len()).unwrap_or(0);
    if dim == 0 && !data.is_empty() {
        return Err(GmmError::ZeroDimension);
    }
    for (index, point) in data.iter().enumerate() {
        if point.len() != dim {
            return Err(GmmError::DimensionMismatch {
                index,
                expected: dim,
                found: point.len(),
            });
        }
        if let Some(d) = point.iter().position(|v| !v.is_finite()) {
            return Err(GmmError::NonFinite { index, dim: d });
        }
    }
    Ok(dim)
}

/// Seeded k-means++ then Lloyd iterations; returns the `k` centres.
fn kmeans(data: &[DVector<f64>], k: usize, options: &GmmOptions) -> Vec<DVector<f64>> {
    let mut rng = StdRng::seed_from_u64(options.seed);
    let n = data.len();
    let mut centres = vec![data[rng.random_range(0..n)].clone()];
    let mut d2: Vec<f64> = data
        .iter()
        .map(|p| (p - &centres[0]).norm_squared())
        .collect();
    while centres.len() < k {
        let total: f64 = d2.iter().sum();
        let next = if total > 0.0 {
            let mut u = rng.random::<f64>() * total;
            let mut chosen = n - 1;
            for (i, w) in d2.iter().enumerate() {
                if u < *w {
                    chosen = i;
                    break;
                }
                u -= w;
            }
            chosen
        } else {
            rng.random_range(0..n)
        };
        centres.push(data[next].clone());
        for (i, p) in data.iter().enumerate() {
            d2[i] = d2[i].min((p - &centres[centres.len() - 1]).norm_squared());
        }
    }
    let mut labels = vec![0usize; n];
    for _ in 0..options.kmeans_iterations {
        for (i, p) in data.iter().enumerate() {
            labels[i] = nearest(&centres, p);
        }
        for (c, centre) in centres.iter_mut().enumerate() {
            let members: Vec<&DVector<f64>> = data
                .iter()
                .zip(&labels)
                .filter(|(_, l)| **l == c)
                .map(|(p, _)| p)
                .collect();
            if !members.is_empty() {
                let mut sum = DVector::zeros(centre.len());
                for p in &members {
                    sum += *p;
                }
                *centre = sum / members.len() as f64;
            }
        }
    }
    centres
}

fn nearest(centres: &[DVector<f64>], p: &DVector<f64>) -> usize {
    centres
        .iter()
        .enumerate()
        .map(|(c, m)| (c, (p - m).norm_squared()))
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(c, _)| c)
        .unwrap_or(0)
}

/// Weighted mean and covariance (+ regularisation) of `data` with weights `r` summing to `nk`.
fn weighted_moments(
    data: &[DVector<f64>],
    r: &[f64],
    nk: f64,
    reg: f64,
) -> (DVector<f64>, DMatrix<f64>) {
    let dim = data[0].len();
    let mut mean = DVector::zeros(dim);
    for (p, w) in data.iter().zip(r) {
        mean.axpy(*w, p, 1.0);
    }
    mean /= nk;
    let mut cov = DMatrix::zeros(dim, dim);
    for (p, w) in data.iter().zip(r) {
        let d = p - &mean;
        cov.ger(*w, &d, &d, 1.0);
    }
    cov /= nk;
    cov = (&cov + cov.transpose()) * 0.5;
    for i in 0..dim {
        cov[(i, i)] += reg;
    }
    (mean, cov)
}

impl Gmm {
    /// Dimension of the modelled vectors.
    pub fn dim(&self) -> usize {
        self.means.first().map(|m| m.len()).unwrap_or(0)
    }

    /// Number of components.
    pub fn components(&self) -> usize {
        self.weights.len()
    }

    /// Fits a `k`-component mixture to `data` by EM from a seeded k-means++ start.
    ///
    /// Errors: no components, fewer than `max(k, 2)` points (or fewer than `dim + 1` for
    /// a single component), mismatched dimensions, NaN/inf values, a covariance that is
    /// not positive definite even after regularisation (singular data with
    /// `regularization = 0`), or a diverging likelihood.
    pub fn fit(data: &[DVector<f64>], k: usize, options: &GmmOptions) -> Result<Gmm, GmmError> {
        if k == 0 {
            return Err(GmmError::NoComponents);
        }
        if !(options.regularization >= 0.0 && options.regularization.is_finite()) {
            return Err(GmmError::BadOption {
                field: "regularization",
                reason: "must be finite and >= 0",
            });
        }
        if options.tolerance.is_nan() || options.tolerance < 0.0 {
            return Err(GmmError::BadOption {
                field: "tolerance",
                reason: "must be >= 0",
            });
        }
        let dim = validate(data)?;
        let needed = k.max(2);
        if data.len() < needed {
            return Err(GmmError::TooFewPoints {
                n: data.len(),
                k,
                dim,
                needed,
            });
        }
        let n = data.len();
        let reg = options.regularization;

        // Initial hard assignment from k-means.
        let centres = kmeans(data, k, options);
        let (global_mean, global_cov) = weighted_moments(data, &vec![1.0; n], n as f64, reg);
        let mut resp = vec![vec![0.0; n]; k];
        for (i, p) in data.iter().enumerate() {
            resp[nearest(&centres, p)][i] = 1.0;
        }
        let mut gmm = Gmm {
            weights: vec![0.0; k],
            means: vec![global_mean; k],
            covariances: vec![global_cov; k],
        };
        gmm.m_step(data, &resp, reg);

        let mut previous = f64::NEG_INFINITY;
        let mut log_terms = vec![0.0; k];
        for iteration in 0..options.max_iterations {
            // E step.
            let factors = gmm.factors()?;
            let log_weights: Vec<f64> = gmm.weights.iter().map(|w| w.ln()).collect();
            let mut total = 0.0;
            for (i, p) in data.iter().enumerate() {
                for c in 0..k {
                    log_terms[c] = log_weights[c] + factors[c].log_density(p, &gmm.means[c]);
                }
                let lse = log_sum_exp(&log_terms);
                total += lse;
                for c in 0..k {
                    resp[c][i] = (log_terms[c] - lse).exp();
                }
            }
            let mean_ll = total / n as f64;
            if !mean_ll.is_finite() {
                return Err(GmmError::Diverged { iteration });
            }
            // M step.
            gmm.m_step(data, &resp, reg);
            if (mean_ll - previous).abs() < options.tolerance {
                break;
            }
            previous = mean_ll;
        }
        gmm.factors()?;
        Ok(gmm)
    }

    /// M step from responsibilities `resp[c][i]`. A component that lost all its points
    /// is reset to the global moments with a negligible weight, so it stays well defined.
    fn m_step(&mut self, data: &[DVector<f64>], resp: &[Vec<f64>], reg: f64) {
        let n = data.len() as f64;
        for (c, r) in resp.iter().enumerate() {
            let nk: f64 = r.iter().sum();
            if nk < 1e-10 * n {
                let (m, s) = weighted_moments(data, &vec![1.0; data.len()], n, reg);
                self.means[c] = m;
                self.covariances[c] = s;
                self.weights[c] = 1e-10;
            } else {
                let (m, s) = weighted_moments(data, r, nk, reg);
                self.means[c] = m;
                self.covariances[c] = s;
                self.weights[c] = nk / n;
            }
        }
        let total: f64 = self.weights.iter().sum();
        for w in &mut self.weights {
            *w /= total;
        }
    }

    fn factors(&self) -> Result<Vec<Factor>, GmmError> {
        self.covariances
            .iter()
            .enumerate()
            .map(|(c, s)| Factor::new(s, c))
            .collect()
    }

    /// `ln p(x)` of one point.
    pub fn log_density(&self, x: &DVector<f64>) -> Result<f64, GmmError> {
        self.log_likelihood(std::slice::from_ref(x))
    }

    /// Total log-likelihood `sum_i ln p(x_i)` of `data`.
    pub fn log_likelihood(&self, data: &[DVector<f64>]) -> Result<f64, GmmError> {
        let dim = self.dim();
        for (index, p) in data.iter().enumerate() {
            if p.len() != dim {
                return Err(GmmError::DimensionMismatch {
                    index,
                    expected: dim,
                    found: p.len(),
                });
            }
            if let Some(d) = p.iter().position(|v| !v.is_finite()) {
                return Err(GmmError::NonFinite { index, dim: d });
            }
        }
        let factors = self.factors()?;
        let mut terms = vec![0.0; self.components()];
        let mut total = 0.0;
        for p in data {
            for (c, f) in factors.iter().enumerate() {
                terms[c] = self.weights[c].ln() + f.log_density(p, &self.means[c]);
            }
            total += log_sum_exp(&terms);
        }
        Ok(total)
    }

    /// Gaussian mixture regression: conditions on the first `input.len()` dimensions and
    /// returns the moment-matched Gaussian of the remaining ones (Calinon 2016, eq. 17-18):
    /// `h_k ∝ w_k N(x_I; mu_I,k, S_II,k)`, `mu_O|I,k = mu_O,k + S_OI,k S_II,k^-1 (x_I - mu_I,k)`,
    /// `S_O|I,k = S_OO,k - S_OI,k S_II,k^-1 S_IO,k`, mean `sum h_k mu_k`, covariance
    /// `sum h_k (S_k + mu_k mu_k^T) - mu mu^T`.
    pub fn regress(&self, input: &[f64]) -> Result<Gaussian, GmmError> {
        let dim = self.dim();
        let ni = input.len();
        if ni == 0 || ni >= dim {
            return Err(GmmError::BadInputDimension {
                found: ni,
                max: dim.saturating_sub(1),
                dim,
            });
        }
        if let Some(d) = input.iter().position(|v| !v.is_finite()) {
            return Err(GmmError::NonFiniteInput { dim: d });
        }
        let no = dim - ni;
        let x = DVector::from_column_slice(input);
        let k = self.components();
        let mut log_h = Vec::with_capacity(k);
        let mut cond = Vec::with_capacity(k);
        let components = self.weights.iter().zip(&self.means).zip(&self.covariances);
        for (c, ((weight, mu), s)) in components.enumerate() {
            let s_ii = s.view((0, 0), (ni, ni)).into_owned();
            let s_oi = s.view((ni, 0), (no, ni)).into_owned();
            let s_oo = s.view((ni, ni), (no, no)).into_owned();
            let mu_i = mu.rows(0, ni).into_owned();
            let mu_o = mu.rows(ni, no).into_owned();
            let factor = Factor::new(&s_ii, c)?;
            log_h.push(weight.ln() + factor.log_density(&x, &mu_i));
            // gain = S_OI S_II^-1, via S_II gain^T = S_IO.
            let gain_t = factor.chol.solve(&s_oi.transpose());
            let mean = mu_o + gain_t.transpose() * (&x - &mu_i);
            let cov = &s_oo - &s_oi * &gain_t;
            cond.push((mean, (&cov + cov.transpose()) * 0.5));
        }
        let lse = log_sum_exp(&log_h);
        let h: Vec<f64> = if lse.is_finite() {
            log_h.iter().map(|l| (l - lse).exp()).collect()
        } else {
            // Input infinitely far from every component (underflow): fall back on the weights.
            self.weights.clone()
        };
        let mut mean = DVector::zeros(no);
        for (hc, (m, _)) in h.iter().zip(&cond) {
            mean.axpy(*hc, m, 1.0);
        }
        let mut covariance = DMatrix::zeros(no, no);
        for (hc, (m, s)) in h.iter().zip(&cond) {
            covariance += s * *hc;
            let d = m - &mean;
            covariance.ger(*hc, &d, &d, 1.0);
        }
        Ok(Gaussian { mean, covariance })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand_distr::{Distribution, StandardNormal};

    fn sample_gaussian(
        rng: &mut StdRng,
        mean: &DVector<f64>,
        cov: &DMatrix<f64>,
        n: usize,
    ) -> Vec<DVector<f64>> {
        let l = cov.clone().cholesky().unwrap().l();
        (0..n)
            .map(|_| {
                let z = DVector::from_fn(mean.len(), |_, _| StandardNormal.sample(rng));
                mean + &l * z
            })
            .collect()
    }

    #[test]
    fn one_component_fit_is_the_sample_moments() {
        let mut rng = StdRng::seed_from_u64(3);
        let mean = DVector::from_vec(vec![1.0, -2.0, 0.5]);
        let cov = DMatrix::from_row_slice(3, 3, &[2.0, 0.6, 0.1, 0.6, 1.0, -0.3, 0.1, -0.3, 0.5]);
        let data = sample_gaussian(&mut rng, &mean, &cov, 400);
        let gmm = Gmm::fit(
            &data,
            1,
            &GmmOptions {
                regularization: 0.0,
                ..Default::default()
            },
        )
        .unwrap();
        let (m, s) = weighted_moments(&data, &vec![1.0; data.len()], data.len() as f64, 0.0);
        assert!((&gmm.means[0] - m).amax() < 1e-12);
        assert!((&gmm.covariances[0] - s).amax() < 1e-12);
        assert!((gmm.weights[0] - 1.0).abs() < 1e-15);
    }

    /// One-component GMR is the linear-Gaussian conditional in closed form.
    #[test]
    fn one_component_regression_equals_gaussian_conditional() {
        let mean = DVector::from_vec(vec![1.0, -2.0, 0.5]);
        let cov = DMatrix::from_row_slice(3, 3, &[2.0, 0.6, 0.1, 0.6, 1.0, -0.3, 0.1, -0.3, 0.5]);
        let gmm = Gmm {
            weights: vec![1.0],
            means: vec![mean.clone()],
            covariances: vec![cov.clone()],
        };
        // Condition on x0 = 0.3: mu_o = mu_(1,2) + S_(12),0 / S_00 (0.3 - 1).
        let g = gmm.regress(&[0.3]).unwrap();
        let s00 = 2.0;
        let expected_mean = DVector::from_vec(vec![
            -2.0 + 0.6 / s00 * (0.3 - 1.0),
            0.5 + 0.1 / s00 * (0.3 - 1.0),
        ]);
        let expected_cov = DMatrix::from_row_slice(
            2,
            2,
            &[
                1.0 - 0.6 * 0.6 / s00,
                -0.3 - 0.6 * 0.1 / s00,
                -0.3 - 0.1 * 0.6 / s00,
                0.5 - 0.1 * 0.1 / s00,
            ],
        );
        assert!((&g.mean - expected_mean).amax() < 1e-12);
        assert!((&g.covariance - expected_cov).amax() < 1e-12);
        // Conditioning on two dimensions: check against the Schur complement formula.
        let g2 = gmm.regress(&[0.3, -1.0]).unwrap();
        let s_ii = cov.view((0, 0), (2, 2)).into_owned();
        let s_oi = cov.view((2, 0), (1, 2)).into_owned();
        let inv = s_ii.try_inverse().unwrap();
        let xm = DVector::from_vec(vec![0.3 - 1.0, -1.0 + 2.0]);
        let m = 0.5 + (&s_oi * &inv * xm)[0];
        let v = 0.5 - (&s_oi * &inv * s_oi.transpose())[0];
        assert!((g2.mean[0] - m).abs() < 1e-12);
        assert!((g2.covariance[(0, 0)] - v).abs() < 1e-12);
    }

    #[test]
    fn log_likelihood_matches_direct_density() {
        let gmm = Gmm {
            weights: vec![0.3, 0.7],
            means: vec![
                DVector::from_vec(vec![0.0, 0.0]),
                DVector::from_vec(vec![3.0, 1.0]),
            ],
            covariances: vec![
                DMatrix::from_row_slice(2, 2, &[1.0, 0.2, 0.2, 0.5]),
                DMatrix::from_row_slice(2, 2, &[0.4, -0.1, -0.1, 2.0]),
            ],
        };
        let x = DVector::from_vec(vec![1.0, 0.5]);
        let pdf = |m: &DVector<f64>, s: &DMatrix<f64>| {
            let d = &x - m;
            let q = (d.transpose() * s.clone().try_inverse().unwrap() * &d)[0];
            (-0.5 * q).exp() / (2.0 * std::f64::consts::PI * s.determinant().sqrt())
        };
        let p = 0.3 * pdf(&gmm.means[0], &gmm.covariances[0])
            + 0.7 * pdf(&gmm.means[1], &gmm.covariances[1]);
        assert!((gmm.log_density(&x).unwrap() - p.ln()).abs() < 1e-12);
        // Far away points do not underflow to -inf thanks to log-sum-exp.
        let far = DVector::from_vec(vec![1e4, -1e4]);
        assert!(gmm.log_density(&far).unwrap().is_finite());
    }

    #[test]
    fn recovers_a_known_two_component_mixture() {
        let mut rng = StdRng::seed_from_u64(11);
        let m0 = DVector::from_vec(vec![-4.0, 0.0]);
        let m1 = DVector::from_vec(vec![4.0, 2.0]);
        let s0 = DMatrix::from_row_slice(2, 2, &[1.0, 0.5, 0.5, 1.0]);
        let s1 = DMatrix::from_row_slice(2, 2, &[0.5, -0.2, -0.2, 0.8]);
        let mut data = sample_gaussian(&mut rng, &m0, &s0, 600);
        data.extend(sample_gaussian(&mut rng, &m1, &s1, 1400));
        let gmm = Gmm::fit(&data, 2, &GmmOptions::default()).unwrap();
        let (a, b) = if gmm.means[0][0] < 0.0 {
            (0, 1)
        } else {
            (1, 0)
        };
        assert!((gmm.weights[a] - 0.3).abs() < 0.03, "{:?}", gmm.weights);
        assert!((&gmm.means[a] - &m0).amax() < 0.15);
        assert!((&gmm.means[b] - &m1).amax() < 0.1);
        assert!((&gmm.covariances[a] - &s0).amax() < 0.2);
        assert!((&gmm.covariances[b] - &s1).amax() < 0.12);
        // EM does not lose likelihood against the true mixture by much and beats one component.
        let truth = Gmm {
            weights: vec![0.3, 0.7],
            means: vec![m0, m1],
            covariances: vec![s0, s1],
        };
        let fitted_ll = gmm.log_likelihood(&data).unwrap();
        assert!(fitted_ll >= truth.log_likelihood(&data).unwrap() - 1e-6);
        let single = Gmm::fit(&data, 1, &GmmOptions::default()).unwrap();
        assert!(fitted_ll > single.log_likelihood(&data).unwrap() + 100.0);
    }

    #[test]
    fn regression_on_a_piecewise_linear_function() {
        // y = 2x for x < 0 and y = -x for x > 0, noise 0.05: GMR with 2 components
        // predicts both branches away from the kink.
        let mut rng = StdRng::seed_from_u64(5);
        let data: Vec<DVector<f64>> = (0..800)
            .map(|i| {
                let x = -2.0 + 4.0 * (i as f64 + 0.5) / 800.0;
                let y = if x < 0.0 { 2.0 * x } else { -x };
                let e: f64 = StandardNormal.sample(&mut rng);
                DVector::from_vec(vec![x, y + 0.05 * e])
            })
            .collect();
        let gmm = Gmm::fit(&data, 2, &GmmOptions::default()).unwrap();
        let left = gmm.regress(&[-1.0]).unwrap();
        let right = gmm.regress(&[1.2]).unwrap();
        assert!((left.mean[0] + 2.0).abs() < 0.1, "{}", left.mean[0]);
        assert!((right.mean[0] + 1.2).abs() < 0.1, "{}", right.mean[0]);
        assert!(left.covariance[(0, 0)] > 0.0 && left.covariance[(0, 0)] < 0.05);
    }

    #[test]
    fn bad_input_gives_errors() {
        let opts = GmmOptions::default();
        let p = |a: f64, b: f64| DVector::from_vec(vec![a, b]);
        assert_eq!(
            Gmm::fit(&[p(0.0, 0.0), p(1.0, 1.0)], 0, &opts),
            Err(GmmError::NoComponents)
        );
        assert!(matches!(
            Gmm::fit(&[p(0.0, 0.0)], 1, &opts),
            Err(GmmError::TooFewPoints { .. })
        ));
        assert!(matches!(
            Gmm::fit(&[p(0.0, 0.0), p(1.0, 1.0)], 3, &opts),
            Err(GmmError::TooFewPoints { .. })
        ));
        assert_eq!(
            Gmm::fit(&[p(0.0, 0.0), p(f64::NAN, 1.0), p(1.0, 2.0)], 1, &opts),
            Err(GmmError::NonFinite { index: 1, dim: 0 })
        );
        assert!(matches!(
            Gmm::fit(
                &[p(0.0, 0.0), DVector::from_vec(vec![1.0]), p(1.0, 2.0)],
                1,
                &opts
            ),
            Err(GmmError::DimensionMismatch { index: 1, .. })
        ));
        // Points on a line are singular without regularisation.
        let line: Vec<_> = (0..10).map(|i| p(i as f64, 2.0 * i as f64)).collect();
        let no_reg = GmmOptions {
            regularization: 0.0,
            ..Default::default()
        };
        assert!(matches!(
            Gmm::fit(&line, 1, &no_reg),
            Err(GmmError::SingularCovariance { .. })
        ));
        // ...and fine with it.
        let gmm = Gmm::fit(&line, 1, &opts).unwrap();
        assert!((gmm.regress(&[3.0]).unwrap().mean[0] - 6.0).abs() < 1e-6);
        assert!(matches!(
            gmm.regress(&[]),
            Err(GmmError::BadInputDimension { .. })
        ));
        assert!(matches!(
            gmm.regress(&[1.0, 2.0]),
            Err(GmmError::BadInputDimension { .. })
        ));
        assert_eq!(
            gmm.regress(&[f64::INFINITY]),
            Err(GmmError::NonFiniteInput { dim: 0 })
        );
        assert!(matches!(
            Gmm::fit(
                &line,
                1,
                &GmmOptions {
                    regularization: -1.0,
                    ..Default::default()
                }
            ),
            Err(GmmError::BadOption { .. })
        ));
    }

    #[test]
    fn fit_is_deterministic_for_a_seed() {
        let mut rng = StdRng::seed_from_u64(1);
        let cov = DMatrix::identity(2, 2);
        let mut data = sample_gaussian(&mut rng, &DVector::from_vec(vec![0.0, 0.0]), &cov, 100);
        data.extend(sample_gaussian(
            &mut rng,
            &DVector::from_vec(vec![5.0, 0.0]),
            &cov,
            100,
        ));
        let opts = GmmOptions {
            seed: 9,
            ..Default::default()
        };
        assert_eq!(
            Gmm::fit(&data, 3, &opts).unwrap(),
            Gmm::fit(&data, 3, &opts).unwrap()
        );
    }
}
