//! Parity of the network with our PyTorch implementation of the reference model
//! (`fixtures/reference/gen_model.py`, tiny preset `fixtures/model/tiny.json`): on a real grey
//! crop and ~700 real points of the 7-Scenes sample with their pyramid, every block's output of
//! the image backbone, the point backbone, the fusion transformer and the patch pyramid, and the
//! gradient of a fixed scalar of the outputs with respect to every parameter. The weights file
//! is a plain `numpy.savez` of the PyTorch state_dict, loaded as a converted checkpoint.

use autodiff::{Tape, Tensor, Var};
use matr::model::{npz, FinePixels, Model, PointGraph};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

fn dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/model/tiny")
}

/// The arrays of an `.npz`: float arrays as tensors, integer arrays as i64.
struct Arrays {
    floats: BTreeMap<String, Tensor>,
    ints: BTreeMap<String, (Vec<usize>, Vec<i64>)>,
}

fn arrays(name: &str) -> Arrays {
    let path = dir().join(name);
    let mut out = Arrays {
        floats: BTreeMap::new(),
        ints: BTreeMap::new(),
    };
    for (key, bytes) in npz::read(&path).unwrap_or_else(|e| panic!("{e}")) {
        let file = npyz::NpyFile::new(&bytes[..]).unwrap();
        let shape: Vec<usize> = file.shape().iter().map(|&s| s as usize).collect();
        let npyz::DType::Plain(t) = file.dtype() else {
            panic!("{key}: structured dtype")
        };
        assert!(
            matches!(file.order(), npyz::Order::C),
            "{name}/{key}: not C order"
        );
        match t.type_char() {
            npyz::TypeChar::Float => {
                let data: Vec<f32> = file.into_vec().unwrap();
                out.floats.insert(key, Tensor::new(&shape, data).unwrap());
            }
            _ => {
                let data: Vec<i64> = match t.size_field() {
                    4 => file
                        .into_vec::<i32>()
                        .unwrap()
                        .into_iter()
                        .map(i64::from)
                        .collect(),
                    _ => file.into_vec().unwrap(),
                };
                out.ints.insert(key, (shape, data));
            }
        }
    }
    out
}

fn table(inputs: &Arrays, name: &str) -> (Arc<[u32]>, usize) {
    let (shape, data) = &inputs.ints[name];
    (
        data.iter().map(|&i| i as u32).collect::<Vec<_>>().into(),
        shape[1],
    )
}

fn graph(inputs: &Arrays) -> PointGraph {
    let points = (0..4)
        .map(|l| {
            let t = &inputs.floats[&format!("points_{l}")];
            t.data()
                .chunks_exact(3)
                .map(|c| [c[0], c[1], c[2]])
                .collect()
        })
        .collect();
    PointGraph {
        points,
        neighbors: (0..4)
            .map(|l| table(inputs, &format!("neighbors_{l}")))
            .collect(),
        subsampling: (0..3)
            .map(|l| table(inputs, &format!("subsampling_{l}")))
            .collect(),
        upsampling: (0..3)
            .map(|l| table(inputs, &format!("upsampling_{l}")))
            .collect(),
    }
}

/// The tiny model (weights loaded as a converted checkpoint, with the preset file), its inputs
/// and their graph.
fn tiny() -> (Model, Arrays, PointGraph) {
    let preset = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/model/tiny.json");
    let model = Model::load(&dir().join("weights.npz"), Some(preset.to_str().unwrap()))
        .unwrap_or_else(|e| panic!("{e}"));
    let inputs = arrays("inputs.npz");
    let graph = graph(&inputs);
    (model, inputs, graph)
}

/// `|got − want| ≤ rel·|want| + abs·max|want|`: relative for ordinary entries, relative to the
/// tensor's scale for entries that are small by cancellation.
fn check(what: &str, got: &Tensor, want: &Tensor, rel: f32, abs: f32) -> Result<(), String> {
    if got.shape() != want.shape() {
        return Err(format!(
            "{what}: shape {:?}, expected {:?}",
            got.shape(),
            want.shape()
        ));
    }
    let scale = want.data().iter().fold(0.0f32, |m, v| m.max(v.abs()));
    let mut worst = (0.0f32, 0usize);
    for (i, (g, w)) in got.data().iter().zip(want.data()).enumerate() {
        let ratio = (g - w).abs() / (rel * w.abs() + abs * scale + f32::MIN_POSITIVE);
        let ratio = if ratio.is_nan() { f32::INFINITY } else { ratio };
        if ratio > worst.0 {
            worst = (ratio, i);
        }
    }
    if worst.0 > 1.0 {
        let i = worst.1;
        return Err(format!(
            "{what}: entry {i} is {}, expected {} ({:.1}× the tolerance; scale {scale})",
            got.data()[i],
            want.data()[i],
            worst.0
        ));
    }
    Ok(())
}

