//! Evaluation like the seed paper's table "dVRK vs ArUco / Custom vs ArUco": on motions not
//! used for fitting, the mean and standard deviation of the X / Y / Z position error of the
//! nominal dVRK model and of the calibrated model against the markers (and, for simulated
//! data, against the truth).

use geometry::{nearest_rotation, Pose, Vector3};
use kinematics::{DhChain, PoeModel};
use nalgebra::{DMatrix, DVector, Matrix3, Vector6};
use serde::Serialize;

use crate::arm::dataset::{Dataset, Sample};
use crate::CalibrationError;

/// Per-axis statistics of the absolute position error, millimetres.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct AxisErrors {
    pub mean_mm: [f64; 3],
    pub std_mm: [f64; 3],
    /// Largest Euclidean error, millimetres.
    pub max_mm: f64,
}

impl AxisErrors {
    /// Statistics of `|predicted - measured|` per axis.
    pub fn from_pairs(pairs: impl Iterator<Item = (Vector3<f64>, Vector3<f64>)>) -> AxisErrors {
        let errors: Vec<Vector3<f64>> = pairs.map(|(a, b)| (a - b) * 1e3).collect();
        let n = errors.len().max(1) as f64;
        let mut mean = [0.0; 3];
        let mut std = [0.0; 3];
        for axis in 0..3 {
            mean[axis] = errors.iter().map(|e| e[axis].abs()).sum::<f64>() / n;
            let var = errors.iter().map(|e| (e[axis].abs() - mean[axis]).powi(2)).sum::<f64>() / n;
            std[axis] = var.sqrt();
        }
        let max_mm = errors.iter().map(|e| e.norm()).fold(0.0, f64::max);
        AxisErrors {
            mean_mm: mean,
            std_mm: std,
            max_mm,
        }
    }
}

/// The nominal dVRK chain placed in the marker frames: `g_rt = g_rb fk(q) g_dt`.
#[derive(Clone, Debug)]
pub struct RegisteredNominal {
    pub chain: DhChain,
    pub g_rb: Pose,
    pub g_dt: Pose,
}

impl RegisteredNominal {
    pub fn g_rt(&self, q: &[f64]) -> Pose {
        self.g_rb * self.chain.fk(q) * self.g_dt
    }
}

/// Rotation `R` minimising `sum |R a_i - b_i|^2` (Kabsch).
fn kabsch(pairs: &[(Vector3<f64>, Vector3<f64>)]) -> Matrix3<f64> {
    let mut h = Matrix3::zeros();
    for (a, b) in pairs {
        h += b * a.transpose();
    }
    nearest_rotation(&h)
}

