//! A dense Levenberg-Marquardt solver for problems with a block of shared ("global")
//! parameters and one 6-vector of parameters per view, each view's residuals depending only on
//! the globals and its own block. Jacobians by central finite differences, per view in
//! parallel; normal equations solved by Cholesky with Marquardt's diagonal damping.

use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;

use super::CameraError;

/// Residuals of one view: `(view, globals, view parameters, out)`; `out` is cleared first.
pub(crate) type ViewResiduals<'a> = dyn Fn(usize, &[f64], &[f64; 6], &mut Vec<f64>) + Sync + 'a;

pub(crate) struct Problem<'a> {
    /// Which globals are optimised; the rest stay fixed.
    pub global_free: Vec<bool>,
    pub residuals: &'a ViewResiduals<'a>,
}

/// Outcome: final sum of squared residuals and the number of residuals.
pub(crate) struct Solution {
    pub sum_sq: f64,
    #[allow(dead_code)]
    pub iterations: usize,
}

fn step_of(x: f64) -> f64 {
    1e-6 * (1.0 + x.abs())
}

pub(crate) fn total_sum_sq(p: &Problem, global: &[f64], locals: &[[f64; 6]]) -> f64 {
    (0..locals.len())
        .into_par_iter()
        .map(|v| {
            let mut r = Vec::new();
            (p.residuals)(v, global, &locals[v], &mut r);
            r.iter().map(|x| x * x).sum::<f64>()
        })
        .sum()
}

pub(crate) fn solve(
    p: &Problem,
    global: &mut [f64],
    locals: &mut [[f64; 6]],
    max_iterations: usize,
) -> Result<Solution, CameraError> {
    let free: Vec<usize> = (0..global.len()).filter(|k| p.global_free[*k]).collect();
    let ng = free.len();
    let nv = locals.len();
    let m = ng + 6 * nv;
    let mut cost = total_sum_sq(p, global, locals);
    if !cost.is_finite() {
        return Err(CameraError::Numerical(
            "initial reprojection error is not finite".into(),
        ));
    }
    let mut lambda = 1e-3;
    let mut iterations = 0;
    for it in 0..max_iterations {
        iterations = it + 1;
        // Per-view Jacobian blocks and normal-equation contributions.
        let blocks: Vec<(DMatrix<f64>, DVector<f64>)> = (0..nv)
            .into_par_iter()
            .map(|v| {
                let mut r0 = Vec::new();
                (p.residuals)(v, global, &locals[v], &mut r0);
                let nr = r0.len();
                let mut j = DMatrix::zeros(nr, ng + 6);
                let mut g = global.to_vec();
                let mut rp = Vec::new();
                let mut rm = Vec::new();
                for (col, &k) in free.iter().enumerate() {
                    let h = step_of(g[k]);
                    let x = g[k];
                    g[k] = x + h;
                    (p.residuals)(v, &g, &locals[v], &mut rp);
                    g[k] = x - h;
                    (p.residuals)(v, &g, &locals[v], &mut rm);
                    g[k] = x;
                    for i in 0..nr {
                        j[(i, col)] = (rp[i] - rm[i]) / (2.0 * h);
                    }
                }
                let mut l = locals[v];
                for k in 0..6 {
                    let h = step_of(l[k]);
                    let x = l[k];
                    l[k] = x + h;
                    (p.residuals)(v, global, &l, &mut rp);
                    l[k] = x - h;
                    (p.residuals)(v, global, &l, &mut rm);
                    l[k] = x;
                    for i in 0..nr {
                        j[(i, ng + k)] = (rp[i] - rm[i]) / (2.0 * h);
                    }
                }
                let r = DVector::from_vec(r0);
                let jtj = j.transpose() * &j;
                let jtr = j.transpose() * r;
                (jtj, jtr)
            })
            .collect();
        let mut a = DMatrix::<f64>::zeros(m, m);
        let mut b = DVector::<f64>::zeros(m);
        for (v, (jtj, jtr)) in blocks.iter().enumerate() {
            let o = ng + 6 * v;
            for r in 0..ng + 6 {
                let rr = if r < ng { r } else { o + r - ng };
                b[rr] += jtr[r];
                for c in 0..ng + 6 {
                    let cc = if c < ng { c } else { o + c - ng };
                    a[(rr, cc)] += jtj[(r, c)];
                }
            }
        }
        if b.amax() < 1e-14 {
            break;
        }
        let mut accepted = false;
        while lambda < 1e10 {
            let mut damped = a.clone();
            for k in 0..m {
                damped[(k, k)] += lambda * a[(k, k)].max(1e-12);
            }
            let Some(chol) = damped.cholesky() else {
                lambda *= 10.0;
                continue;
            };
            let delta = chol.solve(&(-&b));
            let mut g_new = global.to_vec();
            for (col, &k) in free.iter().enumerate() {
                g_new[k] += delta[col];
            }
            let mut l_new = locals.to_vec();
            for (v, l) in l_new.iter_mut().enumerate() {
                for k in 0..6 {
                    l[k] += delta[ng + 6 * v + k];
                }
            }
            let new_cost = total_sum_sq(p, &g_new, &l_new);
            if new_cost.is_finite() && new_cost <= cost {
                let improvement = cost - new_cost;
                global.copy_from_slice(&g_new);
                locals.copy_from_slice(&l_new);
                cost = new_cost;
                lambda = (lambda / 5.0).max(1e-12);
                accepted = true;
                if improvement <= 1e-12 * cost.max(1e-30) || delta.amax() < 1e-12 {
                    return Ok(Solution {
                        sum_sq: cost,
                        iterations,
                    });
                }
                break;
            }
            lambda *= 5.0;
        }
        if !accepted {
            break;
        }
    }
    Ok(Solution {
        sum_sq: cost,
        iterations,
    })
}
