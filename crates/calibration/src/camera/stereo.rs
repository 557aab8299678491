//! Stereo calibration: each camera by Zhang's method, then the extrinsics (R, T) and the
//! left-camera board poses by Levenberg-Marquardt with the intrinsics fixed (as OpenCV's
//! `stereoCalibrate` with `CALIB_FIX_INTRINSIC`), with outlier pairs dropped.

use std::path::PathBuf;

use geometry::{so3_exp, so3_log, Pose};
use imaging::GrayImage;
use nalgebra::{Matrix3, Vector2, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use stereo::{stereo_rectify, Rectification, RectifiedStereo, RectifyOptions, StereoRectification};

use super::chessboard::{find_chessboard, BoardSize, ChessboardOptions};
use super::lm::{self, Problem};
use super::model::CameraModel;
use super::zhang::{
    calibrate_camera, check_views, outlier_positions, params_to_pose, pose_to_params, push_residuals,
    CalibrationOptions, CameraCalibration,
};
use super::CameraError;

/// Options of [`calibrate_stereo`].
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StereoOptions {
    pub chessboard: ChessboardOptions,
    pub calibration: CalibrationOptions,
    pub rectify: RectifyOptions,
}

/// A calibrated stereo pair. Lengths (T, the baseline, Q) are in metres: the board square is
/// given in metres at calibration and recorded as `square_m`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StereoCalibration {
    pub board: BoardSize,
    /// Side of a board square, metres.
    pub square_m: f64,
    pub left: CameraModel,
    pub right: CameraModel,
    /// OpenCV's R, row-major: `p_right = R p_left + T`.
    pub rotation: [[f64; 3]; 3],
    /// OpenCV's T, metres.
    pub translation: [f64; 3],
    /// RMS reprojection error of the left camera's own calibration (px).
    pub rms_left_px: f64,
    /// RMS reprojection error of the right camera's own calibration (px).
    pub rms_right_px: f64,
    /// RMS reprojection error of the stereo fit over both cameras (px).
    pub rms_stereo_px: f64,
    /// Indices (into the input pairs) of the pairs used.
    pub pairs_used: Vec<usize>,
    /// Stereo RMS of each used pair (px).
    pub per_pair_rms_px: Vec<f64>,
    /// Indices of input pairs with no board found in one or both images.
    pub pairs_without_board: Vec<usize>,
    /// Bouguet rectification of the pair.
    pub rectification: StereoRectification,
}

impl StereoCalibration {
    /// R as a matrix.
    pub fn r(&self) -> Matrix3<f64> {
        Matrix3::from_fn(|i, j| self.rotation[i][j])
    }

    /// T as a vector.
    pub fn t(&self) -> Vector3<f64> {
        Vector3::from(self.translation)
    }

    /// `g_rl`: the left camera frame in the right camera frame.
    pub fn g_rl(&self) -> Pose {
        Pose::new(self.r(), self.t())
    }

    /// Distance between the optical centres, metres.
    pub fn baseline_m(&self) -> f64 {
        self.t().norm()
    }

    /// The rectified geometry of the pair: the remap tables of the stored rectification and
    /// the rectified pinhole pair in metres that [`::stereo::reconstruct()`] takes. Fails for
    /// cameras stacked vertically (the matcher works along rows).
    pub fn rectified(&self) -> Result<(Rectification, RectifiedStereo), CameraError> {
        let rect = Rectification::from_params(&self.left, &self.right, self.rectification.clone())?;
        let camera = rect.camera()?;
        Ok((rect, camera))
    }

    /// The figures the CLI prints (`--json`).
    pub fn summary(&self) -> CalibrationSummary {
        CalibrationSummary {
            rms_left: self.rms_left_px,
            rms_right: self.rms_right_px,
            rms_stereo: self.rms_stereo_px,
            baseline_m: self.baseline_m(),
            pairs_used: self.pairs_used.len(),
        }
    }
}

/// Headline figures of a stereo calibration: RMS reprojection errors (px), baseline (metres)
/// and the number of pairs used.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CalibrationSummary {
    pub rms_left: f64,
    pub rms_right: f64,
    pub rms_stereo: f64,
    pub baseline_m: f64,
    pub pairs_used: usize,
}

fn mat_rows(m: &Matrix3<f64>) -> [[f64; 3]; 3] {
    [
        [m[(0, 0)], m[(0, 1)], m[(0, 2)]],
        [m[(1, 0)], m[(1, 1)], m[(1, 2)]],
        [m[(2, 0)], m[(2, 1)], m[(2, 2)]],
    ]
}

