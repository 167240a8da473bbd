//! Obstacle avoidance (eq. 14, our reading of Algorithm 1): safety balls, their merging
//! when they overlap, the wraps around them (tangent points of eq. 14 and arc points, passed
//! as via points) and the clearance achieved.

use serde::Serialize;

use super::latent_path::{LatentPath, Target, TargetSource};
use super::{Trajectory, ViaSwitch, dist, dot, latent, norm, point_segment_distance, task};
use crate::motion::LatentMotion;

/// A spherical safety boundary: a circle in 2-D, a sphere in 3-D (data units).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Obstacle {
    pub center: Vec<f64>,
    pub radius: f64,
}

/// Obstacle settings (eq. 14, Algorithm 1).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObstacleOptions {
    /// `gamma` of eq. (14), in (0, 1): the flow direction at `x` is `G^{-1}(gamma G(x)) - x`.
    pub gamma: f64,
    /// The wrap runs on a boundary of radius `r (1 + margin)`.
    pub margin: f64,
    /// Largest angle between consecutive wrap points, rad.
    pub arc_step_rad: f64,
    /// Samples of the angle when bracketing the roots of eq. (14).
    pub angle_samples: usize,
    /// How often a failed wrap is recomputed with doubled margin and halved step.
    pub max_refinements: usize,
}

impl Default for ObstacleOptions {
    fn default() -> Self {
        Self {
            gamma: 0.999,
            margin: 0.05,
            arc_step_rad: 15f64.to_radians(),
            angle_samples: 720,
            max_refinements: 4,
        }
    }
}

/// The outcome for one obstacle, in the order given.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ObstacleOutcome {
    pub obstacle: Obstacle,
    /// Smallest `|x_k - x_o| - r` over the samples, data units (negative: inside).
    pub clearance: f64,
    /// Whether the nominal motion entered the boundary and a wrap was planned.
    pub modulated: bool,
    /// The wrap's via points (entry tangent, arc points, exit tangent), data units.
    pub wrap_points: Vec<Vec<f64>>,
}

/// The wraps planned for one modulation: the planning balls (overlapping boundaries merged)
/// and, per ball, how often its wrap was refined, whether it was given up on and whether
/// one was planned at all.
pub(super) struct Wraps<'o> {
    options: &'o ObstacleOptions,
    /// The balls planned around ([`merge_overlapping`]).
    planning: Vec<Obstacle>,
    /// Per obstacle of the request: its planning ball.
    cluster_of: Vec<usize>,
    level: Vec<usize>,
    failed: Vec<bool>,
    wrapped: Vec<bool>,
    /// Wraps planned so far, and the cap on them.
    rounds: usize,
    max_rounds: usize,
}

impl<'o> Wraps<'o> {
    /// No wraps yet around `obstacles`; a merged ball may not contain any of `keep_out`
    /// (start, goal, via points).
    pub(super) fn new(
        obstacles: &[Obstacle],
        options: &'o ObstacleOptions,
        keep_out: &[Vec<f64>],
    ) -> Self {
        let (planning, cluster_of) = merge_overlapping(obstacles, options.margin, keep_out);
        let balls = planning.len();
        Self {
            options,
            max_rounds: 4 + balls * (options.max_refinements + 2) * 2,
            planning,
            cluster_of,
            level: vec![0; balls],
            failed: vec![false; balls],
            wrapped: vec![false; balls],
            rounds: 0,
        }
    }

    /// Wraps the first ball the sampled `path` enters (or refines its wrap): true when
    /// `targets` changed and the path must be rebuilt; false when the trajectory enters no
    /// ball not given up on, or the rounds are spent.
    pub(super) fn wrap_first_entry(
        &mut self,
        model: &dyn LatentMotion,
        path: &LatentPath,
        trajectory: &Trajectory,
        y0: &[f64],
        targets: &mut Vec<Target>,
    ) -> bool {
        loop {
            let Some((k, j)) = first_violation(trajectory, &self.planning, &self.failed) else {
                return false;
            };
            self.rounds += 1;
            if self.rounds > self.max_rounds {
                return false;
            }
            self.wrapped[j] = true;
            // The piece in which the violation happens runs from target p-1 to target p.
            let p = path.target_at(trajectory.t[k]);
            let (lo, hi) = group_around(targets, p, j);
            if lo < hi {
                self.level[j] += 1;
            }
            let level = self.level[j];
            if level > self.options.max_refinements {
                self.failed[j] = true;
                continue;
            }
            let anchor_y = if lo == 0 {
                y0.to_vec()
            } else {
                path.events[lo - 1].y.clone()
            };
            let next_y = targets
                .get(hi)
                .map(|t| t.y.clone())
                .unwrap_or_else(|| vec![0.0; model.dim()]);
            let wrap = plan_wrap(
                model,
                trajectory,
                &self.planning[j],
                &anchor_y,
                &next_y,
                level,
                self.options,
            );
            match wrap {
                Some(points) => {
                    let new: Vec<Target> = points
                        .into_iter()
                        .map(|x| Target {
                            y: latent(model, &x),
                            x,
                            switch: ViaSwitch::Passing,
                            source: TargetSource::Obstacle(j),
                        })
                        .collect();
                    targets.splice(lo..hi, new);
                    return true;
                }
                None => self.failed[j] = true,
            }
        }
    }

