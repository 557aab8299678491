//! Edge-preserving bilateral prefilter (the seed paper smooths both views before SGM).

use crate::error::{invalid, Result};
use imaging::GrayImage;
use rayon::prelude::*;

/// Bilateral filter settings.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BilateralParams {
    /// Window radius in pixels (window is `2r+1` square).
    pub radius_px: usize,
    /// Spatial Gaussian sigma in pixels.
    pub sigma_space_px: f32,
    /// Range Gaussian sigma in grey levels.
    pub sigma_range: f32,
}

impl Default for BilateralParams {
    fn default() -> Self {
        Self {
            radius_px: 2,
            sigma_space_px: 2.0,
            sigma_range: 20.0,
        }
    }
}

impl BilateralParams {
    pub(crate) fn validate(&self) -> Result<()> {
        if self.radius_px == 0 || self.radius_px > 16 {
            return Err(invalid("radius_px", "must be in 1..=16"));
        }
        if !(self.sigma_space_px.is_finite() && self.sigma_space_px > 0.0) {
            return Err(invalid("sigma_space_px", "must be a positive number"));
        }
        if !(self.sigma_range.is_finite() && self.sigma_range > 0.0) {
            return Err(invalid("sigma_range", "must be a positive number"));
        }
        Ok(())
    }
}

/// Bilateral-filters `img`; borders use only the in-image part of the window.
pub fn bilateral_filter(img: &GrayImage, params: &BilateralParams) -> Result<GrayImage> {
    params.validate()?;
    let (w, h) = img.size();
    let r = params.radius_px as isize;
    let range_lut: Vec<f32> = (0..256)
        .map(|d| (-((d * d) as f32) / (2.0 * params.sigma_range * params.sigma_range)).exp())
        .collect();
    let side = 2 * params.radius_px + 1;
    let space: Vec<f32> = (0..side * side)
        .map(|i| {
            let dx = (i % side) as f32 - r as f32;
            let dy = (i / side) as f32 - r as f32;
            (-(dx * dx + dy * dy) / (2.0 * params.sigma_space_px * params.sigma_space_px)).exp()
        })
        .collect();
    let src = img.data();
    let mut out = vec![0u8; w * h];
    out.par_chunks_mut(w.max(1)).enumerate().for_each(|(y, row)| {
        for (x, o) in row.iter_mut().enumerate() {
            let c = src[y * w + x];
            let (mut num, mut den) = (0f32, 0f32);
            for dy in -r..=r {
                let yy = y as isize + dy;
                if yy < 0 || yy >= h as isize {
                    continue;
                }
                for dx in -r..=r {
                    let xx = x as isize + dx;
                    if xx < 0 || xx >= w as isize {
                        continue;
                    }
                    let v = src[yy as usize * w + xx as usize];
                    let wgt = space[((dy + r) as usize) * side + (dx + r) as usize] * range_lut[v.abs_diff(c) as usize];
                    num += wgt * v as f32;
                    den += wgt;
                }
            }
            *o = (num / den).round().clamp(0.0, 255.0) as u8;
        }
    });
    Ok(GrayImage::new(w, h, out)?)
}
