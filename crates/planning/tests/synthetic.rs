//! Small synthetic scenes with a known boundary: ordering, spacing, the near layer at a step,
//! outlier rejection, isolated islands and bad input.

use planning::{extract_boundary, extract_boundary_refined, BoundaryParams, PlanningError, RectifiedPair};
use stereo::{Disparity, GrayImage, RectifiedStereo};

const W: usize = 240;
const H: usize = 160;
const FX: f64 = 475.0;
const BASELINE: f64 = 0.0045;

fn camera() -> RectifiedStereo {
    RectifiedStereo {
        fx_px: FX,
        fy_px: FX,
        cx_px: (W as f64 - 1.0) / 2.0,
        cy_px: (H as f64 - 1.0) / 2.0,
        baseline_m: BASELINE,
        doffs_px: 0.0,
    }
}

fn disparity_at(z_m: f64) -> f32 {
    (FX * BASELINE / z_m) as f32
}

/// Tissue 1 left of the line `u = a + b v`, tissue 2 right of it.
fn slanted_labels(a: f64, b: f64) -> GrayImage {
    let data = (0..W * H)
        .map(|i| {
            let (u, v) = ((i % W) as f64, (i / W) as f64);
            if u < a + b * v {
                1
            } else {
                2
            }
        })
        .collect();
    GrayImage::new(W, H, data).expect("labels")
}

fn flat(z_m: f64) -> Vec<f32> {
    vec![disparity_at(z_m); W * H]
}

/// The pixel boundary line `u = a + b v - 0.5` (between the last 1 and the first 2 pixels) at
/// depth z, as a 3D point at image row v.
fn line_point(a: f64, b: f64, v: f64, z: f64) -> [f64; 3] {
    let cam = camera();
    let u = a + b * v - 0.5;
    [(u - cam.cx_px) * z / FX, (v - cam.cy_px) * z / FX, z]
}

fn distance_to_line(p: &[f64; 3], a: f64, b: f64) -> f64 {
    // Sample the line finely; the nearest sample is close enough for a test.
    (0..H * 20)
        .map(|k| {
            let q = line_point(a, b, k as f64 / 20.0, p[2]);
            ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt()
        })
        .fold(f64::INFINITY, f64::min)
}

#[test]
fn half_planes_give_an_ordered_evenly_spaced_path_on_the_line() {
    let (a, b) = (80.0, 0.5);
    let labels = slanted_labels(a, b);
    let disparity = Disparity::new(W, H, flat(0.08)).expect("disparity");
    let params = BoundaryParams::default();
    let path = extract_boundary(&labels, [1, 2], &disparity, &camera(), &params).expect("a path");
    // The line crosses ~180 px = ~30 mm at 80 mm: 8 to 15 goals 2 to 4 mm apart.
    assert!(path.points.len() >= 8, "{} goal points", path.points.len());
    for g in &path.points {
        let e = distance_to_line(&g.xyz_c, a, b);
        assert!(e < 0.05e-3, "goal {:?} is {:.3} mm off the line", g.xyz_c, e * 1e3);
        assert!((g.xyz_c[2] - 0.08).abs() < 1e-6);
        assert!(g.confidence > 0.5 && g.confidence <= 1.0, "confidence {}", g.confidence);
    }
    // Ordered along the line (rows increase with columns here) and spaced as asked.
    for pair in path.points.windows(2) {
        assert!(pair[1].pixel[1] > pair[0].pixel[1], "not ordered: {:?}", pair);
        let d = (0..3)
            .map(|k| (pair[1].xyz_c[k] - pair[0].xyz_c[k]).powi(2))
            .sum::<f64>()
            .sqrt();
        assert!(
            d >= params.spacing_m * 0.999 && d <= 2.0 * params.spacing_m,
            "step {:.3} mm",
            d * 1e3
        );
    }
    // Starts at the end with the smaller column.
    assert!(path.points[0].pixel[0] < path.points[path.points.len() - 1].pixel[0]);
    assert_eq!(path.rejected.depth_jump, 0);
}

#[test]
fn at_a_step_the_boundary_takes_the_nearer_layer() {
    // Tissue 2 stands 5 mm nearer than tissue 1: the boundary is its edge (peak disparity).
    let labels = slanted_labels(120.0, 0.0);
    let data = (0..W * H)
        .map(|i| {
            if i % W < 120 {
                disparity_at(0.085)
            } else {
                disparity_at(0.080)
            }
        })
        .collect();
    let disparity = Disparity::new(W, H, data).expect("disparity");
    let path = extract_boundary(&labels, [1, 2], &disparity, &camera(), &BoundaryParams::default()).expect("a path");
    assert!(path.points.len() >= 5);
    for g in &path.points {
        assert!((g.xyz_c[2] - 0.080).abs() < 1e-5, "depth {:.3} mm", g.xyz_c[2] * 1e3);
    }
}

