//! Bouguet stereo rectification (the algorithm of OpenCV's `stereoRectify`): rectifying
//! rotations R1, R2 that split the rotation between the cameras and align the baseline with
//! the image rows (or columns), new projection matrices P1, P2, the disparity-to-depth matrix
//! Q, valid regions, remap tables and bilinear remapping of [`imaging`] images, and the
//! rectified pinhole pair the matcher's 3D points need ([`Rectification::camera`]).
//!
//! Conventions: the cameras are [`CameraModel`]s related by `p_right = R p_left + T` (OpenCV's
//! R and T, so `g_rl`); T in metres gives the baseline and the points in metres. Pixels have
//! the origin at the centre of the top-left pixel.
//!
//! Checked against OpenCV 5.1 on its sample stereo set (see the `calibration` crate's camera
//! docs): the rectifying rotations agree to 1e-15, the rectified principal point to 0.1 px
//! and the remap tables exactly for the same R and P.
//!
//! ```
//! use geometry::CameraModel;
//! use nalgebra::{Matrix3, Vector3};
//! use stereo::{rectify_pair, RectifyOptions, Rectification, RgbImage};
//!
//! // Two distorted cameras 4.5 mm apart (T in metres), the right one turned by 0.3 degrees.
//! let mut left = CameraModel::pinhole(320, 240, 250.0, 251.0, 161.0, 118.0);
//! left.distortion = [-0.15, 0.04, 0.0005, -0.0003, 0.0];
//! let right = CameraModel { cx: 157.0, ..left.clone() };
//! let r = geometry::so3_exp(&Vector3::new(0.0, 0.3f64.to_radians(), 0.0));
//! let rect = Rectification::new(&left, &right, &r, &Vector3::new(-0.0045, 0.0, 0.0), &RectifyOptions::default())?;
//! // The rectified pinhole pair that `reconstruct` takes, baseline in metres.
//! let camera = rect.camera()?;
//! assert!((camera.baseline_m - 0.0045).abs() < 1e-12);
//! let img = RgbImage::filled(320, 240, 128);
//! let (l, _r) = rectify_pair(&rect, &img, &img)?;
//! assert_eq!(l.get(160, 120), [128, 128, 128]);
//! # Ok::<(), stereo::StereoError>(())
//! ```

use geometry::{so3_exp, so3_log, CameraModel};
use imaging::{Image, RgbImage};
use nalgebra::{Matrix3, Matrix3x4, Vector2, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{invalid, Result, StereoError};
use crate::reconstruct::RectifiedStereo;

/// Options of the rectification.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RectifyOptions {
    /// Give both rectified images the same principal point, so that points at infinity have
    /// zero disparity (OpenCV's `CALIB_ZERO_DISPARITY`, default true).
    pub zero_disparity: bool,
    /// Free scaling: `None` keeps the focal length OpenCV picks with `alpha = -1`; `0.0`
    /// zooms so that only valid pixels are visible, `1.0` so that all source pixels are.
    pub alpha: Option<f64>,
}

impl Default for RectifyOptions {
    fn default() -> Self {
        RectifyOptions {
            zero_disparity: true,
            alpha: None,
        }
    }
}

/// A pixel rectangle `x, y, width, height`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Roi {
    pub x: u32,
    pub y: u32,
    pub width: u32,
    pub height: u32,
}

/// The rectification of a stereo pair (matrices row-major, as OpenCV's R1, R2, P1, P2, Q).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StereoRectification {
    /// Rectified image size (the source size).
    pub width: u32,
    pub height: u32,
    pub r1: [[f64; 3]; 3],
    pub r2: [[f64; 3]; 3],
    pub p1: [[f64; 4]; 3],
    pub p2: [[f64; 4]; 3],
    pub q: [[f64; 4]; 4],
    /// True when the cameras sit side by side (epipolar lines are rows).
    pub horizontal: bool,
    /// Region of valid (source-covered) pixels in each rectified image.
    pub roi_left: Roi,
    pub roi_right: Roi,
}

