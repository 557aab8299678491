//! Chessboard detection on the real OpenCV sample images (`tests/data/stereo_calib`), on
//! degraded copies (blur, glare, uneven light, noise), and rejection of bad input.

use std::path::PathBuf;
use std::time::Instant;

use calibration::camera::{find_chessboard, BoardSize, CameraError, ChessboardOptions};
use imaging::{read_gray as load_gray, GrayImage, ImageError};
use nalgebra::Vector2;

fn data_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/stereo_calib")
}

const IDS: [u32; 13] = [1, 2, 3, 4, 5, 6, 7, 8, 9, 11, 12, 13, 14];

fn board() -> BoardSize {
    BoardSize::new(9, 6).unwrap()
}

/// Row-major structure: steps along a row all point the same way, as do steps down a
/// column, and the two directions are far from parallel.
fn assert_row_major(c: &[Vector2<f64>], name: &str) {
    assert_eq!(c.len(), 54, "{name}");
    let (cols, rows) = (9, 6);
    let mut along = Vec::new();
    let mut down = Vec::new();
    for r in 0..rows {
        for k in 0..cols - 1 {
            along.push(c[r * cols + k + 1] - c[r * cols + k]);
        }
    }
    for r in 0..rows - 1 {
        for k in 0..cols {
            down.push(c[(r + 1) * cols + k] - c[r * cols + k]);
        }
    }
    let mean = |v: &[Vector2<f64>]| v.iter().fold(Vector2::zeros(), |a, b| a + b) / v.len() as f64;
    let (ma, md) = (mean(&along).normalize(), mean(&down).normalize());
    for s in &along {
        assert!(
            s.normalize().dot(&ma) > 0.8,
            "{name}: row step {s:?} off the row direction"
        );
    }
    for s in &down {
        assert!(
            s.normalize().dot(&md) > 0.8,
            "{name}: column step {s:?} off the column direction"
        );
    }
    assert!(ma.dot(&md).abs() < 0.7, "{name}: rows and columns nearly parallel");
    // Starts at the end nearest the image's top-left.
    assert!(c[0].x + c[0].y <= c[53].x + c[53].y, "{name}: does not start top-left");
}

#[test]
fn finds_all_26_real_boards_in_row_major_order() {
    let mut total_s = 0.0;
    for side in ["left", "right"] {
        for id in IDS {
            let path = data_dir().join(format!("{side}{id:02}.jpg"));
            let img = load_gray(&path).unwrap();
            let t = Instant::now();
            let c = find_chessboard(&img, board(), &ChessboardOptions::default(), &format!("{side}{id:02}"))
                .unwrap_or_else(|e| panic!("{e}"));
            total_s += t.elapsed().as_secs_f64();
            assert_row_major(&c, &format!("{side}{id:02}"));
        }
    }
    eprintln!("26 boards found, {:.1} ms each on average", total_s / 26.0 * 1e3);
}

#[test]
fn subpixel_refinement_lands_on_the_saddle_of_a_synthetic_corner() {
    // A blurred ideal chessboard corner at a known subpixel position.
    let (cx, cy) = (40.37, 31.81);
    let img = GrayImage::from_fn(80, 64, |x, y| {
        let sx = ((x as f64 - cx) / 0.9).tanh();
        let sy = ((y as f64 - cy) / 0.9).tanh();
        [(128.0 + 100.0 * sx * sy) as u8]
    });
    let mut pts = vec![Vector2::new(41.5, 30.6)];
    calibration::camera::refine_corners(&img, &mut pts, 5, 40, 1e-4);
    assert!((pts[0] - Vector2::new(cx, cy)).norm() < 0.05, "{:?}", pts[0]);
}

fn degrade(img: &GrayImage) -> GrayImage {
    degrade_with(img, 1.6, 1.0, 170.0)
}

/// Blur of `sigma` px, contrast scaled by `contrast` about mid-grey, then the light, a glare
/// blob of peak `glare` grey levels and noise.
fn degrade_with(img: &GrayImage, sigma: f32, contrast: f64, glare: f64) -> GrayImage {
    let (iw, ih) = (img.width() as u32, img.height() as u32);
    let blurred = image::imageops::blur(&image::GrayImage::from_raw(iw, ih, img.data().to_vec()).unwrap(), sigma);
    let (w, h) = (img.width() as f64, img.height() as f64);
    // Deterministic noise (a fixed LCG), uneven light (dark to the left and the bottom),
    // and a saturated specular glare blob on the board.
    let mut state: u64 = 0x2545_f491_4f6c_dd1d;
    GrayImage::from_fn(img.width(), img.height(), |x, y| {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let noise = ((state >> 33) as f64 / (1u64 << 31) as f64 - 0.5) * 16.0;
        let light = 0.35 + 0.65 * (x as f64 / w) * (1.0 - 0.4 * y as f64 / h);
        let (gx, gy) = (x as f64 - 330.0, y as f64 - 150.0);
        let glare = glare * (-(gx * gx + gy * gy) / (2.0 * 16.0 * 16.0)).exp();
        let base = 128.0 + (blurred.get_pixel(x as u32, y as u32)[0] as f64 - 128.0) * contrast;
        let v = base * light + glare + noise;
        [v.clamp(0.0, 255.0) as u8]
    })
}

