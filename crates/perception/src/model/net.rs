//! The network: a small encoder-decoder (a U-Net with added rather than concatenated skips)
//! with one output map at 1/2 of its input resolution: per-pixel class logits for the tissues
//! and instruments, and per pixel and keypoint a nearness logit and an offset to the keypoint.
//!
//! Why this shape: the tissues need context (a gallbladder is told from liver by colour over a
//! large area and by the raised ridge), so the encoder goes down to 1/16 of the input; masks and
//! keypoints need position, so skips bring back the fine levels. Additive skips keep the decoder
//! convolutions narrow, which is what makes the whole network run at camera rate on two CPU
//! cores. Everything is 3x3 convolution + batch norm + ReLU, which every burn backend runs well,
//! plus one image-wide context vector added to the deepest level.

use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, PaddingConfig2d};
use burn::prelude::*;
use burn::tensor::activation::relu;
use burn::tensor::module::interpolate;
use burn::tensor::ops::{InterpolateMode, InterpolateOptions};
use serde::{Deserialize, Serialize};

use super::instruments::InstrumentNet;
use super::OUTPUT_CHANNELS;

/// The network's shape, stored next to its weights.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct NetConfig {
    /// Channels of the four encoder levels (1/2, 1/4, 1/8 and 1/16 of the input).
    pub channels: [usize; 4],
    /// The input size the image is resized to, `[width, height]`; both divisible by 16.
    pub input_size: [usize; 2],
}

impl Default for NetConfig {
    fn default() -> Self {
        Self {
            channels: [16, 24, 40, 64],
            input_size: [320, 256],
        }
    }
}

impl NetConfig {
    /// The output map's size `[width, height]` (half the input).
    pub(crate) fn output_size(&self) -> [usize; 2] {
        [self.input_size[0] / 2, self.input_size[1] / 2]
    }

    /// Checks what a configuration read from a file must satisfy.
    pub fn check(&self) -> Result<(), String> {
        if self.channels.iter().any(|&c| c == 0 || c > 512) {
            return Err(format!("channels {:?}: each must be in 1..=512", self.channels));
        }
        let [w, h] = self.input_size;
        if w == 0 || h == 0 || w % 16 != 0 || h % 16 != 0 || w > 4096 || h > 4096 {
            return Err(format!(
                "input_size {:?}: both must be positive multiples of 16, at most 4096",
                self.input_size
            ));
        }
        Ok(())
    }
}

/// 3x3 convolution, batch norm, ReLU.
#[derive(Module, Debug)]
pub struct ConvBnRelu {
    pub(crate) conv: Conv2d,
    pub(crate) norm: BatchNorm,
}

impl ConvBnRelu {
    pub(crate) fn new(channels_in: usize, channels_out: usize, stride: usize, device: &Device) -> Self {
        Self {
            conv: Conv2dConfig::new([channels_in, channels_out], [3, 3])
                .with_stride([stride, stride])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .with_bias(false)
                .init(device),
            norm: BatchNormConfig::new(channels_out).init(device),
        }
    }

    /// With [`super::conv3x3`]'s kernels for the convolution (the weights stay burn's
    /// `Conv2d`, so model files and the inference path are those of burn's convolution);
    /// burn's own in a build without training.
    pub(crate) fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        #[cfg(feature = "train")]
        let y = super::conv3x3::conv3x3(x, self.conv.weight.val(), self.conv.stride[0]);
        #[cfg(not(feature = "train"))]
        let y = self.conv.forward(x);
        relu(self.norm.forward(y))
    }
}

/// 1x1 convolution (channel projection).
pub(crate) fn pointwise(channels_in: usize, channels_out: usize, device: &Device) -> Conv2d {
    Conv2dConfig::new([channels_in, channels_out], [1, 1]).init(device)
}

/// A 1x1 convolution made by [`pointwise`] applied to `x`, as a matrix product over each
/// image's pixels. Why: burn's convolution computes even a 1x1 one's weight gradient as a
/// convolution over every pixel of the batch; as a product, one whole-image training step
/// took 435-621 ms against 525-690 (`--example model_speed`, 2026-12-18, with
/// [`super::conv3x3`] for the 3x3 ones in both).
pub(crate) fn apply_pointwise(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    let [b, ci, h, w] = x.dims();
    let weight = conv.weight.val();
    let co = weight.dims()[0];
    let y = weight.reshape([1, co, ci]).matmul(x.reshape([b, ci, h * w]));
    let y = match &conv.bias {
        Some(bias) => y + bias.val().reshape([1, co, 1]),
        None => y,
    };
    y.reshape([b, co, h, w])
}

