//! Drawing markers: printable marker images and markers rendered into an image through a
//! homography (for tests and synthetic data).

use nalgebra::Matrix3;

use super::dictionary::Dictionary;
use super::imgproc::apply_h;
use super::MarkerError;

/// Whether the marker's unit square (border included; (0, 0) its top-left corner, (1, 1) its
/// bottom-right) is black or white at (u, v); None outside.
fn marker_value(bits: &[Vec<bool>], u: f64, v: f64) -> Option<bool> {
    if !(0.0..1.0).contains(&u) || !(0.0..1.0).contains(&v) {
        return None;
    }
    let cells = bits.len() + 2;
    let c = (u * cells as f64) as usize;
    let r = (v * cells as f64) as usize;
    if r == 0 || c == 0 || r == cells - 1 || c == cells - 1 {
        return Some(false);
    }
    Some(bits[r - 1][c - 1])
}

/// A printable marker: `cell_px` pixels per cell, with a white quiet zone of `quiet_cells`
/// cells around the black border.
pub fn marker_image(
    dictionary: &Dictionary,
    id: usize,
    cell_px: u32,
    quiet_cells: u32,
) -> Result<imaging::GrayImage, MarkerError> {
    if cell_px == 0 {
        return Err(MarkerError::param("cell_px", 0, "must be positive"));
    }
    let bits = dictionary.bits(id)?;
    let cells = bits.len() as u32 + 2;
    let side = (cells + 2 * quiet_cells) * cell_px;
    Ok(imaging::GrayImage::from_fn(side as usize, side as usize, |x, y| {
        let (x, y) = (x as u32, y as u32);
        let cx = (x / cell_px) as i64 - i64::from(quiet_cells);
        let cy = (y / cell_px) as i64 - i64::from(quiet_cells);
        if cx < 0 || cy < 0 || cx >= i64::from(cells) || cy >= i64::from(cells) {
            return [255];
        }
        let u = (cx as f64 + 0.5) / f64::from(cells);
        let v = (cy as f64 + 0.5) / f64::from(cells);
        [if marker_value(&bits, u, v).unwrap_or(true) {
            255
        } else {
            0
        }]
    }))
}

/// Draws marker `id` into `image`: `image_from_marker` maps the marker's unit square (border
/// included, (0, 0) = top-left corner = OpenCV corner 0, (1, 0) = corner 1, (1, 1) = corner 2)
/// to pixel coordinates (pixel centres at integers). Each pixel is the mean of
/// `supersample` x `supersample` samples; pixels whose samples all miss the marker are kept.
/// `black` and `white` are the grey levels of the cells.
pub fn draw_marker(
    image: &mut imaging::GrayImage,
    dictionary: &Dictionary,
    id: usize,
    image_from_marker: &Matrix3<f64>,
    supersample: usize,
    black: u8,
    white: u8,
) -> Result<(), MarkerError> {
    if supersample == 0 {
        return Err(MarkerError::param("supersample", 0, "must be positive"));
    }
    let bits = dictionary.bits(id)?;
    let inv = image_from_marker.try_inverse().ok_or_else(|| {
        MarkerError::param(
            "image_from_marker",
            format!("{image_from_marker:?}"),
            "must be invertible",
        )
    })?;
    let corners: Vec<(f64, f64)> = [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)]
        .iter()
        .map(|&(u, v)| apply_h(image_from_marker, u, v))
        .collect();
    let (w, h) = (image.width() as f64, image.height() as f64);
    let x0 = corners
        .iter()
        .map(|c| c.0)
        .fold(f64::INFINITY, f64::min)
        .floor()
        .max(0.0) as u32;
    let x1 = corners
        .iter()
        .map(|c| c.0)
        .fold(f64::NEG_INFINITY, f64::max)
        .ceil()
        .min(w - 1.0)
        .max(0.0) as u32;
    let y0 = corners
        .iter()
        .map(|c| c.1)
        .fold(f64::INFINITY, f64::min)
        .floor()
        .max(0.0) as u32;
    let y1 = corners
        .iter()
        .map(|c| c.1)
        .fold(f64::NEG_INFINITY, f64::max)
        .ceil()
        .min(h - 1.0)
        .max(0.0) as u32;
    let s = supersample as f64;
    for y in y0..=y1 {
        for x in x0..=x1 {
            let old = f64::from(image.get(x as usize, y as usize));
            let (mut acc, mut hit) = (0.0, 0usize);
            for j in 0..supersample {
                for i in 0..supersample {
                    let px = f64::from(x) - 0.5 + (i as f64 + 0.5) / s;
                    let py = f64::from(y) - 0.5 + (j as f64 + 0.5) / s;
                    let (u, v) = apply_h(&inv, px, py);
                    match marker_value(&bits, u, v) {
                        Some(true) => {
                            acc += f64::from(white);
                            hit += 1;
                        }
                        Some(false) => {
                            acc += f64::from(black);
                            hit += 1;
                        }
                        None => acc += old,
                    }
                }
            }
            if hit > 0 {
                image.set(x as usize, y as usize, (acc / (s * s)).round().clamp(0.0, 255.0) as u8);
            }
        }
    }
    Ok(())
}
