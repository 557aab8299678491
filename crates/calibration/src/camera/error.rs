//! The camera module's error type.

use std::path::PathBuf;

/// What can go wrong while detecting boards, calibrating cameras, rectifying or reading and
/// writing camera files. Every variant names the offending file, view or value.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// An image file could not be read (the `imaging` crate's error, naming the file).
    #[error(transparent)]
    Image(#[from] imaging::ImageError),
    /// Rectification failed (the `stereo` crate's error).
    #[error(transparent)]
    Stereo(#[from] stereo::StereoError),
    /// A camera or calibration file is malformed.
    #[error("{path}: {field}: {message}")]
    Parse {
        path: PathBuf,
        field: String,
        message: String,
    },
    /// An image whose size differs from the others (or from the calibration).
    #[error("{what}: image is {got_width}x{got_height}, expected {expected_width}x{expected_height}")]
    SizeMismatch {
        what: String,
        expected_width: u32,
        expected_height: u32,
        got_width: u32,
        got_height: u32,
    },
    /// A parameter outside its valid range.
    #[error("bad parameter {name} = {value}: {message}")]
    BadParameter {
        name: String,
        value: String,
        message: String,
    },
    /// No chessboard of the requested size was found in a view.
    #[error("{view}: no {cols}x{rows} chessboard found: {message}")]
    BoardNotFound {
        view: String,
        cols: usize,
        rows: usize,
        message: String,
    },
    /// Not enough usable views to calibrate.
    #[error("cannot calibrate: {needed} views needed, {got} usable ({message})")]
    TooFewViews { needed: usize, got: usize, message: String },
    /// The optimisation or a closed-form step failed numerically.
    #[error("calibration failed: {0}")]
    Numerical(String),
}

/// Camera parameters are checked by the model in `geometry`; its complaint becomes a bad
/// parameter here, naming the same field.
impl From<geometry::GeometryError> for CameraError {
    fn from(e: geometry::GeometryError) -> Self {
        match e {
            geometry::GeometryError::Camera { field, value, message } => CameraError::BadParameter {
                name: field,
                value,
                message,
            },
            geometry::GeometryError::NotFinite { field, value } => CameraError::bad(&field, value, "must be finite"),
            other @ geometry::GeometryError::NotARotation { .. } => CameraError::bad("rotation", "", other.to_string()),
        }
    }
}

impl CameraError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        CameraError::Io {
            path: path.into(),
            source,
        }
    }

    pub(crate) fn bad(name: &str, value: impl ToString, message: impl Into<String>) -> Self {
        CameraError::BadParameter {
            name: name.to_string(),
            value: value.to_string(),
            message: message.into(),
        }
    }
}
