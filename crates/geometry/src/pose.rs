//! SE(3) poses and the seed paper's pose distance.

use nalgebra::{Matrix3, Vector3, Vector6};
use serde::{Deserialize, Serialize};

use crate::quaternion::rotation_angle_between;
use crate::so3::{hat, so3_exp, so3_log};
use crate::twist::Twist;
use crate::GeometryError;

/// Weight of the Euclidean translation distance (metres) in the paper's pose distance.
pub const TRANSLATION_WEIGHT: f64 = 0.7;
/// Weight of the rotation angle (radians) in the paper's pose distance.
pub const ROTATION_WEIGHT: f64 = 0.3;

/// A rigid transform `g_ab`: the pose of frame B in frame A (`p_a = R p_b + t`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    /// Rotation of B's axes in A (columns are B's axes).
    pub rotation: Matrix3<f64>,
    /// Position of B's origin in A, metres.
    pub translation: Vector3<f64>,
}

impl Default for Pose {
    fn default() -> Self {
        Self::identity()
    }
}

impl std::ops::Mul for Pose {
    type Output = Pose;
    fn mul(self, rhs: Pose) -> Pose {
        self.compose(&rhs)
    }
}

impl std::ops::Mul for &Pose {
    type Output = Pose;
    fn mul(self, rhs: &Pose) -> Pose {
        self.compose(rhs)
    }
}

impl Pose {
    pub fn identity() -> Self {
        Self {
            rotation: Matrix3::identity(),
            translation: Vector3::zeros(),
        }
    }

    pub fn new(rotation: Matrix3<f64>, translation: Vector3<f64>) -> Self {
        Self { rotation, translation }
    }

    pub fn from_translation(translation: Vector3<f64>) -> Self {
        Self::new(Matrix3::identity(), translation)
    }

    pub fn from_rotation(rotation: Matrix3<f64>) -> Self {
        Self::new(rotation, Vector3::zeros())
    }

    /// `g_ab * g_bc = g_ac`.
    #[inline]
    pub fn compose(&self, rhs: &Pose) -> Pose {
        Pose {
            rotation: self.rotation * rhs.rotation,
            translation: self.rotation * rhs.translation + self.translation,
        }
    }

    /// `g_ab^-1 = g_ba`.
    #[inline]
    pub fn inverse(&self) -> Pose {
        let rt = self.rotation.transpose();
        Pose {
            rotation: rt,
            translation: -(rt * self.translation),
        }
    }

    /// `g_ab^-1 * g_ac = g_bc` without forming the inverse.
    pub fn inv_mul(&self, rhs: &Pose) -> Pose {
        let rt = self.rotation.transpose();
        Pose {
            rotation: rt * rhs.rotation,
            translation: rt * (rhs.translation - self.translation),
        }
    }

    /// `p_a = g_ab * p_b`.
    #[inline]
    pub fn transform_point(&self, p_b: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * p_b + self.translation
    }

    /// Rotates a free vector (no translation).
    #[inline]
    pub fn transform_vector(&self, v_b: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * v_b
    }

    /// The twist `xi * theta` with `exp(xi * theta) = self` (SE(3) logarithm).
    pub fn log(&self) -> Twist {
        let r = so3_log(&self.rotation);
        let theta = r.norm();
        let v = if theta < 1e-9 {
            self.translation - 0.5 * r.cross(&self.translation)
        } else {
            // V^-1 for the left Jacobian V = I + (1-cos)/th^2 K + (th-sin)/th^3 K^2.
            let k = hat(&r);
            let half = 0.5 * theta;
            let coef = (1.0 - half * half.cos() / half.sin()) / (theta * theta);
            let v_inv = Matrix3::identity() - 0.5 * k + coef * k * k;
            v_inv * self.translation
        };
        Twist { v, w: r }
    }

    /// Rotation angle of this pose, radians in `[0, pi]`.
    pub fn angle(&self) -> f64 {
        so3_log(&self.rotation).norm()
    }

    /// Pose error as a 6-vector `[dp; dr]`: `dp = p_target - p` and `dr` the rotation vector of
    /// `R_target R^T` (both in the base frame). Zero iff the poses are equal.
    pub fn error_to(&self, target: &Pose) -> Vector6<f64> {
        let dp = target.translation - self.translation;
        let dr = so3_log(&(target.rotation * self.rotation.transpose()));
        Vector6::new(dp.x, dp.y, dp.z, dr.x, dr.y, dr.z)
    }

