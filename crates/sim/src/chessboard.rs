//! A planar calibration chessboard held in front of the stereo endoscope, rendered into the
//! RAW views through each camera's true model (rotation and distortion), so that the loop can
//! calibrate the endoscope as a real one is calibrated instead of reading the renderer's
//! intrinsics.
//!
//! Frames: the board frame B has its origin at the first inner corner, x along a row of
//! `cols` corners, y down the `rows` rows, z into the board (as OpenCV's object points:
//! corner `(r, c)` at `(c * square_m, r * square_m, 0)`); `g_c_board` is B in the left
//! rectified frame C of [`crate::camera`]. Pixels have the origin at the centre of the top-left
//! pixel.
//!
//! Rendering: each pixel integrates the board over its area (pixels away from an edge are
//! shaded once; pixels an edge crosses are supersampled `supersampling`² times through the
//! exact raw camera rays), lit by the endoscope's own light (centred spot, inverse-square,
//! Lambertian), with a display gamma and Gaussian sensor noise, all deterministic in the seed.
//!
//! ```
//! use sim::camera::{RigOptions, StereoRig};
//! use sim::chessboard::{render_chessboard_views, ChessboardOptions};
//!
//! let rig = StereoRig::new(&RigOptions { width: 160, height: 128, ..RigOptions::default() }, 1);
//! let options = ChessboardOptions { views: 2, ..ChessboardOptions::default() };
//! let views = render_chessboard_views(&rig, &options, 7).unwrap();
//! assert_eq!(views.len(), 2);
//! assert_eq!(views[0].corners_left.len(), 9 * 6);
//! // every true corner lies inside both raw views
//! assert!(views.iter().flat_map(|v| v.corners_right.iter()).all(|p| p[0] > 0.0 && p[0] < 159.0));
//! ```

use geometry::{so3_exp, Pose, Vector3};
use imaging::RgbImage;
use nalgebra::Vector2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::camera::{RawCamera, StereoRig};
use crate::noise::{fbm, hash64, NoiseStream};

/// Bad chessboard options, or a board that cannot be placed in view.
#[derive(Debug, thiserror::Error)]
pub enum ChessboardError {
    #[error("chessboard option {field} = {value}: {reason}")]
    BadOption {
        field: &'static str,
        value: String,
        reason: String,
    },
    #[error(
        "view {view}: no pose of the {width_m:.4} x {height_m:.4} m board fits whole in both views \
         at {distance_m:?} m; use smaller squares or a larger distance"
    )]
    NoPose {
        view: usize,
        width_m: f64,
        height_m: f64,
        distance_m: (f64, f64),
    },
}

/// The board, its poses and how it is rendered.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ChessboardOptions {
    /// Inner corners along a row (default 9, the paper's 9x6 board).
    pub cols: usize,
    /// Rows of inner corners (default 6).
    pub rows: usize,
    /// Side of a square, metres (default 4 mm: the 48 x 36 mm card then covers 40-55 % of the
    /// view's width at 65-90 mm).
    pub square_m: f64,
    /// White paper around the squares, in squares (default 0.5: corners nearer the edges).
    pub margin_squares: f64,
    /// Number of poses (default 20).
    pub views: usize,
    /// Range of the board centre's depth, metres (default 65-90 mm, the working distance).
    pub distance_m: (f64, f64),
    /// Largest tilt of the board out of the image plane (default 35 degrees).
    pub max_tilt_rad: f64,
    /// Largest turn of the board in the image plane (default 15 degrees).
    pub max_roll_rad: f64,
    /// The whole card stays at least this far inside both raw views (default 2 px).
    pub edge_margin_px: f64,
    /// Subsamples per side of a pixel an edge crosses (default 8).
    pub supersampling: usize,
    /// Sensor noise, 8-bit grey levels (default 2, as the tissue renderer).
    pub noise_levels: f32,
    /// Brightness of white paper facing the light at `working_distance_m` (default 0.9).
    pub exposure: f32,
    /// Distance at which `exposure` applies, metres (default 0.08).
    pub working_distance_m: f64,
    /// Angle (rad) at which the endoscope light falls to 1/e of its centre value (default 0.55).
    pub light_falloff_rad: f64,
    /// Light reaching everything regardless of the spot (default 0.06).
    pub ambient: f32,
}

impl Default for ChessboardOptions {
    fn default() -> Self {
        Self {
            cols: 9,
            rows: 6,
            square_m: 0.004,
            margin_squares: 0.5,
            views: 20,
            distance_m: (0.065, 0.09),
            max_tilt_rad: 35f64.to_radians(),
            max_roll_rad: 15f64.to_radians(),
            edge_margin_px: 2.0,
            supersampling: 8,
            noise_levels: 2.0,
            exposure: 0.9,
            working_distance_m: 0.08,
            light_falloff_rad: 0.55,
            ambient: 0.06,
        }
    }
}

