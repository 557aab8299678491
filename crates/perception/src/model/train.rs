//! Training from scratch: Adam with a short warm-up and a cosine decay, class-weighted
//! cross-entropy on the per-cell classes plus the mean absolute error of the keypoint offsets
//! predicted near each keypoint, plus a weighted binary cross-entropy on which cells are near
//! it (hundreds of cells learn each keypoint, not a few peak cells as with heatmaps, which
//! did not learn within this training budget), fresh
//! augmentation of every sample in every epoch, COCO validation after each epoch (segm, bbox
//! and keypoint AP with this crate's evaluator) and the best epoch kept.
//!
//! Determinism: the weights are initialised from the seed, each epoch's order and each
//! sample's augmentation come from generators seeded by `(seed, epoch, index)`, and batches are
//! assembled in a fixed order, so a seed reproduces a run, and because nothing depends on what
//! ran before an epoch except the saved state, a resumed run continues where it stopped. The one
//! exception: burn's multi-threaded sums may round differently in the last bits from run to
//! run, so two runs agree to about 1e-3 relative in their losses, not bit for bit.
//!
//! Files: the best model at `OUT` (safetensors, see [`super::weights`]); the resumable state in
//! `OUT.train/` (`last.bpk`: the newest weights with their parameter ids, `optimizer.bpk`:
//! Adam's moments, `state.json`: epoch, best score, history, options).

use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Instant;

use burn::optim::{AdamConfig, GradientsParams};
use burn::prelude::*;
use burn::store::{BurnpackStore, ModuleSnapshot};
use burn::tensor::activation::{log_sigmoid, log_softmax};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::augment::{augment, AugmentOptions};
use super::infer::to_detections;
use super::net::{Net, NetConfig};
use super::sample::Sample;
use super::weights::{self, ModelInfo};
use super::{CLASS_COUNT, KEYPOINT_COUNT, NEAR_PLANE, OFFSET_PLANE};
use crate::coco::{evaluate_summary, CocoDataset, EvalParams, IouType};
use crate::{PerceptionError, Result};

/// How to train.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainOptions {
    pub epochs: usize,
    pub batch_size: usize,
    /// Peak learning rate (after warm-up).
    pub learning_rate: f64,
    /// Steps of linear warm-up.
    pub warmup_steps: usize,
    pub seed: u64,
    pub net: NetConfig,
    /// Weight of the keypoint-nearness loss (weighted binary cross-entropy) against the class
    /// loss.
    pub near_weight: f64,
    /// Weight of the keypoint-offset loss (mean absolute error in offset units).
    pub keypoint_weight: f64,
    /// Weight of instrument cells in the class loss (tissue and empty cells weigh 1):
    /// instruments cover a few percent of an image.
    pub instrument_weight: f64,
    #[serde(skip, default = "AugmentOptions::training")]
    pub augment: AugmentOptions,
    /// Stop (resumably) after this many epochs of the schedule, e.g. to split a long run.
    #[serde(skip)]
    pub stop_after: Option<usize>,
    /// Start from this model file's weights instead of a seeded initialisation (fine-tuning;
    /// the optimiser and schedule start afresh).
    #[serde(default)]
    pub init: Option<PathBuf>,
}

impl Default for TrainOptions {
    fn default() -> Self {
        Self {
            epochs: 12,
            batch_size: 8,
            learning_rate: 3e-3,
            warmup_steps: 40,
            seed: 1,
            net: NetConfig::default(),
            near_weight: 1.0,
            keypoint_weight: 5.0,
            instrument_weight: 3.0,
            augment: AugmentOptions::training(),
            stop_after: None,
            init: None,
        }
    }
}

/// Validation figures of one epoch (COCO AP at IoU/OKS 0.50:0.95, all areas).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Validation {
    pub segm_ap: f64,
    pub bbox_ap: f64,
    pub keypoints_ap: f64,
    /// Per category: segmentation AP for tissues, keypoint AP for instruments.
    pub per_category: Vec<(String, f64)>,
    /// What "best" means: the mean of the three APs.
    pub score: f64,
}

/// One epoch's report.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpochReport {
    pub epoch: usize,
    pub class_loss: f64,
    /// Mean absolute keypoint-offset error, in offset units of 32 output cells.
    pub keypoint_loss: f64,
    pub seconds: f64,
    pub validation: Validation,
    /// Whether this epoch became the kept model.
    pub kept: bool,
}

/// What training tells its caller while it runs.
pub enum TrainEvent<'a> {
    /// A step finished: `(epoch, step in epoch, steps per epoch, loss)`.
    Step(usize, usize, usize, f64),
    /// An epoch finished and was validated.
    Epoch(&'a EpochReport),
}

