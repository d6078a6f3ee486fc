//! Whether a registration can be trusted, from what registration itself sees (no ground truth):
//! docs/verdict.md.
//!
//! [`VerdictFeatures::measure`] takes a registration's own outputs (the correspondences, their
//! pixels in the frame of the image as given, the PnP outcome and the coarse patch pairs) to seven
//! numbers; a [`VerdictRule`] turns them into a `confidence` in [0, 1] and `trusted = confidence
//! ≥ threshold`, with the reason of a distrust in words. The rule is floors (hard minimums on the
//! inlier count, the inliers' spread over the image and in 3D, each with its own reason) and a
//! logistic regression on standardised features; [`fit`] fits it on evaluated pairs of scenes the
//! weights never saw (`matr calibrate`), and it travels in the weights' `matr_config`.
//!
//! Conventions: pixels (row, col) in the image as given (where PnP ran), metres in 3D; every
//! feature is 0 without a pose; everything is deterministic (no sampling, sums in input order).

use crate::geometry::{covariance_eigenvalues, Intrinsics};
use crate::model::input::Prepared;
use crate::model::matching::CoarsePair;
use crate::model::network::Correspondence;
use crate::model::patches::ImagePatches;
use crate::model::preset::Preset;
use crate::pnp::{sq_error_in_front, PnpOutcome};
use nalgebra::{DMatrix, DVector, Vector3};

/// Number of features the logistic part reads.
pub const NUM_FEATURES: usize = 7;

/// What registration sees of its own result; all 0 without a pose.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VerdictFeatures {
    /// PnP-RANSAC inliers.
    pub inliers: f64,
    /// Inliers over correspondences.
    pub inlier_fraction: f64,
    /// Area of the inlier pixels' convex hull over the image's area.
    pub hull_fraction: f64,
    /// √(second largest eigenvalue) of the inlier points' covariance, metres: 0 when they lie on
    /// a line (PnP's degenerate case; a plane is fine).
    pub spread_3d_m: f64,
    /// Mean fine matching score (cosine of the features) of the inliers.
    pub score: f64,
    /// Root mean square reprojection residual of the inliers, pixels.
    pub residual_px: f64,
    /// Fraction of the coarse patch pairs whose point node projects under the pose within one
    /// block of its image patch.
    pub coarse_agreement: f64,
}

impl VerdictFeatures {
    /// The features of a registration: `correspondences` as the network gave them, `pixels` their
    /// (row, col) in the image as given (intrinsics `k`), `outcome` PnP's there; `coarse` the
    /// patch pairs, judged at the network's input size (`prepared`, `preset`).
    pub fn measure(
        preset: &Preset,
        prepared: &Prepared,
        k: &Intrinsics,
        correspondences: &[Correspondence],
        pixels: &[[f64; 2]],
        coarse: &[CoarsePair],
        outcome: &PnpOutcome,
    ) -> VerdictFeatures {
        let PnpOutcome::Estimate {
            transform, inliers, ..
        } = outcome
        else {
            return VerdictFeatures::default();
        };
        let chosen: Vec<usize> = (0..inliers.len()).filter(|&i| inliers[i]).collect();
        let n = chosen.len();
        if n == 0 {
            return VerdictFeatures::default();
        }
        let (w, h) = given_size(preset, prepared);
        let hull_pixels: Vec<[f64; 2]> = chosen.iter().map(|&i| pixels[i]).collect();
        let points: Vec<Vector3<f64>> = chosen
            .iter()
            .map(|&i| Vector3::from(correspondences[i].cloud_point.map(f64::from)))
            .collect();
        let residual2: f64 = chosen
            .iter()
            .zip(&points)
            .map(|(&i, p)| sq_error_in_front(transform, p, &k.normalise(pixels[i]), k.fx(), k.fy()))
            .sum();
        let score: f64 = chosen
            .iter()
            .map(|&i| correspondences[i].score as f64)
            .sum();
        VerdictFeatures {
            inliers: n as f64,
            inlier_fraction: n as f64 / correspondences.len().max(1) as f64,
            hull_fraction: hull_area(&hull_pixels) / (w as f64 * h as f64),
            spread_3d_m: second_spread(&points),
            score: score / n as f64,
            residual_px: (residual2 / n as f64).sqrt(),
            coarse_agreement: coarse_agreement(preset, prepared, transform, coarse),
        }
    }

