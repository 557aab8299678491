//! Recordings of a robot's sensors as ROS 2 bags (`dissect record`), and the replay of one
//! through perception and planning (`dissect run --replay`), so that a lab debugs on its own
//! data with no arm moving.
//!
//! A recording is one MCAP file in rosbag2's MCAP layout (profile `ros2`), so `ros2 bag info`,
//! `ros2 bag play` and Foxglove open it as they open a bag `ros2 bag record -s mcap` wrote:
//!
//! | topic (default)        | schema name                | what                                   |
//! |------------------------|----------------------------|----------------------------------------|
//! | `/ecm/left/image_raw`  | `sensor_msgs/msg/Image`    | the endoscope's raw left image, `rgb8` |
//! | `/ecm/right/image_raw` | `sensor_msgs/msg/Image`    | the raw right image, the left's stamp  |
//! | `/PSM1/measured_js`    | `sensor_msgs/msg/JointState` | the PSM's measured joints (rad, m)   |
//! | `/energy/state`        | `std_msgs/msg/String`      | `off`, `monopolar` or `bipolar`        |
//!
//! Every schema is `ros2msg` (the `.msg` text, nested types after `=====...` / `MSG: pkg/Type`
//! lines, as rosbag2 writes them); every channel's message encoding is `cdr` (little-endian,
//! with the 4-byte encapsulation header, as a ROS 2 publisher sends it) and carries
//! `offered_qos_profiles` (empty: players fall back to their defaults). Log and publish times
//! are the header stamp in nanoseconds (the device's clock: ROS time on a dVRK, simulated
//! seconds from zero on the simulator). The energy state is a String rather than a Bool so
//! that the mode is kept. Chunks are uncompressed (the `mcap` crate is built without its
//! zstd and lz4 C code), so [`Recording::open`] reads this crate's bags and uncompressed
//! bags from rosbag2 (`ros2 bag record -s mcap` writes uncompressed chunks unless told
//! otherwise); a compressed one is refused by name.
//!
//! The file is written under a temporary name next to the target and renamed when finished:
//! a run that fails or is interrupted leaves no half-written `.mcap` behind.
//!
//! [`Recording::open`] reads the whole file and keeps every decoded frame in memory (about
//! 6 bytes per pixel of a frame): fine for the minutes of a debugging session, not for an
//! hour's bag, which is best cut to the stretch of interest first (`ros2 bag convert`,
//! `mcap filter`).
//!
//! ```
//! use app::recording::{Recorder, Recording, Topics};
//! use devices::{JointState, RgbImage, StereoFrame};
//!
//! let path = std::env::temp_dir().join(format!("doc-{}.mcap", std::process::id()));
//! let mut recorder = Recorder::create(&path, &Topics::default(), &["yaw".into()]).unwrap();
//! let image = RgbImage::new(4, 2, (0..24).collect()).unwrap();
//! let frame = StereoFrame { stamp_s: 1.5, left: image.clone(), right: image };
//! recorder.write_frame(&frame).unwrap();
//! recorder
//!     .write_joint_state(&JointState { stamp_s: 1.5, position: vec![0.1], velocity: vec![] })
//!     .unwrap();
//! recorder.write_energy(1.5, None).unwrap();
//! let counts = recorder.finish().unwrap();
//! assert_eq!(counts.frames, 1);
//!
//! let recording = Recording::open(&path).unwrap();
//! assert_eq!(recording.frames[0].left, frame.left);
//! assert_eq!(recording.joint_states[0].position, vec![0.1]);
//! std::fs::remove_file(&path).unwrap();
//! ```

use std::collections::{BTreeMap, HashMap, HashSet};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use anyhow::{anyhow, bail, Context, Result};
use devices::{EnergyMode, JointState, StereoFrame};
use dvrk::msg::{self, RosMessage};
use geometry::Vector3;
use serde::Serialize;

use crate::procedure::Devices;
use crate::robot::{Backend, RobotConfig};
use crate::run_config::RunConfig;

/// The `sensor_msgs/msg/Image` schema name.
pub const IMAGE_SCHEMA: &str = "sensor_msgs/msg/Image";
/// The `sensor_msgs/msg/JointState` schema name.
pub const JOINT_STATE_SCHEMA: &str = "sensor_msgs/msg/JointState";
/// The energy state's schema name.
pub const STRING_SCHEMA: &str = "std_msgs/msg/String";
/// Schema encoding of ROS 2 `.msg` definitions.
pub const SCHEMA_ENCODING: &str = "ros2msg";
/// Message encoding of ROS 2 messages.
pub const MESSAGE_ENCODING: &str = "cdr";

const TIME_MSG: &str = "int32 sec\nuint32 nanosec\n";
const HEADER_MSG: &str = "builtin_interfaces/Time stamp\nstring frame_id\n";
const IMAGE_MSG: &str =
    "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n";
const JOINT_STATE_MSG: &str =
    "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n";
const STRING_MSG: &str = "string data\n";

/// A `ros2msg` schema: the type's definition, then each nested type's after rosbag2's
/// separator line and `MSG: pkg/Type`.
fn ros2msg(definition: &str, nested: &[(&str, &str)]) -> String {
    let mut text = definition.to_string();
    for (name, body) in nested {
        text.push_str(&format!("\n{}\nMSG: {name}\n{body}", "=".repeat(80)));
    }
    text
}

/// The schema data of `IMAGE_SCHEMA`, `JOINT_STATE_SCHEMA` or `STRING_SCHEMA`.
pub fn schema_text(schema_name: &str) -> Option<String> {
    let stamped = [("std_msgs/Header", HEADER_MSG), ("builtin_interfaces/Time", TIME_MSG)];
    match schema_name {
        IMAGE_SCHEMA => Some(ros2msg(IMAGE_MSG, &stamped)),
        JOINT_STATE_SCHEMA => Some(ros2msg(JOINT_STATE_MSG, &stamped)),
        STRING_SCHEMA => Some(ros2msg(STRING_MSG, &[])),
        _ => None,
    }
}

