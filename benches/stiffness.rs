//! Benchmark harness: stiffness figures of merit.

fn main() {}
