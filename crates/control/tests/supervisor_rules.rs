//! Every supervisor rule firing (energy off in the same call, the arm told to hold, the
//! reason latched), the happy path, and a property test that no sequence of inputs leaves
//! energy on while a rule fails. Devices are fakes whose every state the test sets.

use std::cell::RefCell;
use std::rc::Rc;

use control::supervisor::{Estimate, Input, WorkspacePoint};
use control::{CycleInputs, Supervisor, SupervisorParams, Verdict, Violation, WorkspaceBox};
use devices::{Arm, Clock, CrtkState, DeviceError, EnergyMode, EnergySwitch, JointState, OperatingState, SimClock};
use geometry::Pose;
use kinematics::{psm_nominal, PoeModel, PsmTool};
use nalgebra::Vector3;
use proptest::prelude::*;

const Q: [f64; 6] = [0.1, -0.15, 0.13, 0.3, 0.1, -0.1];
const ON: Option<EnergyMode> = Some(EnergyMode::Monopolar);

#[derive(Debug)]
struct ArmState {
    q: Vec<f64>,
    setpoint_offset: Vec<f64>,
    state: OperatingState,
    /// The arm state's stamp is this much older than the clock.
    stamp_age_s: f64,
    link_down: bool,
    holds: usize,
    servo_goals: Vec<Vec<f64>>,
}

#[derive(Clone, Debug)]
struct FakeArm(Rc<RefCell<ArmState>>, SimClock);

impl FakeArm {
    fn new(clock: SimClock) -> FakeArm {
        FakeArm(
            Rc::new(RefCell::new(ArmState {
                q: Q.to_vec(),
                setpoint_offset: vec![0.0; 6],
                state: OperatingState {
                    state: CrtkState::Enabled,
                    is_homed: true,
                    is_busy: false,
                },
                stamp_age_s: 0.001,
                link_down: false,
                holds: 0,
                servo_goals: vec![],
            })),
            clock,
        )
    }

    fn js(&self, offset: bool) -> Result<JointState, DeviceError> {
        let s = self.0.borrow();
        if s.link_down {
            return Err(DeviceError::Link {
                device: "fake".into(),
                message: "no messages for 1 s".into(),
            });
        }
        let position =
            s.q.iter()
                .zip(&s.setpoint_offset)
                .map(|(q, o)| if offset { q + o } else { *q })
                .collect();
        Ok(JointState {
            stamp_s: self.1.now_s() - s.stamp_age_s,
            position,
            velocity: vec![0.0; 6],
        })
    }

    fn holds(&self) -> usize {
        self.0.borrow().holds
    }
}

impl Arm for FakeArm {
    fn name(&self) -> &str {
        "fake PSM"
    }
    fn dof(&self) -> usize {
        6
    }
    fn measured_js(&mut self) -> Result<JointState, DeviceError> {
        self.js(false)
    }
    fn setpoint_js(&mut self) -> Result<JointState, DeviceError> {
        self.js(true)
    }
    fn servo_jp(&mut self, goal: &[f64]) -> Result<(), DeviceError> {
        self.0.borrow_mut().servo_goals.push(goal.to_vec());
        Ok(())
    }
    fn move_jp(&mut self, goal: &[f64]) -> Result<(), DeviceError> {
        self.servo_jp(goal)
    }
    fn operating_state(&mut self) -> Result<OperatingState, DeviceError> {
        Ok(self.0.borrow().state)
    }
    fn enable(&mut self) -> Result<(), DeviceError> {
        self.0.borrow_mut().state.state = CrtkState::Enabled;
        Ok(())
    }
    fn disable(&mut self) -> Result<(), DeviceError> {
        self.0.borrow_mut().state.state = CrtkState::Disabled;
        Ok(())
    }
    fn home(&mut self) -> Result<(), DeviceError> {
        self.0.borrow_mut().state.is_homed = true;
        Ok(())
    }
    fn hold(&mut self) -> Result<(), DeviceError> {
        self.0.borrow_mut().holds += 1;
        Ok(())
    }
}

#[derive(Debug, Default)]
struct EnergyState {
    on: Option<EnergyMode>,
    fault: Option<String>,
    refuse_on: bool,
}

