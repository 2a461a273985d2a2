//! The simulated cameras' pictures: capsules drawn with a depth buffer and simple shading over a
//! backdrop, under a lighting of the sample (gain, colour temperature, a moving highlight), with
//! sensor noise. Fast and seedable, on the CPU.
//!
//! Each capsule is drawn over the bounding rectangle of its projection by an exact per-pixel
//! ray test (its silhouette has no polygon edges to rasterise); the nearest hit wins, as in a
//! z-buffer. Rays pass through pixel centres (see [`super::camera`]).

use image::RgbImage;
use nalgebra::Vector3;
use rand::Rng;

use super::camera::Camera;
use super::scene::{Capsule, Material, ray_capsule};

/// Depth, normal (camera frame) and material per pixel of one group of capsules.
#[derive(Debug, Clone)]
pub struct Layer {
    pub width: u32,
    pub height: u32,
    /// Depth along the optical axis, mm; infinite where nothing was drawn.
    pub depth: Vec<f32>,
    pub normal: Vec<[f32; 3]>,
    pub material: Vec<Option<Material>>,
}

impl Layer {
    fn empty(camera: &Camera) -> Layer {
        let n = (camera.width * camera.height) as usize;
        Layer {
            width: camera.width,
            height: camera.height,
            depth: vec![f32::INFINITY; n],
            normal: vec![[0.0; 3]; n],
            material: vec![None; n],
        }
    }

    /// Pixels covered, as a mask.
    pub fn mask(&self) -> Vec<bool> {
        self.material.iter().map(Option::is_some).collect()
    }
}

/// Draws `capsules` as `camera` sees them.
pub fn draw(camera: &Camera, capsules: &[Capsule]) -> Layer {
    let mut layer = Layer::empty(camera);
    let (w, h) = (camera.width as i64, camera.height as i64);
    for c in capsules {
        let a = camera.to_camera(&c.a);
        let b = camera.to_camera(&c.b);
        let Some((x0, y0, x1, y1)) = bounds(camera, &a, &b, c.radius) else {
            continue;
        };
        let local = Capsule { a, b, ..*c };
        let (x0, y0) = (x0.max(0), y0.max(0));
        let (x1, y1) = (x1.min(w - 1), y1.min(h - 1));
        for y in y0..=y1 {
            for x in x0..=x1 {
                let dir = camera.ray(x as f64 + 0.5, y as f64 + 0.5);
                let Some((t, n)) = ray_capsule(&Vector3::zeros(), &dir, &local) else {
                    continue;
                };
                let i = (y * w + x) as usize;
                if (t as f32) < layer.depth[i] {
                    layer.depth[i] = t as f32;
                    layer.normal[i] = [n.x as f32, n.y as f32, n.z as f32];
                    layer.material[i] = Some(c.material);
                }
            }
        }
    }
    layer
}

/// The pixel rectangle a capsule (camera frame) can cover, or `None` when it is behind the
/// camera; a capsule reaching behind the camera's plane may cover any pixel.
fn bounds(
    camera: &Camera,
    a: &Vector3<f64>,
    b: &Vector3<f64>,
    r: f64,
) -> Option<(i64, i64, i64, i64)> {
    let lo = a.inf(b) - Vector3::repeat(r);
    let hi = a.sup(b) + Vector3::repeat(r);
    if hi.z <= 1e-3 {
        return None;
    }
    if lo.z <= 1e-3 {
        return Some((0, 0, camera.width as i64, camera.height as i64));
    }
    let (mut u0, mut v0, mut u1, mut v1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
    for k in 0..8 {
        let p = Vector3::new(
            if k & 1 == 1 { hi.x } else { lo.x },
            if k & 2 == 2 { hi.y } else { lo.y },
            if k & 4 == 4 { hi.z } else { lo.z },
        );
        let uv = camera.project_camera(&p)?;
        u0 = u0.min(uv[0]);
        v0 = v0.min(uv[1]);
        u1 = u1.max(uv[0]);
        v1 = v1.max(uv[1]);
    }
    let cap = 1e6;
    Some((
        u0.max(-cap).floor() as i64 - 1,
        v0.max(-cap).floor() as i64 - 1,
        u1.min(cap).ceil() as i64 + 1,
        v1.min(cap).ceil() as i64 + 1,
    ))
}

/// The light of one shot: gain, colour temperature, and a highlight (a point light in the
/// base frame, also brightening the backdrop around where it projects).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lighting {
    pub gain: f64,
    pub temperature_k: f64,
    pub highlight_mm: [f64; 3],
    pub highlight_strength: f64,
}

