//! Classical baselines on a stereo localisation dataset: the tool tip triangulated from both
//! calibrated cameras, from given pixel positions (the labels' own consistency check) or
//! from a simple detector's.

use image::RgbImage;
use nalgebra::{Matrix3x4, Matrix4, Vector3};

/// The 3D point whose projections are nearest `uv` in the cameras of projection matrices
/// `p` (linear triangulation, DLT: the null vector of the stacked `u p3 - p1`, `v p3 - p2`).
pub fn triangulate(p: &[Matrix3x4<f64>], uv: &[[f64; 2]]) -> Option<Vector3<f64>> {
    let mut a = nalgebra::DMatrix::<f64>::zeros(2 * p.len(), 4);
    for (k, (m, x)) in p.iter().zip(uv).enumerate() {
        for j in 0..4 {
            a[(2 * k, j)] = x[0] * m[(2, j)] - m[(0, j)];
            a[(2 * k + 1, j)] = x[1] * m[(2, j)] - m[(1, j)];
        }
    }
    // The smallest eigenvector of A^T A (4 x 4).
    let ata: Matrix4<f64> = (a.transpose() * &a).fixed_view::<4, 4>(0, 0).into_owned();
    let eig = ata.symmetric_eigen();
    let (k, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))?;
    let v = eig.eigenvectors.column(k);
    (v[3].abs() > 1e-12).then(|| Vector3::new(v[0] / v[3], v[1] / v[3], v[2] / v[3]))
}

/// The tool tip's pixel position found by background difference: the pixels of the
/// robot-free picture that differ from the background, their largest connected part (the
/// tool; stray residue of the removal is smaller), its two ends along its principal axis,
/// and of these the one farther from the robot's mask (the other is held at the flange).
/// Each end is the mean of the tool's pixels within 2 px of its extreme projection. `None`
/// when nothing differs.
pub fn detect_tip(
    robot_free: &RgbImage,
    background: &RgbImage,
    robot_mask: &[bool],
    threshold: u8,
) -> Option<[f64; 2]> {
    let (w, h) = (robot_free.width() as usize, robot_free.height() as usize);
    let differs: Vec<bool> = robot_free
        .pixels()
        .zip(background.pixels())
        .map(|(a, b)| (0..3).any(|c| a.0[c].abs_diff(b.0[c]) > threshold))
        .collect();
    let tool = largest_component(&differs, w, h);
    if tool.len() < 5 {
        return None;
    }
    let pts: Vec<[f64; 2]> = tool
        .iter()
        .map(|&i| [(i % w) as f64 + 0.5, (i / w) as f64 + 0.5])
        .collect();
    let n = pts.len() as f64;
    let mean = [
        pts.iter().map(|p| p[0]).sum::<f64>() / n,
        pts.iter().map(|p| p[1]).sum::<f64>() / n,
    ];
    // The principal axis of the pixels' scatter.
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for p in &pts {
        let (dx, dy) = (p[0] - mean[0], p[1] - mean[1]);
        sxx += dx * dx;
        sxy += dx * dy;
        syy += dy * dy;
    }
    let angle = 0.5 * (2.0 * sxy).atan2(sxx - syy);
    let axis = [angle.cos(), angle.sin()];
    let along = |p: &[f64; 2]| (p[0] - mean[0]) * axis[0] + (p[1] - mean[1]) * axis[1];
    let (lo, hi) = pts.iter().fold((f64::MAX, f64::MIN), |(lo, hi), p| {
        let t = along(p);
        (lo.min(t), hi.max(t))
    });
    let end = |extreme: f64| {
        let near: Vec<&[f64; 2]> = pts
            .iter()
            .filter(|p| (along(p) - extreme).abs() <= 2.0)
            .collect();
        let k = near.len() as f64;
        [
            near.iter().map(|p| p[0]).sum::<f64>() / k,
            near.iter().map(|p| p[1]).sum::<f64>() / k,
        ]
    };
    let (a, b) = (end(lo), end(hi));
    // Distance from a point to the robot's mask (its nearest pixel); far when there is none.
    let to_robot = |p: &[f64; 2]| {
        robot_mask
            .iter()
            .enumerate()
            .filter(|(_, m)| **m)
            .map(|(i, _)| {
                let (x, y) = ((i % w) as f64 + 0.5, (i / w) as f64 + 0.5);
                (x - p[0]).powi(2) + (y - p[1]).powi(2)
            })
            .fold(f64::INFINITY, f64::min)
    };
    Some(if to_robot(&a) >= to_robot(&b) { a } else { b })
}

/// The pixel indices of the largest 8-connected set of `mask` pixels.
fn largest_component(mask: &[bool], w: usize, h: usize) -> Vec<usize> {
    let mut seen = vec![false; mask.len()];
    let mut best: Vec<usize> = Vec::new();
    let mut stack = Vec::new();
    for start in 0..mask.len() {
        if !mask[start] || seen[start] {
            continue;
        }
        let mut part = Vec::new();
        seen[start] = true;
        stack.push(start);
        while let Some(i) = stack.pop() {
            part.push(i);
            let (x, y) = ((i % w) as i64, (i / w) as i64);
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let (nx, ny) = (x + dx, y + dy);
                    if nx < 0 || ny < 0 || nx >= w as i64 || ny >= h as i64 {
                        continue;
                    }
                    let j = ny as usize * w + nx as usize;
                    if mask[j] && !seen[j] {
                        seen[j] = true;
                        stack.push(j);
                    }
                }
            }
        }
        if part.len() > best.len() {
            best = part;
        }
    }
    best
}
