//! The crate's one error type.

/// Everything that can go wrong when planning a boundary path; each variant names what the
/// caller must fix.
#[derive(Debug, thiserror::Error)]
pub enum PlanningError {
    /// The label image and the disparity map must cover the same pixels.
    #[error("size mismatch: labels are {labels:?} (w, h) but the disparity map is {disparity:?}")]
    SizeMismatch {
        labels: (usize, usize),
        disparity: (usize, usize),
    },
    /// A parameter is outside its allowed range.
    #[error("invalid parameter `{name}` = {value}: {reason}")]
    InvalidParameter {
        name: &'static str,
        value: String,
        reason: &'static str,
    },
}

/// Shorthand used throughout the crate.
pub type Result<T> = std::result::Result<T, PlanningError>;

pub(crate) fn invalid(name: &'static str, value: impl std::fmt::Display, reason: &'static str) -> PlanningError {
    PlanningError::InvalidParameter {
        name,
        value: value.to_string(),
        reason,
    }
}
