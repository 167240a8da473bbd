//! Kinematics and rigid-body dynamics of a [`Chain`]: forward kinematics, the geometric
//! Jacobian, recursive Newton-Euler inverse dynamics (RNEA), the composite-rigid-body
//! mass matrix (CRBA) and forward dynamics by a Cholesky solve.
//!
//! Everything is expressed in the root frame (gravity `Chain::gravity`, -z by default),
//! SI units. Every routine works in a preallocated [`Workspace`] and writes into
//! caller-owned slices or matrices, so the 1 kHz paths do not allocate.
//!
//! RNEA uses 3-vectors in the root frame (Craig, *Introduction to Robotics*, ch. 6;
//! Siciliano et al., *Robotics*, sec. 7.5); CRBA uses 6-D spatial inertias about the
//! root origin (Featherstone, *Rigid Body Dynamics Algorithms*, ch. 6). The two are
//! separate formulations, so the tests check one against the other.

use nalgebra::{
    DMatrix, Isometry3, Matrix3, Matrix6, Point3, Translation3, UnitQuaternion, Vector3, Vector6,
};

use super::model::{Chain, JointKind};

/// Errors of the dynamics routines.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
#[non_exhaustive]
pub enum DynamicsError {
    #[error("expected {expected} joint values in {what}, got {got}")]
    WrongLength {
        what: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("{what}[{index}] is {value}, not a finite number")]
    NonFinite {
        what: &'static str,
        index: usize,
        value: f64,
    },
    #[error(
        "the mass matrix is not positive definite (pivot {pivot} = {value:e}); a body without mass?"
    )]
    SingularMass { pivot: usize, value: f64 },
}

/// Preallocated buffers for one chain. Make one per thread of work with
/// [`Chain::workspace`].
#[derive(Debug, Clone)]
pub struct Workspace {
    /// Body frames in the root frame, after the last kinematics update.
    pub poses: Vec<Isometry3<f64>>,
    /// Joint axes in the root frame.
    pub axes: Vec<Vector3<f64>>,
    /// Joint (= body frame) origins in the root frame.
    pub origins: Vec<Vector3<f64>>,
    /// Body centres of mass in the root frame.
    pub coms: Vec<Vector3<f64>>,
    /// Body inertias about their centres of mass, root axes.
    pub inertias: Vec<Matrix3<f64>>,
    omega: Vec<Vector3<f64>>,
    alpha: Vec<Vector3<f64>>,
    acc: Vec<Vector3<f64>>,
    force: Vec<Vector3<f64>>,
    moment: Vec<Vector3<f64>>,
    composite: Vec<Matrix6<f64>>,
    motion: Vec<Vector6<f64>>,
    /// Scratch for forward dynamics: the factorised mass matrix.
    chol: DMatrix<f64>,
    /// Scratch vectors of length n.
    pub(crate) scratch: [Vec<f64>; 4],
}

impl Chain {
    /// Buffers for this chain's dynamics.
    pub fn workspace(&self) -> Workspace {
        let n = self.dof();
        Workspace {
            poses: vec![Isometry3::identity(); n],
            axes: vec![Vector3::zeros(); n],
            origins: vec![Vector3::zeros(); n],
            coms: vec![Vector3::zeros(); n],
            inertias: vec![Matrix3::zeros(); n],
            omega: vec![Vector3::zeros(); n],
            alpha: vec![Vector3::zeros(); n],
            acc: vec![Vector3::zeros(); n],
            force: vec![Vector3::zeros(); n],
            moment: vec![Vector3::zeros(); n],
            composite: vec![Matrix6::zeros(); n],
            motion: vec![Vector6::zeros(); n],
            chol: DMatrix::zeros(n, n),
            scratch: std::array::from_fn(|_| vec![0.0; n]),
        }
    }

    /// Checks a joint vector's length and values.
    pub fn check_joints(&self, what: &'static str, values: &[f64]) -> Result<(), DynamicsError> {
        if values.len() != self.dof() {
            return Err(DynamicsError::WrongLength {
                what,
                expected: self.dof(),
                got: values.len(),
            });
        }
        match values.iter().position(|v| !v.is_finite()) {
            Some(index) => Err(DynamicsError::NonFinite {
                what,
                index,
                value: values[index],
            }),
            None => Ok(()),
        }
    }

