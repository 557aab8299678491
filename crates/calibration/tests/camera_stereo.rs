//! Camera and stereo calibration on the real OpenCV sample chessboards
//! (`tests/data/stereo_calib`, 13 pairs, 9x6 inner corners, square = 1 unit): figures against
//! OpenCV's, rectification, files, and rejection of bad input.

use std::path::PathBuf;
use std::sync::OnceLock;
use std::time::Instant;

use calibration::camera::{
    calibrate_stereo, calibrate_stereo_points, find_chessboard, BoardSize, CameraError, ChessboardOptions,
    StereoCalibration, StereoOptions, Views,
};
use imaging::{read_gray as load_gray, ImageError, RgbImage};
use nalgebra::Vector2;
use stereo::{rectify_pair, rectify_points, RectifyOptions, StereoError};

/// OpenCV 4.14 / 5.1 on the same images (see tests/data/stereo_calib/SOURCES.md).
const OPENCV_RMS_LEFT: f64 = 0.408;
const OPENCV_RMS_RIGHT: f64 = 0.458;
const OPENCV_RMS_STEREO: f64 = 0.447;
const OPENCV_BASELINE: f64 = 3.345;

fn data_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/stereo_calib")
}

const IDS: [u32; 13] = [1, 2, 3, 4, 5, 6, 7, 8, 9, 11, 12, 13, 14];

fn pair_paths() -> (Vec<PathBuf>, Vec<PathBuf>) {
    let d = data_dir();
    (
        IDS.iter().map(|i| d.join(format!("left{i:02}.jpg"))).collect(),
        IDS.iter().map(|i| d.join(format!("right{i:02}.jpg"))).collect(),
    )
}

fn board() -> BoardSize {
    BoardSize::new(9, 6).unwrap()
}

fn calibration() -> &'static StereoCalibration {
    static CAL: OnceLock<StereoCalibration> = OnceLock::new();
    CAL.get_or_init(|| {
        let (l, r) = pair_paths();
        let t = Instant::now();
        let cal = calibrate_stereo(Views::Paths(&l), Views::Paths(&r), board(), 1.0, &StereoOptions::default())
            .expect("calibration");
        eprintln!(
            "detected and calibrated in {:.2} s: rms left {:.4} right {:.4} stereo {:.4} px, baseline {:.4}, pairs {:?}",
            t.elapsed().as_secs_f64(),
            cal.rms_left_px,
            cal.rms_right_px,
            cal.rms_stereo_px,
            cal.baseline_m(),
            cal.pairs_used
        );
        cal
    })
}

type Corners = Vec<Vec<Vector2<f64>>>;

fn opencv_corners() -> (Corners, Corners) {
    let text = std::fs::read_to_string(data_dir().join("opencv_corners.json")).unwrap();
    let j: serde_json::Value = serde_json::from_str(&text).unwrap();
    let get = |k: &str| -> Corners {
        j[k].as_array()
            .unwrap()
            .iter()
            .map(|v| {
                v.as_array()
                    .unwrap()
                    .iter()
                    .map(|p| Vector2::new(p[0].as_f64().unwrap(), p[1].as_f64().unwrap()))
                    .collect()
            })
            .collect()
    };
    (get("left"), get("right"))
}

fn within(got: f64, want: f64, tol: f64) -> bool {
    ((got - want) / want).abs() <= tol
}

#[test]
fn calibration_maths_reproduce_opencv_on_its_corners() {
    // OpenCV's own corners (its order: columns of 6, which our 9x6 object points read as a
    // 6x9 board; any consistent planar numbering calibrates the same).
    let (l, r) = opencv_corners();
    let b = BoardSize::new(9, 6).unwrap();
    let mut options = StereoOptions::default();
    options.calibration.outlier_median_factor = None;
    let cal = calibrate_stereo_points(b, 1.0, &l, &r, 640, 480, &options).unwrap();
    eprintln!(
        "on OpenCV's corners: rms left {:.5} right {:.5} stereo {:.5} px, baseline {:.5}",
        cal.rms_left_px,
        cal.rms_right_px,
        cal.rms_stereo_px,
        cal.baseline_m()
    );
    assert!(within(cal.rms_left_px, OPENCV_RMS_LEFT, 0.02), "{}", cal.rms_left_px);
    assert!(within(cal.rms_right_px, OPENCV_RMS_RIGHT, 0.02), "{}", cal.rms_right_px);
    assert!(
        within(cal.rms_stereo_px, OPENCV_RMS_STEREO, 0.02),
        "{}",
        cal.rms_stereo_px
    );
    assert!(within(cal.baseline_m(), OPENCV_BASELINE, 0.003), "{}", cal.baseline_m());
    // OpenCV's rectified focal length there: 538.805 px (mean of the two fy).
    assert!((cal.rectification.focal_px() - 538.805).abs() < 0.01);
}

