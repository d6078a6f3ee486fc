//! Robust PnP: RANSAC over P3P hypotheses, in two modes.
//!
//! * [`RansacMode::Reference`] replicates OpenCV's `solvePnPRansac` with `SOLVEPNP_P3P` as
//!   docs/method/11-evaluation.md §11.2 describes it: 4-point samples (P3P on three, the fourth
//!   picks among the solutions), inlier iff squared reprojection error ≤ threshold², a hypothesis
//!   replaces the best if it has more than max(best, 3) inliers, OpenCV's adaptive iteration count,
//!   a final EPnP re-fit on the inliers; N = 4 is solved directly. Only the random sequence
//!   differs.
//! * [`RansacMode::LoRansac`] (default) is faster and more accurate, through three general
//!   techniques:
//!   1. *3-point samples, every P3P solution scored.* A hypothesis is good as soon as its three
//!      points are inliers, so a sample succeeds with probability ε³ instead of ε⁴: ten times
//!      fewer samples at ε = 0.1 (OpenCV's adaptive rule needs ~46 000 there).
//!   2. *SPRT early rejection* (Matas & Chum, "Randomized RANSAC with Sequential Probability
//!      Ratio Test", ICCV 2005): points are checked in a random order and a hypothesis is
//!      dropped once the likelihood ratio of "bad model" (inlier probability δ, estimated
//!      online from rejected models) over "good model" (ε, the best inlier ratio so far)
//!      exceeds A; bad models are typically dismissed after a few dozen points instead of N.
//!      A good model is lost with probability ≤ 1/A, which the stopping rule accounts for.
//!   3. *Local optimisation* (Chum, Matas & Kittler, "Locally Optimized RANSAC", DAGM 2003):
//!      every new best is re-fitted by Levenberg–Marquardt on its inliers until the inlier set
//!      stops growing, so the inlier-ratio estimate (hence the adaptive stop) reaches the true
//!      ratio after the first good sample; a final LM refinement on the inliers gives the pose.
//!      Both use a Cauchy loss (scale τ/2), so outliers that fall just under the threshold τ
//!      barely move the pose: it ends within a few thousandths of a degree of the
//!      least-squares fit to the true inliers (tests/pnp.rs).
//!
//!   Inliers must also lie in front of the camera (cheirality).

use super::epnp::{epnp, principal_axes};
use super::p3p::p3p;
use super::refine::{refine_lm, Loss};
use super::{Intrinsics, PnpError};
use crate::geometry::Rigid;
use crate::rng::SplitMix64;
use nalgebra::{Vector2, Vector3};
use std::fmt;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RansacMode {
    /// OpenCV `solvePnPRansac(SOLVEPNP_P3P)` semantics (docs/method/11-evaluation.md §11.2).
    Reference,
    /// 3-point samples, SPRT pre-test, local optimisation, final LM.
    LoRansac,
}

