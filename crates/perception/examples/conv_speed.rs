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

/// `(batch, in, out, height, width, stride)` of each 3x3 convolution in one training step.
const WHOLE_IMAGE: [(usize, usize, usize, usize, usize, usize); 11] = [
    (8, 3, 16, 256, 320, 2),
    (8, 16, 16, 128, 160, 1),
    (8, 16, 24, 128, 160, 2),
    (8, 24, 24, 64, 80, 1),
    (8, 24, 40, 64, 80, 2),
    (8, 40, 40, 32, 40, 1),
    (8, 40, 64, 32, 40, 2),
    (8, 64, 64, 16, 20, 1),
    (8, 40, 40, 32, 40, 1),
    (8, 24, 24, 64, 80, 1),
    (8, 16, 16, 128, 160, 1),
];
const STAGE: [(usize, usize, usize, usize, usize, usize); 11] = [
    (24, 3, 16, 96, 96, 2),
    (24, 16, 16, 48, 48, 1),
    (24, 16, 32, 48, 48, 2),
    (24, 32, 32, 24, 24, 1),
    (24, 32, 48, 24, 24, 2),
    (24, 48, 48, 12, 12, 1),
    (24, 48, 64, 12, 12, 2),
    (24, 64, 64, 6, 6, 1),
    (24, 48, 48, 12, 12, 1),
    (24, 32, 32, 24, 24, 1),
    (8, 16, 16, 48, 48, 1),
];

fn largest_difference(a: Tensor<4>, b: Tensor<4>) -> f32 {
    let scale = a.clone().abs().max().into_scalar::<f32>().max(1e-12);
    (a - b).abs().max().into_scalar::<f32>() / scale
}

fn main() {
    let device = perception::model::default_device().autodiff();
    for (name, layers) in [("whole-image", &WHOLE_IMAGE), ("stage", &STAGE)] {
        let mut totals = [0.0f64; 2];
        for &(b, ci, co, h, w, s) in layers.iter() {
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
