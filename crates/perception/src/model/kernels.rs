//! Inference without a tensor framework (no burn type in this module; [`super::fold`] turns
//! burn's trained networks into these): the trained [`super::Net`] with each batch norm folded into
//! its convolution (`w' = w g / sqrt(v + e)`, `b' = b - m g / sqrt(v + e)`), ReLU applied as
//! results are stored, and the 3x3 convolutions computed directly, sixteen columns by four
//! output channels at a time in AVX2 registers (four columns in SSE ones for rows narrower
//! than eight), image rows spread over threads. The sixteen-column tiles and stride-2 loads
//! without a gather took `dissect bench vision` from 33.5-35.3 ms to 27.6-31.5 ms median
//! (network 10.9-12.3 to 7.8-9.2 ms, instrument stage 12.6-14.0 to 8.8-11.1 ms, with the SSE
//! rows; three alternating runs each on 2026-12-17, a day `dissect bench render` took 38 ms),
//! with the same detections to the byte on the validation images.
//!
//! Why: burn's general-purpose CPU path (im2col + GEMM, batch norm and ReLU as separate passes)
//! took 35-105 ms per frame for this small network on two cores shared with a training job,
//! against the 30 ms a camera frame allows; this path gives the same numbers (to float rounding: a test holds it to 1e-4 of
//! burn's output) in a fraction of the time. Training stays on burn (autodiff, optimisers, GPU
//! backends), with these kernels for its 3x3 convolutions ([`super::conv3x3`]).
//!
//! Feature maps are stored row-interleaved with a zero border: channel `c` of `c_n` at `(x, y)`
//! is `data[((y + 1) * c_n + c) * (w + 2) + (x + 1)]`, so one output row of every channel is
//! contiguous (a unit of work for one thread) and 3x3 reads need no bounds checks.

use rayon::prelude::*;

/// A feature map with a one-pixel zero border (see the module docs for the layout).
#[derive(Clone, Debug)]
pub(crate) struct Map {
    c: usize,
    h: usize,
    w: usize,
    data: Vec<f32>,
}

impl Map {
    fn zeros(c: usize, h: usize, w: usize) -> Self {
        Self {
            c,
            h,
            w,
            data: vec![0.0; (h + 2) * c * (w + 2)],
        }
    }

    /// A map of `c` planes of `h x w` values, plane after plane.
    pub(crate) fn from_planes(planes: &[f32], c: usize, h: usize, w: usize) -> Self {
        let mut x = Self::zeros(c, h, w);
        for ch in 0..c {
            for y in 0..h {
                let start = ((y + 1) * c + ch) * (w + 2) + 1;
                x.data[start..start + w].copy_from_slice(&planes[(ch * h + y) * w..][..w]);
            }
        }
        x
    }

    /// Its values as planes (the inverse of [`Map::from_planes`]).
    pub(crate) fn planes(&self) -> Vec<f32> {
        let (h, w) = (self.h, self.w);
        let mut out = vec![0f32; self.c * h * w];
        for c in 0..self.c {
            for y in 0..h {
                out[(c * h + y) * w..][..w].copy_from_slice(&self.row(y + 1, c)[1..w + 1]);
            }
        }
        out
    }

    /// The mean of each channel over the map.
    fn channel_means(&self) -> Vec<f32> {
        let n = (self.h * self.w) as f64;
        (0..self.c)
            .map(|c| {
                let sum: f64 = (0..self.h)
                    .map(|y| self.row(y + 1, c)[1..self.w + 1].iter().map(|&v| v as f64).sum::<f64>())
                    .sum();
                (sum / n) as f32
            })
            .collect()
    }

    /// The padded row `py` (0 = top border) of channel `c`.
    #[inline(always)]
    pub(crate) fn row(&self, py: usize, c: usize) -> &[f32] {
        let start = (py * self.c + c) * (self.w + 2);
        &self.data[start..start + self.w + 2]
    }
}

/// Columns per register tile.
const TX: usize = 8;
/// Output channels per register tile.
const TC: usize = 4;
/// Columns per SSE register tile (rows narrower than `TX`).
#[cfg(target_arch = "x86_64")]
const SSE_TX: usize = 4;