/// The resumable state next to the model.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct State {
    options: TrainOptions,
    epochs_done: usize,
    best_score: f64,
    history: Vec<EpochReport>,
}

/// A validation set: ground truth and its samples.
pub struct ValidationSet<'a> {
    pub gt: &'a CocoDataset,
    pub samples: &'a [Sample],
}

/// The folder holding the resumable state of a model written to `out`.
pub fn state_dir(out: &Path) -> PathBuf {
    let mut name = out.file_name().map(|n| n.to_os_string()).unwrap_or_default();
    name.push(".train");
    out.with_file_name(name)
}

/// Burn seeds one global generator; this keeps seeding and initialisation together.
static INIT: Mutex<()> = Mutex::new(());

/// A network initialised from `seed`.
pub fn seeded_net(config: &NetConfig, seed: u64, device: &Device) -> Net {
    let _guard = INIT.lock().unwrap_or_else(|e| e.into_inner());
    device.seed(seed);
    Net::new(config, device)
}

fn mix(seed: u64, a: u64, b: u64) -> u64 {
    // SplitMix64-style mixing: distinct streams per (seed, a, b).
    let mut z = seed ^ a.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ b.wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn learning_rate(options: &TrainOptions, step: usize, total: usize) -> f64 {
    let peak = options.learning_rate;
    if step < options.warmup_steps {
        return peak * (step + 1) as f64 / options.warmup_steps as f64;
    }
    let t = (step - options.warmup_steps) as f64 / (total.saturating_sub(options.warmup_steps)).max(1) as f64;
    let floor = 0.03 * peak;
    floor + 0.5 * (peak - floor) * (1.0 + (std::f64::consts::PI * t.min(1.0)).cos())
}

/// Trains on `train`, validating on `validation` after each epoch, writing the best model to
/// `out`. With `resume`, continues from the state saved next to `out` (which must have been
/// made with the same options).
pub fn train(
    train: &[Sample],
    validation: &ValidationSet<'_>,
    options: &TrainOptions,
    out: &Path,
    resume: bool,
    on_event: &mut dyn FnMut(TrainEvent<'_>),
) -> Result<Vec<EpochReport>> {
    if train.is_empty() {
        return Err(PerceptionError::Training("no training images".into()));
    }
    if options.batch_size == 0 || options.epochs == 0 {
        return Err(PerceptionError::Training(format!(
            "epochs {} and batch size {} must both be positive",
            options.epochs, options.batch_size
        )));
    }
    options.net.check().map_err(PerceptionError::Training)?;
    let device = super::default_device().autodiff();
    let dir = state_dir(out);
    let state_path = dir.join("state.json");
    let (mut net, mut optimizer, mut state) = if resume {
        let text = std::fs::read_to_string(&state_path).map_err(|source| PerceptionError::Io {
            path: state_path.clone(),
            source,
        })?;
        let state: State = serde_json::from_str(&text).map_err(|e| PerceptionError::Json {
            origin: state_path.display().to_string(),
            source: e,
        })?;
        if state.options.seed != options.seed
            || state.options.net != options.net
            || state.options.batch_size != options.batch_size
            || state.options.learning_rate != options.learning_rate
            || state.options.epochs != options.epochs
        {
            return Err(PerceptionError::Training(format!(
                "{}: was made with other options (seed {}, epochs {}, batch {}, learning rate {}, net {:?}); resume with the same ones",
                state_path.display(),
                state.options.seed,
                state.options.epochs,
                state.options.batch_size,
                state.options.learning_rate,
                state.options.net
            )));
        }
        let mut net = Net::new(&options.net, &device);
        let last = dir.join("last.bpk");
        net.load_from(&mut BurnpackStore::from_file(&last))
            .map_err(|e| PerceptionError::Model {
                path: last.clone(),
                problem: e.to_string(),
            })?;
        let optim_path = dir.join("optimizer.bpk");
        let optimizer = AdamConfig::new()
            .init()
            .load(&optim_path)
            .map_err(|e| PerceptionError::Model {
                path: optim_path.clone(),
                problem: e.to_string(),
            })?;
        (net, optimizer, state)
    } else {
        let net = match &options.init {
            Some(path) => {
                let (net, info) = weights::load(path, &device)?;
                if info.net != options.net {
                    return Err(PerceptionError::Training(format!(
                        "{}: a network of {:?}, but training asks for {:?}",
                        path.display(),
                        info.net,
                        options.net
                    )));
                }
                net
            }
            None => seeded_net(&options.net, options.seed, &device),
        };
        let state = State {
            options: options.clone(),
            epochs_done: 0,
            best_score: f64::NEG_INFINITY,
            history: Vec::new(),
        };
        (net, AdamConfig::new().init(), state)
    };

    let [w, h] = options.net.input_size;
    let [ow, oh] = options.net.output_size();
    let steps_per_epoch = train.len().div_ceil(options.batch_size);
    let total_steps = steps_per_epoch * options.epochs;
    let last_epoch = options.stop_after.map_or(options.epochs, |n| n.min(options.epochs));
    for epoch in state.epochs_done..last_epoch {
        let started = Instant::now();
        let mut order: Vec<usize> = (0..train.len()).collect();
        order.shuffle(&mut ChaCha8Rng::seed_from_u64(mix(options.seed, epoch as u64, 0)));
        let (mut class_sum, mut keypoint_sum) = (0.0, 0.0);
        for (step, batch) in order.chunks(options.batch_size).enumerate() {
            let examples: Vec<_> = batch
                .par_iter()
                .map(|&k| {
                    let mut rng = ChaCha8Rng::seed_from_u64(mix(options.seed, epoch as u64 + 1, k as u64 + 1));
                    augment(&train[k], &options.net, &options.augment, &mut rng)
                })
                .collect();
            let b = examples.len();
            let mut input = Vec::with_capacity(b * 3 * w * h);
            // One-hot targets scaled by the class weight.
            let mut onehot = vec![0f32; b * CLASS_COUNT * ow * oh];
            let mut near = Vec::with_capacity(b * KEYPOINT_COUNT * ow * oh);
            let mut offsets = Vec::with_capacity(b * 2 * KEYPOINT_COUNT * ow * oh);
            let mut offset_mask = Vec::with_capacity(b * 2 * KEYPOINT_COUNT * ow * oh);
            for (n, ex) in examples.iter().enumerate() {
                input.extend_from_slice(&ex.input);
                for (i, &c) in ex.classes.iter().enumerate() {
                    let weight = if super::is_instrument(c as usize) {
                        options.instrument_weight
                    } else {
                        1.0
                    };
                    onehot[(n * CLASS_COUNT + c as usize) * ow * oh + i] = weight as f32;
                }
                near.extend_from_slice(&ex.near);
                offsets.extend_from_slice(&ex.offsets);
                offset_mask.extend_from_slice(&ex.offset_mask);
            }
            let x = Tensor::<4>::from_data(TensorData::new(input, [b, 3, h, w]), &device);
            let onehot = Tensor::<4>::from_data(TensorData::new(onehot, [b, CLASS_COUNT, oh, ow]), &device);
            let shape = [b, 2 * KEYPOINT_COUNT, oh, ow];
            let offsets = Tensor::<4>::from_data(TensorData::new(offsets, shape), &device);
            let offset_mask = Tensor::<4>::from_data(TensorData::new(offset_mask, shape), &device);

            let near = Tensor::<4>::from_data(TensorData::new(near, [b, KEYPOINT_COUNT, oh, ow]), &device);

            let out = net.forward(x);
            let class_logits = out.clone().narrow(1, 0, CLASS_COUNT);
            let near_logits = out.clone().narrow(1, NEAR_PLANE, KEYPOINT_COUNT);
            let predicted = out.narrow(1, OFFSET_PLANE, 2 * KEYPOINT_COUNT);
            let class_loss = (log_softmax(class_logits, 1) * onehot).sum_dim(1).mean().neg();
            // Nearness: binary cross-entropy, near cells (a few percent) weighted up.
            let bce = (near.clone() * log_sigmoid(near_logits.clone())
                + (near.clone().neg() + 1.0) * log_sigmoid(near_logits.neg()))
            .neg();
            let weight = near * 4.0 + 1.0;
            let near_loss = (bce * weight.clone()).sum() / weight.sum();
            // Mean absolute offset error over the cells that have a target.
            let labelled = offset_mask.clone().sum().clamp_min(1.0);
            let keypoint_loss = ((predicted - offsets).abs() * offset_mask).sum() / labelled;
            let loss =
                class_loss.clone() + near_loss * options.near_weight + keypoint_loss.clone() * options.keypoint_weight;

            let grads = GradientsParams::from_grads(loss.backward(), &net);
            let lr = learning_rate(options, epoch * steps_per_epoch + step, total_steps);
            net = optimizer.step(lr, net, grads);
            let (c, k) = (
                class_loss.into_scalar::<f32>() as f64,
                keypoint_loss.into_scalar::<f32>() as f64,
            );
            class_sum += c;
            keypoint_sum += k;
            on_event(TrainEvent::Step(
                epoch + 1,
                step + 1,
                steps_per_epoch,
                c + k * options.keypoint_weight,
            ));
        }
        let validation = validate(&net, &options.net, validation)?;
        let kept = validation.score > state.best_score;
        let report = EpochReport {
            epoch: epoch + 1,
            class_loss: class_sum / steps_per_epoch as f64,
            keypoint_loss: keypoint_sum / steps_per_epoch as f64,
            seconds: started.elapsed().as_secs_f64(),
            validation,
            kept,
        };
        if kept {
            state.best_score = report.validation.score;
            let info = ModelInfo::new(
                options.net.clone(),
                serde_json::json!({
                    "seed": options.seed,
                    "epoch": epoch + 1,
                    "epochs": options.epochs,
                    "batch_size": options.batch_size,
                    "learning_rate": options.learning_rate,
                    "training_images": train.len(),
                    "init": options.init.as_ref().map(|p| p.display().to_string()),
                    "validation": report.validation,
                }),
            );
            weights::save(out, &net.valid(), &info)?;
        }
        state.epochs_done = epoch + 1;
        state.history.push(report.clone());
        save_state(&dir, &net, &optimizer, &state)?;
        on_event(TrainEvent::Epoch(&report));
    }
    Ok(state.history)
}

fn io_error(path: &Path) -> impl FnOnce(std::io::Error) -> PerceptionError + '_ {
    move |source| PerceptionError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Writes the resumable state; each file goes to a temporary name first, the state JSON last,
/// so a crash leaves the previous epoch's state usable.
fn save_state(dir: &Path, net: &Net, optimizer: &burn::optim::ModuleOptimizer, state: &State) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(io_error(dir))?;
    let model_tmp = dir.join("last.bpk.tmp");
    let _ = std::fs::remove_file(&model_tmp);
    net.save_into(&mut BurnpackStore::from_file(&model_tmp).overwrite(true))
        .map_err(|e| PerceptionError::Model {
            path: model_tmp.clone(),
            problem: e.to_string(),
        })?;
    let optim_tmp = dir.join("optimizer.bpk.tmp");
    let _ = std::fs::remove_file(&optim_tmp);
    optimizer.save(&optim_tmp).map_err(|e| PerceptionError::Model {
        path: optim_tmp.clone(),
        problem: e.to_string(),
    })?;
    let model = dir.join("last.bpk");
    let optim = dir.join("optimizer.bpk");
    std::fs::rename(&model_tmp, &model).map_err(io_error(&model))?;
    std::fs::rename(&optim_tmp, &optim).map_err(io_error(&optim))?;
    let json = serde_json::to_vec_pretty(state).expect("state serialises");
    crate::coco::json::write_atomically(&dir.join("state.json"), &json)
}

/// Predicts every validation image and scores the predictions with COCO AP.
pub fn validate(net: &Net, config: &NetConfig, set: &ValidationSet<'_>) -> Result<Validation> {
    let device = super::default_device();
    let predictor = super::Predictor::new(&net.valid().to_device(&device), config.clone(), &device);
    let category_id = |name: &str| set.gt.categories.iter().find(|c| c.name == name).map(|c| c.id);
    let mut detections = Vec::new();
    for sample in set.samples {
        let prediction = predictor.predict_input(&sample.rgb, sample.full_size[0], sample.full_size[1]);
        detections.extend(to_detections(&prediction, sample.image_id, category_id)?);
    }
    let ap =
        |iou: IouType| -> Result<crate::coco::Summary> { evaluate_summary(set.gt, &detections, &EvalParams::new(iou)) };
    let segm = ap(IouType::Segm)?;
    let bbox = ap(IouType::Bbox)?;
    let has_keypoints = set.gt.annotations.iter().any(|a| a.labelled_keypoints() > 0);
    let keypoints = if has_keypoints {
        Some(ap(IouType::Keypoints)?)
    } else {
        None
    };
    let mut per_category = Vec::new();
    for c in &segm.per_category {
        if super::class_of(&c.name).is_some_and(|k| !super::is_instrument(k)) {
            per_category.push((format!("{} segm", c.name), c.ap));
        }
    }
    if let Some(k) = &keypoints {
        for c in &k.per_category {
            per_category.push((format!("{} keypoints", c.name), c.ap));
        }
    }
    let clean = |v: f64| v.max(0.0);
    let (s, b) = (clean(segm.stats[0].value), clean(bbox.stats[0].value));
    let k = keypoints.as_ref().map(|k| clean(k.stats[0].value));
    let score = match k {
        Some(k) => (s + b + k) / 3.0,
        None => (s + b) / 2.0,
    };
    Ok(Validation {
        segm_ap: s,
        bbox_ap: b,
        keypoints_ap: k.unwrap_or(-1.0),
        per_category,
        score,
    })
}
