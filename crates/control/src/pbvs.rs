//! The seed paper's position-based visual servoing step law, as a pure state machine.
//!
//! Each cycle the measured tip (in the camera frame C) goes in and a commanded tip goal comes
//! out: at most `step_m` from the MEASURED tip, toward the current goal point. Because every
//! step starts from where the camera sees the tip, not from where the arm model thinks it is,
//! a wrong arm model or registration only bends the way to the goal a little: the error it
//! causes in one step is seen and corrected by the next. The goal advances to the next path
//! point once the measured tip is within `reach_tolerance_m` of it.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::error::{check_finite, check_positive};
use crate::ControlError;

/// Step law parameters (the paper's 0.5 mm step and 0.5 mm reach threshold by default).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PbvsParams {
    /// Largest commanded tip motion per cycle, metres.
    pub step_m: f64,
    /// A goal counts as reached when the measured tip is closer than this, metres.
    pub reach_tolerance_m: f64,
}

impl Default for PbvsParams {
    fn default() -> Self {
        Self {
            step_m: 0.0005,
            reach_tolerance_m: 0.0005,
        }
    }
}

impl PbvsParams {
    pub fn validate(&self) -> Result<(), ControlError> {
        check_positive("pbvs.step_m", self.step_m)?;
        check_positive("pbvs.reach_tolerance_m", self.reach_tolerance_m)
    }
}

/// What one cycle of the step law decided.
#[derive(Clone, Debug, PartialEq)]
pub struct PbvsStep {
    /// Where the tip should be after this cycle, camera frame, metres. Equal to the measured
    /// tip once the path is done (hold still).
    pub tip_goal_c: Vector3<f64>,
    /// Index of the path point being approached (the path's length once done).
    pub goal_index: usize,
    /// Distance from the measured tip to the goal point being approached (0 once done).
    pub distance_to_goal_m: f64,
    /// Path points reached in this cycle (usually 0 or 1).
    pub reached: usize,
    /// Every path point has been reached.
    pub done: bool,
}

/// The step law over an ordered path of goal points in the camera frame C.
#[derive(Clone, Debug, PartialEq)]
pub struct Pbvs {
    params: PbvsParams,
    path_c: Vec<Vector3<f64>>,
    goal_index: usize,
}

impl Pbvs {
    /// A servo that starts toward `path_c[0]`. The path must be non-empty and finite.
    pub fn new(path_c: Vec<Vector3<f64>>, params: PbvsParams) -> Result<Self, ControlError> {
        params.validate()?;
        check_path(&path_c)?;
        Ok(Self {
            params,
            path_c,
            goal_index: 0,
        })
    }

    pub fn params(&self) -> &PbvsParams {
        &self.params
    }

    pub fn path_c(&self) -> &[Vector3<f64>] {
        &self.path_c
    }

    /// Index of the path point being approached; `path_c().len()` once done.
    pub fn goal_index(&self) -> usize {
        self.goal_index
    }

    pub fn is_done(&self) -> bool {
        self.goal_index >= self.path_c.len()
    }

    /// The path segment the tip is travelling along: from the last reached point to the one
    /// being approached. `None` on the way to the first point (no segment yet: energy must be
    /// off) and once done.
    pub fn active_segment_c(&self) -> Option<[Vector3<f64>; 2]> {
        if self.goal_index == 0 || self.is_done() {
            return None;
        }
        Some([self.path_c[self.goal_index - 1], self.path_c[self.goal_index]])
    }

    /// Replaces the path (re-planned from a new frame, e.g. on moving tissue) and continues
    /// toward `goal_index` in it (clamped to the new path's length).
    pub fn set_path(&mut self, path_c: Vec<Vector3<f64>>, goal_index: usize) -> Result<(), ControlError> {
        check_path(&path_c)?;
        self.goal_index = goal_index.min(path_c.len());
        self.path_c = path_c;
        Ok(())
    }

