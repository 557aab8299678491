//! Census transform and its Hamming matching cost.
//!
//! Census compares each neighbour with the window centre and keeps only the order, so the cost
//! is unaffected by the gain and offset differences between the two endoscope cameras.

use crate::sgm::Kernel;
use crate::simd::dispatch;
use imaging::GrayImage;
use rayon::prelude::*;

/// Census window width (odd); 9x7 gives 62 comparison bits, which fit one `u64`.
pub const CENSUS_WIDTH: usize = 9;
/// Census window height (odd).
pub const CENSUS_HEIGHT: usize = 7;
/// Largest possible Hamming distance between two census codes.
pub const MAX_CENSUS_COST: u8 = (CENSUS_WIDTH * CENSUS_HEIGHT - 1) as u8;

/// 9x7 census codes, one `u64` per pixel; bit set where the neighbour is darker than the
/// centre. Borders replicate the edge pixels.
pub fn census_transform(img: &GrayImage) -> Vec<u64> {
    census_transform_with(img, Kernel::Auto)
}

/// [`census_transform`] with a chosen instruction set (identical results).
pub fn census_transform_with(img: &GrayImage, kernel: Kernel) -> Vec<u64> {
    let mut out = Vec::new();
    census_transform_into(img, kernel, &mut out, &mut Vec::new());
    out
}

/// [`census_transform_with`] into caller-owned buffers (`out` gets `w * h` codes, `padded` is
/// scratch), so a video stream does not allocate per frame.
pub(crate) fn census_transform_into(img: &GrayImage, kernel: Kernel, out: &mut Vec<u64>, padded: &mut Vec<u8>) {
    census_transform_smoothed_into(img, kernel, false, out, padded, &mut Vec::new());
}

/// [`census_transform_into`], optionally on the image smoothed first ([`smooth_within_range`]):
/// on flat, noisy tissue a single pixel's sensor noise flips many of its census bits, and a 3x3
/// binomial cuts the noise to 0.375 of its standard deviation (see
/// [`crate::SgmParams::census_smoothing`]). `scratch` holds a copy of the padded image.
pub(crate) fn census_transform_smoothed_into(
    img: &GrayImage,
    kernel: Kernel,
    smooth: bool,
    out: &mut Vec<u64>,
    padded: &mut Vec<u8>,
    scratch: &mut Vec<u8>,
) {
    let (w, h) = img.size();
    // Every code is fully overwritten below, so no zeroing is needed beyond first growth.
    out.resize(w * h, 0);
    if w == 0 || h == 0 {
        return;
    }
    let (rx, ry) = (CENSUS_WIDTH / 2, CENSUS_HEIGHT / 2);
    // Pad once so the inner loop has no clamping.
    let pw = w + 2 * rx;
    let ph = h + 2 * ry;
    padded.resize(pw * ph, 0);
    for py in 0..ph {
        let sy = py.saturating_sub(ry).min(h - 1);
        let src = img.row(sy);
        let dst = &mut padded[py * pw..(py + 1) * pw];
        dst[..rx].fill(src[0]);
        dst[rx..rx + w].copy_from_slice(src);
        dst[rx + w..].fill(src[w - 1]);
    }
    if smooth {
        smooth_within_range(padded, pw, ph, kernel, scratch);
    }
    // Vectorises over x: one pass over the row per neighbour offset, building the code in
    // 16-bit pieces (16 lanes per AVX2 register instead of 4 for u64).
    let offsets: Vec<(usize, usize)> = (0..CENSUS_HEIGHT)
        .flat_map(|dy| (0..CENSUS_WIDTH).map(move |dx| (dx, dy)))
        .filter(|&(dx, dy)| !(dx == rx && dy == ry))
        .collect();
    let padded = &padded[..];
    out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        dispatch(
            kernel,
            #[inline(always)]
            || census_row(padded, pw, &offsets, y, row),
        )
    });
}

/// Neighbours differing from the centre by more than this many grey levels are left out of
/// the smoothing (a sigma filter): sensor noise on tissue is a few levels, a texture or depth
/// edge tens. Measured with p1/p2 30/400 on Aloe (half size): 17.6 % missing or bad with 16,
/// 18.3 % with no limit (plain binomial); on noisy liver (noise 8) density 0.68 and 0.72.
const SMOOTHING_RANGE: u8 = 16;

