//! Demonstrations for stiffness learning: samples of `x, xd, xdd, f_e` and the reference
//! `x_r`, in any dimension, independent of where they come from (synthetic generator,
//! simulator recordings, a robot).

use nalgebra::DVector;

/// Errors of a demonstration set.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum DemoError {
    #[error("no demonstrations given")]
    Empty,
    #[error("demonstration {demo} has {found} samples, at least {needed} needed")]
    TooFewSamples { demo: usize, found: usize, needed: usize },
    #[error("demonstration {demo}: field `{field}` has {found} samples, `x` has {expected}")]
    LengthMismatch { demo: usize, field: &'static str, expected: usize, found: usize },
    #[error("demonstration {demo}, sample {sample}: field `{field}` has dimension {found}, expected {expected}")]
    DimensionMismatch { demo: usize, sample: usize, field: &'static str, expected: usize, found: usize },
    #[error("demonstration {demo}, sample {sample}: field `{field}` is not finite")]
    NonFinite { demo: usize, sample: usize, field: &'static str },
    #[error("dimension {found} is not supported here (supported: {supported})")]
    UnsupportedDimension { found: usize, supported: &'static str },
}

/// One demonstration, a plain struct of arrays. Units: m, m/s, m/s^2 and N per unit mass
/// (the end effector is modelled as a unit mass, eq. (1)), so forces and accelerations
/// share units.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Demonstration {
    /// Position `x_t` (m).
    pub x: Vec<DVector<f64>>,
    /// Velocity `xd_t` (m/s).
    pub xd: Vec<DVector<f64>>,
    /// Acceleration `xdd_t` (m/s^2).
    pub xdd: Vec<DVector<f64>>,
    /// Interaction force `f_e_t` read by the force sensor (N per unit mass).
    pub f_e: Vec<DVector<f64>>,
    /// Reference (attractor) `x_r_t`, e.g. from the motion model (m).
    pub x_r: Vec<DVector<f64>>,
}

impl Demonstration {
    /// Number of samples.
    pub fn len(&self) -> usize {
        self.x.len()
    }

    /// True without samples.
    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }

    /// Dimension of the samples (0 when empty).
    pub fn dim(&self) -> usize {
        self.x.first().map(|v| v.len()).unwrap_or(0)
    }

    /// Control force `f_c = xdd - f_e` of sample `k`, eq. (1).
    pub fn control_force(&self, k: usize) -> DVector<f64> {
        &self.xdd[k] - &self.f_e[k]
    }

    /// Displacement `x_r - x` of sample `k`.
    pub fn displacement(&self, k: usize) -> DVector<f64> {
        &self.x_r[k] - &self.x[k]
    }

    /// Network input `(x, xd, f_e)` of sample `k`.
    pub fn input(&self, k: usize) -> Vec<f64> {
        self.x[k].iter().chain(self.xd[k].iter()).chain(self.f_e[k].iter()).copied().collect()
    }
}

/// Checks a set of demonstrations: non-empty, each with at least `min_samples` samples,
/// equal field lengths, one dimension throughout, finite values. Returns the dimension.
pub fn validate(demos: &[Demonstration], min_samples: usize) -> Result<usize, DemoError> {
    let first = demos.first().ok_or(DemoError::Empty)?;
    let dim = first.dim();
    for (d, demo) in demos.iter().enumerate() {
        let n = demo.len();
        if n < min_samples.max(1) {
            return Err(DemoError::TooFewSamples { demo: d, found: n, needed: min_samples.max(1) });
        }
        let fields: [(&'static str, &Vec<DVector<f64>>); 5] =
            [("x", &demo.x), ("xd", &demo.xd), ("xdd", &demo.xdd), ("f_e", &demo.f_e), ("x_r", &demo.x_r)];
        for (field, values) in fields {
            if values.len() != n {
                return Err(DemoError::LengthMismatch { demo: d, field, expected: n, found: values.len() });
            }
            for (sample, v) in values.iter().enumerate() {
                if v.len() != dim || dim == 0 {
                    return Err(DemoError::DimensionMismatch { demo: d, sample, field, expected: dim, found: v.len() });
                }
                if v.iter().any(|c| !c.is_finite()) {
                    return Err(DemoError::NonFinite { demo: d, sample, field });
                }
            }
        }
    }
    Ok(dim)
}

/// Checks that the dimension is 2 or 3 (the encoder's Cholesky head and `sqrtm`).
pub fn require_2d_or_3d(dim: usize) -> Result<(), DemoError> {
    if dim == 2 || dim == 3 { Ok(()) } else { Err(DemoError::UnsupportedDimension { found: dim, supported: "2 or 3" }) }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn demo(n: usize) -> Demonstration {
        let v = |a: f64| DVector::from_vec(vec![a, -a]);
        Demonstration {
            x: (0..n).map(|i| v(i as f64)).collect(),
            xd: (0..n).map(|_| v(0.0)).collect(),
            xdd: (0..n).map(|_| v(1.0)).collect(),
            f_e: (0..n).map(|_| v(0.5)).collect(),
            x_r: (0..n).map(|_| v(0.0)).collect(),
        }
    }

    #[test]
    fn validation_names_the_bad_field() {
        assert_eq!(validate(&[demo(5)], 2), Ok(2));
        assert_eq!(validate(&[], 2), Err(DemoError::Empty));
        assert!(matches!(validate(&[demo(1)], 2), Err(DemoError::TooFewSamples { demo: 0, .. })));
        let mut d = demo(5);
        d.f_e[3][1] = f64::NAN;
        assert_eq!(validate(&[demo(4), d], 2), Err(DemoError::NonFinite { demo: 1, sample: 3, field: "f_e" }));
        let mut d = demo(5);
        d.xd.pop();
        assert!(matches!(validate(&[d], 2), Err(DemoError::LengthMismatch { field: "xd", .. })));
        let mut d = demo(5);
        d.x_r[2] = DVector::from_vec(vec![0.0]);
        assert!(matches!(validate(&[d], 2), Err(DemoError::DimensionMismatch { field: "x_r", sample: 2, .. })));
        assert_eq!(demo(3).control_force(0), DVector::from_vec(vec![0.5, -0.5]));
        assert_eq!(demo(3).input(1), vec![1.0, -1.0, 0.0, 0.0, 0.5, -0.5]);
    }
}
