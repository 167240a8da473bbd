//! impedance-lfd: the Bevy teleoperation simulator on top of the core library.
//!
//! `impedance_lfd_core` (the `impedance-lfd-core` crate, `src/core`) holds the math and
//! learning code and never names Bevy; `app` holds the Bevy plugins. Everything outside
//! `src/core` names the core by that one crate path.

pub mod app;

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