/// A convolution with its batch norm folded in.
#[derive(Clone, Debug)]
pub(crate) struct Conv {
    pub(crate) cin: usize,
    pub(crate) cout: usize,
    /// 1 or 3.
    pub(crate) k: usize,
    pub(crate) stride: usize,
    pub(crate) relu: bool,
    /// `[cout][cin][k][k]`.
    pub(crate) weight: Vec<f32>,
    pub(crate) bias: Vec<f32>,
    /// `weight` regrouped for the kernel (see `blocked_weights`).
    pub(crate) blocked: Vec<f32>,
}

impl Conv {
    #[cfg(feature = "train")]
    /// A `k`x`k` convolution (padding 1 for 3x3) with neither bias nor ReLU (`weight`:
    /// `[cout][cin][k][k]`), as training's forward and backward passes need
    /// ([`super::conv3x3`]).
    pub(crate) fn plain(weight: Vec<f32>, cout: usize, cin: usize, k: usize, stride: usize) -> Self {
        Self::linear(weight, vec![0.0; cout], cin, k, stride)
    }

    /// A convolution without ReLU.
    pub(crate) fn linear(weight: Vec<f32>, bias: Vec<f32>, cin: usize, k: usize, stride: usize) -> Self {
        let cout = bias.len();
        debug_assert_eq!(weight.len(), cout * cin * k * k);
        Self {
            cin,
            cout,
            k,
            stride,
            relu: false,
            weight,
            bias,
            blocked: Vec::new(),
        }
        .with_blocked_weights()
    }

    /// A pointwise convolution applied to one vector of `cin` values (`W v + b`, no ReLU): the
    /// convolutions that read a map's channel means.
    fn apply_vector(&self, v: &[f32]) -> Vec<f32> {
        debug_assert_eq!(self.k, 1);
        (0..self.cout)
            .map(|co| {
                self.bias[co]
                    + (0..self.cin)
                        .map(|ci| self.weight[co * self.cin + ci] * v[ci])
                        .sum::<f32>()
            })
            .collect()
    }

    pub(crate) fn with_blocked_weights(mut self) -> Self {
        self.blocked = self.blocked_weights();
        self
    }

    /// Weights regrouped for the kernel: `[cout / TC][cin][k][k][TC]`, output channels padded
    /// with zeros to a multiple of `TC`.
    fn blocked_weights(&self) -> Vec<f32> {
        let blocks = self.cout.div_ceil(TC);
        let kk = self.k * self.k;
        let mut out = vec![0f32; blocks * self.cin * kk * TC];
        for co in 0..self.cout {
            let (b, j) = (co / TC, co % TC);
            for ci in 0..self.cin {
                for q in 0..kk {
                    out[((b * self.cin + ci) * kk + q) * TC + j] = self.weight[(co * self.cin + ci) * kk + q];
                }
            }
        }
        out
    }

    /// Applies the convolution (3x3 with padding 1, or 1x1) to `input`.
    pub(crate) fn apply(&self, input: &Map) -> Map {
        debug_assert_eq!(input.c, self.cin);
        let (h, w) = (input.h / self.stride, input.w / self.stride);
        let mut out = Map::zeros(self.cout, h, w);
        let row_len = self.cout * (w + 2);
        let kernel = RowKernel::for_width(w);
        out.data[row_len..(h + 1) * row_len]
            .par_chunks_mut(row_len)
            .enumerate()
            .for_each(|(y, rows)| match (self.k, self.stride) {
                (3, 1) => self.output_row_by::<3, 1>(kernel, input, y, w, rows),
                (3, _) => self.output_row_by::<3, 2>(kernel, input, y, w, rows),
                _ => self.output_row_by::<1, 1>(kernel, input, y, w, rows),
            });
        out
    }

    /// Output row `y` by `kernel`, which must suit the row (as [`RowKernel::for_width`] picks;
    /// checked, since the vector kernels read by pointer).
    #[inline(always)]
    fn output_row_by<const K: usize, const S: usize>(
        &self,
        kernel: RowKernel,
        input: &Map,
        y: usize,
        w: usize,
        rows: &mut [f32],
    ) {
        match kernel {
            #[cfg(target_arch = "x86_64")]
            RowKernel::Avx2 => {
                assert!(w >= TX && avx2_available(), "the AVX2 kernel on a row of {w}");
                // SAFETY: AVX2 and FMA are there and w >= TX; the kernel's reads stay inside
                // the padded rows (see `output_row_avx2`).
                unsafe { self.output_row_avx2::<K, S>(input, y, w, rows) }
            }
            #[cfg(target_arch = "x86_64")]
            RowKernel::Sse => {
                assert!(w >= SSE_TX, "the SSE kernel on a row of {w}");
                // SAFETY: SSE is part of x86-64 and w >= SSE_TX; the kernel's reads stay inside
                // the padded rows (see `output_row_sse`).
                unsafe { self.output_row_sse::<K, S>(input, y, w, rows) }
            }
            RowKernel::Portable => self.output_row::<K, S>(input, y, w, rows),
        }
    }

