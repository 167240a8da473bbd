//! `impedance-lfd robot inspect|simulate`: kinematics and dynamics of a URDF chain, and
//! a headless closed-loop run of a controller behind the safety limiter.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::Subcommand;
use nalgebra::{DMatrix, Matrix3, Vector3};
use serde::Serialize;

use impedance_lfd_core::robot::{
    ArmSim, CartesianGains, Chain, ConstantImpedance, ControllerKind, InertiaPolicy, Integrator,
    LearnedParts, SafeController, SafetyLimits, SphereModulation, StraightLineReference,
    UrdfOptions, build_controller, default_ready_pose,
};

use super::output::{Table, print_json};

#[derive(Debug, Subcommand)]
pub enum RobotCommand {
    /// Print the end-effector pose, geometric Jacobian, mass matrix M(q) and gravity
    /// torques g(q) of the chain from the root to the tip, in the URDF's frames and SI
    /// units, gravity along -z of the root.
    Inspect {
        #[command(flatten)]
        robot: RobotArgs,
        /// Comma-separated values of the chain's revolute/prismatic joints, root to tip
        /// (rad / m; default all zero).
        #[arg(long, allow_hyphen_values = true, value_name = "q1,..,qn")]
        q: Option<String>,
        /// Print JSON: {"ee_position", "ee_quaternion_xyzw", "jacobian" (6 rows, linear
        /// then angular), "mass_matrix", "gravity_torques", ...}.
        #[arg(long)]
        json: bool,
    },
    /// Run a controller (behind the safety limiter) on the simulated arm at 1 kHz with a
    /// constant push at the tip, and report where the arm went, the clips and the speed.
    /// `learned` / `learned-avoid` use the stand-in reference (a straight line to
    /// --goal-offset) and a constant 300 N/m stiffness until the learned parts are in.
    Simulate {
        #[command(flatten)]
        robot: RobotArgs,
        /// Start joint values (default: the arm's ready pose: the Panda's for a Panda, else
        /// the tip pointing down above (0.45, 0, 0.35) m; zeros if it cannot get there).
        #[arg(long, allow_hyphen_values = true, value_name = "q1,..,qn")]
        q: Option<String>,
        /// zero-gravity, fixed, learned or learned-avoid.
        #[arg(long, default_value = "zero-gravity")]
        controller: String,
        /// Simulated time (s).
        #[arg(long, default_value_t = 2.0, allow_hyphen_values = true)]
        seconds: f64,
        /// Constant force at the tip (N, root frame), "fx,fy,fz".
        #[arg(long, allow_hyphen_values = true, default_value = "0,0,0")]
        push: String,
        /// Goal of the stand-in reference relative to the start (m), "dx,dy,dz".
        #[arg(long, allow_hyphen_values = true, default_value = "0,0.15,-0.05")]
        goal_offset: String,
        /// Payload mass at the tip (kg).
        #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
        payload_kg: f64,
        /// rk4 or euler (semi-implicit).
        #[arg(long, default_value = "rk4")]
        integrator: String,
        /// Reflected rotor inertia on every joint (kg m^2; URDF cannot carry it). The
        /// default is the MuJoCo Menagerie Panda's; 0 simulates the bare URDF.
        #[arg(long, default_value_t = impedance_lfd_core::robot::PANDA_ARMATURE_KG_M2, allow_hyphen_values = true)]
        armature: f64,
        #[arg(long)]
        json: bool,
    },
}