/// Our corners of every view, in our row-major order (right views as found, not yet aligned
/// with the left ones).
fn our_corners() -> &'static (Corners, Corners) {
    static C: OnceLock<(Corners, Corners)> = OnceLock::new();
    C.get_or_init(|| {
        let (lp, rp) = pair_paths();
        let opts = ChessboardOptions::default();
        let find = |p: &PathBuf| find_chessboard(&load_gray(p).unwrap(), board(), &opts, "view").unwrap();
        (lp.iter().map(find).collect(), rp.iter().map(find).collect())
    })
}

/// `cv`'s corners put in the order of `ours` (each of ours takes the nearest of OpenCV's).
fn in_our_order(cv: &Corners, ours: &Corners) -> Corners {
    cv.iter()
        .zip(ours)
        .map(|(c, o)| {
            o.iter()
                .map(|p| {
                    *c.iter()
                        .min_by(|a, b| (*a - p).norm().total_cmp(&(*b - p).norm()))
                        .unwrap()
                })
                .collect()
        })
        .collect()
}

/// Per-corner reprojection residuals (px) of a set of views under its own calibration.
fn own_fit_residuals(views: &Corners) -> Vec<Vec<f64>> {
    let object = board().object_points(1.0);
    let options = calibration::camera::CalibrationOptions {
        outlier_median_factor: None,
        ..Default::default()
    };
    let cal = calibration::camera::calibrate_camera(&object, views, 640, 480, &options).unwrap();
    views
        .iter()
        .zip(&cal.poses)
        .map(|(v, g)| {
            v.iter()
                .zip(&object)
                .map(|(p, x)| (cal.camera.project(&(g.rotation * x + g.translation)).unwrap() - p).norm())
                .collect()
        })
        .collect()
}