#[derive(Clone, Debug, Default)]
struct FakeEnergy(Rc<RefCell<EnergyState>>);

impl FakeEnergy {
    fn on(&self) -> Option<EnergyMode> {
        self.0.borrow().on
    }
}

impl EnergySwitch for FakeEnergy {
    fn name(&self) -> &str {
        "fake energy"
    }
    fn set(&mut self, mode: Option<EnergyMode>) -> Result<(), DeviceError> {
        let mut s = self.0.borrow_mut();
        if mode.is_some() && (s.refuse_on || s.fault.is_some()) {
            return Err(DeviceError::Link {
                device: "fake energy".into(),
                message: "no reply".into(),
            });
        }
        s.on = mode;
        Ok(())
    }
    fn state(&mut self) -> Result<Option<EnergyMode>, DeviceError> {
        Ok(self.0.borrow().on)
    }
    fn fault(&mut self) -> Option<String> {
        self.0.borrow().fault.clone()
    }
}

fn model() -> PoeModel {
    psm_nominal(PsmTool::Hook).to_poe()
}

/// The tip 80 mm in front of the camera, on a segment along x.
fn tip_c() -> Vector3<f64> {
    Vector3::new(0.001, -0.002, 0.08)
}

fn segment_c() -> [Vector3<f64>; 2] {
    [
        tip_c() - Vector3::new(0.002, 0.0, 0.0),
        tip_c() + Vector3::new(0.002, 0.0, 0.0),
    ]
}

type Sup = Supervisor<FakeArm, FakeEnergy, SimClock>;

struct Rig {
    sup: Sup,
    arm: FakeArm,
    energy: FakeEnergy,
    clock: SimClock,
}

impl Rig {
    fn with(params: SupervisorParams) -> Rig {
        let clock = SimClock::new();
        clock.advance(10.0);
        let arm = FakeArm::new(clock.clone());
        let energy = FakeEnergy::default();
        energy.0.borrow_mut().on = ON; // left on by someone: the supervisor starts by switching off
        let sup = Supervisor::new(
            arm.clone(),
            energy.clone(),
            clock.clone(),
            model(),
            &Pose::identity(),
            params,
        )
        .unwrap();
        assert_eq!(energy.on(), None, "off from the start");
        Rig {
            sup,
            arm,
            energy,
            clock,
        }
    }

    fn new() -> Rig {
        Rig::with(SupervisorParams::default())
    }

    fn inputs(&self) -> CycleInputs {
        let now = self.clock.now_s();
        CycleInputs {
            camera_stamp_s: now - 0.03,
            perception_stamp_s: now - 0.03,
            perception_confidence: 0.9,
            tip_c: tip_c(),
            tip_confidence: 0.9,
            segment_c: Some(segment_c()),
        }
    }

    /// A passing cycle with energy switched on.
    fn energised() -> Rig {
        let mut rig = Rig::new();
        rig.clock.advance(0.05);
        assert_eq!(rig.sup.check(&rig.inputs()), Verdict::Clear);
        rig.sup.set(ON).unwrap();
        assert_eq!(rig.energy.on(), ON);
        rig
    }

    /// The rule fired: energy off, one hold, the reason latched and refused afterwards.
    fn assert_tripped(&mut self, want: impl Fn(&Violation) -> bool) -> Violation {
        let latched = self.sup.latched().cloned().expect("latched");
        assert!(want(&latched), "wrong reason: {latched}");
        println!("tripped: {latched}");
        assert_eq!(self.energy.on(), None, "energy off in the same call");
        assert_eq!(self.sup.energy_on(), None);
        assert_eq!(self.arm.holds(), 1, "the arm told to hold once");
        let refused = self.sup.set(ON).unwrap_err();
        assert!(refused.to_string().contains(&latched.to_string()), "{refused}");
        assert_eq!(self.energy.on(), None);
        let goals = self.arm.0.borrow().servo_goals.len();
        assert!(self.sup.servo_jp(&Q).is_err(), "motion refused while latched");
        assert_eq!(self.arm.0.borrow().servo_goals.len(), goals);
        assert!(EnergySwitch::fault(&mut self.sup).is_some());
        latched
    }

