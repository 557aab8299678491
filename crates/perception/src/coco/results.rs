//! COCO result files: the detections a model makes, scored against a dataset.

use std::path::Path;

use serde_json::{json, Value};

use super::dataset::{check_geometry, invalid, CocoDataset};
use super::json::{keypoints_to_json, parse_json, read_text, segmentation_to_json, Item};
use super::{Keypoint, Segmentation};
use crate::error::{PerceptionError, Result};

/// One detection as a result file holds it. Errors name it `detections[i]`, its 0-based
/// position in the file.
#[derive(Clone, Debug, PartialEq)]
pub struct Detection {
    pub image_id: i64,
    pub category_id: i64,
    pub score: f64,
    /// `[x, y, w, h]`; when the first detection of a file has one, COCO takes every detection's
    /// area from it, also for `segm` and `keypoints` evaluation.
    pub bbox: Option<[f64; 4]>,
    pub segmentation: Option<Segmentation>,
    /// For instruments: one `(x, y, score)` per keypoint of the category.
    pub keypoints: Option<Vec<Keypoint>>,
}

/// Reads and validates a result file against the dataset it was made for.
pub fn read_detections(path: impl AsRef<Path>, gt: &CocoDataset) -> Result<Vec<Detection>> {
    let path = path.as_ref();
    parse_detections(&read_text(path)?, &path.display().to_string(), gt)
}

/// Parses and validates result JSON (a list of detections); `origin` names it in errors.
pub fn parse_detections(text: &str, origin: &str, gt: &CocoDataset) -> Result<Vec<Detection>> {
    let root = parse_json(text, origin)?;
    let Value::Array(items) = &root else {
        return Err(invalid(
            format!("{origin}: results"),
            "",
            "expected a list of detections",
        ));
    };
    let detections = items
        .iter()
        .enumerate()
        .map(|(i, v)| {
            let item = Item::new(v, format!("detections[{i}]"))?;
            Ok(Detection {
                image_id: item.id("image_id")?,
                category_id: item.id("category_id")?,
                score: item.number("score")?,
                bbox: item.bbox()?,
                segmentation: item.segmentation()?,
                keypoints: item.keypoints()?,
            })
        })
        .collect::<Result<Vec<_>>>()?;
    validate_detections(&detections, gt)?;
    Ok(detections)
}

/// Checks that every detection refers to an image and category of `gt` and that its shapes fit
/// them (keypoint count of the category, mask size of the image, finite numbers).
pub fn validate_detections(detections: &[Detection], gt: &CocoDataset) -> Result<()> {
    let images = gt.image_index();
    let categories = gt.category_index();
    for (i, d) in detections.iter().enumerate() {
        let item = format!("detections[{i}]");
        let image = images
            .get(&d.image_id)
            .ok_or_else(|| invalid(item.clone(), "image_id", format!("unknown image id {}", d.image_id)))?;
        let category = categories.get(&d.category_id).ok_or_else(|| {
            invalid(
                item.clone(),
                "category_id",
                format!("unknown category id {}", d.category_id),
            )
        })?;
        if !d.score.is_finite() {
            return Err(invalid(item, "score", format!("non-finite number {}", d.score)));
        }
        check_geometry(
            &item,
            d.bbox.as_ref(),
            d.segmentation.as_ref(),
            d.keypoints.as_deref(),
            image,
            category,
        )?;
    }
    Ok(())
}

/// Detections as COCO result JSON.
pub fn detections_to_json(detections: &[Detection]) -> Value {
    Value::from(
        detections
            .iter()
            .map(|d| {
                let mut v = json!({ "image_id": d.image_id, "category_id": d.category_id, "score": d.score });
                if let Some(b) = d.bbox {
                    v["bbox"] = json!(b);
                }
                if let Some(s) = &d.segmentation {
                    v["segmentation"] = segmentation_to_json(s);
                }
                if let Some(k) = &d.keypoints {
                    v["keypoints"] = keypoints_to_json(k);
                }
                v
            })
            .collect::<Vec<_>>(),
    )
}

/// Validates, then writes a result file (temporary file, then rename).
pub fn write_detections(path: impl AsRef<Path>, detections: &[Detection], gt: &CocoDataset) -> Result<()> {
    validate_detections(detections, gt)?;
    let text = serde_json::to_vec(&detections_to_json(detections)).map_err(|source| PerceptionError::Json {
        origin: path.as_ref().display().to_string(),
        source,
    })?;
    Ok(imaging::write_atomic(path.as_ref(), &text)?)
}
