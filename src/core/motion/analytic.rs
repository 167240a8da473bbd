//! Hand-made analytic diffeomorphisms implementing [`LatentMotion`], with exact (or
//! Newton-exact) inverses: references for testing modulation, KMP comparisons and figures
//! without a trained network.
//!
//! All maps fix the origin (`G(0) = 0`), so the goal of every motion is the origin.

use nalgebra::DMatrix;

use super::LatentMotion;

/// The largest dimension the analytic maps support (they use stack buffers).
pub const MAX_ANALYTIC_DIM: usize = 3;

/// An error building an analytic map.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum AnalyticError {
    #[error("analytic map: dimension {dim} is not supported (1..={MAX_ANALYTIC_DIM})")]
    Dimension { dim: usize },
    #[error("analytic map: matrix is {rows}x{cols}, expected {dim}x{dim}")]
    Shape {
        rows: usize,
        cols: usize,
        dim: usize,
    },
    #[error("analytic map: matrix is singular or not finite")]
    Singular,
    #[error("analytic map: {field} = {value} is invalid: {reason}")]
    Parameter {
        field: &'static str,
        value: f64,
        reason: &'static str,
    },
}

fn check_dim(dim: usize) -> Result<(), AnalyticError> {
    if dim == 0 || dim > MAX_ANALYTIC_DIM {
        return Err(AnalyticError::Dimension { dim });
    }
    Ok(())
}

fn check_alpha(alpha: f64) -> Result<(), AnalyticError> {
    if !(alpha.is_finite() && alpha > 0.0) {
        return Err(AnalyticError::Parameter {
            field: "alpha",
            value: alpha,
            reason: "must be a positive finite rate in 1/s",
        });
    }
    Ok(())
}

/// `G(x) = x`: the motion is a straight line to the goal at exponential speed.
#[derive(Debug, Clone)]
pub struct IdentityMap {
    dim: usize,
    alpha: f64,
}

impl IdentityMap {
    pub fn new(dim: usize, alpha: f64) -> Result<Self, AnalyticError> {
        check_dim(dim)?;
        check_alpha(alpha)?;
        Ok(Self { dim, alpha })
    }
}

impl LatentMotion for IdentityMap {
    fn dim(&self) -> usize {
        self.dim
    }
    fn alpha(&self) -> f64 {
        self.alpha
    }
    fn to_latent(&self, x: &[f64], y: &mut [f64]) {
        y.copy_from_slice(x);
    }
    fn from_latent(&self, y: &[f64], x: &mut [f64]) {
        x.copy_from_slice(y);
    }
}

/// `G(x) = A x` with an invertible `A` (e.g. SPD): straight task-space paths, but latent
/// energies that are anisotropic in task space.
#[derive(Debug, Clone)]
pub struct LinearMap {
    dim: usize,
    alpha: f64,
    a: [[f64; MAX_ANALYTIC_DIM]; MAX_ANALYTIC_DIM],
    a_inv: [[f64; MAX_ANALYTIC_DIM]; MAX_ANALYTIC_DIM],
}

impl LinearMap {
    pub fn new(a: &DMatrix<f64>, alpha: f64) -> Result<Self, AnalyticError> {
        let dim = a.nrows();
        check_dim(dim)?;
        check_alpha(alpha)?;
        if a.ncols() != dim {
            return Err(AnalyticError::Shape {
                rows: a.nrows(),
                cols: a.ncols(),
                dim,
            });
        }
        let inv = a.clone().try_inverse().ok_or(AnalyticError::Singular)?;
        if inv.iter().any(|v| !v.is_finite()) {
            return Err(AnalyticError::Singular);
        }
        let mut m = [[0.0; MAX_ANALYTIC_DIM]; MAX_ANALYTIC_DIM];
        let mut mi = m;
        for i in 0..dim {
            for j in 0..dim {
                m[i][j] = a[(i, j)];
                mi[i][j] = inv[(i, j)];
            }
        }
        Ok(Self {
            dim,
            alpha,
            a: m,
            a_inv: mi,
        })
    }
}

