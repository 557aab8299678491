//! `dissect calib record`: the seed paper's arm-calibration data collection as a command, on
//! the simulator or on a dVRK, writing the dataset `dissect calib arm --data` fits.
//!
//! The recording itself is [`crate::arm_calibration::record_sweeps`] (each joint swept over
//! the paper's range with the others at zero, N marker observations averaged per stop, through
//! the devices traits); this module adds what a recording session needs around it: its TOML
//! configuration ([`CalibRecordConfig`]), the ArUco marker tracker of a real camera
//! ([`ArucoMarkerTracker`]), the simulated rig of every arm ([`sim_rig`]), the checks made
//! before the first motion and the hold after a failure ([`record_arm`]).
//!
//! Safety by construction: the command never powers or homes a real arm (the operator does,
//! from the dVRK console); every motion is a `move_jp` (the arm's own velocity-limited
//! trajectory) to a stop inside the paper's sweep ranges, which are checked against the nominal
//! joint limits before the first motion; the arm's state is checked at every stop and any fault,
//! timeout, unseen marker or Ctrl-C ends the recording with the arm told to hold and no dataset.
//!
//! ```
//! use app::calib_record::{CalibRecordConfig, RecordArm};
//! let config = CalibRecordConfig::from_toml("[record]\nsamples = 48\nframes_averaged = 2\nheldout = 4\n").unwrap();
//! config.validate().unwrap();
//! assert_eq!(RecordArm::parse("ecm").unwrap().kind(), kinematics::ArmKind::Ecm);
//! // Unknown fields are refused by name.
//! let err = CalibRecordConfig::from_toml("[robot]\nbackend = \"sim\"\nspeed = 2\n").unwrap_err();
//! assert!(format!("{err:#}").contains("speed"));
//! ```

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

use anyhow::{bail, Context, Result};
use calibration::arm::dataset::{Dataset, NoiseFile, Truth};
use calibration::aruco::{
    detect_markers_with_camera, estimate_marker_pose, DetectorParams, Dictionary, MarkerCamera, MarkerDetection,
};
use devices::{wait_while_busy, Arm, Clock, CrtkState, DeviceError, MarkerTracker, StereoCamera};
use geometry::Pose;
use kinematics::{ecm_nominal, psm_nominal, ArmKind, EcmScope, PsmTool};
use serde::{Deserialize, Serialize};

use crate::arm_calibration::{record_sweeps, RecordSettings, Rig};

/// The arms of the command contract (`--arm psm1|psm2|ecm`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RecordArm {
    Psm1,
    Psm2,
    Ecm,
}

impl RecordArm {
    pub fn parse(name: &str) -> Result<RecordArm> {
        match name.to_ascii_lowercase().as_str() {
            "psm1" => Ok(RecordArm::Psm1),
            "psm2" => Ok(RecordArm::Psm2),
            "ecm" => Ok(RecordArm::Ecm),
            _ => bail!("--arm: {name:?} is not an arm (psm1, psm2 or ecm)"),
        }
    }

    pub fn kind(self) -> ArmKind {
        match self {
            RecordArm::Psm1 | RecordArm::Psm2 => ArmKind::Psm,
            RecordArm::Ecm => ArmKind::Ecm,
        }
    }

    /// dVRK's name of the arm, also its topic namespace (`/PSM1/measured_js`).
    pub fn dvrk_name(self) -> &'static str {
        match self {
            RecordArm::Psm1 => "PSM1",
            RecordArm::Psm2 => "PSM2",
            RecordArm::Ecm => "ECM",
        }
    }
}

/// Where the arm is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RobotBackend {
    /// The built-in simulator (`[robot.sim]`).
    Sim,
    /// A dVRK over ROS 2 (`[robot.dvrk]`).
    Dvrk,
}

/// Where the marker poses come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MarkerSource {
    /// The simulator's tracker (noisy true poses); needs `robot.backend = "sim"`.
    Sim,
    /// A camera and our ArUco detection and pose (`[markers.aruco]`).
    Aruco,
}

/// Which image of a stereo camera the markers are detected in.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum StereoView {
    Left,
    Right,
}

/// The simulated robot.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimRobotConfig {
    /// Scene of the simulated world (liver or chicken); it does not change the arms' sweeps.
    pub scene: String,
    /// Seed of the simulated arm's true kinematics and marker placement (PSM2 is drawn from
    /// a seed derived from it, so PSM1 and PSM2 are different arms).
    pub seed: u64,
    /// Enable and home the simulated arm first, as an operator does at the dVRK console;
    /// `false` leaves it disabled (the recording then refuses to start).
    pub power_on: bool,
}

impl Default for SimRobotConfig {
    fn default() -> Self {
        SimRobotConfig {
            scene: "liver".into(),
            seed: 1,
            power_on: true,
        }
    }
}

/// A dVRK over ROS 2 (the arm's topics are `{namespace}/{ARM}/...`, ARM from `--arm`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DvrkRobotConfig {
    /// A namespace in front of the arm's, e.g. `"/lab2"`; `""` for dVRK's default.
    pub namespace: String,
    /// ROS_DOMAIN_ID (also the marker camera's).
    pub domain_id: u16,
    /// No valid `measured_js` within this many seconds: the arm counts as lost.
    pub state_timeout_s: f64,
    /// How long after `move_jp` the arm counts as busy before its state says so, seconds.
    pub busy_grace_s: f64,
}

