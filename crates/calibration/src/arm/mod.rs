//! Arm calibration from fiducial markers (seed paper: "Custom Calibration" and the appendix
//! "Fiducial Marker Based Arm Calibration").
//!
//! Frames: R is the PSM base marker, T the tip marker, S the ECM base marker, H the helper
//! marker, E the ECM tip. In simulated data, B is dVRK's own base frame (the RCM) and D the tip
//! frame dVRK reports, so the truth is `g_rt = g_rb * fk(q) * g_dt`.

pub mod chain;
pub mod dataset;
pub mod evaluate;
pub mod fit;
pub mod simulate;
