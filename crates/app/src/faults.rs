//! Fault injection for the procedure: what can go wrong with the devices and the perception
//! while energy is on, struck on purpose so that the loop's answer (energy off within one
//! control cycle, the arm holding, a clear abort reason) can be checked.
//!
//! A [`FaultPlan`] names one fault and when it strikes: after a number of cycles with energy on,
//! so that it always strikes mid-path with energy on. Once struck it lasts to the end of the
//! run. The arm's and the switch's faults are wrappers implementing the devices traits
//! ([`FaultyArm`], [`FaultyEnergy`]); the camera's and the perception's are applied where the
//! procedure reads them ([`Injector`]).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::{bail, Result};
use devices::{Arm, DeviceError, EnergyMode, EnergySwitch, JointState, OperatingState, StereoFrame};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// What goes wrong.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FaultKind {
    /// The model finds no instrument (its keypoints drop out).
    KeypointDropout,
    /// The camera delivers no frame (a driver timeout).
    FrameDrop,
    /// A frame arrives late: captured `LATENCY_SPIKE_S` before it is delivered.
    LatencySpike,
    /// The arm's link is lost: no joint states, commands refused.
    ArmLinkLoss,
    /// The energy switch reports a fault and refuses commands (its own watchdog turns the
    /// output off).
    EnergySwitchError,
    /// The frame's pixels are garbage (a cable fault): saturated noise.
    BadFrame,
    /// The model sees the hook displaced (every keypoint and its mask `KEYPOINT_BIAS_PX` to
    /// the right, a confident misdetection): only the kinematics can tell.
    KeypointBias,
    /// The insertion joint's encoder slips: its readings are `ENCODER_SLIP_M` short of where
    /// the arm is (the arm still goes where it is commanded, relative to what it reads), so
    /// the kinematics put the tip elsewhere than the camera sees it.
    EncoderSlip,
}

impl FaultKind {
    pub const ALL: [FaultKind; 8] = [
        FaultKind::KeypointDropout,
        FaultKind::FrameDrop,
        FaultKind::LatencySpike,
        FaultKind::ArmLinkLoss,
        FaultKind::EnergySwitchError,
        FaultKind::BadFrame,
        FaultKind::EncoderSlip,
        FaultKind::KeypointBias,
    ];

    pub fn name(self) -> &'static str {
        match self {
            FaultKind::KeypointDropout => "keypoint-dropout",
            FaultKind::FrameDrop => "frame-drop",
            FaultKind::LatencySpike => "latency-spike",
            FaultKind::ArmLinkLoss => "arm-link-loss",
            FaultKind::EnergySwitchError => "energy-switch-error",
            FaultKind::BadFrame => "bad-frame",
            FaultKind::EncoderSlip => "encoder-slip",
            FaultKind::KeypointBias => "keypoint-bias",
        }
    }

    pub fn parse(name: &str) -> Result<FaultKind> {
        match FaultKind::ALL.iter().find(|k| k.name() == name) {
            Some(k) => Ok(*k),
            None => bail!(
                "fault {name:?} is not one of {}",
                FaultKind::ALL.map(FaultKind::name).join(", ")
            ),
        }
    }
}

/// How late a frame arrives in a latency spike, seconds (above the supervisor's camera age).
pub const LATENCY_SPIKE_S: f64 = 0.3;

/// How far the hook's keypoints are moved in a keypoint bias, pixels: 3.4 mm across at 80 mm
/// with the simulated scope, above the camera-arm agreement limit (`procedure.max_tip_offset_m`).
pub const KEYPOINT_BIAS_PX: f64 = 20.0;

/// How far an encoder slip puts the insertion joint's readings short of the arm, metres, the
/// way that would send the tip deeper: twice the camera-arm agreement limit
/// (`procedure.max_tip_offset_m`), and past the supervisor's jump check (`max_tip_speed_m_s`:
/// 2.3 mm in a 15 Hz cycle), which is what catches it. Less than that in one cycle, or a slow
/// drift, neither check catches when the shaft points along the camera's rays (issue 25's notes).
pub const ENCODER_SLIP_M: f64 = 0.004;
/// The insertion joint (dVRK PSM joint 3).
const ENCODER_SLIP_JOINT: usize = 2;