    /// Applies a small update `[dp; dr]` in the base frame (the inverse of [`Pose::error_to`]).
    pub fn perturbed(&self, delta: &Vector6<f64>) -> Pose {
        let dp = Vector3::new(delta[0], delta[1], delta[2]);
        let dr = Vector3::new(delta[3], delta[4], delta[5]);
        Pose {
            rotation: so3_exp(&dr) * self.rotation,
            translation: self.translation + dp,
        }
    }

    /// The rotation made exactly orthonormal again (nearest rotation, via SVD).
    pub fn orthonormalized(&self) -> Pose {
        Pose {
            rotation: nearest_rotation(&self.rotation),
            translation: self.translation,
        }
    }

    /// Checks that the pose is finite and its rotation is a rotation (within `tol`), naming
    /// `field` in the error.
    pub fn validate(&self, field: &str, tol: f64) -> Result<(), GeometryError> {
        for (i, x) in self.translation.iter().enumerate() {
            if !x.is_finite() {
                return Err(GeometryError::NotFinite {
                    field: format!("{field}.position[{i}]"),
                    value: *x,
                });
            }
        }
        for r in 0..3 {
            for c in 0..3 {
                let x = self.rotation[(r, c)];
                if !x.is_finite() {
                    return Err(GeometryError::NotFinite {
                        field: format!("{field}.rotation[{r}][{c}]"),
                        value: x,
                    });
                }
            }
        }
        let orthogonality_error = (self.rotation.transpose() * self.rotation - Matrix3::identity()).norm();
        let det = self.rotation.determinant();
        if orthogonality_error > tol || (det - 1.0).abs() > tol {
            return Err(GeometryError::NotARotation {
                field: format!("{field}.rotation"),
                orthogonality_error,
                det,
            });
        }
        Ok(())
    }
}

/// The rotation nearest to `m` in the Frobenius norm (SVD projection onto SO(3)).
pub fn nearest_rotation(m: &Matrix3<f64>) -> Matrix3<f64> {
    let svd = m.svd(true, true);
    let (u, v_t) = (svd.u.unwrap(), svd.v_t.unwrap());
    let mut d = Matrix3::identity();
    if (u * v_t).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    u * d * v_t
}

/// Chordal mean of poses: mean position, and the rotation nearest to the mean rotation matrix
/// (the L2 mean on SO(3), accurate for the tightly clustered poses of repeated measurements).
/// The identity for no poses.
pub fn mean_pose(poses: impl IntoIterator<Item = Pose>) -> Pose {
    let (mut p, mut r, mut n) = (Vector3::zeros(), Matrix3::zeros(), 0usize);
    for g in poses {
        p += g.translation;
        r += g.rotation;
        n += 1;
    }
    if n == 0 {
        return Pose::identity();
    }
    Pose::new(nearest_rotation(&(r / n as f64)), p / n as f64)
}

/// The seed paper's pose distance: `0.7 * |p1 - p2| + 0.3 * 2 acos(|Re(q1 * conj(q2))|)`,
/// metres plus radians.
pub fn pose_distance(a: &Pose, b: &Pose) -> f64 {
    TRANSLATION_WEIGHT * (a.translation - b.translation).norm()
        + ROTATION_WEIGHT * rotation_angle_between(&a.rotation, &b.rotation)
}

/// The file form of a pose: `{"position":[x,y,z],"rotation":[[r00,r01,r02],[..],[..]]}`,
/// metres, row-major rotation.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoseFile {
    pub position: [f64; 3],
    pub rotation: [[f64; 3]; 3],
}

impl From<&Pose> for PoseFile {
    fn from(p: &Pose) -> Self {
        let r = &p.rotation;
        PoseFile {
            position: [p.translation.x, p.translation.y, p.translation.z],
            rotation: [
                [r[(0, 0)], r[(0, 1)], r[(0, 2)]],
                [r[(1, 0)], r[(1, 1)], r[(1, 2)]],
                [r[(2, 0)], r[(2, 1)], r[(2, 2)]],
            ],
        }
    }
}

impl From<Pose> for PoseFile {
    fn from(p: Pose) -> Self {
        PoseFile::from(&p)
    }
}