    /// The outcome for each of the request's `obstacles` on the final trajectory; one the
    /// motion still enters is listed in `warnings`.
    pub(super) fn outcomes(
        &self,
        obstacles: &[Obstacle],
        trajectory: &Trajectory,
        targets: &[Target],
        warnings: &mut Vec<String>,
    ) -> Vec<ObstacleOutcome> {
        let outcomes: Vec<ObstacleOutcome> = obstacles
            .iter()
            .enumerate()
            .map(|(j, o)| ObstacleOutcome {
                obstacle: o.clone(),
                clearance: (0..trajectory.len())
                    .map(|k| dist(trajectory.point(k), &o.center) - o.radius)
                    .fold(f64::INFINITY, f64::min),
                modulated: self.wrapped[self.cluster_of[j]],
                wrap_points: targets
                    .iter()
                    .filter(|t| t.source == TargetSource::Obstacle(self.cluster_of[j]))
                    .map(|t| t.x.clone())
                    .collect(),
            })
            .collect();
        for (j, o) in outcomes.iter().enumerate() {
            if o.clearance < 0.0 {
                warnings.push(format!(
                    "obstacle {j}: the motion enters the safety boundary by {:.4} (no valid wrap found)",
                    -o.clearance
                ));
            }
        }
        outcomes
    }
}

/// The smallest ball enclosing balls `a` and `b`.
fn enclose(a: &Obstacle, b: &Obstacle) -> Obstacle {
    let d = dist(&a.center, &b.center);
    if d + b.radius <= a.radius {
        return a.clone();
    }
    if d + a.radius <= b.radius {
        return b.clone();
    }
    let radius = 0.5 * (d + a.radius + b.radius);
    let shift = (radius - a.radius) / d;
    Obstacle {
        center: a
            .center
            .iter()
            .zip(&b.center)
            .map(|(a, b)| a + shift * (b - a))
            .collect(),
        radius,
    }
}

/// Groups obstacles whose inflated boundaries overlap and replaces each group by a ball
/// enclosing it, unless that ball would swallow one of `keep_out` (start, goal, via points):
/// then the group stays separate. Returns the planning balls and, per obstacle, its ball.
fn merge_overlapping(
    obstacles: &[Obstacle],
    margin: f64,
    keep_out: &[Vec<f64>],
) -> (Vec<Obstacle>, Vec<usize>) {
    let mut balls: Vec<(Obstacle, Vec<usize>)> = obstacles
        .iter()
        .cloned()
        .enumerate()
        .map(|(i, o)| (o, vec![i]))
        .collect();
    'merge: loop {
        for a in 0..balls.len() {
            for b in a + 1..balls.len() {
                let (oa, ob) = (&balls[a].0, &balls[b].0);
                let gap =
                    dist(&oa.center, &ob.center) - (oa.radius + ob.radius) * (1.0 + 2.0 * margin);
                if gap >= 0.0 {
                    continue;
                }
                let merged = enclose(oa, ob);
                if keep_out
                    .iter()
                    .any(|p| dist(p, &merged.center) <= merged.radius * (1.0 + margin))
                {
                    continue;
                }
                let members: Vec<usize> = balls[a].1.iter().chain(&balls[b].1).copied().collect();
                balls.remove(b);
                balls[a] = (merged, members);
                continue 'merge;
            }
        }
        break;
    }
    let mut cluster_of = vec![0; obstacles.len()];
    for (k, (_, members)) in balls.iter().enumerate() {
        for &m in members {
            cluster_of[m] = k;
        }
    }
    (balls.into_iter().map(|(o, _)| o).collect(), cluster_of)
}

/// The first sample segment (ending at sample `k`) that touches a safety ball not yet given
/// up on, with the obstacle's index.
fn first_violation(
    trajectory: &Trajectory,
    obstacles: &[Obstacle],
    failed: &[bool],
) -> Option<(usize, usize)> {
    for k in 1..trajectory.len() {
        let a = trajectory.point(k - 1);
        let b = trajectory.point(k);
        for (j, o) in obstacles.iter().enumerate() {
            if !failed[j] && point_segment_distance(&o.center, a, b) < o.radius {
                return Some((k, j));
            }
        }
    }
    None
}

