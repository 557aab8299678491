//! The procedure's settings: one TOML file, every field optional (defaults filled in), unknown
//! fields refused, every value checked before anything moves. `dissect run --print-config`
//! writes the whole file with its defaults, so a lab starts from a complete one.

use std::path::Path;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

/// Everything `dissect run` can be told.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunConfig {
    /// `liver` or `chicken`: the simulated scene, and on a robot which two tissues the
    /// boundary runs between (pig liver and gallbladder, or chicken skin and muscle).
    pub scene: String,
    /// Seed of the simulated world; the same seed reproduces the run exactly.
    pub seed: u64,
    pub camera: CameraConfig,
    /// The simulator's tissue motion (breathing-like; still by default).
    pub motion: MotionConfig,
    pub procedure: ProcedureConfig,
    pub stereo: stereo::SgmParams,
    pub planning: planning::BoundaryParams,
    /// How each frame's boundary is registered to the plan's (`procedure.track_boundary`).
    pub track: planning::ShiftParams,
    pub pbvs: control::PbvsParams,
    pub tip: control::TipParams,
    pub probe: control::DisparityProbe,
    pub supervisor: control::SupervisorParams,
    /// How the PSM is calibrated before the procedure (`procedure.arm_model = "calibrated"`).
    pub arm_calibration: crate::arm_calibration::RecordSettings,
    /// A fault injected on purpose (none by default): e.g. `[fault]` with
    /// `kind = "arm-link-loss"` and `after_energised_cycles = 3` ([`crate::faults`]).
    pub fault: Option<crate::faults::FaultPlan>,
    /// Where the devices are: the built-in simulator (default) or a dVRK ([`crate::robot`]).
    pub robot: crate::robot::RobotConfig,
}

impl Default for RunConfig {
    fn default() -> Self {
        Self {
            scene: "liver".into(),
            seed: 1,
            camera: CameraConfig::default(),
            motion: MotionConfig::default(),
            procedure: ProcedureConfig::default(),
            stereo: stereo::SgmParams::default(),
            planning: planning::BoundaryParams::default(),
            track: planning::ShiftParams::default(),
            pbvs: control::PbvsParams::default(),
            tip: control::TipParams {
                // The shipped model's working-tip keypoint on the simulator's frames, when the
                // tip is in sight: 0.2-0.6 px off (measured at the registration poses).
                pixel_sd_px: 0.5,
                // The hook's disparity matched as one over its pixels came out high (0.2-1.4 mm
                // too near on validation seeds 101-108): the pixels are the wire's surface, a
                // radius nearer than its axis and slanting behind the tip. The match now gives
                // each pixel its surface's offset from the drawing (`tip_match::HookSurface`),
                // which leaves nothing to subtract. (A constant here had made deliveries worse
                // only because the bias had been hiding the hook 0.5 mm in the tissue.)
                disparity_bias_px: 0.0,
                // With the calibrated PSM (0.1 mm against the markers) what is left between
                // kinematics and camera is the registration's error: 0.2-0.5 mm rms residual
                // at 640x512, the same everywhere on a path a few centimetres long.
                initial_offset_sd_m: 0.001,
                offset_prior_sd_m: 0.0005,
                offset_drift_per_m: 0.01,
                // Kinematics alone stays within the registration's error for seconds while the
                // hook is hidden (energy needs the camera, `procedure.energy_vision_max_age_s`).
                confidence_half_life_s: 5.0,
                // Re-acquiring on a keypoint the filter keeps rejecting trusts the camera over
                // the filter; while the hook is hidden the camera is the one that is wrong.
                reacquire_after: 30,
                ..control::TipParams::default()
            },
            probe: control::DisparityProbe::default(),
            supervisor: control::SupervisorParams::default(),
            arm_calibration: crate::arm_calibration::RecordSettings::default(),
            fault: None,
            robot: crate::robot::RobotConfig::default(),
        }
    }
}

/// The endoscope's images.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraConfig {
    pub width: usize,
    pub height: usize,
    /// Chessboard views rendered for the endoscope's calibration.
    pub calibration_views: usize,
}

