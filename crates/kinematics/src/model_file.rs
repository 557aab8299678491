//! The JSON file form of an arm model (`MODEL.json`).
//!
//! ```json
//! {"arm":"psm","tool":"hook","joints":"RRPRRR",
//!  "twists":[[vx,vy,vz,wx,wy,wz], ...],
//!  "alpha":[...],"beta":[...],
//!  "g_0":{"position":[x,y,z],"rotation":[[..],[..],[..]]},
//!  "tip_offset":{"position":[..],"rotation":[[..]]},
//!  "limits":{"lower":[...],"upper":[...]}}
//! ```
//!
//! Twists follow Murray, Li and Sastry and are expressed in the model's base frame (the base
//! marker frame for a calibrated model): `[v; w]`, `v = -w x p` for a point `p` on a revolute
//! axis with `|w| = 1`; a prismatic twist has `w = 0` and `|v| = 1`. The tip pose is
//! `exp(xi_1 th_1) ... exp(xi_n th_n) g_0 tip_offset` with `th_i = alpha_i q_i + beta_i` and
//! `q` the readings dVRK reports. `tool`, `tip_offset` and `limits` are optional (limits then
//! come from the dVRK tables for `arm` and `tool`). Metres and radians.

use geometry::{PoseFile, Twist, Vector3};
use serde::{Deserialize, Serialize};

use crate::dvrk::{ecm_nominal, psm_nominal, EcmScope, PsmTool};
use crate::joint::{parse_joint_pattern, JointKind, JointLimits};
use crate::poe::PoeModel;
use crate::{ArmKind, KinematicsError};

/// Limits as written in a model file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LimitsFile {
    pub lower: Vec<f64>,
    pub upper: Vec<f64>,
}

/// The serialised model.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelFile {
    pub arm: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tool: Option<String>,
    pub joints: String,
    pub twists: Vec<[f64; 6]>,
    pub alpha: Vec<f64>,
    pub beta: Vec<f64>,
    pub g_0: PoseFile,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tip_offset: Option<PoseFile>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub limits: Option<LimitsFile>,
}

fn bad(field: impl Into<String>, message: impl Into<String>) -> KinematicsError {
    KinematicsError::BadModel {
        field: field.into(),
        message: message.into(),
    }
}

fn check_finite(field: &str, values: &[f64]) -> Result<(), KinematicsError> {
    match values.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        Some((i, v)) => Err(KinematicsError::NotFinite {
            field: format!("{field}[{i}]"),
            value: *v,
        }),
        None => Ok(()),
    }
}

impl ModelFile {
    pub fn from_model(arm: ArmKind, tool: Option<PsmTool>, model: &PoeModel) -> Self {
        ModelFile {
            arm: arm.name().into(),
            tool: tool.map(|t| t.name().into()),
            joints: model.pattern(),
            twists: model
                .twists
                .iter()
                .map(|t| {
                    let x = t.to_vector();
                    [x[0], x[1], x[2], x[3], x[4], x[5]]
                })
                .collect(),
            alpha: model.alpha.clone(),
            beta: model.beta.clone(),
            g_0: PoseFile::from(&model.g_0),
            tip_offset: Some(PoseFile::from(&model.tip_offset)),
            limits: Some(LimitsFile {
                lower: model.limits.lower.clone(),
                upper: model.limits.upper.clone(),
            }),
        }
    }

    pub fn from_json(text: &str) -> Result<ModelFile, KinematicsError> {
        Ok(serde_json::from_str(text)?)
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("a model always serialises")
    }

