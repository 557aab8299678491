//! SGM on the simulator's rectified pair, against the simulator's true disparity. Measured at
//! 320x256: tissue alone, liver 10.1% missing or > 2 px off and 0.4% bad among matched, chicken
//! 4.4% and 0.1%; with the instrument above the tissue, liver 23.0% and 9.3% (the band the
//! instrument hides from one camera is matched to whatever is there), chicken 4.8% and 0.2%.

use app::stereo_demo::{disparity_accuracy, grey};
use sim::camera::RigOptions;
use sim::scene::SceneKind;
use sim::world::{SimWorld, WorldOptions};
use stereo::{SgmMatcher, SgmParams};

#[test]
fn sgm_matches_the_simulated_ground_truth() {
    // (scene, seed, with the instrument, largest bad-among-matched, largest bad-or-missing)
    let cases = [
        (SceneKind::Liver, 31, false, 0.03, 0.15),
        (SceneKind::Chicken, 32, false, 0.03, 0.15),
        (SceneKind::Liver, 31, true, 0.12, 0.30),
        (SceneKind::Chicken, 32, true, 0.12, 0.30),
    ];
    for (kind, seed, instrument, max_bad, max_bad_or_missing) in cases {
        let mut options = WorldOptions::new(kind, seed);
        if !instrument {
            options.instrument = None;
        }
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
            "{kind:?} (instrument: {instrument}): {:.1}% missing or > 2 px off, {:.1}% bad among matched",
            100.0 * bad_or_missing,
            100.0 * bad_among_matched
        );
        assert!(
            bad_among_matched < max_bad,
            "{kind:?}, {instrument}: {bad_among_matched}"
        );
        assert!(
            bad_or_missing < max_bad_or_missing,
            "{kind:?}, {instrument}: {bad_or_missing}"
        );
    }
}
