//! Benchmark harness: motion figures of merit.

fn main() {}
