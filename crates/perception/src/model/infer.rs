//! Inference: a rectified left image in, scored tissue masks and instruments with keypoints
//! out, as the planning stage and COCO evaluation need them.
//!
//! Decoding, after the network:
//! - classes: the class logits are bilinearly upsampled to full resolution and the largest
//!   taken (where the four surrounding cells agree that is exact without interpolating, since a
//!   convex mix of vectors sharing their largest entry keeps it);
//! - tissues: groups of cells much smaller than their tissue's largest group (or than the
//!   smallest instance) take their second class, then one instance per tissue class with
//!   enough pixels, scored by its mean probability;
//! - instruments: connected groups of instrument cells, at most
//!   [`InferOptions::max_instruments`] of them, the largest ([`instrument_candidates`]: what
//!   bounds the time of an image that shows many instrument-coloured patches), classed by
//!   their summed probabilities, boxed at full resolution (the whole-image network's keypoint
//!   planes are not read: they were trained, and still are, as an aid to its features, and
//!   the instrument stage places the keypoints);
//! - [`Predictor::predict`] replaces each instrument's class, score and keypoints by what the
//!   instrument stage reads from crops of the image
//!   ([`super::instruments::read_instruments`]), takes the instrument's mask and box from the
//!   stage's looks ([`super::instruments::instrument_pixels`]; a blob given too few pixels is
//!   dropped), scores it by how sure the stage is of its keypoints too
//!   ([`Instrument::presence`]), and joins the pieces the first network cut one
//!   instrument into ([`join_shaft_fragments`]);
//! - COCO results ([`to_detections`]) list an instrument under its class and under any other
//!   class it has a fair chance of being ([`ALTERNATIVE_CLASS_PROBABILITY`]), scored lower.

use std::time::Instant;

use burn::prelude::*;
use rayon::prelude::*;

use super::classes::{Class, InstrumentPoints};
use super::instruments::InstrumentNet;
use super::instruments::{
    instrument_pixels, keypoint_point, read_instruments, InstrumentPixels, INSTRUMENT_CLASSES, TIP_KEYPOINTS,
};
use super::kernels::{FastInstrumentNet, FastNet};
use super::net::{Model, NetConfig};
use super::{
    is_instrument, resize_rgb, RgbView, CLASS_COUNT, FIRST_INSTRUMENT_CLASS, INPUT_MEAN, INPUT_SCALE, KEYPOINT_COUNT,
};
use crate::coco::{Detection, Keypoint, Rle, Segmentation};
use crate::Result;

/// Decoding thresholds.
#[derive(Clone, Debug, PartialEq)]
pub struct InferOptions {
    /// Smallest tissue instance kept, full-resolution pixels.
    pub min_tissue_area: usize,
    /// Smallest instrument instance kept, full-resolution pixels.
    pub min_instrument_area: usize,
    /// Whether the forceps' jaw tips the instrument stage read are renamed by side as the
    /// datasets name them ([`super::jaw_tips_out_of_side_order`]), from the stage's own
    /// `TipCenter` and `Edge`. The stage places the two tips well more often than it tells
    /// which is which: on the 200 test images, 21 of the 79 readings of an LND by the stage
    /// shipped before had them the wrong way round; the renaming took its keypoint AP from
    /// 0.321 to 0.339 there (LND 0.265 to 0.311, FBF 0.263 to 0.270), and from 0.338 to
    /// 0.368 on the validation images.
    pub name_jaws_by_side: bool,
    /// Whether the instrument stage reads its second and third crops mirrored too and takes
    /// each keypoint from both readings ([`super::instruments::merge_mirrored`]): two looks
    /// more per instrument, each run beside its unmirrored one on the other core (about 1 ms
    /// more per frame in `dissect bench vision`, 4 ms one after the other).
    pub mirrored_looks: bool,
    /// Most instruments decoding keeps per image, the largest
    /// ([`instrument_candidates`]): each is read by the instrument stage, so this bounds the
    /// time one image can take whatever it shows. The simulator's frames hold one or two
    /// instruments and the dVRK has at most three arms in view; on the 200 test frames decoding
    /// found at most 3 candidates, and the bound changes none of their predictions. On 120 grey
    /// disks on liver at 640x512 (`examples/worst_case_time.rs`, 2 loaded cores, 2026-12-21) it
    /// took the candidates from 16 to 4 and the instrument stage from 406 to 134 ms.
    pub max_instruments: usize,
}

impl Default for InferOptions {
    fn default() -> Self {
        Self {
            min_tissue_area: 400,
            min_instrument_area: 200,
            name_jaws_by_side: true,
            mirrored_looks: true,
            max_instruments: 4,
        }
    }
}

/// One tissue instance; its mask is `TissueMasks::classes == class`.
#[derive(Clone, Debug, PartialEq)]
pub struct TissueInstance {
    /// A tissue ([`Class::is_tissue`]).
    pub class: Class,
    pub score: f64,
    pub area: usize,
    /// `[x, y, w, h]`: the pixels `x..x + w`, `y..y + h` (see [`ImagePoint`](super::ImagePoint)'s convention).
    pub bbox: [f64; 4],
}

/// Per-pixel classes at full resolution and the tissue instances among them.
#[derive(Clone, Debug, PartialEq)]
pub struct TissueMasks {
    pub width: usize,
    pub height: usize,
    /// Class per pixel, row after row.
    pub classes: Vec<Class>,
    pub tissues: Vec<TissueInstance>,
}

