//! The two backbones at paper size, matr against our PyTorch reference (`backbones_torch.py`,
//! the classes of fixtures/reference/gen_model.py, float32, the same threads), on the same inputs:
//! the image backbone on a 480×640 image, the point backbone on a real 7-Scenes fragment
//! (redkitchen frames 0–24 fused at 2.5 cm, capped at 20 000 points by a seeded shuffle) with its
//! pyramid at the paper's limits. Forward (no tape) and forward + backward of sum(outputs), best
//! wall time of MATR_BENCH_RUNS (default 2) after a warm-up, and the peak resident memory of the
//! process that ran it (each measurement runs in a fresh child process, so peaks do not mix).
//!
//! A last row times all four networks together (both backbones, the fusion transformer and the
//! patch pyramid; no matching or losses), matr only. `MATR_BENCH_PRESET=cpu` measures another
//! preset (default paper-7scenes; the PyTorch side reads the same preset file).
//!
//! Run: `cargo bench --bench backbones` (needs the shared data; PyTorch side when .venv exists).

use matr::data::prepare::fuse_fragment;
use matr::data::sequence::find_seven_scenes_sequences;
use matr::geometry::{build_pyramid, PyramidConfig};
use matr::model::{npz, Model, PointGraph, Preset};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

#[path = "../tests/shared_data/mod.rs"]
mod shared_data;

const CAP: usize = 20_000;
const CHILD: &str = "MATR_BENCH_BACKBONE";

fn preset_name() -> String {
    std::env::var("MATR_BENCH_PRESET").unwrap_or_else(|_| "paper-7scenes".into())
}

fn runs() -> usize {
    std::env::var("MATR_BENCH_RUNS")
        .ok()
        .and_then(|s| s.parse().ok())
        .filter(|&n| n > 0)
        .unwrap_or(2)
}

/// Peak resident set of this process (VmHWM), MiB.
fn peak_mib() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

/// `.npy` bytes of `data` with `shape` (f32 points, i64 tables as NumPy expects them).
fn npy<T: npyz::AutoSerialize>(shape: &[u64], data: impl Iterator<Item = T>) -> Vec<u8> {
    use npyz::WriterBuilder;
    let mut out = Vec::new();
    let mut w = npyz::WriteOptions::new()
        .default_dtype()
        .shape(shape)
        .writer(&mut out)
        .begin_nd()
        .unwrap();
    w.extend(data).unwrap();
    w.finish().unwrap();
    out
}

/// The fragment's pyramid, written for both sides as an `.npz` (points_l, neighbors_l, …).
fn prepare_inputs(seq: &Path, out: &Path) -> Result<String, String> {
    let root = seq.parent().ok_or("no scene folder")?;
    let sequences = find_seven_scenes_sequences(root).map_err(|e| e.to_string())?;
    let sequence = sequences.first().ok_or("no sequence")?;
    let fragment = fuse_fragment(sequence, 0, (640, 480), None).map_err(|e| e.to_string())?;
    let mut points = fragment.points;
    let mut rng = matr::rng::SplitMix64::new(7351);
    let full = points.len();
    if points.len() > CAP {
        let order = rng.permutation(points.len());
        points = order[..CAP].iter().map(|&i| points[i]).collect();
    }
    let preset = Preset::load(&preset_name()).map_err(|e| e.to_string())?;
    let config = PyramidConfig::with_limits(preset.default_neighbor_limits.clone());
    let pyramid = build_pyramid(&points, &config).map_err(|e| e.to_string())?;
    let mut members = Vec::new();
    for (l, pts) in pyramid.points.iter().enumerate() {
        let flat: Vec<f32> = pts.iter().flatten().copied().collect();
        members.push((
            format!("points_{l}"),
            npy(&[pts.len() as u64, 3], flat.into_iter()),
        ));
    }
    for (kind, tables) in [
        ("neighbors", &pyramid.neighbors),
        ("subsampling", &pyramid.subsampling),
        ("upsampling", &pyramid.upsampling),
    ] {
        for (l, t) in tables.iter().enumerate() {
            members.push((
                format!("{kind}_{l}"),
                npy(
                    &[t.rows as u64, t.width as u64],
                    t.indices.iter().map(|&v| v as i64),
                ),
            ));
        }
    }
    npz::write(out, &members).map_err(|e| e.to_string())?;
    let sizes: Vec<usize> = pyramid.points.iter().map(Vec::len).collect();
    let widths: Vec<usize> = pyramid.neighbors.iter().map(|t| t.width).collect();
    Ok(format!(
        "fragment of {full} points capped at {CAP}; levels {sizes:?}, neighbour widths {widths:?}"
    ))
}

fn read_graph(path: &Path) -> PointGraph {
    let members: std::collections::HashMap<String, Vec<u8>> =
        npz::read(path).unwrap().into_iter().collect();
    let floats = |k: &str| -> Vec<f32> {
        npyz::NpyFile::new(&members[k][..])
            .unwrap()
            .into_vec()
            .unwrap()
    };
    let table = |k: &str| {
        let f = npyz::NpyFile::new(&members[k][..]).unwrap();
        let width = f.shape()[1] as usize;
        let v: Vec<i64> = f.into_vec().unwrap();
        (
            v.iter().map(|&i| i as u32).collect::<Vec<_>>().into(),
            width,
        )
    };
    PointGraph {
        points: (0..4)
            .map(|l| {
                floats(&format!("points_{l}"))
                    .chunks_exact(3)
                    .map(|c| [c[0], c[1], c[2]])
                    .collect()
            })
            .collect(),
        neighbors: (0..4).map(|l| table(&format!("neighbors_{l}"))).collect(),
        subsampling: (0..3).map(|l| table(&format!("subsampling_{l}"))).collect(),
        upsampling: (0..3).map(|l| table(&format!("upsampling_{l}"))).collect(),
    }
}

