//! The instrument stage: a second, small network that looks at each instrument the first one
//! found, in square crops of the full-resolution image, and gives its class, its five
//! keypoints and (with a mask head) its pixels.
//!
//! Why a second stage: in the whole-image network an instrument is a few hundred cells among
//! twenty thousand at a quarter of the camera's resolution, and its keypoint heads learned
//! next to nothing within a CPU training budget (keypoint AP 0, keypoints a box's width off,
//! every instrument called PCH). A crop normalises position and scale, so every training
//! example is about one instrument's shape at the size the keypoints need (Mask R-CNN's
//! keypoint head works on box crops for the same reason).
//!
//! Three looks: the first crop is a square of [`CROP_MARGIN`] times the box's longer side
//! around its centre (so the tips of a hook hidden under tissue just beyond the visible mask
//! are still inside it); the box of an instrument holds its whole visible shaft, so the second
//! crop is taken around the keypoints the first look found ([`SPAN_MARGIN`] times their span),
//! where the end effector fills the crop; the third around the tips and wrist the second found
//! ([`TIP_MARGIN`] times their span), where a jaw or a hook is a dozen cells long rather than
//! four, to place the tips. Training draws all three kinds of crop, shifted, scaled, turned and
//! mirrored.
//!
//! Upright looks: the second and third crops are turned so that the wrist (from `Edge` to
//! `TipCenter`, as the look before placed them) points up ([`shaft_turn`]). Datasets name the
//! forceps' look-alike jaw tips by their side of that direction, so in an upright crop
//! `TipLeft` is simply the tip on the left; in unturned crops the stage had to work the sides
//! out from a wrist at any angle, and on forceps it often put both tips on the same jaw: on the
//! 200 test images 47% of the forceps had their two tips placed less than 30% of the true
//! distance apart, 29% with upright looks (which took keypoint AP from 0.24 to 0.34). Training
//! turns these crops upright about the true wrist, give or take
//! `CropAugment::upright_turn_deg` (in training's crops).
//!
//! Keypoints: each has a map of cell logits at a quarter of the crop, trained on the
//! cross-entropy of its spatial softmax against a one-cell Gaussian at the keypoint (as Mask
//! R-CNN's keypoint head; strong gradients from the first step) plus the distance of its
//! soft-argmax (expected position) from the keypoint, which asks for sub-cell precision; a
//! keypoint is read as the probability-weighted mean of the cells near the map's peak (two
//! jaw tips read at one place are moved apart where a map allows, `separate_tips`). The
//! class is read from per-cell class logits under the tips' and wrist's maps, plus crop-wide
//! logits from the deepest features.
//!
//! Mask: one more decoder level, at half the crop,
//! gives per cell the logit of its being the instrument's ([`MASK_CELL_PX`] crop pixels a
//! cell), trained on the binary cross-entropy against the share of the cell's pixels that are
//! the instrument's. Training masks only the first look's kind of crop (around the box: the
//! mask head runs on the crops of that kind alone); inference masks all three looks and takes
//! the pixels of positive logit, bilinear between cell centres, each pixel from the finest
//! look that holds it ([`instrument_pixels`]), for the instrument's mask and box: the
//! whole-image network's blob is at a quarter of the camera's resolution.

use burn::nn::conv::Conv2d;
use burn::prelude::*;
use burn::tensor::activation::log_softmax;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::kernels::{FastInstrumentNet, InstrumentMaps};
use super::net::{apply_pointwise, pointwise, upsample2, ConvBnRelu};
use super::{RgbView, CLASS_COUNT, FIRST_INSTRUMENT_CLASS, INPUT_MEAN, INPUT_SCALE, KEYPOINT_COUNT};
use crate::coco::Keypoint;

/// Number of instrument classes (LND, FBF, PCH: classes `FIRST_INSTRUMENT_CLASS..`).
pub const INSTRUMENT_CLASSES: usize = CLASS_COUNT - FIRST_INSTRUMENT_CLASS;
/// The crop side over the box's longer side.
pub(crate) const CROP_MARGIN: f64 = 1.3;
/// The second look's crop side over the longer side of the keypoints' span.
pub(crate) const SPAN_MARGIN: f64 = 1.6;
/// The second look's smallest crop side, image pixels.
pub(crate) const MIN_SPAN_SIDE: f64 = 48.0;
/// The keypoints the third look places: `TipLeft`, `TipRight`, `TipCenter` (the end effector).
pub(crate) const TIP_KEYPOINTS: usize = 3;
/// The third look's crop side over the longer side of the tips' span.
pub(crate) const TIP_MARGIN: f64 = 1.6;
/// The third look's smallest crop side, image pixels.
pub(crate) const MIN_TIP_SIDE: f64 = 32.0;
/// Crop pixels per keypoint-map cell.
pub const CELL_PX: usize = 4;
/// Crop pixels per mask cell.
pub const MASK_CELL_PX: usize = 2;

/// The instrument network's shape, stored in the model file's metadata. Its second and third
/// looks are turned upright ([`shaft_turn`]) and it has a mask head
/// ([`InstrumentOutput::mask_logits`]); the file still says so (`"upright_looks": true,
/// "mask_head": true`), and files of stages without either (before 2026-12) are refused.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "InstrumentConfigFile", into = "InstrumentConfigFile")]
pub struct InstrumentConfig {
    /// Channels of the four levels (1/2 .. 1/16 of the crop).
    pub channels: [usize; 4],
    /// Crop side in pixels (a multiple of 16).
    pub crop_size: usize,
}

impl Default for InstrumentConfig {
    fn default() -> Self {
        Self {
            channels: [16, 32, 48, 64],
            crop_size: 96,
        }
    }
}

/// [`InstrumentConfig`] as model files write it (with the two switches older stages lacked).
#[derive(Serialize, Deserialize)]
struct InstrumentConfigFile {
    channels: [usize; 4],
    crop_size: usize,
    #[serde(default)]
    upright_looks: bool,
    #[serde(default)]
    mask_head: bool,
}

impl TryFrom<InstrumentConfigFile> for InstrumentConfig {
    type Error = String;

    fn try_from(file: InstrumentConfigFile) -> Result<Self, String> {
        for (field, on) in [("upright_looks", file.upright_looks), ("mask_head", file.mask_head)] {
            if !on {
                return Err(format!(
                    "{field}: false or missing, a stage from before upright looks and its mask head, which this build no longer reads"
                ));
            }
        }
        Ok(Self {
            channels: file.channels,
            crop_size: file.crop_size,
        })
    }
}

impl From<InstrumentConfig> for InstrumentConfigFile {
    fn from(config: InstrumentConfig) -> Self {
        Self {
            channels: config.channels,
            crop_size: config.crop_size,
            upright_looks: true,
            mask_head: true,
        }
    }
}

impl InstrumentConfig {
    /// Side of the keypoint maps, in cells.
    #[cfg(feature = "train")]
    pub(crate) fn map_size(&self) -> usize {
        self.crop_size / CELL_PX
    }

    /// Side of the mask, in cells ([`MASK_CELL_PX`] crop pixels each).
    #[cfg(feature = "train")]
    pub(crate) fn mask_size(&self) -> usize {
        self.crop_size / MASK_CELL_PX
    }

    /// Checks what a configuration read from a file must satisfy.
    pub fn check(&self) -> Result<(), String> {
        if self.channels.iter().any(|&c| c == 0 || c > 512) {
            return Err(format!("channels {:?}: each must be in 1..=512", self.channels));
        }
        if self.crop_size == 0 || self.crop_size % 16 != 0 || self.crop_size > 1024 {
            return Err(format!(
                "crop_size {}: must be a positive multiple of 16, at most 1024",
                self.crop_size
            ));
        }
        Ok(())
    }
}

/// The instrument network: an encoder to 1/16 of the crop, a decoder back to 1/4 (the
/// keypoint maps) and per-cell class logits, read where the keypoint maps put the end effector.
#[derive(Module, Debug)]
pub struct InstrumentNet {
    pub(crate) down1: ConvBnRelu,
    pub(crate) level1: ConvBnRelu,
    pub(crate) down2: ConvBnRelu,
    pub(crate) level2: ConvBnRelu,
    pub(crate) down3: ConvBnRelu,
    pub(crate) level3: ConvBnRelu,
    pub(crate) down4: ConvBnRelu,
    pub(crate) level4: ConvBnRelu,
    pub(crate) project4: Conv2d,
    pub(crate) up3: ConvBnRelu,
    pub(crate) project3: Conv2d,
    pub(crate) up2: ConvBnRelu,
    pub(crate) keypoints: Conv2d,
    pub(crate) class: Conv2d,
    /// Class logits from the mean of the deepest features over the crop, added to those read
    /// at the end effector (a direct path for the class into the shared layers).
    pub(crate) class_global: Conv2d,
    /// The mask head: a decoder level at half the crop.
    pub(crate) mask: MaskHead,
    /// Crop side in pixels (a constant of the module, not a parameter).
    pub(crate) crop_size: usize,
}

/// The decoder's last level, at half the crop's resolution, and the mask logits read from it.
#[derive(Module, Debug)]
pub struct MaskHead {
    pub(crate) project2: Conv2d,
    pub(crate) up1: ConvBnRelu,
    pub(crate) logits: Conv2d,
}

/// What the network says about a batch of crops.
pub struct InstrumentOutput {
    /// `[batch, KEYPOINT_COUNT, 2]`: expected keypoint positions in crop pixels.
    pub positions: Tensor<3>,
    /// `[batch, KEYPOINT_COUNT, cells]`: the logarithm of each keypoint's spatial
    /// probabilities (a softmax over its map's cells, row after row).
    pub log_probabilities: Tensor<3>,
    /// `[batch, INSTRUMENT_CLASSES]`.
    pub class_logits: Tensor<2>,
    /// `[masked crops, cells]`, where crops were masked: the logit of each mask cell (row after row)
    /// being the instrument's.
    pub mask_logits: Option<Tensor<2>>,
}

