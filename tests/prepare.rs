//! `matr prepare`: the prepared folder against independent computations (poses from the scene
//! generator, overlaps by brute force), determinism, bad input, and the RGB-D Scenes V2 reader.

mod data_support;
mod shared_data;

use data_support::*;
use nalgebra::Matrix4;
use serde_json::Value;
use std::collections::HashMap;
use std::path::Path;

const FIELDS: [&str; 12] = [
    "id",
    "scene",
    "sequence",
    "image_frame",
    "fragment_first_frame",
    "fragment_last_frame",
    "image",
    "depth",
    "cloud",
    "intrinsics",
    "cloud_to_image",
    "overlap",
];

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

/// 60 synthetic frames → 2 fragments (frames 0–24, 25–49; 50–59 dropped), images every 10 frames.
#[test]
fn synthetic_sequence_matches_independent_computation() {
    let tmp = TempDir::new("prep-synth");
    write_seven_scenes(tmp.path(), "room", "seq-01", 60);
    let out = tmp.path().join("out");
    let min_overlap = 0.7;
    prepare(
        &tmp.path().join("room"),
        &out,
        &[
            "--dataset",
            "7scenes",
            "--image-stride",
            "10",
            "--min-overlap",
            "0.7",
        ],
    );

    let records = read_jsonl(&out.join("metadata.jsonl"));
    assert!(!records.is_empty());
    for r in &records {
        for f in FIELDS {
            assert!(r.get(f).is_some(), "field {f} missing in {r}");
        }
    }
    let ids: Vec<&str> = records.iter().map(|r| r["id"].as_str().unwrap()).collect();
    let mut sorted = ids.clone();
    sorted.sort();
    sorted.dedup();
    assert_eq!(sorted, ids, "ids must be unique and sorted");

    // Splits partition the ids.
    let mut split_ids: Vec<String> = ["train", "val", "test"]
        .iter()
        .flat_map(|s| {
            std::fs::read_to_string(out.join("splits").join(format!("{s}.txt")))
                .unwrap()
                .lines()
                .map(String::from)
                .collect::<Vec<_>>()
        })
        .collect();
    split_ids.sort();
    assert_eq!(split_ids, ids);

    let by_pair: HashMap<(u64, u64), &Value> = records
        .iter()
        .map(|r| {
            (
                (
                    r["image_frame"].as_u64().unwrap(),
                    r["fragment_first_frame"].as_u64().unwrap(),
                ),
                r,
            )
        })
        .collect();
    // Both complete runs are fragments that some image overlaps well (image 0 is fragment 0's
    // first frame, image 30 lies inside fragment 1), so both clouds are written.
    let clouds: HashMap<u64, Vec<[f32; 3]>> = [0u64, 25]
        .into_iter()
        .map(|first| {
            let last = first + 24;
            let path = out.join(format!("room/seq-01/cloud-{first:06}-{last:06}.npy"));
            assert!(path.is_file(), "{} missing", path.display());
            (first, read_cloud(&path))
        })
        .collect();
    assert!(
        !out.join("room/seq-01/cloud-000050-000074.npy").exists(),
        "incomplete run must be dropped"
    );

    let (mut kept, mut dropped) = (0, 0);
    for image_frame in (0..60u64).step_by(10) {
        let (depth, _) = render(image_frame as usize);
        let camera_points: Vec<[f64; 3]> = back_project_brute(WIDTH, HEIGHT, &depth, K)
            .into_iter()
            .map(|x| x.2)
            .collect();
        for first in [0u64, 25] {
            // Fragment frame = first camera; cloud_to_image = inverse(pose(image)) · pose(first).
            let expected = pose(image_frame as usize).try_inverse().unwrap() * pose(first as usize);
            let brute = SlabSearch::new(&clouds[&first]).overlap(
                &camera_points,
                &expected.try_inverse().unwrap(),
                0.0375,
            );
            // One pixel either way for f32 rounding of points at exactly 3.75 cm.
            let one_pixel = 1.0 / camera_points.len() as f64;
            match by_pair.get(&(image_frame, first)) {
                Some(r) => {
                    let got = mat4(&rows(&r["cloud_to_image"]));
                    assert!(
                        (got - expected).amax() < 1e-9,
                        "cloud_to_image of {}",
                        r["id"]
                    );
                    let overlap = r["overlap"].as_f64().unwrap();
                    assert!(
                        (overlap - brute).abs() <= one_pixel + 1e-12,
                        "{}: overlap {overlap} vs brute force {brute}",
                        r["id"]
                    );
                    assert!(overlap >= min_overlap);
                    assert_eq!(r["fragment_last_frame"].as_u64().unwrap(), first + 24);
                    assert_eq!(r["intrinsics"], serde_json::json!(K));
                    kept += 1;
                }
                None => {
                    assert!(brute < min_overlap + one_pixel, "pair img {image_frame} frag {first} has brute-force overlap {brute} but was dropped");
                    dropped += 1;
                }
            }
        }
    }
    // Every record is one of the 12 pairs checked above, and both outcomes occur (the two
    // pairs farthest apart in time overlap by about 0.65).
    assert_eq!(kept, records.len());
    assert!(
        dropped > 0,
        "all {kept} pairs kept: the dropped branch went untested"
    );

    // Fragments: in world coordinates every barycentre lies on a wall (corners aside).
    for (first, cloud) in &clouds {
        let to_world = pose(*first as usize);
        let on_wall = cloud
            .iter()
            .filter(|p| {
                let w = apply(&to_world, [p[0] as f64, p[1] as f64, p[2] as f64]);
                (0..3).any(|a| (w[a].abs() - ROOM[a]).abs() < 0.002)
            })
            .count();
        assert!(
            on_wall as f64 > 0.97 * cloud.len() as f64,
            "{on_wall} of {} fragment points on a wall",
            cloud.len()
        );
        // Voxelised at 2.5 cm: no two barycentres share a voxel. The grid's origin is a multiple
        // of the voxel size (docs/conventions.md) and a barycentre lies inside its own voxel, so
        // the voxel of a point p is floor(p / 2.5 cm) whatever the fragment's min corner was. The
        // library bins in f32, so a barycentre within 1e-4 voxel of a face (its voxel's points
        // all hug that face) may sit on either side: those are left out of the test.
        let (mut voxels, mut on_face) = (std::collections::HashSet::new(), 0);
        for p in cloud {
            let v = p.map(|c| c as f64 / 0.025);
            if v.iter().any(|x| (x - x.round()).abs() < 1e-4) {
                on_face += 1;
            } else {
                let cell = v.map(|x| x.floor() as i64);
                assert!(
                    voxels.insert(cell),
                    "fragment {first}: two barycentres in voxel {cell:?}"
                );
            }
        }
        assert!(
            on_face * 100 < cloud.len(),
            "fragment {first}: {on_face} barycentres on a voxel face"
        );
        // And the fragment is not degenerate: 25 frames of walls fill well over a thousand voxels.
        assert!(
            cloud.len() > 1000,
            "fragment {first}: {} points",
            cloud.len()
        );
    }

    // Image and depth files: 8-bit RGB, depth byte-identical to the source.
    let r = records[0].clone();
    let img = image::open(out.join(r["image"].as_str().unwrap())).unwrap();
    assert_eq!(img.color(), image::ColorType::Rgb8);
    assert_eq!((img.width(), img.height()), (WIDTH, HEIGHT));
    let frame = r["image_frame"].as_u64().unwrap();
    let source = tmp
        .path()
        .join(format!("room/seq-01/frame-{frame:06}.depth.png"));
    assert_eq!(
        std::fs::read(out.join(r["depth"].as_str().unwrap())).unwrap(),
        std::fs::read(source).unwrap()
    );

    // Same input, same bytes.
    let out2 = tmp.path().join("out2");
    prepare(
        &tmp.path().join("room"),
        &out2,
        &[
            "--dataset",
            "7scenes",
            "--image-stride",
            "10",
            "--min-overlap",
            "0.7",
        ],
    );
    assert_eq!(
        std::fs::read(out.join("metadata.jsonl")).unwrap(),
        std::fs::read(out2.join("metadata.jsonl")).unwrap()
    );
    let cloud = "room/seq-01/cloud-000000-000024.npy";
    assert_eq!(
        std::fs::read(out.join(cloud)).unwrap(),
        std::fs::read(out2.join(cloud)).unwrap()
    );
}

