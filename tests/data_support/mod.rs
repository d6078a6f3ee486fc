//! Test support for the data tests: a small analytic RGB-D sequence (the inside of a textured box
//! room rendered by ray casting) written in the 7-Scenes, RGB-D Scenes V2 or TUM RGB-D layout,
//! and brute-force references that share no code with the library.
#![allow(dead_code)]

use nalgebra::{Matrix3, Matrix4, Rotation3, UnitQuaternion, Vector3};
use std::path::{Path, PathBuf};

/// Half-extents of the room box (metres), centred on the origin.
pub const ROOM: [f64; 3] = [2.0, 1.5, 2.5];
pub const WIDTH: u32 = 160;
pub const HEIGHT: u32 = 120;
/// fx, fy, cx, cy of the synthetic camera (written to camera-intrinsics.txt).
pub const K: [f64; 4] = [150.0, 150.0, 80.0, 60.0];

/// A unique empty temporary folder, removed at drop.
pub struct TempDir(pub PathBuf);

impl TempDir {
    pub fn new(tag: &str) -> TempDir {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap()
            .as_nanos();
        let dir = std::env::temp_dir().join(format!("matr-{tag}-{}-{nanos}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        TempDir(dir)
    }
    pub fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Camera-to-world pose of synthetic frame `i`: the camera turns slowly about the vertical axis
/// while drifting sideways (0.012 rad and 4 mm per frame), tilted a little.
pub fn pose(i: usize) -> Matrix4<f64> {
    pose_at(i as f64)
}

/// [`pose`] between frames: yaw and position are linear in the frame position `x`.
pub fn pose_at(x: f64) -> Matrix4<f64> {
    let i = x;
    let yaw = 0.012 * i;
    let r = Rotation3::from_axis_angle(&Vector3::y_axis(), yaw)
        * Rotation3::from_axis_angle(&Vector3::x_axis(), 0.1);
    let t = Vector3::new(-0.3 + 0.004 * i, 0.1, -0.4 + 0.002 * i);
    let mut m = Matrix4::identity();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(r.matrix());
    m.fixed_view_mut::<3, 1>(0, 3).copy_from(&t);
    m
}

/// Distance along `dir` from `origin` (inside the room) to the wall it hits, and the hit point.
fn cast(origin: Vector3<f64>, dir: Vector3<f64>) -> (f64, Vector3<f64>) {
    let mut t_hit = f64::INFINITY;
    for a in 0..3 {
        if dir[a].abs() > 1e-12 {
            let bound = if dir[a] > 0.0 { ROOM[a] } else { -ROOM[a] };
            t_hit = t_hit.min((bound - origin[a]) / dir[a]);
        }
    }
    (t_hit, origin + dir * t_hit)
}

/// A smooth, textured colour of a world point (so the zoom and grayscale see real variation).
fn texture(p: Vector3<f64>) -> [u8; 3] {
    let s = ((p.x * 7.0).sin() + (p.y * 5.0).cos() + (p.z * 6.0).sin()) / 3.0;
    let checker = (((p.x * 4.0).floor() + (p.y * 4.0).floor() + (p.z * 4.0).floor()) as i64)
        .rem_euclid(2) as f64;
    let r = 128.0 + 100.0 * s;
    let g = 60.0 + 150.0 * checker;
    let b = 200.0 - 80.0 * s;
    [r as u8, g as u8, b as u8]
}

/// Renders frame `i`: (depth mm, rgb). Depth is the camera-frame Z of the hit (the ray's
/// camera direction has Z = 1), rounded to millimetres.
pub fn render(i: usize) -> (Vec<u16>, Vec<u8>) {
    render_with(&pose(i), WIDTH, HEIGHT, K)
}

/// Renders the room seen from camera-to-world pose `m` through intrinsics `k` at `w × h`:
/// pixel (v, u) shows the ray ((u − cx)/fx, (v − cy)/fy, 1) of the pose's camera frame, so a
/// negative focal length renders a camera whose axis runs against the image's.
pub fn render_with(m: &Matrix4<f64>, w: u32, h: u32, k: [f64; 4]) -> (Vec<u16>, Vec<u8>) {
    let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
    let o: Vector3<f64> = m.fixed_view::<3, 1>(0, 3).into_owned();
    let mut depth = Vec::with_capacity((w * h) as usize);
    let mut rgb = Vec::with_capacity((w * h * 3) as usize);
    for v in 0..h {
        for u in 0..w {
            let d_cam = Vector3::new((u as f64 - k[2]) / k[0], (v as f64 - k[3]) / k[1], 1.0);
            let (z, hit) = cast(o, r * d_cam);
            depth.push((z * 1000.0).round() as u16);
            rgb.extend(texture(hit));
        }
    }
    (depth, rgb)
}

pub fn write_pose(path: &Path, m: &Matrix4<f64>) {
    let mut text = String::new();
    for r in 0..4 {
        let row: Vec<String> = (0..4).map(|c| format!("{:.17e}", m[(r, c)])).collect();
        text.push_str(&row.join(" "));
        text.push('\n');
    }
    std::fs::write(path, text).unwrap();
}

pub fn write_depth(path: &Path, depth: &[u16], w: u32, h: u32) {
    image::ImageBuffer::<image::Luma<u16>, _>::from_raw(w, h, depth.to_vec())
        .unwrap()
        .save(path)
        .unwrap();
}

pub fn write_rgb(path: &Path, rgb: &[u8], w: u32, h: u32) {
    image::RgbImage::from_raw(w, h, rgb.to_vec())
        .unwrap()
        .save(path)
        .unwrap();
}

/// Writes `frames` synthetic frames as `<root>/<scene>/<seq>/frame-XXXXXX.*` with a
/// camera-intrinsics.txt in the scene folder; returns the sequence folder.
pub fn write_seven_scenes(root: &Path, scene: &str, seq: &str, frames: usize) -> PathBuf {
    let dir = root.join(scene).join(seq);
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(
        root.join(scene).join("camera-intrinsics.txt"),
        format!("{} 0 {}\n0 {} {}\n0 0 1\n", K[0], K[2], K[1], K[3]),
    )
    .unwrap();
    for i in 0..frames {
        let (depth, rgb) = render(i);
        write_depth(
            &dir.join(format!("frame-{i:06}.depth.png")),
            &depth,
            WIDTH,
            HEIGHT,
        );
        write_rgb(
            &dir.join(format!("frame-{i:06}.color.png")),
            &rgb,
            WIDTH,
            HEIGHT,
        );
        write_pose(&dir.join(format!("frame-{i:06}.pose.txt")), &pose(i));
    }
    dir
}

/// Writes `frames` synthetic frames in the RGB-D Scenes V2 layout (`imgs/scene_XX`, `pc/XX.pose`
/// with `w x y z tx ty tz` lines) plus a camera-intrinsics.txt in the root.
pub fn write_rgbd_v2(root: &Path, scene_number: u32, frames: usize) {
    let dir = root.join("imgs").join(format!("scene_{scene_number:02}"));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::create_dir_all(root.join("pc")).unwrap();
    std::fs::write(
        root.join("camera-intrinsics.txt"),
        format!("{} 0 {}\n0 {} {}\n0 0 1\n", K[0], K[2], K[1], K[3]),
    )
    .unwrap();
    let mut lines = String::new();
    for i in 0..frames {
        let (depth, rgb) = render(i);
        write_depth(
            &dir.join(format!("{i:05}-depth.png")),
            &depth,
            WIDTH,
            HEIGHT,
        );
        write_rgb(&dir.join(format!("{i:05}-color.png")), &rgb, WIDTH, HEIGHT);
        let m = pose(i);
        let q = UnitQuaternion::from_matrix(&m.fixed_view::<3, 3>(0, 0).into_owned());
        lines.push_str(&format!(
            "{} {} {} {} {} {} {}\n",
            q.w,
            q.i,
            q.j,
            q.k,
            m[(0, 3)],
            m[(1, 3)],
            m[(2, 3)]
        ));
    }
    std::fs::write(
        root.join("pc").join(format!("{scene_number:02}.pose")),
        lines,
    )
    .unwrap();
}

/// Timestamp of the first synthetic TUM frame (the magnitude of real TUM timestamps).
pub const TUM_T0: f64 = 1305031229.5;
/// Frame rate of the synthetic TUM sequence.
pub const TUM_HZ: f64 = 30.0;

/// Colour timestamp of synthetic TUM frame `i` as written to `rgb.txt` (6 decimals, as TUM).
pub fn tum_time(i: usize) -> f64 {
    format!("{:.6}", TUM_T0 + i as f64 / TUM_HZ)
        .parse()
        .unwrap()
}

/// Writes `frames` synthetic frames as a TUM RGB-D sequence `<root>/<name>`: `rgb/<t>.png`,
/// `depth/<t>.png` in metres × 5000 (each value off the exact 5·mm by −2…2, which rounds back to
/// the mm), `rgb.txt` / `depth.txt` (depth 4 ms before, at, or after its colour, with comments
/// and a blank line), and `groundtruth.txt` sampled at 100 Hz, off the frame times, from
/// [`pose_at`] over the frames' span and one second either side. Returns the sequence folder.
pub fn write_tum(root: &Path, name: &str, frames: usize) -> PathBuf {
    let dir = root.join(name);
    std::fs::create_dir_all(dir.join("rgb")).unwrap();
    std::fs::create_dir_all(dir.join("depth")).unwrap();
    let mut rgb_txt = String::from("# color images\n# timestamp filename\n");
    let mut depth_txt = String::from("# depth maps\n\n# timestamp filename\n");
    for i in 0..frames {
        let (mm, rgb) = render(i);
        let t = format!("{:.6}", tum_time(i));
        let td = format!("{:.6}", tum_time(i) + 0.004 * ((i % 3) as f64 - 1.0));
        write_rgb(&dir.join(format!("rgb/{t}.png")), &rgb, WIDTH, HEIGHT);
        let units: Vec<u16> = mm
            .iter()
            .enumerate()
            .map(|(p, &d)| match d {
                0 => 0,
                d => (5 * d as i32 + (p % 5) as i32 - 2) as u16,
            })
            .collect();
        write_depth(&dir.join(format!("depth/{td}.png")), &units, WIDTH, HEIGHT);
        rgb_txt.push_str(&format!("{t} rgb/{t}.png\n"));
        depth_txt.push_str(&format!("{td} depth/{td}.png\n"));
    }
    std::fs::write(dir.join("rgb.txt"), rgb_txt).unwrap();
    std::fs::write(dir.join("depth.txt"), depth_txt).unwrap();
    let mut gt = String::from("# ground truth trajectory\n# timestamp tx ty tz qx qy qz qw\n");
    let end = TUM_T0 + frames as f64 / TUM_HZ + 1.0;
    let mut k = 0;
    loop {
        let s = TUM_T0 - 1.0 + 0.0037 + 0.01 * k as f64;
        if s > end {
            break;
        }
        let m = pose_at((s - TUM_T0) * TUM_HZ);
        let fields = tum_pose_fields(&m).map(|v| v.to_string()).join(" ");
        gt.push_str(&format!("{s} {fields}\n"));
        k += 1;
    }
    std::fs::write(dir.join("groundtruth.txt"), gt).unwrap();
    dir
}

/// Reads a (N, 3) float32 .npy with npyz directly.
pub fn read_cloud(path: &Path) -> Vec<[f32; 3]> {
    let bytes = std::fs::read(path).unwrap();
    let npy = npyz::NpyFile::new(&bytes[..]).unwrap();
    assert_eq!(npy.shape().len(), 2);
    assert_eq!(npy.shape()[1], 3);
    let flat: Vec<f32> = npy.into_vec().unwrap();
    flat.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
}

/// Reads a 16-bit depth PNG with the image crate directly.
pub fn read_depth_mm(path: &Path) -> (u32, u32, Vec<u16>) {
    let img = image::open(path).unwrap().into_luma16();
    (img.width(), img.height(), img.into_raw())
}

/// Valid-depth pixels back-projected (camera frame, f64): z = mm/1000 for 0 < mm ≤ 6000.
pub fn back_project_brute(w: u32, h: u32, mm: &[u16], k: [f64; 4]) -> Vec<(u32, u32, [f64; 3])> {
    let mut out = Vec::new();
    for v in 0..h {
        for u in 0..w {
            let d = mm[(v * w + u) as usize];
            if d == 0 || d == 65535 || d > 6000 {
                continue;
            }
            let z = d as f64 / 1000.0;
            out.push((
                v,
                u,
                [
                    (u as f64 - k[2]) * z / k[0],
                    (v as f64 - k[3]) * z / k[1],
                    z,
                ],
            ));
        }
    }
    out
}

pub fn mat4(rows: &[[f64; 4]; 4]) -> Matrix4<f64> {
    Matrix4::from_fn(|r, c| rows[r][c])
}

pub fn apply(m: &Matrix4<f64>, p: [f64; 3]) -> [f64; 3] {
    let q = m * nalgebra::Vector4::new(p[0], p[1], p[2], 1.0);
    [q.x, q.y, q.z]
}

/// Brute-force "has a cloud point within r" without a k-d tree: the cloud sorted by x, each query
/// scanning the slab |x − qx| ≤ r exhaustively. Distances in f64, inclusive.
pub struct SlabSearch {
    points: Vec<[f64; 3]>,
}

impl SlabSearch {
    pub fn new(cloud: &[[f32; 3]]) -> SlabSearch {
        let mut points: Vec<[f64; 3]> = cloud
            .iter()
            .map(|p| [p[0] as f64, p[1] as f64, p[2] as f64])
            .collect();
        points.sort_by(|a, b| a[0].total_cmp(&b[0]));
        SlabSearch { points }
    }

    pub fn any_within(&self, q: [f64; 3], r: f64) -> bool {
        let start = self.points.partition_point(|p| p[0] < q[0] - r);
        self.points[start..]
            .iter()
            .take_while(|p| p[0] <= q[0] + r)
            .any(|p| (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2) <= r * r)
    }

    /// Fraction of `camera_points` that, moved by `to_fragment`, have a point within `r`.
    pub fn overlap(&self, camera_points: &[[f64; 3]], to_fragment: &Matrix4<f64>, r: f64) -> f64 {
        if camera_points.is_empty() {
            return 0.0;
        }
        let hits = camera_points
            .iter()
            .filter(|p| self.any_within(apply(to_fragment, **p), r))
            .count();
        hits as f64 / camera_points.len() as f64
    }
}

/// Runs the `matr` binary; returns (success, stdout, stderr).
pub fn matr(args: &[&str]) -> (bool, String, String) {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_matr"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Runs `matr prepare --root ROOT --out OUT EXTRA…`; returns (success, stderr).
pub fn try_prepare(root: &Path, out: &Path, extra: &[&str]) -> (bool, String) {
    let mut args = vec![
        "prepare",
        "--root",
        root.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let (ok, _, err) = matr(&args);
    (ok, err)
}

/// `matr prepare` with the given extra arguments; panics with stderr on failure.
pub fn prepare(root: &Path, out: &Path, extra: &[&str]) {
    let (ok, err) = try_prepare(root, out, extra);
    assert!(ok, "matr prepare failed: {err}");
}

/// Every file under `dir` (recursively) as (path relative to `dir`, bytes), sorted by path.
pub fn files_under(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                stack.push(path);
            } else {
                let bytes = std::fs::read(&path).unwrap();
                out.push((path.strip_prefix(dir).unwrap().to_path_buf(), bytes));
            }
        }
    }
    out.sort();
    out
}

/// A camera-to-world pose as the seven fields of a TUM trajectory line: tx ty tz qx qy qz qw.
pub fn tum_pose_fields(m: &Matrix4<f64>) -> [f64; 7] {
    let q = UnitQuaternion::from_matrix(&m.fixed_view::<3, 3>(0, 0).into_owned());
    [m[(0, 3)], m[(1, 3)], m[(2, 3)], q.i, q.j, q.k, q.w]
}
