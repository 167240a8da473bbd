//! Small SPD-matrix helpers: vectorisations, matrix square root (2-D closed form, 3-D
//! Newton-Schulz, eigen reference), log/exp maps and stiffness ellipses.

use nalgebra::{DMatrix, DVector, Matrix2, Matrix3, SMatrix, SymmetricEigen};

/// Newton-Schulz iterations used for `sqrtm` in 3-D, by training and inference alike.
/// With the trace normalisation an eigenvalue ratio `lambda_min / tr K` of 1e-5 still
/// converges to machine precision (the product `Z Y` grows about 2.25x per iteration).
pub const NEWTON_SCHULZ_ITERATIONS: usize = 22;

/// The upper triangle of a symmetric `d x d` matrix, column by column
/// (`K00, K01, K11, K02, K12, K22`), without scaling.
pub fn upper_triangle(k: &DMatrix<f64>) -> Vec<f64> {
    let d = k.nrows();
    let mut out = Vec::with_capacity(d * (d + 1) / 2);
    for j in 0..d {
        for i in 0..=j {
            out.push(k[(i, j)]);
        }
    }
    out
}

/// Inverse of [`upper_triangle`]: the symmetric matrix of dimension `d`.
pub fn from_upper_triangle(v: &[f64], d: usize) -> DMatrix<f64> {
    let mut k = DMatrix::zeros(d, d);
    let mut n = 0;
    for j in 0..d {
        for i in 0..=j {
            k[(i, j)] = v[n];
            k[(j, i)] = v[n];
            n += 1;
        }
    }
    k
}

/// Mandel vectorisation (upper triangle, off-diagonals times sqrt 2), an isometry from
/// symmetric matrices with the Frobenius norm to `R^(d(d+1)/2)`.
pub fn mandel(k: &DMatrix<f64>) -> Vec<f64> {
    let d = k.nrows();
    let mut out = Vec::with_capacity(d * (d + 1) / 2);
    for j in 0..d {
        for i in 0..=j {
            out.push(if i == j {
                k[(i, j)]
            } else {
                std::f64::consts::SQRT_2 * k[(i, j)]
            });
        }
    }
    out
}

/// Inverse of [`mandel`].
pub fn from_mandel(v: &[f64], d: usize) -> DMatrix<f64> {
    let mut k = from_upper_triangle(v, d);
    for i in 0..d {
        for j in 0..d {
            if i != j {
                k[(i, j)] /= std::f64::consts::SQRT_2;
            }
        }
    }
    k
}

fn map_eigenvalues(k: &DMatrix<f64>, f: impl Fn(f64) -> f64) -> DMatrix<f64> {
    let sym = (k + k.transpose()) * 0.5;
    let eig = SymmetricEigen::new(sym);
    let vals = DVector::from_iterator(eig.eigenvalues.len(), eig.eigenvalues.iter().map(|l| f(*l)));
    &eig.eigenvectors * DMatrix::from_diagonal(&vals) * eig.eigenvectors.transpose()
}

/// Matrix logarithm of an SPD matrix (eigenvalues clamped at 1e-300).
pub fn spd_log(k: &DMatrix<f64>) -> DMatrix<f64> {
    map_eigenvalues(k, |l| l.max(1e-300).ln())
}

/// Matrix exponential of a symmetric matrix (SPD by construction).
pub fn sym_exp(k: &DMatrix<f64>) -> DMatrix<f64> {
    map_eigenvalues(k, f64::exp)
}

/// Principal square root of a symmetric PSD matrix by eigendecomposition (the reference).
pub fn sqrtm_eig(k: &DMatrix<f64>) -> DMatrix<f64> {
    map_eigenvalues(k, |l| l.max(0.0).sqrt())
}

/// Closed-form principal square root of a 2x2 SPD matrix:
/// `sqrtm(K) = (K + s I) / sqrt(tr K + 2 s)`, `s = sqrt(det K)`
/// (docs/method.md#damping-from-stiffness).
pub fn sqrtm2(k: &Matrix2<f64>) -> Matrix2<f64> {
    let s = k.determinant().max(0.0).sqrt();
    let t = (k.trace() + 2.0 * s).sqrt();
    (k + Matrix2::identity() * s) / t
}

/// Principal square root of a 3x3 SPD matrix by the coupled Newton-Schulz iteration on
/// `A = K / tr K`: `T = (3I - Z Y) / 2`, `Y <- Y T`, `Z <- T Z`, `sqrtm(K) = sqrt(tr K) Y`.
/// Only products and sums, so the same recursion is differentiable in candle.
pub fn sqrtm3(k: &Matrix3<f64>) -> Matrix3<f64> {
    let c = k.trace();
    if c <= 0.0 {
        return Matrix3::zeros();
    }
    let mut y = k / c;
    let mut z = Matrix3::<f64>::identity();
    for _ in 0..NEWTON_SCHULZ_ITERATIONS {
        let t = (Matrix3::<f64>::identity() * 3.0 - z * y) * 0.5;
        y *= t;
        z = t * z;
    }
    y * c.sqrt()
}

