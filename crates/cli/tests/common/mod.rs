//! Running the `dissect` binary from the cli's integration tests.

// Each test binary uses its own share of these.
#![allow(dead_code)]

use std::process::{Command, Output};

/// `dissect ARGS`, waited for.
pub fn dissect(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_dissect"))
        .args(args)
        .output()
        .expect("dissect runs")
}

pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A fresh, empty folder for one test: `dissect-{name}-{pid}` under the system's temp folder.
pub fn scratch(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("dissect-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}
