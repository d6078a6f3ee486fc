//! `matr localize` and `matr eval-localize` (docs/commands.md): one image localised in a map
//! built by `matr map` ([`crate::map::localize`]), and the relocalisation metrics over a folder of
//! sequences.
//!
//! `matr localize` prints one JSON object on stdout, keys in this order:
//! `{"pose": 4×4 camera → map (as pose.txt), "transform": 4×4 map → camera, "crop": i,
//!   "crop_centre": [x, y, z], "inliers": n, "correspondences": m, "mode": "prior"|"ranked",
//!   "candidates": [{"crop", "score"}], "attempts": [{"crop", "inliers", "correspondences"}],
//!   "timings": {"image_ms", "select_ms", "network_ms", "pnp_ms", "total_ms", "pyramids_ms",
//!   "points_ms", "fusion_ms", "point_sides_built"}}`;
//! `--out` writes the same, `--viz` the picture, both atomically and only after a localisation.
//! No localisation (no crop in the prior's frustum, no crop with enough inliers) is an error:
//! one line, exit 1, nothing written.

use super::prepare::{read_sequences, DatasetArg, ReaderArgs};
use super::{CliError, PnpMode};
use crate::data::colour::seven_scenes_zoom;
use crate::data::prepare::{refuse_zoom_of_registered_colour, to_millimetres};
use crate::data::sequence::read_pose_txt;
use crate::geometry::DepthImage;
use crate::map::file::read_map;
use crate::map::localize::{
    pose_errors, summarise, Candidate, LocalizeOptions, Localizer, Prior, Query, RelocSummary,
    Timings,
};
use crate::map::{Map, MapError};
use crate::progress::Progress;
use image::DynamicImage;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Default radius of the prior, metres: a tracker that lost the camera a moment ago is within a
/// step of it, and crops centred farther away than a crop's side are not what it sees.
pub const DEFAULT_PRIOR_RADIUS: f64 = 3.0;

/// The flags `localize` and `eval-localize` share.
#[derive(clap::Args, Debug)]
pub struct SearchArgs {
    /// A weights file (.npz); its own preset unless --preset is given.
    #[arg(long)]
    pub weights: PathBuf,
    /// A built-in preset or a preset file (needed for weights without `matr_config`).
    #[arg(long)]
    pub preset: Option<String>,
    /// Candidate crops registered (the best by coarse score, or by share in the prior's frustum).
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u32).range(1..))]
    pub top: u32,
    /// Points per crop in the coarse ranking (a seeded subsample).
    #[arg(long, default_value_t = 10_000, value_parser = clap::value_parser!(u32).range(100..))]
    pub rank_points: u32,
    /// A registration with fewer PnP inliers is no localisation.
    #[arg(long, default_value_t = 12, value_parser = clap::value_parser!(u32).range(4..))]
    pub min_inliers: u32,
    /// `lo` (LO-RANSAC) or `reference` (OpenCV solvePnPRansac semantics).
    #[arg(long, value_enum, default_value_t = PnpMode::Lo)]
    pub pnp: PnpMode,
    /// Seed of RANSAC and of the ranking's subsample.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

impl SearchArgs {
    fn options(&self) -> LocalizeOptions {
        LocalizeOptions {
            top: self.top as usize,
            rank_points: self.rank_points as usize,
            min_inliers: self.min_inliers as usize,
            ransac: self.pnp.params(self.seed),
        }
    }
}

#[derive(clap::Args, Debug)]
#[command(allow_hyphen_values = true)]
pub struct LocalizeArgs {
    /// A map file written by `matr map`.
    #[arg(long)]
    pub map: PathBuf,
    /// The image (PNG or JPEG, any colour type).
    #[arg(long)]
    pub image: PathBuf,
    /// Intrinsics of the image as given, "fx,fy,cx,cy".
    #[arg(long)]
    pub intrinsics: String,
    /// A prior camera-to-world pose (4×4 text, as pose.txt): only crops in its frustum are tried.
    #[arg(long)]
    pub prior: Option<PathBuf>,
    /// With --prior: crops centred farther than this from the prior's camera are not tried, metres.
    #[arg(long, requires = "prior")]
    pub prior_radius: Option<f64>,
    /// The image's depth (16-bit PNG, mm, same size), masking image patches without depth.
    #[arg(long)]
    pub depth: Option<PathBuf>,
    /// Also write the JSON here (atomically).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Write the picture here: the correspondences and the map projected with the pose.
    #[arg(long)]
    pub viz: Option<PathBuf>,
    #[command(flatten)]
    pub search: SearchArgs,
}