impl Default for CameraConfig {
    fn default() -> Self {
        Self {
            width: 640,
            height: 512,
            calibration_views: 16,
        }
    }
}

/// The simulated tissue's motion: a sinusoidal displacement of the whole tissue, as
/// breathing moves the liver under the endoscope. Zero amplitude: still.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MotionConfig {
    /// Peak displacement along the world's x, y and z (z up), metres.
    pub amplitude_m: [f64; 3],
    /// One breath, seconds.
    pub period_s: f64,
}

impl Default for MotionConfig {
    fn default() -> Self {
        Self {
            amplitude_m: [0.0; 3],
            period_s: 4.0,
        }
    }
}

impl MotionConfig {
    /// Breathing as `--motion` turns it on: 2 mm up and down, 1 mm and 0.5 mm across (4.6 mm
    /// peak to peak), 15 breaths a minute.
    pub fn breathing() -> Self {
        Self {
            amplitude_m: [0.0005, 0.001, 0.002],
            period_s: 4.0,
        }
    }

    /// Whether the tissue moves at all.
    pub fn is_on(&self) -> bool {
        self.amplitude_m.iter().any(|a| *a != 0.0)
    }

    /// The simulator's motion, `None` when still.
    pub fn to_sim(&self) -> Option<sim::world::TissueMotion> {
        self.is_on().then_some(sim::world::TissueMotion {
            amplitude_m: self.amplitude_m,
            period_s: self.period_s,
        })
    }
}

