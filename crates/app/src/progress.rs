//! A progress bar on standard error for long jobs (indicatif's: thread-safe, drawn only when
//! standard error is a terminal, so pipes and logs get no redraws).

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

pub struct Progress {
    bar: ProgressBar,
}

impl Progress {
    pub fn new(what: impl Into<String>, total: usize) -> Self {
        let bar = ProgressBar::with_draw_target(Some(total as u64), ProgressDrawTarget::stderr());
        let style =
            ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} ({per_sec}, {elapsed} elapsed, eta {eta})")
                .expect("a valid template")
                .progress_chars("#>.");
        bar.set_style(style);
        bar.set_message(what.into());
        Self { bar }
    }

    /// Counts one more item done.
    pub fn tick(&self) {
        self.bar.inc(1);
        if self.bar.position() >= self.bar.length().unwrap_or(u64::MAX) {
            self.bar.finish();
        }
    }
}
