//! `dissect kin fk|ik`.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Subcommand;
use geometry::PoseFile;
use kinematics::{solve_ik, IkObjective, IkOptions, KinematicsError};
use serde::{Deserialize, Serialize};

use crate::parse;

/// Which arm model: the nominal dVRK model (tip frame as dVRK reports it) or a calibrated one.
#[derive(clap::Args, Debug)]
pub struct ModelArgs {
    /// psm or ecm.
    #[arg(long)]
    arm: String,
    /// PSM instrument: lnd, hook or fbf.
    #[arg(long)]
    tool: Option<String>,
    /// A calibrated model (MODEL.json) instead of the nominal dVRK model.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Working point in the tip frame, x,y,z metres (e.g. the hook's 0.002,-0.0035,0.015).
    #[arg(long, allow_hyphen_values = true)]
    tip_offset: Option<String>,
}

impl ModelArgs {
    fn load(&self) -> Result<kinematics::PoeModel> {
        Ok(parse::model(
            &self.arm,
            self.tool.as_deref(),
            self.model.as_deref(),
            self.tip_offset.as_deref(),
        )?
        .1)
    }
}

#[derive(Subcommand, Debug)]
pub enum KinCommand {
    /// Tip pose for joint values.
    ///
    /// Without --model and --tip-offset the tip frame is the one dVRK reports (measured_cp).
    Fk {
        #[command(flatten)]
        model: ModelArgs,
        /// Joint values q1,q2,... (rad; insertion in m).
        #[arg(long, allow_hyphen_values = true)]
        q: String,
        /// Print {"position":[..],"rotation":[[..]]}.
        #[arg(long)]
        json: bool,
    },
    /// Joint values for tip poses, within joint limits and the RCM rule.
    ///
    /// One JSON line in, one out: {"position","rotation","seed"} -> {"q","converged","position_error_m",
    /// "rotation_error_rad"} or {"error":"unreachable",...}.
    Ik {
        #[command(flatten)]
        model: ModelArgs,
        /// Input JSON lines.
        #[arg(long)]
        targets: PathBuf,
        /// Output JSON lines (written atomically).
        #[arg(long)]
        out: PathBuf,
        /// Match the position only; the orientation is free ("rotation" may be omitted).
        #[arg(long)]
        position_only: bool,
        /// Keep the shaft end this far beyond the RCM (PSM), millimetres; 0 disables the rule.
        #[arg(long, default_value_t = 45.0)]
        min_shaft_end_mm: f64,
    },
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct TargetLine {
    position: [f64; 3],
    #[serde(default)]
    rotation: Option<[[f64; 3]; 3]>,
    seed: Vec<f64>,
}

#[derive(Serialize)]
#[serde(untagged)]
enum ResultLine {
    Solved {
        q: Vec<f64>,
        converged: bool,
        position_error_m: f64,
        rotation_error_rad: f64,
        iterations: usize,
    },
    Failed {
        error: &'static str,
        position_error_m: f64,
        rotation_error_rad: f64,
        q_best: Vec<f64>,
    },
}

pub fn run(cmd: KinCommand) -> Result<()> {
    match cmd {
        KinCommand::Fk { model, q, json } => {
            let m = model.load()?;
            let q = parse::numbers(&q, "--q")?;
            m.check_q(&q).context("--q")?;
            let g = m.fk(&q);
            let file = PoseFile::from(&g);
            if json {
                println!("{}", serde_json::to_string(&file)?);
            } else {
                println!(
                    "position (m): {:.6} {:.6} {:.6}",
                    file.position[0], file.position[1], file.position[2]
                );
                println!("rotation:");
                for r in file.rotation {
                    println!("  {:.6} {:.6} {:.6}", r[0], r[1], r[2]);
                }
            }
            Ok(())
        }
        KinCommand::Ik {
            model,
            targets,
            out,
            position_only,
            min_shaft_end_mm,
        } => {
            let m = model.load()?;
            if !(min_shaft_end_mm.is_finite() && min_shaft_end_mm >= 0.0) {
                bail!("--min-shaft-end-mm: {min_shaft_end_mm} must be a non-negative number");
            }
            let options = IkOptions {
                objective: if position_only {
                    IkObjective::Position
                } else {
                    IkOptions::default().objective
                },
                min_shaft_end_m: (min_shaft_end_mm > 0.0).then_some(min_shaft_end_mm * 1e-3),
                ..IkOptions::default()
            };
            let text = app::io::read_text(&targets)?;
            let mut lines_out = String::new();
            let (mut solved, mut failed) = (0, 0);
            for (n, line) in text.lines().enumerate() {
                if line.trim().is_empty() {
                    continue;
                }
                let at = || format!("{} line {}", targets.display(), n + 1);
                let t: TargetLine = serde_json::from_str(line).with_context(at)?;
                let rotation = match (t.rotation, position_only) {
                    (Some(r), _) => r,
                    (None, true) => [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
                    (None, false) => {
                        bail!("{}: missing \"rotation\" (or pass --position-only)", at())
                    }
                };
                let target = PoseFile {
                    position: t.position,
                    rotation,
                }
                .to_pose("target")
                .with_context(at)?;
                let result = match solve_ik(&m, &target, &t.seed, &options) {
                    Ok(sol) => {
                        solved += 1;
                        ResultLine::Solved {
                            q: sol.q,
                            converged: true,
                            position_error_m: sol.position_error_m,
                            rotation_error_rad: sol.rotation_error_rad,
                            iterations: sol.iterations,
                        }
                    }
                    Err(KinematicsError::Unreachable {
                        position_error_m,
                        rotation_error_rad,
                        q_best,
                        ..
                    }) => {
                        failed += 1;
                        ResultLine::Failed {
                            error: "unreachable",
                            position_error_m,
                            rotation_error_rad: if position_only { 0.0 } else { rotation_error_rad },
                            q_best,
                        }
                    }
                    Err(e) => return Err(e).with_context(at),
                };
                lines_out += &serde_json::to_string(&result)?;
                lines_out.push('\n');
            }
            imaging::write_atomic(&out, lines_out.as_bytes())?;
            eprintln!("{solved} solved, {failed} unreachable; written to {}", out.display());
            Ok(())
        }
    }
}
