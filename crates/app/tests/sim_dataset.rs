//! `dissect sim dataset` writes a valid COCO dataset whose annotations match the ground truth.

use app::sim_dataset::{write_dataset, DatasetRequest, SceneChoice};
use perception::coco::{evaluate_summary, CocoDataset, Detection, EvalParams, IouType};

#[test]
fn a_small_dataset_is_valid_and_scores_perfectly_against_itself() {
    let dir = std::env::temp_dir().join(format!("dissect-dataset-{}", std::process::id()));
    let req = DatasetRequest {
        scenes: SceneChoice::Both,
        count: 8,
        seed: 5,
        width: 192,
        height: 160,
    };
    let written = write_dataset(&dir, &req).unwrap();
    let back = CocoDataset::read(dir.join("annotations.json")).unwrap();
    assert_eq!(back.images.len(), 8);
    assert_eq!(back.annotations.len(), written.annotations.len());
    for image in &back.images {
        let name = image.file_name.as_ref().unwrap();
        assert!(dir.join("images").join(name).exists());
        let stem = name.trim_end_matches(".png");
        assert!(dir.join("images").join(format!("{stem}_depth.pfm")).exists());
        assert!(dir.join("images").join(format!("{stem}_disparity.pfm")).exists());
    }
    // Both scenes' tissues appear, and instruments with keypoints.
    let names: std::collections::BTreeSet<&str> = back
        .annotations
        .iter()
        .map(|a| {
            back.categories
                .iter()
                .find(|c| c.id == a.category_id)
                .unwrap()
                .name
                .as_str()
        })
        .collect();
    for tissue in ["chicken_meat", "chicken_skin", "pig_liver", "pig_gallbladder"] {
        assert!(names.contains(tissue), "{names:?}");
    }
    let with_keypoints = back.annotations.iter().filter(|a| a.keypoints.is_some()).count();
    assert!(with_keypoints >= 3, "{with_keypoints} instruments");
    // Keypoints marked visible lie inside their box.
    for a in back.annotations.iter().filter(|a| a.keypoints.is_some()) {
        let b = a.bbox.unwrap();
        for k in a.keypoints.as_ref().unwrap() {
            if k.v == 2.0 {
                assert!(k.x >= b[0] - 1.0 && k.x <= b[0] + b[2] + 1.0 && k.y >= b[1] - 1.0 && k.y <= b[1] + b[3] + 1.0);
            }
        }
    }
    // The ground truth as detections is a perfect score for all three IoU types.
    let detections: Vec<Detection> = back
        .annotations
        .iter()
        .map(|a| Detection {
            image_id: a.image_id,
            category_id: a.category_id,
            score: 1.0,
            bbox: a.bbox,
            segmentation: a.segmentation.clone(),
            keypoints: a.keypoints.as_ref().map(|k| {
                k.iter()
                    .map(|p| perception::coco::Keypoint { x: p.x, y: p.y, v: 1.0 })
                    .collect()
            }),
        })
        .collect();
    for iou in [IouType::Bbox, IouType::Segm, IouType::Keypoints] {
        let s = evaluate_summary(&back, &detections, &EvalParams::new(iou)).unwrap();
        assert!((s.values()[0] - 1.0).abs() < 1e-9, "{iou:?}: {s}");
    }
    // Same seed, same dataset.
    let again = write_dataset(&dir.join("again"), &req).unwrap();
    assert_eq!(again.annotations, written.annotations);
    std::fs::remove_dir_all(&dir).unwrap();
}
