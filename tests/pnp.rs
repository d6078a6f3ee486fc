//! PnP solvers and RANSAC on seeded synthetic data (see tests/pnp_support).

mod pnp_support;

use matr::geometry::Rigid;
use matr::pnp::{
    epnp, p3p, refine_lm, solve_pnp_ransac, sq_error_in_front, Intrinsics, Loss, NoPoseReason,
    PnpError, PnpOutcome, RansacMode, RansacParams,
};
use matr::rng::SplitMix64;
use nalgebra::{Vector2, Vector3};
use pnp_support::{kinect, pose_errors, random_pose, scene, Synthetic};

fn normalised(s: &Synthetic) -> Vec<Vector2<f64>> {
    s.pixels.iter().map(|&p| s.k.normalise(p)).collect()
}

fn sum_sq_reprojection(pose: &Rigid, s: &Synthetic) -> f64 {
    let xn = normalised(s);
    s.points
        .iter()
        .zip(&xn)
        .map(|(p, x)| sq_error_in_front(pose, p, x, s.k.fx(), s.k.fy()))
        .sum()
}

#[test]
fn p3p_recovers_the_truth_and_every_solution_is_exact() {
    let mut total_solutions = 0;
    for seed in 0..500 {
        let s = scene(seed, 3, 1.0, 0.0, false);
        let world = [s.points[0], s.points[1], s.points[2]];
        let xn = normalised(&s);
        let rays = [0, 1, 2].map(|i| Vector3::new(xn[i].x, xn[i].y, 1.0));
        let solutions = p3p(&world, &rays);
        assert!(!solutions.is_empty() && solutions.len() <= 4, "seed {seed}");
        total_solutions += solutions.len();
        // Every solution is a proper rotation that puts each point in front, on its ray...
        for pose in solutions.as_slice() {
            assert!((pose.rotation.determinant() - 1.0).abs() < 1e-9);
            assert!(
                (pose.rotation.transpose() * pose.rotation - nalgebra::Matrix3::identity()).norm()
                    < 1e-9
            );
            for i in 0..3 {
                let c = pose.apply_vector(&world[i]);
                assert!(c.z > 0.0);
                // Angular error of the ray; 1e-9 rad is ~6e-7 px at f = 585.
                assert!(
                    c.normalize().cross(&rays[i].normalize()).norm() < 1e-9,
                    "seed {seed}"
                );
            }
        }
        // ...and one of them is the ground truth.
        let best = solutions
            .as_slice()
            .iter()
            .map(|p| pose_errors(p, &s.truth))
            .min_by(|a, b| (a.0 + a.1).total_cmp(&(b.0 + b.1)))
            .unwrap();
        assert!(best.0 < 1e-6 && best.1 < 1e-8, "seed {seed}: {best:?}");
    }
    // Random triangles have 2 solutions most of the time, sometimes 4: not always one.
    assert!(total_solutions > 500 * 3 / 2, "{total_solutions}");
}

#[test]
fn p3p_rejects_degenerate_triangles() {
    let rays = [
        Vector3::new(0.1, 0.0, 1.0),
        Vector3::new(0.0, 0.1, 1.0),
        Vector3::new(-0.1, 0.0, 1.0),
    ];
    let collinear = [
        Vector3::new(0.0, 0.0, 3.0),
        Vector3::new(1.0, 1.0, 3.0),
        Vector3::new(2.0, 2.0, 3.0),
    ];
    assert!(p3p(&collinear, &rays).is_empty());
    let coincident = [Vector3::new(1.0, 2.0, 3.0); 3];
    assert!(p3p(&coincident, &rays).is_empty());
    let world = [
        Vector3::new(0.0, 0.0, 3.0),
        Vector3::new(1.0, 0.0, 3.0),
        Vector3::new(0.0, 1.0, 3.0),
    ];
    let parallel = [rays[0], rays[0], rays[2]];
    assert!(p3p(&world, &parallel).is_empty());
    let nan = [Vector3::new(f64::NAN, 0.0, 1.0), rays[1], rays[2]];
    assert!(p3p(&world, &nan).is_empty());
}

