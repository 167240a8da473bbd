//! Torque controllers behind one trait, switchable live: `zero-gravity` (gravity
//! compensation), `fixed` (constant Cartesian impedance, franka_ros convention),
//! `learned` (reference from the motion model, impedance from the encoder-decoder) and
//! `learned-avoid` (the same, with the reference modulated around obstacles).
//!
//! The learning parts enter through two narrow traits, [`ReferenceSource`] and
//! [`ImpedancePolicy`] (plus the [`ReferenceModulation`] hook), so the controllers are
//! built and tested with stand-ins ([`StraightLineReference`], [`ConstantImpedance`],
//! [`SphereModulation`]). No controller reaches the motors directly: they produce a
//! [`ControlOutput`] that only [`super::safety::SafeController`] turns into torques.

use std::fmt;
use std::str::FromStr;

use nalgebra::{DMatrix, Matrix3, Matrix6, UnitQuaternion, Vector3, Vector6};

use super::dynamics::{Workspace, orientation_error};
use super::model::Chain;
use super::passivity::TankReading;

/// What a controller sees each tick.
#[derive(Debug, Clone, Copy)]
pub struct ControlInput<'a> {
    /// Time since the start (s).
    pub time_s: f64,
    /// Control period (s); 1e-3 at 1 kHz.
    pub dt_s: f64,
    /// Joint positions and velocities, root to tip.
    pub q: &'a [f64],
    pub qd: &'a [f64],
    /// Interaction force measured at the end effector (N, root frame), `f_e` of eq. (2).
    pub f_ext_n: Vector3<f64>,
}

/// A controller's command, split so the safety limiter can act on the Cartesian part.
/// Total joint torque = `tau_task + tau_rest`.
#[derive(Debug, Clone)]
pub struct ControlOutput {
    /// `J_v^T f_c`: the joint torques of the translational control force (N m).
    pub tau_task: Vec<f64>,
    /// Everything else: gravity and Coriolis compensation, orientation hold, null-space
    /// posture (N m).
    pub tau_rest: Vec<f64>,
    /// The translational control force `f_c` at the tip (N, root frame).
    pub force_n: Vector3<f64>,
    /// The reference position `x_r` used this tick (m), if any.
    pub reference_m: Option<Vector3<f64>>,
    /// The stiffness `K_p` used this tick (N/m), if any.
    pub stiffness_n_per_m: Option<Matrix3<f64>>,
    /// The damping `K_v` used this tick (N s/m), if any.
    pub damping_n_s_per_m: Option<Matrix3<f64>>,
    /// The constant part `k_min` of a variable stiffness, `K_p = k_min I + K_var` (N/m):
    /// present only for a controller whose stiffness varies (the learned modes with a
    /// bounded policy); the passivity monitor watches `K_var`.
    pub stiffness_floor_n_per_m: Option<f64>,
    /// The energy tank paying for `K_var`, if the policy has one.
    pub tank: Option<TankReading>,
    /// The tip position (m) and linear velocity (m/s) the command was computed from
    /// (zero for controllers without a Cartesian task).
    pub tip_m: Vector3<f64>,
    pub tip_velocity_m_per_s: Vector3<f64>,
}

impl ControlOutput {
    /// A zero command for `n` joints.
    pub fn zeros(n: usize) -> Self {
        Self {
            tau_task: vec![0.0; n],
            tau_rest: vec![0.0; n],
            force_n: Vector3::zeros(),
            reference_m: None,
            stiffness_n_per_m: None,
            damping_n_s_per_m: None,
            stiffness_floor_n_per_m: None,
            tank: None,
            tip_m: Vector3::zeros(),
            tip_velocity_m_per_s: Vector3::zeros(),
        }
    }

    fn clear(&mut self) {
        self.tau_task.fill(0.0);
        self.tau_rest.fill(0.0);
        self.force_n = Vector3::zeros();
        self.reference_m = None;
        self.stiffness_n_per_m = None;
        self.damping_n_s_per_m = None;
        self.stiffness_floor_n_per_m = None;
        self.tank = None;
        self.tip_m = Vector3::zeros();
        self.tip_velocity_m_per_s = Vector3::zeros();
    }
}

/// Errors a controller reports.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
#[non_exhaustive]
pub enum ControlError {
    #[error("controller '{controller}' expects {expected} joints, the chain has {got}")]
    WrongDof {
        controller: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("unknown controller '{0}' (choose zero-gravity, fixed, learned or learned-avoid)")]
    UnknownController(String),
    #[error("{0}")]
    Policy(String),
}

/// One torque controller. Implementations write a [`ControlOutput`]; the safety limiter
/// wraps every one of them.
pub trait Controller: Send {
    /// The CLI name (`zero-gravity`, `fixed`, ...).
    fn name(&self) -> &'static str;
    /// Called when the controller is (re)started at joint positions `q`, e.g. on a live
    /// switch: targets are taken from the current pose.
    fn reset(&mut self, chain: &Chain, q: &[f64]);
    /// Computes the command for this tick. Must not allocate.
    fn compute(
        &mut self,
        chain: &Chain,
        input: &ControlInput,
        out: &mut ControlOutput,
    ) -> Result<(), ControlError>;
    /// Moves the Cartesian equilibrium to `position_m` (root frame) for controllers that
    /// have one (`fixed`); the others ignore it and return `false`.
    fn set_target_position(&mut self, _position_m: &Vector3<f64>) -> bool {
        false
    }
}

/// The CLI names of the controllers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ControllerKind {
    ZeroGravity,
    Fixed,
    Learned,
    LearnedAvoid,
}

