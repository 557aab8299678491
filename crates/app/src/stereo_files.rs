//! The stereo commands' work on files: rectify a raw pair, read the grey pair SGM matches
//! (rectified through a calibration or as it is), and reconstruct a coloured point cloud. The
//! `dissect stereo` subcommands parse their arguments and call these.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use calibration::camera::StereoCalibration;
use imaging::{GrayImage, RgbImage};
use stereo::{Rectification, RectifiedStereo, SgmMatcher, SgmParams};

/// A calibration file's rectification and rectified camera (lengths in metres).
pub fn load_rectification(calib: &Path) -> Result<(Rectification, RectifiedStereo)> {
    let c = StereoCalibration::load_json(calib)?;
    c.rectified().with_context(|| format!("--calib {}", calib.display()))
}

/// A raw pair read from files and rectified.
pub fn rectified_pair(rect: &Rectification, left: &Path, right: &Path) -> Result<(RgbImage, RgbImage)> {
    let (l, r) = (imaging::read_rgb(left)?, imaging::read_rgb(right)?);
    Ok(stereo::rectify_pair(rect, &l, &r)?)
}

/// Rectifies a raw pair into `out/left_rect.png` and `out/right_rect.png`.
pub fn rectify_files(calib: &Path, left: &Path, right: &Path, out: &Path) -> Result<(PathBuf, PathBuf)> {
    let (rect, _) = load_rectification(calib)?;
    let (l, r) = rectified_pair(&rect, left, right)?;
    let (lp, rp) = (out.join("left_rect.png"), out.join("right_rect.png"));
    imaging::write_png(&lp, &l)?;
    imaging::write_png(&rp, &r)?;
    Ok((lp, rp))
}

/// The grey pair SGM matches: the files as they are (already rectified), or rectified through
/// `calib` first. Both ways go through the one luma (`imaging::luma`), so an identity
/// calibration gives the same grey images as none.
pub fn grey_pair(left: &Path, right: &Path, calib: Option<&Path>) -> Result<(GrayImage, GrayImage)> {
    match calib {
        None => Ok(imaging::read_gray_pair(left, right)?),
        Some(path) => {
            let (rect, _) = load_rectification(path)?;
            let (l, r) = rectified_pair(&rect, left, right)?;
            Ok((l.to_gray(), r.to_gray()))
        }
    }
}

/// What [`write_cloud`] made.
pub struct CloudSummary {
    /// Share of pixels with a 3D point.
    pub density: f64,
}

/// Rectifies and matches a raw pair and writes its coloured points (metres, frame C) as PLY.
pub fn write_cloud(calib: &Path, left: &Path, right: &Path, params: SgmParams, out: &Path) -> Result<CloudSummary> {
    let mut matcher = SgmMatcher::new(params)?; // checks the parameters before any file is read
    let (rect, camera) = load_rectification(calib)?;
    let (l, r) = rectified_pair(&rect, left, right)?;
    let disparity = matcher.compute(&l.to_gray(), &r.to_gray())?;
    let points = stereo::reconstruct(&disparity, &camera)?;
    stereo::write_ply(out, &points, Some(&l), stereo::PlyFormat::BinaryLittleEndian, "m")?;
    Ok(CloudSummary {
        density: disparity.density(),
    })
}
