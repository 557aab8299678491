//! Placing the endoscope and the instrument in a scene from arms' TRUE kinematics.
//!
//! The left rectified camera pose comes from the ECM: `g_wc = g_w_ecm * fk_ecm(q) * g_ec`,
//! where `g_ec` turns dVRK's camera convention (x left, y up, z away) into ours (x right,
//! y down, z forward) and moves to the left lens. A setup draws a desired view from its seed
//! and places the arm bases so that the arms, at their drawn joint readings, produce it.

use geometry::{so3_exp, Pose, Vector3};
use kinematics::{ecm_nominal, perturbed_model, psm_nominal, EcmScope, Perturbation, PoeModel};
use nalgebra::Matrix3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::instrument::{Instrument, InstrumentKind};
use crate::scene::Scene;

/// The left rectified camera in the ECM's tip frame E.
pub fn g_ec(baseline_m: f64) -> Pose {
    Pose::new(
        Matrix3::new(-1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0),
        Vector3::new(0.5 * baseline_m, 0.0, 0.0),
    )
}

/// The rotation taking unit vector `a` onto unit vector `b` (the shortest one).
fn rotation_between(a: &Vector3<f64>, b: &Vector3<f64>) -> Matrix3<f64> {
    let axis = a.cross(b);
    let s = axis.norm();
    let c = a.dot(b);
    if s < 1e-12 {
        if c > 0.0 {
            return Matrix3::identity();
        }
        let (perp, _) = geometry::tangent_basis(a);
        return so3_exp(&(perp * std::f64::consts::PI));
    }
    so3_exp(&(axis / s * s.atan2(c)))
}

/// An arm placed in the world: its true model, base pose and joint readings.
#[derive(Clone, Debug)]
pub struct PlacedArm {
    pub true_model: PoeModel,
    pub g_wb: Pose,
    pub q: Vec<f64>,
}

/// A drawn scene setup: the ECM holding the camera, and optionally a PSM with an instrument.
#[derive(Clone, Debug)]
pub struct Setup {
    pub ecm: PlacedArm,
    pub psm: Option<(InstrumentKind, PlacedArm, f64)>,
    pub baseline_m: f64,
}

/// Options of [`Setup::draw`].
#[derive(Clone, Debug, PartialEq)]
pub struct SetupOptions {
    /// Camera distance to the tissue at the image centre, metres (drawn in this range).
    pub distance_m: (f64, f64),
    /// Where the instrument tip is aimed, as a fraction of the half field of view (1 = edge).
    pub tip_spread: f64,
}

impl Default for SetupOptions {
    fn default() -> Self {
        Self {
            distance_m: (0.065, 0.09),
            tip_spread: 0.5,
        }
    }
}