    /// The features as the logistic part reads them: the inlier count as ln(1 + n) (its effect
    /// saturates), the others as they are.
    pub fn vector(&self) -> [f64; NUM_FEATURES] {
        [
            self.inliers.ln_1p(),
            self.inlier_fraction,
            self.hull_fraction,
            self.spread_3d_m,
            self.score,
            self.residual_px,
            self.coarse_agreement,
        ]
    }
}

/// The image as given: its size before any resize, else the preset's.
fn given_size(preset: &Preset, prepared: &Prepared) -> (u32, u32) {
    prepared.image.resized.map_or(
        (preset.image.width as u32, preset.image.height as u32),
        |(from, _)| from,
    )
}

/// Area of the convex hull of `pixels` (Andrew's monotone chain, then the shoelace formula);
/// 0 for fewer than three or collinear points.
pub fn hull_area(pixels: &[[f64; 2]]) -> f64 {
    let mut p: Vec<[f64; 2]> = pixels.to_vec();
    p.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    p.dedup();
    if p.len() < 3 {
        return 0.0;
    }
    let cross = |o: [f64; 2], a: [f64; 2], b: [f64; 2]| {
        (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
    };
    let mut hull: Vec<[f64; 2]> = Vec::with_capacity(2 * p.len());
    for pass in 0..2 {
        let start = hull.len();
        let sweep: Box<dyn Iterator<Item = &[f64; 2]>> = if pass == 0 {
            Box::new(p.iter())
        } else {
            Box::new(p.iter().rev())
        };
        for &q in sweep {
            while hull.len() >= start + 2
                && cross(hull[hull.len() - 2], hull[hull.len() - 1], q) <= 0.0
            {
                hull.pop();
            }
            hull.push(q);
        }
        hull.pop(); // the last point starts the other chain
    }
    let twice: f64 = (0..hull.len())
        .map(|i| {
            let (a, b) = (hull[i], hull[(i + 1) % hull.len()]);
            a[0] * b[1] - a[1] * b[0]
        })
        .sum();
    twice.abs() / 2.0
}

/// √ of the second largest covariance eigenvalue: the points' extent across their main line.
fn second_spread(points: &[Vector3<f64>]) -> f64 {
    covariance_eigenvalues(points)[1].sqrt()
}

/// The fraction of coarse pairs whose point node (a level-3 point) projects under `pose`, at the
/// network's input size, into its image patch grown by one block on every side (a node stands for
/// a patch of points around it, so its centre may project a little beside the patch). 0 without
/// pairs.
fn coarse_agreement(
    preset: &Preset,
    prepared: &Prepared,
    pose: &crate::geometry::Rigid,
    coarse: &[CoarsePair],
) -> f64 {
    let (Ok(patches), Ok(k), Some(nodes)) = (
        ImagePatches::for_preset(preset),
        prepared.input_intrinsics(),
        prepared.graph.points.last(),
    ) else {
        return 0.0;
    };
    if coarse.is_empty() {
        return 0.0;
    }
    let agree = coarse
        .iter()
        .filter(|c| {
            let (Some((level, local)), Some(p)) = (
                patches.locate(c.image_node as usize),
                nodes.get(c.point_node as usize),
            ) else {
                return false;
            };
            let l = &patches.levels[level];
            let (i, j) = ((local / l.grid[1]) as f64, (local % l.grid[1]) as f64);
            let (bh, bw) = (l.block[0] as f64, l.block[1] as f64);
            let c = pose.apply(&p.map(f64::from));
            if c[2] <= 0.0 {
                return false;
            }
            let [row, col] = k.project(&c);
            (i * bh - bh..(i + 2.0) * bh).contains(&row)
                && (j * bw - bw..(j + 2.0) * bw).contains(&col)
        })
        .count();
    agree as f64 / coarse.len() as f64
}

/// The floors and the logistic regression; serialised into `matr_config` (`"verdict"`).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VerdictRule {
    /// `"default"` or `"fitted"`.
    pub source: String,
    /// Below any floor a pose is not trusted (confidence 0), for the floor's reason.
    pub min_inliers: f64,
    pub min_hull_fraction: f64,
    pub min_spread_3d_m: f64,
    /// Logistic part over [`VerdictFeatures::vector`]: confidence = σ(bias + Σ wᵢ (xᵢ − μᵢ)/sᵢ).
    pub mean: [f64; NUM_FEATURES],
    pub scale: [f64; NUM_FEATURES],
    pub weights: [f64; NUM_FEATURES],
    pub bias: f64,
    /// trusted = confidence ≥ threshold.
    pub threshold: f64,
    /// The figures of the fit, absent in the default rule.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fit: Option<FitReport>,
}

