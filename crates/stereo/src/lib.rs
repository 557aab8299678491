//! Stereo endoscope processing: rectification ([`rectify`]: Bouguet's rectifying rotations,
//! remap tables, the rectified pinhole pair in metres), bilateral prefilter, Semi-Global
//! Matching, disparity to 3D points in the left rectified camera frame C, window sampling with
//! outlier rejection, PFM and PLY files.
//!
//! Conventions: the matcher's images are rectified (epipolar lines are rows). Disparity is the left-view
//! disparity `d = x_left - x_right` in pixels as `f32`; invalid pixels hold `+inf` (in memory
//! and in PFM files). The searched range is `min_disp .. min_disp + num_disp` and `min_disp`
//! may be negative. Points are in metres in frame C (x right, y down, z forward):
//! `Z = fx * B / d`, `X = (u - cx) Z / fx`, `Y = (v - cy) Z / fy`. All computations are
//! deterministic: the same input gives the same output bit for bit, whatever the thread count
//! or instruction set ([`Kernel`]). Errors are [`StereoError`]; nothing panics on bad input.
//!
//! ```
//! use stereo::{compute_disparity, reconstruct, sample_window, GrayImage, RectifiedStereo,
//!              SgmParams, WindowSampling};
//! // A random texture and the same texture seen 5 px further left by the right camera.
//! let (w, h) = (96, 48);
//! let mut state = 12345u32;
//! let tex: Vec<u8> = (0..(w + 16) * h)
//!     .map(|_| { state = state.wrapping_mul(1664525).wrapping_add(1013904223); (state >> 24) as u8 })
//!     .collect();
//! let crop = |shift: usize| -> Vec<u8> {
//!     (0..h).flat_map(|y| (0..w).map(move |x| (y, x))).map(|(y, x)| tex[y * (w + 16) + x + shift]).collect()
//! };
//! let left = GrayImage::new(w, h, crop(0))?;
//! let right = GrayImage::new(w, h, crop(5))?;
//! let params = SgmParams { num_disp: 16, ..SgmParams::default() };
//! let disp = compute_disparity(&left, &right, &params)?;
//! assert_eq!(disp.get(60, 24).map(f32::round), Some(5.0));
//!
//! // 3D: a 4 mm baseline and fx = 500 px put a 5 px disparity at Z = 0.4 m.
//! let cam = RectifiedStereo { fx_px: 500.0, fy_px: 500.0, cx_px: 48.0, cy_px: 24.0,
//!                             baseline_m: 0.004, doffs_px: 0.0 };
//! let points = reconstruct(&disp, &cam)?;
//! let sample = sample_window(&points, 60, 24, &WindowSampling::default()).expect("valid window");
//! assert!((sample.point[2] - 0.4).abs() < 0.01);
//! # Ok::<(), stereo::StereoError>(())
//! ```
//!
//! # Matcher
//!
//! [`SgmMatcher`] (or the one-shot [`compute_disparity`]) runs 9x7 census costs, 8-path
//! ([`PathMode::Eight`]) or 4-path ([`PathMode::Four`]) aggregation with P1 and an
//! intensity-adaptive P2, uniqueness ratio, parabola subpixel, left-right check, 3x3 median,
//! speckle filter and, optionally, background fill of invalid pixels. See [`sgm`] for how the
//! work is split over two threads and vectorised.
//!
//! Measured on Middlebury Aloe at half size (641x555, 128 disparities, `tests/aloe.rs`), share
//! of ground-truth pixels missing or off by more than 2 px, default parameters:
//!
//! | mode | fill_invalid | bad | density |
//! |---|---|---|---|
//! | 8 paths | false (default) | 17.1 % | 84.1 % (1.4 % bad among filled) |
//! | 8 paths | true | 4.45 % | 100 % |
//! | 4 paths | true | 4.51 % | 100 % |
//!
//! OpenCV StereoSGBM with the settings in `shared/data/SOURCES.md` scores 33 % at 71 % density
//! on the same pair at 640x480. Most of our invalid pixels have no true match at all: at
//! 640x480 the 8-path default leaves 16.0 % of ground-truth pixels invalid, and 11.3 points of
//! those are pixels the right camera cannot see (4.5 % fall outside its view, the rest are
//! occluded), hence the effect of `fill_invalid`. At half size the same split
//! ([`occlusion_mask`], [`evaluate_where`]): 14.1 % of ground-truth pixels are unobservable and
//! the default leaves 87.6 % of them invalid, while the visible ones score 4.9 % missing-or-bad
//! (95.9 % dense, 0.8 % bad among filled). So the 15 % target is out of reach for any setting
//! that leaves unobservable pixels invalid: loosening every check reaches 15.6 % at three times
//! the error among matched pixels. The default stays conservative (invalid = no evidence, as
//! the 3D window sampling wants) and `fill_invalid` is the setting that meets the target. Run
//! `bench/compare_sgm.sh` for speed and accuracy next to OpenCV on the same machine.
//!
//! Prefilter: the seed paper smooths both views with a bilateral filter before SGM. On Aloe
//! (half size, with fill) it made our census matcher worse for every setting tried: radius 2,
//! sigma 2 px / 20 grey levels gives 5.53 % bad against 4.45 % without; (1, 1, 10) 4.68 %;
//! (2, 2, 5) 4.59 %; (3, 3, 30) 6.95 %. Census is already insensitive to the noise the filter
//! removes, while the filter flattens the fine texture census needs. So
//! [`SgmParams::prefilter`] is `None` by default; [`BilateralParams`] is there for noisier
//! endoscope video, where it should be re-measured.

pub mod bilateral;
pub mod census;
pub mod disparity;
pub mod error;
pub mod eval;
pub mod pfm;
pub mod ply;
pub mod reconstruct;
pub mod rectify;
pub mod sgm;
mod simd;

pub use bilateral::{bilateral_filter, BilateralParams};
pub use disparity::Disparity;
pub use error::{Result, StereoError};
pub use eval::{evaluate, evaluate_where, load_middlebury_gt, occlusion_mask, Accuracy};
pub use imaging::{GrayImage, RgbImage};
pub use pfm::{read_pfm, write_pfm};
pub use ply::{write_ply, PlyFormat};
pub use reconstruct::{reconstruct, sample_window, PointImage, RectifiedStereo, WindowSample, WindowSampling};
pub use rectify::{
    rectify_pair, rectify_points, stereo_rectify, Rectification, RectifyOptions, RemapTable, Roi, StereoRectification,
};
pub use sgm::{compute_disparity, Kernel, PathMode, SgmMatcher, SgmParams, StageTimes};
