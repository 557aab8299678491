//! Position-based visual servoing (0.5 mm steps), the safety supervisor (limits, watchdog) and
//! the energy interlock. Never touches devices: it maps measurements to commands.
//!
//! Status: not built yet; planned (no issue filed yet). The crate exists so that the workspace shows its
//! layers and dependency direction from the start (ARCHITECTURE.md).
