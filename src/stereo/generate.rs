//! One sample of a dataset from a checked plan and the sample's index: the configuration
//! drawn under the sampling rules (section 8.3.3), the scene's diversity (section 8.3.1), the
//! pictures of each camera (section 8.3.2) and the labels. Everything random comes from the
//! plan's seed and the index, so that any sample can be made again (resumption, checks).

use image::RgbImage;
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::StereoError;
use super::camera::{Camera, Cuboid, common_view, largest_cuboid, seed_points};
use super::removal;
use super::render::{self, Layer, Lighting, Palette};
use super::scene::{self, Capsule, Material, Pose, Rejection, ToolModel};
use crate::robot::Arm;

/// The ranges the scene's lighting is drawn from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LightingRange {
    pub gain: (f64, f64),
    pub temperature_k: (f64, f64),
    /// Whether a highlight moves around the scene from sample to sample.
    pub highlight: bool,
}

impl Default for LightingRange {
    fn default() -> Self {
        LightingRange {
            gain: (0.8, 1.15),
            temperature_k: (3500.0, 7500.0),
            highlight: true,
        }
    }
}

/// A checked dataset plan (build it with [`Plan::new`]).
#[derive(Debug, Clone)]
pub struct Plan {
    pub arm: Arm,
    pub tools: Vec<ToolModel>,
    pub cameras: Vec<Camera>,
    pub cuboid: Cuboid,
    pub table_z: f64,
    pub distractors: usize,
    pub lighting: LightingRange,
    /// Sensor noise, grey levels (standard deviation).
    pub noise: f64,
    pub seed: u64,
    /// Most configurations drawn for one sample before the plan is declared infeasible.
    pub max_draws: usize,
}

/// The parts of a plan as the request gives them.
#[derive(Debug, Clone)]
pub struct PlanParts {
    pub arm: Arm,
    pub tools: Vec<ToolModel>,
    pub cameras: Vec<Camera>,
    pub depth_mm: (f64, f64),
    pub table_z: f64,
    pub cuboid: Option<Cuboid>,
    pub distractors: usize,
    pub lighting: LightingRange,
    pub noise: f64,
    pub seed: u64,
}

/// Draws the first sample may take in [`Plan::new`]'s feasibility check.
const CHECK_DRAWS: usize = 300_000;

impl Plan {
    /// Checks the rig's common view (computing the cuboid when none is given, checking a
    /// given one lies in it) and that the arm's tool tip can reach the cuboid under the
    /// sampling rules (one sample drawn).
    pub fn new(p: PlanParts) -> Result<Plan, StereoError> {
        let (near, far) = p.depth_mm;
        if !(near.is_finite() && far.is_finite() && near > 0.0 && far > near) {
            return Err(StereoError::invalid(
                "depth_range_mm",
                "must be two depths with 0 < near < far",
            ));
        }
        if p.cameras.len() != 2 {
            return Err(StereoError::invalid(
                "cameras",
                "a stereo rig has two cameras",
            ));
        }
        let spaces = common_view(&p.cameras, near, far, p.table_z);
        let cuboid = match p.cuboid {
            Some(c) => {
                let ordered = (0..3).all(|i| {
                    c.min_mm[i].is_finite() && c.max_mm[i].is_finite() && c.max_mm[i] > c.min_mm[i]
                });
                if !ordered {
                    return Err(StereoError::invalid(
                        "cuboid",
                        "min_mm must be below max_mm on every axis",
                    ));
                }
                if !c.inside(&spaces) {
                    return Err(StereoError::invalid(
                        "cuboid",
                        "is not inside both cameras' views between the working depths and above the table",
                    ));
                }
                c
            }
            None => largest_cuboid(&spaces, &seed_points(&p.cameras, near, far), 20.0)
                .ok_or_else(|| {
                    StereoError::invalid(
                        "cameras",
                        format!(
                            "the two cameras share no view (no 20 mm cube inside both views between {near} and {far} mm, above the table)"
                        ),
                    )
                })?,
        };
        // The nearest point of the cuboid beyond the arm's reach plus the longest tool.
        let shoulder = Vector3::new(0.0, 0.0, p.arm.dh[0].d * 1000.0);
        let nearest =
            Vector3::from([0, 1, 2].map(|i| shoulder[i].clamp(cuboid.min_mm[i], cuboid.max_mm[i])));
        let tool_len = p.tools.iter().map(|t| t.length_mm).fold(0.0, f64::max);
        if (nearest - shoulder).norm() > p.arm.reach_mm() + tool_len {
            return Err(StereoError::invalid(
                "cuboid",
                format!(
                    "is {:.0} mm from the {}'s shoulder, beyond its reach with the tool ({:.0} mm)",
                    (nearest - shoulder).norm(),
                    p.arm.name,
                    p.arm.reach_mm() + tool_len
                ),
            ));
        }
        let plan = Plan {
            arm: p.arm,
            tools: p.tools,
            cameras: p.cameras,
            cuboid,
            table_z: p.table_z,
            distractors: p.distractors,
            lighting: p.lighting,
            noise: p.noise,
            seed: p.seed,
            max_draws: CHECK_DRAWS,
        };
        plan.configuration(0).map_err(|_| {
            StereoError::invalid(
                "cuboid",
                format!(
                    "the {}'s tool tip reached it under the sampling rules in none of {CHECK_DRAWS} draws",
                    plan.arm.name
                ),
            )
        })?;
        Ok(Plan {
            max_draws: 4_000_000,
            ..plan
        })
    }

