//! Arm models for the dVRK: the nominal modified-DH tables, the calibrated Product-of-
//! Exponentials model of the seed paper, forward kinematics, analytic Jacobians and inverse
//! kinematics within joint limits and the RCM safety rule.
//!
//! Conventions: joint readings `q` are what dVRK reports (rad, or m for insertion); a model
//! maps them to calibrated angles `th = alpha q + beta`. Tip poses are `g_rt`-style: the tip
//! frame in the arm's base frame (the RCM for nominal models, the base marker for calibrated
//! ones). Twists are `[v; w]`.
//!
//! ```
//! use kinematics::{psm_nominal, solve_ik, IkOptions, PsmTool};
//!
//! let model = psm_nominal(PsmTool::Lnd).to_poe();
//! let q_true = [0.2, -0.3, 0.15, 0.4, 0.3, -0.2];
//! let target = model.fk(&q_true);
//! // The dVRK check value from reference/dvrk.md.
//! assert!((target.translation.x - 0.026278).abs() < 1e-5);
//! let seed = [0.1, -0.2, 0.14, 0.3, 0.2, -0.1];
//! let solution = solve_ik(&model, &target, &seed, &IkOptions::default()).unwrap();
//! assert!(solution.position_error_m < 1e-6);
//! ```

mod dh;
mod dvrk;
mod error;
mod ik;
mod ik_cases;
mod joint;
pub mod model_file;
mod perturb;
mod poe;

pub use dh::{DhChain, DhJoint};
pub use dvrk::{
    calibration_sweep_ranges, ecm_nominal, psm_nominal, EcmScope, PsmTool, HOOK_BEND_M, HOOK_STEM_RADIUS_M,
    HOOK_TIP_RADIUS_M, HOOK_WORKING_POINT_M,
};
pub use error::KinematicsError;
pub use ik::{effective_bounds, solve_ik, IkObjective, IkOptions, IkSolution};
pub use ik_cases::{ik_statistics, random_ik_cases, IkCase, IkStats};
pub use joint::{joint_pattern, parse_joint_pattern, JointKind, JointLimits};
pub use model_file::{LimitsFile, ModelFile};
pub use perturb::{perturbed_model, Perturbation};
pub use poe::PoeModel;

/// Which dVRK arm.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ArmKind {
    /// Patient Side Manipulator, joints RRPRRR.
    Psm,
    /// Endoscope Camera Manipulator, joints RRPR.
    Ecm,
}

impl ArmKind {
    pub fn parse(name: &str) -> Option<ArmKind> {
        match name {
            "psm" | "PSM" => Some(ArmKind::Psm),
            "ecm" | "ECM" => Some(ArmKind::Ecm),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            ArmKind::Psm => "psm",
            ArmKind::Ecm => "ecm",
        }
    }

    pub fn joint_pattern(self) -> &'static str {
        match self {
            ArmKind::Psm => "RRPRRR",
            ArmKind::Ecm => "RRPR",
        }
    }
}
