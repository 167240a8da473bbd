//! The safety limiter: a decorator around every controller (openrr's limiter pattern),
//! the only way a command reaches the motors. It enforces a Cartesian force limit
//! (derived from demonstrations, as the paper's preset maxima are), the torque-rate
//! limit and the joint torque limits, reports every clip, and turns a NaN or infinite
//! state or command into a latched safe stop.
//!
//! Order per tick: Cartesian force limit on `f_c` (scales `J_v^T f_c`) -> sum with the
//! rest -> torque-rate limit against the last command -> joint torque limit. Rate then
//! torque clipping keeps both limits satisfied whenever the last command was within the
//! torque limits.

use nalgebra::{DMatrix, Vector3};

use super::control::{ControlError, ControlInput, ControlOutput, Controller};
use super::dynamics::Workspace;
use super::model::Chain;

/// The Franka torque-rate limit (N m/s, docs/method.md#franka-panda).
pub const FRANKA_TORQUE_RATE_NM_PER_S: f64 = 1000.0;

/// Limits the [`SafeController`] enforces.
#[derive(Debug, Clone, PartialEq)]
pub struct SafetyLimits {
    /// Per-joint torque limit (N m / N), from the URDF efforts or the demonstrations.
    pub torque_nm: Vec<f64>,
    /// Per-joint torque-rate limit (N m/s).
    pub torque_rate_nm_per_s: f64,
    /// Limit on the norm of the translational control force `f_c` (N).
    pub max_force_n: f64,
}

impl SafetyLimits {
    /// URDF effort limits, the Franka torque-rate limit and no force limit.
    pub fn from_chain(chain: &Chain) -> Self {
        Self {
            torque_nm: chain.joints.iter().map(|j| j.effort_limit).collect(),
            torque_rate_nm_per_s: FRANKA_TORQUE_RATE_NM_PER_S,
            max_force_n: f64::INFINITY,
        }
    }
}

/// Which limit clipped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ClipKind {
    JointTorque,
    TorqueRate,
    CartesianForce,
}

/// One clip: which limit, which joint (none for the Cartesian force), by how much
/// (N m for torques, N for the force), when.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClipEvent {
    pub kind: ClipKind,
    pub joint: Option<usize>,
    pub amount: f64,
    pub time_s: f64,
}

/// Clip counts and largest amounts since the start, per joint.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ClipStats {
    pub ticks: u64,
    pub torque_clips: Vec<u64>,
    pub torque_max_nm: Vec<f64>,
    pub rate_clips: Vec<u64>,
    pub rate_max_nm: Vec<f64>,
    pub force_clips: u64,
    pub force_max_excess_n: f64,
}

impl ClipStats {
    fn new(n: usize) -> Self {
        Self {
            torque_clips: vec![0; n],
            torque_max_nm: vec![0.0; n],
            rate_clips: vec![0; n],
            rate_max_nm: vec![0.0; n],
            ..Self::default()
        }
    }

    /// Total number of clips of every kind.
    pub fn total(&self) -> u64 {
        self.torque_clips.iter().sum::<u64>()
            + self.rate_clips.iter().sum::<u64>()
            + self.force_clips
    }
}

/// Why the limiter stopped the arm, or refused to start.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
#[non_exhaustive]
pub enum SafetyError {
    #[error("safe stop: {what}[{joint}] is {value} (not finite) at t = {time_s} s")]
    NonFiniteState {
        what: &'static str,
        joint: usize,
        value: f64,
        time_s: f64,
    },
    #[error(
        "safe stop: controller '{controller}' commanded {what} {value} on joint {joint} at t = {time_s} s"
    )]
    NonFiniteCommand {
        controller: &'static str,
        what: &'static str,
        joint: usize,
        value: f64,
        time_s: f64,
    },
    #[error("safe stop: controller '{controller}' failed: {source}")]
    Controller {
        controller: &'static str,
        #[source]
        source: ControlError,
    },
    #[error("the arm is stopped ({cause}); reset the limiter to resume")]
    Stopped { cause: String },
    #[error("safety limits have {got} joint torque limits, the chain has {expected} joints")]
    WrongLength { expected: usize, got: usize },
    #[error("bad demonstration data: {0}")]
    BadDemonstrations(String),
    #[error("bad safety limit {what} = {value}")]
    BadLimit { what: &'static str, value: f64 },
}