/// Principal square root of a fixed-size 2x2 or 3x3 SPD matrix, allocation-free: the
/// closed form of [`sqrtm2`] in 2-D, the Newton-Schulz iteration of [`sqrtm3`] in 3-D.
/// Other sizes use Newton-Schulz as well.
pub fn sqrtm_fixed<const D: usize>(k: &SMatrix<f64, D, D>) -> SMatrix<f64, D, D> {
    let eye = SMatrix::<f64, D, D>::identity();
    if D == 2 {
        let det = k[(0, 0)] * k[(1, 1)] - k[(0, 1)] * k[(1, 0)];
        let s = det.max(0.0).sqrt();
        let t = (k.trace() + 2.0 * s).sqrt();
        return (k + eye * s) / t;
    }
    let c = k.trace();
    if c <= 0.0 {
        return SMatrix::zeros();
    }
    let mut y = k / c;
    let mut z = eye;
    for _ in 0..NEWTON_SCHULZ_ITERATIONS {
        let t: SMatrix<f64, D, D> = (eye * 3.0 - z * y) * 0.5;
        y *= t;
        z = t * z;
    }
    y * c.sqrt()
}

/// Adjoint of the matrix square root: for `S = sqrtm(K)` and an upstream gradient `G`
/// of a scalar loss with respect to `S`, returns the gradient with respect to `K`, the
/// solution `X` of the Lyapunov equation `S X + X S = G` (from `dK = S dS + dS S`; the
/// operator is self-adjoint for symmetric `S`). Solved as a `D^2` linear system by
/// Gaussian elimination with partial pivoting, allocation-free (`D <= 3`). Returns zeros
/// if `S` is singular.
pub fn sqrtm_backward<const D: usize>(
    s: &SMatrix<f64, D, D>,
    g: &SMatrix<f64, D, D>,
) -> SMatrix<f64, D, D> {
    const MAX: usize = 9;
    let n = D * D;
    assert!(n <= MAX, "sqrtm_backward supports D <= 3");
    let mut a = [[0.0f64; MAX + 1]; MAX];
    // Unknown X_ij at index i * D + j; equation (i, j): sum_k S_ik X_kj + X_ik S_kj = G_ij.
    for i in 0..D {
        for j in 0..D {
            let row = i * D + j;
            for k in 0..D {
                a[row][k * D + j] += s[(i, k)];
                a[row][i * D + k] += s[(k, j)];
            }
            a[row][n] = g[(i, j)];
        }
    }
    for col in 0..n {
        let pivot = (col..n)
            .max_by(|&p, &q| a[p][col].abs().total_cmp(&a[q][col].abs()))
            .unwrap_or(col);
        if a[pivot][col].abs() < 1e-300 {
            return SMatrix::zeros();
        }
        a.swap(col, pivot);
        let pivot_row = a[col];
        for row in &mut a[col + 1..n] {
            let f = row[col] / pivot_row[col];
            if f != 0.0 {
                for (entry, p) in row[col..=n].iter_mut().zip(&pivot_row[col..=n]) {
                    *entry -= f * p;
                }
            }
        }
    }
    let mut x = [0.0f64; MAX];
    for row in (0..n).rev() {
        let mut acc = a[row][n];
        for c in row + 1..n {
            acc -= a[row][c] * x[c];
        }
        x[row] = acc / a[row][row];
    }
    SMatrix::from_fn(|i, j| x[i * D + j])
}

/// Rotation by `angle` (rad, counter-clockwise) in the plane.
pub fn rotation2(angle: f64) -> Matrix2<f64> {
    let (s, c) = angle.sin_cos();
    Matrix2::new(c, -s, s, c)
}

/// Boundary of the stiffness ellipse of a 2x2 SPD `K`: the image `K u` of the unit
/// circle (Mussa-Ivaldi et al. 1985, ref. \[33\]), `n` points, scaled by `scale`, centred
/// at `centre`.
pub fn stiffness_ellipse(
    k: &Matrix2<f64>,
    centre: (f64, f64),
    scale: f64,
    n: usize,
) -> Vec<(f64, f64)> {
    (0..=n)
        .map(|i| {
            let a = std::f64::consts::TAU * i as f64 / n as f64;
            let p = k * nalgebra::Vector2::new(a.cos(), a.sin()) * scale;
            (centre.0 + p.x, centre.1 + p.y)
        })
        .collect()
}

