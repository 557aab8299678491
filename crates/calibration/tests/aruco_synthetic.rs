//! Markers rendered with a known pose: id, corner order and accuracy, pose, error correction.

use calibration::aruco::{
    detect_markers, detect_markers_with_camera, draw_marker, estimate_marker_pose, estimate_marker_pose_solutions,
    marker_corners_in_marker, DetectorParams, Dictionary, MarkerCamera,
};
use geometry::{rotation_angle_between, so3_exp, Pose};
use imaging::GrayImage;
use nalgebra::{Matrix3, Vector3};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};

const W: u32 = 640;
const H: u32 = 480;

fn camera() -> MarkerCamera {
    MarkerCamera::pinhole(600.0, 600.0, 319.5, 239.5)
}

/// Homography from the marker's unit square (u right, v down, (0,0) = corner 0) to pixels.
fn image_from_marker(cam: &MarkerCamera, g_cm: &Pose, length: f64) -> Matrix3<f64> {
    let k = Matrix3::new(cam.fx, 0.0, cam.cx, 0.0, cam.fy, cam.cy, 0.0, 0.0, 1.0);
    let r = g_cm.rotation;
    let m = Matrix3::from_columns(&[r.column(0).into_owned(), r.column(1).into_owned(), g_cm.translation]);
    let a = Matrix3::new(length, 0.0, -length / 2.0, 0.0, -length, length / 2.0, 0.0, 0.0, 1.0);
    k * m * a
}

/// A blank `W x H` image of grey `v`.
fn blank(v: u8) -> GrayImage {
    GrayImage::filled(W as usize, H as usize, v)
}

/// The `image` crate's copy, for its blur and rotation.
fn to_image_crate(img: &GrayImage) -> image::GrayImage {
    image::GrayImage::from_raw(img.width() as u32, img.height() as u32, img.data().to_vec()).unwrap()
}

fn from_image_crate(img: image::GrayImage) -> GrayImage {
    GrayImage::new(img.width() as usize, img.height() as usize, img.into_raw()).unwrap()
}

fn blur_and_noise(img: &GrayImage, sigma: f32, noise: f64, seed: u64) -> GrayImage {
    let mut out = if sigma > 0.0 {
        from_image_crate(image::imageops::blur(&to_image_crate(img), sigma))
    } else {
        img.clone()
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let n = Normal::new(0.0, noise).unwrap();
    for p in out.data_mut() {
        *p = (f64::from(*p) + n.sample(&mut rng)).round().clamp(0.0, 255.0) as u8;
    }
    out
}

fn truth_corners(cam: &MarkerCamera, g_cm: &Pose, length: f64) -> [[f64; 2]; 4] {
    let obj = marker_corners_in_marker(length);
    let mut c = [[0.0; 2]; 4];
    for i in 0..4 {
        c[i] = cam.project(&g_cm.transform_point(&obj[i]));
    }
    c
}

fn facing_pose(rx: f64, ry: f64, rz: f64, t: Vector3<f64>) -> Pose {
    // Marker facing the camera (z_m towards -z_c), then tilted.
    let facing = Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0);
    let r = so3_exp(&Vector3::new(rx, 0.0, 0.0))
        * so3_exp(&Vector3::new(0.0, ry, 0.0))
        * facing
        * so3_exp(&Vector3::new(0.0, 0.0, rz));
    Pose::new(r, t)
}

struct Case {
    dict: &'static str,
    id: usize,
    pose: Pose,
}

