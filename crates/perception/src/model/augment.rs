//! Augmentation aimed at the seed paper's failure cases: atypical tissue colours (hue, gain and
//! saturation changes), the dim periphery of endoscope light (a random radial falloff),
//! instruments at the image edge and at other scales and roll angles (random similarity
//! transforms and mirror flips that push parts out of view), wet glare (bright blobs) and
//! sensor noise. Every draw comes from the generator passed in, so a seed reproduces it.
//!
//! Geometry is applied once, as one inverse map from the augmented image to the sample: RGB is
//! sampled bilinearly at the input size, classes are read at full resolution at each output
//! cell's centre, keypoints are mapped forward.

use rand::Rng;
use rand_distr::{Distribution, Normal};

use super::instruments::bilinear_rgb;
use super::sample::Sample;
use super::{NetConfig, RgbView, INPUT_MEAN, INPUT_SCALE, KEYPOINT_COUNT, NEAR_RADIUS_CELLS, OFFSET_UNIT_CELLS};

/// How strongly to augment. `none()` gives the plain resized sample (validation, tests).
#[derive(Clone, Debug, PartialEq)]
pub struct AugmentOptions {
    /// Scale range of the similarity transform.
    pub scale: (f64, f64),
    /// Largest roll, degrees either way.
    pub rotation_deg: f64,
    /// Largest shift, as a fraction of the image size.
    pub shift: f64,
    /// Probability of a left-right mirror.
    pub flip: f64,
    /// Largest hue rotation, degrees either way.
    pub hue_deg: f64,
    /// Brightness range (a common gain).
    pub brightness: (f64, f64),
    /// Largest per-channel gain change (fraction).
    pub channel_gain: f64,
    /// Saturation range (1 = unchanged).
    pub saturation: (f64, f64),
    /// Largest darkening at the image corners (0 = none, 1 = black).
    pub vignette: f64,
    /// Probability of glare blobs.
    pub glare: f64,
    /// Largest sensor noise standard deviation (on 0..1 values).
    pub noise: f64,
}

impl AugmentOptions {
    /// The training default.
    pub fn training() -> Self {
        Self {
            scale: (0.8, 1.25),
            rotation_deg: 25.0,
            shift: 0.12,
            flip: 0.5,
            hue_deg: 8.0,
            brightness: (0.6, 1.3),
            channel_gain: 0.15,
            saturation: (0.6, 1.4),
            vignette: 0.6,
            glare: 0.5,
            noise: 0.03,
        }
    }

    /// No augmentation at all.
    pub fn none() -> Self {
        Self {
            scale: (1.0, 1.0),
            rotation_deg: 0.0,
            shift: 0.0,
            flip: 0.0,
            hue_deg: 0.0,
            brightness: (1.0, 1.0),
            channel_gain: 0.0,
            saturation: (1.0, 1.0),
            vignette: 0.0,
            glare: 0.0,
            noise: 0.0,
        }
    }
}

/// A network input with its targets.
#[derive(Clone, Debug)]
pub struct Example {
    /// `3 x H x W` normalised input, channel after channel.
    pub input: Vec<f32>,
    /// Class per output cell (`h x w`).
    pub classes: Vec<u8>,
    /// `KEYPOINT_COUNT x h x w`: 1 where a labelled keypoint is within
    /// [`NEAR_RADIUS_CELLS`] of the cell.
    pub near: Vec<f32>,
    /// `2 KEYPOINT_COUNT x h x w` offset targets (`dx`, `dy` planes per keypoint, in
    /// [`OFFSET_UNIT_CELLS`]) from each near cell to the nearest such keypoint.
    pub offsets: Vec<f32>,
    /// Same layout: 1 where an offset target exists.
    pub offset_mask: Vec<f32>,
}

fn range(rng: &mut impl Rng, (lo, hi): (f64, f64)) -> f64 {
    if hi > lo {
        rng.random_range(lo..hi)
    } else {
        lo
    }
}

fn sym(rng: &mut impl Rng, half: f64) -> f64 {
    if half > 0.0 {
        rng.random_range(-half..half)
    } else {
        0.0
    }
}

/// A similarity transform with an optional mirror, from sample input pixels to augmented
/// input pixels: `p = c + t + s R(theta) (m(q) - c)`.
#[derive(Clone, Copy, Debug)]
struct Similarity {
    centre: [f64; 2],
    shift: [f64; 2],
    scale: f64,
    cos: f64,
    sin: f64,
    mirror_width: Option<f64>,
}

