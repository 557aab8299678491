//! ROS 2 backend (CRTK topics over pure-Rust DDS, no ROS installation) for dVRK arms.
//!
//! - [`msg`]: the ROS 2 messages dVRK speaks, with hand-written CDR ([`cdr`]) checked against
//!   golden bytes from an independent serializer; decoding outside bytes never panics and
//!   every error names the message and field.
//! - [`DvrkArm`]: a PSM or ECM as a [`devices::Arm`] on its CRTK topics (`/PSM1/measured_js`,
//!   `servo_jp`, `state_command`, ...) with dVRK's QoS (reliable, volatile, keep-last 1), and
//!   what dVRK lacks: our own heartbeat / dead-man (no valid `measured_js` within
//!   [`DvrkArmConfig::state_timeout_s`]: reads fail, motion is refused), zero stamps treated as
//!   invalid, and FAULT terminal for the connection.
//! - [`DvrkStereoCamera`]: a [`devices::StereoCamera`] from left/right `sensor_msgs/Image`
//!   topics (+ `camera_info`), paired by header stamp within [`DvrkStereoConfig::max_skew_s`];
//!   `rgb8`, `bgr8` and `mono8` converted to RGB ([`image_to_rgb`], [`pair_by_stamp`]).
//! - [`udp`]: the same [`DvrkArm`] without ROS 2, through sawSocketStreamer's UDP JSON
//!   ([`DvrkArm::udp`]); its `operating_state` and `state_command` formats are unverified.
//! - [`serve`]: the other side, dVRK-compatible servers: [`serve::ArmServer`] (any
//!   [`devices::Arm`] on the same topics, types and QoS), [`serve::StereoServer`] (any
//!   [`devices::StereoCamera`] as `rgb8` images + `camera_info`, best effort) and
//!   [`serve::SimServer`], a simulated robot's graph in real time (`dissect sim serve --ros2`).
//! - [`wire`]: our CDR under RustDDS, ROS 2 topic and type names.
//!
//! ## ROS 2 distributions
//!
//! There is no distro feature or setting, because nothing these messages use differs between
//! Humble and Jazzy (or Iron, Rolling): `builtin_interfaces/Time`, `std_msgs/Header`,
//! `Empty`, `String`, `Bool`, `sensor_msgs/JointState`, `Image`, `CameraInfo` (lower-case
//! `d`, `k`, `r`, `p` since Foxy), `geometry_msgs/PoseStamped` have the same fields in both,
//! and the DDS naming (`rt/...`, `pkg::msg::dds_::Name_`) and XCDR1 little-endian CDR are the
//! same. `crtk_msgs` (`OperatingState`, `StringStamped`) is not part of a distro: its layout
//! follows the crtk_msgs release dVRK is built with (header, state, is_homed, is_busy).
//! One known difference we have not tested: from Iron on, nodes announce a type hash
//! (`RIHS01_...`) in their discovery data; we send none. We believe Jazzy matches peers
//! without one (as it must for non-ROS DDS), but have not checked it against a Jazzy node.
//!
//! What has actually been tested: this crate against itself (RustDDS on both sides) over
//! loopback in `cargo test`, and by hand the arm topics against Eclipse Cyclone DDS's Python
//! binding (`tests/interop`). Not against a ROS 2 Humble or Jazzy installation, Fast DDS, a
//! real camera driver or a real dVRK.
//!
//! Stereo pairs match by stamp, never by arrival:
//!
//! ```
//! // Left and right stamps (s) of the buffered images; the newest left has no partner
//! // within 5 ms, so the pair at 0.066 s is the newest one.
//! let left = [0.000, 0.033, 0.066, 0.100];
//! let right = [0.000, 0.033, 0.067, 0.120];
//! assert_eq!(dvrk::pair_by_stamp(&left, &right, 0.005, None), Some((2, 2)));
//! // Never the same pair twice: after it, nothing pairs yet.
//! assert_eq!(dvrk::pair_by_stamp(&left, &right, 0.005, Some(0.066)), None);
//! ```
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
mod clock;
mod error;
pub mod msg;
pub mod serve;
mod stereo;
pub mod udp;
pub mod wire;

pub use arm::{crtk_state_name, parse_crtk_state, DvrkArm, DvrkArmConfig, ECM_JOINTS, PSM_JOINTS};
pub use clock::RosClock;
pub use error::DvrkError;
pub use stereo::{image_to_rgb, nearest_skew, pair_by_stamp, DvrkStereoCamera, DvrkStereoConfig};
