//! The sample loader on a prepared synthetic folder: image, cap, augmentation, ground-truth
//! correspondences (against a brute-force mutual nearest neighbour) and the background thread.

mod data_support;

use data_support::*;
use matr::data::augment::ImageAugmentation;
use matr::data::loader::{
    epoch_order, load_sample, random_rigid_motion, BackgroundLoader, LoaderConfig, PreparedDataset,
};
use matr::data::splits::Split;
use matr::data::DataError;
use matr::rng::SplitMix64;
use std::path::Path;
use std::sync::{Arc, OnceLock};

/// One prepared synthetic folder shared by the tests of this file (built once).
fn dataset() -> &'static PreparedDataset {
    static DIR: OnceLock<(TempDir, PreparedDataset)> = OnceLock::new();
    &DIR.get_or_init(|| {
        let tmp = TempDir::new("loader");
        write_seven_scenes(tmp.path(), "room", "seq-01", 50);
        let out = tmp.path().join("out");
        prepare(
            &tmp.path().join("room"),
            &out,
            &[
                "--dataset",
                "7scenes",
                "--image-stride",
                "10",
                "--min-overlap",
                "0.3",
            ],
        );
        let ds = PreparedDataset::open(&out).unwrap();
        assert!(ds.len() >= 4, "{} pairs", ds.len());
        (tmp, ds)
    })
    .1
}

fn plain() -> LoaderConfig {
    LoaderConfig::evaluation(None)
}

#[test]
fn image_depth_and_label_as_in_the_files() {
    let ds = dataset();
    let s = load_sample(ds, 1, &plain(), 0).unwrap();
    let r = &ds.records[1];
    assert_eq!((s.height, s.width), (HEIGHT as usize, WIDTH as usize));
    // Grayscale: skimage weights on [0, 1] values, then the mean removed (f64 reference).
    let rgb = image::open(ds.roots[0].join(&r.image)).unwrap().into_rgb8();
    let gray: Vec<f64> = rgb
        .pixels()
        .map(|p| (0.2125 * p[0] as f64 + 0.7154 * p[1] as f64 + 0.0721 * p[2] as f64) / 255.0)
        .collect();
    let mean = gray.iter().sum::<f64>() / gray.len() as f64;
    for (got, g) in s.image.iter().zip(&gray) {
        assert!((*got as f64 - (g - mean)).abs() < 1e-6);
    }
    let (_, _, mm) = read_depth_mm(&ds.roots[0].join(&r.depth));
    assert!(s.depth.iter().zip(&mm).all(|(a, b)| *a == *b as f32));
    assert_eq!(s.points, read_cloud(&ds.roots[0].join(&r.cloud)));
    assert_eq!(s.transform.to_rows(), r.cloud_to_image);
    assert_eq!(s.intrinsics.to_array(), K);
}

#[test]
fn max_points_takes_a_seeded_random_subset() {
    let ds = dataset();
    let all = read_cloud(&ds.roots[0].join(&ds.records[0].cloud));
    let cap = LoaderConfig {
        max_points: Some(500),
        ..plain()
    };
    let a = load_sample(ds, 0, &cap, 0).unwrap();
    let b = load_sample(ds, 0, &cap, 0).unwrap();
    let c = load_sample(
        ds,
        0,
        &LoaderConfig {
            seed: 1,
            ..cap.clone()
        },
        0,
    )
    .unwrap();
    assert_eq!(a.points.len(), 500);
    assert_eq!(a, b);
    assert_ne!(a.points, c.points);
    let mut bits: Vec<[u32; 3]> = a.points.iter().map(|p| p.map(f32::to_bits)).collect();
    bits.sort();
    bits.dedup();
    assert_eq!(bits.len(), 500, "a subset has no repeats");
    assert!(a.points.iter().all(|p| all.contains(p)));
}

