//! Compares this crate with pycocotools on the fixtures of `scripts/make_coco_fixtures.py`
//! (see `tests/data/coco/README.md`): every summary statistic and every per-category AP must
//! agree within 1e-4, and rasterised polygons must agree pixel for pixel.

use std::path::{Path, PathBuf};

use perception::coco::{evaluate_summary, polygon, read_detections, CocoDataset, EvalParams, IouType};
use serde_json::Value;

const TOLERANCE: f64 = 1e-4;

fn data() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/coco")
}

fn load(name: &str) -> Value {
    let text = std::fs::read_to_string(data().join(name)).expect("fixture present");
    serde_json::from_str(&text).expect("fixture is JSON")
}

#[test]
fn polygons_rasterise_exactly_as_pycocotools() {
    let cases = load("polygons.json");
    let cases = cases.as_array().expect("a list");
    assert!(cases.len() > 50);
    for (i, c) in cases.iter().enumerate() {
        let h = c["height"].as_u64().unwrap() as u32;
        let w = c["width"].as_u64().unwrap() as u32;
        let polys: Vec<Vec<f64>> = serde_json::from_value(c["polygons"].clone()).unwrap();
        let rle = polygon::polygons_to_rle(&polys, h, w).unwrap();
        assert_eq!(
            rle.to_compressed(),
            c["counts"].as_str().unwrap(),
            "case {i}: {polys:?}"
        );
        assert_eq!(rle.area(), c["area"].as_u64().unwrap(), "case {i}");
        let bbox: [f64; 4] = serde_json::from_value(c["bbox"].clone()).unwrap();
        assert_eq!(rle.bbox(), bbox, "case {i}");
    }
}

#[test]
fn evaluation_matches_pycocotools_on_every_fixture() {
    let expected = load("expected.json");
    let cases = expected["cases"].as_array().expect("a list of cases");
    let mut seen = std::collections::BTreeSet::new();
    let mut failures = Vec::new();
    for case in cases {
        let fixture = case["fixture"].as_str().unwrap();
        let dt_name = case["dt"].as_str().unwrap();
        let iou_type: IouType = case["iou_type"].as_str().unwrap().parse().unwrap();
        seen.insert(iou_type.name());
        let gt = CocoDataset::read(data().join(fixture).join("gt.json")).unwrap();
        let dt = read_detections(data().join(fixture).join(dt_name), &gt).unwrap();
        let mut params = EvalParams::new(iou_type);
        if let Some(s) = case["kpt_sigmas"].as_array() {
            params = params.with_keypoint_sigmas(s.iter().map(|x| x.as_f64().unwrap()).collect());
        }
        let summary = evaluate_summary(&gt, &dt, &params).unwrap();
        let label = format!("{fixture}/{dt_name} {}", iou_type.name());

        let want: Vec<f64> = serde_json::from_value(case["stats"].clone()).unwrap();
        let got = summary.values();
        assert_eq!(got.len(), want.len(), "{label}: number of statistics");
        for (i, (g, w)) in got.iter().zip(&want).enumerate() {
            if (g - w).abs() > TOLERANCE {
                failures.push(format!("{label}: stat {i}: got {g}, pycocotools {w}"));
            }
        }
        let want_cats: Vec<(i64, f64)> = serde_json::from_value(case["per_category"].clone()).unwrap();
        assert_eq!(summary.per_category.len(), want_cats.len(), "{label}: categories");
        for (c, (id, ap)) in summary.per_category.iter().zip(&want_cats) {
            assert_eq!(c.category_id, *id, "{label}: category order");
            if (c.ap - ap).abs() > TOLERANCE {
                failures.push(format!(
                    "{label}: category {} AP: got {}, pycocotools {ap}",
                    c.name, c.ap
                ));
            }
        }
    }
    assert!(
        failures.is_empty(),
        "{} mismatches:\n{}",
        failures.len(),
        failures.join("\n")
    );
    assert_eq!(seen.len(), 3, "fixtures cover bbox, segm and keypoints");
}