/// Why our baseline is 0.5 % below OpenCV's 3.345 squares: OpenCV's figure rests on 26 of its
/// 1404 corners, all on the board's outermost columns, that sit 1-6 px from where the image
/// puts them. The evidence, each measured here (`examples/corner_study.rs` prints more):
/// - the two corner sets agree to 0.05-0.27 px (mean per view) everywhere else;
/// - under its own calibration each of those OpenCV corners misses its reprojection by
///   0.3-4.8 px, where ours at the same corners miss by at most 0.45 px;
/// - our refinement started at OpenCV's position returns to our corner (< 0.01 px) for most of
///   them: OpenCV's positions are not where the gradient-orthogonality criterion (the one
///   `cornerSubPix` also solves) is met;
/// - OpenCV's corners with just those 26 replaced by ours give our baseline (3.328), not 3.345.
///   Our baseline does not depend on how we refine: half windows 3 to 7, or no refinement at
///   all (calib-targets' own corners), all give 3.3277-3.3287.
///
/// So the 0.3 % target against 3.345 cannot be met honestly; what is met is agreement with
/// OpenCV's maths on OpenCV's corners (`calibration_maths_reproduce_opencv_on_its_corners`) and,
/// here, agreement within 0.3 % with OpenCV's corners once their misplaced ones are corrected.
#[test]
fn opencv_baseline_rests_on_its_misplaced_edge_corners() {
    let (ol, or) = our_corners();
    let (cl, cr) = opencv_corners();
    let (cl, cr) = (in_our_order(&cl, ol), in_our_order(&cr, or));
    let mut disputed = Vec::new(); // (side, view, corner)
    for (side, c, o) in [(0, &cl, ol), (1, &cr, or)] {
        for v in 0..13 {
            let d: Vec<f64> = c[v].iter().zip(&o[v]).map(|(a, b)| (a - b).norm()).collect();
            let mean = d.iter().sum::<f64>() / 54.0;
            assert!(mean < 0.6, "side {side} view {v}: mean {mean}");
            disputed.extend(
                d.iter()
                    .enumerate()
                    .filter(|(_, x)| **x > 1.0)
                    .map(|(k, _)| (side, v, k)),
            );
        }
    }
    eprintln!("{} corners more than 1 px apart: {disputed:?}", disputed.len());
    assert!((20..=32).contains(&disputed.len()), "{}", disputed.len());
    assert!(
        disputed.iter().all(|(_, _, k)| k % 9 == 0 || k % 9 == 8),
        "outermost columns only"
    );

    let res = [
        (own_fit_residuals(&cl), own_fit_residuals(ol)),
        (own_fit_residuals(&cr), own_fit_residuals(or)),
    ];
    let (mut cv_sum, mut our_sum, mut our_max) = (0.0, 0.0, 0f64);
    for &(side, v, k) in &disputed {
        cv_sum += res[side].0[v][k];
        our_sum += res[side].1[v][k];
        our_max = our_max.max(res[side].1[v][k]);
    }
    let n = disputed.len() as f64;
    eprintln!(
        "their own-fit residuals there: OpenCV's mean {:.2} px, ours mean {:.2} px (max {our_max:.2})",
        cv_sum / n,
        our_sum / n
    );
    assert!(cv_sum > 5.0 * our_sum, "{cv_sum} vs {our_sum}");
    assert!(our_max < 0.5, "{our_max}");

    let (lp, rp) = pair_paths();
    let mut home = 0;
    for &(side, v, k) in &disputed {
        let (img, start, ours) = match side {
            0 => (load_gray(&lp[v]).unwrap(), cl[v][k], ol[v][k]),
            _ => (load_gray(&rp[v]).unwrap(), cr[v][k], or[v][k]),
        };
        let mut q = [start];
        calibration::camera::refine_corners(&img, &mut q, 5, 40, 0.001);
        if (q[0] - ours).norm() < 0.01 {
            home += 1;
        }
    }
    eprintln!("{home} of {} return to our corner from OpenCV's", disputed.len());
    assert!(home * 4 >= disputed.len() * 3, "{home}");

    let fixed = |c: &Corners, o: &Corners, side: usize| -> Corners {
        let mut c = c.clone();
        for &(s, v, k) in &disputed {
            if s == side {
                c[v][k] = o[v][k];
            }
        }
        c
    };
    let mut options = StereoOptions::default();
    options.calibration.outlier_median_factor = None;
    let corrected = calibrate_stereo_points(board(), 1.0, &fixed(&cl, ol, 0), &fixed(&cr, or, 1), 640, 480, &options)
        .unwrap()
        .baseline_m();
    let ours = calibration().baseline_m();
    eprintln!("baseline: OpenCV 3.345, OpenCV with those corners corrected {corrected:.4}, ours {ours:.4}");
    assert!(!within(corrected, OPENCV_BASELINE, 0.003), "{corrected}");
    assert!(within(ours, corrected, 0.003), "{ours} vs {corrected}");
    assert!(
        within(ours, corrected, 0.001),
        "measured 3.3281 vs 3.3283: {ours} vs {corrected}"
    );
}

