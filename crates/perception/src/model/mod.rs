//! The tissue-and-instrument model, two networks in one file: a small fully convolutional
//! whole-image network ([`net::Net`]) that gives, for a rectified left image, per-pixel classes
//! (the four tissues, the three instruments, nothing) and, for each instrument keypoint,
//! whether it is near each pixel and the pixel's offset to it; and an instrument stage
//! ([`instruments::InstrumentNet`]) that reads each instrument's class and five keypoints from
//! crops of the full-resolution image (when the model has one, its readings replace the first
//! network's instrument classes and keypoint votes). [`infer`] turns the outputs into scored
//! COCO-style instances ([`TissueMasks`], [`InstrumentKeypoints`]), with the instruments'
//! masks from the stage's mask head, or else sharpened at full resolution by [`sharpen`];
//! [`train`] fits both to a
//! COCO dataset from scratch; [`weights`] stores them as safetensors; [`fast`] runs both.
//!
//! # Backend
//! Training uses burn 0.22 with its pure-Rust `flex` CPU backend (autodiff, Adam, batch norm;
//! the crate's `cuda` and `wgpu` features add burn's GPU backends for larger models, chosen by
//! [`TrainDevice`], `dissect vision train --device`), with
//! the 3x3 convolutions on kernels of our own ([`conv3x3`]) and the 1x1 ones as matrix
//! products (`net::apply_pointwise`): burn's convolutions, forward and backward, took most
//! of a training step. One training step of 8 images at 320x256 took 435-621 ms with them
//! against 783-927 ms with burn's (2026-12-18, `--example model_speed`; about 1 s on
//! 2026-12-15 with another job sharing the cores). Burn's forward pass of one image took 35-100 ms, too slow
//! for the 30 ms frame budget, so inference runs on [`fast::FastNet`] (batch norm folded,
//! direct AVX2 convolutions): about 20 ms of one core per image, numerically equal to burn's
//! output (test `the_fast_path_computes_what_burn_computes`). The instrument stage runs the
//! same way ([`fast::FastInstrumentNet`]; burn's forward pass took about 5 ms per 96x96 crop,
//! mostly per-operation overhead, the folded one 0.9 ms, and sampling a crop 0.2-0.9 ms, on
//! 2026-12-17 after the kernel work described in [`fast`]; before it 1.8 and 0.3-1.3 ms); the
//! stage took 7.6-8.5 ms per frame in all (three looks at each instrument found), and with
//! the second and third looks also read mirrored, beside the plain ones, 6.8-6.9 ms against
//! 5.7-6.5 on 2026-12-18 (`dissect bench vision`, alternating with the binary before). One
//! training step of 24 crops takes about 0.25 s (0.17 s on 2026-12-18, with the `dissect`
//! binary keeping freed memory: see its `keep_freed_memory`). Figures: `cargo run --release -p
//! dissect-perception --example model_speed` and `dissect bench vision`.
//!
//! Why burn and not candle, measured on these two networks (`bench/candle_compare`, a package
//! outside the workspace that writes both networks out layer for layer in candle 0.11 and in
//! burn's own layers, with the same parameter counts, and alternates them in one run; two runs
//! on 2 cores, 2026-12-18): a training step of the whole-image network (8 images of 320x256)
//! took 564-626 ms as we train it, 929-979 with burn's layers and 3015-3157 with candle's; one
//! of the stage (24 crops of 96x96) 165-187, 236-307 and 775-953 ms. So candle is about 3.2
//! times slower than burn `flex` alone, and 5 times slower than the training that ships. For
//! one frame's inference, candle's forward pass of the whole-image network took 79-95 ms
//! against burn's 33-42 and our folded path's 6.7-9.4.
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
//! How the models shipped before were made (the commands above, up to commit 1fffff6, with
//! burn's convolutions; the fourth command retrained the stage alone on a model's whole-image
//! network):
//!
//! ```text
//! dissect vision train --data train --val val --out default.safetensors --epochs 4 --instrument-epochs 80 --seed 1
//! dissect vision train --data train --val val --out upright.safetensors --init default.safetensors --epochs 0 --instrument-epochs 80 --seed 1
//! ```
//!
//! The third command made the whole-image network (4 epochs, 9.5 minutes on 2 cores, on
//! 2026-12-15; epoch 3 kept) and an instrument stage with unturned looks; the fourth trains the
//! stage with upright looks afresh on that network (80 epochs, 26 minutes on 2026-12-17), and
//! `upright.safetensors` was what shipped. Since 2026-12-18 the stage has a mask head
//! ([`instruments::InstrumentConfig::mask_head`]): the fourth command with
//! `--init crates/perception/models/default.safetensors` as it was that day (commit 037df1a)
//! made the shipped stage in 23 min (kept epoch 67), on a day this machine ran the unchanged
//! whole-image training a quarter slower than the day before and with tests sharing the cores
//! at low priority; the whole-image network in the file is the one shipped before, tensor for
//! tensor. The third command with that code took 29 min 25 s with nothing else running
//! (whole-image network 9.8 min, the same tensors as that morning's; stage 19.4 min, epoch 71
//! kept). Later that day the stage was retrained with keypoints read as pixel indices
//! ([`instruments::keypoint_point`]): the fourth command with `--init` the model as it was at
//! commit f72774e made the shipped stage in 22 min 14 s (kept epoch 80), the whole-image
//! tensors again unchanged. The third command with that code (807da29) then took 31 min 9 s:
//! whole-image network 11.3 min for the same tensors as the 29 min 25 s run's (the machine a
//! seventh slower), stage 19.7 min with the same losses epoch for epoch as the retraining
//! (epoch 69 kept, validated on that machine's whole-image network). The stage was then
//! retrained once more, for the rules validation runs (the forceps' tips named by side,
//! mirrored looks: [`infer::InferOptions`]) and the stage kept by the validation score rather
//! than its median keypoint error ([`train::train_instruments`]): the fourth command with
//! `--init` the model of f72774e, run with builds sharing the cores, took 21 min 17 s and kept
//! epoch 79 of 80; the losses are the same epoch for epoch as the run before, and the
//! whole-image tensors again unchanged (65 of 65). The third command with that code (dee254e),
//! nothing else running, took 32 min 1 s (whole-image network 10.4 min, stage 21.5 min, both
//! with the same losses epoch for epoch as before; stage epoch 70 kept on that machine's
//! whole-image network): over the 30-minute budget on a day the same stage epochs took a
//! median 16.0 s against 14.3 s.
//!
//! What reproduces bit for bit, measured on 2026-12-17 (a machine with AVX2 and no AVX-512):
//! - The instrument stage, with the code that trained it (commit 329177e). It learns from
//!   ground-truth crops, not from the whole-image network, so its weights do not depend on
//!   which network it is added to (only the epoch kept does, through validation). The third
//!   command alone, run with that code that day, made a stage equal to the shipped one tensor
//!   for tensor, and kept the same epoch (78); so with that code the fourth command with
//!   `--init crates/perception/models/default.safetensors` remakes the shipped stage. Since
//!   then this crate reads JSON floats exactly (serde_json's `float_roundtrip`, as Python reads
//!   them), and with it the same command's stage losses differ from epoch 5 on, in the ninth
//!   digit (likely a dataset coordinate the old parser read one unit in the last place off):
//!   it made a stage that kept epoch 79 and scores the same within noise (with the shipped
//!   whole-image network, validation box AP 0.84 and keypoint AP 0.32, against 0.84 and 0.33).
//! - Whole-image training, run to run: three runs of the third command hours apart (one with
//!   builds sharing the cores, one with the exact float reading) gave the same losses and the
//!   same weights.
//! - The third command, rerun on 2026-12-18 with that day's code (new decoding rules in
//!   [`infer`] and [`sharpen`], which validation runs, and the faster validation of the stage),
//!   kept the same epochs (4 and 79) and made the same tensors as the run of 2026-12-17, in
//!   25 min 55 s (whole-image network 9.9 min, stage 16.0).
//!
//! What does not: that machine's whole-image network. With the same code, data and command as
//! on 2026-12-15, every one of its tensors differs from the shipped one at epoch 3, and its own
//! validation kept epoch 4. The likely cause is the instruction set: burn picks its SIMD
//! kernels at run time (its SIMD library has AVX-512 ones), and this project's stereo
//! benchmarks of that period ran on a machine with AVX-512. Its networks, with the shipped stage added, score
//! lower (`dissect vision predict`, then `eval`): on the validation images box AP 0.82 and
//! keypoint AP 0.31 (epoch 3) and 0.84 and 0.31 (epoch 4), against 0.84 and 0.33 for the shipped
//! model; on the test images (epoch 4) 0.82 and 0.31 against 0.84 and 0.34. So the shipped
//! network stays.
//!
//! The scores of the model shipped up to 1fffff6 on 200 images rendered from seeds never used
//! for training (`dissect sim dataset --scene both --count 200 --seed 3000`, then `dissect
//! vision predict` and `dissect vision eval`; the README's results table gives the current
//! model's): the tissues met their targets; box AP was 0.921 (the stage's masks took it from 0.865 to 0.895, taking each pixel from the finest
//! look's mask to 0.913, the stage retrained with keypoints as pixel indices to 0.917, the
//! last retraining to 0.921); the instrument stage places the keypoints a median 1.5% (wrist)
//! to 3.4% (second jaw tip or the hook's bend) of the instrument's size off, keypoint AP 0.37
//! at OKS sigma 0.025 (0.32 before the forceps' tips were named by side and the looks read
//! mirrored too; the stage shipped before the mask head, 0.36 before keypoints were read as
//! pixel indices, [`instruments::keypoint_point`]: retrained stages differ by that much), and
//! still takes a fifth of the LND and of the FBF for a PCH. Keypoint AP at that sigma asks
//! for nearly exact keypoints: the ground truth itself plus 0.5 px of noise per axis scores
//! 0.94 (`cargo run --release -p dissect-perception --example oks_ceiling -- GT.json`). The
//! stage's 80 epochs (50 before) took the class loss from 0.59 to 0.49 and keypoint AP from
//! 0.16 to 0.24 (upright looks then to 0.34, separated jaw tips to 0.36), and both improved
//! to the end of the schedule (with the mask head it kept epoch 67):
//! the training budget (30 minutes) is what holds the stage back here (the 50-epoch stage did
//! as well on its 1,600 training images as on new ones: keypoint AP 0.17 and 0.16, box AP 0.76
//! on both).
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
//! # How the README's perception figures came to be
//! The README gives the current figures; these are its rows as they stood on 2026-12-18 before
//! the model was trained again with [`conv3x3`],
//! with how each rule, retraining and kernel change moved them (the same data and commands).
//!
//! - Accuracy (200 test images, seed 3000): tissue segm AP: pig_liver 0.997, pig_gallbladder 0.984,
//!   chicken_meat 0.932, chicken_skin 0.928 (met); box AP 0.921 overall (met; tissues 0.96-0.98,
//!   PCH 0.88, LND 0.83, FBF 0.84: 8 of 37 LND and 7 of 32 FBF found still classed as PCH, and
//!   hidden tips leave the class to chance; with every instrument found given its true class it
//!   would be 0.945); instrument segm AP LND 0.79, FBF 0.81, PCH 0.86. Since 2026-12-18 the
//!   instrument stage's mask head gives the instruments' masks and boxes (box AP 0.865 -> 0.895,
//!   instrument segm AP 0.63-0.70 -> 0.77-0.83); later that day each pixel comes from the finest of
//!   the three looks' masks that holds it, and a blob none of them finds an instrument in is
//!   dropped (box AP 0.895 -> 0.913, instrument segm AP LND 0.78, FBF 0.80, PCH 0.85; validation
//!   0.892 -> 0.899), the stage retrained with that code (keypoints as pixel indices, below) took
//!   box AP to 0.917 (validation 0.918), and the stage retrained for the rules below to 0.921
//!   (validation 0.913); before that, sharpening the first network's masks at full resolution had
//!   taken box AP from 0.78 to 0.84, and stray tissue dropped twice over, sharpening by each
//!   tissue's own colour and joining the jaws cut off at the wrist from 0.84 to 0.86. Keypoint AP
//!   0.37 (PCH 0.47, LND 0.31, FBF 0.33; validation 0.40) at OKS sigma 0.025, with median keypoint
//!   errors of 1.5% (TipCenter), 2.3% (TipLeft), 2.4% (Edge, Head), 3.4% (TipRight) of the
//!   instrument's size; at sigma 0.05 keypoint AP is 0.55, at 0.1 0.69 (PCH 0.81). On 2026-12-18
//!   the forceps' jaw tips the stage reads were renamed by side by the rule that names them in the
//!   datasets (it had a quarter of the LND's the wrong way round; keypoint AP 0.321 -> 0.339,
//!   validation 0.338 -> 0.368), the second and third crops read mirrored as well, each keypoint
//!   the confidence-weighted mean of both readings (-> 0.365, validation 0.411; about 1 ms more per
//!   frame), and the stage, retrained with these rules and kept by its validation score instead of
//!   its median keypoint error, scores 0.369. Keypoints are pixel indices, as COCO and the renderer
//!   have them (the centre of pixel k at k): the stage had put them where crops put a pixel's
//!   centre, half a pixel right and down, and keeping the two apart took keypoint AP from 0.305 to
//!   0.320 with the stage trained before; the stage retrained with it scores 0.321 (validation
//!   0.338 against 0.325), 0.52 / 0.67 at sigma 0.05 / 0.1 (0.55 / 0.71 before). The stage shipped
//!   before the mask head scored 0.36 (moving apart two jaw tips read at one place took it from
//!   0.34); retrained stages differ by that much run to run (one with a mask head that cannot touch
//!   the shared layers scored 0.29). Upright second and third looks took keypoint AP from 0.24. At
//!   sigma 0.025 even the ground truth plus 0.5 px of noise per axis scores only 0.94 (PCH 0.92),
//!   and plus 1 px 0.80 (`cargo run --release -p dissect-perception --example oks_ceiling --
//!   GT.json`)
//! - Inference (`dissect bench vision`, 640x512): 23.0-26.6 ms median, p90 25.9-28.8 (resize
//!   1.6-1.7, network 5.9-7.8, decoding with the masks' sharpening 6.1-7.6, instrument stage
//!   7.6-8.5 ms: three looks per instrument found); five runs alternating with the binary from
//!   before the kernel work of 2026-12-17 (wider AVX2 tiles, stride-2 loads without gathers, SSE
//!   for narrow rows, crops sampled on both cores), which took 30.4-36.5 ms (network 9.2-11.7,
//!   instrument stage 11.3-13.8), on a day `dissect bench render` took 34-37 ms instead of 23-25.
//!   On 2026-12-18, seven runs alternating with that binary: 21.4-27.6 ms median (decoding 7.8-9.0
//!   ms: the stray check repeats, and sharpening compares with each tissue's colour) against
//!   20.9-25.4 (decoding 7.0-8.3); p90 up to 32.7 and 33.9 in the noisiest run of each. Later that
//!   day, with the stage's mask head (its first look gives the instruments' pixels, and only
//!   instruments it gives none are sharpened), three runs alternating with the binary and model of
//!   2026-12-17: 19.9-23.0 ms median (decoding 6.8-7.6, instrument stage 5.3-7.0) against
//!   21.1-24.1, p90 up to 26.8 against 29.0. With all three looks masked (two more mask-head
//!   passes; the pixels walked row by row on both cores, the sign of four agreeing cell corners
//!   taken without interpolating), five runs alternating with that binary: 21.4-27.6 ms median
//!   (decoding 7.0-9.0, instrument stage 6.0-7.8) against 21.1-23.0 (decoding 7.1-7.6, instrument
//!   stage 5.4-6.5), p90 up to 32.7 against 30.1 in the noisiest run of each; with the stage
//!   retrained that day, three more: 22.0-28.3 ms against 21.0-27.3 (the slowest pair in a slow
//!   stretch of the machine, network 7.4 against 7.5). Later that day, with the second and third
//!   looks read mirrored as well (each beside its plain look on the other core, the crop sampled
//!   once), four runs alternating with the binary before: 20.3-25.3 ms median (instrument stage
//!   6.8-8.1) against 19.5-24.3 (5.7-6.5), p90 up to 31.5 against 26.9
//!
//! # Training time
//! The third command, 1,600 images, 4 + 80 epochs, 2 cores (the README's results table gives
//! the latest figure; the target is 30 minutes):
//! - 2026-12-15: 28 min 42 s (whole-image network 9.5 min, stage 19).
//! - 2026-12-17: 42 min with builds sharing the cores for part of it (13.5 + 28.5), on a day
//!   `dissect bench render` ran at 45 ms instead of 23-25; later that day, nothing else
//!   running and the faster inference kernels (validation runs every epoch), 33 min 12 s
//!   (10.8 + 22.3). The stage alone (the fourth command) took 26 min that day.
//! - 2026-12-18: 25 min 55 s (9.9 + 16.0) with the stage validated from the whole-image
//!   network's looks taken once and freed memory kept by the process (a few builds at low
//!   priority sharing the cores); with the stage's mask head 29 min 25 s (9.8 + 19.4); with
//!   keypoints read as pixel indices 31 min 9 s (11.3 + 19.7: the same whole-image tensors
//!   as the 29 min 25 s run, the machine a seventh slower); with the final code of that day
//!   (dee254e) 32 min 1 s (10.4 + 21.5; median stage epoch 16.0 s against 14.3 s in the
//!   31 min 9 s run, the fastest 12.8 s against 12.6: the machine's pace, the mirrored looks
//!   in each validation about 0.2 s). The same work took 29 min 25 s to 32 min 1 s that day.
//! - 2026-12-18, later: with the training convolutions on [`conv3x3`]'s kernels and the 1x1
//!   ones as matrix products, 18 min 33 s (5.7 + 12.7; whole-image epochs 82-90 s against
//!   about 156, stage epochs 8.9-10.9 s against 12-16), nothing else running. A profile before
//!   the change had burn's convolutions, forward and backward, taking most of both trainings;
//!   beside the same stage epochs of the binary before, run one after the other, 10 s against
//!   13 s. With the stage's 100 epochs that now ship, 21 min 47 s (5.7 + 15.9).
//!
//! Tried and not kept, both giving the same bytes:
//! - Each batch's augmentation in a helper thread while the step before runs (both
//!   networks): 13.5 s against 13.4 s per stage epoch over ten epochs each, alternating.
//! - Both networks at once, in two threads (the stage learns from ground-truth crops, so only
//!   its validation needs the whole-image network; its epochs waited for it, their weights
//!   kept, and were validated in order afterwards: the same file, same kept epoch 70): 31 min
//!   38 s against 32 min 1 s one after the other (2026-12-18, nothing else running, 3.3 GB
//!   resident). Alone each training keeps two cores busy about 1.45 of 2, yet beside each
//!   other the whole-image epochs took 239-272 s instead of about 156 and the stage's about
//!   twice as long: the two compete for memory bandwidth and caches more than they fill idle
//!   cores.
//!
//! # Conventions
//! The forceps' jaw tips are named by side (see [`jaws_are_named_by_side`] and
//! [`jaw_tips_out_of_side_order`], by which the predictor renames the stage's readings). Keypoint
//! confidences are the spatial probability within a cell of the keypoint (instrument stage) or
//! the share of votes that agree (whole-image network alone); tissue scores are mean class
//! probabilities, instrument scores the probability of being an instrument times that of the
//! class.