impl InstrumentNet {
    /// A freshly initialised network (weights from the device's seeded generator).
    pub fn new(config: &InstrumentConfig, device: &Device) -> Self {
        let [c1, c2, c3, c4] = config.channels;
        Self {
            down1: ConvBnRelu::new(3, c1, 2, device),
            level1: ConvBnRelu::new(c1, c1, 1, device),
            down2: ConvBnRelu::new(c1, c2, 2, device),
            level2: ConvBnRelu::new(c2, c2, 1, device),
            down3: ConvBnRelu::new(c2, c3, 2, device),
            level3: ConvBnRelu::new(c3, c3, 1, device),
            down4: ConvBnRelu::new(c3, c4, 2, device),
            level4: ConvBnRelu::new(c4, c4, 1, device),
            project4: pointwise(c4, c3, device),
            up3: ConvBnRelu::new(c3, c3, 1, device),
            project3: pointwise(c3, c2, device),
            up2: ConvBnRelu::new(c2, c2, 1, device),
            keypoints: pointwise(c2, KEYPOINT_COUNT, device),
            class: pointwise(c2, INSTRUMENT_CLASSES, device),
            class_global: pointwise(c4, INSTRUMENT_CLASSES, device),
            mask: MaskHead {
                project2: pointwise(c2, c1, device),
                up1: ConvBnRelu::new(c1, c1, 1, device),
                logits: pointwise(c1, 1, device),
            },
            crop_size: config.crop_size,
        }
    }

    /// Its shape.
    pub fn config(&self) -> InstrumentConfig {
        let out = |c: &ConvBnRelu| c.conv.weight.val().dims()[0];
        InstrumentConfig {
            channels: [out(&self.down1), out(&self.down2), out(&self.down3), out(&self.down4)],
            crop_size: self.crop_size,
        }
    }

    /// `[batch, 3, S, S]` normalised crops to keypoint positions, class logits and every
    /// crop's mask logits.
    pub fn forward(&self, crops: Tensor<4>) -> InstrumentOutput {
        let b = crops.dims()[0];
        self.forward_masking(crops, b)
    }

    /// [`Self::forward`] with the mask logits of only the first `masked` crops (training puts
    /// those of the first look's kind first, the only kind it masks, and saves the rest of the
    /// mask head's cost: a quarter of a step's time with all 24 crops masked).
    pub(crate) fn forward_masking(&self, crops: Tensor<4>, masked: usize) -> InstrumentOutput {
        let f1 = self.level1.forward(self.down1.forward(crops));
        let f2 = self.level2.forward(self.down2.forward(f1.clone()));
        let f3 = self.level3.forward(self.down3.forward(f2.clone()));
        let f4 = self.level4.forward(self.down4.forward(f3.clone()));
        let [b, _, _, _] = f4.dims();
        let global =
            apply_pointwise(&self.class_global, f4.clone().mean_dim(3).mean_dim(2)).reshape([b, INSTRUMENT_CLASSES]);
        let u3 = self.up3.forward(upsample2(apply_pointwise(&self.project4, f4)) + f3);
        let u2 = self.up2.forward(upsample2(apply_pointwise(&self.project3, u3)) + f2);
        let mask_logits = (masked > 0).then(|| {
            let head = &self.mask;
            let n = masked.min(b);
            // A slice of the batch (`select` of the same rows cost as much as all of them).
            let (u2, f1) = if n == b {
                (u2.clone(), f1)
            } else {
                (u2.clone().narrow(0, 0, n), f1.narrow(0, 0, n))
            };
            let u1 = head.up1.forward(upsample2(apply_pointwise(&head.project2, u2)) + f1);
            let [_, _, mh, mw] = u1.dims();
            apply_pointwise(&head.logits, u1).reshape([n, mh * mw])
        });
        let maps = apply_pointwise(&self.keypoints, u2.clone());
        let [_, k, h, w] = maps.dims();
        let log_probabilities = log_softmax(maps.reshape([b, k, h * w]), 2);
        let probabilities = log_probabilities.clone().exp();
        // The class is read where the end effector is: per-cell class logits averaged under
        // the tips' and the wrist's spatial probabilities (what tells a hook from forceps is a
        // few cells there, and the shaft, most of any crop, looks the same on every
        // instrument). The weights are held constant so that the class loss does not move the
        // keypoints. Crop-wide logits from the deepest features' mean are added: a direct path
        // by which the class trains the shared layers from the first step (with it, the tips'
        // crops and `class_weight` 3, the class loss fell to 0.68 in 40 epochs of 1,600 images,
        // against 0.80 in 60 of 800 without them).
        let end_effector = probabilities.clone().narrow(1, 0, TIP_KEYPOINTS).mean_dim(1).detach();
        let class_map = apply_pointwise(&self.class, u2).reshape([b, INSTRUMENT_CLASSES, h * w]);
        let class_logits = (class_map * end_effector.expand([b, INSTRUMENT_CLASSES, h * w]))
            .sum_dim(2)
            .reshape([b, INSTRUMENT_CLASSES])
            + global;
        let device = probabilities.device();
        let grid = |along_x: bool| {
            let values: Vec<f32> = (0..h * w)
                .map(|c| {
                    let cell = if along_x { c % w } else { c / w };
                    ((cell * CELL_PX) as f32) + CELL_PX as f32 / 2.0
                })
                .collect();
            Tensor::<3>::from_data(TensorData::new(values, [1, 1, h * w]), &device).expand([b, k, h * w])
        };
        let x = (probabilities.clone() * grid(true)).sum_dim(2);
        let y = (probabilities * grid(false)).sum_dim(2);
        InstrumentOutput {
            positions: Tensor::cat(vec![x, y], 2),
            log_probabilities,
            class_logits,
            mask_logits,
        }
    }
}

/// A square crop of an image, possibly turned: crop coordinates `p` are at image coordinates
/// `origin + R(angle) p scale` (crop pixel `(a, b)` covering `[a, a + 1) x [b, b + 1)`, image
/// pixel `k` covering `[k, k + 1)`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Crop {
    pub origin: [f64; 2],
    /// Image pixels per crop pixel.
    pub scale: f64,
    /// Turn of the crop's axes in the image, radians: 0 for the first look, the wrist's
    /// direction for upright looks ([`shaft_turn`]); training varies it.
    pub angle: f64,
}

/// Where keypoint `k` lies in continuous image coordinates, in which crops work (pixel `k`
/// covers `[k, k + 1)`, as COCO's boxes and masks have it): COCO keypoints are pixel indices
/// (the centre of pixel `k` at `k`, as the renderer and the camera model have it, and as
/// Detectron2 reads COCO). Before this was kept apart, the stage's keypoints lay a median
/// 0.4-0.6 px right of and below the truth on the test images, and removing that offset took
/// keypoint AP from 0.305 to 0.320 (validation 0.320 to 0.325) with that stage; the stage
/// retrained with the targets so placed scores 0.321 (validation 0.338).
pub fn keypoint_point(k: &Keypoint) -> [f64; 2] {
    [k.x + 0.5, k.y + 0.5]
}

/// The keypoint at continuous image point `q` (the inverse of [`keypoint_point`]).
pub(crate) fn point_keypoint(q: [f64; 2], v: f64) -> Keypoint {
    Keypoint {
        x: q[0] - 0.5,
        y: q[1] - 0.5,
        v,
    }
}

impl Crop {
    /// The crop around a COCO box `[x, y, w, h]` for crops of `size` pixels.
    pub fn around(bbox: [f64; 4], size: usize) -> Self {
        let side = (bbox[2].max(bbox[3]) * CROP_MARGIN).max(16.0);
        Self::centred([bbox[0] + bbox[2] / 2.0, bbox[1] + bbox[3] / 2.0], side, 0.0, size)
    }

    /// The crop around the span of keypoints (the second look, where the end effector fills
    /// the crop), its axes turned by `angle`; `None` with fewer than two of them labelled.
    pub(crate) fn around_keypoints(keypoints: &[Keypoint], angle: f64, size: usize) -> Option<Self> {
        Self::around_span(keypoints, SPAN_MARGIN, MIN_SPAN_SIDE, angle, size)
    }

    /// The crop around the tips and the wrist (keypoints `TipLeft`, `TipRight`, `TipCenter`:
    /// the third look, at two to three times the second's resolution, where the tips are
    /// placed), its axes turned by `angle`; `None` with fewer than two of them labelled.
    pub(crate) fn around_tips(keypoints: &[Keypoint; KEYPOINT_COUNT], angle: f64, size: usize) -> Option<Self> {
        Self::around_span(&keypoints[..TIP_KEYPOINTS], TIP_MARGIN, MIN_TIP_SIDE, angle, size)
    }

    /// A square of `margin` times the longer side of the labelled points' span along the
    /// turned axes (at least `min_side`) around its centre.
    fn around_span(keypoints: &[Keypoint], margin: f64, min_side: f64, angle: f64, size: usize) -> Option<Self> {
        let labelled: Vec<&Keypoint> = keypoints.iter().filter(|k| k.v > 0.0).collect();
        if labelled.len() < 2 {
            return None;
        }
        let (s, c) = angle.sin_cos();
        let (mut a0, mut b0, mut a1, mut b1) = (f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY);
        for k in labelled {
            // Coordinates along the crop's turned x and y axes.
            let [x, y] = keypoint_point(k);
            let (a, b) = (c * x + s * y, -s * x + c * y);
            (a0, b0, a1, b1) = (a0.min(a), b0.min(b), a1.max(a), b1.max(b));
        }
        let side = ((a1 - a0).max(b1 - b0) * margin).max(min_side);
        let (a, b) = ((a0 + a1) / 2.0, (b0 + b1) / 2.0);
        Some(Self::centred([c * a - s * b, s * a + c * b], side, angle, size))
    }

    /// The crop of `side` image pixels centred at `centre`, its axes turned by `angle`.
    pub fn centred(centre: [f64; 2], side: f64, angle: f64, size: usize) -> Self {
        let scale = side / size as f64;
        let half = size as f64 / 2.0;
        let (c, s) = (angle.cos(), angle.sin());
        Self {
            origin: [
                centre[0] - (c * half - s * half) * scale,
                centre[1] - (s * half + c * half) * scale,
            ],
            scale,
            angle,
        }
    }

