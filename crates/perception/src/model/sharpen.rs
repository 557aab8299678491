//! Sharpening an instrument's mask at full resolution with the image's own colours.
//!
//! Why: the whole-image network sees the image at half resolution and answers at a quarter,
//! and its instrument cells weigh three times a tissue cell in training, so its instrument
//! mask is a blob 10-15 px wider than a thin instrument: it holds the background seen between
//! a fenestrated jaw's bars and the tissue along a hook's wire. On the 200 test images the box
//! sides away from the image edge were a median 4 px off, and a tenth of them 18 px or more
//! too far out: only half the instruments had a box of IoU 0.9 with the truth.
//!
//! How: a pixel of the blob whose colour is that of the surroundings just outside the blob is
//! surroundings; what is left of the blob is its instrument, less specks. The surroundings'
//! colour is the mean colour of a ring of pixels 3-10 px outside the blob, taken in a window
//! around the pixel so that it follows the tissue's local colour; and, since a window that
//! straddles two tissues has a mean that is neither, also the mean of each tissue's (and the
//! background's) part of that ring, by the first network's class map: a pixel close to any of
//! these means is surroundings. On the simulator's images the pixels the network added differ
//! from the local surroundings by a median of 9 (RGB, 0-255) and the instrument's own by 101 (a
//! tenth under 30). Where the rule would take most of a blob away it is in doubt, and the blob
//! stays as it was.
//!
//! Measured on those 200 images, with the ring's mean alone: box sides more than 10 px off
//! 24% -> 13%, boxes of IoU >= 0.9 50% -> 68%, box AP 0.78 -> 0.83 (LND 0.45 -> 0.60, FBF
//! 0.59 -> 0.72, PCH 0.63 -> 0.71), instrument segm AP 0.30-0.41 -> 0.53-0.70; it adds 1-2 ms
//! to a frame's decoding. The thresholds were chosen on the 100 validation images (box AP
//! 0.80 -> 0.84; within 0.004 of that for colour distances 15-30, and for a ring of 2-8 px
//! with a 31 px window or one of 4-14 px with 61 px; a 21 px window lost 0.005). The
//! per-class means (2026-12-18) took box AP on the validation images from 0.848 to 0.866 (LND
//! 0.69 -> 0.78, FBF 0.67 -> 0.70, PCH 0.68 -> 0.69; a distance of 25 gave 0.867, 15 and 30
//! 0.861 and 0.864), and on the test images from 0.852 to 0.859. Per-class means alone, without
//! the ring's, gave 0.863 on the validation images; leaving the background out of them 0.858
//! (it lost an LND beside the black image corner). Tried and not kept: growing the sharpened
//! mask back by a pixel; a second, smaller window; a distance that grows with the ring's colour
//! spread (1.5-2.5 standard deviations: 0.859-0.864).

use rayon::prelude::*;

use super::infer::{label_groups, InstrumentKeypoints};
use super::instruments::InstrumentPixels;
use super::{RgbView, CLASS_COUNT, FIRST_INSTRUMENT_CLASS};

/// How instrument masks are sharpened.
#[derive(Clone, Debug, PartialEq)]
pub struct SharpenOptions {
    /// A blob pixel this close to the local surroundings' mean colour (Euclidean, RGB 0-255)
    /// is surroundings.
    pub colour_distance: f64,
    /// The ring of surroundings: pixels farther than `ring_px.0` and at most `ring_px.1` px
    /// from the blob (the first pixels next to it are skipped: the instrument's blurred rim).
    pub ring_px: (f64, f64),
    /// Side of the square window, in pixels (odd), over which the ring's colour is averaged.
    pub window_px: usize,
    /// Ring pixels a window needs for its mean to count (fewer: the pixel stays).
    pub min_ring_pixels: u32,
    /// Pieces of the sharpened mask smaller than this share of its largest piece (or than
    /// `min_piece_px`) are specks and go.
    pub min_piece_share: f64,
    pub min_piece_px: usize,
    /// Where less than this share of the blob would be left, it stays as it was.
    pub min_kept_share: f64,
}

