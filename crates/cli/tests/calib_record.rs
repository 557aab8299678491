//! `dissect calib record` on the simulator: the dataset it writes fits back to the simulated
//! arm through `dissect calib arm`, bad configuration fields are named, and a disabled arm
//! ends the command with an error and no file.

mod common;

use std::path::Path;

use common::{dissect, scratch, stderr};

fn write_config(dir: &Path, text: &str) -> String {
    let path = dir.join("record.toml");
    std::fs::write(&path, text).unwrap();
    path.to_str().unwrap().to_string()
}

const SMALL: &str = "seed = 4\n[record]\nsamples = 240\nframes_averaged = 3\nheldout = 20\n";

#[test]
fn a_simulated_recording_fits_back_to_the_simulated_arm() {
    let dir = scratch("calib-record-fit");
    let config = write_config(&dir, SMALL);
    for arm in ["psm1", "ecm"] {
        let data = dir.join(format!("{arm}.json"));
        let model = dir.join(format!("{arm}-model.json"));
        let o = dissect(&[
            "calib",
            "record",
            "--config",
            &config,
            "--arm",
            arm,
            "--out",
            data.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let err = stderr(&o);
        assert!(
            err.contains("260/260 stops") && err.contains("240 sweep samples"),
            "{err}"
        );
        let o = dissect(&[
            "calib",
            "arm",
            "--data",
            data.to_str().unwrap(),
            "--out",
            model.to_str().unwrap(),
            "--json",
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let summary: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        let mean = |key: &str| -> Vec<f64> {
            summary[key]["mean_mm"]
                .as_array()
                .unwrap_or_else(|| panic!("{key} in {summary}"))
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect()
        };
        let truth = mean("calibrated_vs_truth");
        let nominal = mean("nominal");
        eprintln!("{arm}: calibrated vs truth {truth:.3?} mm, nominal vs markers {nominal:.2?} mm");
        assert!(truth.iter().all(|e| *e < 0.3), "{arm}: {truth:?}");
        assert!(nominal.iter().any(|e| *e > 1.0), "{arm}: {nominal:?}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_fields_are_named_and_a_disabled_arm_writes_nothing() {
    let dir = scratch("calib-record-bad");
    let o = dissect(&["calib", "record", "--print-config"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let printed = String::from_utf8_lossy(&o.stdout).into_owned();
    for field in [
        "[robot.sim]",
        "[robot.dvrk]",
        "[markers.aruco]",
        "[record]",
        "samples = 1950",
    ] {
        assert!(printed.contains(field), "{field} missing:\n{printed}");
    }
    let out = dir.join("data.json");
    let cases = [
        ("[robot]\nbackend = \"sim\"\nsped = 1\n", "sped"),
        ("[record]\nsamples = 5\n", "record.samples = 5"),
        (
            "[markers.aruco]\nbase_side_m = -0.04\n[robot]\nbackend = \"dvrk\"\n[markers]\nsource = \"aruco\"\n",
            "markers.aruco.base_side_m = -0.04",
        ),
        (&format!("{SMALL}[robot.sim]\npower_on = false\n"), "enable and home"),
    ];
    for (text, want) in cases {
        let config = write_config(&dir, text);
        let o = dissect(&[
            "calib",
            "record",
            "--config",
            &config,
            "--arm",
            "psm2",
            "--out",
            out.to_str().unwrap(),
        ]);
        assert_eq!(o.status.code(), Some(1), "{text}: {}", stderr(&o));
        assert!(stderr(&o).contains(want), "{text}: {}", stderr(&o));
        assert!(!out.exists(), "{text}: a file was written");
    }
    let o = dissect(&["calib", "record", "--arm", "psm3", "--out", out.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("psm3"), "{}", stderr(&o));
    let o = dissect(&["calib", "record", "--arm", "psm1"]);
    assert_eq!(o.status.code(), Some(2), "--out is required: {}", stderr(&o));
    let _ = std::fs::remove_dir_all(&dir);
}
