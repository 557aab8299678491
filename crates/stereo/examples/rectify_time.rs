//! Warm time of one rectification of a 640x512 RGB pair (the loop's every-cycle cost), median
//! of repeated calls: `cargo run --release -p dissect-stereo --example rectify_time`.

use std::time::Instant;

use geometry::camera::CameraModel;
use nalgebra::Vector3;
use stereo::rectify::{rectify_pair, Rectification, RectifyOptions};

fn main() {
    let (w, h) = (640u32, 512u32);
    let mut left = CameraModel::pinhole(w, h, 475.0, 476.0, 318.0, 255.0);
    left.distortion = [-0.12, 0.03, 0.0005, -0.0003, 0.0];
    let mut right = left.clone();
    right.cx = 322.0;
    let rotation = geometry::so3_exp(&Vector3::new(0.002, -0.003, 0.001));
    let rect = Rectification::new(
        &left,
        &right,
        &rotation,
        &Vector3::new(-0.0045, 0.0, 0.0),
        &RectifyOptions::default(),
    )
    .expect("a rectification");
    let pixels: Vec<u8> = (0..(w * h * 3) as usize).map(|i| (i * 7 % 251) as u8).collect();
    let image = imaging::RgbImage::new(w as usize, h as usize, pixels).expect("an image");
    let mut times = Vec::new();
    for _ in 0..30 {
        let start = Instant::now();
        let pair = rectify_pair(&rect, &image, &image).expect("rectified");
        let grey = (pair.0.to_gray(), pair.1.to_gray());
        std::hint::black_box(grey);
        times.push(start.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    println!(
        "rectify 640x512 RGB pair + grey: median {:.2} ms, min {:.2} ms ({} threads)",
        times[times.len() / 2],
        times[0],
        rayon::current_num_threads()
    );
}