    /// Image coordinates of crop coordinates.
    pub fn to_image(&self, p: [f64; 2]) -> [f64; 2] {
        self.to_image_turned(self.angle.sin_cos(), p)
    }

    /// [`Crop::to_image`] with the turn's `(sin, cos)` given (computed once per crop, not per
    /// sample, where many points are mapped).
    fn to_image_turned(self, (s, c): (f64, f64), p: [f64; 2]) -> [f64; 2] {
        [
            self.origin[0] + (c * p[0] - s * p[1]) * self.scale,
            self.origin[1] + (s * p[0] + c * p[1]) * self.scale,
        ]
    }

    /// Crop coordinates of image coordinates.
    pub fn to_crop(&self, q: [f64; 2]) -> [f64; 2] {
        let (c, s) = (self.angle.cos(), self.angle.sin());
        let (dx, dy) = (
            (q[0] - self.origin[0]) / self.scale,
            (q[1] - self.origin[1]) / self.scale,
        );
        [c * dx + s * dy, -s * dx + c * dy]
    }

    /// The crop's RGB values (0..1, black outside the image), `size x size`, row after row,
    /// each crop pixel the mean of 2x2 bilinear samples when the crop shrinks the image (each
    /// sample covers 2x2 pixels, so up to 4x4 pixels are averaged with little aliasing; 4x4
    /// samples took 5 ms for a crop of a large instrument's box, a sixth of the frame budget).
    pub fn sample(&self, image: RgbView<'_>, size: usize, mirror: bool) -> Vec<[f64; 3]> {
        let taps = if self.scale > 1.0 { 2 } else { 1 };
        let turn = self.angle.sin_cos();
        let mut out = vec![[0.0; 3]; size * size];
        // Rows in parallel: at inference a frame often holds one instrument, and its looks
        // would otherwise sample on one core.
        out.par_chunks_mut(size).enumerate().for_each(|(b, row)| {
            for (a, pixel) in row.iter_mut().enumerate() {
                let column = if mirror { size - 1 - a } else { a };
                let mut sum = [0.0; 3];
                for tb in 0..taps {
                    for ta in 0..taps {
                        let p = [
                            column as f64 + (ta as f64 + 0.5) / taps as f64,
                            b as f64 + (tb as f64 + 0.5) / taps as f64,
                        ];
                        let q = self.to_image_turned(turn, p);
                        let rgb = bilinear_rgb(image, q[0] - 0.5, q[1] - 0.5);
                        for c in 0..3 {
                            sum[c] += rgb[c];
                        }
                    }
                }
                let n = (taps * taps) as f64;
                *pixel = [sum[0] / n, sum[1] / n, sum[2] / n];
            }
        });
        out
    }
}

/// Shortest wrist link, image pixels, whose direction [`shaft_turn`] trusts.
pub(crate) const MIN_WRIST_PX: f64 = 2.0;

/// The turn of an upright crop: the one that makes the wrist's direction (from `Edge` to
/// `TipCenter`, the direction by which datasets name the forceps' jaw tips by side) point up
/// in the crop, so the jaw tip on the crop's left is `TipLeft` and a look need not work out
/// the sides from a shaft at any angle; from `Head` to `TipCenter` where `Edge` is missing or
/// too close to `TipCenter`. `None` where neither is labelled and long enough.
pub(crate) fn shaft_turn(keypoints: &[Keypoint; KEYPOINT_COUNT]) -> Option<f64> {
    let centre = &keypoints[2];
    if centre.v <= 0.0 {
        return None;
    }
    [&keypoints[3], &keypoints[4]].into_iter().find_map(|back| {
        let d = [centre.x - back.x, centre.y - back.y];
        (back.v > 0.0 && d[0].hypot(d[1]) >= MIN_WRIST_PX).then(|| d[0].atan2(-d[1]))
    })
}

/// The image's colour at continuous pixel-index point `(x, y)` (pixel `k`'s centre at `k`),
/// bilinear, in 0..1.
pub(crate) fn bilinear_rgb(image: RgbView<'_>, x: f64, y: f64) -> [f64; 3] {
    image.bilinear(x, y).map(|v| v / 255.0)
}

/// Channel planes of crop values, normalised as the network's input.
pub(crate) fn crop_planes(rgb: &[[f64; 3]], out: &mut Vec<f32>) {
    for c in 0..3 {
        out.extend(rgb.iter().map(|px| (px[c] as f32 - INPUT_MEAN) * INPUT_SCALE));
    }
}

/// Class and keypoints of one instrument, from the instrument network.
#[derive(Clone, Debug, PartialEq)]
pub struct InstrumentReading {
    /// Class index into [`super::CLASS_NAMES`].
    pub class: usize,
    /// Probability of that class.
    pub probability: f64,
    /// Probability of each instrument class (LND, FBF, PCH).
    pub probabilities: [f64; INSTRUMENT_CLASSES],
    /// Image coordinates; `v` is the keypoint's spatial probability within one cell of it.
    pub keypoints: [Keypoint; KEYPOINT_COUNT],
    /// With a mask head, each look's mask, coarsest first (see [`instrument_pixels`]).
    pub masks: Vec<CropMask>,
}

/// A mask head's logits over one crop.
#[derive(Clone, Debug, PartialEq)]
pub struct CropMask {
    pub crop: Crop,
    /// Cells along a side ([`MASK_CELL_PX`] crop pixels each).
    pub cells: usize,
    /// Row after row.
    pub logits: Vec<f32>,
}

/// An instrument's pixels in an image (from the mask head).
#[derive(Clone, Debug, PartialEq)]
pub struct InstrumentPixels {
    /// Row after row.
    pub mask: Vec<bool>,
    pub area: usize,
    /// COCO box `[x, y, w, h]`.
    pub bbox: [f64; 4],
}

impl CropMask {
    /// The pixels of a `width x height` image inside the crop whose logit (at the pixel's
    /// centre) is positive; `None` when there are none.
    pub fn pixels(&self, width: usize, height: usize) -> Option<InstrumentPixels> {
        instrument_pixels(std::slice::from_ref(self), width, height)
    }

    /// The image pixels the crop covers, `[u0, u1) x [v0, v1)` within a `width x height`
    /// image: the box of its four corners.
    fn footprint(&self, width: usize, height: usize) -> [usize; 4] {
        let side = (self.cells * MASK_CELL_PX) as f64;
        let corners = [[0.0, 0.0], [side, 0.0], [0.0, side], [side, side]].map(|p| self.crop.to_image(p));
        let span = |axis: usize, limit: usize| {
            let lo = corners.iter().map(|c| c[axis]).fold(f64::INFINITY, f64::min);
            let hi = corners.iter().map(|c| c[axis]).fold(f64::NEG_INFINITY, f64::max);
            let clamp = |v: f64| (v.max(0.0) as usize).min(limit);
            (clamp(lo.floor()), clamp(hi.ceil()))
        };
        let ((u0, u1), (v0, v1)) = (span(0, width), span(1, height));
        [u0, u1, v0, v1]
    }

    /// Whether the logit at crop point `p`, bilinear between cell centres, is positive (`None`
    /// outside the crop).
    fn positive_at_crop(&self, p: [f64; 2]) -> Option<bool> {
        let n = self.cells;
        let side = (n * MASK_CELL_PX) as f64;
        if !(0.0..side).contains(&p[0]) || !(0.0..side).contains(&p[1]) {
            return None;
        }
        let cell = MASK_CELL_PX as f64;
        let (x, y) = (
            (p[0] / cell - 0.5).clamp(0.0, (n - 1) as f64),
            (p[1] / cell - 0.5).clamp(0.0, (n - 1) as f64),
        );
        let (i, j) = (
            (x as usize).min(n.saturating_sub(2)),
            (y as usize).min(n.saturating_sub(2)),
        );
        let k = j * n + i;
        let (a, b, c, d) = (
            self.logits[k],
            self.logits[k + 1],
            self.logits[k + n],
            self.logits[k + n + 1],
        );
        // A bilinear value is a convex mix of the four corners: where they agree in sign, so
        // does it (most of a crop), and only cells across the mask's edge need the weights.
        if a > 0.0 && b > 0.0 && c > 0.0 && d > 0.0 {
            return Some(true);
        }
        if a <= 0.0 && b <= 0.0 && c <= 0.0 && d <= 0.0 {
            return Some(false);
        }
        let (fx, fy) = (x - i as f64, y - j as f64);
        let [a, b, c, d] = [a, b, c, d].map(f64::from);
        Some((1.0 - fy) * ((1.0 - fx) * a + fx * b) + fy * ((1.0 - fx) * c + fx * d) > 0.0)
    }
}

