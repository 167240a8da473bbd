//! Headless arm simulation at a fixed step (1 kHz by default): forward dynamics under
//! joint torques with URDF damping, torque saturation and hard joint limits, integrated
//! by RK4 or semi-implicit (symplectic) Euler. External forces (contacts, the person's
//! push) enter as wrenches mapped through the link Jacobians.

use nalgebra::{DMatrix, Isometry3, Vector3};

use super::dynamics::{DynamicsError, Workspace};
use super::model::Chain;

/// The integration scheme of [`ArmSim`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Integrator {
    /// Classical 4th-order Runge-Kutta on (q, qd): 4 dynamics evaluations per step.
    Rk4,
    /// Semi-implicit Euler (qd first, then q with the new qd): symplectic, 1 evaluation.
    SemiImplicitEuler,
}

/// Joint-space state of the arm.
#[derive(Debug, Clone, PartialEq)]
pub struct ArmState {
    /// Joint positions (rad / m), root to tip.
    pub q: Vec<f64>,
    /// Joint velocities (rad/s / m/s).
    pub qd: Vec<f64>,
    /// Simulated time (s).
    pub time_s: f64,
}

/// An external wrench on one body of the arm, root frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExternalWrench {
    /// Index of the moving body (0 = the body of the first joint).
    pub body: usize,
    /// Application point (m, root frame).
    pub point: Vector3<f64>,
    /// Force (N).
    pub force: Vector3<f64>,
    /// Moment (N m).
    pub moment: Vector3<f64>,
}

/// The simulated arm: its chain, state and preallocated buffers.
#[derive(Debug, Clone)]
pub struct ArmSim {
    pub chain: Chain,
    pub state: ArmState,
    /// Step (s); 1e-3 for 1 kHz.
    pub dt_s: f64,
    pub integrator: Integrator,
    /// Clamp applied torques to the URDF effort limits (the actuators' saturation).
    pub saturate_torques: bool,
    ws: Workspace,
    /// Kinematics of the current state for the read-only queries ([`ArmSim::tip_pose`],
    /// [`ArmSim::body_poses`], [`ArmSim::point_velocity`]), computed once per state:
    /// `view_q` is the configuration they hold (NaN before the first query).
    view_ws: Workspace,
    view_q: Vec<f64>,
    view_tip: Isometry3<f64>,
    mass: DMatrix<f64>,
    tau: Vec<f64>,
    k: [Vec<f64>; 8],
    tmp_q: Vec<f64>,
    tmp_qd: Vec<f64>,
    cmd: Vec<f64>,
    limit_dir: Vec<f64>,
    limit_factor: DMatrix<f64>,
    /// How many times a joint limit stopped a joint in the last step.
    pub limit_hits: usize,
}

impl ArmSim {
    /// A simulation of `chain` at rest at `q0`, stepping `dt_s`.
    pub fn new(chain: Chain, q0: &[f64], dt_s: f64) -> Result<Self, DynamicsError> {
        chain.check_joints("q0", q0)?;
        let n = chain.dof();
        Ok(Self {
            ws: chain.workspace(),
            view_ws: chain.workspace(),
            view_q: vec![f64::NAN; n],
            view_tip: Isometry3::identity(),
            mass: DMatrix::zeros(n, n),
            tau: vec![0.0; n],
            k: std::array::from_fn(|_| vec![0.0; n]),
            tmp_q: vec![0.0; n],
            tmp_qd: vec![0.0; n],
            cmd: vec![0.0; n],
            limit_dir: vec![0.0; n],
            limit_factor: DMatrix::zeros(n, n),
            state: ArmState {
                q: q0.to_vec(),
                qd: vec![0.0; n],
                time_s: 0.0,
            },
            chain,
            dt_s,
            integrator: Integrator::Rk4,
            saturate_torques: true,
            limit_hits: 0,
        })
    }

    /// Brings the query kinematics up to the current configuration (the app asks for the
    /// tip, the bodies and contact-point velocities several times per step).
    fn update_view(&mut self) {
        if self.view_q != self.state.q {
            self.view_tip = self.chain.kinematics(&self.state.q, &mut self.view_ws);
            self.view_q.copy_from_slice(&self.state.q);
        }
    }

    /// The tip pose at the current state.
    pub fn tip_pose(&mut self) -> Isometry3<f64> {
        self.update_view();
        self.view_tip
    }

    /// Body frames in the root frame at the current state (for drawing and contacts).
    pub fn body_poses(&mut self) -> &[Isometry3<f64>] {
        self.update_view();
        &self.view_ws.poses
    }

