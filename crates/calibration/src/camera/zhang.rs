//! Single-camera calibration by Zhang's method: a homography per view (normalised DLT),
//! closed-form intrinsics from the homographies, board poses from the homographies, then
//! Levenberg-Marquardt over intrinsics, distortion (k1 k2 p1 p2 k3) and all poses.

use geometry::{nearest_rotation, so3_exp, so3_log, Pose};
use nalgebra::{DMatrix, Matrix3, Vector2, Vector3};
use serde::{Deserialize, Serialize};

use super::lm::{self, Problem};
use super::model::{distort, CameraModel};
use super::CameraError;

/// Options of the calibration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CalibrationOptions {
    /// Levenberg-Marquardt iteration limit (default 100).
    pub max_iterations: usize,
    /// Keep k3 at zero (default false: all five coefficients are estimated, as OpenCV does).
    pub fix_k3: bool,
    /// Keep p1, p2 at zero (default false).
    pub fix_tangential: bool,
    /// Outlier views: a view (stereo: a pair) whose RMS reprojection error exceeds
    /// `outlier_median_factor` times the median view RMS and `outlier_min_rms_px` is dropped
    /// and the calibration rerun (default 3.0; `None` keeps all views).
    pub outlier_median_factor: Option<f64>,
    /// Views below this RMS are never outliers (default 1.0 px).
    pub outlier_min_rms_px: f64,
    /// Views always dropped above this RMS (px), if set (default none).
    pub max_view_rms_px: Option<f64>,
    /// Fewest views a calibration accepts (default 3).
    pub min_views: usize,
}

impl Default for CalibrationOptions {
    fn default() -> Self {
        CalibrationOptions {
            max_iterations: 100,
            fix_k3: false,
            fix_tangential: false,
            outlier_median_factor: Some(3.0),
            outlier_min_rms_px: 1.0,
            max_view_rms_px: None,
            min_views: 3,
        }
    }
}

impl CalibrationOptions {
    pub fn validate(&self) -> Result<(), CameraError> {
        if self.max_iterations == 0 {
            return Err(CameraError::bad("max_iterations", 0, "must be at least 1"));
        }
        if let Some(f) = self.outlier_median_factor {
            if !(f.is_finite() && f > 1.0) {
                return Err(CameraError::bad(
                    "outlier_median_factor",
                    f,
                    "must be finite and above 1",
                ));
            }
        }
        if !(self.outlier_min_rms_px.is_finite() && self.outlier_min_rms_px >= 0.0) {
            return Err(CameraError::bad(
                "outlier_min_rms_px",
                self.outlier_min_rms_px,
                "must be finite and not negative",
            ));
        }
        if let Some(m) = self.max_view_rms_px {
            if !(m.is_finite() && m > 0.0) {
                return Err(CameraError::bad("max_view_rms_px", m, "must be finite and positive"));
            }
        }
        if self.min_views < 3 {
            return Err(CameraError::bad(
                "min_views",
                self.min_views,
                "Zhang's method needs at least 3 views",
            ));
        }
        Ok(())
    }
}

/// Result of calibrating one camera.
#[derive(Clone, Debug)]
pub struct CameraCalibration {
    pub camera: CameraModel,
    /// `g_cb` per used view: the board frame expressed in the camera frame.
    pub poses: Vec<Pose>,
    /// Indices (into the input views) of the views used, in order.
    pub views_used: Vec<usize>,
    /// RMS reprojection error of each used view (px).
    pub per_view_rms_px: Vec<f64>,
    /// Overall RMS reprojection error: sqrt(mean squared 2D error) over all corners (px).
    pub rms_px: f64,
}

pub(crate) fn pose_to_params(g: &Pose) -> [f64; 6] {
    let r = so3_log(&g.rotation);
    [r.x, r.y, r.z, g.translation.x, g.translation.y, g.translation.z]
}

