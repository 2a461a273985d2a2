//! Robot removal (thesis 8.3.2): the robot's mask from the robot-alone picture against its
//! background, and the robot replaced by background pixels with smoothed edges.

use image::RgbImage;

/// The robot's mask: pixels where the robot-alone picture differs from its background by
/// more than `threshold` grey levels in some channel, then opened (isolated noise removed);
/// with the faint differences near it ([`faint_differences`]: the robot's shaded side
/// against a background of almost its colour); then closed and its holes filled (where the
/// robot's colour met the background's).
pub fn robot_mask(robot: &RgbImage, background: &RgbImage, threshold: u8) -> Vec<bool> {
    let (w, h) = robot.dimensions();
    let raw: Vec<bool> = robot
        .pixels()
        .zip(background.pixels())
        .map(|(a, b)| (0..3).any(|c| a.0[c].abs_diff(b.0[c]) > threshold))
        .collect();
    let mut opened = dilate(&erode(&raw, w, h, 1), w, h, 1);
    let faint = faint_differences(robot, background, &opened);
    for (m, f) in opened.iter_mut().zip(faint) {
        *m |= f;
    }
    // Closing fills gaps up to twice its radius: 5 px at 640 x 480, in proportion elsewhere.
    let closing = (w.max(h) as i64 / 128).clamp(2, 16);
    // Holes up to four closing radii across are camouflage; larger ones are background
    // seen between the links (the faint differences found most camouflage already).
    let max_hole = (4 * closing * 4 * closing) as usize;
    fill_holes(
        &erode(&dilate(&opened, w, h, closing), w, h, closing),
        w,
        h,
        max_hole,
    )
}

/// Radius of the median window of [`faint_differences`].
const FAINT_RADIUS: usize = 2;

/// Pixels where the two pictures differ by less than the per-pixel threshold but more than
/// their noise can explain: the median of the channels' summed absolute difference over a
/// 5 x 5 window, against the spread of that median over the picture (the noise, measured in
/// the pictures themselves: no camera model needed). The median keeps edges where they are
/// (a pixel beside a strong edge has fewer than half its window on the robot), where a mean
/// would grow the mask by its radius.
fn faint_differences(robot: &RgbImage, background: &RgbImage, found: &[bool]) -> Vec<bool> {
    let (w, h) = (robot.width() as usize, robot.height() as usize);
    let mut out = vec![false; found.len()];
    let r = FAINT_RADIUS;
    if w <= 2 * r || h <= 2 * r || !found.iter().any(|&f| f) {
        return out;
    }
    let diff: Vec<u16> = robot
        .pixels()
        .zip(background.pixels())
        .map(|(a, b)| (0..3).map(|c| u16::from(a.0[c].abs_diff(b.0[c]))).sum())
        .collect();
    let median_at = |x: usize, y: usize| {
        let mut window = [0u16; (2 * FAINT_RADIUS + 1) * (2 * FAINT_RADIUS + 1)];
        let mut k = 0;
        for yy in y - r..=y + r {
            for xx in x - r..=x + r {
                window[k] = diff[yy * w + xx];
                k += 1;
            }
        }
        let mid = window.len() / 2;
        *window.select_nth_unstable(mid).1
    };
    // The noise: medians on a grid over the picture. The robot and its faint parts only
    // raise values, so the spread is read below the median and mirrored above it.
    let step = (w.max(h) / 96).max(1);
    let mut noise: Vec<u16> = (r..h - r)
        .step_by(step)
        .flat_map(|y| (r..w - r).step_by(step).map(move |x| (x, y)))
        .filter(|&(x, y)| !found[y * w + x])
        .map(|(x, y)| median_at(x, y))
        .collect();
    if noise.len() < 64 {
        return out;
    }
    noise.sort_unstable();
    let level = f64::from(noise[noise.len() / 2]);
    let spread = level - f64::from(noise[noise.len() / 100]);
    // Twice the noise's spread above its level (and at least 3 grey levels): clear of the
    // noise, far below the per-pixel threshold.
    let limit = level + (2.0 * spread).max(3.0);
    let near = dilate(found, w as u32, h as u32, r as i64);
    for y in r..h - r {
        for x in r..w - r {
            let i = y * w + x;
            // Beside what was found the window straddles the robot's anti-aliased rim:
            // left to the closing, which bridges the gap to faint parts further on.
            if !near[i] && f64::from(median_at(x, y)) > limit {
                out[i] = true;
            }
        }
    }
    out
}

