//! Tip localisation: the hook's working point in the left rectified camera frame C, every
//! cycle, from the arm model and the camera together.
//!
//! What each source can tell:
//! - **Kinematics** (`g_rc^-1 * fk(q)`, the working point of the model through the
//!   registration) is smooth and always there, but biased by the model's error (millimetres for
//!   the nominal dVRK model), and the bias changes slowly as the arm moves.
//! - **The tip keypoint** in the left image puts the tip on a ray through its pixel very well
//!   (1 px is 0.17 mm across at 80 mm with the simulated scope), but says nothing about depth.
//! - **Disparity** at the tip gives depth, poorly: with a 4.5 mm baseline and fx = 475 px one
//!   pixel of disparity is 3 mm of depth at 80 mm. And the hook is thin (1.2-1.6 mm): the
//!   matcher often has no disparity of its own there, or gives the tissue behind it, which is
//!   farther by the hover height. [`tip_disparity`] only takes disparities consistent with the
//!   predicted tip depth, and the filter's gate catches what still gets through. (On the
//!   simulator's rendered frames SGM does find the tip's own disparity in nearly every frame,
//!   but about +0.25 px biased, 0.6-1 mm too near: [`TipParams::disparity_bias_px`].)
//!
//! The fusion ([`TipLocaliser`]) estimates the kinematic offset `b = tip - kinematic tip` in C
//! with a Kalman filter (random walk, faster while the arm moves): each cycle's tip is the
//! kinematic tip plus the filtered offset, smooth like the kinematics and unbiased like the
//! camera. Vision enters as the measurement `(u, v)` of the keypoint and, when there is one,
//! the disparity `d`, each with its own noise, through the projection's Jacobian: the pixel
//! corrects the two directions across the ray at once; the depth is corrected slowly, by the
//! disparity averaged over many cycles, or not at all when no disparity comes (the depth then
//! stays the kinematics'). A measurement whose innovation fails a chi-square gate is rejected
//! (a gross keypoint error, the tissue behind the hook); a disparity alone that fails is
//! dropped and the pixel kept. Confidence falls while vision is missing or rejected.
//!
//! ```
//! use control::{HookKeypoints, Keypoint, TipLocaliser, TipObservation, TipParams, VisionUse};
//! use geometry::Pose;
//! use kinematics::{psm_nominal, PsmTool, HOOK_WORKING_POINT_M};
//! use nalgebra::{Matrix3, Vector3};
//! use stereo::RectifiedStereo;
//!
//! let camera = RectifiedStereo { fx_px: 475.0, fy_px: 475.0, cx_px: 319.5, cy_px: 255.5,
//!                                baseline_m: 0.0045, doffs_px: 0.0 };
//! let model = psm_nominal(PsmTool::Hook).to_poe()
//!     .with_tip_offset(Pose::from_translation(Vector3::from(HOOK_WORKING_POINT_M)));
//! let q = [0.1, -0.1, 0.12, 0.2, 0.1, -0.1];
//! // The camera 80 mm above the model's tip, looking down at it.
//! let g_rc = Pose::new(Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0),
//!                      model.fk(&q).translation + Vector3::new(0.0, 0.0, 0.08));
//! let mut tip = TipLocaliser::new(camera, model, g_rc, TipParams::default())?;
//! // The camera sees the tip 10 px right of where the model puts it (0.17 mm per px here).
//! let seen = TipObservation {
//!     keypoints: HookKeypoints {
//!         tip_left: Some(Keypoint { px: [329.5, 255.5], confidence: 0.9 }),
//!         ..HookKeypoints::default()
//!     },
//!     tip_disparity_px: None,
//! };
//! let mut estimate = tip.update(0.0, &q, &seen)?;
//! for i in 1..20 {
//!     estimate = tip.update(0.05 * i as f64, &q, &seen)?;
//! }
//! assert_eq!(estimate.vision, VisionUse::Pixel);
//! let moved = estimate.tip_c - estimate.kinematic_c;
//! assert!((moved.x - 10.0 * 0.08 / 475.0).abs() < 2e-5, "{moved}");
//! // A keypoint 50 px away is an outlier, not a motion.
//! let outlier = TipObservation {
//!     keypoints: HookKeypoints {
//!         tip_left: Some(Keypoint { px: [379.5, 255.5], confidence: 0.9 }),
//!         ..HookKeypoints::default()
//!     },
//!     tip_disparity_px: None,
//! };
//! assert!(matches!(tip.update(1.0, &q, &outlier)?.vision, VisionUse::Rejected { .. }));
//! # Ok::<(), control::ControlError>(())
//! ```

use geometry::Pose;
use kinematics::PoeModel;
use nalgebra::{DMatrix, DVector, Matrix3, Vector3};
use serde::{Deserialize, Serialize};
use stereo::{Disparity, RectifiedStereo};

use crate::error::{check_finite, check_positive};
use crate::ControlError;

/// One detected keypoint: pixel in the left rectified image C and the detector's confidence.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Keypoint {
    /// `[u, v]`, pixels (column, row) of the left rectified image.
    pub px: [f64; 2],
    /// In [0, 1].
    pub confidence: f64,
}

/// The hook's five keypoints as the detector names them (`None` where not detected). Only
/// `tip_left`, the working tip, is used here; the others are carried for plausibility checks
/// by the caller.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct HookKeypoints {
    /// `TipLeft`: the hook's working tip.
    pub tip_left: Option<Keypoint>,
    /// `TipRight`: the bend of the hook.
    pub tip_right: Option<Keypoint>,
    /// `TipCenter`: the wrist-yaw axis (dVRK's tip frame origin).
    pub tip_center: Option<Keypoint>,
    /// `Edge`: the end of the shaft (wrist-pitch axis).
    pub edge: Option<Keypoint>,
    /// `Head`: the collar on the shaft 10 mm behind its end.
    pub head: Option<Keypoint>,
}

