//! The procedure: one autonomous energy delivery along the tissue boundary, on any devices
//! ([`run`] over [`Devices`]): the simulator's ([`run_sim`], the default) or a dVRK's
//! ([`crate::robot::run_dvrk`]).
//!
//! 1. **Endoscope**: on the simulator, the stereo calibration from rendered chessboard views
//!    (cached in the output folder), its rectification; the loop never reads the renderer's
//!    intrinsics. On a robot, the lab's calibration file.
//! 2. **PSM calibration** (`procedure.arm_model = "calibrated"`, the default): on the
//!    simulator, the seed paper's marker sweeps recorded on the simulated arm through the
//!    devices traits and fitted ([`crate::arm_calibration`], cached in the output folder); on a
//!    robot, the lab's model file.
//! 3. **Registration**: the tip seen by the camera (keypoint and its disparity) at N arm poses
//!    against the arm model's forward kinematics, a point-set fit on the poses that agree
//!    (`control::register_camera_to_arm_consensus`).
//! 4. **Plan**: one frame at the start pose, rectified, matched (SGM), perceived (tissue masks),
//!    and the boundary extracted (`planning`) as ordered goal points; the tip approaches the
//!    first from above and leaves the last the same way.
//! 5. **Servo**: every cycle a new frame is rectified, the model finds the hook's keypoints and
//!    mask, the tip's pixel is its keypoint or where its wire ends on the mask
//!    ([`crate::wire_end`]), whichever is nearer the estimate, the tip's disparity is matched
//!    on the hook's own pixels ([`crate::tip_match`]), the tip localiser fuses keypoint and
//!    disparity with the kinematics, the step law moves the tip goal at most one step along
//!    the path, and the joint goal goes to the arm through the safety supervisor, which alone
//!    switches energy, only along boundary segments. A tip the camera loses holds the arm,
//!    energy off; one hidden behind the instrument's own wrist is brought back into view by
//!    drawing the hook back and turning it about its shaft.
//! 6. **End**: energy off, the arm holding, whether the path was done or the run aborted.
//!
//! Ground truth ([`GroundTruth`], the simulator's only) is read only into [`Truth`] records for
//! the report, never by the loop.

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use control::{
    distance_to_path, CycleInputs, HookKeypoints, Keypoint, Pbvs, Registration, Supervisor, TipLocaliser,
    TipObservation, TipServo, Verdict,
};
use devices::{wait_while_busy, Arm, Clock, EnergyMode, EnergySwitch, StereoCamera, StereoFrame};
use geometry::{Pose, Vector3};
use imaging::{GrayImage, RgbImage};
use kinematics::{IkOptions, PoeModel};
use perception::model::{Class, Prediction, Predictor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use sim::world::{SimWorld, WorldOptions};
use stereo::rectify::Rectification;
use stereo::{Disparity, RectifiedStereo, SgmMatcher, SgmParams};

use crate::run_config::RunConfig;
use crate::wire_end::WireEndSearch;

/// What the procedure tells whoever shows its progress.
#[derive(Clone, Debug, PartialEq)]
pub enum Event {
    /// A stage started.
    Stage(&'static str),
    /// One servo cycle: the goal being approached among the path's points.
    Cycle { goal_index: usize, path_points: usize },
}

/// The endoscope as the loop knows it: its calibration's rectification.
pub struct Endoscope {
    pub rectification: Rectification,
    pub camera: RectifiedStereo,
    /// GROUND TRUTH for the report: the pose taking points of our rectified left frame into
    /// the simulator's.
    pub g_sim_c: Pose,
    pub summary: EndoscopeSummary,
}

/// One rectified stereo frame.
struct Rectified {
    stamp_s: f64,
    left: RgbImage,
    left_grey: GrayImage,
    right_grey: GrayImage,
}

/// Milliseconds per stage, summed over cycles.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct StageMs {
    pub render: f64,
    pub rectify: f64,
    pub perception: f64,
    pub stereo: f64,
    /// Re-planning each frame around the boundary (`procedure.track_boundary`), SGM excluded.
    pub planning: f64,
    pub control: f64,
}

impl StageMs {
    /// The pipeline's share: everything but the renderer (which stands in for a camera).
    pub fn pipeline(&self) -> f64 {
        self.rectify + self.perception + self.stereo + self.planning + self.control
    }
}

/// One servo cycle as the report draws it.
#[derive(Clone, Debug, Serialize)]
pub struct CycleRecord {
    pub t_s: f64,
    /// Fused tip estimate, our camera frame C, metres.
    pub tip_c: [f64; 3],
    /// Vision-only tip (keypoint and disparity), when there was one.
    pub vision_tip_c: Option<[f64; 3]>,
    /// GROUND TRUTH: the true tip in our camera frame (none without a simulator).
    pub true_tip_c: Option<[f64; 3]>,
    pub goal_index: usize,
    pub energy_on: bool,
    /// The cycle is on the boundary part of the path (energy allowed there).
    pub on_boundary: bool,
    /// The arm held this cycle (energy off) waiting for the tip to be seen again.
    pub holding: bool,
    /// What the tip filter did with this cycle's vision.
    pub vision: String,
    pub tip_confidence: f64,
    /// The fused tip less the kinematic one (the tip filter's offset), C, metres.
    pub tip_offset_c: [f64; 3],
    pub pipeline_ms: f64,
    /// An injected fault ([`crate::faults`]) had struck by this cycle.
    pub fault: bool,
    /// How far the loop has moved the path since the plan (re-planned from this frame or an
    /// earlier one; zero when not tracking), C, metres.
    pub path_offset_c: [f64; 3],
    /// This frame's own measure of that, from its boundary alone (before the filter; none when
    /// the frame did not place the boundary or the loop does not track it), C, metres.
    pub boundary_shift_c: Option<[f64; 3]>,
    /// GROUND TRUTH: how far the tissue has moved since the plan's frame, C, metres.
    pub true_tissue_shift_c: Option<[f64; 3]>,
}

impl CycleRecord {
    /// GROUND TRUTH: where on the tissue the true tip was, as the plan saw the tissue (the
    /// true tip less the true motion since the plan), C, metres.
    pub fn true_tip_on_tissue_c(&self) -> Option<Vector3<f64>> {
        Some(Vector3::from(self.true_tip_c?) - Vector3::from(self.true_tissue_shift_c?))
    }
}

/// The planned path.
#[derive(Clone, Debug, Serialize)]
pub struct PlannedPath {
    /// Every waypoint the tip goes through, in order: where it started, above the first
    /// boundary point, the boundary points, above the last. Our camera frame, metres.
    pub waypoints_c: Vec<[f64; 3]>,
    /// `waypoints_c[boundary.0..=boundary.1]` are the boundary's goal points.
    pub boundary: (usize, usize),
    /// The boundary's goal points themselves, on the tissue's surface (the waypoints are
    /// `contact_height_m` above them), C, metres.
    pub goals_c: Vec<[f64; 3]>,
    pub goal_pixels: Vec<[f64; 2]>,
    pub boundary_pixels: Vec<[f64; 2]>,
    pub confidence: Vec<f64>,
    /// The whole boundary as extracted (before `procedure.max_path_points` shortened the path):
    /// what later frames are registered to when the loop re-plans, C, metres.
    pub tracked_c: Vec<[f64; 3]>,
    /// Their pixels in the plan's frame (where the texture patches are cut).
    pub tracked_px: Vec<[f64; 2]>,
    /// The boundary as the tracker extracts it (in its window, `Session::window_boundary`)
    /// from the plan's frame: what later frames' boundaries are registered to, so that
    /// whatever the window's matching does differently from the whole frame's is no motion
    /// (validation liver 104, still tissue: a false shift of 0.26 mm in depth on average
    /// against `tracked_c`, 0.03 against this). Empty: the tracker registers to `tracked_c`.
    pub shift_reference_c: Vec<[f64; 3]>,
    pub plan_ms: f64,
}

impl PlannedPath {
    pub fn boundary_c(&self) -> &[[f64; 3]] {
        &self.waypoints_c[self.boundary.0..=self.boundary.1]
    }
}

/// GROUND TRUTH kept for the report (the loop never reads it).
#[derive(Clone, Debug, Default)]
pub struct Truth {
    /// A simulator gave the truth (on a robot only the energy figures are filled, from the
    /// switch's own reports).
    pub available: bool,
    /// The left rectified camera of the simulator in the tissue's frame, the tissue at rest
    /// (the world's frame when it is still).
    pub g_tissue_sim: Pose,
    /// The true boundary line in the simulator's camera frame, the tissue at rest.
    pub boundary_sim: Vec<[f64; 3]>,
    /// How far the tissue had moved from rest at the plan's frame, our camera frame C, metres
    /// (zero when it is still).
    pub plan_shift_c: [f64; 3],
    /// The planning frame's left rectified image, for the report's picture.
    pub first_left: Option<RgbImage>,
    /// Energy marks (true positions of delivery, tissue frame) and their dwell.
    pub marks_tissue: Vec<TrueMark>,
    pub energy_on_s: f64,
    /// The switch reported energy off after the run.
    pub energy_off_at_end: bool,
    /// How far the true tip moved in the half second after the run ended (the arm holding).
    pub tip_drift_after_end_m: f64,
}

/// Everything the run measured; the report is made from it.
pub struct RunOutcome {
    pub completed: bool,
    pub abort_reason: Option<String>,
    pub endoscope: EndoscopeSummary,
    /// The PSM's calibration (none with `procedure.arm_model = "nominal"`).
    pub arm_calibration: Option<crate::arm_calibration::ArmCalibrationSummary>,
    pub registration: Option<Registration>,
    /// Registration poses at which the camera saw the tip: around the start, above the path.
    pub registration_poses: [usize; 2],
    /// How far the hook was turned about its shaft at the start for the camera to see its tip
    /// (0: as it was), radians.
    pub start_roll_rad: f64,
    pub path: Option<PlannedPath>,
    pub cycles: Vec<CycleRecord>,
    pub first_prediction: Option<Prediction>,
    pub times: StageMs,
    pub duration_sim_s: f64,
    pub wall_s: f64,
    pub supervisor_trips: usize,
    /// Holds waiting for the tip to be seen again, the run going on after.
    pub recoveries: usize,
    /// Times the hook was turned about its shaft during such a hold, its tip hidden.
    pub hidden_tip_turns: usize,
    /// Times the tip filter's offset was re-anchored to the kinematics (camera and arm agreed,
    /// the filter did not).
    pub tip_reanchors: usize,
    pub truth: Truth,
    pub g_sim_c: Pose,
    /// The injected fault and the servo cycle it struck at (none struck: `None`).
    pub fault: Option<(crate::faults::FaultPlan, Option<usize>)>,
}

/// The world a configuration describes.
pub fn world_options(config: &RunConfig) -> Result<WorldOptions> {
    let mut options = WorldOptions::new(config.scene_kind()?, config.seed);
    options.rig.width = config.camera.width;
    options.rig.height = config.camera.height;
    options.instrument = Some(sim::instrument::InstrumentKind::Pch);
    options.motion = config.motion.to_sim();
    Ok(options)
}

/// The disparity search that covers the configured depth range, as SGM wants it (a multiple
/// of 16 disparities).
pub fn sgm_params_for(camera: &RectifiedStereo, depth_range_m: [f64; 2], base: &SgmParams) -> SgmParams {
    let d = |z: f64| camera.fx_px * camera.baseline_m / z - camera.doffs_px;
    let (d_near, d_far) = (d(depth_range_m[0]), d(depth_range_m[1]));
    let min_disp = (d_far.floor() as i32 - 2).max(0);
    let num_disp = (((d_near.ceil() as i32 + 2 - min_disp).max(16) as u32).div_ceil(16)) * 16;
    SgmParams {
        min_disp,
        num_disp,
        ..base.clone()
    }
}

/// Runs the procedure on the simulator. `stop` is polled every cycle (Ctrl-C): when raised the
/// run aborts safely. The outcome is returned whether the run completed or aborted; `Err` only
/// for what stopped it before anything moved (a bad configuration, an unreadable model).
pub fn run_sim(config: &RunConfig, out: &Path, stop: &AtomicBool, events: &mut dyn FnMut(Event)) -> Result<RunOutcome> {
    config.validate()?;
    let wall = Instant::now();
    let world = SimWorld::new(&world_options(config)?).context("building the simulated world")?;
    events(Event::Stage("calibrating the endoscope"));
    let endoscope = calibrate_endoscope(&world, config, out)?;
    let (psm, nominal) = ready_psm(&world)?;
    if config.procedure.arm_model == "calibrated" {
        events(Event::Stage("calibrating the PSM"));
    }
    let model = psm_model(nominal, config, out, stop);
    let mut sim = crate::sim_devices::SimDevices::new(world, psm);
    let (mut devices, truth) = sim.split();
    run(config, &mut devices, Some(truth), &endoscope, model, stop, events, wall)
}

/// The devices one run drives and the clock they share: the simulator's ([`run_sim`]) or a
/// robot's. The procedure reads and commands them only through the devices traits.
pub struct Devices<'a> {
    pub camera: &'a mut dyn StereoCamera,
    pub psm: &'a mut dyn Arm,
    pub energy: &'a mut dyn EnergySwitch,
    pub clock: &'a dyn Clock,
}

