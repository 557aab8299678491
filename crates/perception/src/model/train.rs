//! Training from scratch: Adam with a short warm-up and a cosine decay, class-weighted
//! cross-entropy on the per-cell classes plus the mean absolute error of the keypoint offsets
//! predicted near each keypoint, plus a weighted binary cross-entropy on which cells are near
//! it (hundreds of cells learn each keypoint, not a few peak cells as with heatmaps, which
//! did not learn within this training budget), fresh
//! augmentation of every sample in every epoch, COCO validation after each epoch (segm, bbox
//! and keypoint AP with this crate's evaluator) and the best epoch kept. The whole-image
//! network ([`train`]) and the instrument stage ([`train_instruments`]) share that loop (one
//! private `run` over what differs between them: examples, losses, validation, the model file).
//!
//! Determinism: the weights are initialised from the seed, each epoch's order and each
//! sample's augmentation come from generators seeded by `(seed, epoch, index)`, and batches are
//! assembled in a fixed order, so a seed reproduces a run bit for bit (losses, weights and the
//! model file's bytes), and because nothing depends on what ran before an epoch except the
//! saved state, a resumed run continues exactly where it stopped. Measured: two runs of the
//! shipped model's command (4 epochs on 1,600 images), hours apart and sharing the cores with
//! builds, gave the same losses and weights to the last bit; the tests hold tiny runs and
//! resumed runs to byte-equal files. The same build on another CPU may round differently (burn
//! picks its SIMD kernels by instruction set at run time, and so do the training convolutions
//! of [`super::conv3x3`], which sum each weight's gradient in one fixed order whatever the
//! number of threads), and burn sums a tensor of 4M or more
//! elements in parallel chunks, whose order could vary: at the default batch of 8 no tensor
//! these losses sum is that large (the largest, the offset error's, has 1.6M elements; from a
//! batch of 21 it would be). Validation runs the inference decoding ([`super::infer`]), so a
//! change of its rules can change which epoch a run keeps (never the weights of an epoch);
//! the rules of 2026-12-18 kept the same epochs for the shipped model's command.
//!
//! Files: the best model at `OUT` (safetensors, see [`super::weights`]); the resumable state in
//! `OUT.train/` (`last.bpk`: the newest weights with their parameter ids, `optimizer.bpk`:
//! Adam's moments, `state.json`: epoch, best score, history, options).

use std::path::{Path, PathBuf};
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
use super::crops::{crop_example, CropAugment};
use super::infer::to_detections;
use super::instruments::{InstrumentConfig, InstrumentNet, CELL_PX, INSTRUMENT_CLASSES};
use super::net::{Model, Net, NetConfig};
use super::sample::Sample;
use super::weights::{self, ModelInfo, INIT};
use super::{TrainDevice, CLASS_COUNT, KEYPOINT_COUNT, NEAR_PLANE, OFFSET_PLANE};
use crate::coco::rle::bbox_iou;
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
    /// Where the training steps run (validation runs on the CPU path). Not part of the saved
    /// state: a run resumes on whichever device it is given.
    #[serde(skip)]
    pub device: TrainDevice,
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
            device: TrainDevice::Flex,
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
    /// Median distance of the labelled keypoints from the detection's, over the square root of
    /// the instrument's area, for every instrument matched by a detection (of any instrument
    /// class, box IoU >= 0.5); 1 where none is matched. Keypoint AP is 0 until keypoints are
    /// within a few percent of that size, so this is what tells two early models apart.
    #[serde(default)]
    pub keypoint_error: f64,
    /// What "best" means: the mean of the three APs.
    pub score: f64,
}

/// One epoch's report.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpochReport {
    pub epoch: usize,
    pub class_loss: f64,
    /// The keypoint loss: for the whole-image network the mean absolute offset error in offset
    /// units ([`super::OFFSET_UNIT_CELLS`] output cells), for the instrument stage the mean
    /// `|dx| + |dy|` of the soft-argmax positions in keypoint-map cells.
    pub keypoint_loss: f64,
    /// The instrument stage's mean mask cross-entropy, with a mask head.
    #[serde(default)]
    pub mask_loss: Option<f64>,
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

/// The resumable state next to the model (of the whole-image network, or of the instrument
/// stage with its own options).
#[derive(Clone, Debug, Serialize, Deserialize)]
struct State<O> {
    options: O,
    epochs_done: usize,
    best_score: f64,
    /// What `best_score` measures. Absent in states written before 2026-12-18, when the
    /// instrument stage kept its epoch by its negated median keypoint error, which no
    /// validation score can be compared with (the whole-image network was always kept by
    /// its score).
    #[serde(default)]
    kept_by: Option<KeptBy>,
    history: Vec<EpochReport>,
}

/// The figure a run keeps its best epoch by.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
enum KeptBy {
    /// [`Validation::score`].
    ValidationScore,
}

/// A validation set: ground truth and its samples.
pub struct ValidationSet<'a> {
    pub gt: &'a CocoDataset,
    pub samples: &'a [Sample],
}

/// Whether `out` has an instrument stage's state to resume.
pub fn stage_state_exists(out: &Path) -> bool {
    state_dir(out).join(INSTRUMENT_FILES.state).exists()
}

