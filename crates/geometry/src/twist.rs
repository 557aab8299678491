//! Twists `[v; w]`, their exponential, adjoints and Product-of-Exponentials chains.

use nalgebra::{Matrix3, Matrix6, Vector3, Vector6};

use crate::pose::Pose;
use crate::so3::{hat, so3_exp};

/// A twist `xi = [v; w]` in the Murray-Li-Sastry convention (linear part first).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Twist {
    /// Linear part, metres per unit joint motion.
    pub v: Vector3<f64>,
    /// Angular part, radians per unit joint motion.
    pub w: Vector3<f64>,
}

impl Twist {
    pub fn new(v: Vector3<f64>, w: Vector3<f64>) -> Self {
        Self { v, w }
    }

    pub fn zero() -> Self {
        Self::new(Vector3::zeros(), Vector3::zeros())
    }

    /// A pure rotation about the unit `axis` through `point`: `[-w x p; w]`.
    pub fn revolute(axis: Vector3<f64>, point: Vector3<f64>) -> Self {
        let w = axis.normalize();
        Self::new(-w.cross(&point), w)
    }

    /// A pure translation along the unit `direction`: `[v; 0]`.
    pub fn prismatic(direction: Vector3<f64>) -> Self {
        Self::new(direction.normalize(), Vector3::zeros())
    }

    pub fn from_vector(x: &Vector6<f64>) -> Self {
        Self::new(Vector3::new(x[0], x[1], x[2]), Vector3::new(x[3], x[4], x[5]))
    }

    pub fn to_vector(&self) -> Vector6<f64> {
        Vector6::new(self.v.x, self.v.y, self.v.z, self.w.x, self.w.y, self.w.z)
    }

    pub fn scaled(&self, s: f64) -> Twist {
        Twist::new(self.v * s, self.w * s)
    }

    /// True when the angular part vanishes (a prismatic joint).
    pub fn is_prismatic(&self) -> bool {
        self.w.norm_squared() < 1e-24
    }

    /// The point on a rotation axis closest to the origin, `w x v / |w|^2` (meaningless for a
    /// prismatic twist).
    pub fn axis_point(&self) -> Vector3<f64> {
        self.w.cross(&self.v) / self.w.norm_squared()
    }

    /// Pitch `w . v / |w|^2` of a screw (zero for a pure rotation).
    pub fn pitch(&self) -> f64 {
        self.w.dot(&self.v) / self.w.norm_squared()
    }

    /// `exp(xi * theta)` as a pose. For `|w| = 1` this is Murray's formula: rotation
    /// `Rodrigues(w, theta)` and translation `(I - R)(w x v) + w w^T v theta`; any other `w`
    /// (including zero, a translation `v theta`) is handled by the general left Jacobian.
    #[inline]
    pub fn exp(&self, theta: f64) -> Pose {
        let w = self.w * theta;
        let v = self.v * theta;
        let angle2 = w.norm_squared();
        if angle2 < 1e-24 {
            return Pose::new(Matrix3::identity(), v);
        }
        let rotation = so3_exp(&w);
        let k = hat(&w);
        let angle = angle2.sqrt();
        let b = (1.0 - angle.cos()) / angle2;
        let c = (angle - angle.sin()) / (angle2 * angle);
        let jac = Matrix3::identity() + k * b + k * k * c;
        Pose::new(rotation, jac * v)
    }
}

/// The adjoint map of a pose, which moves twists between frames: `xi_a = Ad(g_ab) xi_b`.
pub trait Adjoint {
    /// The 6x6 matrix `[[R, [p] R], [0, R]]` for `[v; w]` twists.
    fn adjoint_matrix(&self) -> Matrix6<f64>;
    /// `Ad(g) xi` without forming the matrix.
    fn adjoint(&self, xi: &Twist) -> Twist;
}