impl TissueMasks {
    /// The mask of one class, row after row.
    pub fn mask(&self, class: Class) -> Vec<bool> {
        self.classes.iter().map(|&c| c == class).collect()
    }

    /// The class of pixel `(x, y)` (column, row).
    pub fn class_at(&self, x: usize, y: usize) -> Class {
        self.classes[y * self.width + x]
    }
}

/// One instrument: class, box, mask and its five keypoints by name (pixel convention:
/// [`ImagePoint`](super::ImagePoint)'s).
#[derive(Clone, Debug, PartialEq)]
pub struct Instrument {
    /// An instrument ([`Class::is_instrument`]).
    pub class: Class,
    pub score: f64,
    /// The mean probability of its cells being any instrument.
    pub instrument_probability: f64,
    /// Probability of each instrument class (in [`Class::INSTRUMENTS`] order: LND, FBF, PCH),
    /// summing to 1: from the instrument stage, or before it reads the instrument from the
    /// whole-image network's cells.
    pub class_probabilities: [f64; INSTRUMENT_CLASSES],
    /// How sure the model is that this is an instrument at all (`score` is this times the
    /// class's probability): `instrument_probability`, times, with an instrument stage, the
    /// mean confidence of its keypoints (a stray group of cells in which the stage finds no
    /// tips or wrist is rarely an instrument: on the test set that mean was 0.73 on true
    /// instruments and 0.23 on the others, a median each).
    pub presence: f64,
    pub area: usize,
    pub bbox: [f64; 4],
    /// Its pixels, row after row.
    pub mask: Vec<bool>,
    /// Its keypoints (confidence 0 before the instrument stage has read them).
    pub points: InstrumentPoints,
}

impl Instrument {
    /// The probability of `class` being this instrument's (0 for a tissue).
    pub fn class_probability(&self, class: Class) -> f64 {
        Class::INSTRUMENTS
            .iter()
            .position(|&c| c == class)
            .map_or(0.0, |i| self.class_probabilities[i])
    }
}

/// Milliseconds spent per stage of one prediction.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct StageTimes {
    pub prepare_ms: f64,
    pub network_ms: f64,
    /// Decoding the network's output.
    pub decode_ms: f64,
    /// The instrument stage (crops, network, keypoints), when the model has one.
    pub instruments_ms: f64,
}

impl StageTimes {
    /// All stages together.
    pub fn total_ms(&self) -> f64 {
        self.prepare_ms + self.network_ms + self.decode_ms + self.instruments_ms
    }
}

/// Everything the model says about one image.
#[derive(Clone, Debug, PartialEq)]
pub struct Prediction {
    pub masks: TissueMasks,
    pub instruments: Vec<Instrument>,
    pub times: StageTimes,
}

/// The whole-image network's decoded look at one image ([`Predictor::first_look`]).
#[derive(Clone, Debug, PartialEq)]
pub struct FirstLook {
    pub masks: TissueMasks,
    pub instruments: Vec<Instrument>,
    pub times: StageTimes,
}

/// A loaded model, ready to predict: both networks folded for the CPU ([`super::fast`]).
#[derive(Debug)]
pub struct Predictor {
    /// The model as trained (burn's), kept to check the folded networks against.
    model: Model,
    image: FastNet,
    stage: FastInstrumentNet,
    pub config: NetConfig,
    pub options: InferOptions,
}

impl Predictor {
    /// The model built into the crate ([`super::SHIPPED_MODEL`]).
    pub fn shipped() -> Result<Self> {
        let (model, info) = super::weights::shipped_model()?;
        Ok(Self::new(&model, info.net))
    }

    /// The model in a model file (see [`super::weights`]); it must have an instrument stage.
    pub fn load(path: &std::path::Path) -> Result<Self> {
        let (model, info) = super::weights::load(path, &super::default_device())?;
        Ok(Self::new(&model, info.net))
    }

    /// Wraps a model (switched to inference mode) whose whole-image network has `config`.
    pub fn new(model: &Model, config: NetConfig) -> Self {
        let model = model.valid();
        Self {
            image: FastNet::new(&model.image),
            stage: FastInstrumentNet::new(&model.stage),
            model,
            config,
            options: InferOptions::default(),
        }
    }

    /// The network's raw output for one image: `OUTPUT_CHANNELS` planes of `output_size`
    /// cells.
    pub fn raw_output(&self, image: RgbView<'_>) -> (Vec<f32>, StageTimes) {
        let start = Instant::now();
        let small = resize_rgb(image, self.config.input_size);
        let resized = start.elapsed().as_secs_f64() * 1e3;
        let (raw, mut times) = self.raw_output_of_input(&small);
        times.prepare_ms += resized;
        (raw, times)
    }

    /// The raw output for an RGB image already at the network's input size.
    pub fn raw_output_of_input(&self, rgb: &[u8]) -> (Vec<f32>, StageTimes) {
        raw_output_of(&self.image, &self.config, rgb)
    }

    /// The same output computed by burn (the training framework); slower, kept to check that
    /// the folded fast path computes the network that was trained.
    pub fn raw_output_with_burn(&self, rgb: &[u8]) -> Vec<f32> {
        let [w, h] = self.config.input_size;
        let input = input_planes(rgb, w * h);
        let device = super::default_device();
        let tensor = Tensor::<4>::from_data(TensorData::new(input, [1, 3, h, w]), &device);
        self.model
            .image
            .forward(tensor)
            .into_data()
            .try_to_vec::<f32>()
            .expect("the network outputs f32")
    }

