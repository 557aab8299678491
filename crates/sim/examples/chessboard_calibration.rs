//! Times what `app::endoscope::calibrate_sim_endoscope` does (render the chessboard views,
//! detect, fit the stereo calibration) without the app crate's model dependencies:
//! `cargo run --release -p dissect-sim --example chessboard_calibration [WIDTH HEIGHT SEED]`.

use std::time::Instant;

use calibration::camera::{calibrate_stereo, BoardSize, StereoOptions, Views};
use sim::camera::{RigOptions, StereoRig};
use sim::chessboard::{render_chessboard_views, ChessboardOptions};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let arg = |i: usize, default: u64| args.get(i).and_then(|a| a.parse().ok()).unwrap_or(default);
    let (width, height, seed) = (arg(0, 640) as usize, arg(1, 512) as usize, arg(2, 1));
    let rig = StereoRig::new(
        &RigOptions {
            width,
            height,
            ..RigOptions::default()
        },
        seed,
    );
    let options = ChessboardOptions::default();
    let start = Instant::now();
    let views = render_chessboard_views(&rig, &options, seed)?;
    let render_s = start.elapsed().as_secs_f64();
    let start = Instant::now();
    let left: Vec<_> = views.iter().map(|v| v.left.to_gray()).collect();
    let right: Vec<_> = views.iter().map(|v| v.right.to_gray()).collect();
    let board = BoardSize::new(options.cols, options.rows)?;
    let cal = calibrate_stereo(
        Views::Images(&left),
        Views::Images(&right),
        board,
        options.square_m,
        &StereoOptions::default(),
    )?;
    let fit_s = start.elapsed().as_secs_f64();
    println!(
        "{width}x{height} rig {seed}, {} views: render {render_s:.2} s, detect + fit {fit_s:.2} s, total {:.2} s; \
         {} pairs used, rms {:.3} px, fx {:.2} (true {:.2}), baseline {:.5} m (true {:.5})",
        views.len(),
        render_s + fit_s,
        cal.pairs_used.len(),
        cal.rms_stereo_px,
        cal.left.fx,
        rig.left.intrinsics.fx,
        cal.baseline_m(),
        rig.baseline_m
    );
    Ok(())
}
