//! Disparity to 3D points in the left rectified camera frame C, and the seed paper's window
//! sampling (average of the valid points around a pixel, outlying depths rejected).

use crate::disparity::Disparity;
use crate::error::{invalid, Result};

/// Geometry of a rectified stereo pair (both views share `fx`, `fy`, rows).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RectifiedStereo {
    pub fx_px: f64,
    pub fy_px: f64,
    pub cx_px: f64,
    pub cy_px: f64,
    /// Distance between the two optical centres, metres by convention; points come out in
    /// whatever length unit it is given in.
    pub baseline_m: f64,
    /// `cx_right - cx_left` in pixels (Middlebury `doffs`), added to the disparity before
    /// triangulating; 0 when both views share the principal point.
    pub doffs_px: f64,
}

impl RectifiedStereo {
    fn validate(&self) -> Result<()> {
        let pos = |v: f64| v > 0.0 && v.is_finite();
        if !pos(self.fx_px) {
            return Err(invalid("fx_px", "must be a positive number"));
        }
        if !pos(self.fy_px) {
            return Err(invalid("fy_px", "must be a positive number"));
        }
        if !pos(self.baseline_m) {
            return Err(invalid("baseline_m", "must be a positive number"));
        }
        if !self.cx_px.is_finite() || !self.cy_px.is_finite() || !self.doffs_px.is_finite() {
            return Err(invalid("cx_px/cy_px/doffs_px", "must be finite"));
        }
        Ok(())
    }

    /// Point in frame C (metres) seen at pixel `(u, v)` with disparity `disparity_px`, or
    /// `None` where the disparity is invalid or puts the point at or behind infinity.
    pub fn point(&self, u: f64, v: f64, disparity_px: f64) -> Option<[f64; 3]> {
        let d = disparity_px + self.doffs_px;
        if !d.is_finite() || d <= 0.0 {
            return None;
        }
        let z = self.fx_px * self.baseline_m / d;
        Some([(u - self.cx_px) * z / self.fx_px, (v - self.cy_px) * z / self.fy_px, z])
    }

    /// The ray through pixel `(u, v)` in frame C, scaled to depth 1 (`[x/z, y/z, 1]`).
    pub fn ray(&self, u: f64, v: f64) -> [f64; 3] {
        [(u - self.cx_px) / self.fx_px, (v - self.cy_px) / self.fy_px, 1.0]
    }

    /// The left view's pixel `[u, v]` of a point `p_c` in frame C (in front of the camera): the
    /// projection [`RectifiedStereo::ray`] inverts.
    pub fn pixel(&self, p_c: [f64; 3]) -> [f64; 2] {
        [
            self.fx_px * p_c[0] / p_c[2] + self.cx_px,
            self.fy_px * p_c[1] / p_c[2] + self.cy_px,
        ]
    }

    /// The disparity (pixels) of a point at depth `z_m` in frame C: the inverse of
    /// [`RectifiedStereo::point`]'s depth.
    pub fn disparity_px(&self, z_m: f64) -> f64 {
        self.fx_px * self.baseline_m / z_m - self.doffs_px
    }
}

/// A 3D point per pixel of the left view (frame C, metres); `None` where unknown.
#[derive(Debug, Clone, PartialEq)]
pub struct PointImage {
    width: usize,
    height: usize,
    points: Vec<Option<[f32; 3]>>,
}

impl PointImage {
    pub fn width(&self) -> usize {
        self.width
    }

    pub fn height(&self) -> usize {
        self.height
    }

    pub fn get(&self, u: usize, v: usize) -> Option<[f32; 3]> {
        self.points[v * self.width + u]
    }

    /// All points row by row, `None` where unknown.
    pub fn points(&self) -> &[Option<[f32; 3]>] {
        &self.points
    }
}

/// Triangulates every valid pixel of `disp`.
pub fn reconstruct(disp: &Disparity, cam: &RectifiedStereo) -> Result<PointImage> {
    cam.validate()?;
    let (w, h) = disp.size();
    let points = disp
        .data()
        .iter()
        .enumerate()
        .map(|(i, &d)| {
            cam.point((i % w) as f64, (i / w) as f64, d as f64)
                .map(|p| [p[0] as f32, p[1] as f32, p[2] as f32])
        })
        .collect();
    Ok(PointImage {
        width: w,
        height: h,
        points,
    })
}

/// Window sampling settings.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WindowSampling {
    /// Window side in pixels (the paper uses 10). For even sizes the window spans
    /// `u - size/2 ..= u + size/2 - 1`.
    pub size_px: usize,
    /// Depths farther than this many robust standard deviations (1.4826 x MAD) from the
    /// window's median depth are dropped.
    pub mad_threshold: f64,
    /// Floor on the robust deviation in metres, so a window of near-identical depths does not
    /// reject points over floating-point noise.
    pub min_deviation_m: f64,
    /// Fewer kept points than this gives no sample.
    pub min_points: usize,
}

impl Default for WindowSampling {
    fn default() -> Self {
        Self {
            size_px: 10,
            mad_threshold: 3.0,
            min_deviation_m: 1e-4,
            min_points: 5,
        }
    }
}

/// Result of sampling a window.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WindowSample {
    /// Mean of the kept points, frame C, metres.
    pub point: [f64; 3],
    /// Points averaged.
    pub used: usize,
    /// Valid points dropped as depth outliers.
    pub rejected: usize,
}

/// The 3D point at pixel `(u, v)` as the mean of the valid points in a window around it,
/// dropping unknown pixels and depth outliers (median/MAD). `None` if too few points remain
/// or the pixel is outside the image.
pub fn sample_window(points: &PointImage, u: usize, v: usize, cfg: &WindowSampling) -> Option<WindowSample> {
    if u >= points.width || v >= points.height || cfg.size_px == 0 {
        return None;
    }
    let half = cfg.size_px / 2;
    let (x0, y0) = (u.saturating_sub(half), v.saturating_sub(half));
    let x1 = (u + cfg.size_px - half).min(points.width);
    let y1 = (v + cfg.size_px - half).min(points.height);
    let mut pts: Vec<[f64; 3]> = Vec::with_capacity(cfg.size_px * cfg.size_px);
    for y in y0..y1 {
        for x in x0..x1 {
            if let Some(p) = points.get(x, y) {
                if p.iter().all(|c| c.is_finite()) {
                    pts.push([p[0] as f64, p[1] as f64, p[2] as f64]);
                }
            }
        }
    }
    if pts.is_empty() {
        return None;
    }
    let mut z: Vec<f64> = pts.iter().map(|p| p[2]).collect();
    let z_med = geometry::median(&mut z);
    let mut dev: Vec<f64> = pts.iter().map(|p| (p[2] - z_med).abs()).collect();
    let sigma = (1.4826 * geometry::median(&mut dev)).max(cfg.min_deviation_m);
    let limit = cfg.mad_threshold * sigma;
    let mut sum = [0f64; 3];
    let mut used = 0;
    for p in &pts {
        if (p[2] - z_med).abs() <= limit {
            for i in 0..3 {
                sum[i] += p[i];
            }
            used += 1;
        }
    }
    if used < cfg.min_points.max(1) {
        return None;
    }
    Some(WindowSample {
        point: sum.map(|s| s / used as f64),
        used,
        rejected: pts.len() - used,
    })
}
