//! `dissect vision train` and `dissect vision predict`: the file side of the perception model
//! (datasets on disk, progress, overlays, COCO result files).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use perception::coco::{write_detections, CocoDataset, Detection};
use perception::model::infer::{to_detections, StageTimes};
use perception::model::sample::load_dataset;
use perception::model::train::{
    stage_state_exists, train, train_instruments, EpochReport, InstrumentTrainOptions, TrainEvent, TrainOptions,
    ValidationSet,
};
use perception::model::{Class, Prediction, Predictor};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::progress::Progress;

/// What `dissect vision train` was asked.
pub struct TrainRequest {
    pub data: PathBuf,
    /// A separate validation dataset; without one, a tenth of `data` (drawn with the seed) is
    /// held out for validation and not trained on.
    pub val: Option<PathBuf>,
    pub out: PathBuf,
    /// The whole-image network's training; with `epochs == 0` it is taken as it is from
    /// `options.init` (which must then be given), e.g. to add the instrument stage to a model.
    pub options: TrainOptions,
    /// The instrument stage's training, after the whole-image network's (`None`: no stage).
    pub instruments: Option<InstrumentTrainOptions>,
    pub resume: bool,
}

/// The per-epoch reports of both stages.
#[derive(Debug, serde::Serialize)]
pub struct TrainReports {
    pub whole_image: Vec<EpochReport>,
    pub instruments: Vec<EpochReport>,
}

/// Trains and writes the best model; returns the per-epoch reports.
pub fn run_training(req: &TrainRequest) -> Result<TrainReports> {
    if req.options.epochs == 0 && req.options.init.is_none() {
        bail!("--epochs 0 keeps the whole-image network of --init MODEL, but no --init was given");
    }
    let size = req.options.net.input_size;
    eprintln!("loading {}", req.data.display());
    let (gt, mut samples) = load_dataset(&req.data, size).with_context(|| format!("--data {}", req.data.display()))?;
    let (val_gt, val_samples) = match &req.val {
        Some(dir) => load_dataset(dir, size).with_context(|| format!("--val {}", dir.display()))?,
        None => {
            if samples.len() < 2 {
                bail!(
                    "--data {}: {} image(s); give at least 2 or a --val dataset",
                    req.data.display(),
                    samples.len()
                );
            }
            let mut order: Vec<usize> = (0..samples.len()).collect();
            order.shuffle(&mut ChaCha8Rng::seed_from_u64(req.options.seed));
            let held: std::collections::HashSet<usize> = order[..(samples.len() / 10).max(1)].iter().copied().collect();
            let (val, kept): (Vec<_>, Vec<_>) = samples.into_iter().enumerate().partition(|(k, _)| held.contains(k));
            let (val, kept): (Vec<_>, Vec<_>) = (
                val.into_iter().map(|p| p.1).collect(),
                kept.into_iter().map(|p| p.1).collect(),
            );
            samples = kept;
            let ids: std::collections::HashSet<i64> = val.iter().map(|s| s.image_id).collect();
            let mut val_gt = gt.clone();
            val_gt.images.retain(|i| ids.contains(&i.id));
            val_gt.annotations.retain(|a| ids.contains(&a.image_id));
            (val_gt, val)
        }
    };
    eprintln!(
        "training on {} images, validating on {} ({} epochs, batch {}, seed {})",
        samples.len(),
        val_samples.len(),
        req.options.epochs,
        req.options.batch_size,
        req.options.seed
    );
    let set = ValidationSet {
        gt: &val_gt,
        samples: &val_samples,
    };
    let mut whole_image = Vec::new();
    let base = if req.options.epochs > 0 {
        let epochs = req.options.epochs;
        let mut on_event = progress(
            "epoch",
            epochs,
            "keypoint offset error",
            perception::model::OFFSET_UNIT_CELLS as f64,
        );
        whole_image = train(&samples, &set, &req.options, &req.out, req.resume, &mut on_event)?;
        req.out.clone()
    } else {
        req.options.init.clone().expect("checked above")
    };
    let mut instruments = Vec::new();
    if let Some(options) = &req.instruments {
        eprintln!(
            "instrument stage: {} epochs, {} crops per step, seed {}",
            options.epochs, options.batch_size, options.seed
        );
        let mut on_event = progress("instruments epoch", options.epochs, "keypoint error", 1.0);
        // After a whole-image network trained in this run, a stage interrupted before its first
        // epoch ended has no state yet: it starts afresh.
        let resume = req.resume && (req.options.epochs == 0 || stage_state_exists(&req.out));
        instruments = train_instruments(&samples, &set, &base, options, &req.out, resume, &mut on_event)?;
    }
    Ok(TrainReports {
        whole_image,
        instruments,
    })
}

