//! The PSM calibrated as the seed paper calibrates it: each joint swept from its minimum to its
//! maximum of the paper's ranges with the others at zero, stopping at each sample and averaging
//! several marker-pose observations; then the Product-of-Exponentials fit
//! ([`calibration::arm::fit_arm`]). Recording goes through the devices traits ([`Arm`],
//! [`MarkerTracker`], [`Clock`]), so the same code records on a real arm.
//!
//! The fitted model maps joint readings to the tip marker in the base marker's frame. The
//! loop needs the hook's working point: the clip's drawing gives the marker's pose on the
//! instrument (`g_dt`), and the model's tip becomes the working point through it. The
//! camera-to-arm registration absorbs the base marker's frame.
//!
//! The fit is cached in the output folder like the endoscope's ([`crate::cache`]).

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{bail, Context, Result};
use calibration::arm::dataset::{Dataset, Sample};
use calibration::arm::fit::{fit_arm, FitOptions};
use devices::{wait_while_busy, Arm, Clock, CrtkState, MarkerTracker};
use geometry::{mean_pose, Pose};
use kinematics::{calibration_sweep_ranges, ArmKind, ModelFile, PoeModel, PsmTool};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::cache::{CacheSource, KeyedCache};

/// Calibration file name in an output folder.
pub const CALIBRATION_FILE: &str = "psm_calibration.json";
pub const KEY_FILE: &str = "psm_calibration.key.json";
const KEY_FORMAT: &str = "dissect-psm-calibration-key";
const KEY_VERSION: u32 = 1;

/// How the sweeps are recorded.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RecordSettings {
    /// Sweep stops in all, shared among the joints (the paper: 1950 for a PSM).
    pub samples: usize,
    /// Marker observations averaged at each stop (the paper: 10).
    pub frames_averaged: usize,
    /// Random motions (all joints at once, within the sweep ranges) kept for evaluation.
    pub heldout: usize,
    /// Longest wait for one move to finish, seconds; longer is a fault.
    pub move_timeout_s: f64,
}

impl Default for RecordSettings {
    fn default() -> Self {
        RecordSettings {
            samples: 1950,
            frames_averaged: 10,
            heldout: 100,
            move_timeout_s: 10.0,
        }
    }
}

impl RecordSettings {
    pub fn validate(&self, section: &str) -> Result<()> {
        if self.samples < 4 * 6 {
            bail!("{section}.samples = {}: at least 24 (4 per joint)", self.samples);
        }
        if self.frames_averaged == 0 {
            bail!("{section}.frames_averaged = 0: at least 1");
        }
        if !(self.move_timeout_s.is_finite() && self.move_timeout_s > 0.0) {
            bail!("{section}.move_timeout_s = {}: must be positive", self.move_timeout_s);
        }
        Ok(())
    }
}

/// Moves to `q` (a velocity-limited trajectory), waits until it is done and returns the
/// readings there with the average of `frames` marker observations.
fn stop_and_observe<A: Arm + ?Sized, M: MarkerTracker + ?Sized, C: Clock + ?Sized>(
    arm: &mut A,
    tracker: &mut M,
    clock: &C,
    q: &[f64],
    settings: &RecordSettings,
) -> Result<Sample> {
    let state = arm.operating_state()?;
    if state.state != CrtkState::Enabled || !state.is_homed {
        bail!(
            "{}: {:?} (homed: {}); calibration needs an enabled, homed arm",
            arm.name(),
            state.state,
            state.is_homed
        );
    }
    arm.move_jp(q)?;
    wait_while_busy(arm, clock, 0.005, settings.move_timeout_s)?;
    let readings = arm.measured_js()?.position;
    let poses = (0..settings.frames_averaged)
        .map(|_| tracker.g_rt())
        .collect::<Result<Vec<Pose>, _>>()
        .with_context(|| format!("observing the markers at {readings:?}"))?;
    Ok(Sample {
        q: readings,
        g_rt: mean_pose(poses),
    })
}

/// The arm and the tracker a recording uses.
pub struct Rig<'a, A: ?Sized, M: ?Sized, C: ?Sized> {
    pub arm: &'a mut A,
    pub tracker: &'a mut M,
    pub clock: &'a C,
    /// Polled at every stop (Ctrl-C): when raised the recording ends with an error.
    pub stop: &'a AtomicBool,
}

