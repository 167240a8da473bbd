//! Checks that a set of recordings, such as hand takes, teaches one task before a skill is
//! trained on them, and names the take that does not: one that ends elsewhere, moves
//! another way, covers a very different distance, turns back, or was recorded without
//! the partner's push the others have. Takes may differ in pace, pause, wobble and
//! overshoot; these are what hand data look like, and training copes with them.
//!
//! Each take is compared with the *others* (their component-wise median), so one bad take
//! cannot hide by pulling the reference toward itself. With two takes there is no
//! majority; a disagreement then names both.

use nalgebra::Vector3;

/// A recording cut to its motion (base frame, m; s; N).
#[derive(Debug, Clone, Copy)]
pub struct Take<'a> {
    pub name: &'a str,
    pub x: &'a [Vector3<f64>],
    pub f_e: &'a [Vector3<f64>],
}

/// Ends further apart than this do not finish the same task, m (the shipped demos start
/// on a 5 cm circle and all end within a few mm of the goal).
pub const END_SPREAD_M: f64 = 0.05;
/// Start-to-end directions further apart than this, degrees.
pub const MAX_TURN_DEG: f64 = 45.0;
/// Start-to-end distances more than this ratio apart.
pub const MAX_LENGTH_RATIO: f64 = 2.0;
/// A take turning back toward its start by more than this fraction of its length (an
/// overshoot of the goal and back is a few cm; this is not).
pub const MAX_BACKTRACK_FRACTION: f64 = 0.3;
/// A partner's push above this counts as one, N.
pub const PUSH_N: f64 = 0.5;

/// An inconsistent take: its name and why.
#[derive(Debug, Clone, PartialEq)]
pub struct Inconsistency {
    pub name: String,
    pub reason: String,
}

fn median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    let n = values.len();
    if n % 2 == 1 {
        values[n / 2]
    } else {
        0.5 * (values[n / 2 - 1] + values[n / 2])
    }
}

fn median_point(points: impl Iterator<Item = Vector3<f64>> + Clone) -> Vector3<f64> {
    Vector3::from_fn(|i, _| median(points.clone().map(|p| p[i]).collect()))
}

fn cm(m: f64) -> String {
    format!("{:.1} cm", m * 100.0)
}

/// The first inconsistency among `takes`, worst first within each kind of check.
pub fn check_takes(takes: &[Take<'_>]) -> Result<(), Inconsistency> {
    for take in takes {
        check_no_turning_back(take)?;
    }
    if takes.len() < 2 {
        return Ok(());
    }
    let others = Others { takes };
    others.check_ends()?;
    others.check_moves()?;
    others.check_pushes()
}

/// Within one take: turning back toward its start.
fn check_no_turning_back(take: &Take<'_>) -> Result<(), Inconsistency> {
    let (start, end) = (take.x[0], take.x[take.x.len() - 1]);
    let length = (end - start).norm();
    let Some(along) = (end - start).try_normalize(1e-9) else {
        return Err(Inconsistency {
            name: take.name.into(),
            reason: "ends where it starts".into(),
        });
    };
    let (mut best, mut back) = (0.0f64, 0.0f64);
    for p in take.x {
        let s = (p - start).dot(&along);
        best = best.max(s);
        back = back.max(best - s);
    }
    if back > MAX_BACKTRACK_FRACTION * length.max(best) {
        return Err(Inconsistency {
            name: take.name.into(),
            reason: format!(
                "turns back toward its start by {} of its {} (more than {:.0} %): a take \
                 must move from the start to the goal",
                cm(back),
                cm(length),
                MAX_BACKTRACK_FRACTION * 100.0
            ),
        });
    }
    Ok(())
}

/// Two takes or more, each compared with the others.
struct Others<'t, 'a> {
    takes: &'t [Take<'a>],
}

impl Others<'_, '_> {
    /// Take `i`'s name; with two takes there is no majority, so both are named.
    fn name_of(&self, i: usize) -> String {
        if self.takes.len() == 2 {
            format!("{} (or {})", self.takes[i].name, self.takes[1 - i].name)
        } else {
            self.takes[i].name.to_owned()
        }
    }

