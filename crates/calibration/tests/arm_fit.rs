//! Arm calibration recovers a known true model from synthetic sweeps.

use calibration::arm::chain::CameraChain;
use calibration::arm::dataset::{Dataset, DatasetFile};
use calibration::arm::evaluate::evaluate;
use calibration::arm::fit::{fit_arm, FitOptions};
use calibration::arm::simulate::{simulate_sweeps, SweepSettings};
use geometry::{Pose, Vector3};
use kinematics::ArmKind;

fn fit_and_evaluate(data: &Dataset, options: &FitOptions) -> calibration::arm::evaluate::Evaluation {
    let report = fit_arm(data, options).unwrap();
    evaluate(data, &report).unwrap()
}

#[test]
fn psm_default_noise_meets_the_accuracy_target() {
    let data = simulate_sweeps(&SweepSettings::new(ArmKind::Psm, 1));
    let table = fit_and_evaluate(&data, &FitOptions::default());
    for axis in 0..3 {
        assert!(table.calibrated.mean_mm[axis] <= 0.25, "{table:#?}");
        // The nominal model is millimetres off, even after registering its frames.
        assert!(table.nominal.mean_mm[axis] > 2.0, "{table:#?}");
    }
    let truth = table.calibrated_vs_truth.clone().unwrap();
    assert!(truth.mean_mm.iter().all(|e| *e < 0.1), "{truth:?}");
    // The predicted uncertainty is of the size of the actual error against the truth.
    for axis in 0..3 {
        let ratio = table.predicted_tip_std_mm[axis] / truth.mean_mm[axis];
        assert!((0.3..4.0).contains(&ratio), "{table:#?}");
    }
}

#[test]
fn ecm_default_noise_meets_the_accuracy_target() {
    let data = simulate_sweeps(&SweepSettings::new(ArmKind::Ecm, 2));
    let table = fit_and_evaluate(&data, &FitOptions::default());
    assert!(table.calibrated.mean_mm.iter().all(|e| *e <= 0.25), "{table:#?}");
    assert!(table.calibrated_vs_truth.unwrap().mean_mm.iter().all(|e| *e < 0.1));
}

#[test]
fn converges_when_the_truth_is_far_from_nominal() {
    for seed in [5, 6, 7] {
        let mut settings = SweepSettings::new(ArmKind::Psm, seed);
        settings.perturbation = settings.perturbation.scaled(4.0);
        let data = simulate_sweeps(&settings);
        let table = fit_and_evaluate(&data, &FitOptions::default());
        assert!(table.nominal.max_mm > 30.0, "seed {seed}: {table:#?}");
        assert!(
            table.calibrated.mean_mm.iter().all(|e| *e <= 0.25),
            "seed {seed}: {table:#?}"
        );
    }
}

#[test]
fn huber_loss_resists_outlier_frames() {
    let mut data = simulate_sweeps(&SweepSettings::new(ArmKind::Psm, 9));
    // Every 25th stop was mis-detected by 15 mm (4% outliers).
    for (k, s) in data.samples.iter_mut().enumerate() {
        if k % 25 == 7 {
            s.g_rt.translation += Vector3::new(0.015, -0.01, 0.005);
        }
    }
    let plain = fit_and_evaluate(&data, &FitOptions::default());
    let robust_options = FitOptions {
        huber: Some(0.002),
        ..FitOptions::default()
    };
    let report = fit_arm(&data, &robust_options).unwrap();
    let robust = evaluate(&data, &report).unwrap();
    let worst = |e: &[f64; 3]| e.iter().cloned().fold(0.0, f64::max);
    let plain_truth = plain.calibrated_vs_truth.unwrap();
    let robust_truth = robust.calibrated_vs_truth.clone().unwrap();
    assert!(worst(&robust.calibrated.mean_mm) <= 0.25, "{robust:#?}");
    assert!(
        worst(&robust_truth.mean_mm) * 3.0 < worst(&plain_truth.mean_mm),
        "{plain_truth:?} vs {robust_truth:?}"
    );
    assert!(
        report.outliers >= data.samples.len() / 25 - 1,
        "{} outliers found",
        report.outliers
    );
}

