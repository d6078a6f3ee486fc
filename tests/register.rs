//! `matr register` end to end with the tiny-preset weights of the parity fixtures on a small
//! generated pair (a 128×96 frame of a synth scene, so the image is resized to the preset's
//! 64×48, and a fragment fused from four other frames): the JSON's schema, `--out` equal to
//! stdout, the `--viz` PNG's size; and bad input: one line naming the file, non-zero exit,
//! nothing written. `matr demo` is checked by an ignored test (it renders 26 640×480 frames).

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
    assert!(run.status.success(), "{err}");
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
    ];
    want.sort();
    let mut got = keys.clone();
    got.sort();
    assert_eq!(got, want);
    assert_eq!(json["mode"], "lo");
    assert_eq!(json["seed"], 3);
    assert_eq!(json["threshold"], 8.0);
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
    assert!(again.status.success());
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
    assert!(!run.status.success(), "{culprit}: succeeded");
    assert_eq!(err.trim().lines().count(), 1, "{culprit}: {err}");
    assert!(err.contains(culprit), "{culprit}: {err}");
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
    let corrupt = d.join("corrupt.png");
    std::fs::write(&corrupt, b"\x89PNG\r\n\x1a\nnot really").unwrap();
    assert_refused(
        &p,
        &register(&p, &[("--image", &s(&corrupt))], &[]),
        "corrupt.png",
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
    assert!(r.prepared.resized.is_some());
}
