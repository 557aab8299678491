//! Renders the `dissect bench render` world a given number of times, for profilers
//! (`valgrind --tool=callgrind`, `perf`) and per-stage timing: the world setup is the same in
//! every run, so the difference between two frame counts is the cost of the frames alone.
//!
//! `cargo run --release -p dissect-sim --example render_profile -- [rect|raw] [frames]`

use sim::scene::SceneKind;
use sim::world::{SimWorld, WorldOptions};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let raw = args.get(1).is_some_and(|m| m == "raw");
    let frames: usize = args.get(2).and_then(|n| n.parse().ok()).unwrap_or(1);
    let mut world = SimWorld::new(&WorldOptions::new(SceneKind::Liver, 1)).expect("world");
    if raw {
        world.camera.render_now(); // the raw maps, built once
    }
    let mut times = Vec::new();
    for _ in 0..frames {
        let start = std::time::Instant::now();
        std::hint::black_box(world.camera.render_with(raw));
        times.push(start.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    if let Some(median) = times.get(times.len() / 2) {
        println!("{} frames, median {median:.1} ms", times.len());
    }
}
