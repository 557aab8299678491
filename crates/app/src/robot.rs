//! `dissect run` on a robot: the devices of `[robot]` in the run's configuration. The built-in
//! simulator is the default (`backend = "sim"`); `backend = "dvrk"` drives a dVRK over ROS 2
//! (`[robot.dvrk]`: the PSM's CRTK topics, the endoscope's image topics, the lab's endoscope
//! calibration and PSM model files) with the energy switch of `[robot.energy]`. The procedure
//! is the same function either way ([`crate::procedure::run`]); only the simulator gives
//! ground truth, so a robot's report has the paper's figures and not the truth's.
//!
//! The same configuration runs against our simulator served as a dVRK graph
//! (`dissect sim serve --ros2`), so a lab tests its `dvrk.toml` before the robot moves.
//!
//! Safe by construction: the run never powers or homes a real arm (the operator does, from the
//! dVRK console) and refuses to start unless the arm reports enabled and homed; without a
//! switch (`[robot.energy] backend = "none"`) the run must be a dry run
//! (`procedure.energy = false`), and the stand-in switch refuses to turn anything on.
//!
//! ```
//! use app::run_config::RunConfig;
//! let config = RunConfig::from_toml(
//!     "[robot]\nbackend = \"dvrk\"\n[robot.dvrk]\nendoscope_calibration = \"calib.json\"\n\
//!      arm_model = \"psm1.json\"\n",
//! )
//! .unwrap();
//! // No switch configured and energy left on: refused before anything connects.
//! let err = config.validate().unwrap_err();
//! assert!(format!("{err:#}").contains("procedure.energy"));
//! ```

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use devices::{Arm, CrtkState, DeviceError, EnergyMode, EnergySwitch};
use serde::{Deserialize, Serialize};

use crate::procedure::{Devices, Endoscope, EndoscopeSummary, Event, RunOutcome};
use crate::run_config::RunConfig;

/// Where the devices are.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    /// The built-in simulator (`scene`, `seed`, `[camera]`, `[motion]`).
    Sim,
    /// A dVRK over ROS 2 (`[robot.dvrk]`, `[robot.energy]`).
    Dvrk,
}

/// `[robot]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RobotConfig {
    pub backend: Backend,
    pub dvrk: DvrkConfig,
    pub energy: EnergyConfig,
}

impl Default for RobotConfig {
    fn default() -> Self {
        Self {
            backend: Backend::Sim,
            dvrk: DvrkConfig::default(),
            energy: EnergyConfig::default(),
        }
    }
}

/// `[robot.dvrk]`: the PSM and the endoscope on ROS 2, and the lab's calibrations.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DvrkConfig {
    /// The PSM holding the hook (`PSM1`, `PSM2`, `PSM3`).
    pub arm: String,
    /// A namespace in front of the arm's topics, e.g. `"/lab2"`; `""` for dVRK's default.
    pub namespace: String,
    /// ROS_DOMAIN_ID of the arm and the endoscope.
    pub domain_id: u16,
    /// No valid `measured_js` within this long: the arm counts as lost, seconds.
    pub state_timeout_s: f64,
    /// After `move_jp`, how long the arm counts as busy before its state says so, seconds.
    pub busy_grace_s: f64,
    /// The endoscope's raw image topics (the calibration below rectifies them).
    pub left_image: String,
    pub right_image: String,
    /// Largest left/right stamp difference of a pair, seconds.
    pub max_skew_s: f64,
    /// `capture` waits this long for a new pair before failing, seconds.
    pub camera_timeout_s: f64,
    /// The endoscope's stereo calibration (`dissect stereo calibrate --out`), in metres.
    pub endoscope_calibration: String,
    /// The PSM's model of the hook's working point: a model file (`dissect kin fk --model`
    /// reads the same) or a `psm_calibration.json` the procedure cached; `""` with
    /// `procedure.arm_model = "nominal"`. `dissect calib arm` fits the tip marker's frame:
    /// give `working_point_m` with such a model.
    pub arm_model: String,
    /// Where the hook's working point is in the model's tip frame, metres (the clip's mount
    /// from the tip marker to the working point, from its drawing), applied after the model's
    /// own tip offset; `[0, 0, 0]` (the default) for a model of the working point already.
    pub working_point_m: [f64; 3],
    /// How long to wait for the arm's first state (DDS discovery), seconds.
    pub connect_timeout_s: f64,
}

