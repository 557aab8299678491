//! OpenCV FileStorage YAML camera files and ROS camera_info output.

use std::path::Path;

use calibration::camera::io::{camera_info_yaml, parse_opencv_yaml, read_opencv_yaml};
use calibration::camera::{CameraError, CameraModel};

/// `tutorial_camera_params.yml` from OpenCV's aruco tutorial (Apache-2.0, OpenCV
/// contributors; shared/data/aruco in this project).
const TUTORIAL: &str = "%YAML:1.0
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 628.158, 0., 324.099,
       0., 628.156, 260.908,
       0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 5
   cols: 1
   dt: d
   data: [ 0.0995485, -0.206384,
       0.00754589, 0.00336531, 0 ]
";

#[test]
fn reads_opencv_tutorial_camera() {
    let cam = parse_opencv_yaml(TUTORIAL, Path::new("tutorial_camera_params.yml")).unwrap();
    assert_eq!(cam.camera_matrix[(0, 0)], 628.158);
    assert_eq!(cam.camera_matrix[(1, 2)], 260.908);
    assert_eq!(cam.distortion, [0.0995485, -0.206384, 0.00754589, 0.00336531, 0.0]);
    assert_eq!(cam.image_size, None);
    let model = cam.to_model((640, 480));
    assert_eq!((model.width, model.height, model.fy), (640, 480, 628.156));
    // The shared copy, when this checkout has it.
    let shared = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/aruco/tutorial_camera_params.yml");
    if shared.exists() {
        assert_eq!(read_opencv_yaml(&shared).unwrap(), cam);
    }
}

#[test]
fn reads_image_size_and_four_coefficients() {
    let text = "%YAML:1.0\n---\nimage_width: 1280\nimage_height: 1024\ncamera_matrix: !!opencv-matrix\n  rows: 3\n  cols: 3\n  dt: d\n  data: [ 1000., 0., 640., 0., 1001., 512., 0., 0., 1. ]\ndistortion_coefficients: !!opencv-matrix\n  rows: 1\n  cols: 4\n  dt: d\n  data: [ -0.1, 0.01, 0.001, 0.002 ]\n";
    let cam = parse_opencv_yaml(text, Path::new("x.yml")).unwrap();
    assert_eq!(cam.image_size, Some((1280, 1024)));
    assert_eq!(cam.distortion, [-0.1, 0.01, 0.001, 0.002, 0.0]);
}

#[test]
fn rejects_malformed_opencv_files() {
    let p = Path::new("broken.yml");
    let cases = [
        (TUTORIAL.replace("%YAML:1.0\n", ""), "(file)"),
        (TUTORIAL.replace("628.158", "abc"), "camera_matrix"),
        (TUTORIAL.replace("rows: 5", "rows: 4"), "distortion_coefficients"),
        (TUTORIAL.replace("0., 0., 1. ]", "0., 0., 1."), "camera_matrix"),
        (TUTORIAL.replace("camera_matrix", "K"), "camera_matrix"),
        (TUTORIAL.replace("628.158", "-628.158"), "camera_matrix"),
        (
            TUTORIAL.replace("rows: 3\n   cols: 3", "rows: 2\n   cols: 3"),
            "camera_matrix",
        ),
    ];
    for (text, field) in cases {
        match parse_opencv_yaml(&text, p) {
            Err(e @ CameraError::Parse { .. }) => {
                let msg = e.to_string();
                assert!(msg.contains("broken.yml") && msg.contains(field), "{msg}");
            }
            other => panic!("expected a parse error naming {field}, got {other:?}"),
        }
    }
    assert!(matches!(
        read_opencv_yaml(Path::new("/nonexistent/cam.yml")),
        Err(CameraError::Io { .. })
    ));
}

#[test]
fn camera_info_has_the_ros_layout() {
    let mut cam = CameraModel::pinhole(640, 480, 500.0, 501.0, 320.0, 240.0);
    cam.distortion = [-0.2, 0.05, 0.001, 0.0, 0.0];
    let r = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let p = [
        [510.0, 0.0, 330.0, -1700.0],
        [0.0, 510.0, 242.0, 0.0],
        [0.0, 0.0, 1.0, 0.0],
    ];
    let y = camera_info_yaml("right", &cam, &r, &p);
    for key in [
        "image_width: 640",
        "image_height: 480",
        "camera_name: right",
        "camera_matrix:",
        "distortion_model: plumb_bob",
        "distortion_coefficients:",
        "rectification_matrix:",
        "projection_matrix:",
        "  cols: 4",
    ] {
        assert!(y.contains(key), "{key} missing in\n{y}");
    }
    let proj = y
        .lines()
        .skip_while(|l| !l.starts_with("projection_matrix"))
        .nth(3)
        .unwrap();
    assert!(proj.contains("-1.7") && proj.contains("e3"), "{proj}");
}

#[test]
fn one_reader_serves_the_calibration_and_the_marker_camera() {
    use calibration::aruco::MarkerCamera;
    use calibration::camera::parse_camera_yaml;
    let p = Path::new("tutorial_camera_params.yml");
    let file = parse_camera_yaml(TUTORIAL, p).unwrap();
    assert_eq!(file.distortion, vec![0.0995485, -0.206384, 0.00754589, 0.00336531, 0.0]);
    let model = parse_opencv_yaml(TUTORIAL, p).unwrap();
    let marker = MarkerCamera::from_opencv_yaml(TUTORIAL, "tutorial_camera_params.yml").unwrap();
    assert_eq!(model.camera_matrix, file.camera_matrix);
    assert_eq!(
        (marker.fx, marker.cy),
        (file.camera_matrix[(0, 0)], file.camera_matrix[(1, 2)])
    );
    assert_eq!(marker.distortion[..5], model.distortion);
    // Our own ROS camera_info output reads back through the same reader, size included.
    let mut cam = CameraModel::pinhole(640, 480, 500.0, 501.0, 320.0, 240.0);
    cam.distortion = [-0.2, 0.05, 0.001, -0.002, 0.01];
    let eye = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let proj = [[510.0, 0.0, 330.0, 0.0], [0.0, 510.0, 242.0, 0.0], [0.0, 0.0, 1.0, 0.0]];
    let yaml = camera_info_yaml("left", &cam, &eye, &proj);
    let back = parse_opencv_yaml(&yaml, Path::new("left.yaml")).unwrap();
    assert_eq!(back.to_model((1, 1)), cam);
    let marker = MarkerCamera::from_opencv_yaml(&yaml, "left.yaml").unwrap();
    assert_eq!(marker.distortion[..5], cam.distortion);
    // Rational coefficients: the marker camera takes them, the five-coefficient model refuses.
    let rational = TUTORIAL
        .replace("rows: 5", "rows: 8")
        .replace("0.00336531, 0 ]", "0.00336531, 0, 0.01, 0, 0 ]");
    assert_eq!(
        MarkerCamera::from_opencv_yaml(&rational, "r.yml").unwrap().distortion[5],
        0.01
    );
    let e = parse_opencv_yaml(&rational, Path::new("r.yml"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("beyond k3"), "{e}");
}