impl ChessboardOptions {
    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ChessboardError> {
        let bad = |field: &'static str, value: String, reason: &str| {
            Err(ChessboardError::BadOption {
                field,
                value,
                reason: reason.into(),
            })
        };
        if self.cols < 3 || self.rows < 3 || self.cols == self.rows {
            return bad(
                "cols x rows",
                format!("{}x{}", self.cols, self.rows),
                "at least 3x3 inner corners and cols != rows (a square board has no orientation)",
            );
        }
        if !(self.square_m.is_finite() && self.square_m > 0.0) {
            return bad("square_m", self.square_m.to_string(), "must be finite and positive");
        }
        if !(self.margin_squares.is_finite() && self.margin_squares >= 0.0) {
            return bad(
                "margin_squares",
                self.margin_squares.to_string(),
                "must be finite and not negative",
            );
        }
        if self.views == 0 {
            return bad("views", "0".into(), "at least one view");
        }
        let (a, b) = self.distance_m;
        if !(a.is_finite() && b.is_finite() && a > 0.0 && a <= b) {
            return bad(
                "distance_m",
                format!("{:?}", self.distance_m),
                "need 0 < near <= far, finite",
            );
        }
        if !(self.max_tilt_rad.is_finite() && (0.0..1.4).contains(&self.max_tilt_rad)) {
            return bad("max_tilt_rad", self.max_tilt_rad.to_string(), "must be in [0, 1.4) rad");
        }
        if !(self.max_roll_rad.is_finite() && (0.0..=std::f64::consts::PI).contains(&self.max_roll_rad)) {
            return bad("max_roll_rad", self.max_roll_rad.to_string(), "must be in [0, pi] rad");
        }
        if !(self.edge_margin_px.is_finite() && self.edge_margin_px >= 0.0) {
            return bad(
                "edge_margin_px",
                self.edge_margin_px.to_string(),
                "must be finite and not negative",
            );
        }
        if !(1..=32).contains(&self.supersampling) {
            return bad("supersampling", self.supersampling.to_string(), "must be 1 to 32");
        }
        if !(self.noise_levels.is_finite() && self.noise_levels >= 0.0) {
            return bad(
                "noise_levels",
                self.noise_levels.to_string(),
                "must be finite and not negative",
            );
        }
        if !(self.exposure.is_finite() && self.exposure > 0.0) {
            return bad("exposure", self.exposure.to_string(), "must be finite and positive");
        }
        if !(self.working_distance_m.is_finite() && self.working_distance_m > 0.0) {
            return bad(
                "working_distance_m",
                self.working_distance_m.to_string(),
                "must be finite and positive",
            );
        }
        if !(self.light_falloff_rad.is_finite() && self.light_falloff_rad > 0.0) {
            return bad(
                "light_falloff_rad",
                self.light_falloff_rad.to_string(),
                "must be finite and positive",
            );
        }
        if !(self.ambient.is_finite() && self.ambient >= 0.0) {
            return bad("ambient", self.ambient.to_string(), "must be finite and not negative");
        }
        Ok(())
    }

    /// The board's corners in its own frame, row-major (OpenCV's object points).
    pub fn object_points(&self) -> Vec<Vector3<f64>> {
        let s = self.square_m;
        (0..self.rows)
            .flat_map(|r| (0..self.cols).map(move |c| Vector3::new(c as f64 * s, r as f64 * s, 0.0)))
            .collect()
    }

    /// The card's extent in the board frame: `(x0, y0, x1, y1)`, metres.
    fn card(&self) -> (f64, f64, f64, f64) {
        let s = self.square_m;
        let m = (1.0 + self.margin_squares) * s;
        (-m, -m, (self.cols - 1) as f64 * s + m, (self.rows - 1) as f64 * s + m)
    }
}

/// One pose of the board: the raw views and their ground truth.
#[derive(Clone, Debug)]
pub struct ChessboardView {
    pub left: RgbImage,
    pub right: RgbImage,
    /// The board frame in the left rectified frame C (ground truth).
    pub g_c_board: Pose,
    /// True pixel of each inner corner (row-major) in the raw left view.
    pub corners_left: Vec<[f64; 2]>,
    /// True pixel of each inner corner in the raw right view.
    pub corners_right: Vec<[f64; 2]>,
}

