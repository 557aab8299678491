//! The helper-frame chain of the seed paper: the PSM tip in the camera (ECM tip) frame.
//!
//! `g_et = g_es * g_sh * g_hr * g_rt`: E the ECM tip (camera), S the ECM base marker, H the
//! helper marker, R the PSM base marker, T the PSM tip. `g_se` and `g_rt` come from the two
//! calibrated arm models; `g_sh` and `g_hr` are the fixed marker transforms measured once.

use geometry::Pose;
use kinematics::PoeModel;

/// Calibrated models plus the two fixed marker transforms.
#[derive(Clone, Debug)]
pub struct CameraChain {
    /// ECM model: tip E in its base marker S.
    pub ecm: PoeModel,
    /// Helper marker H in the ECM base marker S.
    pub g_sh: Pose,
    /// PSM base marker R in the helper marker H.
    pub g_hr: Pose,
    /// PSM model: tip T in its base marker R.
    pub psm: PoeModel,
}

impl CameraChain {
    /// PSM tip pose in the camera frame for the two arms' joint readings.
    pub fn g_et(&self, q_ecm: &[f64], q_psm: &[f64]) -> Pose {
        let g_es = self.ecm.fk(q_ecm).inverse();
        g_es * self.g_sh * self.g_hr * self.psm.fk(q_psm)
    }

    /// PSM base marker R in the camera frame (what IK in camera coordinates needs).
    pub fn g_er(&self, q_ecm: &[f64]) -> Pose {
        self.ecm.fk(q_ecm).inverse() * self.g_sh * self.g_hr
    }
}
