//! Inverse kinematics for reachability: can the flange take a given pose within the joint
//! limits? Damped least squares on the 6-d pose error (position in metres, orientation as
//! a rotation vector), from the zero pose and seeded random restarts, joints clamped to
//! their limits after every step. Hand-written because it is ten lines on top of our own
//! forward kinematics; an IK crate would bring its own robot description.

use nalgebra::{DMatrix, DVector, Matrix3, Matrix4, Rotation3, Vector3};
use rand::{Rng, SeedableRng};

use super::Arm;

/// Tolerances of a reached pose.
pub const POSITION_TOLERANCE_M: f64 = 1e-4;
pub const ANGLE_TOLERANCE_RAD: f64 = 1e-3;

fn pose_error(current: &Matrix4<f64>, target: &Matrix4<f64>) -> DVector<f64> {
    let p = target.fixed_view::<3, 1>(0, 3) - current.fixed_view::<3, 1>(0, 3);
    let rc: Matrix3<f64> = current.fixed_view::<3, 3>(0, 0).into_owned();
    let rt: Matrix3<f64> = target.fixed_view::<3, 3>(0, 0).into_owned();
    let w = Rotation3::from_matrix_unchecked(rt * rc.transpose()).scaled_axis();
    DVector::from_vec(vec![p.x, p.y, p.z, w.x, w.y, w.z])
}

fn solve_from(arm: &Arm, target: &Matrix4<f64>, mut q: Vec<f64>) -> Option<Vec<f64>> {
    let n = arm.joints();
    let h = 1e-6;
    for _ in 0..150 {
        let t = arm.fk(&q);
        let e = pose_error(&t, target);
        let (pos, ang) = (
            Vector3::new(e[0], e[1], e[2]).norm(),
            Vector3::new(e[3], e[4], e[5]).norm(),
        );
        if pos < POSITION_TOLERANCE_M && ang < ANGLE_TOLERANCE_RAD {
            return Some(q);
        }
        // Numerical Jacobian of the error (degrees in, metres and radians out).
        let mut j = DMatrix::zeros(6, n);
        for k in 0..n {
            let mut qk = q.clone();
            qk[k] += h;
            let ek = pose_error(&arm.fk(&qk), target);
            j.set_column(k, &((&e - ek) / h));
        }
        let jt = j.transpose();
        let jtj = &jt * &j;
        // Damping relative to the Jacobian's scale (degrees in, metres out: ~3e-4 per entry).
        let lambda = 1e-3 * jtj.trace() / n as f64 + 1e-12;
        let step = (jtj + DMatrix::identity(n, n) * lambda)
            .cholesky()?
            .solve(&(&jt * &e));
        for (qi, s) in q.iter_mut().zip(step.iter()) {
            *qi += s.clamp(-20.0, 20.0);
        }
        arm.clamp(&mut q);
    }
    None
}

/// Joint angles (degrees) that put the flange at `target` (base frame, metres), if any are
/// found within the joint limits.
pub fn inverse_kinematics(arm: &Arm, target: &Matrix4<f64>, restarts: usize) -> Option<Vec<f64>> {
    if let Some(q) = solve_from(arm, target, vec![0.0; arm.joints()]) {
        return Some(q);
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    (0..restarts).find_map(|_| {
        let q = arm
            .limits_deg
            .iter()
            .map(|&(lo, hi)| rng.random_range(lo.max(-180.0)..hi.min(180.0)))
            .collect();
        solve_from(arm, target, q)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn poses_of_the_arm_itself_are_reached_and_far_ones_are_not() {
        for arm in [Arm::iiwa14(), Arm::ur10(), Arm::irb140()] {
            let q: Vec<f64> = (0..arm.joints()).map(|i| 20.0 + 7.0 * i as f64).collect();
            let target = arm.fk(&q);
            let found = inverse_kinematics(&arm, &target, 10).expect("its own pose");
            let e = pose_error(&arm.fk(&found), &target);
            assert!(e.norm() < 1e-3, "{}: {e}", arm.name);
            let mut far = target;
            far[(0, 3)] += 5.0;
            assert!(inverse_kinematics(&arm, &far, 3).is_none(), "{}", arm.name);
        }
    }
}