/// What the camera gives about the tip in one frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TipObservation {
    pub keypoints: HookKeypoints,
    /// Disparity of the tip itself (left minus right column, pixels), if known: from
    /// [`tip_disparity`] on the disparity map, or from matching the tip along its row.
    pub tip_disparity_px: Option<f64>,
}

/// Parameters of the fusion.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TipParams {
    /// Keypoint noise (one axis), pixels.
    pub pixel_sd_px: f64,
    /// Error of the tip disparity, pixels: more than the matcher's noise, because a thin
    /// hook's disparity is often partly the tissue's behind it (a bias the gate cannot see).
    pub disparity_sd_px: f64,
    /// Subtracted from every tip disparity, pixels: SGM on the simulator's rendered frames
    /// gives the tip +0.25 px on average (the thin hook's nearer parts win the matching
    /// window; `examples/tip_disparity_probe.rs`), 0.6-1 mm too near at 80 mm. A matcher that
    /// models the wire's surface (the app's `tip_match`) needs none. Measure it on the real
    /// matcher before setting it.
    pub disparity_bias_px: f64,
    /// A disparity further than this many standard deviations (of its predicted innovation)
    /// from the predicted one is dropped before the joint gate.
    pub disparity_gate_sigma: f64,
    /// Keypoints below this confidence count as missing.
    pub min_keypoint_confidence: f64,
    /// Chi-square gate on the normalised innovation (99.9 % for 2 and 3 dimensions by default).
    pub gate_chi2_pixel: f64,
    pub gate_chi2_pixel_disparity: f64,
    /// Prior uncertainty of the offset (one axis) at start and on re-acquisition, metres: the
    /// model error left by the registration.
    pub initial_offset_sd_m: f64,
    /// Spread of the offset over the workspace (one axis), metres: about the registration's
    /// rms residual. The registration leaves the offset zero on average, so where vision
    /// cannot see it (depth without disparity) the estimate returns to zero, not wanders.
    pub offset_prior_sd_m: f64,
    /// Distance the kinematic tip moves over which the offset forgets itself (returns to the
    /// prior), metres.
    pub offset_correlation_m: f64,
    /// Random walk of the offset while the arm is still, metres per sqrt(second).
    pub offset_drift_sd_m_per_sqrt_s: f64,
    /// Change of the offset per metre the kinematic tip moves (one axis): how fast the model
    /// error varies over the workspace.
    pub offset_drift_per_m: f64,
    /// After this many rejected keypoints in a row the offset is re-acquired (prior reset):
    /// the filter was wrong, not the camera.
    pub reacquire_after: usize,
    /// After this many keypoints in a row rejected against the filter's offset but agreeing
    /// with the kinematics (offset zero, spread `offset_prior_sd_m`, the same gates), the
    /// offset is re-anchored to zero: camera and arm agree, the filter alone is off (a keypoint
    /// that sat on the wrong spot for a second pulled it 2.4 mm away on validation liver 104,
    /// and every right keypoint after it was rejected).
    pub reanchor_after: usize,
    /// Confidence halves for every this many seconds without accepted vision.
    pub confidence_half_life_s: f64,
    /// Offset uncertainty across the camera ray at which the confidence is halved, metres.
    pub confident_sd_m: f64,
}

impl Default for TipParams {
    fn default() -> Self {
        Self {
            pixel_sd_px: 1.0,
            disparity_sd_px: 1.0,
            disparity_bias_px: 0.0,
            disparity_gate_sigma: 2.0,
            min_keypoint_confidence: 0.3,
            gate_chi2_pixel: 13.82,
            gate_chi2_pixel_disparity: 16.27,
            initial_offset_sd_m: 0.005,
            offset_prior_sd_m: 0.003,
            offset_correlation_m: 0.2,
            offset_drift_sd_m_per_sqrt_s: 0.0001,
            offset_drift_per_m: 0.15,
            reacquire_after: 8,
            reanchor_after: 5,
            confidence_half_life_s: 0.25,
            confident_sd_m: 0.0005,
        }
    }
}

impl TipParams {
    pub fn validate(&self) -> Result<(), ControlError> {
        check_positive("tip.pixel_sd_px", self.pixel_sd_px)?;
        check_positive("tip.disparity_sd_px", self.disparity_sd_px)?;
        check_positive("tip.disparity_gate_sigma", self.disparity_gate_sigma)?;
        check_positive("tip.gate_chi2_pixel", self.gate_chi2_pixel)?;
        check_positive("tip.gate_chi2_pixel_disparity", self.gate_chi2_pixel_disparity)?;
        check_positive("tip.initial_offset_sd_m", self.initial_offset_sd_m)?;
        check_positive("tip.offset_prior_sd_m", self.offset_prior_sd_m)?;
        check_positive("tip.offset_correlation_m", self.offset_correlation_m)?;
        check_positive("tip.confidence_half_life_s", self.confidence_half_life_s)?;
        check_positive("tip.confident_sd_m", self.confident_sd_m)?;
        for (field, v) in [
            ("tip.min_keypoint_confidence", self.min_keypoint_confidence),
            ("tip.disparity_bias_px (absolute value)", self.disparity_bias_px.abs()),
            ("tip.offset_drift_sd_m_per_sqrt_s", self.offset_drift_sd_m_per_sqrt_s),
            ("tip.offset_drift_per_m", self.offset_drift_per_m),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(ControlError::BadParam {
                    field: field.into(),
                    value: v.to_string(),
                    reason: "must be >= 0 and finite".into(),
                });
            }
        }
        for (field, frames) in [
            ("tip.reacquire_after", self.reacquire_after),
            ("tip.reanchor_after", self.reanchor_after),
        ] {
            if frames == 0 {
                return Err(ControlError::BadParam {
                    field: field.into(),
                    value: "0".into(),
                    reason: "must be at least 1".into(),
                });
            }
        }
        Ok(())
    }
}

