//! The camera model lives in `geometry` (one distortion model for calibration, stereo and the
//! simulator); re-exported here, where calibration estimates it.

pub use geometry::camera::{distort, max_ray_radius, undistort, CameraModel};
