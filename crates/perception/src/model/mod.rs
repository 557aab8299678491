//! The tissue-and-instrument model ([`Model`]), two networks in one file: a small fully
//! convolutional whole-image network ([`net::Net`]) that gives, for a rectified left image,
//! per-pixel classes ([`Class`]: the four tissues, the three instruments, nothing); and an
//! instrument stage ([`instruments::InstrumentNet`]) that reads each instrument's class, mask
//! and five keypoints ([`InstrumentPoints`]) from crops of the full-resolution image.
//! [`Predictor`] ([`Predictor::shipped`], [`Predictor::load`]) runs both and [`infer`] turns
//! their outputs into scored instances ([`TissueMasks`], [`Instrument`]); [`train`] (cargo
//! feature `train`, on by default) fits both to a COCO dataset from scratch; [`weights`]
//! stores them as safetensors; [`kernels`] runs both without burn.
//!
//! Pixel convention of every result: COCO's for keypoints, as the renderer writes them: pixel
//! `(u, v)` has its centre at `(u, v)`; a box `[x, y, w, h]` holds the pixels `x..x + w`,
//! `y..y + h` ([`ImagePoint`]).
//!
//! # Backend
//! Training uses burn 0.22 with its pure-Rust `flex` CPU backend (autodiff, Adam, batch norm),
//! with the 3x3 convolutions on kernels of our own ([`conv3x3`]) and the 1x1 ones as matrix
//! products (`net::apply_pointwise`), because burn's convolutions, forward and backward, took
//! most of a training step. The crate's `cuda` and `wgpu` features add burn's GPU backends for
//! larger models, chosen by [`TrainDevice`] (`dissect vision train --device`). Inference runs
//! on [`kernels::FastNet`] and [`kernels::FastInstrumentNet`] (batch norm folded, direct AVX2
//! convolutions), numerically equal to burn's output (test
//! `the_fast_path_computes_what_burn_computes`), because burn's forward pass of one image
//! (35-100 ms) does not fit the 30 ms frame budget.
//!
//! Measured on these two networks, side by side in one run (`bench/candle_compare`, a package
//! outside the workspace that writes both out layer for layer in candle 0.11 and in burn's own
//! layers; two runs on 2 cores, 2026-12-18):
//!
//! | | ours | burn's layers | candle 0.11 |
//! |---|---|---|---|
//! | training step, whole-image network (8 images of 320x256) | 564-626 ms | 929-979 ms | 3015-3157 ms |
//! | training step, instrument stage (24 crops of 96x96) | 165-187 ms | 236-307 ms | 775-953 ms |
//! | inference, whole-image network (one 320x256 input) | 6.7-9.4 ms | 33-42 ms | 79-95 ms |
//! | inference, instrument stage (one 96x96 crop) | 1.3-1.7 ms | 4.7-6.0 ms | 9.7-13.5 ms |
//!
//! candle trains them about 3.2 times slower than burn `flex` alone, and 5 times slower than
//! the training that ships; hence burn. Per-stage figures on this machine: `cargo run
//! --release -p dissect-perception --example model_speed`, `--example conv_speed` and
//! `dissect bench vision`. How these figures moved with each kernel change:
//! `crates/perception/MODEL_HISTORY.md`.
//!
//! # The shipped model
//! [`SHIPPED_MODEL`] (`models/default.safetensors`, 1.1 MB: both networks) was made with these
//! commands (the datasets are byte-for-byte reproducible, and so is training on one machine:
//! see [`train`]'s "Determinism"):
//!
//! ```text
//! dissect sim dataset --scene both --count 1600 --seed 1000 --out train
//! dissect sim dataset --scene both --count 100 --seed 2000 --out val
//! dissect vision train --data train --val val --out default.safetensors --epochs 4 --instrument-epochs 100 --seed 1
//! ```
//!
//! The third command made the shipped model, both networks, on 2026-12-18 (commit after
//! 1fffff6, the first whose training convolutions are [`conv3x3`]'s and whose 1x1 ones are
//! matrix products): 21 min 47 s on 2 cores with nothing else running (whole-image network 5.7
//! min, 4 epochs, epoch 4 kept; stage 15.9 min, 100 epochs of 9.0-10.9 s, epoch 98 kept, its
//! validation score 0.749: segm 0.912, box 0.923, keypoint AP 0.412). The stage has 100 epochs
//! where it had 80 because the faster convolutions left the time for them within the
//! 30-minute budget, and more epochs had helped before (64 instead of 80 had lowered test box
//! AP from 0.921 to 0.874 and keypoint AP from 0.369 to 0.305). The same command with 80 stage
//! epochs took 18 min 33 s (epoch 78 kept, validation score 0.743: box 0.915, keypoint AP
//! 0.400) and scored lower on the test images (box AP 0.893, keypoint AP 0.346, tissues the
//! same within 0.01); both runs were checked on them, and the 100-epoch one ships. Its test
//! figures are the README's. Run again with the code of 0612ffd (which adds the inference rule
//! that drops a blob given fewer pixels than `min_instrument_area`), the command took 21 min 51 s and
//! made the same tensors bit for bit and kept the same epoch; only the validation figures in
//! the file's metadata moved (box AP 0.92318 to 0.92328), and the shipped file is that run's.
//!
//! Training on another instruction set may give other whole-image tensors (burn picks its SIMD
//! kernels at run time); the instrument stage learns from ground-truth crops, and reruns with
//! the same code remade it tensor for tensor. The models shipped before, what reproduced bit for bit and
//! what did not, and every training time measured: `crates/perception/MODEL_HISTORY.md`.
//!
//! Its scores on 200 images rendered from seeds never used for training (`dissect sim dataset
//! --scene both --count 200 --seed 3000`, then `dissect vision predict` and `dissect vision
//! eval`) are the README's results table. Keypoint AP at other OKS sigmas (the same sigma for
//! all five keypoints, `--kpt-sigmas`), 2026-12-18:
//!
//! | sigma | 0.025 (default) | 0.05 | 0.1 | 0.25 | 0.5 | 1.0 |
//! |---|---|---|---|---|---|---|
//! | keypoint AP | 0.371 | 0.554 | 0.696 | 0.810 | 0.866 | 0.897 |
//! | PCH / LND / FBF | 0.50 / 0.29 / 0.32 | 0.71 / 0.49 / 0.47 | 0.83 / 0.67 / 0.59 | 0.89 / 0.80 / 0.73 | 0.92 / 0.85 / 0.83 | 0.94 / 0.87 / 0.88 |
//!
//! At the loosest sigmas what is left is the 30 of the 170 test instruments missed (6) or given
//! the wrong class in their highest-scored listing (24); 10 of those 24 are forceps with only
//! one of their three tips in sight, called a hook.
//!
//! # What holds keypoint AP back
//! `cargo run --release -p dissect-perception --example keypoint_budget -- GT.json DT.json`
//! gives a detector's keypoint errors in pixels and what keypoint AP it would score with one
//! kind of error taken away. For the shipped model on the 200 test images (2026-12-18, OKS
//! sigma 0.025, keypoint AP 0.371): visible keypoints are a median 1.0-1.8 px off on the hook's
//! tips, 1.8-3.4 px on the forceps' and 3.0-4.2 px at `Edge` and `Head`, with tails (p90) of
//! 4-34 px; hidden ones (a tip under tissue: 64 of the 427 tips labelled) a median 4-43 px. No single
//! kind of error holds it back: each keypoint on the truth would give 0.41-0.49, every error
//! halved 0.55, the forceps' jaw tips named as the truth names them 0.41, the true classes
//! 0.39, and every keypoint on the truth 0.90 (the rest is missed and misclassed
//! instruments). Tried for `Edge` and `Head` on 2026-12-18 and not kept: a fourth look around
//! the two at twice the second look's resolution, trained as a fourth kind of crop (the later
//! looks two ninths of the crops each) put them further off (the hook's `Edge` a median 4.6
//! px against 3.8) and scored lower (validation keypoint AP 0.384 against 0.412, test 0.349
//! against 0.371, box AP 0.890 against 0.915); the same look with a stage not trained for it
//! lowered keypoint AP by up to 0.12. Reading the second look again around its own
//! keypoints, or the third again at other margins and averaging, moved it by -0.014 to
//! +0.024, within the spread between the validation and test images; so did scaling each
//! instrument's score by its keypoints' mean confidence (which lowered box AP).
//!
//! Longer training helps, and the training budget is what stops it here. The third command
//! with `--instrument-epochs 120` instead of 100 (2026-12-18) made the same whole-image
//! network, tensor for tensor, and a stage that kept epoch 98 (validation keypoint AP 0.439
//! against 0.412). On the test images it scores keypoint AP 0.411 (PCH 0.51, LND 0.31, FBF
//! 0.41) against 0.371, 0.613 at sigma 0.05, 0.731 at 0.1 and 0.904 at 1.0 (PCH 0.94, LND and
//! FBF 0.89); box AP 0.915 and the tissues as before. It took 23 min 58 s with nothing else
//! running (the 100-epoch command, rerun that evening, 21 min 54 s, remaking the shipped file
//! byte for byte), and 31 min 16 s in an earlier run on a machine running a sixth slower
//! (the same file byte for byte). It is not shipped yet: with it, two tests of the rules the
//! predictor applies to the stage's readings fail on their fresh frames (naming the forceps'
//! jaw tips by side put 5 forceps' tips 186 px in all from the truth against 174 as read, and
//! the mirrored looks did not bring the keypoints closer). Those rules were chosen with the
//! 100-epoch stage; they need checking again on the validation images with the new one.
//!
//! # Conventions
//! The forceps' jaw tips are named by side (see [`Class::jaws_are_named_by_side`] and
//! [`jaw_tips_out_of_side_order`], by which the predictor renames the stage's readings). Keypoint
//! confidences are the instrument stage's spatial probability within a cell of the keypoint;
//! tissue scores are mean class
//! probabilities, instrument scores the probability of being an instrument times that of the
//! class.

