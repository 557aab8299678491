//! The endoscope calibrated from rendered chessboard views: close to the rig's true models, and
//! good enough that a world frame rectified with it puts true 3D points on the same row in
//! both views at the right disparity.

use app::endoscope::{
    calibrate_sim_endoscope, compare_with_truth, load_or_calibrate, sim_frame_from_calibrated, CalibrationSource,
    EndoscopeCalibration, CALIBRATION_FILE,
};
use nalgebra::{Vector2, Vector3};
use sim::camera::{RawCamera, RigOptions, StereoRig};
use sim::chessboard::ChessboardOptions;
use sim::scene::SceneKind;
use sim::world::{SimWorld, WorldOptions};

fn rig_options(width: usize, height: usize) -> RigOptions {
    RigOptions {
        width,
        height,
        ..RigOptions::default()
    }
}

/// True pixel of a point given in the raw camera's own frame.
fn true_pixel(cam: &RawCamera, q: &Vector3<f64>) -> Vector2<f64> {
    let (xd, yd) = cam.distortion.apply(q.x / q.z, q.y / q.z);
    Vector2::new(
        cam.intrinsics.fx * xd + cam.intrinsics.cx,
        cam.intrinsics.fy * yd + cam.intrinsics.cy,
    )
}

/// Rectifies a world frame with OUR calibration and measures, at the true boundary points:
/// the row difference between left and right (px), the disparity error against the one our
/// rectified pair implies for the true point (px), and the depth error (mm). Returns the
/// worst of each and the number of points.
fn epipolar_check(rig_opts: &RigOptions, seed: u64, fit: &EndoscopeCalibration) -> (f64, f64, f64, usize) {
    let mut options = WorldOptions::new(SceneKind::Liver, seed);
    options.rig = rig_opts.clone();
    let mut world = SimWorld::new(&options).unwrap();
    let rig = world.camera.rig().clone();
    let frame = world.camera.render_now();
    let (left_raw, right_raw) = (frame.left_raw.as_ref().unwrap(), frame.right_raw.as_ref().unwrap());
    // The remap itself works on the world's raw frames at the calibration's size.
    let (left_rect, right_rect) = stereo::rectify_pair(&fit.rectification, left_raw, right_raw).unwrap();
    assert_eq!(left_rect.size(), (rig.width, rig.height));
    assert!(right_rect.data().iter().any(|&b| b > 0));

    let g_sim_ours = sim_frame_from_calibrated(&rig, &fit.calibration);
    let params = &fit.rectification.params;
    let cam = &fit.camera;
    let (mut row, mut disp, mut depth) = (0.0f64, 0.0f64, 0.0f64);
    let mut n = 0;
    assert!(
        frame.boundary.xyz_c.len() > 20,
        "{} boundary points",
        frame.boundary.xyz_c.len()
    );
    for p in &frame.boundary.xyz_c {
        let p_c = Vector3::new(p[0], p[1], p[2]);
        // Where the true point images in each raw camera (true models)...
        let ql = rig.left.r_rect_raw.transpose() * p_c;
        let qr = rig.right.r_rect_raw.transpose() * (p_c - rig.g_c_right().translation);
        let (ul, ur) = (true_pixel(&rig.left, &ql), true_pixel(&rig.right, &qr));
        let inside =
            |u: &Vector2<f64>| u.x > 2.0 && u.y > 2.0 && u.x < rig.width as f64 - 3.0 && u.y < rig.height as f64 - 3.0;
        if !(inside(&ul) && inside(&ur)) {
            continue;
        }
        // ...and where OUR rectification moves those pixels (the inverse of its remap tables).
        let rl = stereo::rectify_points(&fit.calibration.left, &params.r1(), &params.p1(), &[ul])[0];
        let rr = stereo::rectify_points(&fit.calibration.right, &params.r2(), &params.p2(), &[ur])[0];
        row = row.max((rl.y - rr.y).abs());
        let p_ours = g_sim_ours.inverse().transform_point(&p_c);
        let d_true = cam.fx_px * cam.baseline_m / p_ours.z;
        let d_meas = rl.x - rr.x - cam.doffs_px;
        disp = disp.max((d_meas - d_true).abs());
        let z_meas = cam.fx_px * cam.baseline_m / d_meas;
        depth = depth.max((z_meas - p_ours.z).abs() * 1000.0);
        n += 1;
    }
    let ours = |p_c: &Vector3<f64>| {
        let ql = rig.left.r_rect_raw.transpose() * p_c;
        let qr = rig.right.r_rect_raw.transpose() * (p_c - rig.g_c_right().translation);
        let rl = stereo::rectify_points(
            &fit.calibration.left,
            &params.r1(),
            &params.p1(),
            &[true_pixel(&rig.left, &ql)],
        )[0];
        let rr = stereo::rectify_points(
            &fit.calibration.right,
            &params.r2(),
            &params.p2(),
            &[true_pixel(&rig.right, &qr)],
        )[0];
        (rl, rr)
    };
    let (dx, dy) = image_check(&rig, &frame, &ours, &left_rect, &right_rect);
    // The same measurement on the simulator's own ideal rectified pair: the tool's floor.
    let ideal = |p_c: &Vector3<f64>| {
        let (a, b) = rig.project_rectified(p_c);
        let (c, d) = rig.project_rectified(&(p_c - rig.g_c_right().translation));
        (Vector2::new(a, b), Vector2::new(c, d))
    };
    let (fx0, fy0) = image_check(&rig, &frame, &ideal, &frame.left_rect, &frame.right_rect);
    println!(
        "  rectified images, NCC at depth-map points: median residual shift x {dx:.4} px, y {dy:.4} px \
         (the simulator's ideal pair: x {fx0:.4}, y {fy0:.4})"
    );
    assert!(
        dx < fx0 + 0.15 && dy < fy0 + 0.15,
        "images disagree with the geometry: {dx} {dy}"
    );
    (row, disp, depth, n)
}