/// A controller wrapped by the safety limiter. The simulator and the app accept only
/// this type, so no controller can bypass the limits.
pub struct SafeController {
    controller: Box<dyn Controller>,
    limits: SafetyLimits,
    raw: ControlOutput,
    tau: Vec<f64>,
    prev: Vec<f64>,
    primed: bool,
    stats: ClipStats,
    events: Vec<ClipEvent>,
    stop: Option<SafetyError>,
    ws: Workspace,
    /// Joint damping of the safe-stop brake (N m s/rad), on top of gravity compensation.
    pub brake_damping: f64,
}

impl SafeController {
    /// Wraps `controller` with `limits`, resets it at `q`.
    pub fn new(
        chain: &Chain,
        controller: Box<dyn Controller>,
        limits: SafetyLimits,
        q: &[f64],
    ) -> Result<Self, SafetyError> {
        let n = chain.dof();
        if limits.torque_nm.len() != n {
            return Err(SafetyError::WrongLength {
                expected: n,
                got: limits.torque_nm.len(),
            });
        }
        for &t in &limits.torque_nm {
            if t.is_nan() || t <= 0.0 {
                return Err(SafetyError::BadLimit {
                    what: "torque_nm",
                    value: t,
                });
            }
        }
        if limits.torque_rate_nm_per_s.is_nan() || limits.torque_rate_nm_per_s <= 0.0 {
            return Err(SafetyError::BadLimit {
                what: "torque_rate_nm_per_s",
                value: limits.torque_rate_nm_per_s,
            });
        }
        if limits.max_force_n.is_nan() || limits.max_force_n <= 0.0 {
            return Err(SafetyError::BadLimit {
                what: "max_force_n",
                value: limits.max_force_n,
            });
        }
        let mut me = Self {
            controller,
            limits,
            raw: ControlOutput::zeros(n),
            tau: vec![0.0; n],
            prev: vec![0.0; n],
            primed: false,
            stats: ClipStats::new(n),
            events: Vec::with_capacity(2 * n + 1),
            stop: None,
            ws: chain.workspace(),
            brake_damping: 5.0,
        };
        me.reset(chain, q);
        Ok(me)
    }

    /// Restarts the controller at `q`, clears a safe stop. The torque-rate limit starts
    /// from the gravity torques at `q` (the arm was holding itself).
    pub fn reset(&mut self, chain: &Chain, q: &[f64]) {
        self.controller.reset(chain, q);
        self.stop = None;
        self.primed = false;
        if q.iter().all(|v| v.is_finite()) {
            self.prime_from_gravity(chain, q);
        }
    }

    /// The torque-rate limit's last command set to the gravity torques at `q`: the arm was
    /// holding itself.
    fn prime_from_gravity(&mut self, chain: &Chain, q: &[f64]) {
        chain.gravity_torques(q, &mut self.ws, &mut self.prev);
        self.primed = true;
    }

    /// Switches to another controller live; the rate limit continues from the last
    /// command, so the switch is smooth.
    pub fn switch(&mut self, chain: &Chain, mut controller: Box<dyn Controller>, q: &[f64]) {
        controller.reset(chain, q);
        self.controller = controller;
    }

    /// Moves the wrapped controller's Cartesian equilibrium (root frame, m); `false` if
    /// it has none (see [`Controller::set_target_position`]). The limiter still applies.
    pub fn set_target_position(&mut self, position_m: &Vector3<f64>) -> bool {
        self.controller.set_target_position(position_m)
    }

