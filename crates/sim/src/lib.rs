//! The simulated world: tissue scenes, a stereo endoscope renderer with ground truth, arms whose
//! true kinematics differ from nominal, and energy effects on tissue.
//!
//! Status: being built (issue 3).

pub mod robot;