#[test]
fn tiny_model_matches_pytorch_forward_and_gradients() {
    let (model, inputs, graph) = tiny();
    let want = arrays("outputs.npz").floats;
    let want_grads = arrays("grads.npz").floats;
    let w = &model.weights;

    let mut tape = Tape::new();
    let image = tape.constant(inputs.floats["image"].clone());
    let img = model
        .image
        .forward(&mut tape, w, image, FinePixels::All)
        .unwrap();
    let pcd = model.point.forward(&mut tape, w, &graph).unwrap();
    let fused = model
        .transformer
        .forward(&mut tape, w, img.l4, pcd.stages[3], &graph.points[3])
        .unwrap();
    let nodes = model.pyramid.forward(&mut tape, w, fused.image).unwrap();

    let mut named: Vec<(String, Var)> = vec![
        ("img.e1".into(), img.e1),
        ("img.e2".into(), img.e2),
        ("img.e3".into(), img.e3),
        ("img.e4".into(), img.e4),
        ("img.l4".into(), img.l4),
        ("img.l3".into(), img.l3),
        ("img.l2".into(), img.l2),
        ("img.f_img".into(), img.f_img),
        ("pcd.f_pcd".into(), pcd.f_pcd),
        ("fusion.image".into(), fused.image),
        ("fusion.points".into(), fused.points),
        ("pyramid.nodes".into(), nodes),
    ];
    let block_names = [
        "encoder1_1",
        "encoder1_2",
        "encoder2_1",
        "encoder2_2",
        "encoder2_3",
        "encoder3_1",
        "encoder3_2",
        "encoder3_3",
        "encoder4_1",
        "encoder4_2",
        "encoder4_3",
    ];
    named.extend(
        block_names
            .iter()
            .zip(&pcd.blocks)
            .map(|(n, v)| (format!("pcd.{n}"), *v)),
    );
    named.extend((0..4).map(|i| (format!("pcd.s{}", i + 1), pcd.stages[i])));
    named.extend(
        ["decoder3", "decoder2", "decoder1"]
            .iter()
            .zip(pcd.decoders)
            .map(|(n, v)| (format!("pcd.{n}"), v)),
    );
    for (b, (ti, tp)) in fused.blocks.iter().enumerate() {
        named.push((format!("fusion.block{b}.image"), *ti));
        named.push((format!("fusion.block{b}.points"), *tp));
    }
    let mut failures = Vec::new();
    let mut checked = 0;
    for (name, v) in &named {
        let reference = want
            .get(name)
            .unwrap_or_else(|| panic!("no reference output {name}"));
        // Forward values: 1e-4 relative, with 1e-5 of the tensor's scale for entries that
        // cancel (GroupNorm outputs near zero); the reference is float64 rounded once.
        if let Err(e) = check(name, tape.value(*v), reference, 1e-4, 1e-5) {
            failures.push(e);
        }
        checked += 1;
    }
    let expected_outputs = want
        .keys()
        .filter(|k| !k.starts_with("u_") && *k != "loss")
        .count();
    assert_eq!(
        checked, expected_outputs,
        "every reference output is compared"
    );

    // L = Σ_k sum(output_k · u_k), as in the generator.
    let mut loss: Option<Var> = None;
    for name in [
        "img.l4",
        "img.f_img",
        "pcd.s4",
        "pcd.f_pcd",
        "fusion.points",
        "pyramid.nodes",
    ] {
        let v = named.iter().find(|(n, _)| n == name).unwrap().1;
        let u = tape.constant(want[&format!("u_{name}")].clone());
        let p = tape.mul(v, u).unwrap();
        let s = tape.sum(p, &[], false).unwrap();
        loss = Some(match loss {
            Some(l) => tape.add(l, s).unwrap(),
            None => s,
        });
    }
    let loss = loss.unwrap();
    let got_loss = tape.value(loss).data()[0];
    let want_loss = want["loss"].data()[0];
    if (got_loss - want_loss).abs() > 1e-4 * want_loss.abs() {
        failures.push(format!("loss {got_loss}, expected {want_loss}"));
    }
    let mut store = model.weights.params.clone();
    tape.backward(loss, &mut store).unwrap();
    assert_eq!(
        want_grads.len(),
        store.len(),
        "a reference gradient for every parameter"
    );
    for id in store.ids() {
        let name = store.name(id).to_string();
        let reference = want_grads
            .get(&name)
            .unwrap_or_else(|| panic!("no reference gradient for {name}"));
        if let Some(layer) = name.strip_suffix("k_token_layer.bias") {
            // Exactly zero in exact arithmetic (softmax is invariant to a per-row shift of the
            // scores, which is all a key bias adds), so the reference is float64 round-off and
            // ours float32 round-off: both must be tiny against the key weights' gradient.
            let weight_scale = store
                .grad(store.find(&format!("{layer}k_token_layer.weight")).unwrap())
                .data()
                .iter()
                .fold(0.0f32, |m, v| m.max(v.abs()));
            let max_abs = |t: &Tensor| t.data().iter().fold(0.0f32, |m, v| m.max(v.abs()));
            assert!(max_abs(reference) < 1e-12, "{name}: reference not zero");
            if max_abs(store.grad(id)) > 1e-5 * weight_scale {
                failures.push(format!(
                    "{name}: {} is not ≈ 0 (key weights' gradient scale {weight_scale})",
                    max_abs(store.grad(id))
                ));
            }
            continue;
        }
        // Gradients: 1e-4 relative plus 1e-4 of the tensor's scale. They sum over every pixel
        // and point, through up to 60 layers, so entries far below the tensor's largest are
        // differences of large terms; 1e-4 of the scale is ~20 float32 roundings of it.
        if let Err(e) = check(
            &format!("grad {name}"),
            store.grad(id),
            reference,
            1e-4,
            1e-4,
        ) {
            failures.push(e);
        }
    }
    assert!(
        failures.is_empty(),
        "{} mismatches:\n{}",
        failures.len(),
        failures.join("\n")
    );
}