/// The topics of a recording.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Topics {
    pub left_image: String,
    pub right_image: String,
    pub measured_js: String,
    pub energy: String,
}

impl Default for Topics {
    fn default() -> Self {
        Self {
            left_image: "/ecm/left/image_raw".into(),
            right_image: "/ecm/right/image_raw".into(),
            measured_js: "/PSM1/measured_js".into(),
            energy: "/energy/state".into(),
        }
    }
}

impl Topics {
    /// The topics `[robot.dvrk]` names (its image topics, its arm's `measured_js` under its
    /// namespace): what a lab's `ros2 bag record` of the same robot holds.
    pub fn for_robot(robot: &RobotConfig) -> Self {
        let d = &robot.dvrk;
        Self {
            left_image: d.left_image.clone(),
            right_image: d.right_image.clone(),
            measured_js: format!("{}/{}/measured_js", d.namespace.trim_end_matches('/'), d.arm),
            ..Self::default()
        }
    }
}

/// The energy state's text: `off`, `monopolar`, `bipolar`.
pub fn energy_name(mode: Option<EnergyMode>) -> &'static str {
    match mode {
        None => "off",
        Some(EnergyMode::Monopolar) => "monopolar",
        Some(EnergyMode::Bipolar) => "bipolar",
    }
}

fn parse_energy(text: &str) -> Option<Option<EnergyMode>> {
    match text {
        "off" => Some(None),
        "monopolar" => Some(Some(EnergyMode::Monopolar)),
        "bipolar" => Some(Some(EnergyMode::Bipolar)),
        _ => None,
    }
}

/// How many messages of each kind a recording holds.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct RecordingCounts {
    /// Stereo frames (a left and a right image each).
    pub frames: usize,
    pub joint_states: usize,
    pub energy_states: usize,
}

/// Writes a recording (see the module's docs), under a temporary name until [`Recorder::finish`]
/// renames it; dropped unfinished, it removes the temporary file.
pub struct Recorder {
    writer: Option<mcap::Writer<BufWriter<File>>>,
    tmp: PathBuf,
    path: PathBuf,
    channels: [u16; 4],
    joint_names: Vec<String>,
    sequence: u32,
    counts: RecordingCounts,
}

const LEFT: usize = 0;
const RIGHT: usize = 1;
const JOINTS: usize = 2;
const ENERGY: usize = 3;

impl Recorder {
    /// Starts a recording to `path` on `topics`; `joint_names` name the arm's joints in its
    /// `JointState`s (dVRK's names: [`dvrk::PSM_JOINTS`]).
    pub fn create(path: &Path, topics: &Topics, joint_names: &[String]) -> Result<Recorder> {
        let name = path
            .file_name()
            .ok_or_else(|| anyhow!("{}: not a file name", path.display()))?;
        let tmp = path.with_file_name(format!(".{}.part", name.to_string_lossy()));
        let file = File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
        let mut recorder = Recorder {
            writer: None,
            tmp,
            path: path.to_path_buf(),
            channels: [0; 4],
            joint_names: joint_names.to_vec(),
            sequence: 0,
            counts: RecordingCounts::default(),
        };
        let options = mcap::WriteOptions::new()
            .profile("ros2")
            .library(concat!("dissect ", env!("CARGO_PKG_VERSION")));
        let mut writer = options
            .create(BufWriter::new(file))
            .with_context(|| format!("writing {}", recorder.tmp.display()))?;
        let qos = BTreeMap::from([("offered_qos_profiles".to_string(), String::new())]);
        let mut schema = |name: &str| -> Result<u16> {
            let text = schema_text(name).expect("a known schema");
            Ok(writer.add_schema(name, SCHEMA_ENCODING, text.as_bytes())?)
        };
        let (image, joints, string) = (
            schema(IMAGE_SCHEMA)?,
            schema(JOINT_STATE_SCHEMA)?,
            schema(STRING_SCHEMA)?,
        );
        for (slot, (schema_id, topic)) in [
            (image, &topics.left_image),
            (image, &topics.right_image),
            (joints, &topics.measured_js),
            (string, &topics.energy),
        ]
        .into_iter()
        .enumerate()
        {
            recorder.channels[slot] = writer
                .add_channel(schema_id, topic, MESSAGE_ENCODING, &qos)
                .with_context(|| format!("{}: adding channel {topic}", recorder.tmp.display()))?;
        }
        recorder.writer = Some(writer);
        Ok(recorder)
    }

    fn write(&mut self, slot: usize, stamp_s: f64, data: &[u8]) -> Result<()> {
        let t_ns = devices::seconds_to_ns(stamp_s);
        let header = mcap::records::MessageHeader {
            channel_id: self.channels[slot],
            sequence: self.sequence,
            log_time: t_ns,
            publish_time: t_ns,
        };
        self.sequence = self.sequence.wrapping_add(1);
        let writer = self.writer.as_mut().context("the recording is finished")?;
        writer
            .write_to_known_channel(&header, data)
            .with_context(|| format!("writing {}", self.tmp.display()))
    }

    /// Writes both images of `frame` (`rgb8`, stamped with the frame's stamp).
    pub fn write_frame(&mut self, frame: &StereoFrame) -> Result<()> {
        for (slot, image, frame_id) in [(LEFT, &frame.left, "left"), (RIGHT, &frame.right, "right")] {
            let (w, h) = image.size();
            let message = msg::Image {
                header: msg::Header {
                    stamp: msg::Time::from_secs_f64(frame.stamp_s),
                    frame_id: frame_id.into(),
                },
                height: u32::try_from(h).context("image height")?,
                width: u32::try_from(w).context("image width")?,
                encoding: "rgb8".into(),
                is_bigendian: 0,
                step: u32::try_from(w * 3).context("image row")?,
                data: image.data().to_vec(),
            };
            self.write(slot, frame.stamp_s, &message.to_cdr())?;
        }
        self.counts.frames += 1;
        Ok(())
    }

