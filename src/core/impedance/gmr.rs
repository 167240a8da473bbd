//! Baseline \[25\] (Abu-Dakka et al. 2018): the stiffness labels of [`super::labels`], a
//! GMM fitted by EM on the joint (interaction force, stiffness) data, and GMR predicting
//! the stiffness from the force alone.
//!
//! The stiffness enters the mixture in log-Euclidean coordinates, the Mandel vector of
//! `log K`, so the regressed mean maps back to an SPD matrix through `exp` (a Euclidean
//! stand-in for the Riemannian GMM of \[25\]; like it, the prediction is always SPD).

use nalgebra::{DMatrix, DVector};

use super::demo::{DemoError, Demonstration, validate};
use super::spd::{from_mandel, mandel, spd_log, sym_exp};
use crate::gmm::{Gmm, GmmError, GmmOptions};

/// Errors of the GMR baseline.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum GmrError {
    #[error(transparent)]
    Demo(#[from] DemoError),
    #[error("GMR baseline: {labels} labels for demonstrations of up to {steps} samples")]
    LabelCount { labels: usize, steps: usize },
    #[error("GMR baseline: {0}")]
    Gmm(#[from] GmmError),
}

/// The fitted baseline.
#[derive(Debug, Clone, PartialEq)]
pub struct GmrStiffness {
    pub dim: usize,
    pub gmm: Gmm,
}

/// Options of the baseline.
#[derive(Debug, Clone, PartialEq)]
pub struct GmrOptions {
    pub components: usize,
    pub gmm: GmmOptions,
}

impl Default for GmrOptions {
    fn default() -> Self {
        Self {
            components: 6,
            gmm: GmmOptions {
                regularization: 1e-4,
                ..GmmOptions::default()
            },
        }
    }
}

impl GmrStiffness {
    /// Fits the mixture on `(f_e_t, mandel(log K_t))` over every training sample, with
    /// `labels[t]` the stiffness label of step `t` (shared by all demonstrations).
    pub fn fit(
        demos: &[Demonstration],
        labels: &[DMatrix<f64>],
        options: &GmrOptions,
    ) -> Result<Self, GmrError> {
        let dim = validate(demos, 2)?;
        let steps = demos.iter().map(Demonstration::len).max().unwrap_or(0);
        if labels.len() < steps || labels.iter().any(|k| k.nrows() != dim || k.ncols() != dim) {
            return Err(GmrError::LabelCount {
                labels: labels.len(),
                steps,
            });
        }
        let log_labels: Vec<Vec<f64>> = labels.iter().map(|k| mandel(&spd_log(k))).collect();
        let mut data = Vec::new();
        for demo in demos {
            for (t, f) in demo.f_e.iter().enumerate() {
                data.push(DVector::from_iterator(
                    dim + log_labels[t].len(),
                    f.iter().chain(&log_labels[t]).copied(),
                ));
            }
        }
        let gmm = Gmm::fit(&data, options.components, &options.gmm)?;
        Ok(Self { dim, gmm })
    }

    /// The predicted stiffness for an interaction force.
    pub fn stiffness(&self, f_e: &DVector<f64>) -> Result<DMatrix<f64>, GmrError> {
        let out = self.gmm.regress(f_e.as_slice())?;
        Ok(sym_exp(&from_mandel(out.mean.as_slice(), self.dim)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::impedance::labels::{LabelOptions, fit_labels};
    use crate::impedance::synthetic::{SyntheticConfig, SyntheticSet};

    #[test]
    fn reproduces_labels_on_training_data_and_stays_spd() {
        let set = SyntheticSet::generate(&SyntheticConfig::default()).unwrap();
        let labels = fit_labels(&set.train, &set.damping, &LabelOptions::default()).unwrap();
        let model = GmrStiffness::fit(&set.train, &labels, &GmrOptions::default()).unwrap();
        // Compare with the trivial predictor (mean label): GMR must explain part of the
        // variation on the training data, where forces do carry the phase.
        let mean = labels.iter().fold(DMatrix::zeros(2, 2), |a, k| a + k) / labels.len() as f64;
        let (mut err, mut err_mean) = (0.0, 0.0);
        for demo in &set.train {
            for (t, label) in labels.iter().enumerate().take(demo.len()).skip(10) {
                let k = model.stiffness(&demo.f_e[t]).unwrap();
                assert!(k.clone().symmetric_eigen().eigenvalues.min() > 0.0);
                err += (&k - label).norm_squared();
                err_mean += (&mean - label).norm_squared();
            }
        }
        assert!(err < 0.8 * err_mean, "GMR {err} vs mean {err_mean}");
    }

    #[test]
    fn bad_input_is_an_error() {
        let set = SyntheticSet::generate(&SyntheticConfig::default()).unwrap();
        let labels = fit_labels(&set.train, &set.damping, &LabelOptions::default()).unwrap();
        assert!(matches!(
            GmrStiffness::fit(&set.train, &labels[..10], &GmrOptions::default()),
            Err(GmrError::LabelCount { labels: 10, .. })
        ));
        let model = GmrStiffness::fit(&set.train, &labels, &GmrOptions::default()).unwrap();
        assert!(
            model
                .stiffness(&DVector::from_vec(vec![f64::NAN, 0.0]))
                .is_err()
        );
        let options = GmrOptions {
            components: 0,
            ..Default::default()
        };
        assert!(matches!(
            GmrStiffness::fit(&set.train, &labels, &options),
            Err(GmrError::Gmm(_))
        ));
    }
}