    /// The wrapped controller's name.
    pub fn controller_name(&self) -> &'static str {
        self.controller.name()
    }

    pub fn limits(&self) -> &SafetyLimits {
        &self.limits
    }

    /// Sets the Cartesian force limit (N), e.g. from [`force_limit_from_demonstrations`].
    pub fn set_max_force(&mut self, max_force_n: f64) -> Result<(), SafetyError> {
        if max_force_n.is_nan() || max_force_n <= 0.0 {
            return Err(SafetyError::BadLimit {
                what: "max_force_n",
                value: max_force_n,
            });
        }
        self.limits.max_force_n = max_force_n;
        Ok(())
    }

    /// The limited torque of the last tick (or the brake torque when stopped).
    pub fn torque(&self) -> &[f64] {
        &self.tau
    }

    /// The controller's raw output of the last tick (before limiting).
    pub fn raw_output(&self) -> &ControlOutput {
        &self.raw
    }

    /// Clips of the last tick.
    pub fn last_clips(&self) -> &[ClipEvent] {
        &self.events
    }

    /// Clip statistics since construction.
    pub fn stats(&self) -> &ClipStats {
        &self.stats
    }

    /// The latched stop, if any.
    pub fn stopped(&self) -> Option<&SafetyError> {
        self.stop.as_ref()
    }

    /// One control tick: runs the controller, limits its command, and returns the torque
    /// to apply. On a stop it returns the error, and [`SafeController::torque`] holds the
    /// brake torque (gravity compensation and joint damping) to apply instead.
    pub fn tick(&mut self, chain: &Chain, input: &ControlInput) -> Result<&[f64], SafetyError> {
        self.events.clear();
        self.stats.ticks += 1;
        if let Some(cause) = &self.stop {
            let cause = cause.to_string();
            self.brake(chain, input);
            return Err(SafetyError::Stopped { cause });
        }
        let t = input.time_s;
        for (what, values) in [("q", input.q), ("qd", input.qd)] {
            if let Some(j) = values.iter().position(|v| !v.is_finite()) {
                return Err(self.safe_stop(
                    chain,
                    input,
                    SafetyError::NonFiniteState {
                        what,
                        joint: j,
                        value: values[j],
                        time_s: t,
                    },
                ));
            }
        }
        if let Err(source) = self.controller.compute(chain, input, &mut self.raw) {
            let controller = self.controller.name();
            return Err(self.safe_stop(
                chain,
                input,
                SafetyError::Controller { controller, source },
            ));
        }
        let controller = self.controller.name();
        if let Some((what, joint, value)) = self.first_non_finite_command() {
            return Err(self.safe_stop(
                chain,
                input,
                SafetyError::NonFiniteCommand {
                    controller,
                    what,
                    joint,
                    value,
                    time_s: t,
                },
            ));
        }
        let scale = self.force_scale(t);
        if !self.primed {
            self.prime_from_gravity(chain, input.q);
        }
        self.limit_joint_torques(scale, self.limits.torque_rate_nm_per_s * input.dt_s, t);
        Ok(&self.tau)
    }

    /// The first non-finite value of the controller's raw output: what it is, its index
    /// and the value.
    fn first_non_finite_command(&self) -> Option<(&'static str, usize, f64)> {
        let first = |what: &'static str, values: &[f64]| {
            values
                .iter()
                .position(|v| !v.is_finite())
                .map(|j| (what, j, values[j]))
        };
        first("task torque", self.raw.tau_task.as_slice())
            .or_else(|| first("torque", self.raw.tau_rest.as_slice()))
            .or_else(|| first("force", self.raw.force_n.as_slice()))
    }

    /// The Cartesian force limit: the factor on the task torque that brings the raw
    /// force within [`SafetyLimits::max_force_n`] (1 within it; a clip is recorded).
    fn force_scale(&mut self, t: f64) -> f64 {
        let f = self.raw.force_n.norm();
        if f > self.limits.max_force_n {
            let excess = f - self.limits.max_force_n;
            self.stats.force_clips += 1;
            self.stats.force_max_excess_n = self.stats.force_max_excess_n.max(excess);
            self.events.push(ClipEvent {
                kind: ClipKind::CartesianForce,
                joint: None,
                amount: excess,
                time_s: t,
            });
            self.limits.max_force_n / f
        } else {
            1.0
        }
    }

    /// The command `tau_task * scale + tau_rest`, each joint's change since the last
    /// command kept within `max_step` (Nm) and its size within the joint's torque limit
    /// (each clip recorded), into `tau` and `prev`.
    fn limit_joint_torques(&mut self, scale: f64, max_step: f64, t: f64) {
        for i in 0..self.tau.len() {
            let mut tau = self.raw.tau_task[i] * scale + self.raw.tau_rest[i];
            let (lo, hi) = (self.prev[i] - max_step, self.prev[i] + max_step);
            if tau < lo || tau > hi {
                let clipped = tau.clamp(lo, hi);
                let amount = (tau - clipped).abs();
                self.stats.rate_clips[i] += 1;
                self.stats.rate_max_nm[i] = self.stats.rate_max_nm[i].max(amount);
                self.events.push(ClipEvent {
                    kind: ClipKind::TorqueRate,
                    joint: Some(i),
                    amount,
                    time_s: t,
                });
                tau = clipped;
            }
            let limit = self.limits.torque_nm[i];
            if tau.abs() > limit {
                let amount = tau.abs() - limit;
                self.stats.torque_clips[i] += 1;
                self.stats.torque_max_nm[i] = self.stats.torque_max_nm[i].max(amount);
                self.events.push(ClipEvent {
                    kind: ClipKind::JointTorque,
                    joint: Some(i),
                    amount,
                    time_s: t,
                });
                tau = tau.clamp(-limit, limit);
            }
            self.tau[i] = tau;
            self.prev[i] = tau;
        }
    }

    fn safe_stop(
        &mut self,
        chain: &Chain,
        input: &ControlInput,
        error: SafetyError,
    ) -> SafetyError {
        self.stop = Some(error.clone());
        self.brake(chain, input);
        error
    }

    /// The brake: gravity compensation plus joint damping, within the torque limits;
    /// zero torque if the state itself is not finite.
    fn brake(&mut self, chain: &Chain, input: &ControlInput) {
        let q_ok = input.q.iter().all(|v| v.is_finite());
        let qd_ok = input.qd.iter().all(|v| v.is_finite());
        if q_ok {
            chain.gravity_torques(input.q, &mut self.ws, &mut self.tau);
        } else {
            self.tau.fill(0.0);
        }
        for i in 0..self.tau.len() {
            if q_ok && qd_ok {
                self.tau[i] -= self.brake_damping * input.qd[i];
            }
            let limit = self.limits.torque_nm[i];
            self.tau[i] = self.tau[i].clamp(-limit, limit);
            self.prev[i] = self.tau[i];
        }
    }
}

