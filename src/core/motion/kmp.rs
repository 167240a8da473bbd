//! Kernelized movement primitives (Huang et al. 2019), the Table 1 baseline.
//!
//! A reference trajectory `{t_n, mu_n, Sigma_n}` (from GMR over time, METHOD.md section 7)
//! is kernelised with `k(t, t') = exp(-h (t - t')^2)` (times `I` per output dimension). The
//! mean at `t*` is `k*^T (K + lambda Sigma)^{-1} mu` and the covariance
//! `N / lambda_c (k(t*, t*) I - k*^T (K + lambda_c Sigma)^{-1} k*)` (Huang et al., eq. 18
//! and 26 of the IJRR paper). A via point `(t_v, x_v)` replaces the reference point nearest
//! in time when one lies within a quarter of the reference spacing, else it is appended, with
//! covariance `1e-6 I`. Paper settings: `h = 6`, `lambda = 1`, `lambda_c = 60`, each
//! trajectory time-normalised to 2 s.

use nalgebra::{DMatrix, DVector};

/// An error of the KMP layer.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum KmpError {
    #[error("KMP: the reference is empty")]
    EmptyReference,
    #[error("KMP: reference point {index}: {reason}")]
    BadReference { index: usize, reason: String },
    #[error("KMP: via point {index}: {reason}")]
    BadVia { index: usize, reason: String },
    #[error("KMP option {field} = {value}: {reason}")]
    BadOption {
        field: &'static str,
        value: f64,
        reason: &'static str,
    },
    #[error("KMP: the kernel system is not positive definite (reference times repeated with zero covariance?)")]
    NotPositiveDefinite,
    #[error("KMP: query time {value} is not finite")]
    BadTime { value: f64 },
    #[error("KMP: {reason}")]
    Demos { reason: String },
}

/// KMP hyper-parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KmpOptions {
    /// Kernel width `h` of `exp(-h (t - t')^2)`, 1/s^2.
    pub h: f64,
    /// Mean regulariser `lambda`.
    pub lambda: f64,
    /// Covariance regulariser `lambda_c`.
    pub lambda_c: f64,
    /// Covariance given to via points (times `I`).
    pub via_variance: f64,
}

impl Default for KmpOptions {
    fn default() -> Self {
        Self {
            h: 6.0,
            lambda: 1.0,
            lambda_c: 60.0,
            via_variance: 1e-6,
        }
    }
}

impl KmpOptions {
    fn validate(&self) -> Result<(), KmpError> {
        for (field, value) in [
            ("h", self.h),
            ("lambda", self.lambda),
            ("lambda_c", self.lambda_c),
            ("via_variance", self.via_variance),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(KmpError::BadOption {
                    field,
                    value,
                    reason: "must be positive and finite",
                });
            }
        }
        Ok(())
    }
}

/// One reference point: time (s), mean and covariance of the output.
#[derive(Debug, Clone, PartialEq)]
pub struct ReferencePoint {
    pub t: f64,
    pub mean: DVector<f64>,
    pub covariance: DMatrix<f64>,
}

/// A KMP fitted to a reference (see the module docs).
#[derive(Debug, Clone)]
pub struct Kmp {
    dim: usize,
    options: KmpOptions,
    reference: Vec<ReferencePoint>,
    /// `(K + lambda Sigma)^{-1} mu`, stacked per reference point.
    weights: DVector<f64>,
}

impl Kmp {
    /// Fits a KMP to `reference` (all points of the same output dimension).
    pub fn new(reference: Vec<ReferencePoint>, options: KmpOptions) -> Result<Self, KmpError> {
        options.validate()?;
        let first = reference.first().ok_or(KmpError::EmptyReference)?;
        let dim = first.mean.len();
        for (index, p) in reference.iter().enumerate() {
            if p.mean.len() != dim || p.covariance.nrows() != dim || p.covariance.ncols() != dim {
                return Err(KmpError::BadReference {
                    index,
                    reason: format!(
                        "mean has {} and covariance {}x{} entries, expected {dim} and {dim}x{dim}",
                        p.mean.len(),
                        p.covariance.nrows(),
                        p.covariance.ncols()
                    ),
                });
            }
            if !p.t.is_finite() || p.mean.iter().chain(p.covariance.iter()).any(|v| !v.is_finite()) {
                return Err(KmpError::BadReference {
                    index,
                    reason: "time, mean or covariance is not finite".into(),
                });
            }
        }
        let system = Self::system(&reference, dim, &options, options.lambda);
        let chol = system.cholesky().ok_or(KmpError::NotPositiveDefinite)?;
        let mu = DVector::from_iterator(
            reference.len() * dim,
            reference.iter().flat_map(|p| p.mean.iter().copied()),
        );
        let weights = chol.solve(&mu);
        Ok(Self {
            dim,
            options,
            reference,
            weights,
        })
    }

