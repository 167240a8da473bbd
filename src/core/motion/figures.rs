//! Motion figures in the spirit of the paper's Fig. 6-8, and Table 1 (`c_p` of KMP, this
//! method and the demonstrations).
//!
//! Every figure is drawn from a [`LatentMotion`] and a [`LasaShape`], so the same code works
//! for a trained model and for the analytic maps of [`super::analytic`]. Entry point:
//! [`write_motion_figures`]. Colours follow Fig. 8: demonstrations as white (or grey) dashed
//! lines, generated motions red, Lyapunov contours `V(y) = 1/2 |y|^2` yellow over a heat map
//! of `V(G(x))`, safety boundaries black.

use std::error::Error;
use std::path::{Path, PathBuf};

use plotters::coord::Shift;
use plotters::prelude::*;

use super::LatentMotion;
use super::kmp::KmpError;
use super::modulation::{
    self, DataRegion, ModulatedMotion, ModulationError, ModulationOptions, ModulationRequest,
    Obstacle, RegionPolicy, RolloutOptions, Trajectory,
};
use crate::lasa::LasaShape;
use crate::plot::{Chart, DrawResult, PlotError, axes, render_png};

/// An error while making the motion figures.
#[derive(Debug, thiserror::Error)]
pub enum FigureError {
    #[error(transparent)]
    Plot(#[from] PlotError),
    #[error("figure: {0}")]
    Modulation(#[from] ModulationError),
    #[error("figure: {0}")]
    Kmp(#[from] KmpError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("shape '{name}': {reason}")]
    Shape { name: String, reason: String },
}

const DEMO_GREY: RGBColor = RGBColor(120, 120, 120);
const REPRO_RED: RGBColor = RGBColor(220, 30, 40);
const CONTOUR_YELLOW: RGBColor = RGBColor(255, 215, 0);
const WRAP_BLUE: RGBColor = RGBColor(30, 90, 220);

/// `c_p = 1/K sum_{k=1}^{K-1} |x_{k+1} - x_k|^2` (Table 1), data units squared, `K` the
/// number of samples.
pub fn smoothness_cp(points: &[Vec<f64>]) -> f64 {
    if points.is_empty() {
        return 0.0;
    }
    let sum: f64 = points
        .windows(2)
        .map(|w| {
            w[0].iter()
                .zip(&w[1])
                .map(|(a, b)| (b - a) * (b - a))
                .sum::<f64>()
        })
        .sum();
    sum / points.len() as f64
}

// ---------------------------------------------------------------------------------------
// Geometry helpers.

#[derive(Debug, Clone, Copy)]
struct Bounds {
    x0: f64,
    x1: f64,
    y0: f64,
    y1: f64,
}

impl Bounds {
    fn empty() -> Self {
        Self {
            x0: f64::INFINITY,
            x1: f64::NEG_INFINITY,
            y0: f64::INFINITY,
            y1: f64::NEG_INFINITY,
        }
    }
    fn add(&mut self, p: [f64; 2]) {
        if p[0].is_finite() && p[1].is_finite() {
            self.x0 = self.x0.min(p[0]);
            self.x1 = self.x1.max(p[0]);
            self.y0 = self.y0.min(p[1]);
            self.y1 = self.y1.max(p[1]);
        }
    }
    fn grow(self, frac: f64) -> Self {
        let m = frac * (self.x1 - self.x0).max(self.y1 - self.y0).max(1e-9);
        Self {
            x0: self.x0 - m,
            x1: self.x1 + m,
            y0: self.y0 - m,
            y1: self.y1 + m,
        }
    }
    /// Widened so one data unit has the same length on both axes in a `w x h` plot area.
    fn equal_aspect(self, w: f64, h: f64) -> Self {
        let (cx, cy) = (0.5 * (self.x0 + self.x1), 0.5 * (self.y0 + self.y1));
        let scale = ((self.x1 - self.x0) / w)
            .max((self.y1 - self.y0) / h)
            .max(1e-12);
        Self {
            x0: cx - 0.5 * scale * w,
            x1: cx + 0.5 * scale * w,
            y0: cy - 0.5 * scale * h,
            y1: cy + 0.5 * scale * h,
        }
    }
}

fn pt(p: &[f64]) -> (f64, f64) {
    (p[0], p[1])
}

fn latent2(model: &dyn LatentMotion, x: [f64; 2]) -> [f64; 2] {
    let mut y = [0.0; 2];
    model.to_latent(&x, &mut y);
    y
}

fn circle(center: &[f64], r: f64) -> Vec<[f64; 2]> {
    (0..=120)
        .map(|i| {
            let a = std::f64::consts::TAU * i as f64 / 120.0;
            [center[0] + r * a.cos(), center[1] + r * a.sin()]
        })
        .collect()
}

/// A viridis-like colour for `v` in [0, 1].
fn heat(v: f64) -> RGBColor {
    const STOPS: [(f64, f64, f64); 5] = [
        (68.0, 1.0, 84.0),
        (59.0, 82.0, 139.0),
        (33.0, 145.0, 140.0),
        (94.0, 201.0, 98.0),
        (253.0, 231.0, 37.0),
    ];
    let v = v.clamp(0.0, 1.0) * (STOPS.len() - 1) as f64;
    let i = (v.floor() as usize).min(STOPS.len() - 2);
    let f = v - i as f64;
    let (a, b) = (STOPS[i], STOPS[i + 1]);
    RGBColor(
        (a.0 + f * (b.0 - a.0)) as u8,
        (a.1 + f * (b.1 - a.1)) as u8,
        (a.2 + f * (b.2 - a.2)) as u8,
    )
}

/// Marching squares: segments of the level set `f = level` of a grid sampled at
/// `xs[i], ys[j]` (`values[j][i]`).
fn contour_segments(
    xs: &[f64],
    ys: &[f64],
    values: &[Vec<f64>],
    level: f64,
) -> Vec<[(f64, f64); 2]> {
    let mut out = Vec::new();
    let lerp = |a: (f64, f64, f64), b: (f64, f64, f64)| -> (f64, f64) {
        let t = if (b.2 - a.2).abs() > 0.0 {
            (level - a.2) / (b.2 - a.2)
        } else {
            0.5
        };
        (a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1))
    };
    for j in 0..ys.len().saturating_sub(1) {
        for i in 0..xs.len().saturating_sub(1) {
            let c = [
                (xs[i], ys[j], values[j][i]),
                (xs[i + 1], ys[j], values[j][i + 1]),
                (xs[i + 1], ys[j + 1], values[j + 1][i + 1]),
                (xs[i], ys[j + 1], values[j + 1][i]),
            ];
            if c.iter().any(|v| !v.2.is_finite()) {
                continue;
            }
            let mut crossings = Vec::with_capacity(4);
            for e in 0..4 {
                let (a, b) = (c[e], c[(e + 1) % 4]);
                if (a.2 < level) != (b.2 < level) {
                    crossings.push(lerp(a, b));
                }
            }
            if crossings.len() == 2 {
                out.push([crossings[0], crossings[1]]);
            } else if crossings.len() == 4 {
                out.push([crossings[0], crossings[1]]);
                out.push([crossings[2], crossings[3]]);
            }
        }
    }
    out
}

// ---------------------------------------------------------------------------------------
// Drawing helpers.

fn chart<'a, 'b>(
    area: &'a DrawingArea<BitMapBackend<'b>, Shift>,
    title: &str,
    b: Bounds,
    latent: bool,
) -> Result<Chart<'a, 'b>, Box<dyn Error>> {
    let (w, h) = area.dim_in_pixel();
    let b = b.equal_aspect(w as f64 - 80.0, h as f64 - 90.0);
    let labels = if latent {
        ("y1", "y2")
    } else {
        ("x1 (mm)", "x2 (mm)")
    };
    axes(area, title, (b.x0, b.x1), (b.y0, b.y1), labels)
}

fn line(chart: &mut Chart<'_, '_>, pts: &[[f64; 2]], color: RGBColor, width: u32) -> DrawResult {
    chart.draw_series(LineSeries::new(
        pts.iter().map(|p| (p[0], p[1])),
        color.stroke_width(width),
    ))?;
    Ok(())
}

fn dashed(chart: &mut Chart<'_, '_>, pts: &[[f64; 2]], color: RGBColor) -> DrawResult {
    chart.draw_series(DashedLineSeries::new(
        pts.iter().map(|p| (p[0], p[1])),
        6,
        4,
        color.stroke_width(1),
    ))?;
    Ok(())
}

fn dot_at(
    chart: &mut Chart<'_, '_>,
    p: [f64; 2],
    color: RGBColor,
    size: u32,
    filled: bool,
) -> DrawResult {
    let style = if filled {
        color.filled()
    } else {
        color.stroke_width(2)
    };
    chart.draw_series(std::iter::once(Circle::new((p[0], p[1]), size, style)))?;
    Ok(())
}

fn cross_at(chart: &mut Chart<'_, '_>, p: [f64; 2], color: RGBColor) -> DrawResult {
    chart.draw_series(std::iter::once(Cross::new(
        (p[0], p[1]),
        6,
        color.stroke_width(2),
    )))?;
    Ok(())
}

/// The heat map of `V(G(x))` (log-scaled `|G(x)|` over three decades, so the structure near
/// the goal shows next to the strongly stretched start region) and Lyapunov contours in
/// task space.
fn energy_background(
    chart: &mut Chart<'_, '_>,
    model: &dyn LatentMotion,
    levels: &[f64],
) -> DrawResult {
    let (xr, yr) = (chart.x_range(), chart.y_range());
    let n = 110;
    let xs: Vec<f64> = (0..=n)
        .map(|i| xr.start + (xr.end - xr.start) * i as f64 / n as f64)
        .collect();
    let ys: Vec<f64> = (0..=n)
        .map(|j| yr.start + (yr.end - yr.start) * j as f64 / n as f64)
        .collect();
    let radius: Vec<Vec<f64>> = ys
        .iter()
        .map(|&y| {
            xs.iter()
                .map(|&x| {
                    let l = latent2(model, [x, y]);
                    (l[0] * l[0] + l[1] * l[1]).sqrt()
                })
                .collect()
        })
        .collect();
    let max = radius
        .iter()
        .flatten()
        .copied()
        .filter(|v| v.is_finite())
        .fold(0.0, f64::max)
        .max(1e-12);
    let mut cells = Vec::with_capacity(n * n);
    for j in 0..n {
        for i in 0..n {
            let v = ((radius[j][i] / max).max(1e-3)).ln() / 1e-3f64.ln();
            let v = 1.0 - v;
            cells.push(Rectangle::new(
                [(xs[i], ys[j]), (xs[i + 1], ys[j + 1])],
                heat(v).filled(),
            ));
        }
    }
    chart.draw_series(cells)?;
    for &level in levels {
        for seg in contour_segments(&xs, &ys, &radius, level) {
            chart.draw_series(std::iter::once(PathElement::new(
                seg.to_vec(),
                CONTOUR_YELLOW.stroke_width(1),
            )))?;
        }
    }
    Ok(())
}

/// Lyapunov contours `|y| = level` in latent space: circles.
fn latent_contours(chart: &mut Chart<'_, '_>, levels: &[f64]) -> DrawResult {
    for &r in levels {
        line(chart, &circle(&[0.0, 0.0], r), CONTOUR_YELLOW, 1)?;
    }
    Ok(())
}

fn latent_background(chart: &mut Chart<'_, '_>) -> DrawResult {
    let (xr, yr) = (chart.x_range(), chart.y_range());
    let n = 110;
    let max = [xr.start, xr.end]
        .iter()
        .flat_map(|x| [yr.start, yr.end].map(|y| (x * x + y * y).sqrt()))
        .fold(0.0, f64::max);
    let mut cells = Vec::with_capacity(n * n);
    for j in 0..n {
        for i in 0..n {
            let x0 = xr.start + (xr.end - xr.start) * i as f64 / n as f64;
            let x1 = xr.start + (xr.end - xr.start) * (i + 1) as f64 / n as f64;
            let y0 = yr.start + (yr.end - yr.start) * j as f64 / n as f64;
            let y1 = yr.start + (yr.end - yr.start) * (j + 1) as f64 / n as f64;
            let (cx, cy) = (0.5 * (x0 + x1), 0.5 * (y0 + y1));
            // The same log scale as the task-space map.
            let v = 1.0 - (((cx * cx + cy * cy).sqrt() / max).max(1e-3)).ln() / 1e-3f64.ln();
            cells.push(Rectangle::new([(x0, y0), (x1, y1)], heat(v).filled()));
        }
    }
    chart.draw_series(cells)?;
    Ok(())
}

// ---------------------------------------------------------------------------------------
// The data to plot.

struct Scene<'m> {
    model: &'m dyn LatentMotion,
    shape: &'m LasaShape,
    demos: Vec<Vec<[f64; 2]>>,
    starts: Vec<[f64; 2]>,
    region: DataRegion,
    options: ModulationOptions,
    extent: f64,
}

impl<'m> Scene<'m> {
    fn new(model: &'m dyn LatentMotion, shape: &'m LasaShape) -> Result<Self, FigureError> {
        if model.dim() != 2 {
            return Err(FigureError::Shape {
                name: shape.name.clone(),
                reason: format!(
                    "the figures need a 2-D model, this one is {}-D",
                    model.dim()
                ),
            });
        }
        let demos = demo_points(shape);
        let region = DataRegion::from_shape(shape).ok_or_else(|| FigureError::Shape {
            name: shape.name.clone(),
            reason: "it has no demonstration samples".into(),
        })?;
        let starts = demos.iter().map(|d| d[0]).collect();
        let extent = (region.max[0] - region.min[0]).max(region.max[1] - region.min[1]) / 1.2;
        // Sampled like the demos and on until within 0.5 mm of the goal, as `lasa reproduce`.
        let rollout = RolloutOptions::for_shape(shape);
        let options = ModulationOptions {
            rollout,
            region_policy: RegionPolicy::Warn,
            finish: Some(modulation::FinishOptions::for_reproduction(&rollout)),
            ..ModulationOptions::default()
        };
        Ok(Self {
            model,
            shape,
            demos,
            starts,
            region,
            options,
            extent,
        })
    }