#[cfg(feature = "train")]
pub mod augment;
pub mod classes;
#[cfg(feature = "train")]
pub mod conv3x3;
#[cfg(feature = "train")]
pub mod crops;
mod fold;
pub mod infer;
pub mod instruments;
pub mod kernels;
pub mod net;
pub mod sample;
#[cfg(feature = "train")]
pub mod train;
pub mod weights;

pub use classes::{Class, ImagePoint, InstrumentPoints};
pub use infer::{Instrument, Prediction, Predictor, TissueMasks};
pub use net::{Model, Net, NetConfig};

/// Per-pixel classes in the network's output order; index 0 is "no tissue, no instrument",
/// the others are COCO category names of the project's datasets.
pub(crate) const CLASS_NAMES: [&str; 8] = [
    "none",
    "chicken_meat",
    "chicken_skin",
    "pig_liver",
    "pig_gallbladder",
    "LND",
    "FBF",
    "PCH",
];
/// Number of per-pixel classes.
pub const CLASS_COUNT: usize = CLASS_NAMES.len();
/// The first instrument class; classes `1..FIRST_INSTRUMENT_CLASS` are tissues.
pub(crate) const FIRST_INSTRUMENT_CLASS: usize = 5;
/// Instrument keypoints in dataset order (the seed paper's names).
pub const KEYPOINT_NAMES: [&str; 5] = ["TipLeft", "TipRight", "TipCenter", "Edge", "Head"];
/// Number of keypoints per instrument.
pub const KEYPOINT_COUNT: usize = KEYPOINT_NAMES.len();
/// Network output planes: class logits; per keypoint a "near" logit (is the keypoint within
/// [`NEAR_RADIUS_CELLS`] of this cell?); per keypoint the `(dx, dy)` offset from the cell to
/// the keypoint, in units of [`OFFSET_UNIT_CELLS`] output cells.
pub const OUTPUT_CHANNELS: usize = CLASS_COUNT + 3 * KEYPOINT_COUNT;
/// The first "near" plane.
#[cfg(feature = "train")]
pub(crate) const NEAR_PLANE: usize = CLASS_COUNT;
/// The first offset plane (`dx` of keypoint `k` is `OFFSET_PLANE + 2k`, `dy` the next).
#[cfg(feature = "train")]
pub(crate) const OFFSET_PLANE: usize = CLASS_COUNT + KEYPOINT_COUNT;
/// Cells this close to a keypoint (in output cells) are "near" it and learn its offset.
#[cfg(feature = "train")]
pub(crate) const NEAR_RADIUS_CELLS: f64 = 12.0;
/// Offsets are predicted in units of this many output cells (keeps them near 1).
pub const OFFSET_UNIT_CELLS: f32 = 16.0;

