//! Polygon to mask rasterisation, pixel for pixel as pycocotools' `frPoly` does it.
//!
//! COCO ground truth is mostly polygons, but IoU is computed on masks, so the rasteriser decides
//! the numbers: a pixel-centre test would give different areas. The pycocotools method:
//! 1. scale the vertices by 5 and round them to integers (C-style `(int)(5 v + 0.5)`);
//! 2. walk every edge with a DDA along its major axis, producing a dense closed chain of points
//!    one sub-pixel apart;
//! 3. wherever the chain steps from one sub-pixel column to the next, and that step crosses the
//!    centre of an image column, record a boundary at the row just below the chain's
//!    (downscaled, clamped, rounded-up) height;
//! 4. sort the boundaries as column-major pixel indices; the gaps between them are the run
//!    lengths, with coincident boundaries cancelling in pairs.

use super::rle::Rle;
use crate::error::{PerceptionError, Result};

const SCALE: f64 = 5.0;

/// Largest coordinate magnitude rasterised. The boundary walk visits every sub-pixel along each
/// edge, so absurd coordinates would take forever (and overflow pycocotools' `int`s).
pub const MAX_COORDINATE: f64 = 1.0e6;

/// Rasterises one closed polygon given as `[x0, y0, x1, y1, ...]` in pixel coordinates
/// (pixel `(0, 0)` covers `[0, 1) x [0, 1)`). A trailing odd number is ignored.
pub fn polygon_to_rle(xy: &[f64], height: u32, width: u32) -> Result<Rle> {
    let k = xy.len() / 2;
    if k == 0 {
        return Rle::empty(height, width);
    }
    if let Some(v) = xy.iter().find(|v| !v.is_finite() || v.abs() > MAX_COORDINATE) {
        return Err(PerceptionError::InvalidRle(format!(
            "polygon coordinate {v} is not finite or beyond +-{MAX_COORDINATE} pixels"
        )));
    }
    // C's `(int)` truncates toward zero; `as i64` does the same (and saturates).
    let xs: Vec<i64> = (0..=k).map(|j| (SCALE * xy[2 * (j % k)] + 0.5) as i64).collect();
    let ys: Vec<i64> = (0..=k).map(|j| (SCALE * xy[2 * (j % k) + 1] + 0.5) as i64).collect();
    let h = height as i64;
    let w = width as i64;

    // Boundary pixel indices, filled while the dense chain is generated (no need to store it).
    let mut boundaries: Vec<u32> = Vec::new();
    let mut previous: Option<(i64, i64)> = None;
    let mut visit = |u: i64, v: i64| {
        if let Some((pu, pv)) = previous {
            if u != pu {
                let column = if u < pu { u } else { u - 1 };
                let xd = (column as f64 + 0.5) / SCALE - 0.5;
                if xd.floor() == xd && xd >= 0.0 && xd <= (w - 1) as f64 {
                    let row = v.min(pv);
                    let mut yd = (row as f64 + 0.5) / SCALE - 0.5;
                    if yd < 0.0 {
                        yd = 0.0;
                    } else if yd > h as f64 {
                        yd = h as f64;
                    }
                    let yd = yd.ceil();
                    boundaries.push((xd as i64 * h + yd as i64) as u32);
                }
            }
        }
        previous = Some((u, v));
    };

    for j in 0..k {
        let (mut x0, mut x1, mut y0, mut y1) = (xs[j], xs[j + 1], ys[j], ys[j + 1]);
        let dx = (x1 - x0).abs();
        let dy = (y0 - y1).abs();
        // Always interpolate from the lower end so rounding is the same in both directions.
        let flip = (dx >= dy && x0 > x1) || (dx < dy && y0 > y1);
        if flip {
            std::mem::swap(&mut x0, &mut x1);
            std::mem::swap(&mut y0, &mut y1);
        }
        if dx >= dy {
            // dx == dy == 0 is a repeated vertex: its single point shares its column with both
            // neighbours, so it never makes a boundary and the slope does not matter.
            let s = if dx == 0 { 0.0 } else { (y1 - y0) as f64 / dx as f64 };
            for d in 0..=dx {
                let t = if flip { dx - d } else { d };
                visit(t + x0, (y0 as f64 + s * t as f64 + 0.5) as i64);
            }
        } else {
            let s = (x1 - x0) as f64 / dy as f64;
            for d in 0..=dy {
                let t = if flip { dy - d } else { d };
                visit((x0 as f64 + s * t as f64 + 0.5) as i64, t + y0);
            }
        }
    }

    boundaries.push((h * w) as u32);
    boundaries.sort_unstable();
    let mut previous_index = 0u32;
    let gaps: Vec<u32> = boundaries
        .iter()
        .map(|&b| {
            let gap = b - previous_index;
            previous_index = b;
            gap
        })
        .collect();
    // Coincident boundaries (gap 0) cancel: drop the pair and join the runs around them.
    let mut counts = Vec::with_capacity(gaps.len());
    counts.push(gaps[0]);
    let mut j = 1;
    while j < gaps.len() {
        if gaps[j] > 0 {
            counts.push(gaps[j]);
            j += 1;
        } else {
            j += 1;
            if j < gaps.len() {
                if let Some(last) = counts.last_mut() {
                    *last += gaps[j];
                }
                j += 1;
            }
        }
    }
    Rle::new(height, width, counts)
}

