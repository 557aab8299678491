//! Tissue boundary extraction: from the tissue labels, the disparity map and the rectified
//! camera (and, best, the rectified pair), the ordered 3D goal points along the boundary
//! between two tissues, in the left rectified camera frame C (metres; x right, y down,
//! z forward), each with its pixel in the left image and a confidence.
//!
//! The steps follow the seed paper ("Control Algorithm"), with the checks a goal for the arm
//! needs:
//! 1. **Pairs across the boundary**: every contour pixel of the first tissue is paired with the
//!    nearest contour pixel of the second (a `kiddo` KD-tree query) within
//!    [`BoundaryParams::max_pair_gap_px`]; the edge point is where the disparity peaks between
//!    the two (the midpoint when they touch; across a gap only unlabelled pixels, class 0).
//! 2. **3D by window sampling**: a robust quadratic of disparity over the window's valid tissue
//!    pixels ([`BoundaryParams::window_px`], the paper's 10x10), refitted on its inliers (MAD),
//!    evaluated at the edge point. Where each tissue's own fit disagrees by more than
//!    [`BoundaryParams::layer_gap_px`] (the view grazes the crest, the other tissue is seen
//!    behind it) the nearer one is taken. Windows with too few valid pixels, an incoherent
//!    surface or a value outside their data are rejected.
//! 3. **Matching again on the pair** ([`extract_boundary_refined`]): zero-mean normalised
//!    cross-correlation over a small window on the fitted plane, within 1 px of it. SGM's
//!    census windows pull the crest's disparity towards the tissue behind; this removes most
//!    of that pull (see the table).
//! 4. **The boundary's depth profile**: along the boundary, each point's neighbours fit a
//!    smooth disparity profile; points off it are rejected, points with too few neighbours or
//!    in a small cluster are isolated, and the rest move onto it (smoothing). A quadratic over
//!    the whole boundary rejects runs of wrong points that agree with each other.
//! 5. **Farthest-first downsampling** to [`BoundaryParams::spacing_m`], **ordering** along the
//!    minimum spanning tree's longest path, **depth-jump rejection** and **smoothing** along the
//!    path.
//!
//! Measured (`examples/boundary_error.rs`, simulator at 640x512 with the hook in view, the
//! TRUE labels, SGM defaults; distance of each goal to the true boundary line in C, mm):
//!
//! | scene, seeds 1-10 | baseline: 10x10 mean at the true pixels, mean / worst | SGM only, mean / worst | with the pair, mean / worst |
//! |---|---|---|---|
//! | liver | 15.7 / 4718 | 0.56 / 2.81 | 0.43 / 3.90 |
//! | chicken | 19.9 / 7365 | 0.41 / 3.83 | 0.15 / 2.60 |
//!
//! With the pair, 15 of the 20 frames meet both targets (mean <= 0.5 mm, none beyond 2 mm).
//! Liver seeds 4, 7 and 8 miss the mean (SGM is wrong by 0.5-1.3 px over a band along a
//! crest the view grazes, beyond what a 1 px search recovers); liver 9 and chicken 9 have one
//! goal 2.3 and 2.6 mm off.
//!
//! Sampling works in disparity, not in 3D: over a plane in 3D the disparity is affine in the
//! pixel position, so a local quadratic follows the surface, and SGM's error is the same size
//! in disparity everywhere. The point image is therefore not an input: it is
//! `stereo::reconstruct(disparity, camera)`. Class 0 means "no class" (the simulator's and
//! perception's convention).
//!
//! Labels are one class id per pixel (a [`GrayImage`]); `tissues` names the two classes that
//! meet at the boundary. Pixels of other classes (an instrument, nothing) are never sampled.
//! Pure functions, no I/O, deterministic. Errors are [`PlanningError`].
//!
//! ```
//! use planning::{extract_boundary, BoundaryParams};
//! use stereo::{Disparity, GrayImage, RectifiedStereo};
//! // Two tissues meeting at column 60 of a 120x80 image, a plane 80 mm away.
//! let (w, h) = (120, 80);
//! let labels = GrayImage::new(w, h, (0..w * h).map(|i| if i % w < 60 { 1 } else { 2 }).collect())?;
//! let camera = RectifiedStereo { fx_px: 475.0, fy_px: 475.0, cx_px: 59.5, cy_px: 39.5,
//!                                baseline_m: 0.0045, doffs_px: 0.0 };
//! let d = (475.0 * 0.0045 / 0.08) as f32;
//! let disparity = Disparity::new(w, h, vec![d; w * h]).expect("sizes agree");
//! let path = extract_boundary(&labels, [1, 2], &disparity, &camera, &BoundaryParams::default())?;
//! assert!(path.points.len() >= 4);
//! for p in &path.points {
//!     assert!((p.xyz_c[2] - 0.08).abs() < 1e-6 && (p.pixel[0] - 59.5).abs() < 0.01);
//! }
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

