//! Field-standard trajectory metrics: SEA, DTW, Fréchet, velocity RMSE, smoothness,
//! convergence and spurious attractors.
//!
//! Trajectories are row-major flat slices `len x dim` in data units (mm for LASA), so the
//! same code scores 2-D LASA reproductions, 3-D robot paths and KMP outputs. Definitions
//! (docs/method.md#metrics notes that papers differ; these are the ones used here):
//!
//! | metric | definition | unit |
//! |---|---|---|
//! | [`dtw_distance`] | DTW with Euclidean point cost, steps (1,0), (0,1), (1,1); the minimal **summed** cost divided by the number of reference samples (a per-sample mean) | mm |
//! | [`dtw_sum`], [`dtw_alignment`] | the minimal summed cost itself, and the number of matched pairs on that path (`sum / pairs`: the mean matched distance) | mm |
//! | [`discrete_frechet`] | the smallest over monotone couplings of the largest coupled distance (Eiter and Mannila 1994) | mm |
//! | [`classify_endings`] | rollout endings: within the tolerance of the goal, else at rest (spurious) or still moving | counts |
//! | [`swept_error_area`] | **sum** over k of the area of the quadrilateral `(a_k, a_{k+1}, b_{k+1}, b_k)` between time-aligned samples, split into two triangles along `a_k b_{k+1}` | mm^2 |
//! | [`rmse`] (velocities) | `sqrt(1/K sum_k |v_k - w_k|^2)` over time-aligned samples, **per sample** | mm/s |
//! | [`final_distance`] | `|x_K - goal|` of the last sample | mm |
//! | [`smoothness_cp`] | `c_p = 1/K sum_{k=1}^{K-1} |x_{k+1} - x_k|^2` (Table 1), `K` samples | mm^2 |
//! | [`converged_fraction`] | share of final points within `tol` of the goal | 1 |
//! | [`peak_step`] | `max_k |x_{k+1} - x_k|`, the largest distance per sample (peak speed times the sample time) | mm |
//! | [`max_turn_deg`] | largest angle between consecutive steps `x_k - x_{k-1}`, `x_{k+1} - x_k`, over steps longer than [`TURN_MIN_STEP`] of the peak step | deg |
//!
//! [`grid_starts`] gives the 16x16 (or any `n^dim`) grid of rollout starts over the
//! bounding box of the data, enlarged on each side by 10 % of its extent.

/// A metric's input error.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum MetricError {
    #[error("dimension must be at least 1")]
    ZeroDim,
    #[error("{what}: length {len} is not a multiple of the dimension {dim}")]
    Ragged {
        what: &'static str,
        len: usize,
        dim: usize,
    },
    #[error("{what}: needs at least {min} samples, got {got}")]
    TooShort {
        what: &'static str,
        min: usize,
        got: usize,
    },
    #[error(
        "{what}: the two trajectories must be time-aligned (same length), got {a} and {b} samples"
    )]
    LengthMismatch {
        what: &'static str,
        a: usize,
        b: usize,
    },
    #[error("{what}: sample {index} is not finite")]
    NotFinite { what: &'static str, index: usize },
}

fn samples(what: &'static str, x: &[f64], dim: usize, min: usize) -> Result<usize, MetricError> {
    if dim == 0 {
        return Err(MetricError::ZeroDim);
    }
    if !x.len().is_multiple_of(dim) {
        return Err(MetricError::Ragged {
            what,
            len: x.len(),
            dim,
        });
    }
    let n = x.len() / dim;
    if n < min {
        return Err(MetricError::TooShort { what, min, got: n });
    }
    if let Some(i) = x.iter().position(|v| !v.is_finite()) {
        return Err(MetricError::NotFinite {
            what,
            index: i / dim,
        });
    }
    Ok(n)
}

fn aligned(
    what: &'static str,
    a: &[f64],
    b: &[f64],
    dim: usize,
    min: usize,
) -> Result<usize, MetricError> {
    let na = samples(what, a, dim, min)?;
    let nb = samples(what, b, dim, min)?;
    if na != nb {
        return Err(MetricError::LengthMismatch { what, a: na, b: nb });
    }
    Ok(na)
}

/// The Euclidean distance of two points of any dimension (also the modulation's).
#[inline]
pub(crate) fn dist(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f64>()
        .sqrt()
}

/// The minimal summed Euclidean cost of a DTW alignment of `a` and `b` (steps (1,0),
/// (0,1), (1,1), both ends matched). `O(len_a len_b)` time, `O(len_b)` memory.
pub fn dtw_sum(a: &[f64], b: &[f64], dim: usize) -> Result<f64, MetricError> {
    Ok(dtw_alignment(a, b, dim)?.sum)
}

/// The optimal DTW alignment's summed cost and its number of matched pairs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DtwAlignment {
    /// Minimal summed Euclidean cost over all warping paths (as [`dtw_sum`]).
    pub sum: f64,
    /// Matched pairs `(i, j)` on that path, between `max(len_a, len_b)` and
    /// `len_a + len_b - 1`; among equal-cost paths the one with the fewest pairs.
    pub pairs: usize,
}

impl DtwAlignment {
    /// The mean cost per matched pair, `sum / pairs`.
    pub fn per_pair(&self) -> f64 {
        self.sum / self.pairs as f64
    }
}

/// [`dtw_sum`] together with the length of its warping path: a lexicographic dynamic
/// programme over (cost, pairs), so the pair count is that of a minimal-cost path (the
/// shortest among ties). `O(len_a len_b)` time, `O(len_b)` memory.
pub fn dtw_alignment(a: &[f64], b: &[f64], dim: usize) -> Result<DtwAlignment, MetricError> {
    let na = samples("dtw reference", a, dim, 1)?;
    let nb = samples("dtw candidate", b, dim, 1)?;
    let unreachable = (f64::INFINITY, 0usize);
    let mut prev = vec![unreachable; nb + 1];
    let mut cur = vec![unreachable; nb + 1];
    prev[0] = (0.0, 0);
    let better = |x: (f64, usize), y: (f64, usize)| {
        if x.0 < y.0 || (x.0 == y.0 && x.1 < y.1) {
            x
        } else {
            y
        }
    };
    for i in 1..=na {
        cur[0] = unreachable;
        let ai = &a[(i - 1) * dim..i * dim];
        for j in 1..=nb {
            let cost = dist(ai, &b[(j - 1) * dim..j * dim]);
            let (c, p) = better(better(prev[j - 1], prev[j]), cur[j - 1]);
            cur[j] = (cost + c, p + 1);
        }
        std::mem::swap(&mut prev, &mut cur);
    }
    let (sum, pairs) = prev[nb];
    Ok(DtwAlignment { sum, pairs })
}

