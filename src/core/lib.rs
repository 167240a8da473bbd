//! impedance-lfd core: data, motion and impedance learning, robot model, metrics and
//! figures. Pure Rust with no Bevy, so it builds and tests on its own
//! (`cargo test -p impedance-lfd-core`).

pub mod fsutil;
pub mod gmm;
pub mod impedance;
pub mod lasa;
pub mod matfile;
pub mod metrics;
pub mod motion;
pub mod plot;
pub mod robot;
