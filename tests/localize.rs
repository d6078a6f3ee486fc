//! `matr map`, `matr localize` and `matr eval-localize` end to end on a generated room mapped from
//! one camera path and localised from another (`matr synth --sequences 2`, 160×120), with the
//! tiny-preset weights of the parity fixtures. The tiny model is untrained, so these tests check
//! the mechanism, not the accuracy: the map's contents, crop selection by the prior's frustum,
//! the JSON and the picture, the metrics' table, and bad input (one line, non-zero exit, nothing
//! written). The pose composition is checked exactly in `src/map/localize.rs`'s unit tests, with
//! an exact registration.

use matr::map::file::read_map;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

#[path = "data_support/mod.rs"]
mod data_support;
use data_support::TempDir;

const W: u32 = 160;
const H: u32 = 120;

/// The generated room and its map from `seq-01`, shared by the tests (built once).
struct Room {
    _dir: TempDir,
    root: PathBuf,
    map: PathBuf,
    intrinsics: String,
}

fn matr(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_matr"))
        .args(args)
        .output()
        .unwrap()
}

fn ok(out: &Output) -> String {
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(out.status.success(), "{err}");
    err
}

fn room() -> &'static Room {
    static ROOM: OnceLock<Room> = OnceLock::new();
    ROOM.get_or_init(|| {
        let dir = TempDir::new("localize");
        let root = dir.path().join("synth");
        let (w, h) = (W.to_string(), H.to_string());
        ok(&matr(&[
            "synth",
            "--out",
            root.to_str().unwrap(),
            "--frames",
            "30",
            "--sequences",
            "2",
            "--width",
            &w,
            "--height",
            &h,
            "--seed",
            "5",
        ]));
        let map = dir.path().join("room.map");
        let seq1 = root.join("synth-5/seq-01");
        let err = ok(&matr(&[
            "map",
            "--data",
            seq1.to_str().unwrap(),
            "--out",
            map.to_str().unwrap(),
            "--no-rescale",
        ]));
        assert!(err.contains("mapped") && err.contains("30 frames"), "{err}");
        let k = std::fs::read_to_string(root.join("synth-5/camera-intrinsics.txt")).unwrap();
        let v: Vec<f64> = k.split_whitespace().map(|t| t.parse().unwrap()).collect();
        let intrinsics = format!("{},{},{},{}", v[0], v[4], v[2], v[5]);
        Room {
            root,
            map,
            intrinsics,
            _dir: dir,
        }
    })
}

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/model")
}

fn frame(seq: &str, n: u32, kind: &str) -> PathBuf {
    room()
        .root
        .join(format!("synth-5/{seq}/frame-{n:06}.{kind}"))
}

/// `matr localize` of seq-02's frame `n` with the tiny weights, `extra` flags added (or
/// replacing the defaults).
fn localize(n: u32, extra: &[&str]) -> Output {
    let r = room();
    let weights = fixtures().join("tiny/weights.npz");
    let preset = fixtures().join("tiny.json");
    let defaults = [
        ("--map", r.map.display().to_string()),
        (
            "--image",
            frame("seq-02", n, "color.png").display().to_string(),
        ),
        (
            "--depth",
            frame("seq-02", n, "depth.png").display().to_string(),
        ),
        ("--intrinsics", r.intrinsics.clone()),
        ("--weights", weights.display().to_string()),
        ("--preset", preset.display().to_string()),
        ("--min-inliers", "4".to_string()),
    ];
    let mut args = vec!["localize".to_string()];
    // A flag in `extra` replaces its default.
    for (flag, value) in defaults {
        if !extra.contains(&flag) {
            args.extend([flag.to_string(), value]);
        }
    }
    args.extend(extra.iter().map(|s| s.to_string()));
    let refs: Vec<&str> = args.iter().map(|s| s.as_str()).collect();
    matr(&refs)
}

/// Bad input: exit 1, one line on stderr containing `want`, and none of `outputs` written.
fn refused(out: &Output, want: &str, outputs: &[&Path]) {
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert!(err.contains(want), "expected {want:?} in: {err}");
    assert!(out.stdout.is_empty());
    for p in outputs {
        assert!(!p.exists(), "{} written", p.display());
    }
}

