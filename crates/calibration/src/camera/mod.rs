//! Camera and stereo calibration: chessboard detection with subpixel corners, Zhang's
//! single-camera calibration with radial-tangential distortion, stereo extrinsics, Bouguet
//! rectification with remap tables, and calibration files (JSON, ROS camera_info YAML, OpenCV
//! FileStorage YAML).
//!
//! Conventions: pixels with the origin at the centre of the top-left pixel (as OpenCV);
//! camera frames as OpenCV (x right, y down, z forward); the stereo extrinsics `g_rl` map
//! left-camera points into the right camera (`p_r = R p_l + T`, OpenCV's R and T), in units of
//! the board square given at calibration.
//!
//! Checked against OpenCV 5.1 (a throwaway script, not a dependency) on the OpenCV sample
//! stereo set: fed OpenCV's own corners, [`calibrate_stereo_points`] reproduces OpenCV's
//! figures (RMS 0.408 / 0.458 / 0.447 px, baseline 3.3449 squares) to 1e-5; the rectifying
//! rotations agree to 1e-15, the rectified principal point to 0.1 px (OpenCV undistorts the
//! image corners approximately there) and the remap tables exactly for the same R and P. Our
//! corners are more precise than OpenCV's (`cornerSubPix` pulls some corners next to the
//! board's edge off by 1-6 px), so end to end the RMS errors are about half of OpenCV's
//! (0.194 / 0.204 / 0.214 px) and the baseline 3.328 squares (0.5% below OpenCV's; 3.341
//! with OpenCV's worst pair dropped).
//!
//! ```
//! use calibration::camera::CameraModel;
//! use nalgebra::{Vector2, Vector3};
//!
//! let mut cam = CameraModel::pinhole(640, 480, 530.0, 531.0, 320.5, 240.2);
//! cam.distortion = [-0.28, 0.09, 0.001, -0.0004, 0.0];
//! let p_c = Vector3::new(0.12, -0.08, 0.5);
//! let px = cam.project(&p_c).unwrap();
//! let ray = cam.undistort_pixel(px);
//! assert!((ray - Vector2::new(p_c.x / p_c.z, p_c.y / p_c.z)).norm() < 1e-10);
//! ```

pub mod chessboard;
mod error;
pub mod io;
mod lm;
pub mod model;
pub mod rectify;
pub mod stereo;
pub mod zhang;

pub use chessboard::{find_chessboard, load_gray, refine_corners, BoardSize, ChessboardOptions};
pub use error::CameraError;
pub use io::{parse_camera_yaml, read_camera_yaml, read_opencv_yaml, CameraFile, OpencvCamera};
pub use model::CameraModel;
pub use rectify::{rectify_pair, rectify_points, Rectification, RectifyOptions, RemapTable, Roi, StereoRectification};
pub use stereo::{
    calibrate_stereo, calibrate_stereo_points, CalibrationSummary, StereoCalibration, StereoOptions, Views,
};
pub use zhang::{calibrate_camera, CalibrationOptions, CameraCalibration};
