//! Shared by the simulator tests and the error-table example: a rendered frame's TRUE labels,
//! its SGM disparity and camera, and the true boundary to score against.

#![allow(dead_code)]

use planning::BoundaryPath;
use sim::render::{BACKGROUND_TISSUE_ID, RAISED_TISSUE_ID};
use sim::scene::SceneKind;
use sim::world::{SimWorld, WorldOptions};
use stereo::{Disparity, GrayImage, RectifiedStereo, SgmMatcher, SgmParams, WindowSampling};

/// The tissue class ids in the label image given to the planner.
pub const TISSUES: [u8; 2] = [BACKGROUND_TISSUE_ID as u8, RAISED_TISSUE_ID as u8];

/// What the planner gets from one frame, and the truth to score it against.
pub struct Case {
    pub kind: SceneKind,
    pub seed: u64,
    pub labels: GrayImage,
    pub disparity: Disparity,
    pub camera: RectifiedStereo,
    /// The true boundary line in C (0.5 mm samples) and its pixels.
    pub truth_xyz: Vec<[f64; 3]>,
    pub truth_uv: Vec<[f64; 2]>,
    /// Per true sample: on tissue in sight (not behind the instrument).
    pub truth_visible: Vec<bool>,
    /// Share of pixels with true disparity that SGM left missing or more than 2 px off.
    pub bad_or_missing: f64,
    /// The true disparity (+inf where unknown): for diagnostics only.
    pub true_disparity: Vec<f32>,
    /// The rectified grey views SGM matched.
    pub left: GrayImage,
    pub right: GrayImage,
}

/// Renders `kind` with `seed` as `dissect run` does (640x512, the hook in view), and matches
/// the rectified pair with SGM.
pub fn case(kind: SceneKind, seed: u64) -> Case {
    let options = WorldOptions::new(kind, seed);
    let mut world = SimWorld::new(&options).expect("a simulated world");
    let frame = world.camera.render_with(false);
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
    })
    .expect("SGM parameters");
    let (left, right) = (frame.left_rect.to_gray(), frame.right_rect.to_gray());
    let disparity = matcher.compute(&left, &right).expect("a disparity map");
    let (mut with_truth, mut good) = (0usize, 0usize);
    for (d, t) in disparity.data().iter().zip(&frame.disparity_px) {
        if t.is_finite() {
            with_truth += 1;
            good += (d.is_finite() && (d - t).abs() <= 2.0) as usize;
        }
    }
    let camera = RectifiedStereo {
        fx_px: rig.rectified.fx,
        fy_px: rig.rectified.fy,
        cx_px: rig.rectified.cx,
        cy_px: rig.rectified.cy,
        baseline_m: rig.baseline_m,
        doffs_px: 0.0,
    };
    let labels = GrayImage::new(w, h, frame.labels.iter().map(|&l| l.min(255) as u8).collect()).expect("labels");
    let truth_visible = frame
        .boundary
        .uv
        .iter()
        .zip(&frame.boundary.xyz_c)
        .map(|(uv, xyz)| {
            let i = uv[1].round() as usize * w + uv[0].round() as usize;
            let tissue = matches!(frame.labels[i], BACKGROUND_TISSUE_ID | RAISED_TISSUE_ID);
            tissue && (frame.depth_m[i] as f64 - xyz[2]).abs() <= 0.001
        })
        .collect();
    Case {
        kind,
        seed,
        labels,
        disparity,
        camera,
        truth_xyz: frame.boundary.xyz_c.clone(),
        truth_uv: frame.boundary.uv.clone(),
        truth_visible,
        bad_or_missing: 1.0 - good as f64 / with_truth.max(1) as f64,
        true_disparity: frame.disparity_px.clone(),
        left,
        right,
    }
}

fn norm(a: [f64; 3]) -> f64 {
    (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt()
}

/// Distance from `p` to the polyline through `line`, metres.
pub fn distance_to_polyline(p: &[f64; 3], line: &[[f64; 3]]) -> f64 {
    if line.len() == 1 {
        return norm([p[0] - line[0][0], p[1] - line[0][1], p[2] - line[0][2]]);
    }
    line.windows(2)
        .map(|s| {
            let (a, b) = (s[0], s[1]);
            let ab = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
            let ap = [p[0] - a[0], p[1] - a[1], p[2] - a[2]];
            let len2 = ab.iter().map(|x| x * x).sum::<f64>().max(1e-18);
            let t = ((ap[0] * ab[0] + ap[1] * ab[1] + ap[2] * ab[2]) / len2).clamp(0.0, 1.0);
            norm([ap[0] - t * ab[0], ap[1] - t * ab[1], ap[2] - t * ab[2]])
        })
        .fold(f64::INFINITY, f64::min)
}

/// How a planned path scores against the truth.
#[derive(Debug, Clone, Copy)]
pub struct Score {
    pub points: usize,
    pub mean_mm: f64,
    pub max_mm: f64,
    /// Share of the visible true boundary within 1.5 spacings of a planned point.
    pub coverage: f64,
}

pub fn score(case: &Case, path: &BoundaryPath, spacing_m: f64) -> Score {
    let errors: Vec<f64> = path
        .points
        .iter()
        .map(|g| distance_to_polyline(&g.xyz_c, &case.truth_xyz) * 1e3)
        .collect();
    let visible: Vec<&[f64; 3]> = case
        .truth_xyz
        .iter()
        .zip(&case.truth_visible)
        .filter(|(_, &v)| v)
        .map(|(p, _)| p)
        .collect();
    let covered = visible
        .iter()
        .filter(|t| {
            path.points
                .iter()
                .any(|g| norm([g.xyz_c[0] - t[0], g.xyz_c[1] - t[1], g.xyz_c[2] - t[2]]) <= 1.5 * spacing_m)
        })
        .count();
    Score {
        points: errors.len(),
        mean_mm: errors.iter().sum::<f64>() / errors.len().max(1) as f64,
        max_mm: errors.iter().cloned().fold(0.0, f64::max),
        coverage: covered as f64 / visible.len().max(1) as f64,
    }
}

/// The baseline (`dissect run` today): the paper's window mean at the visible TRUE boundary
/// pixels, errors in mm as (mean, max).
pub fn baseline(case: &Case) -> (f64, f64) {
    let points = stereo::reconstruct(&case.disparity, &case.camera).expect("points");
    let errors: Vec<f64> = case
        .truth_uv
        .iter()
        .zip(&case.truth_xyz)
        .zip(&case.truth_visible)
        .filter(|(_, &v)| v)
        .filter_map(|((uv, xyz), _)| {
            let s = stereo::sample_window(
                &points,
                uv[0].round() as usize,
                uv[1].round() as usize,
                &WindowSampling::default(),
            )?;
            Some(norm([s.point[0] - xyz[0], s.point[1] - xyz[1], s.point[2] - xyz[2]]) * 1e3)
        })
        .collect();
    (
        errors.iter().sum::<f64>() / errors.len().max(1) as f64,
        errors.iter().cloned().fold(0.0, f64::max),
    )
}
