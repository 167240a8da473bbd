//! Stiffness labels by convex optimisation (sec. 4.2): at each time step one SPD `K_t`
//! fitted by least squares to all training trajectories at that step,
//!
//! `min_K sum_n |K (x_r - x)_n - (xdd + K_v xd - f_e)_n|^2 + rho |K|_F^2`, `K >= eps I`,
//!
//! solved as a small SDP with Clarabel's PSD-triangle cone. The variable is the Mandel
//! vector of `K` (column-major upper triangle, off-diagonals times sqrt 2), which is
//! exactly Clarabel's PSD-triangle layout, so the cone constraint is `s = z - eps svec(I)`.
//! The tiny ridge `rho` (relative to the data) keeps steps where the displacements do not
//! span the space (e.g. `t = 0`, where every trajectory is at rest) well posed; it pulls
//! the unidentified directions towards `eps I`.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, SolverStatus, SupportedConeT};
use nalgebra::{DMatrix, DVector};

use super::demo::{DemoError, Demonstration, validate};
use super::spd::{from_mandel, mandel};

/// Errors of the label fit.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum LabelError {
    #[error(transparent)]
    Demo(#[from] DemoError),
    #[error("label fit: {field} {reason}")]
    BadOption {
        field: &'static str,
        reason: &'static str,
    },
    #[error("label fit: damping is {rows}x{cols}, the demonstrations are {dim}-D")]
    DampingShape {
        rows: usize,
        cols: usize,
        dim: usize,
    },
    #[error(
        "label fit at time step {step}: {found} displacement/target pairs with dimensions {dims:?}"
    )]
    BadPairs {
        step: usize,
        found: usize,
        dims: (usize, usize),
    },
    #[error("label SDP at time step {step} failed: {status}")]
    Solver { step: usize, status: String },
}

/// Options of the label fit.
#[derive(Debug, Clone, PartialEq)]
pub struct LabelOptions {
    /// Lower bound `K >= eps I` (N/m per unit mass).
    pub eps: f64,
    /// Ridge weight relative to the mean diagonal of the normal matrix.
    pub relative_ridge: f64,
}

impl Default for LabelOptions {
    fn default() -> Self {
        Self {
            eps: 1e-3,
            relative_ridge: 1e-9,
        }
    }
}

