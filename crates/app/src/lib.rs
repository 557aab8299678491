//! The run (placeholder until the loop lands).