/// The targets to replace for obstacle `j` hit in piece `p` (which runs from target `p-1` to
/// target `p`): an existing wrap of `j` next to the piece (to be refined), or the empty
/// range `p..p` (insert a new wrap).
fn group_around(targets: &[Target], p: usize, j: usize) -> (usize, usize) {
    let is_j = |i: usize| {
        targets
            .get(i)
            .is_some_and(|t| t.source == TargetSource::Obstacle(j))
    };
    let seed = if is_j(p) {
        Some(p)
    } else if p > 0 && is_j(p - 1) {
        Some(p - 1)
    } else {
        None
    };
    match seed {
        None => (p, p),
        Some(s) => {
            let mut lo = s;
            while lo > 0 && is_j(lo - 1) {
                lo -= 1;
            }
            let mut hi = s + 1;
            while is_j(hi) {
                hi += 1;
            }
            (lo, hi)
        }
    }
}

/// The plane of the wrap: an orthonormal pair `(b1, b2)` with `b1` along the nominal path at
/// its deepest point inside the ball and `b2` from the centre toward that point, so that
/// angle `pi/2` is the side the nominal path deviates least to.
fn wrap_plane(trajectory: &Trajectory, o: &Obstacle) -> (Vec<f64>, Vec<f64>) {
    let dim = trajectory.dim;
    let n = trajectory.len();
    // The deepest point of the polyline.
    let mut best = (f64::INFINITY, 0usize, vec![0.0; dim]);
    for k in 1..n {
        let a = trajectory.point(k - 1);
        let b = trajectory.point(k);
        let ab: Vec<f64> = a.iter().zip(b).map(|(a, b)| b - a).collect();
        let l2 = dot(&ab, &ab);
        let s = if l2 > 0.0 {
            (a.iter()
                .zip(&o.center)
                .zip(&ab)
                .map(|((a, c), d)| (c - a) * d)
                .sum::<f64>()
                / l2)
                .clamp(0.0, 1.0)
        } else {
            0.0
        };
        let q: Vec<f64> = a.iter().zip(&ab).map(|(a, d)| a + s * d).collect();
        let d = dist(&q, &o.center);
        if d < best.0 {
            best = (d, k, q);
        }
    }
    let k = best.1;
    let v: Vec<f64> = trajectory
        .point(k)
        .iter()
        .zip(trajectory.point(k - 1))
        .map(|(b, a)| b - a)
        .collect();
    let vn = norm(&v);
    let b1: Vec<f64> = if vn > 0.0 {
        v.iter().map(|x| x / vn).collect()
    } else {
        let mut e = vec![0.0; dim];
        e[0] = 1.0;
        e
    };
    let off: Vec<f64> = best.2.iter().zip(&o.center).map(|(q, c)| q - c).collect();
    let mut b2: Vec<f64> = {
        let s = dot(&off, &b1);
        off.iter().zip(&b1).map(|(o, b)| o - s * b).collect()
    };
    if norm(&b2) < 1e-9 * o.radius {
        // The path runs through the centre: turn left (2-D) or toward the axis least aligned
        // with the path (3-D).
        b2 = if dim == 2 {
            vec![-b1[1], b1[0]]
        } else {
            let axis = (0..dim)
                .min_by(|&a, &b| b1[a].abs().total_cmp(&b1[b].abs()))
                .unwrap_or(0);
            let mut e = vec![0.0; dim];
            e[axis] = 1.0;
            let s = dot(&e, &b1);
            e.iter().zip(&b1).map(|(e, b)| e - s * b).collect()
        };
    }
    let n2 = norm(&b2);
    let b2 = b2.iter().map(|x| x / n2).collect();
    (b1, b2)
}

/// Roots of a periodic function sampled at `n` angles, refined by bisection.
fn angle_roots(f: &dyn Fn(f64) -> f64, n: usize) -> Vec<f64> {
    let tau = std::f64::consts::TAU;
    let values: Vec<f64> = (0..n).map(|i| f(tau * i as f64 / n as f64)).collect();
    let mut roots = Vec::new();
    for i in 0..n {
        let (a, b) = (tau * i as f64 / n as f64, tau * (i + 1) as f64 / n as f64);
        let (fa, fb) = (values[i], values[(i + 1) % n]);
        if !(fa.is_finite() && fb.is_finite()) {
            continue;
        }
        if fa == 0.0 {
            roots.push(a);
            continue;
        }
        if fa * fb < 0.0 {
            let (mut lo, mut hi, mut flo) = (a, b, fa);
            for _ in 0..60 {
                let mid = 0.5 * (lo + hi);
                let fm = f(mid);
                if fm == 0.0 {
                    lo = mid;
                    hi = mid;
                    break;
                }
                if (fm < 0.0) == (flo < 0.0) {
                    lo = mid;
                    flo = fm;
                } else {
                    hi = mid;
                }
            }
            roots.push(0.5 * (lo + hi));
        }
    }
    roots
}