/// Whether class `c` is an instrument.
pub(crate) fn is_instrument(class: usize) -> bool {
    (FIRST_INSTRUMENT_CLASS..CLASS_COUNT).contains(&class)
}

/// Whether an instrument's `TipLeft`/`TipRight` are named by their side in the image: the
/// forceps' (LND, FBF) two jaws look alike, so datasets name the jaw tip on the left when
/// looking along the shaft towards the tip `TipLeft` (what an image can tell); a mirrored image
/// swaps them. The hook's are different points (tip and bend) and keep their names.
#[cfg(feature = "train")]
pub(crate) fn jaws_are_named_by_side(class: usize) -> bool {
    matches!(CLASS_NAMES.get(class), Some(&"LND") | Some(&"FBF"))
}

/// Whether an instrument's first two keypoints (`TipLeft`, `TipRight`; then `TipCenter`,
/// `Edge`, as image points) are the wrong way round for names by side
/// ([`Class::jaws_are_named_by_side`]): `TipLeft` is the one on the left when looking from `Edge`
/// towards `TipCenter` (image `y` pointing down; a tie keeps the order). The one definition
/// the dataset writer and the predictor both use. Panics with fewer than four points.
///
/// ```
/// use perception::model::jaw_tips_out_of_side_order;
/// // A shaft pointing down the image (Edge above TipCenter): its left is the image's right.
/// let named = [[12.0, 20.0], [8.0, 20.0], [10.0, 15.0], [10.0, 5.0]];
/// assert!(!jaw_tips_out_of_side_order(&named));
/// let swapped = [named[1], named[0], named[2], named[3]];
/// assert!(jaw_tips_out_of_side_order(&swapped));
/// ```
pub fn jaw_tips_out_of_side_order(points: &[[f64; 2]]) -> bool {
    let [left, right, centre, edge] = [points[0], points[1], points[2], points[3]];
    let d = [centre[0] - edge[0], centre[1] - edge[1]];
    // Negative on the left of d (image y down).
    let side = |p: [f64; 2]| d[0] * (p[1] - centre[1]) - d[1] * (p[0] - centre[0]);
    side(left) > side(right)
}