/// The arm: a URDF file, its tip and how to treat inconsistent inertias. Shared by every
/// command that runs an arm.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct RobotArgs {
    /// The URDF file (default: the shipped Panda, assets/robots/panda.urdf). Mesh paths
    /// resolve relative to it; `package://` also in $ROS_PACKAGE_PATH.
    #[arg(long, value_name = "FILE")]
    pub urdf: Option<PathBuf>,
    /// The tip link (default: the end of the longest chain). Joints off the chain,
    /// such as fingers, are held at zero and their links lumped into the body they hang from.
    #[arg(long, value_name = "LINK")]
    pub tip: Option<String>,
    /// Inertia tensors no rigid body can have (principal moments violating the triangle
    /// inequality, as CAD exports often have, or a rotational inertia on a massless
    /// link): `balance` loads the nearest consistent tensor with a warning naming the
    /// link, `as-is` keeps the file's, `pybullet` does what PyBullet's importer does
    /// (zeroes the first, keeps the second; for side-by-side comparisons), `strict`
    /// refuses the file.
    #[arg(
        long,
        default_value = "balance",
        value_name = "balance|as-is|pybullet|strict"
    )]
    pub inertia: String,
    /// Refuse a URDF with an inconsistent inertia tensor (= `--inertia strict`).
    #[arg(long)]
    pub strict: bool,
    /// A directory searched for `package://NAME/...` meshes (repeatable), before
    /// $ROS_PACKAGE_PATH and the URDF's own directory and its ancestors.
    #[arg(long, value_name = "DIR")]
    pub package_path: Vec<PathBuf>,
}

impl RobotArgs {
    /// The URDF file: the given one or the shipped Panda.
    pub fn urdf_path(&self) -> PathBuf {
        self.urdf.clone().unwrap_or_else(|| {
            impedance_lfd::assets_dir()
                .join("robots")
                .join("panda.urdf")
        })
    }

    /// The chosen arm, or `None` for the simulator's default (the shipped Panda, with
    /// its armature) when no flag chose another.
    pub fn load_chosen(&self) -> anyhow::Result<Option<Chain>> {
        let chosen = self.urdf.is_some()
            || self.tip.is_some()
            || self.strict
            || self.inertia != "balance"
            || !self.package_path.is_empty();
        chosen.then(|| self.load()).transpose()
    }

    /// Loads the chain, printing its warnings with the file's name.
    pub fn load(&self) -> anyhow::Result<Chain> {
        let mut inertia: InertiaPolicy = self
            .inertia
            .parse()
            .map_err(|e| anyhow::anyhow!("--inertia: {e}"))?;
        if self.strict {
            anyhow::ensure!(
                matches!(inertia, InertiaPolicy::Balance | InertiaPolicy::Strict),
                "--strict contradicts --inertia {}",
                self.inertia
            );
            inertia = InertiaPolicy::Strict;
        }
        let path = self.urdf_path();
        let options = UrdfOptions {
            tip: self.tip.clone(),
            inertia,
            package_path: self.package_path.clone(),
        };
        let chain = Chain::from_urdf_file_with(&path, &options)?;
        for w in &chain.warnings {
            eprintln!("warning: {}: {w}", path.display());
        }
        Ok(chain)
    }
}

pub fn run(command: RobotCommand) -> anyhow::Result<()> {
    match command {
        RobotCommand::Inspect { robot, q, json } => inspect(&robot, q, json),
        RobotCommand::Simulate {
            robot,
            q,
            controller,
            seconds,
            push,
            goal_offset,
            payload_kg,
            integrator,
            armature,
            json,
        } => simulate(SimulateArgs {
            robot,
            q,
            controller,
            seconds,
            push,
            goal_offset,
            payload_kg,
            integrator,
            armature,
            json,
        }),
    }
}

/// Parses "a,b,c" into numbers, naming the flag and the position of a bad entry.
pub(super) fn parse_list(flag: &str, text: &str) -> anyhow::Result<Vec<f64>> {
    if text.trim().is_empty() {
        return Ok(Vec::new());
    }
    text.split(',')
        .enumerate()
        .map(|(i, s)| {
            s.trim().parse::<f64>().with_context(|| {
                format!("{flag}: entry {} ({:?}) is not a number", i + 1, s.trim())
            })
        })
        .collect()
}

