//! Registration of one pair without ground truth (`matr register`, `matr demo`): the network's
//! correspondences (`forward_eval`, no pose) go to PnP-RANSAC in the frame of the image as given,
//! as in [`super::evaluate_prepared`]: the pixels are mapped back from the network's input size
//! ([`crate::model::input::original_pixel`]) and the threshold is in the given image's pixels (8 px at 640×480, the
//! reference's input, whatever the preset's size).

use super::verdict::{Verdict, VerdictFeatures};
use super::EvalError;
use crate::geometry::{DepthImage, Intrinsics};
use crate::model::input::{prepare, Prepared, PreparedImage};
use crate::model::matching::CoarsePair;
use crate::model::network::{
    forward_eval, match_sides, Correspondence, FineMap, ImageSide, ModuleTimes, PointSide,
};
use crate::model::Model;
use crate::pnp::{PnpOutcome, RansacParams};
use crate::viz;
use autodiff::Tape;
use image::DynamicImage;
use std::time::Instant;

/// One registered pair.
pub struct Registration {
    /// The inputs as the network saw them (intrinsics at its size).
    pub prepared: Prepared,
    /// The cloud after the preset's test cap, fragment frame.
    pub cloud: Vec<[f32; 3]>,
    /// As the network gave them (pixels at its input size).
    pub correspondences: Vec<Correspondence>,
    /// The correspondences' pixels (row, col) in the frame of the image as given.
    pub pixels: Vec<[f64; 2]>,
    pub outcome: PnpOutcome,
    /// What registration sees of its result, for the verdict ([`super::verdict`]).
    pub features: VerdictFeatures,
    /// The network's time per module, and PnP-RANSAC's, milliseconds.
    pub times: ModuleTimes,
    pub pnp_ms: f64,
}

impl Registration {
    /// The correspondences' fragment-frame points.
    pub fn points(&self) -> Vec<[f32; 3]> {
        self.correspondences.iter().map(|c| c.cloud_point).collect()
    }

    /// The picture of this registration ([`crate::viz`]) on `image` as given, whose intrinsics
    /// are `k`; inliers by reprojection under `threshold_px`, the RANSAC threshold; `verdict`
    /// drawn as its banner.
    pub fn picture(
        &self,
        image: &DynamicImage,
        k: &Intrinsics,
        threshold_px: f64,
        verdict: &Verdict,
    ) -> image::RgbImage {
        let points = self.points();
        viz::registration_picture(
            image,
            k,
            &self.pixels,
            &points,
            &self.cloud,
            self.outcome.transform(),
            threshold_px,
            Some(viz::Banner {
                text: &verdict.headline(),
                trusted: verdict.trusted,
            }),
        )
    }
}

/// `cloud` capped at `cap` points (when it has more) by a permutation seeded with `seed`.
pub fn capped(cloud: Vec<[f32; 3]>, cap: Option<usize>, seed: u64) -> Vec<[f32; 3]> {
    match cap {
        Some(cap) if cloud.len() > cap => {
            let order = crate::rng::SplitMix64::new(seed).permutation(cloud.len());
            order[..cap].iter().map(|&i| cloud[i]).collect()
        }
        _ => cloud,
    }
}

/// Network and PnP-RANSAC on one pair: `image` (any size: resized to the preset's), `depth`
/// (same size) if any, `k` of the image as given, `cloud` non-empty and finite (capped at the
/// preset's `max_points_test` by a permutation seeded with `params.seed`).
pub fn register_pair(
    model: &Model,
    image: &DynamicImage,
    depth: Option<&DepthImage>,
    k: &Intrinsics,
    cloud: &[[f32; 3]],
    params: &RansacParams,
) -> Result<Registration, EvalError> {
    let cloud = capped(
        cloud.to_vec(),
        model.preset.point.max_points_test,
        params.seed,
    );
    let prepared = prepare(&model.preset, image, depth, k, &cloud, model.limits())?;
    let mut tape = Tape::inference();
    let eval = forward_eval(&mut tape, model, &prepared.pair(None), FineMap::Patches)?;
    drop(tape);
    let matches = Matches {
        coarse: eval.coarse,
        correspondences: eval.correspondences,
        times: eval.times,
    };
    with_pnp(model, prepared, cloud, matches, k, params)
}

/// [`register_pair`] from the two sides of inference computed apart ([`match_sides`]):
/// `image` prepared as [`register_pair`] prepares it, with its `image_side`, and `points` the
/// point side of `cloud` (capped as [`register_pair`] caps it). The same inputs give the same
/// correspondences and pose; `times` holds only the matching's parts (the sides have their own).
pub fn register_sides(
    model: &Model,
    image: &PreparedImage,
    image_side: &ImageSide,
    points: &PointSide,
    cloud: Vec<[f32; 3]>,
    k: &Intrinsics,
    params: &RansacParams,
) -> Result<Registration, EvalError> {
    let m = match_sides(model, image_side, points)?;
    let prepared = Prepared {
        image: image.clone(),
        graph: points.graph.clone(),
    };
    let matches = Matches {
        coarse: m.coarse,
        correspondences: m.correspondences,
        times: m.times,
    };
    with_pnp(model, prepared, cloud, matches, k, params)
}

/// What the network gave for one pair.
struct Matches {
    coarse: Vec<CoarsePair>,
    correspondences: Vec<Correspondence>,
    times: ModuleTimes,
}

/// PnP-RANSAC and the verdict's features on the network's `matches`.
fn with_pnp(
    model: &Model,
    prepared: Prepared,
    cloud: Vec<[f32; 3]>,
    matches: Matches,
    k: &Intrinsics,
    params: &RansacParams,
) -> Result<Registration, EvalError> {
    let clock = Instant::now();
    let (pixels, outcome, features) = super::pnp_in_given_frame(
        model,
        &matches.correspondences,
        &matches.coarse,
        &prepared,
        k,
        params,
    )?;
    Ok(Registration {
        pnp_ms: clock.elapsed().as_secs_f64() * 1e3,
        times: matches.times,
        correspondences: matches.correspondences,
        pixels,
        outcome,
        features,
        cloud,
        prepared,
    })
}