#[test]
fn rendered_markers_give_id_corners_and_pose() {
    let cam = camera();
    let length = 0.05;
    let cases = [
        Case {
            dict: "DICT_6X6_250",
            id: 23,
            pose: facing_pose(0.3, -0.2, 0.0, Vector3::new(0.01, -0.02, 0.30)),
        },
        Case {
            dict: "DICT_6X6_250",
            id: 124,
            pose: facing_pose(-0.4, 0.1, std::f64::consts::FRAC_PI_2, Vector3::new(-0.03, 0.01, 0.35)),
        },
        Case {
            dict: "DICT_6X6_250",
            id: 249,
            pose: facing_pose(0.2, 0.5, std::f64::consts::PI, Vector3::new(0.02, 0.03, 0.40)),
        },
        Case {
            dict: "DICT_6X6_250",
            id: 0,
            pose: facing_pose(0.1, -0.3, -std::f64::consts::FRAC_PI_2, Vector3::new(0.0, 0.0, 0.25)),
        },
        Case {
            dict: "DICT_4X4_50",
            id: 7,
            pose: facing_pose(0.5, 0.0, 0.7, Vector3::new(0.0, 0.02, 0.30)),
        },
        Case {
            dict: "DICT_5X5_250",
            id: 111,
            pose: facing_pose(-0.2, -0.4, 2.3, Vector3::new(0.02, -0.01, 0.33)),
        },
        Case {
            dict: "DICT_APRILTAG_36h11",
            id: 586,
            pose: facing_pose(0.25, 0.25, -2.8, Vector3::new(-0.02, 0.0, 0.28)),
        },
    ];
    let mut worst_corner = 0.0f64;
    let mut worst_rot = 0.0f64;
    let mut worst_pos = 0.0f64;
    for (k, case) in cases.iter().enumerate() {
        let dict = Dictionary::builtin(case.dict).unwrap();
        let mut img = blank(210);
        // A white sheet around the marker (quiet zone), as printed markers have.
        let sheet = Pose::new(case.pose.rotation, case.pose.translation);
        let hs = image_from_marker(&cam, &sheet, length * 1.6);
        let white = Dictionary::from_codes("white", 4, 0, vec![0xffff]).unwrap();
        // Draw the sheet as a "marker" whose cells and border are all white: use a code of all
        // ones and paint the border white by drawing it with black = white.
        draw_marker(&mut img, &white, 0, &hs, 2, 240, 240).unwrap();
        draw_marker(
            &mut img,
            &dict,
            case.id,
            &image_from_marker(&cam, &case.pose, length),
            4,
            20,
            235,
        )
        .unwrap();
        let img = blur_and_noise(&img, 0.8, 2.0, k as u64);
        let found = detect_markers(&img, &dict, &DetectorParams::default()).unwrap();
        assert_eq!(found.len(), 1, "case {k}: {found:?}");
        assert_eq!(found[0].id, case.id, "case {k}");
        let truth = truth_corners(&cam, &case.pose, length);
        #[allow(clippy::needless_range_loop)]
        for i in 0..4 {
            let e = ((found[0].corners[i][0] - truth[i][0]).powi(2) + (found[0].corners[i][1] - truth[i][1]).powi(2))
                .sqrt();
            worst_corner = worst_corner.max(e);
            assert!(
                e < 0.3,
                "case {k} corner {i}: {:?} vs {:?} ({e:.3} px)",
                found[0].corners[i],
                truth[i]
            );
        }
        let (g_cm, rms) = estimate_marker_pose(&found[0].corners, length, &cam).unwrap();
        let rot_err = rotation_angle_between(&g_cm.rotation, &case.pose.rotation);
        let pos_err = (g_cm.translation - case.pose.translation).norm();
        worst_rot = worst_rot.max(rot_err);
        worst_pos = worst_pos.max(pos_err / case.pose.translation.norm());
        assert!(rms < 0.3, "case {k}: rms {rms}");
        assert!(
            rot_err < 2f64.to_radians(),
            "case {k}: rotation error {:.3} deg",
            rot_err.to_degrees()
        );
        assert!(
            pos_err < 0.01 * case.pose.translation.norm(),
            "case {k}: position error {pos_err}"
        );
    }
    eprintln!(
        "worst corner error {worst_corner:.3} px, rotation {:.3} deg, position {:.3} % of distance",
        worst_rot.to_degrees(),
        worst_pos * 100.0
    );
}

