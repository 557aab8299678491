//! Malformed inputs are rejected with errors that name what is wrong.

use std::path::Path;

use calibration::aruco::{
    detect_markers, estimate_marker_pose, marker_image, DetectorParams, Dictionary, MarkerCamera, MarkerError,
    BUILTIN_DICTIONARIES_JSON,
};

#[test]
fn unknown_dictionary_lists_the_known_ones() {
    let e = Dictionary::builtin("DICT_7X7_1000").unwrap_err();
    let msg = e.to_string();
    assert!(matches!(e, MarkerError::UnknownDictionary { .. }));
    assert!(
        msg.contains("DICT_7X7_1000") && msg.contains("DICT_6X6_250") && msg.contains("DICT_APRILTAG_36h11"),
        "{msg}"
    );
    let names = Dictionary::names_in(BUILTIN_DICTIONARIES_JSON).unwrap();
    assert_eq!(
        names,
        ["DICT_4X4_50", "DICT_5X5_250", "DICT_6X6_250", "DICT_APRILTAG_36h11"]
    );
}

#[test]
fn malformed_dictionary_files_are_rejected() {
    assert!(matches!(
        Dictionary::from_json("{", "X").unwrap_err(),
        MarkerError::DictionaryJson(_)
    ));
    let bad_code = r#"{"dictionaries":{"D":{"marker_size":2,"max_correction_bits":0,"codes":["0101","01x1"]}}}"#;
    let msg = Dictionary::from_json(bad_code, "D").unwrap_err().to_string();
    assert!(msg.contains("D.codes[1]"), "{msg}");
    let short = r#"{"dictionaries":{"D":{"marker_size":3,"max_correction_bits":0,"codes":["0101"]}}}"#;
    assert!(Dictionary::from_json(short, "D")
        .unwrap_err()
        .to_string()
        .contains("D.codes[0]"));
    let size = r#"{"dictionaries":{"D":{"marker_size":9,"max_correction_bits":0,"codes":[]}}}"#;
    assert!(Dictionary::from_json(size, "D")
        .unwrap_err()
        .to_string()
        .contains("D.marker_size"));
    let capacity = r#"{"dictionaries":{"D":{"marker_size":3,"max_correction_bits":5,"codes":["010101010"]}}}"#;
    assert!(Dictionary::from_json(capacity, "D")
        .unwrap_err()
        .to_string()
        .contains("D.max_correction_bits"));
    let e = Dictionary::from_json_file(Path::new("/nonexistent/dicts.json"), "D").unwrap_err();
    assert!(e.to_string().contains("/nonexistent/dicts.json"), "{e}");
    let dict = Dictionary::builtin("DICT_4X4_50").unwrap();
    assert!(matches!(
        dict.code(50).unwrap_err(),
        MarkerError::UnknownId { id: 50, count: 50, .. }
    ));
    assert!(marker_image(&dict, 99, 10, 1).is_err());
}

#[test]
fn malformed_images_are_rejected() {
    // Files come in through imaging's reader; its errors name the file.
    let dir = std::env::temp_dir().join(format!("dissect-aruco-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let junk = dir.join("junk.png");
    std::fs::write(&junk, b"not an image at all").unwrap();
    let e = MarkerError::from(imaging::read_gray(&junk).unwrap_err());
    assert!(
        matches!(e, MarkerError::Image(_)) && e.to_string().contains("junk.png"),
        "{e}"
    );
    // A truncated JPEG.
    let jpg = std::fs::read(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/aruco/singlemarkersoriginal.jpg"
    ))
    .unwrap();
    let cut = dir.join("cut.jpg");
    std::fs::write(&cut, &jpg[..200]).unwrap();
    assert!(imaging::read_gray(&cut).is_err());
    std::fs::remove_dir_all(&dir).ok();
    let e = MarkerError::from(imaging::read_gray(Path::new("/nonexistent/img.png")).unwrap_err());
    assert!(
        matches!(e, MarkerError::Image(imaging::ImageError::Io { .. }))
            && e.to_string().contains("/nonexistent/img.png")
    );
    let dict = Dictionary::builtin("DICT_6X6_250").unwrap();
    let tiny = imaging::GrayImage::filled(4, 100, 0);
    let e = detect_markers(&tiny, &dict, &DetectorParams::default()).unwrap_err();
    assert!(e.to_string().contains("4x100"), "{e}");
    let empty = imaging::GrayImage::filled(0, 0, 0);
    assert!(detect_markers(&empty, &dict, &DetectorParams::default()).is_err());
}

#[test]
fn bad_parameters_are_rejected() {
    let dict = Dictionary::builtin("DICT_6X6_250").unwrap();
    let img = imaging::GrayImage::filled(64, 64, 200);
    let cases: Vec<(DetectorParams, &str)> = vec![
        (
            DetectorParams {
                threshold_constant: f64::NAN,
                ..Default::default()
            },
            "threshold_constant",
        ),
        (
            DetectorParams {
                threshold_window_min: 1,
                ..Default::default()
            },
            "threshold_window_min",
        ),
        (
            DetectorParams {
                threshold_window_step: 0,
                ..Default::default()
            },
            "threshold_window_step",
        ),
        (
            DetectorParams {
                error_correction_rate: 1.5,
                ..Default::default()
            },
            "error_correction_rate",
        ),
        (
            DetectorParams {
                max_perimeter_rate: 0.01,
                ..Default::default()
            },
            "max_perimeter_rate",
        ),
        (
            DetectorParams {
                cell_margin_rate: -0.1,
                ..Default::default()
            },
            "cell_margin_rate",
        ),
    ];
    for (p, name) in cases {
        let e = detect_markers(&img, &dict, &p).unwrap_err();
        assert!(
            matches!(e, MarkerError::BadParameter { .. }) && e.to_string().contains(name),
            "{e}"
        );
    }
    let cam = MarkerCamera::pinhole(500.0, 500.0, 320.0, 240.0);
    let corners = [[100.0, 100.0], [200.0, 100.0], [200.0, 200.0], [100.0, 200.0]];
    for len in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        let e = estimate_marker_pose(&corners, len, &cam).unwrap_err();
        assert!(e.to_string().contains("marker_length"), "{e}");
    }
    let nan_corner = [[f64::NAN, 100.0], [200.0, 100.0], [200.0, 200.0], [100.0, 200.0]];
    assert!(estimate_marker_pose(&nan_corner, 0.05, &cam)
        .unwrap_err()
        .to_string()
        .contains("corners[0]"));
    let bad_cam = MarkerCamera::pinhole(-500.0, 500.0, 320.0, 240.0);
    assert!(estimate_marker_pose(&corners, 0.05, &bad_cam)
        .unwrap_err()
        .to_string()
        .contains("fx"));
    // Collinear corners.
    let line = [[100.0, 100.0], [150.0, 100.0], [200.0, 100.0], [250.0, 100.0]];
    assert!(estimate_marker_pose(&line, 0.05, &cam).is_err());
}