impl ControllerKind {
    pub const ALL: [Self; 4] = [
        Self::ZeroGravity,
        Self::Fixed,
        Self::Learned,
        Self::LearnedAvoid,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Self::ZeroGravity => "zero-gravity",
            Self::Fixed => "fixed",
            Self::Learned => "learned",
            Self::LearnedAvoid => "learned-avoid",
        }
    }

    /// `learned` or `learned-avoid`: the modes that run learning parts.
    pub fn is_learned(self) -> bool {
        matches!(self, Self::Learned | Self::LearnedAvoid)
    }
}

impl fmt::Display for ControllerKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for ControllerKind {
    type Err = ControlError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| ControlError::UnknownController(s.to_owned()))
    }
}

/// The learned motion model seen by the controller: the next reference `x_r` (m, root
/// frame, 3-D) given the end-effector position, the interaction force (a person-gated
/// reference advances with the partner's push) and time.
pub trait ReferenceSource: Send {
    /// Restarts the reference from the end-effector position `x0`.
    fn reset(&mut self, x0: &Vector3<f64>);
    /// The reference for this tick; `dt_s` is the control period.
    fn next_reference(
        &mut self,
        x: &Vector3<f64>,
        f_e: &Vector3<f64>,
        time_s: f64,
        dt_s: f64,
    ) -> Vector3<f64>;
}

/// The impedance the policy asks for this tick, eq. (2): `f_c = K_p (x_r - x) - K_v xd`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Impedance {
    /// `K_p`, SPD (N/m).
    pub stiffness_n_per_m: Matrix3<f64>,
    /// `K_v`, SPD (N s/m).
    pub damping_n_s_per_m: Matrix3<f64>,
}

impl Impedance {
    /// The control force of eq. (2).
    pub fn force(&self, x_r: &Vector3<f64>, x: &Vector3<f64>, xd: &Vector3<f64>) -> Vector3<f64> {
        self.stiffness_n_per_m * (x_r - x) - self.damping_n_s_per_m * xd
    }
}

/// The learned impedance (the encoder-decoder) seen by the controller.
pub trait ImpedancePolicy: Send {
    /// `K_p`, `K_v` given the reference, position, velocity and interaction force.
    fn impedance(
        &mut self,
        x_r: &Vector3<f64>,
        x: &Vector3<f64>,
        xd: &Vector3<f64>,
        f_e: &Vector3<f64>,
    ) -> Impedance;
    /// Called when the controller restarts (a live switch, the arm placed elsewhere):
    /// a policy with memory of past ticks forgets what would make it jump.
    fn reset(&mut self) {}
    /// `k_min` (N/m) of a policy whose stiffness varies above it, `K_p = k_min I + K_var`
    /// with `K_var` positive semidefinite; `None` for a constant stiffness.
    fn stiffness_floor_n_per_m(&self) -> Option<f64> {
        None
    }
    /// The energy tank's state, for a policy wrapped in one
    /// ([`super::passivity::EnergyTank`]).
    fn tank(&self) -> Option<TankReading> {
        None
    }
}

/// The obstacle hook of `learned-avoid`: modulates the nominal reference.
pub trait ReferenceModulation: Send {
    fn modulate(&mut self, x_r: &Vector3<f64>, x: &Vector3<f64>) -> Vector3<f64>;
}

/// Damping from stiffness, `K_v = factor * sqrtm(K_p)` (docs/method.md#damping-from-stiffness;
/// factor 2 is the franka_ros `D = 2 sqrt(K)`, critical damping of a unit mass).
/// Allocation-free.
pub fn damping_from_stiffness(stiffness: &Matrix3<f64>, factor: f64) -> Matrix3<f64> {
    let eig = nalgebra::SymmetricEigen::new(*stiffness);
    let sqrt = eig.eigenvalues.map(|l| l.max(0.0).sqrt());
    eig.eigenvectors * Matrix3::from_diagonal(&sqrt) * eig.eigenvectors.transpose() * factor
}

/// Stand-in motion model: the reference moves on a straight line from the start to
/// `goal` at `speed_m_per_s`, then stays at the goal.
#[derive(Debug, Clone)]
pub struct StraightLineReference {
    pub goal: Vector3<f64>,
    pub speed_m_per_s: f64,
    current: Vector3<f64>,
}

impl StraightLineReference {
    pub fn new(goal: Vector3<f64>, speed_m_per_s: f64) -> Self {
        Self {
            goal,
            speed_m_per_s,
            current: goal,
        }
    }
}

impl ReferenceSource for StraightLineReference {
    fn reset(&mut self, x0: &Vector3<f64>) {
        self.current = *x0;
    }
    fn next_reference(
        &mut self,
        _x: &Vector3<f64>,
        _f_e: &Vector3<f64>,
        _time_s: f64,
        dt_s: f64,
    ) -> Vector3<f64> {
        let to_goal = self.goal - self.current;
        let step = self.speed_m_per_s * dt_s;
        let d = to_goal.norm();
        self.current = if d <= step {
            self.goal
        } else {
            self.current + to_goal * (step / d)
        };
        self.current
    }
}

/// Stand-in impedance policy: a constant stiffness with `K_v = factor sqrtm(K_p)`.
#[derive(Debug, Clone, Copy)]
pub struct ConstantImpedance(pub Impedance);

impl ConstantImpedance {
    pub fn new(stiffness_n_per_m: Matrix3<f64>, damping_factor: f64) -> Self {
        Self(Impedance {
            stiffness_n_per_m,
            damping_n_s_per_m: damping_from_stiffness(&stiffness_n_per_m, damping_factor),
        })
    }
}

