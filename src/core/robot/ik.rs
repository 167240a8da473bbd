//! Inverse kinematics for placing the arm: damped least squares on the tip position with
//! the tip orientation held, used to start runs and recordings at a scene's start point
//! (initial conditions only; the motion itself is always integrated by the dynamics).

use nalgebra::{DMatrix, DVector, Isometry3, Vector3};

use super::dynamics::orientation_error;
use super::model::Chain;

/// Why no configuration was found.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum IkError {
    #[error("IK target {target:?} is not finite")]
    NotFinite { target: [f64; 3] },
    #[error("IK seed has {found} joint values, the chain has {expected}")]
    SeedLength { expected: usize, found: usize },
    #[error(
        "IK did not reach {target:?}: {residual_m:.4} m away after {iterations} iterations (out of reach or against a joint limit)"
    )]
    NotReached {
        target: [f64; 3],
        residual_m: f64,
        iterations: usize,
    },
}

/// Joint values that put the tip at `target` (root frame, m) with the orientation of the
/// tip at `seed`, within `tolerance_m`. Joint limits are respected by clamping.
pub fn position_ik(
    chain: &Chain,
    target: &Vector3<f64>,
    seed: &[f64],
    tolerance_m: f64,
) -> Result<Vec<f64>, IkError> {
    let target_arr = [target.x, target.y, target.z];
    if !target.iter().all(|v| v.is_finite()) {
        return Err(IkError::NotFinite { target: target_arr });
    }
    let n = chain.dof();
    if seed.len() != n {
        return Err(IkError::SeedLength {
            expected: n,
            found: seed.len(),
        });
    }
    let mut ws = chain.workspace();
    let mut jac = DMatrix::zeros(6, n);
    let mut q = seed.to_vec();
    let orientation = chain.kinematics(seed, &mut ws).rotation;
    const ITERATIONS: usize = 500;
    const DAMPING: f64 = 1e-2;
    let mut residual = f64::INFINITY;
    for _ in 0..ITERATIONS {
        let tip: Isometry3<f64> = chain.jacobian(&q, &mut ws, &mut jac);
        let dp = target - tip.translation.vector;
        residual = dp.norm();
        if residual <= tolerance_m {
            return Ok(q);
        }
        let dr = orientation_error(&orientation, &tip.rotation);
        let mut err = DVector::zeros(6);
        // Steps of at most 5 cm keep the linearisation honest.
        let scale = (0.05 / residual).min(1.0);
        err.rows_mut(0, 3).copy_from(&(dp * scale));
        err.rows_mut(3, 3).copy_from(&(dr * 0.5));
        let jjt = &jac * jac.transpose() + DMatrix::identity(6, 6) * (DAMPING * DAMPING);
        let Some(step) = jjt.cholesky().map(|c| jac.transpose() * c.solve(&err)) else {
            break;
        };
        for (i, (qi, joint)) in q.iter_mut().zip(&chain.joints).enumerate() {
            *qi += step[i];
            if joint.lower < joint.upper {
                *qi = qi.clamp(joint.lower, joint.upper);
            }
        }
    }
    Err(IkError::NotReached {
        target: target_arr,
        residual_m: residual,
        iterations: ITERATIONS,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::{PANDA_READY, panda};

    #[test]
    fn reaches_points_of_the_transport_workspace_and_keeps_the_orientation() {
        let chain = panda();
        let mut ws = chain.workspace();
        let ready = chain.kinematics(&PANDA_READY, &mut ws);
        for target in [
            Vector3::new(0.45, -0.3, 0.2),
            Vector3::new(0.45, 0.3, 0.2),
            Vector3::new(0.55, 0.0, 0.35),
        ] {
            let q = position_ik(&chain, &target, &PANDA_READY, 1e-5).unwrap();
            let tip = chain.kinematics(&q, &mut ws);
            assert!((tip.translation.vector - target).norm() <= 1e-5);
            assert!(tip.rotation.angle_to(&ready.rotation) < 1e-2);
            for (v, j) in q.iter().zip(&chain.joints) {
                assert!(*v >= j.lower - 1e-12 && *v <= j.upper + 1e-12);
            }
        }
    }

    #[test]
    fn an_unreachable_target_is_an_error() {
        let chain = panda();
        let far = Vector3::new(3.0, 0.0, 0.3);
        assert!(matches!(
            position_ik(&chain, &far, &PANDA_READY, 1e-4),
            Err(IkError::NotReached { .. })
        ));
        assert!(matches!(
            position_ik(
                &chain,
                &Vector3::new(f64::NAN, 0.0, 0.0),
                &PANDA_READY,
                1e-4
            ),
            Err(IkError::NotFinite { .. })
        ));
    }
}
