//! The arm-calibration dataset file (`DATA.json`).
//!
//! ```json
//! {"arm":"psm","tool":"hook",
//!  "samples":[{"q":[q1,...,q6],"g_rt":{"position":[x,y,z],"rotation":[[..],[..],[..]]}}, ...],
//!  "heldout":[ same shape ],
//!  "noise":{"position_mm":0.5,"rotation_deg":0.3,"frames_averaged":10},
//!  "seed":1,
//!  "truth":{"model":{ MODEL.json of the true arm in dVRK's base frame B },
//!           "g_rb":{pose of B in the base-marker frame R},
//!           "g_dt":{pose of the tip marker T in dVRK's tip frame D}}}
//! ```
//!
//! `q` are the joint values dVRK reports; `g_rt` is the measured tip-marker pose in the
//! base-marker frame (metres, row-major rotation). `samples` are the calibration sweeps (each
//! joint from its minimum to its maximum with the others at zero); `heldout` are random
//! motions kept for evaluation. `noise`, `seed` and `truth` are only present in simulated data.

use geometry::{Pose, PoseFile};
use kinematics::{ArmKind, ModelFile, PsmTool};
use serde::{Deserialize, Serialize};

use crate::CalibrationError;

/// One observation: joint readings and the measured tip-marker pose.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SampleFile {
    pub q: Vec<f64>,
    pub g_rt: PoseFile,
}

/// Marker noise of simulated data.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NoiseFile {
    pub position_mm: f64,
    pub rotation_deg: f64,
    pub frames_averaged: usize,
}

/// The ground truth of simulated data.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TruthFile {
    pub model: ModelFile,
    pub g_rb: PoseFile,
    pub g_dt: PoseFile,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetFile {
    pub arm: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tool: Option<String>,
    pub samples: Vec<SampleFile>,
    #[serde(default)]
    pub heldout: Vec<SampleFile>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub noise: Option<NoiseFile>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub truth: Option<TruthFile>,
}

/// A validated observation.
#[derive(Clone, Debug, PartialEq)]
pub struct Sample {
    pub q: Vec<f64>,
    pub g_rt: Pose,
}

/// The ground truth in memory.
#[derive(Clone, Debug, PartialEq)]
pub struct Truth {
    /// The true arm in dVRK's base frame B, readings mapped by its alpha and beta.
    pub model: kinematics::PoeModel,
    pub g_rb: Pose,
    pub g_dt: Pose,
}

impl Truth {
    /// The noise-free tip-marker pose for readings `q`.
    pub fn g_rt(&self, q: &[f64]) -> Pose {
        self.g_rb * self.model.fk(q) * self.g_dt
    }
}

/// A validated dataset.
#[derive(Clone, Debug, PartialEq)]
pub struct Dataset {
    pub arm: ArmKind,
    pub tool: Option<PsmTool>,
    pub samples: Vec<Sample>,
    pub heldout: Vec<Sample>,
    pub noise: Option<NoiseFile>,
    pub seed: Option<u64>,
    pub truth: Option<Truth>,
}

fn bad(field: String, message: impl Into<String>) -> CalibrationError {
    CalibrationError::BadData {
        field,
        message: message.into(),
    }
}

fn validate_samples(set: &str, samples: &[SampleFile], dof: usize) -> Result<Vec<Sample>, CalibrationError> {
    samples
        .iter()
        .enumerate()
        .map(|(k, s)| {
            if s.q.len() != dof {
                return Err(bad(
                    format!("{set}[{k}].q"),
                    format!("{} joint values, expected {dof}", s.q.len()),
                ));
            }
            if let Some((i, v)) = s.q.iter().enumerate().find(|(_, v)| !v.is_finite()) {
                return Err(bad(format!("{set}[{k}].q[{i}]"), format!("value {v} is not finite")));
            }
            let g_rt = s.g_rt.to_pose(&format!("{set}[{k}].g_rt"))?;
            Ok(Sample { q: s.q.clone(), g_rt })
        })
        .collect()
}

impl DatasetFile {
    pub fn from_json(text: &str) -> Result<DatasetFile, CalibrationError> {
        Ok(serde_json::from_str(text)?)
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("a dataset always serialises")
    }

    /// Validates every field, naming the sample index and field of the first problem.
    pub fn validate(&self) -> Result<Dataset, CalibrationError> {
        let arm = ArmKind::parse(&self.arm)
            .ok_or_else(|| bad("arm".into(), format!("'{}' is not 'psm' or 'ecm'", self.arm)))?;
        let tool = match &self.tool {
            Some(t) if arm == ArmKind::Psm => {
                Some(PsmTool::parse(t).ok_or_else(|| bad("tool".into(), format!("'{t}' is not lnd, hook or fbf")))?)
            }
            _ => None,
        };
        let dof = arm.joint_pattern().len();
        let samples = validate_samples("samples", &self.samples, dof)?;
        let heldout = validate_samples("heldout", &self.heldout, dof)?;
        let truth = match &self.truth {
            None => None,
            Some(t) => Some(Truth {
                model: t.model.to_model()?.2,
                g_rb: t.g_rb.to_pose("truth.g_rb")?,
                g_dt: t.g_dt.to_pose("truth.g_dt")?,
            }),
        };
        Ok(Dataset {
            arm,
            tool,
            samples,
            heldout,
            noise: self.noise.clone(),
            seed: self.seed,
            truth,
        })
    }
}

impl Dataset {
    pub fn to_file(&self) -> DatasetFile {
        let samples = |set: &[Sample]| {
            set.iter()
                .map(|s| SampleFile {
                    q: s.q.clone(),
                    g_rt: PoseFile::from(&s.g_rt),
                })
                .collect()
        };
        DatasetFile {
            arm: self.arm.name().into(),
            tool: self.tool.map(|t| t.name().into()),
            samples: samples(&self.samples),
            heldout: samples(&self.heldout),
            noise: self.noise.clone(),
            seed: self.seed,
            truth: self.truth.as_ref().map(|t| TruthFile {
                model: ModelFile::from_model(self.arm, self.tool, &t.model),
                g_rb: PoseFile::from(&t.g_rb),
                g_dt: PoseFile::from(&t.g_dt),
            }),
        }
    }
}
