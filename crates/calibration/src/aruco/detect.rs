//! Marker detection: adaptive threshold, quadrilateral candidates, bit decoding with error
//! correction and sub-pixel corners.

use rayon::prelude::*;
use serde::Serialize;

use super::camera::MarkerCamera;
use super::dictionary::Dictionary;
use super::imgproc::{
    adaptive_threshold_inv, apply_h, approx_polygon, homography4, integral, otsu, outer_contours, Gray,
};
use super::MarkerError;

/// Detector settings (names and defaults follow OpenCV's `DetectorParameters`).
#[derive(Clone, Debug, PartialEq)]
pub struct DetectorParams {
    /// Smallest adaptive-threshold window, pixels (odd; even values are rounded up).
    pub threshold_window_min: usize,
    /// Largest adaptive-threshold window, pixels.
    pub threshold_window_max: usize,
    /// Step between window sizes, pixels.
    pub threshold_window_step: usize,
    /// A pixel is dark when it is this many grey levels below its window's mean.
    pub threshold_constant: f64,
    /// Smallest candidate perimeter as a fraction of the image's larger side.
    pub min_perimeter_rate: f64,
    /// Largest candidate perimeter as a fraction of the image's larger side.
    pub max_perimeter_rate: f64,
    /// Polygon approximation tolerance as a fraction of the contour's perimeter.
    pub polygon_accuracy_rate: f64,
    /// Smallest side of a candidate as a fraction of its perimeter.
    pub min_corner_distance_rate: f64,
    /// Smallest distance of a candidate corner to the image border, pixels.
    pub min_distance_to_border_px: f64,
    /// Fraction of each cell's side left out on every edge when reading its bit.
    pub cell_margin_rate: f64,
    /// Candidates whose cell samples vary less than this (grey levels) are rejected.
    pub min_otsu_std_dev: f64,
    /// Largest fraction of white border cells tolerated.
    pub max_erroneous_border_bits_rate: f64,
    /// Fraction of the dictionary's correction capacity used (1 = all of it).
    pub error_correction_rate: f64,
    /// Refine corners to sub-pixel precision by fitting lines to the marker's edges.
    pub refine_corners: bool,
}

impl Default for DetectorParams {
    fn default() -> Self {
        DetectorParams {
            threshold_window_min: 3,
            threshold_window_max: 23,
            threshold_window_step: 10,
            threshold_constant: 7.0,
            min_perimeter_rate: 0.03,
            max_perimeter_rate: 4.0,
            polygon_accuracy_rate: 0.03,
            min_corner_distance_rate: 0.05,
            min_distance_to_border_px: 3.0,
            cell_margin_rate: 0.13,
            min_otsu_std_dev: 5.0,
            max_erroneous_border_bits_rate: 0.35,
            error_correction_rate: 1.0,
            refine_corners: true,
        }
    }
}

impl DetectorParams {
    /// Checks every setting, naming the first one out of range.
    pub fn validate(&self) -> Result<(), MarkerError> {
        fn p(name: &str, v: impl std::fmt::Display, m: &str) -> MarkerError {
            MarkerError::param(name, v, m)
        }
        if self.threshold_window_min < 3 {
            return Err(p(
                "threshold_window_min",
                self.threshold_window_min,
                "must be at least 3",
            ));
        }
        if self.threshold_window_max < self.threshold_window_min {
            return Err(p(
                "threshold_window_max",
                self.threshold_window_max,
                "must be at least threshold_window_min",
            ));
        }
        if self.threshold_window_step == 0 {
            return Err(p("threshold_window_step", 0, "must be positive"));
        }
        if (self.threshold_window_max - self.threshold_window_min) / self.threshold_window_step >= 32 {
            return Err(p(
                "threshold_window_step",
                self.threshold_window_step,
                "gives more than 32 threshold windows between threshold_window_min and threshold_window_max",
            ));
        }
        let rates = [
            ("threshold_constant", self.threshold_constant, 0.0, 255.0),
            ("min_perimeter_rate", self.min_perimeter_rate, 0.0, 4.0),
            ("max_perimeter_rate", self.max_perimeter_rate, 0.0, 16.0),
            ("polygon_accuracy_rate", self.polygon_accuracy_rate, 0.0, 0.5),
            ("min_corner_distance_rate", self.min_corner_distance_rate, 0.0, 0.25),
            ("min_distance_to_border_px", self.min_distance_to_border_px, 0.0, 1e6),
            ("cell_margin_rate", self.cell_margin_rate, 0.0, 0.49),
            ("min_otsu_std_dev", self.min_otsu_std_dev, 0.0, 255.0),
            (
                "max_erroneous_border_bits_rate",
                self.max_erroneous_border_bits_rate,
                0.0,
                1.0,
            ),
            ("error_correction_rate", self.error_correction_rate, 0.0, 1.0),
        ];
        for (name, v, lo, hi) in rates {
            if !v.is_finite() || v < lo || v > hi {
                return Err(p(name, v, &format!("must be a number in [{lo}, {hi}]")));
            }
        }
        if self.max_perimeter_rate <= self.min_perimeter_rate {
            return Err(p(
                "max_perimeter_rate",
                self.max_perimeter_rate,
                "must exceed min_perimeter_rate",
            ));
        }
        Ok(())
    }
}

