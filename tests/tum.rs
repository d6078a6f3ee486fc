//! The TUM RGB-D reader and `matr prepare --dataset tum` against a brute-force reading of the
//! same files (listings parsed by hand, `associate.py`'s algorithm over all pairs, ground truth
//! interpolated through rotation matrices), a synthetic sequence with known poses and depth, and
//! the real `fr1_rpy` excerpt; bad input.

mod data_support;
mod shared_data;

use data_support::*;
use matr::data::tum::{associate, read_ground_truth, read_tum_sequence, TumOptions};
use nalgebra::{Matrix3, Matrix4, Vector3};
use serde_json::Value;
use std::collections::HashSet;
use std::path::{Path, PathBuf};

// ---------------------------------------------------------------------------------------------
// Brute-force reading, sharing no code with the library.

/// `timestamp rest…` lines of a TUM text file, comments and blank lines skipped.
fn lines_of(path: &Path) -> Vec<Vec<String>> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .filter(|l| !l.trim().is_empty() && !l.trim_start().starts_with('#'))
        .map(|l| l.split_whitespace().map(String::from).collect())
        .collect()
}

fn listing(path: &Path) -> Vec<(f64, String)> {
    lines_of(path)
        .into_iter()
        .map(|t| (t[0].parse().unwrap(), t[1].clone()))
        .collect()
}

/// associate.py, literally: every pair under the gap, sorted by (difference, a, b), taken
/// greedily while both are unused, then sorted by a. Returns index pairs.
fn associate_brute(a: &[f64], b: &[f64]) -> Vec<(usize, usize)> {
    let mut potential = Vec::new();
    for (i, x) in a.iter().enumerate() {
        for (j, y) in b.iter().enumerate() {
            let d = (x - y).abs();
            if d < 0.02 {
                potential.push((d, *x, *y, i, j));
            }
        }
    }
    potential.sort_by(|p, q| (p.0, p.1, p.2).partial_cmp(&(q.0, q.1, q.2)).unwrap());
    let (mut a_left, mut b_left): (HashSet<usize>, HashSet<usize>) =
        ((0..a.len()).collect(), (0..b.len()).collect());
    let mut matches = Vec::new();
    for (_, _, _, i, j) in potential {
        if a_left.contains(&i) && b_left.contains(&j) {
            a_left.remove(&i);
            b_left.remove(&j);
            matches.push((i, j));
        }
    }
    matches.sort_by(|p, q| a[p.0].partial_cmp(&a[q.0]).unwrap());
    matches
}

/// Rotation matrix of a quaternion (x, y, z, w), normalised, by the textbook formula.
fn quaternion_matrix(x: f64, y: f64, z: f64, w: f64) -> Matrix3<f64> {
    let n = (x * x + y * y + z * z + w * w).sqrt();
    let (x, y, z, w) = (x / n, y / n, z / n, w / n);
    Matrix3::new(
        1.0 - 2.0 * (y * y + z * z),
        2.0 * (x * y - z * w),
        2.0 * (x * z + y * w),
        2.0 * (x * y + z * w),
        1.0 - 2.0 * (x * x + z * z),
        2.0 * (y * z - x * w),
        2.0 * (x * z - y * w),
        2.0 * (y * z + x * w),
        1.0 - 2.0 * (x * x + y * y),
    )
}

struct Sample {
    time: f64,
    translation: Vector3<f64>,
    rotation: Matrix3<f64>,
}

fn ground_truth_brute(path: &Path) -> Vec<Sample> {
    lines_of(path)
        .into_iter()
        .map(|t| {
            let v: Vec<f64> = t.iter().map(|x| x.parse().unwrap()).collect();
            Sample {
                time: v[0],
                translation: Vector3::new(v[1], v[2], v[3]),
                rotation: quaternion_matrix(v[4], v[5], v[6], v[7]),
            }
        })
        .collect()
}

fn rigid(rotation: Matrix3<f64>, translation: Vector3<f64>) -> Matrix4<f64> {
    let mut m = Matrix4::identity();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(&rotation);
    m.fixed_view_mut::<3, 1>(0, 3).copy_from(&translation);
    m
}

