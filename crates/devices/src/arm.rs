//! An arm as the loop drives it, in the CRTK vocabulary dVRK speaks.
//!
//! The trait holds only what the loop touches, so that a safety wrapper (limits, watchdog,
//! jump bound) can wrap any arm by implementing the same trait around an inner one.

use serde::{Deserialize, Serialize};

use crate::clock::Clock;
use crate::DeviceError;

/// Joint positions and velocities at one instant, in the arm's reading units (rad, or m for
/// prismatic joints), as in CRTK `measured_js` / `setpoint_js`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct JointState {
    /// Time of the reading on the device's clock, seconds.
    pub stamp_s: f64,
    pub position: Vec<f64>,
    pub velocity: Vec<f64>,
}

/// CRTK operating state (`crtk_msgs/OperatingState.state`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum CrtkState {
    /// Powered off; commands are refused.
    Disabled,
    /// Powered and following its setpoint.
    Enabled,
    /// Powered but holding; motion commands are refused until resumed.
    Paused,
    /// Powered off after an error (e.g. a tracking-error fault); enable again to recover.
    Fault,
}

/// The arm's operating state as CRTK publishes it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct OperatingState {
    pub state: CrtkState,
    /// Homing has completed since the arm was created.
    pub is_homed: bool,
    /// A trajectory (`move_jp` or homing) is running.
    pub is_busy: bool,
}

impl OperatingState {
    /// Enabled and homed: motion commands are accepted.
    pub fn accepts_motion(&self) -> bool {
        self.state == CrtkState::Enabled && self.is_homed
    }
}

/// A serial arm driven through CRTK verbs.
///
/// Every method takes `&mut self`: reading an arm may change the client's state (a ROS backend
/// drains its subscription, a simulated arm catches up with simulated time). Commands return
/// once accepted; the motion itself happens on the arm's own time.
pub trait Arm {
    /// The arm's name, e.g. `"PSM1"`, used in messages and errors.
    fn name(&self) -> &str;
    /// Number of joints in `measured_js` and in goals.
    fn dof(&self) -> usize;
    /// The joint readings the arm reports (its encoders), not the true joint angles.
    fn measured_js(&mut self) -> Result<JointState, DeviceError>;
    /// The goal the arm's joint controller is following now.
    fn setpoint_js(&mut self) -> Result<JointState, DeviceError>;
    /// A joint goal reachable within one control tick; it replaces the setpoint directly.
    /// Goals outside the joint limits are clipped, as dVRK does.
    fn servo_jp(&mut self, goal: &[f64]) -> Result<(), DeviceError>;
    /// A joint goal reached through a smooth trajectory within the arm's velocity limits;
    /// the arm is busy until it arrives.
    fn move_jp(&mut self, goal: &[f64]) -> Result<(), DeviceError>;
    fn operating_state(&mut self) -> Result<OperatingState, DeviceError>;
    /// Powers the arm; it then holds where it is. Also the way out of FAULT.
    fn enable(&mut self) -> Result<(), DeviceError>;
    /// Powers the arm off; it stops following any setpoint.
    fn disable(&mut self) -> Result<(), DeviceError>;
    /// Starts homing (the arm moves to its home position and is busy until there).
    fn home(&mut self) -> Result<(), DeviceError>;
    /// Stops any motion: the setpoint becomes the measured position.
    fn hold(&mut self) -> Result<(), DeviceError>;
}

/// Forwards every method of [`Arm`] through a pointer type: a boxed arm and a borrowed one
/// (the supervisor and the fault wrappers borrow the procedure's arm) are arms too.
macro_rules! forward_arm {
    ($($ptr:ty),*) => {$(
        impl<A: Arm + ?Sized> Arm for $ptr {
            fn name(&self) -> &str {
                (**self).name()
            }
            fn dof(&self) -> usize {
                (**self).dof()
            }
            fn measured_js(&mut self) -> Result<JointState, DeviceError> {
                (**self).measured_js()
            }
            fn setpoint_js(&mut self) -> Result<JointState, DeviceError> {
                (**self).setpoint_js()
            }
            fn servo_jp(&mut self, goal: &[f64]) -> Result<(), DeviceError> {
                (**self).servo_jp(goal)
            }
            fn move_jp(&mut self, goal: &[f64]) -> Result<(), DeviceError> {
                (**self).move_jp(goal)
            }
            fn operating_state(&mut self) -> Result<OperatingState, DeviceError> {
                (**self).operating_state()
            }
            fn enable(&mut self) -> Result<(), DeviceError> {
                (**self).enable()
            }
            fn disable(&mut self) -> Result<(), DeviceError> {
                (**self).disable()
            }
            fn home(&mut self) -> Result<(), DeviceError> {
                (**self).home()
            }
            fn hold(&mut self) -> Result<(), DeviceError> {
                (**self).hold()
            }
        }
    )*};
}
forward_arm!(Box<A>, &mut A);

/// Checks a joint goal's length and finiteness before it is sent, naming the bad joint.
/// `joint_names` may be shorter than the goal (missing names read as `"?"`).
pub fn check_joint_goal(device: &str, joint_names: &[&str], dof: usize, goal: &[f64]) -> Result<(), DeviceError> {
    if goal.len() != dof {
        return Err(DeviceError::JointCount {
            device: device.to_string(),
            expected: dof,
            got: goal.len(),
        });
    }
    if let Some((joint, value)) = goal.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(DeviceError::BadCommand {
            device: device.to_string(),
            joint,
            joint_name: joint_names.get(joint).unwrap_or(&"?").to_string(),
            value: *value,
            reason: "not finite".into(),
        });
    }
    Ok(())
}

/// Waits, polling every `period_s` on `clock`, until the arm is no longer busy; fails with
/// [`DeviceError::Timeout`] after `timeout_s` and with [`DeviceError::Fault`] if the arm
/// faults meanwhile. Use it after `home()` or `move_jp()`.
pub fn wait_while_busy<A: Arm + ?Sized, C: Clock + ?Sized>(
    arm: &mut A,
    clock: &C,
    period_s: f64,
    timeout_s: f64,
) -> Result<OperatingState, DeviceError> {
    let start_s = clock.now_s();
    loop {
        let state = arm.operating_state()?;
        if state.state == CrtkState::Fault {
            return Err(DeviceError::Fault {
                device: arm.name().to_string(),
                reason: "faulted while busy".into(),
            });
        }
        if !state.is_busy {
            return Ok(state);
        }
        let waited_s = clock.now_s() - start_s;
        if waited_s >= timeout_s {
            return Err(DeviceError::Timeout {
                device: arm.name().to_string(),
                what: "the arm to finish its motion".into(),
                waited_s,
            });
        }
        clock.sleep_s(period_s.max(1e-6));
    }
}
