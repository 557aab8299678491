//! Where a detector's keypoint AP goes: how far off its keypoints are, and what keypoint AP
//! it would score with one kind of error taken away.
//!
//! Each detection of an instrument is matched to the ground-truth instrument of its image its
//! box overlaps most (box IoU at least 0.5, any class). The first table gives, per class and
//! keypoint, the pixel errors of the best-scoring detection of each ground-truth instrument,
//! apart for visible keypoints (`v = 2`) and hidden ones (`v = 1`, e.g. a tip under tissue).
//! The second scores the detections as they are and changed one way each: a keypoint (or all
//! of them) moved onto the truth, every error halved, the forceps' two jaw tips named as the
//! truth names them, the class taken from the matched instrument. Unmatched detections stay as
//! they are. This crate's evaluator gives pycocotools' numbers.
//!
//! ```text
//! cargo run --release -p dissect-perception --example keypoint_budget -- GT.json DT.json [--sigma 0.025]
//! ```

use perception::coco::rle::bbox_iou;
use perception::coco::{evaluate_summary, read_detections, CocoDataset, Detection, EvalParams, IouType};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    const USAGE: &str = "usage: keypoint_budget GT.json DT.json [--sigma S]";
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (gt_path, dt_path, sigma) = match args.as_slice() {
        [gt, dt] => (gt, dt, perception::coco::DEFAULT_KEYPOINT_SIGMA),
        [gt, dt, flag, value] if flag == "--sigma" => {
            let s: f64 = value
                .parse()
                .map_err(|_| format!("--sigma: {value:?} is not a number"))?;
            if !(s > 0.0 && s.is_finite()) {
                return Err(format!("--sigma: {value:?} must be positive").into());
            }
            (gt, dt, s)
        }
        _ => return Err(USAGE.into()),
    };
    let gt = CocoDataset::read(gt_path)?;
    let detections = read_detections(dt_path, &gt)?;
    let category = |id: i64| gt.categories.iter().find(|c| c.id == id);
    let has_keypoints = |id: i64| category(id).is_some_and(|c| !c.keypoints.is_empty());
    let names: Vec<String> = gt
        .categories
        .iter()
        .find(|c| !c.keypoints.is_empty())
        .map(|c| c.keypoints.clone())
        .ok_or("the ground truth has no category with keypoints")?;

    // The ground-truth instrument each instrument detection is matched to (index into
    // `gt.annotations`).
    let matched: Vec<Option<usize>> = detections
        .iter()
        .map(|d| {
            let bbox = d.bbox?;
            d.keypoints.as_ref()?;
            gt.annotations
                .iter()
                .enumerate()
                .filter(|(_, a)| a.image_id == d.image_id && has_keypoints(a.category_id) && a.keypoints.is_some())
                .filter_map(|(i, a)| Some((i, bbox_iou(&bbox, a.bbox.as_ref()?, false))))
                .filter(|&(_, iou)| iou >= 0.5)
                .max_by(|a, b| a.1.total_cmp(&b.1))
                .map(|(i, _)| i)
        })
        .collect();

    // Pixel errors of each ground-truth instrument's best-scoring match.
    let mut best: std::collections::HashMap<usize, usize> = std::collections::HashMap::new();
    for (d, m) in matched.iter().enumerate() {
        if let Some(a) = *m {
            let e = best.entry(a).or_insert(d);
            if detections[d].score > detections[*e].score {
                *e = d;
            }
        }
    }
    println!("{dt_path} against {gt_path}: pixel errors of each instrument's best-scoring detection");
    println!("| class | keypoint | visible: n, median / p75 / p90 px | hidden: n, median / p75 / p90 px |");
    println!("|---|---|---|---|");
    for c in gt.categories.iter().filter(|c| !c.keypoints.is_empty()) {
        for (k, name) in names.iter().enumerate() {
            let errors = |visibility: f64| {
                let mut e: Vec<f64> = best
                    .iter()
                    .filter(|(&a, _)| gt.annotations[a].category_id == c.id)
                    .filter_map(|(&a, &d)| {
                        let truth = gt.annotations[a].keypoints.as_ref()?.get(k)?;
                        let found = detections[d].keypoints.as_ref()?.get(k)?;
                        (truth.v == visibility).then(|| (found.x - truth.x).hypot(found.y - truth.y))
                    })
                    .collect();
                e.sort_by(f64::total_cmp);
                let at = |q: f64| e[((e.len() - 1) as f64 * q).round() as usize];
                if e.is_empty() {
                    "0".to_string()
                } else {
                    format!("{}, {:.1} / {:.1} / {:.1}", e.len(), at(0.5), at(0.75), at(0.9))
                }
            };
            println!("| {} | {name} | {} | {} |", c.name, errors(2.0), errors(1.0));
        }
    }
    println!(
        "({} of {} instruments matched)\n",
        best.len(),
        gt.annotations
            .iter()
            .filter(|a| has_keypoints(a.category_id) && a.keypoints.is_some())
            .count()
    );

    let params = EvalParams::new(IouType::Keypoints).with_keypoint_sigmas(vec![sigma; names.len()]);
    // The detections with `change` applied to each matched one and its ground truth.
    let score =
        |change: &dyn Fn(&mut Detection, &perception::coco::Annotation)| -> Result<String, Box<dyn std::error::Error>> {
            let changed: Vec<Detection> = detections
                .iter()
                .zip(&matched)
                .map(|(d, m)| {
                    let mut d = d.clone();
                    if let Some(a) = m {
                        change(&mut d, &gt.annotations[*a]);
                    }
                    d
                })
                .collect();
            let summary = evaluate_summary(&gt, &changed, &params)?;
            let per_category: Vec<String> = summary
                .per_category
                .iter()
                .map(|c| format!("{} {:.3}", c.name, c.ap))
                .collect();
            Ok(format!("{:.3} | {}", summary.values()[0], per_category.join(", ")))
        };
    // Moves keypoint `k` a `share` of the way from where the detection has it to the truth.
    let towards = |d: &mut Detection, a: &perception::coco::Annotation, k: usize, share: f64| {
        if let (Some(found), Some(truth)) = (d.keypoints.as_mut(), a.keypoints.as_ref()) {
            if let (Some(f), Some(t)) = (found.get_mut(k), truth.get(k)) {
                f.x += share * (t.x - f.x);
                f.y += share * (t.y - f.y);
            }
        }
    };
    println!("Keypoint AP at OKS sigma {sigma}, as detected and with one kind of error taken away");
    println!("| detections | keypoint AP | per category |\n|---|---|---|");
    println!("| as they are | {} |", score(&|_, _| {})?);
    for (k, name) in names.iter().enumerate() {
        println!("| {name} on the truth | {} |", score(&|d, a| towards(d, a, k, 1.0))?);
    }
    let keypoint_count = names.len();
    let all = |share: f64| {
        move |d: &mut Detection, a: &perception::coco::Annotation| {
            for k in 0..keypoint_count {
                towards(d, a, k, share);
            }
        }
    };
    println!("| every keypoint on the truth | {} |", score(&all(1.0))?);
    println!("| every error halved | {} |", score(&all(0.5))?);
    let forceps_tips = |d: &mut Detection, a: &perception::coco::Annotation| {
        let forceps = category(a.category_id).is_some_and(|c| c.name == "LND" || c.name == "FBF");
        if let (true, Some(found), Some(truth)) = (forceps, d.keypoints.as_mut(), a.keypoints.as_ref()) {
            if found.len() >= 2 && truth.len() >= 2 {
                let e = |f: &perception::coco::Keypoint, t: &perception::coco::Keypoint| (f.x - t.x).hypot(f.y - t.y);
                if e(&found[0], &truth[1]) + e(&found[1], &truth[0]) < e(&found[0], &truth[0]) + e(&found[1], &truth[1])
                {
                    found.swap(0, 1);
                }
            }
        }
    };
    println!(
        "| forceps' jaw tips named as the truth names them | {} |",
        score(&forceps_tips)?
    );
    println!(
        "| the matched instrument's class | {} |",
        score(&|d, a| d.category_id = a.category_id)?
    );
    Ok(())
}
