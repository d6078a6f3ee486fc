//! `matr pnp` end to end: the built binary on temporary .npy files.

mod pnp_support;

use npyz::WriterBuilder;
use pnp_support::{pose_errors, scene};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn temp_dir(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("matr-pnp-cli-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn write_npy<T: npyz::AutoSerialize + Copy>(path: &Path, rows: usize, cols: usize, values: &[T]) {
    let file = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    let mut w = npyz::WriteOptions::new()
        .default_dtype()
        .shape(&[rows as u64, cols as u64])
        .writer(file)
        .begin_nd()
        .unwrap();
    w.extend(values.iter().copied()).unwrap();
    w.finish().unwrap();
}

fn matr_pnp(file: &Path, extra: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_matr"))
        .args(["pnp", "--correspondences"])
        .arg(file)
        .args(["--intrinsics", "585,585,320,240"])
        .args(extra)
        .output()
        .unwrap()
}

fn rows_of(s: &pnp_support::Synthetic) -> Vec<f64> {
    s.points
        .iter()
        .zip(&s.pixels)
        .flat_map(|(p, px)| [px[0], px[1], p.x, p.y, p.z])
        .collect()
}

fn parse(out: &Output) -> serde_json::Value {
    assert!(
        out.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout.clone()).unwrap();
    assert_eq!(text.lines().count(), 1, "{text}");
    // Key order as in docs/commands.md.
    let (t, i, k) = (
        text.find("\"transform\""),
        text.find("\"inliers\""),
        text.find("\"iterations\""),
    );
    assert!(t < i && i < k && t == Some(1), "{text}");
    serde_json::from_str(&text).unwrap()
}

#[test]
fn prints_the_pose_as_json_for_f64_and_f32_input() {
    let dir = temp_dir("ok");
    let s = scene(77, 400, 0.4, 1.0, false);
    let rows = rows_of(&s);
    let f64_path = dir.join("corr64.npy");
    write_npy(&f64_path, 400, 5, &rows);
    let f32_path = dir.join("corr32.npy");
    write_npy(
        &f32_path,
        400,
        5,
        &rows.iter().map(|&v| v as f32).collect::<Vec<_>>(),
    );
    for (path, extra) in [
        (&f64_path, vec![]),
        (&f32_path, vec!["--mode", "reference", "--seed", "3"]),
    ] {
        let json = parse(&matr_pnp(path, &extra));
        let object = json.as_object().unwrap();
        let mut keys: Vec<_> = object.keys().map(String::as_str).collect();
        keys.sort();
        assert_eq!(keys, ["inliers", "iterations", "transform"]);
        let t = &json["transform"];
        let m = |i: usize, j: usize| t[i][j].as_f64().unwrap();
        assert_eq!((m(3, 0), m(3, 1), m(3, 2), m(3, 3)), (0.0, 0.0, 0.0, 1.0));
        let pose = matr::geometry::Rigid {
            rotation: nalgebra::Matrix3::from_fn(&m),
            translation: nalgebra::Vector3::new(m(0, 3), m(1, 3), m(2, 3)),
        };
        let (r, tr) = pose_errors(&pose, &s.truth);
        assert!(r < 1.0 && tr < 0.05, "{path:?}: {r}° {tr} m");
        let inliers = json["inliers"].as_u64().unwrap();
        assert!((150..=170).contains(&inliers), "{inliers}");
        assert!(json["iterations"].as_u64().unwrap() >= 1);
    }
    // Fewer than four correspondences: a null transform, not an error (docs/commands.md).
    let few = dir.join("few.npy");
    write_npy(&few, 3, 5, &rows[..15]);
    let json = parse(&matr_pnp(&few, &[]));
    assert!(json["transform"].is_null());
    assert_eq!(json["inliers"], 0);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_files_fail_with_one_line_naming_the_file() {
    let dir = temp_dir("bad");
    let garbage = dir.join("garbage.npy");
    std::fs::write(&garbage, b"definitely not numpy").unwrap();
    let wrong_shape = dir.join("shape.npy");
    write_npy(&wrong_shape, 4, 3, &[1.0f64; 12]);
    let ints = dir.join("ints.npy");
    write_npy(&ints, 4, 5, &[1i64; 20]);
    let nan = dir.join("nan.npy");
    let mut rows = rows_of(&scene(1, 10, 1.0, 0.0, false));
    rows[12] = f64::NAN;
    write_npy(&nan, 10, 5, &rows);
    let missing = dir.join("missing.npy");
    for path in [&garbage, &wrong_shape, &ints, &nan, &missing] {
        let out = matr_pnp(path, &[]);
        assert!(!out.status.success(), "{path:?}");
        assert!(out.stdout.is_empty(), "{path:?}: partial output");
        let err = String::from_utf8(out.stderr).unwrap();
        assert_eq!(err.trim_end().lines().count(), 1, "{err}");
        assert!(
            err.contains(path.file_name().unwrap().to_str().unwrap()),
            "{err}"
        );
    }
    // Non-positive focal length: the argument is named.
    let out = Command::new(env!("CARGO_BIN_EXE_matr"))
        .args(["pnp", "--correspondences"])
        .arg(&nan)
        .args(["--intrinsics", "0,585,320,240"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--intrinsics"));
    std::fs::remove_dir_all(&dir).unwrap();
}

fn matr(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_matr"))
        .args(args)
        .output()
        .unwrap()
}

/// A failed run's one-line message, after checking that nothing reached stdout.
fn one_line_error(out: &Output, what: &str) -> String {
    assert!(!out.status.success(), "{what}: succeeded");
    assert!(out.stdout.is_empty(), "{what}: wrote to stdout");
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(err.trim_end().lines().count(), 1, "{what}: {err}");
    assert!(err.starts_with("matr: "), "{what}: {err}");
    err
}

#[test]
fn bad_flags_are_named_even_when_they_start_with_a_minus() {
    let dir = temp_dir("flags");
    let corr = dir.join("corr.npy");
    write_npy(&corr, 50, 5, &rows_of(&scene(5, 50, 1.0, 0.0, false)));
    let corr_arg = corr.to_str().unwrap();
    let k = "585,585,320,240";
    for (flag, value, expect) in [
        ("--threshold", "0", "must be a finite number > 0"),
        ("--threshold", "-1", "must be a finite number > 0"),
        ("--threshold", "inf", "must be a finite number > 0"),
        ("--iterations", "0", "at least one sample"),
    ] {
        let what = format!("{flag} {value}");
        let out = matr(&[
            "pnp",
            "--correspondences",
            corr_arg,
            "--intrinsics",
            k,
            flag,
            value,
        ]);
        let err = one_line_error(&out, &what);
        // The flag is the culprit, not the (valid) correspondence file.
        assert!(
            err.contains(&what) && err.contains(expect) && !err.contains("corr.npy"),
            "{what}: {err}"
        );
    }
    // A negative focal length reaches the intrinsics check instead of being taken for a flag.
    let out = matr(&[
        "pnp",
        "--correspondences",
        corr_arg,
        "--intrinsics",
        "-585,585,320,240",
    ]);
    let err = one_line_error(&out, "negative fx");
    assert!(
        err.contains("--intrinsics") && err.contains("focal lengths must be finite and positive"),
        "{err}"
    );
    // Integer flags: clap's own parse error, naming the flag and the value.
    for args in [["--iterations", "-3"], ["--threads", "0"]] {
        let out = matr(&[
            "pnp",
            "--correspondences",
            corr_arg,
            "--intrinsics",
            k,
            args[0],
            args[1],
        ]);
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains(&format!("'{}' for '{}", args[1], args[0])),
            "{args:?}: {err}"
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn threads_is_accepted_before_and_after_the_command() {
    let dir = temp_dir("threads");
    let corr = dir.join("corr.npy");
    write_npy(&corr, 200, 5, &rows_of(&scene(9, 200, 0.5, 1.0, false)));
    let corr_arg = corr.to_str().unwrap();
    let pnp = [
        "pnp",
        "--correspondences",
        corr_arg,
        "--intrinsics",
        "585,585,320,240",
    ];
    let default = matr(&pnp);
    let before = matr(&[&["--threads", "1"][..], &pnp].concat());
    let after = matr(&[&pnp[..], &["--threads", "2"]].concat());
    for out in [&default, &before, &after] {
        parse(out);
    }
    assert_eq!(before.stdout, default.stdout);
    assert_eq!(after.stdout, default.stdout);
    std::fs::remove_dir_all(&dir).unwrap();
}