/// GROUND TRUTH: what only a simulator knows, read for the report and never by the loop; a
/// robot has none (the report's ground-truth figures are then empty).
pub trait GroundTruth {
    /// The true tip in the simulator's left rectified camera frame, metres.
    fn tip_sim(&mut self) -> Option<Vector3<f64>>;
    /// The simulator's left rectified camera in the tissue's frame now (the tissue may move).
    fn g_tissue_sim(&mut self) -> Pose;
    /// The true boundary line of the last captured frame, the simulator's camera frame.
    fn boundary_sim(&self) -> Vec<[f64; 3]>;
    /// Lets `dt_s` of simulated time pass with nothing commanded.
    fn let_time_pass(&mut self, dt_s: f64);
    /// The switch's true output is off.
    fn energy_off(&mut self) -> bool;
    /// The energy marks on the tissue and the total time energy was on, seconds.
    fn energy_marks(&mut self) -> (Vec<TrueMark>, f64);
}

/// GROUND TRUTH: one energy mark on the tissue.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrueMark {
    /// The true tip where the mark was made, the tissue's frame, metres.
    pub center_tissue: [f64; 3],
    /// Time energy dwelt there, seconds.
    pub dwell_s: f64,
    /// The tip's distance to the surface there (negative: pressed in), metres.
    pub height_m: f64,
}