/// The mask with every unset region that does not reach the picture's border set: the parts
/// of the robot whose colour happened to match the background behind them.
fn fill_holes(mask: &[bool], w: u32, h: u32, max_hole: usize) -> Vec<bool> {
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
    flood(mask, &mut outside, &mut stack, w, h);
    // Holes larger than `max_hole` are background seen through the arm: kept unset.
    if max_hole < mask.len() {
        let mut seen = outside.clone();
        for start in 0..mask.len() {
            if mask[start] || seen[start] {
                continue;
            }
            let mut region = vec![start];
            seen[start] = true;
            let mut k = 0;
            while k < region.len() {
                let i = region[k];
                k += 1;
                let (x, y) = (i % w, i / w);
                for j in [
                    (x > 0).then(|| i - 1),
                    (x + 1 < w).then(|| i + 1),
                    (y > 0).then(|| i - w),
                    (y + 1 < h).then(|| i + w),
                ]
                .into_iter()
                .flatten()
                {
                    if !mask[j] && !seen[j] {
                        seen[j] = true;
                        region.push(j);
                    }
                }
            }
            if region.len() > max_hole {
                for i in region {
                    outside[i] = true;
                }
            }
        }
    }
    outside.iter().map(|o| !o).collect()
}

fn flood(mask: &[bool], outside: &mut [bool], stack: &mut Vec<usize>, w: usize, h: usize) {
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

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// A 200 x 160 pair: the background grey 100 with noise; in the robot picture a ring
    /// (strong: +60) whose right half is faint (+5, under the per-pixel threshold of 7),
    /// around a 60-pixel-wide hole of background.
    fn pair() -> (RgbImage, RgbImage, Vec<bool>) {
        let (w, h) = (200u32, 160u32);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut noise = |v: f64| {
            let n: f64 = (0..4).map(|_| rng.random_range(-1.5..1.5)).sum();
            (v + n).round().clamp(0.0, 255.0) as u8
        };
        let mut robot = RgbImage::new(w, h);
        let mut background = RgbImage::new(w, h);
        let mut truth = vec![false; (w * h) as usize];
        for y in 0..h {
            for x in 0..w {
                let (dx, dy) = (x as f64 - 100.0, y as f64 - 80.0);
                let d = dx.hypot(dy);
                let on_ring = (30.0..55.0).contains(&d);
                truth[(y * w + x) as usize] = on_ring;
                let lift = match (on_ring, dx > 0.0) {
                    (false, _) => 0.0,
                    (true, false) => 60.0,
                    (true, true) => 5.0,
                };
                let b = image::Rgb([noise(100.0), noise(100.0), noise(100.0)]);
                background.put_pixel(x, y, b);
                robot.put_pixel(
                    x,
                    y,
                    image::Rgb([
                        noise(100.0 + lift),
                        noise(100.0 + lift),
                        noise(100.0 + lift),
                    ]),
                );
            }
        }
        (robot, background, truth)
    }

    #[test]
    fn faint_parts_join_the_mask_and_a_wide_hole_stays_background() {
        let (robot, background, truth) = pair();
        let mask = robot_mask(&robot, &background, 7);
        let iou_all = iou(&mask, &truth);
        assert!(iou_all > 0.95, "IoU {iou_all}");
        // The faint half is found, the hole in the middle is not filled.
        let w = 200usize;
        assert!(mask[80 * w + 100 + 42], "the faint half");
        assert!(!mask[80 * w + 100], "the hole");
        // Without the faint differences the right half is lost.
        let strict: Vec<bool> = robot
            .pixels()
            .zip(background.pixels())
            .map(|(a, b)| (0..3).any(|c| a.0[c].abs_diff(b.0[c]) > 7))
            .collect();
        assert!(iou(&strict, &truth) < 0.75, "{}", iou(&strict, &truth));
    }
}
