//! The paper's synthetic stiffness data set (sec. 4.2): a unit-mass mass-spring-damper,
//! eq. (2) with the attractor at the origin, driven by hand-designed force profiles, with
//! a full SPD stiffness that rotates from a horizontal to a vertical ellipse.
//!
//! Our reading of "ten groups of different but proportional forces": one smooth base
//! profile `f(t)`, scaled per group *and per axis*, `f_n(t) = diag(a_n, b_n[, c_n]) f(t)`.
//! A single scalar per group would make every trajectory a multiple of the first (the
//! system is linear), so the displacements at a time step would all be parallel and the
//! per-step stiffness could not be identified from them. The factors are drawn from the
//! seed; groups 0, 2, 4, 6, 8 train and 1, 3, 5, 7, 9 test.

use nalgebra::{DMatrix, DVector, Matrix2, Matrix3, Rotation3, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use super::demo::Demonstration;
use super::spd::rotation2;

/// Settings of the generator.
#[derive(Debug, Clone, PartialEq)]
pub struct SyntheticConfig {
    /// 2 (the paper's set) or 3 (the robot's variant).
    pub dim: usize,
    /// Samples per trajectory.
    pub steps: usize,
    /// Sampling period (s).
    pub dt: f64,
    /// Major and minor stiffness eigenvalues (N/m per unit mass); 3-D uses the mean of the
    /// two as the third.
    pub k_major: f64,
    pub k_minor: f64,
    /// Constant isotropic damping coefficient (N s/m per unit mass).
    pub damping: f64,
    /// Peak of the base force profile (N per unit mass).
    pub force_amplitude: f64,
    /// Range `[lo, hi]` of the per-group, per-axis force factors.
    pub scale_range: (f64, f64),
    /// Seed of the force factors and the base profile's phases.
    pub seed: u64,
}

impl Default for SyntheticConfig {
    fn default() -> Self {
        Self {
            dim: 2,
            steps: 200,
            dt: 0.02,
            k_major: 20.0,
            k_minor: 5.0,
            damping: 4.0,
            force_amplitude: 6.0,
            scale_range: (0.4, 1.6),
            seed: 0,
        }
    }
}

/// Errors of the generator's settings.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum SyntheticError {
    #[error("synthetic config: `{field}` {reason}")]
    BadConfig {
        field: &'static str,
        reason: &'static str,
    },
}

/// The generated set: five training and five test trajectories, and the ground truth.
#[derive(Debug, Clone, PartialEq)]
pub struct SyntheticSet {
    pub config: SyntheticConfig,
    pub train: Vec<Demonstration>,
    pub test: Vec<Demonstration>,
    /// True stiffness at each step, the same on every trajectory.
    pub stiffness: Vec<DMatrix<f64>>,
    /// The constant true damping matrix.
    pub damping: DMatrix<f64>,
    /// Per-axis force factors of the training and test groups.
    pub train_factors: Vec<Vec<f64>>,
    pub test_factors: Vec<Vec<f64>>,
}

/// Rotation angle of the stiffness at normalised time `s` in `[0, 1]`: a smooth ramp
/// (zero slope at both ends) from 0 to pi/2.
fn rotation_angle(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    std::f64::consts::FRAC_PI_2 * (3.0 * s * s - 2.0 * s * s * s)
}

/// True stiffness at normalised time `s`: `R^T K_0 R` with `K_0` the horizontal ellipse
/// (major axis along x) and `R` rotating clockwise until the major axis is vertical
/// (along y in 2-D; in 3-D a rotation about y brings the major axis from x to z).
pub fn true_stiffness(config: &SyntheticConfig, s: f64) -> DMatrix<f64> {
    let a = rotation_angle(s);
    if config.dim == 2 {
        let k0 = Matrix2::new(config.k_major, 0.0, 0.0, config.k_minor);
        let r = rotation2(a);
        let k = r.transpose() * k0 * r;
        DMatrix::from_column_slice(2, 2, k.as_slice())
    } else {
        let mid = 0.5 * (config.k_major + config.k_minor);
        let k0 = Matrix3::from_diagonal(&Vector3::new(config.k_major, mid, config.k_minor));
        let r = Rotation3::from_axis_angle(&Vector3::y_axis(), a).into_inner();
        let k = r * k0 * r.transpose();
        DMatrix::from_column_slice(3, 3, k.as_slice())
    }
}

/// Base force profile at normalised time `s`: a push out and back along a curved path,
/// zero at both ends (sums of `sin(j pi s)` with seeded phases of the small harmonics).
fn base_force(dim: usize, amplitude: f64, phases: &[f64], s: f64) -> DVector<f64> {
    let pi = std::f64::consts::PI;
    let bump = (pi * s).sin();
    let mut f = DVector::zeros(dim);
    f[0] = amplitude * (bump + 0.3 * (2.0 * pi * s + phases[0]).sin() * bump);
    f[1] = amplitude
        * (0.8 * (2.0 * pi * s).sin()
            + 0.4 * bump
            + 0.25 * (3.0 * pi * s + phases[1]).sin() * bump);
    if dim == 3 {
        f[2] = amplitude * (0.5 * bump + 0.8 * (2.0 * pi * s + phases[2]).sin() * bump);
    }
    f
}

