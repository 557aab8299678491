//! `dissect vision eval | train | predict`.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Subcommand;
use perception::coco::{evaluate_summary, keypoint_pixel_errors, read_detections, CocoDataset, EvalParams, IouType};
use perception::model::train::{InstrumentTrainOptions, TrainOptions};
use perception::model::{Class, InstrumentPoints, TrainDevice};

use crate::parse;

#[derive(Subcommand, Debug)]
pub enum VisionCommand {
    /// COCO evaluation of detections against ground truth, as pycocotools computes it.
    ///
    /// Prints the summary table and per-category AP (IoU 0.50:0.95, all areas, 100
    /// detections). Keypoint evaluation covers the categories that define keypoints, with one
    /// OKS sigma per keypoint (default 0.025 each).
    Eval {
        #[arg(long)]
        gt: PathBuf,
        #[arg(long)]
        dt: PathBuf,
        /// bbox, segm or keypoints.
        #[arg(long)]
        iou_type: String,
        /// OKS sigmas, one per keypoint: s1,s2,...
        #[arg(long)]
        kpt_sigmas: Option<String>,
        /// Print {"stats":[...],"per_category":{"name":ap,...}}.
        #[arg(long)]
        json: bool,
    },
    /// Keypoint errors in pixels: each true instrument matched to a detection of its class
    /// (box IoU >= --min-iou, as COCO matches), every keypoint the truth marks visible scored
    /// by its distance, the forceps' jaw tips matched either way; instruments no detection of
    /// their class matched are missed.
    ///
    /// Prints per class and keypoint the count, median, 95th percentile and largest error,
    /// and per class the instruments missed.
    Keypoints {
        #[arg(long)]
        gt: PathBuf,
        #[arg(long)]
        dt: PathBuf,
        #[arg(long, default_value_t = 0.5)]
        min_iou: f64,
        /// Print the errors per class and keypoint as JSON (sorted lists, pixels).
        #[arg(long)]
        json: bool,
    },
    /// Train the tissue-and-instrument model from scratch on a COCO dataset (e.g. one written
    /// by `dissect sim dataset`); keeps the epoch with the best validation AP.
    Train {
        /// Dataset folder: annotations.json and the images (in DIR/images or DIR).
        #[arg(long)]
        data: PathBuf,
        /// Model file to write (safetensors); its resumable state goes to MODEL.train/.
        #[arg(long)]
        out: PathBuf,
        /// Epochs of the whole-image network; 0 keeps the one of --init MODEL (to add or
        /// retrain the instrument stage only).
        #[arg(long, default_value_t = TrainOptions::default().epochs)]
        epochs: usize,
        /// Epochs of the instrument stage (class and keypoints from crops), trained after the
        /// whole-image network; 0 leaves the model without one.
        #[arg(long, default_value_t = InstrumentTrainOptions::default().epochs)]
        instrument_epochs: usize,
        #[arg(long, default_value_t = TrainOptions::default().seed)]
        seed: u64,
        /// Validation dataset; without it a tenth of --data is held out.
        #[arg(long)]
        val: Option<PathBuf>,
        #[arg(long, default_value_t = TrainOptions::default().batch_size)]
        batch: usize,
        /// Peak learning rate.
        #[arg(long, default_value_t = TrainOptions::default().learning_rate)]
        lr: f64,
        /// Network width: channels of the four encoder levels, c1,c2,c3,c4.
        #[arg(long)]
        channels: Option<String>,
        /// Continue an interrupted run from MODEL.train/ (same options).
        #[arg(long)]
        resume: bool,
        /// Start from this model's weights (fine-tuning) instead of a seeded initialisation.
        #[arg(long)]
        init: Option<PathBuf>,
        /// Where the training steps run: flex (burn's CPU backend), wgpu (a GPU through
        /// Vulkan, Metal or DirectX; needs a build with `--features wgpu`), cuda or cuda:N
        /// (needs `--features cuda`). Validation runs on the CPU either way.
        #[arg(long, default_value = "flex")]
        device: String,
        /// Print the epoch reports as JSON at the end.
        #[arg(long)]
        json: bool,
    },
    /// Predict tissues and instruments on images; writes COCO results (RLE masks, boxes,
    /// keypoints, scores).
    Predict {
        /// Model file; the built-in default model when left out.
        #[arg(long)]
        model: Option<PathBuf>,
        /// Images: a path or a pattern with * and ? in the file name.
        #[arg(long)]
        images: String,
        #[arg(long)]
        out: PathBuf,
        /// Write NAME_overlay.png per image into this folder.
        #[arg(long)]
        overlays: Option<PathBuf>,
        /// Ground truth whose image ids (matched by file name) and category ids to use.
        #[arg(long)]
        gt: Option<PathBuf>,
        /// Print {"images":..,"detections":..,"mean_times":{..}}.
        #[arg(long)]
        json: bool,
    },
}

