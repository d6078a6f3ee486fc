//! PnP-RANSAC benchmark: matr (LO-RANSAC and the OpenCV-like reference mode) against OpenCV's
//! `solvePnPRansac` on the same synthetic problems.
//!
//! 1000 correspondences per problem (f = 585 px at 640×480, points at 1–6 m, 1 px noise,
//! outliers uniform over the image) at inlier ratios 0.5, 0.3 and 0.1, 20 seeds each. Success:
//! rotation error < 2° and translation error < 5 cm. OpenCV runs when `.venv/bin/python` exists
//! at the workspace root (through `benches/pnp_opencv.py`, on the problems written as .npy).
//!
//! Each cell: successes, median time per call and (matr) median number of samples drawn.
//!
//! Run: `cargo bench --bench pnp`

#[path = "../tests/pnp_support/mod.rs"]
mod pnp_support;

use matr::geometry::Rigid;
use matr::pnp::{solve_pnp_ransac, RansacParams};
use nalgebra::{Matrix3, Vector3};
use pnp_support::{pose_errors, scene, Synthetic};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

const N: usize = 1000;
const SEEDS: u64 = 20;
const RATIOS: [f64; 3] = [0.5, 0.3, 0.1];

fn problem_name(ratio: f64, seed: u64) -> String {
    format!("r{:02}_s{seed:02}", (ratio * 100.0).round() as u32)
}

fn problem(ratio: f64, seed: u64) -> Synthetic {
    scene(
        10_000 + seed + (ratio * 1000.0) as u64,
        N,
        ratio,
        1.0,
        false,
    )
}

fn success(pose: Option<&Rigid>, truth: &Rigid) -> bool {
    pose.is_some_and(|p| {
        let (r, t) = pose_errors(p, truth);
        r < 2.0 && t < 0.05
    })
}

#[derive(Default)]
struct Tally {
    ok: usize,
    seconds: Vec<f64>,
    /// Samples drawn per call (matr only).
    iterations: Vec<usize>,
}

impl Tally {
    fn median_ms(&mut self) -> f64 {
        self.seconds.sort_by(f64::total_cmp);
        let n = self.seconds.len();
        if n == 0 {
            return f64::NAN;
        }
        1e3 * if n % 2 == 1 {
            self.seconds[n / 2]
        } else {
            0.5 * (self.seconds[n / 2 - 1] + self.seconds[n / 2])
        }
    }
}

fn run_matr(s: &Synthetic, params: &RansacParams, tally: &mut Tally) {
    let start = Instant::now();
    let result =
        solve_pnp_ransac(&s.points, &s.pixels, &s.k, params).expect("valid synthetic input");
    tally.seconds.push(start.elapsed().as_secs_f64());
    tally.iterations.push(result.iterations());
    tally.ok += success(result.transform(), &s.truth) as usize;
}

fn write_problem(path: &Path, s: &Synthetic) -> std::io::Result<()> {
    use npyz::WriterBuilder;
    let file = std::io::BufWriter::new(std::fs::File::create(path)?);
    let mut writer = npyz::WriteOptions::new()
        .default_dtype()
        .shape(&[s.points.len() as u64, 5])
        .writer(file)
        .begin_nd()?;
    for (p, px) in s.points.iter().zip(&s.pixels) {
        writer.extend([px[0], px[1], p.x, p.y, p.z])?;
    }
    writer.finish()
}

/// OpenCV results by problem name: (seconds, pose), or `None` when OpenCV is not available.
fn run_opencv(
    problems: &[(f64, String, Synthetic)],
) -> Option<HashMap<String, (f64, Option<Rigid>)>> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let python = root.join(".venv/bin/python");
    if !python.exists() {
        eprintln!("OpenCV column skipped: {} not found", python.display());
        return None;
    }
    let dir: PathBuf = std::env::temp_dir().join(format!("matr-pnp-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).ok()?;
    let k = &problems[0].2.k;
    std::fs::write(
        dir.join("intrinsics.txt"),
        format!("{} {} {} {}", k.fx(), k.fy(), k.cx(), k.cy()),
    )
    .ok()?;
    for (_, name, s) in problems {
        write_problem(&dir.join(format!("{name}.npy")), s).ok()?;
    }
    let output = std::process::Command::new(&python)
        .arg(root.join("benches/pnp_opencv.py"))
        .arg(&dir)
        .output();
    let _ = std::fs::remove_dir_all(&dir);
    let output = output.ok()?;
    if !output.status.success() {
        eprintln!(
            "OpenCV column skipped: {}",
            String::from_utf8_lossy(&output.stderr)
        );
        return None;
    }
    let mut results = HashMap::new();
    for line in String::from_utf8_lossy(&output.stdout).lines() {
        let v: serde_json::Value = serde_json::from_str(line).ok()?;
        let pose = v["transform"].as_array().map(|rows| {
            let m = |i: usize, j: usize| rows[i][j].as_f64().unwrap_or(f64::NAN);
            Rigid {
                rotation: Matrix3::from_fn(&m),
                translation: Vector3::new(m(0, 3), m(1, 3), m(2, 3)),
            }
        });
        results.insert(
            v["name"].as_str()?.to_string(),
            (v["seconds"].as_f64()?, pose),
        );
    }
    Some(results)
}

fn main() {
    let problems: Vec<(f64, String, Synthetic)> = RATIOS
        .iter()
        .flat_map(|&r| (0..SEEDS).map(move |s| (r, problem_name(r, s), problem(r, s))))
        .collect();
    let opencv = run_opencv(&problems);

    println!("PnP-RANSAC, {N} correspondences, 1 px noise, {SEEDS} seeds per ratio; success = rot < 2° and trans < 5 cm");
    println!(
        "{:>6} | {:>27} | {:>27} | {:>22} | {:>12}",
        "ratio", "matr LO-RANSAC", "matr reference", "OpenCV P3P-RANSAC", "OpenCV / LO"
    );
    for &ratio in &RATIOS {
        let (mut lo, mut reference, mut cv) =
            (Tally::default(), Tally::default(), Tally::default());
        for (seed, (_, name, s)) in problems.iter().filter(|p| p.0 == ratio).enumerate() {
            let seed = seed as u64;
            run_matr(
                s,
                &RansacParams {
                    seed,
                    ..RansacParams::default()
                },
                &mut lo,
            );
            run_matr(
                s,
                &RansacParams {
                    seed,
                    ..RansacParams::reference()
                },
                &mut reference,
            );
            if let Some((seconds, pose)) = opencv.as_ref().and_then(|m| m.get(name)) {
                cv.seconds.push(*seconds);
                cv.ok += success(pose.as_ref(), &s.truth) as usize;
            }
        }
        let cell = |t: &mut Tally| {
            let ms = t.median_ms();
            t.iterations.sort_unstable();
            let samples = t
                .iterations
                .get(t.iterations.len() / 2)
                .map_or(String::new(), |k| format!(" {k:>6} it"));
            format!("{:>2}/{SEEDS} {ms:>9.2} ms{samples}", t.ok)
        };
        let lo_ms = lo.median_ms();
        let (lo_cell, ref_cell) = (cell(&mut lo), cell(&mut reference));
        let (cv_cell, ratio_cell) = if cv.seconds.is_empty() {
            ("n/a".to_string(), "n/a".to_string())
        } else {
            let cv_ms = cv.median_ms();
            (cell(&mut cv), format!("{:.1}×", cv_ms / lo_ms))
        };
        println!("{ratio:>6} | {lo_cell:>27} | {ref_cell:>27} | {cv_cell:>22} | {ratio_cell:>12}");
    }
}
