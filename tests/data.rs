//! Readers and colour handling against independent references.

mod data_support;
mod shared_data;

use data_support::*;
use image::{DynamicImage, GrayImage, Rgb, RgbImage, Rgba, RgbaImage};
use matr::data::colour::{grayscale, remove_mean, seven_scenes_zoom, zoom_about};
use matr::data::sequence::{find_seven_scenes_sequences, read_pose_txt};
use matr::data::DataError;

/// Bilinear interpolation reproduces linear functions exactly, so zooming an image whose channels
/// are linear in (row, col) must give the linear function at the sampling position
/// cx + (u′ − cx)·525/585 (rows alike), rounded.
#[test]
fn zoom_samples_where_spec_says() {
    let (w, h) = (200u32, 100u32);
    let img = RgbImage::from_fn(w, h, |u, v| Rgb([u as u8, (2 * v) as u8, (255 - u) as u8]));
    let (cx, cy) = (97.3, 51.0);
    let out = seven_scenes_zoom(&img, cx, cy);
    let s = 525.0 / 585.0;
    let mut compared = 0;
    for v in 0..h {
        for u in 0..w {
            let x = cx + (u as f64 - cx) * s;
            let y = cy + (v as f64 - cy) * s;
            let expected = [x, 2.0 * y, 255.0 - x];
            for (c, e) in expected.iter().enumerate() {
                // Skip values within rounding noise of a .5 boundary.
                if ((e - e.floor()) - 0.5).abs() < 1e-6 {
                    continue;
                }
                assert_eq!(
                    out.get_pixel(u, v)[c],
                    e.round() as u8,
                    "pixel ({v}, {u}) channel {c}"
                );
                compared += 1;
            }
        }
    }
    assert!(compared > 55_000);
    // Zoom factor 1 is the identity; the principal point is a fixed point of any zoom.
    assert_eq!(zoom_about(&img, cx, cy, 585.0, 585.0), img);
    let out = zoom_about(&img, 100.0, 50.0, 1.0, 3.0);
    assert_eq!(out.get_pixel(100, 50), img.get_pixel(100, 50));
}

#[test]
fn grayscale_uses_skimage_weights_on_unit_values() {
    let rgb = RgbImage::from_fn(3, 1, |u, _| {
        [Rgb([255, 0, 0]), Rgb([0, 255, 0]), Rgb([10, 20, 30])][u as usize]
    });
    let g = grayscale(&DynamicImage::ImageRgb8(rgb));
    let third = (0.2125 * 10.0 + 0.7154 * 20.0 + 0.0721 * 30.0) / 255.0;
    for (got, want) in g.iter().zip([0.2125, 0.7154, third]) {
        assert!((*got as f64 - want).abs() < 1e-7, "{got} vs {want}");
    }
    // RGBA: composited on white first. Half-transparent black → 0.5·0 + 0.5·1 per channel.
    let rgba = RgbaImage::from_pixel(1, 1, Rgba([0, 0, 0, 51]));
    let a = 51.0 / 255.0;
    let g = grayscale(&DynamicImage::ImageRgba8(rgba));
    assert!((g[0] as f64 - (1.0 - a)).abs() < 1e-6, "{}", g[0]);
    // Gray input: value / 255.
    let g = grayscale(&DynamicImage::ImageLuma8(GrayImage::from_pixel(
        1,
        1,
        image::Luma([51]),
    )));
    assert!((g[0] - 0.2).abs() < 1e-7);
    let mut values = vec![1.0f32, 2.0, 6.0];
    remove_mean(&mut values);
    assert_eq!(values, vec![-2.0, -1.0, 3.0]);
}

#[test]
fn pose_txt_reader_checks_shape_and_rigidity() {
    let tmp = TempDir::new("pose");
    let p = tmp.path().join("frame-000000.pose.txt");
    std::fs::write(&p, "0 -1 0 0.5\n1 0 0 -2\n0 0 1 3\n0 0 0 1\n").unwrap();
    let pose = read_pose_txt(&p).unwrap();
    let moved = pose.apply(&[1.0, 0.0, 0.0]);
    assert!(
        (0..3).all(|i| (moved[i] - [0.5, -1.0, 3.0][i]).abs() < 1e-12),
        "{moved:?}"
    );
    for (text, kind) in [
        ("1 0 0 0\n0 1 0 0\n0 0 1 0\n", "count"),
        ("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 x\n", "number"),
        ("2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", "rigid"),
        ("-1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", "reflection"),
    ] {
        std::fs::write(&p, text).unwrap();
        let err = read_pose_txt(&p).unwrap_err();
        assert!(
            err.to_string().contains("frame-000000.pose.txt"),
            "{kind}: {err}"
        );
        let expected_variant = matches!(
            (kind, &err),
            ("count" | "number", DataError::Format { .. })
                | ("rigid" | "reflection", DataError::NotRigid { .. })
        );
        assert!(expected_variant, "{kind}: {err:?}");
    }
}

#[test]
fn synthetic_seven_scenes_listing() {
    let tmp = TempDir::new("list");
    write_seven_scenes(tmp.path(), "room", "seq-02", 3);
    write_seven_scenes(tmp.path(), "room", "seq-01", 2);
    // A dataset root, a scene folder and a sequence folder all work.
    for (root, expected) in [
        (tmp.path().to_path_buf(), &["seq-01", "seq-02"][..]),
        (tmp.path().join("room"), &["seq-01", "seq-02"]),
        (tmp.path().join("room/seq-02"), &["seq-02"]),
    ] {
        let seqs = find_seven_scenes_sequences(&root).unwrap();
        assert!(seqs
            .iter()
            .all(|s| s.scene == "room" && s.intrinsics.to_array() == K));
        let names: Vec<&str> = seqs.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(names, expected, "sequences under {}", root.display());
        let last = seqs.last().unwrap();
        assert_eq!(
            last.frames.iter().map(|f| f.number).collect::<Vec<_>>(),
            [0, 1, 2]
        );
        assert!((last.frames[2].camera_to_world.to_matrix() - pose(2)).amax() < 1e-12);
    }
}

#[test]
fn real_seven_scenes_sequence_reads() {
    let Some(dir) = shared_data::redkitchen_seq01() else {
        return;
    };
    let seqs = find_seven_scenes_sequences(&dir).unwrap();
    assert_eq!(seqs.len(), 1);
    let seq = &seqs[0];
    assert_eq!(
        (seq.scene.as_str(), seq.name.as_str()),
        ("redkitchen", "seq-01")
    );
    assert_eq!(seq.intrinsics.to_array(), [585.0, 585.0, 320.0, 240.0]);
    assert_eq!(seq.frames.len(), 650);
    assert!(seq
        .frames
        .iter()
        .enumerate()
        .all(|(i, f)| f.number as usize == i));
    assert!(seq.frames[0]
        .colour
        .to_string_lossy()
        .ends_with("frame-000000.color.jpg"));
    // Frame 0's pose as written in the file (first row), its rotation made orthonormal (the file's
    // deviates by 1.1e-4, so entries may move by about that much); the translation is exact.
    let m = seq.frames[0].camera_to_world.to_matrix();
    assert!((m[(0, 0)] - 0.9093129).abs() < 3e-4, "{m}");
    assert_eq!(m[(0, 3)], -0.340_456_34);
    let r = m.fixed_view::<3, 3>(0, 0).into_owned();
    assert!((r.transpose() * r - nalgebra::Matrix3::identity()).amax() < 1e-12);
}
