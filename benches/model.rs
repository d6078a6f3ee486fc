//! The network at a preset's size (default paper-7scenes; `MATR_BENCH_PRESET=cpu` for another),
//! matr against our PyTorch reference (`model_torch.py`: the classes of
//! fixtures/reference/gen_model.py and the torch matching of gen_matching.py, float32, the same
//! threads), on the same real pair: redkitchen frame 0's image and depth (resized to the preset's
//! size) and the fragment of frames 0–24 fused in frame 0's camera at 2.5 cm, capped at the
//! preset's training cap (`point.max_points_train`) by a seeded shuffle, with its pyramid at the
//! preset's default limits.
//!
//! Rows: each backbone forward (no tape) and forward + backward of sum(outputs); the whole model's
//! `forward_eval` (matching, no PnP; with the pose, so it also computes the ground-truth overlaps,
//! and again without one, as `matr register` runs it) and one training step (forward, both
//! losses, backward). Best
//! wall time of MATR_BENCH_RUNS (default 2) after a warm-up, and the peak resident memory of the
//! process that ran it (each measurement runs in a fresh child process). matr's whole-model rows
//! also print the time of each module (of the best run) and each module's peak resident memory
//! (a further pass with the buffer pool off, the resident set sampled every millisecond). The reference's geometry (patches, overlaps, ground-truth
//! pairs) is computed once by matr and given to both sides; matr's rows include computing it.
//!
//! Run: `cargo bench --bench model` (needs the shared data; the PyTorch side when .venv exists);
//! `MATR_BENCH_ONLY=image` (or `point`, `model`) measures those rows only.

use matr::data::prepare::fuse_fragment;
use matr::data::sequence::find_seven_scenes_sequences;
use matr::geometry::ground_truth_correspondences;
use matr::geometry::{DepthImage, Intrinsics};
use matr::model::input::prepare;
use matr::model::network::{forward_eval, forward_train, FineMap, ModuleTimes, PairInput};
use matr::model::{npz, FinePixels, Model, PointGraph, Preset};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::Instant;

#[path = "../tests/shared_data/mod.rs"]
mod shared_data;

const CHILD: &str = "MATR_BENCH_MODEL";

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

/// `.npy` bytes of `data` with `shape`.
fn npy<T: npyz::AutoSerialize>(shape: &[usize], data: impl Iterator<Item = T>) -> Vec<u8> {
    use npyz::WriterBuilder;
    let shape: Vec<u64> = shape.iter().map(|&s| s as u64).collect();
    let mut out = Vec::new();
    let mut w = npyz::WriteOptions::new()
        .default_dtype()
        .shape(&shape)
        .writer(&mut out)
        .begin_nd()
        .unwrap();
    w.extend(data).unwrap();
    w.finish().unwrap();
    out
}

