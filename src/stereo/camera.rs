//! Pinhole cameras of a fixed stereo rig and the volume both of them see (thesis 8.3).
//!
//! Frames: the robot base frame (millimetres, z up, the table at `z = table_z_mm`) and each
//! camera's frame as OpenCV has it (x right, y down, z along the optical axis). Pixel
//! coordinates are continuous: pixel `(i, j)` covers `[i, i + 1) x [j, j + 1)` and its centre
//! is `(i + 0.5, j + 0.5)`; the renderer casts each pixel's ray through its centre, and a label's
//! pixel position is the projection `u = fx X / Z + cx`, `v = fy Y / Z + cy`.

use nalgebra::{Matrix3, Matrix6, Vector3, Vector6};

use super::StereoError;

/// A pinhole camera (no distortion): intrinsics in pixels, pose in the base frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    pub name: String,
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// Optical centre in the base frame, mm.
    pub position: Vector3<f64>,
    /// Camera-to-base rotation: its columns are the camera's x, y and z axes in the base frame.
    pub rotation: Matrix3<f64>,
}

impl Camera {
    /// A camera at `position` looking at `look_at` (both base frame, mm), its image's up
    /// direction as close to `up` as the view allows.
    #[allow(clippy::too_many_arguments)]
    pub fn looking_at(
        name: &str,
        (width, height): (u32, u32),
        (fx, fy, cx, cy): (f64, f64, f64, f64),
        position: [f64; 3],
        look_at: [f64; 3],
        up: [f64; 3],
        field: &str,
    ) -> Result<Camera, StereoError> {
        let position = Vector3::from(position);
        let z = Vector3::from(look_at) - position;
        let up = Vector3::from(up);
        if z.norm() < 1e-6 {
            return Err(StereoError::invalid(
                format!("{field}.look_at_mm"),
                "is the camera's own position",
            ));
        }
        let z = z.normalize();
        // The image's y axis points down: against `up`, orthogonal to the optical axis.
        let x = z.cross(&up);
        if x.norm() < 1e-6 {
            return Err(StereoError::invalid(
                format!("{field}.up"),
                "is parallel to the optical axis",
            ));
        }
        let x = x.normalize();
        let y = z.cross(&x);
        let good = |v: f64| v.is_finite() && v > 0.0;
        if width == 0 || height == 0 || width > 8192 || height > 8192 {
            return Err(StereoError::invalid(
                format!("{field}.width"),
                "the image must be 1 to 8192 pixels wide and high",
            ));
        }
        if !good(fx) || !good(fy) || !cx.is_finite() || !cy.is_finite() {
            return Err(StereoError::invalid(
                format!("{field}.fx"),
                "focal lengths must be positive and the principal point finite",
            ));
        }
        Ok(Camera {
            name: name.to_string(),
            width,
            height,
            fx,
            fy,
            cx,
            cy,
            position,
            rotation: Matrix3::from_columns(&[x, y, z]),
        })
    }

    /// A base-frame point in this camera's frame.
    pub fn to_camera(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rotation.transpose() * (p - self.position)
    }

    /// A base-frame direction in this camera's frame.
    pub fn direction_to_camera(&self, d: &Vector3<f64>) -> Vector3<f64> {
        self.rotation.transpose() * d
    }

    /// Pixel coordinates of a point of the camera frame in front of the camera.
    pub fn project_camera(&self, p: &Vector3<f64>) -> Option<[f64; 2]> {
        (p.z > 1e-9).then(|| [self.fx * p.x / p.z + self.cx, self.fy * p.y / p.z + self.cy])
    }

    /// Pixel coordinates of a base-frame point in front of the camera.
    pub fn project(&self, p: &Vector3<f64>) -> Option<[f64; 2]> {
        self.project_camera(&self.to_camera(p))
    }

    /// Whether pixel coordinates fall inside the picture.
    pub fn in_image(&self, uv: [f64; 2]) -> bool {
        uv[0] >= 0.0 && uv[1] >= 0.0 && uv[0] < self.width as f64 && uv[1] < self.height as f64
    }