impl Default for SharpenOptions {
    fn default() -> Self {
        Self {
            colour_distance: 20.0,
            ring_px: (3.0, 10.0),
            window_px: 41,
            min_ring_pixels: 8,
            min_piece_share: 0.05,
            min_piece_px: 20,
            min_kept_share: 0.2,
        }
    }
}

/// Sharpens the mask of every instrument and recomputes its area and box (each instrument's
/// ring leaves out the pixels of the others). `classes` is the first network's class per
/// pixel ([`super::TissueMasks::classes`]), row after row like the image.
pub fn sharpen_instrument_masks(
    image: RgbView<'_>,
    classes: &[u8],
    instruments: &mut [InstrumentKeypoints],
    options: &SharpenOptions,
) {
    sharpen_instrument_masks_where(image, classes, instruments, |_| true, options);
}

/// [`sharpen_instrument_masks`] for the instruments `i` for which `wanted(i)` holds (the
/// others, unchanged, still leave their pixels out of the rings).
pub fn sharpen_instrument_masks_where(
    image: RgbView<'_>,
    classes: &[u8],
    instruments: &mut [InstrumentKeypoints],
    wanted: impl Fn(usize) -> bool + Sync,
    options: &SharpenOptions,
) {
    assert_eq!(classes.len(), image.width() * image.height(), "one class per pixel");
    let sharpened: Vec<Option<InstrumentPixels>> = (0..instruments.len())
        .into_par_iter()
        .map(|i| {
            if wanted(i) {
                sharpen_one(image, classes, instruments, i, options)
            } else {
                None
            }
        })
        .collect();
    for (inst, sharp) in instruments.iter_mut().zip(sharpened) {
        let Some(sharp) = sharp else { continue };
        inst.mask = sharp.mask;
        inst.area = sharp.area;
        inst.bbox = sharp.bbox;
    }
}

/// A window of the image: columns `u0..u0 + w`, rows `v0..v0 + h`.
#[derive(Clone, Copy, Debug)]
struct Window {
    u0: usize,
    v0: usize,
    w: usize,
    h: usize,
}