#[test]
fn wrong_disparities_near_the_boundary_do_not_reach_the_path() {
    let (a, b) = (80.0, 0.5);
    let labels = slanted_labels(a, b);
    let mut data = flat(0.08);
    // A block of a wrong match straddling the boundary (a mismatched patch 10 px square),
    // and scattered gross errors and holes everywhere.
    for v in 70..80 {
        for u in 110..120 {
            data[v * W + u] = disparity_at(0.06);
        }
    }
    let mut state = 7u32;
    for d in data.iter_mut() {
        state = state.wrapping_mul(1664525).wrapping_add(1013904223);
        match state >> 28 {
            0 => *d = (state >> 8 & 0xff) as f32 / 4.0,
            1 => *d = f32::INFINITY,
            _ => {}
        }
    }
    let disparity = Disparity::new(W, H, data).expect("disparity");
    let path = extract_boundary(&labels, [1, 2], &disparity, &camera(), &BoundaryParams::default()).expect("a path");
    assert!(path.points.len() >= 8, "{} goal points", path.points.len());
    for g in &path.points {
        let e = distance_to_line(&g.xyz_c, a, b);
        assert!(e < 0.1e-3, "goal at pixel {:?} is {:.3} mm off", g.pixel, e * 1e3);
    }
    let r = path.rejected;
    assert!(r.off_surface + r.window_residual > 0, "{r:?}");
}

#[test]
fn an_island_of_the_other_tissue_is_not_a_boundary() {
    let (a, b) = (80.0, 0.0);
    let mut data: Vec<u8> = slanted_labels(a, b).data().to_vec();
    // Flecks of tissue 2 inside tissue 1, far from the boundary: one pixel, and 3x3.
    data[30 * W + 20] = 2;
    for v in 100..103 {
        for u in 30..33 {
            data[v * W + u] = 2;
        }
    }
    let labels = GrayImage::new(W, H, data).expect("labels");
    let disparity = Disparity::new(W, H, flat(0.08)).expect("disparity");
    let path = extract_boundary(&labels, [1, 2], &disparity, &camera(), &BoundaryParams::default()).expect("a path");
    assert!(path.rejected.isolated > 0, "{:?}", path.rejected);
    for g in &path.points {
        assert!((g.pixel[0] - 79.5).abs() < 0.01, "goal at {:?}", g.pixel);
    }
}

#[test]
fn a_gap_between_the_masks_is_bridged_at_the_peak_disparity() {
    // Tissue 1 up to column 99, tissue 2 from column 104; unlabelled (0) between. The
    // surface peaks (nearest) at column 102.
    let data = (0..W * H)
        .map(|i| match i % W {
            u if u < 100 => 1,
            u if u >= 104 => 2,
            _ => 0,
        })
        .collect();
    let labels = GrayImage::new(W, H, data).expect("labels");
    let disp = (0..W * H)
        .map(|i| {
            let u = (i % W) as f64;
            disparity_at(0.08 + 0.0001 * (u - 102.0).abs())
        })
        .collect();
    let disparity = Disparity::new(W, H, disp).expect("disparity");
    let path = extract_boundary(&labels, [1, 2], &disparity, &camera(), &BoundaryParams::default()).expect("a path");
    assert!(path.points.len() >= 5);
    for g in &path.points {
        // Located to the pixel (the peak search reads 3x3 medians).
        assert!((g.pixel[0] - 102.0).abs() <= 1.01, "goal at {:?}", g.pixel);
    }
    // Masks farther apart than allowed do not pair.
    let params = BoundaryParams {
        max_pair_gap_px: 3.0,
        ..BoundaryParams::default()
    };
    let path = extract_boundary(&labels, [1, 2], &disparity, &camera(), &params).expect("a path");
    assert_eq!(path.edge_points, 0);
    assert!(path.points.is_empty());
}

#[test]
fn no_boundary_gives_an_empty_path() {
    let labels = GrayImage::filled(W, H, 1);
    let disparity = Disparity::new(W, H, flat(0.08)).expect("disparity");
    let path = extract_boundary(&labels, [1, 2], &disparity, &camera(), &BoundaryParams::default()).expect("a path");
    assert!(path.points.is_empty() && path.boundary_pixels.is_empty());
}

