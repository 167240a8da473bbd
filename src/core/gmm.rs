//! Gaussian mixture models fitted by EM, and Gaussian mixture regression (GMR).
