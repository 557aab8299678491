//! Times the shipped model's `predict` on images chosen to make its decoding and instrument
//! stage work hardest (uniform tissue and instrument colours, saturated noise, fine
//! checkerboards and stripes, many small grey blobs), at 640x512, 1280x960 and 1920x1080, and
//! on any photos or simulator frames named on the command line (each resized to the three
//! sizes). Per image and stage: median and max over the runs, and how many instrument
//! candidates the whole-image network's decoding handed to the instrument stage.
//! With `--dump FILE`, each named image's prediction at its own size is written to FILE, one
//! line per image with every number in full (to compare two builds' predictions bit for bit);
//! with `--only-dump` nothing is timed.
//! `cargo run -p dissect-perception --example worst_case_time [-- --runs N] [--dump FILE] [IMAGE.png|jpg ...]`

use std::time::Instant;

use imaging::RgbImage;
use perception::model::{Predictor, RgbView};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const SIZES: [[usize; 2]; 3] = [[640, 512], [1280, 960], [1920, 1080]];

/// A procedural image of `w x h`: `f(u, v)` per pixel.
fn paint(w: usize, h: usize, mut f: impl FnMut(usize, usize) -> [u8; 3]) -> Vec<u8> {
    let mut out = Vec::with_capacity(w * h * 3);
    for v in 0..h {
        for u in 0..w {
            out.extend_from_slice(&f(u, v));
        }
    }
    out
}

fn adversarial(name: &str, w: usize, h: usize) -> Vec<u8> {
    // Features scale with the image so that each size shows the same scene.
    let s = w as f64 / 640.0;
    let liver = [150, 45, 40];
    let grey = [150, 150, 155];
    match name {
        "liver-red" => paint(w, h, |_, _| liver),
        "gallbladder-green" => paint(w, h, |_, _| [95, 125, 45]),
        "instrument-grey" => paint(w, h, |_, _| grey),
        "metal-bright" => paint(w, h, |_, _| [215, 215, 220]),
        "saturated-noise" => {
            let mut rng = ChaCha8Rng::seed_from_u64(1);
            paint(w, h, |_, _| {
                std::array::from_fn(|_| if rng.random::<bool>() { 255 } else { 0 })
            })
        }
        "grey-noise" => {
            let mut rng = ChaCha8Rng::seed_from_u64(2);
            paint(w, h, |_, _| {
                let g = rng.random_range(60..230);
                [g, g, g + 5]
            })
        }
        "checker-4px" => {
            let cell = (4.0 * s).max(1.0) as usize;
            paint(w, h, |u, v| if (u / cell + v / cell) % 2 == 0 { grey } else { liver })
        }
        "checker-16px" => {
            let cell = (16.0 * s).max(1.0) as usize;
            paint(w, h, |u, v| if (u / cell + v / cell) % 2 == 0 { grey } else { liver })
        }
        "stripes-8px" => {
            let cell = (8.0 * s).max(1.0) as usize;
            paint(w, h, |u, _| if (u / cell) % 2 == 0 { grey } else { [40, 30, 30] })
        }
        "grey-blobs" => {
            // 120 grey disks of radius 10-20 px (at 640 wide) on liver.
            let mut rng = ChaCha8Rng::seed_from_u64(3);
            let disks: Vec<(f64, f64, f64)> = (0..120)
                .map(|_| {
                    (
                        rng.random_range(0.0..w as f64),
                        rng.random_range(0.0..h as f64),
                        rng.random_range(10.0..20.0) * s,
                    )
                })
                .collect();
            paint(w, h, |u, v| {
                let inside = disks.iter().any(|&(x, y, r)| {
                    let (dx, dy) = (u as f64 - x, v as f64 - y);
                    dx * dx + dy * dy <= r * r
                });
                if inside {
                    grey
                } else {
                    liver
                }
            })
        }
        _ => unreachable!("{name}"),
    }
}

const NAMES: [&str; 10] = [
    "liver-red",
    "gallbladder-green",
    "instrument-grey",
    "metal-bright",
    "saturated-noise",
    "grey-noise",
    "checker-4px",
    "checker-16px",
    "stripes-8px",
    "grey-blobs",
];

fn median_max(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(f64::total_cmp);
    (v[v.len() / 2], v[v.len() - 1])
}

