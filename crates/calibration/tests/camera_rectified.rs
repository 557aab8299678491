//! From a stereo calibration to the rectified geometry in metres
//! ([`StereoCalibration::rectified`]): a synthetic rig with a known baseline in metres,
//! calibrated from exact board corners with the square given in metres.

use calibration::camera::{calibrate_stereo_points, BoardSize, CameraModel, StereoOptions};
use nalgebra::Vector3;

#[path = "support/rig.rs"]
mod rig;
use rig::{corners, BASELINE_M, SQUARE_M};

#[test]
fn baseline_comes_out_in_metres() {
    let mut left = CameraModel::pinhole(640, 480, 510.0, 508.0, 322.0, 236.0);
    left.distortion = [-0.12, 0.03, 0.0005, -0.0003, 0.0];
    let mut right = CameraModel::pinhole(640, 480, 505.0, 506.0, 317.0, 243.0);
    right.distortion = [-0.1, 0.02, -0.0004, 0.0002, 0.0];
    let (l, r) = corners(&left, &right);
    let board = BoardSize::new(9, 6).unwrap();
    let cal = calibrate_stereo_points(board, SQUARE_M, &l, &r, 640, 480, &StereoOptions::default()).unwrap();
    assert_eq!(cal.square_m, SQUARE_M);
    let (rect, camera) = cal.rectified().unwrap();
    eprintln!(
        "baseline {:.9} m (truth {BASELINE_M}), rms {:.2e} px, fx {:.3} px",
        camera.baseline_m, cal.rms_stereo_px, camera.fx_px
    );
    assert!((camera.baseline_m - BASELINE_M).abs() < 1e-6, "{}", camera.baseline_m);
    assert!((cal.baseline_m() - BASELINE_M).abs() < 1e-6);
    assert_eq!(camera.doffs_px, 0.0);
    assert_eq!(rect.params, cal.rectification);
    // Triangulating a point through the rectified pair gives its depth in metres.
    let p_l = Vector3::new(0.004, -0.002, 0.1);
    let (ul, ur) = (
        left.project(&p_l).unwrap(),
        right.project(&(p_l - Vector3::new(BASELINE_M, 0.0, 0.0))).unwrap(),
    );
    let ql = stereo::rectify_points(&cal.left, &rect.params.r1(), &rect.params.p1(), &[ul])[0];
    let qr = stereo::rectify_points(&cal.right, &rect.params.r2(), &rect.params.p2(), &[ur])[0];
    let point = camera.point(ql.x, ql.y, ql.x - qr.x).unwrap();
    let truth = rect.params.r1() * p_l;
    assert!((Vector3::from(point) - truth).norm() < 1e-6, "{point:?} vs {truth}");
}

#[test]
fn identity_rig_gives_an_identity_remap() {
    let cam = CameraModel::pinhole(640, 480, 500.0, 500.0, 319.5, 239.5);
    let (l, r) = corners(&cam, &cam);
    let board = BoardSize::new(9, 6).unwrap();
    let cal = calibrate_stereo_points(board, SQUARE_M, &l, &r, 640, 480, &StereoOptions::default()).unwrap();
    let (rect, camera) = cal.rectified().unwrap();
    assert!((camera.baseline_m - BASELINE_M).abs() < 1e-6, "{}", camera.baseline_m);
    let mut worst: f64 = 0.0;
    for v in 0..480 {
        for u in 0..640 {
            let k = v * 640 + u;
            let (x, y) = (rect.left.map_x[k] as f64, rect.left.map_y[k] as f64);
            let (xr, yr) = (rect.right.map_x[k] as f64, rect.right.map_y[k] as f64);
            assert!([x, y, xr, yr].iter().all(|c| c.is_finite()), "({u}, {v}) has no source");
            worst = worst.max((x - u as f64).abs()).max((y - v as f64).abs());
            worst = worst.max((xr - u as f64).abs()).max((yr - v as f64).abs());
        }
    }
    eprintln!("identity rig: remap off by at most {worst:.2e} px (calibrated R, T, K from exact corners)");
    assert!(worst < 1e-9, "{worst}");
}
