//! `dissect sim render`: one stereo frame of the simulated world with all its ground truth.

use std::path::Path;

use anyhow::{bail, Result};
use geometry::PoseFile;
use serde_json::json;
use sim::camera::RigOptions;
use sim::instrument::InstrumentKind;
use sim::render::{Frame, BACKGROUND_TISSUE_ID, RAISED_TISSUE_ID};
use sim::scene::SceneKind;
use sim::world::{SimWorld, WorldOptions};

/// What to render.
#[derive(Clone, Debug)]
pub struct RenderRequest {
    pub scene: SceneKind,
    pub seed: u64,
    pub width: usize,
    pub height: usize,
    pub instrument: Option<InstrumentKind>,
}

/// A rendered frame with the world that made it.
pub struct Rendered {
    pub world: SimWorld,
    pub frame: Frame,
}

impl RenderRequest {
    pub fn world_options(&self) -> Result<WorldOptions> {
        if !(64..=1920).contains(&self.width) || !(64..=1080).contains(&self.height) {
            bail!(
                "image size {}x{} is outside 64x64 .. 1920x1080",
                self.width,
                self.height
            );
        }
        let mut options = WorldOptions::new(self.scene, self.seed);
        options.rig = RigOptions {
            width: self.width,
            height: self.height,
            ..RigOptions::default()
        };
        options.instrument = self.instrument;
        Ok(options)
    }
}

/// Renders one frame (deterministic in the request).
pub fn render_request(req: &RenderRequest) -> Result<Rendered> {
    let mut world = SimWorld::new(&req.world_options()?)?;
    let frame = world.camera.render_now();
    Ok(Rendered { world, frame })
}

fn intrinsics_json(k: &sim::camera::Intrinsics) -> serde_json::Value {
    json!({"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy})
}

/// The `scene.json` ground-truth document.
pub fn scene_json(r: &mut Rendered) -> serde_json::Value {
    let g_tc = r.world.camera.g_tissue_c();
    let tip = r.world.psm.as_ref().map(|arm| arm.with(|a| a.true_tip_pose()));
    let g_ct = r
        .world
        .camera
        .psm_base_in_tissue()
        .zip(tip)
        .map(|(g_tb, g_bt)| PoseFile::from(g_tc.inv_mul(&(g_tb * g_bt))));
    let rig = r.world.camera.rig();
    let raw = |cam: &sim::camera::RawCamera| {
        let mut v = intrinsics_json(&cam.intrinsics);
        v["distortion"] = json!([
            cam.distortion.k1,
            cam.distortion.k2,
            cam.distortion.p1,
            cam.distortion.p2,
            cam.distortion.k3
        ]);
        v["width"] = json!(rig.width);
        v["height"] = json!(rig.height);
        v
    };
    let mut rectified = intrinsics_json(&rig.rectified);
    rectified["baseline_m"] = json!(rig.baseline_m);
    rectified["width"] = json!(rig.width);
    rectified["height"] = json!(rig.height);
    let scene = r.world.camera.scene();
    let [background, raised] = scene.kind.categories();
    let mut instances = vec![
        json!({"id": BACKGROUND_TISSUE_ID, "category": background}),
        json!({"id": RAISED_TISSUE_ID, "category": raised}),
    ];
    for k in &r.frame.keypoints {
        instances.push(json!({"id": k.instance_id, "category": k.instrument}));
    }
    json!({
        "scene": scene.kind.name(),
        "seed": scene.seed,
        "rectified": rectified,
        "raw": {
            "left": raw(&rig.left),
            "right": raw(&rig.right),
            "g_lr": PoseFile::from(rig.g_lr()),
            "r_rect_left": PoseFile::from(geometry::Pose::from_rotation(rig.left.r_rect_raw)).rotation,
            "r_rect_right": PoseFile::from(geometry::Pose::from_rotation(rig.right.r_rect_raw)).rotation,
        },
        "instances": instances,
        "keypoints": r.frame.keypoints,
        "boundary": r.frame.boundary,
        "g_tissue_c": PoseFile::from(g_tc),
        "g_ct": g_ct,
    })
}

/// Writes the frame's files into `out`.
pub fn write_rendered(out: &Path, r: &mut Rendered) -> Result<()> {
    let (w, h) = (r.world.camera.rig().width, r.world.camera.rig().height);
    let f = &r.frame;
    let (left_raw, right_raw) = match (&f.left_raw, &f.right_raw) {
        (Some(l), Some(r)) => (l, r),
        _ => bail!("the frame was rendered without its raw views"),
    };
    imaging::write_png(out.join("left.png"), left_raw)?;
    imaging::write_png(out.join("right.png"), right_raw)?;
    imaging::write_png(out.join("left_rect.png"), &f.left_rect)?;
    imaging::write_png(out.join("right_rect.png"), &f.right_rect)?;
    imaging::write_pfm(
        out.join("disparity.pfm"),
        imaging::FloatView::new(w, h, &f.disparity_px)?,
    )?;
    imaging::write_pfm(out.join("depth.pfm"), imaging::FloatView::new(w, h, &f.depth_m)?)?;
    imaging::write_png(
        out.join("labels.png"),
        &imaging::ImageView::<u16, 1>::new(w, h, &f.labels)?,
    )?;
    imaging::write_atomic(
        &out.join("scene.json"),
        serde_json::to_string_pretty(&scene_json(r))?.as_bytes(),
    )?;
    Ok(())
}
