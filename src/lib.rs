//! impedance-lfd: the Bevy teleoperation simulator on top of the core library.
//!
//! `core_lib` (the `impedance-lfd-core` crate, `src/core`) holds the math and learning
//! code and never names Bevy; `app` holds the Bevy plugins.

pub mod app;

pub use impedance_lfd_core as core_lib;

use std::path::PathBuf;

/// The directory of shipped assets (`assets/`): `IMPEDANCE_LFD_ASSETS` if set, otherwise
/// the one in the source tree this binary was built from.
pub fn assets_dir() -> PathBuf {
    std::env::var_os("IMPEDANCE_LFD_ASSETS")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/assets")))
}

/// The directory of the shipped LASA `.mat` files.
pub fn lasa_dir() -> PathBuf {
    assets_dir().join("lasa")
}
