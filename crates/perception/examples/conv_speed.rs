//! Times one training convolution, forward and backward, on each layer shape of the two
//! networks: burn's `conv2d` against [`perception::model::conv3x3`]'s kernels, with the
//! largest difference between their outputs and gradients.
//! `cargo run --release -p dissect-perception --example conv_speed`

use std::time::Instant;

use burn::prelude::*;
use burn::tensor::module::conv2d;
use burn::tensor::ops::ConvOptions;
use burn::tensor::Distribution;
use perception::model::conv3x3::conv3x3;
use perception::model::instruments::InstrumentConfig;
use perception::model::train::{InstrumentTrainOptions, TrainOptions};
use perception::model::NetConfig;

/// `(batch, in, out, height, width, stride)` of each 3x3 convolution in one training step of
/// an encoder-decoder with `channels` (both networks' shape, see `perception::model::net`) on
/// `batch` inputs of `height x width`, its last level on `last_batch` of them (the stage's
/// mask head runs on the first look's crops only: about a third).
fn layers(batch: usize, channels: [usize; 4], [height, width]: [usize; 2], last_batch: usize) -> Vec<[usize; 6]> {
    let [c1, c2, c3, c4] = channels;
    let at = |level: u32| (height >> level, width >> level);
    let conv = |b: usize, ci: usize, co: usize, (h, w): (usize, usize), s: usize| [b, ci, co, h, w, s];
    vec![
        conv(batch, 3, c1, at(0), 2),
        conv(batch, c1, c1, at(1), 1),
        conv(batch, c1, c2, at(1), 2),
        conv(batch, c2, c2, at(2), 1),
        conv(batch, c2, c3, at(2), 2),
        conv(batch, c3, c3, at(3), 1),
        conv(batch, c3, c4, at(3), 2),
        conv(batch, c4, c4, at(4), 1),
        conv(batch, c3, c3, at(3), 1),
        conv(batch, c2, c2, at(2), 1),
        conv(last_batch, c1, c1, at(1), 1),
    ]
}

fn largest_difference(a: Tensor<4>, b: Tensor<4>) -> f32 {
    let scale = a.clone().abs().max().into_scalar::<f32>().max(1e-12);
    (a - b).abs().max().into_scalar::<f32>() / scale
}

fn main() {
    let device = perception::model::default_device().autodiff();
    let whole = NetConfig::default();
    let stage = InstrumentConfig::default();
    let (batch, crops) = (
        TrainOptions::default().batch_size,
        InstrumentTrainOptions::default().batch_size,
    );
    let [width, height] = whole.input_size;
    let networks = [
        ("whole-image", layers(batch, whole.channels, [height, width], batch)),
        ("stage", layers(crops, stage.channels, [stage.crop_size; 2], crops / 3)),
    ];
    for (name, layers) in networks {
        let mut totals = [0.0f64; 2];
        for [b, ci, co, h, w, s] in layers {
            let x = Tensor::<4>::random([b, ci, h, w], Distribution::Normal(0.0, 1.0), &device).require_grad();
            let weight = Tensor::<4>::random([co, ci, 3, 3], Distribution::Normal(0.0, 0.2), &device).require_grad();
            let mut times = [f64::INFINITY; 2];
            let mut results = Vec::new();
            for rep in 0..3 {
                for (m, time) in times.iter_mut().enumerate() {
                    let start = Instant::now();
                    let y = if m == 0 {
                        conv2d(
                            x.clone(),
                            weight.clone(),
                            None,
                            ConvOptions::new([s, s], [1, 1], [1, 1], 1),
                        )
                    } else {
                        conv3x3(x.clone(), weight.clone(), s)
                    };
                    let grads = (y.clone() * y.clone()).sum().backward();
                    let gx = x.grad(&grads).expect("input gradient");
                    let gw = weight.grad(&grads).expect("weight gradient");
                    let _ = gx.clone().sum().into_scalar::<f32>() + gw.clone().sum().into_scalar::<f32>();
                    *time = time.min(start.elapsed().as_secs_f64() * 1e3);
                    if rep == 0 {
                        results.push((y.inner(), gx, gw));
                    }
                }
            }
            let (ours, burn) = (results.pop().expect("ours"), results.pop().expect("burn"));
            println!(
                "{name} {b}x{ci}->{co} {h}x{w} stride {s}: burn {:.1} ms, ours {:.1} ms ({:.1}x); relative differences: output {:.1e}, input gradient {:.1e}, weight gradient {:.1e}",
                times[0],
                times[1],
                times[0] / times[1],
                largest_difference(burn.0, ours.0),
                largest_difference(burn.1, ours.1),
                largest_difference(burn.2, ours.2),
            );
            totals[0] += times[0];
            totals[1] += times[1];
        }
        println!(
            "{name}: burn {:.0} ms, ours {:.0} ms ({:.1}x)",
            totals[0],
            totals[1],
            totals[0] / totals[1]
        );
    }
}