    /// Checks `inputs` and expects a trip of the kind `want` names.
    fn trips_on(mut self, inputs: CycleInputs, want: impl Fn(&Violation) -> bool) -> Violation {
        let verdict = self.sup.check(&inputs);
        assert!(matches!(verdict, Verdict::Abort(_)), "{verdict:?}");
        self.assert_tripped(want)
    }
}

#[test]
fn happy_path_energy_stays_on_while_on_the_path() {
    let mut rig = Rig::energised();
    for k in 0..20 {
        rig.clock.advance(0.05);
        let mut inputs = rig.inputs();
        inputs.tip_c += Vector3::new(0.0001 * k as f64 - 0.001, 0.0009, 0.0); // 0.9 mm off: within 1 mm
        assert_eq!(rig.sup.check(&inputs), Verdict::Clear);
        let mut goal = Q;
        goal[0] += 0.002;
        rig.sup.servo_jp(&goal).unwrap();
        rig.sup.set(ON).unwrap();
        assert_eq!(rig.energy.on(), ON);
    }
    assert_eq!(rig.arm.holds(), 0);
    assert_eq!(rig.arm.0.borrow().servo_goals.len(), 20);
    assert_eq!(rig.sup.trips(), 0);
    rig.sup.set(None).unwrap();
    assert_eq!(rig.energy.on(), None);
}

#[test]
fn stale_camera_frame() {
    let rig = Rig::energised();
    let mut inputs = rig.inputs();
    inputs.camera_stamp_s -= 0.3;
    rig.trips_on(inputs, |v| {
        matches!(
            v,
            Violation::Stale {
                input: Input::Camera,
                ..
            }
        )
    });
}

#[test]
fn stale_perception() {
    let rig = Rig::energised();
    let mut inputs = rig.inputs();
    inputs.perception_stamp_s -= 0.3;
    let v = rig.trips_on(inputs, |v| {
        matches!(
            v,
            Violation::Stale {
                input: Input::Perception,
                ..
            }
        )
    });
    assert!(v.to_string().contains("perception result is 0.330 s old"), "{v}");
}

#[test]
fn stale_arm_state() {
    let rig = Rig::energised();
    rig.arm.0.borrow_mut().stamp_age_s = 0.2;
    let inputs = rig.inputs();
    rig.trips_on(inputs, |v| {
        matches!(
            v,
            Violation::Stale {
                input: Input::ArmState,
                ..
            }
        )
    });
}

#[test]
fn stamp_from_the_future() {
    let rig = Rig::energised();
    let mut inputs = rig.inputs();
    inputs.camera_stamp_s = rig.clock.now_s() + 0.5;
    rig.trips_on(inputs, |v| {
        matches!(
            v,
            Violation::StampAhead {
                input: Input::Camera,
                ..
            }
        )
    });
}

#[test]
fn low_perception_confidence() {
    let rig = Rig::energised();
    let mut inputs = rig.inputs();
    inputs.perception_confidence = 0.2;
    rig.trips_on(inputs, |v| {
        matches!(
            v,
            Violation::LowConfidence {
                estimate: Estimate::Perception,
                ..
            }
        )
    });
}

#[test]
fn low_tip_confidence() {
    let rig = Rig::energised();
    let mut inputs = rig.inputs();
    inputs.tip_confidence = 0.0;
    rig.trips_on(inputs, |v| {
        matches!(
            v,
            Violation::LowConfidence {
                estimate: Estimate::Tip,
                ..
            }
        )
    });
}

#[test]
fn non_finite_input() {
    let rig = Rig::energised();
    let mut inputs = rig.inputs();
    inputs.tip_c.y = f64::NAN;
    rig.trips_on(
        inputs,
        |v| matches!(v, Violation::BadInput { field, .. } if field == "tip_c.y"),
    );
}

#[test]
fn arm_link_lost() {
    let rig = Rig::energised();
    rig.arm.0.borrow_mut().link_down = true;
    let inputs = rig.inputs();
    rig.trips_on(
        inputs,
        |v| matches!(v, Violation::ArmLink { action, .. } if action == "measured_js"),
    );
}