/// The class index of a COCO category name, if the model knows it.
pub(crate) fn class_of(name: &str) -> Option<usize> {
    CLASS_NAMES.iter().skip(1).position(|&n| n == name).map(|i| i + 1)
}

/// The burn device the model runs on by default: the flex CPU backend.
pub fn default_device() -> burn::prelude::Device {
    burn::prelude::Device::flex()
}

/// Where training runs: burn's flex CPU backend (the default, always built), or a GPU through
/// burn's `wgpu` backend (Vulkan, Metal or DirectX, with the crate's `wgpu` feature) or its
/// `cuda` backend (with the `cuda` feature). Inference and validation always run on the CPU
/// path ([`fast`]), so only the training steps move. Why a choice: the networks are sized
/// for a CPU budget, and a GPU is for wider ones (`--channels`) or more epochs than that budget
/// allows (how much faster a GPU trains them is not measured: this project's machines have
/// none).
///
/// The initial weights are drawn from the seed on the CPU whatever the device, so one seed
/// starts the same run everywhere; devices round differently, so runs on two devices agree to
/// rounding, not to the bit (on Mesa's lavapipe, a Vulkan driver that runs on the CPU, both
/// networks' losses over three epochs were within 1.3e-7 of flex's: test
/// `training_on_wgpu_follows_training_on_the_cpu`, built with `--features wgpu`). A seed
/// reproduces a run bit for bit on one device. On a device other than flex the 3x3
/// convolutions are burn's ([`conv3x3`] is a flex kernel). The `cuda` feature is neither
/// built nor tested here: its build script downloads an LLVM bundle from outside the package
/// registries (burn's `tracel-llvm-bundler`), which this project's machines cannot reach.
///
/// ```
/// use perception::model::TrainDevice;
/// let device: TrainDevice = "flex".parse()?;
/// assert_eq!(device, TrainDevice::Flex);
/// assert_eq!("cuda:1".parse::<TrainDevice>()?, TrainDevice::Cuda(1));
/// assert!("tpu".parse::<TrainDevice>().is_err());
/// // Parsing names what was asked; building a device needs its feature compiled in.
/// assert!(TrainDevice::Flex.burn_device().is_ok());
/// # Ok::<(), perception::PerceptionError>(())
/// ```
#[cfg(feature = "train")]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum TrainDevice {
    /// burn's pure-Rust CPU backend.
    #[default]
    Flex,
    /// The default adapter of burn's wgpu backend (a discrete GPU where there is one).
    Wgpu,
    /// The CUDA GPU of this index.
    Cuda(usize),
}

