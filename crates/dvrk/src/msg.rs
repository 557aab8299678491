//! The ROS 2 messages dVRK speaks, written by hand with their CDR layout (no ROS installation,
//! no code generation). Field order and types follow the `.msg` definitions of Humble and later.

use crate::cdr::{CdrReader, CdrWriter, CDR_LE_HEADER};
use crate::DvrkError;

/// A ROS 2 message with a hand-written CDR body.
pub trait RosMessage: Sized {
    /// Package, e.g. `"sensor_msgs"`.
    const PACKAGE: &'static str;
    /// Type name inside the package, e.g. `"JointState"`.
    const NAME: &'static str;
    /// `package/Name`, used in decoding errors.
    const FULL_NAME: &'static str;

    fn write_body(&self, w: &mut CdrWriter);
    fn read_body(r: &mut CdrReader<'_>) -> Result<Self, DvrkError>;

    /// The CDR body, without the encapsulation header (what a DDS writer sends after its own).
    fn to_cdr_body(&self) -> Vec<u8> {
        let mut w = CdrWriter::new();
        self.write_body(&mut w);
        w.into_body()
    }

    /// The serialized message: encapsulation header and body.
    fn to_cdr(&self) -> Vec<u8> {
        let mut out = CDR_LE_HEADER.to_vec();
        out.extend(self.to_cdr_body());
        out
    }

    /// Decodes a body. Up to 3 trailing bytes are accepted (writers may pad the end to 4 bytes);
    /// more mean the bytes are some other message.
    fn from_cdr_body(body: &[u8]) -> Result<Self, DvrkError> {
        let mut r = CdrReader::new(body, Self::FULL_NAME);
        let message = Self::read_body(&mut r)?;
        if r.remaining() > 3 {
            return Err(DvrkError::TrailingBytes {
                message: Self::FULL_NAME,
                extra: r.remaining(),
            });
        }
        Ok(message)
    }

    /// Decodes a serialized message (encapsulation header and body).
    fn from_cdr(bytes: &[u8]) -> Result<Self, DvrkError> {
        match bytes {
            [0x00, 0x01, _, _, body @ ..] => Self::from_cdr_body(body),
            _ => Err(DvrkError::Encapsulation {
                message: Self::FULL_NAME,
                found: bytes.iter().take(2).copied().collect(),
            }),
        }
    }
}

macro_rules! ros_type {
    ($pkg:literal, $name:literal) => {
        const PACKAGE: &'static str = $pkg;
        const NAME: &'static str = $name;
        const FULL_NAME: &'static str = concat!($pkg, "/", $name);
    };
}

/// `builtin_interfaces/Time`: seconds and nanoseconds since the Unix epoch (ROS time).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    /// dVRK's "invalid" marker (since 2.4 data is always published; zero means not valid).
    pub fn is_zero(&self) -> bool {
        self.sec == 0 && self.nanosec == 0
    }

    pub fn as_secs_f64(&self) -> f64 {
        f64::from(self.sec) + f64::from(self.nanosec) * 1e-9
    }

    /// Seconds to a stamp (floor, so that nanoseconds stay in [0, 1e9)); out of range saturates.
    pub fn from_secs_f64(t_s: f64) -> Self {
        if !t_s.is_finite() {
            return Self::default();
        }
        let sec = t_s.floor();
        let nanosec = ((t_s - sec) * 1e9).round().min(999_999_999.0) as u32;
        Self {
            sec: sec.clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32,
            nanosec,
        }
    }

    /// The system's wall-clock time (what ROS 2 nodes stamp headers with).
    pub fn now() -> Self {
        let since = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap_or_default();
        Self {
            sec: i32::try_from(since.as_secs()).unwrap_or(i32::MAX),
            nanosec: since.subsec_nanos(),
        }
    }

    fn write(&self, w: &mut CdrWriter) {
        w.i32(self.sec);
        w.u32(self.nanosec);
    }

    fn read(r: &mut CdrReader<'_>) -> Result<Self, DvrkError> {
        let sec = r.i32("sec")?;
        let nanosec = r.u32("nanosec")?;
        Ok(Self { sec, nanosec })
    }
}

