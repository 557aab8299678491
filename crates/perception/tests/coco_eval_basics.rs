//! Small hand-checked evaluation cases: crowd regions, keypoints, the printout, errors.

use perception::coco::{evaluate_summary, parse_detections, CocoDataset, EvalParams, IouType};
use perception::PerceptionError;

fn gt() -> CocoDataset {
    CocoDataset::from_json_str(
        r#"{
        "images": [{"id": 1, "width": 200, "height": 100}, {"id": 2, "width": 200, "height": 100}],
        "categories": [
            {"id": 3, "name": "pig_liver"},
            {"id": 6, "name": "FBF", "keypoints": ["TipLeft", "TipRight", "TipCenter", "Edge", "Head"],
             "skeleton": [[1, 3], [2, 3], [3, 4], [4, 5]]}
        ],
        "annotations": [
            {"id": 1, "image_id": 1, "category_id": 3, "bbox": [0, 0, 40, 40], "area": 1600,
             "segmentation": [[0, 0, 40, 0, 40, 40, 0, 40]]},
            {"id": 2, "image_id": 1, "category_id": 3, "bbox": [100, 0, 100, 100], "area": 10000, "iscrowd": 1,
             "segmentation": {"size": [100, 200], "counts": [10000, 10000]}},
            {"id": 3, "image_id": 2, "category_id": 6, "bbox": [50, 20, 60, 50], "area": 3000,
             "segmentation": [[50, 20, 110, 20, 110, 70, 50, 70]],
             "keypoints": [60, 30, 2, 100, 30, 2, 80, 50, 2, 70, 60, 1, 90, 65, 0], "num_keypoints": 4}
        ]}"#,
        "gt.json",
    )
    .unwrap()
}

#[test]
fn detections_on_a_crowd_region_are_neither_hits_nor_misses() {
    let gt = gt();
    // The crowd detection scores highest; were it a false positive, AP would drop below 1.
    let dt = parse_detections(
        r#"[{"image_id": 1, "category_id": 3, "score": 0.9, "bbox": [120, 10, 30, 30]},
            {"image_id": 1, "category_id": 3, "score": 0.95, "bbox": [150, 50, 30, 30]},
            {"image_id": 1, "category_id": 3, "score": 0.5, "bbox": [0, 0, 40, 40]}]"#,
        "dt",
        &gt,
    )
    .unwrap();
    for iou_type in [IouType::Bbox, IouType::Segm] {
        let s = evaluate_summary(&gt, &dt, &EvalParams::new(iou_type)).unwrap();
        assert_eq!(s.per_category.len(), 2);
        let liver = &s.per_category[0];
        assert!((liver.ap - 1.0).abs() < 1e-9, "{iou_type:?}: {}", liver.ap);
        // FBF has ground truth but no detections: AP 0, and the mean over categories halves.
        assert_eq!(s.per_category[1].ap, 0.0);
        assert!((s.stats[0].value - 0.5).abs() < 1e-9);
    }
}

#[test]
fn keypoints_use_only_keypoint_categories_and_labelled_points() {
    let gt = gt();
    // Exact on the four labelled keypoints, far off on the unlabelled one: OKS = 1.
    let dt = parse_detections(
        r#"[{"image_id": 2, "category_id": 6, "score": 0.8,
             "keypoints": [60, 30, 1, 100, 30, 1, 80, 50, 1, 70, 60, 1, 0, 0, 1]}]"#,
        "dt",
        &gt,
    )
    .unwrap();
    let s = evaluate_summary(&gt, &dt, &EvalParams::new(IouType::Keypoints)).unwrap();
    assert_eq!(s.stats.len(), 10);
    assert_eq!(s.per_category.len(), 1);
    assert_eq!(s.per_category[0].name, "FBF");
    assert!((s.stats[0].value - 1.0).abs() < 1e-9);
    assert_eq!(s.stats[4].value, -1.0); // no large instruments

    // Moving one labelled keypoint by 5 px with sigma 0.025 and area 3000:
    // e = 25 / (0.05^2) / 3000 / 2, OKS = (3 + exp(-e)) / 4 = 0.799 < 0.8, so no hit at 0.80+.
    let dt = parse_detections(
        r#"[{"image_id": 2, "category_id": 6, "score": 0.8,
             "keypoints": [65, 30, 1, 100, 30, 1, 80, 50, 1, 70, 60, 1, 0, 0, 1]}]"#,
        "dt",
        &gt,
    )
    .unwrap();
    let s = evaluate_summary(&gt, &dt, &EvalParams::new(IouType::Keypoints)).unwrap();
    let oks: f64 = (3.0 + (-25.0f64 / 0.0025 / 3000.0 / 2.0).exp()) / 4.0;
    let hits = [0.5, 0.55, 0.6, 0.65, 0.7, 0.75, 0.8, 0.85, 0.9, 0.95]
        .iter()
        .filter(|&&t| oks >= t)
        .count();
    assert!(
        (s.stats[0].value - hits as f64 / 10.0).abs() < 1e-9,
        "{}",
        s.stats[0].value
    );
    // Looser sigmas make the same detection a hit everywhere.
    let loose = EvalParams::new(IouType::Keypoints).with_keypoint_sigmas(vec![1.0; 5]);
    assert!((evaluate_summary(&gt, &dt, &loose).unwrap().stats[0].value - 1.0).abs() < 1e-9);
}

