//! The arm-calibration demo: simulate the paper's sweeps for a PSM and an ECM, fit both
//! calibrated models, evaluate them against the nominal dVRK models on held-out motions, and
//! express the PSM tip in the camera frame through the helper-frame chain.

use std::path::{Path, PathBuf};

use anyhow::Result;
use calibration::arm::chain::CameraChain;
use calibration::arm::evaluate::{evaluate, AxisErrors, Evaluation};
use calibration::arm::fit::{fit_arm, FitOptions};
use calibration::arm::simulate::{simulate_sweeps, SweepSettings};
use geometry::{Pose, Vector3};
use kinematics::{ArmKind, ModelFile};
use serde::Serialize;

/// What the demo does.
#[derive(Clone, Debug)]
pub struct DemoSettings {
    pub seed: u64,
    pub noise_mm: f64,
    pub noise_deg: f64,
    /// Folder for the report and the fitted models.
    pub out: PathBuf,
}

impl Default for DemoSettings {
    fn default() -> Self {
        Self {
            seed: 1,
            noise_mm: 0.5,
            noise_deg: 0.3,
            out: PathBuf::from("dissect-report"),
        }
    }
}

/// One arm's part of the report.
#[derive(Clone, Debug, Serialize)]
pub struct ArmReport {
    pub arm: String,
    pub samples: usize,
    pub fit_seconds: f64,
    pub objective_msd: f64,
    pub evaluation: Evaluation,
}

/// The whole report (`report.json`).
#[derive(Clone, Debug, Serialize)]
pub struct DemoReport {
    pub seed: u64,
    pub noise_mm: f64,
    pub noise_deg: f64,
    pub arms: Vec<ArmReport>,
    /// PSM tip in the camera frame from the calibrated chain vs the truth, over held-out
    /// motions of both arms.
    pub camera_frame_tip: AxisErrors,
    /// Stereo reconstruction on simulated frames of both scenes.
    pub stereo: Vec<crate::stereo_demo::StereoReport>,
}

fn row(name: &str, e: &AxisErrors) -> String {
    format!(
        "| {name} | {:.3} / {:.3} / {:.3} | {:.3} / {:.3} / {:.3} | {:.3} |\n",
        e.mean_mm[0], e.mean_mm[1], e.mean_mm[2], e.std_mm[0], e.std_mm[1], e.std_mm[2], e.max_mm
    )
}

impl DemoReport {
    /// The report as Markdown, laid out like the seed paper's calibration table.
    pub fn markdown(&self) -> String {
        let mut s = format!(
            "# dissect run: calibration, reconstruction and perception on the simulator\n\nSeed {}, marker noise {} mm / {} deg per frame, 10 frames averaged.\n\n",
            self.seed, self.noise_mm, self.noise_deg
        );
        for arm in &self.arms {
            s += &format!(
                "## {}\n\n{} sweep samples, fit in {:.2} s, mean squared pose distance {:.3e}; {} held-out motions.\n\n",
                arm.arm.to_uppercase(),
                arm.samples,
                arm.fit_seconds,
                arm.objective_msd,
                arm.evaluation.motions
            );
            s += "| position error | mean X / Y / Z (mm) | std X / Y / Z (mm) | max (mm) |\n|---|---|---|---|\n";
            s += &row("dVRK (registered) vs markers", &arm.evaluation.nominal);
            s += &row("calibrated vs markers", &arm.evaluation.calibrated);
            if let Some(t) = &arm.evaluation.calibrated_vs_truth {
                s += &row("calibrated vs truth", t);
            }
            let p = arm.evaluation.predicted_tip_std_mm;
            s += &format!(
                "\nPredicted tip-position standard deviation: {:.3} / {:.3} / {:.3} mm.\n\n",
                p[0], p[1], p[2]
            );
        }
        s += "## PSM tip in the camera frame (g_et = g_es g_sh g_hr g_rt)\n\n";
        s += "| position error | mean X / Y / Z (mm) | std X / Y / Z (mm) | max (mm) |\n|---|---|---|---|\n";
        s += &row("calibrated chain vs truth", &self.camera_frame_tip);
        s += "\n## Stereo reconstruction on the simulated endoscope (SGM, 8 paths)\n\n";
        s += "| scene | render (ms) | SGM (ms) | matched | missing or > 2 px off | bad among matched | boundary points | 3D error at boundary mean / max (mm) |\n|---|---|---|---|---|---|---|---|\n";
        for r in &self.stereo {
            s += &format!(
                "| {} {}x{} | {:.1} | {:.1} | {:.1}% | {:.1}% | {:.1}% | {} | {:.2} / {:.2} |\n",
                r.scene,
                r.width,
                r.height,
                r.render_ms,
                r.sgm_ms,
                100.0 * r.density,
                100.0 * r.bad_or_missing,
                100.0 * r.bad_among_matched,
                r.boundary_points,
                r.boundary_error_mean_mm,
                r.boundary_error_max_mm
            );
        }
        s += "\n## Tissues and instrument keypoints (shipped model, rectified left view)\n\n";
        s += "| scene | predict (ms) | tissue IoU | instrument (true / found) | keypoint errors TipLeft, TipRight, TipCenter, Edge, Head (px) |\n|---|---|---|---|---|\n";
        for r in &self.stereo {
            let p = &r.perception;
            let iou: Vec<String> = p.tissue_iou.iter().map(|(n, v)| format!("{n} {v:.3}")).collect();
            let kps: Vec<String> = p
                .keypoint_error_px
                .iter()
                .map(|e| e.map_or("hidden".to_string(), |e| format!("{e:.1}")))
                .collect();
            s += &format!(
                "| {} | {:.1} | {} | {} / {} | {} |\n",
                r.scene,
                p.predict_ms,
                iou.join(", "),
                p.instrument.as_deref().unwrap_or("none"),
                p.predicted_instrument.as_deref().unwrap_or("none"),
                if kps.is_empty() {
                    "-".to_string()
                } else {
                    kps.join(", ")
                }
            );
        }
        s
    }
}

