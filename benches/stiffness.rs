//! Benchmark harness: stiffness figures of merit. Trains a 3-D encoder-decoder on the
//! 3-DoF synthetic set and times the allocation-free real-time evaluator per call
//! (`RealtimeStiffness3::control_force`), the path the 1 kHz controller uses; also the
//! 2-D evaluator and the batch (allocating) path for comparison.
//!
//! Run: `cargo bench --bench stiffness`.

use std::alloc::{GlobalAlloc, Layout, System};
use std::hint::black_box;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use impedance_lfd_core::impedance::Demonstration;
use impedance_lfd_core::impedance::network::{TrainOptions, train_encoder_decoder};
use impedance_lfd_core::impedance::realtime::{
    RealtimeStiffness, RealtimeStiffness2, RealtimeStiffness3,
};
use impedance_lfd_core::impedance::synthetic::{SyntheticConfig, SyntheticSet};
use nalgebra::SVector;

/// Counts heap allocations, to show the real-time path makes none.
struct CountingAllocator;

static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

/// Heap allocations made while running `f`.
fn allocations_during(f: impl FnOnce()) -> usize {
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    f();
    ALLOCATIONS.load(Ordering::Relaxed) - before
}

/// Median and minimum of per-call times (µs) over `rounds` rounds of `calls` calls.
fn time_per_call(rounds: usize, calls: usize, mut f: impl FnMut(usize)) -> (f64, f64) {
    let mut samples = Vec::with_capacity(rounds);
    for _ in 0..rounds {
        let start = Instant::now();
        for i in 0..calls {
            f(i);
        }
        samples.push(start.elapsed().as_secs_f64() * 1e6 / calls as f64);
    }
    samples.sort_by(f64::total_cmp);
    (samples[rounds / 2], samples[0])
}

/// Median and minimum microseconds per `control_force` call of a real-time evaluator over
/// the states of `demo`, and the allocations of one pass over them.
fn bench_realtime<const D: usize, const IN: usize, const M: usize>(
    rt: &RealtimeStiffness<D, IN, M>,
    demo: &Demonstration,
) -> (f64, f64, usize) {
    let n = demo.len();
    let v = |a: &nalgebra::DVector<f64>| SVector::<f64, D>::from_column_slice(a.as_slice());
    let states: Vec<[SVector<f64, D>; 4]> = (0..n)
        .map(|k| {
            [
                v(&demo.x[k]),
                v(&demo.xd[k]),
                v(&demo.f_e[k]),
                v(&demo.x_r[k]),
            ]
        })
        .collect();
    let mut call = |i: usize| {
        let s = &states[i % n];
        black_box(rt.control_force(black_box(&s[0]), &s[1], &s[2], &s[3]));
    };
    let allocations = allocations_during(|| (0..n).for_each(&mut call));
    let (median, min) = time_per_call(21, 20_000, call);
    (median, min, allocations)
}

fn main() {
    let mut rows = Vec::new();
    for dim in [3usize, 2] {
        let set = SyntheticSet::generate(&SyntheticConfig {
            dim,
            ..Default::default()
        })
        .expect("synthetic set");
        let start = Instant::now();
        let (net, report) = train_encoder_decoder(
            &set.train,
            &TrainOptions {
                steps: 1500,
                learning_rate: 1e-2,
                zeta: 1.5,
                ..Default::default()
            },
        )
        .expect("training");
        let train_s = start.elapsed().as_secs_f64();
        let demo = &set.test[0];
        let n = demo.len();
        let (median, min, allocations) = if dim == 3 {
            bench_realtime(
                &RealtimeStiffness3::from_net(&net).expect("3-D evaluator"),
                demo,
            )
        } else {
            bench_realtime(
                &RealtimeStiffness2::from_net(&net).expect("2-D evaluator"),
                demo,
            )
        };
        let (batch_median, _) = time_per_call(5, 2_000, |i| {
            black_box(net.control_force(demo, i % n));
        });
        rows.push((
            dim,
            median,
            min,
            allocations as f64 / n as f64,
            batch_median,
            train_s,
            report.final_loss,
        ));
    }
    println!("stiffness inference per call (encoder-decoder, 32 hidden units, f64)");
    println!(
        "{:<5} {:>22} {:>18} {:>18} {:>24} {:>10} {:>16}",
        "dim",
        "realtime median (us)",
        "realtime min (us)",
        "allocs per call",
        "batch path median (us)",
        "train (s)",
        "train NMSE loss"
    );
    for (dim, median, min, allocs, batch, train_s, loss) in rows {
        println!(
            "{dim:<5} {median:>22.3} {min:>18.3} {allocs:>18.1} {batch:>24.3} {train_s:>10.2} {loss:>16.2e}"
        );
    }
    println!("target: <= 5 us per call in 3-D (1 kHz controller)");
}