impl Default for DvrkConfig {
    fn default() -> Self {
        Self {
            arm: "PSM1".into(),
            namespace: String::new(),
            domain_id: 0,
            state_timeout_s: 0.1,
            busy_grace_s: 0.5,
            left_image: "/ecm/left/image_raw".into(),
            right_image: "/ecm/right/image_raw".into(),
            max_skew_s: 0.005,
            camera_timeout_s: 1.0,
            endoscope_calibration: String::new(),
            arm_model: String::new(),
            working_point_m: [0.0; 3],
            connect_timeout_s: 10.0,
        }
    }
}

/// Which energy switch.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EnergyBackend {
    /// No switch: a dry run (`procedure.energy = false`); turning energy on is refused.
    None,
    /// Our serial switch and firmware (`energy` crate).
    Serial,
}

/// `[robot.energy]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnergyConfig {
    pub backend: EnergyBackend,
    /// Serial port, e.g. `/dev/ttyACM0` (a `/dev/serial/by-id/...` link survives replugging).
    pub port: String,
    /// `safe` (framed, checksummed, with the firmware's watchdog) or `sitl` (the seed
    /// authors' single bytes, no watchdog).
    pub protocol: String,
    /// The firmware's watchdog: energy off when no refresh arrives within this long, seconds.
    pub watchdog_s: f64,
}

impl Default for EnergyConfig {
    fn default() -> Self {
        Self {
            backend: EnergyBackend::None,
            port: String::new(),
            protocol: "safe".into(),
            watchdog_s: 0.1,
        }
    }
}

impl RobotConfig {
    /// Checks what can be checked without connecting: names the field at fault.
    pub fn validate(&self, procedure_energy: bool, arm_model: &str) -> Result<()> {
        if self.backend == Backend::Sim {
            return Ok(());
        }
        let d = &self.dvrk;
        self.dvrk_arm_config().validate().context("[robot.dvrk]")?;
        self.stereo_config().validate().context("[robot.dvrk]")?;
        if d.endoscope_calibration.is_empty() {
            bail!("robot.dvrk.endoscope_calibration: empty; give the endoscope's `dissect stereo calibrate` file");
        }
        if arm_model == "calibrated" && d.arm_model.is_empty() {
            bail!(
                "robot.dvrk.arm_model: empty with procedure.arm_model = \"calibrated\"; give the PSM's \
                 `dissect calib arm` model file, or set procedure.arm_model = \"nominal\""
            );
        }
        if d.working_point_m
            .iter()
            .any(|v| !v.is_finite() || v.abs() > MAX_WORKING_POINT_M)
        {
            bail!(
                "robot.dvrk.working_point_m: {:?} must be finite and within {MAX_WORKING_POINT_M} m of the model's tip",
                d.working_point_m
            );
        }
        if !(d.connect_timeout_s.is_finite() && d.connect_timeout_s > 0.0) {
            bail!("robot.dvrk.connect_timeout_s: {} must be positive", d.connect_timeout_s);
        }
        let e = &self.energy;
        match e.backend {
            EnergyBackend::None if procedure_energy => bail!(
                "procedure.energy: true with [robot.energy] backend = \"none\"; configure the switch \
                 (backend = \"serial\") or make it a dry run (procedure.energy = false)"
            ),
            EnergyBackend::None => {}
            EnergyBackend::Serial => {
                if e.port.is_empty() {
                    bail!("robot.energy.port: empty; give the switch's serial port, e.g. /dev/ttyACM0");
                }
                e.protocol
                    .parse::<energy::Protocol>()
                    .map_err(|m| anyhow::anyhow!("robot.energy.protocol: {m}"))?;
                if !(0.01..=1.0).contains(&e.watchdog_s) {
                    bail!("robot.energy.watchdog_s: {} must be 0.01 to 1 s", e.watchdog_s);
                }
            }
        }
        Ok(())
    }

    pub(crate) fn dvrk_arm_config(&self) -> dvrk::DvrkArmConfig {
        let d = &self.dvrk;
        dvrk::DvrkArmConfig {
            namespace: d.namespace.clone(),
            domain_id: d.domain_id,
            state_timeout_s: d.state_timeout_s,
            busy_grace_s: d.busy_grace_s,
            ..dvrk::DvrkArmConfig::psm(d.arm.clone())
        }
    }

    pub(crate) fn stereo_config(&self) -> dvrk::DvrkStereoConfig {
        let d = &self.dvrk;
        dvrk::DvrkStereoConfig {
            name: "endoscope".into(),
            left_image: d.left_image.clone(),
            right_image: d.right_image.clone(),
            left_info: None,
            right_info: None,
            domain_id: d.domain_id,
            max_skew_s: d.max_skew_s,
            timeout_s: d.camera_timeout_s,
        }
    }
}

/// The stand-in switch of a dry run: always off, and it says so; turning anything on is
/// refused (the configuration promised it would never be asked).
struct NoSwitch;

