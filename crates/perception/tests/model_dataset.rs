//! Training data read from COCO datasets on disk: what is read, and the errors a malformed
//! dataset gets (each naming the item and field to fix).

use std::path::{Path, PathBuf};

use perception::model::sample::load_dataset;

fn write_png(path: &Path, w: usize, h: usize) {
    let img = imaging::RgbImage::from_fn(w, h, |x, y| [(x % 256) as u8, (y % 256) as u8, 90]);
    imaging::write_png(path, &img).unwrap();
}

fn dataset(name: &str, annotations: &str, categories: &str, images: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("dissect-ds-{name}-{}", std::process::id()));
    std::fs::create_dir_all(dir.join("images")).unwrap();
    write_png(&dir.join("images/a.png"), 64, 48);
    let json = format!(r#"{{"images": {images}, "categories": {categories}, "annotations": {annotations}}}"#);
    std::fs::write(dir.join("annotations.json"), json).unwrap();
    dir
}

const IMAGES: &str = r#"[{"id": 1, "width": 64, "height": 48, "file_name": "a.png"}]"#;
const CATEGORIES: &str = r#"[{"id": 3, "name": "pig_liver"},
    {"id": 7, "name": "PCH", "keypoints": ["TipLeft","TipRight","TipCenter","Edge","Head"], "skeleton": []}]"#;

#[test]
fn a_good_dataset_gives_classes_and_keypoints() {
    let anns = r#"[{"id": 1, "image_id": 1, "category_id": 3, "bbox": [0,0,64,48], "area": 3072,
                    "segmentation": [[0,0,64,0,64,48,0,48]]},
                   {"id": 2, "image_id": 1, "category_id": 7, "bbox": [10,10,20,10], "area": 200,
                    "segmentation": [[10,10,30,10,30,20,10,20]],
                    "keypoints": [12,12,2, 14,12,2, 20,15,1, 25,15,2, 0,0,0], "num_keypoints": 4}]"#;
    let dir = dataset("good", anns, CATEGORIES, IMAGES);
    let (gt, samples) = load_dataset(&dir, [32, 16]).unwrap();
    assert_eq!(gt.images.len(), 1);
    let s = &samples[0];
    assert_eq!(s.full_size, [64, 48]);
    assert_eq!(s.rgb.len(), 32 * 16 * 3);
    assert_eq!(s.classes[15 * 64 + 15], 7, "the instrument is painted over the tissue");
    assert_eq!(s.classes[40 * 64 + 50], 3);
    assert_eq!(s.instruments.len(), 1);
    assert_eq!(s.instruments[0].class, 7);
    assert_eq!(s.instruments[0].bbox, [10.0, 10.0, 20.0, 10.0]);
    assert_eq!(s.instruments[0].keypoints[2].v, 1.0);
    assert_eq!(
        s.full_rgb.len(),
        64 * 48 * 3,
        "full resolution kept for the instrument stage"
    );
    std::fs::remove_dir_all(dir).ok();

    // Without a box the instrument's box comes from its mask.
    let unboxed = r#"[{"id": 2, "image_id": 1, "category_id": 7, "area": 200,
                       "segmentation": [[12,11,30,11,30,20,12,20]],
                       "keypoints": [12,12,2, 14,12,2, 20,15,1, 25,15,2, 0,0,0], "num_keypoints": 4}]"#;
    let dir = dataset("unboxed", unboxed, CATEGORIES, IMAGES);
    let (_, samples) = load_dataset(&dir, [32, 16]).unwrap();
    assert_eq!(samples[0].instruments[0].bbox, [12.0, 11.0, 18.0, 9.0]);
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn malformed_datasets_are_named() {
    let liver = r#"[{"id": 1, "image_id": 1, "category_id": 3, "bbox": [0,0,64,48], "area": 3072,
                     "segmentation": [[0,0,64,0,64,48,0,48]]}]"#;
    // A category the model does not know.
    let dir = dataset("cat", "[]", r#"[{"id": 9, "name": "kidney"}]"#, IMAGES);
    let e = load_dataset(&dir, [32, 16]).unwrap_err().to_string();
    assert!(e.contains("category 9") && e.contains("kidney"), "{e}");
    std::fs::remove_dir_all(dir).ok();
    // No file name.
    let dir = dataset("nofile", liver, CATEGORIES, r#"[{"id": 1, "width": 64, "height": 48}]"#);
    let e = load_dataset(&dir, [32, 16]).unwrap_err().to_string();
    assert!(e.contains("image 1") && e.contains("file_name"), "{e}");
    std::fs::remove_dir_all(dir).ok();
    // Size disagreeing with the file.
    let dir = dataset(
        "size",
        liver,
        CATEGORIES,
        r#"[{"id": 1, "width": 60, "height": 48, "file_name": "a.png"}]"#,
    );
    let e = load_dataset(&dir, [32, 16]).unwrap_err().to_string();
    assert!(e.contains("a.png") && e.contains("64x48") && e.contains("60x48"), "{e}");
    std::fs::remove_dir_all(dir).ok();
    // A missing image file.
    let dir = dataset(
        "gone",
        liver,
        CATEGORIES,
        r#"[{"id": 1, "width": 64, "height": 48, "file_name": "b.png"}]"#,
    );
    let e = load_dataset(&dir, [32, 16]).unwrap_err().to_string();
    assert!(e.contains("b.png"), "{e}");
    std::fs::remove_dir_all(dir).ok();
    // An instrument without keypoints.
    let anns = r#"[{"id": 5, "image_id": 1, "category_id": 7, "bbox": [10,10,20,10], "area": 200,
                    "segmentation": [[10,10,30,10,30,20,10,20]]}]"#;
    let dir = dataset("kps", anns, CATEGORIES, IMAGES);
    let e = load_dataset(&dir, [32, 16]).unwrap_err().to_string();
    assert!(e.contains("annotation 5") && e.contains("keypoints"), "{e}");
    std::fs::remove_dir_all(dir).ok();
    // No annotations.json at all.
    let e = load_dataset(Path::new("/nonexistent/dissect"), [32, 16])
        .unwrap_err()
        .to_string();
    assert!(e.contains("annotations.json"), "{e}");
}