/// How the procedure runs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ProcedureConfig {
    /// One control cycle (one camera frame), seconds.
    pub period_s: f64,
    /// The PSM model the loop uses: `calibrated` (the seed paper's marker sweeps, fitted and
    /// cached in the output folder) or `nominal` (dVRK's tables; the registration and the tip
    /// filter then absorb its error, a few millimetres).
    pub arm_model: String,
    /// Depths the stereo matcher searches, metres (nearest, farthest): sets the disparity range.
    pub depth_range_m: [f64; 2],
    /// Arm poses at which the camera sees the tip for the camera-to-arm registration.
    pub registration_poses: usize,
    /// Frames averaged (median) at each registration pose.
    pub frames_per_pose: usize,
    /// How far the registration poses spread around the start (x, y, depth), metres. A
    /// registration fitted within 12 mm of the start was 2 mm off 40-50 mm along the path
    /// (benchmark liver 2, chicken 3); 24 mm brought the marks on validation seeds 101-103 to
    /// 0.08-0.23 mm from the boundary, against 0.07-0.35.
    pub registration_spread_m: [f64; 3],
    /// Then the registration is fitted again with the tip also seen at this many poses above
    /// the planned path's goal points, evenly along it (0: around the start only). Fitted
    /// around the start alone, the registration's rotation error can grow along the path
    /// (the camera-arm agreement check, `max_tip_offset_m`, ended benchmark liver 2 and
    /// chicken 2 40-50 mm along it). Off by default, the evidence mixed: on validation seeds
    /// 101-106 (8 points) with 4 such poses the kinematic tip came nearer the true one (liver
    /// 102 0.65 -> 0.55 mm, 104 0.49 -> 0.38) but the liver's deliveries did worse (101 0.35
    /// -> 0.56 mm mean, 102 0.14 -> 0.50: the direction of a 0.6 mm tip error against the
    /// boundary), liver 103 lost the boundary and liver 104 ended on the camera's keypoint
    /// drifting 1.6 mm; the chicken's no worse.
    pub registration_path_poses: usize,
    /// Those poses are this far above their goal points, towards the camera, metres: placed
    /// through the first registration (its error there is what they measure, 1-2 mm), the
    /// hook must stay clear of the tissue.
    pub registration_path_height_m: f64,
    /// Poses whose tip is further than this from the registration the others agree on are
    /// left out (a keypoint on the wrong part of the hook), metres. With the nominal arm model
    /// its error (1.5-2 mm rms over the poses) needs about 3 mm here.
    pub registration_inlier_m: f64,
    /// A registration whose residual RMS is above this is refused, metres.
    pub max_registration_rms_m: f64,
    /// The run ends (energy off, the arm holding) when the fused tip is further than this
    /// from where the arm's kinematics put it through the registration, or 4 times the
    /// registration's rms residual if that is more, metres: camera and arm disagree, and the
    /// supervisor, which reads the fused tip, cannot tell which is right. Seen: the camera's
    /// tip depth biased 1 mm towards it, the arm sent deeper, the tip under the surface and the
    /// camera seeing the hook where it leaves the tissue, 5 mm nearer.
    pub max_tip_offset_m: f64,
    /// Energy only while the fused tip is within this of where the kinematics put it, metres
    /// (half `max_tip_offset_m`): further apart, one of them is off by half a millimetre or
    /// more. Seen (validation liver 104 with registration poses along the path): the camera's
    /// keypoint drifting 1.6 mm across the boundary, the fused tip with it, energy on 1.2-1.6
    /// mm off the path before the agreement check ended the run. Healthy runs stay within
    /// 0.3-0.9 mm.
    pub energy_max_tip_offset_m: f64,
    /// The tip first goes this far above the first boundary point (towards the camera), and
    /// leaves the last one the same way, metres.
    pub approach_height_m: f64,
    /// The hook's working point follows the boundary this far above the surface (towards the
    /// camera), metres. The working point is the wire's axis, a radius (0.6 mm) inside its
    /// surface: 0.3 mm presses the wire half its radius into the tissue, as a hook is drawn
    /// along it, with the tip still in sight (pressed deeper it hides from the camera; the
    /// simulated switch delivers within 1 mm of the surface). On validation seeds 101-105
    /// with the wire's surface modelled: at 0.6 mm (touching) deliveries were 0.63-0.72 mm from
    /// the boundary on liver 101-102, at 0.3 mm 0.33-0.39.
    pub contact_height_m: f64,
    /// Fewer goal points than this on the boundary: nothing to do, the run stops.
    pub min_path_points: usize,
    /// At most this many goal points are followed (0: all of them).
    pub max_path_points: usize,
    /// The model's tissue labels within this many pixels of their boundary are decided again
    /// by the two tissues' local colours (`planning::snap_to_colour`; 0: as the model gives
    /// them): the masks' edge can sit a few pixels to one side of the visible edge. On the
    /// validation seeds 8 and 16 both took chicken 103's deliveries from 2.6 mm to 0.8-0.9 mm
    /// off the true boundary; 8 did no worse on the others.
    pub colour_band_px: usize,
    /// Goal points nearer than this to the image's border are left out, pixels: the camera
    /// must see the hook around its tip there (the tip's window, `tip_window_px`), and at the
    /// left border the right camera does not see what the left one does.
    pub goal_margin_px: f64,
    /// Energy along the boundary (off: a dry run that only follows the path).
    pub energy: bool,
    /// The run is aborted when it has not finished after this much simulated time, seconds.
    pub max_duration_s: f64,
    /// When the supervisor trips on the tip estimate's confidence alone (the hook hidden for a
    /// moment, e.g. behind the raised tissue), the arm holds with energy off for at most this
    /// long, seconds, waiting for the camera to see the tip again; then the run goes on (the
    /// latch acknowledged) or aborts.
    pub recovery_timeout_s: f64,
    /// At most this many such holds per run.
    pub max_recoveries: usize,
    /// While such a hold has waited this long, seconds, for a tip the model finds no trace of
    /// (the hook in sight, its tip not: hidden behind the instrument's own wrist as seen from
    /// the camera), the hook is drawn back along its shaft and turned about it, as at the
    /// start, one orientation per wait (0 for never).
    pub turn_hidden_tip_after_s: f64,
    /// Energy only while the camera confirmed the tip (an accepted keypoint) within this
    /// long, seconds (0.1: this frame or the one before); the arm may move on its kinematics
    /// for longer (see `tip`).
    pub energy_vision_max_age_s: f64,
    /// The run ends when the model has not found the hook at all for this long, seconds.
    pub max_hook_unseen_s: f64,
    /// The run ends when the tip filter has rejected every tip keypoint the camera gave for
    /// this long, seconds: camera and arm disagree by more than the filter's gate (a
    /// confident misdetection, an arm that is not where its readings say). Healthy validation
    /// runs reject at most 9 frames in a row (0.6 s).
    pub max_tip_rejected_s: f64,
    /// The tip's disparity is searched this far either side of the one the estimate predicts,
    /// pixels.
    pub tip_match_range_px: f64,
    /// Half size of the image window matched around the tip each cycle, pixels.
    pub tip_window_px: usize,
    /// The working tip's keypoint is used only when it is at least this fraction of the
    /// hook's length (as seen across the view at the tip's depth) from the bend's keypoint.
    pub min_hook_apparent_length: f64,
    /// The working tip's pixel may be where the hook's wire ends on the instrument's mask
    /// ([`crate::wire_end`], searched along the hook's drawing at the tip filter's estimate):
    /// that or the model's keypoint, whichever lies nearer the estimate. Off: the keypoint.
    pub tip_from_wire_end: bool,
    /// Re-plan from every frame: the boundary extracted again around where it was, and the
    /// path moved by how far it moved (`track`), so that the cut follows moving tissue.
    pub track_boundary: bool,
    /// The re-planning's window reaches this far around the boundary's pixels, pixels.
    pub track_margin_px: usize,
    /// Energy only while a frame within this long placed the boundary, seconds.
    pub energy_plan_max_age_s: f64,
    /// The run ends when no frame has placed the boundary for this long, seconds.
    pub max_boundary_unseen_s: f64,
}

