//! A simulated marker tracker: the seed paper's external camera watching an ArUco marker on
//! the arm's base and one on a clip near the instrument tip (a PSM) or the endoscope's tip
//! (the ECM: any [`SharedArm`], its true forward kinematics is what the camera sees).
//!
//! It sees the arm's TRUE pose (that is what a camera sees), so arm calibration fitted to its
//! observations recovers the true kinematics up to the marker noise. The clip's pose on the
//! instrument is what the lab knows from the clip's drawing, [`MarkerMount::g_dt_nominal`], off
//! by a small mounting error drawn from the seed, as a real clip is.

use devices::{DeviceError, MarkerTracker};
use geometry::{so3_exp, Pose, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::world::SharedArm;

/// Where the markers sit and how well the tracker sees them.
#[derive(Clone, Debug, PartialEq)]
pub struct MarkerMount {
    /// The tip marker `T` in the instrument's tip frame `D` (its working point), as drawn.
    pub g_dt_nominal: Pose,
    /// Standard deviation of the clip's mounting error per axis, metres and radians.
    pub mount_sd_m: f64,
    pub mount_sd_rad: f64,
    /// Per-axis noise of one frame's marker pose, metres and radians.
    pub noise_sd_m: f64,
    pub noise_sd_rad: f64,
}

impl Default for MarkerMount {
    /// A clip 12 mm back from the working point along the tip frame's z (towards the wrist), mounted within ~0.2 mm and
    /// 0.3 degrees; the noise of `calibration::arm::simulate::SweepSettings`' defaults.
    fn default() -> Self {
        MarkerMount {
            g_dt_nominal: Pose::from_translation(Vector3::new(0.0, 0.0, -0.012)),
            mount_sd_m: 0.0002,
            mount_sd_rad: 0.3f64.to_radians(),
            noise_sd_m: 0.0005,
            noise_sd_rad: 0.3f64.to_radians(),
        }
    }
}

/// The simulated tracker of one arm. Deterministic in its seed.
pub struct SimMarkerTracker {
    arm: SharedArm,
    /// The arm's base `B` in the base marker's frame `R` (somewhere on the table).
    g_rb: Pose,
    /// The clip as actually mounted.
    g_dt: Pose,
    mount: MarkerMount,
    rng: ChaCha8Rng,
}

/// Three independent zero-mean normal samples: a rotation vector or a translation error.
fn gaussian_vector<R: Rng + ?Sized>(rng: &mut R, sd: f64) -> Vector3<f64> {
    let n = Normal::new(0.0, sd.max(0.0)).expect("finite standard deviation");
    Vector3::new(n.sample(rng), n.sample(rng), n.sample(rng))
}

impl SimMarkerTracker {
    pub fn new(arm: SharedArm, mount: MarkerMount, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let g_rb = Pose::new(
            so3_exp(&Vector3::new(
                rng.random_range(-3.0..3.0),
                rng.random_range(-3.0..3.0),
                rng.random_range(-3.0..3.0),
            )),
            Vector3::new(
                rng.random_range(-0.3..0.3),
                rng.random_range(-0.3..0.3),
                rng.random_range(-0.3..0.3),
            ),
        );
        let g_dt = Pose::new(
            mount.g_dt_nominal.rotation * so3_exp(&gaussian_vector(&mut rng, mount.mount_sd_rad)),
            mount.g_dt_nominal.translation + gaussian_vector(&mut rng, mount.mount_sd_m),
        );
        SimMarkerTracker {
            arm,
            g_rb,
            g_dt,
            mount,
            rng,
        }
    }

    /// GROUND TRUTH: the clip as mounted, for tests.
    pub fn true_g_dt(&self) -> Pose {
        self.g_dt
    }

    /// GROUND TRUTH: the arm's base in the base marker's frame, for tests and for a
    /// simulated dataset's truth.
    pub fn true_g_rb(&self) -> Pose {
        self.g_rb
    }
}

impl MarkerTracker for SimMarkerTracker {
    fn name(&self) -> &str {
        "simulated marker tracker"
    }

    fn g_rt(&mut self) -> Result<Pose, DeviceError> {
        let g_bd = self.arm.with(|arm| {
            let q = devices::Arm::measured_js(arm)?.position;
            Ok::<_, DeviceError>(arm.true_model().fk(&q))
        })?;
        let g = self.g_rb * g_bd * self.g_dt;
        let dr = gaussian_vector(&mut self.rng, self.mount.noise_sd_rad);
        let dp = gaussian_vector(&mut self.rng, self.mount.noise_sd_m);
        Ok(Pose::new(g.rotation * so3_exp(&dr), g.translation + dp))
    }
}