pub mod augment;
pub mod conv3x3;
pub mod fast;
pub mod infer;
pub mod instruments;
pub mod net;
pub mod sample;
pub mod sharpen;
pub mod train;
pub mod weights;

pub use infer::{InstrumentKeypoints, Prediction, Predictor, TissueMasks};
pub use net::{Net, NetConfig};

/// Per-pixel classes in the network's output order; index 0 is "no tissue, no instrument",
/// the others are COCO category names of the project's datasets.
pub const CLASS_NAMES: [&str; 8] = [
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
pub const FIRST_INSTRUMENT_CLASS: usize = 5;
/// Instrument keypoints in dataset order (the seed paper's names).
pub const KEYPOINT_NAMES: [&str; 5] = ["TipLeft", "TipRight", "TipCenter", "Edge", "Head"];
/// Number of keypoints per instrument.
pub const KEYPOINT_COUNT: usize = KEYPOINT_NAMES.len();
/// Network output planes: class logits; per keypoint a "near" logit (is the keypoint within
/// [`NEAR_RADIUS_CELLS`] of this cell?); per keypoint the `(dx, dy)` offset from the cell to
/// the keypoint, in units of [`OFFSET_UNIT_CELLS`] output cells.
pub const OUTPUT_CHANNELS: usize = CLASS_COUNT + 3 * KEYPOINT_COUNT;
/// The first "near" plane.
pub const NEAR_PLANE: usize = CLASS_COUNT;
/// The first offset plane (`dx` of keypoint `k` is `OFFSET_PLANE + 2k`, `dy` the next).
pub const OFFSET_PLANE: usize = CLASS_COUNT + KEYPOINT_COUNT;
/// Cells this close to a keypoint (in output cells) are "near" it and learn its offset.
pub const NEAR_RADIUS_CELLS: f64 = 12.0;
/// Offsets are predicted in units of this many output cells (keeps them near 1).
pub const OFFSET_UNIT_CELLS: f32 = 16.0;

/// Whether class `c` is an instrument.
pub fn is_instrument(class: usize) -> bool {
    (FIRST_INSTRUMENT_CLASS..CLASS_COUNT).contains(&class)
}

/// Whether an instrument's `TipLeft`/`TipRight` are named by their side in the image: the
/// forceps' (LND, FBF) two jaws look alike, so datasets name the jaw tip on the left when
/// looking along the shaft towards the tip `TipLeft` (what an image can tell); a mirrored image
/// swaps them. The hook's are different points (tip and bend) and keep their names.
pub fn jaws_are_named_by_side(class: usize) -> bool {
    matches!(CLASS_NAMES.get(class), Some(&"LND") | Some(&"FBF"))
}

/// Whether an instrument's first two keypoints (`TipLeft`, `TipRight`; then `TipCenter`,
/// `Edge`, as image points) are the wrong way round for names by side
/// ([`jaws_are_named_by_side`]): `TipLeft` is the one on the left when looking from `Edge`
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
pub fn class_of(name: &str) -> Option<usize> {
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

impl std::fmt::Display for TrainDevice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Flex => f.write_str("flex"),
            Self::Wgpu => f.write_str("wgpu"),
            Self::Cuda(index) => write!(f, "cuda:{index}"),
        }
    }
}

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