impl Default for ProcedureConfig {
    fn default() -> Self {
        Self {
            period_s: 1.0 / 15.0,
            arm_model: "calibrated".into(),
            depth_range_m: [0.04, 0.16],
            registration_poses: 12,
            frames_per_pose: 3,
            registration_spread_m: [0.024, 0.024, 0.006],
            registration_path_poses: 0,
            registration_path_height_m: 0.006,
            registration_inlier_m: 0.001,
            max_registration_rms_m: 0.003,
            max_tip_offset_m: 0.002,
            energy_max_tip_offset_m: 0.001,
            approach_height_m: 0.004,
            contact_height_m: 0.0003,
            min_path_points: 3,
            max_path_points: 0,
            colour_band_px: 8,
            goal_margin_px: 40.0,
            energy: true,
            max_duration_s: 120.0,
            recovery_timeout_s: 1.5,
            tip_match_range_px: 4.0,
            max_recoveries: 5,
            turn_hidden_tip_after_s: 0.5,
            energy_vision_max_age_s: 0.1,
            max_hook_unseen_s: 2.0,
            max_tip_rejected_s: 1.0,
            tip_window_px: 40,
            min_hook_apparent_length: 0.35,
            tip_from_wire_end: true,
            track_boundary: true,
            track_margin_px: 12,
            energy_plan_max_age_s: 0.2,
            max_boundary_unseen_s: 2.0,
        }
    }
}

