//! SO(3): the hat operator, Rodrigues' formula and its inverse, robust near 0 and pi.

use nalgebra::{Matrix3, Vector3};

/// The skew-symmetric matrix `[w]` with `[w] x = w x x`.
pub fn hat(w: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -w.z, w.y, w.z, 0.0, -w.x, -w.y, w.x, 0.0)
}

/// Rotation `exp([r])` for a rotation vector `r` (axis times angle), by Rodrigues' formula.
pub fn so3_exp(r: &Vector3<f64>) -> Matrix3<f64> {
    let theta2 = r.norm_squared();
    let k = hat(r);
    let (a, b) = if theta2 < 1e-12 {
        // Taylor series keep full precision for tiny angles.
        (1.0 - theta2 / 6.0, 0.5 - theta2 / 24.0)
    } else {
        let theta = theta2.sqrt();
        (theta.sin() / theta, (1.0 - theta.cos()) / theta2)
    };
    Matrix3::identity() + k * a + k * k * b
}

/// Rotation vector `r` (axis times angle in `[0, pi]`) with `so3_exp(r) = rot`.
///
/// Near pi the usual `(R - R^T) / (2 sin)` formula loses the axis, so the axis is then taken from
/// the symmetric part `(R + I) / 2 = a a^T`, and its sign from the skew part.
pub fn so3_log(rot: &Matrix3<f64>) -> Vector3<f64> {
    let cos_theta = ((rot.trace() - 1.0) * 0.5).clamp(-1.0, 1.0);
    let skew = Vector3::new(
        rot[(2, 1)] - rot[(1, 2)],
        rot[(0, 2)] - rot[(2, 0)],
        rot[(1, 0)] - rot[(0, 1)],
    ) * 0.5; // = sin(theta) * axis
    let sin_theta = skew.norm();
    let theta = sin_theta.atan2(cos_theta);
    if theta < 1e-6 {
        // theta / sin(theta) ~ 1 + theta^2 / 6
        return skew * (1.0 + theta * theta / 6.0);
    }
    if theta < std::f64::consts::PI - 1e-3 {
        return skew * (theta / sin_theta);
    }
    // Near pi the symmetric part is (R + R^T) / 2 = cos I + (1 - cos) a a^T, so
    // ((R + R^T) / 2 + I) / 2 ~ a a^T: take its largest column.
    let sym = ((rot + rot.transpose()) * 0.5 + Matrix3::identity()) * 0.5;
    let mut best = 0;
    for i in 1..3 {
        if sym[(i, i)] > sym[(best, best)] {
            best = i;
        }
    }
    let mut axis: Vector3<f64> = sym.column(best).into_owned();
    axis /= axis.norm();
    if axis.dot(&skew) < 0.0 {
        axis = -axis;
    }
    axis * theta
}

/// Two unit vectors that, with `n` (unit), form a right-handed orthonormal basis.
///
/// Used to parameterise the tangent space of the unit sphere at `n` (joint axis updates).
pub fn tangent_basis(n: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let helper = if n.x.abs() < 0.6 {
        Vector3::x()
    } else if n.y.abs() < 0.6 {
        Vector3::y()
    } else {
        Vector3::z()
    };
    let b1 = n.cross(&helper).normalize();
    let b2 = n.cross(&b1);
    (b1, b2)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_log_round_trip_everywhere_including_pi() {
        let axes = [
            Vector3::new(1.0, 0.0, 0.0),
            Vector3::new(0.3, -0.4, 0.866).normalize(),
            Vector3::new(-1.0, 2.0, 0.5).normalize(),
        ];
        for axis in axes {
            for &theta in &[0.0, 1e-9, 1e-5, 0.3, 2.0, 3.1, std::f64::consts::PI - 1e-7] {
                let r = axis * theta;
                let back = so3_log(&so3_exp(&r));
                assert!((back - r).norm() < 1e-8, "axis {axis:?} theta {theta}: {back:?}");
            }
        }
    }

    #[test]
    fn log_at_exactly_pi_gives_a_valid_axis() {
        let rot = Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0);
        let r = so3_log(&rot);
        assert!((r.norm() - std::f64::consts::PI).abs() < 1e-12);
        assert!((so3_exp(&r) - rot).norm() < 1e-12);
    }

    #[test]
    fn tangent_basis_is_orthonormal() {
        for n in [
            Vector3::x(),
            Vector3::y(),
            Vector3::z(),
            Vector3::new(1.0, 1.0, 1.0).normalize(),
        ] {
            let (a, b) = tangent_basis(&n);
            assert!(a.dot(&n).abs() < 1e-12 && b.dot(&n).abs() < 1e-12 && a.dot(&b).abs() < 1e-12);
            assert!((a.norm() - 1.0).abs() < 1e-12 && (b.norm() - 1.0).abs() < 1e-12);
            assert!((a.cross(&b) - n).norm() < 1e-12);
        }
    }
}
