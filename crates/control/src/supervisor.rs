//! The safety supervisor: one wrapper around the arm and the energy switch that implements
//! [`Arm`] and [`EnergySwitch`] itself, so the loop drives it like the devices it wraps.
//!
//! Each cycle the loop calls [`Supervisor::check`] with the cycle's inputs (stamps,
//! confidences, the tip estimate, the active path segment); the supervisor reads the arm's
//! state itself. Two kinds of rules:
//! - every rule but the path rules guards motion: stale inputs (a watchdog per input), low
//!   confidence, non-finite input, the arm unreachable, not enabled, in fault or not tracking
//!   its setpoint, the measured tip outside the workspace box, the energy switch in fault or
//!   on without the supervisor's command; and, on each `servo_jp`, the joint-step,
//!   Cartesian-step and workspace bounds of the goal, and a check no older than one cycle;
//! - the path rules guard energy: a path segment is active and the measured tip is within
//!   the tolerance (1 mm) of it.
//!
//! Any violation of a motion rule, or of a path rule while energy is on, trips the supervisor
//! in the same call: energy off through the inner switch first, then the arm told to hold,
//! and the violation latched (the first one is kept as the abort reason) until
//! [`Supervisor::acknowledge`]. While latched, motion and energy are refused. Energy is
//! switched on by `set(Some(..))` only when the latest check passed every rule, path rules
//! included, and is no older than `max_check_age_s`; a failed path rule with energy off only
//! refuses energy ([`Verdict::EnergyRefused`]) and lets the arm move (the approach to the
//! first path point, for one).
//!
//! All stamps are seconds on the supervisor's [`Clock`] (a backend converts device stamps).
//! The supervisor acts only when it is called: a host that dies leaves the last command in
//! place, which is why the energy switch's firmware must switch off on its own without fresh
//! commands (`reference/dvrk.md`).

use devices::{
    check_joint_goal, Arm, Clock, CrtkState, DeviceError, EnergyMode, EnergySwitch, JointState, OperatingState,
};
use geometry::Pose;
use kinematics::PoeModel;
use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use crate::error::check_positive;
use crate::pbvs::distance_to_segment;
use crate::ControlError;

/// An axis-aligned box in the camera frame C, metres.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WorkspaceBox {
    pub min_m: [f64; 3],
    pub max_m: [f64; 3],
}

impl WorkspaceBox {
    pub fn contains(&self, p: &Vector3<f64>) -> bool {
        (0..3).all(|i| p[i] >= self.min_m[i] && p[i] <= self.max_m[i])
    }

    /// The box with `room_m` taken off every side: where a point keeps that much room from
    /// the walls.
    pub fn inset(&self, room_m: f64) -> WorkspaceBox {
        WorkspaceBox {
            min_m: self.min_m.map(|v| v + room_m),
            max_m: self.max_m.map(|v| v - room_m),
        }
    }
}

/// The supervisor's limits. Defaults suit a PSM servoed in 0.5 mm steps at 15-30 Hz with the
/// endoscope 65-90 mm above the tissue.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SupervisorParams {
    /// Oldest camera frame the loop may act on, seconds.
    pub max_camera_age_s: f64,
    /// Oldest arm state (`measured_js` stamp), seconds.
    pub max_arm_state_age_s: f64,
    /// Oldest perception result (stamped with its frame's capture time), seconds.
    pub max_perception_age_s: f64,
    /// How far a stamp may be ahead of the clock before it counts as broken, seconds.
    pub max_clock_skew_s: f64,
    /// Commands must follow a passing check within this time (one cycle), seconds.
    pub max_check_age_s: f64,
    pub min_perception_confidence: f64,
    pub min_tip_confidence: f64,
    /// Per joint, largest |measured - setpoint|, rad or m (below dVRK's own fault levels).
    pub max_tracking_error: Vec<f64>,
    /// Per joint, largest |goal - measured| of one `servo_jp`, rad or m.
    pub max_joint_step: Vec<f64>,
    /// Largest tip motion of one `servo_jp` by the arm model, metres.
    pub max_cartesian_step_m: f64,
    /// The measured joints may move the model's tip at most `max_cartesian_step_m` plus this
    /// speed times the time since the last check's reading, m/s (the servo's 0.5 mm steps at
    /// 15 Hz are 7.5 mm/s): a reading that jumps further is an encoder or link fault that
    /// dVRK does not check, and the camera cannot see it along its rays.
    pub max_tip_speed_m_s: f64,
    /// Where the tip and its goals may be, camera frame.
    pub workspace_c: WorkspaceBox,
    /// Energy only while the measured tip is this close to the active path segment, metres.
    pub path_tolerance_m: f64,
}