/// What happened to this cycle's vision.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub enum VisionUse {
    /// No tip keypoint, or one below the confidence threshold.
    Missing,
    /// Failed the gate (normalised innovation squared given).
    Rejected { nis: f64 },
    /// The pixel was used; no disparity, or the disparity failed the gate.
    Pixel,
    /// Pixel and disparity used.
    PixelAndDisparity,
}

/// The tip this cycle, camera frame C, metres.
#[derive(Clone, Debug, PartialEq)]
pub struct TipEstimate {
    /// Fused: kinematic tip plus the filtered offset.
    pub tip_c: Vector3<f64>,
    /// Vision alone (keypoint pixel and tip disparity triangulated), when both are there.
    pub vision_c: Option<Vector3<f64>>,
    /// Kinematics alone: the model's working point through the registration.
    pub kinematic_c: Vector3<f64>,
    /// In [0, 1]: halves every `confidence_half_life_s` without accepted vision, and falls as
    /// the offset across the camera ray grows uncertain. The depth along the ray is not in
    /// it: without disparity it is the kinematics' (registration-level error) by design.
    pub confidence: f64,
    /// This cycle's vision corrected the estimate.
    pub used_vision: bool,
    pub vision: VisionUse,
    /// Root of the offset covariance's trace, metres.
    pub offset_sd_m: f64,
    /// The same across the camera ray only (what the keypoint pins down), metres.
    pub across_ray_sd_m: f64,
}

/// The fusion filter. See the module documentation.
#[derive(Clone, Debug, PartialEq)]
pub struct TipLocaliser {
    camera: RectifiedStereo,
    model: PoeModel,
    g_cr: Pose,
    params: TipParams,
    offset_c: Vector3<f64>,
    cov: Matrix3<f64>,
    last_stamp_s: Option<f64>,
    last_kinematic_c: Option<Vector3<f64>>,
    last_accepted_s: Option<f64>,
    rejected_in_a_row: usize,
    /// Rejected keypoints in a row that agreed with the kinematics.
    agreeing_in_a_row: usize,
    reanchors: usize,
}

impl TipLocaliser {
    /// `camera`: the rectified stereo geometry of the images the keypoints come from;
    /// `model`: the arm model whose tip offset is the hook's working point (nominal or
    /// calibrated); `g_rc`: the registration (camera in the PSM base).
    pub fn new(camera: RectifiedStereo, model: PoeModel, g_rc: Pose, params: TipParams) -> Result<Self, ControlError> {
        params.validate()?;
        for (field, v) in [
            ("camera.fx_px", camera.fx_px),
            ("camera.fy_px", camera.fy_px),
            ("camera.baseline_m", camera.baseline_m),
        ] {
            check_positive(field, v)?;
        }
        if ![camera.cx_px, camera.cy_px, camera.doffs_px]
            .iter()
            .all(|v| v.is_finite())
        {
            return Err(ControlError::BadParam {
                field: "camera.cx_px/cy_px/doffs_px".into(),
                value: format!("{}/{}/{}", camera.cx_px, camera.cy_px, camera.doffs_px),
                reason: "must be finite".into(),
            });
        }
        g_rc.validate("g_rc", 1e-6).map_err(|source| ControlError::BadPose {
            field: "g_rc".into(),
            source,
        })?;
        let s0 = params.initial_offset_sd_m;
        Ok(Self {
            camera,
            model,
            g_cr: g_rc.inverse(),
            offset_c: Vector3::zeros(),
            cov: Matrix3::identity() * (s0 * s0),
            params,
            last_stamp_s: None,
            last_kinematic_c: None,
            last_accepted_s: None,
            rejected_in_a_row: 0,
            agreeing_in_a_row: 0,
            reanchors: 0,
        })
    }

    pub fn params(&self) -> &TipParams {
        &self.params
    }

    /// The filtered kinematic offset (tip minus kinematic tip), C, metres.
    pub fn offset_c(&self) -> Vector3<f64> {
        self.offset_c
    }

    /// Starts the offset at `offset_c` with uncertainty `sd_m` (one axis), e.g. the offset
    /// seen at the end of the registration poses.
    pub fn set_offset(&mut self, offset_c: Vector3<f64>, sd_m: f64) -> Result<(), ControlError> {
        check_finite("offset_c", &offset_c)?;
        check_positive("offset sd_m", sd_m)?;
        self.offset_c = offset_c;
        self.cov = Matrix3::identity() * (sd_m * sd_m);
        Ok(())
    }

    /// The model's working point through the registration, C.
    pub fn kinematic_tip_c(&self, q: &[f64]) -> Result<Vector3<f64>, ControlError> {
        if q.len() != self.model.dof() {
            return Err(ControlError::JointCount {
                field: "tip localisation joints".into(),
                expected: self.model.dof(),
                got: q.len(),
            });
        }
        if let Some(i) = q.iter().position(|v| !v.is_finite()) {
            return Err(ControlError::BadParam {
                field: format!("joints[{i}]"),
                value: q[i].to_string(),
                reason: "must be finite".into(),
            });
        }
        Ok(self.g_cr.transform_point(&self.model.fk(q).translation))
    }

    /// The fused tip now (no vision this cycle): the kinematic tip at `q` plus the offset.
    pub fn predict(&self, q: &[f64]) -> Result<Vector3<f64>, ControlError> {
        Ok(self.kinematic_tip_c(q)? + self.offset_c)
    }