/// Solves eq. (14) on the inflated boundary and returns the wrap's via points (entry tangent,
/// arc points, exit tangent), or `None` if no tangent points exist on the circle.
fn plan_wrap(
    model: &dyn LatentMotion,
    trajectory: &Trajectory,
    o: &Obstacle,
    anchor_y: &[f64],
    next_y: &[f64],
    level: usize,
    options: &ObstacleOptions,
) -> Option<Vec<Vec<f64>>> {
    use std::f64::consts::{FRAC_PI_2, TAU};
    let dim = model.dim();
    let anchor_x = task(model, anchor_y);
    let next_x = task(model, next_y);
    // Inflate, but keep the anchor and the next target outside the inflated boundary.
    let margin = (options.margin * 2f64.powi(level as i32)).min(0.5);
    let room = |p: &[f64]| 0.5 * (dist(p, &o.center) - o.radius);
    let inflated = (o.radius * (1.0 + margin))
        .min(o.radius + room(&anchor_x))
        .min(o.radius + room(&next_x));
    if inflated <= o.radius {
        return None;
    }
    let (b1, b2) = wrap_plane(trajectory, o);
    let point = |theta: f64| -> Vec<f64> {
        let (s, c) = theta.sin_cos();
        (0..dim)
            .map(|i| o.center[i] + inflated * (c * b1[i] + s * b2[i]))
            .collect()
    };
    let eps = 1.0 - options.gamma;
    // eq. (14), generalised to the line toward `next_y` (exit) and from the anchor (entry).
    let tangency = |theta: f64, entry: bool| -> f64 {
        let x = point(theta);
        let y = latent(model, &x);
        let ahead: Vec<f64> = if entry {
            y.iter()
                .zip(anchor_y)
                .map(|(y, a)| y + eps * (y - a))
                .collect()
        } else {
            y.iter()
                .zip(next_y)
                .map(|(y, n)| y + eps * (n - y))
                .collect()
        };
        let xa = task(model, &ahead);
        let d: Vec<f64> = xa.iter().zip(&x).map(|(a, x)| a - x).collect();
        let nrm: Vec<f64> = x.iter().zip(&o.center).map(|(x, c)| x - c).collect();
        let dn = norm(&d);
        if dn == 0.0 {
            return 0.0;
        }
        dot(&d, &nrm) / (dn * inflated)
    };
    let samples = options.angle_samples;
    let entry = angle_roots(&|t| tangency(t, true), samples);
    let exit = angle_roots(&|t| tangency(t, false), samples);
    if entry.is_empty() || exit.is_empty() {
        return None;
    }
    let energy = |theta: f64| {
        let y = latent(model, &point(theta));
        0.5 * dot(&y, &y)
    };
    let anchor_energy = 0.5 * dot(anchor_y, anchor_y);
    // Angular distance from pi/2 to a root in direction `dir`, in (0, 2 pi].
    let along = |root: f64, dir: f64| -> f64 {
        let d = (dir * (root - FRAC_PI_2)).rem_euclid(TAU);
        if d == 0.0 { TAU } else { d }
    };
    let mut best: Option<(bool, f64, f64, f64)> = None; // (energy ok, total, q, p)
    for dir in [1.0, -1.0] {
        let q = entry
            .iter()
            .copied()
            .min_by(|a, b| along(*a, dir).total_cmp(&along(*b, dir)))?;
        let p = exit
            .iter()
            .copied()
            .min_by(|a, b| along(*a, -dir).total_cmp(&along(*b, -dir)))?;
        let total = along(q, dir) + along(p, -dir);
        if total >= TAU {
            continue;
        }
        let ok = energy(p) < anchor_energy && energy(q) < anchor_energy;
        let better = match best {
            None => true,
            Some((bok, btotal, _, _)) => (ok && !bok) || (ok == bok && total < btotal),
        };
        if better {
            best = Some((
                ok,
                total,
                FRAC_PI_2 + dir * along(q, dir),
                FRAC_PI_2 - dir * along(p, -dir),
            ));
        }
    }
    let (_, total, q, p) = best?;
    // Arc from q to p: consecutive chords on the inflated circle must stay outside the true
    // one (identity case: cos(step / 2) >= r / r'), with a safety factor.
    let chord_limit = 2.0 * (o.radius / inflated).acos() * 0.6;
    let step = (options.arc_step_rad / 2f64.powi(level as i32)).min(chord_limit);
    let pieces = (total / step).ceil().max(1.0) as usize;
    let dir = (p - q).signum();
    Some(
        (0..=pieces)
            .map(|i| point(q + dir * total * i as f64 / pieces as f64))
            .collect(),
    )
}
