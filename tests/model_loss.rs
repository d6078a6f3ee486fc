//! The losses against the PyTorch transcription of the reference: the circle loss on the engine's
//! fixtures (`fixtures/autodiff/circle_loss_*`), the coarse and fine losses on
//! `fixtures/model/loss.npz` (`fixtures/reference/gen_loss.py`), values and gradients; and the
//! empty-set guard.

use autodiff::{ParamStore, Tape, Tensor};
use matr::model::loss::{circle_loss, coarse_loss, fine_loss, Circle, FinePairs};
use matr::model::patches::PatchOverlap;
use matr::model::{npz, Preset};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures")
}

fn npy_f32(bytes: &[u8]) -> Tensor {
    let f = npyz::NpyFile::new(bytes).unwrap();
    let shape: Vec<usize> = f.shape().iter().map(|&s| s as usize).collect();
    Tensor::new(&shape, f.into_vec().unwrap()).unwrap()
}

fn npy_mask(path: &Path) -> Vec<bool> {
    let bytes = std::fs::read(path).unwrap();
    let f = npyz::NpyFile::new(&bytes[..]).unwrap();
    f.into_vec::<u8>()
        .unwrap()
        .into_iter()
        .map(|v| v != 0)
        .collect()
}

/// |got − want| ≤ 1e-4·|want| + 1e-5·max|want| per entry (the references are float64 rounded once).
fn assert_close(what: &str, got: &Tensor, want: &Tensor) {
    assert_eq!(got.shape(), want.shape(), "{what}");
    let scale = want.data().iter().fold(0.0f32, |m, v| m.max(v.abs()));
    for (i, (g, w)) in got.data().iter().zip(want.data()).enumerate() {
        assert!(
            (g - w).abs() <= 1e-4 * w.abs() + 1e-5 * scale,
            "{what}[{i}]: {g} vs {w}"
        );
    }
}

#[test]
fn circle_loss_matches_the_engine_fixtures() {
    let cfg = Preset::load("paper-7scenes").unwrap().loss;
    for (case, circle, scaled) in [
        ("circle_loss_coarse", Circle::coarse(&cfg), true),
        ("circle_loss_fine", Circle::fine(&cfg), false),
    ] {
        let dir = root().join("autodiff").join(case);
        let read = |n: &str| npy_f32(&std::fs::read(dir.join(n)).unwrap());
        let (pos, neg) = (
            npy_mask(&dir.join("pos.npy")),
            npy_mask(&dir.join("neg.npy")),
        );
        let scales = scaled.then(|| read("scales.npy"));
        let mut tape = Tape::new();
        let d = tape.input(read("d.npy"));
        let loss = circle_loss(&mut tape, d, &pos, &neg, scales.as_ref(), &circle)
            .unwrap()
            .expect("valid rows and columns");
        let loss = tape.reshape(loss, &[1]).unwrap();
        assert_close(case, tape.value(loss), &read("output.npy"));
        let grads = tape
            .backward_with(loss, read("upstream.npy"), &mut ParamStore::new())
            .unwrap();
        assert_close(
            &format!("{case} grad"),
            grads.wrt(d).unwrap(),
            &read("grad_d.npy"),
        );
    }
}

#[test]
fn empty_sets_give_no_loss() {
    let cfg = Preset::load("paper-7scenes").unwrap().loss;
    let mut tape = Tape::new();
    let d = tape.input(Tensor::full(&[2, 3], 0.5));
    // Positives but no negatives anywhere: no valid row.
    let pos = vec![true, false, false, false, false, false];
    let none = vec![false; 6];
    assert!(
        circle_loss(&mut tape, d, &pos, &none, None, &Circle::fine(&cfg))
            .unwrap()
            .is_none()
    );
    // Valid rows but no column with both: row 0 has a positive (col 0) and a negative (col 1).
    let neg = vec![false, true, false, false, false, false];
    assert!(
        circle_loss(&mut tape, d, &pos, &neg, None, &Circle::fine(&cfg))
            .unwrap()
            .is_none()
    );
    assert!(circle_loss(&mut tape, d, &pos[..5], &neg, None, &Circle::fine(&cfg)).is_err());
}

#[test]
fn coarse_and_fine_losses_match_pytorch() {
    let cfg = Preset::load("paper-7scenes").unwrap().loss;
    let a: HashMap<String, Tensor> = npz::read(&root().join("model/loss.npz"))
        .unwrap()
        .into_iter()
        .map(|(k, v)| (k, npy_f32(&v)))
        .collect();
    let rows = |t: &Tensor, n: usize| -> Vec<Vec<f32>> {
        t.data().chunks(n).map(<[f32]>::to_vec).collect()
    };

    let mut tape = Tape::new();
    let fi = tape.input(a["coarse_img"].clone());
    let fp = tape.input(a["coarse_pcd"].clone());
    let overlaps: Vec<PatchOverlap> = rows(&a["coarse_overlaps"], 4)
        .iter()
        .map(|r| PatchOverlap {
            image_node: r[0] as u32,
            point_node: r[1] as u32,
            ratio_image: r[2],
            ratio_points: r[3],
        })
        .collect();
    let loss = coarse_loss(&mut tape, fi, fp, &overlaps, &cfg)
        .unwrap()
        .expect("a coarse loss");
    // Stored as a one-element array.
    let value = tape.value(loss).clone().reshaped(&[1]).unwrap();
    assert_close("coarse loss", &value, &a["coarse_loss"]);
    let grads = tape.backward(loss, &mut ParamStore::new()).unwrap();
    assert_close(
        "coarse grad img",
        grads.wrt(fi).unwrap(),
        &a["coarse_grad_img"],
    );
    assert_close(
        "coarse grad pcd",
        grads.wrt(fp).unwrap(),
        &a["coarse_grad_pcd"],
    );

    let xyz = |k: &str| {
        rows(&a[k], 3)
            .iter()
            .map(|r| [r[0], r[1], r[2]])
            .collect::<Vec<_>>()
    };
    let rc = |k: &str| {
        rows(&a[k], 2)
            .iter()
            .map(|r| [r[0], r[1]])
            .collect::<Vec<_>>()
    };
    let pairs = FinePairs {
        pixel_points: xyz("fine_pixel_points"),
        pixels: rc("fine_pixels"),
        points: xyz("fine_points"),
        projections: rc("fine_projections"),
    };
    let mut tape = Tape::new();
    let gi = tape.input(a["fine_img"].clone());
    let gp = tape.input(a["fine_pcd"].clone());
    let loss = fine_loss(&mut tape, gi, gp, &pairs, &cfg)
        .unwrap()
        .expect("a fine loss");
    let value = tape.value(loss).clone().reshaped(&[1]).unwrap();
    assert_close("fine loss", &value, &a["fine_loss"]);
    let grads = tape.backward(loss, &mut ParamStore::new()).unwrap();
    assert_close("fine grad img", grads.wrt(gi).unwrap(), &a["fine_grad_img"]);
    assert_close("fine grad pcd", grads.wrt(gp).unwrap(), &a["fine_grad_pcd"]);
}