/// The rotation vector of `r` (angle < π), the angle by atan2 so that small angles (the steps
/// between 100 Hz samples) are well conditioned.
fn log_so3(r: &Matrix3<f64>) -> Vector3<f64> {
    let v = Vector3::new(
        r[(2, 1)] - r[(1, 2)],
        r[(0, 2)] - r[(2, 0)],
        r[(1, 0)] - r[(0, 1)],
    ) / 2.0;
    let sin = v.norm();
    if sin == 0.0 {
        return Vector3::zeros();
    }
    let angle = sin.atan2((r.trace() - 1.0) / 2.0);
    v * (angle / sin)
}

/// Rodrigues' formula.
fn exp_so3(w: Vector3<f64>) -> Matrix3<f64> {
    let angle = w.norm();
    if angle == 0.0 {
        return Matrix3::identity();
    }
    let k = w / angle;
    let kx = Matrix3::new(0.0, -k.z, k.y, k.z, 0.0, -k.x, -k.y, k.x, 0.0);
    Matrix3::identity() + kx * angle.sin() + kx * kx * (1.0 - angle.cos())
}

/// The pose at `t`: `None` outside the samples' span or when the nearest sample (by a scan of
/// all) is more than 50 ms away; else R_a · exp(s · log(R_aᵀ R_b)) and the linear translation
/// between the last sample at or before t and the next one.
fn pose_brute(gt: &[Sample], t: f64) -> Option<Matrix4<f64>> {
    let nearest = gt
        .iter()
        .map(|s| (s.time - t).abs())
        .fold(f64::INFINITY, f64::min);
    if nearest > 0.05 || t < gt[0].time || t > gt[gt.len() - 1].time {
        return None;
    }
    let a = gt.iter().rposition(|s| s.time <= t).unwrap();
    if gt[a].time == t {
        return Some(rigid(gt[a].rotation, gt[a].translation));
    }
    let (p, q) = (&gt[a], &gt[a + 1]);
    let s = (t - p.time) / (q.time - p.time);
    let rotation = p.rotation * exp_so3(log_so3(&(p.rotation.transpose() * q.rotation)) * s);
    Some(rigid(
        rotation,
        p.translation + (q.translation - p.translation) * s,
    ))
}

/// A frame of the brute-force reading: colour time, colour and depth files, pose.
struct RefFrame {
    time: f64,
    colour: PathBuf,
    depth: PathBuf,
    pose: Matrix4<f64>,
}

/// The frames of a TUM folder by the brute-force reading, and how many associated pairs there were.
fn read_brute(dir: &Path) -> (Vec<RefFrame>, usize) {
    let colour = listing(&dir.join("rgb.txt"));
    let depth = listing(&dir.join("depth.txt"));
    let times = |l: &[(f64, String)]| l.iter().map(|e| e.0).collect::<Vec<_>>();
    let pairs = associate_brute(&times(&colour), &times(&depth));
    let gt = ground_truth_brute(&dir.join("groundtruth.txt"));
    let frames = pairs
        .iter()
        .filter_map(|&(i, j)| {
            pose_brute(&gt, colour[i].0).map(|pose| RefFrame {
                time: colour[i].0,
                colour: dir.join(&colour[i].1),
                depth: dir.join(&depth[j].1),
                pose,
            })
        })
        .collect();
    (frames, pairs.len())
}

/// The library's reading of `dir` equals the brute-force one: same frames in the same order,
/// numbered by rank, same files, timestamps and (to rounding) poses.
fn check_reader_against_brute_force(dir: &Path) -> usize {
    let tum = read_tum_sequence(dir, &TumOptions::default()).unwrap();
    let (expected, associated) = read_brute(dir);
    assert_eq!(tum.associated, associated, "{}", dir.display());
    assert_eq!(tum.dropped, associated - expected.len());
    let frames = &tum.sequence.frames;
    assert_eq!(frames.len(), expected.len());
    for (k, (f, e)) in frames.iter().zip(&expected).enumerate() {
        assert_eq!(f.number as usize, k);
        assert_eq!(f.timestamp, Some(e.time));
        assert_eq!((&f.colour, &f.depth), (&e.colour, &e.depth), "frame {k}");
        let got = f.camera_to_world.to_matrix();
        assert!(
            (got - e.pose).amax() < 1e-12,
            "frame {k} at {}: {got} vs {}",
            e.time,
            e.pose
        );
    }
    expected.len()
}

