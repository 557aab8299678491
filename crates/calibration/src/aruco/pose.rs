//! Marker pose: homography-based square PnP with the planar (flip) ambiguity resolved, refined
//! by Levenberg-Marquardt on the reprojection error through the camera's distortion.

use geometry::{nearest_rotation, so3_exp, Pose};
use nalgebra::{Matrix3, SMatrix, SVector, Vector3};
use serde::Serialize;

use super::camera::MarkerCamera;
use super::detect::MarkerDetection;
use super::imgproc::homography4;
use super::MarkerError;

/// The marker's corners in its own frame (OpenCV's convention): origin at the centre, x right,
/// y up, z out of the printed face; corners 0..3 at (-L/2, L/2), (L/2, L/2), (L/2, -L/2),
/// (-L/2, -L/2).
pub fn marker_corners_in_marker(marker_length: f64) -> [Vector3<f64>; 4] {
    let h = marker_length / 2.0;
    [
        Vector3::new(-h, h, 0.0),
        Vector3::new(h, h, 0.0),
        Vector3::new(h, -h, 0.0),
        Vector3::new(-h, -h, 0.0),
    ]
}

/// A marker's pose in the camera.
#[derive(Clone, Debug, PartialEq)]
pub struct MarkerPose {
    pub id: usize,
    /// `g_cm`: the marker frame M in the camera frame C (unit of the marker length).
    pub g_cm: Pose,
    /// RMS reprojection error of the four corners, pixels.
    pub rms_px: f64,
}

/// The JSON record of one detection: `{"id", "corners", "pose"?}` (pose only with a camera;
/// rotation row-major, position in the unit of the marker length).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MarkerRecord {
    pub id: usize,
    pub corners: [[f64; 2]; 4],
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pose: Option<geometry::PoseFile>,
}

fn residuals(pose: &Pose, obj: &[Vector3<f64>; 4], img: &[[f64; 2]; 4], cam: &MarkerCamera) -> Option<SVector<f64, 8>> {
    let mut r = SVector::<f64, 8>::zeros();
    for i in 0..4 {
        let pc = pose.transform_point(&obj[i]);
        if pc.z <= 1e-12 {
            return None;
        }
        let p = cam.project(&pc);
        r[2 * i] = p[0] - img[i][0];
        r[2 * i + 1] = p[1] - img[i][1];
    }
    Some(r)
}

fn perturb(pose: &Pose, d: &SVector<f64, 6>) -> Pose {
    let w = Vector3::new(d[0], d[1], d[2]);
    Pose::new(
        so3_exp(&w) * pose.rotation,
        pose.translation + Vector3::new(d[3], d[4], d[5]),
    )
}

/// Levenberg-Marquardt on the reprojection error; returns the refined pose and its sum of
/// squared residuals.
fn refine(init: &Pose, obj: &[Vector3<f64>; 4], img: &[[f64; 2]; 4], cam: &MarkerCamera) -> Option<(Pose, f64)> {
    let mut pose = *init;
    let mut r = residuals(&pose, obj, img, cam)?;
    let mut cost = r.norm_squared();
    let mut mu = 1e-3;
    for _ in 0..100 {
        let scale = pose.translation.norm().max(1e-9);
        let mut j = SMatrix::<f64, 8, 6>::zeros();
        for k in 0..6 {
            let h = if k < 3 { 1e-7 } else { 1e-7 * scale };
            let mut d = SVector::<f64, 6>::zeros();
            d[k] = h;
            let rp = residuals(&perturb(&pose, &d), obj, img, cam)?;
            d[k] = -h;
            let rm = residuals(&perturb(&pose, &d), obj, img, cam)?;
            j.set_column(k, &((rp - rm) / (2.0 * h)));
        }
        let jtj = j.transpose() * j;
        let g = j.transpose() * r;
        if g.amax() < 1e-14 {
            break;
        }
        let mut improved = false;
        for _ in 0..20 {
            let mut a = jtj;
            for k in 0..6 {
                a[(k, k)] += mu * jtj[(k, k)].max(1e-12);
            }
            let Some(delta) = a.cholesky().map(|c| c.solve(&(-g))) else {
                mu *= 10.0;
                continue;
            };
            let cand = perturb(&pose, &delta);
            if let Some(rc) = residuals(&cand, obj, img, cam) {
                let c = rc.norm_squared();
                if c < cost {
                    let small = cost - c < 1e-14 * (1.0 + cost) || delta.amax() < 1e-13;
                    pose = cand;
                    r = rc;
                    cost = c;
                    mu = (mu / 3.0).max(1e-12);
                    improved = true;
                    if small {
                        return Some((Pose::new(nearest_rotation(&pose.rotation), pose.translation), cost));
                    }
                    break;
                }
            }
            mu *= 10.0;
        }
        if !improved {
            break;
        }
    }
    Some((Pose::new(nearest_rotation(&pose.rotation), pose.translation), cost))
}

/// Estimates `g_cm` of a square marker of side `marker_length` from its four image corners
/// (OpenCV order). Returns the pose and the RMS reprojection error in pixels.
pub fn estimate_marker_pose(
    corners: &[[f64; 2]; 4],
    marker_length: f64,
    camera: &MarkerCamera,
) -> Result<(Pose, f64), MarkerError> {
    Ok(estimate_marker_pose_solutions(corners, marker_length, camera)?[0])
}