/// An instrument's pixels from its looks' masks, coarsest first: each pixel is decided by the
/// finest crop that holds it (positive logit at its centre); `None` when none is positive.
/// Why: a crop's mask cell covers [`MASK_CELL_PX`] crop pixels, so around the box of a long
/// shaft it spans up to 8 image pixels and loses a hook's wire or a jaw's end, where the box of
/// the visible silhouette ends; the looks around the end effector see it at several times the
/// resolution. With the second and third looks' masks (and blobs given no pixels dropped,
/// see [`super::infer`]) box AP went from 0.892 to 0.899 on the validation images and from
/// 0.895 to 0.913 on the test images, with the stage shipped then; measured on validation
/// before the dropping, the third look's alone gave 0.893, and a pixel kept where any look's
/// mask was positive 0.889.
pub(crate) fn instrument_pixels(masks: &[CropMask], width: usize, height: usize) -> Option<InstrumentPixels> {
    let walks: Vec<MaskWalk<'_>> = masks.iter().map(|m| MaskWalk::new(m, width, height)).collect();
    let rows = walks.iter().fold((usize::MAX, 0), |(a, b), w| {
        (a.min(w.footprint[2]), b.max(w.footprint[3]))
    });
    if rows.0 >= rows.1 {
        return None;
    }
    let mut mask = vec![false; width * height];
    // Rows in parallel (a frame often holds one instrument); each row's count and extent.
    let extents: Vec<(usize, usize, usize)> = mask[rows.0 * width..rows.1 * width]
        .par_chunks_mut(width)
        .enumerate()
        .map(|(r, row)| {
            let v = rows.0 + r;
            // Finest first, each pixel decided by the first look that holds it: a coarser look
            // is asked only about the pixels no finer one holds (the looks of a candidate the
            // stage reads nothing in can each cover the whole image).
            let mut decided = vec![false; width];
            let (mut lo, mut hi) = (usize::MAX, 0);
            for walk in walks.iter().rev() {
                let (u0, u1) = walk.row_span(v);
                (lo, hi) = (lo.min(u0), hi.max(u1));
                let pixels = row[u0..u1].iter_mut().zip(&mut decided[u0..u1]);
                for (k, (pixel, done)) in pixels.enumerate().filter(|(_, (_, done))| !**done) {
                    if let Some(positive) = walk.mask.positive_at_crop(walk.at(u0 + k, v)) {
                        *pixel = positive;
                        *done = true;
                    }
                }
            }
            let part = &row[lo.min(hi)..hi];
            (
                part.iter().filter(|&&m| m).count(),
                part.iter().position(|&m| m).map_or(usize::MAX, |u| lo + u),
                part.iter().rposition(|&m| m).map_or(0, |u| lo + u + 1),
            )
        })
        .collect();
    let (mut x0, mut y0, mut x1, mut y1, mut area) = (usize::MAX, usize::MAX, 0, 0, 0);
    for (r, &(n, first, end)) in extents.iter().enumerate().filter(|(_, e)| e.0 > 0) {
        let v = rows.0 + r;
        (x0, y0, x1, y1) = (x0.min(first), y0.min(v), x1.max(end), y1.max(v + 1));
        area += n;
    }
    (area > 0).then(|| InstrumentPixels {
        mask,
        area,
        bbox: [x0 as f64, y0 as f64, (x1 - x0) as f64, (y1 - y0) as f64],
    })
}

/// A crop mask's walk over image pixels: crop coordinates are affine in image coordinates.
struct MaskWalk<'a> {
    mask: &'a CropMask,
    /// `[u0, u1, v0, v1]`: the box of the crop's corners, within the image.
    footprint: [usize; 4],
    /// Crop point of the centre of pixel (0, 0), and its steps along a row and down a column.
    origin: [f64; 2],
    du: [f64; 2],
    dv: [f64; 2],
}

impl<'a> MaskWalk<'a> {
    fn new(mask: &'a CropMask, width: usize, height: usize) -> Self {
        let origin = mask.crop.to_crop([0.5, 0.5]);
        let along_u = mask.crop.to_crop([1.5, 0.5]);
        let along_v = mask.crop.to_crop([0.5, 1.5]);
        Self {
            mask,
            footprint: mask.footprint(width, height),
            origin,
            du: [along_u[0] - origin[0], along_u[1] - origin[1]],
            dv: [along_v[0] - origin[0], along_v[1] - origin[1]],
        }
    }

    fn at(&self, u: usize, v: usize) -> [f64; 2] {
        let (a, b) = (u as f64, v as f64);
        [
            self.origin[0] + a * self.du[0] + b * self.dv[0],
            self.origin[1] + a * self.du[1] + b * self.dv[1],
        ]
    }

    /// The pixels `u0..u1` of row `v` that may lie inside the crop (a turned crop crosses a
    /// row in one stretch; a pixel more at each end, which the crop's own test decides).
    fn row_span(&self, v: usize) -> (usize, usize) {
        let [f0, f1, r0, r1] = self.footprint;
        if !(r0..r1).contains(&v) {
            return (0, 0);
        }
        let side = (self.mask.cells * MASK_CELL_PX) as f64;
        let (mut lo, mut hi) = (f0 as f64, f1 as f64);
        for k in 0..2 {
            let start = self.origin[k] + v as f64 * self.dv[k];
            if self.du[k].abs() > 1e-12 {
                let (a, b) = (-start / self.du[k], (side - start) / self.du[k]);
                (lo, hi) = (lo.max(a.min(b).floor() - 1.0), hi.min(a.max(b).ceil() + 1.0));
            }
        }
        let clamp = |x: f64| (x.max(f0 as f64) as usize).min(f1);
        (clamp(lo), clamp(hi).max(clamp(lo)))
    }
}

/// Reads every instrument of `boxes` in `image` in three looks: a crop around its box, a crop
/// around the keypoints the first look found (where the end effector, small in a box that
/// holds a whole shaft, fills the crop), and a crop around the tips and wrist the second look
/// found. The tips and the wrist come from the third look, `Edge` and `Head` from the second;
/// the class probabilities are the mean of the last two looks' (the second sees the wrist and
/// shaft end, the third the jaws or hook in detail); and every look's mask.
/// With `mirrored_looks` the second and third crops are read mirrored as well, and each
/// keypoint they give is the mean of the two readings ([`merge_mirrored`]).
pub fn read_instruments(
    net: &FastInstrumentNet,
    image: RgbView<'_>,
    boxes: &[[f64; 4]],
    mirrored_looks: bool,
) -> Vec<InstrumentReading> {
    let size = net.crop_size();
    // Instruments are read in parallel (each look's layers are parallel too, but a 96x96 crop
    // has too few rows to keep two cores busy).
    boxes
        .par_iter()
        .map(|&bbox| {
            let first = Crop::around(bbox, size);
            let (coarse, _) = looks(net, image, first, true, false);
            let turn = |keypoints: &[Keypoint; KEYPOINT_COUNT]| shaft_turn(keypoints).unwrap_or(0.0);
            let second = Crop::around_keypoints(&coarse.keypoints, turn(&coarse.keypoints), size).unwrap_or(first);
            let (mut span, mirrored) = looks(net, image, second, true, mirrored_looks);
            if let Some(mirrored) = mirrored {
                // `Edge` and `Head` (the second look's tips are read again below), before the
                // third crop is turned by them.
                merge_mirrored(
                    &mut span.keypoints[TIP_KEYPOINTS..],
                    &mirrored.keypoints[TIP_KEYPOINTS..],
                );
            }
            let third = Crop::around_tips(&span.keypoints, turn(&span.keypoints), size).unwrap_or(second);
            let (mut tips, mirrored) = looks(net, image, third, true, mirrored_looks);
            if let Some(mut mirrored) = mirrored {
                // The mirrored crop's left tip is the other side's; which of its two tips is
                // which is taken from where they lie, as a forceps' are named by side and a
                // hook's tip and bend can be read the wrong way round.
                let [a, b] = [tips.keypoints[0], tips.keypoints[1]];
                let [c, d] = [mirrored.keypoints[0], mirrored.keypoints[1]];
                if distance(a, d) + distance(b, c) < distance(a, c) + distance(b, d) {
                    mirrored.keypoints.swap(0, 1);
                }
                merge_mirrored(
                    &mut tips.keypoints[..TIP_KEYPOINTS],
                    &mirrored.keypoints[..TIP_KEYPOINTS],
                );
            }
            // The class: the last two looks' average (adding the first look's lowered box AP
            // on the validation images, 0.845 to 0.842).
            let probabilities: [f64; INSTRUMENT_CLASSES] =
                std::array::from_fn(|c| 0.5 * (span.probabilities[c] + tips.probabilities[c]));
            let best = (0..INSTRUMENT_CLASSES)
                .max_by(|&a, &b| probabilities[a].total_cmp(&probabilities[b]))
                .expect("classes");
            InstrumentReading {
                masks: [coarse.mask, span.mask, tips.mask].into_iter().flatten().collect(),
                class: FIRST_INSTRUMENT_CLASS + best,
                probability: probabilities[best],
                probabilities,
                keypoints: std::array::from_fn(|k| {
                    if k < TIP_KEYPOINTS {
                        tips.keypoints[k]
                    } else {
                        span.keypoints[k]
                    }
                }),
            }
        })
        .collect()
}

fn distance(a: Keypoint, b: Keypoint) -> f64 {
    (a.x - b.x).hypot(a.y - b.y)
}

/// Moves each of `keypoints` to its mean with the same keypoint read from the mirrored crop,
/// weighted by the two readings' confidences; the confidence stays the unmirrored reading's
/// (which the instrument's score is made of). Why: the network was trained on mirrored crops
/// as often as on the others, and its errors in the two are partly independent. On the
/// validation images, with the stage shipped before (and jaw tips named by side), keypoint
/// AP 0.368 -> 0.382 with the third look mirrored, 0.411 with the second too (test images
/// 0.339 -> 0.356 / 0.365; box AP 0.918 -> 0.909 on validation, one LND at the image's edge
/// no longer joined, and 0.917 unchanged on test).
/// Tried for the third look (with the confidences averaged too): an unweighted mean 0.374,
/// the mirrored forceps' tips named by side instead of matched by place 0.343.
pub(crate) fn merge_mirrored(keypoints: &mut [Keypoint], mirrored: &[Keypoint]) {
    for (k, m) in keypoints.iter_mut().zip(mirrored) {
        let w = k.v / (k.v + m.v).max(f64::MIN_POSITIVE);
        k.x = w * k.x + (1.0 - w) * m.x;
        k.y = w * k.y + (1.0 - w) * m.y;
    }
}

/// What one look at one crop says.
struct Look {
    probabilities: [f64; INSTRUMENT_CLASSES],
    keypoints: [Keypoint; KEYPOINT_COUNT],
    mask: Option<CropMask>,
}