/// The discrete Fréchet distance (Eiter and Mannila 1994): the smallest, over all
/// monotone couplings of the samples of `a` and `b` (steps (1,0), (0,1), (1,1), both
/// ends matched), of the largest distance between coupled samples. `O(len_a len_b)` time,
/// `O(len_b)` memory.
pub fn discrete_frechet(a: &[f64], b: &[f64], dim: usize) -> Result<f64, MetricError> {
    let na = samples("frechet reference", a, dim, 1)?;
    let nb = samples("frechet candidate", b, dim, 1)?;
    let mut prev = vec![f64::INFINITY; nb + 1];
    let mut cur = vec![f64::INFINITY; nb + 1];
    prev[0] = 0.0;
    for i in 1..=na {
        cur[0] = f64::INFINITY;
        let ai = &a[(i - 1) * dim..i * dim];
        for j in 1..=nb {
            let cost = dist(ai, &b[(j - 1) * dim..j * dim]);
            cur[j] = cost.max(prev[j].min(cur[j - 1]).min(prev[j - 1]));
        }
        std::mem::swap(&mut prev, &mut cur);
    }
    Ok(prev[nb])
}

/// How the rollouts from a grid of starts end, by [`classify_endings`].
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct EndingCounts {
    /// Starts rolled out.
    pub starts: usize,
    /// Ended within the goal tolerance.
    pub converged: usize,
    /// Ended at rest (speed at most the stall speed) farther than the tolerance from the
    /// goal: a spurious attractor (or a time-indexed motion that stopped short).
    pub spurious: usize,
    /// Ended farther than the tolerance and still moving faster than the stall speed:
    /// neither converged nor stuck within the rollout cap.
    pub moving: usize,
}

/// Classifies rollout endings: `finals` (row-major `n x dim`) are the last points,
/// `final_speeds` the speeds over the last sample interval. A rollout within `goal_tol`
/// of `goal` converged; otherwise it is spurious if its speed is at most `stall_speed`,
/// else still moving.
pub fn classify_endings(
    finals: &[f64],
    final_speeds: &[f64],
    goal: &[f64],
    goal_tol: f64,
    stall_speed: f64,
) -> Result<EndingCounts, MetricError> {
    let dim = goal.len();
    let n = samples("rollout endings", finals, dim, 1)?;
    samples("rollout final speeds", final_speeds, 1, n)?;
    if final_speeds.len() != n {
        return Err(MetricError::LengthMismatch {
            what: "rollout endings and final speeds",
            a: n,
            b: final_speeds.len(),
        });
    }
    let mut counts = EndingCounts {
        starts: n,
        ..EndingCounts::default()
    };
    for (p, &speed) in finals.chunks_exact(dim).zip(final_speeds) {
        if dist(p, goal) <= goal_tol {
            counts.converged += 1;
        } else if speed <= stall_speed {
            counts.spurious += 1;
        } else {
            counts.moving += 1;
        }
    }
    Ok(counts)
}

/// DTW distance of a candidate `b` to a reference `a`: [`dtw_sum`] divided by the number of
/// reference samples, i.e. the mean matched distance per reference sample, mm.
pub fn dtw_distance(reference: &[f64], candidate: &[f64], dim: usize) -> Result<f64, MetricError> {
    let n = samples("dtw reference", reference, dim, 1)?;
    Ok(dtw_sum(reference, candidate, dim)? / n as f64)
}

/// Area of the triangle `(p, q, r)` in any dimension (Lagrange's identity).
fn triangle_area(p: &[f64], q: &[f64], r: &[f64]) -> f64 {
    let (mut uu, mut vv, mut uv) = (0.0, 0.0, 0.0);
    for a in 0..p.len() {
        let u = q[a] - p[a];
        let v = r[a] - p[a];
        uu += u * u;
        vv += v * v;
        uv += u * v;
    }
    0.5 * (uu * vv - uv * uv).max(0.0).sqrt()
}

/// Swept error area between time-aligned trajectories: the summed areas of the
/// quadrilaterals `(a_k, a_{k+1}, b_{k+1}, b_k)`, each as two triangles, mm^2.
pub fn swept_error_area(a: &[f64], b: &[f64], dim: usize) -> Result<f64, MetricError> {
    let n = aligned("swept error area", a, b, dim, 2)?;
    fn p(x: &[f64], k: usize, dim: usize) -> &[f64] {
        &x[k * dim..(k + 1) * dim]
    }
    let mut area = 0.0;
    for k in 0..n - 1 {
        area += triangle_area(p(a, k, dim), p(a, k + 1, dim), p(b, k + 1, dim));
        area += triangle_area(p(a, k, dim), p(b, k + 1, dim), p(b, k, dim));
    }
    Ok(area)
}

/// Root mean square of the per-sample Euclidean error of time-aligned sequences
/// (used for velocities, mm/s).
pub fn rmse(a: &[f64], b: &[f64], dim: usize) -> Result<f64, MetricError> {
    let n = aligned("rmse", a, b, dim, 1)?;
    let sum: f64 = a
        .chunks_exact(dim)
        .zip(b.chunks_exact(dim))
        .map(|(x, y)| dist(x, y).powi(2))
        .sum();
    Ok((sum / n as f64).sqrt())
}

/// Distance of the last sample to `goal`.
pub fn final_distance(x: &[f64], goal: &[f64]) -> Result<f64, MetricError> {
    let dim = goal.len();
    let n = samples("final distance", x, dim, 1)?;
    Ok(dist(&x[(n - 1) * dim..], goal))
}