    /// Forward kinematics: fills the body poses, axes, origins, COMs and inertias of
    /// `ws` at `q` and returns the tip pose in the root frame.
    pub fn kinematics(&self, q: &[f64], ws: &mut Workspace) -> Isometry3<f64> {
        let mut parent = Isometry3::identity();
        for (i, joint) in self.joints.iter().enumerate() {
            let motion = match joint.kind {
                JointKind::Revolute => Isometry3::from_parts(
                    Translation3::identity(),
                    UnitQuaternion::from_axis_angle(&joint.axis, q[i]),
                ),
                JointKind::Prismatic => Isometry3::from_parts(
                    Translation3::from(joint.axis.into_inner() * q[i]),
                    UnitQuaternion::identity(),
                ),
            };
            let pose = parent * joint.origin * motion;
            let r = pose.rotation.to_rotation_matrix();
            let body = &self.bodies[i];
            ws.poses[i] = pose;
            ws.axes[i] = r * joint.axis.into_inner();
            ws.origins[i] = pose.translation.vector;
            ws.coms[i] = (pose * Point3::from(body.com)).coords;
            ws.inertias[i] = r.matrix() * body.inertia * r.matrix().transpose();
            parent = pose;
        }
        parent * self.tip_offset
    }

    /// The tip pose at `q` (root frame).
    pub fn tip_pose(&self, q: &[f64], ws: &mut Workspace) -> Isometry3<f64> {
        self.kinematics(q, ws)
    }

    /// The geometric Jacobian of the tip frame origin at `q`: 6 x n, rows 0-2 linear
    /// velocity, rows 3-5 angular velocity, root frame. Returns the tip pose.
    pub fn jacobian(
        &self,
        q: &[f64],
        ws: &mut Workspace,
        jac: &mut DMatrix<f64>,
    ) -> Isometry3<f64> {
        let tip = self.kinematics(q, ws);
        self.jacobian_at(&tip.translation.vector, self.dof(), ws, jac);
        tip
    }

    /// The 6 x n geometric Jacobian of a point `p` (root frame) rigidly attached to body
    /// `upto - 1`, after [`Chain::kinematics`]; columns from `upto` on are zero.
    pub fn jacobian_at(
        &self,
        p: &Vector3<f64>,
        upto: usize,
        ws: &Workspace,
        jac: &mut DMatrix<f64>,
    ) {
        for (i, joint) in self.joints.iter().enumerate() {
            let z = ws.axes[i];
            let (lin, ang) = if i >= upto {
                (Vector3::zeros(), Vector3::zeros())
            } else {
                match joint.kind {
                    JointKind::Revolute => (z.cross(&(p - ws.origins[i])), z),
                    JointKind::Prismatic => (z, Vector3::zeros()),
                }
            };
            for r in 0..3 {
                jac[(r, i)] = lin[r];
                jac[(r + 3, i)] = ang[r];
            }
        }
    }

    /// The velocity (m/s, root frame) of the point `p` (root frame) rigidly attached to
    /// body `body`, at joint velocities `qd`, after [`Chain::kinematics`]:
    /// `sum_{i <= body} J_i(p) qd_i`. No Jacobian is formed.
    pub fn point_velocity(
        &self,
        body: usize,
        p: &Vector3<f64>,
        qd: &[f64],
        ws: &Workspace,
    ) -> Vector3<f64> {
        let mut v = Vector3::zeros();
        for (i, joint) in self.joints.iter().enumerate().take(body + 1) {
            let z = ws.axes[i];
            v += match joint.kind {
                JointKind::Revolute => z.cross(&(p - ws.origins[i])) * qd[i],
                JointKind::Prismatic => z * qd[i],
            };
        }
        v
    }

    /// Adds to `tau` the joint torques `J_p^T [f; m]` that a force `f` (N) at point `p`
    /// and a moment `m` (N m), both root frame, on body `body` produce, after
    /// [`Chain::kinematics`]. No Jacobian is formed.
    pub fn add_wrench_torques(
        &self,
        body: usize,
        p: &Vector3<f64>,
        f: &Vector3<f64>,
        m: &Vector3<f64>,
        ws: &Workspace,
        tau: &mut [f64],
    ) {
        for (i, joint) in self.joints.iter().enumerate().take(body + 1) {
            let z = ws.axes[i];
            tau[i] += match joint.kind {
                JointKind::Revolute => z.dot(&(m + (p - ws.origins[i]).cross(f))),
                JointKind::Prismatic => z.dot(f),
            };
        }
    }