impl Default for SupervisorParams {
    fn default() -> Self {
        Self {
            max_camera_age_s: 0.2,
            max_arm_state_age_s: 0.05,
            max_perception_age_s: 0.25,
            max_clock_skew_s: 0.005,
            max_check_age_s: 0.05,
            min_perception_confidence: 0.5,
            min_tip_confidence: 0.5,
            max_tracking_error: vec![0.05, 0.05, 0.005, 0.2, 0.2, 0.2],
            max_joint_step: vec![0.02, 0.02, 0.002, 0.1, 0.1, 0.1],
            max_cartesian_step_m: 0.001,
            max_tip_speed_m_s: 0.02,
            workspace_c: WorkspaceBox {
                min_m: [-0.06, -0.06, 0.02],
                max_m: [0.06, 0.06, 0.2],
            },
            path_tolerance_m: 0.001,
        }
    }
}

impl SupervisorParams {
    /// Checks every field; `dof` is the arm's joint count the per-joint lists must match.
    pub fn validate(&self, dof: usize) -> Result<(), ControlError> {
        for (field, v) in [
            ("max_camera_age_s", self.max_camera_age_s),
            ("max_arm_state_age_s", self.max_arm_state_age_s),
            ("max_perception_age_s", self.max_perception_age_s),
            ("max_check_age_s", self.max_check_age_s),
            ("max_cartesian_step_m", self.max_cartesian_step_m),
            ("max_tip_speed_m_s", self.max_tip_speed_m_s),
            ("path_tolerance_m", self.path_tolerance_m),
        ] {
            check_positive(&format!("supervisor.{field}"), v)?;
        }
        let bad = |field: &str, value: String, reason: &str| ControlError::BadParam {
            field: format!("supervisor.{field}"),
            value,
            reason: reason.into(),
        };
        if !(self.max_clock_skew_s.is_finite() && self.max_clock_skew_s >= 0.0) {
            return Err(bad(
                "max_clock_skew_s",
                self.max_clock_skew_s.to_string(),
                "must be >= 0",
            ));
        }
        for (field, v) in [
            ("min_perception_confidence", self.min_perception_confidence),
            ("min_tip_confidence", self.min_tip_confidence),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err(bad(field, v.to_string(), "must be in [0, 1]"));
            }
        }
        for (field, values) in [
            ("max_tracking_error", &self.max_tracking_error),
            ("max_joint_step", &self.max_joint_step),
        ] {
            if values.len() != dof {
                return Err(bad(
                    field,
                    format!("{values:?}"),
                    &format!("needs one value per joint ({dof})"),
                ));
            }
            for (i, v) in values.iter().enumerate() {
                check_positive(&format!("supervisor.{field}[{i}]"), *v)?;
            }
        }
        let w = &self.workspace_c;
        if (0..3).any(|i| !(w.min_m[i].is_finite() && w.max_m[i].is_finite() && w.min_m[i] < w.max_m[i])) {
            return Err(bad(
                "workspace_c",
                format!("{w:?}"),
                "needs finite min_m < max_m on every axis",
            ));
        }
        Ok(())
    }
}