/// The distances between consecutive samples of `x` (row-major, `dim` per sample), in order.
fn step_lengths(x: &[f64], dim: usize) -> impl Iterator<Item = f64> + '_ {
    x.chunks_exact(dim)
        .zip(x.chunks_exact(dim).skip(1))
        .map(|(a, b)| dist(a, b))
}

/// Position smoothness `c_p = 1/K sum_{k=1}^{K-1} |x_{k+1} - x_k|^2` (Table 1), `K` the
/// number of samples; mm^2 for LASA.
pub fn smoothness_cp(x: &[f64], dim: usize) -> Result<f64, MetricError> {
    let n = samples("smoothness", x, dim, 2)?;
    let sum: f64 = step_lengths(x, dim).map(|s| s.powi(2)).sum();
    Ok(sum / n as f64)
}

/// Length of the polyline through the samples: the sum of the distances between consecutive
/// samples.
pub fn path_length(x: &[f64], dim: usize) -> Result<f64, MetricError> {
    samples("path length", x, dim, 2)?;
    Ok(step_lengths(x, dim).sum())
}

/// The largest distance between consecutive samples (peak speed x sample time).
pub fn peak_step(x: &[f64], dim: usize) -> Result<f64, MetricError> {
    samples("peak step", x, dim, 2)?;
    Ok(step_lengths(x, dim).fold(0.0, f64::max))
}

/// Steps shorter than this share of [`peak_step`] are not counted by [`max_turn_deg`]: near
/// a goal the motion all but stops and the direction of a 1e-6 mm step is noise.
pub const TURN_MIN_STEP: f64 = 0.02;

/// The largest turn between consecutive steps, degrees (0 for a straight line, 180 for a
/// reversal). Only pairs of steps both at least [`TURN_MIN_STEP`] x the peak step count.
pub fn max_turn_deg(x: &[f64], dim: usize) -> Result<f64, MetricError> {
    let n = samples("turn angle", x, dim, 2)?;
    let min_step = TURN_MIN_STEP * peak_step(x, dim)?;
    let step = |k: usize| -> Vec<f64> {
        (0..dim)
            .map(|a| x[(k + 1) * dim + a] - x[k * dim + a])
            .collect()
    };
    let mut worst: f64 = 0.0;
    for k in 1..n - 1 {
        let (u, v) = (step(k - 1), step(k));
        let (lu, lv) = (
            u.iter().map(|c| c * c).sum::<f64>().sqrt(),
            v.iter().map(|c| c * c).sum::<f64>().sqrt(),
        );
        if lu < min_step || lv < min_step || lu == 0.0 || lv == 0.0 {
            continue;
        }
        let cos = (u.iter().zip(&v).map(|(a, b)| a * b).sum::<f64>() / (lu * lv)).clamp(-1.0, 1.0);
        worst = worst.max(cos.acos().to_degrees());
    }
    Ok(worst)
}

/// Central finite-difference velocities of samples spaced `dt` (one-sided at the ends).
pub fn finite_difference_velocity(x: &[f64], dim: usize, dt: f64) -> Result<Vec<f64>, MetricError> {
    let n = samples("velocity", x, dim, 2)?;
    let mut v = vec![0.0; x.len()];
    for k in 0..n {
        let (lo, hi) = (k.saturating_sub(1), (k + 1).min(n - 1));
        let span = (hi - lo) as f64 * dt;
        for a in 0..dim {
            v[k * dim + a] = (x[hi * dim + a] - x[lo * dim + a]) / span;
        }
    }
    Ok(v)
}

/// The share of `finals` (row-major `n x dim`) within `tol` of `goal`.
pub fn converged_fraction(finals: &[f64], goal: &[f64], tol: f64) -> Result<f64, MetricError> {
    let dim = goal.len();
    let n = samples("converged fraction", finals, dim, 1)?;
    let hits = finals
        .chunks_exact(dim)
        .filter(|p| dist(p, goal) <= tol)
        .count();
    Ok(hits as f64 / n as f64)
}

/// An `n^dim` grid of starts over the box `[lo, hi]` enlarged on each side by
/// `margin` (0.1 = 10 %) of its extent, row-major `n^dim x dim`, first axis fastest.
pub fn grid_starts(lo: &[f64], hi: &[f64], n: usize, margin: f64) -> Vec<f64> {
    let dim = lo.len();
    let total = n.pow(dim as u32);
    let mut out = Vec::with_capacity(total * dim);
    for idx in 0..total {
        let mut rem = idx;
        for a in 0..dim {
            let i = rem % n;
            rem /= n;
            let span = hi[a] - lo[a];
            let (l, h) = (lo[a] - margin * span, hi[a] + margin * span);
            let f = if n > 1 {
                i as f64 / (n - 1) as f64
            } else {
                0.5
            };
            out.push(l + f * (h - l));
        }
    }
    out
}