/// Where a point in C images in a rectified pair: (left, right) pixels.
type Predict<'a> = dyn Fn(&Vector3<f64>) -> (Vector2<f64>, Vector2<f64>) + 'a;

fn bilinear(img: &[f64], w: usize, h: usize, x: f64, y: f64) -> Option<f64> {
    if !(x >= 0.0 && y >= 0.0 && x < (w - 1) as f64 && y < (h - 1) as f64) {
        return None;
    }
    let (x0, y0) = (x as usize, y as usize);
    let (fx, fy) = (x - x0 as f64, y - y0 as f64);
    let p = |i: usize, j: usize| img[j * w + i];
    Some(
        (p(x0, y0) * (1.0 - fx) + p(x0 + 1, y0) * fx) * (1.0 - fy)
            + (p(x0, y0 + 1) * (1.0 - fx) + p(x0 + 1, y0 + 1) * fx) * fy,
    )
}

/// The rectified IMAGES, not just the geometry: at tissue points from the true depth map, an
/// 11x11 patch of our rectified left image is searched for in our rectified right image around
/// where our geometry predicts it; the median |residual shift| (px) in x and y.
fn image_check(
    rig: &StereoRig,
    frame: &sim::render::Frame,
    predict: &Predict<'_>,
    left_rect: &imaging::RgbImage,
    right_rect: &imaging::RgbImage,
) -> (f64, f64) {
    let (w, h) = (rig.width, rig.height);
    let grey = |img: &imaging::RgbImage| -> Vec<f64> { img.to_gray().data().iter().map(|&b| b as f64).collect() };
    let (l, r) = (grey(left_rect), grey(right_rect));
    let k = &rig.rectified;
    let half = 5i64;
    let (mut xs, mut ys) = (Vec::new(), Vec::new());
    let step = w / 24;
    for v in (step..h - step).step_by(step) {
        for u in (step..w - step).step_by(step) {
            let z = frame.depth_m[v * w + u] as f64;
            if !z.is_finite() || frame.labels[v * w + u] == 0 {
                continue;
            }
            let p_c = Vector3::new((u as f64 - k.cx) / k.fx * z, (v as f64 - k.cy) / k.fy * z, z);
            let (rl, rr) = predict(&p_c);
            let (cl_x, cl_y) = (rl.x.round() as i64, rl.y.round() as i64);
            let (ox, oy) = (rr.x - rl.x, rr.y - rl.y);
            if cl_x < half + 4 || cl_y < half + 4 || cl_x + half + 4 >= w as i64 || cl_y + half + 4 >= h as i64 {
                continue;
            }
            let patch: Vec<f64> = (-half..=half)
                .flat_map(|j| (-half..=half).map(move |i| ((cl_x + i) as usize, (cl_y + j) as usize)))
                .map(|(x, y)| l[y * w + x])
                .collect();
            let mean = patch.iter().sum::<f64>() / patch.len() as f64;
            let var = patch.iter().map(|a| (a - mean).powi(2)).sum::<f64>();
            if var < 25.0 * patch.len() as f64 {
                continue; // too little texture to match
            }
            let ncc = |sx: f64, sy: f64| -> Option<f64> {
                let mut other = Vec::with_capacity(patch.len());
                for j in -half..=half {
                    for i in -half..=half {
                        other.push(bilinear(
                            &r,
                            w,
                            h,
                            (cl_x + i) as f64 + ox + sx,
                            (cl_y + j) as f64 + oy + sy,
                        )?);
                    }
                }
                let m2 = other.iter().sum::<f64>() / other.len() as f64;
                let (mut num, mut d2) = (0.0, 0.0);
                for (a, b) in patch.iter().zip(&other) {
                    num += (a - mean) * (b - m2);
                    d2 += (b - m2).powi(2);
                }
                Some(num / (var * d2).sqrt().max(1e-9))
            };
            // Best shift on a 0.25 px grid within +-2 px, then a parabola through its neighbours.
            let mut best = (f64::NEG_INFINITY, 0.0, 0.0);
            for jy in -8..=8 {
                for jx in -8..=8 {
                    let (sx, sy) = (jx as f64 * 0.25, jy as f64 * 0.25);
                    if let Some(c) = ncc(sx, sy) {
                        if c > best.0 {
                            best = (c, sx, sy);
                        }
                    }
                }
            }
            if best.0 < 0.9 || best.1.abs() >= 2.0 || best.2.abs() >= 2.0 {
                continue;
            }
            let refine = |a: Option<f64>, c: f64, b: Option<f64>| match (a, b) {
                (Some(a), Some(b)) if a - 2.0 * c + b < 0.0 => 0.25 * 0.5 * (a - b) / (a - 2.0 * c + b),
                _ => 0.0,
            };
            let sx = best.1 + refine(ncc(best.1 - 0.25, best.2), best.0, ncc(best.1 + 0.25, best.2));
            let sy = best.2 + refine(ncc(best.1, best.2 - 0.25), best.0, ncc(best.1, best.2 + 0.25));
            xs.push(sx.abs());
            ys.push(sy.abs());
        }
    }
    assert!(xs.len() > 30, "{} textured points matched", xs.len());
    (geometry::median(&mut xs), geometry::median(&mut ys))
}