/// The folder holding the resumable state of a model written to `out`.
pub(crate) fn state_dir(out: &Path) -> PathBuf {
    let mut name = out.file_name().map(|n| n.to_os_string()).unwrap_or_default();
    name.push(".train");
    out.with_file_name(name)
}

/// A network initialised from `seed`.
pub fn seeded_net(config: &NetConfig, seed: u64, device: &Device) -> Net {
    let _guard = INIT.lock().unwrap_or_else(|e| e.into_inner());
    device.seed(seed);
    initialised_now(Net::new(config, device))
}

/// The module with every parameter drawn now. Why: burn initialises a parameter lazily, on its
/// first use, from the one global generator; a network built under [`INIT`] but first used
/// outside it took whatever that generator held by then, so two trainings in one process (the
/// tests run side by side) interleaved their draws and the same seed gave other weights.
/// (The whole-image network's parameters are visited in the order its forward pass first uses
/// them, so this draws the weights that lazy initialisation drew; the instrument stage's are
/// not, and [`train_instruments`] instead keeps the lock until its first training step.)
fn initialised_now<M: Module>(module: M) -> M {
    struct Draw;
    impl burn::module::ModuleVisitor for Draw {
        fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
            let _ = param.base();
        }
    }
    module.visit(&mut Draw);
    module
}