fn leftovers(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("out"))
        .collect()
}

/// Every bad input: non-zero exit, a message naming the file, and no output left behind.
#[test]
fn bad_input_is_reported_and_leaves_no_output() {
    let tmp = TempDir::new("prep-bad");
    let seq = write_seven_scenes(tmp.path(), "room", "seq-01", 26);
    let out = tmp.path().join("out");
    let run = |what: &str, expect_in_message: &str| {
        let (ok, err) = try_prepare(&seq, &out, &["--dataset", "7scenes"]);
        assert!(!ok, "{what}: should fail");
        // stderr also holds the progress lines; the error is the last line.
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
    let depth3 = seq.join("frame-000003.depth.png");
    let pose7 = seq.join("frame-000007.pose.txt");
    let saved_depth = std::fs::read(&depth3).unwrap();
    let saved_pose = std::fs::read_to_string(&pose7).unwrap();

    std::fs::remove_file(&depth3).unwrap();
    run("frame without depth", "frame-000003.depth.png");
    std::fs::write(&depth3, b"not a png").unwrap();
    run("unreadable depth", "frame-000003.depth.png");
    let (w, h) = (WIDTH / 2, HEIGHT / 2);
    image::ImageBuffer::<image::Luma<u16>, _>::from_raw(w, h, vec![1000u16; (w * h) as usize])
        .unwrap()
        .save(&depth3)
        .unwrap();
    run("depth of another size", "frame-000003.depth.png");
    std::fs::write(&depth3, &saved_depth).unwrap();

    let scaled: Vec<String> = saved_pose
        .split_whitespace()
        .enumerate()
        .map(|(i, t)| {
            if i == 0 {
                format!("{}", t.parse::<f64>().unwrap() * 2.0)
            } else {
                t.to_string()
            }
        })
        .collect();
    std::fs::write(&pose7, scaled.join(" ")).unwrap();
    run("non-rigid pose", "frame-000007.pose.txt");
    std::fs::write(&pose7, "1 0 0 0\n0 1 0 0\n0 0 1 0\n").unwrap();
    run("3x4 pose", "frame-000007.pose.txt");
    std::fs::remove_file(&pose7).unwrap();
    run("frame without pose", "frame-000007.pose.txt");
    std::fs::write(&pose7, &saved_pose).unwrap();

    let colour9 = seq.join("frame-000000.color.png");
    let saved_colour = std::fs::read(&colour9).unwrap();
    image::RgbImage::new(WIDTH + 2, HEIGHT)
        .save(&colour9)
        .unwrap();
    run("colour of another size", "frame-000000.color.png");
    std::fs::write(&colour9, saved_colour).unwrap();

    let empty = tmp.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let (ok, err) = try_prepare(&empty, &out, &["--dataset", "7scenes"]);
    assert!(
        !ok && err.contains("empty") && err.contains("no 7-Scenes-style sequence"),
        "empty folder: {err}"
    );
    let short = tmp.path().join("short/seq-01");
    std::fs::create_dir_all(&short).unwrap();
    for f in ["depth.png", "color.png", "pose.txt"] {
        std::fs::copy(
            seq.join(format!("frame-000000.{f}")),
            short.join(format!("frame-000000.{f}")),
        )
        .unwrap();
    }
    let (ok, err) = try_prepare(&short, &out, &["--dataset", "7scenes"]);
    assert!(
        !ok && err.contains("seq-01"),
        "sequence shorter than a fragment: {err}"
    );
    assert!(leftovers(tmp.path()).is_empty());

    // The repaired sequence prepares; an existing output is kept without --force, replaced with it.
    prepare(&seq, &out, &["--dataset", "7scenes", "--min-overlap", "0"]);
    std::fs::write(out.join("marker"), "old").unwrap();
    let (ok, err) = try_prepare(&seq, &out, &["--dataset", "7scenes"]);
    assert!(!ok && err.contains("already exists"), "{err}");
    assert!(out.join("marker").exists());
    prepare(
        &seq,
        &out,
        &["--dataset", "7scenes", "--min-overlap", "0", "--force"],
    );
    assert!(!out.join("marker").exists());
    assert!(out.join("metadata.jsonl").exists());
    assert_eq!(leftovers(tmp.path()), vec!["out".to_string()]);
}

#[test]
fn rgbd_v2_reader_and_prepare() {
    let tmp = TempDir::new("prep-v2");
    write_rgbd_v2(tmp.path(), 3, 50);
    let sequences = matr::data::sequence::find_rgbd_v2_sequences(tmp.path()).unwrap();
    assert_eq!(sequences.len(), 1);
    let seq = &sequences[0];
    assert_eq!((seq.scene.as_str(), seq.frames.len()), ("scene_03", 50));
    assert_eq!(seq.intrinsics.to_array(), K);
    for (i, f) in seq.frames.iter().enumerate() {
        assert_eq!(f.number as usize, i);
        let got = f.camera_to_world.to_matrix();
        // The quaternion was printed with ~16 digits.
        assert!(
            (got - pose(i)).amax() < 1e-9,
            "frame {i}: {got} vs {}",
            pose(i)
        );
    }
    let out = tmp.path().join("out");
    prepare(tmp.path(), &out, &["--dataset", "rgbdv2"]);
    let records = read_jsonl(&out.join("metadata.jsonl"));
    assert!(!records.is_empty());
    for r in &records {
        assert_eq!(r["scene"], "scene_03");
        assert!(r["overlap"].as_f64().unwrap() >= 0.3);
        let expected: Matrix4<f64> = pose(r["image_frame"].as_u64().unwrap() as usize)
            .try_inverse()
            .unwrap()
            * pose(r["fragment_first_frame"].as_u64().unwrap() as usize);
        assert!((mat4(&rows(&r["cloud_to_image"])) - expected).amax() < 1e-9);
    }
    let train = std::fs::read_to_string(out.join("splits/train.txt")).unwrap();
    assert_eq!(
        train.lines().count(),
        records.len(),
        "scene 3 is a training scene"
    );

    // Pose file too short for the frames: an error naming it.
    let pose_file = tmp.path().join("pc/03.pose");
    let text = std::fs::read_to_string(&pose_file).unwrap();
    std::fs::write(
        &pose_file,
        text.lines().take(10).collect::<Vec<_>>().join("\n"),
    )
    .unwrap();
    let err = matr::data::sequence::find_rgbd_v2_sequences(tmp.path())
        .unwrap_err()
        .to_string();
    assert!(err.contains("03.pose"), "{err}");
}

/// The real 650-frame excerpt at the paper's protocol (26 images × 26 fragments): a handful of
/// pairs checked against a brute-force overlap on a pixel subsample.
#[test]
fn real_sequence_overlaps_match_brute_force() {
    let Some(seq) = shared_data::redkitchen_seq01() else {
        return;
    };
    let tmp = TempDir::new("prep-real");
    let out = tmp.path().join("out");
    prepare(&seq, &out, &["--dataset", "7scenes"]);
    let records = read_jsonl(&out.join("metadata.jsonl"));
    assert!(records.len() >= 20, "only {} pairs", records.len());
    let mut picked: Vec<&Value> = records.iter().collect();
    picked.sort_by(|a, b| {
        a["overlap"]
            .as_f64()
            .unwrap()
            .total_cmp(&b["overlap"].as_f64().unwrap())
    });
    let n = picked.len();
    let picked = [picked[0], picked[n / 3], picked[2 * n / 3], picked[n - 1]];
    for r in picked {
        let (w, h, mm) = read_depth_mm(&out.join(r["depth"].as_str().unwrap()));
        let k: Vec<f64> = r["intrinsics"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        let all = back_project_brute(w, h, &mm, [k[0], k[1], k[2], k[3]]);
        // Every 11th valid pixel: ~25k samples, standard error of the estimate < 0.004.
        let sample: Vec<[f64; 3]> = all.iter().step_by(11).map(|x| x.2).collect();
        let cloud = read_cloud(&out.join(r["cloud"].as_str().unwrap()));
        let to_fragment = mat4(&rows(&r["cloud_to_image"])).try_inverse().unwrap();
        let brute = SlabSearch::new(&cloud).overlap(&sample, &to_fragment, 0.0375);
        let overlap = r["overlap"].as_f64().unwrap();
        // The shortcut- and cell-grid-based count equals the plain per-pixel tree test on all pixels.
        let depth =
            matr::geometry::DepthImage::read_png(&out.join(r["depth"].as_str().unwrap())).unwrap();
        let intrinsics = matr::geometry::Intrinsics::from_array([k[0], k[1], k[2], k[3]]).unwrap();
        let image = matr::data::prepare::ImagePoints::from_depth(&depth, &intrinsics);
        let pixels = &image.points;
        let image_to_fragment = matr::geometry::Rigid::from_rows(&rows(&r["cloud_to_image"]))
            .unwrap()
            .inverse();
        let index = matr::data::prepare::FragmentIndex::new(&cloud).unwrap();
        let tree_hits = matr::geometry::PointIndex::new(&cloud)
            .unwrap()
            .count_within(&image_to_fragment.apply_points(pixels), 0.0375)
            .unwrap();
        let exact = matr::data::prepare::overlap(&image, &image_to_fragment, &index).unwrap();
        assert_eq!(exact, tree_hits as f64 / pixels.len() as f64, "{}", r["id"]);
        assert_eq!(exact, overlap, "{}", r["id"]);
        // Sampling error of a regular 1-in-11 subsample; 0.02 is 5 standard errors.
        assert!(
            (brute - overlap).abs() < 0.02,
            "{}: overlap {overlap} vs brute force {brute}",
            r["id"]
        );
    }
}

/// The library checks the threshold too (the CLI does first, naming the flag), as an option
/// error rather than one about a file, and before anything is written.
#[test]
fn prepare_rejects_an_overlap_threshold_outside_0_1() {
    use matr::data::prepare::{prepare, DatasetKind, PrepareOptions};
    let tmp = TempDir::new("prep-option");
    let seq = write_seven_scenes(tmp.path(), "room", "seq-01", 25);
    let sequences = matr::data::sequence::find_seven_scenes_sequences(&seq).unwrap();
    let out = tmp.path().join("out");
    for min_overlap in [-0.1, 1.5, f64::NAN] {
        let options = PrepareOptions {
            dataset: DatasetKind::SevenScenes,
            image_stride: None,
            min_overlap,
            rescale_colour: false,
            force: false,
        };
        let err = prepare(&sequences, &out, &options).unwrap_err();
        assert!(
            matches!(
                err,
                matr::data::DataError::InvalidOption {
                    name: "min_overlap",
                    ..
                }
            ),
            "{min_overlap}: {err:?}"
        );
        assert!(
            leftovers(tmp.path()).is_empty(),
            "{min_overlap}: output left behind"
        );
    }
}

/// The figure in a "label check passed: median depth disagreement X mm" line, in mm.
fn passed_figure(stderr: &str, sequence: &str) -> f64 {
    let key = format!("{sequence}: label check passed: median depth disagreement ");
    let at = stderr
        .find(&key)
        .unwrap_or_else(|| panic!("no label check line: {stderr}"));
    let rest = &stderr[at + key.len()..];
    rest.split_whitespace().next().unwrap().parse().unwrap()
}

/// The label check: a correct synthetic sequence passes (its figure printed), generated scenes
/// are held to 5 mm, and inverted poses or a wrong depth scale are refused in one line naming
/// the sequence and the figure, leaving no output.
#[test]
fn label_check_passes_correct_labels_and_refuses_wrong_ones() {
    let tmp = TempDir::new("prep-labels");
    let seq = write_seven_scenes(tmp.path(), "room", "seq-01", 30);
    let out = tmp.path().join("out");
    let (ok, err) = try_prepare(&seq, &out, &["--dataset", "7scenes", "--image-stride", "5"]);
    assert!(ok, "{err}");
    let figure = passed_figure(&err, "room/seq-01");
    assert!(figure < 2.0, "{figure} mm on exact renders");
    assert!(err.contains("(bar 20 mm)"), "{err}");

    let refused = |root: &Path, extra: &[&str], sequence: &str, what: &str| {
        let out = tmp.path().join("refused");
        let (ok, err) = try_prepare(root, &out, extra);
        let last = err.trim().lines().last().unwrap_or_default().to_string();
        assert!(!ok, "{what}: prepared: {err}");
        assert!(
            last.starts_with("matr: ")
                && last.contains(&format!("label check failed for {sequence}")),
            "{what}: {last}"
        );
        assert!(
            last.contains("mm (bar 20 mm)") || last.contains("fewer than half"),
            "{what}: no figure in {last}"
        );
        assert!(!out.exists(), "{what}: output left");
        assert!(leftovers(tmp.path()).iter().all(|n| n == "out"), "{what}");
    };
    // Inverted poses (world-to-camera files read as camera-to-world).
    let inverted = tmp.path().join("inv/room/seq-01");
    std::fs::create_dir_all(&inverted).unwrap();
    for entry in std::fs::read_dir(&seq).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        if let Some(digits) = name.strip_suffix(".pose.txt") {
            let i: usize = digits.trim_start_matches("frame-").parse().unwrap();
            write_pose(&inverted.join(&name), &pose(i).try_inverse().unwrap());
        } else {
            std::fs::copy(&path, inverted.join(&name)).unwrap();
        }
    }
    std::fs::copy(
        tmp.path().join("room/camera-intrinsics.txt"),
        tmp.path().join("inv/room/camera-intrinsics.txt"),
    )
    .unwrap();
    refused(
        &inverted,
        &["--dataset", "7scenes", "--image-stride", "5"],
        "room/seq-01",
        "inverted poses",
    );
    // A depth scale off by 2 (millimetres read as 500 per metre) on a capture of one's own that
    // walks 1.5 cm a frame: the scale shows in the fused fragment only through the camera's
    // translation (the slow drift of `pose` hides it below 5 mm).
    let walk = tmp.path().join("walk");
    std::fs::create_dir_all(walk.join("images")).unwrap();
    std::fs::create_dir_all(walk.join("depth")).unwrap();
    let mut poses = String::new();
    for i in 0..30 {
        let mut m = pose(i);
        m[(2, 3)] = -0.4 - 0.015 * i as f64;
        let (mm, rgb) = render_with(&m, WIDTH, HEIGHT, K);
        write_rgb(
            &walk.join(format!("images/{i:03}.png")),
            &rgb,
            WIDTH,
            HEIGHT,
        );
        write_depth(&walk.join(format!("depth/{i:03}.png")), &mm, WIDTH, HEIGHT);
        let row: Vec<String> = m.transpose().iter().map(|v| format!("{v:.17e}")).collect();
        poses.push_str(&format!("{}\n", row.join(" ")));
    }
    std::fs::write(walk.join("poses.txt"), poses).unwrap();
    let common = [
        "--dataset",
        "poses",
        "--intrinsics",
        "150,150,80,60",
        "--image-stride",
        "5",
    ];
    let (ok, err) = try_prepare(&walk, &tmp.path().join("walk-out"), &common);
    assert!(ok, "{err}");
    assert!(passed_figure(&err, "walk/walk") < 2.0, "{err}");
    let mut wrong = common.to_vec();
    wrong.extend(["--depth-scale", "500"]);
    refused(&walk, &wrong, "walk/walk", "depth scale off by 2");

    // `matr synth --no-noise` output is held to the generated bar; with its Kinect-like noise
    // (about 9 mm of disagreement by itself), to the real one.
    for (noise, bar) in [(false, "(bar 5 mm)"), (true, "(bar 20 mm)")] {
        let synth = tmp.path().join(format!("synth-{noise}"));
        let mut args = vec![
            "synth",
            "--out",
            synth.to_str().unwrap(),
            "--frames",
            "30",
            "--width",
            "160",
            "--height",
            "120",
            "--scene",
            "gen",
        ];
        if !noise {
            args.push("--no-noise");
        }
        let (ok, _, err) = matr(&args);
        assert!(ok, "{err}");
        let (ok, err) = try_prepare(
            &synth.join("gen"),
            &tmp.path().join(format!("synth-{noise}-out")),
            &[
                "--dataset",
                "7scenes",
                "--no-rescale",
                "--image-stride",
                "5",
            ],
        );
        assert!(ok, "{err}");
        assert!(err.contains(bar), "noise {noise}: {err}");
    }
}

#[test]
fn hidden_folders_are_not_scenes() {
    // An interrupted `matr synth` leaves `.<scene>.partial-<pid>`: not data.
    let tmp = TempDir::new("prep-hidden");
    write_seven_scenes(tmp.path(), "room", "seq-01", 30);
    write_seven_scenes(tmp.path(), ".room2.partial-7", "seq-01", 30);
    let out = tmp.path().join("out");
    let (ok, err) = try_prepare(
        tmp.path(),
        &out,
        &["--dataset", "7scenes", "--image-stride", "5"],
    );
    assert!(ok, "{err}");
    let records = read_jsonl(&out.join("metadata.jsonl"));
    assert!(!records.is_empty());
    assert!(records.iter().all(|r| r["scene"] == "room"), "{records:?}");
}