    fn rng(&self, index: usize, stream: u64) -> ChaCha8Rng {
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
        rng.set_stream(((index as u64) << 8) | stream);
        rng
    }

    /// The distractors of sample `index`: tools lying on the table around the cuboid's
    /// footprint, clear of the robot's base.
    fn distractors(&self, index: usize) -> Vec<Capsule> {
        let mut rng = self.rng(index, 1);
        let mut out = Vec::new();
        let (lo, hi) = (self.cuboid.min_mm, self.cuboid.max_mm);
        for k in 0..self.distractors {
            let model = &self.tools[rng.random_range(0..self.tools.len())];
            let centre = loop {
                let x = rng.random_range(lo[0] - 300.0..hi[0] + 300.0);
                let y = rng.random_range(lo[1] - 300.0..hi[1] + 300.0);
                if x.hypot(y) > 300.0 {
                    break Vector3::new(x, y, self.table_z);
                }
            };
            let angle: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            let axis = Vector3::new(angle.cos(), angle.sin(), 0.0);
            let start = centre - axis * (model.length_mm / 2.0);
            for mut c in model.capsules(&start, &axis) {
                c.a.z += c.radius;
                c.b.z += c.radius;
                c.material = Material::Distractor(k as u8);
                out.push(c);
            }
        }
        out
    }

    /// The configuration of sample `index`: joint angles drawn uniformly within the limits
    /// until one meets every rule, with the count of draws each rule rejected.
    pub fn configuration(&self, index: usize) -> Result<Configuration, StereoError> {
        let mut rng = self.rng(index, 0);
        let tool = rng.random_range(0..self.tools.len());
        let distractors = self.distractors(index);
        let mut rejections = Rejections::default();
        let model = &self.tools[tool];
        for _ in 0..self.max_draws {
            let q: Vec<f64> = self
                .arm
                .limits_deg
                .iter()
                .map(|&(lo, hi)| rng.random_range(lo..hi))
                .collect();
            match self.judge(&q, model, &distractors) {
                Ok(pose) => {
                    rejections.kept = 1;
                    return Ok(Configuration {
                        index,
                        tool,
                        joints_deg: q,
                        pose,
                        distractors,
                        rejections,
                    });
                }
                Err(r) => rejections.count(r),
            }
        }
        Err(StereoError::invalid(
            "cuboid",
            format!(
                "no configuration met the sampling rules in {} draws",
                self.max_draws
            ),
        ))
    }