    /// Output row `y` of every output channel into `rows` (`cout` padded rows), portable
    /// version (any width, any CPU): tiles of
    /// `TX` columns by `TC` channels accumulated in registers. The last tile of a row is moved
    /// back to end at the row's end (recomputing a few columns) so every tile is full.
    #[inline(always)]
    fn output_row<const K: usize, const S: usize>(&self, input: &Map, y: usize, w: usize, rows: &mut [f32]) {
        let cin = self.cin;
        let (per_block, first_row, col_offset) = taps::<K, S>(cin, y);
        for b in 0..self.cout.div_ceil(TC) {
            let wb = &self.blocked[b * per_block..(b + 1) * per_block];
            let mut bias = [0f32; TC];
            for (j, v) in bias.iter_mut().enumerate() {
                *v = self.bias.get(b * TC + j).copied().unwrap_or(0.0);
            }
            let mut x0 = 0;
            while x0 < w {
                let xs = if w >= TX { x0.min(w - TX) } else { 0 };
                let nx = TX.min(w);
                let mut acc = [[0f32; TX]; TC];
                for (j, a) in acc.iter_mut().enumerate() {
                    *a = [bias[j]; TX];
                }
                for ci in 0..cin {
                    for ky in 0..K {
                        let row = input.row(first_row + ky, ci);
                        for kx in 0..K {
                            let mut v = [0f32; TX];
                            if S == 1 && nx == TX {
                                let start = xs + kx + col_offset;
                                v.copy_from_slice(&row[start..start + TX]);
                            } else {
                                for (t, vt) in v.iter_mut().enumerate().take(nx) {
                                    *vt = row[(xs + t) * S + kx + col_offset];
                                }
                            }
                            let wv: &[f32; TC] = wb[((ci * K + ky) * K + kx) * TC..][..TC]
                                .try_into()
                                .expect("TC weights");
                            for j in 0..TC {
                                for t in 0..TX {
                                    acc[j][t] += wv[j] * v[t];
                                }
                            }
                        }
                    }
                }
                for (j, a) in acc.iter().enumerate() {
                    let co = b * TC + j;
                    if co >= self.cout {
                        break;
                    }
                    let out = &mut rows[co * (w + 2) + 1 + xs..][..nx];
                    for (o, &v) in out.iter_mut().zip(a.iter()) {
                        *o = if self.relu { v.max(0.0) } else { v };
                    }
                }
                x0 += TX;
            }
        }
    }

