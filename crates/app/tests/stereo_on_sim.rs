//! SGM on the simulator's rectified pair, against the simulator's true disparity (measured: liver
//! 16% missing or > 2 px off, 4.2% bad among matched; chicken 5.0% and 0.4%).

use sim::camera::RigOptions;
use sim::scene::SceneKind;
use sim::world::{SimWorld, WorldOptions};
use stereo::{GrayImage, SgmMatcher, SgmParams};

fn grey(img: &sim::render::RgbImage) -> GrayImage {
    let data: Vec<u8> = img
        .data
        .chunks(3)
        .map(|p| ((p[0] as u32 * 77 + p[1] as u32 * 150 + p[2] as u32 * 29) >> 8) as u8)
        .collect();
    GrayImage::new(img.width, img.height, data).unwrap()
}

#[test]
fn sgm_matches_the_simulated_ground_truth() {
    for (kind, seed) in [(SceneKind::Liver, 31), (SceneKind::Chicken, 32)] {
        let mut options = WorldOptions::new(kind, seed);
        options.rig = RigOptions {
            width: 320,
            height: 256,
            ..RigOptions::default()
        };
        let mut world = SimWorld::new(&options).unwrap();
        let frame = world.camera.render_with(false);
        let mut matcher = SgmMatcher::new(SgmParams {
            num_disp: 48,
            ..SgmParams::default()
        })
        .unwrap();
        let disparity = matcher
            .compute(&grey(&frame.left_rect), &grey(&frame.right_rect))
            .unwrap();
        let (mut with_truth, mut good, mut matched_bad, mut matched) = (0usize, 0usize, 0usize, 0usize);
        for (d, t) in disparity.data().iter().zip(&frame.disparity_px) {
            if !t.is_finite() {
                continue;
            }
            with_truth += 1;
            if d.is_finite() {
                matched += 1;
                if (d - t).abs() <= 2.0 {
                    good += 1;
                } else {
                    matched_bad += 1;
                }
            }
        }
        let bad_or_missing = 1.0 - good as f64 / with_truth as f64;
        let bad_among_matched = matched_bad as f64 / matched.max(1) as f64;
        eprintln!(
            "{kind:?}: {:.1}% missing or > 2 px off, {:.1}% bad among matched",
            100.0 * bad_or_missing,
            100.0 * bad_among_matched
        );
        assert!(bad_among_matched < 0.07, "{kind:?}: {bad_among_matched}");
        assert!(bad_or_missing < 0.25, "{kind:?}: {bad_or_missing}");
    }
}