impl StereoRectification {
    pub fn r1(&self) -> Matrix3<f64> {
        Matrix3::from_fn(|i, j| self.r1[i][j])
    }
    pub fn r2(&self) -> Matrix3<f64> {
        Matrix3::from_fn(|i, j| self.r2[i][j])
    }
    pub fn p1(&self) -> Matrix3x4<f64> {
        Matrix3x4::from_fn(|i, j| self.p1[i][j])
    }
    pub fn p2(&self) -> Matrix3x4<f64> {
        Matrix3x4::from_fn(|i, j| self.p2[i][j])
    }
    /// Rectified focal length (px).
    pub fn focal_px(&self) -> f64 {
        self.p1[0][0]
    }
    /// Baseline, positive (from P2's fourth column), in the unit of the T rectified (metres
    /// for a calibration in metres).
    pub fn baseline(&self) -> f64 {
        let k = if self.horizontal { 0 } else { 1 };
        (self.p2[k][3] / self.p2[k][k]).abs()
    }

    /// The rectified pinhole pair for triangulation: focal length and principal point from P1,
    /// baseline from P2 (in T's unit, metres when T is), `doffs` the principal points' offset.
    /// Only side-by-side pairs (epipolar lines are rows) are matched.
    pub fn camera(&self) -> Result<RectifiedStereo> {
        if !self.horizontal {
            return Err(invalid(
                "rectification.horizontal",
                "the cameras are stacked vertically; only side-by-side pairs are matched",
            ));
        }
        let (p1, p2) = (&self.p1, &self.p2);
        Ok(RectifiedStereo {
            fx_px: p1[0][0],
            fy_px: p1[1][1],
            cx_px: p1[0][2],
            cy_px: p1[1][2],
            baseline_m: self.baseline(),
            doffs_px: p2[0][2] - p1[0][2],
        })
    }
}

fn mat_rows(m: &Matrix3<f64>) -> [[f64; 3]; 3] {
    [
        [m[(0, 0)], m[(0, 1)], m[(0, 2)]],
        [m[(1, 0)], m[(1, 1)], m[(1, 2)]],
        [m[(2, 0)], m[(2, 1)], m[(2, 2)]],
    ]
}

fn p_rows(p: &Matrix3x4<f64>) -> [[f64; 4]; 3] {
    let mut out = [[0.0; 4]; 3];
    for (i, row) in out.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = p[(i, j)];
        }
    }
    out
}

/// OpenCV's `undistortPoints` with R and P: the pixels of a camera mapped to a rectified
/// (rotated by `r`, reprojected by the left 3x3 of `p`) view. A pixel beyond the distortion's
/// range maps to the fold its ray ends on (see [`CameraModel::undistort_normalized`]).
pub fn rectify_points(
    camera: &CameraModel,
    r: &Matrix3<f64>,
    p: &Matrix3x4<f64>,
    pixels: &[Vector2<f64>],
) -> Vec<Vector2<f64>> {
    let pr = p.fixed_view::<3, 3>(0, 0) * r;
    pixels
        .iter()
        .map(|px| {
            let xn = camera.undistort_pixel(*px);
            let q = pr * Vector3::new(xn.x, xn.y, 1.0);
            Vector2::new(q.x / q.z, q.y / q.z)
        })
        .collect()
}

/// Spacing (source px) of the border samples behind the valid regions. OpenCV's 9 per edge can
/// step over an edge's innermost point (it sits level with the principal point, not with a
/// sample), and then the region admits pixels without a source.
const BORDER_STEP_PX: f64 = 4.0;

