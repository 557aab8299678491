//! Inference without a tensor framework: the trained [`Net`] with each batch norm folded into
//! its convolution (`w' = w g / sqrt(v + e)`, `b' = b - m g / sqrt(v + e)`), ReLU applied as
//! results are stored, and the 3x3 convolutions computed directly, eight columns by four
//! output channels at a time in registers, image rows spread over threads.
//!
//! Why: burn's general-purpose CPU path (im2col + GEMM, batch norm and ReLU as separate passes)
//! took 35-105 ms per frame for this small network on two cores shared with a training job,
//! against the 30 ms a camera frame allows; this path gives the same numbers (to float rounding: a test holds it to 1e-4 of
//! burn's output) in a fraction of the time. Training stays on burn (autodiff, optimisers, GPU
//! backends); this is only the forward pass.
//!
//! Feature maps are stored row-interleaved with a zero border: channel `c` of `c_n` at `(x, y)`
//! is `data[((y + 1) * c_n + c) * (w + 2) + (x + 1)]`, so one output row of every channel is
//! contiguous (a unit of work for one thread) and 3x3 reads need no bounds checks.

use burn::prelude::*;
use rayon::prelude::*;

use super::instruments::InstrumentNet;
use super::net::{ConvBnRelu, Net};

/// A feature map with a one-pixel zero border (see the module docs for the layout).
#[derive(Clone, Debug)]
struct Map {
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
    fn from_planes(planes: &[f32], c: usize, h: usize, w: usize) -> Self {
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
    fn planes(&self) -> Vec<f32> {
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
    fn row(&self, py: usize, c: usize) -> &[f32] {
        let start = (py * self.c + c) * (self.w + 2);
        &self.data[start..start + self.w + 2]
    }
}

/// Columns per register tile.
const TX: usize = 8;
/// Output channels per register tile.
const TC: usize = 4;

/// A convolution with its batch norm folded in.
#[derive(Clone, Debug)]
struct Conv {
    cin: usize,
    cout: usize,
    /// 1 or 3.
    k: usize,
    stride: usize,
    relu: bool,
    /// `[cout][cin][k][k]`.
    weight: Vec<f32>,
    bias: Vec<f32>,
    /// `weight` regrouped for the kernel (see `blocked_weights`).
    blocked: Vec<f32>,
}

fn values(t: Tensor<1>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 tensor")
}

fn values4(t: Tensor<4>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 tensor")
}

impl Conv {
    fn folded(block: &ConvBnRelu, stride: usize) -> Self {
        let weight = values4(block.conv.weight.val());
        let [cout, cin, k, _] = block.conv.weight.val().dims();
        let gamma = values(block.norm.gamma.val());
        let beta = values(block.norm.beta.val());
        let mean = values(block.norm.running_mean.value());
        let var = values(block.norm.running_var.value());
        let eps = block.norm.epsilon as f32;
        let mut w = weight;
        let mut bias = vec![0f32; cout];
        let per_out = cin * k * k;
        for co in 0..cout {
            let scale = gamma[co] / (var[co] + eps).sqrt();
            for v in &mut w[co * per_out..(co + 1) * per_out] {
                *v *= scale;
            }
            bias[co] = beta[co] - mean[co] * scale;
        }
        Self {
            cin,
            cout,
            k,
            stride,
            relu: true,
            weight: w,
            bias,
            blocked: Vec::new(),
        }
        .with_blocked_weights()
    }

    fn pointwise(conv: &burn::nn::conv::Conv2d) -> Self {
        let [cout, cin, _, _] = conv.weight.val().dims();
        let bias = conv
            .bias
            .as_ref()
            .map(|b| values(b.val()))
            .unwrap_or_else(|| vec![0.0; cout]);
        Self {
            cin,
            cout,
            k: 1,
            stride: 1,
            relu: false,
            weight: values4(conv.weight.val()),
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

    fn with_blocked_weights(mut self) -> Self {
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
    fn apply(&self, input: &Map) -> Map {
        debug_assert_eq!(input.c, self.cin);
        let (h, w) = (input.h / self.stride, input.w / self.stride);
        let mut out = Map::zeros(self.cout, h, w);
        let row_len = self.cout * (w + 2);
        out.data[row_len..(h + 1) * row_len]
            .par_chunks_mut(row_len)
            .enumerate()
            .for_each(|(y, rows)| {
                #[cfg(target_arch = "x86_64")]
                if w >= TX && avx2_available() {
                    // SAFETY: AVX2 and FMA were detected; the kernel's reads stay inside the
                    // padded rows (see `output_row_avx2`).
                    unsafe {
                        match (self.k, self.stride) {
                            (3, 1) => self.output_row_avx2::<3, 1>(input, y, w, rows),
                            (3, _) => self.output_row_avx2::<3, 2>(input, y, w, rows),
                            _ => self.output_row_avx2::<1, 1>(input, y, w, rows),
                        }
                    }
                    return;
                }
                match (self.k, self.stride) {
                    (3, 1) => self.output_row::<3, 1>(input, y, w, rows),
                    (3, _) => self.output_row::<3, 2>(input, y, w, rows),
                    _ => self.output_row::<1, 1>(input, y, w, rows),
                }
            });
        out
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

    /// [`Conv::output_row`] with AVX2 + FMA: one `__m256` of eight columns per output
    /// channel of the tile, weights broadcast, stride-2 columns gathered.
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA, and `w >= TX`. Reads: stride 1 reads
    /// `row[xs + kx + off .. + TX]` with `xs <= w - TX`, `kx + off <= 2`, inside the `w + 2`
    /// padded row; stride 2 reads up to `row[2 (w - 1) + 2] = row[2 w]`, inside the `2 w + 2`
    /// padded input row.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn output_row_avx2<const K: usize, const S: usize>(
        &self,
        input: &Map,
        y: usize,
        w: usize,
        rows: &mut [f32],
    ) {
        use std::arch::x86_64::*;
        let cin = self.cin;
        let (per_block, first_row, col_offset) = taps::<K, S>(cin, y);
        let gather_index = _mm256_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14);
        let zero = _mm256_setzero_ps();
        for b in 0..self.cout.div_ceil(TC) {
            let wb = &self.blocked[b * per_block..(b + 1) * per_block];
            let bias = |j: usize| self.bias.get(b * TC + j).copied().unwrap_or(0.0);
            let mut x0 = 0;
            while x0 < w {
                let xs = x0.min(w - TX);
                let mut acc = [
                    _mm256_set1_ps(bias(0)),
                    _mm256_set1_ps(bias(1)),
                    _mm256_set1_ps(bias(2)),
                    _mm256_set1_ps(bias(3)),
                ];
                for ci in 0..cin {
                    for ky in 0..K {
                        let row = input.row(first_row + ky, ci);
                        let base = row.as_ptr();
                        for kx in 0..K {
                            let v = if S == 1 {
                                _mm256_loadu_ps(base.add(xs + kx + col_offset))
                            } else {
                                _mm256_i32gather_ps::<4>(base.add(xs * S + kx + col_offset), gather_index)
                            };
                            let wv = wb.as_ptr().add(((ci * K + ky) * K + kx) * TC);
                            for (j, a) in acc.iter_mut().enumerate() {
                                *a = _mm256_fmadd_ps(_mm256_set1_ps(*wv.add(j)), v, *a);
                            }
                        }
                    }
                }
                for (j, a) in acc.iter().enumerate() {
                    let co = b * TC + j;
                    if co >= self.cout {
                        break;
                    }
                    let v = if self.relu { _mm256_max_ps(*a, zero) } else { *a };
                    let out = &mut rows[co * (w + 2) + 1 + xs..][..TX];
                    _mm256_storeu_ps(out.as_mut_ptr(), v);
                }
                x0 += TX;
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

/// An encoder of four levels, each a stride-2 convolution then a stride-1 one, folded.
fn folded_encoder(blocks: [&ConvBnRelu; 8]) -> [Conv; 8] {
    std::array::from_fn(|i| Conv::folded(blocks[i], if i % 2 == 0 { 2 } else { 1 }))
}

/// Whether the CPU has what the vector kernel is compiled for.
#[cfg(target_arch = "x86_64")]
fn avx2_available() -> bool {
    std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
}

/// The network as plain folded convolutions.
#[derive(Clone, Debug)]
pub struct FastNet {
    encoder: [Conv; 8],
    context: Conv,
    project4: Conv,
    up3: Conv,
    project3: Conv,
    up2: Conv,
    project2: Conv,
    up1: Conv,
    head: Conv,
}

impl FastNet {
    /// Folds a trained network (its running batch-norm statistics) into plain convolutions.
    pub fn new(net: &Net) -> Self {
        let n = net;
        Self {
            encoder: folded_encoder([
                &n.down1, &n.level1, &n.down2, &n.level2, &n.down3, &n.level3, &n.down4, &n.level4,
            ]),
            context: Conv::pointwise(&n.context),
            project4: Conv::pointwise(&n.project4),
            up3: Conv::folded(&n.up3, 1),
            project3: Conv::pointwise(&n.project3),
            up2: Conv::folded(&n.up2, 1),
            project2: Conv::pointwise(&n.project2),
            up1: Conv::folded(&n.up1, 1),
            head: Conv::pointwise(&n.head),
        }
    }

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

/// The instrument stage ([`InstrumentNet`]) as plain folded convolutions, for one crop at a
/// time: burn's forward pass took about 5 ms per look at 96x96 (most of it per-operation
/// overhead on such small tensors), this one 1.8 ms (2 cores).
#[derive(Clone, Debug)]
pub struct FastInstrumentNet {
    encoder: [Conv; 8],
    project4: Conv,
    up3: Conv,
    project3: Conv,
    up2: Conv,
    keypoints: Conv,
    class: Conv,
    class_global: Conv,
    crop_size: usize,
    upright_looks: bool,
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
}

impl FastInstrumentNet {
    /// Folds a trained instrument stage (its running batch-norm statistics).
    pub fn new(net: &InstrumentNet) -> Self {
        let n = net;
        Self {
            encoder: folded_encoder([
                &n.down1, &n.level1, &n.down2, &n.level2, &n.down3, &n.level3, &n.down4, &n.level4,
            ]),
            project4: Conv::pointwise(&n.project4),
            up3: Conv::folded(&n.up3, 1),
            project3: Conv::pointwise(&n.project3),
            up2: Conv::folded(&n.up2, 1),
            keypoints: Conv::pointwise(&n.keypoints),
            class: Conv::pointwise(&n.class),
            class_global: Conv::pointwise(&n.class_global),
            crop_size: n.crop_size,
            upright_looks: n.upright_looks,
        }
    }

    /// Crop side in pixels.
    pub fn crop_size(&self) -> usize {
        self.crop_size
    }

    /// Whether its second and third looks are turned upright
    /// ([`super::instruments::InstrumentConfig::upright_looks`]).
    pub fn upright_looks(&self) -> bool {
        self.upright_looks
    }

    /// `3 x S x S` normalised crop planes to its keypoint and class maps.
    pub fn forward(&self, input: &[f32]) -> InstrumentMaps {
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
        InstrumentMaps {
            keypoints: self.keypoints.apply(&u2).planes(),
            class: self.class.apply(&u2).planes(),
            class_global,
        }
    }
}