impl RunConfig {
    /// Reads and checks a TOML file; errors name the file and the field.
    pub fn load(path: &Path) -> Result<RunConfig> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let config = RunConfig::from_toml(&text).with_context(|| format!("{}", path.display()))?;
        config.validate().with_context(|| format!("{}", path.display()))?;
        Ok(config)
    }

    /// The configuration a TOML text describes: every value it leaves out is this type's
    /// default, field by field (a `[tip]` section that sets one value keeps the procedure's
    /// other tip settings, not the library's), and unknown fields are refused.
    pub fn from_toml(text: &str) -> Result<RunConfig> {
        let given: toml::Table = toml::from_str(text)?;
        let mut merged = toml::Table::try_from(RunConfig::default())?;
        merge(&mut merged, given);
        Ok(merged.try_into()?)
    }

    /// The whole configuration as TOML, defaults included.
    pub fn to_toml(&self) -> Result<String> {
        Ok(toml::to_string_pretty(self)?)
    }

    pub fn scene_kind(&self) -> Result<sim::scene::SceneKind> {
        sim::scene::SceneKind::parse(&self.scene)
            .with_context(|| format!("scene: {:?} is not a scene (liver or chicken)", self.scene))
    }

    /// Checks every value; the error names the field and the value.
    pub fn validate(&self) -> Result<()> {
        self.scene_kind()?;
        let c = &self.camera;
        if !(64..=4096).contains(&c.width) || !(64..=4096).contains(&c.height) {
            bail!(
                "camera.width/height: {}x{} must be 64 to 4096 pixels",
                c.width,
                c.height
            );
        }
        let m = &self.motion;
        if m.amplitude_m.iter().any(|a| !(a.is_finite() && a.abs() <= 0.02)) {
            bail!(
                "motion.amplitude_m: {:?} must be finite and at most 20 mm",
                m.amplitude_m
            );
        }
        if !(m.period_s.is_finite() && m.period_s >= 0.5) {
            bail!("motion.period_s: {} must be at least 0.5 s", m.period_s);
        }
        if c.calibration_views < 4 {
            bail!("camera.calibration_views: {} (at least 4)", c.calibration_views);
        }
        let p = &self.procedure;
        let positive = |field: &str, v: f64| -> Result<()> {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                bail!("procedure.{field}: {v} must be a positive number")
            }
        };
        positive("period_s", p.period_s)?;
        if !matches!(p.arm_model.as_str(), "calibrated" | "nominal") {
            bail!("procedure.arm_model: {:?} (calibrated or nominal)", p.arm_model);
        }
        self.arm_calibration.validate("arm_calibration")?;
        positive("max_registration_rms_m", p.max_registration_rms_m)?;
        positive("max_tip_offset_m", p.max_tip_offset_m)?;
        positive("energy_max_tip_offset_m", p.energy_max_tip_offset_m)?;
        positive("registration_inlier_m", p.registration_inlier_m)?;
        positive("registration_path_height_m", p.registration_path_height_m)?;
        positive("approach_height_m", p.approach_height_m)?;
        if !(p.contact_height_m.is_finite() && (0.0..0.002).contains(&p.contact_height_m)) {
            bail!(
                "procedure.contact_height_m: {} must be in [0, 2 mm)",
                p.contact_height_m
            );
        }
        positive("max_duration_s", p.max_duration_s)?;
        positive("recovery_timeout_s", p.recovery_timeout_s)?;
        if !(p.turn_hidden_tip_after_s.is_finite() && p.turn_hidden_tip_after_s >= 0.0) {
            bail!(
                "procedure.turn_hidden_tip_after_s: {} must be a number of seconds, at least 0",
                p.turn_hidden_tip_after_s
            );
        }
        positive("energy_vision_max_age_s", p.energy_vision_max_age_s)?;
        positive("max_hook_unseen_s", p.max_hook_unseen_s)?;
        positive("max_tip_rejected_s", p.max_tip_rejected_s)?;
        positive("tip_match_range_px", p.tip_match_range_px)?;
        positive("energy_plan_max_age_s", p.energy_plan_max_age_s)?;
        positive("max_boundary_unseen_s", p.max_boundary_unseen_s)?;
        if !(p.min_hook_apparent_length.is_finite() && (0.0..1.0).contains(&p.min_hook_apparent_length)) {
            bail!(
                "procedure.min_hook_apparent_length: {} must be in [0, 1)",
                p.min_hook_apparent_length
            );
        }
        let [near, far] = p.depth_range_m;
        if !(near.is_finite() && far.is_finite() && 0.0 < near && near < far) {
            bail!(
                "procedure.depth_range_m: {:?} needs 0 < nearest < farthest",
                p.depth_range_m
            );
        }
        if p.registration_poses < 4 {
            bail!("procedure.registration_poses: {} (at least 4)", p.registration_poses);
        }
        if p.frames_per_pose == 0 {
            bail!("procedure.frames_per_pose: 0 (at least 1)");
        }
        if p.registration_spread_m.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
            bail!(
                "procedure.registration_spread_m: {:?} must be positive",
                p.registration_spread_m
            );
        }
        if p.min_path_points < 2 {
            bail!("procedure.min_path_points: {} (at least 2)", p.min_path_points);
        }
        if !(p.goal_margin_px.is_finite() && p.goal_margin_px >= 0.0) {
            bail!("procedure.goal_margin_px: {} must be 0 or more", p.goal_margin_px);
        }
        if p.tip_window_px < 8 {
            bail!("procedure.tip_window_px: {} (at least 8)", p.tip_window_px);
        }
        stereo::SgmMatcher::new(self.stereo.clone()).context("stereo")?;
        self.planning.validate().context("planning")?;
        self.track.validate().context("track")?;
        self.pbvs.validate().context("pbvs")?;
        self.tip.validate().context("tip")?;
        self.supervisor.validate(6).context("supervisor")?;
        self.robot.validate(p.energy, &p.arm_model)?;
        if self.robot.backend != crate::robot::Backend::Sim && self.fault.is_some() {
            bail!("fault: faults are injected on the simulator only (robot.backend = \"sim\")");
        }
        Ok(())
    }
}