/// Runs the procedure on `devices`: the PSM enabled and homed, the endoscope's calibration
/// and the PSM's model (or why there is none) already made. `truth` is the simulator's
/// ground truth, for the report only.
#[allow(clippy::too_many_arguments)]
pub fn run(
    config: &RunConfig,
    devices: &mut Devices<'_>,
    mut truth_source: Option<&mut dyn GroundTruth>,
    endoscope: &Endoscope,
    model: Result<(PoeModel, Option<crate::arm_calibration::ArmCalibrationSummary>)>,
    stop: &AtomicBool,
    events: &mut dyn FnMut(Event),
    wall: Instant,
) -> Result<RunOutcome> {
    let clock = devices.clock;
    let mut truth = Truth {
        available: truth_source.is_some(),
        g_tissue_sim: truth_source
            .as_deref_mut()
            .map_or(Pose::identity(), |t| t.g_tissue_sim()),
        ..Truth::default()
    };
    let g_sim_c = endoscope.g_sim_c;
    let predictor = crate::vision::load_predictor(None)?;
    let tissue_classes = tissue_classes(config)?;

    let mut outcome = RunOutcome {
        completed: false,
        abort_reason: None,
        endoscope: endoscope.summary.clone(),
        arm_calibration: None,
        registration: None,
        registration_poses: [0, 0],
        start_roll_rad: 0.0,
        path: None,
        cycles: Vec::new(),
        first_prediction: None,
        times: StageMs::default(),
        duration_sim_s: 0.0,
        wall_s: 0.0,
        supervisor_trips: 0,
        recoveries: 0,
        hidden_tip_turns: 0,
        tip_reanchors: 0,
        truth: Truth::default(),
        g_sim_c,
        fault: config.fault.map(|plan| (plan, None)),
    };
    let model = match model {
        Ok((model, summary)) => {
            outcome.arm_calibration = summary;
            model
        }
        Err(e) => {
            outcome.abort_reason = Some(format!("PSM calibration failed: {e:#}"));
            return Ok(finish(outcome, devices, truth_source, truth, StageMs::default(), wall));
        }
    };
    let mut session = Session::new(config, endoscope, &predictor, tissue_classes, model.clone());

    events(Event::Stage("registering camera to arm"));
    let (mut registration, mut pairs) = match session.register(devices, stop) {
        Ok(r) => r,
        Err(e) => {
            outcome.abort_reason = Some(format!("registration failed: {e:#}"));
            return Ok(finish(outcome, devices, truth_source, truth, session.times, wall));
        }
    };
    if config.procedure.registration_path_poses > 0 && registration.rms_m <= config.procedure.max_registration_rms_m {
        // Where the path will go, from a first plan, to see the tip there too.
        events(Event::Stage("registering along the boundary"));
        let frame = session.acquire(devices.camera, clock, None)?;
        let prediction = session.perceive(&frame.left);
        let q = devices.psm.measured_js()?.position;
        let localiser = TipLocaliser::new(endoscope.camera, model.clone(), registration.g_rc, config.tip.clone())?;
        let (_, tip_c) = session.settle_tip(localiser, &frame, &prediction, &q)?;
        let refit = session
            .plan(&frame, &prediction, &tip_c)
            .and_then(|rough| session.register_along_path(devices, stop, &rough, &registration.g_rc, &mut pairs));
        match refit {
            Ok(r) => registration = r,
            Err(e) => {
                outcome.first_prediction = Some(prediction);
                outcome.abort_reason = Some(format!("registration along the boundary failed: {e:#}"));
                return Ok(finish(outcome, devices, truth_source, truth, session.times, wall));
            }
        }
    }
    outcome.registration = Some(registration.clone());
    outcome.registration_poses = [pairs.c.len() - pairs.along_path, pairs.along_path];
    outcome.start_roll_rad = session.start_roll_rad;
    session.g_rc = Some(registration.g_rc);
    if registration.rms_m > config.procedure.max_registration_rms_m {
        outcome.abort_reason = Some(format!(
            "registration residual {:.2} mm rms is above the limit {:.2} mm",
            registration.rms_m * 1e3,
            config.procedure.max_registration_rms_m * 1e3
        ));
        return Ok(finish(outcome, devices, truth_source, truth, session.times, wall));
    }

    events(Event::Stage("planning the boundary"));
    let max_tip_offset_m = config.procedure.max_tip_offset_m.max(4.0 * registration.rms_m);
    let frame = session.acquire(devices.camera, clock, None)?;
    // GROUND TRUTH for the report: the boundary at rest, and where the tissue was.
    let plan_shift_c = truth_source.as_deref_mut().map_or(Vector3::zeros(), |t| {
        true_tissue_shift_c(t, &g_sim_c, &truth.g_tissue_sim)
    });
    truth.plan_shift_c = plan_shift_c.into();
    if let Some(t) = truth_source.as_deref_mut() {
        let shift_sim = g_sim_c.rotation * plan_shift_c;
        truth.boundary_sim = t
            .boundary_sim()
            .iter()
            .map(|p| (Vector3::from(*p) - shift_sim).into())
            .collect();
    }
    truth.first_left = Some(frame.left.clone());
    let q = devices.psm.measured_js()?.position;
    let prediction = session.perceive(&frame.left);
    let localiser = TipLocaliser::new(endoscope.camera, model.clone(), registration.g_rc, config.tip.clone())?;
    let (mut localiser, tip_c) = session.settle_tip(localiser, &frame, &prediction, &q)?;
    let path = match session.plan(&frame, &prediction, &tip_c) {
        Ok(mut p) if config.procedure.track_boundary => {
            // Part of planning, not of the cycles' stage times.
            let times = session.times;
            p.shift_reference_c = session
                .window_boundary(&frame, &prediction, &p, &Vector3::zeros())
                .map(|points| points.iter().map(|g| g.xyz_c).collect())
                .unwrap_or_default();
            session.times = times;
            p
        }
        Ok(p) => p,
        Err(e) => {
            outcome.first_prediction = Some(prediction);
            outcome.abort_reason = Some(format!("planning failed: {e:#}"));
            return Ok(finish(outcome, devices, truth_source, truth, session.times, wall));
        }
    };
    outcome.first_prediction = Some(prediction);
    outcome.path = Some(path.clone());

    events(Event::Stage("servoing along the boundary"));
    let waypoints: Vec<Vector3<f64>> = path.waypoints_c.iter().map(|p| Vector3::from(*p)).collect();
    // Re-planned from every frame: how far the boundary has moved since the plan, and when a
    // frame last placed it.
    let mut path_offset_c = Vector3::zeros();
    let mut shift_filter = planning::ShiftFilter::new(&config.track)?;
    shift_filter.update(frame.stamp_s, &[]);
    let patches = if config.procedure.track_boundary && config.track.texture_half_px > 0 {
        let points: Vec<([f64; 2], [f64; 3])> = path
            .tracked_px
            .iter()
            .copied()
            .zip(path.tracked_c.iter().copied())
            .collect();
        planning::track::texture_patches(&frame.left_grey, &points, config.track.texture_half_px)
    } else {
        Vec::new()
    };
    let mut boundary_seen_s = frame.stamp_s;
    let mut pbvs = Pbvs::new(waypoints.clone(), config.pbvs.clone())?;
    let servo = TipServo::new(model.clone(), registration.g_rc, IkOptions::default())?;
    let mut injector = crate::faults::Injector::new(config.fault, config.seed);
    let mut supervisor = Supervisor::new(
        crate::faults::FaultyArm {
            inner: &mut *devices.psm,
            switch: injector.switch_for(crate::faults::FaultKind::ArmLinkLoss),
            slip: injector.switch_for(crate::faults::FaultKind::EncoderSlip),
        },
        crate::faults::FaultyEnergy {
            inner: &mut *devices.energy,
            switch: injector.switch_for(crate::faults::FaultKind::EnergySwitchError),
        },
        clock,
        model.clone(),
        &registration.g_rc,
        config.supervisor.clone(),
    )?;
    let start_s = clock.now_s();
    let mut cycle_start_s = start_s;
    // Energy only on segments between two boundary points: goal indices in this range.
    let energised_goals = path.boundary.0 + 1..=path.boundary.1;
    let mut completed = false;
    let mut abort_reason = None;
    // Since when the arm has held waiting for the tip to be seen again.
    let mut holding_since: Option<f64> = None;
    // When the camera last confirmed the tip (an accepted keypoint): energy needs a recent one.
    let mut tip_seen_s: Option<f64> = None;
    // Since when the path is done, waiting for the camera to confirm the tip there.
    let mut done_since: Option<f64> = None;
    // When the model last found the hook at all: a camera that lost it ends the run.
    let mut hook_seen_s = clock.now_s();
    // Since when (and from which goal on) the tip filter has rejected every tip keypoint the
    // camera gave.
    let mut rejected_since: Option<(f64, usize)> = None;
    // The orientations tried since the tip was hidden with the hook in sight.
    let mut hidden_turns: Option<HiddenTipTurns> = None;
    loop {
        if stop.load(Ordering::SeqCst) {
            abort_reason = Some("interrupted (Ctrl-C): energy off, arm holding".to_string());
            break;
        }
        if clock.now_s() - start_s > config.procedure.max_duration_s {
            abort_reason = Some(format!(
                "the path was not done within {:.0} s",
                config.procedure.max_duration_s
            ));
            break;
        }
        // Cycles on a fixed beat: what is left of the period (a cycle that overran, none).
        clock.sleep_s(config.procedure.period_s - (clock.now_s() - cycle_start_s));
        cycle_start_s = clock.now_s();
        injector.begin_cycle(outcome.cycles.len(), outcome.cycles.last().is_some_and(|c| c.energy_on));
        let times_before = session.times;
        let frame = match session.acquire(devices.camera, clock, Some(&mut injector)) {
            Ok(f) => f,
            Err(e) => {
                abort_reason = Some(format!("camera: {e:#}"));
                break;
            }
        };
        let mut prediction = session.perceive(&frame.left);
        injector.perception(&mut prediction);
        if hook(&prediction).is_some() {
            hook_seen_s = frame.stamp_s;
        } else if frame.stamp_s - hook_seen_s > config.procedure.max_hook_unseen_s {
            abort_reason = Some(format!(
                "the camera has not found the hook for {:.2} s (limit {:.2} s)",
                frame.stamp_s - hook_seen_s,
                config.procedure.max_hook_unseen_s
            ));
            break;
        }
        let mut boundary_shift_c = None;
        if config.procedure.track_boundary {
            let guess = Vector3::from(shift_filter.predict(frame.stamp_s));
            let shift = session.track(&frame, &prediction, &path, &guess);
            boundary_shift_c = shift.as_ref().map(|s| s.offset_c);
            if shift.is_some() {
                boundary_seen_s = frame.stamp_s;
            }
            // The texture only with the boundary: alone it could follow the hook's shadow.
            // Searched about where the filter expects the tissue (at the depth this frame's
            // boundary says): around the frame's own shift, a boundary that slid along itself
            // would lead the patches to a look-alike place.
            let texture = shift.as_ref().and_then(|s| {
                let expected = Vector3::new(guess.x, guess.y, s.offset_c[2]);
                session.track_texture(&frame, &prediction, &patches, &expected)
            });
            let seen: Vec<planning::BoundaryShift> = shift.into_iter().chain(texture).collect();
            path_offset_c = Vector3::from(shift_filter.update(frame.stamp_s, &seen));
            // Where the boundary will be when this cycle's command has been carried out. The
            // start stays where the tip was; the rest moves with the tissue.
            let ahead = Vector3::from(shift_filter.predict(frame.stamp_s + config.procedure.period_s));
            let moved = waypoints
                .iter()
                .enumerate()
                .map(|(i, p)| if i == 0 { *p } else { p + ahead })
                .collect();
            pbvs.set_path(moved, pbvs.goal_index())?;
            if seen.is_empty() && frame.stamp_s - boundary_seen_s > config.procedure.max_boundary_unseen_s {
                abort_reason = Some(format!(
                    "no frame has placed the boundary for {:.2} s (limit {:.2} s)",
                    frame.stamp_s - boundary_seen_s,
                    config.procedure.max_boundary_unseen_s
                ));
                break;
            }
        }
        let plan_fresh = !config.procedure.track_boundary
            || frame.stamp_s - boundary_seen_s <= config.procedure.energy_plan_max_age_s;
        let control_start = Instant::now();
        let q = match supervisor.measured_js() {
            Ok(js) => js.position,
            Err(e) => {
                abort_reason = Some(format!("arm state: {e}"));
                break;
            }
        };
        let predicted = localiser.predict(&q)?;
        let obs = session.observe(&frame, &prediction, &predicted, &q);
        let estimate = match localiser.update(frame.stamp_s, &q, &obs) {
            Ok(e) => e,
            Err(e) => {
                abort_reason = Some(format!("tip localisation: {e}"));
                break;
            }
        };
        outcome.tip_reanchors = localiser.reanchors();
        if estimate.used_vision {
            tip_seen_s = Some(frame.stamp_s);
            rejected_since = None;
            hidden_turns = None;
        } else if matches!(estimate.vision, control::VisionUse::Rejected { .. }) {
            let (since, _) = *rejected_since.get_or_insert((frame.stamp_s, pbvs.goal_index()));
            if frame.stamp_s - since > config.procedure.max_tip_rejected_s {
                abort_reason = Some(format!(
                    "the tip filter has rejected the camera's tip for {:.2} s (limit {:.2} s, \
                     procedure.max_tip_rejected_s): camera and arm disagree",
                    frame.stamp_s - since,
                    config.procedure.max_tip_rejected_s
                ));
                break;
            }
        }
        let tip_offset_c = localiser.offset_c();
        if tip_offset_c.norm() > max_tip_offset_m {
            abort_reason = Some(format!(
                "the fused tip is {:.2} mm from where the arm's kinematics put it (limit {:.2} mm, \
                 procedure.max_tip_offset_m or 4 times the registration's rms): camera and arm disagree",
                tip_offset_c.norm() * 1e3,
                max_tip_offset_m * 1e3
            ));
            break;
        }
        let tip_seen_recently =
            tip_seen_s.is_some_and(|t| frame.stamp_s - t <= config.procedure.energy_vision_max_age_s);
        let step = pbvs.step(&estimate.tip_c)?;
        events(Event::Cycle {
            goal_index: step.goal_index,
            path_points: waypoints.len(),
        });
        if step.done {
            // Done when the camera sees the hook at the end, unless its tip keypoints have
            // been rejected since before the boundary's last goal (a path "done" on
            // kinematics alone, the camera blind or disagreeing while energy was due, is not
            // done); the arm holds there for at most `recovery_timeout_s` waiting for it.
            let disagreed_on_boundary = rejected_since.is_some_and(|(_, goal)| goal <= path.boundary.1);
            if tip_seen_recently || (hook(&prediction).is_some() && !disagreed_on_boundary) {
                completed = true;
                break;
            }
            let since = *done_since.get_or_insert(frame.stamp_s);
            if frame.stamp_s - since > config.procedure.recovery_timeout_s {
                abort_reason = Some(format!(
                    "the camera did not see the hook at the end of the path within {:.1} s",
                    config.procedure.recovery_timeout_s
                ));
                break;
            }
            let _ = supervisor.set(None);
            let _ = supervisor.hold();
            continue;
        }
        let on_boundary = energised_goals.contains(&step.goal_index);
        let (true_tip_c, true_shift_c) = match truth_source.as_deref_mut() {
            Some(t) => (
                t.tip_sim().map(|tip| g_sim_c.inverse().transform_point(&tip).into()),
                Some((true_tissue_shift_c(t, &g_sim_c, &truth.g_tissue_sim) - plan_shift_c).into()),
            ),
            None => (None, None),
        };
        let cycle_record = CycleRecord {
            t_s: clock.now_s() - start_s,
            tip_c: estimate.tip_c.into(),
            vision_tip_c: estimate.vision_c.map(Into::into),
            true_tip_c,
            goal_index: step.goal_index,
            energy_on: false,
            on_boundary,
            holding: true,
            vision: format!("{:?}", estimate.vision),
            tip_confidence: estimate.confidence,
            tip_offset_c: tip_offset_c.into(),
            pipeline_ms: session.times.pipeline() - times_before.pipeline(),
            fault: injector.struck_at_cycle.is_some(),
            path_offset_c: path_offset_c.into(),
            boundary_shift_c,
            true_tissue_shift_c: true_shift_c,
        };
        let rules = EnergyRules {
            off_segment_m: match (on_boundary, pbvs.active_segment_c()) {
                (true, Some([a, b])) => control::distance_to_segment(&estimate.tip_c, &a, &b),
                _ => f64::INFINITY,
            },
            tolerance_m: config.supervisor.path_tolerance_m,
            tip_seen_recently,
            plan_fresh,
            tip_offset_m: tip_offset_c.norm(),
            max_tip_offset_m: config.procedure.energy_max_tip_offset_m,
        };
        if rules.must_stop() && supervisor.energy_on().is_some() {
            if let Err(e) = supervisor.set(None) {
                abort_reason = Some(format!("energy switch: {e}"));
                break;
            }
        }
        let inputs = CycleInputs {
            camera_stamp_s: frame.stamp_s,
            perception_stamp_s: frame.stamp_s,
            perception_confidence: tissue_confidence(&prediction, &tissue_classes),
            tip_c: estimate.tip_c,
            tip_confidence: estimate.confidence,
            segment_c: if on_boundary { pbvs.active_segment_c() } else { None },
        };
        let verdict = supervisor.check(&inputs);
        if let Verdict::Abort(v) = &verdict {
            let tip_lost = matches!(
                v,
                control::Violation::LowConfidence {
                    estimate: control::supervisor::Estimate::Tip,
                    ..
                }
            );
            if tip_lost && holding_since.is_none() && outcome.recoveries < config.procedure.max_recoveries {
                // Energy is off and the arm holds (the trip did both): wait for the tip.
                holding_since = Some(clock.now_s());
                outcome.recoveries += 1;
            }
            match holding_since {
                Some(since) if tip_lost && clock.now_s() - since <= config.procedure.recovery_timeout_s => {
                    // A little above the supervisor's floor, so that one good frame does not
                    // resume motion that the next frame stops again.
                    let recovered = estimate.confidence >= config.supervisor.min_tip_confidence + 0.05;
                    let turn_after_s = config.procedure.turn_hidden_tip_after_s;
                    if recovered {
                        supervisor.acknowledge();
                        holding_since = None;
                    } else if turn_after_s > 0.0
                        && clock.now_s() - since >= turn_after_s
                        && matches!(estimate.vision, control::VisionUse::Missing)
                        && hook(&prediction).is_some()
                    {
                        // The model finds the hook but no trace of its tip: seen from the
                        // camera the hook has turned behind its own wrist (validation chicken
                        // 102, liver and chicken 107, on the approach to the first goal). Drawn
                        // back along the shaft and turned about it, as at the start, energy
                        // off; the path goes on from there once the camera sees the tip.
                        let turns = hidden_turns.get_or_insert_with(|| HiddenTipTurns::from(&q));
                        if let Some(goal) = turns.next_goal(&q, &model.limits) {
                            supervisor.acknowledge();
                            let turned = supervisor
                                .move_jp(&goal)
                                .and_then(|()| wait_while_busy(&mut supervisor, clock, 0.01, 10.0));
                            if let Err(e) = turned {
                                abort_reason = Some(format!("turning the hook to see its tip: {e}"));
                                break;
                            }
                            outcome.hidden_tip_turns += 1;
                            // The wait starts again at the new orientation.
                            holding_since = Some(clock.now_s());
                        }
                    }
                    outcome.cycles.push(cycle_record);
                    continue;
                }
                _ => {
                    abort_reason = Some(format!("supervisor: {v}"));
                    break;
                }
            }
        }
        holding_since = None;
        let goal = match servo.joint_goal(&q, &estimate.tip_c, &step.tip_goal_c) {
            Ok(g) => g,
            Err(e) => {
                supervisor.abort(format!("no joint goal: {e}"));
                abort_reason = Some(format!("no joint goal: {e}"));
                break;
            }
        };
        if let Err(e) = supervisor.servo_jp(&goal.q) {
            abort_reason = Some(format!("servo command refused: {e}"));
            break;
        }
        let want_energy = config.procedure.energy && on_boundary && rules.may_start() && verdict.may_energise();
        if let Err(e) = supervisor.set(want_energy.then_some(EnergyMode::Monopolar)) {
            abort_reason = Some(format!("energy switch: {e}"));
            break;
        }
        session.times.control += control_start.elapsed().as_secs_f64() * 1e3;
        let record = CycleRecord {
            energy_on: supervisor.energy_on().is_some(),
            holding: false,
            pipeline_ms: session.times.pipeline() - times_before.pipeline(),
            ..cycle_record
        };
        outcome.cycles.push(record);
    }
    if let Some(reason) = &abort_reason {
        supervisor.abort(reason.clone());
    }
    // Energy off and the arm holding, whatever happened.
    let _ = supervisor.set(None);
    let _ = supervisor.hold();
    outcome.supervisor_trips = supervisor.trips();
    if let Some(e) = supervisor.energy_off_error() {
        abort_reason.get_or_insert_with(|| format!("energy switch did not confirm off: {e}"));
    }
    drop(supervisor);
    if let Some((_, struck)) = outcome.fault.as_mut() {
        *struck = injector.struck_at_cycle;
    }
    outcome.completed = completed && abort_reason.is_none();
    outcome.abort_reason = abort_reason;
    outcome.duration_sim_s = clock.now_s() - start_s;
    Ok(finish(outcome, devices, truth_source, truth, session.times, wall))
}

/// One frame's plan, as the procedure makes it, from a raw stereo frame and no devices (what a
/// replay of a recording does with each frame): rectified with `endoscope`, matched, perceived
/// by `predictor` and the boundary extracted; the path starts at the boundary's end nearer
/// `tip_c` (our camera frame C; any point when the tip is unknown). Returns the plan, the
/// model's prediction (tissue masks, instruments) and the rectified left image.
pub fn plan_frame(
    config: &RunConfig,
    endoscope: &Endoscope,
    predictor: &Predictor,
    raw: &StereoFrame,
    tip_c: &Vector3<f64>,
) -> Result<(PlannedPath, Prediction, RgbImage)> {
    // The arm model is not used by planning.
    let model = kinematics::psm_nominal(kinematics::PsmTool::Hook).to_poe();
    let mut session = Session::new(config, endoscope, predictor, tissue_classes(config)?, model);
    let frame = session.rectify(raw)?;
    let prediction = session.perceive(&frame.left);
    let path = session.plan(&frame, &prediction, tip_c)?;
    Ok((path, prediction, frame.left))
}