/// Runs the instrument network on one crop of `image` ([`read_look`]) and, with `mirrored`,
/// on the same crop mirrored, side by side (one crop on its own keeps the two cores only half
/// busy); the crop is sampled once.
fn looks(
    net: &FastInstrumentNet,
    image: RgbView<'_>,
    crop: Crop,
    with_mask: bool,
    mirrored: bool,
) -> (Look, Option<Look>) {
    let size = net.crop_size();
    let mut input = Vec::with_capacity(3 * size * size);
    crop_planes(&crop.sample(image, size, false), &mut input);
    if !mirrored {
        return (read_look(net, &input, crop, with_mask, false), None);
    }
    // What `Crop::sample` gives mirrored: each row reversed.
    let flipped: Vec<f32> = input
        .chunks_exact(size)
        .flat_map(|row| row.iter().rev().copied())
        .collect();
    let (look, mirrored) = rayon::join(
        || read_look(net, &input, crop, with_mask, false),
        || read_look(net, &flipped, crop, false, true),
    );
    (look, Some(mirrored))
}

/// One look: the spatial softmax of each keypoint's map, read at its peak, and the class (see
/// [`read_maps`]), from `input`, the planes of `crop` ([`crop_planes`]), `mirror`ed or not; a
/// mirrored crop's keypoints are mapped back to the image (under the names the mirrored crop
/// reads them by).
fn read_look(net: &FastInstrumentNet, input: &[f32], crop: Crop, with_mask: bool, mirror: bool) -> Look {
    debug_assert!(!(with_mask && mirror), "a mirrored look's mask is not mapped back");
    let size = net.crop_size();
    let m = size / CELL_PX;
    let maps = net.forward(input, with_mask);
    let (probabilities, logits) = read_maps(&maps, m * m);
    let class = softmax(&logits);
    let mut peaks: Vec<([f64; 2], f64)> = probabilities.iter().map(|map| local_peak(map, m)).collect();
    separate_tips(&probabilities, m, &mut peaks);
    Look {
        mask: maps.mask.map(|logits| CropMask {
            crop,
            cells: size / MASK_CELL_PX,
            logits,
        }),
        probabilities: std::array::from_fn(|c| class[c] as f64),
        keypoints: std::array::from_fn(|k| {
            let (p, mass) = peaks[k];
            // Mirrored, crop point x shows what size - x shows unmirrored.
            let p = if mirror { [size as f64 - p[0], p[1]] } else { p };
            point_keypoint(crop.to_image(p), mass.clamp(0.0, 1.0))
        }),
    }
}

/// Each keypoint's spatial probabilities (a softmax over its map's `cells`) and the class
/// logits: the per-cell class logits averaged under the tips' and wrist's probabilities, plus
/// the crop-wide ones (what [`InstrumentNet::forward`] computes, here from
/// [`FastInstrumentNet::forward`]'s maps).
pub fn read_maps(maps: &InstrumentMaps, cells: usize) -> (Vec<Vec<f32>>, Vec<f32>) {
    let probabilities: Vec<Vec<f32>> = maps.keypoints.chunks(cells).map(softmax).collect();
    let end_effector: Vec<f32> = (0..cells)
        .map(|c| probabilities[..TIP_KEYPOINTS].iter().map(|p| p[c]).sum::<f32>() / TIP_KEYPOINTS as f32)
        .collect();
    let logits = maps
        .class
        .chunks(cells)
        .zip(&maps.class_global)
        .map(|(plane, global)| global + plane.iter().zip(&end_effector).map(|(z, w)| z * w).sum::<f32>())
        .collect();
    (probabilities, logits)
}

/// `TipLeft` and `TipRight` peaks closer than this many keypoint-map cells are taken for one
/// tip read twice (`separate_tips`).
pub(crate) const SAME_TIP_CELLS: f64 = 3.0;
/// Least mass, over its peak's, of a tip map's best mode away from the other tip for
/// `separate_tips` to move the tip there.
pub(crate) const SECOND_TIP_MASS_RATIO: f64 = 0.4;

/// Moves one of the two jaw tips (`peaks[0]`, `peaks[1]`, read from `maps[0]`, `maps[1]`) off
/// the other's peak when both maps peak at the same place: a jaw's two tips are two points,
/// and where the look cannot tell the jaws apart (forceps seen edge-on, a tip under the other
/// jaw) both maps often peak on the same jaw with the other jaw as a second mode. On the
/// 200 test images, 67 of the 221 readings of instruments with both tips labelled had them
/// less than 30% of the true distance apart (47 with this rule). The tip whose map has the relatively stronger
/// mode away from the shared peak (at least [`SECOND_TIP_MASS_RATIO`] of its peak's mass)
/// moves there; with no such mode both stay (closed jaws, or a hook's two tips close
/// together). Tuned on the validation images: keypoint AP 0.323 -> 0.348 (ratios 0.3 / 0.5 /
/// 0.7 / 1.0: 0.345 / 0.345 / 0.341 / 0.337; 2 or 4 cells apart: 0.341 / 0.344 at 0.5).
fn separate_tips(maps: &[Vec<f32>], m: usize, peaks: &mut [([f64; 2], f64)]) {
    let cell = CELL_PX as f64;
    let apart = |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).hypot(a[1] - b[1]) / cell;
    let (left, right) = (peaks[0], peaks[1]);
    if apart(left.0, right.0) > SAME_TIP_CELLS {
        return;
    }
    // A map's peak with the cells near the other tip left out (one cell further than
    // `SAME_TIP_CELLS`, so that the mean around the new peak does not reach back), and its
    // mass over the map's own peak's.
    let away = |map: &[f32], own: f64, from: [f64; 2]| -> ([f64; 2], f64, f64) {
        let masked: Vec<f32> = (0..map.len())
            .map(|c| {
                let centre = [((c % m) as f64 + 0.5) * cell, ((c / m) as f64 + 0.5) * cell];
                if apart(centre, from) <= SAME_TIP_CELLS + 1.0 {
                    0.0
                } else {
                    map[c]
                }
            })
            .collect();
        let (p, mass) = local_peak(&masked, m);
        (p, mass, mass / own.max(f64::MIN_POSITIVE))
    };
    let moved_left = away(&maps[0], left.1, right.0);
    let moved_right = away(&maps[1], right.1, left.0);
    let (k, (p, mass, ratio)) = if moved_left.2 >= moved_right.2 {
        (0, moved_left)
    } else {
        (1, moved_right)
    };
    if ratio >= SECOND_TIP_MASS_RATIO {
        peaks[k] = (p, mass);
    }
}

/// The softmax of `logits`.
fn softmax(logits: &[f32]) -> Vec<f32> {
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let e: Vec<f32> = logits.iter().map(|&z| (z - max).exp()).collect();
    let sum: f32 = e.iter().sum();
    e.into_iter().map(|v| v / sum).collect()
}

/// The keypoint of one spatial distribution (`m x m` cells): the probability-weighted mean
/// of the cells within two of its most probable cell (a soft-argmax that a second, weaker mode
/// elsewhere cannot pull away), in crop pixels, and the probability mass it rests on.
fn local_peak(map: &[f32], m: usize) -> ([f64; 2], f64) {
    let best = (0..map.len()).max_by(|&a, &b| map[a].total_cmp(&map[b])).unwrap_or(0);
    let (bi, bj) = ((best % m) as i64, (best / m) as i64);
    let (mut sx, mut sy, mut sw) = (0.0, 0.0, 0.0);
    for j in (bj - 2).max(0)..=(bj + 2).min(m as i64 - 1) {
        for i in (bi - 2).max(0)..=(bi + 2).min(m as i64 - 1) {
            let p = map[j as usize * m + i as usize] as f64;
            sx += p * i as f64;
            sy += p * j as f64;
            sw += p;
        }
    }
    let (ci, cj) = if sw > 0.0 {
        (sx / sw, sy / sw)
    } else {
        (bi as f64, bj as f64)
    };
    let cell = CELL_PX as f64;
    ([(ci + 0.5) * cell, (cj + 0.5) * cell], sw)
}

#[cfg(test)]
mod tests {
    use super::*;
    #[cfg(feature = "train")]
    use crate::model::crops::{crop_example, mask_target, CropAugment};
    #[cfg(feature = "train")]
    use crate::model::sample::{InstanceMask, Sample};
    use rand::{Rng, SeedableRng};

    #[test]
    fn crop_coordinates_round_trip_and_cover_the_box_with_a_margin() {
        let crop = Crop::around([100.0, 50.0, 200.0, 100.0], 96);
        assert!((crop.scale - 200.0 * CROP_MARGIN / 96.0).abs() < 1e-12);
        let centre = crop.to_image([48.0, 48.0]);
        assert!((centre[0] - 200.0).abs() < 1e-9 && (centre[1] - 100.0).abs() < 1e-9);
        let p = [123.4, 77.7];
        let back = crop.to_image(crop.to_crop(p));
        assert!((back[0] - p[0]).abs() < 1e-9 && (back[1] - p[1]).abs() < 1e-9);
        let corner = crop.to_crop([100.0, 50.0]);
        assert!(corner[0] > 0.0 && corner[1] > 0.0);
        // Turned a quarter: the crop's x axis runs down the image, about the same centre.
        let turned = Crop::centred([200.0, 100.0], 96.0, std::f64::consts::FRAC_PI_2, 96);
        let c = turned.to_image([48.0, 48.0]);
        assert!((c[0] - 200.0).abs() < 1e-9 && (c[1] - 100.0).abs() < 1e-9);
        let right = turned.to_image([58.0, 48.0]);
        assert!((right[0] - 200.0).abs() < 1e-9 && (right[1] - 110.0).abs() < 1e-9);
        let back = turned.to_crop(turned.to_image(p));
        assert!((back[0] - p[0]).abs() < 1e-9 && (back[1] - p[1]).abs() < 1e-9);
    }

