//! Run-length encoded binary masks, laid out as COCO (and pycocotools) lay them out.
//!
//! A mask of `height x width` pixels is read in column-major order (pixel `(x, y)` has index
//! `x * height + y`); `counts` alternates runs of 0s and 1s and always starts with a run of 0s,
//! which may be empty. The compressed string form is pycocotools' LEB128-like text encoding, in
//! which every count after the third is stored as the difference to the count two places back.

use crate::error::{PerceptionError, Result};

/// A binary mask as run lengths.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Rle {
    /// Mask height in pixels (rows).
    pub height: u32,
    /// Mask width in pixels (columns).
    pub width: u32,
    /// Alternating run lengths, 0s first; they add up to `height * width`.
    pub counts: Vec<u32>,
}

/// Largest mask this crate accepts: pycocotools keeps pixel indices in 32 bits.
pub const MAX_PIXELS: u64 = u32::MAX as u64;

fn check_size(height: u32, width: u32) -> Result<u64> {
    let pixels = height as u64 * width as u64;
    if pixels > MAX_PIXELS {
        return Err(PerceptionError::InvalidRle(format!(
            "mask {height}x{width} has more than {MAX_PIXELS} pixels"
        )));
    }
    Ok(pixels)
}

impl Rle {
    /// Builds an RLE from run lengths, checking that they cover the mask exactly.
    pub fn new(height: u32, width: u32, counts: Vec<u32>) -> Result<Self> {
        let pixels = check_size(height, width)?;
        let total: u64 = counts.iter().map(|&c| c as u64).sum();
        if total != pixels {
            return Err(PerceptionError::InvalidRle(format!(
                "run lengths add up to {total}, but a {height}x{width} mask has {pixels} pixels"
            )));
        }
        Ok(Self { height, width, counts })
    }

    /// The all-background mask.
    pub fn empty(height: u32, width: u32) -> Result<Self> {
        let pixels = check_size(height, width)?;
        Ok(Self {
            height,
            width,
            counts: vec![pixels as u32],
        })
    }

    /// Encodes a column-major mask (`mask[x * height + y]`).
    pub fn from_mask(height: u32, width: u32, mask: &[bool]) -> Result<Self> {
        let pixels = check_size(height, width)?;
        if mask.len() as u64 != pixels {
            return Err(PerceptionError::InvalidRle(format!(
                "mask has {} pixels, expected {height}x{width}",
                mask.len()
            )));
        }
        let mut counts = Vec::new();
        let mut value = false;
        let mut run = 0u32;
        for &m in mask {
            if m != value {
                counts.push(run);
                run = 0;
                value = m;
            }
            run += 1;
        }
        counts.push(run);
        Ok(Self { height, width, counts })
    }

    /// Decodes into a column-major mask (`mask[x * height + y]`).
    pub fn to_mask(&self) -> Vec<bool> {
        let mut mask = Vec::with_capacity(self.height as usize * self.width as usize);
        for (i, &c) in self.counts.iter().enumerate() {
            mask.extend(std::iter::repeat_n(i % 2 == 1, c as usize));
        }
        mask
    }

    /// Number of foreground pixels.
    pub fn area(&self) -> u64 {
        self.counts.iter().skip(1).step_by(2).map(|&c| c as u64).sum()
    }

    /// Tight bounding box `[x, y, w, h]` of the foreground, `[0, 0, 0, 0]` when empty.
    ///
    /// Follows pycocotools' `rleToBbox`: a run of 1s that wraps from one column into the next
    /// spans the full height.
    pub fn bbox(&self) -> [f64; 4] {
        let h = self.height as u64;
        let m = (self.counts.len() / 2) * 2;
        if m == 0 || h == 0 {
            return [0.0; 4];
        }
        let (mut xs, mut ys) = (self.width as u64, h);
        let (mut xe, mut ye) = (0u64, 0u64);
        let mut cc = 0u64;
        let mut xp = 0u64;
        for (j, &c) in self.counts[..m].iter().enumerate() {
            cc += c as u64;
            let t = cc.saturating_sub((j % 2) as u64);
            let y = t % h;
            let x = (t - y) / h;
            if j % 2 == 0 {
                xp = x;
            } else if xp < x {
                ys = 0;
                ye = h - 1;
            }
            xs = xs.min(x);
            xe = xe.max(x);
            ys = ys.min(y);
            ye = ye.max(y);
        }
        [
            xs as f64,
            ys as f64,
            (xe as f64) - (xs as f64) + 1.0,
            (ye as f64) - (ys as f64) + 1.0,
        ]
    }