    /// [`Conv::output_row`] with AVX2 + FMA: tiles of `TC` channels by two `__m256` of eight
    /// columns (eight accumulators: each input vector loaded serves four channels, each
    /// broadcast weight two vectors, so the FMA units rather than the loads set the pace), one
    /// vector at the row's end. Stride-2 columns are two loads deinterleaved (a gather is many
    /// times slower on AMD's cores). Each output sums its terms in the portable version's order
    /// (input channel, kernel row, kernel column), with fused multiply-adds.
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA, and `w >= TX`. Reads: stride 1 reads
    /// `row[xs + kx + off .. + TX]` with `xs <= w - TX`, `kx + off <= 2`, inside the `w + 2`
    /// padded row; stride 2 reads `row[2 xs + kx .. + 2 TX]`, up to `row[2 (w - TX) + 2 + 15]
    /// = row[2 w + 1]`, inside the `2 w + 2` padded input row.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn output_row_avx2<const K: usize, const S: usize>(
        &self,
        input: &Map,
        y: usize,
        w: usize,
        rows: &mut [f32],
    ) {
        let (per_block, first_row, col_offset) = taps::<K, S>(self.cin, y);
        for b in 0..self.cout.div_ceil(TC) {
            let wb = &self.blocked[b * per_block..(b + 1) * per_block];
            let mut x0 = 0;
            while x0 < w {
                if x0 + 2 * TX <= w {
                    self.tile_avx2::<K, S, 2>(input, wb, b, (first_row, col_offset), x0, w, rows);
                    x0 += 2 * TX;
                } else {
                    self.tile_avx2::<K, S, 1>(input, wb, b, (first_row, col_offset), x0.min(w - TX), w, rows);
                    x0 += TX;
                }
            }
        }
    }

    /// [`Conv::output_row`] with SSE for rows of `SSE_TX` columns or more (on this CPU, those
    /// narrower than `TX`, or every row without AVX2; the instrument stage's last level has 6
    /// columns, and in a profile of `dissect vision predict` the scalar code took 8% of the
    /// time on that level, this under 1%): tiles of
    /// four columns by `TC` channels, the last moved back to end at the row's end, with the
    /// portable version's separate multiply and add in its order, so the same bits.
    ///
    /// # Safety
    /// `w >= SSE_TX`. Reads: stride 1 reads `row[xs + kx + off .. + 4]` with `xs <= w - 4`,
    /// inside the `w + 2` padded row; stride 2 reads `row[2 xs + kx .. + 8]`, up to
    /// `row[2 (w - 4) + 2 + 7] = row[2 w + 1]`, inside the `2 w + 2` padded input row.
    #[cfg(target_arch = "x86_64")]
    unsafe fn output_row_sse<const K: usize, const S: usize>(&self, input: &Map, y: usize, w: usize, rows: &mut [f32]) {
        use std::arch::x86_64::*;
        let (per_block, first_row, col_offset) = taps::<K, S>(self.cin, y);
        let zero = _mm_setzero_ps();
        for b in 0..self.cout.div_ceil(TC) {
            let wb = &self.blocked[b * per_block..(b + 1) * per_block];
            let mut x0 = 0;
            while x0 < w {
                let xs = x0.min(w - SSE_TX);
                let mut acc = [zero; TC];
                for (j, a) in acc.iter_mut().enumerate() {
                    *a = _mm_set1_ps(self.bias.get(b * TC + j).copied().unwrap_or(0.0));
                }
                for ci in 0..self.cin {
                    for ky in 0..K {
                        let base = input.row(first_row + ky, ci).as_ptr();
                        for kx in 0..K {
                            let v = if S == 1 {
                                _mm_loadu_ps(base.add(xs + kx + col_offset))
                            } else {
                                // Columns 0, 2, 4, 6 of two vectors.
                                let at = base.add(xs * S + kx + col_offset);
                                _mm_shuffle_ps::<0b10_00_10_00>(_mm_loadu_ps(at), _mm_loadu_ps(at.add(SSE_TX)))
                            };
                            let wv = wb.as_ptr().add(((ci * K + ky) * K + kx) * TC);
                            for (j, a) in acc.iter_mut().enumerate() {
                                *a = _mm_add_ps(*a, _mm_mul_ps(_mm_set1_ps(*wv.add(j)), v));
                            }
                        }
                    }
                }
                for (j, &sum) in acc.iter().enumerate() {
                    let co = b * TC + j;
                    if co >= self.cout {
                        break;
                    }
                    let v = if self.relu { _mm_max_ps(sum, zero) } else { sum };
                    _mm_storeu_ps(rows[co * (w + 2) + 1 + xs..][..SSE_TX].as_mut_ptr(), v);
                }
                x0 += SSE_TX;
            }
        }
    }

    /// One tile of [`Conv::output_row_avx2`]: channels `b TC ..`, columns `xs .. xs + NV TX`.
    ///
    /// # Safety
    /// As [`Conv::output_row_avx2`], with `xs + NV TX <= w`.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile_avx2<const K: usize, const S: usize, const NV: usize>(
        &self,
        input: &Map,
        wb: &[f32],
        b: usize,
        (first_row, col_offset): (usize, usize),
        xs: usize,
        w: usize,
        rows: &mut [f32],
    ) {
        use std::arch::x86_64::*;
        let zero = _mm256_setzero_ps();
        let mut acc = [[zero; TC]; NV];
        for j in 0..TC {
            let bias = _mm256_set1_ps(self.bias.get(b * TC + j).copied().unwrap_or(0.0));
            for a in acc.iter_mut() {
                a[j] = bias;
            }
        }
        for ci in 0..self.cin {
            for ky in 0..K {
                let base = input.row(first_row + ky, ci).as_ptr();
                for kx in 0..K {
                    let mut v = [zero; NV];
                    for (n, vn) in v.iter_mut().enumerate() {
                        let x = xs + n * TX;
                        *vn = if S == 1 {
                            _mm256_loadu_ps(base.add(x + kx + col_offset))
                        } else {
                            // Columns 0, 2, .., 14 of two vectors: [0 2 8 10 | 4 6 12 14]
                            // within lanes, then the middle pairs swapped.
                            let at = base.add(x * S + kx + col_offset);
                            let even =
                                _mm256_shuffle_ps::<0b10_00_10_00>(_mm256_loadu_ps(at), _mm256_loadu_ps(at.add(TX)));
                            _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(even)))
                        };
                    }
                    let wv = wb.as_ptr().add(((ci * K + ky) * K + kx) * TC);
                    for j in 0..TC {
                        let weight = _mm256_set1_ps(*wv.add(j));
                        for (a, &vn) in acc.iter_mut().zip(&v) {
                            a[j] = _mm256_fmadd_ps(weight, vn, a[j]);
                        }
                    }
                }
            }
        }
        for (n, a) in acc.iter().enumerate() {
            for (j, &sum) in a.iter().enumerate() {
                let co = b * TC + j;
                if co >= self.cout {
                    break;
                }
                let v = if self.relu { _mm256_max_ps(sum, zero) } else { sum };
                let out = &mut rows[co * (w + 2) + 1 + xs + n * TX..][..TX];
                _mm256_storeu_ps(out.as_mut_ptr(), v);
            }
        }
    }
}

