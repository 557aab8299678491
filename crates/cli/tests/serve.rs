//! `dissect sim serve --ros2` end to end, inside a loopback-only network namespace (each test
//! re-executes itself under `unshare --net`; where that is not allowed it says so and skips, so
//! no DDS traffic reaches a real interface): a `DvrkArm` client reads the served PSM1, and
//! SIGINT (Ctrl-C) ends the command with status 0; `dissect run --config dvrk.toml` drives the
//! served graph through the whole procedure as it would a dVRK.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use devices::{Arm, CrtkState};
use dvrk::{DvrkArm, DvrkArmConfig};

mod common;
use common::{dissect, scratch, stderr, stdout};

const INSIDE: &str = "DISSECT_TEST_IN_LOOPBACK_NETNS";

/// Runs test `name` again inside a new network namespace with only loopback up; `true` when
/// this is that run (go on), `false` when the outer run is done (it checked the inner one) or
/// when namespaces are not allowed here (skipped, said so).
fn inside_loopback_namespace(name: &str) -> bool {
    if std::env::var_os(INSIDE).is_some() {
        let dev = std::fs::read_to_string("/proc/net/dev").expect("/proc/net/dev");
        let interfaces: Vec<&str> = dev
            .lines()
            .skip(2)
            .filter_map(|l| l.split(':').next())
            .map(str::trim)
            .collect();
        assert_eq!(interfaces, ["lo"], "only loopback in the namespace");
        return true;
    }
    let allowed = Command::new("unshare").args(["--net", "--", "true"]).status();
    if !matches!(allowed, Ok(s) if s.success()) {
        eprintln!("SKIPPED {name}: cannot create a network namespace (`unshare --net` needs root)");
        return false;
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
    false
}

/// `dissect sim serve --ros2 ARGS`, returned once it has listed its topics.
fn serve(args: &[&str]) -> (Child, Vec<String>) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_dissect"))
        .args(["sim", "serve", "--ros2"])
        .args(args)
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
    (child, topics)
}

/// SIGINT, as Ctrl-C sends it; the command's standard error once it has ended with status 0.
fn interrupt(child: Child) -> String {
    let pid = child.id().to_string();
    assert!(Command::new("kill")
        .args(["-INT", &pid])
        .status()
        .expect("kill")
        .success());
    let output = child.wait_with_output().expect("wait");
    let stderr = String::from_utf8_lossy(&output.stderr).into_owned();
    println!("{stderr}");
    assert_eq!(output.status.code(), Some(0), "{stderr}");
    assert!(stderr.contains("stopped: served"), "{stderr}");
    stderr
}

#[test]
fn sim_serve_ros2_serves_until_ctrl_c() {
    if !inside_loopback_namespace("sim_serve_ros2_serves_until_ctrl_c") {
        return;
    }
    let no_ros2 = Command::new(env!("CARGO_BIN_EXE_dissect"))
        .args(["sim", "serve"])
        .output()
        .expect("dissect");
    assert_eq!(no_ros2.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&no_ros2.stderr).contains("--ros2: ROS 2 is the only transport"));

    let (child, topics) = serve(&["--width", "160", "--height", "128", "--domain-id", "21"]);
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

    interrupt(child);
}

/// A lab's dvrk.toml (dry run: no switch) against the simulator served as a dVRK graph: the
/// whole procedure over real DDS, in real time — registration, plan, servo to the end of the
/// path — with the endoscope's calibration and the PSM's model from files, as on a robot. The
/// files come from a run of the same configuration on the built-in simulator first (what the
/// lab would do with its own calibrations). Time limits are loose: CI's two cores run the
/// renderer, DDS and the loop at once.
#[test]
fn dissect_run_drives_the_served_dvrk_graph_to_the_end_of_the_path() {
    if !inside_loopback_namespace("dissect_run_drives_the_served_dvrk_graph_to_the_end_of_the_path") {
        return;
    }
    let dir = scratch("dvrk-run");
    // The registration poses within 12 mm of the start: over real DDS, in real time and with 6
    // poses, the default 24 mm spread left only 3 of 6 agreeing once in two CI runs.
    let common = "[procedure]\nregistration_poses = 6\nregistration_inlier_m = 0.003\nmax_registration_rms_m = 0.006\n\
                  registration_spread_m = [0.012, 0.012, 0.006]\n\
                  max_recoveries = 100000\nrecovery_timeout_s = 1000.0\nmax_hook_unseen_s = 1000.0\nmax_tip_rejected_s = 1000.0\nmax_path_points = 3\n\
                  energy = false\n";
    let sim = dir.join("sim.toml");
    std::fs::write(
        &sim,
        format!("[camera]\nwidth = 320\nheight = 256\n{common}[arm_calibration]\nsamples = 600\nframes_averaged = 5\nheldout = 30\n"),
    )
    .unwrap();
    let calibrations = dir.join("sim");
    let o = dissect(&[
        "run",
        "--config",
        sim.to_str().unwrap(),
        "--out",
        calibrations.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));

    let config = dir.join("dvrk.toml");
    std::fs::write(
        &config,
        format!(
            "{common}[supervisor]\nmax_camera_age_s = 1.0\nmax_perception_age_s = 1.0\nmax_arm_state_age_s = 0.5\n\
             [robot]\nbackend = \"dvrk\"\n[robot.dvrk]\ndomain_id = 23\nstate_timeout_s = 1.0\n\
             endoscope_calibration = \"sim/endoscope_calibration.json\"\narm_model = \"sim/psm_calibration.json\"\n"
        ),
    )
    .unwrap();
    let (child, _) = serve(&[
        "--width",
        "320",
        "--height",
        "256",
        "--domain-id",
        "23",
        "--rate-hz",
        "10",
        "--ready",
    ]);
    let out = dir.join("dvrk");
    let o = dissect(&[
        "run",
        "--config",
        config.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    let served = interrupt(child);
    assert!(served.contains("0 commands refused"), "{served}");
    assert!(o.status.success(), "{}", stderr(&o));
    let report: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(report["backend"], "dvrk");
    assert_eq!(report["completed"], true);
    // No simulator behind the devices as far as the loop knows: no truth in the report.
    assert_eq!(report["ground_truth"], false);
    assert!(report["true_tip_to_path_mm"]["mean"].is_null(), "{report}");
    // The loop's own figures: the tip followed the path, and never had energy.
    let tracking = report["tracking_mm"]["mean"].as_f64().unwrap();
    assert!(tracking < 0.5, "tracking {tracking} mm");
    assert!(report["cycles"].as_u64().unwrap() >= 10, "{report}");
    assert_eq!(report["energy_on_s"], 0.0);
    assert_eq!(report["energy_off_at_end"], true);
    assert!(report["registration_rms_mm"].as_f64().unwrap() < 6.0);
    for file in ["report.md", "report.html", "trace.json"] {
        assert!(out.join(file).exists(), "{file}");
    }
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("only the simulator knows the truth"), "{md}");
    std::fs::remove_dir_all(&dir).ok();
}
