//! The grey pair SGM matches is the same with and without `--calib` for an identity
//! calibration (before, the files were read with BT.709 luma and rectified frames with BT.601).

use calibration::camera::{calibrate_stereo_points, BoardSize, CameraModel, StereoOptions};
use imaging::RgbImage;

#[path = "../../calibration/tests/support/rig.rs"]
mod rig;

#[test]
fn an_identity_calibration_gives_the_same_grey_pair_as_none() {
    let dir = std::env::temp_dir().join(format!("dissect-stereo-files-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    // Two cameras that differ only by a baseline along x, principal points centred.
    let cam = CameraModel::pinhole(640, 480, 500.0, 500.0, 319.5, 239.5);
    let (l, r) = rig::corners(&cam, &cam);
    let board = BoardSize::new(9, 6).unwrap();
    let cal = calibrate_stereo_points(board, rig::SQUARE_M, &l, &r, 640, 480, &StereoOptions::default()).unwrap();
    let calib = dir.join("identity.json");
    cal.save_json(&calib).unwrap();
    // Saturated colours, where BT.601 and BT.709 disagree by up to 32 grey levels.
    let mut state = 7u32;
    let mut texture = |_, _| {
        state = state.wrapping_mul(1664525).wrapping_add(1013904223);
        [(state >> 24) as u8, (state >> 16) as u8, (state >> 8) as u8]
    };
    let left = RgbImage::from_fn(640, 480, &mut texture);
    let right = RgbImage::from_fn(640, 480, &mut texture);
    let (lp, rp) = (dir.join("left.png"), dir.join("right.png"));
    imaging::write_png(&lp, &left).unwrap();
    imaging::write_png(&rp, &right).unwrap();
    let plain = app::stereo_files::grey_pair(&lp, &rp, None).unwrap();
    let through_calib = app::stereo_files::grey_pair(&lp, &rp, Some(&calib)).unwrap();
    assert_eq!(plain.0, left.to_gray());
    assert_eq!(plain, through_calib);
    std::fs::remove_dir_all(&dir).unwrap();
}
