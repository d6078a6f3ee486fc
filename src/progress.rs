//! A dependency-free progress bar on stderr: count, rate and ETA.
//!
//! Thread-safe (`tick` takes `&self`), so rayon workers can report directly. On a terminal the
//! bar is redrawn in place at most 10 times a second. Anywhere else (a log file, CI, `nohup`)
//! every update is a new line, so one is printed at most every 5 s, plus the final count: a
//! short job prints one line, a long one a line every few seconds.

use std::io::{IsTerminal, Write};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::time::Instant;

/// Milliseconds between two redraws on a terminal.
const TERMINAL_INTERVAL_MS: u64 = 100;
/// Milliseconds between two lines off a terminal.
const LOG_INTERVAL_MS: u64 = 5000;

pub struct Progress {
    label: String,
    total: usize,
    done: AtomicUsize,
    start: Instant,
    throttle: Throttle,
    terminal: bool,
    /// Shown after the ETA (e.g. the current loss).
    message: std::sync::Mutex<String>,
}

impl Progress {
    pub fn new(label: impl Into<String>, total: usize) -> Self {
        let terminal = std::io::stderr().is_terminal();
        Progress {
            label: label.into(),
            total,
            done: AtomicUsize::new(0),
            start: Instant::now(),
            throttle: Throttle::new(if terminal {
                TERMINAL_INTERVAL_MS
            } else {
                LOG_INTERVAL_MS
            }),
            terminal,
            message: std::sync::Mutex::new(String::new()),
        }
    }

    /// Text shown after the count, rate and ETA from the next drawing on.
    pub fn set_message(&self, message: impl Into<String>) {
        if let Ok(mut m) = self.message.lock() {
            *m = message.into();
        }
    }

    /// Records `n` more finished items and draws if the throttle allows it.
    pub fn tick(&self, n: usize) {
        let done = self.done.fetch_add(n, Ordering::Relaxed) + n;
        let now_ms = self.start.elapsed().as_millis() as u64;
        if self
            .throttle
            .should_draw(now_ms, done - n, done, self.total)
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
        // An empty job is complete: a full bar.
        let filled = (done * width)
            .checked_div(self.total)
            .map_or(width, |f| f.min(width));
        let bar: String = (0..width)
            .map(|i| if i < filled { '=' } else { ' ' })
            .collect();
        let message = self.message.lock().map(|m| m.clone()).unwrap_or_default();
        let line = format!(
            "{} [{bar}] {done}/{} {rate:.1}/s ETA {eta:.0}s {message}",
            self.label, self.total
        );
        let line = line.trim_end();
        let mut err = std::io::stderr().lock();
        if self.terminal {
            let _ = write!(err, "\r{line}\x1b[K");
        } else {
            let _ = writeln!(err, "{line}");
        }
        let _ = err.flush();
    }
}

/// Which updates are drawn, on a clock given by the caller (so the tests can drive it): the one
/// that reaches the total always, any other only `interval_ms` after the previous drawing, and
/// of several threads racing for one slot only the first.
struct Throttle {
    interval_ms: u64,
    /// Clock reading of the last drawing (0 at the start, so the first comes after one interval).
    last_ms: AtomicU64,
}

impl Throttle {
    fn new(interval_ms: u64) -> Self {
        Throttle {
            interval_ms,
            last_ms: AtomicU64::new(0),
        }
    }

    /// Whether the update that moved the count from `before` to `done` (of `total`) at time
    /// `now_ms` is drawn.
    fn should_draw(&self, now_ms: u64, before: usize, done: usize, total: usize) -> bool {
        let last = self.last_ms.load(Ordering::Relaxed);
        if before < total && done >= total {
            self.last_ms.store(now_ms, Ordering::Relaxed);
            return true;
        }
        now_ms >= last.saturating_add(self.interval_ms)
            && self
                .last_ms
                .compare_exchange(last, now_ms, Ordering::Relaxed, Ordering::Relaxed)
                .is_ok()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 60 s job ticking every 10 ms prints a line every 5 s and the final one: 12 lines, the
    /// last at the final count, instead of 6000.
    #[test]
    fn off_a_terminal_a_line_every_interval_and_the_last() {
        let throttle = Throttle::new(LOG_INTERVAL_MS);
        let total = 6000;
        let drawn: Vec<(u64, usize)> = (1..=total)
            .filter_map(|done| {
                let now_ms = done as u64 * 10;
                throttle
                    .should_draw(now_ms, done - 1, done, total)
                    .then_some((now_ms, done))
            })
            .collect();
        let times: Vec<u64> = drawn.iter().map(|d| d.0).collect();
        let expected: Vec<u64> = (1..=12).map(|i| i * LOG_INTERVAL_MS).collect();
        assert_eq!(times, expected);
        assert_eq!(drawn.last(), Some(&(60_000, total)));
    }

    /// A job shorter than one interval prints only its final count; a burst of updates at one
    /// instant draws once.
    #[test]
    fn short_jobs_and_bursts_draw_once() {
        let throttle = Throttle::new(LOG_INTERVAL_MS);
        let drawn = (1..=100)
            .filter(|&done| throttle.should_draw(done as u64 * 10, done - 1, done, 100))
            .count();
        assert_eq!(drawn, 1);
        let throttle = Throttle::new(TERMINAL_INTERVAL_MS);
        let drawn = (1..=50)
            .filter(|&done| throttle.should_draw(250, done - 1, done, 100))
            .count();
        assert_eq!(drawn, 1);
    }
}