impl SyntheticSet {
    /// Generates the set. The dynamics are integrated with RK4 at `dt / 10`; every stored
    /// sample satisfies eq. (2) exactly: `xdd = K_t (0 - x) - D xd + f_e`.
    pub fn generate(config: &SyntheticConfig) -> Result<SyntheticSet, SyntheticError> {
        let bad = |field, reason| Err(SyntheticError::BadConfig { field, reason });
        if config.dim != 2 && config.dim != 3 {
            return bad("dim", "must be 2 or 3");
        }
        if config.steps < 3 {
            return bad("steps", "must be at least 3");
        }
        if !(config.dt > 0.0 && config.dt.is_finite()) {
            return bad("dt", "must be positive and finite");
        }
        if !(config.k_minor > 0.0 && config.k_major >= config.k_minor && config.k_major.is_finite())
        {
            return bad("k_major/k_minor", "need 0 < k_minor <= k_major");
        }
        if !(config.damping >= 0.0 && config.damping.is_finite()) {
            return bad("damping", "must be finite and >= 0");
        }
        if !(config.force_amplitude.is_finite() && config.force_amplitude > 0.0) {
            return bad("force_amplitude", "must be positive and finite");
        }
        let (lo, hi) = config.scale_range;
        if !(lo > 0.0 && hi >= lo && hi.is_finite()) {
            return bad("scale_range", "need 0 < lo <= hi");
        }
        let dim = config.dim;
        let mut rng = StdRng::seed_from_u64(config.seed);
        let phases: Vec<f64> = (0..3)
            .map(|_| rng.random_range(0.0..std::f64::consts::TAU))
            .collect();
        // Ten groups; per axis an even grid of ten factors over the range. The training
        // groups take grid positions 0, 2, 4, 6, 9 (both extremes) and the test groups
        // 1, 3, 5, 7, 8, each set shuffled per axis: test forces lie inside the range
        // of the training forces on every axis, in new combinations.
        let mut factors = vec![vec![0.0; dim]; 10];
        #[expect(
            clippy::needless_range_loop,
            reason = "`axis` indexes each group's factors, `factors[g][axis]`, not `factors`"
        )]
        for axis in 0..dim {
            let grid = |i: usize| lo + (hi - lo) * i as f64 / 9.0;
            for (groups, positions) in [
                ([0, 2, 4, 6, 8], [0, 2, 4, 6, 9]),
                ([1, 3, 5, 7, 9], [1, 3, 5, 7, 8]),
            ] {
                let mut positions = positions;
                for i in (1..positions.len()).rev() {
                    positions.swap(i, rng.random_range(0..=i));
                }
                for (g, p) in groups.iter().zip(positions) {
                    factors[*g][axis] = grid(p);
                }
            }
        }
        let duration = config.dt * (config.steps - 1) as f64;
        let damping = DMatrix::identity(dim, dim) * config.damping;
        let stiffness: Vec<DMatrix<f64>> = (0..config.steps)
            .map(|k| true_stiffness(config, k as f64 * config.dt / duration))
            .collect();
        let mut train = Vec::new();
        let mut test = Vec::new();
        let mut train_factors = Vec::new();
        let mut test_factors = Vec::new();
        for (g, factor) in factors.iter().enumerate() {
            let scale = DVector::from_column_slice(factor);
            let force = |t: f64| {
                base_force(dim, config.force_amplitude, &phases, t / duration).component_mul(&scale)
            };
            let accel = |t: f64, x: &DVector<f64>, v: &DVector<f64>| {
                let k = true_stiffness(config, t / duration);
                -(k * x) - &damping * v + force(t)
            };
            let mut demo = Demonstration::default();
            let mut x = DVector::zeros(dim);
            let mut v = DVector::zeros(dim);
            let substeps = 10;
            let h = config.dt / substeps as f64;
            for k in 0..config.steps {
                let t = k as f64 * config.dt;
                demo.x.push(x.clone());
                demo.xd.push(v.clone());
                demo.xdd.push(accel(t, &x, &v));
                demo.f_e.push(force(t));
                demo.x_r.push(DVector::zeros(dim));
                for j in 0..substeps {
                    let t0 = t + j as f64 * h;
                    let a1 = accel(t0, &x, &v);
                    let (x2, v2) = (&x + &v * (h / 2.0), &v + &a1 * (h / 2.0));
                    let a2 = accel(t0 + h / 2.0, &x2, &v2);
                    let (x3, v3) = (&x + &v2 * (h / 2.0), &v + &a2 * (h / 2.0));
                    let a3 = accel(t0 + h / 2.0, &x3, &v3);
                    let (x4, v4) = (&x + &v3 * h, &v + &a3 * h);
                    let a4 = accel(t0 + h, &x4, &v4);
                    x += (&v + &v2 * 2.0 + &v3 * 2.0 + &v4) * (h / 6.0);
                    v += (a1 + a2 * 2.0 + a3 * 2.0 + a4) * (h / 6.0);
                }
            }
            if g % 2 == 0 {
                train.push(demo);
                train_factors.push(factor.clone());
            } else {
                test.push(demo);
                test_factors.push(factor.clone());
            }
        }
        Ok(SyntheticSet {
            config: config.clone(),
            train,
            test,
            stiffness,
            damping,
            train_factors,
            test_factors,
        })
    }

    /// True control force `f_c = K_t (x_r - x) - D xd` of sample `k` of `demo`.
    pub fn true_control_force(&self, demo: &Demonstration, k: usize) -> DVector<f64> {
        &self.stiffness[k] * demo.displacement(k) - &self.damping * &demo.xd[k]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::impedance::demo::validate;

    #[test]
    fn samples_satisfy_the_interaction_model_and_the_ellipse_rotates() {
        for dim in [2, 3] {
            let set = SyntheticSet::generate(&SyntheticConfig {
                dim,
                ..Default::default()
            })
            .unwrap();
            assert_eq!((set.train.len(), set.test.len()), (5, 5));
            assert_eq!(validate(&set.train, 3), Ok(dim));
            for demo in set.train.iter().chain(&set.test) {
                for k in 0..demo.len() {
                    // eq. (1): xdd = f_e + f_c with the true f_c.
                    let residual = demo.control_force(k) - set.true_control_force(demo, k);
                    assert!(residual.amax() < 1e-12);
                }
                // The integrator: finite differences of x match xd (RK4 substeps).
                for k in 1..demo.len() - 1 {
                    let fd = (&demo.x[k + 1] - &demo.x[k - 1]) / (2.0 * set.config.dt);
                    assert!((fd - &demo.xd[k]).amax() < 2e-3 * (1.0 + demo.xd[k].amax()));
                }
                let reach = demo.x.iter().map(|x| x.amax()).fold(0.0, f64::max);
                assert!(reach > 0.05, "the forces move the mass ({reach})");
            }
            // Horizontal major axis at the start, vertical at the end; always SPD.
            let first = &set.stiffness[0];
            let last = set.stiffness.last().unwrap();
            let vertical = if dim == 2 { 1 } else { 2 };
            assert!((first[(0, 0)] - set.config.k_major).abs() < 1e-12);
            assert!((last[(vertical, vertical)] - set.config.k_major).abs() < 1e-9);
            let mid = &set.stiffness[set.stiffness.len() / 2];
            assert!(mid[(0, vertical)].abs() > 1.0, "full matrix mid-way");
            for k in &set.stiffness {
                let eig = k.clone().symmetric_eigen().eigenvalues;
                assert!(
                    eig.min() > set.config.k_minor - 1e-9 && eig.max() < set.config.k_major + 1e-9
                );
            }
        }
    }

    #[test]
    fn seeded_and_displacements_not_collinear() {
        let a = SyntheticSet::generate(&SyntheticConfig::default()).unwrap();
        let b = SyntheticSet::generate(&SyntheticConfig::default()).unwrap();
        assert_eq!(a, b);
        let c = SyntheticSet::generate(&SyntheticConfig {
            seed: 1,
            ..Default::default()
        })
        .unwrap();
        assert_ne!(a.train_factors, c.train_factors);
        // Past the start, the training displacements span the plane at every step (the
        // labels are identifiable): the smaller singular value is never tiny (measured:
        // worst 1.1e-3, median 0.059 of the larger one at seed 0).
        let mut ratios = Vec::new();
        for k in 10..a.config.steps {
            let d: Vec<_> = a.train.iter().map(|demo| demo.displacement(k)).collect();
            let sv = DMatrix::from_columns(&d).singular_values();
            ratios.push(sv.min() / sv.max());
        }
        let worst = ratios.iter().copied().fold(f64::INFINITY, f64::min);
        ratios.sort_by(f64::total_cmp);
        assert!(
            worst > 5e-4 && ratios[ratios.len() / 2] > 0.03,
            "worst {worst}, median {}",
            ratios[ratios.len() / 2]
        );
    }

    #[test]
    fn bad_config_is_an_error() {
        for config in [
            SyntheticConfig {
                dim: 4,
                ..Default::default()
            },
            SyntheticConfig {
                steps: 1,
                ..Default::default()
            },
            SyntheticConfig {
                dt: f64::NAN,
                ..Default::default()
            },
            SyntheticConfig {
                k_minor: 0.0,
                ..Default::default()
            },
        ] {
            assert!(matches!(
                SyntheticSet::generate(&config),
                Err(SyntheticError::BadConfig { .. })
            ));
        }
    }
}