fn mix(seed: u64, a: u64, b: u64) -> u64 {
    // SplitMix64-style mixing: distinct streams per (seed, a, b).
    let mut z = seed ^ a.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ b.wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Linear warm-up to `peak` over `warmup` steps, then a cosine decay to 3% of it.
fn learning_rate(peak: f64, warmup: usize, step: usize, total: usize) -> f64 {
    if step < warmup {
        return peak * (step + 1) as f64 / warmup as f64;
    }
    let t = (step - warmup) as f64 / (total.saturating_sub(warmup)).max(1) as f64;
    let floor = 0.03 * peak;
    floor + 0.5 * (peak - floor) * (1.0 + (std::f64::consts::PI * t.min(1.0)).cos())
}

/// The schedule of a run, in either network's options.
struct Schedule {
    epochs: usize,
    batch_size: usize,
    learning_rate: f64,
    warmup_steps: usize,
    stop_after: Option<usize>,
}

impl Schedule {
    /// Refuses an empty schedule; `what` names the network ("" or "instrument ").
    fn check(&self, what: &str) -> Result<()> {
        if self.batch_size == 0 || self.epochs == 0 {
            return Err(PerceptionError::Training(format!(
                "{what}epochs {} and batch size {} must both be positive",
                self.epochs, self.batch_size
            )));
        }
        Ok(())
    }
}

/// One training step's losses, on the autodiff device.
struct StepLoss {
    /// What is differentiated.
    total: Tensor<1>,
    /// The class loss reported (unweighted).
    class: Tensor<1>,
    /// The keypoint loss reported (unweighted).
    keypoint: Tensor<1>,
    /// The mask loss reported, already read (with a mask head).
    mask: Option<f64>,
}

/// The lock on [`INIT`] that a fresh run may hold until its first step is done.
type InitLock = std::sync::MutexGuard<'static, ()>;

/// What a run trains: the parts in which the whole-image network ([`WholeImage`]) and the
/// instrument stage ([`Stage`]) differ. [`run`] is the loop they share: resuming or
/// initialising, each epoch's seeded order, each example's seeded augmentation, Adam's steps on
/// the [`learning_rate`] schedule, validation, the best epoch kept and the state saved.
trait Trainee: Sync {
    /// The network trained (on the autodiff device).
    type Net: Module + ModuleSnapshot;
    /// The options the state records.
    type Options: Clone + Serialize + serde::de::DeserializeOwned;
    /// One augmented training example.
    type Example: Send;
    /// What an epoch's validation ran on, written out when the epoch is kept.
    type Validated;
    /// The state's files in `OUT.train/`.
    const FILES: StateFiles;
    /// Whether its epoch reports have a mask loss.
    const MASK_LOSS: bool;

    fn options(&self) -> &Self::Options;
    fn schedule(&self) -> Schedule;
    /// The seed of the epochs' orders and of the examples' augmentation.
    fn stream_seed(&self) -> u64;
    /// Training examples per epoch.
    fn example_count(&self) -> usize;
    /// Refuses a saved state (read from `path`) that this run cannot continue.
    fn check_resumed(&self, saved: &State<Self::Options>, path: &Path) -> Result<()>;
    /// A network of the options' shape to read a saved state's weights into (called under
    /// [`INIT`]).
    fn resumed_net(&self, device: &Device) -> Self::Net;
    /// The initial network of a fresh run on `device` (the autodiff device of `target`), with
    /// the lock on [`INIT`] when it must be held until the first step is done.
    fn initial_net(&self, target: &Device, device: &Device) -> Result<(Self::Net, Option<InitLock>)>;
    /// Example `k`, augmented with `rng`.
    fn example(&self, k: usize, rng: &mut ChaCha8Rng) -> Self::Example;
    /// The losses of one batch (its examples in the epoch's order).
    fn loss(&self, net: &Self::Net, examples: Vec<Self::Example>, device: &Device) -> StepLoss;
    /// The loss a [`TrainEvent::Step`] reports, from the step's class and keypoint losses.
    fn step_loss(&self, class: f64, keypoint: f64) -> f64;
    /// Validates the network after an epoch.
    fn validate(&mut self, net: &Self::Net) -> Result<(Validation, Self::Validated)>;
    /// Writes the model of the best epoch so far (1-based `epoch`) to the run's output.
    fn save_best(
        &self,
        net: &Self::Net,
        validated: Self::Validated,
        epoch: usize,
        validation: &Validation,
    ) -> Result<()>;
}

/// Trains `trainee` on `target`, writing its best epoch to `out` and its state next to it;
/// with `resume`, continues from that state.
fn run<T: Trainee>(
    mut trainee: T,
    target: &Device,
    out: &Path,
    resume: bool,
    on_event: &mut dyn FnMut(TrainEvent<'_>),
) -> Result<Vec<EpochReport>> {
    let device = target.clone().autodiff();
    let dir = state_dir(out);
    let mut first_step_lock = None;
    let (mut net, mut optimizer, mut state) = if resume {
        let state: State<T::Options> = read_state(&dir, &T::FILES)?;
        trainee.check_resumed(&state, &dir.join(T::FILES.state))?;
        let mut net = {
            let _guard = INIT.lock().unwrap_or_else(|e| e.into_inner());
            trainee.resumed_net(&device)
        };
        let optimizer = load_weights(&dir, &T::FILES, &mut net)?;
        (net, optimizer, state)
    } else {
        let (net, lock) = trainee.initial_net(target, &device)?;
        first_step_lock = lock;
        let state = State {
            options: trainee.options().clone(),
            epochs_done: 0,
            best_score: f64::NEG_INFINITY,
            kept_by: Some(KeptBy::ValidationScore),
            history: Vec::new(),
        };
        (net, AdamConfig::new().init(), state)
    };

    let schedule = trainee.schedule();
    let seed = trainee.stream_seed();
    let count = trainee.example_count();
    let steps_per_epoch = count.div_ceil(schedule.batch_size);
    let total_steps = steps_per_epoch * schedule.epochs;
    let last_epoch = schedule.stop_after.map_or(schedule.epochs, |n| n.min(schedule.epochs));
    for epoch in state.epochs_done..last_epoch {
        let started = Instant::now();
        let mut order: Vec<usize> = (0..count).collect();
        order.shuffle(&mut ChaCha8Rng::seed_from_u64(mix(seed, epoch as u64, 0)));
        let (mut class_sum, mut keypoint_sum, mut mask_sum) = (0.0, 0.0, 0.0);
        for (step, batch) in order.chunks(schedule.batch_size).enumerate() {
            let trainee = &trainee;
            let examples: Vec<_> = batch
                .par_iter()
                .map(|&k| {
                    let mut rng = ChaCha8Rng::seed_from_u64(mix(seed, epoch as u64 + 1, k as u64 + 1));
                    trainee.example(k, &mut rng)
                })
                .collect();
            let loss = trainee.loss(&net, examples, &device);
            if let Some(m) = loss.mask {
                mask_sum += m;
            }
            let grads = GradientsParams::from_grads(loss.total.backward(), &net);
            let lr = learning_rate(
                schedule.learning_rate,
                schedule.warmup_steps,
                epoch * steps_per_epoch + step,
                total_steps,
            );
            net = optimizer.step(lr, net, grads);
            drop(first_step_lock.take());
            let (c, k) = (
                loss.class.into_scalar::<f32>() as f64,
                loss.keypoint.into_scalar::<f32>() as f64,
            );
            class_sum += c;
            keypoint_sum += k;
            on_event(TrainEvent::Step(
                epoch + 1,
                step + 1,
                steps_per_epoch,
                trainee.step_loss(c, k),
            ));
        }
        let (validation, validated) = trainee.validate(&net)?;
        let kept = validation.score > state.best_score;
        let report = EpochReport {
            epoch: epoch + 1,
            class_loss: class_sum / steps_per_epoch as f64,
            keypoint_loss: keypoint_sum / steps_per_epoch as f64,
            mask_loss: T::MASK_LOSS.then(|| mask_sum / steps_per_epoch as f64),
            seconds: started.elapsed().as_secs_f64(),
            validation,
            kept,
        };
        if kept {
            state.best_score = report.validation.score;
            trainee.save_best(&net, validated, epoch + 1, &report.validation)?;
        }
        state.epochs_done = epoch + 1;
        state.history.push(report.clone());
        save_state(&dir, T::FILES, &net, &optimizer, &state)?;
        on_event(TrainEvent::Epoch(&report));
    }
    Ok(state.history)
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
    let trainee = WholeImage {
        train,
        validation,
        options,
        out,
    };
    trainee.schedule().check("")?;
    options.net.check().map_err(PerceptionError::Training)?;
    let target = options.device.burn_device()?;
    run(trainee, &target, out, resume, on_event)
}

/// The whole-image network, as [`train`] trains it.
struct WholeImage<'a> {
    train: &'a [Sample],
    validation: &'a ValidationSet<'a>,
    options: &'a TrainOptions,
    out: &'a Path,
}

impl Trainee for WholeImage<'_> {
    type Net = Net;
    type Options = TrainOptions;
    type Example = super::augment::Example;
    type Validated = ();
    const FILES: StateFiles = MAIN_FILES;
    const MASK_LOSS: bool = false;

    fn options(&self) -> &TrainOptions {
        self.options
    }

    fn schedule(&self) -> Schedule {
        let o = self.options;
        Schedule {
            epochs: o.epochs,
            batch_size: o.batch_size,
            learning_rate: o.learning_rate,
            warmup_steps: o.warmup_steps,
            stop_after: o.stop_after,
        }
    }

    fn stream_seed(&self) -> u64 {
        self.options.seed
    }

    fn example_count(&self) -> usize {
        self.train.len()
    }

    fn check_resumed(&self, saved: &State<TrainOptions>, path: &Path) -> Result<()> {
        let (state, options) = (&saved.options, self.options);
        if state.seed != options.seed
            || state.net != options.net
            || state.batch_size != options.batch_size
            || state.learning_rate != options.learning_rate
            || state.epochs != options.epochs
        {
            return Err(PerceptionError::Training(format!(
                "{}: was made with other options (seed {}, epochs {}, batch {}, learning rate {}, net {:?}); resume with the same ones",
                path.display(),
                state.seed,
                state.epochs,
                state.batch_size,
                state.learning_rate,
                state.net
            )));
        }
        Ok(())
    }

    fn resumed_net(&self, device: &Device) -> Net {
        Net::new(&self.options.net, device)
    }

    fn initial_net(&self, target: &Device, device: &Device) -> Result<(Net, Option<InitLock>)> {
        let options = self.options;
        let net = match &options.init {
            Some(path) => {
                let (net, info) = weights::load_image_net(path, device)?;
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
            // On another device the weights are drawn on the CPU and moved, as the stage's
            // are (see `Stage::initial_net`): one seed, one initial network on every device.
            None if options.device != TrainDevice::Flex => {
                seeded_net(&options.net, options.seed, &super::default_device())
                    .to_device(target)
                    .train()
            }
            None => seeded_net(&options.net, options.seed, device),
        };
        Ok((net, None))
    }

    fn example(&self, k: usize, rng: &mut ChaCha8Rng) -> super::augment::Example {
        augment(&self.train[k], &self.options.net, &self.options.augment, rng)
    }

    fn loss(&self, net: &Net, examples: Vec<super::augment::Example>, device: &Device) -> StepLoss {
        let options = self.options;
        let [w, h] = options.net.input_size;
        let [ow, oh] = options.net.output_size();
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
        let x = Tensor::<4>::from_data(TensorData::new(input, [b, 3, h, w]), device);
        let onehot = Tensor::<4>::from_data(TensorData::new(onehot, [b, CLASS_COUNT, oh, ow]), device);
        let shape = [b, 2 * KEYPOINT_COUNT, oh, ow];
        let offsets = Tensor::<4>::from_data(TensorData::new(offsets, shape), device);
        let offset_mask = Tensor::<4>::from_data(TensorData::new(offset_mask, shape), device);

        let near = Tensor::<4>::from_data(TensorData::new(near, [b, KEYPOINT_COUNT, oh, ow]), device);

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
        let total =
            class_loss.clone() + near_loss * options.near_weight + keypoint_loss.clone() * options.keypoint_weight;
        StepLoss {
            total,
            class: class_loss,
            keypoint: keypoint_loss,
            mask: None,
        }
    }

    fn step_loss(&self, class: f64, keypoint: f64) -> f64 {
        class + keypoint * self.options.keypoint_weight
    }

    fn validate(&mut self, net: &Net) -> Result<(Validation, ())> {
        Ok((validate_image_net(net, &self.options.net, self.validation)?, ()))
    }

    fn save_best(&self, net: &Net, _: (), epoch: usize, validation: &Validation) -> Result<()> {
        let options = self.options;
        let info = ModelInfo::new(
            options.net.clone(),
            serde_json::json!({
                "seed": options.seed,
                "epoch": epoch,
                "epochs": options.epochs,
                "batch_size": options.batch_size,
                "learning_rate": options.learning_rate,
                "training_images": self.train.len(),
                "init": options.init.as_ref().map(|p| p.display().to_string()),
                "validation": validation,
            }),
        );
        weights::save_image_net(self.out, &net.valid(), &info)
    }
}

fn io_error(path: &Path) -> impl FnOnce(std::io::Error) -> PerceptionError + '_ {
    move |source| PerceptionError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// File names of one resumable training: weights, optimiser, state.
struct StateFiles {
    weights: &'static str,
    optimizer: &'static str,
    state: &'static str,
}

const MAIN_FILES: StateFiles = StateFiles {
    weights: "last.bpk",
    optimizer: "optimizer.bpk",
    state: "state.json",
};

const INSTRUMENT_FILES: StateFiles = StateFiles {
    weights: "instruments_last.bpk",
    optimizer: "instruments_optimizer.bpk",
    state: "instruments_state.json",
};

/// Writes the resumable state; each file goes to a temporary name first, the state JSON last,
/// so a crash leaves the previous epoch's state usable.
fn save_state<M: ModuleSnapshot, O: Serialize>(
    dir: &Path,
    files: StateFiles,
    net: &M,
    optimizer: &burn::optim::ModuleOptimizer,
    state: &State<O>,
) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(io_error(dir))?;
    let model_tmp = dir.join(format!("{}.tmp", files.weights));
    let _ = std::fs::remove_file(&model_tmp);
    net.save_into(&mut BurnpackStore::from_file(&model_tmp).overwrite(true))
        .map_err(|e| PerceptionError::Model {
            path: model_tmp.clone(),
            problem: e.to_string(),
        })?;
    let optim_tmp = dir.join(format!("{}.tmp", files.optimizer));
    let _ = std::fs::remove_file(&optim_tmp);
    optimizer.save(&optim_tmp).map_err(|e| PerceptionError::Model {
        path: optim_tmp.clone(),
        problem: e.to_string(),
    })?;
    let model = dir.join(files.weights);
    let optim = dir.join(files.optimizer);
    std::fs::rename(&model_tmp, &model).map_err(io_error(&model))?;
    std::fs::rename(&optim_tmp, &optim).map_err(io_error(&optim))?;
    let json = serde_json::to_vec_pretty(state).expect("state serialises");
    Ok(imaging::write_atomic(&dir.join(files.state), &json)?)
}

