//! Shared helpers for the CLI tests: run the binary, parse JSON output.

use std::process::{Command, Output};

/// The public SDS-EF rebuilt (`--method sdsef-velocity`), tiny and a few epochs.
pub const TINY_REFERENCE: [&str; 8] = [
    "--method",
    "sdsef-velocity",
    "--layers",
    "2",
    "--features",
    "16",
    "--steps",
    "3",
];

/// Runs `impedance-lfd` with `args` and returns its output.
pub fn run(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_impedance-lfd"))
        .args(args)
        .output()
        .expect("the binary runs")
}

/// Runs `impedance-lfd` with `args`, asserts success, and parses stdout as JSON.
pub fn run_json(args: &[&str]) -> serde_json::Value {
    let out = run(args);
    assert!(
        out.status.success(),
        "{args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "{args:?}: stdout is not JSON ({e}): {}",
            String::from_utf8_lossy(&out.stdout)
        )
    })
}

/// Runs `impedance-lfd` with `args`, asserts it fails cleanly (exit 1, no panic), and
/// returns its stderr.
pub fn run_failing(args: &[&str]) -> String {
    let out = run(args);
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(
        out.status.code(),
        Some(1),
        "{args:?} should fail with exit 1: {stderr}"
    );
    assert!(!stderr.contains("panicked"), "{args:?} panicked: {stderr}");
    stderr
}