/// The joint values of `--q` (or `default`), finite, within the joints' limits if
/// `within_limits` (a simulation starts there), else within +-100 (kinematics anywhere).
fn parse_q(
    chain: &Chain,
    q: Option<&str>,
    default: impl FnOnce(usize) -> Vec<f64>,
    within_limits: bool,
) -> anyhow::Result<Vec<f64>> {
    // The default pose is the caller's; only values the user gives are checked.
    let within_limits = within_limits && q.is_some();
    let values = match q {
        Some(text) => parse_list("--q", text)?,
        None => default(chain.dof()),
    };
    chain.check_joints("--q", &values).with_context(|| {
        format!(
            "the chain {} -> {} has the joints [{}]",
            chain.root_link,
            chain.tip_link,
            chain.joint_names().collect::<Vec<_>>().join(", ")
        )
    })?;
    for (j, v) in chain.joints.iter().zip(&values) {
        // A small tolerance for values printed rounded from a limit.
        let limited =
            within_limits && j.lower.is_finite() && j.upper.is_finite() && j.lower < j.upper;
        let (lo, hi) = if limited {
            (j.lower - 1e-6, j.upper + 1e-6)
        } else {
            (-MAX_UNLIMITED_JOINT, MAX_UNLIMITED_JOINT)
        };
        anyhow::ensure!(
            (lo..=hi).contains(v),
            "--q: joint {} = {v} is outside its range [{}, {}]",
            j.name,
            if limited { j.lower } else { lo },
            if limited { j.upper } else { hi }
        );
    }
    Ok(values)
}

pub(super) fn parse_vec3(flag: &str, text: &str) -> anyhow::Result<Vector3<f64>> {
    let v = parse_list(flag, text)?;
    anyhow::ensure!(
        v.len() == 3,
        "{flag}: expected 3 comma-separated numbers, got {}",
        v.len()
    );
    anyhow::ensure!(
        v.iter().all(|x| x.is_finite()),
        "{flag}: {v:?} has a non-finite entry"
    );
    Ok(Vector3::new(v[0], v[1], v[2]))
}

fn rows(m: &DMatrix<f64>) -> Vec<Vec<f64>> {
    (0..m.nrows())
        .map(|r| m.row(r).iter().copied().collect())
        .collect()
}

#[derive(Serialize)]
struct Inspection {
    robot: String,
    root_link: String,
    tip_link: String,
    joints: Vec<String>,
    q: Vec<f64>,
    ee_position: [f64; 3],
    ee_quaternion_xyzw: [f64; 4],
    ee_rotation: [[f64; 3]; 3],
    jacobian: Vec<Vec<f64>>,
    mass_matrix: Vec<Vec<f64>>,
    gravity_torques: Vec<f64>,
    moving_mass_kg: f64,
    gravity: [f64; 3],
    warnings: Vec<String>,
}