// ---------------------------------------------------------------------------------------------
// Reader.

/// A small deterministic generator for the listings (no library code).
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

#[test]
fn association_equals_associate_py_on_random_listings_with_ties() {
    for seed in 0..200u64 {
        let mut rng = Lcg(seed);
        // Times on a 1/1024 s grid, so equal differences (ties) are frequent and exact.
        let grid = |rng: &mut Lcg, n: usize, step: u32| {
            let mut t = 0u32;
            (0..n)
                .map(|_| {
                    t += 1 + (rng.next() * step as f64) as u32;
                    1000.0 + t as f64 / 1024.0
                })
                .collect::<Vec<f64>>()
        };
        let colour = grid(&mut rng, 30, 60);
        let depth = grid(&mut rng, 34, 50);
        assert_eq!(
            associate(&colour, &depth, 0.02),
            associate_brute(&colour, &depth),
            "seed {seed}"
        );
    }
}

/// Dummy files for every listed name (the reader checks existence, not content).
fn touch_listed(dir: &Path, listing_text: &str) {
    for line in listing_text.lines().filter(|l| !l.starts_with('#')) {
        if let Some(file) = line.split_whitespace().nth(1) {
            let path = dir.join(file);
            std::fs::create_dir_all(path.parent().unwrap()).unwrap();
            std::fs::write(path, b"").unwrap();
        }
    }
}

/// A folder whose listings make the association and the ground-truth test work: jittered clocks
/// with competing neighbours and unmatched images, a ground truth that starts after the first
/// images, has a 300 ms hole, and has one sample at a colour timestamp.
#[test]
fn reader_equals_brute_force_reading_on_awkward_listings() {
    let tmp = TempDir::new("tum-awkward");
    let dir = tmp.path().join("seq");
    std::fs::create_dir_all(&dir).unwrap();
    let mut rng = Lcg(5);
    let t0 = 1305031229.0;
    let mut rgb = String::from("# color images\n# timestamp filename\n");
    let mut colour_times = Vec::new();
    let mut depth_times = Vec::new();
    for i in 0..120 {
        let t = t0 + i as f64 / 30.0 + (rng.next() - 0.5) * 0.016;
        let t = format!("{t:.6}");
        rgb.push_str(&format!("{t} rgb/{t}.png\n"));
        // Some colour images get no depth nearby, some two candidates.
        for _ in 0..(rng.next() * 3.0) as usize {
            let o = (rng.next() - 0.5) * 0.05;
            depth_times.push(format!("{:.6}", t.parse::<f64>().unwrap() + o));
        }
        colour_times.push(t);
    }
    depth_times.sort_by(|a, b| a.parse::<f64>().unwrap().total_cmp(&b.parse().unwrap()));
    depth_times.dedup();
    let mut depth = String::from("# depth maps\n\n");
    for td in &depth_times {
        depth.push_str(&format!("{td} depth/{td}.png\n"));
    }
    std::fs::write(dir.join("rgb.txt"), &rgb).unwrap();
    std::fs::write(dir.join("depth.txt"), &depth).unwrap();
    touch_listed(&dir, &rgb);
    touch_listed(&dir, &depth);
    // Ground truth from image 10 on, 100 Hz, a 300 ms hole in the middle, one sample exactly at
    // colour image 60's timestamp; poses along a smooth path.
    let mut gt = String::from("# ground truth trajectory\n");
    let exact: f64 = colour_times[60].parse().unwrap();
    let mut samples: Vec<f64> = (0..400)
        .map(|k| t0 + 10.0 / 30.0 + 0.0041 + 0.01 * k as f64)
        .filter(|s| !(t0 + 2.0..t0 + 2.3).contains(s))
        .collect();
    samples.retain(|s| (s - exact).abs() > 0.004);
    samples.push(exact);
    samples.sort_by(f64::total_cmp);
    for s in &samples {
        let m = pose_at((s - t0) * 7.0);
        let time = if *s == exact {
            colour_times[60].clone()
        } else {
            format!("{s:.4}")
        };
        let fields = tum_pose_fields(&m).map(|v| format!("{v:.4}")).join(" ");
        gt.push_str(&format!("{time} {fields}\n"));
    }
    std::fs::write(dir.join("groundtruth.txt"), gt).unwrap();

    let kept = check_reader_against_brute_force(&dir);
    let tum = read_tum_sequence(&dir, &TumOptions::default()).unwrap();
    // The listing really is awkward: unmatched images on both sides and dropped frames.
    assert!(tum.associated < tum.colour_listed && tum.associated < tum.depth_listed);
    assert!(tum.dropped >= 10, "{} dropped", tum.dropped);
    assert!(kept > 50, "{kept} kept");
    // The frame at a ground-truth timestamp has that sample's pose.
    let frame = tum
        .sequence
        .frames
        .iter()
        .find(|f| f.timestamp == Some(exact))
        .expect("image 60 is kept");
    let gt = ground_truth_brute(&dir.join("groundtruth.txt"));
    let sample = gt.iter().find(|s| s.time == exact).unwrap();
    assert!(
        (frame.camera_to_world.to_matrix() - rigid(sample.rotation, sample.translation)).amax()
            < 1e-14
    );
}

