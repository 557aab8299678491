//! Photometric refinement of an edge point's disparity on the rectified pair: SGM's census
//! windows straddle the crest where the view grazes it and pull its disparity towards the
//! tissue behind; matching again with the pixels of the near layer only (zero-mean normalised
//! cross-correlation on the window fit's slanted plane) removes that pull.

use stereo::GrayImage;

/// The two rectified views, grey.
#[derive(Debug, Clone, Copy)]
pub struct RectifiedPair<'a> {
    pub left: &'a GrayImage,
    pub right: &'a GrayImage,
}

/// The refined disparity at `(u, v)`, or `None` where the support is too small or the match
/// too weak to trust (the caller keeps the window's estimate).
#[allow(clippy::too_many_arguments)]
pub(crate) fn refine(
    pair: &RectifiedPair<'_>,
    labels: &GrayImage,
    classes: &[u8],
    [u, v]: [f64; 2],
    d0: f64,
    gradient: [f64; 2],
    radius_px: usize,
    search_px: f64,
) -> Option<f64> {
    let (w, h) = (pair.left.width(), pair.left.height());
    let (left, right, label) = (pair.left.data(), pair.right.data(), labels.data());
    let (cu, cv) = (u.round() as i64, v.round() as i64);
    let r = radius_px as i64;
    let mut support: Vec<(usize, usize, f64)> = Vec::new();
    for y in (cv - r).max(0)..=(cv + r).min(h as i64 - 1) {
        for x in (cu - r).max(0)..=(cu + r).min(w as i64 - 1) {
            let (xu, yu) = (x as usize, y as usize);
            if classes.contains(&label[yu * w + xu]) {
                let d = d0 + gradient[0] * (x as f64 - u) + gradient[1] * (y as f64 - v);
                support.push((xu, yu, d));
            }
        }
    }
    if support.len() < 15 {
        return None;
    }
    let a: Vec<f64> = support.iter().map(|&(x, y, _)| left[y * w + x] as f64).collect();
    let mean_a = a.iter().sum::<f64>() / a.len() as f64;
    let var_a: f64 = a.iter().map(|x| (x - mean_a).powi(2)).sum();
    if var_a < 1e-6 {
        return None;
    }
    let sample = |x: f64, y: usize| -> Option<f64> {
        if x < 0.0 || x > (w - 1) as f64 {
            return None;
        }
        let x0 = x.floor() as usize;
        let t = x - x0 as f64;
        let x1 = (x0 + 1).min(w - 1);
        Some(right[y * w + x0] as f64 * (1.0 - t) + right[y * w + x1] as f64 * t)
    };
    let step = 0.05;
    let n = (search_px / step).round() as i64;
    let mut scores = Vec::with_capacity((2 * n + 1) as usize);
    for k in -n..=n {
        let delta = k as f64 * step;
        let mut b = Vec::with_capacity(support.len());
        for &(x, y, d) in &support {
            b.push(sample(x as f64 - d - delta, y)?);
        }
        let mean_b = b.iter().sum::<f64>() / b.len() as f64;
        let (mut cov, mut var_b) = (0.0, 0.0);
        for (ai, bi) in a.iter().zip(&b) {
            cov += (ai - mean_a) * (bi - mean_b);
            var_b += (bi - mean_b).powi(2);
        }
        scores.push(cov / (var_a * var_b).sqrt().max(1e-9));
    }
    let (best, &score) = scores.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1))?;
    if score < 0.6 || best == 0 || best == scores.len() - 1 {
        return None;
    }
    let (sm, s0, sp) = (scores[best - 1], scores[best], scores[best + 1]);
    let denom = sm - 2.0 * s0 + sp;
    let frac = if denom < 0.0 { 0.5 * (sm - sp) / denom } else { 0.0 };
    Some(d0 + ((best as i64 - n) as f64 + frac.clamp(-0.5, 0.5)) * step)
}