#[test]
fn the_map_holds_every_frame_in_world_coordinates_with_crops_and_a_coloured_ply() {
    let r = room();
    let map = read_map(&r.map).unwrap();
    assert_eq!(map.frames.len(), 30);
    assert!(map.frames.iter().all(|f| f.sequence == "seq-01"));
    assert_eq!(map.points.len(), map.colours.len());
    assert!(map.points.len() > 10_000, "{}", map.points.len());
    assert!(!map.crops.is_empty());
    for crop in &map.crops {
        assert!(crop.points.len() >= matr::map::MIN_CROP_POINTS);
        let seen: u32 = crop.cameras.iter().map(|c| c.1).sum();
        assert_eq!(seen as usize, crop.points.len());
        // The local frame is a contributing camera's.
        assert!(map
            .frames
            .iter()
            .any(|f| f.camera_to_world == crop.crop_to_world));
    }
    // Every mapped point is within the room's walls as frame 0 sees them: the truth's depth at
    // frame 0's pixels back-projects onto map points (fusion in world coordinates).
    let depth = matr::geometry::DepthImage::read_png(&frame("seq-01", 0, "depth.png")).unwrap();
    let k: Vec<f64> = r
        .intrinsics
        .split(',')
        .map(|v| v.parse().unwrap())
        .collect();
    let k = matr::geometry::Intrinsics::new(k[0], k[1], k[2], k[3]).unwrap();
    let pose = matr::data::sequence::read_pose_txt(&frame("seq-01", 0, "pose.txt")).unwrap();
    let index = matr::geometry::PointIndex::new(&map.points).unwrap();
    let (row, col) = (H as usize / 2, W as usize / 2);
    let mm = depth.get(row, col);
    let c = k.unproject(row as f64, col as f64, mm as f64 / 1000.0);
    let world = pose.apply(&c);
    let near = index.nearest(&world.map(|v| v as f32)).unwrap();
    assert!(near.dist2.sqrt() < 0.03, "{}", near.dist2.sqrt());
    let ply = matr::geometry::read_cloud(&r.map.with_extension("ply")).unwrap();
    assert_eq!(ply, map.points);
}