/// Reads a resumable state's JSON.
fn read_state<O: serde::de::DeserializeOwned>(dir: &Path, files: &StateFiles) -> Result<State<O>> {
    let state_path = dir.join(files.state);
    let text = std::fs::read_to_string(&state_path).map_err(io_error(&state_path))?;
    serde_json::from_str(&text).map_err(|e| PerceptionError::Json {
        origin: state_path.display().to_string(),
        source: e,
    })
}

/// Reads a resumable state's weights into `net` and returns its optimiser.
fn load_weights<M: ModuleSnapshot>(
    dir: &Path,
    files: &StateFiles,
    net: &mut M,
) -> Result<burn::optim::ModuleOptimizer> {
    let last = dir.join(files.weights);
    net.load_from(&mut BurnpackStore::from_file(&last))
        .map_err(|e| PerceptionError::Model {
            path: last.clone(),
            problem: e.to_string(),
        })?;
    let optim_path = dir.join(files.optimizer);
    AdamConfig::new()
        .init()
        .load(&optim_path)
        .map_err(|e| PerceptionError::Model {
            path: optim_path.clone(),
            problem: e.to_string(),
        })
}

fn unit_weight() -> f64 {
    1.0
}

/// How to train the instrument stage.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct InstrumentTrainOptions {
    pub epochs: usize,
    /// Crops per step.
    pub batch_size: usize,
    pub learning_rate: f64,
    pub warmup_steps: usize,
    /// Weight of the class's cross-entropy against the keypoints' losses. Above 1 because
    /// the class needs features the keypoints do not (a jaw from a hook), while the keypoint
    /// losses, several times larger, would otherwise shape the shared layers alone (at weight
    /// 1 the class loss was still 0.8, from 1.0 for the class prior, after 60 epochs).
    #[serde(default = "unit_weight")]
    pub class_weight: f64,
    /// Weight of the mask's binary cross-entropy (mean over the mask's cells), with a mask
    /// head.
    #[serde(default = "unit_weight")]
    pub mask_weight: f64,
    pub seed: u64,
    pub net: InstrumentConfig,
    #[serde(skip, default = "CropAugment::training")]
    pub augment: CropAugment,
    /// Stop (resumably) after this many epochs of the schedule.
    #[serde(skip)]
    pub stop_after: Option<usize>,
    /// Where the training steps run, as [`TrainOptions::device`].
    #[serde(skip)]
    pub device: TrainDevice,
}

