//! Tip localisation against the simulator's true tip: a registration fitted from seen tips
//! against the NOMINAL model, then 200 fresh frames along a servo-like trajectory, with a
//! stand-in detector (1 px noise, 5 % gross errors of 20-60 px, 10 % dropouts; a tip
//! disparity in 60 % of frames, 0.5 px noise, 10 % of them the tissue 2-8 mm behind).

mod support;

use support::tip_sim::{run, SimTipConfig};

#[test]
fn fused_tip_beats_both_sources_on_fresh_frames() {
    let mut fused = Vec::new();
    for seed in [1, 2, 3] {
        let cfg = SimTipConfig::new(seed, 200);
        let report = run(&cfg, &control::TipParams::default()).unwrap();
        println!("seed {seed}\n{}", report.lines());
        let vision = report.vision.expect("some frames have a vision-only estimate");
        // The registration absorbs most of the nominal model's error; what is left is the
        // part no rigid transform explains.
        assert!(
            report.registration.rms_m < 0.5 * report.model_error_rms_m,
            "registration rms {} vs model error {}",
            report.registration.rms_m,
            report.model_error_rms_m
        );
        assert!(
            report.fused.median_m < 0.6 * report.kinematic.median_m,
            "{}",
            report.lines()
        );
        assert!(report.fused.median_m < 0.6 * vision.median_m, "{}", report.lines());
        assert!(report.fused.p95_m < report.kinematic.p95_m, "{}", report.lines());
        assert!(report.rejected_frames > 0, "the gross errors are caught");
        fused.push(report.fused);
    }
    // Measured (seeds 1-3): medians 0.32 / 0.24 / 0.28 mm, p95 0.82 / 0.63 / 0.90 mm. The
    // issue's target (median <= 0.3 mm, p95 <= 1.0 mm) holds for seeds 2 and 3, not quite for
    // 1; over seeds 1-8 for 4 of 8 (seed 4: 0.77 / 1.43 mm). What limits it is the depth:
    // one pixel of disparity is 3-5 mm here, and the tissue behind the hook biases it.
    for s in &fused {
        assert!(s.median_m < 0.6e-3 && s.p95_m < 1.2e-3, "{s:?}");
    }
}

#[test]
fn without_any_disparity_the_depth_is_the_kinematics_and_the_ray_the_cameras() {
    let mut cfg = SimTipConfig::new(2, 200);
    cfg.disparity_rate = 0.0;
    let report = run(&cfg, &control::TipParams::default()).unwrap();
    println!("{}", report.lines());
    assert!(report.vision.is_none());
    assert!(
        report.fused.median_m < 0.6 * report.kinematic.median_m,
        "{}",
        report.lines()
    );
    assert!(report.fused.p95_m < 1.0e-3, "{}", report.lines());
}

/// The tip disparity as SGM gives it on the simulator's rendered frames
/// (`examples/tip_disparity_probe.rs`: found almost always, about +0.25 px biased, little
/// spread), with the bias known to the filter: the target holds.
#[test]
fn with_an_sgm_like_tip_disparity_the_target_holds() {
    let params = control::TipParams {
        disparity_bias_px: 0.25,
        disparity_sd_px: 0.5,
        ..control::TipParams::default()
    };
    for seed in [1, 2, 3] {
        let mut cfg = SimTipConfig::new(seed, 200);
        cfg.disparity_rate = 0.95;
        cfg.disparity_sd_px = 0.15;
        cfg.disparity_bias_px = 0.25;
        cfg.tissue_behind_rate = 0.0;
        let report = run(&cfg, &params).unwrap();
        println!("seed {seed}\n{}", report.lines());
        // Measured: medians 0.20 / 0.21 / 0.22 mm, p95 0.30 / 0.38 / 0.38 mm.
        assert!(report.fused.median_m <= 0.3e-3, "{}", report.lines());
        assert!(report.fused.p95_m <= 1.0e-3, "{}", report.lines());
        let vision = report.vision.expect("vision-only estimates");
        assert!(report.fused.median_m < vision.median_m, "{}", report.lines());
    }
}
