//! Benchmark harness: controller figures of merit.
//!
//! `cargo bench --bench controller` prints two tables:
//! - the controller tick of every controller behind the safety limiter on the 7-DoF
//!   Panda (the learned ones with the stand-in reference and a constant full stiffness),
//!   over states recorded from a closed-loop run: median, 99th percentile and worst tick,
//!   and the heap allocations per tick counted by this binary's global allocator;
//! - the headless arm simulation at 1 kHz as simulated time over wall time: the core
//!   (RK4 and semi-implicit Euler, learned controller, the TCP pressing on a plane), and
//!   the headless app (game engine + rapier contacts of every link, the robot plugin)
//!   with the carried box pressed onto the table.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use bevy::prelude::*;
use impedance_lfd::app::robot::RobotArm;
use impedance_lfd::app::state::RobotControl;
use impedance_lfd::app::{headless_app, prime_headless};
use impedance_lfd_core::recording::{SceneObstacle, TaskScene};
use impedance_lfd_core::robot::{
    ArmSim, CartesianGains, Chain, ConstantImpedance, ControlInput, ControllerKind, Integrator,
    LearnedParts, PANDA_READY, PenaltyContact, PlaneContact, SafeController, SafetyLimits,
    SphereModulation, StraightLineReference, build_controller, panda,
};
use impedance_lfd_core::skill::{PolicyOptions, Skill};
use nalgebra::{Matrix3, Vector3};

/// Counts every allocation (alloc, alloc_zeroed, realloc) of the process.
struct CountingAllocator;

static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

fn allocations() -> u64 {
    ALLOCATIONS.load(Ordering::Relaxed)
}

/// A full SPD stiffness (N/m) with off-diagonal terms, as the encoder-decoder produces.
fn stand_in_stiffness() -> Matrix3<f64> {
    Matrix3::new(400.0, 60.0, -30.0, 60.0, 300.0, 20.0, -30.0, 20.0, 500.0)
}

fn controller(
    kind: ControllerKind,
    chain: &Chain,
    x0: &Vector3<f64>,
    skill: Option<&Arc<Skill>>,
    gains: CartesianGains,
    policy: &PolicyOptions,
) -> SafeController {
    let goal = x0 + Vector3::new(0.0, 0.15, -0.05);
    let parts = match skill {
        // The shipped skill: its plan from the arm (through an obstacle at the midpoint
        // in learned-avoid) and its bounded encoder-decoder.
        Some(skill) => {
            let scene = TaskScene {
                start_m: (*x0).into(),
                goal_m: goal.into(),
                obstacles: vec![SceneObstacle {
                    center_m: ((x0 + goal) / 2.0 + Vector3::new(0.02, 0.0, 0.0)).into(),
                    radius_m: 0.03,
                    safety_radius_m: 0.05,
                }],
                via_points_m: Vec::new(),
            };
            let plan = skill
                .plan_points_from(&scene, *x0, kind == ControllerKind::LearnedAvoid)
                .expect("skill plan");
            skill.parts(&plan, *x0, policy).expect("skill parts")
        }
        None => LearnedParts {
            reference: Box::new(StraightLineReference::new(goal, 0.1)),
            policy: Box::new(ConstantImpedance::new(stand_in_stiffness(), 2.0)),
            modulation: Some(Box::new(SphereModulation::new((x0 + goal) / 2.0, 0.04))),
            max_force_n: None,
        },
    };
    let built = build_controller(kind, chain, gains, Some(parts)).expect("controller");
    let mut limits = SafetyLimits::from_chain(chain);
    limits.max_force_n = 30.0;
    SafeController::new(chain, built, limits, &PANDA_READY).expect("limiter")
}

/// Joint states and tip forces of a 2 s closed-loop learned run with a varying push.
fn recorded_states(chain: &Chain) -> Vec<(Vec<f64>, Vec<f64>, Vector3<f64>)> {
    let mut sim = ArmSim::new(chain.clone(), &PANDA_READY, 1e-3).expect("sim");
    let x0 = sim.tip_pose().translation.vector;
    let mut c = controller(
        ControllerKind::Learned,
        chain,
        &x0,
        None,
        CartesianGains::default(),
        &PolicyOptions::default(),
    );
    (0..2000)
        .map(|k| {
            let t = k as f64 * 1e-3;
            let push = Vector3::new(5.0 * (3.0 * t).sin(), 4.0 * (2.0 * t).cos(), -3.0);
            sim.step_controlled(&mut c, &push, &[]).expect("step");
            (sim.state.q.clone(), sim.state.qd.clone(), push)
        })
        .collect()
}

struct TickFigures {
    median_us: f64,
    p99_us: f64,
    max_us: f64,
    allocations_per_tick: f64,
    clips: u64,
}

