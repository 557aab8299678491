//! The calibration crate's one error type.

/// What can go wrong while reading data or calibrating, naming the offending item.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationError {
    /// A dataset that is malformed: `field` names the sample index and field.
    #[error("dataset {field}: {message}")]
    BadData { field: String, message: String },
    /// A dataset that could not be parsed.
    #[error("dataset is not valid JSON for a dissect arm-calibration dataset: {0}")]
    Parse(#[from] serde_json::Error),
    /// The data do not contain what the fit needs (e.g. a joint was never swept).
    #[error("cannot calibrate: {0}")]
    Insufficient(String),
    /// The optimisation failed numerically.
    #[error("calibration diverged: {0}")]
    Numerical(String),
    #[error(transparent)]
    Kinematics(#[from] kinematics::KinematicsError),
    #[error(transparent)]
    Geometry(#[from] geometry::GeometryError),
}