    /// One cycle: joint readings `q` and the camera's observation at `stamp_s` (seconds,
    /// non-decreasing).
    pub fn update(
        &mut self,
        stamp_s: f64,
        q: &[f64],
        observation: &TipObservation,
    ) -> Result<TipEstimate, ControlError> {
        if !stamp_s.is_finite() {
            return Err(ControlError::BadParam {
                field: "stamp_s".into(),
                value: stamp_s.to_string(),
                reason: "must be finite".into(),
            });
        }
        if let Some(last) = self.last_stamp_s {
            if stamp_s < last {
                return Err(ControlError::BadParam {
                    field: "stamp_s".into(),
                    value: stamp_s.to_string(),
                    reason: format!("goes back in time (last {last})"),
                });
            }
        }
        let kinematic_c = self.kinematic_tip_c(q)?;
        // Predict: the offset drifts with time and with motion of the tip, and returns toward
        // its prior (zero, spread `offset_prior_sd_m`) as the arm moves away.
        let dt = self.last_stamp_s.map_or(0.0, |last| stamp_s - last);
        let moved = self.last_kinematic_c.map_or(0.0, |k| (kinematic_c - k).norm());
        let p = &self.params;
        let a = (-moved / p.offset_correlation_m).exp();
        let q_var = p.offset_drift_sd_m_per_sqrt_s.powi(2) * dt
            + (p.offset_drift_per_m * moved).powi(2)
            + (1.0 - a * a) * p.offset_prior_sd_m.powi(2);
        self.offset_c *= a;
        self.cov = self.cov * (a * a) + Matrix3::identity() * q_var;
        self.last_stamp_s = Some(stamp_s);
        self.last_kinematic_c = Some(kinematic_c);

        let tip = observation
            .keypoints
            .tip_left
            .filter(|k| k.confidence.is_finite() && k.confidence >= p.min_keypoint_confidence)
            .filter(|k| k.px.iter().all(|v| v.is_finite()));
        let disparity = observation
            .tip_disparity_px
            .filter(|d| d.is_finite())
            .map(|d| d - p.disparity_bias_px);
        let vision_c = tip.and_then(|k| {
            disparity
                .and_then(|d| self.camera.point(k.px[0], k.px[1], d))
                .map(Vector3::from)
        });
        let mut vision = match tip {
            None => VisionUse::Missing,
            Some(k) => self.correct(&kinematic_c, k.px, disparity),
        };
        if let (VisionUse::Rejected { .. }, Some(k)) = (vision, tip) {
            let agrees = self.agrees_with_kinematics(&kinematic_c, k.px, disparity);
            self.agreeing_in_a_row = if agrees { self.agreeing_in_a_row + 1 } else { 0 };
            if self.agreeing_in_a_row >= self.params.reanchor_after {
                let s0 = self.params.offset_prior_sd_m;
                self.offset_c = Vector3::zeros();
                self.cov = Matrix3::identity() * (s0 * s0);
                self.agreeing_in_a_row = 0;
                self.reanchors += 1;
                vision = self.correct(&kinematic_c, k.px, disparity);
            }
        }
        let used_vision = matches!(vision, VisionUse::Pixel | VisionUse::PixelAndDisparity);
        if used_vision {
            self.last_accepted_s = Some(stamp_s);
            self.rejected_in_a_row = 0;
            self.agreeing_in_a_row = 0;
        } else if let VisionUse::Rejected { .. } = vision {
            self.rejected_in_a_row += 1;
            if self.rejected_in_a_row >= self.params.reacquire_after {
                let s0 = self.params.initial_offset_sd_m;
                self.cov = Matrix3::identity() * (s0 * s0);
                self.rejected_in_a_row = 0;
            }
        }
        let offset_sd_m = self.cov.trace().max(0.0).sqrt();
        let tip_c = kinematic_c + self.offset_c;
        let ray = tip_c.try_normalize(1e-9).unwrap_or_else(Vector3::z);
        let across = Matrix3::identity() - ray * ray.transpose();
        let across_ray_sd_m = (across * self.cov * across).trace().max(0.0).sqrt();
        let freshness = self
            .last_accepted_s
            .map_or(0.0, |t| 0.5f64.powf((stamp_s - t) / self.params.confidence_half_life_s));
        let certainty = 1.0 / (1.0 + (across_ray_sd_m / self.params.confident_sd_m).powi(2));
        Ok(TipEstimate {
            tip_c,
            vision_c,
            kinematic_c,
            confidence: (freshness * certainty).clamp(0.0, 1.0),
            used_vision,
            vision,
            offset_sd_m,
            across_ray_sd_m,
        })
    }

    /// How many times the offset was re-anchored to the kinematics ([`TipParams::reanchor_after`]).
    pub fn reanchors(&self) -> usize {
        self.reanchors
    }

    /// Whether the keypoint (and its disparity, when there is one) passes the gates with the
    /// offset at zero and the registration's spread: the camera agrees with the arm.
    fn agrees_with_kinematics(&self, kinematic_c: &Vector3<f64>, px: [f64; 2], disparity: Option<f64>) -> bool {
        let s0 = self.params.offset_prior_sd_m;
        let anchored = Self {
            offset_c: Vector3::zeros(),
            cov: Matrix3::identity() * (s0 * s0),
            ..self.clone()
        };
        let gate = if disparity.is_some() {
            self.params.gate_chi2_pixel_disparity
        } else {
            self.params.gate_chi2_pixel
        };
        anchored
            .innovation(kinematic_c, px, disparity)
            .is_some_and(|i| i.nis.is_finite() && i.nis <= gate)
    }

