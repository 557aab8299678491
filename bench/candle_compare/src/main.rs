//! The perception model's two networks trained and run on candle's CPU backend, and on burn
//! `flex` with burn's own layers, beside what `dissect vision train` runs (burn `flex` with
//! this project's training kernels): the same layers, batch sizes and input sizes, so that the
//! choice of backend recorded in `perception::model`'s docs rests on the real model rather
//! than on a toy network.
//!
//! Both mirrors are written out here layer for layer after `perception::model::net` and
//! `perception::model::instruments` (3x3 convolution + batch norm + ReLU, 1x1 projections,
//! nearest upsampling, additive skips, the stage's spatial softmax and mask head); candle's
//! 1x1 projections are matrix products, as ours are. Every step minimises the same stand-in
//! loss, built from every output (speed does not depend on what the loss means). Rounds
//! alternate between the three so that a change in the machine's pace falls on all of them.
//!
//! `cargo run --release -- [--rounds N] [--steps N]` in `bench/candle_compare`.

use std::time::Instant;

use burn::module::Module as _;
use burn::optim::{AdamConfig, GradientsParams};
use burn::prelude::Tensor as BurnTensor;
use burn::tensor::TensorData;
use candle_core::{DType, Device as CandleDevice, ModuleT, Tensor, D};
use candle_nn::{BatchNorm, Conv2d, Conv2dConfig, Optimizer as _, VarBuilder, VarMap};
use perception::model::fast::FastInstrumentNet;
use perception::model::instruments::{InstrumentConfig, InstrumentNet, CELL_PX, INSTRUMENT_CLASSES, TIP_KEYPOINTS};
use perception::model::train::{seeded_net, InstrumentTrainOptions, TrainOptions};
use perception::model::{default_device, NetConfig, Predictor, RgbView, KEYPOINT_COUNT, OUTPUT_CHANNELS};

type Result<T> = candle_core::Result<T>;

/// The same two networks on burn `flex` with burn's own layers throughout (`Conv2d` forward
/// for the 3x3 and the 1x1 convolutions), to tell what the backend gives from what this
/// project's training kernels (`perception::model::conv3x3`, the 1x1 products) add to it.
mod stock {
    use burn::nn::conv::{Conv2d, Conv2dConfig};
    use burn::nn::{BatchNorm, BatchNormConfig, PaddingConfig2d};
    use burn::prelude::*;
    use burn::tensor::activation::{log_softmax, relu};
    use burn::tensor::module::interpolate;
    use burn::tensor::ops::{InterpolateMode, InterpolateOptions};
    use perception::model::instruments::{InstrumentConfig, INSTRUMENT_CLASSES, TIP_KEYPOINTS};
    use perception::model::{NetConfig, KEYPOINT_COUNT, OUTPUT_CHANNELS};

    #[derive(Module, Debug)]
    pub struct ConvBnRelu {
        conv: Conv2d,
        norm: BatchNorm,
    }

    impl ConvBnRelu {
        fn new(channels_in: usize, channels_out: usize, stride: usize, device: &Device) -> Self {
            Self {
                conv: Conv2dConfig::new([channels_in, channels_out], [3, 3])
                    .with_stride([stride, stride])
                    .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                    .with_bias(false)
                    .init(device),
                norm: BatchNormConfig::new(channels_out).init(device),
            }
        }

        fn forward(&self, x: Tensor<4>) -> Tensor<4> {
            relu(self.norm.forward(self.conv.forward(x)))
        }
    }

    fn pointwise(channels_in: usize, channels_out: usize, device: &Device) -> Conv2d {
        Conv2dConfig::new([channels_in, channels_out], [1, 1]).init(device)
    }

    fn upsample2(x: Tensor<4>) -> Tensor<4> {
        let [_, _, h, w] = x.dims();
        interpolate(
            x,
            InterpolateOptions::new(InterpolateMode::Nearest).with_output_size([h * 2, w * 2]),
        )
    }

