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
//! Pipeline ([`detect_markers`]): adaptive thresholds (box mean minus a constant, windows 3, 13
//! and 23 px by default) give dark regions; the outer border of each 8-connected region is traced
//! and simplified (Douglas-Peucker, 3 % of the perimeter); convex quadrilaterals of plausible size
//! are sampled through their homography, cell by cell with a margin, and thresholded by Otsu;
//! the black border is checked, and the data bits are matched against every code in its four
//! rotations by Hamming distance, accepting up to the dictionary's correction capacity
//! (`DetectorParams::error_correction_rate`, 1 by default; OpenCV uses 0.6). Corners are then
//! refined by fitting lines to sub-pixel edge points along the four sides and intersecting them
//! (in undistorted coordinates with [`detect_markers_with_camera`]). The pose
//! ([`estimate_marker_pose`]) starts from the homography of the undistorted corners and from its
//! flipped twin (the planar ambiguity), refines both by Levenberg-Marquardt on the reprojection
//! error through the distortion, and keeps the better ([`estimate_marker_pose_solutions`] gives
//! both). [`average_marker_over_frames`] averages a marker over frames (mean position, chordal
//! mean rotation) after rejecting outlying frames.
//!
//! Measured (tests, dev profile): on OpenCV's tutorial photo (640x480) the six DICT_6X6_250
//! markers are found in about 15-25 ms on two shared cores, their poses reproject within
//! 0.06-0.31 px; on rendered markers 30-300 px wide with blur up to 1 px and noise, corners fall
//! within 0.3 px of the truth (median 0.01-0.08 px).
//!
//! ```
//! use calibration::aruco::{detect_markers, draw_marker, estimate_marker_pose, DetectorParams, Dictionary, MarkerCamera};
//! use nalgebra::Matrix3;
//!
//! let dict = Dictionary::builtin("DICT_6X6_250").unwrap();
//! // Draw marker 23 as a 160-pixel square at (40, 40) in a white 240x240 image.
//! let mut img = imaging::GrayImage::filled(240, 240, 255);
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
//!
//! // Ten frames of the same marker, averaged as when recording arm-calibration data.
//! use calibration::aruco::{average_marker_over_frames, AverageOptions, MarkerPose};
//! let frames: Vec<Vec<MarkerPose>> = (0..10).map(|_| vec![MarkerPose { id: 23, g_cm, rms_px }]).collect();
//! let avg = average_marker_over_frames(&frames, 23, &AverageOptions::default()).unwrap();
//! assert_eq!(avg.inliers.len(), 10);
//! assert!((avg.pose.translation - g_cm.translation).norm() < 1e-12);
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
pub use detect::{detect_markers, detect_markers_with_camera, DetectorParams, MarkerDetection};
pub use dictionary::{Dictionary, BUILTIN_DICTIONARIES_JSON};
pub use error::MarkerError;
pub use pose::{
    detect_records, estimate_marker_pose, estimate_marker_pose_solutions, estimate_poses, marker_corners_in_marker,
    marker_records, MarkerPose, MarkerRecord,
};
pub use render::{draw_marker, marker_image};