    /// The component-wise median of `of` over the takes but `i`.
    fn median_of_others(
        &self,
        i: usize,
        of: impl Fn(&Take<'_>) -> Vector3<f64> + Clone,
    ) -> Vector3<f64> {
        let others = self
            .takes
            .iter()
            .enumerate()
            .filter(move |(j, _)| *j != i)
            .map(|(_, t)| t);
        median_point(others.map(of))
    }

    /// The take with the largest `score`, and the score.
    fn worst(&self, score: &dyn Fn(usize) -> f64) -> (usize, f64) {
        (0..self.takes.len())
            .map(|i| (i, score(i)))
            .max_by(|a, b| a.1.total_cmp(&b.1))
            .expect("two takes or more")
    }

    fn n_others(&self) -> usize {
        self.takes.len() - 1
    }

    /// Where they end.
    fn check_ends(&self) -> Result<(), Inconsistency> {
        let end = |t: &Take<'_>| t.x[t.x.len() - 1];
        let end_gap = |i: usize| (end(&self.takes[i]) - self.median_of_others(i, end)).norm();
        let (i, gap) = self.worst(&end_gap);
        if gap > END_SPREAD_M {
            let m = self.median_of_others(i, end);
            return Err(Inconsistency {
                name: self.name_of(i),
                reason: format!(
                    "ends {} from where the other {} end (their median end ({:.3}, {:.3}, \
                     {:.3}) m; more than {} apart is another task): leave it out or record it \
                     again",
                    cm(gap),
                    self.n_others(),
                    m.x,
                    m.y,
                    m.z,
                    cm(END_SPREAD_M)
                ),
            });
        }
        Ok(())
    }

    /// Which way they move, and how far.
    fn check_moves(&self) -> Result<(), Inconsistency> {
        let n_others = self.n_others();
        let motion = |t: &Take<'_>| t.x[t.x.len() - 1] - t.x[0];
        let moves: Vec<Vector3<f64>> = self.takes.iter().map(motion).collect();
        let median_move = |i: usize| self.median_of_others(i, motion);
        let turn = |i: usize| moves[i].angle(&median_move(i)).to_degrees().max(0.0);
        let (i, angle) = self.worst(&turn);
        if angle > MAX_TURN_DEG {
            return Err(Inconsistency {
                name: self.name_of(i),
                reason: format!(
                    "moves {angle:.0} degrees away from the direction the other {n_others} move \
                     in (more than {MAX_TURN_DEG:.0}): leave it out or record it again"
                ),
            });
        }
        let ratio = |i: usize| {
            let r = moves[i].norm() / median_move(i).norm().max(1e-9);
            r.max(1.0 / r.max(1e-9))
        };
        let (i, r) = self.worst(&ratio);
        if r > MAX_LENGTH_RATIO {
            return Err(Inconsistency {
                name: self.name_of(i),
                reason: format!(
                    "covers {} from start to end where the other {n_others} cover {} (more \
                     than x{MAX_LENGTH_RATIO:.0} apart): leave it out or record it again",
                    cm(moves[i].norm()),
                    cm(median_move(i).norm())
                ),
            });
        }
        Ok(())
    }

    /// The partner's push: all takes with one or all without.
    fn check_pushes(&self) -> Result<(), Inconsistency> {
        let takes = self.takes;
        let pushed: Vec<bool> = takes
            .iter()
            .map(|t| t.f_e.iter().any(|f| f.norm() > PUSH_N))
            .collect();
        let with = pushed.iter().filter(|p| **p).count();
        if with != 0 && with != takes.len() {
            let odd_one_is_pushed = with * 2 < takes.len();
            let i = pushed
                .iter()
                .position(|p| *p == odd_one_is_pushed)
                .expect("a take of the minority");
            let how = if odd_one_is_pushed {
                "has a partner pushing the object and the others have none"
            } else {
                "has no partner pushing the object (|f_e| never above 0.5 N) while the others do"
            };
            return Err(Inconsistency {
                name: self.name_of(i),
                reason: format!(
                    "{how}: the skill learns how the robot follows the partner's push, so record \
                     every take the same way (H in the window gives a virtual partner)"
                ),
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A take's positions and partner forces.
    type TakeLine = (Vec<Vector3<f64>>, Vec<Vector3<f64>>);

    /// A straight take from `start` to `end` in 100 samples, pushed with `push` N.
    fn line(start: [f64; 3], end: [f64; 3], push: f64) -> TakeLine {
        let (a, b) = (Vector3::from(start), Vector3::from(end));
        let x = (0..100).map(|k| a + (b - a) * (k as f64 / 99.0)).collect();
        (x, vec![Vector3::new(0.0, push, 0.0); 100])
    }

    fn check(lines: &[TakeLine]) -> Result<(), Inconsistency> {
        let names: Vec<String> = (0..lines.len()).map(|i| format!("take-{i}")).collect();
        let takes: Vec<Take<'_>> = lines
            .iter()
            .zip(&names)
            .map(|((x, f_e), name)| Take { name, x, f_e })
            .collect();
        check_takes(&takes)
    }

    #[test]
    fn consistent_takes_pass_and_each_kind_of_bad_take_is_named() {
        let good = |dx: f64| line([0.4 + dx, -0.3, 0.2], [0.4, 0.3, 0.2], 2.0);
        let base = vec![good(0.0), good(0.03), good(-0.03)];
        assert_eq!(check(&base), Ok(()));
        // Ends 15 cm beside the others' goal.
        let mut set = base.clone();
        set.push(line([0.4, -0.3, 0.2], [0.55, 0.3, 0.2], 2.0));
        let e = check(&set).unwrap_err();
        assert_eq!(e.name, "take-3");
        assert!(e.reason.contains("ends 15.0 cm"), "{}", e.reason);
        // Ends at the goal but comes from the other side.
        let mut set = base.clone();
        set.push(line([0.4, 0.9, 0.2], [0.4, 0.3, 0.2], 2.0));
        let e = check(&set).unwrap_err();
        assert_eq!(e.name, "take-3");
        assert!(e.reason.contains("degrees"), "{}", e.reason);
        // Starts 3x closer.
        let mut set = base.clone();
        set.push(line([0.4, 0.1, 0.2], [0.4, 0.3, 0.2], 2.0));
        let e = check(&set).unwrap_err();
        assert!(e.reason.contains("covers 20.0 cm"), "{}", e.reason);
        // No partner.
        let mut set = base.clone();
        set.push(line([0.4, -0.3, 0.2], [0.4, 0.3, 0.2], 0.0));
        let e = check(&set).unwrap_err();
        assert_eq!(e.name, "take-3");
        assert!(e.reason.contains("no partner"), "{}", e.reason);
        // Turning back half way.
        let (mut x, f) = good(0.0);
        let back: Vec<Vector3<f64>> = x.iter().rev().take(50).copied().collect();
        x.extend(back);
        x.extend(line([0.4, -0.0, 0.2], [0.4, 0.3, 0.2], 2.0).0);
        let f = vec![f[0]; x.len()];
        let mut set = base.clone();
        set.push((x, f));
        let e = check(&set).unwrap_err();
        assert!(e.reason.contains("turns back"), "{}", e.reason);
        // An overshoot of 3 cm and back is a hand take, not a bad one.
        let (mut x, f) = good(0.0);
        x.extend(line([0.4, 0.3, 0.2], [0.4, 0.33, 0.2], 2.0).0);
        x.extend(line([0.4, 0.33, 0.2], [0.4, 0.3, 0.2], 2.0).0);
        let f = vec![f[0]; x.len()];
        let mut set = base.clone();
        set.push((x, f));
        assert_eq!(check(&set), Ok(()));
        // Two takes that disagree: both are named.
        let pair = vec![good(0.0), line([0.4, -0.3, 0.2], [0.55, 0.3, 0.2], 2.0)];
        let e = check(&pair).unwrap_err();
        assert!(
            e.name.contains("take-0") && e.name.contains("take-1"),
            "{}",
            e.name
        );
    }
}
