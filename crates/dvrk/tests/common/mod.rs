//! Shared by the DDS tests: re-execute a test inside a loopback-only network namespace, and a
//! bounded wait.
#![allow(dead_code)]

use std::process::Command;
use std::time::{Duration, Instant};

/// Set in the re-executed test process, inside the namespace.
const INSIDE: &str = "DVRK_TEST_IN_LOOPBACK_NETNS";

/// Runs the test `name` of this binary in a loopback-only network namespace. `None`: we are
/// the inner process, run the body. `Some(())`: the outer process is done (passed or skipped).
pub fn run_in_loopback_namespace(name: &str) -> Option<()> {
    if std::env::var_os(INSIDE).is_some() {
        return None;
    }
    let allowed = Command::new("unshare").args(["--net", "--", "true"]).status();
    if !matches!(allowed, Ok(s) if s.success()) {
        eprintln!(
            "SKIPPED {name}: cannot create a network namespace (`unshare --net` needs root); \
             DDS tests never run on real interfaces"
        );
        return Some(());
    }
    let exe = std::env::current_exe().expect("test binary path");
    let status = Command::new("unshare")
        .args([
            "--net",
            "--",
            "sh",
            "-c",
            r#"ip link set lo up && exec "$0" --exact "$1" --nocapture --test-threads 1"#,
        ])
        .arg(exe)
        .arg(name)
        .env(INSIDE, "1")
        .status()
        .expect("run the test inside the namespace");
    assert!(
        status.success(),
        "{name} failed inside the loopback namespace: {status}"
    );
    Some(())
}

/// Polls `f` until it gives a value, for at most `timeout_s` of wall time (a bound on a hung
/// test, not a timing assertion).
pub fn wait_for<T>(what: &str, timeout_s: f64, mut f: impl FnMut() -> Option<T>) -> T {
    let start = Instant::now();
    loop {
        if let Some(v) = f() {
            return v;
        }
        assert!(
            start.elapsed().as_secs_f64() < timeout_s,
            "timed out waiting for {what}"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Inside the namespace: nothing but loopback, so no DDS traffic can leave this machine.
/// (/proc/net/dev belongs to the namespace; /sys/class/net still shows the host's.)
pub fn assert_only_loopback() {
    let dev = std::fs::read_to_string("/proc/net/dev").expect("/proc/net/dev");
    let interfaces: Vec<String> = dev
        .lines()
        .skip(2)
        .filter_map(|line| line.split(':').next())
        .map(|name| name.trim().to_string())
        .collect();
    assert_eq!(
        interfaces,
        vec!["lo".to_string()],
        "the namespace must hold only loopback"
    );
}
