//! `matr synth`: determinism, multi-view geometric consistency of the rendered depth, the written
//! 7-Scenes files, the CLI's refusal to overwrite, and that frames are usable (valid depth, texture).

use std::path::{Path, PathBuf};
use std::process::Command;

use image::{ColorType, GenericImageView};
use matr::data::sequence::REGISTERED_COLOUR_MARKER;
use matr::geometry::{DepthImage, Intrinsics, Rigid};
use matr::synth::{room_camera, write_sequence, Scene, SensorNoise, SynthConfig};
use nalgebra::{Matrix3, Vector3};

const W: u32 = 320;
const H: u32 = 240;

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("matr-synth-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

#[test]
fn same_seed_gives_the_same_bits_and_other_seeds_differ() {
    let k = Intrinsics::for_size(W, H).unwrap();
    let a = Scene::generate(3);
    let b = Scene::generate(3);
    let pose = a.camera_path(5)[4];
    assert_eq!(pose, b.camera_path(5)[4]);
    let noise = SensorNoise::default();
    let (rgb_a, depth_a) = a.render_noisy(&pose, &k, W, H, &noise, 17);
    let (rgb_b, depth_b) = b.render_noisy(&pose, &k, W, H, &noise, 17);
    assert_eq!(rgb_a.as_raw(), rgb_b.as_raw());
    assert_eq!(depth_a.mm, depth_b.mm);

    let (_, depth_other_noise) = a.render_noisy(&pose, &k, W, H, &noise, 18);
    assert_ne!(depth_a.mm, depth_other_noise.mm);
    let other = Scene::generate(4);
    let (rgb_c, _) = other.render(&other.camera_path(5)[4], &k, W, H);
    assert_ne!(rgb_a.as_raw(), rgb_c.as_raw());
}

#[test]
fn camera_path_moves_like_a_handheld_30hz_recording() {
    for seed in [0, 7, 123] {
        let poses = Scene::generate(seed).camera_path(300);
        let (mut steps, mut angles) = (Vec::new(), Vec::new());
        for pair in poses.windows(2) {
            let delta = pair[0].inverse() * pair[1];
            steps.push(delta.translation.norm());
            angles.push(delta.rotation_angle().to_degrees());
        }
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        let max = |v: &[f64]| v.iter().cloned().fold(0.0, f64::max);
        // A few cm and about a degree per frame, never a jump.
        assert!(
            (0.015..0.04).contains(&mean(&steps)),
            "seed {seed}: mean step {}",
            mean(&steps)
        );
        assert!(max(&steps) < 0.05, "seed {seed}: max step {}", max(&steps));
        assert!(
            (0.4..2.5).contains(&mean(&angles)),
            "seed {seed}: mean angle {}",
            mean(&angles)
        );
        assert!(
            max(&angles) < 4.0,
            "seed {seed}: max angle {}",
            max(&angles)
        );
        // Smooth: consecutive steps differ little (no kinks).
        let kink = steps
            .windows(2)
            .map(|w| (w[1] - w[0]).abs())
            .fold(0.0, f64::max);
        assert!(kink < 0.003, "seed {seed}: step changes by {kink}");
    }
}

fn back_project(k: &Intrinsics, row: u32, col: u32, z: f64) -> Vector3<f64> {
    Vector3::new(
        (col as f64 - k.cx()) * z / k.fx(),
        (row as f64 - k.cy()) * z / k.fy(),
        z,
    )
}

/// Depth in metres at pixel (row, col).
fn depth_m(depth: &DepthImage, row: u32, col: u32) -> f64 {
    depth.get(row as usize, col as usize) as f64 / 1000.0
}

/// Colour and depth (m) seen through the *sub-pixel* image point (u, v) of `pose`: a 1×1 render
/// whose principal point is shifted so its only pixel looks exactly there.
fn render_at_subpixel(
    scene: &Scene,
    pose: &Rigid,
    k: &Intrinsics,
    u: f64,
    v: f64,
) -> ([u8; 3], f64) {
    let shifted = Intrinsics::new(k.fx(), k.fy(), k.cx() - u, k.cy() - v).unwrap();
    let (rgb, depth) = scene.render(pose, &shifted, 1, 1);
    (rgb.get_pixel(0, 0).0, depth_m(&depth, 0, 0))
}

enum Check {
    Agrees(f64),
    Occluded,
    Skipped,
}

/// Moves depth pixel (row, col) of view i into view j and compares its depth with view j's depth
/// map around the projection: on one smooth surface the depth at a sub-pixel point lies between
/// the depths of the 2×2 pixels around it (1/Z is affine on a plane), widened by `tol`.
fn compare_in_view_j(depth_j: &DepthImage, k: &Intrinsics, p_j: &Vector3<f64>, tol: f64) -> Check {
    if p_j.z < 0.2 {
        return Check::Skipped;
    }
    let (u, v) = (
        k.fx() * p_j.x / p_j.z + k.cx(),
        k.fy() * p_j.y / p_j.z + k.cy(),
    );
    if u < 0.0 || v < 0.0 || u >= (W - 1) as f64 || v >= (H - 1) as f64 {
        return Check::Skipped;
    }
    let (c, r) = (u.floor() as u32, v.floor() as u32);
    let around =
        [(c, r), (c + 1, r), (c, r + 1), (c + 1, r + 1)].map(|(c, r)| depth_m(depth_j, r, c));
    if around.contains(&0.0) {
        return Check::Skipped;
    }
    let lo = around.iter().cloned().fold(f64::INFINITY, f64::min);
    let hi = around.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    if hi - lo > 0.03 {
        return Check::Skipped; // a depth edge: the 2×2 block spans two surfaces
    }
    if p_j.z > hi + 0.05 {
        return Check::Occluded; // view j sees something in front of the point
    }
    Check::Agrees(if p_j.z < lo - tol {
        lo - p_j.z
    } else if p_j.z > hi + tol {
        p_j.z - hi
    } else {
        0.0
    })
}

#[test]
fn clean_depth_agrees_across_views_up_to_mm_quantisation() {
    let scene = Scene::generate(1);
    let k = Intrinsics::for_size(W, H).unwrap();
    let poses = scene.camera_path(25);
    for (i, j) in [(0usize, 8usize), (3, 24)] {
        let (rgb_i, depth_i) = scene.render(&poses[i], &k, W, H);
        let (_, depth_j) = scene.render(&poses[j], &k, W, H);
        let i_to_j = poses[j].inverse() * poses[i];
        let mut colour_diffs = Vec::new();
        let (mut exact, mut exact_ok, mut bracket, mut bracket_ok, mut occluded) = (0, 0, 0, 0, 0);
        let mut worst_exact = 0.0f64;
        for row in (2..H - 2).step_by(5) {
            for col in (2..W - 2).step_by(5) {
                let z = depth_m(&depth_i, row, col);
                assert!(z > 0.0, "clean render has no holes");
                let p_j = i_to_j.apply_vector(&back_project(&k, row, col, z));
                // Tolerance: 0.5 mm rounding in each view plus the 0.5 mm error of z_i carried
                // through the change of view.
                match compare_in_view_j(&depth_j, &k, &p_j, 1.5e-3) {
                    Check::Agrees(err) => {
                        bracket += 1;
                        bracket_ok += (err == 0.0) as usize;
                    }
                    Check::Occluded => occluded += 1,
                    Check::Skipped => continue,
                }
                // The same point through view j's exact sub-pixel ray.
                let (u, v) = (
                    k.fx() * p_j.x / p_j.z + k.cx(),
                    k.fy() * p_j.y / p_j.z + k.cy(),
                );
                let (colour_j, d) = render_at_subpixel(&scene, &poses[j], &k, u, v);
                if d < p_j.z - 0.02 {
                    continue; // occluded in view j
                }
                exact += 1;
                let err = (d - p_j.z).abs();
                exact_ok += (err <= 1.5e-3) as usize;
                worst_exact = worst_exact.max(err);
                // Texture lives on the surface and shading is view-independent, so the point has
                // the same colour in both views, up to the distance-dependent fading of octaves
                // finer than a pixel and edge anti-aliasing widths (both follow the pixel
                // footprint, which changes with distance), and the sub-mm shift of the point:
                // measured median 0-1 and 90th percentile 1-5 levels.
                let colour_i = rgb_i.get_pixel(col, row).0;
                let diff = (0..3)
                    .map(|c| (colour_i[c] as i32 - colour_j[c] as i32).abs())
                    .max()
                    .unwrap();
                colour_diffs.push(diff);
            }
        }
        assert!(
            bracket > 1000 && exact > 1000,
            "frames {i}->{j}: too few overlapping samples ({bracket}, {exact})"
        );
        // A handful of samples sit on silhouettes, where the 0.5 mm shift of z_i moves the point
        // off the object's edge; everything else must agree to the millimetre.
        assert!(
            bracket_ok as f64 >= 0.995 * bracket as f64,
            "frames {i}->{j}: {bracket_ok}/{bracket} within the 2x2 depth range"
        );
        assert!(
            exact_ok as f64 >= 0.995 * exact as f64,
            "frames {i}->{j}: {exact_ok}/{exact} within 1.5 mm, worst {worst_exact}"
        );
        colour_diffs.sort_unstable();
        let median = colour_diffs[colour_diffs.len() / 2];
        let p90 = colour_diffs[colour_diffs.len() * 9 / 10];
        assert!(
            median <= 2 && p90 <= 8,
            "frames {i}->{j}: colour differences median {median}, 90th percentile {p90}"
        );
        assert!(
            occluded < bracket,
            "frames {i}->{j}: mostly occluded? {occluded} vs {bracket}"
        );
    }
}

#[test]
fn noisy_depth_agrees_across_views_within_the_noise() {
    let scene = Scene::generate(2);
    let k = Intrinsics::for_size(W, H).unwrap();
    let poses = scene.camera_path(12);
    let noise = SensorNoise::default();
    let (_, depth_i) = scene.render_noisy(&poses[0], &k, W, H, &noise, 100);
    let (_, depth_j) = scene.render_noisy(&poses[11], &k, W, H, &noise, 111);
    let i_to_j = poses[11].inverse() * poses[0];
    let (mut n, mut ok, mut normalised) = (0, 0, Vec::new());
    for row in (2..H - 2).step_by(4) {
        for col in (2..W - 2).step_by(4) {
            let z = depth_m(&depth_i, row, col);
            if z == 0.0 {
                continue;
            }
            let p_j = i_to_j.apply_vector(&back_project(&k, row, col, z));
            // Per-view σ = 1.5e-3·z² plus disparity quantisation (step z²/351, uniform: /√12).
            let per_view =
                (1.5e-3f64.powi(2) + (1.0 / 351.0f64).powi(2) / 12.0).sqrt() * p_j.z * p_j.z;
            let sigma = per_view * 2.0f64.sqrt();
            if let Check::Agrees(err) = compare_in_view_j(&depth_j, &k, &p_j, 3.0 * sigma) {
                n += 1;
                ok += (err == 0.0) as usize;
                normalised.push(err / sigma);
            }
        }
    }
    assert!(n > 1000, "{n} samples");
    // Within 3σ (each 2×2 bracket also absorbs some noise): a Gaussian would leave 0.3 % out;
    // allow for the silhouettes and the bracket test's own approximations.
    assert!(ok as f64 >= 0.97 * n as f64, "{ok}/{n} within 3σ");
}

#[test]
fn depth_is_measured_along_the_optical_axis() {
    // Camera at the room centre looking straight at the +x wall: every pixel that sees that wall
    // has the same Z (half the room's x size) however far off-axis it is, unlike the ray length.
    let scene = Scene::generate(5);
    let half_x = scene.room_size()[0] / 2.0;
    let columns = Matrix3::from_columns(&[-Vector3::y(), -Vector3::z(), Vector3::x()]);
    let pose = Rigid::from_parts(columns, Vector3::new(0.0, 0.0, 2.2)).unwrap();
    let k = Intrinsics::for_size(W, H).unwrap();
    let (_, depth) = scene.render(&pose, &k, W, H);
    let wall_mm = (half_x * 1000.0).round() as u16;
    let on_wall = |c0: u32, c1: u32, r0: u32, r1: u32| {
        (r0..r1)
            .flat_map(|r| (c0..c1).map(move |c| (c, r)))
            .filter(|&(c, r)| depth.get(r as usize, c as usize) == wall_mm)
            .count()
    };
    // Pixels exactly at the wall depth in the centre and in both top corners (posters and tall
    // furniture may hide parts, so only require some in each).
    assert!(on_wall(W / 2 - 20, W / 2 + 20, 0, 40) > 100);
    assert!(on_wall(0, 40, 0, 40) > 100, "top-left");
    assert!(on_wall(W - 40, W, 0, 40) > 100, "top-right");
}

fn parse_matrix(path: &Path) -> Vec<Vec<f64>> {
    let text = std::fs::read_to_string(path).unwrap();
    text.lines()
        .map(|line| {
            line.split(' ')
                .map(|tok| {
                    // NumPy `%.18e`: sign, one digit, 18 decimals, `e`, sign, two or more digits.
                    let (mantissa, exp) = tok.split_once('e').unwrap();
                    let digits = mantissa.trim_start_matches('-');
                    assert!(digits.len() == 20 && digits.as_bytes()[1] == b'.', "{tok}");
                    assert!(
                        exp.len() >= 3 && (exp.starts_with('+') || exp.starts_with('-')),
                        "{tok}"
                    );
                    tok.parse::<f64>().unwrap()
                })
                .collect()
        })
        .collect()
}

#[test]
fn written_sequence_parses_back() {
    let out = temp_dir("write");
    let mut config = SynthConfig::new(6);
    config.frames = 3;
    config.width = 160;
    config.height = 120;
    config.intrinsics = Intrinsics::for_size(160, 120).unwrap();
    config.noise = None;
    let written = write_sequence(&config, &out).unwrap();
    assert_eq!(written.scene_dir, out.join("synth-6"));
    assert_eq!(
        written.sequence_dirs,
        vec![out.join("synth-6").join("seq-01")]
    );
    let listing: Vec<String> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    assert_eq!(
        listing,
        vec!["synth-6".to_string()],
        "no temporary folders left behind"
    );

    let k = parse_matrix(&written.scene_dir.join("camera-intrinsics.txt"));
    assert_eq!(
        k,
        vec![
            vec![146.25, 0.0, 80.0],
            vec![0.0, 146.25, 60.0],
            vec![0.0, 0.0, 1.0]
        ]
    );

    let scene = Scene::generate(6);
    let poses = scene.camera_path(3);
    for (i, pose) in poses.iter().enumerate() {
        let stem = written.sequence_dirs[0].join(format!("frame-{i:06}"));
        let m = parse_matrix(&stem.with_extension("pose.txt"));
        let m = nalgebra::Matrix4::from_fn(|r, c| m[r][c]);
        // `%.18e` keeps 19 significant digits, enough to round-trip every f64 exactly.
        assert_eq!(m, pose.to_matrix());
        let r = m.fixed_view::<3, 3>(0, 0);
        assert!((r.transpose() * r - Matrix3::identity()).abs().max() < 1e-12);
        assert!((r.determinant() - 1.0).abs() < 1e-12);
        assert_eq!(
            m.row(3).into_owned(),
            nalgebra::RowVector4::new(0.0, 0.0, 0.0, 1.0)
        );

        let colour = image::open(stem.with_extension("color.png")).unwrap();
        let depth = image::open(stem.with_extension("depth.png")).unwrap();
        assert_eq!(colour.color(), ColorType::Rgb8);
        assert_eq!(depth.color(), ColorType::L16);
        assert_eq!(colour.dimensions(), (160, 120));
        assert_eq!(depth.dimensions(), (160, 120));
        let (rgb, d) = scene.render(pose, &config.intrinsics, 160, 120);
        assert_eq!(colour.to_rgb8().as_raw(), rgb.as_raw());
        assert_eq!(depth.to_luma16().as_raw(), &d.mm);
    }
    assert!(!written.sequence_dirs[0]
        .join("frame-000003.pose.txt")
        .exists());
    std::fs::remove_dir_all(&out).unwrap();
}

#[test]
fn write_sequence_rejects_bad_configs_without_touching_disk() {
    let out = temp_dir("bad-config");
    let mut config = SynthConfig::new(0);
    config.frames = 0;
    let err = write_sequence(&config, &out).unwrap_err().to_string();
    assert!(err.contains("frames"), "{err}");
    let mut config = SynthConfig::new(0);
    config.scene_name = "../escape".into();
    let err = write_sequence(&config, &out).unwrap_err().to_string();
    assert!(err.contains("scene name"), "{err}");
    assert!(!out.exists());
}

#[test]
fn several_sequences_share_the_room_but_not_the_path() {
    let out = temp_dir("sequences");
    let mut config = SynthConfig::new(8);
    config.frames = 2;
    config.sequences = 2;
    config.width = 48;
    config.height = 36;
    config.intrinsics = Intrinsics::for_size(48, 36).unwrap();
    let written = write_sequence(&config, &out).unwrap();
    assert_eq!(written.sequence_dirs.len(), 2);
    let read = |s: usize, name: &str| std::fs::read(written.sequence_dirs[s].join(name)).unwrap();
    assert_ne!(
        read(0, "frame-000001.pose.txt"),
        read(1, "frame-000001.pose.txt")
    );
    // Sequence 1 of a two-sequence scene is the single sequence of a one-sequence scene.
    config.sequences = 1;
    config.scene_name = "single".into();
    let single = write_sequence(&config, &out).unwrap();
    for name in [
        "frame-000001.pose.txt",
        "frame-000001.color.png",
        "frame-000001.depth.png",
    ] {
        assert_eq!(
            read(0, name),
            std::fs::read(single.sequence_dirs[0].join(name)).unwrap()
        );
    }
    std::fs::remove_dir_all(&out).unwrap();
}

fn matr(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_matr"))
        .args(args)
        .output()
        .unwrap()
}

#[test]
fn cli_refuses_to_overwrite_without_force() {
    let out = temp_dir("cli");
    let out_s = out.to_str().unwrap();
    let args = [
        "synth", "--out", out_s, "--frames", "2", "--width", "64", "--height", "48", "--seed", "9",
    ];
    let first = matr(&args);
    assert!(
        first.status.success(),
        "{}",
        String::from_utf8_lossy(&first.stderr)
    );
    let pose_file = out.join("synth-9/seq-01/frame-000001.pose.txt");
    let before = std::fs::read(&pose_file).unwrap();

    let again = matr(&args);
    assert!(!again.status.success());
    let stderr = String::from_utf8_lossy(&again.stderr);
    assert!(
        stderr.contains("already exists") && stderr.contains("synth-9"),
        "{stderr}"
    );
    assert_eq!(
        stderr.trim().lines().count(),
        1,
        "one-line message: {stderr}"
    );
    assert_eq!(std::fs::read(&pose_file).unwrap(), before);

    // --force replaces it, here with a different sequence length.
    let forced = matr(&[
        "synth", "--out", out_s, "--frames", "1", "--width", "64", "--height", "48", "--seed", "9",
        "--force",
    ]);
    assert!(
        forced.status.success(),
        "{}",
        String::from_utf8_lossy(&forced.stderr)
    );
    assert!(out.join("synth-9/seq-01/frame-000000.pose.txt").exists());
    assert!(
        !pose_file.exists(),
        "the old scene was replaced, not merged"
    );
    let listing = std::fs::read_dir(&out).unwrap().count();
    assert_eq!(listing, 1, "no temporary or backup folders left");

    let bad = matr(&["synth", "--out", out_s, "--frames", "0", "--scene", "other"]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("frames"));
    assert!(!out.join("other").exists());
    std::fs::remove_dir_all(&out).unwrap();
}

#[test]
fn frames_have_mostly_valid_depth_and_rich_texture() {
    let scene = Scene::generate(0);
    let k = Intrinsics::for_size(W, H).unwrap();
    let noise = SensorNoise::default();
    for (n, pose) in scene.camera_path(60).iter().enumerate().step_by(30) {
        let (rgb, depth) = scene.render_noisy(pose, &k, W, H, &noise, n as u64);
        let valid: Vec<f64> = depth
            .mm
            .iter()
            .filter(|&&d| d > 0)
            .map(|&d| d as f64 / 1000.0)
            .collect();
        let fraction = valid.len() as f64 / (W * H) as f64;
        assert!(
            fraction > 0.85 && fraction < 0.999,
            "frame {n}: valid depth fraction {fraction}"
        );
        let mean_depth = valid.iter().sum::<f64>() / valid.len() as f64;
        assert!(
            (1.0..4.0).contains(&mean_depth),
            "frame {n}: mean depth {mean_depth}"
        );

        let grey: Vec<f64> = rgb
            .pixels()
            .map(|p| (p.0[0] as f64 + p.0[1] as f64 + p.0[2] as f64) / 3.0)
            .collect();
        let mean = grey.iter().sum::<f64>() / grey.len() as f64;
        let std = (grey.iter().map(|g| (g - mean).powi(2)).sum::<f64>() / grey.len() as f64).sqrt();
        assert!(std > 15.0, "frame {n}: grey std {std}");
        // Texture everywhere, not just at a few edges: many 16×16 tiles have a mean horizontal
        // gradient above 3 grey levels (beyond the 2-level colour noise). Real 7-Scenes
        // redkitchen frames resized to 320×240 give 0.33–0.66 (frames 0, 200, 400); these give ~0.7.
        let (tw, th) = (W as usize / 16, H as usize / 16);
        let mut textured = 0;
        for ty in 0..th {
            for tx in 0..tw {
                let mut grad = 0.0;
                for r in ty * 16..ty * 16 + 16 {
                    for c in tx * 16..tx * 16 + 15 {
                        grad += (grey[r * W as usize + c + 1] - grey[r * W as usize + c]).abs();
                    }
                }
                textured += (grad / (16.0 * 15.0) > 3.0) as usize;
            }
        }
        assert!(
            textured as f64 > 0.5 * (tw * th) as f64,
            "frame {n}: {textured}/{} textured tiles",
            tw * th
        );
    }
}

/// A generated scene's colour is registered to its depth: `matr prepare --dataset 7scenes` must
/// not zoom it by 585/525 (every label would move, up to about 40 px at the borders), so without
/// `--no-rescale` it stops with one line naming the marker file, and writes nothing.
#[test]
fn prepare_refuses_the_seven_scenes_zoom_on_a_generated_scene() {
    let dir = temp_dir("prepare-zoom");
    let scenes = dir.join("scenes");
    let made = matr(&[
        "synth",
        "--out",
        scenes.to_str().unwrap(),
        "--frames",
        "26",
        // 160×120, not smaller: at 64×48 a pixel spans 5 cm at 3 m, and the label check's 5 mm
        // bar for noise-free scenes (docs/method/14-dataset-preparation.md §14.3) no longer holds.
        "--width",
        "160",
        "--height",
        "120",
        "--no-noise",
        "--seed",
        "5",
    ]);
    assert!(
        made.status.success(),
        "{}",
        String::from_utf8_lossy(&made.stderr)
    );
    let marker = scenes.join("synth-5").join(REGISTERED_COLOUR_MARKER);
    let text = std::fs::read_to_string(&marker).unwrap();
    assert!(text.contains("\"colour_registered_to_depth\": true") && text.contains("\"seed\": 5"));

    let out = dir.join("bench");
    let prepare = |extra: &[&str]| {
        let root = scenes.join("synth-5");
        let args = [
            "prepare",
            "--dataset",
            "7scenes",
            "--root",
            root.to_str().unwrap(),
        ];
        matr(&[&args[..], &["--out", out.to_str().unwrap()], extra].concat())
    };
    let refused = prepare(&[]);
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success());
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
    assert!(
        stderr.contains(marker.to_str().unwrap()) && stderr.contains("--no-rescale"),
        "{stderr}"
    );
    assert!(!out.exists(), "output written");
    let done = prepare(&["--no-rescale"]);
    assert!(
        done.status.success(),
        "{}",
        String::from_utf8_lossy(&done.stderr)
    );
    assert!(out.join("metadata.jsonl").exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A varied room: the same seed gives the same bits (geometry, camera, path, exposure, blur and
/// noise), and other seeds give other rooms and cameras.
#[test]
fn varied_rooms_are_deterministic_and_distinct() {
    let render = |seed: u64| {
        let scene = Scene::varied(seed);
        let camera = room_camera(seed, Some((W, H)));
        let path = scene.camera_path(6);
        let effects = scene.frame_effects(0, 5, &path);
        let noise = scene.sensor_noise();
        let (rgb, depth) = scene.render_frame(
            &path[5],
            &camera.intrinsics,
            W,
            H,
            Some(&noise),
            &effects,
            9,
        );
        (scene.room_size(), camera, rgb.into_raw(), depth.mm)
    };
    let a = render(11);
    assert_eq!(a, render(11));
    let others: Vec<_> = (12..16).map(render).collect();
    for o in &others {
        assert_ne!(a.0, o.0, "room sizes");
        assert_ne!(a.1, o.1, "cameras");
        assert_ne!(a.2, o.2, "colour");
    }
    // Resolution and focal length vary between rooms.
    let cams: Vec<_> = (0..20).map(|s| room_camera(s, None)).collect();
    assert!(cams.iter().any(|c| c.width == 320) && cams.iter().any(|c| c.width == 640));
    let fx: Vec<f64> = cams
        .iter()
        .map(|c| c.intrinsics.fx() / c.width as f64)
        .collect();
    let (lo, hi) = fx
        .iter()
        .fold((f64::INFINITY, 0.0f64), |(l, h), &f| (l.min(f), h.max(f)));
    assert!(
        lo >= 0.75 && hi <= 1.25 && hi - lo > 0.2,
        "fx/W in {lo}..{hi}"
    );
}

/// Exposure and blur touch only colour: a varied room's clean depth is the plain render's (so the
/// label tests' exactness carries over), and without noise the writer adds no holes or blur.
#[test]
fn varied_room_clean_depth_is_the_geometry() {
    let out = temp_dir("varied-clean");
    let mut config = SynthConfig::room(21, Some((96, 72)));
    config.frames = 3;
    config.noise = None;
    let written = write_sequence(&config, &out).unwrap();
    let scene = Scene::varied(21);
    let path = scene.camera_path(3);
    for (i, pose) in path.iter().enumerate() {
        let stem = written.sequence_dirs[0].join(format!("frame-{i:06}"));
        let depth = image::open(stem.with_extension("depth.png")).unwrap();
        let (_, plain) = scene.render(pose, &config.intrinsics, 96, 72);
        assert_eq!(depth.to_luma16().as_raw(), &plain.mm, "frame {i}");
        assert!(plain.mm.iter().all(|&d| d > 0), "clean depth has no holes");
    }
    std::fs::remove_dir_all(&out).unwrap();
}

/// The intrinsics file of a varied room says the focal length and principal point it was rendered
/// with, at its own resolution.
#[test]
fn varied_room_intrinsics_file_matches_the_rendered_resolution() {
    let out = temp_dir("varied-k");
    for seed in [3, 4] {
        let mut config = SynthConfig::room(seed, None);
        config.frames = 1;
        let written = write_sequence(&config, &out).unwrap();
        let colour = image::open(written.sequence_dirs[0].join("frame-000000.color.png")).unwrap();
        let (w, h) = colour.dimensions();
        assert_eq!((w, h), (config.width, config.height));
        let k = parse_matrix(&written.scene_dir.join("camera-intrinsics.txt"));
        assert_eq!(k[0][0], config.intrinsics.fx());
        assert_eq!(k[1][1], config.intrinsics.fy());
        assert_eq!(
            (k[0][2], k[1][2]),
            (config.intrinsics.cx(), config.intrinsics.cy())
        );
        assert!((0.75..=1.25).contains(&(k[0][0] / w as f64)));
        assert!((k[0][2] - w as f64 / 2.0).abs() <= 0.02 * w as f64 + 1e-9);
        let marker = std::fs::read_to_string(written.scene_dir.join(REGISTERED_COLOUR_MARKER));
        let marker: serde_json::Value = serde_json::from_str(&marker.unwrap()).unwrap();
        assert_eq!(marker["camera"]["width"], w);
        assert_eq!(marker["camera"]["intrinsics"][0], k[0][0]);
    }
    std::fs::remove_dir_all(&out).unwrap();
}

/// `matr synth --rooms 3` writes three distinct rooms that `matr prepare --dataset 7scenes
/// --no-rescale` prepares from the dataset folder directly; `--rooms 0` is one error line.
#[test]
fn cli_rooms_writes_preparable_rooms() {
    let dir = temp_dir("rooms");
    let rooms = dir.join("rooms");
    let rooms_s = rooms.to_str().unwrap();
    let made = matr(&[
        "synth", "--rooms", "3", "--seed", "40", "--frames", "26", "--width", "80", "--height",
        "60", "--out", rooms_s,
    ]);
    assert!(
        made.status.success(),
        "{}",
        String::from_utf8_lossy(&made.stderr)
    );
    let mut intrinsics = Vec::new();
    for seed in 40..43 {
        let scene = rooms.join(format!("room-{seed}"));
        assert!(scene.join("seq-01/frame-000025.depth.png").exists());
        intrinsics.push(std::fs::read(scene.join("camera-intrinsics.txt")).unwrap());
    }
    assert!(intrinsics[0] != intrinsics[1] && intrinsics[1] != intrinsics[2]);
    let bench = dir.join("bench");
    let prepared = matr(&[
        "prepare",
        "--dataset",
        "7scenes",
        "--no-rescale",
        "--root",
        rooms_s,
        "--out",
        bench.to_str().unwrap(),
    ]);
    let stderr = String::from_utf8_lossy(&prepared.stderr);
    assert!(prepared.status.success(), "{stderr}");
    assert!(stderr.contains("3 sequences"), "{stderr}");
    let metadata = std::fs::read_to_string(bench.join("metadata.jsonl")).unwrap();
    for seed in 40..43 {
        assert!(
            metadata.contains(&format!("room-{seed}")),
            "room-{seed} missing"
        );
    }

    let bad = matr(&["synth", "--rooms", "0", "--out", rooms_s]);
    let stderr = String::from_utf8_lossy(&bad.stderr);
    assert!(!bad.status.success());
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
    assert!(stderr.contains("--rooms"), "{stderr}");
    std::fs::remove_dir_all(&dir).unwrap();
}
