//! `matr eval` end to end on a small synthetic prepared folder with the tiny preset: the files
//! follow docs/conventions.md ("Evaluation output"), two runs are byte-identical, the
//! correspondence files reproduce the transforms through `matr pnp`, `--val-last` reproduces the
//! validation figures `matr train --val-last` logs, every pair carries the verdict, and bad input
//! fails with one line naming the file and leaves no output. `matr calibrate` is tested on
//! synthetic `matr eval` outputs: its precision target, the refusal of seen scenes, and the copy
//! of the weights that differs only by the calibration.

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
    // Every pair is judged by the verdict (the default rule: these weights have no calibration),
    // with its features, and the verdict's precision and recall are in the summary.
    for r in &results {
        let confidence = r["confidence"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&confidence));
        assert_eq!(r["trusted"], confidence >= 0.5, "{r}");
        assert_eq!(
            r["verdict_features"]["inliers"],
            r["pnp_inliers"].as_f64().unwrap()
        );
    }
    let verdict = &summary["verdict"];
    assert_eq!(verdict["rule"], "default");
    let trusted = results.iter().filter(|r| r["trusted"] == true).count();
    assert_eq!(verdict["kinds"]["seen"]["trusted"], trusted);
    assert_eq!(verdict["all"]["pairs"], results.len());
    assert_eq!(verdict["all"]["registered"], scenes[0]["registered"]);
    // The printed table: a header, the scene, the mean over seen scenes and the mean; then the
    // verdict's header, its seen-scene row and its all-scene row.
    let lines: Vec<&str> = table.lines().collect();
    assert_eq!(lines.len(), 7, "{table}");
    assert!(lines[0].contains("PIR") && lines[0].contains("RR"));
    assert!(lines[1].starts_with("heads") && lines[2].starts_with("mean, seen scenes"));
    assert!(lines[3].starts_with("mean "));
    assert!(lines[4].starts_with("verdict: default rule") && lines[4].contains("precision"));
    assert!(lines[5].trim_start().starts_with("seen scenes"));
    assert!(lines[6].trim_start().starts_with("all scenes"));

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

/// A `matr eval` output folder made by hand: `summary.json` with the preset, and one
/// `results.jsonl` line per (scene, kind, features, registered).
fn fake_eval(dir: &Path, preset: &str, lines: &[(String, &str, Value, bool)]) {
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(
        dir.join("summary.json"),
        serde_json::json!({ "preset": preset }).to_string(),
    )
    .unwrap();
    let text: String = lines
        .iter()
        .enumerate()
        .map(|(i, (scene, kind, features, registered))| {
            let line = serde_json::json!({
                "id": format!("{scene}/seq-01/img{i:06}"),
                "scene": scene,
                "scene_kind": kind,
                "registered": registered,
                "trusted": false,
                "verdict_features": features,
            });
            format!("{line}\n")
        })
        .collect();
    std::fs::write(dir.join("results.jsonl"), text).unwrap();
}

/// Features whose registration follows the inlier count: pair i of n has 10 + 4i inliers, and
/// registers from 150 inliers on (one exception each way, so the fit is not trivial).
fn features_of(i: usize) -> (Value, bool) {
    let inliers = 10.0 + 4.0 * i as f64;
    let f = serde_json::json!({
        "inliers": inliers,
        "inlier_fraction": inliers / 500.0,
        "hull_fraction": 0.3 + 0.001 * (i % 7) as f64,
        "spread_3d_m": 0.6,
        "score": 0.85,
        "residual_px": 2.5 + 0.1 * (i % 5) as f64,
        "coarse_agreement": 0.5,
    });
    let registered = (inliers >= 150.0) != (i == 60 || i == 20);
    (f, registered)
}

