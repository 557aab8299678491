//! `dissect vision eval`.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Subcommand;
use perception::coco::{evaluate_summary, read_detections, CocoDataset, EvalParams, IouType};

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
}

pub fn run(cmd: VisionCommand) -> Result<()> {
    match cmd {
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
    }
}