impl Default for DvrkRobotConfig {
    fn default() -> Self {
        DvrkRobotConfig {
            namespace: String::new(),
            domain_id: 0,
            state_timeout_s: 0.1,
            busy_grace_s: 0.5,
        }
    }
}

/// `[robot]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RobotConfig {
    pub backend: RobotBackend,
    /// The PSM's instrument (lnd, hook or fbf), written into the dataset; ignored for the ECM.
    pub tool: String,
    pub sim: SimRobotConfig,
    pub dvrk: DvrkRobotConfig,
}

impl Default for RobotConfig {
    fn default() -> Self {
        RobotConfig {
            backend: RobotBackend::Sim,
            tool: "hook".into(),
            sim: SimRobotConfig::default(),
            dvrk: DvrkRobotConfig::default(),
        }
    }
}

/// The simulated tracker's noise and the clip's mounting error (`sim::markers::MarkerMount`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimMarkersConfig {
    /// Per-axis noise of one frame's marker pose, millimetres and degrees.
    pub noise_mm: f64,
    pub noise_deg: f64,
}

impl Default for SimMarkersConfig {
    fn default() -> Self {
        SimMarkersConfig {
            noise_mm: 0.5,
            noise_deg: 0.3,
        }
    }
}

/// A camera watching the base and the tip marker, and the markers.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ArucoMarkersConfig {
    /// The camera's left and right image topics (the seed paper: a ZED mini).
    pub left_image: String,
    pub right_image: String,
    /// The image the markers are detected in.
    pub view: StereoView,
    /// Largest left/right stamp difference of a pair, seconds.
    pub max_skew_s: f64,
    /// Longest wait for an image pair, seconds.
    pub timeout_s: f64,
    /// That view's intrinsics: OpenCV FileStorage YAML (`camera_matrix`,
    /// `distortion_coefficients`); for rectified topics the rectified matrix, no distortion.
    pub intrinsics: PathBuf,
    /// DICT_4X4_50, DICT_5X5_250, DICT_6X6_250 or DICT_APRILTAG_36h11.
    pub dictionary: String,
    /// The marker on the arm's base (its frame is the dataset's frame R).
    pub base_id: usize,
    /// Printed side of the base marker's black square, metres.
    pub base_side_m: f64,
    /// The marker on the clip near the instrument tip (frame T).
    pub tip_id: usize,
    pub tip_side_m: f64,
}

impl Default for ArucoMarkersConfig {
    fn default() -> Self {
        ArucoMarkersConfig {
            left_image: "/zed/zed_node/left/image_rect_color".into(),
            right_image: "/zed/zed_node/right/image_rect_color".into(),
            view: StereoView::Left,
            max_skew_s: 0.005,
            timeout_s: 1.0,
            intrinsics: PathBuf::from("marker_camera.yaml"),
            dictionary: "DICT_4X4_50".into(),
            base_id: 0,
            base_side_m: 0.04,
            tip_id: 1,
            tip_side_m: 0.012,
        }
    }
}

/// `[markers]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MarkersConfig {
    pub source: MarkerSource,
    pub sim: SimMarkersConfig,
    pub aruco: ArucoMarkersConfig,
}

impl Default for MarkersConfig {
    fn default() -> Self {
        MarkersConfig {
            source: MarkerSource::Sim,
            sim: SimMarkersConfig::default(),
            aruco: ArucoMarkersConfig::default(),
        }
    }
}

/// Everything `dissect calib record` reads from `--config` (every field optional).
#[derive(Clone, Debug, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CalibRecordConfig {
    /// Seed of the held-out random motions.
    pub seed: u64,
    pub robot: RobotConfig,
    pub markers: MarkersConfig,
    pub record: RecordSettings,
}

fn positive(field: &str, v: f64) -> Result<()> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        bail!("{field} = {v}: must be a positive number")
    }
}

