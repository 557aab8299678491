//! The crate's one error type.

use std::path::PathBuf;

/// Everything that can go wrong in this crate. Messages name the offending item and field so
/// that a broken dataset can be fixed without a debugger.
#[derive(Debug, thiserror::Error)]
pub enum PerceptionError {
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The text is not JSON at all.
    #[error("{origin}: not valid JSON: {source}")]
    Json {
        origin: String,
        #[source]
        source: serde_json::Error,
    },
    /// A JSON document is well formed but one of its items breaks the COCO format, e.g.
    /// `annotation 17: field "bbox": expected 4 numbers, got 3`.
    #[error("{item}: field \"{field}\": {problem}")]
    InvalidField {
        item: String,
        field: String,
        problem: String,
    },
    /// A run-length encoded mask that cannot be decoded or does not cover its image.
    #[error("bad RLE: {0}")]
    InvalidRle(String),
    /// Evaluation parameters or inputs that cannot be evaluated together.
    #[error("COCO evaluation: {0}")]
    Evaluation(String),
    /// An image that cannot be used (wrong size, undecodable), named in the message.
    #[error("{0}")]
    Image(String),
    /// An image or image file that cannot be used (the `imaging` crate's error, naming the file).
    #[error(transparent)]
    ImageFile(#[from] imaging::ImageError),
    /// A model file that cannot be read or does not match the network it should fill.
    #[error("model {path}: {problem}")]
    Model { path: PathBuf, problem: String },
    /// Training options or data that cannot train a model.
    #[error("training: {0}")]
    Training(String),
}

/// Shorthand used across the crate.
pub type Result<T, E = PerceptionError> = std::result::Result<T, E>;