/// What the loop tells the supervisor each cycle. Stamps are seconds on the supervisor's clock.
#[derive(Clone, Debug, PartialEq)]
pub struct CycleInputs {
    /// Capture time of the frame this cycle acts on.
    pub camera_stamp_s: f64,
    /// Capture time of the frame the perception result (masks, keypoints) came from.
    pub perception_stamp_s: f64,
    pub perception_confidence: f64,
    /// The hook's working point as the loop estimates it, camera frame, metres.
    pub tip_c: Vector3<f64>,
    /// 0 when the loop has no tip estimate.
    pub tip_confidence: f64,
    /// The planned path segment the tip travels along (`Pbvs::active_segment_c`); `None`
    /// where energy must stay off (approach, done).
    pub segment_c: Option<[Vector3<f64>; 2]>,
}

/// An input the watchdog looks after.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Input {
    Camera,
    ArmState,
    Perception,
}

impl std::fmt::Display for Input {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Input::Camera => "the camera frame",
            Input::ArmState => "the arm state",
            Input::Perception => "the perception result",
        })
    }
}

/// An estimate whose confidence is checked.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Estimate {
    Perception,
    Tip,
}

impl std::fmt::Display for Estimate {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Estimate::Perception => "perception",
            Estimate::Tip => "the tip estimate",
        })
    }
}

/// A point checked against the workspace box.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WorkspacePoint {
    MeasuredTip,
    /// Where a joint goal would take the tip (measured tip plus the model's step).
    Goal,
}

impl std::fmt::Display for WorkspacePoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            WorkspacePoint::MeasuredTip => "the measured tip",
            WorkspacePoint::Goal => "the commanded tip goal",
        })
    }
}

/// A broken safety rule; its message says what and by how much (lengths in mm).
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum Violation {
    #[error("{input} is {age_s:.3} s old (limit {max_age_s:.3} s)")]
    Stale { input: Input, age_s: f64, max_age_s: f64 },
    #[error("{input} is stamped {ahead_s:.3} s in the future (clock skew limit {max_skew_s:.3} s)")]
    StampAhead {
        input: Input,
        ahead_s: f64,
        max_skew_s: f64,
    },
    #[error("{estimate} confidence {value:.3} is below {min:.3}")]
    LowConfidence { estimate: Estimate, value: f64, min: f64 },
    #[error("input {field} is not finite ({value})")]
    BadInput { field: String, value: f64 },
    #[error("the arm failed on {action}: {message}")]
    ArmLink { action: String, message: String },
    #[error("the arm is not enabled and homed (state {state:?}, homed: {homed})")]
    ArmNotEnabled { state: CrtkState, homed: bool },
    #[error("the arm is in FAULT")]
    ArmFault,
    #[error("the arm is not tracking: joint {joint} measured {measured:.5}, setpoint {setpoint:.5}, limit {limit}")]
    TrackingError {
        joint: usize,
        measured: f64,
        setpoint: f64,
        limit: f64,
    },
    #[error("joint {joint} would step {step:.5} in one cycle (limit {limit})")]
    JointStep { joint: usize, step: f64, limit: f64 },
    #[error("the tip would step {:.3} mm in one cycle (limit {:.3} mm)", .step_m * 1e3, .limit_m * 1e3)]
    CartesianStep { step_m: f64, limit_m: f64 },
    #[error(
        "the arm's reading put the tip {:.3} mm from the last check's in {:.3} s (limit {:.3} mm): an encoder or link fault",
        .moved_m * 1e3, .dt_s, .limit_m * 1e3
    )]
    ArmJump { moved_m: f64, dt_s: f64, limit_m: f64 },
    #[error(
        "{point} ({:.1}, {:.1}, {:.1}) mm is outside the workspace box",
        .xyz_c[0] * 1e3, .xyz_c[1] * 1e3, .xyz_c[2] * 1e3
    )]
    OutsideWorkspace { point: WorkspacePoint, xyz_c: [f64; 3] },
    #[error(
        "the tip is {:.3} mm off the path segment (tolerance {:.3} mm)",
        .distance_m * 1e3, .tolerance_m * 1e3
    )]
    OffPath { distance_m: f64, tolerance_m: f64 },
    #[error("no path segment is active")]
    NoPathSegment,
    #[error("energy switch: {message}")]
    EnergySwitch { message: String },
    #[error("the last passing supervisor check is {age_s:.3} s old (limit {limit_s:.3} s)")]
    CheckOverdue { age_s: f64, limit_s: f64 },
    #[error("no passing supervisor check since the last trip, acknowledge or arm motion")]
    NoCheck,
    #[error("bad command: {message}")]
    BadCommand { message: String },
    /// The loop gave up (IK failed, the tip was lost, Ctrl-C): [`Supervisor::abort`].
    #[error("aborted: {reason}")]
    Aborted { reason: String },
}

