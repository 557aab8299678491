//! The 3x3 convolutions of training (padding 1, stride 1 or 2, no bias: those of every
//! [`super::net::ConvBnRelu`]) as one burn operation with its own forward and backward
//! kernels on the flex CPU backend.
//!
//! Why: in a training step most of the time goes to burn's convolutions, forward and
//! backward. Burn's flex backend computes a weight gradient as a convolution whose kernel is
//! the whole output gradient, an input gradient as a transposed convolution, and a forward
//! pass after a single-threaded copy of the input into channels-last order.
//!
//! Here:
//! - the forward pass runs the inference path's direct convolution ([`super::fast`]);
//! - the input gradient of a stride-1 convolution is that convolution of the output
//!   gradient, with the kernel turned half round and its channels swapped; that of a
//!   stride-2 one is a 1x1 convolution giving what each tap takes from each output pixel,
//!   added where the tap read it;
//! - the weight gradient sums the output gradient times the input over the batch's pixels,
//!   each weight's terms in one fixed order whatever the number of threads (so training stays
//!   deterministic), eight partial sums at a time in AVX2 registers.
//!
//! Measured on 2026-12-18 (`cargo run --release -p dissect-perception --example conv_speed`,
//! forward and backward of every 3x3 layer shape in one training step, nothing else running,
//! two runs): the whole-image network's 486-508 ms took 258-262 (1.9x), the instrument
//! stage's 128-139 ms took 82-90 (1.5-1.6x), outputs and gradients within 2e-6 of burn's
//! relative to their largest value. On maps under [`MIN_OUTPUT_PIXELS`] burn's was the faster
//! and is kept. One whole-image training step (`--example model_speed`) took 435-621 ms
//! against 783-927 with burn's convolutions (3x3 and 1x1, see `net::apply_pointwise`).
//!
//! Both networks train with it since 2026-12-18 (the shipped model was trained again with
//! it; `crates/perception/MODEL_HISTORY.md`'s "Training time" gives the times before and after).
//!
//! Other backends (the GPU ones) keep burn's convolution ([`conv3x3`] picks).
//!
//! ```
//! use burn::prelude::*;
//! use perception::model::conv3x3::conv3x3;
//!
//! let device = perception::model::default_device();
//! let x = Tensor::<4>::ones([1, 2, 32, 32], &device);
//! let w = Tensor::<4>::ones([3, 2, 3, 3], &device);
//! let y = conv3x3(x, w, 2);
//! assert_eq!(y.dims(), [1, 3, 16, 16]);
//! // The top-left output sees 2 x 2 input pixels in each of 2 channels.
//! assert_eq!(y.into_data().try_to_vec::<f32>().unwrap()[0], 8.0);
//! ```

use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Backend as BurnBackend, Flex};
use burn::prelude::*;
use burn::tensor::module::conv2d;
use burn::tensor::ops::ConvOptions;
use burn_autodiff::checkpoint::base::Checkpointer;
use burn_autodiff::checkpoint::strategy::CheckpointStrategy;
use burn_autodiff::grads::Gradients;
use burn_autodiff::ops::{Backward, Ops, OpsKind};
use burn_autodiff::{Autodiff, NodeId};
use rayon::prelude::*;

use super::kernels::{Conv, Map};

/// The operation, on a backend's primitives.
#[backend_extension(Flex, Autodiff)]
pub trait Conv3x3Ops: BurnBackend {
    /// `x`: `[batch, cin, h, w]`, `weight`: `[cout, cin, 3, 3]`; padding 1; `[batch, cout,
    /// h', w']` out, `h' = (h - 1) / stride + 1`.
    fn conv3x3(x: FloatTensor<Self>, weight: FloatTensor<Self>, stride: usize) -> FloatTensor<Self>;
}

/// Its gradients, on the backend the autodiff one wraps.
pub trait Conv3x3Grads: Conv3x3Ops {
    /// The gradient of the input of shape `x_dims` from that of the output.
    fn conv3x3_x_grad(
        grad: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        stride: usize,
        x_dims: [usize; 4],
    ) -> FloatTensor<Self>;
    /// The gradient of the weight from the input and the output's gradient.
    fn conv3x3_weight_grad(x: FloatTensor<Self>, grad: FloatTensor<Self>, stride: usize) -> FloatTensor<Self>;
}

