//! Fitting the calibrated PoE model to marker observations.
//!
//! Unknowns per joint: its twist (revolute: unit axis and a free `v`, 5 degrees of freedom;
//! prismatic: unit direction, 2) and its reading scale `alpha`; plus the home pose `g_0`. The
//! unit norms are kept by construction: axes are updated on the sphere through a tangent basis,
//! and prismatic twists have no angular part at all. The offsets `beta` are fixed at zero: in a
//! PoE model an offset `exp(xi_i beta_i)` commutes to the right through the later joints
//! (`exp(xi b) exp(xi_j th) = exp(Ad(exp(xi b)) xi_j th) exp(xi b)`) and ends in `g_0`, so any
//! `beta` is exactly absorbed by the later twists and `g_0`. Fixing that gauge removes the rank
//! deficiency instead of damping it, and loses nothing: the tip poses are identical.
//! The sign symmetry `(xi, alpha) ~ (-xi, -alpha)` is fixed by `alpha > 0`.
//!
//! The global strategy does not need the nominal model as a seed (the marker frames are
//! arbitrary): each joint is initialised from its own sweep, where all other readings are zero,
//! so `g(q_k) g(q_r)^-1 = exp(xi alpha (q_k - q_r))`. The logarithm of each relative motion is
//! that screw times an angle; regressing the logs on `q_k - q_r` gives `xi alpha` directly —
//! the axis direction and, through `v = -w x p`, the circle's centre line (revolute), or the
//! line direction (prismatic). `g_0` then follows by averaging. All parameters are refined
//! jointly by Levenberg-Marquardt, first on the 6D pose error weighted (0.7, 0.3), then by
//! iteratively reweighted least squares whose fixed point minimises the seed paper's objective,
//! the mean squared pose distance `(0.7 |dp| + 0.3 dtheta)^2`, optionally under a Huber loss.

use std::time::Instant;

use geometry::{mean_pose, tangent_basis, Pose, Twist, Vector3, ROTATION_WEIGHT, TRANSLATION_WEIGHT};
use kinematics::{JointKind, PoeModel};
use nalgebra::{DMatrix, DVector, Vector6};
use rayon::prelude::*;

use crate::arm::dataset::{Dataset, Sample};
use crate::CalibrationError;

/// Options of [`fit_arm`].
#[derive(Clone, Debug, PartialEq)]
pub struct FitOptions {
    /// Huber threshold on the pose distance (metres + radians, as the paper's distance); samples
    /// beyond it are down-weighted as outliers. `None`: plain least squares.
    pub huber: Option<f64>,
    /// Levenberg-Marquardt iterations per stage.
    pub max_iterations: usize,
    /// Reweighting rounds for the paper's objective.
    pub irls_rounds: usize,
}

impl Default for FitOptions {
    fn default() -> Self {
        Self {
            huber: None,
            max_iterations: 50,
            irls_rounds: 4,
        }
    }
}

/// The fitted model and how the fit went.
#[derive(Clone, Debug)]
pub struct FitReport {
    pub model: PoeModel,
    /// Mean squared pose distance over the samples after the sweep initialisation.
    pub initial_msd: f64,
    /// Mean squared pose distance over the samples at the solution (the paper's objective).
    pub objective_msd: f64,
    /// Samples (with a Huber loss: robust weight below one half) treated as outliers.
    pub outliers: usize,
    pub iterations: usize,
    pub fit_seconds: f64,
    /// Samples found in each joint's sweep.
    pub sweep_sizes: Vec<usize>,
    /// Covariance of the identifiable parameters (local coordinates) at the solution.
    covariance: DMatrix<f64>,
}

/// Samples that belong to each joint's sweep: the other readings are (near) zero. The sample
/// with all readings at zero belongs to every sweep.
pub fn find_sweeps(samples: &[Sample], dof: usize) -> Vec<Vec<usize>> {
    let span: Vec<f64> = (0..dof)
        .map(|i| {
            let lo = samples.iter().map(|s| s.q[i]).fold(f64::INFINITY, f64::min);
            let hi = samples.iter().map(|s| s.q[i]).fold(f64::NEG_INFINITY, f64::max);
            (hi - lo).max(1e-9)
        })
        .collect();
    (0..dof)
        .map(|i| {
            (0..samples.len())
                .filter(|&k| (0..dof).all(|j| j == i || samples[k].q[j].abs() <= 0.005 * span[j]))
                .collect()
        })
        .collect()
}