impl PoseFile {
    /// Converts to a [`Pose`], checking finiteness and orthonormality (tolerance 1e-6, enough
    /// for rotations printed with 9 significant digits). `field` names the value in errors.
    pub fn to_pose(&self, field: &str) -> Result<Pose, GeometryError> {
        let r = &self.rotation;
        let pose = Pose::new(
            Matrix3::new(
                r[0][0], r[0][1], r[0][2], r[1][0], r[1][1], r[1][2], r[2][0], r[2][1], r[2][2],
            ),
            Vector3::new(self.position[0], self.position[1], self.position[2]),
        );
        pose.validate(field, 1e-6)?;
        Ok(pose.orthonormalized())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample_pose(seed: f64) -> Pose {
        Pose::new(
            so3_exp(&Vector3::new(0.3 * seed, -0.7, 1.1 * seed.cos())),
            Vector3::new(0.01 * seed, -0.2, 0.05),
        )
    }

    #[test]
    fn inverse_and_inv_mul_agree() {
        let a = sample_pose(1.0);
        let b = sample_pose(2.5);
        let via_inverse = a.inverse() * b;
        let direct = a.inv_mul(&b);
        assert!((via_inverse.rotation - direct.rotation).norm() < 1e-14);
        assert!((via_inverse.translation - direct.translation).norm() < 1e-14);
        let id = a * a.inverse();
        assert!((id.rotation - Matrix3::identity()).norm() < 1e-14);
        assert!(id.translation.norm() < 1e-14);
    }

    #[test]
    fn log_exp_round_trip() {
        for s in [0.0, 0.5, 1.0, 2.0, 3.0] {
            let g = sample_pose(s);
            let back = g.log().exp(1.0);
            assert!((back.rotation - g.rotation).norm() < 1e-12, "seed {s}");
            assert!((back.translation - g.translation).norm() < 1e-12, "seed {s}");
        }
    }

    #[test]
    fn mean_pose_of_symmetric_perturbations_is_the_centre() {
        let centre = sample_pose(0.4);
        let d = 0.01;
        let poses: Vec<Pose> = [-1.0, 1.0]
            .iter()
            .map(|s| {
                Pose::new(
                    so3_exp(&Vector3::new(0.0, s * d, 0.0)) * centre.rotation,
                    centre.translation + Vector3::new(s * d, 0.0, 0.0),
                )
            })
            .collect();
        let m = mean_pose(poses);
        assert!((m.translation - centre.translation).norm() < 1e-15);
        assert!((m.rotation - centre.rotation).norm() < 1e-12);
        assert_eq!(mean_pose(Vec::new()), Pose::identity());
    }

    #[test]
    fn pose_distance_weights_translation_and_rotation() {
        let a = Pose::identity();
        let b = Pose::new(so3_exp(&Vector3::new(0.0, 0.0, 0.5)), Vector3::new(0.03, 0.04, 0.0));
        let d = pose_distance(&a, &b);
        assert!((d - (0.7 * 0.05 + 0.3 * 0.5)).abs() < 1e-12);
        assert_eq!(pose_distance(&b, &b), 0.0);
        // The quaternion sign does not matter: a rotation by pi is distance 0.3 * pi from identity.
        let flip = Pose::from_rotation(so3_exp(&Vector3::new(std::f64::consts::PI, 0.0, 0.0)));
        assert!((pose_distance(&a, &flip) - 0.3 * std::f64::consts::PI).abs() < 1e-12);
    }

    #[test]
    fn error_to_and_perturbed_are_inverse() {
        let a = sample_pose(0.7);
        let b = sample_pose(0.9);
        let e = a.error_to(&b);
        let c = a.perturbed(&e);
        assert!((c.rotation - b.rotation).norm() < 1e-12);
        assert!((c.translation - b.translation).norm() < 1e-12);
    }

    #[test]
    fn pose_file_rejects_non_rotations_and_non_finite_values() {
        let mut f = PoseFile::from(&sample_pose(1.0));
        assert!(f.to_pose("g").is_ok());
        f.rotation[0][0] = 2.0;
        let err = f.to_pose("samples[3].g_rt").unwrap_err();
        assert!(err.to_string().contains("samples[3].g_rt.rotation"), "{err}");
        let mut f = PoseFile::from(&sample_pose(1.0));
        f.position[1] = f64::NAN;
        let err = f.to_pose("g").unwrap_err();
        assert!(err.to_string().contains("g.position[1]"), "{err}");
    }
}