/// One measurement in this (child) process: prints `ms peak_mib`.
fn child(spec: &str, inputs: &Path) {
    let (part, mode) = spec.split_once(':').expect("part:mode");
    let preset = Preset::load(&preset_name()).unwrap();
    let model = Model::new(&preset, 7351);
    let graph = (part != "image").then(|| read_graph(inputs));
    let mut rng = matr::rng::SplitMix64::new(1);
    let (h, w) = (preset.image.height, preset.image.width);
    let image = autodiff::Tensor::uniform(&[1, 1, h, w], -0.5, 0.5, &mut rng);
    let once = || -> f64 {
        let start = Instant::now();
        let mut tape = if mode == "train" {
            autodiff::Tape::new()
        } else {
            autodiff::Tape::inference()
        };
        let w = &model.weights;
        let outs = if part == "image" {
            let x = tape.constant(image.clone());
            let f = model.image.forward(&mut tape, w, x).unwrap();
            vec![f.l4, f.f_img]
        } else {
            let f = model
                .point
                .forward(&mut tape, w, graph.as_ref().unwrap())
                .unwrap();
            vec![f.stages[3], f.f_pcd]
        };
        if mode == "train" {
            let sums: Vec<_> = outs
                .iter()
                .map(|&o| tape.sum(o, &[], false).unwrap())
                .collect();
            let loss = tape.add(sums[0], sums[1]).unwrap();
            let mut store = model.weights.params.clone();
            tape.backward(loss, &mut store).unwrap();
        }
        start.elapsed().as_secs_f64() * 1e3
    };
    once();
    let best = (0..runs()).map(|_| once()).fold(f64::INFINITY, f64::min);
    println!("{best:.1} {:.0}", peak_mib());
}

fn measure(cmd: &mut Command) -> Result<(f64, f64), String> {
    let out = cmd.output().map_err(|e| e.to_string())?;
    if !out.status.success() {
        return Err(String::from_utf8_lossy(&out.stderr).trim().to_string());
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text.lines().last().ok_or("no output")?;
    let mut f = line.split_whitespace().map(|v| v.parse::<f64>());
    match (f.next(), f.next()) {
        (Some(Ok(ms)), Some(Ok(mib))) => Ok((ms, mib)),
        _ => Err(format!("unexpected output {line:?}")),
    }
}

fn main() {
    let inputs =
        std::env::temp_dir().join(format!("matr-bench-backbones-{}.npz", std::process::id()));
    if let Ok(spec) = std::env::var(CHILD) {
        let path = PathBuf::from(std::env::var("MATR_BENCH_INPUTS").unwrap());
        return child(&spec, &path);
    }
    let Some(seq) = shared_data::redkitchen_seq01() else {
        return;
    };
    match prepare_inputs(&seq, &inputs) {
        Ok(what) => println!("point input: {what}"),
        Err(e) => return eprintln!("cannot build the point input: {e}"),
    }
    let python = Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/backbones_torch.py");
    let threads = rayon::current_num_threads();
    println!(
        "{}, {threads} threads, best of {} runs after a warm-up; peak RSS of the measuring process",
        preset_name(),
        runs()
    );
    println!(
        "{:<34} {:>11} {:>9} {:>11} {:>9} {:>7}",
        "", "matr ms", "MiB", "torch ms", "MiB", "ratio"
    );
    for (part, mode, label) in [
        ("image", "eval", "image backbone forward"),
        ("image", "train", "image backbone forward+backward"),
        ("point", "eval", "point backbone forward"),
        ("point", "train", "point backbone forward+backward"),
        ("all", "eval", "all four networks forward"),
        ("all", "train", "all four networks forward+backward"),
    ] {
        let spec = format!("{part}:{mode}");
        let ours = measure(
            Command::new(std::env::current_exe().unwrap())
                .env(CHILD, &spec)
                .env("MATR_BENCH_INPUTS", &inputs),
        );
        // The PyTorch reference has no "all" measurement (an empty error prints nothing).
        let theirs = if part == "all" {
            Err(String::new())
        } else if python.exists() {
            measure(
                Command::new(&python)
                    .arg(&script)
                    .arg(&spec)
                    .arg(&inputs)
                    .arg(runs().to_string())
                    .arg(threads.to_string()),
            )
        } else {
            Err("no .venv/bin/python".into())
        };
        let cell = |r: &Result<(f64, f64), String>| match r {
            Ok((ms, mib)) => format!("{ms:>11.1} {mib:>9.0}"),
            Err(_) => format!("{:>11} {:>9}", "-", "-"),
        };
        let ratio = match (&ours, &theirs) {
            (Ok(a), Ok(b)) => format!("{:>7.2}", a.0 / b.0),
            _ => format!("{:>7}", "-"),
        };
        println!("{label:<34} {} {} {ratio}", cell(&ours), cell(&theirs));
        for (who, r) in [("matr", &ours), ("torch", &theirs)] {
            match r {
                Err(e) if !e.is_empty() => eprintln!("  {who}: {e}"),
                _ => {}
            }
        }
    }
    if std::env::var_os("MATR_BENCH_KEEP_INPUTS").is_some() {
        eprintln!("point input kept at {}", inputs.display());
    } else {
        let _ = std::fs::remove_file(&inputs);
    }
}
