//! `dissect stereo calibrate|rectify|match|cloud`.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use calibration::camera::{BoardSize, StereoOptions, Views};
use clap::Subcommand;
use stereo::{PathMode, SgmMatcher, SgmParams};

#[derive(Subcommand, Debug)]
pub enum StereoCommand {
    /// Calibrate the stereo endoscope from chessboard views (Zhang, then stereo, then
    /// Bouguet rectification).
    ///
    /// The two globs are sorted by name and paired in order.
    Calibrate {
        /// e.g. 'data/left*.jpg' (quote it so the shell does not expand it).
        #[arg(long)]
        left: String,
        #[arg(long)]
        right: String,
        /// Inner corners, columns x rows (e.g. 9x6).
        #[arg(long)]
        board: String,
        /// Square side in metres (e.g. 0.0025); the calibration's lengths are in metres.
        #[arg(long)]
        square: f64,
        #[arg(long)]
        out: PathBuf,
        /// Also write ROS camera_info YAML for left and right into this folder.
        #[arg(long)]
        camera_info: Option<PathBuf>,
        /// Print {"rms_left","rms_right","rms_stereo","baseline_m","pairs_used"}.
        #[arg(long)]
        json: bool,
    },
    /// Rectify a raw stereo pair: writes DIR/left_rect.png and DIR/right_rect.png.
    Rectify {
        #[arg(long)]
        calib: PathBuf,
        #[arg(long)]
        left: PathBuf,
        #[arg(long)]
        right: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
    /// Rectify, match and triangulate a raw pair into a coloured PLY point cloud.
    ///
    /// Points are in metres in the left rectified camera frame C; the PLY header says so.
    Cloud {
        #[arg(long)]
        calib: PathBuf,
        #[arg(long)]
        left: PathBuf,
        #[arg(long)]
        right: PathBuf,
        /// Disparities searched (a multiple of 16).
        #[arg(long, default_value_t = 128)]
        num_disp: u32,
        #[arg(long, default_value_t = 0, allow_hyphen_values = true)]
        min_disp: i32,
        #[arg(long)]
        out: PathBuf,
    },
    /// Semi-Global Matching of a rectified pair into a left-view disparity map.
    ///
    /// Writes a Middlebury PFM (little endian, rows bottom to top, +inf where invalid).
    Match {
        #[arg(long)]
        left: PathBuf,
        #[arg(long)]
        right: PathBuf,
        /// Rectify the (raw) inputs with this calibration first.
        #[arg(long)]
        calib: Option<PathBuf>,
        /// Smallest disparity searched, pixels (may be negative).
        #[arg(long, default_value_t = 0, allow_hyphen_values = true)]
        min_disp: i32,
        /// Number of disparities searched (a multiple of 16).
        #[arg(long)]
        num_disp: u32,
        /// Aggregation paths: 8 (full SGM) or 4 (faster).
        #[arg(long, default_value_t = 8)]
        paths: u32,
        /// Fill pixels without a reliable match from their background neighbours.
        #[arg(long)]
        fill: bool,
        #[arg(long)]
        out: PathBuf,
        /// Also write a grey preview PNG of the disparity.
        #[arg(long)]
        preview: Option<PathBuf>,
        /// Print {"ms":..,"density":..}.
        #[arg(long)]
        json: bool,
    },
}

pub fn run(cmd: StereoCommand) -> Result<()> {
    match cmd {
        StereoCommand::Calibrate {
            left,
            right,
            board,
            square,
            out,
            camera_info,
            json,
        } => {
            let board = BoardSize::parse(&board).with_context(|| format!("--board '{board}'"))?;
            let (lefts, rights) = (
                crate::parse::glob(&left, "--left")?,
                crate::parse::glob(&right, "--right")?,
            );
            if lefts.len() != rights.len() {
                bail!(
                    "--left matches {} files but --right matches {}: they are paired in order",
                    lefts.len(),
                    rights.len()
                );
            }
            let calib = calibration::camera::calibrate_stereo(
                Views::Paths(&lefts),
                Views::Paths(&rights),
                board,
                square,
                &StereoOptions::default(),
            )
            .context("--square")?;
            calib.save_json(&out)?;
            if let Some(dir) = camera_info {
                calib.write_camera_info(&dir)?;
            }
            let summary = calib.summary();
            if json {
                println!("{}", serde_json::to_string(&summary)?);
            } else {
                println!("{}", serde_json::to_string_pretty(&summary)?);
                eprintln!("calibration written to {}", out.display());
            }
            Ok(())
        }
        StereoCommand::Rectify {
            calib,
            left,
            right,
            out,
        } => {
            let (l, r) = app::stereo_files::rectify_files(&calib, &left, &right, &out)?;
            eprintln!("written {} and {}", l.display(), r.display());
            Ok(())
        }
        StereoCommand::Cloud {
            calib,
            left,
            right,
            num_disp,
            min_disp,
            out,
        } => {
            let params = SgmParams {
                min_disp,
                num_disp,
                ..SgmParams::default()
            };
            let cloud = app::stereo_files::write_cloud(&calib, &left, &right, params, &out)?;
            eprintln!(
                "{:.1}% of pixels triangulated; point cloud (metres) written to {}",
                100.0 * cloud.density,
                out.display()
            );
            Ok(())
        }
        StereoCommand::Match {
            left,
            right,
            calib,
            min_disp,
            num_disp,
            paths,
            fill,
            out,
            preview,
            json,
        } => {
            let paths = match paths {
                8 => PathMode::Eight,
                4 => PathMode::Four,
                other => bail!("--paths: {other} is not 8 or 4"),
            };
            let (l, r) = app::stereo_files::grey_pair(&left, &right, calib.as_deref())?;
            let params = SgmParams {
                min_disp,
                num_disp,
                paths,
                fill_invalid: fill,
                ..SgmParams::default()
            };
            let mut matcher = SgmMatcher::new(params)?;
            let start = Instant::now();
            let disparity = matcher.compute(&l, &r)?;
            let ms = start.elapsed().as_secs_f64() * 1e3;
            stereo::write_pfm(&out, &disparity)?;
            if let Some(p) = preview {
                let lo = min_disp as f32;
                imaging::write_png(&p, &disparity.to_gray_image(lo, lo + num_disp as f32))?;
            }
            if json {
                println!("{}", serde_json::json!({"ms": ms, "density": disparity.density()}));
            } else {
                println!(
                    "{}x{} disparity in {ms:.1} ms, {:.1}% of pixels matched; written to {}",
                    l.width(),
                    l.height(),
                    100.0 * disparity.density(),
                    out.display()
                );
            }
            Ok(())
        }
    }
}