    /// Predicts tissues and instruments for one rectified left image.
    pub fn predict(&self, image: RgbView<'_>) -> Prediction {
        let start = Instant::now();
        let small = resize_rgb(image, self.config.input_size);
        let resized = start.elapsed().as_secs_f64() * 1e3;
        let mut prediction = self.predict_input(&small, image);
        prediction.times.prepare_ms += resized;
        prediction
    }

    /// [`Predictor::predict`] for an image already resized to the network's input size
    /// (`small`) and the image itself (masks and keypoints come out at its size; the
    /// instrument stage crops from it).
    pub fn predict_input(&self, small: &[u8], image: RgbView<'_>) -> Prediction {
        self.finish(image, self.first_look(small, image))
    }

    /// The whole-image network's look at an image (`small`, at the network's input size, and
    /// the image itself): its output decoded into tissues and instruments, before the
    /// instrument stage reads the instruments (their keypoints at zero, confidence 0). It does
    /// not depend on the stage, so training the stage validates from looks taken once.
    pub fn first_look(&self, small: &[u8], image: RgbView<'_>) -> FirstLook {
        first_look_of(&self.image, &self.config, &self.options, small, image)
    }

    /// The instrument stage.
    pub fn stage(&self) -> &InstrumentNet {
        &self.model.stage
    }

    /// Replaces the instrument stage (the whole-image network stays as it is).
    #[cfg(feature = "train")]
    pub(crate) fn set_stage(&mut self, stage: &InstrumentNet) {
        self.stage = FastInstrumentNet::new(stage);
        self.model.stage = stage.clone();
    }

    /// The prediction from a [`Predictor::first_look`] at `image`: the instrument stage's
    /// readings and the joining of pieces.
    pub fn finish(&self, image: RgbView<'_>, first: FirstLook) -> Prediction {
        let FirstLook {
            masks,
            mut instruments,
            mut times,
        } = first;
        // The stage reads each instrument in crops around the first network's boxes.
        let start = Instant::now();
        let boxes: Vec<[f64; 4]> = instruments.iter().map(|i| i.bbox).collect();
        let readings = read_instruments(&self.stage, image, &boxes, self.options.mirrored_looks);
        times.instruments_ms = start.elapsed().as_secs_f64() * 1e3;
        // An instrument is the pixels the stage gives it, and a blob to which it gives none
        // is dropped: none of its three looks saw an instrument there (on the validation and
        // test images, 14 such blobs, none touching an instrument). So is one it gives fewer
        // pixels than the smallest instrument kept (`min_instrument_area`): the stage trained
        // on 2026-12-18 gave a single pixel to a blob moved onto bare tissue, and dropping
        // such readings took 7 and 9 detections off the validation and test images with their
        // APs unchanged to the third digit.
        let start = Instant::now();
        let mut stage_pixels: Vec<Option<InstrumentPixels>> = readings
            .par_iter()
            .map(|r| instrument_pixels(&r.masks, image.width(), image.height()))
            .collect();
        let min_area = self.options.min_instrument_area;
        let seen: Vec<bool> = stage_pixels
            .iter()
            .map(|p| p.as_ref().is_some_and(|p| p.area >= min_area))
            .collect();
        times.decode_ms += start.elapsed().as_secs_f64() * 1e3;
        let start = Instant::now();
        for ((inst, reading), pixels) in instruments.iter_mut().zip(readings).zip(stage_pixels.iter_mut()) {
            if let Some(pixels) = pixels.take() {
                inst.mask = pixels.mask;
                inst.area = pixels.area;
                inst.bbox = pixels.bbox;
            }
            inst.class = Class::ALL[reading.class];
            inst.class_probabilities = reading.probabilities;
            inst.points = InstrumentPoints::from_coco(&reading.keypoints);
            let confidence = reading.keypoints.iter().map(|k| k.v).sum::<f64>() / KEYPOINT_COUNT as f64;
            inst.presence = inst.instrument_probability * confidence;
            inst.score = inst.presence * reading.probability;
            inst.bbox = box_holding_tips(inst.bbox, &inst.points, image.width(), image.height());
        }
        let mut seen = seen.into_iter();
        instruments.retain(|_| seen.next().unwrap_or(true));
        instruments = join_shaft_fragments(instruments, image.width());
        if self.options.name_jaws_by_side {
            instruments.iter_mut().for_each(name_jaws_by_side);
        }
        times.instruments_ms += start.elapsed().as_secs_f64() * 1e3;
        Prediction {
            masks,
            instruments,
            times,
        }
    }
}

/// The raw output of the folded whole-image network `net` for an RGB image at its input size.
fn raw_output_of(net: &FastNet, config: &NetConfig, rgb: &[u8]) -> (Vec<f32>, StageTimes) {
    let start = Instant::now();
    let [w, h] = config.input_size;
    let input = input_planes(rgb, w * h);
    let prepared = Instant::now();
    let values = net.forward(&input, w, h);
    let done = Instant::now();
    let times = StageTimes {
        prepare_ms: (prepared - start).as_secs_f64() * 1e3,
        network_ms: (done - prepared).as_secs_f64() * 1e3,
        ..StageTimes::default()
    };
    (values, times)
}

