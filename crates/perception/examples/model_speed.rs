//! Times the default network on this machine: inference of one 640x512 frame (prepare,
//! network, decode), the instrument stage's parts and one training step, with an untrained
//! network (speed does not depend on the weights).
//! `cargo run --release -p dissect-perception --example model_speed [-- C1,C2,C3,C4]`

use std::time::Instant;

use burn::optim::{AdamConfig, GradientsParams};
use burn::prelude::*;
use perception::model::instruments::{Crop, InstrumentConfig, InstrumentNet};
use perception::model::kernels::FastInstrumentNet;
use perception::model::train::seeded_net;
use perception::model::{default_device, Model, NetConfig, Predictor, RgbView, CLASS_COUNT};

fn main() {
    let mut config = NetConfig::default();
    if let Some(arg) = std::env::args().nth(1).filter(|a| !a.starts_with("--")) {
        let c: Vec<usize> = arg.split(',').map(|v| v.parse().expect("channels")).collect();
        config.channels = [c[0], c[1], c[2], c[3]];
    }
    let device = default_device();
    let net = seeded_net(&config, 1, &device);
    println!(
        "channels {:?}, input {:?}, {} parameters",
        config.channels,
        config.input_size,
        net.num_params()
    );
    let stage = InstrumentNet::new(&InstrumentConfig::default(), &device);
    let predictor = Predictor::new(&Model { image: net, stage }, config.clone());
    let image: Vec<u8> = (0..640 * 512 * 3).map(|i| (i * 31 % 251) as u8).collect();
    let view = RgbView::new(640, 512, &image).unwrap();
    let mut totals = Vec::new();
    for k in 0..12 {
        let start = Instant::now();
        let p = predictor.predict(view);
        let total = start.elapsed().as_secs_f64() * 1e3;
        if k >= 2 {
            totals.push((total, p.times));
        }
    }
    totals.sort_by(|a, b| a.0.total_cmp(&b.0));
    let (t, s) = totals[totals.len() / 2];
    println!(
        "inference 640x512: median {t:.1} ms (prepare {:.1}, network {:.1}, decode {:.1})",
        s.prepare_ms, s.network_ms, s.decode_ms
    );

    // The instrument stage's parts, per look: sampling a crop (more taps per crop pixel the
    // more the crop shrinks) and the network on it.
    let fast = FastInstrumentNet::new(predictor.stage());
    let size = fast.crop_size();
    let median = |f: &mut dyn FnMut()| {
        let mut times: Vec<f64> = (0..12)
            .map(|_| {
                let start = Instant::now();
                f();
                start.elapsed().as_secs_f64() * 1e3
            })
            .collect();
        times.sort_by(f64::total_cmp);
        times[6]
    };
    for side in [48.0, 192.0, 384.0] {
        let crop = Crop::centred([320.0, 256.0], side, 0.0, size);
        let ms = median(&mut || {
            std::hint::black_box(crop.sample(view, size, false));
        });
        println!("instrument stage: sampling a {size}x{size} crop of a {side} px square: {ms:.2} ms");
    }
    let input = vec![0.1f32; 3 * size * size];
    let ms = median(&mut || {
        std::hint::black_box(fast.forward(&input, false));
    });
    println!("instrument stage: network on one crop: {ms:.2} ms");

    if std::env::args().any(|a| a == "--inference-only") {
        return;
    }
    let adevice = device.autodiff();
    let mut net = seeded_net(&config, 1, &adevice);
    let mut optimizer = AdamConfig::new().init();
    let [w, h] = config.input_size;
    let batch = 8;
    for step in 0..4 {
        let start = Instant::now();
        let x = Tensor::<4>::random([batch, 3, h, w], burn::tensor::Distribution::Normal(0.0, 1.0), &adevice);
        let out = net.forward(x);
        let loss = out.narrow(1, 0, CLASS_COUNT).powi_scalar(2).mean();
        let grads = GradientsParams::from_grads(loss.backward(), &net);
        net = optimizer.step(1e-3, net, grads);
        println!(
            "training step {step} (batch {batch}): {:.0} ms",
            start.elapsed().as_secs_f64() * 1e3
        );
    }
}
