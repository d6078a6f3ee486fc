//! `matr train` on a small synthetic prepared folder with a tiny preset: a run stopped mid-epoch
//! and resumed (with a stray log line after its checkpoint) gives the same log and the same
//! weights, bit for bit, as an uninterrupted run with the same seed; so does a run started with
//! `--init` from the first run's untrained weights; the resumed run draws the same `curves.png`;
//! `--init` under a preset of another input size trains on, under one of other widths it is refused.

mod data_support;

use data_support::{write_seven_scenes, TempDir};
use std::path::Path;
use std::process::Command;

fn matr(args: &[&str]) {
    let out = Command::new(env!("CARGO_BIN_EXE_matr"))
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "matr {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The log without its timing field.
/// The log's step and epoch lines without their times (the config line names the run's own
/// options, which differ between the runs compared).
fn log_without_times(path: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            v.as_object_mut().unwrap().remove("ms");
            v
        })
        .filter(|v| v["kind"] != "config")
        .collect()
}

#[test]
fn resumed_training_equals_an_uninterrupted_run() {
    let tmp = TempDir::new("train");
    write_seven_scenes(tmp.path(), "room", "seq-01", 50);
    let data = tmp.path().join("prepared");
    let (root, data_s) = (tmp.path().join("room"), data.to_str().unwrap().to_string());
    matr(&[
        "prepare",
        "--dataset",
        "7scenes",
        "--root",
        root.to_str().unwrap(),
        "--out",
        &data_s,
        "--image-stride",
        "10",
        "--min-overlap",
        "0.3",
        "--no-rescale",
    ]);
    // The tiny preset with small clouds (validation's too), so a step takes a fraction of a second.
    let tiny = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/model/tiny.json"),
    )
    .unwrap();
    let preset = tmp.path().join("tiny-train.json");
    std::fs::write(
        &preset,
        tiny.replace("\"max_points_train\": 30000", "\"max_points_train\": 1500")
            .replace("\"max_points_test\": null", "\"max_points_test\": 1500"),
    )
    .unwrap();
    let preset = preset.to_str().unwrap();
    let common = [
        "--data",
        &data_s,
        "--preset",
        preset,
        "--epochs",
        "2",
        "--max-pairs",
        "3",
        "--val-pairs",
        "2",
        "--seed",
        "5",
    ];

    let a = tmp.path().join("a");
    let mut args = vec!["train", "--out", a.to_str().unwrap()];
    args.extend(common);
    matr(&args);

    let b = tmp.path().join("b");
    let mut first = vec!["train", "--out", b.to_str().unwrap(), "--stop-after", "4"];
    first.extend(common);
    matr(&first);
    // Lines written after the checkpoint by a run that was then killed are cut on resume.
    let log = b.join("log.jsonl");
    let mut text = std::fs::read_to_string(&log).unwrap();
    text.push_str("{\"kind\":\"step\",\"stray\":true}\n");
    std::fs::write(&log, text).unwrap();
    let mut second = vec!["train", "--out", b.to_str().unwrap(), "--resume"];
    second.extend(common);
    matr(&second);

    let (la, lb) = (
        log_without_times(&a.join("log.jsonl")),
        log_without_times(&log),
    );
    assert_eq!(
        la.len(),
        3 + 1 + 3 + 1,
        "3 steps and an epoch line per epoch"
    );
    assert_eq!(la, lb);
    // The first line records the run's options and its augmentation.
    let first_line: serde_json::Value = serde_json::from_str(
        std::fs::read_to_string(a.join("log.jsonl"))
            .unwrap()
            .lines()
            .next()
            .unwrap(),
    )
    .unwrap();
    assert_eq!(first_line["kind"], "config", "{first_line}");
    assert_eq!(first_line["seed"], 5);
    assert!(
        first_line["augmentation"]["image"]["zoom"].is_array(),
        "{first_line}"
    );
    assert!(
        first_line["augmentation"]["rigid"].is_string(),
        "{first_line}"
    );
    let steps = la
        .iter()
        .filter(|v| v["kind"] == "step" && v.get("loss").is_some())
        .count();
    assert!(steps >= 4, "most pairs train: {la:?}");
    let wa = std::fs::read(a.join("weights.npz")).unwrap();
    let wb = std::fs::read(b.join("weights.npz")).unwrap();
    assert!(
        wa == wb,
        "resumed weights differ from the uninterrupted run's"
    );
    // The curves do not draw times, so the resumed run's picture is the same too.
    let curves = |dir: &Path| image::open(dir.join("curves.png")).unwrap().to_rgb8();
    let ca = curves(&a);
    assert_eq!(ca.dimensions(), (960, 720));
    assert!(ca == curves(&b), "the resumed run's curves.png differs");

    // --init from a run's untrained checkpoint (stopped before its first pair) continues exactly
    // as that run would have: same weights, same calibrated limits, a fresh optimiser.
    let c = tmp.path().join("c");
    let mut untrained = vec!["train", "--out", c.to_str().unwrap(), "--stop-after", "0"];
    untrained.extend(common);
    matr(&untrained);
    let init = c.join("checkpoint/weights-0.npz");
    let d = tmp.path().join("d");
    let mut from_init = vec![
        "train",
        "--out",
        d.to_str().unwrap(),
        "--init",
        init.to_str().unwrap(),
    ];
    from_init.extend(common);
    matr(&from_init);
    assert_eq!(la, log_without_times(&d.join("log.jsonl")));
    assert!(
        std::fs::read(d.join("weights.npz")).unwrap() == wa,
        "a run initialised from the untrained weights differs from the run that made them"
    );

    // --init under a preset whose arrays fit (another input size and point cap) trains on,
    // says what differs and calibrates the limits anew; one whose arrays do not fit is refused
    // with the first mismatching array named.
    let resized = tmp.path().join("tiny-resized.json");
    std::fs::write(
        &resized,
        std::fs::read_to_string(preset)
            .unwrap()
            .replace("\"height\": 48", "\"height\": 96")
            .replace("\"width\": 64", "\"width\": 128")
            .replace("\"max_points_train\": 1500", "\"max_points_train\": 1000"),
    )
    .unwrap();
    let narrower = tmp.path().join("tiny-narrower.json");
    std::fs::write(
        &narrower,
        std::fs::read_to_string(preset)
            .unwrap()
            .replace("\"hidden_dim\": 32", "\"hidden_dim\": 16")
            .replace("\"output_dim\": 32", "\"output_dim\": 16"),
    )
    .unwrap();
    let init_under = |preset: &Path, out: &str| {
        let mut args = vec![
            "train".to_string(),
            "--out".into(),
            tmp.path().join(out).to_str().unwrap().into(),
            "--init".into(),
            init.to_str().unwrap().into(),
        ];
        args.extend(common.iter().map(|s| s.to_string()));
        for (flag, value) in [
            ("--preset", preset.to_str().unwrap()),
            ("--epochs", "1"),
            ("--max-pairs", "1"),
        ] {
            let at = args.iter().position(|a| a == flag).unwrap();
            args[at + 1] = value.into();
        }
        Command::new(env!("CARGO_BIN_EXE_matr"))
            .args(&args)
            .output()
            .unwrap()
    };
    let out = init_under(&resized, "e");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(
        stderr.contains("differs in image.height, image.width, point.max_points_train")
            && stderr.contains("calibrated neighbour limits"),
        "{stderr}"
    );
    let out = init_under(&narrower, "f");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains("transformer") && stderr.contains("[16"),
        "{stderr}"
    );
    assert!(!tmp.path().join("f/log.jsonl").exists());

    // --init under the same preset from weights of an earlier architecture (one array of
    // another shape): the arrays that fit are kept, the misfit starts afresh and is named.
    let older = tmp.path().join("older.npz");
    let mut members = matr::model::npz::read(&init).unwrap();
    let at = members
        .iter()
        .position(|m| m.0 == "img_backbone.out_proj.conv.weight")
        .unwrap();
    members[at].1 = matr::model::npz::npy(&[16, 8, 1, 1], vec![0.5f32; 128]);
    matr::model::npz::write(&older, &members).unwrap();
    let mut args = vec![
        "train".to_string(),
        "--out".into(),
        tmp.path().join("g").to_str().unwrap().into(),
        "--init".into(),
        older.to_str().unwrap().into(),
    ];
    args.extend(common.iter().map(|s| s.to_string()));
    let out = Command::new(env!("CARGO_BIN_EXE_matr"))
        .args(&args)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(
        stderr.contains(
            "shape changed, initialised afresh: img_backbone.out_proj.conv.weight: \
             [16, 8, 1, 1] -> [16, 16, 1, 1]"
        ),
        "{stderr}"
    );

    // A finished run's folder is not overwritten without --resume.
    let out = Command::new(env!("CARGO_BIN_EXE_matr"))
        .args(&args)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("holds a training run"));
}

