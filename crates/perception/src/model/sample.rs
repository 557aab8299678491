//! Training samples read from a COCO dataset: each image at the network's input size, its
//! per-pixel classes at full resolution (so that targets stay sharp after augmentation) and
//! its instruments' keypoints.

use std::path::{Path, PathBuf};

use rayon::prelude::*;

use super::{class_of, is_instrument, resize_rgb, RgbView, KEYPOINT_COUNT};
use crate::coco::{polygon, CocoDataset, Keypoint, Segmentation};
use crate::{PerceptionError, Result};

/// One annotated image, ready for augmentation.
#[derive(Clone, Debug)]
pub struct Sample {
    pub image_id: i64,
    /// Full-resolution size `[width, height]`.
    pub full_size: [usize; 2],
    /// RGB at the network's input size, row after row.
    pub rgb: Vec<u8>,
    /// RGB at full resolution (the instrument stage crops from it).
    pub full_rgb: Vec<u8>,
    /// Class per full-resolution pixel, row after row (0 = none).
    pub classes: Vec<u8>,
    /// The instruments in the image.
    pub instruments: Vec<InstrumentTruth>,
}

impl Sample {
    /// The full-resolution image.
    pub fn image(&self) -> RgbView<'_> {
        RgbView::new(self.full_size[0], self.full_size[1], &self.full_rgb).expect("checked when the sample was read")
    }
}

/// One annotated instrument.
#[derive(Clone, Debug, PartialEq)]
pub struct InstrumentTruth {
    /// Class index into [`super::CLASS_NAMES`].
    pub class: usize,
    /// COCO box `[x, y, w, h]` of its visible pixels.
    pub bbox: [f64; 4],
    /// Keypoints in full-resolution pixels (COCO visibility in `v`).
    pub keypoints: [Keypoint; KEYPOINT_COUNT],
    /// Its visible pixels (the instrument stage's mask target).
    pub mask: InstanceMask,
}

/// One instance's pixels: a bitmap over the rectangle that holds them.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct InstanceMask {
    /// The rectangle's first column and row, full-resolution pixels.
    pub origin: [usize; 2],
    /// The rectangle's `[width, height]`.
    pub size: [usize; 2],
    /// Row after row.
    pub bits: Vec<bool>,
}

impl InstanceMask {
    /// The mask of the pixels of a `width x height` image for which `inside(x, y)` holds.
    pub fn from_fn(width: usize, height: usize, inside: impl Fn(usize, usize) -> bool) -> Self {
        let (mut x0, mut y0, mut x1, mut y1) = (usize::MAX, usize::MAX, 0, 0);
        for y in 0..height {
            for x in 0..width {
                if inside(x, y) {
                    (x0, y0, x1, y1) = (x0.min(x), y0.min(y), x1.max(x + 1), y1.max(y + 1));
                }
            }
        }
        if x0 == usize::MAX {
            return Self::default();
        }
        let size = [x1 - x0, y1 - y0];
        let bits = (y0..y1)
            .flat_map(|y| (x0..x1).map(move |x| (x, y)))
            .map(|(x, y)| inside(x, y))
            .collect();
        Self {
            origin: [x0, y0],
            size,
            bits,
        }
    }

    /// Whether image point `(x, y)` (pixel `k` covering `[k, k + 1)`) is in the instance.
    pub fn contains(&self, x: f64, y: f64) -> bool {
        let (u, v) = (x.floor() - self.origin[0] as f64, y.floor() - self.origin[1] as f64);
        if u < 0.0 || v < 0.0 || u >= self.size[0] as f64 || v >= self.size[1] as f64 {
            return false;
        }
        self.bits[v as usize * self.size[0] + u as usize]
    }
}

/// The dataset's images folder: `DIR/images` when it exists (what `dissect sim dataset`
/// writes), `DIR` otherwise.
pub fn images_dir(dataset_dir: &Path) -> PathBuf {
    let images = dataset_dir.join("images");
    if images.is_dir() {
        images
    } else {
        dataset_dir.to_path_buf()
    }
}

/// Reads `DIR/annotations.json` and every image it lists, in parallel, in file order.
pub fn load_dataset(dataset_dir: &Path, input_size: [usize; 2]) -> Result<(CocoDataset, Vec<Sample>)> {
    let annotations = dataset_dir.join("annotations.json");
    let gt = CocoDataset::read(&annotations)?;
    let samples = samples_of(&gt, &images_dir(dataset_dir), input_size)?;
    Ok((gt, samples))
}

