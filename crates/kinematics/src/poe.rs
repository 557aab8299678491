//! The calibrated arm model of the seed paper: a space-frame Product of Exponentials over
//! calibrated joint angles `th_i = alpha_i * q_i + beta_i`, with an optional fixed tip offset.

use geometry::{Adjoint, Pose, Twist};
use nalgebra::{Matrix6xX, Vector3};

use crate::joint::{joint_pattern, JointKind, JointLimits};
use crate::KinematicsError;

/// `g(q) = exp(xi_1 th_1) ... exp(xi_n th_n) g_0 tip_offset` with `th_i = alpha_i q_i + beta_i`.
///
/// `q` are the joint readings dVRK reports; `alpha` and `beta` map them linearly onto the
/// calibrated joint angles (the paper's Eq. for `theta_c`). A nominal dVRK model is the same
/// with `alpha = 1`, `beta = 0` ([`crate::DhChain::to_poe`]).
#[derive(Clone, Debug, PartialEq)]
pub struct PoeModel {
    pub kinds: Vec<JointKind>,
    /// Space-frame twists `[v; w]` at `th = 0`, in the model's base frame.
    pub twists: Vec<Twist>,
    pub alpha: Vec<f64>,
    pub beta: Vec<f64>,
    /// Tip pose at `th = 0`.
    pub g_0: Pose,
    /// Fixed transform after `g_0`, e.g. the cautery hook's working point.
    pub tip_offset: Pose,
    /// Limits of the joint readings `q`.
    pub limits: JointLimits,
}

impl PoeModel {
    pub fn new(
        kinds: Vec<JointKind>,
        twists: Vec<Twist>,
        alpha: Vec<f64>,
        beta: Vec<f64>,
        g_0: Pose,
        tip_offset: Pose,
        limits: JointLimits,
    ) -> Self {
        Self {
            kinds,
            twists,
            alpha,
            beta,
            g_0,
            tip_offset,
            limits,
        }
    }

    pub fn dof(&self) -> usize {
        self.kinds.len()
    }

    /// `"RRPRRR"` for a PSM, `"RRPR"` for an ECM.
    pub fn pattern(&self) -> String {
        joint_pattern(&self.kinds)
    }

    /// The same model with another tip offset.
    pub fn with_tip_offset(mut self, tip_offset: Pose) -> Self {
        self.tip_offset = tip_offset;
        self
    }