#[test]
fn arm_not_enabled() {
    let rig = Rig::energised();
    rig.arm.0.borrow_mut().state.state = CrtkState::Paused;
    let inputs = rig.inputs();
    rig.trips_on(inputs, |v| {
        matches!(
            v,
            Violation::ArmNotEnabled {
                state: CrtkState::Paused,
                homed: true
            }
        )
    });
    let rig = Rig::energised();
    rig.arm.0.borrow_mut().state.is_homed = false;
    let inputs = rig.inputs();
    rig.trips_on(inputs, |v| matches!(v, Violation::ArmNotEnabled { homed: false, .. }));
}

#[test]
fn arm_in_fault() {
    let rig = Rig::energised();
    rig.arm.0.borrow_mut().state.state = CrtkState::Fault;
    let inputs = rig.inputs();
    rig.trips_on(inputs, |v| matches!(v, Violation::ArmFault));
}

#[test]
fn arm_not_tracking() {
    let rig = Rig::energised();
    rig.arm.0.borrow_mut().setpoint_offset[2] = 0.006; // insertion, limit 5 mm
    let inputs = rig.inputs();
    rig.trips_on(inputs, |v| matches!(v, Violation::TrackingError { joint: 2, .. }));
}

#[test]
fn arm_reading_jumps() {
    let mut rig = Rig::energised();
    // 0.4 mm of insertion in a cycle: a servo step.
    rig.clock.advance(0.067);
    rig.arm.0.borrow_mut().q[2] += 0.0004;
    assert_eq!(rig.sup.check(&rig.inputs()), Verdict::Clear);
    // 3 mm in the next: the encoder slipped.
    rig.clock.advance(0.067);
    rig.arm.0.borrow_mut().q[2] += 0.003;
    let inputs = rig.inputs();
    let v = rig.trips_on(inputs, |v| matches!(v, Violation::ArmJump { .. }));
    assert!(v.to_string().contains("encoder"), "{v}");
}

#[test]
fn measured_tip_outside_the_workspace() {
    let rig = Rig::energised();
    let mut inputs = rig.inputs();
    inputs.tip_c = Vector3::new(0.0, 0.0, 0.01); // closer than 20 mm to the lens
    let v = rig.trips_on(inputs, |v| {
        matches!(
            v,
            Violation::OutsideWorkspace {
                point: WorkspacePoint::MeasuredTip,
                ..
            }
        )
    });
    assert!(v.to_string().contains("(0.0, 0.0, 10.0) mm"), "{v}");
}

#[test]
fn tip_off_the_path_with_energy_on() {
    let rig = Rig::energised();
    let mut inputs = rig.inputs();
    inputs.tip_c.y += 0.0011;
    let v = rig.trips_on(inputs, |v| matches!(v, Violation::OffPath { .. }));
    assert!(
        v.to_string()
            .contains("1.100 mm off the path segment (tolerance 1.000 mm)"),
        "{v}"
    );
}

#[test]
fn no_path_segment_with_energy_on() {
    let rig = Rig::energised();
    let mut inputs = rig.inputs();
    inputs.segment_c = None;
    rig.trips_on(inputs, |v| matches!(v, Violation::NoPathSegment));
}

#[test]
fn off_the_path_with_energy_off_refuses_energy_but_lets_the_arm_move() {
    let mut rig = Rig::new();
    let mut inputs = rig.inputs();
    inputs.tip_c.y += 0.003;
    let verdict = rig.sup.check(&inputs);
    assert!(
        matches!(verdict, Verdict::EnergyRefused(Violation::OffPath { .. })),
        "{verdict:?}"
    );
    assert!(verdict.may_move() && !verdict.may_energise());
    let err = rig.sup.set(ON).unwrap_err();
    assert!(err.to_string().contains("off the path"), "{err}");
    assert_eq!(rig.energy.on(), None);
    rig.sup.servo_jp(&Q).unwrap();
    assert_eq!(rig.arm.holds(), 0);
    assert!(rig.sup.latched().is_none(), "a refusal is not a trip");
    // Back on the path: energy allowed.
    rig.clock.advance(0.05);
    assert_eq!(rig.sup.check(&rig.inputs()), Verdict::Clear);
    rig.sup.set(ON).unwrap();
    assert_eq!(rig.energy.on(), ON);
}

