//! The simulated endoscope calibrated as a real one is: chessboard views rendered into the raw
//! cameras ([`sim::chessboard`]), detected and fitted by [`calibration::camera`]; the loop then
//! rectifies and triangulates with that calibration, never with the renderer's intrinsics.
//!
//! The fit is cached per output folder (`endoscope_calibration.json`, with a key file saying
//! which rig, board and seed it came from, [`crate::cache`]); a stale or unreadable cache is
//! refitted and the reason returned, never used.
//!
//! Ground truth: [`sim_frame_from_calibrated`] and [`compare_with_truth`] read the rig's true
//! models, for metrics and tests only; nothing the loop decides may go through them.

use std::path::Path;
use std::time::Instant;

use anyhow::Context;
use calibration::camera::{calibrate_stereo, BoardSize, StereoCalibration, StereoOptions, Views};
use geometry::{Pose, Vector3};
use serde::{Deserialize, Serialize};
use sim::camera::StereoRig;
use sim::chessboard::{render_chessboard_views, ChessboardOptions};
use stereo::{Rectification, RectifiedStereo};

use crate::cache::{fnv1a, KeyedCache};

/// Calibration file name in an output folder.
pub const CALIBRATION_FILE: &str = "endoscope_calibration.json";
/// What the cached calibration was fitted from.
pub const KEY_FILE: &str = "endoscope_calibration.key.json";
const KEY_FORMAT: &str = "dissect-endoscope-calibration-key";
const KEY_VERSION: u32 = 2;

/// Headline figures of a fit.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CalibrationReport {
    pub views_rendered: usize,
    pub views_used: usize,
    /// Views where the board was not found in one or both images.
    pub views_without_board: usize,
    /// Views the calibration dropped as outliers.
    pub views_rejected: usize,
    /// RMS reprojection error of the stereo fit (px).
    pub rms_stereo_px: f64,
    pub rms_left_px: f64,
    pub rms_right_px: f64,
    /// Rendering the views (s).
    pub render_s: f64,
    /// Detection and fitting (s).
    pub fit_s: f64,
}

/// A fitted endoscope: the calibration, its rectification and the figures of the fit.
#[derive(Clone, Debug)]
pub struct EndoscopeCalibration {
    pub calibration: StereoCalibration,
    pub rectification: Rectification,
    pub camera: RectifiedStereo,
    pub report: CalibrationReport,
}

pub use crate::cache::CacheSource as CalibrationSource;

/// Renders the chessboard views, detects the board and fits the stereo calibration.
pub fn calibrate_sim_endoscope(
    rig: &StereoRig,
    options: &ChessboardOptions,
    seed: u64,
) -> anyhow::Result<EndoscopeCalibration> {
    let start = Instant::now();
    let views = render_chessboard_views(rig, options, seed).context("rendering the calibration chessboard")?;
    let render_s = start.elapsed().as_secs_f64();
    let start = Instant::now();
    let left: Vec<_> = views.iter().map(|v| v.left.to_gray()).collect();
    let right: Vec<_> = views.iter().map(|v| v.right.to_gray()).collect();
    let board = BoardSize::new(options.cols, options.rows)?;
    let calibration = calibrate_stereo(
        Views::Images(&left),
        Views::Images(&right),
        board,
        options.square_m,
        &StereoOptions::default(),
    )
    .with_context(|| format!("calibrating the endoscope from {} chessboard views", views.len()))?;
    let fit_s = start.elapsed().as_secs_f64();
    let (rectification, camera) = calibration.rectified()?;
    let without = calibration.pairs_without_board.len();
    let report = CalibrationReport {
        views_rendered: views.len(),
        views_used: calibration.pairs_used.len(),
        views_without_board: without,
        views_rejected: views.len() - without - calibration.pairs_used.len(),
        rms_stereo_px: calibration.rms_stereo_px,
        rms_left_px: calibration.rms_left_px,
        rms_right_px: calibration.rms_right_px,
        render_s,
        fit_s,
    };
    Ok(EndoscopeCalibration {
        calibration,
        rectification,
        camera,
        report,
    })
}

/// What a cached calibration must have been fitted from to be reused.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct CalibrationKey {
    width: usize,
    height: usize,
    /// FNV-1a of the rig's full true description (a different rig seed changes it).
    rig: String,
    board: ChessboardOptions,
    seed: u64,
}

fn key_of(rig: &StereoRig, options: &ChessboardOptions, seed: u64) -> CalibrationKey {
    // Debug prints every f64 in its shortest round-trip form: the string is the rig, exactly.
    CalibrationKey {
        width: rig.width,
        height: rig.height,
        rig: fnv1a(format!("{rig:?}").as_bytes()),
        board: options.clone(),
        seed,
    }
}

fn cache(dir: &Path) -> KeyedCache {
    KeyedCache::new(dir, CALIBRATION_FILE, KEY_FILE, KEY_FORMAT, KEY_VERSION)
}

/// Why the cache at `dir` cannot be used, or the calibration in it.
fn read_cache(dir: &Path, key: &CalibrationKey) -> Result<StereoCalibration, String> {
    let cache = cache(dir);
    let cal_path = cache.check(key)?;
    let cal = StereoCalibration::load_json(cal_path).map_err(|e| e.to_string())?;
    if (cal.left.width as usize, cal.left.height as usize) != (key.width, key.height) {
        return Err(format!(
            "{}: {}x{} images, the rig's are {}x{}",
            cal_path.display(),
            cal.left.width,
            cal.left.height,
            key.width,
            key.height
        ));
    }
    Ok(cal)
}

