//! Robust least squares: a small linear model refitted on its inliers (median/MAD scale)
//! until the inlier set settles.

use nalgebra::{SMatrix, SVector};

/// A fitted model and how well its data agree with it.
#[derive(Debug, Clone)]
pub(crate) struct RobustFit<const N: usize> {
    pub coef: [f64; N],
    /// Per row: kept as an inlier.
    pub inlier: Vec<bool>,
    pub inliers: usize,
    /// Root mean square residual of the inliers.
    pub rms: f64,
}

fn least_squares<const N: usize>(rows: &[([f64; N], f64)], keep: &[bool]) -> Option<[f64; N]> {
    let mut ata = SMatrix::<f64, N, N>::zeros();
    let mut atb = SVector::<f64, N>::zeros();
    let mut n = 0;
    for ((x, y), _) in rows.iter().zip(keep).filter(|(_, &k)| k) {
        let xv = SVector::<f64, N>::from_column_slice(x);
        ata += xv * xv.transpose();
        atb += xv * *y;
        n += 1;
    }
    if n < N {
        return None;
    }
    // Conditioning guard: a rank-deficient design (points on a line for a plane) fails here.
    let scale = ata.diagonal().max().max(f64::MIN_POSITIVE);
    let chol = (ata / scale).cholesky()?;
    if chol.l_dirty().diagonal().min().powi(2) < 1e-10 {
        return None;
    }
    let sol = chol.solve(&(atb / scale));
    let coef: [f64; N] = sol.as_slice().try_into().ok()?;
    coef.iter().all(|c| c.is_finite()).then_some(coef)
}

fn predict<const N: usize>(coef: &[f64; N], x: &[f64; N]) -> f64 {
    coef.iter().zip(x).map(|(c, xi)| c * xi).sum()
}

/// Fits `y ~ coef . x` to `rows`. The first pass keeps the rows within `start_band` of the
/// median `y` (the model's first feature must be the constant 1); then rows farther than
/// `sigmas` robust standard deviations (1.4826 MAD of all residuals, at least `min_sigma`)
/// are dropped and the rest refitted, up to eight times. `None` if too few rows remain for a
/// well-posed fit.
pub(crate) fn robust_fit<const N: usize>(
    rows: &[([f64; N], f64)],
    sigmas: f64,
    min_sigma: f64,
    start_band: f64,
) -> Option<RobustFit<N>> {
    if rows.len() < N {
        return None;
    }
    let mut ys: Vec<f64> = rows.iter().map(|r| r.1).collect();
    let med = geometry::median(&mut ys);
    let mut keep: Vec<bool> = rows.iter().map(|r| (r.1 - med).abs() <= start_band).collect();
    let mut coef = least_squares(rows, &keep)?;
    for _ in 0..8 {
        let mut abs_res: Vec<f64> = rows.iter().map(|(x, y)| (y - predict(&coef, x)).abs()).collect();
        let limit = sigmas * (1.4826 * geometry::median(&mut abs_res.clone())).max(min_sigma);
        let next: Vec<bool> = abs_res.iter_mut().map(|r| *r <= limit).collect();
        if next == keep {
            break;
        }
        keep = next;
        coef = least_squares(rows, &keep)?;
    }
    let (mut sum, mut n) = (0.0, 0usize);
    for ((x, y), _) in rows.iter().zip(&keep).filter(|(_, &k)| k) {
        sum += (y - predict(&coef, x)).powi(2);
        n += 1;
    }
    if n < N {
        return None;
    }
    Some(RobustFit {
        coef,
        inlier: keep,
        inliers: n,
        rms: (sum / n as f64).sqrt(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_line_with_gross_outliers_is_recovered() {
        let mut rows: Vec<([f64; 2], f64)> = (0..40)
            .map(|i| {
                let x = i as f64 / 10.0;
                let noise = if i % 2 == 0 { 0.01 } else { -0.01 };
                ([1.0, x], 2.0 + 0.5 * x + noise)
            })
            .collect();
        rows[5].1 += 30.0;
        rows[17].1 -= 12.0;
        let fit = robust_fit(&rows, 3.0, 0.005, 100.0).expect("a fit");
        assert!(
            (fit.coef[0] - 2.0).abs() < 0.01 && (fit.coef[1] - 0.5).abs() < 0.01,
            "{:?}",
            fit.coef
        );
        assert!(!fit.inlier[5] && !fit.inlier[17]);
        assert_eq!(fit.inliers, 38);
    }

    #[test]
    fn a_rank_deficient_design_gives_none() {
        let rows: Vec<([f64; 2], f64)> = (0..10).map(|_| ([1.0, 3.0], 1.0)).collect();
        assert!(robust_fit(&rows, 3.0, 0.1, 1.0).is_none());
    }
}
