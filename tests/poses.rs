//! `matr prepare --dataset poses` (a capture of one's own) and negative focal lengths (the
//! generic and the TUM reader): labels against independent computations on scenes rendered
//! here, and the loader's resize of a non-4:3 image.

mod data_support;

use data_support::*;
use matr::data::loader::{load_sample, LoaderConfig, PreparedDataset};
use matr::eval::prepare_sample;
use matr::model::preset::Preset;
use nalgebra::{Matrix4, Rotation3, Unit, Vector3};
use serde_json::Value;
use std::path::Path;

fn read_jsonl(path: &Path) -> Vec<Value> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

fn rows(v: &Value) -> [[f64; 4]; 4] {
    std::array::from_fn(|r| std::array::from_fn(|c| v[r][c].as_f64().unwrap()))
}

/// A camera motion that no axis mirror maps onto itself: a turn about a tilted axis and a
/// drift with a vertical part.
fn general_pose(i: usize) -> Matrix4<f64> {
    let axis = Unit::new_normalize(Vector3::new(0.3, 1.0, 0.4));
    let r = Rotation3::from_axis_angle(&axis, 0.3 + 0.015 * i as f64);
    let t = Vector3::new(-0.2 + 0.004 * i as f64, 0.1 - 0.006 * i as f64, -0.3);
    let mut m = Matrix4::identity();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(r.matrix());
    m.fixed_view_mut::<3, 1>(0, 3).copy_from(&t);
    m
}

/// The median |Z − depth| of `cloud` moved by `cloud_to_image` and projected with `k` (nearest
/// pixel) onto the valid pixels of `mm` (`w × h`).
fn median_gap(
    cloud: &[[f32; 3]],
    cloud_to_image: &Matrix4<f64>,
    k: [f64; 4],
    w: u32,
    h: u32,
    mm: &[u16],
) -> f64 {
    let mut gaps: Vec<f64> = cloud
        .iter()
        .filter_map(|p| {
            let q = apply(cloud_to_image, [p[0] as f64, p[1] as f64, p[2] as f64]);
            let (col, row) = (
                (k[0] * q[0] / q[2] + k[2]).round(),
                (k[1] * q[1] / q[2] + k[3]).round(),
            );
            if q[2] <= 0.0 || col < 0.0 || row < 0.0 || col >= w as f64 || row >= h as f64 {
                return None;
            }
            let d = mm[row as usize * w as usize + col as usize];
            (d != 0 && d != u16::MAX && d <= 6000).then(|| (q[2] - d as f64 / 1000.0).abs())
        })
        .collect();
    assert!(
        gaps.len() > 100,
        "only {} points on valid depth",
        gaps.len()
    );
    gaps.sort_by(f64::total_cmp);
    gaps[gaps.len() / 2]
}

fn write_k(path: &Path, k: [f64; 4]) {
    std::fs::write(
        path,
        format!("{} 0 {}\n0 {} {}\n0 0 1\n", k[0], k[2], k[1], k[3]),
    )
    .unwrap();
}

/// Pose line of `m`: a row-major 4×4, or its 3×4 top when `twelve`.
fn matrix_line(m: &Matrix4<f64>, twelve: bool) -> String {
    let rows = if twelve { 3 } else { 4 };
    let values: Vec<String> = (0..rows)
        .flat_map(|r| (0..4).map(move |c| (r, c)))
        .map(|(r, c)| format!("{:.17e}", m[(r, c)]))
        .collect();
    values.join(" ")
}

