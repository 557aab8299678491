//! The stereo and perception part of the main job: render the simulated endoscope, match the
//! rectified pair with SGM, reconstruct 3D points, sample them at the true tissue boundary with
//! the paper's 10x10 window, segment the tissues and find the instrument's keypoints with the
//! shipped model, and measure everything against the simulator's ground truth.

use std::path::Path;
use std::time::Instant;

use anyhow::Result;
use serde::Serialize;
use sim::camera::RigOptions;
use sim::scene::SceneKind;
use sim::world::{SimWorld, WorldOptions};
use stereo::{GrayImage, RectifiedStereo, SgmMatcher, SgmParams, WindowSampling};

/// What the stereo stage achieved on one simulated frame.
#[derive(Clone, Debug, Serialize)]
pub struct StereoReport {
    pub scene: String,
    pub width: usize,
    pub height: usize,
    pub render_ms: f64,
    pub sgm_ms: f64,
    /// Of the pixels with true disparity: share matched, and share missing or > 2 px off.
    pub density: f64,
    pub bad_or_missing: f64,
    /// Among matched pixels with truth, share off by more than 2 px.
    pub bad_among_matched: f64,
    /// 3D error of window-sampled points at the visible part of the true boundary line, mm.
    pub boundary_points: usize,
    pub boundary_error_mean_mm: f64,
    pub boundary_error_max_mm: f64,
    pub perception: PerceptionReport,
}

/// What the shipped model achieved on the frame's rectified left view.
#[derive(Clone, Debug, Serialize)]
pub struct PerceptionReport {
    /// Milliseconds for the whole prediction (resize, network, decoding).
    pub predict_ms: f64,
    /// Intersection over union of each tissue's predicted and true masks.
    pub tissue_iou: Vec<(String, f64)>,
    /// The instrument in view, the class the model gave it (if found) and the pixel errors of
    /// its visible keypoints (paper's order; `None` where the keypoint is not visible).
    pub instrument: Option<String>,
    pub predicted_instrument: Option<String>,
    pub keypoint_error_px: Vec<Option<f64>>,
}

/// Runs the shipped model on a rendered frame and scores it against the frame's truth.
pub fn perceive(frame: &sim::render::Frame, kind: SceneKind) -> Result<(PerceptionReport, Vec<u8>)> {
    let predictor = crate::vision::load_predictor(None)?;
    let start = Instant::now();
    let prediction = predictor.predict(frame.left_rect.view());
    let predict_ms = start.elapsed().as_secs_f64() * 1e3;
    let [background, raised] = kind.categories();
    let mut tissue_iou = Vec::new();
    for (id, name) in [
        (sim::render::BACKGROUND_TISSUE_ID, background),
        (sim::render::RAISED_TISSUE_ID, raised),
    ] {
        let class = perception::model::Class::from_name(name).expect("a tissue the model knows");
        let (mut both, mut either) = (0usize, 0usize);
        for (&truth, &predicted) in frame.labels.iter().zip(&prediction.masks.classes) {
            let (t, p) = (truth == id, predicted == class);
            both += (t && p) as usize;
            either += (t || p) as usize;
        }
        tissue_iou.push((name.to_string(), both as f64 / either.max(1) as f64));
    }
    let truth = frame.keypoints.first();
    let found = truth.and_then(|t| {
        prediction
            .instruments
            .iter()
            .max_by(|a, b| a.score.total_cmp(&b.score))
            .map(|p| (t, p))
    });
    let keypoint_error_px = match found {
        Some((t, p)) => {
            t.uv.iter()
                .zip(&t.visible)
                .zip(p.points.to_array())
                .map(|((uv, &visible), kp)| visible.then(|| ((kp.x - uv[0]).powi(2) + (kp.y - uv[1]).powi(2)).sqrt()))
                .collect()
        }
        None => Vec::new(),
    };
    let overlay = crate::vision::draw_overlay(frame.left_rect.data(), &prediction);
    Ok((
        PerceptionReport {
            predict_ms,
            tissue_iou,
            instrument: truth.map(|t| t.instrument.to_string()),
            predicted_instrument: found.map(|(_, p)| p.class.name().to_string()),
            keypoint_error_px,
        },
        overlay,
    ))
}

/// Disparity accuracy against ground truth (+inf = unknown in both).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct DisparityAccuracy {
    /// Of the pixels with true disparity: share matched.
    pub density: f64,
    /// Of the pixels with true disparity: share missing or more than 2 px off.
    pub bad_or_missing: f64,
    /// Among matched pixels with truth: share more than 2 px off.
    pub bad_among_matched: f64,
}