#[test]
fn joint_step_over_bound() {
    let mut rig = Rig::energised();
    let mut goal = Q;
    goal[1] += 0.03; // limit 0.02 rad
    let err = rig.sup.servo_jp(&goal).unwrap_err();
    assert!(err.to_string().contains("joint 1 would step 0.03000"), "{err}");
    rig.assert_tripped(|v| matches!(v, Violation::JointStep { joint: 1, .. }));
    assert!(rig.arm.0.borrow().servo_goals.is_empty(), "never sent");
}

#[test]
fn malformed_goal() {
    let mut rig = Rig::energised();
    assert!(rig.sup.servo_jp(&Q[..5]).is_err());
    let v = rig.assert_tripped(|v| matches!(v, Violation::BadCommand { .. }));
    assert!(v.to_string().contains("expected 6 joint values, got 5"), "{v}");
    let mut rig = Rig::energised();
    let mut goal = Q;
    goal[4] = f64::NAN;
    assert!(rig.sup.servo_jp(&goal).is_err());
    rig.assert_tripped(|v| matches!(v, Violation::BadCommand { message } if message.contains("joint 4")));
}

#[test]
fn cartesian_step_over_bound() {
    let mut rig = Rig::energised();
    let mut goal = Q;
    goal[2] += 0.0015; // 1.5 mm of insertion: within the joint bound (2 mm), over the tip's (1 mm)
    assert!(rig.sup.servo_jp(&goal).is_err());
    let v = rig.assert_tripped(|v| matches!(v, Violation::CartesianStep { .. }));
    assert!(v.to_string().contains("1.500 mm in one cycle (limit 1.000 mm)"), "{v}");
}

#[test]
fn goal_outside_the_workspace() {
    let t = tip_c();
    let params = SupervisorParams {
        workspace_c: WorkspaceBox {
            min_m: [t.x - 0.0003, t.y - 0.0003, t.z - 0.0003],
            max_m: [t.x + 0.0003, t.y + 0.0003, t.z + 0.0003],
        },
        ..Default::default()
    };
    let mut rig = Rig::with(params);
    assert_eq!(rig.sup.check(&rig.inputs()), Verdict::Clear);
    rig.sup.set(ON).unwrap();
    let mut goal = Q;
    goal[2] += 0.0008; // the tip 0.8 mm along the shaft: out of the 0.3 mm box
    assert!(rig.sup.servo_jp(&goal).is_err());
    rig.assert_tripped(|v| {
        matches!(
            v,
            Violation::OutsideWorkspace {
                point: WorkspacePoint::Goal,
                ..
            }
        )
    });
}

#[test]
fn energy_switch_in_fault() {
    let rig = Rig::energised();
    rig.energy.0.borrow_mut().fault = Some("generator reports an open circuit".into());
    let inputs = rig.inputs();
    rig.trips_on(
        inputs,
        |v| matches!(v, Violation::EnergySwitch { message } if message.contains("open circuit")),
    );
}

#[test]
fn energy_on_without_the_supervisors_command() {
    let mut rig = Rig::new();
    rig.energy.0.borrow_mut().on = Some(EnergyMode::Bipolar);
    let inputs = rig.inputs();
    assert!(matches!(rig.sup.check(&inputs), Verdict::Abort(_)));
    rig.assert_tripped(|v| matches!(v, Violation::EnergySwitch { message } if message.contains("without")));
}

#[test]
fn switching_on_fails() {
    let mut rig = Rig::new();
    assert_eq!(rig.sup.check(&rig.inputs()), Verdict::Clear);
    rig.energy.0.borrow_mut().refuse_on = true;
    assert!(rig.sup.set(ON).is_err());
    rig.assert_tripped(|v| matches!(v, Violation::EnergySwitch { .. }));
}

#[test]
fn commands_after_the_cycle_are_overdue() {
    let mut rig = Rig::energised();
    rig.clock.advance(0.2); // the loop stalled: no check for 200 ms
    let err = rig.sup.servo_jp(&Q).unwrap_err();
    assert!(err.to_string().contains("0.200 s old"), "{err}");
    rig.assert_tripped(|v| matches!(v, Violation::CheckOverdue { .. }));

    let mut rig = Rig::energised();
    rig.clock.advance(0.2);
    assert!(rig.sup.set(ON).is_err());
    rig.assert_tripped(|v| matches!(v, Violation::CheckOverdue { .. }));
}

