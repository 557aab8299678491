//! Keypoint errors in pixels: what the loop needs of a keypoint is where it is. OKS-based AP
//! mixes a keypoint's error with the object's size and a per-keypoint sigma; a servo loop
//! wants the distance, its median and its tail, and how often an instrument is not found.
//!
//! Each ground-truth instance (not crowd) is matched to at most one detection of the same
//! category, as COCO matches: detections in falling score, each to the unmatched instance it
//! overlaps most, box IoU at least `min_iou`. An instance no detection matched is *missed*
//! (not found, or found as another category). For a matched instance, every keypoint the
//! truth marks visible (`v = 2`) gives the pixel distance to the detection's keypoint. Pairs
//! of keypoints that look alike (a forceps' two jaw tips) are matched either way: the
//! assignment with the smaller summed distance.
//!
//! ```
//! use perception::coco::{keypoint_pixel_errors, CocoDataset, Detection, Keypoint};
//! let gt = CocoDataset::from_json_str(r#"{
//!   "images": [{"id": 1, "width": 64, "height": 64}],
//!   "categories": [{"id": 1, "name": "PCH", "keypoints": ["tip", "bend"]}],
//!   "annotations": [{"id": 1, "image_id": 1, "category_id": 1, "bbox": [10, 10, 20, 20],
//!                    "area": 400, "iscrowd": 0, "keypoints": [12, 14, 2, 20, 20, 2]}]}"#, "gt")?;
//! let found = Detection { image_id: 1, category_id: 1, score: 0.9, bbox: Some([11.0, 10.0, 20.0, 20.0]),
//!     segmentation: None,
//!     keypoints: Some(vec![Keypoint { x: 15.0, y: 18.0, v: 0.8 }, Keypoint { x: 20.0, y: 21.0, v: 0.7 }]) };
//! let errors = keypoint_pixel_errors(&gt, &[found], 0.5, &[])?;
//! assert_eq!((errors[0].instances, errors[0].missed), (1, 0));
//! assert_eq!(errors[0].keypoints[0].errors_px, vec![5.0]);
//! assert_eq!(errors[0].keypoints[1].errors_px, vec![1.0]);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::collections::HashMap;

use super::rle::bbox_iou;
use super::{CocoDataset, Detection};
use crate::error::{PerceptionError, Result};

/// One keypoint's distances over the matched instances that show it.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct KeypointPixelErrors {
    pub name: String,
    /// Sorted, pixels.
    pub errors_px: Vec<f64>,
}

impl KeypointPixelErrors {
    /// The `p`-quantile (0 to 1, nearest rank) of the errors; NaN without any.
    pub fn quantile(&self, p: f64) -> f64 {
        if self.errors_px.is_empty() {
            return f64::NAN;
        }
        let rank = ((self.errors_px.len() - 1) as f64 * p.clamp(0.0, 1.0)).round() as usize;
        self.errors_px[rank]
    }
}

/// One category's instances, how many were missed, and the errors per keypoint.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct CategoryPixelErrors {
    pub category: String,
    /// Ground-truth instances with at least one visible keypoint.
    pub instances: usize,
    /// Of those, matched by no detection of their category.
    pub missed: usize,
    pub keypoints: Vec<KeypointPixelErrors>,
}