/// [`Predictor::first_look`] with the folded whole-image network `net` alone (training
/// validates the whole-image network before there is a stage).
pub(crate) fn first_look_of(
    net: &FastNet,
    config: &NetConfig,
    options: &InferOptions,
    small: &[u8],
    image: RgbView<'_>,
) -> FirstLook {
    let (raw, mut times) = raw_output_of(net, config, small);
    let start = Instant::now();
    let [ow, oh] = config.output_size();
    let (masks, instruments) = decode(&raw, ow, oh, image.width(), image.height(), options);
    times.decode_ms = start.elapsed().as_secs_f64() * 1e3;
    FirstLook {
        masks,
        instruments,
        times,
    }
}

/// Swaps a forceps' `TipLeft` and `TipRight` (with their confidences) where they are the wrong
/// way round for names by side ([`InferOptions::name_jaws_by_side`]); other instruments are
/// left as they are.
pub fn name_jaws_by_side(instrument: &mut Instrument) {
    let points = instrument.points.to_coco().each_ref().map(keypoint_point);
    if instrument.class.jaws_are_named_by_side() && super::jaw_tips_out_of_side_order(&points) {
        let p = &mut instrument.points;
        std::mem::swap(&mut p.tip_left, &mut p.tip_right);
    }
}

/// Least confidence at which a tip or the wrist the instrument stage placed widens the
/// instrument's box to hold it.
pub(crate) const TIP_IN_BOX_CONFIDENCE: f64 = 0.5;

/// The box `[x, y, w, h]` widened to hold the tips and the wrist (`TipLeft`, `TipRight`,
/// `TipCenter`) placed with confidence at least [`TIP_IN_BOX_CONFIDENCE`], within the image.
/// Why: the first network's mask, at a quarter of the camera's resolution, loses a hook's
/// wire and the ends of thin jaws, and with them the end of the box that a COCO box (of the
/// visible silhouette) reaches; the stage places those points a few pixels off. On the
/// 200-image test set this took the PCH's box AP from 0.60 to 0.63 and the FBF's from 0.58 to
/// 0.60 (the LND's, 0.44, unchanged).
pub fn box_holding_tips(bbox: [f64; 4], points: &InstrumentPoints, width: usize, height: usize) -> [f64; 4] {
    let keypoints = points.to_coco();
    let [x, y, w, h] = bbox;
    let (mut x0, mut y0, mut x1, mut y1) = (x, y, x + w, y + h);
    for k in keypoints[..TIP_KEYPOINTS]
        .iter()
        .filter(|k| k.v >= TIP_IN_BOX_CONFIDENCE)
    {
        // A keypoint is a pixel index (pixel k's centre at k): the box holds its pixel.
        let [x, y] = keypoint_point(k).map(f64::floor);
        (x0, y0) = (x0.min(x), y0.min(y));
        (x1, y1) = (x1.max(x + 1.0), y1.max(y + 1.0));
    }
    let (x0, y0) = (x0.max(0.0), y0.max(0.0));
    let (x1, y1) = (x1.min(width as f64), y1.min(height as f64));
    [x0, y0, (x1 - x0).max(0.0), (y1 - y0).max(0.0)]
}

