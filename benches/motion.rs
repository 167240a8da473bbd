//! Benchmark harness: motion figures of merit.
//!
//! `cargo bench --bench motion` prints the training time of one LASA shape at the paper's
//! settings (8 coupling layers x 128 features, default training config), the generation
//! time of a 1000-sample trajectory (median of repeats, fast evaluator and exact flow),
//! and the metrics of that model. Set `MOTION_BENCH_SHAPE` to pick the shape (default Sine).

use std::time::Instant;

use impedance_lfd_core::lasa;
use impedance_lfd_core::motion::LatentMotion;
use impedance_lfd_core::motion::train::{self, Demos, TrainConfig};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let name = std::env::var("MOTION_BENCH_SHAPE").unwrap_or_else(|_| "Sine".into());
    let shape = lasa::load_shape(&name, &impedance_lfd::lasa_dir()).expect("LASA shape");
    let config = TrainConfig::default();

    let started = Instant::now();
    let demos = Demos::from_lasa(&shape, config.stride).expect("demos");
    let (model, report) = train::train(&demos, &config, |_, _| {}).expect("training");
    let train_s = started.elapsed().as_secs_f64();
    println!(
        "train {name}: {train_s:.2} s wall ({} layers x {} features, {} steps x {} samples, final loss {:.3e})",
        config.flow.layers, config.flow.features, report.steps, config.batch, report.final_loss
    );

    let times: Vec<f64> = (0..1000)
        .map(|k| k as f64 * demos.info.duration_s / 999.0)
        .collect();
    let start = [shape.demos[0].pos[0].x, shape.demos[0].pos[0].y];
    let mut out = vec![0.0; 2000];
    let fast: Vec<f64> = (0..200)
        .map(|_| {
            let t = Instant::now();
            model.generate(&start, &times, &mut out);
            t.elapsed().as_secs_f64()
        })
        .collect();
    // The exact flow, without the inference tables or the local correction, for comparison.
    let exact: Vec<f64> = (0..20)
        .map(|_| {
            let t = Instant::now();
            let mut y0 = [start[0] / model.meta.scale, start[1] / model.meta.scale];
            model.flow.forward_point(&mut y0);
            for (k, &tk) in times.iter().enumerate() {
                let decay = (-model.alpha() * tk).exp();
                let mut x = [y0[0] * decay, y0[1] * decay];
                model.flow.inverse_point(&mut x);
                out[2 * k] = x[0] * model.meta.scale;
                out[2 * k + 1] = x[1] * model.meta.scale;
            }
            t.elapsed().as_secs_f64()
        })
        .collect();
    println!(
        "generate 1000 samples: {:.3} ms (inference tables, the local correction's too), {:.3} ms (exact flow, without the correction), median",
        1e3 * median(fast),
        1e3 * median(exact)
    );

    let scores = train::score_lasa(&model, &shape).expect("scores");
    println!(
        "metrics {name}: dtw {:.3} mm, sea {:.1} mm^2, vel rmse {:.2} mm/s, final {:.4} mm, c_p {:.5} mm^2, converged {:.3}",
        scores.dtw_mm,
        scores.sea_mm2,
        scores.vel_rmse_mm_s,
        scores.final_error_mm,
        scores.smoothness_cp,
        scores.converged_fraction
    );
}
