//! The geometry of a stereo scene (thesis 8.3.3): the arm as capsules along its DH chain, the
//! held tool at the flange with its tool-centre point, distractors on the table; and the
//! geometric tests of the sampling rules (self-collision, the table, occlusion of the tool).

use nalgebra::{Matrix4, Vector3};

use crate::robot::Arm;

/// A segment with a radius: the shape every part of the scene is made of. `material` picks
/// its colour and its class in the renderer's id buffer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Capsule {
    pub a: Vector3<f64>,
    pub b: Vector3<f64>,
    pub radius: f64,
    pub material: Material,
}

/// What a pixel shows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Material {
    /// The robot's links (painted).
    Arm,
    /// The flange and wrist (dark metal).
    Wrist,
    /// The held tool's metal part (the screwdriver's shaft).
    ToolMetal,
    /// The held tool's grip.
    ToolGrip,
    /// A tool lying on the table, not held.
    Distractor(u8),
}

impl Material {
    pub fn is_arm(self) -> bool {
        matches!(self, Material::Arm | Material::Wrist)
    }

    pub fn is_tool(self) -> bool {
        matches!(self, Material::ToolMetal | Material::ToolGrip)
    }
}

/// A tool as parts along its axis, from the flange (0) to the tip (`length_mm`).
#[derive(Debug, Clone, PartialEq)]
pub struct ToolModel {
    pub name: &'static str,
    pub length_mm: f64,
    /// `(from_mm, to_mm, radius_mm, material)` along the axis.
    pub parts: Vec<(f64, f64, f64, Material)>,
}