#[test]
fn calibrate_fits_on_unseen_scenes_only_and_embeds_the_rule() {
    use matr::model::{preset::Preset, Model};
    let tmp = TempDir::new("calibrate");
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let preset = Preset::load(root.join("fixtures/model/tiny.json").to_str().unwrap()).unwrap();
    let mut model = Model::new(&preset, 1);
    model.trained_scenes = Some(vec!["kitchen".into()]);
    let weights = tmp.path().join("w.npz");
    model.save(&weights).unwrap();
    let weights_s = weights.to_str().unwrap();

    // 100 unseen pairs over two scenes, and 30 of the trained scene (all "registered" and
    // with few inliers, which would wreck the fit were they used).
    let mut lines = Vec::new();
    for i in 0..100 {
        let (f, r) = features_of(i);
        lines.push((format!("room-{}", i % 2), "unseen", f, r));
    }
    for i in 0..30 {
        lines.push(("kitchen".to_string(), "seen", features_of(i).0, true));
    }
    let eval = tmp.path().join("eval");
    fake_eval(&eval, "tiny", &lines);
    let out = tmp.path().join("calibrated.npz");
    let (success, stdout, stderr) = matr(&[
        "calibrate",
        "--eval",
        eval.to_str().unwrap(),
        "--weights",
        weights_s,
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(success, "{stderr}");
    assert!(
        stderr.contains("left out 30 pairs") && stderr.contains("kitchen (30)"),
        "{stderr}"
    );
    assert!(
        stderr.contains("fitted on 100 pairs of 2 unseen scenes"),
        "{stderr}"
    );
    let rule: Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(rule["source"], "fitted");
    let fit = &rule["fit"];
    assert_eq!(fit["pairs"], 100);
    assert!(fit["precision"].as_f64().unwrap() >= 0.95, "{fit}");
    assert!(fit["recall"].as_f64().unwrap() >= 0.9, "{fit}");
    assert_eq!(fit["scenes"], serde_json::json!(["room-0", "room-1"]));

    // The copy loads with the rule, and differs from the weights only in matr_config, whose
    // JSON gained the rule as its last key and kept every other byte.
    let loaded = Model::load(&out, None).unwrap();
    let embedded = loaded.verdict.clone().unwrap();
    assert_eq!(serde_json::to_value(&embedded).unwrap()["fit"], *fit);
    let (before, after) = (
        matr::model::npz::read(&weights).unwrap(),
        matr::model::npz::read(&out).unwrap(),
    );
    assert_eq!(before.len(), after.len());
    let config = |members: &[(String, Vec<u8>)]| {
        let bytes = &members.iter().find(|m| m.0 == "matr_config").unwrap().1;
        let npy = npyz::NpyFile::new(&bytes[..]).unwrap();
        String::from_utf8(npy.into_vec::<u8>().unwrap()).unwrap()
    };
    for (a, b) in before.iter().zip(&after) {
        assert_eq!(a.0, b.0);
        if a.0 != "matr_config" {
            assert!(a.1 == b.1, "{} changed", a.0);
        }
    }
    let (old, new) = (config(&before), config(&after));
    assert!(new.starts_with(old.strip_suffix('}').unwrap()), "{new}");
    assert!(new[old.len() - 1..].starts_with(",\"verdict\":{"), "{new}");
    // Calibrating the calibrated copy again replaces its rule, and keeps the same prefix.
    let again = tmp.path().join("again.npz");
    let (success, _, stderr) = matr(&[
        "calibrate",
        "--eval",
        eval.to_str().unwrap(),
        "--weights",
        out.to_str().unwrap(),
        "--out",
        again.to_str().unwrap(),
    ]);
    assert!(success, "{stderr}");
    assert_eq!(config(&matr::model::npz::read(&again).unwrap()), new);

    // Only seen pairs: refused, nothing written.
    let seen_only = tmp.path().join("seen");
    fake_eval(&seen_only, "tiny", &lines[100..]);
    let refused = tmp.path().join("refused.npz");
    let err = fails(&[
        "calibrate",
        "--eval",
        seen_only.to_str().unwrap(),
        "--weights",
        weights_s,
        "--out",
        refused.to_str().unwrap(),
    ]);
    assert!(err.contains("refusing to fit on trained scenes"), "{err}");
    assert!(!refused.exists());
    // A line marked unseen whose scene the weights were trained on is left out too.
    let mislabelled = tmp.path().join("mislabelled");
    let marked: Vec<_> = lines[100..]
        .iter()
        .map(|(s, _, f, r)| (s.clone(), "unseen", f.clone(), *r))
        .collect();
    fake_eval(&mislabelled, "tiny", &marked);
    let err = fails(&[
        "calibrate",
        "--eval",
        mislabelled.to_str().unwrap(),
        "--weights",
        weights_s,
        "--out",
        refused.to_str().unwrap(),
    ]);
    assert!(err.contains("refusing to fit on trained scenes"), "{err}");
    // Weights without a record of their training scenes cannot tell unseen pairs.
    let unrecorded = tmp.path().join("unrecorded.npz");
    Model::new(&preset, 1).save(&unrecorded).unwrap();
    let err = fails(&[
        "calibrate",
        "--eval",
        eval.to_str().unwrap(),
        "--weights",
        unrecorded.to_str().unwrap(),
        "--out",
        refused.to_str().unwrap(),
    ]);
    assert!(err.contains("no record of the scenes"), "{err}");
    // Another preset's evaluation, and pairs none of which registered.
    let other = tmp.path().join("other");
    fake_eval(&other, "cpu", &lines[..100]);
    let err = fails(&[
        "calibrate",
        "--eval",
        other.to_str().unwrap(),
        "--weights",
        weights_s,
        "--out",
        refused.to_str().unwrap(),
    ]);
    assert!(
        err.contains("preset") && err.contains("summary.json"),
        "{err}"
    );
    let hopeless = tmp.path().join("hopeless");
    let none: Vec<_> = lines[..100]
        .iter()
        .map(|(s, k, f, _)| (s.clone(), *k, f.clone(), false))
        .collect();
    fake_eval(&hopeless, "tiny", &none);
    let err = fails(&[
        "calibrate",
        "--eval",
        hopeless.to_str().unwrap(),
        "--weights",
        weights_s,
        "--out",
        refused.to_str().unwrap(),
    ]);
    assert!(err.contains("cannot be calibrated"), "{err}");
    assert!(!refused.exists());
}