    /// The ray through pixel coordinates `(u, v)` in the camera frame, scaled to `z = 1`
    /// (a point at parameter `t` along it lies at depth `t`).
    pub fn ray(&self, u: f64, v: f64) -> Vector3<f64> {
        Vector3::new((u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0)
    }

    /// The 3 x 4 projection matrix `K [R^T | -R^T C]` (triangulation).
    pub fn projection_matrix(&self) -> nalgebra::Matrix3x4<f64> {
        #[rustfmt::skip]
        let k = Matrix3::new(
            self.fx, 0.0, self.cx,
            0.0, self.fy, self.cy,
            0.0, 0.0, 1.0,
        );
        let rt = self.rotation.transpose();
        let t = -(rt * self.position);
        let mut m = nalgebra::Matrix3x4::zeros();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&(k * rt));
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&(k * t));
        m
    }

    /// The half-spaces `n . p <= b` (base frame) of the part of this camera's view between
    /// depths `near` and `far`: its four sides and the two depth planes.
    pub fn frustum(&self, near: f64, far: f64) -> Vec<HalfSpace> {
        let (w, h) = (self.width as f64, self.height as f64);
        // In the camera frame: x >= -cx z / fx  <=>  -fx x - cx z <= 0, and so on.
        let sides = [
            Vector3::new(-self.fx, 0.0, -self.cx),
            Vector3::new(self.fx, 0.0, self.cx - w),
            Vector3::new(0.0, -self.fy, -self.cy),
            Vector3::new(0.0, self.fy, self.cy - h),
        ];
        let mut out: Vec<HalfSpace> = sides
            .iter()
            .map(|a| {
                let n = (self.rotation * a).normalize();
                HalfSpace {
                    b: n.dot(&self.position),
                    n,
                }
            })
            .collect();
        let axis = self.rotation.column(2).into_owned();
        out.push(HalfSpace {
            n: -axis,
            b: -(axis.dot(&self.position) + near),
        });
        out.push(HalfSpace {
            n: axis,
            b: axis.dot(&self.position) + far,
        });
        out
    }
}

/// `n . p <= b`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HalfSpace {
    pub n: Vector3<f64>,
    pub b: f64,
}

impl HalfSpace {
    /// How far inside (positive) or outside the point is, mm.
    pub fn slack(&self, p: &Vector3<f64>) -> f64 {
        self.b - self.n.dot(p)
    }

    /// The slack of the box's worst corner: `b - max over the box of n . p`.
    fn box_slack(&self, lo: &Vector3<f64>, hi: &Vector3<f64>) -> f64 {
        let mut worst = 0.0;
        for i in 0..3 {
            worst += if self.n[i] > 0.0 {
                self.n[i] * hi[i]
            } else {
                self.n[i] * lo[i]
            };
        }
        self.b - worst
    }
}

/// An axis-aligned box of the base frame, mm.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Cuboid {
    pub min_mm: [f64; 3],
    pub max_mm: [f64; 3],
}

impl Cuboid {
    pub fn contains(&self, p: &Vector3<f64>) -> bool {
        (0..3).all(|i| p[i] >= self.min_mm[i] && p[i] <= self.max_mm[i])
    }

    pub fn size(&self) -> [f64; 3] {
        [0, 1, 2].map(|i| self.max_mm[i] - self.min_mm[i])
    }

    pub fn corners(&self) -> Vec<Vector3<f64>> {
        (0..8)
            .map(|c| {
                Vector3::from([0, 1, 2].map(|i| {
                    if c >> i & 1 == 1 {
                        self.max_mm[i]
                    } else {
                        self.min_mm[i]
                    }
                }))
            })
            .collect()
    }

    /// Whether every corner satisfies every half-space (the box then lies inside their
    /// intersection, which is convex).
    pub fn inside(&self, spaces: &[HalfSpace]) -> bool {
        let (lo, hi) = (Vector3::from(self.min_mm), Vector3::from(self.max_mm));
        spaces.iter().all(|s| s.box_slack(&lo, &hi) >= -1e-6)
    }
}

/// The half-spaces of the volume both cameras see between the working depths, above the table.
pub fn common_view(cameras: &[Camera], near: f64, far: f64, table_z: f64) -> Vec<HalfSpace> {
    let mut spaces: Vec<HalfSpace> = cameras.iter().flat_map(|c| c.frustum(near, far)).collect();
    spaces.push(HalfSpace {
        n: Vector3::new(0.0, 0.0, -1.0),
        b: -table_z,
    });
    spaces
}

