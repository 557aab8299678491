//! COCO evaluation (`evaluate` and `accumulate` of pycocotools' `COCOeval`), reproducing its
//! numbers, quirks included, so that results here compare with published COCO metrics.
//!
//! What pycocotools does, and so this module does:
//! - ground truth `ignore` is exactly `iscrowd` (plus, for keypoints, `num_keypoints == 0`); the
//!   file's own `ignore` field has no effect;
//! - detections are ranked by score with a stable sort, so ties keep file order within an image
//!   and image-id order across images; at most `max(max_detections)` per image and category;
//! - a crowd region may absorb any number of detections (IoU = intersection / detection area),
//!   which are then ignored rather than counted;
//! - a detection's area comes from the rule `loadRes` picks from the *first* detection of the
//!   file: its box if it has one, else its mask, else its keypoints' extent;
//! - a match stores the ground truth id and later tests it for being non-zero, so a ground truth
//!   with id 0 turns its matches into false positives.

use std::cmp::Ordering;
use std::collections::BTreeMap;
use std::str::FromStr;

use rayon::prelude::*;

use super::dataset::{segmentation_mask, CocoDataset};
use super::polygon::bbox_to_rle;
use super::results::{validate_detections, Detection};
use super::rle::{bbox_iou, mask_iou, BoxedRle};
use super::{Keypoint, Segmentation};
use crate::error::{PerceptionError, Result};

/// numpy's `np.spacing(1)`, the epsilon pycocotools adds to denominators.
const EPS: f64 = f64::EPSILON;

/// Default OKS sigma for every instrument keypoint. COCO's sigmas measure how far annotators
/// scatter around a keypoint, relative to object scale; the instrument keypoints (jaw tips,
/// screws, joint edge) are small, sharp features like COCO's eyes and nose (0.025, 0.026), so
/// they get COCO's tightest value. Override per keypoint with [`EvalParams::keypoint_sigmas`].
pub const DEFAULT_KEYPOINT_SIGMA: f64 = 0.025;

/// What is compared between detection and ground truth.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum IouType {
    /// Box IoU.
    Bbox,
    /// Mask IoU.
    Segm,
    /// Object keypoint similarity (OKS), only for categories that define keypoints.
    Keypoints,
}

impl IouType {
    /// The name pycocotools and the CLI use.
    pub fn name(self) -> &'static str {
        match self {
            IouType::Bbox => "bbox",
            IouType::Segm => "segm",
            IouType::Keypoints => "keypoints",
        }
    }
}

impl FromStr for IouType {
    type Err = PerceptionError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "bbox" => Ok(IouType::Bbox),
            "segm" => Ok(IouType::Segm),
            "keypoints" => Ok(IouType::Keypoints),
            other => Err(PerceptionError::Evaluation(format!(
                "unknown IoU type {other:?}; expected bbox, segm or keypoints"
            ))),
        }
    }
}

/// An object size class; bounds are inclusive areas in square pixels.
#[derive(Clone, Debug, PartialEq)]
pub struct AreaRange {
    pub label: String,
    pub min: f64,
    pub max: f64,
}

impl AreaRange {
    fn new(label: &str, min: f64, max: f64) -> Self {
        Self {
            label: label.into(),
            min,
            max,
        }
    }

    fn excludes(&self, area: f64) -> bool {
        area < self.min || area > self.max
    }
}

/// pycocotools' `Params`.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalParams {
    pub iou_type: IouType,
    /// 0.50:0.05:0.95.
    pub iou_thresholds: Vec<f64>,
    /// 0:0.01:1 (101 points).
    pub recall_thresholds: Vec<f64>,
    /// 1, 10, 100 (keypoints: 20).
    pub max_detections: Vec<usize>,
    /// all, small, medium, large (keypoints: all, medium, large).
    pub area_ranges: Vec<AreaRange>,
    /// Per-keypoint OKS sigmas; `None` means [`DEFAULT_KEYPOINT_SIGMA`] for every keypoint.
    /// Given, its length must equal every keypoint category's keypoint count.
    pub keypoint_sigmas: Option<Vec<f64>>,
}

