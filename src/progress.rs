//! A dependency-free progress bar on stderr: count, rate and ETA, redrawn at most 10 times a second.
//!
//! Thread-safe (`tick` takes `&self`), so rayon workers can report directly. When stderr is not
//! a terminal the bar prints a plain line every 10 % instead of redrawing.

use std::io::{IsTerminal, Write};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::time::Instant;

pub struct Progress {
    label: String,
    total: usize,
    done: AtomicUsize,
    start: Instant,
    /// Milliseconds since `start` of the last redraw, to throttle output.
    last_draw_ms: AtomicU64,
    terminal: bool,
}

impl Progress {
    pub fn new(label: impl Into<String>, total: usize) -> Self {
        Progress {
            label: label.into(),
            total,
            done: AtomicUsize::new(0),
            start: Instant::now(),
            last_draw_ms: AtomicU64::new(0),
            terminal: std::io::stderr().is_terminal(),
        }
    }

    /// Records `n` more finished items and redraws if enough time has passed.
    pub fn tick(&self, n: usize) {
        let done = self.done.fetch_add(n, Ordering::Relaxed) + n;
        let now_ms = self.start.elapsed().as_millis() as u64;
        let last = self.last_draw_ms.load(Ordering::Relaxed);
        let due = if self.terminal {
            now_ms >= last + 100
        } else {
            let step = (self.total / 10).max(1);
            (done / step) != ((done - n) / step)
        };
        if (due || done == self.total)
            && self
                .last_draw_ms
                .compare_exchange(last, now_ms, Ordering::Relaxed, Ordering::Relaxed)
                .is_ok()
        {
            self.draw(done);
        }
    }

    /// Draws the final state and ends the line (off a terminal, only if `tick` has not already
    /// printed the final count).
    pub fn finish(&self) {
        let done = self.done.load(Ordering::Relaxed);
        if self.terminal {
            self.draw(done);
            eprintln!();
        } else if done != self.total {
            self.draw(done);
        }
    }

    fn draw(&self, done: usize) {
        let secs = self.start.elapsed().as_secs_f64().max(1e-9);
        let rate = done as f64 / secs;
        let eta = if rate > 0.0 {
            (self.total.saturating_sub(done)) as f64 / rate
        } else {
            0.0
        };
        let width = 30;
        let filled = if self.total == 0 {
            width
        } else {
            (done * width / self.total).min(width)
        };
        let bar: String = (0..width)
            .map(|i| if i < filled { '=' } else { ' ' })
            .collect();
        let line = format!(
            "{} [{bar}] {done}/{} {rate:.1}/s ETA {eta:.0}s",
            self.label, self.total
        );
        let mut err = std::io::stderr().lock();
        if self.terminal {
            let _ = write!(err, "\r{line}\x1b[K");
        } else {
            let _ = writeln!(err, "{line}");
        }
        let _ = err.flush();
    }
}
