//! From a camera-frame tip goal to joint goals: the PBVS step through the registration, then
//! inverse kinematics within the joint limits.
//!
//! The step, not the goal point, goes through the arm model: the commanded tip in the PSM base
//! R is the model's tip at the measured joints plus the camera-frame step turned into R,
//! `p_goal_r = fk(q).p + R_rc (tip_goal_c - tip_c)`. An arm model that is tens of millimetres
//! off (the nominal dVRK model) then only errs by the model's error in a 0.5 mm motion, and a
//! registration whose translation is off does not matter at all (only its rotation turns the
//! step). Commanding the goal point itself through the model would carry the model's whole
//! error into every command, and the camera feedback could not remove it.

use geometry::Pose;
use kinematics::{solve_ik, IkOptions, PoeModel};
use nalgebra::{Matrix3, Vector3};

use crate::error::check_finite;
use crate::ControlError;

/// A joint goal for one cycle and what it was computed from.
#[derive(Clone, Debug, PartialEq)]
pub struct JointGoal {
    /// Joint readings to send (`servo_jp`), within the model's limits.
    pub q: Vec<f64>,
    /// The model's tip pose for `q`, PSM base R.
    pub g_rt_goal: Pose,
    /// The commanded tip motion, PSM base R, metres.
    pub step_r: Vector3<f64>,
    pub ik_iterations: usize,
}

/// Turns camera-frame tip goals into joint goals with an arm model and the registration.
#[derive(Clone, Debug, PartialEq)]
pub struct TipServo {
    model: PoeModel,
    g_rc: Pose,
    ik: IkOptions,
    orientation_r: Option<Matrix3<f64>>,
}

impl TipServo {
    /// `model`: the arm model whose FK gives the working point `g_rt` (nominal or calibrated);
    /// `g_rc`: the left rectified camera in the PSM base (registration); `ik`: the IK
    /// options (its objective decides whether the tool orientation is held).
    pub fn new(model: PoeModel, g_rc: Pose, ik: IkOptions) -> Result<Self, ControlError> {
        g_rc.validate("g_rc", 1e-6).map_err(|source| ControlError::BadPose {
            field: "g_rc".into(),
            source,
        })?;
        Ok(Self {
            model,
            g_rc,
            ik,
            orientation_r: None,
        })
    }

    /// Holds the tool at this orientation (rotation of T in R) instead of the orientation the
    /// model gives for the measured joints each cycle (which may creep as the wrist lags).
    pub fn with_orientation(mut self, r_rt: Matrix3<f64>) -> Self {
        self.orientation_r = Some(r_rt);
        self
    }

    pub fn model(&self) -> &PoeModel {
        &self.model
    }

    pub fn g_rc(&self) -> &Pose {
        &self.g_rc
    }

    /// The joint goal that moves the tip from `tip_c` (measured, camera frame) to `tip_goal_c`,
    /// solved from the measured joints `q_measured` (also the IK's seed). Fails with
    /// [`ControlError::Unreachable`] when no joint values within the limits reach it: the
    /// caller must then hold.
    pub fn joint_goal(
        &self,
        q_measured: &[f64],
        tip_c: &Vector3<f64>,
        tip_goal_c: &Vector3<f64>,
    ) -> Result<JointGoal, ControlError> {
        if q_measured.len() != self.model.dof() {
            return Err(ControlError::JointCount {
                field: "measured joints".into(),
                expected: self.model.dof(),
                got: q_measured.len(),
            });
        }
        check_finite("measured tip", tip_c)?;
        check_finite("tip goal", tip_goal_c)?;
        let g_rt_now = self.model.fk(q_measured);
        let step_r = self.g_rc.rotation * (tip_goal_c - tip_c);
        let target = Pose::new(
            self.orientation_r.unwrap_or(g_rt_now.rotation),
            g_rt_now.translation + step_r,
        );
        let solution = solve_ik(&self.model, &target, q_measured, &self.ik).map_err(|source| {
            let p = target.translation;
            ControlError::Unreachable {
                goal_r: [p.x, p.y, p.z],
                source,
            }
        })?;
        Ok(JointGoal {
            g_rt_goal: self.model.fk(&solution.q),
            q: solution.q,
            step_r,
            ik_iterations: solution.iterations,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use kinematics::{psm_nominal, PsmTool};

    #[test]
    fn the_step_moves_the_model_tip_by_the_rotated_step() {
        let model = psm_nominal(PsmTool::Hook).to_poe();
        let g_rc = Pose::new(
            geometry::so3_exp(&Vector3::new(0.3, -0.2, 2.0)),
            Vector3::new(0.01, 0.02, -0.05),
        );
        let servo = TipServo::new(model.clone(), g_rc, IkOptions::default()).unwrap();
        let q = [0.1, -0.1, 0.12, 0.2, 0.1, -0.1];
        let tip_c = Vector3::new(0.003, -0.002, 0.07);
        let goal_c = tip_c + Vector3::new(0.0003, 0.0004, 0.0);
        let goal = servo.joint_goal(&q, &tip_c, &goal_c).unwrap();
        let moved_r = model.fk(&goal.q).translation - model.fk(&q).translation;
        let want_r = g_rc.rotation * (goal_c - tip_c);
        assert!((moved_r - want_r).norm() < 1e-7, "{moved_r} vs {want_r}");
        let turned = geometry::so3_log(&(model.fk(&goal.q).rotation * model.fk(&q).rotation.transpose()));
        assert!(turned.norm() < 1e-6, "orientation held");
        assert!(model.limits.contains(&goal.q, 0.0));
    }

    #[test]
    fn unreachable_goals_and_bad_input_are_errors() {
        let model = psm_nominal(PsmTool::Hook).to_poe();
        let servo = TipServo::new(model, Pose::identity(), IkOptions::default()).unwrap();
        let q = [0.1, -0.1, 0.12, 0.2, 0.1, -0.1];
        let tip = Vector3::new(0.0, 0.0, 0.07);
        // Half a metre away: beyond the insertion range.
        let err = servo
            .joint_goal(&q, &tip, &(tip + Vector3::new(0.0, 0.0, -0.5)))
            .unwrap_err();
        assert!(matches!(err, ControlError::Unreachable { .. }), "{err}");
        assert!(err.to_string().contains("no joint values reach"), "{err}");
        assert!(matches!(
            servo.joint_goal(&q[..5], &tip, &tip),
            Err(ControlError::JointCount { got: 5, .. })
        ));
        assert!(servo.joint_goal(&q, &tip, &Vector3::new(f64::NAN, 0.0, 0.0)).is_err());
        let bad = Pose::new(Matrix3::from_diagonal_element(2.0), Vector3::zeros());
        let err = TipServo::new(psm_nominal(PsmTool::Hook).to_poe(), bad, IkOptions::default()).unwrap_err();
        assert!(err.to_string().contains("g_rc"), "{err}");
    }
}
