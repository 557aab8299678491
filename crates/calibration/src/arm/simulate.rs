//! Synthetic calibration data collected the way the seed paper collected it.
//!
//! Each joint is swept from its minimum to its maximum of the paper's calibration ranges with
//! the other readings at zero; at each stop the tip-marker pose is measured in `frames_averaged`
//! noisy frames and averaged. A random "true" arm (nominal plus perturbed twists, alpha and
//! beta) produces the poses, and the base and tip markers are placed arbitrarily, not aligned
//! with dVRK's frames. Held-out random motions (all joints at once) are recorded the same way.

use geometry::{mean_pose, so3_exp, Pose, Vector3};
use kinematics::{calibration_sweep_ranges, perturbed_model, ArmKind, Perturbation, PsmTool};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, StandardNormal};

use crate::arm::dataset::{Dataset, NoiseFile, Sample, Truth};

/// Settings of [`simulate_sweeps`].
#[derive(Clone, Debug, PartialEq)]
pub struct SweepSettings {
    pub arm: ArmKind,
    /// PSM instrument (ignored for the ECM).
    pub tool: PsmTool,
    pub seed: u64,
    /// Per-axis standard deviation of the marker position noise in one frame, millimetres.
    pub noise_mm: f64,
    /// Per-axis standard deviation of the marker rotation noise in one frame, degrees.
    pub noise_deg: f64,
    /// Frames averaged per stop (the paper averages 10).
    pub frames_averaged: usize,
    /// Sweep samples in all (the paper: 1950 per PSM, 1700 for the ECM).
    pub samples: usize,
    /// Held-out random motions.
    pub heldout: usize,
    /// How far the true arm is from nominal.
    pub perturbation: Perturbation,
}

impl SweepSettings {
    pub fn new(arm: ArmKind, seed: u64) -> Self {
        Self {
            arm,
            tool: PsmTool::Hook,
            seed,
            noise_mm: 0.5,
            noise_deg: 0.3,
            frames_averaged: 10,
            samples: match arm {
                ArmKind::Psm => 1950,
                ArmKind::Ecm => 1700,
            },
            heldout: 200,
            perturbation: Perturbation::default(),
        }
    }
}

/// A pose with a uniformly random rotation and a translation of up to `reach_m` per axis.
fn random_pose<R: Rng + ?Sized>(rng: &mut R, reach_m: f64) -> Pose {
    // Uniform rotation from a normalised 4D Gaussian (a uniform unit quaternion).
    let q: [f64; 4] = std::array::from_fn(|_| StandardNormal.sample(rng));
    let quat = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]));
    let t = Vector3::new(
        rng.random_range(-reach_m..reach_m),
        rng.random_range(-reach_m..reach_m),
        rng.random_range(-reach_m..reach_m),
    );
    Pose::new(quat.to_rotation_matrix().into_inner(), t)
}

/// The average of `frames` noisy measurements of `g`: mean position, chordal mean rotation.
fn measure<R: Rng + ?Sized>(g: &Pose, settings: &SweepSettings, rng: &mut R) -> Pose {
    let pos = Normal::new(0.0, settings.noise_mm * 1e-3).expect("finite noise");
    let rot = Normal::new(0.0, settings.noise_deg.to_radians()).expect("finite noise");
    let frames: Vec<Pose> = (0..settings.frames_averaged.max(1))
        .map(|_| {
            let dp = Vector3::new(pos.sample(rng), pos.sample(rng), pos.sample(rng));
            let dr = Vector3::new(rot.sample(rng), rot.sample(rng), rot.sample(rng));
            Pose::new(g.rotation * so3_exp(&dr), g.translation + dp)
        })
        .collect();
    mean_pose(frames)
}

/// Readings of the sweeps: joint i from its minimum to its maximum with the others at zero.
pub fn sweep_readings(arm: ArmKind, samples: usize) -> Vec<Vec<f64>> {
    let ranges = calibration_sweep_ranges(arm);
    let n = ranges.len();
    let per_joint = (samples / n).max(2);
    let mut out = Vec::with_capacity(per_joint * n);
    for (i, (lo, hi)) in ranges.iter().enumerate() {
        for k in 0..per_joint {
            let mut q = vec![0.0; n];
            q[i] = lo + (hi - lo) * k as f64 / (per_joint - 1) as f64;
            out.push(q);
        }
    }
    out
}

/// Generates a dataset with its ground truth. Deterministic in `settings.seed`.
pub fn simulate_sweeps(settings: &SweepSettings) -> Dataset {
    let mut rng = ChaCha8Rng::seed_from_u64(settings.seed);
    let tool = (settings.arm == ArmKind::Psm).then_some(settings.tool);
    let nominal = settings.arm.nominal(tool).to_poe();
    let model = perturbed_model(&nominal, &settings.perturbation, &mut rng);
    // Base marker somewhere on the table, tip marker on a clip near the wrist.
    let g_rb = random_pose(&mut rng, 0.3);
    let g_dt = random_pose(&mut rng, 0.02);
    let truth = Truth { model, g_rb, g_dt };

    let samples = sweep_readings(settings.arm, settings.samples)
        .into_iter()
        .map(|q| {
            let g_rt = measure(&truth.g_rt(&q), settings, &mut rng);
            Sample { q, g_rt }
        })
        .collect();
    let ranges = calibration_sweep_ranges(settings.arm);
    let heldout = (0..settings.heldout)
        .map(|_| {
            let q: Vec<f64> = ranges.iter().map(|(lo, hi)| rng.random_range(*lo..=*hi)).collect();
            let g_rt = measure(&truth.g_rt(&q), settings, &mut rng);
            Sample { q, g_rt }
        })
        .collect();
    Dataset {
        arm: settings.arm,
        tool,
        samples,
        heldout,
        noise: Some(NoiseFile {
            position_mm: settings.noise_mm,
            rotation_deg: settings.noise_deg,
            frames_averaged: settings.frames_averaged,
        }),
        seed: Some(settings.seed),
        truth: Some(truth),
    }
}
