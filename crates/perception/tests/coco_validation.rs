//! Malformed datasets and result files are rejected with errors that name the item and field;
//! valid ones survive a write/read round trip unchanged.

use perception::coco::{parse_detections, read_detections, write_detections, CocoDataset};
use perception::PerceptionError;
use serde_json::{json, Value};

fn valid() -> Value {
    json!({
        "images": [{"id": 1, "width": 8, "height": 6, "file_name": "a.png"}],
        "categories": [
            {"id": 1, "name": "chicken_skin", "supercategory": "tissue"},
            {"id": 5, "name": "LND", "keypoints": ["TipLeft", "TipRight", "TipCenter", "Edge", "Head"],
             "skeleton": [[1, 3], [2, 3], [3, 4], [4, 5]]}
        ],
        "annotations": [
            {"id": 17, "image_id": 1, "category_id": 1, "bbox": [1, 1, 3, 2], "area": 6, "iscrowd": 0,
             "segmentation": [[1, 1, 4, 1, 4, 3, 1, 3]]},
            {"id": 18, "image_id": 1, "category_id": 5, "bbox": [0, 0, 4, 4], "area": 16, "iscrowd": 0,
             "keypoints": [1, 1, 2, 2, 1, 2, 1, 2, 1, 3, 3, 0, 2, 3, 2], "num_keypoints": 4},
            {"id": 19, "image_id": 1, "category_id": 1, "bbox": [0, 0, 8, 6], "area": 48, "iscrowd": 1,
             "segmentation": {"size": [6, 8], "counts": [0, 48]}}
        ]
    })
}

fn parse(v: &Value) -> Result<CocoDataset, PerceptionError> {
    CocoDataset::from_json_str(&v.to_string(), "test.json")
}

