//! ROS 2 backend (CRTK topics over pure-Rust DDS) for dVRK PSM/ECM and endoscope video.
//!
//! Status: not built yet; planned (no issue filed yet). The crate exists so that the workspace shows its
//! layers and dependency direction from the start (ARCHITECTURE.md).