/// The sharpened mask of instrument `index`, `None` where it stays as it is.
fn sharpen_one(
    image: RgbView<'_>,
    classes: &[u8],
    instruments: &[InstrumentKeypoints],
    index: usize,
    options: &SharpenOptions,
) -> Option<InstrumentPixels> {
    let (width, height) = image.size();
    let blob = &instruments[index].mask;
    let [x, y, bw, bh] = instruments[index].bbox;
    if blob.len() != width * height || bw <= 0.0 || bh <= 0.0 {
        return None;
    }
    let half = options.window_px / 2;
    // The ring lies within `ring_px.1` of the blob, itself within its box.
    let margin = options.ring_px.1.ceil() as usize + 1;
    let (u0, v0) = ((x as usize).saturating_sub(margin), (y as usize).saturating_sub(margin));
    let (u1, v1) = (
        ((x + bw).ceil() as usize + margin).min(width),
        ((y + bh).ceil() as usize + margin).min(height),
    );
    let win = Window {
        u0,
        v0,
        w: u1.saturating_sub(u0),
        h: v1.saturating_sub(v0),
    };
    if win.w == 0 || win.h == 0 {
        return None;
    }
    let at = |u: usize, v: usize| (win.v0 + v) * width + win.u0 + u;
    // The window's pixels in row order, with their columns and rows.
    let pixels = || (0..win.h).flat_map(move |v| (0..win.w).map(move |u| (u, v)));
    let inside: Vec<bool> = pixels().map(|(u, v)| blob[at(u, v)]).collect();
    let blob_pixels = inside.iter().filter(|&&b| b).count();
    if blob_pixels == 0 {
        return None;
    }
    let others = |u: usize, v: usize| {
        instruments.len() > 1 && {
            let p = at(u, v);
            instruments
                .iter()
                .enumerate()
                .any(|(j, other)| j != index && other.mask.get(p).copied().unwrap_or(false))
        }
    };
    // Distances in fifths of a pixel (see `chamfer_distance`).
    let fifths = |px: f64| (px * 5.0).round().clamp(0.0, 60_000.0) as u16;
    let (near, far) = (fifths(options.ring_px.0), fifths(options.ring_px.1));
    let distance = chamfer_distance(&inside, win.w, win.h, far + 1);
    let ring: Vec<bool> = pixels()
        .zip(&distance)
        .map(|((u, v), &d)| d > near && d <= far && !others(u, v))
        .collect();

    // Two kinds of surroundings colour, each a mean over the ring's pixels in a window around
    // the pixel: of all of them (slot 0), and of those of each class the first network gave
    // them (a tissue, or none; slots from 1). A window that straddles two tissues has a mean
    // colour that is neither, and the tissue left in the blob there would not pass for
    // surroundings by the first alone.
    let mut slot_of = [usize::MAX; CLASS_COUNT];
    let mut slots = 1;
    let ring_slot: Vec<usize> = pixels()
        .zip(&ring)
        .map(|((u, v), &r)| {
            if !r {
                return usize::MAX;
            }
            let c = classes[at(u, v)] as usize;
            if c >= FIRST_INSTRUMENT_CLASS {
                return 0;
            }
            if slot_of[c] == usize::MAX {
                slot_of[c] = slots;
                slots += 1;
            }
            slot_of[c]
        })
        .collect();
    // Integral images of each slot's colour sums and count: any window's mean in four reads.
    let stride = win.w + 1;
    let plane = stride * (win.h + 1);
    let mut integral = vec![[0u32; 4]; slots * plane];
    let mut rows = vec![[0u32; 4]; slots];
    for v in 0..win.h {
        rows.fill([0; 4]);
        for u in 0..win.w {
            let slot = ring_slot[v * win.w + u];
            if slot != usize::MAX {
                let p = at(u, v) * 3;
                for s in std::iter::once(0).chain((slot != 0).then_some(slot)) {
                    let row = &mut rows[s];
                    for (sum, &value) in row.iter_mut().zip(&image.data()[p..p + 3]) {
                        *sum += value as u32;
                    }
                    row[3] += 1;
                }
            }
            for (slot, row) in rows.iter().enumerate() {
                let at_slot = slot * plane;
                let above = integral[at_slot + v * stride + u + 1];
                integral[at_slot + (v + 1) * stride + u + 1] = std::array::from_fn(|c| above[c] + row[c]);
            }
        }
    }
    let box_sum = |slot: usize, u: usize, v: usize| {
        let (a0, b0) = (u.saturating_sub(half), v.saturating_sub(half));
        let (a1, b1) = ((u + half + 1).min(win.w), (v + half + 1).min(win.h));
        let corner = |a: usize, b: usize| integral[slot * plane + b * stride + a];
        let (p, q, r, s) = (corner(a1, b1), corner(a0, b1), corner(a1, b0), corner(a0, b0));
        std::array::from_fn::<u32, 4, _>(|c| p[c] + s[c] - q[c] - r[c])
    };
    let limit = options.colour_distance * options.colour_distance;
    let kept: Vec<bool> = pixels()
        .zip(&inside)
        .map(|((u, v), &inside)| {
            if !inside {
                return false;
            }
            let p = at(u, v) * 3;
            // Surroundings: the colour of the ring around it, or of one class's part of it.
            !(0..slots).any(|slot| {
                let sum = box_sum(slot, u, v);
                sum[3] >= options.min_ring_pixels && {
                    let d2: f64 = (0..3)
                        .map(|c| (image.data()[p + c] as f64 - sum[c] as f64 / sum[3] as f64).powi(2))
                        .sum();
                    d2 < limit
                }
            })
        })
        .collect();
    let kept = without_specks(&kept, win.w, win.h, options);
    let kept_pixels = kept.iter().filter(|&&b| b).count();
    if kept_pixels == 0 || (kept_pixels as f64) < options.min_kept_share * blob_pixels as f64 {
        return None;
    }
    let mut mask = blob.clone();
    let (mut x0, mut y0, mut x1, mut y1) = (usize::MAX, usize::MAX, 0, 0);
    for ((u, v), &keep) in pixels().zip(&kept) {
        mask[at(u, v)] = keep;
        if keep {
            (x0, y0) = (x0.min(win.u0 + u), y0.min(win.v0 + v));
            (x1, y1) = (x1.max(win.u0 + u + 1), y1.max(win.v0 + v + 1));
        }
    }
    // The window holds the whole blob, so the kept pixels are all of the mask.
    let bbox = [x0 as f64, y0 as f64, (x1 - x0) as f64, (y1 - y0) as f64];
    Some(InstrumentPixels {
        mask,
        area: kept_pixels,
        bbox,
    })
}