/// Inner (only valid pixels) and outer (all source pixels) rectangles of the rectified image,
/// `(x0, y0, x1, y1)`, as OpenCV's, from samples along the source border. Border pixels
/// beyond the distortion's range have no ray; they stand for the fold their rays end on, the
/// edge of what the rectified image can show.
fn rectangles(camera: &CameraModel, r: &Matrix3<f64>, p: &Matrix3x4<f64>) -> ([f64; 4], [f64; 4]) {
    let (w, h) = ((camera.width - 1) as f64, (camera.height - 1) as f64);
    let edge = |len: f64, at: &dyn Fn(f64) -> Vector2<f64>| {
        let n = ((len / BORDER_STEP_PX).ceil() as usize).max(8);
        let pts: Vec<_> = (0..=n).map(|i| at(len * i as f64 / n as f64)).collect();
        rectify_points(camera, r, p, &pts)
    };
    let top = edge(w, &|t| Vector2::new(t, 0.0));
    let bottom = edge(w, &|t| Vector2::new(t, h));
    let left = edge(h, &|t| Vector2::new(0.0, t));
    let right = edge(h, &|t| Vector2::new(w, t));
    let inner = [
        left.iter().map(|q| q.x).fold(f64::MIN, f64::max),
        top.iter().map(|q| q.y).fold(f64::MIN, f64::max),
        right.iter().map(|q| q.x).fold(f64::MAX, f64::min),
        bottom.iter().map(|q| q.y).fold(f64::MAX, f64::min),
    ];
    let mut outer = [f64::MAX, f64::MAX, f64::MIN, f64::MIN];
    for q in top.iter().chain(&bottom).chain(&left).chain(&right) {
        outer[0] = outer[0].min(q.x);
        outer[1] = outer[1].min(q.y);
        outer[2] = outer[2].max(q.x);
        outer[3] = outer[3].max(q.y);
    }
    (inner, outer)
}

/// Where a camera's view is centred in a rectified frame (rotation `r`, focal `f`, principal
/// point at 0): OpenCV's mean of the four undistorted image corners where the distortion
/// inverts them all. Corners beyond its range have no ray, and their mean would say little
/// (OpenCV's five fixed-point steps return arbitrary points there; the corners are also where
/// the fit is least supported), so such a view is centred on the middle of the row and of the
/// column through its principal point: the four edge points level with it.
fn view_centre(camera: &CameraModel, r: &Matrix3<f64>, f: f64) -> Vector2<f64> {
    let (w, h) = ((camera.width - 1) as f64, (camera.height - 1) as f64);
    let corners = [
        Vector2::new(0.0, 0.0),
        Vector2::new(w, 0.0),
        Vector2::new(0.0, h),
        Vector2::new(w, h),
    ];
    let p0 = Matrix3x4::new(f, 0.0, 0.0, 0.0, 0.0, f, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0);
    if corners.iter().all(|c| camera.try_undistort_pixel(*c).is_some()) {
        let pts = rectify_points(camera, r, &p0, &corners);
        return pts.iter().fold(Vector2::zeros(), |a, p| a + p) / 4.0;
    }
    let (cx, cy) = (camera.cx.clamp(0.0, w), camera.cy.clamp(0.0, h));
    let edges = [
        Vector2::new(0.0, cy),
        Vector2::new(w, cy),
        Vector2::new(cx, 0.0),
        Vector2::new(cx, h),
    ];
    let q = rectify_points(camera, r, &p0, &edges);
    Vector2::new((q[0].x + q[1].x) / 2.0, (q[2].y + q[3].y) / 2.0)
}

/// The pixels inside an inner rectangle (kept a hair inside, so that rounding never admits a
/// pixel on its edge), clipped to the image.
fn roi_of(inner: [f64; 4], width: u32, height: u32) -> Roi {
    const MARGIN: f64 = 1e-6;
    let x0 = (inner[0] + MARGIN).ceil().clamp(0.0, width as f64);
    let y0 = (inner[1] + MARGIN).ceil().clamp(0.0, height as f64);
    let x1 = (inner[2] - MARGIN).floor().clamp(0.0, width as f64);
    let y1 = (inner[3] - MARGIN).floor().clamp(0.0, height as f64);
    Roi {
        x: x0 as u32,
        y: y0 as u32,
        width: (x1 - x0).max(0.0) as u32,
        height: (y1 - y0).max(0.0) as u32,
    }
}

