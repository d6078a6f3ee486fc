//! `matr features` end to end on the real 7-Scenes sample with the tiny-preset weights of the
//! parity fixtures: the archive holds every documented array with consistent shapes, the losses
//! with a pose, no overlaps or losses without depth, and bad input gets one line and no file.

#[path = "shared_data/mod.rs"]
mod shared_data;

use matr::model::npz;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn temp_dir(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("matr-features-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Frame 10 back-projected at 2.5 cm as the "cloud" (in frame 10's camera), and the transform
/// to frame 0's camera.
fn cloud_and_pose(seq: &Path, dir: &Path) -> (PathBuf, PathBuf) {
    use matr::geometry::camera::back_project;
    use matr::geometry::{grid_subsample, DepthImage, Intrinsics};
    let depth = DepthImage::read_png(&seq.join("frame-000010.depth.png")).unwrap();
    let (points, _) = back_project(&depth, &Intrinsics::seven_scenes()).compact();
    let cloud = grid_subsample(&points, 0.025).unwrap();
    let cloud_path = dir.join("cloud.npy");
    matr::geometry::cloud_io::write_npy(&cloud_path, &cloud).unwrap();
    let p0 = matr::data::sequence::read_pose_txt(&seq.join("frame-000000.pose.txt")).unwrap();
    let p10 = matr::data::sequence::read_pose_txt(&seq.join("frame-000010.pose.txt")).unwrap();
    let t = p0.inverse().compose(&p10).to_rows();
    let text: String = t
        .iter()
        .map(|r| format!("{} {} {} {}\n", r[0], r[1], r[2], r[3]))
        .collect();
    let pose_path = dir.join("pose.txt");
    std::fs::write(&pose_path, text).unwrap();
    (cloud_path, pose_path)
}

fn features(seq: &Path, cloud: &Path, extra: &[&str], out: &Path) -> Output {
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/model");
    Command::new(env!("CARGO_BIN_EXE_matr"))
        .arg("features")
        .arg("--weights")
        .arg(fixtures.join("tiny/weights.npz"))
        .arg("--preset")
        .arg(fixtures.join("tiny.json"))
        .arg("--image")
        .arg(seq.join("frame-000000.color.jpg"))
        .arg("--cloud")
        .arg(cloud)
        .args(["--intrinsics", "585,585,320,240", "--out"])
        .arg(out)
        .args(extra)
        .output()
        .unwrap()
}

fn shapes(path: &Path) -> HashMap<String, Vec<u64>> {
    npz::read(path)
        .unwrap()
        .into_iter()
        .map(|(k, v)| (k, npyz::NpyFile::new(&v[..]).unwrap().shape().to_vec()))
        .collect()
}

#[test]
fn features_archive_holds_every_array() {
    let Some(seq) = shared_data::redkitchen_seq01() else {
        return;
    };
    let dir = temp_dir("full");
    let (cloud, pose) = cloud_and_pose(&seq, &dir);
    let depth = seq.join("frame-000000.depth.png");
    let out = dir.join("f.npz");
    let run = features(
        &seq,
        &cloud,
        &[
            "--depth",
            depth.to_str().unwrap(),
            "--pose",
            pose.to_str().unwrap(),
        ],
        &out,
    );
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(String::from_utf8_lossy(&run.stderr).contains("resized the image from 640×480"));
    let s = shapes(&out);
    let n0 = s["points_0"][0];
    let n3 = s["points_3"][0];
    for (name, want) in [
        ("image", vec![48, 64]),
        ("depth", vec![48, 64]),
        ("intrinsics", vec![4]),
        ("transform", vec![4, 4]),
        ("limits", vec![4]),
        ("img.l4", vec![1, 64, 6, 8]),
        ("img.f_img", vec![1, 16, 48, 64]),
        ("pcd.s4", vec![n3, 512]),
        ("pcd.f_pcd", vec![n0, 16]),
        ("fusion.block5.points", vec![n3, 32]),
        ("image_nodes", vec![252, 32]),
        ("point_nodes", vec![n3, 32]),
        ("coarse_loss", vec![1]),
        ("fine_loss", vec![1]),
    ] {
        assert_eq!(s.get(name), Some(&want), "{name}");
    }
    for name in [
        "neighbors_0",
        "subsampling_2",
        "upsampling_1",
        "point_patches",
        "overlap_nodes",
        "overlap_ratios",
        "coarse_nodes",
        "coarse_distances",
        "fine_pixels",
        "fine_points",
        "fine_scores",
        "fine_pixel_points",
        "fine_cloud_points",
        "loss_samples",
        "pcd.encoder4_3",
        "pcd.decoder1",
        "img.e1",
    ] {
        assert!(s.contains_key(name), "{name} missing");
    }
    let m = s["fine_points"][0];
    assert_eq!(s["fine_pixels"], vec![m, 2]);
    assert_eq!(s["fine_cloud_points"], vec![m, 3]);
    assert!(s["overlap_nodes"][0] > 0, "the pair overlaps");

    // Without depth: no overlaps, no losses, matching still runs (every image patch valid).
    let out = dir.join("no-depth.npz");
    let run = features(&seq, &cloud, &[], &out);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let s = shapes(&out);
    assert!(
        !s.contains_key("overlap_nodes")
            && !s.contains_key("coarse_loss")
            && !s.contains_key("depth")
    );
    assert!(s["coarse_nodes"][0] > 0, "coarse pairs without depth");
}

#[test]
fn bad_input_is_one_line_and_no_file() {
    let Some(seq) = shared_data::redkitchen_seq01() else {
        return;
    };
    let dir = temp_dir("bad");
    let out = dir.join("f.npz");
    let missing = dir.join("absent.ply");
    let run = features(&seq, &missing, &[], &out);
    assert!(!run.status.success());
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(
        err.contains("absent.ply") && err.trim().lines().count() == 1,
        "{err}"
    );
    assert!(!out.exists());
    let (cloud, _) = cloud_and_pose(&seq, &dir);
    let run = features(&seq, &cloud, &["--limits", "3,4,five,6"], &out);
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success() && err.contains("--limits"), "{err}");
    assert!(!out.exists());
}
