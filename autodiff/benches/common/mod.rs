//! Shared by the `harness = false` benches: timing and the optional PyTorch companion run.

use std::collections::HashMap;
use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

/// A positive count from the environment variable `name`, else `default`.
fn count_from_env(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|s| s.parse().ok())
        .filter(|&n: &usize| n > 0)
        .unwrap_or(default)
}

/// Timed runs per measurement (after one untimed warm-up); `MATR_BENCH_RUNS` overrides.
pub fn runs() -> usize {
    count_from_env("MATR_BENCH_RUNS", 5)
}

/// Best (least) wall time in milliseconds of `runs` calls of `measure`, after one warm-up call.
/// The best rather than the median because on a shared host other tenants slow single runs by
/// up to 2× (docs/performance.md), and the least disturbed run is the figure that repeats.
/// `measure` does its own setup and returns the milliseconds of the part being measured, so
/// per-run setup (building inputs) stays out of the figure.
pub fn best_ms(runs: usize, mut measure: impl FnMut() -> f64) -> f64 {
    measure();
    (0..runs).map(|_| measure()).fold(f64::INFINITY, f64::min)
}

/// Milliseconds taken by `f`.
pub fn time_ms<T>(f: impl FnOnce() -> T) -> (T, f64) {
    let start = Instant::now();
    let out = f();
    (out, start.elapsed().as_secs_f64() * 1e3)
}

/// Runs `benches/torch_ref.py <kind> <runs>` with the workspace's `.venv/bin/python` and returns its
/// `key -> milliseconds` figures, or why there are none.
pub fn torch_reference(kind: &str, runs: usize) -> Result<HashMap<String, f64>, String> {
    let crate_dir = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let python = crate_dir.join("../.venv/bin/python");
    if !python.exists() {
        return Err(format!(
            "no {} (a Python with torch), so no PyTorch comparison",
            python.display()
        ));
    }
    let script = crate_dir.join("benches/torch_ref.py");
    let output = Command::new(&python)
        .arg(&script)
        .arg(kind)
        .arg(runs.to_string())
        .output()
        .map_err(|e| format!("cannot run {}: {e}", python.display()))?;
    if !output.status.success() {
        let stderr = String::from_utf8_lossy(&output.stderr);
        return Err(format!("{} failed: {}", script.display(), stderr.trim()));
    }
    let mut figures = HashMap::new();
    for line in String::from_utf8_lossy(&output.stdout).lines() {
        let mut fields = line.split_whitespace();
        if let (Some(key), Some(value)) = (fields.next(), fields.next()) {
            let ms = value
                .parse()
                .map_err(|_| format!("torch_ref.py printed {line:?}"))?;
            figures.insert(key.to_string(), ms);
        }
    }
    Ok(figures)
}

/// Rounds of a whole comparison (`MATR_BENCH_ROUNDS`, default 2): each round runs the PyTorch
/// side and then matr's, and every figure is the best over the rounds, so that a burst of load
/// on the shared host during one side's turn does not decide the ratio.
pub fn rounds() -> usize {
    count_from_env("MATR_BENCH_ROUNDS", 2)
}

/// `torch_reference` once per round, merged to the best time per key (the first failure, if
/// every round failed).
pub fn torch_round(best: &mut Result<HashMap<String, f64>, String>, kind: &str, runs: usize) {
    match (torch_reference(kind, runs), &mut *best) {
        (Ok(new), Ok(old)) => {
            for (key, ms) in new {
                let slot = old.entry(key).or_insert(f64::INFINITY);
                *slot = slot.min(ms);
            }
        }
        (Ok(new), Err(_)) => *best = Ok(new),
        (Err(_), _) => {}
    }
}

/// "x.xx" for the ratio matr / PyTorch of two times (above 1 = matr is slower), or "-".
pub fn ratio(matr_ms: f64, torch_ms: Option<f64>) -> String {
    torch_ms.map_or_else(|| "-".to_string(), |t| format!("{:.2}", matr_ms / t))
}
