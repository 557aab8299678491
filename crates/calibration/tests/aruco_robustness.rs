//! Corner accuracy over marker size, blur and noise, on rendered markers with random poses.

use calibration::aruco::{
    detect_markers, draw_marker, marker_corners_in_marker, DetectorParams, Dictionary, MarkerCamera,
};
use geometry::{so3_exp, Pose};
use nalgebra::{Matrix3, Vector3};
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};

/// (marker side px, blur sigma px, noise grey levels, allowed median error px, allowed max px)
const GRID: [(f64, f32, f64, f64, f64); 8] = [
    (30.0, 0.5, 2.0, 0.1, 0.3),
    (30.0, 1.0, 3.0, 0.15, 0.3),
    (30.0, 1.5, 5.0, 0.4, 1.2),
    (60.0, 1.0, 3.0, 0.1, 0.3),
    (60.0, 1.5, 5.0, 0.15, 0.3),
    (120.0, 1.5, 5.0, 0.1, 0.3),
    (300.0, 0.5, 2.0, 0.05, 0.2),
    (300.0, 1.5, 5.0, 0.05, 0.2),
];

#[test]
fn corner_accuracy_over_size_blur_and_noise() {
    let cam = MarkerCamera::pinhole(600.0, 600.0, 319.5, 239.5);
    let k = Matrix3::new(cam.fx, 0.0, cam.cx, 0.0, cam.fy, cam.cy, 0.0, 0.0, 1.0);
    let dict = Dictionary::builtin("DICT_6X6_250").unwrap();
    let sheet = Dictionary::from_codes("sheet", 4, 0, vec![0xffff]).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(42);
    for (size_px, sigma, noise, med_max, max_max) in GRID {
        let mut errs = Vec::new();
        for _ in 0..8 {
            let z = 0.3;
            let length = size_px * z / 600.0;
            let facing = Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0);
            let tilt = Vector3::new(rng.random_range(-0.6..0.6), rng.random_range(-0.6..0.6), 0.0);
            let r = so3_exp(&tilt) * facing * so3_exp(&Vector3::new(0.0, 0.0, rng.random_range(-3.1..3.1)));
            let t = Vector3::new(rng.random_range(-0.02..0.02), rng.random_range(-0.02..0.02), z);
            let g_cm = Pose::new(r, t);
            // Only markers wholly inside the image (with a margin) count.
            let inside = marker_corners_in_marker(length).iter().all(|o| {
                let p = cam.project(&g_cm.transform_point(o));
                p[0] > 10.0 && p[1] > 10.0 && p[0] < 629.0 && p[1] < 469.0
            });
            if !inside {
                continue;
            }
            let m = Matrix3::from_columns(&[r.column(0).into_owned(), r.column(1).into_owned(), t]);
            let h = |l: f64| k * m * Matrix3::new(l, 0.0, -l / 2.0, 0.0, -l, l / 2.0, 0.0, 0.0, 1.0);
            let mut img = imaging::GrayImage::filled(640, 480, 100);
            draw_marker(&mut img, &sheet, 0, &h(length * 1.5), 2, 230, 230).unwrap();
            let id = rng.random_range(0..250);
            draw_marker(&mut img, &dict, id, &h(length), 4, 30, 230).unwrap();
            let blurred = image::imageops::blur(&image::GrayImage::from_raw(640, 480, img.into_data()).unwrap(), sigma);
            let mut img = imaging::GrayImage::new(640, 480, blurred.into_raw()).unwrap();
            let n = Normal::new(0.0, noise).unwrap();
            for p in img.data_mut() {
                *p = (f64::from(*p) + n.sample(&mut rng)).round().clamp(0.0, 255.0) as u8;
            }
            let found = detect_markers(&img, &dict, &DetectorParams::default()).unwrap();
            assert_eq!(
                found.iter().map(|d| d.id).collect::<Vec<_>>(),
                vec![id],
                "size {size_px} sigma {sigma}"
            );
            let obj = marker_corners_in_marker(length);
            for (c, o) in found[0].corners.iter().zip(&obj) {
                let p = cam.project(&g_cm.transform_point(o));
                errs.push(((c[0] - p[0]).powi(2) + (c[1] - p[1]).powi(2)).sqrt());
            }
        }
        assert!(errs.len() >= 12, "side {size_px}: too few markers inside the image");
        errs.sort_by(f64::total_cmp);
        let (med, max) = (errs[errs.len() / 2], errs[errs.len() - 1]);
        eprintln!(
            "side {size_px} px, blur {sigma} px, noise {noise}: corner error median {med:.3} px, max {max:.3} px"
        );
        assert!(
            med < med_max && max < max_max,
            "side {size_px} blur {sigma}: median {med:.3} max {max:.3}"
        );
    }
}
