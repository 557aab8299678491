//! Issue 24's real 1920x1080 endoscope calibration: principal points 97 px apart, and a
//! k3 = -0.2 that folds the distortion back before the image corners (no ray images there).
//! Rectification must centre both views as OpenCV's `stereoRectify` does (rectified cx 945
//! there), keep rows aligned, and leave valid regions that cover most of the image and show no
//! mirrored swirl.

use geometry::{so3_exp, CameraModel};
use nalgebra::{Matrix3, Vector2, Vector3};
use stereo::rectify::{rectify_points, stereo_rectify, RectifyOptions, RemapTable, StereoRectification};

/// OpenCV's rectified cx for this calibration (as measured for the issue, alpha = -1,
/// `CALIB_ZERO_DISPARITY`). It was measured with the real R and T, of which the issue gives
/// only bounds; the direction of T moves it (1 deg of baseline tilt out of the image plane moves
/// the shared cx by ~20 px), so the comparison holds to 10 px, not exactly.
const OPENCV_CX: f64 = 945.0;

fn cameras() -> (CameraModel, CameraModel) {
    let mut left = CameraModel::pinhole(1920, 1080, 1128.78, 1126.64, 913.94, 598.37);
    left.distortion = [-0.0249, 0.1016, -0.00017, -0.00067, -0.2020];
    let mut right = CameraModel::pinhole(1920, 1080, 1128.26, 1126.23, 1010.91, 599.99);
    right.distortion = [-0.0233, 0.0772, 0.00129, -0.00208, -0.1266];
    (left, right)
}

/// The issue gives R only as "within 0.3 deg of identity": this rotation vector is 0.21 deg.
/// The right camera sits 4.3 mm along +x, so T = -4.3 mm along x (metres).
fn extrinsics() -> (Matrix3<f64>, Vector3<f64>) {
    (
        so3_exp(&Vector3::new(0.002, -0.003, 0.001)),
        Vector3::new(-0.0043, 0.0, 0.0),
    )
}

fn rectify() -> StereoRectification {
    let (left, right) = cameras();
    let (r, t) = extrinsics();
    stereo_rectify(&left, &right, &r, &t, &RectifyOptions::default()).unwrap()
}

fn tables(rect: &StereoRectification) -> (RemapTable, RemapTable) {
    let (left, right) = cameras();
    (
        RemapTable::new(&left, &rect.r1(), &rect.p1()).unwrap(),
        RemapTable::new(&right, &rect.r2(), &rect.p2()).unwrap(),
    )
}

#[test]
fn shared_principal_point_as_opencv() {
    let rect = rectify();
    let (cx, cy) = (rect.p1[0][2], rect.p1[1][2]);
    eprintln!(
        "rectified f {:.2} cx {cx:.2} cy {cy:.2} (OpenCV cx {OPENCV_CX}); roi left {:?} right {:?}",
        rect.focal_px(),
        rect.roi_left,
        rect.roi_right
    );
    assert!(rect.horizontal);
    // Zero disparity: one principal point for both, and OpenCV's focal (mean of the fy).
    assert_eq!((rect.p2[0][2], rect.p2[1][2]), (cx, cy));
    assert!((rect.focal_px() - (1126.64 + 1126.23) / 2.0).abs() < 1e-9);
    assert!(
        (cx - OPENCV_CX).abs() < 10.0,
        "rectified cx {cx} against OpenCV's {OPENCV_CX}"
    );
    // Both principal points sit near y = 598-600, the rows stay near there.
    assert!((cy - 599.0).abs() < 15.0, "{cy}");
    assert!((rect.baseline() - 0.0043).abs() < 1e-12);
}

#[test]
fn rows_align_for_points_both_cameras_see() {
    let (left, right) = cameras();
    let (r, t) = extrinsics();
    let rect = rectify();
    let (mut n, mut worst) = (0, 0.0f64);
    for i in 0..40 {
        for j in 0..24 {
            // A grid of rays across the whole view at 3-15 cm (an endoscope's range).
            let z = 0.03 + 0.12 * ((i * 7 + j * 3) % 11) as f64 / 10.0;
            let p_l = Vector3::new(-1.0 + 2.0 * i as f64 / 39.0, -0.6 + 1.2 * j as f64 / 23.0, 1.0) * z;
            let p_r = r * p_l + t;
            let inside = |cam: &CameraModel, p: &Vector3<f64>| {
                let ray = Vector2::new(p.x / p.z, p.y / p.z);
                let px = cam.project(p)?;
                let in_image = px.x >= 0.0 && px.y >= 0.0 && px.x <= 1919.0 && px.y <= 1079.0;
                (ray.norm() < cam.max_ray_radius() && in_image).then_some(px)
            };
            let (Some(ul), Some(ur)) = (inside(&left, &p_l), inside(&right, &p_r)) else {
                continue;
            };
            let ql = rectify_points(&left, &rect.r1(), &rect.p1(), &[ul])[0];
            let qr = rectify_points(&right, &rect.r2(), &rect.p2(), &[ur])[0];
            worst = worst.max((ql.y - qr.y).abs());
            n += 1;
        }
    }
    eprintln!("vertical disparity over {n} points: at most {worst:.2e} px");
    assert!(n > 500, "{n}");
    assert!(worst < 0.05, "{worst}");
}