fn check_rig(width: usize, height: usize, seed: u64, baseline_tol: f64) {
    let rig_opts = rig_options(width, height);
    let rig = StereoRig::new(&rig_opts, seed);
    let fit = calibrate_sim_endoscope(&rig, &ChessboardOptions::default(), seed).unwrap();
    let truth = compare_with_truth(&rig, &fit);
    let r = &fit.report;
    println!(
        "{width}x{height} rig {seed}: {} of {} views used ({} without board, {} rejected), rms {:.3} px \
         (left {:.3}, right {:.3}); render {:.2} s, fit {:.2} s",
        r.views_used,
        r.views_rendered,
        r.views_without_board,
        r.views_rejected,
        r.rms_stereo_px,
        r.rms_left_px,
        r.rms_right_px,
        r.render_s,
        r.fit_s
    );
    println!("  truth: {truth:?}");
    let (row, disp, depth, n) = epipolar_check(&rig_opts, seed, &fit);
    println!("  world frame, {n} boundary points: row diff max {row:.4} px, disparity err max {disp:.4} px, depth err max {depth:.4} mm");
    assert!(r.views_used >= 10, "{r:?}");
    assert!(r.rms_stereo_px < 0.3, "{r:?}");
    assert!(truth.fx_rel_err < 0.005, "{truth:?}");
    // Measured (20 views): 0.40 %, 0.93 % (rigs 1, 2) at 640x512; 0.58 %, 2.4 % at 320x256,
    // where the baseline trades against the principal points (disparities stay within 0.3 px).
    assert!(truth.baseline_rel_err < baseline_tol, "{truth:?}");
    assert!(n > 20);
    // Worst over ~300 boundary points, out to 3 px from the image edges (measured: rows
    // 0.08-0.35 px, disparities 0.10-0.57 px; the worst sit at the periphery).
    assert!(row < 0.4 && disp < 0.7, "row {row} disparity {disp}");
}

