//! Seeded synthetic PnP problems shared by the PnP tests and `benches/pnp.rs`: a 640×480 camera
//! with f = 585 px, points at 1–6 m, Gaussian pixel noise and uniform outliers over the image.
#![allow(dead_code)]

use matr::geometry::Rigid;
use matr::pnp::Intrinsics;
use matr::rng::SplitMix64;
use nalgebra::{Matrix3, UnitQuaternion, Vector3, Vector4};

pub const WIDTH: f64 = 640.0;
pub const HEIGHT: f64 = 480.0;

pub fn kinect() -> Intrinsics {
    Intrinsics::seven_scenes()
}

pub struct Synthetic {
    pub points: Vec<Vector3<f64>>,
    /// (row, col) per docs/conventions.md.
    pub pixels: Vec<[f64; 2]>,
    pub truth: Rigid,
    pub inlier: Vec<bool>,
    pub k: Intrinsics,
}

/// A uniformly random rotation (normalised Gaussian quaternion).
pub fn random_rotation(rng: &mut SplitMix64) -> Matrix3<f64> {
    let q = Vector4::new(rng.normal(), rng.normal(), rng.normal(), rng.normal());
    UnitQuaternion::from_quaternion(nalgebra::Quaternion::from(q))
        .to_rotation_matrix()
        .into_inner()
}

pub fn random_pose(rng: &mut SplitMix64) -> Rigid {
    let t = Vector3::new(
        rng.next_f64() * 2.0 - 1.0,
        rng.next_f64() * 2.0 - 1.0,
        rng.next_f64() * 2.0 - 1.0,
    );
    Rigid {
        rotation: random_rotation(rng),
        translation: t,
    }
}

/// `n` correspondences, a fraction `inlier_ratio` of them exact projections plus N(0, noise²)
/// pixel noise, the rest with a uniformly random pixel. `planar`: the camera-frame points lie
/// on one tilted plane instead of at random depths.
pub fn scene(seed: u64, n: usize, inlier_ratio: f64, noise_px: f64, planar: bool) -> Synthetic {
    let mut rng = SplitMix64::new(seed);
    let k = kinect();
    let truth = random_pose(&mut rng);
    let plane_normal = Vector3::new(0.3 * rng.normal(), 0.3 * rng.normal(), 1.0).normalize();
    let plane_offset = 2.0 + 2.0 * rng.next_f64();
    let n_inliers = (inlier_ratio * n as f64).round() as usize;
    let mut points = Vec::with_capacity(n);
    let mut pixels = Vec::with_capacity(n);
    let mut inlier = Vec::with_capacity(n);
    for i in 0..n {
        let (row, col) = (rng.next_f64() * HEIGHT, rng.next_f64() * WIDTH);
        let ray = Vector3::new((col - k.cx()) / k.fx(), (row - k.cy()) / k.fy(), 1.0);
        let depth = if planar {
            plane_offset / plane_normal.dot(&ray)
        } else {
            1.0 + 5.0 * rng.next_f64()
        };
        let camera = ray * depth;
        points.push(truth.rotation.transpose() * (camera - truth.translation));
        if i < n_inliers {
            pixels.push([row + noise_px * rng.normal(), col + noise_px * rng.normal()]);
            inlier.push(true);
        } else {
            pixels.push([rng.next_f64() * HEIGHT, rng.next_f64() * WIDTH]);
            inlier.push(false);
        }
    }
    // Shuffle so that inliers are not a prefix (RANSAC must not benefit from input order).
    for i in (1..n).rev() {
        let j = rng.below(i + 1);
        points.swap(i, j);
        pixels.swap(i, j);
        inlier.swap(i, j);
    }
    Synthetic {
        points,
        pixels,
        truth,
        inlier,
        k,
    }
}

/// Rotation error in degrees and translation error in the translation's units. The angle comes
/// from the chord ‖R₁ − R₂‖_F = 2√2·sin(θ/2), accurate down to rounding (acos of the trace
/// is not: it loses half the digits near θ = 0).
pub fn pose_errors(estimate: &Rigid, truth: &Rigid) -> (f64, f64) {
    let chord = (estimate.rotation - truth.rotation).norm() / (2.0 * 2f64.sqrt());
    (
        (2.0 * chord.min(1.0).asin()).to_degrees(),
        (estimate.translation - truth.translation).norm(),
    )
}