    /// Writes the arm's joint state.
    pub fn write_joint_state(&mut self, js: &JointState) -> Result<()> {
        let message = msg::JointState {
            header: msg::Header {
                stamp: msg::Time::from_secs_f64(js.stamp_s),
                frame_id: String::new(),
            },
            name: self.joint_names.clone(),
            position: js.position.clone(),
            velocity: js.velocity.clone(),
            effort: Vec::new(),
        };
        self.write(JOINTS, js.stamp_s, &message.to_cdr())?;
        self.counts.joint_states += 1;
        Ok(())
    }

    /// Writes the energy switch's state at `stamp_s`.
    pub fn write_energy(&mut self, stamp_s: f64, mode: Option<EnergyMode>) -> Result<()> {
        let message = msg::StringMsg {
            data: energy_name(mode).into(),
        };
        self.write(ENERGY, stamp_s, &message.to_cdr())?;
        self.counts.energy_states += 1;
        Ok(())
    }

    /// What has been written so far.
    pub fn counts(&self) -> RecordingCounts {
        self.counts
    }

    /// Writes the summary and footer, flushes to disk and renames the file into place.
    pub fn finish(mut self) -> Result<RecordingCounts> {
        let mut writer = self.writer.take().context("the recording is finished")?;
        writer
            .finish()
            .with_context(|| format!("finishing {}", self.tmp.display()))?;
        let file = writer
            .into_inner()
            .into_inner()
            .map_err(|e| anyhow!("flushing {}: {}", self.tmp.display(), e.error()))?;
        file.sync_all()
            .with_context(|| format!("flushing {}", self.tmp.display()))?;
        drop(file);
        std::fs::rename(&self.tmp, &self.path)
            .with_context(|| format!("renaming {} to {}", self.tmp.display(), self.path.display()))?;
        Ok(self.counts)
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        if let Some(mut writer) = self.writer.take() {
            // Unfinished: nothing half-written is left behind.
            let _ = writer.flush();
            drop(writer);
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

/// The energy switch's state at one instant.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct EnergySample {
    pub stamp_s: f64,
    pub mode: Option<EnergyMode>,
}

/// A recording read back: the stereo frames (left and right images paired by stamp), the
/// arm's joint states and the energy states, each in stamp order.
#[derive(Clone, Debug)]
pub struct Recording {
    pub path: PathBuf,
    pub frames: Vec<StereoFrame>,
    pub joint_states: Vec<JointState>,
    /// The joint names of the first joint state.
    pub joint_names: Vec<String>,
    pub energy: Vec<EnergySample>,
    /// Images of either side with no partner within the skew (dropped).
    pub unpaired_images: usize,
}

/// What is checked of a channel on a topic we read.
struct Expected {
    schema: &'static str,
}

impl Recording {
    /// Reads a recording on the default topics, left and right paired within 5 ms.
    pub fn open(path: &Path) -> Result<Recording> {
        Self::open_with(path, &Topics::default(), 0.005)
    }

    /// Reads a recording on `topics`, pairing a left and a right image whose stamps differ
    /// by at most `max_skew_s`. The image topics must be there; joint states and energy
    /// states may be missing (a lab's bag of the endoscope alone replays too).
    pub fn open_with(path: &Path, topics: &Topics, max_skew_s: f64) -> Result<Recording> {
        let file = path.display();
        let bytes = std::fs::read(path).with_context(|| format!("reading recording {file}"))?;
        if !bytes.starts_with(mcap::MAGIC) {
            bail!("{file}: not an MCAP file (it does not start with the MCAP magic)");
        }
        if bytes.len() < 2 * mcap::MAGIC.len() || !bytes.ends_with(mcap::MAGIC) {
            bail!(
                "{file}: truncated MCAP ({} bytes, no footer at its end): was the recording interrupted before it was finished?",
                bytes.len()
            );
        }
        let expected: HashMap<&str, Expected> = HashMap::from([
            (topics.left_image.as_str(), Expected { schema: IMAGE_SCHEMA }),
            (topics.right_image.as_str(), Expected { schema: IMAGE_SCHEMA }),
            (
                topics.measured_js.as_str(),
                Expected {
                    schema: JOINT_STATE_SCHEMA,
                },
            ),
            (topics.energy.as_str(), Expected { schema: STRING_SCHEMA }),
        ]);
        let mut checked: HashSet<u16> = HashSet::new();
        let mut seen_topics: BTreeMap<String, String> = BTreeMap::new();
        let (mut left, mut right) = (Vec::new(), Vec::new());
        let mut joint_states = Vec::new();
        let mut joint_names = None;
        let mut energy = Vec::new();
        let stream = mcap::MessageStream::new(&bytes).with_context(|| format!("{file}: reading the MCAP"))?;
        for (index, message) in stream.enumerate() {
            let message = message.map_err(|e| match e {
                mcap::McapError::UnsupportedCompression(c) => anyhow!(
                    "{file}: chunks compressed with {c:?}: dissect reads uncompressed MCAP only \
                     (`mcap convert` or `ros2 bag convert` can rewrite it uncompressed)"
                ),
                e => anyhow!("{file}: damaged MCAP at message {index}: {e}"),
            })?;
            let channel = &message.channel;
            let topic = channel.topic.as_str();
            let schema_name = channel.schema.as_ref().map(|s| s.name.clone()).unwrap_or_default();
            seen_topics.entry(topic.to_string()).or_insert(schema_name);
            let Some(want) = expected.get(topic) else {
                continue;
            };
            if checked.insert(channel.id) {
                check_channel(&file.to_string(), channel, want)?;
            }
            let at = || format!("{file}: {topic} message {index} (log time {} ns)", message.log_time);
            let data = &message.data;
            if topic == topics.left_image || topic == topics.right_image {
                let image = msg::Image::from_cdr(data).with_context(at)?;
                let stamp_s = image.header.stamp.as_secs_f64();
                let rgb = dvrk::image_to_rgb(&image).with_context(at)?;
                if topic == topics.left_image {
                    left.push((stamp_s, rgb));
                } else {
                    right.push((stamp_s, rgb));
                }
            } else if topic == topics.measured_js {
                let js = msg::JointState::from_cdr(data).with_context(at)?;
                if js.velocity.len() != js.position.len() && !js.velocity.is_empty() {
                    bail!(
                        "{}: sensor_msgs/JointState.velocity has {} values for {} positions",
                        at(),
                        js.velocity.len(),
                        js.position.len()
                    );
                }
                joint_names.get_or_insert_with(|| js.name.clone());
                joint_states.push(JointState {
                    stamp_s: js.header.stamp.as_secs_f64(),
                    position: js.position,
                    velocity: js.velocity,
                });
            } else {
                let state = msg::StringMsg::from_cdr(data).with_context(at)?;
                let mode = parse_energy(&state.data).ok_or_else(|| {
                    anyhow!(
                        "{}: std_msgs/String.data: {:?} is not an energy state (off, monopolar, bipolar)",
                        at(),
                        state.data
                    )
                })?;
                energy.push(EnergySample {
                    stamp_s: devices_stamp(message.publish_time),
                    mode,
                });
            }
        }
        for topic in [&topics.left_image, &topics.right_image] {
            if !seen_topics.contains_key(topic.as_str()) {
                let found: Vec<String> = seen_topics.iter().map(|(t, s)| format!("{t} ({s})")).collect();
                bail!(
                    "{file}: no messages on {topic}; the recording has {}",
                    if found.is_empty() {
                        "no messages".to_string()
                    } else {
                        found.join(", ")
                    }
                );
            }
        }
        let (frames, unpaired_images) = pair_frames(left, right, max_skew_s);
        joint_states.sort_by(|a: &JointState, b| a.stamp_s.total_cmp(&b.stamp_s));
        energy.sort_by(|a: &EnergySample, b| a.stamp_s.total_cmp(&b.stamp_s));
        Ok(Recording {
            path: path.to_path_buf(),
            frames,
            joint_states,
            joint_names: joint_names.unwrap_or_default(),
            energy,
            unpaired_images,
        })
    }
}

fn devices_stamp(t_ns: u64) -> f64 {
    t_ns as f64 * 1e-9
}

fn check_channel(file: &str, channel: &mcap::Channel<'_>, want: &Expected) -> Result<()> {
    let topic = &channel.topic;
    if channel.message_encoding != MESSAGE_ENCODING {
        bail!(
            "{file}: {topic}: message encoding {:?} is not ROS 2's {MESSAGE_ENCODING:?}",
            channel.message_encoding
        );
    }
    let Some(schema) = &channel.schema else {
        bail!("{file}: {topic}: the channel has no schema ({} expected)", want.schema);
    };
    if schema.name != want.schema {
        bail!("{file}: {topic}: schema {:?}, expected {:?}", schema.name, want.schema);
    }
    if schema.encoding != SCHEMA_ENCODING {
        bail!(
            "{file}: {topic}: schema encoding {:?}, expected {SCHEMA_ENCODING:?}",
            schema.encoding
        );
    }
    Ok(())
}

/// Pairs each left image with the right one nearest its stamp, within `max_skew_s`, each
/// used once; returns the frames in stamp order and how many images found no partner.
fn pair_frames(
    mut left: Vec<(f64, devices::RgbImage)>,
    mut right: Vec<(f64, devices::RgbImage)>,
    max_skew_s: f64,
) -> (Vec<StereoFrame>, usize) {
    left.sort_by(|a, b| a.0.total_cmp(&b.0));
    right.sort_by(|a, b| a.0.total_cmp(&b.0));
    let total = left.len() + right.len();
    let mut right: Vec<Option<(f64, devices::RgbImage)>> = right.into_iter().map(Some).collect();
    let mut frames = Vec::new();
    let mut start = 0;
    for (stamp_s, image) in left {
        // Rights before this one's window can never pair with a later left.
        while start < right.len() && right[start].as_ref().is_none_or(|r| r.0 < stamp_s - max_skew_s) {
            start += 1;
        }
        let best = (start..right.len())
            .take_while(|&j| right[j].as_ref().is_none_or(|r| r.0 <= stamp_s + max_skew_s))
            .filter_map(|j| right[j].as_ref().map(|r| (j, (r.0 - stamp_s).abs())))
            .min_by(|a, b| a.1.total_cmp(&b.1));
        if let Some((j, _)) = best {
            let (_, partner) = right[j].take().expect("an unused right image");
            frames.push(StereoFrame {
                stamp_s,
                left: image,
                right: partner,
            });
        }
    }
    let unpaired = total - 2 * frames.len();
    (frames, unpaired)
}

/// When a recording stops.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RecordLimits {
    /// Seconds on the devices' clock.
    pub duration_s: Option<f64>,
    pub frames: Option<usize>,
}

/// What `dissect record` wrote.
#[derive(Clone, Debug, Serialize)]
pub struct RecordSummary {
    pub path: PathBuf,
    pub backend: String,
    pub counts: RecordingCounts,
    /// From the first frame's stamp to the last's, seconds.
    pub duration_s: f64,
    /// Ended by Ctrl-C (the file is finished all the same).
    pub interrupted: bool,
}

/// How far the simulated PSM sways while recording (outer yaw and pitch), radians, and how
/// often, hertz: the joint states and the instrument in the images change, the tip stays
/// well above the tissue.
const SIM_SWAY_RAD: f64 = 0.03;
const SIM_SWAY_HZ: f64 = 0.25;

/// Records the devices of `config.robot` into `out` (see the module's docs), one frame,
/// joint state and energy state every `procedure.period_s`, until `limits` or `stop`
/// (Ctrl-C). On the simulator (`scene`, `seed`, `[camera]`) the PSM, enabled and homed, sways
/// gently about its start pose; on a dVRK the arm is only read, never commanded.
pub fn record(config: &RunConfig, out: &Path, limits: RecordLimits, stop: &AtomicBool) -> Result<RecordSummary> {
    if let Some(d) = limits.duration_s {
        if !(d.is_finite() && d > 0.0) {
            bail!("--duration: {d} s must be positive");
        }
    }
    if limits.frames == Some(0) {
        bail!("--frames: 0; record at least one frame");
    }
    let period_s = config.procedure.period_s;
    if !(period_s.is_finite() && period_s > 0.0) {
        bail!("procedure.period_s: {period_s} must be positive");
    }
    let joint_names: Vec<String> = dvrk::PSM_JOINTS.iter().map(|s| s.to_string()).collect();
    let r = &config.robot;
    match r.backend {
        Backend::Sim => {
            if limits.duration_s.is_none() && limits.frames.is_none() {
                bail!("recording the simulator: give --frames or --duration (simulated time does not wait for Ctrl-C)");
            }
            let world = sim::world::SimWorld::new(&crate::procedure::world_options(config)?)
                .context("building the simulated world")?;
            let (psm, _) = crate::procedure::ready_psm(&world)?;
            let mut sim = crate::sim_devices::SimDevices::new(world, psm);
            let (mut devices, _) = sim.split();
            let recorder = Recorder::create(out, &Topics::default(), &joint_names)?;
            record_devices(&mut devices, recorder, limits, period_s, true, stop, "sim")
        }
        Backend::Dvrk => {
            r.dvrk_arm_config().validate().context("[robot.dvrk]")?;
            r.stereo_config().validate().context("[robot.dvrk]")?;
            let mut rig = crate::robot::DvrkRig::connect(r, stop)?;
            let mut devices = rig.devices();
            let recorder = Recorder::create(out, &Topics::for_robot(r), &joint_names)?;
            record_devices(&mut devices, recorder, limits, period_s, false, stop, "dvrk")
        }
    }
}

/// The recording loop: reads the devices (and on the simulator, `sway`, servoes the PSM
/// about its start pose), writes, waits for the next period.
fn record_devices(
    devices: &mut Devices<'_>,
    mut recorder: Recorder,
    limits: RecordLimits,
    period_s: f64,
    sway: bool,
    stop: &AtomicBool,
    backend: &str,
) -> Result<RecordSummary> {
    let clock = devices.clock;
    let t0 = clock.now_s();
    let start_js = devices.psm.measured_js().context("reading the PSM's measured_js")?;
    let (mut first, mut last) = (None, None);
    let mut interrupted = false;
    for i in 0.. {
        if stop.load(Ordering::SeqCst) {
            interrupted = true;
            break;
        }
        if limits.frames.is_some_and(|n| i >= n) {
            break;
        }
        let t = clock.now_s();
        if limits.duration_s.is_some_and(|d| t - t0 >= d) {
            break;
        }
        let frame = devices.camera.capture().context("capturing a stereo frame")?;
        let js = devices.psm.measured_js().context("reading the PSM's measured_js")?;
        let mode = devices.energy.state().context("reading the energy switch's state")?;
        recorder.write_frame(&frame)?;
        recorder.write_joint_state(&js)?;
        recorder.write_energy(frame.stamp_s, mode)?;
        first.get_or_insert(frame.stamp_s);
        last = Some(frame.stamp_s);
        if sway {
            let phase = 2.0 * std::f64::consts::PI * SIM_SWAY_HZ * (t - t0 + period_s);
            let mut goal = start_js.position.clone();
            goal[0] += SIM_SWAY_RAD * phase.sin();
            goal[1] += 0.5 * SIM_SWAY_RAD * (2.0 * phase).sin();
            devices.psm.servo_jp(&goal).context("moving the simulated PSM")?;
        }
        clock.sleep_until(t0 + (i + 1) as f64 * period_s);
    }
    let path = recorder.path.clone();
    let counts = recorder.finish()?;
    Ok(RecordSummary {
        path,
        backend: backend.into(),
        counts,
        duration_s: match (first, last) {
            (Some(a), Some(b)) => b - a,
            _ => 0.0,
        },
        interrupted,
    })
}

/// How a replay goes through a recording.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ReplayOptions {
    /// Plan every Nth frame (1: all).
    pub every: usize,
    /// At most this many overlay pictures, spread over the frames planned.
    pub overlays: usize,
}