    #[cfg(feature = "train")]
    fn sample_with_a_hook() -> Sample {
        let kp = |x, y, v| Keypoint { x, y, v };
        Sample {
            image_id: 1,
            full_size: [640, 512],
            rgb: vec![0; 320 * 256 * 3],
            full_rgb: (0..640 * 512 * 3).map(|i| (i % 241) as u8).collect(),
            classes: vec![0; 640 * 512],
            instruments: vec![super::super::sample::InstrumentTruth {
                class: 7,
                bbox: [200.0, 100.0, 120.0, 80.0],
                keypoints: [
                    kp(210.0, 110.0, 2.0),
                    kp(215.0, 112.0, 1.0),
                    kp(230.0, 120.0, 2.0),
                    kp(0.0, 0.0, 0.0),
                    kp(600.0, 500.0, 2.0), // far outside the crop
                ],
                mask: super::super::sample::InstanceMask::from_fn(640, 512, |x, y| {
                    (200..320).contains(&x) && (100..180).contains(&y)
                }),
            }],
        }
    }

    #[cfg(feature = "train")]
    #[test]
    fn a_training_crop_has_its_keypoints_where_the_crop_puts_them() {
        let config = InstrumentConfig::default();
        let sample = sample_with_a_hook();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        // Unvaried crops (as inference takes them) are box, span or tips crops, the last two
        // upright (`Edge` is not labelled, so by the direction from `Head` to `TipCenter`).
        let kps = &sample.instruments[0].keypoints;
        let turn = shaft_turn(kps).expect("Head and TipCenter are labelled");
        let looks = [
            Crop::around(sample.instruments[0].bbox, 96),
            Crop::around_keypoints(kps, turn, 96).unwrap(),
            Crop::around_tips(kps, turn, 96).unwrap(),
        ];
        // Unlabelled keypoints and those outside the crop do not count: the box crop lacks the
        // far Head, the span holds every labelled keypoint, the tips' crop only the tips.
        let masks = [
            [1.0, 1.0, 1.0, 0.0, 0.0],
            [1.0, 1.0, 1.0, 0.0, 1.0],
            [1.0, 1.0, 1.0, 0.0, 0.0],
        ];
        let mut seen = [0; 3];
        for _ in 0..30 {
            let ex = crop_example(&sample, 0, &config, &CropAugment::none(), &mut rng);
            assert_eq!(ex.class, 2, "PCH is the third instrument class");
            let look = (0..3)
                .find(|&l| (ex.targets[2][0] as f64 - looks[l].to_crop([230.5, 120.5])[0]).abs() < 1e-3)
                .expect("a box, span or tips crop");
            seen[look] += 1;
            assert_eq!(ex.mask, masks[look], "look {look}");
            let crop = looks[look];
            let m = config.map_size();
            for (k, kp) in kps.iter().enumerate().take(3) {
                let p = crop.to_crop(keypoint_point(kp));
                assert!((ex.targets[k][0] as f64 - p[0]).abs() < 1e-3 && (ex.targets[k][1] as f64 - p[1]).abs() < 1e-3);
                // The target distribution sums to one and peaks at the keypoint's cell.
                let map = &ex.maps[k * m * m..(k + 1) * m * m];
                assert!((map.iter().sum::<f32>() - 1.0).abs() < 1e-5);
                let (peak, _) = local_peak(map, m);
                assert!(
                    (peak[0] - p[0]).abs() < 1.0 && (peak[1] - p[1]).abs() < 1.0,
                    "{peak:?} vs {p:?}"
                );
            }
            assert!(ex.maps[3 * m * m..4 * m * m].iter().all(|&v| v == 0.0));
        }
        assert!(
            seen.iter().all(|&n| n > 0),
            "all three looks are trained ({seen:?} box, span, tips crops)"
        );
        // The tips' crop is the finest: the tips span 20 px, the keypoints 390.
        assert!(looks[2].scale < looks[0].scale && looks[2].scale < looks[1].scale);
    }

    #[cfg(feature = "train")]
    #[test]
    fn a_mirrored_crop_mirrors_the_keypoints_and_swaps_the_forceps_jaw_tips() {
        let config = InstrumentConfig::default();
        let mut sample = sample_with_a_hook();
        let mirrored = CropAugment {
            flip: 1.0,
            ..CropAugment::none()
        };
        for (class, swapped) in [(7, false), (5, true)] {
            sample.instruments[0].class = class;
            let kps = sample.instruments[0].keypoints;
            let box_crop = Crop::around(sample.instruments[0].bbox, 96);
            let turn = shaft_turn(&kps).unwrap();
            let span_crop = Crop::around_keypoints(&kps, turn, 96).unwrap();
            let tips_crop = Crop::around_tips(&kps, turn, 96).unwrap();
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
            for _ in 0..10 {
                let ex = crop_example(&sample, 0, &config, &mirrored, &mut rng);
                // Where keypoint `k` of the image lands in a mirrored crop.
                let at = |crop: &Crop, k: usize| {
                    let p = crop.to_crop(keypoint_point(&kps[k]));
                    [96.0 - p[0], p[1]]
                };
                let crop = [box_crop, span_crop, tips_crop]
                    .into_iter()
                    .find(|c| (ex.targets[2][0] as f64 - at(c, 2)[0]).abs() < 1e-3)
                    .expect("a box, span or tips crop");
                let (left, right) = if swapped { (1, 0) } else { (0, 1) };
                for (target, k) in [(0, left), (1, right), (2, 2)] {
                    let p = at(&crop, k);
                    assert!(
                        (ex.targets[target][0] as f64 - p[0]).abs() < 1e-3
                            && (ex.targets[target][1] as f64 - p[1]).abs() < 1e-3,
                        "class {class}, target {target}: {:?} vs {p:?}",
                        ex.targets[target]
                    );
                }
                // The image is mirrored too: crop pixel (a, b) shows what (95 - a, b) shows
                // unmirrored.
                let plain = crop.sample(sample.image(), 96, false);
                let mut planes = Vec::new();
                crop_planes(&plain, &mut planes);
                assert_eq!(ex.input[10 * 96 + 3], planes[10 * 96 + 92]);
            }
        }
    }

    /// Forceps keypoints: jaw tips, wrist, shaft end and collar.
    fn forceps(tips: [[f64; 2]; 2], centre: [f64; 2], edge: [f64; 2], head: [f64; 2]) -> [Keypoint; KEYPOINT_COUNT] {
        let kp = |p: [f64; 2]| Keypoint {
            x: p[0],
            y: p[1],
            v: 2.0,
        };
        [kp(tips[0]), kp(tips[1]), kp(centre), kp(edge), kp(head)]
    }

    #[test]
    fn an_upright_crop_points_the_wrist_up_and_puts_the_left_jaw_tip_on_its_left() {
        // The wrist runs from Edge (100, 100) to TipCenter (130, 60): up and to the right. Of
        // the jaw tips, the one to the left of that direction (by the dataset's rule: negative
        // cross product in image coordinates, v down) is (125, 40), the other (150, 55).
        let (left, right) = ([125.0, 40.0], [150.0, 55.0]);
        let kps = forceps([left, right], [130.0, 60.0], [100.0, 100.0], [80.0, 140.0]);
        let d = [30.0, -40.0];
        let side = |p: [f64; 2]| d[0] * (p[1] - 60.0) - d[1] * (p[0] - 130.0);
        assert!(side(left) < side(right));
        let turn = shaft_turn(&kps).expect("Edge and TipCenter are labelled");
        for crop in [
            Crop::around_keypoints(&kps, turn, 96).unwrap(),
            Crop::around_tips(&kps, turn, 96).unwrap(),
        ] {
            let (c, e) = (crop.to_crop([130.0, 60.0]), crop.to_crop([100.0, 100.0]));
            let up = [(c[0] - e[0]) * crop.scale, (c[1] - e[1]) * crop.scale];
            assert!(up[0].abs() < 1e-9 && (up[1] + 50.0).abs() < 1e-9, "{up:?}");
            assert!(crop.to_crop(left)[0] < crop.to_crop(right)[0]);
            // Every labelled point the crop is about lies inside it.
            for p in [left, right, [130.0, 60.0]] {
                let q = crop.to_crop(p);
                assert!(
                    (0.0..96.0).contains(&q[0]) && (0.0..96.0).contains(&q[1]),
                    "{p:?} -> {q:?}"
                );
            }
        }
        // Without Edge, the direction from Head; without TipCenter, none.
        let mut no_edge = kps;
        no_edge[3].v = 0.0;
        let from_head = shaft_turn(&no_edge).unwrap();
        assert!((from_head - (50.0f64).atan2(80.0)).abs() < 1e-12, "{from_head}");
        let mut no_centre = kps;
        no_centre[2].v = 0.0;
        assert_eq!(shaft_turn(&no_centre), None);
        // A wrist shorter than MIN_WRIST_PX falls back to Head too.
        let mut short = kps;
        short[3] = Keypoint {
            x: 130.5,
            y: 60.5,
            v: 2.0,
        };
        assert_eq!(shaft_turn(&short), Some(from_head));
    }

    #[test]
    fn a_keypoint_is_the_pixel_whose_centre_it_names() {
        // One bright pixel at (130, 70): a keypoint there is that pixel's index.
        let (w, h) = (200, 120);
        let mut data = vec![0u8; w * h * 3];
        data[(70 * w + 130) * 3..(70 * w + 130) * 3 + 3].copy_from_slice(&[255; 3]);
        let image = RgbView::new(w, h, &data).unwrap();
        let kp = Keypoint {
            x: 130.0,
            y: 70.0,
            v: 2.0,
        };
        // A crop at one image pixel per crop pixel, its pixels on the image's.
        let crop = Crop::centred([128.0, 64.0], 32.0, 0.0, 32);
        let rgb = crop.sample(image, 32, false);
        let bright = rgb.iter().position(|p| p[0] > 0.99).expect("the bright pixel");
        let (a, b) = ((bright % 32) as f64, (bright / 32) as f64);
        assert_eq!(rgb.iter().filter(|p| p[0] > 0.0).count(), 1);
        // The training target is the centre of the crop pixel that shows it ...
        assert_eq!(crop.to_crop(keypoint_point(&kp)), [a + 0.5, b + 0.5]);
        // ... and a look that reads that centre gives the keypoint back.
        let read = point_keypoint(crop.to_image([a + 0.5, b + 0.5]), 1.0);
        assert_eq!((read.x, read.y), (130.0, 70.0));
    }