    /// One cycle: advances past every goal the measured tip `tip_c` has reached, then commands
    /// a step of at most `step_m` from `tip_c` toward the current goal.
    pub fn step(&mut self, tip_c: &Vector3<f64>) -> Result<PbvsStep, ControlError> {
        check_finite("measured tip", tip_c)?;
        let mut reached = 0;
        while self
            .path_c
            .get(self.goal_index)
            .is_some_and(|goal| (goal - tip_c).norm() < self.params.reach_tolerance_m)
        {
            self.goal_index += 1;
            reached += 1;
        }
        let Some(goal) = self.path_c.get(self.goal_index) else {
            return Ok(PbvsStep {
                tip_goal_c: *tip_c,
                goal_index: self.goal_index,
                distance_to_goal_m: 0.0,
                reached,
                done: true,
            });
        };
        let to_goal = goal - tip_c;
        let distance = to_goal.norm();
        let step = if distance > self.params.step_m {
            to_goal * (self.params.step_m / distance)
        } else {
            to_goal
        };
        Ok(PbvsStep {
            tip_goal_c: tip_c + step,
            goal_index: self.goal_index,
            distance_to_goal_m: distance,
            reached,
            done: false,
        })
    }
}

fn check_path(path_c: &[Vector3<f64>]) -> Result<(), ControlError> {
    if path_c.is_empty() {
        return Err(ControlError::EmptyPath);
    }
    for (i, p) in path_c.iter().enumerate() {
        check_finite(&format!("path point {i}"), p)?;
    }
    Ok(())
}