#[test]
fn with_a_prior_the_frustum_crops_are_registered_and_the_pose_and_picture_written() {
    let r = room();
    let dir = TempDir::new("localize-prior");
    let (out, viz) = (dir.path().join("pose.json"), dir.path().join("viz.png"));
    let prior = frame("seq-02", 12, "pose.txt");
    let run = localize(
        12,
        &[
            "--prior",
            prior.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--viz",
            viz.to_str().unwrap(),
            "--top",
            "2",
        ],
    );
    let err = ok(&run);
    let stdout = String::from_utf8(run.stdout).unwrap();
    assert_eq!(std::fs::read_to_string(&out).unwrap(), stdout);
    let json: Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(json["mode"], "prior", "{err}");
    let keys: Vec<&str> = json
        .as_object()
        .unwrap()
        .keys()
        .map(|k| k.as_str())
        .collect();
    for key in [
        "pose",
        "transform",
        "crop",
        "crop_centre",
        "inliers",
        "correspondences",
        "mode",
        "candidates",
        "attempts",
        "timings",
    ] {
        assert!(keys.contains(&key), "{key} missing: {stdout}");
    }
    // The candidates are exactly the crops whose points the prior's frustum holds (10 % or
    // more), checked here by brute force, and at most two were registered.
    let map = read_map(&r.map).unwrap();
    let pose = matr::data::sequence::read_pose_txt(&prior).unwrap();
    let k: Vec<f64> = r
        .intrinsics
        .split(',')
        .map(|v| v.parse().unwrap())
        .collect();
    let to_camera = pose.inverse();
    let expected: Vec<usize> = (0..map.crops.len())
        .filter(|&i| {
            let c = &map.crops[i];
            let d = (nalgebra::Vector3::from(c.centre) - pose.translation).norm();
            let inside = c
                .points
                .iter()
                .filter(|&&p| {
                    let x = to_camera.apply(&map.points[p as usize].map(f64::from));
                    let (col, row) = (k[0] * x[0] / x[2] + k[2], k[1] * x[1] / x[2] + k[3]);
                    x[2] >= 0.1
                        && x[2] <= 6.0
                        && (-0.5..W as f64 - 0.5).contains(&col)
                        && (-0.5..H as f64 - 0.5).contains(&row)
                })
                .count();
            d <= 3.0 && inside as f64 >= 0.1 * c.points.len() as f64
        })
        .collect();
    let mut got: Vec<usize> = json["candidates"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["crop"].as_u64().unwrap() as usize)
        .collect();
    got.sort();
    assert!(!expected.is_empty());
    assert_eq!(got, expected);
    let attempts = json["attempts"].as_array().unwrap();
    assert_eq!(attempts.len(), expected.len().min(2));
    let crop = json["crop"].as_u64().unwrap();
    assert!(attempts.iter().any(|a| a["crop"].as_u64() == Some(crop)));
    // pose and transform are inverses, and rigid.
    let m = |v: &Value| -> [[f64; 4]; 4] {
        let rows: Vec<Vec<f64>> = serde_json::from_value(v.clone()).unwrap();
        std::array::from_fn(|i| std::array::from_fn(|j| rows[i][j]))
    };
    let p = matr::geometry::Rigid::from_rows(&m(&json["pose"])).unwrap();
    let t = matr::geometry::Rigid::from_rows(&m(&json["transform"])).unwrap();
    assert!((p.compose(&t).to_matrix() - nalgebra::Matrix4::identity()).amax() < 1e-9);
    let picture = image::open(&viz).unwrap();
    assert_eq!((picture.width(), picture.height()), (2 * W, H));
}

#[test]
fn a_prior_pointing_away_is_an_error_not_a_wrong_pose() {
    let dir = TempDir::new("localize-away");
    let (out, viz) = (dir.path().join("pose.json"), dir.path().join("viz.png"));
    // Seq-02's frame 12 pose moved 30 m away along its own viewing direction's opposite.
    let pose = matr::data::sequence::read_pose_txt(&frame("seq-02", 12, "pose.txt")).unwrap();
    let mut away = pose;
    away.translation -= pose.rotation.column(2) * 30.0;
    let rows = away.to_rows();
    let text: String = rows
        .iter()
        .map(|r| format!("{} {} {} {}\n", r[0], r[1], r[2], r[3]))
        .collect();
    let prior = dir.path().join("away.txt");
    std::fs::write(&prior, text).unwrap();
    let run = localize(
        12,
        &[
            "--prior",
            prior.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--viz",
            viz.to_str().unwrap(),
        ],
    );
    refused(&run, "no crop overlaps the prior's frustum", &[&out, &viz]);
}

#[test]
fn bad_maps_priors_and_images_are_one_line_errors_with_nothing_written() {
    let r = room();
    let dir = TempDir::new("localize-bad");
    let (out, viz) = (dir.path().join("pose.json"), dir.path().join("viz.png"));
    let outputs = [
        "--out",
        out.to_str().unwrap(),
        "--viz",
        viz.to_str().unwrap(),
    ];
    let bytes = std::fs::read(&r.map).unwrap();
    let truncated = dir.path().join("truncated.map");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    let mut other = bytes.clone();
    other[8..12].copy_from_slice(&7u32.to_le_bytes());
    let other_version = dir.path().join("v7.map");
    std::fs::write(&other_version, &other).unwrap();
    for (map, want) in [
        (&truncated, "truncated"),
        (&other_version, "format version 7"),
    ] {
        let mut flags = vec!["--map", map.to_str().unwrap()];
        flags.extend(outputs);
        refused(&localize(3, &flags), want, &[&out, &viz]);
        assert!(
            String::from_utf8_lossy(&localize(3, &flags).stderr).contains(map.to_str().unwrap())
        );
    }
    // A prior that is not a rigid transform (scaled by 2).
    let scaled = dir.path().join("scaled.txt");
    std::fs::write(&scaled, "2 0 0 0\n0 2 0 0\n0 0 2 0\n0 0 0 1\n").unwrap();
    let mut flags = vec!["--prior", scaled.to_str().unwrap()];
    flags.extend(outputs);
    refused(&localize(3, &flags), "scaled.txt", &[&out, &viz]);
    // An image of nothing the map holds: black, without depth, so no crop registers it.
    let black = dir.path().join("black.png");
    image::RgbImage::new(W, H).save(&black).unwrap();
    let empty_depth = dir.path().join("black-depth.png");
    matr::geometry::DepthImage::new(W as usize, H as usize, vec![0; (W * H) as usize])
        .unwrap()
        .write_png(&empty_depth)
        .unwrap();
    let mut flags = vec![
        "--image",
        black.to_str().unwrap(),
        "--depth",
        empty_depth.to_str().unwrap(),
    ];
    flags.extend(outputs);
    refused(
        &localize(3, &flags),
        "no crop registers the image",
        &[&out, &viz],
    );
}

