//! The one error type of every device.

use crate::arm::CrtkState;

/// What a device refused or failed to do. Every variant names the device, and where a value
/// was wrong, the value, so a message can tell the user what to fix.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DeviceError {
    /// A motion command sent while the arm is not powered (DISABLED or PAUSED).
    #[error("{device}: not enabled (state {state:?}); enable it first")]
    NotEnabled { device: String, state: CrtkState },
    /// A motion command sent before homing finished.
    #[error("{device}: not homed; home it and wait until it is no longer busy")]
    NotHomed { device: String },
    /// The device is in FAULT (powered off) and refuses commands until enabled again.
    #[error("{device}: fault: {reason}")]
    Fault { device: String, reason: String },
    /// A joint goal that cannot be sent (not finite).
    #[error("{device}: bad command for joint {joint} ({joint_name}): {value} ({reason})")]
    BadCommand {
        device: String,
        joint: usize,
        joint_name: String,
        value: f64,
        reason: String,
    },
    /// A joint goal with the wrong number of joints.
    #[error("{device}: expected {expected} joint values, got {got}")]
    JointCount {
        device: String,
        expected: usize,
        got: usize,
    },
    /// Waited longer than allowed for the device to reach a state.
    #[error("{device}: timed out after {waited_s:.3} s waiting for {what}")]
    Timeout {
        device: String,
        what: String,
        waited_s: f64,
    },
    /// A device configuration that cannot work.
    #[error("{device}: bad configuration: {field}: {message}")]
    Config {
        device: String,
        field: String,
        message: String,
    },
    /// The link to the device failed (serial port, DDS, video stream).
    #[error("{device}: link failed: {message}")]
    Link { device: String, message: String },
}