/// A 96×64 capture (the HoloLens' 3:2) in the reader's default layout, frame stems 3, 5, 7, …
/// (numbered files with gaps), poses as 4×4 and 3×4 lines alternately.
#[test]
fn a_three_by_two_capture_prepares_and_loads_with_scaled_intrinsics() {
    let (w, h) = (96u32, 64u32);
    let k = [90.0, 91.0, 47.3, 31.6];
    let tmp = TempDir::new("poses-32");
    let root = tmp.path().join("capture");
    std::fs::create_dir_all(root.join("images")).unwrap();
    std::fs::create_dir_all(root.join("depth")).unwrap();
    write_k(&root.join("K.txt"), k);
    let mut poses = String::from("# camera-to-world\n");
    let frames = 30;
    for i in 0..frames {
        let (mm, rgb) = render_with(&pose(i), w, h, k);
        let stem = format!("{:05}", 3 + 2 * i);
        write_rgb(&root.join(format!("images/{stem}.png")), &rgb, w, h);
        write_depth(&root.join(format!("depth/{stem}.png")), &mm, w, h);
        poses.push_str(&matrix_line(&pose(i), i % 2 == 1));
        poses.push('\n');
    }
    std::fs::write(root.join("poses.txt"), poses).unwrap();
    let out = tmp.path().join("out");
    let (ok, err) = try_prepare(&root, &out, &["--dataset", "poses", "--image-stride", "5"]);
    assert!(ok, "{err}");
    assert!(err.contains("capture/capture: label check passed"), "{err}");
    let records = read_jsonl(&out.join("metadata.jsonl"));
    assert!(records.len() >= 3, "{} pairs", records.len());
    for r in &records {
        assert_eq!(r["intrinsics"], serde_json::json!(k));
        let frame = r["image_frame"].as_u64().unwrap() as usize;
        assert_eq!(
            (frame - 3) % 10,
            0,
            "frames are numbered by their stems: {frame}"
        );
        let i = (frame - 3) / 2;
        let expected = pose(i).try_inverse().unwrap() * pose(0);
        assert!(
            (mat4(&rows(&r["cloud_to_image"])) - expected).amax() < 1e-9,
            "{}",
            r["id"]
        );
    }

    // The loader keeps the 96×64 frame; a 64×48 model input scales x by 2/3 and y by 3/4.
    let dataset = PreparedDataset::open(&out).unwrap();
    let mut preset = Preset::load("cpu").unwrap();
    preset.image.width = 64;
    preset.image.height = 48;
    let limits = preset.default_neighbor_limits.clone();
    for index in 0..dataset.records.len() {
        let sample = load_sample(&dataset, index, &LoaderConfig::evaluation(None), 0).unwrap();
        assert_eq!((sample.width, sample.height), (96, 64));
        let input = prepare_sample(&preset, &sample, &limits).unwrap();
        let (sx, sy) = (64.0 / 96.0, 48.0 / 64.0);
        let scaled = [
            k[0] * sx,
            k[1] * sy,
            (k[2] + 0.5) * sx - 0.5,
            (k[3] + 0.5) * sy - 0.5,
        ];
        for (a, b) in input.image.intrinsics.iter().zip(scaled) {
            assert!(
                (*a as f64 - b).abs() < 1e-4,
                "{:?} vs {scaled:?}",
                input.image.intrinsics
            );
        }
        // The labels still hold at the input size: the cloud lands on the resized depth.
        let depth = input.depth_image(&preset).unwrap();
        let truth = sample.transform.to_matrix();
        let at_input = median_gap(&sample.points, &truth, scaled, 64, 48, &depth.mm);
        assert!(
            at_input < 0.01,
            "pair {index}: {at_input} m at the input size"
        );
        // …and only with the intrinsics scaled per axis: one factor for both is visibly off.
        let uniform = [
            k[0] * sx,
            k[1] * sx,
            (k[2] + 0.5) * sx - 0.5,
            (k[3] + 0.5) * sx - 0.5,
        ];
        let wrong = median_gap(&sample.points, &truth, uniform, 64, 48, &depth.mm);
        assert!(
            wrong > 2.0 * at_input.max(0.002),
            "pair {index}: {wrong} vs {at_input}"
        );
    }
}

