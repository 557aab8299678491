//! dVRK-compatible ROS 2 servers: any [`devices::Arm`] on the same CRTK topics, types and QoS
//! as dVRK ([`ArmServer`]), any [`devices::StereoCamera`] as left/right `sensor_msgs/Image` +
//! `camera_info` ([`StereoServer`]), and [`SimServer`], which runs them against a simulated
//! clock that advances with wall time, so that [`crate::DvrkArm`], [`crate::DvrkStereoCamera`]
//! and other ROS 2 tools can be tested against the simulator over real DDS (`dissect sim serve
//! --ros2` builds on it).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use devices::{Arm, RgbImage, SimClock, StereoCamera};

use crate::arm::{crtk_state_name, DvrkArmConfig};
use crate::msg::{self, CameraInfo, Empty, Header, PoseStamped, StringStamped, Time};
use crate::wire::{drain, sensor_reader_qos, Participant, Reader, Writer};
use crate::{DvrkError, DvrkStereoConfig};

/// Forward kinematics for `measured_cp`: joint readings to the tip pose (`None`: not known).
pub type ForwardKinematics = Box<dyn FnMut(&[f64]) -> Option<msg::Pose> + Send>;

struct CartesianOut {
    writer: Writer<PoseStamped>,
    frame_id: String,
    fk: ForwardKinematics,
}

/// Serves one arm. Call [`ArmServer::step`] periodically (dVRK publishes at 100 Hz): it
/// applies the commands that arrived and publishes the arm's state.
pub struct ArmServer<A: Arm> {
    arm: A,
    config: DvrkArmConfig,
    measured_js: Writer<msg::JointState>,
    setpoint_js: Writer<msg::JointState>,
    operating_state: Writer<msg::OperatingState>,
    servo_jp: Reader<msg::JointState>,
    move_jp: Reader<msg::JointState>,
    state_command: Reader<StringStamped>,
    hold: Reader<Empty>,
    /// Why commands were refused or failed, newest last (dVRK reports these on `error`).
    errors: Vec<String>,
    /// Publish zero header stamps (dVRK's "invalid"), as dVRK does while its data is not valid.
    stamps_invalid: bool,
    measured_cp: Option<CartesianOut>,
    participant: Participant,
}

impl<A: Arm> ArmServer<A> {
    /// Publishes `arm` under `config`'s topics (`config.arm` names the namespace; the arm's
    /// own name is not used for topics).
    pub fn new(arm: A, config: DvrkArmConfig) -> Result<Self, DvrkError> {
        config.validate()?;
        let participant = Participant::new(&config.arm, config.domain_id)?;
        Ok(Self {
            measured_js: participant.writer(&config.topic("measured_js"), 1)?,
            setpoint_js: participant.writer(&config.topic("setpoint_js"), 1)?,
            operating_state: participant.writer(&config.topic("operating_state"), 1)?,
            servo_jp: participant.reader(&config.topic("servo_jp"), 1)?,
            move_jp: participant.reader(&config.topic("move_jp"), 1)?,
            state_command: participant.reader(&config.topic("state_command"), 1)?,
            hold: participant.reader(&config.topic("hold"), 1)?,
            arm,
            config,
            errors: Vec::new(),
            stamps_invalid: false,
            measured_cp: None,
            participant,
        })
    }

    /// Also publishes `measured_cp` (`geometry_msgs/PoseStamped` in `frame_id`) from the
    /// measured joints through `fk`, as dVRK does from its own (nominal) kinematics.
    pub fn with_measured_cp(
        mut self,
        frame_id: impl Into<String>,
        fk: impl FnMut(&[f64]) -> Option<msg::Pose> + Send + 'static,
    ) -> Result<Self, DvrkError> {
        self.measured_cp = Some(CartesianOut {
            writer: self.participant.writer(&self.config.topic("measured_cp"), 1)?,
            frame_id: frame_id.into(),
            fk: Box::new(fk),
        });
        Ok(self)
    }