pub fn run(cmd: VisionCommand) -> Result<()> {
    match cmd {
        VisionCommand::Keypoints { gt, dt, min_iou, json } => {
            let gt_set = CocoDataset::read(&gt)?;
            let detections = read_detections(&dt, &gt_set)?;
            // The forceps' jaws look alike: their tips count either way.
            let jaw_tips: Vec<(&str, [usize; 2])> = Class::INSTRUMENTS
                .into_iter()
                .filter(|c| c.jaws_are_named_by_side())
                .map(|c| (c.name(), InstrumentPoints::TIP_PAIR))
                .collect();
            let errors = keypoint_pixel_errors(&gt_set, &detections, min_iou, &jaw_tips)?;
            if json {
                println!("{}", serde_json::to_string(&errors)?);
                return Ok(());
            }
            println!("| class | keypoint | scored | median (px) | p95 (px) | max (px) |");
            println!("|---|---|---|---|---|---|");
            for c in &errors {
                for k in &c.keypoints {
                    println!(
                        "| {} | {} | {} | {:.2} | {:.2} | {:.2} |",
                        c.category,
                        k.name,
                        k.errors_px.len(),
                        k.quantile(0.5),
                        k.quantile(0.95),
                        k.quantile(1.0)
                    );
                }
            }
            println!();
            for c in &errors {
                println!(
                    "{}: {} of {} instruments missed or classed as another ({:.1}%)",
                    c.category,
                    c.missed,
                    c.instances,
                    100.0 * c.missed as f64 / c.instances.max(1) as f64
                );
            }
            Ok(())
        }
        VisionCommand::Eval {
            gt,
            dt,
            iou_type,
            kpt_sigmas,
            json,
        } => {
            let iou: IouType = iou_type.parse().with_context(|| "--iou-type".to_string())?;
            let mut params = EvalParams::new(iou);
            if let Some(text) = kpt_sigmas {
                let sigmas = parse::numbers(&text, "--kpt-sigmas")?;
                if let Some(s) = sigmas.iter().find(|s| **s <= 0.0) {
                    anyhow::bail!("--kpt-sigmas: {s} is not a positive number");
                }
                params = params.with_keypoint_sigmas(sigmas);
            }
            let gt_set = CocoDataset::read(&gt)?;
            let detections = read_detections(&dt, &gt_set)?;
            let summary = evaluate_summary(&gt_set, &detections, &params)?;
            if json {
                let per_category: serde_json::Map<String, serde_json::Value> = summary
                    .per_category
                    .iter()
                    .map(|c| (c.name.clone(), serde_json::json!(c.ap)))
                    .collect();
                let out = serde_json::json!({
                    "iou_type": summary.iou_type,
                    "stats": summary.values(),
                    "per_category": per_category,
                });
                println!("{}", serde_json::to_string(&out)?);
            } else {
                print!("{summary}");
            }
            Ok(())
        }
        VisionCommand::Train {
            data,
            out,
            epochs,
            instrument_epochs,
            seed,
            val,
            batch,
            lr,
            channels,
            resume,
            init,
            device,
            json,
        } => {
            let device: TrainDevice = device.parse().context("--device")?;
            // Fails here, before the datasets load, when this build lacks the backend.
            device.burn_device().context("--device")?;
            let mut options = TrainOptions {
                init,
                epochs,
                seed,
                batch_size: batch,
                learning_rate: lr,
                device,
                ..TrainOptions::default()
            };
            if !(lr.is_finite() && lr > 0.0) {
                anyhow::bail!("--lr: {lr} must be a positive number");
            }
            if batch == 0 {
                anyhow::bail!("--batch must be positive");
            }
            if epochs == 0 && instrument_epochs == 0 {
                anyhow::bail!("--epochs and --instrument-epochs are both 0: nothing to train");
            }
            if let Some(text) = channels {
                let c = parse::numbers(&text, "--channels")?;
                if c.len() != 4 || c.iter().any(|&v| !(1.0..=512.0).contains(&v) || v.fract() != 0.0) {
                    anyhow::bail!("--channels: '{text}' must be four whole numbers in 1..=512");
                }
                options.net.channels = [c[0] as usize, c[1] as usize, c[2] as usize, c[3] as usize];
            }
            let reports = app::vision::run_training(&app::vision::TrainRequest {
                data,
                val,
                out: out.clone(),
                options,
                instruments: (instrument_epochs > 0).then(|| InstrumentTrainOptions {
                    epochs: instrument_epochs,
                    seed,
                    device,
                    ..InstrumentTrainOptions::default()
                }),
                resume,
            })?;
            let last_stage = if reports.instruments.is_empty() {
                &reports.whole_image
            } else {
                &reports.instruments
            };
            let best = last_stage.iter().rfind(|r| r.kept);
            if json {
                println!("{}", serde_json::to_string(&reports)?);
            } else if let Some(b) = best {
                println!(
                    "best epoch {}: validation AP segm {:.3}, bbox {:.3}, keypoints {:.3}; model written to {}",
                    b.epoch,
                    b.validation.segm_ap,
                    b.validation.bbox_ap,
                    b.validation.keypoints_ap,
                    out.display()
                );
            }
            Ok(())
        }
        VisionCommand::Predict {
            model,
            images,
            out,
            overlays,
            gt,
            json,
        } => {
            let files = parse::glob(&images, "--images")?;
            let predictor = app::vision::load_predictor(model.as_deref())?;
            let summary = app::vision::run_prediction(&predictor, &files, &out, overlays.as_deref(), gt.as_deref())?;
            if json {
                println!("{}", serde_json::to_string(&summary)?);
            } else {
                println!(
                    "{} images, {} detections written to {} ({:.1} ms per image: prepare {:.1}, network {:.1}, decode {:.1}, instruments {:.1})",
                    summary.images,
                    summary.detections,
                    out.display(),
                    summary.mean_times.total_ms(),
                    summary.mean_times.prepare_ms,
                    summary.mean_times.network_ms,
                    summary.mean_times.decode_ms,
                    summary.mean_times.instruments_ms
                );
            }
            Ok(())
        }
    }
}