/// A borrowed RGB image: `height * width * 3` bytes, row after row.
#[derive(Clone, Copy, Debug)]
pub struct RgbView<'a> {
    pub width: usize,
    pub height: usize,
    pub data: &'a [u8],
}

impl<'a> RgbView<'a> {
    /// Checks the length.
    pub fn new(width: usize, height: usize, data: &'a [u8]) -> crate::Result<Self> {
        if width == 0 || height == 0 || data.len() != width * height * 3 {
            return Err(crate::PerceptionError::Image(format!(
                "an RGB image of {width}x{height} needs {} bytes, got {}",
                width * height * 3,
                data.len()
            )));
        }
        Ok(Self { width, height, data })
    }
}

/// Mean and spread the network's input is normalised with (per channel, on 0..1 values).
pub(crate) const INPUT_MEAN: f32 = 0.45;
pub(crate) const INPUT_SCALE: f32 = 1.0 / 0.25;

/// Area-averaging resize of an RGB image to `[w, h]` (exact 2x2 means for the usual
/// halving, a box filter over the covered source pixels otherwise). Used identically in
/// training and inference so both see the same blur.
pub fn resize_rgb(image: RgbView<'_>, size: [usize; 2]) -> Vec<u8> {
    if [image.width, image.height] == size {
        return image.data.to_vec();
    }
    let [w, h] = size;
    let (sx, sy) = (image.width as f64 / w as f64, image.height as f64 / h as f64);
    let mut out = vec![0u8; w * h * 3];
    for y in 0..h {
        let y0 = (y as f64 * sy).floor() as usize;
        let y1 = (((y + 1) as f64 * sy).ceil() as usize).clamp(y0 + 1, image.height);
        for x in 0..w {
            let x0 = (x as f64 * sx).floor() as usize;
            let x1 = (((x + 1) as f64 * sx).ceil() as usize).clamp(x0 + 1, image.width);
            let mut sum = [0u32; 3];
            for v in y0..y1 {
                let row = &image.data[(v * image.width + x0) * 3..(v * image.width + x1) * 3];
                for px in row.chunks_exact(3) {
                    sum[0] += px[0] as u32;
                    sum[1] += px[1] as u32;
                    sum[2] += px[2] as u32;
                }
            }
            let n = ((y1 - y0) * (x1 - x0)) as u32;
            for c in 0..3 {
                out[(y * w + x) * 3 + c] = ((sum[c] + n / 2) / n) as u8;
            }
        }
    }
    out
}

/// The default model, built into the binary (trained on simulator data of both scenes; the
/// commands that reproduce it are in this module's docs).
pub const SHIPPED_MODEL: &[u8] = include_bytes!("../../models/default.safetensors");

/// Loads the built-in default model.
pub fn shipped_model(device: &burn::prelude::Device) -> crate::Result<(Net, weights::ModelInfo)> {
    weights::from_bytes(std::path::Path::new("<built-in model>"), SHIPPED_MODEL.to_vec(), device)
}