impl Default for InstrumentTrainOptions {
    fn default() -> Self {
        Self {
            epochs: 60,
            batch_size: 24,
            learning_rate: 5e-3,
            warmup_steps: 30,
            class_weight: 3.0,
            mask_weight: 1.0,
            seed: 1,
            net: InstrumentConfig::default(),
            augment: CropAugment::training(),
            stop_after: None,
            device: TrainDevice::Flex,
        }
    }
}

/// Trains the instrument stage on the instrument crops of `train` and adds it to the model
/// in `base` (whose whole-image network finds the instruments at validation), writing the
/// epoch with the best validation score (as [`train`] keeps its epoch) to `out` (which may be
/// `base`). The loss:
/// cross-entropy of the class (times `class_weight`), cross-entropy of each labelled
/// keypoint's spatial softmax against its target map, and half the `|dx| + |dy|` distance, in
/// keypoint-map cells, of its soft-argmax position from it (keypoints count where labelled and
/// inside the crop), and with a mask head the mask's binary cross-entropy on the crops around
/// the box (times `mask_weight`).
/// Resumable (`OUT.train/instruments_*`) and seeded like [`train`], and as reproducible.
pub fn train_instruments(
    train: &[Sample],
    validation: &ValidationSet<'_>,
    base: &Path,
    options: &InstrumentTrainOptions,
    out: &Path,
    resume: bool,
    on_event: &mut dyn FnMut(TrainEvent<'_>),
) -> Result<Vec<EpochReport>> {
    // Slivers at the image edge (a few pixels of shaft) carry no class or keypoint to learn;
    // inference drops them too (`InferOptions::min_instrument_area`).
    let min_area = super::infer::InferOptions::default().min_instrument_area as f64;
    let pairs: Vec<(usize, usize)> = train
        .iter()
        .enumerate()
        .flat_map(|(s, sample)| {
            (0..sample.instruments.len())
                .filter(move |&i| {
                    let b = sample.instruments[i].bbox;
                    b[2] * b[3] >= min_area
                })
                .map(move |i| (s, i))
        })
        .collect();
    if pairs.is_empty() {
        return Err(PerceptionError::Training(
            "no instruments in the training images".into(),
        ));
    }
    stage_schedule(options).check("instrument ")?;
    options.net.check().map_err(PerceptionError::Training)?;
    let plain = super::default_device();
    let (image, mut base_info) = weights::load_image_net(base, &plain)?;
    // A model with a stage already (a resumed run's own file, or a stage retrained): the
    // provenance of its whole-image network, not of both (models written before 2026-12-18
    // nest each earlier stage's in it).
    if base_info.instruments.is_some() {
        while let Some(w) = base_info.training.get("whole_image") {
            base_info.training = w.clone();
        }
    }
    let target = options.device.burn_device()?;
    let trainee = Stage {
        train,
        pairs,
        validation,
        options,
        out,
        image,
        base_info,
        plain,
        stage_validation: StageValidation::default(),
    };
    run(trainee, &target, out, resume, on_event)
}

fn stage_schedule(o: &InstrumentTrainOptions) -> Schedule {
    Schedule {
        epochs: o.epochs,
        batch_size: o.batch_size,
        learning_rate: o.learning_rate,
        warmup_steps: o.warmup_steps,
        stop_after: o.stop_after,
    }
}

/// The instrument stage, as [`train_instruments`] trains it on the crops around `pairs`
/// (`(sample, instrument)`) under the whole-image network `image`.
struct Stage<'a> {
    train: &'a [Sample],
    pairs: Vec<(usize, usize)>,
    validation: &'a ValidationSet<'a>,
    options: &'a InstrumentTrainOptions,
    out: &'a Path,
    image: Net,
    /// The base model's information (the whole-image network's provenance).
    base_info: ModelInfo,
    /// The CPU device validation runs on.
    plain: Device,
    stage_validation: StageValidation,
}

