//! The PSM calibrated from simulated marker sweeps recorded through the devices traits:
//! against the arm's TRUE kinematics (up to the base marker's frame), and the cache.

use std::sync::atomic::AtomicBool;

use app::arm_calibration::{fit_working_point, load_or_calibrate, record_sweeps, RecordSettings, Rig};
use devices::{wait_while_busy, Arm};
use kinematics::{calibration_sweep_ranges, ArmKind, PoeModel, PsmTool};
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use sim::markers::{MarkerMount, SimMarkerTracker};
use sim::scene::SceneKind;
use sim::world::{SharedArm, SimWorld, WorldOptions};

fn world(seed: u64) -> (SimWorld, SharedArm) {
    let world = SimWorld::new(&WorldOptions::new(SceneKind::Liver, seed)).unwrap();
    let mut psm = world.psm.clone().unwrap();
    psm.enable().unwrap();
    psm.home().unwrap();
    wait_while_busy(&mut psm, &world.clock, 0.01, 20.0).unwrap();
    (world, psm)
}

fn settings() -> RecordSettings {
    RecordSettings {
        samples: 600,
        frames_averaged: 5,
        heldout: 30,
        ..RecordSettings::default()
    }
}

/// RMS distance (mm) between the two models' tips over random readings, after the best rigid
/// map between their base frames (the fitted model lives in the base marker's frame).
fn tip_rms_mm(fitted: &PoeModel, truth: &PoeModel, seed: u64) -> f64 {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let ranges = calibration_sweep_ranges(ArmKind::Psm);
    let (mut a, mut b) = (Vec::new(), Vec::new());
    for _ in 0..200 {
        let q: Vec<f64> = ranges.iter().map(|(lo, hi)| rng.random_range(*lo..=*hi)).collect();
        a.push(fitted.fk(&q).translation);
        b.push(truth.fk(&q).translation);
    }
    let reg = control::register_camera_to_arm(&a, &b).unwrap();
    reg.rms_m * 1e3
}

#[test]
fn sweeps_through_the_traits_recover_the_true_working_point() {
    let (world, mut psm) = world(3);
    let truth: PoeModel = psm.with(|a| a.true_model().clone());
    let nominal = psm.with(|a| a.config().nominal_model());
    let mount = MarkerMount::default();
    let mut tracker = SimMarkerTracker::new(psm.clone(), mount.clone(), 11);
    let rig = Rig {
        arm: &mut psm,
        tracker: &mut tracker,
        clock: &world.clock,
        stop: &AtomicBool::new(false),
    };
    let data = record_sweeps(rig, ArmKind::Psm, Some(PsmTool::Hook), &settings(), 5).unwrap();
    assert_eq!(data.samples.len(), 600);
    assert_eq!(data.heldout.len(), 30);
    // With the clip's true mount the working point is found to the marker noise...
    let exact = fit_working_point(&data, &tracker.true_g_dt(), 0.0).unwrap();
    let exact_mm = tip_rms_mm(&exact.model, &truth, 1);
    // ...with the drawing's, within the clip's mounting error (0.2 mm, 0.3 deg per axis).
    let drawn = fit_working_point(&data, &mount.g_dt_nominal, 0.0).unwrap();
    let drawn_mm = tip_rms_mm(&drawn.model, &truth, 1);
    let nominal_mm = tip_rms_mm(&nominal, &truth, 1);
    eprintln!(
        "working point rms: exact mount {exact_mm:.3} mm, drawn mount {drawn_mm:.3} mm, nominal {nominal_mm:.2} mm"
    );
    assert!(exact_mm < 0.2, "{exact_mm}");
    assert!(drawn_mm < 0.6, "{drawn_mm}");
    assert!(nominal_mm > 3.0, "{nominal_mm}");
    let s = &drawn.summary;
    assert!(s.heldout_mean_mm.iter().all(|e| *e < 0.3), "{s:?}");
    assert!(s.nominal_heldout_mean_mm.iter().any(|e| *e > 2.0), "{s:?}");
}

#[test]
fn a_recording_stops_at_a_disabled_arm_and_at_ctrl_c() {
    let (world, mut psm) = world(4);
    psm.disable().unwrap();
    let mut tracker = SimMarkerTracker::new(psm.clone(), MarkerMount::default(), 1);
    let never = AtomicBool::new(false);
    let rig = Rig {
        arm: &mut psm,
        tracker: &mut tracker,
        clock: &world.clock,
        stop: &never,
    };
    let err = record_sweeps(rig, ArmKind::Psm, Some(PsmTool::Hook), &settings(), 1).unwrap_err();
    assert!(format!("{err:#}").contains("enabled"), "{err:#}");
    psm.enable().unwrap();
    let raised = AtomicBool::new(true);
    let rig = Rig {
        arm: &mut psm,
        tracker: &mut tracker,
        clock: &world.clock,
        stop: &raised,
    };
    let err = record_sweeps(rig, ArmKind::Psm, Some(PsmTool::Hook), &settings(), 1).unwrap_err();
    assert!(format!("{err:#}").contains("interrupted"), "{err:#}");
}

#[test]
fn the_fit_is_cached_and_refitted_when_the_settings_change() {
    let dir = std::env::temp_dir().join(format!("dissect-arm-cal-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let (world, psm) = world(5);
    let record = |settings: RecordSettings| {
        let mut psm = psm.clone();
        let world = &world;
        move || {
            let mount = MarkerMount::default();
            let mut tracker = SimMarkerTracker::new(psm.clone(), mount.clone(), 2);
            let rig = Rig {
                arm: &mut psm,
                tracker: &mut tracker,
                clock: &world.clock,
                stop: &AtomicBool::new(false),
            };
            let data = record_sweeps(rig, ArmKind::Psm, Some(PsmTool::Hook), &settings, 3)?;
            fit_working_point(&data, &mount.g_dt_nominal, 0.0)
        }
    };
    let first = load_or_calibrate(&dir, "arm", &settings(), 3, record(settings())).unwrap();
    assert_eq!(first.summary.source, "fitted");
    let cached = load_or_calibrate(&dir, "arm", &settings(), 3, || panic!("must not record again")).unwrap();
    assert_eq!(cached.summary.source, "cached");
    let q = vec![0.1, -0.2, 0.12, 0.3, 0.2, -0.1];
    let d: Vector3<f64> = cached.model.fk(&q).translation - first.model.fk(&q).translation;
    assert!(d.norm() < 1e-12, "{d}");
    let other = RecordSettings {
        frames_averaged: 3,
        ..settings()
    };
    let refit = load_or_calibrate(&dir, "arm", &other, 3, record(other.clone())).unwrap();
    assert!(refit.summary.source.starts_with("refitted"), "{}", refit.summary.source);
    // An edited model file is not trusted.
    let path = dir.join(app::arm_calibration::CALIBRATION_FILE);
    let text = std::fs::read_to_string(&path).unwrap().replacen('1', "2", 1);
    std::fs::write(&path, text).unwrap();
    let again = load_or_calibrate(&dir, "arm", &other, 3, record(other.clone())).unwrap();
    assert!(again.summary.source.contains("changed"), "{}", again.summary.source);
    let _ = std::fs::remove_dir_all(&dir);
}