impl RansacMode {
    /// The mode's name on the command line and in output files: `reference` or `lo`.
    pub fn name(self) -> &'static str {
        match self {
            RansacMode::Reference => "reference",
            RansacMode::LoRansac => "lo",
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RansacParams {
    pub mode: RansacMode,
    /// Inlier threshold on the reprojection distance, pixels.
    pub threshold_px: f64,
    /// Upper bound on the number of samples.
    pub max_iterations: usize,
    /// Probability of having drawn at least one good sample when the adaptive rule stops.
    pub confidence: f64,
    pub seed: u64,
}

impl Default for RansacParams {
    /// LO-RANSAC with the reference threshold and budget. Confidence 0.9999 (PoseLib's default)
    /// instead of OpenCV's 0.99: the cheap sampler can afford the extra samples, and it keeps
    /// the failure rate per call at ~1e-4 rather than ~1e-2.
    fn default() -> Self {
        RansacParams {
            mode: RansacMode::LoRansac,
            threshold_px: 8.0,
            max_iterations: 50_000,
            confidence: 0.9999,
            seed: 0,
        }
    }
}

impl RansacParams {
    /// The settings of docs/method/11-evaluation.md §11.2: P3P, 8 px, 50 000 iterations, confidence
    /// 0.99.
    pub fn reference() -> Self {
        RansacParams {
            mode: RansacMode::Reference,
            confidence: 0.99,
            ..RansacParams::default()
        }
    }
}

/// Why a valid input produced no pose.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NoPoseReason {
    /// Fewer than four correspondences (the count is given).
    TooFewCorrespondences(usize),
    /// All 3D points coincide or lie on one line.
    DegeneratePoints,
    /// All pixels coincide.
    DegenerateImage,
    /// No hypothesis had more than three inliers.
    NoConsensus,
    /// The best hypothesis puts (most of) its inliers behind the camera.
    BehindCamera,
}

impl fmt::Display for NoPoseReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            NoPoseReason::TooFewCorrespondences(n) => {
                write!(f, "{n} correspondences, at least 4 needed")
            }
            NoPoseReason::DegeneratePoints => {
                write!(f, "the 3D points are coincident or collinear")
            }
            NoPoseReason::DegenerateImage => write!(f, "all pixels coincide"),
            NoPoseReason::NoConsensus => write!(f, "no hypothesis has more than 3 inliers"),
            NoPoseReason::BehindCamera => write!(f, "the inliers lie behind the camera"),
        }
    }
}

/// What [`solve_pnp_ransac`] found on valid input: one enum, so a pose cannot come without its
/// inliers nor a failure with a stale pose.
#[derive(Clone, Debug, PartialEq)]
pub enum PnpOutcome {
    Estimate {
        /// Cloud → camera, x_cam = R·x + t.
        transform: Rigid,
        /// Per correspondence: within the threshold (and, in LO mode, in front of the camera).
        inliers: Vec<bool>,
        /// Samples drawn (1 for the direct N = 4 solve).
        iterations: usize,
    },
    NoPose {
        reason: NoPoseReason,
        /// Samples drawn (0 when the input was rejected before sampling).
        iterations: usize,
    },
}

impl PnpOutcome {
    /// The estimated transform, if any.
    pub fn transform(&self) -> Option<&Rigid> {
        match self {
            PnpOutcome::Estimate { transform, .. } => Some(transform),
            PnpOutcome::NoPose { .. } => None,
        }
    }

    /// Number of inliers of the estimate (0 without one).
    pub fn inlier_count(&self) -> usize {
        match self {
            PnpOutcome::Estimate { inliers, .. } => inliers.iter().filter(|&&m| m).count(),
            PnpOutcome::NoPose { .. } => 0,
        }
    }

    pub fn iterations(&self) -> usize {
        match self {
            PnpOutcome::Estimate { iterations, .. } | PnpOutcome::NoPose { iterations, .. } => {
                *iterations
            }
        }
    }
}

fn no_pose(reason: NoPoseReason, iterations: usize) -> PnpOutcome {
    PnpOutcome::NoPose { reason, iterations }
}