#[test]
fn epnp_is_exact_without_noise_planar_and_not() {
    for planar in [false, true] {
        for (seed, n) in [4usize, 5, 6, 10, 50, 200, 1000].into_iter().enumerate() {
            for rep in 0..5u64 {
                let s = scene(1000 * rep + seed as u64, n, 1.0, 0.0, planar);
                let pose = epnp(&s.points, &normalised(&s)).unwrap();
                let (r, t) = pose_errors(&pose, &s.truth);
                // Exact data: the error is rounding in the eigen/SVD steps, amplified by the
                // conditioning of 4–6 point problems; 1e-6° and 1e-7 m are far below noise.
                assert!(
                    r < 1e-6 && t < 1e-7,
                    "planar {planar}, n {n}, rep {rep}: {r}° {t} m"
                );
            }
        }
    }
}

#[test]
fn epnp_is_accurate_with_noise() {
    let s = scene(3, 500, 1.0, 1.0, false);
    let (r, t) = pose_errors(&epnp(&s.points, &normalised(&s)).unwrap(), &s.truth);
    assert!(r < 0.5 && t < 0.05, "{r}° {t} m");
}

#[test]
fn epnp_rejects_bad_input() {
    let s = scene(1, 10, 1.0, 0.0, false);
    let xn = normalised(&s);
    assert_eq!(
        epnp(&s.points[..3], &xn[..3]),
        Err(PnpError::TooFewPoints { needed: 4, got: 3 })
    );
    assert!(matches!(
        epnp(&s.points, &xn[..9]),
        Err(PnpError::LengthMismatch { .. })
    ));
    let line: Vec<_> = (0..10)
        .map(|i| Vector3::new(i as f64, 2.0 * i as f64, 5.0))
        .collect();
    assert_eq!(epnp(&line, &xn), Err(PnpError::DegeneratePoints));
    let mut nan = s.points.clone();
    nan[4].y = f64::NAN;
    assert_eq!(epnp(&nan, &xn), Err(PnpError::NonFinite { index: 4 }));
}

#[test]
fn lm_lowers_the_reprojection_error() {
    let mut rng = SplitMix64::new(11);
    for seed in 0..20 {
        let s = scene(seed, 200, 1.0, 1.0, seed % 2 == 0);
        let xn = normalised(&s);
        // Start from the truth perturbed by ~1° and a few cm.
        let delta = random_pose(&mut rng);
        let small =
            nalgebra::Rotation3::new(delta.rotation.transpose().column(0) * 0.02).into_inner();
        let start = Rigid {
            rotation: small * s.truth.rotation,
            translation: s.truth.translation + delta.translation * 0.03,
        };
        let refined = refine_lm(
            &s.points,
            &xn,
            s.k.fx(),
            s.k.fy(),
            &start,
            Loss::Squared,
            20,
        );
        let (before, after) = (
            sum_sq_reprojection(&start, &s),
            sum_sq_reprojection(&refined, &s),
        );
        // With 1 px noise the optimum is ~2 px² per point; the truth itself is near that.
        assert!(
            after < before && after < 1.05 * sum_sq_reprojection(&s.truth, &s),
            "seed {seed}"
        );
        let (r, t) = pose_errors(&refined, &s.truth);
        assert!(r < 0.5 && t < 0.05, "seed {seed}: {r}° {t} m");
        // From EPnP too (already close): LM must not make it worse.
        let e = epnp(&s.points, &xn).unwrap();
        let e_refined = refine_lm(&s.points, &xn, s.k.fx(), s.k.fy(), &e, Loss::Squared, 20);
        assert!(sum_sq_reprojection(&e_refined, &s) <= sum_sq_reprojection(&e, &s));
    }
}

fn ransac(s: &Synthetic, params: &RansacParams) -> PnpOutcome {
    solve_pnp_ransac(&s.points, &s.pixels, &s.k, params).unwrap()
}

/// The estimated transform, or a panic showing what came back instead.
fn pose_of(outcome: &PnpOutcome) -> Rigid {
    *outcome
        .transform()
        .unwrap_or_else(|| panic!("no pose: {outcome:?}"))
}

#[test]
fn ransac_recovers_the_pose_at_50_30_and_10_percent_inliers() {
    for params in [RansacParams::default(), RansacParams::reference()] {
        for (ratio, seeds) in [(0.5, 0..4u64), (0.3, 10..14), (0.1, 20..22)] {
            for seed in seeds {
                let s = scene(seed, 500, ratio, 1.0, false);
                let result = ransac(&s, &RansacParams { seed, ..params });
                let PnpOutcome::Estimate {
                    transform: pose,
                    inliers,
                    iterations,
                } = &result
                else {
                    panic!("{:?} {ratio} {seed}: {result:?}", params.mode);
                };
                let (r, t) = pose_errors(pose, &s.truth);
                assert!(
                    r < 2.0 && t < 0.05,
                    "{:?} ratio {ratio} seed {seed}: {r}° {t} m",
                    params.mode
                );
                // Most true inliers are found and few outliers are accepted.
                let true_inliers = s.inlier.iter().filter(|&&x| x).count();
                let found = (0..500).filter(|&i| inliers[i] && s.inlier[i]).count();
                assert!(
                    found as f64 >= 0.9 * true_inliers as f64,
                    "{:?} {ratio} {seed}",
                    params.mode
                );
                assert!(*iterations >= 1 && *iterations <= params.max_iterations);
            }
        }
    }
}