    pub fn config(&self) -> &DvrkArmConfig {
        &self.config
    }

    /// The ROS topics served, published first, then subscribed.
    pub fn topics(&self) -> Vec<String> {
        let mut published = vec!["measured_js", "setpoint_js", "operating_state"];
        if self.measured_cp.is_some() {
            published.push("measured_cp");
        }
        published
            .into_iter()
            .chain(["servo_jp", "move_jp", "state_command", "hold"])
            .map(|t| self.config.topic(t))
            .collect()
    }

    pub fn arm(&self) -> &A {
        &self.arm
    }

    pub fn arm_mut(&mut self) -> &mut A {
        &mut self.arm
    }

    /// From now on, stamp the published state with zero (dVRK's "invalid") or, again, with
    /// the wall clock: for testing clients' handling of invalid data.
    pub fn set_stamps_invalid(&mut self, invalid: bool) {
        self.stamps_invalid = invalid;
    }

    /// Commands refused or failed so far, oldest first.
    pub fn errors(&self) -> &[String] {
        &self.errors
    }

    fn note(&mut self, what: &str, result: Result<(), impl std::fmt::Display>) {
        if let Err(e) = result {
            self.errors.push(format!("{what}: {e}"));
        }
    }

    /// Applies the commands that arrived (state commands in order, then `hold`, then the
    /// newest goal of each kind: topics do not keep their relative order, and a goal sent
    /// right after a hold means "go on from here"), then publishes `measured_js`, `setpoint_js` and
    /// `operating_state`, stamped with the wall clock as dVRK does. A zero stamp would mean
    /// "invalid"; a reading that fails is not published at all.
    pub fn step(&mut self) -> Result<(), DvrkError> {
        self.step_at(Time::now())
    }

    /// [`ArmServer::step`] with the state stamped `stamp` (e.g. a simulated clock mapped onto
    /// wall time, so that arms and images share one time base).
    pub fn step_at(&mut self, stamp: Time) -> Result<(), DvrkError> {
        let (commands, e1) = drain(&mut self.state_command);
        let (servo, e2) = drain(&mut self.servo_jp);
        let (moves, e3) = drain(&mut self.move_jp);
        let (holds, e4) = drain(&mut self.hold);
        for e in e1.into_iter().chain(e2).chain(e3).chain(e4) {
            self.errors.push(format!("undecodable command: {e}"));
        }
        for command in commands {
            let verb = command.string.as_str();
            let result = match verb {
                "enable" => self.arm.enable(),
                "disable" => self.arm.disable(),
                "home" => self.arm.home(),
                other => {
                    self.errors.push(format!("state_command {other:?} not supported"));
                    continue;
                }
            };
            self.note(verb, result);
        }
        if !holds.is_empty() {
            let result = self.arm.hold();
            self.note("hold", result);
        }
        if let Some(goal) = moves.into_iter().last() {
            let result = self.arm.move_jp(&goal.position);
            self.note("move_jp", result);
        }
        if let Some(goal) = servo.into_iter().last() {
            let result = self.arm.servo_jp(&goal.position);
            self.note("servo_jp", result);
        }
        self.publish(stamp)
    }