    #[derive(Module, Debug)]
    pub struct Encoder {
        layers: Vec<ConvBnRelu>,
    }

    impl Encoder {
        fn new([c1, c2, c3, c4]: [usize; 4], device: &Device) -> Self {
            let shape = [
                (3, c1, 2),
                (c1, c1, 1),
                (c1, c2, 2),
                (c2, c2, 1),
                (c2, c3, 2),
                (c3, c3, 1),
                (c3, c4, 2),
                (c4, c4, 1),
            ];
            Self {
                layers: shape
                    .iter()
                    .map(|&(i, o, s)| ConvBnRelu::new(i, o, s, device))
                    .collect(),
            }
        }

        fn forward(&self, x: Tensor<4>) -> [Tensor<4>; 4] {
            let level = |k: usize, x: Tensor<4>| self.layers[2 * k + 1].forward(self.layers[2 * k].forward(x));
            let f1 = level(0, x);
            let f2 = level(1, f1.clone());
            let f3 = level(2, f2.clone());
            let f4 = level(3, f3.clone());
            [f1, f2, f3, f4]
        }
    }

    #[derive(Module, Debug)]
    pub struct Net {
        encoder: Encoder,
        context: Conv2d,
        project4: Conv2d,
        up3: ConvBnRelu,
        project3: Conv2d,
        up2: ConvBnRelu,
        project2: Conv2d,
        up1: ConvBnRelu,
        head: Conv2d,
    }