    /// `K + reg Sigma` over the reference.
    fn system(reference: &[ReferencePoint], dim: usize, options: &KmpOptions, reg: f64) -> DMatrix<f64> {
        let n = reference.len();
        let mut m = DMatrix::zeros(n * dim, n * dim);
        for i in 0..n {
            for j in 0..n {
                let k = kernel(options.h, reference[i].t, reference[j].t);
                for a in 0..dim {
                    m[(i * dim + a, j * dim + a)] = k;
                }
            }
            for a in 0..dim {
                for b in 0..dim {
                    m[(i * dim + a, i * dim + b)] += reg * reference[i].covariance[(a, b)];
                }
            }
        }
        m
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    pub fn reference(&self) -> &[ReferencePoint] {
        &self.reference
    }

    /// A new KMP whose reference includes the via points `(t, x)`: each replaces the
    /// reference point nearest in time if that is within a quarter of the median reference spacing,
    /// else it is appended; its covariance is `via_variance I`.
    pub fn with_via_points(&self, vias: &[(f64, Vec<f64>)]) -> Result<Self, KmpError> {
        let mut reference = self.reference.clone();
        let mut times: Vec<f64> = reference.iter().map(|p| p.t).collect();
        times.sort_by(f64::total_cmp);
        let mut gaps: Vec<f64> = times.windows(2).map(|w| w[1] - w[0]).collect();
        gaps.sort_by(f64::total_cmp);
        let spacing = gaps.get(gaps.len() / 2).copied().unwrap_or(0.0);
        for (index, (t, x)) in vias.iter().enumerate() {
            if x.len() != self.dim {
                return Err(KmpError::BadVia {
                    index,
                    reason: format!("has {} coordinates, expected {}", x.len(), self.dim),
                });
            }
            if !t.is_finite() || x.iter().any(|v| !v.is_finite()) {
                return Err(KmpError::BadVia {
                    index,
                    reason: "time or position is not finite".into(),
                });
            }
            let point = ReferencePoint {
                t: *t,
                mean: DVector::from_column_slice(x),
                covariance: DMatrix::identity(self.dim, self.dim) * self.options.via_variance,
            };
            let nearest = reference
                .iter()
                .enumerate()
                .min_by(|a, b| (a.1.t - t).abs().total_cmp(&(b.1.t - t).abs()))
                .map(|(i, p)| (i, (p.t - t).abs()));
            match nearest {
                Some((i, gap)) if gap <= 0.25 * spacing => reference[i] = point,
                _ => reference.push(point),
            }
        }
        Self::new(reference, self.options)
    }

    /// The mean at time `t`.
    pub fn mean(&self, t: f64) -> Result<DVector<f64>, KmpError> {
        if !t.is_finite() {
            return Err(KmpError::BadTime { value: t });
        }
        let mut out = DVector::zeros(self.dim);
        for (i, p) in self.reference.iter().enumerate() {
            let k = kernel(self.options.h, t, p.t);
            for a in 0..self.dim {
                out[a] += k * self.weights[i * self.dim + a];
            }
        }
        Ok(out)
    }

    /// Means at every time in `times`, as rows.
    pub fn predict(&self, times: &[f64]) -> Result<Vec<Vec<f64>>, KmpError> {
        times.iter().map(|&t| self.mean(t).map(|m| m.iter().copied().collect())).collect()
    }

    /// The predictive covariance at `t`.
    pub fn covariance(&self, t: f64) -> Result<DMatrix<f64>, KmpError> {
        if !t.is_finite() {
            return Err(KmpError::BadTime { value: t });
        }
        let n = self.reference.len();
        let system = Self::system(&self.reference, self.dim, &self.options, self.options.lambda_c);
        let chol = system.cholesky().ok_or(KmpError::NotPositiveDefinite)?;
        let mut kstar = DMatrix::zeros(n * self.dim, self.dim);
        for (i, p) in self.reference.iter().enumerate() {
            let k = kernel(self.options.h, t, p.t);
            for a in 0..self.dim {
                kstar[(i * self.dim + a, a)] = k;
            }
        }
        let solved = chol.solve(&kstar);
        let prior = DMatrix::identity(self.dim, self.dim) * kernel(self.options.h, t, t);
        Ok((prior - kstar.transpose() * solved) * (n as f64 / self.options.lambda_c))
    }
}

/// `k(t, t') = exp(-h (t - t')^2)`.
pub fn kernel(h: f64, t: f64, t2: f64) -> f64 {
    (-h * (t - t2) * (t - t2)).exp()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line_reference(n: usize, duration: f64) -> Vec<ReferencePoint> {
        (0..n)
            .map(|i| {
                let t = duration * i as f64 / (n - 1) as f64;
                ReferencePoint {
                    t,
                    mean: DVector::from_vec(vec![100.0 * (1.0 - t / duration), 30.0 * (t * 2.0).sin()]),
                    covariance: DMatrix::identity(2, 2) * 4.0,
                }
            })
            .collect()
    }

    #[test]
    fn mean_at_a_reference_time_is_the_closed_form() {
        // Brute force: the stacked formula written out with an explicit inverse.
        let reference = line_reference(12, 2.0);
        let kmp = Kmp::new(reference.clone(), KmpOptions::default()).unwrap();
        let n = reference.len();
        let mut big = DMatrix::zeros(2 * n, 2 * n);
        for i in 0..n {
            for j in 0..n {
                let k = (-6.0 * (reference[i].t - reference[j].t).powi(2)).exp();
                big[(2 * i, 2 * j)] = k;
                big[(2 * i + 1, 2 * j + 1)] = k;
            }
            big[(2 * i, 2 * i)] += 4.0;
            big[(2 * i + 1, 2 * i + 1)] += 4.0;
        }
        let mu = DVector::from_iterator(2 * n, reference.iter().flat_map(|p| p.mean.iter().copied()));
        let inv = big.try_inverse().unwrap();
        let t = 0.77;
        let mut kstar = DMatrix::zeros(2, 2 * n);
        for i in 0..n {
            let k = (-6.0 * (t - reference[i].t).powi(2)).exp();
            kstar[(0, 2 * i)] = k;
            kstar[(1, 2 * i + 1)] = k;
        }
        let expected = &kstar * inv * mu;
        let got = kmp.mean(t).unwrap();
        assert!((got - expected).norm() < 1e-9);
    }

    #[test]
    fn a_via_point_is_passed_at_its_time() {
        let kmp = Kmp::new(line_reference(50, 2.0), KmpOptions::default()).unwrap();
        let grid = |i: usize| 2.0 * i as f64 / 49.0;
        for (t, x) in [(grid(15), vec![40.0, -20.0]), (0.0, vec![120.0, 10.0]), (grid(34), vec![10.0, 50.0])] {
            let moved = kmp.with_via_points(&[(t, x.clone())]).unwrap();
            let m = moved.mean(t).unwrap();
            let miss = ((m[0] - x[0]).powi(2) + (m[1] - x[1]).powi(2)).sqrt();
            assert!(miss < 0.05, "via at t = {t} missed by {miss} mm");
            // Replaced, not appended, when a reference point is that close in time.
            assert_eq!(moved.reference().len(), 50);
        }
        // Between reference times far from any point: appended.
        let sparse = Kmp::new(line_reference(5, 2.0), KmpOptions::default()).unwrap();
        let moved = sparse.with_via_points(&[(0.25, vec![0.0, 0.0])]).unwrap();
        assert_eq!(moved.reference().len(), 6);
        // A small covariance near the via point: the model is sure there.
        let cov = moved.covariance(0.25).unwrap();
        let far = sparse.covariance(0.25).unwrap();
        assert!(cov[(0, 0)] < far[(0, 0)]);
    }

    #[test]
    fn bad_input_is_an_error() {
        assert_eq!(Kmp::new(vec![], KmpOptions::default()).unwrap_err(), KmpError::EmptyReference);
        let mut r = line_reference(5, 2.0);
        r[2].mean[1] = f64::NAN;
        assert!(matches!(Kmp::new(r, KmpOptions::default()), Err(KmpError::BadReference { index: 2, .. })));
        let kmp = Kmp::new(line_reference(5, 2.0), KmpOptions::default()).unwrap();
        assert!(matches!(kmp.with_via_points(&[(0.1, vec![1.0])]), Err(KmpError::BadVia { index: 0, .. })));
        assert!(matches!(
            kmp.with_via_points(&[(f64::NAN, vec![1.0, 2.0])]),
            Err(KmpError::BadVia { .. })
        ));
        assert!(kmp.mean(f64::INFINITY).is_err());
        let bad = KmpOptions {
            h: -1.0,
            ..KmpOptions::default()
        };
        assert!(matches!(
            Kmp::new(line_reference(5, 2.0), bad),
            Err(KmpError::BadOption { field: "h", .. })
        ));
    }
}