/// `np.linspace(start, stop, num)`, bit for bit: thresholds are compared with `==` later.
fn linspace(start: f64, stop: f64, num: usize) -> Vec<f64> {
    let step = (stop - start) / (num - 1) as f64;
    let mut v: Vec<f64> = (0..num).map(|i| i as f64 * step + start).collect();
    v[num - 1] = stop;
    v
}

impl EvalParams {
    /// pycocotools' defaults for the IoU type.
    pub fn new(iou_type: IouType) -> Self {
        let all = AreaRange::new("all", 0.0, 1e10);
        let small = AreaRange::new("small", 0.0, 32.0 * 32.0);
        let medium = AreaRange::new("medium", 32.0 * 32.0, 96.0 * 96.0);
        let large = AreaRange::new("large", 96.0 * 96.0, 1e10);
        let (max_detections, area_ranges) = match iou_type {
            IouType::Keypoints => (vec![20], vec![all, medium, large]),
            _ => (vec![1, 10, 100], vec![all, small, medium, large]),
        };
        Self {
            iou_type,
            iou_thresholds: linspace(0.5, 0.95, 10),
            recall_thresholds: linspace(0.0, 1.0, 101),
            max_detections,
            area_ranges,
            keypoint_sigmas: None,
        }
    }

    /// Sets per-keypoint OKS sigmas.
    pub fn with_keypoint_sigmas(mut self, sigmas: Vec<f64>) -> Self {
        self.keypoint_sigmas = Some(sigmas);
        self
    }

    fn check(&self) -> Result<()> {
        let bad = |m: &str| Err(PerceptionError::Evaluation(m.into()));
        if self.iou_thresholds.is_empty() || self.recall_thresholds.is_empty() {
            return bad("IoU and recall thresholds must not be empty");
        }
        if self.max_detections.is_empty() || self.area_ranges.is_empty() {
            return bad("max detections and area ranges must not be empty");
        }
        if let Some(s) = &self.keypoint_sigmas {
            if s.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
                return bad("keypoint sigmas must be finite and positive");
            }
        }
        Ok(())
    }
}

/// What a detection or ground truth is compared by.
#[derive(Clone, Debug)]
enum Shape {
    Box([f64; 4]),
    Mask(BoxedRle),
    Keypoints(Vec<Keypoint>, [f64; 4]),
}

#[derive(Clone, Debug)]
struct Object {
    id: i64,
    area: f64,
    crowd: bool,
    ignore: bool,
    score: f64,
    shape: Shape,
}

/// The matching of one image and category at one area range (pycocotools' `evalImgs` entry).
#[derive(Clone, Debug)]
pub struct ImageEval {
    /// Scores of the kept detections, highest first.
    pub dt_scores: Vec<f64>,
    /// `[t * D + d]`: detection `d` matched (a non-zero ground-truth id) at threshold `t`.
    pub dt_matched: Vec<bool>,
    /// `[t * D + d]`: detection `d` ignored at threshold `t`.
    pub dt_ignore: Vec<bool>,
    /// Per ground truth, ignore-last order: crowd or outside the area range.
    pub gt_ignore: Vec<bool>,
}

/// One image's matches, one entry per area range (`None`: nothing to match there).
pub type ImageEvals = Vec<Option<ImageEval>>;

/// Per-image matches for every category and area range (pycocotools after `evaluate()`).
#[derive(Clone, Debug)]
pub struct Evaluation {
    pub params: EvalParams,
    /// Evaluated categories, ascending.
    pub category_ids: Vec<i64>,
    /// Evaluated images, ascending.
    pub image_ids: Vec<i64>,
    /// Per category (index into `category_ids`): images that have ground truth or detections
    /// of it, ascending, with one entry per area range.
    pub per_category: Vec<Vec<(usize, ImageEvals)>>,
}

/// How `loadRes` derives detection areas, chosen by the first detection of the file.
#[derive(Clone, Copy, Debug, PartialEq)]
enum AreaRule {
    Bbox,
    Mask,
    Keypoints,
}