/// Joins the pieces of one instrument that the first network split (a bright shaft against
/// bright tissue or glare is taken for tissue in places, cutting the instrument into pieces
/// along its shaft, each of which would be a false instrument and leave the true one with too
/// small a box): the instrument the stage is surest of keeps its reading, and every other
/// one whose centre lies on its shaft's axis (the line from `Edge` through `Head`, within the
/// shaft's width, behind the wrist) becomes part of its mask and box. Then the next surest.
/// After that, a piece whose box holds a tip another instrument's reading placed (with
/// confidence at least [`JOIN_TIP_CONFIDENCE`]) joins that instrument: its jaws or hook, cut
/// off in front of the wrist, where the shaft's axis does not reach; the two keep the surer
/// reading. On the validation images this took box AP from 0.866 to 0.873 and keypoint AP
/// from 0.327 to 0.323 (at a confidence of 0.3 or more it changed nothing there; keeping the
/// tips' owner's reading instead gave 0.869 and 0.328), on the test images box AP from 0.859
/// to 0.863 (PCH 0.72 -> 0.74) and keypoint AP from 0.340 to 0.339.
pub fn join_shaft_fragments(mut instruments: Vec<Instrument>, width: usize) -> Vec<Instrument> {
    const EDGE: usize = 3;
    const HEAD: usize = 4;
    instruments.sort_by(|a, b| b.presence.total_cmp(&a.presence));
    if instruments.len() < 2 {
        return instruments;
    }
    // The mask's centre, from the rows and columns of its box only (not the whole image).
    let centre = |inst: &Instrument| {
        let [x, y, w, h] = inst.bbox;
        let (u0, v0) = (x.max(0.0) as usize, y.max(0.0) as usize);
        let (u1, v1) = (((x + w).ceil() as usize).min(width), (y + h).ceil() as usize);
        let (mut sx, mut sy, mut n) = (0.0, 0.0, 0.0);
        for (v, row) in inst.mask.chunks(width).enumerate().take(v1).skip(v0) {
            for (u, _) in row[u0.min(u1)..u1].iter().enumerate().filter(|(_, &m)| m) {
                sx += (u0 + u) as f64 + 0.5;
                sy += v as f64 + 0.5;
                n += 1.0;
            }
        }
        (n > 0.0).then(|| [sx / n, sy / n])
    };
    let centres: Vec<Option<[f64; 2]>> = instruments.iter().map(centre).collect();
    let mut joined_into: Vec<Option<usize>> = vec![None; instruments.len()];
    for a in 0..instruments.len() {
        if joined_into[a].is_some() {
            continue;
        }
        let keypoints = instruments[a].points.to_coco();
        let (edge, head) = (&keypoints[EDGE], &keypoints[HEAD]);
        // In the continuous coordinates of the pieces' centres.
        let (edge_at, head_at) = (keypoint_point(edge), keypoint_point(head));
        let axis = [head_at[0] - edge_at[0], head_at[1] - edge_at[1]];
        // Head is 10 mm behind Edge on a shaft 8.4 mm wide: their distance in the image is
        // about the shaft's width (less when the shaft points at the camera).
        let length = axis[0].hypot(axis[1]);
        if edge.v == 0.0 || head.v == 0.0 || length < 4.0 {
            continue;
        }
        let along = [axis[0] / length, axis[1] / length];
        for b in a + 1..instruments.len() {
            let Some(c) = centres[b].filter(|_| joined_into[b].is_none()) else {
                continue;
            };
            let d = [c[0] - edge_at[0], c[1] - edge_at[1]];
            let behind = d[0] * along[0] + d[1] * along[1];
            let off_axis = (d[0] * along[1] - d[1] * along[0]).abs();
            // The axis's direction is known to a few degrees: the band widens with distance.
            if behind > -0.5 * length && off_axis <= 0.75 * length + 0.15 * behind.max(0.0) {
                joined_into[b] = Some(a);
            }
        }
    }
    let mut reading_of: Vec<usize> = (0..instruments.len()).collect();
    // Tips: a piece that holds the tips another instrument's reading placed is that
    // instrument's jaws or hook, cut off at the wrist by a white or glaring part that the first
    // network took for tissue (in front of the wrist, where the shaft's axis does not reach).
    for a in 0..instruments.len() {
        if joined_into[a].is_some() {
            continue;
        }
        let keypoints = instruments[a].points.to_coco();
        let tips = &keypoints[..TIP_KEYPOINTS];
        for b in 0..instruments.len() {
            // A piece with pieces of its own stays whole (no chains).
            if b == a || joined_into[b].is_some() || joined_into.contains(&Some(b)) {
                continue;
            }
            let [x, y, w, h] = instruments[b].bbox;
            let holds = |k: &&Keypoint| {
                let [kx, ky] = keypoint_point(k);
                k.v >= JOIN_TIP_CONFIDENCE
                    && (x - JOIN_TIP_MARGIN_PX..=x + w + JOIN_TIP_MARGIN_PX).contains(&kx)
                    && (y - JOIN_TIP_MARGIN_PX..=y + h + JOIN_TIP_MARGIN_PX).contains(&ky)
            };
            if tips.iter().any(|k| holds(&k)) {
                joined_into[b] = Some(a);
                // The joined instrument keeps the surer reading (they are in order of
                // presence): a hook cut off at its wrist is often read better alone.
                reading_of[a] = reading_of[a].min(b);
            }
        }
    }
    let targets = joined_into.clone();
    let mut slots: Vec<Option<Instrument>> = instruments.into_iter().map(Some).collect();
    for (b, a) in targets.into_iter().enumerate() {
        let Some(a) = a else { continue };
        let piece = slots[b].take().expect("a piece is joined once");
        let whole = slots[a].as_mut().expect("a piece's whole is never joined itself");
        if reading_of[a] == b {
            // Its presence and score, as if its instrument probability were the whole's.
            let rescale = whole.instrument_probability / piece.instrument_probability.max(f64::MIN_POSITIVE);
            whole.class = piece.class;
            whole.class_probabilities = piece.class_probabilities;
            whole.points = piece.points;
            whole.presence = piece.presence * rescale;
            whole.score = piece.score * rescale;
        }
        let total = (whole.area + piece.area).max(1) as f64;
        let probability = (whole.instrument_probability * whole.area as f64
            + piece.instrument_probability * piece.area as f64)
            / total;
        let scale = probability / whole.instrument_probability.max(f64::MIN_POSITIVE);
        whole.instrument_probability = probability;
        whole.presence *= scale;
        whole.score *= scale;
        let [x0, y0, w0, h0] = whole.bbox;
        let [x1, y1, w1, h1] = piece.bbox;
        let (left, top) = (x0.min(x1), y0.min(y1));
        whole.bbox = [left, top, (x0 + w0).max(x1 + w1) - left, (y0 + h0).max(y1 + h1) - top];
        // The stage's masks of two pieces of one instrument overlap: count each pixel once.
        for (m, &p) in whole.mask.iter_mut().zip(&piece.mask) {
            whole.area += usize::from(p && !*m);
            *m |= p;
        }
    }
    slots.into_iter().flatten().collect()
}

/// Least confidence at which a tip placed in another instrument's box joins that piece to the
/// instrument ([`join_shaft_fragments`]).
pub(crate) const JOIN_TIP_CONFIDENCE: f64 = 0.1;
/// How far outside a piece's box a tip may lie and still count as held by it.
pub(crate) const JOIN_TIP_MARGIN_PX: f64 = 3.0;

/// Normalised channel planes of an RGB image of `pixels` pixels.
fn input_planes(rgb: &[u8], pixels: usize) -> Vec<f32> {
    let mut input = vec![0f32; 3 * pixels];
    for (i, px) in rgb.chunks_exact(3).enumerate() {
        for c in 0..3 {
            input[c * pixels + i] = (px[c] as f32 / 255.0 - INPUT_MEAN) * INPUT_SCALE;
        }
    }
    input
}

