//! Registration of one pair without ground truth (`matr register`, `matr demo`): the network's
//! correspondences (`forward_eval`, no pose) go to PnP-RANSAC in the frame of the image as given,
//! as in [`super::evaluate_prepared`]: the pixels are mapped back from the network's input size
//! ([`crate::model::input::original_pixel`]) and the threshold is in the given image's pixels (8 px at 640×480, the
//! reference's input, whatever the preset's size).

use super::verdict::{Verdict, VerdictFeatures};
use super::EvalError;
use crate::geometry::{DepthImage, Intrinsics};
use crate::model::input::{prepare, Prepared};
use crate::model::network::{forward_eval, Correspondence, FineMap, ModuleTimes};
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
    let mut cloud = cloud.to_vec();
    if let Some(cap) = model.preset.point.max_points_test {
        if cloud.len() > cap {
            let order = crate::rng::SplitMix64::new(params.seed).permutation(cloud.len());
            cloud = order[..cap].iter().map(|&i| cloud[i]).collect();
        }
    }
    let prepared = prepare(&model.preset, image, depth, k, &cloud, model.limits())?;
    let mut tape = Tape::inference();
    let eval = forward_eval(&mut tape, model, &prepared.pair(None), FineMap::Patches)?;
    drop(tape);
    let clock = Instant::now();
    let (pixels, outcome, features) = super::pnp_in_given_frame(
        model,
        &eval.correspondences,
        &eval.coarse,
        &prepared,
        k,
        params,
    )?;
    Ok(Registration {
        pnp_ms: clock.elapsed().as_secs_f64() * 1e3,
        times: eval.times,
        correspondences: eval.correspondences,
        pixels,
        outcome,
        features,
        cloud,
        prepared,
    })
}
