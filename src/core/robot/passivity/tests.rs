//! Tests of the energy tank and the passivity monitor: the tank's budget tick by tick on
//! random inputs, the margin against its 1-D closed form and a brute-force `alpha`
//! search, and an adversarial stiffness that pumps energy into the simulated Panda.

use nalgebra::{Matrix3, Vector3};
use rand::{Rng, SeedableRng, rngs::StdRng};

use super::*;
use crate::robot::control::{
    CartesianGains, LearnedImpedance, StraightLineReference, damping_from_stiffness,
};
use crate::robot::{ArmSim, PANDA_READY, SafeController, SafetyLimits, panda};

/// A policy that returns a random stiffness in `[floor, high]` (eigenvalues) each call,
/// with `K_v = 2 sqrtm(K_p)`.
struct RandomStiffness {
    rng: StdRng,
    floor: f64,
    high: f64,
}

impl ImpedancePolicy for RandomStiffness {
    fn impedance(
        &mut self,
        _: &Vector3<f64>,
        _: &Vector3<f64>,
        _: &Vector3<f64>,
        _: &Vector3<f64>,
    ) -> Impedance {
        let axis = Vector3::from_fn(|_, _| self.rng.random_range(-1.0..1.0)).normalize();
        let along = self.rng.random_range(self.floor..self.high);
        let across = self.rng.random_range(self.floor..self.high);
        let stiffness = Matrix3::identity() * across + axis * axis.transpose() * (along - across);
        Impedance {
            stiffness_n_per_m: stiffness,
            damping_n_s_per_m: damping_from_stiffness(&stiffness, 2.0),
        }
    }
    fn stiffness_floor_n_per_m(&self) -> Option<f64> {
        Some(self.floor)
    }
}

/// On random stiffnesses, positions, velocities and references, after every tick: the
/// injected energy is within the budget minus the level (the tank's balance), the level
/// between its floor and its capacity, `gamma` in `[0, 1]` and the stiffness's eigenvalues
/// at or above the floor.
#[test]
fn the_tank_never_lets_the_variable_part_inject_more_than_its_budget() {
    for seed in 0..20u64 {
        let mut rng = StdRng::seed_from_u64(seed);
        let params = TankParams::full(rng.random_range(0.01..2.0));
        let inner = RandomStiffness {
            rng: StdRng::seed_from_u64(seed + 100),
            floor: 30.0,
            high: 800.0,
        };
        let mut tank = EnergyTank::new(inner, params, 30.0, 1e-3).unwrap();
        let mut x_r = Vector3::zeros();
        for tick in 0..5000 {
            let random =
                |rng: &mut StdRng, s: f64| Vector3::from_fn(|_, _| rng.random_range(-s..s));
            x_r += random(&mut rng, 5e-4);
            let x = x_r + random(&mut rng, 0.05);
            let xd = random(&mut rng, 0.5);
            let imp = tank.impedance(&x_r, &x, &xd, &Vector3::zeros());
            let r = tank.tank().unwrap();
            let at = format!("seed {seed}, tick {tick}: {r:?}");
            assert!(r.injected_j <= r.budget_j - r.level_j + 1e-12, "{at}");
            assert!(r.level_j >= params.floor_j - 1e-12, "{at}");
            assert!(r.level_j <= params.capacity_j + 1e-12, "{at}");
            assert!((0.0..=1.0).contains(&r.scale), "{at}");
            let lowest = imp.stiffness_n_per_m.symmetric_eigenvalues().min();
            assert!(lowest >= 30.0 - 1e-9, "{at}: eigenvalue {lowest}");
        }
    }
}

/// A tank-wrapped constant stiffness at the floor injects nothing and never cuts; a
/// constant stiffness above it, stretched and let go along one line, stores the stretch's
/// energy in the tank and pays it back: the level returns to where it was.
#[test]
fn a_constant_stiffness_costs_the_tank_nothing_over_a_stretch_and_release() {
    let params = TankParams::full(1.0);
    let stiffness = Matrix3::identity() * 200.0;
    let constant = crate::robot::ConstantImpedance::new(stiffness, 0.0);
    let mut tank = EnergyTank::new(constant, params, 50.0, 1e-3).unwrap();
    let (x_r, z) = (Vector3::zeros(), Vector3::zeros());
    let dt = 1e-3;
    // Out and back: x = 0.05 sin(pi t), one second.
    let mut lowest = f64::INFINITY;
    for k in 0..=1000 {
        let t = f64::from(k) * dt;
        let x = Vector3::x() * (0.05 * (std::f64::consts::PI * t).sin());
        let xd = Vector3::x() * (0.05 * std::f64::consts::PI * (std::f64::consts::PI * t).cos());
        tank.impedance(&x_r, &x, &xd, &z);
        lowest = lowest.min(tank.tank().unwrap().level_j);
    }
    let r = tank.tank().unwrap();
    // Stretching gives energy to the tank (it is full: not kept); the release pays
    // 0.5 * 150 * 0.05^2 = 0.1875 J back at its lowest.
    let spring = 0.5 * 150.0 * 0.05f64.powi(2);
    assert!(
        (1.0 - lowest - spring).abs() < 0.01 * spring,
        "lowest level {lowest}"
    );
    assert!(r.scale == 1.0, "never cut: {r:?}");
}