/// `xi alpha` of joint `i` from its sweep, by regressing relative-motion logarithms on the
/// reading differences. Relative motions beyond 2.5 rad are skipped (their log could wrap).
fn init_joint(
    samples: &[Sample],
    sweep: &[usize],
    i: usize,
    kind: JointKind,
) -> Result<(Twist, f64), CalibrationError> {
    let reference = *sweep
        .iter()
        .min_by(|&&a, &&b| samples[a].q[i].abs().total_cmp(&samples[b].q[i].abs()))
        .ok_or_else(|| CalibrationError::Insufficient(format!("joint {} was never swept", i + 1)))?;
    let g_r = samples[reference].g_rt;
    // A first, small-angle estimate from neighbours orders the sweep and bounds the angles.
    let mut order: Vec<usize> = sweep.to_vec();
    order.sort_by(|&a, &b| samples[a].q[i].total_cmp(&samples[b].q[i]));
    let regress = |pairs: &mut dyn Iterator<Item = (Vector6<f64>, f64)>| {
        let (mut num, mut den) = (Vector6::zeros(), 0.0);
        for (log, dq) in pairs {
            num += log * dq;
            den += dq * dq;
        }
        (den > 0.0).then(|| num / den)
    };
    let coarse = regress(&mut order.windows(2).map(|w| {
        let (a, b) = (&samples[w[0]], &samples[w[1]]);
        ((b.g_rt * a.g_rt.inverse()).log().to_vector(), b.q[i] - a.q[i])
    }));
    let coarse_rate = coarse.map(|s| match kind {
        JointKind::Revolute => s.fixed_rows::<3>(3).norm(),
        JointKind::Prismatic => 0.0,
    });
    let s = regress(&mut sweep.iter().filter_map(|&k| {
        let dq = samples[k].q[i] - samples[reference].q[i];
        if coarse_rate.is_some_and(|rate| rate * dq.abs() > 2.5) {
            return None;
        }
        Some(((samples[k].g_rt * g_r.inverse()).log().to_vector(), dq))
    }))
    .ok_or_else(|| CalibrationError::Insufficient(format!("joint {} sweep has no motion", i + 1)))?;
    let (v, w) = (Vector3::new(s[0], s[1], s[2]), Vector3::new(s[3], s[4], s[5]));
    let alpha = match kind {
        JointKind::Revolute => w.norm(),
        JointKind::Prismatic => v.norm(),
    };
    if alpha < 1e-6 {
        return Err(CalibrationError::Insufficient(format!(
            "joint {} sweep shows no motion of the tip marker",
            i + 1
        )));
    }
    let twist = match kind {
        JointKind::Revolute => Twist::new(v / alpha, w / alpha),
        JointKind::Prismatic => Twist::new(v / alpha, Vector3::zeros()),
    };
    Ok((twist, alpha))
}

/// The PoE product without `g_0` (the joints' motion).
fn joint_motion(model: &PoeModel, q: &[f64]) -> Pose {
    let mut g = Pose::identity();
    for (i, xi) in model.twists.iter().enumerate() {
        g = g * xi.exp(model.theta(i, q[i]));
    }
    g
}

/// Number of local parameters of a model.
pub fn parameter_count(kinds: &[JointKind]) -> usize {
    kinds
        .iter()
        .map(|k| match k {
            JointKind::Revolute => 6,
            JointKind::Prismatic => 3,
        })
        .sum::<usize>()
        + 6
}

/// The model moved by `delta` in local coordinates (see the module docs).
pub fn apply_update(model: &PoeModel, delta: &[f64]) -> PoeModel {
    let mut m = model.clone();
    let mut k = 0;
    for i in 0..m.dof() {
        let xi = m.twists[i];
        match m.kinds[i] {
            JointKind::Revolute => {
                let (b1, b2) = tangent_basis(&xi.w);
                let w = (xi.w + b1 * delta[k] + b2 * delta[k + 1]).normalize();
                let v = xi.v + Vector3::new(delta[k + 2], delta[k + 3], delta[k + 4]);
                m.twists[i] = Twist::new(v, w);
                m.alpha[i] += delta[k + 5];
                k += 6;
            }
            JointKind::Prismatic => {
                let (b1, b2) = tangent_basis(&xi.v);
                m.twists[i] = Twist::new((xi.v + b1 * delta[k] + b2 * delta[k + 1]).normalize(), Vector3::zeros());
                m.alpha[i] += delta[k + 2];
                k += 3;
            }
        }
    }
    let d = Vector6::from_column_slice(&delta[k..k + 6]);
    m.g_0 = m.g_0.perturbed(&d);
    m
}

/// Per-sample square-root weights of the translation and rotation errors.
type Weights = Vec<(f64, f64)>;

