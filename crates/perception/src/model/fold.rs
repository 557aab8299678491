//! From burn's trained networks to [`super::kernels`]' plain folded convolutions: each batch
//! norm folded into its convolution with its running statistics (`w' = w g / sqrt(v + e)`,
//! `b' = b - m g / sqrt(v + e)`). The one place inference touches burn's tensors.

use burn::prelude::*;

use super::instruments::InstrumentNet;
use super::kernels::{Conv, FastInstrumentNet, FastNet};
use super::net::{ConvBnRelu, Net};

fn values(t: Tensor<1>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 tensor")
}

fn values4(t: Tensor<4>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 tensor")
}

impl Conv {
    pub(crate) fn folded(block: &ConvBnRelu, stride: usize) -> Self {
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

    pub(crate) fn pointwise(conv: &burn::nn::conv::Conv2d) -> Self {
        let [cout, cin, _, _] = conv.weight.val().dims();
        let bias = conv
            .bias
            .as_ref()
            .map(|b| values(b.val()))
            .unwrap_or_else(|| vec![0.0; cout]);
        Self::linear(values4(conv.weight.val()), bias, cin, 1, 1)
    }
}

/// An encoder of four levels, each a stride-2 convolution then a stride-1 one, folded.
fn folded_encoder(blocks: [&ConvBnRelu; 8]) -> [Conv; 8] {
    std::array::from_fn(|i| Conv::folded(blocks[i], if i % 2 == 0 { 2 } else { 1 }))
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
            mask: [
                Conv::pointwise(&n.mask.project2),
                Conv::folded(&n.mask.up1, 1),
                Conv::pointwise(&n.mask.logits),
            ],
            crop_size: n.crop_size,
        }
    }
}
