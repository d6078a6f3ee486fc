//! The model's parameter names, shapes and counts against the official PyTorch `state_dict`
//! (`fixtures/model/official-weights.tsv`, every name of the reference model at the paper
//! preset), and the weights file format: round trip and every way a file can fail to fit.

use matr::model::{npz, Model, Preset};
use std::path::{Path, PathBuf};

fn official() -> Vec<(String, Vec<usize>)> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/model/official-weights.tsv");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    text.lines()
        .skip(1)
        .map(|l| {
            let f: Vec<&str> = l.split('\t').collect();
            assert_eq!(f.len(), 3, "{l}");
            assert_eq!(f[2], "float32", "{l}");
            (
                f[0].to_string(),
                f[1].split(',').map(|s| s.parse().unwrap()).collect(),
            )
        })
        .collect()
}

#[test]
fn paper_presets_have_exactly_the_official_names_and_shapes() {
    let want = official();
    assert_eq!(want.len(), 389);
    for name in ["paper-7scenes", "paper-rgbdv2"] {
        let model = Model::new(&Preset::load(name).unwrap(), 1);
        let got: Vec<(String, Vec<usize>)> = model
            .weights
            .entries()
            .map(|(n, t, _)| (n.to_string(), t.shape().to_vec()))
            .collect();
        assert_eq!(got.len(), want.len(), "{name}: entry count");
        if let Some(i) = (0..want.len()).find(|&i| got[i] != want[i]) {
            panic!(
                "{name}: entry {i} is {:?}, the official state_dict has {:?}",
                got[i], want[i]
            );
        }
    }
}

/// The reference's image backbone at any widths: every tensor of the paper's (base = output =
/// 128) with each channel dimension scaled to the base width, except `out_proj`'s output, which
/// is the output width (decoder1_2 stays at the base width; `out_proj` maps base → output).
fn reference_image_shapes(base: usize, out: usize) -> Vec<(String, Vec<usize>)> {
    official()
        .into_iter()
        .filter(|(n, _)| n.starts_with("img_backbone."))
        .map(|(n, shape)| {
            let mut shape: Vec<usize> = shape
                .iter()
                .map(|&d| if d >= 128 { d / 128 * base } else { d })
                .collect();
            if n.starts_with("img_backbone.out_proj.") {
                shape[0] = out;
            }
            (n, shape)
        })
        .collect()
}

#[test]
fn image_backbone_follows_the_reference_rule_when_base_and_output_widths_differ() {
    for (base, out) in [(32, 64), (16, 48), (24, 8)] {
        let mut preset = Preset::load("cpu").unwrap();
        preset.image.base_channels = base;
        preset.image.output_channels = out;
        let model = Model::new(&preset, 1);
        let got: Vec<(String, Vec<usize>)> = model
            .weights
            .entries()
            .filter(|(n, _, _)| n.starts_with("img_backbone."))
            .map(|(n, t, _)| (n.to_string(), t.shape().to_vec()))
            .collect();
        let want = reference_image_shapes(base, out);
        assert_eq!(
            got.len(),
            want.len(),
            "base {base}, output {out}: entry count"
        );
        for (g, w) in got.iter().zip(&want) {
            assert_eq!(g, w, "base {base}, output {out}");
        }
    }
    let cpu = Model::new(&Preset::load("cpu").unwrap(), 1);
    let shape = |name: &str| {
        cpu.weights
            .entries()
            .find(|e| e.0 == name)
            .map(|e| e.1.shape().to_vec())
    };
    assert_eq!(
        shape("img_backbone.decoder1_2.1.conv.weight"),
        Some(vec![32, 32, 3, 3])
    );
    assert_eq!(
        shape("img_backbone.out_proj.conv.weight"),
        Some(vec![64, 32, 1, 1])
    );
}

#[test]
fn paper_parameter_count_and_split() {
    let model = Model::new(&Preset::load("paper-7scenes").unwrap(), 1);
    assert_eq!(model.weights.num_parameters(), 31_054_720);
    let per_module = |m: &str| -> usize {
        model
            .parameter_table()
            .iter()
            .filter(|r| r.0 == m)
            .map(|r| r.2)
            .sum()
    };
    assert_eq!(per_module("img_backbone"), 17_588_096);
    assert_eq!(per_module("pcd_backbone"), 6_076_160);
    assert_eq!(per_module("transformer"), 3_649_536);
    assert_eq!(per_module("img_pyramid"), 3_740_928);
    // Buffers: 11 kernel-point sets, not parameters.
    let buffers = model.weights.entries().filter(|e| !e.2).count();
    assert_eq!(buffers, 11);
}