/// The pair at the preset's size, written for both sides: image, depth, intrinsics, the
/// pyramid, the fine loss's sampled ground-truth pairs and the overlaps.
fn prepare_inputs(seq: &Path, out: &Path) -> Result<String, String> {
    let root = seq.parent().ok_or("no scene folder")?;
    let sequences = find_seven_scenes_sequences(root).map_err(|e| e.to_string())?;
    let sequence = sequences.first().ok_or("no sequence")?;
    let fragment = fuse_fragment(sequence, 0, (640, 480), None).map_err(|e| e.to_string())?;
    let preset = Preset::load(&preset_name()).map_err(|e| e.to_string())?;
    let cap = preset.point.max_points_train;
    let mut points = fragment.points;
    let full = points.len();
    if points.len() > cap {
        let order = matr::rng::SplitMix64::new(7351).permutation(points.len());
        points = order[..cap].iter().map(|&i| points[i]).collect();
    }
    let frame = &sequence.frames[0];
    let image = image::open(&frame.colour).map_err(|e| e.to_string())?;
    let depth = DepthImage::read_png(&frame.depth).map_err(|e| e.to_string())?;
    let k = Intrinsics::seven_scenes();
    let p = prepare(
        &preset,
        &image,
        Some(&depth),
        &k,
        &points,
        &preset.default_neighbor_limits,
    )
    .map_err(|e| e.to_string())?;
    let (h, w) = (preset.image.height, preset.image.width);
    let mm = p.image.depth_mm.clone().unwrap();
    let depth_in =
        DepthImage::new(w, h, mm.iter().map(|&v| v as u16).collect()).map_err(|e| e.to_string())?;
    let [fx, fy, cx, cy] = p.image.intrinsics.map(f64::from);
    let k_in = Intrinsics::new(fx, fy, cx, cy).map_err(|e| e.to_string())?;
    let identity = matr::geometry::Rigid::identity();
    let gt =
        ground_truth_correspondences(&depth_in, &k_in, &p.graph.points[0], &identity, 0.0375, 8.0)
            .map_err(|e| e.to_string())?;
    let mut order = matr::rng::SplitMix64::new(1).permutation(gt.point_indices.len());
    order.truncate(preset.loss.fine_max_correspondences);
    let samples: Vec<(u32, u32)> = order
        .iter()
        .map(|&i| (gt.flat_pixels[i], gt.point_indices[i]))
        .collect();
    let model = Model::new(&preset, 7351);
    let transform = identity_transform();
    let mut tape = autodiff::Tape::new();
    let step = forward_train(&mut tape, &model, &p.pair(Some(transform)), &samples)
        .map_err(|e| e.to_string())?
        .ok_or("no loss on the bench pair")?;
    let mut members = vec![
        (
            "image".to_string(),
            npy(&[h, w], p.image.grey.iter().copied()),
        ),
        ("depth".to_string(), npy(&[h, w], mm.iter().copied())),
        (
            "intrinsics".to_string(),
            npy(&[4], p.image.intrinsics.iter().copied()),
        ),
        (
            "samples".to_string(),
            npy(
                &[samples.len(), 2],
                samples.iter().flat_map(|s| [s.0 as i64, s.1 as i64]),
            ),
        ),
        (
            "overlaps".to_string(),
            npy(
                &[step.overlaps.len(), 4],
                step.overlaps.iter().flat_map(|o| {
                    [
                        o.image_node as f32,
                        o.point_node as f32,
                        o.ratio_image,
                        o.ratio_points,
                    ]
                }),
            ),
        ),
    ];
    let g = &p.graph;
    for (l, pts) in g.points.iter().enumerate() {
        members.push((
            format!("points_{l}"),
            npy(&[pts.len(), 3], pts.iter().flatten().copied()),
        ));
    }
    for (kind, tables) in [
        ("neighbors", &g.neighbors),
        ("subsampling", &g.subsampling),
        ("upsampling", &g.upsampling),
    ] {
        for (l, (t, width)) in tables.iter().enumerate() {
            members.push((
                format!("{kind}_{l}"),
                npy(&[t.len() / width, *width], t.iter().map(|&v| v as i64)),
            ));
        }
    }
    npz::write(out, &members).map_err(|e| e.to_string())?;
    let sizes: Vec<usize> = g.points.iter().map(Vec::len).collect();
    Ok(format!(
        "fragment of {full} points capped at {cap}, levels {sizes:?}; image {w}×{h}; {} sampled \
         ground-truth pairs; {} overlapping patch pairs",
        samples.len(),
        step.overlaps.len()
    ))
}

fn identity_transform() -> [f32; 16] {
    std::array::from_fn(|i| if i % 5 == 0 { 1.0 } else { 0.0 })
}

/// The pair read back in a child: (image, depth, intrinsics, graph, samples).
struct Inputs {
    image: Vec<f32>,
    depth: Vec<f32>,
    intrinsics: [f32; 4],
    graph: PointGraph,
    samples: Vec<(u32, u32)>,
}