#[test]
fn simulation_is_deterministic_in_its_seed() {
    let a = simulate_sweeps(&SweepSettings::new(ArmKind::Ecm, 4))
        .to_file()
        .to_json();
    let b = simulate_sweeps(&SweepSettings::new(ArmKind::Ecm, 4))
        .to_file()
        .to_json();
    let c = simulate_sweeps(&SweepSettings::new(ArmKind::Ecm, 5))
        .to_file()
        .to_json();
    assert_eq!(a, b);
    assert_ne!(a, c);
}

#[test]
fn dataset_files_round_trip_and_bad_fields_are_named() {
    let mut settings = SweepSettings::new(ArmKind::Ecm, 4);
    settings.samples = 80;
    settings.heldout = 5;
    let data = simulate_sweeps(&settings);
    let text = data.to_file().to_json();
    let back = DatasetFile::from_json(&text).unwrap().validate().unwrap();
    assert_eq!(back.samples.len(), data.samples.len());
    assert!(back.truth.is_some());

    let mut file = data.to_file();
    file.samples[12].q.pop();
    let err = file.validate().unwrap_err().to_string();
    assert!(
        err.contains("samples[12].q") && err.contains("3 joint values, expected 4"),
        "{err}"
    );

    let mut file = data.to_file();
    file.heldout[3].g_rt.rotation[1][1] = 3.0;
    let err = file.validate().unwrap_err().to_string();
    assert!(err.contains("heldout[3].g_rt.rotation"), "{err}");

    let mut file = data.to_file();
    file.samples[2].q[1] = f64::NAN;
    assert!(file.validate().unwrap_err().to_string().contains("samples[2].q[1]"));

    let mut file = data.to_file();
    file.arm = "mtm".into();
    assert!(file.validate().unwrap_err().to_string().contains("'mtm'"));

    let err = DatasetFile::from_json("{\"arm\":\"psm\",\"samples\":[{\"q\":[0.1]}]}")
        .unwrap_err()
        .to_string();
    assert!(err.contains("g_rt"), "{err}");
}

#[test]
fn missing_sweeps_are_reported() {
    let mut settings = SweepSettings::new(ArmKind::Ecm, 4);
    settings.samples = 200;
    let mut data = simulate_sweeps(&settings);
    // Drop the insertion sweep.
    data.samples.retain(|s| s.q[2] == 0.0);
    let err = fit_arm(&data, &FitOptions::default()).unwrap_err().to_string();
    assert!(err.contains("joint 3"), "{err}");
}

#[test]
fn helper_frame_chain_puts_the_psm_tip_in_the_camera_frame() {
    // Two simulated arms in one world; the chain from calibrated models matches the truth.
    let psm_data = simulate_sweeps(&SweepSettings::new(ArmKind::Psm, 21));
    let ecm_data = simulate_sweeps(&SweepSettings::new(ArmKind::Ecm, 22));
    let psm = fit_arm(&psm_data, &FitOptions::default()).unwrap().model;
    let ecm = fit_arm(&ecm_data, &FitOptions::default()).unwrap().model;
    // World layout: S (ECM base marker) -> H (helper) -> R (PSM base marker).
    let g_sh = Pose::new(
        geometry::so3_exp(&Vector3::new(0.1, -0.4, 0.2)),
        Vector3::new(0.2, 0.05, -0.1),
    );
    let g_hr = Pose::new(
        geometry::so3_exp(&Vector3::new(-0.3, 0.2, 0.9)),
        Vector3::new(-0.1, 0.25, 0.02),
    );
    let chain = CameraChain { ecm, g_sh, g_hr, psm };
    let (psm_truth, ecm_truth) = (psm_data.truth.unwrap(), ecm_data.truth.unwrap());
    let mut worst: f64 = 0.0;
    for (s_psm, s_ecm) in psm_data.heldout.iter().zip(&ecm_data.heldout).take(50) {
        let truth = ecm_truth.g_rt(&s_ecm.q).inverse() * g_sh * g_hr * psm_truth.g_rt(&s_psm.q);
        let estimate = chain.g_et(&s_ecm.q, &s_psm.q);
        worst = worst.max((estimate.translation - truth.translation).norm());
        let via_base = chain.g_er(&s_ecm.q) * chain.psm.fk(&s_psm.q);
        assert!((via_base.translation - estimate.translation).norm() < 1e-12);
    }
    assert!(worst < 1e-3, "worst camera-frame tip error {worst} m");
}
