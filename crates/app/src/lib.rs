//! The dissect run and the file plumbing around it.
//!
//! Until the closed loop exists (perception, planning, control), the main job runs the stages
//! that exist on the simulator and measures them against its ground truth: arm calibration on
//! simulated marker sweeps, and stereo reconstruction (SGM, 3D points, window sampling at the
//! tissue boundary) on rendered endoscope frames.
//!
//! ```no_run
//! let report = app::arm_demo::run_arm_demo(&app::arm_demo::DemoSettings::default()).unwrap();
//! println!("{}", report.markdown());
//! ```

pub mod arm_demo;
pub mod endoscope;
pub mod io;
pub mod progress;
pub mod sim_dataset;
pub mod sim_render;
pub mod stereo_demo;
pub mod stereo_files;
pub mod vision;