    /// The measurement update: pixel and disparity if both pass the gate, else the pixel alone.
    fn correct(&mut self, kinematic_c: &Vector3<f64>, px: [f64; 2], disparity: Option<f64>) -> VisionUse {
        // The disparity alone first, on a tighter gate: the tissue behind the hook biases it
        // one way only (farther), and a wide joint gate would let the near misses through.
        let disparity = disparity.filter(|d| {
            let p = kinematic_c + self.offset_c;
            let fb = self.camera.fx_px * self.camera.baseline_m;
            let slope = fb / (p.z * p.z);
            let s = slope * slope * self.cov[(2, 2)] + self.params.disparity_sd_px.powi(2);
            (d - (fb / p.z - self.camera.doffs_px)).abs() <= self.params.disparity_gate_sigma * s.sqrt()
        });
        if let Some(d) = disparity {
            if self
                .try_correct(kinematic_c, px, Some(d), self.params.gate_chi2_pixel_disparity)
                .is_ok()
            {
                return VisionUse::PixelAndDisparity;
            }
        }
        match self.try_correct(kinematic_c, px, None, self.params.gate_chi2_pixel) {
            Ok(()) => VisionUse::Pixel,
            Err(nis) => VisionUse::Rejected { nis },
        }
    }

    /// A Kalman update with the keypoint's ray and, if given, the disparity; `Err(nis)` when
    /// the normalised innovation squared exceeds `gate` (state unchanged).
    ///
    /// The pixel is used as "the tip lies on the ray through it": the distance of
    /// `kinematic + offset` from the measured ray, along two directions across it, should be
    /// zero. That is linear in the offset, with the measured ray itself as the unobservable
    /// direction; linearising the projection at the predicted point instead would leave the
    /// predicted ray unobservable, and the small angle between the two rays turns pixel noise
    /// into depth creep (tens of times the noise).
    fn try_correct(
        &mut self,
        kinematic_c: &Vector3<f64>,
        px: [f64; 2],
        disparity: Option<f64>,
        gate: f64,
    ) -> Result<(), f64> {
        let cam = self.camera;
        let measured = self.innovation(kinematic_c, px, disparity).ok_or(f64::INFINITY)?;
        if !measured.nis.is_finite() || measured.nis > gate {
            return Err(measured.nis);
        }
        let Innovation {
            ray,
            e1,
            e2,
            innovation,
            r_pixel,
            r_disparity,
            ..
        } = measured;
        // Across the ray: a gain that moves the offset only across the measured ray. The
        // optimal gain would also move it along the ray where the covariance is long and
        // tilted from it, and rays that all pass through the camera centre would then
        // "triangulate" the tip toward the camera.
        let across = Matrix3::identity() - ray * ray.transpose();
        let h2 = nalgebra::Matrix2x3::from_rows(&[e1.transpose(), e2.transpose()]);
        let r2 = nalgebra::Matrix2::from_diagonal_element(r_pixel);
        let s2 = h2 * self.cov * h2.transpose() + r2;
        let s2_inv = s2.try_inverse().ok_or(f64::INFINITY)?;
        let gain = across * self.cov * across * h2.transpose() * s2_inv;
        self.offset_c += gain * nalgebra::Vector2::new(innovation[0], innovation[1]);
        self.joseph(&(gain * h2), &(gain * r2 * gain.transpose()));
        // Then the disparity, along the depth, at the corrected point.
        if let Some(d) = disparity {
            let p = kinematic_c + self.offset_c;
            let fb = cam.fx_px * cam.baseline_m;
            let hd = Vector3::new(0.0, 0.0, -fb / (p.z * p.z));
            let rd = r_disparity;
            let sd = (hd.transpose() * self.cov * hd)[(0, 0)] + rd;
            let gain = self.cov * hd / sd;
            self.offset_c += gain * (d - (fb / p.z - cam.doffs_px));
            self.joseph(&(gain * hd.transpose()), &(gain * gain.transpose() * rd));
        }
        Ok(())
    }
}

/// A measurement's innovation against the current offset: the measured ray's two directions
/// across it, the innovation (across the ray, then the disparity if any), the noise variances
/// and the normalised innovation squared.
struct Innovation {
    ray: Vector3<f64>,
    e1: Vector3<f64>,
    e2: Vector3<f64>,
    innovation: DVector<f64>,
    r_pixel: f64,
    r_disparity: f64,
    nis: f64,
}

impl TipLocaliser {
    /// The innovation of the keypoint `px` (and `disparity`) against `kinematic_c` plus the
    /// offset; `None` where the tip would be behind the camera or the covariance is singular.
    fn innovation(&self, kinematic_c: &Vector3<f64>, px: [f64; 2], disparity: Option<f64>) -> Option<Innovation> {
        let cam = self.camera;
        let p = kinematic_c + self.offset_c;
        if p.z <= 1e-6 {
            return None;
        }
        let ray = Vector3::from(cam.ray(px[0], px[1])).normalize();
        let (e1, e2) = geometry::tangent_basis(&ray);
        let range = p.dot(&ray).max(1e-6);
        let m = if disparity.is_some() { 3 } else { 2 };
        let mut h = DMatrix::<f64>::zeros(m, 3);
        let mut innovation = DVector::<f64>::zeros(m);
        let mut r = DMatrix::<f64>::zeros(m, m);
        let r_pixel = (self.params.pixel_sd_px * range / cam.fx_px.min(cam.fy_px)).powi(2);
        for (row, e) in [e1, e2].iter().enumerate() {
            for j in 0..3 {
                h[(row, j)] = e[j];
            }
            innovation[row] = -e.dot(&p);
            r[(row, row)] = r_pixel;
        }
        let r_disparity = self.params.disparity_sd_px.powi(2);
        if let Some(d) = disparity {
            let fb = cam.fx_px * cam.baseline_m;
            h[(2, 2)] = -fb / (p.z * p.z);
            innovation[2] = d - (fb / p.z - cam.doffs_px);
            r[(2, 2)] = r_disparity;
        }
        let cov = DMatrix::from_column_slice(3, 3, self.cov.as_slice());
        let s = &h * &cov * h.transpose() + &r;
        let s_inv = s.try_inverse()?;
        let nis = (innovation.transpose() * &s_inv * &innovation)[(0, 0)];
        Some(Innovation {
            ray,
            e1,
            e2,
            innovation,
            r_pixel,
            r_disparity,
            nis,
        })
    }