fn residuals(model: &PoeModel, samples: &[Sample], weights: &Weights) -> DVector<f64> {
    let mut r = DVector::zeros(samples.len() * 6);
    for (k, (s, (wt, wr))) in samples.iter().zip(weights).enumerate() {
        let e = model.fk(&s.q).error_to(&s.g_rt);
        for j in 0..3 {
            r[6 * k + j] = e[j] * wt;
            r[6 * k + 3 + j] = e[3 + j] * wr;
        }
    }
    r
}

const FD_STEP: f64 = 1e-6;

/// Jacobian of the residuals in local coordinates, by central differences (parallel over
/// parameters).
fn jacobian(model: &PoeModel, samples: &[Sample], weights: &Weights) -> DMatrix<f64> {
    let p = parameter_count(&model.kinds);
    let columns: Vec<DVector<f64>> = (0..p)
        .into_par_iter()
        .map(|j| {
            let mut delta = vec![0.0; p];
            delta[j] = FD_STEP;
            let plus = residuals(&apply_update(model, &delta), samples, weights);
            delta[j] = -FD_STEP;
            let minus = residuals(&apply_update(model, &delta), samples, weights);
            (plus - minus) / (2.0 * FD_STEP)
        })
        .collect();
    DMatrix::from_columns(&columns)
}

/// Levenberg-Marquardt on fixed weights. Returns the model, its cost and the iterations run.
fn levenberg_marquardt(
    mut model: PoeModel,
    samples: &[Sample],
    weights: &Weights,
    max_iterations: usize,
) -> Result<(PoeModel, f64, usize), CalibrationError> {
    let mut r = residuals(&model, samples, weights);
    let mut cost = r.norm_squared();
    let mut lambda = 1e-4;
    let mut iterations = 0;
    for _ in 0..max_iterations {
        iterations += 1;
        let jac = jacobian(&model, samples, weights);
        let jtj = jac.tr_mul(&jac);
        let jtr = jac.tr_mul(&r);
        let mut improved = false;
        while lambda < 1e12 {
            let mut a = jtj.clone();
            for i in 0..a.nrows() {
                a[(i, i)] += lambda * (jtj[(i, i)] + 1e-12);
            }
            let Some(chol) = a.cholesky() else {
                lambda *= 10.0;
                continue;
            };
            let step = -chol.solve(&jtr);
            let candidate = apply_update(&model, step.as_slice());
            let r_new = residuals(&candidate, samples, weights);
            let cost_new = r_new.norm_squared();
            if cost_new.is_finite() && cost_new < cost {
                let relative = (cost - cost_new) / cost.max(1e-300);
                model = candidate;
                r = r_new;
                cost = cost_new;
                lambda = (lambda / 5.0).max(1e-12);
                improved = relative > 1e-10;
                break;
            }
            lambda *= 8.0;
        }
        if !improved {
            break;
        }
    }
    if !cost.is_finite() {
        return Err(CalibrationError::Numerical("the residual became non-finite".into()));
    }
    Ok((model, cost, iterations))
}

/// Translation error (m) and rotation error (rad) of each sample.
fn errors(model: &PoeModel, samples: &[Sample]) -> Vec<(f64, f64)> {
    samples
        .iter()
        .map(|s| {
            let e = model.fk(&s.q).error_to(&s.g_rt);
            (e.fixed_rows::<3>(0).norm(), e.fixed_rows::<3>(3).norm())
        })
        .collect()
}

fn pose_distance_of((t, r): (f64, f64)) -> f64 {
    TRANSLATION_WEIGHT * t + ROTATION_WEIGHT * r
}

fn huber_weight(d: f64, threshold: Option<f64>) -> f64 {
    match threshold {
        Some(c) if d > c => c / d,
        _ => 1.0,
    }
}