impl EnergySwitch for NoSwitch {
    fn name(&self) -> &str {
        "no energy switch (dry run)"
    }
    fn set(&mut self, mode: Option<EnergyMode>) -> Result<(), DeviceError> {
        match mode {
            None => Ok(()),
            Some(m) => Err(DeviceError::Config {
                device: self.name().into(),
                field: "robot.energy.backend".into(),
                message: format!("{m:?} on refused: there is no switch (\"none\")"),
            }),
        }
    }
    fn state(&mut self) -> Result<Option<EnergyMode>, DeviceError> {
        Ok(None)
    }
    fn fault(&mut self) -> Option<String> {
        None
    }
}

/// The endoscope from a stereo calibration file (`dissect stereo calibrate --out`, or the
/// `endoscope_calibration.json` a simulated run caches).
pub fn load_endoscope(path: &Path) -> Result<Endoscope> {
    let calibration = calibration::camera::StereoCalibration::load_json(path)
        .with_context(|| format!("robot.dvrk.endoscope_calibration: reading {}", path.display()))?;
    let (rectification, camera) = calibration
        .rectified()
        .with_context(|| format!("robot.dvrk.endoscope_calibration: rectifying {}", path.display()))?;
    let summary = calibration.summary();
    Ok(Endoscope {
        rectification,
        camera,
        g_sim_c: geometry::Pose::identity(),
        summary: EndoscopeSummary {
            source: format!("file {}", path.display()),
            views_used: summary.pairs_used,
            rms_stereo_px: summary.rms_stereo,
            baseline_m: summary.baseline_m,
            true_baseline_m: f64::NAN,
            fx_px: camera.fx_px,
            true_fx_px: f64::NAN,
        },
    })
}

/// The PSM model: the lab's file, or dVRK's nominal tables for the hook.
fn load_arm_model(config: &RunConfig, base: &Path) -> Result<kinematics::PoeModel> {
    if config.procedure.arm_model == "nominal" {
        // dVRK's tables with the hook's working point, as the simulator's nominal PSM.
        let working_point = geometry::Vector3::from(kinematics::HOOK_WORKING_POINT_M);
        return Ok(kinematics::psm_nominal(kinematics::PsmTool::Hook)
            .to_poe()
            .with_tip_offset(geometry::Pose::from_translation(working_point)));
    }
    let path = base.join(&config.robot.dvrk.arm_model);
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("robot.dvrk.arm_model: reading {}", path.display()))?;
    // A model file, or the procedure's own calibration cache (`psm_calibration.json`: the
    // model under "model").
    let value: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("robot.dvrk.arm_model: {} is not JSON", path.display()))?;
    let text = match value.get("model") {
        Some(model) => model.to_string(),
        None => text,
    };
    let file =
        kinematics::ModelFile::from_json(&text).with_context(|| format!("robot.dvrk.arm_model: {}", path.display()))?;
    let (kind, _, model) = file
        .to_model()
        .with_context(|| format!("robot.dvrk.arm_model: {}", path.display()))?;
    if kind != kinematics::ArmKind::Psm {
        bail!(
            "robot.dvrk.arm_model: {} is a model of {kind:?}, not of a PSM",
            path.display()
        );
    }
    let mount = geometry::Pose::from_translation(geometry::Vector3::from(config.robot.dvrk.working_point_m));
    let tip_offset = model.tip_offset * mount;
    Ok(model.with_tip_offset(tip_offset))
}

/// A clip's mount is centimetres; a larger `working_point_m` is a unit mistake (millimetres).
const MAX_WORKING_POINT_M: f64 = 0.1;

/// The energy switch of `[robot.energy]` (the dry run's stand-in with `backend = "none"`).
pub(crate) fn open_energy_switch(r: &RobotConfig) -> Result<Box<dyn EnergySwitch>> {
    Ok(match r.energy.backend {
        EnergyBackend::None => Box::new(NoSwitch),
        EnergyBackend::Serial => {
            let protocol = r
                .energy
                .protocol
                .parse::<energy::Protocol>()
                .map_err(anyhow::Error::msg)?;
            let mut options = energy::SerialOptions::new(r.energy.port.clone(), protocol);
            options.watchdog = std::time::Duration::from_secs_f64(r.energy.watchdog_s);
            Box::new(energy::SerialEnergySwitch::open(options).context("robot.energy: opening the switch")?)
        }
    })
}

/// A dVRK's devices as `[robot]` names them, connected.
pub(crate) struct DvrkRig {
    pub arm: dvrk::DvrkArm,
    pub camera: dvrk::DvrkStereoCamera,
    pub energy: Box<dyn EnergySwitch>,
}

