//! Rigid-body geometry for dissect: SE(3) poses, twists, exponential and logarithm maps,
//! Product-of-Exponentials chains, adjoints, the seed paper's pose distance, and the one camera
//! model ([`CameraModel`]: pinhole with radial-tangential distortion, see [`camera`]).
//!
//! Conventions (shared by every crate):
//! - `g_ab` is the pose of frame B expressed in frame A, so `p_a = g_ab * p_b` and inner letters
//!   cancel: `g_et = g_es * g_sh * g_hr * g_rt`.
//! - Twists are `[v; w]` (Murray, Li and Sastry): linear part first, angular part second. For a
//!   revolute joint `|w| = 1` and `v = -w x p` for a point `p` on the axis (plus `h w` for a
//!   screw of pitch `h`); for a prismatic joint `w = 0` and `|v| = 1`.
//! - SI units: metres and radians, in memory and in files.
//!
//! ```
//! use geometry::{Pose, Twist, pose_distance};
//! use nalgebra::Vector3;
//!
//! // A revolute joint about z through the point (0.1, 0, 0), turned by 90 degrees.
//! let xi = Twist::revolute(Vector3::z(), Vector3::new(0.1, 0.0, 0.0));
//! let g = xi.exp(std::f64::consts::FRAC_PI_2);
//! let p = g.transform_point(&Vector3::new(0.2, 0.0, 0.0));
//! assert!((p - Vector3::new(0.1, 0.1, 0.0)).norm() < 1e-12);
//! // exp and log are inverse of each other.
//! let back = g.log();
//! assert!((back.w - xi.w * std::f64::consts::FRAC_PI_2).norm() < 1e-12);
//! assert!(pose_distance(&g, &Pose::identity()) > 0.0);
//! ```

pub mod camera;
mod pose;
mod quaternion;
mod so3;
mod stats;
mod twist;

pub use camera::CameraModel;
pub use pose::{mean_pose, nearest_rotation, pose_distance, Pose, PoseFile, ROTATION_WEIGHT, TRANSLATION_WEIGHT};
pub use quaternion::{quaternion_from_rotation, rotation_angle_between};
pub use so3::{hat, so3_exp, so3_log, tangent_basis};
pub use stats::median;
pub use twist::{product_of_exponentials, Adjoint, Twist};

pub use nalgebra::{Matrix3, Matrix6, Rotation3, UnitQuaternion, Vector3, Vector6};

/// Errors from reading geometric data that came from outside the process.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum GeometryError {
    /// A number that must be finite was NaN or infinite.
    #[error("{field}: value {value} is not finite")]
    NotFinite { field: String, value: f64 },
    /// A rotation matrix that is not orthonormal with determinant +1.
    #[error("{field}: not a rotation matrix (|R^T R - I| = {orthogonality_error:.3e}, det = {det:.6})")]
    NotARotation {
        field: String,
        orthogonality_error: f64,
        det: f64,
    },
    /// A camera parameter outside its valid range (`field` names it, e.g. `left.fx`).
    #[error("bad camera parameter {field} = {value}: {message}")]
    Camera {
        field: String,
        value: String,
        message: String,
    },
}

impl GeometryError {
    pub(crate) fn camera(field: &str, value: impl ToString, message: &str) -> Self {
        GeometryError::Camera {
            field: field.to_string(),
            value: value.to_string(),
            message: message.to_string(),
        }
    }
}