fn keypoint_extent(k: &[Keypoint]) -> [f64; 4] {
    let fold = |f: fn(&Keypoint) -> f64, min: bool| {
        k.iter()
            .map(f)
            .fold(if min { f64::INFINITY } else { f64::NEG_INFINITY }, |a, b| {
                if min {
                    a.min(b)
                } else {
                    a.max(b)
                }
            })
    };
    let (x0, x1) = (fold(|k| k.x, true), fold(|k| k.x, false));
    let (y0, y1) = (fold(|k| k.y, true), fold(|k| k.y, false));
    [x0, y0, x1 - x0, y1 - y0]
}

/// Matches detections to ground truth image by image (pycocotools' `COCOeval.evaluate`).
///
/// Both sides are validated first (see [`CocoDataset::validate`] and
/// [`validate_detections`]), so data built in memory gets the same checks as files.
pub fn evaluate(gt: &CocoDataset, detections: &[Detection], params: &EvalParams) -> Result<Evaluation> {
    params.check()?;
    gt.validate()?;
    validate_detections(detections, gt)?;
    let mut params = params.clone();
    params.max_detections.sort_unstable();
    let iou_type = params.iou_type;

    let mut category_ids: Vec<i64> = gt
        .categories
        .iter()
        .filter(|c| iou_type != IouType::Keypoints || !c.keypoints.is_empty())
        .map(|c| c.id)
        .collect();
    category_ids.sort_unstable();
    category_ids.dedup();
    let mut image_ids: Vec<i64> = gt.images.iter().map(|i| i.id).collect();
    image_ids.sort_unstable();
    image_ids.dedup();
    let cat_index: BTreeMap<i64, usize> = category_ids.iter().enumerate().map(|(k, &c)| (c, k)).collect();
    let img_index: BTreeMap<i64, usize> = image_ids.iter().enumerate().map(|(i, &id)| (id, i)).collect();
    let images = gt.image_index();
    let categories = gt.category_index();

    // OKS variances per keypoint category, (2 sigma)^2 as pycocotools.
    let variances: BTreeMap<i64, Vec<f64>> = gt
        .categories
        .iter()
        .filter(|c| iou_type == IouType::Keypoints && !c.keypoints.is_empty())
        .map(|c| {
            let n = c.keypoints.len();
            let sigmas = match &params.keypoint_sigmas {
                None => vec![DEFAULT_KEYPOINT_SIGMA; n],
                Some(s) if s.len() == n => s.clone(),
                Some(s) => {
                    return Err(PerceptionError::Evaluation(format!(
                        "{} keypoint sigmas given, but category {:?} has {n} keypoints",
                        s.len(),
                        c.name
                    )))
                }
            };
            Ok((c.id, sigmas.iter().map(|s| (s * 2.0).powi(2)).collect()))
        })
        .collect::<Result<_>>()?;
    if iou_type == IouType::Keypoints && variances.is_empty() {
        return Err(PerceptionError::Evaluation(
            "keypoint evaluation, but no category defines keypoints".into(),
        ));
    }

    let missing = |item: String, field: &str| PerceptionError::InvalidField {
        item,
        field: field.into(),
        problem: format!("missing (needed for {} evaluation)", iou_type.name()),
    };

    // Ground truth of the evaluated categories, in file order.
    let gt_objects: Vec<((usize, usize), Object)> = gt
        .annotations
        .par_iter()
        .filter_map(|a| {
            let k = *cat_index.get(&a.category_id)?;
            let i = *img_index.get(&a.image_id)?;
            Some((k, i, a))
        })
        .map(|(k, i, a)| {
            let item = || format!("annotation {}", a.id);
            let image = images.get(&a.image_id).ok_or_else(|| missing(item(), "image_id"))?;
            let shape = match iou_type {
                IouType::Bbox => Shape::Box(a.bbox.ok_or_else(|| missing(item(), "bbox"))?),
                IouType::Segm => {
                    let s = a.segmentation.as_ref().ok_or_else(|| missing(item(), "segmentation"))?;
                    let m = segmentation_mask(s, image.height, image.width)
                        .map_err(|e| in_field(item(), "segmentation", e))?;
                    Shape::Mask(m.into())
                }
                IouType::Keypoints => {
                    let n = categories.get(&a.category_id).map_or(0, |c| c.keypoints.len());
                    // Unlabelled: pycocotools would fail; all-zero keypoints mean the same.
                    let unlabelled = Keypoint { x: 0.0, y: 0.0, v: 0.0 };
                    let kpts = a.keypoints.clone().unwrap_or_else(|| vec![unlabelled; n]);
                    Shape::Keypoints(kpts, a.bbox.ok_or_else(|| missing(item(), "bbox"))?)
                }
            };
            let ignore = a.iscrowd || (iou_type == IouType::Keypoints && a.labelled_keypoints() == 0);
            Ok((
                (k, i),
                Object {
                    id: a.id,
                    area: a.area,
                    crowd: a.iscrowd,
                    ignore,
                    score: 0.0,
                    shape,
                },
            ))
        })
        .collect::<Vec<Result<_>>>()
        .into_iter()
        .collect::<Result<_>>()?; // the first error in file order, whatever the scheduling

    // loadRes picks one area rule for the whole file, from its first detection.
    let rule_missing = |item: String, field: &str| PerceptionError::InvalidField {
        item,
        field: field.into(),
        problem: "missing, but the file's first detection has one, so COCO takes every \
                  detection's area from it"
            .into(),
    };
    let rule = match detections.first() {
        Some(d) if d.bbox.is_some() => AreaRule::Bbox,
        Some(d) if d.segmentation.is_some() => AreaRule::Mask,
        _ => AreaRule::Keypoints,
    };
    let dt_objects: Vec<((usize, usize), Object)> = detections
        .par_iter()
        .enumerate()
        .filter_map(|(n, d)| {
            let k = *cat_index.get(&d.category_id)?;
            let i = *img_index.get(&d.image_id)?;
            Some((n, k, i, d))
        })
        .map(|(n, k, i, d)| {
            let item = || format!("detections[{n}]");
            let image = images.get(&d.image_id).ok_or_else(|| missing(item(), "image_id"))?;
            let mask = |s: &Segmentation| -> Result<BoxedRle> {
                segmentation_mask(s, image.height, image.width)
                    .map(BoxedRle::from)
                    .map_err(|e| in_field(item(), "segmentation", e))
            };
            let (area, bbox, seg): (f64, Option<[f64; 4]>, Option<BoxedRle>) = match rule {
                AreaRule::Bbox => {
                    let b = d.bbox.ok_or_else(|| rule_missing(item(), "bbox"))?;
                    let seg = match (iou_type, &d.segmentation) {
                        (IouType::Segm, Some(s)) => Some(mask(s)?),
                        (IouType::Segm, None) => {
                            let m =
                                bbox_to_rle(&b, image.height, image.width).map_err(|e| in_field(item(), "bbox", e))?;
                            Some(m.into())
                        }
                        _ => None,
                    };
                    (b[2] * b[3], Some(b), seg)
                }
                AreaRule::Mask => {
                    let m = mask(
                        d.segmentation
                            .as_ref()
                            .ok_or_else(|| rule_missing(item(), "segmentation"))?,
                    )?;
                    (m.area as f64, Some(d.bbox.unwrap_or(m.bbox)), Some(m))
                }
                AreaRule::Keypoints => {
                    let kp = d.keypoints.as_ref().ok_or_else(|| missing(item(), "keypoints"))?;
                    let e = keypoint_extent(kp);
                    (e[2] * e[3], Some(e), None)
                }
            };
            let shape = match iou_type {
                IouType::Bbox => Shape::Box(bbox.ok_or_else(|| missing(item(), "bbox"))?),
                IouType::Segm => Shape::Mask(seg.ok_or_else(|| missing(item(), "segmentation"))?),
                IouType::Keypoints => Shape::Keypoints(
                    d.keypoints.clone().ok_or_else(|| missing(item(), "keypoints"))?,
                    bbox.unwrap_or([0.0; 4]),
                ),
            };
            Ok((
                (k, i),
                Object {
                    id: n as i64 + 1,
                    area,
                    crowd: false,
                    ignore: false,
                    score: d.score,
                    shape,
                },
            ))
        })
        .collect::<Vec<Result<_>>>()
        .into_iter()
        .collect::<Result<_>>()?;

    // Group by (category, image), keeping file order inside each cell.
    let mut cells: BTreeMap<(usize, usize), (Vec<Object>, Vec<Object>)> = BTreeMap::new();
    for (key, o) in gt_objects {
        cells.entry(key).or_default().0.push(o);
    }
    for (key, o) in dt_objects {
        cells.entry(key).or_default().1.push(o);
    }

    let max_det = *params.max_detections.last().unwrap_or(&0);
    let evaluated: Vec<((usize, usize), ImageEvals)> = cells
        .into_par_iter()
        .map(|((k, i), (gts, mut dts))| {
            dts.sort_by(|a, b| b.score.partial_cmp(&a.score).unwrap_or(Ordering::Equal));
            dts.truncate(max_det);
            let ious = similarities(&gts, &dts, variances.get(&category_ids[k]).map(Vec::as_slice));
            let per_area = params
                .area_ranges
                .iter()
                .map(|range| Some(evaluate_image(&gts, &dts, &ious, range, &params.iou_thresholds)))
                .collect();
            ((k, i), per_area)
        })
        .collect();

    let mut per_category: Vec<Vec<(usize, ImageEvals)>> = vec![Vec::new(); category_ids.len()];
    for ((k, i), e) in evaluated {
        per_category[k].push((i, e));
    }
    Ok(Evaluation {
        params,
        category_ids,
        image_ids,
        per_category,
    })
}