/// Bouguet rectification of cameras related by `p_right = rotation * p_left + translation`.
pub fn stereo_rectify(
    left: &CameraModel,
    right: &CameraModel,
    rotation: &Matrix3<f64>,
    translation: &Vector3<f64>,
    options: &RectifyOptions,
) -> Result<StereoRectification> {
    left.validate("left")?;
    right.validate("right")?;
    if (left.width, left.height) != (right.width, right.height) {
        return Err(StereoError::SizeMismatch {
            left: (left.width as usize, left.height as usize),
            right: (right.width as usize, right.height as usize),
        });
    }
    if let Some(a) = options.alpha {
        if !(0.0..=1.0).contains(&a) {
            return Err(invalid("alpha", format!("{a} must lie in [0, 1]")));
        }
    }
    if !rotation.iter().all(|v| v.is_finite()) {
        return Err(invalid("rotation", format!("{rotation:?} must be finite")));
    }
    if !translation.iter().all(|v| v.is_finite()) || translation.norm() <= 0.0 {
        return Err(invalid(
            "translation",
            format!("{translation:?}: the cameras must have distinct centres"),
        ));
    }
    let om = so3_log(rotation);
    let r_r = so3_exp(&(om * -0.5));
    let t = r_r * translation;
    let idx = if t.x.abs() > t.y.abs() { 0 } else { 1 };
    let c = t[idx];
    let nt = t.norm();
    let mut uu = Vector3::zeros();
    uu[idx] = if c > 0.0 { 1.0 } else { -1.0 };
    let mut ww = t.cross(&uu);
    let nw = ww.norm();
    if nw > 0.0 {
        ww *= (c.abs() / nt).clamp(-1.0, 1.0).acos() / nw;
    }
    let w_r = so3_exp(&ww);
    let r1 = w_r * r_r.transpose();
    let r2 = w_r * r_r;
    let t_new = r2 * translation;

    let (nx, ny) = (left.width as f64, left.height as f64);
    // As OpenCV 4 and later: the mean of the two focal lengths across the baseline.
    let mut fc_new = if idx == 0 {
        (left.fy + right.fy) / 2.0
    } else {
        (left.fx + right.fx) / 2.0
    };
    let mut cc = [Vector2::zeros(); 2];
    for (k, (cam, r)) in [(left, &r1), (right, &r2)].into_iter().enumerate() {
        let centre = view_centre(cam, r, fc_new);
        cc[k] = Vector2::new((nx - 1.0) / 2.0 - centre.x, (ny - 1.0) / 2.0 - centre.y);
    }
    if options.zero_disparity {
        let m = (cc[0] + cc[1]) / 2.0;
        cc = [m, m];
    } else if idx == 0 {
        let m = (cc[0].y + cc[1].y) / 2.0;
        cc[0].y = m;
        cc[1].y = m;
    } else {
        let m = (cc[0].x + cc[1].x) / 2.0;
        cc[0].x = m;
        cc[1].x = m;
    }
    let make_p = |f: f64, cc: &[Vector2<f64>; 2]| {
        let p1 = Matrix3x4::new(f, 0.0, cc[0].x, 0.0, 0.0, f, cc[0].y, 0.0, 0.0, 0.0, 1.0, 0.0);
        let mut p2 = Matrix3x4::new(f, 0.0, cc[1].x, 0.0, 0.0, f, cc[1].y, 0.0, 0.0, 0.0, 1.0, 0.0);
        p2[(idx, 3)] = t_new[idx] * f;
        (p1, p2)
    };
    let (mut p1, mut p2) = make_p(fc_new, &cc);
    if let Some(alpha) = options.alpha {
        let (in1, out1) = rectangles(left, &r1, &p1);
        let (in2, out2) = rectangles(right, &r2, &p2);
        // Pixel centres run from 0 to size - 1.
        let (w, h) = (nx - 1.0, ny - 1.0);
        // The zoom that moves each side of a rectangle onto the image's edge (principal point fixed).
        let zooms = |rect: [f64; 4], c: Vector2<f64>| {
            [
                c.x / (c.x - rect[0]),
                c.y / (c.y - rect[1]),
                (w - c.x) / (rect[2] - c.x),
                (h - c.y) / (rect[3] - c.y),
            ]
        };
        let all = [
            zooms(in1, cc[0]),
            zooms(in2, cc[1]),
            zooms(out1, cc[0]),
            zooms(out2, cc[1]),
        ];
        if let Some(bad) = all.iter().flatten().find(|z| !(z.is_finite() && **z > 0.0)) {
            return Err(StereoError::Numerical(format!(
                "rectified principal point outside a valid region (zoom {bad}) for alpha {alpha}"
            )));
        }
        let s0 = all[..2].iter().flatten().fold(f64::MIN, |a, z| a.max(*z));
        let s1 = all[2..].iter().flatten().fold(f64::MAX, |a, z| a.min(*z));
        let s = s0 * (1.0 - alpha) + s1 * alpha;
        fc_new *= s;
        // As OpenCV: the principal points stay, the focal length scales.
        let made = make_p(fc_new, &cc);
        p1 = made.0;
        p2 = made.1;
    }
    let (in1, _) = rectangles(left, &r1, &p1);
    let (in2, _) = rectangles(right, &r2, &p2);
    let ti = t_new[idx];
    let dc = if idx == 0 { cc[0].x - cc[1].x } else { cc[0].y - cc[1].y };
    let q = [
        [1.0, 0.0, 0.0, -cc[0].x],
        [0.0, 1.0, 0.0, -cc[0].y],
        [0.0, 0.0, 0.0, fc_new],
        [0.0, 0.0, -1.0 / ti, dc / ti],
    ];
    Ok(StereoRectification {
        width: left.width,
        height: left.height,
        r1: mat_rows(&r1),
        r2: mat_rows(&r2),
        p1: p_rows(&p1),
        p2: p_rows(&p2),
        q,
        horizontal: idx == 0,
        roi_left: roi_of(in1, left.width, left.height),
        roi_right: roi_of(in2, left.width, left.height),
    })
}

