//! Detection and pose on the real OpenCV tutorial photo.

use std::path::PathBuf;

use calibration::aruco::{
    detect_markers, detect_records, estimate_poses, marker_records, DetectorParams, Dictionary, MarkerCamera,
};

fn data(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/aruco")
        .join(name)
}

/// Corners measured by this detector when it was written (rounded to 0.1 px); the contour
/// corners before refinement agree with them within about a pixel.
const EXPECTED: [(usize, [[f64; 2]; 4]); 6] = [
    (23, [[297.8, 184.9], [334.3, 185.8], [335.6, 211.7], [296.7, 211.6]]),
    (40, [[359.0, 309.3], [404.5, 309.6], [409.9, 350.8], [361.6, 350.6]]),
    (62, [[233.2, 273.4], [189.5, 273.3], [196.0, 240.1], [237.6, 240.8]]),
    (98, [[426.8, 254.5], [468.8, 255.9], [477.5, 289.7], [433.3, 288.3]]),
    (124, [[425.4, 162.7], [430.3, 186.6], [393.1, 186.0], [389.8, 161.9]]),
    (203, [[195.2, 154.3], [230.8, 155.0], [226.8, 178.8], [189.5, 178.5]]),
];

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

#[test]
fn finds_the_six_markers_of_the_tutorial_photo() {
    let img = imaging::read_gray(data("singlemarkersoriginal.jpg")).unwrap();
    let dict = Dictionary::from_json_file(&data("dictionaries.json"), "DICT_6X6_250").unwrap();
    let t = std::time::Instant::now();
    let found = detect_markers(&img, &dict, &DetectorParams::default()).unwrap();
    eprintln!("detect 640x480: {:.1} ms", t.elapsed().as_secs_f64() * 1e3);
    let ids: Vec<usize> = found.iter().map(|d| d.id).collect();
    assert_eq!(ids, vec![23, 40, 62, 98, 124, 203]);
    let raw = detect_markers(
        &img,
        &dict,
        &DetectorParams {
            refine_corners: false,
            ..DetectorParams::default()
        },
    )
    .unwrap();
    assert_eq!(raw.iter().map(|d| d.id).collect::<Vec<_>>(), ids);
    for ((det, raw), (id, expected)) in found.iter().zip(&raw).zip(EXPECTED) {
        assert_eq!(det.id, id);
        assert_eq!(det.hamming, 0, "marker {id}");
        for (i, &c) in det.corners.iter().enumerate() {
            assert!(
                dist(c, expected[i]) < 1.0,
                "marker {id} corner {i}: {c:?} vs {:?}",
                expected[i]
            );
            // The contour corner lies on the outermost dark pixels, up to ~1.5 px inside.
            assert!(
                dist(c, raw.corners[i]) < 1.5,
                "marker {id} corner {i}: refined {c:?}, contour {:?}",
                raw.corners[i]
            );
        }
        // A convex quad, clockwise on screen, with sides of similar length.
        let c = det.corners;
        let sides: Vec<f64> = (0..4).map(|i| dist(c[i], c[(i + 1) % 4])).collect();
        for i in 0..4 {
            let (a, b, d) = (c[i], c[(i + 1) % 4], c[(i + 2) % 4]);
            let cross = (b[0] - a[0]) * (d[1] - b[1]) - (b[1] - a[1]) * (d[0] - b[0]);
            assert!(cross > 0.0, "marker {id}: not clockwise at corner {}", (i + 1) % 4);
        }
        let (lo, hi) = sides.iter().fold((f64::MAX, 0f64), |(l, h), s| (l.min(*s), h.max(*s)));
        assert!(lo > 20.0 && hi / lo < 2.0, "marker {id}: sides {sides:?}");
    }
    // Poses with the photo's camera: in front of the camera, facing it, corners reprojected
    // well within a pixel.
    let cam = MarkerCamera::from_opencv_yaml_file(&data("tutorial_camera_params.yml")).unwrap();
    let poses = estimate_poses(&found, 0.05, &cam).unwrap();
    for p in &poses {
        let z_axis = p.g_cm.rotation.column(2);
        eprintln!(
            "marker {}: position {:?}, rms {:.3} px",
            p.id,
            p.g_cm.translation.as_slice(),
            p.rms_px
        );
        assert!(
            p.g_cm.translation.z > 0.3 && p.g_cm.translation.z < 2.0,
            "marker {}",
            p.id
        );
        assert!(z_axis.dot(&p.g_cm.translation) < 0.0, "marker {} faces away", p.id);
        assert!(p.rms_px < 0.5, "marker {}: rms {}", p.id, p.rms_px);
    }
    // The markers lie on one flat sheet: their normals agree and their centres lie in the plane
    // of the first marker.
    let n0 = poses[0].g_cm.rotation.column(2).into_owned();
    let mut worst_angle = 0f64;
    let mut worst_off_plane = 0f64;
    for p in &poses[1..] {
        let n = p.g_cm.rotation.column(2).into_owned();
        worst_angle = worst_angle.max(n.angle(&n0));
        worst_off_plane = worst_off_plane.max((p.g_cm.translation - poses[0].g_cm.translation).dot(&n0).abs());
    }
    eprintln!(
        "normals within {:.2} deg, centres within {:.4} of one plane",
        worst_angle.to_degrees(),
        worst_off_plane
    );
    assert!(worst_angle < 8f64.to_radians() && worst_off_plane < 0.05);
    // The JSON contract of `dissect markers detect --json`.
    let json = serde_json::to_value(marker_records(&found, Some((&cam, 0.05))).unwrap()).unwrap();
    let first = &json[0];
    assert_eq!(first["id"], 23);
    assert_eq!(first["corners"].as_array().unwrap().len(), 4);
    assert_eq!(first["pose"]["rotation"].as_array().unwrap().len(), 3);
    assert_eq!(first["pose"]["position"].as_array().unwrap().len(), 3);
    let no_pose = serde_json::to_value(marker_records(&found, None).unwrap()).unwrap();
    assert!(no_pose[0].get("pose").is_none());
    // With the camera the refinement follows the (mild) distortion: the same markers, corners
    // within a fraction of a pixel of the plain ones.
    let records = detect_records(&img, &dict, &DetectorParams::default(), Some((&cam, 0.05))).unwrap();
    assert_eq!(records.iter().map(|r| r.id).collect::<Vec<_>>(), ids);
    for (r, d) in records.iter().zip(&found) {
        for i in 0..4 {
            assert!(
                dist(r.corners[i], d.corners[i]) < 0.3,
                "marker {}: {:?} vs {:?}",
                r.id,
                r.corners,
                d.corners
            );
        }
        assert!(r.pose.is_some());
    }
    let e = detect_records(&img, &dict, &DetectorParams::default(), Some((&cam, -1.0))).unwrap_err();
    assert!(e.to_string().contains("marker_length"));
}

#[test]
fn other_dictionaries_find_nothing_on_the_sheet() {
    let img = imaging::read_gray(data("singlemarkersoriginal.jpg")).unwrap();
    for name in ["DICT_4X4_50", "DICT_5X5_250", "DICT_APRILTAG_36h11"] {
        let dict = Dictionary::builtin(name).unwrap();
        let found = detect_markers(&img, &dict, &DetectorParams::default()).unwrap();
        eprintln!(
            "{name}: {:?}",
            found.iter().map(|d| (d.id, d.center())).collect::<Vec<_>>()
        );
        // The pictograms printed on the box behind the sheet (y < 100 px) are black squares with
        // blocky white shapes; one of them reads as a 4x4 code. Nothing on the sheet may match.
        assert!(found.iter().all(|d| d.center()[1] < 100.0), "{name}: {found:?}");
    }
}
