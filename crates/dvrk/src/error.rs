//! The crate's one error type: undecodable bytes (naming message and field), DDS link
//! failures and bad configuration. Converts into [`devices::DeviceError`] for the traits.

use devices::DeviceError;

/// What failed. Decoding errors name a field by its path, e.g.
/// `sensor_msgs/JointState.header.frame_id`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DvrkError {
    #[error("{message}: encapsulation header {found:02x?} is not little-endian CDR (00 01)")]
    Encapsulation { message: &'static str, found: Vec<u8> },
    #[error("{field}: truncated: needs {needed} bytes at offset {offset}, only {available} left")]
    Truncated {
        field: String,
        offset: usize,
        needed: usize,
        available: usize,
    },
    #[error("{field}: length {length} does not fit in the {available} bytes left")]
    Length {
        field: String,
        length: u64,
        available: usize,
    },
    #[error("{field}: {reason}")]
    BadValue { field: String, reason: String },
    #[error("{message}: {extra} bytes left over after the message")]
    TrailingBytes { message: &'static str, extra: usize },
    /// The DDS participant, a reader or a writer could not be created or used.
    #[error("{device}: link failed: {message}")]
    Link { device: String, message: String },
    /// A configuration that cannot work (e.g. a topic name ROS 2 refuses).
    #[error("{device}: bad configuration: {field}: {message}")]
    Config {
        device: String,
        field: String,
        message: String,
    },
}

impl From<DvrkError> for DeviceError {
    fn from(e: DvrkError) -> Self {
        match e {
            DvrkError::Link { device, message } => DeviceError::Link { device, message },
            DvrkError::Config { device, field, message } => DeviceError::Config { device, field, message },
            other => DeviceError::Link {
                device: "dvrk".into(),
                message: other.to_string(),
            },
        }
    }
}