#[test]
fn pose_at_a_ground_truth_timestamp_is_that_sample() {
    let tmp = TempDir::new("tum-gt");
    let synthetic = write_tum(tmp.path(), "seq", 30).join("groundtruth.txt");
    let real = shared_data::tum_fr1_rpy().map(|d| d.join("groundtruth.txt"));
    for path in std::iter::once(synthetic).chain(real) {
        let gt = read_ground_truth(&path).unwrap();
        let brute = ground_truth_brute(&path);
        assert_eq!(gt.times.len(), brute.len());
        for (k, s) in brute.iter().enumerate() {
            let got = gt.pose_at(s.time, 0.05).unwrap();
            // The sample itself, not an interpolation landing near it.
            assert_eq!(got, gt.pose_of(k));
            let got = got.to_matrix();
            assert!(
                (got - rigid(s.rotation, s.translation)).amax() < 1e-14,
                "{}: sample {k}: {got} vs {}",
                path.display(),
                rigid(s.rotation, s.translation)
            );
        }
        // Outside the span, and in the middle of a 0.13 s hole: none.
        assert!(gt.pose_at(brute[0].time - 0.001, 0.05).is_none());
        assert!(gt
            .pose_at(brute[brute.len() - 1].time + 0.001, 0.05)
            .is_none());
    }
}

#[test]
fn real_fr1_rpy_reads_like_the_brute_force_reading() {
    let Some(dir) = shared_data::tum_fr1_rpy() else {
        return;
    };
    // The shared excerpt lists 347 pre-associated frames, all within the ground truth.
    assert_eq!(check_reader_against_brute_force(&dir), 347);
}

// ---------------------------------------------------------------------------------------------
// matr prepare --dataset tum.

fn read_jsonl(path: &Path) -> Vec<Value> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

fn rows(v: &Value) -> [[f64; 4]; 4] {
    std::array::from_fn(|r| std::array::from_fn(|c| v[r][c].as_f64().unwrap()))
}

/// A timestamp field equals `t` to the ulp (serde_json's default reader may be one ulp off the
/// shortest representation it wrote).
fn same_time(field: &Value, t: f64) -> bool {
    field
        .as_f64()
        .is_some_and(|v| (v - t).abs() <= t.abs() * f64::EPSILON)
}

fn intrinsics_file(dir: &Path) {
    std::fs::write(
        dir.join("camera-intrinsics.txt"),
        format!("{} 0 {}\n0 {} {}\n0 0 1\n", K[0], K[2], K[1], K[3]),
    )
    .unwrap();
}