impl Default for ReplayOptions {
    fn default() -> Self {
        Self { every: 1, overlays: 4 }
    }
}

/// A detection in a replayed frame.
#[derive(Clone, Debug, Serialize)]
pub struct Detection {
    pub name: &'static str,
    pub score: f64,
    /// Pixels (tissues only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub area_px: Option<usize>,
}

/// One replayed frame.
#[derive(Clone, Debug, Serialize)]
pub struct ReplayFrame {
    /// The frame's index in the recording.
    pub index: usize,
    pub stamp_s: f64,
    /// Why no plan was made (the boundary not found, ...).
    pub error: Option<String>,
    /// The boundary's goal points, our camera frame C, metres.
    pub goal_points_c: Vec<[f64; 3]>,
    pub boundary_goal_points: usize,
    pub plan_ms: f64,
    pub tissues: Vec<Detection>,
    pub instruments: Vec<Detection>,
    /// The overlay picture's file name in the output folder, if one was drawn.
    pub overlay: Option<String>,
}

/// `replay.json`.
#[derive(Clone, Debug, Serialize)]
pub struct ReplayReport {
    pub recording: String,
    pub calibration: String,
    pub frames_in_recording: usize,
    pub joint_states: usize,
    pub frames_planned: usize,
    pub frames_with_boundary: usize,
    pub interrupted: bool,
    pub frames: Vec<ReplayFrame>,
}

