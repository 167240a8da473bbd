//! `sim --headless --randomised N`: N co-manipulation runs of the transport drawn at random
//! (the partner's pace and arm, the start and the goal, an obstacle or none), each in
//! zero-gravity, learned and (with an obstacle) learned-avoid, summarised together: the
//! energy the variable stiffness injected against the tank's budget, the safety stops, and
//! the effort ordering of the co-manipulation targets.

use rand::{Rng, SeedableRng, rngs::StdRng};
use serde::Serialize;

use impedance_lfd_core::recording::{SceneObstacle, transport_scene};
use impedance_lfd_core::robot::ControllerKind;

use super::output::{Table, print_json};
use super::sim::{RunSetup, RunSummary, Scenario, run_mode};

/// The draws: the partner walks at 0.08-0.25 m/s with an arm of 80-300 N/m (the
/// co-manipulation issue's five styles span this), damping 10-40 N s/m; start and goal each
/// move up to 5 cm per axis (behaviour 4 moves them 10 cm); half the runs get the shipped
/// obstacle (radius 4 cm, safety 7 cm) near the middle of the way, up to 3 cm off along x
/// and 2 cm along z.
const SPEED_M_PER_S: (f64, f64) = (0.08, 0.25);
const ARM_STIFFNESS_N_PER_M: (f64, f64) = (80.0, 300.0);
const ARM_DAMPING_N_S_PER_M: (f64, f64) = (10.0, 40.0);
const END_SHIFT_M: f64 = 0.05;
const OBSTACLE_SHIFT_M: [f64; 3] = [0.03, 0.0, 0.02];
const OBSTACLE_OFFSET_X_M: f64 = 0.02;

/// The `i`-th randomised scenario of `seed`.
fn draw_scenario(rng: &mut StdRng, i: usize) -> Scenario {
    let mut scenario = Scenario::transport();
    scenario.name = format!("random-{i:03}");
    let mut shift = |p: &mut [f64; 3]| {
        for v in p.iter_mut() {
            *v += rng.random_range(-END_SHIFT_M..=END_SHIFT_M);
        }
    };
    let mut scene = transport_scene();
    scene.obstacles.clear();
    shift(&mut scene.start_m);
    shift(&mut scene.goal_m);
    scenario.speed_m_per_s = rng.random_range(SPEED_M_PER_S.0..=SPEED_M_PER_S.1);
    scenario.human_stiffness_n_per_m =
        rng.random_range(ARM_STIFFNESS_N_PER_M.0..=ARM_STIFFNESS_N_PER_M.1);
    scenario.human_damping_n_s_per_m =
        rng.random_range(ARM_DAMPING_N_S_PER_M.0..=ARM_DAMPING_N_S_PER_M.1);
    scenario.modes = vec!["zero-gravity".into(), "learned".into()];
    if rng.random_bool(0.5) {
        let middle: [f64; 3] = std::array::from_fn(|a| 0.5 * (scene.start_m[a] + scene.goal_m[a]));
        let mut center = middle;
        center[0] += OBSTACLE_OFFSET_X_M;
        for (c, s) in center.iter_mut().zip(OBSTACLE_SHIFT_M) {
            *c += rng.random_range(-s..=s);
        }
        scene.obstacles = vec![SceneObstacle {
            center_m: center,
            radius_m: 0.04,
            safety_radius_m: 0.07,
        }];
        scenario.modes.push("learned-avoid".into());
    }
    scenario.scene = scene;
    scenario
}

/// One randomised scenario and its runs.
#[derive(Debug, Serialize)]
struct RandomRun {
    scenario: Scenario,
    runs: Vec<RunSummary>,
}

/// What the randomised runs add up to.
#[derive(Debug, Default, Serialize)]
struct RandomTotals {
    scenarios: usize,
    runs: usize,
    /// Runs of a mode with a variable stiffness and a tank, and how many of them injected
    /// more than the tank's budget; the largest injected share of the budget.
    tank_runs: usize,
    over_budget: usize,
    injected_share_max: f64,
    safety_stops: usize,
    /// Scenarios without an obstacle where zero-gravity's effort exceeds learned's, of
    /// how many; with one, where zero-gravity > learned-avoid <= learned, and each half of
    /// that alone.
    ordered_without_obstacle: usize,
    without_obstacle: usize,
    ordered_with_obstacle: usize,
    avoid_below_zero_gravity: usize,
    avoid_at_most_learned: usize,
    with_obstacle: usize,
    /// Learned runs ending within 1 cm of the goal, of the learned runs.
    learned_at_goal: usize,
    learned_runs: usize,
}