    /// Recursive Newton-Euler inverse dynamics: the joint torques
    /// `tau = M(q) qdd + C(q, qd) qd + g(q)` (gravity term only if `with_gravity`),
    /// joint armature included (`M` has it on its diagonal).
    /// Joint friction is not included (see [`Chain::friction_torques`]).
    pub fn rnea(
        &self,
        q: &[f64],
        qd: &[f64],
        qdd: &[f64],
        with_gravity: bool,
        ws: &mut Workspace,
        tau: &mut [f64],
    ) {
        self.kinematics(q, ws);
        self.rnea_after_kinematics(qd, qdd, with_gravity, ws, tau);
    }

    /// [`Chain::rnea`] when `ws` already holds the kinematics at `q`.
    pub fn rnea_after_kinematics(
        &self,
        qd: &[f64],
        qdd: &[f64],
        with_gravity: bool,
        ws: &mut Workspace,
        tau: &mut [f64],
    ) {
        let n = self.dof();
        // Forward pass: velocities and accelerations (gravity as a base acceleration).
        let mut omega = Vector3::zeros();
        let mut alpha = Vector3::zeros();
        let mut acc = if with_gravity {
            -self.gravity
        } else {
            Vector3::zeros()
        };
        let mut prev_origin = Vector3::zeros();
        for i in 0..n {
            let z = ws.axes[i];
            let r = ws.origins[i] - prev_origin;
            let mut a = acc + alpha.cross(&r) + omega.cross(&omega.cross(&r));
            match self.joints[i].kind {
                JointKind::Revolute => {
                    alpha += z * qdd[i] + omega.cross(&(z * qd[i]));
                    omega += z * qd[i];
                }
                JointKind::Prismatic => {
                    a += z * qdd[i] + 2.0 * qd[i] * omega.cross(&z);
                }
            }
            acc = a;
            ws.omega[i] = omega;
            ws.alpha[i] = alpha;
            ws.acc[i] = acc;
            prev_origin = ws.origins[i];
        }
        // Backward pass: forces and moments about each joint origin.
        let mut f_next = Vector3::zeros();
        let mut n_next = Vector3::zeros();
        let mut next_origin = Vector3::zeros();
        for i in (0..n).rev() {
            let m = self.bodies[i].mass;
            let c = ws.coms[i] - ws.origins[i];
            let (w, al) = (ws.omega[i], ws.alpha[i]);
            let a_com = ws.acc[i] + al.cross(&c) + w.cross(&w.cross(&c));
            let inertia = &ws.inertias[i];
            let f_body = a_com * m;
            let n_body = inertia * al + w.cross(&(inertia * w));
            let f = f_body + f_next;
            let lever = if i + 1 < n {
                next_origin - ws.origins[i]
            } else {
                Vector3::zeros()
            };
            let mom = n_body + n_next + c.cross(&f_body) + lever.cross(&f_next);
            tau[i] = match self.joints[i].kind {
                JointKind::Revolute => ws.axes[i].dot(&mom),
                JointKind::Prismatic => ws.axes[i].dot(&f),
            } + self.joints[i].armature * qdd[i];
            ws.force[i] = f;
            ws.moment[i] = mom;
            f_next = f;
            n_next = mom;
            next_origin = ws.origins[i];
        }
    }

    /// Gravity torques `g(q)` (N m / N).
    pub fn gravity_torques(&self, q: &[f64], ws: &mut Workspace, tau: &mut [f64]) {
        let n = self.dof();
        let mut zeros = std::mem::take(&mut ws.scratch[3]);
        zeros[..n].fill(0.0);
        self.rnea(q, &zeros, &zeros, true, ws, tau);
        ws.scratch[3] = zeros;
    }

    /// Coriolis and centrifugal torques `C(q, qd) qd`.
    pub fn coriolis_torques(&self, q: &[f64], qd: &[f64], ws: &mut Workspace, tau: &mut [f64]) {
        let mut zeros = std::mem::take(&mut ws.scratch[3]);
        zeros.fill(0.0);
        self.rnea(q, qd, &zeros, false, ws, tau);
        ws.scratch[3] = zeros;
    }

