//! Quaternion conversions and the rotation angle between two rotations.

use nalgebra::{Matrix3, Quaternion, UnitQuaternion};

/// Unit quaternion of a rotation matrix by Shepperd's method: it picks the largest of the four
/// squared components to divide by, so it stays accurate near 180 degrees where the trace
/// formula divides by almost zero. The result has a non-negative real part.
pub fn quaternion_from_rotation(rot: &Matrix3<f64>) -> UnitQuaternion<f64> {
    let m = rot;
    let trace = m[(0, 0)] + m[(1, 1)] + m[(2, 2)];
    let candidates = [trace, m[(0, 0)], m[(1, 1)], m[(2, 2)]];
    let mut k = 0;
    for i in 1..4 {
        if candidates[i] > candidates[k] {
            k = i;
        }
    }
    let (w, x, y, z) = match k {
        0 => {
            let s = (1.0 + trace).max(0.0).sqrt() * 2.0; // s = 4 w
            (
                0.25 * s,
                (m[(2, 1)] - m[(1, 2)]) / s,
                (m[(0, 2)] - m[(2, 0)]) / s,
                (m[(1, 0)] - m[(0, 1)]) / s,
            )
        }
        1 => {
            let s = (1.0 + m[(0, 0)] - m[(1, 1)] - m[(2, 2)]).max(0.0).sqrt() * 2.0; // s = 4 x
            (
                (m[(2, 1)] - m[(1, 2)]) / s,
                0.25 * s,
                (m[(0, 1)] + m[(1, 0)]) / s,
                (m[(0, 2)] + m[(2, 0)]) / s,
            )
        }
        2 => {
            let s = (1.0 + m[(1, 1)] - m[(0, 0)] - m[(2, 2)]).max(0.0).sqrt() * 2.0; // s = 4 y
            (
                (m[(0, 2)] - m[(2, 0)]) / s,
                (m[(0, 1)] + m[(1, 0)]) / s,
                0.25 * s,
                (m[(1, 2)] + m[(2, 1)]) / s,
            )
        }
        _ => {
            let s = (1.0 + m[(2, 2)] - m[(0, 0)] - m[(1, 1)]).max(0.0).sqrt() * 2.0; // s = 4 z
            (
                (m[(1, 0)] - m[(0, 1)]) / s,
                (m[(0, 2)] + m[(2, 0)]) / s,
                (m[(1, 2)] + m[(2, 1)]) / s,
                0.25 * s,
            )
        }
    };
    let q = Quaternion::new(w, x, y, z);
    let q = if w < 0.0 { -q } else { q };
    UnitQuaternion::from_quaternion(q)
}

/// The paper's rotation distance `2 acos(|Re(q1 * conj(q2))|)`, in radians, in `[0, pi]`.
///
/// Evaluated as `2 atan2(|Im(z)|, |Re(z)|)`, which is the same angle but keeps full precision
/// for tiny angles where `acos` near 1 loses half the digits.
pub fn rotation_angle_between(r1: &Matrix3<f64>, r2: &Matrix3<f64>) -> f64 {
    let q1 = quaternion_from_rotation(r1);
    let q2 = quaternion_from_rotation(r2);
    let z = q1.quaternion() * q2.quaternion().conjugate();
    2.0 * z.imag().norm().atan2(z.w.abs())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::so3::so3_exp;
    use nalgebra::Vector3;

    #[test]
    fn round_trip_near_and_at_180_degrees() {
        for axis in [
            Vector3::x(),
            Vector3::y(),
            Vector3::z(),
            Vector3::new(1.0, -2.0, 0.3).normalize(),
        ] {
            for &theta in &[0.0, 0.1, 1.5, 3.0, std::f64::consts::PI - 1e-9, std::f64::consts::PI] {
                let rot = so3_exp(&(axis * theta));
                let q = quaternion_from_rotation(&rot);
                let back = q.to_rotation_matrix().into_inner();
                assert!((back - rot).norm() < 1e-12, "axis {axis:?}, theta {theta}");
                assert!((q.quaternion().norm() - 1.0).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn angle_between_matches_the_rotation_angle() {
        let axis = Vector3::new(0.2, 0.9, -0.4).normalize();
        let base = so3_exp(&Vector3::new(0.3, -1.2, 0.7));
        for &theta in &[0.0, 1e-7, 0.01, 1.0, 3.0, std::f64::consts::PI] {
            let other = so3_exp(&(axis * theta)) * base;
            let angle = rotation_angle_between(&other, &base);
            assert!((angle - theta).abs() < 1e-9, "theta {theta}: got {angle}");
        }
    }
}
