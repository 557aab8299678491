//! The control crate's one error type.

use kinematics::KinematicsError;

/// What the controller refused or could not compute, with the values that were wrong.
#[derive(Debug, thiserror::Error)]
pub enum ControlError {
    /// A parameter outside its valid range; `field` names it as in the configuration.
    #[error("{field} = {value}: {reason}")]
    BadParam {
        field: String,
        value: String,
        reason: String,
    },
    /// A PBVS path with no goal points.
    #[error("the path has no goal points")]
    EmptyPath,
    /// A point (a path goal, a measured tip) with a coordinate that is NaN or infinite.
    #[error("{field} = [{}, {}, {}] is not finite", .value[0], .value[1], .value[2])]
    NotFinite { field: String, value: [f64; 3] },
    /// A joint vector of the wrong length for the arm model.
    #[error("{field}: expected {expected} joint values, got {got}")]
    JointCount { field: String, expected: usize, got: usize },
    /// No joint values within the limits (and the RCM rule) reach the tip goal; the arm must
    /// hold rather than be sent the IK's best guess.
    #[error(
        "no joint values reach the tip goal ({:.5}, {:.5}, {:.5}) m in the PSM base: {source}",
        .goal_r[0], .goal_r[1], .goal_r[2]
    )]
    Unreachable {
        goal_r: [f64; 3],
        #[source]
        source: KinematicsError,
    },
    /// A pose (e.g. the registration) that is not a rigid transform.
    #[error("{field}: {source}")]
    BadPose {
        field: String,
        #[source]
        source: geometry::GeometryError,
    },
    /// A camera-to-arm registration that the given points cannot determine.
    #[error("registration: {reason}")]
    Registration { reason: String },
    /// The wrapped device failed while the supervisor was being set up.
    #[error(transparent)]
    Device(#[from] devices::DeviceError),
}

/// Checks that every coordinate of `p` is finite, naming it `field` otherwise.
pub(crate) fn check_finite(field: &str, p: &nalgebra::Vector3<f64>) -> Result<(), ControlError> {
    if p.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(ControlError::NotFinite {
            field: field.to_string(),
            value: [p.x, p.y, p.z],
        })
    }
}

/// Checks that a parameter is finite and positive.
pub(crate) fn check_positive(field: &str, v: f64) -> Result<(), ControlError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(ControlError::BadParam {
            field: field.to_string(),
            value: v.to_string(),
            reason: "must be positive and finite".into(),
        })
    }
}