/// Distance of every pixel from the nearest pixel of `inside` (0 inside), in fifths of a
/// pixel, by the two-pass chamfer transform with steps 5 and 7 (five times the Euclidean
/// distance along the axes, within 1% of it along the diagonals, up to 8% more between),
/// capped at `cap`.
fn chamfer_distance(inside: &[bool], w: usize, h: usize, cap: u16) -> Vec<u16> {
    const STRAIGHT: u16 = 5;
    const DIAGONAL: u16 = 7;
    let mut d: Vec<u16> = inside.iter().map(|&b| if b { 0 } else { cap }).collect();
    for v in 0..h {
        for u in 0..w {
            let k = v * w + u;
            let mut best = d[k];
            if u > 0 {
                best = best.min(d[k - 1] + STRAIGHT);
            }
            if v > 0 {
                best = best.min(d[k - w] + STRAIGHT);
                if u > 0 {
                    best = best.min(d[k - w - 1] + DIAGONAL);
                }
                if u + 1 < w {
                    best = best.min(d[k - w + 1] + DIAGONAL);
                }
            }
            d[k] = best.min(cap);
        }
    }
    for v in (0..h).rev() {
        for u in (0..w).rev() {
            let k = v * w + u;
            let mut best = d[k];
            if u + 1 < w {
                best = best.min(d[k + 1] + STRAIGHT);
            }
            if v + 1 < h {
                best = best.min(d[k + w] + STRAIGHT);
                if u + 1 < w {
                    best = best.min(d[k + w + 1] + DIAGONAL);
                }
                if u > 0 {
                    best = best.min(d[k + w - 1] + DIAGONAL);
                }
            }
            d[k] = best.min(cap);
        }
    }
    d
}