#[cfg(feature = "train")]
impl TrainDevice {
    /// The burn device; an error naming the cargo feature when this build lacks the backend.
    pub fn burn_device(self) -> crate::Result<burn::prelude::Device> {
        #[cfg(not(all(feature = "wgpu", feature = "cuda")))]
        let missing = |feature: &str| {
            crate::PerceptionError::Training(format!(
                "device {self}: this build has no {feature} backend; build with `--features {feature}`"
            ))
        };
        match self {
            Self::Flex => Ok(default_device()),
            #[cfg(feature = "wgpu")]
            Self::Wgpu => self.started(burn::prelude::Device::wgpu(burn::tensor::DeviceKind::DefaultDevice)),
            #[cfg(not(feature = "wgpu"))]
            Self::Wgpu => Err(missing("wgpu")),
            #[cfg(feature = "cuda")]
            Self::Cuda(index) => self.started(burn::prelude::Device::cuda(index)),
            #[cfg(not(feature = "cuda"))]
            Self::Cuda(_) => Err(missing("cuda")),
        }
    }

    /// `device` once one tensor has been made on it: GPU backends start lazily and panic where
    /// they find no adapter or driver, which this turns into an error naming the device.
    #[cfg(any(feature = "wgpu", feature = "cuda"))]
    fn started(self, device: burn::prelude::Device) -> crate::Result<burn::prelude::Device> {
        let probe = device.clone();
        let started = std::panic::catch_unwind(std::panic::AssertUnwindSafe(move || {
            burn::prelude::Tensor::<1>::zeros([1], &probe).into_data()
        }));
        started.map(|_| device).map_err(|panic| {
            let why = panic
                .downcast_ref::<String>()
                .map(String::as_str)
                .or_else(|| panic.downcast_ref::<&str>().copied())
                .unwrap_or("it panicked");
            crate::PerceptionError::Training(format!("device {self}: could not start: {why}"))
        })
    }
}

#[cfg(feature = "train")]
impl std::fmt::Display for TrainDevice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Flex => f.write_str("flex"),
            Self::Wgpu => f.write_str("wgpu"),
            Self::Cuda(index) => write!(f, "cuda:{index}"),
        }
    }
}

#[cfg(feature = "train")]
impl std::str::FromStr for TrainDevice {
    type Err = crate::PerceptionError;

    /// `flex`, `wgpu`, `cuda` (device 0) or `cuda:N`.
    fn from_str(text: &str) -> crate::Result<Self> {
        let bad = || crate::PerceptionError::Training(format!("device '{text}': expected flex, wgpu, cuda or cuda:N"));
        match text {
            "flex" => Ok(Self::Flex),
            "wgpu" => Ok(Self::Wgpu),
            "cuda" => Ok(Self::Cuda(0)),
            _ => text
                .strip_prefix("cuda:")
                .and_then(|n| n.parse().ok())
                .map(Self::Cuda)
                .ok_or_else(bad),
        }
    }
}

pub use imaging::RgbView;

/// Mean and spread the network's input is normalised with (per channel, on 0..1 values).
pub(crate) const INPUT_MEAN: f32 = 0.45;
pub(crate) const INPUT_SCALE: f32 = 1.0 / 0.25;

/// Area-averaging resize of an RGB image to `[w, h]` (`imaging`'s, exact block means for
/// whole-number factors). Used identically in training and inference so both see the same
/// blur. An empty image gives a black input.
pub fn resize_rgb(image: RgbView<'_>, size: [usize; 2]) -> Vec<u8> {
    match image.resize_area(size[0], size[1]) {
        Ok(small) => small.into_data(),
        Err(_) => vec![0; size[0] * size[1] * 3],
    }
}

/// The default model, built into the binary (trained on simulator data of both scenes; the
/// commands that reproduce it are in this module's docs).
pub const SHIPPED_MODEL: &[u8] = include_bytes!("../../models/default.safetensors");