fn read_inputs(path: &Path) -> Inputs {
    let m: HashMap<String, Vec<u8>> = npz::read(path).unwrap().into_iter().collect();
    let file = |k: &str| npyz::NpyFile::new(&m[k][..]).unwrap();
    let floats = |k: &str| -> Vec<f32> { file(k).into_vec().unwrap() };
    let table = |k: &str| {
        let f = file(k);
        let width = f.shape()[1] as usize;
        let v: Vec<i64> = f.into_vec().unwrap();
        (
            v.iter().map(|&i| i as u32).collect::<Vec<_>>().into(),
            width,
        )
    };
    let samples: Vec<i64> = file("samples").into_vec().unwrap();
    Inputs {
        image: floats("image"),
        depth: floats("depth"),
        intrinsics: floats("intrinsics").try_into().unwrap(),
        graph: PointGraph {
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
        },
        samples: samples
            .chunks(2)
            .map(|s| (s[0] as u32, s[1] as u32))
            .collect(),
    }
}

/// One measurement in this (child) process: prints `ms peak_mib [module times]`.
fn child(spec: &str, path: &Path) {
    let (part, mode) = spec.split_once(':').expect("part:mode");
    let preset = Preset::load(&preset_name()).unwrap();
    let model = Model::new(&preset, 7351);
    let inputs = read_inputs(path);
    let pair = PairInput {
        image: &inputs.image,
        depth_mm: Some(&inputs.depth),
        intrinsics: inputs.intrinsics,
        graph: &inputs.graph,
        // Inference has no pose, so no ground-truth overlaps to compute.
        transform: (mode != "infer").then(identity_transform),
    };
    let (h, w) = (preset.image.height, preset.image.width);
    let image = autodiff::Tensor::new(&[1, 1, h, w], inputs.image.clone()).unwrap();
    let once = || -> (Instant, f64, ModuleTimes) {
        let start = Instant::now();
        let mut times = ModuleTimes::default();
        let mut tape = if mode == "train" {
            autodiff::Tape::new()
        } else {
            autodiff::Tape::inference()
        };
        let wt = &model.weights;
        let loss = match part {
            "image" | "point" => {
                let outs = if part == "image" {
                    let x = tape.constant(image.clone());
                    let f = model
                        .image
                        .forward(&mut tape, wt, x, FinePixels::All)
                        .unwrap();
                    [f.l4, f.f_img]
                } else {
                    let f = model.point.forward(&mut tape, wt, &inputs.graph).unwrap();
                    [f.stages[3], f.f_pcd]
                };
                let s = outs.map(|o| tape.sum(o, &[], false).unwrap());
                Some(tape.add(s[0], s[1]).unwrap())
            }
            _ if mode == "train" => {
                let step = forward_train(&mut tape, &model, &pair, &inputs.samples)
                    .unwrap()
                    .unwrap();
                times = step.times;
                Some(step.loss)
            }
            _ => {
                times = forward_eval(&mut tape, &model, &pair, FineMap::Patches)
                    .unwrap()
                    .times;
                None
            }
        };
        if let (Some(loss), "train") = (loss, mode) {
            let mut store = model.weights.params.clone();
            tape.backward(loss, &mut store).unwrap();
        }
        (start, start.elapsed().as_secs_f64() * 1e3, times)
    };
    once();
    let (mut best, mut t) = (f64::INFINITY, ModuleTimes::default());
    for _ in 0..runs() {
        let (_, ms, times) = once();
        if ms < best {
            (best, t) = (ms, times);
        }
    }
    print!("{best:.1} {:.0}", peak_mib());
    for (name, ms) in t.parts() {
        print!(" {name} {ms:.0}");
    }
    if part == "model" {
        // One more pass, untimed, with the heap counted (the buffer pool off, so that every
        // tensor is a fresh allocation freed when dropped): every millisecond a sampler takes
        // the largest live heap since its last sample, and each module's peak is the largest
        // sample inside its time window (the modules run one after another, their times from
        // the library's own laps; the backward's window follows the forward's).
        autodiff::pool::set_max_bytes(0);
        let (stop, samples) = (AtomicBool::new(false), Mutex::new(Vec::new()));
        heap::start();
        let (start, total, t) = std::thread::scope(|scope| {
            scope.spawn(|| {
                while !stop.load(Ordering::Relaxed) {
                    std::thread::sleep(std::time::Duration::from_millis(1));
                    let sample = (Instant::now(), heap::take_peak_mib());
                    samples.lock().unwrap().push(sample);
                }
            });
            let run = once();
            stop.store(true, Ordering::Relaxed);
            run
        });
        let mut windows = t.parts().to_vec();
        if mode == "train" {
            windows.push(("backward", total - t.total()));
        }
        let samples = samples.into_inner().unwrap();
        print!(" |");
        let mut from = 0.0;
        for (name, ms) in windows {
            let peak = samples
                .iter()
                .filter(|(at, _)| {
                    let offset = at.saturating_duration_since(start).as_secs_f64() * 1e3;
                    (from..from + ms).contains(&offset)
                })
                .map(|&(_, mib)| mib)
                .fold(f64::NAN, f64::max);
            print!(" {name} {peak:.0}");
            from += ms;
        }
    }
    println!();
}