/// Every metric of one shape, in data units; the `lasa bench --json` record.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ShapeScores {
    /// Mean over demos of [`dtw_distance`] (reproduction from the demo's start vs demo), mm.
    pub dtw_mm: f64,
    /// Mean over demos of [`swept_error_area`], mm^2.
    pub sea_mm2: f64,
    /// Mean over demos of the velocity [`rmse`] (finite-difference reproduction velocity
    /// vs the recorded demo velocity), mm/s.
    pub vel_rmse_mm_s: f64,
    /// Mean over demos of [`final_distance`] of the reproduction at the demo's last time, mm.
    pub final_error_mm: f64,
    /// Mean over demos of [`smoothness_cp`] of the reproduction, mm^2.
    pub smoothness_cp: f64,
    /// [`converged_fraction`] of the grid rollouts (tolerance 1 mm).
    pub converged_fraction: f64,
    /// Mean over demos of [`smoothness_cp`] of the demonstration itself, mm^2.
    #[serde(default)]
    pub demo_smoothness_cp: f64,
    /// Largest over demos of [`peak_step`] of the reproduction / [`peak_step`] of the demo
    /// (equal sample times, so the ratio of peak speeds).
    #[serde(default)]
    pub peak_speed_ratio: f64,
    /// Largest over demos of [`max_turn_deg`] of the reproduction, degrees.
    #[serde(default)]
    pub max_turn_deg: f64,
    /// Largest over demos of [`max_turn_deg`] of the demonstration, degrees.
    #[serde(default)]
    pub demo_max_turn_deg: f64,
    /// Mean over demos of [`path_length`] of the reproduction / [`path_length`] of the demo.
    /// Below 1 the reproduction cuts corners or swings less than its demo; at equal sample
    /// times and an equally uneven speed along the path, [`smoothness_cp`] goes with the
    /// square of the length.
    #[serde(default)]
    pub path_length_ratio: f64,
    /// Lowest over demo starts of the reproduction's [`smoothness_cp`] over its own demo's:
    /// the per-start reading of the c_p bound, where [`ShapeScores::cp_ratio`] is the ratio
    /// of the means. In a [`ShapeScores::mean`], the lowest of the entries'.
    #[serde(default)]
    pub cp_ratio_lowest: f64,
    /// Highest over demo starts of the same per-start ratio; in a [`ShapeScores::mean`], the
    /// highest of the entries'.
    #[serde(default)]
    pub cp_ratio_highest: f64,
    /// The demonstrator's own repeatability under the per-start reading: over demo starts,
    /// the lowest [`smoothness_cp`] of the demonstration that starts nearest to this one
    /// (another demo, taken as the reproduction) over this demo's. `None` with fewer than
    /// two demos; in a [`ShapeScores::mean`], the lowest of the entries'.
    #[serde(default)]
    pub nearest_demo_cp_ratio_lowest: Option<f64>,
    /// Highest over demo starts of the same ratio; in a [`ShapeScores::mean`], the highest
    /// of the entries'.
    #[serde(default)]
    pub nearest_demo_cp_ratio_highest: Option<f64>,
}

impl ShapeScores {
    /// Field-wise mean, but for the per-start c_p extremes, which are the extremes of the
    /// entries' ([`ShapeScores::cp_ratio_lowest`], [`ShapeScores::cp_ratio_highest`]).
    pub fn mean(all: &[ShapeScores]) -> ShapeScores {
        let n = all.len().max(1) as f64;
        let mut m = ShapeScores::default();
        for s in all {
            m.dtw_mm += s.dtw_mm / n;
            m.sea_mm2 += s.sea_mm2 / n;
            m.vel_rmse_mm_s += s.vel_rmse_mm_s / n;
            m.final_error_mm += s.final_error_mm / n;
            m.smoothness_cp += s.smoothness_cp / n;
            m.converged_fraction += s.converged_fraction / n;
            m.demo_smoothness_cp += s.demo_smoothness_cp / n;
            m.peak_speed_ratio += s.peak_speed_ratio / n;
            m.max_turn_deg += s.max_turn_deg / n;
            m.demo_max_turn_deg += s.demo_max_turn_deg / n;
            m.path_length_ratio += s.path_length_ratio / n;
        }
        // The extremes of the entries' extremes (`None` where no entry has one).
        let extreme = |f: fn(&ShapeScores) -> Option<f64>, pick: fn(f64, f64) -> f64| {
            all.iter().filter_map(f).reduce(pick)
        };
        if let Some(v) = extreme(|s| Some(s.cp_ratio_lowest), f64::min) {
            m.cp_ratio_lowest = v;
        }
        if let Some(v) = extreme(|s| Some(s.cp_ratio_highest), f64::max) {
            m.cp_ratio_highest = v;
        }
        m.nearest_demo_cp_ratio_lowest = extreme(|s| s.nearest_demo_cp_ratio_lowest, f64::min);
        m.nearest_demo_cp_ratio_highest = extreme(|s| s.nearest_demo_cp_ratio_highest, f64::max);
        m
    }

    /// [`ShapeScores::smoothness_cp`] relative to the demonstrations' (1 = as smooth).
    pub fn cp_ratio(&self) -> f64 {
        self.smoothness_cp / self.demo_smoothness_cp
    }
}

/// One demonstration as the scorer needs it, data units.
#[derive(Debug, Clone)]
pub struct ScoredDemo<'a> {
    /// Positions, row-major `len x dim`.
    pub pos: &'a [f64],
    /// Recorded velocities, row-major `len x dim`.
    pub vel: &'a [f64],
    /// Sample times (s), uniformly spaced.
    pub t: &'a [f64],
}

