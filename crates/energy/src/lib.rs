//! Serial driver for the energy switch (firmware in `firmware/`), with an auto-off heartbeat.
//!
//! Status: not built yet; planned (no issue filed yet). The crate exists so that the workspace shows its
//! layers and dependency direction from the start (ARCHITECTURE.md).