    /// The pose at `q` when it meets every rule, else the first rule it breaks.
    pub fn judge(
        &self,
        q: &[f64],
        tool: &ToolModel,
        distractors: &[Capsule],
    ) -> Result<Pose, Rejection> {
        // The tip first: forward kinematics only, the cheapest test and the most selective.
        let flange = self.arm.fk(q);
        let tip = Vector3::new(flange[(0, 3)], flange[(1, 3)], flange[(2, 3)]) * 1000.0
            + Vector3::new(flange[(0, 2)], flange[(1, 2)], flange[(2, 2)]) * tool.length_mm;
        if !self.cuboid.contains(&tip) {
            return Err(Rejection::OutsideCuboid);
        }
        let pose = scene::pose(&self.arm, tool, q);
        let on_table = |c: &Capsule| {
            distractors
                .iter()
                .any(|d| scene::segment_distance(&c.a, &c.b, &d.a, &d.b) < c.radius + d.radius)
        };
        if scene::under_table(&pose, self.table_z)
            || pose.arm.iter().skip(2).chain(&pose.tool).any(on_table)
        {
            return Err(Rejection::Table);
        }
        if scene::collides(&pose, 5.0) {
            return Err(Rejection::SelfCollision);
        }
        let mut behind = false;
        for cam in &self.cameras {
            match scene::occlusion(&pose, tool.length_mm, &cam.position, 4.0) {
                Some(Rejection::ToolHidden) => return Err(Rejection::ToolHidden),
                Some(_) => behind = true,
                None => {}
            }
        }
        if behind {
            return Err(Rejection::ArmBehindTool);
        }
        Ok(pose)
    }

    /// The lighting of the two shots of sample `index` (the robot with the tool, and the
    /// robot alone a moment later: a little drift between them).
    fn lighting(&self, index: usize) -> (Lighting, Lighting) {
        let mut rng = self.rng(index, 2);
        let r = self.lighting;
        let pick = |rng: &mut ChaCha8Rng, (lo, hi): (f64, f64)| {
            if hi > lo {
                rng.random_range(lo..hi)
            } else {
                lo
            }
        };
        let c = &self.cuboid;
        let a = Lighting {
            gain: pick(&mut rng, r.gain),
            temperature_k: pick(&mut rng, r.temperature_k),
            highlight_mm: [
                rng.random_range(c.min_mm[0] - 800.0..c.max_mm[0] + 800.0),
                rng.random_range(c.min_mm[1] - 800.0..c.max_mm[1] + 800.0),
                c.max_mm[2] + rng.random_range(300.0..1200.0),
            ],
            highlight_strength: if r.highlight {
                rng.random_range(0.3..1.0)
            } else {
                0.0
            },
        };
        let b = Lighting {
            gain: a.gain * rng.random_range(0.98..1.02),
            temperature_k: a.temperature_k + rng.random_range(-80.0..80.0),
            ..a
        };
        (a, b)
    }

    fn palette(&self, tool: usize) -> Palette {
        let arm = match self.arm.name {
            "iiwa14" => [0.92, 0.48, 0.12],
            "ur10" => [0.62, 0.72, 0.82],
            _ => [0.88, 0.88, 0.84],
        };
        let grip = match self.tools[tool].name {
            "chisel" => [0.82, 0.62, 0.30],
            "marker" => [0.10, 0.30, 0.85],
            _ => [0.80, 0.10, 0.10],
        };
        Palette {
            arm,
            wrist: [0.22, 0.22, 0.24],
            metal: [0.72, 0.72, 0.75],
            grip,
            distractors: [
                [0.20, 0.60, 0.25],
                [0.85, 0.80, 0.15],
                [0.45, 0.25, 0.60],
                [0.15, 0.55, 0.65],
            ],
        }
    }

    /// Sample `index` with its pictures: `backdrops` are the pictures backgrounds are taken
    /// from (one per sample, cropped differently for each camera); none: a procedural
    /// workshop backdrop per sample.
    pub fn sample(&self, index: usize, backdrops: &[RgbImage]) -> Result<Sample, StereoError> {
        let config = self.configuration(index)?;
        Ok(self.render(&config, backdrops))
    }

