//! Inference without a tensor framework: the trained [`Net`] with each batch norm folded into
//! its convolution (`w' = w g / sqrt(v + e)`, `b' = b - m g / sqrt(v + e)`), ReLU applied as
//! results are stored, and the 3x3 convolutions computed directly, eight columns by four
//! output channels at a time in registers, image rows spread over threads.
//!
//! Why: burn's general-purpose CPU path (im2col + GEMM, batch norm and ReLU as separate passes)
//! spent about three times longer on this small network than the 30 ms a camera frame allows
//! on two cores; this path gives the same numbers (to float rounding: a test holds it to 1e-4 of
//! burn's output) in a fraction of the time. Training stays on burn (autodiff, optimisers, GPU
//! backends); this is only the forward pass.
//!
//! Feature maps are stored row-interleaved with a zero border: `data[((y + 1) c_n + c) (w + 2)
//! + x + 1]` for channel `c` of `c_n` at `(x, y)`, so one output row of every channel is
//! contiguous (a unit of work for one thread) and 3x3 reads need no bounds checks.

use burn::prelude::*;
use rayon::prelude::*;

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

    /// The padded row `py` (0 = top border) of channel `c`.
    #[inline(always)]
    fn row(&self, py: usize, c: usize) -> &[f32] {
        let start = (py * self.c + c) * (self.w + 2);
        &self.data[start..start + self.w + 2]
    }
}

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
        }
    }

    fn pointwise(conv: &burn::nn::conv::Conv2d) -> Self {
        let [cout, cin, _, _] = conv.weight.val().dims();
        let bias = conv.bias.as_ref().map(|b| values(b.val())).unwrap_or_else(|| vec![0.0; cout]);
        Self {
            cin,
            cout,
            k: 1,
            stride: 1,
            relu: false,
            weight: values4(conv.weight.val()),
            bias,
        }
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
            .for_each(|(y, rows)| dispatch(|| self.output_row(input, y, w, rows)));
        out
    }

    /// Output row `y` of every output channel into `rows` (`cout` padded rows).
    #[inline(always)]
    fn output_row(&self, input: &Map, y: usize, w: usize, rows: &mut [f32]) {
        const TX: usize = 8;
        const TC: usize = 4;
        let (k, s) = (self.k, self.stride);
        let per_out = self.cin * k * k;
        // Input padded-row index of kernel row ky: 3x3 uses y*s + ky (border offset included),
        // 1x1 reads the interior row y + 1.
        let in_row = |ky: usize| if k == 3 { y * s + ky } else { y + 1 };
        let in_col = |x: usize, kx: usize| if k == 3 { x * s + kx } else { x + 1 };
        let mut co = 0;
        while co < self.cout {
            let nc = TC.min(self.cout - co);
            let mut x0 = 0;
            while x0 < w {
                let nx = TX.min(w - x0);
                let mut acc = [[0f32; TX]; TC];
                for (j, a) in acc.iter_mut().enumerate().take(nc) {
                    *a = [self.bias[co + j]; TX];
                }
                for ci in 0..self.cin {
                    for ky in 0..k {
                        let row = input.row(in_row(ky), ci);
                        for kx in 0..k {
                            let mut v = [0f32; TX];
                            if nx == TX && s == 1 {
                                let start = in_col(x0, kx);
                                v.copy_from_slice(&row[start..start + TX]);
                            } else {
                                for (t, vt) in v.iter_mut().enumerate().take(nx) {
                                    *vt = row[in_col(x0 + t, kx)];
                                }
                            }
                            let widx = ci * k * k + ky * k + kx;
                            for (j, a) in acc.iter_mut().enumerate().take(nc) {
                                let wv = self.weight[(co + j) * per_out + widx];
                                for t in 0..TX {
                                    a[t] += wv * v[t];
                                }
                            }
                        }
                    }
                }
                for (j, a) in acc.iter().enumerate().take(nc) {
                    let out = &mut rows[(co + j) * (w + 2) + 1 + x0..][..nx];
                    for (o, &v) in out.iter_mut().zip(a.iter()) {
                        *o = if self.relu { v.max(0.0) } else { v };
                    }
                }
                x0 += TX;
            }
            co += TC;
        }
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

/// Runs `f` compiled for AVX2 + FMA where the CPU has them (same source, wider vectors).
#[inline(always)]
fn dispatch<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx2,fma")]
        unsafe fn with_avx2<R>(f: impl FnOnce() -> R) -> R {
            f()
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: the features `with_avx2` is compiled for were detected just above.
            return unsafe { with_avx2(f) };
        }
    }
    f()
}

/// The network as plain folded convolutions.
#[derive(Clone, Debug)]
pub struct FastNet {
    encoder: [Conv; 8],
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
            encoder: [
                Conv::folded(&n.down1, 2),
                Conv::folded(&n.level1, 1),
                Conv::folded(&n.down2, 2),
                Conv::folded(&n.level2, 1),
                Conv::folded(&n.down3, 2),
                Conv::folded(&n.level3, 1),
                Conv::folded(&n.down4, 2),
                Conv::folded(&n.level4, 1),
            ],
            project4: Conv::pointwise(&n.project4),
            up3: Conv::folded(&n.up3, 1),
            project3: Conv::pointwise(&n.project3),
            up2: Conv::folded(&n.up2, 1),
            project2: Conv::pointwise(&n.project2),
            up1: Conv::folded(&n.up1, 1),
            head: Conv::pointwise(&n.head),
        }
    }

    /// `3 x h x w` normalised input planes to the output planes (`channels x h/2 x w/2`).
    pub fn forward(&self, input: &[f32], w: usize, h: usize) -> Vec<f32> {
        let mut x = Map::zeros(3, h, w);
        for c in 0..3 {
            for y in 0..h {
                let start = ((y + 1) * 3 + c) * (w + 2) + 1;
                x.data[start..start + w].copy_from_slice(&input[(c * h + y) * w..(c * h + y + 1) * w]);
            }
        }
        let e = &self.encoder;
        let f1 = e[1].apply(&e[0].apply(&x));
        let f2 = e[3].apply(&e[2].apply(&f1));
        let f3 = e[5].apply(&e[4].apply(&f2));
        let f4 = e[7].apply(&e[6].apply(&f3));
        let u3 = self.up3.apply(&upsample_add(&self.project4.apply(&f4), &f3));
        let u2 = self.up2.apply(&upsample_add(&self.project3.apply(&u3), &f2));
        let u1 = self.up1.apply(&upsample_add(&self.project2.apply(&u2), &f1));
        let out = self.head.apply(&u1);
        let (oh, ow) = (out.h, out.w);
        let mut planes = vec![0f32; out.c * oh * ow];
        for c in 0..out.c {
            for y in 0..oh {
                planes[(c * oh + y) * ow..(c * oh + y + 1) * ow].copy_from_slice(&out.row(y + 1, c)[1..ow + 1]);
            }
        }
        planes
    }
}