/// Fits the calibrated model of `data.arm` to `data.samples`.
pub fn fit_arm(data: &Dataset, options: &FitOptions) -> Result<FitReport, CalibrationError> {
    let started = Instant::now();
    let nominal = data.arm.nominal(data.tool).to_poe();
    let kinds = nominal.kinds.clone();
    let dof = kinds.len();
    let samples = &data.samples;
    if samples.len() * 6 < 2 * parameter_count(&kinds) {
        return Err(CalibrationError::Insufficient(format!(
            "{} samples for {} parameters",
            samples.len(),
            parameter_count(&kinds)
        )));
    }
    let sweeps = find_sweeps(samples, dof);
    let mut twists = Vec::with_capacity(dof);
    let mut alpha = Vec::with_capacity(dof);
    for (i, sweep) in sweeps.iter().enumerate() {
        if sweep.len() < 3 {
            return Err(CalibrationError::Insufficient(format!(
                "joint {} has {} sweep samples (others at zero); record a sweep of each joint",
                i + 1,
                sweep.len()
            )));
        }
        let (xi, a) = init_joint(samples, sweep, i, kinds[i])?;
        twists.push(xi);
        alpha.push(a);
    }
    let mut model = PoeModel::new(
        kinds.clone(),
        twists,
        alpha,
        vec![0.0; dof],
        Pose::identity(),
        Pose::identity(),
        nominal.limits.clone(),
    );
    let in_sweeps: Vec<usize> = {
        let mut all: Vec<usize> = sweeps.iter().flatten().copied().collect();
        all.sort_unstable();
        all.dedup();
        all
    };
    model.g_0 = mean_pose(
        in_sweeps
            .iter()
            .map(|&k| joint_motion(&model, &samples[k].q).inv_mul(&samples[k].g_rt)),
    );
    let msd = |m: &PoeModel| {
        errors(m, samples)
            .into_iter()
            .map(|e| pose_distance_of(e).powi(2))
            .sum::<f64>()
            / samples.len() as f64
    };
    let initial_msd = msd(&model);

    // Stage 1: the 6D error with the paper's weights, robustified if asked.
    let robust = |m: &PoeModel| -> Vec<f64> {
        errors(m, samples)
            .into_iter()
            .map(|e| huber_weight(pose_distance_of(e), options.huber))
            .collect()
    };
    let h = robust(&model);
    let weights: Weights = h
        .iter()
        .map(|h| (TRANSLATION_WEIGHT * h.sqrt(), ROTATION_WEIGHT * h.sqrt()))
        .collect();
    let (m1, _, mut iterations) = levenberg_marquardt(model, samples, &weights, options.max_iterations)?;
    model = m1;

    // Stage 2: reweighting whose fixed point is a stationary point of sum d_k^2 (Huber'd).
    let mut weights = weights;
    let mut previous = msd(&model);
    for _ in 0..options.irls_rounds {
        weights = errors(&model, samples)
            .into_iter()
            .map(|(t, r)| {
                let d = pose_distance_of((t, r));
                let h = huber_weight(d, options.huber);
                let wt = h * TRANSLATION_WEIGHT * d / t.max(1e-7);
                let wr = h * ROTATION_WEIGHT * d / r.max(1e-7);
                (wt.sqrt(), wr.sqrt())
            })
            .collect();
        let (m2, _, it) = levenberg_marquardt(model.clone(), samples, &weights, options.max_iterations)?;
        iterations += it;
        let current = msd(&m2);
        let better = options.huber.is_some() || current <= previous;
        if better {
            model = m2;
        }
        if !better || (previous - current).abs() <= 1e-6 * previous {
            break;
        }
        previous = current;
    }

    // Uncertainty of the identifiable parameters from the Jacobian at the solution.
    let jac = jacobian(&model, samples, &weights);
    let r = residuals(&model, samples, &weights);
    let dof_resid = (jac.nrows() as f64 - jac.ncols() as f64).max(1.0);
    let sigma2 = r.norm_squared() / dof_resid;
    let jtj = jac.tr_mul(&jac);
    let eps = 1e-12 * jtj.norm();
    let covariance = jtj
        .pseudo_inverse(eps)
        .map_err(|e| CalibrationError::Numerical(e.to_string()))?
        * sigma2;
    let outliers = robust(&model).iter().filter(|h| **h < 0.5).count();
    Ok(FitReport {
        objective_msd: msd(&model),
        model,
        initial_msd,
        outliers: if options.huber.is_some() { outliers } else { 0 },
        iterations,
        fit_seconds: started.elapsed().as_secs_f64(),
        sweep_sizes: sweeps.iter().map(|s| s.len()).collect(),
        covariance,
    })
}

impl FitReport {
    /// Predicted standard deviation of the tip position (metres, per axis) at readings `q`,
    /// propagated from the parameter covariance: what the data pin down, whatever the gauge.
    pub fn tip_position_std(&self, q: &[f64]) -> [f64; 3] {
        let p = parameter_count(&self.model.kinds);
        let mut jac = DMatrix::zeros(3, p);
        for j in 0..p {
            let mut delta = vec![0.0; p];
            delta[j] = FD_STEP;
            let plus = apply_update(&self.model, &delta).fk(q).translation;
            delta[j] = -FD_STEP;
            let minus = apply_update(&self.model, &delta).fk(q).translation;
            let col = (plus - minus) / (2.0 * FD_STEP);
            jac.set_column(j, &col);
        }
        let cov = &jac * &self.covariance * jac.transpose();
        [cov[(0, 0)].sqrt(), cov[(1, 1)].sqrt(), cov[(2, 2)].sqrt()]
    }
}
