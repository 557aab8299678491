//! `dissect record` writes a ROS 2 bag from the simulator; `dissect run --replay` plans on
//! its frames offline with the endoscope calibration a small simulated run cached; bad
//! recordings are refused naming the file.

mod common;

use common::{dissect, scratch, stderr, stdout};

#[test]
fn record_then_replay_finds_the_boundary_on_the_recorded_frames() {
    let dir = scratch("record-replay");
    let config = dir.join("small.toml");
    // Small images; the nominal PSM (no marker sweeps) and a short path: the run is here only
    // for the endoscope calibration it caches.
    std::fs::write(
        &config,
        "[camera]\nwidth = 320\nheight = 256\n[procedure]\narm_model = \"nominal\"\nregistration_poses = 6\n\
         registration_inlier_m = 0.003\nmax_registration_rms_m = 0.006\nmax_path_points = 3\nenergy = false\n\
         max_recoveries = 100000\nrecovery_timeout_s = 1000.0\nmax_hook_unseen_s = 1000.0\n",
    )
    .unwrap();
    let run = dir.join("run");
    let o = dissect(&[
        "run",
        "--config",
        config.to_str().unwrap(),
        "--out",
        run.to_str().unwrap(),
        "--json",
    ]);
    let calibration = run.join("endoscope_calibration.json");
    assert!(calibration.exists(), "{}", stderr(&o));

    let bag = dir.join("sim.mcap");
    let o = dissect(&[
        "record",
        "--config",
        config.to_str().unwrap(),
        "--out",
        bag.to_str().unwrap(),
        "--frames",
        "3",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stdout(&o).contains("3 frames, 3 joint states, 3 energy states"),
        "{}",
        stdout(&o)
    );
    assert!(bag.exists());

    let out = dir.join("replay");
    let o = dissect(&[
        "run",
        "--config",
        config.to_str().unwrap(),
        "--replay",
        bag.to_str().unwrap(),
        "--calib",
        calibration.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("replay.json")).unwrap()).unwrap();
    assert_eq!(report["frames_in_recording"], 3);
    assert_eq!(report["frames_planned"], 3);
    assert_eq!(report["joint_states"], 3);
    assert_eq!(report["frames_with_boundary"], 3, "{report:#}");
    for frame in report["frames"].as_array().unwrap() {
        assert!(frame["error"].is_null(), "{frame:#}");
        let goals = frame["goal_points_c"].as_array().unwrap();
        assert_eq!(goals.len() as u64, frame["boundary_goal_points"].as_u64().unwrap());
        assert!(!goals.is_empty() && goals.len() <= 3, "{frame:#}");
        // In front of the endoscope, within its working depth (metres).
        for p in goals {
            let z = p[2].as_f64().unwrap();
            assert!((0.03..0.2).contains(&z), "goal {p} in C");
        }
        assert!(frame["tissues"].as_array().unwrap().len() >= 2, "{frame:#}");
    }
    let overlay = report["frames"][0]["overlay"]
        .as_str()
        .expect("an overlay of the first frame");
    assert!(out.join(overlay).exists());
    // The same frames give the same plans.
    let stdout_report: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(
        stdout_report["frames"][0]["goal_points_c"],
        report["frames"][0]["goal_points_c"]
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn replay_of_a_truncated_or_foreign_file_names_the_file() {
    let dir = scratch("record-bad");
    let config = dir.join("small.toml");
    std::fs::write(&config, "[camera]\nwidth = 160\nheight = 128\n").unwrap();
    let bag = dir.join("two.mcap");
    let o = dissect(&[
        "record",
        "--config",
        config.to_str().unwrap(),
        "--out",
        bag.to_str().unwrap(),
        "--frames",
        "2",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let bytes = std::fs::read(&bag).unwrap();
    let cut = dir.join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() - 100]).unwrap();
    let text = dir.join("text.mcap");
    std::fs::write(&text, "not a bag\n").unwrap();
    for (file, says) in [(&cut, "truncated MCAP"), (&text, "not an MCAP file")] {
        let o = dissect(&[
            "run",
            "--replay",
            file.to_str().unwrap(),
            "--calib",
            "unused.json",
            "--out",
            dir.join("out").to_str().unwrap(),
        ]);
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(1), "{err}");
        assert!(err.contains(file.to_str().unwrap()) && err.contains(says), "{err}");
    }
    // The simulator needs a limit; nothing is written without one.
    let o = dissect(&["record", "--out", dir.join("none.mcap").to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("--frames or --duration"), "{}", stderr(&o));
    assert!(!dir.join("none.mcap").exists());
    // Without a calibration, --replay says where to give one.
    let o = dissect(&["run", "--replay", bag.to_str().unwrap()]);
    assert!(stderr(&o).contains("--calib"), "{}", stderr(&o));
    std::fs::remove_dir_all(&dir).unwrap();
}