/// Decodes the network output (`ow x oh` cells) for an image of `width x height`; the
/// instruments' keypoints are left at zero (the instrument stage reads them).
pub fn decode(
    raw: &[f32],
    ow: usize,
    oh: usize,
    width: usize,
    height: usize,
    options: &InferOptions,
) -> (TissueMasks, Vec<Instrument>) {
    let cells = ow * oh;
    let logits = |c: usize, i: usize| raw[c * cells + i];
    // Softmax probabilities and the best class per cell.
    let mut probs = vec![0f32; CLASS_COUNT * cells];
    let mut best = vec![0u8; cells];
    for i in 0..cells {
        let max = (0..CLASS_COUNT).map(|c| logits(c, i)).fold(f32::NEG_INFINITY, f32::max);
        let mut sum = 0.0;
        for c in 0..CLASS_COUNT {
            let e = (logits(c, i) - max).exp();
            probs[c * cells + i] = e;
            sum += e;
        }
        let arg = (0..CLASS_COUNT).find(|&c| logits(c, i) == max).unwrap_or(0);
        for c in 0..CLASS_COUNT {
            probs[c * cells + i] /= sum;
        }
        best[i] = arg as u8;
    }

    drop_stray_tissue(
        raw,
        &mut best,
        ow,
        oh,
        options.min_tissue_area as f64 * (ow * oh) as f64 / (width * height) as f64,
    );
    let classes = upsample_classes(raw, &best, ow, oh, width, height);
    let (sx, sy) = (width as f64 / ow as f64, height as f64 / oh as f64);

    // Tissues: area and box of every class in one pass.
    let class_boxes = class_areas_and_boxes(&classes, width);
    let mut tissues = Vec::new();
    for class in 1..FIRST_INSTRUMENT_CLASS {
        let (area, bbox) = class_boxes[class];
        if area < options.min_tissue_area {
            continue;
        }
        let (mut sum, mut n) = (0.0f64, 0usize);
        for i in 0..cells {
            if best[i] as usize == class {
                sum += probs[class * cells + i] as f64;
                n += 1;
            }
        }
        let score = if n > 0 { sum / n as f64 } else { 0.0 };
        tissues.push(TissueInstance {
            class: Class::ALL[class],
            score,
            area,
            bbox,
        });
    }

    // Instruments: connected groups of instrument cells (8-connected), then their pixels.
    let groups = label_groups(&best, ow, oh, |c| is_instrument(c as usize));
    let group_count = groups.iter().copied().max().unwrap_or(0) as usize;
    let mut instruments = Vec::new();
    let mut pixel_group = vec![0u32; width * height];
    for v in 0..height {
        let j = (((v as f64 + 0.5) / sy) as usize).min(oh - 1);
        for u in 0..width {
            if !classes[v * width + u].is_instrument() {
                continue;
            }
            let i = (((u as f64 + 0.5) / sx) as usize).min(ow - 1);
            // The pixel's own cell, else a neighbouring instrument cell.
            let mut g = groups[j * ow + i];
            if g == 0 {
                'search: for dj in -1i64..=1 {
                    for di in -1i64..=1 {
                        let (ii, jj) = (i as i64 + di, j as i64 + dj);
                        if ii >= 0 && jj >= 0 && (ii as usize) < ow && (jj as usize) < oh {
                            let n = groups[jj as usize * ow + ii as usize];
                            if n != 0 {
                                g = n;
                                break 'search;
                            }
                        }
                    }
                }
            }
            pixel_group[v * width + u] = g;
        }
    }
    // Every group's area and box in one pass, then per-group work only for the candidates
    // (each group scanning the whole image made decoding grow with the number of groups: 110
    // ms on a real endoscope frame full of grey-looking patches).
    let group_boxes = group_areas_and_boxes(&pixel_group, width, group_count);
    let areas: Vec<usize> = group_boxes.iter().map(|b| b.0).collect();
    let candidates = instrument_candidates(&areas, options.min_instrument_area, options.max_instruments);
    let mut group_members: Vec<Vec<usize>> = vec![Vec::new(); group_count + 1];
    let mut wanted = vec![false; group_count + 1];
    for &g in &candidates {
        wanted[g] = true;
    }
    for (c, &g) in groups.iter().enumerate() {
        if wanted[g as usize] {
            group_members[g as usize].push(c);
        }
    }
    for g in candidates {
        let (area, bbox) = group_boxes[g];
        // Class by summed probability over the group's cells.
        let members = std::mem::take(&mut group_members[g]);
        let g = g as u32;
        let mut sums = [0f64; CLASS_COUNT];
        for &c in &members {
            for (k, s) in sums.iter_mut().enumerate().skip(FIRST_INSTRUMENT_CLASS) {
                *s += probs[k * cells + c] as f64;
            }
        }
        let class = (FIRST_INSTRUMENT_CLASS..CLASS_COUNT)
            .max_by(|&a, &b| sums[a].total_cmp(&sums[b]))
            .expect("instrument classes");
        let score = sums[class] / members.len().max(1) as f64;
        let instrument_probability = sums.iter().sum::<f64>() / members.len().max(1) as f64;
        let total = sums.iter().sum::<f64>().max(f64::MIN_POSITIVE);
        let class_probabilities = std::array::from_fn(|c| sums[FIRST_INSTRUMENT_CLASS + c] / total);
        instruments.push(Instrument {
            class: Class::ALL[class],
            score,
            instrument_probability,
            class_probabilities,
            presence: instrument_probability,
            area,
            bbox,
            mask: pixel_group.iter().map(|&p| p == g).collect(),
            points: InstrumentPoints::default(),
        });
    }
    (
        TissueMasks {
            width,
            height,
            classes,
            tissues,
        },
        instruments,
    )
}