pub(crate) fn params_to_pose(l: &[f64; 6]) -> Pose {
    Pose::new(so3_exp(&Vector3::new(l[0], l[1], l[2])), Vector3::new(l[3], l[4], l[5]))
}

/// Homography `x_img ~ H [X, Y, 1]` from at least 4 correspondences (normalised DLT).
pub fn homography(plane: &[Vector2<f64>], image: &[Vector2<f64>]) -> Option<Matrix3<f64>> {
    if plane.len() != image.len() || plane.len() < 4 {
        return None;
    }
    let norm = |pts: &[Vector2<f64>]| -> Matrix3<f64> {
        let n = pts.len() as f64;
        let c = pts.iter().fold(Vector2::zeros(), |a, p| a + p) / n;
        let d = pts.iter().map(|p| (p - c).norm()).sum::<f64>() / n;
        let s = if d > 1e-12 { std::f64::consts::SQRT_2 / d } else { 1.0 };
        Matrix3::new(s, 0.0, -s * c.x, 0.0, s, -s * c.y, 0.0, 0.0, 1.0)
    };
    let (tp, ti) = (norm(plane), norm(image));
    let mut a = DMatrix::<f64>::zeros(2 * plane.len(), 9);
    for (k, (p, q)) in plane.iter().zip(image).enumerate() {
        let p = tp * Vector3::new(p.x, p.y, 1.0);
        let q = ti * Vector3::new(q.x, q.y, 1.0);
        let (x, y) = (p.x / p.z, p.y / p.z);
        let (u, v) = (q.x / q.z, q.y / q.z);
        let r0 = [-x, -y, -1.0, 0.0, 0.0, 0.0, u * x, u * y, u];
        let r1 = [0.0, 0.0, 0.0, -x, -y, -1.0, v * x, v * y, v];
        for c in 0..9 {
            a[(2 * k, c)] = r0[c];
            a[(2 * k + 1, c)] = r1[c];
        }
    }
    let h = smallest_right_singular_vector(&a)?;
    let hn = Matrix3::new(h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], h[8]);
    let hm = ti.try_inverse()? * hn * tp;
    let s = hm[(2, 2)];
    if s.abs() < 1e-15 || !hm.iter().all(|v| v.is_finite()) {
        return None;
    }
    Some(hm / s)
}

fn smallest_right_singular_vector(a: &DMatrix<f64>) -> Option<Vec<f64>> {
    // Eigenvector of A^T A with the smallest eigenvalue (A is tall and small).
    let ata = a.transpose() * a;
    let eig = ata.symmetric_eigen();
    let (imin, _) = eig.eigenvalues.iter().enumerate().min_by(|x, y| x.1.total_cmp(y.1))?;
    Some(eig.eigenvectors.column(imin).iter().copied().collect())
}