    fn publish(&mut self, stamp: Time) -> Result<(), DvrkError> {
        let link = |topic: String, e: &dyn std::fmt::Display| DvrkError::Link {
            device: self.config.arm.clone(),
            message: format!("{topic}: {e}"),
        };
        let stamp = if self.stamps_invalid { Time::default() } else { stamp };
        let joint_state = |js: devices::JointState| msg::JointState {
            header: Header {
                stamp,
                frame_id: String::new(),
            },
            name: self.config.joint_names.clone(),
            position: js.position,
            velocity: js.velocity,
            effort: vec![],
        };
        if let Ok(js) = self.arm.measured_js() {
            if let Some(out) = self.measured_cp.as_mut() {
                if let Some(pose) = (out.fk)(&js.position) {
                    let message = PoseStamped {
                        header: Header {
                            stamp,
                            frame_id: out.frame_id.clone(),
                        },
                        pose,
                    };
                    out.writer
                        .write(message, None)
                        .map_err(|e| link(self.config.topic("measured_cp"), &e))?;
                }
            }
            self.measured_js
                .write(joint_state(js), None)
                .map_err(|e| link(self.config.topic("measured_js"), &e))?;
        }
        if let Ok(js) = self.arm.setpoint_js() {
            self.setpoint_js
                .write(joint_state(js), None)
                .map_err(|e| link(self.config.topic("setpoint_js"), &e))?;
        }
        if let Ok(state) = self.arm.operating_state() {
            let message = msg::OperatingState {
                header: Header {
                    stamp,
                    frame_id: String::new(),
                },
                state: crtk_state_name(state.state).to_string(),
                is_homed: state.is_homed,
                is_busy: state.is_busy,
            };
            self.operating_state
                .write(message, None)
                .map_err(|e| link(self.config.topic("operating_state"), &e))?;
        }
        Ok(())
    }
}

/// An RGB image as `sensor_msgs/Image` (`rgb8`, rows unpadded).
pub fn rgb_to_image(image: &RgbImage, header: Header) -> msg::Image {
    msg::Image {
        header,
        height: image.height() as u32,
        width: image.width() as u32,
        encoding: "rgb8".into(),
        is_bigendian: 0,
        step: (image.width() * 3) as u32,
        data: image.data().to_vec(),
    }
}

/// Serves a stereo camera as a ROS 2 camera driver does: each [`StereoServer::step`]
/// captures a pair and publishes left and right `sensor_msgs/Image` (`rgb8`), both stamped
/// with the frame's capture time, and each side's `camera_info` with the same stamp, on the
/// topics of a [`DvrkStereoConfig`] (its skew and timeout are not used). Sensor-data QoS
/// (best effort): a lost image is never re-sent late.
pub struct StereoServer<C: StereoCamera> {
    camera: C,
    config: DvrkStereoConfig,
    left: Writer<msg::Image>,
    right: Writer<msg::Image>,
    left_info: Option<(Writer<CameraInfo>, CameraInfo)>,
    right_info: Option<(Writer<CameraInfo>, CameraInfo)>,
    stamp_offset_s: f64,
    frames: u64,
    _participant: Participant,
}

impl<C: StereoCamera> StereoServer<C> {
    /// Publishes `camera` on `config`'s topics with `left_info` / `right_info` as the
    /// `camera_info` of each side (their header is replaced at each frame; their `frame_id`
    /// is the images' too). Sizes must agree with the images (checked at each frame).
    pub fn new(
        camera: C,
        config: DvrkStereoConfig,
        left_info: CameraInfo,
        right_info: CameraInfo,
    ) -> Result<Self, DvrkError> {
        config.validate()?;
        let participant = Participant::new(&config.name, config.domain_id)?;
        let image = |topic: &str| participant.writer_with_qos::<msg::Image>(topic, sensor_reader_qos(1));
        let info = |topic: &Option<String>, info: CameraInfo| {
            topic
                .as_ref()
                .map(|t| Ok((participant.writer_with_qos(t, sensor_reader_qos(1))?, info)))
                .transpose()
        };
        Ok(Self {
            left: image(&config.left_image)?,
            right: image(&config.right_image)?,
            left_info: info(&config.left_info, left_info)?,
            right_info: info(&config.right_info, right_info)?,
            camera,
            config,
            stamp_offset_s: 0.0,
            frames: 0,
            _participant: participant,
        })
    }

    /// Header stamps are the frame's `stamp_s` plus `offset_s` (e.g. a simulated clock's
    /// start mapped onto the Unix epoch; 0 for a camera that stamps with wall time).
    pub fn set_stamp_offset_s(&mut self, offset_s: f64) {
        self.stamp_offset_s = offset_s;
    }

