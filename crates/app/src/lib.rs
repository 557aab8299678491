//! The dissect run and the file plumbing around it.
//!
//! Until the closed loop exists (simulated world, perception, planning, control), the main job
//! is the arm-calibration demo on simulated sweeps: it generates the data a dVRK lab would
//! record, fits the calibrated models and writes the evaluation report.
//!
//! ```no_run
//! let report = app::arm_demo::run_arm_demo(&app::arm_demo::DemoSettings::default()).unwrap();
//! println!("{}", report.markdown());
//! ```

pub mod arm_demo;
pub mod images;
pub mod io;
pub mod progress;
pub mod sim_dataset;
pub mod sim_render;