#[test]
fn valid_regions_cover_most_of_the_image_without_a_swirl() {
    let rect = rectify();
    let (tl, tr) = tables(&rect);
    for (name, roi, table) in [("left", rect.roi_left, &tl), ("right", rect.roi_right, &tr)] {
        let valid = table.map_x.iter().filter(|v| !v.is_nan()).count();
        eprintln!(
            "{name}: roi {roi:?} ({:.1}% x {:.1}%), {:.1}% of rectified pixels valid",
            100.0 * roi.width as f64 / 1920.0,
            100.0 * roi.height as f64 / 1080.0,
            100.0 * valid as f64 / (1920.0 * 1080.0)
        );
        assert!(
            roi.width as f64 > 0.8 * 1920.0 && roi.height as f64 > 0.8 * 1080.0,
            "{name}: {roi:?}"
        );
        assert!(roi.x + roi.width <= 1920 && roi.y + roi.height <= 1080);
        let at = |u: u32, v: u32| {
            let k = (v * 1920 + u) as usize;
            (table.map_x[k], table.map_y[k])
        };
        // Every ROI pixel has a source, and sources run forward along rows and down columns
        // (a fold would run them backwards: the swirl). The tolerance is f32 rounding.
        for v in roi.y..roi.y + roi.height {
            for u in roi.x..roi.x + roi.width {
                let (sx, sy) = at(u, v);
                assert!(table.is_valid(u, v), "{name}: ({u}, {v}) inside {roi:?} has no source");
                assert!((0.0..=1919.0).contains(&sx) && (0.0..=1079.0).contains(&sy));
                if u > roi.x {
                    assert!(sx >= at(u - 1, v).0 - 1e-3, "{name}: row {v} runs back at {u}");
                }
                if v > roi.y {
                    assert!(sy >= at(u, v - 1).1 - 1e-3, "{name}: column {u} runs back at {v}");
                }
            }
        }
        // No swirl outside the ROI either: wherever a row has sources, they run forward.
        for v in (0..1080).step_by(9) {
            let mut last = f32::MIN;
            for u in 0..1920 {
                let (sx, _) = at(u, v);
                if sx.is_nan() {
                    continue;
                }
                assert!(
                    sx >= last - 1e-3,
                    "{name}: row {v} runs back at {u} ({sx} after {last})"
                );
                last = sx;
            }
        }
    }
}

#[test]
fn rectified_view_keeps_the_image_edges() {
    // The issue: about 11% of the view cut at the right edge. The part of each source row that
    // the rectified image shows, in the middle row of each camera, covers nearly all of it.
    let rect = rectify();
    let (tl, tr) = tables(&rect);
    for (name, table) in [("left", &tl), ("right", &tr)] {
        let v = 600u32;
        let xs: Vec<f32> = (0..1920)
            .map(|u| table.map_x[(v * 1920 + u) as usize])
            .filter(|x| !x.is_nan())
            .collect();
        let (lo, hi) = (
            xs.iter().cloned().fold(f32::MAX, f32::min),
            xs.iter().cloned().fold(f32::MIN, f32::max),
        );
        eprintln!("{name}: rectified row {v} shows source x {lo:.1}..{hi:.1}");
        assert!(hi - lo > 0.9 * 1919.0, "{name}: {lo}..{hi}");
    }
}

#[test]
fn free_scaling_works_on_a_folding_distortion() {
    let (left, right) = cameras();
    let (r, t) = extrinsics();
    let with = |alpha| {
        let o = RectifyOptions {
            zero_disparity: true,
            alpha: Some(alpha),
        };
        stereo_rectify(&left, &right, &r, &t, &o).unwrap()
    };
    let (tight, wide, plain) = (with(0.0), with(1.0), rectify());
    assert!(wide.focal_px() < plain.focal_px() && plain.focal_px() < tight.focal_px());
    // alpha = 0: (almost) every rectified pixel has a source, the ROIs are the whole image.
    let (tl, tr) = tables(&tight);
    for (name, table, roi) in [("left", &tl, tight.roi_left), ("right", &tr, tight.roi_right)] {
        let invalid = table.map_x.iter().filter(|v| v.is_nan()).count();
        eprintln!(
            "alpha 0, {name}: f {:.1}, {invalid} invalid pixels, roi {roi:?}",
            tight.focal_px()
        );
        assert!(invalid < 1920 * 1080 / 200, "{name}: {invalid}");
        assert!(roi.width >= 1900 && roi.height >= 1060, "{name}: {roi:?}");
    }
    // alpha = 1: all of each view the model covers is inside the image: from the left edge to
    // the right edge or, where the fold comes first (the left camera), to the fold's reach.
    let (wl, wr) = tables(&wide);
    for (name, cam, table) in [("left", &left, &wl), ("right", &right, &wr)] {
        let [k1, k2, _, _, k3] = cam.distortion;
        let r = cam.max_ray_radius();
        let reach = cam.cx + cam.fx * r * (1.0 + k1 * r * r + k2 * r.powi(4) + k3 * r.powi(6));
        let right_end = reach.min(1919.0) as f32;
        let (mut lo, mut hi) = (f32::MAX, f32::MIN);
        for v in (0..1080).step_by(10) {
            for u in 0..1920 {
                let x = table.map_x[v * 1920 + u];
                if !x.is_nan() {
                    lo = lo.min(x);
                    hi = hi.max(x);
                }
            }
        }
        eprintln!("alpha 1, {name}: f {:.1}, source x {lo:.1}..{hi:.1}", wide.focal_px());
        eprintln!("  (the model reaches source x {reach:.1})");
        assert!(
            lo < 2.0 && hi > right_end - 3.0,
            "{name}: {lo}..{hi} against 0..{right_end}"
        );
    }
}