    /// `P = (I - KH) P (I - KH)^T + K R K^T` given `KH` and `K R K^T`: valid for any gain, and
    /// stays symmetric positive definite.
    fn joseph(&mut self, kh: &Matrix3<f64>, krk: &Matrix3<f64>) {
        let i_kh = Matrix3::identity() - kh;
        let cov = i_kh * self.cov * i_kh.transpose() + krk;
        self.cov = 0.5 * (cov + cov.transpose());
    }
}

/// Where to look for the tip's own disparity in a disparity map.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DisparityProbe {
    /// Half size of the square window around the tip pixel, pixels.
    pub radius_px: usize,
    /// Only disparities within this of the predicted one count (the tissue behind the hook is
    /// farther: a smaller disparity), pixels.
    pub gate_px: f64,
    /// At least this many consistent pixels, or no disparity.
    pub min_pixels: usize,
}

impl Default for DisparityProbe {
    fn default() -> Self {
        Self {
            radius_px: 2,
            gate_px: 1.5,
            min_pixels: 3,
        }
    }
}

/// The tip's own disparity from a disparity map: the median of the valid disparities within
/// `probe.radius_px` of the tip pixel that lie within `probe.gate_px` of the disparity the
/// current estimate predicts. `None` where the map has too few (a thin hook often has none:
/// its pixels are invalid or matched to the tissue behind).
pub fn tip_disparity(
    disparity: &Disparity,
    tip_px: [f64; 2],
    predicted_px: f64,
    probe: &DisparityProbe,
) -> Option<f64> {
    if !(tip_px.iter().all(|v| v.is_finite()) && predicted_px.is_finite()) {
        return None;
    }
    let (u, v) = (tip_px[0].round(), tip_px[1].round());
    let r = probe.radius_px as f64;
    let (w, h) = (disparity.width() as f64, disparity.height() as f64);
    if u + r < 0.0 || v + r < 0.0 || u - r >= w || v - r >= h {
        return None;
    }
    let (u0, u1) = ((u - r).max(0.0) as usize, (u + r).min(w - 1.0) as usize);
    let (v0, v1) = ((v - r).max(0.0) as usize, (v + r).min(h - 1.0) as usize);
    let mut near: Vec<f64> = (v0..=v1)
        .flat_map(|y| (u0..=u1).map(move |x| (x, y)))
        .filter_map(|(x, y)| disparity.get(x, y))
        .map(f64::from)
        .filter(|d| d.is_finite() && (d - predicted_px).abs() <= probe.gate_px)
        .collect();
    if near.len() < probe.min_pixels.max(1) {
        return None;
    }
    near.sort_by(f64::total_cmp);
    let n = near.len();
    Some(if n % 2 == 1 {
        near[n / 2]
    } else {
        0.5 * (near[n / 2 - 1] + near[n / 2])
    })
}

/// Median, 95th percentile and largest of a set of errors (metres), as the bench reports them.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct ErrorStats {
    pub n: usize,
    pub median_m: f64,
    pub p95_m: f64,
    pub max_m: f64,
    pub mean_m: f64,
}