/// Puts an item and field on a mask error.
fn in_field(item: String, field: &str, e: PerceptionError) -> PerceptionError {
    match e {
        PerceptionError::InvalidRle(problem) => PerceptionError::InvalidField {
            item,
            field: field.into(),
            problem,
        },
        other => other,
    }
}

/// `ious[d * G + g]`, ground truth in file order; empty when either side is.
fn similarities(gts: &[Object], dts: &[Object], variances: Option<&[f64]>) -> Vec<f64> {
    if gts.is_empty() || dts.is_empty() {
        return Vec::new();
    }
    let mut ious = Vec::with_capacity(gts.len() * dts.len());
    for d in dts {
        for g in gts {
            ious.push(match (&d.shape, &g.shape) {
                (Shape::Box(db), Shape::Box(gb)) => bbox_iou(db, gb, g.crowd),
                (Shape::Mask(dm), Shape::Mask(gm)) => mask_iou(dm, gm, g.crowd),
                (Shape::Keypoints(dk, _), Shape::Keypoints(gk, gb)) => {
                    oks(dk, gk, gb, g.area, variances.unwrap_or(&[]))
                }
                _ => 0.0,
            });
        }
    }
    ious
}

/// Object keypoint similarity as pycocotools' `computeOks`. Without labelled ground-truth
/// keypoints, distance is measured to a box twice the ground-truth box's size.
fn oks(dt: &[Keypoint], gt: &[Keypoint], gt_bbox: &[f64; 4], gt_area: f64, variances: &[f64]) -> f64 {
    let labelled = gt.iter().filter(|k| k.v > 0.0).count();
    let [bx, by, bw, bh] = *gt_bbox;
    let (x0, x1, y0, y1) = (bx - bw, bx + bw * 2.0, by - bh, by + bh * 2.0);
    let mut sum = 0.0;
    let mut n = 0usize;
    for ((d, g), var) in dt.iter().zip(gt).zip(variances) {
        let (dx, dy) = if labelled > 0 {
            if g.v <= 0.0 {
                continue;
            }
            (d.x - g.x, d.y - g.y)
        } else {
            (
                (x0 - d.x).max(0.0) + (d.x - x1).max(0.0),
                (y0 - d.y).max(0.0) + (d.y - y1).max(0.0),
            )
        };
        let e = (dx * dx + dy * dy) / var / (gt_area + EPS) / 2.0;
        sum += (-e).exp();
        n += 1;
    }
    if n == 0 {
        return f64::NAN;
    }
    sum / n as f64
}

