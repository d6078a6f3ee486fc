//! `matr demo`: the whole pipeline on a generated scene, in memory, with the shipped weights
//! (`weights/cpu.npz`, embedded in the binary), so it needs no file.
//!
//! The scene is `matr synth --seed S`'s room and `seq-01` path, rendered with the same sensor
//! noise (the same frames, bit for bit): frames 0–24 fused into one fragment in frame 0's camera
//! (docs/conventions.md "Fragment", the fusion of `matr prepare`), and frame [`IMAGE_FRAME`]
//! (five frames after the fragment: a view it was not built from) as the image, with its depth.
//! It is registered as `matr register --depth` would (LO-RANSAC, seed S) and scored against the
//! truth with the paper's metrics (docs/method/11-evaluation.md §11.1): RMSE over the fragment,
//! registered iff < 0.1 m, RRE, RTE, IR (3D, 5 cm), beside the verdict registration gives itself
//! without the truth (docs/verdict.md). stdout gets one JSON object, stderr the same in words,
//! and the picture of [`crate::viz`] goes to `--out`.

use super::CliError;
use super::PnpMode;
use crate::data::prepare::{fuse_views, overlap, FragmentIndex, ImagePoints, FRAMES_PER_FRAGMENT};
use crate::eval::metrics;
use crate::eval::register::register_pair;
use crate::geometry::{Intrinsics, Rigid};
use crate::model::input::screen;
use crate::model::Model;
use crate::synth::{frame_noise_seed, Scene, SensorNoise};
use crate::viz;
use image::DynamicImage;
use rayon::prelude::*;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The shipped cpu-preset weights (weights/README.md: partly trained).
const WEIGHTS: &[u8] = include_bytes!("../../weights/cpu.npz");
const WEIGHTS_NAME: &str = "weights/cpu.npz (embedded)";
/// The image: five frames past the fragment's last.
pub const IMAGE_FRAME: usize = FRAMES_PER_FRAGMENT + 4;
const WIDTH: u32 = 640;
const HEIGHT: u32 = 480;
#[derive(clap::Args, Debug)]
#[command(allow_hyphen_values = true)]
pub struct DemoArgs {
    /// The picture of the registration (PNG; written atomically).
    #[arg(long, default_value = "demo.png")]
    pub out: PathBuf,
    /// Seed of the scene, its camera path, the sensor noise and RANSAC.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// The demo's numbers, stdout's JSON.
#[derive(serde::Serialize)]
struct DemoOutput {
    registered: bool,
    transform: Option<[[f64; 4]; 4]>,
    truth: [[f64; 4]; 4],
    rmse_m: Option<f64>,
    rre_deg: Option<f64>,
    rte_m: Option<f64>,
    inlier_ratio: f64,
    inliers: usize,
    correspondences: usize,
    overlap: f64,
    trusted: bool,
    confidence: f64,
    reason: Option<String>,
    seconds: f64,
}

fn format_pose(t: &Rigid) -> String {
    t.to_rows()
        .iter()
        .map(|r| format!("  [{:9.5} {:9.5} {:9.5} {:9.5}]", r[0], r[1], r[2], r[3]))
        .collect::<Vec<_>>()
        .join("\n")
}

pub fn run(args: &DemoArgs) -> Result<(), CliError> {
    let start = Instant::now();
    let scene = Scene::generate(args.seed);
    let path = scene.camera_path(IMAGE_FRAME + 1);
    let k = Intrinsics::for_size(WIDTH, HEIGHT)?;
    let noise = SensorNoise::default();
    let render = |i: usize| {
        let seed = frame_noise_seed(args.seed, 0, i);
        scene.render_noisy(&path[i], &k, WIDTH, HEIGHT, &noise, seed)
    };
    eprintln!(
        "rendering scene synth-{}: {FRAMES_PER_FRAGMENT} frames for the fragment and frame \
         {IMAGE_FRAME} as the image ({WIDTH}×{HEIGHT})",
        args.seed
    );
    let views: Vec<_> = (0..FRAMES_PER_FRAGMENT)
        .into_par_iter()
        .map(|i| (render(i).1, path[i]))
        .collect();
    let cloud = fuse_views(&views, &k)?;
    let (rgb, depth) = render(IMAGE_FRAME);
    // cloud_to_image = inverse(pose of the image frame) · pose of the fragment's first frame.
    let truth = path[IMAGE_FRAME].inverse().compose(&path[0]);
    let overlap = overlap(
        &ImagePoints::from_depth(&depth, &k),
        &truth.inverse(),
        &FragmentIndex::new(&cloud)?,
    )?;
    let scene_s = start.elapsed().as_secs_f64();

    let model = Model::load_bytes(WEIGHTS, Path::new(WEIGHTS_NAME))?;
    let image = DynamicImage::ImageRgb8(rgb);
    // The checks `matr register` makes of its inputs (a generated scene always passes them).
    screen(&model.preset, &image, &k, &cloud).map_err(|d| format!("generated scene: {d}"))?;
    let params = PnpMode::Lo.params(args.seed);
    let r = register_pair(&model, &image, Some(&depth), &k, &cloud, &params)?;
    let (rule, default_rule) = model.verdict_rule();
    let verdict = rule.judge(&r.features, r.outcome.transform().is_some());
    let estimate = r.outcome.transform();
    let inliers_3d = r
        .correspondences
        .iter()
        .filter(|c| metrics::is_inlier(c, &truth))
        .count();
    let m = r.correspondences.len();
    let inlier_ratio = metrics::inlier_ratio(&r.correspondences, &truth);
    let rmse = estimate.map(|e| metrics::rmse(&r.cloud, &truth, e));
    let rre = estimate.map(|e| metrics::rotation_error_deg(&truth, e));
    let rte = estimate.map(|e| metrics::translation_error(&truth, e));
    let registered = rmse.is_some_and(|v| v < metrics::RR_RMSE);
    viz::write_png(
        &args.out,
        &r.picture(&image, &k, params.threshold_px, &verdict),
    )
    .map_err(|e| format!("{}: {e}", args.out.display()))?;
    let seconds = start.elapsed().as_secs_f64();

    eprintln!(
        "fragment: {} points (frames 0–{}); image frame {IMAGE_FRAME}, overlap {overlap:.2}; \
         scene built in {scene_s:.1} s",
        cloud.len(),
        FRAMES_PER_FRAGMENT - 1
    );
    eprintln!(
        "network ({}, {}): {} correspondences in {:.0} ms; PnP-RANSAC (lo, seed {}): {} inliers \
         in {:.0} ms",
        WEIGHTS_NAME,
        model.preset.name,
        m,
        r.times.total(),
        args.seed,
        r.outcome.inlier_count(),
        r.pnp_ms
    );
    eprintln!("true cloud → camera:\n{}", format_pose(&truth));
    match estimate {
        Some(e) => eprintln!("estimated cloud → camera:\n{}", format_pose(e)),
        None => eprintln!("estimated cloud → camera: none (PnP found no pose)"),
    }
    let or_none = |v: Option<f64>, unit: &str| v.map_or("n/a".into(), |v| format!("{v:.3} {unit}"));
    eprintln!(
        "RRE {}, RTE {}, RMSE {}, IR {:.3} ({inliers_3d} of {m} within 5 cm in 3D)",
        or_none(rre, "deg"),
        or_none(rte, "m"),
        or_none(rmse, "m"),
        inlier_ratio
    );
    if registered {
        eprintln!("registered: RMSE below 0.1 m");
    } else {
        eprintln!(
            "NOT registered (RMSE {} ≥ 0.1 m or no pose): the shipped weights are an early \
             snapshot of a training run that has not learnt unseen places yet \
             (weights/README.md); the pipeline ran end to end",
            or_none(rmse, "m")
        );
    }
    eprintln!(
        "verdict{}: {}",
        if default_rule {
            " (the default rule: these weights carry no calibration)"
        } else {
            ""
        },
        verdict.headline()
    );
    eprintln!("wrote {} in {seconds:.1} s", args.out.display());
    let json = serde_json::to_string(&DemoOutput {
        registered,
        transform: estimate.map(Rigid::to_rows),
        truth: truth.to_rows(),
        rmse_m: rmse,
        rre_deg: rre,
        rte_m: rte,
        inlier_ratio,
        inliers: r.outcome.inlier_count(),
        correspondences: m,
        overlap,
        trusted: verdict.trusted,
        confidence: verdict.confidence,
        reason: verdict.reason.clone(),
        seconds,
    })?;
    println!("{json}");
    Ok(())
}