impl ErrorStats {
    /// `None` for an empty set; non-finite errors are an error of the caller and count as
    /// infinite (they sort last).
    pub fn from_errors(errors: &[f64]) -> Option<ErrorStats> {
        if errors.is_empty() {
            return None;
        }
        let mut e: Vec<f64> = errors
            .iter()
            .map(|v| if v.is_nan() { f64::INFINITY } else { *v })
            .collect();
        e.sort_by(f64::total_cmp);
        // Nearest rank.
        let rank = |p: f64| e[((p * e.len() as f64).ceil() as usize).clamp(1, e.len()) - 1];
        Some(ErrorStats {
            n: e.len(),
            median_m: rank(0.5),
            p95_m: rank(0.95),
            max_m: e[e.len() - 1],
            mean_m: e.iter().sum::<f64>() / e.len() as f64,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use kinematics::{psm_nominal, PsmTool};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    const Q: [f64; 6] = [0.1, -0.1, 0.12, 0.2, 0.1, -0.1];

    fn camera() -> RectifiedStereo {
        RectifiedStereo {
            fx_px: 475.0,
            fy_px: 475.0,
            cx_px: 319.5,
            cy_px: 255.5,
            baseline_m: 0.0045,
            doffs_px: 0.0,
        }
    }

    /// A localiser whose camera sits 80 mm above the model's tip, looking at it, and the true
    /// tip `offset` away from the kinematic one.
    fn setup() -> (TipLocaliser, Vector3<f64>) {
        let model = psm_nominal(PsmTool::Hook)
            .to_poe()
            .with_tip_offset(Pose::from_translation(Vector3::from(kinematics::HOOK_WORKING_POINT_M)));
        let tip_r = model.fk(&Q).translation;
        let g_rc = Pose::new(
            Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0),
            tip_r + Vector3::new(-0.01, 0.005, 0.08),
        );
        let localiser = TipLocaliser::new(camera(), model, g_rc, TipParams::default()).unwrap();
        let true_tip_c = localiser.kinematic_tip_c(&Q).unwrap() + Vector3::new(0.002, -0.001, 0.003);
        (localiser, true_tip_c)
    }

    fn observe(p: &Vector3<f64>, rng: &mut ChaCha8Rng, with_disparity: bool) -> TipObservation {
        let c = camera();
        let n = Normal::new(0.0, 1.0).unwrap();
        let [u, v] = c.pixel((*p).into());
        let px = [u + n.sample(rng), v + n.sample(rng)];
        TipObservation {
            keypoints: HookKeypoints {
                tip_left: Some(Keypoint { px, confidence: 0.9 }),
                ..HookKeypoints::default()
            },
            tip_disparity_px: with_disparity.then(|| c.fx_px * c.baseline_m / p.z + 0.5 * n.sample(rng)),
        }
    }

    #[test]
    fn converges_to_the_true_tip_and_rejects_a_single_gross_outlier() {
        let (mut loc, truth) = setup();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let kin_error = (loc.kinematic_tip_c(&Q).unwrap() - truth).norm();
        let mut t = 0.0;
        let mut last = None;
        for _ in 0..300 {
            t += 0.05;
            last = Some(loc.update(t, &Q, &observe(&truth, &mut rng, true)).unwrap());
        }
        let last = last.unwrap();
        let error = (last.tip_c - truth).norm();
        assert!(error < 0.3e-3, "fused error {error} m (kinematics {kin_error} m)");
        assert!(last.confidence > 0.5, "{}", last.confidence);
        // A keypoint 40 px off: rejected, the estimate does not move.
        let mut bad = observe(&truth, &mut rng, true);
        bad.keypoints.tip_left.as_mut().unwrap().px[0] += 40.0;
        t += 0.05;
        let after = loc.update(t, &Q, &bad).unwrap();
        assert!(
            matches!(after.vision, VisionUse::Rejected { nis } if nis > 100.0),
            "{:?}",
            after.vision
        );
        assert!(!after.used_vision);
        assert!((after.tip_c - last.tip_c).norm() < 1e-6);
        // And the next good one is used again.
        t += 0.05;
        let next = loc.update(t, &Q, &observe(&truth, &mut rng, true)).unwrap();
        assert!(next.used_vision);
        assert!((next.tip_c - truth).norm() < 0.3e-3);
    }

    #[test]
    fn a_disparity_from_the_tissue_behind_is_dropped_and_the_pixel_kept() {
        let (mut loc, truth) = setup();
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let mut t = 0.0;
        for _ in 0..200 {
            t += 0.05;
            loc.update(t, &Q, &observe(&truth, &mut rng, true)).unwrap();
        }
        let before = loc.predict(&Q).unwrap();
        // The tissue 30 mm behind the tip (8 px less disparity): dropped, the pixel kept.
        let mut obs = observe(&truth, &mut rng, true);
        obs.tip_disparity_px = Some(camera().disparity_px(truth.z + 0.03));
        t += 0.05;
        let estimate = loc.update(t, &Q, &obs).unwrap();
        assert_eq!(estimate.vision, VisionUse::Pixel);
        assert!(
            (estimate.tip_c - truth).norm() < 0.5e-3,
            "{}",
            (estimate.tip_c - truth).norm()
        );
        // 8 mm behind (2.4 px) passes the gate, but one such frame moves the depth little.
        let mut obs = observe(&truth, &mut rng, true);
        obs.tip_disparity_px = Some(camera().disparity_px(truth.z + 0.008));
        t += 0.05;
        let estimate = loc.update(t, &Q, &obs).unwrap();
        assert!(
            (estimate.tip_c.z - before.z).abs() < 0.3e-3,
            "{} vs {}",
            estimate.tip_c.z,
            before.z
        );
    }

    #[test]
    fn without_disparity_the_tip_lies_on_the_keypoint_ray_at_the_kinematic_depth() {
        let (mut loc, truth) = setup();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut t = 0.0;
        let mut e = None;
        for _ in 0..100 {
            t += 0.05;
            e = Some(loc.update(t, &Q, &observe(&truth, &mut rng, false)).unwrap());
        }
        let e = e.unwrap();
        assert!(e.vision_c.is_none());
        let ray = truth.normalize();
        let across = (e.tip_c - ray * e.tip_c.dot(&ray)).norm();
        assert!(across < 0.1e-3, "{across} m off the ray");
        // Along the ray the kinematics decide: the estimate is the point of the ray nearest to
        // the kinematic tip, and the true tip's depth error along the ray stays.
        let nearest = ray * e.kinematic_c.dot(&ray);
        assert!(
            (e.tip_c - nearest).norm() < 0.1e-3,
            "{} {e:?} {nearest} {truth}",
            (e.tip_c - nearest).norm()
        );
        assert!((e.tip_c - truth).norm() > 2e-3);
    }

    #[test]
    fn confidence_decays_with_dropouts_and_returns_with_vision() {
        let (mut loc, truth) = setup();
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        let mut t = 0.0;
        assert_eq!(loc.update(t, &Q, &TipObservation::default()).unwrap().confidence, 0.0);
        for _ in 0..200 {
            t += 0.05;
            loc.update(t, &Q, &observe(&truth, &mut rng, true)).unwrap();
        }
        let mut previous = loc.update(t, &Q, &observe(&truth, &mut rng, true)).unwrap().confidence;
        assert!(previous > 0.5, "{previous}");
        let low = TipObservation {
            keypoints: HookKeypoints {
                tip_left: Some(Keypoint {
                    px: [300.0, 200.0],
                    confidence: 0.1,
                }),
                ..HookKeypoints::default()
            },
            tip_disparity_px: None,
        };
        for i in 0..20 {
            t += 0.05;
            let obs = if i % 2 == 0 { TipObservation::default() } else { low };
            let e = loc.update(t, &Q, &obs).unwrap();
            assert_eq!(e.vision, VisionUse::Missing);
            assert!(e.confidence < previous, "{} !< {previous}", e.confidence);
            previous = e.confidence;
        }
        assert!(previous < 0.1, "after 1 s without vision: {previous}");
        t += 0.05;
        let back = loc.update(t, &Q, &observe(&truth, &mut rng, true)).unwrap();
        assert!(back.used_vision && back.confidence > 0.5, "{}", back.confidence);
    }

    #[test]
    fn reacquires_after_the_offset_jumps() {
        let (mut loc, truth) = setup();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut t = 0.0;
        for _ in 0..100 {
            t += 0.05;
            loc.update(t, &Q, &observe(&truth, &mut rng, true)).unwrap();
        }
        // The instrument was re-seated: 6 mm sideways, every frame.
        let moved = truth + Vector3::new(0.006, 0.0, 0.0);
        let mut e = None;
        for _ in 0..60 {
            t += 0.05;
            e = Some(loc.update(t, &Q, &observe(&moved, &mut rng, true)).unwrap());
        }
        let e = e.unwrap();
        assert!((e.tip_c - moved).norm() < 0.5e-3, "{}", (e.tip_c - moved).norm());
    }

    #[test]
    fn re_anchors_to_the_kinematics_when_camera_and_arm_agree_and_the_filter_does_not() {
        // As the loop runs it: the registration leaves the kinematics 0.2 mm off.
        let params = TipParams {
            initial_offset_sd_m: 0.001,
            offset_prior_sd_m: 0.0005,
            reacquire_after: 1000,
            ..TipParams::default()
        };
        let (loc, _) = setup();
        let reanchor_after = params.reanchor_after;
        let mut loc = TipLocaliser::new(loc.camera, loc.model.clone(), loc.g_cr.inverse(), params).unwrap();
        let kinematic = loc.kinematic_tip_c(&Q).unwrap();
        let truth = kinematic + Vector3::new(0.0002, 0.0, 0.0001);
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let mut t = 0.0;
        let mut run = |loc: &mut TipLocaliser, p: &Vector3<f64>, frames: usize| {
            let mut e = None;
            for _ in 0..frames {
                t += 0.05;
                e = Some(loc.update(t, &Q, &observe(p, &mut rng, true)).unwrap());
            }
            e.unwrap()
        };
        // The keypoint on the wrong spot, 2.4 mm across, for a second: the filter follows it.
        let wrong = truth + Vector3::new(0.0017, 0.0017, 0.0);
        let pulled = run(&mut loc, &wrong, 20);
        assert!(
            (pulled.tip_c - truth).norm() > 1.5e-3,
            "{}",
            (pulled.tip_c - truth).norm()
        );
        // Then right again: rejected against the filter, agreeing with the arm.
        let back = run(&mut loc, &truth, reanchor_after + 3);
        assert_eq!(loc.reanchors(), 1);
        assert!(back.used_vision);
        assert!((back.tip_c - truth).norm() < 0.3e-3, "{}", (back.tip_c - truth).norm());
        // A keypoint 6 mm off agrees with neither: never re-anchored.
        let far = truth + Vector3::new(0.006, 0.0, 0.0);
        let after = run(&mut loc, &far, 40);
        assert_eq!(loc.reanchors(), 1);
        assert!(!after.used_vision);
        assert!((after.tip_c - truth).norm() < 0.3e-3);
    }

    #[test]
    fn bad_input_names_the_field() {
        let (mut loc, _) = setup();
        let err = loc.update(0.0, &Q[..5], &TipObservation::default()).unwrap_err();
        assert!(err.to_string().contains("expected 6"), "{err}");
        loc.update(1.0, &Q, &TipObservation::default()).unwrap();
        let err = loc.update(0.5, &Q, &TipObservation::default()).unwrap_err();
        assert!(err.to_string().contains("stamp_s"), "{err}");
        let params = TipParams {
            pixel_sd_px: -1.0,
            ..TipParams::default()
        };
        let model = psm_nominal(PsmTool::Hook).to_poe();
        let err = TipLocaliser::new(camera(), model.clone(), Pose::identity(), params).unwrap_err();
        assert!(err.to_string().contains("tip.pixel_sd_px"), "{err}");
        let cam = RectifiedStereo { fx_px: 0.0, ..camera() };
        let err = TipLocaliser::new(cam, model, Pose::identity(), TipParams::default()).unwrap_err();
        assert!(err.to_string().contains("camera.fx_px"), "{err}");
    }

    #[test]
    fn tip_disparity_takes_the_hook_not_the_tissue_behind() {
        // Tissue at 8 px everywhere, the hook (10 px) on a 2-pixel-wide line through the tip.
        let (w, h) = (40, 30);
        let mut data = vec![8.0f32; w * h];
        for y in 0..h {
            for x in 19..21 {
                data[y * w + x] = 10.0 + 0.05 * (y as f32 - 15.0);
            }
        }
        let map = Disparity::new(w, h, data).unwrap();
        let probe = DisparityProbe::default();
        let d = tip_disparity(&map, [19.6, 15.2], 10.4, &probe).unwrap();
        assert!((d - 10.0).abs() < 0.11, "{d}");
        // Predicted far from both: nothing.
        assert_eq!(tip_disparity(&map, [19.6, 15.2], 14.0, &probe), None);
        // Only tissue around: nothing near the prediction.
        assert_eq!(tip_disparity(&map, [5.0, 5.0], 10.4, &probe), None);
        assert_eq!(tip_disparity(&map, [-50.0, 5.0], 10.4, &probe), None);
        assert_eq!(tip_disparity(&map, [f64::NAN, 5.0], 10.4, &probe), None);
    }

    #[test]
    fn error_stats_use_nearest_rank() {
        let e: Vec<f64> = (1..=100).map(|i| i as f64).collect();
        let s = ErrorStats::from_errors(&e).unwrap();
        assert_eq!((s.n, s.median_m, s.p95_m, s.max_m), (100, 50.0, 95.0, 100.0));
        assert!(ErrorStats::from_errors(&[]).is_none());
    }
}