/// 60 synthetic frames → 2 fragments, images every 10 frames: the prepared folder against the
/// renderer's own poses and depth, and overlaps by brute force.
#[test]
fn synthetic_tum_sequence_prepares_against_independent_computation() {
    let tmp = TempDir::new("tum-synth");
    let seq = write_tum(tmp.path(), "desk", 60);
    intrinsics_file(&seq);
    let out = tmp.path().join("out");
    let min_overlap = 0.3;
    let (ok, err) = try_prepare(
        &seq,
        &out,
        &[
            "--dataset",
            "tum",
            "--image-stride",
            "10",
            "--min-overlap",
            "0.3",
        ],
    );
    assert!(ok, "{err}");
    let intrinsics_path = seq.join("camera-intrinsics.txt");
    assert!(
        err.contains(&format!("from {}", intrinsics_path.display()))
            && err.contains("60 frames")
            && err.contains("0 dropped"),
        "{err}"
    );
    let records = read_jsonl(&out.join("metadata.jsonl"));
    let mut seen = HashSet::new();
    let mut clouds = std::collections::HashMap::new();
    for first in [0usize, 25] {
        let path = out.join(format!("desk/desk/cloud-{first:06}-{:06}.npy", first + 24));
        clouds.insert(first, read_cloud(&path));
    }
    let mut kept = 0;
    for image in (0..60usize).step_by(10) {
        let (mm, _) = render(image);
        let camera_points: Vec<[f64; 3]> = back_project_brute(WIDTH, HEIGHT, &mm, K)
            .into_iter()
            .map(|x| x.2)
            .collect();
        let one_pixel = 1.0 / camera_points.len() as f64;
        for first in [0usize, 25] {
            let expected = pose(image).try_inverse().unwrap() * pose(first);
            let record = records.iter().find(|r| {
                r["image_frame"].as_u64() == Some(image as u64)
                    && r["fragment_first_frame"].as_u64() == Some(first as u64)
            });
            let search = SlabSearch::new(&clouds[&first]);
            let Some(r) = record else {
                // Dropped: the brute-force overlap (exact poses, which differ from the
                // interpolated ones by the µs rounding of the timestamps) is below the threshold.
                let brute =
                    search.overlap(&camera_points, &expected.try_inverse().unwrap(), 0.0375);
                assert!(
                    brute < min_overlap + 3.0 * one_pixel,
                    "img {image} frag {first}: {brute}"
                );
                continue;
            };
            kept += 1;
            seen.insert(r["id"].as_str().unwrap().to_string());
            // Poses: interpolated at the 6-decimal timestamps, so within the µs of rounding.
            let got = mat4(&rows(&r["cloud_to_image"]));
            assert!(
                (got - expected).amax() < 1e-5,
                "{}: {got} vs {expected}",
                r["id"]
            );
            let brute = search.overlap(&camera_points, &got.try_inverse().unwrap(), 0.0375);
            let overlap = r["overlap"].as_f64().unwrap();
            assert!(
                (overlap - brute).abs() <= one_pixel + 1e-12,
                "{}: {overlap} vs brute force {brute}",
                r["id"]
            );
            assert!(overlap >= min_overlap);
            assert_eq!(r["intrinsics"], serde_json::json!(K));
            assert!(same_time(&r["image_timestamp"], tum_time(image)));
            assert!(same_time(&r["fragment_first_timestamp"], tum_time(first)));
            assert!(same_time(
                &r["fragment_last_timestamp"],
                tum_time(first + 24)
            ));
            // Depth: millimetres, the metres × 5000 values rounded back to the rendered mm.
            let (w, h, depth) = read_depth_mm(&out.join(r["depth"].as_str().unwrap()));
            assert_eq!((w, h), (WIDTH, HEIGHT));
            assert!(
                depth == mm,
                "{}: depth not the rendered millimetres",
                r["id"]
            );
            let img = image::open(out.join(r["image"].as_str().unwrap())).unwrap();
            assert_eq!(img.color(), image::ColorType::Rgb8);
        }
    }
    assert_eq!(kept, records.len());
    assert!(kept >= 4, "only {kept} pairs");
    // Fragments in world coordinates lie on the room's walls (corners aside).
    for (first, cloud) in &clouds {
        let on_wall = cloud
            .iter()
            .filter(|p| {
                let w = apply(&pose(*first), [p[0] as f64, p[1] as f64, p[2] as f64]);
                (0..3).any(|a| (w[a].abs() - ROOM[a]).abs() < 0.002)
            })
            .count();
        assert!(on_wall as f64 > 0.97 * cloud.len() as f64);
    }
    // Both fragments are the 1st and 2nd of the sequence: train, none in val or test.
    let split = |s: &str| std::fs::read_to_string(out.join(format!("splits/{s}.txt"))).unwrap();
    assert_eq!(
        split("train").lines().collect::<HashSet<_>>(),
        seen.iter().map(String::as_str).collect()
    );
    assert!(split("val").is_empty() && split("test").is_empty());

    // --intrinsics wins over the file; without either, the TUM default.
    let (ok, err) = try_prepare(
        &seq,
        &tmp.path().join("out2"),
        &[
            "--dataset",
            "tum",
            "--min-overlap",
            "0",
            "--intrinsics",
            "150,150,80,60",
        ],
    );
    assert!(ok && err.contains("from --intrinsics"), "{err}");
    std::fs::remove_file(&intrinsics_path).unwrap();
    let out3 = tmp.path().join("out3");
    // The default is used, and since these frames were rendered with 150 px, not 525, the label
    // check refuses the result.
    let (ok, err) = try_prepare(&seq, &out3, &["--dataset", "tum", "--min-overlap", "0"]);
    assert!(
        !ok && err.contains("525, 525, 319.5, 239.5 (the TUM RGB-D default")
            && err.contains("label check failed for desk/desk"),
        "{err}"
    );
    assert!(!out3.exists());
}

