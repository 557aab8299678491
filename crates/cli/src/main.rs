//! `dissect`: autonomous energy delivery along a tissue boundary with a dVRK.
//!
//! A thin command over the library crates: argument parsing, output formats and exit codes.
//! Every error is printed with its chain of causes and exits with status 1 (2 for bad usage).

use std::process::ExitCode;

use clap::{CommandFactory, FromArgMatches, Parser, Subcommand};

mod bench;
mod calib;
mod energycmd;
mod kin;
mod markers;
mod parse;
mod recordcmd;
mod simcmd;
mod stereocmd;
mod vision;

/// dissect: autonomous dissection along tissue boundaries with the da Vinci Research Kit.
#[derive(Parser, Debug)]
#[command(
    name = "dissect",
    version,
    about = "dissect: autonomous energy delivery along tissue boundaries with the da Vinci Research Kit"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Run the main job: an autonomous energy delivery along the tissue boundary on the
    /// built-in simulator, and its report.
    ///
    /// Calibrates the endoscope, registers camera to arm, plans the boundary from a frame and
    /// servoes the hook along it with energy under the safety supervisor; writes report.json,
    /// report.md and report.html to --out. Ctrl-C aborts safely (energy off, arm holding,
    /// report written). Exits 1 when the procedure did not complete. With --replay FILE.mcap,
    /// perception and planning run offline on a recording's frames instead (no robot motion).
    Run(RunArgs),
    /// Record camera frames, joint states and energy state to a ROS 2 bag (MCAP).
    ///
    /// From the devices of the configuration's `[robot]`: the built-in simulator by default
    /// (the PSM swaying gently about its start pose; give --frames or --duration), or a
    /// dVRK's topics (read only: the arm is never commanded). One frame, joint state and
    /// energy state every `procedure.period_s`. Ctrl-C ends the recording with the file
    /// finished; an error leaves nothing half-written. `dissect run --replay` plans on it.
    Record(recordcmd::RecordArgs),
    /// Kinematics: forward and inverse kinematics of dVRK arms.
    #[command(subcommand)]
    Kin(kin::KinCommand),
    /// Calibration: simulate marker sweeps, fit calibrated arm models.
    #[command(subcommand)]
    Calib(calib::CalibCommand),
    /// The simulated world: render frames with ground truth.
    #[command(subcommand)]
    Sim(simcmd::SimCommand),
    /// Stereo endoscope: disparity by Semi-Global Matching.
    #[command(subcommand)]
    Stereo(stereocmd::StereoCommand),
    /// Fiducial markers: ArUco detection and pose.
    #[command(subcommand)]
    Markers(markers::MarkersCommand),
    /// Perception: COCO evaluation of detections.
    #[command(subcommand)]
    Vision(vision::VisionCommand),
    /// Energy switch: bench checks over its serial port (test, on, off, status).
    Energy(energycmd::EnergyArgs),
    /// Benchmarks of the figures users care about (IK solves per second, fit time).
    #[command(subcommand)]
    Bench(bench::BenchCommand),
}

#[derive(clap::Args, Debug)]
struct RunArgs {
    /// Settings in TOML (every field optional; `--print-config` writes them all).
    #[arg(long)]
    config: Option<std::path::PathBuf>,
    /// Scene: liver or chicken (overrides the configuration's).
    #[arg(long)]
    scene: Option<String>,
    /// Seed of the simulated world; the same seed reproduces the run exactly.
    #[arg(long)]
    seed: Option<u64>,
    /// Folder for report.json, report.md, report.html, the pictures and the calibrations.
    #[arg(long, default_value = "dissect-report")]
    out: std::path::PathBuf,
    /// Print report.json to standard output instead of the Markdown report.
    #[arg(long)]
    json: bool,
    /// Print the whole configuration (defaults filled in) as TOML and exit.
    #[arg(long)]
    print_config: bool,
    /// Breathing-like tissue motion in the simulator (`[motion]` in the configuration:
    /// 2 mm up and down, 15 breaths a minute).
    #[arg(long)]
    motion: bool,
    /// Replay a recording (`dissect record`, or a lab's ROS 2 bag in MCAP) offline instead:
    /// perception and planning on its frames, no devices, nothing moves; writes replay.json
    /// and overlay pictures to --out.
    #[arg(long, value_name = "FILE.mcap")]
    replay: Option<std::path::PathBuf>,
    /// With --replay: the endoscope's stereo calibration (default: the configuration's
    /// robot.dvrk.endoscope_calibration).
    #[arg(long, requires = "replay", value_name = "FILE.json")]
    calib: Option<std::path::PathBuf>,
    /// With --replay: plan every Nth frame.
    #[arg(long, requires = "replay", default_value_t = 1)]
    every: usize,
}

/// A flag Ctrl-C raises (the handler does nothing else); loops poll it.
fn ctrl_c_flag() -> anyhow::Result<std::sync::Arc<std::sync::atomic::AtomicBool>> {
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let flag = stop.clone();
    ctrlc::set_handler(move || flag.store(true, std::sync::atomic::Ordering::SeqCst))
        .map_err(|e| anyhow::anyhow!("installing the Ctrl-C handler: {e}"))?;
    Ok(stop)
}