#[test]
fn pose_is_exact_from_exact_corners_with_distortion() {
    let yml = include_str!("data/aruco/tutorial_camera_params.yml");
    let cam = MarkerCamera::from_opencv_yaml(yml, "tutorial_camera_params.yml").unwrap();
    for (k, pose) in [
        facing_pose(0.3, -0.2, 0.4, Vector3::new(0.05, -0.04, 0.5)),
        facing_pose(-0.6, 0.3, 2.0, Vector3::new(-0.1, 0.08, 0.7)),
        facing_pose(0.05, 0.02, -1.0, Vector3::new(0.0, 0.0, 0.3)),
    ]
    .iter()
    .enumerate()
    {
        let corners = truth_corners(&cam, pose, 0.05);
        let (g, rms) = estimate_marker_pose(&corners, 0.05, &cam).unwrap();
        assert!(rms < 1e-6, "case {k}: rms {rms}");
        assert!(rotation_angle_between(&g.rotation, &pose.rotation) < 1e-6, "case {k}");
        assert!((g.translation - pose.translation).norm() < 1e-8, "case {k}");
    }
}

fn flip_bits(code: u64, bits: &[usize]) -> u64 {
    bits.iter().fold(code, |c, b| c ^ (1 << b))
}

#[test]
fn error_correction_up_to_the_dictionary_capacity() {
    let cam = camera();
    let pose = facing_pose(0.2, 0.1, 0.3, Vector3::new(0.0, 0.0, 0.3));
    let h = image_from_marker(&cam, &pose, 0.06);
    for (name, id, flips) in [
        ("DICT_6X6_250", 40usize, vec![0usize, 7, 14, 21, 35]),
        ("DICT_4X4_50", 3, vec![5]),
        ("DICT_5X5_250", 98, vec![2, 18]),
    ] {
        let dict = Dictionary::builtin(name).unwrap();
        assert_eq!(flips.len(), dict.max_correction_bits);
        let n = dict.marker_size;
        let draw = |bits: &[usize]| {
            let code = flip_bits(dict.code(id).unwrap(), bits);
            let fake = Dictionary::from_codes("flipped", n, 0, vec![code]).unwrap();
            let mut img = blank(230);
            draw_marker(&mut img, &fake, 0, &h, 4, 20, 235).unwrap();
            blur_and_noise(&img, 0.7, 1.5, 3)
        };
        // All the capacity: found, with the right id and the flipped bits counted.
        let found = detect_markers(&draw(&flips), &dict, &DetectorParams::default()).unwrap();
        assert_eq!(found.len(), 1, "{name}");
        assert_eq!((found[0].id, found[0].hamming as usize), (id, flips.len()), "{name}");
        // No correction allowed: a single flipped bit is rejected.
        let strict = DetectorParams {
            error_correction_rate: 0.0,
            ..DetectorParams::default()
        };
        let found = detect_markers(&draw(&flips[..1]), &dict, &strict).unwrap();
        assert!(found.is_empty(), "{name}: {found:?}");
        // One bit beyond the capacity: never reported as the original marker.
        let mut more = flips.clone();
        more.push(n * n - 1 - usize::from(flips.contains(&(n * n - 1))));
        let found = detect_markers(&draw(&more), &dict, &DetectorParams::default()).unwrap();
        assert!(found.iter().all(|d| d.id != id), "{name}: {found:?}");
    }
}

#[test]
fn many_markers_in_one_image_and_none_in_a_blank_one() {
    let cam = camera();
    let dict = Dictionary::builtin("DICT_6X6_250").unwrap();
    let mut img = blank(220);
    let mut ids = Vec::new();
    for row in 0..3 {
        for col in 0..4 {
            let id = 17 * (row * 4 + col) + 3;
            let t = Vector3::new(-0.15 + 0.1 * col as f64, -0.1 + 0.1 * row as f64, 0.5);
            let pose = facing_pose(0.1 * row as f64, -0.1 * col as f64, 0.5 * (row * 4 + col) as f64, t);
            draw_marker(&mut img, &dict, id, &image_from_marker(&cam, &pose, 0.05), 3, 25, 230).unwrap();
            ids.push(id);
        }
    }
    let img = blur_and_noise(&img, 0.6, 2.0, 11);
    let t = std::time::Instant::now();
    let found = detect_markers(&img, &dict, &DetectorParams::default()).unwrap();
    eprintln!("12 markers, 640x480: {:.1} ms", t.elapsed().as_secs_f64() * 1e3);
    ids.sort_unstable();
    assert_eq!(found.iter().map(|d| d.id).collect::<Vec<_>>(), ids);
    let blank = blur_and_noise(&blank(128), 0.0, 10.0, 5);
    assert!(detect_markers(&blank, &dict, &DetectorParams::default())
        .unwrap()
        .is_empty());
}