mod edges;
pub mod error;
mod fit;
mod index;
pub mod params;
mod path;
mod refine;
mod snap;
pub mod track;
mod window;

pub use error::{PlanningError, Result};
pub use params::BoundaryParams;
pub use refine::RectifiedPair;
pub use snap::snap_to_colour;
use stereo::{Disparity, GrayImage, RectifiedStereo};
pub use track::{boundary_shift, BoundaryShift, ShiftFilter, ShiftParams};

use crate::error::invalid;
use crate::path::{EdgeSample, Profiled};
use crate::window::WindowReject;

/// One goal for the tool: a point of the boundary.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct GoalPoint {
    /// Position in the left rectified camera frame C, metres.
    pub xyz_c: [f64; 3],
    /// Where it shows in the left rectified image, pixels (for overlays).
    pub pixel: [f64; 2],
    /// 0 to 1: the share of valid pixels in its windows, their agreement with the fitted
    /// surface and with the boundary's profile, averaged over the edge points it stands for.
    pub confidence: f64,
}

/// How many candidates each check removed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct Rejections {
    /// Edge points whose window held too few valid tissue pixels.
    pub sparse_window: usize,
    /// Edge points whose window did not agree on one smooth surface.
    pub window_residual: usize,
    /// Edge points with too few neighbours along the boundary, or in a small cluster of
    /// their own.
    pub isolated: usize,
    /// Edge points off the boundary's fitted depth profile.
    pub off_surface: usize,
    /// Goal points that jumped in depth against their path neighbours.
    pub depth_jump: usize,
}

/// The planned boundary.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct BoundaryPath {
    /// Goal points in order along the boundary (starting at the end with the smaller image
    /// column).
    pub points: Vec<GoalPoint>,
    /// The kept edge points (smoothed), pixels: the boundary to draw.
    pub boundary_pixels: Vec<[f64; 2]>,
    /// Edge points found (pairs across the boundary), before any check.
    pub edge_points: usize,
    pub rejected: Rejections,
}

/// How far the refinement searches around the window's disparity, pixels.
const REFINE_SEARCH_PX: f64 = 1.0;

fn validate_camera(camera: &RectifiedStereo) -> Result<()> {
    let positive = |name: &'static str, v: f64| {
        if v > 0.0 && v.is_finite() {
            Ok(())
        } else {
            Err(invalid(name, v, "must be a positive number"))
        }
    };
    positive("camera.fx_px", camera.fx_px)?;
    positive("camera.fy_px", camera.fy_px)?;
    positive("camera.baseline_m", camera.baseline_m)?;
    for (name, v) in [
        ("camera.cx_px", camera.cx_px),
        ("camera.cy_px", camera.cy_px),
        ("camera.doffs_px", camera.doffs_px),
    ] {
        if !v.is_finite() {
            return Err(invalid(name, v, "must be finite"));
        }
    }
    Ok(())
}

/// Extracts the boundary between the tissues `tissues[0]` and `tissues[1]` of `labels` as
/// ordered goal points (see the crate docs for the steps). An image without the boundary
/// gives an empty path, not an error.
pub fn extract_boundary(
    labels: &GrayImage,
    tissues: [u8; 2],
    disparity: &Disparity,
    camera: &RectifiedStereo,
    params: &BoundaryParams,
) -> Result<BoundaryPath> {
    extract_boundary_refined(labels, tissues, disparity, camera, None, params)
}