#[test]
fn image_augmentation_crops_image_depth_and_intrinsics_together() {
    let ds = dataset();
    let base = load_sample(ds, 2, &plain(), 0).unwrap();
    let config = LoaderConfig {
        image_augmentation: Some(ImageAugmentation::default()),
        ..plain()
    };
    let aug = load_sample(ds, 2, &config, 0).unwrap();
    assert_eq!(aug, load_sample(ds, 2, &config, 0).unwrap(), "seeded");
    let (k, ka) = (&base.intrinsics, &aug.intrinsics);
    assert_eq!((ka.fx(), ka.fy()), (k.fx(), k.fy()));
    let (x0, y0) = (k.cx() - ka.cx(), k.cy() - ka.cy());
    assert!(x0 >= 0.0 && y0 >= 0.0 && x0.fract() == 0.0 && y0.fract() == 0.0);
    let (x0, y0) = (x0 as usize, y0 as usize);
    assert!(aug.width < base.width && aug.height < base.height);
    assert!(x0 + aug.width <= base.width && y0 + aug.height <= base.height);
    for r in 0..aug.height {
        for c in 0..aug.width {
            assert_eq!(
                aug.depth[r * aug.width + c],
                base.depth[(r + y0) * base.width + c + x0]
            );
        }
    }
    // The ground truth follows: every augmented pair is an original pair moved by the corner.
    assert!(!aug.correspondences.pixels.is_empty());
    let original: std::collections::HashSet<([u32; 2], u32)> = base
        .correspondences
        .pixels
        .iter()
        .copied()
        .zip(base.correspondences.point_indices.iter().copied())
        .collect();
    let inside = aug
        .correspondences
        .pixels
        .iter()
        .zip(&aug.correspondences.point_indices)
        .filter(|&(&[r, c], &j)| original.contains(&([r + y0 as u32, c + x0 as u32], j)))
        .count();
    // Mutual nearest neighbours can change at the crop's border (pixels cut away), nowhere else.
    assert!(
        inside * 10 >= aug.correspondences.pixels.len() * 9,
        "{inside} of {}",
        aug.correspondences.pixels.len()
    );
    // Photometric changes: not the original grey values.
    assert_ne!(aug.image[0], base.image[y0 * base.width + x0]);
}

#[test]
fn augmentation_keeps_the_label_consistent() {
    let ds = dataset();
    let base = load_sample(ds, 2, &plain(), 0).unwrap();
    let aug_config = LoaderConfig {
        augment: true,
        ..plain()
    };
    let aug = load_sample(ds, 2, &aug_config, 0).unwrap();
    assert_eq!(base.points.len(), aug.points.len());
    let (mut max_err, mut max_move) = (0f64, 0f64);
    for (p, q) in base.points.iter().zip(&aug.points) {
        let a = base.transform.apply_f32(p);
        let b = aug.transform.apply_f32(q);
        max_err = max_err.max(
            (0..3)
                .map(|i| (a[i] - b[i]).abs() as f64)
                .fold(0.0, f64::max),
        );
        max_move = max_move.max(
            (0..3)
                .map(|i| (p[i] - q[i]).abs() as f64)
                .fold(0.0, f64::max),
        );
    }
    // T_aug·p_aug = T·p + R·noise, |noise_i| ≤ 0.0025: each coordinate within √3·0.0025 (+ f32 rounding).
    assert!(
        max_err <= 3f64.sqrt() * 0.0025 + 1e-5,
        "label error {max_err}"
    );
    assert!(max_err > 0.001, "noise must be present ({max_err})");
    assert!(
        max_move > 0.01,
        "augmentation must move the points ({max_move})"
    );
    // Another epoch, another motion; the image is never augmented.
    let aug1 = load_sample(ds, 2, &aug_config, 1).unwrap();
    assert_ne!(aug1.points, aug.points);
    assert_eq!(aug.image, base.image);
}

#[test]
fn augmentation_draws_the_spec_distributions() {
    let mut rng = SplitMix64::new(3);
    let n = 20_000;
    let max_angle = 0.1 * std::f64::consts::PI / 3f64.sqrt();
    let (mut angle_sum, mut t2, mut t_sum) = (0.0, [0.0; 3], [0.0; 3]);
    for _ in 0..n {
        let m = random_rigid_motion(&mut rng, [0.0; 3]);
        let angle = m.rotation_angle();
        assert!(angle <= max_angle + 1e-12);
        angle_sum += angle;
        for a in 0..3 {
            t_sum[a] += m.translation[a];
            t2[a] += m.translation[a] * m.translation[a];
        }
    }
    // About the centroid: c only moves by the random shift (same draws with c = 0 give the shift).
    let c = [0.3, -0.2, 1.0];
    let about_c = random_rigid_motion(&mut SplitMix64::new(9), c);
    let shift = random_rigid_motion(&mut SplitMix64::new(9), [0.0; 3]).translation;
    let moved = about_c.apply(&c);
    for a in 0..3 {
        assert!((moved[a] - c[a] - shift[a]).abs() < 1e-12);
    }
    // α ~ U(0, max): mean max/2 (σ of the mean 0.0004). t ~ N(0, 0.1²/3) per axis.
    assert!((angle_sum / n as f64 - max_angle / 2.0).abs() < 0.002);
    let sigma = 0.1 / 3f64.sqrt();
    for a in 0..3 {
        let std = (t2[a] / n as f64).sqrt();
        assert!((std - sigma).abs() < 0.03 * sigma, "axis {a}: std {std}");
        assert!((t_sum[a] / n as f64).abs() < 0.003);
    }
}