    /// Validates and converts to a model, naming the offending field on error.
    pub fn to_model(&self) -> Result<(ArmKind, Option<PsmTool>, PoeModel), KinematicsError> {
        let arm =
            ArmKind::parse(&self.arm).ok_or_else(|| bad("arm", format!("'{}' is not 'psm' or 'ecm'", self.arm)))?;
        let tool = match &self.tool {
            None => None,
            Some(t) => Some(PsmTool::parse(t).ok_or_else(|| bad("tool", format!("'{t}' is not lnd, hook or fbf")))?),
        };
        let kinds = parse_joint_pattern(&self.joints)?;
        let expected = arm.joint_pattern();
        if self.joints != expected {
            return Err(bad(
                "joints",
                format!("'{}' for a {} (expected '{expected}')", self.joints, self.arm),
            ));
        }
        let n = kinds.len();
        for (name, len) in [
            ("twists", self.twists.len()),
            ("alpha", self.alpha.len()),
            ("beta", self.beta.len()),
        ] {
            if len != n {
                return Err(bad(name, format!("{len} entries for {n} joints")));
            }
        }
        check_finite("alpha", &self.alpha)?;
        check_finite("beta", &self.beta)?;
        let mut twists = Vec::with_capacity(n);
        for (i, (t, kind)) in self.twists.iter().zip(&kinds).enumerate() {
            check_finite(&format!("twists[{i}]"), t)?;
            let v = Vector3::new(t[0], t[1], t[2]);
            let w = Vector3::new(t[3], t[4], t[5]);
            match kind {
                JointKind::Revolute if (w.norm() - 1.0).abs() > 1e-6 => {
                    return Err(bad(
                        format!("twists[{i}]"),
                        format!("revolute joint needs |w| = 1, got {:.9}", w.norm()),
                    ));
                }
                JointKind::Prismatic if w.norm() > 1e-9 || (v.norm() - 1.0).abs() > 1e-6 => {
                    return Err(bad(
                        format!("twists[{i}]"),
                        format!(
                            "prismatic joint needs w = 0 and |v| = 1, got |w| = {:.3e}, |v| = {:.9}",
                            w.norm(),
                            v.norm()
                        ),
                    ));
                }
                _ => {}
            }
            twists.push(Twist::new(v, w));
        }
        if let Some((i, a)) = self.alpha.iter().enumerate().find(|(_, a)| a.abs() < 1e-6) {
            return Err(bad(format!("alpha[{i}]"), format!("joint scale {a} is zero")));
        }
        let g_0 = self.g_0.to_pose("g_0")?;
        let tip_offset = match &self.tip_offset {
            Some(p) => p.to_pose("tip_offset")?,
            None => geometry::Pose::identity(),
        };
        let limits = match &self.limits {
            Some(l) => {
                if l.lower.len() != n || l.upper.len() != n {
                    return Err(bad("limits", format!("need {n} lower and upper values")));
                }
                check_finite("limits.lower", &l.lower)?;
                check_finite("limits.upper", &l.upper)?;
                JointLimits::new(l.lower.clone(), l.upper.clone())
            }
            None => arm.nominal(tool).limits(),
        };
        Ok((
            arm,
            tool,
            PoeModel::new(
                kinds,
                twists,
                self.alpha.clone(),
                self.beta.clone(),
                g_0,
                tip_offset,
                limits,
            ),
        ))
    }
}

impl ArmKind {
    /// The nominal chain of this arm (PSM: with `tool`, LND when `None`; ECM: straight scope).
    pub fn nominal(self, tool: Option<PsmTool>) -> crate::DhChain {
        match self {
            ArmKind::Psm => psm_nominal(tool.unwrap_or(PsmTool::Lnd)),
            ArmKind::Ecm => ecm_nominal(EcmScope::Straight),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_field_errors() {
        let model = psm_nominal(PsmTool::Hook).to_poe();
        let file = ModelFile::from_model(ArmKind::Psm, Some(PsmTool::Hook), &model);
        let text = file.to_json();
        let (arm, tool, back) = ModelFile::from_json(&text).unwrap().to_model().unwrap();
        assert_eq!(arm, ArmKind::Psm);
        assert_eq!(tool, Some(PsmTool::Hook));
        let q = [0.3, -0.2, 0.1, 0.5, -0.4, 0.2];
        assert!((back.fk(&q).translation - model.fk(&q).translation).norm() < 1e-12);

        let mut f = file.clone();
        f.twists[1][3] = 2.0;
        let err = f.to_model().unwrap_err().to_string();
        assert!(err.contains("twists[1]") && err.contains("|w| = 1"), "{err}");

        let mut f = file.clone();
        f.alpha.pop();
        assert!(f.to_model().unwrap_err().to_string().contains("alpha"));

        let mut f = file.clone();
        f.beta[4] = f64::INFINITY;
        assert!(f.to_model().unwrap_err().to_string().contains("beta[4]"));

        let mut f = file.clone();
        f.joints = "RRRRRR".into();
        assert!(f.to_model().unwrap_err().to_string().contains("joints"));

        let err = ModelFile::from_json("{\"arm\":\"psm\"}").unwrap_err().to_string();
        assert!(err.contains("missing field"), "{err}");
    }
}