/// Puts `given` over `base`, table by table.
fn merge(base: &mut toml::Table, given: toml::Table) {
    for (key, value) in given {
        match (base.get_mut(&key), value) {
            (Some(toml::Value::Table(b)), toml::Value::Table(g)) => merge(b, g),
            (_, value) => {
                base.insert(key, value);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn printed_defaults_read_back_the_same() {
        let config = RunConfig::default();
        let text = config.to_toml().unwrap();
        let back = RunConfig::from_toml(&text).unwrap();
        assert_eq!(back, config);
        config.validate().unwrap();
    }

    #[test]
    fn a_partial_section_keeps_the_other_defaults_of_the_procedure() {
        let config = RunConfig::from_toml("seed = 4\n[tip]\ndisparity_sd_px = 0.3\n").unwrap();
        let default = RunConfig::default();
        assert_eq!(config.seed, 4);
        assert_eq!(config.tip.disparity_sd_px, 0.3);
        assert_eq!(config.tip.pixel_sd_px, default.tip.pixel_sd_px);
        assert_ne!(default.tip.pixel_sd_px, control::TipParams::default().pixel_sd_px);
        assert_eq!(config.procedure, default.procedure);
    }

    #[test]
    fn unknown_fields_and_bad_values_are_named() {
        let err = RunConfig::from_toml("[procedure]\nperiod = 0.1\n").unwrap_err();
        assert!(err.to_string().contains("period"), "{err}");
        let config = RunConfig::from_toml("[procedure]\nperiod_s = -1.0\n").unwrap();
        let err = format!("{:#}", config.validate().unwrap_err());
        assert!(err.contains("procedure.period_s") && err.contains("-1"), "{err}");
        let config = RunConfig::from_toml("[procedure]\nmax_tip_offset_m = 0.0\n").unwrap();
        let err = format!("{:#}", config.validate().unwrap_err());
        assert!(err.contains("procedure.max_tip_offset_m"), "{err}");
        for field in [
            "energy_max_tip_offset_m",
            "registration_path_height_m",
            "max_tip_rejected_s",
            "turn_hidden_tip_after_s",
        ] {
            let config = RunConfig::from_toml(&format!("[procedure]\n{field} = -0.001\n")).unwrap();
            let err = format!("{:#}", config.validate().unwrap_err());
            assert!(err.contains(&format!("procedure.{field}")), "{err}");
        }
        let config = RunConfig::from_toml("scene = \"kidney\"\n").unwrap();
        let err = format!("{:#}", config.validate().unwrap_err());
        assert!(err.contains("kidney"), "{err}");
    }
}