/// Frames rendered through fy < 0 (the camera's y axis up the image, as ICL-NUIM publishes it),
/// read by the generic reader (K file with −fy) and by the TUM reader (an ICL-NUIM-like folder:
/// depth-first associations, a `.gt.freiburg` ground truth, `--intrinsics` with −fy).
#[test]
fn negative_fy_gives_correct_labels_with_both_readers() {
    let (w, h) = (96u32, 72u32);
    let given = [100.0, -100.0, 47.5, 35.5];
    let standard = [100.0, 100.0, 47.5, 35.5];
    let frames = 30;
    let tmp = TempDir::new("poses-negfy");
    let capture = tmp.path().join("capture");
    let icl = tmp.path().join("icl");
    for dir in [
        capture.join("images"),
        capture.join("depth"),
        icl.join("rgb"),
        icl.join("depth"),
    ] {
        std::fs::create_dir_all(dir).unwrap();
    }
    write_k(&capture.join("K.txt"), given);
    let (mut poses, mut associations, mut gt) = (String::new(), String::new(), String::new());
    for i in 0..frames {
        let m = general_pose(i);
        let (mm, rgb) = render_with(&m, w, h, given);
        write_rgb(&capture.join(format!("images/{i}.png")), &rgb, w, h);
        write_depth(&capture.join(format!("depth/{i}.png")), &mm, w, h);
        poses.push_str(&matrix_line(&m, false));
        poses.push('\n');
        write_rgb(&icl.join(format!("rgb/{i}.png")), &rgb, w, h);
        let units: Vec<u16> = mm.iter().map(|&d| d * 5).collect();
        write_depth(&icl.join(format!("depth/{i}.png")), &units, w, h);
        associations.push_str(&format!("{i} depth/{i}.png {i} rgb/{i}.png\n"));
        let fields = tum_pose_fields(&m).map(|v| v.to_string()).join(" ");
        gt.push_str(&format!("{i} {fields}\n"));
    }
    std::fs::write(capture.join("poses.txt"), poses).unwrap();
    std::fs::write(icl.join("associations.txt"), associations).unwrap();
    std::fs::write(icl.join("scene.gt.freiburg"), gt).unwrap();

    let mirror = Matrix4::from_diagonal(&nalgebra::Vector4::new(1.0, -1.0, 1.0, 1.0));
    let runs: [(&Path, Vec<&str>); 2] = [
        (&capture, vec!["--dataset", "poses"]),
        (
            &icl,
            vec![
                "--dataset",
                "tum",
                "--ground-truth",
                "scene.gt.freiburg",
                "--intrinsics",
                "100,-100,47.5,35.5",
            ],
        ),
    ];
    for (root, flags) in &runs {
        let mut args = flags.clone();
        args.extend(["--image-stride", "6"]);
        let out = root.with_extension("out");
        let (ok, err) = try_prepare(root, &out, &args);
        assert!(ok, "{}: {err}", root.display());
        assert!(err.contains("fy < 0: y axis mirrored"), "{err}");
        let records = read_jsonl(&out.join("metadata.jsonl"));
        assert!(
            records.len() >= 3,
            "{}: {} pairs",
            root.display(),
            records.len()
        );
        for r in &records {
            assert_eq!(r["intrinsics"], serde_json::json!(standard));
            // TUM frames are numbered by rank, which is the render index here too.
            let i = r["image_frame"].as_u64().unwrap() as usize;
            let expected =
                mirror * general_pose(i).try_inverse().unwrap() * general_pose(0) * mirror;
            let got = mat4(&rows(&r["cloud_to_image"]));
            assert!(
                (got - expected).amax() < 1e-6,
                "{}: {got} vs {expected}",
                r["id"]
            );
            // The labels mean what they say: the fragment lands on the image's depth.
            let (dw, dh, mm) = read_depth_mm(&out.join(r["depth"].as_str().unwrap()));
            let cloud = read_cloud(&out.join(r["cloud"].as_str().unwrap()));
            // (Within a pixel's depth change at this size: 2 cm across a pixel at 2 m.)
            let gap = median_gap(&cloud, &got, standard, dw, dh, &mm);
            assert!(gap < 0.006, "{}: median gap {gap} m", r["id"]);
            // The poses taken as they are, unmirrored, miss by far more.
            let unmirrored = general_pose(i).try_inverse().unwrap() * general_pose(0);
            if i != 0 {
                let off = median_gap(&cloud, &unmirrored, standard, dw, dh, &mm);
                assert!(off > 4.0 * gap.max(0.002), "{}: {off} vs {gap}", r["id"]);
            }
        }
    }

    // Ignoring the sign is caught by the label check, naming the sequence and the figure.
    let out = tmp.path().join("unsigned");
    let (ok, err) = try_prepare(
        &icl,
        &out,
        &[
            "--dataset",
            "tum",
            "--ground-truth",
            "scene.gt.freiburg",
            "--intrinsics",
            "100,100,47.5,35.5",
        ],
    );
    let last = err.trim().lines().last().unwrap_or_default();
    assert!(
        !ok && last.contains("label check failed for icl/icl"),
        "{err}"
    );
    assert!(last.contains("bar 20 mm"), "{last}");
    assert!(!out.exists());
}