/// How far (px) outside the source image a remap position may fall and still count as on its
/// edge.
const EDGE_PX: f64 = 1e-6;

/// Per-pixel source coordinates of a rectified image (OpenCV's `initUndistortRectifyMap`,
/// float maps). `NaN` marks pixels whose source lies outside the image or whose ray lies beyond
/// the distortion's range ([`CameraModel::max_ray_radius`]).
#[derive(Clone, Debug, PartialEq)]
pub struct RemapTable {
    pub width: u32,
    pub height: u32,
    pub map_x: Vec<f32>,
    pub map_y: Vec<f32>,
    /// The maps as integer bilinear taps, built once: remapping a frame is then integer
    /// arithmetic (the loop rectifies every frame).
    taps: Vec<Tap>,
}

/// One rectified pixel's source: the top-left source pixel, the steps to its right and lower
/// neighbours (0 on the image's last column or row, where the sampler clamps) and the
/// fractions in 1/1024 px (OpenCV's fixed-point remap uses 1/32).
#[derive(Clone, Copy, Debug, PartialEq)]
struct Tap {
    /// Index of the source pixel; `u32::MAX`: no source (black).
    base: u32,
    step_x: u8,
    has_row_below: bool,
    wx: u16,
    wy: u16,
}

const TAP_ONE: u32 = 1024;

impl Tap {
    const NONE: Tap = Tap {
        base: u32::MAX,
        step_x: 0,
        has_row_below: false,
        wx: 0,
        wy: 0,
    };

    /// The tap of source position (sx, sy) in a `w` x `h` image, as
    /// [`imaging::ImageView::bilinear_clamped`] samples it.
    fn new(sx: f32, sy: f32, w: u32, h: u32) -> Tap {
        if !(sx.is_finite() && sy.is_finite()) || w == 0 || h == 0 {
            return Tap::NONE;
        }
        let x = (sx as f64).clamp(0.0, (w - 1) as f64);
        let y = (sy as f64).clamp(0.0, (h - 1) as f64);
        let (x0, y0) = (x.floor() as u32, y.floor() as u32);
        let (mut fx, mut fy) = (
            ((x - x0 as f64) * TAP_ONE as f64).round() as u32,
            ((y - y0 as f64) * TAP_ONE as f64).round() as u32,
        );
        let (mut x0, mut y0) = (x0, y0);
        // A fraction that rounds up to a whole pixel moves to the next one.
        if fx == TAP_ONE {
            x0 += 1;
            fx = 0;
        }
        if fy == TAP_ONE {
            y0 += 1;
            fy = 0;
        }
        let (x0, y0) = (x0.min(w - 1), y0.min(h - 1));
        Tap {
            base: y0 * w + x0,
            step_x: u8::from(x0 + 1 < w),
            has_row_below: y0 + 1 < h,
            wx: fx as u16,
            wy: fy as u16,
        }
    }
}