/// Robust pose from `points` (fragment frame) and `pixels_row_col` ((row, col) each) with
/// intrinsics `k`. Invalid input (length mismatch, NaN/∞, bad parameters) is an error;
/// geometric failure is [`PnpOutcome::NoPose`] with its reason.
pub fn solve_pnp_ransac(
    points: &[Vector3<f64>],
    pixels_row_col: &[[f64; 2]],
    k: &Intrinsics,
    params: &RansacParams,
) -> Result<PnpOutcome, PnpError> {
    if !(params.threshold_px.is_finite() && params.threshold_px > 0.0) {
        return Err(PnpError::BadParameter {
            name: "threshold_px",
            value: params.threshold_px,
        });
    }
    if !(params.confidence > 0.0 && params.confidence < 1.0) {
        return Err(PnpError::BadParameter {
            name: "confidence",
            value: params.confidence,
        });
    }
    if params.max_iterations == 0 {
        return Err(PnpError::BadParameter {
            name: "max_iterations",
            value: 0.0,
        });
    }
    if points.len() != pixels_row_col.len() {
        return Err(PnpError::LengthMismatch {
            points: points.len(),
            pixels: pixels_row_col.len(),
        });
    }
    let finite = |i: usize| {
        points[i]
            .iter()
            .chain(&pixels_row_col[i])
            .all(|v| v.is_finite())
    };
    if let Some(index) = (0..points.len()).find(|&i| !finite(i)) {
        return Err(PnpError::NonFinite { index });
    }
    let n = points.len();
    if n < 4 {
        return Ok(no_pose(NoPoseReason::TooFewCorrespondences(n), 0));
    }
    if principal_axes(points).is_none() {
        return Ok(no_pose(NoPoseReason::DegeneratePoints, 0));
    }
    let normalised: Vec<Vector2<f64>> = pixels_row_col.iter().map(|&p| k.normalise(p)).collect();
    let spread = normalised
        .iter()
        .map(|p| (p - normalised[0]).norm())
        .fold(0.0, f64::max);
    if spread * k.fx().min(k.fy()) < 1e-9 {
        return Ok(no_pose(NoPoseReason::DegenerateImage, 0));
    }
    let problem = Problem {
        world: points,
        bearings: normalised
            .iter()
            .map(|p| Vector3::new(p.x, p.y, 1.0))
            .collect(),
        normalised,
        fx: k.fx(),
        fy: k.fy(),
        threshold_sq: params.threshold_px * params.threshold_px,
    };
    Ok(match params.mode {
        RansacMode::Reference => reference(&problem, params),
        RansacMode::LoRansac => lo_ransac(&problem, params),
    })
}

struct Problem<'a> {
    world: &'a [Vector3<f64>],
    normalised: Vec<Vector2<f64>>,
    bearings: Vec<Vector3<f64>>,
    fx: f64,
    fy: f64,
    threshold_sq: f64,
}

impl Problem<'_> {
    fn len(&self) -> usize {
        self.world.len()
    }

    /// Inlier test without division: |f·(c_xy − x·c_z)|² ≤ τ²·c_z² equals OpenCV's
    /// |f·c_xy/c_z − f·x|² ≤ τ² for c_z ≠ 0; `in_front` adds cheirality (c_z > 0).
    #[inline]
    fn is_inlier(&self, pose: &Rigid, i: usize, in_front: bool) -> bool {
        let c = pose.rotation * self.world[i] + pose.translation;
        if in_front && c.z <= 0.0 || c.z == 0.0 {
            return false;
        }
        let uv = &self.normalised[i];
        let ex = self.fx * (c.x - uv.x * c.z);
        let ey = self.fy * (c.y - uv.y * c.z);
        ex * ex + ey * ey <= self.threshold_sq * c.z * c.z
    }

    fn inlier_mask(&self, pose: &Rigid, in_front: bool) -> Vec<bool> {
        (0..self.len())
            .map(|i| self.is_inlier(pose, i, in_front))
            .collect()
    }

    /// OpenCV-style squared pixel error (no cheirality), for choosing among P3P solutions.
    fn sq_error(&self, pose: &Rigid, i: usize) -> f64 {
        let c = pose.rotation * self.world[i] + pose.translation;
        let uv = &self.normalised[i];
        let e = (self.fx * (c.x / c.z - uv.x)).powi(2) + (self.fy * (c.y / c.z - uv.y)).powi(2);
        if e.is_nan() {
            f64::INFINITY
        } else {
            e
        }
    }

    /// P3P on the first three indices; the fourth picks the solution (as OpenCV's P3P does).
    fn p3p_with_fourth(&self, s: [usize; 4]) -> Option<Rigid> {
        let world = [self.world[s[0]], self.world[s[1]], self.world[s[2]]];
        let rays = [
            self.bearings[s[0]],
            self.bearings[s[1]],
            self.bearings[s[2]],
        ];
        p3p(&world, &rays)
            .as_slice()
            .iter()
            .map(|pose| (self.sq_error(pose, s[3]), *pose))
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .map(|(_, pose)| pose)
    }

    fn subset(&self, mask: &[bool]) -> (Vec<Vector3<f64>>, Vec<Vector2<f64>>) {
        let idx = (0..self.len()).filter(|&i| mask[i]);
        (
            idx.clone().map(|i| self.world[i]).collect(),
            idx.map(|i| self.normalised[i]).collect(),
        )
    }

    /// Robust LM on the masked correspondences. Cauchy with s = τ/2: an outlier that happens
    /// to fall just inside the threshold τ gets a fifth of an inlier's weight.
    fn refine(&self, pose: &Rigid, mask: &[bool], iterations: usize) -> Rigid {
        let (w, x) = self.subset(mask);
        let loss = Loss::Cauchy {
            scale_px: 0.5 * self.threshold_sq.sqrt(),
        };
        refine_lm(&w, &x, self.fx, self.fy, pose, loss, iterations)
    }
}