impl Setup {
    /// Draws a camera view of `scene` and an instrument (if `instrument` is given) from `seed`.
    pub fn draw(
        scene: &Scene,
        instrument: Option<InstrumentKind>,
        baseline_m: f64,
        fov_half_tan: (f64, f64),
        options: &SetupOptions,
        seed: u64,
    ) -> Setup {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5E7_0F);
        let perturbation = Perturbation::default();
        // Camera: above a point near the boundary, looking down with a little tilt and roll.
        let along = rng.random_range(-0.01..0.01);
        let [bx, by, _] = scene.shape.boundary_point(along);
        let (cx, cy) = (
            bx + rng.random_range(-0.006..0.006),
            by + rng.random_range(-0.006..0.006),
        );
        let ground = scene.shape.height(cx, cy);
        let distance = rng.random_range(options.distance_m.0..options.distance_m.1);
        let look_down = Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0);
        let tilt = so3_exp(&Vector3::new(
            rng.random_range(-0.15..0.15),
            rng.random_range(-0.15..0.15),
            0.0,
        ));
        let roll = so3_exp(&Vector3::new(0.0, 0.0, rng.random_range(-0.5..0.5)));
        let rotation = tilt * look_down * roll;
        let centre = Vector3::new(cx, cy, ground);
        let g_wc = Pose::new(rotation, centre - rotation.column(2) * distance);

        let ecm_true = perturbed_model(&ecm_nominal(EcmScope::Straight).to_poe(), &perturbation, &mut rng);
        let q_ecm = vec![
            rng.random_range(-0.3..0.3),
            rng.random_range(-0.3..0.3),
            rng.random_range(0.06..0.12),
            rng.random_range(-0.3..0.3),
        ];
        let g_be = ecm_true.fk(&q_ecm);
        let g_w_ecm = g_wc * (g_be * g_ec(baseline_m)).inverse();
        let ecm = PlacedArm {
            true_model: ecm_true,
            g_wb: g_w_ecm,
            q: q_ecm,
        };

        let psm = instrument.map(|kind| {
            let nominal = psm_nominal(kind.tool()).to_poe();
            let model = perturbed_model(&nominal, &perturbation, &mut rng);
            let lim = &model.limits;
            let q: Vec<f64> = (0..6)
                .map(|i| {
                    let (lo, hi) = (lim.lower[i], lim.upper[i]);
                    match i {
                        2 => rng.random_range(0.09..0.16),
                        3 => rng.random_range(-1.5..1.5),
                        _ => rng.random_range(0.6 * lo..0.6 * hi),
                    }
                })
                .collect();
            let jaw = match kind {
                InstrumentKind::Pch => 0.0,
                _ => rng.random_range(0.0..0.8),
            };
            // Aim the tip at a point in view, a few millimetres above the tissue.
            let fu = rng.random_range(-1.0..1.0) * options.tip_spread * fov_half_tan.0;
            let fv = rng.random_range(-1.0..1.0) * options.tip_spread * fov_half_tan.1;
            let ray_w = rotation * Vector3::new(fu, fv, 1.0);
            let mut t = distance;
            for _ in 0..20 {
                let p = g_wc.translation + ray_w * t;
                let dz = p.z - scene.shape.height(p.x, p.y);
                t += dz / (-ray_w.z).max(0.2) * 0.8;
            }
            let hit = g_wc.translation + ray_w * t;
            let target = hit + Vector3::new(0.0, 0.0, rng.random_range(0.002..0.008));
            // Shaft direction: coming down from the side, 25-60 degrees from vertical.
            let azimuth: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            let polar: f64 = rng.random_range(0.45..1.05);
            let shaft_w = Vector3::new(polar.sin() * azimuth.cos(), polar.sin() * azimuth.sin(), -polar.cos());
            let rcm = model.rcm_point().expect("a PSM has an RCM");
            let end = model.shaft_end_point(&q).expect("a PSM has a shaft");
            let shaft_b = (end - rcm).normalize();
            let spin = so3_exp(&(shaft_w * rng.random_range(-3.1..3.1)));
            let r_wb = spin * rotation_between(&shaft_b, &shaft_w);
            let tip_b = model.clone().with_tip_offset(Pose::identity()).fk(&q).translation;
            let g_wb = Pose::new(r_wb, target - r_wb * tip_b);
            (
                kind,
                PlacedArm {
                    true_model: model,
                    g_wb,
                    q,
                },
                jaw,
            )
        });
        Setup { ecm, psm, baseline_m }
    }

    /// The left rectified camera pose from the ECM's true kinematics.
    pub fn g_wc(&self) -> Pose {
        self.ecm.g_wb * self.ecm.true_model.fk(&self.ecm.q) * g_ec(self.baseline_m)
    }

    /// The instruments to draw, from the PSM's true kinematics.
    pub fn instruments(&self) -> Vec<Instrument> {
        self.psm
            .iter()
            .filter_map(|(kind, arm, jaw)| Instrument::from_arm(*kind, &arm.true_model, &arm.q, &arm.g_wb, *jaw))
            .collect()
    }
}