/// Projects a symmetric matrix onto `{K >= floor I}` (eigenvalue clamping).
pub fn clamp_spd(k: &DMatrix<f64>, floor: f64) -> DMatrix<f64> {
    map_eigenvalues(k, |l| l.max(floor))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vectorisations_round_trip() {
        let k = DMatrix::from_row_slice(3, 3, &[4.0, 1.0, 0.5, 1.0, 3.0, -0.2, 0.5, -0.2, 2.0]);
        assert_eq!(upper_triangle(&k), vec![4.0, 1.0, 3.0, 0.5, -0.2, 2.0]);
        assert_eq!(from_upper_triangle(&upper_triangle(&k), 3), k);
        assert!((from_mandel(&mandel(&k), 3) - &k).amax() < 1e-15);
        let m = mandel(&k);
        let frob2: f64 = m.iter().map(|v| v * v).sum();
        assert!((frob2 - k.norm_squared()).abs() < 1e-12);
    }

    #[test]
    fn square_roots_agree_with_the_eigen_reference() {
        let k2 = Matrix2::new(5.0, 2.0, 2.0, 1.5);
        let r2 = sqrtm2(&k2);
        assert!((r2 * r2 - k2).amax() < 1e-12);
        let e2 = sqrtm_eig(&DMatrix::from_column_slice(2, 2, k2.as_slice()));
        assert!((DMatrix::from_column_slice(2, 2, r2.as_slice()) - e2).amax() < 1e-12);
        // An ill-conditioned 3x3 (eigenvalues 300, 10, 0.01), rotated.
        let q = nalgebra::Rotation3::from_euler_angles(0.3, -0.7, 1.1).into_inner();
        let k3 =
            q * Matrix3::from_diagonal(&nalgebra::Vector3::new(300.0, 10.0, 0.01)) * q.transpose();
        let r3 = sqrtm3(&k3);
        let e3 = sqrtm_eig(&DMatrix::from_column_slice(3, 3, k3.as_slice()));
        assert!(
            (DMatrix::from_column_slice(3, 3, r3.as_slice()) - e3).amax() < 1e-9,
            "{r3}"
        );
        assert!((r3 * r3 - k3).amax() < 1e-8);
    }

    #[test]
    fn log_and_exp_are_inverse() {
        let k = DMatrix::from_row_slice(2, 2, &[5.0, 2.0, 2.0, 1.5]);
        assert!((sym_exp(&spd_log(&k)) - &k).amax() < 1e-12);
        let c = clamp_spd(&DMatrix::from_row_slice(2, 2, &[1.0, 2.0, 2.0, 1.0]), 0.1);
        assert!(SymmetricEigen::new(c).eigenvalues.min() >= 0.1 - 1e-12);
    }

    #[test]
    fn fixed_size_square_root_and_its_adjoint_match_references() {
        let k2 = Matrix2::new(5.0, 2.0, 2.0, 1.5);
        assert!((sqrtm_fixed(&k2) - sqrtm2(&k2)).amax() < 1e-14);
        let q = nalgebra::Rotation3::from_euler_angles(0.3, -0.7, 1.1).into_inner();
        let k3 =
            q * Matrix3::from_diagonal(&nalgebra::Vector3::new(30.0, 10.0, 0.5)) * q.transpose();
        assert!((sqrtm_fixed(&k3) - sqrtm3(&k3)).amax() < 1e-14);
        // Adjoint against central finite differences of <G, sqrtm(K)> over symmetric
        // perturbations E_ij + E_ji (the gradient is symmetric for symmetric G).
        let g3 = Matrix3::new(0.3, -1.0, 0.2, -1.0, 0.5, 0.7, 0.2, 0.7, -0.4);
        let x = sqrtm_backward(&sqrtm_fixed(&k3), &g3);
        let h = 1e-6;
        for i in 0..3 {
            for j in 0..=i {
                let mut e = Matrix3::zeros();
                e[(i, j)] += 1.0;
                e[(j, i)] += 1.0;
                let f = |m: Matrix3<f64>| sqrtm_fixed(&m).component_mul(&g3).sum();
                let fd = (f(k3 + e * h) - f(k3 - e * h)) / (2.0 * h);
                let analytic = (x.component_mul(&e)).sum();
                assert!(
                    (fd - analytic).abs() < 1e-7,
                    "({i},{j}): {fd} vs {analytic}"
                );
            }
        }
        let g2 = Matrix2::new(1.0, 0.5, 0.5, -2.0);
        let x2 = sqrtm_backward(&sqrtm_fixed(&k2), &g2);
        let s2 = sqrtm_fixed(&k2);
        assert!((s2 * x2 + x2 * s2 - g2).amax() < 1e-12);
    }
}