impl RemapTable {
    /// The table of a camera rectified by rotation `r` and projection `p`.
    pub fn new(camera: &CameraModel, r: &Matrix3<f64>, p: &Matrix3x4<f64>) -> Result<Self> {
        camera.validate("camera")?;
        let pr = p.fixed_view::<3, 3>(0, 0) * r;
        let inv = pr
            .try_inverse()
            .ok_or_else(|| StereoError::Numerical("rectification P*R is singular".into()))?;
        let (w, h) = (camera.width, camera.height);
        // Rays beyond the fold would image back inside the picture (a mirrored swirl).
        let r_max_sq = camera.max_ray_radius().powi(2);
        let (mut map_x, mut map_y) = (vec![0f32; (w * h) as usize], vec![0f32; (w * h) as usize]);
        map_x
            .par_chunks_mut(w as usize)
            .zip(map_y.par_chunks_mut(w as usize))
            .enumerate()
            .for_each(|(v, (mx, my))| {
                for u in 0..w as usize {
                    let ray = inv * Vector3::new(u as f64, v as f64, 1.0);
                    let xn = Vector2::new(ray.x / ray.z, ray.y / ray.z);
                    let (sx, sy) = if ray.z > 0.0 && xn.norm_squared() <= r_max_sq {
                        let src = camera.to_pixel(camera.distort(xn));
                        (src.x, src.y)
                    } else {
                        (f64::NAN, f64::NAN)
                    };
                    // Rounding must not drop the border of an image that needs no change (an
                    // identity map lands on w - 1 + 1e-13): a hair outside counts as on the edge.
                    let (xm, ym) = ((w - 1) as f64, (h - 1) as f64);
                    let inside = sx >= -EDGE_PX && sy >= -EDGE_PX && sx <= xm + EDGE_PX && sy <= ym + EDGE_PX;
                    mx[u] = if inside { sx.clamp(0.0, xm) as f32 } else { f32::NAN };
                    my[u] = if inside { sy.clamp(0.0, ym) as f32 } else { f32::NAN };
                }
            });
        let taps = map_x.iter().zip(&map_y).map(|(x, y)| Tap::new(*x, *y, w, h)).collect();
        Ok(RemapTable {
            width: w,
            height: h,
            map_x,
            map_y,
            taps,
        })
    }

    /// Whether rectified pixel (u, v) has a source pixel.
    pub fn is_valid(&self, u: u32, v: u32) -> bool {
        u < self.width && v < self.height && !self.map_x[(v * self.width + u) as usize].is_nan()
    }

    fn check(&self, size: (usize, usize)) -> Result<()> {
        let own = (self.width as usize, self.height as usize);
        if size != own {
            return Err(StereoError::SizeMismatch { left: own, right: size });
        }
        Ok(())
    }

