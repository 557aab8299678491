//! Small traits for what the loop touches: `Arm` (CRTK verbs), `StereoCamera`,
//! `EnergySwitch` and `Clock`, with their data types.
//!
//! Status: not built yet; see issue 3. The crate exists so that the workspace shows its
//! layers and dependency direction from the start (ARCHITECTURE.md).
