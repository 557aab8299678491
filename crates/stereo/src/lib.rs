//! Stereo endoscope processing: bilateral prefilter, Semi-Global Matching, disparity to 3D
//! points in the left rectified camera frame C, window sampling with outlier rejection, PFM and
//! PLY files.
//!
//! Conventions: images are rectified (epipolar lines are rows). Disparity is the left-view
//! disparity `d = x_left - x_right` in pixels as `f32`; invalid pixels hold `+inf` (in memory
//! and in PFM files). The searched range is `min_disp .. min_disp + num_disp` and `min_disp`
//! may be negative. Points are in metres in frame C (x right, y down, z forward):
//! `Z = fx * B / d`, `X = (u - cx) Z / fx`, `Y = (v - cy) Z / fy`. All computations are
//! deterministic: the same input gives the same output bit for bit, whatever the thread count.
//!
//! ```
//! use stereo::{compute_disparity, GrayImage, SgmParams};
//! // A random texture and the same texture seen 5 px further left by the right camera.
//! let (w, h) = (96, 48);
//! let mut state = 12345u32;
//! let tex: Vec<u8> = (0..(w + 16) * h).map(|_| { state = state.wrapping_mul(1664525).wrapping_add(1013904223); (state >> 24) as u8 }).collect();
//! let crop = |shift: usize| (0..h).flat_map(|y| (0..w).map(move |x| (y, x))).map(|(y, x)| tex[y * (w + 16) + x + shift]).collect::<Vec<u8>>();
//! let left = GrayImage::new(w, h, crop(0))?;
//! let right = GrayImage::new(w, h, crop(5))?;
//! let params = SgmParams { num_disp: 16, ..SgmParams::default() };
//! let disp = compute_disparity(&left, &right, &params)?;
//! assert_eq!(disp.get(60, 24).map(f32::round), Some(5.0));
//! # Ok::<(), stereo::StereoError>(())
//! ```
//!
//! Prefilter: the seed paper smooths both views with a bilateral filter before SGM. On the
//! Middlebury Aloe pair (half size) it did not help our census matcher (see the crate's
//! `examples/sgm_compare.rs` output and the README numbers), so [`SgmParams::prefilter`] is
//! `None` by default and [`BilateralParams`] is available for noisy endoscope video.

pub mod bilateral;
pub mod census;
pub mod disparity;
pub mod error;
pub mod eval;
mod fsio;
pub mod image;
pub mod pfm;
pub mod ply;
pub mod reconstruct;
pub mod sgm;

pub use bilateral::{bilateral_filter, BilateralParams};
pub use disparity::Disparity;
pub use error::{Result, StereoError};
pub use eval::{evaluate, load_middlebury_gt, Accuracy};
pub use image::{load_gray, load_rgb, GrayImage, RgbImage};
pub use pfm::{read_pfm, write_pfm};
pub use ply::{write_ply, PlyFormat};
pub use reconstruct::{
    reconstruct, sample_window, PointImage, RectifiedStereo, WindowSample, WindowSampling,
};
pub use sgm::{compute_disparity, Kernel, PathMode, SgmMatcher, SgmParams, StageTimes};