/// Best-fit rigid registration of the nominal model's base and tip frames to the markers, so
/// the nominal model is judged on its kinematics, not on where the markers were stuck.
///
/// Seeded from the calibrated model (the joint axes at zero give the base rotation, the RCM
/// the base position), then refined on all `samples` by Gauss-Newton over both poses.
pub fn register_nominal(
    chain: &DhChain,
    calibrated: &PoeModel,
    samples: &[Sample],
) -> Result<RegisteredNominal, CalibrationError> {
    let nominal = chain.to_poe();
    let dirs: Vec<(Vector3<f64>, Vector3<f64>)> = nominal
        .twists
        .iter()
        .zip(&calibrated.twists)
        .map(|(n, c)| {
            if n.is_prismatic() {
                (n.v.normalize(), c.v.normalize())
            } else {
                (n.w.normalize(), c.w.normalize())
            }
        })
        .collect();
    let rotation = kabsch(&dirs);
    // Both dVRK arms start with two revolute joints whose axes meet at the RCM.
    let rcm = |m: &PoeModel| {
        m.rcm_point()
            .ok_or_else(|| CalibrationError::Insufficient("the arm model has no remote centre of motion".into()))
    };
    let translation = rcm(calibrated)? - rotation * rcm(&nominal)?;
    let mut g_rb = Pose::new(rotation, translation);
    let mut g_dt = geometry::mean_pose(samples.iter().map(|s| (g_rb * chain.fk(&s.q)).inv_mul(&s.g_rt)));

    // Gauss-Newton on 12 parameters: left perturbation of g_rb, right perturbation of g_dt.
    let residuals = |g_rb: &Pose, g_dt: &Pose| -> DVector<f64> {
        let mut r = DVector::zeros(samples.len() * 6);
        for (k, s) in samples.iter().enumerate() {
            let e = (g_rb * &chain.fk(&s.q) * *g_dt).error_to(&s.g_rt);
            r.fixed_rows_mut::<6>(6 * k).copy_from(&e);
        }
        r
    };
    let update = |g_rb: &Pose, g_dt: &Pose, d: &[f64]| -> (Pose, Pose) {
        let a = Vector6::from_column_slice(&d[0..6]);
        let b = Vector6::from_column_slice(&d[6..12]);
        let local = Pose::identity().perturbed(&b);
        (g_rb.perturbed(&a), *g_dt * local)
    };
    let mut r = residuals(&g_rb, &g_dt);
    let mut cost = r.norm_squared();
    for _ in 0..30 {
        let h = 1e-7;
        let mut jac = DMatrix::zeros(r.len(), 12);
        for j in 0..12 {
            let mut d = [0.0; 12];
            d[j] = h;
            let (a, b) = update(&g_rb, &g_dt, &d);
            let col = (residuals(&a, &b) - &r) / h;
            jac.set_column(j, &col);
        }
        let jtj = jac.tr_mul(&jac) + DMatrix::identity(12, 12) * 1e-12;
        let Some(chol) = jtj.cholesky() else { break };
        let step = -chol.solve(&jac.tr_mul(&r));
        let (a, b) = update(&g_rb, &g_dt, step.as_slice());
        let r_new = residuals(&a, &b);
        let cost_new = r_new.norm_squared();
        if cost_new.is_nan() || cost_new >= cost {
            break;
        }
        let done = (cost - cost_new) < 1e-12 * cost;
        (g_rb, g_dt, r, cost) = (a, b, r_new, cost_new);
        if done {
            break;
        }
    }
    Ok(RegisteredNominal {
        chain: chain.clone(),
        g_rb,
        g_dt,
    })
}

/// The evaluation table.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Evaluation {
    /// Held-out motions evaluated.
    pub motions: usize,
    /// Nominal dVRK model (registered) vs markers.
    pub nominal: AxisErrors,
    /// Calibrated model vs markers.
    pub calibrated: AxisErrors,
    /// Calibrated model vs the noise-free truth (simulated data only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub calibrated_vs_truth: Option<AxisErrors>,
    /// Mean predicted tip-position standard deviation over the motions, mm per axis.
    pub predicted_tip_std_mm: [f64; 3],
}

/// Evaluates on `data.heldout` (or on the samples when there are no held-out motions).
pub fn evaluate(data: &Dataset, report: &crate::arm::fit::FitReport) -> Result<Evaluation, CalibrationError> {
    let motions = if data.heldout.is_empty() {
        &data.samples
    } else {
        &data.heldout
    };
    let chain = data.arm.nominal(data.tool);
    let registered = register_nominal(&chain, &report.model, &data.samples)?;
    let model = &report.model;
    let nominal = AxisErrors::from_pairs(
        motions
            .iter()
            .map(|s| (registered.g_rt(&s.q).translation, s.g_rt.translation)),
    );
    let calibrated = AxisErrors::from_pairs(motions.iter().map(|s| (model.fk(&s.q).translation, s.g_rt.translation)));
    let calibrated_vs_truth = data.truth.as_ref().map(|truth| {
        AxisErrors::from_pairs(
            motions
                .iter()
                .map(|s| (model.fk(&s.q).translation, truth.g_rt(&s.q).translation)),
        )
    });
    let mut std = [0.0; 3];
    let take = motions.len().min(50);
    for s in motions.iter().take(take) {
        let d = report.tip_position_std(&s.q);
        for axis in 0..3 {
            std[axis] += d[axis] * 1e3 / take.max(1) as f64;
        }
    }
    Ok(Evaluation {
        motions: motions.len(),
        nominal,
        calibrated,
        calibrated_vs_truth,
        predicted_tip_std_mm: std,
    })
}