/// Both local minima of the planar pose problem (the marker's tilt can flip about the line of
/// sight; for small or distant markers both fit the corners about equally well), each refined,
/// best first, with their RMS reprojection errors in pixels. One entry when both starts end in
/// the same minimum.
pub fn estimate_marker_pose_solutions(
    corners: &[[f64; 2]; 4],
    marker_length: f64,
    camera: &MarkerCamera,
) -> Result<Vec<(Pose, f64)>, MarkerError> {
    if !marker_length.is_finite() || marker_length <= 0.0 {
        return Err(MarkerError::param(
            "marker_length",
            marker_length,
            "must be a positive length",
        ));
    }
    camera.validate()?;
    if let Some((i, _)) = corners
        .iter()
        .enumerate()
        .find(|(_, c)| !c[0].is_finite() || !c[1].is_finite())
    {
        return Err(MarkerError::param(
            &format!("corners[{i}]"),
            format!("{:?}", corners[i]),
            "must be finite",
        ));
    }
    let obj = marker_corners_in_marker(marker_length);
    let norm: Vec<[f64; 2]> = corners.iter().map(|c| camera.undistort(*c)).collect();
    let src = [
        [obj[0].x, obj[0].y],
        [obj[1].x, obj[1].y],
        [obj[2].x, obj[2].y],
        [obj[3].x, obj[3].y],
    ];
    let dst = [norm[0], norm[1], norm[2], norm[3]];
    let h = homography4(&src, &dst).ok_or_else(|| MarkerError::Insufficient("degenerate marker corners".into()))?;
    let (h1, h2, h3) = (
        h.column(0).into_owned(),
        h.column(1).into_owned(),
        h.column(2).into_owned(),
    );
    let mut lambda = 2.0 / (h1.norm() + h2.norm());
    if h3.z * lambda < 0.0 {
        lambda = -lambda;
    }
    let (r1, r2, t) = (h1 * lambda, h2 * lambda, h3 * lambda);
    let r3 = r1.cross(&r2);
    let rot = nearest_rotation(&Matrix3::from_columns(&[r1, r2, r3]));
    let first = Pose::new(rot, t);
    // The other local minimum of the planar problem: the marker's normal reflected about the
    // line of sight to its centre.
    let n = rot * Vector3::z();
    let v = -t.normalize();
    let n2 = 2.0 * n.dot(&v) * v - n;
    let axis = n.cross(&n2);
    let second = if axis.norm() > 1e-9 {
        let angle = n.dot(&n2).clamp(-1.0, 1.0).acos();
        Some(Pose::new(so3_exp(&(axis.normalize() * angle)) * rot, t))
    } else {
        None
    };
    let mut solutions: Vec<(Pose, f64)> = Vec::new();
    for init in std::iter::once(first).chain(second) {
        if let Some((p, c)) = refine(&init, &obj, corners, camera) {
            let rms = (c / 4.0).sqrt();
            // Both starts may fall into the same minimum.
            let same = solutions.iter().any(|(q, _)| {
                geometry::rotation_angle_between(&q.rotation, &p.rotation) < 1e-6
                    && (q.translation - p.translation).norm() < 1e-9 * (1.0 + p.translation.norm())
            });
            if !same {
                solutions.push((p, rms));
            }
        }
    }
    if solutions.is_empty() {
        return Err(MarkerError::Insufficient(
            "marker pose did not converge (corners behind the camera?)".into(),
        ));
    }
    solutions.sort_by(|a, b| a.1.total_cmp(&b.1));
    Ok(solutions)
}

/// Poses of all detections (markers of side `marker_length`).
pub fn estimate_poses(
    detections: &[MarkerDetection],
    marker_length: f64,
    camera: &MarkerCamera,
) -> Result<Vec<MarkerPose>, MarkerError> {
    detections
        .iter()
        .map(|d| {
            estimate_marker_pose(&d.corners, marker_length, camera).map(|(g_cm, rms_px)| MarkerPose {
                id: d.id,
                g_cm,
                rms_px,
            })
        })
        .collect()
}

/// The JSON records of detections, with poses when a camera and marker length are given.
pub fn marker_records(
    detections: &[MarkerDetection],
    camera: Option<(&MarkerCamera, f64)>,
) -> Result<Vec<MarkerRecord>, MarkerError> {
    detections
        .iter()
        .map(|d| {
            let pose = match camera {
                Some((cam, len)) => Some(geometry::PoseFile::from(estimate_marker_pose(&d.corners, len, cam)?.0)),
                None => None,
            };
            Ok(MarkerRecord {
                id: d.id,
                corners: d.corners,
                pose,
            })
        })
        .collect()
}

/// What `dissect markers detect` prints: detects the markers of `dictionary` in `image` and,
/// given a camera and the marker side length, their poses (the camera's distortion is then also
/// used by the corner refinement).
pub fn detect_records(
    image: &imaging::GrayImage,
    dictionary: &super::Dictionary,
    params: &super::DetectorParams,
    camera: Option<(&MarkerCamera, f64)>,
) -> Result<Vec<MarkerRecord>, MarkerError> {
    if let Some((_, len)) = camera {
        if !len.is_finite() || len <= 0.0 {
            return Err(MarkerError::param("marker_length", len, "must be a positive length"));
        }
    }
    let found = super::detect_markers_with_camera(image, dictionary, params, camera.map(|c| c.0))?;
    marker_records(&found, camera)
}