    pub fn camera_mut(&mut self) -> &mut C {
        &mut self.camera
    }

    pub fn config(&self) -> &DvrkStereoConfig {
        &self.config
    }

    /// Pairs published so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// The ROS topics published.
    pub fn topics(&self) -> Vec<String> {
        [Some(&self.config.left_image), Some(&self.config.right_image)]
            .into_iter()
            .chain([self.config.left_info.as_ref(), self.config.right_info.as_ref()])
            .flatten()
            .cloned()
            .collect()
    }

    fn link(&self, message: String) -> DvrkError {
        DvrkError::Link {
            device: self.config.name.clone(),
            message,
        }
    }

    /// Captures one pair and publishes it; returns the header stamp used, seconds.
    pub fn step(&mut self) -> Result<f64, DvrkError> {
        let frame = self.camera.capture().map_err(|e| self.link(format!("capture: {e}")))?;
        let stamp_s = frame.stamp_s + self.stamp_offset_s;
        let stamp = Time::from_secs_f64(stamp_s);
        let sides = [
            (&frame.left, &self.left, &self.left_info, &self.config.left_image),
            (&frame.right, &self.right, &self.right_info, &self.config.right_image),
        ];
        for (image, writer, info, topic) in sides {
            let frame_id = info
                .as_ref()
                .map(|(_, i)| i.header.frame_id.clone())
                .unwrap_or_default();
            if let Some((_, i)) = info {
                if (i.width as usize, i.height as usize) != (image.width(), image.height()) {
                    return Err(self.link(format!(
                        "{topic}: the image is {} x {} but its camera_info says {} x {}",
                        image.width(),
                        image.height(),
                        i.width,
                        i.height
                    )));
                }
            }
            let header = Header { stamp, frame_id };
            writer
                .write(rgb_to_image(image, header.clone()), None)
                .map_err(|e| self.link(format!("{topic}: {e}")))?;
            if let Some((writer, info)) = info {
                let message = CameraInfo { header, ..info.clone() };
                writer
                    .write(message, None)
                    .map_err(|e| self.link(format!("{topic} camera_info: {e}")))?;
            }
        }
        self.frames += 1;
        Ok(stamp_s)
    }
}

/// How fast [`SimServer`] publishes.
#[derive(Clone, Debug, PartialEq)]
pub struct ServeRates {
    /// Arm state (and the simulated clock's step), Hz; dVRK publishes at 100 Hz.
    pub arm_hz: f64,
    /// Stereo pairs, Hz (at most: a pair is captured when the previous one is out).
    pub camera_hz: f64,
}

impl Default for ServeRates {
    fn default() -> Self {
        Self {
            arm_hz: 100.0,
            camera_hz: 15.0,
        }
    }
}

impl ServeRates {
    pub fn validate(&self) -> Result<(), DvrkError> {
        for (field, hz) in [("arm_hz", self.arm_hz), ("camera_hz", self.camera_hz)] {
            if !(hz.is_finite() && hz > 0.0 && hz <= 1000.0) {
                return Err(DvrkError::Config {
                    device: "sim server".into(),
                    field: field.into(),
                    message: format!("{hz} Hz is not a rate in (0, 1000]"),
                });
            }
        }
        Ok(())
    }
}

/// What a [`SimServer::run`] did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ServeSummary {
    /// Arm publishing cycles.
    pub arm_cycles: u64,
    /// Stereo pairs published.
    pub frames: u64,
    /// Simulated time served, seconds.
    pub served_s: f64,
    /// Commands the arms refused or failed, `arm: reason`, oldest first.
    pub refused: Vec<String>,
}

/// An arm server without its arm type, so one graph can serve a PSM and an ECM of any types.
trait ServedArm: Send {
    fn step_at(&mut self, stamp: Time) -> Result<(), DvrkError>;
    fn topics(&self) -> Vec<String>;
    fn errors(&self) -> &[String];
    fn name(&self) -> &str;
}