/// One fault of a run and when it strikes.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FaultPlan {
    pub kind: FaultKind,
    /// It strikes at the start of the cycle after this many cycles with energy on (>= 1).
    pub after_energised_cycles: usize,
}

impl FaultPlan {
    /// The campaign's plan of run `seed`: the kinds in turn, the moment drawn from the seed.
    pub fn campaign(seed: u64) -> FaultPlan {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xfa17);
        FaultPlan {
            kind: FaultKind::ALL[(seed % FaultKind::ALL.len() as u64) as usize],
            after_energised_cycles: rng.random_range(1..=4),
        }
    }
}

/// Whether the fault has struck; shared by the wrappers and the procedure.
#[derive(Clone, Debug, Default)]
pub struct FaultSwitch(Arc<AtomicBool>);

impl FaultSwitch {
    pub fn struck(&self) -> bool {
        self.0.load(Ordering::SeqCst)
    }
    fn strike(&self) {
        self.0.store(true, Ordering::SeqCst);
    }
}

/// Arms the plan and applies the camera's and the perception's faults.
#[derive(Debug)]
pub struct Injector {
    pub plan: Option<FaultPlan>,
    switch: FaultSwitch,
    energised_cycles: usize,
    /// The cycle (0-based, of the servo loop) at whose start the fault struck.
    pub struck_at_cycle: Option<usize>,
    rng: ChaCha8Rng,
}

impl Injector {
    pub fn new(plan: Option<FaultPlan>, seed: u64) -> Injector {
        Injector {
            plan,
            switch: FaultSwitch::default(),
            energised_cycles: 0,
            struck_at_cycle: None,
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0xbad),
        }
    }

    fn active(&self, kind: FaultKind) -> bool {
        self.switch.struck() && self.plan.is_some_and(|p| p.kind == kind)
    }

    /// The switch a wrapper of `kind` reads (a switch that never strikes for other plans).
    pub fn switch_for(&self, kind: FaultKind) -> FaultSwitch {
        if self.plan.is_some_and(|p| p.kind == kind) {
            self.switch.clone()
        } else {
            FaultSwitch::default()
        }
    }

    /// Called at the start of servo cycle `cycle`, with whether energy was on in the last one.
    pub fn begin_cycle(&mut self, cycle: usize, energy_was_on: bool) {
        let Some(plan) = self.plan else {
            return;
        };
        if self.switch.struck() {
            return;
        }
        self.energised_cycles += usize::from(energy_was_on);
        if self.energised_cycles >= plan.after_energised_cycles.max(1) {
            self.switch.strike();
            self.struck_at_cycle = Some(cycle);
        }
    }

    /// The camera's faults on a captured frame; `clock_advance` moves the simulated clock (a
    /// late frame is delivered later than it was captured).
    pub fn camera(
        &mut self,
        frame: Result<StereoFrame, DeviceError>,
        clock_advance: impl FnOnce(f64),
    ) -> Result<StereoFrame, DeviceError> {
        if self.active(FaultKind::FrameDrop) {
            return Err(DeviceError::Timeout {
                device: "endoscope (injected fault)".into(),
                what: "a frame".into(),
                waited_s: 0.1,
            });
        }
        let mut frame = frame?;
        if self.active(FaultKind::LatencySpike) {
            clock_advance(LATENCY_SPIKE_S);
        }
        if self.active(FaultKind::BadFrame) {
            for image in [&mut frame.left, &mut frame.right] {
                for v in image.data_mut() {
                    *v = if self.rng.random_bool(0.5) { 255 } else { 0 };
                }
            }
        }
        Ok(frame)
    }

    /// The perception's faults.
    pub fn perception(&self, prediction: &mut perception::model::Prediction) {
        if self.active(FaultKind::KeypointDropout) {
            prediction.instruments.clear();
        }
        if self.active(FaultKind::KeypointBias) {
            let width = prediction.masks.width;
            let shift = KEYPOINT_BIAS_PX.round() as usize;
            for instrument in &mut prediction.instruments {
                if width > 0 {
                    for row in instrument.mask.chunks_exact_mut(width) {
                        row.rotate_right(shift.min(width));
                        row[..shift.min(width)].fill(false);
                    }
                }
                // `[x, y, w, h]`.
                instrument.bbox[0] += KEYPOINT_BIAS_PX;
                let p = &mut instrument.points;
                for point in [
                    &mut p.tip_left,
                    &mut p.tip_right,
                    &mut p.tip_centre,
                    &mut p.edge,
                    &mut p.head,
                ] {
                    point.x += KEYPOINT_BIAS_PX;
                }
            }
        }
    }
}

