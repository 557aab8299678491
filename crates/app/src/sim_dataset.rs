//! `dissect sim dataset`: a COCO dataset of simulated frames over randomised scenes, camera
//! and instrument poses (instruments near the image edges too), with depth and disparity
//! ground truth next to each image.
//!
//! Images are the rectified left views (what perception sees). Categories: the four tissues
//! (`chicken_meat`, `chicken_skin`, `pig_liver`, `pig_gallbladder`) and the three instruments
//! (`LND`, `FBF`, `PCH`) with the five keypoints and their skeleton. Masks are compressed RLE.

use std::path::Path;

use anyhow::{Context, Result};
use perception::coco::{Annotation, Category, CocoDataset, Image, Keypoint, Rle, Segmentation};
use perception::model::{jaw_tips_out_of_side_order, Class};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use sim::camera::RigOptions;
use sim::instrument::{InstrumentKind, KEYPOINT_NAMES, KEYPOINT_SKELETON};
use sim::render::{Frame, BACKGROUND_TISSUE_ID, RAISED_TISSUE_ID};
use sim::scene::SceneKind;
use sim::world::{SimWorld, WorldOptions};

use crate::progress::Progress;

/// Which scenes a dataset draws from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SceneChoice {
    Liver,
    Chicken,
    Both,
}

impl SceneChoice {
    pub fn parse(name: &str) -> Option<SceneChoice> {
        match name {
            "liver" => Some(SceneChoice::Liver),
            "chicken" => Some(SceneChoice::Chicken),
            "both" => Some(SceneChoice::Both),
            _ => None,
        }
    }

    fn pick(self, k: usize) -> SceneKind {
        match self {
            SceneChoice::Liver => SceneKind::Liver,
            SceneChoice::Chicken => SceneKind::Chicken,
            SceneChoice::Both if k % 2 == 0 => SceneKind::Liver,
            SceneChoice::Both => SceneKind::Chicken,
        }
    }
}

/// The category table every dissect dataset uses (ids 1-7).
pub fn categories() -> Vec<Category> {
    let tissue = |id, name: &str| Category {
        id,
        name: name.into(),
        supercategory: Some("tissue".into()),
        keypoints: Vec::new(),
        skeleton: Vec::new(),
    };
    let instrument = |id, name: &str| Category {
        id,
        name: name.into(),
        supercategory: Some("instrument".into()),
        keypoints: KEYPOINT_NAMES.iter().map(|s| s.to_string()).collect(),
        skeleton: KEYPOINT_SKELETON.to_vec(),
    };
    vec![
        tissue(1, "chicken_meat"),
        tissue(2, "chicken_skin"),
        tissue(3, "pig_liver"),
        tissue(4, "pig_gallbladder"),
        instrument(5, "LND"),
        instrument(6, "FBF"),
        instrument(7, "PCH"),
    ]
}

fn category_id(name: &str) -> i64 {
    categories()
        .iter()
        .find(|c| c.name == name)
        .map(|c| c.id)
        .expect("a known category")
}

/// Settings of [`write_dataset`].
#[derive(Clone, Debug)]
pub struct DatasetRequest {
    pub scenes: SceneChoice,
    pub count: usize,
    pub seed: u64,
    pub width: usize,
    pub height: usize,
}

/// The world of image `k`: its own seed, scene, instrument (or none) and a wide spread of
/// camera distances and tip positions (up to the image edges).
pub fn world_options(req: &DatasetRequest, k: usize) -> WorldOptions {
    let seed = sim::noise::hash64(req.seed ^ sim::noise::hash64(k as u64 + 1));
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut options = WorldOptions::new(req.scenes.pick(k), seed);
    options.rig = RigOptions {
        width: req.width,
        height: req.height,
        ..RigOptions::default()
    };
    let pick: f64 = rng.random();
    options.instrument = if pick < 0.5 {
        Some(InstrumentKind::Pch)
    } else if pick < 0.7 {
        Some(InstrumentKind::Lnd)
    } else if pick < 0.9 {
        Some(InstrumentKind::Fbf)
    } else {
        None
    };
    options.setup.tip_spread = 1.0;
    options.setup.distance_m = (0.055, 0.11);
    options
}

/// The keypoints of one instrument with the forceps' jaw tips named by side: their two jaws
/// look alike, so `TipLeft` is the jaw tip on the left when looking along the shaft towards the
/// tip (from `Edge` to `TipCenter`) in this image, which is what an image can tell. The hook's
/// tips (its tip and its bend) keep their physical names.
fn named_by_side(instrument: &str, uv: &[[f64; 2]], visible: &[bool]) -> (Vec<[f64; 2]>, Vec<bool>) {
    let (mut uv, mut visible) = (uv.to_vec(), visible.to_vec());
    let by_side = Class::from_name(instrument).is_some_and(Class::jaws_are_named_by_side);
    if by_side && uv.len() == 5 && jaw_tips_out_of_side_order(&uv) {
        uv.swap(0, 1);
        visible.swap(0, 1);
    }
    (uv, visible)
}

