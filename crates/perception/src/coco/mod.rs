//! COCO datasets, result files and evaluation, numerically identical to pycocotools.

pub mod polygon;
pub mod rle;