#[test]
fn calibration_matches_the_true_rig_at_640x512() {
    for seed in [1, 2] {
        check_rig(640, 512, seed, 0.01);
    }
}

#[test]
fn calibration_matches_the_true_rig_at_320x256() {
    for seed in [1, 2] {
        check_rig(320, 256, seed, 0.03);
    }
}

#[test]
fn cache_round_trips_and_a_bad_cache_is_replaced() {
    let dir = std::env::temp_dir().join(format!("dissect-endoscope-cache-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let rig = StereoRig::new(&rig_options(320, 256), 3);
    let options = ChessboardOptions {
        views: 8,
        ..ChessboardOptions::default()
    };
    let (first, source) = load_or_calibrate(&dir, &rig, &options, 5).unwrap();
    assert_eq!(source, CalibrationSource::Fitted);
    let (again, source) = load_or_calibrate(&dir, &rig, &options, 5).unwrap();
    assert_eq!(source, CalibrationSource::Cached);
    assert_eq!(first, again);

    // Another seed (or board, or rig) is not this cache.
    let (_, source) = load_or_calibrate(&dir, &rig, &options, 6).unwrap();
    assert!(
        matches!(&source, CalibrationSource::Refitted { warning } if warning.contains("other settings")),
        "{source:?}"
    );
    let other_rig = StereoRig::new(&rig_options(320, 256), 4);
    let (_, source) = load_or_calibrate(&dir, &other_rig, &options, 6).unwrap();
    assert!(matches!(source, CalibrationSource::Refitted { .. }), "{source:?}");

    // A corrupt calibration file is refitted, not read.
    let path = dir.join(CALIBRATION_FILE);
    std::fs::write(&path, b"{ not json").unwrap();
    let (fixed, source) = load_or_calibrate(&dir, &other_rig, &options, 6).unwrap();
    assert!(
        matches!(&source, CalibrationSource::Refitted { warning } if warning.contains("changed")),
        "{source:?}"
    );
    let (cached, source) = load_or_calibrate(&dir, &other_rig, &options, 6).unwrap();
    assert_eq!(source, CalibrationSource::Cached);
    assert_eq!(fixed, cached);
    // A calibration file edited to other (valid) numbers is caught too.
    let text = std::fs::read_to_string(&path).unwrap();
    std::fs::write(&path, text.replacen("\"fx\": ", "\"fx\": 1", 1)).unwrap();
    let (_, source) = load_or_calibrate(&dir, &other_rig, &options, 6).unwrap();
    assert!(matches!(source, CalibrationSource::Refitted { .. }), "{source:?}");
    let _ = std::fs::remove_dir_all(&dir);
}