/// Scores `estimate` against `truth` at the Middlebury threshold of 2 px.
pub fn disparity_accuracy(estimate: &[f32], truth: &[f32]) -> DisparityAccuracy {
    let (mut with_truth, mut matched, mut good, mut matched_bad) = (0usize, 0usize, 0usize, 0usize);
    for (d, t) in estimate.iter().zip(truth) {
        if t.is_finite() {
            with_truth += 1;
            if d.is_finite() {
                matched += 1;
                if (d - t).abs() <= 2.0 {
                    good += 1;
                } else {
                    matched_bad += 1;
                }
            }
        }
    }
    DisparityAccuracy {
        density: matched as f64 / with_truth.max(1) as f64,
        bad_or_missing: 1.0 - good as f64 / with_truth.max(1) as f64,
        bad_among_matched: matched_bad as f64 / matched.max(1) as f64,
    }
}

/// The grey image SGM matches (imaging's BT.601 luma of the 8-bit RGB frame).
pub fn grey(img: &imaging::RgbImage) -> Result<GrayImage> {
    Ok(img.to_gray())
}

/// Runs the stereo stage on a simulated `kind` scene and writes its images into `out`.
pub fn run_stereo_demo(kind: SceneKind, seed: u64, out: &Path) -> Result<StereoReport> {
    let mut options = WorldOptions::new(kind, seed);
    options.rig = RigOptions::default();
    let mut world = SimWorld::new(&options)?;
    let start = Instant::now();
    let frame = world.camera.render_with(false);
    let render_ms = start.elapsed().as_secs_f64() * 1e3;
    let rig = world.camera.rig().clone();
    let (w, h) = (rig.width, rig.height);
    let max_disp = frame
        .disparity_px
        .iter()
        .filter(|d| d.is_finite())
        .fold(0.0f32, |a, b| a.max(*b));
    let num_disp = ((max_disp as u32 + 8).div_ceil(16) * 16).max(16);
    let mut matcher = SgmMatcher::new(SgmParams {
        num_disp,
        ..SgmParams::default()
    })?;
    let (left, right) = (grey(&frame.left_rect)?, grey(&frame.right_rect)?);
    let start = Instant::now();
    let disparity = matcher.compute(&left, &right)?;
    let sgm_ms = start.elapsed().as_secs_f64() * 1e3;

    let accuracy = disparity_accuracy(disparity.data(), &frame.disparity_px);
    let camera = RectifiedStereo {
        fx_px: rig.rectified.fx,
        fy_px: rig.rectified.fy,
        cx_px: rig.rectified.cx,
        cy_px: rig.rectified.cy,
        baseline_m: rig.baseline_m,
        doffs_px: 0.0,
    };
    let points = stereo::reconstruct(&disparity, &camera)?;
    let errors: Vec<f64> = frame
        .boundary
        .uv
        .iter()
        .zip(&frame.boundary.xyz_c)
        .filter_map(|(uv, xyz)| {
            // Only where the boundary is in sight (not behind the instrument).
            let i = uv[1].round() as usize * w + uv[0].round() as usize;
            let tissue = matches!(
                frame.labels[i],
                sim::render::BACKGROUND_TISSUE_ID | sim::render::RAISED_TISSUE_ID
            );
            if !tissue || (frame.depth_m[i] as f64 - xyz[2]).abs() > 0.001 {
                return None;
            }
            let s = stereo::sample_window(
                &points,
                uv[0].round() as usize,
                uv[1].round() as usize,
                &WindowSampling::default(),
            )?;
            let d = (0..3).map(|k| (s.point[k] - xyz[k]).powi(2)).sum::<f64>().sqrt();
            Some(d * 1e3)
        })
        .collect();
    imaging::write_png(out.join(format!("{}_left.png", kind.name())), &frame.left_rect)?;
    imaging::write_pfm(out.join(format!("{}_disparity_sgm.pfm", kind.name())), disparity.view())?;
    imaging::write_pfm(
        out.join(format!("{}_disparity_true.pfm", kind.name())),
        imaging::FloatView::new(w, h, &frame.disparity_px)?,
    )?;
    let (perception, overlay) = perceive(&frame, kind)?;
    imaging::write_png(
        out.join(format!("{}_perception.png", kind.name())),
        &imaging::RgbView::new(w, h, &overlay)?,
    )?;
    let n = errors.len().max(1) as f64;
    Ok(StereoReport {
        scene: kind.name().into(),
        width: w,
        height: h,
        render_ms,
        sgm_ms,
        density: accuracy.density,
        bad_or_missing: accuracy.bad_or_missing,
        bad_among_matched: accuracy.bad_among_matched,
        boundary_points: errors.len(),
        boundary_error_mean_mm: errors.iter().sum::<f64>() / n,
        boundary_error_max_mm: errors.iter().cloned().fold(0.0, f64::max),
        perception,
    })
}