impl Trainee for Stage<'_> {
    type Net = InstrumentNet;
    type Options = InstrumentTrainOptions;
    type Example = super::crops::CropExample;
    type Validated = Model;
    const FILES: StateFiles = INSTRUMENT_FILES;
    const MASK_LOSS: bool = true;

    fn options(&self) -> &InstrumentTrainOptions {
        self.options
    }

    fn schedule(&self) -> Schedule {
        stage_schedule(self.options)
    }

    fn stream_seed(&self) -> u64 {
        // A stream of its own, apart from the whole-image network's.
        self.options.seed ^ 0x1257_0000_0000_0001
    }

    fn example_count(&self) -> usize {
        self.pairs.len()
    }

    fn check_resumed(&self, state: &State<InstrumentTrainOptions>, path: &Path) -> Result<()> {
        // What the state file records (augmentation and stopping point are not part of it).
        let recorded = |o: &InstrumentTrainOptions| {
            (
                o.epochs,
                o.batch_size,
                o.learning_rate,
                o.warmup_steps,
                o.class_weight,
                o.mask_weight,
                o.seed,
                o.net.clone(),
            )
        };
        if recorded(&state.options) != recorded(self.options) {
            return Err(PerceptionError::Training(format!(
                "{}: was made with other options ({:?}); resume with the same ones",
                path.display(),
                state.options
            )));
        }
        if state.kept_by != Some(KeptBy::ValidationScore) {
            return Err(PerceptionError::Training(format!(
                "{}: kept its best epoch by the keypoints' median error (best_score {}), as the stage was until 2026-12-18; \
                 it is now kept by the validation score, which cannot be compared with it: train afresh, without resuming",
                path.display(),
                state.best_score
            )));
        }
        Ok(())
    }

    fn resumed_net(&self, device: &Device) -> InstrumentNet {
        InstrumentNet::new(&self.options.net, device)
    }

    fn initial_net(&self, target: &Device, device: &Device) -> Result<(InstrumentNet, Option<InitLock>)> {
        let options = self.options;
        // Seeded; burn draws the weights at the first training step (in the order its forward
        // pass uses them), under the lock until that step is done.
        let guard = INIT.lock().unwrap_or_else(|e| e.into_inner());
        if options.device == TrainDevice::Flex {
            device.seed(options.seed);
            let net = InstrumentNet::new(&options.net, device);
            Ok((net, Some(guard)))
        } else {
            // On another device the weights are drawn on the CPU as a flex run draws them (a
            // forward pass of the plain network draws them in the same order, and leaves
            // batch norm's statistics alone), then moved: one seed gives one initial stage on
            // every device, as a whole-image network's `--init` file does.
            let plain = &self.plain;
            plain.seed(options.seed);
            let drawn = InstrumentNet::new(&options.net, plain);
            let s = options.net.crop_size;
            drawn.forward(Tensor::<4>::zeros([1, 3, s, s], plain));
            drop(guard);
            Ok((drawn.to_device(target).train(), None))
        }
    }

    fn example(&self, k: usize, rng: &mut ChaCha8Rng) -> super::crops::CropExample {
        let (s, i) = self.pairs[k];
        crop_example(&self.train[s], i, &self.options.net, &self.options.augment, rng)
    }

    fn loss(&self, net: &InstrumentNet, mut examples: Vec<super::crops::CropExample>, device: &Device) -> StepLoss {
        let options = self.options;
        let size = options.net.crop_size;
        let cells = options.net.map_size().pow(2);
        let mask_cells = options.net.mask_size().pow(2);
        // The crops with a mask target first: the mask head runs on the first of the batch.
        examples.sort_by_key(|ex| ex.mask_target.is_empty());
        let b = examples.len();
        let mut input = Vec::with_capacity(b * 3 * size * size);
        let mut targets = Vec::with_capacity(b * KEYPOINT_COUNT * 2);
        let mut mask = Vec::with_capacity(b * KEYPOINT_COUNT * 2);
        let mut onehot = vec![0f32; b * INSTRUMENT_CLASSES];
        let mut maps = Vec::with_capacity(b * KEYPOINT_COUNT * cells);
        let mut mask_targets = Vec::with_capacity(b * mask_cells);
        let mut n_masked = 0;
        for (n, ex) in examples.iter().enumerate() {
            input.extend_from_slice(&ex.input);
            maps.extend_from_slice(&ex.maps);
            if !ex.mask_target.is_empty() {
                mask_targets.extend_from_slice(&ex.mask_target);
                n_masked += 1;
            }
            for k in 0..KEYPOINT_COUNT {
                targets.extend_from_slice(&ex.targets[k]);
                mask.extend_from_slice(&[ex.mask[k]; 2]);
            }
            onehot[n * INSTRUMENT_CLASSES + ex.class] = 1.0;
        }
        let x = Tensor::<4>::from_data(TensorData::new(input, [b, 3, size, size]), device);
        let targets = Tensor::<3>::from_data(TensorData::new(targets, [b, KEYPOINT_COUNT, 2]), device);
        let mask = Tensor::<3>::from_data(TensorData::new(mask, [b, KEYPOINT_COUNT, 2]), device);
        let onehot = Tensor::<2>::from_data(TensorData::new(onehot, [b, INSTRUMENT_CLASSES]), device);
        let maps = Tensor::<3>::from_data(TensorData::new(maps, [b, KEYPOINT_COUNT, cells]), device);
        let output = net.forward_masking(x, n_masked);
        let class_loss = (log_softmax(output.class_logits, 1) * onehot).sum_dim(1).mean().neg();
        let labelled = mask.clone().sum().clamp_min(1.0);
        // Where each keypoint is: cross-entropy of its spatial softmax against the target
        // distribution (strong gradients from the first step, as Mask R-CNN's keypoint
        // head), plus the soft-argmax's distance, which asks for sub-cell precision.
        let map_loss = (output.log_probabilities * maps).sum().neg() / labelled.clone() * 2.0;
        let keypoint_loss = ((output.positions - targets).abs() * mask).sum() / labelled * (2.0 / CELL_PX as f64);
        let mut total = class_loss.clone() * options.class_weight + map_loss + keypoint_loss.clone() * 0.5;
        let mut mask_loss = None;
        if let Some(z) = output.mask_logits {
            let t = Tensor::<2>::from_data(TensorData::new(mask_targets, [n_masked, mask_cells]), device);
            let bce = (log_sigmoid(z.clone()) * t.clone() + log_sigmoid(z.neg()) * (t.neg() + 1.0))
                .neg()
                .mean();
            mask_loss = Some(bce.clone().into_scalar::<f32>() as f64);
            total = total + bce * options.mask_weight;
        }
        StepLoss {
            total,
            class: class_loss,
            keypoint: keypoint_loss,
            mask: mask_loss,
        }
    }

    fn step_loss(&self, class: f64, keypoint: f64) -> f64 {
        class + keypoint
    }

    fn validate(&mut self, net: &InstrumentNet) -> Result<(Validation, Model)> {
        let model = Model {
            image: self.image.clone(),
            stage: net.valid().to_device(&self.plain),
        };
        let validation = self
            .stage_validation
            .validate(&model, &self.base_info.net, self.validation)?;
        Ok((validation, model))
    }

    fn save_best(&self, _: &InstrumentNet, model: Model, epoch: usize, validation: &Validation) -> Result<()> {
        // The stage is kept by the validation score (the mean of segm, box and keypoint AP),
        // the figures it is for. Until 2026-12-18 it was kept by its keypoints' median error,
        // chosen when its APs were still near zero; with mirrored looks that kept epoch 63 of
        // 80 (validation box AP 0.901, keypoint AP 0.369) where the score keeps 79 (0.913,
        // 0.405): a median over a few hundred keypoints moves by noise from epoch to epoch.
        let options = self.options;
        let info = ModelInfo::new(
            self.base_info.net.clone(),
            serde_json::json!({
                "whole_image": self.base_info.training,
                "instruments": {
                    "seed": options.seed,
                    "epoch": epoch,
                    "epochs": options.epochs,
                    "batch_size": options.batch_size,
                    "learning_rate": options.learning_rate,
                    "training_crops": self.pairs.len(),
                    "validation": validation,
                },
            }),
        );
        weights::save(self.out, &model, &info)
    }
}