impl CalibRecordConfig {
    /// Reads and checks a configuration file.
    pub fn load(path: &Path) -> Result<CalibRecordConfig> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let config = CalibRecordConfig::from_toml(&text).with_context(|| format!("{}", path.display()))?;
        config.validate().with_context(|| format!("{}", path.display()))?;
        Ok(config)
    }

    /// The configuration a TOML text describes; what it leaves out is the default, unknown
    /// fields are refused.
    pub fn from_toml(text: &str) -> Result<CalibRecordConfig> {
        Ok(toml::from_str(text)?)
    }

    /// The whole configuration as TOML, defaults included.
    pub fn to_toml(&self) -> Result<String> {
        Ok(toml::to_string_pretty(self)?)
    }

    pub fn tool(&self) -> Result<PsmTool> {
        match self.robot.tool.as_str() {
            "lnd" => Ok(PsmTool::Lnd),
            "hook" => Ok(PsmTool::Hook),
            "fbf" => Ok(PsmTool::Fbf),
            other => bail!("robot.tool = {other:?}: not an instrument (lnd, hook or fbf)"),
        }
    }

    pub fn scene_kind(&self) -> Result<sim::scene::SceneKind> {
        let scene = &self.robot.sim.scene;
        sim::scene::SceneKind::parse(scene)
            .with_context(|| format!("robot.sim.scene = {scene:?}: not a scene (liver or chicken)"))
    }

    /// Checks every value the chosen backend and marker source use; the error names the field
    /// and the value.
    pub fn validate(&self) -> Result<()> {
        self.record.validate("record")?;
        self.tool()?;
        match (self.robot.backend, self.markers.source) {
            (RobotBackend::Sim, MarkerSource::Aruco) => bail!(
                "markers.source = \"aruco\" with robot.backend = \"sim\": the simulator has no marker camera; use markers.source = \"sim\""
            ),
            (RobotBackend::Dvrk, MarkerSource::Sim) => bail!(
                "markers.source = \"sim\" with robot.backend = \"dvrk\": a real arm needs a real tracker; use markers.source = \"aruco\""
            ),
            _ => {}
        }
        match self.robot.backend {
            RobotBackend::Sim => {
                self.scene_kind()?;
            }
            RobotBackend::Dvrk => {
                let d = &self.robot.dvrk;
                positive("robot.dvrk.state_timeout_s", d.state_timeout_s)?;
                if !(d.busy_grace_s.is_finite() && d.busy_grace_s >= 0.0) {
                    bail!("robot.dvrk.busy_grace_s = {}: must be a time >= 0", d.busy_grace_s);
                }
            }
        }
        match self.markers.source {
            MarkerSource::Sim => {
                let s = &self.markers.sim;
                for (field, v) in [
                    ("markers.sim.noise_mm", s.noise_mm),
                    ("markers.sim.noise_deg", s.noise_deg),
                ] {
                    if !(v.is_finite() && v >= 0.0) {
                        bail!("{field} = {v}: must be a number >= 0");
                    }
                }
            }
            MarkerSource::Aruco => {
                let a = &self.markers.aruco;
                positive("markers.aruco.base_side_m", a.base_side_m)?;
                positive("markers.aruco.tip_side_m", a.tip_side_m)?;
                positive("markers.aruco.max_skew_s", a.max_skew_s)?;
                positive("markers.aruco.timeout_s", a.timeout_s)?;
                if a.base_id == a.tip_id {
                    bail!(
                        "markers.aruco.tip_id = {}: the same id as base_id; the two markers must differ",
                        a.tip_id
                    );
                }
                let dict = Dictionary::builtin(&a.dictionary)
                    .with_context(|| format!("markers.aruco.dictionary = {:?}", a.dictionary))?;
                for (field, id) in [("markers.aruco.base_id", a.base_id), ("markers.aruco.tip_id", a.tip_id)] {
                    dict.bits(id).with_context(|| format!("{field} = {id}"))?;
                }
                if a.intrinsics.as_os_str().is_empty() {
                    bail!("markers.aruco.intrinsics = \"\": the camera's OpenCV YAML file is needed");
                }
            }
        }
        Ok(())
    }
}

/// One marker the tracker looks for.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MarkerSpec {
    pub id: usize,
    /// Side of the black square, metres (the poses come out in metres).
    pub side_m: f64,
}

/// A real marker tracker: a camera image, our ArUco detection and pose of the base marker `R`
/// and the tip marker `T`, and `g_rt = g_cr^-1 g_ct`.
pub struct ArucoMarkerTracker<C> {
    camera: C,
    view: StereoView,
    intrinsics: MarkerCamera,
    dictionary: Dictionary,
    params: DetectorParams,
    base: MarkerSpec,
    tip: MarkerSpec,
    name: String,
}

impl<C: StereoCamera> ArucoMarkerTracker<C> {
    pub fn new(
        camera: C,
        view: StereoView,
        intrinsics: MarkerCamera,
        dictionary: Dictionary,
        base: MarkerSpec,
        tip: MarkerSpec,
    ) -> Result<Self> {
        intrinsics.validate().context("marker camera intrinsics")?;
        for (what, m) in [("base", base), ("tip", tip)] {
            positive(&format!("{what} marker side_m"), m.side_m)?;
            dictionary
                .bits(m.id)
                .with_context(|| format!("{what} marker id {}", m.id))?;
        }
        if base.id == tip.id {
            bail!("base and tip marker both have id {}: they must differ", base.id);
        }
        let name = format!("ArUco tracker on {} ({:?} view)", camera.name(), view);
        Ok(ArucoMarkerTracker {
            camera,
            view,
            intrinsics,
            dictionary,
            params: DetectorParams::default(),
            base,
            tip,
            name,
        })
    }

    /// The tracker `[markers.aruco]` describes (reads the intrinsics file).
    pub fn from_config(camera: C, config: &ArucoMarkersConfig) -> Result<Self> {
        let intrinsics = MarkerCamera::from_opencv_yaml_file(&config.intrinsics)
            .with_context(|| format!("markers.aruco.intrinsics = {:?}", config.intrinsics.display()))?;
        let dictionary = Dictionary::builtin(&config.dictionary)
            .with_context(|| format!("markers.aruco.dictionary = {:?}", config.dictionary))?;
        ArucoMarkerTracker::new(
            camera,
            config.view,
            intrinsics,
            dictionary,
            MarkerSpec {
                id: config.base_id,
                side_m: config.base_side_m,
            },
            MarkerSpec {
                id: config.tip_id,
                side_m: config.tip_side_m,
            },
        )
    }