/// One raw camera as the renderer needs it: its centre in C, and the ray (in C's axes) of
/// every pixel corner, `(width + 1) x (height + 1)`, corner `(i, j)` at pixel `(i - 0.5, j - 0.5)`.
struct CameraRays {
    centre: Vector3<f64>,
    camera: RawCamera,
    width: usize,
    height: usize,
    rays: Vec<Vector3<f64>>,
}

impl CameraRays {
    fn new(rig: &StereoRig, camera: &RawCamera, centre: Vector3<f64>) -> Self {
        let (w, h) = (rig.width, rig.height);
        let k = &camera.intrinsics;
        let d = camera.distortion.coefficients();
        let r_max = geometry::camera::max_ray_radius(&d);
        let rays = (0..=h)
            .into_par_iter()
            .flat_map_iter(|j| {
                (0..=w).map(move |i| {
                    let xd = (i as f64 - 0.5 - k.cx) / k.fx;
                    let yd = (j as f64 - 0.5 - k.cy) / k.fy;
                    let (x, _) = geometry::camera::undistort_within(&d, Vector2::new(xd, yd), r_max);
                    camera.r_rect_raw * Vector3::new(x.x, x.y, 1.0)
                })
            })
            .collect();
        Self {
            centre,
            camera: *camera,
            width: w,
            height: h,
            rays,
        }
    }

    /// True pixel of a point in C (None behind the camera).
    fn project(&self, p_c: &Vector3<f64>) -> Option<[f64; 2]> {
        let q = self.camera.r_rect_raw.transpose() * (p_c - self.centre);
        if q.z <= 1e-9 {
            return None;
        }
        let (xd, yd) = self.camera.distortion.apply(q.x / q.z, q.y / q.z);
        let k = &self.camera.intrinsics;
        Some([k.fx * xd + k.cx, k.fy * yd + k.cy])
    }
}

/// What a ray sees on the board: where it hits (C), and the board coordinates.
struct Board<'a> {
    options: &'a ChessboardOptions,
    g_cb: Pose,
    normal: Vector3<f64>,
}

/// Surface classes: their boundaries are what supersampling resolves.
const BACKGROUND: u8 = 0;
const WHITE: u8 = 1;
const BLACK: u8 = 2;

impl Board<'_> {
    /// Hit point in C and class of a ray from `centre` along `dir`.
    fn hit(&self, centre: &Vector3<f64>, dir: &Vector3<f64>) -> (Vector3<f64>, u8) {
        let denom = self.normal.dot(dir);
        if denom.abs() < 1e-12 {
            return (*dir, BACKGROUND);
        }
        let lambda = self.normal.dot(&(self.g_cb.translation - centre)) / denom;
        if lambda <= 0.0 {
            return (*dir, BACKGROUND);
        }
        let x_c = centre + dir * lambda;
        let b = self.g_cb.rotation.transpose() * (x_c - self.g_cb.translation);
        let (x0, y0, x1, y1) = self.options.card();
        if b.x < x0 || b.x > x1 || b.y < y0 || b.y > y1 {
            return (*dir, BACKGROUND);
        }
        let s = self.options.square_m;
        let (i, j) = ((b.x / s).floor() as i64, (b.y / s).floor() as i64);
        let on_squares = i >= -1 && i < self.options.cols as i64 && j >= -1 && j < self.options.rows as i64;
        let class = if on_squares && (i + j).rem_euclid(2) == 1 {
            BLACK
        } else {
            WHITE
        };
        (x_c, class)
    }
}

/// Linear radiance of one sample: lit card, or the dim tissue behind it.
fn radiance(board: &Board, centre: &Vector3<f64>, dir: &Vector3<f64>, seed: u64) -> [f32; 3] {
    let o = board.options;
    let (x, class) = board.hit(centre, dir);
    if class == BACKGROUND {
        // Out of focus tissue far behind the card: a dim, slowly varying red.
        let (u, v) = ((dir.x / dir.z) as f32, (dir.y / dir.z) as f32);
        let n = fbm(u * 6.0, v * 6.0, 3, seed);
        let a = 0.08 + 0.10 * n;
        return [a * 1.6, a * 0.6, a * 0.5];
    }
    let albedo: [f32; 3] = if class == WHITE {
        [0.86, 0.84, 0.80]
    } else {
        [0.05, 0.05, 0.055]
    };
    // The endoscope light leaves the tip (C's origin) along +z.
    let dist = x.norm();
    let angle = (x.z / dist).clamp(-1.0, 1.0).acos();
    let spot = (-(angle / o.light_falloff_rad).powi(2)).exp();
    let cos_in = (board.normal.dot(&x) / dist).abs();
    let falloff = (o.working_distance_m / dist).powi(2);
    let light = o.exposure * (spot * cos_in * falloff) as f32 + o.ambient;
    albedo.map(|a| a * light)
}