/// The Cartesian force limit from recorded forces (N): `margin` times the `quantile`
/// (0..1, 1 = the maximum) of the force norms. The paper clips to "preset maximum
/// torques computed from the demonstrations"; this is its Cartesian counterpart.
pub fn force_limit_from_demonstrations(
    forces: &[Vector3<f64>],
    quantile: f64,
    margin: f64,
) -> Result<f64, SafetyError> {
    if forces.is_empty() {
        return Err(SafetyError::BadDemonstrations("no forces recorded".into()));
    }
    if !((0.0..=1.0).contains(&quantile) && margin.is_finite() && margin > 0.0) {
        return Err(SafetyError::BadDemonstrations(format!(
            "quantile {quantile} must be in [0, 1] and margin {margin} positive"
        )));
    }
    let mut norms = Vec::with_capacity(forces.len());
    for (k, f) in forces.iter().enumerate() {
        if !f.iter().all(|v| v.is_finite()) {
            return Err(SafetyError::BadDemonstrations(format!(
                "force sample {k} is not finite: {f:?}"
            )));
        }
        norms.push(f.norm());
    }
    norms.sort_by(f64::total_cmp);
    let index = ((norms.len() - 1) as f64 * quantile).round() as usize;
    let limit = norms[index] * margin;
    if limit <= 0.0 {
        return Err(SafetyError::BadDemonstrations(
            "all recorded forces are zero".into(),
        ));
    }
    Ok(limit)
}

/// Per-joint torque limits from demonstrations (the paper's "preset maximum torques"):
/// `margin * max_k |J_v(q_k)^T f_k|_i`, capped by the URDF effort limits. `samples` are
/// (joint positions, control force at the tip in N) pairs.
pub fn torque_limits_from_demonstrations(
    chain: &Chain,
    samples: &[(Vec<f64>, Vector3<f64>)],
    margin: f64,
) -> Result<Vec<f64>, SafetyError> {
    if samples.is_empty() {
        return Err(SafetyError::BadDemonstrations("no samples recorded".into()));
    }
    let n = chain.dof();
    let mut ws = chain.workspace();
    let mut jac = DMatrix::zeros(6, n);
    let mut out = vec![0.0f64; n];
    for (k, (q, f)) in samples.iter().enumerate() {
        chain
            .check_joints("q", q)
            .map_err(|e| SafetyError::BadDemonstrations(format!("sample {k}: {e}")))?;
        chain.jacobian(q, &mut ws, &mut jac);
        for (i, o) in out.iter_mut().enumerate() {
            let t = jac[(0, i)] * f.x + jac[(1, i)] * f.y + jac[(2, i)] * f.z;
            *o = o.max(t.abs());
        }
    }
    Ok(out
        .iter()
        .zip(&chain.joints)
        .map(|(t, j)| (t * margin).clamp(1e-3, j.effort_limit))
        .collect())
}
