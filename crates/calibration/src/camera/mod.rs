//! Camera and stereo calibration: chessboard detection with subpixel corners in
//! [`imaging::GrayImage`]s, Zhang's single-camera calibration with radial-tangential distortion
//! (the camera model is [`geometry::CameraModel`]), stereo extrinsics with the Bouguet
//! rectification of [`::stereo::rectify`], and calibration files (JSON, ROS camera_info YAML,
//! OpenCV FileStorage YAML). [`StereoCalibration::rectified`] gives the remap tables and the
//! rectified pinhole pair in metres that the matcher's 3D points need.
//!
//! Conventions: pixels with the origin at the centre of the top-left pixel (as OpenCV);
//! camera frames as OpenCV (x right, y down, z forward); the stereo extrinsics `g_rl` map
//! left-camera points into the right camera (`p_r = R p_l + T`, OpenCV's R and T), in metres:
//! the board square is given in metres (`square_m`). The figures below were measured with a
//! square of 1 (the sample set's square size is not given), so they read in squares.
//!
//! Checked against OpenCV 5.1 (a throwaway script, not a dependency) on the OpenCV sample
//! stereo set: fed OpenCV's own corners, [`calibrate_stereo_points`] reproduces OpenCV's
//! figures (RMS 0.408 / 0.458 / 0.447 px, baseline 3.3449 squares) to 1e-5; the rectifying
//! rotations agree to 1e-15, the rectified principal point to 0.1 px (OpenCV undistorts the
//! image corners approximately there) and the remap tables exactly for the same R and P.
//!
//! End to end (our corners) the figures differ from OpenCV's, and the difference is OpenCV's
//! corners, not ours: RMS 0.194 / 0.204 / 0.214 px, about half of OpenCV's 0.408 / 0.458 /
//! 0.447 (the "within 2 %" target is met from below: a better fit, not a different one), and
//! baseline 3.3281 squares, 0.5 % below OpenCV's 3.345. The two corner sets agree to a few
//! hundredths of a pixel except at 26 of 1404 corners, all on the board's outermost columns,
//! where OpenCV's sit 1-6 px away; under OpenCV's own calibration those corners miss their
//! reprojection by 2.2 px on average (ours there: 0.22 px, at most 0.44), our refinement
//! started at OpenCV's position returns to our corner for 22 of them, and OpenCV's corners with
//! just those 26 replaced by ours calibrate to a baseline of 3.3283, ours within 0.01 %. Our
//! baseline is the same whatever the refinement window (half 3-7 px) and even without
//! refinement (calib-targets' corners): 3.3277-3.3287. OpenCV's 3.345 thus rests on its
//! misplaced corners; the 0.3 % target against it is not met, by choice of the more accurate
//! corners. `tests/camera_stereo.rs` (`opencv_baseline_rests_on_its_misplaced_edge_corners`)
//! checks each of these facts, and `examples/corner_study.rs` prints them in full.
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
pub mod stereo;
pub mod zhang;

pub use chessboard::{find_chessboard, noise_sigma, refine_corners, BoardSize, ChessboardOptions};
pub use error::CameraError;
pub use io::{parse_camera_yaml, read_camera_yaml, read_opencv_yaml, CameraFile, OpencvCamera};
pub use model::CameraModel;
pub use stereo::{
    calibrate_stereo, calibrate_stereo_points, CalibrationSummary, StereoCalibration, StereoOptions, Views,
};
pub use zhang::{calibrate_camera, CalibrationOptions, CameraCalibration};
