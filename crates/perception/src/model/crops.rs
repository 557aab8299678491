//! Training crops for the instrument stage (see [`super::instruments`]): the three kinds of
//! crop its looks take, drawn around the true keypoints, shifted, scaled, turned, mirrored
//! and recoloured.

use rand::Rng;
use rand_distr::{Distribution, Normal};

use super::augment::{colour_matrix, mul3};
use super::instruments::{crop_planes, keypoint_point, shaft_turn, Crop, InstrumentConfig, CELL_PX, MASK_CELL_PX};
use super::sample::{InstanceMask, Sample};
use super::{FIRST_INSTRUMENT_CLASS, KEYPOINT_COUNT};

/// How training crops are varied: where a box from the first stage may fall, and how the
/// instrument may look.
#[derive(Clone, Debug, PartialEq)]
pub struct CropAugment {
    /// Standard deviation of the crop centre's shift, as a fraction of the crop side.
    pub shift: f64,
    /// Standard deviation of the log of the crop side's scale.
    pub log_scale: f64,
    /// Largest turn of a crop around the box, or of any crop where looks are not upright,
    /// degrees (uniform in +-).
    pub rotation_deg: f64,
    /// Standard deviation of an upright crop's turn about the wrist's true direction, degrees
    /// (the error of the direction the look before gives: after the second look a median
    /// 2.3 degrees, a tenth more than 13.6, on the test images).
    pub upright_turn_deg: f64,
    /// Probability of a mirrored crop.
    pub flip: f64,
    /// Brightness range and per-channel gain spread.
    pub brightness: (f64, f64),
    pub channel_gain: f64,
    /// Largest sensor-noise standard deviation (0..1 scale).
    pub noise: f64,
}

impl CropAugment {
    /// What training uses.
    pub fn training() -> Self {
        Self {
            shift: 0.06,
            log_scale: 0.12,
            rotation_deg: 45.0,
            upright_turn_deg: 12.0,
            flip: 0.5,
            brightness: (0.6, 1.3),
            channel_gain: 0.1,
            noise: 0.03,
        }
    }

    /// The crop exactly as inference takes it.
    pub fn none() -> Self {
        Self {
            shift: 0.0,
            log_scale: 0.0,
            rotation_deg: 0.0,
            upright_turn_deg: 0.0,
            flip: 0.0,
            brightness: (1.0, 1.0),
            channel_gain: 0.0,
            noise: 0.0,
        }
    }
}

/// One training crop: input planes, keypoint targets in crop pixels with a mask of those that
/// count (labelled and inside the crop), and the instrument class (0-based among instruments).
pub struct CropExample {
    pub input: Vec<f32>,
    /// `[KEYPOINT_COUNT][cells]`: where each keypoint is, as a distribution over the map's
    /// cells (a normalised Gaussian of one cell around it; zeros when it does not count).
    pub maps: Vec<f32>,
    pub targets: [[f32; 2]; KEYPOINT_COUNT],
    pub mask: [f32; KEYPOINT_COUNT],
    pub class: usize,
    /// For a crop of the first look's kind (around the box), the share of
    /// each mask cell's pixels that are the instrument's (row after row); empty otherwise.
    pub mask_target: Vec<f32>,
}

