//! `matr register` end to end with the tiny-preset weights of the parity fixtures on a small
//! generated pair (a 128×96 frame of a synth scene, so the image is resized to the preset's
//! 64×48, and a fragment fused from four other frames): the JSON's schema with the verdict, the
//! exit status 3 of an untrusted pose, `--out` equal to stdout, the `--viz` PNG's size; and bad
//! input: one line naming the file, non-zero exit, nothing written. The fixture weights are not
//! trained, so they never register: the trusted path is checked on constructed registrations
//! (exact correspondences through PnP-RANSAC and the verdict's features). `matr demo` is checked
//! by an ignored test (it renders 26 640×480 frames).

use matr::data::prepare::fuse_views;
use matr::geometry::{DepthImage, Intrinsics};
use matr::synth::Scene;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

const W: u32 = 128;
const H: u32 = 96;

struct Pair {
    dir: PathBuf,
    image: PathBuf,
    depth: PathBuf,
    cloud: PathBuf,
}

impl Drop for Pair {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// Frames 0–3 of a synth path fused as the cloud; frame 6 as the image, with its depth.
fn pair(tag: &str) -> Pair {
    let dir = std::env::temp_dir().join(format!("matr-register-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let scene = Scene::generate(5);
    let path = scene.camera_path(7);
    let k = Intrinsics::for_size(W, H).unwrap();
    let views: Vec<(DepthImage, _)> = (0..4)
        .map(|i| (scene.render(&path[i], &k, W, H).1, path[i]))
        .collect();
    let cloud = fuse_views(&views, &k).unwrap();
    let (rgb, depth) = scene.render(&path[6], &k, W, H);
    let p = Pair {
        image: dir.join("image.png"),
        depth: dir.join("depth.png"),
        cloud: dir.join("cloud.npy"),
        dir,
    };
    rgb.save(&p.image).unwrap();
    depth.write_png(&p.depth).unwrap();
    matr::geometry::cloud_io::write_npy(&p.cloud, &cloud).unwrap();
    p
}

fn intrinsics() -> String {
    let k = Intrinsics::for_size(W, H).unwrap();
    format!("{},{},{},{}", k.fx(), k.fy(), k.cx(), k.cy())
}

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/model")
}

/// `matr register` on `p` with the tiny weights; `replace` swaps a flag's value.
fn register(p: &Pair, replace: &[(&str, &str)], extra: &[&str]) -> Output {
    let weights = fixtures().join("tiny/weights.npz");
    let preset = fixtures().join("tiny.json");
    let intr = intrinsics();
    let mut flags: Vec<(&str, String)> = vec![
        ("--image", p.image.display().to_string()),
        ("--cloud", p.cloud.display().to_string()),
        ("--intrinsics", intr),
        ("--weights", weights.display().to_string()),
        ("--preset", preset.display().to_string()),
        ("--depth", p.depth.display().to_string()),
        ("--out", p.dir.join("pose.json").display().to_string()),
        ("--viz", p.dir.join("viz.png").display().to_string()),
    ];
    for (flag, value) in replace {
        let slot = flags.iter_mut().find(|f| f.0 == *flag).unwrap();
        slot.1 = value.to_string();
    }
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_matr"));
    cmd.arg("register");
    for (flag, value) in &flags {
        if !value.is_empty() {
            cmd.arg(flag).arg(value);
        }
    }
    cmd.args(extra).output().unwrap()
}

#[test]
fn register_prints_the_pose_json_and_draws_the_picture() {
    let p = pair("ok");
    let run = register(&p, &[], &["--seed", "3"]);
    let err = String::from_utf8_lossy(&run.stderr);
    // Untrained weights: a pose, if any, is not trusted, which is exit 3 after every output.
    assert_eq!(run.status.code(), Some(3), "{err}");
    assert!(
        err.contains("carries no verdict calibration: judging with the default rule"),
        "{err}"
    );
    assert!(
        err.trim()
            .lines()
            .last()
            .unwrap()
            .starts_with("NOT trusted"),
        "{err}"
    );
    assert!(
        err.contains("resized the image from 128×96 to the preset's 64×48"),
        "{err}"
    );
    let stdout = String::from_utf8(run.stdout).unwrap();
    assert_eq!(stdout.lines().count(), 1, "{stdout}");
    let json: Value = serde_json::from_str(&stdout).unwrap();
    let keys: Vec<&str> = json
        .as_object()
        .unwrap()
        .keys()
        .map(|k| k.as_str())
        .collect();
    let mut want = vec![
        "correspondences",
        "inliers",
        "iterations",
        "mode",
        "seed",
        "threshold",
        "transform",
        "trusted",
        "confidence",
        "reason",
        "verdict_features",
    ];
    want.sort();
    let mut got = keys.clone();
    got.sort();
    assert_eq!(got, want);
    assert_eq!(json["mode"], "lo");
    assert_eq!(json["seed"], 3);
    assert_eq!(json["threshold"], 8.0);
    assert_eq!(json["trusted"], false);
    let confidence = json["confidence"].as_f64().unwrap();
    assert!((0.0..0.5).contains(&confidence), "{json}");
    assert!(!json["reason"].as_str().unwrap().is_empty());
    assert_eq!(
        json["verdict_features"]["inliers"].as_f64().unwrap(),
        json["inliers"].as_f64().unwrap()
    );
    let m = json["correspondences"].as_u64().unwrap();
    assert!(m > 0, "the tiny model matches something: {stdout}");
    assert!(json["inliers"].as_u64().unwrap() <= m);
    match &json["transform"] {
        Value::Null => assert_eq!(json["inliers"], 0),
        Value::Array(rows) => {
            assert_eq!(rows.len(), 4);
            assert!(rows.iter().all(|r| r.as_array().unwrap().len() == 4));
            let last: Vec<f64> = rows[3]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            assert_eq!(last, vec![0.0, 0.0, 0.0, 1.0]);
        }
        other => panic!("transform is {other}"),
    }
    let written = std::fs::read_to_string(p.dir.join("pose.json")).unwrap();
    assert_eq!(written, stdout);
    // Two panels, each the size of the image as given.
    let viz = image::open(p.dir.join("viz.png")).unwrap();
    assert_eq!((viz.width(), viz.height()), (2 * W, H));

    // The reference PnP mode, and no depth (every patch valid): same schema, deterministic.
    let again = register(
        &p,
        &[("--depth", ""), ("--viz", "")],
        &["--pnp", "reference"],
    );
    assert_eq!(again.status.code(), Some(3));
    let json: Value = serde_json::from_slice(&again.stdout).unwrap();
    assert_eq!(json["mode"], "reference");
    let twice = register(
        &p,
        &[("--depth", ""), ("--viz", "")],
        &["--pnp", "reference"],
    );
    assert_eq!(twice.stdout, again.stdout, "same inputs, same bits");
}

/// `run` failed with one stderr line containing `culprit`, and wrote neither output.
fn assert_refused(p: &Pair, run: &Output, culprit: &str) {
    let err = String::from_utf8_lossy(&run.stderr);
    assert_eq!(run.status.code(), Some(1), "{culprit}: {err}");
    assert_eq!(err.trim().lines().count(), 1, "{culprit}: {err}");
    assert!(err.contains(culprit), "{culprit}: {err}");
    for dump in ["ChunkType", "Format error", "{"] {
        assert!(!err.contains(dump), "{culprit}: a debug dump: {err}");
    }
    assert!(run.stdout.is_empty());
    assert!(!p.dir.join("pose.json").exists() && !p.dir.join("viz.png").exists());
}

#[test]
fn bad_input_is_one_line_naming_the_file_and_nothing_written() {
    let p = pair("bad");
    let d = &p.dir;
    let s = |path: &Path| path.display().to_string();

    let missing = d.join("absent.png");
    assert_refused(
        &p,
        &register(&p, &[("--image", &s(&missing))], &[]),
        "absent.png",
    );
    // Decoder errors read as sentences, not as the decoders' debug dumps.
    let corrupt = d.join("corrupt.png");
    std::fs::write(&corrupt, b"\x89PNG\r\n\x1a\nnot really").unwrap();
    let run = register(&p, &[("--image", &s(&corrupt))], &[]);
    assert_refused(&p, &run, "corrupt.png: is not a readable PNG");
    let truncated = d.join("truncated.png");
    let bytes = std::fs::read(&p.image).unwrap();
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    let run = register(&p, &[("--image", &s(&truncated))], &[]);
    assert_refused(&p, &run, "truncated.png: is not a readable");
    assert!(String::from_utf8_lossy(&run.stderr).contains("the file is truncated"));
    let jpeg = d.join("broken.jpg");
    std::fs::write(&jpeg, b"\xff\xd8\xff\xe0 and then nothing").unwrap();
    assert_refused(
        &p,
        &register(&p, &[("--image", &s(&jpeg))], &[]),
        "broken.jpg: is not a readable JPEG",
    );

    let empty = d.join("empty.npy");
    matr::geometry::cloud_io::write_npy(&empty, &[]).unwrap();
    assert_refused(
        &p,
        &register(&p, &[("--cloud", &s(&empty))], &[]),
        "empty.npy",
    );
    let nan = d.join("nan.npy");
    matr::geometry::cloud_io::write_npy(&nan, &[[0.0, 1.0, 2.0], [f32::NAN, 0.0, 1.0]]).unwrap();
    assert_refused(&p, &register(&p, &[("--cloud", &s(&nan))], &[]), "nan.npy");

    assert_refused(
        &p,
        &register(&p, &[("--intrinsics", "100,100,64")], &[]),
        "--intrinsics",
    );

    // Weights of another preset, and weights with a tensor missing.
    assert_refused(
        &p,
        &register(&p, &[("--preset", "cpu")], &[]),
        "weights.npz",
    );
    let mut members = matr::model::npz::read(&fixtures().join("tiny/weights.npz")).unwrap();
    let dropped = members.remove(3).0;
    let partial = d.join("partial.npz");
    matr::model::npz::write(&partial, &members).unwrap();
    let run = register(&p, &[("--weights", &s(&partial))], &[]);
    assert_refused(&p, &run, "partial.npz");
    assert!(String::from_utf8_lossy(&run.stderr).contains(&dropped));

    // Degenerate inputs, refused before the network runs (the tiny preset: a 12×16 coarse grid,
    // so at least 32×24 pixels; point patches of 128 points).
    let save = |name: &str, img: image::GrayImage| {
        let path = d.join(name);
        img.save(&path).unwrap();
        s(&path)
    };
    let pixel = save(
        "pixel.png",
        image::GrayImage::from_pixel(1, 1, image::Luma([90])),
    );
    let run = register(&p, &[("--image", &pixel), ("--depth", "")], &[]);
    assert_refused(
        &p,
        &run,
        "pixel.png: the image is 1×1 pixels, smaller than the 32×24",
    );
    let narrow = save(
        "narrow.png",
        image::GrayImage::from_fn(20, 96, |x, y| image::Luma([(x * 9 + y * 2) as u8])),
    );
    let run = register(&p, &[("--image", &narrow), ("--depth", "")], &[]);
    assert_refused(&p, &run, "narrow.png: the image is 20×96 pixels");
    let flat = save(
        "flat.png",
        image::GrayImage::from_pixel(W, H, image::Luma([128])),
    );
    assert_refused(
        &p,
        &register(&p, &[("--image", &flat), ("--depth", "")], &[]),
        "flat.png: the image has no texture",
    );
    // One grey level of dither: near-constant.
    let dither = save(
        "dither.png",
        image::GrayImage::from_fn(W, H, |x, y| image::Luma([128 + ((x + y) % 2) as u8])),
    );
    assert_refused(
        &p,
        &register(&p, &[("--image", &dither), ("--depth", "")], &[]),
        "dither.png: the image has no texture",
    );
    let write_cloud = |name: &str, points: &[[f32; 3]]| {
        let path = d.join(name);
        matr::geometry::cloud_io::write_npy(&path, points).unwrap();
        s(&path)
    };
    let few: Vec<[f32; 3]> = (0..100)
        .map(|i| [(i % 10) as f32 * 0.1, (i / 10) as f32 * 0.1, 2.0])
        .collect();
    let few = write_cloud("few.npy", &few);
    assert_refused(
        &p,
        &register(&p, &[("--cloud", &few)], &[]),
        "few.npy: the cloud has 100 points, fewer than the 128",
    );
    // A line with jitter well under a millimetre, and one point repeated.
    let line: Vec<[f32; 3]> = (0..300)
        .map(|i| {
            let t = i as f32 * 0.01;
            [t, 0.5 * t + 1e-5 * (i % 3) as f32, 2.0 - 0.2 * t]
        })
        .collect();
    let line = write_cloud("line.npy", &line);
    assert_refused(
        &p,
        &register(&p, &[("--cloud", &line)], &[]),
        "line.npy: the cloud's points all lie on one line",
    );
    let point = write_cloud("point.npy", &[[0.3, 0.2, 1.5]; 300]);
    assert_refused(
        &p,
        &register(&p, &[("--cloud", &point)], &[]),
        "point.npy: the cloud's points all lie at one point",
    );
    let k = Intrinsics::for_size(W, H).unwrap();
    let far = format!("{},{},{},{}", k.fx(), k.fy(), 3.0 * W as f64, k.cy());
    assert_refused(
        &p,
        &register(&p, &[("--intrinsics", &far)], &[]),
        "--intrinsics: the principal point",
    );
    let above = format!("{},{},{},{}", k.fx(), k.fy(), k.cx(), -1.5 * H as f64);
    assert_refused(
        &p,
        &register(&p, &[("--intrinsics", &above)], &[]),
        "more than one image size outside the 128×96 image",
    );
    // A flat wall is a valid cloud (PnP handles planar scenes): it gets as far as a verdict.
    let wall: Vec<[f32; 3]> = (0..400)
        .map(|i| {
            [
                (i % 20) as f32 * 0.05 - 0.5,
                (i / 20) as f32 * 0.05 - 0.5,
                2.0,
            ]
        })
        .collect();
    let wall = write_cloud("wall.npy", &wall);
    let run = register(&p, &[("--cloud", &wall), ("--out", ""), ("--viz", "")], &[]);
    assert!(
        matches!(run.status.code(), Some(0 | 3)),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );

    let small = d.join("small-depth.png");
    DepthImage::new(64, 48, vec![1000; 64 * 48])
        .unwrap()
        .write_png(&small)
        .unwrap();
    assert_refused(
        &p,
        &register(&p, &[("--depth", &s(&small))], &[]),
        "small-depth.png",
    );
}

/// `matr demo` end to end (about 15 s on the shared 2 cores, half of it rendering: ignored by default;
/// `cargo test --release --test register -- --ignored`).
#[test]
#[ignore]
fn demo_writes_its_picture_and_reports() {
    let dir = std::env::temp_dir().join(format!("matr-demo-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("demo.png");
    let run = Command::new(env!("CARGO_BIN_EXE_matr"))
        .args(["demo", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "{err}");
    let json: Value = serde_json::from_slice(&run.stdout).unwrap();
    assert!(json["overlap"].as_f64().unwrap() > 0.5, "{json}");
    assert!(err.contains("RRE") && err.contains("registered"), "{err}");
    let png = image::open(&out).unwrap();
    assert_eq!((png.width(), png.height()), (1280, 480));
    let _ = std::fs::remove_dir_all(&dir);
}

/// `register_pair` runs PnP where `matr eval` does: its pixels and pose are those of
/// `evaluate_prepared` on the same prepared pair (the image as given is twice the preset's size,
/// so a PnP at the network's size would give other pixels and another threshold).
#[test]
fn register_pair_agrees_with_evaluation() {
    use matr::eval::{evaluate_prepared, register::register_pair};
    use matr::model::Model;
    use matr::pnp::RansacParams;
    let p = pair("agree");
    let image = image::open(&p.image).unwrap();
    let depth = DepthImage::read_png(&p.depth).unwrap();
    let cloud = matr::geometry::read_cloud(&p.cloud).unwrap();
    let k = Intrinsics::for_size(W, H).unwrap();
    let model = Model::load(
        &fixtures().join("tiny/weights.npz"),
        Some(fixtures().join("tiny.json").to_str().unwrap()),
    )
    .unwrap();
    let path = Scene::generate(5).camera_path(7);
    let truth = path[6].inverse().compose(&path[0]);
    let params = RansacParams {
        seed: 3,
        ..RansacParams::default()
    };
    let r = register_pair(&model, &image, Some(&depth), &k, &cloud, &params).unwrap();
    let e = evaluate_prepared(&model, &r.prepared, &k, &truth, &params).unwrap();
    assert!(!r.pixels.is_empty());
    assert_eq!(r.pixels, e.pixels);
    assert_eq!(r.outcome, e.pnp);
    assert!(r.prepared.image.resized.is_some());
}

/// The verdict on constructed registrations: exact correspondences of a wall seen head-on
/// through PnP-RANSAC, their features measured as `matr register` measures them. Spread over
/// the image, the default rule trusts them; crowded into one corner it does not, and says why.
/// (The fixture weights are untrained, so this is where the trusted path is tested.)
#[test]
fn the_verdict_trusts_spread_inliers_and_not_a_corner() {
    use matr::eval::verdict::{VerdictFeatures, VerdictRule};
    use matr::model::input::prepare;
    use matr::model::network::Correspondence;
    use matr::model::preset::Preset;
    use matr::pnp::{solve_pnp_ransac, RansacParams};
    let p = pair("verdict");
    let image = image::open(&p.image).unwrap();
    let preset = Preset::load(fixtures().join("tiny.json").to_str().unwrap()).unwrap();
    let k = Intrinsics::for_size(W, H).unwrap();
    // The camera frame is the cloud's (the pose is the identity); the wall is 2 m away.
    let judge = |rows: std::ops::Range<u32>, cols: std::ops::Range<u32>| {
        let mut pixels = Vec::new();
        let mut correspondences = Vec::new();
        for row in rows.clone().step_by(4) {
            for col in cols.clone().step_by(4) {
                let q = k.unproject(row as f64, col as f64, 2.0 + 0.001 * (col % 7) as f64);
                pixels.push([row as f64, col as f64]);
                correspondences.push(Correspondence {
                    pixel: [row, col],
                    point: correspondences.len() as u32,
                    pixel_point: [0.0; 3],
                    cloud_point: q.map(|v| v as f32),
                    score: 0.9,
                });
            }
        }
        let cloud: Vec<[f32; 3]> = correspondences.iter().map(|c| c.cloud_point).collect();
        let points: Vec<nalgebra::Vector3<f64>> = cloud
            .iter()
            .map(|c| nalgebra::Vector3::from(c.map(f64::from)))
            .collect();
        let outcome = solve_pnp_ransac(&points, &pixels, &k, &RansacParams::default()).unwrap();
        assert_eq!(
            outcome.inlier_count(),
            pixels.len(),
            "exact correspondences"
        );
        let limits = preset.default_neighbor_limits.clone();
        let prepared = prepare(&preset, &image, None, &k, &cloud, &limits).unwrap();
        let f = VerdictFeatures::measure(
            &preset,
            &prepared,
            &k,
            &correspondences,
            &pixels,
            &[],
            &outcome,
        );
        (f, VerdictRule::default().judge(&f, true))
    };
    let (f, spread) = judge(0..H, 0..W);
    assert!(spread.trusted, "{f:?} {spread:?}");
    assert!(f.hull_fraction > 0.8 && f.residual_px < 1e-3, "{f:?}");
    assert_eq!((f.inliers, f.inlier_fraction), (768.0, 1.0));
    let (f, corner) = judge(0..24, 0..32);
    assert!(!corner.trusted && corner.confidence == 0.0, "{f:?}");
    assert!(
        corner
            .reason
            .as_deref()
            .unwrap()
            .contains("one corner of the image"),
        "{corner:?}"
    );
}