impl Lighting {
    /// RGB multipliers of a colour temperature, normalised to green (a smooth fit of the
    /// black-body colours between 2500 K and 10000 K).
    pub fn tint(&self) -> [f64; 3] {
        let t = (self.temperature_k / 6500.0).clamp(0.3, 2.0);
        let red = t.powf(-0.45);
        let blue = t.powf(0.65);
        [red, 1.0, blue]
    }
}

/// Colours of a scene's materials (albedo, 0..1).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Palette {
    pub arm: [f64; 3],
    pub wrist: [f64; 3],
    pub metal: [f64; 3],
    pub grip: [f64; 3],
    pub distractors: [[f64; 3]; 4],
}

impl Palette {
    fn albedo(&self, m: Material) -> [f64; 3] {
        match m {
            Material::Arm => self.arm,
            Material::Wrist => self.wrist,
            Material::ToolMetal => self.metal,
            Material::ToolGrip => self.grip,
            Material::Distractor(k) => self.distractors[k as usize % 4],
        }
    }
}

/// One picture: the nearest of `layers` at each pixel over `backdrop`, lit, with Gaussian
/// noise of `noise` grey levels from `rng` (`None`: no noise). Also returns which material
/// each pixel shows.
pub fn compose(
    camera: &Camera,
    layers: &[&Layer],
    backdrop: &RgbImage,
    light: &Lighting,
    palette: &Palette,
    noise: Option<(f64, &mut rand_chacha::ChaCha8Rng)>,
) -> (RgbImage, Vec<Option<Material>>) {
    let (w, h) = (camera.width as usize, camera.height as usize);
    let tint = light.tint();
    // Lights in the camera frame: a key light from above the cameras, and the highlight.
    let key = camera
        .direction_to_camera(&Vector3::new(0.3, 0.2, 1.0).normalize())
        .normalize();
    let hl = camera.to_camera(&Vector3::from(light.highlight_mm));
    // The highlight's spot on the backdrop: a Gaussian around its projection, separable.
    let spot_sigma = 0.25 * w.max(h) as f64;
    let (spot_x, spot_y): (Vec<f64>, Vec<f64>) = match camera.project_camera(&hl) {
        Some(s) => (
            (0..w)
                .map(|x| (-(x as f64 - s[0]).powi(2) / (2.0 * spot_sigma.powi(2))).exp())
                .collect(),
            (0..h)
                .map(|y| (-(y as f64 - s[1]).powi(2) / (2.0 * spot_sigma.powi(2))).exp())
                .collect(),
        ),
        None => (vec![0.0; w], vec![0.0; h]),
    };
    let spot_gain = light.highlight_strength * 0.35;
    let scale = [0, 1, 2].map(|c| light.gain * tint[c]);
    let mut noise = noise.map(|(s, rng)| Noise::new(s, rng.random()));
    let mut raw = vec![0u8; w * h * 3];
    let mut shown = vec![None; w * h];
    let backdrop = backdrop.as_raw();
    for (y, &sy) in spot_y.iter().enumerate() {
        for (x, &sx) in spot_x.iter().enumerate() {
            let i = y * w + x;
            let mut nearest: Option<&Layer> = None;
            for l in layers {
                if l.material[i].is_some() && nearest.is_none_or(|n| l.depth[i] < n.depth[i]) {
                    nearest = Some(l);
                }
            }
            let rgb: [f64; 3] = match nearest {
                Some(l) => {
                    let m = l.material[i].expect("chosen for its material");
                    shown[i] = Some(m);
                    let [nx, ny, nz] = l.normal[i];
                    let n = Vector3::new(nx as f64, ny as f64, nz as f64);
                    let p = camera.ray(x as f64 + 0.5, y as f64 + 0.5) * l.depth[i] as f64;
                    let view = (-p).normalize();
                    let to_hl = (hl - p).normalize();
                    let diffuse = n.dot(&key).max(0.0) * 0.55 + n.dot(&to_hl).max(0.0) * 0.25;
                    let shiny = if m == Material::ToolMetal || m == Material::Wrist {
                        0.6
                    } else {
                        0.2
                    };
                    let half = (view + to_hl).normalize();
                    let spec = n.dot(&half).max(0.0).powi(24) * shiny * light.highlight_strength;
                    let albedo = palette.albedo(m);
                    [0, 1, 2].map(|c| (albedo[c] * (0.3 + diffuse) + spec) * 255.0 * scale[c])
                }
                None => {
                    let boost = 1.0 + spot_gain * sx * sy;
                    [0, 1, 2].map(|c| backdrop[3 * i + c] as f64 * boost * scale[c])
                }
            };
            for c in 0..3 {
                let n = noise.as_mut().map_or(0.0, Noise::next);
                // Rounding by truncation after adding 0.5 (the value is clamped first):
                // `f64::round` is a libm call, a sixth of the time of a picture.
                raw[3 * i + c] = ((rgb[c] + n).clamp(0.0, 255.0) + 0.5) as u8;
            }
        }
    }
    let out = RgbImage::from_raw(w as u32, h as u32, raw).expect("sized to the picture");
    (out, shown)
}

