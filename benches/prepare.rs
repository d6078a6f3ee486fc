//! `matr prepare` on the real 650-frame 7-Scenes excerpt at `--image-stride 5` (130 images × 26
//! fragments); the target is under a minute. Skips (exit 0, a message) when the data is absent.
//! Run: `cargo bench --bench prepare`.

use matr::data::prepare::{prepare, DatasetKind, PrepareOptions};
use matr::data::sequence::find_seven_scenes_sequences;
use std::time::Instant;

#[path = "../tests/shared_data/mod.rs"]
mod shared_data;

fn main() {
    let Some(seq) = shared_data::redkitchen_seq01() else {
        return;
    };
    let out = std::env::temp_dir().join(format!("matr-bench-prepare-{}", std::process::id()));
    let start = Instant::now();
    let sequences = find_seven_scenes_sequences(&seq).expect("readable sequence");
    let listed = start.elapsed().as_secs_f64();
    let options = PrepareOptions {
        dataset: DatasetKind::SevenScenes,
        image_stride: Some(5),
        min_overlap: DatasetKind::SevenScenes.default_min_overlap(),
        rescale_colour: true,
        force: false,
    };
    let summary = prepare(&sequences, &out, &options).expect("prepare succeeds");
    let total = start.elapsed().as_secs_f64();
    let _ = std::fs::remove_dir_all(&out);
    println!(
        "prepare 7scenes redkitchen/seq-01 --image-stride 5: {total:.1} s total (listing {listed:.2} s), {} threads",
        rayon::current_num_threads()
    );
    println!(
        "  {} fragments, {} images, {} of {} pairs kept (overlap >= 0.5); {:.1} ms per considered pair; target < 60 s: {}",
        summary.fragments,
        summary.images,
        summary.pairs,
        summary.pairs_considered,
        1000.0 * total / summary.pairs_considered as f64,
        if total < 60.0 { "met" } else { "NOT met" }
    );
}
