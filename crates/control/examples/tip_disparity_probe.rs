//! What the point image can tell about the hook tip: on rendered simulator frames, runs SGM
//! and looks for the tip's own disparity with [`control::tip_disparity`] around the true tip
//! keypoint, given a prediction `--offset-px` off the truth (0.5 by default). Reports how often it finds
//! one, its error, and what the plain disparity at the tip pixel is (often the tissue behind).
//!
//! `cargo run -p dissect-control --example tip_disparity_probe -- --frames 10 --seed 1 [--offset-px 0.5]`

use control::{tip_disparity, DisparityProbe};
use stereo::{compute_disparity, Disparity, SgmParams};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut frames = 10u64;
    let mut seed = 1u64;
    let mut offset_px = 0.5f64;
    let mut args = std::env::args().skip(1);
    while let Some(arg) = args.next() {
        let v = args.next().ok_or(format!("{arg} needs a value"))?;
        match arg.as_str() {
            "--frames" => frames = v.parse()?,
            "--seed" => seed = v.parse()?,
            "--offset-px" => offset_px = v.parse()?,
            other => return Err(format!("unknown argument {other} (--frames N --seed S --offset-px D)").into()),
        }
    }
    let probe = DisparityProbe::default();
    let (mut found, mut seen, mut at_tip_valid) = (0, 0, 0);
    let mut errors = Vec::new();
    let mut at_tip_errors = Vec::new();
    for k in 0..frames {
        let mut world = sim::world::SimWorld::new(&sim::world::WorldOptions::new(
            sim::scene::SceneKind::Liver,
            seed.wrapping_mul(1000).wrapping_add(k),
        ))?;
        let frame = world.camera.render_with(false);
        let rig = world.camera.rig();
        let Some(kp) = frame.keypoints.iter().find(|kp| kp.instrument == "PCH") else {
            continue;
        };
        if !kp.visible[0] {
            continue;
        }
        seen += 1;
        let px = kp.uv[0];
        let z = kp.xyz_c[0][2];
        let true_d = rig.rectified.fx * rig.baseline_m / z;
        let disp = compute_disparity(
            &frame.left_rect.to_gray(),
            &frame.right_rect.to_gray(),
            &SgmParams::default(),
        )?;
        let d = tip_disparity(&disp, px, true_d + offset_px, &probe);
        if let Some(d) = d {
            found += 1;
            errors.push(d - true_d);
        }
        let at = value_at(&disp, px);
        if let Some(a) = at {
            at_tip_valid += 1;
            at_tip_errors.push(a - true_d);
        }
        println!(
            "frame {k}: tip at ({:.1}, {:.1}) px, z {:.1} mm, true disparity {true_d:.2} px; probe {}; SGM at the tip pixel {}",
            px[0],
            px[1],
            z * 1e3,
            d.map_or("none".into(), |d| format!("{d:.2} ({:+.2})", d - true_d)),
            at.map_or("invalid".into(), |a| format!("{a:.2} ({:+.2})", a - true_d)),
        );
    }
    let mean_abs = |e: &[f64]| e.iter().map(|v| v.abs()).sum::<f64>() / e.len().max(1) as f64;
    println!(
        "tip visible in {seen} frames: probe found a disparity in {found} (mean |error| {:.2} px); \
         SGM valid at the tip pixel in {at_tip_valid} (mean |error| {:.2} px, mean {:+.2} px)",
        mean_abs(&errors),
        mean_abs(&at_tip_errors),
        at_tip_errors.iter().sum::<f64>() / at_tip_errors.len().max(1) as f64
    );
    Ok(())
}

fn value_at(disp: &Disparity, px: [f64; 2]) -> Option<f64> {
    let (u, v) = (px[0].round(), px[1].round());
    if u < 0.0 || v < 0.0 {
        return None;
    }
    disp.get(u as usize, v as usize)
        .map(f64::from)
        .filter(|d| d.is_finite())
}