fn bench_tick(
    kind: ControllerKind,
    chain: &Chain,
    states: &[(Vec<f64>, Vec<f64>, Vector3<f64>)],
    skill: Option<&Arc<Skill>>,
    gains: CartesianGains,
    policy: &PolicyOptions,
) -> TickFigures {
    let mut ws = chain.workspace();
    let x0 = chain.kinematics(&PANDA_READY, &mut ws).translation.vector;
    let mut c = controller(kind, chain, &x0, skill, gains, policy);
    let ticks = 50_000usize;
    let mut times = Vec::with_capacity(ticks);
    let tick = |c: &mut SafeController, k: usize| {
        let (q, qd, f) = &states[k % states.len()];
        let input = ControlInput {
            time_s: k as f64 * 1e-3,
            dt_s: 1e-3,
            q,
            qd,
            f_ext_n: *f,
        };
        // A clip is reported, not an error; only a safe stop is.
        c.tick(chain, &input).map(|t| t[0]).unwrap_or(0.0)
    };
    let mut sink = 0.0;
    for k in 0..5000 {
        sink += tick(&mut c, k);
    }
    let before = allocations();
    for k in 0..ticks {
        let start = Instant::now();
        sink += tick(&mut c, k);
        times.push(start.elapsed().as_secs_f64() * 1e6);
    }
    let allocated = allocations() - before;
    std::hint::black_box(sink);
    times.sort_by(f64::total_cmp);
    TickFigures {
        median_us: times[ticks / 2],
        p99_us: times[ticks * 99 / 100],
        max_us: times[ticks - 1],
        allocations_per_tick: allocated as f64 / ticks as f64,
        clips: c.stats().total(),
    }
}

/// Simulated seconds per wall second of the core arm simulation: learned controller,
/// the TCP pulled 2 cm into a plane by the reference (contact from `t = 0.5 s`).
fn core_sim_speed(integrator: Integrator) -> (f64, usize) {
    let chain = panda();
    let mut sim = ArmSim::new(chain.clone(), &PANDA_READY, 1e-3).expect("sim");
    sim.integrator = integrator;
    let x0 = sim.tip_pose().translation.vector;
    let goal = x0 + Vector3::new(0.0, 0.0, -0.07);
    let parts = LearnedParts {
        reference: Box::new(StraightLineReference::new(goal, 0.1)),
        policy: Box::new(ConstantImpedance::new(stand_in_stiffness(), 2.0)),
        modulation: None,
        max_force_n: None,
    };
    let built = build_controller(
        ControllerKind::Learned,
        &chain,
        CartesianGains::default(),
        Some(parts),
    )
    .unwrap();
    let mut c = SafeController::new(
        &chain,
        built,
        SafetyLimits::from_chain(&chain),
        &PANDA_READY,
    )
    .unwrap();
    let plane = PlaneContact {
        height_m: x0.z - 0.05,
        model: PenaltyContact::default(),
    };
    let n = chain.dof();
    let steps = 10_000;
    let mut wrenches = Vec::with_capacity(4);
    let mut contact_steps = 0;
    let start = Instant::now();
    for _ in 0..steps {
        let tip = sim.tip_pose().translation.vector;
        let v = sim.point_velocity(n - 1, &tip);
        wrenches.clear();
        wrenches.extend(plane.wrench(n - 1, tip, &v));
        contact_steps += wrenches.len();
        sim.step_controlled(&mut c, &Vector3::zeros(), &wrenches)
            .expect("step");
    }
    let wall = start.elapsed().as_secs_f64();
    (steps as f64 * 1e-3 / wall, contact_steps)
}

/// Simulated seconds per wall second of the headless app: the fixed controller pulls
/// the carried box onto the table, 10 s at 1 kHz, 100 physics steps per update. Also the
/// wall time of each update (0.1 s simulated).
fn app_sim_speed() -> (f64, usize, Vec<f64>) {
    let mut app = headless_app(100);
    prime_headless(&mut app);
    let start_tip = app.world_mut().resource_mut::<RobotArm>().tip_world();
    *app.world_mut().resource_mut::<RobotControl>() = RobotControl {
        kind: ControllerKind::Fixed,
        target_world: Some(Vec3::new(start_tip.x, -0.03, start_tip.z)),
        ..RobotControl::default()
    };
    let updates = 100;
    let mut contact_steps = 0;
    let mut update_wall_s = Vec::with_capacity(updates);
    let start = Instant::now();
    for _ in 0..updates {
        let update_start = Instant::now();
        app.update();
        update_wall_s.push(update_start.elapsed().as_secs_f64());
        contact_steps += usize::from(app.world().resource::<RobotArm>().contact_points > 0);
    }
    let wall = start.elapsed().as_secs_f64();
    (
        updates as f64 * 0.1 / wall,
        contact_steps * 100,
        update_wall_s,
    )
}

