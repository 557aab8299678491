//! ArUco fiducial markers: detection for OpenCV's predefined dictionaries (adaptive threshold,
//! quadrilateral candidates, bit decoding with error correction, sub-pixel corners), marker pose
//! (square PnP refined by Levenberg-Marquardt through the camera's distortion) and averaging a
//! marker's pose over frames, as the seed paper does (10 frames per robot configuration) when
//! recording arm-calibration data.
//!
//! Conventions (OpenCV's): corners clockwise on screen from the marker's top-left corner as its
//! bit pattern defines it; pixel centres at integer coordinates; the marker frame M has its origin
//! at the marker centre, x right, y up, z out of the printed face, corners at (-L/2, L/2, 0),
//! (L/2, L/2, 0), (L/2, -L/2, 0), (-L/2, -L/2, 0); a pose is `g_cm` (M in the camera frame C) in
//! the unit of the marker length L.
//!
//! ```
//! use calibration::aruco::{detect_markers, draw_marker, estimate_marker_pose, DetectorParams, Dictionary, MarkerCamera};
//! use nalgebra::Matrix3;
//!
//! let dict = Dictionary::builtin("DICT_6X6_250").unwrap();
//! // Draw marker 23 as a 160-pixel square at (40, 40) in a white 240x240 image.
//! let mut img = image::GrayImage::from_pixel(240, 240, image::Luma([255]));
//! let h = Matrix3::new(160.0, 0.0, 39.5, 0.0, 160.0, 39.5, 0.0, 0.0, 1.0);
//! draw_marker(&mut img, &dict, 23, &h, 4, 0, 255).unwrap();
//! let found = detect_markers(&img, &dict, &DetectorParams::default()).unwrap();
//! assert_eq!(found.len(), 1);
//! assert_eq!(found[0].id, 23);
//! assert!((found[0].corners[0][0] - 39.5).abs() < 0.2 && (found[0].corners[2][1] - 199.5).abs() < 0.2);
//! // A 5 cm marker seen by a camera with a 400-pixel focal length, centred at the image centre.
//! let cam = MarkerCamera::pinhole(400.0, 400.0, 119.5, 119.5);
//! let (g_cm, rms_px) = estimate_marker_pose(&found[0].corners, 0.05, &cam).unwrap();
//! assert!((g_cm.translation.z - 0.125).abs() < 1e-3 && rms_px < 0.5);
//! ```

mod average;
mod camera;
mod detect;
mod dictionary;
mod error;
mod imgproc;
mod pose;
mod render;

pub use average::{
    average_marker_over_frames, average_markers_over_frames, average_poses, AverageOptions, AveragedPose,
};
pub use camera::MarkerCamera;
pub use detect::{
    decode_gray_image, detect_markers, detect_markers_with_camera, load_gray_image, DetectorParams, MarkerDetection,
};
pub use dictionary::{Dictionary, BUILTIN_DICTIONARIES_JSON};
pub use error::MarkerError;
pub use pose::{
    detect_records, estimate_marker_pose, estimate_marker_pose_solutions, estimate_poses, marker_corners_in_marker,
    marker_records, MarkerPose, MarkerRecord,
};
pub use render::{draw_marker, marker_image};