/// The real 347 frames at the paper's protocol: every kept pair's overlap equals a per-pixel k-d
/// tree count over all pixels and a brute-force count on a pixel subsample; poses against the
/// brute-force reading; depth against the source PNGs.
#[test]
fn real_fr1_rpy_prepares_and_every_overlap_matches_brute_force() {
    let Some(dir) = shared_data::tum_fr1_rpy() else {
        return;
    };
    let tmp = TempDir::new("tum-real");
    let out = tmp.path().join("out");
    prepare(&dir, &out, &["--dataset", "tum"]);
    let (frames, _) = read_brute(&dir);
    let records = read_jsonl(&out.join("metadata.jsonl"));
    assert!(records.len() >= 60, "only {} pairs", records.len());
    let mut depth_checked = HashSet::new();
    for r in &records {
        let image = r["image_frame"].as_u64().unwrap() as usize;
        let first = r["fragment_first_frame"].as_u64().unwrap() as usize;
        assert_eq!(image % 25, 0, "images are the first frame of every run");
        assert!(same_time(&r["image_timestamp"], frames[image].time));
        assert!(same_time(
            &r["fragment_first_timestamp"],
            frames[first].time
        ));
        assert!(same_time(
            &r["fragment_last_timestamp"],
            frames[first + 24].time
        ));
        let expected = frames[image].pose.try_inverse().unwrap() * frames[first].pose;
        let transform = mat4(&rows(&r["cloud_to_image"]));
        assert!((transform - expected).amax() < 1e-9, "{}", r["id"]);
        let depth_path = out.join(r["depth"].as_str().unwrap());
        let (w, h, mm) = read_depth_mm(&depth_path);
        if depth_checked.insert(image) {
            let (_, _, units) = read_depth_mm(&frames[image].depth);
            let converted: Vec<u16> = units
                .iter()
                .map(|&u| (u as f64 / 5.0).round() as u16)
                .collect();
            assert!(mm == converted, "{}: depth is not the source / 5", r["id"]);
        }
        let k: [f64; 4] = std::array::from_fn(|i| r["intrinsics"][i].as_f64().unwrap());
        assert_eq!(k, [525.0, 525.0, 319.5, 239.5]);
        let all = back_project_brute(w, h, &mm, k);
        let cloud = read_cloud(&out.join(r["cloud"].as_str().unwrap()));
        let to_fragment = transform.try_inverse().unwrap();
        let overlap = r["overlap"].as_f64().unwrap();
        // Exact: the grid-and-shortcut count equals a plain k-d tree radius count over every
        // valid pixel (the library's f32 points, as for 7-Scenes).
        let depth = matr::geometry::DepthImage::read_png(&depth_path).unwrap();
        let intrinsics = matr::geometry::Intrinsics::from_array(k).unwrap();
        let image_points = matr::data::prepare::ImagePoints::from_depth(&depth, &intrinsics);
        assert_eq!(image_points.points.len(), all.len());
        let image_to_fragment = matr::geometry::Rigid::from_rows(&rows(&r["cloud_to_image"]))
            .unwrap()
            .inverse();
        let tree_hits = matr::geometry::PointIndex::new(&cloud)
            .unwrap()
            .count_within(
                &image_to_fragment.apply_points(&image_points.points),
                0.0375,
            )
            .unwrap();
        // (Compared as counts: the JSON reader may be an ulp off the written value.)
        assert_eq!(
            (overlap * all.len() as f64).round() as usize,
            tree_hits,
            "{}: overlap {overlap} vs tree count",
            r["id"]
        );
        // Brute force on every 11th valid pixel (~20k), within 5 standard errors.
        let sample: Vec<[f64; 3]> = all.iter().step_by(11).map(|x| x.2).collect();
        let brute = SlabSearch::new(&cloud).overlap(&sample, &to_fragment, 0.0375);
        assert!(
            (brute - overlap).abs() < 0.02,
            "{}: overlap {overlap} vs brute force {brute}",
            r["id"]
        );
    }
    assert_eq!(depth_checked.len(), 347 / 25, "every image has a kept pair");
}