#[test]
fn ransac_handles_planar_scenes() {
    // A wall seen at an angle: P3P hypotheses are fine, the reference mode's final EPnP must
    // use its planar (three control point) branch.
    for params in [RansacParams::default(), RansacParams::reference()] {
        for seed in 30..33 {
            let s = scene(seed, 400, 0.3, 1.0, true);
            let pose = pose_of(&ransac(&s, &RansacParams { seed, ..params }));
            let (r, t) = pose_errors(&pose, &s.truth);
            assert!(
                r < 2.0 && t < 0.05,
                "{:?} seed {seed}: {r}° {t} m",
                params.mode
            );
        }
    }
}

#[test]
fn lo_ransac_reaches_the_least_squares_fit_to_the_true_inliers() {
    // Oracle: LM from the ground truth on exactly the true inliers, i.e. what a perfect outlier
    // classifier followed by least squares would return. LO-RANSAC must land next to it; the
    // tolerance (0.03°, 2 mm) is ~1/3 of that fit's own error against the truth at 1 px noise.
    for (ratio, seed) in [(0.3, 1u64), (0.3, 2), (0.1, 10_101), (0.1, 10_103)] {
        let s = scene(seed, 1000, ratio, 1.0, false);
        let (w, x): (Vec<_>, Vec<_>) = (0..s.points.len())
            .filter(|&i| s.inlier[i])
            .map(|i| (s.points[i], s.k.normalise(s.pixels[i])))
            .unzip();
        let oracle = refine_lm(&w, &x, s.k.fx(), s.k.fy(), &s.truth, Loss::Squared, 50);
        let lo = pose_of(&ransac(&s, &RansacParams::default()));
        let (r, t) = pose_errors(&lo, &oracle);
        assert!(
            r < 0.03 && t < 0.002,
            "ratio {ratio} seed {seed}: {r}° {t} m from the oracle"
        );
    }
}

#[test]
fn lo_ransac_is_more_accurate_than_the_reference() {
    // LO's final LM on all inliers should beat a P3P hypothesis + EPnP re-fit on average.
    let (mut lo_err, mut ref_err) = (0.0, 0.0);
    for seed in 0..6 {
        let s = scene(seed, 400, 0.5, 1.0, false);
        lo_err += pose_errors(&pose_of(&ransac(&s, &RansacParams::default())), &s.truth).0;
        ref_err += pose_errors(&pose_of(&ransac(&s, &RansacParams::reference())), &s.truth).0;
    }
    assert!(lo_err <= ref_err, "LO {lo_err}° vs reference {ref_err}°");
}

#[test]
fn ransac_is_deterministic_for_a_seed() {
    let s = scene(5, 300, 0.3, 1.0, false);
    for mode in [RansacMode::LoRansac, RansacMode::Reference] {
        let params = RansacParams {
            mode,
            seed: 42,
            ..RansacParams::default()
        };
        let (a, b) = (ransac(&s, &params), ransac(&s, &params));
        let bits = |r: &PnpOutcome| {
            pose_of(r)
                .to_rows()
                .as_flattened()
                .iter()
                .map(|v| v.to_bits())
                .collect::<Vec<_>>()
        };
        assert_eq!(bits(&a), bits(&b));
        assert_eq!(a, b, "same inliers and iterations");
    }
}

#[test]
fn four_points_are_solved_directly() {
    let s = scene(8, 4, 1.0, 0.0, false);
    for params in [RansacParams::default(), RansacParams::reference()] {
        let r = ransac(&s, &params);
        let (rot, t) = pose_errors(&pose_of(&r), &s.truth);
        assert!(rot < 1e-6 && t < 1e-8, "{:?}: {rot} {t}", params.mode);
        assert_eq!((r.inlier_count(), r.iterations()), (4, 1));
    }
}

