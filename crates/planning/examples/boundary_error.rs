//! The planned boundary against the simulator's true boundary, per scene and seed: SGM on the
//! rendered pair, the TRUE tissue labels (perception is measured elsewhere), and the planner.
//!
//! `cargo run --release -p dissect-planning --example boundary_error [-- SEEDS]`

#[path = "../tests/common/mod.rs"]
mod common;

use std::time::Instant;

use planning::{extract_boundary, extract_boundary_refined, BoundaryParams, RectifiedPair};
use sim::scene::SceneKind;

fn main() {
    let seeds: u64 = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(10);
    let refined = std::env::args().nth(2).as_deref() == Some("refined");
    let params = BoundaryParams::default();
    println!(
        "spacing {} mm, window {} px; errors are distances to the true boundary line in C",
        params.spacing_m * 1e3,
        params.window_px
    );
    println!(
        "| scene | seed | SGM bad/missing | baseline mean / max mm | goals | planned mean / max mm | coverage | min conf | rejected (sparse, residual, isolated, off-surface, depth jump) | plan ms |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|");
    for kind in [SceneKind::Liver, SceneKind::Chicken] {
        let (mut means, mut worst) = (Vec::new(), 0.0f64);
        for seed in 1..=seeds {
            let case = common::case(kind, seed);
            let (b_mean, b_max) = common::baseline(&case);
            let start = Instant::now();
            let pair = RectifiedPair {
                left: &case.left,
                right: &case.right,
            };
            let path = if refined {
                extract_boundary_refined(
                    &case.labels,
                    common::TISSUES,
                    &case.disparity,
                    &case.camera,
                    Some(pair),
                    &params,
                )
            } else {
                extract_boundary(&case.labels, common::TISSUES, &case.disparity, &case.camera, &params)
            }
            .expect("a boundary path");
            let ms = start.elapsed().as_secs_f64() * 1e3;
            let s = common::score(&case, &path, params.spacing_m);
            let r = path.rejected;
            let min_conf = path.points.iter().map(|p| p.confidence).fold(1.0, f64::min);
            println!(
                "| {} | {seed} | {:.1} % | {b_mean:.2} / {b_max:.2} | {} | {:.3} / {:.3} | {:.0} % | {min_conf:.2} | {} of {}: {}, {}, {}, {}, {} | {ms:.1} |",
                kind.name(),
                case.bad_or_missing * 100.0,
                s.points,
                s.mean_mm,
                s.max_mm,
                s.coverage * 100.0,
                r.sparse_window + r.window_residual + r.isolated + r.off_surface,
                path.edge_points,
                r.sparse_window,
                r.window_residual,
                r.isolated,
                r.off_surface,
                r.depth_jump,
            );
            means.push(s.mean_mm);
            worst = worst.max(s.max_mm);
        }
        println!(
            "| {} | all | | | | {:.3} (mean of means) / {worst:.3} | | | | |",
            kind.name(),
            means.iter().sum::<f64>() / means.len().max(1) as f64
        );
    }
}