/// How a rule was fitted, and what it gives on the pairs it was fitted on.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FitReport {
    /// Pairs fitted on (unseen scenes only), and how many of them truly registered.
    pub pairs: usize,
    pub registered: usize,
    pub scenes: Vec<String>,
    /// The precision the threshold was chosen for.
    pub target_precision: f64,
    /// On the fitted pairs: trusted pairs, precision and recall of the verdict.
    pub trusted: usize,
    pub precision: f64,
    pub recall: f64,
}

/// A rule's judgement of one registration.
#[derive(Clone, Debug, PartialEq)]
pub struct Verdict {
    pub trusted: bool,
    pub confidence: f64,
    /// Why not trusted, in words; `None` when trusted.
    pub reason: Option<String>,
}

impl Verdict {
    /// One line: `trusted (confidence 0.93)` or `NOT trusted (confidence 0.12): <reason>`.
    pub fn headline(&self) -> String {
        match &self.reason {
            None => format!("trusted (confidence {:.2})", self.confidence),
            Some(reason) => format!("NOT trusted (confidence {:.2}): {reason}", self.confidence),
        }
    }
}

/// What each feature's shortfall means, in [`VerdictFeatures::vector`] order.
const SHORTFALL: [&str; NUM_FEATURES] = [
    "too few inliers",
    "too small a fraction of the correspondences are inliers",
    "the inliers lie in one corner of the image",
    "degenerate geometry: the inlier points lie close to a line",
    "weak matching scores",
    "large reprojection residuals",
    "the pose disagrees with the coarse patch matches",
];

fn sigmoid(z: f64) -> f64 {
    1.0 / (1.0 + (-z).exp())
}

impl Default for VerdictRule {
    /// The rule of weights without a calibration (docs/verdict.md): floors of 30 inliers, a hull
    /// of 30 % of the image and 5 cm across the main line, then a logistic part on the inlier
    /// count and fraction alone, centred on 60 inliers and 30 %; trusted at 0.5. Conservative:
    /// the hull is what told near misses (RMSE 0.1–0.2 m with 100–230 inliers, hulls under 30 %)
    /// from registrations in the one measurement behind it (docs/verdict.md).
    fn default() -> Self {
        let mut mean = [0.0; NUM_FEATURES];
        let mut scale = [1.0; NUM_FEATURES];
        let mut weights = [0.0; NUM_FEATURES];
        for (i, (m, s)) in [(60f64.ln_1p(), 0.35), (0.3, 0.1)].into_iter().enumerate() {
            (mean[i], scale[i], weights[i]) = (m, s, 1.0);
        }
        VerdictRule {
            source: "default".into(),
            min_inliers: 30.0,
            min_hull_fraction: 0.3,
            min_spread_3d_m: 0.05,
            mean,
            scale,
            weights,
            bias: 0.0,
            threshold: 0.5,
            fit: None,
        }
    }
}