/// COCO annotations of one frame.
pub fn annotate(
    frame: &Frame,
    scene: SceneKind,
    width: usize,
    height: usize,
    image_id: i64,
) -> Result<Vec<Annotation>> {
    let [background, raised] = scene.categories();
    let mut ids: Vec<u16> = frame.labels.iter().copied().filter(|&l| l != 0).collect();
    ids.sort_unstable();
    ids.dedup();
    let mut out = Vec::new();
    for id in ids {
        // COCO masks are column-major.
        let mut mask = vec![false; width * height];
        for v in 0..height {
            for u in 0..width {
                if frame.labels[v * width + u] == id {
                    mask[u * height + v] = true;
                }
            }
        }
        let rle = Rle::from_mask(height as u32, width as u32, &mask)?;
        let area = rle.area() as f64;
        if area < 16.0 {
            continue; // slivers at the image edge carry no information
        }
        let bbox = rle.bbox();
        let (category, keypoints) = match id {
            BACKGROUND_TISSUE_ID => (background, None),
            RAISED_TISSUE_ID => (raised, None),
            _ => {
                let set = frame
                    .keypoints
                    .iter()
                    .find(|k| k.instance_id == id)
                    .context("an instrument label without keypoints")?;
                let (uv, visible) = named_by_side(set.instrument, &set.uv, &set.visible);
                let kps = uv
                    .iter()
                    .zip(&visible)
                    .map(|(uv, visible)| {
                        let inside = uv[0] >= 0.0 && uv[1] >= 0.0 && uv[0] < width as f64 && uv[1] < height as f64;
                        match (inside, visible) {
                            (true, true) => Keypoint {
                                x: uv[0],
                                y: uv[1],
                                v: 2.0,
                            },
                            (true, false) => Keypoint {
                                x: uv[0],
                                y: uv[1],
                                v: 1.0,
                            },
                            _ => Keypoint { x: 0.0, y: 0.0, v: 0.0 },
                        }
                    })
                    .collect::<Vec<_>>();
                (set.instrument, Some(kps))
            }
        };
        let num_keypoints = keypoints
            .as_ref()
            .map(|k| k.iter().filter(|k| k.v > 0.0).count() as u32);
        out.push(Annotation {
            id: 0,
            image_id,
            category_id: category_id(category),
            bbox: Some(bbox),
            area,
            iscrowd: false,
            segmentation: Some(Segmentation::Rle { rle, compressed: true }),
            keypoints,
            num_keypoints,
        });
    }
    Ok(out)
}

/// Renders and writes the dataset; returns it (as written to `annotations.json`).
pub fn write_dataset(out: &Path, req: &DatasetRequest) -> Result<CocoDataset> {
    let images_dir = out.join("images");
    std::fs::create_dir_all(&images_dir).with_context(|| format!("cannot create {}", images_dir.display()))?;
    let progress = Progress::new("rendering", req.count);
    let per_image: Vec<Result<(Image, Vec<Annotation>)>> = (0..req.count)
        .into_par_iter()
        .map(|k| {
            let options = world_options(req, k);
            let scene = options.scene;
            let mut world = SimWorld::new(&options)?;
            let frame = world.camera.render_with(false);
            let name = format!("{k:06}");
            let (w, h) = (req.width, req.height);
            imaging::write_png(images_dir.join(format!("{name}.png")), &frame.left_rect)?;
            imaging::write_pfm(
                images_dir.join(format!("{name}_depth.pfm")),
                imaging::FloatView::new(w, h, &frame.depth_m)?,
            )?;
            imaging::write_pfm(
                images_dir.join(format!("{name}_disparity.pfm")),
                imaging::FloatView::new(w, h, &frame.disparity_px)?,
            )?;
            let image_id = k as i64 + 1;
            let annotations = annotate(&frame, scene, w, h, image_id)?;
            progress.tick();
            Ok((
                Image {
                    id: image_id,
                    width: w as u32,
                    height: h as u32,
                    file_name: Some(format!("{name}.png")),
                },
                annotations,
            ))
        })
        .collect();
    let mut dataset = CocoDataset {
        info: Some(serde_json::json!({
            "description": "dissect simulated dataset",
            "seed": req.seed,
            "scenes": format!("{:?}", req.scenes).to_lowercase(),
        })),
        licenses: None,
        images: Vec::with_capacity(req.count),
        categories: categories(),
        annotations: Vec::new(),
    };
    for item in per_image {
        let (image, annotations) = item?;
        dataset.images.push(image);
        for mut a in annotations {
            a.id = dataset.annotations.len() as i64 + 1;
            dataset.annotations.push(a);
        }
    }
    dataset.write(out.join("annotations.json"))?;
    Ok(dataset)
}
