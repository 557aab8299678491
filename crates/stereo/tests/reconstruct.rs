//! Triangulation against a known plane and window sampling with outliers.

use stereo::{reconstruct, sample_window, Disparity, RectifiedStereo, StereoError, WindowSampling};

const CAM: RectifiedStereo = RectifiedStereo {
    fx_px: 800.0,
    fy_px: 780.0,
    cx_px: 320.5,
    cy_px: 240.25,
    baseline_m: 0.0042,
    doffs_px: 0.0,
};

/// Plane n . P = c in frame C.
const N: [f64; 3] = [0.1, -0.2, 0.97];
const C: f64 = 0.06;

/// Disparity image of the plane: along pixel ray r, Z = c / (n . r), d = fx B / Z.
fn plane_disparity(w: usize, h: usize) -> Disparity {
    let data = (0..w * h)
        .map(|i| {
            let (u, v) = ((i % w) as f64, (i / w) as f64);
            let r = [(u - CAM.cx_px) / CAM.fx_px, (v - CAM.cy_px) / CAM.fy_px, 1.0];
            let z = C / (N[0] * r[0] + N[1] * r[1] + N[2] * r[2]);
            (CAM.fx_px * CAM.baseline_m / z) as f32
        })
        .collect();
    Disparity::new(w, h, data).unwrap()
}

#[test]
fn points_lie_on_the_plane_and_project_back() {
    let (w, h) = (640, 480);
    let d = plane_disparity(w, h);
    let pts = reconstruct(&d, &CAM).unwrap();
    for (i, p) in pts.points().iter().enumerate() {
        let p = p.expect("all pixels valid");
        let [x, y, z] = p.map(f64::from);
        let on_plane = N[0] * x + N[1] * y + N[2] * z - C;
        assert!(on_plane.abs() < 1e-6, "pixel {i}: off plane by {on_plane}");
        let (u, v) = (CAM.fx_px * x / z + CAM.cx_px, CAM.fy_px * y / z + CAM.cy_px);
        assert!((u - (i % w) as f64).abs() < 1e-3 && (v - (i / w) as f64).abs() < 1e-3);
    }
    // Principal point: X = Y = 0 and Z = fx B / d.
    let centre = CAM.point(CAM.cx_px, CAM.cy_px, 20.0).unwrap();
    assert_eq!(centre[0], 0.0);
    assert!((centre[2] - 800.0 * 0.0042 / 20.0).abs() < 1e-12);
}

#[test]
fn a_point_lies_on_its_pixel_ray_at_its_disparity_depth() {
    let cam = RectifiedStereo { doffs_px: 3.0, ..CAM };
    let (u, v, z) = (101.5, 377.0, 0.083);
    let p = cam.point(u, v, cam.disparity_px(z)).unwrap();
    let ray = cam.ray(u, v);
    for i in 0..3 {
        assert!((p[i] - ray[i] * z).abs() < 1e-12, "{p:?} against {ray:?} at {z}");
    }
}

#[test]
fn invalid_and_non_positive_disparities_give_no_point() {
    let d = Disparity::new(3, 1, vec![f32::INFINITY, 0.0, -2.0]).unwrap();
    let pts = reconstruct(&d, &CAM).unwrap();
    assert!(pts.points().iter().all(|p| p.is_none()));
    // With doffs, a negative disparity can still be in front of the camera.
    let cam = RectifiedStereo { doffs_px: 10.0, ..CAM };
    assert!(reconstruct(&d, &cam).unwrap().get(2, 0).is_some());
}

#[test]
fn bad_camera_is_rejected() {
    let d = plane_disparity(4, 4);
    let cam = RectifiedStereo { baseline_m: 0.0, ..CAM };
    assert!(matches!(
        reconstruct(&d, &cam),
        Err(StereoError::InvalidParameter { name: "baseline_m", .. })
    ));
}

#[test]
fn window_sampling_rejects_outliers_and_unknowns() {
    let (w, h) = (64, 48);
    let clean = plane_disparity(w, h);
    let (u, v) = (30, 20);
    let mut data = clean.data().to_vec();
    // Inside the 10x10 window (x 25..=34, y 15..=24): 8 unknowns, 6 near-infinite depths
    // (tiny disparity) and 4 points far too close.
    for k in 0..8 {
        data[(15 + k) * w + 25] = f32::INFINITY;
    }
    for k in 0..6 {
        data[24 * w + 26 + k] = 1e-3;
    }
    for k in 0..4 {
        data[18 * w + 28 + k] *= 3.0;
    }
    let noisy = Disparity::new(w, h, data).unwrap();
    let cfg = WindowSampling::default();
    let s = sample_window(&reconstruct(&noisy, &CAM).unwrap(), u, v, &cfg).unwrap();
    assert_eq!(s.used + s.rejected, 100 - 8);
    assert_eq!(s.rejected, 10);
    // The reference: the mean of the clean window without the damaged pixels.
    let clean_pts = reconstruct(&clean, &CAM).unwrap();
    let mut sum = [0f64; 3];
    let mut n = 0;
    for y in 15..25 {
        for x in 25..35 {
            let damaged =
                (x == 25 && y < 23) || (y == 24 && (26..32).contains(&x)) || (y == 18 && (28..32).contains(&x));
            if !damaged {
                let p = clean_pts.get(x, y).unwrap();
                for (acc, c) in sum.iter_mut().zip(p) {
                    *acc += c as f64;
                }
                n += 1;
            }
        }
    }
    assert_eq!(n, s.used);
    for (axis, (got, total)) in s.point.iter().zip(sum).enumerate() {
        assert!((got - total / n as f64).abs() < 1e-7, "axis {axis}");
    }
    // A naive mean would be dragged far away by the 1e-3 px disparities.
    let naive_z: f64 = {
        let pts = reconstruct(&noisy, &CAM).unwrap();
        let z: Vec<f64> = (15..25)
            .flat_map(|y| (25..35).map(move |x| (x, y)))
            .filter_map(|(x, y)| pts.get(x, y).map(|p| p[2] as f64))
            .collect();
        z.iter().sum::<f64>() / z.len() as f64
    };
    assert!(naive_z > 10.0 * s.point[2]);
}

#[test]
fn window_sampling_gives_none_without_enough_points() {
    let d = Disparity::invalid(20, 20);
    let pts = reconstruct(&d, &CAM).unwrap();
    assert!(sample_window(&pts, 10, 10, &WindowSampling::default()).is_none());
    let full = reconstruct(&plane_disparity(20, 20), &CAM).unwrap();
    assert!(sample_window(&full, 25, 3, &WindowSampling::default()).is_none());
    // At a corner the window is clipped but still usable.
    let s = sample_window(&full, 0, 0, &WindowSampling::default()).unwrap();
    assert_eq!(s.used, 25);
}