/// The outcome of one [`Supervisor::check`].
#[derive(Clone, Debug, PartialEq)]
pub enum Verdict {
    /// Every rule passed: the arm may move and energy may be on.
    Clear,
    /// The arm may move; energy is refused (and off) for this reason.
    EnergyRefused(Violation),
    /// Tripped (this cycle or latched before): energy is off, the arm told to hold.
    Abort(Violation),
}

impl Verdict {
    pub fn may_move(&self) -> bool {
        !matches!(self, Verdict::Abort(_))
    }

    pub fn may_energise(&self) -> bool {
        matches!(self, Verdict::Clear)
    }

    pub fn violation(&self) -> Option<&Violation> {
        match self {
            Verdict::Clear => None,
            Verdict::EnergyRefused(v) | Verdict::Abort(v) => Some(v),
        }
    }
}

/// What a passing check leaves for the commands of its cycle.
#[derive(Clone, Debug, PartialEq)]
struct Passed {
    at_s: f64,
    q_measured: Vec<f64>,
    tip_c: Vector3<f64>,
    energy_block: Option<Violation>,
}

/// Wraps an arm `A` and an energy switch `E`, timed by clock `K`; see the module docs.
/// Dropping it (a normal end, an early return, a panic unwinding) switches energy off.
#[derive(Debug)]
pub struct Supervisor<A: Arm, E: EnergySwitch, K: Clock> {
    arm: A,
    energy: E,
    clock: K,
    model: PoeModel,
    r_cr: Matrix3<f64>,
    params: SupervisorParams,
    passed: Option<Passed>,
    energy_on: Option<EnergyMode>,
    latched: Option<Violation>,
    trips: usize,
    energy_off_error: Option<DeviceError>,
    /// The last check's joint reading and its stamp (none after a trajectory of the arm's own).
    last_measured: Option<(f64, Vec<f64>)>,
}

impl<A: Arm, E: EnergySwitch, K: Clock> Supervisor<A, E, K> {
    /// Wraps the devices and switches energy off. `model` predicts the tip motion of joint
    /// goals (the nominal model is good enough for a step); `g_rc` is the registration (only
    /// its rotation is used: it turns the model's steps into the camera frame).
    pub fn new(
        arm: A,
        mut energy: E,
        clock: K,
        model: PoeModel,
        g_rc: &Pose,
        params: SupervisorParams,
    ) -> Result<Self, ControlError> {
        if model.dof() != arm.dof() {
            return Err(ControlError::JointCount {
                field: format!("arm model for {}", arm.name()),
                expected: arm.dof(),
                got: model.dof(),
            });
        }
        params.validate(arm.dof())?;
        g_rc.validate("g_rc", 1e-6).map_err(|source| ControlError::BadPose {
            field: "g_rc".into(),
            source,
        })?;
        energy.set(None)?;
        Ok(Self {
            arm,
            energy,
            clock,
            model,
            r_cr: g_rc.rotation.transpose(),
            params,
            passed: None,
            energy_on: None,
            latched: None,
            trips: 0,
            energy_off_error: None,
            last_measured: None,
        })
    }

    pub fn params(&self) -> &SupervisorParams {
        &self.params
    }

