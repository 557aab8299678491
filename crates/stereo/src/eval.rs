//! Accuracy against ground truth, in the Middlebury "bad pixel" sense.

use crate::disparity::Disparity;
use crate::error::{Result, StereoError};
use crate::image::load_gray;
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
    let full = load_gray(path)?;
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