/// The largest axis-aligned cuboid inside the half-spaces, or `None` when they hold no box
/// with sides of `min_side` mm.
///
/// The box `[lo, hi]` lies inside `n . p <= b` iff `sum_i max(n_i lo_i, n_i hi_i) <= b`,
/// which is linear in `(lo, hi)` once the signs of `n` are known; the volume's logarithm is
/// concave: a small convex problem (6 unknowns), solved here by a log-barrier Newton method
/// from a strictly feasible cube found by a search over the cameras' axes and the volume's
/// bounding box. Written by hand: 6 unknowns do not call for a solver crate.
pub fn largest_cuboid(
    spaces: &[HalfSpace],
    seeds: &[Vector3<f64>],
    min_side: f64,
) -> Option<Cuboid> {
    // Each constraint as g . z <= b with z = (lo, hi).
    let rows: Vec<(Vector6<f64>, f64)> = spaces
        .iter()
        .map(|s| {
            let mut g = Vector6::zeros();
            for i in 0..3 {
                if s.n[i] > 0.0 {
                    g[3 + i] = s.n[i];
                } else {
                    g[i] = s.n[i];
                }
            }
            (g, s.b)
        })
        .collect();
    // A strictly feasible start: the seed point deepest inside, as a small cube.
    let depth = |c: &Vector3<f64>| {
        spaces
            .iter()
            .map(|s| s.slack(c) / s.n.abs().sum().max(1e-12))
            .fold(f64::INFINITY, f64::min)
    };
    let (centre, half) = seeds
        .iter()
        .map(|c| (*c, depth(c)))
        .max_by(|a, b| a.1.total_cmp(&b.1))?;
    if half.is_nan() || half <= min_side / 2.0 {
        return None;
    }
    let half = half * 0.5;
    let mut z = Vector6::new(
        centre.x - half,
        centre.y - half,
        centre.z - half,
        centre.x + half,
        centre.y + half,
        centre.z + half,
    );
    let width = |z: &Vector6<f64>, i: usize| z[3 + i] - z[i];
    // Barrier objective: -t log(volume) - sum log(slack).
    let objective = |z: &Vector6<f64>, t: f64| -> f64 {
        let mut f = 0.0;
        for i in 0..3 {
            let w = width(z, i);
            if w <= 0.0 {
                return f64::INFINITY;
            }
            f -= t * w.ln();
        }
        for (g, b) in &rows {
            let s = b - g.dot(z);
            if s <= 0.0 {
                return f64::INFINITY;
            }
            f -= s.ln();
        }
        f
    };
    let mut t = 1.0;
    for _ in 0..40 {
        for _ in 0..60 {
            let mut grad = Vector6::zeros();
            let mut hess = Matrix6::zeros();
            for i in 0..3 {
                let w = width(&z, i);
                let mut e = Vector6::zeros();
                e[i] = -1.0;
                e[3 + i] = 1.0;
                grad -= e * (t / w);
                hess += e * e.transpose() * (t / (w * w));
            }
            for (g, b) in &rows {
                let s = b - g.dot(&z);
                grad += g / s;
                hess += g * g.transpose() / (s * s);
            }
            let Some(step) = hess.lu().solve(&(-grad)) else {
                break;
            };
            let decrement = -grad.dot(&step);
            if decrement / 2.0 < 1e-10 {
                break;
            }
            let (f0, mut a) = (objective(&z, t), 1.0);
            while objective(&(z + step * a), t) > f0 - 0.25 * a * decrement {
                a *= 0.5;
                if a < 1e-12 {
                    break;
                }
            }
            z += step * a;
        }
        // The barrier's gap is (number of constraints) / t.
        if rows.len() as f64 / t < 1e-7 {
            break;
        }
        t *= 8.0;
    }
    let cuboid = Cuboid {
        min_mm: [z[0], z[1], z[2]],
        max_mm: [z[3], z[4], z[5]],
    };
    (cuboid.size().iter().all(|&s| s >= min_side)).then_some(cuboid)
}