impl Similarity {
    fn forward(&self, q: [f64; 2]) -> [f64; 2] {
        let qx = self.mirror_width.map_or(q[0], |w| w - q[0]);
        let (dx, dy) = (qx - self.centre[0], q[1] - self.centre[1]);
        [
            self.centre[0] + self.shift[0] + self.scale * (self.cos * dx - self.sin * dy),
            self.centre[1] + self.shift[1] + self.scale * (self.sin * dx + self.cos * dy),
        ]
    }

    fn inverse(&self, p: [f64; 2]) -> [f64; 2] {
        let (dx, dy) = (
            (p[0] - self.centre[0] - self.shift[0]) / self.scale,
            (p[1] - self.centre[1] - self.shift[1]) / self.scale,
        );
        let qx = self.centre[0] + self.cos * dx + self.sin * dy;
        let qy = self.centre[1] - self.sin * dx + self.cos * dy;
        [self.mirror_width.map_or(qx, |w| w - qx), qy]
    }
}

/// Builds one training example from `sample` with draws from `rng`.
pub fn augment(sample: &Sample, config: &NetConfig, options: &AugmentOptions, rng: &mut impl Rng) -> Example {
    let [w, h] = config.input_size;
    let [ow, oh] = config.output_size();
    let [fw, fh] = sample.full_size;
    let (wf, hf) = (w as f64, h as f64);
    let theta = sym(rng, options.rotation_deg).to_radians();
    let mirror = rng.random::<f64>() < options.flip;
    let t = Similarity {
        centre: [wf / 2.0, hf / 2.0],
        shift: [sym(rng, options.shift) * wf, sym(rng, options.shift) * hf],
        scale: range(rng, options.scale),
        cos: theta.cos(),
        sin: theta.sin(),
        mirror_width: mirror.then_some(wf),
    };

    // Colour: gains, saturation, hue rotation about the grey axis, as one 3x3 matrix.
    let brightness = range(rng, options.brightness);
    let gains: [f64; 3] = std::array::from_fn(|_| brightness * (1.0 + sym(rng, options.channel_gain)));
    let saturation = range(rng, options.saturation);
    let hue = sym(rng, options.hue_deg).to_radians();
    let colour = colour_matrix(gains, saturation, hue);

    // Vignette: darker away from a jittered centre.
    let vignette = rng.random::<f64>() * options.vignette;
    let vc = [wf * (0.5 + sym(rng, 0.15)), hf * (0.5 + sym(rng, 0.15))];
    let r2max = (wf * wf + hf * hf) / 4.0;

    // Glare blobs.
    let mut blobs = Vec::new();
    if rng.random::<f64>() < options.glare {
        for _ in 0..rng.random_range(1..=3) {
            blobs.push((
                [rng.random_range(0.0..wf), rng.random_range(0.0..hf)],
                rng.random_range(2.0..10.0f64),
                rng.random_range(0.3..1.0f64),
            ));
        }
    }
    let noise = rng.random::<f64>() * options.noise;
    let normal = Normal::new(0.0, noise.max(1e-12)).expect("finite standard deviation");

    let small = RgbView::new(w, h, &sample.rgb).expect("a sample's input holds w x h RGB pixels");
    let mut input = vec![0f32; 3 * w * h];
    let plane = w * h;
    for y in 0..h {
        for x in 0..w {
            let p = [x as f64 + 0.5, y as f64 + 0.5];
            let q = t.inverse(p);
            let mut rgb = bilinear_rgb(small, q[0] - 0.5, q[1] - 0.5);
            rgb = mul3(&colour, rgb);
            let r2 = (p[0] - vc[0]).powi(2) + (p[1] - vc[1]).powi(2);
            let fall = 1.0 - vignette * (r2 / r2max).min(1.5);
            let mut glare = 0.0;
            for (c, sigma, amp) in &blobs {
                let d2 = (p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2);
                glare += amp * (-d2 / (2.0 * sigma * sigma)).exp();
            }
            for (c, value) in rgb.iter().enumerate() {
                let mut v = value * fall + glare;
                if noise > 0.0 {
                    v += normal.sample(rng);
                }
                input[c * plane + y * w + x] = ((v.clamp(0.0, 1.0) as f32) - INPUT_MEAN) * INPUT_SCALE;
            }
        }
    }

    // Classes at each output cell's centre, read at full resolution.
    let (to_full_x, to_full_y) = (fw as f64 / wf, fh as f64 / hf);
    let mut classes = vec![0u8; ow * oh];
    for j in 0..oh {
        for i in 0..ow {
            let q = t.inverse([2.0 * i as f64 + 1.0, 2.0 * j as f64 + 1.0]);
            let (u, v) = ((q[0] * to_full_x).floor(), (q[1] * to_full_y).floor());
            if u >= 0.0 && v >= 0.0 && (u as usize) < fw && (v as usize) < fh {
                let k = v as usize * fw + u as usize;
                classes[j * ow + i] = sample.classes[k];
            }
        }
    }

    // Keypoints in output cells; the cells near each get its offset.
    let cells = ow * oh;
    let mut near = vec![0f32; KEYPOINT_COUNT * cells];
    let mut offsets = vec![0f32; 2 * KEYPOINT_COUNT * cells];
    let mut offset_mask = vec![0f32; 2 * KEYPOINT_COUNT * cells];
    let mut closest = vec![f64::INFINITY; KEYPOINT_COUNT * cells];
    let r = NEAR_RADIUS_CELLS;
    for truth in &sample.instruments {
        let mut kps = truth.keypoints;
        if mirror && super::jaws_are_named_by_side(truth.class) {
            kps.swap(0, 1);
        }
        for (k, kp) in kps.iter().enumerate() {
            if kp.v <= 0.0 {
                continue;
            }
            let p = t.forward([kp.x / to_full_x, kp.y / to_full_y]);
            let (x, y) = (p[0] / 2.0 - 0.5, p[1] / 2.0 - 0.5);
            let (i0, i1) = (
                ((x - r).ceil().max(0.0)) as usize,
                ((x + r).floor().min(ow as f64 - 1.0)).max(-1.0),
            );
            let (j0, j1) = (
                ((y - r).ceil().max(0.0)) as usize,
                ((y + r).floor().min(oh as f64 - 1.0)).max(-1.0),
            );
            if i1 < 0.0 || j1 < 0.0 {
                continue;
            }
            for j in j0..=j1 as usize {
                for i in i0..=i1 as usize {
                    let (ox, oy) = (x - i as f64, y - j as f64);
                    let d2 = ox * ox + oy * oy;
                    let cell = j * ow + i;
                    if d2 > r * r || d2 >= closest[k * cells + cell] {
                        continue;
                    }
                    closest[k * cells + cell] = d2;
                    near[k * cells + cell] = 1.0;
                    offsets[2 * k * cells + cell] = ox as f32 / OFFSET_UNIT_CELLS;
                    offsets[(2 * k + 1) * cells + cell] = oy as f32 / OFFSET_UNIT_CELLS;
                    offset_mask[2 * k * cells + cell] = 1.0;
                    offset_mask[(2 * k + 1) * cells + cell] = 1.0;
                }
            }
        }
    }
    Example {
        input,
        classes,
        near,
        offsets,
        offset_mask,
    }
}

