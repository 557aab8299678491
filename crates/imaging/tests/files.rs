//! Files in and out: every codec round trip, and bad files named in the error.

use imaging::{FloatImage, Gray16Image, GrayImage, ImageError, RgbImage};

fn temp_dir(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("imaging-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn png_round_trips_every_pixel_kind() {
    let dir = temp_dir("png");
    let rgb = RgbImage::from_fn(7, 5, |x, y| [x as u8 * 30, y as u8 * 40, 200]);
    let grey = GrayImage::from_fn(7, 5, |x, y| [(x * 5 + y * 11) as u8]);
    let labels = Gray16Image::from_fn(7, 5, |x, y| [(x * 1000 + y) as u16]);
    imaging::write_png(dir.join("rgb.png"), &rgb).unwrap();
    imaging::write_png(dir.join("grey.png"), &grey).unwrap();
    imaging::write_png(dir.join("labels.png"), &labels).unwrap();
    assert_eq!(imaging::read_rgb(dir.join("rgb.png")).unwrap(), rgb);
    assert_eq!(imaging::read_gray(dir.join("grey.png")).unwrap(), grey);
    assert_eq!(imaging::read_gray16(dir.join("labels.png")).unwrap(), labels);
    // A grey file read as RGB replicates the channels.
    assert_eq!(imaging::read_rgb(dir.join("grey.png")).unwrap(), grey.to_rgb());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn colour_files_are_read_as_grey_by_the_one_luma() {
    let dir = temp_dir("luma");
    // Saturated colours are where BT.601 and BT.709 differ most (green: 150 against 182).
    let rgb = RgbImage::from_fn(3, 1, |x, _| [[255, 0, 0], [0, 255, 0], [0, 0, 255]][x]);
    imaging::write_png(dir.join("c.png"), &rgb).unwrap();
    let grey = imaging::read_gray(dir.join("c.png")).unwrap();
    assert_eq!(grey.data(), &[76, 150, 29]);
    assert_eq!(grey, rgb.to_gray());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn jpeg_files_decode() {
    use image::ImageEncoder;
    let dir = temp_dir("jpeg");
    let rgb = RgbImage::filled(16, 8, 128);
    let mut bytes = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, 95)
        .write_image(rgb.data(), 16, 8, image::ExtendedColorType::Rgb8)
        .unwrap();
    std::fs::write(dir.join("a.jpg"), bytes).unwrap();
    let back = imaging::read_rgb(dir.join("a.jpg")).unwrap();
    assert_eq!(back.size(), (16, 8));
    assert!(back.data().iter().all(|&v| v.abs_diff(128) <= 2));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn pfm_round_trips_with_infinities_and_reads_big_endian() {
    let dir = temp_dir("pfm");
    let img = FloatImage::from_fn(4, 3, |x, y| {
        [if x == y {
            f32::INFINITY
        } else {
            x as f32 * 0.5 - y as f32
        }]
    });
    imaging::write_pfm(dir.join("d.pfm"), img.view()).unwrap();
    let back = imaging::read_pfm(dir.join("d.pfm")).unwrap();
    assert_eq!(back.data(), img.data());
    // Big endian (positive scale), rows bottom to top.
    let mut be = b"Pf\n2 1\n1.0\n".to_vec();
    be.extend_from_slice(&1.5f32.to_be_bytes());
    be.extend_from_slice(&(-2.0f32).to_be_bytes());
    std::fs::write(dir.join("be.pfm"), be).unwrap();
    assert_eq!(imaging::read_pfm(dir.join("be.pfm")).unwrap().data(), &[1.5, -2.0]);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_files_are_named_in_the_error() {
    let dir = temp_dir("bad");
    std::fs::write(dir.join("not.png"), b"hello").unwrap();
    let err = imaging::read_rgb(dir.join("not.png")).unwrap_err();
    assert!(matches!(err, ImageError::Decode { .. }), "{err}");
    assert!(err.to_string().contains("not.png"), "{err}");
    let err = imaging::read_gray(dir.join("missing.png")).unwrap_err();
    assert!(err.to_string().contains("missing.png"), "{err}");
    std::fs::write(dir.join("short.pfm"), b"Pf\n4 4\n-1.0\n\0\0\0\0").unwrap();
    let err = imaging::read_pfm(dir.join("short.pfm")).unwrap_err();
    assert!(
        err.to_string().contains("short.pfm") && err.to_string().contains("raster has 4 bytes"),
        "{err}"
    );
    std::fs::write(dir.join("colour.pfm"), b"PF\n1 1\n-1.0\n").unwrap();
    assert!(imaging::read_pfm(dir.join("colour.pfm"))
        .unwrap_err()
        .to_string()
        .contains("colour PFM"));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_failed_atomic_write_keeps_the_old_file_and_leaves_no_temp_file() {
    let dir = temp_dir("atomic");
    let path = dir.join("keep.txt");
    imaging::write_atomic(&path, b"first").unwrap();
    imaging::write_atomic(&path, b"second").unwrap();
    assert_eq!(std::fs::read(&path).unwrap(), b"second");
    // A folder where the file should go: the rename fails, nothing else changes.
    std::fs::create_dir_all(dir.join("taken")).unwrap();
    std::fs::write(dir.join("taken/inner"), b"x").unwrap();
    assert!(imaging::write_atomic(&dir.join("taken"), b"y").is_err());
    let names: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names.len(), 2, "{names:?}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn buffers_of_the_wrong_length_are_refused() {
    let err = RgbImage::new(4, 4, vec![0; 47]).unwrap_err();
    assert!(err.to_string().contains("needs 48 values, got 47"), "{err}");
    assert!(imaging::GrayView::new(2, 2, &[0; 5]).is_err());
}

#[test]
fn resize_area_matches_block_means_and_fractional_areas() {
    let grey = GrayImage::from_fn(4, 4, |x, y| [(x + 4 * y) as u8 * 10]);
    let half = grey.resize_area(2, 2).unwrap();
    // Block means, rounded half up: (0+10+40+50)/4 = 25.
    assert_eq!(half.data(), &[25, 45, 105, 125]);
    // 3 -> 2 columns: each output covers one and a half input pixels.
    let row = GrayImage::new(3, 1, vec![0, 90, 180]).unwrap();
    assert_eq!(row.resize_area(2, 1).unwrap().data(), &[30, 150]);
    assert!(grey.resize_area(0, 2).is_err());
}

#[test]
fn bilinear_reads_between_centres_and_fades_outside() {
    let img = FloatImage::new(2, 2, vec![0.0, 10.0, 20.0, 30.0]).unwrap();
    assert_eq!(img.bilinear(0.5, 0.5), [15.0]);
    assert_eq!(img.bilinear(1.0, 1.0), [30.0]);
    assert_eq!(img.bilinear(1.5, 1.0), [15.0]); // half of the neighbour is outside
    assert_eq!(img.bilinear(5.0, 0.0), [0.0]);
    assert_eq!(img.view().bilinear_clamped(5.0, -3.0), Some([10.0]));
    assert_eq!(img.view().bilinear_clamped(f64::NAN, 0.0), None);
}

#[test]
fn pair_reading_checks_sizes_and_names_files() {
    let dir = temp_dir("pair");
    imaging::write_png(dir.join("a.png"), &GrayImage::filled(8, 4, 10)).unwrap();
    imaging::write_png(dir.join("b.png"), &GrayImage::filled(7, 4, 20)).unwrap();
    let (l, r) = imaging::read_gray_pair(dir.join("a.png"), dir.join("a.png")).unwrap();
    assert_eq!((l.size(), r.get(3, 2)), ((8, 4), 10));
    let err = imaging::read_gray_pair(dir.join("a.png"), dir.join("b.png")).unwrap_err();
    assert!(
        matches!(
            err,
            ImageError::SizeMismatch {
                left: (8, 4),
                right: (7, 4),
                ..
            }
        ),
        "{err}"
    );
    let err = imaging::read_gray_pair(dir.join("a.png"), dir.join("missing_right.png")).unwrap_err();
    assert!(err.to_string().contains("missing_right.png"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_crop_copies_its_region_and_clips_at_the_border() {
    let image = imaging::GrayImage::from_fn(5, 4, |x, y| [(10 * y + x) as u8]);
    let crop = image.crop(1, 2, 3, 2);
    assert_eq!(crop.size(), (3, 2));
    assert_eq!(crop.data(), &[21, 22, 23, 31, 32, 33]);
    let clipped = image.crop(3, 1, 10, 10);
    assert_eq!(clipped.size(), (2, 3));
    assert_eq!(clipped.data(), &[13, 14, 23, 24, 33, 34]);
    assert_eq!(image.crop(9, 9, 2, 2).size(), (0, 0));
}