/// The endoscope's calibration for output folder `dir`: the cached one when it was fitted
/// from this rig, board and seed, else a new fit, saved ([`KeyedCache::store`]).
pub fn load_or_calibrate(
    dir: &Path,
    rig: &StereoRig,
    options: &ChessboardOptions,
    seed: u64,
) -> anyhow::Result<(StereoCalibration, CalibrationSource)> {
    let key = key_of(rig, options, seed);
    let existed = cache(dir).exists();
    let warning = match read_cache(dir, &key) {
        Ok(cal) => return Ok((cal, CalibrationSource::Cached)),
        Err(why) => why,
    };
    let fitted = calibrate_sim_endoscope(rig, options, seed)?;
    cache(dir).store(&key, |path| Ok(fitted.calibration.save_json(path)?))?;
    let source = if existed {
        CalibrationSource::Refitted {
            warning: format!("endoscope calibration refitted: {warning}"),
        }
    } else {
        CalibrationSource::Fitted
    };
    Ok((fitted.calibration, source))
}

/// GROUND TRUTH, for metrics only: `g_sim_ours`, the pose mapping a point in OUR rectified left
/// frame (the calibration's rectification) into the SIMULATOR's left rectified frame C. Both
/// frames sit at the left raw camera's optical centre (ours up to the calibration's error);
/// the rotation is the rig's true raw-to-rectified one after undoing ours (`p_raw = R1^T p_ours`).
pub fn sim_frame_from_calibrated(rig: &StereoRig, calibration: &StereoCalibration) -> Pose {
    Pose::from_rotation(rig.left.r_rect_raw * calibration.rectification.r1().transpose())
}

/// GROUND TRUTH, for metrics only: how far a fit is from the rig's true models.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EndoscopeTruth {
    /// Largest relative error of fx and fy over both cameras.
    pub fx_rel_err: f64,
    /// Largest principal point error over both cameras (px).
    pub principal_point_err_px: f64,
    pub baseline_rel_err: f64,
    /// Angle between the fitted and true rotation of the right camera relative to the left (rad).
    pub rotation_err_rad: f64,
    /// Largest pixel error of the fitted left model over true rays through the image.
    pub left_projection_err_px: f64,
    /// Largest pixel error of the fitted right camera (extrinsics and model) for points at
    /// the working distance (80 mm along the left camera's rays).
    pub right_projection_err_px: f64,
}

/// GROUND TRUTH, for metrics only: compares the fit with the rig's true raw cameras.
pub fn compare_with_truth(rig: &StereoRig, fit: &EndoscopeCalibration) -> EndoscopeTruth {
    let cal = &fit.calibration;
    let pairs = [(&cal.left, &rig.left), (&cal.right, &rig.right)];
    let fx_rel_err = pairs
        .iter()
        .flat_map(|(c, t)| {
            [
                (c.fx / t.intrinsics.fx - 1.0).abs(),
                (c.fy / t.intrinsics.fy - 1.0).abs(),
            ]
        })
        .fold(0.0, f64::max);
    let principal_point_err_px = pairs
        .iter()
        .map(|(c, t)| (c.cx - t.intrinsics.cx).hypot(c.cy - t.intrinsics.cy))
        .fold(0.0, f64::max);
    let g_rl_true = rig.g_lr().inverse();
    let baseline_rel_err = (cal.baseline_m() / g_rl_true.translation.norm() - 1.0).abs();
    let rotation_err_rad = geometry::so3_log(&(g_rl_true.rotation.transpose() * cal.r())).norm();
    // True rays through a grid over the left raw image (the fold excluded), at 80 mm.
    let true_pixel = |cam: &sim::camera::RawCamera, p: &Vector3<f64>| {
        let (xd, yd) = cam.distortion.apply(p.x / p.z, p.y / p.z);
        [
            cam.intrinsics.fx * xd + cam.intrinsics.cx,
            cam.intrinsics.fy * yd + cam.intrinsics.cy,
        ]
    };
    let k = &rig.left.intrinsics;
    let (mut left_err, mut right_err): (f64, f64) = (0.0, 0.0);
    for j in 0..=8 {
        for i in 0..=8 {
            let u = i as f64 / 8.0 * (rig.width - 1) as f64;
            let v = j as f64 / 8.0 * (rig.height - 1) as f64;
            let xd = ((u - k.cx) / k.fx, (v - k.cy) / k.fy);
            let x = rig.left.distortion.remove(xd.0, xd.1);
            // Beyond the distortion's fold the ray does not image back to (u, v): skip it.
            let back = rig.left.distortion.apply(x.0, x.1);
            if (back.0 - xd.0).hypot(back.1 - xd.1) > 1e-9 {
                continue;
            }
            let p_l = Vector3::new(x.0, x.1, 1.0) * 0.08;
            if let Some(q) = cal.left.project(&p_l) {
                left_err = left_err.max((q.x - u).hypot(q.y - v));
            }
            let p_r = g_rl_true.transform_point(&p_l);
            let t = true_pixel(&rig.right, &p_r);
            if let Some(q) = cal.right.project(&cal.g_rl().transform_point(&p_l)) {
                right_err = right_err.max((q.x - t[0]).hypot(q.y - t[1]));
            }
        }
    }
    EndoscopeTruth {
        fx_rel_err,
        principal_point_err_px,
        baseline_rel_err,
        rotation_err_rad,
        left_projection_err_px: left_err,
        right_projection_err_px: right_err,
    }
}