fn mat_vec(
    m: &[[f64; MAX_ANALYTIC_DIM]; MAX_ANALYTIC_DIM],
    dim: usize,
    v: &[f64],
    out: &mut [f64],
) {
    for i in 0..dim {
        out[i] = (0..dim).map(|j| m[i][j] * v[j]).sum();
    }
}

impl LatentMotion for LinearMap {
    fn dim(&self) -> usize {
        self.dim
    }
    fn alpha(&self) -> f64 {
        self.alpha
    }
    fn to_latent(&self, x: &[f64], y: &mut [f64]) {
        mat_vec(&self.a, self.dim, x, y);
    }
    fn from_latent(&self, y: &[f64], x: &mut [f64]) {
        mat_vec(&self.a_inv, self.dim, y, x);
    }
}

/// `G(x) = x + c tanh(A x / L) L`: a smooth nonlinear map, invertible when
/// `|c| ||A||_2 < 1` (then `I + c diag(sech^2) A` is never singular). The inverse is
/// computed by Newton's method to machine precision.
#[derive(Debug, Clone)]
pub struct TanhMap {
    dim: usize,
    alpha: f64,
    a: [[f64; MAX_ANALYTIC_DIM]; MAX_ANALYTIC_DIM],
    c: f64,
    length: f64,
}

impl TanhMap {
    /// `length` (data units) sets where the map bends; `c |A|_2 < 1` is required.
    pub fn new(a: &DMatrix<f64>, c: f64, length: f64, alpha: f64) -> Result<Self, AnalyticError> {
        let dim = a.nrows();
        check_dim(dim)?;
        check_alpha(alpha)?;
        if a.ncols() != dim {
            return Err(AnalyticError::Shape {
                rows: a.nrows(),
                cols: a.ncols(),
                dim,
            });
        }
        if !(length.is_finite() && length > 0.0) {
            return Err(AnalyticError::Parameter {
                field: "length",
                value: length,
                reason: "must be positive",
            });
        }
        let norm = a.clone().svd(false, false).singular_values.max();
        if !(c.is_finite() && (c.abs() * norm) < 1.0) {
            return Err(AnalyticError::Parameter {
                field: "c",
                value: c,
                reason: "|c| ||A||_2 must be below 1 for the map to be invertible",
            });
        }
        let mut m = [[0.0; MAX_ANALYTIC_DIM]; MAX_ANALYTIC_DIM];
        for i in 0..dim {
            for j in 0..dim {
                m[i][j] = a[(i, j)];
            }
        }
        Ok(Self {
            dim,
            alpha,
            a: m,
            c,
            length,
        })
    }

    fn forward(&self, x: &[f64], y: &mut [f64]) {
        let mut ax = [0.0; MAX_ANALYTIC_DIM];
        mat_vec(&self.a, self.dim, x, &mut ax);
        for i in 0..self.dim {
            y[i] = x[i] + self.c * self.length * (ax[i] / self.length).tanh();
        }
    }
}

/// Solves the small dense system `m z = b` in place (Gaussian elimination with partial
/// pivoting); returns false if singular.
fn solve_small(
    m: &mut [[f64; MAX_ANALYTIC_DIM]; MAX_ANALYTIC_DIM],
    b: &mut [f64],
    dim: usize,
) -> bool {
    for col in 0..dim {
        let piv = (col..dim)
            .max_by(|&i, &j| m[i][col].abs().total_cmp(&m[j][col].abs()))
            .unwrap_or(col);
        if m[piv][col].abs() < 1e-300 {
            return false;
        }
        m.swap(col, piv);
        b.swap(col, piv);
        let pivot = m[col];
        for row in col + 1..dim {
            let f = m[row][col] / pivot[col];
            for (entry, p) in m[row][col..dim].iter_mut().zip(&pivot[col..dim]) {
                *entry -= f * p;
            }
            b[row] -= f * b[col];
        }
    }
    for col in (0..dim).rev() {
        let mut s = b[col];
        for k in col + 1..dim {
            s -= m[col][k] * b[k];
        }
        b[col] = s / m[col][col];
    }
    true
}

