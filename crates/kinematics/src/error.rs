//! The kinematics crate's one error type.

/// Everything that can go wrong in kinematics, with the numbers that failed.
#[derive(Debug, thiserror::Error)]
pub enum KinematicsError {
    /// The number of joint values does not match the model.
    #[error("expected {expected} joint values for a {joints} arm, got {got}")]
    JointCount {
        expected: usize,
        got: usize,
        joints: String,
    },
    /// A joint value or target coordinate is NaN or infinite.
    #[error("{field}: value {value} is not finite")]
    NotFinite { field: String, value: f64 },
    /// The IK found no joint values within limits that reach the target.
    #[error(
        "target unreachable within joint limits: best position error {position_error_m:.3e} m, \
         rotation error {rotation_error_rad:.3e} rad after {iterations} iterations"
    )]
    Unreachable {
        position_error_m: f64,
        rotation_error_rad: f64,
        iterations: usize,
        /// The closest in-limit joint values found (never to be commanded as if solved).
        q_best: Vec<f64>,
    },
    /// A model file that is malformed; `field` names the offending part.
    #[error("model {field}: {message}")]
    BadModel { field: String, message: String },
    /// A model file could not be parsed at all.
    #[error("model file is not valid JSON for a dissect arm model: {0}")]
    Parse(#[from] serde_json::Error),
    /// Geometric data (a pose) in a model was invalid.
    #[error(transparent)]
    Geometry(#[from] geometry::GeometryError),
}
