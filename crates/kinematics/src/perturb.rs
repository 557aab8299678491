//! "True" arms that differ from the nominal model the way real ones do.
//!
//! Real dVRK arms deviate from the DH tables by tilted and shifted joint axes, joint readings
//! with scale and offset errors, and a different home pose. The simulator and the synthetic
//! calibration data draw such arms from a seed with these perturbations.

use geometry::{so3_exp, tangent_basis, Pose, Twist, Vector3};
use rand::Rng;
use rand_distr::{Distribution, Normal};

use crate::joint::JointKind;
use crate::poe::PoeModel;

/// Standard deviations of the perturbation of each part of a model.
#[derive(Clone, Debug, PartialEq)]
pub struct Perturbation {
    /// Tilt of each revolute axis and of the prismatic direction, radians.
    pub axis_tilt_rad: f64,
    /// Shift of each revolute axis line, metres.
    pub axis_shift_m: f64,
    /// Relative error of each joint scale `alpha`.
    pub scale: f64,
    /// Offset `beta` of each revolute joint, radians.
    pub offset_rad: f64,
    /// Offset `beta` of each prismatic joint, metres.
    pub offset_m: f64,
    /// Shift of the home pose `g_0`, metres.
    pub home_shift_m: f64,
    /// Tilt of the home pose `g_0`, radians.
    pub home_tilt_rad: f64,
}

impl Perturbation {
    /// Every standard deviation multiplied by `factor`.
    pub fn scaled(&self, factor: f64) -> Perturbation {
        Perturbation {
            axis_tilt_rad: self.axis_tilt_rad * factor,
            axis_shift_m: self.axis_shift_m * factor,
            scale: self.scale * factor,
            offset_rad: self.offset_rad * factor,
            offset_m: self.offset_m * factor,
            home_shift_m: self.home_shift_m * factor,
            home_tilt_rad: self.home_tilt_rad * factor,
        }
    }
}

impl Default for Perturbation {
    /// Sized so that nominal FK of the readings misses the true tip by tens of millimetres over
    /// the workspace, as the seed paper measured on hardware (11 / 50 / 21 mm per axis, of which
    /// part came from the setup joints).
    fn default() -> Self {
        Self {
            axis_tilt_rad: 0.02,
            axis_shift_m: 0.005,
            scale: 0.03,
            offset_rad: 0.08,
            offset_m: 0.01,
            home_shift_m: 0.005,
            home_tilt_rad: 0.02,
        }
    }
}

fn normal(sigma: f64) -> Normal<f64> {
    Normal::new(0.0, sigma.abs()).expect("a finite standard deviation")
}

fn tilt<R: Rng + ?Sized>(axis: &Vector3<f64>, sigma: f64, rng: &mut R) -> Vector3<f64> {
    let (b1, b2) = tangent_basis(axis);
    let n = normal(sigma);
    (axis + b1 * n.sample(rng) + b2 * n.sample(rng)).normalize()
}

/// A random "true" arm around `nominal` (which should have `alpha = 1`, `beta = 0`).
pub fn perturbed_model<R: Rng + ?Sized>(nominal: &PoeModel, p: &Perturbation, rng: &mut R) -> PoeModel {
    let mut model = nominal.clone();
    let shift = normal(p.axis_shift_m);
    for i in 0..model.dof() {
        let xi = model.twists[i];
        match model.kinds[i] {
            JointKind::Revolute => {
                let w = tilt(&xi.w, p.axis_tilt_rad, rng);
                let (b1, b2) = tangent_basis(&w);
                let point = xi.axis_point() + b1 * shift.sample(rng) + b2 * shift.sample(rng);
                model.twists[i] = Twist::revolute(w, point);
                model.beta[i] = normal(p.offset_rad).sample(rng);
            }
            JointKind::Prismatic => {
                model.twists[i] = Twist::prismatic(tilt(&xi.v, p.axis_tilt_rad, rng));
                model.beta[i] = normal(p.offset_m).sample(rng);
            }
        }
        model.alpha[i] = 1.0 + normal(p.scale).sample(rng);
    }
    let home_shift = Vector3::new(
        normal(p.home_shift_m).sample(rng),
        normal(p.home_shift_m).sample(rng),
        normal(p.home_shift_m).sample(rng),
    );
    let home_tilt = Vector3::new(
        normal(p.home_tilt_rad).sample(rng),
        normal(p.home_tilt_rad).sample(rng),
        normal(p.home_tilt_rad).sample(rng),
    );
    model.g_0 = Pose::new(
        so3_exp(&home_tilt) * model.g_0.rotation,
        model.g_0.translation + home_shift,
    );
    model
}