fn inspect(robot: &RobotArgs, q: Option<String>, json: bool) -> anyhow::Result<()> {
    let chain = robot.load()?;
    let q = parse_q(&chain, q.as_deref(), |n| vec![0.0; n], false)?;
    let n = chain.dof();
    let mut ws = chain.workspace();
    let mut jac = DMatrix::zeros(6, n);
    let mut mass = DMatrix::zeros(n, n);
    let mut gravity = vec![0.0; n];
    let pose = chain.jacobian(&q, &mut ws, &mut jac);
    chain.mass_matrix(&q, &mut ws, &mut mass);
    chain.gravity_torques(&q, &mut ws, &mut gravity);
    let t = pose.translation.vector;
    let r = pose.rotation;
    let rot = r.to_rotation_matrix();
    let report = Inspection {
        robot: chain.name.clone(),
        root_link: chain.root_link.clone(),
        tip_link: chain.tip_link.clone(),
        joints: chain.joint_names().map(str::to_owned).collect(),
        q: q.clone(),
        ee_position: [t.x, t.y, t.z],
        ee_quaternion_xyzw: [r.i, r.j, r.k, r.w],
        ee_rotation: std::array::from_fn(|i| std::array::from_fn(|j| rot[(i, j)])),
        jacobian: rows(&jac),
        mass_matrix: rows(&mass),
        gravity_torques: gravity.clone(),
        moving_mass_kg: chain.moving_mass(),
        gravity: [chain.gravity.x, chain.gravity.y, chain.gravity.z],
        warnings: chain.warnings.clone(),
    };
    if json {
        return print_json(&report);
    }
    println!(
        "{} : {} -> {} ({} joints, moving mass {:.4} kg), gravity {:?} m/s^2",
        report.robot, report.root_link, report.tip_link, n, report.moving_mass_kg, report.gravity
    );
    let mut joints = Table::new([
        "joint", "type", "q", "lower", "upper", "effort", "damping", "g(q)",
    ]);
    for (i, j) in chain.joints.iter().enumerate() {
        joints.row([
            j.name.clone(),
            format!("{:?}", j.kind).to_lowercase(),
            format!("{:.6}", q[i]),
            format!("{:.4}", j.lower),
            format!("{:.4}", j.upper),
            format!("{}", j.effort_limit),
            format!("{}", j.damping),
            format!("{:.6}", gravity[i]),
        ]);
    }
    joints.print();
    println!("\nee_position (m): [{:.6}, {:.6}, {:.6}]", t.x, t.y, t.z);
    println!(
        "ee_quaternion_xyzw: [{:.6}, {:.6}, {:.6}, {:.6}]",
        r.i, r.j, r.k, r.w
    );
    print_matrix("jacobian (rows vx vy vz wx wy wz)", &jac);
    print_matrix("mass_matrix M(q) (kg m^2)", &mass);
    Ok(())
}

fn print_matrix(title: &str, m: &DMatrix<f64>) {
    println!("\n{title}:");
    for r in 0..m.nrows() {
        let cells: Vec<String> = m.row(r).iter().map(|v| format!("{v:>10.5}")).collect();
        println!("  {}", cells.join(" "));
    }
}

struct SimulateArgs {
    robot: RobotArgs,
    q: Option<String>,
    controller: String,
    seconds: f64,
    push: String,
    goal_offset: String,
    payload_kg: f64,
    integrator: String,
    armature: f64,
    json: bool,
}

#[derive(Serialize)]
struct SimulationReport {
    controller: String,
    seconds: f64,
    steps: u64,
    wall_s: f64,
    real_time_factor: f64,
    ee_start: [f64; 3],
    ee_end: [f64; 3],
    ee_displacement_m: f64,
    q_end: Vec<f64>,
    clips_total: u64,
    torque_clips: Vec<u64>,
    rate_clips: Vec<u64>,
    force_clips: u64,
    safe_stop: Option<String>,
}

/// Largest --push, N (a person pushes with a few hundred N at most).
const MAX_PUSH_N: f64 = 1000.0;
/// Largest --payload-kg (the Panda carries 3 kg).
const MAX_PAYLOAD_KG: f64 = 20.0;
/// Largest --armature, kg m^2 (the Panda's rotors reflect 0.1).
const MAX_ARMATURE_KG_M2: f64 = 10.0;
/// Joint values without limits (continuous joints) stay within this, rad or m.
const MAX_UNLIMITED_JOINT: f64 = 100.0;