/// Greedy matching of one image and category at one area range (pycocotools' `evaluateImg`).
fn evaluate_image(gts: &[Object], dts: &[Object], ious: &[f64], range: &AreaRange, thresholds: &[f64]) -> ImageEval {
    let g_n = gts.len();
    let d_n = dts.len();
    // Ground truth in ignore-last order (stable).
    let flags: Vec<bool> = gts.iter().map(|g| g.ignore || range.excludes(g.area)).collect();
    let mut order: Vec<usize> = (0..g_n).collect();
    order.sort_by_key(|&g| flags[g]);
    let gt_ignore: Vec<bool> = order.iter().map(|&g| flags[g]).collect();

    let t_n = thresholds.len();
    let mut dt_gt_id = vec![0i64; t_n * d_n];
    let mut dt_ignore = vec![false; t_n * d_n];
    if !ious.is_empty() {
        let mut gt_taken = vec![false; g_n];
        for (t, &threshold) in thresholds.iter().enumerate() {
            gt_taken.iter_mut().for_each(|x| *x = false);
            for d in 0..d_n {
                let mut best = threshold.min(1.0 - 1e-10);
                let mut m: Option<usize> = None;
                for (p, &g) in order.iter().enumerate() {
                    if gt_taken[p] && !gts[g].crowd {
                        continue;
                    }
                    // Once matched to a regular ground truth, ignored ones (sorted last) cannot win.
                    if let Some(mp) = m {
                        if !gt_ignore[mp] && gt_ignore[p] {
                            break;
                        }
                    }
                    let iou = ious[d * g_n + g];
                    if iou < best {
                        continue;
                    }
                    best = iou;
                    m = Some(p);
                }
                if let Some(p) = m {
                    dt_ignore[t * d_n + d] = gt_ignore[p];
                    dt_gt_id[t * d_n + d] = gts[order[p]].id;
                    gt_taken[p] = true;
                }
            }
        }
    }
    // Unmatched detections outside the area range are not counted against the range.
    for t in 0..t_n {
        for (d, dt) in dts.iter().enumerate() {
            if dt_gt_id[t * d_n + d] == 0 && range.excludes(dt.area) {
                dt_ignore[t * d_n + d] = true;
            }
        }
    }
    ImageEval {
        dt_scores: dts.iter().map(|d| d.score).collect(),
        dt_matched: dt_gt_id.iter().map(|&id| id != 0).collect(),
        dt_ignore,
        gt_ignore,
    }
}