/// For output row `y` of a `K`x`K`, stride-`S` convolution over `cin` channels: the length of
/// one weight block, the padded input row of kernel row 0 (3x3: `y S`; 1x1: the interior row
/// `y + 1`) and the column offset of kernel column 0 (3x3: 0; 1x1: the border, 1).
#[inline(always)]
fn taps<const K: usize, const S: usize>(cin: usize, y: usize) -> (usize, usize, usize) {
    if K == 3 {
        (cin * K * K * TC, y * S, 0)
    } else {
        (cin * K * K * TC, y + 1, 1)
    }
}

/// `up2(low) + skip`, both with `skip`'s channel count; `low` at half its size.
fn upsample_add(low: &Map, skip: &Map) -> Map {
    let mut out = skip.clone();
    let row_len = out.c * (out.w + 2);
    out.data[row_len..(out.h + 1) * row_len]
        .par_chunks_mut(row_len)
        .enumerate()
        .for_each(|(y, rows)| {
            for c in 0..out.c {
                let src = low.row(y / 2 + 1, c);
                let dst = &mut rows[c * (out.w + 2) + 1..][..out.w];
                for (x, d) in dst.iter_mut().enumerate() {
                    *d += src[x / 2 + 1];
                }
            }
        });
    out
}

/// Which kernel computes a row of output.
#[derive(Clone, Copy, Debug, PartialEq)]
enum RowKernel {
    /// Any width, any CPU.
    Portable,
    /// Rows of `SSE_TX` columns or more.
    #[cfg(target_arch = "x86_64")]
    Sse,
    /// Rows of `TX` columns or more, on a CPU with AVX2 and FMA.
    #[cfg(target_arch = "x86_64")]
    Avx2,
}

impl RowKernel {
    /// The fastest kernel for rows of `w` columns on this CPU.
    fn for_width(w: usize) -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            if w >= TX && avx2_available() {
                return Self::Avx2;
            }
            if w >= SSE_TX {
                return Self::Sse;
            }
        }
        let _ = w;
        Self::Portable
    }
}

/// Whether the CPU has what the vector kernel is compiled for.
#[cfg(target_arch = "x86_64")]
pub(crate) fn avx2_available() -> bool {
    std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
}

/// The network as plain folded convolutions.
#[derive(Clone, Debug)]
pub struct FastNet {
    pub(crate) encoder: [Conv; 8],
    pub(crate) context: Conv,
    pub(crate) project4: Conv,
    pub(crate) up3: Conv,
    pub(crate) project3: Conv,
    pub(crate) up2: Conv,
    pub(crate) project2: Conv,
    pub(crate) up1: Conv,
    pub(crate) head: Conv,
}