#[test]
fn camera_files() {
    let text = include_str!("data/aruco/tutorial_camera_params.yml");
    let cam = MarkerCamera::from_opencv_yaml(text, "cam.yml").unwrap();
    assert_eq!((cam.fx, cam.fy, cam.cx, cam.cy), (628.158, 628.156, 324.099, 260.908));
    assert_eq!(cam.distortion[..5], [0.0995485, -0.206384, 0.00754589, 0.00336531, 0.0]);
    // Undistortion inverts distortion.
    for px in [[10.0, 20.0], [324.0, 260.0], [630.0, 470.0]] {
        let n = cam.undistort(px);
        let back = cam.project(&nalgebra::Vector3::new(n[0], n[1], 1.0));
        assert!(
            (back[0] - px[0]).abs() < 1e-6 && (back[1] - px[1]).abs() < 1e-6,
            "{back:?} vs {px:?}"
        );
    }
    let ros = "image_width: 640\nimage_height: 480\ncamera_name: left\ncamera_matrix:\n  rows: 3\n  cols: 3\n  data: [500.0, 0.0, 320.0, 0.0, 501.0, 240.0, 0.0, 0.0, 1.0]\ndistortion_model: plumb_bob\ndistortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [0.1, -0.2, 0.001, 0.002, 0.0]\nrectification_matrix:\n  rows: 3\n  cols: 3\n  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]\n";
    let cam = MarkerCamera::from_opencv_yaml(ros, "ros.yaml").unwrap();
    assert_eq!(
        (cam.fx, cam.fy, cam.cx, cam.cy, cam.distortion[1]),
        (500.0, 501.0, 320.0, 240.0, -0.2)
    );
    let missing = "%YAML:1.0\ndistortion_coefficients: !!opencv-matrix\n   rows: 1\n   cols: 4\n   dt: d\n   data: [0, 0, 0, 0]\n";
    let e = MarkerCamera::from_opencv_yaml(missing, "m.yml")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("m.yml") && e.contains("camera_matrix") && e.contains("missing"),
        "{e}"
    );
    let count = text.replace("0., 0., 1. ]", "0., 0. ]");
    let e = MarkerCamera::from_opencv_yaml(&count, "c.yml").unwrap_err().to_string();
    assert!(
        e.contains("camera_matrix.data") && e.contains("8 values for 3x3"),
        "{e}"
    );
    let word = text.replace("628.158", "six");
    let e = MarkerCamera::from_opencv_yaml(&word, "w.yml").unwrap_err().to_string();
    assert!(e.contains("camera_matrix.data"), "{e}");
    let dist = text
        .replace("rows: 5", "rows: 3")
        .replace("0.00754589, 0.00336531, 0 ]", "0.0075 ]");
    let e = MarkerCamera::from_opencv_yaml(&dist, "d.yml").unwrap_err().to_string();
    assert!(e.contains("distortion_coefficients"), "{e}");
    let e = MarkerCamera::from_opencv_yaml_file(Path::new("/nonexistent/cam.yml"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("/nonexistent/cam.yml"));
}
