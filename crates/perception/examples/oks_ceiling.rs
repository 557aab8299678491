//! What keypoint AP a detector would score whose keypoints were the ground truth's plus
//! Gaussian pixel noise: how much of the keypoint target is reachable at a given OKS sigma.
//!
//! Every instrument of the ground truth becomes one detection (score 1, its own box), each of
//! its keypoints moved by noise of the given standard deviation per axis (pixels, seeded), and
//! the detections are scored with this crate's evaluator (pycocotools' numbers).
//!
//! ```text
//! cargo run --release -p dissect-perception --example oks_ceiling -- GT.json [--sigma 0.025] [--seed 1]
//! ```

use perception::coco::{evaluate_summary, CocoDataset, Detection, EvalParams, IouType, Keypoint};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};

/// Per-axis noise, pixels.
const NOISE_PX: [f64; 7] = [0.0, 0.25, 0.5, 1.0, 1.5, 2.0, 3.0];

fn main() -> Result<(), Box<dyn std::error::Error>> {
    const USAGE: &str = "usage: oks_ceiling GT.json [--sigma S] [--seed N]";
    let args: Vec<String> = std::env::args().skip(1).collect();
    let path = args.first().filter(|a| !a.starts_with("--")).ok_or(USAGE)?;
    // Flags in pairs after the path; one it does not know (a typo such as `--sigmas`) is an
    // error, not silently the default.
    let mut flags = std::collections::HashMap::new();
    for pair in args[1..].chunks(2) {
        match pair {
            [flag, value] if flag == "--sigma" || flag == "--seed" => {
                flags.insert(flag.as_str(), value.as_str());
            }
            [flag, _] => return Err(format!("unknown flag {flag:?}; {USAGE}").into()),
            [flag] => return Err(format!("{flag:?} needs a value; {USAGE}").into()),
            _ => unreachable!("chunks of two"),
        }
    }
    let value = |flag: &str| flags.get(flag).copied();
    let sigma: f64 = match value("--sigma") {
        Some(s) => s.parse().map_err(|_| format!("--sigma: {s:?} is not a number"))?,
        None => perception::coco::DEFAULT_KEYPOINT_SIGMA,
    };
    let seed: u64 = match value("--seed") {
        Some(s) => s.parse().map_err(|_| format!("--seed: {s:?} is not a whole number"))?,
        None => 1,
    };
    let gt = CocoDataset::read(path)?;
    let with_keypoints: Vec<i64> = gt
        .categories
        .iter()
        .filter(|c| !c.keypoints.is_empty())
        .map(|c| c.id)
        .collect();
    let keypoint_count = gt.categories.iter().map(|c| c.keypoints.len()).max().unwrap_or(0);
    let params = EvalParams::new(IouType::Keypoints).with_keypoint_sigmas(vec![sigma; keypoint_count]);
    println!("{path}: keypoint AP of the ground truth plus per-axis noise, OKS sigma {sigma}");
    println!("| noise (px) | keypoint AP | per category |\n|---|---|---|");
    for noise_px in NOISE_PX {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let normal = Normal::new(0.0, noise_px.max(f64::MIN_POSITIVE))?;
        let detections: Vec<Detection> = gt
            .annotations
            .iter()
            .filter(|a| with_keypoints.contains(&a.category_id))
            .filter_map(|a| {
                let keypoints = a.keypoints.as_ref()?;
                Some(Detection {
                    image_id: a.image_id,
                    category_id: a.category_id,
                    score: 1.0,
                    bbox: a.bbox,
                    segmentation: None,
                    keypoints: Some(
                        keypoints
                            .iter()
                            .map(|k| Keypoint {
                                x: k.x + normal.sample(&mut rng),
                                y: k.y + normal.sample(&mut rng),
                                v: 1.0,
                            })
                            .collect(),
                    ),
                })
            })
            .collect();
        let summary = evaluate_summary(&gt, &detections, &params)?;
        let per_category: Vec<String> = summary
            .per_category
            .iter()
            .map(|c| format!("{} {:.3}", c.name, c.ap))
            .collect();
        println!(
            "| {noise_px} | {:.3} | {} |",
            summary.values()[0],
            per_category.join(", ")
        );
    }
    Ok(())
}