/// Precision and recall over the whole dataset (pycocotools' `eval` after `accumulate()`);
/// -1 marks a cell without ground truth.
#[derive(Clone, Debug)]
pub struct Accumulation {
    pub params: EvalParams,
    pub category_ids: Vec<i64>,
    /// `[t][r][k][a][m]`, flattened row-major.
    pub precision: Vec<f64>,
    /// `[t][k][a][m]`, flattened row-major.
    pub recall: Vec<f64>,
}

impl Accumulation {
    /// Interpolated precision at IoU threshold `t`, recall point `r`, category `k`, area `a`,
    /// max detections `m` (all indices).
    pub fn precision_at(&self, t: usize, r: usize, k: usize, a: usize, m: usize) -> f64 {
        let p = &self.params;
        let (r_n, k_n, a_n, m_n) = (
            p.recall_thresholds.len(),
            self.category_ids.len(),
            p.area_ranges.len(),
            p.max_detections.len(),
        );
        self.precision[(((t * r_n + r) * k_n + k) * a_n + a) * m_n + m]
    }

    /// Recall at IoU threshold `t`, category `k`, area `a`, max detections `m` (all indices).
    pub fn recall_at(&self, t: usize, k: usize, a: usize, m: usize) -> f64 {
        let p = &self.params;
        let (k_n, a_n, m_n) = (self.category_ids.len(), p.area_ranges.len(), p.max_detections.len());
        self.recall[((t * k_n + k) * a_n + a) * m_n + m]
    }
}

