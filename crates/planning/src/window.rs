//! Disparity at an edge point from the window around it: a robust quadratic surface fitted
//! to the window's valid tissue pixels, evaluated at the sub-pixel edge point.
//!
//! Why not the paper's mean of the window's 3D points: a mean over a window straddling the
//! ridge is biased away from the camera, and one wrong SGM cluster moves it by millimetres
//! (the baseline's 65.9 mm). Disparity is affine in the pixel position over a plane in 3D, so
//! a quadratic in `(u, v)` follows the surface closely, and fitting in disparity keeps SGM's
//! noise the same size everywhere.

use stereo::{Disparity, GrayImage};

use crate::fit::{robust_fit, RobustFit};
use crate::params::BoundaryParams;

/// The window's estimate and the evidence behind it.
#[derive(Debug, Clone, Copy)]
pub(crate) struct WindowFit {
    pub disparity_px: f64,
    /// Disparity change per pixel along `u` and `v` at the edge point.
    pub gradient_px: [f64; 2],
    /// The tissue whose pixels made the estimate, where the window held two layers.
    pub support: Option<u8>,
    /// Valid tissue pixels over the window's nominal pixel count.
    pub valid_fraction: f64,
    /// Inliers of the fit over the valid pixels.
    pub inlier_fraction: f64,
    pub rms_px: f64,
}

/// Why a window gave no estimate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum WindowReject {
    /// Too few valid tissue pixels.
    Sparse,
    /// The pixels do not agree on one smooth surface.
    Residual,
}

/// Fits the window of `params.window_px` around `(u, v)`.
pub(crate) fn fit_window(
    labels: &GrayImage,
    tissues: [u8; 2],
    disparity: &Disparity,
    [u, v]: [f64; 2],
    params: &BoundaryParams,
) -> Result<WindowFit, WindowReject> {
    let (w, h) = disparity.size();
    let n = params.window_px;
    let half = n as f64 / 2.0;
    let x0 = (u - half + 0.5).floor() as i64;
    let y0 = (v - half + 0.5).floor() as i64;
    let mut rows: Vec<([f64; 6], f64)> = Vec::with_capacity(n * n);
    let mut side: Vec<bool> = Vec::with_capacity(n * n);
    let label = labels.data();
    for y in y0.max(0)..(y0 + n as i64).min(h as i64) {
        for x in x0.max(0)..(x0 + n as i64).min(w as i64) {
            let (xu, yu) = (x as usize, y as usize);
            let class = label[yu * w + xu];
            if !tissues.contains(&class) {
                continue;
            }
            let Some(d) = disparity.get(xu, yu) else {
                continue;
            };
            let (dx, dy) = ((x as f64 - u) / half, (y as f64 - v) / half);
            rows.push(([1.0, dx, dy, dx * dx, dx * dy, dy * dy], d as f64));
            side.push(class == tissues[0]);
        }
    }
    let nominal = (n * n) as f64;
    let valid_fraction = rows.len() as f64 / nominal;
    if valid_fraction < params.min_valid_fraction || rows.len() < 12 {
        return Err(WindowReject::Sparse);
    }
    let sigmas = params.outlier_sigmas;
    let band = (sigmas * params.max_window_rms_px).max(1.0);
    // A quadratic where the pixels span the window, a plane where they lie on a band.
    let fit = |rows: &[([f64; 6], f64)]| {
        robust_fit(rows, sigmas, params.min_sigma_px, band).or_else(|| {
            let plane: Vec<([f64; 3], f64)> = rows.iter().map(|(x, y)| ([x[0], x[1], x[2]], *y)).collect();
            robust_fit(&plane, sigmas, params.min_sigma_px, band).map(|f| RobustFit {
                coef: [f.coef[0], f.coef[1], f.coef[2], 0.0, 0.0, 0.0],
                inlier: f.inlier,
                inliers: f.inliers,
                rms: f.rms,
            })
        })
    };
    let Some(first) = fit(&rows) else {
        return Err(WindowReject::Residual);
    };
    // Where the view grazes the boundary's crest, the window holds two layers: the crest and,
    // beside it, the tissue seen behind it. Each tissue's own fit, evaluated at the edge
    // point, tells them apart; where they differ by more than `layer_gap_px` the nearer (the
    // peak disparity, as the paper takes it) is the boundary.
    let one_side = |want: bool| -> Vec<([f64; 6], f64)> {
        rows.iter()
            .zip(&side)
            .filter(|(_, &s)| s == want)
            .map(|(r, _)| *r)
            .collect()
    };
    let min_side = 12.max((0.15 * nominal) as usize);
    let side_fit = |want: bool| {
        let r = one_side(want);
        (r.len() >= min_side).then(|| fit(&r).map(|f| (f, r.len()))).flatten()
    };
    let (chosen, count, support) = match (side_fit(true), side_fit(false)) {
        (Some(fa), Some(fb)) if (fa.0.coef[0] - fb.0.coef[0]).abs() > params.layer_gap_px => {
            if fa.0.coef[0] > fb.0.coef[0] {
                (fa.0, fa.1, Some(tissues[0]))
            } else {
                (fb.0, fb.1, Some(tissues[1]))
            }
        }
        _ => (first, rows.len(), None),
    };
    let (disparity_px, inliers, rms_px) = (chosen.coef[0], chosen.inliers, chosen.rms);
    // No extrapolation beyond the disparities the window holds (a one-sided fit at an image
    // border or a mask's end can run away).
    let (lo, hi) = rows.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), r| {
        (lo.min(r.1), hi.max(r.1))
    });
    if disparity_px < lo - params.layer_gap_px || disparity_px > hi + params.layer_gap_px {
        return Err(WindowReject::Residual);
    }
    let inlier_fraction = inliers as f64 / count as f64;
    if rms_px > params.max_window_rms_px || inlier_fraction < 0.5 {
        return Err(WindowReject::Residual);
    }
    Ok(WindowFit {
        disparity_px,
        gradient_px: [chosen.coef[1] / half, chosen.coef[2] / half],
        support,
        valid_fraction,
        inlier_fraction,
        rms_px,
    })
}