#[test]
fn end_to_end_figures_on_the_real_set() {
    let cal = calibration();
    let summary = serde_json::to_value(cal.summary()).unwrap();
    eprintln!("{summary}");
    assert_eq!(summary["pairs_used"], 13);
    assert_eq!(cal.pairs_used.len(), 13, "all 13 pairs found and kept");
    assert!(cal.pairs_without_board.is_empty());
    // Our corners are more precise than OpenCV's (which cornerSubPix pulls off several corners
    // next to the board's edge by 1-6 px), so the RMS errors are well below OpenCV's.
    assert!(cal.rms_left_px <= OPENCV_RMS_LEFT * 1.02, "{}", cal.rms_left_px);
    assert!(cal.rms_right_px <= OPENCV_RMS_RIGHT * 1.02, "{}", cal.rms_right_px);
    assert!(cal.rms_stereo_px <= OPENCV_RMS_STEREO * 1.02, "{}", cal.rms_stereo_px);
    assert!(cal.rms_stereo_px < 0.3, "{}", cal.rms_stereo_px);
    // The baseline is 0.5 % below OpenCV's 3.345, the effect of OpenCV's misplaced edge
    // corners (see `opencv_baseline_rests_on_its_misplaced_edge_corners`); measured 3.3281.
    assert!(within(cal.baseline_m(), OPENCV_BASELINE, 0.01), "{}", cal.baseline_m());
    assert!((cal.baseline_m() - 3.3281).abs() < 0.002, "{}", cal.baseline_m());
    assert!(cal.t().x < 0.0, "right camera sits to the right of the left one");
    assert!(
        cal.per_pair_rms_px.iter().all(|e| *e < 0.5),
        "{:?}",
        cal.per_pair_rms_px
    );
    for cam in [&cal.left, &cal.right] {
        assert!(
            (cam.fx - 535.0).abs() < 10.0 && (cam.fy - 535.0).abs() < 10.0,
            "{cam:?}"
        );
        assert!(cam.distortion[0] < -0.2, "barrel distortion expected: {cam:?}");
    }
}

#[test]
fn rectification_makes_epipolar_lines_horizontal() {
    let cal = calibration();
    let rect = &cal.rectification;
    assert!(rect.horizontal);
    let (lp, rp) = pair_paths();
    let opts = ChessboardOptions::default();
    let mut worst: f64 = 0.0;
    let mut before: f64 = 0.0;
    let mut all_dy = Vec::new();
    let q = nalgebra::Matrix4::from_fn(|i, j| rect.q[i][j]);
    let mut squares = Vec::new();
    for (l, r) in lp.iter().zip(&rp) {
        let cl = find_chessboard(&load_gray(l).unwrap(), board(), &opts, "l").unwrap();
        let mut cr = find_chessboard(&load_gray(r).unwrap(), board(), &opts, "r").unwrap();
        // Same physical corner in both views: pick the numbering of the right view that
        // matches rows best (the board's 180-degree symmetry).
        let dy = |a: &[Vector2<f64>], b: &[Vector2<f64>]| a.iter().zip(b).map(|(p, q)| (p.y - q.y).abs()).sum::<f64>();
        let rev: Vec<_> = cr.iter().rev().copied().collect();
        if dy(&cl, &rev) < dy(&cl, &cr) {
            cr = rev;
        }
        before = before.max(cl.iter().zip(&cr).map(|(p, q)| (p.y - q.y).abs()).fold(0.0, f64::max));
        let rl = rectify_points(&cal.left, &rect.r1(), &rect.p1(), &cl);
        let rr = rectify_points(&cal.right, &rect.r2(), &rect.p2(), &cr);
        let pts: Vec<nalgebra::Vector3<f64>> = rl
            .iter()
            .zip(&rr)
            .map(|(p, r)| {
                let h = q * nalgebra::Vector4::new(p.x, p.y, p.x - r.x, 1.0);
                h.xyz() / h.w
            })
            .collect();
        for row in 0..6 {
            for c in 0..8 {
                squares.push((pts[row * 9 + c + 1] - pts[row * 9 + c]).norm());
            }
        }
        let mean_signed = rl.iter().zip(&rr).map(|(p, q)| p.y - q.y).sum::<f64>() / 54.0;
        assert!(
            mean_signed.abs() < 0.15,
            "{}: mean vertical disparity {mean_signed}",
            l.display()
        );
        for (p, q) in rl.iter().zip(&rr) {
            all_dy.push((p.y - q.y).abs());
            worst = worst.max((p.y - q.y).abs());
            assert!(p.x > q.x, "positive disparity");
        }
    }
    // Q turns (x, y, disparity) into left-rectified 3D points: neighbouring corners of the
    // last pair lie one square apart.
    eprintln!("vertical disparity of matched corners: raw up to {before:.2} px, rectified up to {worst:.3} px");
    let mean_square = squares.iter().sum::<f64>() / squares.len() as f64;
    eprintln!("square size triangulated through Q: {mean_square:.4} (board: 1)");
    assert!((mean_square - 1.0).abs() < 0.01, "{mean_square}");
    all_dy.sort_by(f64::total_cmp);
    let n = all_dy.len();
    let rms = (all_dy.iter().map(|d| d * d).sum::<f64>() / n as f64).sqrt();
    let below = all_dy.iter().filter(|d| **d < 0.5).count() as f64 / n as f64;
    eprintln!(
        "rectified: rms {rms:.3} px, mean {:.3} px, {:.1}% of {n} corners below 0.5 px, max {worst:.3} px",
        all_dy.iter().sum::<f64>() / n as f64,
        below * 100.0
    );
    // Measured: rms 0.172 px, 98.9 % of the 702 matched corners below 0.5 px, worst 0.685 px
    // (pair 08, corner 53). The corners themselves are noisy (0.19-0.20 px RMS reprojection
    // error in each image), and the rms vertical disparity is what that noise alone gives; the
    // 0.5 px bound is about 3 sigma of it, so single corners can exceed it. The 8 corners above
    // 0.5 px sit in pairs 03, 05, 08 and 12, four of the five pairs fitting the common R, T
    // worst (pair 08: stereo RMS 0.297 px; all others 0.19-0.22 px), while every pair's mean is
    // within 0.13 px of zero. Neither refinement nor rectification removes them
    // (`examples/corner_study.rs`): 9x9 to 15x15 refinement windows leave the worst at
    // 0.68-0.79 px (15x15: rms 0.154 px, 99.6 % below 0.5 px, but 17x17 already pulls edge
    // corners of pair 02 off by up to 3.8 px, so 11x11 stays), and the rectification is exact
    // for the calibrated R, T. So the epipolar geometry is judged by the bulk and the means.
    assert!(rms < 0.19, "{rms}");
    assert!(below >= 0.985, "{below}");
    assert!(worst < 0.75, "{worst}");
}

