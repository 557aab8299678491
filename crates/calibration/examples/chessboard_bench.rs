//! Chessboard detection: how many boards, how accurate and how fast, on the real OpenCV sample
//! views (`tests/data/stereo_calib`, 640x480, 9x6) and on dim, soft-focus, noisy synthetic
//! views of a small 7x6 board (`tests/support/dim_board.rs`), plus blank views that must yield
//! nothing. `--dump DIR` writes every view as PNG with a `views.json` index (board size, truth)
//! for `bench/compare_chessboard.sh`, which times OpenCV on the same pixels.
//!
//! ```text
//! cargo run --release -p dissect-calibration --example chessboard_bench -- [--dim N] [--runs R] [--dump DIR]
//! ```

#[path = "../tests/support/dim_board.rs"]
mod dim_board;

use std::path::{Path, PathBuf};
use std::time::Instant;

use calibration::camera::{find_chessboard, BoardSize, ChessboardOptions};
use imaging::GrayImage;
use nalgebra::Vector2;

const IDS: [u32; 13] = [1, 2, 3, 4, 5, 6, 7, 8, 9, 11, 12, 13, 14];

struct View {
    name: String,
    set: &'static str,
    image: GrayImage,
    board: BoardSize,
    truth: Option<Vec<Vector2<f64>>>,
}

fn real_views() -> Vec<View> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/stereo_calib");
    let mut out = Vec::new();
    for side in ["left", "right"] {
        for id in IDS {
            let name = format!("{side}{id:02}");
            let image = imaging::read_gray(dir.join(format!("{name}.jpg"))).expect("sample view");
            out.push(View {
                name,
                set: "real_9x6",
                image,
                board: BoardSize::new(9, 6).expect("9x6"),
                truth: None,
            });
        }
    }
    out
}

fn dim_views(n: u64) -> Vec<View> {
    let mut out = Vec::new();
    for seed in 0..n {
        let v = dim_board::render(seed);
        out.push(View {
            name: format!("dim{seed:03}"),
            set: "dim_7x6",
            image: v.image,
            board: dim_board::board(),
            truth: v.truth,
        });
    }
    for seed in 0..n / 4 {
        let v = dim_board::render_blank(1000 + seed);
        out.push(View {
            name: format!("blank{seed:03}"),
            set: "blank",
            image: v.image,
            board: dim_board::board(),
            truth: None,
        });
    }
    out
}

fn arg(args: &[String], key: &str) -> Option<String> {
    args.iter()
        .position(|a| a == key)
        .and_then(|i| args.get(i + 1).cloned())
}

fn dump(dir: &Path, views: &[View]) {
    std::fs::create_dir_all(dir).expect("dump dir");
    let mut index = Vec::new();
    for v in views {
        let file = format!("{}.png", v.name);
        imaging::write_png(dir.join(&file), &v.image).expect("write view");
        index.push(serde_json::json!({
            "name": v.name,
            "set": v.set,
            "file": file,
            "cols": v.board.cols,
            "rows": v.board.rows,
            "truth": v.truth.as_ref().map(|t| t.iter().map(|p| [p.x, p.y]).collect::<Vec<_>>()),
        }));
    }
    std::fs::write(dir.join("views.json"), serde_json::to_string(&index).expect("json")).expect("write index");
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let n_dim: u64 = arg(&args, "--dim").and_then(|s| s.parse().ok()).unwrap_or(40);
    let runs: usize = arg(&args, "--runs").and_then(|s| s.parse().ok()).unwrap_or(1);
    let mut views = real_views();
    views.extend(dim_views(n_dim));
    if let Some(dir) = arg(&args, "--dump") {
        dump(Path::new(&dir), &views);
    }
    let opts = ChessboardOptions::default();
    println!("{:<10} {:>6} {:>9} {:>9}  result", "view", "set", "ms", "rms px");
    let mut sets: Vec<(&str, usize, usize, f64, Vec<f64>)> = Vec::new();
    for v in &views {
        let mut best = f64::INFINITY;
        let mut result = None;
        for _ in 0..runs.max(1) {
            let t = Instant::now();
            let r = find_chessboard(&v.image, v.board, &opts, &v.name);
            best = best.min(t.elapsed().as_secs_f64() * 1e3);
            result = Some(r);
        }
        let result = result.expect("at least one run");
        let rms = match (&result, &v.truth) {
            (Ok(found), Some(truth)) => dim_board::corner_rms(found, truth),
            _ => None,
        };
        let text = match &result {
            Ok(_) => rms.map_or("found".to_string(), |r| format!("found, rms {r:.3}")),
            Err(e) => format!("none ({e})"),
        };
        println!(
            "{:<10} {:>6} {:>9.2} {:>9}  {}",
            v.name,
            v.set,
            best,
            rms.map_or("-".into(), |r| format!("{r:.3}")),
            text
        );
        let entry = match sets.iter_mut().position(|s| s.0 == v.set) {
            Some(i) => &mut sets[i],
            None => {
                sets.push((v.set, 0, 0, 0.0, Vec::new()));
                sets.last_mut().expect("just pushed")
            }
        };
        entry.1 += 1;
        entry.2 += usize::from(result.is_ok());
        entry.3 += best;
        if let Some(r) = rms {
            entry.4.push(r);
        }
    }
    println!();
    for (set, n, found, ms, rms) in &sets {
        let within = rms.iter().filter(|r| **r < 0.3).count();
        let mean_rms = if rms.is_empty() {
            f64::NAN
        } else {
            rms.iter().sum::<f64>() / rms.len() as f64
        };
        println!(
            "ours {set}: found {found} of {n}, {within} within 0.3 px rms (mean rms {mean_rms:.3} px), {:.2} ms per view",
            ms / *n as f64
        );
    }
}
