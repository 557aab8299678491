//! The joint trajectory behind `move_jp` and homing: every joint follows the same quintic
//! time scaling (zero velocity and acceleration at both ends), so all joints arrive together
//! and none exceeds its velocity or acceleration limit.

/// Peak of `ds/dtau` for the quintic `s = 10 tau^3 - 15 tau^4 + 6 tau^5`.
const QUINTIC_PEAK_VELOCITY: f64 = 1.875;
/// Peak of `|d2s/dtau2|` for the same quintic (`10 / sqrt(3)`).
const QUINTIC_PEAK_ACCELERATION: f64 = 5.773_502_691_896_258;

/// A synchronised point-to-point joint trajectory.
#[derive(Clone, Debug, PartialEq)]
pub struct JointTrajectory {
    start: Vec<f64>,
    goal: Vec<f64>,
    start_s: f64,
    duration_s: f64,
}

impl JointTrajectory {
    /// The fastest synchronised quintic from `start` to `goal` that keeps each joint within
    /// `velocity_limits` and `acceleration_limits` (both positive), starting at `start_s`.
    pub fn new(
        start: &[f64],
        goal: &[f64],
        start_s: f64,
        velocity_limits: &[f64],
        acceleration_limits: &[f64],
    ) -> Self {
        let duration_s = start
            .iter()
            .zip(goal)
            .zip(velocity_limits.iter().zip(acceleration_limits))
            .map(|((a, b), (v, acc))| {
                let d = (b - a).abs();
                (QUINTIC_PEAK_VELOCITY * d / v).max((QUINTIC_PEAK_ACCELERATION * d / acc).sqrt())
            })
            .fold(0.0, f64::max);
        Self {
            start: start.to_vec(),
            goal: goal.to_vec(),
            start_s,
            duration_s,
        }
    }

    pub fn goal(&self) -> &[f64] {
        &self.goal
    }

    pub fn duration_s(&self) -> f64 {
        self.duration_s
    }

    pub fn end_s(&self) -> f64 {
        self.start_s + self.duration_s
    }

    /// Positions and velocities at time `t_s` (clamped to the start and the goal).
    pub fn sample(&self, t_s: f64) -> (Vec<f64>, Vec<f64>) {
        if self.duration_s <= 0.0 || t_s >= self.end_s() {
            return (self.goal.clone(), vec![0.0; self.goal.len()]);
        }
        let tau = ((t_s - self.start_s) / self.duration_s).clamp(0.0, 1.0);
        let s = tau * tau * tau * (10.0 + tau * (-15.0 + 6.0 * tau));
        let ds = 30.0 * tau * tau * (1.0 - tau) * (1.0 - tau) / self.duration_s;
        let position = self
            .start
            .iter()
            .zip(&self.goal)
            .map(|(a, b)| a + (b - a) * s)
            .collect();
        let velocity = self.start.iter().zip(&self.goal).map(|(a, b)| (b - a) * ds).collect();
        (position, velocity)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ends_at_the_goal_and_respects_the_limits() {
        let start = [0.0, 0.1, -1.0];
        let goal = [1.0, 0.1, 0.5];
        let v_max = [1.0, 1.0, 2.0];
        let a_max = [10.0, 10.0, 10.0];
        let traj = JointTrajectory::new(&start, &goal, 2.0, &v_max, &a_max);
        // joint 0 needs 1.875 s at 1 rad/s; joint 2 needs 1.875 * 1.5 / 2 = 1.406 s
        assert!((traj.duration_s() - 1.875).abs() < 1e-12);
        let mut peak = [0.0f64; 3];
        let mut t = 2.0;
        while t < traj.end_s() + 0.1 {
            let (_, v) = traj.sample(t);
            for i in 0..3 {
                peak[i] = peak[i].max(v[i].abs());
                assert!(v[i].abs() <= v_max[i] * (1.0 + 1e-9), "joint {i} at {t}");
            }
            t += 1e-3;
        }
        assert!(peak[0] > 0.999, "the limiting joint reaches its limit: {peak:?}");
        assert_eq!(peak[1], 0.0);
        assert_eq!(traj.sample(1.0).0, start.to_vec());
        assert_eq!(traj.sample(10.0).0, goal.to_vec());
    }

    #[test]
    fn short_moves_are_bounded_by_acceleration() {
        let traj = JointTrajectory::new(&[0.0], &[0.001], 0.0, &[1.0], &[5.0]);
        // velocity alone would allow 1.875 ms; acceleration needs sqrt(5.77e-3 / 5) = 34 ms
        assert!((traj.duration_s() - (QUINTIC_PEAK_ACCELERATION * 0.001 / 5.0).sqrt()).abs() < 1e-12);
        let zero = JointTrajectory::new(&[0.3], &[0.3], 0.0, &[1.0], &[5.0]);
        assert_eq!(zero.duration_s(), 0.0);
        assert_eq!(zero.sample(0.0), (vec![0.3], vec![0.0]));
    }
}