#[test]
fn rectified_images_keep_rows_and_valid_region() {
    let cal = calibration();
    let t = Instant::now();
    let (rect, camera) = cal.rectified().unwrap();
    let build_s = t.elapsed().as_secs_f64();
    // The rectified pair for triangulation: P1's focal and principal point, T's baseline.
    assert!((camera.baseline_m - cal.baseline_m()).abs() < 1e-9 * cal.baseline_m());
    assert_eq!(
        (camera.fx_px, camera.cx_px),
        (rect.params.p1[0][0], rect.params.p1[0][2])
    );
    assert_eq!(camera.doffs_px, 0.0);
    let l = imaging::read_rgb(data_dir().join("left01.jpg")).unwrap();
    let r = imaging::read_rgb(data_dir().join("right01.jpg")).unwrap();
    let t = Instant::now();
    let (ol, or) = rectify_pair(&rect, &l, &r).unwrap();
    eprintln!(
        "remap tables {:.1} ms, rectify pair {:.1} ms",
        build_s * 1e3,
        t.elapsed().as_secs_f64() * 1e3
    );
    assert_eq!(ol.size(), (640, 480));
    let gl = ol.to_gray();
    let gr = or.to_gray();
    let opts = ChessboardOptions::default();
    let cl = find_chessboard(&gl, board(), &opts, "rectified left").unwrap();
    let cr = find_chessboard(&gr, board(), &opts, "rectified right").unwrap();
    let mean_dy = cl.iter().zip(&cr).map(|(p, q)| (p.y - q.y).abs()).sum::<f64>() / 54.0;
    assert!(
        mean_dy < 0.5,
        "corners found in the rectified images: mean |dy| {mean_dy}"
    );
    // Valid region: every pixel inside the ROI has a source pixel.
    let roi = rect.params.roi_left;
    assert!(roi.width > 500 && roi.height > 380, "{roi:?}");
    for v in (roi.y..roi.y + roi.height).step_by(7) {
        for u in (roi.x..roi.x + roi.width).step_by(7) {
            assert!(rect.left.is_valid(u, v), "({u}, {v}) inside {roi:?}");
        }
    }
    // Size mismatch.
    let small = RgbImage::filled(320, 240, 0);
    match rectify_pair(&rect, &small, &r) {
        Err(StereoError::SizeMismatch {
            left: (640, 480),
            right: (320, 240),
        }) => {}
        other => panic!("expected a size mismatch, got {other:?}"),
    }
}