#[test]
fn bad_input_is_named() {
    let labels = slanted_labels(80.0, 0.0);
    let disparity = Disparity::new(W, H, flat(0.08)).expect("disparity");
    let small = Disparity::invalid(W / 2, H);
    let err = extract_boundary(&labels, [1, 2], &small, &camera(), &BoundaryParams::default()).unwrap_err();
    assert!(matches!(err, PlanningError::SizeMismatch { .. }), "{err}");
    let err = extract_boundary(&labels, [1, 1], &disparity, &camera(), &BoundaryParams::default()).unwrap_err();
    assert!(err.to_string().contains("tissues"), "{err}");
    let params = BoundaryParams {
        spacing_m: -1.0,
        ..BoundaryParams::default()
    };
    let err = extract_boundary(&labels, [1, 2], &disparity, &camera(), &params).unwrap_err();
    assert!(
        err.to_string().contains("spacing_m") && err.to_string().contains("-1"),
        "{err}"
    );
    let cam = RectifiedStereo {
        baseline_m: 0.0,
        ..camera()
    };
    let err = extract_boundary(&labels, [1, 2], &disparity, &cam, &BoundaryParams::default()).unwrap_err();
    assert!(err.to_string().contains("baseline_m"), "{err}");
}

#[test]
fn params_read_from_json_with_defaults_and_refuse_unknown_fields() {
    let p: BoundaryParams = serde_json::from_str(r#"{"spacing_m": 0.003}"#).expect("params");
    assert_eq!(p.spacing_m, 0.003);
    assert_eq!(p.window_px, BoundaryParams::default().window_px);
    let err = serde_json::from_str::<BoundaryParams>(r#"{"spacing": 0.003}"#).unwrap_err();
    assert!(err.to_string().contains("spacing"), "{err}");
}

#[test]
fn matching_again_on_the_pair_removes_a_disparity_bias() {
    // A random texture seen 12 px further left by the right camera; the disparity map says
    // 11.7 px everywhere (a biased matcher).
    let mut state = 99u32;
    let tex: Vec<u8> = (0..(W + 32) * H)
        .map(|_| {
            state = state.wrapping_mul(1664525).wrapping_add(1013904223);
            (state >> 24) as u8
        })
        .collect();
    // Smooth the texture along rows a little so sub-pixel shifts interpolate well.
    let view = |shift: usize| -> GrayImage {
        let data = (0..W * H)
            .map(|i| {
                let (x, y) = (i % W + shift, i / W);
                let row = &tex[y * (W + 32)..(y + 1) * (W + 32)];
                ((row[x] as u32 + 2 * row[x + 1] as u32 + row[x + 2] as u32) / 4) as u8
            })
            .collect();
        GrayImage::new(W, H, data).expect("view")
    };
    let (left, right) = (view(0), view(12));
    let labels = slanted_labels(120.0, 0.0);
    let disparity = Disparity::new(W, H, vec![11.7; W * H]).expect("disparity");
    let params = BoundaryParams::default();
    let z_true = FX * BASELINE / 12.0;
    let plain = extract_boundary(&labels, [1, 2], &disparity, &camera(), &params).expect("a path");
    assert!(plain.points.iter().all(|g| (g.xyz_c[2] - z_true).abs() > 1e-3));
    let pair = RectifiedPair {
        left: &left,
        right: &right,
    };
    let refined =
        extract_boundary_refined(&labels, [1, 2], &disparity, &camera(), Some(pair), &params).expect("a path");
    assert!(refined.points.len() >= 5);
    for g in &refined.points {
        assert!(
            (g.xyz_c[2] - z_true).abs() < 0.1e-3,
            "depth {:.3} mm, true {:.3} mm",
            g.xyz_c[2] * 1e3,
            z_true * 1e3
        );
    }
}

#[test]
fn no_pairs_across_an_instrument() {
    // As in the gap test, but the gap is an instrument (class 3) nearer the camera: the
    // boundary under it is hidden, and its disparity must not become a goal.
    let data = (0..W * H)
        .map(|i| match i % W {
            u if u < 100 => 1,
            u if u >= 104 => 2,
            _ => 3,
        })
        .collect();
    let labels = GrayImage::new(W, H, data).expect("labels");
    let disp = (0..W * H)
        .map(|i| {
            if (100..104).contains(&(i % W)) {
                disparity_at(0.04)
            } else {
                disparity_at(0.08)
            }
        })
        .collect();
    let disparity = Disparity::new(W, H, disp).expect("disparity");
    let path = extract_boundary(&labels, [1, 2], &disparity, &camera(), &BoundaryParams::default()).expect("a path");
    assert_eq!(path.edge_points, 0);
    assert!(path.points.is_empty());
}
