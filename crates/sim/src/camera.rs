//! The simulated stereo endoscope: an ideal rectified pinhole pair (where ground truth is
//! defined) and the raw cameras behind it, each slightly rotated, with its own intrinsics and
//! radial-tangential distortion, so that real rectification is needed to get back.
//!
//! Frames: C is the left rectified camera (x right, y down, z forward, as OpenCV); the right
//! rectified camera sits at `(baseline_m, 0, 0)` in C with the same orientation. The raw
//! cameras share the rectified centres but are rotated by `r_c_left` / `r_c_right`.

use geometry::{so3_exp, Pose, Vector3};
use nalgebra::{Matrix3, Vector2};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

/// Pinhole intrinsics, pixels.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

/// OpenCV's radial-tangential model (k1, k2, p1, p2, k3): the coefficients by name; the
/// formulas are the project's one model, [`geometry::camera`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Distortion {
    pub k1: f64,
    pub k2: f64,
    pub p1: f64,
    pub p2: f64,
    pub k3: f64,
}

impl Distortion {
    /// `[k1, k2, p1, p2, k3]`, the order of [`geometry::CameraModel::distortion`].
    pub fn coefficients(&self) -> [f64; 5] {
        [self.k1, self.k2, self.p1, self.p2, self.k3]
    }

    /// Distorts normalised coordinates.
    pub fn apply(&self, x: f64, y: f64) -> (f64, f64) {
        let d = geometry::camera::distort(&self.coefficients(), Vector2::new(x, y));
        (d.x, d.y)
    }

    /// Undistorts normalised coordinates (exact where the distortion is one to one; see
    /// [`geometry::camera::undistort`]).
    pub fn remove(&self, xd: f64, yd: f64) -> (f64, f64) {
        let (u, _) = geometry::camera::undistort(&self.coefficients(), Vector2::new(xd, yd));
        (u.x, u.y)
    }
}

/// One raw camera: intrinsics, distortion and its rotation relative to its rectified frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RawCamera {
    pub intrinsics: Intrinsics,
    pub distortion: Distortion,
    /// Rotation of the raw camera's axes in its rectified frame.
    pub r_rect_raw: Matrix3<f64>,
}

/// Options of the endoscope.
#[derive(Clone, Debug, PartialEq)]
pub struct RigOptions {
    pub width: usize,
    pub height: usize,
    pub baseline_m: f64,
    /// Focal length of a 1280-pixel-wide image; scaled to `width` (dVRK scopes: ~800-1100).
    pub focal_px_at_1280: f64,
    pub distortion: bool,
    /// Rotations of the raw cameras (the vertical misalignment rectification removes).
    pub misalignment: bool,
}

impl Default for RigOptions {
    fn default() -> Self {
        Self {
            width: 640,
            height: 512,
            baseline_m: 0.0045,
            focal_px_at_1280: 950.0,
            distortion: true,
            misalignment: true,
        }
    }
}

/// The stereo endoscope.
#[derive(Clone, Debug, PartialEq)]
pub struct StereoRig {
    pub width: usize,
    pub height: usize,
    pub baseline_m: f64,
    /// Rectified intrinsics (both views).
    pub rectified: Intrinsics,
    pub left: RawCamera,
    pub right: RawCamera,
}