/// Renders one raw view of the board.
fn render_view(cam: &CameraRays, board: &Board, seed: u64) -> RgbImage {
    let (w, h) = (cam.width, cam.height);
    let stride = w + 1;
    let classes: Vec<u8> = cam.rays.par_iter().map(|d| board.hit(&cam.centre, d).1).collect();
    let n = board.options.supersampling;
    let noise_levels = board.options.noise_levels;
    let mut out = vec![0u8; w * h * 3];
    out.par_chunks_mut(3 * w).enumerate().for_each(|(v, row)| {
        let mut noise = NoiseStream::new(seed ^ (v as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
        for u in 0..w {
            // A pixel is uniform when no class changes among the corners around it (squares
            // are many pixels wide, so no edge slips between them).
            let (i0, i1) = (u.saturating_sub(1), (u + 2).min(w));
            let (j0, j1) = (v.saturating_sub(1), (v + 2).min(h));
            let c0 = classes[v * stride + u];
            let uniform = (j0..=j1).all(|j| (i0..=i1).all(|i| classes[j * stride + i] == c0));
            let (a, b, c, d) = (
                cam.rays[v * stride + u],
                cam.rays[v * stride + u + 1],
                cam.rays[(v + 1) * stride + u],
                cam.rays[(v + 1) * stride + u + 1],
            );
            let ray_at = |s: f64, t: f64| (a * (1.0 - s) + b * s) * (1.0 - t) + (c * (1.0 - s) + d * s) * t;
            let lin = if uniform {
                radiance(board, &cam.centre, &ray_at(0.5, 0.5), seed)
            } else {
                let mut sum = [0f32; 3];
                for sj in 0..n {
                    for si in 0..n {
                        let (s, t) = ((si as f64 + 0.5) / n as f64, (sj as f64 + 0.5) / n as f64);
                        let r = radiance(board, &cam.centre, &ray_at(s, t), seed);
                        for k in 0..3 {
                            sum[k] += r[k];
                        }
                    }
                }
                sum.map(|x| x / (n * n) as f32)
            };
            for k in 0..3 {
                let g = lin[k].clamp(0.0, 1.0).powf(1.0 / 2.2) * 255.0 + noise.gaussian() * noise_levels + 0.5;
                row[3 * u + k] = g.clamp(0.0, 255.0) as u8;
            }
        }
    });
    RgbImage::new(w, h, out).expect("buffer of width * height pixels")
}

/// Draws view `index`'s board pose: depth in range, tilt and roll within limits, the centre
/// aimed at a cell of a 3x3 grid over the image (cycling with the index) so that the corners
/// reach the image edges, pulled towards the centre until the card lies whole in both views.
fn draw_pose(
    rig: &StereoRig,
    cams: &[&CameraRays; 2],
    options: &ChessboardOptions,
    index: usize,
    rng: &mut ChaCha8Rng,
) -> Result<Pose, ChessboardError> {
    let (x0, y0, x1, y1) = options.card();
    let half = Vector3::new(
        (options.cols - 1) as f64 * options.square_m / 2.0,
        (options.rows - 1) as f64 * options.square_m / 2.0,
        0.0,
    );
    let outline: Vec<Vector3<f64>> = (0..=16)
        .flat_map(|k| {
            let t = k as f64 / 16.0;
            let (x, y) = (x0 + (x1 - x0) * t, y0 + (y1 - y0) * t);
            [
                Vector3::new(x, y0, 0.0),
                Vector3::new(x, y1, 0.0),
                Vector3::new(x0, y, 0.0),
                Vector3::new(x1, y, 0.0),
            ]
        })
        .collect();
    let m = options.edge_margin_px;
    let (w, h) = (rig.width as f64, rig.height as f64);
    let fits = |g: &Pose| {
        outline.iter().all(|p| {
            let p_c = g.transform_point(p);
            cams.iter().all(|cam| {
                cam.project(&p_c)
                    .is_some_and(|[u, v]| u >= m && v >= m && u <= w - 1.0 - m && v <= h - 1.0 - m)
            })
        })
    };
    let (cx, cy) = (rig.rectified.cx, rig.rectified.cy);
    for _ in 0..200 {
        let (near, far) = options.distance_m;
        let depth = if far > near { rng.random_range(near..far) } else { near };
        let phi = rng.random_range(0.0..std::f64::consts::TAU);
        let tilt = options.max_tilt_rad * rng.random_range(0.3..1.0f64);
        let roll = if options.max_roll_rad > 0.0 {
            rng.random_range(-options.max_roll_rad..options.max_roll_rad)
        } else {
            0.0
        };
        let rotation =
            so3_exp(&Vector3::new(phi.cos() * tilt, phi.sin() * tilt, 0.0)) * so3_exp(&Vector3::new(0.0, 0.0, roll));
        let cell = index % 9;
        let (gx, gy) = ((cell % 3) as f64 - 1.0, (cell / 3) as f64 - 1.0);
        let jitter = |rng: &mut ChaCha8Rng| rng.random_range(-0.5..0.5);
        let mut target = (gx + jitter(rng), gy + jitter(rng));
        for _ in 0..40 {
            let u = cx + target.0 * w / 3.0;
            let v = cy + target.1 * h / 3.0;
            let centre = Vector3::new(
                (u - cx) / rig.rectified.fx * depth,
                (v - cy) / rig.rectified.fy * depth,
                depth,
            );
            let g = Pose::new(rotation, centre - rotation * half);
            if fits(&g) {
                return Ok(g);
            }
            target = (target.0 * 0.9, target.1 * 0.9);
        }
    }
    Err(ChessboardError::NoPose {
        view: index,
        width_m: x1 - x0,
        height_m: y1 - y0,
        distance_m: options.distance_m,
    })
}

/// Renders the board at `options.views` poses drawn from `seed` into the raw left and right
/// views of `rig` (see the module doc). Deterministic in `seed`.
pub fn render_chessboard_views(
    rig: &StereoRig,
    options: &ChessboardOptions,
    seed: u64,
) -> Result<Vec<ChessboardView>, ChessboardError> {
    options.validate()?;
    let left = CameraRays::new(rig, &rig.left, Vector3::zeros());
    let right = CameraRays::new(rig, &rig.right, rig.g_c_right().translation);
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xC4E5_5B0A_4D00);
    let object = options.object_points();
    let mut views = Vec::with_capacity(options.views);
    for index in 0..options.views {
        let g_c_board = draw_pose(rig, &[&left, &right], options, index, &mut rng)?;
        let board = Board {
            options,
            g_cb: g_c_board,
            normal: g_c_board.rotation.column(2).into_owned(),
        };
        let view_seed = hash64(seed ^ hash64(index as u64 + 1));
        let corners = |cam: &CameraRays| -> Vec<[f64; 2]> {
            object
                .iter()
                .map(|p| cam.project(&g_c_board.transform_point(p)).unwrap_or([f64::NAN; 2]))
                .collect()
        };
        views.push(ChessboardView {
            left: render_view(&left, &board, view_seed ^ 1),
            right: render_view(&right, &board, view_seed ^ 2),
            g_c_board,
            corners_left: corners(&left),
            corners_right: corners(&right),
        });
    }
    Ok(views)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::RigOptions;

    #[test]
    fn bad_options_name_the_field() {
        let rig = StereoRig::new(
            &RigOptions {
                width: 64,
                height: 48,
                ..RigOptions::default()
            },
            1,
        );
        let o = ChessboardOptions {
            square_m: -1.0,
            ..ChessboardOptions::default()
        };
        let e = render_chessboard_views(&rig, &o, 1).unwrap_err().to_string();
        assert!(e.contains("square_m"), "{e}");
        // a card far too large for the view has no pose
        let o = ChessboardOptions {
            square_m: 0.05,
            views: 1,
            ..ChessboardOptions::default()
        };
        let e = render_chessboard_views(&rig, &o, 1).unwrap_err().to_string();
        assert!(e.contains("no pose"), "{e}");
    }

    #[test]
    fn views_are_deterministic_and_poses_within_limits() {
        let rig = StereoRig::new(
            &RigOptions {
                width: 160,
                height: 128,
                ..RigOptions::default()
            },
            2,
        );
        let o = ChessboardOptions {
            views: 4,
            ..ChessboardOptions::default()
        };
        let a = render_chessboard_views(&rig, &o, 3).unwrap();
        let b = render_chessboard_views(&rig, &o, 3).unwrap();
        let c = render_chessboard_views(&rig, &o, 4).unwrap();
        assert_eq!(a[2].left.data(), b[2].left.data());
        assert_ne!(a[2].left.data(), c[2].left.data());
        for v in &a {
            let z = v.g_c_board.rotation.column(2);
            let tilt = z.z.clamp(-1.0, 1.0).acos();
            assert!(tilt <= o.max_tilt_rad + 1e-9, "{tilt}");
            let centre = v.g_c_board.transform_point(&Vector3::new(0.016, 0.01, 0.0));
            assert!((0.065..=0.09).contains(&centre.z), "{}", centre.z);
        }
    }
}
