//! `matr register` (docs/commands.md): one image against one cloud ([`register_pair`]: PnP-RANSAC
//! in the frame of the image as given, the threshold in its pixels); stdout gets one JSON object
//! (the keys of `matr pnp` first):
//!
//! `{"transform": 4×4 row-major cloud → camera or null, "inliers": n, "iterations": k,
//!   "correspondences": m, "mode": "lo"|"reference", "seed": s, "threshold": 8.0,
//!   "trusted": bool, "confidence": c, "reason": text or null, "verdict_features": {…}}`
//!
//! The inputs are read and screened ([`super::read_pair`]) before the network runs. `--out`
//! writes the same JSON, `--viz` the picture of [`crate::viz`] with the verdict's banner, both
//! atomically and only once the registration has run; then a pose the verdict does not trust
//! (docs/verdict.md) ends with [`super::EXIT_NOT_TRUSTED`] and its reason on stderr.

use super::{CliError, Finished, PnpMode};
use crate::eval::register::register_pair;
use crate::eval::verdict::VerdictFeatures;
use crate::pnp::PnpOutcome;
use crate::viz;
use std::path::{Path, PathBuf};

#[derive(clap::Args, Debug)]
#[command(allow_hyphen_values = true)]
pub struct RegisterArgs {
    /// The image (PNG or JPEG, any colour type); resized to the preset's size when it differs
    /// (intrinsics scaled; said on stderr).
    #[arg(long)]
    pub image: PathBuf,
    /// The point cloud (.ply, .npy or .pcd), metres.
    #[arg(long)]
    pub cloud: PathBuf,
    /// Intrinsics of the image as given, "fx,fy,cx,cy".
    #[arg(long)]
    pub intrinsics: String,
    /// A weights file (.npz); its own preset unless --preset is given.
    #[arg(long)]
    pub weights: PathBuf,
    /// A built-in preset or a preset file (needed for weights without `matr_config`).
    #[arg(long)]
    pub preset: Option<String>,
    /// The image's depth (16-bit PNG, mm, same size), to mask image patches without depth as
    /// the reference does. Without it every image patch counts as valid for matching.
    #[arg(long)]
    pub depth: Option<PathBuf>,
    /// Also write the JSON here (atomically).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Write the picture of the registration here (PNG, twice the image's width; atomically).
    #[arg(long)]
    pub viz: Option<PathBuf>,
    /// `lo` (LO-RANSAC) or `reference` (OpenCV solvePnPRansac semantics).
    #[arg(long, value_enum, default_value_t = PnpMode::Lo)]
    pub pnp: PnpMode,
    /// Seed of the RANSAC sampler (and of the cloud cap of presets that have one).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// The result line, keys in the documented order.
#[derive(serde::Serialize)]
struct RegisterOutput {
    transform: Option<[[f64; 4]; 4]>,
    inliers: usize,
    iterations: usize,
    correspondences: usize,
    mode: &'static str,
    seed: u64,
    threshold: f64,
    trusted: bool,
    confidence: f64,
    reason: Option<String>,
    verdict_features: VerdictFeatures,
}

fn write_json(path: &Path, json: &str) -> Result<(), CliError> {
    crate::geometry::write_atomic(path, format!("{json}\n").as_bytes())
        .map_err(|e| format!("{}: {e}", path.display()).into())
}

pub fn run(args: &RegisterArgs) -> Result<Finished, CliError> {
    let k = super::parse_intrinsics(&args.intrinsics)?;
    let model = super::load_model(&args.weights, args.preset.as_deref())?;
    let super::PairFiles {
        image,
        depth,
        cloud,
    } = super::read_pair(
        &model.preset,
        &args.image,
        args.depth.as_deref(),
        &args.cloud,
        &k,
    )?;
    let (rule, default_rule) = model.verdict_rule();
    if default_rule {
        eprintln!(
            "{} carries no verdict calibration: judging with the default rule (docs/verdict.md)",
            args.weights.display()
        );
    }
    let params = args.pnp.params(args.seed);
    let r = register_pair(&model, &image, depth.as_ref(), &k, &cloud, &params)
        .map_err(|e| format!("{}: {e}", args.image.display()))?;
    if let Some(note) = r.prepared.image.resize_note() {
        eprintln!("{note}");
    }
    eprintln!(
        "{} correspondences, {} inliers; network {:.0} ms, PnP {:.0} ms",
        r.correspondences.len(),
        r.outcome.inlier_count(),
        r.times.total(),
        r.pnp_ms
    );
    if let PnpOutcome::NoPose { reason, .. } = &r.outcome {
        eprintln!("no pose: {reason}");
    }
    let verdict = rule.judge(&r.features, r.outcome.transform().is_some());
    let json = serde_json::to_string(&RegisterOutput {
        transform: r.outcome.transform().map(|t| t.to_rows()),
        inliers: r.outcome.inlier_count(),
        iterations: r.outcome.iterations(),
        correspondences: r.correspondences.len(),
        mode: params.mode.name(),
        seed: params.seed,
        threshold: params.threshold_px,
        trusted: verdict.trusted,
        confidence: verdict.confidence,
        reason: verdict.reason.clone(),
        verdict_features: r.features,
    })?;
    if let Some(path) = &args.viz {
        viz::write_png(path, &r.picture(&image, &k, params.threshold_px, &verdict))
            .map_err(|e| format!("{}: {e}", path.display()))?;
    }
    if let Some(path) = &args.out {
        write_json(path, &json)?;
    }
    println!("{json}");
    eprintln!("{}", verdict.headline());
    Ok(if verdict.trusted {
        Finished::Done
    } else {
        Finished::NotTrusted
    })
}