    /// Checks the length and finiteness of `q`.
    pub fn check_q(&self, q: &[f64]) -> Result<(), KinematicsError> {
        if q.len() != self.dof() {
            return Err(KinematicsError::JointCount {
                expected: self.dof(),
                got: q.len(),
                joints: self.pattern(),
            });
        }
        if let Some((i, v)) = q.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(KinematicsError::NotFinite {
                field: format!("q[{i}]"),
                value: *v,
            });
        }
        Ok(())
    }

    /// Calibrated joint angle of joint `i` for reading `q_i`.
    #[inline]
    pub fn theta(&self, i: usize, q_i: f64) -> f64 {
        self.alpha[i] * q_i + self.beta[i]
    }

    /// Forward kinematics of the tip (with tip offset). `q` must have `dof()` entries.
    pub fn fk(&self, q: &[f64]) -> Pose {
        let mut g = Pose::identity();
        for (i, xi) in self.twists.iter().enumerate() {
            g = g * xi.exp(self.theta(i, q[i]));
        }
        g * self.g_0 * self.tip_offset
    }

    /// Tip pose and space Jacobian `d(V_s)/dq` (6 x n, rows `[v; w]`): column i is
    /// `alpha_i Ad(exp(xi_1 th_1) ... exp(xi_{i-1} th_{i-1})) xi_i`.
    pub fn fk_space_jacobian(&self, q: &[f64]) -> (Pose, Matrix6xX<f64>) {
        let n = self.dof();
        let mut jac = Matrix6xX::zeros(n);
        let mut g = Pose::identity();
        for (i, xi) in self.twists.iter().enumerate() {
            let col = g.adjoint(xi).scaled(self.alpha[i]).to_vector();
            jac.set_column(i, &col);
            g = g * xi.exp(self.theta(i, q[i]));
        }
        (g * self.g_0 * self.tip_offset, jac)
    }

    /// Body Jacobian `Ad(g^-1) J_s`: joint rates to the tip twist in the tip frame.
    pub fn body_jacobian(&self, q: &[f64]) -> Matrix6xX<f64> {
        let (g, js) = self.fk_space_jacobian(q);
        g.inverse().adjoint_matrix() * js
    }

    /// Tip pose and the "hybrid" Jacobian: rows 0-2 give the tip point's velocity and rows 3-5
    /// the angular velocity, both in the base frame (what position/orientation IK needs).
    pub fn fk_point_jacobian(&self, q: &[f64]) -> (Pose, Matrix6xX<f64>) {
        let (g, mut jac) = self.fk_space_jacobian(q);
        let p = g.translation;
        for mut col in jac.column_iter_mut() {
            let w = Vector3::new(col[3], col[4], col[5]);
            let v = Vector3::new(col[0], col[1], col[2]) + w.cross(&p);
            col[0] = v.x;
            col[1] = v.y;
            col[2] = v.z;
        }
        (g, jac)
    }

    /// For a PSM-like arm (`RRPRRR`), the lowest insertion reading that keeps the shaft end at
    /// least `min_shaft_end_m` beyond the remote centre of motion.
    ///
    /// The RCM is where the axes of joints 1 and 2 meet (their closest point); the shaft end is
    /// where the wrist-pitch axis (joint 5) meets the roll axis (joint 4). Joints 1, 2 and 4
    /// rotate about lines through those points, so the shaft end's signed distance beyond the
    /// RCM along the insertion direction is `s_0 + th_3`, linear in the insertion angle.
    /// Returns `None` for other joint patterns.
    pub fn rcm_insertion_lower_bound(&self, min_shaft_end_m: f64) -> Option<f64> {
        let rcm = self.rcm_point()?;
        let shaft_end = self.shaft_end_at_zero()?;
        let v3 = self.twists[2].v.normalize();
        let s_0 = (shaft_end - rcm).dot(&v3);
        let theta_min = min_shaft_end_m - s_0;
        // th_3 = alpha q + beta  =>  q >= (th_min - beta) / alpha (alpha > 0 by convention)
        let (a, b) = (self.alpha[2], self.beta[2]);
        Some(if a > 0.0 {
            (theta_min - b) / a
        } else {
            f64::NEG_INFINITY
        })
    }
}

impl PoeModel {
    /// The remote centre of motion: where the axes of joints 1 and 2 meet (closest point).
    /// `None` unless the first two joints are revolute.
    pub fn rcm_point(&self) -> Option<Vector3<f64>> {
        (self.dof() >= 2 && self.kinds[0] == JointKind::Revolute && self.kinds[1] == JointKind::Revolute)
            .then(|| closest_point_between_lines(&self.twists[0], &self.twists[1]))
    }

    fn shaft_end_at_zero(&self) -> Option<Vector3<f64>> {
        (self.pattern() == "RRPRRR").then(|| closest_point_between_lines(&self.twists[4], &self.twists[3]))
    }

    /// For a PSM (`RRPRRR`), the end of the shaft (where the wrist-pitch axis meets the roll
    /// axis) in the base frame for readings `q`. Only joints 1-3 move it.
    pub fn shaft_end_point(&self, q: &[f64]) -> Option<Vector3<f64>> {
        let s0 = self.shaft_end_at_zero()?;
        let mut g = Pose::identity();
        for (i, (xi, q_i)) in self.twists.iter().zip(q).take(3).enumerate() {
            g = g * xi.exp(self.theta(i, *q_i));
        }
        Some(g.transform_point(&s0))
    }
}

