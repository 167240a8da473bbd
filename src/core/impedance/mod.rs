//! Variable-impedance learning: stiffness labels, GMR baseline, encoder and encoder-decoder.
//!
//! Section 3.3 and 4.2 of the paper. The interaction model, eq. (2):
//! `xdd = K_p (x_r - x) - K_v xd + f_e`, control force `f_c = K_p (x_r - x) - K_v xd`.
//!
//! - [`demo`]: recorded or synthetic demonstrations (`x, xd, xdd, f_e, x_r`, N-D).
//! - [`synthetic`]: the paper's 2-DoF mass-spring-damper data set, and a 3-DoF variant.
//! - [`labels`]: per-time-step SPD stiffness labels by least squares as an SDP (Clarabel).
//! - [`gmr`]: baseline \[25\] (Abu-Dakka et al. 2018): GMM on (force, stiffness), GMR.
//! - [`network`]: the encoder (labels) and the encoder-decoder (end to end), on nalgebra
//!   with hand-written gradients.
//! - [`candle_model`]: the same network in candle ops, the reference for gradients and
//!   the real-time evaluator.
//! - [`realtime`]: an allocation-free evaluator of a trained encoder-decoder, save/load.
//! - [`benchmark`]: Table 2 (control-force MSE per method) and [`figures`]: Figure 9.

pub mod benchmark;
pub mod candle_model;
pub mod demo;
pub mod figures;
pub mod gmr;
pub mod labels;
pub mod network;
pub mod realtime;
pub mod spd;
pub mod synthetic;

pub use demo::{DemoError, Demonstration};