/// Perception and planning on each recorded frame (every `options.every`th), as the
/// procedure plans ([`crate::procedure::plan_frame`]) with the endoscope calibration in
/// `calibration`; no devices, nothing moves. Writes `replay.json` and overlay pictures
/// (`replay_NNNN.png`: tissues, boundary, goal points) into `out`. A frame whose plan fails
/// is reported with its error; `Err` when the recording or the calibration cannot be read,
/// or no frame could be planned at all. `stop` (Ctrl-C) ends it early, the report written.
pub fn replay(
    config: &RunConfig,
    recording: &Path,
    calibration: &Path,
    out: &Path,
    options: ReplayOptions,
    stop: &AtomicBool,
) -> Result<ReplayReport> {
    if options.every == 0 {
        bail!("--every: 0; plan every 1st frame or more");
    }
    config.validate()?;
    let topics = Topics::for_robot(&config.robot);
    let data = Recording::open_with(recording, &topics, config.robot.dvrk.max_skew_s)?;
    if data.frames.is_empty() {
        bail!(
            "{}: no stereo frames ({} images without a partner within {} s)",
            recording.display(),
            data.unpaired_images,
            config.robot.dvrk.max_skew_s
        );
    }
    let endoscope = crate::robot::load_endoscope(calibration)?;
    let predictor = crate::vision::load_predictor(None)?;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let planned = data.frames.len().div_ceil(options.every);
    let overlay_every = planned.div_ceil(options.overlays.max(1)).max(1);
    let mut report = ReplayReport {
        recording: recording.display().to_string(),
        calibration: calibration.display().to_string(),
        frames_in_recording: data.frames.len(),
        joint_states: data.joint_states.len(),
        frames_planned: 0,
        frames_with_boundary: 0,
        interrupted: false,
        frames: Vec::new(),
    };
    for (n, (index, frame)) in data.frames.iter().enumerate().step_by(options.every).enumerate() {
        if stop.load(Ordering::SeqCst) {
            report.interrupted = true;
            break;
        }
        report.frames_planned += 1;
        let mut entry = ReplayFrame {
            index,
            stamp_s: frame.stamp_s,
            error: None,
            goal_points_c: Vec::new(),
            boundary_goal_points: 0,
            plan_ms: 0.0,
            tissues: Vec::new(),
            instruments: Vec::new(),
            overlay: None,
        };
        let start = Instant::now();
        match crate::procedure::plan_frame(config, &endoscope, &predictor, frame, &Vector3::zeros()) {
            Ok((path, prediction, left)) => {
                entry.plan_ms = start.elapsed().as_secs_f64() * 1e3;
                entry.goal_points_c = path.boundary_c().to_vec();
                entry.boundary_goal_points = entry.goal_points_c.len();
                report.frames_with_boundary += usize::from(entry.boundary_goal_points > 0);
                entry.tissues = prediction
                    .masks
                    .tissues
                    .iter()
                    .map(|t| Detection {
                        name: t.class.name(),
                        score: t.score,
                        area_px: Some(t.area),
                    })
                    .collect();
                entry.instruments = prediction
                    .instruments
                    .iter()
                    .map(|i| Detection {
                        name: i.class.name(),
                        score: i.score,
                        area_px: None,
                    })
                    .collect();
                if n % overlay_every == 0 {
                    let name = format!("replay_{index:04}.png");
                    let picture = crate::report_plots::overlay_png_image(
                        &left,
                        &crate::report_plots::class_ids(&prediction.masks.classes),
                        &path.boundary_pixels,
                        &path.goal_pixels,
                        None,
                    )?;
                    imaging::write_png(out.join(&name), &picture)?;
                    entry.overlay = Some(name);
                }
            }
            Err(e) => {
                entry.plan_ms = start.elapsed().as_secs_f64() * 1e3;
                entry.error = Some(format!("{e:#}"));
            }
        }
        report.frames.push(entry);
    }
    let json = serde_json::to_string_pretty(&report)?;
    std::fs::write(out.join("replay.json"), json).with_context(|| format!("writing {}/replay.json", out.display()))?;
    if report.frames_with_boundary == 0 && !report.interrupted {
        let first = report.frames.iter().find_map(|f| f.error.clone()).unwrap_or_default();
        bail!(
            "{}: no boundary on any of the {} frames planned (frame {}: {first})",
            recording.display(),
            report.frames_planned,
            report.frames.first().map_or(0, |f| f.index)
        );
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use devices::{Arm, DeviceError, OperatingState, StereoCamera};

    fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("dissect-recording-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    /// The camera, keeping a copy of every frame it gave.
    struct TeeCamera<'a> {
        inner: &'a mut dyn StereoCamera,
        given: Vec<StereoFrame>,
    }

    impl StereoCamera for TeeCamera<'_> {
        fn name(&self) -> &str {
            "tee"
        }
        fn capture(&mut self) -> Result<StereoFrame, DeviceError> {
            let frame = self.inner.capture()?;
            self.given.push(frame.clone());
            Ok(frame)
        }
    }

    /// The arm, keeping a copy of every measured joint state it gave.
    struct TeeArm<'a> {
        inner: &'a mut dyn Arm,
        given: Vec<JointState>,
    }

    impl Arm for TeeArm<'_> {
        fn name(&self) -> &str {
            "tee"
        }
        fn dof(&self) -> usize {
            self.inner.dof()
        }
        fn measured_js(&mut self) -> Result<JointState, DeviceError> {
            let js = self.inner.measured_js()?;
            self.given.push(js.clone());
            Ok(js)
        }
        fn setpoint_js(&mut self) -> Result<JointState, DeviceError> {
            self.inner.setpoint_js()
        }
        fn servo_jp(&mut self, goal: &[f64]) -> Result<(), DeviceError> {
            self.inner.servo_jp(goal)
        }
        fn move_jp(&mut self, goal: &[f64]) -> Result<(), DeviceError> {
            self.inner.move_jp(goal)
        }
        fn operating_state(&mut self) -> Result<OperatingState, DeviceError> {
            self.inner.operating_state()
        }
        fn enable(&mut self) -> Result<(), DeviceError> {
            self.inner.enable()
        }
        fn disable(&mut self) -> Result<(), DeviceError> {
            self.inner.disable()
        }
        fn home(&mut self) -> Result<(), DeviceError> {
            self.inner.home()
        }
        fn hold(&mut self) -> Result<(), DeviceError> {
            self.inner.hold()
        }
    }

    fn small_config() -> RunConfig {
        RunConfig::from_toml("[camera]\nwidth = 160\nheight = 128\n").unwrap()
    }

    #[test]
    fn simulator_frames_and_joint_states_read_back_exactly_from_a_ros2_bag() {
        let dir = scratch("roundtrip");
        let path = dir.join("sim.mcap");
        let config = small_config();
        let world = sim::world::SimWorld::new(&crate::procedure::world_options(&config).unwrap()).unwrap();
        let (psm, _) = crate::procedure::ready_psm(&world).unwrap();
        let mut sim = crate::sim_devices::SimDevices::new(world, psm);
        let (devices, _) = sim.split();
        let mut camera = TeeCamera {
            inner: devices.camera,
            given: Vec::new(),
        };
        let mut arm = TeeArm {
            inner: devices.psm,
            given: Vec::new(),
        };
        let mut tee = Devices {
            camera: &mut camera,
            psm: &mut arm,
            energy: devices.energy,
            clock: devices.clock,
        };
        let names: Vec<String> = dvrk::PSM_JOINTS.iter().map(|s| s.to_string()).collect();
        let recorder = Recorder::create(&path, &Topics::default(), &names).unwrap();
        let limits = RecordLimits {
            frames: Some(4),
            duration_s: None,
        };
        let summary = record_devices(&mut tee, recorder, limits, 0.1, true, &AtomicBool::new(false), "sim").unwrap();
        assert_eq!(
            summary.counts,
            RecordingCounts {
                frames: 4,
                joint_states: 4,
                energy_states: 4
            }
        );
        assert!(!dir.join(".sim.mcap.part").exists(), "the temporary file was renamed");

        let recording = Recording::open(&path).unwrap();
        assert_eq!(recording.frames.len(), 4);
        assert_eq!(recording.unpaired_images, 0);
        for (read, given) in recording.frames.iter().zip(&camera.given) {
            assert_eq!(read.left, given.left, "left image bit for bit");
            assert_eq!(read.right, given.right, "right image bit for bit");
            assert!((read.stamp_s - given.stamp_s).abs() < 1e-9);
        }
        assert!(recording.frames.windows(2).all(|w| w[1].stamp_s > w[0].stamp_s));
        // The first measured_js was the start pose; then one per frame.
        assert_eq!(arm.given.len(), 5);
        assert_eq!(recording.joint_states.len(), 4);
        for (read, given) in recording.joint_states.iter().zip(&arm.given[1..]) {
            assert_eq!(read.position, given.position);
            assert_eq!(read.velocity, given.velocity);
            assert!((read.stamp_s - given.stamp_s).abs() < 1e-9);
        }
        // The PSM swayed: the joint states change.
        let yaw: Vec<f64> = recording.joint_states.iter().map(|js| js.position[0]).collect();
        assert!((yaw[3] - yaw[0]).abs() > 1e-3, "yaw {yaw:?}");
        assert_eq!(recording.joint_names, names);
        assert!(recording.energy.iter().all(|e| e.mode.is_none()));

        // What ROS 2 tools read: the ros2 profile, ROS 2 schema names, ros2msg and cdr.
        let bytes = std::fs::read(&path).unwrap();
        let summary = mcap::Summary::read(&bytes).unwrap().expect("a summary section");
        assert_eq!(summary.stats.as_ref().unwrap().message_count, 16);
        let mut channels: Vec<(String, String, String, String)> = summary
            .channels
            .values()
            .map(|c| {
                let s = c.schema.as_ref().unwrap();
                assert_eq!(c.metadata.get("offered_qos_profiles").map(String::as_str), Some(""));
                assert_eq!(s.data.as_ref(), schema_text(&s.name).unwrap().as_bytes());
                (
                    c.topic.clone(),
                    s.name.clone(),
                    s.encoding.clone(),
                    c.message_encoding.clone(),
                )
            })
            .collect();
        channels.sort();
        let want = |t: &str, s: &str| (t.to_string(), s.to_string(), "ros2msg".to_string(), "cdr".to_string());
        assert_eq!(
            channels,
            vec![
                want("/PSM1/measured_js", "sensor_msgs/msg/JointState"),
                want("/ecm/left/image_raw", "sensor_msgs/msg/Image"),
                want("/ecm/right/image_raw", "sensor_msgs/msg/Image"),
                want("/energy/state", "std_msgs/msg/String"),
            ]
        );
        let header = mcap::read::LinearReader::new(&bytes).unwrap().next().unwrap().unwrap();
        match header {
            mcap::records::Record::Header(h) => assert_eq!(h.profile, "ros2"),
            other => panic!("first record {other:?}"),
        }
        // Each message is CDR as a ROS 2 publisher sends it: the encapsulation header first.
        let first = mcap::MessageStream::new(&bytes).unwrap().next().unwrap().unwrap();
        assert_eq!(&first.data[..4], &[0, 1, 0, 0]);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// The simulated camera, raising `stop` (as Ctrl-C does) on its second frame.
    struct InterruptingCamera<'a> {
        inner: &'a mut dyn StereoCamera,
        stop: &'a AtomicBool,
        frames: usize,
    }

    impl StereoCamera for InterruptingCamera<'_> {
        fn name(&self) -> &str {
            "interrupting"
        }
        fn capture(&mut self) -> Result<StereoFrame, DeviceError> {
            self.frames += 1;
            if self.frames == 2 {
                self.stop.store(true, Ordering::SeqCst);
            }
            self.inner.capture()
        }
    }

    #[test]
    fn ctrl_c_ends_the_recording_with_the_file_finished() {
        let dir = scratch("ctrl-c");
        let path = dir.join("stopped.mcap");
        let config = small_config();
        let world = sim::world::SimWorld::new(&crate::procedure::world_options(&config).unwrap()).unwrap();
        let (psm, _) = crate::procedure::ready_psm(&world).unwrap();
        let mut sim = crate::sim_devices::SimDevices::new(world, psm);
        let (devices, _) = sim.split();
        let stop = AtomicBool::new(false);
        let mut camera = InterruptingCamera {
            inner: devices.camera,
            stop: &stop,
            frames: 0,
        };
        let mut devices = Devices {
            camera: &mut camera,
            ..devices
        };
        let recorder = Recorder::create(&path, &Topics::default(), &[]).unwrap();
        let limits = RecordLimits {
            frames: None,
            duration_s: Some(1e6),
        };
        let summary = record_devices(&mut devices, recorder, limits, 0.1, true, &stop, "sim").unwrap();
        assert!(summary.interrupted);
        assert_eq!(summary.counts.frames, 2);
        let recording = Recording::open(&path).unwrap();
        assert_eq!((recording.frames.len(), recording.joint_states.len()), (2, 2));
        assert!(!dir.join(".stopped.mcap.part").exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_image_schema_nests_header_and_time_as_rosbag2_writes_them() {
        let text = schema_text(IMAGE_SCHEMA).unwrap();
        let sep = "=".repeat(80);
        assert!(text.starts_with("std_msgs/Header header\nuint32 height\n"), "{text}");
        assert!(text.contains(&format!(
            "\n{sep}\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\n"
        )));
        assert!(text.ends_with(&format!(
            "\n{sep}\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
        )));
        assert_eq!(schema_text(STRING_SCHEMA).unwrap(), "string data\n");
    }

    fn one_frame(path: &Path) {
        let mut recorder = Recorder::create(path, &Topics::default(), &[]).unwrap();
        let image = devices::RgbImage::new(4, 2, (0..24).collect()).unwrap();
        recorder
            .write_frame(&StereoFrame {
                stamp_s: 2.0,
                left: image.clone(),
                right: image,
            })
            .unwrap();
        recorder.finish().unwrap();
    }

    #[test]
    fn truncated_and_foreign_files_are_refused_naming_the_file() {
        let dir = scratch("bad");
        let good = dir.join("good.mcap");
        one_frame(&good);
        let bytes = std::fs::read(&good).unwrap();
        let truncated = dir.join("truncated.mcap");
        std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
        let err = format!("{:#}", Recording::open(&truncated).unwrap_err());
        assert!(err.contains("truncated.mcap") && err.contains("truncated"), "{err}");
        let foreign = dir.join("notes.mcap");
        std::fs::write(&foreign, "a text file, not a recording\n".repeat(10)).unwrap();
        let err = format!("{:#}", Recording::open(&foreign).unwrap_err());
        assert!(err.contains("notes.mcap") && err.contains("not an MCAP file"), "{err}");
        let missing = dir.join("missing.mcap");
        let err = format!("{:#}", Recording::open(&missing).unwrap_err());
        assert!(err.contains("missing.mcap"), "{err}");
        // Other topics than the ones asked for: named, with what the file has.
        let topics = Topics {
            left_image: "/camera/left".into(),
            ..Topics::default()
        };
        let err = format!("{:#}", Recording::open_with(&good, &topics, 0.005).unwrap_err());
        assert!(
            err.contains("no messages on /camera/left") && err.contains("/ecm/left/image_raw (sensor_msgs/msg/Image)"),
            "{err}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// An MCAP with one message on `topic` under the given schema and encoding.
    fn foreign_channel(path: &Path, topic: &str, schema: &str, encoding: &str, data: &[u8]) {
        let mut w = mcap::Writer::new(BufWriter::new(File::create(path).unwrap())).unwrap();
        let s = w.add_schema(schema, "ros2msg", b"").unwrap();
        let c = w.add_channel(s, topic, encoding, &BTreeMap::new()).unwrap();
        let header = mcap::records::MessageHeader {
            channel_id: c,
            sequence: 0,
            log_time: 1,
            publish_time: 1,
        };
        w.write_to_known_channel(&header, data).unwrap();
        w.finish().unwrap();
    }

    #[test]
    fn wrong_schemas_encodings_and_fields_are_named_with_the_channel() {
        let dir = scratch("schema");
        let path = dir.join("other.mcap");
        foreign_channel(
            &path,
            "/ecm/left/image_raw",
            "sensor_msgs/msg/CompressedImage",
            "cdr",
            &[0, 1, 0, 0],
        );
        let err = format!("{:#}", Recording::open(&path).unwrap_err());
        assert!(
            err.contains("other.mcap: /ecm/left/image_raw: schema \"sensor_msgs/msg/CompressedImage\""),
            "{err}"
        );
        foreign_channel(&path, "/PSM1/measured_js", JOINT_STATE_SCHEMA, "json", b"{}");
        let err = format!("{:#}", Recording::open(&path).unwrap_err());
        assert!(err.contains("/PSM1/measured_js: message encoding \"json\""), "{err}");
        // Right schema, bytes cut short: the field that ran out is named.
        foreign_channel(
            &path,
            "/ecm/right/image_raw",
            IMAGE_SCHEMA,
            "cdr",
            &[0, 1, 0, 0, 7, 0, 0, 0],
        );
        let err = format!("{:#}", Recording::open(&path).unwrap_err());
        assert!(
            err.contains("/ecm/right/image_raw message 0") && err.contains("sensor_msgs/Image.header"),
            "{err}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn an_unfinished_recording_leaves_nothing_behind() {
        let dir = scratch("unfinished");
        let path = dir.join("run.mcap");
        let mut recorder = Recorder::create(&path, &Topics::default(), &[]).unwrap();
        recorder.write_energy(1.0, Some(EnergyMode::Bipolar)).unwrap();
        assert!(dir.join(".run.mcap.part").exists());
        drop(recorder);
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 0);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn left_and_right_pair_by_stamp_within_the_skew_each_once() {
        let img = |v: u8| devices::RgbImage::new(1, 1, vec![v; 3]).unwrap();
        let left = vec![(1.0, img(1)), (2.0, img(2)), (3.0, img(3))];
        let right = vec![(2.003, img(20)), (1.001, img(10)), (1.002, img(11)), (3.1, img(30))];
        let (frames, unpaired) = pair_frames(left, right, 0.005);
        let got: Vec<(f64, u8)> = frames.iter().map(|f| (f.stamp_s, f.right.data()[0])).collect();
        assert_eq!(got, vec![(1.0, 10), (2.0, 20)]);
        // The left at 3.0 and the rights at 1.002 and 3.1.
        assert_eq!(unpaired, 3);
    }
}
