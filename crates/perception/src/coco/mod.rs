//! COCO datasets, result files and evaluation, numerically identical to pycocotools.
//!
//! - [`rle`]: run-length masks (pycocotools' layout and compressed strings), area, box, IoU;
//! - [`polygon`]: polygon to mask rasterisation, pixel for pixel as pycocotools' `frPoly`;
//! - [`dataset`]: ground truth (images, categories with keypoints and skeleton, annotations);
//! - [`results`]: result files (detections with score, box, mask, keypoints);
//! - [`eval`]: `evaluate` and `accumulate` of pycocotools' `COCOeval`;
//! - [`summary`]: its `summarize` statistics and per-category AP;
//! - [`pixel_errors`]: keypoint errors in pixels of matched instances, and the instances missed.
//!
//! A CLI runs, for `--gt GT.json --dt DT.json --iou-type T [--kpt-sigmas ...]`:
//! [`CocoDataset::read`], [`read_detections`], [`EvalParams::new`] (and
//! [`EvalParams::with_keypoint_sigmas`]), [`evaluate_summary`]; then prints the [`Summary`]
//! (its `Display` is pycocotools' printout) or serialises it with `serde_json`.

pub mod dataset;
pub mod eval;
pub(crate) mod json;
pub mod pixel_errors;
pub mod polygon;
pub mod results;
pub mod rle;
pub mod summary;

pub use dataset::{Annotation, Category, CocoDataset, Image};
pub use eval::{evaluate, Accumulation, AreaRange, EvalParams, Evaluation, IouType, DEFAULT_KEYPOINT_SIGMA};
pub use pixel_errors::{keypoint_pixel_errors, CategoryPixelErrors, KeypointPixelErrors};
pub use results::{
    detections_to_json, parse_detections, read_detections, validate_detections, write_detections, Detection,
};
pub use rle::Rle;
pub use summary::{CategoryAp, Summary, SummaryStat};

/// Evaluates, accumulates and summarises in one call (what `dissect vision eval` runs).
pub fn evaluate_summary(gt: &CocoDataset, detections: &[Detection], params: &EvalParams) -> crate::Result<Summary> {
    Ok(evaluate(gt, detections, params)?.accumulate().summarize(gt))
}

/// One keypoint `(x, y, v)`: in ground truth `v` is COCO's visibility (0 unlabelled, 1 labelled
/// but hidden, 2 visible); in results it is the model's confidence and evaluation ignores it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Keypoint {
    pub x: f64,
    pub y: f64,
    pub v: f64,
}

/// An object's mask as COCO stores it.
#[derive(Clone, Debug, PartialEq)]
pub enum Segmentation {
    /// One or more closed polygons `[x0, y0, x1, y1, ...]`, united.
    Polygons(Vec<Vec<f64>>),
    /// A run-length encoded mask; `compressed` says whether `counts` is written as
    /// pycocotools' string (true) or as a plain list (false, usual for crowd regions).
    Rle { rle: Rle, compressed: bool },
}
