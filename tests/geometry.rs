//! Geometry basics: SE(3), camera, depth PNG, grid subsampling, against closed forms and
//! brute force.
#![allow(clippy::needless_range_loop)] // index loops mirror the formulas being checked

use matr::geometry::camera::{back_project, depth_is_valid, project_points};
use matr::geometry::{
    grid_subsample, CameraError, DepthError, DepthImage, GridError, Intrinsics, Rigid, Se3Error,
};
use matr::rng::SplitMix64;
use nalgebra::{Matrix3, Rotation3, Vector3};

/// Test randomness: the project's seeded SplitMix64 with the helpers these tests use.
struct Rng(SplitMix64);
impl Rng {
    fn new(seed: u64) -> Self {
        Rng(SplitMix64::new(seed))
    }
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        self.0.range(lo, hi)
    }
    fn rigid(&mut self) -> Rigid {
        let axis = Vector3::new(
            self.uniform(-1.0, 1.0),
            self.uniform(-1.0, 1.0),
            self.uniform(-1.0, 1.0),
        );
        let r = Rotation3::new(axis * self.uniform(0.1, 3.0));
        let t = Vector3::new(
            self.uniform(-2.0, 2.0),
            self.uniform(-2.0, 2.0),
            self.uniform(-2.0, 2.0),
        );
        Rigid::from_parts(*r.matrix(), t).unwrap()
    }
}