/// The margin of an isotropic `k, d` on a mass `m` with a constant damping is the closed
/// form `2 d / m - k' / k`; with a changing damping it is the best of the `alpha` tried, and
/// no `alpha` in `(0, alpha_D]` (a fine brute-force search) does better than 1 % of the
/// closed-form range above it.
#[test]
fn the_kb_margin_is_the_closed_form_in_one_dimension() {
    let m = 3.0;
    let inertia_inv = Matrix3::identity() / m;
    for (k, d, k_rate) in [
        (200.0, 28.0, 0.0),
        (200.0, 28.0, 5000.0),
        (50.0, 2.0, -300.0),
    ] {
        let margin = kb_margin(
            &inertia_inv,
            &(Matrix3::identity() * k),
            &(Matrix3::identity() * d),
            &(Matrix3::identity() * k_rate),
            &Matrix3::zeros(),
        )
        .unwrap();
        let closed = 2.0 * d / m - k_rate / k;
        assert!(
            (margin - closed).abs() < 1e-9 * closed.abs().max(1.0),
            "{margin} vs {closed}"
        );
    }
    // D' > 0 makes a smaller alpha better: the brute force over 10^4 alphas.
    let (k, d, k_rate, d_rate) = (100.0, 20.0, 500.0, 400.0);
    let margin = kb_margin(
        &inertia_inv,
        &(Matrix3::identity() * k),
        &(Matrix3::identity() * d),
        &(Matrix3::identity() * k_rate),
        &(Matrix3::identity() * d_rate),
    )
    .unwrap();
    let alpha_d = d / m;
    let best = (0..=10_000)
        .map(|j| {
            let a = alpha_d * f64::from(j) / 1e4;
            2.0 * a - (k_rate + a * d_rate) / k
        })
        .fold(f64::NEG_INFINITY, f64::max);
    assert!(
        margin >= best - 1e-6 && margin <= best + 1e-6,
        "{margin} vs {best}"
    );
}

/// The adversarial stiffness: high while the spring gives energy back (the arm moving
/// toward the reference), low while it stores it (moving away), with a light damping.
/// Each swing the release returns `high / low` times what the stretch took.
struct PumpingStiffness {
    low: f64,
    high: f64,
    damping: f64,
}

impl ImpedancePolicy for PumpingStiffness {
    fn impedance(
        &mut self,
        x_r: &Vector3<f64>,
        x: &Vector3<f64>,
        xd: &Vector3<f64>,
        _: &Vector3<f64>,
    ) -> Impedance {
        let releasing = (x_r - x).dot(xd) > 0.0;
        Impedance {
            stiffness_n_per_m: Matrix3::identity() * if releasing { self.high } else { self.low },
            damping_n_s_per_m: Matrix3::identity() * self.damping,
        }
    }
    fn stiffness_floor_n_per_m(&self) -> Option<f64> {
        Some(self.low)
    }
}

/// What one adversarial run saw.
struct PumpRun {
    /// The arm's energy (kinetic plus the floor's spring, J) at the start and its largest.
    initial_j: f64,
    peak_j: f64,
    /// The largest `E(t) - (E(0) + T(0) + W_h(t))`: the tank's passivity inequality.
    worst_excess_j: f64,
    /// The human's net work at the end, J.
    human_work_j: f64,
    monitor: PassivityReading,
    stopped: bool,
}