/// Records the paper's calibration sweeps and `settings.heldout` random motions (drawn from
/// `seed`) through the devices traits. Stops at the first fault, timeout or unseen marker.
pub fn record_sweeps<A: Arm + ?Sized, M: MarkerTracker + ?Sized, C: Clock + ?Sized>(
    rig: Rig<'_, A, M, C>,
    kind: ArmKind,
    tool: Option<PsmTool>,
    settings: &RecordSettings,
    seed: u64,
) -> Result<Dataset> {
    let Rig {
        arm,
        tracker,
        clock,
        stop,
    } = rig;
    settings.validate("arm_calibration")?;
    let ranges = calibration_sweep_ranges(kind);
    if arm.dof() != ranges.len() {
        bail!(
            "{} has {} joints; a {kind:?} sweep needs {}",
            arm.name(),
            arm.dof(),
            ranges.len()
        );
    }
    let stops = calibration::arm::simulate::sweep_readings(kind, settings.samples);
    let mut samples = Vec::with_capacity(stops.len());
    let interrupted = || stop.load(Ordering::SeqCst);
    for q in &stops {
        if interrupted() {
            bail!(
                "interrupted (Ctrl-C) after {} of {} sweep stops",
                samples.len(),
                stops.len()
            );
        }
        samples.push(stop_and_observe(arm, tracker, clock, q, settings)?);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut heldout = Vec::with_capacity(settings.heldout);
    for _ in 0..settings.heldout {
        if interrupted() {
            bail!("interrupted (Ctrl-C) during the held-out motions");
        }
        let q: Vec<f64> = ranges.iter().map(|(lo, hi)| rng.random_range(*lo..=*hi)).collect();
        heldout.push(stop_and_observe(arm, tracker, clock, &q, settings)?);
    }
    Ok(Dataset {
        arm: kind,
        tool,
        samples,
        heldout,
        // The tracker's noise is what the fit measures, not a setting.
        noise: None,
        seed: Some(seed),
        truth: None,
    })
}

/// Headline figures of an arm calibration.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ArmCalibrationSummary {
    /// `fitted`, `cached` or `refitted (why)`.
    #[serde(default)]
    pub source: String,
    pub samples: usize,
    pub heldout: usize,
    /// Mean absolute error per axis of the calibrated model against the markers on the
    /// held-out motions, mm.
    pub heldout_mean_mm: [f64; 3],
    /// The same for the nominal dVRK model (registered to the markers), mm.
    pub nominal_heldout_mean_mm: [f64; 3],
    pub fit_s: f64,
    /// Simulated (or robot) time the recording took, s.
    pub record_s: f64,
}

/// The fitted PSM: its model to the hook's working point, and the figures of the fit.
#[derive(Clone, Debug)]
pub struct ArmCalibration {
    pub model: PoeModel,
    pub summary: ArmCalibrationSummary,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct CalibrationFile {
    /// The fitted model, its tip at the hook's working point.
    model: ModelFile,
    summary: ArmCalibrationSummary,
}

/// Fits a recorded dataset; the model's tip is moved from the tip marker to the working point
/// through the marker's pose on the instrument, `g_dt` (the working point's frame `D`).
pub fn fit_working_point(data: &Dataset, g_dt: &Pose, record_s: f64) -> Result<ArmCalibration> {
    let report = fit_arm(data, &FitOptions::default()).context("fitting the PSM's calibration")?;
    let evaluation = calibration::arm::evaluate::evaluate(data, &report).context("evaluating the PSM's calibration")?;
    let tip_offset = report.model.tip_offset * g_dt.inverse();
    Ok(ArmCalibration {
        model: report.model.clone().with_tip_offset(tip_offset),
        summary: ArmCalibrationSummary {
            source: "fitted".into(),
            samples: data.samples.len(),
            heldout: data.heldout.len(),
            heldout_mean_mm: evaluation.calibrated.mean_mm,
            nominal_heldout_mean_mm: evaluation.nominal.mean_mm,
            fit_s: report.fit_seconds,
            record_s,
        },
    })
}

/// What a cached calibration must have been fitted from to be reused.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct CalibrationKey {
    /// What identifies the arm (for the simulator: scene and seed).
    arm: String,
    settings: RecordSettings,
    seed: u64,
}

fn cache(dir: &Path) -> KeyedCache {
    KeyedCache::new(dir, CALIBRATION_FILE, KEY_FILE, KEY_FORMAT, KEY_VERSION)
}

fn read_cache(dir: &Path, key: &CalibrationKey) -> Result<ArmCalibration, String> {
    let cache = cache(dir);
    let path = cache.check(key)?;
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let file: CalibrationFile = serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
    let (_, _, model) = file.model.to_model().map_err(|e| format!("{}: {e}", path.display()))?;
    Ok(ArmCalibration {
        model,
        summary: ArmCalibrationSummary {
            source: "cached".into(),
            ..file.summary
        },
    })
}

/// The PSM's calibration for output folder `dir`: the cached one when it was recorded from
/// this arm (`arm_id`), settings and seed, else `record` runs (it records and fits) and the
/// result is saved.
pub fn load_or_calibrate(
    dir: &Path,
    arm_id: &str,
    settings: &RecordSettings,
    seed: u64,
    record: impl FnOnce() -> Result<ArmCalibration>,
) -> Result<ArmCalibration> {
    let key = CalibrationKey {
        arm: arm_id.to_string(),
        settings: settings.clone(),
        seed,
    };
    let existed = cache(dir).exists();
    let warning = match read_cache(dir, &key) {
        Ok(cal) => return Ok(cal),
        Err(why) => why,
    };
    let mut fitted = record()?;
    let file = CalibrationFile {
        model: ModelFile::from_model(ArmKind::Psm, Some(PsmTool::Hook), &fitted.model),
        summary: fitted.summary.clone(),
    };
    let text = serde_json::to_string_pretty(&file)?;
    cache(dir).store(&key, |path| {
        imaging::write_atomic(path, text.as_bytes()).with_context(|| format!("writing {}", path.display()))
    })?;
    let source = if existed {
        CacheSource::Refitted {
            warning: format!("PSM calibration refitted: {warning}"),
        }
    } else {
        CacheSource::Fitted
    };
    fitted.summary.source = source.describe();
    Ok(fitted)
}