/// Gaussian sensor noise, fast: a fixed table of standard normal quantiles indexed by a
/// seeded 64-bit generator (wyrand). A picture's noise costs a few nanoseconds a channel
/// instead of a normal draw's tens; the table's 4096 levels are far finer than a grey level.
struct Noise {
    sigma: f64,
    state: u64,
}

fn normal_table() -> &'static [f64; 4096] {
    static TABLE: std::sync::OnceLock<[f64; 4096]> = std::sync::OnceLock::new();
    TABLE.get_or_init(|| {
        let normal = rand_distr::Normal::new(0.0, 1.0).expect("unit normal");
        // Quantiles by sorting a large sample: the table is symmetric enough and exact
        // enough for noise; computed once per process.
        let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(7);
        let mut v: Vec<f64> = (0..4096 * 16).map(|_| rng.sample(normal)).collect();
        v.sort_by(f64::total_cmp);
        std::array::from_fn(|k| v[k * 16 + 8])
    })
}

impl Noise {
    fn new(sigma: f64, seed: u64) -> Noise {
        Noise { sigma, state: seed }
    }

    fn next(&mut self) -> f64 {
        self.state = self.state.wrapping_add(0xa076_1d64_78bd_642f);
        let t = u128::from(self.state) * u128::from(self.state ^ 0xe703_7ed1_a0b4_28db);
        let r = ((t >> 64) as u64) ^ (t as u64);
        self.sigma * normal_table()[(r >> 52) as usize]
    }
}

/// A workshop-like backdrop from a seed: a wall and a bench in two tones, a few boxes and
/// shelves, and a fine texture.
pub fn procedural_backdrop(width: u32, height: u32, rng: &mut impl Rng) -> RgbImage {
    let base: [f64; 3] = [0, 1, 2].map(|_| rng.random_range(60.0..170.0));
    let bench: [f64; 3] = [0, 1, 2].map(|_| rng.random_range(50.0..140.0));
    let horizon = rng.random_range(0.35..0.6) * height as f64;
    let boxes: Vec<(f64, f64, f64, f64, [f64; 3])> = (0..rng.random_range(3..8))
        .map(|_| {
            let x = rng.random_range(0.0..width as f64);
            let y = rng.random_range(0.0..height as f64);
            let bw = rng.random_range(20.0..width as f64 / 3.0);
            let bh = rng.random_range(20.0..height as f64 / 3.0);
            (
                x,
                y,
                bw,
                bh,
                [0, 1, 2].map(|_| rng.random_range(30.0..220.0)),
            )
        })
        .collect();
    let (fx, fy) = (rng.random_range(0.02..0.09), rng.random_range(0.02..0.09));
    // The texture is separable: a sine per column times a cosine per row.
    let waves_x: Vec<f64> = (0..width).map(|x| (x as f64 * fx).sin()).collect();
    let waves_y: Vec<f64> = (0..height).map(|y| (y as f64 * fy).cos()).collect();
    RgbImage::from_fn(width, height, |x, y| {
        let (xf, yf) = (x as f64, y as f64);
        let mut c = if yf < horizon { base } else { bench };
        for (bx, by, bw, bh, col) in &boxes {
            if xf >= *bx && xf < bx + bw && yf >= *by && yf < by + bh {
                c = *col;
            }
        }
        let texture = 8.0 * waves_x[x as usize] * waves_y[y as usize];
        let shade = 1.0 - 0.25 * yf / height as f64;
        image::Rgb([0, 1, 2].map(|k| (c[k] * shade + texture).clamp(0.0, 255.0) as u8))
    })
}
