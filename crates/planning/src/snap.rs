//! The tissue labels near their boundary, decided again by colour. A segmentation network sees
//! the image at a fraction of its resolution and its masks' edge can sit several pixels to
//! one side of the visible edge between two tissues (a millimetre at the working distance);
//! the colours of the two tissues, a little away from the edge on either side, say where it
//! is. Each pixel of either tissue within `band_px` of the other takes the tissue whose local
//! mean colour it is nearer: the means of each tissue's pixels between `band_px` and
//! `3 band_px` from the other, over the 3x3 cells of `CELL_PX` around the pixel (the light
//! falls off across the view, so global means would not do).
//!
//! ```
//! use planning::snap_to_colour;
//! use stereo::{GrayImage, RgbImage};
//! // Tissue 1 (red) left of column 40, tissue 2 (white) right of it; the labels put the
//! // boundary at column 34.
//! let (w, h) = (80, 40);
//! let rgb: Vec<u8> = (0..w * h).flat_map(|i| if i % w < 40 { [200, 60, 60] } else { [230, 230, 220] }).collect();
//! let image = RgbImage::new(w, h, rgb)?;
//! let labels = GrayImage::new(w, h, (0..w * h).map(|i| if i % w < 34 { 1 } else { 2 }).collect())?;
//! let (snapped, changed) = snap_to_colour(&labels, [1, 2], &image, 10)?;
//! assert_eq!(changed, 6 * h);
//! assert!((0..h).all(|y| snapped.get(39, y) == 1 && snapped.get(40, y) == 2));
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use stereo::{GrayImage, RgbImage};

use crate::error::{invalid, Result};

/// Side of the cells the local colour means are kept in, pixels.
const CELL_PX: usize = 32;
/// Fewer sure pixels of a tissue than this around a pixel: its label stays.
const MIN_SAMPLES: u32 = 24;

/// Distance (chamfer 3-4, in pixels) from every pixel to the nearest pixel of `class`, capped.
fn distance_to(labels: &GrayImage, class: u8, cap: f64) -> Vec<f32> {
    let (w, h) = (labels.width(), labels.height());
    let far = (cap * 3.0 + 8.0) as u32;
    let mut d: Vec<u32> = labels
        .data()
        .iter()
        .map(|&c| if c == class { 0 } else { far })
        .collect();
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let mut v = d[i];
            if x > 0 {
                v = v.min(d[i - 1] + 3);
            }
            if y > 0 {
                v = v.min(d[i - w] + 3);
                if x > 0 {
                    v = v.min(d[i - w - 1] + 4);
                }
                if x + 1 < w {
                    v = v.min(d[i - w + 1] + 4);
                }
            }
            d[i] = v;
        }
    }
    for y in (0..h).rev() {
        for x in (0..w).rev() {
            let i = y * w + x;
            let mut v = d[i];
            if x + 1 < w {
                v = v.min(d[i + 1] + 3);
            }
            if y + 1 < h {
                v = v.min(d[i + w] + 3);
                if x + 1 < w {
                    v = v.min(d[i + w + 1] + 4);
                }
                if x > 0 {
                    v = v.min(d[i + w - 1] + 4);
                }
            }
            d[i] = v;
        }
    }
    d.into_iter().map(|v| v as f32 / 3.0).collect()
}