    fn modulate(
        &self,
        start: [f64; 2],
        vias: &[Vec<f64>],
        obstacles: &[Obstacle],
    ) -> Result<ModulatedMotion, FigureError> {
        Ok(modulation::modulate(
            self.model,
            &ModulationRequest {
                start: &start,
                via_points: vias,
                obstacles,
                region: Some(&self.region),
                options: self.options,
            },
        )?)
    }

    fn task_bounds(&self, extra: &[&Trajectory]) -> Bounds {
        let mut b = Bounds::empty();
        for d in &self.demos {
            for p in d {
                b.add(*p);
            }
        }
        for t in extra {
            for p in t.points_2d() {
                b.add(p);
            }
        }
        b.add([0.0, 0.0]);
        b.grow(0.06)
    }

    fn latent_bounds(&self, extra: &[&Trajectory]) -> Bounds {
        let mut b = Bounds::empty();
        for d in &self.demos {
            for p in d {
                b.add(latent2(self.model, *p));
            }
        }
        for t in extra {
            for p in t.latent_2d() {
                b.add(p);
            }
        }
        b.add([0.0, 0.0]);
        b.grow(0.06)
    }

    /// Contour radii `|y|`: geometrically spaced (factor 0.55) down from the largest start's.
    fn levels(&self) -> Vec<f64> {
        let rmax = self
            .starts
            .iter()
            .map(|s| {
                let y = latent2(self.model, *s);
                (y[0] * y[0] + y[1] * y[1]).sqrt()
            })
            .fold(0.0, f64::max);
        (0..10).map(|i| rmax * 0.55f64.powi(i)).collect()
    }

