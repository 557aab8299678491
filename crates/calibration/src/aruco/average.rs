//! Averaging a marker's pose over several frames (the seed paper averages 10 frames per robot
//! configuration): positions by mean, rotations by chordal mean, with outlier rejection.

use geometry::rotation_angle_between;
use geometry::{nearest_rotation, Pose};
use nalgebra::{Matrix3, Vector3};

use super::pose::MarkerPose;
use super::MarkerError;

/// Outlier rejection settings.
#[derive(Clone, Debug, PartialEq)]
pub struct AverageOptions {
    /// A sample is an outlier when its distance (or angle) from the robust centre exceeds this
    /// many times the median distance (angle), plus the floors below.
    pub outlier_factor: f64,
    /// Distances below this are never outliers, metres (unit of the poses).
    pub min_translation_tolerance: f64,
    /// Angles below this are never outliers, radians.
    pub min_angle_tolerance_rad: f64,
}

impl Default for AverageOptions {
    fn default() -> Self {
        AverageOptions {
            outlier_factor: 3.0,
            min_translation_tolerance: 1e-4,
            min_angle_tolerance_rad: 2e-3,
        }
    }
}

/// An averaged pose and how much the samples spread.
#[derive(Clone, Debug, PartialEq)]
pub struct AveragedPose {
    pub pose: Pose,
    /// Indices of the samples kept.
    pub inliers: Vec<usize>,
    /// RMS distance of the kept positions from the mean (unit of the poses).
    pub position_rms: f64,
    /// RMS angle of the kept rotations from the mean, radians.
    pub angle_rms_rad: f64,
}

fn chordal_mean(rots: &[&Matrix3<f64>]) -> Matrix3<f64> {
    let sum = rots.iter().fold(Matrix3::zeros(), |acc, r| acc + **r);
    nearest_rotation(&(sum / rots.len() as f64))
}

/// Averages poses: mean position and chordal mean rotation of the samples that lie within the
/// outlier bounds of the robust centre (component-wise median position, chordal mean rotation
/// of the samples nearest it).
pub fn average_poses(poses: &[Pose], options: &AverageOptions) -> Result<AveragedPose, MarkerError> {
    if poses.is_empty() {
        return Err(MarkerError::Insufficient("no poses to average".into()));
    }
    for (name, v) in [
        ("outlier_factor", options.outlier_factor),
        ("min_translation_tolerance", options.min_translation_tolerance),
        ("min_angle_tolerance_rad", options.min_angle_tolerance_rad),
    ] {
        if !v.is_finite() || v < 0.0 {
            return Err(MarkerError::param(name, v, "must be a non-negative number"));
        }
    }
    if let Some(i) = poses
        .iter()
        .position(|p| !p.translation.iter().chain(p.rotation.iter()).all(|v| v.is_finite()))
    {
        return Err(MarkerError::param(
            &format!("poses[{i}]"),
            "non-finite",
            "must be finite",
        ));
    }
    // Robust centre.
    let med = Vector3::new(
        geometry::median(&mut poses.iter().map(|p| p.translation.x).collect::<Vec<_>>()),
        geometry::median(&mut poses.iter().map(|p| p.translation.y).collect::<Vec<_>>()),
        geometry::median(&mut poses.iter().map(|p| p.translation.z).collect::<Vec<_>>()),
    );
    let dist: Vec<f64> = poses.iter().map(|p| (p.translation - med).norm()).collect();
    let md = geometry::median(&mut dist.clone());
    let near: Vec<&Matrix3<f64>> = poses
        .iter()
        .zip(&dist)
        .filter(|(_, d)| **d <= md)
        .map(|(p, _)| &p.rotation)
        .collect();
    let mut r0 = chordal_mean(&near);
    // Rotation centre from the samples with the smaller angles (a chordal median step).
    let ang: Vec<f64> = poses.iter().map(|p| rotation_angle_between(&p.rotation, &r0)).collect();
    let ma = geometry::median(&mut ang.clone());
    let close: Vec<&Matrix3<f64>> = poses
        .iter()
        .zip(&ang)
        .filter(|(_, a)| **a <= ma)
        .map(|(p, _)| &p.rotation)
        .collect();
    r0 = chordal_mean(&close);
    let ang: Vec<f64> = poses.iter().map(|p| rotation_angle_between(&p.rotation, &r0)).collect();
    let ma = geometry::median(&mut ang.clone());
    let t_cut = options.outlier_factor * md + options.min_translation_tolerance;
    let a_cut = options.outlier_factor * ma + options.min_angle_tolerance_rad;
    let inliers: Vec<usize> = (0..poses.len())
        .filter(|&i| dist[i] <= t_cut && ang[i] <= a_cut)
        .collect();
    if inliers.is_empty() {
        return Err(MarkerError::Insufficient(
            "every pose was rejected as an outlier".into(),
        ));
    }
    let n = inliers.len() as f64;
    let mean = inliers
        .iter()
        .fold(Vector3::zeros(), |acc, &i| acc + poses[i].translation)
        / n;
    let rot = chordal_mean(&inliers.iter().map(|&i| &poses[i].rotation).collect::<Vec<_>>());
    let position_rms = (inliers
        .iter()
        .map(|&i| (poses[i].translation - mean).norm_squared())
        .sum::<f64>()
        / n)
        .sqrt();
    let angle_rms_rad = (inliers
        .iter()
        .map(|&i| rotation_angle_between(&poses[i].rotation, &rot).powi(2))
        .sum::<f64>()
        / n)
        .sqrt();
    Ok(AveragedPose {
        pose: Pose::new(rot, mean),
        inliers,
        position_rms,
        angle_rms_rad,
    })
}

/// Averages the pose of marker `id` over frames (each frame: the marker poses seen in it);
/// frames where the marker is missing are skipped. `inliers` index the frames.
pub fn average_marker_over_frames(
    frames: &[Vec<MarkerPose>],
    id: usize,
    options: &AverageOptions,
) -> Result<AveragedPose, MarkerError> {
    let mut poses = Vec::new();
    let mut frame_of = Vec::new();
    for (f, frame) in frames.iter().enumerate() {
        if let Some(mp) = frame.iter().find(|m| m.id == id) {
            poses.push(mp.g_cm);
            frame_of.push(f);
        }
    }
    if poses.is_empty() {
        return Err(MarkerError::Insufficient(format!(
            "marker {id} was seen in none of the {} frames",
            frames.len()
        )));
    }
    let mut avg = average_poses(&poses, options)?;
    avg.inliers = avg.inliers.iter().map(|&i| frame_of[i]).collect();
    Ok(avg)
}

/// Averages every marker seen in at least `min_frames` of the frames, in id order; `inliers`
/// index the frames.
pub fn average_markers_over_frames(
    frames: &[Vec<MarkerPose>],
    min_frames: usize,
    options: &AverageOptions,
) -> Result<Vec<(usize, AveragedPose)>, MarkerError> {
    let mut ids: Vec<usize> = frames.iter().flat_map(|f| f.iter().map(|m| m.id)).collect();
    ids.sort_unstable();
    ids.dedup();
    let mut out = Vec::new();
    for id in ids {
        let seen = frames.iter().filter(|f| f.iter().any(|m| m.id == id)).count();
        if seen >= min_frames.max(1) {
            out.push((id, average_marker_over_frames(frames, id, options)?));
        }
    }
    Ok(out)
}