impl VerdictRule {
    /// The floors' verdict: the first floor `f` falls below, in words.
    fn floor_reason(&self, f: &VerdictFeatures) -> Option<String> {
        if f.inliers < self.min_inliers {
            return Some(format!(
                "too few inliers ({} < {})",
                f.inliers, self.min_inliers
            ));
        }
        if f.hull_fraction < self.min_hull_fraction {
            return Some(format!(
                "the inliers lie in one corner of the image (their hull covers {:.1} % of it, \
                 < {:.1} %)",
                100.0 * f.hull_fraction,
                100.0 * self.min_hull_fraction
            ));
        }
        if f.spread_3d_m < self.min_spread_3d_m {
            return Some(format!(
                "degenerate geometry: the inlier points lie close to a line ({:.3} m across it, \
                 < {:.3} m)",
                f.spread_3d_m, self.min_spread_3d_m
            ));
        }
        None
    }

    /// The logistic part's z and each feature's share of it.
    fn terms(&self, f: &VerdictFeatures) -> (f64, [f64; NUM_FEATURES]) {
        let x = f.vector();
        let terms: [f64; NUM_FEATURES] =
            std::array::from_fn(|i| self.weights[i] * (x[i] - self.mean[i]) / self.scale[i]);
        (self.bias + terms.iter().sum::<f64>(), terms)
    }

    /// The confidence of a registration with features `f`, 0 when a floor fails.
    pub fn confidence(&self, f: &VerdictFeatures) -> f64 {
        if self.floor_reason(f).is_some() {
            return 0.0;
        }
        sigmoid(self.terms(f).0)
    }

    /// The verdict on a registration with features `f`; `has_pose` false gives "no pose".
    pub fn judge(&self, f: &VerdictFeatures, has_pose: bool) -> Verdict {
        let untrusted = |reason: String, confidence| Verdict {
            trusted: false,
            confidence,
            reason: Some(reason),
        };
        if !has_pose {
            return untrusted("PnP-RANSAC found no pose".into(), 0.0);
        }
        if let Some(reason) = self.floor_reason(f) {
            return untrusted(reason, 0.0);
        }
        let (z, terms) = self.terms(f);
        let confidence = sigmoid(z);
        if confidence >= self.threshold {
            return Verdict {
                trusted: true,
                confidence,
                reason: None,
            };
        }
        // The feature that pulls the confidence down the most says why.
        let worst = (0..NUM_FEATURES)
            .min_by(|&a, &b| terms[a].total_cmp(&terms[b]))
            .unwrap_or(0);
        untrusted(
            format!(
                "{} (below the threshold {:.2})",
                SHORTFALL[worst], self.threshold
            ),
            confidence,
        )
    }
}

/// One evaluated pair as [`fit`] takes it.
#[derive(Clone, Debug, PartialEq)]
pub struct Labelled {
    pub scene: String,
    pub features: VerdictFeatures,
    /// The ground truth: RMSE < 0.1 m.
    pub registered: bool,
}

/// The precision and recall of trusting `trusted` pairs against `registered`: (trusted count,
/// precision, recall), a rate without a denominator `None`.
pub fn precision_recall(
    pairs: impl IntoIterator<Item = (bool, bool)>,
) -> (usize, usize, Option<f64>, Option<f64>) {
    let (mut trusted, mut registered, mut both) = (0, 0, 0);
    for (t, r) in pairs {
        trusted += t as usize;
        registered += r as usize;
        both += (t && r) as usize;
    }
    let rate = |num: usize, den: usize| (den > 0).then(|| num as f64 / den as f64);
    (
        trusted,
        registered,
        rate(both, trusted),
        rate(both, registered),
    )
}

/// Why a fit failed.
#[derive(Clone, Debug, PartialEq)]
pub enum FitError {
    NoPairs,
    /// No registered pair, or none distinguishable at the target precision.
    Unreachable {
        pairs: usize,
        registered: usize,
        target: f64,
    },
}

impl std::fmt::Display for FitError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            FitError::NoPairs => write!(f, "no pairs to fit on"),
            FitError::Unreachable {
                pairs,
                registered,
                target,
            } => write!(
                f,
                "no threshold trusts any pair at {:.0} % precision ({registered} of {pairs} pairs \
                 registered): these weights cannot be calibrated on these pairs",
                100.0 * target
            ),
        }
    }
}

impl std::error::Error for FitError {}

/// L2 penalty of the logistic fit, on the standardised weights (not the bias): keeps the fit
/// finite when the classes separate, as they do on a few hundred pairs.
const RIDGE: f64 = 0.1;
const NEWTON_STEPS: usize = 50;

