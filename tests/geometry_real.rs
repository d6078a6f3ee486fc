//! Geometry on real 7-Scenes data (redkitchen seq-01): intrinsics file, 16-bit depth, and the
//! pose convention (camera-to-world) checked through the overlap of back-projected frames.
//! Skips with a message when the data folder is absent (MATR_DATA, ../shared/data,
//! /work/shared/data), or fails when MATR_REQUIRE_DATA=1 (as in CI).

use std::path::Path;

use matr::geometry::camera::back_project;
use matr::geometry::{DepthImage, Intrinsics, PointIndex, Rigid};

mod shared_data;
use shared_data::redkitchen_seq01 as sequence;

/// Far enough from frame 0 that the wrong convention visibly fails (0.93 vs 0.07 overlap).
const FRAME: usize = 40;

fn pose(seq: &Path, frame: usize) -> Rigid {
    let text = std::fs::read_to_string(seq.join(format!("frame-{frame:06}.pose.txt"))).unwrap();
    let v: Vec<f64> = text
        .split_whitespace()
        .map(|t| t.parse().unwrap())
        .collect();
    let rows = std::array::from_fn(|r| std::array::from_fn(|c| v[4 * r + c]));
    Rigid::from_rows(&rows).unwrap().orthonormalized()
}

fn camera_points(seq: &Path, frame: usize, k: &Intrinsics) -> Vec<[f32; 3]> {
    let depth = DepthImage::read_png(&seq.join(format!("frame-{frame:06}.depth.png"))).unwrap();
    assert_eq!((depth.width, depth.height), (640, 480));
    back_project(&depth, k).compact().0
}

#[test]
fn frames_overlap_only_with_the_camera_to_world_convention() {
    let Some(seq) = sequence() else { return };
    let k = Intrinsics::read_file(&seq.join("../camera-intrinsics.txt")).unwrap();
    assert_eq!(k.to_array(), [585.0, 585.0, 320.0, 240.0]);
    let first = camera_points(&seq, 0, &k);
    let later = camera_points(&seq, FRAME, &k);
    assert!(first.len() > 100_000 && later.len() > 100_000);
    assert!(first.iter().all(|p| p[2] > 0.0 && p[2] <= 6.0));
    let index = PointIndex::new(&first).unwrap();
    let overlap = |t: Rigid| {
        let moved = t.apply_points(&later);
        index.count_within(&moved, 0.0375).unwrap() as f64 / moved.len() as f64
    };
    // pose.txt is camera-to-world, so frame 40 → frame 0 is inverse(pose 0) · pose 10.
    let right = overlap(pose(&seq, 0).inverse() * pose(&seq, FRAME));
    let wrong = overlap(pose(&seq, 0) * pose(&seq, FRAME).inverse());
    eprintln!("overlap frame {FRAME} -> 0: {right:.3} (convention), {wrong:.3} (inverted)");
    assert!(right > 0.8, "{right}");
    assert!(wrong < 0.3, "{wrong}");
}
