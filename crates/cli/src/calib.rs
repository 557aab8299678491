//! `dissect calib arm-sim|arm|record|demo`.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use app::arm_calibration::Rig;
use app::calib_record::{ArucoMarkerTracker, CalibRecordConfig, RecordArm, RobotBackend};
use calibration::arm::dataset::DatasetFile;
use calibration::arm::evaluate::{evaluate, AxisErrors};
use calibration::arm::fit::{fit_arm, FitOptions};
use calibration::arm::simulate::{simulate_sweeps, SweepSettings};
use clap::Subcommand;
use kinematics::ModelFile;
use serde_json::json;

use crate::parse;

#[derive(Subcommand, Debug)]
pub enum CalibCommand {
    /// Simulate the paper's calibration sweeps and held-out motions of a random true arm.
    ///
    /// The markers are placed arbitrarily; DATA.json carries the truth too.
    ArmSim {
        #[arg(long)]
        arm: String,
        /// PSM instrument: lnd, hook or fbf.
        #[arg(long, default_value = "hook")]
        tool: String,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Marker position noise per frame, mm (per axis).
        #[arg(long, default_value_t = 0.5)]
        noise_mm: f64,
        /// Marker rotation noise per frame, degrees (per axis).
        #[arg(long, default_value_t = 0.3)]
        noise_deg: f64,
        /// Sweep samples in all (default 1950 for a PSM, 1700 for the ECM).
        #[arg(long)]
        samples: Option<usize>,
        /// Held-out random motions.
        #[arg(long, default_value_t = 200)]
        heldout: usize,
        #[arg(long)]
        out: PathBuf,
    },
    /// Record the paper's calibration sweeps of an arm (simulator by default, or a dVRK with
    /// an ArUco camera) and write DATA.json for `calib arm --data`.
    ///
    /// Each joint is swept over the paper's range with the others at zero, stopping at each
    /// sample (velocity-limited `move_jp`) and averaging the marker poses of several frames.
    /// A real arm must be enabled and homed first (the command never powers one); any fault,
    /// timeout, unseen marker or Ctrl-C aborts with the arm holding and no file written.
    Record {
        /// Settings in TOML (every field optional; `--print-config` writes them all).
        #[arg(long)]
        config: Option<PathBuf>,
        /// psm1, psm2 or ecm.
        #[arg(long, required_unless_present = "print_config")]
        arm: Option<String>,
        #[arg(long, required_unless_present = "print_config")]
        out: Option<PathBuf>,
        /// Print the whole configuration (defaults filled in) as TOML and exit.
        #[arg(long)]
        print_config: bool,
    },
    /// Fit a calibrated arm model to DATA.json and print the evaluation table.
    ///
    /// Writes MODEL.json.
    Arm {
        #[arg(long)]
        data: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Huber threshold on the pose distance (m + rad) to down-weight outlier frames.
        #[arg(long)]
        huber: Option<f64>,
        /// Print a JSON summary instead of the table.
        #[arg(long)]
        json: bool,
    },
    /// The stages measured side by side on the simulator: both arms' calibration, the
    /// camera-frame chain, stereo reconstruction and perception on a frame of each scene.
    ///
    /// Writes report.json, report.md, the fitted models and the stereo images to --out.
    Demo {
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long, default_value = "dissect-stages")]
        out: PathBuf,
        /// Marker position noise per frame, millimetres (per axis).
        #[arg(long, default_value_t = 0.5)]
        noise_mm: f64,
        /// Marker rotation noise per frame, degrees (per axis).
        #[arg(long, default_value_t = 0.3)]
        noise_deg: f64,
    },
}

fn row(name: &str, e: &AxisErrors) {
    println!(
        "{name:<28} mean X/Y/Z {:7.3} {:7.3} {:7.3} mm   std {:7.3} {:7.3} {:7.3} mm   max {:7.3} mm",
        e.mean_mm[0], e.mean_mm[1], e.mean_mm[2], e.std_mm[0], e.std_mm[1], e.std_mm[2], e.max_mm
    );
}