impl Evaluation {
    /// Builds precision/recall curves per category, area range and detection limit
    /// (pycocotools' `COCOeval.accumulate`).
    pub fn accumulate(&self) -> Accumulation {
        let p = &self.params;
        let (t_n, r_n, k_n, a_n, m_n) = (
            p.iou_thresholds.len(),
            p.recall_thresholds.len(),
            self.category_ids.len(),
            p.area_ranges.len(),
            p.max_detections.len(),
        );
        // Per category: (precision [t][r][a][m], recall [t][a][m]).
        let blocks: Vec<(Vec<f64>, Vec<f64>)> = self
            .per_category
            .par_iter()
            .map(|images| {
                let mut precision = vec![-1.0; t_n * r_n * a_n * m_n];
                let mut recall = vec![-1.0; t_n * a_n * m_n];
                for a in 0..a_n {
                    let evals: Vec<&ImageEval> = images.iter().filter_map(|(_, e)| e[a].as_ref()).collect();
                    if evals.is_empty() {
                        continue;
                    }
                    let npig = evals
                        .iter()
                        .map(|e| e.gt_ignore.iter().filter(|&&i| !i).count())
                        .sum::<usize>();
                    for (m, &max_det) in p.max_detections.iter().enumerate() {
                        if npig == 0 {
                            continue;
                        }
                        // (score, image eval, detection index) in image order, then ranked.
                        let mut ranked: Vec<(f64, &ImageEval, usize)> = evals
                            .iter()
                            .flat_map(|e| {
                                e.dt_scores
                                    .iter()
                                    .take(max_det)
                                    .enumerate()
                                    .map(move |(d, &s)| (s, *e, d))
                            })
                            .collect();
                        ranked.sort_by(|a, b| b.0.partial_cmp(&a.0).unwrap_or(Ordering::Equal));
                        let nd = ranked.len();
                        for t in 0..t_n {
                            let mut tp = 0.0f64;
                            let mut fp = 0.0f64;
                            let mut rc = Vec::with_capacity(nd);
                            let mut pr = Vec::with_capacity(nd);
                            for &(_, e, d) in &ranked {
                                let dn = e.dt_scores.len();
                                if !e.dt_ignore[t * dn + d] {
                                    if e.dt_matched[t * dn + d] {
                                        tp += 1.0;
                                    } else {
                                        fp += 1.0;
                                    }
                                }
                                rc.push(tp / npig as f64);
                                pr.push(tp / (fp + tp + EPS));
                            }
                            recall[(t * a_n + a) * m_n + m] = rc.last().copied().unwrap_or(0.0);
                            for i in (1..nd).rev() {
                                if pr[i] > pr[i - 1] {
                                    pr[i - 1] = pr[i];
                                }
                            }
                            for (r, &threshold) in p.recall_thresholds.iter().enumerate() {
                                let pi = rc.partition_point(|&x| x < threshold);
                                precision[((t * r_n + r) * a_n + a) * m_n + m] = if pi < nd { pr[pi] } else { 0.0 };
                            }
                        }
                    }
                }
                (precision, recall)
            })
            .collect();

        let mut precision = vec![-1.0; t_n * r_n * k_n * a_n * m_n];
        let mut recall = vec![-1.0; t_n * k_n * a_n * m_n];
        for (k, (bp, br)) in blocks.iter().enumerate() {
            for t in 0..t_n {
                for a in 0..a_n {
                    for m in 0..m_n {
                        recall[((t * k_n + k) * a_n + a) * m_n + m] = br[(t * a_n + a) * m_n + m];
                        for r in 0..r_n {
                            precision[(((t * r_n + r) * k_n + k) * a_n + a) * m_n + m] =
                                bp[((t * r_n + r) * a_n + a) * m_n + m];
                        }
                    }
                }
            }
        }
        Accumulation {
            params: self.params.clone(),
            category_ids: self.category_ids.clone(),
            precision,
            recall,
        }
    }
}
