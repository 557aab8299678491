//! Camera-to-arm registration: the rigid pose `g_rc` that best maps tip positions seen by the
//! camera (frame C) onto the same tips from the arm model's forward kinematics (PSM base R).
//!
//! Closed form (Kabsch/Horn): centre both point sets, take the SVD of their cross-covariance,
//! and correct a reflection if the determinant asks for one. The residual is reported because
//! it is the honest measure of how wrong the arm model is over the poses used (plus the
//! camera's triangulation noise): a nominal dVRK model leaves millimetres.

use geometry::Pose;
use nalgebra::{Matrix3, Vector3};

use crate::error::check_finite;
use crate::ControlError;

/// Below this ratio of the second to the first singular value of the centred points, the set
/// counts as collinear (the rotation about the line is then undetermined).
const COLLINEAR_RATIO: f64 = 1e-6;

/// A fitted registration and how well it fits.
#[derive(Clone, Debug, PartialEq)]
pub struct Registration {
    /// The left rectified camera in the PSM base: `p_r = g_rc * p_c`.
    pub g_rc: Pose,
    /// Root-mean-square distance between `g_rc * p_c` and `p_r` over the points, metres.
    pub rms_m: f64,
    /// Largest such distance, metres.
    pub max_m: f64,
    /// Per point, in the order given, metres.
    pub residuals_m: Vec<f64>,
}

/// Fits `g_rc` to pairs (`points_c[i]`, `points_r[i]`): the tip seen by the camera and the
/// tip from the arm model at the same pose. Needs at least 3 pairs not all on one line.
pub fn register_camera_to_arm(
    points_c: &[Vector3<f64>],
    points_r: &[Vector3<f64>],
) -> Result<Registration, ControlError> {
    let bad = |reason: String| ControlError::Registration { reason };
    if points_c.len() != points_r.len() {
        return Err(bad(format!(
            "{} camera points but {} arm points; they must pair up",
            points_c.len(),
            points_r.len()
        )));
    }
    if points_c.len() < 3 {
        return Err(bad(format!(
            "{} point pairs; at least 3 non-collinear ones are needed",
            points_c.len()
        )));
    }
    for (i, (c, r)) in points_c.iter().zip(points_r).enumerate() {
        check_finite(&format!("points_c[{i}]"), c)?;
        check_finite(&format!("points_r[{i}]"), r)?;
    }
    let n = points_c.len() as f64;
    let mean_c = points_c.iter().sum::<Vector3<f64>>() / n;
    let mean_r = points_r.iter().sum::<Vector3<f64>>() / n;
    for (name, points, mean) in [("camera", points_c, mean_c), ("arm", points_r, mean_r)] {
        let scatter: Matrix3<f64> = points.iter().map(|p| (p - mean) * (p - mean).transpose()).sum();
        let s = scatter.symmetric_eigenvalues();
        let mut s: Vec<f64> = s.iter().map(|v| v.max(0.0).sqrt()).collect();
        s.sort_by(|a, b| b.total_cmp(a));
        if s[0] <= 0.0 || s[1] < COLLINEAR_RATIO * s[0] {
            return Err(bad(format!(
                "the {name} points are collinear (spread {:.3e} m along the line, {:.3e} m across); \
                 move the arm to poses off one line",
                s[0] / n.sqrt(),
                s[1] / n.sqrt()
            )));
        }
    }
    let h: Matrix3<f64> = points_c
        .iter()
        .zip(points_r)
        .map(|(c, r)| (c - mean_c) * (r - mean_r).transpose())
        .sum();
    let svd = h.svd(true, true);
    let (u, v_t) = match (svd.u, svd.v_t) {
        (Some(u), Some(v_t)) => (u, v_t),
        _ => return Err(bad("the SVD of the cross-covariance failed".into())),
    };
    let v = v_t.transpose();
    let d = (v * u.transpose()).determinant().signum();
    let rotation = v * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * u.transpose();
    let translation = mean_r - rotation * mean_c;
    let g_rc = Pose::new(rotation, translation);
    let residuals_m: Vec<f64> = points_c
        .iter()
        .zip(points_r)
        .map(|(c, r)| (g_rc.transform_point(c) - r).norm())
        .collect();
    let rms_m = (residuals_m.iter().map(|e| e * e).sum::<f64>() / n).sqrt();
    let max_m = residuals_m.iter().copied().fold(0.0, f64::max);
    Ok(Registration {
        g_rc,
        rms_m,
        max_m,
        residuals_m,
    })
}

