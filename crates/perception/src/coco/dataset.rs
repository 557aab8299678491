//! COCO ground-truth datasets: images, categories (with keypoint names and skeleton) and
//! annotations, read with validation and written atomically.

use std::collections::{HashMap, HashSet};
use std::path::Path;

use serde_json::{json, Map, Value};

use super::json::{keypoints_to_json, parse_json, read_text, segmentation_to_json, Item};
use super::rle::Rle;
use super::{polygon, Keypoint, Segmentation};
use crate::error::{PerceptionError, Result};

/// One image of a dataset. Only its size matters to evaluation (masks are rasterised at it).
#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    pub id: i64,
    pub width: u32,
    pub height: u32,
    pub file_name: Option<String>,
}

/// An object class; instruments name their keypoints, tissues have none.
#[derive(Clone, Debug, PartialEq)]
pub struct Category {
    pub id: i64,
    pub name: String,
    pub supercategory: Option<String>,
    /// Keypoint names in annotation order, e.g. `TipLeft, TipRight, TipCenter, Edge, Head`.
    pub keypoints: Vec<String>,
    /// Limb pairs of 1-based keypoint indices, as COCO writes them.
    pub skeleton: Vec<[u32; 2]>,
}

/// One ground-truth object.
#[derive(Clone, Debug, PartialEq)]
pub struct Annotation {
    pub id: i64,
    pub image_id: i64,
    pub category_id: i64,
    /// `[x, y, w, h]` in pixels.
    pub bbox: Option<[f64; 4]>,
    /// The `area` field as written; COCO decides small/medium/large from it, not from the mask.
    pub area: f64,
    /// A crowd region: matching a detection to it neither rewards nor penalises.
    pub iscrowd: bool,
    pub segmentation: Option<Segmentation>,
    /// One entry per keypoint of the category.
    pub keypoints: Option<Vec<Keypoint>>,
    /// Labelled keypoints; when absent, the count of keypoints with `v > 0`.
    pub num_keypoints: Option<u32>,
}

impl Annotation {
    /// `num_keypoints`, or the number of labelled keypoints when the field is absent.
    pub fn labelled_keypoints(&self) -> u32 {
        self.num_keypoints.unwrap_or_else(|| {
            self.keypoints
                .as_ref()
                .map_or(0, |k| k.iter().filter(|k| k.v > 0.0).count() as u32)
        })
    }
}

/// A COCO dataset (the ground truth side of an evaluation).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CocoDataset {
    /// Kept as found, so that a read-write round trip does not lose it.
    pub info: Option<Value>,
    pub licenses: Option<Value>,
    pub images: Vec<Image>,
    pub categories: Vec<Category>,
    pub annotations: Vec<Annotation>,
}

impl CocoDataset {
    /// Reads and validates a dataset file.
    pub fn read(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        Self::from_json_str(&read_text(path)?, &path.display().to_string())
    }

    /// Parses and validates dataset JSON; `origin` names the source in errors.
    pub fn from_json_str(text: &str, origin: &str) -> Result<Self> {
        let root = parse_json(text, origin)?;
        let top = Item::new(&root, format!("{origin}: dataset"))?;
        let list = |field: &str, required: bool| -> Result<&Vec<Value>> {
            static EMPTY: Vec<Value> = Vec::new();
            match top.get(field) {
                Some(Value::Array(a)) => Ok(a),
                Some(_) => Err(top.err(field, "expected a list")),
                None if required => Err(top.err(field, "missing")),
                None => Ok(&EMPTY),
            }
        };
        let images = list("images", true)?
            .iter()
            .enumerate()
            .map(|(i, v)| parse_image(i, v))
            .collect::<Result<Vec<_>>>()?;
        let categories = list("categories", true)?
            .iter()
            .enumerate()
            .map(|(i, v)| parse_category(i, v))
            .collect::<Result<Vec<_>>>()?;
        let annotations = list("annotations", false)?
            .iter()
            .enumerate()
            .map(|(i, v)| parse_annotation(i, v))
            .collect::<Result<Vec<_>>>()?;
        let dataset = Self {
            info: top.get("info").cloned(),
            licenses: top.get("licenses").cloned(),
            images,
            categories,
            annotations,
        };
        dataset.validate()?;
        Ok(dataset)
    }

