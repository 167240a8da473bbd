//! Kernelized movement primitives (Huang et al. 2019), the Table 1 baseline.
//!
//! A reference trajectory `{t_n, mu_n, Sigma_n}` (from GMR over time, docs/method.md#kmp-baseline)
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
    #[error(
        "KMP: the kernel system is not positive definite (reference times repeated with zero covariance?)"
    )]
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
            if !p.t.is_finite()
                || p.mean
                    .iter()
                    .chain(p.covariance.iter())
                    .any(|v| !v.is_finite())
            {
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
    fn system(
        reference: &[ReferencePoint],
        dim: usize,
        options: &KmpOptions,
        reg: f64,
    ) -> DMatrix<f64> {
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
        times
            .iter()
            .map(|&t| self.mean(t).map(|m| m.iter().copied().collect()))
            .collect()
    }

    /// The predictive covariance at `t`.
    pub fn covariance(&self, t: f64) -> Result<DMatrix<f64>, KmpError> {
        if !t.is_finite() {
            return Err(KmpError::BadTime { value: t });
        }
        let n = self.reference.len();
        let system = Self::system(
            &self.reference,
            self.dim,
            &self.options,
            self.options.lambda_c,
        );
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

/// How KMP is fitted to demonstrations (the LASA baseline of `lasa bench --method kmp`
/// and Table 1).
///
/// Positions are divided by `scale` (the largest absolute coordinate relative to the goal,
/// as for the flow) so that the GMR covariances are small next to the kernel's unit
/// amplitude; with raw mm the ridge term `lambda Sigma` would shrink the mean toward the
/// origin. Each demonstration's time is mapped linearly onto `[0, duration_s]` (the paper:
/// 2 s), a GMM with `components` components is fitted to the joint `(t, x)` samples and GMR
/// gives the reference at `reference_points` evenly spaced times.
#[derive(Debug, Clone, PartialEq)]
pub struct KmpDemoOptions {
    pub kmp: KmpOptions,
    pub components: usize,
    pub reference_points: usize,
    /// Normalised duration of every demonstration, s (paper: 2).
    pub duration_s: f64,
    /// Keep every `stride`-th demonstration sample for the GMM.
    pub stride: usize,
    pub gmm: crate::gmm::GmmOptions,
}

impl Default for KmpDemoOptions {
    fn default() -> Self {
        Self {
            kmp: KmpOptions::default(),
            components: 10,
            reference_points: 100,
            duration_s: 2.0,
            stride: 5,
            gmm: crate::gmm::GmmOptions {
                regularization: 1e-6,
                ..crate::gmm::GmmOptions::default()
            },
        }
    }
}

/// A KMP fitted to demonstrations, in data units (mm for LASA), goal at the origin of the
/// data frame given by `goal`.
#[derive(Debug, Clone)]
pub struct DemoKmp {
    pub kmp: Kmp,
    /// Data units per normalised unit.
    pub scale: f64,
    /// Subtracted before normalising.
    pub goal: Vec<f64>,
    pub duration_s: f64,
}

impl DemoKmp {
    /// Fits KMP to `demos`: each a row-major `len x dim` slice of positions in data units.
    pub fn fit(
        demos: &[&[f64]],
        dim: usize,
        goal: &[f64],
        options: &KmpDemoOptions,
    ) -> Result<Self, KmpError> {
        options.kmp.validate()?;
        let bad = |reason: String| Err(KmpError::Demos { reason });
        if dim == 0 || goal.len() != dim {
            return bad(format!(
                "goal has {} coordinates, dimension is {dim}",
                goal.len()
            ));
        }
        if demos.is_empty() {
            return bad("no demonstrations".into());
        }
        if options.components == 0 || options.reference_points < 2 || options.stride == 0 {
            return bad(
                "components, stride must be positive and reference_points at least 2".into(),
            );
        }
        if !(options.duration_s.is_finite() && options.duration_s > 0.0) {
            return bad(format!(
                "duration_s = {} must be positive",
                options.duration_s
            ));
        }
        let mut scale: f64 = 0.0;
        for (n, d) in demos.iter().enumerate() {
            if d.len() < 2 * dim || d.len() % dim != 0 {
                return bad(format!(
                    "demo {n}: needs at least 2 samples of dimension {dim}"
                ));
            }
            if let Some(i) = d.iter().position(|v| !v.is_finite()) {
                return bad(format!("demo {n}: sample {} is not finite", i / dim));
            }
            for row in d.chunks_exact(dim) {
                for a in 0..dim {
                    scale = scale.max((row[a] - goal[a]).abs());
                }
            }
        }
        if scale <= 0.0 {
            return bad("every sample lies on the goal".into());
        }
        let mut data = Vec::new();
        for d in demos {
            let n = d.len() / dim;
            for k in (0..n).step_by(options.stride).chain(std::iter::once(n - 1)) {
                let mut v = DVector::zeros(dim + 1);
                v[0] = options.duration_s * k as f64 / (n - 1) as f64;
                for a in 0..dim {
                    v[a + 1] = (d[k * dim + a] - goal[a]) / scale;
                }
                data.push(v);
            }
        }
        let gmm = crate::gmm::Gmm::fit(&data, options.components, &options.gmm).map_err(|e| {
            KmpError::Demos {
                reason: format!("GMM over (t, x): {e}"),
            }
        })?;
        let m = options.reference_points;
        let reference = (0..m)
            .map(|i| {
                let t = options.duration_s * i as f64 / (m - 1) as f64;
                let g = gmm.regress(&[t]).map_err(|e| KmpError::Demos {
                    reason: format!("GMR at t = {t}: {e}"),
                })?;
                Ok(ReferencePoint {
                    t,
                    mean: g.mean,
                    covariance: g.covariance,
                })
            })
            .collect::<Result<Vec<_>, KmpError>>()?;
        Ok(Self {
            kmp: Kmp::new(reference, options.kmp)?,
            scale,
            goal: goal.to_vec(),
            duration_s: options.duration_s,
        })
    }

    /// Fits KMP to the demonstrations of a LASA shape (goal: the origin).
    pub fn fit_lasa(
        shape: &crate::lasa::LasaShape,
        options: &KmpDemoOptions,
    ) -> Result<Self, KmpError> {
        let demos: Vec<Vec<f64>> = shape.demos.iter().map(|d| d.pos_row_major()).collect();
        let refs: Vec<&[f64]> = demos.iter().map(Vec::as_slice).collect();
        Self::fit(&refs, 2, &[0.0, 0.0], options)
    }

    /// KMP adapted to via points given in data units at KMP times (s in `[0, duration_s]`).
    pub fn adapted(&self, vias: &[(f64, Vec<f64>)]) -> Result<Kmp, KmpError> {
        let normalised: Vec<(f64, Vec<f64>)> = vias
            .iter()
            .map(|(t, x)| {
                (
                    *t,
                    x.iter()
                        .zip(&self.goal)
                        .map(|(v, g)| (v - g) / self.scale)
                        .collect(),
                )
            })
            .collect();
        self.kmp.with_via_points(&normalised)
    }

    /// The mean of `kmp` (this model or an [`DemoKmp::adapted`] one) at KMP times `times`,
    /// written row-major into `out` in data units.
    pub fn predict_into(&self, kmp: &Kmp, times: &[f64], out: &mut [f64]) -> Result<(), KmpError> {
        let dim = self.goal.len();
        for (k, &t) in times.iter().enumerate() {
            let m = kmp.mean(t)?;
            for a in 0..dim {
                out[k * dim + a] = m[a] * self.scale + self.goal[a];
            }
        }
        Ok(())
    }

    /// A reproduction from `start` (data units) sampled at demonstration times `times`
    /// (s, from 0): the start is a via point at KMP time 0 and the demonstration's duration
    /// `times.last()` (or `duration_hint_s` for a single time) is mapped onto KMP's
    /// `[0, duration_s]`; later times are held at the end.
    pub fn reproduce(
        &self,
        start: &[f64],
        times: &[f64],
        duration_hint_s: f64,
        out: &mut [f64],
    ) -> Result<(), KmpError> {
        let kmp = self.adapted(&[(0.0, start.to_vec())])?;
        let (origin, span) = match times {
            [first, .., last] => (*first, last - first),
            _ => (0.0, duration_hint_s),
        };
        let phase: Vec<f64> = times
            .iter()
            .map(|t| {
                if span > 0.0 {
                    (self.duration_s * (t - origin) / span).clamp(0.0, self.duration_s)
                } else {
                    self.duration_s
                }
            })
            .collect();
        self.predict_into(&kmp, &phase, out)
    }
}

/// Every metric of [`crate::metrics`] for KMP on a LASA shape, scored exactly like the flow
/// models (`score_lasa`): reproductions from each demonstration's start, and the 16x16 grid
/// of starts whose final point is KMP's at the end of its phase.
pub fn score_lasa(
    model: &DemoKmp,
    shape: &crate::lasa::LasaShape,
) -> Result<crate::metrics::ShapeScores, KmpError> {
    let mean_duration =
        shape.demos.iter().map(|d| d.duration_s()).sum::<f64>() / shape.demos.len().max(1) as f64;
    let mut failure: Option<KmpError> = None;
    let scores = super::train::score_lasa_rollout(
        shape,
        &model.goal,
        super::train::CONVERGENCE_HORIZON_FACTOR * mean_duration,
        |start, times, out| {
            if failure.is_none()
                && let Err(e) = model.reproduce(start, times, mean_duration, out)
            {
                failure = Some(e);
            }
        },
    )
    .map_err(|e| KmpError::Demos {
        reason: e.to_string(),
    })?;
    match failure {
        Some(e) => Err(e),
        None => Ok(scores),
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
                    mean: DVector::from_vec(vec![
                        100.0 * (1.0 - t / duration),
                        30.0 * (t * 2.0).sin(),
                    ]),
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
        let mu =
            DVector::from_iterator(2 * n, reference.iter().flat_map(|p| p.mean.iter().copied()));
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
        for (t, x) in [
            (grid(15), vec![40.0, -20.0]),
            (0.0, vec![120.0, 10.0]),
            (grid(34), vec![10.0, 50.0]),
        ] {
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

    /// KMP on a LASA shape: the reproduction from a demonstration's start begins there, ends
    /// near the goal, and follows the demonstration more closely than a straight line does.
    #[test]
    fn kmp_fitted_to_lasa_reproduces_the_demonstrations() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/lasa");
        let shape = crate::lasa::load_shape("Angle", &dir).unwrap();
        let model = DemoKmp::fit_lasa(&shape, &KmpDemoOptions::default()).unwrap();
        let demo = &shape.demos[0];
        let pos = demo.pos_row_major();
        let mut out = vec![0.0; pos.len()];
        model.reproduce(&pos[..2], &demo.t, 0.0, &mut out).unwrap();
        let start_miss = ((out[0] - pos[0]).powi(2) + (out[1] - pos[1]).powi(2)).sqrt();
        assert!(start_miss < 0.5, "starts {start_miss} mm off");
        let n = demo.len();
        let end = (out[2 * n - 2].powi(2) + out[2 * n - 1].powi(2)).sqrt();
        assert!(end < 3.0, "ends {end} mm from the goal");
        let line: Vec<f64> = (0..n)
            .flat_map(|k| {
                let s = 1.0 - k as f64 / (n - 1) as f64;
                [pos[0] * s, pos[1] * s]
            })
            .collect();
        let ours = crate::metrics::dtw_distance(&pos, &out, 2).unwrap();
        let straight = crate::metrics::dtw_distance(&pos, &line, 2).unwrap();
        assert!(
            ours < 0.5 * straight,
            "KMP dtw {ours} vs straight line {straight}"
        );
        let scores = score_lasa(&model, &shape).unwrap();
        assert!(scores.dtw_mm.is_finite() && scores.converged_fraction >= 0.0);
    }

    #[test]
    fn bad_input_is_an_error() {
        assert_eq!(
            Kmp::new(vec![], KmpOptions::default()).unwrap_err(),
            KmpError::EmptyReference
        );
        let mut r = line_reference(5, 2.0);
        r[2].mean[1] = f64::NAN;
        assert!(matches!(
            Kmp::new(r, KmpOptions::default()),
            Err(KmpError::BadReference { index: 2, .. })
        ));
        let kmp = Kmp::new(line_reference(5, 2.0), KmpOptions::default()).unwrap();
        assert!(matches!(
            kmp.with_via_points(&[(0.1, vec![1.0])]),
            Err(KmpError::BadVia { index: 0, .. })
        ));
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