/// A training progress printer: a bar per epoch and a line per validated epoch (`what` names
/// the keypoint loss, reported times `unit` cells).
fn progress<'a>(label: &'a str, epochs: usize, what: &'a str, unit: f64) -> impl FnMut(TrainEvent<'_>) + 'a {
    let mut bar: Option<(usize, Progress)> = None;
    move |event: TrainEvent<'_>| match event {
        TrainEvent::Step(epoch, _, steps, _) => {
            if bar.as_ref().is_none_or(|(e, _)| *e != epoch) {
                bar = Some((epoch, Progress::new(format!("{label} {epoch}/{epochs}"), steps)));
            }
            if let Some((_, p)) = &bar {
                p.tick();
            }
        }
        TrainEvent::Epoch(r) => {
            eprintln!(
                "{label} {:>3}: class loss {:.4}, {what} {:.2} cells{}, validation AP segm {:.3} bbox {:.3} keypoints {:.3}, keypoint error {:.1}% of size, {:.0} s{}",
                r.epoch,
                r.class_loss,
                r.keypoint_loss * unit,
                r.mask_loss.map(|m| format!(", mask loss {m:.4}")).unwrap_or_default(),
                r.validation.segm_ap,
                r.validation.bbox_ap,
                r.validation.keypoints_ap,
                r.validation.keypoint_error * 100.0,
                r.seconds,
                if r.kept { "  (best so far: kept)" } else { "" }
            );
        }
    }
}

/// Where a model comes from: a file, or the one built into the binary.
pub fn load_predictor(model: Option<&Path>) -> Result<Predictor> {
    Ok(match model {
        Some(path) => Predictor::load(path)?,
        None => Predictor::shipped()?,
    })
}

/// What `dissect vision predict` did.
#[derive(Debug, serde::Serialize)]
pub struct PredictSummary {
    pub images: usize,
    pub detections: usize,
    /// Mean milliseconds per image and stage.
    pub mean_times: StageTimes,
}