    /// Checks what a parse cannot check item by item: unique ids, references to known images
    /// and categories, keypoint counts per category, mask sizes, finite numbers.
    pub fn validate(&self) -> Result<()> {
        let mut image_ids = HashSet::new();
        for im in &self.images {
            if !image_ids.insert(im.id) {
                return Err(invalid(format!("image {}", im.id), "id", "duplicate image id"));
            }
            Rle::empty(im.height, im.width).map_err(|e| invalid(format!("image {}", im.id), "width", e.to_string()))?;
        }
        let mut category_ids = HashSet::new();
        for c in &self.categories {
            let item = format!("category {}", c.id);
            if !category_ids.insert(c.id) {
                return Err(invalid(item, "id", "duplicate category id"));
            }
            let k = c.keypoints.len() as u32;
            if let Some(limb) = c.skeleton.iter().find(|l| l.iter().any(|&j| j == 0 || j > k)) {
                return Err(invalid(
                    item,
                    "skeleton",
                    format!("limb {limb:?} refers to a keypoint outside 1..={k}"),
                ));
            }
        }
        let images = self.image_index();
        let categories = self.category_index();
        let mut annotation_ids = HashSet::new();
        for a in &self.annotations {
            let item = format!("annotation {}", a.id);
            if !annotation_ids.insert(a.id) {
                return Err(invalid(item, "id", "duplicate annotation id"));
            }
            let image = *images
                .get(&a.image_id)
                .ok_or_else(|| invalid(item.clone(), "image_id", format!("unknown image id {}", a.image_id)))?;
            let category = *categories.get(&a.category_id).ok_or_else(|| {
                invalid(
                    item.clone(),
                    "category_id",
                    format!("unknown category id {}", a.category_id),
                )
            })?;
            if !a.area.is_finite() || a.area < 0.0 {
                return Err(invalid(
                    item,
                    "area",
                    format!("expected a finite number >= 0, got {}", a.area),
                ));
            }
            check_geometry(
                &item,
                a.bbox.as_ref(),
                a.segmentation.as_ref(),
                a.keypoints.as_deref(),
                image,
                category,
            )?;
        }
        Ok(())
    }

    /// Image id to image.
    pub fn image_index(&self) -> HashMap<i64, &Image> {
        self.images.iter().map(|i| (i.id, i)).collect()
    }

    /// Category id to category.
    pub fn category_index(&self) -> HashMap<i64, &Category> {
        self.categories.iter().map(|c| (c.id, c)).collect()
    }

    /// The dataset as COCO JSON.
    pub fn to_json(&self) -> Value {
        let mut root = Map::new();
        if let Some(info) = &self.info {
            root.insert("info".into(), info.clone());
        }
        if let Some(l) = &self.licenses {
            root.insert("licenses".into(), l.clone());
        }
        let images: Vec<Value> = self
            .images
            .iter()
            .map(|i| {
                let mut v = json!({ "id": i.id, "width": i.width, "height": i.height });
                if let Some(f) = &i.file_name {
                    v["file_name"] = Value::from(f.clone());
                }
                v
            })
            .collect();
        let categories: Vec<Value> = self
            .categories
            .iter()
            .map(|c| {
                let mut v = json!({ "id": c.id, "name": c.name });
                if let Some(s) = &c.supercategory {
                    v["supercategory"] = Value::from(s.clone());
                }
                if !c.keypoints.is_empty() {
                    v["keypoints"] = Value::from(c.keypoints.clone());
                    v["skeleton"] = json!(c.skeleton);
                }
                v
            })
            .collect();
        let annotations: Vec<Value> = self
            .annotations
            .iter()
            .map(|a| {
                let mut v = json!({
                    "id": a.id, "image_id": a.image_id, "category_id": a.category_id,
                    "area": a.area, "iscrowd": u8::from(a.iscrowd),
                });
                if let Some(b) = a.bbox {
                    v["bbox"] = json!(b);
                }
                if let Some(s) = &a.segmentation {
                    v["segmentation"] = segmentation_to_json(s);
                }
                if let Some(k) = &a.keypoints {
                    v["keypoints"] = keypoints_to_json(k);
                }
                if let Some(n) = a.num_keypoints {
                    v["num_keypoints"] = Value::from(n);
                }
                v
            })
            .collect();
        root.insert("images".into(), Value::from(images));
        root.insert("categories".into(), Value::from(categories));
        root.insert("annotations".into(), Value::from(annotations));
        Value::Object(root)
    }

    /// Validates, then writes the dataset (temporary file, then rename).
    pub fn write(&self, path: impl AsRef<Path>) -> Result<()> {
        self.validate()?;
        let text = serde_json::to_vec(&self.to_json()).map_err(|source| PerceptionError::Json {
            origin: path.as_ref().display().to_string(),
            source,
        })?;
        Ok(imaging::write_atomic(path.as_ref(), &text)?)
    }
}

pub(crate) fn invalid(item: String, field: &str, problem: impl Into<String>) -> PerceptionError {
    PerceptionError::InvalidField {
        item,
        field: field.to_string(),
        problem: problem.into(),
    }
}