impl<A: Arm + Send> ServedArm for ArmServer<A> {
    fn step_at(&mut self, stamp: Time) -> Result<(), DvrkError> {
        ArmServer::step_at(self, stamp)
    }
    fn topics(&self) -> Vec<String> {
        ArmServer::topics(self)
    }
    fn errors(&self) -> &[String] {
        ArmServer::errors(self)
    }
    fn name(&self) -> &str {
        &self.config.arm
    }
}

/// A simulated robot's ROS 2 graph in real time: the simulated `clock` (shared by the
/// simulated devices) is advanced with wall time, the arms are served at
/// [`ServeRates::arm_hz`], and the stereo camera (rendering on that clock) at
/// [`ServeRates::camera_hz`] in a thread of its own, so a slow render never delays the arm
/// state (a client's dead-man would trip). Every header stamp is the simulated time mapped
/// onto the Unix epoch at the start, so arm states and images share one time base.
pub struct SimServer<C: StereoCamera + Send> {
    clock: SimClock,
    rates: ServeRates,
    arms: Vec<Box<dyn ServedArm>>,
    stereo: Option<StereoServer<C>>,
}

impl<C: StereoCamera + Send> SimServer<C> {
    pub fn new(clock: SimClock, rates: ServeRates) -> Result<Self, DvrkError> {
        rates.validate()?;
        Ok(Self {
            clock,
            rates,
            arms: Vec::new(),
            stereo: None,
        })
    }