impl RosMessage for Time {
    ros_type!("builtin_interfaces", "Time");
    fn write_body(&self, w: &mut CdrWriter) {
        self.write(w);
    }
    fn read_body(r: &mut CdrReader<'_>) -> Result<Self, DvrkError> {
        Self::read(r)
    }
}

/// `std_msgs/Header`.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

impl Header {
    /// A header stamped now.
    pub fn now(frame_id: impl Into<String>) -> Self {
        Self {
            stamp: Time::now(),
            frame_id: frame_id.into(),
        }
    }

    fn write(&self, w: &mut CdrWriter) {
        self.stamp.write(w);
        w.string(&self.frame_id);
    }

    fn read(r: &mut CdrReader<'_>) -> Result<Self, DvrkError> {
        let stamp = r.nested("stamp", Time::read)?;
        let frame_id = r.string("frame_id")?;
        Ok(Self { stamp, frame_id })
    }
}

impl RosMessage for Header {
    ros_type!("std_msgs", "Header");
    fn write_body(&self, w: &mut CdrWriter) {
        self.write(w);
    }
    fn read_body(r: &mut CdrReader<'_>) -> Result<Self, DvrkError> {
        Self::read(r)
    }
}

fn read_header(r: &mut CdrReader<'_>) -> Result<Header, DvrkError> {
    r.nested("header", Header::read)
}

/// `std_msgs/Bool`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Bool {
    pub data: bool,
}

impl RosMessage for Bool {
    ros_type!("std_msgs", "Bool");
    fn write_body(&self, w: &mut CdrWriter) {
        w.bool(self.data);
    }
    fn read_body(r: &mut CdrReader<'_>) -> Result<Self, DvrkError> {
        Ok(Self { data: r.bool("data")? })
    }
}

/// `std_msgs/String` (named so as not to shadow Rust's `String`).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct StringMsg {
    pub data: String,
}

impl RosMessage for StringMsg {
    ros_type!("std_msgs", "String");
    fn write_body(&self, w: &mut CdrWriter) {
        w.string(&self.data);
    }
    fn read_body(r: &mut CdrReader<'_>) -> Result<Self, DvrkError> {
        Ok(Self {
            data: r.string("data")?,
        })
    }
}

/// `std_msgs/Empty`: IDL structs need a member, so ROS 2 sends one byte
/// (`structure_needs_at_least_one_member`, always 0).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Empty;

impl RosMessage for Empty {
    ros_type!("std_msgs", "Empty");
    fn write_body(&self, w: &mut CdrWriter) {
        w.u8(0);
    }
    fn read_body(r: &mut CdrReader<'_>) -> Result<Self, DvrkError> {
        r.u8("structure_needs_at_least_one_member")?;
        Ok(Self)
    }
}

/// `sensor_msgs/JointState`: names, positions (rad or m), velocities, efforts; any of the
/// arrays may be empty.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct JointState {
    pub header: Header,
    pub name: Vec<String>,
    pub position: Vec<f64>,
    pub velocity: Vec<f64>,
    pub effort: Vec<f64>,
}

impl RosMessage for JointState {
    ros_type!("sensor_msgs", "JointState");
    fn write_body(&self, w: &mut CdrWriter) {
        self.header.write(w);
        w.string_seq(&self.name);
        w.f64_seq(&self.position);
        w.f64_seq(&self.velocity);
        w.f64_seq(&self.effort);
    }
    fn read_body(r: &mut CdrReader<'_>) -> Result<Self, DvrkError> {
        Ok(Self {
            header: read_header(r)?,
            name: r.string_seq("name")?,
            position: r.f64_seq("position")?,
            velocity: r.f64_seq("velocity")?,
            effort: r.f64_seq("effort")?,
        })
    }
}

/// `sensor_msgs/Image`: `step` bytes per row, `encoding` e.g. `"rgb8"`, `"bgr8"`, `"mono8"`.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Image {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: u8,
    pub step: u32,
    pub data: Vec<u8>,
}