#[test]
fn unseen_scene_validation_is_logged_kept_apart_and_selects_best() {
    let tmp = TempDir::new("train-unseen");
    let prepare = |scene: &str| -> String {
        write_seven_scenes(tmp.path(), scene, "seq-01", 30);
        let out = tmp.path().join(format!("prepared-{scene}"));
        matr(&[
            "prepare",
            "--dataset",
            "7scenes",
            "--root",
            tmp.path().join(scene).to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--image-stride",
            "10",
            "--min-overlap",
            "0.3",
            "--no-rescale",
        ]);
        out.to_str().unwrap().to_string()
    };
    let (room, other) = (prepare("room"), prepare("other"));
    let tiny = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/model/tiny.json"),
    )
    .unwrap();
    let preset = tmp.path().join("tiny-train.json");
    std::fs::write(
        &preset,
        tiny.replace("\"max_points_train\": 30000", "\"max_points_train\": 1500")
            .replace("\"max_points_test\": null", "\"max_points_test\": 1500"),
    )
    .unwrap();
    let run = |out: &str, val: &str| {
        let out = tmp.path().join(out);
        let output = Command::new(env!("CARGO_BIN_EXE_matr"))
            .args([
                "train",
                "--data",
                &room,
                "--val-data",
                val,
                "--preset",
                preset.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
                "--epochs",
                "1",
                "--max-pairs",
                "2",
                "--val-pairs",
                "2",
                "--seed",
                "5",
            ])
            .output()
            .unwrap();
        (out, output)
    };
    // A folder whose scene has training pairs is refused before anything is written.
    let (out, output) = run("refused", &room);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success());
    assert!(
        stderr.contains("scene 'room' also has training pairs"),
        "{stderr}"
    );
    assert!(!out.join("log.jsonl").exists());

    let (out, output) = run("ok", &other);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "{stderr}");
    assert!(stderr.contains("of unseen scenes"), "{stderr}");
    let epoch = log_without_times(&out.join("log.jsonl"))
        .into_iter()
        .find(|v| v["kind"] == "epoch")
        .unwrap();
    assert_eq!(
        epoch["unseen_pairs"].as_u64().unwrap() + epoch["unseen_without_loss"].as_u64().unwrap(),
        2
    );
    assert!(
        epoch.get("val_pir").is_some() && epoch.get("unseen_pir").is_some(),
        "{epoch}"
    );
    // Per folder too; with one folder the mean over folders is that folder's figure.
    assert_eq!(
        epoch["unseen_prepared-other"]["rr"], epoch["unseen_rr"],
        "{epoch}"
    );
    assert_eq!(
        epoch["unseen_prepared-other"]["pairs"], epoch["unseen_pairs"],
        "{epoch}"
    );
    assert_eq!(
        epoch["best"], true,
        "the first unseen validation is the best so far"
    );
    // best.npz and the weights record the scenes trained on.
    for file in ["best.npz", "weights.npz"] {
        let model = matr::model::Model::load(&out.join(file), None).unwrap();
        assert_eq!(
            model.trained_scenes,
            Some(vec!["room".to_string()]),
            "{file}"
        );
    }
}
