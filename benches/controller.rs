//! Benchmark harness: controller figures of merit.

fn main() {}