fn error_of(v: &Value) -> String {
    match parse(v) {
        Ok(_) => panic!("accepted a malformed dataset: {v}"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn the_valid_dataset_parses() {
    let d = parse(&valid()).unwrap();
    assert_eq!(d.annotations.len(), 3);
    assert_eq!(d.categories[1].skeleton[3], [4, 5]);
    assert!(d.annotations[2].iscrowd);
}

#[test]
fn wrong_bbox_length_names_annotation_and_field() {
    let mut v = valid();
    v["annotations"][0]["bbox"] = json!([1, 2, 3]);
    assert_eq!(
        error_of(&v),
        r#"annotation 17: field "bbox": expected 4 numbers, got 3"#
    );
}

#[test]
fn missing_fields_are_named() {
    let mut v = valid();
    v["annotations"][1].as_object_mut().unwrap().remove("image_id");
    assert_eq!(error_of(&v), r#"annotation 18: field "image_id": missing"#);
    let mut v = valid();
    v["annotations"][0].as_object_mut().unwrap().remove("id");
    assert_eq!(error_of(&v), r#"annotations[0]: field "id": missing"#);
    let mut v = valid();
    v["images"][0].as_object_mut().unwrap().remove("height");
    assert_eq!(error_of(&v), r#"image 1: field "height": missing"#);
    let mut v = valid();
    v.as_object_mut().unwrap().remove("categories");
    assert_eq!(error_of(&v), r#"test.json: dataset: field "categories": missing"#);
}

#[test]
fn keypoint_count_must_match_the_category() {
    let mut v = valid();
    v["annotations"][1]["keypoints"] = json!([1, 1, 2, 2, 1, 2, 1, 2, 1, 3, 3, 0]);
    assert_eq!(
        error_of(&v),
        r#"annotation 18: field "keypoints": expected 15 numbers (5 keypoints of category "LND"), got 12"#
    );
    let mut v = valid();
    v["annotations"][1]["keypoints"] = json!([1, 1, 2, 2]);
    assert_eq!(
        error_of(&v),
        r#"annotation 18: field "keypoints": expected x, y, v triples, got 4 numbers"#
    );
}

#[test]
fn non_finite_numbers_are_rejected_where_they_are() {
    let text = valid()
        .to_string()
        .replace(r#""bbox":[1,1,3,2]"#, r#""bbox":[1,NaN,3,2]"#);
    let e = CocoDataset::from_json_str(&text, "t").unwrap_err().to_string();
    assert_eq!(e, r#"annotation 17: field "bbox": element 1: non-finite number NaN"#);
    let text = valid().to_string().replace(r#""area":16"#, r#""area":-Infinity"#);
    let e = CocoDataset::from_json_str(&text, "t").unwrap_err().to_string();
    assert_eq!(e, r#"annotation 18: field "area": non-finite number -Infinity"#);
}

#[test]
fn unknown_image_and_category_ids_are_rejected() {
    let mut v = valid();
    v["annotations"][0]["image_id"] = json!(7);
    assert_eq!(error_of(&v), r#"annotation 17: field "image_id": unknown image id 7"#);
    let mut v = valid();
    v["annotations"][2]["category_id"] = json!(3);
    assert_eq!(
        error_of(&v),
        r#"annotation 19: field "category_id": unknown category id 3"#
    );
}

#[test]
fn bad_rle_is_rejected() {
    let mut v = valid();
    v["annotations"][2]["segmentation"] = json!({"size": [6, 8], "counts": "0`0~"});
    let e = error_of(&v);
    assert!(
        e.starts_with(r#"annotation 19: field "segmentation": character '~'"#),
        "{e}"
    );
    let mut v = valid();
    v["annotations"][2]["segmentation"] = json!({"size": [6, 8], "counts": [0, 40]});
    assert_eq!(
        error_of(&v),
        r#"annotation 19: field "segmentation": run lengths add up to 40, but a 6x8 mask has 48 pixels"#
    );
    let mut v = valid();
    v["annotations"][2]["segmentation"] = json!({"size": [8, 6], "counts": [0, 48]});
    assert!(error_of(&v).contains("differs from image 1"));
    let mut v = valid();
    v["annotations"][0]["segmentation"] = json!([[1, 1, 4, 1]]);
    assert!(error_of(&v).contains("polygon 0: expected an even number (>= 6) of coordinates, got 4"));
}

#[test]
fn duplicates_and_non_json_are_rejected() {
    let mut v = valid();
    v["annotations"][1]["id"] = json!(17);
    assert_eq!(error_of(&v), r#"annotation 17: field "id": duplicate annotation id"#);
    let e = CocoDataset::from_json_str("{\"images\": [", "broken.json").unwrap_err();
    assert!(matches!(e, PerceptionError::Json { .. }));
    assert!(e.to_string().starts_with("broken.json: not valid JSON"));
}

#[test]
fn detections_are_checked_against_the_dataset() {
    let gt = parse(&valid()).unwrap();
    let ok = json!([{"image_id": 1, "category_id": 5, "score": 0.5, "bbox": [0, 0, 2, 2],
                     "keypoints": [0, 0, 1, 1, 1, 1, 2, 2, 1, 3, 3, 1, 4, 4, 1]}]);
    assert_eq!(parse_detections(&ok.to_string(), "dt", &gt).unwrap().len(), 1);
    let bad = |v: Value| parse_detections(&v.to_string(), "dt", &gt).unwrap_err().to_string();
    assert_eq!(
        bad(json!([{"image_id": 2, "category_id": 1, "score": 0.5, "bbox": [0, 0, 1, 1]}])),
        r#"detections[0]: field "image_id": unknown image id 2"#
    );
    assert_eq!(
        bad(json!([{"image_id": 1, "category_id": 9, "score": 0.5, "bbox": [0, 0, 1, 1]}])),
        r#"detections[0]: field "category_id": unknown category id 9"#
    );
    assert_eq!(
        bad(json!([{"image_id": 1, "category_id": 1, "bbox": [0, 0, 1, 1]}])),
        r#"detections[0]: field "score": missing"#
    );
    let text = r#"[{"image_id": 1, "category_id": 1, "score": Infinity, "bbox": [0, 0, 1, 1]}]"#;
    assert_eq!(
        parse_detections(text, "dt", &gt).unwrap_err().to_string(),
        r#"detections[0]: field "score": non-finite number Infinity"#
    );
    assert_eq!(
        bad(json!([{"image_id": 1, "category_id": 5, "score": 0.5, "keypoints": [0, 0, 1]}])),
        r#"detections[0]: field "keypoints": expected 15 numbers (5 keypoints of category "LND"), got 3"#
    );
}

#[test]
fn write_then_read_gives_the_same_dataset_and_detections() {
    let dir = std::env::temp_dir().join(format!("dissect-coco-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let data = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/coco/mixed");
    let gt = CocoDataset::read(data.join("gt.json")).unwrap();
    let dt = read_detections(data.join("dt_all.json"), &gt).unwrap();
    gt.write(dir.join("gt.json")).unwrap();
    write_detections(dir.join("dt.json"), &dt, &gt).unwrap();
    let gt2 = CocoDataset::read(dir.join("gt.json")).unwrap();
    assert_eq!(gt2, gt);
    assert_eq!(read_detections(dir.join("dt.json"), &gt2).unwrap(), dt);
    // No temporary files are left behind.
    let mut names: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(names, ["dt.json", "gt.json"]);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn absurd_polygon_coordinates_are_rejected() {
    let mut v = valid();
    v["annotations"][0]["segmentation"] = json!([[1, 1, 4e9, 1, 4, 3]]);
    assert_eq!(
        error_of(&v),
        r#"annotation 17: field "segmentation": polygon 0: coordinate 4000000000 is not finite or beyond +-1e6 pixels"#
    );
}
