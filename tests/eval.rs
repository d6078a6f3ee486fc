//! `matr eval` end to end on a small synthetic prepared folder with the tiny preset: the files
//! follow docs/conventions.md ("Evaluation output"), two runs are byte-identical, the
//! correspondence files reproduce the transforms through `matr pnp`, `--val-last` reproduces the
//! validation figures `matr train --val-last` logs, and bad input fails with one line naming the
//! file and leaves no output.

mod data_support;

use data_support::{files_under, matr, prepare, write_seven_scenes, TempDir};
use serde_json::Value;
use std::path::Path;

fn ok(args: &[&str]) -> String {
    let (success, stdout, stderr) = matr(args);
    assert!(success, "matr {args:?}: {stderr}");
    stdout
}

/// Runs a failing `matr`; returns its stderr.
fn fails(args: &[&str]) -> String {
    let (success, _, stderr) = matr(args);
    assert!(!success, "matr {args:?} succeeded");
    stderr
}

/// The (M, 5) float64 rows of a correspondence file.
fn read_corr(path: &Path) -> Vec<[f64; 5]> {
    let bytes = std::fs::read(path).unwrap();
    let npy = npyz::NpyFile::new(&bytes[..]).unwrap();
    assert_eq!(npy.shape()[1], 5, "{}", path.display());
    assert_eq!(npy.dtype().descr(), "'<f8'", "{}", path.display());
    let flat: Vec<f64> = npy.into_vec().unwrap();
    flat.chunks_exact(5)
        .map(|r| [r[0], r[1], r[2], r[3], r[4]])
        .collect()
}

/// No `OUT` and no `OUT.tmp-*` beside it.
fn nothing_left(out: &Path) {
    assert!(!out.exists(), "{} left behind", out.display());
    let name = out.file_name().unwrap().to_str().unwrap();
    for entry in std::fs::read_dir(out.parent().unwrap()).unwrap() {
        let entry = entry.unwrap().file_name();
        let entry = entry.to_str().unwrap();
        assert!(!entry.starts_with(&format!("{name}.tmp")), "{entry} left");
    }
}

