//! Stereo endoscope processing: rectification maps, bilateral prefilter, Semi-Global Matching,
//! disparity to 3D points in the left rectified camera frame C, window sampling with outlier
//! rejection, PLY export.
//!
//! Status: not built yet; see issue 4. The crate exists so that the workspace shows its
//! layers and dependency direction from the start (ARCHITECTURE.md).