    impl Net {
        pub fn new(config: &NetConfig, device: &Device) -> Self {
            let [c1, c2, c3, c4] = config.channels;
            Self {
                encoder: Encoder::new(config.channels, device),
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

        pub fn forward(&self, images: Tensor<4>) -> Tensor<4> {
            let [f1, f2, f3, f4] = self.encoder.forward(images);
            let dims = f4.dims();
            let context = relu(self.context.forward(f4.clone().mean_dim(2).mean_dim(3)));
            let f4 = f4 + context.expand(dims);
            let u3 = self.up3.forward(upsample2(self.project4.forward(f4)) + f3);
            let u2 = self.up2.forward(upsample2(self.project3.forward(u3)) + f2);
            let u1 = self.up1.forward(upsample2(self.project2.forward(u2)) + f1);
            self.head.forward(u1)
        }
    }

    #[derive(Module, Debug)]
    pub struct Stage {
        encoder: Encoder,
        project4: Conv2d,
        up3: ConvBnRelu,
        project3: Conv2d,
        up2: ConvBnRelu,
        keypoints: Conv2d,
        class: Conv2d,
        class_global: Conv2d,
        mask_project2: Conv2d,
        mask_up1: ConvBnRelu,
        mask_logits: Conv2d,
    }

    impl Stage {
        pub fn new(config: &InstrumentConfig, device: &Device) -> Self {
            let [c1, c2, c3, c4] = config.channels;
            Self {
                encoder: Encoder::new(config.channels, device),
                project4: pointwise(c4, c3, device),
                up3: ConvBnRelu::new(c3, c3, 1, device),
                project3: pointwise(c3, c2, device),
                up2: ConvBnRelu::new(c2, c2, 1, device),
                keypoints: pointwise(c2, KEYPOINT_COUNT, device),
                class: pointwise(c2, INSTRUMENT_CLASSES, device),
                class_global: pointwise(c4, INSTRUMENT_CLASSES, device),
                mask_project2: pointwise(c2, c1, device),
                mask_up1: ConvBnRelu::new(c1, c1, 1, device),
                mask_logits: pointwise(c1, 1, device),
            }
        }

        /// The stand-in loss of one batch (the same as the other two backends').
        pub fn loss(&self, crops: Tensor<4>, masked: usize) -> Tensor<1> {
            let [positions, log_probabilities, class_logits, mask_logits] = self.forward(crops, masked);
            positions.powi_scalar(2).mean() * 1e-3 - log_probabilities.mean()
                + class_logits.powi_scalar(2).mean()
                + mask_logits.powi_scalar(2).mean()
        }

        /// Keypoint positions, their maps' log-probabilities, class logits and mask logits.
        pub fn forward(&self, crops: Tensor<4>, masked: usize) -> [Tensor<3>; 4] {
            let [f1, f2, f3, f4] = self.encoder.forward(crops);
            let b = f4.dims()[0];
            let global = self
                .class_global
                .forward(f4.clone().mean_dim(3).mean_dim(2))
                .reshape([b, INSTRUMENT_CLASSES]);
            let u3 = self.up3.forward(upsample2(self.project4.forward(f4)) + f3);
            let u2 = self.up2.forward(upsample2(self.project3.forward(u3)) + f2);
            let n = masked.min(b);
            let u1 = self
                .mask_up1
                .forward(upsample2(self.mask_project2.forward(u2.clone().narrow(0, 0, n))) + f1.narrow(0, 0, n));
            let mask_logits = self.mask_logits.forward(u1);
            let maps = self.keypoints.forward(u2.clone());
            let [_, k, h, w] = maps.dims();
            let log_probabilities = log_softmax(maps.reshape([b, k, h * w]), 2);
            let probabilities = log_probabilities.clone().exp();
            let end_effector = probabilities.clone().narrow(1, 0, TIP_KEYPOINTS).mean_dim(1).detach();
            let class_map = self.class.forward(u2).reshape([b, INSTRUMENT_CLASSES, h * w]);
            let class_logits = (class_map * end_effector.expand([b, INSTRUMENT_CLASSES, h * w]))
                .sum_dim(2)
                .reshape([b, INSTRUMENT_CLASSES])
                + global;
            let device = probabilities.device();
            let grid = |along_x: bool| {
                let values = super::cell_centres(h, w, along_x);
                Tensor::<3>::from_data(TensorData::new(values, [1, 1, h * w]), &device).expand([b, k, h * w])
            };
            let x = (probabilities.clone() * grid(true)).sum_dim(2);
            let y = (probabilities * grid(false)).sum_dim(2);
            [
                Tensor::cat(vec![x, y], 2),
                log_probabilities,
                class_logits.unsqueeze(),
                mask_logits.reshape([0, 0, -1]),
            ]
        }
    }
}

/// 3x3 convolution (no bias), batch norm, ReLU: `perception::model::net::ConvBnRelu`.
struct ConvBnRelu {
    conv: Conv2d,
    norm: BatchNorm,
}

impl ConvBnRelu {
    fn new(vb: VarBuilder, channels_in: usize, channels_out: usize, stride: usize) -> Result<Self> {
        let config = Conv2dConfig {
            padding: 1,
            stride,
            ..Default::default()
        };
        Ok(Self {
            conv: candle_nn::conv2d_no_bias(channels_in, channels_out, 3, config, vb.pp("conv"))?,
            norm: candle_nn::batch_norm(channels_out, 1e-5, vb.pp("norm"))?,
        })
    }

    fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.norm.forward_t(&x.apply(&self.conv)?, train)?.relu()
    }
}

/// A 1x1 convolution with bias as a product over each image's pixels, as ours is
/// (`perception::model::net::apply_pointwise`).
struct Pointwise {
    weight: Tensor,
    bias: Tensor,
}

impl Pointwise {
    fn new(vb: VarBuilder, channels_in: usize, channels_out: usize) -> Result<Self> {
        let bound = 1.0 / (channels_in as f64).sqrt();
        let init = candle_nn::Init::Uniform { lo: -bound, up: bound };
        Ok(Self {
            weight: vb.get_with_hints((channels_out, channels_in), "weight", init)?,
            bias: vb.get_with_hints(channels_out, "bias", init)?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, ci, h, w) = x.dims4()?;
        let co = self.weight.dims()[0];
        self.weight
            .broadcast_matmul(&x.reshape((b, ci, h * w))?)?
            .broadcast_add(&self.bias.reshape((1, co, 1))?)?
            .reshape((b, co, h, w))
    }
}

/// Each keypoint map cell's centre in crop pixels along x or y, row after row (the grid of the
/// stage's soft-argmax, as `InstrumentNet::forward_masking` builds it).
fn cell_centres(h: usize, w: usize, along_x: bool) -> Vec<f32> {
    (0..h * w)
        .map(|c| {
            let cell = if along_x { c % w } else { c / w };
            (cell * CELL_PX) as f32 + CELL_PX as f32 / 2.0
        })
        .collect()
}

fn upsample2(x: &Tensor) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    x.upsample_nearest2d(h * 2, w * 2)
}

/// `perception::model::net::Net` without its instrument stage.
struct CandleNet {
    encoder: [ConvBnRelu; 8],
    context: Pointwise,
    project4: Pointwise,
    up3: ConvBnRelu,
    project3: Pointwise,
    up2: ConvBnRelu,
    project2: Pointwise,
    up1: ConvBnRelu,
    head: Pointwise,
}

/// The encoder both networks share: four levels, each a stride-2 convolution and one more.
fn encoder(vb: &VarBuilder, [c1, c2, c3, c4]: [usize; 4]) -> Result<[ConvBnRelu; 8]> {
    Ok([
        ConvBnRelu::new(vb.pp("down1"), 3, c1, 2)?,
        ConvBnRelu::new(vb.pp("level1"), c1, c1, 1)?,
        ConvBnRelu::new(vb.pp("down2"), c1, c2, 2)?,
        ConvBnRelu::new(vb.pp("level2"), c2, c2, 1)?,
        ConvBnRelu::new(vb.pp("down3"), c2, c3, 2)?,
        ConvBnRelu::new(vb.pp("level3"), c3, c3, 1)?,
        ConvBnRelu::new(vb.pp("down4"), c3, c4, 2)?,
        ConvBnRelu::new(vb.pp("level4"), c4, c4, 1)?,
    ])
}

/// The four levels' features.
fn encode(layers: &[ConvBnRelu; 8], x: &Tensor, train: bool) -> Result<[Tensor; 4]> {
    let level = |k: usize, x: &Tensor| layers[2 * k + 1].forward(&layers[2 * k].forward(x, train)?, train);
    let f1 = level(0, x)?;
    let f2 = level(1, &f1)?;
    let f3 = level(2, &f2)?;
    let f4 = level(3, &f3)?;
    Ok([f1, f2, f3, f4])
}

impl CandleNet {
    fn new(vb: VarBuilder, config: &NetConfig) -> Result<Self> {
        let [c1, c2, c3, c4] = config.channels;
        Ok(Self {
            encoder: encoder(&vb, config.channels)?,
            context: Pointwise::new(vb.pp("context"), c4, c4)?,
            project4: Pointwise::new(vb.pp("project4"), c4, c3)?,
            up3: ConvBnRelu::new(vb.pp("up3"), c3, c3, 1)?,
            project3: Pointwise::new(vb.pp("project3"), c3, c2)?,
            up2: ConvBnRelu::new(vb.pp("up2"), c2, c2, 1)?,
            project2: Pointwise::new(vb.pp("project2"), c2, c1)?,
            up1: ConvBnRelu::new(vb.pp("up1"), c1, c1, 1)?,
            head: Pointwise::new(vb.pp("head"), c1, OUTPUT_CHANNELS)?,
        })
    }