/// `K` distinct indices below `n` (n ≥ K).
fn sample<const K: usize>(rng: &mut SplitMix64, n: usize) -> [usize; K] {
    let mut s = [0; K];
    for i in 0..K {
        s[i] = loop {
            let candidate = rng.below(n);
            if !s[..i].contains(&candidate) {
                break candidate;
            }
        };
    }
    s
}

/// OpenCV's `RANSACUpdateNumIters`: samples needed so that with probability `confidence` one
/// of them is outlier-free, for outlier ratio `outlier_ratio` and `sample_size` points; never
/// more than `current`.
fn opencv_update_iterations(
    confidence: f64,
    outlier_ratio: f64,
    sample_size: i32,
    current: usize,
) -> usize {
    let num = (1.0 - confidence.clamp(0.0, 1.0)).max(f64::MIN_POSITIVE);
    let denom = 1.0 - (1.0 - outlier_ratio.clamp(0.0, 1.0)).powi(sample_size);
    if denom < f64::MIN_POSITIVE {
        return 0;
    }
    let (num, denom) = (num.ln(), denom.ln());
    if denom >= 0.0 || -num >= current as f64 * -denom {
        current
    } else {
        (num / denom).round() as usize
    }
}

/// Final guard of both modes: a pose whose inliers are mostly behind the camera explains the
/// pixels only through the projection's sign ambiguity and is never returned.
fn finish(problem: &Problem, pose: Rigid, inliers: Vec<bool>, iterations: usize) -> PnpOutcome {
    let count = inliers.iter().filter(|&&m| m).count();
    let in_front = (0..problem.len())
        .filter(|&i| inliers[i] && pose.apply_vector(&problem.world[i]).z > 0.0)
        .count();
    if in_front < 4 || 2 * in_front < count {
        return no_pose(NoPoseReason::BehindCamera, iterations);
    }
    PnpOutcome::Estimate {
        transform: pose,
        inliers,
        iterations,
    }
}

fn reference(problem: &Problem, params: &RansacParams) -> PnpOutcome {
    let n = problem.len();
    if n == 4 {
        // OpenCV solves four points directly. Its mask marks all four; ours is honest.
        return match problem.p3p_with_fourth([0, 1, 2, 3]) {
            Some(pose) => finish(problem, pose, problem.inlier_mask(&pose, false), 1),
            None => no_pose(NoPoseReason::NoConsensus, 1),
        };
    }
    let mut rng = SplitMix64::new(params.seed);
    let mut budget = params.max_iterations;
    let mut best: Option<(Rigid, usize)> = None;
    let mut iterations = 0;
    while iterations < budget {
        iterations += 1;
        let Some(pose) = problem.p3p_with_fourth(sample::<4>(&mut rng, n)) else {
            continue;
        };
        let count = (0..n)
            .filter(|&i| problem.is_inlier(&pose, i, false))
            .count();
        if count > best.map_or(0, |b| b.1).max(3) {
            best = Some((pose, count));
            budget = opencv_update_iterations(
                params.confidence,
                (n - count) as f64 / n as f64,
                4,
                budget,
            );
        }
    }
    let Some((pose, _)) = best else {
        return no_pose(NoPoseReason::NoConsensus, iterations);
    };
    let mask = problem.inlier_mask(&pose, false);
    let (w, x) = problem.subset(&mask);
    let refit = epnp(&w, &x).unwrap_or(pose);
    finish(problem, refit, mask, iterations)
}