impl Adjoint for Pose {
    fn adjoint_matrix(&self) -> Matrix6<f64> {
        let r = self.rotation;
        let pr = hat(&self.translation) * r;
        let mut m = Matrix6::zeros();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
        m.fixed_view_mut::<3, 3>(0, 3).copy_from(&pr);
        m.fixed_view_mut::<3, 3>(3, 3).copy_from(&r);
        m
    }

    #[inline]
    fn adjoint(&self, xi: &Twist) -> Twist {
        let w = self.rotation * xi.w;
        let v = self.rotation * xi.v + self.translation.cross(&w);
        Twist::new(v, w)
    }
}

/// `exp(xi_1 th_1) ... exp(xi_n th_n) g_0`.
pub fn product_of_exponentials(twists: &[Twist], thetas: &[f64], g_0: &Pose) -> Pose {
    debug_assert_eq!(twists.len(), thetas.len());
    let mut g = Pose::identity();
    for (xi, &th) in twists.iter().zip(thetas) {
        g = g * xi.exp(th);
    }
    g * *g_0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn murray_formula_matches_general_exponential_for_unit_axes() {
        let xi = Twist::new(Vector3::new(0.01, -0.2, 0.05), Vector3::new(0.3, 0.4, -0.2).normalize());
        for &theta in &[-2.0, -0.1, 0.0, 0.5, 3.0] {
            let g = xi.exp(theta);
            let r = so3_exp(&(xi.w * theta));
            let t = (Matrix3::identity() - r) * xi.w.cross(&xi.v) + xi.w * xi.w.dot(&xi.v) * theta;
            assert!((g.rotation - r).norm() < 1e-13);
            assert!((g.translation - t).norm() < 1e-13, "theta {theta}");
        }
    }

    #[test]
    fn revolute_twist_fixes_its_axis_and_prismatic_translates() {
        let p = Vector3::new(0.1, -0.05, 0.2);
        let xi = Twist::revolute(Vector3::new(0.0, 1.0, 1.0), p);
        let g = xi.exp(1.3);
        assert!((g.transform_point(&p) - p).norm() < 1e-14);
        assert!(xi.pitch().abs() < 1e-15);
        assert!((xi.axis_point() - p).cross(&xi.w).norm() < 1e-14);
        let pr = Twist::prismatic(Vector3::new(0.0, 0.0, -2.0));
        let g = pr.exp(0.12);
        assert!((g.translation - Vector3::new(0.0, 0.0, -0.12)).norm() < 1e-15);
        assert!(pr.is_prismatic());
    }

    #[test]
    fn adjoint_conjugates_the_exponential() {
        // g exp(xi th) g^-1 = exp(Ad_g xi th)
        let g = Pose::new(so3_exp(&Vector3::new(0.2, -0.5, 0.9)), Vector3::new(0.3, 0.1, -0.2));
        let xi = Twist::new(Vector3::new(0.02, 0.1, -0.3), Vector3::new(0.0, 0.6, 0.8));
        let lhs = g * xi.exp(0.7) * g.inverse();
        let rhs = g.adjoint(&xi).exp(0.7);
        assert!((lhs.rotation - rhs.rotation).norm() < 1e-13);
        assert!((lhs.translation - rhs.translation).norm() < 1e-13);
        let via_matrix = Twist::from_vector(&(g.adjoint_matrix() * xi.to_vector()));
        assert!((via_matrix.to_vector() - g.adjoint(&xi).to_vector()).norm() < 1e-14);
    }

    #[test]
    fn product_of_exponentials_composes_in_order() {
        let twists = [
            Twist::revolute(Vector3::z(), Vector3::zeros()),
            Twist::prismatic(Vector3::x()),
        ];
        let g0 = Pose::from_translation(Vector3::new(0.0, 0.0, 0.1));
        let g = product_of_exponentials(&twists, &[std::f64::consts::FRAC_PI_2, 0.2], &g0);
        // translate along x by 0.2, then rotate by 90 degrees about z: x -> y.
        assert!((g.translation - Vector3::new(0.0, 0.2, 0.1)).norm() < 1e-14);
    }
}
