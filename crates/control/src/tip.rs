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
//!   predicted tip depth, and the filter's gate catches what still gets through.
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
    /// Noise of the tip disparity, pixels.
    pub disparity_sd_px: f64,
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
    /// Confidence halves for every this many seconds without accepted vision.
    pub confidence_half_life_s: f64,
    /// Offset uncertainty (root of the covariance trace) at which the confidence is halved.
    pub confident_sd_m: f64,
}

impl Default for TipParams {
    fn default() -> Self {
        Self {
            pixel_sd_px: 1.0,
            disparity_sd_px: 0.5,
            min_keypoint_confidence: 0.3,
            gate_chi2_pixel: 13.82,
            gate_chi2_pixel_disparity: 16.27,
            initial_offset_sd_m: 0.005,
            offset_prior_sd_m: 0.003,
            offset_correlation_m: 0.2,
            offset_drift_sd_m_per_sqrt_s: 0.0001,
            offset_drift_per_m: 0.15,
            reacquire_after: 8,
            confidence_half_life_s: 0.25,
            confident_sd_m: 0.001,
        }
    }
}

impl TipParams {
    pub fn validate(&self) -> Result<(), ControlError> {
        check_positive("tip.pixel_sd_px", self.pixel_sd_px)?;
        check_positive("tip.disparity_sd_px", self.disparity_sd_px)?;
        check_positive("tip.gate_chi2_pixel", self.gate_chi2_pixel)?;
        check_positive("tip.gate_chi2_pixel_disparity", self.gate_chi2_pixel_disparity)?;
        check_positive("tip.initial_offset_sd_m", self.initial_offset_sd_m)?;
        check_positive("tip.offset_prior_sd_m", self.offset_prior_sd_m)?;
        check_positive("tip.offset_correlation_m", self.offset_correlation_m)?;
        check_positive("tip.confidence_half_life_s", self.confidence_half_life_s)?;
        check_positive("tip.confident_sd_m", self.confident_sd_m)?;
        for (field, v) in [
            ("tip.min_keypoint_confidence", self.min_keypoint_confidence),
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
        if self.reacquire_after == 0 {
            return Err(ControlError::BadParam {
                field: "tip.reacquire_after".into(),
                value: "0".into(),
                reason: "must be at least 1".into(),
            });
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
    /// In [0, 1]: falls while vision is missing or rejected and while the offset is uncertain.
    pub confidence: f64,
    /// This cycle's vision corrected the estimate.
    pub used_vision: bool,
    pub vision: VisionUse,
    /// Root of the offset covariance's trace, metres.
    pub offset_sd_m: f64,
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

    /// The disparity the current estimate predicts at `tip_c` (for [`tip_disparity`]).
    pub fn predicted_disparity_px(&self, tip_c: &Vector3<f64>) -> f64 {
        self.camera.fx_px * self.camera.baseline_m / tip_c.z - self.camera.doffs_px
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
        let disparity = observation.tip_disparity_px.filter(|d| d.is_finite());
        let vision_c = tip.and_then(|k| {
            disparity
                .and_then(|d| self.camera.point(k.px[0], k.px[1], d))
                .map(Vector3::from)
        });
        let vision = match tip {
            None => VisionUse::Missing,
            Some(k) => self.correct(&kinematic_c, k.px, disparity),
        };
        let used_vision = matches!(vision, VisionUse::Pixel | VisionUse::PixelAndDisparity);
        if used_vision {
            self.last_accepted_s = Some(stamp_s);
            self.rejected_in_a_row = 0;
        } else if let VisionUse::Rejected { .. } = vision {
            self.rejected_in_a_row += 1;
            if self.rejected_in_a_row >= self.params.reacquire_after {
                let s0 = self.params.initial_offset_sd_m;
                self.cov = Matrix3::identity() * (s0 * s0);
                self.rejected_in_a_row = 0;
            }
        }
        let offset_sd_m = self.cov.trace().max(0.0).sqrt();
        let freshness = self
            .last_accepted_s
            .map_or(0.0, |t| 0.5f64.powf((stamp_s - t) / self.params.confidence_half_life_s));
        let certainty = 1.0 / (1.0 + (offset_sd_m / self.params.confident_sd_m).powi(2));
        Ok(TipEstimate {
            tip_c: kinematic_c + self.offset_c,
            vision_c,
            kinematic_c,
            confidence: (freshness * certainty).clamp(0.0, 1.0),
            used_vision,
            vision,
            offset_sd_m,
        })
    }

    /// The measurement update: pixel and disparity if both pass the gate, else the pixel alone.
    fn correct(&mut self, kinematic_c: &Vector3<f64>, px: [f64; 2], disparity: Option<f64>) -> VisionUse {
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

    /// An extended Kalman update with the projection `(u, v[, d])` of `kinematic + offset`;
    /// `Err(nis)` when the normalised innovation squared exceeds `gate` (state unchanged).
    fn try_correct(
        &mut self,
        kinematic_c: &Vector3<f64>,
        px: [f64; 2],
        disparity: Option<f64>,
        gate: f64,
    ) -> Result<(), f64> {
        let cam = &self.camera;
        let p = kinematic_c + self.offset_c;
        if p.z <= 1e-6 {
            return Err(f64::INFINITY);
        }
        let (x, y, z) = (p.x, p.y, p.z);
        let m = if disparity.is_some() { 3 } else { 2 };
        let mut h = DMatrix::<f64>::zeros(m, 3);
        let mut innovation = DVector::<f64>::zeros(m);
        let mut r = DMatrix::<f64>::zeros(m, m);
        h[(0, 0)] = cam.fx_px / z;
        h[(0, 2)] = -cam.fx_px * x / (z * z);
        h[(1, 1)] = cam.fy_px / z;
        h[(1, 2)] = -cam.fy_px * y / (z * z);
        innovation[0] = px[0] - (cam.fx_px * x / z + cam.cx_px);
        innovation[1] = px[1] - (cam.fy_px * y / z + cam.cy_px);
        let sp = self.params.pixel_sd_px.powi(2);
        r[(0, 0)] = sp;
        r[(1, 1)] = sp;
        if let Some(d) = disparity {
            let fb = cam.fx_px * cam.baseline_m;
            h[(2, 2)] = -fb / (z * z);
            innovation[2] = d - (fb / z - cam.doffs_px);
            r[(2, 2)] = self.params.disparity_sd_px.powi(2);
        }
        let cov = DMatrix::from_column_slice(3, 3, self.cov.as_slice());
        let s = &h * &cov * h.transpose() + &r;
        let s_inv = s.try_inverse().ok_or(f64::INFINITY)?;
        let nis = (innovation.transpose() * &s_inv * &innovation)[(0, 0)];
        if !nis.is_finite() || nis > gate {
            return Err(nis);
        }
        let gain = &cov * h.transpose() * &s_inv;
        let delta = &gain * &innovation;
        let i_kh = DMatrix::<f64>::identity(3, 3) - &gain * &h;
        // Joseph form: stays symmetric and positive definite.
        let new_cov = &i_kh * &cov * i_kh.transpose() + &gain * &r * gain.transpose();
        self.offset_c += Vector3::new(delta[0], delta[1], delta[2]);
        let new_cov = Matrix3::from_column_slice(new_cov.as_slice());
        self.cov = 0.5 * (new_cov + new_cov.transpose());
        Ok(())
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
