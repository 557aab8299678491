//! A progress line on standard error for long jobs (thread-safe, at most twice a second).

use std::io::Write;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Instant;

pub struct Progress {
    what: String,
    total: usize,
    done: AtomicUsize,
    started: Instant,
    last_print: Mutex<Instant>,
}

impl Progress {
    pub fn new(what: impl Into<String>, total: usize) -> Self {
        let now = Instant::now();
        Self {
            what: what.into(),
            total,
            done: AtomicUsize::new(0),
            started: now,
            last_print: Mutex::new(now),
        }
    }

    /// Counts one more item done and redraws the line when due.
    pub fn tick(&self) {
        let done = self.done.fetch_add(1, Ordering::Relaxed) + 1;
        let mut last = self.last_print.lock().unwrap_or_else(|p| p.into_inner());
        if done == self.total || last.elapsed().as_secs_f64() > 0.5 {
            *last = Instant::now();
            self.draw(done);
        }
    }

    fn draw(&self, done: usize) {
        let elapsed = self.started.elapsed().as_secs_f64();
        let rate = done as f64 / elapsed.max(1e-9);
        let eta = (self.total - done) as f64 / rate.max(1e-9);
        let width = 30;
        let filled = width * done / self.total.max(1);
        let bar: String = (0..width).map(|i| if i < filled { '#' } else { '.' }).collect();
        let mut err = std::io::stderr().lock();
        let _ = write!(
            err,
            "\r{} [{bar}] {done}/{} ({rate:.1}/s, {elapsed:.0} s elapsed, eta {eta:.0} s)",
            self.what, self.total
        );
        if done == self.total {
            let _ = writeln!(err);
        }
    }
}
