//! The paper's registration metrics (docs/method/11-evaluation.md §11.1) as small pure functions,
//! and their aggregation per scene and over scenes.
//!
//! Conventions: transforms are cloud → camera ([`Rigid`], f64); distances in metres, angles in
//! degrees; a pixel without depth has the back-projected point (0, 0, 0) (its z is 0, every valid
//! one has z > 0). Statistics that have no sample (RRE / RTE of a scene without a registered pair)
//! are `None`, never NaN.

use crate::geometry::Rigid;
use crate::model::matching::CoarsePair;
use crate::model::network::Correspondence;
use crate::model::patches::PatchOverlap;
use std::collections::{BTreeMap, HashSet};

/// A correspondence is an inlier when its two 3D points are closer than this (metres).
pub const INLIER_DISTANCE: f64 = 0.05;
/// A pair counts for FMR when its inlier ratio is at least this (≥, as the reference code).
pub const FMR_INLIER_RATIO: f64 = 0.1;
/// A pair is registered when the RMSE of its estimated pose is below this (metres).
pub const RR_RMSE: f64 = 0.1;
/// The PIR thresholds of the patch matching recalls PMR>0, PMR≥0.1, PMR≥0.3, PMR≥0.5.
pub const PMR_THRESHOLDS: [f64; 3] = [0.1, 0.3, 0.5];

/// PIR: the fraction of predicted patch pairs that are ground-truth pairs, i.e. listed in
/// `overlaps` with both overlap ratios > 0 (the reference's offline script, not the 0.3 of the
/// paper). 0 without predicted pairs.
pub fn patch_inlier_ratio(predicted: &[CoarsePair], overlaps: &[PatchOverlap]) -> f64 {
    if predicted.is_empty() {
        return 0.0;
    }
    let truth: HashSet<(u32, u32)> = overlaps
        .iter()
        .filter(|o| o.ratio_image > 0.0 && o.ratio_points > 0.0)
        .map(|o| (o.image_node, o.point_node))
        .collect();
    let hits = predicted
        .iter()
        .filter(|p| truth.contains(&(p.image_node, p.point_node)))
        .count();
    hits as f64 / predicted.len() as f64
}

/// Whether a correspondence is an inlier under the ground truth `cloud_to_camera`: the pixel has
/// depth and its back-projected point lies within [`INLIER_DISTANCE`] of the moved cloud point.
pub fn is_inlier(c: &Correspondence, cloud_to_camera: &Rigid) -> bool {
    if !c.pixel_point[2].is_finite() || c.pixel_point[2] <= 0.0 {
        return false;
    }
    let q = cloud_to_camera.apply(&c.cloud_point.map(f64::from));
    let d2: f64 = (0..3)
        .map(|a| (q[a] - c.pixel_point[a] as f64).powi(2))
        .sum();
    d2.sqrt() < INLIER_DISTANCE
}

/// IR: the fraction of correspondences that are inliers ([`is_inlier`]); depth-less pixels count
/// as outliers; 0 without correspondences.
pub fn inlier_ratio(correspondences: &[Correspondence], cloud_to_camera: &Rigid) -> f64 {
    if correspondences.is_empty() {
        return 0.0;
    }
    let inliers = correspondences
        .iter()
        .filter(|c| is_inlier(c, cloud_to_camera))
        .count();
    inliers as f64 / correspondences.len() as f64
}