/// Output pixels below which burn's convolution is the faster (`conv_speed`, 2026-12-18: with
/// the stage's outputs of 12x12 and 6x6 pixels ours took 0.9-2.1 times burn's time, with
/// 16x20 and larger 0.4-1.0 times).
pub(crate) const MIN_OUTPUT_PIXELS: usize = 256;

/// A 3x3 convolution with padding 1 and no bias, differentiable: this module's kernels on the
/// flex backend for the shapes they handle (stride 1, or 2 on an even-sized input; `f32`) with
/// at least [`MIN_OUTPUT_PIXELS`] output pixels, burn's `conv2d` elsewhere.
pub fn conv3x3(x: Tensor<4>, weight: Tensor<4>, stride: usize) -> Tensor<4> {
    let [_, _, h, w] = x.dims();
    let shape_handled = stride == 1 || (stride == 2 && h % 2 == 0 && w % 2 == 0);
    let large = h.div_ceil(stride.max(1)) * w.div_ceil(stride.max(1)) >= MIN_OUTPUT_PIXELS;
    let handled = shape_handled && large && x.dtype() == burn::tensor::DType::F32 && is_flex(&x.device());
    if !handled {
        return conv2d(x, weight, None, ConvOptions::new([stride, stride], [1, 1], [1, 1], 1));
    }
    Tensor::from_dispatch(<burn::backend::Dispatch as Conv3x3Ops>::conv3x3(
        x.into_dispatch(),
        weight.into_dispatch(),
        stride,
    ))
}

/// Whether `device` is the flex CPU backend (with or without autodiff).
fn is_flex(device: &Device) -> bool {
    use burn::backend::DispatchDevice;
    match device.as_dispatch() {
        DispatchDevice::Flex(_) => true,
        DispatchDevice::Autodiff(inner) => matches!(**inner, DispatchDevice::Flex(_)),
        #[allow(unreachable_patterns)]
        _ => false,
    }
}

fn dims4(dims: &[usize]) -> [usize; 4] {
    dims.try_into().expect("a 4-dimensional tensor")
}

fn values(t: &<Flex as burn::backend::BackendTypes>::FloatTensorPrimitive) -> Vec<f32> {
    t.to_contiguous().storage::<f32>().to_vec()
}

fn tensor(values: Vec<f32>, dims: [usize; 4]) -> FloatTensor<Flex> {
    burn::backend::flex::FlexTensor::from_data(TensorData::new(values, dims))
}

/// The weight turned half round with input and output channels swapped:
/// `w'[ci][co][ky][kx] = w[co][ci][2 - ky][2 - kx]`.
fn turned_weight(w: &[f32], cout: usize, cin: usize) -> Vec<f32> {
    let mut out = vec![0f32; w.len()];
    for co in 0..cout {
        for ci in 0..cin {
            for k in 0..9 {
                out[(ci * cout + co) * 9 + 8 - k] = w[(co * cin + ci) * 9 + k];
            }
        }
    }
    out
}

/// Applies `conv` to each of `batch` images of `c x h x w` planes.
fn convolve_batch(conv: &Conv, planes: &[f32], batch: usize, c: usize, h: usize, w: usize) -> Vec<f32> {
    let per = c * h * w;
    // Images side by side (each image's rows too: small maps have too few rows to share).
    let outs: Vec<Vec<f32>> = (0..batch)
        .into_par_iter()
        .map(|b| {
            conv.apply(&Map::from_planes(&planes[b * per..(b + 1) * per], c, h, w))
                .planes()
        })
        .collect();
    outs.concat()
}

impl Conv3x3Ops for Flex {
    fn conv3x3(x: FloatTensor<Self>, weight: FloatTensor<Self>, stride: usize) -> FloatTensor<Self> {
        let [batch, cin, h, w] = dims4(x.layout().shape());
        let [cout, wcin, kh, kw] = dims4(weight.layout().shape());
        assert!(
            wcin == cin && kh == 3 && kw == 3,
            "conv3x3: weight {:?} for input {:?}",
            weight.layout().shape(),
            x.layout().shape()
        );
        let conv = Conv::plain(values(&weight), cout, cin, 3, stride);
        let out = convolve_batch(&conv, &values(&x), batch, cin, h, w);
        tensor(out, [batch, cout, h.div_ceil(stride), w.div_ceil(stride)])
    }
}