#[test]
fn eval_localize_reports_the_relocalisation_metrics_of_the_other_camera_path() {
    let r = room();
    let dir = TempDir::new("eval-localize");
    let out = dir.path().join("reloc.json");
    let weights = fixtures().join("tiny/weights.npz");
    let preset = fixtures().join("tiny.json");
    let run = matr(&[
        "eval-localize",
        "--map",
        r.map.to_str().unwrap(),
        "--data",
        r.root.to_str().unwrap(),
        "--weights",
        weights.to_str().unwrap(),
        "--preset",
        preset.to_str().unwrap(),
        "--stride",
        "10",
        "--max-images",
        "2",
        "--no-rescale",
        "--min-inliers",
        "4",
        "--out",
        out.to_str().unwrap(),
    ]);
    let err = ok(&run);
    let table = String::from_utf8(run.stdout).unwrap();
    assert!(
        table.contains("median t (cm)") && table.contains("10cm/10°"),
        "{table}"
    );
    assert!(table.lines().any(|l| l.starts_with("synth-5")), "{table}");
    let json: Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    let images = json["images"].as_array().unwrap();
    // seq-01 built the map: only seq-02's frames 0 and 10 are localised.
    let frames: Vec<(String, u64)> = images
        .iter()
        .map(|i| {
            (
                i["sequence"].as_str().unwrap().to_string(),
                i["frame"].as_u64().unwrap(),
            )
        })
        .collect();
    assert_eq!(
        frames,
        vec![("seq-02".to_string(), 0), ("seq-02".to_string(), 10)],
        "{err}"
    );
    let all = &json["all"];
    assert_eq!(all["images"], 2);
    for key in [
        "localised",
        "median_translation_m",
        "median_rotation_deg",
        "within_5cm_5deg",
        "within_10cm_10deg",
    ] {
        assert!(all.get(key).is_some(), "{key}: {all}");
    }
    for i in images {
        assert_eq!(
            i["localised"].as_bool().unwrap(),
            i["translation_error_m"].is_number()
        );
    }
}