    /// Bilinear remap (as [`imaging::ImageView::bilinear_clamped`], positions to 1/1024 px) of an
    /// 8-bit image of the table's size, grey or RGB; pixels without a source are black.
    pub fn remap<const C: usize>(&self, src: &Image<u8, C>) -> Result<Image<u8, C>> {
        self.check(src.size())?;
        let w = self.width as usize;
        let data = src.data();
        let row_step = w * C;
        let mut out = vec![0u8; w * self.height as usize * C];
        out.par_chunks_mut(w * C)
            .zip(self.taps.par_chunks(w))
            .for_each(|(row, taps)| {
                for (o, tap) in row.chunks_exact_mut(C).zip(taps) {
                    if tap.base == u32::MAX {
                        continue;
                    }
                    let i00 = tap.base as usize * C;
                    let i01 = i00 + tap.step_x as usize * C;
                    let down = if tap.has_row_below { row_step } else { 0 };
                    let (i10, i11) = (i00 + down, i01 + down);
                    let (wx, wy) = (tap.wx as u32, tap.wy as u32);
                    for (c, o) in o.iter_mut().enumerate() {
                        let top = data[i00 + c] as u32 * (TAP_ONE - wx) + data[i01 + c] as u32 * wx;
                        let bottom = data[i10 + c] as u32 * (TAP_ONE - wx) + data[i11 + c] as u32 * wx;
                        let v = top * (TAP_ONE - wy) + bottom * wy;
                        *o = ((v + TAP_ONE * TAP_ONE / 2) / (TAP_ONE * TAP_ONE)) as u8;
                    }
                }
            });
        Ok(Image::new(w, self.height as usize, out)?)
    }
}

/// A rectification and the remap tables of both cameras, ready to rectify image pairs.
#[derive(Clone, Debug)]
pub struct Rectification {
    pub params: StereoRectification,
    pub left: RemapTable,
    pub right: RemapTable,
}

impl Rectification {
    /// Rectifies cameras related by `p_right = rotation * p_left + translation` (T in metres
    /// for a baseline in metres) and builds both remap tables.
    pub fn new(
        left: &CameraModel,
        right: &CameraModel,
        rotation: &Matrix3<f64>,
        translation: &Vector3<f64>,
        options: &RectifyOptions,
    ) -> Result<Self> {
        let params = stereo_rectify(left, right, rotation, translation, options)?;
        Self::from_params(left, right, params)
    }

    /// The remap tables of a rectification already computed (e.g. stored with a calibration).
    pub fn from_params(left: &CameraModel, right: &CameraModel, params: StereoRectification) -> Result<Self> {
        for (cam, what) in [(left, "left"), (right, "right")] {
            if (cam.width, cam.height) != (params.width, params.height) {
                return Err(invalid(
                    "rectification.size",
                    format!(
                        "{}x{} but the {what} camera is {}x{}",
                        params.width, params.height, cam.width, cam.height
                    ),
                ));
            }
        }
        Ok(Rectification {
            left: RemapTable::new(left, &params.r1(), &params.p1())?,
            right: RemapTable::new(right, &params.r2(), &params.p2())?,
            params,
        })
    }

    /// The rectified pinhole pair (see [`StereoRectification::camera`]).
    pub fn camera(&self) -> Result<RectifiedStereo> {
        self.params.camera()
    }
}