/// The point of the segment from `a` to `b` nearest to `p` (`a` if the segment is a point).
pub fn nearest_on_segment(p: &Vector3<f64>, a: &Vector3<f64>, b: &Vector3<f64>) -> Vector3<f64> {
    let ab = b - a;
    let len2 = ab.norm_squared();
    let t = if len2 > 0.0 {
        ((p - a).dot(&ab) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    a + ab * t
}

/// Distance from `p` to the segment from `a` to `b` (to `a` if the segment is a point).
pub fn distance_to_segment(p: &Vector3<f64>, a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    (nearest_on_segment(p, a, b) - p).norm()
}

/// The point of the piecewise-linear path through `path` nearest to `p`; `None` for an
/// empty path.
pub fn nearest_on_path(p: &Vector3<f64>, path: &[Vector3<f64>]) -> Option<Vector3<f64>> {
    match path {
        [] => None,
        [only] => Some(*only),
        _ => path
            .windows(2)
            .map(|w| nearest_on_segment(p, &w[0], &w[1]))
            .min_by(|x, y| (x - p).norm_squared().total_cmp(&(y - p).norm_squared())),
    }
}

/// Distance from `p` to the piecewise-linear path through `path` (the paper's tracking
/// metric); infinite for an empty path.
pub fn distance_to_path(p: &Vector3<f64>, path: &[Vector3<f64>]) -> f64 {
    nearest_on_path(p, path).map_or(f64::INFINITY, |q| (q - p).norm())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn v(x: f64, y: f64, z: f64) -> Vector3<f64> {
        Vector3::new(x, y, z)
    }

    #[test]
    fn steps_are_bounded_and_goals_advance_within_tolerance() {
        let path = vec![v(0.0, 0.0, 0.08), v(0.002, 0.0, 0.08)];
        let mut pbvs = Pbvs::new(path, PbvsParams::default()).unwrap();
        let tip = v(0.0, -0.003, 0.08);
        let s = pbvs.step(&tip).unwrap();
        assert!(((s.tip_goal_c - tip).norm() - 0.0005).abs() < 1e-12);
        assert!(
            (s.tip_goal_c - v(0.0, -0.0025, 0.08)).norm() < 1e-12,
            "straight toward the goal"
        );
        assert_eq!((s.goal_index, s.reached, s.done), (0, 0, false));
        assert_eq!(pbvs.active_segment_c(), None);

        // Close to the goal: the step is the rest of the way, not more.
        let near = v(0.0, -0.0006, 0.08);
        let s = pbvs.step(&near).unwrap();
        assert!((s.tip_goal_c - v(0.0, -0.0001, 0.08)).norm() < 1e-12);
        // Within 0.5 mm: the goal advances and the step aims at the next one.
        let s = pbvs.step(&v(0.0, -0.0004, 0.08)).unwrap();
        assert_eq!((s.goal_index, s.reached), (1, 1));
        assert!(pbvs.active_segment_c().is_some());
        let s = pbvs.step(&v(0.0018, 0.0, 0.08)).unwrap();
        assert!(s.done && s.reached == 1);
        assert_eq!(s.tip_goal_c, v(0.0018, 0.0, 0.08), "done: hold where the tip is");
    }

    #[test]
    fn bad_input_is_named() {
        assert!(matches!(
            Pbvs::new(vec![], PbvsParams::default()),
            Err(ControlError::EmptyPath)
        ));
        let err = Pbvs::new(vec![v(0.0, f64::NAN, 0.0)], PbvsParams::default()).unwrap_err();
        assert!(err.to_string().contains("path point 0"), "{err}");
        let params = PbvsParams {
            step_m: -1.0,
            ..Default::default()
        };
        let err = Pbvs::new(vec![v(0.0, 0.0, 0.0)], params).unwrap_err();
        assert!(err.to_string().contains("pbvs.step_m = -1"), "{err}");
        let mut pbvs = Pbvs::new(vec![v(0.0, 0.0, 0.0)], PbvsParams::default()).unwrap();
        assert!(pbvs.step(&v(f64::INFINITY, 0.0, 0.0)).is_err());
    }

    #[test]
    fn a_new_path_keeps_the_goal_index() {
        let mut pbvs = Pbvs::new(vec![v(0.0, 0.0, 0.0), v(0.01, 0.0, 0.0)], PbvsParams::default()).unwrap();
        pbvs.step(&v(0.0, 0.0, 0.0)).unwrap();
        assert_eq!(pbvs.goal_index(), 1);
        // The tissue moved 1 mm: the same goals, shifted.
        pbvs.set_path(vec![v(0.0, 0.001, 0.0), v(0.01, 0.001, 0.0)], 1).unwrap();
        assert_eq!(pbvs.active_segment_c(), Some([v(0.0, 0.001, 0.0), v(0.01, 0.001, 0.0)]));
        pbvs.set_path(vec![v(0.0, 0.0, 0.0)], 5).unwrap();
        assert!(pbvs.is_done());
        assert!(pbvs.set_path(vec![], 0).is_err());
    }

    proptest::proptest! {
        /// With a perfect arm (the tip goes where it is sent) every goal is reached in order,
        /// no step is longer than `step_m`, and the cycles are what the path length needs.
        #[test]
        fn a_perfect_arm_reaches_every_goal(
            points in proptest::collection::vec(proptest::array::uniform3(-0.01f64..0.01), 1..8),
            start in proptest::array::uniform3(-0.01f64..0.01),
        ) {
            let params = PbvsParams::default();
            let path: Vec<_> = points.iter().map(|p| Vector3::from(*p)).collect();
            let mut pbvs = Pbvs::new(path.clone(), params.clone()).unwrap();
            let mut tip = Vector3::from(start);
            let mut length = 0.0;
            let mut from = tip;
            for p in &path {
                length += (p - from).norm();
                from = *p;
            }
            let bound = (length / params.step_m).ceil() as usize + path.len() + 1;
            let mut last_index = 0;
            for _ in 0..=bound {
                let s = pbvs.step(&tip).unwrap();
                proptest::prop_assert!(s.goal_index >= last_index);
                last_index = s.goal_index;
                proptest::prop_assert!((s.tip_goal_c - tip).norm() <= params.step_m + 1e-15);
                if s.done {
                    return Ok(());
                }
                tip = s.tip_goal_c;
            }
            proptest::prop_assert!(false, "not done after {bound} cycles, goal {}", pbvs.goal_index());
        }
    }

    #[test]
    fn path_distance() {
        let path = [v(0.0, 0.0, 0.0), v(1.0, 0.0, 0.0), v(1.0, 1.0, 0.0)];
        assert!((distance_to_path(&v(0.5, 0.2, 0.0), &path) - 0.2).abs() < 1e-12);
        assert!((distance_to_path(&v(-1.0, 0.0, 0.0), &path) - 1.0).abs() < 1e-12);
        assert!((distance_to_path(&v(1.3, 0.5, 0.0), &path) - 0.3).abs() < 1e-12);
        assert!((distance_to_segment(&v(0.0, 3.0, 4.0), &v(0.0, 0.0, 0.0), &v(0.0, 0.0, 0.0)) - 5.0).abs() < 1e-12);
        // The nearest point itself: on the second segment, and the corner from outside it.
        assert!((nearest_on_path(&v(1.3, 0.5, 0.0), &path).unwrap() - v(1.0, 0.5, 0.0)).norm() < 1e-12);
        assert!((nearest_on_path(&v(1.5, -0.5, 0.0), &path).unwrap() - v(1.0, 0.0, 0.0)).norm() < 1e-12);
        assert_eq!(nearest_on_path(&v(1.0, 2.0, 3.0), &[]), None);
    }
}