impl Conv3x3Grads for Flex {
    fn conv3x3_x_grad(
        grad: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        stride: usize,
        [batch, cin, h, w]: [usize; 4],
    ) -> FloatTensor<Self> {
        let [_, cout, gh, gw] = dims4(grad.layout().shape());
        let weight = values(&weight);
        let g = values(&grad);
        if stride == 1 {
            let turned = Conv::plain(turned_weight(&weight, cout, cin), cin, cout, 3, 1);
            return tensor(convolve_batch(&turned, &g, batch, cout, h, w), [batch, cin, h, w]);
        }
        // Stride 2: what each tap takes from each output pixel's gradient (a 1x1 convolution
        // to nine planes per input channel), added where the tap read it.
        let mut by_tap = vec![0f32; 9 * cin * cout];
        for co in 0..cout {
            for ci in 0..cin {
                for k in 0..9 {
                    by_tap[(k * cin + ci) * cout + co] = weight[(co * cin + ci) * 9 + k];
                }
            }
        }
        let taps = Conv::plain(by_tap, 9 * cin, cout, 1, 1);
        let planes = convolve_batch(&taps, &g, batch, cout, gh, gw);
        let mut out = vec![0f32; batch * cin * h * w];
        out.par_chunks_mut(h * w).enumerate().for_each(|(bc, plane)| {
            let (b, ci) = (bc / cin, bc % cin);
            for k in 0..9 {
                let (ky, kx) = (k / 3, k % 3);
                let src = &planes[((b * 9 + k) * cin + ci) * gh * gw..][..gh * gw];
                for oy in 0..gh {
                    let Some(y) = (2 * oy + ky).checked_sub(1).filter(|&y| y < h) else {
                        continue;
                    };
                    let row = &mut plane[y * w..][..w];
                    for ox in 0..gw {
                        if let Some(x) = (2 * ox + kx).checked_sub(1).filter(|&x| x < w) {
                            row[x] += src[oy * gw + ox];
                        }
                    }
                }
            }
        });
        tensor(out, [batch, cin, h, w])
    }

    fn conv3x3_weight_grad(x: FloatTensor<Self>, grad: FloatTensor<Self>, stride: usize) -> FloatTensor<Self> {
        let [batch, cin, h, w] = dims4(x.layout().shape());
        let [_, cout, gh, gw] = dims4(grad.layout().shape());
        let xs = values(&x);
        let maps: Vec<Map> = (0..batch)
            .into_par_iter()
            .map(|b| Map::from_planes(&xs[b * cin * h * w..][..cin * h * w], cin, h, w))
            .collect();
        let g = values(&grad);
        let shape = GradShape { cout, gh, gw, stride };
        // One task per input channel: each weight's sum is one task's, in one order.
        let per_ci: Vec<Vec<f32>> = (0..cin)
            .into_par_iter()
            .map(|ci| weight_grad_of_channel(&maps, &g, ci, shape))
            .collect();
        let mut out = vec![0f32; cout * cin * 9];
        for (ci, sums) in per_ci.iter().enumerate() {
            for co in 0..cout {
                out[(co * cin + ci) * 9..][..9].copy_from_slice(&sums[co * 9..][..9]);
            }
        }
        tensor(out, [cout, cin, 3, 3])
    }
}

/// The output gradient's shape and the stride, for [`weight_grad_of_channel`].
#[derive(Clone, Copy)]
struct GradShape {
    cout: usize,
    gh: usize,
    gw: usize,
    stride: usize,
}

/// Lanes of the weight gradient's partial sums.
const LANES: usize = 8;
/// Output channels whose sums one pass over a row of taps updates.
const CO_BLOCK: usize = 4;

/// Output pixels whose taps [`weight_grad_of_channel`] gathers at a time (whole rows, at
/// least one): long enough for the vector loop, short enough to stay in cache.
const PIXELS_PER_PASS: usize = 2048;

