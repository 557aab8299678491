//! Accuracy against ground truth, in the Middlebury "bad pixel" sense.

use crate::disparity::Disparity;
use crate::error::{Result, StereoError};
use std::path::Path;

/// How a disparity map compares with ground truth, over pixels that have ground truth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Accuracy {
    /// Pixels with ground truth.
    pub gt_pixels: usize,
    /// Fraction of ground-truth pixels that are missing or off by more than the threshold.
    pub bad_fraction: f64,
    /// Fraction of ground-truth pixels with a valid estimate.
    pub density: f64,
    /// Among ground-truth pixels with a valid estimate, the fraction off by more than the
    /// threshold.
    pub bad_fraction_of_filled: f64,
}

/// Compares `disp` with `gt` (invalid ground truth pixels are ignored).
pub fn evaluate(disp: &Disparity, gt: &Disparity, threshold_px: f32) -> Result<Accuracy> {
    if disp.size() != gt.size() {
        return Err(StereoError::SizeMismatch {
            left: disp.size(),
            right: gt.size(),
        });
    }
    let (mut n, mut filled, mut bad_filled) = (0usize, 0usize, 0usize);
    for (&e, &g) in disp.data().iter().zip(gt.data()) {
        if !g.is_finite() {
            continue;
        }
        n += 1;
        if e.is_finite() {
            filled += 1;
            if (e - g).abs() > threshold_px {
                bad_filled += 1;
            }
        }
    }
    let frac = |a: usize, b: usize| if b == 0 { 0.0 } else { a as f64 / b as f64 };
    Ok(Accuracy {
        gt_pixels: n,
        bad_fraction: frac(n - filled + bad_filled, n),
        density: frac(filled, n),
        bad_fraction_of_filled: frac(bad_filled, filled),
    })
}

/// Loads an 8-bit Middlebury ground-truth PNG (value = disparity at full size, 0 = unknown)
/// resampled to `width x height` by nearest neighbour, with disparities scaled by the
/// horizontal size ratio.
pub fn load_middlebury_gt(path: impl AsRef<Path>, width: usize, height: usize) -> Result<Disparity> {
    let full = imaging::read_gray(path)?;
    let (fw, fh) = full.size();
    let sx = fw as f64 / width as f64;
    let sy = fh as f64 / height as f64;
    let scale = (width as f64 / fw as f64) as f32;
    let mut data = vec![f32::INFINITY; width * height];
    for y in 0..height {
        let yy = (((y as f64 + 0.5) * sy) as usize).min(fh - 1);
        for x in 0..width {
            let xx = (((x as f64 + 0.5) * sx) as usize).min(fw - 1);
            let v = full.get(xx, yy);
            if v != 0 {
                data[y * width + x] = v as f32 * scale;
            }
        }
    }
    Disparity::new(width, height, data)
}

/// Pixels of the left view that the right view cannot see, from the left ground truth: pixel
/// `x` of a row (disparity `d`) is occluded when some known pixel further right, `x2 > x` with
/// disparity `d2`, lands on or left of it in the right view (`x2 - d2 <= x - d`: the two
/// meet or swap order, so a nearer surface hides it; a surface merely squeezed, as a slanted
/// one whose disparity grows by half a pixel per pixel, stays visible), or when it falls outside the right image (`x - d < -0.5`, the
/// band along the left border). Pixels without ground truth are never occluded here.
pub fn occlusion_mask(gt: &Disparity) -> Vec<bool> {
    let (w, h) = gt.size();
    let mut mask = vec![false; w * h];
    for (row, out) in gt
        .data()
        .chunks_exact(w.max(1))
        .zip(mask.chunks_exact_mut(w.max(1)))
        .take(h)
    {
        let mut leftmost = f32::INFINITY;
        for x in (0..w).rev() {
            let d = row[x];
            if !d.is_finite() {
                continue;
            }
            let xr = x as f32 - d;
            out[x] = leftmost <= xr || xr < -0.5;
            leftmost = leftmost.min(xr);
        }
    }
    mask
}

/// [`evaluate`] restricted to the pixels where `include` is true (e.g. the non-occluded ones,
/// `!occlusion_mask(gt)`, Middlebury's "nonocc" figure).
pub fn evaluate_where(disp: &Disparity, gt: &Disparity, include: &[bool], threshold_px: f32) -> Result<Accuracy> {
    if include.len() != gt.data().len() {
        return Err(StereoError::SizeMismatch {
            left: gt.size(),
            right: (include.len(), 1),
        });
    }
    let masked: Vec<f32> = gt
        .data()
        .iter()
        .zip(include)
        .map(|(&g, &keep)| if keep { g } else { f32::INFINITY })
        .collect();
    let (w, h) = gt.size();
    evaluate(disp, &Disparity::new(w, h, masked)?, threshold_px)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_near_strip_hides_the_background_to_its_left() {
        // Background at disparity 2, a near strip (disparity 6) at x = 10..14: in the right view
        // the strip moves 4 px further left than the background and covers x = 6..10; pixels
        // 0 and 1 fall outside the right image.
        let w = 20;
        let row: Vec<f32> = (0..w).map(|x| if (10..14).contains(&x) { 6.0 } else { 2.0 }).collect();
        let gt = Disparity::new(w, 1, row).unwrap();
        let occ: Vec<usize> = occlusion_mask(&gt)
            .iter()
            .enumerate()
            .filter(|(_, o)| **o)
            .map(|(x, _)| x)
            .collect();
        assert_eq!(occ, vec![0, 1, 6, 7, 8, 9]);
        let all = vec![true; w];
        let acc = evaluate_where(&gt, &gt, &all, 1.0).unwrap();
        assert_eq!((acc.gt_pixels, acc.bad_fraction), (20, 0.0));
        let nonocc: Vec<bool> = occlusion_mask(&gt).iter().map(|o| !o).collect();
        assert_eq!(evaluate_where(&gt, &gt, &nonocc, 1.0).unwrap().gt_pixels, 14);
    }
}