/// Input images of one camera.
pub enum Views<'a> {
    Images(&'a [GrayImage]),
    Paths(&'a [PathBuf]),
}

/// Corners per view (`None`: no board) and the common image size.
type Detections = (Vec<Option<Vec<Vector2<f64>>>>, u32, u32);
/// One view's corners, image size and name.
type Detection = (Option<Vec<Vector2<f64>>>, u32, u32, String);

fn detect_all(
    views: &Views,
    board: BoardSize,
    options: &ChessboardOptions,
    side: &str,
) -> Result<Detections, CameraError> {
    let n = match views {
        Views::Images(v) => v.len(),
        Views::Paths(v) => v.len(),
    };
    let results: Vec<Result<Detection, CameraError>> = (0..n)
        .into_par_iter()
        .map(|i| {
            let (owned, name);
            let img: &GrayImage = match views {
                Views::Images(v) => {
                    name = format!("{side} image {i}");
                    &v[i]
                }
                Views::Paths(p) => {
                    name = p[i].display().to_string();
                    owned = imaging::read_gray(&p[i])?;
                    &owned
                }
            };
            let found = match find_chessboard(img, board, options, &name) {
                Ok(c) => Some(c),
                Err(CameraError::BoardNotFound { .. }) => None,
                Err(e) => return Err(e),
            };
            Ok((found, img.width() as u32, img.height() as u32, name))
        })
        .collect();
    let mut out = Vec::with_capacity(n);
    let mut size = None;
    for r in results {
        let (found, w, h, name) = r?;
        match size {
            None => size = Some((w, h)),
            Some((w0, h0)) if (w0, h0) != (w, h) => {
                return Err(CameraError::SizeMismatch {
                    what: name,
                    expected_width: w0,
                    expected_height: h0,
                    got_width: w,
                    got_height: h,
                })
            }
            _ => {}
        }
        out.push(found);
    }
    let (w, h) = size.ok_or_else(|| CameraError::TooFewViews {
        needed: 3,
        got: 0,
        message: format!("no {side} images given"),
    })?;
    Ok((out, w, h))
}

/// Detects the board in every pair and calibrates the stereo camera. `left[i]` and `right[i]`
/// form pair `i`; pairs where either image shows no complete board are skipped. `square_m` is
/// the side of a board square in metres, so that T and the baseline come out in metres.
pub fn calibrate_stereo(
    left: Views,
    right: Views,
    board: BoardSize,
    square_m: f64,
    options: &StereoOptions,
) -> Result<StereoCalibration, CameraError> {
    let (nl, nr) = match (&left, &right) {
        (Views::Images(a), Views::Images(b)) => (a.len(), b.len()),
        (Views::Paths(a), Views::Paths(b)) => (a.len(), b.len()),
        (Views::Images(a), Views::Paths(b)) => (a.len(), b.len()),
        (Views::Paths(a), Views::Images(b)) => (a.len(), b.len()),
    };
    if nl != nr {
        return Err(CameraError::bad(
            "right images",
            nr,
            format!("{nl} left images but {nr} right images; they must pair up"),
        ));
    }
    check_square(square_m)?;
    let (dl, wl, hl) = detect_all(&left, board, &options.chessboard, "left")?;
    let (dr, wr, hr) = detect_all(&right, board, &options.chessboard, "right")?;
    if (wl, hl) != (wr, hr) {
        return Err(CameraError::SizeMismatch {
            what: "right images".into(),
            expected_width: wl,
            expected_height: hl,
            got_width: wr,
            got_height: hr,
        });
    }
    let mut pairs = Vec::new();
    let mut missing = Vec::new();
    for (i, (l, r)) in dl.into_iter().zip(dr).enumerate() {
        match (l, r) {
            (Some(l), Some(r)) => pairs.push((i, l, r)),
            _ => missing.push(i),
        }
    }
    let ids: Vec<usize> = pairs.iter().map(|p| p.0).collect();
    let lv: Vec<Vec<Vector2<f64>>> = pairs.iter().map(|p| p.1.clone()).collect();
    let rv: Vec<Vec<Vector2<f64>>> = pairs.into_iter().map(|p| p.2).collect();
    let mut cal = calibrate_stereo_points(board, square_m, &lv, &rv, wl, hl, options)?;
    cal.pairs_used = cal.pairs_used.iter().map(|k| ids[*k]).collect();
    cal.pairs_without_board = missing;
    Ok(cal)
}

fn check_square(square_m: f64) -> Result<(), CameraError> {
    if !(square_m.is_finite() && square_m > 0.0) {
        return Err(CameraError::bad(
            "square_m",
            square_m,
            "the side of a board square, in metres, must be finite and positive",
        ));
    }
    Ok(())
}

/// Stereo calibration from corners already detected: `left[i]`, `right[i]` are the board's
/// corners (row-major, see [`BoardSize::object_points`]) in pair `i`; `square_m` in metres.
pub fn calibrate_stereo_points(
    board: BoardSize,
    square_m: f64,
    left: &[Vec<Vector2<f64>>],
    right: &[Vec<Vector2<f64>>],
    width: u32,
    height: u32,
    options: &StereoOptions,
) -> Result<StereoCalibration, CameraError> {
    check_square(square_m)?;
    let square = square_m;
    options.calibration.validate()?;
    if left.len() != right.len() {
        return Err(CameraError::bad(
            "right views",
            right.len(),
            format!("{} left views; they must pair up", left.len()),
        ));
    }
    let object = board.object_points(square);
    check_views(&object, left, "left")?;
    check_views(&object, right, "right")?;
    let no_outliers = CalibrationOptions {
        outlier_median_factor: None,
        max_view_rms_px: None,
        ..options.calibration.clone()
    };
    let right = &align_orientation(board, square, left, right, width, height, &no_outliers)?;
    let mut used: Vec<usize> = (0..left.len()).collect();
    loop {
        if used.len() < options.calibration.min_views {
            return Err(CameraError::TooFewViews {
                needed: options.calibration.min_views,
                got: used.len(),
                message: "pairs with a board in both images".into(),
            });
        }
        let lv: Vec<Vec<Vector2<f64>>> = used.iter().map(|i| left[*i].clone()).collect();
        let rv: Vec<Vec<Vector2<f64>>> = used.iter().map(|i| right[*i].clone()).collect();
        let cl = calibrate_camera(&object, &lv, width, height, &no_outliers)?;
        let cr = calibrate_camera(&object, &rv, width, height, &no_outliers)?;
        let (g_rl, poses, per_pair, rms) = stereo_extrinsics(&object, &lv, &rv, &cl, &cr, &options.calibration)?;
        let worst: Vec<f64> = (0..used.len())
            .map(|k| per_pair[k].max(cl.per_view_rms_px[k]).max(cr.per_view_rms_px[k]))
            .collect();
        let drop = outlier_positions(&worst, &options.calibration);
        if !drop.is_empty() && used.len() - drop.len() >= options.calibration.min_views {
            used = used
                .iter()
                .enumerate()
                .filter(|(k, _)| !drop.contains(k))
                .map(|(_, i)| *i)
                .collect();
            continue;
        }
        let _ = poses;
        let rectification = stereo_rectify(
            &cl.camera,
            &cr.camera,
            &g_rl.rotation,
            &g_rl.translation,
            &options.rectify,
        )?;
        return Ok(StereoCalibration {
            board,
            square_m,
            left: cl.camera.clone(),
            right: cr.camera.clone(),
            rotation: mat_rows(&g_rl.rotation),
            translation: [g_rl.translation.x, g_rl.translation.y, g_rl.translation.z],
            rms_left_px: cl.rms_px,
            rms_right_px: cr.rms_px,
            rms_stereo_px: rms,
            pairs_used: used,
            per_pair_rms_px: per_pair,
            pairs_without_board: Vec::new(),
            rectification,
        });
    }
}

/// A chessboard with cols != rows looks the same turned by 180 degrees, so the two images of
/// a pair may number its corners from opposite ends. Calibrates each camera, computes each
/// pair's relative pose with the right corners as they are and reversed, and keeps, per pair,
/// the reading that agrees with the consensus (the relative pose most pairs share).
fn align_orientation(
    board: BoardSize,
    square: f64,
    left: &[Vec<Vector2<f64>>],
    right: &[Vec<Vector2<f64>>],
    width: u32,
    height: u32,
    options: &CalibrationOptions,
) -> Result<Vec<Vec<Vector2<f64>>>, CameraError> {
    let object = board.object_points(square);
    let cl = calibrate_camera(&object, left, width, height, options)?;
    let cr = calibrate_camera(&object, right, width, height, options)?;
    // Turning the board by 180 degrees about its centre renumbers corner k as N-1-k.
    let flip = Pose::new(
        Matrix3::new(-1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0),
        Vector3::new((board.cols - 1) as f64 * square, (board.rows - 1) as f64 * square, 0.0),
    );
    let candidates: Vec<[Pose; 2]> = cl
        .poses
        .iter()
        .zip(&cr.poses)
        .map(|(gl, gr)| {
            let g_lb_inv = gl.inverse();
            [gr.compose(&g_lb_inv), gr.compose(&flip).compose(&g_lb_inv)]
        })
        .collect();
    let angle = |a: &Pose, b: &Pose| so3_log(&(a.rotation.transpose() * b.rotation)).norm();
    let tol = 10f64.to_radians();
    let mut best: Option<(usize, Pose)> = None;
    for c in candidates.iter().flatten() {
        let support = candidates
            .iter()
            .filter(|cs| cs.iter().any(|o| angle(c, o) < tol))
            .count();
        if best.as_ref().is_none_or(|(s, _)| support > *s) {
            best = Some((support, *c));
        }
    }
    let Some((_, reference)) = best else {
        return Ok(right.to_vec());
    };
    Ok(right
        .iter()
        .zip(&candidates)
        .map(|(r, cs)| {
            if angle(&cs[1], &reference) < angle(&cs[0], &reference) {
                r.iter().rev().copied().collect()
            } else {
                r.clone()
            }
        })
        .collect())
}

/// Stereo extrinsics `g_rl` with both cameras fixed: starts from the median of the per-view
/// relative poses and refines R, T and the left board poses jointly. Returns `g_rl`, the
/// left board poses, the per-pair RMS and the overall RMS over both cameras (px).
pub fn stereo_extrinsics(
    object: &[Vector3<f64>],
    left: &[Vec<Vector2<f64>>],
    right: &[Vec<Vector2<f64>>],
    cal_left: &CameraCalibration,
    cal_right: &CameraCalibration,
    options: &CalibrationOptions,
) -> Result<(Pose, Vec<Pose>, Vec<f64>, f64), CameraError> {
    let n = left.len();
    if cal_left.poses.len() != n || cal_right.poses.len() != n || right.len() != n {
        return Err(CameraError::bad(
            "views",
            n,
            "left and right calibrations must cover the same views",
        ));
    }
    // Median initialisation (element-wise over rotation vectors and translations).
    let mut comps: Vec<Vec<f64>> = (0..6).map(|_| Vec::with_capacity(n)).collect();
    for (gl, gr) in cal_left.poses.iter().zip(&cal_right.poses) {
        let g = gr.compose(&gl.inverse());
        let w = so3_log(&g.rotation);
        for k in 0..3 {
            comps[k].push(w[k]);
            comps[3 + k].push(g.translation[k]);
        }
    }
    let med: Vec<f64> = comps
        .iter_mut()
        .map(|c| {
            c.sort_by(f64::total_cmp);
            c[c.len() / 2]
        })
        .collect();
    let mut global = med.clone();
    let mut locals: Vec<[f64; 6]> = cal_left.poses.iter().map(pose_to_params).collect();
    let (cl, cr) = (&cal_left.camera, &cal_right.camera);
    let kl = [cl.fx, cl.fy, cl.cx, cl.cy];
    let kr = [cr.fx, cr.fy, cr.cx, cr.cy];
    let residuals = |v: usize, g: &[f64], l: &[f64; 6], out: &mut Vec<f64>| {
        out.clear();
        let rl = so3_exp(&Vector3::new(l[0], l[1], l[2]));
        let tl = Vector3::new(l[3], l[4], l[5]);
        push_residuals(out, &kl, &cl.distortion, &rl, &tl, object, &left[v]);
        let r = so3_exp(&Vector3::new(g[0], g[1], g[2]));
        let t = Vector3::new(g[3], g[4], g[5]);
        push_residuals(out, &kr, &cr.distortion, &(r * rl), &(r * tl + t), object, &right[v]);
    };
    let p = Problem {
        global_free: vec![true; 6],
        residuals: &residuals,
    };
    let sol = lm::solve(&p, &mut global, &mut locals, options.max_iterations)?;
    let mut per_pair = Vec::with_capacity(n);
    let mut r = Vec::new();
    for (v, l) in locals.iter().enumerate() {
        residuals(v, &global, l, &mut r);
        per_pair.push((r.iter().map(|x| x * x).sum::<f64>() / (2 * object.len()) as f64).sqrt());
    }
    let rms = (sol.sum_sq / (2 * object.len() * n) as f64).sqrt();
    let g_rl = Pose::new(
        so3_exp(&Vector3::new(global[0], global[1], global[2])),
        Vector3::new(global[3], global[4], global[5]),
    );
    if !(rms.is_finite() && g_rl.translation.norm() > 0.0) {
        return Err(CameraError::Numerical("stereo extrinsics diverged".into()));
    }
    Ok((g_rl, locals.iter().map(params_to_pose).collect(), per_pair, rms))
}
