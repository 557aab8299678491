//! SGM on synthetic pairs with known disparity, including negative ranges, and input errors.

use stereo::{compute_disparity, GrayImage, PathMode, SgmMatcher, SgmParams, StereoError};

/// Deterministic random texture, blurred a little so subpixel interpolation has slopes.
fn texture(w: usize, h: usize, seed: u32) -> Vec<u8> {
    let mut s = seed;
    let raw: Vec<u8> = (0..w * h)
        .map(|_| {
            s = s.wrapping_mul(1664525).wrapping_add(1013904223);
            (s >> 24) as u8
        })
        .collect();
    (0..w * h)
        .map(|i| {
            let (x, y) = (i % w, i / w);
            let mut acc = 0u32;
            for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                acc += raw[((y + dy) % h) * w + (x + dx) % w] as u32;
            }
            (acc / 4) as u8
        })
        .collect()
}

/// Left and right views of a fronto-parallel textured plane with disparity `shift_px`
/// (`x_right = x_left - shift_px`).
fn shifted_pair(w: usize, h: usize, shift_px: i32) -> (GrayImage, GrayImage) {
    let pad = 64usize;
    let tw = w + 2 * pad;
    let tex = texture(tw, h, 7);
    let view = |offset: i32| {
        let data = (0..h)
            .flat_map(|y| (0..w).map(move |x| (x, y)))
            .map(|(x, y)| tex[y * tw + (x as i32 + pad as i32 + offset) as usize])
            .collect();
        GrayImage::new(w, h, data).unwrap()
    };
    // Right pixel x_r shows the texture point that the left shows at x_r + shift.
    (view(0), view(shift_px))
}

fn share_near(disp: &stereo::Disparity, expected: f32, tol: f32) -> (f64, f64) {
    let valid: Vec<f32> = disp.data().iter().copied().filter(|v| v.is_finite()).collect();
    let good = valid.iter().filter(|v| (**v - expected).abs() <= tol).count();
    (disp.density(), good as f64 / valid.len().max(1) as f64)
}

#[test]
fn negative_disparity_range_finds_negative_shift() {
    let (l, r) = shifted_pair(160, 80, -8);
    for paths in [PathMode::Eight, PathMode::Four] {
        let params = SgmParams {
            min_disp: -16,
            num_disp: 32,
            paths,
            ..SgmParams::default()
        };
        let disp = compute_disparity(&l, &r, &params).unwrap();
        let (density, good) = share_near(&disp, -8.0, 0.25);
        assert!(density > 0.85, "{paths:?}: density {density}");
        assert!(good > 0.99, "{paths:?}: share within 0.25 px of -8: {good}");
        // The right-hand border where x - d leaves the right image must not be matched.
        assert!(disp.get(159, 40).is_none());
    }
}

#[test]
fn positive_shift_with_offset_range() {
    let (l, r) = shifted_pair(160, 80, 21);
    let params = SgmParams {
        min_disp: 10,
        num_disp: 16,
        ..SgmParams::default()
    };
    let disp = compute_disparity(&l, &r, &params).unwrap();
    let (density, good) = share_near(&disp, 21.0, 0.25);
    assert!(density > 0.8 && good > 0.99, "density {density}, good {good}");
    // Pixels with x < d have no match in the right view.
    assert!((0..10).all(|x| disp.get(x, 40).is_none()));
}

#[test]
fn shift_outside_range_is_not_reported_as_a_match_inside_it() {
    // True disparity 40, searched 0..16: whatever survives must not claim 40 and the
    // consistency checks should reject most pixels.
    let (l, r) = shifted_pair(160, 80, 40);
    let disp = compute_disparity(
        &l,
        &r,
        &SgmParams {
            num_disp: 16,
            ..SgmParams::default()
        },
    )
    .unwrap();
    assert!(disp.density() < 0.2, "density {}", disp.density());
}

#[test]
fn results_are_deterministic_and_matcher_reuse_is_exact() {
    let params = SgmParams {
        num_disp: 16,
        ..SgmParams::default()
    };
    let fresh = |l: &GrayImage, r: &GrayImage| compute_disparity(l, r, &params).unwrap();
    let same = |a: &stereo::Disparity, b: &stereo::Disparity| {
        a.size() == b.size() && a.data().iter().zip(b.data()).all(|(x, y)| x.to_bits() == y.to_bits())
    };
    // One matcher through frames that grow, shrink and change content at the same size: each
    // result must equal a fresh matcher's, bit for bit.
    let frames = [
        shifted_pair(96, 48, 3),
        shifted_pair(128, 64, 5),
        shifted_pair(64, 40, 2),
        shifted_pair(64, 40, 7),
    ];
    let mut m = SgmMatcher::new(params.clone()).unwrap();
    for (l, r) in &frames {
        let reused = m.compute(l, r).unwrap();
        assert!(same(&reused, &fresh(l, r)));
        assert!(reused.density() > 0.5);
    }
}

#[test]
fn size_mismatch_is_a_structured_error() {
    let l = GrayImage::filled(64, 32, 0);
    let r = GrayImage::filled(63, 32, 0);
    match compute_disparity(&l, &r, &SgmParams::default()) {
        Err(StereoError::SizeMismatch { left, right }) => {
            assert_eq!(left, (64, 32));
            assert_eq!(right, (63, 32));
        }
        other => panic!("expected SizeMismatch, got {other:?}"),
    }
}

