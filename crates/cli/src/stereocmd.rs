//! `dissect stereo match`.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Result};
use clap::Subcommand;
use stereo::{PathMode, SgmMatcher, SgmParams};

#[derive(Subcommand, Debug)]
pub enum StereoCommand {
    /// Semi-Global Matching of a rectified pair into a left-view disparity map.
    ///
    /// Writes a Middlebury PFM (little endian, rows bottom to top, +inf where invalid).
    Match {
        #[arg(long)]
        left: PathBuf,
        #[arg(long)]
        right: PathBuf,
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
        StereoCommand::Match {
            left,
            right,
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
            let (l, r) = stereo::load_gray_pair(&left, &right)?;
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
                stereo::save_gray_png(&p, &disparity.to_gray_image(lo, lo + num_disp as f32))?;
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