/// The training crop of instrument `index` of `sample`.
pub fn crop_example(
    sample: &Sample,
    index: usize,
    config: &InstrumentConfig,
    options: &CropAugment,
    rng: &mut impl Rng,
) -> CropExample {
    let size = config.crop_size;
    let truth = &sample.instruments[index];
    // A third of the crops as each look takes them: around the box, around the keypoints,
    // around the tips (where a look has too few labelled keypoints, the one before it).
    let gauss = |rng: &mut dyn rand::RngCore, s: f64| {
        if s > 0.0 {
            Normal::new(0.0, s).expect("finite").sample(rng)
        } else {
            0.0
        }
    };
    let look: f64 = rng.random();
    let free_turn = if options.rotation_deg > 0.0 {
        rng.random_range(-options.rotation_deg..options.rotation_deg)
            .to_radians()
    } else {
        0.0
    };
    // The second and third looks' crops, upright about the true wrist direction give or take
    // the error of the look before (turned freely where there is no such direction).
    let upright = shaft_turn(&truth.keypoints).map(|turn| turn + gauss(rng, options.upright_turn_deg.to_radians()));
    let later_turn = upright.unwrap_or(free_turn);
    let tips = Crop::around_tips(&truth.keypoints, later_turn, size).filter(|_| look < 1.0 / 3.0);
    let span = Crop::around_keypoints(&truth.keypoints, later_turn, size).filter(|_| look < 2.0 / 3.0);
    let (base, angle, around_box) = match tips.or(span) {
        Some(crop) => (crop, later_turn, false),
        None => (Crop::around(truth.bbox, size), free_turn, true),
    };
    let side = base.scale * size as f64;
    let base_centre = base.to_image([size as f64 / 2.0; 2]);
    let centre = [
        base_centre[0] + gauss(rng, options.shift) * side,
        base_centre[1] + gauss(rng, options.shift) * side,
    ];
    let crop = Crop::centred(centre, side * gauss(rng, options.log_scale).exp(), angle, size);
    let mirror = rng.random::<f64>() < options.flip;
    let mut rgb = crop.sample(sample.image(), size, mirror);
    let (lo, hi) = options.brightness;
    let brightness = if hi > lo { rng.random_range(lo..hi) } else { lo };
    let gains: [f64; 3] = std::array::from_fn(|_| {
        let g = options.channel_gain;
        brightness * (1.0 + if g > 0.0 { rng.random_range(-g..g) } else { 0.0 })
    });
    let colour = colour_matrix(gains, 1.0, 0.0);
    let noise = rng.random::<f64>() * options.noise;
    for px in &mut rgb {
        let v = mul3(&colour, *px);
        *px = std::array::from_fn(|c| (v[c] + gauss(rng, noise)).clamp(0.0, 1.0));
    }
    let mut input = Vec::with_capacity(3 * size * size);
    crop_planes(&rgb, &mut input);

    let mut keypoints = truth.keypoints;
    if mirror && super::jaws_are_named_by_side(truth.class) {
        keypoints.swap(0, 1);
    }
    let mut targets = [[0f32; 2]; KEYPOINT_COUNT];
    let mut mask = [0f32; KEYPOINT_COUNT];
    for (k, kp) in keypoints.iter().enumerate() {
        let mut p = crop.to_crop(keypoint_point(kp));
        if mirror {
            p[0] = size as f64 - p[0];
        }
        let inside = (0.0..size as f64).contains(&p[0]) && (0.0..size as f64).contains(&p[1]);
        if kp.v > 0.0 && inside {
            targets[k] = [p[0] as f32, p[1] as f32];
            mask[k] = 1.0;
        }
    }
    let m = config.map_size();
    let mut maps = vec![0f32; KEYPOINT_COUNT * m * m];
    for k in 0..KEYPOINT_COUNT {
        if mask[k] == 0.0 {
            continue;
        }
        let (ci, cj) = (
            targets[k][0] as f64 / CELL_PX as f64 - 0.5,
            targets[k][1] as f64 / CELL_PX as f64 - 0.5,
        );
        let map = &mut maps[k * m * m..(k + 1) * m * m];
        let mut sum = 0.0;
        for (c, v) in map.iter_mut().enumerate() {
            let d2 = ((c % m) as f64 - ci).powi(2) + ((c / m) as f64 - cj).powi(2);
            let g = if d2 < 16.0 { (-d2 / 2.0).exp() } else { 0.0 };
            *v = g as f32;
            sum += g;
        }
        for v in map.iter_mut() {
            *v /= sum as f32;
        }
    }
    let mask_target = if around_box {
        mask_target(&truth.mask, &crop, size, mirror)
    } else {
        Vec::new()
    };
    CropExample {
        input,
        maps,
        targets,
        mask,
        class: truth.class - FIRST_INSTRUMENT_CLASS,
        mask_target,
    }
}

/// The share of each mask cell's crop pixels whose centres fall in `instance` (a crop of
/// `size` pixels, `mirror`ed as [`Crop::sample`] mirrors it).
pub(crate) fn mask_target(instance: &InstanceMask, crop: &Crop, size: usize, mirror: bool) -> Vec<f32> {
    let cells = size / MASK_CELL_PX;
    let mut out = vec![0f32; cells * cells];
    let share = 1.0 / (MASK_CELL_PX * MASK_CELL_PX) as f32;
    for (c, v) in out.iter_mut().enumerate() {
        let (i, j) = (c % cells, c / cells);
        for b in j * MASK_CELL_PX..(j + 1) * MASK_CELL_PX {
            for a in i * MASK_CELL_PX..(i + 1) * MASK_CELL_PX {
                // Mirrored, crop pixel `a` shows what pixel `size - 1 - a` shows unmirrored.
                let x = if mirror { size - 1 - a } else { a } as f64 + 0.5;
                let q = crop.to_image([x, b as f64 + 0.5]);
                if instance.contains(q[0], q[1]) {
                    *v += share;
                }
            }
        }
    }
    out
}