/// SPRT decision threshold A: a good model is rejected with probability ≤ 1/A.
const SPRT_A: f64 = 1000.0;

/// The inlier ratio ε_min below which even the whole budget K of 3-point samples misses the
/// good sample with probability above 1 − confidence: (1 − ε³)^K ≤ 1 − c ⇔
/// ε ≥ ε_min ≈ (−ln(1 − c)/K)^(1/3) (≈ 0.057 for K = 50 000, c = 0.9999).
fn smallest_detectable_ratio(params: &RansacParams) -> f64 {
    (-(1.0 - params.confidence).ln() / params.max_iterations as f64)
        .cbrt()
        .min(1.0)
}

/// Sequential test state: ε = inlier ratio assumed for a good model, δ = for a bad one.
struct Sprt {
    /// max(best inlier ratio so far, ε_min): before a good model is found the test already
    /// assumes the smallest ratio the budget can handle, so bad models are rejected early from
    /// the first sample on (a good model with a lower ratio is still rarely rejected, since its
    /// inliers pull the likelihood ratio down strongly).
    epsilon: f64,
    floor: f64,
    bad_inliers: f64,
    bad_points: f64,
}

impl Sprt {
    fn new(floor: f64) -> Self {
        // Prior for δ: 1 % inliers over 100 pseudo-observations, soon outweighed by the data.
        Sprt {
            epsilon: floor,
            floor,
            bad_inliers: 1.0,
            bad_points: 100.0,
        }
    }

    fn set_best_ratio(&mut self, ratio: f64) {
        self.epsilon = ratio.max(self.floor);
    }

    fn delta(&self) -> f64 {
        (self.bad_inliers / self.bad_points).max(1e-4)
    }

    /// Log-likelihood steps (inlier, outlier) or `None` while ε is not clearly above δ (then
    /// the test cannot tell good from bad and every point is checked).
    fn steps(&self) -> Option<(f64, f64)> {
        let (e, d) = (self.epsilon, self.delta());
        (e > 2.0 * d && e < 1.0).then(|| ((d / e).ln(), ((1.0 - d) / (1.0 - e)).ln()))
    }

    fn observe_bad(&mut self, inliers: usize, points: usize) {
        self.bad_inliers += inliers as f64;
        self.bad_points += points as f64;
    }
}

enum Verdict {
    Rejected,
    Counted(usize),
}