/// One detected marker.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MarkerDetection {
    /// Index of the marker in its dictionary.
    pub id: usize,
    /// Image corners in pixels (pixel centres at integer coordinates), clockwise on screen from
    /// the marker's top-left corner as its bit pattern defines it (OpenCV's order).
    pub corners: [[f64; 2]; 4],
    /// Number of bits that differed from the dictionary code (corrected errors).
    pub hamming: u32,
}

impl MarkerDetection {
    /// Centre of the marker (intersection of its diagonals, projectively exact).
    pub fn center(&self) -> [f64; 2] {
        let c = &self.corners;
        let (p, r) = (c[0], c[2]);
        let (q, s) = (c[1], c[3]);
        let d1 = [r[0] - p[0], r[1] - p[1]];
        let d2 = [s[0] - q[0], s[1] - q[1]];
        let den = d1[0] * d2[1] - d1[1] * d2[0];
        if den.abs() < 1e-12 {
            return [(p[0] + q[0] + r[0] + s[0]) / 4.0, (p[1] + q[1] + r[1] + s[1]) / 4.0];
        }
        let t = ((q[0] - p[0]) * d2[1] - (q[1] - p[1]) * d2[0]) / den;
        [p[0] + t * d1[0], p[1] + t * d1[1]]
    }

    /// Perimeter in pixels.
    pub fn perimeter(&self) -> f64 {
        perimeter(&self.corners)
    }
}

fn perimeter(c: &[[f64; 2]; 4]) -> f64 {
    (0..4)
        .map(|i| ((c[i][0] - c[(i + 1) % 4][0]).powi(2) + (c[i][1] - c[(i + 1) % 4][1]).powi(2)).sqrt())
        .sum()
}

/// A quadrilateral candidate, corners clockwise on screen.
#[derive(Clone, Debug)]
struct Candidate {
    corners: [[f64; 2]; 4],
}

/// Detects the markers of `dictionary` in a grey image.
pub fn detect_markers(
    image: &imaging::GrayImage,
    dictionary: &Dictionary,
    params: &DetectorParams,
) -> Result<Vec<MarkerDetection>, MarkerError> {
    detect_markers_with_camera(image, dictionary, params, None)
}