    fn forward(&self, images: &Tensor, train: bool) -> Result<Tensor> {
        let [f1, f2, f3, f4] = encode(&self.encoder, images, train)?;
        let context = self.context.forward(&f4.mean_keepdim(2)?.mean_keepdim(3)?)?.relu()?;
        let f4 = f4.broadcast_add(&context)?;
        let u3 = self
            .up3
            .forward(&(upsample2(&self.project4.forward(&f4)?)? + f3)?, train)?;
        let u2 = self
            .up2
            .forward(&(upsample2(&self.project3.forward(&u3)?)? + f2)?, train)?;
        let u1 = self
            .up1
            .forward(&(upsample2(&self.project2.forward(&u2)?)? + f1)?, train)?;
        self.head.forward(&u1)
    }
}

/// `perception::model::instruments::InstrumentNet` with its mask head.
struct CandleStage {
    encoder: [ConvBnRelu; 8],
    project4: Pointwise,
    up3: ConvBnRelu,
    project3: Pointwise,
    up2: ConvBnRelu,
    keypoints: Pointwise,
    class: Pointwise,
    class_global: Pointwise,
    mask_project2: Pointwise,
    mask_up1: ConvBnRelu,
    mask_logits: Pointwise,
}

/// What the stage gives, as `InstrumentOutput` does.
struct StageOutput {
    positions: Tensor,
    log_probabilities: Tensor,
    class_logits: Tensor,
    mask_logits: Tensor,
}

impl CandleStage {
    fn new(vb: VarBuilder, config: &InstrumentConfig) -> Result<Self> {
        let [c1, c2, c3, c4] = config.channels;
        Ok(Self {
            encoder: encoder(&vb, config.channels)?,
            project4: Pointwise::new(vb.pp("project4"), c4, c3)?,
            up3: ConvBnRelu::new(vb.pp("up3"), c3, c3, 1)?,
            project3: Pointwise::new(vb.pp("project3"), c3, c2)?,
            up2: ConvBnRelu::new(vb.pp("up2"), c2, c2, 1)?,
            keypoints: Pointwise::new(vb.pp("keypoints"), c2, KEYPOINT_COUNT)?,
            class: Pointwise::new(vb.pp("class"), c2, INSTRUMENT_CLASSES)?,
            class_global: Pointwise::new(vb.pp("class_global"), c4, INSTRUMENT_CLASSES)?,
            mask_project2: Pointwise::new(vb.pp("mask.project2"), c2, c1)?,
            mask_up1: ConvBnRelu::new(vb.pp("mask.up1"), c1, c1, 1)?,
            mask_logits: Pointwise::new(vb.pp("mask.logits"), c1, 1)?,
        })
    }

    /// The mask head on the first `masked` crops, as training runs it.
    fn forward(&self, crops: &Tensor, masked: usize, train: bool) -> Result<StageOutput> {
        let [f1, f2, f3, f4] = encode(&self.encoder, crops, train)?;
        let b = f4.dims()[0];
        let global = self
            .class_global
            .forward(&f4.mean_keepdim(3)?.mean_keepdim(2)?)?
            .reshape((b, INSTRUMENT_CLASSES))?;
        let u3 = self
            .up3
            .forward(&(upsample2(&self.project4.forward(&f4)?)? + f3)?, train)?;
        let u2 = self
            .up2
            .forward(&(upsample2(&self.project3.forward(&u3)?)? + f2)?, train)?;
        let n = masked.min(b);
        let u1 = self.mask_up1.forward(
            &(upsample2(&self.mask_project2.forward(&u2.narrow(0, 0, n)?)?)? + f1.narrow(0, 0, n)?)?,
            train,
        )?;
        let (_, _, mh, mw) = u1.dims4()?;
        let mask_logits = self.mask_logits.forward(&u1)?.reshape((n, mh * mw))?;
        let maps = self.keypoints.forward(&u2)?;
        let (_, k, h, w) = maps.dims4()?;
        let log_probabilities = candle_nn::ops::log_softmax(&maps.reshape((b, k, h * w))?, D::Minus1)?;
        let probabilities = log_probabilities.exp()?;
        let end_effector = probabilities.narrow(1, 0, TIP_KEYPOINTS)?.mean_keepdim(1)?.detach();
        let class_map = self.class.forward(&u2)?.reshape((b, INSTRUMENT_CLASSES, h * w))?;
        let class_logits = (class_map.broadcast_mul(&end_effector)?.sum(2)? + global)?;
        let grid = |along_x: bool| -> Result<Tensor> {
            Tensor::from_vec(cell_centres(h, w, along_x), (1, 1, h * w), crops.device())
        };
        let x = probabilities.broadcast_mul(&grid(true)?)?.sum_keepdim(2)?;
        let y = probabilities.broadcast_mul(&grid(false)?)?.sum_keepdim(2)?;
        Ok(StageOutput {
            positions: Tensor::cat(&[x, y], 2)?,
            log_probabilities,
            class_logits,
            mask_logits,
        })
    }
}

/// The stand-in loss: every output takes part, as in training.
fn candle_stage_loss(out: &StageOutput) -> Result<Tensor> {
    let positions = (out.positions.sqr()?.mean_all()? * 1e-3)?;
    let maps = out.log_probabilities.mean_all()?.neg()?;
    positions + maps + out.class_logits.sqr()?.mean_all()? + out.mask_logits.sqr()?.mean_all()?
}

fn median(mut times: Vec<f64>) -> f64 {
    times.sort_by(f64::total_cmp);
    times[times.len() / 2]
}

/// Deterministic stand-in images, normalised roughly as the model's inputs are.
fn inputs(len: usize, salt: usize) -> Vec<f32> {
    (0..len)
        .map(|i| (((i * 31 + salt * 17) % 251) as f32 / 125.0) - 1.0)
        .collect()
}

/// Milliseconds per call of each implementation of one thing.
struct Timings {
    ours_ms: Vec<f64>,
    /// burn `flex` with burn's own layers.
    stock_ms: Vec<f64>,
    candle_ms: Vec<f64>,
}

impl Timings {
    fn new() -> Self {
        Self {
            ours_ms: Vec::new(),
            stock_ms: Vec::new(),
            candle_ms: Vec::new(),
        }
    }