/// [`register_camera_to_arm`] on the largest set of pairs that agree within `inlier_m`: every
/// triple of pairs proposes a pose, the one most pairs agree with wins (fewer residual on a
/// tie), and the fit is redone on those pairs until the set stops changing. Unlike dropping
/// the worst pair one at a time, several gross outliers (a keypoint on the wrong part of the
/// instrument) cannot pull the fit towards themselves. Returns the fit on the inliers and
/// which pairs they are; fails when fewer than `min_inliers` pairs agree.
pub fn register_camera_to_arm_consensus(
    points_c: &[Vector3<f64>],
    points_r: &[Vector3<f64>],
    inlier_m: f64,
    min_inliers: usize,
) -> Result<(Registration, Vec<bool>), ControlError> {
    let bad = |reason: String| ControlError::Registration { reason };
    if !(inlier_m.is_finite() && inlier_m > 0.0) {
        return Err(bad(format!("inlier distance {inlier_m} m must be positive")));
    }
    // Checks the input (pairing, finiteness, spread) once, on all the pairs.
    register_camera_to_arm(points_c, points_r)?;
    let n = points_c.len();
    let agree = |g: &Pose| -> (Vec<bool>, f64) {
        let mut cost = 0.0;
        let inliers = points_c
            .iter()
            .zip(points_r)
            .map(|(c, r)| {
                let e = (g.transform_point(c) - r).norm();
                cost += e.min(inlier_m);
                e <= inlier_m
            })
            .collect();
        (inliers, cost)
    };
    let pick = |mask: &[bool]| -> (Vec<Vector3<f64>>, Vec<Vector3<f64>>) {
        let keep = |p: &[Vector3<f64>]| p.iter().zip(mask).filter(|(_, k)| **k).map(|(p, _)| *p).collect();
        (keep(points_c), keep(points_r))
    };
    let mut best: Option<(usize, f64, Vec<bool>)> = None;
    for i in 0..n {
        for j in i + 1..n {
            for k in j + 1..n {
                let (c, r) = (
                    [points_c[i], points_c[j], points_c[k]],
                    [points_r[i], points_r[j], points_r[k]],
                );
                let Ok(fit) = register_camera_to_arm(&c, &r) else {
                    continue;
                };
                let (mask, cost) = agree(&fit.g_rc);
                let count = mask.iter().filter(|m| **m).count();
                if best
                    .as_ref()
                    .is_none_or(|(bc, bcost, _)| count > *bc || (count == *bc && cost < *bcost))
                {
                    best = Some((count, cost, mask));
                }
            }
        }
    }
    let Some((_, _, mut mask)) = best else {
        return Err(bad("no three pairs give a pose".into()));
    };
    for _ in 0..10 {
        let count = mask.iter().filter(|m| **m).count();
        if count < min_inliers.max(3) {
            break;
        }
        let (c, r) = pick(&mask);
        let fit = register_camera_to_arm(&c, &r)?;
        let (next, _) = agree(&fit.g_rc);
        if next == mask {
            return Ok((fit, mask));
        }
        if next.iter().filter(|m| **m).count() < min_inliers.max(3) {
            return Ok((fit, mask));
        }
        mask = next;
    }
    let count = mask.iter().filter(|m| **m).count();
    if count < min_inliers.max(3) {
        return Err(bad(format!(
            "only {count} of {n} pairs agree within {:.2} mm (need {min_inliers})",
            inlier_m * 1e3
        )));
    }
    let (c, r) = pick(&mask);
    Ok((register_camera_to_arm(&c, &r)?, mask))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn known_pose() -> Pose {
        Pose::new(
            geometry::so3_exp(&Vector3::new(2.1, -0.7, 0.4)),
            Vector3::new(0.03, -0.12, 0.25),
        )
    }

    #[test]
    fn recovers_a_known_pose_from_noise_free_points() {
        let g = known_pose();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let points_c: Vec<Vector3<f64>> = (0..12)
            .map(|_| {
                Vector3::new(
                    rng.random_range(-0.02..0.02),
                    rng.random_range(-0.02..0.02),
                    rng.random_range(0.06..0.1),
                )
            })
            .collect();
        let points_r: Vec<Vector3<f64>> = points_c.iter().map(|p| g.transform_point(p)).collect();
        let fit = register_camera_to_arm(&points_c, &points_r).unwrap();
        assert!((fit.g_rc.rotation - g.rotation).abs().max() < 1e-9);
        assert!((fit.g_rc.translation - g.translation).norm() < 1e-9);
        assert!(fit.rms_m < 1e-9 && fit.max_m < 1e-9, "{fit:?}");
        // Three points are enough.
        let fit3 = register_camera_to_arm(&points_c[..3], &points_r[..3]).unwrap();
        assert!((fit3.g_rc.translation - g.translation).norm() < 1e-9);
        assert!((fit3.g_rc.rotation - g.rotation).abs().max() < 1e-9);
    }

    #[test]
    fn the_residual_measures_the_noise() {
        let g = known_pose();
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let mut points_c = Vec::new();
        let mut points_r = Vec::new();
        for _ in 0..200 {
            let p = Vector3::new(
                rng.random_range(-0.02..0.02),
                rng.random_range(-0.02..0.02),
                rng.random_range(0.06..0.1),
            );
            let noise = Vector3::new(
                rng.random_range(-1e-3..1e-3),
                rng.random_range(-1e-3..1e-3),
                rng.random_range(-1e-3..1e-3),
            );
            points_c.push(p);
            points_r.push(g.transform_point(&p) + noise);
        }
        let fit = register_camera_to_arm(&points_c, &points_r).unwrap();
        // Uniform +-1 mm per axis: rms sqrt(3)/sqrt(3) mm = 1 mm, a little less after fitting.
        assert!(fit.rms_m > 0.9e-3 && fit.rms_m < 1.05e-3, "{}", fit.rms_m);
        assert!((fit.g_rc.translation - g.translation).norm() < 5e-4);
    }

    #[test]
    fn consensus_ignores_a_systematic_minority_of_gross_outliers() {
        let g = known_pose();
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let points_c: Vec<Vector3<f64>> = (0..13)
            .map(|_| {
                Vector3::new(
                    rng.random_range(-0.012..0.012),
                    rng.random_range(-0.012..0.012),
                    rng.random_range(0.07..0.08),
                )
            })
            .collect();
        let mut points_r: Vec<Vector3<f64>> = points_c
            .iter()
            .map(|p| g.transform_point(p) + Vector3::new(1.0, -1.0, 0.5) * rng.random_range(-2e-4..2e-4))
            .collect();
        // Five pairs 5 mm off the same way (the keypoint on the same wrong part each time).
        for r in points_r.iter_mut().take(5) {
            *r += Vector3::new(0.004, 0.003, 0.0);
        }
        let (fit, inliers) = register_camera_to_arm_consensus(&points_c, &points_r, 0.001, 6).unwrap();
        assert_eq!(inliers.iter().filter(|i| **i).count(), 8, "{inliers:?}");
        assert!(inliers[5..].iter().all(|i| *i) && inliers[..5].iter().all(|i| !*i));
        assert!((fit.g_rc.translation - g.translation).norm() < 5e-4, "{fit:?}");
        assert!(fit.rms_m < 4e-4, "{}", fit.rms_m);
        // The plain fit is pulled millimetres off by them.
        let plain = register_camera_to_arm(&points_c, &points_r).unwrap();
        assert!(plain.rms_m > 1e-3, "{}", plain.rms_m);
        // Too few agreeing pairs: refused, naming the count.
        let err = register_camera_to_arm_consensus(&points_c, &points_r, 0.001, 10).unwrap_err();
        assert!(err.to_string().contains("of 13 pairs agree"), "{err}");
    }

    #[test]
    fn refuses_too_few_collinear_or_unpaired_points() {
        let g = known_pose();
        let line: Vec<Vector3<f64>> = (0..6)
            .map(|i| Vector3::new(0.01, -0.004, 0.07) * (1.0 + i as f64))
            .collect();
        let line_r: Vec<Vector3<f64>> = line.iter().map(|p| g.transform_point(p)).collect();
        let err = register_camera_to_arm(&line, &line_r).unwrap_err();
        assert!(err.to_string().contains("collinear"), "{err}");
        let err = register_camera_to_arm(&line[..2], &line_r[..2]).unwrap_err();
        assert!(err.to_string().contains("at least 3"), "{err}");
        let err = register_camera_to_arm(&line[..4], &line_r[..3]).unwrap_err();
        assert!(err.to_string().contains("pair up"), "{err}");
        let mut nan = line.clone();
        nan[0].x = f64::NAN;
        nan[1] += Vector3::new(0.0, 0.01, 0.0);
        let err = register_camera_to_arm(&nan, &line_r).unwrap_err();
        assert!(err.to_string().contains("points_c[0]"), "{err}");
        // All in one point.
        let same = vec![Vector3::new(0.0, 0.0, 0.07); 4];
        assert!(register_camera_to_arm(&same, &same).is_err());
    }
}
