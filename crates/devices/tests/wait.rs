//! `wait_while_busy` on simulated time: returns when the arm becomes idle, times out, and
//! reports a fault.

use devices::{wait_while_busy, Arm, Clock, CrtkState, DeviceError, JointState, OperatingState, SimClock};

/// An arm that is busy until `busy_until_s` on `clock`, and can be made to fault.
struct Timed {
    clock: SimClock,
    busy_until_s: f64,
    fault: bool,
}

impl Arm for Timed {
    fn name(&self) -> &str {
        "timed"
    }
    fn dof(&self) -> usize {
        0
    }
    fn measured_js(&mut self) -> Result<JointState, DeviceError> {
        Ok(JointState {
            stamp_s: self.clock.now_s(),
            position: vec![],
            velocity: vec![],
        })
    }
    fn setpoint_js(&mut self) -> Result<JointState, DeviceError> {
        self.measured_js()
    }
    fn servo_jp(&mut self, _: &[f64]) -> Result<(), DeviceError> {
        Ok(())
    }
    fn move_jp(&mut self, _: &[f64]) -> Result<(), DeviceError> {
        Ok(())
    }
    fn operating_state(&mut self) -> Result<OperatingState, DeviceError> {
        Ok(OperatingState {
            state: if self.fault {
                CrtkState::Fault
            } else {
                CrtkState::Enabled
            },
            is_homed: true,
            is_busy: self.clock.now_s() < self.busy_until_s,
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
fn waits_until_idle_then_times_out_then_reports_fault() {
    let clock = SimClock::new();
    let mut arm = Timed {
        clock: clock.clone(),
        busy_until_s: 0.5,
        fault: false,
    };
    let state = wait_while_busy(&mut arm, &clock, 0.01, 2.0).unwrap();
    assert!(!state.is_busy);
    let t = clock.now_s();
    assert!((0.5..0.52).contains(&t), "{t}");

    arm.busy_until_s = 10.0;
    match wait_while_busy(&mut arm, &clock, 0.01, 1.0) {
        Err(DeviceError::Timeout { waited_s, .. }) => assert!((1.0..1.02).contains(&waited_s)),
        other => panic!("expected a timeout, got {other:?}"),
    }

    arm.fault = true;
    let mut boxed: Box<dyn Arm> = Box::new(arm);
    assert!(matches!(
        wait_while_busy(&mut boxed, &clock, 0.01, 1.0),
        Err(DeviceError::Fault { .. })
    ));
}