    /// A new registration (e.g. after re-registering the camera to the arm).
    pub fn set_registration(&mut self, g_rc: &Pose) -> Result<(), ControlError> {
        g_rc.validate("g_rc", 1e-6).map_err(|source| ControlError::BadPose {
            field: "g_rc".into(),
            source,
        })?;
        self.r_cr = g_rc.rotation.transpose();
        Ok(())
    }

    /// The first violation since the last [`Supervisor::acknowledge`]: the abort reason.
    pub fn latched(&self) -> Option<&Violation> {
        self.latched.as_ref()
    }

    /// Clears the latch and returns what it held (nothing happens when nothing is latched).
    /// Energy stays off; motion and energy need a new passing check.
    pub fn acknowledge(&mut self) -> Option<Violation> {
        let latched = self.latched.take();
        if latched.is_some() {
            self.passed = None;
        }
        latched
    }

    /// The energy mode the supervisor switched on and has not switched off.
    pub fn energy_on(&self) -> Option<EnergyMode> {
        self.energy_on
    }

    /// How many times the supervisor tripped.
    pub fn trips(&self) -> usize {
        self.trips
    }

    /// The error of the last failed attempt to switch energy off while tripping, if any:
    /// the one case the supervisor cannot make safe by itself.
    pub fn energy_off_error(&self) -> Option<&DeviceError> {
        self.energy_off_error.as_ref()
    }

    /// Trips on the loop's own behalf (IK failed, the tip was lost, the user pressed Ctrl-C):
    /// energy off, the arm holds, the reason latched as any violation.
    pub fn abort(&mut self, reason: impl Into<String>) {
        self.trip(Violation::Aborted { reason: reason.into() });
    }

    /// One cycle's check: reads the arm, applies every rule, trips on a violation.
    pub fn check(&mut self, inputs: &CycleInputs) -> Verdict {
        let now_s = self.clock.now_s();
        self.passed = None;
        let passed = match self.evaluate(now_s, inputs) {
            Ok(passed) => passed,
            Err(violation) => {
                self.trip(violation.clone());
                return Verdict::Abort(violation);
            }
        };
        if let Some(latched) = &self.latched {
            return Verdict::Abort(latched.clone());
        }
        if let (Some(block), Some(_)) = (&passed.energy_block, self.energy_on) {
            let violation = block.clone();
            self.trip(violation.clone());
            return Verdict::Abort(violation);
        }
        let verdict = match &passed.energy_block {
            None => Verdict::Clear,
            Some(block) => Verdict::EnergyRefused(block.clone()),
        };
        self.passed = Some(passed);
        verdict
    }