    fn print(&self, what: &str) {
        let (o, c) = (median(self.ours_ms.clone()), median(self.candle_ms.clone()));
        let b = median(self.stock_ms.clone());
        let stock = format!("burn's layers {b:>8.1} ms ({:.2}x)", b / o);
        println!(
            "{what:<46} ours {o:>8.1} ms   {stock}   candle {c:>8.1} ms ({:.2}x)",
            c / o
        );
    }
}

/// Runs `step` `steps` times and records each time but the first (warm-up) in `times`.
fn timed_steps(steps: usize, times: &mut Vec<f64>, mut step: impl FnMut()) {
    for k in 0..steps {
        let ms = time_ms(&mut step);
        if k > 0 {
            times.push(ms);
        }
    }
}

fn time_ms(f: impl FnOnce()) -> f64 {
    let start = Instant::now();
    f();
    start.elapsed().as_secs_f64() * 1e3
}

fn usage(problem: &str) -> ! {
    eprintln!("candle-compare: {problem}\nusage: candle-compare [--rounds N (>= 1)] [--steps N (>= 2)]");
    std::process::exit(2);
}

fn main() -> Result<()> {
    let mut rounds = 3;
    let mut steps = 5;
    let args: Vec<String> = std::env::args().skip(1).collect();
    for pair in args.chunks(2) {
        // At least one round, and two steps a round: the first is not counted.
        let (slot, least) = match pair[0].as_str() {
            "--rounds" => (&mut rounds, 1),
            "--steps" => (&mut steps, 2),
            other => usage(&format!("unknown option {other:?}")),
        };
        match pair.get(1).map(|v| (v, v.parse::<usize>())) {
            Some((_, Ok(n))) if n >= least => *slot = n,
            Some((v, _)) => usage(&format!("{}: {v:?} is not a whole number >= {least}", pair[0])),
            None => usage(&format!("{} needs a value", pair[0])),
        }
    }

    let net_config = NetConfig::default();
    let stage_config = InstrumentConfig::default();
    let batch = TrainOptions::default().batch_size;
    let crops = InstrumentTrainOptions::default().batch_size;
    let masked = crops / 3;
    let [w, h] = net_config.input_size;
    let s = stage_config.crop_size;
    println!(
        "whole-image network: {batch} images of {w}x{h}; stage: {crops} crops of {s}x{s}, {masked} masked; \
         {rounds} rounds of {steps} steps each (the first step of each round not counted)"
    );

    // burn, as `dissect vision train` runs it.
    let device = default_device();
    let adevice = device.clone().autodiff();
    let mut burn_net = seeded_net(&net_config, 1, &adevice);
    let mut burn_net_adam = AdamConfig::new().init();
    let mut burn_stage = InstrumentNet::new(&stage_config, &adevice);
    let mut burn_stage_adam = AdamConfig::new().init();
    let mut stock_net = stock::Net::new(&net_config, &adevice);
    let mut stock_net_adam = AdamConfig::new().init();
    let mut stock_stage = stock::Stage::new(&stage_config, &adevice);
    let mut stock_stage_adam = AdamConfig::new().init();

    // candle, CPU.
    let cpu = CandleDevice::Cpu;
    let net_vars = VarMap::new();
    let candle_net = CandleNet::new(VarBuilder::from_varmap(&net_vars, DType::F32, &cpu), &net_config)?;
    let stage_vars = VarMap::new();
    let candle_stage = CandleStage::new(VarBuilder::from_varmap(&stage_vars, DType::F32, &cpu), &stage_config)?;
    let adam = || candle_nn::ParamsAdamW {
        lr: 1e-3,
        weight_decay: 0.0,
        ..Default::default()
    };
    let mut candle_net_adam = candle_nn::AdamW::new(net_vars.all_vars(), adam())?;
    let mut candle_stage_adam = candle_nn::AdamW::new(stage_vars.all_vars(), adam())?;
    let count = |vars: &VarMap| {
        vars.all_vars()
            .iter()
            .map(|v| v.as_tensor().elem_count())
            .sum::<usize>()
    };
    println!(
        "parameters: whole-image {} / {} / {}; stage {} / {} / {} (ours / burn's layers / candle)",
        burn_net.num_params(),
        stock_net.num_params(),
        count(&net_vars),
        burn_stage.num_params(),
        stock_stage.num_params(),
        count(&stage_vars)
    );

    let image_values = inputs(batch * 3 * h * w, 1);
    let crop_values = inputs(crops * 3 * s * s, 2);
    let burn_images = || BurnTensor::<4>::from_data(TensorData::new(image_values.clone(), [batch, 3, h, w]), &adevice);
    let burn_crops = || BurnTensor::<4>::from_data(TensorData::new(crop_values.clone(), [crops, 3, s, s]), &adevice);
    let (mut net_step, mut stage_step) = (Timings::new(), Timings::new());
    for _ in 0..rounds {
        timed_steps(steps, &mut net_step.ours_ms, || {
            let x = burn_images();
            let loss = burn_net.forward(x).powi_scalar(2).mean();
            let grads = GradientsParams::from_grads(loss.backward(), &burn_net);
            burn_net = burn_net_adam.step(1e-3, burn_net.clone(), grads);
        });
        timed_steps(steps, &mut net_step.stock_ms, || {
            let x = burn_images();
            let loss = stock_net.forward(x).powi_scalar(2).mean();
            let grads = GradientsParams::from_grads(loss.backward(), &stock_net);
            stock_net = stock_net_adam.step(1e-3, stock_net.clone(), grads);
        });
        timed_steps(steps, &mut net_step.candle_ms, || {
            let x = Tensor::from_vec(image_values.clone(), (batch, 3, h, w), &cpu).unwrap();
            let loss = candle_net.forward(&x, true).unwrap().sqr().unwrap().mean_all().unwrap();
            candle_net_adam.backward_step(&loss).unwrap();
        });
        timed_steps(steps, &mut stage_step.ours_ms, || {
            let x = burn_crops();
            let out = burn_stage.forward_masking(x, masked);
            let loss = out.positions.powi_scalar(2).mean() * 1e-3 - out.log_probabilities.mean()
                + out.class_logits.powi_scalar(2).mean()
                + out
                    .mask_logits
                    .expect("the default stage has a mask head")
                    .powi_scalar(2)
                    .mean();
            let grads = GradientsParams::from_grads(loss.backward(), &burn_stage);
            burn_stage = burn_stage_adam.step(1e-3, burn_stage.clone(), grads);
        });
        timed_steps(steps, &mut stage_step.stock_ms, || {
            let x = burn_crops();
            let loss = stock_stage.loss(x, masked);
            let grads = GradientsParams::from_grads(loss.backward(), &stock_stage);
            stock_stage = stock_stage_adam.step(1e-3, stock_stage.clone(), grads);
        });
        timed_steps(steps, &mut stage_step.candle_ms, || {
            let x = Tensor::from_vec(crop_values.clone(), (crops, 3, s, s), &cpu).unwrap();
            let out = candle_stage.forward(&x, masked, true).unwrap();
            candle_stage_adam
                .backward_step(&candle_stage_loss(&out).unwrap())
                .unwrap();
        });
    }
    net_step.print(&format!("training step, whole-image network (batch {batch})"));
    stage_step.print(&format!("training step, instrument stage (batch {crops})"));

    // Inference of one frame: ours runs on the folded fast path (`perception::model::fast`),
    // which is what `dissect vision predict` and the main job use; candle in eval mode.
    let inner = seeded_net(&net_config, 1, &device);
    let predictor = Predictor::new(&inner, net_config.clone(), &device);
    let frame: Vec<u8> = (0..640 * 512 * 3).map(|i| (i * 31 % 251) as u8).collect();
    let view = RgbView::new(640, 512, &frame).expect("a 640x512 frame");
    let stock_inner = stock::Net::new(&net_config, &device);
    let stock_stage_inner = stock::Stage::new(&stage_config, &device);
    let stage_inner = InstrumentNet::new(&stage_config, &device);
    let fast_stage = FastInstrumentNet::new(&stage_inner);
    let one_image = inputs(3 * h * w, 3);
    let one_crop = inputs(3 * s * s, 4);
    let (mut net_infer, mut stage_infer) = (Timings::new(), Timings::new());
    for _ in 0..rounds {
        for step in 0..steps {
            let network_ms = predictor.predict(view).times.network_ms;
            let candle_ms = time_ms(|| {
                let x = Tensor::from_vec(one_image.clone(), (1, 3, h, w), &cpu).unwrap();
                std::hint::black_box(candle_net.forward(&x, false).unwrap());
            });
            let stock_ms = time_ms(|| {
                let x = BurnTensor::<4>::from_data(TensorData::new(one_image.clone(), [1, 3, h, w]), &device);
                std::hint::black_box(stock_inner.forward(x).into_data());
            });
            let stage_ms = time_ms(|| {
                std::hint::black_box(fast_stage.forward(&one_crop, false));
            });
            let stock_stage_ms = time_ms(|| {
                let x = BurnTensor::<4>::from_data(TensorData::new(one_crop.clone(), [1, 3, s, s]), &device);
                let [p, _, c, m] = stock_stage_inner.forward(x, 1);
                std::hint::black_box((p.into_data(), c.into_data(), m.into_data()));
            });
            let candle_stage_ms = time_ms(|| {
                let x = Tensor::from_vec(one_crop.clone(), (1, 3, s, s), &cpu).unwrap();
                std::hint::black_box(candle_stage.forward(&x, 1, false).unwrap());
            });
            if step > 0 {
                net_infer.ours_ms.push(network_ms);
                net_infer.stock_ms.push(stock_ms);
                stage_infer.stock_ms.push(stock_stage_ms);
                net_infer.candle_ms.push(candle_ms);
                stage_infer.ours_ms.push(stage_ms);
                stage_infer.candle_ms.push(candle_stage_ms);
            }
        }
    }
    println!(
        "inference (ours: the folded fast path that `dissect` runs; burn's layers and candle: their forward pass, batch norm in eval mode):"
    );
    net_infer.print(&format!("  whole-image network, one {w}x{h} input"));
    stage_infer.print(&format!("  instrument stage, one {s}x{s} crop"));
    Ok(())
}