impl ImpedancePolicy for ConstantImpedance {
    fn impedance(
        &mut self,
        _: &Vector3<f64>,
        _: &Vector3<f64>,
        _: &Vector3<f64>,
        _: &Vector3<f64>,
    ) -> Impedance {
        self.0
    }
}

/// The trained encoder-decoder (issue "impedance learning") as the controller's policy:
/// `K_p = K(x, xd, f_e)` from the network and `K_v = zeta sqrtm(K_p)`, exactly the
/// decoder it was trained through. Allocation-free.
impl ImpedancePolicy for crate::impedance::realtime::RealtimeStiffness3 {
    fn impedance(
        &mut self,
        _x_r: &Vector3<f64>,
        x: &Vector3<f64>,
        xd: &Vector3<f64>,
        f_e: &Vector3<f64>,
    ) -> Impedance {
        let (stiffness_n_per_m, damping_n_s_per_m) =
            crate::impedance::realtime::RealtimeStiffness3::impedance(self, x, xd, f_e);
        Impedance {
            stiffness_n_per_m,
            damping_n_s_per_m,
        }
    }
}

/// Stand-in modulation: a reference entering a sphere (a safety boundary of radius
/// `radius_m` around `centre`) slides over its surface instead. The along-path
/// coordinate is kept and the reference is lifted to the surface on one side (chosen
/// where it enters, kept until it leaves), so the modulated reference is continuous.
#[derive(Debug, Clone, Copy)]
pub struct SphereModulation {
    pub centre: Vector3<f64>,
    pub radius_m: f64,
    previous: Option<Vector3<f64>>,
    side: Option<Vector3<f64>>,
}

impl SphereModulation {
    pub fn new(centre: Vector3<f64>, radius_m: f64) -> Self {
        Self {
            centre,
            radius_m,
            previous: None,
            side: None,
        }
    }
}

impl ReferenceModulation for SphereModulation {
    fn modulate(&mut self, x_r: &Vector3<f64>, x: &Vector3<f64>) -> Vector3<f64> {
        let previous = self.previous.replace(*x_r).unwrap_or(*x);
        let d = x_r - self.centre;
        if d.norm() >= self.radius_m {
            self.side = None;
            return *x_r;
        }
        // Direction of travel of the nominal reference (or towards it from x).
        let travel = x_r - previous;
        let travel = if travel.norm() > 1e-12 {
            travel
        } else {
            x_r - x
        };
        let m = travel.try_normalize(1e-12).unwrap_or_else(Vector3::x);
        let along = d.dot(&m);
        let side = *self.side.get_or_insert_with(|| {
            let perp = d - m * along;
            perp.try_normalize(1e-9).unwrap_or_else(|| {
                // Through the centre: any direction normal to the travel, preferring up.
                let up = Vector3::z() - m * m.z;
                up.try_normalize(1e-6)
                    .unwrap_or_else(|| m.cross(&Vector3::x()).normalize())
            })
        });
        let lift = (self.radius_m * self.radius_m - along * along)
            .max(0.0)
            .sqrt();
        self.centre + m * along + side * lift
    }
}

/// Gains shared by the Cartesian controllers (franka_ros example defaults,
/// docs/method.md#cartesian-impedance-gains).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CartesianGains {
    /// Translational stiffness of `fixed` (N/m), per axis.
    pub translational_n_per_m: f64,
    /// Rotational stiffness (N m/rad), per axis, of `fixed`.
    pub rotational_nm_per_rad: f64,
    /// Orientation hold of `learned` / `learned-avoid` (N m/rad; default
    /// [`LEARNED_ORIENTATION_HOLD_NM_PER_RAD`], 0 = none, the paper's position-only
    /// control), applied in the dynamically consistent null space of the translational
    /// task ([`LearnedImpedance`]): the gripper keeps the orientation it had at the start
    /// while the tip's translational dynamics, which the person feels and the skill was
    /// learned on, stay those of the free arm. The plain `J_w^T m` hold is no use: its
    /// moment also accelerates the tip against the person (at 10 N m/rad `learned` cost
    /// 1.03 x zero-gravity's effort with 203 limiter clips in the shipped transport).
    ///
    /// On by default (measured with `sim --headless`, README "Co-manipulation", the skill
    /// of 2026-12-20): with the rotation free the gripper tilts 25-41 deg by mid-walk and
    /// the hand strikes the obstacle that the tip clears (the shipped transport costs
    /// 1.06 / 0.67 of zero-gravity, with 10.9 / 6.3 N s of contact); held at 10 N m/rad
    /// (franka_ros's rotational stiffness; 3 and 30 give 0.45 / 0.34 and 0.44 / 0.33) it
    /// costs 0.45 / 0.35, learned-avoid without contact. (With the earlier plan-time lead
    /// of the reference the upright hand jammed in 1 of 30 learned runs over 15 obstacle
    /// placements, so the hold was off by default then.)
    pub learned_orientation_nm_per_rad: f64,
    /// Null-space posture stiffness (N m/rad); damping `2 sqrt(k)`.
    pub nullspace_nm_per_rad: f64,
    /// Damped-least-squares regulariser of the null-space projector (`J J^T + l^2 I`).
    pub pinv_damping: f64,
}