    /// A point on demo 0 at `frac` of its arc length, moved sideways by `offset` times the
    /// shape's extent.
    fn point_near_demo(&self, frac: f64, offset: f64) -> Vec<f64> {
        let d = &self.demos[0];
        let k = arc_index(d, frac);
        let a = d[k.saturating_sub(3)];
        let b = d[(k + 3).min(d.len() - 1)];
        let (tx, ty) = (b[0] - a[0], b[1] - a[1]);
        let n = (tx * tx + ty * ty).sqrt().max(1e-12);
        vec![
            d[k][0] - ty / n * offset * self.extent,
            d[k][1] + tx / n * offset * self.extent,
        ]
    }

    fn draw_demos(&self, chart: &mut Chart<'_, '_>, color: RGBColor) -> DrawResult {
        for d in &self.demos {
            dashed(chart, d, color)?;
        }
        Ok(())
    }

    fn draw_latent_demos(&self, chart: &mut Chart<'_, '_>, color: RGBColor) -> DrawResult {
        for d in &self.demos {
            let l: Vec<[f64; 2]> = d.iter().map(|p| latent2(self.model, *p)).collect();
            dashed(chart, &l, color)?;
        }
        Ok(())
    }
}

fn arc_index(d: &[[f64; 2]], frac: f64) -> usize {
    let lens: Vec<f64> = d
        .windows(2)
        .scan(0.0, |acc, w| {
            *acc += ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2)).sqrt();
            Some(*acc)
        })
        .collect();
    let total = lens.last().copied().unwrap_or(0.0);
    lens.iter()
        .position(|&l| l >= frac * total)
        .map(|i| i + 1)
        .unwrap_or(0)
        .min(d.len() - 1)
}