fn time(predictor: &Predictor, label: &str, rgb: &[u8], [w, h]: [usize; 2], runs: usize) {
    let view = RgbView::new(w, h, rgb).expect("image size");
    let small = perception::model::resize_rgb(view, predictor.config.input_size);
    let candidates = predictor.first_look(&small, view).instruments.len();
    let mut stages: [Vec<f64>; 5] = Default::default();
    let mut found = 0;
    for _ in 0..runs {
        let start = Instant::now();
        let p = predictor.predict(view);
        let total = start.elapsed().as_secs_f64() * 1e3;
        found = p.instruments.len();
        let t = p.times;
        for (s, x) in stages
            .iter_mut()
            .zip([t.prepare_ms, t.network_ms, t.decode_ms, t.instruments_ms, total])
        {
            s.push(x);
        }
    }
    let cols: Vec<String> = stages
        .into_iter()
        .map(|s| {
            let (m, x) = median_max(s);
            format!("{m:6.1} {x:6.1}")
        })
        .collect();
    println!(
        "{label:<22} {w:>4}x{h:<4} {:>4} {:>4}  {}",
        candidates,
        found,
        cols.join("  ")
    );
}

fn main() {
    let mut runs = 5;
    let mut files = Vec::new();
    let mut dump = None;
    let mut only_dump = false;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        if a == "--dump" {
            dump = args.next();
        } else if a == "--only-dump" {
            only_dump = true;
        } else if a == "--runs" {
            runs = args.next().and_then(|n| n.parse().ok()).expect("--runs N");
        } else {
            files.push(a);
        }
    }
    let predictor = Predictor::shipped().expect("the shipped model loads");
    if let Some(out) = dump {
        let mut text = String::new();
        // How many candidates the images have without the bound.
        let mut unbounded = Predictor::shipped().expect("the shipped model loads");
        unbounded.options.max_instruments = usize::MAX;
        let mut most = 0;
        for path in &files {
            let image = imaging::read_rgb(path).expect("a readable image");
            let small = perception::model::resize_rgb(image.view(), predictor.config.input_size);
            most = most.max(unbounded.first_look(&small, image.view()).instruments.len());
            let p = predictor.predict(image.view());
            let tissues: Vec<String> = p
                .masks
                .tissues
                .iter()
                .map(|t| format!("{} {} {:?} {:?}", t.class as usize, t.area, t.bbox, t.score))
                .collect();
            let instruments: Vec<String> = p
                .instruments
                .iter()
                .map(|i| {
                    let mask: usize = i.mask.iter().enumerate().filter(|(_, &m)| m).map(|(k, _)| k).sum();
                    format!(
                        "{} {} {:?} {:?} {:?} {:?} {}",
                        i.class as usize,
                        i.area,
                        i.bbox,
                        i.score,
                        i.presence,
                        i.points.to_coco(),
                        mask
                    )
                })
                .collect();
            let classes: u64 = p
                .masks
                .classes
                .iter()
                .enumerate()
                .map(|(k, &c)| (k as u64 + 1) * c as u64)
                .sum();
            text += &format!(
                "{path} classes {classes} tissues [{}] instruments [{}]\n",
                tissues.join("; "),
                instruments.join("; ")
            );
        }
        std::fs::write(&out, text).expect("writing the dump");
        println!(
            "{} images: at most {most} instrument candidates without the bound",
            files.len()
        );
        if only_dump {
            return;
        }
    }
    println!("options: {:?}", predictor.options);
    println!("runs per image: {runs}; ms per stage, median and max; cand = candidates given to the instrument stage, inst = instruments returned");
    println!(
        "{:<22} {:<9} {:>4} {:>4}  {:>13}  {:>13}  {:>13}  {:>13}  {:>13}",
        "image", "size", "cand", "inst", "prepare", "network", "decode", "instruments", "total"
    );
    for path in &files {
        let image = imaging::read_rgb(path).expect("a readable image");
        let label = std::path::Path::new(path)
            .file_name()
            .map_or(path.clone(), |n| n.to_string_lossy().into_owned());
        for [w, h] in SIZES {
            let resized: RgbImage = if [image.width(), image.height()] == [w, h] {
                image.clone()
            } else {
                image.view().resize_area(w, h).expect("resize")
            };
            time(&predictor, &label, resized.data(), [w, h], runs);
        }
    }
    for name in NAMES {
        for [w, h] in SIZES {
            time(&predictor, name, &adversarial(name, w, h), [w, h], runs);
        }
    }
}