#[test]
fn commands_need_a_passing_check() {
    let mut rig = Rig::new();
    let err = rig.sup.servo_jp(&Q).unwrap_err();
    assert!(err.to_string().contains("no passing supervisor check"), "{err}");
    assert!(rig.sup.set(ON).is_err());
    assert_eq!(rig.energy.on(), None);
    assert!(rig.arm.0.borrow().servo_goals.is_empty());
    assert!(rig.sup.latched().is_none(), "refused, nothing to trip");
    // After a motion of the arm's own the last check no longer describes it.
    assert_eq!(rig.sup.check(&rig.inputs()), Verdict::Clear);
    rig.sup.move_jp(&Q).unwrap();
    assert!(rig.sup.servo_jp(&Q).is_err());
    assert!(rig.sup.set(ON).is_err());
}

#[test]
fn the_loop_can_abort() {
    let mut rig = Rig::energised();
    rig.sup.abort("IK failed");
    rig.assert_tripped(|v| matches!(v, Violation::Aborted { reason } if reason == "IK failed"));
}

#[test]
fn the_latch_holds_the_first_reason_until_acknowledged() {
    let mut rig = Rig::energised();
    let mut inputs = rig.inputs();
    inputs.tip_confidence = 0.1;
    assert!(matches!(rig.sup.check(&inputs), Verdict::Abort(_)));
    // Good inputs do not clear the latch; a new fault does not replace the reason.
    rig.clock.advance(0.05);
    let verdict = rig.sup.check(&rig.inputs());
    assert!(
        matches!(verdict, Verdict::Abort(Violation::LowConfidence { .. })),
        "{verdict:?}"
    );
    rig.arm.0.borrow_mut().state.state = CrtkState::Fault;
    rig.sup.check(&rig.inputs());
    assert!(matches!(rig.sup.latched(), Some(Violation::LowConfidence { .. })));
    rig.arm.0.borrow_mut().state.state = CrtkState::Enabled;
    assert!(matches!(rig.sup.acknowledge(), Some(Violation::LowConfidence { .. })));
    assert!(rig.sup.set(ON).is_err(), "acknowledging alone does not allow energy");
    rig.clock.advance(0.05);
    assert_eq!(rig.sup.check(&rig.inputs()), Verdict::Clear);
    rig.sup.set(ON).unwrap();
    assert_eq!(rig.energy.on(), ON);
}

#[test]
fn motion_verbs_with_energy_on_are_refused_and_disable_switches_off() {
    let mut rig = Rig::energised();
    assert!(rig.sup.move_jp(&Q).is_err());
    assert!(rig.sup.home().is_err());
    assert_eq!(rig.energy.on(), ON);
    rig.sup.disable().unwrap();
    assert_eq!(rig.energy.on(), None);
    assert_eq!(rig.arm.0.borrow().state.state, CrtkState::Disabled);
}

#[test]
fn dropping_the_supervisor_switches_energy_off() {
    let rig = Rig::energised();
    let energy = rig.energy.clone();
    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(move || {
        let _rig = rig;
        panic!("the loop panicked with energy on");
    }));
    assert!(result.is_err());
    assert_eq!(energy.on(), None);
}