/// The shared-feature path (the image side once, each crop's point side once, matched apart)
/// gives exactly what `register_pair` gives on the same image and crop cloud: the same
/// correspondences, pose and verdict features; the ranking's encoder-only point side gives the
/// coarse pairs of `forward_eval`; and a `Localizer` that kept its point sides from an earlier
/// image localises as a fresh one does.
#[test]
fn the_shared_sides_register_exactly_as_register_pair() {
    use matr::eval::register::{capped, register_pair, register_sides};
    use matr::map::localize::{LocalizeOptions, Localizer, Query};
    use matr::model::input::{prepare, prepare_cloud, prepare_encoder_cloud, prepare_image};
    use matr::model::network::{
        coarse_sides, forward_eval, image_side, point_side, FineMap, ModuleTimes,
    };
    use matr::pnp::RansacParams;
    let r = room();
    let model = matr::model::Model::load(
        &fixtures().join("tiny/weights.npz"),
        Some(fixtures().join("tiny.json").to_str().unwrap()),
    )
    .unwrap();
    let map = read_map(&r.map).unwrap();
    let image = image::open(frame("seq-02", 12, "color.png")).unwrap();
    let depth = matr::geometry::DepthImage::read_png(&frame("seq-02", 12, "depth.png")).unwrap();
    let v: Vec<f64> = r
        .intrinsics
        .split(',')
        .map(|t| t.parse().unwrap())
        .collect();
    let k = matr::geometry::Intrinsics::new(v[0], v[1], v[2], v[3]).unwrap();
    let params = RansacParams::default();
    let prepared = prepare_image(&model.preset, &image, Some(&depth), &k).unwrap();
    let side = image_side(
        &model,
        &prepared.grey,
        prepared.depth_mm.as_deref(),
        prepared.intrinsics,
    )
    .unwrap();
    let mut matched = 0;
    for crop in map.crops.iter().take(2) {
        let cloud = map.crop_cloud(crop);
        let direct = register_pair(&model, &image, Some(&depth), &k, &cloud, &params).unwrap();
        let cloud = capped(cloud, model.preset.point.max_points_test, params.seed);
        let graph = prepare_cloud(&cloud, model.limits()).unwrap();
        let points = point_side(&model, graph.clone(), true).unwrap();
        let shared = register_sides(
            &model,
            &prepared,
            &side,
            &points,
            cloud.clone(),
            &k,
            &params,
        )
        .unwrap();
        assert_eq!(shared.correspondences, direct.correspondences);
        assert_eq!(shared.pixels, direct.pixels);
        assert_eq!(shared.outcome, direct.outcome);
        assert_eq!(shared.features, direct.features);
        assert_eq!(shared.cloud, direct.cloud);
        matched += shared.correspondences.len();
        // The ranking's side (no decoder) and forward_eval agree on the coarse pairs.
        let whole = prepare(
            &model.preset,
            &image,
            Some(&depth),
            &k,
            &cloud,
            model.limits(),
        )
        .unwrap();
        let mut tape = autodiff::Tape::inference();
        let eval = forward_eval(&mut tape, &model, &whole.pair(None), FineMap::Patches).unwrap();
        let encoder_graph = prepare_encoder_cloud(&cloud, model.limits()).unwrap();
        assert!(encoder_graph.upsampling.is_empty());
        assert_eq!(encoder_graph.neighbors, graph.neighbors);
        assert_eq!(encoder_graph.subsampling, graph.subsampling);
        let refused = point_side(&model, encoder_graph.clone(), true)
            .err()
            .unwrap();
        assert!(refused.to_string().contains("upsampling"), "{refused}");
        let encoder_only = point_side(&model, encoder_graph, false).unwrap();
        assert!(encoder_only.fine.is_none());
        let mut times = ModuleTimes::default();
        let coarse = coarse_sides(&model, &side, &encoder_only, &mut times).unwrap();
        assert_eq!(coarse, eval.coarse);
    }
    assert!(matched > 0, "no correspondence to compare");
    // Kept point sides change nothing: a second image through the same localizer, then the
    // first again, equals the first through a fresh one.
    let options = LocalizeOptions {
        top: 2,
        rank_points: 10_000,
        min_inliers: 4,
        ransac: params,
    };
    let other = image::open(frame("seq-02", 3, "color.png")).unwrap();
    let other_depth =
        matr::geometry::DepthImage::read_png(&frame("seq-02", 3, "depth.png")).unwrap();
    let query = |image, depth| Query {
        image,
        depth: Some(depth),
        intrinsics: &k,
        prior: None,
    };
    let fresh = Localizer::new(&model, &map, options.clone())
        .unwrap()
        .localize(&query(&image, &depth))
        .unwrap();
    let mut warm = Localizer::new(&model, &map, options).unwrap();
    let _ = warm.localize(&query(&other, &other_depth));
    let again = warm.localize(&query(&image, &depth)).unwrap();
    assert_eq!(again.crop, fresh.crop);
    assert_eq!(again.candidates, fresh.candidates);
    assert_eq!(again.attempts, fresh.attempts);
    assert_eq!(again.camera_to_world, fresh.camera_to_world);
    assert!(fresh.timings.point_sides_built > map.crops.len());
    assert!(again.timings.point_sides_built <= 2, "{:?}", again.timings);
}