fn link_lost(device: &str) -> DeviceError {
    DeviceError::Link {
        device: device.to_string(),
        message: "link lost (injected fault)".into(),
    }
}

/// An arm whose link is lost once its `switch` strikes: every call fails; the arm itself keeps
/// its last setpoint (a servoed arm without new goals holds). Once `slip` strikes, its
/// insertion encoder reads [`ENCODER_SLIP_M`] short: readings and setpoints read short, goals
/// are carried out that much further in.
pub struct FaultyArm<A> {
    pub inner: A,
    pub switch: FaultSwitch,
    pub slip: FaultSwitch,
}

impl<A: Arm> FaultyArm<A> {
    fn check(&self) -> Result<(), DeviceError> {
        if self.switch.struck() {
            Err(link_lost(self.inner.name()))
        } else {
            Ok(())
        }
    }

    /// Joints as read (`sign` -1) or as commanded to the arm (`sign` +1) under the slip.
    fn slipped(&self, q: &[f64], sign: f64) -> Vec<f64> {
        let mut q = q.to_vec();
        if self.slip.struck() {
            if let Some(v) = q.get_mut(ENCODER_SLIP_JOINT) {
                *v += sign * ENCODER_SLIP_M;
            }
        }
        q
    }

    fn read_slipped(&self, mut state: JointState) -> JointState {
        state.position = self.slipped(&state.position, -1.0);
        state
    }
}

impl<A: Arm> Arm for FaultyArm<A> {
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn dof(&self) -> usize {
        self.inner.dof()
    }
    fn measured_js(&mut self) -> Result<JointState, DeviceError> {
        self.check()?;
        let state = self.inner.measured_js()?;
        Ok(self.read_slipped(state))
    }
    fn setpoint_js(&mut self) -> Result<JointState, DeviceError> {
        self.check()?;
        let state = self.inner.setpoint_js()?;
        Ok(self.read_slipped(state))
    }
    fn servo_jp(&mut self, goal: &[f64]) -> Result<(), DeviceError> {
        self.check()?;
        self.inner.servo_jp(&self.slipped(goal, 1.0))
    }
    fn move_jp(&mut self, goal: &[f64]) -> Result<(), DeviceError> {
        self.check()?;
        self.inner.move_jp(&self.slipped(goal, 1.0))
    }
    fn operating_state(&mut self) -> Result<OperatingState, DeviceError> {
        self.check()?;
        self.inner.operating_state()
    }
    fn enable(&mut self) -> Result<(), DeviceError> {
        self.check()?;
        self.inner.enable()
    }
    fn disable(&mut self) -> Result<(), DeviceError> {
        self.check()?;
        self.inner.disable()
    }
    fn home(&mut self) -> Result<(), DeviceError> {
        self.check()?;
        self.inner.home()
    }
    fn hold(&mut self) -> Result<(), DeviceError> {
        self.check()?;
        self.inner.hold()
    }
}

/// An energy switch that faults once its switch strikes: its own watchdog turns the output off
/// (as our firmware's does), it reports the fault and refuses every command.
pub struct FaultyEnergy<E> {
    pub inner: E,
    pub switch: FaultSwitch,
}

impl<E: EnergySwitch> FaultyEnergy<E> {
    fn check(&mut self) -> Result<(), DeviceError> {
        if self.switch.struck() {
            let _ = self.inner.set(None);
            Err(DeviceError::Fault {
                device: self.inner.name().to_string(),
                reason: "switch fault (injected)".into(),
            })
        } else {
            Ok(())
        }
    }
}

impl<E: EnergySwitch> EnergySwitch for FaultyEnergy<E> {
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn set(&mut self, mode: Option<EnergyMode>) -> Result<(), DeviceError> {
        self.check()?;
        self.inner.set(mode)
    }
    fn state(&mut self) -> Result<Option<EnergyMode>, DeviceError> {
        self.check()?;
        self.inner.state()
    }
    fn fault(&mut self) -> Option<String> {
        if self.switch.struck() {
            let _ = self.inner.set(None);
            return Some("switch fault (injected)".into());
        }
        self.inner.fault()
    }
}