/// The learned modes' orientation hold by default, N m/rad: franka_ros's rotational
/// stiffness (docs/method.md#cartesian-impedance-gains). See
/// [`CartesianGains::learned_orientation_nm_per_rad`] for why it is on.
pub const LEARNED_ORIENTATION_HOLD_NM_PER_RAD: f64 = 10.0;

impl Default for CartesianGains {
    fn default() -> Self {
        Self {
            translational_n_per_m: 200.0,
            rotational_nm_per_rad: 10.0,
            learned_orientation_nm_per_rad: LEARNED_ORIENTATION_HOLD_NM_PER_RAD,
            nullspace_nm_per_rad: 10.0,
            pinv_damping: 1e-3,
        }
    }
}

/// Kinematic quantities every Cartesian controller needs, with preallocated buffers.
#[derive(Debug, Clone)]
struct CartesianState {
    ws: Workspace,
    jac: DMatrix<f64>,
    bias: Vec<f64>,
    posture_error: Vec<f64>,
    zeros: Vec<f64>,
    /// Scratch of the null-space moment: `M(q)` factorised, the columns of `M^-1 J_v^T` and two
    /// joint vectors.
    mass_factor: DMatrix<f64>,
    minv_jvt: [Vec<f64>; 3],
    moment_tau: Vec<f64>,
    minv_moment_tau: Vec<f64>,
    /// Tip position (m), orientation, linear and angular velocity.
    x: Vector3<f64>,
    rot: UnitQuaternion<f64>,
    xd: Vector3<f64>,
    omega: Vector3<f64>,
}

impl CartesianState {
    fn new(chain: &Chain) -> Self {
        let n = chain.dof();
        Self {
            ws: chain.workspace(),
            jac: DMatrix::zeros(6, n),
            bias: vec![0.0; n],
            posture_error: vec![0.0; n],
            zeros: vec![0.0; n],
            mass_factor: DMatrix::zeros(n, n),
            minv_jvt: [vec![0.0; n], vec![0.0; n], vec![0.0; n]],
            moment_tau: vec![0.0; n],
            minv_moment_tau: vec![0.0; n],
            x: Vector3::zeros(),
            rot: UnitQuaternion::identity(),
            xd: Vector3::zeros(),
            omega: Vector3::zeros(),
        }
    }

    /// Tip pose, Jacobian, tip twist and the bias torques `C qd + g` at the input state.
    fn update(&mut self, chain: &Chain, input: &ControlInput, coriolis: bool) {
        let tip = chain.jacobian(input.q, &mut self.ws, &mut self.jac);
        self.x = tip.translation.vector;
        self.rot = tip.rotation;
        let mut twist = Vector6::zeros();
        for (i, &v) in input.qd.iter().enumerate() {
            for r in 0..6 {
                twist[r] += self.jac[(r, i)] * v;
            }
        }
        self.xd = twist.fixed_rows::<3>(0).into_owned();
        self.omega = twist.fixed_rows::<3>(3).into_owned();
        // Kinematics in `ws` are at q already.
        let qd = if coriolis { input.qd } else { &self.zeros };
        chain.rnea_after_kinematics(qd, &self.zeros, true, &mut self.ws, &mut self.bias);
    }

    /// Adds `J_v^T f` to `tau`.
    fn add_jt_force(&self, f: &Vector3<f64>, tau: &mut [f64]) {
        for (i, t) in tau.iter_mut().enumerate() {
            *t += self.jac[(0, i)] * f.x + self.jac[(1, i)] * f.y + self.jac[(2, i)] * f.z;
        }
    }

    /// Adds `J_w^T m` to `tau`.
    fn add_jt_moment(&self, m: &Vector3<f64>, tau: &mut [f64]) {
        for (i, t) in tau.iter_mut().enumerate() {
            *t += self.jac[(3, i)] * m.x + self.jac[(4, i)] * m.y + self.jac[(5, i)] * m.z;
        }
    }

    /// Adds the moment `m` in the dynamically consistent null space of the translational
    /// task (Khatib 1987): `N_v^T J_w^T m` with `N_v^T = I - J_v^T Lambda_v J_v M^-1` and
    /// `Lambda_v = (J_v M^-1 J_v^T)^-1`, so that `J_v M^-1 tau = 0`: the torques turn the
    /// hand without accelerating the tip. Needs the kinematics at `q` in `ws`
    /// ([`CartesianState::update`]); adds nothing if `M` or `Lambda_v` is singular.
    /// Allocation-free.
    fn add_moment_without_tip_force(&mut self, chain: &Chain, m: &Vector3<f64>, tau: &mut [f64]) {
        chain.mass_matrix_after_kinematics(&mut self.ws, &mut self.mass_factor);
        if super::dynamics::cholesky_in_place(&mut self.mass_factor).is_err() {
            return;
        }
        let n = tau.len();
        self.moment_tau.fill(0.0);
        let mut moment_tau = std::mem::take(&mut self.moment_tau);
        self.add_jt_moment(m, &mut moment_tau);
        self.minv_moment_tau.copy_from_slice(&moment_tau);
        super::dynamics::cholesky_solve_in_place(&self.mass_factor, &mut self.minv_moment_tau);
        for (a, column) in self.minv_jvt.iter_mut().enumerate() {
            for (i, c) in column.iter_mut().enumerate() {
                *c = self.jac[(a, i)];
            }
            super::dynamics::cholesky_solve_in_place(&self.mass_factor, column);
        }
        let mut lambda_inv = Matrix3::zeros();
        let mut tip_acceleration = Vector3::zeros();
        for a in 0..3 {
            for i in 0..n {
                tip_acceleration[a] += self.jac[(a, i)] * self.minv_moment_tau[i];
                for (b, column) in self.minv_jvt.iter().enumerate() {
                    lambda_inv[(a, b)] += self.jac[(a, i)] * column[i];
                }
            }
        }
        if let Some(lambda) = lambda_inv.try_inverse() {
            for (t, mt) in tau.iter_mut().zip(&moment_tau) {
                *t += mt;
            }
            self.add_jt_force(&(-(lambda * tip_acceleration)), tau);
        }
        self.moment_tau = moment_tau;
    }

