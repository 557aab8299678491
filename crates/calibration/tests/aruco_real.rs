//! Detection and pose on the real OpenCV tutorial photo.

use std::path::PathBuf;

use calibration::aruco::{
    detect_markers, estimate_poses, load_gray_image, marker_records, DetectorParams, Dictionary, MarkerCamera,
};

fn data(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/aruco")
        .join(name)
}

#[test]
fn finds_the_six_markers_of_the_tutorial_photo() {
    let img = load_gray_image(&data("singlemarkersoriginal.jpg")).unwrap();
    let dict = Dictionary::from_json_file(&data("dictionaries.json"), "DICT_6X6_250").unwrap();
    let t = std::time::Instant::now();
    let found = detect_markers(&img, &dict, &DetectorParams::default()).unwrap();
    eprintln!("detect: {:.1} ms", t.elapsed().as_secs_f64() * 1e3);
    for d in &found {
        eprintln!("{} {:?} hamming {}", d.id, d.corners, d.hamming);
    }
    let ids: Vec<usize> = found.iter().map(|d| d.id).collect();
    assert_eq!(ids, vec![23, 40, 62, 98, 124, 203]);
    let cam = MarkerCamera::from_opencv_yaml_file(&data("tutorial_camera_params.yml")).unwrap();
    let poses = estimate_poses(&found, 0.05, &cam).unwrap();
    for p in &poses {
        eprintln!("{} t {:?} rms {:.3}", p.id, p.g_cm.translation.as_slice(), p.rms_px);
    }
    let json = serde_json::to_string(&marker_records(&found, Some((&cam, 0.05))).unwrap()).unwrap();
    eprintln!("{}", &json[..300.min(json.len())]);
}
