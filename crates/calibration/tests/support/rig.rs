//! A synthetic stereo rig seen through exact chessboard corners (shared by calibration's and
//! app's tests through `#[path]`).

use calibration::camera::{BoardSize, CameraModel};
use geometry::{so3_exp, Pose};
use nalgebra::{Vector2, Vector3};

pub const BASELINE_M: f64 = 0.0045;
pub const SQUARE_M: f64 = 0.005;

/// Board corners of each view.
pub type Views = Vec<Vec<Vector2<f64>>>;

/// Board corners seen by both cameras of a rig (`p_r = p_l + (-baseline, 0, 0)`, no rotation)
/// from eight board poses 9-13 cm away, tilted up to ~20 degrees.
pub fn corners(left: &CameraModel, right: &CameraModel) -> (Views, Views) {
    let board = BoardSize::new(9, 6).unwrap();
    let object = board.object_points(SQUARE_M);
    let g_rl = Pose::new(nalgebra::Matrix3::identity(), Vector3::new(-BASELINE_M, 0.0, 0.0));
    let (mut l, mut r) = (Vec::new(), Vec::new());
    for k in 0..8 {
        let a = k as f64;
        let rot = so3_exp(&Vector3::new(
            0.3 * (a * 1.3).sin(),
            0.3 * (a * 0.7).cos(),
            0.2 * (a * 2.1).sin(),
        ));
        let g_lb = Pose::new(
            rot,
            Vector3::new(-0.02 + 0.004 * (a * 0.9).sin(), -0.012, 0.09 + 0.005 * a),
        );
        let mut cl = Vec::new();
        let mut cr = Vec::new();
        for p in &object {
            let p_l = g_lb.transform_point(p);
            cl.push(left.project(&p_l).unwrap());
            cr.push(right.project(&g_rl.transform_point(&p_l)).unwrap());
        }
        l.push(cl);
        r.push(cr);
    }
    (l, r)
}
