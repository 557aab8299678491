//! PFM and PLY files.

use std::path::PathBuf;
use stereo::{read_pfm, write_pfm, write_ply, Disparity, PlyFormat, RectifiedStereo, RgbImage, StereoError};

fn tmp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("stereo_{tag}_{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn sample_disparity() -> Disparity {
    let (w, h) = (7, 5);
    let data = (0..w * h)
        .map(|i| {
            if i % 6 == 0 {
                f32::INFINITY
            } else {
                i as f32 * 0.37 - 4.0
            }
        })
        .collect();
    Disparity::new(w, h, data).unwrap()
}

#[test]
fn pfm_round_trip_is_exact_and_keeps_invalid() {
    let dir = tmp_dir("pfm");
    let p = dir.join("disp.pfm");
    let d = sample_disparity();
    write_pfm(&p, &d).unwrap();
    let back = read_pfm(&p).unwrap();
    assert_eq!(back.size(), d.size());
    assert!(d
        .data()
        .iter()
        .zip(back.data())
        .all(|(a, b)| a.to_bits() == b.to_bits()));
    // No temp file is left behind.
    assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn pfm_layout_is_middlebury() {
    let dir = tmp_dir("pfm_layout");
    let p = dir.join("d.pfm");
    let d = Disparity::new(2, 2, vec![1.0, 2.0, 3.0, f32::INFINITY]).unwrap();
    write_pfm(&p, &d).unwrap();
    let bytes = std::fs::read(&p).unwrap();
    let header = b"Pf\n2 2\n-1.0\n";
    assert_eq!(&bytes[..header.len()], header);
    let body: Vec<f32> = bytes[header.len()..]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    // Bottom row first.
    assert_eq!(body, vec![3.0, f32::INFINITY, 1.0, 2.0]);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn pfm_big_endian_and_nan_are_read() {
    let dir = tmp_dir("pfm_be");
    let p = dir.join("be.pfm");
    let mut bytes = b"Pf\n2 1\n1.0\n".to_vec();
    bytes.extend_from_slice(&5.5f32.to_be_bytes());
    bytes.extend_from_slice(&f32::NAN.to_be_bytes());
    std::fs::write(&p, bytes).unwrap();
    let d = read_pfm(&p).unwrap();
    assert_eq!(d.get(0, 0), Some(5.5));
    assert_eq!(d.data()[1], f32::INFINITY);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn malformed_pfm_is_rejected_with_reason() {
    let dir = tmp_dir("pfm_bad");
    let cases: [(&str, &[u8]); 4] = [
        ("colour.pfm", b"PF\n1 1\n-1.0\n\0\0\0\0\0\0\0\0\0\0\0\0"),
        ("short.pfm", b"Pf\n2 2\n-1.0\n\0\0\0\0"),
        ("magic.pfm", b"P5\n1 1\n255\n\0"),
        ("header.pfm", b"Pf\n2"),
    ];
    for (name, bytes) in cases {
        let p = dir.join(name);
        std::fs::write(&p, bytes).unwrap();
        let err = read_pfm(&p).unwrap_err();
        assert!(matches!(err, StereoError::Image(imaging::ImageError::Pfm { .. })), "{name}: {err:?}");
        assert!(err.to_string().contains(name), "{err}");
    }
    assert!(matches!(read_pfm(dir.join("absent.pfm")), Err(StereoError::Image(imaging::ImageError::Io { .. }))));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn ply_binary_and_ascii_hold_the_known_points() {
    let dir = tmp_dir("ply");
    let cam = RectifiedStereo {
        fx_px: 500.0,
        fy_px: 500.0,
        cx_px: 3.0,
        cy_px: 2.0,
        baseline_m: 0.005,
        doffs_px: 0.0,
    };
    let d = sample_disparity();
    let pts = stereo::reconstruct(&d, &cam).unwrap();
    let known = pts.points().iter().filter(|p| p.is_some()).count();
    // Negative disparities and +inf are not triangulated.
    assert_eq!(known, d.data().iter().filter(|v| v.is_finite() && **v > 0.0).count());
    let colours = RgbImage::new(7, 5, (0..7 * 5 * 3).map(|i| i as u8).collect()).unwrap();

    let bin = dir.join("c.ply");
    write_ply(&bin, &pts, Some(&colours), PlyFormat::BinaryLittleEndian, "m").unwrap();
    let bytes = std::fs::read(&bin).unwrap();
    let end = b"end_header\n";
    let pos = bytes.windows(end.len()).position(|w| w == end).unwrap() + end.len();
    let header = std::str::from_utf8(&bytes[..pos]).unwrap();
    assert!(header.contains(&format!("element vertex {known}\n")));
    assert!(header.contains("format binary_little_endian 1.0"));
    assert!(
        header.contains("comment frame C (left rectified camera), unit: m\n"),
        "{header}"
    );
    assert_eq!(bytes.len() - pos, known * 15);
    // First vertex equals the first known point.
    let first = pts.points().iter().flatten().next().unwrap();
    let x = f32::from_le_bytes([bytes[pos], bytes[pos + 1], bytes[pos + 2], bytes[pos + 3]]);
    assert_eq!(x, first[0]);

    let ascii = dir.join("c_ascii.ply");
    write_ply(&ascii, &pts, None, PlyFormat::Ascii, "board squares").unwrap();
    let text = std::fs::read_to_string(&ascii).unwrap();
    assert!(text.contains("unit: board squares\n"), "{text}");
    let body: Vec<&str> = text.split("end_header\n").nth(1).unwrap().lines().collect();
    assert_eq!(body.len(), known);
    assert_eq!(body[0].split(' ').count(), 3);

    let wrong = RgbImage::new(6, 5, vec![0; 6 * 5 * 3]).unwrap();
    assert!(matches!(
        write_ply(dir.join("x.ply"), &pts, Some(&wrong), PlyFormat::Ascii, "m"),
        Err(StereoError::SizeMismatch { .. })
    ));
    // The unit goes into the header: one non-empty line.
    for unit in ["", "m\nend_header"] {
        assert!(matches!(
            write_ply(dir.join("x.ply"), &pts, None, PlyFormat::Ascii, unit),
            Err(StereoError::InvalidParameter {
                name: "length_unit",
                ..
            })
        ));
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn disparity_picture_maps_range_and_invalid() {
    let d = Disparity::new(4, 1, vec![0.0, 10.0, 20.0, f32::INFINITY]).unwrap();
    let g = d.to_gray_image(0.0, 20.0);
    assert_eq!(g.data(), &[1, 128, 255, 0]);
}
