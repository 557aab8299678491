//! The marker module's error type.

/// What can go wrong while loading marker data, detecting markers or estimating their pose.
/// Every variant names the offending file, field or value.
#[derive(Debug, thiserror::Error)]
pub enum MarkerError {
    /// A file could not be read.
    #[error("cannot read {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    /// An image file could not be read (the `imaging` crate's error, naming the file).
    #[error(transparent)]
    Image(#[from] imaging::ImageError),
    /// An image that cannot hold a marker (empty or too small).
    #[error("image {what}: {message}")]
    BadImage { what: String, message: String },
    /// The dictionary file is malformed: `field` names the dictionary and field.
    #[error("dictionary file {field}: {message}")]
    BadDictionary { field: String, message: String },
    /// The dictionary file is not valid JSON.
    #[error("dictionary file is not valid JSON: {0}")]
    DictionaryJson(#[from] serde_json::Error),
    /// A dictionary name that the file does not define.
    #[error("unknown marker dictionary {name:?}; known: {known}")]
    UnknownDictionary { name: String, known: String },
    /// A marker id outside the dictionary.
    #[error("marker id {id} is not in dictionary {dictionary} ({count} markers)")]
    UnknownId {
        id: usize,
        dictionary: String,
        count: usize,
    },
    /// A parameter outside its valid range: `name` is the parameter, `value` what was given.
    #[error("bad parameter {name} = {value}: {message}")]
    BadParameter {
        name: String,
        value: String,
        message: String,
    },
    /// The camera file is malformed: `field` names the entry.
    #[error("camera file {path}, {field}: {message}")]
    BadCamera {
        path: String,
        field: String,
        message: String,
    },
    /// Pose averaging or estimation had nothing (or too little) to work with.
    #[error("cannot estimate pose: {0}")]
    Insufficient(String),
}

impl MarkerError {
    pub(crate) fn param(name: &str, value: impl std::fmt::Display, message: &str) -> Self {
        MarkerError::BadParameter {
            name: name.to_string(),
            value: value.to_string(),
            message: message.to_string(),
        }
    }
}
