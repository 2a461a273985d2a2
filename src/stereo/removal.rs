//! Robot removal (thesis 8.3.2): the robot's mask from the robot-alone picture against its
//! background, and the robot replaced by background pixels with smoothed edges.

use image::RgbImage;

/// The robot's mask: pixels where the robot-alone picture differs from its background by
/// more than `threshold` grey levels in some channel, then opened (isolated noise removed)
/// and closed (holes where the robot's colour met the background's filled).
pub fn robot_mask(robot: &RgbImage, background: &RgbImage, threshold: u8) -> Vec<bool> {
    let (w, h) = robot.dimensions();
    let raw: Vec<bool> = robot
        .pixels()
        .zip(background.pixels())
        .map(|(a, b)| (0..3).any(|c| a.0[c].abs_diff(b.0[c]) > threshold))
        .collect();
    let opened = dilate(&erode(&raw, w, h, 1), w, h, 1);
    // Closing fills gaps up to twice its radius: 5 px at 640 x 480, in proportion elsewhere.
    let closing = (w.max(h) as i64 / 128).clamp(2, 16);
    fill_holes(&erode(&dilate(&opened, w, h, closing), w, h, closing), w, h)
}

/// The mask with every unset region that does not reach the picture's border set: the parts
/// of the robot whose colour happened to match the background behind them.
fn fill_holes(mask: &[bool], w: u32, h: u32) -> Vec<bool> {
    let (w, h) = (w as usize, h as usize);
    let mut outside = vec![false; mask.len()];
    let mut stack: Vec<usize> = (0..w)
        .flat_map(|x| [x, (h - 1) * w + x])
        .chain((0..h).flat_map(|y| [y * w, y * w + w - 1]))
        .filter(|&i| !mask[i])
        .collect();
    for &i in &stack {
        outside[i] = true;
    }
    while let Some(i) = stack.pop() {
        let (x, y) = (i % w, i / w);
        let mut visit = |j: usize| {
            if !mask[j] && !outside[j] {
                outside[j] = true;
                stack.push(j);
            }
        };
        if x > 0 {
            visit(i - 1);
        }
        if x + 1 < w {
            visit(i + 1);
        }
        if y > 0 {
            visit(i - w);
        }
        if y + 1 < h {
            visit(i + w);
        }
    }
    outside.iter().map(|o| !o).collect()
}

/// Square-neighbourhood erosion of radius `r` (out-of-picture counts as set, so the robot
/// entering at an edge keeps its edge pixels).
fn erode(mask: &[bool], w: u32, h: u32, r: i64) -> Vec<bool> {
    morph(mask, w, h, r, true)
}

fn dilate(mask: &[bool], w: u32, h: u32, r: i64) -> Vec<bool> {
    morph(mask, w, h, r, false)
}

/// Separable min (erode) or max (dilate) over a `(2r + 1)` square: a running count of set
/// pixels over each row's, then each column's, window.
fn morph(mask: &[bool], w: u32, h: u32, r: i64, erode: bool) -> Vec<bool> {
    let (w, h) = (w as usize, h as usize);
    let r = r as usize;
    let full = 2 * r + 1;
    // One line of `n` pixels at `stride`: out-of-picture pixels count as set when eroding.
    let line = |src: &[bool], out: &mut [bool], start: usize, stride: usize, n: usize| {
        let at = |k: isize| -> usize {
            if k < 0 || k as usize >= n {
                usize::from(erode)
            } else {
                usize::from(src[start + k as usize * stride])
            }
        };
        let mut count: usize = (-(r as isize)..=r as isize).map(at).sum();
        for k in 0..n {
            out[start + k * stride] = if erode { count == full } else { count > 0 };
            count = count + at((k + r + 1) as isize) - at(k as isize - r as isize);
        }
    };
    let mut rows = vec![false; mask.len()];
    for y in 0..h {
        line(mask, &mut rows, y * w, 1, w);
    }
    let mut out = vec![false; mask.len()];
    for x in 0..w {
        line(&rows, &mut out, x, w, h);
    }
    out
}

