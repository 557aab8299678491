//! The planned boundary against the simulator's true boundary, per scene and seed: SGM on the
//! rendered pair, the TRUE tissue labels (perception is measured elsewhere), and the planner
//! from SGM's disparity alone and with the rectified pair. The baseline is `dissect run`'s
//! stereo figure today: the paper's 10x10 window mean at the TRUE boundary pixels.
//!
//! `cargo run --release -p dissect-planning --example boundary_error [-- SEEDS]` (default 10)

#[path = "../tests/common/mod.rs"]
mod common;

use std::time::Instant;

use planning::{extract_boundary_refined, BoundaryParams, RectifiedPair};
use sim::scene::SceneKind;

fn main() {
    let seeds: u64 = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(10);
    let params = BoundaryParams::default();
    println!(
        "spacing {} mm, window {} px; errors are distances (mm) to the true boundary line in C",
        params.spacing_m * 1e3,
        params.window_px
    );
    println!(
        "| scene | seed | SGM bad/missing | baseline mean / max | SGM only: goals, mean / max | with pair: goals, mean / max | coverage | min conf | rejected of edge points (sparse, residual, isolated, off-surface; depth jump) | plan ms (SGM only / pair) |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|");
    for kind in [SceneKind::Liver, SceneKind::Chicken] {
        let mut sums = [0.0f64; 3];
        let mut worst = [0.0f64; 3];
        let mut passing = 0;
        for seed in 1..=seeds {
            let case = common::case(kind, seed);
            let (b_mean, b_max) = common::baseline(&case);
            let pair = RectifiedPair {
                left: &case.left,
                right: &case.right,
            };
            let plan = |pair: Option<RectifiedPair<'_>>| {
                let start = Instant::now();
                let path = extract_boundary_refined(
                    &case.labels,
                    common::TISSUES,
                    &case.disparity,
                    &case.camera,
                    pair,
                    &params,
                )
                .expect("a boundary path");
                (path, start.elapsed().as_secs_f64() * 1e3)
            };
            let (plain, plain_ms) = plan(None);
            let (path, ms) = plan(Some(pair));
            let p = common::score(&case, &plain, params.spacing_m);
            let s = common::score(&case, &path, params.spacing_m);
            let r = path.rejected;
            let min_conf = path.points.iter().map(|p| p.confidence).fold(1.0, f64::min);
            println!(
                "| {} | {seed} | {:.1} % | {b_mean:.2} / {b_max:.2} | {}, {:.3} / {:.3} | {}, {:.3} / {:.3} | {:.0} % | {min_conf:.2} | {} of {}: {}, {}, {}, {}; {} | {plain_ms:.0} / {ms:.0} |",
                kind.name(),
                case.bad_or_missing * 100.0,
                p.points,
                p.mean_mm,
                p.max_mm,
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
            for (k, (mean, max)) in [(b_mean, b_max), (p.mean_mm, p.max_mm), (s.mean_mm, s.max_mm)]
                .into_iter()
                .enumerate()
            {
                sums[k] += mean;
                worst[k] = worst[k].max(max);
            }
            passing += (s.mean_mm <= 0.5 && s.max_mm <= 2.0) as usize;
        }
        let n = seeds.max(1) as f64;
        println!(
            "| {} | all | | {:.2} / {:.2} | {:.3} / {:.3} | {:.3} / {:.3} (mean of means / worst); {passing} of {seeds} meet mean <= 0.5, max <= 2 | | | | |",
            kind.name(),
            sums[0] / n,
            worst[0],
            sums[1] / n,
            worst[1],
            sums[2] / n,
            worst[2],
        );
    }
}