    fn evaluate(&mut self, now_s: f64, inputs: &CycleInputs) -> Result<Passed, Violation> {
        let p = &self.params;
        for (field, value) in [
            ("camera_stamp_s", inputs.camera_stamp_s),
            ("perception_stamp_s", inputs.perception_stamp_s),
            ("perception_confidence", inputs.perception_confidence),
            ("tip_confidence", inputs.tip_confidence),
            ("tip_c.x", inputs.tip_c.x),
            ("tip_c.y", inputs.tip_c.y),
            ("tip_c.z", inputs.tip_c.z),
        ] {
            if !value.is_finite() {
                return Err(Violation::BadInput {
                    field: field.into(),
                    value,
                });
            }
        }
        fresh(
            Input::Camera,
            now_s,
            inputs.camera_stamp_s,
            p.max_camera_age_s,
            p.max_clock_skew_s,
        )?;
        fresh(
            Input::Perception,
            now_s,
            inputs.perception_stamp_s,
            p.max_perception_age_s,
            p.max_clock_skew_s,
        )?;

        let measured = read_arm("measured_js", self.arm.measured_js())?;
        check_joints("measured_js", &measured, self.arm.dof())?;
        fresh(
            Input::ArmState,
            now_s,
            measured.stamp_s,
            p.max_arm_state_age_s,
            p.max_clock_skew_s,
        )?;
        let last = self
            .last_measured
            .replace((measured.stamp_s, measured.position.clone()));
        if let Some((stamp_s, q)) = last {
            let dt_s = (measured.stamp_s - stamp_s).max(0.0);
            let moved_m = (self.model.fk(&measured.position).translation - self.model.fk(&q).translation).norm();
            let limit_m = p.max_cartesian_step_m + p.max_tip_speed_m_s * dt_s;
            if moved_m.is_nan() || moved_m > limit_m {
                return Err(Violation::ArmJump { moved_m, dt_s, limit_m });
            }
        }
        let state: OperatingState = read_arm("operating_state", self.arm.operating_state())?;
        if state.state == CrtkState::Fault {
            return Err(Violation::ArmFault);
        }
        if !state.accepts_motion() {
            return Err(Violation::ArmNotEnabled {
                state: state.state,
                homed: state.is_homed,
            });
        }
        let setpoint = read_arm("setpoint_js", self.arm.setpoint_js())?;
        check_joints("setpoint_js", &setpoint, self.arm.dof())?;
        for (joint, ((m, s), limit)) in measured
            .position
            .iter()
            .zip(&setpoint.position)
            .zip(&p.max_tracking_error)
            .enumerate()
        {
            if (m - s).abs() > *limit {
                return Err(Violation::TrackingError {
                    joint,
                    measured: *m,
                    setpoint: *s,
                    limit: *limit,
                });
            }
        }

        for (estimate, value, min) in [
            (
                Estimate::Perception,
                inputs.perception_confidence,
                p.min_perception_confidence,
            ),
            (Estimate::Tip, inputs.tip_confidence, p.min_tip_confidence),
        ] {
            if value < min {
                return Err(Violation::LowConfidence { estimate, value, min });
            }
        }
        let tip_c = inputs.tip_c;
        if !p.workspace_c.contains(&tip_c) {
            return Err(Violation::OutsideWorkspace {
                point: WorkspacePoint::MeasuredTip,
                xyz_c: tip_c.into(),
            });
        }

        if let Some(reason) = self.energy.fault() {
            return Err(Violation::EnergySwitch { message: reason });
        }
        match self.energy.state() {
            Err(e) => return Err(Violation::EnergySwitch { message: e.to_string() }),
            Ok(Some(mode)) if self.energy_on != Some(mode) => {
                return Err(Violation::EnergySwitch {
                    message: format!("{mode:?} is on without the supervisor's command"),
                })
            }
            // Off on its own (e.g. the firmware's timeout): safe; remember it.
            Ok(None) => self.energy_on = None,
            Ok(Some(_)) => {}
        }

        let energy_block = match &inputs.segment_c {
            None => Some(Violation::NoPathSegment),
            Some([a, b]) => {
                let distance_m = distance_to_segment(&tip_c, a, b);
                // A NaN segment is refused too.
                (distance_m.is_nan() || distance_m > p.path_tolerance_m).then_some(Violation::OffPath {
                    distance_m,
                    tolerance_m: p.path_tolerance_m,
                })
            }
        };
        Ok(Passed {
            at_s: now_s,
            q_measured: measured.position,
            tip_c,
            energy_block,
        })
    }

    /// Energy off first (it must not wait for the arm), then the arm holds; latches.
    fn trip(&mut self, violation: Violation) {
        if let Err(e) = self.energy.set(None) {
            self.energy_off_error = Some(e);
        }
        self.energy_on = None;
        // An arm that cannot hold (disabled, in fault, unreachable) is not moving by itself.
        let _ = self.arm.hold();
        self.passed = None;
        self.trips += 1;
        if self.latched.is_none() {
            self.latched = Some(violation);
        }
    }

    fn refusal(&self, violation: &Violation) -> DeviceError {
        DeviceError::Fault {
            device: format!("supervisor of {}", self.arm.name()),
            reason: violation.to_string(),
        }
    }

    /// Trips with `violation` and returns it as the command's error.
    fn refuse_and_trip(&mut self, violation: Violation) -> DeviceError {
        let error = self.refusal(&violation);
        self.trip(violation);
        error
    }