impl RosMessage for Image {
    ros_type!("sensor_msgs", "Image");
    fn write_body(&self, w: &mut CdrWriter) {
        self.header.write(w);
        w.u32(self.height);
        w.u32(self.width);
        w.string(&self.encoding);
        w.u8(self.is_bigendian);
        w.u32(self.step);
        w.bytes(&self.data);
    }
    fn read_body(r: &mut CdrReader<'_>) -> Result<Self, DvrkError> {
        Ok(Self {
            header: read_header(r)?,
            height: r.u32("height")?,
            width: r.u32("width")?,
            encoding: r.string("encoding")?,
            is_bigendian: r.u8("is_bigendian")?,
            step: r.u32("step")?,
            data: r.bytes("data")?,
        })
    }
}

/// `sensor_msgs/RegionOfInterest` (inside `CameraInfo`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RegionOfInterest {
    pub x_offset: u32,
    pub y_offset: u32,
    pub height: u32,
    pub width: u32,
    pub do_rectify: bool,
}

impl RegionOfInterest {
    fn write(&self, w: &mut CdrWriter) {
        w.u32(self.x_offset);
        w.u32(self.y_offset);
        w.u32(self.height);
        w.u32(self.width);
        w.bool(self.do_rectify);
    }

    fn read(r: &mut CdrReader<'_>) -> Result<Self, DvrkError> {
        Ok(Self {
            x_offset: r.u32("x_offset")?,
            y_offset: r.u32("y_offset")?,
            height: r.u32("height")?,
            width: r.u32("width")?,
            do_rectify: r.bool("do_rectify")?,
        })
    }
}

/// `sensor_msgs/CameraInfo`: intrinsics `k` (3x3), rectification `r` (3x3) and projection `p`
/// (3x4), row-major; distortion `d` for `distortion_model` (e.g. `"plumb_bob"`).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CameraInfo {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub distortion_model: String,
    pub d: Vec<f64>,
    pub k: [f64; 9],
    pub r: [f64; 9],
    pub p: [f64; 12],
    pub binning_x: u32,
    pub binning_y: u32,
    pub roi: RegionOfInterest,
}

impl CameraInfo {
    /// One side of a calibrated stereo pair as ROS's `camera_calibration` writes it:
    /// `plumb_bob` distortion `d` = [k1, k2, p1, p2, k3] of the raw image with intrinsics
    /// `raw` = [fx, fy, cx, cy] (pixels); `r` (row-major) rotates raw camera coordinates into
    /// the rectified frame; `p` projects with the `rectified` [fx, fy, cx, cy] from the left
    /// rectified frame, this camera `x_m` to its right (0 left, the baseline right: `p[3]` =
    /// -fx * x_m). Header empty (a server stamps it).
    pub fn plumb_bob(
        width: u32,
        height: u32,
        raw: [f64; 4],
        d: [f64; 5],
        r: [f64; 9],
        rectified: [f64; 4],
        x_m: f64,
    ) -> Self {
        let [fx, fy, cx, cy] = raw;
        let [rfx, rfy, rcx, rcy] = rectified;
        Self {
            header: Header::default(),
            height,
            width,
            distortion_model: "plumb_bob".into(),
            d: d.to_vec(),
            k: [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
            r,
            p: [rfx, 0.0, rcx, -rfx * x_m, 0.0, rfy, rcy, 0.0, 0.0, 0.0, 1.0, 0.0],
            binning_x: 0,
            binning_y: 0,
            roi: RegionOfInterest::default(),
        }
    }
}

impl RosMessage for CameraInfo {
    ros_type!("sensor_msgs", "CameraInfo");
    fn write_body(&self, w: &mut CdrWriter) {
        self.header.write(w);
        w.u32(self.height);
        w.u32(self.width);
        w.string(&self.distortion_model);
        w.f64_seq(&self.d);
        w.f64_array(&self.k);
        w.f64_array(&self.r);
        w.f64_array(&self.p);
        w.u32(self.binning_x);
        w.u32(self.binning_y);
        self.roi.write(w);
    }
    fn read_body(r: &mut CdrReader<'_>) -> Result<Self, DvrkError> {
        Ok(Self {
            header: read_header(r)?,
            height: r.u32("height")?,
            width: r.u32("width")?,
            distortion_model: r.string("distortion_model")?,
            d: r.f64_seq("d")?,
            k: r.f64_array("k")?,
            r: r.f64_array("r")?,
            p: r.f64_array("p")?,
            binning_x: r.u32("binning_x")?,
            binning_y: r.u32("binning_y")?,
            roi: r.nested("roi", RegionOfInterest::read)?,
        })
    }
}

/// `geometry_msgs/Point`, metres.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Point {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

impl RosMessage for Point {
    ros_type!("geometry_msgs", "Point");
    fn write_body(&self, w: &mut CdrWriter) {
        w.f64_array(&[self.x, self.y, self.z]);
    }
    fn read_body(r: &mut CdrReader<'_>) -> Result<Self, DvrkError> {
        Ok(Self {
            x: r.f64("x")?,
            y: r.f64("y")?,
            z: r.f64("z")?,
        })
    }
}

/// `geometry_msgs/Quaternion` (x, y, z, w order, as ROS sends it).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

impl Default for Quaternion {
    /// The identity rotation (ROS's default too).
    fn default() -> Self {
        Self {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }
    }
}

impl RosMessage for Quaternion {
    ros_type!("geometry_msgs", "Quaternion");
    fn write_body(&self, w: &mut CdrWriter) {
        w.f64_array(&[self.x, self.y, self.z, self.w]);
    }
    fn read_body(r: &mut CdrReader<'_>) -> Result<Self, DvrkError> {
        Ok(Self {
            x: r.f64("x")?,
            y: r.f64("y")?,
            z: r.f64("z")?,
            w: r.f64("w")?,
        })
    }
}

/// `geometry_msgs/Pose`.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Pose {
    pub position: Point,
    pub orientation: Quaternion,
}