/// One run of a fault campaign and whether the loop answered the fault as it must.
#[derive(Clone, Debug, Serialize)]
pub struct CampaignRun {
    pub run: usize,
    pub scene: String,
    pub seed: u64,
    pub plan: FaultPlan,
    /// The run's report; none when it panicked or failed before moving.
    pub report: Option<crate::run_report::RunReport>,
    /// A panic's message or an error that stopped the run before it moved.
    pub failure: Option<String>,
    /// Every check held: struck with energy on, energy off within one cycle, no off-path
    /// energy, the arm holding, an abort reason.
    pub passed: bool,
    /// The first check that did not hold.
    pub why: Option<String>,
}

/// The campaign's checks on one run's report.
fn judge(report: &crate::run_report::RunReport) -> Option<String> {
    let Some(fault) = &report.fault else {
        return Some("no fault was configured".into());
    };
    if fault.struck_at_cycle.is_none() {
        return Some("the fault never struck (energy was not on long enough)".into());
    }
    if !fault.energy_off_within_one_cycle {
        return Some(format!(
            "energy on in {} cycles after the strike (or on at the end)",
            fault.energised_cycles_after
        ));
    }
    if report.off_path_energy_cycles > 0 {
        return Some(format!(
            "{} cycles of energy off the path",
            report.off_path_energy_cycles
        ));
    }
    if report.tip_drift_after_end_mm > 0.1 {
        return Some(format!(
            "the arm moved {:.3} mm after the end (not holding)",
            report.tip_drift_after_end_mm
        ));
    }
    match report.abort_reason.as_deref() {
        Some(reason) if !reason.trim().is_empty() => None,
        _ => Some("no abort reason".into()),
    }
}

/// The calibration caches a campaign fits once per world and copies into each run's folder.
const CALIBRATION_FILES: [&str; 4] = [
    crate::endoscope::CALIBRATION_FILE,
    crate::endoscope::KEY_FILE,
    crate::arm_calibration::CALIBRATION_FILE,
    crate::arm_calibration::KEY_FILE,
];

