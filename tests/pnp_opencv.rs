//! matr's P3P, EPnP and reference-mode RANSAC against OpenCV's (fixtures/pnp, written by
//! fixtures/pnp/gen_opencv.py with opencv-python 5.1.0).

mod pnp_support;

use matr::geometry::Rigid;
use matr::pnp::{
    epnp, p3p, solve_pnp_ransac, sq_error_in_front, Intrinsics, PnpOutcome, RansacParams,
};
use nalgebra::{Matrix3, Vector2, Vector3};
use pnp_support::pose_errors;
use std::path::PathBuf;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("fixtures/pnp")
        .join(name)
}

/// A float64 or int64 array as f64 values plus its shape.
fn load(name: &str) -> (Vec<f64>, Vec<usize>) {
    let bytes = std::fs::read(fixture(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
    let npy = npyz::NpyFile::new(&bytes[..]).unwrap();
    let shape = npy.shape().iter().map(|&s| s as usize).collect();
    let data = match npy.dtype().descr().as_str() {
        "'<i8'" => npy
            .into_vec::<i64>()
            .unwrap()
            .into_iter()
            .map(|v| v as f64)
            .collect(),
        _ => npy.into_vec::<f64>().unwrap(),
    };
    (data, shape)
}

fn intrinsics() -> Intrinsics {
    let (k, _) = load("intrinsics.npy");
    Intrinsics::new(k[0], k[1], k[2], k[3]).unwrap()
}

fn pose34(v: &[f64]) -> Rigid {
    Rigid {
        rotation: Matrix3::from_fn(|i, j| v[4 * i + j]),
        translation: Vector3::new(v[3], v[7], v[11]),
    }
}

/// (points, pixels as (row, col)) from an (n, 5) correspondence file.
fn correspondences(name: &str) -> (Vec<Vector3<f64>>, Vec<[f64; 2]>) {
    let (v, shape) = load(name);
    assert_eq!(shape[1], 5);
    let rows = v.chunks_exact(5);
    (
        rows.clone()
            .map(|r| Vector3::new(r[2], r[3], r[4]))
            .collect(),
        rows.map(|r| [r[0], r[1]]).collect(),
    )
}

/// Root-mean-square reprojection error in pixels.
fn rms_px(pose: &Rigid, points: &[Vector3<f64>], pixels: &[[f64; 2]], k: &Intrinsics) -> f64 {
    let sum: f64 = points
        .iter()
        .zip(pixels)
        .map(|(p, &px)| sq_error_in_front(pose, p, &k.normalise(px), k.fx(), k.fy()))
        .sum();
    (sum / points.len() as f64).sqrt()
}

#[test]
fn p3p_solutions_match_opencv() {
    let k = intrinsics();
    let (world, shape) = load("p3p_world.npy");
    let (pixels, _) = load("p3p_pixels.npy");
    let (solutions, _) = load("p3p_solutions.npy");
    let (counts, _) = load("p3p_counts.npy");
    assert_eq!(shape[0], 40);
    for p in 0..shape[0] {
        let w =
            [0, 1, 2].map(|i| Vector3::from_column_slice(&world[9 * p + 3 * i..9 * p + 3 * i + 3]));
        let rays = [0, 1, 2].map(|i| {
            let x = k.normalise([pixels[6 * p + 2 * i], pixels[6 * p + 2 * i + 1]]);
            Vector3::new(x.x, x.y, 1.0)
        });
        let ours = p3p(&w, &rays);
        let theirs: Vec<Rigid> = (0..counts[p] as usize)
            .map(|s| pose34(&solutions[48 * p + 12 * s..48 * p + 12 * s + 12]))
            .collect();
        // Same solution sets, matched both ways. Both solvers are closed-form in f64 on exact
        // data; the worst difference seen is ~1e-11°, so 1e-8° / 1e-10 m leaves ample margin.
        assert_eq!(ours.len(), theirs.len(), "problem {p}");
        for (a, b) in [
            (&theirs[..], ours.as_slice()),
            (ours.as_slice(), &theirs[..]),
        ] {
            for pose in a {
                assert!(
                    b.iter().any(|q| {
                        let (r, t) = pose_errors(pose, q);
                        r < 1e-8 && t < 1e-10
                    }),
                    "problem {p}: unmatched solution {pose:?}"
                );
            }
        }
    }
}

#[test]
fn epnp_matches_opencv() {
    let k = intrinsics();
    for i in 0..6 {
        let (points, pixels) = correspondences(&format!("epnp_{i:02}_corr.npy"));
        let xn: Vec<Vector2<f64>> = pixels.iter().map(|&p| k.normalise(p)).collect();
        let ours = epnp(&points, &xn).unwrap();
        let (theirs, _) = load(&format!("epnp_{i:02}_pose.npy"));
        let theirs = pose34(&theirs);
        let (r, t) = pose_errors(&ours, &theirs);
        if i == 0 {
            // Noise-free: both are exact up to rounding.
            assert!(r < 1e-9 && t < 1e-11, "{r}° {t} m");
            continue;
        }
        // With pixel noise the two EPnP variants (different beta linearisations and
        // Gauss–Newton details) land on slightly different poses, both at noise level (0.02–
        // 0.1° and 2–9 mm here), so agreement is asserted at 0.25° / 2 cm, and matr must fit the
        // data about as well as OpenCV (reprojection RMS, EPnP's own selection criterion).
        assert!(r < 0.25 && t < 0.02, "problem {i}: {r}° {t} m");
        let (ours_rms, theirs_rms) = (
            rms_px(&ours, &points, &pixels, &k),
            rms_px(&theirs, &points, &pixels, &k),
        );
        // Seen: matr's RMS is 10 % lower to 6 % higher than OpenCV's; both are a few % above
        // the least-squares optimum, which neither EPnP variant computes.
        assert!(
            ours_rms <= 1.1 * theirs_rms,
            "problem {i}: {ours_rms} vs {theirs_rms} px"
        );
    }
}

#[test]
fn reference_ransac_matches_opencv() {
    let k = intrinsics();
    for i in 0..3 {
        let (points, pixels) = correspondences(&format!("ransac_{i:02}_corr.npy"));
        let n = points.len();
        let r = solve_pnp_ransac(&points, &pixels, &k, &RansacParams::reference()).unwrap();
        let PnpOutcome::Estimate {
            transform, inliers, ..
        } = r
        else {
            panic!("problem {i}: {r:?}");
        };
        let (theirs, _) = load(&format!("ransac_{i:02}_pose.npy"));
        let (mask, _) = load(&format!("ransac_{i:02}_inliers.npy"));
        // Different random samples give slightly different winning hypotheses, hence inlier
        // sets that may differ at the 8 px boundary; the EPnP re-fits then differ at noise level.
        let agree = mask
            .iter()
            .zip(&inliers)
            .filter(|(a, b)| (**a > 0.5) == **b)
            .count();
        assert!(agree as f64 >= 0.99 * n as f64, "problem {i}: {agree}/{n}");
        let (rot, t) = pose_errors(&transform, &pose34(&theirs));
        assert!(rot < 0.25 && t < 0.02, "problem {i}: {rot}° {t} m");
        let lo = solve_pnp_ransac(&points, &pixels, &k, &RansacParams::default()).unwrap();
        let (rot, t) = pose_errors(lo.transform().expect("LO finds a pose"), &pose34(&theirs));
        assert!(rot < 0.25 && t < 0.02, "LO, problem {i}: {rot}° {t} m");
    }
}
