//! Evaluation throughput of the cpu preset (`matr eval`'s inner loop): load a sample, the network
//! with coarse and fine matching, PnP-RANSAC and the metrics, on real prepared pairs.
//!
//! The pairs: redkitchen/seq-01 prepared by `matr prepare` (default protocol: an image per
//! 25-frame fragment, overlap ≥ 0.5) into a temporary folder, or, when the shared data is absent,
//! a generated `matr synth` scene prepared the same way (`--no-rescale`, overlap ≥ 0.3). The
//! first MATR_BENCH_PAIRS (default 6) pairs in file order. Weights: MATR_BENCH_WEIGHTS (default
//! `weights/cpu.npz`), or a seeded random cpu model when that file is absent.
//!
//! Rows: pairs per minute with each PnP mode (reference, as `matr eval` by default, and LO), and
//! the milliseconds per pair of loading, of the network (`evaluate_sample` minus its PnP) and of
//! each PnP mode alone, with the mean number of correspondences.
//!
//! Run: `cargo bench --bench eval`.

use matr::data::loader::{load_sample, LoaderConfig, PreparedDataset};
use matr::data::prepare::{prepare, DatasetKind, PrepareOptions};
use matr::data::sequence::find_seven_scenes_sequences;
use matr::eval::evaluate_sample;
use matr::model::{Model, Preset};
use matr::pnp::{solve_pnp_ransac, RansacParams};
use matr::synth::{write_sequence, SynthConfig};
use nalgebra::Vector3;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[path = "../tests/shared_data/mod.rs"]
mod shared_data;

fn pairs_wanted() -> usize {
    std::env::var("MATR_BENCH_PAIRS")
        .ok()
        .and_then(|s| s.parse().ok())
        .filter(|&n| n > 0)
        .unwrap_or(6)
}

/// A prepared folder under `tmp`: the real sequence, or a generated one.
fn prepared(tmp: &Path) -> (PathBuf, &'static str) {
    let out = tmp.join("prepared");
    let (sequences, source, options) = match shared_data::redkitchen_seq01() {
        Some(seq) => (
            find_seven_scenes_sequences(&seq).expect("readable sequence"),
            "7-Scenes redkitchen/seq-01",
            PrepareOptions {
                dataset: DatasetKind::SevenScenes,
                image_stride: None,
                min_overlap: 0.5,
                rescale_colour: true,
                force: false,
            },
        ),
        None => {
            let mut config = SynthConfig::new(0);
            config.frames = 75;
            config.progress = false;
            let scene = tmp.join("synth");
            write_sequence(&config, &scene).expect("synth");
            (
                find_seven_scenes_sequences(&scene).expect("readable sequence"),
                "a generated scene (matr synth, seed 0, 75 frames)",
                PrepareOptions {
                    dataset: DatasetKind::SevenScenes,
                    image_stride: Some(10),
                    min_overlap: 0.3,
                    rescale_colour: false,
                    force: false,
                },
            )
        }
    };
    prepare(&sequences, &out, &options).expect("prepare succeeds");
    (out, source)
}

fn main() {
    let tmp = std::env::temp_dir().join(format!("matr-bench-eval-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    let (data, source) = prepared(&tmp);
    let weights = std::env::var_os("MATR_BENCH_WEIGHTS")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/cpu.npz"));
    let (model, weights_note) = if weights.is_file() {
        let model = Model::load(&weights, None).expect("weights load");
        assert_eq!(
            model.preset.name,
            "cpu",
            "{}: not cpu weights",
            weights.display()
        );
        (model, weights.display().to_string())
    } else {
        let preset = Preset::load("cpu").unwrap();
        (Model::new(&preset, 7351), "random (seed 7351)".to_string())
    };
    let dataset = PreparedDataset::open_all(&[data]).expect("prepared folder");
    let n = pairs_wanted().min(dataset.len());
    let config = LoaderConfig::evaluation(model.preset.point.max_points_test);
    let (reference, lo) = (RansacParams::reference(), RansacParams::default());

    let (mut load, mut eval_ref, mut pnp_ref, mut pnp_lo, mut matches) = (0.0, 0.0, 0.0, 0.0, 0);
    let (mut registered, mut ir) = (0, 0.0);
    for i in 0..n {
        let t = Instant::now();
        let sample = load_sample(&dataset, i, &config, 0).expect("sample");
        load += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let e = evaluate_sample(&model, &sample, &reference).expect("evaluation");
        eval_ref += t.elapsed().as_secs_f64();
        matches += e.pixels.len();
        registered += e.metrics.registered as usize;
        ir += e.metrics.inlier_ratio;
        let points: Vec<Vector3<f64>> = e.points.iter().map(|&p| Vector3::from(p)).collect();
        for (params, total) in [(&reference, &mut pnp_ref), (&lo, &mut pnp_lo)] {
            let t = Instant::now();
            std::hint::black_box(
                solve_pnp_ransac(&points, &e.pixels, &sample.intrinsics, params).expect("pnp"),
            );
            *total += t.elapsed().as_secs_f64();
        }
    }
    let _ = std::fs::remove_dir_all(&tmp);
    let per = |s: f64| 1e3 * s / n as f64;
    let network = eval_ref - pnp_ref;
    println!(
        "eval, cpu preset, {n} pairs of {source}, weights {weights_note}, {} threads",
        rayon::current_num_threads()
    );
    println!(
        "  pairs per minute: {:.1} with reference PnP, {:.1} with LO PnP",
        60.0 * n as f64 / (load + eval_ref),
        60.0 * n as f64 / (load + network + pnp_lo)
    );
    println!(
        "  per pair: load {:.0} ms, network + metrics {:.0} ms, PnP reference {:.1} ms, PnP lo {:.1} ms; {:.0} correspondences",
        per(load),
        per(network),
        per(pnp_ref),
        per(pnp_lo),
        matches as f64 / n as f64
    );
    println!(
        "  (IR {:.1} %, {registered} of {n} registered)",
        100.0 * ir / n as f64
    );
}