#[test]
fn bad_parameters_are_rejected_by_name() {
    let bad = [
        (
            SgmParams {
                num_disp: 0,
                ..SgmParams::default()
            },
            "num_disp",
        ),
        (
            SgmParams {
                num_disp: 24,
                ..SgmParams::default()
            },
            "num_disp",
        ),
        (
            SgmParams {
                p1: 0,
                ..SgmParams::default()
            },
            "p1",
        ),
        (
            SgmParams {
                p1: 50,
                p2: 50,
                ..SgmParams::default()
            },
            "p2",
        ),
        (
            SgmParams {
                p2: 5000,
                ..SgmParams::default()
            },
            "p2",
        ),
        (
            SgmParams {
                uniqueness_ratio: 100,
                ..SgmParams::default()
            },
            "uniqueness_ratio",
        ),
        (
            SgmParams {
                p2_intensity_scale: Some(-1.0),
                ..SgmParams::default()
            },
            "p2_intensity_scale",
        ),
        (
            SgmParams {
                speckle_range_px: f32::NAN,
                ..SgmParams::default()
            },
            "speckle_range_px",
        ),
    ];
    for (params, field) in bad {
        match SgmMatcher::new(params) {
            Err(StereoError::InvalidParameter { name, .. }) => assert_eq!(name, field),
            other => panic!("expected InvalidParameter({field}), got {other:?}"),
        }
    }
}

#[test]
fn every_kernel_gives_bit_identical_disparities() {
    let l = imaging::read_gray(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/middlebury_aloe/aloeL.jpg"
    ))
    .unwrap()
    .resize_area(320, 277)
    .unwrap();
    let r = imaging::read_gray(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/middlebury_aloe/aloeR.jpg"
    ))
    .unwrap()
    .resize_area(320, 277)
    .unwrap();
    for paths in [PathMode::Eight, PathMode::Four] {
        let params = SgmParams {
            num_disp: 64,
            min_disp: -4,
            paths,
            ..SgmParams::default()
        };
        let mut m = SgmMatcher::new(params).unwrap();
        let auto = m.compute(&l, &r).unwrap();
        assert!(auto.density() > 0.5);
        for kernel in [stereo::Kernel::Avx2, stereo::Kernel::Portable] {
            m.set_kernel(kernel);
            let other = m.compute(&l, &r).unwrap();
            let same = auto
                .data()
                .iter()
                .zip(other.data())
                .all(|(a, b)| a.to_bits() == b.to_bits());
            assert!(same, "{kernel:?} differs from Auto ({paths:?})");
        }
    }
}

#[test]
fn tiny_and_degenerate_inputs_do_not_panic() {
    for (w, h) in [(1, 1), (2, 1), (1, 5), (3, 2), (17, 3)] {
        let tex = texture(w.max(2), h.max(2), 3);
        let img = GrayImage::new(w, h, (0..w * h).map(|i| tex[i]).collect()).unwrap();
        for paths in [PathMode::Eight, PathMode::Four] {
            let params = SgmParams {
                num_disp: 16,
                min_disp: -3,
                paths,
                fill_invalid: true,
                ..SgmParams::default()
            };
            let d = compute_disparity(&img, &img, &params).unwrap();
            assert_eq!(d.size(), (w, h));
        }
    }
    // Every searched disparity points outside the right image: nothing can be matched.
    let (l, r) = shifted_pair(64, 32, 3);
    let params = SgmParams {
        min_disp: 200,
        num_disp: 16,
        ..SgmParams::default()
    };
    assert_eq!(compute_disparity(&l, &r, &params).unwrap().density(), 0.0);
    // Empty images are rejected, not processed.
    let empty = GrayImage::new(0, 0, vec![]).unwrap();
    assert!(matches!(
        compute_disparity(&empty, &empty, &SgmParams::default()),
        Err(StereoError::InvalidParameter { name: "image size", .. })
    ));
}

#[test]
fn thread_count_does_not_change_the_result() {
    let l = imaging::read_gray(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/middlebury_aloe/aloeL.jpg"
    ))
    .unwrap()
    .resize_area(200, 173)
    .unwrap();
    let r = imaging::read_gray(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/middlebury_aloe/aloeR.jpg"
    ))
    .unwrap()
    .resize_area(200, 173)
    .unwrap();
    let params = SgmParams {
        num_disp: 48,
        ..SgmParams::default()
    };
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| compute_disparity(&l, &r, &params).unwrap())
    };
    let one = run(1);
    assert!(one.density() > 0.5);
    for threads in [2, 3, 5] {
        let many = run(threads);
        assert!(
            one.data()
                .iter()
                .zip(many.data())
                .all(|(a, b)| a.to_bits() == b.to_bits()),
            "{threads} threads differ from 1"
        );
    }
}

#[test]
fn params_come_from_config_with_defaults_and_reject_typos() {
    // Partial config: unspecified fields take the defaults.
    let p: SgmParams = serde_json::from_str(r#"{"num_disp": 64, "min_disp": -8, "paths": "four"}"#).unwrap();
    assert_eq!((p.num_disp, p.min_disp, p.paths), (64, -8, PathMode::Four));
    assert_eq!(p.p2, SgmParams::default().p2);
    // Round trip.
    let back: SgmParams = serde_json::from_str(&serde_json::to_string(&p).unwrap()).unwrap();
    assert_eq!(back, p);
    // A misspelt key is an error, not silently ignored.
    assert!(serde_json::from_str::<SgmParams>(r#"{"num_disps": 64}"#).is_err());
    assert!(serde_json::from_str::<stereo::WindowSampling>(r#"{"size_px": 10, "mad": 3}"#).is_err());
}