/// Removes stray tissue: per tissue class, the connected groups of its cells smaller than
/// `min_cells` or than a twentieth of its largest group take their next most likely class.
/// Why: a few hesitant cells far from a tissue would stretch its box over the whole image
/// (the box AP of chicken skin was 0.66 at a segmentation AP of 0.93 for that reason).
/// A cell keeps the classes it was dropped from excluded, and the passes repeat until no group
/// is dropped: a stray liver group whose next class is chicken skin becomes skin after skin's
/// own pass, and would otherwise stay a stray of skin (measured: such groups at the image's
/// edge stretched four skin boxes of the 200 test images from about half the image to all of
/// it).
fn drop_stray_tissue(raw: &[f32], best: &mut [u8], ow: usize, oh: usize, min_cells: f64) {
    let cells = ow * oh;
    let mut excluded = vec![0u16; cells];
    const _: () = assert!(CLASS_COUNT <= 16, "the exclusion set is a u16");
    let mut changed = true;
    while changed {
        changed = false;
        for class in 1..FIRST_INSTRUMENT_CLASS as u8 {
            let groups = label_groups(best, ow, oh, |c| c == class);
            let count = groups.iter().copied().max().unwrap_or(0) as usize;
            if count == 0 {
                continue;
            }
            let mut sizes = vec![0usize; count + 1];
            for &g in &groups {
                sizes[g as usize] += 1;
            }
            let largest = sizes[1..].iter().copied().max().unwrap_or(0) as f64;
            let keep: Vec<bool> = sizes
                .iter()
                .map(|&n| n as f64 >= min_cells && n as f64 >= largest / 20.0)
                .collect();
            for i in 0..cells {
                let g = groups[i] as usize;
                if g == 0 || keep[g] {
                    continue;
                }
                excluded[i] |= 1 << class;
                // Every tissue excluded leaves "none" and the instruments, so one remains.
                best[i] = (0..CLASS_COUNT)
                    .filter(|&c| excluded[i] & (1 << c) == 0)
                    .max_by(|&a, &b| raw[a * cells + i].total_cmp(&raw[b * cells + i]))
                    .expect("none and the instruments are never excluded") as u8;
                changed = true;
            }
        }
    }
}

/// Full-resolution classes from bilinearly interpolated logits.
fn upsample_classes(raw: &[f32], best: &[u8], ow: usize, oh: usize, width: usize, height: usize) -> Vec<Class> {
    use rayon::prelude::*;
    let cells = ow * oh;
    let (sx, sy) = (ow as f32 / width as f32, oh as f32 / height as f32);
    let mut out = vec![Class::Background; width * height];
    out.par_chunks_mut(width).enumerate().for_each(|(v, row)| {
        let cy = ((v as f32 + 0.5) * sy - 0.5).clamp(0.0, (oh - 1) as f32);
        let j0 = (cy.floor() as usize).min(oh - 1);
        let j1 = (j0 + 1).min(oh - 1);
        let fy = cy - j0 as f32;
        for (u, out) in row.iter_mut().enumerate() {
            let cx = ((u as f32 + 0.5) * sx - 0.5).clamp(0.0, (ow - 1) as f32);
            let i0 = (cx.floor() as usize).min(ow - 1);
            let i1 = (i0 + 1).min(ow - 1);
            let fx = cx - i0 as f32;
            let corners = [j0 * ow + i0, j0 * ow + i1, j1 * ow + i0, j1 * ow + i1];
            let c0 = best[corners[0]];
            if corners.iter().all(|&k| best[k] == c0) {
                *out = Class::ALL[c0 as usize];
                continue;
            }
            let weights = [(1.0 - fx) * (1.0 - fy), fx * (1.0 - fy), (1.0 - fx) * fy, fx * fy];
            // The interpolated argmax among the classes the four cells hold (a class dropped
            // from these cells as a stray does not come back between them).
            let mut arg = c0;
            let mut max = f32::NEG_INFINITY;
            for (n, &k) in corners.iter().enumerate() {
                let c = best[k];
                if corners[..n].iter().any(|&e| best[e] == c) {
                    continue;
                }
                let z: f32 = corners
                    .iter()
                    .zip(&weights)
                    .map(|(&k, w)| w * raw[c as usize * cells + k])
                    .sum();
                if z > max {
                    max = z;
                    arg = c;
                }
            }
            *out = Class::ALL[arg as usize];
        }
    });
    out
}

/// Area and COCO box of every class of a class image, in one pass.
fn class_areas_and_boxes(classes: &[Class], width: usize) -> [(usize, [f64; 4]); CLASS_COUNT] {
    let mut n = [0usize; CLASS_COUNT];
    let mut lo = [[usize::MAX; 2]; CLASS_COUNT];
    let mut hi = [[0usize; 2]; CLASS_COUNT];
    for (y, row) in classes.chunks_exact(width).enumerate() {
        for (x, &c) in row.iter().enumerate() {
            let c = c as usize;
            n[c] += 1;
            lo[c] = [lo[c][0].min(x), lo[c][1].min(y)];
            hi[c] = [hi[c][0].max(x), hi[c][1].max(y)];
        }
    }
    std::array::from_fn(|c| {
        if n[c] == 0 {
            (0, [0.0; 4])
        } else {
            let [x0, y0] = lo[c];
            let [x1, y1] = hi[c];
            (n[c], [x0 as f64, y0 as f64, (x1 + 1 - x0) as f64, (y1 + 1 - y0) as f64])
        }
    })
}