impl RosMessage for Pose {
    ros_type!("geometry_msgs", "Pose");
    fn write_body(&self, w: &mut CdrWriter) {
        self.position.write_body(w);
        self.orientation.write_body(w);
    }
    fn read_body(r: &mut CdrReader<'_>) -> Result<Self, DvrkError> {
        Ok(Self {
            position: r.nested("position", Point::read_body)?,
            orientation: r.nested("orientation", Quaternion::read_body)?,
        })
    }
}

/// `geometry_msgs/PoseStamped` (dVRK's `measured_cp`, `servo_cp`).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PoseStamped {
    pub header: Header,
    pub pose: Pose,
}

impl RosMessage for PoseStamped {
    ros_type!("geometry_msgs", "PoseStamped");
    fn write_body(&self, w: &mut CdrWriter) {
        self.header.write(w);
        self.pose.write_body(w);
    }
    fn read_body(r: &mut CdrReader<'_>) -> Result<Self, DvrkError> {
        Ok(Self {
            header: read_header(r)?,
            pose: r.nested("pose", Pose::read_body)?,
        })
    }
}

/// `crtk_msgs/OperatingState`: `state` is one of DISABLED, ENABLED, PAUSED, FAULT.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct OperatingState {
    pub header: Header,
    pub state: String,
    pub is_homed: bool,
    pub is_busy: bool,
}

impl RosMessage for OperatingState {
    ros_type!("crtk_msgs", "OperatingState");
    fn write_body(&self, w: &mut CdrWriter) {
        self.header.write(w);
        w.string(&self.state);
        w.bool(self.is_homed);
        w.bool(self.is_busy);
    }
    fn read_body(r: &mut CdrReader<'_>) -> Result<Self, DvrkError> {
        Ok(Self {
            header: read_header(r)?,
            state: r.string("state")?,
            is_homed: r.bool("is_homed")?,
            is_busy: r.bool("is_busy")?,
        })
    }
}

/// `crtk_msgs/StringStamped` (dVRK's `state_command`: enable, disable, home, unhome, pause,
/// resume).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct StringStamped {
    pub header: Header,
    pub string: String,
}

impl RosMessage for StringStamped {
    ros_type!("crtk_msgs", "StringStamped");
    fn write_body(&self, w: &mut CdrWriter) {
        self.header.write(w);
        w.string(&self.string);
    }
    fn read_body(r: &mut CdrReader<'_>) -> Result<Self, DvrkError> {
        Ok(Self {
            header: read_header(r)?,
            string: r.string("string")?,
        })
    }
}
