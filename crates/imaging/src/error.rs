//! The crate's one error type.

use std::path::PathBuf;

/// What can go wrong with an image or an image file; each variant names what to fix.
#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    /// A pixel buffer's length does not match `width * height * channels`.
    #[error("a {width}x{height} image with {channels} channel(s) needs {expected} values, got {got}")]
    BufferLength {
        width: usize,
        height: usize,
        channels: usize,
        expected: usize,
        got: usize,
    },
    /// A size that must be positive (or images that must match) is not.
    #[error("invalid size: {0}")]
    Size(String),
    /// Two images that must have the same size do not.
    #[error("size mismatch: {what}: {left:?} against {right:?} (width, height)")]
    SizeMismatch {
        what: &'static str,
        left: (usize, usize),
        right: (usize, usize),
    },
    /// A PNG or JPEG file could not be read or decoded.
    #[error("cannot read image {path}: {source}")]
    Decode {
        path: PathBuf,
        #[source]
        source: image::ImageError,
    },
    /// An image could not be encoded.
    #[error("cannot encode image {path}: {source}")]
    Encode {
        path: PathBuf,
        #[source]
        source: image::ImageError,
    },
    /// A file could not be read, written or renamed into place.
    #[error("I/O error on {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A PFM file is malformed or of another kind than asked for.
    #[error("malformed PFM file {path}: {reason}")]
    Pfm { path: PathBuf, reason: String },
}

/// Shorthand used throughout the crate.
pub type Result<T> = std::result::Result<T, ImageError>;