/// `dissect run --replay`.
fn replay(args: &RunArgs, recording: &std::path::Path, config: &app::run_config::RunConfig) -> anyhow::Result<()> {
    let base = app::robot::config_base(args.config.as_deref());
    let calibration = match (&args.calib, config.robot.dvrk.endoscope_calibration.as_str()) {
        (Some(path), _) => path.clone(),
        (None, "") => anyhow::bail!(
            "--replay needs the endoscope's calibration: give --calib FILE.json or robot.dvrk.endoscope_calibration"
        ),
        (None, file) => base.join(file),
    };
    let stop = ctrl_c_flag()?;
    let options = app::recording::ReplayOptions {
        every: args.every,
        ..Default::default()
    };
    let report = app::recording::replay(config, recording, &calibration, &args.out, options, &stop)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "{}: {} of {} frames planned, {} with a boundary",
            report.recording, report.frames_planned, report.frames_in_recording, report.frames_with_boundary
        );
        for f in &report.frames {
            match &f.error {
                None => println!(
                    "  frame {:>4} at {:.3} s: {} goal points, {} tissues, {} instruments, {:.0} ms",
                    f.index,
                    f.stamp_s,
                    f.boundary_goal_points,
                    f.tissues.len(),
                    f.instruments.len(),
                    f.plan_ms
                ),
                Some(e) => println!("  frame {:>4} at {:.3} s: no plan: {e}", f.index, f.stamp_s),
            }
        }
        eprintln!("Replay written to {}/replay.json", args.out.display());
    }
    Ok(())
}

fn run(args: RunArgs) -> anyhow::Result<()> {
    let mut config = match &args.config {
        Some(path) => app::run_config::RunConfig::load(path)?,
        None => app::run_config::RunConfig::default(),
    };
    if let Some(scene) = args.scene.clone() {
        config.scene = scene;
    }
    if let Some(seed) = args.seed {
        config.seed = seed;
    }
    if args.motion {
        config.motion = app::run_config::MotionConfig::breathing();
    }
    config.validate()?;
    if args.print_config {
        print!("{}", config.to_toml()?);
        return Ok(());
    }
    if let Some(recording) = &args.replay {
        return replay(&args, recording, &config);
    }
    // Ctrl-C only raises a flag; the loop sees it within one cycle, switches energy off,
    // holds the arm and writes the report.
    let stop = ctrl_c_flag()?;
    let base = app::robot::config_base(args.config.as_deref());
    let report = app::run_and_report(&config, &base, &args.out, &stop)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!("{}", report.markdown());
        eprintln!(
            "Report written to {}/report.md, report.html and report.json",
            args.out.display()
        );
    }
    if !report.completed {
        anyhow::bail!(
            "the procedure did not complete: {}",
            report.abort_reason.as_deref().unwrap_or("unknown reason")
        );
    }
    Ok(())
}

/// Every leaf command with its one-line summary, so `dissect --help` shows the whole tree.
fn command_tree(cmd: &clap::Command, prefix: &str, out: &mut String) {
    for sub in cmd.get_subcommands().filter(|s| s.get_name() != "help") {
        let name = format!("{prefix} {}", sub.get_name());
        if sub.has_subcommands() {
            command_tree(sub, &name, out);
        } else {
            let about = sub.get_about().map(|a| a.to_string()).unwrap_or_default();
            let first = about.split(". ").next().unwrap_or("").trim_end_matches('.');
            out.push_str(&format!("  {name:<26} {first}\n"));
        }
    }
}

/// Keeps freed memory in the process for reuse. glibc's malloc by default returns a freed
/// block above 128 KB at the top of its heap to the system at once, and serves large blocks
/// with fresh pages, which the kernel zeroes on first touch: training allocates and frees
/// tensors of megabytes at every step, and with the default settings page faults and zeroing
/// held the instrument stage's training at 5.4 steps per second against 5.8 (and to 4.1 once
/// its validation kept 100 MB of first looks, see `perception::model::train`). Freed memory
/// then stays with the process until it exits.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn keep_freed_memory() {
    // SAFETY: mallopt only sets malloc's tuning parameters; it is called first thing in
    // main, before any other thread exists.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn keep_freed_memory() {}

fn main() -> ExitCode {
    keep_freed_memory();
    let mut tree = String::from("All commands:\n");
    command_tree(&Cli::command(), "dissect", &mut tree);
    let matches = Cli::command().after_help(tree).get_matches();
    let cli = match Cli::from_arg_matches(&matches) {
        Ok(cli) => cli,
        Err(e) => e.exit(),
    };
    let result = match cli.command {
        Command::Run(args) => run(args),
        Command::Record(args) => recordcmd::run(args),
        Command::Kin(cmd) => kin::run(cmd),
        Command::Calib(cmd) => calib::run(cmd),
        Command::Sim(cmd) => simcmd::run(cmd),
        Command::Stereo(cmd) => stereocmd::run(cmd),
        Command::Markers(cmd) => markers::run(cmd),
        Command::Vision(cmd) => vision::run(cmd),
        Command::Bench(cmd) => bench::run(cmd),
        Command::Energy(args) => energycmd::run(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(1)
        }
    }
}