impl StereoRig {
    /// A rig drawn from `seed`: raw intrinsics within a few percent of the rectified ones,
    /// barrel distortion, and raw rotations of a few tenths of a degree.
    pub fn new(options: &RigOptions, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5EED_CA3E);
        let (w, h) = (options.width as f64, options.height as f64);
        let f = options.focal_px_at_1280 * w / 1280.0;
        let rectified = Intrinsics {
            fx: f,
            fy: f,
            cx: w / 2.0 - 0.5,
            cy: h / 2.0 - 0.5,
        };
        let raw = |rng: &mut ChaCha8Rng| {
            let jitter = |rng: &mut ChaCha8Rng, s: f64| rng.random_range(-s..s);
            let intrinsics = Intrinsics {
                fx: f * (1.0 + jitter(rng, 0.02)),
                fy: f * (1.0 + jitter(rng, 0.02)),
                cx: rectified.cx + jitter(rng, 0.02 * w),
                cy: rectified.cy + jitter(rng, 0.02 * h),
            };
            let distortion = if options.distortion {
                Distortion {
                    k1: -0.18 + jitter(rng, 0.04),
                    k2: 0.06 + jitter(rng, 0.02),
                    p1: jitter(rng, 0.001),
                    p2: jitter(rng, 0.001),
                    k3: 0.0,
                }
            } else {
                Distortion::default()
            };
            let r_rect_raw = if options.misalignment {
                let d = 0.4f64.to_radians();
                so3_exp(&Vector3::new(jitter(rng, d), jitter(rng, d), jitter(rng, d)))
            } else {
                Matrix3::identity()
            };
            RawCamera {
                intrinsics,
                distortion,
                r_rect_raw,
            }
        };
        let left = raw(&mut rng);
        let right = raw(&mut rng);
        Self {
            width: options.width,
            height: options.height,
            baseline_m: options.baseline_m,
            rectified,
            left,
            right,
        }
    }

    /// Pose of the right rectified camera in C.
    pub fn g_c_right(&self) -> Pose {
        Pose::from_translation(Vector3::new(self.baseline_m, 0.0, 0.0))
    }

    /// Pose of the right raw camera in the left raw camera's frame (stereo extrinsics).
    pub fn g_lr(&self) -> Pose {
        let g_c_lraw = Pose::from_rotation(self.left.r_rect_raw);
        let g_c_rraw = self.g_c_right() * Pose::from_rotation(self.right.r_rect_raw);
        g_c_lraw.inv_mul(&g_c_rraw)
    }

    /// Disparity (pixels) of a point at depth `z_m` in the rectified pair.
    pub fn disparity_px(&self, z_m: f64) -> f64 {
        self.rectified.fx * self.baseline_m / z_m
    }

    /// Projects a point in a rectified frame to pixel coordinates.
    pub fn project_rectified(&self, p: &Vector3<f64>) -> (f64, f64) {
        let k = &self.rectified;
        (k.fx * p.x / p.z + k.cx, k.fy * p.y / p.z + k.cy)
    }

    /// For every raw pixel of a camera, where it samples the rectified image (pixels).
    pub fn raw_to_rectified_map(&self, camera: &RawCamera) -> Vec<(f32, f32)> {
        let k = &camera.intrinsics;
        let d = camera.distortion.coefficients();
        // The fold radius once per camera, not per pixel.
        let r_max = geometry::camera::max_ray_radius(&d);
        let mut map = Vec::with_capacity(self.width * self.height);
        for v in 0..self.height {
            for u in 0..self.width {
                let xd = (u as f64 - k.cx) / k.fx;
                let yd = (v as f64 - k.cy) / k.fy;
                let (x, _) = geometry::camera::undistort_within(&d, Vector2::new(xd, yd), r_max);
                let ray = camera.r_rect_raw * Vector3::new(x.x, x.y, 1.0);
                let (ur, vr) = self.project_rectified(&ray);
                map.push((ur as f32, vr as f32));
            }
        }
        map
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn distortion_round_trips() {
        let d = Distortion {
            k1: -0.2,
            k2: 0.07,
            p1: 0.001,
            p2: -0.0008,
            k3: 0.0,
        };
        for &(x, y) in &[(0.0, 0.0), (0.3, -0.2), (-0.6, 0.5)] {
            let (xd, yd) = d.apply(x, y);
            let (xu, yu) = d.remove(xd, yd);
            assert!((xu - x).abs() < 1e-9 && (yu - y).abs() < 1e-9);
        }
    }

    #[test]
    fn default_rig_is_a_realistic_endoscope() {
        let rig = StereoRig::new(&RigOptions::default(), 1);
        assert!((400.0..=550.0).contains(&rig.rectified.fx), "{}", rig.rectified.fx);
        assert!((0.004..=0.005).contains(&rig.baseline_m));
        // the raw pair is not rectified: a point seen by both has a vertical offset
        let p = Vector3::new(0.01, 0.005, 0.08);
        let proj = |cam: &RawCamera, g_c_cam: Pose| {
            let q = g_c_cam.inverse().transform_point(&p);
            let (_, yd) = cam.distortion.apply(q.x / q.z, q.y / q.z);
            cam.intrinsics.fy * yd + cam.intrinsics.cy
        };
        let vl = proj(&rig.left, Pose::from_rotation(rig.left.r_rect_raw));
        let vr = proj(&rig.right, rig.g_c_right() * Pose::from_rotation(rig.right.r_rect_raw));
        assert!((vl - vr).abs() > 0.3, "raw views are already aligned: {vl} {vr}");
    }
}