/// How far around where the filter expects it a texture patch is searched, pixels: the
/// filter's prediction error on breathing tissue (a few tenths of a millimetre, 1-3 px at
/// the working distance) with room to spare, and well short of the look-alike places a
/// tissue's texture has along the boundary (10 px and more away).
const TEXTURE_SEARCH_PX: usize = 6;

/// The longest run of consecutive `true`s (the first of equally long ones).
fn longest_run(keep: impl Iterator<Item = bool>) -> std::ops::Range<usize> {
    let (mut best, mut start) = (0..0, 0);
    for (i, k) in keep.enumerate() {
        if !k {
            start = i + 1;
        } else if i + 1 - start > best.len() {
            best = start..i + 1;
        }
    }
    best
}

/// A goal (and the waypoint above it) must lie this far inside the supervisor's workspace
/// box, metres: a 0.5 mm step past the goal, and the tip estimate's noise, stay inside.
const GOAL_ROOM_M: f64 = 0.001;

/// Two tip keypoints on one spot are placed at the tip or the bend by the drawing
/// ([`Session::observe`]) only where it puts tip and bend at least this far apart in the
/// image, pixels (a hook pointing at the camera shows them on top of each other).
const MIN_BEND_APART_PX: f64 = 8.0;

/// The model's classes of the scene's two tissues.
fn tissue_classes(config: &RunConfig) -> Result<[Class; 2]> {
    Ok(config
        .scene_kind()?
        .categories()
        .map(|name| Class::from_name(name).expect("the model knows the scene's tissues")))
}

/// The world's PSM enabled and homed, with the model the loop uses for it: the dVRK's nominal
/// kinematics with the hook's working point, deliberately not the arm's true model (the
/// registration and the tip filter absorb the difference).
pub(crate) fn ready_psm(world: &SimWorld) -> Result<(sim::world::SharedArm, PoeModel)> {
    let mut psm = world.psm.clone().context("the simulated world has no PSM")?;
    let model = psm.with(|a| a.config().nominal_model());
    psm.enable().context("enabling the PSM")?;
    psm.home().context("homing the PSM")?;
    wait_while_busy(&mut psm, &world.clock, 0.01, 20.0).context("homing the PSM")?;
    Ok((psm, model))
}

/// The PSM model the loop uses (`procedure.arm_model`): the nominal one, or the PSM calibrated
/// from the simulated marker tracker's sweeps (cached in `out`). The sweeps are recorded on a
/// twin of the world (the same arm, built from the same options), as a lab calibrates before
/// the procedure: the procedure's world is the same whether the fit was cached or not, so a
/// seed reproduces a run either way.
fn psm_model(
    nominal: PoeModel,
    config: &RunConfig,
    out: &Path,
    stop: &AtomicBool,
) -> Result<(PoeModel, Option<crate::arm_calibration::ArmCalibrationSummary>)> {
    if config.procedure.arm_model == "nominal" {
        return Ok((nominal, None));
    }
    let mount = sim::markers::MarkerMount::default();
    let settings = &config.arm_calibration;
    let arm_id = format!("simulated PSM of the {} scene, seed {}", config.scene, config.seed);
    let calibration = crate::arm_calibration::load_or_calibrate(out, &arm_id, settings, config.seed, || {
        let twin = SimWorld::new(&world_options(config)?).context("building the calibration's world")?;
        let (mut psm, _) = ready_psm(&twin)?;
        let mut tracker = sim::markers::SimMarkerTracker::new(psm.clone(), mount.clone(), config.seed ^ 0x6d61_726b);
        let t0 = twin.clock.now_s();
        let rig = crate::arm_calibration::Rig {
            arm: &mut psm,
            tracker: &mut tracker,
            clock: &twin.clock,
            stop,
        };
        let data = crate::arm_calibration::record_sweeps(
            rig,
            kinematics::ArmKind::Psm,
            Some(kinematics::PsmTool::Hook),
            settings,
            config.seed,
        )?;
        crate::arm_calibration::fit_working_point(&data, &mount.g_dt_nominal, twin.clock.now_s() - t0)
    })?;
    Ok((calibration.model, Some(calibration.summary)))
}

/// GROUND TRUTH: how far the tissue has moved from rest (`g_tissue_sim_rest`: the
/// simulator's camera in the tissue frame at rest), in our camera frame C. The motion is a
/// translation, the same for every point of the tissue.
fn true_tissue_shift_c(truth: &mut dyn GroundTruth, g_sim_c: &Pose, g_tissue_sim_rest: &Pose) -> Vector3<f64> {
    let origin_sim = |g_tissue_sim: &Pose| g_tissue_sim.inverse().translation;
    let shift_sim = origin_sim(&truth.g_tissue_sim()) - origin_sim(g_tissue_sim_rest);
    g_sim_c.rotation.transpose() * shift_sim
}

/// The mean score of the two tissues the boundary runs between (0 when one is missing).
fn tissue_confidence(prediction: &Prediction, classes: &[Class; 2]) -> f64 {
    let score = |class: Class| {
        prediction
            .masks
            .tissues
            .iter()
            .filter(|t| t.class == class)
            .map(|t| t.score)
            .fold(0.0, f64::max)
    };
    0.5 * (score(classes[0]) + score(classes[1]))
}

/// The instrument the loop takes for the hook: the most confident one (the simulated scene
/// holds one instrument).
fn hook(prediction: &Prediction) -> Option<&perception::model::Instrument> {
    prediction.instruments.iter().max_by(|a, b| a.score.total_cmp(&b.score))
}

/// The loop's own energy rules, tighter than the supervisor's (which trips, and ends the run,
/// on energy left on where its rules fail).
#[derive(Clone, Copy, Debug)]
struct EnergyRules {
    /// The fused tip from the active boundary segment (infinite off the boundary), metres.
    off_segment_m: f64,
    /// The supervisor's path tolerance, metres.
    tolerance_m: f64,
    /// The camera confirmed the tip lately (`procedure.energy_vision_max_age_s`): the arm may
    /// go on with the calibrated kinematics, energy may not.
    tip_seen_recently: bool,
    /// A recent frame placed the boundary (`procedure.energy_plan_max_age_s`).
    plan_fresh: bool,
    /// Camera and kinematics apart (the tip filter's offset), and how far they may be for
    /// energy (`procedure.energy_max_tip_offset_m`): further, one of them is off by half a
    /// millimetre or more, and the fused tip may be the wrong one.
    tip_offset_m: f64,
    max_tip_offset_m: f64,
}

impl EnergyRules {
    /// Energy that is on goes off before the supervisor's check: the tip drifting towards
    /// the tolerance (three quarters of it), or any other rule failing.
    fn must_stop(&self) -> bool {
        self.off_segment_m > 0.75 * self.tolerance_m || !self.others_hold()
    }

    /// Energy may go on: the tip within half the tolerance, and every other rule holding.
    fn may_start(&self) -> bool {
        self.off_segment_m <= 0.5 * self.tolerance_m && self.others_hold()
    }

    fn others_hold(&self) -> bool {
        self.tip_seen_recently && self.plan_fresh && self.tip_offset_m <= self.max_tip_offset_m
    }
}

/// A hook the camera cannot see at the start is turned about its shaft in steps of this much,
/// up to `HOOK_ROLLS` steps either way (three quarters of a turn in all), radians.
const HOOK_ROLL_STEP_RAD: f64 = 0.6;
const HOOK_ROLLS: usize = 4;
/// It is first drawn back along its shaft (the insertion joint) this far, metres.
const HOOK_ROLL_RETRACT_M: f64 = 0.004;

/// The `k`th orientation tried about the shaft: 0, +1, -1, +2, -2, ... steps of
/// [`HOOK_ROLL_STEP_RAD`], radians.
fn hook_roll_rad(k: usize) -> f64 {
    k.div_ceil(2) as f64 * if k % 2 == 1 { 1.0 } else { -1.0 } * HOOK_ROLL_STEP_RAD
}

/// The orientations tried for a tip hidden mid-path: from the insertion and roll where it was
/// lost, drawn back [`HOOK_ROLL_RETRACT_M`] and turned by [`hook_roll_rad`] `1, 2, ...` (the
/// start's order without the first, where it was hidden), up to `2 * HOOK_ROLLS`.
#[derive(Clone, Copy, Debug, PartialEq)]
struct HiddenTipTurns {
    insertion_m: f64,
    roll_rad: f64,
    tried: usize,
}

impl HiddenTipTurns {
    fn from(q: &[f64]) -> Self {
        Self {
            insertion_m: q[2],
            roll_rad: q[3],
            tried: 0,
        }
    }

    /// The next joint goal within `limits` (the other joints as in `q`); `None` when every
    /// orientation has been tried.
    fn next_goal(&mut self, q: &[f64], limits: &kinematics::JointLimits) -> Option<Vec<f64>> {
        while self.tried < 2 * HOOK_ROLLS {
            self.tried += 1;
            let mut goal = q.to_vec();
            goal[2] = self.insertion_m - HOOK_ROLL_RETRACT_M;
            goal[3] = self.roll_rad + hook_roll_rad(self.tried);
            if limits.contains(&goal, 0.0) {
                return Some(goal);
            }
        }
        None
    }
}

/// The tip seen by the camera (C) and the arm model's tip (PSM base) at one pose.
type TipPair = (Vector3<f64>, Vector3<f64>);

/// Which point of the hook a keypoint marks.
#[derive(Clone, Copy, Debug)]
enum HookPoint {
    Tip,
    Bend,
}

/// The tip seen by the camera (C) and the arm model's tip (PSM base) at the same poses: what
/// the registration is fitted to.
#[derive(Clone, Debug, Default)]
struct TipPairs {
    c: Vec<Vector3<f64>>,
    r: Vec<Vector3<f64>>,
    /// How many of them (the last ones) are above the planned path; the others are around
    /// the start.
    along_path: usize,
}

/// What one run shares between its stages.
struct Session<'a> {
    config: &'a RunConfig,
    endoscope: &'a Endoscope,
    predictor: &'a Predictor,
    tissue_classes: [Class; 2],
    model: PoeModel,
    tip_match: crate::tip_match::TipMatch,
    times: StageMs,
    /// The camera-to-arm registration, once fitted.
    g_rc: Option<Pose>,
    /// How far [`Session::hook_in_sight`] turned the hook about its shaft, radians.
    start_roll_rad: f64,
}

impl<'a> Session<'a> {
    fn new(
        config: &'a RunConfig,
        endoscope: &'a Endoscope,
        predictor: &'a Predictor,
        tissue_classes: [Class; 2],
        model: PoeModel,
    ) -> Self {
        Session {
            config,
            endoscope,
            predictor,
            tissue_classes,
            model,
            tip_match: crate::tip_match::TipMatch::default(),
            times: StageMs::default(),
            g_rc: None,
            start_roll_rad: 0.0,
        }
    }

    /// Captures a raw frame (through the injector's camera faults, when given) and rectifies
    /// it with our calibration.
    fn acquire(
        &mut self,
        camera: &mut dyn StereoCamera,
        clock: &dyn Clock,
        faults: Option<&mut crate::faults::Injector>,
    ) -> Result<Rectified> {
        let start = Instant::now();
        let raw = camera.capture();
        let raw = match faults {
            Some(injector) => injector.camera(raw, |dt| clock.sleep_s(dt)),
            None => raw,
        }
        .context("capturing a frame")?;
        self.times.render += start.elapsed().as_secs_f64() * 1e3;
        self.rectify(&raw)
    }

    /// A raw frame rectified with our calibration.
    fn rectify(&mut self, raw: &StereoFrame) -> Result<Rectified> {
        let start = Instant::now();
        let (left, right) = stereo::rectify::rectify_pair(&self.endoscope.rectification, &raw.left, &raw.right)?;
        let frame = Rectified {
            stamp_s: raw.stamp_s,
            left_grey: left.to_gray(),
            right_grey: right.to_gray(),
            left,
        };
        self.times.rectify += start.elapsed().as_secs_f64() * 1e3;
        Ok(frame)
    }

    fn perceive(&mut self, left: &RgbImage) -> Prediction {
        let start = Instant::now();
        let prediction = self.predictor.predict(left.view());
        self.times.perception += start.elapsed().as_secs_f64() * 1e3;
        prediction
    }