#[test]
fn finds_boards_in_blurred_glared_unevenly_lit_images() {
    for (side, id) in [("left", 1), ("right", 4), ("left", 12)] {
        let path = data_dir().join(format!("{side}{id:02}.jpg"));
        let img = load_gray(&path).unwrap();
        let clean = find_chessboard(&img, board(), &ChessboardOptions::default(), "clean").unwrap();
        let bad = degrade(&img);
        let found = find_chessboard(&bad, board(), &ChessboardOptions::default(), "degraded")
            .unwrap_or_else(|e| panic!("{side}{id:02}: {e}"));
        assert_row_major(&found, "degraded");
        let mut d: Vec<f64> = clean.iter().zip(&found).map(|(a, b)| (a - b).norm()).collect();
        d.sort_by(f64::total_cmp);
        eprintln!(
            "{side}{id:02} degraded: median shift {:.3} px, max {:.3} px",
            d[27], d[53]
        );
        assert!(
            d[27] < 0.3 && d[53] < 2.0,
            "{side}{id:02}: median {} max {}",
            d[27],
            d[53]
        );
    }
}

#[test]
fn finds_boards_through_heavy_blur_and_low_contrast() {
    for (side, id) in [("left", 3), ("right", 9)] {
        let path = data_dir().join(format!("{side}{id:02}.jpg"));
        let img = load_gray(&path).unwrap();
        let clean = find_chessboard(&img, board(), &ChessboardOptions::default(), "clean").unwrap();
        let bad = degrade_with(&img, 2.5, 0.4, 60.0);
        let found = find_chessboard(&bad, board(), &ChessboardOptions::default(), "degraded")
            .unwrap_or_else(|e| panic!("{side}{id:02}: {e}"));
        assert_row_major(&found, "heavily degraded");
        let mut d: Vec<f64> = clean.iter().zip(&found).map(|(a, b)| (a - b).norm()).collect();
        d.sort_by(f64::total_cmp);
        eprintln!(
            "{side}{id:02} blur 2.5 px, 40% contrast: median shift {:.3} px, max {:.3} px",
            d[27], d[53]
        );
        assert!(
            // Noise on a 40%-contrast, 2.5 px-blurred board costs accuracy, not the board.
            d[27] < 1.5 && d[53] < 6.0,
            "{side}{id:02}: median {} max {}",
            d[27],
            d[53]
        );
    }
}

#[test]
fn rejects_bad_images_and_board_sizes() {
    let dir = std::env::temp_dir().join(format!("dissect-camera-cb-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let garbage = dir.join("garbage.jpg");
    std::fs::write(&garbage, b"\xff\xd8\xff\xe0 not really a jpeg").unwrap();
    match load_gray(&garbage).map_err(CameraError::from) {
        Err(CameraError::Image(ImageError::Decode { path, .. })) => assert_eq!(path, garbage),
        other => panic!("expected an image error, got {other:?}"),
    }
    let missing = dir.join("missing.png");
    assert!(matches!(load_gray(&missing), Err(ImageError::Io { .. })));
    let err = CameraError::from(load_gray(&missing).unwrap_err()).to_string();
    assert!(err.contains("missing.png"), "{err}");

    let tiny = GrayImage::filled(8, 8, 0);
    assert!(matches!(
        find_chessboard(&tiny, board(), &ChessboardOptions::default(), "tiny"),
        Err(CameraError::BadParameter { .. })
    ));
    let blank = GrayImage::filled(320, 240, 128);
    match find_chessboard(&blank, board(), &ChessboardOptions::default(), "blank.png") {
        Err(e @ CameraError::BoardNotFound { .. }) => assert!(e.to_string().contains("blank.png")),
        other => panic!("expected board not found, got {other:?}"),
    }
    // A 7x6 board is not in the 9x6 images.
    let img = load_gray(data_dir().join("left01.jpg")).unwrap();
    assert!(find_chessboard(&img, BoardSize::new(7, 5).unwrap(), &ChessboardOptions::default(), "x").is_err());

    assert_eq!(BoardSize::parse("9x6").unwrap(), board());
    for bad in ["9by6", "9x", "2x6", "5x5", "x6", "-9x6"] {
        let e = BoardSize::parse(bad).unwrap_err();
        assert!(matches!(e, CameraError::BadParameter { .. }), "{bad}");
    }
    std::fs::remove_dir_all(&dir).ok();
}
