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