/// Closed-form intrinsics (zero skew) from homographies, Zhang (2000) section 3.1; the pixel
/// frame is normalised first for conditioning. Falls back to a principal point at the image
/// centre (solving for the focal lengths only) when the full solution is not valid.
pub fn closed_form_intrinsics(homographies: &[Matrix3<f64>], width: u32, height: u32) -> Option<(f64, f64, f64, f64)> {
    let s = 2.0 / (width.max(height) as f64);
    let (w2, h2) = (width as f64 / 2.0, height as f64 / 2.0);
    let n = Matrix3::new(s, 0.0, -s * w2, 0.0, s, -s * h2, 0.0, 0.0, 1.0);
    let hs: Vec<Matrix3<f64>> = homographies.iter().map(|h| n * h).collect();
    let v = |h: &Matrix3<f64>, i: usize, j: usize| -> [f64; 6] {
        let (hi, hj) = (h.column(i), h.column(j));
        [
            hi[0] * hj[0],
            hi[0] * hj[1] + hi[1] * hj[0],
            hi[1] * hj[1],
            hi[2] * hj[0] + hi[0] * hj[2],
            hi[2] * hj[1] + hi[1] * hj[2],
            hi[2] * hj[2],
        ]
    };
    let full = (|| {
        if hs.len() < 3 {
            return None;
        }
        let mut a = DMatrix::<f64>::zeros(2 * hs.len() + 1, 6);
        for (k, h) in hs.iter().enumerate() {
            let v12 = v(h, 0, 1);
            let v11 = v(h, 0, 0);
            let v22 = v(h, 1, 1);
            for c in 0..6 {
                a[(2 * k, c)] = v12[c];
                a[(2 * k + 1, c)] = v11[c] - v22[c];
            }
        }
        // Zero skew: B12 = 0.
        a[(2 * hs.len(), 1)] = 1.0;
        let b = smallest_right_singular_vector(&a)?;
        let (b11, b12, b22, b13, b23, b33) = (b[0], b[1], b[2], b[3], b[4], b[5]);
        let den = b11 * b22 - b12 * b12;
        let v0 = (b12 * b13 - b11 * b23) / den;
        let lambda = b33 - (b13 * b13 + v0 * (b12 * b13 - b11 * b23)) / b11;
        let alpha = (lambda / b11).sqrt();
        let beta = (lambda * b11 / den).sqrt();
        let u0 = -b13 * alpha * alpha / lambda;
        let ok = [alpha, beta, u0, v0].iter().all(|x| x.is_finite()) && alpha > 0.0 && beta > 0.0;
        ok.then_some((alpha, beta, u0, v0))
    })();
    let (fx, fy, cx, cy) = match full {
        Some(k) if k.2.abs() < 1.0 && k.3.abs() < 1.0 => k,
        _ => {
            // Principal point at the centre: h^T diag(1/fx^2, 1/fy^2, 1) h' constraints are
            // linear in (1/fx^2, 1/fy^2).
            let mut a = DMatrix::<f64>::zeros(2 * hs.len(), 2);
            let mut b = nalgebra::DVector::<f64>::zeros(2 * hs.len());
            for (k, h) in hs.iter().enumerate() {
                let (h1, h2) = (h.column(0), h.column(1));
                a[(2 * k, 0)] = h1[0] * h2[0];
                a[(2 * k, 1)] = h1[1] * h2[1];
                b[2 * k] = -h1[2] * h2[2];
                a[(2 * k + 1, 0)] = h1[0] * h1[0] - h2[0] * h2[0];
                a[(2 * k + 1, 1)] = h1[1] * h1[1] - h2[1] * h2[1];
                b[2 * k + 1] = -(h1[2] * h1[2] - h2[2] * h2[2]);
            }
            let x = (a.transpose() * &a).try_inverse()? * a.transpose() * b;
            if !(x[0] > 0.0 && x[1] > 0.0) {
                return None;
            }
            (1.0 / x[0].sqrt(), 1.0 / x[1].sqrt(), 0.0, 0.0)
        }
    };
    Some((fx / s, fy / s, cx / s + w2, cy / s + h2))
}

/// Board pose `g_cb` from a homography and the camera matrix (Zhang section 3.1), its rotation
/// made orthonormal.
pub fn pose_from_homography(k: &Matrix3<f64>, h: &Matrix3<f64>) -> Option<Pose> {
    let kinv = k.try_inverse()?;
    let m = kinv * h;
    let (c1, c2, c3) = (m.column(0), m.column(1), m.column(2));
    let mut lambda = 2.0 / (c1.norm() + c2.norm());
    if c3.z * lambda < 0.0 {
        lambda = -lambda;
    }
    let r1 = c1 * lambda;
    let r2 = c2 * lambda;
    let r3 = r1.cross(&r2);
    let r = nearest_rotation(&Matrix3::from_columns(&[r1, r2, r3]));
    let t = c3 * lambda;
    (r.iter().all(|v| v.is_finite()) && t.iter().all(|v| v.is_finite()))
        .then(|| Pose::new(r, Vector3::new(t.x, t.y, t.z)))
}

