//! Camera poses around an object (thesis section 6.3.2): a frame at the object's geometric
//! centre, a radius R at which the bounding-box diagonal fills 70% of the image's smaller
//! side, and camera positions on the upper half-sphere given by two angles. Pure.
//!
//! Angle convention (the thesis' figure 6.3 is not in the text we have): `theta` is the
//! azimuth in the object's xy plane from its x axis, `phi` the elevation above that plane
//! (0: level with the centre, 90: straight above). The camera's z axis points at the centre,
//! its x axis stays in the horizontal plane, (sin theta, -cos theta, 0), so that its y axis
//! points upwards; this holds at the pole too, where the first rule alone is undefined.

use nalgebra::{Matrix3, Matrix4, Rotation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// Pinhole intrinsics, pixels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: f64,
    pub height: f64,
}

/// Fraction of the image's smaller side the bounding-box diagonal should fill.
pub const FILL: f64 = 0.7;

/// The viewing radius R, metres: `d * f / R = FILL * side`, with `d` the box diagonal and
/// `f` the focal length along the image's smaller side.
pub fn radius(size_m: [f64; 3], k: &Intrinsics) -> f64 {
    let d = (size_m[0].powi(2) + size_m[1].powi(2) + size_m[2].powi(2)).sqrt();
    let (side, f) = if k.width <= k.height {
        (k.width, k.fx)
    } else {
        (k.height, k.fy)
    };
    d * f / (FILL * side)
}

/// One camera pose: position and camera-to-world transform.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraPose {
    pub theta_deg: f64,
    pub phi_deg: f64,
    pub position_m: [f64; 3],
    pub quaternion_xyzw: [f64; 4],
    /// Camera-to-world, row-major 4 x 4.
    pub matrix: [[f64; 4]; 4],
    /// With a robot: whether its flange can take this pose within the joint limits.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reachable: Option<bool>,
}

/// The pose at `(theta, phi)` on the sphere of radius `r` around `center`.
pub fn camera_pose(center: [f64; 3], r: f64, theta_deg: f64, phi_deg: f64) -> CameraPose {
    let (st, ct) = theta_deg.to_radians().sin_cos();
    let (sp, cp) = phi_deg.to_radians().sin_cos();
    let c = Vector3::from(center);
    let position = c + Vector3::new(cp * ct, cp * st, sp) * r;
    let z = (c - position).normalize();
    let x = Vector3::new(st, -ct, 0.0);
    let y = z.cross(&x);
    let rotation = Matrix3::from_columns(&[x, y, z]);
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(rotation));
    let mut m = Matrix4::identity();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(&rotation);
    m.fixed_view_mut::<3, 1>(0, 3).copy_from(&position);
    CameraPose {
        theta_deg,
        phi_deg,
        position_m: [position.x, position.y, position.z],
        quaternion_xyzw: [q.i, q.j, q.k, q.w],
        matrix: std::array::from_fn(|i| std::array::from_fn(|j| m[(i, j)])),
        reachable: None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn k() -> Intrinsics {
        Intrinsics {
            fx: 600.0,
            fy: 610.0,
            cx: 320.0,
            cy: 240.0,
            width: 640.0,
            height: 480.0,
        }
    }

    #[test]
    fn the_diagonal_fills_70_percent_of_the_smaller_side() {
        let r = radius([0.3, 0.4, 0.0], &k()); // diagonal 0.5 m
        let projected = 0.5 * k().fy / r;
        assert!((projected - 0.7 * 480.0).abs() < 1e-9);
    }

    #[test]
    fn cameras_look_at_the_centre_level_x_and_y_up() {
        let c = [0.5, -0.2, 0.1];
        for (theta, phi) in [(0.0, 0.0), (45.0, 60.0), (200.0, 75.0), (315.0, 90.0)] {
            let p = camera_pose(c, 0.8, theta, phi);
            let m = Matrix4::from_fn(|i, j| p.matrix[i][j]);
            let pos = Vector3::from(p.position_m);
            assert!(((pos - Vector3::from(c)).norm() - 0.8).abs() < 1e-12);
            let (x, y, z) = (
                m.fixed_view::<3, 1>(0, 0),
                m.fixed_view::<3, 1>(0, 1),
                m.fixed_view::<3, 1>(0, 2),
            );
            // z towards the centre, x horizontal, y up (or level at phi = 90), right-handed.
            let to_centre = (Vector3::from(c) - pos).normalize();
            assert!((z - to_centre).norm() < 1e-12, "{theta} {phi}");
            assert!(x[2].abs() < 1e-12);
            assert!(y[2] >= -1e-12);
            assert!((x.cross(&y) - z).norm() < 1e-12);
            let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                p.quaternion_xyzw[3],
                p.quaternion_xyzw[0],
                p.quaternion_xyzw[1],
                p.quaternion_xyzw[2],
            ));
            assert!((q.to_rotation_matrix().matrix() - m.fixed_view::<3, 3>(0, 0)).norm() < 1e-9);
        }
    }
}