    /// Adds the null-space posture torque
    /// `(I - J^T (J J^T + l^2 I)^-1 J) (k (q_0 - q) - 2 sqrt(k) qd)` (franka_ros).
    fn add_nullspace(
        &mut self,
        gains: &CartesianGains,
        q0: &[f64],
        input: &ControlInput,
        tau: &mut [f64],
    ) {
        let k = gains.nullspace_nm_per_rad;
        let d = 2.0 * k.sqrt();
        let n = tau.len();
        let mut y = Vector6::zeros();
        for (i, error) in self.posture_error.iter_mut().enumerate().take(n) {
            *error = k * (q0[i] - input.q[i]) - d * input.qd[i];
            y += self.jac.fixed_view::<6, 1>(0, i) * *error;
        }
        let mut jjt = Matrix6::identity() * (gains.pinv_damping * gains.pinv_damping);
        for a in 0..6 {
            for b in a..6 {
                let mut s = 0.0;
                for i in 0..n {
                    s += self.jac[(a, i)] * self.jac[(b, i)];
                }
                jjt[(a, b)] += s;
                if a != b {
                    jjt[(b, a)] += s;
                }
            }
        }
        let z = jjt.cholesky().map_or(Vector6::zeros(), |c| c.solve(&y));
        for (i, t) in tau.iter_mut().enumerate() {
            let mut jtz = 0.0;
            for r in 0..6 {
                jtz += self.jac[(r, i)] * z[r];
            }
            *t += self.posture_error[i] - jtz;
        }
    }
}

/// `zero-gravity`: gravity compensation only, `tau = g(q)`. The arm floats and is
/// guided by hand; demonstrations are recorded in this mode.
#[derive(Debug, Clone)]
pub struct ZeroGravity {
    ws: Workspace,
}

impl ZeroGravity {
    pub fn new(chain: &Chain) -> Self {
        Self {
            ws: chain.workspace(),
        }
    }
}

impl Controller for ZeroGravity {
    fn name(&self) -> &'static str {
        ControllerKind::ZeroGravity.name()
    }
    fn reset(&mut self, _chain: &Chain, _q: &[f64]) {}
    fn compute(
        &mut self,
        chain: &Chain,
        input: &ControlInput,
        out: &mut ControlOutput,
    ) -> Result<(), ControlError> {
        out.clear();
        chain.gravity_torques(input.q, &mut self.ws, &mut out.tau_rest);
        Ok(())
    }
}

/// `fixed`: constant Cartesian impedance around the pose at reset, franka_ros
/// `cartesian_impedance_example_controller`:
/// `tau = J^T (-K e - D J qd) + null-space + C qd + g`, `D = 2 sqrt(K)`.
#[derive(Debug, Clone)]
pub struct FixedImpedance {
    pub gains: CartesianGains,
    /// Equilibrium position (m) and orientation, root frame.
    pub target_position: Vector3<f64>,
    pub target_orientation: UnitQuaternion<f64>,
    q_nullspace: Vec<f64>,
    cart: CartesianState,
}

impl FixedImpedance {
    pub fn new(chain: &Chain, gains: CartesianGains) -> Self {
        Self {
            gains,
            target_position: Vector3::zeros(),
            target_orientation: UnitQuaternion::identity(),
            q_nullspace: vec![0.0; chain.dof()],
            cart: CartesianState::new(chain),
        }
    }
}

impl Controller for FixedImpedance {
    fn name(&self) -> &'static str {
        ControllerKind::Fixed.name()
    }
    fn reset(&mut self, chain: &Chain, q: &[f64]) {
        let tip = chain.kinematics(q, &mut self.cart.ws);
        self.target_position = tip.translation.vector;
        self.target_orientation = tip.rotation;
        self.q_nullspace.copy_from_slice(q);
    }
    fn set_target_position(&mut self, position_m: &Vector3<f64>) -> bool {
        self.target_position = *position_m;
        true
    }
    fn compute(
        &mut self,
        chain: &Chain,
        input: &ControlInput,
        out: &mut ControlOutput,
    ) -> Result<(), ControlError> {
        out.clear();
        let c = &mut self.cart;
        c.update(chain, input, true);
        let (k, kr) = (
            self.gains.translational_n_per_m,
            self.gains.rotational_nm_per_rad,
        );
        let force = (self.target_position - c.x) * k - c.xd * (2.0 * k.sqrt());
        let moment =
            orientation_error(&self.target_orientation, &c.rot) * kr - c.omega * (2.0 * kr.sqrt());
        c.add_jt_force(&force, &mut out.tau_task);
        c.add_jt_moment(&moment, &mut out.tau_rest);
        c.add_nullspace(&self.gains, &self.q_nullspace, input, &mut out.tau_rest);
        for (t, b) in out.tau_rest.iter_mut().zip(&c.bias) {
            *t += b;
        }
        out.force_n = force;
        out.reference_m = Some(self.target_position);
        out.stiffness_n_per_m = Some(Matrix3::identity() * k);
        out.damping_n_s_per_m = Some(Matrix3::identity() * (2.0 * k.sqrt()));
        out.tip_m = c.x;
        out.tip_velocity_m_per_s = c.xd;
        Ok(())
    }
}

