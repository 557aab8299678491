//! Tissue segmentation and instrument keypoint detection (training, inference, weights I/O),
//! plus COCO dataset I/O and COCO evaluation (bbox, segm, keypoints) matching pycocotools.
//!
//! Status: not built yet; see issue 5. The crate exists so that the workspace shows its
//! layers and dependency direction from the start (ARCHITECTURE.md).