    /// Bias torques `C(q, qd) qd + g(q)`.
    pub fn bias_torques(&self, q: &[f64], qd: &[f64], ws: &mut Workspace, tau: &mut [f64]) {
        let mut zeros = std::mem::take(&mut ws.scratch[3]);
        zeros.fill(0.0);
        self.rnea(q, qd, &zeros, true, ws, tau);
        ws.scratch[3] = zeros;
    }

    /// Joint friction torques from the URDF's `<dynamics damping friction>`: viscous
    /// damping plus smoothed Coulomb friction ([`super::model::ChainJoint::friction_torque`]).
    pub fn friction_torques(&self, qd: &[f64], tau: &mut [f64]) {
        for (i, j) in self.joints.iter().enumerate() {
            tau[i] = j.friction_torque(qd[i]);
        }
    }

    /// The joint-space mass matrix `M(q)` by the composite-rigid-body algorithm, plus the
    /// joint armature on the diagonal.
    pub fn mass_matrix(&self, q: &[f64], ws: &mut Workspace, mass: &mut DMatrix<f64>) {
        self.kinematics(q, ws);
        self.mass_matrix_after_kinematics(ws, mass);
    }

    /// [`Chain::mass_matrix`] when `ws` already holds the kinematics at `q`.
    pub fn mass_matrix_after_kinematics(&self, ws: &mut Workspace, mass: &mut DMatrix<f64>) {
        let n = self.dof();
        let mut composite = Matrix6::zeros();
        for i in (0..n).rev() {
            composite += spatial_inertia(self.bodies[i].mass, &ws.coms[i], &ws.inertias[i]);
            ws.composite[i] = composite;
            let z = ws.axes[i];
            ws.motion[i] = match self.joints[i].kind {
                JointKind::Revolute => {
                    let v = ws.origins[i].cross(&z);
                    Vector6::new(z.x, z.y, z.z, v.x, v.y, v.z)
                }
                JointKind::Prismatic => Vector6::new(0.0, 0.0, 0.0, z.x, z.y, z.z),
            };
        }
        for j in 0..n {
            let force = ws.composite[j] * ws.motion[j];
            for i in 0..=j {
                let mij = ws.motion[i].dot(&force);
                mass[(i, j)] = mij;
                mass[(j, i)] = mij;
            }
            mass[(j, j)] += self.joints[j].armature;
        }
    }

    /// Forward dynamics: `qdd = M(q)^-1 (tau - C(q, qd) qd - g(q) + tau_f(qd))`, the URDF's
    /// joint friction `tau_f` ([`Chain::friction_torques`]) included, by a Cholesky solve
    /// in `ws`. `mass` receives `M(q)`.
    pub fn forward_dynamics(
        &self,
        q: &[f64],
        qd: &[f64],
        tau: &[f64],
        ws: &mut Workspace,
        mass: &mut DMatrix<f64>,
        qdd: &mut [f64],
    ) -> Result<(), DynamicsError> {
        self.kinematics(q, ws);
        self.forward_dynamics_after_kinematics(qd, tau, ws, mass, qdd)
    }

    /// [`Chain::forward_dynamics`] with `ws` already holding the kinematics at `q` (from
    /// [`Chain::kinematics`] at the same configuration).
    pub fn forward_dynamics_after_kinematics(
        &self,
        qd: &[f64],
        tau: &[f64],
        ws: &mut Workspace,
        mass: &mut DMatrix<f64>,
        qdd: &mut [f64],
    ) -> Result<(), DynamicsError> {
        let n = self.dof();
        let mut zeros = std::mem::take(&mut ws.scratch[3]);
        zeros.fill(0.0);
        self.rnea_after_kinematics(qd, &zeros, true, ws, qdd);
        ws.scratch[3] = zeros;
        for i in 0..n {
            qdd[i] = tau[i] - qdd[i] + self.joints[i].friction_torque(qd[i]);
        }
        self.mass_matrix_after_kinematics(ws, mass);
        ws.chol.copy_from(mass);
        cholesky_in_place(&mut ws.chol)?;
        cholesky_solve_in_place(&ws.chol, qdd);
        Ok(())
    }