/// `learned` and `learned-avoid`: `x_r` from the motion model (modulated around
/// obstacles in `learned-avoid`), `K_p, K_v` from the impedance policy, eq. (2):
/// `tau = J_v^T f_c + J_w^T (orientation hold) + null-space + C qd + g`.
/// The paper controls the 3-D position only; the orientation hold
/// ([`CartesianGains::learned_orientation_nm_per_rad`]) acts in the dynamically consistent
/// null space of that task, so the tip's translational response to the person is the
/// free arm's.
pub struct LearnedImpedance {
    pub gains: CartesianGains,
    pub reference: Box<dyn ReferenceSource>,
    pub policy: Box<dyn ImpedancePolicy>,
    /// The obstacle hook of `learned-avoid` (a reference planned around the obstacles,
    /// such as the skill's, needs none).
    pub modulation: Option<Box<dyn ReferenceModulation>>,
    /// Whether this is `learned-avoid`.
    pub avoid: bool,
    target_orientation: UnitQuaternion<f64>,
    q_nullspace: Vec<f64>,
    cart: CartesianState,
}

impl LearnedImpedance {
    pub fn new(
        chain: &Chain,
        gains: CartesianGains,
        reference: Box<dyn ReferenceSource>,
        policy: Box<dyn ImpedancePolicy>,
        modulation: Option<Box<dyn ReferenceModulation>>,
    ) -> Self {
        Self {
            gains,
            reference,
            policy,
            avoid: modulation.is_some(),
            modulation,
            target_orientation: UnitQuaternion::identity(),
            q_nullspace: vec![0.0; chain.dof()],
            cart: CartesianState::new(chain),
        }
    }
}

impl Controller for LearnedImpedance {
    fn name(&self) -> &'static str {
        if self.avoid {
            ControllerKind::LearnedAvoid.name()
        } else {
            ControllerKind::Learned.name()
        }
    }
    fn reset(&mut self, chain: &Chain, q: &[f64]) {
        let tip = chain.kinematics(q, &mut self.cart.ws);
        self.target_orientation = tip.rotation;
        self.q_nullspace.copy_from_slice(q);
        self.reference.reset(&tip.translation.vector);
        self.policy.reset();
    }
    fn compute(
        &mut self,
        chain: &Chain,
        input: &ControlInput,
        out: &mut ControlOutput,
    ) -> Result<(), ControlError> {
        out.clear();
        let c = &mut self.cart;
        c.update(chain, input, true);
        let mut x_r = self
            .reference
            .next_reference(&c.x, &input.f_ext_n, input.time_s, input.dt_s);
        if let Some(m) = self.modulation.as_mut() {
            x_r = m.modulate(&x_r, &c.x);
        }
        let imp = self.policy.impedance(&x_r, &c.x, &c.xd, &input.f_ext_n);
        let force = imp.force(&x_r, &c.x, &c.xd);
        c.add_jt_force(&force, &mut out.tau_task);
        let kr = self.gains.learned_orientation_nm_per_rad;
        if kr > 0.0 {
            let moment = orientation_error(&self.target_orientation, &c.rot) * kr
                - c.omega * (2.0 * kr.sqrt());
            c.add_moment_without_tip_force(chain, &moment, &mut out.tau_rest);
        }
        c.add_nullspace(&self.gains, &self.q_nullspace, input, &mut out.tau_rest);
        for (t, b) in out.tau_rest.iter_mut().zip(&c.bias) {
            *t += b;
        }
        out.force_n = force;
        out.reference_m = Some(x_r);
        out.stiffness_n_per_m = Some(imp.stiffness_n_per_m);
        out.damping_n_s_per_m = Some(imp.damping_n_s_per_m);
        out.stiffness_floor_n_per_m = self.policy.stiffness_floor_n_per_m();
        out.tank = self.policy.tank();
        out.tip_m = c.x;
        out.tip_velocity_m_per_s = c.xd;
        Ok(())
    }
}

/// The learning parts a `learned` / `learned-avoid` controller needs.
pub struct LearnedParts {
    pub reference: Box<dyn ReferenceSource>,
    pub policy: Box<dyn ImpedancePolicy>,
    /// Used by `learned-avoid` only.
    pub modulation: Option<Box<dyn ReferenceModulation>>,
    /// The Cartesian force limit computed from the demonstrations (N), for the limiter.
    pub max_force_n: Option<f64>,
}

/// A policy whose stiffness eigenvalues are kept in `[min, max]` N/m (the range seen in
/// training, with a margin) and whose inputs are kept inside the training data's box: a
/// ReLU network extrapolates linearly, and a stiffness that grows with the speed it
/// causes is a feedback loop. The damping is recomputed from the bounded stiffness with
/// the same factor. Allocation-free.
pub struct BoundedPolicy<P> {
    pub inner: P,
    pub min_n_per_m: f64,
    pub max_n_per_m: f64,
    /// Per-axis boxes for `x`, `xd` and `f_e` (min, max), base frame.
    pub x_box: (Vector3<f64>, Vector3<f64>),
    pub xd_box: (Vector3<f64>, Vector3<f64>),
    pub f_e_box: (Vector3<f64>, Vector3<f64>),
    /// `K_v = damping_factor sqrtm(K_p)`.
    pub damping_factor: f64,
}