/// An inference tape frees intermediates as it goes; the outputs must be the same bits as on a
/// training tape (and no freed value may be read again).
#[test]
fn inference_tape_gives_the_same_outputs() {
    let (model, inputs, graph) = tiny();
    let run = |mut tape: Tape| -> Vec<Tensor> {
        let image = tape.constant(inputs.floats["image"].clone());
        let img = model
            .image
            .forward(&mut tape, &model.weights, image, FinePixels::All)
            .unwrap();
        let pcd = model
            .point
            .forward(&mut tape, &model.weights, &graph)
            .unwrap();
        [img.l4, img.f_img, pcd.stages[3], pcd.f_pcd]
            .iter()
            .map(|&v| tape.value(v).clone())
            .collect()
    };
    assert_eq!(run(Tape::inference()), run(Tape::new()));
}

/// The whole model at the tiny preset on a real pair (a 48×64 crop with its depth, the points
/// around it in their own frame, a non-identity transform): overlaps, both losses and the
/// gradient of their sum for every parameter (training), then coarse and fine matching.
#[test]
fn whole_model_matches_pytorch_losses_gradients_and_matches() {
    use matr::model::network::{forward_eval, forward_train, FineMap, PairInput};
    let (model, inputs, graph) = tiny();
    let train = arrays("train.npz");
    let eval = arrays("eval.npz");
    let want_grads = arrays("grads_train.npz").floats;
    let k: [f32; 4] = inputs.floats["intrinsics"].data().try_into().unwrap();
    let t: [f32; 16] = inputs.floats["transform"].data().try_into().unwrap();
    let (_, samples) = &inputs.ints["samples"];
    let samples: Vec<(u32, u32)> = samples
        .chunks(2)
        .map(|p| (p[0] as u32, p[1] as u32))
        .collect();
    let pair = PairInput {
        image: inputs.floats["image"].data(),
        depth_mm: Some(inputs.floats["depth"].data()),
        intrinsics: k,
        graph: &graph,
        transform: Some(t),
    };

    // A sampled pair outside the image or the cloud is the caller's error, named as such
    // before any network runs.
    let n0 = graph.points[0].len() as u32;
    for bad in [(pair.image.len() as u32, 0), (0, n0)] {
        let err = forward_train(&mut Tape::new(), &model, &pair, &[bad])
            .err()
            .map(|e| e.to_string());
        assert!(
            err.as_deref()
                .is_some_and(|e| e.contains("ground-truth pair")),
            "{bad:?}: {err:?}"
        );
    }

    let mut tape = Tape::new();
    let step = forward_train(&mut tape, &model, &pair, &samples)
        .unwrap()
        .expect("both losses exist");
    let ints = |a: &Arrays, k: &str| a.ints[k].1.clone();
    let got_pairs: Vec<(i64, i64)> = step
        .overlaps
        .iter()
        .map(|o| (o.image_node as i64, o.point_node as i64))
        .collect();
    let want_pairs: Vec<(i64, i64)> = ints(&train, "overlap_image_node")
        .into_iter()
        .zip(ints(&train, "overlap_point_node"))
        .collect();
    assert_eq!(got_pairs, want_pairs, "overlapping patch pairs");
    for (o, (a, b)) in step.overlaps.iter().zip(
        train.floats["overlap_ratio_image"]
            .data()
            .iter()
            .zip(train.floats["overlap_ratio_points"].data()),
    ) {
        assert_eq!(
            (o.ratio_image, o.ratio_points),
            (*a, *b),
            "overlap ratios (same float32 operations)"
        );
    }
    for (name, got) in [("coarse_loss", step.coarse), ("fine_loss", step.fine)] {
        let want = train.floats[name].data()[0];
        assert!(
            (got - want).abs() <= 1e-4 * want.abs(),
            "{name}: {got} vs {want}"
        );
    }
    let mut store = model.weights.params.clone();
    tape.backward(step.loss, &mut store).unwrap();
    let mut failures = Vec::new();
    for id in store.ids() {
        let name = store.name(id).to_string();
        let reference = &want_grads[&name];
        if name.ends_with("k_token_layer.bias") {
            continue; // exactly zero in exact arithmetic (see the test above)
        }
        // As above: 1e-4 relative plus 1e-4 of the tensor's scale.
        if let Err(e) = check(
            &format!("grad {name}"),
            store.grad(id),
            reference,
            1e-4,
            1e-4,
        ) {
            failures.push(e);
        }
    }
    assert!(
        failures.is_empty(),
        "{} mismatches:\n{}",
        failures.len(),
        failures.join("\n")
    );

    // F_img at the patches' pixels only (the default) and everywhere give the same matches.
    let out = forward_eval(&mut Tape::inference(), &model, &pair, FineMap::Patches).unwrap();
    let full = forward_eval(&mut Tape::inference(), &model, &pair, FineMap::Full).unwrap();
    assert_eq!(out.coarse, full.coarse, "coarse pairs, full F_img");
    assert_eq!(out.fine.len(), full.fine.len(), "fine matches, full F_img");
    for (a, b) in out.fine.iter().zip(&full.fine) {
        assert_eq!(
            (a.pixel, a.point),
            (b.pixel, b.point),
            "fine match, full F_img"
        );
        // The same sums in another order (a gathered window against the convolution's shifted
        // GEMMs): float32 round-off of unit vectors.
        assert!(
            (a.score - b.score).abs() < 1e-5,
            "score {} vs {}",
            a.score,
            b.score
        );
    }
    let coarse: Vec<(i64, i64)> = out
        .coarse
        .iter()
        .map(|c| (c.image_node as i64, c.point_node as i64))
        .collect();
    let want: Vec<(i64, i64)> = ints(&eval, "coarse_image")
        .into_iter()
        .zip(ints(&eval, "coarse_point"))
        .collect();
    assert_eq!(coarse, want, "coarse pairs");
    let fine: Vec<(i64, i64, i64)> = out
        .fine
        .iter()
        .map(|f| (f.pixel[0] as i64, f.pixel[1] as i64, f.point as i64))
        .collect();
    let pix = ints(&eval, "fine_pixel");
    let want: Vec<(i64, i64, i64)> = pix
        .chunks(2)
        .zip(ints(&eval, "fine_point"))
        .map(|(p, q)| (p[0], p[1], q))
        .collect();
    assert_eq!(fine, want, "fine correspondences");
    for (f, s) in out.fine.iter().zip(eval.floats["fine_score"].data()) {
        assert!((f.score - s).abs() < 1e-5, "fine score {} vs {s}", f.score);
    }
}