    /// Renders a drawn configuration's pictures and labels.
    pub fn render(&self, config: &Configuration, backdrops: &[RgbImage]) -> Sample {
        let pose = &config.pose;
        let (light_a, light_b) = self.lighting(config.index);
        let palette = self.palette(config.tool);
        let mut rng = self.rng(config.index, 3);
        // One scene behind the robot per sample, which each camera sees a part of.
        let procedural;
        let source = if backdrops.is_empty() {
            let w = self.cameras.iter().map(|c| c.width).max().unwrap_or(1);
            let h = self.cameras.iter().map(|c| c.height).max().unwrap_or(1);
            procedural = render::procedural_backdrop(w * 13 / 10 + 1, h * 13 / 10 + 1, &mut rng);
            &procedural
        } else {
            &backdrops[rng.random_range(0..backdrops.len())]
        };
        let threshold = self.removal_threshold();
        let views = self
            .cameras
            .iter()
            .enumerate()
            .map(|(k, cam)| {
                let backdrop = crop(source, cam, k);
                let arm = render::draw(cam, &pose.arm);
                let tool = render::draw(cam, &pose.tool);
                let dis = render::draw(cam, &config.distractors);
                let stream = |shot: u64| self.rng(config.index, 16 + 8 * k as u64 + shot);
                let shoot = |layers: &[&Layer], light: &Lighting, shot: u64| {
                    let mut noise_rng = stream(shot);
                    let noise = (self.noise > 0.0).then_some((self.noise, &mut noise_rng));
                    render::compose(cam, layers, &backdrop, light, &palette, noise)
                };
                let (robot_tool, _) = shoot(&[&arm, &tool, &dis], &light_a, 0);
                let (robot, shown) = shoot(&[&arm, &dis], &light_b, 1);
                let (background, _) = shoot(&[&dis], &light_a, 2);
                let (robot_background, _) = shoot(&[&dis], &light_b, 3);
                // The truth of the robot removal: the scene without the arm, with the same
                // sensor noise as the robot-with-tool picture.
                let (truth, _) = shoot(&[&tool, &dis], &light_a, 0);
                let true_mask: Vec<bool> = shown
                    .iter()
                    .map(|m| m.is_some_and(Material::is_arm))
                    .collect();
                let shots = Shots {
                    robot_tool,
                    robot,
                    background,
                    robot_background,
                };
                let mut view = view_of(cam, pose, shots, threshold, tool.mask());
                let (error_image, removal_error) = removal::error_image(
                    view.picture(PictureKind::RobotFree),
                    &truth,
                    &view.robot_mask,
                    &true_mask,
                );
                view.mask_iou = removal::iou(&view.robot_mask, &true_mask);
                view.removal_error = removal_error;
                view.error_image = error_image;
                view
            })
            .collect();
        Sample {
            index: config.index,
            tool: self.tools[config.tool].name.to_string(),
            joints_deg: config.joints_deg.clone(),
            tip_mm: pose.tip.into(),
            axis: pose.axis.into(),
            views,
            rejections: config.rejections,
        }
    }

    /// The grey-level difference above which a pixel of the robot-alone picture is robot.
    fn removal_threshold(&self) -> u8 {
        (5.0 * self.noise).clamp(6.0, 250.0) as u8
    }

    /// A sample from pictures a real cell took (one [`Shots`] per camera, in the rig's
    /// order) at the configuration it reached for `config`: labelled from the reached joints'
    /// forward kinematics (the robot's own precision), the robot removed as for rendered
    /// pictures. No renderer truth here: the mask IoU and removal error are NaN.
    pub fn assemble(
        &self,
        config: &Configuration,
        reached_deg: &[f64],
        shots: Vec<Shots>,
    ) -> Sample {
        let pose = scene::pose(&self.arm, &self.tools[config.tool], reached_deg);
        let threshold = self.removal_threshold();
        let views = self
            .cameras
            .iter()
            .zip(shots)
            .map(|(cam, shots)| {
                let tool = render::draw(cam, &pose.tool).mask();
                view_of(cam, &pose, shots, threshold, tool)
            })
            .collect();
        Sample {
            index: config.index,
            tool: self.tools[config.tool].name.to_string(),
            joints_deg: reached_deg.to_vec(),
            tip_mm: pose.tip.into(),
            axis: pose.axis.into(),
            views,
            rejections: config.rejections,
        }
    }