/// Detects the markers of `dictionary` in a grey image; with a camera, the sub-pixel corner
/// refinement accounts for its lens distortion (the marker's edges are straight only after
/// undistortion), which matters for markers far from the image centre.
pub fn detect_markers_with_camera(
    image: &imaging::GrayImage,
    dictionary: &Dictionary,
    params: &DetectorParams,
    camera: Option<&MarkerCamera>,
) -> Result<Vec<MarkerDetection>, MarkerError> {
    params.validate()?;
    if let Some(cam) = camera {
        cam.validate()?;
    }
    let (w, h) = image.size();
    if w < 8 || h < 8 {
        return Err(MarkerError::BadImage {
            what: "input".into(),
            message: format!("{w}x{h} pixels is too small (at least 8x8)"),
        });
    }
    let gray = Gray::from_luma(image);
    let ii = integral(&gray);
    let max_side = w.max(h) as f64;
    let min_perim = params.min_perimeter_rate * max_side;
    let max_perim = params.max_perimeter_rate * max_side;
    let mut windows = Vec::new();
    let mut ws = params.threshold_window_min;
    while ws <= params.threshold_window_max {
        windows.push(ws | 1);
        ws += params.threshold_window_step;
    }
    let candidates: Vec<Candidate> = windows
        .par_iter()
        .flat_map_iter(|&ws| {
            let fg = adaptive_threshold_inv(&gray, &ii, ws, params.threshold_constant);
            let contours = outer_contours(&fg, w, h, (min_perim / 2.0).max(4.0) as usize, max_perim as usize);
            contours
                .into_iter()
                .filter_map(|c| quad_from_contour(&c, params, min_perim, w, h))
                .collect::<Vec<_>>()
        })
        .collect();
    let smooth = gray.gaussian(0.8);
    let max_hamming = (dictionary.max_correction_bits as f64 * params.error_correction_rate + 1e-9).floor() as u32;
    let mut found: Vec<(MarkerDetection, f64)> = candidates
        .par_iter()
        .filter_map(|cand| {
            let read = read_bits(&gray, &cand.corners, dictionary.marker_size, params)?;
            let (id, rot, dist) = dictionary.identify(read);
            if dist > max_hamming {
                return None;
            }
            let c = &cand.corners;
            let mut corners = [c[rot % 4], c[(rot + 1) % 4], c[(rot + 2) % 4], c[(rot + 3) % 4]];
            let perim = perimeter(&corners);
            if params.refine_corners {
                if let Some(r) = refine_corners(&smooth, &corners, camera) {
                    corners = r;
                }
            }
            Some((
                MarkerDetection {
                    id,
                    corners,
                    hamming: dist,
                },
                perim,
            ))
        })
        .collect();
    // Remove duplicates (the same marker found at several thresholds): keep the fewest bit
    // errors, then the largest perimeter.
    found.sort_by(|a, b| a.0.hamming.cmp(&b.0.hamming).then(b.1.total_cmp(&a.1)));
    let mut out: Vec<MarkerDetection> = Vec::new();
    for (det, _) in found {
        let c = det.center();
        let side = det.perimeter() / 4.0;
        let dup = out.iter().any(|o| {
            let oc = o.center();
            ((oc[0] - c[0]).powi(2) + (oc[1] - c[1]).powi(2)).sqrt() < 0.5 * side.max(o.perimeter() / 4.0)
        });
        if !dup {
            out.push(det);
        }
    }
    out.sort_by_key(|d| d.id);
    Ok(out)
}

fn quad_from_contour(
    contour: &[(i32, i32)],
    params: &DetectorParams,
    min_perim: f64,
    w: usize,
    h: usize,
) -> Option<Candidate> {
    let len = contour.len() as f64;
    if len < min_perim {
        return None;
    }
    let poly = approx_polygon(contour, params.polygon_accuracy_rate * len);
    if poly.len() != 4 {
        return None;
    }
    let mut c = [[0.0; 2]; 4];
    for (i, p) in poly.iter().enumerate() {
        c[i] = [p.0, p.1];
    }
    // Convexity and orientation.
    let cross = |i: usize| {
        let a = c[i];
        let b = c[(i + 1) % 4];
        let d = c[(i + 2) % 4];
        (b[0] - a[0]) * (d[1] - b[1]) - (b[1] - a[1]) * (d[0] - b[0])
    };
    let signs: Vec<f64> = (0..4).map(cross).collect();
    if !(signs.iter().all(|&s| s > 0.0) || signs.iter().all(|&s| s < 0.0)) {
        return None;
    }
    if signs[0] < 0.0 {
        c.swap(1, 3);
    }
    let perim = perimeter(&c);
    let min_side = params.min_corner_distance_rate * perim;
    for i in 0..4 {
        let j = (i + 1) % 4;
        if ((c[i][0] - c[j][0]).powi(2) + (c[i][1] - c[j][1]).powi(2)).sqrt() < min_side {
            return None;
        }
    }
    let b = params.min_distance_to_border_px;
    if c.iter()
        .any(|p| p[0] < b || p[1] < b || p[0] > w as f64 - 1.0 - b || p[1] > h as f64 - 1.0 - b)
    {
        return None;
    }
    Some(Candidate { corners: c })
}

