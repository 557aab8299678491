//! Training both networks for two epochs on a handful of tiny drawn images: a seed gives one
//! run, and a run stopped after its first epoch and resumed gives the uninterrupted run's losses
//! and model file, bit for bit; resuming with other options is refused, naming the state file.
//! (The longer runs, which also check that something is learned, are `crates/app/tests/vision.rs`.)

use std::hash::{Hash, Hasher};
use std::path::{Path, PathBuf};

use perception::model::instruments::InstrumentConfig;
use perception::model::sample::{load_dataset, Sample};
use perception::model::train::{
    train, train_instruments, EpochReport, InstrumentTrainOptions, TrainEvent, TrainOptions, ValidationSet,
};
use perception::model::{default_device, weights, NetConfig};

const IMAGES: usize = 5;
const WIDTH: usize = 96;
const HEIGHT: usize = 64;

/// The instrument of image `i`: category id and box `[x, y, w, h]`.
fn instrument(i: usize) -> (u32, [usize; 4]) {
    let category = if i % 2 == 0 { 2 } else { 3 };
    (category, [10 + 8 * i, 8 + 2 * i, 36, 14])
}

/// `IMAGES` images of a liver along the bottom and one instrument (PCH or FBF) each, with
/// their COCO annotations, in a fresh `dir`.
fn dataset(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("dissect-training-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("images")).unwrap();
    let (mut images, mut annotations) = (Vec::new(), Vec::new());
    for i in 0..IMAGES {
        let liver_top = 36 + i;
        let (category, [x0, y0, w, h]) = instrument(i);
        let img = imaging::RgbImage::from_fn(WIDTH, HEIGHT, |x, y| {
            let grain = ((x * 7 + y * 13 + i * 5) % 20) as u8;
            if (x0..x0 + w).contains(&x) && (y0..y0 + h).contains(&y) {
                [170 + grain, 175 + grain, 185]
            } else if y >= liver_top {
                [140 + grain, 40, 45 + grain]
            } else {
                [40, 90 + grain, 60]
            }
        });
        let file = format!("{i}.png");
        imaging::write_png(dir.join("images").join(&file), &img).unwrap();
        images.push(format!(
            r#"{{"id": {}, "width": {WIDTH}, "height": {HEIGHT}, "file_name": "{file}"}}"#,
            i + 1
        ));
        let liver_area = WIDTH * (HEIGHT - liver_top);
        annotations.push(format!(
            r#"{{"id": {}, "image_id": {}, "category_id": 1, "bbox": [0, {liver_top}, {WIDTH}, {}], "area": {liver_area},
                "segmentation": [[0, {liver_top}, {WIDTH}, {liver_top}, {WIDTH}, {HEIGHT}, 0, {HEIGHT}]], "iscrowd": 0}}"#,
            2 * i + 1,
            i + 1,
            HEIGHT - liver_top
        ));
        let (x1, y1, ym) = (x0 + w, y0 + h, y0 + h / 2);
        annotations.push(format!(
            r#"{{"id": {}, "image_id": {}, "category_id": {category}, "bbox": [{x0}, {y0}, {w}, {h}], "area": {},
                "segmentation": [[{x0}, {y0}, {x1}, {y0}, {x1}, {y1}, {x0}, {y1}]], "iscrowd": 0,
                "keypoints": [{}, {}, 2, {}, {}, 2, {}, {ym}, 2, {}, {ym}, 2, {}, {ym}, 2], "num_keypoints": 5}}"#,
            2 * i + 2,
            i + 1,
            w * h,
            x0 + 2,
            y0 + 2,
            x0 + 2,
            y1 - 2,
            x0 + 1,
            x0 + 12,
            x1 - 3
        ));
    }
    let keypoints = r#"["TipLeft", "TipRight", "TipCenter", "Edge", "Head"], "skeleton": []"#;
    let json = format!(
        r#"{{"images": [{}], "annotations": [{}], "categories": [{{"id": 1, "name": "pig_liver"}},
            {{"id": 2, "name": "PCH", "keypoints": {keypoints}}}, {{"id": 3, "name": "FBF", "keypoints": {keypoints}}}]}}"#,
        images.join(", "),
        annotations.join(", ")
    );
    std::fs::write(dir.join("annotations.json"), json).unwrap();
    dir
}

