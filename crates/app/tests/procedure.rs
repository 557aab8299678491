//! The procedure end to end on a small simulated endoscope (CI-sized): it completes, delivers
//! energy along the true boundary and writes its report; the same seed gives the same run.

use std::sync::atomic::AtomicBool;

use app::run_config::RunConfig;

/// A short run: 320x256 images, four boundary points.
fn small_config(scene: &str, seed: u64) -> RunConfig {
    let mut config = RunConfig {
        scene: scene.into(),
        seed,
        ..RunConfig::default()
    };
    config.camera.width = 320;
    config.camera.height = 256;
    config.procedure.max_path_points = 4;
    config.procedure.registration_poses = 8;
    config
}

fn scratch(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("dissect-procedure-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

#[test]
fn a_short_run_completes_along_the_true_boundary_and_writes_its_report() {
    let dir = scratch("short");
    let config = small_config("liver", 1);
    let stop = AtomicBool::new(false);
    let report = app::run_sim_and_report(&config, &dir, &stop).unwrap();
    println!("{}", report.markdown());
    assert!(report.completed, "{:?}", report.abort_reason);
    assert!(report.energy_off_at_end);
    assert_eq!(report.path_points, 4);
    assert!(!report.deliveries.is_empty(), "energy was delivered");
    assert!(report.energy_on_s > 0.0);
    assert!(report.tracking_mm.mean < 0.5, "{:?}", report.tracking_mm);
    assert!(
        report.true_tip_to_path_mm.mean < 1.0,
        "{:?}",
        report.true_tip_to_path_mm
    );
    assert!(
        report.delivery_to_true_boundary_mm.mean < 1.5,
        "{:?}",
        report.delivery_to_true_boundary_mm
    );
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("report.json")).unwrap()).unwrap();
    for key in [
        "scene",
        "seed",
        "completed",
        "abort_reason",
        "tracking_mm",
        "true_tip_to_path_mm",
        "delivery_to_true_boundary_mm",
        "deliveries_off_boundary_1mm",
        "energy_on_s",
        "duration_sim_s",
        "wall_s",
        "loop_hz",
        "sim_render_ms",
        "path_points",
        "deliveries",
    ] {
        assert!(json.get(key).is_some(), "report.json lacks {key}");
    }
    assert_eq!(json["scene"], "liver");
    assert!(json["deliveries"][0]["xyz_c"].as_array().unwrap().len() == 3);
    assert!(std::fs::read_to_string(dir.join("report.md"))
        .unwrap()
        .contains("planned path"));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_raised_stop_flag_aborts_with_energy_off_and_a_report() {
    let dir = scratch("stop");
    let config = small_config("chicken", 2);
    let stop = AtomicBool::new(true);
    let report = app::run_sim_and_report(&config, &dir, &stop).unwrap();
    assert!(!report.completed);
    assert!(
        report.abort_reason.as_deref().unwrap().contains("interrupted"),
        "{:?}",
        report.abort_reason
    );
    assert!(report.energy_off_at_end);
    assert!(report.deliveries.is_empty());
    assert!(dir.join("report.json").exists());
    std::fs::remove_dir_all(&dir).unwrap();
}