/// Brute-force mutual nearest neighbour (f64, ties to the smaller index) as
/// docs/method/06-patches.md §6.6 states it.
#[test]
fn ground_truth_correspondences_match_brute_force() {
    let ds = dataset();
    let config = LoaderConfig {
        max_points: Some(3000),
        augment: true,
        ..plain()
    };
    for index in [0, 3] {
        let s = load_sample(ds, index, &config, 0).unwrap();
        let r = &ds.records[index];
        let (w, h, mm) = read_depth_mm(&ds.roots[0].join(&r.depth));
        let pixels = back_project_brute(w, h, &mm, K);
        let t = s.transform.to_matrix();
        let cam: Vec<[f64; 3]> = s
            .points
            .iter()
            .map(|p| apply(&t, [p[0] as f64, p[1] as f64, p[2] as f64]))
            .collect();
        // Pixel points in f32 as the library stores them.
        let px: Vec<[f64; 3]> = pixels
            .iter()
            .map(|x| x.2.map(|c| c as f32 as f64))
            .collect();
        let cam32: Vec<[f64; 3]> = cam.iter().map(|p| p.map(|c| c as f32 as f64)).collect();
        let d2 = |a: &[f64; 3], b: &[f64; 3]| (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>();
        let nearest = |q: &[f64; 3], set: &[[f64; 3]]| {
            let mut best = (f64::INFINITY, 0);
            for (j, p) in set.iter().enumerate() {
                let d = d2(q, p);
                if d < best.0 {
                    best = (d, j);
                }
            }
            best
        };
        let point_to_pixel: Vec<usize> = cam32.iter().map(|p| nearest(p, &px).1).collect();
        let mut expected = Vec::new();
        for (i, q) in px.iter().enumerate() {
            let (d, j) = nearest(q, &cam32);
            if point_to_pixel[j] != i || d.sqrt() >= 0.0375 {
                continue;
            }
            let p = cam32[j];
            let col = (K[0] * p[0] / p[2] + K[2]).trunc();
            let row = (K[1] * p[1] / p[2] + K[3]).trunc();
            let (pr, pc) = (pixels[i].0 as f64, pixels[i].1 as f64);
            if ((pr - row).powi(2) + (pc - col).powi(2)).sqrt() < 8.0 {
                expected.push((pixels[i].0, pixels[i].1, j as u32));
            }
        }
        let got: Vec<(u32, u32, u32)> = s
            .correspondences
            .pixels
            .iter()
            .zip(&s.correspondences.point_indices)
            .map(|(p, &j)| (p[0], p[1], j))
            .collect();
        assert!(
            expected.len() > 100,
            "only {} correspondences",
            expected.len()
        );
        assert_eq!(got, expected, "sample {index}");
        for (p, &f) in s
            .correspondences
            .pixels
            .iter()
            .zip(&s.correspondences.flat_pixels)
        {
            assert_eq!(f, p[0] * WIDTH + p[1]);
        }
    }
}

#[test]
fn background_loader_yields_the_sequential_samples() {
    let ds = Arc::new(dataset().clone());
    let config = LoaderConfig {
        max_points: Some(800),
        ..LoaderConfig::training(11)
    };
    for epoch in [0, 1] {
        let order = epoch_order(ds.len(), &config, epoch);
        let mut sorted = order.clone();
        sorted.sort();
        assert_eq!(sorted, (0..ds.len()).collect::<Vec<_>>());
        let sequential: Vec<_> = order
            .iter()
            .map(|&i| load_sample(&ds, i, &config, epoch).unwrap())
            .collect();
        let background: Vec<_> = BackgroundLoader::new(
            ds.clone(),
            config.clone(),
            epoch,
            order.clone(),
            2,
            |_, s| Ok::<_, DataError>(s),
        )
        .map(Result::unwrap)
        .collect();
        assert_eq!(background, sequential, "epoch {epoch}");
        // The work runs on each sample with its index, in order, from any starting position.
        let ids: Vec<_> = BackgroundLoader::new(
            ds.clone(),
            config.clone(),
            epoch,
            order[3..].to_vec(),
            1,
            |i, s| Ok::<_, DataError>((i, s.id)),
        )
        .map(Result::unwrap)
        .collect();
        let want: Vec<_> = order[3..]
            .iter()
            .map(|&i| {
                (
                    i,
                    sequential[order.iter().position(|&j| j == i).unwrap()]
                        .id
                        .clone(),
                )
            })
            .collect();
        assert_eq!(ids, want, "epoch {epoch}");
    }
    assert_ne!(
        epoch_order(ds.len(), &config, 0),
        epoch_order(ds.len(), &config, 1)
    );
    // A panic on the loader's thread reaches the consumer instead of ending the epoch early.
    let order = epoch_order(ds.len(), &config, 0);
    let panicking = BackgroundLoader::new(ds.clone(), config.clone(), 0, order, 1, |i, s| {
        assert!(i != 2, "work failed");
        Ok::<_, DataError>(s)
    });
    let caught = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| panicking.count()));
    assert!(caught.is_err(), "the worker's panic was swallowed");
    // Dropping a loader mid-epoch stops its thread (this would hang otherwise).
    let order = epoch_order(ds.len(), &config, 0);
    let mut early = BackgroundLoader::new(ds.clone(), config, 0, order, 1, |_, s| {
        Ok::<_, DataError>(s)
    });
    assert!(early.next().unwrap().is_ok());
    drop(early);
}

