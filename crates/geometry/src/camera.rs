//! The project's one camera model: a pinhole with OpenCV's radial-tangential (Brown-Conrady)
//! distortion `[k1, k2, p1, p2, k3]`: projection, distortion and its inverse. Calibration
//! estimates it, stereo rectifies with it, the simulator renders through it.
//!
//! Pixels have the origin at the centre of the top-left pixel; camera frames as OpenCV (x right,
//! y down, z forward).

use nalgebra::{Matrix3, Vector2, Vector3};
use serde::{Deserialize, Serialize};

use crate::GeometryError;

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
    pub fn validate(&self, what: &str) -> Result<(), GeometryError> {
        if self.width == 0 || self.height == 0 {
            return Err(GeometryError::camera(
                &format!("{what}.size"),
                format!("{}x{}", self.width, self.height),
                "image size must be positive",
            ));
        }
        for (name, v) in [("fx", self.fx), ("fy", self.fy)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(GeometryError::camera(
                    &format!("{what}.{name}"),
                    v,
                    "focal length must be finite and positive",
                ));
            }
        }
        for (name, v) in [("cx", self.cx), ("cy", self.cy)] {
            if !v.is_finite() {
                return Err(GeometryError::camera(&format!("{what}.{name}"), v, "must be finite"));
            }
        }
        for (i, v) in self.distortion.iter().enumerate() {
            if !v.is_finite() {
                return Err(GeometryError::camera(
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

    /// Inverts [`Self::distort`]; exact to ~1e-12 where an inverse exists. A point beyond the
    /// largest radius the distortion reaches (see [`Self::max_ray_radius`]) has no ray: it
    /// gets the ray at that radius in its direction, never a point outside the model's range.
    pub fn undistort_normalized(&self, xd: Vector2<f64>) -> Vector2<f64> {
        undistort(&self.distortion, xd).0
    }

    /// Largest radius of a normalised ray (x/z, y/z) that the distortion maps one to one: where
    /// the radial term `r (1 + k1 r^2 + k2 r^4 + k3 r^6)` stops growing. Beyond it (a negative
    /// k3, say) rays fold back into the picture, so they are outside the model. Infinite where
    /// the term never stops growing.
    pub fn max_ray_radius(&self) -> f64 {
        max_ray_radius(&self.distortion)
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

    /// The undistorted normalised coordinates (ray x/z, y/z) of a pixel (see
    /// [`Self::undistort_normalized`] for pixels beyond the model's range).
    pub fn undistort_pixel(&self, px: Vector2<f64>) -> Vector2<f64> {
        self.undistort_normalized(self.from_pixel(px))
    }

    /// The ray of a pixel, or `None` where no ray within [`Self::max_ray_radius`] images there.
    pub fn try_undistort_pixel(&self, px: Vector2<f64>) -> Option<Vector2<f64>> {
        let (x, exact) = undistort(&self.distortion, self.from_pixel(px));
        exact.then_some(x)
    }
}

/// OpenCV's radial-tangential model on a normalised point.
pub fn distort(d: &[f64; 5], xn: Vector2<f64>) -> Vector2<f64> {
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
pub fn distort_jacobian(d: &[f64; 5], xn: Vector2<f64>) -> nalgebra::Matrix2<f64> {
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

/// Squared ray radius (about 89.4 degrees off axis) beyond which a distortion counts as never
/// folding.
const MAX_RAY_RADIUS_SQ: f64 = 1e4;

/// See [`CameraModel::max_ray_radius`].
pub fn max_ray_radius(d: &[f64; 5]) -> f64 {
    let [k1, k2, _, _, k3] = *d;
    // d/dr of r (1 + k1 r^2 + k2 r^4 + k3 r^6), written in s = r^2.
    let slope = |s: f64| 1.0 + s * (3.0 * k1 + s * (5.0 * k2 + s * 7.0 * k3));
    let (mut lo, mut s) = (0.0, 1e-4);
    while s <= MAX_RAY_RADIUS_SQ {
        if slope(s) <= 0.0 {
            let mut hi = s;
            for _ in 0..80 {
                let mid = 0.5 * (lo + hi);
                if slope(mid) > 0.0 {
                    lo = mid;
                } else {
                    hi = mid;
                }
            }
            return lo.sqrt();
        }
        lo = s;
        s *= 1.05;
    }
    f64::INFINITY
}

/// The radius r in `[0, r_max]` whose radial image `r (1 + k1 r^2 + k2 r^4 + k3 r^6)` is `rho`
/// (the term grows there, so r is unique); `r_max` where `rho` is beyond its reach.
fn invert_radial(d: &[f64; 5], rho: f64, r_max: f64) -> f64 {
    let [k1, k2, _, _, k3] = *d;
    let g = |r: f64| {
        let s = r * r;
        r * (1.0 + s * (k1 + s * (k2 + s * k3)))
    };
    let dg = |r: f64| {
        let s = r * r;
        1.0 + s * (3.0 * k1 + s * (5.0 * k2 + s * 7.0 * k3))
    };
    let mut hi = if r_max.is_finite() {
        if g(r_max) <= rho {
            return r_max;
        }
        r_max
    } else {
        let mut h = rho.max(1.0);
        while g(h) < rho && h < 1e3 {
            h *= 2.0;
        }
        h
    };
    let mut lo = 0.0;
    // Newton, falling back to bisection whenever a step leaves the bracket.
    let mut r = rho.clamp(lo, hi);
    for _ in 0..200 {
        let f = g(r) - rho;
        if f == 0.0 {
            return r;
        }
        if f > 0.0 {
            hi = r;
        } else {
            lo = r;
        }
        let newton = r - f / dg(r);
        let next = if newton > lo && newton < hi {
            newton
        } else {
            0.5 * (lo + hi)
        };
        if (next - r).abs() <= 1e-16 * r.max(1e-12) || hi - lo <= 1e-16 * hi {
            return next;
        }
        r = next;
    }
    r
}

/// The tangential part of [`distort`] at a normalised point.
fn tangential(d: &[f64; 5], x: Vector2<f64>) -> Vector2<f64> {
    let [_, _, p1, p2, _] = *d;
    let r2 = x.x * x.x + x.y * x.y;
    Vector2::new(
        2.0 * p1 * x.x * x.y + p2 * (r2 + 2.0 * x.x * x.x),
        p1 * (r2 + 2.0 * x.y * x.y) + 2.0 * p2 * x.x * x.y,
    )
}

/// The ray whose distorted image is `xd`, never beyond [`max_ray_radius`], and whether it is
/// exact (`distort` of it gives `xd` back to 1e-9). Each step removes the tangential part and
/// inverts the radial part on its one-to-one range, so that a point with no inverse (beyond the
/// fold) lands on the fold instead of wherever an unconstrained iteration wanders.
pub fn undistort(d: &[f64; 5], xd: Vector2<f64>) -> (Vector2<f64>, bool) {
    undistort_within(d, xd, max_ray_radius(d))
}

/// [`undistort`] with the distortion's [`max_ray_radius`] given, for callers that invert many
/// points of one camera (finding the radius costs more than an inversion).
pub fn undistort_within(d: &[f64; 5], xd: Vector2<f64>, r_max: f64) -> (Vector2<f64>, bool) {
    if d.iter().all(|v| *v == 0.0) {
        return (xd, true);
    }
    let mut x = xd;
    for _ in 0..50 {
        let y = xd - tangential(d, x);
        let rho = y.norm();
        let next = if rho > 0.0 {
            y * (invert_radial(d, rho, r_max) / rho)
        } else {
            Vector2::zeros()
        };
        let moved = (next - x).norm();
        x = next;
        if moved < 1e-15 {
            break;
        }
    }
    // Newton polish, kept only while it lowers the residual inside the range.
    let mut residual = (distort(d, x) - xd).norm();
    for _ in 0..5 {
        if residual < 1e-15 {
            break;
        }
        let Some(jinv) = distort_jacobian(d, x).try_inverse() else {
            break;
        };
        let next = x - jinv * (distort(d, x) - xd);
        let r_next = (distort(d, next) - xd).norm();
        if !(next.norm() <= r_max && r_next < residual) {
            break;
        }
        x = next;
        residual = r_next;
    }
    (x, residual < 1e-9)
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
            let (back, exact) = undistort(&d, distort(&d, xn));
            assert!(exact && (back - xn).norm() < 1e-10);
        }
    }

    /// The left camera of issue 24's 1920x1080 endoscope calibration: k3 = -0.2 folds the
    /// radial term at ray radius ~1.003 (distorted ~0.875), inside the image's corners.
    #[test]
    fn beyond_the_fold_undistortion_stays_on_the_fold() {
        let mut cam = CameraModel::pinhole(1920, 1080, 1128.78, 1126.64, 913.94, 598.37);
        cam.distortion = [-0.0249, 0.1016, -0.00017, -0.00067, -0.2020];
        let r_max = cam.max_ray_radius();
        let [k1, k2, _, _, k3] = cam.distortion;
        let slope = |r: f64| 1.0 + 3.0 * k1 * r * r + 5.0 * k2 * r.powi(4) + 7.0 * k3 * r.powi(6);
        assert!((r_max - 1.003).abs() < 0.002, "{r_max}");
        assert!(slope(r_max - 1e-6) > 0.0 && slope(r_max + 1e-6) < 0.0);
        // Inside: exact inverse. The corners: no ray, the result on the fold in their direction.
        let centre = Vector2::new(900.0, 600.0);
        let ray = cam.try_undistort_pixel(centre).unwrap();
        assert!((cam.to_pixel(cam.distort(ray)) - centre).norm() < 1e-9);
        for px in [[0.0, 0.0], [1919.0, 0.0], [0.0, 1079.0], [1919.0, 1079.0]] {
            let px = Vector2::new(px[0], px[1]);
            assert!(cam.try_undistort_pixel(px).is_none(), "{px}");
            let ray = cam.undistort_pixel(px);
            assert!((ray.norm() - r_max).abs() < 0.01, "{px}: {ray}");
            let dir = cam.from_pixel(px);
            assert!(ray.normalize().dot(&dir.normalize()) > 0.999, "{px}: {ray} vs {dir}");
        }
        // Every pixel's ray stays within the range, and never jumps: neighbours stay close.
        for v in (0..1080).step_by(20) {
            let mut last: Option<Vector2<f64>> = None;
            for u in (0..1920).step_by(20) {
                let ray = cam.undistort_pixel(Vector2::new(u as f64, v as f64));
                assert!(ray.norm() <= r_max + 1e-12, "({u}, {v}): {ray}");
                if let Some(l) = last {
                    assert!((ray - l).norm() < 0.1 && ray.x > l.x, "({u}, {v}): {ray} after {l}");
                }
                last = Some(ray);
            }
        }
        // A distortion that never folds has no limit.
        let mut plain = cam.clone();
        plain.distortion = [-0.1, 0.02, 0.0, 0.0, 0.0];
        assert!(plain.max_ray_radius() > 3.0);
        plain.distortion = [0.1, 0.02, 0.0, 0.0, 0.0];
        assert!(plain.max_ray_radius().is_infinite());
    }
}