impl LatentMotion for TanhMap {
    fn dim(&self) -> usize {
        self.dim
    }
    fn alpha(&self) -> f64 {
        self.alpha
    }
    fn to_latent(&self, x: &[f64], y: &mut [f64]) {
        self.forward(x, y);
    }
    fn from_latent(&self, y: &[f64], x: &mut [f64]) {
        let d = self.dim;
        x[..d].copy_from_slice(&y[..d]);
        let mut g = [0.0; MAX_ANALYTIC_DIM];
        for _ in 0..60 {
            self.forward(x, &mut g);
            let mut r = [0.0; MAX_ANALYTIC_DIM];
            let mut rn = 0.0f64;
            for i in 0..d {
                r[i] = g[i] - y[i];
                rn = rn.max(r[i].abs());
            }
            let scale = y[..d].iter().fold(1.0f64, |m, v| m.max(v.abs()));
            if rn <= 1e-15 * scale {
                break;
            }
            // Jacobian I + c diag(sech^2(A x / L)) A.
            let mut ax = [0.0; MAX_ANALYTIC_DIM];
            mat_vec(&self.a, d, x, &mut ax);
            let mut jac = [[0.0; MAX_ANALYTIC_DIM]; MAX_ANALYTIC_DIM];
            for (i, (row, a_row)) in jac.iter_mut().zip(&self.a).take(d).enumerate() {
                let th = (ax[i] / self.length).tanh();
                let sech2 = 1.0 - th * th;
                for (entry, a_ij) in row.iter_mut().zip(a_row).take(d) {
                    *entry = self.c * sech2 * a_ij;
                }
                row[i] += 1.0;
            }
            if !solve_small(&mut jac, &mut r, d) {
                break;
            }
            for i in 0..d {
                x[i] -= r[i];
            }
        }
    }
}

/// A composition of affine coupling layers with closed-form inverses, the same structure as
/// the learned network (eq. 6): layer `k` keeps coordinate `j = k mod dim` and maps every
/// other coordinate `i` to `z_i exp(s_i(z_j)) + t_i(z_j)` with
/// `s_i(z) = p_k sin(z / L + phi_ki)` and `t_i(z) = q_k L tanh(z / L)`, so `t(0) = 0` and
/// `G(0) = 0`. Strongly curved flows, like LASA shapes, at length scale `L`.
#[derive(Debug, Clone)]
pub struct CouplingMap {
    dim: usize,
    alpha: f64,
    length: f64,
    /// Per layer: (p, q, phases).
    layers: Vec<(f64, f64, [f64; MAX_ANALYTIC_DIM])>,
}

impl CouplingMap {
    /// `layers` gives per layer the scale amplitude `p`, the shift gain `q` and phases.
    pub fn new(
        dim: usize,
        alpha: f64,
        length: f64,
        layers: Vec<(f64, f64, [f64; MAX_ANALYTIC_DIM])>,
    ) -> Result<Self, AnalyticError> {
        if !(2..=MAX_ANALYTIC_DIM).contains(&dim) {
            return Err(AnalyticError::Dimension { dim });
        }
        check_alpha(alpha)?;
        if !(length.is_finite() && length > 0.0) {
            return Err(AnalyticError::Parameter {
                field: "length",
                value: length,
                reason: "must be positive",
            });
        }
        for (p, q, ph) in &layers {
            if !(p.is_finite() && q.is_finite() && ph.iter().all(|v| v.is_finite())) {
                return Err(AnalyticError::Parameter {
                    field: "layers",
                    value: f64::NAN,
                    reason: "every layer parameter must be finite",
                });
            }
        }
        Ok(Self {
            dim,
            alpha,
            length,
            layers,
        })
    }

    /// A fixed, fairly curved 2-D example at length scale `length` (data units).
    pub fn example_2d(length: f64, alpha: f64) -> Result<Self, AnalyticError> {
        Self::new(
            2,
            alpha,
            length,
            vec![
                (0.25, 0.6, [0.3, 1.1, 0.0]),
                (-0.2, -0.5, [0.7, -0.4, 0.0]),
                (0.15, 0.4, [-0.9, 0.2, 0.0]),
                (0.1, -0.3, [0.4, 0.8, 0.0]),
            ],
        )
    }