/// Fits a rule on `pairs`: the default rule's floors halved (sanity floors: a fitted rule is
/// allowed to trust smaller, tighter registrations, but never one below them), a ridge logistic
/// regression by Newton's method on the pairs above the floors, and the threshold that keeps
/// the most registered pairs at a precision ≥ `target_precision` on the fitted pairs (the highest
/// such threshold on ties), placed halfway to the next lower confidence.
pub fn fit(pairs: &[Labelled], target_precision: f64) -> Result<VerdictRule, FitError> {
    if pairs.is_empty() {
        return Err(FitError::NoPairs);
    }
    let registered = pairs.iter().filter(|p| p.registered).count();
    let unreachable = FitError::Unreachable {
        pairs: pairs.len(),
        registered,
        target: target_precision,
    };
    let base = VerdictRule::default();
    let mut rule = VerdictRule {
        source: "fitted".into(),
        min_inliers: (base.min_inliers / 2.0).floor(),
        min_hull_fraction: base.min_hull_fraction / 2.0,
        min_spread_3d_m: base.min_spread_3d_m / 2.0,
        ..base
    };
    let above: Vec<&Labelled> = pairs
        .iter()
        .filter(|p| rule.floor_reason(&p.features).is_none())
        .collect();
    if !above.iter().any(|p| p.registered) {
        return Err(unreachable);
    }
    let x: Vec<[f64; NUM_FEATURES]> = above.iter().map(|p| p.features.vector()).collect();
    let n = x.len() as f64;
    for i in 0..NUM_FEATURES {
        let mean = x.iter().map(|v| v[i]).sum::<f64>() / n;
        let var = x.iter().map(|v| (v[i] - mean).powi(2)).sum::<f64>() / n;
        rule.mean[i] = mean;
        rule.scale[i] = if var.sqrt() > 1e-9 { var.sqrt() } else { 1.0 };
    }
    let beta = logistic_newton(
        &x.iter()
            .map(|v| std::array::from_fn(|i| (v[i] - rule.mean[i]) / rule.scale[i]))
            .collect::<Vec<[f64; NUM_FEATURES]>>(),
        &above.iter().map(|p| p.registered).collect::<Vec<_>>(),
    );
    rule.bias = beta[0];
    rule.weights = std::array::from_fn(|i| beta[i + 1]);

    // The threshold: every distinct confidence of a registered pair is a candidate.
    let scored: Vec<(f64, bool)> = pairs
        .iter()
        .map(|p| (rule.confidence(&p.features), p.registered))
        .collect();
    let mut best: Option<(usize, f64)> = None;
    for &(t, _) in scored.iter().filter(|s| s.1 && s.0 > 0.0) {
        let (_, _, precision, _) = precision_recall(scored.iter().map(|&(c, r)| (c >= t, r)));
        let hits = scored.iter().filter(|&&(c, r)| r && c >= t).count();
        if precision.is_some_and(|p| p >= target_precision)
            && best.is_none_or(|(h, bt)| hits > h || (hits == h && t > bt))
        {
            best = Some((hits, t));
        }
    }
    let Some((_, lowest_kept)) = best else {
        return Err(unreachable);
    };
    // Halfway down to the next confidence: the same pairs are trusted, but none sits on the
    // threshold, where the last bits of a rule read back from JSON could flip it.
    let below = scored
        .iter()
        .map(|s| s.0)
        .filter(|&c| c < lowest_kept)
        .fold(0.0, f64::max);
    let threshold = (lowest_kept + below) / 2.0;
    rule.threshold = threshold;
    let (trusted, _, precision, recall) =
        precision_recall(scored.iter().map(|&(c, r)| (c >= threshold, r)));
    let mut scenes: Vec<String> = pairs.iter().map(|p| p.scene.clone()).collect();
    scenes.sort();
    scenes.dedup();
    rule.fit = Some(FitReport {
        pairs: pairs.len(),
        registered,
        scenes,
        target_precision,
        trusted,
        precision: precision.unwrap_or(0.0),
        recall: recall.unwrap_or(0.0),
    });
    Ok(rule)
}

