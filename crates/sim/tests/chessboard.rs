//! The rendered chessboard shows its corners where the true raw camera models put them: the
//! calibration crate's detector finds them there to a small fraction of a pixel.

use calibration::camera::{find_chessboard, BoardSize, ChessboardOptions as DetectorOptions};
use sim::camera::{RigOptions, StereoRig};
use sim::chessboard::{render_chessboard_views, ChessboardOptions};

/// Per corner, the distance from the detected corner to the nearest true one (px).
fn detection_errors(truth: &[[f64; 2]], found: &[nalgebra::Vector2<f64>]) -> Vec<f64> {
    found
        .iter()
        .map(|p| {
            truth
                .iter()
                .map(|t| ((p.x - t[0]).powi(2) + (p.y - t[1]).powi(2)).sqrt())
                .fold(f64::INFINITY, f64::min)
        })
        .collect()
}

fn check(width: usize, height: usize, seed: u64) -> (f64, f64, f64) {
    let rig = StereoRig::new(
        &RigOptions {
            width,
            height,
            ..RigOptions::default()
        },
        seed,
    );
    let options = ChessboardOptions {
        views: 6,
        ..ChessboardOptions::default()
    };
    let views = render_chessboard_views(&rig, &options, seed).unwrap();
    let board = BoardSize::new(9, 6).unwrap();
    let mut errors = Vec::new();
    let mut near_edge: f64 = f64::INFINITY;
    for (i, v) in views.iter().enumerate() {
        for (img, truth, side) in [
            (&v.left, &v.corners_left, "left"),
            (&v.right, &v.corners_right, "right"),
        ] {
            let found = find_chessboard(&img.to_gray(), board, &DetectorOptions::default(), side)
                .unwrap_or_else(|e| panic!("view {i} {side}: {e}"));
            assert_eq!(found.len(), 54);
            errors.extend(detection_errors(truth, &found));
            for t in truth {
                let d = t[0]
                    .min(t[1])
                    .min(width as f64 - 1.0 - t[0])
                    .min(height as f64 - 1.0 - t[1]);
                near_edge = near_edge.min(d / width as f64);
            }
        }
    }
    errors.sort_by(f64::total_cmp);
    let rms = (errors.iter().map(|e| e * e).sum::<f64>() / errors.len() as f64).sqrt();
    (rms, errors[errors.len() - 1], near_edge)
}

#[test]
fn detected_corners_are_the_true_corners() {
    for (w, h, seed) in [(640, 512, 1), (320, 256, 2)] {
        let (rms, max, near_edge) = check(w, h, seed);
        println!("{w}x{h}: corner error rms {rms:.4} px, max {max:.4} px, nearest corner to an edge {near_edge:.3} of the width");
        // measured: rms 0.067 px (640x512), 0.097 px (320x256); max 0.18 px
        assert!(rms < 0.12 && max < 0.3, "{w}x{h}: rms {rms} max {max}");
        // the corners reach towards the image edges, where distortion is strongest
        assert!(near_edge < 0.12, "{near_edge}");
    }
}