/// Reads the cells of a candidate (border included), returning the data bits as a code
/// (bit `r * n + c`, 1 = white), or None when the border is not black or the cells do not vary.
fn read_bits(gray: &Gray, corners: &[[f64; 2]; 4], n: usize, params: &DetectorParams) -> Option<u64> {
    let cells = n + 2;
    let m = cells as f64;
    // The contour runs through the outermost dark pixels, half a pixel inside the true edge;
    // the error is small compared with the cell margin.
    let h = homography4(&[[0.0, 0.0], [m, 0.0], [m, m], [0.0, m]], corners)?;
    const S: usize = 4;
    let margin = params.cell_margin_rate;
    let mut samples = vec![0f64; cells * cells * S * S];
    for r in 0..cells {
        for c in 0..cells {
            for j in 0..S {
                for i in 0..S {
                    let u = c as f64 + margin + (i as f64 + 0.5) * (1.0 - 2.0 * margin) / S as f64;
                    let v = r as f64 + margin + (j as f64 + 0.5) * (1.0 - 2.0 * margin) / S as f64;
                    let (x, y) = apply_h(&h, u, v);
                    samples[((r * cells + c) * S + j) * S + i] = gray.sample(x, y);
                }
            }
        }
    }
    let mean = samples.iter().sum::<f64>() / samples.len() as f64;
    let var = samples.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / samples.len() as f64;
    if var.sqrt() < params.min_otsu_std_dev {
        return None;
    }
    let t = otsu(&samples);
    let white = |r: usize, c: usize| {
        let base = (r * cells + c) * S * S;
        samples[base..base + S * S].iter().filter(|&&v| v > t).count() * 2 > S * S
    };
    let mut border_white = 0usize;
    for r in 0..cells {
        for c in 0..cells {
            if (r == 0 || c == 0 || r == cells - 1 || c == cells - 1) && white(r, c) {
                border_white += 1;
            }
        }
    }
    let border_cells = 4 * (cells - 1);
    if border_white as f64 > params.max_erroneous_border_bits_rate * border_cells as f64 {
        return None;
    }
    let mut code = 0u64;
    for r in 0..n {
        for c in 0..n {
            if white(r + 1, c + 1) {
                code |= 1 << (r * n + c);
            }
        }
    }
    Some(code)
}

/// A line through `point` along unit `dir`.
#[derive(Clone, Copy)]
struct Line {
    point: [f64; 2],
    dir: [f64; 2],
}

fn intersect(a: &Line, b: &Line) -> Option<[f64; 2]> {
    let den = a.dir[0] * b.dir[1] - a.dir[1] * b.dir[0];
    if den.abs() < 1e-9 {
        return None;
    }
    let dx = b.point[0] - a.point[0];
    let dy = b.point[1] - a.point[1];
    let t = (dx * b.dir[1] - dy * b.dir[0]) / den;
    Some([a.point[0] + t * a.dir[0], a.point[1] + t * a.dir[1]])
}

/// Fits a line to the dark-to-bright edge near the side from `a` to `b` (interior on the right
/// on screen, i.e. the quad is clockwise), searching `radius` pixels either side.
fn fit_edge(
    img: &Gray,
    a: [f64; 2],
    b: [f64; 2],
    radius: f64,
    to_ideal: &dyn Fn([f64; 2]) -> [f64; 2],
) -> Option<Line> {
    let d = [b[0] - a[0], b[1] - a[1]];
    let len = (d[0] * d[0] + d[1] * d[1]).sqrt();
    if len < 4.0 {
        return None;
    }
    let u = [d[0] / len, d[1] / len];
    let nrm = [u[1], -u[0]]; // outward
    let radius = radius.min(len / 6.0).max(1.0);
    let step = 0.5;
    let ns = (2.0 * radius / step).round() as usize + 1;
    let keep_off = radius + 1.5;
    let t0 = keep_off / len;
    if t0 >= 0.45 {
        return None;
    }
    let count = ((len - 2.0 * keep_off).max(4.0)) as usize;
    let mut pts: Vec<([f64; 2], f64)> = Vec::with_capacity(count);
    let mut prof = vec![0f64; ns];
    for k in 0..count {
        let t = t0 + (1.0 - 2.0 * t0) * (k as f64 + 0.5) / count as f64;
        let p = [a[0] + t * d[0], a[1] + t * d[1]];
        for (j, v) in prof.iter_mut().enumerate() {
            let s = -radius + j as f64 * step;
            *v = img.sample(p[0] + s * nrm[0], p[1] + s * nrm[1]);
        }
        let mut best = (0.0, 0usize);
        let g = |j: usize| (prof[j + 1] - prof[j - 1]) / (2.0 * step);
        for j in 1..ns - 1 {
            let gj = g(j);
            if gj > best.0 {
                best = (gj, j);
            }
        }
        let j = best.1;
        if j < 2 || j + 2 >= ns || best.0 < 2.0 {
            continue;
        }
        let (gm, g0, gp) = (g(j - 1), g(j), g(j + 1));
        let den = gm - 2.0 * g0 + gp;
        let delta = if den.abs() > 1e-12 {
            (0.5 * (gm - gp) / den).clamp(-0.5, 0.5)
        } else {
            0.0
        };
        let s = -radius + (j as f64 + delta) * step;
        pts.push(([p[0] + s * nrm[0], p[1] + s * nrm[1]], g0));
    }
    if pts.len() < 3 {
        return None;
    }
    for p in pts.iter_mut() {
        p.0 = to_ideal(p.0);
    }
    let mut line = fit_line(&pts)?;
    // One robust pass: drop points far from the first fit.
    let res: Vec<f64> = pts.iter().map(|(p, _)| dist_to_line(&line, p)).collect();
    let mut sorted = res.clone();
    sorted.sort_by(f64::total_cmp);
    let med = sorted[sorted.len() / 2];
    let cut = (3.0 * med).max(0.25);
    let inliers: Vec<([f64; 2], f64)> = pts
        .iter()
        .zip(&res)
        .filter(|(_, r)| **r <= cut)
        .map(|(p, _)| *p)
        .collect();
    if inliers.len() >= 3 {
        line = fit_line(&inliers)?;
    }
    Some(line)
}