// ---------------------------------------------------------------------------------------
// Figures.

/// What [`write_motion_figures`] wrote.
#[derive(Debug, Clone)]
pub struct FigureSet {
    pub files: Vec<PathBuf>,
    pub table1: Option<Table1>,
}

/// Writes the motion figures of `shape` into `out_dir` (created if needed):
/// `<shape>_reproduction.png`, `<shape>_latent.png`, `<shape>_via.png`,
/// `<shape>_obstacles.png`, `<shape>_streamlines.png`. Table 1 is separate
/// ([`table1`], [`Table1::to_markdown`]) because it needs the KMP baseline.
pub fn write_motion_figures(
    model: &dyn LatentMotion,
    shape: &LasaShape,
    out_dir: &Path,
) -> Result<FigureSet, FigureError> {
    create_out_dir(out_dir)?;
    let scene = Scene::new(model, shape)?;
    let name = &shape.name;
    let mut files = Vec::new();
    let path = out_dir.join(format!("{name}_reproduction.png"));
    reproduction_figure(&scene, &path)?;
    files.push(path);
    let path = out_dir.join(format!("{name}_latent.png"));
    latent_figure(&scene, &path)?;
    files.push(path);
    let path = out_dir.join(format!("{name}_via.png"));
    via_figure(&scene, &path)?;
    files.push(path);
    let path = out_dir.join(format!("{name}_obstacles.png"));
    obstacle_figure(&scene, &path)?;
    files.push(path);
    let path = out_dir.join(format!("{name}_streamlines.png"));
    streamline_figure(&scene, &path)?;
    files.push(path);
    Ok(FigureSet {
        files,
        table1: None,
    })
}

/// Creates the figures' directory (and its parents) if needed.
fn create_out_dir(out_dir: &Path) -> Result<(), FigureError> {
    std::fs::create_dir_all(out_dir).map_err(|source| FigureError::Io {
        path: out_dir.to_owned(),
        source,
    })
}

/// The shape's non-empty demonstrations as 2-D points, mm.
fn demo_points(shape: &LasaShape) -> Vec<Vec<[f64; 2]>> {
    shape
        .demos
        .iter()
        .map(|d| d.pos.iter().map(|p| [p.x, p.y]).collect())
        .filter(|d: &Vec<[f64; 2]>| !d.is_empty())
        .collect()
}

fn reproductions(scene: &Scene<'_>) -> Result<Vec<Trajectory>, FigureError> {
    scene
        .starts
        .iter()
        .map(|s| Ok(scene.modulate(*s, &[], &[])?.trajectory))
        .collect()
}

/// Demonstrations and reproductions from their starts (Fig. 6a / 8 top row).
fn reproduction_figure(scene: &Scene<'_>, path: &Path) -> Result<(), FigureError> {
    let repro: Vec<Vec<[f64; 2]>> = reproductions(scene)?
        .iter()
        .map(Trajectory::points_2d)
        .collect();
    draw_reproductions(path, &scene.shape.name, &scene.demos, &repro)
}

