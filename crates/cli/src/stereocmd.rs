//! `dissect stereo calibrate|rectify|match|cloud`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use calibration::camera::{rectify_pair, BoardSize, Rectification, StereoCalibration, StereoOptions, Views};
use clap::Subcommand;
use stereo::{PathMode, RectifiedStereo, SgmMatcher, SgmParams};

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
        /// Square side, in the unit the baseline should come out in.
        #[arg(long)]
        square: f64,
        /// Name of the unit of --square (e.g. mm, m), recorded in the calibration so that
        /// point clouds can say what their coordinates are in.
        #[arg(long)]
        unit: Option<String>,
        #[arg(long)]
        out: PathBuf,
        /// Also write ROS camera_info YAML for left and right into this folder.
        #[arg(long)]
        camera_info: Option<PathBuf>,
        /// Print {"rms_left","rms_right","rms_stereo","baseline","pairs_used"}.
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
    /// Points are in the left rectified camera frame C, in the calibration's length unit (its
    /// --unit, or that of its --square when it has none) times --scale; the PLY header names
    /// the unit.
    Cloud {
        #[arg(long)]
        calib: PathBuf,
        /// Multiply the coordinates by this factor (e.g. 0.001 for a calibration in mm and a
        /// cloud in metres); needs --unit.
        #[arg(long, default_value_t = 1.0)]
        scale: f64,
        /// Name of the unit the scaled coordinates are in (e.g. m); with --scale 1 it overrides
        /// the calibration's unit name.
        #[arg(long)]
        unit: Option<String>,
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
            unit,
            out,
            camera_info,
            json,
        } => {
            if !(square.is_finite() && square > 0.0) {
                bail!("--square: {square} must be a positive number");
            }
            if let Some(u) = &unit {
                check_unit(u)?;
            }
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
            )?;
            let calib = StereoCalibration { unit, ..calib };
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
            let rect = Rectification::new(&StereoCalibration::load_json(&calib)?)?;
            let (l, r) = rect.rectify_files(&left, &right, &out)?;
            eprintln!("written {} and {}", l.display(), r.display());
            Ok(())
        }
        StereoCommand::Cloud {
            calib,
            scale,
            unit,
            left,
            right,
            num_disp,
            min_disp,
            out,
        } => {
            if !(scale.is_finite() && scale > 0.0) {
                bail!("--scale: {scale} must be a positive number");
            }
            if let Some(u) = &unit {
                check_unit(u)?;
            }
            let calib = StereoCalibration::load_json(&calib)?;
            let length_unit = match unit {
                Some(u) => u,
                None if scale == 1.0 => calib.length_unit(),
                None => bail!("--scale {scale} needs --unit to name the unit the scaled points are in"),
            };
            let rect = Rectification::new(&calib)?;
            let (l, r) = rectify_pair(&rect, &read_rgb(&left)?, &read_rgb(&right)?)?;
            let (gl, gr) = (to_gray(&l)?, to_gray(&r)?);
            let params = SgmParams {
                min_disp,
                num_disp,
                ..SgmParams::default()
            };
            let disparity = SgmMatcher::new(params)?.compute(&gl, &gr)?;
            let mut camera = rectified_camera(&rect)?;
            // Points scale with the baseline.
            camera.baseline_m *= scale;
            let points = stereo::reconstruct(&disparity, &camera)?;
            let colours = imaging::RgbImage::new(l.width() as usize, l.height() as usize, l.into_raw())?;
            stereo::write_ply(
                &out,
                &points,
                Some(&colours),
                stereo::PlyFormat::BinaryLittleEndian,
                &length_unit,
            )?;
            eprintln!(
                "{:.1}% of pixels triangulated; point cloud ({length_unit}) written to {}",
                100.0 * disparity.density(),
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
            let (l, r) = match calib {
                None => imaging::read_gray_pair(&left, &right)?,
                Some(path) => {
                    let rect = Rectification::new(&StereoCalibration::load_json(&path)?)?;
                    let (l, r) = rectify_pair(&rect, &read_rgb(&left)?, &read_rgb(&right)?)?;
                    (to_gray(&l)?, to_gray(&r)?)
                }
            };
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

/// An image file for the calibration crate's rectification (which takes `image` crate buffers).
fn read_rgb(path: &Path) -> Result<image::RgbImage> {
    let img = imaging::read_rgb(path)?;
    let (w, h) = (img.width() as u32, img.height() as u32);
    image::RgbImage::from_raw(w, h, img.into_data()).context("one RGB pixel per pixel")
}

/// A unit name must be one non-empty line (it goes into file headers).
fn check_unit(unit: &str) -> Result<()> {
    if unit.trim().is_empty() || unit.contains(['\n', '\r']) {
        bail!("--unit: {unit:?} must be a non-empty single line");
    }
    Ok(())
}

/// imaging's BT.601 luma, the same conversion everywhere SGM is fed.
fn to_gray(img: &image::RgbImage) -> Result<imaging::GrayImage> {
    Ok(imaging::RgbView::new(img.width() as usize, img.height() as usize, img.as_raw())?.to_gray())
}

/// The rectified pinhole pair: focal length and principal point from P1, baseline from P2 (in
/// the calibration's length unit, the unit of its `--square`).
fn rectified_camera(rect: &Rectification) -> Result<RectifiedStereo> {
    let (p1, p2) = (&rect.params.p1, &rect.params.p2);
    if !rect.params.horizontal {
        bail!("the calibration's cameras are stacked vertically; only side-by-side pairs are matched");
    }
    let fx = p1[0][0];
    Ok(RectifiedStereo {
        fx_px: fx,
        fy_px: p1[1][1],
        cx_px: p1[0][2],
        cy_px: p1[1][2],
        baseline_m: (-p2[0][3] / fx).abs(),
        doffs_px: p2[0][2] - p1[0][2],
    })
}
