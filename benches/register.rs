//! `matr register`'s work per pair (network + PnP-RANSAC, as `register_pair` does it: resize,
//! pyramid, `forward_eval`, LO-RANSAC), file reading excluded, on a real 7-Scenes pair read the
//! way `matr prepare` builds one: the fragment of redkitchen seq-01 frames 0–24 (fused by the
//! library's `fuse_fragment`) and frame 25's colour (585/525 zoom) and depth, truth
//! inverse(pose 25) · pose 0.
//!
//! Rows: the `cpu` preset with the shipped `weights/cpu.npz` (target ≤ 1 s per pair) and
//! `paper-7scenes` with random weights (seed 7351; its speed does not depend on the values). Best
//! wall time of MATR_BENCH_RUNS (default 3; 1 for paper-7scenes) after a warm-up, with the share
//! of the resize + pyramid, the network and PnP, and the correspondence and inlier counts.
//!
//! Run: `cargo bench --bench register` (needs the shared data; says so and stops without it).

use matr::cli::PnpMode;
use matr::data::colour::seven_scenes_zoom;
use matr::data::prepare::fuse_fragment;
use matr::data::sequence::find_seven_scenes_sequences;
use matr::eval::register::{register_pair, Registration};
use matr::geometry::{DepthImage, Intrinsics, Rigid};
use matr::model::{Model, Preset};
use std::path::Path;
use std::time::Instant;

#[path = "../tests/shared_data/mod.rs"]
mod shared_data;

fn runs(default: usize) -> usize {
    std::env::var("MATR_BENCH_RUNS")
        .ok()
        .and_then(|s| s.parse().ok())
        .filter(|&n| n > 0)
        .unwrap_or(default)
}

struct Pair {
    image: image::DynamicImage,
    depth: DepthImage,
    k: Intrinsics,
    cloud: Vec<[f32; 3]>,
    truth: Rigid,
}

fn read_pair(seq: &Path) -> Pair {
    let root = seq.parent().expect("a scene folder");
    let sequences = find_seven_scenes_sequences(root).expect("the 7-Scenes sample");
    let sequence = sequences
        .iter()
        .find(|s| s.dir == seq)
        .unwrap_or(&sequences[0]);
    let fragment = fuse_fragment(sequence, 0, (640, 480), None).expect("fragment 0");
    let frame = &sequence.frames[25];
    let k = sequence.intrinsics;
    let colour = image::open(&frame.colour)
        .expect("frame 25's colour")
        .to_rgb8();
    Pair {
        image: image::DynamicImage::ImageRgb8(seven_scenes_zoom(&colour, k.cx(), k.cy())),
        depth: DepthImage::read_png(&frame.depth).expect("frame 25's depth"),
        k,
        cloud: fragment.points,
        truth: frame
            .camera_to_world
            .inverse()
            .compose(&fragment.frame_to_world),
    }
}

fn measure(label: &str, model: &Model, pair: &Pair, runs: usize) {
    let params = PnpMode::Lo.params(0);
    let once = || -> (f64, Registration) {
        let start = Instant::now();
        let r = register_pair(
            model,
            &pair.image,
            Some(&pair.depth),
            &pair.k,
            &pair.cloud,
            &params,
        )
        .expect("registration runs");
        (start.elapsed().as_secs_f64() * 1e3, r)
    };
    once(); // warm-up: page faults, the thread pool
    let mut best: Option<(f64, Registration)> = None;
    for _ in 0..runs {
        let (ms, r) = once();
        if best.as_ref().is_none_or(|b| ms < b.0) {
            best = Some((ms, r));
        }
    }
    let (ms, r) = best.expect("at least one run");
    let network = r.times.total();
    let errors = r.outcome.transform().map_or("no pose".to_string(), |t| {
        format!(
            "RRE {:.1}°, RTE {:.3} m",
            t.inverse()
                .compose(&pair.truth)
                .rotation_angle()
                .to_degrees(),
            (t.translation - pair.truth.translation).norm()
        )
    });
    println!(
        "{label}: {ms:.0} ms per pair, best of {runs} (resize + pyramid {:.0}, network {network:.0}, \
         PnP {:.0} ms); {} correspondences, {} inliers; {errors}",
        ms - network - r.pnp_ms,
        r.pnp_ms,
        r.correspondences.len(),
        r.outcome.inlier_count(),
    );
}

fn main() {
    let Some(seq) = shared_data::redkitchen_seq01() else {
        return;
    };
    let pair = read_pair(&seq);
    println!(
        "pair: redkitchen seq-01 fragment 0 ({} points) and frame 25; {} threads",
        pair.cloud.len(),
        rayon::current_num_threads()
    );
    let weights = Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/cpu.npz");
    let cpu = Model::load(&weights, None).expect("weights/cpu.npz");
    measure("cpu, weights/cpu.npz", &cpu, &pair, runs(3));
    let paper = Model::new(&Preset::load("paper-7scenes").expect("preset"), 7351);
    measure("paper-7scenes, random weights", &paper, &pair, runs(1));
}