    /// The hook's keypoints in the prediction ([`hook`]).
    fn hook_keypoints(prediction: &Prediction) -> HookKeypoints {
        let Some(instrument) = hook(prediction) else {
            return HookKeypoints::default();
        };
        let k = |kp: perception::model::ImagePoint| {
            (kp.confidence > 0.0 && kp.x.is_finite() && kp.y.is_finite()).then_some(Keypoint {
                px: [kp.x, kp.y],
                confidence: kp.confidence.clamp(0.0, 1.0),
            })
        };
        let p = &instrument.points;
        HookKeypoints {
            tip_left: k(p.hook_tip()),
            tip_right: k(p.hook_bend()),
            tip_center: k(p.tip_centre),
            edge: k(p.edge),
            head: k(p.head),
        }
    }

    /// The working tip's keypoint, unless it sits (nearly) on the bend: the model sometimes
    /// puts both of the hook's tips on its bend, which no hook looks like unless it points at
    /// the camera; the working point is then not where the keypoint says (5-16 px off on
    /// the simulator's frames). Apart by less than `procedure.min_hook_apparent_length` of
    /// the hook's length as it would look across the view at depth `z_m`: no keypoint.
    fn plausible_tip(&self, keypoints: &HookKeypoints, z_m: f64) -> Option<Keypoint> {
        let tip = keypoints.tip_left?;
        let Some(bend) = keypoints.tip_right else {
            return Some(tip);
        };
        let hook_m = (Vector3::from(kinematics::HOOK_WORKING_POINT_M) - Vector3::from(kinematics::HOOK_BEND_M)).norm();
        let across_px = self.endoscope.camera.fx_px * hook_m / z_m.max(1e-3);
        let apart_px = (tip.px[0] - bend.px[0]).hypot(tip.px[1] - bend.px[1]);
        (apart_px >= self.config.procedure.min_hook_apparent_length * across_px).then_some(tip)
    }

    /// The tip's observation this cycle: its pixel and its own disparity, matched near the one
    /// `predicted_c` implies. The pixel is the model's working-tip keypoint, checked against
    /// the bend ([`Session::keypoint_reading`]), or where the hook's wire ends on its mask
    /// ([`Session::wire_end_tip`]), whichever lies nearer the estimate's pixel: each fails
    /// where the other holds (the keypoint stops on the stem of a hook seen side-on, 10-70 px
    /// short for a dozen frames; the wire's end is not seen where the hook's last piece is
    /// hidden, and is searched from the estimate, so that a wrong one could lead the estimate
    /// away a pixel a frame).
    fn observe(
        &mut self,
        frame: &Rectified,
        prediction: &Prediction,
        predicted_c: &Vector3<f64>,
        q: &[f64],
    ) -> TipObservation {
        let mut keypoints = Self::hook_keypoints(prediction);
        let reading = self.keypoint_reading(&keypoints, predicted_c, q);
        let wire = self.wire_end_tip(frame, prediction, predicted_c, q).map(|px| {
            let confidence = keypoints
                .tip_left
                .map_or_else(|| hook(prediction).map_or(0.0, |h| h.presence), |k| k.confidence);
            (Keypoint { px, confidence }, px, HookPoint::Tip)
        });
        let [pu, pv] = self.endoscope.camera.pixel((*predicted_c).into());
        let off = |k: &Keypoint| (k.px[0] - pu).hypot(k.px[1] - pv);
        let chosen = match (reading, wire) {
            (Some(r), Some(w)) => Some(if off(&w.0) < off(&r.0) { w } else { r }),
            (r, w) => r.or(w),
        };
        keypoints.tip_left = chosen.map(|(tip, _, _)| tip);
        let tip_disparity_px = chosen.and_then(|(_, centre_px, point)| {
            // Wide enough that a wrong depth in the estimate cannot lock its own correction
            // out (the filter gates the result against its uncertainty).
            self.match_on_surface(frame, prediction, centre_px, point, predicted_c, q)
        });
        TipObservation {
            keypoints,
            tip_disparity_px,
        }
    }