#[test]
fn ransac_reports_geometric_failures_as_null_with_a_reason() {
    let k = kinect();
    let params = RansacParams::default();
    let run = |points: &[Vector3<f64>], pixels: &[[f64; 2]]| {
        let mut reasons = Vec::new();
        for mode in [RansacMode::LoRansac, RansacMode::Reference] {
            let r = solve_pnp_ransac(points, pixels, &k, &RansacParams { mode, ..params }).unwrap();
            let PnpOutcome::NoPose { reason, .. } = r else {
                panic!("{r:?}");
            };
            reasons.push(reason);
        }
        reasons
    };
    let s = scene(2, 50, 1.0, 0.0, false);
    assert_eq!(
        run(&s.points[..3], &s.pixels[..3]),
        [NoPoseReason::TooFewCorrespondences(3); 2]
    );
    assert_eq!(run(&[], &[]), [NoPoseReason::TooFewCorrespondences(0); 2]);
    let line: Vec<_> = (0..50)
        .map(|i| Vector3::new(0.1 * i as f64, -0.05 * i as f64, 3.0))
        .collect();
    assert_eq!(run(&line, &s.pixels), [NoPoseReason::DegeneratePoints; 2]);
    // Coordinates whose squares overflow: no pose, no hang, no panic.
    let huge: Vec<_> = s.points.iter().map(|p| p * 1e200).collect();
    assert_eq!(run(&huge, &s.pixels), [NoPoseReason::DegeneratePoints; 2]);
    let same = vec![Vector3::new(0.3, 0.2, 4.0); 50];
    assert_eq!(run(&same, &s.pixels), [NoPoseReason::DegeneratePoints; 2]);
    assert_eq!(
        run(&s.points, &vec![[100.0, 200.0]; 50]),
        [NoPoseReason::DegenerateImage; 2]
    );
    // Every point behind the camera: the pixels are the projections of points with Z < 0, which
    // no pose with the points in front reproduces (non-planar scene).
    let mut rng = SplitMix64::new(9);
    let truth = random_pose(&mut rng);
    let mut points = Vec::new();
    let mut pixels = Vec::new();
    // Few points and a 2 px threshold, so that no spurious 4-inlier consensus can form.
    for _ in 0..8 {
        let (row, col) = (rng.next_f64() * 480.0, rng.next_f64() * 640.0);
        let camera = -Vector3::new((col - k.cx()) / k.fx(), (row - k.cy()) / k.fy(), 1.0)
            * (1.0 + 5.0 * rng.next_f64());
        points.push(truth.rotation.transpose() * (camera - truth.translation));
        pixels.push([row, col]);
    }
    let strict = RansacParams {
        threshold_px: 2.0,
        ..params
    };
    for mode in [RansacMode::LoRansac, RansacMode::Reference] {
        let r = solve_pnp_ransac(&points, &pixels, &k, &RansacParams { mode, ..strict }).unwrap();
        let PnpOutcome::NoPose { reason, .. } = r else {
            panic!("{r:?}");
        };
        assert!(
            matches!(
                reason,
                NoPoseReason::NoConsensus | NoPoseReason::BehindCamera
            ),
            "{reason:?}"
        );
    }
}

#[test]
fn ransac_rejects_invalid_input_with_typed_errors() {
    let s = scene(4, 20, 1.0, 0.0, false);
    let p = RansacParams::default();
    let err =
        |points: &[Vector3<f64>], pixels: &[[f64; 2]], k: Intrinsics, params: RansacParams| {
            solve_pnp_ransac(points, pixels, &k, &params).unwrap_err()
        };
    let mut nan = s.points.clone();
    nan[7].x = f64::NAN;
    assert_eq!(
        err(&nan, &s.pixels, s.k, p),
        PnpError::NonFinite { index: 7 }
    );
    let mut inf = s.pixels.clone();
    inf[3][1] = f64::INFINITY;
    assert_eq!(
        err(&s.points, &inf, s.k, p),
        PnpError::NonFinite { index: 3 }
    );
    assert!(matches!(
        err(&s.points, &s.pixels[..19], s.k, p),
        PnpError::LengthMismatch {
            points: 20,
            pixels: 19
        }
    ));
    for bad in [
        RansacParams {
            threshold_px: 0.0,
            ..p
        },
        RansacParams {
            confidence: 1.0,
            ..p
        },
        RansacParams {
            max_iterations: 0,
            ..p
        },
    ] {
        assert!(matches!(
            err(&s.points, &s.pixels, s.k, bad),
            PnpError::BadParameter { .. }
        ));
    }
}