/// See the module docs. `either_way` names, per category, pairs of keypoint indices matched
/// either way. One entry per category of `gt` that has keypoints, in the dataset's order.
pub fn keypoint_pixel_errors(
    gt: &CocoDataset,
    detections: &[Detection],
    min_iou: f64,
    either_way: &[(&str, [usize; 2])],
) -> Result<Vec<CategoryPixelErrors>> {
    if !(min_iou > 0.0 && min_iou <= 1.0) {
        return Err(PerceptionError::InvalidField {
            item: "keypoint pixel errors".into(),
            field: "min_iou".into(),
            problem: format!("{min_iou} must be in (0, 1]"),
        });
    }
    let mut out = Vec::new();
    for category in gt.categories.iter().filter(|c| !c.keypoints.is_empty()) {
        let n = category.keypoints.len();
        let pairs: Vec<[usize; 2]> = either_way
            .iter()
            .filter(|(name, [a, b])| *name == category.name && *a < n && *b < n && a != b)
            .map(|(_, pair)| *pair)
            .collect();
        let mut result = CategoryPixelErrors {
            category: category.name.clone(),
            instances: 0,
            missed: 0,
            keypoints: category
                .keypoints
                .iter()
                .map(|name| KeypointPixelErrors {
                    name: name.clone(),
                    errors_px: Vec::new(),
                })
                .collect(),
        };
        // Per image: the instances that show a keypoint, and the category's detections.
        let mut instances: HashMap<i64, Vec<&super::Annotation>> = HashMap::new();
        for a in gt
            .annotations
            .iter()
            .filter(|a| a.category_id == category.id && !a.iscrowd)
        {
            let shown = a.keypoints.as_ref().is_some_and(|k| k.iter().any(|k| k.v >= 2.0));
            if shown && a.bbox.is_some() {
                instances.entry(a.image_id).or_default().push(a);
            }
        }
        let mut found: HashMap<i64, Vec<&Detection>> = HashMap::new();
        for d in detections
            .iter()
            .filter(|d| d.category_id == category.id && d.bbox.is_some())
        {
            found.entry(d.image_id).or_default().push(d);
        }
        let mut images: Vec<i64> = instances.keys().copied().collect();
        images.sort_unstable();
        for image in images {
            let truth = &instances[&image];
            result.instances += truth.len();
            let mut dets = found.remove(&image).unwrap_or_default();
            dets.sort_by(|a, b| b.score.total_cmp(&a.score));
            let mut taken = vec![false; truth.len()];
            for d in dets {
                let dt_box = d.bbox.expect("filtered on bbox");
                let best = truth
                    .iter()
                    .enumerate()
                    .filter(|(i, _)| !taken[*i])
                    .map(|(i, a)| (i, bbox_iou(&dt_box, &a.bbox.expect("filtered on bbox"), false)))
                    .filter(|(_, iou)| *iou >= min_iou)
                    .max_by(|a, b| a.1.total_cmp(&b.1));
                let Some((i, _)) = best else { continue };
                taken[i] = true;
                let (Some(t), Some(k)) = (&truth[i].keypoints, &d.keypoints) else {
                    continue;
                };
                if t.len() != n || k.len() != n {
                    return Err(PerceptionError::InvalidField {
                        item: format!("{} on image {image}", category.name),
                        field: "keypoints".into(),
                        problem: format!(
                            "{} in the truth and {} detected, the category has {n}",
                            t.len(),
                            k.len()
                        ),
                    });
                }
                let dist = |g: usize, p: usize| ((t[g].x - k[p].x).powi(2) + (t[g].y - k[p].y).powi(2)).sqrt();
                let mut assigned: Vec<usize> = (0..n).collect();
                for &[a, b] in &pairs {
                    let shown = |g: usize| t[g].v >= 2.0;
                    let cost = |pa: usize, pb: usize| {
                        f64::from(u8::from(shown(a))) * dist(a, pa) + f64::from(u8::from(shown(b))) * dist(b, pb)
                    };
                    if cost(b, a) < cost(a, b) {
                        assigned.swap(a, b);
                    }
                }
                for (g, &p) in assigned.iter().enumerate() {
                    if t[g].v >= 2.0 {
                        result.keypoints[g].errors_px.push(dist(g, p));
                    }
                }
            }
            result.missed += taken.iter().filter(|t| !**t).count();
        }
        for k in &mut result.keypoints {
            k.errors_px.sort_by(f64::total_cmp);
        }
        out.push(result);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::coco::Keypoint;

    fn forceps_gt() -> CocoDataset {
        CocoDataset::from_json_str(
            r#"{
          "images": [{"id": 1, "width": 100, "height": 100}, {"id": 2, "width": 100, "height": 100}],
          "categories": [{"id": 1, "name": "LND", "keypoints": ["TipLeft", "TipRight", "Head"]},
                         {"id": 2, "name": "PCH", "keypoints": ["TipLeft", "TipRight", "Head"]}],
          "annotations": [
            {"id": 1, "image_id": 1, "category_id": 1, "bbox": [10, 10, 30, 30], "area": 900, "iscrowd": 0,
             "keypoints": [12, 12, 2, 30, 12, 2, 20, 35, 1]},
            {"id": 2, "image_id": 2, "category_id": 1, "bbox": [50, 50, 30, 30], "area": 900, "iscrowd": 0,
             "keypoints": [55, 55, 2, 70, 55, 2, 60, 75, 2]}]}"#,
            "gt",
        )
        .unwrap()
    }

    fn det(image_id: i64, category_id: i64, score: f64, bbox: [f64; 4], points: &[[f64; 2]]) -> Detection {
        Detection {
            image_id,
            category_id,
            score,
            bbox: Some(bbox),
            segmentation: None,
            keypoints: Some(
                points
                    .iter()
                    .map(|p| Keypoint {
                        x: p[0],
                        y: p[1],
                        v: 0.5,
                    })
                    .collect(),
            ),
        }
    }

    #[test]
    fn jaw_tips_match_either_way_and_hidden_points_are_not_scored() {
        let gt = forceps_gt();
        // Image 1: the jaws swapped, 1 px off each; the hidden head far off. Image 2: found as
        // the hook (another category) only, so missed.
        let dets = [
            det(
                1,
                1,
                0.9,
                [10.0, 11.0, 30.0, 30.0],
                &[[31.0, 12.0], [12.0, 13.0], [90.0, 90.0]],
            ),
            det(
                2,
                2,
                0.8,
                [50.0, 50.0, 30.0, 30.0],
                &[[55.0, 55.0], [70.0, 55.0], [60.0, 75.0]],
            ),
        ];
        let e = keypoint_pixel_errors(&gt, &dets, 0.5, &[("LND", [0, 1])]).unwrap();
        let lnd = &e[0];
        assert_eq!((lnd.instances, lnd.missed), (2, 1));
        assert_eq!(lnd.keypoints[0].errors_px, vec![1.0]);
        assert_eq!(lnd.keypoints[1].errors_px, vec![1.0]);
        assert!(lnd.keypoints[2].errors_px.is_empty(), "the head is hidden on image 1");
        // Without the pair the swap costs 18 px each.
        let e = keypoint_pixel_errors(&gt, &dets, 0.5, &[]).unwrap();
        assert!(e[0].keypoints[0].errors_px[0] > 18.0);
        // The hook category has no instances in the truth.
        assert_eq!((e[1].instances, e[1].missed), (0, 0));
    }

    #[test]
    fn a_detection_overlapping_too_little_leaves_the_instance_missed_and_bad_iou_is_refused() {
        let gt = forceps_gt();
        let dets = [det(
            1,
            1,
            0.9,
            [30.0, 30.0, 30.0, 30.0],
            &[[12.0, 12.0], [30.0, 12.0], [20.0, 35.0]],
        )];
        let e = keypoint_pixel_errors(&gt, &dets, 0.5, &[]).unwrap();
        assert_eq!((e[0].instances, e[0].missed), (2, 2));
        assert!(e[0].keypoints[0].errors_px.is_empty());
        assert!(e[0].keypoints[0].quantile(0.5).is_nan());
        let err = keypoint_pixel_errors(&gt, &dets, 0.0, &[]).unwrap_err().to_string();
        assert!(err.contains("min_iou"), "{err}");
    }

    #[test]
    fn quantiles_are_nearest_rank() {
        let k = KeypointPixelErrors {
            name: "tip".into(),
            errors_px: (1..=100).map(f64::from).collect(),
        };
        assert_eq!(k.quantile(0.5), 51.0);
        assert_eq!(k.quantile(0.95), 95.0);
        assert_eq!(k.quantile(1.0), 100.0);
    }
}
