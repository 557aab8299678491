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
