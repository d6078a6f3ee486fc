//! The conventions every command shares (src/cli/mod.rs): human summaries on stderr and nothing
//! on stdout (which is for machine-readable results), and one-line errors that name the flag.
//! `matr pnp`'s side of this is in tests/pnp_cli.rs.

mod data_support;

use data_support::*;

#[test]
fn synth_and_prepare_keep_stdout_for_results() {
    let tmp = TempDir::new("cli-streams");
    let scenes = tmp.path().join("scenes");
    let scenes_arg = scenes.to_str().unwrap();
    let (ok, out, err) = matr(&[
        "synth",
        "--out",
        scenes_arg,
        "--frames",
        "26",
        "--width",
        "64",
        "--height",
        "48",
        "--no-noise",
    ]);
    assert!(ok, "{err}");
    assert!(out.is_empty(), "synth stdout: {out:?}");
    assert!(err.contains("wrote 1 × 26 frames"), "{err}");

    let bench = tmp.path().join("bench");
    let (ok, out, err) = matr(&[
        "prepare",
        "--dataset",
        "7scenes",
        "--root",
        scenes.join("synth-0").to_str().unwrap(),
        "--out",
        bench.to_str().unwrap(),
        "--no-rescale",
        "--threads",
        "1",
    ]);
    assert!(ok, "{err}");
    assert!(out.is_empty(), "prepare stdout: {out:?}");
    assert!(
        err.contains("prepared ") && err.contains("pairs kept"),
        "{err}"
    );
}

#[test]
fn out_of_range_values_name_the_flag_even_when_negative() {
    let tmp = TempDir::new("cli-flags");
    let root = write_seven_scenes(tmp.path(), "room", "seq-01", 26);
    let out = tmp.path().join("out");
    for value in ["-0.5", "1.5", "NaN"] {
        let (ok, stdout, err) = matr(&[
            "prepare",
            "--dataset",
            "7scenes",
            "--root",
            root.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--min-overlap",
            value,
        ]);
        assert!(!ok && stdout.is_empty(), "--min-overlap {value}");
        assert_eq!(err.trim_end().lines().count(), 1, "{err}");
        assert!(
            err.starts_with(&format!(
                "matr: --min-overlap {value}: must be within [0, 1]"
            )),
            "{err}"
        );
        assert!(!out.exists(), "--min-overlap {value}: output written");
    }
    // Integer flags get clap's parse error for the flag instead of "unexpected argument".
    let (root, out) = (root.to_str().unwrap(), out.to_str().unwrap());
    let prepare = [
        "prepare",
        "--dataset",
        "7scenes",
        "--root",
        root,
        "--out",
        out,
    ];
    for (args, flag) in [
        (&["synth", "--out", out][..], "--frames"),
        (&["synth", "--out", out], "--width"),
        (&prepare, "--image-stride"),
    ] {
        let (ok, _, err) = matr(&[args, &[flag, "-2"]].concat());
        assert!(!ok);
        assert!(err.contains(&format!("'-2' for '{flag}")), "{flag}: {err}");
    }
}
