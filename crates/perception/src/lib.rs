//! Tissue segmentation and instrument keypoints for dissect: this crate owns the COCO dataset
//! and result formats (reading, validating, writing) and COCO evaluation (`bbox`, `segm`,
//! `keypoints`) that reproduces pycocotools' `COCOeval` numbers.

pub mod coco;
mod error;

pub use error::{PerceptionError, Result};
