//! ROS time: the clock dVRK's header stamps are on.

use devices::Clock;

/// The system's wall clock in seconds since the Unix epoch, what ROS 2 nodes stamp headers
/// with: a loop on this clock compares the arm's and the camera's stamps with its own time
/// directly (the supervisor's freshness checks need one time base).
///
/// ```
/// use devices::Clock;
/// let clock = dvrk::RosClock;
/// let t = clock.now_s();
/// assert!(t > 1.6e9); // after 2020
/// clock.sleep_s(0.001);
/// assert!(clock.now_s() >= t + 0.001);
/// ```
#[derive(Clone, Copy, Debug, Default)]
pub struct RosClock;

impl Clock for RosClock {
    fn now_s(&self) -> f64 {
        crate::msg::Time::now().as_secs_f64()
    }

    fn sleep_until(&self, t_s: f64) {
        let dt_s = t_s - self.now_s();
        if dt_s.is_finite() && dt_s > 0.0 {
            std::thread::sleep(std::time::Duration::from_secs_f64(dt_s));
        }
    }
}
