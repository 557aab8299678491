//! Times COCO evaluation of 5,000 detections on 500 images, per IoU type.
//!
//! The data set is synthetic and deterministic (a fixed seed): 640x480 frames with tissue
//! blobs (polygons) and instruments (box, five keypoints, polygon), detections with jitter,
//! misses, false positives and compressed-RLE masks.
//!
//! ```text
//! cargo run --release -p dissect-perception --example coco_eval_bench [-- --write DIR]
//! ```
//! With `--write DIR` it also writes `gt.json`, `dt.json` and `dt_keypoints.json` there, for
//! `scripts/make_coco_fixtures.py --bench DIR` to time pycocotools on the same data.

use std::time::Instant;

use perception::coco::{
    detections_to_json, evaluate, parse_detections, polygon, Annotation, Category, CocoDataset, Detection, EvalParams,
    Image, IouType, Keypoint, Segmentation,
};

const IMAGES: usize = 500;
const DETECTIONS_PER_IMAGE: usize = 10;
const WIDTH: u32 = 640;
const HEIGHT: u32 = 480;
const TISSUES: [&str; 4] = ["chicken_meat", "chicken_skin", "pig_liver", "pig_gallbladder"];
const INSTRUMENTS: [&str; 3] = ["LND", "FBF", "PCH"];
const KEYPOINTS: [&str; 5] = ["TipLeft", "TipRight", "TipCenter", "Edge", "Head"];

/// SplitMix64: enough randomness for test data, and the same numbers on every machine.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
}

/// A star-shaped polygon of radius about `r` somewhere on the frame.
fn blob(rng: &mut Rng, r: f64) -> Vec<f64> {
    let (cx, cy) = (rng.uniform(0.0, WIDTH as f64), rng.uniform(0.0, HEIGHT as f64));
    let n = 8 + rng.below(12);
    let mut angles: Vec<f64> = (0..n).map(|_| rng.uniform(0.0, std::f64::consts::TAU)).collect();
    angles.sort_by(f64::total_cmp);
    angles
        .iter()
        .flat_map(|a| {
            let rr = r * rng.uniform(0.6, 1.2);
            [cx + rr * a.cos(), cy + rr * a.sin()]
        })
        .collect()
}

fn jitter(rng: &mut Rng, xy: &[f64], s: f64) -> Vec<f64> {
    xy.iter().map(|v| v + rng.uniform(-s, s)).collect()
}

fn mask_detection(rng: &mut Rng, image_id: i64, category_id: i64, poly: &[f64], score: f64) -> Detection {
    let rle = polygon::polygon_to_rle(poly, HEIGHT, WIDTH).expect("valid size");
    Detection {
        image_id,
        category_id,
        score: (score + rng.uniform(-0.1, 0.1)).clamp(0.01, 1.0),
        bbox: Some(rle.bbox()),
        segmentation: Some(Segmentation::Rle { rle, compressed: true }),
        keypoints: None,
    }
}