/// `dW[co][ci][ky][kx]` for every `co` and tap (`[cout][9]`): the sum over images `b` and
/// output pixels of `g[b][co][oy][ox] x[b][ci][s oy + ky - 1][s ox + kx - 1]`, kept as
/// [`LANES`] partial sums (pixel `p` of a pass in lane `p % LANES`) added up at the end. Each
/// pass gathers a band of rows' nine taps into contiguous runs, so that the sums run over
/// whole bands whatever the width (the stage's deepest maps are six pixels wide).
fn weight_grad_of_channel(maps: &[Map], g: &[f32], ci: usize, shape: GradShape) -> Vec<f32> {
    let GradShape { cout, gh, gw, stride } = shape;
    let rows_per_pass = (PIXELS_PER_PASS / gw).clamp(1, gh);
    let mut lanes = vec![[0f32; LANES]; cout * 9];
    let mut taps = vec![0f32; 9 * rows_per_pass * gw];
    #[cfg(target_arch = "x86_64")]
    let avx2 = super::kernels::avx2_available();
    for (b, map) in maps.iter().enumerate() {
        for oy0 in (0..gh).step_by(rows_per_pass) {
            let rows = rows_per_pass.min(gh - oy0);
            let len = rows * gw;
            for k in 0..9 {
                let (ky, kx) = (k / 3, k % 3);
                let run = &mut taps[k * len..][..len];
                for r in 0..rows {
                    let row = map.row(stride * (oy0 + r) + ky, ci);
                    for (ox, t) in run[r * gw..][..gw].iter_mut().enumerate() {
                        *t = row[stride * ox + kx];
                    }
                }
            }
            for co0 in (0..cout).step_by(CO_BLOCK) {
                let n = CO_BLOCK.min(cout - co0);
                let g_block: [&[f32]; CO_BLOCK] =
                    std::array::from_fn(|j| &g[((b * cout + co0 + j.min(n - 1)) * gh + oy0) * gw..][..len]);
                for ky in 0..3 {
                    let mut acc = [[[0f32; LANES]; 3]; CO_BLOCK];
                    for j in 0..n {
                        acc[j] = std::array::from_fn(|kx| lanes[(co0 + j) * 9 + ky * 3 + kx]);
                    }
                    let row_taps: [&[f32]; 3] = std::array::from_fn(|kx| &taps[(ky * 3 + kx) * len..][..len]);
                    #[cfg(target_arch = "x86_64")]
                    if avx2 {
                        // SAFETY: AVX2 and FMA are there (checked above).
                        unsafe { accumulate_avx2(&mut acc, &g_block, &row_taps) };
                    } else {
                        accumulate(&mut acc, &g_block, &row_taps);
                    }
                    #[cfg(not(target_arch = "x86_64"))]
                    accumulate(&mut acc, &g_block, &row_taps);
                    for j in 0..n {
                        for kx in 0..3 {
                            lanes[(co0 + j) * 9 + ky * 3 + kx] = acc[j][kx];
                        }
                    }
                }
            }
        }
    }
    lanes.iter().map(|l| l.iter().sum()).collect()
}

/// Adds `g_block[j][p] taps[kx][p]` into lane `p % LANES` of `acc[j][kx]`, portably.
#[inline(always)]
fn accumulate(acc: &mut [[[f32; LANES]; 3]; CO_BLOCK], g_block: &[&[f32]; CO_BLOCK], taps: &[&[f32]; 3]) {
    for p in 0..taps[0].len() {
        let lane = p % LANES;
        for (j, a) in acc.iter_mut().enumerate() {
            let gv = g_block[j][p];
            for (kx, ak) in a.iter_mut().enumerate() {
                ak[lane] += gv * taps[kx][p];
            }
        }
    }
}