/// See the module docs: the labels with the band around the boundary of `tissues` decided by
/// colour, and how many pixels changed tissue.
pub fn snap_to_colour(
    labels: &GrayImage,
    tissues: [u8; 2],
    image: &RgbImage,
    band_px: usize,
) -> Result<(GrayImage, usize)> {
    let (w, h) = (labels.width(), labels.height());
    if image.size() != (w, h) {
        let (iw, ih) = image.size();
        return Err(invalid(
            "image",
            format!("{iw}x{ih} (labels {w}x{h})"),
            "must be the labels' size",
        ));
    }
    if band_px == 0 {
        return Err(invalid("band_px", band_px, "must be at least 1 pixel"));
    }
    if tissues[0] == tissues[1] {
        return Err(invalid(
            "tissues",
            format!("{tissues:?}"),
            "must be two different classes",
        ));
    }
    let band = band_px as f32;
    let near = [
        distance_to(labels, tissues[1], 3.0 * band_px as f64),
        distance_to(labels, tissues[0], 3.0 * band_px as f64),
    ];
    let side = |c: u8| tissues.iter().position(|&t| t == c);
    let (cw, ch) = (w.div_ceil(CELL_PX), h.div_ceil(CELL_PX));
    // Per cell and tissue: colour sums and counts of its sure pixels.
    let mut sums = vec![[[0u64; 3]; 2]; cw * ch];
    let mut counts = vec![[0u32; 2]; cw * ch];
    let rgb = image.data();
    for (i, &c) in labels.data().iter().enumerate() {
        let Some(k) = side(c) else { continue };
        let d = near[k][i];
        if d > band && d <= 3.0 * band {
            let cell = (i / w / CELL_PX) * cw + (i % w) / CELL_PX;
            for (s, &v) in sums[cell][k].iter_mut().zip(&rgb[3 * i..3 * i + 3]) {
                *s += u64::from(v);
            }
            counts[cell][k] += 1;
        }
    }
    let mut out = labels.data().to_vec();
    let mut changed = 0;
    for (i, &c) in labels.data().iter().enumerate() {
        let Some(k) = side(c) else { continue };
        if near[k][i] > band {
            continue;
        }
        let (cx, cy) = ((i % w) / CELL_PX, i / w / CELL_PX);
        let mut mean = [[0.0f64; 3]; 2];
        let mut n = [0u32; 2];
        for y in cy.saturating_sub(1)..(cy + 2).min(ch) {
            for x in cx.saturating_sub(1)..(cx + 2).min(cw) {
                for t in 0..2 {
                    n[t] += counts[y * cw + x][t];
                    for (m, &s) in mean[t].iter_mut().zip(&sums[y * cw + x][t]) {
                        *m += s as f64;
                    }
                }
            }
        }
        if n.iter().any(|&n| n < MIN_SAMPLES) {
            continue;
        }
        let p = &rgb[3 * i..3 * i + 3];
        let d2 = |t: usize| -> f64 {
            (0..3)
                .map(|j| (f64::from(p[j]) - mean[t][j] / f64::from(n[t])).powi(2))
                .sum()
        };
        let other = 1 - k;
        if d2(other) < d2(k) {
            out[i] = tissues[other];
            changed += 1;
        }
    }
    let out = GrayImage::new(w, h, out).expect("the labels' own size");
    Ok((out, changed))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn distances_are_chamfer_pixels() {
        let labels = GrayImage::new(9, 1, vec![0, 0, 0, 0, 1, 0, 0, 0, 0]).unwrap();
        let d = distance_to(&labels, 1, 10.0);
        assert_eq!(d, vec![4.0, 3.0, 2.0, 1.0, 0.0, 1.0, 2.0, 3.0, 4.0]);
    }

    #[test]
    fn other_classes_stay_and_a_labelled_edge_on_the_colour_edge_does_not_move() {
        // Red left of 40, white right; the labels agree; an instrument (class 5) band in the
        // middle rows stays as it is.
        let (w, h) = (80, 60);
        let rgb: Vec<u8> = (0..w * h)
            .flat_map(|i| if i % w < 40 { [200, 60, 60] } else { [230, 230, 220] })
            .collect();
        let image = RgbImage::new(w, h, rgb).unwrap();
        let labels: Vec<u8> = (0..w * h)
            .map(|i| match (i % w, i / w) {
                (_, 28..=31) => 5,
                (x, _) if x < 40 => 1,
                _ => 2,
            })
            .collect();
        let labels = GrayImage::new(w, h, labels).unwrap();
        let (snapped, changed) = snap_to_colour(&labels, [1, 2], &image, 8).unwrap();
        assert_eq!(changed, 0);
        assert_eq!(snapped, labels);
        assert!(snap_to_colour(&labels, [1, 1], &image, 8).is_err());
        assert!(snap_to_colour(&labels, [1, 2], &image, 0).is_err());
    }
}
