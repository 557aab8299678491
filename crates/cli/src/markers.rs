//! `dissect markers detect`.

use std::path::PathBuf;

use anyhow::{bail, Result};
use calibration::aruco::{detect_records, DetectorParams, Dictionary, MarkerCamera};
use clap::Subcommand;

#[derive(Subcommand, Debug)]
pub enum MarkersCommand {
    /// Detect ArUco markers (and their poses, given the camera and the marker side).
    ///
    /// Prints `[{"id","corners":[[x,y] x4, clockwise from top-left],"pose":{"position","rotation"}}]`.
    Detect {
        #[arg(long)]
        image: PathBuf,
        /// DICT_4X4_50, DICT_5X5_250, DICT_6X6_250 or DICT_APRILTAG_36h11.
        #[arg(long)]
        dict: String,
        /// OpenCV FileStorage YAML with camera_matrix and distortion_coefficients.
        #[arg(long, requires = "marker_length")]
        camera: Option<PathBuf>,
        /// Marker side length; the pose's position comes out in the same unit.
        #[arg(long, requires = "camera")]
        marker_length: Option<f64>,
        /// Print JSON (the default text lists id and corners).
        #[arg(long)]
        json: bool,
    },
}

pub fn run(cmd: MarkersCommand) -> Result<()> {
    match cmd {
        MarkersCommand::Detect {
            image,
            dict,
            camera,
            marker_length,
            json,
        } => {
            let dictionary = Dictionary::builtin(&dict)?;
            let gray = imaging::read_gray(&image)?;
            let camera = match camera {
                Some(path) => Some(MarkerCamera::from_opencv_yaml_file(&path)?),
                None => None,
            };
            if let Some(l) = marker_length {
                if !(l.is_finite() && l > 0.0) {
                    bail!("--marker-length: {l} must be a positive number");
                }
            }
            let with_pose = camera.as_ref().zip(marker_length);
            let records = detect_records(&gray, &dictionary, &DetectorParams::default(), with_pose)?;
            if json {
                println!("{}", serde_json::to_string(&records)?);
            } else {
                for r in &records {
                    println!("id {:4}  corners {:?}", r.id, r.corners);
                }
                eprintln!("{} markers of {dict} in {}", records.len(), image.display());
            }
            Ok(())
        }
    }
}