/// `mask` without its 8-connected pieces smaller than `min_piece_px` or than
/// `min_piece_share` of the largest.
fn without_specks(mask: &[bool], w: usize, h: usize, options: &SharpenOptions) -> Vec<bool> {
    let cells: Vec<u8> = mask.iter().map(|&m| m as u8).collect();
    let label = label_groups(&cells, w, h, |c| c == 1);
    let mut sizes = vec![0usize; label.iter().copied().max().unwrap_or(0) as usize + 1];
    for &l in &label {
        sizes[l as usize] += 1;
    }
    let largest = sizes[1..].iter().copied().max().unwrap_or(0) as f64;
    let floor = (largest * options.min_piece_share).max(options.min_piece_px as f64);
    label
        .iter()
        .map(|&l| l != 0 && sizes[l as usize] as f64 >= floor)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::coco::Keypoint;

    const W: usize = 160;
    const H: usize = 120;

    /// A reddish tissue with a gentle gradient and a fine texture (so the surroundings are
    /// not one flat colour), and a grey bar: columns 60..70, rows 20..100.
    fn tissue_with_a_bar() -> Vec<u8> {
        let mut data = vec![0u8; W * H * 3];
        for v in 0..H {
            for u in 0..W {
                let texture = ((u * 7 + v * 13) % 9) as u8;
                let px = if (60..70).contains(&u) && (20..100).contains(&v) {
                    [128, 128, 132]
                } else {
                    [170 + (u / 8) as u8 + texture, 80 + texture, 70 + (v / 8) as u8]
                };
                data[(v * W + u) * 3..][..3].copy_from_slice(&px);
            }
        }
        data
    }

    /// The first network's class map of a scene of one tissue (pig liver).
    fn liver_everywhere() -> Vec<u8> {
        vec![3; W * H]
    }

    fn instrument(mask: Vec<bool>) -> InstrumentKeypoints {
        let (mut x0, mut y0, mut x1, mut y1, mut n) = (W, H, 0, 0, 0);
        for (k, _) in mask.iter().enumerate().filter(|(_, &m)| m) {
            let (u, v) = (k % W, k / W);
            (x0, y0, x1, y1) = (x0.min(u), y0.min(v), x1.max(u + 1), y1.max(v + 1));
            n += 1;
        }
        InstrumentKeypoints {
            class: 7,
            name: "PCH",
            score: 0.9,
            instrument_probability: 0.9,
            class_probabilities: [0.0, 0.0, 1.0],
            presence: 0.9,
            area: n,
            bbox: [x0 as f64, y0 as f64, (x1 - x0) as f64, (y1 - y0) as f64],
            mask,
            keypoints: [Keypoint { x: 0.0, y: 0.0, v: 0.0 }; 5],
        }
    }

    /// Checks a mask against the expected one, telling the box and area where they differ.
    fn assert_mask(inst: &InstrumentKeypoints, expected: &[bool]) {
        let wrong = inst.mask.iter().zip(expected).filter(|(a, b)| a != b).count();
        assert!(
            wrong == 0,
            "{wrong} pixels differ; box {:?}, area {}",
            inst.bbox,
            inst.area
        );
    }

    /// The rectangle `[u0, u1) x [v0, v1)` as a mask.
    fn rectangle(u0: usize, u1: usize, v0: usize, v1: usize) -> Vec<bool> {
        (0..W * H)
            .map(|k| (u0..u1).contains(&(k % W)) && (v0..v1).contains(&(k / W)))
            .collect()
    }

    #[test]
    fn a_blob_around_a_thin_instrument_shrinks_to_it() {
        let data = tissue_with_a_bar();
        let image = RgbView::new(W, H, &data).unwrap();
        // The first network's blob: the bar and 12 px of tissue around it on every side.
        let mut instruments = vec![instrument(rectangle(48, 82, 8, 112))];
        sharpen_instrument_masks(image, &liver_everywhere(), &mut instruments, &SharpenOptions::default());
        assert_eq!(instruments[0].bbox, [60.0, 20.0, 10.0, 80.0]);
        assert_eq!(instruments[0].area, 800);
        assert_mask(&instruments[0], &rectangle(60, 70, 20, 100));
    }

    #[test]
    fn the_surroundings_seen_through_an_instrument_are_not_instrument() {
        // A fenestrated jaw: the bar with a window in it that shows the tissue.
        let mut data = tissue_with_a_bar();
        let tissue = [175, 82, 74];
        for v in 40..80 {
            for u in 63..67 {
                data[(v * W + u) * 3..][..3].copy_from_slice(&tissue);
            }
        }
        let image = RgbView::new(W, H, &data).unwrap();
        let mut instruments = vec![instrument(rectangle(52, 78, 12, 108))];
        sharpen_instrument_masks(image, &liver_everywhere(), &mut instruments, &SharpenOptions::default());
        let window = rectangle(63, 67, 40, 80);
        let bar = rectangle(60, 70, 20, 100);
        let expected: Vec<bool> = bar.iter().zip(&window).map(|(&b, &w)| b && !w).collect();
        assert_mask(&instruments[0], &expected);
        assert_eq!(instruments[0].bbox, [60.0, 20.0, 10.0, 80.0]);
    }

    #[test]
    fn a_blob_across_two_tissues_shrinks_to_the_instrument_on_their_border() {
        // Red liver left of column 65, pale skin right of it, the grey bar on the border: the
        // ring's mean colour, half red and half pale, is neither tissue's, and only each
        // class's own mean tells the tissue left in the blob for surroundings.
        let mut data = tissue_with_a_bar();
        let mut classes = liver_everywhere();
        for v in 0..H {
            for u in 65..W {
                classes[v * W + u] = 2;
                let bar = (60..70).contains(&u) && (20..100).contains(&v);
                if !bar {
                    let texture = ((u * 7 + v * 13) % 9) as u8;
                    data[(v * W + u) * 3..][..3].copy_from_slice(&[225 + texture, 205 + texture, 180]);
                }
            }
        }
        let image = RgbView::new(W, H, &data).unwrap();
        let mut instruments = vec![instrument(rectangle(48, 82, 8, 112))];
        sharpen_instrument_masks(image, &classes, &mut instruments, &SharpenOptions::default());
        assert_eq!(instruments[0].bbox, [60.0, 20.0, 10.0, 80.0]);
        assert_mask(&instruments[0], &rectangle(60, 70, 20, 100));
    }

    #[test]
    fn a_blob_that_looks_like_its_surroundings_is_left_as_it_is() {
        // Plain tissue, no instrument: the rule would take all of the blob, so it is in doubt.
        let data: Vec<u8> = (0..W * H).flat_map(|_| [170u8, 80, 70]).collect();
        let image = RgbView::new(W, H, &data).unwrap();
        let blob = instrument(rectangle(40, 80, 30, 70));
        let mut instruments = vec![blob.clone()];
        sharpen_instrument_masks(image, &liver_everywhere(), &mut instruments, &SharpenOptions::default());
        assert_eq!(instruments[0], blob);
    }

    #[test]
    fn another_instrument_next_to_the_blob_is_not_taken_for_its_surroundings() {
        // A second grey bar, columns 80..90, right of the first, in a blob of its own that
        // reaches into the first blob's ring. Counted in that ring, its grey would pull the
        // ring's mean colour away from the tissue's, and the tissue left in the first blob
        // would no longer pass for surroundings.
        let mut data = tissue_with_a_bar();
        for v in 20..100 {
            for u in 80..90 {
                data[(v * W + u) * 3..][..3].copy_from_slice(&[128, 128, 132]);
            }
        }
        let image = RgbView::new(W, H, &data).unwrap();
        let mut instruments = vec![
            instrument(rectangle(50, 72, 10, 110)),
            instrument(rectangle(78, 100, 10, 110)),
        ];
        sharpen_instrument_masks(image, &liver_everywhere(), &mut instruments, &SharpenOptions::default());
        assert_mask(&instruments[0], &rectangle(60, 70, 20, 100));
        assert_mask(&instruments[1], &rectangle(80, 90, 20, 100));
    }

    #[test]
    fn chamfer_distances_are_near_euclidean_and_capped() {
        let (w, h) = (21, 21);
        let mut inside = vec![false; w * h];
        inside[10 * w + 10] = true;
        let d = chamfer_distance(&inside, w, h, 40);
        assert_eq!(d[10 * w + 10], 0);
        assert_eq!(d[10 * w + 15], 25, "5 px along a row");
        assert_eq!(d[13 * w + 13], 21, "3 diagonal steps: 4.24 px, 21/5 = 4.2");
        assert_eq!(d[12 * w + 14], 24, "(4, 2) away: 4.47 px, 24/5 = 4.8");
        assert_eq!(d[0], 40, "capped");
    }

    #[test]
    fn specks_go_and_large_pieces_stay() {
        let (w, h) = (30, 10);
        let mut mask = vec![false; w * h];
        for v in 0..10 {
            for u in 0..20 {
                mask[v * w + u] = true; // 200 px
            }
        }
        for v in 0..3 {
            for u in 25..28 {
                mask[v * w + u] = true; // 9 px: a speck
            }
        }
        let kept = without_specks(&mask, w, h, &SharpenOptions::default());
        assert_eq!(kept.iter().filter(|&&b| b).count(), 200);
        assert!(!kept[26]);
    }
}