#[test]
fn parameters_are_checked_and_read_with_defaults() {
    let clock = SimClock::new();
    let bad = |params: SupervisorParams| {
        Supervisor::new(
            FakeArm::new(clock.clone()),
            FakeEnergy::default(),
            clock.clone(),
            model(),
            &Pose::identity(),
            params,
        )
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default()
    };
    let e = bad(SupervisorParams {
        max_joint_step: vec![0.1; 4],
        ..Default::default()
    });
    assert!(e.contains("supervisor.max_joint_step") && e.contains("(6)"), "{e}");
    let e = bad(SupervisorParams {
        path_tolerance_m: 0.0,
        ..Default::default()
    });
    assert!(e.contains("supervisor.path_tolerance_m = 0"), "{e}");
    let e = bad(SupervisorParams {
        min_tip_confidence: 1.5,
        ..Default::default()
    });
    assert!(e.contains("min_tip_confidence = 1.5"), "{e}");

    let params: SupervisorParams = serde_json::from_str(r#"{"path_tolerance_m": 0.002}"#).unwrap();
    assert_eq!(params.path_tolerance_m, 0.002);
    assert_eq!(params.max_camera_age_s, SupervisorParams::default().max_camera_age_s);
    let err = serde_json::from_str::<SupervisorParams>(r#"{"path_tolerance": 0.002}"#).unwrap_err();
    assert!(err.to_string().contains("unknown field `path_tolerance`"), "{err}");
    let pbvs: control::PbvsParams = serde_json::from_str(r#"{"step_m": 0.001}"#).unwrap();
    assert_eq!((pbvs.step_m, pbvs.reach_tolerance_m), (0.001, 0.0005));
    assert!(serde_json::from_str::<control::PbvsParams>(r#"{"step_mm": 1}"#).is_err());
}

// ---- property: energy is never on while a rule fails ----

/// One cycle's state of the world, each value on a clear side of its limit.
#[derive(Clone, Debug)]
struct World {
    camera_age_s: f64,
    perception_age_s: f64,
    arm_age_s: f64,
    perception_confidence: f64,
    tip_confidence: f64,
    off_path_m: f64,
    segment: bool,
    arm: (CrtkState, bool),
    tracking: Option<(usize, f64)>,
    energy_fault: bool,
    arm_link_down: bool,
}

#[derive(Clone, Debug)]
enum Action {
    Advance(f64),
    Check(World),
    EnergyOn,
    EnergyOff,
    Servo([f64; 6]),
    Acknowledge,
}

fn world() -> impl Strategy<Value = World> {
    let good = (
        proptest::sample::select(vec![0.0, 0.03, 0.15]),
        proptest::sample::select(vec![0.0, 0.05, 0.2]),
        proptest::sample::select(vec![0.0, 0.02]),
        proptest::sample::select(vec![0.6, 0.95]),
        proptest::sample::select(vec![0.6, 0.95]),
        proptest::sample::select(vec![0.0, 0.0005, 0.0009]),
    )
        .prop_map(|t| World {
            camera_age_s: t.0,
            perception_age_s: t.1,
            arm_age_s: t.2,
            perception_confidence: t.3,
            tip_confidence: t.4,
            off_path_m: t.5,
            segment: true,
            arm: (CrtkState::Enabled, true),
            tracking: None,
            energy_fault: false,
            arm_link_down: false,
        });
    // Most cycles are clean; the others break one rule each (a sequence breaks several).
    let fault = prop_oneof![2 => Just(None), 1 => (0usize..12, 0usize..3).prop_map(Some)];
    (good, fault).prop_map(|(mut w, fault)| {
        if let Some((rule, pick)) = fault {
            let pick3 = |v: [f64; 3]| v[pick];
            match rule {
                0 => w.camera_age_s = pick3([0.3, 2.0, -0.05]),
                1 => w.perception_age_s = pick3([0.35, 1.0, -0.05]),
                2 => w.arm_age_s = pick3([0.1, 0.5, -0.02]),
                3 => w.perception_confidence = pick3([0.0, 0.1, 0.45]),
                4 => w.tip_confidence = pick3([0.0, 0.2, 0.45]),
                5 => w.off_path_m = pick3([0.0011, 0.002, 0.01]),
                6 => w.segment = false,
                7 => {
                    w.arm = [
                        (CrtkState::Enabled, false),
                        (CrtkState::Paused, true),
                        (CrtkState::Fault, true),
                    ][pick]
                }
                8 => w.arm = (CrtkState::Disabled, true),
                9 => w.tracking = Some((pick * 2, 1.5)),
                10 => w.energy_fault = true,
                _ => w.arm_link_down = true,
            }
        }
        w
    })
}

fn action() -> impl Strategy<Value = Action> {
    // Joint steps as fractions of each joint's bound: well inside or well over.
    let fraction = prop_oneof![4 => Just(0.0), 4 => Just(0.4), 4 => Just(-0.4), 1 => Just(1.5), 1 => Just(-1.5)];
    prop_oneof![
        3 => prop_oneof![Just(0.0), Just(0.02), Just(0.1), Just(0.5)].prop_map(Action::Advance),
        6 => world().prop_map(Action::Check),
        5 => Just(Action::EnergyOn),
        1 => Just(Action::EnergyOff),
        4 => proptest::array::uniform6(fraction).prop_map(Action::Servo),
        2 => Just(Action::Acknowledge),
    ]
}

/// The rules, written again from the inputs: does this world allow energy?
fn world_allows_energy(w: &World, p: &SupervisorParams) -> bool {
    let fresh = |age: f64, max: f64| age <= max && age >= -p.max_clock_skew_s;
    fresh(w.camera_age_s, p.max_camera_age_s)
        && fresh(w.perception_age_s, p.max_perception_age_s)
        && fresh(w.arm_age_s, p.max_arm_state_age_s)
        && w.perception_confidence >= p.min_perception_confidence
        && w.tip_confidence >= p.min_tip_confidence
        && w.segment
        && w.off_path_m <= p.path_tolerance_m
        && w.arm == (CrtkState::Enabled, true)
        && w.tracking.is_none_or(|(_, fraction)| fraction <= 1.0)
        && !w.energy_fault
        && !w.arm_link_down
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(1000))]

    #[test]
    fn energy_is_never_on_while_a_rule_fails(actions in proptest::collection::vec(action(), 1..40)) {
        let mut rig = Rig::new();
        let p = SupervisorParams::default();
        let nominal = model();
        // What the rules allow, by the test's own reading of them.
        let mut allowed = false;
        let mut last_check_s = f64::NEG_INFINITY;
        for action in &actions {
            let now = rig.clock.now_s();
            match action {
                Action::Advance(dt) => rig.clock.advance(*dt),
                Action::Check(w) => {
                    {
                        let mut arm = rig.arm.0.borrow_mut();
                        arm.stamp_age_s = w.arm_age_s;
                        arm.state.state = w.arm.0;
                        arm.state.is_homed = w.arm.1;
                        arm.link_down = w.arm_link_down;
                        arm.setpoint_offset = vec![0.0; 6];
                        if let Some((joint, fraction)) = w.tracking {
                            arm.setpoint_offset[joint] = fraction * p.max_tracking_error[joint];
                        }
                    }
                    rig.energy.0.borrow_mut().fault = w.energy_fault.then(|| "fault".to_string());
                    let [a, b] = segment_c();
                    let inputs = CycleInputs {
                        camera_stamp_s: now - w.camera_age_s,
                        perception_stamp_s: now - w.perception_age_s,
                        perception_confidence: w.perception_confidence,
                        tip_c: tip_c() + Vector3::new(0.0, w.off_path_m, 0.0),
                        tip_confidence: w.tip_confidence,
                        segment_c: w.segment.then_some([a, b]),
                    };
                    let verdict = rig.sup.check(&inputs);
                    allowed = world_allows_energy(w, &p);
                    last_check_s = now;
                    if !allowed {
                        prop_assert!(!verdict.may_energise(), "{w:?}: {verdict:?}");
                    }
                }
                Action::EnergyOn => {
                    if now - last_check_s > p.max_check_age_s {
                        allowed = false;
                    }
                    let _ = rig.sup.set(ON);
                }
                Action::EnergyOff => {
                    rig.sup.set(None).unwrap();
                    prop_assert_eq!(rig.energy.on(), None);
                }
                Action::Servo(fractions) => {
                    let mut goal = Q;
                    for i in 0..6 {
                        goal[i] += fractions[i] * p.max_joint_step[i];
                    }
                    let step_m = (nominal.fk(&goal).translation - nominal.fk(&Q).translation).norm();
                    let joints_ok = fractions.iter().all(|f| f.abs() <= 1.0);
                    if !joints_ok || step_m > p.max_cartesian_step_m || now - last_check_s > p.max_check_age_s {
                        allowed = false;
                    }
                    let _ = rig.sup.servo_jp(&goal);
                }
                Action::Acknowledge => {
                    // Clears a latch (energy is off then) or does nothing.
                    rig.sup.acknowledge();
                }
            }
            if rig.energy.on().is_some() {
                prop_assert!(allowed, "energy on after {action:?} though a rule failed");
                prop_assert_eq!(rig.sup.energy_on(), rig.energy.on());
            }
        }
    }
}