/// The cabinet layout: differently named image and depth files paired by rank, TUM pose lines.
#[test]
fn files_paired_by_order_and_tum_pose_lines() {
    let tmp = TempDir::new("poses-order");
    let root = tmp.path().join("cab");
    std::fs::create_dir_all(root.join("raw")).unwrap();
    std::fs::create_dir_all(root.join("d")).unwrap();
    let mut lines = String::new();
    for i in 0..26 {
        let (mm, rgb) = render(i);
        write_rgb(
            &root.join(format!("raw/{i:04}_rgb_raw.png")),
            &rgb,
            WIDTH,
            HEIGHT,
        );
        write_depth(
            &root.join(format!("d/{i:04}_depth_raw.png")),
            &mm.iter().map(|d| d * 5).collect::<Vec<_>>(),
            WIDTH,
            HEIGHT,
        );
        let m = pose(i);
        let fields = tum_pose_fields(&m).map(|v| v.to_string()).join("\t");
        lines.push_str(&format!("{}\t{fields}\t\n", 100.5 + i as f64));
    }
    std::fs::write(root.join("truth.txt"), lines).unwrap();
    let common = [
        "--dataset",
        "poses",
        "--images",
        "raw",
        "--depths",
        "d",
        "--poses",
        "truth.txt",
        "--poses-format",
        "tum",
        "--depth-scale",
        "5000",
        "--intrinsics",
        "150,150,80,60",
    ];
    // By stem the files do not pair: the error names the missing depth and the way out.
    let out = tmp.path().join("out");
    let (ok, err) = try_prepare(&root, &out, &common);
    assert!(
        !ok && err.contains("0000_rgb_raw.png") && err.contains("--match order"),
        "{err}"
    );
    let mut args = common.to_vec();
    args.extend(["--match", "order", "--image-stride", "5"]);
    let (ok, err) = try_prepare(&root, &out, &args);
    assert!(ok, "{err}");
    let records = read_jsonl(&out.join("metadata.jsonl"));
    assert!(!records.is_empty());
    for r in &records {
        let i = r["image_frame"].as_u64().unwrap() as usize;
        assert_eq!(r["image_timestamp"].as_f64().unwrap(), 100.5 + i as f64);
        let expected = pose(i).try_inverse().unwrap() * pose(0);
        assert!((mat4(&rows(&r["cloud_to_image"])) - expected).amax() < 1e-9);
    }
    // The same poses read as world-to-camera: refused by the label check.
    let mut args = common.to_vec();
    args.extend(["--match", "order", "--pose-direction", "world-to-camera"]);
    let out = tmp.path().join("inverted");
    let (ok, err) = try_prepare(&root, &out, &args);
    assert!(
        !ok && err
            .trim()
            .lines()
            .last()
            .unwrap()
            .contains("label check failed for cab/cab"),
        "{err}"
    );
    assert!(!out.exists());
    // A pose missing: one line naming the file and both counts.
    let text = std::fs::read_to_string(root.join("truth.txt")).unwrap();
    std::fs::write(
        root.join("truth.txt"),
        text.lines().skip(1).collect::<Vec<_>>().join("\n"),
    )
    .unwrap();
    let (ok, err) = try_prepare(&root, &out, &args);
    assert!(
        !ok && err.contains("truth.txt") && err.contains("25 poses for 26 images"),
        "{err}"
    );
}