impl RandomTotals {
    fn add(&mut self, run: &RandomRun) {
        self.scenarios += 1;
        self.runs += run.runs.len();
        let effort = |mode: ControllerKind| {
            run.runs
                .iter()
                .find(|r| r.mode == mode.name())
                .map(|r| r.effort_ns)
        };
        for r in &run.runs {
            self.safety_stops += usize::from(r.safety_stop.is_some());
            if let (Some(injected), Some(budget)) = (r.energy_injected_j, r.tank_budget_j) {
                self.tank_runs += 1;
                self.over_budget += usize::from(injected > budget);
                self.injected_share_max = self.injected_share_max.max(injected / budget);
            }
            if r.mode != ControllerKind::ZeroGravity.name() {
                self.learned_runs += 1;
                self.learned_at_goal += usize::from(r.final_goal_distance_m < 0.01);
            }
        }
        let (zero_gravity, learned) = (
            effort(ControllerKind::ZeroGravity),
            effort(ControllerKind::Learned),
        );
        match (zero_gravity, learned, effort(ControllerKind::LearnedAvoid)) {
            (Some(z), Some(l), Some(a)) => {
                self.with_obstacle += 1;
                self.ordered_with_obstacle += usize::from(z > a && a <= l);
                self.avoid_below_zero_gravity += usize::from(z > a);
                self.avoid_at_most_learned += usize::from(a <= l);
            }
            (Some(z), Some(l), None) => {
                self.without_obstacle += 1;
                self.ordered_without_obstacle += usize::from(z > l);
            }
            _ => {}
        }
    }
}

/// The `count` randomised scenarios of `seed` (the same for the same seed).
pub fn draw_scenarios(count: usize, seed: u64) -> Vec<Scenario> {
    let mut rng = StdRng::seed_from_u64(seed);
    (0..count).map(|i| draw_scenario(&mut rng, i)).collect()
}

/// Runs the randomised `scenarios` (drawn from `seed`) with `setup`, prints their table (or
/// JSON) and the totals.
pub fn run(
    scenarios: Vec<Scenario>,
    seed: u64,
    setup: &RunSetup<'_>,
    json: bool,
) -> anyhow::Result<()> {
    let mut totals = RandomTotals::default();
    let mut all = Vec::with_capacity(scenarios.len());
    for (i, scenario) in scenarios.into_iter().enumerate() {
        let mut runs = Vec::with_capacity(scenario.modes.len());
        for mode in &scenario.modes {
            let kind: ControllerKind = mode.parse().map_err(|e| anyhow::anyhow!("{e}"))?;
            runs.push(run_mode(&scenario, kind, setup)?);
        }
        let run = RandomRun { scenario, runs };
        totals.add(&run);
        all.push(run);
        if super::interrupted() {
            anyhow::bail!("interrupted after {} scenarios", i + 1);
        }
    }
    if json {
        return print_json(
            &serde_json::json!({ "seed": seed, "scenarios": all, "totals": totals }),
        );
    }
    let mut table = Table::new([
        "scenario",
        "mode",
        "effort_ns",
        "goal_dist_m",
        "injected_J",
        "budget_J",
        "tank_min_J",
        "stop",
    ]);
    let or_dash = |v: Option<f64>, digits: usize| v.map_or("-".into(), |v| format!("{v:.digits$}"));
    for run in &all {
        for r in &run.runs {
            table.row(vec![
                run.scenario.name.clone(),
                r.mode.clone(),
                format!("{:.3}", r.effort_ns),
                format!("{:.4}", r.final_goal_distance_m),
                or_dash(r.energy_injected_j, 4),
                or_dash(r.tank_budget_j, 3),
                or_dash(r.tank_energy_min_j, 3),
                r.safety_stop.clone().unwrap_or_else(|| "-".into()),
            ]);
        }
    }
    table.print();
    let t = &totals;
    println!(
        "{} scenarios (seed {seed}), {} runs: {} with a tank, {} over budget (largest share {:.3}); {} safety stops; ordering zero-gravity > learned {}/{} without an obstacle, zero-gravity > learned-avoid <= learned {}/{} with one (zero-gravity > learned-avoid {}, learned-avoid <= learned {}); learned runs at the goal (< 1 cm) {}/{}",
        t.scenarios,
        t.runs,
        t.tank_runs,
        t.over_budget,
        t.injected_share_max,
        t.safety_stops,
        t.ordered_without_obstacle,
        t.without_obstacle,
        t.ordered_with_obstacle,
        t.with_obstacle,
        t.avoid_below_zero_gravity,
        t.avoid_at_most_learned,
        t.learned_at_goal,
        t.learned_runs,
    );
    Ok(())
}
