//! The overlap screening shortcut of `matr prepare` (`screened_out`) on its own. It engages only on
//! images with at least `SCREEN_MIN_POINTS` valid pixels, which the small synthetic frames of
//! tests/prepare.rs never reach, and the real-data test there checks only the kept pairs. Here
//! every pair the shortcut drops must have an overlap under the threshold by an independent
//! count: brute force on synthetic frames rendered large enough to engage it, an exact k-d tree
//! count over all pixels on the real 7-Scenes sample.

mod data_support;
mod shared_data;

use data_support::{back_project_brute, read_depth_mm, SlabSearch, TempDir};
use matr::data::prepare::{
    fuse_fragment, screened_out, screened_overlap, FragmentIndex, ImagePoints, OVERLAP_RADIUS,
    SCREEN_MIN_POINTS,
};
use matr::data::sequence::{find_seven_scenes_sequences, Sequence};
use matr::geometry::{DepthImage, Intrinsics, PointIndex, Rigid};
use matr::synth::{write_sequence, SynthConfig};

/// What the pairs did: how many were screened and dropped, and the largest independent overlap
/// among the dropped ones (how close to the threshold the shortcut was tested).
#[derive(Debug)]
struct Tally {
    pairs: usize,
    dropped: usize,
    closest_drop: f64,
}

/// Screens every pair of `images` × `fragments` (indices into the sequence's frames and
/// fragment runs) at `min_overlap`; `independent(depth path, image points, image → fragment,
/// fragment points)` gives the overlap each dropped pair is checked against.
fn screen_pairs(
    seq: &Sequence,
    fragments: &[usize],
    images: &[usize],
    min_overlap: f64,
    independent: impl Fn(&std::path::Path, &ImagePoints, &Rigid, &[[f32; 3]]) -> f64,
) -> Tally {
    let first = DepthImage::read_png(&seq.frames[0].depth).unwrap();
    let size = (first.width as u32, first.height as u32);
    let fused: Vec<_> = fragments
        .iter()
        .map(|&i| fuse_fragment(seq, i, size, None).unwrap())
        .collect();
    let indexes: Vec<_> = fused
        .iter()
        .map(|f| FragmentIndex::new(&f.points).unwrap())
        .collect();
    let mut tally = Tally {
        pairs: 0,
        dropped: 0,
        closest_drop: 0.0,
    };
    for &i in images {
        let frame = &seq.frames[i];
        let image = ImagePoints::from_depth(
            &DepthImage::read_png(&frame.depth).unwrap(),
            &seq.intrinsics,
        );
        assert!(
            image.points.len() >= SCREEN_MIN_POINTS,
            "frame {}: {} valid pixels, too few to engage the shortcut",
            frame.number,
            image.points.len()
        );
        let world_to_camera = frame.camera_to_world.inverse();
        for (fragment, index) in fused.iter().zip(&indexes) {
            let to_fragment = world_to_camera.compose(&fragment.frame_to_world).inverse();
            tally.pairs += 1;
            if !screened_out(&image, &to_fragment, index, min_overlap).unwrap() {
                continue;
            }
            let what = format!("frame {} fragment {}", frame.number, fragment.first_frame);
            assert_eq!(
                screened_overlap(&image, &to_fragment, index, min_overlap).unwrap(),
                None,
                "{what}"
            );
            let reference = independent(&frame.depth, &image, &to_fragment, &fragment.points);
            assert!(
                reference < min_overlap,
                "{what}: dropped by the shortcut, but its overlap is {reference}"
            );
            tally.dropped += 1;
            tally.closest_drop = tally.closest_drop.max(reference);
        }
    }
    tally
}

#[test]
fn synthetic_pairs_dropped_by_the_shortcut_overlap_less_than_the_threshold() {
    let tmp = TempDir::new("screening");
    // 200×150 = 30 000 pixels, most with depth: above the shortcut's 20 000. 100 frames of a
    // brisk walk give four fragments, seen from the same place up to ~2 m away.
    let (width, height) = (200, 150);
    let mut config = SynthConfig::new(3);
    config.width = width;
    config.height = height;
    config.intrinsics = Intrinsics::for_size(width, height).unwrap();
    let written = write_sequence(&config, tmp.path()).unwrap();
    let seqs = find_seven_scenes_sequences(&written.scene_dir).unwrap();
    assert_eq!(seqs.len(), 1);
    let k = seqs[0].intrinsics.to_array();
    let images: Vec<usize> = (0..100).step_by(5).collect();
    let tally = screen_pairs(
        &seqs[0],
        &[0, 1, 2, 3],
        &images,
        0.5,
        |depth, _, to_fragment, cloud| {
            let (w, h, mm) = read_depth_mm(depth);
            let camera: Vec<[f64; 3]> = back_project_brute(w, h, &mm, k)
                .into_iter()
                .map(|x| x.2)
                .collect();
            SlabSearch::new(cloud).overlap(&camera, &to_fragment.to_matrix(), OVERLAP_RADIUS)
        },
    );
    assert_eq!(tally.pairs, 80);
    assert!(tally.dropped >= 10 && tally.closest_drop > 0.3, "{tally:?}");
}

#[test]
fn real_pairs_dropped_by_the_shortcut_overlap_less_than_the_threshold() {
    let Some(dir) = shared_data::redkitchen_seq01() else {
        return;
    };
    let seqs = find_seven_scenes_sequences(&dir).unwrap();
    let seq = &seqs[0];
    let images: Vec<usize> = (0..650).step_by(100).collect();
    let tally = screen_pairs(
        seq,
        &[0, 8, 16, 24],
        &images,
        0.5,
        |_, image, to_fragment, cloud| {
            let hits = PointIndex::new(cloud)
                .unwrap()
                .count_within(&to_fragment.apply_points(&image.points), OVERLAP_RADIUS)
                .unwrap();
            hits as f64 / image.points.len() as f64
        },
    );
    assert_eq!(tally.pairs, 28);
    // Most pairs of a sequence barely overlap; some of those dropped come close to the margin.
    assert!(tally.dropped >= 8 && tally.closest_drop > 0.3, "{tally:?}");
}