/// The picture with the masked pixels replaced by `background`'s, blended over a soft edge:
/// the mask widened by `feather` pixels and box-blurred over as much, so that the robot's
/// anti-aliased rim goes too and no hard seam is left.
pub fn remove(picture: &RgbImage, background: &RgbImage, mask: &[bool], feather: i64) -> RgbImage {
    let (w, h) = picture.dimensions();
    let wide = dilate(mask, w, h, feather);
    let alpha = box_blur(&wide, w, h, feather);
    let mut out = picture.clone();
    for (i, px) in out.pixels_mut().enumerate() {
        let a = alpha[i];
        if a > 0.0 {
            let (x, y) = (i as u32 % w, i as u32 / w);
            let b = background.get_pixel(x, y).0;
            for (p, &bc) in px.0.iter_mut().zip(b.iter()) {
                *p = (*p as f32 * (1.0 - a) + bc as f32 * a + 0.5) as u8;
            }
        }
    }
    out
}

/// A mask's mean over a `(2r + 1)` square (a summed-area table), with the mask's set pixels
/// kept at 1 (the blur only softens the outside of the edge).
fn box_blur(mask: &[bool], w: u32, h: u32, r: i64) -> Vec<f32> {
    let (w, h, r) = (w as usize, h as usize, r as usize);
    let mut sums = vec![0u32; (w + 1) * (h + 1)];
    for y in 0..h {
        for x in 0..w {
            sums[(y + 1) * (w + 1) + x + 1] = u32::from(mask[y * w + x])
                + sums[y * (w + 1) + x + 1]
                + sums[(y + 1) * (w + 1) + x]
                - sums[y * (w + 1) + x];
        }
    }
    let n = ((2 * r + 1) * (2 * r + 1)) as f32;
    let mut out = vec![0f32; mask.len()];
    for y in 0..h {
        let (y0, y1) = (y.saturating_sub(r), (y + r + 1).min(h));
        for x in 0..w {
            let i = y * w + x;
            if mask[i] {
                out[i] = 1.0;
                continue;
            }
            let (x0, x1) = (x.saturating_sub(r), (x + r + 1).min(w));
            let s = sums[y1 * (w + 1) + x1] + sums[y0 * (w + 1) + x0]
                - sums[y0 * (w + 1) + x1]
                - sums[y1 * (w + 1) + x0];
            out[i] = s as f32 / n;
        }
    }
    out
}

/// Intersection over union of two masks (1 when both are empty).
pub fn iou(a: &[bool], b: &[bool]) -> f64 {
    let (mut inter, mut union) = (0usize, 0usize);
    for (x, y) in a.iter().zip(b) {
        inter += usize::from(*x && *y);
        union += usize::from(*x || *y);
    }
    if union == 0 {
        1.0
    } else {
        inter as f64 / union as f64
    }
}

/// The error image of a removal against the truth: the absolute difference, amplified 4x,
/// with the mask's false positives tinted red and its misses blue.
pub fn error_image(
    removed: &RgbImage,
    truth: &RgbImage,
    mask: &[bool],
    true_mask: &[bool],
) -> (RgbImage, f64) {
    let mut out = RgbImage::new(removed.width(), removed.height());
    let mut total = 0.0;
    for (i, (px, (a, b))) in out
        .pixels_mut()
        .zip(removed.pixels().zip(truth.pixels()))
        .enumerate()
    {
        let d = (0..3).map(|c| a.0[c].abs_diff(b.0[c]) as f64).sum::<f64>() / 3.0;
        total += d;
        let g = (d * 4.0).min(255.0) as u8;
        *px = match (mask[i], true_mask[i]) {
            (true, false) => image::Rgb([255, g / 2, g / 2]),
            (false, true) => image::Rgb([g / 2, g / 2, 255]),
            _ => image::Rgb([g, g, g]),
        };
    }
    (
        out,
        total / (removed.width() * removed.height()).max(1) as f64,
    )
}