    /// The passing check this cycle's command acts on. An overdue one trips (energy may be
    /// on); none at all (before the first check, after a trip or an arm motion) refuses.
    fn current_check(&mut self) -> Result<Passed, DeviceError> {
        if let Some(latched) = &self.latched {
            return Err(self.refusal(latched));
        }
        let now_s = self.clock.now_s();
        let limit_s = self.params.max_check_age_s;
        match &self.passed {
            Some(passed) if now_s - passed.at_s <= limit_s => Ok(passed.clone()),
            Some(passed) => {
                let age_s = now_s - passed.at_s;
                Err(self.refuse_and_trip(Violation::CheckOverdue { age_s, limit_s }))
            }
            // Nothing is on and nothing was commanded since: refusing is enough.
            None => Err(self.refusal(&Violation::NoCheck)),
        }
    }

    /// The bounds on one servo goal from the measured joints of this cycle's check.
    fn check_servo_goal(&self, passed: &Passed, goal: &[f64]) -> Result<(), Violation> {
        check_joint_goal(self.arm.name(), &[], self.arm.dof(), goal)
            .map_err(|e| Violation::BadCommand { message: e.to_string() })?;
        for (joint, ((g, q), limit)) in goal
            .iter()
            .zip(&passed.q_measured)
            .zip(&self.params.max_joint_step)
            .enumerate()
        {
            let step = (g - q).abs();
            if step > *limit {
                return Err(Violation::JointStep {
                    joint,
                    step,
                    limit: *limit,
                });
            }
        }
        let step_r = self.model.fk(goal).translation - self.model.fk(&passed.q_measured).translation;
        let step_m = step_r.norm();
        if step_m.is_nan() || step_m > self.params.max_cartesian_step_m {
            return Err(Violation::CartesianStep {
                step_m,
                limit_m: self.params.max_cartesian_step_m,
            });
        }
        let goal_c = passed.tip_c + self.r_cr * step_r;
        if !self.params.workspace_c.contains(&goal_c) {
            return Err(Violation::OutsideWorkspace {
                point: WorkspacePoint::Goal,
                xyz_c: goal_c.into(),
            });
        }
        Ok(())
    }

    fn refuse_while_energised(&self, action: &str) -> Result<(), DeviceError> {
        match self.energy_on {
            Some(mode) => Err(DeviceError::Fault {
                device: format!("supervisor of {}", self.arm.name()),
                reason: format!("{action} refused while {mode:?} energy is on; switch it off first"),
            }),
            None => Ok(()),
        }
    }
}

impl<A: Arm, E: EnergySwitch, K: Clock> Drop for Supervisor<A, E, K> {
    fn drop(&mut self) {
        // Off is the safe state; nothing is left to report an error to.
        let _ = self.energy.set(None);
    }
}

fn fresh(input: Input, now_s: f64, stamp_s: f64, max_age_s: f64, max_skew_s: f64) -> Result<(), Violation> {
    let age_s = now_s - stamp_s;
    if age_s.is_nan() || age_s > max_age_s {
        return Err(Violation::Stale {
            input,
            age_s,
            max_age_s,
        });
    }
    if age_s < -max_skew_s {
        return Err(Violation::StampAhead {
            input,
            ahead_s: -age_s,
            max_skew_s,
        });
    }
    Ok(())
}

fn read_arm<T>(action: &str, read: Result<T, DeviceError>) -> Result<T, Violation> {
    read.map_err(|e| Violation::ArmLink {
        action: action.into(),
        message: e.to_string(),
    })
}

fn check_joints(action: &str, js: &JointState, dof: usize) -> Result<(), Violation> {
    if js.position.len() != dof {
        return Err(Violation::ArmLink {
            action: action.into(),
            message: format!("{} joint values for {dof} joints", js.position.len()),
        });
    }
    if !js.stamp_s.is_finite() {
        return Err(Violation::BadInput {
            field: format!("{action}.stamp_s"),
            value: js.stamp_s,
        });
    }
    if let Some((i, v)) = js.position.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(Violation::BadInput {
            field: format!("{action}.position[{i}]"),
            value: *v,
        });
    }
    Ok(())
}