/// Rectifies a pair of RGB images (each must have the calibration's size).
pub fn rectify_pair(rect: &Rectification, left: &RgbImage, right: &RgbImage) -> Result<(RgbImage, RgbImage)> {
    Ok((rect.left.remap(left)?, rect.right.remap(right)?))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_integer_remap_matches_the_bilinear_sampler() {
        // A distorted camera's table (sub-pixel positions everywhere, clamped borders, pixels
        // without a source) on a textured image: within one grey level of the f64 sampler.
        let mut cam = CameraModel::pinhole(64, 48, 60.0, 61.0, 31.0, 23.0);
        cam.distortion = [-0.3, 0.1, 0.002, -0.001, 0.0];
        let r = geometry::so3_exp(&Vector3::new(0.02, -0.03, 0.01));
        let p = Matrix3x4::new(35.0, 0.0, 33.0, 0.0, 0.0, 35.0, 24.0, 0.0, 0.0, 0.0, 1.0, 0.0);
        let table = RemapTable::new(&cam, &r, &p).unwrap();
        let pixels: Vec<u8> = (0..64 * 48 * 3).map(|i| ((i * 37 + i / 7) % 256) as u8).collect();
        let src = imaging::RgbImage::new(64, 48, pixels).unwrap();
        let out = table.remap(&src).unwrap();
        let (mut none, mut worst) = (0, 0.0f64);
        for k in 0..64 * 48 {
            let got = &out.data()[k * 3..k * 3 + 3];
            match src
                .view()
                .bilinear_clamped(table.map_x[k] as f64, table.map_y[k] as f64)
            {
                Some(want) => {
                    for c in 0..3 {
                        worst = worst.max((got[c] as f64 - want[c]).abs());
                    }
                }
                None => {
                    none += 1;
                    assert_eq!(got, [0, 0, 0]);
                }
            }
        }
        assert!(none > 0, "some pixels have no source");
        assert!(worst <= 1.0, "{worst}");
    }

    fn check(t: Vector3<f64>, w: Vector3<f64>, along_rows: bool) {
        let mut left = CameraModel::pinhole(640, 480, 500.0, 502.0, 318.0, 243.0);
        left.distortion = [-0.2, 0.05, 0.001, -0.0005, 0.0];
        let mut right = CameraModel::pinhole(640, 480, 505.0, 504.0, 325.0, 238.0);
        right.distortion = [-0.22, 0.06, -0.0008, 0.0004, 0.0];
        let rot = so3_exp(&w);
        let rect = stereo_rectify(&left, &right, &rot, &t, &RectifyOptions::default()).unwrap();
        assert_eq!(rect.horizontal, along_rows);
        assert!((rect.baseline() - t.norm()).abs() < 1e-9);
        let mut worst: f64 = 0.0;
        for k in 0..50 {
            let a = k as f64;
            let p_l = Vector3::new(0.3 * (a * 1.7).sin(), 0.2 * (a * 0.9).cos(), 2.0 + (a * 0.3).sin());
            let p_r = rot * p_l + t;
            let (Some(ul), Some(ur)) = (left.project(&p_l), right.project(&p_r)) else {
                continue;
            };
            let ql = rectify_points(&left, &rect.r1(), &rect.p1(), &[ul])[0];
            let qr = rectify_points(&right, &rect.r2(), &rect.p2(), &[ur])[0];
            let off = if along_rows { ql.y - qr.y } else { ql.x - qr.x };
            worst = worst.max(off.abs());
            // For a side-by-side rig, Q recovers the point in the left rectified frame.
            if along_rows {
                let q = nalgebra::Matrix4::from_fn(|i, j| rect.q[i][j]);
                let h = q * nalgebra::Vector4::new(ql.x, ql.y, ql.x - qr.x, 1.0);
                let p_rect = rect.r1() * p_l;
                assert!((h.xyz() / h.w - p_rect).norm() < 1e-6, "{} vs {p_rect}", h.xyz() / h.w);
            }
        }
        assert!(worst < 1e-6, "{worst}");
    }

    #[test]
    fn horizontal_rig_rows_align_and_q_triangulates() {
        check(Vector3::new(-0.1, 0.004, 0.002), Vector3::new(0.01, -0.02, 0.005), true);
    }

    #[test]
    fn vertical_rig_columns_align() {
        check(
            Vector3::new(0.003, -0.1, 0.002),
            Vector3::new(-0.01, 0.015, 0.004),
            false,
        );
    }

    #[test]
    fn rejects_bad_input() {
        let cam = CameraModel::pinhole(640, 480, 500.0, 500.0, 320.0, 240.0);
        let other = CameraModel::pinhole(320, 240, 250.0, 250.0, 160.0, 120.0);
        let r = Matrix3::identity();
        let t = Vector3::new(-0.1, 0.0, 0.0);
        let o = RectifyOptions::default();
        assert!(matches!(
            stereo_rectify(&cam, &other, &r, &t, &o),
            Err(StereoError::SizeMismatch { .. })
        ));
        assert!(stereo_rectify(&cam, &cam, &r, &Vector3::zeros(), &o).is_err());
        let mut bad = cam.clone();
        bad.fx = f64::NAN;
        assert!(matches!(
            stereo_rectify(&bad, &cam, &r, &t, &o),
            Err(StereoError::Camera(geometry::GeometryError::Camera { .. }))
        ));
    }
}