#[derive(serde::Serialize)]
struct LocalizeOutput<'a> {
    pose: [[f64; 4]; 4],
    transform: [[f64; 4]; 4],
    crop: usize,
    crop_centre: [f64; 3],
    inliers: usize,
    correspondences: usize,
    mode: &'static str,
    candidates: &'a [Candidate],
    attempts: &'a [crate::map::localize::Attempt],
    timings: Timings,
}

fn load_map(path: &Path) -> Result<Map, CliError> {
    let map = read_map(path)?;
    if map.crops.is_empty() {
        return Err(format!("{}: the map has no crop", path.display()).into());
    }
    Ok(map)
}

fn read_depth(path: &Path, size: (u32, u32), depth_scale: f64) -> Result<DepthImage, CliError> {
    let mut d = DepthImage::read_png(path).map_err(|e| format!("{}: {e}", path.display()))?;
    to_millimetres(&mut d.mm, depth_scale);
    if (d.width as u32, d.height as u32) != size {
        return Err(format!(
            "{}: the depth is {}×{} but the image {}×{}",
            path.display(),
            d.width,
            d.height,
            size.0,
            size.1
        )
        .into());
    }
    Ok(d)
}

pub fn run(args: &LocalizeArgs) -> Result<(), CliError> {
    let k = super::parse_intrinsics(&args.intrinsics)?;
    let prior = match &args.prior {
        None => None,
        Some(path) => {
            let radius = args.prior_radius.unwrap_or(DEFAULT_PRIOR_RADIUS);
            if !(radius.is_finite() && radius > 0.0) {
                return Err(
                    format!("--prior-radius {radius}: expected a positive distance").into(),
                );
            }
            Some(Prior {
                camera_to_world: read_pose_txt(path)?,
                radius,
            })
        }
    };
    let image = image::open(&args.image)
        .map_err(|e| format!("{}: cannot read the image: {e}", args.image.display()))?;
    let depth = match &args.depth {
        None => None,
        Some(p) => Some(read_depth(
            p,
            (image.width(), image.height()),
            crate::data::sequence::MILLIMETRES,
        )?),
    };
    let map = load_map(&args.map)?;
    let model = super::load_model(&args.search.weights, args.search.preset.as_deref())?;
    let options = args.search.options();
    let query = Query {
        image: &image,
        depth: depth.as_ref(),
        intrinsics: &k,
        prior,
    };
    let threshold_px = options.ransac.threshold_px;
    let loc = Localizer::new(&model, &map, options)
        .and_then(|mut l| l.localize(&query))
        .map_err(|e| about(&args.image, e))?;
    let t = loc.timings;
    eprintln!(
        "{} crops, {} candidates, {} registered; crop {} won with {} inliers of {} \
         correspondences; image {:.0} ms, select {:.0} ms, network {:.0} ms, PnP {:.0} ms, \
         total {:.0} ms",
        map.crops.len(),
        loc.candidates.len(),
        loc.attempts.len(),
        loc.crop,
        loc.registration.inliers,
        loc.registration.pixels.len(),
        t.image_ms,
        t.select_ms,
        t.network_ms,
        t.pnp_ms,
        t.total_ms
    );
    let json = serde_json::to_string(&LocalizeOutput {
        pose: loc.camera_to_world.to_rows(),
        transform: loc.world_to_camera.to_rows(),
        crop: loc.crop,
        crop_centre: map.crops[loc.crop].centre,
        inliers: loc.registration.inliers,
        correspondences: loc.registration.pixels.len(),
        mode: if prior.is_some() { "prior" } else { "ranked" },
        candidates: &loc.candidates,
        attempts: &loc.attempts,
        timings: t,
    })?;
    if let Some(path) = &args.viz {
        let picture = loc.picture(&map, &image, &k, threshold_px);
        crate::viz::write_png(path, &picture).map_err(|e| format!("{}: {e}", path.display()))?;
    }
    if let Some(path) = &args.out {
        crate::geometry::write_atomic(path, format!("{json}\n").as_bytes())
            .map_err(|e| format!("{}: {e}", path.display()))?;
    }
    println!("{json}");
    Ok(())
}

