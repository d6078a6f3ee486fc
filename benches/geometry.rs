//! Geometry benchmarks: radius search (kiddo raw vs our exact sorted tables vs scipy's cKDTree)
//! and the whole KPFCNN pyramid, on a real 7-Scenes fragment when the data is present.
//!
//! Run: `cargo bench --bench geometry` (set MATR_DATA to the data folder if it is elsewhere).

use std::path::PathBuf;
use std::time::Instant;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use matr::geometry::camera::back_project;
use matr::geometry::cloud_io::write_npy;
use matr::geometry::{
    build_pyramid, calibrate_neighbor_limits, grid_subsample, DepthImage, Intrinsics, PointIndex,
    PyramidConfig, Rigid,
};
use rayon::prelude::*;

const MAX_POINTS: usize = 30_000;
const RADIUS: f64 = 0.0625;

/// Median wall time in milliseconds of `runs` calls.
fn time_ms<T>(runs: usize, mut f: impl FnMut() -> T) -> (f64, T) {
    let mut times = Vec::with_capacity(runs);
    let mut last = None;
    for _ in 0..runs {
        let start = Instant::now();
        last = Some(std::hint::black_box(f()));
        times.push(start.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    (times[runs / 2], last.expect("runs > 0"))
}

#[path = "../tests/shared_data/mod.rs"]
mod shared_data;

fn read_pose(path: &std::path::Path) -> Result<Rigid, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let v: Vec<f64> = text
        .split_whitespace()
        .map(|t| {
            t.parse()
                .map_err(|_| format!("{}: bad number", path.display()))
        })
        .collect::<Result<_, _>>()?;
    if v.len() != 16 {
        return Err(format!("{}: expected 16 numbers", path.display()));
    }
    let rows = std::array::from_fn(|r| std::array::from_fn(|c| v[4 * r + c]));
    Rigid::from_rows(&rows)
        .map(|pose| pose.orthonormalized())
        .map_err(|e| format!("{}: {e}", path.display()))
}

/// The first 25-frame fragment of redkitchen seq-01, fused in frame 0's camera and voxelised
/// at 2.5 cm (docs/conventions.md), printing the fusion timings.
/// A cloud and a description of where it came from.
type Labelled = (Vec<[f32; 3]>, String);

fn real_fragment() -> Option<Result<Labelled, String>> {
    let seq = shared_data::redkitchen_seq01()?;
    if !seq.is_dir() {
        return None;
    }
    Some((|| {
        let k = Intrinsics::read_file(&seq.join("../camera-intrinsics.txt"))
            .unwrap_or_else(|_| Intrinsics::seven_scenes());
        let first = read_pose(&seq.join("frame-000000.pose.txt"))?;
        let start = Instant::now();
        let mut fused = Vec::new();
        let mut read_ms = 0.0;
        for f in 0..25 {
            let t = Instant::now();
            let depth = DepthImage::read_png(&seq.join(format!("frame-{f:06}.depth.png")))
                .map_err(|e| e.to_string())?;
            read_ms += t.elapsed().as_secs_f64() * 1e3;
            let camera_to_first =
                first.inverse() * read_pose(&seq.join(format!("frame-{f:06}.pose.txt")))?;
            let (points, _) = back_project(&depth, &k).compact();
            fused.extend(camera_to_first.apply_points(&points));
        }
        let fuse_ms = start.elapsed().as_secs_f64() * 1e3;
        let (grid_ms, cloud) = time_ms(3, || grid_subsample(&fused, 0.025).unwrap());
        println!(
            "fragment fusion: 25 frames, {} raw points; read+back-project+transform {fuse_ms:.0} ms \
             (of which PNG decode {read_ms:.0} ms); grid subsample at 2.5 cm {grid_ms:.0} ms -> {} points",
            fused.len(),
            cloud.len()
        );
        Ok((
            cloud,
            "7-Scenes redkitchen seq-01 frames 0-24 fused at 2.5 cm".to_string(),
        ))
    })())
}

/// A synthetic room (floor, two walls, a table) voxelised at 2.5 cm.
fn synthetic_fragment() -> Vec<[f32; 3]> {
    let mut rng = matr::rng::SplitMix64::new(42);
    let mut uniform = move || rng.next_f64() as f32;
    let mut raw = Vec::new();
    for _ in 0..400_000 {
        let (u, v) = (uniform(), uniform());
        let p = match (uniform() * 4.0) as u32 {
            0 => [u * 4.0, v * 3.0, 0.0],
            1 => [0.0, u * 3.0, v * 2.5],
            2 => [u * 4.0, 3.0, v * 2.5],
            _ => [1.0 + u * 1.2, 1.0 + v * 0.8, 0.75],
        };
        raw.push(p);
    }
    grid_subsample(&raw, 0.025).unwrap()
}

/// Keeps `MAX_POINTS` points chosen by a seeded shuffle (the loader's `max_points` rule).
fn cap(mut cloud: Vec<[f32; 3]>) -> Vec<[f32; 3]> {
    let mut state = 7u64;
    for i in (1..cloud.len()).rev() {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        cloud.swap(i, (state >> 33) as usize % (i + 1));
    }
    cloud.truncate(MAX_POINTS);
    cloud
}

/// scipy cKDTree build + unsorted `query_ball_point` in ms: (1 thread, all threads).
fn scipy_ms(cloud: &[[f32; 3]]) -> Option<(f64, f64)> {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let python = root.join(".venv/bin/python");
    if !python.exists() {
        return None;
    }
    let path = std::env::temp_dir().join(format!("matr-bench-{}.npy", std::process::id()));
    write_npy(&path, cloud).ok()?;
    let out = std::process::Command::new(python)
        .arg(root.join("benches/geometry_scipy.py"))
        .arg(&path)
        .arg(RADIUS.to_string())
        .output()
        .ok()?;
    let _ = std::fs::remove_file(&path);
    if !out.status.success() {
        return None;
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let mut times = text.split_whitespace().map(|t| t.parse::<f64>().ok());
    Some((times.next()??, times.next()??))
}

fn main() {
    println!("threads: {}", rayon::current_num_threads());
    let (cloud, source) = match real_fragment() {
        Some(Ok(found)) => found,
        Some(Err(e)) => {
            println!("real fragment unusable ({e}); using a synthetic room");
            (synthetic_fragment(), "synthetic room at 2.5 cm".to_string())
        }
        None => {
            println!("7-Scenes data not found; using a synthetic room");
            (synthetic_fragment(), "synthetic room at 2.5 cm".to_string())
        }
    };
    let cloud = cap(cloud);
    println!("cloud: {} points ({source})", cloud.len());

    let (build_ms, tree) = time_ms(5, || {
        ImmutableKdTree::<f32, 3>::new_from_slice(&cloud).unwrap()
    });
    let r2 = (RADIUS * RADIUS) as f32;
    let (raw_ms, raw_total) = time_ms(5, || {
        cloud
            .par_iter()
            .map(|q| {
                tree.query(q)
                    .within::<SquaredEuclidean<f32>>(r2)
                    .unsorted()
                    .execute()
                    .len()
            })
            .sum::<usize>()
    });
    let index = PointIndex::new(&cloud).unwrap();
    let (full_ms, full) = time_ms(5, || {
        index.radius_table(&cloud, RADIUS, usize::MAX).unwrap()
    });
    let (capped_ms, _) = time_ms(5, || index.radius_table(&cloud, RADIUS, 40).unwrap());
    let ours_total: usize = full.counts.iter().map(|&c| c as usize).sum();
    assert_eq!(
        ours_total, raw_total,
        "exact and raw kiddo disagree on the neighbour count"
    );
    println!(
        "radius search r = {RADIUS} m, {} queries = supports, mean {:.1} neighbours:",
        cloud.len(),
        raw_total as f64 / cloud.len() as f64
    );
    println!("  kiddo tree build                  {build_ms:8.1} ms");
    println!("  kiddo within, unsorted (raw)      {raw_ms:8.1} ms");
    println!(
        "  PointIndex::radius_table, no cap  {full_ms:8.1} ms  (exact f64, sorted; {:.2}x raw)",
        full_ms / raw_ms
    );
    println!("  PointIndex::radius_table, cap 40  {capped_ms:8.1} ms");
    match scipy_ms(&cloud) {
        Some((one, all)) => {
            let ours = build_ms + full_ms;
            println!("  scipy cKDTree build + query_ball_point (unsorted, f64):");
            println!(
                "    1 thread {one:8.1} ms, all threads {all:8.1} ms; \
                 ours (build + sorted table) {ours:.1} ms = {:.2}x faster than scipy's best",
                one.min(all) / ours
            );
        }
        None => println!("  scipy cKDTree: not measured (no .venv or scipy failed)"),
    }

    let geometry = PyramidConfig::with_limits(vec![0; 4]);
    let (calib_ms, limits) = time_ms(3, || {
        calibrate_neighbor_limits([&cloud], &geometry).unwrap()
    });
    let config = PyramidConfig::with_limits(limits.clone());
    let (pyramid_ms, pyramid) = time_ms(5, || build_pyramid(&cloud, &config).unwrap());
    let sizes: Vec<usize> = pyramid.points.iter().map(Vec::len).collect();
    println!("pyramid: levels {sizes:?}, limits {limits:?} (calibrated on this cloud alone)");
    println!("  build_pyramid (4 levels, 10 tables)   {pyramid_ms:8.1} ms");
    println!("  calibration pass (limits 180)         {calib_ms:8.1} ms");
}