    /// Kinetic energy `1/2 qd^T M(q) qd` (J), from the body velocities (no M needed).
    pub fn kinetic_energy(&self, q: &[f64], qd: &[f64], ws: &mut Workspace) -> f64 {
        self.kinematics(q, ws);
        let mut omega = Vector3::zeros();
        let mut v = Vector3::zeros(); // velocity of the current body origin
        let mut prev_origin = Vector3::zeros();
        let mut energy = 0.0;
        let links = self.joints.iter().zip(&self.bodies).zip(qd);
        for (i, ((joint, body), &qd_i)) in links.enumerate() {
            let (z, origin) = (ws.axes[i], ws.origins[i]);
            v += omega.cross(&(origin - prev_origin));
            match joint.kind {
                JointKind::Revolute => omega += z * qd_i,
                JointKind::Prismatic => v += z * qd_i,
            }
            let v_com = v + omega.cross(&(ws.coms[i] - origin));
            energy += 0.5 * body.mass * v_com.norm_squared()
                + 0.5 * omega.dot(&(ws.inertias[i] * omega))
                + 0.5 * joint.armature * qd_i * qd_i;
            prev_origin = origin;
        }
        energy
    }

    /// Potential energy in gravity, `-sum m_i g . c_i` (J), zero at the root origin.
    pub fn potential_energy(&self, q: &[f64], ws: &mut Workspace) -> f64 {
        self.kinematics(q, ws);
        (0..self.dof())
            .map(|i| -self.bodies[i].mass * self.gravity.dot(&ws.coms[i]))
            .sum()
    }
}

/// The 6 x 6 spatial inertia (angular rows first) about the root origin of a body of
/// `mass` with centre of mass `c` and rotational inertia `inertia` about it (root axes).
/// Featherstone (2008), eq. (2.63).
fn spatial_inertia(mass: f64, c: &Vector3<f64>, inertia: &Matrix3<f64>) -> Matrix6<f64> {
    let cx = c.cross_matrix();
    let mut out = Matrix6::zeros();
    out.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&(inertia + mass * cx * cx.transpose()));
    out.fixed_view_mut::<3, 3>(0, 3).copy_from(&(mass * cx));
    out.fixed_view_mut::<3, 3>(3, 0)
        .copy_from(&(mass * cx.transpose()));
    out.fixed_view_mut::<3, 3>(3, 3)
        .copy_from(&(Matrix3::identity() * mass));
    out
}

/// In-place Cholesky factorisation `A = L L^T`; the lower triangle receives `L`.
pub fn cholesky_in_place(a: &mut DMatrix<f64>) -> Result<(), DynamicsError> {
    let n = a.nrows();
    for j in 0..n {
        let mut d = a[(j, j)];
        for k in 0..j {
            d -= a[(j, k)] * a[(j, k)];
        }
        if !(d.is_finite() && d > 0.0) {
            return Err(DynamicsError::SingularMass { pivot: j, value: d });
        }
        let d = d.sqrt();
        a[(j, j)] = d;
        for i in j + 1..n {
            let mut s = a[(i, j)];
            for k in 0..j {
                s -= a[(i, k)] * a[(j, k)];
            }
            a[(i, j)] = s / d;
        }
    }
    Ok(())
}

/// Solves `L L^T x = b` in place with the factor from [`cholesky_in_place`].
pub fn cholesky_solve_in_place(l: &DMatrix<f64>, b: &mut [f64]) {
    let n = l.nrows();
    for i in 0..n {
        let mut s = b[i];
        for k in 0..i {
            s -= l[(i, k)] * b[k];
        }
        b[i] = s / l[(i, i)];
    }
    for i in (0..n).rev() {
        let mut s = b[i];
        for k in i + 1..n {
            s -= l[(k, i)] * b[k];
        }
        b[i] = s / l[(i, i)];
    }
}

/// Orientation error vector (rad): the rotation vector taking `current` to `target`,
/// root frame, i.e. `log(target * current^-1)`.
pub fn orientation_error(
    target: &UnitQuaternion<f64>,
    current: &UnitQuaternion<f64>,
) -> Vector3<f64> {
    (target * current.inverse()).scaled_axis()
}