impl DvrkRig {
    /// Opens the switch, connects to the arm and the endoscope and waits (at most
    /// `connect_timeout_s`, or until `stop`) for the arm's first state (DDS discovery).
    pub(crate) fn connect(r: &RobotConfig, stop: &AtomicBool) -> Result<DvrkRig> {
        let energy = open_energy_switch(r)?;
        let mut arm = dvrk::DvrkArm::new(r.dvrk_arm_config()).context("robot.dvrk: connecting to the arm")?;
        let camera =
            dvrk::DvrkStereoCamera::new(r.stereo_config()).context("robot.dvrk: connecting to the endoscope")?;
        let waited = Instant::now();
        while let Err(e) = arm.operating_state() {
            if waited.elapsed().as_secs_f64() > r.dvrk.connect_timeout_s {
                bail!(
                    "robot.dvrk: no state from {} within {:.1} s (connect_timeout_s): {e}",
                    r.dvrk.arm,
                    r.dvrk.connect_timeout_s
                );
            }
            if stop.load(std::sync::atomic::Ordering::SeqCst) {
                bail!("interrupted before {} answered", r.dvrk.arm);
            }
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
        Ok(DvrkRig { arm, camera, energy })
    }

    /// The devices for the procedure, on ROS time: the devices' stamps are, and the
    /// supervisor compares them with the loop's clock.
    pub(crate) fn devices(&mut self) -> Devices<'_> {
        Devices {
            camera: &mut self.camera,
            psm: &mut self.arm,
            energy: &mut *self.energy,
            clock: &ROS_CLOCK,
        }
    }
}

static ROS_CLOCK: dvrk::RosClock = dvrk::RosClock;

/// Runs the procedure on a dVRK as `config.robot` says; relative file names are taken from
/// `base` (the configuration file's folder). Fails before anything moves when a file is
/// unreadable, the robot does not answer or the arm is not enabled and homed.
pub fn run_dvrk(
    config: &RunConfig,
    base: &Path,
    stop: &AtomicBool,
    events: &mut dyn FnMut(Event),
) -> Result<RunOutcome> {
    config.validate()?;
    let wall = Instant::now();
    let r = &config.robot;
    let endoscope = load_endoscope(&base.join(&r.dvrk.endoscope_calibration))?;
    let model = load_arm_model(config, base)?;
    events(Event::Stage("connecting to the dVRK"));
    let mut rig = DvrkRig::connect(r, stop)?;
    let state = rig
        .arm
        .operating_state()
        .context("robot.dvrk: the arm's operating state")?;
    if state.state != CrtkState::Enabled || !state.is_homed {
        bail!(
            "{} is {:?}{}: enable and home it from the dVRK console first (dissect never powers a real arm)",
            r.dvrk.arm,
            state.state,
            if state.is_homed { "" } else { ", not homed" }
        );
    }
    let mut devices = rig.devices();
    crate::procedure::run(
        config,
        &mut devices,
        None,
        &endoscope,
        Ok((model, None)),
        stop,
        events,
        wall,
    )
}