/// The controller-tick rows: every controller on the stand-ins, the learned ones on the
/// shipped skill (with its tank; the gripper free; without the tank).
fn print_tick_rows(chain: &Chain, states: &[(Vec<f64>, Vec<f64>, Vector3<f64>)]) {
    let skill = Arc::new(
        Skill::load(&impedance_lfd::assets_dir().join("skills").join("transport"))
            .expect("the shipped skill"),
    );
    // The orientation hold (`orientation_hold_nm_per_rad`, on by default) adds a CRBA, a
    // Cholesky factorisation and four solves per tick; the `free` row turns it off. The
    // skill's rows run its energy tank (on by default); the last row turns it off.
    let free_hand = CartesianGains {
        learned_orientation_nm_per_rad: 0.0,
        ..CartesianGains::default()
    };
    let with_tank = PolicyOptions::default();
    let without_tank = PolicyOptions {
        energy_tank: false,
        ..with_tank
    };
    let runs = ControllerKind::ALL
        .into_iter()
        .map(|kind| {
            (
                kind.name().to_owned(),
                kind,
                None,
                CartesianGains::default(),
                with_tank,
            )
        })
        .chain(
            [ControllerKind::Learned, ControllerKind::LearnedAvoid].map(|kind| {
                (
                    format!("{} (skill)", kind.name()),
                    kind,
                    Some(&skill),
                    CartesianGains::default(),
                    with_tank,
                )
            }),
        )
        .chain([
            (
                "learned (skill, free)".to_owned(),
                ControllerKind::Learned,
                Some(&skill),
                free_hand,
                with_tank,
            ),
            (
                "learned (skill, no tank)".to_owned(),
                ControllerKind::Learned,
                Some(&skill),
                CartesianGains::default(),
                without_tank,
            ),
        ]);
    for (name, kind, skill, gains, policy) in runs {
        let f = bench_tick(kind, chain, states, skill, gains, &policy);
        println!(
            "{:<22} {:>11.3} {:>9.3} {:>9.2} {:>13.4} {:>8}",
            name, f.median_us, f.p99_us, f.max_us, f.allocations_per_tick, f.clips
        );
    }
}

fn main() {
    // `cargo bench --bench controller -- app` runs only the headless-app figure (to profile it).
    if std::env::args().skip(1).any(|a| a == "app") {
        let (speed, contacts, mut updates) = app_sim_speed();
        updates.sort_by(f64::total_cmp);
        let ms = |i: usize| updates[i] * 1e3;
        println!(
            "headless app: {speed:.1} x real time, {contacts} contact steps; update ms min {:.2} median {:.2} p90 {:.2} max {:.2}",
            ms(0),
            ms(updates.len() / 2),
            ms(updates.len() * 9 / 10),
            ms(updates.len() - 1)
        );
        return;
    }
    let chain = panda();
    let states = recorded_states(&chain);
    println!(
        "controller tick, 7-DoF Panda, safety limiter included, 50000 ticks over recorded states"
    );
    println!(
        "{:<22} {:>11} {:>9} {:>9} {:>13} {:>8}",
        "controller", "median_us", "p99_us", "max_us", "allocs/tick", "clips"
    );
    print_tick_rows(&chain, &states);
    // This 2-core VM's speed varies by up to 1.5x between runs a second apart (the same
    // binary gave 120-200x for the core RK4 run), so each figure is the median of
    // `REPEATS` runs, with the slowest and fastest beside it.
    const REPEATS: usize = 7;
    println!(
        "\nheadless arm simulation at 1 kHz (10 s simulated), contact included; x real time over {REPEATS} runs"
    );
    println!(
        "{:<46} {:>8} {:>8} {:>8} {:>14}",
        "run", "median", "slowest", "fastest", "contact steps"
    );
    let row = |name: &str, mut speeds: Vec<f64>, contacts: usize| {
        speeds.sort_by(f64::total_cmp);
        println!(
            "{name:<46} {:>8.0} {:>8.0} {:>8.0} {contacts:>14}",
            speeds[speeds.len() / 2],
            speeds[0],
            speeds[speeds.len() - 1]
        );
    };
    for (name, integrator) in [
        ("core RK4 + learned + plane contact", Integrator::Rk4),
        (
            "core semi-implicit Euler + learned + plane",
            Integrator::SemiImplicitEuler,
        ),
    ] {
        let runs: Vec<(f64, usize)> = (0..REPEATS).map(|_| core_sim_speed(integrator)).collect();
        row(name, runs.iter().map(|r| r.0).collect(), runs[0].1);
    }
    let runs: Vec<(f64, usize, Vec<f64>)> = (0..REPEATS).map(|_| app_sim_speed()).collect();
    row(
        "headless app: engine + rapier + robot (fixed)",
        runs.iter().map(|r| r.0).collect(),
        runs[0].1,
    );
}