#[test]
fn initialisation_is_seeded() {
    let preset = Preset::load("cpu").unwrap();
    let (a, b, c) = (
        Model::new(&preset, 3),
        Model::new(&preset, 3),
        Model::new(&preset, 4),
    );
    let values = |m: &Model| -> Vec<f32> {
        m.weights
            .entries()
            .flat_map(|e| e.1.data().to_vec())
            .collect()
    };
    assert_eq!(values(&a), values(&b));
    assert_ne!(values(&a), values(&c));
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("matr-weights-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn save_load_round_trip_is_exact_and_self_describing() {
    let dir = scratch("round-trip");
    let mut model = Model::new(&Preset::load("cpu").unwrap(), 9);
    model.neighbor_limits = Some(vec![30, 31, 32, 33]);
    let path = dir.join("w.npz");
    model.save(&path).unwrap();
    assert!(!dir.join("w.npz.partial").exists());
    let back = Model::load(&path, None).unwrap();
    assert_eq!(back.preset, model.preset);
    assert_eq!(back.neighbor_limits, Some(vec![30, 31, 32, 33]));
    let a: Vec<_> = model
        .weights
        .entries()
        .map(|e| (e.0.to_string(), e.1.clone()))
        .collect();
    let b: Vec<_> = back
        .weights
        .entries()
        .map(|e| (e.0.to_string(), e.1.clone()))
        .collect();
    assert_eq!(a, b);
}

/// Rewrites the archive at `path` with `edit` applied to its members.
fn edited(path: &Path, out: &Path, edit: impl FnOnce(&mut Vec<(String, Vec<u8>)>)) {
    let mut members = npz::read(path).unwrap();
    edit(&mut members);
    npz::write(out, &members).unwrap();
}

fn load_err(path: &Path, preset: Option<&str>) -> String {
    match Model::load(path, preset) {
        Ok(_) => panic!("loading {} should fail", path.display()),
        Err(e) => e.to_string(),
    }
}

#[test]
fn mismatching_files_are_refused_with_the_first_mismatch() {
    let dir = scratch("mismatch");
    let model = Model::new(&Preset::load("cpu").unwrap(), 9);
    let good = dir.join("good.npz");
    model.save(&good).unwrap();
    let first = "img_backbone.encoder1.conv.weight";

    let missing = dir.join("missing.npz");
    edited(&good, &missing, |m| m.retain(|(n, _)| n != first));
    let e = load_err(&missing, None);
    assert!(
        e.contains("missing tensor") && e.contains(first) && e.contains("missing.npz"),
        "{e}"
    );

    let unknown = dir.join("unknown.npz");
    edited(&good, &unknown, |m| {
        let extra = m[0].1.clone();
        m.push(("head.extra".into(), extra));
    });
    let e = load_err(&unknown, None);
    assert!(e.contains("unknown tensor 'head.extra'"), "{e}");

    // A cpu file read as paper-7scenes: the first tensor's shape differs.
    let e = load_err(&good, Some("paper-7scenes"));
    assert!(
        e.contains(first)
            && e.contains("[128, 1, 7, 7]")
            && e.contains("[32, 1, 7, 7]")
            && e.contains("paper-7scenes"),
        "{e}"
    );

    // float64 instead of float32.
    let f64_file = dir.join("f64.npz");
    edited(&good, &f64_file, |m| {
        let i = m.iter().position(|(n, _)| n == first).unwrap();
        let mut bytes = Vec::new();
        let n = 32 * 49;
        {
            use npyz::WriterBuilder;
            let mut w = npyz::WriteOptions::new()
                .default_dtype()
                .shape(&[32, 1, 7, 7])
                .writer(&mut bytes)
                .begin_nd()
                .unwrap();
            w.extend((0..n).map(|_| 0.0f64)).unwrap();
            w.finish().unwrap();
        }
        m[i].1 = bytes;
    });
    let e = load_err(&f64_file, None);
    assert!(e.contains(first) && e.contains("float32"), "{e}");

    let no_config = dir.join("no-config.npz");
    edited(&good, &no_config, |m| m.retain(|(n, _)| n != "matr_config"));
    let e = load_err(&no_config, None);
    assert!(
        e.contains("no-config.npz") && e.contains("its preset must be given"),
        "{e}"
    );
    // The library names no flag; the commands do.
    let cli = std::process::Command::new(env!("CARGO_BIN_EXE_matr"))
        .args(["info", "--weights"])
        .arg(&no_config)
        .output()
        .unwrap();
    let cli_err = String::from_utf8_lossy(&cli.stderr);
    assert!(
        !cli.status.success() && cli_err.contains("pass --preset NAME"),
        "{cli_err}"
    );
    Model::load(&no_config, Some("cpu")).expect("a converted checkpoint loads with a preset");

    let truncated = dir.join("truncated.npz");
    let bytes = std::fs::read(&good).unwrap();
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    let e = load_err(&truncated, None);
    assert!(e.contains("truncated.npz"), "{e}");

    let e = load_err(&dir.join("absent.npz"), None);
    assert!(e.contains("absent.npz"), "{e}");
}