/// Predicts every validation image with `model` and scores the predictions with COCO AP.
pub fn validate(model: &Model, config: &NetConfig, set: &ValidationSet<'_>) -> Result<Validation> {
    let predictor = super::Predictor::new(model, config.clone());
    score_predictions(
        set,
        set.samples.iter().map(|s| predictor.predict_input(&s.rgb, s.image())),
    )
}

/// [`validate`] for the whole-image network alone, as it trains (its instruments without
/// keypoints).
pub fn validate_image_net(net: &Net, config: &NetConfig, set: &ValidationSet<'_>) -> Result<Validation> {
    let fast = super::kernels::FastNet::new(&net.valid().to_device(&super::default_device()));
    let options = super::infer::InferOptions::default();
    score_predictions(
        set,
        set.samples.iter().map(|s| {
            let look = super::infer::first_look_of(&fast, config, &options, &s.rgb, s.image());
            super::Prediction {
                masks: look.masks,
                instruments: look.instruments,
                times: look.times,
            }
        }),
    )
}

/// [`validate`] for the instrument stage as it trains: the whole-image network does not change
/// meanwhile, so its look at each validation image is taken at the first validation and kept
/// (about two thirds of a validation's time; the figures are the same to the bit).
#[derive(Default)]
pub struct StageValidation {
    predictor: Option<super::Predictor>,
    first_looks: Vec<super::infer::FirstLook>,
}