    fn find<'d>(
        &self,
        found: &'d [MarkerDetection],
        role: &str,
        spec: MarkerSpec,
    ) -> Result<&'d MarkerDetection, DeviceError> {
        let mut hits = found.iter().filter(|d| d.id == spec.id);
        let seen = || found.iter().map(|d| d.id).collect::<Vec<_>>();
        match (hits.next(), hits.next()) {
            (Some(d), None) => Ok(d),
            (None, _) => Err(DeviceError::Link {
                device: self.name.clone(),
                message: format!("{role} marker (id {}) not seen (ids seen: {:?})", spec.id, seen()),
            }),
            (Some(_), Some(_)) => Err(DeviceError::Link {
                device: self.name.clone(),
                message: format!("{role} marker (id {}) seen more than once; which one is it?", spec.id),
            }),
        }
    }

    /// One frame's poses of the base and the tip marker in the camera, `(g_cr, g_ct)`.
    pub fn observe(&mut self) -> Result<(Pose, Pose), DeviceError> {
        let frame = self.camera.capture()?;
        let gray = match self.view {
            StereoView::Left => frame.left.to_gray(),
            StereoView::Right => frame.right.to_gray(),
        };
        let link = |message: String| DeviceError::Link {
            device: self.name.clone(),
            message,
        };
        let found = detect_markers_with_camera(&gray, &self.dictionary, &self.params, Some(&self.intrinsics))
            .map_err(|e| link(format!("marker detection: {e}")))?;
        let base = self.find(&found, "base", self.base)?;
        let tip = self.find(&found, "tip", self.tip)?;
        let (g_cr, _) = estimate_marker_pose(&base.corners, self.base.side_m, &self.intrinsics)
            .map_err(|e| link(format!("base marker (id {}) pose: {e}", self.base.id)))?;
        let (g_ct, _) = estimate_marker_pose(&tip.corners, self.tip.side_m, &self.intrinsics)
            .map_err(|e| link(format!("tip marker (id {}) pose: {e}", self.tip.id)))?;
        Ok((g_cr, g_ct))
    }
}

impl<C: StereoCamera> MarkerTracker for ArucoMarkerTracker<C> {
    fn name(&self) -> &str {
        &self.name
    }

    fn g_rt(&mut self) -> Result<Pose, DeviceError> {
        let (g_cr, g_ct) = self.observe()?;
        Ok(g_cr.inverse() * g_ct)
    }
}

/// Counts the tracker's frames to report sweep stops done.
struct Counting<'a, M: ?Sized> {
    inner: &'a mut M,
    frames: usize,
    per_stop: usize,
    stops: usize,
    progress: &'a mut dyn FnMut(usize, usize),
}

impl<M: MarkerTracker + ?Sized> MarkerTracker for Counting<'_, M> {
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn g_rt(&mut self) -> Result<Pose, DeviceError> {
        let pose = self.inner.g_rt()?;
        self.frames += 1;
        if self.frames % self.per_stop == 0 {
            (self.progress)(self.frames / self.per_stop, self.stops);
        }
        Ok(pose)
    }
}

/// How many stops (sweeps and held-out motions) a recording makes.
pub fn stop_count(kind: ArmKind, settings: &RecordSettings) -> usize {
    calibration::arm::simulate::sweep_readings(kind, settings.samples).len() + settings.heldout
}

/// The arm's nominal joint limits (dVRK's table).
fn nominal_limits(kind: ArmKind, tool: PsmTool) -> kinematics::JointLimits {
    match kind {
        ArmKind::Psm => psm_nominal(tool).to_poe().limits,
        ArmKind::Ecm => ecm_nominal(EcmScope::Straight).to_poe().limits,
    }
}

/// An arm whose goals are clamped into the nominal joint limits before they are sent,
/// whatever the arm itself enforces. The paper's ECM pitch sweep starts at -45 degrees,
/// one degree past dVRK's -44: that stop is recorded at -44 (the readings are what the
/// dataset keeps).
pub struct LimitedArm<'a, A: ?Sized> {
    inner: &'a mut A,
    limits: kinematics::JointLimits,
}

impl<'a, A: Arm + ?Sized> LimitedArm<'a, A> {
    pub fn new(inner: &'a mut A, limits: kinematics::JointLimits) -> Result<Self> {
        if limits.lower.len() != inner.dof() || limits.upper.len() != inner.dof() {
            bail!(
                "{} has {} joints; the joint limits give {}",
                inner.name(),
                inner.dof(),
                limits.lower.len()
            );
        }
        Ok(LimitedArm { inner, limits })
    }

    fn clamp(&self, goal: &[f64]) -> Result<Vec<f64>, DeviceError> {
        if goal.len() != self.limits.lower.len() {
            return Err(DeviceError::JointCount {
                device: self.inner.name().to_string(),
                expected: self.limits.lower.len(),
                got: goal.len(),
            });
        }
        if let Some((joint, value)) = goal.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(DeviceError::BadCommand {
                device: self.inner.name().to_string(),
                joint,
                joint_name: format!("joint {joint}"),
                value: *value,
                reason: "not finite".into(),
            });
        }
        Ok(goal
            .iter()
            .zip(self.limits.lower.iter().zip(&self.limits.upper))
            .map(|(q, (lo, hi))| q.clamp(*lo, *hi))
            .collect())
    }
}