#[test]
fn free_scaling_alpha_zero_leaves_no_invalid_pixels() {
    let cal = calibration();
    let rect = stereo::stereo_rectify(
        &cal.left,
        &cal.right,
        &cal.r(),
        &cal.t(),
        &RectifyOptions {
            zero_disparity: true,
            alpha: Some(0.0),
        },
    )
    .unwrap();
    let mut c2 = cal.clone();
    c2.rectification = rect;
    let (maps, _) = c2.rectified().unwrap();
    let invalid = maps.left.map_x.iter().filter(|v| v.is_nan()).count();
    assert!(invalid < 640 * 480 / 200, "{invalid} invalid pixels with alpha = 0");
    let wide = stereo::stereo_rectify(
        &cal.left,
        &cal.right,
        &cal.r(),
        &cal.t(),
        &RectifyOptions {
            zero_disparity: true,
            alpha: Some(1.0),
        },
    )
    .unwrap();
    assert!(wide.focal_px() < c2.rectification.focal_px());
    assert!(stereo::stereo_rectify(
        &cal.left,
        &cal.right,
        &cal.r(),
        &cal.t(),
        &RectifyOptions {
            zero_disparity: true,
            alpha: Some(1.5)
        },
    )
    .is_err());
}

#[test]
fn outlier_pairs_are_dropped() {
    let (l, mut r) = opencv_corners();
    // Corrupt pair 4 (index 3) with 4 px errors on every other corner.
    for (k, p) in r[3].iter_mut().enumerate() {
        if k % 2 == 0 {
            p.x += 4.0;
            p.y -= 3.0;
        }
    }
    let cal = calibrate_stereo_points(board(), 1.0, &l, &r, 640, 480, &StereoOptions::default()).unwrap();
    assert!(!cal.pairs_used.contains(&3), "{:?}", cal.pairs_used);
    // OpenCV's corners of pair 2 (index 1) include a row pulled 3-6 px off by the board's
    // edge; rejection drops that pair too.
    assert!(!cal.pairs_used.contains(&1), "{:?}", cal.pairs_used);
    assert_eq!(cal.pairs_used.len(), 11);
    assert!(cal.rms_stereo_px < OPENCV_RMS_STEREO);
    assert!(within(cal.baseline_m(), OPENCV_BASELINE, 0.01));
}