impl FastNet {
    /// `f4 + relu(W mean(f4) + b)`, the context vector added at every position.
    fn add_context(&self, mut f4: Map) -> Map {
        let vector: Vec<f32> = self
            .context
            .apply_vector(&f4.channel_means())
            .into_iter()
            .map(|z| z.max(0.0))
            .collect();
        let (c, w) = (f4.c, f4.w);
        for y in 0..f4.h {
            for (ch, v) in vector.iter().enumerate() {
                let start = ((y + 1) * c + ch) * (w + 2) + 1;
                for x in &mut f4.data[start..start + w] {
                    *x += v;
                }
            }
        }
        f4
    }

    /// `3 x h x w` normalised input planes to the output planes (`channels x h/2 x w/2`).
    pub fn forward(&self, input: &[f32], w: usize, h: usize) -> Vec<f32> {
        let x = Map::from_planes(input, 3, h, w);
        let e = &self.encoder;
        let f1 = e[1].apply(&e[0].apply(&x));
        let f2 = e[3].apply(&e[2].apply(&f1));
        let f3 = e[5].apply(&e[4].apply(&f2));
        let f4 = self.add_context(e[7].apply(&e[6].apply(&f3)));
        let u3 = self.up3.apply(&upsample_add(&self.project4.apply(&f4), &f3));
        let u2 = self.up2.apply(&upsample_add(&self.project3.apply(&u3), &f2));
        let u1 = self.up1.apply(&upsample_add(&self.project2.apply(&u2), &f1));
        self.head.apply(&u1).planes()
    }
}

/// The instrument stage ([`super::instruments::InstrumentNet`]) as plain folded convolutions, for one crop at a
/// time: burn's forward pass took about 5 ms per look at 96x96 (most of it per-operation
/// overhead on such small tensors), this one 1.8 ms (2 cores).
#[derive(Clone, Debug)]
pub struct FastInstrumentNet {
    pub(crate) encoder: [Conv; 8],
    pub(crate) project4: Conv,
    pub(crate) up3: Conv,
    pub(crate) project3: Conv,
    pub(crate) up2: Conv,
    pub(crate) keypoints: Conv,
    pub(crate) class: Conv,
    pub(crate) class_global: Conv,
    /// The mask head's `project2`, `up1` and `logits`.
    pub(crate) mask: [Conv; 3],
    pub(crate) crop_size: usize,
}

/// What [`FastInstrumentNet::forward`] gives for one crop: maps at a quarter of its side and
/// crop-wide class logits.
pub struct InstrumentMaps {
    /// `KEYPOINT_COUNT` planes of keypoint logits.
    pub keypoints: Vec<f32>,
    /// `INSTRUMENT_CLASSES` planes of per-cell class logits.
    pub class: Vec<f32>,
    /// `INSTRUMENT_CLASSES` crop-wide class logits (from the deepest features' mean).
    pub class_global: Vec<f32>,
    /// The mask logits at half the crop's side, when asked for.
    pub mask: Option<Vec<f32>>,
}

impl FastInstrumentNet {
    /// Crop side in pixels.
    pub fn crop_size(&self) -> usize {
        self.crop_size
    }

