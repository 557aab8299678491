//! Time as the loop sees it: real time on the robot, simulated time in the simulator.
//!
//! The loop only asks for the time and waits for a deadline, so the same code runs against a
//! [`SystemClock`] (waiting sleeps) and a [`SimClock`] (waiting moves simulated time forward
//! at once, so a simulated run is as fast as the computer and the same every time).

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// A monotonic clock in seconds since some start.
pub trait Clock {
    /// Seconds since the clock's start.
    fn now_s(&self) -> f64;
    /// Returns once `now_s() >= t_s`; returns at once if that time has passed.
    fn sleep_until(&self, t_s: f64);
    /// Waits `dt_s` seconds (nothing for `dt_s <= 0`).
    fn sleep_s(&self, dt_s: f64) {
        if dt_s > 0.0 {
            self.sleep_until(self.now_s() + dt_s);
        }
    }
}

impl<C: Clock + ?Sized> Clock for &C {
    fn now_s(&self) -> f64 {
        (**self).now_s()
    }
    fn sleep_until(&self, t_s: f64) {
        (**self).sleep_until(t_s)
    }
    fn sleep_s(&self, dt_s: f64) {
        (**self).sleep_s(dt_s)
    }
}

/// Wall-clock time from a monotonic [`Instant`] taken at construction.
#[derive(Clone, Debug)]
pub struct SystemClock {
    start: Instant,
}

impl SystemClock {
    pub fn new() -> Self {
        Self { start: Instant::now() }
    }
}

impl Default for SystemClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for SystemClock {
    fn now_s(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }

    fn sleep_until(&self, t_s: f64) {
        let dt_s = t_s - self.now_s();
        if dt_s.is_finite() && dt_s > 0.0 {
            std::thread::sleep(Duration::from_secs_f64(dt_s));
        }
    }
}

/// Simulated time that moves only when told to: by [`SimClock::advance`] or by a wait.
///
/// Time is kept in whole nanoseconds so that steps add up exactly (a thousand 1 ms steps are
/// exactly 1 s) and simulated devices can run on an exact tick grid. Clones share the same
/// time, so the loop and every simulated device read one clock.
#[derive(Clone, Debug, Default)]
pub struct SimClock {
    now_ns: Arc<AtomicU64>,
}

/// Seconds to whole nanoseconds, rounding to nearest; negative and NaN give 0.
pub fn seconds_to_ns(t_s: f64) -> u64 {
    if t_s.is_nan() || t_s <= 0.0 {
        0
    } else {
        (t_s * 1e9).round().min(u64::MAX as f64) as u64
    }
}

impl SimClock {
    /// A clock at time zero.
    pub fn new() -> Self {
        Self::default()
    }

    /// The time in nanoseconds.
    pub fn now_ns(&self) -> u64 {
        self.now_ns.load(Ordering::SeqCst)
    }

    /// Moves time forward by `dt_s` (rounded to nanoseconds; nothing for `dt_s <= 0`).
    pub fn advance(&self, dt_s: f64) {
        self.now_ns.fetch_add(seconds_to_ns(dt_s), Ordering::SeqCst);
    }

    /// Moves time forward to `t_ns`; never backwards.
    pub fn advance_to_ns(&self, t_ns: u64) {
        self.now_ns.fetch_max(t_ns, Ordering::SeqCst);
    }
}

impl Clock for SimClock {
    fn now_s(&self) -> f64 {
        self.now_ns() as f64 * 1e-9
    }

    fn sleep_until(&self, t_s: f64) {
        self.advance_to_ns(seconds_to_ns(t_s));
    }

    /// Exactly [`SimClock::advance`]: steps of `dt_s` add up in whole nanoseconds, not
    /// through a round trip of the time in seconds.
    fn sleep_s(&self, dt_s: f64) {
        self.advance(dt_s);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sim_clock_moves_only_forward_and_exactly() {
        let clock = SimClock::new();
        let shared = clock.clone();
        for _ in 0..1000 {
            clock.advance(0.001);
        }
        assert_eq!(shared.now_ns(), 1_000_000_000);
        shared.sleep_until(0.5);
        assert_eq!(clock.now_ns(), 1_000_000_000, "waiting for the past does nothing");
        clock.sleep_s(0.25);
        assert_eq!(clock.now_s(), 1.25);
        clock.advance(-1.0);
        clock.advance(f64::NAN);
        assert_eq!(clock.now_s(), 1.25);
    }

    #[test]
    fn system_clock_waits_at_least_the_time_asked() {
        let clock = SystemClock::new();
        let t0 = clock.now_s();
        clock.sleep_s(0.02);
        let waited = clock.now_s() - t0;
        assert!(waited >= 0.02, "{waited}");
        clock.sleep_until(f64::NAN);
        clock.sleep_until(-1.0);
    }
}