    /// The velocity (m/s, root frame) of the point `p` (root frame) on moving body `body`
    /// at the current state, e.g. a contact point.
    pub fn point_velocity(&mut self, body: usize, p: &Vector3<f64>) -> Vector3<f64> {
        self.update_view();
        self.chain
            .point_velocity(body, p, &self.state.qd, &self.view_ws)
    }

    /// Total mechanical energy (kinetic + potential, J) at the current state.
    pub fn energy(&mut self) -> f64 {
        self.chain
            .kinetic_energy(&self.state.q, &self.state.qd, &mut self.ws)
            + self.chain.potential_energy(&self.state.q, &mut self.ws)
    }

    /// Advances one step under joint torques `tau` (N m / N) and external wrenches
    /// (held constant over the step).
    pub fn step(&mut self, tau: &[f64], wrenches: &[ExternalWrench]) -> Result<(), DynamicsError> {
        self.step_inner(tau, wrenches, None)
    }

    fn step_inner(
        &mut self,
        tau: &[f64],
        wrenches: &[ExternalWrench],
        tip_force: Option<&Vector3<f64>>,
    ) -> Result<(), DynamicsError> {
        self.chain.check_joints("tau", tau)?;
        let n = self.chain.dof();
        self.tau.copy_from_slice(tau);
        if self.saturate_torques {
            for (t, j) in self.tau.iter_mut().zip(&self.chain.joints) {
                *t = t.clamp(-j.effort_limit, j.effort_limit);
            }
        }
        // The kinematics at the step's start, when the wrenches need them, also serve
        // the first dynamics evaluation.
        let kinematics_at_start = !wrenches.is_empty() || tip_force.is_some();
        if kinematics_at_start {
            let tip = self
                .chain
                .kinematics(&self.state.q, &mut self.ws)
                .translation
                .vector;
            if let Some(f) = tip_force {
                self.chain.add_wrench_torques(
                    n - 1,
                    &tip,
                    f,
                    &Vector3::zeros(),
                    &self.ws,
                    &mut self.tau,
                );
            }
            for w in wrenches {
                self.chain.add_wrench_torques(
                    w.body,
                    &w.point,
                    &w.force,
                    &w.moment,
                    &self.ws,
                    &mut self.tau,
                );
            }
        }
        let h = self.dt_s;
        match self.integrator {
            Integrator::SemiImplicitEuler => {
                let [qdd, ..] = &mut self.k;
                if !kinematics_at_start {
                    self.chain.kinematics(&self.state.q, &mut self.ws);
                }
                self.chain.forward_dynamics_after_kinematics(
                    &self.state.qd,
                    &self.tau,
                    &mut self.ws,
                    &mut self.mass,
                    qdd,
                )?;
                for (i, acc) in qdd.iter().enumerate().take(n) {
                    self.state.qd[i] += h * acc;
                    self.state.q[i] += h * self.state.qd[i];
                }
            }
            Integrator::Rk4 => {
                // k[0..4]: accelerations, k[4..8]: velocities at the four stages.
                let (acc, vel) = self.k.split_at_mut(4);
                let weights = [0.0, 0.5, 0.5, 1.0];
                for s in 0..4 {
                    for i in 0..n {
                        if s == 0 {
                            self.tmp_q[i] = self.state.q[i];
                            self.tmp_qd[i] = self.state.qd[i];
                        } else {
                            self.tmp_q[i] = self.state.q[i] + weights[s] * h * vel[s - 1][i];
                            self.tmp_qd[i] = self.state.qd[i] + weights[s] * h * acc[s - 1][i];
                        }
                    }
                    vel[s].copy_from_slice(&self.tmp_qd);
                    if s > 0 || !kinematics_at_start {
                        self.chain.kinematics(&self.tmp_q, &mut self.ws);
                    }
                    self.chain.forward_dynamics_after_kinematics(
                        &self.tmp_qd,
                        &self.tau,
                        &mut self.ws,
                        &mut self.mass,
                        &mut acc[s],
                    )?;
                }
                for i in 0..n {
                    self.state.q[i] +=
                        h / 6.0 * (vel[0][i] + 2.0 * vel[1][i] + 2.0 * vel[2][i] + vel[3][i]);
                    self.state.qd[i] +=
                        h / 6.0 * (acc[0][i] + 2.0 * acc[1][i] + 2.0 * acc[2][i] + acc[3][i]);
                }
            }
        }
        self.enforce_limits()?;
        self.state.time_s += h;
        if let Some(i) = self
            .state
            .q
            .iter()
            .chain(&self.state.qd)
            .position(|v| !v.is_finite())
        {
            return Err(DynamicsError::NonFinite {
                what: "state after step",
                index: i % n,
                value: f64::NAN,
            });
        }
        Ok(())
    }
}