/// Checks the shapes shared by annotations and detections against their image and category.
pub(crate) fn check_geometry(
    item: &str,
    bbox: Option<&[f64; 4]>,
    segmentation: Option<&Segmentation>,
    keypoints: Option<&[Keypoint]>,
    image: &Image,
    category: &Category,
) -> Result<()> {
    let item = || item.to_string();
    if let Some(b) = bbox {
        if b.iter().any(|x| !x.is_finite()) {
            return Err(invalid(item(), "bbox", format!("non-finite number in {b:?}")));
        }
        if b[2] < 0.0 || b[3] < 0.0 {
            return Err(invalid(item(), "bbox", format!("negative width or height in {b:?}")));
        }
    }
    match segmentation {
        Some(Segmentation::Polygons(polygons)) => {
            for (i, p) in polygons.iter().enumerate() {
                // pycocotools reads a 4-number "polygon" as a box, so demand 3 points or more.
                if p.len() % 2 != 0 || p.len() < 6 {
                    return Err(invalid(
                        item(),
                        "segmentation",
                        format!(
                            "polygon {i}: expected an even number (>= 6) of coordinates, got {}",
                            p.len()
                        ),
                    ));
                }
                if let Some(v) = p.iter().find(|v| !v.is_finite() || v.abs() > polygon::MAX_COORDINATE) {
                    return Err(invalid(
                        item(),
                        "segmentation",
                        format!("polygon {i}: coordinate {v} is not finite or beyond +-1e6 pixels"),
                    ));
                }
            }
        }
        Some(Segmentation::Rle { rle, .. }) => {
            if (rle.height, rle.width) != (image.height, image.width) {
                return Err(invalid(
                    item(),
                    "segmentation",
                    format!(
                        "RLE size [{}, {}] differs from image {} ({} x {} pixels, [height, width] = [{}, {}])",
                        rle.height, rle.width, image.id, image.width, image.height, image.height, image.width
                    ),
                ));
            }
            let total: u64 = rle.counts.iter().map(|&c| c as u64).sum();
            if total != rle.height as u64 * rle.width as u64 {
                return Err(invalid(item(), "segmentation", "RLE counts do not cover the image"));
            }
        }
        None => {}
    }
    if let Some(k) = keypoints {
        if k.len() != category.keypoints.len() {
            return Err(invalid(
                item(),
                "keypoints",
                format!(
                    "expected {} numbers ({} keypoints of category {:?}), got {}",
                    3 * category.keypoints.len(),
                    category.keypoints.len(),
                    category.name,
                    3 * k.len()
                ),
            ));
        }
        if k.iter()
            .any(|k| !(k.x.is_finite() && k.y.is_finite() && k.v.is_finite()))
        {
            return Err(invalid(item(), "keypoints", "non-finite number"));
        }
    }
    Ok(())
}

/// The mask of a segmentation on an image of the given size.
pub(crate) fn segmentation_mask(s: &Segmentation, height: u32, width: u32) -> Result<Rle> {
    match s {
        Segmentation::Polygons(p) => polygon::polygons_to_rle(p, height, width),
        Segmentation::Rle { rle, .. } => Ok(rle.clone()),
    }
}

fn parse_image(index: usize, v: &Value) -> Result<Image> {
    let mut item = Item::new(v, format!("images[{index}]"))?;
    let id = item.id("id")?;
    item.rename(format!("image {id}"));
    Ok(Image {
        id,
        width: item.dimension("width")?,
        height: item.dimension("height")?,
        file_name: item.optional_string("file_name")?,
    })
}

fn parse_category(index: usize, v: &Value) -> Result<Category> {
    let mut item = Item::new(v, format!("categories[{index}]"))?;
    let id = item.id("id")?;
    item.rename(format!("category {id}"));
    let keypoints = match item.get("keypoints") {
        None => Vec::new(),
        Some(Value::Array(names)) => names
            .iter()
            .map(|n| {
                n.as_str()
                    .map(str::to_string)
                    .ok_or_else(|| item.err("keypoints", "expected a list of names"))
            })
            .collect::<Result<_>>()?,
        Some(_) => return Err(item.err("keypoints", "expected a list of names")),
    };
    let skeleton = match item.get("skeleton") {
        None => Vec::new(),
        Some(Value::Array(limbs)) => limbs
            .iter()
            .enumerate()
            .map(|(i, l)| {
                let n = item.numbers_in("skeleton", l)?;
                match n.as_slice() {
                    [a, b] if a.fract() == 0.0 && b.fract() == 0.0 && *a >= 0.0 && *b >= 0.0 => {
                        Ok([*a as u32, *b as u32])
                    }
                    _ => Err(item.err("skeleton", format!("limb {i}: expected two keypoint numbers"))),
                }
            })
            .collect::<Result<_>>()?,
        Some(_) => return Err(item.err("skeleton", "expected a list of pairs")),
    };
    Ok(Category {
        id,
        name: item.string("name")?,
        supercategory: item.optional_string("supercategory")?,
        keypoints,
        skeleton,
    })
}

fn parse_annotation(index: usize, v: &Value) -> Result<Annotation> {
    let mut item = Item::new(v, format!("annotations[{index}]"))?;
    let id = item.id("id")?;
    item.rename(format!("annotation {id}"));
    let num_keypoints = match item.optional_number("num_keypoints")? {
        None => None,
        Some(n) if n.fract() == 0.0 && n >= 0.0 && n <= u32::MAX as f64 => Some(n as u32),
        Some(n) => return Err(item.err("num_keypoints", format!("expected a count, got {n}"))),
    };
    Ok(Annotation {
        id,
        image_id: item.id("image_id")?,
        category_id: item.id("category_id")?,
        bbox: item.bbox()?,
        area: item.number("area")?,
        iscrowd: item.optional_bool_flag("iscrowd")?,
        segmentation: item.segmentation()?,
        keypoints: item.keypoints()?,
        num_keypoints,
    })
}