/// The camera of global parameters `[fx, fy, cx, cy, k1, k2, p1, p2, k3]`.
fn camera_of(g: &[f64], width: u32, height: u32) -> CameraModel {
    CameraModel {
        width,
        height,
        fx: g[0],
        fy: g[1],
        cx: g[2],
        cy: g[3],
        distortion: [g[4], g[5], g[6], g[7], g[8]],
    }
}

/// Reprojection residuals (predicted minus observed, x then y) of board points seen from a
/// pose by a camera given as `[fx, fy, cx, cy]` and distortion.
pub(crate) fn push_residuals(
    out: &mut Vec<f64>,
    k: &[f64],
    d: &[f64; 5],
    rot: &Matrix3<f64>,
    t: &Vector3<f64>,
    object: &[Vector3<f64>],
    image: &[Vector2<f64>],
) {
    for (x, u) in object.iter().zip(image) {
        let p = rot * x + t;
        let xn = Vector2::new(p.x / p.z, p.y / p.z);
        let xd = distort(d, xn);
        out.push(k[0] * xd.x + k[2] - u.x);
        out.push(k[1] * xd.y + k[3] - u.y);
    }
}

/// Calibrates one camera from corner detections: `views[i]` holds the image points of board
/// view `i` in the order of `object` (the board's points, see
/// [`super::BoardSize::object_points`]). Views with outliers are dropped as the options say.
pub fn calibrate_camera(
    object: &[Vector3<f64>],
    views: &[Vec<Vector2<f64>>],
    width: u32,
    height: u32,
    options: &CalibrationOptions,
) -> Result<CameraCalibration, CameraError> {
    options.validate()?;
    let mut used: Vec<usize> = (0..views.len()).collect();
    loop {
        let cal = calibrate_views(object, views, &used, width, height, options)?;
        let drop = outlier_positions(&cal.per_view_rms_px, options);
        if drop.is_empty() || used.len() - drop.len() < options.min_views {
            return Ok(cal);
        }
        used = used
            .iter()
            .enumerate()
            .filter(|(pos, _)| !drop.contains(pos))
            .map(|(_, v)| *v)
            .collect();
    }
}

/// Positions (into `rms`) of the views the options call outliers.
pub(crate) fn outlier_positions(rms: &[f64], options: &CalibrationOptions) -> Vec<usize> {
    let mut sorted = rms.to_vec();
    sorted.sort_by(f64::total_cmp);
    let median = if sorted.is_empty() {
        0.0
    } else {
        sorted[sorted.len() / 2]
    };
    rms.iter()
        .enumerate()
        .filter(|(_, e)| {
            let rel = options
                .outlier_median_factor
                .is_some_and(|f| **e > f * median && **e > options.outlier_min_rms_px);
            let abs = options.max_view_rms_px.is_some_and(|m| **e > m);
            rel || abs
        })
        .map(|(i, _)| i)
        .collect()
}

pub(crate) fn check_views(object: &[Vector3<f64>], views: &[Vec<Vector2<f64>>], what: &str) -> Result<(), CameraError> {
    if object.len() < 4 {
        return Err(CameraError::bad(
            "board points",
            object.len(),
            "at least 4 board points are needed",
        ));
    }
    for (i, v) in views.iter().enumerate() {
        if v.len() != object.len() {
            return Err(CameraError::bad(
                &format!("{what} view {i}"),
                v.len(),
                format!("expected {} corners, one per board point", object.len()),
            ));
        }
        if v.iter().any(|p| !(p.x.is_finite() && p.y.is_finite())) {
            return Err(CameraError::bad(
                &format!("{what} view {i}"),
                "non-finite",
                "corner positions must be finite",
            ));
        }
    }
    if object
        .iter()
        .any(|p| p.z != 0.0 || !p.x.is_finite() || !p.y.is_finite())
    {
        return Err(CameraError::bad(
            "board points",
            "z != 0",
            "board points must be finite and planar (z = 0)",
        ));
    }
    Ok(())
}

