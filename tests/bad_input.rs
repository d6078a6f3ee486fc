//! Bad input to every command (issue 10): a missing or corrupt file, an empty cloud, a cloud with
//! NaNs, intrinsics that do not parse, weights of another preset or with a missing tensor, a
//! truncated checkpoint, a prepared folder with a missing file, a depth of another size than its
//! image, degenerate images and clouds, and arguments the parser rejects. Each gets ONE line `matr: …` naming the file or flag,
//! a non-zero exit, and leaves nothing behind (no output file, an untouched run folder).
//! `prepare`, `pnp` and `synth` have their own such tests (tests/prepare.rs, tests/tum.rs,
//! tests/pnp_cli.rs, tests/synth.rs); this file covers the parser, `info`, `features`, `train`.

mod data_support;

use data_support::{files_under, write_seven_scenes, TempDir};
use matr::model::npz;
use std::path::{Path, PathBuf};
use std::process::Command;

/// Runs matr; returns (exit code, stdout, stderr).
fn run(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_matr"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Asserts that `args` fail with `code` and one stderr line `matr: …` holding every one of
/// `names`; returns the line.
#[track_caller]
fn fails(args: &[&str], code: i32, names: &[&str]) -> String {
    let (status, stdout, stderr) = run(args);
    let lines: Vec<&str> = stderr.lines().collect();
    assert_eq!(
        status, code,
        "matr {args:?}: exit {status}, stderr {stderr:?}"
    );
    assert!(stdout.is_empty(), "matr {args:?}: stdout {stdout:?}");
    assert_eq!(lines.len(), 1, "matr {args:?}: not one line: {stderr:?}");
    let line = lines[0];
    assert!(line.starts_with("matr: "), "{line}");
    for name in names {
        assert!(
            line.contains(name),
            "matr {args:?}: {line:?} does not name {name}"
        );
    }
    line.to_string()
}

/// Like [`fails`] with exit 1, for runs whose stderr may hold progress lines before the error:
/// the error is the last line and the only one starting `matr: `.
#[track_caller]
fn fails_after_progress(args: &[&str], names: &[&str]) -> String {
    let (status, _, stderr) = run(args);
    assert_eq!(status, 1, "matr {args:?}: exit {status}, stderr {stderr:?}");
    let errors: Vec<&str> = stderr.lines().filter(|l| l.starts_with("matr: ")).collect();
    assert_eq!(errors.len(), 1, "{stderr:?}");
    assert_eq!(Some(errors[0]), stderr.lines().last(), "{stderr:?}");
    for name in names {
        assert!(
            errors[0].contains(name),
            "{:?} does not name {name}",
            errors[0]
        );
    }
    errors[0].to_string()
}

fn as_strs(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

fn fixture(path: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(path)
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A copy of `from` cut to half its length.
fn truncated_copy(from: &Path, to: &Path) {
    let bytes = std::fs::read(from).unwrap();
    std::fs::write(to, &bytes[..bytes.len() / 2]).unwrap();
}

/// A copy of the archive `from` without the member `name`.
fn copy_without(from: &Path, to: &Path, name: &str) {
    let members: Vec<_> = npz::read(from)
        .unwrap()
        .into_iter()
        .filter(|(n, _)| n != name)
        .collect();
    npz::write(to, &members).unwrap();
}

/// A `.npy` of float32 (N, 3) points written by hand (the library's writer is not the subject).
fn write_npy(path: &Path, points: &[[f32; 3]]) {
    let mut header = format!(
        "{{'descr': '<f4', 'fortran_order': False, 'shape': ({}, 3), }}",
        points.len()
    );
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
    bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
    bytes.extend_from_slice(header.as_bytes());
    for p in points {
        for c in p {
            bytes.extend_from_slice(&c.to_le_bytes());
        }
    }
    std::fs::write(path, bytes).unwrap();
}

#[test]
fn parser_errors_are_one_line_with_status_2() {
    let line = fails(&["train", "--bogus"], 2, &["--bogus"]);
    assert_eq!(line, "matr: unexpected argument '--bogus' found");
    // A missing argument's names follow clap's first line: they are kept on the one line.
    fails(&["info", "--weights"], 2, &["--weights"]);
    fails(
        &["pnp", "--intrinsics", "1,1,1,1"],
        2,
        &["--correspondences"],
    );
    fails(&["train", "--epochs", "two"], 2, &["--epochs", "two"]);
    fails(&["frobnicate"], 2, &["frobnicate"]);
    fails(
        &["--threads", "0", "info", "--preset", "cpu"],
        2,
        &["--threads"],
    );
    // Help and version print as usual, on stdout, with status 0.
    let (status, stdout, _) = run(&["train", "--help"]);
    assert!(status == 0 && stdout.contains("Usage:") && stdout.contains("--resume"));
    let (status, stdout, _) = run(&["--version"]);
    assert_eq!((status, stdout.trim()), (0, "matr 0.1.0"));
}

#[test]
fn info_refuses_broken_weights() {
    let tmp = TempDir::new("bad-info");
    let weights = fixture("fixtures/model/tiny/weights.npz");
    let tiny = fixture("fixtures/model/tiny.json");
    let (tiny, weights_s) = (s(&tiny), s(&weights));

    let missing = tmp.path().join("absent.npz");
    fails(&["info", "--weights", s(&missing)], 1, &["absent.npz"]);
    let cut = tmp.path().join("cut.npz");
    truncated_copy(&weights, &cut);
    fails(
        &["info", "--weights", s(&cut), "--preset", tiny],
        1,
        &["cut.npz", "truncated"],
    );
    let text = tmp.path().join("text.npz");
    std::fs::write(&text, "not an archive\n").unwrap();
    fails(
        &["info", "--weights", s(&text), "--preset", tiny],
        1,
        &["text.npz"],
    );
    let lacking = tmp.path().join("lacking.npz");
    let tensor = "transformer.pcd_in_proj.weight";
    assert!(npz::read(&weights).unwrap().iter().any(|m| m.0 == tensor));
    copy_without(&weights, &lacking, tensor);
    fails(
        &["info", "--weights", s(&lacking), "--preset", tiny],
        1,
        &["lacking.npz", tensor],
    );
    // The tiny weights read with another preset: the first mismatching shape is named.
    fails(
        &["info", "--weights", weights_s, "--preset", "cpu"],
        1,
        &["weights.npz"],
    );
    // Without --preset a file lacking matr_config is told to take one.
    fails(&["info", "--weights", weights_s], 1, &["--preset"]);
    fails(
        &["info", "--preset", "no-such-preset"],
        1,
        &["no-such-preset"],
    );
}

#[test]
fn features_refuses_bad_inputs_and_writes_nothing() {
    let tmp = TempDir::new("bad-features");
    let dir = tmp.path();
    let image = dir.join("image.png");
    image::RgbImage::from_fn(64, 48, |x, y| {
        image::Rgb([(x * 4) as u8, (y * 5) as u8, 90])
    })
    .save(&image)
    .unwrap();
    let depth = dir.join("depth.png");
    image::ImageBuffer::<image::Luma<u16>, _>::from_raw(64, 48, vec![1500u16; 64 * 48])
        .unwrap()
        .save(&depth)
        .unwrap();
    let small_depth = dir.join("small-depth.png");
    image::ImageBuffer::<image::Luma<u16>, _>::from_raw(32, 24, vec![1500u16; 32 * 24])
        .unwrap()
        .save(&small_depth)
        .unwrap();
    let cloud: Vec<[f32; 3]> = (0..200)
        .map(|i| [(i % 10) as f32 * 0.05, (i / 10) as f32 * 0.05, 1.5])
        .collect();
    let good_cloud = dir.join("cloud.npy");
    write_npy(&good_cloud, &cloud);
    let mut with_nan = cloud.clone();
    with_nan[17][1] = f32::NAN;
    let nan_cloud = dir.join("nan.npy");
    write_npy(&nan_cloud, &with_nan);
    let empty_cloud = dir.join("empty.npy");
    write_npy(&empty_cloud, &[]);
    let garbage = dir.join("garbage.png");
    std::fs::write(&garbage, b"\x89PNG but no more").unwrap();
    let bad_pose = dir.join("pose.txt");
    std::fs::write(&bad_pose, "1 0 0 0\n0 1 0 0\n0 0 1 x\n0 0 0 1\n").unwrap();
    let out = dir.join("out.npz");

    let weights = fixture("fixtures/model/tiny/weights.npz");
    let preset = fixture("fixtures/model/tiny.json");
    let features = |image: &Path, cloud: &Path, extra: &[&str], names: &[&str]| {
        let mut args = vec![
            "features",
            "--weights",
            s(&weights),
            "--preset",
            s(&preset),
            "--image",
            s(image),
            "--cloud",
            s(cloud),
            "--out",
            s(&out),
        ];
        if !extra.contains(&"--intrinsics") {
            args.extend(["--intrinsics", "60,60,32,24"]);
        }
        args.extend_from_slice(extra);
        let line = fails(&args, 1, names);
        assert!(!out.exists(), "{args:?} left {}", out.display());
        line
    };
    let depth_flag = ["--depth", s(&small_depth)];
    features(
        &image,
        &good_cloud,
        &depth_flag,
        &["small-depth.png", "32×24", "64×48"],
    );
    features(&image, &nan_cloud, &[], &["nan.npy", "point 17"]);
    features(&image, &empty_cloud, &[], &["empty.npy", "no points"]);
    features(&image, &dir.join("absent.ply"), &[], &["absent.ply"]);
    features(&dir.join("absent.png"), &good_cloud, &[], &["absent.png"]);
    features(
        &garbage,
        &good_cloud,
        &[],
        &["garbage.png: is not a readable PNG: the file is truncated or corrupt"],
    );
    // The degenerate inputs `matr register` refuses, by the same check (tests/register.rs has
    // every case).
    let flat = dir.join("flat.png");
    image::GrayImage::from_pixel(64, 48, image::Luma([77]))
        .save(&flat)
        .unwrap();
    features(
        &flat,
        &good_cloud,
        &[],
        &["flat.png: the image has no texture"],
    );
    let few = dir.join("few.npy");
    write_npy(&few, &cloud[..60]);
    features(
        &image,
        &few,
        &[],
        &["few.npy", "60 points, fewer than the 128"],
    );
    let line = features(
        &image,
        &good_cloud,
        &["--depth", s(&garbage)],
        &["garbage.png"],
    );
    assert_eq!(line.matches("garbage.png").count(), 1, "{line}");
    features(
        &image,
        &good_cloud,
        &["--pose", s(&bad_pose)],
        &["pose.txt"],
    );
    features(
        &image,
        &good_cloud,
        &["--intrinsics", "60,60,32"],
        &["--intrinsics"],
    );
    features(
        &image,
        &good_cloud,
        &["--intrinsics", "60,60,32,y"],
        &["--intrinsics"],
    );
    // The same inputs with the right depth do run (the failures above are the inputs' fault).
    let (status, _, stderr) = run(&[
        "features",
        "--weights",
        s(&weights),
        "--preset",
        s(&preset),
        "--image",
        s(&image),
        "--depth",
        s(&depth),
        "--cloud",
        s(&good_cloud),
        "--intrinsics",
        "60,60,32,24",
        "--out",
        s(&out),
    ]);
    assert!(status == 0 && out.is_file(), "{stderr}");
}

#[test]
fn train_refuses_broken_checkpoints_inits_and_folders() {
    let tmp = TempDir::new("bad-train");
    write_seven_scenes(tmp.path(), "room", "seq-01", 50);
    let data = tmp.path().join("prepared");
    let (ok, _, err) = data_support::matr(&[
        "prepare",
        "--dataset",
        "7scenes",
        "--root",
        s(&tmp.path().join("room")),
        "--out",
        s(&data),
        "--image-stride",
        "10",
        "--min-overlap",
        "0.3",
        "--no-rescale",
    ]);
    assert!(ok, "{err}");
    // The tiny preset with small clouds, as in tests/train.rs.
    let tiny = std::fs::read_to_string(fixture("fixtures/model/tiny.json")).unwrap();
    let preset = tmp.path().join("tiny-train.json");
    std::fs::write(
        &preset,
        tiny.replace("\"max_points_train\": 30000", "\"max_points_train\": 1500"),
    )
    .unwrap();
    let out = tmp.path().join("run");
    let train = |out: &Path, data: &Path, extra: &[&str]| -> Vec<String> {
        let mut args: Vec<String> = [
            "train",
            "--data",
            s(data),
            "--preset",
            s(&preset),
            "--out",
            s(out),
            "--epochs",
            "1",
            "--max-pairs",
            "3",
            "--val-pairs",
            "1",
        ]
        .iter()
        .map(|a| a.to_string())
        .collect();
        args.extend(extra.iter().map(|a| a.to_string()));
        args
    };
    let first = train(&out, &data, &["--stop-after", "2"]);
    let (ok, _, err) = data_support::matr(&as_strs(&first));
    assert!(ok, "{err}");
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("checkpoint/state.json")).unwrap())
            .unwrap();
    assert!(
        state["steps"].as_u64().unwrap() >= 1,
        "a step was taken: {state}"
    );
    let weights = out
        .join("checkpoint")
        .join(state["weights"].as_str().unwrap());
    let optimizer = out
        .join("checkpoint")
        .join(state["optimizer"].as_str().unwrap());

    // A broken checkpoint: resuming fails naming the file and changes nothing in the run.
    let resume = train(&out, &data, &["--resume"]);
    let before = files_under(&out);
    let name = |p: &Path| p.file_name().unwrap().to_str().unwrap().to_string();
    let state_path = out.join("checkpoint/state.json");
    let first_param = npz::read(&weights)
        .unwrap()
        .into_iter()
        .map(|m| m.0)
        .find(|n| n != "matr_config")
        .unwrap();
    for (file, breakage) in [
        (&state_path, "truncated"),
        (&weights, "truncated"),
        (&optimizer, "truncated"),
        (&optimizer, "missing tensor"),
        (&weights, "missing tensor"),
    ] {
        let saved = std::fs::read(file).unwrap();
        let expect = match breakage {
            "truncated" => {
                std::fs::write(file, &saved[..saved.len() / 2]).unwrap();
                vec![name(file)]
            }
            _ if file == &optimizer => {
                let missing = format!("m.{first_param}");
                copy_without(file, file, &missing);
                vec![name(file), missing]
            }
            _ => {
                copy_without(file, file, &first_param);
                vec![name(file), first_param.clone()]
            }
        };
        let after_break = files_under(&out);
        let expect: Vec<&str> = expect.iter().map(String::as_str).collect();
        fails_after_progress(&as_strs(&resume), &expect);
        assert!(
            files_under(&out) == after_break,
            "{breakage} {}: the run changed",
            name(file)
        );
        std::fs::write(file, saved).unwrap();
    }
    assert!(files_under(&out) == before);

    // --init: a missing file, weights of another preset, weights without their preset (a
    // converted checkpoint), a truncated file; the new run folder is not created.
    let fresh = tmp.path().join("fresh");
    let absent = tmp.path().join("absent.npz");
    fails_after_progress(
        &as_strs(&train(&fresh, &data, &["--init", s(&absent)])),
        &["absent.npz"],
    );
    let cpu = fixture("weights/cpu.npz");
    fails_after_progress(
        &as_strs(&train(&fresh, &data, &["--init", s(&cpu)])),
        &["cpu.npz", "preset 'cpu'"],
    );
    let converted = fixture("fixtures/model/tiny/weights.npz");
    fails_after_progress(
        &as_strs(&train(&fresh, &data, &["--init", s(&converted)])),
        &["weights.npz", "matr_config", "--init"],
    );
    let cut = tmp.path().join("cut.npz");
    truncated_copy(&weights, &cut);
    fails_after_progress(
        &as_strs(&train(&fresh, &data, &["--init", s(&cut)])),
        &["cut.npz"],
    );
    assert!(!fresh.exists(), "a failed run left {}", fresh.display());

    // A prepared folder that lost a file of a training pair, or its metadata.
    let train_ids = std::fs::read_to_string(data.join("splits/train.txt")).unwrap();
    let last_id = train_ids.lines().last().unwrap().trim().to_string();
    let metadata = std::fs::read_to_string(data.join("metadata.jsonl")).unwrap();
    let record = metadata
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .find(|r| r["id"] == last_id.as_str())
        .unwrap();
    let lost = data.join(record["image"].as_str().unwrap());
    std::fs::remove_file(&lost).unwrap();
    fails_after_progress(&as_strs(&train(&fresh, &data, &[])), &[&name(&lost)]);
    std::fs::remove_file(data.join("metadata.jsonl")).unwrap();
    fails_after_progress(&as_strs(&train(&fresh, &data, &[])), &["metadata.jsonl"]);
    fails_after_progress(
        &as_strs(&train(&fresh, &tmp.path().join("nowhere"), &[])),
        &["nowhere"],
    );
    assert!(!fresh.exists(), "a failed run left {}", fresh.display());
}