/// Builds the samples of a dataset whose image files lie in `images_dir`.
pub(crate) fn samples_of(gt: &CocoDataset, images_dir: &Path, input_size: [usize; 2]) -> Result<Vec<Sample>> {
    let mut class_by_category = std::collections::HashMap::new();
    for c in &gt.categories {
        let class = class_of(&c.name).ok_or_else(|| PerceptionError::InvalidField {
            item: format!("category {}", c.id),
            field: "name".into(),
            problem: format!(
                "\"{}\" is not a class the model knows ({:?})",
                c.name,
                &super::CLASS_NAMES[1..]
            ),
        })?;
        class_by_category.insert(c.id, class);
    }
    gt.images
        .par_iter()
        .map(|image| {
            let name = image
                .file_name
                .as_deref()
                .ok_or_else(|| PerceptionError::InvalidField {
                    item: format!("image {}", image.id),
                    field: "file_name".into(),
                    problem: "missing: training needs the image file".into(),
                })?;
            let path = images_dir.join(name);
            let (w, h, rgb) = {
                let img = imaging::read_rgb(&path)?;
                (img.width(), img.height(), img.into_data())
            };
            if (w, h) != (image.width as usize, image.height as usize) {
                return Err(PerceptionError::Image(format!(
                    "{}: is {w}x{h} but image {} in annotations.json says {}x{}",
                    path.display(),
                    image.id,
                    image.width,
                    image.height
                )));
            }
            let mut classes = vec![0u8; w * h];
            let mut instruments = Vec::new();
            let mut anns: Vec<_> = gt
                .annotations
                .iter()
                .filter(|a| a.image_id == image.id && !a.iscrowd)
                .collect();
            // Tissues first, instruments painted over them.
            anns.sort_by_key(|a| is_instrument(class_by_category[&a.category_id]));
            for a in anns {
                let class = class_by_category[&a.category_id];
                let rle = match &a.segmentation {
                    Some(Segmentation::Rle { rle, .. }) => rle.clone(),
                    Some(Segmentation::Polygons(p)) => polygon::polygons_to_rle(p, h as u32, w as u32)?,
                    None => {
                        return Err(PerceptionError::InvalidField {
                            item: format!("annotation {}", a.id),
                            field: "segmentation".into(),
                            problem: "missing: training needs masks".into(),
                        })
                    }
                };
                if (rle.height as usize, rle.width as usize) != (h, w) {
                    return Err(PerceptionError::InvalidField {
                        item: format!("annotation {}", a.id),
                        field: "segmentation".into(),
                        problem: format!("mask is {}x{}, image is {w}x{h}", rle.width, rle.height),
                    });
                }
                // COCO masks are column-major.
                let mask = rle.to_mask();
                for u in 0..w {
                    for v in 0..h {
                        if mask[u * h + v] {
                            classes[v * w + u] = class as u8;
                        }
                    }
                }
                if is_instrument(class) {
                    let kps = a.keypoints.as_ref().ok_or_else(|| PerceptionError::InvalidField {
                        item: format!("annotation {}", a.id),
                        field: "keypoints".into(),
                        problem: "missing for an instrument".into(),
                    })?;
                    let kps: [Keypoint; KEYPOINT_COUNT] =
                        kps.as_slice().try_into().map_err(|_| PerceptionError::InvalidField {
                            item: format!("annotation {}", a.id),
                            field: "keypoints".into(),
                            problem: format!("expected {KEYPOINT_COUNT} keypoints, got {}", kps.len()),
                        })?;
                    let bbox = match a.bbox {
                        Some(b) => b,
                        None if rle.area() > 0 => rle.bbox(),
                        None => {
                            return Err(PerceptionError::InvalidField {
                                item: format!("annotation {}", a.id),
                                field: "segmentation".into(),
                                problem: "an instrument with an empty mask".into(),
                            })
                        }
                    };
                    instruments.push(InstrumentTruth {
                        class,
                        bbox,
                        keypoints: kps,
                        mask: InstanceMask::from_fn(w, h, |x, y| mask[x * h + y]),
                    });
                }
            }
            let view = RgbView::new(w, h, &rgb)?;
            Ok(Sample {
                image_id: image.id,
                full_size: [w, h],
                rgb: resize_rgb(view, input_size),
                full_rgb: rgb,
                classes,
                instruments,
            })
        })
        .collect()
}