impl ArmSim {
    /// Hard joint limits as an inelastic stop: a joint past its limit is put back on it,
    /// and a joint-space impulse `M^-1 e_i lambda` cancels its velocity into the limit.
    /// Unlike zeroing `qd_i`, the impulse is what a rigid stop exerts, so it never adds
    /// kinetic energy. Several joints at their limits are resolved in a few sweeps.
    fn enforce_limits(&mut self) -> Result<(), DynamicsError> {
        self.limit_hits = 0;
        let mut any = false;
        for (i, j) in self.chain.joints.iter().enumerate() {
            if self.state.q[i] < j.lower {
                self.state.q[i] = j.lower;
                any = true;
                self.limit_hits += 1;
            } else if self.state.q[i] > j.upper {
                self.state.q[i] = j.upper;
                any = true;
                self.limit_hits += 1;
            }
        }
        if !any {
            return Ok(());
        }
        let n = self.chain.dof();
        self.chain
            .mass_matrix(&self.state.q, &mut self.ws, &mut self.mass);
        let mut chol = std::mem::take(&mut self.limit_dir);
        let factor = &mut self.limit_factor;
        factor.copy_from(&self.mass);
        super::dynamics::cholesky_in_place(factor)?;
        for _sweep in 0..8 {
            let mut changed = false;
            for i in 0..n {
                let j = &self.chain.joints[i];
                let into_limit = (self.state.q[i] <= j.lower && self.state.qd[i] < 0.0)
                    || (self.state.q[i] >= j.upper && self.state.qd[i] > 0.0);
                if !into_limit {
                    continue;
                }
                chol.fill(0.0);
                chol[i] = 1.0;
                super::dynamics::cholesky_solve_in_place(factor, &mut chol);
                let lambda = -self.state.qd[i] / chol[i];
                for (v, c) in self.state.qd.iter_mut().zip(&chol) {
                    *v += lambda * c;
                }
                self.state.qd[i] = 0.0;
                changed = true;
            }
            if !changed {
                break;
            }
        }
        self.limit_dir = chol;
        Ok(())
    }

    /// One closed-loop step: the limited controller computes the torque from the current
    /// state and the measured tip force `f_ext_n` (also applied to the arm at the tip),
    /// then the arm advances. A safety stop is returned as `Ok(Some(_))` after applying
    /// the brake torque; the simulation itself only fails on a dynamics error.
    pub fn step_controlled(
        &mut self,
        controller: &mut super::safety::SafeController,
        f_ext_n: &Vector3<f64>,
        wrenches: &[ExternalWrench],
    ) -> Result<Option<super::safety::SafetyError>, DynamicsError> {
        let stop = self.tick_controller(controller, f_ext_n);
        self.advance_commanded(controller.torque(), f_ext_n, wrenches)
            .map(|()| stop)
    }

    /// The control half of [`Self::step_controlled`]: the limited controller's torque for
    /// the current state and the measured tip force (read it from
    /// [`SafeController::torque`](super::safety::SafeController::torque)); a safety stop
    /// is returned after the brake torque is set.
    pub fn tick_controller(
        &self,
        controller: &mut super::safety::SafeController,
        f_ext_n: &Vector3<f64>,
    ) -> Option<super::safety::SafetyError> {
        let input = super::control::ControlInput {
            time_s: self.state.time_s,
            dt_s: self.dt_s,
            q: &self.state.q,
            qd: &self.state.qd,
            f_ext_n: *f_ext_n,
        };
        controller.tick(&self.chain, &input).err()
    }

    /// The integration half of [`Self::step_controlled`]: the arm advances one step under
    /// the joint torques `tau`, the tip force `f_ext_n` (at the tip) and `wrenches`.
    pub fn advance_commanded(
        &mut self,
        tau: &[f64],
        f_ext_n: &Vector3<f64>,
        wrenches: &[ExternalWrench],
    ) -> Result<(), DynamicsError> {
        let mut cmd = std::mem::take(&mut self.cmd);
        cmd.copy_from_slice(tau);
        let tip_force = (f_ext_n.norm_squared() > 0.0).then_some(f_ext_n);
        let result = self.step_inner(&cmd, wrenches, tip_force);
        self.cmd = cmd;
        result
    }
}