#[test]
fn printout_follows_pycocotools() {
    let gt = gt();
    let dt = parse_detections(
        r#"[{"image_id": 1, "category_id": 3, "score": 0.5, "bbox": [0, 0, 40, 40]}]"#,
        "dt",
        &gt,
    )
    .unwrap();
    let s = evaluate_summary(&gt, &dt, &EvalParams::new(IouType::Bbox)).unwrap();
    // pig_liver is found (AP 1), FBF is not (AP 0).
    let text = s.to_string();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(
        lines[0],
        " Average Precision  (AP) @[ IoU=0.50:0.95 | area=   all | maxDets=100 ] = 0.500"
    );
    assert_eq!(
        lines[1],
        " Average Precision  (AP) @[ IoU=0.50      | area=   all | maxDets=100 ] = 0.500"
    );
    assert_eq!(
        lines[3],
        " Average Precision  (AP) @[ IoU=0.50:0.95 | area= small | maxDets=100 ] = -1.000"
    );
    assert_eq!(
        lines[6],
        " Average Recall     (AR) @[ IoU=0.50:0.95 | area=   all | maxDets=  1 ] = 0.500"
    );
    let json = serde_json::to_value(&s).unwrap();
    assert_eq!(json["stats"].as_array().unwrap().len(), 12);
    assert_eq!(json["per_category"][0]["name"], "pig_liver");
}

#[test]
fn evaluation_errors_say_what_is_missing() {
    let mut gt = gt();
    gt.annotations[2].segmentation = None;
    let dt = parse_detections(
        r#"[{"image_id": 2, "category_id": 6, "score": 0.8, "bbox": [50, 20, 60, 50],
             "keypoints": [60, 30, 1, 100, 30, 1, 80, 50, 1, 70, 60, 1, 0, 0, 1]}]"#,
        "dt",
        &gt,
    )
    .unwrap();
    let e = evaluate_summary(&gt, &dt, &EvalParams::new(IouType::Segm)).unwrap_err();
    assert_eq!(
        e.to_string(),
        r#"annotation 3: field "segmentation": missing (needed for segm evaluation)"#
    );
    let bad = EvalParams::new(IouType::Keypoints).with_keypoint_sigmas(vec![0.05; 4]);
    let e = evaluate_summary(&gt, &dt, &bad).unwrap_err();
    assert!(matches!(e, PerceptionError::Evaluation(_)));
    assert_eq!(
        e.to_string(),
        r#"COCO evaluation: 4 keypoint sigmas given, but category "FBF" has 5 keypoints"#
    );
    assert!("mask".parse::<IouType>().is_err());
}

#[test]
fn the_first_detection_sets_the_area_rule_for_all() {
    let gt = gt();
    let dt = parse_detections(
        r#"[{"image_id": 1, "category_id": 3, "score": 0.9, "bbox": [0, 0, 40, 40]},
            {"image_id": 1, "category_id": 3, "score": 0.8,
             "segmentation": [[0, 0, 10, 0, 10, 10, 0, 10]]}]"#,
        "dt",
        &gt,
    )
    .unwrap();
    let e = evaluate_summary(&gt, &dt, &EvalParams::new(IouType::Segm)).unwrap_err();
    assert!(
        e.to_string()
            .starts_with(r#"detections[1]: field "bbox": missing, but the file's first detection has one"#),
        "{e}"
    );
}