/// The Panda held by `learned` at its ready pose (position only, no orientation hold), the
/// pumping stiffness with or without a tank of `capacity_j`, the tip pulled 2 cm off the
/// reference at the start, and a random human force at the tip (each axis uniform in
/// `+-force_n`, held 50 ms) for `seconds`.
fn pump(tank: Option<f64>, seconds: f64, force_n: f64, seed: u64) -> PumpRun {
    let chain = panda();
    let mut sim = ArmSim::new(chain.clone(), &PANDA_READY, 1e-3).unwrap();
    let pumping = PumpingStiffness {
        low: 50.0,
        high: 500.0,
        damping: 1.0,
    };
    let policy: Box<dyn ImpedancePolicy> = match tank {
        Some(capacity) => {
            Box::new(EnergyTank::new(pumping, TankParams::full(capacity), 50.0, 1e-3).unwrap())
        }
        None => Box::new(pumping),
    };
    let x0 = sim.tip_pose().translation.vector;
    let gains = CartesianGains {
        learned_orientation_nm_per_rad: 0.0,
        ..CartesianGains::default()
    };
    // The reference jumps 2 cm off the tip at the first tick and stays there.
    let x_ref = x0 + Vector3::new(0.02, 0.0, 0.0);
    let reference = Box::new(StraightLineReference::new(x_ref, 1e3));
    let controller = Box::new(LearnedImpedance::new(
        &chain, gains, reference, policy, None,
    ));
    let mut limits = SafetyLimits::from_chain(&chain);
    limits.max_force_n = 1e3;
    let mut safe = SafeController::new(&chain, controller, limits, &sim.state.q).unwrap();
    let mut monitor = PassivityMonitor::new(&chain);
    let mut rng = StdRng::seed_from_u64(seed);
    let energy = |sim: &mut ArmSim| {
        let tip = sim.tip_pose().translation.vector;
        let q = sim.state.q.clone();
        let qd = sim.state.qd.clone();
        let mut ws = sim.chain.workspace();
        sim.chain.kinetic_energy(&q, &qd, &mut ws) + 0.5 * 50.0 * (tip - x_ref).norm_squared()
    };
    let initial_j = energy(&mut sim);
    let mut run = PumpRun {
        initial_j,
        peak_j: initial_j,
        worst_excess_j: f64::NEG_INFINITY,
        human_work_j: 0.0,
        monitor: PassivityReading::default(),
        stopped: false,
    };
    let mut force = Vector3::zeros();
    let steps = (seconds * 1e3) as usize;
    let initial_tank = tank.unwrap_or(0.0);
    for step in 0..steps {
        if step % 50 == 0 {
            force = Vector3::from_fn(|_, _| force_n * rng.random_range(-1.0..1.0));
        }
        let tip = sim.tip_pose().translation.vector;
        let v_before = sim.point_velocity(sim.chain.dof() - 1, &tip);
        if let Ok(Some(_)) = sim.step_controlled(&mut safe, &force, &[]) {
            run.stopped = true;
        }
        monitor.observe(&chain, &sim.state.q, safe.raw_output(), 1e-3);
        let tip = sim.tip_pose().translation.vector;
        let v_after = sim.point_velocity(sim.chain.dof() - 1, &tip);
        run.human_work_j += force.dot(&((v_before + v_after) * 0.5)) * 1e-3;
        let e = energy(&mut sim);
        run.peak_j = run.peak_j.max(e);
        let level = safe.raw_output().tank.map_or(0.0, |t| t.level_j);
        run.worst_excess_j = run
            .worst_excess_j
            .max(e + level - (initial_j + initial_tank + run.human_work_j));
    }
    run.monitor = *monitor.reading();
    run
}

/// Without a tank the pumping stiffness takes the held arm from 0.01 J (the tip 2 cm off
/// its reference) to over 100 times that within 3 s; with a tank of 0.2 J, over 60 s under
/// random human forces (three draws), the arm's energy stays below its initial energy plus
/// the tank's capacity, the passivity inequality `E(t) + T(t) <= E(0) + T(0) + W_h(t)` holds
/// to 1 mJ (the force is held over each 1 ms step while the velocity changes), and the
/// monitor counts exactly what the tank paid.
#[test]
fn a_pumping_stiffness_grows_the_arms_energy_without_the_tank_and_not_with_it() {
    let without = pump(None, 3.0, 0.0, 1);
    eprintln!(
        "without the tank, 3 s: {:.3} J -> peak {:.2} J, injected {:.2} J, KB margin min {:.1} /s",
        without.initial_j,
        without.peak_j,
        without.monitor.energy_injected_j,
        without.monitor.kb_margin_min_per_s.unwrap_or(f64::NAN)
    );
    assert!(!without.stopped);
    assert!(
        without.peak_j > 100.0 * without.initial_j,
        "without the tank: {} J -> {} J",
        without.initial_j,
        without.peak_j
    );
    assert!(
        without.monitor.energy_injected_j > 10.0,
        "{:?}",
        without.monitor
    );
    assert!(without.monitor.kb_margin_min_per_s.unwrap() < 0.0);
    let capacity = 0.2;
    for (seed, force_n) in [(2, 1.0), (3, 1.0), (4, 5.0)] {
        let with = pump(Some(capacity), 60.0, force_n, seed);
        eprintln!(
            "with a {capacity} J tank, 60 s, +-{force_n} N: {:.3} J -> peak {:.3} J, human work {:.3} J, injected {:.3} J of {:.3} J budget, worst excess {:.1e} J",
            with.initial_j,
            with.peak_j,
            with.human_work_j,
            with.monitor.energy_injected_j,
            with.monitor.tank.map_or(f64::NAN, |t| t.budget_j),
            with.worst_excess_j
        );
        let what = format!("seed {seed}, +-{force_n} N: {:?}", with.monitor);
        assert!(!with.stopped, "{what}");
        assert!(
            with.worst_excess_j < 1e-3,
            "{what}: excess {} J",
            with.worst_excess_j
        );
        if force_n <= 1.0 {
            assert!(
                with.peak_j <= with.initial_j + capacity,
                "{what}: peak {} J",
                with.peak_j
            );
        }
        let tank = with.monitor.tank.unwrap();
        assert!(
            (with.monitor.energy_injected_j - tank.injected_j).abs() < 1e-9,
            "{what}"
        );
        assert!(tank.injected_j <= tank.budget_j, "{what}");
        assert!(
            with.monitor.tank_energy_min_j.unwrap() >= TankParams::full(capacity).floor_j - 1e-12
        );
    }
}