impl<A: Arm, E: EnergySwitch, K: Clock> Arm for Supervisor<A, E, K> {
    fn name(&self) -> &str {
        self.arm.name()
    }

    fn dof(&self) -> usize {
        self.arm.dof()
    }

    fn measured_js(&mut self) -> Result<JointState, DeviceError> {
        self.arm.measured_js()
    }

    fn setpoint_js(&mut self) -> Result<JointState, DeviceError> {
        self.arm.setpoint_js()
    }

    /// Sent only after a passing check of this cycle and within the step and workspace
    /// bounds; anything else trips the supervisor.
    fn servo_jp(&mut self, goal: &[f64]) -> Result<(), DeviceError> {
        let passed = self.current_check()?;
        if let Err(violation) = self.check_servo_goal(&passed, goal) {
            return Err(self.refuse_and_trip(violation));
        }
        if let Err(e) = self.arm.servo_jp(goal) {
            self.trip(Violation::ArmLink {
                action: "servo_jp".into(),
                message: e.to_string(),
            });
            return Err(e);
        }
        Ok(())
    }

    /// A velocity-limited trajectory of the arm's own (to a start pose, say): refused while
    /// latched or while energy is on; no step bounds.
    fn move_jp(&mut self, goal: &[f64]) -> Result<(), DeviceError> {
        if let Some(latched) = &self.latched {
            return Err(self.refusal(latched));
        }
        self.refuse_while_energised("move_jp")?;
        self.passed = None;
        self.last_measured = None;
        self.arm.move_jp(goal)
    }

    fn operating_state(&mut self) -> Result<OperatingState, DeviceError> {
        self.arm.operating_state()
    }

    fn enable(&mut self) -> Result<(), DeviceError> {
        self.arm.enable()
    }

    /// Switches energy off, then powers the arm off.
    fn disable(&mut self) -> Result<(), DeviceError> {
        let off = self.energy.set(None);
        self.energy_on = None;
        self.passed = None;
        let disabled = self.arm.disable();
        off.and(disabled)
    }

    fn home(&mut self) -> Result<(), DeviceError> {
        self.refuse_while_energised("home")?;
        self.passed = None;
        self.arm.home()
    }

    fn hold(&mut self) -> Result<(), DeviceError> {
        self.arm.hold()
    }
}

impl<A: Arm, E: EnergySwitch, K: Clock> EnergySwitch for Supervisor<A, E, K> {
    fn name(&self) -> &str {
        self.energy.name()
    }

    /// Off always goes through. On only after a passing check of this cycle, path rules
    /// included; a refusal for a path rule does not trip (energy is off already).
    fn set(&mut self, mode: Option<EnergyMode>) -> Result<(), DeviceError> {
        let Some(mode) = mode else {
            let off = self.energy.set(None);
            self.energy_on = None;
            if let Err(e) = &off {
                self.trip(Violation::EnergySwitch {
                    message: format!("switching off failed: {e}"),
                });
            }
            return off;
        };
        let passed = self.current_check()?;
        if let Some(block) = &passed.energy_block {
            return Err(self.refusal(block));
        }
        match self.energy.set(Some(mode)) {
            Ok(()) => {
                self.energy_on = Some(mode);
                Ok(())
            }
            Err(e) => {
                self.trip(Violation::EnergySwitch {
                    message: format!("switching {mode:?} on failed: {e}"),
                });
                Err(e)
            }
        }
    }

    fn state(&mut self) -> Result<Option<EnergyMode>, DeviceError> {
        self.energy.state()
    }

    /// The latched violation while tripped (energy is refused), else the switch's own fault.
    fn fault(&mut self) -> Option<String> {
        match &self.latched {
            Some(v) => Some(format!("supervisor tripped: {v}")),
            None => self.energy.fault(),
        }
    }
}