    /// A fixed 3-D example at length scale `length`.
    pub fn example_3d(length: f64, alpha: f64) -> Result<Self, AnalyticError> {
        Self::new(
            3,
            alpha,
            length,
            vec![
                (0.2, 0.5, [0.3, 1.1, -0.6]),
                (-0.15, -0.4, [0.7, -0.4, 0.9]),
                (0.1, 0.35, [-0.9, 0.2, 0.5]),
            ],
        )
    }
}

impl LatentMotion for CouplingMap {
    fn dim(&self) -> usize {
        self.dim
    }
    fn alpha(&self) -> f64 {
        self.alpha
    }
    fn to_latent(&self, x: &[f64], y: &mut [f64]) {
        let d = self.dim;
        y[..d].copy_from_slice(&x[..d]);
        for (k, (p, q, ph)) in self.layers.iter().enumerate() {
            let j = k % d;
            let zj = y[j] / self.length;
            for i in (0..d).filter(|&i| i != j) {
                let s = p * (zj + ph[i]).sin();
                let t = q * self.length * zj.tanh();
                y[i] = y[i] * s.exp() + t;
            }
        }
    }
    fn from_latent(&self, y: &[f64], x: &mut [f64]) {
        let d = self.dim;
        x[..d].copy_from_slice(&y[..d]);
        for (k, (p, q, ph)) in self.layers.iter().enumerate().rev() {
            let j = k % d;
            let zj = x[j] / self.length;
            for i in (0..d).filter(|&i| i != j) {
                let s = p * (zj + ph[i]).sin();
                let t = q * self.length * zj.tanh();
                x[i] = (x[i] - t) * (-s).exp();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn roundtrip(m: &dyn LatentMotion, x: &[f64]) -> f64 {
        let mut y = vec![0.0; m.dim()];
        let mut back = vec![0.0; m.dim()];
        m.to_latent(x, &mut y);
        m.from_latent(&y, &mut back);
        x.iter()
            .zip(&back)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max)
    }

    #[test]
    fn maps_fix_the_origin_and_invert() {
        let a = DMatrix::from_row_slice(2, 2, &[2.0, 0.5, 0.5, 1.0]);
        let maps: Vec<Box<dyn LatentMotion>> = vec![
            Box::new(IdentityMap::new(2, 1.0).unwrap()),
            Box::new(LinearMap::new(&a, 1.0).unwrap()),
            Box::new(TanhMap::new(&a, 0.4, 30.0, 1.0).unwrap()),
            Box::new(CouplingMap::example_2d(40.0, 1.0).unwrap()),
        ];
        for m in &maps {
            let mut y = [1.0; 2];
            m.to_latent(&[0.0, 0.0], &mut y);
            assert!(y.iter().all(|v| v.abs() < 1e-12), "G(0) = {y:?}");
            for x in [[10.0, -20.0], [-150.0, 80.0], [0.3, 0.1], [200.0, 200.0]] {
                assert!(roundtrip(m.as_ref(), &x) < 1e-9, "roundtrip at {x:?}");
            }
        }
        let c3 = CouplingMap::example_3d(40.0, 1.0).unwrap();
        assert!(roundtrip(&c3, &[30.0, -50.0, 12.0]) < 1e-9);
    }

    #[test]
    fn tanh_map_rejects_non_invertible_gain() {
        let a = DMatrix::from_row_slice(2, 2, &[2.0, 0.0, 0.0, 1.0]);
        assert!(matches!(
            TanhMap::new(&a, 0.6, 10.0, 1.0),
            Err(AnalyticError::Parameter { field: "c", .. })
        ));
        assert!(matches!(
            IdentityMap::new(4, 1.0),
            Err(AnalyticError::Dimension { dim: 4 })
        ));
        assert!(IdentityMap::new(2, f64::NAN).is_err());
    }
}