/// [`extract_boundary`], with each edge point's disparity matched again on the rectified
/// `pair` where one is given (see `refine_radius_px`).
pub fn extract_boundary_refined(
    labels: &GrayImage,
    tissues: [u8; 2],
    disparity: &Disparity,
    camera: &RectifiedStereo,
    pair: Option<RectifiedPair<'_>>,
    params: &BoundaryParams,
) -> Result<BoundaryPath> {
    params.validate()?;
    validate_camera(camera)?;
    if (labels.width(), labels.height()) != disparity.size() {
        return Err(PlanningError::SizeMismatch {
            labels: (labels.width(), labels.height()),
            disparity: disparity.size(),
        });
    }
    if tissues[0] == tissues[1] {
        return Err(invalid(
            "tissues",
            format!("{tissues:?}"),
            "must be two different classes",
        ));
    }
    let edges = edges::edge_points(labels, tissues, disparity, params.max_pair_gap_px);
    let mut rejected = Rejections::default();
    let mut samples = Vec::with_capacity(edges.len());
    for &pixel in &edges {
        match window::fit_window(labels, tissues, disparity, pixel, params) {
            Ok(fit) => samples.push(EdgeSample {
                pixel,
                disparity_px: pair
                    .as_ref()
                    .and_then(|pair| {
                        let both = tissues;
                        let one = fit.support.map(|c| [c]);
                        let classes: &[u8] = match &one {
                            Some(c) => c,
                            None => &both,
                        };
                        refine::refine(
                            pair,
                            labels,
                            classes,
                            pixel,
                            fit.disparity_px,
                            fit.gradient_px,
                            params.refine_radius_px,
                            REFINE_SEARCH_PX,
                        )
                    })
                    .unwrap_or(fit.disparity_px),
                confidence: fit.valid_fraction.min(1.0)
                    * fit.inlier_fraction
                    * (-(fit.rms_px / params.max_window_rms_px).powi(2)).exp(),
            }),
            Err(WindowReject::Sparse) => rejected.sparse_window += 1,
            Err(WindowReject::Residual) => rejected.window_residual += 1,
        }
    }
    let mut profiled = Vec::with_capacity(samples.len());
    for outcome in path::fit_profile(&samples, params) {
        match outcome {
            Profiled::Kept(s) => profiled.push(s),
            Profiled::Isolated => rejected.isolated += 1,
            Profiled::OffSurface => rejected.off_surface += 1,
        }
    }
    let mut kept = Vec::with_capacity(profiled.len());
    let mut xyz = Vec::with_capacity(profiled.len());
    for (s, on) in profiled.iter().zip(path::on_global_surface(&profiled, params)) {
        match camera.point(s.pixel[0], s.pixel[1], s.disparity_px).filter(|_| on) {
            Some(p) => {
                kept.push(*s);
                xyz.push(p);
            }
            None => rejected.off_surface += 1,
        }
    }
    let (chosen, nearest) = path::farthest_first(&xyz, params.spacing_m);
    let mut support = vec![(0.0, 0usize); chosen.len()];
    for (s, &k) in kept.iter().zip(&nearest) {
        support[k].0 += s.confidence;
        support[k].1 += 1;
    }
    let goals: Vec<[f64; 3]> = chosen.iter().map(|&i| xyz[i]).collect();
    let key: Vec<f64> = chosen.iter().map(|&i| kept[i].pixel[0]).collect();
    let order = path::order_path(&goals, &key);
    let mut ordered: Vec<[f64; 3]> = order.iter().map(|&k| goals[k]).collect();
    let mut confidence: Vec<f64> = order
        .iter()
        .map(|&k| support[k].0 / support[k].1.max(1) as f64)
        .collect();
    let removed = path::reject_depth_jumps(&mut ordered, params.max_depth_jump_m);
    rejected.depth_jump = removed.len();
    for &i in removed.iter().rev() {
        confidence.remove(i);
    }
    path::smooth(&mut ordered, params.smoothing_passes);
    let points = ordered
        .iter()
        .zip(&confidence)
        .map(|(p, &c)| GoalPoint {
            xyz_c: *p,
            pixel: camera.pixel(*p),
            confidence: c,
        })
        .collect();
    Ok(BoundaryPath {
        points,
        boundary_pixels: kept.iter().map(|s| s.pixel).collect(),
        edge_points: edges.len(),
        rejected,
    })
}
