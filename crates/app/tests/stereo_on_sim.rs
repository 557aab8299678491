//! SGM on the simulator's rectified pair, against the simulator's true disparity (measured: liver
//! 16% missing or > 2 px off, 4.2% bad among matched; chicken 5.0% and 0.4%).

use app::stereo_demo::{disparity_accuracy, grey};
use sim::camera::RigOptions;
use sim::scene::SceneKind;
use sim::world::{SimWorld, WorldOptions};
use stereo::{SgmMatcher, SgmParams};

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
            .compute(&grey(&frame.left_rect).unwrap(), &grey(&frame.right_rect).unwrap())
            .unwrap();
        let accuracy = disparity_accuracy(disparity.data(), &frame.disparity_px);
        let (bad_or_missing, bad_among_matched) = (accuracy.bad_or_missing, accuracy.bad_among_matched);
        eprintln!(
            "{kind:?}: {:.1}% missing or > 2 px off, {:.1}% bad among matched",
            100.0 * bad_or_missing,
            100.0 * bad_among_matched
        );
        assert!(bad_among_matched < 0.07, "{kind:?}: {bad_among_matched}");
        assert!(bad_or_missing < 0.25, "{kind:?}: {bad_or_missing}");
    }
}