impl ToolModel {
    pub const NAMES: [&'static str; 3] = ["screwdriver", "chisel", "marker"];

    pub fn by_name(name: &str) -> Option<ToolModel> {
        let parts = match name {
            // A 100 mm grip and a 6 mm shaft ending at the tip.
            "screwdriver" => vec![
                (0.0, 100.0, 14.0, Material::ToolGrip),
                (100.0, 220.0, 3.0, Material::ToolMetal),
            ],
            "chisel" => vec![
                (0.0, 110.0, 16.0, Material::ToolGrip),
                (110.0, 240.0, 7.0, Material::ToolMetal),
            ],
            "marker" => vec![
                (0.0, 120.0, 9.0, Material::ToolGrip),
                (120.0, 150.0, 4.0, Material::ToolMetal),
            ],
            _ => return None,
        };
        let length_mm = parts.iter().map(|p| p.1).fold(0.0, f64::max);
        Some(ToolModel {
            name: match name {
                "screwdriver" => "screwdriver",
                "chisel" => "chisel",
                _ => "marker",
            },
            length_mm,
            parts,
        })
    }

    /// The tool's capsules when its base sits at `origin` with its axis along `axis` (unit).
    /// Each part's capsule is shortened by its radius at both ends, so that its rounded ends
    /// end where the part does: the last one's far end is the tip.
    pub fn capsules(&self, origin: &Vector3<f64>, axis: &Vector3<f64>) -> Vec<Capsule> {
        self.parts
            .iter()
            .map(|&(from, to, radius, material)| {
                let (from, to) = (from + radius, (to - radius).max(from + radius));
                Capsule {
                    a: origin + axis * from,
                    b: origin + axis * to,
                    radius,
                    material,
                }
            })
            .collect()
    }
}

/// The arm's links as capsules: per joint, the `d` offset along the previous z axis and the
/// `a` offset along the new x axis (the L shape of a DH link), from a base column standing on
/// the table; radii taper from the base to the wrist.
pub fn arm_capsules(arm: &Arm, q_deg: &[f64]) -> (Vec<Capsule>, Matrix4<f64>) {
    let (base_r, wrist_r) = match arm.name {
        "ur10" => (75.0, 45.0),
        "iiwa14" => (80.0, 50.0),
        _ => (85.0, 45.0),
    };
    let mut t = Matrix4::identity();
    let mut points = vec![Vector3::zeros()];
    for (row, q) in arm.dh.iter().zip(q_deg) {
        let origin = t.fixed_view::<3, 1>(0, 3).into_owned() * 1000.0;
        let z = t.fixed_view::<3, 1>(0, 2).into_owned();
        points.push(origin + z * (row.d * 1000.0));
        t *= row.transform(*q);
        points.push(t.fixed_view::<3, 1>(0, 3).into_owned() * 1000.0);
    }
    let n = points.len() - 1;
    let mut capsules = Vec::new();
    for i in 0..n {
        let f = i as f64 / (n - 1).max(1) as f64;
        let last = i + 2 >= n;
        capsules.push(Capsule {
            a: points[i],
            b: points[i + 1],
            radius: base_r + (wrist_r - base_r) * f,
            material: if last { Material::Wrist } else { Material::Arm },
        });
    }
    let mut flange = t;
    for k in 0..3 {
        flange[(k, 3)] *= 1000.0;
    }
    (capsules, flange)
}

/// The closest distance between segments `p1 q1` and `p2 q2` (Ericson, Real-Time Collision
/// Detection, 5.1.9).
pub fn segment_distance(
    p1: &Vector3<f64>,
    q1: &Vector3<f64>,
    p2: &Vector3<f64>,
    q2: &Vector3<f64>,
) -> f64 {
    let (d1, d2, r) = (q1 - p1, q2 - p2, p1 - p2);
    let (a, e, f) = (d1.dot(&d1), d2.dot(&d2), d2.dot(&r));
    let eps = 1e-12;
    let (s, t) = if a <= eps && e <= eps {
        (0.0, 0.0)
    } else if a <= eps {
        (0.0, (f / e).clamp(0.0, 1.0))
    } else {
        let c = d1.dot(&r);
        if e <= eps {
            ((-c / a).clamp(0.0, 1.0), 0.0)
        } else {
            let b = d1.dot(&d2);
            let denom = a * e - b * b;
            let mut s = if denom > eps {
                ((b * f - c * e) / denom).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let mut t = (b * s + f) / e;
            if t < 0.0 {
                t = 0.0;
                s = (-c / a).clamp(0.0, 1.0);
            } else if t > 1.0 {
                t = 1.0;
                s = ((b - c) / a).clamp(0.0, 1.0);
            }
            (s, t)
        }
    };
    ((p1 + d1 * s) - (p2 + d2 * t)).norm()
}

/// The arm's capsules, the held tool's, and where the tool's tip and axis are.
#[derive(Debug, Clone)]
pub struct Pose {
    pub arm: Vec<Capsule>,
    pub tool: Vec<Capsule>,
    pub tip: Vector3<f64>,
    /// Unit vector from the tool's base to its tip.
    pub axis: Vector3<f64>,
    /// The flange position, mm.
    pub flange: Vector3<f64>,
}

/// The tool mounted along the flange's z axis.
pub fn pose(arm: &Arm, tool: &ToolModel, q_deg: &[f64]) -> Pose {
    let (capsules, flange) = arm_capsules(arm, q_deg);
    let origin = flange.fixed_view::<3, 1>(0, 3).into_owned();
    let axis = flange.fixed_view::<3, 1>(0, 2).into_owned().normalize();
    Pose {
        tool: tool.capsules(&origin, &axis),
        tip: origin + axis * tool.length_mm,
        axis,
        flange: origin,
        arm: capsules,
    }
}

/// Why a drawn configuration was not kept (the sampling rules of section 8.3.3).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rejection {
    /// The tool tip is outside the cuboid.
    OutsideCuboid,
    /// Two links (or the tool and a link) overlap.
    SelfCollision,
    /// A link or the tool goes through the table.
    Table,
    /// The arm stands between a camera and the tool.
    ToolHidden,
    /// The arm is behind the tool in a picture (the robot's mask would cover the tool).
    ArmBehindTool,
}

/// Arc-length positions of the arm's capsules along the chain, for adjacency.
fn chain_positions(capsules: &[Capsule]) -> Vec<(f64, f64)> {
    let mut s = 0.0;
    capsules
        .iter()
        .map(|c| {
            let start = s;
            s += (c.b - c.a).norm();
            (start, s)
        })
        .collect()
}

/// The arm overlaps itself or holds the tool through a link. Capsules joined through a chain
/// shorter than their radii (the links meeting at a joint) touch by construction and are not
/// compared.
pub fn collides(pose: &Pose, clearance: f64) -> bool {
    let arm = &pose.arm;
    let at = chain_positions(arm);
    for i in 0..arm.len() {
        for j in i + 1..arm.len() {
            let gap = at[j].0 - at[i].1;
            if gap <= (arm[i].radius + arm[j].radius) * 1.5 {
                continue;
            }
            let d = segment_distance(&arm[i].a, &arm[i].b, &arm[j].a, &arm[j].b);
            if d < arm[i].radius + arm[j].radius + clearance {
                return true;
            }
        }
    }
    // The tool against every link but the wrist it is mounted on.
    let total = at.last().map_or(0.0, |p| p.1);
    for tool in &pose.tool {
        for (k, link) in arm.iter().enumerate() {
            if total - at[k].1 <= (link.radius + tool.radius) * 2.0 {
                continue;
            }
            let d = segment_distance(&tool.a, &tool.b, &link.a, &link.b);
            if d < link.radius + tool.radius + clearance {
                return true;
            }
        }
    }
    false
}

/// A link (other than the base column) or the tool dips below the table's surface.
pub fn under_table(pose: &Pose, table_z: f64) -> bool {
    let low = |c: &Capsule| c.a.z.min(c.b.z) - c.radius < table_z;
    pose.arm.iter().skip(2).any(low) || pose.tool.iter().any(low)
}

/// The nearest hit of the ray `origin + t dir` (t > 0) with a capsule, with its outward
/// normal (iq's capsule intersection: the cylinder, then the end spheres).
pub fn ray_capsule(
    origin: &Vector3<f64>,
    dir: &Vector3<f64>,
    c: &Capsule,
) -> Option<(f64, Vector3<f64>)> {
    let ba = c.b - c.a;
    let oa = origin - c.a;
    let baba = ba.dot(&ba);
    let bard = ba.dot(dir);
    let baoa = ba.dot(&oa);
    let rdoa = dir.dot(&oa);
    let oaoa = oa.dot(&oa);
    let rr = c.radius * c.radius;
    let dd = dir.dot(dir);
    let a = baba * dd - bard * bard;
    let b = baba * rdoa - baoa * bard;
    let cc = baba * oaoa - baoa * baoa - rr * baba;
    if a.abs() > 1e-12 {
        let h = b * b - a * cc;
        if h >= 0.0 {
            let t = (-b - h.sqrt()) / a;
            let y = baoa + t * bard;
            if t > 0.0 && y > 0.0 && y < baba {
                let p = origin + dir * t;
                let axis_point = c.a + ba * (y / baba);
                return Some((t, (p - axis_point) / c.radius));
            }
        }
    }
    // The end spheres.
    let mut best: Option<(f64, Vector3<f64>)> = None;
    for centre in [c.a, c.b] {
        let oc = origin - centre;
        let b = oc.dot(dir);
        let cc = oc.dot(&oc) - rr;
        let h = b * b - dd * cc;
        if h >= 0.0 {
            let t = (-b - h.sqrt()) / dd;
            if t > 0.0 && best.is_none_or(|(bt, _)| t < bt) {
                let p = origin + dir * t;
                best = Some((t, (p - centre) / c.radius));
            }
        }
    }
    best
}

/// Points on the tool's visible side checked for occlusion: along its axis from the tip to
/// the grip's middle (the grip's end is at the flange and meets the arm by construction),
/// and on its rim at the tip.
fn tool_probe_points(pose: &Pose, length: f64) -> Vec<Vector3<f64>> {
    let base = pose.tip - pose.axis * length;
    (0..=12)
        .map(|k| base + pose.axis * (length * (0.5 + 0.5 * k as f64 / 12.0)))
        .collect()
}

/// Whether the arm hides the tool from a camera at `eye`, or lies behind it (overlap in the
/// picture), judged on rays through points of the tool's exposed half; `margin` widens the
/// arm's capsules so that a near miss counts.
pub fn occlusion(pose: &Pose, length: f64, eye: &Vector3<f64>, margin: f64) -> Option<Rejection> {
    let mut behind = false;
    for p in tool_probe_points(pose, length) {
        let dir = p - eye;
        let dist = dir.norm();
        let dir = dir / dist;
        for link in &pose.arm {
            let wide = Capsule {
                radius: link.radius + margin,
                ..*link
            };
            if let Some((t, _)) = ray_capsule(eye, &dir, &wide) {
                if t < dist {
                    return Some(Rejection::ToolHidden);
                }
                behind = true;
            } else if ray_capsule(&p, &dir, &wide).is_some() {
                // The ray starts inside the widened capsule's far side: it is behind too.
                behind = true;
            }
        }
    }
    behind.then_some(Rejection::ArmBehindTool)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segment_distances_by_hand() {
        let v = |x: f64, y: f64, z: f64| Vector3::new(x, y, z);
        // Crossing at right angles 5 apart.
        let d = segment_distance(
            &v(-1., 0., 0.),
            &v(1., 0., 0.),
            &v(0., -1., 5.),
            &v(0., 1., 5.),
        );
        assert!((d - 5.0).abs() < 1e-12);
        // Parallel, offset beyond the ends.
        let d = segment_distance(
            &v(0., 0., 0.),
            &v(1., 0., 0.),
            &v(4., 3., 0.),
            &v(5., 3., 0.),
        );
        assert!((d - 18f64.sqrt()).abs() < 1e-12);
    }

    #[test]
    fn rays_hit_capsules_where_the_surface_is() {
        let c = Capsule {
            a: Vector3::new(0.0, 0.0, 10.0),
            b: Vector3::new(0.0, 0.0, 20.0),
            radius: 2.0,
            material: Material::Arm,
        };
        let o = Vector3::new(-10.0, 0.0, 15.0);
        let (t, n) = ray_capsule(&o, &Vector3::new(1.0, 0.0, 0.0), &c).unwrap();
        assert!((t - 8.0).abs() < 1e-9 && (n - Vector3::new(-1.0, 0.0, 0.0)).norm() < 1e-9);
        // From below into the end sphere.
        let (t, _) = ray_capsule(&Vector3::zeros(), &Vector3::new(0.0, 0.0, 1.0), &c).unwrap();
        assert!((t - 8.0).abs() < 1e-9);
        assert!(ray_capsule(&o, &Vector3::new(0.0, 1.0, 0.0), &c).is_none());
    }

    #[test]
    fn the_tool_tip_is_where_the_drawn_shaft_ends() {
        let arm = Arm::irb140();
        let tool = ToolModel::by_name("screwdriver").unwrap();
        let p = pose(&arm, &tool, &[10.0, 20.0, -10.0, 30.0, 40.0, 0.0]);
        let shaft = p.tool.last().unwrap();
        let end = shaft.b + p.axis * shaft.radius;
        assert!((end - p.tip).norm() < 1e-9);
        // The flange is where forward kinematics puts it.
        assert!((p.flange - arm.position_mm(&[10.0, 20.0, -10.0, 30.0, 40.0, 0.0])).norm() < 1e-9);
    }

    #[test]
    fn a_folded_arm_collides_and_a_stretched_one_does_not() {
        let arm = Arm::irb140();
        let tool = ToolModel::by_name("screwdriver").unwrap();
        let stretched = pose(&arm, &tool, &[0.0, 0.0, -90.0, 0.0, 0.0, 0.0]);
        assert!(!collides(&stretched, 0.0));
        // Elbow folded fully back: the forearm lies in the upper arm.
        let folded = pose(&arm, &tool, &[0.0, 0.0, 45.0, 0.0, 0.0, 0.0]);
        assert!(collides(&folded, 0.0) || under_table(&folded, 0.0));
    }
}
