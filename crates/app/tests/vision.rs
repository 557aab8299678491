//! The perception model end to end on simulator data: a short training run measurably improves
//! AP on a tiny dataset, and the shipped default model meets an accuracy floor on freshly
//! rendered images (seeds never used for training).

use std::path::{Path, PathBuf};

use app::sim_dataset::{write_dataset, DatasetRequest, SceneChoice};
use perception::coco::rle::bbox_iou;
use perception::coco::{evaluate_summary, CocoDataset, EvalParams, IouType};
use perception::model::crops::CropAugment;
use perception::model::instruments::{keypoint_point, InstrumentConfig};
use perception::model::sample::{load_dataset, Sample};
use perception::model::train::{
    relative_keypoint_error, seeded_net, train, train_instruments, validate, validate_image_net,
    InstrumentTrainOptions, StageValidation, TrainOptions, ValidationSet,
};
use perception::model::{jaw_tips_out_of_side_order, Class};
use perception::model::{weights, NetConfig};

fn temp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("dissect-vision-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A dataset of `count` simulated images (both scenes, 320x256) from `seed` in `dir/data`, the
/// small whole-image network the stage tests put under the stage, and that network untrained
/// in `dir/base.safetensors` (the stage learns from ground-truth crops; validation runs the
/// whole model).
fn stage_fixture(dir: &Path, count: usize, seed: u64) -> (NetConfig, CocoDataset, Vec<Sample>, PathBuf) {
    let request = DatasetRequest {
        scenes: SceneChoice::Both,
        count,
        seed,
        width: 320,
        height: 256,
    };
    write_dataset(&dir.join("data"), &request).unwrap();
    let net = NetConfig {
        channels: [4, 8, 8, 8],
        input_size: [80, 64],
    };
    let (gt, samples) = load_dataset(&dir.join("data"), net.input_size).unwrap();
    let base = dir.join("base.safetensors");
    weights::save_image_net(
        &base,
        &seeded_net(&net, 1, &perception::model::default_device()),
        &weights::ModelInfo::new(net.clone(), serde_json::Value::Null),
    )
    .unwrap();
    (net, gt, samples, base)
}

/// The small instrument stage the stage tests train.
fn tiny_stage() -> InstrumentConfig {
    InstrumentConfig {
        channels: [8, 8, 16, 16],
        crop_size: 48,
    }
}

#[test]
fn a_short_training_run_improves_ap_on_a_tiny_dataset() {
    let dir = temp("train");
    let request = |count, seed| DatasetRequest {
        scenes: SceneChoice::Both,
        count,
        seed,
        width: 320,
        height: 256,
    };
    write_dataset(&dir.join("train"), &request(24, 11)).unwrap();
    write_dataset(&dir.join("val"), &request(6, 12)).unwrap();
    let net = NetConfig {
        channels: [8, 16, 16, 24],
        input_size: [160, 128],
    };
    let options = TrainOptions {
        epochs: 12,
        batch_size: 4,
        learning_rate: 5e-3,
        warmup_steps: 4,
        seed: 5,
        net: net.clone(),
        ..TrainOptions::default()
    };
    let (_, train_set) = load_dataset(&dir.join("train"), net.input_size).unwrap();
    let (val_gt, val_set) = load_dataset(&dir.join("val"), net.input_size).unwrap();
    let set = ValidationSet {
        gt: &val_gt,
        samples: &val_set,
    };
    let device = perception::model::default_device();
    let before = validate_image_net(&seeded_net(&net, options.seed, &device), &net, &set).unwrap();
    let out = dir.join("model.safetensors");
    let reports = train(&train_set, &set, &options, &out, false, &mut |_| {}).unwrap();
    // Tissue segmentation is what a few dozen steps can learn.
    let segm: Vec<f64> = reports.iter().map(|r| r.validation.segm_ap).collect();
    let after = segm.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    eprintln!("validation segm AP before {:.3}, per epoch {segm:?}", before.segm_ap);
    assert!(
        after > before.segm_ap + 0.05,
        "segm AP {:.3} -> {after:.3}",
        before.segm_ap
    );
    assert!(out.exists(), "the best epoch was written");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn training_is_deterministic_and_resumes_where_it_stopped() {
    let dir = temp("resume");
    let request = DatasetRequest {
        scenes: SceneChoice::Both,
        count: 6,
        seed: 21,
        width: 160,
        height: 128,
    };
    write_dataset(&dir.join("data"), &request).unwrap();
    let net = NetConfig {
        channels: [4, 8, 8, 8],
        input_size: [80, 64],
    };
    let options = |epochs| TrainOptions {
        epochs,
        batch_size: 3,
        seed: 9,
        net: net.clone(),
        ..TrainOptions::default()
    };
    let (gt, samples) = load_dataset(&dir.join("data"), net.input_size).unwrap();
    let set = ValidationSet {
        gt: &gt,
        samples: &samples,
    };
    // Two runs at once, in two threads of this process: burn draws the initial weights from one
    // global generator, and each run must take its own draws whatever the other does meanwhile.
    let straight = dir.join("straight.safetensors");
    let again = dir.join("again.safetensors");
    let (a, b) = std::thread::scope(|s| {
        let other = s.spawn(|| train(&samples, &set, &options(3), &again, false, &mut |_| {}).unwrap());
        let a = train(&samples, &set, &options(3), &straight, false, &mut |_| {}).unwrap();
        (a, other.join().unwrap())
    });
    let losses = |r: &[perception::model::train::EpochReport]| {
        r.iter().map(|e| (e.class_loss, e.keypoint_loss)).collect::<Vec<_>>()
    };
    // "The same" is bit for bit: the losses and the model file's bytes.
    let same = |x: &[(f64, f64)], y: &[(f64, f64)]| x == y;
    let bytes = |p: &Path| std::fs::read(p).unwrap();
    assert!(
        same(&losses(&a), &losses(&b)),
        "same seed, same run: {:?} vs {:?}",
        losses(&a),
        losses(&b)
    );
    assert!(bytes(&straight) == bytes(&again), "same seed, same model file");
    // Stop after 2 epochs, resume to 3: the same as 3 in one go.
    let resumed = dir.join("resumed.safetensors");
    let first_part = TrainOptions {
        stop_after: Some(2),
        ..options(3)
    };
    train(&samples, &set, &first_part, &resumed, false, &mut |_| {}).unwrap();
    let c = train(&samples, &set, &options(3), &resumed, true, &mut |_| {}).unwrap();
    assert_eq!(c.len(), 3);
    assert!(
        same(&losses(&a), &losses(&c)),
        "resumed run continues: {:?} vs {:?}",
        losses(&a),
        losses(&c)
    );
    assert!(
        bytes(&straight) == bytes(&resumed),
        "a resumed run writes the same model file"
    );
    let other_seed = train(
        &samples,
        &set,
        &TrainOptions { seed: 10, ..options(3) },
        &dir.join("o.safetensors"),
        false,
        &mut |_| {},
    )
    .unwrap();
    assert!(!same(&losses(&a), &losses(&other_seed)), "another seed, another run");
    // Resuming with other options is refused, naming the state file.
    let other = TrainOptions { seed: 10, ..options(3) };
    let e = train(&samples, &set, &other, &resumed, true, &mut |_| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("state.json") && e.contains("seed 9"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_instrument_stage_learns_on_a_tiny_dataset_and_resumes() {
    let dir = temp("stage");
    let (net, gt, samples, base) = stage_fixture(&dir, 16, 31);
    assert!(
        samples.iter().map(|s| s.instruments.len()).sum::<usize>() >= 8,
        "instruments drawn"
    );
    let set = ValidationSet {
        gt: &gt,
        samples: &samples,
    };
    let options = |epochs| InstrumentTrainOptions {
        epochs,
        batch_size: 6,
        learning_rate: 1e-2,
        warmup_steps: 3,
        class_weight: InstrumentTrainOptions::default().class_weight,
        mask_weight: 1.0,
        seed: 4,
        net: tiny_stage(),
        augment: CropAugment::none(),
        stop_after: None,
        device: Default::default(),
    };
    let out = dir.join("staged.safetensors");
    // The first 15 epochs of the same run, at the same time in another thread (each must take
    // its own draws of the initial weights), stopped there to be resumed below.
    let resumed = dir.join("resumed.safetensors");
    let part = InstrumentTrainOptions {
        stop_after: Some(15),
        ..options(60)
    };
    let a = std::thread::scope(|s| {
        s.spawn(|| train_instruments(&samples, &set, &base, &part, &resumed, false, &mut |_| {}).unwrap());
        train_instruments(&samples, &set, &base, &options(60), &out, false, &mut |_| {}).unwrap()
    });
    let first = &a[0];
    let last = a.last().unwrap();
    eprintln!(
        "class loss {:.3} -> {:.3}, keypoint error {:.2} -> {:.2} cells",
        first.class_loss, last.class_loss, first.keypoint_loss, last.keypoint_loss
    );
    // An epoch here is a few steps, so one epoch's loss is noisy (+-0.4 cells): the first five
    // and the last ten are averaged (4.4 to 3.3 cells here; after 40 epochs the fall, 4.4 to
    // 4.0, was within the noise of the draws).
    let mean =
        |r: &[perception::model::train::EpochReport]| r.iter().map(|r| r.keypoint_loss).sum::<f64>() / r.len() as f64;
    let (early, late) = (mean(&a[..5]), mean(&a[a.len() - 10..]));
    assert!(late < 0.9 * early, "keypoints learned: {late} late, {early} early");
    assert!(last.class_loss < 0.8 * first.class_loss, "classes learned");
    let mask_loss = |r: &[perception::model::train::EpochReport]| {
        r.iter().map(|r| r.mask_loss.expect("a mask loss")).sum::<f64>() / r.len() as f64
    };
    let (early, late) = (mask_loss(&a[..5]), mask_loss(&a[a.len() - 10..]));
    assert!(late < 0.7 * early, "masks learned: {late} late, {early} early");
    let (_, info) = weights::load(&out, &perception::model::default_device()).unwrap();
    assert_eq!(info.instruments, Some(options(60).net));
    assert_eq!(info.net, net, "the whole-image network is the base's");
    // Stopped after 15 of 60 epochs and resumed: the same run, bit for bit.
    let b = train_instruments(&samples, &set, &base, &options(60), &resumed, true, &mut |_| {}).unwrap();
    assert_eq!(b.len(), 60);
    for (x, y) in a.iter().zip(&b) {
        assert!(
            (x.class_loss, x.keypoint_loss, x.mask_loss) == (y.class_loss, y.keypoint_loss, y.mask_loss),
            "epoch {}: {:?} vs {:?}",
            x.epoch,
            (x.class_loss, x.keypoint_loss, x.mask_loss),
            (y.class_loss, y.keypoint_loss, y.mask_loss)
        );
    }
    assert!(
        std::fs::read(&out).unwrap() == std::fs::read(&resumed).unwrap(),
        "a resumed run writes the same model file"
    );
    let e = train_instruments(&samples, &set, &base, &options(41), &resumed, true, &mut |_| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("instruments_state.json"), "{e}");
    // A state written before the stage was kept by its validation score (its best score a
    // negated keypoint error) is not resumed: its next epoch would always look better.
    let state_path = dir.join("resumed.safetensors.train/instruments_state.json");
    let mut state: serde_json::Value = serde_json::from_slice(&std::fs::read(&state_path).unwrap()).unwrap();
    assert_eq!(state["kept_by"], "validation_score");
    let state = state.as_object_mut().unwrap();
    state.remove("kept_by");
    state.insert("best_score".into(), (-0.02).into());
    std::fs::write(&state_path, serde_json::to_vec(&state).unwrap()).unwrap();
    let e = train_instruments(&samples, &set, &base, &options(60), &resumed, true, &mut |_| {})
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("instruments_state.json") && e.contains("median error"),
        "{e}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// Frames the shipped model meets in the tests below.
const FRESH_FRAMES: usize = 8;

#[test]
fn validating_the_stage_from_first_looks_gives_the_figures_of_validating_afresh() {
    let dir = fresh_frames("stage-validation", 777_003, FRESH_FRAMES);
    let device = perception::model::default_device();
    let (whole, info) = weights::shipped_model().unwrap();
    let (gt, samples) = load_dataset(&dir, info.net.input_size).unwrap();
    let set = ValidationSet {
        gt: &gt,
        samples: &samples,
    };
    let shipped = whole.stage.clone();
    let untrained = perception::model::instruments::InstrumentNet::new(&InstrumentConfig::default(), &device);
    let mut from_first_looks = StageValidation::default();
    let mut figures = Vec::new();
    for stage in [&shipped, &untrained, &shipped] {
        let whole = perception::model::Model {
            image: whole.image.clone(),
            stage: stage.clone(),
        };
        let cached = from_first_looks.validate(&whole, &info.net, &set).unwrap();
        assert_eq!(cached, validate(&whole, &info.net, &set).unwrap());
        figures.push(cached);
    }
    assert_ne!(
        figures[0].keypoint_error, figures[1].keypoint_error,
        "each stage's own readings"
    );
    assert_eq!(figures[0], figures[2]);
}

/// A dataset of `count` camera-sized frames of both scenes, from `seed` (far from the seeds
/// the shipped model was trained and validated on), in a fresh `temp(name)` folder.
fn fresh_frames(name: &str, seed: u64, count: usize) -> PathBuf {
    let dir = temp(name);
    let request = DatasetRequest {
        scenes: SceneChoice::Both,
        count,
        seed,
        width: 640,
        height: 512,
    };
    write_dataset(&dir, &request).unwrap();
    dir
}

#[test]
fn the_shipped_model_meets_its_floor_on_fresh_images() {
    let dir = fresh_frames("shipped", 777_001, FRESH_FRAMES);
    let predictor = app::vision::load_predictor(None).unwrap();
    let images: Vec<PathBuf> = (0..FRESH_FRAMES)
        .map(|k| dir.join(format!("images/{k:06}.png")))
        .collect();
    let out = dir.join("dt.json");
    app::vision::run_prediction(&predictor, &images, &out, None, Some(&dir.join("annotations.json"))).unwrap();
    let gt = CocoDataset::read(dir.join("annotations.json")).unwrap();
    let dt = perception::coco::read_detections(&out, &gt).unwrap();
    let segm = evaluate_summary(&gt, &dt, &EvalParams::new(IouType::Segm)).unwrap();
    let bbox = evaluate_summary(&gt, &dt, &EvalParams::new(IouType::Bbox)).unwrap();
    let tissue_ap: Vec<(String, f64)> = segm
        .per_category
        .iter()
        .filter(|c| c.name.starts_with("pig_") || c.name.starts_with("chicken_"))
        .map(|c| (c.name.clone(), c.ap))
        .collect();
    eprintln!(
        "shipped model on 8 fresh images: tissue segm AP {tissue_ap:?}, segm {:.3}, bbox {:.3}",
        segm.stats[0].value, bbox.stats[0].value
    );
    // A CI-sized floor under what the model scores on 200 fresh images (tissue segm AP
    // 0.93-1.00; 0.88-1.00 on these 8): every tissue present is segmented.
    assert_eq!(tissue_ap.len(), 4, "both scenes drawn");
    for (name, ap) in &tissue_ap {
        assert!(*ap >= 0.8, "{name}: segm AP {ap:.3}");
    }
    assert!(bbox.stats[0].value >= 0.4, "box AP {:.3}", bbox.stats[0].value);
    // The instrument stage: keypoints within a fraction of the instrument's size (median 2.6%
    // on the validation set, 2.3% here; the whole-image network's votes alone were 56-75% off).
    let keypoint_error = relative_keypoint_error(&gt, &dt);
    eprintln!(
        "median keypoint error {:.1}% of the instrument's size",
        keypoint_error * 100.0
    );
    assert!(keypoint_error < 0.2, "median keypoint error {keypoint_error:.3}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_shipped_stages_forceps_tips_are_named_by_side_as_the_datasets_name_them() {
    // (96 frames: about one in three shows a forceps the stage reads, and the stage shipped on
    // 2026-12-18 reads most of them the right way round: 48 frames gave one renamed forceps
    // that matched a true one.)
    let dir = fresh_frames("jaw-names", 779_201, 12 * FRESH_FRAMES);
    let named = app::vision::load_predictor(None).unwrap();
    assert!(named.options.name_jaws_by_side, "on by default");
    let mut as_read = app::vision::load_predictor(None).unwrap();
    as_read.options.name_jaws_by_side = false;
    let (_, samples) = load_dataset(&dir, named.config.input_size).unwrap();
    let points = |i: &perception::model::Instrument| i.points.to_coco().each_ref().map(keypoint_point);
    // Of the renamed forceps that match a true one: how far their two tips are from the
    // truth's, renamed and as read, summed (a count of those closer against those farther
    // weighs a swap of two tips a pixel apart as much as one that puts both on the right
    // jaws; on the validation and test images, with the stage shipped on 2026-12-18, the
    // counts were 3 against 5 and 10 against 5, the summed errors 93 against 174 px and 717
    // against 755).
    let (mut renamed, mut matched, mut named_error, mut read_error) = (0, 0, 0.0, 0.0);
    for sample in &samples {
        let first = named.first_look(&sample.rgb, sample.image());
        let a = named.finish(sample.image(), first.clone());
        let b = as_read.finish(sample.image(), first);
        assert_eq!(a.instruments.len(), b.instruments.len());
        for (x, y) in a.instruments.iter().zip(&b.instruments) {
            let forceps = x.class.jaws_are_named_by_side();
            if forceps {
                assert!(!jaw_tips_out_of_side_order(&points(x)), "image {}", sample.image_id);
            }
            if x.points == y.points {
                continue;
            }
            let (xk, yk) = (x.points.to_coco(), y.points.to_coco());
            let tips_swapped = xk[0] == yk[1] && xk[1] == yk[0];
            assert!(
                forceps && tips_swapped,
                "image {}: only a forceps' tips are renamed",
                sample.image_id
            );
            assert_eq!(xk[2..], yk[2..]);
            renamed += 1;
            let truth = sample.instruments.iter().find(|t| {
                Class::from_index(t.class).is_some_and(Class::jaws_are_named_by_side)
                    && bbox_iou(&t.bbox, &x.bbox, false) >= 0.5
            });
            if let Some(t) = truth {
                let error = |i: &perception::model::Instrument| -> f64 {
                    let ik = i.points.to_coco();
                    (0..2)
                        .filter(|&k| t.keypoints[k].v > 0.0)
                        .map(|k| (ik[k].x - t.keypoints[k].x).hypot(ik[k].y - t.keypoints[k].y))
                        .sum()
                };
                matched += 1;
                named_error += error(x);
                read_error += error(y);
            }
        }
    }
    eprintln!(
        "{renamed} forceps renamed, {matched} matching a true one: their tips {named_error:.1} px from the truth's renamed, {read_error:.1} as read"
    );
    assert!(
        matched >= 3,
        "{matched} renamed forceps match a true one: too few to show anything"
    );
    assert!(
        named_error < read_error,
        "{named_error:.1} px renamed against {read_error:.1} as read"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_shipped_stages_mirrored_looks_place_the_keypoints_closer_to_the_truth() {
    let dir = fresh_frames("mirrored-looks", 779_301, FRESH_FRAMES);
    let both = app::vision::load_predictor(None).unwrap();
    assert!(both.options.mirrored_looks, "on by default");
    let mut plain = app::vision::load_predictor(None).unwrap();
    plain.options.mirrored_looks = false;
    let (_, samples) = load_dataset(&dir, both.config.input_size).unwrap();
    // Each labelled keypoint's distance from the truth over the instrument's size, for the
    // true instruments found (box IoU at least 0.5).
    let (mut with, mut without) = (Vec::new(), Vec::new());
    for sample in &samples {
        let first = both.first_look(&sample.rgb, sample.image());
        let a = both.finish(sample.image(), first.clone());
        let b = plain.finish(sample.image(), first);
        for t in &sample.instruments {
            let found = |p: &perception::model::Prediction| {
                p.instruments
                    .iter()
                    .find(|i| bbox_iou(&i.bbox, &t.bbox, false) >= 0.5)
                    .map(|i| i.points.to_coco())
            };
            let (Some(x), Some(y)) = (found(&a), found(&b)) else {
                continue;
            };
            let size = (t.mask.bits.iter().filter(|&&b| b).count().max(1) as f64).sqrt();
            for k in (0..5).filter(|&k| t.keypoints[k].v > 0.0) {
                let off =
                    |p: &perception::coco::Keypoint| (p.x - t.keypoints[k].x).hypot(p.y - t.keypoints[k].y) / size;
                with.push(off(&x[k]));
                without.push(off(&y[k]));
            }
        }
    }
    // Keypoint by keypoint: a median over a few dozen keypoints moves by noise (with the
    // stage shipped before this one, 1.28% of the size with the mirrored looks against 1.24%
    // without on these frames, 1.82% against 2.33% on three times as many).
    let closer = with.iter().zip(&without).filter(|(a, b)| a < b).count();
    let farther = with.iter().zip(&without).filter(|(a, b)| a > b).count();
    eprintln!(
        "{} keypoints: {closer} closer to the truth with mirrored looks, {farther} farther",
        with.len()
    );
    assert!(with.len() >= 20, "{} keypoints", with.len());
    assert!(closer > farther, "{closer} closer, {farther} farther");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_blob_in_which_the_shipped_stage_sees_no_instrument_is_dropped() {
    let dir = fresh_frames("stage-drops", 779_101, FRESH_FRAMES);
    let predictor = app::vision::load_predictor(None).unwrap();
    let (_, samples) = load_dataset(&dir, predictor.config.input_size).unwrap();
    let side = 40;
    let mut tried = 0;
    for sample in &samples {
        let [w, h] = sample.full_size;
        let first = predictor.first_look(&sample.rgb, sample.image());
        let Some(found) = first.instruments.first() else {
            continue;
        };
        // A square of tissue with no instrument pixel within a square's side of it.
        let clear = |x0: usize, y0: usize| {
            (y0.saturating_sub(side)..(y0 + 2 * side).min(h)).all(|y| {
                (x0.saturating_sub(side)..(x0 + 2 * side).min(w)).all(|x| {
                    let class = sample.classes[y * w + x] as usize;
                    !Class::from_index(class).is_some_and(Class::is_instrument)
                        && (class != 0 || !(x0..x0 + side).contains(&x))
                })
            })
        };
        // (Away from the image's edges, where the vignette darkens tissue to an instrument's
        // grey.)
        let Some((x0, y0)) = (2..(h - 3 * side) / 20)
            .flat_map(|j| (2..(w - 3 * side) / 20).map(move |i| (20 * i, 20 * j)))
            .find(|&(x, y)| clear(x, y))
        else {
            continue;
        };
        // The first network's blob of the instrument it found, moved onto that tissue.
        let mut blob = found.clone();
        blob.bbox = [x0 as f64, y0 as f64, side as f64, side as f64];
        blob.mask = (0..w * h)
            .map(|k| (x0..x0 + side).contains(&(k % w)) && (y0..y0 + side).contains(&(k / w)))
            .collect();
        blob.area = side * side;
        let mut with_blob = first.clone();
        with_blob.instruments.push(blob);
        let expected = predictor.finish(sample.image(), first);
        let got = predictor.finish(sample.image(), with_blob.clone());
        let boxes =
            |p: &perception::model::Prediction| p.instruments.iter().map(|i| (i.bbox, i.area)).collect::<Vec<_>>();
        assert_eq!(
            boxes(&got),
            boxes(&expected),
            "image {}: blob at {x0}, {y0}",
            sample.image_id
        );
        assert!(got.instruments == expected.instruments, "image {}", sample.image_id);
        tried += 1;
    }
    assert!(tried >= 4, "{tried} frames with a clear square");
    std::fs::remove_dir_all(&dir).ok();
}

/// Training on a GPU backend follows training on the CPU: from the same initial weights (drawn
/// from the seed on the CPU whatever the device), the same steps give the same losses within
/// rounding, for both networks (burn's convolutions there, `perception::model::conv3x3`'s
/// here). Built only with the `wgpu` feature, and run where wgpu finds an adapter; any Vulkan
/// driver will do, a GPU's or Mesa's lavapipe on the CPU (Debian: `apt-get install
/// mesa-vulkan-drivers`):
/// `cargo test --release -p dissect-app --features wgpu --test vision training_on_wgpu`.
#[cfg(feature = "wgpu")]
#[test]
fn training_on_wgpu_follows_training_on_the_cpu() {
    use perception::model::TrainDevice;
    let dir = temp("wgpu");
    let (net, gt, samples, base) = stage_fixture(&dir, 8, 41);
    let set = ValidationSet {
        gt: &gt,
        samples: &samples,
    };
    let whole = |device: TrainDevice| {
        let options = TrainOptions {
            epochs: 3,
            batch_size: 4,
            seed: 3,
            net: net.clone(),
            device,
            ..TrainOptions::default()
        };
        let out = dir.join(format!("whole-{device}.safetensors"));
        train(&samples, &set, &options, &out, false, &mut |_| {}).unwrap()
    };
    let stage = |device: TrainDevice| {
        let options = InstrumentTrainOptions {
            epochs: 3,
            batch_size: 6,
            seed: 4,
            net: tiny_stage(),
            augment: CropAugment::none(),
            device,
            ..InstrumentTrainOptions::default()
        };
        let out = dir.join(format!("stage-{device}.safetensors"));
        train_instruments(&samples, &set, &base, &options, &out, false, &mut |_| {}).unwrap()
    };
    let losses = |r: &[perception::model::train::EpochReport]| {
        r.iter()
            .map(|e| [e.class_loss, e.keypoint_loss, e.mask_loss.unwrap_or(0.0)])
            .collect::<Vec<_>>()
    };
    for (what, cpu, gpu) in [
        (
            "whole-image",
            losses(&whole(TrainDevice::Flex)),
            losses(&whole(TrainDevice::Wgpu)),
        ),
        (
            "stage",
            losses(&stage(TrainDevice::Flex)),
            losses(&stage(TrainDevice::Wgpu)),
        ),
    ] {
        eprintln!("{what}: cpu {cpu:?}\n{what}: gpu {gpu:?}");
        for (epoch, (c, g)) in cpu.iter().zip(&gpu).enumerate() {
            for (a, b) in c.iter().zip(g) {
                // Measured on Mesa's lavapipe (2026-12-18): within 1.3e-7 of the CPU's, relative,
                // over all three epochs of both networks.
                assert!(
                    (a - b).abs() <= 1e-5 * a.abs().max(1e-3),
                    "{what} epoch {}: cpu {c:?}, gpu {g:?}",
                    epoch + 1
                );
            }
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}