/// Fits one SPD `K >= eps I` minimising `sum_n |K d_n - b_n|^2 + rho |K|_F^2` with
/// `rho = relative_ridge * mean diag(A^T A) + 1e-12`, where `A z = (K d_n)_n` in the
/// Mandel coordinates `z`. `step` only labels errors.
pub fn fit_spd_least_squares(
    displacements: &[DVector<f64>],
    targets: &[DVector<f64>],
    options: &LabelOptions,
    step: usize,
) -> Result<DMatrix<f64>, LabelError> {
    if !(options.eps >= 0.0 && options.eps.is_finite()) {
        return Err(LabelError::BadOption {
            field: "eps",
            reason: "must be finite and >= 0",
        });
    }
    if !(options.relative_ridge >= 0.0 && options.relative_ridge.is_finite()) {
        return Err(LabelError::BadOption {
            field: "relative_ridge",
            reason: "must be finite and >= 0",
        });
    }
    let dim = displacements.first().map(|d| d.len()).unwrap_or(0);
    let bad_pairs = || LabelError::BadPairs {
        step,
        found: displacements.len(),
        dims: (dim, targets.first().map(|t| t.len()).unwrap_or(0)),
    };
    if dim == 0
        || displacements.len() != targets.len()
        || displacements
            .iter()
            .chain(targets)
            .any(|v| v.len() != dim || v.iter().any(|c| !c.is_finite()))
    {
        return Err(bad_pairs());
    }
    let m = dim * (dim + 1) / 2;
    // Rows of A: for pair n and output row i, (K d)_i = sum_j K_ij d_j, with
    // K_ij = z_p (i = j) or z_p / sqrt 2 (i != j), p the Mandel index of (min, max).
    let mandel_index = |i: usize, j: usize| {
        let (r, c) = if i <= j { (i, j) } else { (j, i) };
        c * (c + 1) / 2 + r
    };
    let mut a = DMatrix::zeros(displacements.len() * dim, m);
    let mut b = DVector::zeros(displacements.len() * dim);
    for (n, (d, t)) in displacements.iter().zip(targets).enumerate() {
        for i in 0..dim {
            let row = n * dim + i;
            b[row] = t[i];
            for j in 0..dim {
                let w = if i == j {
                    1.0
                } else {
                    std::f64::consts::FRAC_1_SQRT_2
                };
                a[(row, mandel_index(i, j))] += w * d[j];
            }
        }
    }
    let normal = a.transpose() * &a;
    let rho = options.relative_ridge * normal.trace() / m as f64 + 1e-12;
    let p = (&normal + DMatrix::identity(m, m) * rho) * 2.0;
    let q: Vec<f64> = (a.transpose() * &b * -2.0).iter().copied().collect();
    if p.iter().chain(&q).any(|v| !v.is_finite()) {
        return Err(LabelError::Solver {
            step,
            status: "the normal equations overflow (data too large)".into(),
        });
    }
    // Objective in Clarabel: 1/2 z^T P z + q^T z (P upper triangle).
    let (mut pi, mut pj, mut pv) = (Vec::new(), Vec::new(), Vec::new());
    for j in 0..m {
        for i in 0..=j {
            if p[(i, j)] != 0.0 {
                pi.push(i);
                pj.push(j);
                pv.push(p[(i, j)]);
            }
        }
    }
    let p_csc = CscMatrix::new_from_triplets(m, m, pi, pj, pv);
    // Cone: s = b_c - A_c z = z - eps svec(I) in the PSD triangle.
    let a_csc =
        CscMatrix::new_from_triplets(m, m, (0..m).collect(), (0..m).collect(), vec![-1.0; m]);
    let eye = mandel(&DMatrix::identity(dim, dim));
    let b_c: Vec<f64> = eye.iter().map(|v| -options.eps * v).collect();
    let cones = [SupportedConeT::PSDTriangleConeT(dim)];
    let settings = DefaultSettings {
        verbose: false,
        ..DefaultSettings::default()
    };
    let mut solver =
        DefaultSolver::new(&p_csc, &q, &a_csc, &b_c, &cones, settings).map_err(|e| {
            LabelError::Solver {
                step,
                status: e.to_string(),
            }
        })?;
    solver.solve();
    let status = solver.solution.status;
    if !matches!(status, SolverStatus::Solved | SolverStatus::AlmostSolved) {
        return Err(LabelError::Solver {
            step,
            status: format!("{status:?}"),
        });
    }
    let z = &solver.solution.x;
    if z.iter().any(|v| !v.is_finite()) {
        return Err(LabelError::Solver {
            step,
            status: "non-finite solution".into(),
        });
    }
    Ok(from_mandel(z, dim))
}