impl<P: ImpedancePolicy> ImpedancePolicy for BoundedPolicy<P> {
    fn impedance(
        &mut self,
        x_r: &Vector3<f64>,
        x: &Vector3<f64>,
        xd: &Vector3<f64>,
        f_e: &Vector3<f64>,
    ) -> Impedance {
        // `max` then `min`, not `clamp`: bounds from a file must never panic the loop.
        let clamp = |v: &Vector3<f64>, b: &(Vector3<f64>, Vector3<f64>)| {
            Vector3::from_fn(|i, _| v[i].max(b.0[i]).min(b.1[i]))
        };
        let raw = self.inner.impedance(
            x_r,
            &clamp(x, &self.x_box),
            &clamp(xd, &self.xd_box),
            &clamp(f_e, &self.f_e_box),
        );
        let eig = nalgebra::SymmetricEigen::new(raw.stiffness_n_per_m);
        let (lo, hi) = (self.min_n_per_m, self.max_n_per_m);
        if eig.eigenvalues.iter().all(|l| *l >= lo && *l <= hi) {
            return raw;
        }
        let bounded = eig.eigenvalues.map(|l| l.max(lo).min(hi));
        let stiffness =
            eig.eigenvectors * Matrix3::from_diagonal(&bounded) * eig.eigenvectors.transpose();
        Impedance {
            stiffness_n_per_m: stiffness,
            damping_n_s_per_m: damping_from_stiffness(&stiffness, self.damping_factor),
        }
    }
    fn reset(&mut self) {
        self.inner.reset();
    }
    fn stiffness_floor_n_per_m(&self) -> Option<f64> {
        Some(self.min_n_per_m)
    }
    fn tank(&self) -> Option<TankReading> {
        self.inner.tank()
    }
}

/// A policy whose stiffness is low-pass filtered each tick, as franka_ros's Cartesian
/// impedance example filters its stiffness targets (`filter_params_ = 0.005` per 1 ms
/// cycle, a time constant of about 0.2 s): `K <- K + a (K_target - K)`. The damping is
/// recomputed from the filtered stiffness. A stiffness that jumps with its inputs (the
/// encoder-decoder reads the partner's force, which the arm's own motion changes) would
/// otherwise turn into torque steps that the limiter's torque-rate bound clips.
/// Allocation-free.
pub struct SmoothedPolicy<P> {
    pub inner: P,
    /// The filter's weight per tick, in (0, 1]; 1 turns the filter off.
    pub weight_per_tick: f64,
    /// `K_v = damping_factor sqrtm(K_p)`.
    pub damping_factor: f64,
    filtered: Option<Matrix3<f64>>,
}

/// franka_ros's stiffness filter weight per 1 ms tick (`filter_params_`).
pub const FRANKA_STIFFNESS_FILTER_PER_MS: f64 = 0.005;

impl<P> SmoothedPolicy<P> {
    pub fn new(inner: P, weight_per_tick: f64, damping_factor: f64) -> Self {
        Self {
            inner,
            weight_per_tick: weight_per_tick.clamp(1e-6, 1.0),
            damping_factor,
            filtered: None,
        }
    }
}

impl<P: ImpedancePolicy> ImpedancePolicy for SmoothedPolicy<P> {
    fn impedance(
        &mut self,
        x_r: &Vector3<f64>,
        x: &Vector3<f64>,
        xd: &Vector3<f64>,
        f_e: &Vector3<f64>,
    ) -> Impedance {
        let target = self.inner.impedance(x_r, x, xd, f_e).stiffness_n_per_m;
        let stiffness = match self.filtered {
            Some(k) => k + (target - k) * self.weight_per_tick,
            None => target,
        };
        self.filtered = Some(stiffness);
        Impedance {
            stiffness_n_per_m: stiffness,
            damping_n_s_per_m: damping_from_stiffness(&stiffness, self.damping_factor),
        }
    }
    // The filter keeps its state over a reset: the stiffness goes on from where it was.
    fn reset(&mut self) {
        self.inner.reset();
    }
    fn stiffness_floor_n_per_m(&self) -> Option<f64> {
        self.inner.stiffness_floor_n_per_m()
    }
    fn tank(&self) -> Option<TankReading> {
        self.inner.tank()
    }
}

