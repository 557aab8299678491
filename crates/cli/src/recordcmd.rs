//! `dissect record`: the devices of `[robot]` into a ROS 2 bag (MCAP).

use std::path::PathBuf;

/// `dissect record`'s arguments (the command's help is on `Command::Record`).
#[derive(clap::Args, Debug)]
pub struct RecordArgs {
    /// Settings in TOML (`[robot]`, `[camera]`, `scene`, `seed`; `dissect run --print-config`).
    #[arg(long)]
    config: Option<PathBuf>,
    /// The bag to write (an .mcap file; `ros2 bag info` opens it).
    #[arg(long)]
    out: PathBuf,
    /// Stop after this many seconds (on the devices' clock).
    #[arg(long)]
    duration: Option<f64>,
    /// Stop after this many frames.
    #[arg(long)]
    frames: Option<usize>,
}

pub fn run(args: RecordArgs) -> anyhow::Result<()> {
    let config = match &args.config {
        Some(path) => app::run_config::RunConfig::load(path)?,
        None => app::run_config::RunConfig::default(),
    };
    let stop = crate::ctrl_c_flag()?;
    let limits = app::recording::RecordLimits {
        duration_s: args.duration,
        frames: args.frames,
    };
    let summary = app::recording::record(&config, &args.out, limits, &stop)?;
    println!(
        "{}: {} frames, {} joint states, {} energy states over {:.2} s from the {} backend{}",
        summary.path.display(),
        summary.counts.frames,
        summary.counts.joint_states,
        summary.counts.energy_states,
        summary.duration_s,
        summary.backend,
        if summary.interrupted {
            " (stopped by Ctrl-C)"
        } else {
            ""
        }
    );
    Ok(())
}