// ---------------------------------------------------------------------------------------------
// Bad input.

fn leftovers(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("out"))
        .collect()
}

/// Every bad input: non-zero exit, one line naming the file, and no output left behind.
#[test]
fn bad_tum_input_is_reported_and_leaves_no_output() {
    let tmp = TempDir::new("tum-bad");
    let seq = write_tum(tmp.path(), "desk", 26);
    intrinsics_file(&seq);
    let out = tmp.path().join("out");
    let run = |what: &str, extra: &[&str], expect_in_message: &str| {
        let mut args = vec!["--dataset", "tum"];
        args.extend_from_slice(extra);
        let (ok, err) = try_prepare(&seq, &out, &args);
        assert!(!ok, "{what}: should fail");
        // stderr may also hold the reader's line and progress lines; the error is the last.
        let message = err.trim().lines().last().unwrap_or_default();
        assert!(
            message.starts_with("matr: ") && message.contains(expect_in_message),
            "{what}: message {err:?} should name {expect_in_message}"
        );
        assert!(
            leftovers(tmp.path()).is_empty(),
            "{what}: left {:?}",
            leftovers(tmp.path())
        );
    };
    let edit = |file: &str, change: &dyn Fn(&str) -> String| {
        let path = seq.join(file);
        let saved = std::fs::read_to_string(&path).unwrap();
        std::fs::write(&path, change(&saved)).unwrap();
        saved
    };
    let data_lines = |text: &str| -> Vec<String> {
        text.lines()
            .filter(|l| !l.starts_with('#') && !l.is_empty())
            .map(String::from)
            .collect()
    };

    for listing in ["rgb.txt", "depth.txt", "groundtruth.txt"] {
        let path = seq.join(listing);
        let saved = std::fs::read(&path).unwrap();
        std::fs::remove_file(&path).unwrap();
        run("missing listing", &[], &format!("{listing}: missing"));
        std::fs::write(&path, saved).unwrap();
    }

    let rgb = std::fs::read_to_string(seq.join("rgb.txt")).unwrap();
    let third = data_lines(&rgb)[2]
        .split_whitespace()
        .nth(1)
        .unwrap()
        .to_string();
    let moved = seq.join(format!("{third}.away"));
    std::fs::rename(seq.join(&third), &moved).unwrap();
    run(
        "listed file absent",
        &[],
        &format!("{third}: missing (listed on line"),
    );
    std::fs::rename(&moved, seq.join(&third)).unwrap();

    let saved = edit("rgb.txt", &|t| {
        let mut lines = data_lines(t);
        lines.swap(3, 4);
        lines.join("\n")
    });
    run(
        "unsorted colour timestamps",
        &[],
        "rgb.txt: line 5: timestamp",
    );
    std::fs::write(seq.join("rgb.txt"), saved).unwrap();

    let saved = edit("depth.txt", &|t| {
        let mut lines = data_lines(t);
        let copy = lines[6].clone();
        lines.insert(7, copy);
        lines.join("\n")
    });
    run(
        "duplicate depth timestamps",
        &[],
        "depth.txt: line 8: timestamp",
    );
    std::fs::write(seq.join("depth.txt"), saved).unwrap();

    let saved = edit("groundtruth.txt", &|t| {
        data_lines(t)
            .iter()
            .map(|l| {
                let (time, rest) = l.split_once(' ').unwrap();
                format!("{} {rest}", time.parse::<f64>().unwrap() + 100.0)
            })
            .collect::<Vec<_>>()
            .join("\n")
    });
    run(
        "no ground truth within 50 ms",
        &[],
        "groundtruth.txt: no sample within 50 ms",
    );
    std::fs::write(seq.join("groundtruth.txt"), saved).unwrap();

    let saved = edit("groundtruth.txt", &|t| t.replacen("\n1", "\n1 2", 1));
    run("ground truth of 9 numbers", &[], "groundtruth.txt: line");
    std::fs::write(seq.join("groundtruth.txt"), saved).unwrap();

    let depth = std::fs::read_to_string(seq.join("depth.txt")).unwrap();
    let depth5 = seq.join(data_lines(&depth)[5].split_whitespace().nth(1).unwrap());
    let saved = std::fs::read(&depth5).unwrap();
    image::GrayImage::new(WIDTH, HEIGHT).save(&depth5).unwrap();
    run(
        "8-bit depth PNG",
        &[],
        depth5.file_name().unwrap().to_str().unwrap(),
    );
    std::fs::write(&depth5, saved).unwrap();

    std::fs::write(
        seq.join("associations.txt"),
        "1305031229.5 rgb/a.png 1305031229.5\n",
    )
    .unwrap();
    run("associations of 3 columns", &[], "associations.txt: line 1");
    std::fs::remove_file(seq.join("associations.txt")).unwrap();

    run(
        "bad --intrinsics",
        &["--intrinsics", "150,150,80"],
        "--intrinsics",
    );
    run(
        "bad --depth-scale",
        &["--depth-scale", "0"],
        "--depth-scale",
    );
    let (ok, err) = try_prepare(
        &seq,
        &out,
        &["--dataset", "7scenes", "--intrinsics", "1,1,1,1"],
    );
    assert!(
        !ok && err.contains("--intrinsics applies to --dataset tum or poses only"),
        "{err}"
    );

    let empty = tmp.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let (ok, err) = try_prepare(&empty, &out, &["--dataset", "tum"]);
    assert!(!ok && err.contains("no TUM RGB-D sequence"), "{err}");
    assert!(leftovers(tmp.path()).is_empty());

    // The repaired sequence prepares, as a sequence folder and inside a folder of sequences.
    prepare(&seq, &out, &["--dataset", "tum", "--min-overlap", "0"]);
    let out2 = tmp.path().join("out2");
    prepare(
        tmp.path(),
        &out2,
        &["--dataset", "tum", "--min-overlap", "0"],
    );
    assert_eq!(
        std::fs::read(out.join("metadata.jsonl")).unwrap(),
        std::fs::read(out2.join("metadata.jsonl")).unwrap()
    );
}
