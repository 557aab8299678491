//! `dissect sim render|dataset`.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Subcommand;
use sim::instrument::InstrumentKind;
use sim::scene::SceneKind;

#[derive(Subcommand, Debug)]
pub enum SimCommand {
    /// Render one stereo frame of the simulated world with its ground truth.
    ///
    /// Writes left.png, right.png (raw), left_rect.png, right_rect.png, disparity.pfm,
    /// depth.pfm, labels.png (16-bit instance ids) and scene.json.
    Render {
        /// liver or chicken.
        #[arg(long)]
        scene: String,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long, default_value_t = 640)]
        width: usize,
        #[arg(long, default_value_t = 512)]
        height: usize,
        /// pch, lnd, fbf or none.
        #[arg(long, default_value = "pch")]
        instrument: String,
        #[arg(long)]
        out: PathBuf,
    },
    /// Write a COCO dataset of simulated frames with depth and disparity ground truth.
    ///
    /// DIR/images/NNNNNN.png (rectified left views), NNNNNN_depth.pfm, NNNNNN_disparity.pfm,
    /// and DIR/annotations.json.
    Dataset {
        /// liver, chicken or both.
        #[arg(long, default_value = "both")]
        scene: String,
        #[arg(long)]
        count: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long, default_value_t = 640)]
        width: usize,
        #[arg(long, default_value_t = 512)]
        height: usize,
        #[arg(long)]
        out: PathBuf,
    },
}

fn scene_choice(name: &str) -> Result<app::sim_dataset::SceneChoice> {
    app::sim_dataset::SceneChoice::parse(name)
        .with_context(|| format!("--scene: '{name}' is not liver, chicken or both"))
}

pub fn scene_kind(name: &str) -> Result<SceneKind> {
    SceneKind::parse(name).with_context(|| format!("--scene: '{name}' is not liver or chicken"))
}

pub fn instrument(name: &str) -> Result<Option<InstrumentKind>> {
    if name == "none" {
        return Ok(None);
    }
    InstrumentKind::parse(name)
        .map(Some)
        .with_context(|| format!("--instrument: '{name}' is not pch, lnd, fbf or none"))
}

pub fn run(cmd: SimCommand) -> Result<()> {
    match cmd {
        SimCommand::Dataset {
            scene,
            count,
            seed,
            width,
            height,
            out,
        } => {
            if count == 0 {
                anyhow::bail!("--count: 0 images is no dataset");
            }
            let request = app::sim_dataset::DatasetRequest {
                scenes: scene_choice(&scene)?,
                count,
                seed,
                width,
                height,
            };
            // Validate the size before rendering anything.
            app::sim_render::RenderRequest {
                scene: SceneKind::Liver,
                seed,
                width,
                height,
                instrument: None,
            }
            .world_options()?;
            let start = Instant::now();
            let dataset = app::sim_dataset::write_dataset(&out, &request)?;
            eprintln!(
                "{} images, {} annotations in {:.1} s; written to {}",
                dataset.images.len(),
                dataset.annotations.len(),
                start.elapsed().as_secs_f64(),
                out.display()
            );
            Ok(())
        }
        SimCommand::Render {
            scene,
            seed,
            width,
            height,
            instrument: inst,
            out,
        } => {
            let request = app::sim_render::RenderRequest {
                scene: scene_kind(&scene)?,
                seed,
                width,
                height,
                instrument: instrument(&inst)?,
            };
            let start = Instant::now();
            let mut rendered = app::sim_render::render_request(&request)?;
            let ms = start.elapsed().as_secs_f64() * 1e3;
            app::sim_render::write_rendered(&out, &mut rendered)?;
            eprintln!(
                "rendered {width}x{height} {scene} scene {seed} in {ms:.1} ms (world setup included); written to {}",
                out.display()
            );
            Ok(())
        }
    }
}