/// Prints a progress line about every 5 % of the stops.
fn progress_printer(arm: RecordArm) -> impl FnMut(usize, usize) {
    move |done, all| {
        let step = (all / 20).max(1);
        if done % step == 0 || done == all {
            eprintln!("calib record {}: {done}/{all} stops", arm.dvrk_name());
        }
    }
}

fn record(config: Option<PathBuf>, arm: Option<String>, out: Option<PathBuf>, print_config: bool) -> Result<()> {
    let config = match &config {
        Some(path) => CalibRecordConfig::load(path)?,
        None => CalibRecordConfig::default(),
    };
    if print_config {
        print!("{}", config.to_toml()?);
        return Ok(());
    }
    let (Some(arm), Some(out)) = (arm, out) else {
        bail!("--arm and --out are needed (or --print-config)");
    };
    let arm = RecordArm::parse(&arm)?;
    // Ctrl-C only raises a flag; the recording sees it at the next stop and ends without a file.
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    ctrlc::set_handler(move || flag.store(true, Ordering::SeqCst))
        .map_err(|e| anyhow::anyhow!("installing the Ctrl-C handler: {e}"))?;
    let started = std::time::Instant::now();
    let data = match config.robot.backend {
        RobotBackend::Sim => app::calib_record::record_sim(&config, arm, &stop, &mut progress_printer(arm))?,
        RobotBackend::Dvrk => record_dvrk(&config, arm, &stop)?,
    };
    imaging::write_atomic(&out, data.to_file().to_json().as_bytes())?;
    eprintln!(
        "{} sweep samples and {} held-out motions of {} written to {} in {:.1} s",
        data.samples.len(),
        data.heldout.len(),
        arm.dvrk_name(),
        out.display(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

/// A recording on a dVRK over ROS 2 with an ArUco camera.
fn record_dvrk(
    config: &CalibRecordConfig,
    arm: RecordArm,
    stop: &AtomicBool,
) -> Result<calibration::arm::dataset::Dataset> {
    let d = &config.robot.dvrk;
    let mut arm_config = match arm.kind() {
        kinematics::ArmKind::Psm => dvrk::DvrkArmConfig::psm(arm.dvrk_name()),
        kinematics::ArmKind::Ecm => dvrk::DvrkArmConfig::ecm(arm.dvrk_name()),
    };
    arm_config.namespace = d.namespace.clone();
    arm_config.domain_id = d.domain_id;
    arm_config.state_timeout_s = d.state_timeout_s;
    arm_config.busy_grace_s = d.busy_grace_s;
    arm_config.validate().context("[robot.dvrk]")?;
    let a = &config.markers.aruco;
    let camera_config = dvrk::DvrkStereoConfig {
        name: "marker camera".into(),
        left_image: a.left_image.clone(),
        right_image: a.right_image.clone(),
        left_info: None,
        right_info: None,
        domain_id: d.domain_id,
        max_skew_s: a.max_skew_s,
        timeout_s: a.timeout_s,
    };
    camera_config.validate().context("[markers.aruco]")?;
    let mut device = dvrk::DvrkArm::new(arm_config).context("connecting to the arm")?;
    let camera = dvrk::DvrkStereoCamera::new(camera_config).context("connecting to the marker camera")?;
    let mut tracker = ArucoMarkerTracker::from_config(camera, a)?;
    let clock = devices::SystemClock::new();
    // The first state arrives after discovery.
    let waited = std::time::Instant::now();
    while devices::Arm::operating_state(&mut device).is_err() && waited.elapsed().as_secs_f64() < 5.0 {
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    app::calib_record::record_arm(
        Rig {
            arm: &mut device,
            tracker: &mut tracker,
            clock: &clock,
            stop,
        },
        arm,
        config,
        &mut progress_printer(arm),
    )
}

pub fn run(cmd: CalibCommand) -> Result<()> {
    match cmd {
        CalibCommand::Record {
            config,
            arm,
            out,
            print_config,
        } => record(config, arm, out, print_config),
        CalibCommand::Demo {
            seed,
            out,
            noise_mm,
            noise_deg,
        } => {
            parse::check_noise(noise_mm, noise_deg)?;
            let settings = app::arm_demo::DemoSettings {
                seed,
                noise_mm,
                noise_deg,
                out: out.clone(),
            };
            let report = app::arm_demo::run_arm_demo(&settings)?;
            println!("{}", report.markdown());
            eprintln!("Report written to {}/report.md and report.json", out.display());
            Ok(())
        }
        CalibCommand::ArmSim {
            arm,
            tool,
            seed,
            noise_mm,
            noise_deg,
            samples,
            heldout,
            out,
        } => {
            let arm = parse::arm(&arm)?;
            parse::check_noise(noise_mm, noise_deg)?;
            let mut settings = SweepSettings::new(arm, seed);
            settings.tool = parse::tool(&tool)?;
            settings.noise_mm = noise_mm;
            settings.noise_deg = noise_deg;
            if let Some(n) = samples {
                if n < 2 * arm.joint_pattern().len() {
                    bail!("--samples: {n} is too few for {} sweeps", arm.joint_pattern().len());
                }
                settings.samples = n;
            }
            settings.heldout = heldout;
            let data = simulate_sweeps(&settings);
            imaging::write_atomic(&out, data.to_file().to_json().as_bytes())?;
            eprintln!(
                "{} sweep samples and {} held-out motions written to {}",
                data.samples.len(),
                data.heldout.len(),
                out.display()
            );
            Ok(())
        }
        CalibCommand::Arm { data, out, huber, json } => {
            if let Some(k) = huber {
                if !(k.is_finite() && k > 0.0) {
                    bail!("--huber: {k} must be a positive number");
                }
            }
            let text = app::io::read_text(&data)?;
            let dataset = DatasetFile::from_json(&text)
                .and_then(|f| f.validate())
                .with_context(|| format!("{}", data.display()))?;
            let options = FitOptions {
                huber,
                ..FitOptions::default()
            };
            let report = fit_arm(&dataset, &options).with_context(|| format!("{}", data.display()))?;
            let table = evaluate(&dataset, &report)?;
            let model = ModelFile::from_model(dataset.arm, dataset.tool, &report.model);
            imaging::write_atomic(&out, model.to_json().as_bytes())?;
            if json {
                let summary = json!({
                    "arm": dataset.arm.name(),
                    "samples": dataset.samples.len(),
                    "heldout": table.motions,
                    "calibrated": table.calibrated,
                    "nominal": table.nominal,
                    "calibrated_vs_truth": table.calibrated_vs_truth,
                    "predicted_tip_std_mm": table.predicted_tip_std_mm,
                    "objective_msd": report.objective_msd,
                    "initial_msd": report.initial_msd,
                    "outliers": report.outliers,
                    "iterations": report.iterations,
                    "fit_seconds": report.fit_seconds,
                });
                println!("{}", serde_json::to_string_pretty(&summary)?);
            } else {
                println!(
                    "{} calibration: {} samples, fit in {:.2} s ({} iterations), mean squared pose distance {:.3e} (start {:.3e})",
                    dataset.arm.name().to_uppercase(),
                    dataset.samples.len(),
                    report.fit_seconds,
                    report.iterations,
                    report.objective_msd,
                    report.initial_msd
                );
                println!("Position error on {} held-out motions:", table.motions);
                row("dVRK (registered) vs markers", &table.nominal);
                row("calibrated vs markers", &table.calibrated);
                if let Some(t) = &table.calibrated_vs_truth {
                    row("calibrated vs truth", t);
                }
                let p = table.predicted_tip_std_mm;
                println!("predicted tip std X/Y/Z     {:7.3} {:7.3} {:7.3} mm", p[0], p[1], p[2]);
                println!("model written to {}", out.display());
            }
            Ok(())
        }
    }
}
