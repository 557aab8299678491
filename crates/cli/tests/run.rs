//! `dissect run`: the configuration it prints reads back; Ctrl-C (a real SIGINT) mid-path
//! leaves energy off, the arm holding and a report saying why.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};

mod common;
use common::scratch;

#[test]
fn print_config_writes_every_default_and_reads_back() {
    let dir = scratch("run-config");
    let o = Command::new(env!("CARGO_BIN_EXE_dissect"))
        .args(["run", "--print-config", "--scene", "chicken", "--seed", "7"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8(o.stdout).unwrap();
    for key in [
        "scene = \"chicken\"",
        "seed = 7",
        "[procedure]",
        "[supervisor]",
        "[planning]",
        "step_m",
    ] {
        assert!(text.contains(key), "--print-config lacks {key}:\n{text}");
    }
    let path = dir.join("run.toml");
    std::fs::write(&path, &text).unwrap();
    let again = Command::new(env!("CARGO_BIN_EXE_dissect"))
        .args(["run", "--print-config", "--config", path.to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(String::from_utf8(again.stdout).unwrap(), text);
    // A bad value is named, with the file.
    assert!(text.contains("[procedure]\nperiod_s = "), "{text}");
    std::fs::write(
        &path,
        text.replace("[procedure]\nperiod_s = ", "[procedure]\nperiod_s = -"),
    )
    .unwrap();
    let bad = Command::new(env!("CARGO_BIN_EXE_dissect"))
        .args(["run", "--config", path.to_str().unwrap()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&bad.stderr);
    assert_eq!(bad.status.code(), Some(1));
    assert!(err.contains("procedure.period_s") && err.contains("run.toml"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn ctrl_c_mid_path_aborts_with_energy_off_and_writes_the_report() {
    let dir = scratch("run-ctrl-c");
    let config = dir.join("small.toml");
    std::fs::write(
        &config,
        // Small images; holds (instead of aborts) while the tip is not seen, so that the only
        // way this run ends early is the interrupt.
        // At 320x256 a pixel of disparity is 5 mm of depth: the registration's poses agree
        // within 3 mm, not 1.
        "[camera]\nwidth = 320\nheight = 256\n[procedure]\nregistration_poses = 6\nregistration_inlier_m = 0.003\nmax_registration_rms_m = 0.006\nmax_recoveries = 100000\nrecovery_timeout_s = 1000.0\nmax_hook_unseen_s = 1000.0\nmax_tip_rejected_s = 1000.0\n[arm_calibration]\nsamples = 600\nframes_averaged = 5\nheldout = 30\n",
    )
    .unwrap();
    let out = dir.join("report");
    let mut child = Command::new(env!("CARGO_BIN_EXE_dissect"))
        .args([
            "run",
            "--config",
            config.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Drain standard error on a thread (a closed pipe would fail the child's writes) and
    // tell the test when the servoing starts.
    let stderr = BufReader::new(child.stderr.take().unwrap());
    let (tx, rx) = std::sync::mpsc::channel();
    let drain = std::thread::spawn(move || {
        let mut seen = Vec::new();
        for line in stderr.lines().map_while(Result::ok) {
            if line.contains("servoing along the boundary") {
                let _ = tx.send(());
            }
            seen.push(line);
        }
        seen
    });
    let started = rx.recv_timeout(std::time::Duration::from_secs(600)).is_ok();
    assert!(started, "the run never reached the path: {:?}", drain.join().unwrap());
    // Let it servo for a moment, then interrupt it as a user would.
    std::thread::sleep(std::time::Duration::from_millis(300));
    // SAFETY: kill only sends a signal to the child we spawned.
    unsafe {
        libc::kill(child.id() as libc::pid_t, libc::SIGINT);
    }
    let status = child.wait().unwrap();
    let seen = drain.join().unwrap();
    println!("{}", seen.join("\n"));
    assert_eq!(status.code(), Some(1), "an interrupted run is not a success");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["completed"], false);
    assert!(
        report["abort_reason"].as_str().unwrap().contains("interrupted"),
        "{}",
        report["abort_reason"]
    );
    assert_eq!(report["energy_off_at_end"], true);
    std::fs::remove_dir_all(&dir).unwrap();
}