/// The reproduction figure: demonstrations dashed, reproductions red, the demonstrations'
/// starts and the goal (the origin).
fn draw_reproductions(
    path: &Path,
    name: &str,
    demos: &[Vec<[f64; 2]>],
    reproductions: &[Vec<[f64; 2]>],
) -> Result<(), FigureError> {
    let mut bounds = Bounds::empty();
    for p in demos.iter().chain(reproductions).flatten() {
        bounds.add(*p);
    }
    bounds.add([0.0, 0.0]);
    let bounds = bounds.grow(0.06);
    render_png(path, 760, 680, |root| {
        let mut c = chart(
            root,
            &format!("{name}: demonstrations (dashed) and reproductions"),
            bounds,
            false,
        )?;
        for d in demos {
            dashed(&mut c, d, DEMO_GREY)?;
        }
        for r in reproductions {
            line(&mut c, r, REPRO_RED, 2)?;
        }
        for d in demos.iter().filter_map(|d| d.first()) {
            dot_at(&mut c, *d, BLACK, 4, true)?;
        }
        cross_at(&mut c, [0.0, 0.0], BLACK)?;
        Ok(())
    })?;
    Ok(())
}

/// The reproduction figure of a method that is no [`LatentMotion`] (the public SDS-EF
/// rebuilt, [`super::reference_ef`]): `reproductions` from the demonstrations' starts,
/// drawn like [`write_motion_figures`]'s, into `<shape>_reproduction.png` in `out_dir`.
pub fn write_reproduction_figure(
    shape: &LasaShape,
    reproductions: &[Vec<[f64; 2]>],
    out_dir: &Path,
) -> Result<PathBuf, FigureError> {
    create_out_dir(out_dir)?;
    let path = out_dir.join(format!("{}_reproduction.png", shape.name));
    draw_reproductions(&path, &shape.name, &demo_points(shape), reproductions)?;
    Ok(path)
}

/// Task space with the Lyapunov heat map and contours, and latent space (Fig. 8, rows 1-2).
fn latent_figure(scene: &Scene<'_>, path: &Path) -> Result<(), FigureError> {
    let repro = reproductions(scene)?;
    let refs: Vec<&Trajectory> = repro.iter().collect();
    let tb = scene.task_bounds(&refs);
    let lb = scene.latent_bounds(&refs);
    let levels = scene.levels();
    render_png(path, 1300, 620, |root| {
        let panels = root.split_evenly((1, 2));
        let mut c = chart(
            &panels[0],
            "task space: V(G(x)) and its contours",
            tb,
            false,
        )?;
        energy_background(&mut c, scene.model, &levels)?;
        scene.draw_demos(&mut c, WHITE)?;
        for t in &repro {
            line(&mut c, &t.points_2d(), REPRO_RED, 2)?;
        }
        let mut c = chart(&panels[1], "latent space y = G(x): V = |y|^2 / 2", lb, true)?;
        latent_background(&mut c)?;
        latent_contours(&mut c, &levels)?;
        scene.draw_latent_demos(&mut c, WHITE)?;
        for t in &repro {
            line(&mut c, &t.latent_2d(), REPRO_RED, 2)?;
        }
        Ok(())
    })?;
    Ok(())
}

fn draw_via_panel(
    scene: &Scene<'_>,
    panel: &DrawingArea<BitMapBackend<'_>, Shift>,
    title: &str,
    motions: &[ModulatedMotion],
    vias: &[Vec<f64>],
    latent: bool,
) -> DrawResult {
    let refs: Vec<&Trajectory> = motions.iter().map(|m| &m.trajectory).collect();
    let levels = scene.levels();
    if latent {
        let mut c = chart(panel, title, scene.latent_bounds(&refs), true)?;
        latent_background(&mut c)?;
        latent_contours(&mut c, &levels)?;
        scene.draw_latent_demos(&mut c, WHITE)?;
        for m in motions {
            line(&mut c, &m.trajectory.latent_2d(), REPRO_RED, 2)?;
        }
        for (i, v) in vias.iter().enumerate() {
            let y = latent2(scene.model, [v[0], v[1]]);
            let reachable = motions.iter().all(|m| m.via[i].reachable);
            dot_at(
                &mut c,
                y,
                if reachable { REPRO_RED } else { BLACK },
                6,
                reachable,
            )?;
        }
    } else {
        let mut c = chart(panel, title, scene.task_bounds(&refs), false)?;
        energy_background(&mut c, scene.model, &levels)?;
        scene.draw_demos(&mut c, WHITE)?;
        for m in motions {
            line(&mut c, &m.trajectory.points_2d(), REPRO_RED, 2)?;
        }
        for (i, v) in vias.iter().enumerate() {
            let reachable = motions.iter().all(|m| m.via[i].reachable);
            dot_at(
                &mut c,
                [v[0], v[1]],
                if reachable { REPRO_RED } else { BLACK },
                6,
                reachable,
            )?;
        }
    }
    Ok(())
}