    #[test]
    fn a_turned_span_crop_is_the_square_of_the_span_along_its_axes() {
        // Points on a line at 45 degrees: unturned their span is 100 x 100 px, turned by 45
        // degrees 141 x 0.
        let kp = |x: f64, y: f64| Keypoint { x, y, v: 2.0 };
        let kps = [
            kp(100.0, 100.0),
            kp(200.0, 200.0),
            kp(150.0, 150.0),
            kp(0.0, 0.0),
            kp(0.0, 0.0),
        ];
        let (mut none, mut few) = (kps, kps);
        none[3].v = 0.0;
        none[4].v = 0.0;
        few.iter_mut().skip(1).for_each(|k| k.v = 0.0);
        let flat = Crop::around_keypoints(&none, 0.0, 96).unwrap();
        let turned = Crop::around_keypoints(&none, std::f64::consts::FRAC_PI_4, 96).unwrap();
        assert!((flat.scale * 96.0 - 100.0 * SPAN_MARGIN).abs() < 1e-9);
        assert!((turned.scale * 96.0 - 200f64.sqrt() * 10.0 * SPAN_MARGIN).abs() < 1e-9);
        // Centred on the middle of the span: keypoint (150, 150) is the centre of pixel
        // (150, 150), at 150.5 in the crops' continuous coordinates.
        for crop in [flat, turned] {
            let centre = crop.to_image([48.0, 48.0]);
            assert!(
                (centre[0] - 150.5).abs() < 1e-9 && (centre[1] - 150.5).abs() < 1e-9,
                "{centre:?}"
            );
        }
        assert_eq!(Crop::around_keypoints(&few, 0.3, 96), None);
    }

