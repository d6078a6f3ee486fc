//! `matr register` (docs/commands.md): one image against one cloud ([`register_pair`]: PnP-RANSAC
//! in the frame of the image as given, the threshold in its pixels); stdout gets one JSON object
//! (the keys of `matr pnp` first):
//!
//! `{"transform": 4×4 row-major cloud → camera or null, "inliers": n, "iterations": k,
//!   "correspondences": m, "mode": "lo"|"reference", "seed": s, "threshold": 8.0}`
//!
//! `--out` writes the same JSON, `--viz` the picture of [`crate::viz`], both atomically and only
//! once every input has been read and the registration has run.

use super::{CliError, PnpMode};
use crate::eval::register::register_pair;
use crate::geometry::{read_cloud, DepthImage};
use crate::pnp::PnpOutcome;
use crate::viz;
use image::DynamicImage;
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
}

/// The image, its depth if given, and the cloud.
type Inputs = (DynamicImage, Option<DepthImage>, Vec<[f32; 3]>);

fn read_inputs(args: &RegisterArgs) -> Result<Inputs, CliError> {
    let image = image::open(&args.image)
        .map_err(|e| format!("{}: cannot read the image: {e}", args.image.display()))?;
    let depth = match &args.depth {
        None => None,
        Some(p) => {
            let d = DepthImage::read_png(p).map_err(|e| format!("{}: {e}", p.display()))?;
            if (d.width as u32, d.height as u32) != (image.width(), image.height()) {
                return Err(format!(
                    "{}: the depth is {}×{} but the image {}×{}",
                    p.display(),
                    d.width,
                    d.height,
                    image.width(),
                    image.height()
                )
                .into());
            }
            Some(d)
        }
    };
    let cloud = read_cloud(&args.cloud).map_err(|e| e.to_string())?;
    if cloud.is_empty() {
        return Err(format!("{}: the cloud has no points", args.cloud.display()).into());
    }
    Ok((image, depth, cloud))
}

fn write_json(path: &Path, json: &str) -> Result<(), CliError> {
    crate::geometry::write_atomic(path, format!("{json}\n").as_bytes())
        .map_err(|e| format!("{}: {e}", path.display()).into())
}

pub fn run(args: &RegisterArgs) -> Result<(), CliError> {
    let k = super::parse_intrinsics(&args.intrinsics)?;
    let (image, depth, cloud) = read_inputs(args)?;
    let model = super::load_model(&args.weights, args.preset.as_deref())?;
    let params = args.pnp.params(args.seed);
    let r = register_pair(&model, &image, depth.as_ref(), &k, &cloud, &params)
        .map_err(|e| format!("{}: {e}", args.image.display()))?;
    if let Some((from, to)) = r.prepared.resized {
        eprintln!(
            "resized the image from {}×{} to the preset's {}×{} (intrinsics scaled to {:?})",
            from.0, from.1, to.0, to.1, r.prepared.intrinsics
        );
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
    let json = serde_json::to_string(&RegisterOutput {
        transform: r.outcome.transform().map(|t| t.to_rows()),
        inliers: r.outcome.inlier_count(),
        iterations: r.outcome.iterations(),
        correspondences: r.correspondences.len(),
        mode: params.mode.name(),
        seed: params.seed,
        threshold: params.threshold_px,
    })?;
    if let Some(path) = &args.viz {
        viz::write_png(path, &r.picture(&image, &k, params.threshold_px))
            .map_err(|e| format!("{}: {e}", path.display()))?;
    }
    if let Some(path) = &args.out {
        write_json(path, &json)?;
    }
    println!("{json}");
    Ok(())
}