impl StageValidation {
    /// Validates `model`, whose instrument stage is the one to validate (its whole-image
    /// network, `config` and `set` must be the same at every call).
    pub fn validate(&mut self, model: &Model, config: &NetConfig, set: &ValidationSet<'_>) -> Result<Validation> {
        if let Some(predictor) = &mut self.predictor {
            predictor.set_stage(&model.stage);
        } else {
            let predictor = super::Predictor::new(model, config.clone());
            self.first_looks = set
                .samples
                .iter()
                .map(|s| predictor.first_look(&s.rgb, s.image()))
                .collect();
            self.predictor = Some(predictor);
        }
        let predictor = self.predictor.as_ref().expect("set above");
        score_predictions(
            set,
            set.samples
                .iter()
                .zip(&self.first_looks)
                .map(|(s, look)| predictor.finish(s.image(), look.clone())),
        )
    }
}

/// COCO AP and the keypoint error of one prediction per validation image, in the set's order.
fn score_predictions(
    set: &ValidationSet<'_>,
    predictions: impl Iterator<Item = super::Prediction>,
) -> Result<Validation> {
    let category_id = |name: &str| set.gt.categories.iter().find(|c| c.name == name).map(|c| c.id);
    let mut detections = Vec::new();
    for (sample, prediction) in set.samples.iter().zip(predictions) {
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
    let keypoint_error = relative_keypoint_error(set.gt, &detections);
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
        keypoint_error,
        score,
    })
}

/// The median keypoint error of `detections` against `gt`, over each instrument's size (see
/// [`Validation::keypoint_error`]).
pub fn relative_keypoint_error(gt: &CocoDataset, detections: &[crate::coco::Detection]) -> f64 {
    let mut errors = Vec::new();
    for a in gt
        .annotations
        .iter()
        .filter(|a| a.labelled_keypoints() > 0 && !a.iscrowd)
    {
        let (Some(truth), Some(bbox)) = (&a.keypoints, &a.bbox) else {
            continue;
        };
        let matched = detections
            .iter()
            .filter(|d| d.image_id == a.image_id && d.keypoints.is_some())
            .filter_map(|d| d.bbox.map(|b| (bbox_iou(&b, bbox, false), d)))
            .filter(|(o, _)| *o >= 0.5)
            .max_by(|x, y| x.0.total_cmp(&y.0));
        let scale = a.area.max(1.0).sqrt();
        for (k, t) in truth.iter().enumerate().filter(|(_, t)| t.v > 0.0) {
            errors.push(match matched.and_then(|(_, d)| d.keypoints.as_ref()?.get(k).copied()) {
                Some(p) => ((p.x - t.x).hypot(p.y - t.y) / scale).min(1.0),
                None => 1.0,
            });
        }
    }
    if errors.is_empty() {
        return 1.0;
    }
    let mid = errors.len() / 2;
    *errors.select_nth_unstable_by(mid, f64::total_cmp).1
}