    /// Where the renderer draws the held tool's tip in camera `k`: the centroid of a 6 mm
    /// sphere drawn at the end of the tool's last capsule as the renderer has it (a check of
    /// the labels against the pictures, independent of the label's projection).
    pub fn drawn_tip(&self, config: &Configuration, k: usize) -> Option<[f64; 2]> {
        let last = config.pose.tool.last()?;
        let end = last.b + (last.b - last.a).normalize() * last.radius;
        let marker = Capsule {
            a: end,
            b: end,
            radius: 6.0,
            material: Material::ToolMetal,
        };
        let layer = render::draw(&self.cameras[k], &[marker]);
        let (mut sx, mut sy, mut n) = (0.0, 0.0, 0.0);
        for (i, m) in layer.material.iter().enumerate() {
            if m.is_some() {
                sx += (i as u32 % layer.width) as f64 + 0.5;
                sy += (i as u32 / layer.width) as f64 + 0.5;
                n += 1.0;
            }
        }
        (n > 0.0).then(|| [sx / n, sy / n])
    }
}

/// The four pictures a camera takes of a sample (section 8.3.2): the robot holding the tool,
/// the robot alone, and the scene without the robot at the time of each.
#[derive(Debug, Clone)]
pub struct Shots {
    pub robot_tool: RgbImage,
    pub robot: RgbImage,
    pub background: RgbImage,
    pub robot_background: RgbImage,
}

/// One camera's view of a sample at `pose`: the labels, the robot's mask from the
/// robot-alone picture against its background, and the robot-free picture (the truth
/// fields NaN and empty until the renderer fills them in).
fn view_of(
    cam: &Camera,
    pose: &Pose,
    shots: Shots,
    threshold: u8,
    tool_pixels: Vec<bool>,
) -> SampleView {
    let mask = removal::robot_mask(&shots.robot, &shots.robot_background, threshold);
    let robot_free = removal::remove(&shots.robot_tool, &shots.background, &mask, 2);
    let tip_camera = cam.to_camera(&pose.tip);
    let pixel = cam.project_camera(&tip_camera).unwrap_or([f64::NAN; 2]);
    SampleView {
        camera: cam.name.clone(),
        tip_camera_mm: tip_camera.into(),
        axis_camera: cam.direction_to_camera(&pose.axis).into(),
        pixel,
        pictures: vec![
            (PictureKind::RobotTool, shots.robot_tool),
            (PictureKind::Robot, shots.robot),
            (PictureKind::Background, shots.background),
            (PictureKind::RobotBackground, shots.robot_background),
            (PictureKind::RobotFree, robot_free),
        ],
        mask_iou: f64::NAN,
        robot_mask: mask,
        removal_error: f64::NAN,
        error_image: RgbImage::new(0, 0),
        tool_pixels,
    }
}

/// Camera `k`'s backdrop from a source picture: the source scaled to cover the picture with a
/// margin, and a crop offset per camera (the two cameras see different parts of the scene).
fn crop(src: &RgbImage, cam: &Camera, k: usize) -> RgbImage {
    let (w, h) = (cam.width, cam.height);
    let offset = |(sw, sh): (u32, u32)| ((sw - w) * (k as u32 % 2), (sh - h) / 2);
    let scale = (w as f64 * 1.3 / src.width() as f64).max(h as f64 * 1.3 / src.height() as f64);
    // A source of the right size already (the procedural backdrop): no resampling.
    if (scale - 1.0).abs() < 0.02 && src.width() >= w && src.height() >= h {
        let (dx, dy) = offset(src.dimensions());
        return image::imageops::crop_imm(src, dx, dy, w, h).to_image();
    }
    let (sw, sh) = (
        ((src.width() as f64 * scale).ceil() as u32).max(w),
        ((src.height() as f64 * scale).ceil() as u32).max(h),
    );
    let scaled = image::imageops::resize(src, sw, sh, image::imageops::FilterType::Triangle);
    let (dx, dy) = offset((sw, sh));
    image::imageops::crop_imm(&scaled, dx, dy, w, h).to_image()
}

/// A drawn configuration of one sample.
#[derive(Debug, Clone)]
pub struct Configuration {
    pub index: usize,
    /// Which of the plan's tools the robot holds.
    pub tool: usize,
    pub joints_deg: Vec<f64>,
    pub pose: Pose,
    pub distractors: Vec<Capsule>,
    pub rejections: Rejections,
}

