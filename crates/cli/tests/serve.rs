//! `dissect sim serve --ros2` end to end: the command serves inside a loopback-only network
//! namespace (the test re-executes itself under `unshare --net`; where that is not allowed it
//! says so and skips, so no DDS traffic reaches a real interface), a `DvrkArm` client reads
//! the served PSM1, and SIGINT (Ctrl-C) ends the command with status 0.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use devices::{Arm, CrtkState};
use dvrk::{DvrkArm, DvrkArmConfig};

const INSIDE: &str = "DISSECT_TEST_IN_LOOPBACK_NETNS";

#[test]
fn sim_serve_ros2_serves_until_ctrl_c() {
    let name = "sim_serve_ros2_serves_until_ctrl_c";
    if std::env::var_os(INSIDE).is_none() {
        let allowed = Command::new("unshare").args(["--net", "--", "true"]).status();
        if !matches!(allowed, Ok(s) if s.success()) {
            eprintln!("SKIPPED {name}: cannot create a network namespace (`unshare --net` needs root)");
            return;
        }
        let status = Command::new("unshare")
            .args(["--net", "--", "sh", "-c"])
            .arg(r#"ip link set lo up && exec "$0" --exact "$1" --nocapture --test-threads 1"#)
            .arg(std::env::current_exe().expect("test binary"))
            .arg(name)
            .env(INSIDE, "1")
            .status()
            .expect("run inside the namespace");
        assert!(status.success(), "{name} failed inside the namespace: {status}");
        return;
    }
    let dev = std::fs::read_to_string("/proc/net/dev").expect("/proc/net/dev");
    let interfaces: Vec<&str> = dev
        .lines()
        .skip(2)
        .filter_map(|l| l.split(':').next())
        .map(str::trim)
        .collect();
    assert_eq!(interfaces, ["lo"], "only loopback in the namespace");

    let no_ros2 = Command::new(env!("CARGO_BIN_EXE_dissect"))
        .args(["sim", "serve"])
        .output()
        .expect("dissect");
    assert_eq!(no_ros2.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&no_ros2.stderr).contains("--ros2: ROS 2 is the only transport"));

    let mut child = Command::new(env!("CARGO_BIN_EXE_dissect"))
        .args([
            "sim",
            "serve",
            "--ros2",
            "--width",
            "160",
            "--height",
            "128",
            "--domain-id",
            "21",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("dissect sim serve");
    let stdout = BufReader::new(child.stdout.take().expect("stdout"));
    let mut topics = Vec::new();
    for line in stdout.lines() {
        let line = line.expect("stdout line");
        topics.push(line.trim().to_string());
        if line.contains("/ecm/right/camera_info") {
            break;
        }
    }
    assert!(topics.iter().any(|t| t == "/PSM1/measured_js"), "{topics:?}");

    let mut arm = DvrkArm::new(DvrkArmConfig {
        domain_id: 21,
        ..DvrkArmConfig::psm("PSM1")
    })
    .expect("client");
    let start = Instant::now();
    let state = loop {
        if let Ok(state) = arm.operating_state() {
            break state;
        }
        assert!(
            start.elapsed().as_secs_f64() < 60.0,
            "no operating_state from the served PSM1"
        );
        std::thread::sleep(Duration::from_millis(10));
    };
    assert_eq!(state.state, CrtkState::Disabled);
    assert_eq!(arm.measured_js().expect("measured_js").position.len(), 6);

    // SIGINT, as Ctrl-C sends it.
    let pid = child.id().to_string();
    assert!(Command::new("kill")
        .args(["-INT", &pid])
        .status()
        .expect("kill")
        .success());
    let output = child.wait_with_output().expect("wait");
    let stderr = String::from_utf8_lossy(&output.stderr);
    println!("{stderr}");
    assert_eq!(output.status.code(), Some(0), "{stderr}");
    assert!(stderr.contains("stopped: served"), "{stderr}");
}
