//! ROS 2 backend (CRTK topics over pure-Rust DDS, no ROS installation) for dVRK arms.
//!
//! - [`msg`]: the ROS 2 messages dVRK speaks, with hand-written CDR ([`cdr`]) checked against
//!   golden bytes from an independent serializer; decoding outside bytes never panics and
//!   every error names the message and field.
//! - [`DvrkArm`]: a PSM or ECM as a [`devices::Arm`] on its CRTK topics (`/PSM1/measured_js`,
//!   `servo_jp`, `state_command`, ...) with dVRK's QoS (reliable, volatile, keep-last 1).
//! - [`fake::FakeArmNode`]: any [`devices::Arm`] served on the same topics, for loopback tests
//!   and the simulator's ROS 2 graph.
//! - [`wire`]: our CDR under RustDDS, ROS 2 topic and type names.
//!
//! Messages encode to the bytes ROS 2 sends, header included:
//!
//! ```
//! use dvrk::msg::{RosMessage, StringStamped, Header, Time};
//!
//! let command = StringStamped {
//!     header: Header { stamp: Time { sec: 1, nanosec: 0 }, frame_id: String::new() },
//!     string: "home".into(),
//! };
//! let bytes = command.to_cdr();
//! assert_eq!(&bytes[..4], &[0, 1, 0, 0]); // little-endian CDR
//! assert_eq!(StringStamped::from_cdr(&bytes).unwrap(), command);
//! // Bytes from outside are checked, never trusted:
//! let err = StringStamped::from_cdr(&bytes[..bytes.len() - 3]).unwrap_err();
//! assert!(err.to_string().starts_with("crtk_msgs/StringStamped.string"));
//! ```

mod arm;
pub mod cdr;
mod error;
pub mod fake;
pub mod msg;
pub mod wire;

pub use arm::{crtk_state_name, parse_crtk_state, DvrkArm, DvrkArmConfig, ECM_JOINTS, PSM_JOINTS};
pub use error::DvrkError;