fn tmp_dir(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("matr-geometry-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn rigid_rows_round_trip_exactly_and_compose_inverse() {
    let mut rng = Rng::new(1);
    for _ in 0..20 {
        let a = rng.rigid();
        let b = rng.rigid();
        assert_eq!(Rigid::from_rows(&a.to_rows()).unwrap(), a);
        let p = [0.3f64, -1.2, 2.5];
        let ab = a * b;
        let direct = a.apply(&b.apply(&p));
        let composed = ab.apply(&p);
        for i in 0..3 {
            assert!((direct[i] - composed[i]).abs() < 1e-12);
        }
        let back = a.inverse().apply(&a.apply(&p));
        for i in 0..3 {
            assert!((back[i] - p[i]).abs() < 1e-12);
        }
        let v = a.apply_vector(&nalgebra::Vector3::from(p));
        assert_eq!([v.x, v.y, v.z], a.apply(&p));
        let pts = a.apply_points(&[[0.3, -1.2, 2.5]]);
        let exact = a.apply(&p);
        for i in 0..3 {
            assert!((pts[0][i] as f64 - exact[i]).abs() < 1e-6);
        }
    }
}

#[test]
fn rigidity_check_names_the_defect() {
    let mut m = Rigid::identity().to_rows();
    m[3] = [0.0, 0.0, 0.1, 1.0];
    assert!(matches!(Rigid::from_rows(&m), Err(Se3Error::BadLastRow(_))));
    let mut m = Rigid::identity().to_rows();
    m[0][0] = 1.002;
    assert!(matches!(
        Rigid::from_rows(&m),
        Err(Se3Error::NotOrthonormal { .. })
    ));
    let mut m = Rigid::identity().to_rows();
    m[2][2] = -1.0;
    assert!(matches!(
        Rigid::from_rows(&m),
        Err(Se3Error::BadDeterminant { .. })
    ));
    let mut m = Rigid::identity().to_rows();
    m[1][3] = f64::NAN;
    assert_eq!(Rigid::from_rows(&m), Err(Se3Error::NotFinite));
    // Within tolerance is accepted: recorded poses drift (7-Scenes: up to 2.8e-4) and JSON
    // round-offs must not be rejected.
    let mut m = Rigid::identity().to_rows();
    m[0][1] = 3e-4;
    m[2][2] = 1.0 - 4e-4;
    let drifted = Rigid::from_rows(&m).unwrap();
    let clean = drifted.orthonormalized();
    let r = clean.rotation;
    assert!((r.transpose() * r - Matrix3::identity()).amax() < 1e-12);
    assert!((r.determinant() - 1.0).abs() < 1e-12);
    assert!((r - drifted.rotation).amax() < 1e-3);
    assert_eq!(clean.translation, drifted.translation);
    // An exact rotation is a fixed point (up to rounding).
    let exact = Rng::new(3).rigid();
    assert!((exact.orthonormalized().rotation - exact.rotation).amax() < 1e-12);
    assert!(Rigid::from_parts(Matrix3::identity() * 2.0, Vector3::zeros()).is_err());
}

#[test]
fn rotation_angle_matches_axis_angle() {
    let r = Rotation3::new(Vector3::new(0.0, 0.0, 0.7));
    let t = Rigid::from_parts(*r.matrix(), Vector3::zeros()).unwrap();
    assert!((t.rotation_angle() - 0.7).abs() < 1e-12);
}

#[test]
fn intrinsics_file_is_parsed_and_validated() {
    let dir = tmp_dir("intrinsics");
    let good = dir.join("camera-intrinsics.txt");
    std::fs::write(&good, "585 0 320\n0 585.5 240\n0 0 1\n").unwrap();
    let k = Intrinsics::read_file(&good).unwrap();
    assert_eq!(k.to_array(), [585.0, 585.5, 320.0, 240.0]);

    let short = dir.join("short.txt");
    std::fs::write(&short, "585 0 320\n0 585 240\n").unwrap();
    let err = Intrinsics::read_file(&short).unwrap_err();
    assert!(matches!(err, CameraError::BadFile { .. }));
    assert!(err.to_string().contains("short.txt"), "{err}");

    let negative = dir.join("negative.txt");
    std::fs::write(&negative, "-585 0 320\n0 585 240\n0 0 1").unwrap();
    assert!(Intrinsics::read_file(&negative).is_err());
    assert!(Intrinsics::read_file(&dir.join("missing.txt")).is_err());
    for bad in [
        [585.0, 0.0, 320.0, 240.0],
        [0.0, 585.0, 320.0, 240.0],
        [585.0, -1.0, 320.0, 240.0],
        [585.0, 585.0, f64::NAN, 240.0],
        [f64::INFINITY, 585.0, 320.0, 240.0],
    ] {
        assert!(Intrinsics::from_array(bad).is_err(), "{bad:?}");
    }
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn back_projection_inverts_projection_and_drops_invalid_depth() {
    let k = Intrinsics::new(585.0, 580.0, 321.5, 239.0).unwrap();
    let (w, h) = (16, 12);
    let mut rng = Rng::new(7);
    let mm: Vec<u16> = (0..w * h)
        .map(|i| match i % 7 {
            0 => 0,
            1 => 65535,
            2 => 6001,
            3 => 6000,
            _ => rng.uniform(300.0, 5999.0) as u16,
        })
        .collect();
    let depth = DepthImage::new(w, h, mm.clone()).unwrap();
    let bp = back_project(&depth, &k);
    assert_eq!(bp.points.len(), w * h);
    for i in 0..w * h {
        assert_eq!(bp.valid[i], depth_is_valid(mm[i]));
        assert_eq!(bp.valid[i], mm[i] != 0 && mm[i] <= 6000);
        if !bp.valid[i] {
            assert_eq!(bp.points[i], [0.0; 3]);
        }
    }
    let (points, pixels) = bp.compact();
    assert_eq!(points.len(), bp.valid_count());
    // Projection is the exact inverse of back-projection (identity pose).
    let projected = project_points(&k, &Rigid::identity(), &points);
    for ((p, px), uv) in points.iter().zip(&pixels).zip(&projected) {
        let i = px[0] as usize * w + px[1] as usize;
        assert!((p[2] - mm[i] as f32 / 1000.0).abs() < 1e-6);
        assert!((uv[0] - px[0] as f32).abs() < 1e-3, "{uv:?} {px:?}");
        assert!((uv[1] - px[1] as f32).abs() < 1e-3);
    }
    // Closed form for one pixel: row 2, col 7 (flat index 39, a valid depth by construction).
    let i = 2 * w + 7;
    assert!(bp.valid[i]);
    let z = mm[i] as f64 / 1000.0;
    let expected = [(7.0 - 321.5) * z / 585.0, (2.0 - 239.0) * z / 580.0, z];
    for (got, want) in bp.points[i].iter().zip(expected) {
        assert!((*got as f64 - want).abs() < 1e-6);
    }
    // Through a transform: points moved into a "fragment" frame by T⁻¹ project back with T.
    let cloud_to_camera = Rng::new(11).rigid();
    let fragment = cloud_to_camera.inverse().apply_points(&points);
    let reprojected = project_points(&k, &cloud_to_camera, &fragment);
    for (uv, px) in reprojected.iter().zip(&pixels) {
        // f32 storage of the fragment coordinates (|x| up to ~8 m) costs ~1e-6 m, which is
        // 585 px · 1e-6 m / 0.3 m ≈ 2e-3 px at the nearest depth used here.
        assert!((uv[0] - px[0] as f32).abs() < 5e-3, "{uv:?} {px:?}");
        assert!((uv[1] - px[1] as f32).abs() < 5e-3);
    }
    // Behind the camera: Z clamps at 1e-8, giving huge coordinates rather than NaN.
    let behind = k.project(&[0.1, 0.1, -1.0]);
    assert!(behind.iter().all(|v| v.is_finite() && v.abs() > 1e6));
}

#[test]
fn depth_png_round_trips_and_rejects_8_bit() {
    let dir = tmp_dir("depth");
    let mm: Vec<u16> = (0..40 * 30).map(|i| (i * 37 % 65536) as u16).collect();
    let depth = DepthImage::new(40, 30, mm).unwrap();
    let path = dir.join("d.png");
    depth.write_png(&path).unwrap();
    assert_eq!(DepthImage::read_png(&path).unwrap(), depth);
    let names: Vec<_> = std::fs::read_dir(&dir).unwrap().collect();
    assert_eq!(names.len(), 1, "temporary file left behind");

    let gray8 = dir.join("g8.png");
    image::GrayImage::new(4, 4).save(&gray8).unwrap();
    let err = DepthImage::read_png(&gray8).unwrap_err();
    assert!(matches!(err, DepthError::NotSixteenBit { .. }));
    assert!(err.to_string().contains("g8.png"), "{err}");

    let junk = dir.join("junk.png");
    std::fs::write(&junk, b"not a png").unwrap();
    assert!(matches!(
        DepthImage::read_png(&junk),
        Err(DepthError::Io { .. })
    ));
    assert!(DepthImage::new(3, 3, vec![0; 8]).is_err());
    std::fs::remove_dir_all(dir).unwrap();
}

/// Brute-force grid subsampling with the documented rule, voxels sorted by integer coordinates.
fn grid_brute(points: &[[f32; 3]], v: f32) -> Vec<([i64; 3], [f32; 3])> {
    let mut min = [f32::INFINITY; 3];
    for p in points {
        for a in 0..3 {
            min[a] = min[a].min(p[a]);
        }
    }
    let o = min.map(|m| (m / v).floor() * v);
    let mut map = std::collections::BTreeMap::<[i64; 3], ([f64; 3], usize)>::new();
    for p in points {
        let key = [0, 1, 2].map(|a| ((p[a] - o[a]) / v).floor() as i64);
        let e = map.entry(key).or_insert(([0.0; 3], 0));
        for a in 0..3 {
            e.0[a] += p[a] as f64;
        }
        e.1 += 1;
    }
    map.into_iter()
        .map(|(k, (s, n))| (k, s.map(|x| (x / n as f64) as f32)))
        .collect()
}

#[test]
fn grid_subsampling_matches_brute_force_in_voxel_order() {
    for seed in 0..5u64 {
        let mut rng = Rng::new(seed);
        let n = 500 + 700 * seed as usize;
        let points: Vec<[f32; 3]> = (0..n)
            .map(|_| {
                [
                    rng.uniform(-1.3, 0.7) as f32,
                    rng.uniform(0.2, 1.0) as f32,
                    rng.uniform(-3.0, -2.5) as f32,
                ]
            })
            .collect();
        for v in [0.05f32, 0.1, 0.3] {
            let got = grid_subsample(&points, v).unwrap();
            let want = grid_brute(&points, v);
            assert_eq!(got.len(), want.len());
            for (g, (_, w)) in got.iter().zip(&want) {
                assert_eq!(g, w, "seed {seed} voxel {v}");
            }
        }
    }
    assert!(grid_subsample(&[], 0.1).unwrap().is_empty());
    assert_eq!(
        grid_subsample(&[[0.0, f32::NAN, 0.0]], 0.1),
        Err(GridError::NonFinitePoint { index: 0 })
    );
    assert!(grid_subsample(&[[0.0; 3]], 0.0).is_err());
    assert!(matches!(
        grid_subsample(&[[0.0; 3], [1e6, 0.0, 0.0]], 0.01),
        Err(GridError::ExtentTooLarge { .. })
    ));
}