#[test]
fn eval_writes_the_contract_files_reproducibly_and_fails_cleanly() {
    let tmp = TempDir::new("eval");
    // "heads" seq-01 is a 7-Scenes test sequence, seq-02 a training one.
    write_seven_scenes(tmp.path(), "heads", "seq-01", 50);
    write_seven_scenes(tmp.path(), "heads", "seq-02", 50);
    let data = tmp.path().join("prepared");
    prepare(
        &tmp.path().join("heads"),
        &data,
        &[
            "--dataset",
            "7scenes",
            "--image-stride",
            "10",
            "--min-overlap",
            "0.3",
            "--no-rescale",
        ],
    );
    let data_s = data.to_str().unwrap();
    // The tiny preset with small clouds (also at test time), so a pair takes a fraction of a second.
    let tiny = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/model/tiny.json"),
    )
    .unwrap();
    let preset = tmp.path().join("tiny-eval.json");
    std::fs::write(
        &preset,
        tiny.replace("\"max_points_train\": 30000", "\"max_points_train\": 1500")
            .replace("\"max_points_test\": null", "\"max_points_test\": 1500"),
    )
    .unwrap();
    let tiny = preset.to_str().unwrap();

    // One training step, then validation on the second half of seq-02's frames.
    let run = tmp.path().join("run");
    ok(&[
        "train",
        "--data",
        data_s,
        "--preset",
        tiny,
        "--out",
        run.to_str().unwrap(),
        "--epochs",
        "1",
        "--max-pairs",
        "1",
        "--val-last",
        "0.5",
        "--val-pairs",
        "2",
        "--seed",
        "5",
    ]);
    let weights = run.join("weights.npz");
    let weights = weights.to_str().unwrap();
    let log = std::fs::read_to_string(run.join("log.jsonl")).unwrap();
    let epoch: Value = serde_json::from_str(log.lines().last().unwrap()).unwrap();
    assert_eq!(epoch["kind"], "epoch");

    // `matr eval --val-last` on those pairs gives the logged validation figures exactly.
    let val = tmp.path().join("val");
    ok(&[
        "eval",
        "--data",
        data_s,
        "--weights",
        weights,
        "--out",
        val.to_str().unwrap(),
        "--val-last",
        "0.5",
        "--max-pairs",
        "2",
        "--pnp",
        "lo",
    ]);
    let summary: Value =
        serde_json::from_str(&std::fs::read_to_string(val.join("summary.json")).unwrap()).unwrap();
    let mean = &summary["mean"];
    assert_eq!(mean["pairs"], 2);
    for (logged, key) in [
        ("val_pir", "pir"),
        ("val_ir", "ir"),
        ("val_fmr", "fmr"),
        ("val_rr", "rr"),
        ("val_rre", "rre_mean"),
        ("val_rte", "rte_mean"),
    ] {
        assert_eq!(epoch[logged], mean[key], "{logged} of {epoch}");
    }

    // The test split, twice: byte-identical files.
    let a = tmp.path().join("a");
    let b = tmp.path().join("b");
    let common = ["--data", data_s, "--weights", weights, "--seed", "3"];
    let table = ok(&[&["eval", "--out", a.to_str().unwrap()], &common[..]].concat());
    ok(&[&["eval", "--out", b.to_str().unwrap()], &common[..]].concat());
    let (fa, fb) = (files_under(&a), files_under(&b));
    assert_eq!(
        fa.iter().map(|f| &f.0).collect::<Vec<_>>(),
        fb.iter().map(|f| &f.0).collect::<Vec<_>>()
    );
    for ((name, x), (_, y)) in fa.iter().zip(&fb) {
        assert!(x == y, "{} differs between two runs", name.display());
    }

    // results.jsonl: every metadata field of the test pairs, in order, plus the evaluation's.
    let metadata: Vec<Value> = std::fs::read_to_string(data.join("metadata.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let test_ids: Vec<String> = std::fs::read_to_string(data.join("splits/test.txt"))
        .unwrap()
        .lines()
        .map(str::to_string)
        .collect();
    let results: Vec<Value> = std::fs::read_to_string(a.join("results.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert!(!results.is_empty());
    assert_eq!(
        results
            .iter()
            .map(|r| r["id"].as_str().unwrap())
            .collect::<Vec<_>>(),
        test_ids
    );
    let mut with_pose = 0;
    for r in &results {
        let record = metadata.iter().find(|m| m["id"] == r["id"]).unwrap();
        for (key, value) in record.as_object().unwrap() {
            assert_eq!(&r[key], value, "field {key} of {}", r["id"]);
        }
        let corr = r["correspondences"].as_str().unwrap();
        assert!(
            corr.starts_with("corr/") && !corr[5..].contains('/'),
            "{corr}"
        );
        let rows = read_corr(&a.join(corr));
        assert_eq!(
            rows.len() as u64,
            r["num_correspondences"].as_u64().unwrap()
        );
        // x, y, z are points of the pair's fragment, pixels inside the image as given.
        let cloud = data_support::read_cloud(&data.join(record["cloud"].as_str().unwrap()));
        for row in &rows {
            let p = [row[2] as f32, row[3] as f32, row[4] as f32];
            assert!(cloud.contains(&p), "{row:?} is not a fragment point");
            assert!(row[0] >= 0.0 && row[0] < 120.0 && row[1] >= 0.0 && row[1] < 160.0);
        }
        let ir = r["inlier_ratio"].as_f64().unwrap();
        let pir = r["pir"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&ir) && (0.0..=1.0).contains(&pir));
        assert!(r["coarse_pairs"].as_u64().unwrap() > 0);
        match &r["transform"] {
            Value::Null => {
                assert_eq!(r["rmse"], Value::Null);
                assert_eq!(r["registered"], false);
                assert_eq!(r["pnp_inliers"], 0);
            }
            t => {
                with_pose += 1;
                let rmse = r["rmse"].as_f64().unwrap();
                assert_eq!(r["registered"], rmse < 0.1);
                assert!(r["pnp_inliers"].as_u64().unwrap() >= 4);
                // `matr pnp` on the file with the record's intrinsics gives the same pose.
                let k: Vec<String> = record["intrinsics"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|v| v.to_string())
                    .collect();
                let out = ok(&[
                    "pnp",
                    "--correspondences",
                    a.join(corr).to_str().unwrap(),
                    "--intrinsics",
                    &k.join(","),
                    "--mode",
                    "reference",
                    "--seed",
                    "3",
                ]);
                let pnp: Value = serde_json::from_str(&out).unwrap();
                assert_eq!(&pnp["transform"], t);
                assert_eq!(pnp["inliers"], r["pnp_inliers"]);
            }
        }
    }
    assert!(with_pose > 0, "no pair got a pose: {results:?}");

    // summary.json: the settings and one scene, whose figures are the pairs' means.
    let summary: Value =
        serde_json::from_str(&std::fs::read_to_string(a.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["pnp"]["mode"], "reference");
    assert_eq!(summary["pnp"]["threshold_px"], 8.0);
    assert_eq!(summary["pnp"]["max_iterations"], 50000);
    assert_eq!(summary["pnp"]["seed"], 3);
    assert_eq!(summary["weights"], weights);
    assert_eq!(summary["preset"], "tiny");
    assert_eq!(summary["split"], "test");
    let scenes = summary["scenes"].as_array().unwrap();
    assert_eq!(scenes.len(), 1);
    assert_eq!(scenes[0]["scene"], "heads");
    let n = results.len() as f64;
    let mean_ir: f64 = results
        .iter()
        .map(|r| r["inlier_ratio"].as_f64().unwrap())
        .sum::<f64>()
        / n;
    // One scene: its mean is the mean over scenes; summation order may differ by an ulp or so.
    assert!((scenes[0]["ir"].as_f64().unwrap() - mean_ir).abs() < 1e-12);
    assert_eq!(summary["mean"]["ir"], scenes[0]["ir"]);
    let rr = results.iter().filter(|r| r["registered"] == true).count() as f64 / n;
    assert_eq!(scenes[0]["rr"].as_f64().unwrap(), rr);
    if rr == 0.0 {
        assert_eq!(scenes[0]["rre_mean"], Value::Null);
    }
    // The weights were trained on "heads" (other frames of it): a seen scene, by the weights'
    // own record, in every line, in the summary and in the table.
    assert_eq!(scenes[0]["kind"], "seen");
    assert!(results.iter().all(|r| r["scene_kind"] == "seen"));
    assert_eq!(summary["kinds"]["seen"]["ir"], scenes[0]["ir"]);
    assert!(summary["kinds"].get("unseen").is_none());
    // The printed table: a header, the scene, the mean over seen scenes and the mean.
    let lines: Vec<&str> = table.lines().collect();
    assert_eq!(lines.len(), 4, "{table}");
    assert!(lines[0].contains("PIR") && lines[0].contains("RR"));
    assert!(lines[1].starts_with("heads") && lines[2].starts_with("mean, seen scenes"));
    assert!(lines[3].starts_with("mean "));

    // Bad input: one line naming the file, a failure status, nothing left.
    let out = tmp.path().join("bad");
    let out_s = out.to_str().unwrap();
    let missing = tmp.path().join("none.npz");
    let err = fails(&[
        "eval",
        "--data",
        data_s,
        "--weights",
        missing.to_str().unwrap(),
        "--out",
        out_s,
    ]);
    assert!(
        err.contains("none.npz") && err.trim().lines().count() == 1,
        "{err}"
    );
    nothing_left(&out);
    let err = fails(&[
        "eval",
        "--data",
        data_s,
        "--weights",
        weights,
        "--preset",
        "cpu",
        "--out",
        out_s,
    ]);
    assert!(
        err.contains("weights.npz") && err.trim().lines().count() == 1,
        "{err}"
    );
    nothing_left(&out);
    let first = &results[0];
    let image = data.join(first["image"].as_str().unwrap());
    let moved = tmp.path().join("moved.png");
    std::fs::rename(&image, &moved).unwrap();
    let err = fails(&[
        "eval",
        "--data",
        data_s,
        "--weights",
        weights,
        "--out",
        out_s,
    ]);
    std::fs::rename(&moved, &image).unwrap();
    let name = image.file_name().unwrap().to_str().unwrap();
    assert!(
        err.contains(name) && err.trim().lines().count() == 1,
        "{err}"
    );
    nothing_left(&out);
    // An existing output folder is kept unless --force.
    let err = fails(&[&["eval", "--out", a.to_str().unwrap()], &common[..]].concat());
    assert!(err.contains("already exists"), "{err}");
    assert!(a.join("summary.json").is_file());
}