/// The via points of the via figure: one near demo 0 at 35 % of its length, and a pair at
/// 25 % and 60 %, moved sideways so the motion has to bend.
fn figure_vias(scene: &Scene<'_>) -> (Vec<Vec<f64>>, Vec<Vec<f64>>) {
    let one = vec![scene.point_near_demo(0.35, 0.08)];
    let two = vec![
        scene.point_near_demo(0.25, -0.07),
        scene.point_near_demo(0.6, 0.07),
    ];
    (one, two)
}

/// Via points (Fig. 6-7): one and two via points, task and latent space. A via point that is
/// unreachable from some start (energy above the start's) is drawn hollow and black.
fn via_figure(scene: &Scene<'_>, path: &Path) -> Result<(), FigureError> {
    let (one, two) = figure_vias(scene);
    let m1: Vec<ModulatedMotion> = scene
        .starts
        .iter()
        .map(|s| scene.modulate(*s, &one, &[]))
        .collect::<Result<_, _>>()?;
    let m2: Vec<ModulatedMotion> = scene
        .starts
        .iter()
        .map(|s| scene.modulate(*s, &two, &[]))
        .collect::<Result<_, _>>()?;
    let worst = |ms: &[ModulatedMotion]| {
        ms.iter()
            .flat_map(|m| {
                m.via
                    .iter()
                    .filter(|v| v.reachable)
                    .map(|v| v.pass_distance)
            })
            .fold(0.0, f64::max)
    };
    let (w1, w2) = (worst(&m1), worst(&m2));
    render_png(path, 1300, 1200, |root| {
        let panels = root.split_evenly((2, 2));
        draw_via_panel(
            scene,
            &panels[0],
            &format!("one via point (passed within {w1:.1e} mm)"),
            &m1,
            &one,
            false,
        )?;
        draw_via_panel(
            scene,
            &panels[1],
            "one via point, latent space",
            &m1,
            &one,
            true,
        )?;
        draw_via_panel(
            scene,
            &panels[2],
            &format!("two via points (passed within {w2:.1e} mm)"),
            &m2,
            &two,
            false,
        )?;
        draw_via_panel(
            scene,
            &panels[3],
            "two via points, latent space",
            &m2,
            &two,
            true,
        )?;
        Ok(())
    })?;
    Ok(())
}

/// Obstacles placed on the reproduction from demo 0's start, at fractions of its arc length.
fn figure_obstacles(scene: &Scene<'_>) -> Result<(Vec<Obstacle>, Vec<Obstacle>), FigureError> {
    let nominal = scene
        .modulate(scene.starts[0], &[], &[])?
        .trajectory
        .points_2d();
    let r = 0.06 * scene.extent;
    let at = |frac: f64, r: f64| Obstacle {
        center: nominal[arc_index(&nominal, frac)].to_vec(),
        radius: r,
    };
    Ok((vec![at(0.45, r)], vec![at(0.3, r), at(0.7, 0.8 * r)]))
}

fn draw_obstacle_panel(
    scene: &Scene<'_>,
    panel: &DrawingArea<BitMapBackend<'_>, Shift>,
    title: &str,
    motions: &[ModulatedMotion],
    obstacles: &[Obstacle],
    latent: bool,
) -> DrawResult {
    let refs: Vec<&Trajectory> = motions.iter().map(|m| &m.trajectory).collect();
    let levels = scene.levels();
    if latent {
        let mut c = chart(panel, title, scene.latent_bounds(&refs), true)?;
        latent_background(&mut c)?;
        latent_contours(&mut c, &levels)?;
        scene.draw_latent_demos(&mut c, WHITE)?;
        for o in obstacles {
            let img: Vec<[f64; 2]> = circle(&o.center, o.radius)
                .into_iter()
                .map(|p| latent2(scene.model, p))
                .collect();
            line(&mut c, &img, BLACK, 2)?;
        }
        for m in motions {
            line(&mut c, &m.trajectory.latent_2d(), REPRO_RED, 2)?;
        }
    } else {
        let mut c = chart(panel, title, scene.task_bounds(&refs), false)?;
        energy_background(&mut c, scene.model, &levels)?;
        scene.draw_demos(&mut c, WHITE)?;
        for o in obstacles {
            line(&mut c, &circle(&o.center, o.radius), BLACK, 2)?;
        }
        for m in motions {
            line(&mut c, &m.trajectory.points_2d(), REPRO_RED, 2)?;
            for o in &m.obstacles {
                for p in &o.wrap_points {
                    dot_at(&mut c, [p[0], p[1]], WRAP_BLUE, 2, true)?;
                }
            }
        }
    }
    Ok(())
}