/// Identical centred pinhole cameras side by side with no rotation need no rectification: the
/// remap is the identity, the image comes back unchanged and the rectified pair is the rig.
#[test]
fn identity_rig_gives_an_identity_remap() {
    use stereo::Rectification;
    let cam = CameraModel::pinhole(640, 480, 500.0, 500.0, 319.5, 239.5);
    let rect = Rectification::new(
        &cam,
        &cam,
        &Matrix3::identity(),
        &Vector3::new(-0.004, 0.0, 0.0),
        &RectifyOptions::default(),
    )
    .unwrap();
    let mut worst: f64 = 0.0;
    for table in [&rect.left, &rect.right] {
        for v in 0..480usize {
            for u in 0..640usize {
                let k = v * 640 + u;
                let (x, y) = (table.map_x[k] as f64, table.map_y[k] as f64);
                assert!(x.is_finite() && y.is_finite(), "({u}, {v}) has no source");
                worst = worst.max((x - u as f64).abs()).max((y - v as f64).abs());
            }
        }
    }
    assert!(worst < 1e-9, "{worst}");
    let img = imaging::RgbImage::from_fn(640, 480, |x, y| {
        [(x % 256) as u8, (y % 256) as u8, ((x * y) % 251) as u8]
    });
    let (l, r) = stereo::rectify_pair(&rect, &img, &img).unwrap();
    assert!(l == img && r == img);
    let camera = rect.camera().unwrap();
    assert_eq!(
        (camera.fx_px, camera.fy_px, camera.cx_px, camera.cy_px, camera.doffs_px),
        (500.0, 500.0, 319.5, 239.5, 0.0)
    );
    assert!((camera.baseline_m - 0.004).abs() < 1e-15);
}

/// The remap (integer taps, positions to 1/1024 px) against the f32 sampler it once had: on
/// the calibration the two agree to one grey level. On this white-noise image (a worst
/// case: neighbours up to 255 apart) a position rounded by up to 1/2048 px moves a value by up
/// to 0.12 grey levels, which flips the rounding of 2.6% of the pixels.
#[test]
fn remap_matches_the_former_f32_sampler() {
    let rect = rectify();
    let (left, _) = tables(&rect);
    let (w, h) = (1920usize, 1080usize);
    let mut state = 7u32;
    let src = imaging::GrayImage::from_fn(w, h, |_, _| {
        state = state.wrapping_mul(1664525).wrapping_add(1013904223);
        [(state >> 24) as u8]
    });
    let new = left.remap(&src).unwrap();
    let (mut differ, mut worst) = (0usize, 0i32);
    for v in 0..h {
        for u in 0..w {
            let (sx, sy) = (left.map_x[v * w + u], left.map_y[v * w + u]);
            let old = if sx.is_nan() {
                0
            } else {
                let (x0, y0) = (sx.floor() as usize, sy.floor() as usize);
                let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
                let (fx, fy) = (sx - x0 as f32, sy - y0 as f32);
                let at = |x: usize, y: usize| src.get(x, y) as f32;
                let val = (1.0 - fy) * ((1.0 - fx) * at(x0, y0) + fx * at(x1, y0))
                    + fy * ((1.0 - fx) * at(x0, y1) + fx * at(x1, y1));
                (val + 0.5).clamp(0.0, 255.0) as u8
            };
            let d = (new.get(u, v) as i32 - old as i32).abs();
            if d > 0 {
                differ += 1;
            }
            worst = worst.max(d);
        }
    }
    eprintln!(
        "remap against the f32 sampler: {differ} of {} pixels differ, by at most {worst}",
        w * h
    );
    assert!(worst <= 1 && differ < w * h / 25, "{differ} differ, worst {worst}");
}