    /// Serves one more arm (its devices must run on this server's clock).
    pub fn add_arm<A: Arm + Send + 'static>(&mut self, arm: ArmServer<A>) {
        self.arms.push(Box::new(arm));
    }

    /// Serves the stereo camera (stamping its frames on this server's clock).
    pub fn set_stereo(&mut self, stereo: StereoServer<C>) {
        self.stereo = Some(stereo);
    }

    /// Every ROS topic served.
    pub fn topics(&self) -> Vec<String> {
        let arms = self.arms.iter().flat_map(|a| a.topics());
        arms.chain(self.stereo.iter().flat_map(|s| s.topics())).collect()
    }

    /// Serves until `stop` is set (checked every arm cycle); `log` hears each refused
    /// command as it happens. Fails on the first publishing or capture failure.
    pub fn run(mut self, stop: &AtomicBool, log: impl FnMut(&str) + Send) -> Result<ServeSummary, DvrkError> {
        let log = Mutex::new(log);
        let say = |line: &str| (log.lock().unwrap_or_else(|p| p.into_inner()))(line);
        let sim0_ns = self.clock.now_ns();
        let offset_s = Time::now().as_secs_f64() - sim0_ns as f64 * 1e-9;
        let wall0 = Instant::now();
        let failed = AtomicBool::new(false);
        let halt = || stop.load(Ordering::SeqCst) || failed.load(Ordering::SeqCst);
        let clock = self.clock.clone();
        let arm_period = Duration::from_secs_f64(1.0 / self.rates.arm_hz);
        let camera_period = Duration::from_secs_f64(1.0 / self.rates.camera_hz);
        let mut stereo = self.stereo.take();
        if let Some(s) = stereo.as_mut() {
            s.set_stamp_offset_s(offset_s);
        }
        let mut summary = ServeSummary::default();
        let (arm_result, camera_result) = std::thread::scope(|scope| {
            let camera = stereo.as_mut().map(|stereo| {
                let (halt, failed) = (&halt, &failed);
                scope.spawn(move || {
                    let mut next = Instant::now();
                    while !halt() {
                        let now = Instant::now();
                        if now < next {
                            std::thread::sleep((next - now).min(Duration::from_millis(10)));
                            continue;
                        }
                        next = (next + camera_period).max(now);
                        if let Err(e) = stereo.step() {
                            failed.store(true, Ordering::SeqCst);
                            return Err(e);
                        }
                    }
                    Ok(())
                })
            });
            let mut cycles = 0u64;
            let mut reported = vec![0usize; self.arms.len()];
            let arms = (|| {
                while !halt() {
                    let elapsed = wall0.elapsed();
                    clock.advance_to_ns(sim0_ns + elapsed.as_nanos() as u64);
                    let stamp = Time::from_secs_f64(offset_s + clock.now_ns() as f64 * 1e-9);
                    for (arm, seen) in self.arms.iter_mut().zip(reported.iter_mut()) {
                        arm.step_at(stamp)?;
                        for e in &arm.errors()[*seen..] {
                            say(&format!("{}: {e}", arm.name()));
                        }
                        *seen = arm.errors().len();
                    }
                    cycles += 1;
                    // The next cycle on the wall-clock grid, skipping cycles already missed.
                    let k = (wall0.elapsed().as_secs_f64() * self.rates.arm_hz).floor() + 1.0;
                    let next = wall0 + arm_period.mul_f64(k);
                    if let Some(wait) = next.checked_duration_since(Instant::now()) {
                        std::thread::sleep(wait);
                    }
                }
                Ok(cycles)
            })();
            if arms.is_err() {
                failed.store(true, Ordering::SeqCst);
            }
            let camera = camera.map(|h| {
                h.join().unwrap_or_else(|_| {
                    Err(DvrkError::Link {
                        device: "sim server".into(),
                        message: "the camera thread panicked".into(),
                    })
                })
            });
            (arms, camera)
        });
        summary.arm_cycles = arm_result?;
        if let Some(result) = camera_result {
            result?;
        }
        summary.frames = stereo.as_ref().map_or(0, |s| s.frames());
        summary.served_s = (self.clock.now_ns().saturating_sub(sim0_ns)) as f64 * 1e-9;
        summary.refused = self
            .arms
            .iter()
            .flat_map(|a| a.errors().iter().map(move |e| format!("{}: {e}", a.name())))
            .collect();
        Ok(summary)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn images_round_trip_and_camera_info_follows_ros_conventions() {
        let rgb = RgbImage::from_fn(3, 2, |x, y| [x as u8, y as u8, 7]);
        let image = rgb_to_image(&rgb, Header::default());
        assert_eq!((image.width, image.height, image.step), (3, 2, 9));
        assert_eq!(crate::image_to_rgb(&image).unwrap(), rgb);
        let r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
        let info = CameraInfo::plumb_bob(
            640,
            512,
            [500.0, 501.0, 320.0, 250.0],
            [-0.2, 0.05, 0.0, 0.0, 0.0],
            r,
            [480.0, 480.0, 319.5, 255.5],
            0.004,
        );
        assert_eq!(info.k, [500.0, 0.0, 320.0, 0.0, 501.0, 250.0, 0.0, 0.0, 1.0]);
        // The right camera of a horizontal pair: Tx = -fx * baseline.
        assert_eq!(
            info.p,
            [480.0, 0.0, 319.5, -1.92, 0.0, 480.0, 255.5, 0.0, 0.0, 0.0, 1.0, 0.0]
        );
        assert_eq!((info.d.len(), info.distortion_model.as_str()), (5, "plumb_bob"));
    }

    #[test]
    fn rates_refuse_what_cannot_be_served() {
        ServeRates::default().validate().unwrap();
        for (arm_hz, camera_hz, field) in [
            (0.0, 15.0, "arm_hz"),
            (100.0, f64::NAN, "camera_hz"),
            (1e4, 1.0, "arm_hz"),
        ] {
            match (ServeRates { arm_hz, camera_hz }).validate() {
                Err(DvrkError::Config { field: f, .. }) => assert_eq!(f, field),
                other => panic!("{other:?}"),
            }
        }
    }
}
