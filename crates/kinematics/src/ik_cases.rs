//! Reproducible IK test cases and their statistics, shared by the tests and `dissect bench ik`.

use geometry::Pose;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::ik::{effective_bounds, solve_ik, IkOptions};
use crate::joint::JointKind;
use crate::poe::PoeModel;

/// A reachable target (FK of in-limit joints `q_true`) and a nearby seed.
#[derive(Clone, Debug)]
pub struct IkCase {
    pub q_true: Vec<f64>,
    pub target: Pose,
    pub seed: Vec<f64>,
}

/// `count` cases with joints drawn uniformly within the effective bounds (limits and RCM
/// rule) and seeds perturbed by up to `seed_rad` (revolute) / `seed_m` (prismatic), clamped
/// into the bounds. Deterministic in `rng_seed`.
pub fn random_ik_cases(
    model: &PoeModel,
    options: &IkOptions,
    count: usize,
    seed_rad: f64,
    seed_m: f64,
    rng_seed: u64,
) -> Vec<IkCase> {
    let mut rng = ChaCha8Rng::seed_from_u64(rng_seed);
    let (lower, upper) = effective_bounds(model, options);
    (0..count)
        .map(|_| {
            let q_true: Vec<f64> = (0..model.dof())
                .map(|i| rng.random_range(lower[i]..=upper[i]))
                .collect();
            let seed = q_true
                .iter()
                .enumerate()
                .map(|(i, q)| {
                    let r = match model.kinds[i] {
                        JointKind::Revolute => seed_rad,
                        JointKind::Prismatic => seed_m,
                    };
                    (q + rng.random_range(-r..=r)).clamp(lower[i], upper[i])
                })
                .collect();
            IkCase {
                target: model.fk(&q_true),
                q_true,
                seed,
            }
        })
        .collect()
}

/// How a batch of IK solves went.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct IkStats {
    pub cases: usize,
    /// Solved to `< 1e-6 m` and `< 1e-5 rad` with every joint inside the effective bounds.
    pub converged: usize,
    pub max_position_error_m: f64,
    pub max_rotation_error_rad: f64,
    pub mean_iterations: f64,
}

impl IkStats {
    pub fn rate(&self) -> f64 {
        self.converged as f64 / self.cases.max(1) as f64
    }
}

/// Solves every case and checks each answer independently of the solver's own verdict.
pub fn ik_statistics(model: &PoeModel, options: &IkOptions, cases: &[IkCase]) -> IkStats {
    let (lower, upper) = effective_bounds(model, options);
    let mut stats = IkStats {
        cases: cases.len(),
        ..IkStats::default()
    };
    let mut iterations = 0usize;
    for case in cases {
        if let Ok(sol) = solve_ik(model, &case.target, &case.seed, options) {
            let g = model.fk(&sol.q);
            let e = g.error_to(&case.target);
            let ep = e.fixed_rows::<3>(0).norm();
            let er = e.fixed_rows::<3>(3).norm();
            let in_limits = sol.q.iter().enumerate().all(|(i, q)| *q >= lower[i] && *q <= upper[i]);
            if ep < 1e-6 && er < 1e-5 && in_limits {
                stats.converged += 1;
            }
            stats.max_position_error_m = stats.max_position_error_m.max(ep);
            stats.max_rotation_error_rad = stats.max_rotation_error_rad.max(er);
            iterations += sol.iterations;
        }
    }
    stats.mean_iterations = iterations as f64 / stats.converged.max(1) as f64;
    stats
}