/// Predicts every image, writes the COCO results (and overlays), returns a summary.
pub fn run_prediction(
    predictor: &Predictor,
    images: &[PathBuf],
    out: &Path,
    overlays: Option<&Path>,
    gt: Option<&Path>,
) -> Result<PredictSummary> {
    // With ground truth: its image and category ids. Without: image ids in file order from 1
    // and the project's category table.
    let matched = gt.is_some();
    let mut reference = match gt {
        Some(path) => CocoDataset::read(path)?,
        None => CocoDataset {
            info: None,
            licenses: None,
            images: Vec::new(),
            categories: crate::sim_dataset::categories(),
            annotations: Vec::new(),
        },
    };
    if let Some(dir) = overlays {
        std::fs::create_dir_all(dir).with_context(|| format!("--overlays: cannot create {}", dir.display()))?;
    }
    let progress = Progress::new("predicting", images.len());
    let mut detections: Vec<Detection> = Vec::new();
    let mut totals = StageTimes::default();
    for (k, path) in images.iter().enumerate() {
        let image = imaging::read_rgb(path)?;
        let (w, h, rgb) = (image.width(), image.height(), image.data());
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let image_id = if matched {
            reference
                .images
                .iter()
                .find(|i| i.file_name.as_deref() == Some(name.as_str()))
                .map(|i| i.id)
                .with_context(|| format!("{}: no image named \"{name}\" in --gt", path.display()))?
        } else {
            let id = k as i64 + 1;
            reference.images.push(perception::coco::Image {
                id,
                width: w as u32,
                height: h as u32,
                file_name: Some(name.clone()),
            });
            id
        };
        let prediction = predictor.predict(image.view());
        totals.prepare_ms += prediction.times.prepare_ms;
        totals.network_ms += prediction.times.network_ms;
        totals.decode_ms += prediction.times.decode_ms;
        totals.instruments_ms += prediction.times.instruments_ms;
        let categories = &reference.categories;
        detections.extend(to_detections(&prediction, image_id, |n| {
            categories.iter().find(|c| c.name == n).map(|c| c.id)
        })?);
        if let Some(dir) = overlays {
            let stem = Path::new(&name)
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or(name);
            let overlay = draw_overlay(rgb, &prediction);
            imaging::write_png(
                dir.join(format!("{stem}_overlay.png")),
                &imaging::RgbView::new(w, h, &overlay)?,
            )?;
        }
        progress.tick();
    }
    write_detections(out, &detections, &reference)?;
    let n = images.len().max(1) as f64;
    Ok(PredictSummary {
        images: images.len(),
        detections: detections.len(),
        mean_times: StageTimes {
            prepare_ms: totals.prepare_ms / n,
            network_ms: totals.network_ms / n,
            decode_ms: totals.decode_ms / n,
            instruments_ms: totals.instruments_ms / n,
        },
    })
}

/// Colours of the classes in overlays (none, tissues, instruments).
const CLASS_COLOURS: [[u8; 3]; Class::ALL.len()] = [
    [0, 0, 0],
    [230, 120, 120],
    [250, 220, 170],
    [160, 40, 40],
    [40, 200, 80],
    [60, 120, 250],
    [60, 220, 250],
    [250, 250, 60],
];

/// The image with the classes blended in, the keypoints as crosses and instrument boxes.
pub fn draw_overlay(rgb: &[u8], prediction: &Prediction) -> Vec<u8> {
    let (w, h) = (prediction.masks.width, prediction.masks.height);
    let mut out = rgb.to_vec();
    for (k, &c) in prediction.masks.classes.iter().enumerate() {
        if c == Class::Background {
            continue;
        }
        let colour = CLASS_COLOURS[c as usize];
        for ch in 0..3 {
            let v = &mut out[k * 3 + ch];
            *v = ((*v as u16 * 3 + colour[ch] as u16 * 2) / 5) as u8;
        }
    }
    let mut put = |x: i64, y: i64, colour: [u8; 3]| {
        if x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h {
            let k = (y as usize * w + x as usize) * 3;
            out[k..k + 3].copy_from_slice(&colour);
        }
    };
    for inst in &prediction.instruments {
        let [x, y, bw, bh] = inst.bbox;
        let (x0, y0, x1, y1) = (x as i64, y as i64, (x + bw) as i64 - 1, (y + bh) as i64 - 1);
        for u in x0..=x1 {
            put(u, y0, [255, 255, 255]);
            put(u, y1, [255, 255, 255]);
        }
        for v in y0..=y1 {
            put(x0, v, [255, 255, 255]);
            put(x1, v, [255, 255, 255]);
        }
        for (i, kp) in inst.points.to_array().iter().enumerate() {
            let colour = [[255, 0, 0], [255, 0, 255], [0, 255, 0], [0, 0, 255], [255, 128, 0]][i];
            let (cx, cy) = (kp.x.floor() as i64, kp.y.floor() as i64);
            for d in -5..=5 {
                put(cx + d, cy, colour);
                put(cx, cy + d, colour);
            }
        }
    }
    out
}