/// In-place 3x3 binomial smoothing (`[1 2 1]` both ways) of a `pw x ph` image over the
/// neighbours within [`SMOOTHING_RANGE`] of the centre, rounded; the outermost rows and columns
/// (replicated padding) keep their values. `copy` is scratch for the input.
fn smooth_within_range(img: &mut [u8], pw: usize, ph: usize, kernel: Kernel, copy: &mut Vec<u8>) {
    if pw < 3 || ph < 3 {
        return;
    }
    copy.clear();
    copy.extend_from_slice(&img[..pw * ph]);
    let src = &copy[..];
    img.par_chunks_mut(pw)
        .enumerate()
        .skip(1)
        .take(ph - 2)
        .for_each(|(y, row)| {
            dispatch(
                kernel,
                #[inline(always)]
                || smooth_row(src, pw, y, &mut row[1..pw - 1]),
            )
        });
}

/// Row `y` of [`smooth_within_range`], columns `1..pw - 1`.
#[inline(always)]
fn smooth_row(src: &[u8], pw: usize, y: usize, out: &mut [u8]) {
    const TAPS: [(usize, usize, u16); 8] = [
        (0, 0, 1),
        (1, 0, 2),
        (2, 0, 1),
        (0, 1, 2),
        (2, 1, 2),
        (0, 2, 1),
        (1, 2, 2),
        (2, 2, 1),
    ];
    let n = out.len();
    let centre = &src[y * pw + 1..y * pw + 1 + n];
    // Weighted sum and weight per pixel, one pass over the row per tap (vectorises).
    let mut sum: Vec<u16> = centre.iter().map(|&c| 4 * u16::from(c)).collect();
    let mut weight = vec![4u16; n];
    for &(dx, dy, tap) in &TAPS {
        let line = &src[(y + dy - 1) * pw + dx..(y + dy - 1) * pw + dx + n];
        let (sum, weight, centre) = (&mut sum[..n], &mut weight[..n], &centre[..n]);
        for i in 0..n {
            let near = u16::from(line[i].abs_diff(centre[i]) <= SMOOTHING_RANGE) * tap;
            sum[i] += near * u16::from(line[i]);
            weight[i] += near;
        }
    }
    for ((o, &s), &w) in out.iter_mut().zip(&sum).zip(&weight) {
        *o = (f32::from(s) / f32::from(w) + 0.5) as u8;
    }
}

/// Codes of image row `y` from the padded image (`pw` wide).
#[inline(always)]
fn census_row(padded: &[u8], pw: usize, offsets: &[(usize, usize)], y: usize, row: &mut [u64]) {
    let (rx, ry) = (CENSUS_WIDTH / 2, CENSUS_HEIGHT / 2);
    let w = row.len();
    let centre = &padded[(y + ry) * pw + rx..(y + ry) * pw + rx + w];
    let mut piece = vec![0u16; w];
    let mut first = true;
    for group in offsets.chunks(16) {
        piece.fill(0);
        for &(dx, dy) in group {
            let line = &padded[(y + dy) * pw + dx..(y + dy) * pw + dx + w];
            for ((p, &v), &c) in piece.iter_mut().zip(line).zip(centre) {
                *p = (*p << 1) | u16::from(v < c);
            }
        }
        let bits = group.len() as u32;
        if first {
            // The first piece overwrites: reused buffers hold the previous frame.
            for (code, &p) in row.iter_mut().zip(&piece) {
                *code = u64::from(p);
            }
            first = false;
        } else {
            for (code, &p) in row.iter_mut().zip(&piece) {
                *code = (*code << bits) | u64::from(p);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn smoothing_averages_noise_and_keeps_edges() {
        // Left half: 100 with +-3 noise in a checker pattern; right half: 200 (an edge of 100).
        let (w, h) = (12, 6);
        let orig: Vec<u8> = (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                if x < 6 {
                    if (x + y) % 2 == 0 {
                        103
                    } else {
                        97
                    }
                } else {
                    200
                }
            })
            .collect();
        for kernel in [Kernel::Auto, Kernel::Portable] {
            let mut img = orig.clone();
            smooth_within_range(&mut img, w, h, kernel, &mut Vec::new());
            for y in 1..h - 1 {
                for x in 1..w - 1 {
                    let v = img[y * w + x];
                    if x < 6 {
                        // The binomial over a +-3 checker: 100 + 3 * (4 - 8 + 4) / 16 = 100.
                        assert!(v.abs_diff(100) <= 2, "({x}, {y}) {v}");
                    } else {
                        assert_eq!(v, 200, "({x}, {y}): the edge does not bleed");
                    }
                }
            }
            // The border (replicated padding) is left as it was.
            assert_eq!(img[..w], orig[..w]);
        }
    }
}