/// RGB (0..1) at continuous pixel position `(x, y)` (pixel centres at integers), black outside.
pub(super) fn mul3(m: &[[f64; 3]; 3], v: [f64; 3]) -> [f64; 3] {
    std::array::from_fn(|r| m[r][0] * v[0] + m[r][1] * v[1] + m[r][2] * v[2])
}

/// Gains, then saturation (mix with grey), then a hue rotation about the grey axis.
pub(super) fn colour_matrix(gains: [f64; 3], saturation: f64, hue: f64) -> [[f64; 3]; 3] {
    let third = 1.0 / 3.0;
    let sat: [[f64; 3]; 3] =
        std::array::from_fn(|r| std::array::from_fn(|c| saturation * f64::from(r == c) + (1.0 - saturation) * third));
    // Rodrigues rotation about (1,1,1)/sqrt(3).
    let (c, s) = (hue.cos(), hue.sin());
    let k = 1.0 / 3.0f64.sqrt();
    let a = c + (1.0 - c) * third;
    let b = (1.0 - c) * third - s * k;
    let d = (1.0 - c) * third + s * k;
    let rot = [[a, b, d], [d, a, b], [b, d, a]];
    let mut out = [[0.0; 3]; 3];
    for r in 0..3 {
        for col in 0..3 {
            out[r][col] = (0..3).map(|k| rot[r][k] * sat[k][col]).sum::<f64>() * gains[col];
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::coco::Keypoint;
    use crate::model::sample::{InstanceMask, InstrumentTruth};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn sample() -> Sample {
        let config = NetConfig::default();
        let [w, h] = config.input_size;
        let mut classes = vec![1u8; 640 * 512];
        for v in 200..300 {
            for u in 100..400 {
                classes[v * 640 + u] = 7;
            }
        }
        let kp = |x, y| Keypoint { x, y, v: 2.0 };
        Sample {
            image_id: 1,
            full_size: [640, 512],
            rgb: (0..w * h * 3).map(|i| (i % 251) as u8).collect(),
            full_rgb: (0..640 * 512 * 3).map(|i| (i % 253) as u8).collect(),
            classes,
            instruments: vec![InstrumentTruth {
                class: 7,
                bbox: [100.0, 200.0, 300.0, 100.0],
                keypoints: [
                    kp(400.0, 250.0),
                    kp(390.0, 250.0),
                    kp(380.0, 250.0),
                    kp(300.0, 250.0),
                    kp(200.0, 250.0),
                ],
                mask: InstanceMask::from_fn(640, 512, |x, y| (100..400).contains(&x) && (200..300).contains(&y)),
            }],
        }
    }

    #[test]
    fn without_augmentation_targets_follow_the_sample() {
        let config = NetConfig::default();
        let ex = augment(
            &sample(),
            &config,
            &AugmentOptions::none(),
            &mut ChaCha8Rng::seed_from_u64(1),
        );
        let [ow, oh] = config.output_size();
        // Output cell (i, j) covers full-resolution pixels [4i, 4i+4).
        assert_eq!(ex.classes[(250 / 4) * ow + 200 / 4], 7);
        assert_eq!(ex.classes[(100 / 4) * ow + 200 / 4], 1);
        // Cells near Edge (300, 250), cell (74.5, 62.0), point at it.
        let cells = ow * oh;
        let (i, j) = (70, 55);
        let cell = j * ow + i;
        assert_eq!(ex.offset_mask[6 * cells + cell], 1.0);
        let x = i as f32 + ex.offsets[6 * cells + cell] * OFFSET_UNIT_CELLS;
        let y = j as f32 + ex.offsets[7 * cells + cell] * OFFSET_UNIT_CELLS;
        assert!((x - 74.5).abs() < 1e-4 && (y - 62.0).abs() < 1e-4, "({x}, {y})");
        assert_eq!(ex.near[3 * cells + cell], 1.0);
        // Cells far from it carry no offsets.
        assert_eq!(ex.offset_mask[6 * cells + 10 * ow + 10], 0.0);
        assert_eq!(ex.near[3 * cells + 10 * ow + 10], 0.0);
        // Input equals the normalised sample.
        let expect = ((sample().rgb[0] as f32 / 255.0) - INPUT_MEAN) * INPUT_SCALE;
        assert!((ex.input[0] - expect).abs() < 1e-5);
    }

    #[test]
    fn same_seed_same_example_and_mirror_moves_keypoints() {
        let config = NetConfig::default();
        let options = AugmentOptions::training();
        let a = augment(&sample(), &config, &options, &mut ChaCha8Rng::seed_from_u64(7));
        let b = augment(&sample(), &config, &options, &mut ChaCha8Rng::seed_from_u64(7));
        assert_eq!(a.input, b.input);
        assert_eq!(a.offsets, b.offsets);
        let mirror = AugmentOptions {
            flip: 1.0,
            ..AugmentOptions::none()
        };
        let m = augment(&sample(), &config, &mirror, &mut ChaCha8Rng::seed_from_u64(1));
        let [ow, oh] = config.output_size();
        // x = 300 mirrors to 340: cell 84.5.
        let cells = ow * oh;
        let cell = 55 * ow + 90;
        assert_eq!(m.offset_mask[6 * cells + cell], 1.0);
        let x = 90.0 + m.offsets[6 * cells + cell] * OFFSET_UNIT_CELLS;
        assert!((x - 84.5).abs() < 1e-4, "{x}");
    }

    #[test]
    fn transform_inverse_undoes_forward() {
        let t = Similarity {
            centre: [160.0, 128.0],
            shift: [5.0, -7.0],
            scale: 1.2,
            cos: 0.3f64.cos(),
            sin: 0.3f64.sin(),
            mirror_width: Some(320.0),
        };
        let q = [33.0, 71.0];
        let back = t.inverse(t.forward(q));
        assert!((back[0] - q[0]).abs() < 1e-9 && (back[1] - q[1]).abs() < 1e-9);
    }
}