    /// pycocotools' compressed string form of `counts`.
    pub fn to_compressed(&self) -> String {
        let mut s = String::new();
        for (i, &c) in self.counts.iter().enumerate() {
            let mut x = c as i64;
            if i > 2 {
                x -= self.counts[i - 2] as i64;
            }
            loop {
                let mut byte = (x & 0x1f) as u8;
                x >>= 5;
                let more = if byte & 0x10 != 0 { x != -1 } else { x != 0 };
                if more {
                    byte |= 0x20;
                }
                s.push((byte + 48) as char);
                if !more {
                    break;
                }
            }
        }
        s
    }

    /// Parses pycocotools' compressed string form.
    pub fn from_compressed(height: u32, width: u32, text: &str) -> Result<Self> {
        let bytes = text.as_bytes();
        let mut counts: Vec<u32> = Vec::new();
        let mut p = 0;
        while p < bytes.len() {
            let mut x: i64 = 0;
            let mut k = 0u32;
            loop {
                let Some(&b) = bytes.get(p) else {
                    return Err(PerceptionError::InvalidRle(format!(
                        "counts string ends inside a number at character {p}"
                    )));
                };
                if !(48..48 + 64).contains(&b) {
                    return Err(PerceptionError::InvalidRle(format!(
                        "character {:?} at position {p} is not in the RLE alphabet '0'..'o'",
                        b as char
                    )));
                }
                if k >= 12 {
                    return Err(PerceptionError::InvalidRle(format!(
                        "number at character {p} is too long"
                    )));
                }
                let c = (b - 48) as i64;
                x |= (c & 0x1f) << (5 * k);
                p += 1;
                k += 1;
                if c & 0x20 == 0 {
                    if c & 0x10 != 0 {
                        x |= -1i64 << (5 * k);
                    }
                    break;
                }
            }
            if counts.len() > 2 {
                x += counts[counts.len() - 2] as i64;
            }
            let count = u32::try_from(x).map_err(|_| {
                PerceptionError::InvalidRle(format!("run {} decodes to {x}, outside 0..=4294967295", counts.len()))
            })?;
            counts.push(count);
        }
        Self::new(height, width, counts)
    }

    /// Union (`intersect == false`) or intersection of masks of one size.
    pub fn merge(masks: &[Rle], intersect: bool) -> Result<Rle> {
        let Some(first) = masks.first() else {
            return Err(PerceptionError::InvalidRle("merge of no masks".into()));
        };
        let mut acc = first.clone();
        for m in &masks[1..] {
            if (m.height, m.width) != (acc.height, acc.width) {
                return Err(PerceptionError::InvalidRle(format!(
                    "cannot merge a {}x{} mask with a {}x{} mask",
                    m.height, m.width, acc.height, acc.width
                )));
            }
            let mut counts = Vec::new();
            let mut value = false;
            let mut run = 0u32;
            for_each_overlap(&acc, m, |len, a, b| {
                let v = if intersect { a && b } else { a || b };
                if v != value {
                    counts.push(run);
                    run = 0;
                    value = v;
                }
                run += len;
            });
            counts.push(run);
            acc = Rle {
                height: acc.height,
                width: acc.width,
                counts,
            };
        }
        Ok(acc)
    }
}

/// Walks two masks of equal size run by run, calling `f(length, in_a, in_b)` for every stretch
/// of pixels on which neither mask changes value.
fn for_each_overlap(a: &Rle, b: &Rle, mut f: impl FnMut(u32, bool, bool)) {
    let (ca, cb) = (&a.counts, &b.counts);
    let (mut ia, mut ib) = (0usize, 0usize);
    let mut ra = ca.first().copied().unwrap_or(0);
    let mut rb = cb.first().copied().unwrap_or(0);
    loop {
        // Step over exhausted (or empty) runs; each step flips the value.
        while ra == 0 && ia + 1 < ca.len() {
            ia += 1;
            ra = ca[ia];
        }
        while rb == 0 && ib + 1 < cb.len() {
            ib += 1;
            rb = cb[ib];
        }
        if ra == 0 || rb == 0 {
            break;
        }
        let c = ra.min(rb);
        f(c, ia % 2 == 1, ib % 2 == 1);
        ra -= c;
        rb -= c;
    }
}