    /// The working tip as the model's keypoints give it: its keypoint where it is plausible
    /// ([`Session::plausible_tip`]); where the model put it on the bend but found the bend, the
    /// bend's keypoint moved by where the hook's drawing (the bend to the working point, 4.5
    /// mm) puts the tip relative to the bend at the arm's pose `q`. With the pixel whose
    /// surroundings give its disparity and which point of the hook that is.
    fn keypoint_reading(
        &self,
        keypoints: &HookKeypoints,
        predicted_c: &Vector3<f64>,
        q: &[f64],
    ) -> Option<(Keypoint, [f64; 2], HookPoint)> {
        let mut plausible = self.plausible_tip(keypoints, predicted_c.z);
        // Both tips on one spot: the model put them on the bend, or on the working tip (seen
        // on chicken 103 of the validation seeds, 4.5 mm wrong when taken for the bend): which
        // one, the hook's drawing at the estimate says (4.5 mm apart, 20-30 px across the view).
        if let (None, Some(tip), Some(bend), Some((tip_px, bend_px, _))) = (
            plausible,
            keypoints.tip_left,
            keypoints.tip_right,
            self.drawn_tip_and_bend(predicted_c, q),
        ) {
            let apart = |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).hypot(a[1] - b[1]);
            let mid = [0.5 * (tip.px[0] + bend.px[0]), 0.5 * (tip.px[1] + bend.px[1])];
            if apart(tip_px, bend_px) >= MIN_BEND_APART_PX && apart(mid, tip_px) < 0.5 * apart(mid, bend_px) {
                plausible = Some(tip);
            }
        }
        if let Some(tip) = plausible {
            return Some((tip, tip.px, HookPoint::Tip));
        }
        let bend = keypoints.tip_right.filter(|_| keypoints.tip_left.is_some())?;
        let (tip_px, bend_px, _) = self.drawn_tip_and_bend(predicted_c, q)?;
        let tip = Keypoint {
            px: [bend.px[0] + tip_px[0] - bend_px[0], bend.px[1] + tip_px[1] - bend_px[1]],
            confidence: bend.confidence,
        };
        // The pixels around the bend, each at its own offset from the working point's disparity.
        Some((tip, bend.px, HookPoint::Bend))
    }

    /// The working tip's pixel where the hook's wire ends on its mask ([`crate::wire_end`]) in
    /// `frame`, searched along the hook's drawing at the estimate `predicted_c` (arm at `q`);
    /// `None` when `procedure.tip_from_wire_end` is off, before the registration, or where the
    /// search finds no end.
    fn wire_end_tip(
        &self,
        frame: &Rectified,
        prediction: &Prediction,
        predicted_c: &Vector3<f64>,
        q: &[f64],
    ) -> Option<[f64; 2]> {
        if !self.config.procedure.tip_from_wire_end {
            return None;
        }
        let (tip_px, bend_px, _) = self.drawn_tip_and_bend(predicted_c, q)?;
        let radius_px = self.endoscope.camera.fx_px * kinematics::HOOK_TIP_RADIUS_M / predicted_c.z.max(1e-3);
        let mask = &hook(prediction)?.mask;
        crate::wire_end::wire_end(
            mask,
            &frame.left_grey,
            tip_px,
            bend_px,
            radius_px,
            &WireEndSearch::default(),
        )
    }

    /// Where the hook's drawing puts the working tip and the bend in the image when the tip is
    /// at `predicted_c` with the arm at `q`: the tip's and the bend's pixels and the bend in C
    /// (the tip plus the drawing's bend, rotated by the model's tool orientation). `None`
    /// before the registration.
    fn drawn_tip_and_bend(&self, predicted_c: &Vector3<f64>, q: &[f64]) -> Option<([f64; 2], [f64; 2], Vector3<f64>)> {
        let g_rc = self.g_rc?;
        let wp_to_bend = Vector3::from(kinematics::HOOK_BEND_M) - Vector3::from(kinematics::HOOK_WORKING_POINT_M);
        let r_c = g_rc.rotation.transpose() * self.model.fk(q).rotation;
        let bend_c = predicted_c + r_c * wp_to_bend;
        let cam = &self.endoscope.camera;
        Some((cam.pixel((*predicted_c).into()), cam.pixel(bend_c.into()), bend_c))
    }

    /// The working point's disparity from the hook's pixels around `px` (where `point` is),
    /// each at its surface's offset, searched `procedure.tip_match_range_px` either side of the
    /// estimate's. `None` before the registration or without a match.
    fn match_on_surface(
        &mut self,
        frame: &Rectified,
        prediction: &Prediction,
        px: [f64; 2],
        point: HookPoint,
        predicted_c: &Vector3<f64>,
        q: &[f64],
    ) -> Option<f64> {
        let surface = self.hook_surface(px, point, predicted_c, q)?;
        let cam = &self.endoscope.camera;
        let predicted_d = cam.disparity_px(predicted_c.z);
        let range = self.config.procedure.tip_match_range_px;
        self.match_tip(
            frame,
            prediction,
            px,
            [predicted_d - range, predicted_d + range],
            &|x, y| surface.offset_px(x, y),
        )
    }

    /// The hook's wire drawn at the model's orientation (arm at `q`, through the registration)
    /// with `point` on the ray through `px` at the depth the estimate `predicted_c` gives it.
    /// `None` before the registration.
    fn hook_surface(
        &self,
        px: [f64; 2],
        point: HookPoint,
        predicted_c: &Vector3<f64>,
        q: &[f64],
    ) -> Option<crate::tip_match::HookSurface> {
        let g_rc = self.g_rc?;
        let r_c = g_rc.rotation.transpose() * self.model.fk(q).rotation;
        let wp = Vector3::from(kinematics::HOOK_WORKING_POINT_M);
        let to_bend = r_c * (Vector3::from(kinematics::HOOK_BEND_M) - wp);
        let to_stem = r_c * -wp;
        let cam = &self.endoscope.camera;
        let ray = Vector3::from(cam.ray(px[0], px[1]));
        let tip_c = match point {
            HookPoint::Tip => ray * predicted_c.z,
            HookPoint::Bend => ray * (predicted_c + to_bend).z - to_bend,
        };
        Some(crate::tip_match::HookSurface::new(
            cam,
            tip_c,
            tip_c + to_bend,
            tip_c + to_stem,
        ))
    }

    /// The working point's disparity matched on the hook's own pixels around `px`, each at its
    /// surface's `offset_px` ([`crate::tip_match`]).
    fn match_tip(
        &mut self,
        frame: &Rectified,
        prediction: &Prediction,
        px: [f64; 2],
        range: [f64; 2],
        offset_px: &dyn Fn(f64, f64) -> f64,
    ) -> Option<f64> {
        let start = Instant::now();
        let instrument = hook(prediction)?;
        let d = crate::tip_match::match_tip(
            &frame.left_grey,
            &frame.right_grey,
            &instrument.mask,
            px,
            range,
            &self.tip_match,
            offset_px,
        );
        self.times.stereo += start.elapsed().as_secs_f64() * 1e3;
        d
    }

    /// SGM on a window around `px` (with the disparity range's margin to its left so every
    /// window pixel has its match in view); the map and the window's top-left corner.
    fn tip_window_disparity(&mut self, frame: &Rectified, px: [f64; 2]) -> Option<(Disparity, usize, usize)> {
        let start = Instant::now();
        let params = sgm_params_for(
            &self.endoscope.camera,
            self.config.procedure.depth_range_m,
            &self.config.stereo,
        );
        let half = self.config.procedure.tip_window_px as f64;
        let (w, h) = (frame.left_grey.width() as f64, frame.left_grey.height() as f64);
        if !(px[0] >= 0.0 && px[1] >= 0.0 && px[0] < w && px[1] < h) {
            return None;
        }
        let reach = (params.min_disp.max(0) as u32 + params.num_disp) as f64;
        let x0 = (px[0] - half - reach).max(0.0) as usize;
        let x1 = ((px[0] + half).min(w)) as usize;
        let y0 = (px[1] - half).max(0.0) as usize;
        let y1 = ((px[1] + half).min(h)) as usize;
        let left = frame.left_grey.crop(x0, y0, x1 - x0, y1 - y0);
        let right = frame.right_grey.crop(x0, y0, x1 - x0, y1 - y0);
        let result = SgmMatcher::new(params).and_then(|mut m| m.compute(&left, &right)).ok();
        self.times.stereo += start.elapsed().as_secs_f64() * 1e3;
        result.map(|d| (d, x0, y0))
    }

    /// The tip seen by the camera at N arm poses against the model's forward kinematics.
    /// The tip filter settled on one frame at the arm's pose `q` (before a path starts from
    /// where the tip is), and the tip it gives.
    fn settle_tip(
        &mut self,
        mut localiser: TipLocaliser,
        frame: &Rectified,
        prediction: &Prediction,
        q: &[f64],
    ) -> Result<(TipLocaliser, Vector3<f64>)> {
        let mut tip_c = localiser.predict(q)?;
        for _ in 0..10 {
            let obs = self.observe(frame, prediction, &tip_c, q);
            tip_c = localiser.update(frame.stamp_s, q, &obs)?.tip_c;
        }
        Ok((localiser, tip_c))
    }

    /// The camera-to-arm registration from the tip seen at `procedure.registration_poses`
    /// poses spread around the start (the arm back at the start afterwards), and the pairs it
    /// was fitted to.
    fn register(&mut self, devices: &mut Devices<'_>, stop: &AtomicBool) -> Result<(Registration, TipPairs)> {
        let (q0, first) = self.hook_in_sight(devices, stop)?;
        let p = &self.config.procedure;
        let g0 = self.model.fk(&q0);
        // Towards the tip along the shaft (from the remote centre of motion).
        let shaft_r = match self.model.rcm_point() {
            Some(rcm) => (g0.translation - rcm).normalize(),
            None => bail!("the arm model has no remote centre of motion"),
        };
        let mut rng = ChaCha8Rng::seed_from_u64(self.config.seed ^ 0x5E6_0C0A);
        let mut pairs = TipPairs {
            c: first.iter().map(|p| p.0).collect(),
            r: first.iter().map(|p| p.1).collect(),
            ..TipPairs::default()
        };
        let mut tries = 1;
        while pairs.c.len() < p.registration_poses {
            if stop.load(Ordering::SeqCst) {
                bail!("interrupted (Ctrl-C)");
            }
            tries += 1;
            if tries > 6 * p.registration_poses {
                bail!(
                    "the tip was seen at only {} of {} poses tried (need {})",
                    pairs.c.len(),
                    tries - 1,
                    p.registration_poses
                );
            }
            // The first pose is the start; the others spread around it with the tool's
            // orientation held, as the path will use it: across the shaft, and back along it
            // only (never further in: the tissue is somewhere below the tip, and a tip inside
            // it is not seen where it is).
            let s = p.registration_spread_m;
            let (a, b) = geometry::tangent_basis(&shaft_r);
            let d = a * rng.random_range(-s[0]..s[0]) + b * rng.random_range(-s[1]..s[1])
                - shaft_r * rng.random_range(0.0..s[2]);
            let Some(q) = self.reachable(&Pose::new(g0.rotation, g0.translation + d), &q0) else {
                continue;
            };
            if let (Some((c, r)), _) = self.tip_at(devices, &q)? {
                pairs.c.push(c);
                pairs.r.push(r);
            }
        }
        self.move_to(devices, &q0)?;
        let fit = self.fit(&pairs)?;
        Ok((fit, pairs))
    }

    /// The start pose, with the camera seeing the hook's working tip there, and the tip pair
    /// seen (when the camera saw it in at least half the frames). A hook the camera does not
    /// see at all, turned away from it (its tip behind the shaft), is turned about
    /// the shaft (the outer roll, in steps of `HOOK_ROLL_STEP_RAD` either way), first drawn
    /// back `HOOK_ROLL_RETRACT_M` along the shaft so that the turning hook clears the tissue:
    /// the path holds the start's orientation, and the camera must see the tip all along it.
    fn hook_in_sight(&mut self, devices: &mut Devices<'_>, stop: &AtomicBool) -> Result<(Vec<f64>, Option<TipPair>)> {
        let start = devices.psm.measured_js()?.position;
        let mut tried = 0;
        for k in 0..=2 * HOOK_ROLLS {
            if stop.load(Ordering::SeqCst) {
                bail!("interrupted (Ctrl-C)");
            }
            let mut q = start.clone();
            let roll_rad = hook_roll_rad(k);
            if k > 0 {
                q[2] -= HOOK_ROLL_RETRACT_M;
                q[3] += roll_rad;
                if !self.model.limits.contains(&q, 0.0) {
                    continue;
                }
            }
            tried += 1;
            // As it was: seen at all (the registration's other poses may do better). Turned:
            // seen well.
            match self.tip_at(devices, &q)? {
                (pair, seen) if k == 0 && seen > 0 => return Ok((q, pair)),
                (Some(pair), _) => {
                    self.start_roll_rad = roll_rad;
                    return Ok((q, Some(pair)));
                }
                _ => {}
            }
        }
        self.move_to(devices, &start)?;
        bail!(
            "the camera did not see the hook's working tip at the start nor turned about the shaft \
             ({tried} orientations tried, {:.1} rad apart)",
            HOOK_ROLL_STEP_RAD
        )
    }

    /// The registration fitted again with the tip also seen above up to
    /// `procedure.registration_path_poses` of the planned path's goal points (evenly along
    /// it, `registration_path_height_m` above each, towards the camera, placed through
    /// `g_rc`): a registration fitted around the start alone leaves its rotation's error
    /// growing along the path. The arm is back at its pose before afterwards.
    fn register_along_path(
        &mut self,
        devices: &mut Devices<'_>,
        stop: &AtomicBool,
        path: &PlannedPath,
        g_rc: &Pose,
        pairs: &mut TipPairs,
    ) -> Result<Registration> {
        let p = &self.config.procedure;
        let q0 = devices.psm.measured_js()?.position;
        let rotation = self.model.fk(&q0).rotation;
        let goals = &path.goals_c;
        let m = p.registration_path_poses.min(goals.len().saturating_sub(1));
        for k in 0..m {
            if stop.load(Ordering::SeqCst) {
                bail!("interrupted (Ctrl-C)");
            }
            // Evenly along the path, its far end included: i = (k + 1) (n - 1) / m.
            let i = ((k + 1) * (goals.len() - 1)).div_ceil(m);
            let goal = Vector3::from(goals[i]);
            let above_c = goal - goal.normalize() * p.registration_path_height_m;
            let Some(q) = self.reachable(&Pose::new(rotation, g_rc.transform_point(&above_c)), &q0) else {
                continue;
            };
            if let (Some((c, r)), _) = self.tip_at(devices, &q)? {
                pairs.c.push(c);
                pairs.r.push(r);
                pairs.along_path += 1;
            }
        }
        self.move_to(devices, &q0)?;
        self.fit(pairs)
    }

    /// Joints that put the tip at `target` (PSM base), from `q0`, within the joint limits.
    fn reachable(&self, target: &Pose, q0: &[f64]) -> Option<Vec<f64>> {
        match kinematics::solve_ik(&self.model, target, q0, &IkOptions::default()) {
            Ok(s) if self.model.limits.contains(&s.q, 0.0) => Some(s.q),
            _ => None,
        }
    }

    fn move_to(&self, devices: &mut Devices<'_>, q: &[f64]) -> Result<()> {
        devices.psm.move_jp(q)?;
        wait_while_busy(&mut *devices.psm, devices.clock, 0.01, 10.0)?;
        devices.clock.sleep_s(0.1);
        Ok(())
    }

    /// The consensus registration on `pairs`: at least half of them agreeing (and 4).
    fn fit(&self, pairs: &TipPairs) -> Result<Registration> {
        let min_inliers = pairs.c.len().div_ceil(2).max(4);
        let (fit, _) = control::register_camera_to_arm_consensus(
            &pairs.c,
            &pairs.r,
            self.config.procedure.registration_inlier_m,
            min_inliers,
        )?;
        Ok(fit)
    }

    /// With the arm moved to `q`: the tip as the camera sees it (the median over
    /// `procedure.frames_per_pose` frames; `None` when fewer than half saw it) and the model's
    /// tip at the joints read there; and in how many frames the camera saw it.
    fn tip_at(&mut self, devices: &mut Devices<'_>, q: &[f64]) -> Result<(Option<TipPair>, usize)> {
        self.move_to(devices, q)?;
        let p = &self.config.procedure;
        let mut xs = [Vec::new(), Vec::new(), Vec::new()];
        for _ in 0..p.frames_per_pose {
            devices.clock.sleep_s(p.period_s);
            let frame = self.acquire(devices.camera, devices.clock, None)?;
            let prediction = self.perceive(&frame.left);
            let keypoints = Self::hook_keypoints(&prediction);
            let Some(tip) = keypoints.tip_left else {
                continue;
            };
            if tip.confidence < self.config.tip.min_keypoint_confidence {
                continue;
            }
            let Some((disparity, x0, y0)) = self.tip_window_disparity(&frame, tip.px) else {
                continue;
            };
            // No estimate yet to gate the tip's disparity with: the hook is nearer than
            // the tissue around it, so take the nearest consistent disparities.
            let (u, v) = (tip.px[0] - x0 as f64, tip.px[1] - y0 as f64);
            let Some(near) = nearest_disparity(&disparity, u, v, 3) else {
                continue;
            };
            let Some(rough) = self.endoscope.camera.point(tip.px[0], tip.px[1], near) else {
                continue;
            };
            if self.plausible_tip(&keypoints, rough[2]).is_none() {
                continue;
            }
            // The hook's orientation in C is not known yet: its surface as a side-on wire's.
            let side_on =
                crate::tip_match::side_on_offset_px(&self.endoscope.camera, rough[2], kinematics::HOOK_TIP_RADIUS_M);
            let Some(d) = self.match_tip(&frame, &prediction, tip.px, [near - 3.0, near + 3.0], &|_, _| side_on) else {
                continue;
            };
            let d = d - self.config.tip.disparity_bias_px;
            if let Some(pc) = self.endoscope.camera.point(tip.px[0], tip.px[1], d) {
                for i in 0..3 {
                    xs[i].push(pc[i]);
                }
            }
        }
        let seen = xs[0].len();
        if seen * 2 < p.frames_per_pose.max(2) {
            return Ok((None, seen));
        }
        let [x, y, z] = xs.map(|mut v| geometry::median(&mut v));
        let q_read = devices.psm.measured_js()?.position;
        Ok((Some((Vector3::new(x, y, z), self.model.fk(&q_read).translation)), seen))
    }

    /// The boundary from one frame, as waypoints starting at the tip.
    fn plan(&mut self, frame: &Rectified, prediction: &Prediction, tip_c: &Vector3<f64>) -> Result<PlannedPath> {
        let start = Instant::now();
        let params = sgm_params_for(
            &self.endoscope.camera,
            self.config.procedure.depth_range_m,
            &self.config.stereo,
        );
        let disparity = SgmMatcher::new(params)?.compute(&frame.left_grey, &frame.right_grey)?;
        let (w, h) = (frame.left.width(), frame.left.height());
        let labels = self.snap_labels(self.tissue_labels(prediction, [0, 0, w, h], 0)?, &frame.left)?;
        let boundary = planning::extract_boundary_refined(
            &labels,
            [1, 2],
            &disparity,
            &self.endoscope.camera,
            Some(planning::RectifiedPair {
                left: &frame.left_grey,
                right: &frame.right_grey,
            }),
            &self.config.planning,
        )?;
        let plan_ms = start.elapsed().as_secs_f64() * 1e3;
        let p = &self.config.procedure;
        let mut goals = boundary.points.clone();
        let tracked_c = goals.iter().map(|g| g.xyz_c).collect();
        let tracked_px = goals.iter().map(|g| g.pixel).collect();
        if goals.len() < p.min_path_points {
            bail!(
                "{} goal points on the boundary (need {}); {} edge points found",
                goals.len(),
                p.min_path_points,
                boundary.edge_points
            );
        }
        // "Above" is towards the camera, along the ray through the point.
        let above = |g: &planning::GoalPoint, height_m: f64| -> [f64; 3] {
            let x = Vector3::from(g.xyz_c);
            (x - x.normalize() * height_m).into()
        };
        // Only goals the supervisor will let the tip reach (its workspace box, with a step's
        // room to spare) and where the camera sees around them: the longest run of such goals
        // along the boundary.
        let margin = p.goal_margin_px;
        let room_box = self.config.supervisor.workspace_c.inset(GOAL_ROOM_M);
        let inside = |x: [f64; 3]| room_box.contains(&Vector3::from(x));
        let usable = |g: &planning::GoalPoint| {
            let [u, v] = g.pixel;
            u >= margin
                && v >= margin
                && u <= w as f64 - 1.0 - margin
                && v <= h as f64 - 1.0 - margin
                && inside(above(g, p.contact_height_m))
                && inside(above(g, p.approach_height_m))
        };
        let found = goals.len();
        let run = longest_run(goals.iter().map(usable));
        goals = goals[run].to_vec();
        if goals.len() < p.min_path_points {
            bail!(
                "{} of the boundary's {found} goal points lie in one run inside the supervisor's workspace box and \
                 {margin} px from the image's border (need {})",
                goals.len(),
                p.min_path_points
            );
        }
        // Start at the end nearer the tip.
        let d = |g: &planning::GoalPoint| (Vector3::from(g.xyz_c) - tip_c).norm();
        if d(&goals[goals.len() - 1]) < d(&goals[0]) {
            goals.reverse();
        }
        if p.max_path_points > 0 {
            goals.truncate(p.max_path_points.max(p.min_path_points));
        }
        let mut waypoints_c = vec![(*tip_c).into(), above(&goals[0], p.approach_height_m)];
        waypoints_c.extend(goals.iter().map(|g| above(g, p.contact_height_m)));
        waypoints_c.push(above(&goals[goals.len() - 1], p.approach_height_m));
        Ok(PlannedPath {
            boundary: (2, 1 + goals.len()),
            waypoints_c,
            goals_c: goals.iter().map(|g| g.xyz_c).collect(),
            goal_pixels: goals.iter().map(|g| g.pixel).collect(),
            boundary_pixels: boundary.boundary_pixels,
            confidence: goals.iter().map(|g| g.confidence).collect(),
            tracked_c,
            tracked_px,
            shift_reference_c: Vec::new(),
            plan_ms,
        })
    }

    /// `labels` with their boundary band decided again by the colours of `left` (its crop
    /// the labels cover), when `procedure.colour_band_px` asks for it.
    fn snap_labels(&self, labels: GrayImage, left: &RgbImage) -> Result<GrayImage> {
        let band = self.config.procedure.colour_band_px;
        if band == 0 {
            return Ok(labels);
        }
        Ok(planning::snap_to_colour(&labels, [1, 2], left, band)?.0)
    }

    /// The two tissues as the planner wants them (1 and 2, everything else 0) over the
    /// window `[x, y, width, height]` of the prediction, its first `blind_columns` left out.
    fn tissue_labels(&self, prediction: &Prediction, window: [usize; 4], blind_columns: usize) -> Result<GrayImage> {
        let [a, b] = self.tissue_classes;
        let [x0, y0, w, h] = window;
        let full_w = prediction.masks.width;
        let mut labels = Vec::with_capacity(w * h);
        for y in y0..y0 + h {
            for x in x0..x0 + w {
                labels.push(match prediction.masks.classes[y * full_w + x] {
                    _ if x - x0 < blind_columns => 0,
                    c if c == a => 1,
                    c if c == b => 2,
                    _ => 0,
                });
            }
        }
        Ok(GrayImage::new(w, h, labels)?)
    }

    /// How far the tissue slid across the view since the plan, from its texture around the
    /// boundary ([`planning::track::match_patch`] on the patches the plan's frame gave), at
    /// the depth `offset_c` says (this frame's boundary shift): x and y of a shift in C,
    /// along the boundary too. Patches the hook covers are left out; `None` with fewer than
    /// two matched.
    fn track_texture(
        &mut self,
        frame: &Rectified,
        prediction: &Prediction,
        patches: &[planning::track::TexturePatch],
        offset_c: &Vector3<f64>,
    ) -> Option<planning::BoundaryShift> {
        let start = Instant::now();
        let cam = self.endoscope.camera;
        let masks = &prediction.masks;
        let covered = |u: f64, v: f64, half: f64| {
            let (x0, x1) = ((u - half).max(0.0) as usize, ((u + half) as usize).min(masks.width - 1));
            let (y0, y1) = (
                (v - half).max(0.0) as usize,
                ((v + half) as usize).min(masks.height - 1),
            );
            (y0..=y1).any(|y| (x0..=x1).any(|x| masks.class_at(x, y).is_instrument()))
        };
        let half = self.config.track.texture_half_px as f64;
        let (mut dx, mut dy) = (Vec::new(), Vec::new());
        for patch in patches {
            let p = Vector3::from(patch.xyz_c);
            let moved = p + offset_c;
            let [u, v] = cam.pixel(moved.into());
            let predicted = [u - patch.center_px[0], v - patch.center_px[1]];
            if covered(u, v, half + 4.0) {
                continue;
            }
            let Some((shift_px, _)) =
                planning::track::match_patch(&frame.left_grey, patch, predicted, TEXTURE_SEARCH_PX)
            else {
                continue;
            };
            // The point now: where its patch went, at the depth the boundary says.
            let (u, v) = (patch.center_px[0] + shift_px[0], patch.center_px[1] + shift_px[1]);
            dx.push((u - cam.cx_px) * moved.z / cam.fx_px - p.x);
            dy.push((v - cam.cy_px) * moved.z / cam.fy_px - p.y);
        }
        self.times.planning += start.elapsed().as_secs_f64() * 1e3;
        if dx.len() < 2 {
            return None;
        }
        let n = dx.len();
        Some(planning::BoundaryShift {
            offset_c: [geometry::median(&mut dx), geometry::median(&mut dy), offset_c.z],
            inliers: n,
            rms_m: 0.0,
            sd_m: self.config.track.texture_sd_m,
            seen_c: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.0]],
        })
    }

    /// This frame's boundary registered to the plan's ([`planning::boundary_shift`]), from
    /// `guess_c` (the last frame's offset): SGM and the boundary's extraction only in a window
    /// around the plan's boundary pixels (`boundary_pixels`) moved by the guess (what the loop must compute every
    /// frame is where the boundary is, not the whole view). `None` when this frame does not
    /// place it (hidden by the hook, too few points agreeing).
    fn track(
        &mut self,
        frame: &Rectified,
        prediction: &Prediction,
        plan: &PlannedPath,
        guess_c: &Vector3<f64>,
    ) -> Option<planning::BoundaryShift> {
        let points = self.window_boundary(frame, prediction, plan, guess_c)?;
        let start = Instant::now();
        let reference = if plan.shift_reference_c.len() >= 2 {
            &plan.shift_reference_c
        } else {
            &plan.tracked_c
        };
        let observed: Vec<[f64; 3]> = points.iter().map(|g| g.xyz_c).collect();
        let shift = planning::boundary_shift(reference, &observed, (*guess_c).into(), &self.config.track)
            .ok()
            .flatten();
        self.times.planning += start.elapsed().as_secs_f64() * 1e3;
        shift
    }

    /// The boundary extracted again in a window around the plan's, moved by `guess_c`, its
    /// points' pixels in the whole frame; `None` where the window leaves the frame or no
    /// boundary is found in it.
    fn window_boundary(
        &mut self,
        frame: &Rectified,
        prediction: &Prediction,
        plan: &PlannedPath,
        guess_c: &Vector3<f64>,
    ) -> Option<Vec<planning::GoalPoint>> {
        let start = Instant::now();
        let cam = self.endoscope.camera;
        let params = sgm_params_for(&cam, self.config.procedure.depth_range_m, &self.config.stereo);
        let n = plan.tracked_c.len().max(1) as f64;
        let z_m = plan.tracked_c.iter().map(|p| p[2]).sum::<f64>() / n;
        let (du, dv) = (cam.fx_px * guess_c.x / z_m, cam.fy_px * guess_c.y / z_m);
        let (w, h) = (frame.left_grey.width() as f64, frame.left_grey.height() as f64);
        let margin = self.config.procedure.track_margin_px as f64;
        let reach = (params.min_disp.max(0) as u32 + params.num_disp) as f64;
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for p in &plan.boundary_pixels {
            let q = [p[0] + du, p[1] + dv];
            for k in 0..2 {
                lo[k] = lo[k].min(q[k]);
                hi[k] = hi[k].max(q[k]);
            }
        }
        let x0 = (lo[0] - margin - reach).clamp(0.0, w) as usize;
        let x1 = (hi[0] + margin + 1.0).clamp(0.0, w) as usize;
        let y0 = (lo[1] - margin).clamp(0.0, h) as usize;
        let y1 = (hi[1] + margin + 1.0).clamp(0.0, h) as usize;
        if x1 <= x0 + reach as usize + 16 || y1 <= y0 + 16 {
            return None;
        }
        let (cw, ch) = (x1 - x0, y1 - y0);
        let left = frame.left_grey.crop(x0, y0, cw, ch);
        let right = frame.right_grey.crop(x0, y0, cw, ch);
        let disparity = SgmMatcher::new(params).and_then(|mut m| m.compute(&left, &right));
        let sgm_done = Instant::now();
        self.times.stereo += (sgm_done - start).as_secs_f64() * 1e3;
        // The columns left of the boundary's own window are there for their matches only.
        let blind = ((lo[0] - margin).max(0.0) as usize).saturating_sub(x0);
        let points = (|| {
            let disparity = disparity.ok()?;
            let labels = self.tissue_labels(prediction, [x0, y0, cw, ch], blind).ok()?;
            let labels = self.snap_labels(labels, &frame.left.crop(x0, y0, cw, ch)).ok()?;
            let window_cam = RectifiedStereo {
                cx_px: cam.cx_px - x0 as f64,
                cy_px: cam.cy_px - y0 as f64,
                ..cam
            };
            let boundary = planning::extract_boundary_refined(
                &labels,
                [1, 2],
                &disparity,
                &window_cam,
                Some(planning::RectifiedPair {
                    left: &left,
                    right: &right,
                }),
                &self.config.planning,
            )
            .ok()?;
            let (dx, dy) = (x0 as f64, y0 as f64);
            Some(
                boundary
                    .points
                    .into_iter()
                    .map(|g| planning::GoalPoint {
                        pixel: [g.pixel[0] + dx, g.pixel[1] + dy],
                        ..g
                    })
                    .collect(),
            )
        })();
        self.times.planning += sgm_done.elapsed().as_secs_f64() * 1e3;
        points
    }
}

