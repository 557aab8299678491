//! The hook tip's own disparity, matched on the instrument's pixels only.
//!
//! A hook is a few pixels thick: SGM's census windows around its tip hold more tissue than
//! metal, and the smoothness term pulls the tip's disparity towards the tissue behind it
//! (measured on the simulator at 320x256: 0.5-1 px too small, 2-4 mm too deep, when the tip is
//! a few mm above the tissue). Matching only the pixels the perception model calls instrument,
//! near the tip, along the rectified row, has no background in it: zero-mean normalised
//! cross-correlation over those pixels, sampled in the right image with bilinear interpolation
//! at quarter-pixel steps, refined by a parabola through the best three.

use imaging::GrayImage;

/// How the tip is matched.
#[derive(Clone, Debug, PartialEq)]
pub struct TipMatch {
    /// Instrument pixels within this distance of the tip (each axis) are matched, pixels.
    pub radius_px: usize,
    /// Fewer instrument pixels than this near the tip: no disparity.
    pub min_pixels: usize,
    /// Correlation below this at the best disparity: no disparity.
    pub min_zncc: f64,
}

impl Default for TipMatch {
    fn default() -> Self {
        Self {
            radius_px: 6,
            min_pixels: 12,
            min_zncc: 0.85,
        }
    }
}

/// The disparity (left column minus right column) of the instrument pixels around `tip_px`
/// within `range_px` (inclusive), or `None` where too few pixels, too weak a match or a best
/// match at the end of the range (the true one may lie beyond).
pub fn match_tip(
    left: &GrayImage,
    right: &GrayImage,
    instrument: &[bool],
    tip_px: [f64; 2],
    range_px: [f64; 2],
    params: &TipMatch,
) -> Option<f64> {
    let (w, h) = (left.width(), left.height());
    if !tip_px.iter().all(|v| v.is_finite()) || !range_px.iter().all(|v| v.is_finite()) {
        return None;
    }
    if instrument.len() != w * h || right.size() != (w, h) || range_px[0] >= range_px[1] {
        return None;
    }
    let (u, v) = (tip_px[0].round() as isize, tip_px[1].round() as isize);
    let r = params.radius_px as isize;
    let mut pixels: Vec<(usize, usize, f64)> = Vec::new();
    for y in (v - r).max(0)..=(v + r).min(h as isize - 1) {
        for x in (u - r).max(0)..=(u + r).min(w as isize - 1) {
            let (x, y) = (x as usize, y as usize);
            if instrument[y * w + x] {
                pixels.push((x, y, f64::from(left.get(x, y))));
            }
        }
    }
    if pixels.len() < params.min_pixels.max(3) {
        return None;
    }
    let n = pixels.len() as f64;
    let mean_l = pixels.iter().map(|p| p.2).sum::<f64>() / n;
    let var_l = pixels.iter().map(|p| (p.2 - mean_l).powi(2)).sum::<f64>();
    if var_l < 1e-6 * n {
        return None;
    }
    let step = 0.25;
    let count = ((range_px[1] - range_px[0]) / step).floor() as usize + 1;
    let mut scores = Vec::with_capacity(count);
    let mut values = vec![0.0; pixels.len()];
    for k in 0..count {
        let d = range_px[0] + k as f64 * step;
        let mut inside = true;
        for (value, &(x, y, _)) in values.iter_mut().zip(&pixels) {
            let xr = x as f64 - d;
            if xr < 0.0 || xr > (w - 1) as f64 {
                inside = false;
                break;
            }
            let x0 = xr.floor() as usize;
            let x1 = (x0 + 1).min(w - 1);
            let t = xr - x0 as f64;
            *value = (1.0 - t) * f64::from(right.get(x0, y)) + t * f64::from(right.get(x1, y));
        }
        if !inside {
            scores.push(f64::NEG_INFINITY);
            continue;
        }
        let mean_r = values.iter().sum::<f64>() / n;
        let (mut cross, mut var_r) = (0.0, 0.0);
        for (value, p) in values.iter().zip(&pixels) {
            cross += (p.2 - mean_l) * (value - mean_r);
            var_r += (value - mean_r).powi(2);
        }
        scores.push(if var_r > 0.0 {
            cross / (var_l * var_r).sqrt()
        } else {
            0.0
        });
    }
    let (best, &score) = scores.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1))?;
    if score < params.min_zncc || best == 0 || best + 1 == count {
        return None;
    }
    let (a, b, c) = (scores[best - 1], score, scores[best + 1]);
    let denom = a - 2.0 * b + c;
    let offset = if denom < 0.0 {
        (0.5 * (a - c) / denom).clamp(-0.5, 0.5)
    } else {
        0.0
    };
    Some(range_px[0] + (best as f64 + offset) * step)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A thin bright bar (4 px, soft 1 px edges as a renderer's anti-aliasing leaves them) at
    /// disparity 7.3 px over a textured background at 3 px.
    fn scene() -> (GrayImage, GrayImage, Vec<bool>) {
        let (w, h) = (64, 32);
        let texture = |x: f64, y: f64| 80.0 + 40.0 * (0.7 * x).sin() * (0.45 * y).cos();
        // How much of the pixel at (x, y) the bar covers.
        let cover = |x: f64, y: f64| (2.5 - (x - 30.0 - 0.3 * y).abs()).clamp(0.0, 1.0);
        let intensity = |x: f64, y: f64, d_bar: f64, d_bg: f64| {
            let (xb, xg) = (x + d_bar, x + d_bg);
            let c = cover(xb, y);
            c * (170.0 + 25.0 * (0.9 * xb).sin() + y) + (1.0 - c) * texture(xg, y)
        };
        let left = GrayImage::from_fn(w, h, |x, y| [intensity(x as f64, y as f64, 0.0, 0.0).round() as u8]);
        let right = GrayImage::from_fn(w, h, |x, y| [intensity(x as f64, y as f64, 7.3, 3.0).round() as u8]);
        let mask = (0..w * h)
            .map(|i| cover((i % w) as f64, (i / w) as f64) > 0.5)
            .collect();
        (left, right, mask)
    }

    #[test]
    fn the_bar_is_matched_on_its_own_pixels_not_the_background() {
        let (left, right, mask) = scene();
        let d = match_tip(&left, &right, &mask, [35.0, 16.0], [4.0, 11.0], &TipMatch::default()).unwrap();
        assert!((d - 7.3).abs() < 0.3, "{d}");
    }

    #[test]
    fn no_pixels_or_a_peak_at_the_range_end_give_none() {
        let (left, right, mask) = scene();
        let none = vec![false; mask.len()];
        assert_eq!(
            match_tip(&left, &right, &none, [35.0, 16.0], [4.0, 11.0], &TipMatch::default()),
            None
        );
        // The true disparity lies beyond the range searched.
        assert_eq!(
            match_tip(&left, &right, &mask, [35.0, 16.0], [1.0, 5.0], &TipMatch::default()),
            None
        );
        assert_eq!(
            match_tip(
                &left,
                &right,
                &mask,
                [f64::NAN, 16.0],
                [4.0, 11.0],
                &TipMatch::default()
            ),
            None
        );
    }
}
