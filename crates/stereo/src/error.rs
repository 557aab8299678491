//! The crate's one error type.

use std::path::PathBuf;

/// Everything that can go wrong in this crate; each variant names what the caller must fix.
#[derive(Debug, thiserror::Error)]
pub enum StereoError {
    /// An image file could not be opened or decoded.
    #[error("cannot read image {path}: {source}")]
    ImageRead {
        path: PathBuf,
        #[source]
        source: image::ImageError,
    },
    /// An image could not be encoded for writing.
    #[error("cannot encode image {path}: {source}")]
    ImageWrite {
        path: PathBuf,
        #[source]
        source: image::ImageError,
    },
    /// Left and right images (or an image and a disparity map) must have the same size.
    #[error("size mismatch: left is {left:?} (w, h) but right is {right:?}")]
    SizeMismatch {
        left: (usize, usize),
        right: (usize, usize),
    },
    /// A parameter is outside its allowed range.
    #[error("invalid parameter `{name}`: {reason}")]
    InvalidParameter { name: &'static str, reason: String },
    /// Pixel buffer length does not match width x height x channels.
    #[error("pixel buffer has {got} values but {width}x{height}x{channels} needs {expected}")]
    BufferLength {
        width: usize,
        height: usize,
        channels: usize,
        expected: usize,
        got: usize,
    },
    /// A file could not be read or written.
    #[error("I/O error on {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A PFM file is malformed or of an unsupported kind.
    #[error("malformed PFM file {path}: {reason}")]
    PfmFormat { path: PathBuf, reason: String },
}

/// Shorthand used throughout the crate.
pub type Result<T> = std::result::Result<T, StereoError>;

pub(crate) fn invalid(name: &'static str, reason: impl Into<String>) -> StereoError {
    StereoError::InvalidParameter {
        name,
        reason: reason.into(),
    }
}
