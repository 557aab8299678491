//! Simulated devices: arms whose true kinematics differ from nominal, the energy switch that
//! marks tissue where it touches, and the simulated clock they share.
//!
//! Everything here runs on a [`SimClock`]: the loop advances it (directly or by waiting on it)
//! and the devices catch up, so a simulated run is deterministic and as fast as the computer.
//! Ground truth (`true_*` methods, the delivery log, the marks) is for metrics, rendering and
//! tests; the controller sees only the [`devices`] traits.
//!
//! The world owner couples the arm and the energy switch each tick; the switch only needs the
//! true tip in the world frame and its distance to the tissue surface:
//!
//! ```
//! use devices::{wait_while_busy, Arm, Clock, EnergyMode, EnergySwitch};
//! use geometry::Pose;
//! use sim::robot::{SimArm, SimArmConfig, SimClock, SimEnergyConfig, SimEnergySwitch};
//!
//! # fn main() -> Result<(), devices::DeviceError> {
//! let clock = SimClock::new();
//! let mut psm = SimArm::new(SimArmConfig::psm("PSM1", 7), clock.clone())?;
//! let mut energy = SimEnergySwitch::new(SimEnergyConfig::default())?;
//! psm.enable()?;
//! psm.home()?;
//! wait_while_busy(&mut psm, &clock, 0.01, 10.0)?;
//!
//! let g_wr = Pose::identity(); // where the scene placed the PSM base (the RCM)
//! let surface_z_w = psm.true_tip_pose().translation.z - 0.05; // a flat tissue, 50 mm below
//! psm.move_jp(&[0.0, 0.0, 0.1, 0.0, 0.0, 0.0])?; // insert 100 mm: the hook reaches it
//! energy.set(Some(EnergyMode::Monopolar))?;
//! for _ in 0..1000 {
//!     clock.sleep_s(0.002); // the loop waits; simulated time moves on at once
//!     let tip_tissue = g_wr.transform_point(&psm.true_tip_pose().translation);
//!     energy.tick(clock.now_s(), tip_tissue, tip_tissue.z - surface_z_w);
//! }
//! energy.set(None)?;
//! assert_eq!(energy.deliveries().len(), 1);
//! assert!(energy.deliveries()[0].duration_s > 0.5);
//! assert!(!energy.marks().is_empty());
//! # Ok(())
//! # }
//! ```

mod arm;
mod energy;
mod trajectory;

pub use arm::{SimArm, SimArmConfig};
pub use devices::SimClock;
pub use energy::{CauteryMark, Delivery, SimEnergyConfig, SimEnergySwitch};
pub use trajectory::JointTrajectory;