/// Energy off, the arm holding; the truth the report needs.
fn finish(
    mut outcome: RunOutcome,
    devices: &mut Devices<'_>,
    truth_source: Option<&mut dyn GroundTruth>,
    mut truth: Truth,
    times: StageMs,
    wall: Instant,
) -> RunOutcome {
    match truth_source {
        Some(t) => {
            // GROUND TRUTH, read before the clean-up below touches the devices: whether the
            // loop left energy off and the arm holding by itself (through the supervisor); the
            // motion is measured from 0.1 s after the end (the last step settling) for half a
            // second.
            truth.energy_off_at_end = t.energy_off();
            t.let_time_pass(0.1);
            if let Some(before) = t.tip_sim() {
                t.let_time_pass(0.5);
                if let Some(after) = t.tip_sim() {
                    truth.tip_drift_after_end_m = (after - before).norm();
                }
            }
            let _ = devices.energy.set(None);
            let _ = devices.psm.hold();
            (truth.marks_tissue, truth.energy_on_s) = t.energy_marks();
        }
        None => {
            // No truth on a robot: what the switch itself reports, and its on-time from the
            // cycles that had it on.
            truth.energy_off_at_end = matches!(devices.energy.state(), Ok(None));
            let _ = devices.energy.set(None);
            let _ = devices.psm.hold();
            truth.energy_on_s = outcome
                .cycles
                .windows(2)
                .filter(|w| w[0].energy_on)
                .map(|w| w[1].t_s - w[0].t_s)
                .sum();
        }
    }
    outcome.times = times;
    outcome.truth = truth;
    outcome.wall_s = wall.elapsed().as_secs_f64();
    outcome
}

/// The largest disparity with at least two others within 0.5 px of it, in a window of
/// `radius` around `(u, v)`: the nearest surface there.
fn nearest_disparity(disparity: &Disparity, u: f64, v: f64, radius: usize) -> Option<f64> {
    let (u, v) = (u.round() as isize, v.round() as isize);
    let r = radius as isize;
    let mut values: Vec<f64> = (-r..=r)
        .flat_map(|dy| (-r..=r).map(move |dx| (u + dx, v + dy)))
        .filter(|&(x, y)| x >= 0 && y >= 0)
        .filter_map(|(x, y)| disparity.get(x as usize, y as usize))
        .map(f64::from)
        .filter(|d| d.is_finite())
        .collect();
    values.sort_by(|a, b| b.total_cmp(a));
    values
        .iter()
        .find(|&&d| values.iter().filter(|&&o| (o - d).abs() <= 0.5).count() >= 3)
        .copied()
}