    #[test]
    fn stages_without_upright_looks_or_a_mask_head_are_refused_and_files_still_name_both() {
        let old = |json: &str| serde_json::from_str::<InstrumentConfig>(json).unwrap_err().to_string();
        assert!(old(r#"{"channels":[16,32,48,64],"crop_size":96}"#).contains("upright_looks"));
        let no_mask = old(r#"{"channels":[16,32,48,64],"crop_size":96,"upright_looks":true}"#);
        assert!(no_mask.contains("mask_head"), "{no_mask}");
        let json = serde_json::to_string(&InstrumentConfig::default()).unwrap();
        assert_eq!(
            json,
            r#"{"channels":[16,32,48,64],"crop_size":96,"upright_looks":true,"mask_head":true}"#
        );
        assert_eq!(
            serde_json::from_str::<InstrumentConfig>(&json).unwrap(),
            InstrumentConfig::default()
        );
    }

    #[test]
    fn a_mirrored_look_reads_what_the_mirrored_image_shows() {
        // A random network on a random image: the mirrored look at a crop places each keypoint
        // where a plain look at the mirrored image's crop of the same pixels places it,
        // mirrored back.
        let (_, _, net) = tiny_stage(11);
        let net = FastInstrumentNet::new(&net);
        let (w, h) = (120, 90);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let rgb: Vec<u8> = (0..w * h * 3).map(|_| rng.random::<u8>()).collect();
        let flipped: Vec<u8> = (0..h)
            .flat_map(|y| (0..w).rev().map(move |x| (y, x)))
            .flat_map(|(y, x)| rgb[(y * w + x) * 3..(y * w + x) * 3 + 3].to_vec())
            .collect();
        let image = RgbView::new(w, h, &rgb).unwrap();
        let flipped_image = RgbView::new(w, h, &flipped).unwrap();
        // Below and above one image pixel per crop pixel (one and two taps per pixel).
        for scale in [0.7, 1.6] {
            let crop = Crop {
                origin: [20.25, 11.5],
                scale,
                angle: 0.0,
            };
            let across = Crop {
                origin: [w as f64 - 20.25 - scale * 32.0, 11.5],
                ..crop
            };
            let (plain, mirrored) = looks(&net, image, crop, false, true);
            let mirrored = mirrored.expect("asked for");
            let (other, none) = looks(&net, flipped_image, across, false, false);
            assert!(none.is_none());
            for k in 0..KEYPOINT_COUNT {
                let (m, o) = (mirrored.keypoints[k], other.keypoints[k]);
                // Keypoints are pixel indices: x mirrors to w - 1 - x.
                assert!((m.x - (w as f64 - 1.0 - o.x)).abs() < 1e-4, "{k}: {m:?} vs {o:?}");
                assert!(
                    (m.y - o.y).abs() < 1e-4 && (m.v - o.v).abs() < 1e-4,
                    "{k}: {m:?} vs {o:?}"
                );
            }
            // The plain look beside it is the look alone.
            let (alone, _) = looks(&net, image, crop, false, false);
            assert_eq!(plain.keypoints, alone.keypoints);
        }
    }

    #[test]
    fn a_mirrored_reading_moves_a_keypoint_by_its_share_of_the_confidence() {
        let kp = |x, y, v| Keypoint { x, y, v };
        let mut keypoints = [kp(10.0, 20.0, 0.75), kp(0.0, 0.0, 0.0)];
        merge_mirrored(&mut keypoints, &[kp(14.0, 16.0, 0.25), kp(8.0, 6.0, 0.0)]);
        // Three quarters of the weight stays; the confidence is the unmirrored reading's.
        assert_eq!(keypoints[0], kp(11.0, 19.0, 0.75));
        // Neither reading sure of itself: the mirrored one's place.
        assert_eq!(keypoints[1], kp(8.0, 6.0, 0.0));
    }

    /// A small stage with a mask head on 32-pixel crops, its weights drawn from `seed`.
    fn tiny_stage(seed: u64) -> (Device, InstrumentConfig, InstrumentNet) {
        let device = Device::flex();
        device.seed(seed);
        let config = InstrumentConfig {
            channels: [4, 8, 8, 8],
            crop_size: 32,
        };
        let net = InstrumentNet::new(&config, &device);
        (device, config, net)
    }

    #[test]
    fn masking_the_first_crops_of_a_batch_gives_their_masks_of_the_whole_batch() {
        let (device, config, net) = tiny_stage(7);
        let crops = Tensor::<4>::random([3, 3, 32, 32], burn::tensor::Distribution::Normal(0.0, 1.0), &device);
        let all: Vec<f32> = net
            .forward(crops.clone())
            .mask_logits
            .unwrap()
            .into_data()
            .try_to_vec()
            .unwrap();
        let cells = config.mask_size().pow(2);
        assert_eq!(all.len(), 3 * cells);
        let first: Vec<f32> = net
            .forward_masking(crops.clone(), 2)
            .mask_logits
            .unwrap()
            .into_data()
            .try_to_vec()
            .unwrap();
        assert_eq!(first.len(), 2 * cells);
        let worst = first.iter().zip(&all).fold(0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(worst < 1e-5, "{worst}");
        assert!(net.forward_masking(crops, 0).mask_logits.is_none());
        // The fast path computes the same mask.
        let fast = FastInstrumentNet::new(&net);
        let one: Vec<f32> = Tensor::<4>::random([1, 3, 32, 32], burn::tensor::Distribution::Normal(0.0, 1.0), &device)
            .into_data()
            .try_to_vec()
            .unwrap();
        let input = Tensor::<4>::from_data(TensorData::new(one.clone(), [1, 3, 32, 32]), &device);
        let slow: Vec<f32> = net
            .forward(input)
            .mask_logits
            .unwrap()
            .into_data()
            .try_to_vec()
            .unwrap();
        let quick = fast.forward(&one, true).mask.expect("a mask");
        let worst = quick.iter().zip(&slow).fold(0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(worst < 1e-4, "{worst}");
        assert!(fast.forward(&one, false).mask.is_none());
    }

    #[test]
    fn a_crop_mask_gives_the_image_pixels_of_positive_logit() {
        // A 16-pixel crop over image pixels 100..132 (two image pixels per crop pixel): 8
        // mask cells of 4 image pixels; cells 2..5 of rows 1..3 are the instrument's.
        let crop = Crop::centred([116.0, 216.0], 32.0, 0.0, 16);
        let cells = 16 / MASK_CELL_PX;
        let logits: Vec<f32> = (0..cells * cells)
            .map(|c| {
                let (i, j) = (c % cells, c / cells);
                if (2..5).contains(&i) && (1..3).contains(&j) {
                    4.0
                } else {
                    -4.0
                }
            })
            .collect();
        let mask = CropMask { crop, cells, logits };
        let pixels = mask.pixels(640, 512).expect("pixels");
        // Logits are bilinear between cell centres, so the edge lies halfway between the
        // centres of the last cell in and the first out: columns 100 + 4 * 5 = 120 and rows
        // 200 + 4 * 3 = 212 are the first outside.
        assert_eq!(pixels.bbox, [108.0, 204.0, 12.0, 8.0]);
        // Less one pixel at each corner, where the bilinear logit's zero line curves inside.
        assert_eq!(pixels.area, 12 * 8 - 4);
        assert!(!pixels.mask[204 * 640 + 108] && pixels.mask[204 * 640 + 109]);
        assert!(pixels.mask[205 * 640 + 110] && !pixels.mask[205 * 640 + 121] && !pixels.mask[300 * 640 + 110]);
        assert_eq!(pixels.mask.iter().filter(|&&m| m).count(), pixels.area);
        // Nothing positive: no pixels.
        let none = CropMask {
            crop,
            cells,
            logits: vec![-1.0; cells * cells],
        };
        assert!(none.pixels(640, 512).is_none());
        // Cut at the image's edge.
        let corner = CropMask {
            crop: Crop::centred([4.0, 4.0], 32.0, 0.0, 16),
            cells,
            logits: vec![1.0; cells * cells],
        };
        assert_eq!(corner.pixels(640, 512).expect("pixels").bbox, [0.0, 0.0, 20.0, 20.0]);
    }

    #[test]
    fn the_local_peak_is_the_mean_near_the_mode_not_of_the_whole_map() {
        let m = 8;
        let mut map = vec![0f32; m * m];
        map[2 * m + 2] = 0.3;
        map[2 * m + 3] = 0.3;
        map[7 * m + 7] = 0.2; // a weaker mode far away
        map[m + 2] = 0.2;
        let (p, mass) = local_peak(&map, m);
        let cell = CELL_PX as f64;
        assert!((p[0] - (2.0 + 0.3 / 0.8 + 0.5) * cell).abs() < 1e-6, "{p:?}");
        assert!((p[1] - (2.0 - 0.2 / 0.8 + 0.5) * cell).abs() < 1e-6, "{p:?}");
        assert!((mass - 0.8).abs() < 1e-6);
    }

    /// A map of `m x m` cells with the given masses at cells `(i, j)`.
    fn map_with(m: usize, masses: &[((usize, usize), f32)]) -> Vec<f32> {
        let mut map = vec![0f32; m * m];
        for &((i, j), p) in masses {
            map[j * m + i] = p;
        }
        map
    }

    #[test]
    fn each_pixel_is_the_finest_looks_that_holds_it() {
        let cells = 16 / MASK_CELL_PX;
        let filled = |crop: Crop, logit: f32| CropMask {
            crop,
            cells,
            logits: vec![logit; cells * cells],
        };
        // A coarse look over pixels 100..164 x 200..264 that calls all of it the
        // instrument's, and a finer one over 120..136 x 210..226 that calls none of it so.
        let coarse = filled(Crop::centred([132.0, 232.0], 64.0, 0.0, 16), 3.0);
        let fine = filled(Crop::centred([128.0, 218.0], 16.0, 0.0, 16), -3.0);
        let pixels = instrument_pixels(&[coarse.clone(), fine.clone()], 640, 512).expect("pixels");
        assert_eq!(pixels.bbox, [100.0, 200.0, 64.0, 64.0]);
        assert_eq!(pixels.area, 64 * 64 - 16 * 16, "the finer look's hole");
        assert!(pixels.mask[200 * 640 + 100] && !pixels.mask[210 * 640 + 120] && !pixels.mask[225 * 640 + 135]);
        assert!(pixels.mask[209 * 640 + 120] && pixels.mask[210 * 640 + 136]);
        assert_eq!(pixels.mask.iter().filter(|&&m| m).count(), pixels.area);
        // A finer look reaching beyond the coarse one adds its pixels there: a turned crop
        // over the coarse one's right edge (its footprint's corners, outside it, decide nothing).
        let beyond = filled(Crop::centred([164.0, 232.0], 16.0, 0.5, 16), 3.0);
        let wider = instrument_pixels(&[coarse.clone(), beyond], 640, 512).expect("pixels");
        assert!(
            wider.bbox[2] > 64.0 + 6.0 && wider.bbox[2] < 64.0 + 11.5,
            "{:?}",
            wider.bbox
        );
        assert_eq!(wider.bbox[1], 200.0);
        // Order matters: the coarse look given last decides everywhere it reaches.
        assert_eq!(
            instrument_pixels(&[fine.clone(), coarse.clone()], 640, 512),
            coarse.pixels(640, 512)
        );
        // Turned crops with mixed logits, against each pixel's crop point worked out alone.
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let mixed = |crop: Crop, rng: &mut rand::rngs::StdRng| CropMask {
            crop,
            cells,
            logits: (0..cells * cells).map(|_| rng.random_range(-1.0..1.0)).collect(),
        };
        let looks = [
            mixed(Crop::centred([20.0, 30.0], 90.0, 0.3, 16), &mut rng),
            mixed(Crop::centred([40.0, 40.0], 40.0, -1.1, 16), &mut rng),
            mixed(Crop::centred([50.0, 35.0], 13.0, 2.0, 16), &mut rng),
        ];
        let fast = instrument_pixels(&looks, 120, 90).expect("pixels");
        let side = (cells * MASK_CELL_PX) as f64;
        let slow: Vec<bool> = (0..120 * 90)
            .map(|k| {
                let q = [(k % 120) as f64 + 0.5, (k / 120) as f64 + 0.5];
                looks.iter().rev().find_map(|look| {
                    let p = look.crop.to_crop(q);
                    ((0.0..side).contains(&p[0]) && (0.0..side).contains(&p[1]))
                        .then(|| look.positive_at_crop(p).expect("inside"))
                }) == Some(true)
            })
            .collect();
        assert_eq!(fast.mask, slow);
        assert_eq!(fast.area, slow.iter().filter(|&&m| m).count());
        // Nothing positive anywhere: no pixels.
        assert!(instrument_pixels(&[fine], 640, 512).is_none());
        assert!(instrument_pixels(&[], 640, 512).is_none());
    }

    #[test]
    fn two_tips_read_at_one_place_are_moved_apart_where_a_map_has_a_second_mode() {
        let m = 24;
        let cell = CELL_PX as f64;
        let at = |i: f64, j: f64| [(i + 0.5) * cell, (j + 0.5) * cell];
        let read = |maps: &[Vec<f32>]| {
            let mut peaks: Vec<([f64; 2], f64)> = maps.iter().map(|map| local_peak(map, m)).collect();
            let before = peaks.clone();
            separate_tips(maps, m, &mut peaks);
            (before, peaks)
        };
        // Both peak at the same jaw; the right tip's map holds the other jaw at 2/3 of its
        // peak's mass, the left's a weak stray: the right tip moves, the left stays.
        let maps = [
            map_with(m, &[((10, 10), 0.8), ((3, 3), 0.2)]),
            map_with(m, &[((11, 10), 0.6), ((17, 10), 0.4)]),
        ];
        let (before, after) = read(&maps);
        assert_eq!(after[0], before[0]);
        assert_eq!(after[1].0, at(17.0, 10.0));
        assert!((after[1].1 - 0.4).abs() < 1e-6, "{:?}", after[1]);
        // The same with the sides swapped: the left tip moves.
        let (_, swapped) = read(&[maps[1].clone(), maps[0].clone()]);
        assert_eq!(swapped[0].0, at(17.0, 10.0));
        assert_eq!(swapped[1].0, before[0].0);
        // Second modes too weak (a quarter of the peak): both stay together (closed jaws).
        let weak = [
            map_with(m, &[((10, 10), 0.8), ((3, 3), 0.2)]),
            map_with(m, &[((11, 10), 0.8), ((17, 10), 0.2)]),
        ];
        let (before, after) = read(&weak);
        assert_eq!(after, before);
        // Tips already apart: nothing changes, whatever the second modes.
        let apart = [
            map_with(m, &[((4, 10), 0.6), ((17, 10), 0.4)]),
            map_with(m, &[((17, 10), 0.6), ((4, 10), 0.4)]),
        ];
        let (before, after) = read(&apart);
        assert_eq!(after, before);
        assert_eq!(after[0].0, at(4.0, 10.0));
    }

    #[cfg(feature = "train")]
    #[test]
    fn a_mask_target_is_the_instruments_share_of_each_cell_mirrored_with_the_crop() {
        // An L-shaped instance: a bar and a foot at its right end.
        let instance = InstanceMask::from_fn(640, 512, |x, y| {
            (100..200).contains(&x) && (100..110).contains(&y) || (190..200).contains(&x) && (110..150).contains(&y)
        });
        let size = 16;
        // One image pixel per crop pixel, the crop's top left at (96, 96).
        let crop = Crop::centred([104.0, 104.0], 16.0, 0.0, size);
        let target = mask_target(&instance, &crop, size, false);
        let cells = size / MASK_CELL_PX;
        assert_eq!(target.len(), cells * cells);
        // Cell (i, j) covers image pixels 96 + 2i.. and 96 + 2j..: the bar starts at column
        // 100 (cell 2) and row 100 (cell 2), ends at row 110 (cell 7 holds rows 110-111).
        for j in 0..cells {
            for i in 0..cells {
                let want = if i >= 2 && (2..7).contains(&j) { 1.0 } else { 0.0 };
                assert_eq!(target[j * cells + i], want, "cell ({i}, {j})");
            }
        }
        // Half a cell: a crop whose cells straddle the bar's first column.
        let shifted = Crop::centred([105.0, 104.0], 16.0, 0.0, size);
        let half = mask_target(&instance, &shifted, size, false);
        assert_eq!(half[3 * cells + 1], 0.5);
        // Mirrored: column a of the mirrored crop shows column size - 1 - a.
        let mirrored = mask_target(&instance, &crop, size, true);
        for j in 0..cells {
            for i in 0..cells {
                assert_eq!(mirrored[j * cells + i], target[j * cells + cells - 1 - i]);
            }
        }
        // The foot, around the bar's right end.
        let foot = mask_target(&instance, &Crop::centred([195.0, 130.0], 16.0, 0.0, size), size, false);
        assert!(foot.iter().filter(|&&v| v == 1.0).count() >= 8, "{foot:?}");
    }

    #[test]
    fn a_crop_samples_the_image_where_it_says() {
        // A 40x30 image, white in one pixel block; a crop of scale 1 reads it back in place.
        let (w, h) = (40, 30);
        let mut data = vec![0u8; w * h * 3];
        for y in 10..14 {
            for x in 20..24 {
                data[(y * w + x) * 3..][..3].copy_from_slice(&[255, 255, 255]);
            }
        }
        let image = RgbView::new(w, h, &data).unwrap();
        let crop = Crop {
            origin: [16.0, 8.0],
            scale: 1.0,
            angle: 0.0,
        };
        let rgb = crop.sample(image, 16, false);
        assert!((rgb[3 * 16 + 5][0] - 1.0).abs() < 1e-9); // image (21, 11)
        assert_eq!(rgb[0][0], 0.0);
        let mirrored = crop.sample(image, 16, true);
        assert_eq!(mirrored[3 * 16 + 10], rgb[3 * 16 + 5]);
        // Outside the image is black.
        let outside = Crop {
            origin: [-100.0, -100.0],
            scale: 1.0,
            angle: 0.0,
        };
        assert!(outside.sample(image, 16, false).iter().all(|p| *p == [0.0; 3]));
    }
}
