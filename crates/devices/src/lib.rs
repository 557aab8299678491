//! Small traits for what the loop touches: an [`Arm`] (CRTK verbs as dVRK speaks them), a
//! [`StereoCamera`], an [`EnergySwitch`], a [`Clock`] and, for arm calibration, a
//! [`MarkerTracker`], with their data types.
//!
//! Conventions: joint values are the arm's readings in SI units (rad, or m for prismatic
//! joints), in the joint order dVRK uses; times are seconds on the device's [`Clock`]; images
//! are `imaging::RgbImage` (row-major RGB8). The traits are kept small so that a safety wrapper (joint limits, a
//! watchdog, an energy interlock) can wrap any implementation by implementing the same trait
//! around an inner device; the simulator (`sim::robot`), the ROS 2 backend (`dvrk`) and the
//! serial energy switch (`energy`) implement them. Every failure is a [`DeviceError`].
//!
//! A fake one-joint arm shows the contract: refuse motion before enable and home, clip goals
//! to the limits.
//!
//! ```
//! use devices::{check_joint_goal, Arm, CrtkState, DeviceError, JointState, OperatingState};
//!
//! struct Slider { q: f64, state: OperatingState }
//!
//! impl Arm for Slider {
//!     fn name(&self) -> &str { "slider" }
//!     fn dof(&self) -> usize { 1 }
//!     fn measured_js(&mut self) -> Result<JointState, DeviceError> {
//!         Ok(JointState { stamp_s: 0.0, position: vec![self.q], velocity: vec![0.0] })
//!     }
//!     fn setpoint_js(&mut self) -> Result<JointState, DeviceError> { self.measured_js() }
//!     fn servo_jp(&mut self, goal: &[f64]) -> Result<(), DeviceError> {
//!         check_joint_goal(self.name(), &["slide"], 1, goal)?;
//!         if self.state.state != CrtkState::Enabled {
//!             return Err(DeviceError::NotEnabled { device: "slider".into(), state: self.state.state });
//!         }
//!         if !self.state.is_homed {
//!             return Err(DeviceError::NotHomed { device: "slider".into() });
//!         }
//!         self.q = goal[0].clamp(0.0, 0.1); // dVRK clips goals to the joint limits
//!         Ok(())
//!     }
//!     fn move_jp(&mut self, goal: &[f64]) -> Result<(), DeviceError> { self.servo_jp(goal) }
//!     fn operating_state(&mut self) -> Result<OperatingState, DeviceError> { Ok(self.state) }
//!     fn enable(&mut self) -> Result<(), DeviceError> { self.state.state = CrtkState::Enabled; Ok(()) }
//!     fn disable(&mut self) -> Result<(), DeviceError> { self.state.state = CrtkState::Disabled; Ok(()) }
//!     fn home(&mut self) -> Result<(), DeviceError> { self.q = 0.0; self.state.is_homed = true; Ok(()) }
//!     fn hold(&mut self) -> Result<(), DeviceError> { Ok(()) }
//! }
//!
//! let off = OperatingState { state: CrtkState::Disabled, is_homed: false, is_busy: false };
//! let mut arm = Slider { q: 0.05, state: off };
//! assert!(matches!(arm.servo_jp(&[0.02]), Err(DeviceError::NotEnabled { .. })));
//! arm.enable().unwrap();
//! assert!(matches!(arm.servo_jp(&[0.02]), Err(DeviceError::NotHomed { .. })));
//! arm.home().unwrap();
//! arm.servo_jp(&[0.5]).unwrap();
//! assert_eq!(arm.measured_js().unwrap().position, vec![0.1]);
//! assert!(matches!(arm.servo_jp(&[f64::NAN]), Err(DeviceError::BadCommand { joint: 0, .. })));
//! ```

mod arm;
mod camera;
mod clock;
mod energy;
mod error;
mod markers;

pub use arm::{check_joint_goal, wait_while_busy, Arm, CrtkState, JointState, OperatingState};
pub use camera::{ReplayCamera, StereoCamera, StereoFrame};
pub use clock::{seconds_to_ns, Clock, SimClock, SystemClock};
pub use energy::{EnergyMode, EnergySwitch};
pub use error::DeviceError;
pub use imaging::RgbImage;
pub use markers::MarkerTracker;