/// A counting allocator for the per-module memory pass: off (one relaxed load per allocation)
/// until [`heap::start`], then the live bytes allocated since and their running maximum.
mod heap {
    use std::alloc::{GlobalAlloc, Layout, System};
    use std::sync::atomic::{AtomicBool, AtomicIsize, Ordering::Relaxed};

    static ON: AtomicBool = AtomicBool::new(false);
    static LIVE: AtomicIsize = AtomicIsize::new(0);
    static PEAK: AtomicIsize = AtomicIsize::new(0);

    fn add(bytes: isize) {
        if ON.load(Relaxed) {
            let now = LIVE.fetch_add(bytes, Relaxed) + bytes;
            PEAK.fetch_max(now, Relaxed);
        }
    }

    pub struct Counting;

    // SAFETY: every call goes to `System` unchanged; the counters only observe sizes.
    unsafe impl GlobalAlloc for Counting {
        unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
            let p = unsafe { System.alloc(layout) };
            if !p.is_null() {
                add(layout.size() as isize);
            }
            p
        }
        unsafe fn dealloc(&self, p: *mut u8, layout: Layout) {
            unsafe { System.dealloc(p, layout) };
            add(-(layout.size() as isize));
        }
        unsafe fn realloc(&self, p: *mut u8, layout: Layout, size: usize) -> *mut u8 {
            let q = unsafe { System.realloc(p, layout, size) };
            if !q.is_null() {
                add(size as isize - layout.size() as isize);
            }
            q
        }
    }

    #[global_allocator]
    static ALLOCATOR: Counting = Counting;

    /// Counts from now on, from zero.
    pub fn start() {
        LIVE.store(0, Relaxed);
        PEAK.store(0, Relaxed);
        ON.store(true, Relaxed);
    }

    /// The largest live count since the last call (MiB), restarting the maximum from now.
    pub fn take_peak_mib() -> f64 {
        let peak = PEAK.swap(LIVE.load(Relaxed), Relaxed);
        peak as f64 / (1 << 20) as f64
    }
}