/// Nearest-neighbour upsampling by two.
pub(crate) fn upsample2(x: Tensor<4>) -> Tensor<4> {
    let [_, _, h, w] = x.dims();
    interpolate(
        x,
        InterpolateOptions::new(InterpolateMode::Nearest).with_output_size([h * 2, w * 2]),
    )
}

/// The tissue-and-instrument network.
#[derive(Module, Debug)]
pub struct Net {
    pub(crate) down1: ConvBnRelu,
    pub(crate) level1: ConvBnRelu,
    pub(crate) down2: ConvBnRelu,
    pub(crate) level2: ConvBnRelu,
    pub(crate) down3: ConvBnRelu,
    pub(crate) level3: ConvBnRelu,
    pub(crate) down4: ConvBnRelu,
    pub(crate) level4: ConvBnRelu,
    pub(crate) context: Conv2d,
    pub(crate) project4: Conv2d,
    pub(crate) up3: ConvBnRelu,
    pub(crate) project3: Conv2d,
    pub(crate) up2: ConvBnRelu,
    pub(crate) project2: Conv2d,
    pub(crate) up1: ConvBnRelu,
    pub(crate) head: Conv2d,
}

/// A model: the whole-image network and its instrument stage (see [`super::instruments`]).
/// In model files the stage's tensors are named `instruments.*` and the image network's have
/// no prefix (see [`super::weights`]).
#[derive(Module, Debug)]
pub struct Model {
    pub image: Net,
    pub stage: InstrumentNet,
}

impl Net {
    /// A freshly initialised network (weights drawn from the device's seeded generator).
    pub fn new(config: &NetConfig, device: &Device) -> Self {
        let [c1, c2, c3, c4] = config.channels;
        Self {
            down1: ConvBnRelu::new(3, c1, 2, device),
            level1: ConvBnRelu::new(c1, c1, 1, device),
            down2: ConvBnRelu::new(c1, c2, 2, device),
            level2: ConvBnRelu::new(c2, c2, 1, device),
            down3: ConvBnRelu::new(c2, c3, 2, device),
            level3: ConvBnRelu::new(c3, c3, 1, device),
            down4: ConvBnRelu::new(c3, c4, 2, device),
            level4: ConvBnRelu::new(c4, c4, 1, device),
            context: pointwise(c4, c4, device),
            project4: pointwise(c4, c3, device),
            up3: ConvBnRelu::new(c3, c3, 1, device),
            project3: pointwise(c3, c2, device),
            up2: ConvBnRelu::new(c2, c2, 1, device),
            project2: pointwise(c2, c1, device),
            up1: ConvBnRelu::new(c1, c1, 1, device),
            head: pointwise(c1, OUTPUT_CHANNELS, device),
        }
    }

    /// `[batch, 3, H, W]` normalised images to `[batch, OUTPUT_CHANNELS, H/2, W/2]`: class
    /// logits first, then the keypoint nearness logits, then the keypoint offsets.
    pub fn forward(&self, images: Tensor<4>) -> Tensor<4> {
        let f1 = self.level1.forward(self.down1.forward(images));
        let f2 = self.level2.forward(self.down2.forward(f1.clone()));
        let f3 = self.level3.forward(self.down3.forward(f2.clone()));
        let f4 = self.level4.forward(self.down4.forward(f3.clone()));
        // Scene context: the image's mean deepest features, projected and added everywhere
        // (a white gallbladder and chicken skin look alike; the tissue next to them does not).
        let dims = f4.dims();
        let context = relu(apply_pointwise(&self.context, f4.clone().mean_dim(2).mean_dim(3)));
        let f4 = f4 + context.expand(dims);
        let u3 = self.up3.forward(upsample2(apply_pointwise(&self.project4, f4)) + f3);
        let u2 = self.up2.forward(upsample2(apply_pointwise(&self.project3, u3)) + f2);
        let u1 = self.up1.forward(upsample2(apply_pointwise(&self.project2, u2)) + f1);
        apply_pointwise(&self.head, u1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pointwise_product_is_burns_1x1_convolution() {
        let device = super::super::default_device();
        let conv = pointwise(5, 3, &device);
        let values: Vec<f32> = (0..2 * 5 * 4 * 6)
            .map(|i| ((i * 37 % 23) as f32 - 11.0) / 7.0)
            .collect();
        let x = Tensor::<4>::from_data(TensorData::new(values, [2, 5, 4, 6]), &device);
        let ours = apply_pointwise(&conv, x.clone())
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let burns = conv.forward(x).into_data().try_to_vec::<f32>().unwrap();
        assert_eq!(ours.len(), burns.len());
        for (a, b) in ours.iter().zip(&burns) {
            assert!((a - b).abs() < 1e-5, "{a} against burn's {b}");
        }
    }
}