/// [`accumulate`] with AVX2 and fused multiply-adds: twelve accumulators in registers, each
/// vector of taps loaded serving four channels.
///
/// # Safety
/// The CPU must have AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn accumulate_avx2(acc: &mut [[[f32; LANES]; 3]; CO_BLOCK], g_block: &[&[f32]; CO_BLOCK], taps: &[&[f32]; 3]) {
    use std::arch::x86_64::*;
    let len = taps[0].len();
    let mut v: [[__m256; 3]; CO_BLOCK] =
        std::array::from_fn(|j| std::array::from_fn(|kx| _mm256_loadu_ps(acc[j][kx].as_ptr())));
    let full = len / LANES * LANES;
    let mut p = 0;
    while p < full {
        let t: [__m256; 3] = std::array::from_fn(|kx| _mm256_loadu_ps(taps[kx][p..][..LANES].as_ptr()));
        for j in 0..CO_BLOCK {
            let gv = _mm256_loadu_ps(g_block[j][p..][..LANES].as_ptr());
            for kx in 0..3 {
                v[j][kx] = _mm256_fmadd_ps(gv, t[kx], v[j][kx]);
            }
        }
        p += LANES;
    }
    for j in 0..CO_BLOCK {
        for kx in 0..3 {
            _mm256_storeu_ps(acc[j][kx].as_mut_ptr(), v[j][kx]);
        }
    }
    for p in full..len {
        let lane = p % LANES;
        for (j, a) in acc.iter_mut().enumerate() {
            let gv = g_block[j][p];
            for (kx, ak) in a.iter_mut().enumerate() {
                ak[lane] = gv.mul_add(taps[kx][p], ak[lane]);
            }
        }
    }
}

impl<B: Conv3x3Grads, C: CheckpointStrategy> Conv3x3Ops for Autodiff<B, C> {
    fn conv3x3(x: FloatTensor<Self>, weight: FloatTensor<Self>, stride: usize) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct Conv3x3Backward;

        impl<B: Conv3x3Grads> Backward<B, 2> for Conv3x3Backward {
            type State = (NodeId, NodeId, usize);

            fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, checkpointer: &mut Checkpointer) {
                let [node_x, node_weight] = ops.parents;
                let grad = grads.consume::<B>(&ops.node);
                let (x_state, weight_state, stride) = ops.state;
                let x = checkpointer.retrieve_node_output::<B::FloatTensorPrimitive>(x_state);
                let weight = checkpointer.retrieve_node_output::<B::FloatTensorPrimitive>(weight_state);
                if let Some(node) = node_x {
                    let dims: [usize; 4] = burn::backend::TensorMetadata::shape(&x).dims();
                    grads.register::<B>(node.id, B::conv3x3_x_grad(grad.clone(), weight, stride, dims));
                }
                if let Some(node) = node_weight {
                    grads.register::<B>(node.id, B::conv3x3_weight_grad(x, grad, stride));
                }
            }
        }

        let (xp, wp) = (x.primitive().clone(), weight.primitive().clone());
        match Conv3x3Backward
            .prepare::<C>([x.node(), weight.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let x_state = prep.checkpoint(&x);
                let weight_state = prep.checkpoint(&weight);
                prep.finish((x_state, weight_state, stride), B::conv3x3(xp, wp, stride))
            }
            OpsKind::UnTracked(prep) => prep.finish(B::conv3x3(xp, wp, stride)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Output, input gradient and weight gradient of `conv` on seeded random tensors (drawn
    /// here: the device's generator is shared by tests running side by side), with a loss that
    /// weighs every output differently.
    fn run(
        conv: impl Fn(Tensor<4>, Tensor<4>) -> Tensor<4>,
        [b, ci, co, h, w]: [usize; 5],
        seed: u64,
    ) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        use rand::{Rng, SeedableRng};
        let device = super::super::default_device().autodiff();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut random = |dims: [usize; 4], scale: f32| {
            let n = dims.iter().product();
            let values: Vec<f32> = (0..n).map(|_| scale * (rng.random::<f32>() - 0.5)).collect();
            Tensor::<4>::from_data(TensorData::new(values, dims), &device)
        };
        let x = random([b, ci, h, w], 2.0).require_grad();
        let weight = random([co, ci, 3, 3], 0.6).require_grad();
        let y = conv(x.clone(), weight.clone());
        let probe = random(y.dims(), 2.0);
        let grads = (y.clone() * probe).sum().backward();
        let v = |t: Tensor<4>| t.into_data().try_to_vec::<f32>().expect("f32");
        (
            v(y.inner()),
            v(x.grad(&grads).expect("input gradient")),
            v(weight.grad(&grads).expect("weight gradient")),
        )
    }

    fn assert_close(a: &[f32], b: &[f32], what: &str) {
        assert_eq!(a.len(), b.len(), "{what}: lengths");
        let scale = a.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-6);
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!((x - y).abs() <= 1e-5 * scale, "{what}[{i}]: {x} against burn's {y}");
        }
    }

    #[test]
    fn the_kernels_compute_what_burns_convolution_computes() {
        // Channel counts off the kernels' blocks of four and eight, widths off their vectors,
        // bands of rows split across passes; both strides.
        for (shape, stride) in [
            ([2, 3, 5, 18, 22], 1),
            ([2, 5, 6, 40, 46], 2),
            ([1, 4, 8, 70, 40], 1),
            ([3, 7, 4, 36, 34], 2),
        ] {
            let ours = run(|x, w| conv3x3(x, w, stride), shape, 7);
            let theirs = run(
                |x, w| conv2d(x, w, None, ConvOptions::new([stride, stride], [1, 1], [1, 1], 1)),
                shape,
                7,
            );
            let what = format!("{shape:?} stride {stride}");
            assert_close(&ours.0, &theirs.0, &format!("{what} output"));
            assert_close(&ours.1, &theirs.1, &format!("{what} input gradient"));
            assert_close(&ours.2, &theirs.2, &format!("{what} weight gradient"));
        }
    }

    #[test]
    fn small_maps_and_odd_strided_sizes_take_burns_convolution() {
        // 9 x 9 output pixels, and a stride-2 input of odd height: burn's own (equal bits).
        for (shape, stride) in [([1, 2, 3, 9, 9], 1), ([1, 2, 3, 33, 40], 2)] {
            let ours = run(|x, w| conv3x3(x, w, stride), shape, 3);
            let theirs = run(
                |x, w| conv2d(x, w, None, ConvOptions::new([stride, stride], [1, 1], [1, 1], 1)),
                shape,
                3,
            );
            assert_eq!(ours, theirs, "{shape:?} stride {stride}");
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_portable_weight_gradient_sums_what_the_avx2_one_sums() {
        if !super::super::kernels::avx2_available() {
            return;
        }
        // 29 pixels: three vectors and a tail.
        let len = 29;
        let value = |i: usize| ((i * 37 % 23) as f32 - 11.0) / 7.0;
        let g: Vec<Vec<f32>> = (0..CO_BLOCK)
            .map(|j| (0..len).map(|p| value(p + 31 * j)).collect())
            .collect();
        let taps: Vec<Vec<f32>> = (0..3)
            .map(|kx| (0..len).map(|p| value(p * 3 + kx + 5)).collect())
            .collect();
        let g_block: [&[f32]; CO_BLOCK] = std::array::from_fn(|j| g[j].as_slice());
        let row_taps: [&[f32]; 3] = std::array::from_fn(|kx| taps[kx].as_slice());
        let start = std::array::from_fn(|j| std::array::from_fn(|kx| std::array::from_fn(|l| value(j + kx + l))));
        let (mut portable, mut avx2) = (start, start);
        accumulate(&mut portable, &g_block, &row_taps);
        // SAFETY: checked above.
        unsafe { accumulate_avx2(&mut avx2, &g_block, &row_taps) };
        for j in 0..CO_BLOCK {
            for kx in 0..3 {
                for l in 0..LANES {
                    let (a, b) = (portable[j][kx][l], avx2[j][kx][l]);
                    assert!((a - b).abs() < 1e-5, "[{j}][{kx}][{l}]: {a} against {b}");
                    let expected: f32 =
                        start[j][kx][l] + (l..len).step_by(LANES).map(|p| g[j][p] * taps[kx][p]).sum::<f32>();
                    assert!((a - expected).abs() < 1e-5, "[{j}][{kx}][{l}]: {a} against {expected}");
                }
            }
        }
    }

    #[test]
    fn the_weight_gradient_is_the_same_bits_every_time() {
        let shape = [4, 6, 8, 40, 48];
        let first = run(|x, w| conv3x3(x, w, 1), shape, 11);
        for _ in 0..3 {
            assert_eq!(run(|x, w| conv3x3(x, w, 1), shape, 11), first);
        }
    }
}