/// Renders a marker (and a white sheet around it) through a distorted camera by casting a ray
/// through each sub-pixel sample.
fn render_distorted(cam: &MarkerCamera, dict: &Dictionary, id: usize, g_cm: &Pose, length: f64) -> GrayImage {
    let bits = dict.bits(id).unwrap();
    let cells = bits.len() + 2;
    let mut img = blank(90);
    let n = g_cm.rotation.column(2).into_owned();
    let value = |px: f64, py: f64| -> f64 {
        let d = cam.undistort([px, py]);
        let ray = Vector3::new(d[0], d[1], 1.0);
        let s = n.dot(&g_cm.translation) / n.dot(&ray);
        let p_m = g_cm.rotation.transpose() * (ray * s - g_cm.translation);
        let (u, v) = (p_m.x / length + 0.5, 0.5 - p_m.y / length);
        if !(-0.3..1.3).contains(&u) || !(-0.3..1.3).contains(&v) {
            return 90.0;
        }
        if !(0.0..1.0).contains(&u) || !(0.0..1.0).contains(&v) {
            return 235.0;
        }
        let (c, r) = ((u * cells as f64) as usize, (v * cells as f64) as usize);
        if r == 0 || c == 0 || r == cells - 1 || c == cells - 1 || !bits[r - 1][c - 1] {
            25.0
        } else {
            235.0
        }
    };
    let corners = truth_corners(cam, g_cm, length * 1.6);
    let x0 = corners.iter().map(|c| c[0]).fold(f64::MAX, f64::min).max(0.0) as u32;
    let x1 = (corners.iter().map(|c| c[0]).fold(0.0, f64::max) as u32 + 1).min(W - 1);
    let y0 = corners.iter().map(|c| c[1]).fold(f64::MAX, f64::min).max(0.0) as u32;
    let y1 = (corners.iter().map(|c| c[1]).fold(0.0, f64::max) as u32 + 1).min(H - 1);
    for y in y0..=y1 {
        for x in x0..=x1 {
            let mut acc = 0.0;
            for j in 0..3 {
                for i in 0..3 {
                    acc += value(
                        f64::from(x) - 1.0 / 3.0 + f64::from(i) / 3.0,
                        f64::from(y) - 1.0 / 3.0 + f64::from(j) / 3.0,
                    );
                }
            }
            img.set(x as usize, y as usize, (acc / 9.0).round() as u8);
        }
    }
    img
}