/// The point on the axis of `a` closest to the axis of `b` (both revolute twists).
fn closest_point_between_lines(a: &Twist, b: &Twist) -> Vector3<f64> {
    let (pa, da) = (a.axis_point(), a.w.normalize());
    let (pb, db) = (b.axis_point(), b.w.normalize());
    let r = pa - pb;
    let (aa, ab, bb) = (1.0, da.dot(&db), 1.0);
    let (ar, br) = (da.dot(&r), db.dot(&r));
    let denom = aa * bb - ab * ab;
    if denom.abs() < 1e-12 {
        return pa; // parallel axes: any point of a
    }
    let s = (ab * br - bb * ar) / denom;
    pa + da * s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dvrk::{ecm_nominal, psm_nominal, EcmScope, PsmTool};

    fn q_samples() -> Vec<Vec<f64>> {
        vec![
            vec![0.0, 0.0, 0.12, 0.0, 0.0, 0.0],
            vec![0.2, -0.3, 0.15, 0.4, 0.3, -0.2],
            vec![-1.1, 0.7, 0.05, -2.5, 1.2, 1.3],
            vec![1.5, -0.9, 0.23, 4.0, -1.3, -1.1],
        ]
    }

    #[test]
    fn poe_reproduces_dh_for_every_tool_and_scope() {
        for tool in [PsmTool::Lnd, PsmTool::Hook, PsmTool::Fbf] {
            let dh = psm_nominal(tool);
            let poe = dh.to_poe();
            for q in q_samples() {
                let (a, b) = (dh.fk(&q), poe.fk(&q));
                assert!((a.translation - b.translation).norm() < 1e-12, "{tool:?} {q:?}");
                assert!((a.rotation - b.rotation).norm() < 1e-12, "{tool:?} {q:?}");
            }
        }
        for scope in [EcmScope::Straight, EcmScope::Up30, EcmScope::Down30] {
            let dh = ecm_nominal(scope);
            let poe = dh.to_poe();
            for q in q_samples() {
                let q = &q[..4];
                assert!((dh.fk(q).translation - poe.fk(q).translation).norm() < 1e-12);
                assert!((dh.fk(q).rotation - poe.fk(q).rotation).norm() < 1e-12);
            }
        }
    }

    /// A calibrated-looking model: perturbed twists, non-trivial alpha and beta, tip offset.
    fn perturbed_model() -> PoeModel {
        let mut m = psm_nominal(PsmTool::Hook).to_poe();
        for (i, xi) in m.twists.iter_mut().enumerate() {
            let k = i as f64;
            if !xi.is_prismatic() {
                let w = (xi.w + Vector3::new(0.02 * k, -0.01, 0.015)).normalize();
                let p = xi.axis_point() + Vector3::new(0.002, -0.001 * k, 0.003);
                *xi = Twist::revolute(w, p);
            } else {
                *xi = Twist::prismatic(xi.v + Vector3::new(0.01, 0.02, 0.0));
            }
            m.alpha[i] = 1.0 + 0.01 * (k - 2.0);
            m.beta[i] = 0.005 * (k - 3.0);
        }
        m.with_tip_offset(Pose::from_translation(Vector3::new(0.002, -0.0035, 0.015)))
    }

    #[test]
    fn space_body_and_point_jacobians_match_finite_differences() {
        let m = perturbed_model();
        let h = 1e-6;
        for q in q_samples() {
            let (g, js) = m.fk_space_jacobian(&q);
            let jb = m.body_jacobian(&q);
            let (_, jp) = m.fk_point_jacobian(&q);
            for i in 0..m.dof() {
                let mut qp = q.clone();
                let mut qm = q.clone();
                qp[i] += h;
                qm[i] -= h;
                let (gp, gm) = (m.fk(&qp), m.fk(&qm));
                // spatial twist: (dg/dq) g^-1; body twist: g^-1 (dg/dq)
                let spatial = (gm.inverse() * gp).log(); // ~ body increment over 2h at gm
                let body_fd = spatial.to_vector() / (2.0 * h);
                let spatial_fd = g.adjoint_matrix() * body_fd;
                let point_fd = (gp.translation - gm.translation) / (2.0 * h);
                assert!((jb.column(i) - body_fd).norm() < 1e-6, "body col {i}");
                assert!((js.column(i) - spatial_fd).norm() < 1e-6, "space col {i}");
                assert!((jp.fixed_view::<3, 1>(0, i) - point_fd).norm() < 1e-7, "point col {i}");
                assert!((jp.fixed_view::<3, 1>(3, i) - js.fixed_view::<3, 1>(3, i)).norm() < 1e-15);
            }
        }
    }

    #[test]
    fn rcm_rule_for_the_nominal_psm() {
        // shaft end sits 15.6 mm behind the RCM at q3 = 0, so 45 mm beyond needs q3 >= 60.6 mm.
        let m = psm_nominal(PsmTool::Lnd).to_poe();
        let q3 = m.rcm_insertion_lower_bound(0.045).unwrap();
        assert!((q3 - 0.0606).abs() < 1e-9, "{q3}");
        assert!(ecm_nominal(EcmScope::Straight)
            .to_poe()
            .rcm_insertion_lower_bound(0.045)
            .is_none());
    }
}