fn simulate(args: SimulateArgs) -> anyhow::Result<()> {
    let mut chain = args.robot.load()?;
    anyhow::ensure!(
        args.seconds.is_finite() && args.seconds > 0.0 && args.seconds <= 3600.0,
        "--seconds must be in (0, 3600], got {}",
        args.seconds
    );
    let kind: ControllerKind = args.controller.parse()?;
    let push = parse_vec3("--push", &args.push)?;
    anyhow::ensure!(
        push.norm() <= MAX_PUSH_N,
        "--push {push:?}: {:.0} N is more than the {MAX_PUSH_N} N a person pushes with",
        push.norm()
    );
    let goal_offset = parse_vec3("--goal-offset", &args.goal_offset)?;
    anyhow::ensure!(
        goal_offset.norm() <= impedance_lfd_core::limits::WORKSPACE_RADIUS_M,
        "--goal-offset {goal_offset:?}: more than {} m away",
        impedance_lfd_core::limits::WORKSPACE_RADIUS_M
    );
    anyhow::ensure!(
        args.payload_kg.is_finite() && (0.0..=MAX_PAYLOAD_KG).contains(&args.payload_kg),
        "--payload-kg {}: must be 0 to {MAX_PAYLOAD_KG} kg",
        args.payload_kg
    );
    anyhow::ensure!(
        args.armature <= MAX_ARMATURE_KG_M2,
        "--armature {}: must be 0 to {MAX_ARMATURE_KG_M2} kg m^2",
        args.armature
    );
    chain.set_armature(args.armature)?;
    if args.payload_kg > 0.0 {
        chain.set_payload(Some(impedance_lfd_core::robot::Payload::solid_box(
            args.payload_kg,
            Vector3::repeat(0.08),
            Vector3::new(0.0, 0.0, 0.04),
        )))?;
    }
    let q0 = parse_q(
        &chain,
        args.q.as_deref(),
        |n| default_ready_pose(&chain).unwrap_or_else(|_| vec![0.0; n]),
        true,
    )?;
    let mut sim = ArmSim::new(chain.clone(), &q0, 1e-3)?;
    sim.integrator = match args.integrator.as_str() {
        "rk4" => Integrator::Rk4,
        "euler" => Integrator::SemiImplicitEuler,
        other => anyhow::bail!("--integrator: unknown '{other}' (rk4 or euler)"),
    };
    let ee_start = sim.tip_pose().translation.vector;
    let parts = LearnedParts {
        reference: Box::new(StraightLineReference::new(ee_start + goal_offset, 0.1)),
        policy: Box::new(ConstantImpedance::new(Matrix3::identity() * 300.0, 2.0)),
        modulation: Some(Box::new(SphereModulation::new(
            ee_start + goal_offset / 2.0,
            0.04,
        ))),
        max_force_n: None,
    };
    let controller = build_controller(kind, &chain, CartesianGains::default(), Some(parts))?;
    let mut controller =
        SafeController::new(&chain, controller, SafetyLimits::from_chain(&chain), &q0)?;
    let steps = (args.seconds / sim.dt_s).round() as u64;
    let mut safe_stop = None;
    let start = Instant::now();
    for _ in 0..steps {
        if let Some(stop) = sim.step_controlled(&mut controller, &push, &[])? {
            safe_stop.get_or_insert(stop.to_string());
        }
    }
    let wall_s = start.elapsed().as_secs_f64();
    let ee_end = sim.tip_pose().translation.vector;
    let stats = controller.stats();
    let report = SimulationReport {
        controller: kind.to_string(),
        seconds: steps as f64 * sim.dt_s,
        steps,
        wall_s,
        real_time_factor: steps as f64 * sim.dt_s / wall_s.max(1e-12),
        ee_start: ee_start.into(),
        ee_end: ee_end.into(),
        ee_displacement_m: (ee_end - ee_start).norm(),
        q_end: sim.state.q.clone(),
        clips_total: stats.total(),
        torque_clips: stats.torque_clips.clone(),
        rate_clips: stats.rate_clips.clone(),
        force_clips: stats.force_clips,
        safe_stop,
    };
    if args.json {
        return print_json(&report);
    }
    println!(
        "{}: {} steps ({:.3} s simulated) in {:.3} s wall = {:.0}x real time",
        report.controller, report.steps, report.seconds, report.wall_s, report.real_time_factor
    );
    println!(
        "ee {:?} -> {:?} (moved {:.4} m); clips: {}; safe stop: {}",
        report.ee_start,
        report.ee_end,
        report.ee_displacement_m,
        report.clips_total,
        report.safe_stop.as_deref().unwrap_or("none")
    );
    Ok(())
}
