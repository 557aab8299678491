//! A pinhole camera with OpenCV's distortion model (up to eight coefficients), read from OpenCV
//! FileStorage or ROS camera_info YAML by the crate's camera-file reader
//! ([`crate::camera::io::parse_camera_yaml`]).

use std::path::Path;

use crate::camera::io::parse_camera_yaml;
use crate::camera::CameraError;

use nalgebra::{Matrix2, Matrix3, Vector2};

use super::MarkerError;

/// Intrinsics in pixels and distortion `[k1, k2, p1, p2, k3, k4, k5, k6]` (missing ones zero),
/// as OpenCV defines them; pixel centres at integer coordinates.
#[derive(Clone, Debug, PartialEq)]
pub struct MarkerCamera {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub skew: f64,
    pub distortion: [f64; 8],
}

impl MarkerCamera {
    /// A camera without distortion.
    pub fn pinhole(fx: f64, fy: f64, cx: f64, cy: f64) -> Self {
        MarkerCamera {
            fx,
            fy,
            cx,
            cy,
            skew: 0.0,
            distortion: [0.0; 8],
        }
    }

    /// From a 3x3 camera matrix and 0, 4, 5 or 8 distortion coefficients.
    pub fn from_matrix(k: &Matrix3<f64>, distortion: &[f64]) -> Result<Self, MarkerError> {
        if !matches!(distortion.len(), 0 | 4 | 5 | 8) {
            return Err(MarkerError::param(
                "distortion_coefficients",
                format!("{} values", distortion.len()),
                "need 0, 4, 5 or 8 (k1 k2 p1 p2 [k3 [k4 k5 k6]]); thin-prism and tilt terms are not supported",
            ));
        }
        let mut d = [0.0; 8];
        d[..distortion.len()].copy_from_slice(distortion);
        let cam = MarkerCamera {
            fx: k[(0, 0)],
            fy: k[(1, 1)],
            cx: k[(0, 2)],
            cy: k[(1, 2)],
            skew: k[(0, 1)],
            distortion: d,
        };
        cam.validate()?;
        Ok(cam)
    }

    /// Checks that the intrinsics are finite and the focal lengths positive.
    pub fn validate(&self) -> Result<(), MarkerError> {
        for (name, v) in [("fx", self.fx), ("fy", self.fy)] {
            if !v.is_finite() || v <= 0.0 {
                return Err(MarkerError::param(
                    &format!("camera_matrix.{name}"),
                    v,
                    "focal length must be positive",
                ));
            }
        }
        for (name, v) in [("cx", self.cx), ("cy", self.cy), ("skew", self.skew)] {
            if !v.is_finite() {
                return Err(MarkerError::param(
                    &format!("camera_matrix.{name}"),
                    v,
                    "must be finite",
                ));
            }
        }
        if let Some((i, v)) = self.distortion.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(MarkerError::param(
                &format!("distortion_coefficients[{i}]"),
                v,
                "must be finite",
            ));
        }
        Ok(())
    }

    /// Applies distortion to normalised coordinates.
    pub fn distort(&self, x: f64, y: f64) -> (f64, f64) {
        let [k1, k2, p1, p2, k3, k4, k5, k6] = self.distortion;
        let r2 = x * x + y * y;
        let r4 = r2 * r2;
        let r6 = r4 * r2;
        let radial = (1.0 + k1 * r2 + k2 * r4 + k3 * r6) / (1.0 + k4 * r2 + k5 * r4 + k6 * r6);
        let xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
        let yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
        (xd, yd)
    }

    /// Projects a point in the camera frame (z forward) to pixels.
    pub fn project(&self, p: &nalgebra::Vector3<f64>) -> [f64; 2] {
        let (x, y) = self.distort(p.x / p.z, p.y / p.z);
        [self.fx * x + self.skew * y + self.cx, self.fy * y + self.cy]
    }

    /// Normalised, undistorted coordinates of a pixel (Gauss-Newton on the distortion model).
    pub fn undistort(&self, px: [f64; 2]) -> [f64; 2] {
        let yd = (px[1] - self.cy) / self.fy;
        let xd = (px[0] - self.cx - self.skew * yd) / self.fx;
        if self.distortion.iter().all(|&v| v == 0.0) {
            return [xd, yd];
        }
        let target = Vector2::new(xd, yd);
        let mut p = target;
        for _ in 0..20 {
            let (fx, fy) = self.distort(p.x, p.y);
            let r = Vector2::new(fx, fy) - target;
            if r.norm() < 1e-14 {
                break;
            }
            let h = 1e-7;
            let (ax, ay) = self.distort(p.x + h, p.y);
            let (bx, by) = self.distort(p.x, p.y + h);
            let j = Matrix2::new((ax - fx) / h, (bx - fx) / h, (ay - fy) / h, (by - fy) / h);
            match j.try_inverse() {
                Some(ji) => p -= ji * r,
                None => break,
            }
        }
        [p.x, p.y]
    }

    /// Reads an OpenCV FileStorage YAML camera file (or ROS camera_info YAML) with the crate's
    /// one camera-file reader, [`crate::camera::io::parse_camera_yaml`].
    pub fn from_opencv_yaml_file(path: &Path) -> Result<Self, MarkerError> {
        let text = std::fs::read_to_string(path).map_err(|source| MarkerError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_opencv_yaml(&text, &path.display().to_string())
    }

    /// Parses the text of an OpenCV FileStorage YAML camera file (or a ROS camera_info YAML
    /// file, which has the same `camera_matrix` and `distortion_coefficients` entries without
    /// the `!!opencv-matrix` tag); `path` names it in errors. 0, 4, 5 or 8 distortion
    /// coefficients.
    pub fn from_opencv_yaml(text: &str, path: &str) -> Result<Self, MarkerError> {
        let bad = |field: &str, message: String| MarkerError::BadCamera {
            path: path.to_string(),
            field: field.to_string(),
            message,
        };
        let file = parse_camera_yaml(text, Path::new(path)).map_err(|e| match e {
            CameraError::Parse { field, message, .. } => bad(&field, message),
            other => bad("(file)", other.to_string()),
        })?;
        Self::from_matrix(&file.camera_matrix, &file.distortion).map_err(|e| bad("camera", e.to_string()))
    }
}