    /// `3 x S x S` normalised crop planes to its keypoint and class maps, and its mask's
    /// logits when `with_mask`.
    pub fn forward(&self, input: &[f32], with_mask: bool) -> InstrumentMaps {
        let s = self.crop_size;
        let e = &self.encoder;
        let x = Map::from_planes(input, 3, s, s);
        let f1 = e[1].apply(&e[0].apply(&x));
        let f2 = e[3].apply(&e[2].apply(&f1));
        let f3 = e[5].apply(&e[4].apply(&f2));
        let f4 = e[7].apply(&e[6].apply(&f3));
        let u3 = self.up3.apply(&upsample_add(&self.project4.apply(&f4), &f3));
        let u2 = self.up2.apply(&upsample_add(&self.project3.apply(&u3), &f2));
        let class_global = self.class_global.apply_vector(&f4.channel_means());
        let mask = with_mask.then(|| {
            let [project2, up1, logits] = &self.mask;
            let u1 = up1.apply(&upsample_add(&project2.apply(&u2), &f1));
            logits.apply(&u1).planes()
        });
        InstrumentMaps {
            keypoints: self.keypoints.apply(&u2).planes(),
            class: self.class.apply(&u2).planes(),
            class_global,
            mask,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A convolution with weights and biases drawn from a fixed sequence in [-1, 1).
    fn conv(cin: usize, cout: usize, k: usize, stride: usize, relu: bool, draw: &mut impl FnMut() -> f32) -> Conv {
        Conv {
            cin,
            cout,
            k,
            stride,
            relu,
            weight: (0..cout * cin * k * k).map(|_| draw()).collect(),
            bias: (0..cout).map(|_| draw()).collect(),
            blocked: Vec::new(),
        }
        .with_blocked_weights()
    }

    /// Every output row of `c` on `input` by one of the row kernels.
    fn rows_by(c: &Conv, input: &Map, kernel: impl Fn(&Conv, &Map, usize, usize, &mut [f32])) -> Vec<f32> {
        let (h, w) = (input.h / c.stride, input.w / c.stride);
        let mut out = Map::zeros(c.cout, h, w);
        let row_len = c.cout * (w + 2);
        for (y, rows) in out.data[row_len..(h + 1) * row_len].chunks_mut(row_len).enumerate() {
            kernel(c, input, y, w, rows);
        }
        out.data
    }

    #[test]
    fn the_vector_kernels_compute_what_the_portable_one_computes() {
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut draw = move || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 40) as f32 / (1u64 << 23) as f32 - 1.0
        };
        // Widths around the tile sizes (4, 8, 16), both strides, 3x3 and 1x1, channel counts
        // that leave a partial block of output channels.
        for &(w_out, h_out) in &[
            (4, 3),
            (6, 5),
            (7, 2),
            (8, 4),
            (12, 3),
            (16, 2),
            (20, 3),
            (33, 2),
            (40, 4),
        ] {
            for &(k, stride) in &[(3, 1), (3, 2), (1, 1)] {
                let (cin, cout) = (3, 6);
                let c = conv(cin, cout, k, stride, k == 3, &mut draw);
                let (w_in, h_in) = (w_out * stride, h_out * stride);
                let planes: Vec<f32> = (0..cin * w_in * h_in).map(|_| draw()).collect();
                let input = Map::from_planes(&planes, cin, h_in, w_in);
                let by = |kernel: RowKernel| {
                    rows_by(&c, &input, |c, m, y, w, r| match (k, stride) {
                        (3, 1) => c.output_row_by::<3, 1>(kernel, m, y, w, r),
                        (3, _) => c.output_row_by::<3, 2>(kernel, m, y, w, r),
                        _ => c.output_row_by::<1, 1>(kernel, m, y, w, r),
                    })
                };
                let portable = by(RowKernel::Portable);
                let case = format!("{w_out}x{h_out}, {k}x{k} stride {stride}");
                #[cfg(target_arch = "x86_64")]
                {
                    if w_out >= SSE_TX {
                        assert!(by(RowKernel::Sse) == portable, "SSE, the same bits: {case}");
                    }
                    if w_out >= TX && avx2_available() {
                        let avx2 = by(RowKernel::Avx2);
                        // Fused multiply-adds round once per term instead of twice.
                        for (i, (a, p)) in avx2.iter().zip(&portable).enumerate() {
                            assert!(
                                (a - p).abs() <= 1e-5 * (1.0 + p.abs()),
                                "AVX2 at {i}: {a} vs {p}: {case}"
                            );
                        }
                        // Every output written: the border stays zero, the interior is not.
                        assert_eq!(
                            avx2.iter().filter(|v| **v != 0.0).count(),
                            portable.iter().filter(|v| **v != 0.0).count(),
                            "{case}"
                        );
                    }
                }
                assert!(portable.iter().any(|v| *v != 0.0), "{case}");
            }
        }
        // What `Conv::apply` picks: scalar code only for rows too narrow for SSE.
        assert_eq!(RowKernel::for_width(3), RowKernel::Portable);
        #[cfg(target_arch = "x86_64")]
        {
            assert_eq!(RowKernel::for_width(6), RowKernel::Sse);
            if avx2_available() {
                assert_eq!(RowKernel::for_width(8), RowKernel::Avx2);
            }
        }
    }
}
