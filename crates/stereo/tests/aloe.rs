//! SGM accuracy on Middlebury Aloe at half size (641x555, 128 disparities, min_disp 0).
//!
//! Figure of merit: of all pixels with ground truth, the share missing or off by more than
//! 2 px. OpenCV StereoSGBM scores 32.6 % on this pair (640x480); the brief's target is 15 %.

use std::path::PathBuf;
use stereo::{evaluate, load_gray, load_middlebury_gt, Accuracy, GrayImage, PathMode, SgmParams};

fn data(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/middlebury_aloe")
        .join(name)
}

fn half_size_pair() -> (GrayImage, GrayImage, stereo::Disparity) {
    let l = load_gray(data("aloeL.jpg")).expect("left image");
    let r = load_gray(data("aloeR.jpg")).expect("right image");
    let (w, h) = (l.width() / 2, l.height() / 2);
    assert_eq!((w, h), (641, 555));
    let gt = load_middlebury_gt(data("aloeGT.png"), w, h).expect("ground truth");
    (l.resize_area(w, h).unwrap(), r.resize_area(w, h).unwrap(), gt)
}

fn run(params: SgmParams) -> Accuracy {
    let (l, r, gt) = half_size_pair();
    let disp = stereo::compute_disparity(&l, &r, &params).expect("sgm");
    let acc = evaluate(&disp, &gt, 2.0).unwrap();
    eprintln!("{:?} fill={} -> {acc:?}", params.paths, params.fill_invalid);
    acc
}

#[test]
fn ground_truth_is_decoded_at_half_scale() {
    let gt = load_middlebury_gt(data("aloeGT.png"), 641, 555).unwrap();
    // About 3.5 % unknown at full size; values are full-size disparities (max 211) halved.
    let unknown = 1.0 - gt.density();
    assert!((0.02..0.05).contains(&unknown), "unknown share {unknown}");
    let max = gt.data().iter().copied().filter(|v| v.is_finite()).fold(0f32, f32::max);
    assert!((100.0..=105.5).contains(&max), "max gt disparity {max}");
}

#[test]
fn eight_paths_with_fill_beats_target() {
    // Measured 4.45 % bad, 100 % dense.
    let acc = run(SgmParams {
        fill_invalid: true,
        ..SgmParams::default()
    });
    assert!(acc.bad_fraction <= 0.15, "target 15 %: {acc:?}");
    assert!(acc.bad_fraction <= 0.050, "measured 4.45 %: {acc:?}");
    assert!(acc.density > 0.999);
}

#[test]
fn eight_paths_without_fill_marks_unreliable_pixels_invalid() {
    // Measured 17.1 % missing-or-bad at 84.1 % density; 1.4 % bad among filled pixels.
    let acc = run(SgmParams::default());
    assert!(acc.bad_fraction <= 0.18, "{acc:?}");
    assert!(acc.density >= 0.83, "{acc:?}");
    assert!(acc.bad_fraction_of_filled <= 0.02, "{acc:?}");
}

#[test]
fn four_paths_with_fill() {
    // Measured 4.51 %.
    let acc = run(SgmParams {
        paths: PathMode::Four,
        fill_invalid: true,
        ..SgmParams::default()
    });
    assert!(acc.bad_fraction <= 0.055, "{acc:?}");
}

#[test]
fn four_paths_without_fill() {
    // Measured 17.3 % missing-or-bad at 83.9 % density; 1.4 % bad among filled pixels.
    let acc = run(SgmParams {
        paths: PathMode::Four,
        ..SgmParams::default()
    });
    assert!(acc.bad_fraction <= 0.18, "{acc:?}");
    assert!(acc.density >= 0.83, "{acc:?}");
    assert!(acc.bad_fraction_of_filled <= 0.02, "{acc:?}");
}