/// Points to start the cuboid's search from: along each camera's optical axis between the
/// working depths, and a lattice over the bounding box of the first camera's view.
pub fn seed_points(cameras: &[Camera], near: f64, far: f64) -> Vec<Vector3<f64>> {
    let mut out = Vec::new();
    for c in cameras {
        let axis = c.rotation.column(2).into_owned();
        for k in 0..=200 {
            out.push(c.position + axis * (near + (far - near) * k as f64 / 200.0));
        }
    }
    if let Some(c) = cameras.first() {
        let (w, h) = (c.width as f64, c.height as f64);
        let mut lo = Vector3::repeat(f64::INFINITY);
        let mut hi = Vector3::repeat(f64::NEG_INFINITY);
        for (u, v) in [(0.0, 0.0), (w, 0.0), (0.0, h), (w, h)] {
            for d in [near, far] {
                let p = c.position + c.rotation * (c.ray(u, v) * d);
                lo = lo.inf(&p);
                hi = hi.sup(&p);
            }
        }
        let n = 24;
        for i in 0..=n {
            for j in 0..=n {
                for k in 0..=n {
                    let f = Vector3::new(i as f64, j as f64, k as f64) / n as f64;
                    out.push(lo + (hi - lo).component_mul(&f));
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn camera(position: [f64; 3], look_at: [f64; 3]) -> Camera {
        Camera::looking_at(
            "c",
            (640, 480),
            (600.0, 600.0, 320.0, 240.0),
            position,
            look_at,
            [0.0, 0.0, 1.0],
            "cameras[0]",
        )
        .unwrap()
    }

    #[test]
    fn projection_and_projection_matrix_agree() {
        let c = camera([1500.0, -300.0, 800.0], [500.0, 0.0, 300.0]);
        let p = Vector3::new(520.0, 40.0, 330.0);
        let uv = c.project(&p).unwrap();
        let h = c.projection_matrix() * nalgebra::Vector4::new(p.x, p.y, p.z, 1.0);
        assert!((h.x / h.z - uv[0]).abs() < 1e-9 && (h.y / h.z - uv[1]).abs() < 1e-9);
        // The look-at point is at the principal point.
        let centre = c.project(&Vector3::new(500.0, 0.0, 300.0)).unwrap();
        assert!((centre[0] - 320.0).abs() < 1e-9 && (centre[1] - 240.0).abs() < 1e-9);
        // Up in the world is up in the picture (smaller v).
        let above = c.project(&Vector3::new(500.0, 0.0, 400.0)).unwrap();
        assert!(above[1] < centre[1]);
    }

    #[test]
    fn the_largest_cuboid_lies_in_both_views_and_fills_them() {
        let cams = [
            camera([1500.0, -500.0, 900.0], [550.0, 0.0, 300.0]),
            camera([1500.0, 500.0, 900.0], [550.0, 0.0, 300.0]),
        ];
        let spaces = common_view(&cams, 300.0, 2500.0, 0.0);
        let seeds = seed_points(&cams, 300.0, 2500.0);
        let cuboid = largest_cuboid(&spaces, &seeds, 10.0).expect("a shared view");
        assert!(cuboid.inside(&spaces));
        for corner in cuboid.corners() {
            for c in &cams {
                assert!(c.in_image(c.project(&corner).unwrap()));
            }
        }
        // Optimal: growing any side by 2% leaves the common view.
        for i in 0..6 {
            let mut bigger = cuboid;
            let s = cuboid.size()[i % 3] * 0.02;
            if i < 3 {
                bigger.min_mm[i] -= s;
            } else {
                bigger.max_mm[i - 3] += s;
            }
            assert!(!bigger.inside(&spaces), "side {i} can grow: {cuboid:?}");
        }
    }

    #[test]
    fn cameras_looking_apart_share_no_cuboid() {
        let cams = [
            camera([0.0, -500.0, 500.0], [0.0, -1500.0, 500.0]),
            camera([0.0, 500.0, 500.0], [0.0, 1500.0, 500.0]),
        ];
        let spaces = common_view(&cams, 300.0, 2500.0, 0.0);
        assert!(largest_cuboid(&spaces, &seed_points(&cams, 300.0, 2500.0), 10.0).is_none());
    }
}
