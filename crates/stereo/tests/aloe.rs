//! SGM accuracy on Middlebury Aloe at half size (641x555, 128 disparities, min_disp 0).
//!
//! Figure of merit: of all pixels with ground truth, the share missing or off by more than
//! 2 px. OpenCV StereoSGBM scores 32.6 % on this pair (640x480); the brief's target is 15 %.
//!
//! Why the default (invalid marking on, no fill) scores 17.1 % and no conservative setting can
//! score 15 %: 14.1 % of the ground-truth pixels are not visible in the right view at all
//! (occluded by a nearer leaf, or left of the right image's border; [`stereo::occlusion_mask`]).
//! A matcher that marks what it cannot observe as invalid counts every one of them as
//! "missing", so it needs the remaining 85.9 % almost perfect (under 1 % missing or bad) to
//! reach 15 %. The default leaves 87.6 % of the unobservable pixels invalid and gets the visible
//! ones 95.9 % dense with 0.8 % bad among those matched (4.9 % missing or bad). Loosening every
//! check (uniqueness 0, left-right 4 px, no speckle filter; P2 200, scale 16) reaches only 15.6 %, by
//! giving 31 % of the unobservable pixels (mostly wrong) values and tripling the error among
//! matched pixels (4.6 %); the reference SGM's 15.0 % at 98.6 % density likewise guesses in
//! occlusions. Filling invalid pixels with the background disparity (`fill_invalid`, CLI
//! `--fill`) is the configuration that meets the target: 4.45 %, 100 % dense.
//! `cargo run --release -p dissect-stereo --example sgm_compare -- --size half --only 8 [flags]`
//! prints these splits for any setting.
//!
//! The figures above are those of the default before issue 24 (census on the raw views, p1/p2
//! 10/120; [`previous_default`], still asserted here). The default now smooths the views
//! before the census and has p1/p2 20/240, which makes noisy, flat tissue (noise 5 grey levels)
//! 0.85 dense instead of 0.37 (see `tests/noisy_tissue.rs` and the `sim` example
//! `sgm_density`) and costs Aloe, well textured and clean, a little at its many depth edges:
//! 17.2 % missing-or-bad at 84.2 % density (1.7 % bad among matched), 5.6 % with fill. The
//! larger p1 accounts for most of it (smoothing alone: 17.2 % and 1.4 %, 4.6 % with fill);
//! p1/p2 30/400 would make the noisiest tissue denser still but costs Aloe 17.6 % and 7.1 %.

use std::path::PathBuf;
use stereo::{evaluate, evaluate_where, load_middlebury_gt, occlusion_mask, Accuracy, GrayImage, PathMode, SgmParams};

fn data(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/middlebury_aloe")
        .join(name)
}

fn half_size_pair() -> (GrayImage, GrayImage, stereo::Disparity) {
    let l = imaging::read_gray(data("aloeL.jpg")).expect("left image");
    let r = imaging::read_gray(data("aloeR.jpg")).expect("right image");
    let (w, h) = (l.width() / 2, l.height() / 2);
    assert_eq!((w, h), (641, 555));
    let gt = load_middlebury_gt(data("aloeGT.png"), w, h).expect("ground truth");
    (l.resize_area(w, h).unwrap(), r.resize_area(w, h).unwrap(), gt)
}

/// The default before issue 24 (`sgm_compare -- --no-smoothing --p1 10 --p2 120`).
fn previous_default() -> SgmParams {
    SgmParams {
        census_smoothing: false,
        p1: 10,
        p2: 120,
        ..SgmParams::default()
    }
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
        ..previous_default()
    });
    assert!(acc.bad_fraction <= 0.15, "target 15 %: {acc:?}");
    assert!(acc.bad_fraction <= 0.050, "measured 4.45 %: {acc:?}");
    assert!(acc.density > 0.999);
    // The default: measured 5.56 %.
    let acc = run(SgmParams {
        fill_invalid: true,
        ..SgmParams::default()
    });
    assert!(acc.bad_fraction <= 0.06, "measured 5.56 %: {acc:?}");
    assert!(acc.density > 0.999);
}

#[test]
fn default_without_fill() {
    // Measured 17.22 % missing-or-bad at 84.2 % density, 1.70 % bad among filled.
    let acc = run(SgmParams::default());
    assert!(acc.bad_fraction <= 0.175, "measured 17.22 %: {acc:?}");
    assert!(acc.density >= 0.835, "{acc:?}");
    assert!(acc.bad_fraction_of_filled <= 0.02, "{acc:?}");
}

#[test]
fn eight_paths_without_fill_marks_unreliable_pixels_invalid() {
    // The previous default. Measured 17.10 % missing-or-bad at 84.1 % density; 1.43 % bad among
    // filled pixels. Of the 14.1 % of ground-truth pixels the right view cannot see, 87.6 %
    // are left invalid; the visible ones score 4.88 % missing-or-bad at 95.9 % density
    // (0.79 % bad among filled).
    let (l, r, gt) = half_size_pair();
    let disp = stereo::compute_disparity(&l, &r, &previous_default()).expect("sgm");
    let acc = evaluate(&disp, &gt, 2.0).unwrap();
    let hidden = occlusion_mask(&gt);
    let visible: Vec<bool> = hidden.iter().map(|h| !h).collect();
    let occ = evaluate_where(&disp, &gt, &hidden, 2.0).unwrap();
    let vis = evaluate_where(&disp, &gt, &visible, 2.0).unwrap();
    let hidden_share = occ.gt_pixels as f64 / acc.gt_pixels as f64;
    eprintln!("default -> {acc:?}\n  unobservable {hidden_share:.4}: {occ:?}\n  visible: {vis:?}");
    assert!(acc.bad_fraction <= 0.1725, "measured 17.10 %: {acc:?}");
    assert!(acc.density >= 0.835, "{acc:?}");
    assert!(acc.bad_fraction_of_filled <= 0.016, "{acc:?}");
    // The floor any conservative matcher faces: these pixels have no match to find, so
    // marking them all invalid alone costs 14.1 % of the 15 % allowed.
    assert!((0.135..0.145).contains(&hidden_share), "{hidden_share}");
    // Invalid marking means something: most unobservable pixels are invalid, most visible
    // ones are matched, and matched ones are right.
    assert!(occ.density <= 0.135, "{occ:?}");
    assert!(vis.bad_fraction <= 0.052, "{vis:?}");
    assert!(vis.density >= 0.955, "{vis:?}");
    assert!(vis.bad_fraction_of_filled <= 0.01, "{vis:?}");
}

#[test]
fn four_paths_with_fill() {
    // Measured 4.44 % (previous default), 5.12 % (default).
    let acc = run(SgmParams {
        paths: PathMode::Four,
        fill_invalid: true,
        ..previous_default()
    });
    assert!(acc.bad_fraction <= 0.055, "{acc:?}");
    let acc = run(SgmParams {
        paths: PathMode::Four,
        fill_invalid: true,
        ..SgmParams::default()
    });
    assert!(acc.bad_fraction <= 0.055, "{acc:?}");
}

#[test]
fn four_paths_without_fill() {
    // Measured 17.2 % missing-or-bad at 84.1 % density; 1.6 % bad among filled pixels
    // (previous default: 17.3 %, 83.9 %, 1.4 %).
    let acc = run(SgmParams {
        paths: PathMode::Four,
        ..SgmParams::default()
    });
    assert!(acc.bad_fraction <= 0.18, "{acc:?}");
    assert!(acc.density >= 0.83, "{acc:?}");
    assert!(acc.bad_fraction_of_filled <= 0.02, "{acc:?}");
}
