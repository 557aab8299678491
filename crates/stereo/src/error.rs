//! The crate's one error type.

/// Everything that can go wrong in this crate; each variant names what the caller must fix.
#[derive(Debug, thiserror::Error)]
pub enum StereoError {
    /// An image, an image file or a PFM/PLY file (the `imaging` crate's error, naming the file).
    #[error(transparent)]
    Image(#[from] imaging::ImageError),
    /// Left and right images (or an image and a disparity map) must have the same size.
    #[error("size mismatch: left is {left:?} (w, h) but right is {right:?}")]
    SizeMismatch {
        left: (usize, usize),
        right: (usize, usize),
    },
    /// A camera model with a bad parameter (the field is named, e.g. `left.fx`).
    #[error(transparent)]
    Camera(#[from] geometry::GeometryError),
    /// A rectification that cannot be computed for these cameras.
    #[error("rectification failed: {0}")]
    Numerical(String),
    /// A parameter is outside its allowed range.
    #[error("invalid parameter `{name}`: {reason}")]
    InvalidParameter { name: &'static str, reason: String },
}

/// Shorthand used throughout the crate.
pub type Result<T> = std::result::Result<T, StereoError>;

pub(crate) fn invalid(name: &'static str, reason: impl Into<String>) -> StereoError {
    StereoError::InvalidParameter {
        name,
        reason: reason.into(),
    }
}