/// sqrt(mean ‖T·p − T̂·p‖²) over `points` (the level-0 input cloud); 0 for an empty cloud.
pub fn rmse(points: &[[f32; 3]], truth: &Rigid, estimate: &Rigid) -> f64 {
    if points.is_empty() {
        return 0.0;
    }
    let sum: f64 = points
        .iter()
        .map(|p| {
            let p = p.map(f64::from);
            let (a, b) = (truth.apply(&p), estimate.apply(&p));
            (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>()
        })
        .sum();
    (sum / points.len() as f64).sqrt()
}

/// RRE: arccos(clip((tr(R̂ᵀR) − 1)/2, −1, 1)), degrees.
pub fn rotation_error_deg(truth: &Rigid, estimate: &Rigid) -> f64 {
    let trace = (estimate.rotation.transpose() * truth.rotation).trace();
    ((trace - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees()
}

/// RTE: ‖t − t̂‖, metres.
pub fn translation_error(truth: &Rigid, estimate: &Rigid) -> f64 {
    (truth.translation - estimate.translation).norm()
}

/// The metrics of one pair.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct PairMetrics {
    pub pir: f64,
    pub inlier_ratio: f64,
    /// RMSE of the estimated pose; `None` without one.
    pub rmse: Option<f64>,
    /// RMSE < [`RR_RMSE`] (false without a pose, hence with fewer than 4 correspondences).
    pub registered: bool,
    /// RRE (degrees) and RTE (metres) of the estimated pose, `None` without one. The summaries
    /// average them over registered pairs only.
    pub rre: Option<f64>,
    pub rte: Option<f64>,
}

impl PairMetrics {
    /// The metrics from PIR, IR, the cloud the RMSE is taken over, the ground truth and the
    /// estimated pose (if any).
    pub fn new(
        pir: f64,
        inlier_ratio: f64,
        cloud: &[[f32; 3]],
        truth: &Rigid,
        estimate: Option<&Rigid>,
    ) -> Self {
        let rmse = estimate.map(|e| rmse(cloud, truth, e));
        PairMetrics {
            pir,
            inlier_ratio,
            rmse,
            registered: rmse.is_some_and(|r| r < RR_RMSE),
            rre: estimate.map(|e| rotation_error_deg(truth, e)),
            rte: estimate.map(|e| translation_error(truth, e)),
        }
    }

    /// FMR of this pair: IR ≥ [`FMR_INLIER_RATIO`].
    pub fn feature_matched(&self) -> bool {
        self.inlier_ratio >= FMR_INLIER_RATIO
    }
}

fn mean(values: &[f64]) -> Option<f64> {
    (!values.is_empty()).then(|| values.iter().sum::<f64>() / values.len() as f64)
}

/// The median (the mean of the two middle values for an even count, as NumPy's); `None` when
/// empty.
pub fn median(values: &[f64]) -> Option<f64> {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    match n {
        0 => None,
        _ if n % 2 == 1 => Some(v[n / 2]),
        _ => Some((v[n / 2 - 1] + v[n / 2]) / 2.0),
    }
}

/// The figures of a set of pairs (a scene), or their mean over scenes. Rates are fractions in
/// [0, 1].
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Figures {
    pub pairs: usize,
    pub registered: usize,
    pub pir: f64,
    /// PMR>0, PMR≥0.1, PMR≥0.3, PMR≥0.5: fractions of pairs whose PIR passes.
    #[serde(rename = "pmr>0")]
    pub pmr_0: f64,
    #[serde(rename = "pmr>=0.1")]
    pub pmr_01: f64,
    #[serde(rename = "pmr>=0.3")]
    pub pmr_03: f64,
    #[serde(rename = "pmr>=0.5")]
    pub pmr_05: f64,
    pub ir: f64,
    pub fmr: f64,
    pub rr: f64,
    /// Over registered pairs; `None` without any.
    pub rre_mean: Option<f64>,
    pub rre_median: Option<f64>,
    pub rte_mean: Option<f64>,
    pub rte_median: Option<f64>,
}

impl Figures {
    /// The figures of one scene's pairs; `None` for no pairs.
    pub fn of_pairs(pairs: &[PairMetrics]) -> Option<Figures> {
        if pairs.is_empty() {
            return None;
        }
        let n = pairs.len() as f64;
        let rate =
            |f: &dyn Fn(&PairMetrics) -> bool| pairs.iter().filter(|p| f(p)).count() as f64 / n;
        let average = |f: &dyn Fn(&PairMetrics) -> f64| pairs.iter().map(f).sum::<f64>() / n;
        let registered: Vec<&PairMetrics> = pairs.iter().filter(|p| p.registered).collect();
        let rre: Vec<f64> = registered.iter().filter_map(|p| p.rre).collect();
        let rte: Vec<f64> = registered.iter().filter_map(|p| p.rte).collect();
        Some(Figures {
            pairs: pairs.len(),
            registered: registered.len(),
            pir: average(&|p| p.pir),
            pmr_0: rate(&|p| p.pir > 0.0),
            pmr_01: rate(&|p| p.pir >= PMR_THRESHOLDS[0]),
            pmr_03: rate(&|p| p.pir >= PMR_THRESHOLDS[1]),
            pmr_05: rate(&|p| p.pir >= PMR_THRESHOLDS[2]),
            ir: average(&|p| p.inlier_ratio),
            fmr: rate(&|p| p.feature_matched()),
            rr: rate(&|p| p.registered),
            rre_mean: mean(&rre),
            rre_median: median(&rre),
            rte_mean: mean(&rte),
            rte_median: median(&rte),
        })
    }

    /// The unweighted mean over scenes (`pairs` and `registered` are totals); a statistic that
    /// is `None` for some scenes is averaged over the others, `None` if it is for all; `None`
    /// for no scenes.
    pub fn mean_over(scenes: &[&Figures]) -> Option<Figures> {
        if scenes.is_empty() {
            return None;
        }
        let n = scenes.len() as f64;
        let average = |f: &dyn Fn(&Figures) -> f64| scenes.iter().map(|s| f(s)).sum::<f64>() / n;
        let some = |f: &dyn Fn(&Figures) -> Option<f64>| {
            mean(&scenes.iter().filter_map(|s| f(s)).collect::<Vec<_>>())
        };
        Some(Figures {
            pairs: scenes.iter().map(|s| s.pairs).sum(),
            registered: scenes.iter().map(|s| s.registered).sum(),
            pir: average(&|s| s.pir),
            pmr_0: average(&|s| s.pmr_0),
            pmr_01: average(&|s| s.pmr_01),
            pmr_03: average(&|s| s.pmr_03),
            pmr_05: average(&|s| s.pmr_05),
            ir: average(&|s| s.ir),
            fmr: average(&|s| s.fmr),
            rr: average(&|s| s.rr),
            rre_mean: some(&|s| s.rre_mean),
            rre_median: some(&|s| s.rre_median),
            rte_mean: some(&|s| s.rte_mean),
            rte_median: some(&|s| s.rte_median),
        })
    }
}

/// Whether a scene was trained on, by the weights' own record of their training scenes
/// ([`crate::model::Model::trained_scenes`]): a figure on unseen scenes measures matching, one on
/// seen scenes (other viewpoints of trained places) also measures memory.
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum SceneKind {
    Seen,
    Unseen,
    /// The weights carry no record of their training scenes.
    Unknown,
}

impl SceneKind {
    pub fn of(scene: &str, trained_scenes: Option<&[String]>) -> SceneKind {
        match trained_scenes {
            None => SceneKind::Unknown,
            Some(t) if t.iter().any(|s| s == scene) => SceneKind::Seen,
            Some(_) => SceneKind::Unseen,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            SceneKind::Seen => "seen",
            SceneKind::Unseen => "unseen",
            SceneKind::Unknown => "unknown",
        }
    }
}

/// Per-scene figures (scenes sorted by name) and their unweighted mean.
#[derive(Clone, Debug, PartialEq)]
pub struct Summary {
    pub scenes: Vec<(String, Figures)>,
    /// `None` when there are no pairs.
    pub mean: Option<Figures>,
}

impl Summary {
    /// Groups `(scene, metrics)` by scene name.
    pub fn new<'a>(pairs: impl IntoIterator<Item = (&'a str, PairMetrics)>) -> Summary {
        let mut by_scene: BTreeMap<&str, Vec<PairMetrics>> = BTreeMap::new();
        for (scene, m) in pairs {
            by_scene.entry(scene).or_default().push(m);
        }
        let scenes: Vec<(String, Figures)> = by_scene
            .into_iter()
            .filter_map(|(s, m)| Figures::of_pairs(&m).map(|f| (s.to_string(), f)))
            .collect();
        let mean = Figures::mean_over(&scenes.iter().map(|(_, f)| f).collect::<Vec<_>>());
        Summary { scenes, mean }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix3, Rotation3, Vector3};

    #[test]
    fn scene_kinds_follow_the_weights_record() {
        let trained = vec!["redkitchen".to_string(), "room-1000".to_string()];
        assert_eq!(SceneKind::of("redkitchen", Some(&trained)), SceneKind::Seen);
        assert_eq!(
            SceneKind::of("room-1001", Some(&trained)),
            SceneKind::Unseen
        );
        assert_eq!(SceneKind::of("redkitchen", None), SceneKind::Unknown);
        assert_eq!(SceneKind::of("x", Some(&[])), SceneKind::Unseen);
    }

    fn corr(pixel_point: [f32; 3], cloud_point: [f32; 3]) -> Correspondence {
        Correspondence {
            pixel: [0, 0],
            point: 0,
            pixel_point,
            cloud_point,
            score: 1.0,
        }
    }

    fn shift(x: f64) -> Rigid {
        Rigid {
            rotation: Matrix3::identity(),
            translation: Vector3::new(x, 0.0, 0.0),
        }
    }

    fn overlap(i: u32, p: u32, ri: f32, rp: f32) -> PatchOverlap {
        PatchOverlap {
            image_node: i,
            point_node: p,
            ratio_image: ri,
            ratio_points: rp,
        }
    }

    fn pair(i: u32, p: u32) -> CoarsePair {
        CoarsePair {
            image_node: i,
            point_node: p,
            distance: 0.5,
        }
    }

    #[test]
    fn pir_counts_pairs_with_bilateral_overlap() {
        let overlaps = [
            overlap(0, 0, 0.4, 0.1),
            overlap(1, 2, 0.0, 0.5), // one side only: not a ground-truth pair
            overlap(3, 3, 0.01, 0.01),
        ];
        let predicted = [pair(0, 0), pair(1, 2), pair(3, 3), pair(4, 4)];
        assert_eq!(patch_inlier_ratio(&predicted, &overlaps), 0.5);
        assert_eq!(patch_inlier_ratio(&[], &overlaps), 0.0);
    }

    #[test]
    fn inlier_ratio_is_a_3d_test_with_depthless_pixels_outliers() {
        let t = shift(1.0);
        let c = [
            corr([1.0, 0.0, 2.0], [0.0, 0.0, 2.0]),  // exact
            corr([1.04, 0.0, 2.0], [0.0, 0.0, 2.0]), // 4 cm: inlier
            corr([1.06, 0.0, 2.0], [0.0, 0.0, 2.0]), // 6 cm: outlier
            // No depth: outlier even though T·p lies within 5 cm of the origin.
            corr([0.0, 0.0, 0.0], [-1.0, 0.0, 0.01]),
        ];
        assert_eq!(inlier_ratio(&c, &t), 0.5);
        assert_eq!(inlier_ratio(&[], &t), 0.0);
    }

    #[test]
    fn rmse_rre_rte_by_hand() {
        let truth = Rigid::identity();
        // A 3 cm and a 4 cm shift combined: 5 cm everywhere, whatever the points.
        let estimate = Rigid {
            rotation: Matrix3::identity(),
            translation: Vector3::new(0.03, 0.04, 0.0),
        };
        let cloud = [[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]];
        assert!((rmse(&cloud, &truth, &estimate) - 0.05).abs() < 1e-15);
        assert!((translation_error(&truth, &estimate) - 0.05).abs() < 1e-15);
        // A 90° turn about z: points (1,0,0) and (0,0,0) move by √2 and 0 → RMSE = 1.
        let turn = Rigid {
            rotation: *Rotation3::from_axis_angle(&Vector3::z_axis(), 90f64.to_radians()).matrix(),
            translation: Vector3::zeros(),
        };
        let cloud = [[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]];
        assert!((rmse(&cloud, &truth, &turn) - 1.0).abs() < 1e-12);
        // acos of a rounded trace: within 1e-6° of the angle.
        assert!((rotation_error_deg(&truth, &turn) - 90.0).abs() < 1e-6);
        assert!((rotation_error_deg(&turn, &turn)).abs() < 1e-6);
    }

    #[test]
    fn registration_and_fmr_thresholds() {
        let cloud = [[0.0, 0.0, 0.0]];
        let truth = Rigid::identity();
        let near = PairMetrics::new(0.2, 0.1, &cloud, &truth, Some(&shift(0.0999)));
        assert!(near.registered && near.feature_matched());
        let far = PairMetrics::new(0.2, 0.0999, &cloud, &truth, Some(&shift(0.1)));
        assert!(!far.registered && !far.feature_matched());
        assert_eq!(far.rte, Some(0.1));
        let none = PairMetrics::new(0.0, 0.0, &cloud, &truth, None);
        assert!(!none.registered);
        assert_eq!((none.rmse, none.rre, none.rte), (None, None, None));
    }

    #[test]
    fn medians_like_numpy() {
        assert_eq!(median(&[]), None);
        assert_eq!(median(&[3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(&[4.0, 1.0, 3.0, 2.0]), Some(2.5));
    }

    fn metrics(pir: f64, ir: f64, registered_rte: Option<f64>) -> PairMetrics {
        PairMetrics {
            pir,
            inlier_ratio: ir,
            rmse: Some(if registered_rte.is_some() { 0.01 } else { 1.0 }),
            registered: registered_rte.is_some(),
            rre: Some(if registered_rte.is_some() { 1.0 } else { 40.0 }),
            rte: Some(registered_rte.unwrap_or(2.0)),
        }
    }

    #[test]
    fn aggregation_per_scene_then_unweighted_over_scenes() {
        let pairs = [
            ("b", metrics(0.0, 0.0, None)),
            ("a", metrics(0.5, 0.2, Some(0.02))),
            ("a", metrics(0.1, 0.05, None)),
            ("a", metrics(0.3, 0.4, Some(0.04))),
            ("a", metrics(0.05, 0.1, Some(0.09))),
        ];
        let s = Summary::new(pairs);
        let names: Vec<&str> = s.scenes.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(names, ["a", "b"], "sorted by name");
        let a = &s.scenes[0].1;
        assert_eq!((a.pairs, a.registered), (4, 3));
        assert!((a.pir - 0.2375).abs() < 1e-15);
        assert_eq!(
            (a.pmr_0, a.pmr_01, a.pmr_03, a.pmr_05),
            (1.0, 0.75, 0.5, 0.25)
        );
        assert!((a.ir - 0.1875).abs() < 1e-15);
        assert_eq!((a.fmr, a.rr), (0.75, 0.75));
        // Only the registered pairs' errors: RTE 0.02, 0.04, 0.09.
        assert!((a.rte_mean.unwrap() - 0.05).abs() < 1e-15);
        assert_eq!((a.rte_median, a.rre_mean), (Some(0.04), Some(1.0)));
        let b = &s.scenes[1].1;
        assert_eq!((b.rr, b.rre_mean, b.rte_median), (0.0, None, None));
        let m = s.mean.unwrap();
        assert_eq!((m.pairs, m.registered), (5, 3));
        // Unweighted: (0.75 + 0)/2, not 3/5.
        assert_eq!(m.rr, 0.375);
        assert!((m.pir - 0.2375 / 2.0).abs() < 1e-15);
        // Scene b has no registered pair: the mean RTE is scene a's alone, not NaN.
        assert_eq!(m.rte_median, Some(0.04));
        assert_eq!(Summary::new([]).mean, None);
    }
}
