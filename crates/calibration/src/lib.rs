//! Calibration for dissect:
//! - [`arm`]: the dVRK arms from fiducial-marker observations, fitting the seed paper's PoE
//!   model (twists plus a linear map of each joint reading) by nonlinear least squares, its
//!   evaluation against the nominal model, and the helper-frame chain to the camera;
//! - [`camera`]: chessboard detection, camera and stereo calibration (lengths in metres), and
//!   from a stereo calibration to the rectified geometry ([`camera::StereoCalibration::rectified`];
//!   the rectification itself is `stereo::rectify`, the camera model `geometry::CameraModel`);
//! - [`aruco`]: ArUco marker detection, marker pose and pose averaging over frames.
//!
//! ```
//! use calibration::arm::{fit::{fit_arm, FitOptions}, evaluate::evaluate, simulate::{simulate_sweeps, SweepSettings}};
//! use kinematics::ArmKind;
//!
//! // A small ECM data set: 4 sweeps of 60 stops and 40 held-out motions.
//! let mut settings = SweepSettings::new(ArmKind::Ecm, 3);
//! settings.samples = 240;
//! settings.heldout = 40;
//! let data = simulate_sweeps(&settings);
//! let report = fit_arm(&data, &FitOptions::default()).unwrap();
//! let table = evaluate(&data, &report).unwrap();
//! assert!(table.calibrated.mean_mm.iter().all(|e| *e < 1.0));
//! assert!(table.nominal.mean_mm.iter().sum::<f64>() > table.calibrated.mean_mm.iter().sum::<f64>());
//! ```

pub mod arm;
pub mod aruco;
pub mod camera;
mod error;

pub use error::CalibrationError;