fn dist_to_line(l: &Line, p: &[f64; 2]) -> f64 {
    ((p[0] - l.point[0]) * l.dir[1] - (p[1] - l.point[1]) * l.dir[0]).abs()
}

/// Weighted total-least-squares line.
fn fit_line(pts: &[([f64; 2], f64)]) -> Option<Line> {
    let wsum: f64 = pts.iter().map(|(_, w)| w).sum();
    if wsum <= 0.0 {
        return None;
    }
    let cx = pts.iter().map(|(p, w)| p[0] * w).sum::<f64>() / wsum;
    let cy = pts.iter().map(|(p, w)| p[1] * w).sum::<f64>() / wsum;
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for (p, w) in pts {
        let (dx, dy) = (p[0] - cx, p[1] - cy);
        sxx += w * dx * dx;
        sxy += w * dx * dy;
        syy += w * dy * dy;
    }
    let theta = 0.5 * (2.0 * sxy).atan2(sxx - syy);
    Some(Line {
        point: [cx, cy],
        dir: [theta.cos(), theta.sin()],
    })
}

/// Refines the corners of a clockwise quad by intersecting lines fitted to its four edges. With
/// a camera the lines are fitted in undistorted ("ideal") pixel coordinates, where the edges of
/// the marker are straight, and the corners mapped back through the distortion.
fn refine_corners(img: &Gray, corners: &[[f64; 2]; 4], camera: Option<&MarkerCamera>) -> Option<[[f64; 2]; 4]> {
    let to_ideal = |p: [f64; 2]| match camera {
        Some(cam) => {
            let n = cam.undistort(p);
            [n[0] * cam.fx + cam.cx, n[1] * cam.fy + cam.cy]
        }
        None => p,
    };
    let to_pixel = |p: [f64; 2]| match camera {
        Some(cam) => cam.project(&nalgebra::Vector3::new(
            (p[0] - cam.cx) / cam.fx,
            (p[1] - cam.cy) / cam.fy,
            1.0,
        )),
        None => p,
    };
    let mut c = *corners;
    for radius in [3.0, 1.5] {
        let mut lines = [Line {
            point: [0.0; 2],
            dir: [1.0, 0.0],
        }; 4];
        for i in 0..4 {
            lines[i] = fit_edge(img, c[i], c[(i + 1) % 4], radius, &to_ideal)?;
        }
        let mut next = c;
        for i in 0..4 {
            next[i] = to_pixel(intersect(&lines[(i + 3) % 4], &lines[i])?);
        }
        let side = perimeter(&c) / 4.0;
        for i in 0..4 {
            let moved = ((next[i][0] - c[i][0]).powi(2) + (next[i][1] - c[i][1]).powi(2)).sqrt();
            if !moved.is_finite() || moved > (0.2 * side).max(3.0) {
                return None;
            }
        }
        c = next;
    }
    Some(c)
}
