//! The laser-pointer task of thesis section 7.5.2: a laser pointer held in the gripper at an
//! unknown orientation, the robot at an unknown place in a room, and a camera that reports
//! the distance between the laser dot on a wall and a target stuck on it, at the camera's
//! resolution. No forward model of this system is available to anyone but the simulator:
//! the point of the task.
//!
//! The unknowns are drawn from a seed: the laser's direction in the flange frame, its offset
//! from the flange, and the robot's yaw and position relative to the wall (equivalently the
//! wall's placement seen from the robot). The wall faces the dot's start position 1.5 to
//! 3 m away, so the dot starts on it; the target is given relative to the start dot.

use nalgebra::{Rotation3, Unit, Vector3};
use rand::{Rng, SeedableRng};

use super::{Arm, ArmMotion, Backend, BackendError, SimSettings};

/// The hidden geometry of one laser-pointer set-up (robot base frame, mm).
#[derive(Debug, Clone, PartialEq)]
pub struct LaserSetup {
    /// Laser origin and direction in the flange frame.
    pub origin_flange_mm: Vector3<f64>,
    pub direction_flange: Unit<Vector3<f64>>,
    /// A point of the wall and its unit normal (towards the robot).
    pub wall_point_mm: Vector3<f64>,
    pub wall_normal: Unit<Vector3<f64>>,
    pub target_mm: Vector3<f64>,
    /// Size of one camera pixel on the wall: the sensor's resolution.
    pub pixel_mm: f64,
    /// Distances beyond this are out of the camera's view and read as this.
    pub view_mm: f64,
}

impl LaserSetup {
    /// Draws a set-up for `arm` at `start_deg`; the target is `offset_mm` (horizontal,
    /// vertical) from where the dot starts. Fails when no draw puts the dot on a wall.
    pub fn draw(
        arm: &Arm,
        start_deg: &[f64],
        seed: u64,
        offset_mm: [f64; 2],
        pixel_mm: f64,
    ) -> Result<LaserSetup, String> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let flange = arm.fk(start_deg);
        let rotation = flange.fixed_view::<3, 3>(0, 0).into_owned();
        let position = Vector3::new(flange[(0, 3)], flange[(1, 3)], flange[(2, 3)]) * 1000.0;
        for _ in 0..1000 {
            let direction_flange = Unit::new_normalize(Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            ));
            let origin_flange_mm = Vector3::new(
                rng.random_range(-30.0..30.0),
                rng.random_range(-30.0..30.0),
                rng.random_range(20.0..120.0),
            );
            let origin = position + rotation * origin_flange_mm;
            let ray = rotation * direction_flange.into_inner();
            let horizontal = Vector3::new(ray.x, ray.y, 0.0);
            // A steep ray would hit the floor or ceiling before a wall.
            if horizontal.norm() < 0.6 {
                continue;
            }
            // The unknown room: the wall across the ray, 1.5 to 3 m away.
            let towards_wall = Unit::new_normalize(horizontal);
            let wall_point_mm =
                origin + towards_wall.into_inner() * rng.random_range(1500.0..3000.0);
            let wall_normal = -towards_wall;
            let mut setup = LaserSetup {
                origin_flange_mm,
                direction_flange,
                wall_point_mm,
                wall_normal,
                target_mm: Vector3::zeros(),
                pixel_mm,
                view_mm: 4000.0,
            };
            let dot = setup
                .dot_mm(arm, start_deg)
                .ok_or("the start dot misses the wall")?;
            let across = Unit::new_normalize(Vector3::z().cross(&wall_normal));
            setup.target_mm =
                dot + across.into_inner() * offset_mm[0] + Vector3::z() * offset_mm[1];
            return Ok(setup);
        }
        Err("no laser orientation puts the dot on a wall from this start pose".into())
    }

    /// Where the laser hits the wall at joints `q_deg`, or None when it points away.
    pub fn dot_mm(&self, arm: &Arm, q_deg: &[f64]) -> Option<Vector3<f64>> {
        let flange = arm.fk(q_deg);
        let rotation =
            Rotation3::from_matrix_unchecked(flange.fixed_view::<3, 3>(0, 0).into_owned());
        let position = Vector3::new(flange[(0, 3)], flange[(1, 3)], flange[(2, 3)]) * 1000.0;
        let origin = position + rotation * self.origin_flange_mm;
        let ray = rotation * self.direction_flange.into_inner();
        let n = self.wall_normal.into_inner();
        let towards = -ray.dot(&n);
        if towards <= 1e-3 {
            return None;
        }
        let s = (origin - self.wall_point_mm).dot(&n) / towards;
        (s > 0.0).then(|| origin + ray * s)
    }

    /// The camera's reading: the dot-to-target distance rounded to whole pixels, saturated
    /// at the edge of the view (also when the dot is off the wall).
    pub fn reading_mm(&self, arm: &Arm, q_deg: &[f64], noise_mm: f64) -> f64 {
        let d = self
            .dot_mm(arm, q_deg)
            .map_or(self.view_mm, |dot| {
                ((dot - self.target_mm).norm() + noise_mm).max(0.0)
            })
            .min(self.view_mm);
        (d / self.pixel_mm).round() * self.pixel_mm
    }
}

/// The laser-pointer backend: joint-position control and the camera's reading.
pub struct LaserPointerSim {
    motion: ArmMotion,
    setup: LaserSetup,
}

impl LaserPointerSim {
    pub fn new(arm: Arm, setup: LaserSetup, start_deg: Vec<f64>, settings: SimSettings) -> Self {
        LaserPointerSim {
            motion: ArmMotion::new(arm, start_deg, settings),
            setup,
        }
    }
}

impl Backend for LaserPointerSim {
    fn reset(&mut self) -> Result<Vec<f64>, BackendError> {
        Ok(self.motion.reset())
    }

    fn step(&mut self, u: &[f64]) -> Result<(Vec<f64>, f64), BackendError> {
        let next = self.motion.step(u);
        let noise = self.motion.sensor_noise();
        let reading = self.setup.reading_mm(&self.motion.arm, &next, noise);
        Ok((next, reading))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_dot_starts_on_the_wall_and_the_target_is_where_asked() {
        let arm = Arm::iiwa14();
        let start = vec![0.0; 7];
        for seed in 0..20 {
            let s = LaserSetup::draw(&arm, &start, seed, [300.0, -200.0], 2.0).unwrap();
            let dot = s.dot_mm(&arm, &start).unwrap();
            // On the wall plane, and 360.6 mm from the target (whole pixels of 2 mm).
            assert!((dot - s.wall_point_mm).dot(&s.wall_normal).abs() < 1e-6);
            assert!(((dot - s.target_mm).norm() - 360.555).abs() < 1e-3);
            assert_eq!(s.reading_mm(&arm, &start, 0.0), 360.0);
        }
    }
}