/// A localisation error about the image, named once.
fn about(image: &Path, e: MapError) -> CliError {
    format!("{}: {e}", image.display()).into()
}

#[derive(clap::Args, Debug)]
#[command(allow_hyphen_values = true)]
pub struct EvalLocalizeArgs {
    /// A map file written by `matr map`.
    #[arg(long)]
    pub map: PathBuf,
    /// Sequences whose poses share the map's world frame (the map's own sequences, whose mapped
    /// frames are skipped, or other sequences of its scene), laid out as --dataset says.
    #[arg(long)]
    pub data: PathBuf,
    /// Dataset layout of --data, with the flags of its reader as `matr prepare` takes them.
    #[arg(long, value_enum, default_value = "7scenes")]
    pub dataset: DatasetArg,
    #[command(flatten)]
    pub reader: ReaderArgs,
    /// Localise every N-th frame not in the map.
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u32).range(1..))]
    pub stride: u32,
    /// At most this many images per sequence (the first ones of the stride).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..))]
    pub max_images: Option<u32>,
    /// Localise from colour alone (every image patch valid), without the frames' depth.
    #[arg(long)]
    pub no_depth: bool,
    /// Give every image its true pose as the prior (the crops in its frustum, within the default
    /// prior radius): the registration's errors without the ranking's.
    #[arg(long)]
    pub truth_prior: bool,
    /// Also write every image's result and the summary here (JSON, atomically).
    #[arg(long)]
    pub out: Option<PathBuf>,
    #[command(flatten)]
    pub search: SearchArgs,
}

#[derive(serde::Serialize)]
struct ImageResult {
    scene: String,
    sequence: String,
    frame: u32,
    localised: bool,
    /// Why not, when not.
    failure: Option<String>,
    crop: Option<usize>,
    inliers: Option<usize>,
    pose: Option<[[f64; 4]; 4]>,
    translation_error_m: Option<f64>,
    rotation_error_deg: Option<f64>,
}

#[derive(serde::Serialize)]
struct SceneSummary {
    scene: String,
    #[serde(flatten)]
    summary: RelocSummary,
}

#[derive(serde::Serialize)]
struct EvalLocalizeOutput {
    map: String,
    data: String,
    stride: u32,
    truth_prior: bool,
    top: u32,
    min_inliers: u32,
    pnp: &'static str,
    seed: u64,
    images: Vec<ImageResult>,
    scenes: Vec<SceneSummary>,
    all: RelocSummary,
}

