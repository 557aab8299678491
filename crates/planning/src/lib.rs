//! Tissue boundary extraction: KD-tree adjacency between the two tissues, the peak-disparity
//! edge point, farthest-first downsampling and ordering into 3D goal points in frame C.
//!
//! Status: not built yet; planned (no issue filed yet). The crate exists so that the workspace shows its
//! layers and dependency direction from the start (ARCHITECTURE.md).