fn lo_ransac(problem: &Problem, params: &RansacParams) -> PnpOutcome {
    let n = problem.len();
    if n == 4 {
        return match problem.p3p_with_fourth([0, 1, 2, 3]) {
            Some(pose) => {
                let pose = problem.refine(&pose, &[true; 4], 20);
                finish(problem, pose, problem.inlier_mask(&pose, true), 1)
            }
            None => no_pose(NoPoseReason::NoConsensus, 1),
        };
    }
    let mut rng = SplitMix64::new(params.seed);
    // Points are tested in one random order, from a random start per hypothesis, so SPRT's
    // prefix is an unbiased sample whatever the input order.
    let mut order: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        order.swap(i, rng.below(i + 1));
    }
    let mut sprt = Sprt::new(smallest_detectable_ratio(params));
    let mut budget = params.max_iterations;
    let mut best: Option<(Rigid, usize)> = None;
    let mut iterations = 0;
    while iterations < budget {
        iterations += 1;
        let s = sample::<3>(&mut rng, n);
        let world = [
            problem.world[s[0]],
            problem.world[s[1]],
            problem.world[s[2]],
        ];
        let rays = [
            problem.bearings[s[0]],
            problem.bearings[s[1]],
            problem.bearings[s[2]],
        ];
        for pose in p3p(&world, &rays).as_slice() {
            let best_count = best.map_or(0, |b| b.1);
            let start = rng.below(n);
            let verdict = evaluate(problem, pose, &order, start, &mut sprt);
            let Verdict::Counted(count) = verdict else {
                continue;
            };
            if count <= best_count.max(3) {
                if sprt.steps().is_none() {
                    sprt.observe_bad(count, n);
                }
                continue;
            }
            let (pose, count) = local_optimisation(problem, *pose, count);
            best = Some((pose, count));
            let ratio = count as f64 / n as f64;
            sprt.set_best_ratio(ratio);
            // A good sample must be all-inlier (ε³) and survive the test (≥ 1 − 1/A).
            let survives = if sprt.steps().is_some() {
                1.0 - 1.0 / SPRT_A
            } else {
                1.0
            };
            let good = ratio.powi(3) * survives;
            budget = budget.min(samples_needed(params.confidence, good));
        }
    }
    let Some((pose, _)) = best else {
        return no_pose(NoPoseReason::NoConsensus, iterations);
    };
    // The refined pose wins even if a boundary point or two leaves the inlier set: it is the
    // robust fit to the consensus set, the sample-based pose is not.
    let refined = problem.refine(&pose, &problem.inlier_mask(&pose, true), 20);
    finish(
        problem,
        refined,
        problem.inlier_mask(&refined, true),
        iterations,
    )
}

/// Samples needed to draw a good one with probability `confidence` when each is good with
/// probability `good`.
fn samples_needed(confidence: f64, good: f64) -> usize {
    if good >= 1.0 {
        return 1;
    }
    let k = (1.0 - confidence).ln() / (1.0 - good).ln();
    if k.is_finite() {
        k.ceil().max(1.0) as usize
    } else {
        usize::MAX
    }
}

/// Counts the inliers of `pose` (with cheirality), or rejects it early by SPRT.
fn evaluate(
    problem: &Problem,
    pose: &Rigid,
    order: &[usize],
    start: usize,
    sprt: &mut Sprt,
) -> Verdict {
    let steps = sprt.steps();
    let threshold = SPRT_A.ln();
    let mut log_ratio = 0.0;
    let mut inliers = 0;
    for (checked, &i) in order[start..].iter().chain(&order[..start]).enumerate() {
        let inlier = problem.is_inlier(pose, i, true);
        inliers += inlier as usize;
        if let Some((step_in, step_out)) = steps {
            log_ratio += if inlier { step_in } else { step_out };
            if log_ratio > threshold {
                sprt.observe_bad(inliers, checked + 1);
                return Verdict::Rejected;
            }
        }
    }
    Verdict::Counted(inliers)
}

/// Robust LM on the inliers, repeated while the inlier set grows. A re-fit that keeps the
/// count is still taken (it fits the same consensus better than the minimal sample did).
fn local_optimisation(problem: &Problem, pose: Rigid, count: usize) -> (Rigid, usize) {
    let (mut best, mut best_count) = (pose, count);
    for _ in 0..4 {
        let mask = problem.inlier_mask(&best, true);
        let candidate = problem.refine(&best, &mask, 10);
        let c = problem
            .inlier_mask(&candidate, true)
            .iter()
            .filter(|&&m| m)
            .count();
        if c < best_count {
            break;
        }
        let grew = c > best_count;
        best = candidate;
        best_count = c;
        if !grew {
            break;
        }
    }
    (best, best_count)
}