pub fn run_eval(args: &EvalLocalizeArgs) -> Result<(), CliError> {
    let start = Instant::now();
    let map = load_map(&args.map)?;
    let sequences = read_sequences(args.dataset, &args.data, &args.reader)?;
    let rescale_colour = args.reader.rescale_colour(args.dataset);
    if rescale_colour {
        refuse_zoom_of_registered_colour(&sequences)?;
    }
    let model = super::load_model(&args.search.weights, args.search.preset.as_deref())?;
    let options = args.search.options();
    let pnp = options.ransac.mode.name();
    let mut localizer = Localizer::new(&model, &map, options)?;
    let mut chosen = Vec::new();
    for seq in &sequences {
        let frames = seq
            .frames
            .iter()
            .filter(|f| !map.has_frame(&seq.scene, &seq.name, f.number))
            .step_by(args.stride as usize)
            .take(args.max_images.map_or(usize::MAX, |n| n as usize));
        chosen.extend(frames.map(|f| (seq, f)));
    }
    if chosen.is_empty() {
        return Err(format!(
            "{}: every frame built the map {} (map fewer frames, e.g. with --hold-out-last)",
            args.data.display(),
            args.map.display()
        )
        .into());
    }
    let progress = Progress::new("localised", chosen.len());
    let mut results = Vec::with_capacity(chosen.len());
    let mut seconds = 0.0;
    for (seq, frame) in chosen {
        let colour = image::open(&frame.colour)
            .map_err(|e| format!("{}: cannot read the image: {e}", frame.colour.display()))?
            .to_rgb8();
        let colour = if rescale_colour {
            seven_scenes_zoom(&colour, seq.intrinsics.cx(), seq.intrinsics.cy())
        } else {
            colour
        };
        let image = DynamicImage::ImageRgb8(colour);
        let depth = if args.no_depth {
            None
        } else {
            Some(read_depth(
                &frame.depth,
                (image.width(), image.height()),
                seq.depth_scale,
            )?)
        };
        let query = Query {
            image: &image,
            depth: depth.as_ref(),
            intrinsics: &seq.intrinsics,
            prior: args.truth_prior.then_some(Prior {
                camera_to_world: frame.camera_to_world,
                radius: DEFAULT_PRIOR_RADIUS,
            }),
        };
        let clock = Instant::now();
        let outcome = localizer.localize(&query);
        seconds += clock.elapsed().as_secs_f64();
        let mut r = ImageResult {
            scene: seq.scene.clone(),
            sequence: seq.name.clone(),
            frame: frame.number,
            localised: false,
            failure: None,
            crop: None,
            inliers: None,
            pose: None,
            translation_error_m: None,
            rotation_error_deg: None,
        };
        match outcome {
            Ok(loc) => {
                let (t, rot) = pose_errors(&loc.camera_to_world, &frame.camera_to_world);
                r.localised = true;
                r.crop = Some(loc.crop);
                r.inliers = Some(loc.registration.inliers);
                r.pose = Some(loc.camera_to_world.to_rows());
                r.translation_error_m = Some(t);
                r.rotation_error_deg = Some(rot);
            }
            Err(e @ (MapError::NotLocalised(_) | MapError::NoCropInFrustum { .. })) => {
                r.failure = Some(e.to_string());
            }
            Err(e) => return Err(about(&frame.colour, e)),
        }
        results.push(r);
        progress.tick(1);
    }
    progress.finish();
    let errors = |scene: Option<&str>| -> Vec<Option<(f64, f64)>> {
        results
            .iter()
            .filter(|r| scene.is_none_or(|s| r.scene == s))
            .map(|r| r.translation_error_m.zip(r.rotation_error_deg))
            .collect()
    };
    let scene_names: BTreeMap<&str, ()> = results.iter().map(|r| (r.scene.as_str(), ())).collect();
    let scenes: Vec<SceneSummary> = scene_names
        .keys()
        .map(|s| SceneSummary {
            scene: s.to_string(),
            summary: summarise(&errors(Some(s))),
        })
        .collect();
    let all = summarise(&errors(None));
    println!(
        "scene       images  localised  median t (cm)  median r (°)  5cm/5° (%)  10cm/10° (%)"
    );
    let row = |name: &str, s: &RelocSummary| {
        let opt =
            |v: Option<f64>, scale: f64| v.map_or("-".to_string(), |v| format!("{:.1}", v * scale));
        println!(
            "{name:<11} {:>6} {:>10} {:>14} {:>13} {:>11.1} {:>13.1}",
            s.images,
            s.localised,
            opt(s.median_translation_m, 100.0),
            opt(s.median_rotation_deg, 1.0),
            100.0 * s.within_5cm_5deg,
            100.0 * s.within_10cm_10deg
        );
    };
    for s in &scenes {
        row(&s.scene, &s.summary);
    }
    row("all", &all);
    eprintln!(
        "localised {} of {} images against {} crops in {:.1} s ({:.2} s per image)",
        all.localised,
        all.images,
        map.crops.len(),
        start.elapsed().as_secs_f64(),
        seconds / all.images as f64
    );
    if let Some(path) = &args.out {
        let out = EvalLocalizeOutput {
            map: args.map.display().to_string(),
            data: args.data.display().to_string(),
            stride: args.stride,
            truth_prior: args.truth_prior,
            top: args.search.top,
            min_inliers: args.search.min_inliers,
            pnp,
            seed: args.search.seed,
            images: results,
            scenes,
            all,
        };
        let json = serde_json::to_string_pretty(&out)?;
        crate::geometry::write_atomic(path, format!("{json}\n").as_bytes())
            .map_err(|e| format!("{}: {e}", path.display()))?;
    }
    Ok(())
}