/// Runs the demo and writes `report.json`, `report.md`, `psm_model.json`, `ecm_model.json`
/// and the stereo stage's images (`liver_left.png`, `*_disparity_sgm.pfm`,
/// `*_disparity_true.pfm`) into `settings.out`.
pub fn run_arm_demo(settings: &DemoSettings) -> Result<DemoReport> {
    let mut arms = Vec::new();
    let mut fitted = Vec::new();
    for (k, arm) in [ArmKind::Psm, ArmKind::Ecm].into_iter().enumerate() {
        let mut sweep = SweepSettings::new(arm, settings.seed.wrapping_mul(2).wrapping_add(k as u64));
        sweep.noise_mm = settings.noise_mm;
        sweep.noise_deg = settings.noise_deg;
        let data = simulate_sweeps(&sweep);
        let report = fit_arm(&data, &FitOptions::default())?;
        let evaluation = evaluate(&data, &report)?;
        let model_file = ModelFile::from_model(arm, data.tool, &report.model);
        imaging::write_atomic(
            &settings.out.join(format!("{}_model.json", arm.name())),
            model_file.to_json().as_bytes(),
        )?;
        arms.push(ArmReport {
            arm: arm.name().into(),
            samples: data.samples.len(),
            fit_seconds: report.fit_seconds,
            objective_msd: report.objective_msd,
            evaluation,
        });
        fitted.push((report.model, data));
    }
    let (ecm_model, ecm_data) = fitted.pop().expect("two arms");
    let (psm_model, psm_data) = fitted.pop().expect("two arms");
    // A fixed helper-marker layout between the ECM base marker and the PSM base marker.
    let g_sh = Pose::new(
        geometry::so3_exp(&Vector3::new(0.1, -0.4, 0.2)),
        Vector3::new(0.2, 0.05, -0.1),
    );
    let g_hr = Pose::new(
        geometry::so3_exp(&Vector3::new(-0.3, 0.2, 0.9)),
        Vector3::new(-0.1, 0.25, 0.02),
    );
    let chain = CameraChain {
        ecm: ecm_model,
        g_sh,
        g_hr,
        psm: psm_model,
    };
    let (psm_truth, ecm_truth) = (
        psm_data.truth.as_ref().expect("simulated"),
        ecm_data.truth.as_ref().expect("simulated"),
    );
    let camera_frame_tip = AxisErrors::from_pairs(psm_data.heldout.iter().zip(&ecm_data.heldout).map(|(p, e)| {
        let truth = ecm_truth.g_rt(&e.q).inverse() * g_sh * g_hr * psm_truth.g_rt(&p.q);
        (chain.g_et(&e.q, &p.q).translation, truth.translation)
    }));
    let stereo = [sim::scene::SceneKind::Liver, sim::scene::SceneKind::Chicken]
        .into_iter()
        .map(|kind| crate::stereo_demo::run_stereo_demo(kind, settings.seed, &settings.out))
        .collect::<Result<Vec<_>>>()?;
    let report = DemoReport {
        seed: settings.seed,
        noise_mm: settings.noise_mm,
        noise_deg: settings.noise_deg,
        arms,
        camera_frame_tip,
        stereo,
    };
    write_report(&settings.out, &report)?;
    Ok(report)
}

fn write_report(out: &Path, report: &DemoReport) -> Result<()> {
    let json = serde_json::to_string_pretty(report)?;
    imaging::write_atomic(&out.join("report.json"), json.as_bytes())?;
    imaging::write_atomic(&out.join("report.md"), report.markdown().as_bytes())?;
    Ok(())
}