/// Distance of `p` to the polyline through `line` (points), metres.
pub fn distance_to_polyline(p: &Vector3<f64>, line: &[[f64; 3]]) -> f64 {
    let points: Vec<Vector3<f64>> = line.iter().map(|x| Vector3::from(*x)).collect();
    distance_to_path(p, &points)
}

/// The endoscope's calibration for this run (see [`crate::endoscope`]).
fn calibrate_endoscope(world: &SimWorld, config: &RunConfig, out: &Path) -> Result<Endoscope> {
    let rig = world.camera.rig();
    let options = sim::chessboard::ChessboardOptions {
        views: config.camera.calibration_views,
        ..sim::chessboard::ChessboardOptions::default()
    };
    let (calibration, source) = crate::endoscope::load_or_calibrate(out, rig, &options, config.seed)
        .context("calibrating the endoscope from rendered chessboard views")?;
    let (rectification, camera) = calibration.rectified()?;
    let summary = calibration.summary();
    Ok(Endoscope {
        rectification,
        camera,
        g_sim_c: crate::endoscope::sim_frame_from_calibrated(rig, &calibration),
        summary: EndoscopeSummary {
            source: source.describe(),
            views_used: summary.pairs_used,
            rms_stereo_px: summary.rms_stereo,
            baseline_m: summary.baseline_m,
            true_baseline_m: rig.baseline_m,
            fx_px: camera.fx_px,
            true_fx_px: rig.rectified.fx,
        },
    })
}

/// The endoscope's calibration as the report shows it (`true_*`: the simulator's, for
/// comparison only).
#[derive(Clone, Debug, Default, Serialize)]
pub struct EndoscopeSummary {
    /// `fitted`, `cached` or `refitted (why)`.
    pub source: String,
    pub views_used: usize,
    pub rms_stereo_px: f64,
    pub baseline_m: f64,
    pub true_baseline_m: f64,
    pub fx_px: f64,
    pub true_fx_px: f64,
}

/// Tip localisation measured against the simulator's true tip ([`bench_tip`]).
#[derive(Clone, Debug, Serialize)]
pub struct TipBench {
    pub frames: usize,
    pub registration_rms_mm: f64,
    /// The fused estimate (kinematics plus the filtered offset).
    pub fused_mm: ErrorMm,
    /// Keypoint and matched disparity alone, over the frames that had both.
    pub vision_mm: Option<ErrorMm>,
    /// The model's tip through the registration alone.
    pub kinematic_mm: ErrorMm,
    /// The model's working-tip keypoint against the true tip's pixel, over the frames it
    /// gave one (pixels, in `median`/`p95`/`max`).
    pub keypoint_px: Option<ErrorMm>,
    /// Frames whose prediction had no working-tip keypoint (no hook, or none on it).
    pub keypoint_missed: usize,
    /// The working tip's pixel the filter was given (where the wire ends on the mask, or the
    /// keypoint checked against the bend: [`Session::observe`]) against the true tip's, pixels.
    pub observed_px: Option<ErrorMm>,
    /// Frames whose vision the filter used.
    pub vision_used: usize,
    /// The vision estimate's mean signed error in C (x right, y down, z depth), mm: a bias
    /// that the registration, fitted on the same camera, inherits.
    pub vision_bias_mm: Option<[f64; 3]>,
    /// The kinematic estimate's mean signed error in C, mm.
    pub kinematic_bias_mm: [f64; 3],
}

/// The mean of signed errors, millimetres; `None` for none.
fn mean_mm(errors_m: &[Vector3<f64>]) -> Option<[f64; 3]> {
    if errors_m.is_empty() {
        return None;
    }
    let mean = errors_m.iter().sum::<Vector3<f64>>() / errors_m.len() as f64 * 1e3;
    Some([mean.x, mean.y, mean.z])
}

/// Distances to the truth, millimetres (pixels in the fields named `_px`).
#[derive(Clone, Copy, Debug, Serialize)]
pub struct ErrorMm {
    pub n: usize,
    pub median: f64,
    pub p95: f64,
    pub max: f64,
}

impl ErrorMm {
    fn of(errors_m: &[f64]) -> Option<ErrorMm> {
        Self::scaled(errors_m, 1e3)
    }

    /// The statistics of `errors` times `scale` (1 for errors already in the unit shown).
    fn scaled(errors: &[f64], scale: f64) -> Option<ErrorMm> {
        control::ErrorStats::from_errors(errors).map(|s| ErrorMm {
            n: s.n,
            median: s.median_m * scale,
            p95: s.p95_m * scale,
            max: s.max_m * scale,
        })
    }
}

/// The loop's tip localisation on `frames` fresh frames: the procedure's endoscope
/// calibration and registration, then the tip moved along a smooth figure (8 x 8 x 3 mm
/// around the start, the tool's orientation held, at most about half a millimetre per
/// frame) through the loop's PSM model, each frame perceived and fused as in the loop.
pub fn bench_tip(config: &RunConfig, frames: usize, out: &Path) -> Result<TipBench> {
    config.validate()?;
    let world = SimWorld::new(&world_options(config)?).context("building the simulated world")?;
    let endoscope = calibrate_endoscope(&world, config, out)?;
    let predictor = crate::vision::load_predictor(None)?;
    let (psm, nominal) = ready_psm(&world)?;
    let (model, _) = psm_model(nominal, config, out, &AtomicBool::new(false))?;
    let mut sim = crate::sim_devices::SimDevices::new(world, psm);
    let (mut devices, truth) = sim.split();
    let clock = devices.clock;
    let mut session = Session::new(config, &endoscope, &predictor, tissue_classes(config)?, model.clone());
    // Around the start only: the figure stays near it.
    let (registration, _) = session.register(&mut devices, &AtomicBool::new(false))?;
    session.g_rc = Some(registration.g_rc);
    let mut localiser = TipLocaliser::new(endoscope.camera, model.clone(), registration.g_rc, config.tip.clone())?;
    let q0 = devices.psm.measured_js()?.position;
    let g0 = model.fk(&q0);
    // Upwards along the shaft only (never into the tissue), across it freely.
    let shaft = (g0.translation - model.rcm_point().context("no remote centre of motion")?).normalize();
    let (a, b) = geometry::tangent_basis(&shaft);
    let target = |k: f64| {
        let t = std::f64::consts::TAU * k;
        let d = a * 0.004 * (t / 160.0).sin() + b * 0.004 * (t / 120.0 + 1.0).sin()
            - shaft * 0.0015 * (1.0 - (t / 200.0).cos());
        Pose::new(g0.rotation, g0.translation + d)
    };
    let (mut fused, mut vision, mut kinematic, mut used) = (Vec::new(), Vec::new(), Vec::new(), 0);
    let (mut keypoint_px, mut keypoint_missed, mut observed_px) = (Vec::new(), 0, Vec::new());
    let mut q_goal = q0.clone();
    let warmup = 20;
    for frame in 0..warmup + frames {
        let k = frame.saturating_sub(warmup) as f64;
        if let Ok(s) = kinematics::solve_ik(&model, &target(k), &q_goal, &IkOptions::default()) {
            q_goal = s.q;
        }
        devices.psm.servo_jp(&q_goal)?;
        clock.sleep_s(config.procedure.period_s);
        let rectified = session.acquire(devices.camera, clock, None)?;
        let prediction = session.perceive(&rectified.left);
        let q = devices.psm.measured_js()?.position;
        let predicted = localiser.predict(&q)?;
        let obs = session.observe(&rectified, &prediction, &predicted, &q);
        let estimate = localiser.update(rectified.stamp_s, &q, &obs)?;
        if frame < warmup {
            continue;
        }
        // GROUND TRUTH, for the errors only.
        let truth = endoscope
            .g_sim_c
            .inverse()
            .transform_point(&truth.tip_sim().context("the simulator has no tip")?);
        fused.push((estimate.tip_c - truth).norm());
        kinematic.push(estimate.kinematic_c - truth);
        let [u, v] = endoscope.camera.pixel(truth.into());
        let off_px = |k: Keypoint| (k.px[0] - u).hypot(k.px[1] - v);
        match Session::hook_keypoints(&prediction).tip_left {
            Some(k) => keypoint_px.push(off_px(k)),
            None => keypoint_missed += 1,
        }
        observed_px.extend(obs.keypoints.tip_left.map(off_px));
        if let Some(v) = estimate.vision_c {
            vision.push(v - truth);
        }
        used += usize::from(estimate.used_vision);
    }
    let norms = |e: &[Vector3<f64>]| e.iter().map(|v| v.norm()).collect::<Vec<_>>();
    Ok(TipBench {
        frames,
        registration_rms_mm: registration.rms_m * 1e3,
        fused_mm: ErrorMm::of(&fused).context("no frames")?,
        vision_mm: ErrorMm::of(&norms(&vision)),
        kinematic_mm: ErrorMm::of(&norms(&kinematic)).context("no frames")?,
        keypoint_px: ErrorMm::scaled(&keypoint_px, 1.0),
        keypoint_missed,
        observed_px: ErrorMm::scaled(&observed_px, 1.0),
        vision_used: used,
        vision_bias_mm: mean_mm(&vision),
        kinematic_bias_mm: mean_mm(&kinematic).context("no frames")?,
    })
}

#[cfg(test)]
mod tests {
    use super::{longest_run, EnergyRules};

    #[test]
    fn energy_needs_every_rule_and_stops_before_the_tolerance() {
        let ok = EnergyRules {
            off_segment_m: 0.0002,
            tolerance_m: 0.001,
            tip_seen_recently: true,
            plan_fresh: true,
            tip_offset_m: 0.0004,
            max_tip_offset_m: 0.001,
        };
        assert!(ok.may_start() && !ok.must_stop());
        // Between half and three quarters of the tolerance: on stays on, off stays off.
        let drifting = EnergyRules {
            off_segment_m: 0.0006,
            ..ok
        };
        assert!(!drifting.may_start() && !drifting.must_stop());
        let off_path = EnergyRules {
            off_segment_m: 0.0008,
            ..ok
        };
        assert!(off_path.must_stop());
        for failing in [
            EnergyRules {
                tip_seen_recently: false,
                ..ok
            },
            EnergyRules {
                plan_fresh: false,
                ..ok
            },
            // Camera and kinematics 1.2 mm apart.
            EnergyRules {
                tip_offset_m: 0.0012,
                ..ok
            },
            EnergyRules {
                off_segment_m: f64::INFINITY,
                ..ok
            },
        ] {
            assert!(!failing.may_start() && failing.must_stop(), "{failing:?}");
        }
    }

    #[test]
    fn a_hidden_tip_is_turned_through_each_orientation_once_within_the_limits() {
        use super::{hook_roll_rad, HiddenTipTurns, HOOK_ROLLS, HOOK_ROLL_RETRACT_M};
        let model = kinematics::psm_nominal(kinematics::PsmTool::Hook).to_poe();
        let q = vec![0.1, -0.1, 0.12, 0.2, 0.0, 0.0];
        let mut turns = HiddenTipTurns::from(&q);
        // Measured elsewhere after the first turn: the goals stay relative to where it was lost.
        let moved = vec![0.1, -0.1, 0.115, 0.8, 0.0, 0.0];
        let mut rolls = Vec::new();
        while let Some(goal) = turns.next_goal(&moved, &model.limits) {
            assert!((goal[2] - (q[2] - HOOK_ROLL_RETRACT_M)).abs() < 1e-12);
            assert!(model.limits.contains(&goal, 0.0));
            rolls.push(goal[3] - q[3]);
        }
        assert!(!rolls.is_empty() && rolls.len() <= 2 * HOOK_ROLLS);
        assert!((rolls[0] - hook_roll_rad(1)).abs() < 1e-12 && rolls[0] > 0.0);
        assert!(
            rolls.iter().all(|r| r.abs() > 1e-9),
            "never the orientation it was lost at"
        );
        assert_eq!(turns.next_goal(&moved, &model.limits), None);
    }

    #[test]
    fn the_longest_run_of_usable_goals_is_kept() {
        let run = |keep: &[u8]| longest_run(keep.iter().map(|&k| k == 1));
        assert_eq!(run(&[0, 1, 1, 0, 1, 1, 1, 0]), 4..7);
        assert_eq!(run(&[1, 1, 0, 1, 1]), 0..2, "the first of equal runs");
        assert_eq!(run(&[1, 1, 1]), 0..3);
        assert_eq!(run(&[0, 0]), 0..0);
        assert_eq!(run(&[]), 0..0);
    }
}