/// (ms, MiB, the rest of the line).
fn measure(cmd: &mut Command) -> Result<(f64, f64, String), String> {
    let out = cmd.output().map_err(|e| e.to_string())?;
    if !out.status.success() {
        return Err(String::from_utf8_lossy(&out.stderr).trim().to_string());
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text.lines().last().ok_or("no output")?;
    let mut f = line.split_whitespace();
    match (
        f.next().map(str::parse::<f64>),
        f.next().map(str::parse::<f64>),
    ) {
        (Some(Ok(ms)), Some(Ok(mib))) => Ok((ms, mib, f.collect::<Vec<_>>().join(" "))),
        _ => Err(format!("unexpected output {line:?}")),
    }
}

fn main() {
    if let Ok(spec) = std::env::var(CHILD) {
        return child(
            &spec,
            &PathBuf::from(std::env::var("MATR_BENCH_INPUTS").unwrap()),
        );
    }
    let inputs = std::env::temp_dir().join(format!("matr-bench-model-{}.npz", std::process::id()));
    let Some(seq) = shared_data::redkitchen_seq01() else {
        return;
    };
    match prepare_inputs(&seq, &inputs) {
        Ok(what) => println!("pair: {what}"),
        Err(e) => return eprintln!("cannot build the bench pair: {e}"),
    }
    let python = Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/model_torch.py");
    let threads = rayon::current_num_threads();
    println!(
        "{}, {threads} threads, best of {} runs after a warm-up; peak RSS of the measuring process",
        preset_name(),
        runs()
    );
    println!(
        "{:<34} {:>10} {:>8} {:>10} {:>8} {:>6}",
        "", "matr ms", "MiB", "torch ms", "MiB", "ratio"
    );
    for (part, mode, label) in [
        ("image", "eval", "image backbone forward"),
        ("image", "train", "image backbone forward+backward"),
        ("point", "eval", "point backbone forward"),
        ("point", "train", "point backbone forward+backward"),
        ("model", "eval", "forward_eval (matching, no PnP)"),
        ("model", "infer", "  the same without a pose"),
        ("model", "train", "training step (losses, backward)"),
    ] {
        if std::env::var("MATR_BENCH_ONLY").is_ok_and(|only| only != part) {
            continue;
        }
        let spec = format!("{part}:{mode}");
        let ours = measure(
            Command::new(std::env::current_exe().unwrap())
                .env(CHILD, &spec)
                .env("MATR_BENCH_INPUTS", &inputs),
        );
        let theirs = if python.exists() {
            measure(
                Command::new(&python)
                    .env("MATR_BENCH_PRESET", preset_name())
                    .arg(&script)
                    // The reference's eval computes no overlaps either (matr gives them).
                    .arg(spec.replace(":infer", ":eval"))
                    .arg(&inputs)
                    .arg(runs().to_string())
                    .arg(threads.to_string()),
            )
        } else {
            Err("no .venv/bin/python".into())
        };
        let cell = |r: &Result<(f64, f64, String), String>| match r {
            Ok((ms, mib, _)) => format!("{ms:>10.1} {mib:>8.0}"),
            Err(_) => format!("{:>10} {:>8}", "-", "-"),
        };
        let ratio = match (&ours, &theirs) {
            (Ok(a), Ok(b)) => format!("{:>6.2}", a.0 / b.0),
            _ => format!("{:>6}", "-"),
        };
        println!("{label:<34} {} {} {ratio}", cell(&ours), cell(&theirs));
        if let (Ok((_, _, modules)), "model") = (&ours, part) {
            let (times, memory) = modules.split_once(" | ").unwrap_or((modules, ""));
            println!("  matr per module (ms, forward only): {times}");
            if !memory.is_empty() {
                println!(
                    "  matr per module (MiB, peak heap above the pass's start, pool off): {memory}"
                );
            }
        }
        if (part, mode) == ("model", "train") {
            let per_minute = |r: &Result<(f64, f64, String), String>| {
                r.as_ref()
                    .map_or("-".to_string(), |(ms, _, _)| format!("{:.1}", 60e3 / ms))
            };
            println!(
                "  training steps per minute (one pair per step): matr {}, torch {}",
                per_minute(&ours),
                per_minute(&theirs)
            );
        }
        for (who, r) in [("matr", &ours), ("torch", &theirs)] {
            if let Err(e) = r {
                eprintln!("  {who}: {e}");
            }
        }
    }
    if std::env::var_os("MATR_BENCH_KEEP_INPUTS").is_some() {
        eprintln!("bench pair kept at {}", inputs.display());
    } else {
        let _ = std::fs::remove_file(&inputs);
    }
}