#[test]
fn splits_and_missing_files() {
    let ds = dataset();
    let train = PreparedDataset::open_split(&ds.roots[0], Split::Train).unwrap();
    let val = PreparedDataset::open_split(&ds.roots[0], Split::Val).unwrap();
    assert_eq!(train.len() + val.len(), ds.len());
    let mut filtered = ds.clone();
    filtered.filter_min_overlap(0.9);
    assert!(filtered.records.iter().all(|r| r.overlap >= 0.9));
    let mut broken = ds.clone();
    broken.records[0].cloud = "nope.npy".into();
    let err = load_sample(&broken, 0, &plain(), 0)
        .unwrap_err()
        .to_string();
    assert!(err.contains("nope.npy"), "{err}");
    let err = PreparedDataset::open(Path::new("/nonexistent-matr"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("metadata.jsonl"), "{err}");
}

/// 7-Scenes-style, TUM and a second copy of the 7-Scenes folder (the same ids inside) load as one
/// dataset: every record as its own folder loads it, ids unique, splits and the overlap filter
/// kept in step with the folders.
#[test]
fn several_prepared_folders_load_together() {
    let seven = dataset();
    let tmp = TempDir::new("loader-many");
    let tum_seq = write_tum(tmp.path(), "desk", 30);
    std::fs::write(
        tum_seq.join("camera-intrinsics.txt"),
        format!("{} 0 {}\n0 {} {}\n0 0 1\n", K[0], K[2], K[1], K[3]),
    )
    .unwrap();
    let tum = tmp.path().join("tum");
    prepare(
        &tum_seq,
        &tum,
        &[
            "--dataset",
            "tum",
            "--image-stride",
            "10",
            "--min-overlap",
            "0.3",
        ],
    );
    let copy = tmp.path().join("synth2");
    prepare(
        &seven.roots[0].parent().unwrap().join("room"),
        &copy,
        &[
            "--dataset",
            "7scenes",
            "--image-stride",
            "10",
            "--min-overlap",
            "0.3",
        ],
    );
    let roots = vec![seven.roots[0].clone(), tum.clone(), copy.clone()];
    let parts: Vec<PreparedDataset> = roots
        .iter()
        .map(|r| PreparedDataset::open(r).unwrap())
        .collect();
    let all = PreparedDataset::open_all(&roots).unwrap();
    assert_eq!(all.roots, roots);
    assert_eq!(all.len(), parts.iter().map(|p| p.len()).sum::<usize>());
    assert!(parts[1].len() >= 2, "{} TUM pairs", parts[1].len());
    let mut ids: Vec<&str> = all.records.iter().map(|r| r.id.as_str()).collect();
    ids.sort();
    ids.dedup();
    assert_eq!(ids.len(), all.len(), "ids are unique");
    // Folder by folder, in order: each record is its folder's, id prefixed by the folder name.
    let mut i = 0;
    for (root, part) in roots.iter().zip(&parts) {
        let name = root.file_name().unwrap().to_str().unwrap();
        for (j, record) in part.records.iter().enumerate() {
            assert_eq!(all.root_of(i), root.as_path());
            assert_eq!(all.records[i].id, format!("{name}/{}", record.id));
            // The same sample as from the folder alone (id and index aside).
            let mut from_all = load_sample(&all, i, &plain(), 0).unwrap();
            let alone = load_sample(part, j, &plain(), 0).unwrap();
            assert_eq!(from_all.id, format!("{name}/{}", alone.id));
            (from_all.id, from_all.index) = (alone.id.clone(), alone.index);
            assert_eq!(from_all, alone);
            i += 1;
        }
    }
    // Splits of several folders partition their ids; the filter keeps records with their folders.
    let split_ids: Vec<String> = [Split::Train, Split::Val, Split::Test]
        .iter()
        .flat_map(|&s| PreparedDataset::open_split_all(&roots, s).unwrap().records)
        .map(|r| r.id)
        .collect();
    let mut sorted = split_ids.clone();
    sorted.sort();
    assert_eq!(sorted, ids);
    let mut overlaps: Vec<f64> = all.records.iter().map(|r| r.overlap).collect();
    overlaps.sort_by(f64::total_cmp);
    let median = overlaps[overlaps.len() / 2];
    let mut filtered = all.clone();
    filtered.filter_min_overlap(median);
    assert!(filtered.len() < all.len() && !filtered.is_empty());
    for (k, r) in filtered.records.iter().enumerate() {
        let original = all.records.iter().position(|o| o.id == r.id).unwrap();
        assert_eq!(filtered.root_of(k), all.root_of(original));
        assert!(r.overlap >= median);
    }
    // One folder keeps its ids; the same folder twice is an error naming it.
    let one = PreparedDataset::open_all(&roots[1..2]).unwrap();
    assert_eq!(one.records, parts[1].records);
    let err = PreparedDataset::open_all(&[tum.clone(), tum.clone()])
        .unwrap_err()
        .to_string();
    assert!(
        err.contains(&tum.join("metadata.jsonl").display().to_string()) && err.contains("also in"),
        "{err}"
    );
}

/// Holding out the last half of the frames (cut at frame 25 of 50): validation pairs lie wholly
/// at or after the cut, training pairs wholly before it, straddling pairs in neither.
#[test]
fn hold_out_last_frames_splits_by_frame() {
    let ds = dataset();
    let (train, val) = ds.hold_out_last_frames(0.5);
    let side = |r: &matr::data::metadata::PairRecord| {
        if r.image_frame >= 25 && r.fragment_first_frame >= 25 {
            Some(true)
        } else if r.image_frame < 25 && r.fragment_last_frame < 25 {
            Some(false)
        } else {
            None
        }
    };
    let want_train: Vec<&str> = ds
        .records
        .iter()
        .filter(|r| side(r) == Some(false))
        .map(|r| r.id.as_str())
        .collect();
    let want_val: Vec<&str> = ds
        .records
        .iter()
        .filter(|r| side(r) == Some(true))
        .map(|r| r.id.as_str())
        .collect();
    let ids = |d: &PreparedDataset| d.records.iter().map(|r| r.id.clone()).collect::<Vec<_>>();
    assert_eq!(ids(&train), want_train);
    assert_eq!(ids(&val), want_val);
    assert!(!want_train.is_empty() && !want_val.is_empty());
    assert!(
        train.len() + val.len() < ds.len(),
        "some pairs straddle the cut"
    );
    // Records keep their folders: every sample still loads.
    load_sample(&val, 0, &plain(), 0).unwrap();

    // A tail too short to hold a whole validation pair: the sequence is not cut, every pair
    // trains (none is lost to straddling the cut).
    let (train, val) = ds.hold_out_last_frames(0.1);
    assert!(val.is_empty());
    assert_eq!(ids(&train), ids(ds));
}