/// One and two obstacles with their safety circles, task and latent space (Fig. 8).
fn obstacle_figure(scene: &Scene<'_>, path: &Path) -> Result<(), FigureError> {
    let (one, two) = figure_obstacles(scene)?;
    let run = |obs: &[Obstacle]| -> Result<Vec<ModulatedMotion>, FigureError> {
        let mut out = Vec::new();
        for s in &scene.starts {
            match scene.modulate(*s, &[], obs) {
                Ok(m) => out.push(m),
                // A demo start inside a safety circle is left out of the figure.
                Err(FigureError::Modulation(ModulationError::InsideObstacle { .. })) => {}
                Err(e) => return Err(e),
            }
        }
        Ok(out)
    };
    let (m1, m2) = (run(&one)?, run(&two)?);
    let clearance = |ms: &[ModulatedMotion]| {
        ms.iter()
            .filter_map(|m| m.min_clearance)
            .fold(f64::INFINITY, f64::min)
    };
    let (c1, c2) = (clearance(&m1), clearance(&m2));
    render_png(path, 1300, 1200, |root| {
        let panels = root.split_evenly((2, 2));
        draw_obstacle_panel(
            scene,
            &panels[0],
            &format!("one obstacle (min clearance {c1:.2} mm)"),
            &m1,
            &one,
            false,
        )?;
        draw_obstacle_panel(
            scene,
            &panels[1],
            "one obstacle, latent space",
            &m1,
            &one,
            true,
        )?;
        draw_obstacle_panel(
            scene,
            &panels[2],
            &format!("two obstacles (min clearance {c2:.2} mm)"),
            &m2,
            &two,
            false,
        )?;
        draw_obstacle_panel(
            scene,
            &panels[3],
            "two obstacles, latent space",
            &m2,
            &two,
            true,
        )?;
        Ok(())
    })?;
    Ok(())
}

/// The learned vector field (arrows, `G^{-1}(gamma G(x)) - x` normalised) and streamlines
/// from a grid of starts over the data region.
fn streamline_figure(scene: &Scene<'_>, path: &Path) -> Result<(), FigureError> {
    let region = &scene.region;
    let bounds = Bounds {
        x0: region.min[0],
        x1: region.max[0],
        y0: region.min[1],
        y1: region.max[1],
    };
    let mut streams = Vec::new();
    let n = 7;
    for i in 0..n {
        for j in 0..n {
            let s = [
                region.min[0] + (region.max[0] - region.min[0]) * (i as f64 + 0.5) / n as f64,
                region.min[1] + (region.max[1] - region.min[1]) * (j as f64 + 0.5) / n as f64,
            ];
            streams.push(modulation::rollout(
                scene.model,
                &s,
                &RolloutOptions {
                    samples: 3 * scene.options.rollout.samples,
                    ..scene.options.rollout
                },
            )?);
        }
    }
    let model = scene.model;
    render_png(path, 900, 800, |root| {
        let mut c = chart(
            root,
            &format!("{}: learned vector field and streamlines", scene.shape.name),
            bounds,
            false,
        )?;
        let (xr, yr) = (c.x_range(), c.y_range());
        let cells = 24;
        let step = ((xr.end - xr.start) / cells as f64).min((yr.end - yr.start) / cells as f64);
        let dt = 1e-3;
        let mut arrows = Vec::new();
        let mut speeds = Vec::new();
        let mut x = xr.start + 0.5 * step;
        while x < xr.end {
            let mut y = yr.start + 0.5 * step;
            while y < yr.end {
                let l = latent2(model, [x, y]);
                let mut ahead = [0.0; 2];
                let mut l_ahead = [0.0; 2];
                model.latent_at(&l, dt, &mut l_ahead);
                model.from_latent(&l_ahead, &mut ahead);
                let (dx, dy) = (ahead[0] - x, ahead[1] - y);
                let v = (dx * dx + dy * dy).sqrt() / dt;
                if v.is_finite() && v > 0.0 {
                    arrows.push(([x, y], [dx / (v * dt), dy / (v * dt)]));
                    speeds.push(v);
                }
                y += step;
            }
            x += step;
        }
        let vmax = speeds.iter().copied().fold(0.0, f64::max).max(1e-12);
        for t in &streams {
            line(&mut c, &t.points_2d(), RGBColor(150, 150, 150), 1)?;
        }
        scene.draw_demos(&mut c, BLACK)?;
        for ((p, d), v) in arrows.iter().zip(&speeds) {
            let len = 0.75 * step;
            let tip = [p[0] + len * d[0], p[1] + len * d[1]];
            let color = heat((v / vmax).sqrt());
            let back = [
                tip[0] - 0.3 * len * (d[0] - 0.5 * d[1]),
                tip[1] - 0.3 * len * (d[1] + 0.5 * d[0]),
            ];
            let back2 = [
                tip[0] - 0.3 * len * (d[0] + 0.5 * d[1]),
                tip[1] - 0.3 * len * (d[1] - 0.5 * d[0]),
            ];
            c.draw_series(std::iter::once(PathElement::new(
                vec![pt(p), pt(&tip)],
                color.stroke_width(2),
            )))?;
            c.draw_series(std::iter::once(PathElement::new(
                vec![pt(&back), pt(&tip), pt(&back2)],
                color.stroke_width(2),
            )))?;
        }
        cross_at(&mut c, [0.0, 0.0], REPRO_RED)?;
        Ok(())
    })?;
    Ok(())
}

// ---------------------------------------------------------------------------------------
// Table 1.

/// One row of Table 1.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Table1Row {
    pub trajectory: usize,
    pub via_point: Vec<f64>,
    pub kmp_cp: f64,
    pub proposed_cp: f64,
    pub demonstration_cp: f64,
    /// How far each method passes the via point, mm.
    pub kmp_via_mm: f64,
    pub proposed_via_mm: f64,
}