/// Rasterises a multi-part polygon (COCO `segmentation: [[...], [...]]`) as the union of its
/// parts, as pycocotools' `annToRLE` does.
pub fn polygons_to_rle(polygons: &[Vec<f64>], height: u32, width: u32) -> Result<Rle> {
    let mut parts = polygons
        .iter()
        .map(|p| polygon_to_rle(p, height, width))
        .collect::<Result<Vec<_>>>()?;
    if parts.len() > 1 {
        return Rle::merge(&parts, false);
    }
    // One part is kept exactly as rasterised (pycocotools' merge of one mask is a copy).
    match parts.pop() {
        Some(only) => Ok(only),
        None => Rle::empty(height, width),
    }
}

/// The mask of a box `[x, y, w, h]`, rasterised as its four-corner polygon (pycocotools'
/// `frBbox`, also what `loadRes` substitutes for a box-only detection in `segm` evaluation).
pub fn bbox_to_rle(bbox: &[f64; 4], height: u32, width: u32) -> Result<Rle> {
    let (x0, y0) = (bbox[0], bbox[1]);
    let (x1, y1) = (bbox[0] + bbox[2], bbox[1] + bbox[3]);
    polygon_to_rle(&[x0, y0, x0, y1, x1, y1, x1, y0], height, width)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn triangle_matches_pycocotools() {
        // pycocotools: frPyObjects([[1,1,5,1,3,4]], 6, 7) -> counts b'7151O00O<'
        let r = polygon_to_rle(&[1.0, 1.0, 5.0, 1.0, 3.0, 4.0], 6, 7).unwrap();
        assert_eq!(r.to_compressed(), "7151O00O<");
        assert_eq!(r.area(), 6);
    }

    #[test]
    fn absurd_coordinates_are_refused_not_walked() {
        assert!(polygon_to_rle(&[0.0, 0.0, 1e12, 0.0, 0.0, 5.0], 6, 7).is_err());
        assert!(polygon_to_rle(&[0.0, 0.0, f64::NAN, 0.0, 0.0, 5.0], 6, 7).is_err());
    }

    #[test]
    fn box_polygon_covers_whole_pixels() {
        let r = bbox_to_rle(&[2.0, 1.0, 3.0, 2.0], 8, 8).unwrap();
        assert_eq!(r.area(), 6);
        assert_eq!(r.bbox(), [2.0, 1.0, 3.0, 2.0]);
    }
}