impl<A: Arm + ?Sized> Arm for LimitedArm<'_, A> {
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn dof(&self) -> usize {
        self.inner.dof()
    }
    fn measured_js(&mut self) -> Result<devices::JointState, DeviceError> {
        self.inner.measured_js()
    }
    fn setpoint_js(&mut self) -> Result<devices::JointState, DeviceError> {
        self.inner.setpoint_js()
    }
    fn servo_jp(&mut self, goal: &[f64]) -> Result<(), DeviceError> {
        let goal = self.clamp(goal)?;
        self.inner.servo_jp(&goal)
    }
    fn move_jp(&mut self, goal: &[f64]) -> Result<(), DeviceError> {
        let goal = self.clamp(goal)?;
        self.inner.move_jp(&goal)
    }
    fn operating_state(&mut self) -> Result<devices::OperatingState, DeviceError> {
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

/// Records a calibration dataset of `arm` through the devices traits: checks the ranges and
/// that the arm is enabled and homed (it never powers an arm), sweeps, and on any failure tells
/// the arm to hold and returns the error (no dataset). `progress(stops_done, stops)` is called
/// after every stop.
pub fn record_arm<A: Arm + ?Sized, M: MarkerTracker + ?Sized, C: Clock + ?Sized>(
    rig: Rig<'_, A, M, C>,
    arm: RecordArm,
    config: &CalibRecordConfig,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<Dataset> {
    config.record.validate("record")?;
    let kind = arm.kind();
    let tool = config.tool()?;
    let Rig {
        arm: device,
        tracker,
        clock,
        stop,
    } = rig;
    let state = device
        .operating_state()
        .with_context(|| format!("reading {}'s state", device.name()))?;
    if state.state != CrtkState::Enabled || !state.is_homed {
        bail!(
            "{}: {:?} (homed: {}); enable and home the arm (dVRK console) before recording; nothing was moved",
            device.name(),
            state.state,
            state.is_homed
        );
    }
    let mut counting = Counting {
        inner: tracker,
        frames: 0,
        per_stop: config.record.frames_averaged.max(1),
        stops: stop_count(kind, &config.record),
        progress,
    };
    let mut limited = LimitedArm::new(&mut *device, nominal_limits(kind, tool))?;
    let rig = Rig {
        arm: &mut limited,
        tracker: &mut counting,
        clock,
        stop,
    };
    let tool = (kind == ArmKind::Psm).then_some(tool);
    match record_sweeps(rig, kind, tool, &config.record, config.seed) {
        Ok(data) => Ok(data),
        Err(e) => {
            drop(limited);
            // Best effort: a faulted or lost arm refuses it, and the error already says why.
            let _ = device.hold();
            Err(e.context(format!(
                "recording {}'s calibration aborted; the arm was told to hold",
                arm.dvrk_name()
            )))
        }
    }
}

/// The simulated rig of one arm: the world (its clock), the arm and the tracker watching it.
pub struct SimRig {
    pub world: sim::world::SimWorld,
    pub arm: sim::world::SharedArm,
    pub tracker: sim::markers::SimMarkerTracker,
}

/// The simulated arm `arm` with its tracker, as `[robot.sim]` and `[markers.sim]` describe;
/// enabled and homed when `robot.sim.power_on`.
pub fn sim_rig(config: &CalibRecordConfig, arm: RecordArm) -> Result<SimRig> {
    let sim = &config.robot.sim;
    // The simulator has one PSM: PSM2 is a second draw of it.
    let seed = match arm {
        RecordArm::Psm2 => sim.seed ^ 0x5053_4d32,
        _ => sim.seed,
    };
    let mut options = sim::world::WorldOptions::new(config.scene_kind()?, seed);
    options.scene_options = Some(sim::scene::SceneOptions {
        // The sweeps never look at the tissue: the coarsest map that samples.
        centre_m: [0.0, 0.0],
        half_extent_m: [0.01, 0.01],
        step_m: 0.001,
    });
    let world = sim::world::SimWorld::new(&options).context("building the simulated world")?;
    let mut shared = match arm {
        RecordArm::Ecm => world.ecm.clone(),
        RecordArm::Psm1 | RecordArm::Psm2 => world.psm.clone().context("the simulated world has no PSM")?,
    };
    if sim.power_on {
        shared.enable()?;
        shared.home()?;
        wait_while_busy(&mut shared, &world.clock, 0.01, 30.0)?;
    }
    let mount = sim::markers::MarkerMount {
        noise_sd_m: config.markers.sim.noise_mm * 1e-3,
        noise_sd_rad: config.markers.sim.noise_deg.to_radians(),
        ..sim::markers::MarkerMount::default()
    };
    let tracker = sim::markers::SimMarkerTracker::new(shared.clone(), mount, seed ^ 0x6d61_726b);
    Ok(SimRig {
        world,
        arm: shared,
        tracker,
    })
}

impl SimRig {
    /// GROUND TRUTH of the recording, written into a simulated dataset so that
    /// `dissect calib arm --data` can measure the fit against it.
    pub fn truth(&self) -> Truth {
        Truth {
            model: self.arm.with(|a| a.true_model().clone()),
            g_rb: self.tracker.true_g_rb(),
            g_dt: self.tracker.true_g_dt(),
        }
    }
}

/// A recording on the simulator (`robot.backend = "sim"`), its dataset carrying the truth and
/// the tracker's noise.
pub fn record_sim(
    config: &CalibRecordConfig,
    arm: RecordArm,
    stop: &AtomicBool,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<Dataset> {
    config.validate()?;
    if config.robot.backend != RobotBackend::Sim {
        bail!(
            "robot.backend = {:?}: record_sim records on the simulator only",
            config.robot.backend
        );
    }
    let mut rig = sim_rig(config, arm)?;
    let truth = rig.truth();
    let mut data = record_arm(
        Rig {
            arm: &mut rig.arm,
            tracker: &mut rig.tracker,
            clock: &rig.world.clock,
            stop,
        },
        arm,
        config,
        progress,
    )?;
    data.truth = Some(truth);
    data.noise = Some(NoiseFile {
        position_mm: config.markers.sim.noise_mm,
        rotation_deg: config.markers.sim.noise_deg,
        frames_averaged: config.record.frames_averaged,
    });
    Ok(data)
}

#[cfg(test)]
mod tests {
    use super::*;
    use calibration::arm::evaluate::evaluate;
    use calibration::arm::fit::{fit_arm, FitOptions};
    use calibration::aruco::draw_marker;
    use devices::StereoFrame;
    use geometry::{rotation_angle_between, so3_exp, Vector3};
    use kinematics::calibration_sweep_ranges;
    use nalgebra::Matrix3;

    fn small(samples: usize) -> CalibRecordConfig {
        CalibRecordConfig {
            record: RecordSettings {
                samples,
                frames_averaged: 3,
                heldout: 20,
                ..RecordSettings::default()
            },
            ..CalibRecordConfig::default()
        }
    }

    fn err_of(text: &str) -> String {
        match CalibRecordConfig::from_toml(text).and_then(|c| c.validate()) {
            Ok(()) => panic!("accepted: {text}"),
            Err(e) => format!("{e:#}"),
        }
    }

    #[test]
    fn calib_record_config_prints_every_default_and_names_bad_fields() {
        let text = CalibRecordConfig::default().to_toml().unwrap();
        for field in [
            "backend",
            "power_on",
            "domain_id",
            "source",
            "noise_mm",
            "intrinsics",
            "tip_side_m",
            "frames_averaged",
        ] {
            assert!(text.contains(field), "{field} missing from\n{text}");
        }
        assert_eq!(
            CalibRecordConfig::from_toml(&text).unwrap(),
            CalibRecordConfig::default()
        );
        let cases = [
            ("[robot]\nspeed = 1\n", "speed"),
            ("[record]\nsamples = 3\n", "record.samples = 3"),
            ("[record]\nframes_averaged = 0\n", "record.frames_averaged = 0"),
            ("[robot]\ntool = \"saw\"\n", "robot.tool = \"saw\""),
            ("[robot]\nbackend = \"ros1\"\n", "ros1"),
            ("[robot.sim]\nscene = \"moon\"\n", "robot.sim.scene = \"moon\""),
            ("[markers.sim]\nnoise_mm = -1.0\n", "markers.sim.noise_mm = -1"),
            ("[markers]\nsource = \"aruco\"\n", "the simulator has no marker camera"),
            ("[robot]\nbackend = \"dvrk\"\n", "a real arm needs a real tracker"),
            (
                "[robot]\nbackend = \"dvrk\"\n[markers]\nsource = \"aruco\"\n[markers.aruco]\ntip_side_m = 0.0\n",
                "markers.aruco.tip_side_m = 0",
            ),
            (
                "[robot]\nbackend = \"dvrk\"\n[markers]\nsource = \"aruco\"\n[markers.aruco]\ntip_id = 0\n",
                "markers.aruco.tip_id = 0",
            ),
            (
                "[robot]\nbackend = \"dvrk\"\n[markers]\nsource = \"aruco\"\n[markers.aruco]\ndictionary = \"DICT_9X9\"\n",
                "markers.aruco.dictionary = \"DICT_9X9\"",
            ),
            (
                "[robot]\nbackend = \"dvrk\"\n[markers]\nsource = \"aruco\"\n[markers.aruco]\nbase_id = 50\n",
                "markers.aruco.base_id = 50",
            ),
            (
                "[robot]\nbackend = \"dvrk\"\n[robot.dvrk]\nstate_timeout_s = 0.0\n[markers]\nsource = \"aruco\"\n",
                "robot.dvrk.state_timeout_s = 0",
            ),
        ];
        for (text, want) in cases {
            let got = err_of(text);
            assert!(got.contains(want), "{text:?}: {got}");
        }
        assert!(RecordArm::parse("psm3").is_err());
    }

    /// The same image on both sides of a stereo camera.
    struct StillCamera(imaging::RgbImage);

    impl StereoCamera for StillCamera {
        fn name(&self) -> &str {
            "still camera"
        }
        fn capture(&mut self) -> Result<StereoFrame, DeviceError> {
            Ok(StereoFrame {
                stamp_s: 0.0,
                left: self.0.clone(),
                right: self.0.clone(),
            })
        }
    }

    /// Pixels of the marker's unit square (OpenCV's corner 0 at (0, 0)) for a marker of side
    /// `side_m` at `g_cm` seen by a pinhole camera `k`.
    fn image_from_marker(k: &Matrix3<f64>, g_cm: &Pose, side_m: f64) -> Matrix3<f64> {
        let r = g_cm.rotation;
        let rt = Matrix3::from_columns(&[r.column(0).into_owned(), r.column(1).into_owned(), g_cm.translation]);
        let unit_to_marker = Matrix3::new(side_m, 0.0, -side_m / 2.0, 0.0, -side_m, side_m / 2.0, 0.0, 0.0, 1.0);
        k * rt * unit_to_marker
    }

    /// A marker facing the camera (its z towards it), tilted by the rotation vector `rv`.
    fn pose(rv: [f64; 3], t: [f64; 3]) -> Pose {
        let facing = Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0);
        Pose::new(so3_exp(&Vector3::from(rv)) * facing, Vector3::from(t))
    }

    #[test]
    fn calib_record_aruco_tracker_recovers_g_rt_from_synthetic_images() {
        let dict = Dictionary::builtin("DICT_4X4_50").unwrap();
        let (fx, cx, cy) = (700.0, 319.5, 239.5);
        let k = Matrix3::new(fx, 0.0, cx, 0.0, fx, cy, 0.0, 0.0, 1.0);
        let base = MarkerSpec { id: 3, side_m: 0.04 };
        let tip = MarkerSpec { id: 7, side_m: 0.02 };
        // Base marker on the table to the left, tip marker on the clip to the right, tilted
        // differently in each scene.
        let scenes = [
            (
                pose([0.3, 0.1, 0.05], [-0.06, 0.02, 0.40]),
                pose([-0.2, 0.3, 0.4], [0.07, -0.03, 0.33]),
            ),
            (
                pose([-0.4, 0.0, 1.0], [-0.05, -0.04, 0.45]),
                pose([0.25, -0.35, -0.6], [0.06, 0.04, 0.30]),
            ),
            (
                pose([0.1, 0.5, -0.3], [-0.07, 0.0, 0.38]),
                pose([0.45, 0.1, 2.0], [0.05, 0.0, 0.28]),
            ),
            (
                pose([0.0, -0.3, 0.2], [-0.04, 0.05, 0.50]),
                pose([-0.5, -0.2, 0.0], [0.08, -0.02, 0.36]),
            ),
        ];
        // One marker at its pose in the camera, as the renderer draws it.
        let draw = |img: &mut imaging::GrayImage, marker: &MarkerSpec, g_cm: &Pose| {
            draw_marker(
                img,
                &dict,
                marker.id,
                &image_from_marker(&k, g_cm, marker.side_m),
                4,
                20,
                235,
            )
            .unwrap();
        };
        let (mut worst_mm, mut worst_deg) = (0.0f64, 0.0f64);
        for (g_cr, g_ct) in &scenes {
            let mut img = imaging::GrayImage::filled(640, 480, 200);
            draw(&mut img, &base, g_cr);
            draw(&mut img, &tip, g_ct);
            let camera = StillCamera(img.to_rgb());
            let intrinsics = MarkerCamera::pinhole(fx, fx, cx, cy);
            let mut tracker =
                ArucoMarkerTracker::new(camera, StereoView::Left, intrinsics, dict.clone(), base, tip).unwrap();
            let got = tracker.g_rt().unwrap();
            let want = g_cr.inverse() * *g_ct;
            worst_mm = worst_mm.max((got.translation - want.translation).norm() * 1e3);
            worst_deg = worst_deg.max(rotation_angle_between(&got.rotation, &want.rotation).to_degrees());
        }
        // Measured: worst 0.86 mm and 0.22 degrees, mostly the 2 cm tip marker's depth at 30 cm.
        eprintln!("ArUco g_rt on synthetic images: worst {worst_mm:.3} mm, {worst_deg:.3} deg");
        assert!(worst_mm < 1.5, "{worst_mm} mm");
        assert!(worst_deg < 1.0, "{worst_deg} deg");

        // A frame without the tip marker names it.
        let (g_cr, _) = &scenes[0];
        let mut img = imaging::GrayImage::filled(640, 480, 200);
        draw(&mut img, &base, g_cr);
        let mut tracker = ArucoMarkerTracker::new(
            StillCamera(img.to_rgb()),
            StereoView::Right,
            MarkerCamera::pinhole(fx, fx, cx, cy),
            dict.clone(),
            base,
            tip,
        )
        .unwrap();
        let err = tracker.g_rt().unwrap_err().to_string();
        assert!(
            err.contains("tip marker (id 7) not seen") && err.contains("[3]"),
            "{err}"
        );
        // An empty frame names the base marker first.
        let mut tracker = ArucoMarkerTracker::new(
            StillCamera(imaging::GrayImage::filled(640, 480, 200).to_rgb()),
            StereoView::Left,
            MarkerCamera::pinhole(fx, fx, cx, cy),
            dict,
            base,
            tip,
        )
        .unwrap();
        let err = tracker.g_rt().unwrap_err().to_string();
        assert!(err.contains("base marker (id 3) not seen"), "{err}");
    }

    /// Records `arm` on the simulator and fits it; returns the calibrated model's mean error
    /// per axis against the noise-free truth on the held-out motions, mm.
    fn record_and_fit(arm: RecordArm, config: &CalibRecordConfig) -> ([f64; 3], [f64; 3], Dataset) {
        let mut last = (0, 0);
        let data = record_sim(config, arm, &AtomicBool::new(false), &mut |done, all| {
            last = (done, all)
        })
        .unwrap();
        assert_eq!(last.0, last.1, "progress ended at {last:?}");
        assert_eq!(last.1, data.samples.len() + data.heldout.len());
        let report = fit_arm(&data, &FitOptions::default()).unwrap();
        let table = evaluate(&data, &report).unwrap();
        (table.calibrated_vs_truth.unwrap().mean_mm, table.nominal.mean_mm, data)
    }

    #[test]
    fn calib_record_sim_psm_and_ecm_recordings_fit_their_arms() {
        let config = small(240);
        let (psm_mm, psm_nominal_mm, psm1) = record_and_fit(RecordArm::Psm1, &config);
        let (ecm_mm, ecm_nominal_mm, ecm) = record_and_fit(RecordArm::Ecm, &config);
        eprintln!(
            "calibrated vs truth (held-out mean X/Y/Z): PSM1 {psm_mm:.3?} mm (nominal vs markers {psm_nominal_mm:.2?}), ECM {ecm_mm:.3?} mm (nominal {ecm_nominal_mm:.2?})"
        );
        assert_eq!((psm1.arm, psm1.tool), (ArmKind::Psm, Some(PsmTool::Hook)));
        assert_eq!((ecm.arm, ecm.tool), (ArmKind::Ecm, None));
        assert_eq!(psm1.samples.len(), 240);
        assert_eq!(ecm.samples.len(), 240);
        assert!(psm_mm.iter().all(|e| *e < 0.3), "{psm_mm:?}");
        assert!(ecm_mm.iter().all(|e| *e < 0.3), "{ecm_mm:?}");
        assert!(psm_nominal_mm.iter().any(|e| *e > 1.0), "{psm_nominal_mm:?}");
        // Every stop inside the paper's ranges and the joint limits; the ranges covered.
        for (data, kind) in [(&psm1, ArmKind::Psm), (&ecm, ArmKind::Ecm)] {
            let ranges = calibration_sweep_ranges(kind);
            let limits = nominal_limits(kind, PsmTool::Hook);
            for (i, (lo, hi)) in ranges.iter().enumerate() {
                // The other joints' sweeps hold this one at zero.
                let (lo, hi) = (lo.min(0.0).max(limits.lower[i]), hi.max(0.0).min(limits.upper[i]));
                let qs: Vec<f64> = data.samples.iter().chain(&data.heldout).map(|s| s.q[i]).collect();
                let (min, max) = qs.iter().fold((f64::MAX, f64::MIN), |(a, b), q| (a.min(*q), b.max(*q)));
                assert!(
                    min >= lo - 1e-3 && max <= hi + 1e-3,
                    "{kind:?} joint {i}: {min}..{max} outside {lo}..{hi}"
                );
                // A reading lags the trajectory's end by up to a degree (the simulated joint's
                // first-order tracking; record_sweeps keeps the readings, not the goals).
                let slack = 0.02 * (hi - lo);
                assert!(
                    min < lo + slack && max > hi - slack,
                    "{kind:?} joint {i}: {min}..{max} misses {lo}..{hi}"
                );
            }
        }
        // PSM2 is another arm.
        let psm2 = record_sim(&small(48), RecordArm::Psm2, &AtomicBool::new(false), &mut |_, _| {}).unwrap();
        let a = psm1.truth.as_ref().unwrap();
        let b = psm2.truth.as_ref().unwrap();
        assert!((a.g_rb.translation - b.g_rb.translation).norm() > 1e-3);
    }

    #[test]
    fn calib_record_refuses_a_disabled_arm_and_aborts_on_a_fault() {
        let mut config = small(48);
        config.robot.sim.power_on = false;
        let err = format!(
            "{:#}",
            record_sim(&config, RecordArm::Psm1, &AtomicBool::new(false), &mut |_, _| {}).unwrap_err()
        );
        assert!(err.contains("Disabled") && err.contains("nothing was moved"), "{err}");

        // A joint that stops moving (it hit something): the tracking error faults the arm.
        let config = small(48);
        let mut rig = sim_rig(&config, RecordArm::Psm1).unwrap();
        rig.arm.with(|a| a.block_joint(0, true));
        let mut stops = 0;
        let err = record_arm(
            Rig {
                arm: &mut rig.arm,
                tracker: &mut rig.tracker,
                clock: &rig.world.clock,
                stop: &AtomicBool::new(false),
            },
            RecordArm::Psm1,
            &config,
            &mut |done, _| stops = done,
        )
        .unwrap_err();
        let err = format!("{err:#}");
        assert!(err.contains("fault") && err.contains("told to hold"), "{err}");
        assert_eq!(stops, 0);

        // Ctrl-C before the first stop.
        let err = format!(
            "{:#}",
            record_sim(&small(48), RecordArm::Ecm, &AtomicBool::new(true), &mut |_, _| {}).unwrap_err()
        );
        assert!(err.contains("interrupted"), "{err}");
    }
}