/// Table 1: `c_p` (mm^2, 1000 samples each) of KMP, this method and the demonstrations.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Table1 {
    pub shape: String,
    pub rows: Vec<Table1Row>,
}

impl Table1 {
    fn mean(&self, f: impl Fn(&Table1Row) -> f64) -> f64 {
        self.rows.iter().map(f).sum::<f64>() / self.rows.len().max(1) as f64
    }

    /// The table as markdown, with the paper's values for reference.
    pub fn to_markdown(&self) -> String {
        let mut s = format!(
            "Table 1: position smoothness c_p = 1/K sum |x_(k+1) - x_k|^2 (mm^2, K = samples) on \
             {} trajectories of {} passing one via point each.\n\n\
             | trajectory | c_p of KMP | c_p of this method | c_p of the demonstration | KMP via miss (mm) | our via miss (mm) |\n\
             |---|---|---|---|---|---|\n",
            self.rows.len(),
            self.shape
        );
        for r in &self.rows {
            s += &format!(
                "| {} | {:.4} | {:.4} | {:.4} | {:.3} | {:.2e} |\n",
                r.trajectory + 1,
                r.kmp_cp,
                r.proposed_cp,
                r.demonstration_cp,
                r.kmp_via_mm,
                r.proposed_via_mm
            );
        }
        s += &format!(
            "| mean | {:.4} | {:.4} | {:.4} | {:.3} | {:.2e} |\n\n\
             Paper (Table 1, mean): KMP 0.0967, proposed 0.3526, demonstrations 0.3857.\n",
            self.mean(|r| r.kmp_cp),
            self.mean(|r| r.proposed_cp),
            self.mean(|r| r.demonstration_cp),
            self.mean(|r| r.kmp_via_mm),
            self.mean(|r| r.proposed_via_mm)
        );
        s
    }
}

/// KMP's time for passing the via point in Table 1 (paper: 0.6 s of 2 s).
pub const TABLE1_KMP_VIA_TIME_S: f64 = 0.6;

/// Table 1 on the first `trajectories` demonstrations of `shape`: per demonstration one via
/// point, the demonstration's sample at 30 % of its duration (KMP's 0.6 s of 2 s) moved
/// sideways by 5 % of the shape's extent; KMP (fitted to all demonstrations, start and via
/// point as via points at 0 s and 0.6 s, 1000 samples over 2 s) against this method's
/// modulation (eq. 11-13, sampled like the demonstration) from the same start. `c_p` of
/// each output and of the demonstration itself.
pub fn table1(
    model: &dyn LatentMotion,
    shape: &LasaShape,
    trajectories: usize,
) -> Result<Table1, FigureError> {
    use super::kmp::{DemoKmp, KmpDemoOptions};
    let mut scene = Scene::new(model, shape)?;
    // c_p over the same number of samples as the demonstration and KMP (no sampling on
    // to the goal: c_p per sample falls with the number of samples).
    scene.options.rollout = RolloutOptions::for_shape(shape);
    scene.options.finish = None;
    let kmp = DemoKmp::fit_lasa(shape, &KmpDemoOptions::default())?;
    let mut rows = Vec::new();
    for (n, demo) in scene.demos.iter().enumerate().take(trajectories) {
        let k = (0.3 * (demo.len() - 1) as f64).round() as usize;
        let a = demo[k.saturating_sub(3)];
        let b = demo[(k + 3).min(demo.len() - 1)];
        let (tx, ty) = (b[0] - a[0], b[1] - a[1]);
        let norm = (tx * tx + ty * ty).sqrt().max(1e-12);
        let offset = 0.05 * scene.extent;
        let via = vec![
            demo[k][0] - ty / norm * offset,
            demo[k][1] + tx / norm * offset,
        ];
        let start = demo[0];
        let adapted =
            kmp.adapted(&[(0.0, start.to_vec()), (TABLE1_KMP_VIA_TIME_S, via.clone())])?;
        let samples = demo.len().max(2);
        let times: Vec<f64> = (0..samples)
            .map(|i| kmp.duration_s * i as f64 / (samples - 1) as f64)
            .collect();
        let mut kmp_out = vec![0.0; 2 * samples];
        kmp.predict_into(&adapted, &times, &mut kmp_out)?;
        let kmp_points: Vec<Vec<f64>> = kmp_out.chunks_exact(2).map(<[f64]>::to_vec).collect();
        let kmp_via_mm = kmp_points
            .iter()
            .map(|p| ((p[0] - via[0]).powi(2) + (p[1] - via[1]).powi(2)).sqrt())
            .fold(f64::INFINITY, f64::min);
        let ours = scene.modulate(start, std::slice::from_ref(&via), &[])?;
        let demo_points: Vec<Vec<f64>> = demo.iter().map(|p| p.to_vec()).collect();
        rows.push(Table1Row {
            trajectory: n,
            via_point: via,
            kmp_cp: smoothness_cp(&kmp_points),
            proposed_cp: smoothness_cp(&ours.trajectory.points()),
            demonstration_cp: smoothness_cp(&demo_points),
            kmp_via_mm,
            proposed_via_mm: ours.via[0].pass_distance,
        });
    }
    Ok(Table1 {
        shape: shape.name.clone(),
        rows,
    })
}