/// The folder relative paths of a configuration file are taken from.
pub fn config_base(config_path: Option<&Path>) -> PathBuf {
    config_path
        .and_then(Path::parent)
        .map(Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from("."))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A dvrk configuration that validates, changed by `edit`; the error it gives, if any.
    fn dvrk_error(edit: impl FnOnce(&mut RunConfig)) -> Option<String> {
        let mut config = RunConfig::default();
        config.procedure.energy = false;
        config.robot.backend = Backend::Dvrk;
        config.robot.dvrk.endoscope_calibration = "calib.json".into();
        config.robot.dvrk.arm_model = "psm1.json".into();
        edit(&mut config);
        config.validate().err().map(|e| format!("{e:#}"))
    }

    #[test]
    fn robot_config_errors_name_the_field() {
        assert_eq!(dvrk_error(|_| {}), None);
        assert_eq!(RunConfig::default().validate().ok(), Some(()));
        type Edit = Box<dyn FnOnce(&mut RunConfig)>;
        let cases: [(&str, Edit); 9] = [
            (
                "robot.dvrk.endoscope_calibration",
                Box::new(|c| c.robot.dvrk.endoscope_calibration.clear()),
            ),
            ("robot.dvrk.arm_model", Box::new(|c| c.robot.dvrk.arm_model.clear())),
            ("procedure.energy", Box::new(|c| c.procedure.energy = true)),
            (
                "robot.energy.port",
                Box::new(|c| c.robot.energy.backend = EnergyBackend::Serial),
            ),
            (
                "robot.energy.protocol",
                Box::new(|c| {
                    c.robot.energy.backend = EnergyBackend::Serial;
                    c.robot.energy.port = "/dev/ttyACM0".into();
                    c.robot.energy.protocol = "morse".into();
                }),
            ),
            (
                "fault",
                Box::new(|c| c.fault = Some(crate::faults::FaultPlan::campaign(1))),
            ),
            ("[robot.dvrk]", Box::new(|c| c.robot.dvrk.arm = "PSM 1".into())),
            (
                "robot.dvrk.connect_timeout_s",
                Box::new(|c| c.robot.dvrk.connect_timeout_s = 0.0),
            ),
            (
                "robot.dvrk.working_point_m",
                Box::new(|c| c.robot.dvrk.working_point_m = [0.0, 0.0, 12.0]),
            ),
        ];
        for (field, edit) in cases {
            let err = dvrk_error(edit).unwrap_or_else(|| panic!("{field}: accepted"));
            assert!(err.contains(field), "{field}: {err}");
        }
        // The nominal model needs no file.
        assert_eq!(
            dvrk_error(|c| {
                c.robot.dvrk.arm_model.clear();
                c.procedure.arm_model = "nominal".into();
            }),
            None
        );
        // Every field is written out and read back.
        let mut config = RunConfig::default();
        config.robot.backend = Backend::Dvrk;
        config.robot.dvrk.domain_id = 7;
        let text = config.to_toml().unwrap();
        assert!(
            text.contains("[robot.dvrk]") && text.contains("[robot.energy]"),
            "{text}"
        );
        assert_eq!(RunConfig::from_toml(&text).unwrap(), config);
    }

    #[test]
    fn the_dry_run_switch_refuses_energy_and_reports_off() {
        let mut switch = NoSwitch;
        assert!(switch.set(None).is_ok());
        let err = switch.set(Some(EnergyMode::Monopolar)).unwrap_err().to_string();
        assert!(err.contains("robot.energy.backend"), "{err}");
        assert_eq!(switch.state().unwrap(), None);
    }

    #[test]
    fn arm_models_load_from_a_model_file_or_the_procedures_cache() {
        let dir = std::env::temp_dir().join(format!("dissect-robot-model-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let tool = kinematics::PsmTool::Hook;
        let model = kinematics::psm_nominal(tool).to_poe();
        let file = kinematics::ModelFile::from_model(kinematics::ArmKind::Psm, Some(tool), &model);
        std::fs::write(dir.join("model.json"), file.to_json()).unwrap();
        std::fs::write(
            dir.join("cache.json"),
            format!("{{\"model\": {}, \"summary\": {{}}}}", file.to_json()),
        )
        .unwrap();
        let ecm = kinematics::ecm_nominal(kinematics::EcmScope::Straight).to_poe();
        let ecm_file = kinematics::ModelFile::from_model(kinematics::ArmKind::Ecm, None, &ecm);
        std::fs::write(dir.join("ecm.json"), ecm_file.to_json()).unwrap();
        std::fs::write(dir.join("bad.json"), "{ not json").unwrap();
        let mut config = RunConfig::default();
        let q = [0.1, -0.2, 0.12, 0.3, 0.2, -0.1];
        for name in ["model.json", "cache.json"] {
            config.robot.dvrk.arm_model = name.into();
            let loaded = load_arm_model(&config, &dir).unwrap();
            let d = (loaded.fk(&q).translation - model.fk(&q).translation).norm();
            assert!(d < 1e-12, "{name}: {d}");
        }
        // A model of the tip marker with the clip's mount: the working point 12 mm along the
        // marker's z and 3 mm along its x, wherever the wrist points.
        config.robot.dvrk.arm_model = "model.json".into();
        config.robot.dvrk.working_point_m = [0.003, 0.0, 0.012];
        let mounted = load_arm_model(&config, &dir).unwrap();
        let marker = model.fk(&q);
        let expected = marker.transform_point(&geometry::Vector3::new(0.003, 0.0, 0.012));
        let d = (mounted.fk(&q).translation - expected).norm();
        assert!(d < 1e-12, "the mount: {d}");
        config.robot.dvrk.working_point_m = [0.0; 3];
        for (name, says) in [
            ("ecm.json", "not of a PSM"),
            ("bad.json", "not JSON"),
            ("missing.json", "reading"),
        ] {
            config.robot.dvrk.arm_model = name.into();
            let err = format!("{:#}", load_arm_model(&config, &dir).unwrap_err());
            assert!(err.contains(says) && err.contains(name), "{name}: {err}");
        }
        std::fs::remove_dir_all(&dir).ok();
    }
}
