//! The non-learned middle of the model at paper size on real 7-Scenes geometry: a 20 000-point
//! fragment (redkitchen seq-01 frames 0–24 fused in frame 0's camera at 2.5 cm, seeded cap),
//! the image of frame 12 (its depth), 1008 image patches at 480×640 against the N₃ point
//! patches: back-projection, projection, partition, patch-pair overlaps (docs/method/06-patches.md
//! §6.5), then coarse and fine matching (§7.1, §8) on random unit features of paper widths
//! (256 for nodes, 128 for fine features) with the paper-7scenes constants.
//!
//! Run: `cargo bench --bench matching` (set MATR_DATA to the data folder if it is elsewhere).

use std::time::Instant;

use autodiff::Tensor;
use matr::geometry::{grid_subsample, partition_points, DepthImage, Rigid};
use matr::model::matching::{coarse_matching, fine_matching};
use matr::model::patches::{
    back_project, patch_overlaps, project_points, ImagePatches, OverlapRadii,
};
use matr::model::Preset;
use matr::rng::SplitMix64;

#[path = "../tests/shared_data/mod.rs"]
mod shared_data;

const K: [f32; 4] = [585.0, 585.0, 320.0, 240.0];
const MAX_POINTS: usize = 20_000;
const IMAGE_FRAME: usize = 12;

/// Median wall time in milliseconds of `runs` calls, and the last result.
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

fn read_pose(path: &std::path::Path) -> Rigid {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let v: Vec<f64> = text
        .split_whitespace()
        .map(|t| t.parse().unwrap())
        .collect();
    let rows = std::array::from_fn(|r| std::array::from_fn(|c| v[4 * r + c]));
    Rigid::from_rows(&rows).unwrap().orthonormalized()
}

fn depth_mm(seq: &std::path::Path, frame: usize) -> Vec<f32> {
    let depth = DepthImage::read_png(&seq.join(format!("frame-{frame:06}.depth.png"))).unwrap();
    depth.mm.iter().map(|&d| d as f32).collect()
}

/// `rows × cols` unit rows.
fn unit_rows(rng: &mut SplitMix64, rows: usize, cols: usize) -> Tensor {
    let mut data: Vec<f32> = (0..rows * cols).map(|_| rng.normal() as f32).collect();
    for row in data.chunks_exact_mut(cols) {
        let n = row.iter().map(|v| v * v).sum::<f32>().sqrt();
        row.iter_mut().for_each(|v| *v /= n);
    }
    Tensor::new(&[rows, cols], data).unwrap()
}

fn main() {
    let Some(seq) = shared_data::redkitchen_seq01() else {
        println!("matching bench: no 7-Scenes sample, skipped");
        return;
    };
    let first = read_pose(&seq.join("frame-000000.pose.txt"));
    let mut fused = Vec::new();
    for f in 0..25 {
        let b = back_project(&depth_mm(&seq, f), 480, 640, K).unwrap();
        let (points, _) = b.compact();
        let to_first = first.inverse() * read_pose(&seq.join(format!("frame-{f:06}.pose.txt")));
        fused.extend(to_first.apply_points(&points));
    }
    let mut cloud = grid_subsample(&fused, 0.025).unwrap();
    let order = SplitMix64::new(7).permutation(cloud.len());
    cloud = order.iter().take(MAX_POINTS).map(|&i| cloud[i]).collect();
    let mut nodes = cloud.clone();
    for voxel in [0.05, 0.1, 0.2] {
        nodes = grid_subsample(&nodes, voxel).unwrap();
    }
    let image_pose = read_pose(&seq.join(format!("frame-{IMAGE_FRAME:06}.pose.txt")));
    let rows = (image_pose.inverse() * first).to_rows();
    let transform: [f32; 16] = std::array::from_fn(|i| rows[i / 4][i % 4] as f32);
    let image_depth = depth_mm(&seq, IMAGE_FRAME);

    let (bp_ms, depth) = time_ms(5, || back_project(&image_depth, 480, 640, K).unwrap());
    let (proj_ms, camera) = time_ms(5, || project_points(&cloud, &transform, K).unwrap());
    let (part_ms, pp) = time_ms(5, || partition_points(&cloud, &nodes, 128).unwrap());
    let patches = ImagePatches::new(480, 640, [24, 32]).unwrap();
    let radii = OverlapRadii {
        radius_3d: 0.0375,
        radius_2d: 8.0,
    };
    let (ov_ms, overlaps) = time_ms(5, || {
        patch_overlaps(&patches, &depth, &pp, &camera, radii).unwrap()
    });
    println!(
        "fragment: {} points (frames 0-24 at 2.5 cm, capped), {} nodes ({} valid), K_p {}; \
         image frame {IMAGE_FRAME}, {} valid depth pixels",
        cloud.len(),
        nodes.len(),
        pp.node_valid.iter().filter(|&&v| v).count(),
        pp.width,
        depth.valid_count()
    );
    println!(
        "back-projection {bp_ms:.1} ms, projection {proj_ms:.1} ms, partition {part_ms:.1} ms, \
         overlaps of {} image × {} point patches {ov_ms:.0} ms -> {} pairs (median of 5, {} threads)",
        patches.num_nodes(),
        pp.num_nodes,
        overlaps.len(),
        rayon::current_num_threads()
    );

    let config = Preset::load("paper-7scenes").unwrap().matching;
    let mut rng = SplitMix64::new(11);
    let image_nodes = unit_rows(&mut rng, patches.num_nodes(), 256);
    let point_nodes = unit_rows(&mut rng, pp.num_nodes, 256);
    let pixel_features = unit_rows(&mut rng, patches.sampled_pixels().len(), 128);
    let point_features = unit_rows(&mut rng, cloud.len(), 128);
    let image_valid = patches.node_validity(Some(&depth)).unwrap();
    let (coarse_ms, pairs) = time_ms(5, || {
        coarse_matching(
            &image_nodes,
            &point_nodes,
            &image_valid,
            &pp.node_valid,
            &config,
        )
        .unwrap()
    });
    let (fine_ms, fine) = time_ms(5, || {
        fine_matching(
            &pairs,
            &patches,
            &pp,
            &pixel_features,
            &point_features,
            &config,
        )
        .unwrap()
    });
    println!(
        "coarse matching (256 channels) {coarse_ms:.1} ms -> {} pairs; fine matching (128 channels) \
         {fine_ms:.1} ms -> {} correspondences",
        pairs.len(),
        fine.len()
    );
}
