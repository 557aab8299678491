//! Pinhole camera with OpenCV's radial-tangential distortion (k1 k2 p1 p2 k3): projection,
//! distortion and its inverse.

use nalgebra::{Matrix3, Vector2, Vector3};
use serde::{Deserialize, Serialize};

use super::CameraError;

/// Intrinsics of one camera: focal lengths and principal point in pixels, distortion
/// coefficients `[k1, k2, p1, p2, k3]` (OpenCV order), and the image size in pixels.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraModel {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// `[k1, k2, p1, p2, k3]`.
    pub distortion: [f64; 5],
}

impl CameraModel {
    /// A distortion-free camera.
    pub fn pinhole(width: u32, height: u32, fx: f64, fy: f64, cx: f64, cy: f64) -> Self {
        CameraModel {
            width,
            height,
            fx,
            fy,
            cx,
            cy,
            distortion: [0.0; 5],
        }
    }

    /// The 3x3 camera matrix K.
    pub fn camera_matrix(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// Checks that every value is finite, focal lengths positive and the size non-zero.
    pub fn validate(&self, what: &str) -> Result<(), CameraError> {
        if self.width == 0 || self.height == 0 {
            return Err(CameraError::bad(
                &format!("{what}.size"),
                format!("{}x{}", self.width, self.height),
                "image size must be positive",
            ));
        }
        for (name, v) in [("fx", self.fx), ("fy", self.fy)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(CameraError::bad(
                    &format!("{what}.{name}"),
                    v,
                    "focal length must be finite and positive",
                ));
            }
        }
        for (name, v) in [("cx", self.cx), ("cy", self.cy)] {
            if !v.is_finite() {
                return Err(CameraError::bad(&format!("{what}.{name}"), v, "must be finite"));
            }
        }
        for (i, v) in self.distortion.iter().enumerate() {
            if !v.is_finite() {
                return Err(CameraError::bad(
                    &format!("{what}.distortion[{i}]"),
                    v,
                    "must be finite",
                ));
            }
        }
        Ok(())
    }

    /// Applies the distortion to a normalised image point (x/z, y/z).
    pub fn distort(&self, xn: Vector2<f64>) -> Vector2<f64> {
        distort(&self.distortion, xn)
    }

    /// Inverts [`Self::distort`] by Newton's method; exact to ~1e-12 inside the image.
    pub fn undistort_normalized(&self, xd: Vector2<f64>) -> Vector2<f64> {
        undistort(&self.distortion, xd)
    }

    /// Pixel of a normalised (already distorted) point.
    pub fn to_pixel(&self, xd: Vector2<f64>) -> Vector2<f64> {
        Vector2::new(self.fx * xd.x + self.cx, self.fy * xd.y + self.cy)
    }

    /// Normalised distorted coordinates of a pixel.
    pub fn from_pixel(&self, px: Vector2<f64>) -> Vector2<f64> {
        Vector2::new((px.x - self.cx) / self.fx, (px.y - self.cy) / self.fy)
    }

    /// Projects a point in the camera frame (z forward) to pixels; `None` behind the camera.
    pub fn project(&self, p_c: &Vector3<f64>) -> Option<Vector2<f64>> {
        if p_c.z <= 0.0 {
            return None;
        }
        let xn = Vector2::new(p_c.x / p_c.z, p_c.y / p_c.z);
        Some(self.to_pixel(self.distort(xn)))
    }

    /// The undistorted normalised coordinates (ray x/z, y/z) of a pixel.
    pub fn undistort_pixel(&self, px: Vector2<f64>) -> Vector2<f64> {
        self.undistort_normalized(self.from_pixel(px))
    }
}

/// OpenCV's radial-tangential model on a normalised point.
pub(crate) fn distort(d: &[f64; 5], xn: Vector2<f64>) -> Vector2<f64> {
    let [k1, k2, p1, p2, k3] = *d;
    let (x, y) = (xn.x, xn.y);
    let r2 = x * x + y * y;
    let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
    Vector2::new(
        x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
        y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
    )
}

/// Jacobian of [`distort`] with respect to the normalised point.
fn distort_jacobian(d: &[f64; 5], xn: Vector2<f64>) -> nalgebra::Matrix2<f64> {
    let [k1, k2, p1, p2, k3] = *d;
    let (x, y) = (xn.x, xn.y);
    let r2 = x * x + y * y;
    let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
    // d radial / d r2
    let dr = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2);
    let (drx, dry) = (2.0 * x * dr, 2.0 * y * dr);
    nalgebra::Matrix2::new(
        radial + x * drx + 2.0 * p1 * y + 6.0 * p2 * x,
        x * dry + 2.0 * p1 * x + 2.0 * p2 * y,
        y * drx + 2.0 * p1 * x + 2.0 * p2 * y,
        radial + y * dry + 6.0 * p1 * y + 2.0 * p2 * x,
    )
}

pub(crate) fn undistort(d: &[f64; 5], xd: Vector2<f64>) -> Vector2<f64> {
    if d.iter().all(|v| *v == 0.0) {
        return xd;
    }
    // Fixed-point start (as OpenCV), then Newton polish.
    let [k1, k2, p1, p2, k3] = *d;
    let mut x = xd;
    for _ in 0..8 {
        let r2 = x.x * x.x + x.y * x.y;
        let icdist = 1.0 / (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3)));
        if !icdist.is_finite() || icdist <= 0.0 {
            x = xd;
            break;
        }
        let dx = 2.0 * p1 * x.x * x.y + p2 * (r2 + 2.0 * x.x * x.x);
        let dy = p1 * (r2 + 2.0 * x.y * x.y) + 2.0 * p2 * x.x * x.y;
        x = Vector2::new((xd.x - dx) * icdist, (xd.y - dy) * icdist);
    }
    for _ in 0..20 {
        let f = distort(d, x) - xd;
        if f.norm() < 1e-14 {
            break;
        }
        let Some(jinv) = distort_jacobian(d, x).try_inverse() else {
            break;
        };
        let step = jinv * f;
        x -= step;
        if step.norm() < 1e-15 {
            break;
        }
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jacobian_matches_finite_differences() {
        let d = [0.1, -0.3, 0.002, -0.001, 0.05];
        let x = Vector2::new(0.3, -0.2);
        let j = distort_jacobian(&d, x);
        let h = 1e-7;
        for k in 0..2 {
            let mut e = Vector2::zeros();
            e[k] = h;
            let fd = (distort(&d, x + e) - distort(&d, x - e)) / (2.0 * h);
            assert!((fd - j.column(k)).norm() < 1e-6, "{fd} vs {}", j.column(k));
        }
    }

    #[test]
    fn undistort_inverts_distort() {
        let d = [-0.28, 0.1, 0.001, -0.0005, -0.02];
        for &(x, y) in &[(0.0, 0.0), (0.4, 0.3), (-0.5, 0.2), (0.1, -0.45)] {
            let xn = Vector2::new(x, y);
            let back = undistort(&d, distort(&d, xn));
            assert!((back - xn).norm() < 1e-10);
        }
    }
}