/// Scores a motion generator on demonstrations. `rollout(start, times, out)` writes the
/// reproduction from `start` at `times` into `out` (`times.len() x dim`). Reproductions start
/// at each demo's first sample and are sampled at its times; the convergence grid
/// (`grid_n^dim` starts, bounding box + 10 %) is rolled out to `horizon_s` and counted as
/// converged within `tol` of `goal`.
pub fn score<F>(
    demos: &[ScoredDemo<'_>],
    goal: &[f64],
    grid_n: usize,
    horizon_s: f64,
    tol: f64,
    mut rollout: F,
) -> Result<ShapeScores, MetricError>
where
    F: FnMut(&[f64], &[f64], &mut [f64]),
{
    let dim = goal.len();
    let mut all = Vec::with_capacity(demos.len());
    let mut lo = vec![f64::INFINITY; dim];
    let mut hi = vec![f64::NEG_INFINITY; dim];
    for d in demos {
        let n = samples("demo", d.pos, dim, 2)?;
        for p in d.pos.chunks_exact(dim) {
            for a in 0..dim {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        let mut rep = vec![0.0; n * dim];
        rollout(&d.pos[..dim], d.t, &mut rep);
        let dt = (d.t[n - 1] - d.t[0]) / (n - 1) as f64;
        let vel = finite_difference_velocity(&rep, dim, dt)?;
        let (cp, demo_cp) = (smoothness_cp(&rep, dim)?, smoothness_cp(d.pos, dim)?);
        all.push(ShapeScores {
            dtw_mm: dtw_distance(d.pos, &rep, dim)?,
            sea_mm2: swept_error_area(d.pos, &rep, dim)?,
            vel_rmse_mm_s: rmse(d.vel, &vel, dim)?,
            final_error_mm: final_distance(&rep, goal)?,
            smoothness_cp: cp,
            converged_fraction: 0.0,
            demo_smoothness_cp: demo_cp,
            peak_speed_ratio: peak_step(&rep, dim)? / peak_step(d.pos, dim)?,
            max_turn_deg: max_turn_deg(&rep, dim)?,
            demo_max_turn_deg: max_turn_deg(d.pos, dim)?,
            path_length_ratio: path_length(&rep, dim)? / path_length(d.pos, dim)?,
            cp_ratio_lowest: cp / demo_cp,
            cp_ratio_highest: cp / demo_cp,
            nearest_demo_cp_ratio_lowest: None,
            nearest_demo_cp_ratio_highest: None,
        });
    }
    let mut mean = ShapeScores::mean(&all);
    let nearest = nearest_demo_cp_ratios(demos, &all, dim);
    mean.nearest_demo_cp_ratio_lowest = nearest.iter().copied().reduce(f64::min);
    mean.nearest_demo_cp_ratio_highest = nearest.iter().copied().reduce(f64::max);
    // The smoothness bounds hold for every demo start: report the worst, not the mean.
    let worst = |f: fn(&ShapeScores) -> f64| all.iter().map(f).fold(0.0, f64::max);
    mean.peak_speed_ratio = worst(|s| s.peak_speed_ratio);
    mean.max_turn_deg = worst(|s| s.max_turn_deg);
    mean.demo_max_turn_deg = worst(|s| s.demo_max_turn_deg);
    let starts = grid_starts(&lo, &hi, grid_n, 0.1);
    let mut finals = vec![0.0; starts.len()];
    for (s, f) in starts.chunks_exact(dim).zip(finals.chunks_exact_mut(dim)) {
        rollout(s, &[horizon_s], f);
    }
    mean.converged_fraction = converged_fraction(&finals, goal, tol)?;
    Ok(mean)
}

/// Per demo, the [`smoothness_cp`] of the other demo whose first sample is nearest to its
/// own (ties: the earlier) over its own, from the scores' `demo_smoothness_cp`; empty with
/// fewer than two demos.
fn nearest_demo_cp_ratios(
    demos: &[ScoredDemo<'_>],
    scores: &[ShapeScores],
    dim: usize,
) -> Vec<f64> {
    let start_gap = |a: &ScoredDemo<'_>, b: &ScoredDemo<'_>| dist(&a.pos[..dim], &b.pos[..dim]);
    (0..demos.len())
        .filter_map(|i| {
            let nearest = (0..demos.len()).filter(|&j| j != i).min_by(|&a, &b| {
                start_gap(&demos[i], &demos[a]).total_cmp(&start_gap(&demos[i], &demos[b]))
            })?;
            Some(scores[nearest].demo_smoothness_cp / scores[i].demo_smoothness_cp)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Brute-force DTW: the minimum over every monotone warping path, by exhaustive recursion.
    fn dtw_brute(a: &[[f64; 2]], b: &[[f64; 2]], i: usize, j: usize) -> f64 {
        let c = dist(&a[i], &b[j]);
        if i == 0 && j == 0 {
            return c;
        }
        let mut best = f64::INFINITY;
        if i > 0 {
            best = best.min(dtw_brute(a, b, i - 1, j));
        }
        if j > 0 {
            best = best.min(dtw_brute(a, b, i, j - 1));
        }
        if i > 0 && j > 0 {
            best = best.min(dtw_brute(a, b, i - 1, j - 1));
        }
        c + best
    }

    #[test]
    fn dtw_matches_brute_force_on_random_paths() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        for _ in 0..20 {
            let na = rng.random_range(1..8);
            let nb = rng.random_range(1..8);
            let a: Vec<[f64; 2]> = (0..na).map(|_| [rng.random(), rng.random()]).collect();
            let b: Vec<[f64; 2]> = (0..nb).map(|_| [rng.random(), rng.random()]).collect();
            let flat = |v: &[[f64; 2]]| v.iter().flatten().copied().collect::<Vec<_>>();
            let fast = dtw_sum(&flat(&a), &flat(&b), 2).unwrap();
            let brute = dtw_brute(&a, &b, na - 1, nb - 1);
            assert!((fast - brute).abs() < 1e-12, "{fast} vs {brute}");
        }
    }

    /// Every monotone warping path from (0, 0) to (i, j), by exhaustive recursion:
    /// (summed cost, pairs) of each.
    fn all_paths(a: &[[f64; 2]], b: &[[f64; 2]], i: usize, j: usize) -> Vec<(f64, usize, f64)> {
        let c = dist(&a[i], &b[j]);
        if i == 0 && j == 0 {
            return vec![(c, 1, c)];
        }
        let mut out = Vec::new();
        let mut extend = |from: Vec<(f64, usize, f64)>| {
            out.extend(from.into_iter().map(|(s, n, m)| (s + c, n + 1, m.max(c))))
        };
        if i > 0 {
            extend(all_paths(a, b, i - 1, j));
        }
        if j > 0 {
            extend(all_paths(a, b, i, j - 1));
        }
        if i > 0 && j > 0 {
            extend(all_paths(a, b, i - 1, j - 1));
        }
        out
    }

    fn random_curves(rng: &mut impl rand::Rng, max: usize) -> (Vec<[f64; 2]>, Vec<[f64; 2]>) {
        let na = rng.random_range(1..max);
        let nb = rng.random_range(1..max);
        let mut curve = |n: usize| -> Vec<[f64; 2]> {
            (0..n)
                .map(|_| [rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0)])
                .collect()
        };
        (curve(na), curve(nb))
    }

    fn flat(v: &[[f64; 2]]) -> Vec<f64> {
        v.iter().flatten().copied().collect()
    }

    /// The path length of the DTW alignment, and the discrete Fréchet distance, against the
    /// minimum over every coupling enumerated by brute force.
    #[test]
    fn dtw_pairs_and_frechet_match_brute_force_on_random_curves() {
        use rand::SeedableRng;
        let mut rng = rand::rngs::StdRng::seed_from_u64(11);
        for _ in 0..60 {
            let (a, b) = random_curves(&mut rng, 7);
            let paths = all_paths(&a, &b, a.len() - 1, b.len() - 1);
            let best_sum = paths.iter().map(|p| p.0).fold(f64::INFINITY, f64::min);
            let best_pairs = paths
                .iter()
                .filter(|p| p.0 <= best_sum + 1e-9)
                .map(|p| p.1)
                .min()
                .unwrap();
            let frechet = paths.iter().map(|p| p.2).fold(f64::INFINITY, f64::min);
            let alignment = dtw_alignment(&flat(&a), &flat(&b), 2).unwrap();
            assert!((alignment.sum - best_sum).abs() < 1e-9);
            assert_eq!(alignment.pairs, best_pairs);
            assert!(alignment.pairs >= a.len().max(b.len()));
            assert!(alignment.pairs < a.len() + b.len());
            let fast = discrete_frechet(&flat(&a), &flat(&b), 2).unwrap();
            assert_eq!(fast, frechet, "{a:?} {b:?}");
        }
    }

    /// Properties of the discrete Fréchet distance `F`: symmetric; at least both directed
    /// Hausdorff distances and the start and end gaps; at most the largest time-aligned gap
    /// (the diagonal is a coupling); and `F <= DTW sum <= F (len_a + len_b - 1)` (the DTW
    /// path's largest term is at least `F`; `F`'s own coupling has at most `len_a + len_b -
    /// 1` pairs, each at most `F`).
    #[test]
    fn frechet_sits_between_its_lower_and_upper_bounds() {
        use rand::SeedableRng;
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let hausdorff = |x: &[[f64; 2]], y: &[[f64; 2]]| {
            x.iter()
                .map(|p| y.iter().map(|q| dist(p, q)).fold(f64::INFINITY, f64::min))
                .fold(0.0, f64::max)
        };
        for _ in 0..200 {
            let (a, b) = random_curves(&mut rng, 30);
            let (fa, fb) = (flat(&a), flat(&b));
            let f = discrete_frechet(&fa, &fb, 2).unwrap();
            assert_eq!(f, discrete_frechet(&fb, &fa, 2).unwrap());
            assert!(f >= hausdorff(&a, &b) && f >= hausdorff(&b, &a));
            assert!(f >= dist(&a[0], &b[0]) && f >= dist(a.last().unwrap(), b.last().unwrap()));
            let dtw = dtw_sum(&fa, &fb, 2).unwrap();
            assert!(dtw <= f * (a.len() + b.len() - 1) as f64 + 1e-9);
            assert!(
                dtw >= f - 1e-12,
                "the path's largest term is one of its terms"
            );
            if a.len() == b.len() {
                let aligned = a
                    .iter()
                    .zip(&b)
                    .map(|(p, q)| dist(p, q))
                    .fold(0.0, f64::max);
                assert!(f <= aligned);
            }
        }
    }

    #[test]
    fn frechet_of_parallel_segments_is_their_offset_and_of_a_curve_with_itself_zero() {
        for d in [0.5, 3.0, 12.0] {
            // Two parallel segments offset by d, sampled alike: exactly d.
            let a: Vec<f64> = (0..40).flat_map(|k| [k as f64 * 0.25, 0.0]).collect();
            let b: Vec<f64> = (0..40).flat_map(|k| [k as f64 * 0.25, d]).collect();
            assert!((discrete_frechet(&a, &b, 2).unwrap() - d).abs() < 1e-12);
            // Sampled differently (0.25 and 0.375 mm apart, the same ends): every coupled
            // pair is at least d apart, and some coupling keeps the x gap within 0.1875.
            let c: Vec<f64> = (0..27).flat_map(|k| [k as f64 * 0.375, d]).collect();
            let f = discrete_frechet(&a, &c, 2).unwrap();
            assert!(
                f >= d && f <= (d * d + 0.1875f64.powi(2)).sqrt() + 1e-12,
                "{f}"
            );
        }
        let curve: Vec<f64> = (0..100)
            .flat_map(|k| {
                let t = k as f64 * 0.1;
                [t.cos() * t, t.sin()]
            })
            .collect();
        assert_eq!(discrete_frechet(&curve, &curve, 2).unwrap(), 0.0);
        // A curve against its reversal: the ends are coupled, so the distance is at least
        // the distance between start and end.
        let reversed: Vec<f64> = curve
            .chunks_exact(2)
            .rev()
            .flat_map(|p| p.to_vec())
            .collect();
        let ends = dist(&curve[..2], &curve[curve.len() - 2..]);
        assert!(discrete_frechet(&curve, &reversed, 2).unwrap() >= ends);
    }

    #[test]
    fn dtw_conventions_on_a_shift_and_a_resampling() {
        // Identical curves: every convention 0, the path is the diagonal.
        let a: Vec<f64> = (0..50).flat_map(|k| [k as f64, 0.0]).collect();
        let same = dtw_alignment(&a, &a, 2).unwrap();
        assert_eq!((same.sum, same.pairs), (0.0, 50));
        // A shift by 3 mm: sum 150, per point and per pair 3.
        let b: Vec<f64> = (0..50).flat_map(|k| [k as f64, 3.0]).collect();
        let shifted = dtw_alignment(&a, &b, 2).unwrap();
        assert!((shifted.sum - 150.0).abs() < 1e-12);
        assert_eq!(shifted.pairs, 50);
        assert!((shifted.per_pair() - 3.0).abs() < 1e-12);
        // Each sample repeated twice: the path matches every copy to its original at zero
        // cost, 100 pairs; per point (of the 50-sample reference) 0.
        let doubled: Vec<f64> = a
            .chunks_exact(2)
            .flat_map(|p| [p[0], p[1], p[0], p[1]])
            .collect();
        let stretched = dtw_alignment(&a, &doubled, 2).unwrap();
        assert_eq!((stretched.sum, stretched.pairs), (0.0, 100));
    }

    #[test]
    fn endings_are_converged_spurious_or_moving() {
        let finals = [0.5, 0.0, 5.0, 0.0, 5.0, 5.0, 0.0, 0.9];
        let speeds = [3.0, 0.1, 2.0, 0.0];
        let c = classify_endings(&finals, &speeds, &[0.0, 0.0], 1.0, 1.0).unwrap();
        assert_eq!(
            c,
            EndingCounts {
                starts: 4,
                converged: 2,
                spurious: 1,
                moving: 1
            }
        );
        assert!(matches!(
            classify_endings(&finals, &speeds[..3], &[0.0, 0.0], 1.0, 1.0),
            Err(MetricError::TooShort { .. } | MetricError::LengthMismatch { .. })
        ));
    }

    #[test]
    fn dtw_of_identical_paths_is_zero_and_of_a_shift_is_the_shift() {
        let a: Vec<f64> = (0..50).flat_map(|k| [k as f64, 0.0]).collect();
        assert_eq!(dtw_distance(&a, &a, 2).unwrap(), 0.0);
        let b: Vec<f64> = (0..50).flat_map(|k| [k as f64, 3.0]).collect();
        assert!((dtw_distance(&a, &b, 2).unwrap() - 3.0).abs() < 1e-12);
    }

    #[test]
    fn sea_of_parallel_segments_is_the_rectangle() {
        let a = [0.0, 0.0, 10.0, 0.0, 20.0, 0.0];
        let b = [0.0, 2.0, 10.0, 2.0, 20.0, 2.0];
        assert!((swept_error_area(&a, &b, 2).unwrap() - 40.0).abs() < 1e-12);
        // The same in 3-D, lifted out of the plane.
        let a3 = [0.0, 0.0, 1.0, 10.0, 0.0, 1.0, 20.0, 0.0, 1.0];
        let b3 = [0.0, 2.0, 1.0, 10.0, 2.0, 1.0, 20.0, 2.0, 1.0];
        assert!((swept_error_area(&a3, &b3, 3).unwrap() - 40.0).abs() < 1e-12);
    }

    /// A reproduction that covers half of each straight demo at the demo's times: half the
    /// path length, a quarter of its c_p, half its peak speed (closed forms).
    #[test]
    fn score_relates_the_reproductions_smoothness_to_the_demos() {
        let t: Vec<f64> = (0..11).map(|k| k as f64 / 10.0).collect();
        let line = |s: [f64; 2]| -> Vec<f64> {
            t.iter()
                .flat_map(|&tk| [s[0] * (1.0 - tk), s[1] * (1.0 - tk)])
                .collect()
        };
        let (a, b) = (line([10.0, 0.0]), line([0.0, 10.0]));
        let vel = vec![0.0; a.len()];
        let demos = [
            ScoredDemo {
                pos: &a,
                vel: &vel,
                t: &t,
            },
            ScoredDemo {
                pos: &b,
                vel: &vel,
                t: &t,
            },
        ];
        let s = score(&demos, &[0.0, 0.0], 2, 1.0, 1.0, |start, times, out| {
            for (p, &tk) in out.chunks_exact_mut(2).zip(times) {
                p[0] = start[0] * (1.0 - 0.5 * tk);
                p[1] = start[1] * (1.0 - 0.5 * tk);
            }
        })
        .unwrap();
        assert!((s.path_length_ratio - 0.5).abs() < 1e-12, "{s:?}");
        assert!((s.cp_ratio() - 0.25).abs() < 1e-12, "{s:?}");
        assert!((s.cp_ratio_lowest - 0.25).abs() < 1e-12, "{s:?}");
        assert!((s.cp_ratio_highest - 0.25).abs() < 1e-12, "{s:?}");
        assert!((s.peak_speed_ratio - 0.5).abs() < 1e-12, "{s:?}");
    }

    /// Three straight demos to the goal: two start near each other at lengths 10 and 12, one
    /// far off at about 32. Each demo's nearest-start partner: the first and second are each
    /// other's, the third's is the second (nearer than the first); the c_p of a straight
    /// demo at uniform speed goes with its squared length (closed form, `(L/n)^2 (n-1)/n`).
    #[test]
    fn nearest_demo_cp_ratio_pairs_each_start_with_the_nearest_other_demo() {
        let t: Vec<f64> = (0..11).map(|k| k as f64 / 10.0).collect();
        let line = |s: [f64; 2]| -> Vec<f64> {
            t.iter()
                .flat_map(|&tk| [s[0] * (1.0 - tk), s[1] * (1.0 - tk)])
                .collect()
        };
        let (a, b, c) = (line([10.0, 0.0]), line([12.0, 0.1]), line([12.0, 30.0]));
        let vel = vec![0.0; a.len()];
        let demo = |pos| ScoredDemo {
            pos,
            vel: &vel,
            t: &t,
        };
        let demos = [demo(&a), demo(&b), demo(&c)];
        // The reproductions are the demos themselves.
        let as_demo = |start: &[f64], times: &[f64], out: &mut [f64]| {
            for (p, &tk) in out.chunks_exact_mut(2).zip(times) {
                p[0] = start[0] * (1.0 - tk);
                p[1] = start[1] * (1.0 - tk);
            }
        };
        let s = score(&demos, &[0.0, 0.0], 2, 1.0, 1.0, as_demo).unwrap();
        let len2 = |x: f64, y: f64| x * x + y * y;
        let (la, lb, lc) = (len2(10.0, 0.0), len2(12.0, 0.1), len2(12.0, 30.0));
        // Ratios: a -> b, b -> a, c -> b.
        let expect_lo = (la / lb).min(lb / lc);
        let expect_hi = lb / la;
        let (lo, hi) = (
            s.nearest_demo_cp_ratio_lowest.unwrap(),
            s.nearest_demo_cp_ratio_highest.unwrap(),
        );
        assert!((lo - expect_lo).abs() < 1e-12, "{s:?}");
        assert!((hi - expect_hi).abs() < 1e-12, "{s:?}");
        // Every per-start model ratio is 1.
        assert!((s.cp_ratio_lowest - 1.0).abs() < 1e-12, "{s:?}");
        // One demo has no other to compare with.
        let one = score(&demos[..1], &[0.0, 0.0], 2, 1.0, 1.0, as_demo).unwrap();
        assert_eq!(one.nearest_demo_cp_ratio_lowest, None);
        assert_eq!(
            ShapeScores::mean(&[s, one]).nearest_demo_cp_ratio_lowest,
            Some(lo)
        );
    }

    #[test]
    fn the_mean_keeps_the_extremes_of_the_entries_extremes() {
        let entry = |lo, hi, nearest| ShapeScores {
            dtw_mm: 2.0 * hi,
            cp_ratio_lowest: lo,
            cp_ratio_highest: hi,
            nearest_demo_cp_ratio_lowest: nearest,
            nearest_demo_cp_ratio_highest: nearest,
            ..ShapeScores::default()
        };
        let m = ShapeScores::mean(&[entry(0.9, 1.1, Some(0.7)), entry(0.8, 1.2, None)]);
        assert_eq!((m.cp_ratio_lowest, m.cp_ratio_highest), (0.8, 1.2));
        assert_eq!(m.nearest_demo_cp_ratio_lowest, Some(0.7));
        assert_eq!(m.nearest_demo_cp_ratio_highest, Some(0.7));
        assert!((m.dtw_mm - 2.3).abs() < 1e-12);
        let none = ShapeScores::mean(&[]);
        assert_eq!(none, ShapeScores::default());
    }

    #[test]
    fn per_start_cp_extremes_bound_the_ratio_of_means_on_random_rollouts() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(11);
        for _ in 0..200 {
            let n_demos = rng.random_range(1..6);
            let curves: Vec<(Vec<f64>, Vec<f64>)> = (0..n_demos)
                .map(|_| {
                    let n = rng.random_range(2..30);
                    let pos = (0..2 * n).map(|_| rng.random_range(-5.0..5.0)).collect();
                    let t = (0..n).map(|k| k as f64 * 0.1).collect();
                    (pos, t)
                })
                .collect();
            let vel: Vec<Vec<f64>> = curves.iter().map(|(p, _)| vec![0.0; p.len()]).collect();
            let demos: Vec<ScoredDemo<'_>> = curves
                .iter()
                .zip(&vel)
                .map(|((pos, t), v)| ScoredDemo { pos, vel: v, t })
                .collect();
            let mut noise = rand::rngs::StdRng::seed_from_u64(rng.random());
            let s = score(&demos, &[0.0, 0.0], 2, 1.0, 1.0, |start, _, out| {
                for p in out.chunks_exact_mut(2) {
                    p[0] = start[0] + noise.random_range(-3.0..3.0);
                    p[1] = start[1] + noise.random_range(-3.0..3.0);
                }
            })
            .unwrap();
            let (lo, hi, mid) = (s.cp_ratio_lowest, s.cp_ratio_highest, s.cp_ratio());
            assert!(lo <= hi, "{s:?}");
            // The ratio of the sums lies between the smallest and largest of the ratios.
            assert!(
                lo <= mid * (1.0 + 1e-12) && mid <= hi * (1.0 + 1e-12),
                "{s:?}"
            );
            if n_demos == 1 {
                assert!((lo - mid).abs() <= 1e-12 * mid && (hi - mid).abs() <= 1e-12 * mid);
            }
        }
    }

    #[test]
    fn smoothness_velocity_and_distances_follow_their_definitions() {
        let x = [0.0, 0.0, 1.0, 0.0, 1.0, 2.0];
        // (1 + 4) / 3
        assert!((smoothness_cp(&x, 2).unwrap() - 5.0 / 3.0).abs() < 1e-12);
        // 1 + 2
        assert!((path_length(&x, 2).unwrap() - 3.0).abs() < 1e-12);
        assert!((final_distance(&x, &[1.0, 0.0]).unwrap() - 2.0).abs() < 1e-12);
        let v = finite_difference_velocity(&[0.0, 1.0, 4.0], 1, 0.5).unwrap();
        assert_eq!(v, vec![2.0, 4.0, 6.0]);
        assert!((rmse(&[0.0, 0.0], &[3.0, 4.0], 2).unwrap() - 5.0).abs() < 1e-12);
        let f = converged_fraction(&[0.0, 0.5, 3.0, 0.0], &[0.0, 0.0], 1.0).unwrap();
        assert_eq!(f, 0.5);
    }

    #[test]
    fn peak_step_and_turn_angle_follow_their_definitions() {
        // A right angle, then straight on: steps 1, 1, 2.
        let x = [0.0, 0.0, 1.0, 0.0, 1.0, 1.0, 1.0, 3.0];
        assert!((peak_step(&x, 2).unwrap() - 2.0).abs() < 1e-12);
        assert!((max_turn_deg(&x, 2).unwrap() - 90.0).abs() < 1e-9);
        // A fine circle of 1000 samples turns by 360/1000 degrees per sample.
        let n = 1000;
        let circle: Vec<f64> = (0..n)
            .flat_map(|k| {
                let a = std::f64::consts::TAU * k as f64 / n as f64;
                [a.cos(), a.sin()]
            })
            .collect();
        assert!((max_turn_deg(&circle, 2).unwrap() - 0.36).abs() < 1e-6);
        // A reversal is 180 degrees, a tiny jitter below TURN_MIN_STEP of the peak is not counted.
        assert!((max_turn_deg(&[0.0, 1.0, 0.0], 1).unwrap() - 180.0).abs() < 1e-9);
        let jitter = [0.0, 1.0, 2.0, 2.001, 2.0];
        assert_eq!(max_turn_deg(&jitter, 1).unwrap(), 0.0);
    }

    #[test]
    fn grid_covers_the_enlarged_box() {
        let g = grid_starts(&[0.0, -10.0], &[10.0, 0.0], 16, 0.1);
        assert_eq!(g.len(), 256 * 2);
        assert_eq!(&g[..2], &[-1.0, -11.0]);
        assert_eq!(&g[g.len() - 2..], &[11.0, 1.0]);
    }

    #[test]
    fn bad_input_is_an_error_not_a_panic() {
        assert!(matches!(
            swept_error_area(&[0.0, 0.0, 1.0, 1.0], &[0.0, 0.0, 1.0, 1.0, 2.0, 2.0], 2),
            Err(MetricError::LengthMismatch { .. })
        ));
        assert!(matches!(
            dtw_sum(&[0.0, f64::NAN], &[0.0, 0.0], 2),
            Err(MetricError::NotFinite { .. })
        ));
        assert!(matches!(
            smoothness_cp(&[0.0, 0.0, 1.0], 2),
            Err(MetricError::Ragged { .. })
        ));
    }
}
