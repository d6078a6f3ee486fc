//! Evaluation of one pair (docs/method/11-evaluation.md §11.1): the network's coarse and fine
//! matching ([`forward_eval`]), PnP-RANSAC on the correspondences, and the paper's metrics
//! ([`metrics`]). `matr eval` runs it over a prepared folder; training validation over its
//! validation pairs; [`register`] is the same without ground truth (`matr register`, `matr demo`).
//!
//! Conventions:
//! - the network sees the pair at its preset's size; the correspondences' pixels are mapped back
//!   to the frame of the image as given ([`original_pixel`]), and PnP runs there, with the
//!   record's intrinsics and the threshold in that frame's pixels (8 px at 640×480, the
//!   reference's input, whatever the preset's size);
//! - PIR and IR use the network's own view: its patch overlaps and the pixels' points
//!   back-projected from the depth at its input size; the RMSE is taken over the level-0 input
//!   cloud (the loaded cloud after the preset's test cap);
//! - every PnP call gets the same seed (as OpenCV reseeds on every call), so a pair's result does
//!   not depend on which other pairs are evaluated.

pub mod metrics;
pub mod register;
pub mod verdict;

use crate::data::loader::Sample;
use crate::geometry::{DepthImage, Intrinsics, Rigid};
use crate::model::input::{original_pixel, prepare_grey, Prepared};
use crate::model::matching::CoarsePair;
use crate::model::network::{forward_eval, Correspondence, FineMap};
use crate::model::preset::Preset;
use crate::model::{Model, ModelError};
use crate::pnp::{solve_pnp_ransac, PnpError, PnpOutcome, RansacParams};
use autodiff::Tape;
use metrics::{inlier_ratio, patch_inlier_ratio, PairMetrics};
use nalgebra::Vector3;
use std::fmt;

/// What evaluating one pair gives.
#[derive(Clone, Debug, PartialEq)]
pub struct PairEvaluation {
    /// The fine correspondences: (row, col) in the frame of the image as given, and the
    /// fragment-frame point.
    pub pixels: Vec<[f64; 2]>,
    pub points: Vec<[f64; 3]>,
    /// Predicted patch pairs (coarse matching).
    pub coarse_pairs: usize,
    pub pnp: PnpOutcome,
    /// What registration itself sees of its result ([`verdict`]).
    pub verdict: verdict::VerdictFeatures,
    pub metrics: PairMetrics,
}

impl PairEvaluation {
    /// The (M, 5) rows `row, col, x, y, z` of the correspondences.
    pub fn rows(&self) -> impl Iterator<Item = [f64; 5]> + '_ {
        self.pixels
            .iter()
            .zip(&self.points)
            .map(|(px, p)| [px[0], px[1], p[0], p[1], p[2]])
    }
}

#[derive(Debug)]
pub enum EvalError {
    Model(ModelError),
    Pnp(PnpError),
}

impl fmt::Display for EvalError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            EvalError::Model(e) => write!(f, "{e}"),
            EvalError::Pnp(e) => write!(f, "PnP: {e}"),
        }
    }
}

impl std::error::Error for EvalError {}

impl From<ModelError> for EvalError {
    fn from(e: ModelError) -> Self {
        EvalError::Model(e)
    }
}

/// The correspondences' pixels mapped back to the frame of the image as given
/// ([`original_pixel`]), PnP-RANSAC there with that image's `intrinsics`, and the verdict's
/// features of the result (with the `coarse` pairs the correspondences came from).
fn pnp_in_given_frame(
    model: &Model,
    correspondences: &[Correspondence],
    coarse: &[CoarsePair],
    prepared: &Prepared,
    intrinsics: &Intrinsics,
    pnp: &RansacParams,
) -> Result<(Vec<[f64; 2]>, PnpOutcome, verdict::VerdictFeatures), EvalError> {
    let pixels: Vec<[f64; 2]> = correspondences
        .iter()
        .map(|c| original_pixel(prepared.image.resized, c.pixel))
        .collect();
    let points: Vec<Vector3<f64>> = correspondences
        .iter()
        .map(|c| Vector3::from(c.cloud_point.map(f64::from)))
        .collect();
    let outcome = solve_pnp_ransac(&points, &pixels, intrinsics, pnp).map_err(EvalError::Pnp)?;
    let features = verdict::VerdictFeatures::measure(
        &model.preset,
        prepared,
        intrinsics,
        correspondences,
        &pixels,
        coarse,
        &outcome,
    );
    Ok((pixels, outcome, features))
}

/// A loaded sample (grey mean-removed image, depth, intrinsics, capped and possibly augmented
/// points) prepared for `preset` with the pyramid at `limits`: the loader's output as the
/// network takes it (training and evaluation both start here).
pub fn prepare_sample(
    preset: &Preset,
    sample: &Sample,
    limits: &[usize],
) -> Result<Prepared, ModelError> {
    let depth = DepthImage::new(
        sample.width,
        sample.height,
        sample.depth.iter().map(|&v| v as u16).collect(),
    )
    .map_err(|e| ModelError::Input(e.to_string()))?;
    prepare_grey(
        preset,
        sample.image.clone(),
        (sample.width as u32, sample.height as u32),
        Some(&depth),
        &sample.intrinsics,
        &sample.points,
        limits,
    )
}

/// Evaluates a sample loaded without augmentation (`LoaderConfig::evaluation`): its points are
/// in the fragment frame and `sample.transform` is the ground truth.
pub fn evaluate_sample(
    model: &Model,
    sample: &Sample,
    pnp: &RansacParams,
) -> Result<PairEvaluation, EvalError> {
    let prepared = prepare_sample(&model.preset, sample, model.limits())?;
    evaluate_prepared(model, &prepared, &sample.intrinsics, &sample.transform, pnp)
}

/// Evaluates a pair already prepared for the network (with its depth); `intrinsics` are those of
/// the image as given and `truth` the ground-truth cloud → camera.
pub fn evaluate_prepared(
    model: &Model,
    prepared: &Prepared,
    intrinsics: &Intrinsics,
    truth: &Rigid,
    pnp: &RansacParams,
) -> Result<PairEvaluation, EvalError> {
    let mut tape = Tape::inference();
    let out = forward_eval(
        &mut tape,
        model,
        &prepared.pair(Some(truth.to_f32_row_major())),
        FineMap::Patches,
    )?;
    drop(tape);
    let correspondences = &out.correspondences;
    let (pixels, outcome, features) = pnp_in_given_frame(
        model,
        correspondences,
        &out.coarse,
        prepared,
        intrinsics,
        pnp,
    )?;
    let points: Vec<[f64; 3]> = correspondences
        .iter()
        .map(|c| c.cloud_point.map(f64::from))
        .collect();
    let pir = patch_inlier_ratio(&out.coarse, out.overlaps.as_deref().unwrap_or_default());
    let ir = inlier_ratio(correspondences, truth);
    let metrics = PairMetrics::new(
        pir,
        ir,
        &prepared.graph.points[0],
        truth,
        outcome.transform(),
    );
    Ok(PairEvaluation {
        pixels,
        points,
        coarse_pairs: out.coarse.len(),
        pnp: outcome,
        verdict: features,
        metrics,
    })
}