/// IoU of two boxes `[x, y, w, h]`; with `gt_is_crowd` the union is the detection's area alone,
/// as COCO scores detections against crowd regions.
pub fn bbox_iou(dt: &[f64; 4], gt: &[f64; 4], gt_is_crowd: bool) -> f64 {
    let w = (dt[0] + dt[2]).min(gt[0] + gt[2]) - dt[0].max(gt[0]);
    if w <= 0.0 {
        return 0.0;
    }
    let h = (dt[1] + dt[3]).min(gt[1] + gt[3]) - dt[1].max(gt[1]);
    if h <= 0.0 {
        return 0.0;
    }
    let inter = w * h;
    let dt_area = dt[2] * dt[3];
    let union = if gt_is_crowd {
        dt_area
    } else {
        dt_area + gt[2] * gt[3] - inter
    };
    inter / union
}

/// A mask with its bounding box cached, because IoU checks boxes before walking runs.
#[derive(Clone, Debug)]
pub struct BoxedRle {
    /// The mask.
    pub rle: Rle,
    /// `rle.bbox()`.
    pub bbox: [f64; 4],
    /// `rle.area()`.
    pub area: u64,
}

impl From<Rle> for BoxedRle {
    fn from(rle: Rle) -> Self {
        let bbox = rle.bbox();
        let area = rle.area();
        Self { rle, bbox, area }
    }
}