/// `matr map --data` reads raw sequences through every reader of `matr prepare`: the same
/// rendered frames (a box room, known poses) as a TUM folder, an own capture (`--dataset poses`)
/// and RGB-D Scenes V2 each map into the world frame of their poses: every map point lies on the
/// room's walls, and every frame is in the map. A reader's flag given to another layout is
/// refused.
#[test]
fn map_reads_tum_own_captures_and_rgbd_scenes_v2() {
    use data_support::{pose, render, write_depth, write_rgb, write_rgbd_v2, write_tum};
    use data_support::{HEIGHT, K, ROOM, WIDTH};
    const FRAMES: usize = 12;
    let dir = TempDir::new("map-readers");
    let tum = write_tum(dir.path(), "desk", FRAMES);
    let own = dir.path().join("capture");
    for sub in ["images", "depth"] {
        std::fs::create_dir_all(own.join(sub)).unwrap();
    }
    let mut poses = String::new();
    for i in 0..FRAMES {
        let (depth, rgb) = render(i);
        write_rgb(&own.join(format!("images/{i:04}.png")), &rgb, WIDTH, HEIGHT);
        write_depth(
            &own.join(format!("depth/{i:04}.png")),
            &depth,
            WIDTH,
            HEIGHT,
        );
        let m = pose(i);
        let row: Vec<String> = m.transpose().iter().map(|v| format!("{v:.17e}")).collect();
        poses.push_str(&(row.join(" ") + "\n"));
    }
    std::fs::write(own.join("poses.txt"), poses).unwrap();
    std::fs::write(
        own.join("K.txt"),
        format!("{} 0 {}\n0 {} {}\n0 0 1\n", K[0], K[2], K[1], K[3]),
    )
    .unwrap();
    let v2 = dir.path().join("rgbdv2");
    write_rgbd_v2(&v2, 1, FRAMES);
    let k = format!("{},{},{},{}", K[0], K[1], K[2], K[3]);
    let cases: [(&str, &Path, Vec<&str>); 3] = [
        ("tum", &tum, vec!["--intrinsics", &k]),
        ("poses", &own, vec![]),
        ("rgbdv2", &v2, vec![]),
    ];
    for (dataset, data, extra) in cases {
        let out = dir.path().join(format!("{dataset}.map"));
        let mut args = vec![
            "map",
            "--dataset",
            dataset,
            "--data",
            data.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ];
        args.extend(&extra);
        let err = ok(&matr(&args));
        assert!(
            err.contains(&format!("{FRAMES} frames")),
            "{dataset}: {err}"
        );
        let map = read_map(&out).unwrap();
        assert_eq!(map.frames.len(), FRAMES, "{dataset}");
        assert!(
            map.points.len() > 1000,
            "{dataset}: {} points",
            map.points.len()
        );
        // A voxel's barycentre lies on its wall, or within a voxel of an edge's two walls.
        let off_wall = |p: &[f32; 3]| {
            (0..3)
                .map(|a| (ROOM[a] - (p[a] as f64).abs()).abs())
                .fold(f64::INFINITY, f64::min)
        };
        let worst = map.points.iter().map(off_wall).fold(0.0, f64::max);
        assert!(worst < 0.025, "{dataset}: a point {worst} m off the walls");
    }
    // --ground-truth is the TUM reader's.
    let out = dir.path().join("bad.map");
    let run = matr(&[
        "map",
        "--data",
        own.to_str().unwrap(),
        "--dataset",
        "poses",
        "--ground-truth",
        "gt.txt",
        "--out",
        out.to_str().unwrap(),
    ]);
    refused(
        &run,
        "--ground-truth applies to --dataset tum only",
        &[&out],
    );
}