/// 5 images in batches of 2 (the last batch of each epoch a single image), at a learning rate
/// at which the validation score rises in each epoch (each is kept, so the model file written
/// is the last epoch's).
fn image_options() -> TrainOptions {
    TrainOptions {
        epochs: 3,
        batch_size: 2,
        learning_rate: 2e-2,
        warmup_steps: 1,
        seed: 7,
        net: net(),
        ..TrainOptions::default()
    }
}

fn net() -> NetConfig {
    NetConfig {
        channels: [4, 8, 8, 8],
        input_size: [48, 32],
    }
}

/// Each epoch's losses, as bits.
fn losses(reports: &[EpochReport]) -> Vec<(u64, u64, Option<u64>)> {
    reports
        .iter()
        .map(|r| {
            (
                r.class_loss.to_bits(),
                r.keypoint_loss.to_bits(),
                r.mask_loss.map(f64::to_bits),
            )
        })
        .collect()
}

fn bytes(path: &Path) -> Vec<u8> {
    std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// What a run gave, to compare runs of two builds by eye: the losses of its epochs and steps
/// and a hash of its model file.
fn describe(what: &str, reports: &[EpochReport], steps: &[Step], file: &Path) {
    let mut hasher = std::collections::hash_map::DefaultHasher::new();
    bytes(file).hash(&mut hasher);
    eprintln!(
        "{what}: losses {:?}, kept {:?}, scores {:?}, steps {steps:?}, file hash {:016x}",
        losses(reports),
        reports.iter().map(|r| r.kept).collect::<Vec<_>>(),
        reports.iter().map(|r| r.validation.score).collect::<Vec<_>>(),
        hasher.finish()
    );
}

/// A step event: epoch, step, steps per epoch, the loss's bits.
type Step = (usize, usize, usize, u64);

/// An event handler that records the steps in `steps`.
fn recording(steps: &mut Vec<Step>) -> impl FnMut(TrainEvent<'_>) + '_ {
    |e| {
        if let TrainEvent::Step(epoch, step, of, loss) = e {
            steps.push((epoch, step, of, loss.to_bits()));
        }
    }
}

fn loaded(dir: &Path) -> (perception::coco::CocoDataset, Vec<Sample>) {
    let (gt, samples) = load_dataset(dir, net().input_size).unwrap();
    assert_eq!(samples.len(), IMAGES);
    assert!(samples.iter().all(|s| s.instruments.len() == 1), "one instrument each");
    (gt, samples)
}

#[test]
fn the_whole_image_network_trains_reproducibly_and_resumes() {
    let dir = dataset("image");
    let (gt, samples) = loaded(&dir);
    let set = ValidationSet {
        gt: &gt,
        samples: &samples,
    };
    let options = image_options();
    let straight = dir.join("straight.safetensors");
    let mut steps = Vec::new();
    let a = train(&samples, &set, &options, &straight, false, &mut recording(&mut steps)).unwrap();
    describe("whole-image network", &a, &steps, &straight);
    assert_eq!(a.len(), 3);
    assert!(a.iter().all(|r| r.mask_loss.is_none()), "no mask loss");
    assert!(a.iter().all(|r| r.kept), "each epoch is kept (it validates better)");
    let again = dir.join("again.safetensors");
    let b = train(&samples, &set, &options, &again, false, &mut |_| {}).unwrap();
    assert_eq!(losses(&a), losses(&b), "same seed, same losses");
    assert!(bytes(&straight) == bytes(&again), "same seed, same model file");

    let resumed = dir.join("resumed.safetensors");
    let first = TrainOptions {
        stop_after: Some(1),
        ..options.clone()
    };
    let mut resumed_steps = Vec::new();
    let part = train(
        &samples,
        &set,
        &first,
        &resumed,
        false,
        &mut recording(&mut resumed_steps),
    )
    .unwrap();
    assert_eq!(part.len(), 1, "stopped after one epoch");
    let numbers = |s: &[Step]| s.iter().map(|&(e, n, of, _)| (e, n, of)).collect::<Vec<_>>();
    assert_eq!(
        numbers(&resumed_steps),
        [(1, 1, 3), (1, 2, 3), (1, 3, 3)],
        "one epoch's steps"
    );
    let c = train(
        &samples,
        &set,
        &options,
        &resumed,
        true,
        &mut recording(&mut resumed_steps),
    )
    .unwrap();
    assert_eq!(losses(&a), losses(&c), "a resumed run continues where it stopped");
    assert_eq!(steps, resumed_steps, "the same steps");
    assert_eq!(
        a.iter().map(|r| r.kept).collect::<Vec<_>>(),
        c.iter().map(|r| r.kept).collect::<Vec<_>>()
    );
    assert!(
        bytes(&straight) == bytes(&resumed),
        "a resumed run writes the same model file"
    );

    let other = TrainOptions {
        seed: 8,
        ..options.clone()
    };
    let e = train(&samples, &set, &other, &resumed, true, &mut |_| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("state.json") && e.contains("seed 7"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_instrument_stage_trains_reproducibly_and_resumes() {
    let dir = dataset("stage");
    let (gt, samples) = loaded(&dir);
    let set = ValidationSet {
        gt: &gt,
        samples: &samples,
    };
    // A base that finds something. (Its keypoint AP stays 0 in these three epochs of the stage,
    // so the validation score does not move and the first epoch is the one kept: the later
    // epochs' weights are checked by the losses they give.)
    let base = dir.join("base.safetensors");
    train(&samples, &set, &image_options(), &base, false, &mut |_| {}).unwrap();
    // 5 crops in batches of 3, with the training augmentation (its generators are seeded).
    let options = InstrumentTrainOptions {
        epochs: 3,
        batch_size: 3,
        learning_rate: 2e-2,
        warmup_steps: 1,
        seed: 5,
        net: InstrumentConfig {
            channels: [4, 8, 8, 8],
            crop_size: 32,
        },
        ..InstrumentTrainOptions::default()
    };
    let straight = dir.join("straight.safetensors");
    let mut steps = Vec::new();
    let a = train_instruments(
        &samples,
        &set,
        &base,
        &options,
        &straight,
        false,
        &mut recording(&mut steps),
    )
    .unwrap();
    describe("instrument stage", &a, &steps, &straight);
    assert_eq!(a.len(), 3);
    assert!(a.iter().all(|r| r.mask_loss.is_some()), "a mask loss");
    assert!(a[0].kept, "the first epoch is kept");
    let (_, info) = weights::load(&straight, &default_device()).unwrap();
    assert_eq!(info.net, net(), "the whole-image network is the base's");
    assert_eq!(info.instruments, Some(options.net.clone()));

    let resumed = dir.join("resumed.safetensors");
    let first = InstrumentTrainOptions {
        stop_after: Some(1),
        ..options.clone()
    };
    let mut resumed_steps = Vec::new();
    let part = train_instruments(
        &samples,
        &set,
        &base,
        &first,
        &resumed,
        false,
        &mut recording(&mut resumed_steps),
    );
    assert_eq!(part.unwrap().len(), 1, "stopped after one epoch");
    let b = train_instruments(
        &samples,
        &set,
        &base,
        &options,
        &resumed,
        true,
        &mut recording(&mut resumed_steps),
    )
    .unwrap();
    assert_eq!(losses(&a), losses(&b), "a resumed run continues where it stopped");
    assert_eq!(steps, resumed_steps, "the same steps");
    assert_eq!(steps.len(), 6, "two steps an epoch");
    assert_eq!(
        a.iter().map(|r| r.kept).collect::<Vec<_>>(),
        b.iter().map(|r| r.kept).collect::<Vec<_>>()
    );
    assert!(
        bytes(&straight) == bytes(&resumed),
        "a resumed run writes the same model file"
    );

    let other = InstrumentTrainOptions {
        learning_rate: 1e-3,
        ..options.clone()
    };
    let e = train_instruments(&samples, &set, &base, &other, &resumed, true, &mut |_| {})
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("instruments_state.json") && e.contains("other options"),
        "{e}"
    );
    std::fs::remove_dir_all(&dir).ok();
}