/// Per-time-step labels for a set of demonstrations. `damping` is the known `K_v` used
/// in the targets `xdd + K_v xd - f_e`. Step `t` uses every demonstration with more than
/// `t` samples; labels are returned up to the longest demonstration.
pub fn fit_labels(
    demos: &[Demonstration],
    damping: &DMatrix<f64>,
    options: &LabelOptions,
) -> Result<Vec<DMatrix<f64>>, LabelError> {
    let dim = validate(demos, 2)?;
    if damping.nrows() != dim || damping.ncols() != dim || damping.iter().any(|v| !v.is_finite()) {
        return Err(LabelError::DampingShape {
            rows: damping.nrows(),
            cols: damping.ncols(),
            dim,
        });
    }
    let steps = demos.iter().map(Demonstration::len).max().unwrap_or(0);
    (0..steps)
        .map(|t| {
            let mut d = Vec::new();
            let mut y = Vec::new();
            for demo in demos.iter().filter(|demo| demo.len() > t) {
                d.push(demo.displacement(t));
                y.push(&demo.xdd[t] + damping * &demo.xd[t] - &demo.f_e[t]);
            }
            fit_spd_least_squares(&d, &y, options, t)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::impedance::synthetic::{SyntheticConfig, SyntheticSet};

    fn objective(k: &DMatrix<f64>, d: &[DVector<f64>], y: &[DVector<f64>]) -> f64 {
        d.iter()
            .zip(y)
            .map(|(d, y)| (k * d - y).norm_squared())
            .sum()
    }

    fn v(a: &[f64]) -> DVector<f64> {
        DVector::from_column_slice(a)
    }

    #[test]
    fn unconstrained_case_matches_the_closed_form() {
        // Exact data from an SPD K well above eps: the LS solution is K itself, and in
        // general the normal-equation solution in Mandel coordinates.
        let k_true =
            DMatrix::from_row_slice(3, 3, &[5.0, 1.0, -0.5, 1.0, 3.0, 0.2, -0.5, 0.2, 2.0]);
        let d = vec![
            v(&[1.0, 0.2, 0.0]),
            v(&[0.1, 1.0, 0.3]),
            v(&[0.0, -0.4, 1.0]),
            v(&[0.5, 0.5, 0.5]),
        ];
        let mut y: Vec<_> = d.iter().map(|d| &k_true * d).collect();
        let options = LabelOptions {
            eps: 1e-3,
            relative_ridge: 0.0,
        };
        let k = fit_spd_least_squares(&d, &y, &options, 0).unwrap();
        assert!((&k - &k_true).amax() < 1e-6, "{k}");
        // With noise the answer is the least-squares solution (closed form via a grid-free
        // normal equation on the 6 unknowns, solved here by nalgebra's SVD).
        y[1][0] += 0.3;
        y[3][2] -= 0.2;
        let k = fit_spd_least_squares(&d, &y, &options, 0).unwrap();
        let mut a = DMatrix::zeros(12, 6);
        let mut b = DVector::zeros(12);
        for (n, (dn, yn)) in d.iter().zip(&y).enumerate() {
            for p in 0..6 {
                let mut e = vec![0.0; 6];
                e[p] = 1.0;
                let kp = crate::impedance::spd::from_upper_triangle(&e, 3);
                let col = &kp * dn;
                for i in 0..3 {
                    a[(3 * n + i, p)] = col[i];
                }
            }
            for i in 0..3 {
                b[3 * n + i] = yn[i];
            }
        }
        let ls = a.svd(true, true).solve(&b, 1e-12).unwrap();
        let k_ls = crate::impedance::spd::from_upper_triangle(ls.as_slice(), 3);
        assert!((&k - &k_ls).amax() < 1e-6, "{k} vs {k_ls}");
    }

    #[test]
    fn active_bound_matches_brute_force() {
        // Targets from an indefinite matrix: the bound K >= eps I is active. Brute force over
        // a fine grid of 2x2 symmetric matrices (then a finer grid around the best).
        let k_bad = DMatrix::from_row_slice(2, 2, &[2.0, 0.0, 0.0, -1.0]);
        let d = vec![v(&[1.0, 0.3]), v(&[-0.2, 1.0]), v(&[0.7, 0.7])];
        let y: Vec<_> = d.iter().map(|d| &k_bad * d).collect();
        let options = LabelOptions {
            eps: 0.5,
            relative_ridge: 0.0,
        };
        let k = fit_spd_least_squares(&d, &y, &options, 0).unwrap();
        let eig = k.clone().symmetric_eigen().eigenvalues;
        assert!(eig.min() > 0.5 - 1e-6, "{eig}");
        let mut best = (f64::INFINITY, DMatrix::zeros(2, 2));
        let mut centre = [1.5, 0.0, 0.5];
        let mut width = 2.0;
        for _ in 0..4 {
            let n = 60;
            for a in 0..=n {
                for bb in 0..=n {
                    for c in 0..=n {
                        let g = |i: usize, c0: f64| c0 + width * (2.0 * i as f64 / n as f64 - 1.0);
                        let m = DMatrix::from_row_slice(
                            2,
                            2,
                            &[
                                g(a, centre[0]),
                                g(bb, centre[1]),
                                g(bb, centre[1]),
                                g(c, centre[2]),
                            ],
                        );
                        if m.clone().symmetric_eigen().eigenvalues.min() < 0.5 {
                            continue;
                        }
                        let f = objective(&m, &d, &y);
                        if f < best.0 {
                            best = (f, m);
                        }
                    }
                }
            }
            centre = [best.1[(0, 0)], best.1[(0, 1)], best.1[(1, 1)]];
            width /= 8.0;
        }
        let f_sdp = objective(&k, &d, &y);
        assert!(
            f_sdp <= best.0 + 1e-6,
            "SDP {f_sdp} vs brute force {}",
            best.0
        );
        assert!((&k - &best.1).amax() < 1e-2, "{k} vs {}", best.1);
    }

    #[test]
    fn one_dimensional_case_is_clamped_least_squares() {
        let d = vec![v(&[1.0]), v(&[2.0])];
        let y = vec![v(&[-1.0]), v(&[-3.0])];
        let options = LabelOptions {
            eps: 0.25,
            relative_ridge: 0.0,
        };
        let k = fit_spd_least_squares(&d, &y, &options, 0).unwrap();
        assert!((k[(0, 0)] - 0.25).abs() < 1e-6);
        let y = vec![v(&[1.0]), v(&[3.0])];
        let k = fit_spd_least_squares(&d, &y, &options, 0).unwrap();
        assert!((k[(0, 0)] - 7.0 / 5.0).abs() < 1e-6);
    }

    #[test]
    fn synthetic_labels_recover_the_true_stiffness() {
        let set = SyntheticSet::generate(&SyntheticConfig::default()).unwrap();
        let labels = fit_labels(&set.train, &set.damping, &LabelOptions::default()).unwrap();
        assert_eq!(labels.len(), set.stiffness.len());
        // Exact data: away from the start (all trajectories at rest) the labels are exact.
        for (t, (k, k_true)) in labels.iter().zip(&set.stiffness).enumerate().skip(5) {
            assert!(
                (k - k_true).amax() < 1e-3 * set.config.k_major,
                "step {t}: {k} vs {k_true}"
            );
        }
        assert!(labels[0].clone().symmetric_eigen().eigenvalues.min() >= 1e-3 - 1e-7);
    }

    #[test]
    fn bad_input_is_an_error() {
        let set = SyntheticSet::generate(&SyntheticConfig::default()).unwrap();
        let options = LabelOptions::default();
        assert!(matches!(
            fit_labels(&set.train, &DMatrix::zeros(3, 3), &options),
            Err(LabelError::DampingShape { .. })
        ));
        let mut demos = set.train.clone();
        demos[2].xdd[7][1] = f64::NAN;
        assert!(matches!(
            fit_labels(&demos, &set.damping, &options),
            Err(LabelError::Demo(DemoError::NonFinite {
                demo: 2,
                sample: 7,
                field: "xdd"
            }))
        ));
        let bad = LabelOptions {
            eps: -1.0,
            ..Default::default()
        };
        assert!(matches!(
            fit_labels(&set.train, &set.damping, &bad),
            Err(LabelError::BadOption { .. })
        ));
        assert!(matches!(
            fit_spd_least_squares(&[v(&[1.0])], &[], &options, 3),
            Err(LabelError::BadPairs { step: 3, .. })
        ));
        // A solve that cannot work: the normal equations overflow.
        let huge = [v(&[1e200, 0.0]), v(&[0.0, 1e200])];
        assert!(matches!(
            fit_spd_least_squares(&huge, &huge, &options, 5),
            Err(LabelError::Solver { step: 5, .. })
        ));
    }
}