/// Mask IoU as pycocotools' `rleIou`: 0 when the boxes do not overlap, intersection over the
/// detection's area against a crowd region, -1 when the masks differ in size.
pub fn mask_iou(dt: &BoxedRle, gt: &BoxedRle, gt_is_crowd: bool) -> f64 {
    if bbox_iou(&dt.bbox, &gt.bbox, gt_is_crowd) <= 0.0 {
        return 0.0;
    }
    if (dt.rle.height, dt.rle.width) != (gt.rle.height, gt.rle.width) {
        return -1.0;
    }
    let (mut inter, mut union) = (0u64, 0u64);
    for_each_overlap(&dt.rle, &gt.rle, |len, a, b| {
        if a || b {
            union += len as u64;
            if a && b {
                inter += len as u64;
            }
        }
    });
    if inter == 0 {
        return 0.0;
    }
    if gt_is_crowd {
        union = dt.area;
    }
    inter as f64 / union as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mask(h: u32, w: u32, on: &[(u32, u32)]) -> Vec<bool> {
        let mut m = vec![false; (h * w) as usize];
        for &(x, y) in on {
            m[(x * h + y) as usize] = true;
        }
        m
    }

    #[test]
    fn encode_is_column_major_and_starts_with_zeros() {
        let r = Rle::from_mask(3, 2, &mask(3, 2, &[(0, 0), (1, 2)])).unwrap();
        assert_eq!(r.counts, vec![0, 1, 4, 1]);
        assert_eq!(r.area(), 2);
        assert_eq!(r.to_mask(), mask(3, 2, &[(0, 0), (1, 2)]));
        assert_eq!(r.bbox(), [0.0, 0.0, 2.0, 3.0]);
    }

    #[test]
    fn compressed_round_trip_including_negative_deltas() {
        let r = Rle::new(100, 50, vec![7, 300, 2, 10, 4000, 681]).unwrap();
        let s = r.to_compressed();
        assert_eq!(Rle::from_compressed(100, 50, &s).unwrap(), r);
    }

    #[test]
    fn compressed_string_matches_pycocotools() {
        // pycocotools: encode(asfortranarray(ones((4,4),uint8)))['counts'] == b"0`0"
        let r = Rle::new(4, 4, vec![0, 16]).unwrap();
        assert_eq!(r.to_compressed(), "0`0");
    }

    #[test]
    fn bad_strings_are_rejected() {
        assert!(Rle::from_compressed(4, 4, "0@0~").is_err());
        assert!(Rle::from_compressed(4, 4, "0P").is_err()); // ends inside a number
        assert!(Rle::from_compressed(4, 4, "05").is_err()); // wrong total
    }

    #[test]
    fn crowd_iou_divides_by_detection_area() {
        let gt: BoxedRle = Rle::from_mask(2, 2, &[true, true, true, true]).unwrap().into();
        let dt: BoxedRle = Rle::from_mask(2, 2, &[true, false, false, false]).unwrap().into();
        assert_eq!(mask_iou(&dt, &gt, false), 0.25);
        assert_eq!(mask_iou(&dt, &gt, true), 1.0);
    }

    /// Random blocky masks from a fixed seed (xorshift), so failures reproduce.
    fn random_masks(seed: u64, n: usize) -> Vec<(u32, u32, Vec<bool>)> {
        let mut state = seed;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        (0..n)
            .map(|_| {
                let (h, w) = (1 + (next() % 12) as u32, 1 + (next() % 12) as u32);
                let density = next() % 4;
                let mask = (0..h * w).map(|_| next() % 4 < density).collect();
                (h, w, mask)
            })
            .collect()
    }

    fn mask_bbox(h: u32, w: u32, m: &[bool]) -> [f64; 4] {
        let on: Vec<(u32, u32)> = (0..w)
            .flat_map(|x| (0..h).map(move |y| (x, y)))
            .filter(|&(x, y)| m[(x * h + y) as usize])
            .collect();
        if on.is_empty() {
            return [0.0; 4];
        }
        let (x0, x1) = (
            on.iter().map(|p| p.0).min().unwrap(),
            on.iter().map(|p| p.0).max().unwrap(),
        );
        let (y0, y1) = (
            on.iter().map(|p| p.1).min().unwrap(),
            on.iter().map(|p| p.1).max().unwrap(),
        );
        // pycocotools widens to the full height when one run of 1s spans two columns.
        let wraps = (1..on.len()).any(|i| {
            let (a, b) = (on[i - 1], on[i]);
            b.0 == a.0 + 1 && a.1 == h - 1 && b.1 == 0
        });
        let (y0, y1) = if wraps { (0, h - 1) } else { (y0, y1) };
        [x0 as f64, y0 as f64, (x1 - x0 + 1) as f64, (y1 - y0 + 1) as f64]
    }

    #[test]
    fn random_masks_round_trip_and_agree_with_pixel_counting() {
        let masks = random_masks(0x5eed, 400);
        for pair in masks.windows(2) {
            let (h, w, m) = &pair[0];
            let r = Rle::from_mask(*h, *w, m).unwrap();
            assert_eq!(&r.to_mask(), m);
            assert_eq!(Rle::from_compressed(*h, *w, &r.to_compressed()).unwrap(), r);
            assert_eq!(r.area(), m.iter().filter(|&&b| b).count() as u64);
            assert_eq!(r.bbox(), mask_bbox(*h, *w, m), "{h}x{w} {:?}", r.counts);
            // Same-size partner: a shifted copy, to compare IoU and merges with pixel maths.
            let other: Vec<bool> = m.iter().cycle().skip(3).take(m.len()).copied().collect();
            let o = Rle::from_mask(*h, *w, &other).unwrap();
            let inter = m.iter().zip(&other).filter(|(a, b)| **a && **b).count();
            let union = m.iter().zip(&other).filter(|(a, b)| **a || **b).count();
            let u = Rle::merge(&[r.clone(), o.clone()], false).unwrap();
            let i = Rle::merge(&[r.clone(), o.clone()], true).unwrap();
            assert_eq!(u.area() as usize, union);
            assert_eq!(i.area() as usize, inter);
            let (a, b): (BoxedRle, BoxedRle) = (r.into(), o.into());
            let want = if inter == 0 { 0.0 } else { inter as f64 / union as f64 };
            assert_eq!(mask_iou(&a, &b, false), want);
            let crowd = if inter == 0 { 0.0 } else { inter as f64 / a.area as f64 };
            assert_eq!(mask_iou(&a, &b, true), crowd);
        }
    }

    #[test]
    fn merge_unions_and_intersects() {
        let a = Rle::from_mask(2, 2, &[true, true, false, false]).unwrap();
        let b = Rle::from_mask(2, 2, &[false, true, true, false]).unwrap();
        let u = Rle::merge(&[a.clone(), b.clone()], false).unwrap();
        assert_eq!(u.to_mask(), vec![true, true, true, false]);
        let i = Rle::merge(&[a, b], true).unwrap();
        assert_eq!(i.to_mask(), vec![false, true, false, false]);
    }
}
