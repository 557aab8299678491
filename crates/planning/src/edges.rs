//! The paper's edge points: pixels of one tissue paired with the nearest pixel of the other
//! (a KD-tree query), and the point of peak disparity between the two.

use stereo::{Disparity, GrayImage};

use crate::index::PointIndex;

/// Pixels of `class` with a 4-neighbour of another class (image borders do not count).
fn contour(labels: &GrayImage, class: u8) -> Vec<[f64; 2]> {
    let (w, h) = (labels.width(), labels.height());
    let data = labels.data();
    let mut out = Vec::new();
    for y in 0..h {
        for x in 0..w {
            if data[y * w + x] != class {
                continue;
            }
            let other = |xx: usize, yy: usize| data[yy * w + xx] != class;
            let edge = (x > 0 && other(x - 1, y))
                || (x + 1 < w && other(x + 1, y))
                || (y > 0 && other(x, y - 1))
                || (y + 1 < h && other(x, y + 1));
            if edge {
                out.push([x as f64, y as f64]);
            }
        }
    }
    out
}

/// Median of the valid disparities in the 3x3 block around a pixel (SGM's single-pixel
/// noise must not decide where the peak is).
fn local_disparity(disparity: &Disparity, x: usize, y: usize) -> Option<f32> {
    let (w, h) = disparity.size();
    let mut vals: Vec<f32> = Vec::with_capacity(9);
    for yy in y.saturating_sub(1)..(y + 2).min(h) {
        for xx in x.saturating_sub(1)..(x + 2).min(w) {
            if let Some(d) = disparity.get(xx, yy) {
                vals.push(d);
            }
        }
    }
    if vals.is_empty() {
        return None;
    }
    vals.sort_unstable_by(f32::total_cmp);
    Some(vals[vals.len() / 2])
}

/// Edge points (sub-pixel image positions) between tissues `a` and `b`: every contour pixel
/// of `a` with a contour pixel of `b` within `max_gap_px` gives one, at the midpoint when the
/// two touch, else at the peak disparity on the segment between them (a segment crossing a
/// third class, such as an instrument, gives none).
pub(crate) fn edge_points(
    labels: &GrayImage,
    [a, b]: [u8; 2],
    disparity: &Disparity,
    max_gap_px: f64,
) -> Vec<[f64; 2]> {
    let from = contour(labels, a);
    let to = contour(labels, b);
    let index = PointIndex::new(&to);
    let mut out = Vec::with_capacity(from.len());
    for p in &from {
        let Some((j, dist)) = index.nearest(p) else {
            continue;
        };
        if dist > max_gap_px {
            continue;
        }
        let q = to[j];
        let mid = [0.5 * (p[0] + q[0]), 0.5 * (p[1] + q[1])];
        if dist <= 1.5 {
            out.push(mid);
            continue;
        }
        // A gap between the masks: the boundary is where the surface peaks between them (the
        // ridge the raised tissue meets the other along), ties resolved towards the midpoint.
        // Only across unlabelled pixels (class 0): across an instrument the boundary is hidden.
        let steps = dist.ceil() as usize;
        let (w, data) = (labels.width(), labels.data());
        let hidden = (0..=steps).any(|s| {
            let t = s as f64 / steps as f64;
            let (x, y) = (
                (p[0] + t * (q[0] - p[0])).round() as usize,
                (p[1] + t * (q[1] - p[1])).round() as usize,
            );
            let class = data[y * w + x];
            class != 0 && class != a && class != b
        });
        if hidden {
            continue;
        }
        let mut best: Option<(f32, f64, [f64; 2])> = None;
        for s in 0..=steps {
            let t = s as f64 / steps as f64;
            let pt = [p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])];
            let Some(d) = local_disparity(disparity, pt[0].round() as usize, pt[1].round() as usize) else {
                continue;
            };
            let off_mid = (t - 0.5).abs();
            let better = match best {
                None => true,
                Some((bd, bo, _)) => d > bd || (d == bd && off_mid < bo),
            };
            if better {
                best = Some((d, off_mid, pt));
            }
        }
        out.push(best.map_or(mid, |(_, _, pt)| pt));
    }
    out
}
