//! The simulated world: tissue scenes, a stereo endoscope renderer with ground truth, arms whose
//! true kinematics differ from nominal, and energy effects on tissue.
//!
//! Status: not built yet; see issue 3. The crate exists so that the workspace shows its
//! layers and dependency direction from the start (ARCHITECTURE.md).