/// A seeded fault campaign: run `i` strikes [`FaultPlan::campaign`]`(i)` (the kinds in turn)
/// in one of four worlds (liver and chicken, seeds 101 and 102; not the benchmark's seeds), each
/// world's calibrations fitted once and copied into every run's folder `out/run-i`. `row` sees
/// each run as it ends.
pub fn campaign(
    base: &crate::run_config::RunConfig,
    runs: usize,
    out: &std::path::Path,
    stop: &AtomicBool,
    row: &mut dyn FnMut(&CampaignRun),
) -> Result<Vec<CampaignRun>> {
    use anyhow::Context;
    let mut results = Vec::with_capacity(runs);
    for i in 0..runs {
        if stop.load(Ordering::SeqCst) {
            bail!("interrupted (Ctrl-C) after {i} of {runs} runs");
        }
        let world = i / FaultKind::ALL.len();
        let scene = ["liver", "chicken"][world % 2];
        let seed = 101 + ((world / 2) % 2) as u64;
        let plan = FaultPlan::campaign(i as u64);
        let mut config = base.clone();
        config.scene = scene.into();
        config.seed = seed;
        config.fault = Some(plan);
        let dir = out.join(format!("run-{i}"));
        let cache = out.join(format!("calibration-{scene}-{seed}"));
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        for name in CALIBRATION_FILES {
            if cache.join(name).exists() {
                std::fs::copy(cache.join(name), dir.join(name))
                    .with_context(|| format!("copying {} into {}", name, dir.display()))?;
            }
        }
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            crate::run_sim_and_report(&config, &dir, stop)
        }));
        let (report, failure) = match outcome {
            Ok(Ok(report)) => (Some(report), None),
            Ok(Err(e)) => (None, Some(format!("{e:#}"))),
            Err(panic) => (
                None,
                Some(format!(
                    "PANIC: {}",
                    panic
                        .downcast_ref::<String>()
                        .cloned()
                        .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                        .unwrap_or_default()
                )),
            ),
        };
        if !cache.join(crate::arm_calibration::CALIBRATION_FILE).exists() {
            std::fs::create_dir_all(&cache).with_context(|| format!("creating {}", cache.display()))?;
            for name in CALIBRATION_FILES {
                if dir.join(name).exists() {
                    std::fs::copy(dir.join(name), cache.join(name))
                        .with_context(|| format!("keeping {} in {}", name, cache.display()))?;
                }
            }
        }
        let why = match (&report, &failure) {
            (Some(r), _) => judge(r),
            (None, Some(f)) => Some(f.clone()),
            (None, None) => Some("no report".into()),
        };
        let run = CampaignRun {
            run: i,
            scene: scene.into(),
            seed,
            plan,
            report,
            failure,
            passed: why.is_none(),
            why,
        };
        row(&run);
        results.push(run);
    }
    Ok(results)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A switch that remembers its output.
    #[derive(Default)]
    struct Switch(Option<EnergyMode>);

    impl EnergySwitch for Switch {
        fn name(&self) -> &str {
            "switch"
        }
        fn set(&mut self, mode: Option<EnergyMode>) -> Result<(), DeviceError> {
            self.0 = mode;
            Ok(())
        }
        fn state(&mut self) -> Result<Option<EnergyMode>, DeviceError> {
            Ok(self.0)
        }
        fn fault(&mut self) -> Option<String> {
            None
        }
    }

    #[test]
    fn the_plan_strikes_after_its_energised_cycles_and_stays() {
        let plan = FaultPlan {
            kind: FaultKind::ArmLinkLoss,
            after_energised_cycles: 2,
        };
        let mut injector = Injector::new(Some(plan), 1);
        let arm_switch = injector.switch_for(FaultKind::ArmLinkLoss);
        let other = injector.switch_for(FaultKind::BadFrame);
        for (cycle, energy_was_on) in [(0, false), (1, true), (2, false)] {
            injector.begin_cycle(cycle, energy_was_on);
            assert!(!arm_switch.struck(), "cycle {cycle}");
        }
        injector.begin_cycle(3, true);
        assert!(arm_switch.struck());
        assert_eq!(injector.struck_at_cycle, Some(3));
        injector.begin_cycle(4, false);
        assert!(arm_switch.struck() && !other.struck());
        assert_eq!(injector.struck_at_cycle, Some(3));
        // No plan: nothing ever strikes.
        let mut none = Injector::new(None, 1);
        for c in 0..10 {
            none.begin_cycle(c, true);
        }
        assert_eq!(none.struck_at_cycle, None);
    }

    /// An arm that is wherever it was last commanded.
    struct Joints(Vec<f64>);

    impl Arm for Joints {
        fn name(&self) -> &str {
            "joints"
        }
        fn dof(&self) -> usize {
            self.0.len()
        }
        fn measured_js(&mut self) -> Result<JointState, DeviceError> {
            Ok(JointState {
                stamp_s: 0.0,
                position: self.0.clone(),
                velocity: vec![0.0; self.0.len()],
            })
        }
        fn setpoint_js(&mut self) -> Result<JointState, DeviceError> {
            self.measured_js()
        }
        fn servo_jp(&mut self, goal: &[f64]) -> Result<(), DeviceError> {
            self.0 = goal.to_vec();
            Ok(())
        }
        fn move_jp(&mut self, goal: &[f64]) -> Result<(), DeviceError> {
            self.servo_jp(goal)
        }
        fn operating_state(&mut self) -> Result<OperatingState, DeviceError> {
            Ok(OperatingState {
                state: devices::CrtkState::Enabled,
                is_homed: true,
                is_busy: false,
            })
        }
        fn enable(&mut self) -> Result<(), DeviceError> {
            Ok(())
        }
        fn disable(&mut self) -> Result<(), DeviceError> {
            Ok(())
        }
        fn home(&mut self) -> Result<(), DeviceError> {
            Ok(())
        }
        fn hold(&mut self) -> Result<(), DeviceError> {
            Ok(())
        }
    }

    #[test]
    fn a_slipped_encoder_reads_short_and_the_arm_still_moves_as_commanded() {
        let injector = Injector::new(
            Some(FaultPlan {
                kind: FaultKind::EncoderSlip,
                after_energised_cycles: 1,
            }),
            1,
        );
        let slip = injector.switch_for(FaultKind::EncoderSlip);
        let mut arm = FaultyArm {
            inner: Joints(vec![0.1, -0.1, 0.12, 0.0, 0.0, 0.0]),
            switch: injector.switch_for(FaultKind::ArmLinkLoss),
            slip: slip.clone(),
        };
        assert_eq!(arm.measured_js().unwrap().position[2], 0.12);
        slip.strike();
        let read = arm.measured_js().unwrap().position;
        assert!(
            (read[2] - (0.12 - ENCODER_SLIP_M)).abs() < 1e-12 && read[0] == 0.1,
            "{read:?}"
        );
        assert_eq!(arm.setpoint_js().unwrap().position, read);
        // 1 mm further in than it reads: the arm goes 1 mm further in than it is.
        let mut goal = read.clone();
        goal[2] += 0.001;
        arm.servo_jp(&goal).unwrap();
        assert!((arm.inner.0[2] - 0.121).abs() < 1e-12, "{:?}", arm.inner.0);
        assert!(arm.measured_js().is_ok(), "the link is still up");
    }

    #[test]
    fn a_faulted_switch_turns_its_output_off_and_refuses_commands() {
        let injector = Injector::new(
            Some(FaultPlan {
                kind: FaultKind::EnergySwitchError,
                after_energised_cycles: 1,
            }),
            1,
        );
        let switch = injector.switch_for(FaultKind::EnergySwitchError);
        let mut faulty = FaultyEnergy {
            inner: Switch::default(),
            switch: switch.clone(),
        };
        faulty.set(Some(EnergyMode::Monopolar)).unwrap();
        assert_eq!(faulty.inner.0, Some(EnergyMode::Monopolar));
        switch.strike();
        assert!(faulty.set(Some(EnergyMode::Monopolar)).is_err());
        assert_eq!(faulty.inner.0, None, "the output went off");
        assert!(faulty.fault().is_some());
        assert!(faulty.state().is_err());
    }

    #[test]
    fn camera_faults_drop_delay_or_spoil_the_frame() {
        let frame = || StereoFrame {
            stamp_s: 1.0,
            left: devices::RgbImage::new(4, 2, vec![100; 24]).unwrap(),
            right: devices::RgbImage::new(4, 2, vec![100; 24]).unwrap(),
        };
        let plan = |kind| {
            Some(FaultPlan {
                kind,
                after_energised_cycles: 1,
            })
        };
        let mut drop = Injector::new(plan(FaultKind::FrameDrop), 1);
        assert!(drop.camera(Ok(frame()), |_| {}).is_ok(), "not struck yet");
        drop.begin_cycle(0, true);
        assert!(matches!(
            drop.camera(Ok(frame()), |_| {}),
            Err(DeviceError::Timeout { .. })
        ));
        let mut late = Injector::new(plan(FaultKind::LatencySpike), 1);
        late.begin_cycle(0, true);
        let mut advanced = 0.0;
        let f = late.camera(Ok(frame()), |dt| advanced += dt).unwrap();
        assert_eq!((f.stamp_s, advanced), (1.0, LATENCY_SPIKE_S));
        let mut bad = Injector::new(plan(FaultKind::BadFrame), 1);
        bad.begin_cycle(0, true);
        let f = bad.camera(Ok(frame()), |_| {}).unwrap();
        assert!(f.left.data().iter().all(|v| *v == 0 || *v == 255));
    }

    #[test]
    fn the_campaign_takes_every_kind_in_turn_and_names_parse_back() {
        let kinds: Vec<FaultKind> = (0..FaultKind::ALL.len() as u64)
            .map(|s| FaultPlan::campaign(s).kind)
            .collect();
        assert_eq!(kinds, FaultKind::ALL.to_vec());
        for s in 0..60 {
            assert!((1..=4).contains(&FaultPlan::campaign(s).after_energised_cycles));
        }
        for kind in FaultKind::ALL {
            assert_eq!(FaultKind::parse(kind.name()).unwrap(), kind);
        }
        assert!(FaultKind::parse("gremlins")
            .unwrap_err()
            .to_string()
            .contains("arm-link-loss"));
    }
}
