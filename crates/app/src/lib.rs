//! The dissect run and the file plumbing around it: the procedure ([`procedure`], generic over
//! the devices traits) on the simulator ([`sim_devices`]) or a dVRK ([`robot`]), its settings
//! ([`run_config`]), report ([`run_report`], [`report_plots`]) and calibrations
//! ([`endoscope`], [`arm_calibration`], [`calib_record`]), fault injection ([`faults`]),
//! recordings as ROS 2 bags and their offline replay ([`recording`]), and the stage-by-stage
//! demos behind `dissect calib demo`.
//!
//! ```no_run
//! use std::sync::atomic::AtomicBool;
//! let config = app::run_config::RunConfig::default(); // the built-in simulator, liver, seed 1
//! let report = app::run_sim_and_report(&config, std::path::Path::new("report"), &AtomicBool::new(false)).unwrap();
//! println!("{}", report.markdown());
//! ```

pub mod arm_calibration;
pub mod arm_demo;
pub mod cache;
pub mod calib_record;
pub mod endoscope;
pub mod faults;
pub mod io;
pub mod procedure;
pub mod progress;
pub mod recording;
pub mod report_plots;
pub mod robot;
pub mod run_config;
pub mod run_report;
pub mod sim_dataset;
pub mod sim_devices;
pub mod sim_render;
pub mod stereo_demo;
pub mod stereo_files;
pub mod tip_match;
pub mod vision;
pub mod wire_end;

/// Runs the procedure on the simulator and writes its report into `out` (also when it
/// aborted); returns the report.
pub fn run_sim_and_report(
    config: &run_config::RunConfig,
    out: &std::path::Path,
    stop: &std::sync::atomic::AtomicBool,
) -> anyhow::Result<run_report::RunReport> {
    with_progress(|events| procedure::run_sim(config, out, stop, events)).and_then(|o| write_report(config, out, &o))
}

/// Runs the procedure on the devices of `config.robot` (the simulator or a dVRK; relative
/// file names taken from `config_base`, the configuration file's folder) and writes its report
/// into `out` (also when it aborted); returns the report.
pub fn run_and_report(
    config: &run_config::RunConfig,
    config_base: &std::path::Path,
    out: &std::path::Path,
    stop: &std::sync::atomic::AtomicBool,
) -> anyhow::Result<run_report::RunReport> {
    let outcome = match config.robot.backend {
        robot::Backend::Sim => with_progress(|events| procedure::run_sim(config, out, stop, events)),
        robot::Backend::Dvrk => with_progress(|events| robot::run_dvrk(config, config_base, stop, events)),
    }?;
    write_report(config, out, &outcome)
}

/// Runs `procedure` with its stages printed and its path points shown as a progress bar
/// (hidden when standard error is not a terminal).
fn with_progress(
    procedure: impl FnOnce(&mut dyn FnMut(procedure::Event)) -> anyhow::Result<procedure::RunOutcome>,
) -> anyhow::Result<procedure::RunOutcome> {
    let mut progress: Option<indicatif::ProgressBar> = None;
    let mut events = |event: procedure::Event| match event {
        procedure::Event::Stage(name) => {
            if let Some(bar) = progress.take() {
                bar.finish_and_clear();
            }
            eprintln!("{name}");
        }
        procedure::Event::Cycle {
            goal_index,
            path_points,
        } => {
            let bar = progress.get_or_insert_with(|| {
                let bar = indicatif::ProgressBar::with_draw_target(
                    Some(path_points as u64),
                    indicatif::ProgressDrawTarget::stderr(),
                );
                bar.set_style(
                    indicatif::ProgressStyle::with_template("path point {pos}/{len} [{bar:30}] {elapsed}")
                        .expect("a valid template")
                        .progress_chars("#>."),
                );
                bar
            });
            bar.set_position(goal_index as u64);
        }
    };
    let outcome = procedure(&mut events);
    if let Some(bar) = progress.take() {
        bar.finish_and_clear();
    }
    outcome
}

/// The report's files in `out`: report.json, report.md, report.html and trace.json.
fn write_report(
    config: &run_config::RunConfig,
    out: &std::path::Path,
    outcome: &procedure::RunOutcome,
) -> anyhow::Result<run_report::RunReport> {
    std::fs::create_dir_all(out).map_err(|e| anyhow::anyhow!("creating {}: {e}", out.display()))?;
    let report = run_report::RunReport::new(config, outcome);
    report.write(out)?;
    run_report::write_html(out, &report, outcome)?;
    let trace = serde_json::json!({ "path": outcome.path, "cycles": outcome.cycles });
    imaging::write_atomic(&out.join("trace.json"), serde_json::to_string(&trace)?.as_bytes())?;
    Ok(report)
}
