//! The co-manipulation figure, in the spirit of the paper's Fig. 11: for each controller
//! mode of one scripted run, the end effector's progress along the task, the partner's
//! force `|f_e|` and the commanded stiffness's largest eigenvalue, against time.

use std::error::Error;
use std::path::Path;

use nalgebra::Vector3;
use plotters::coord::Shift;
use plotters::prelude::*;

use crate::plot::{PlotError, axes, legend, render_png};
use crate::recording::{Recording, RecordingSample};

/// One colour per run, in the order given.
const RUN_COLOURS: [RGBColor; 4] = [
    RGBColor(120, 120, 120),
    RGBColor(40, 90, 220),
    RGBColor(220, 30, 40),
    RGBColor(40, 160, 70),
];

/// What one panel plots of a sample.
type SampleValue<'a> = &'a dyn Fn(&RecordingSample) -> f64;

/// Writes the figure of `runs` (a label and its recording each) to `path`. Progress is
/// the position along the straight line from the first recording's scene start to its
/// goal, m.
pub fn write_comanipulation_figure(
    runs: &[(String, &Recording)],
    path: &Path,
) -> Result<(), PlotError> {
    render_png(path, 1200, 1000, |root| draw(root, runs))
}

/// The series `(t, value)` of one recording.
fn series(recording: &Recording, value: impl Fn(&RecordingSample) -> f64) -> Vec<(f64, f64)> {
    recording
        .samples
        .iter()
        .map(|s| (s.t_s, value(s)))
        .collect()
}

fn draw(
    root: &DrawingArea<BitMapBackend<'_>, Shift>,
    runs: &[(String, &Recording)],
) -> Result<(), Box<dyn Error>> {
    let Some((_, first)) = runs.first() else {
        return Ok(());
    };
    let scene = &first.sidecar.scene;
    let start = Vector3::from(scene.start_m);
    let along = (Vector3::from(scene.goal_m) - start)
        .try_normalize(1e-9)
        .unwrap_or_else(Vector3::y);
    let progress = |s: &RecordingSample| (Vector3::from(s.x) - start).dot(&along);
    let force = |s: &RecordingSample| Vector3::from(s.f_e).norm();
    let stiffness = |s: &RecordingSample| s.k[0];
    let panels: [(&str, &str, SampleValue<'_>); 3] = [
        ("progress along the task", "m", &progress),
        ("partner's force |f_e|", "N", &force),
        ("largest stiffness eigenvalue", "N/m", &stiffness),
    ];
    let areas = root.split_evenly((3, 1));
    let t_end = runs
        .iter()
        .filter_map(|(_, r)| r.samples.last().map(|s| s.t_s))
        .fold(0.0, f64::max)
        .max(1e-3);
    for (area, (title, unit, value)) in areas.iter().zip(panels) {
        let all: Vec<Vec<(f64, f64)>> = runs.iter().map(|(_, r)| series(r, value)).collect();
        let (lo, hi) = all
            .iter()
            .flatten()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
                (lo.min(p.1), hi.max(p.1))
            });
        let (lo, hi) = if lo.is_finite() { (lo, hi) } else { (0.0, 1.0) };
        let pad = 0.05 * (hi - lo).max(1e-6);
        let mut chart = axes(
            area,
            title,
            (0.0, t_end),
            (lo - pad, hi + pad),
            ("t (s)", unit),
        )?;
        for (i, ((label, _), points)) in runs.iter().zip(all).enumerate() {
            let colour = RUN_COLOURS[i % RUN_COLOURS.len()];
            chart
                .draw_series(LineSeries::new(points, colour.stroke_width(2)))?
                .label(label.as_str())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2))
                });
        }
        legend(&mut chart, SeriesLabelPosition::UpperRight)?;
    }
    Ok(())
}
