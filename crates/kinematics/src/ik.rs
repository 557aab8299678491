//! Inverse kinematics: bounded Levenberg-Marquardt over joint readings.
//!
//! The seed paper used SLSQP on its pose distance. Here each iteration solves the damped
//! normal equations of the 6D (or 3D) tip error with the joints that sit on a bound and push
//! outward held fixed (an active set), then projects the step into the bounds. It converges
//! quadratically near the solution, needs no constraint multipliers, and never returns joint
//! values outside the limits. A target it cannot reach within the limits is an error
//! ([`KinematicsError::Unreachable`]) carrying the best in-limit guess, never a silent clip.

use geometry::Pose;
use nalgebra::{DMatrix, DVector, Vector6};

use crate::poe::PoeModel;
use crate::KinematicsError;

/// What the IK minimises.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum IkObjective {
    /// Position and orientation. An orientation error of 1 rad weighs like
    /// `rotation_scale_m` metres of position error (0.05 m by default).
    Pose { rotation_scale_m: f64 },
    /// Tip position only; the orientation is free.
    Position,
}

/// Options of [`solve_ik`].
#[derive(Clone, Debug, PartialEq)]
pub struct IkOptions {
    pub objective: IkObjective,
    /// Converged when the position error is below this (metres)...
    pub position_tolerance_m: f64,
    /// ...and the rotation error below this (radians; ignored for [`IkObjective::Position`]).
    pub rotation_tolerance_rad: f64,
    pub max_iterations: usize,
    /// For PSMs: keep the shaft end at least this far beyond the RCM (dVRK keeps 45 mm).
    /// `None` disables the rule.
    pub min_shaft_end_m: Option<f64>,
}

impl Default for IkOptions {
    fn default() -> Self {
        Self {
            objective: IkObjective::Pose { rotation_scale_m: 0.05 },
            position_tolerance_m: 1e-7,
            rotation_tolerance_rad: 1e-6,
            max_iterations: 100,
            min_shaft_end_m: Some(0.045),
        }
    }
}

/// A converged IK solution.
#[derive(Clone, Debug, PartialEq)]
pub struct IkSolution {
    pub q: Vec<f64>,
    pub position_error_m: f64,
    pub rotation_error_rad: f64,
    pub iterations: usize,
}

/// The effective bounds of the joint readings: the model's limits, tightened by the RCM rule.
pub fn effective_bounds(model: &PoeModel, options: &IkOptions) -> (Vec<f64>, Vec<f64>) {
    let mut lower = model.limits.lower.clone();
    let upper = model.limits.upper.clone();
    if let Some(min_shaft) = options.min_shaft_end_m {
        if let Some(q3_min) = model.rcm_insertion_lower_bound(min_shaft) {
            lower[2] = lower[2].max(q3_min);
        }
    }
    (lower, upper)
}

/// Solves `fk(q) = target` from `seed` within the joint limits (and the RCM rule).
pub fn solve_ik(
    model: &PoeModel,
    target: &Pose,
    seed: &[f64],
    options: &IkOptions,
) -> Result<IkSolution, KinematicsError> {
    model.check_q(seed)?;
    target.validate("target", 1e-6)?;
    let n = model.dof();
    let (lower, upper) = effective_bounds(model, options);
    if let Some(i) = (0..n).find(|&i| lower[i] > upper[i]) {
        return Err(KinematicsError::BadModel {
            field: format!("limits[{i}]"),
            message: format!("empty joint range [{}, {}] after the RCM rule", lower[i], upper[i]),
        });
    }
    let (rows, scale) = match options.objective {
        IkObjective::Pose { rotation_scale_m } => (6, rotation_scale_m),
        IkObjective::Position => (3, 0.0),
    };

    let mut q: Vec<f64> = seed
        .iter()
        .zip(lower.iter().zip(&upper))
        .map(|(x, (lo, hi))| x.clamp(*lo, *hi))
        .collect();
    let residual = |g: &Pose| -> Vector6<f64> {
        let mut e = g.error_to(target);
        for k in 3..6 {
            e[k] *= scale;
        }
        e
    };
    let cost_of = |e: &Vector6<f64>| e.rows(0, rows).norm_squared();
    let errors = |g: &Pose| -> (f64, f64) {
        let e = g.error_to(target);
        (e.fixed_rows::<3>(0).norm(), e.fixed_rows::<3>(3).norm())
    };
    let converged =
        |(ep, er): (f64, f64)| ep < options.position_tolerance_m && (rows == 3 || er < options.rotation_tolerance_rad);

    let (mut g, mut jac) = model.fk_point_jacobian(&q);
    let mut e = residual(&g);
    let mut cost = cost_of(&e);
    let mut lambda = 1e-6;
    let mut jtj = DMatrix::<f64>::zeros(n, n);
    let mut jte = DVector::<f64>::zeros(n);
    let mut stalled = 0;
    let mut iterations = 0;
    for iteration in 0..options.max_iterations {
        iterations = iteration;
        if converged(errors(&g)) {
            let (ep, er) = errors(&g);
            return Ok(IkSolution {
                q,
                position_error_m: ep,
                rotation_error_rad: er,
                iterations: iteration,
            });
        }
        // Weighted Jacobian: rotation rows scaled like the residual.
        for k in 3..rows {
            for i in 0..n {
                jac[(k, i)] *= scale;
            }
        }
        let j = jac.rows(0, rows);
        jtj.gemm_tr(1.0, &j, &j, 0.0);
        jte.gemv_tr(1.0, &j, &e.rows(0, rows), 0.0);
        // Active set: a joint on a bound whose descent direction points outward stays fixed.
        let free: Vec<bool> = (0..n)
            .map(|i| {
                let at_lower = q[i] <= lower[i] && jte[i] < 0.0;
                let at_upper = q[i] >= upper[i] && jte[i] > 0.0;
                !(at_lower || at_upper)
            })
            .collect();
        let mut accepted = false;
        for _ in 0..12 {
            let mut a = jtj.clone();
            let mut b = jte.clone();
            for i in 0..n {
                if free[i] {
                    a[(i, i)] += lambda * (jtj[(i, i)] + 1e-9);
                } else {
                    a.row_mut(i).fill(0.0);
                    a.column_mut(i).fill(0.0);
                    a[(i, i)] = 1.0;
                    b[i] = 0.0;
                }
            }
            let Some(chol) = a.cholesky() else {
                lambda *= 10.0;
                continue;
            };
            let step = chol.solve(&b);
            let q_new: Vec<f64> = (0..n).map(|i| (q[i] + step[i]).clamp(lower[i], upper[i])).collect();
            let (g_new, jac_new) = model.fk_point_jacobian(&q_new);
            let e_new = residual(&g_new);
            let cost_new = cost_of(&e_new);
            if cost_new < cost {
                let improvement = (cost - cost_new) / cost.max(1e-300);
                stalled = if improvement < 1e-10 { stalled + 1 } else { 0 };
                q = q_new;
                g = g_new;
                jac = jac_new;
                e = e_new;
                cost = cost_new;
                lambda = (lambda / 10.0).max(1e-12);
                accepted = true;
                break;
            }
            lambda *= 10.0;
        }
        if !accepted || stalled >= 3 {
            break; // a local minimum that is not the target: unreachable from here
        }
    }
    let (ep, er) = errors(&g);
    if converged((ep, er)) {
        return Ok(IkSolution {
            q,
            position_error_m: ep,
            rotation_error_rad: er,
            iterations,
        });
    }
    Err(KinematicsError::Unreachable {
        position_error_m: ep,
        rotation_error_rad: er,
        iterations,
        q_best: q,
    })
}