fn build() -> (CocoDataset, Vec<Detection>, Vec<Detection>) {
    let mut rng = Rng(2024);
    let mut gt = CocoDataset::default();
    for (i, name) in TISSUES.iter().chain(&INSTRUMENTS).enumerate() {
        let is_instrument = i >= TISSUES.len();
        gt.categories.push(Category {
            id: i as i64 + 1,
            name: name.to_string(),
            supercategory: Some(if is_instrument { "instrument" } else { "tissue" }.into()),
            keypoints: if is_instrument {
                KEYPOINTS.iter().map(|k| k.to_string()).collect()
            } else {
                Vec::new()
            },
            skeleton: if is_instrument {
                vec![[1, 3], [2, 3], [3, 4], [4, 5]]
            } else {
                Vec::new()
            },
        });
    }
    let (mut dets, mut kpt_dets) = (Vec::new(), Vec::new());
    let mut next_id = 1;
    for i in 0..IMAGES {
        let image_id = i as i64 + 1;
        gt.images.push(Image {
            id: image_id,
            width: WIDTH,
            height: HEIGHT,
            file_name: Some(format!("frame_{i:05}.png")),
        });
        let mut image_dets = Vec::new();
        for _ in 0..3 {
            let category_id = 1 + rng.below(TISSUES.len()) as i64;
            let r = [15.0, 40.0, 90.0, 150.0][rng.below(4)];
            let poly = blob(&mut rng, r);
            let rle = polygon::polygon_to_rle(&poly, HEIGHT, WIDTH).expect("valid size");
            gt.annotations.push(Annotation {
                id: next_id,
                image_id,
                category_id,
                bbox: Some(rle.bbox()),
                area: rle.area() as f64,
                iscrowd: false,
                segmentation: Some(Segmentation::Polygons(vec![poly.clone()])),
                keypoints: None,
                num_keypoints: None,
            });
            next_id += 1;
            for _ in 0..2 {
                let p = jitter(&mut rng, &poly, r * 0.1);
                image_dets.push(mask_detection(&mut rng, image_id, category_id, &p, 0.7));
            }
        }
        for _ in 0..2 {
            let category_id = 1 + (TISSUES.len() + rng.below(INSTRUMENTS.len())) as i64;
            let (w, h) = (rng.uniform(40.0, 200.0), rng.uniform(30.0, 150.0));
            let (x, y) = (rng.uniform(0.0, WIDTH as f64 - w), rng.uniform(0.0, HEIGHT as f64 - h));
            let kpts: Vec<Keypoint> = (0..5)
                .map(|_| Keypoint {
                    x: x + rng.uniform(0.0, w),
                    y: y + rng.uniform(0.0, h),
                    v: [0.0, 1.0, 2.0, 2.0][rng.below(4)],
                })
                .collect();
            let poly = vec![x, y + h / 2.0, x + w / 2.0, y, x + w, y + h / 2.0, x + w / 2.0, y + h];
            gt.annotations.push(Annotation {
                id: next_id,
                image_id,
                category_id,
                bbox: Some([x, y, w, h]),
                area: w * h * 0.6,
                iscrowd: false,
                segmentation: Some(Segmentation::Polygons(vec![poly.clone()])),
                num_keypoints: Some(kpts.iter().filter(|k| k.v > 0.0).count() as u32),
                keypoints: Some(kpts.clone()),
            });
            next_id += 1;
            let p = jitter(&mut rng, &poly, 5.0);
            let mut d = mask_detection(&mut rng, image_id, category_id, &p, 0.8);
            d.keypoints = Some(
                kpts.iter()
                    .map(|k| Keypoint {
                        x: k.x + rng.uniform(-4.0, 4.0),
                        y: k.y + rng.uniform(-4.0, 4.0),
                        v: 1.0,
                    })
                    .collect(),
            );
            image_dets.push(d.clone());
            // Keypoint-only result file: five candidates per instrument, one of them close.
            for c in 0..5 {
                let s = if c == 0 { 3.0 } else { 30.0 };
                kpt_dets.push(Detection {
                    image_id,
                    category_id,
                    score: rng.uniform(0.05, 1.0),
                    bbox: d.bbox.map(|b| {
                        let j = jitter(&mut rng, &b, s);
                        [j[0], j[1], j[2].abs(), j[3].abs()]
                    }),
                    segmentation: None,
                    keypoints: Some(
                        kpts.iter()
                            .map(|k| Keypoint {
                                x: k.x + rng.uniform(-s, s),
                                y: k.y + rng.uniform(-s, s),
                                v: 1.0,
                            })
                            .collect(),
                    ),
                });
            }
        }
        // False positives up to ten detections per image.
        while image_dets.len() < DETECTIONS_PER_IMAGE {
            let category_id = 1 + rng.below(TISSUES.len()) as i64;
            let p = blob(&mut rng, 30.0);
            image_dets.push(mask_detection(&mut rng, image_id, category_id, &p, 0.3));
        }
        dets.extend(image_dets);
    }
    (gt, dets, kpt_dets)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let write_dir = args.iter().position(|a| a == "--write").and_then(|i| args.get(i + 1));

    let (gt, dets, kpt_dets) = build();
    let gt_text = gt.to_json().to_string();
    let dt_text = detections_to_json(&dets).to_string();
    let kpt_text = detections_to_json(&kpt_dets).to_string();
    if let Some(dir) = write_dir {
        std::fs::create_dir_all(dir)?;
        std::fs::write(format!("{dir}/gt.json"), &gt_text)?;
        std::fs::write(format!("{dir}/dt.json"), &dt_text)?;
        std::fs::write(format!("{dir}/dt_keypoints.json"), &kpt_text)?;
    }
    println!(
        "{} images, {} annotations, {} detections ({} keypoint detections), {} threads",
        gt.images.len(),
        gt.annotations.len(),
        dets.len(),
        kpt_dets.len(),
        rayon::current_num_threads()
    );

    let t = Instant::now();
    let gt = CocoDataset::from_json_str(&gt_text, "gt")?;
    let dets = parse_detections(&dt_text, "dt", &gt)?;
    let kpt_dets = parse_detections(&kpt_text, "dt_keypoints", &gt)?;
    println!("read + validate JSON: {:.3} s", t.elapsed().as_secs_f64());

    for iou_type in [IouType::Bbox, IouType::Segm, IouType::Keypoints] {
        let d = if iou_type == IouType::Keypoints {
            &kpt_dets
        } else {
            &dets
        };
        let t = Instant::now();
        let evaluation = evaluate(&gt, d, &EvalParams::new(iou_type))?;
        let t_eval = t.elapsed().as_secs_f64();
        let summary = evaluation.accumulate().summarize(&gt);
        let total = t.elapsed().as_secs_f64();
        println!(
            "{:<9} {} detections: evaluate {:.3} s, accumulate + summarize {:.3} s, total {:.3} s",
            iou_type.name(),
            d.len(),
            t_eval,
            total - t_eval,
            total,
        );
        let stats: Vec<String> = summary.values().iter().map(|v| format!("{v:.6}")).collect();
        println!("          stats [{}]", stats.join(", "));
    }
    Ok(())
}