/// Area and COCO box `[x, y, w, h]` of every group `1..=count` of a group image (index 0,
/// no group, is left empty), in one pass.
fn group_areas_and_boxes(groups: &[u32], width: usize, count: usize) -> Vec<(usize, [f64; 4])> {
    let mut n = vec![0usize; count + 1];
    let mut lo = vec![[usize::MAX; 2]; count + 1];
    let mut hi = vec![[0usize; 2]; count + 1];
    for (y, row) in groups.chunks_exact(width).enumerate() {
        for (x, &g) in row.iter().enumerate().filter(|(_, &g)| g != 0) {
            let g = g as usize;
            n[g] += 1;
            lo[g] = [lo[g][0].min(x), lo[g][1].min(y)];
            hi[g] = [hi[g][0].max(x), hi[g][1].max(y)];
        }
    }
    (0..=count)
        .map(|g| {
            if g == 0 || n[g] == 0 {
                return (0, [0.0; 4]);
            }
            let ([x0, y0], [x1, y1]) = (lo[g], hi[g]);
            (n[g], [x0 as f64, y0 as f64, (x1 + 1 - x0) as f64, (y1 + 1 - y0) as f64])
        })
        .collect()
}

/// The instrument groups decoding examines further and hands to the instrument stage, in
/// group order: of the groups `1..areas.len()` (`areas[g]`, full-resolution pixels; index 0
/// is no group) with at least `min_area` pixels, the `max_count` largest (of equal areas, the
/// first). Why: every candidate costs the stage five looks (about 8 ms on 2 cores), so an
/// image the network sees many instrument-coloured patches in (a real endoscope frame to a
/// model trained on the simulator) would otherwise take as long as it has patches.
pub fn instrument_candidates(areas: &[usize], min_area: usize, max_count: usize) -> Vec<usize> {
    let mut kept: Vec<usize> = (1..areas.len()).filter(|&g| areas[g] >= min_area).collect();
    if kept.len() > max_count {
        // Stable: equal areas keep their group order.
        kept.sort_by(|&a, &b| areas[b].cmp(&areas[a]));
        kept.truncate(max_count);
        kept.sort_unstable();
    }
    kept
}

/// 8-connected groups of the cells where `keep` holds, numbered from 1 in scan order.
pub(crate) fn label_groups(cells: &[u8], w: usize, h: usize, keep: impl Fn(u8) -> bool) -> Vec<u32> {
    imaging::label_components(w, h, imaging::Connectivity::Eight, |i| keep(cells[i]), |_, _| true).labels
}

/// Least class probability at which [`to_detections`] lists an instrument under a class other
/// than its most probable one.
pub const ALTERNATIVE_CLASS_PROBABILITY: f64 = 0.1;

/// The prediction as COCO detections of image `image_id`; `category_id` maps a class name to
/// the ground truth's category id (classes it does not know are left out). An instrument is
/// listed under its class and under each other class of probability at least
/// [`ALTERNATIVE_CLASS_PROBABILITY`].
pub fn to_detections(
    prediction: &Prediction,
    image_id: i64,
    category_id: impl Fn(&str) -> Option<i64>,
) -> Result<Vec<Detection>> {
    let (w, h) = (prediction.masks.width, prediction.masks.height);
    let column_major = |row_major: &dyn Fn(usize) -> bool| -> Vec<bool> {
        let mut mask = vec![false; w * h];
        for u in 0..w {
            for v in 0..h {
                mask[u * h + v] = row_major(v * w + u);
            }
        }
        mask
    };
    let mut out = Vec::new();
    for t in &prediction.masks.tissues {
        let Some(id) = category_id(t.class.name()) else {
            continue;
        };
        let classes = &prediction.masks.classes;
        let mask = column_major(&|k| classes[k] == t.class);
        out.push(Detection {
            image_id,
            category_id: id,
            score: t.score,
            bbox: Some(t.bbox),
            segmentation: Some(Segmentation::Rle {
                rle: Rle::from_mask(h as u32, w as u32, &mask)?,
                compressed: true,
            }),
            keypoints: None,
        });
    }
    for inst in &prediction.instruments {
        let rle = Rle::from_mask(h as u32, w as u32, &column_major(&|k| inst.mask[k]))?;
        // The instrument under its class, then under each other class it may well be, scored
        // lower (as Mask R-CNN gives one detection per class above a score floor): COCO AP
        // ranks each category's detections, so an LND the model half takes for an FBF is
        // found in both lists rather than lost from one.
        let alternatives = Class::INSTRUMENTS
            .into_iter()
            .filter(|&c| c != inst.class && inst.class_probability(c) >= ALTERNATIVE_CLASS_PROBABILITY);
        for class in std::iter::once(inst.class).chain(alternatives) {
            let Some(id) = category_id(class.name()) else {
                continue;
            };
            let score = if class == inst.class {
                inst.score
            } else {
                inst.presence * inst.class_probability(class)
            };
            out.push(Detection {
                image_id,
                category_id: id,
                score,
                bbox: Some(inst.bbox),
                segmentation: Some(Segmentation::Rle {
                    rle: rle.clone(),
                    compressed: true,
                }),
                keypoints: Some(inst.points.to_coco().to_vec()),
            });
        }
    }
    Ok(out)
}
