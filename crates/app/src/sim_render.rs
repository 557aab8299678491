//! `dissect sim render`: one stereo frame of the simulated world with all its ground truth.

use std::path::Path;

use anyhow::{bail, Result};
use geometry::PoseFile;
use serde_json::json;
use sim::camera::{RigOptions, StereoRig};
use sim::instrument::InstrumentKind;
use sim::render::{render, Frame, RawMaps, RenderOptions, BACKGROUND_TISSUE_ID, RAISED_TISSUE_ID};
use sim::scene::{Scene, SceneKind, SceneOptions};
use sim::world::{Setup, SetupOptions};

use crate::images::{write_gray16_png, write_pfm, write_rgb_png};
use crate::io::write_atomic;

/// What to render.
#[derive(Clone, Debug)]
pub struct RenderRequest {
    pub scene: SceneKind,
    pub seed: u64,
    pub width: usize,
    pub height: usize,
    pub instrument: Option<InstrumentKind>,
}

/// A rendered frame with the scene and rig that made it.
pub struct Rendered {
    pub scene: Scene,
    pub rig: StereoRig,
    pub setup: Setup,
    pub frame: Frame,
}

/// Renders one frame (deterministic in the request).
pub fn render_request(req: &RenderRequest) -> Result<Rendered> {
    if !(64..=1920).contains(&req.width) || !(64..=1080).contains(&req.height) {
        bail!("image size {}x{} is outside 64x64 .. 1920x1080", req.width, req.height);
    }
    let rig = StereoRig::new(
        &RigOptions {
            width: req.width,
            height: req.height,
            ..RigOptions::default()
        },
        req.seed,
    );
    let scene = Scene::generate(req.scene, req.seed, &scene_options_for(&rig));
    let fov = (
        rig.width as f64 / 2.0 / rig.rectified.fx,
        rig.height as f64 / 2.0 / rig.rectified.fy,
    );
    let setup = Setup::draw(
        &scene,
        req.instrument,
        rig.baseline_m,
        fov,
        &SetupOptions::default(),
        req.seed,
    );
    let frame = render(
        &scene,
        &rig,
        &RawMaps::new(&rig),
        &setup.g_wc(),
        &setup.instruments(),
        &RenderOptions::default(),
        req.seed,
    );
    Ok(Rendered {
        scene,
        rig,
        setup,
        frame,
    })
}

/// A tissue map fine enough for the rig (one grid step per 2 pixels at 80 mm) and wide enough
/// for any drawn view, margins and tilt included.
pub fn scene_options_for(rig: &StereoRig) -> SceneOptions {
    let step = (2.0 * 0.08 / rig.rectified.fx).clamp(0.0001, 0.001);
    SceneOptions {
        half_extent_m: [0.13, 0.11],
        step_m: step,
    }
}

fn intrinsics_json(k: &sim::camera::Intrinsics) -> serde_json::Value {
    json!({"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy})
}

/// The `scene.json` ground-truth document.
pub fn scene_json(r: &Rendered) -> serde_json::Value {
    let rig = &r.rig;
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
    let [background, raised] = r.scene.kind.categories();
    let mut instances = vec![
        json!({"id": BACKGROUND_TISSUE_ID, "category": background}),
        json!({"id": RAISED_TISSUE_ID, "category": raised}),
    ];
    for k in &r.frame.keypoints {
        instances.push(json!({"id": k.instance_id, "category": k.instrument}));
    }
    let g_wc = r.setup.g_wc();
    let g_ct = r
        .setup
        .psm
        .as_ref()
        .map(|(_, arm, _)| PoseFile::from(g_wc.inverse() * arm.g_wb * arm.true_model.fk(&arm.q)));
    json!({
        "scene": r.scene.kind.name(),
        "seed": r.scene.seed,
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
        "g_wc": PoseFile::from(g_wc),
        "g_ct": g_ct,
    })
}

/// Writes the frame's files into `out`.
pub fn write_rendered(out: &Path, r: &Rendered) -> Result<()> {
    let (w, h) = (r.rig.width, r.rig.height);
    let f = &r.frame;
    write_rgb_png(&out.join("left.png"), w, h, &f.left_raw.data)?;
    write_rgb_png(&out.join("right.png"), w, h, &f.right_raw.data)?;
    write_rgb_png(&out.join("left_rect.png"), w, h, &f.left_rect.data)?;
    write_rgb_png(&out.join("right_rect.png"), w, h, &f.right_rect.data)?;
    write_pfm(&out.join("disparity.pfm"), w, h, &f.disparity_px)?;
    write_pfm(&out.join("depth.pfm"), w, h, &f.depth_m)?;
    write_gray16_png(&out.join("labels.png"), w, h, &f.labels)?;
    write_atomic(
        &out.join("scene.json"),
        serde_json::to_string_pretty(&scene_json(r))?.as_bytes(),
    )?;
    Ok(())
}