#[test]
fn markers_seen_through_lens_distortion() {
    // The tutorial camera, with its radial distortion exaggerated fourfold.
    let yml = include_str!("data/aruco/tutorial_camera_params.yml");
    let mut cam = MarkerCamera::from_opencv_yaml(yml, "tutorial_camera_params.yml").unwrap();
    cam.distortion[0] *= 4.0;
    cam.distortion[1] *= 4.0;
    let dict = Dictionary::builtin("DICT_6X6_250").unwrap();
    let length = 0.04;
    for (k, pose) in [
        facing_pose(0.3, -0.3, 0.5, Vector3::new(-0.13, -0.1, 0.35)),
        facing_pose(-0.2, 0.4, 2.5, Vector3::new(0.1, 0.06, 0.3)),
        facing_pose(0.1, 0.1, -1.0, Vector3::new(0.0, 0.0, 0.25)),
    ]
    .iter()
    .enumerate()
    {
        let img = blur_and_noise(
            &render_distorted(&cam, &dict, 98, pose, length),
            0.7,
            2.0,
            20 + k as u64,
        );
        let plain = detect_markers(&img, &dict, &DetectorParams::default()).unwrap();
        assert_eq!(plain.iter().map(|d| d.id).collect::<Vec<_>>(), vec![98], "case {k}");
        let found = detect_markers_with_camera(&img, &dict, &DetectorParams::default(), Some(&cam)).unwrap();
        assert_eq!(found.iter().map(|d| d.id).collect::<Vec<_>>(), vec![98], "case {k}");
        let truth = truth_corners(&cam, pose, length);
        let plain_worst = (0..4)
            .map(|i| {
                ((plain[0].corners[i][0] - truth[i][0]).powi(2) + (plain[0].corners[i][1] - truth[i][1]).powi(2)).sqrt()
            })
            .fold(0.0, f64::max);
        eprintln!("distorted case {k}: corners without the camera {plain_worst:.3} px");
        let truth = truth_corners(&cam, pose, length);
        let worst = (0..4)
            .map(|i| {
                ((found[0].corners[i][0] - truth[i][0]).powi(2) + (found[0].corners[i][1] - truth[i][1]).powi(2)).sqrt()
            })
            .fold(0.0, f64::max);
        let (g, rms) = estimate_marker_pose(&found[0].corners, length, &cam).unwrap();
        let rot = rotation_angle_between(&g.rotation, &pose.rotation);
        let pos = (g.translation - pose.translation).norm() / pose.translation.norm();
        eprintln!(
            "distorted case {k}: corners {worst:.3} px, rms {rms:.3} px, rotation {:.3} deg, position {:.3} %",
            rot.to_degrees(),
            pos * 100.0
        );
        assert!(worst < 0.3, "case {k}: corner error {worst}");
        assert!(rot < 2f64.to_radians() && pos < 0.01, "case {k}");
    }
}

#[test]
fn both_planar_pose_solutions_are_reported() {
    // A small, distant, slightly tilted marker: the flipped tilt fits the corners almost as well.
    let cam = camera();
    let pose = facing_pose(0.15, 0.0, 0.2, Vector3::new(0.02, 0.01, 1.0));
    let corners = truth_corners(&cam, &pose, 0.03);
    let sols = estimate_marker_pose_solutions(&corners, 0.03, &cam).unwrap();
    assert_eq!(sols.len(), 2);
    assert!(
        sols[0].1 < 1e-6 && sols[1].1 < 0.5 && sols[1].1 > sols[0].1,
        "{:?}",
        sols.iter().map(|s| s.1).collect::<Vec<_>>()
    );
    assert!(rotation_angle_between(&sols[0].0.rotation, &pose.rotation) < 1e-6);
    assert!(rotation_angle_between(&sols[1].0.rotation, &pose.rotation) > 0.1);
}

#[test]
fn printable_marker_turned_by_quarters_keeps_its_corner_order() {
    let dict = Dictionary::builtin("DICT_6X6_250").unwrap();
    let img = calibration::aruco::marker_image(&dict, 62, 10, 1).unwrap();
    assert_eq!(img.width(), 100);
    // The marker spans pixels 10..=89: its edges lie at 9.5 and 89.5.
    let (lo, hi) = (9.5, 89.5);
    let tl_tr_br_bl = [[lo, lo], [hi, lo], [hi, hi], [lo, hi]];
    let mut turned = img.clone();
    for quarter in 0..4 {
        let found = detect_markers(&turned, &dict, &DetectorParams::default()).unwrap();
        assert_eq!(found.len(), 1, "quarter {quarter}");
        assert_eq!(found[0].id, 62);
        // Turning the image clockwise by a quarter moves the marker's top-left corner to the
        // image's top-right, and so on.
        for (i, c) in found[0].corners.iter().enumerate() {
            let e = tl_tr_br_bl[(i + quarter) % 4];
            assert!(
                (c[0] - e[0]).abs() < 0.1 && (c[1] - e[1]).abs() < 0.1,
                "quarter {quarter} corner {i}: {c:?} vs {e:?}"
            );
        }
        turned = from_image_crate(image::imageops::rotate90(&to_image_crate(&turned)));
    }
}