/// Ridge logistic regression by Newton's method: [bias, w…] for standardised rows `x`.
fn logistic_newton(x: &[[f64; NUM_FEATURES]], y: &[bool]) -> [f64; NUM_FEATURES + 1] {
    const D: usize = NUM_FEATURES + 1;
    let mut beta = DVector::<f64>::zeros(D);
    let row = |v: &[f64; NUM_FEATURES]| {
        DVector::from_iterator(D, std::iter::once(1.0).chain(v.iter().copied()))
    };
    for _ in 0..NEWTON_STEPS {
        let mut grad = DVector::<f64>::zeros(D);
        let mut hess = DMatrix::<f64>::zeros(D, D);
        for (v, &label) in x.iter().zip(y) {
            let r = row(v);
            let p = sigmoid(r.dot(&beta));
            grad += &r * (p - label as u8 as f64);
            hess += &r * r.transpose() * (p * (1.0 - p)).max(1e-12);
        }
        for i in 1..D {
            grad[i] += RIDGE * beta[i];
            hess[(i, i)] += RIDGE;
        }
        let Some(step) = hess.lu().solve(&grad) else {
            break;
        };
        beta -= &step;
        if step.norm() < 1e-10 {
            break;
        }
    }
    std::array::from_fn(|i| beta[i])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hull_area_of_a_square_with_inner_points() {
        let sq = [
            [0.0, 0.0],
            [0.0, 10.0],
            [10.0, 10.0],
            [10.0, 0.0],
            [5.0, 5.0],
            [2.0, 3.0],
            [0.0, 5.0],
        ];
        assert!((hull_area(&sq) - 100.0).abs() < 1e-12);
        assert_eq!(hull_area(&[[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]]), 0.0);
        assert_eq!(hull_area(&[[1.0, 1.0]; 5]), 0.0);
        let tri = [[0.0, 0.0], [4.0, 0.0], [0.0, 3.0]];
        assert!((hull_area(&tri) - 6.0).abs() < 1e-12);
    }

    #[test]
    fn eigenvalues_tell_a_line_from_a_plane() {
        let line: Vec<Vector3<f64>> = (0..10)
            .map(|i| Vector3::new(i as f64 * 0.1, 2.0 * i as f64 * 0.1, 0.0))
            .collect();
        let e = covariance_eigenvalues(&line);
        assert!(e[0] > 0.01 && e[1] < 1e-20, "{e:?}");
        let plane: Vec<Vector3<f64>> = (0..100)
            .map(|i| Vector3::new((i % 10) as f64 * 0.1, (i / 10) as f64 * 0.1, 1.0))
            .collect();
        let e = covariance_eigenvalues(&plane);
        assert!(e[1] > 0.05 && e[2] < 1e-20, "{e:?}");
    }

    fn good() -> VerdictFeatures {
        VerdictFeatures {
            inliers: 400.0,
            inlier_fraction: 0.6,
            hull_fraction: 0.5,
            spread_3d_m: 0.8,
            score: 0.9,
            residual_px: 2.0,
            coarse_agreement: 0.7,
        }
    }

    #[test]
    fn the_default_rule_trusts_spread_inliers_and_says_why_not() {
        let rule = VerdictRule::default();
        let v = rule.judge(&good(), true);
        assert!(
            v.trusted && v.reason.is_none() && v.confidence > 0.9,
            "{v:?}"
        );
        let corner = VerdictFeatures {
            hull_fraction: 0.01,
            ..good()
        };
        let v = rule.judge(&corner, true);
        assert!(!v.trusted && v.confidence == 0.0);
        assert!(v.reason.unwrap().contains("one corner"));
        let few = VerdictFeatures {
            inliers: 12.0,
            ..good()
        };
        assert!(rule
            .judge(&few, true)
            .reason
            .unwrap()
            .contains("too few inliers"));
        let line = VerdictFeatures {
            spread_3d_m: 0.001,
            ..good()
        };
        assert!(rule
            .judge(&line, true)
            .reason
            .unwrap()
            .contains("degenerate geometry"));
        let v = rule.judge(&VerdictFeatures::default(), false);
        assert!(!v.trusted && v.reason.unwrap().contains("no pose"));
        // Above the floors, the logistic part decides and names its weakest feature.
        let weak = VerdictFeatures {
            inliers: 35.0,
            inlier_fraction: 0.05,
            ..good()
        };
        let v = rule.judge(&weak, true);
        assert!(
            !v.trusted && v.confidence > 0.0 && v.confidence < 0.5,
            "{v:?}"
        );
        assert!(v.reason.unwrap().contains("fraction"), "");
    }

    /// Pairs whose registration follows the inlier count and hull, with a few noisy ones.
    fn synthetic(n: usize, seed: u64) -> Vec<Labelled> {
        let mut rng = crate::rng::SplitMix64::new(seed);
        (0..n)
            .map(|i| {
                let inliers = 10.0 + 400.0 * rng.next_f64();
                let hull = rng.next_f64() * 0.6;
                let f = VerdictFeatures {
                    inliers,
                    inlier_fraction: inliers / 600.0,
                    hull_fraction: hull,
                    spread_3d_m: 0.5,
                    score: 0.8 + 0.1 * rng.next_f64(),
                    residual_px: 3.0,
                    coarse_agreement: rng.next_f64(),
                };
                let truth = inliers > 150.0 && hull > 0.15;
                Labelled {
                    scene: format!("s{}", i % 3),
                    features: f,
                    registered: if i % 37 == 0 { !truth } else { truth },
                }
            })
            .collect()
    }

    #[test]
    fn a_fit_keeps_its_precision_target_and_is_deterministic() {
        let pairs = synthetic(400, 1);
        let rule = fit(&pairs, 0.95).unwrap();
        let report = rule.fit.clone().unwrap();
        assert_eq!((report.pairs, report.scenes.len()), (400, 3));
        assert!(report.precision >= 0.95, "{report:?}");
        // The law is an AND of two thresholds, which one linear boundary only approximates.
        assert!(report.recall > 0.6, "{report:?}");
        // Its own figures are what judging the pairs gives.
        let (trusted, _, precision, recall) = precision_recall(
            pairs
                .iter()
                .map(|p| (rule.judge(&p.features, true).trusted, p.registered)),
        );
        assert_eq!(
            (trusted, precision, recall),
            (report.trusted, Some(report.precision), Some(report.recall))
        );
        assert_eq!(fit(&pairs, 0.95).unwrap(), rule);
        // On other pairs of the same law it still holds roughly.
        let other = synthetic(400, 2);
        let (_, _, precision, _) = precision_recall(
            other
                .iter()
                .map(|p| (rule.judge(&p.features, true).trusted, p.registered)),
        );
        assert!(precision.unwrap() > 0.9);
        // A stricter target trusts fewer.
        let strict = fit(&pairs, 1.0).unwrap();
        assert!(strict.fit.unwrap().trusted <= report.trusted);
        // Nothing registered: nothing to fit.
        let none: Vec<Labelled> = pairs
            .iter()
            .map(|p| Labelled {
                registered: false,
                ..p.clone()
            })
            .collect();
        assert!(matches!(
            fit(&none, 0.95),
            Err(FitError::Unreachable { .. })
        ));
        assert_eq!(fit(&[], 0.95), Err(FitError::NoPairs));
    }

    #[test]
    fn rules_round_trip_through_json() {
        // serde_json may read a float back one ulp off; the rule must judge every pair the same.
        let pairs = synthetic(100, 3);
        let rule = fit(&pairs, 0.95).unwrap();
        let text = serde_json::to_string(&rule).unwrap();
        let back: VerdictRule = serde_json::from_str(&text).unwrap();
        for p in &pairs {
            let (a, b) = (rule.judge(&p.features, true), back.judge(&p.features, true));
            assert_eq!(a.trusted, b.trusted);
            assert!((a.confidence - b.confidence).abs() < 1e-12);
        }
        let counts = |r: &VerdictRule| r.fit.as_ref().map(|f| (f.pairs, f.registered, f.trusted));
        assert_eq!(counts(&back), counts(&rule));
    }
}