#[test]
fn files_round_trip_and_bad_files_are_rejected() {
    let cal = calibration();
    let dir = std::env::temp_dir().join(format!("dissect-camera-io-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("calib.json");
    cal.save_json(&path).unwrap();
    let back = StereoCalibration::load_json(&path).unwrap();
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-12 * a.abs().max(1.0);
    assert!(close(back.baseline_m(), cal.baseline_m()));
    assert!(close(back.left.fx, cal.left.fx) && close(back.right.distortion[4], cal.right.distortion[4]));
    assert!(close(back.rectification.p2[0][3], cal.rectification.p2[0][3]));
    assert_eq!(back.pairs_used, cal.pairs_used);
    assert_eq!(back.board, cal.board);
    let (yl, yr) = cal.write_camera_info(&dir.join("info")).unwrap();
    let text = std::fs::read_to_string(&yr).unwrap();
    assert!(text.contains("distortion_model: plumb_bob") && text.contains("projection_matrix:"));
    assert!(std::fs::read_to_string(&yl).unwrap().contains("camera_name: left"));
    // No temporary files left behind.
    let leftovers: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains(".tmp"))
        .collect();
    assert!(leftovers.is_empty());

    let text = std::fs::read_to_string(&path).unwrap();
    let bad = dir.join("bad.json");
    std::fs::write(&bad, text.replace("dissect-stereo-calibration", "something-else")).unwrap();
    let e = StereoCalibration::load_json(&bad).unwrap_err().to_string();
    assert!(e.contains("bad.json") && e.contains("format"), "{e}");
    std::fs::write(&bad, &text[..text.len() / 2]).unwrap();
    assert!(matches!(
        StereoCalibration::load_json(&bad),
        Err(CameraError::Parse { .. })
    ));
    let mut broken = cal.clone();
    broken.rotation[0][0] = 3.0;
    broken.save_json(&bad).unwrap();
    let e = StereoCalibration::load_json(&bad).unwrap_err().to_string();
    assert!(e.contains("rotation"), "{e}");
    // The square size travels in metres; a zero one, and a version-1 file (lengths in board
    // squares of an unnamed unit), are refused naming the field.
    assert_eq!(back.square_m, 1.0);
    let mut zero = cal.clone();
    zero.square_m = 0.0;
    zero.save_json(&bad).unwrap();
    let e = StereoCalibration::load_json(&bad).unwrap_err().to_string();
    assert!(e.contains("square_m"), "{e}");
    let old = text
        .replace("\"version\": 2", "\"version\": 1")
        .replace("\"square_m\"", "\"square\"");
    std::fs::write(&bad, old).unwrap();
    let e = StereoCalibration::load_json(&bad).unwrap_err().to_string();
    assert!(e.contains("calibration.square_m") && e.contains("recalibrate"), "{e}");
    let mut broken = cal.clone();
    broken.left.fx = -1.0;
    broken.save_json(&bad).unwrap();
    let e = StereoCalibration::load_json(&bad).unwrap_err().to_string();
    assert!(e.contains("fx"), "{e}");
    assert!(matches!(
        StereoCalibration::load_json(&dir.join("nope.json")),
        Err(CameraError::Io { .. })
    ));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bad_parameters_and_size_mismatches_are_rejected() {
    let (l, r) = opencv_corners();
    let o = StereoOptions::default();
    for square in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        let e = calibrate_stereo_points(board(), square, &l, &r, 640, 480, &o).unwrap_err();
        assert!(
            matches!(&e, CameraError::BadParameter { name, .. } if name == "square_m"),
            "{e}"
        );
    }
    assert!(calibrate_stereo_points(board(), 1.0, &l, &r[..12], 640, 480, &o).is_err());
    let mut short = r.clone();
    short[2].pop();
    let e = calibrate_stereo_points(board(), 1.0, &l, &short, 640, 480, &o).unwrap_err();
    assert!(e.to_string().contains("right view 2"), "{e}");
    assert!(calibrate_stereo_points(board(), 1.0, &l[..2], &r[..2], 640, 480, &o).is_err());
    assert!(calibrate_stereo_points(board(), 1.0, &l, &r, 0, 480, &o).is_err());
    let mut bad = o.clone();
    bad.calibration.min_views = 2;
    assert!(calibrate_stereo_points(board(), 1.0, &l, &r, 640, 480, &bad).is_err());
    bad = o.clone();
    bad.calibration.outlier_median_factor = Some(0.5);
    assert!(calibrate_stereo_points(board(), 1.0, &l, &r, 640, 480, &bad).is_err());

    // Images of different sizes.
    let img = load_gray(data_dir().join("left01.jpg")).unwrap();
    let small = img.resize_area(320, 240).unwrap();
    let left = vec![img.clone(), img.clone(), img.clone()];
    let right = vec![img.clone(), small, img.clone()];
    match calibrate_stereo(Views::Images(&left), Views::Images(&right), board(), 1.0, &o) {
        Err(CameraError::SizeMismatch { got_width: 320, .. }) => {}
        other => panic!("expected a size mismatch, got {other:?}"),
    }
    let e = calibrate_stereo(Views::Images(&left), Views::Images(&left[..2]), board(), 1.0, &o).unwrap_err();
    assert!(matches!(e, CameraError::BadParameter { .. }));
    // A malformed image file among the paths.
    let dir = std::env::temp_dir().join(format!("dissect-camera-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let junk = dir.join("junk.png");
    std::fs::write(&junk, b"\x89PNG\r\n\x1a\n broken").unwrap();
    let (mut lp, rp) = pair_paths();
    lp[5] = junk.clone();
    match calibrate_stereo(Views::Paths(&lp), Views::Paths(&rp), board(), 1.0, &o) {
        Err(CameraError::Image(ImageError::Decode { path, .. })) => assert_eq!(path, junk),
        other => panic!("expected an image error, got {other:?}"),
    }
    std::fs::remove_dir_all(&dir).ok();
}
