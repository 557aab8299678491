//! Simulated devices: arms whose true kinematics differ from nominal, the energy switch that
//! marks tissue where it touches, and the simulated clock they share.
//!
//! Everything here runs on a [`SimClock`]: the loop advances it (directly or by waiting on it)
//! and the devices catch up, so a simulated run is deterministic and as fast as the computer.
//! Ground truth (`true_*` methods, the delivery log) is for metrics, rendering and tests; the
//! controller sees only the [`devices`] traits.

mod arm;
mod energy;
mod trajectory;

pub use arm::{SimArm, SimArmConfig};
pub use devices::SimClock;
pub use energy::{CauteryMark, Delivery, SimEnergyConfig, SimEnergySwitch};
pub use trajectory::JointTrajectory;