fn calibrate_views(
    object: &[Vector3<f64>],
    views: &[Vec<Vector2<f64>>],
    used: &[usize],
    width: u32,
    height: u32,
    options: &CalibrationOptions,
) -> Result<CameraCalibration, CameraError> {
    check_views(object, views, "camera")?;
    if width == 0 || height == 0 {
        return Err(CameraError::bad(
            "image size",
            format!("{width}x{height}"),
            "must be positive",
        ));
    }
    if used.len() < options.min_views {
        return Err(CameraError::TooFewViews {
            needed: options.min_views,
            got: used.len(),
            message: "Zhang's method needs several board views".into(),
        });
    }
    let plane: Vec<Vector2<f64>> = object.iter().map(|p| Vector2::new(p.x, p.y)).collect();
    let mut hs = Vec::with_capacity(used.len());
    for &v in used {
        let h = homography(&plane, &views[v])
            .ok_or_else(|| CameraError::Numerical(format!("view {v}: homography is degenerate")))?;
        hs.push(h);
    }
    let (fx, fy, cx, cy) = closed_form_intrinsics(&hs, width, height).ok_or_else(|| {
        CameraError::Numerical("closed-form intrinsics failed (too few distinct board tilts?)".into())
    })?;
    let k = Matrix3::new(fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0);
    let mut locals = Vec::with_capacity(used.len());
    for (h, v) in hs.iter().zip(used) {
        let g = pose_from_homography(&k, h)
            .ok_or_else(|| CameraError::Numerical(format!("view {v}: no pose from homography")))?;
        locals.push(pose_to_params(&g));
    }
    let mut global = vec![fx, fy, cx, cy, 0.0, 0.0, 0.0, 0.0, 0.0];
    let residuals = |v: usize, g: &[f64], l: &[f64; 6], out: &mut Vec<f64>| {
        out.clear();
        let rot = so3_exp(&Vector3::new(l[0], l[1], l[2]));
        let t = Vector3::new(l[3], l[4], l[5]);
        let d = [g[4], g[5], g[6], g[7], g[8]];
        push_residuals(out, &g[0..4], &d, &rot, &t, object, &views[used[v]]);
    };
    // First poses and focal lengths without distortion, then everything.
    let mut free = vec![true, true, true, true, false, false, false, false, false];
    let p0 = Problem {
        global_free: free.clone(),
        residuals: &residuals,
    };
    lm::solve(&p0, &mut global, &mut locals, 20)?;
    free[4] = true;
    free[5] = true;
    free[6] = !options.fix_tangential;
    free[7] = !options.fix_tangential;
    free[8] = !options.fix_k3;
    let p = Problem {
        global_free: free,
        residuals: &residuals,
    };
    let sol = lm::solve(&p, &mut global, &mut locals, options.max_iterations)?;
    let camera = camera_of(&global, width, height);
    camera.validate("calibrated camera")?;
    let mut per_view = Vec::with_capacity(used.len());
    let mut r = Vec::new();
    for (v, l) in locals.iter().enumerate() {
        residuals(v, &global, l, &mut r);
        per_view.push((r.iter().map(|x| x * x).sum::<f64>() / object.len() as f64).sqrt());
    }
    let rms = (sol.sum_sq / (object.len() * used.len()) as f64).sqrt();
    Ok(CameraCalibration {
        camera,
        poses: locals.iter().map(params_to_pose).collect(),
        views_used: used.to_vec(),
        per_view_rms_px: per_view,
        rms_px: rms,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::BoardSize;

    fn synthetic() -> (CameraModel, Vec<Vector3<f64>>, Vec<Pose>) {
        let mut cam = CameraModel::pinhole(640, 480, 520.0, 523.0, 330.0, 236.0);
        cam.distortion = [-0.25, 0.08, 0.0012, -0.0007, -0.01];
        let object = BoardSize::new(9, 6).unwrap().object_points(0.025);
        let mut poses = Vec::new();
        for k in 0..8 {
            let a = k as f64;
            let w = Vector3::new(0.35 * (a * 0.9).sin(), 0.4 * (a * 1.3).cos(), 0.2 * (a * 0.7).sin());
            let rot = so3_exp(&w);
            // Centre the board in front of the camera at 0.3-0.4 m.
            let centre = Vector3::new(0.1, 0.0625, 0.0);
            let t = Vector3::new(0.02 * a.sin(), -0.015 * a.cos(), 0.3 + 0.015 * a) - rot * centre;
            poses.push(Pose::new(rot, t));
        }
        (cam, object, poses)
    }

    #[test]
    fn recovers_a_synthetic_camera_exactly() {
        let (cam, object, poses) = synthetic();
        let views: Vec<Vec<Vector2<f64>>> = poses
            .iter()
            .map(|g| {
                object
                    .iter()
                    .map(|p| cam.project(&g.transform_point(p)).unwrap())
                    .collect()
            })
            .collect();
        let cal = calibrate_camera(&object, &views, 640, 480, &CalibrationOptions::default()).unwrap();
        assert!(cal.rms_px < 1e-6, "{}", cal.rms_px);
        let c = &cal.camera;
        assert!((c.fx - cam.fx).abs() < 1e-4 && (c.fy - cam.fy).abs() < 1e-4, "{c:?}");
        assert!((c.cx - cam.cx).abs() < 1e-4 && (c.cy - cam.cy).abs() < 1e-4, "{c:?}");
        for (a, b) in c.distortion.iter().zip(&cam.distortion) {
            assert!((a - b).abs() < 1e-5, "{:?}", c.distortion);
        }
        for (g, h) in cal.poses.iter().zip(&poses) {
            assert!((g.translation - h.translation).norm() < 1e-7);
        }
    }

    #[test]
    fn homography_maps_plane_points() {
        let h = Matrix3::new(1.2, 0.1, 30.0, -0.05, 0.9, 12.0, 1e-4, 2e-4, 1.0);
        let plane: Vec<Vector2<f64>> = (0..20)
            .map(|k| Vector2::new((k % 5) as f64 * 10.0, (k / 5) as f64 * 10.0))
            .collect();
        let image: Vec<Vector2<f64>> = plane
            .iter()
            .map(|p| {
                let q = h * Vector3::new(p.x, p.y, 1.0);
                Vector2::new(q.x / q.z, q.y / q.z)
            })
            .collect();
        let est = homography(&plane, &image).unwrap();
        assert!((est - h).amax() < 1e-8, "{est}");
        assert!(homography(&plane[..3], &image[..3]).is_none());
    }

    #[test]
    fn noisy_view_is_rejected_as_an_outlier() {
        let (cam, object, poses) = synthetic();
        let mut views: Vec<Vec<Vector2<f64>>> = poses
            .iter()
            .map(|g| {
                object
                    .iter()
                    .map(|p| cam.project(&g.transform_point(p)).unwrap())
                    .collect()
            })
            .collect();
        // Small deterministic noise everywhere, large errors in view 5.
        for (v, view) in views.iter_mut().enumerate() {
            for (k, p) in view.iter_mut().enumerate() {
                let s = if v == 5 { 6.0 } else { 0.2 };
                p.x += s * ((k * 7 + v * 3) as f64).sin();
                p.y += s * ((k * 5 + v * 11) as f64).cos();
            }
        }
        let cal = calibrate_camera(&object, &views, 640, 480, &CalibrationOptions::default()).unwrap();
        assert_eq!(cal.views_used, vec![0, 1, 2, 3, 4, 6, 7]);
        assert!(cal.rms_px < 0.3, "{}", cal.rms_px);
    }
}