/// Builds a controller by kind; `learned` and `learned-avoid` take `parts` (a
/// `learned-avoid` without a modulation hook relies on its reference to avoid obstacles).
pub fn build_controller(
    kind: ControllerKind,
    chain: &Chain,
    gains: CartesianGains,
    parts: Option<LearnedParts>,
) -> Result<Box<dyn Controller>, ControlError> {
    Ok(match kind {
        ControllerKind::ZeroGravity => Box::new(ZeroGravity::new(chain)),
        ControllerKind::Fixed => Box::new(FixedImpedance::new(chain, gains)),
        ControllerKind::Learned | ControllerKind::LearnedAvoid => {
            let parts = parts.ok_or_else(|| {
                ControlError::Policy(format!(
                    "controller '{kind}' needs a reference source and an impedance policy"
                ))
            })?;
            let modulation = if kind == ControllerKind::LearnedAvoid {
                parts.modulation
            } else {
                None
            };
            let mut controller =
                LearnedImpedance::new(chain, gains, parts.reference, parts.policy, modulation);
            controller.avoid = kind == ControllerKind::LearnedAvoid;
            Box::new(controller)
        }
    })
}

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng, rngs::StdRng};

    use super::*;
    use crate::robot::{PANDA_READY, panda};

    /// The tip's linear and angular acceleration from rest when `tau` is commanded on top
    /// of the controller's bias torques (gravity cancelled), by forward dynamics.
    fn tip_accelerations(
        chain: &Chain,
        q: &[f64],
        state: &CartesianState,
        tau: &[f64],
    ) -> (Vector3<f64>, Vector3<f64>) {
        let n = q.len();
        let commanded: Vec<f64> = tau.iter().zip(&state.bias).map(|(t, b)| t + b).collect();
        let (mut ws, mut mass, mut qdd) = (chain.workspace(), DMatrix::zeros(n, n), vec![0.0; n]);
        chain
            .forward_dynamics(q, &vec![0.0; n], &commanded, &mut ws, &mut mass, &mut qdd)
            .unwrap();
        let mut linear = Vector3::zeros();
        let mut angular = Vector3::zeros();
        for (i, a) in qdd.iter().enumerate() {
            linear += state.jac.fixed_view::<3, 1>(0, i) * *a;
            angular += state.jac.fixed_view::<3, 1>(3, i) * *a;
        }
        (linear, angular)
    }

    /// A policy that reports the inputs it was asked with, as a stiffness of their sum.
    struct EchoInputs(Vec<[Vector3<f64>; 3]>);

    impl ImpedancePolicy for EchoInputs {
        fn impedance(
            &mut self,
            _: &Vector3<f64>,
            x: &Vector3<f64>,
            xd: &Vector3<f64>,
            f_e: &Vector3<f64>,
        ) -> Impedance {
            self.0.push([*x, *xd, *f_e]);
            Impedance {
                stiffness_n_per_m: Matrix3::identity() * 100.0,
                damping_n_s_per_m: Matrix3::identity() * 20.0,
            }
        }
    }

    /// The bounded policy hands the network its position, velocity and force each kept
    /// inside the training data's box, axis by axis, and passes values inside unchanged.
    #[test]
    fn the_bounded_policy_keeps_every_network_input_inside_its_box() {
        let unit_box = |lo: f64, hi: f64| (Vector3::repeat(lo), Vector3::repeat(hi));
        let mut policy = BoundedPolicy {
            inner: EchoInputs(Vec::new()),
            min_n_per_m: 1.0,
            max_n_per_m: 1000.0,
            x_box: (Vector3::new(0.3, -0.4, 0.1), Vector3::new(0.6, 0.4, 0.3)),
            xd_box: unit_box(-0.2, 0.2),
            f_e_box: unit_box(-2.0, 2.0),
            damping_factor: 2.0,
        };
        let x_r = Vector3::zeros();
        policy.impedance(
            &x_r,
            &Vector3::new(0.45, 0.9, 0.0),
            &Vector3::new(0.1, -0.5, 0.0),
            &Vector3::new(0.0, 7.0, -1.0),
        );
        policy.impedance(
            &x_r,
            &Vector3::new(0.4, 0.1, 0.2),
            &Vector3::new(0.1, 0.0, -0.1),
            &Vector3::new(1.0, -1.0, 0.5),
        );
        let seen = &policy.inner.0;
        assert_eq!(seen[0][0], Vector3::new(0.45, 0.4, 0.1));
        assert_eq!(seen[0][1], Vector3::new(0.1, -0.2, 0.0));
        assert_eq!(seen[0][2], Vector3::new(0.0, 2.0, -1.0));
        assert_eq!(seen[1][0], Vector3::new(0.4, 0.1, 0.2));
        assert_eq!(seen[1][1], Vector3::new(0.1, 0.0, -0.1));
        assert_eq!(seen[1][2], Vector3::new(1.0, -1.0, 0.5));
    }

    /// The orientation hold's torques, run through forward dynamics (the Cholesky solve of
    /// CRBA's `M`), give the tip no linear acceleration and turn the hand along the
    /// commanded moment, at random poses around the ready pose and random moments; the
    /// plain `J_w^T m` of the same moments accelerates the tip by metres per second squared.
    #[test]
    fn the_orientation_hold_turns_the_hand_without_accelerating_the_tip() {
        let chain = panda();
        let mut rng = StdRng::seed_from_u64(11);
        let mut state = CartesianState::new(&chain);
        let zeros = vec![0.0; 7];
        let mut plain_tip_linear_max: f64 = 0.0;
        for _ in 0..50 {
            let q: Vec<f64> = PANDA_READY
                .iter()
                .map(|v| v + rng.random_range(-0.6..0.6))
                .collect();
            let m = Vector3::from_fn(|_, _| rng.random_range(-5.0..5.0));
            let input = ControlInput {
                time_s: 0.0,
                dt_s: 1e-3,
                q: &q,
                qd: &zeros,
                f_ext_n: Vector3::zeros(),
            };
            state.update(&chain, &input, true);
            let mut plain = vec![0.0; 7];
            state.add_jt_moment(&m, &mut plain);
            let plain_linear = tip_accelerations(&chain, &q, &state, &plain).0;
            plain_tip_linear_max = plain_tip_linear_max.max(plain_linear.norm());
            let mut tau = vec![0.0; 7];
            state.add_moment_without_tip_force(&chain, &m, &mut tau);
            let (tip_linear, tip_angular) = tip_accelerations(&chain, &q, &state, &tau);
            assert!(tip_linear.norm() < 1e-9, "tip acceleration {tip_linear}");
            assert!(
                tip_angular.dot(&m) > 0.0,
                "angular {tip_angular} moment {m}"
            );
        }
        assert!(
            plain_tip_linear_max > 1.0,
            "plain hold: {plain_tip_linear_max} m/s^2"
        );
    }
}