/// How many draws each sampling rule rejected (and how many were kept).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Rejections {
    pub outside_cuboid: u64,
    pub table: u64,
    pub self_collision: u64,
    pub tool_hidden: u64,
    pub arm_behind_tool: u64,
    pub kept: u64,
}

impl Rejections {
    fn count(&mut self, r: Rejection) {
        match r {
            Rejection::OutsideCuboid => self.outside_cuboid += 1,
            Rejection::Table => self.table += 1,
            Rejection::SelfCollision => self.self_collision += 1,
            Rejection::ToolHidden => self.tool_hidden += 1,
            Rejection::ArmBehindTool => self.arm_behind_tool += 1,
        }
    }

    pub fn add(&mut self, o: &Rejections) {
        self.outside_cuboid += o.outside_cuboid;
        self.table += o.table;
        self.self_collision += o.self_collision;
        self.tool_hidden += o.tool_hidden;
        self.arm_behind_tool += o.arm_behind_tool;
        self.kept += o.kept;
    }

    pub fn draws(&self) -> u64 {
        self.outside_cuboid
            + self.table
            + self.self_collision
            + self.tool_hidden
            + self.arm_behind_tool
            + self.kept
    }
}

/// The pictures of one camera and sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PictureKind {
    RobotTool,
    Robot,
    Background,
    RobotBackground,
    RobotFree,
}

impl PictureKind {
    pub fn as_str(self) -> &'static str {
        match self {
            PictureKind::RobotTool => "robot-tool",
            PictureKind::Robot => "robot",
            PictureKind::Background => "background",
            PictureKind::RobotBackground => "robot-background",
            PictureKind::RobotFree => "robot-free",
        }
    }
}

/// A sample: the configuration, the tool tip's labels and every camera's pictures.
#[derive(Debug, Clone)]
pub struct Sample {
    pub index: usize,
    pub tool: String,
    pub joints_deg: Vec<f64>,
    pub tip_mm: [f64; 3],
    pub axis: [f64; 3],
    pub views: Vec<SampleView>,
    pub rejections: Rejections,
}

/// One camera's view of a sample.
#[derive(Debug, Clone)]
pub struct SampleView {
    pub camera: String,
    pub tip_camera_mm: [f64; 3],
    pub axis_camera: [f64; 3],
    /// The tip's pixel coordinates (continuous; see [`super::camera`]).
    pub pixel: [f64; 2],
    pub pictures: Vec<(PictureKind, RgbImage)>,
    /// The robot mask's intersection over union with the renderer's.
    pub mask_iou: f64,
    /// The robot's mask found by the removal (from the robot-alone picture).
    pub robot_mask: Vec<bool>,
    /// Mean absolute difference of the robot-free picture from the scene rendered without
    /// the arm, grey levels.
    pub removal_error: f64,
    pub error_image: RgbImage,
    /// Where the held tool is drawn when nothing is in front of it.
    pub tool_pixels: Vec<bool>,
}

impl Sample {
    pub fn picture(&self, camera: usize, kind: PictureKind) -> &RgbImage {
        self.views[camera].picture(kind)
    }
}

impl SampleView {
    pub fn picture(&self, kind: PictureKind) -> &RgbImage {
        &self
            .pictures
            .iter()
            .find(|(k, _)| *k == kind)
            .expect("every kind is made")
            .1
    }
}

/// A standard rig for `table`-mounted robots: two 640 x 480 cameras 1.7 m in front of the
/// robot, 0.7 m apart, looking at a point 0.55 m in front of it.
pub fn default_rig() -> Vec<Camera> {
    [("left", -350.0), ("right", 350.0)]
        .iter()
        .map(|&(name, y)| {
            Camera::looking_at(
                name,
                (640, 480),
                (620.0, 620.0, 320.0, 240.0),
                [1700.0, y, 900.0],
                [550.0, 0.0, 350.0],
                [0.0, 0.0, 1.0],
                "cameras",
            )
            .expect("a valid camera")
        })
        .collect()
}

#[cfg(test)]
mod tests;
