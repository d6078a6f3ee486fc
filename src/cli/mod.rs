//! The `matr` command line: one file per command, each with its clap arguments and a `run`.
//!
//! Conventions shared by every command: errors are one line naming the culprit (a file, or the
//! flag and its value); human summaries and progress go to stderr, and stdout carries only
//! machine-readable results (`matr pnp`'s JSON). Flag values may start with `-`, so that
//! `--threshold -1` reaches the range check instead of being taken for a flag.

mod calibrate;
mod demo;
mod eval;
mod features;
pub mod info;
mod localize;
mod map;
mod pnp;
mod prepare;
pub mod register;
mod synth;
mod train;

use clap::{Parser, Subcommand};

/// A command failed; the message names the file or argument and the problem.
pub type CliError = Box<dyn std::error::Error + Send + Sync>;

/// How a command that ran ended: `Done` exits 0; `NotTrusted` (`matr register` with a pose the
/// verdict does not trust, docs/verdict.md) exits [`EXIT_NOT_TRUSTED`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Finished {
    Done,
    NotTrusted,
}

/// `matr register`'s exit status when it ran but its verdict does not trust the pose (1 is bad
/// input, 2 a rejected argument).
pub const EXIT_NOT_TRUSTED: i32 = 3;

impl Finished {
    pub fn exit_code(self) -> i32 {
        match self {
            Finished::Done => 0,
            Finished::NotTrusted => EXIT_NOT_TRUSTED,
        }
    }
}

#[derive(Parser, Debug)]
#[command(
    name = "matr",
    version,
    about = "Detection-free image-to-point-cloud registration (2D3D-MATR)"
)]
pub struct Cli {
    /// Worker threads for the parallel parts [default: all cores].
    #[arg(long, global = true, value_name = "N", allow_hyphen_values = true,
          value_parser = clap::value_parser!(u32).range(1..))]
    pub threads: Option<u32>,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Fit the verdict's rule on `matr eval` outputs of unseen scenes; writes calibrated weights.
    Calibrate(calibrate::CalibrateArgs),
    /// Evaluate weights on prepared folders: results.jsonl, corr/, summary.json and the table.
    Eval(eval::EvalArgs),
    /// Localise every held-out image of sequences in a map: median errors, 5 cm / 5°, 10 cm / 10°.
    EvalLocalize(localize::EvalLocalizeArgs),
    /// The whole pipeline on a generated scene with the shipped weights (no files needed).
    Demo(demo::DemoArgs),
    /// Run the network on one pair and write its inputs and every output to one .npz.
    Features(features::FeaturesArgs),
    /// Localise one image in a map: candidate crops, registration, the pose in map coordinates.
    Localize(localize::LocalizeArgs),
    /// Fuse every frame of RGB-D sequences into one coloured map cut into crops (map file + PLY).
    Map(map::MapArgs),
    /// A model's configuration and parameter table, or a check of a weights file.
    Info(info::InfoArgs),
    /// PnP-RANSAC on an (M, 5) correspondence array: row, col, x, y, z.
    Pnp(pnp::PnpArgs),
    /// Register one image against one cloud: the network's correspondences, then PnP-RANSAC.
    Register(register::RegisterArgs),
    /// Build a benchmark folder (metadata.jsonl, images, depths, fragments) from RGB-D sequences.
    Prepare(prepare::PrepareArgs),
    /// Render a procedural indoor RGB-D sequence in the 7-Scenes layout.
    Synth(synth::SynthArgs),
    /// Train a preset on prepared folders (resumable).
    Train(train::TrainArgs),
}

/// The command line parsed. A rejected argument prints one line `matr: <message>` (clap's
/// message without its usage and tips) and exits with clap's status 2; `--help`, `--version`
/// and a bare `matr` print as clap does.
pub fn parse_args() -> Cli {
    use clap::error::ErrorKind;
    Cli::try_parse().unwrap_or_else(|e| {
        if matches!(
            e.kind(),
            ErrorKind::DisplayHelp
                | ErrorKind::DisplayVersion
                | ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand
        ) {
            e.exit()
        }
        eprintln!("matr: {}", first_paragraph(&e.to_string()));
        std::process::exit(e.exit_code())
    })
}

/// The first paragraph of a clap message on one line, without its `error: ` prefix (a missing
/// argument's names are on the lines after the first).
fn first_paragraph(rendered: &str) -> String {
    let lines: Vec<&str> = rendered
        .lines()
        .map(str::trim)
        .take_while(|l| !l.is_empty())
        .collect();
    let text = lines.join(" ");
    text.strip_prefix("error: ").unwrap_or(&text).to_string()
}

pub fn run(cli: Cli) -> Result<Finished, CliError> {
    // The engine reads MATR_SIMD on first use and would fall back to its baseline build on a
    // value it does not know: refuse that here instead.
    autodiff::simd::requested()?;
    if let Some(n) = cli.threads {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n as usize)
            .build_global()
            .map_err(|e| format!("--threads {n}: {e}"))?;
    }
    let done = match cli.command {
        Command::Register(args) => return register::run(&args),
        Command::Calibrate(args) => calibrate::run(&args),
        Command::Eval(args) => eval::run(&args),
        Command::EvalLocalize(args) => localize::run_eval(&args),
        Command::Localize(args) => localize::run(&args),
        Command::Map(args) => map::run(&args),
        Command::Demo(args) => demo::run(&args),
        Command::Features(args) => features::run(&args),
        Command::Info(args) => info::run(&args),
        Command::Pnp(args) => pnp::run(&args),
        Command::Prepare(args) => prepare::run(&args),
        Command::Synth(args) => synth::run(&args),
        Command::Train(args) => train::run(&args),
    };
    done.map(|()| Finished::Done)
}

/// One's own pair as `matr register` and `matr features` take it: the image, its depth if given,
/// the cloud.
pub(crate) struct PairFiles {
    pub image: image::DynamicImage,
    pub depth: Option<crate::geometry::DepthImage>,
    pub cloud: Vec<[f32; 3]>,
}

/// Reads `image`, `depth` (same size) and `cloud`, and refuses degenerate ones for `preset`
/// ([`crate::model::input::screen`]) before any network runs; errors name the file (or
/// `--intrinsics`) in one sentence.
pub(crate) fn read_pair(
    preset: &crate::model::preset::Preset,
    image: &std::path::Path,
    depth: Option<&std::path::Path>,
    cloud: &std::path::Path,
    k: &crate::geometry::Intrinsics,
) -> Result<PairFiles, CliError> {
    use crate::model::input::{screen, Degenerate};
    let decoded = crate::data::colour::read_image(image)?;
    let depth = match depth {
        None => None,
        Some(p) => {
            let d = crate::geometry::DepthImage::read_png(p).map_err(|e| e.to_string())?;
            if (d.width as u32, d.height as u32) != (decoded.width(), decoded.height()) {
                return Err(format!(
                    "{}: the depth is {}×{} but the image {} is {}×{}",
                    p.display(),
                    d.width,
                    d.height,
                    image.display(),
                    decoded.width(),
                    decoded.height()
                )
                .into());
            }
            Some(d)
        }
    };
    let points = crate::geometry::read_cloud(cloud).map_err(|e| e.to_string())?;
    if points.is_empty() {
        return Err(format!("{}: the cloud has no points", cloud.display()).into());
    }
    screen(preset, &decoded, k, &points).map_err(|d| match d {
        Degenerate::Image(why) => format!("{}: {why}", image.display()),
        Degenerate::Cloud(why) => format!("{}: {why}", cloud.display()),
        Degenerate::Intrinsics(why) => format!("--intrinsics: {why}"),
    })?;
    Ok(PairFiles {
        image: decoded,
        depth,
        cloud: points,
    })
}

/// `--intrinsics fx,fy,cx,cy`, validated; the error names the flag and its value.
pub(crate) fn parse_intrinsics(text: &str) -> Result<crate::geometry::Intrinsics, String> {
    let [fx, fy, cx, cy] = parse_intrinsics_values(text)?;
    crate::geometry::Intrinsics::new(fx, fy, cx, cy)
        .map_err(|e| format!("--intrinsics {text:?}: {e}"))
}

/// `--intrinsics fx,fy,cx,cy` as four finite numbers, signs unchecked (`matr prepare` accepts a
/// negative focal length: a mirrored camera axis).
pub(crate) fn parse_intrinsics_values(text: &str) -> Result<[f64; 4], String> {
    let expected = || format!("--intrinsics {text:?}: expected four numbers fx,fy,cx,cy");
    let values: Vec<f64> = text
        .split(',')
        .map(|v| v.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| expected())?;
    match values[..] {
        [fx, fy, cx, cy] if values.iter().all(|v| v.is_finite()) => Ok([fx, fy, cx, cy]),
        _ => Err(expected()),
    }
}

/// `--weights FILE [--preset NAME]` loaded; a file that needs a preset is told to take `--preset`.
pub(crate) fn load_model(
    weights: &std::path::Path,
    preset: Option<&str>,
) -> Result<crate::model::Model, CliError> {
    crate::model::Model::load(weights, preset).map_err(|e| match e {
        crate::model::ModelError::NoConfig { path } => format!(
            "{}: no '{}' entry (a converted checkpoint?): pass --preset NAME",
            path.display(),
            crate::model::weights::CONFIG_ENTRY
        )
        .into(),
        other => other.into(),
    })
}

/// `--pnp` / `--mode`: which PnP-RANSAC runs (docs/method/11-evaluation.md §11.2–§11.3).
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum PnpMode {
    /// LO-RANSAC (8 px, 50 000 samples, confidence 0.9999).
    Lo,
    /// OpenCV `solvePnPRansac(SOLVEPNP_P3P)` semantics (8 px, 50 000 samples, confidence 0.99).
    Reference,
}

impl PnpMode {
    /// The RANSAC settings of this mode with `seed`.
    pub fn params(self, seed: u64) -> crate::pnp::RansacParams {
        let base = match self {
            PnpMode::Lo => crate::pnp::RansacParams::default(),
            PnpMode::Reference => crate::pnp::RansacParams::reference(),
        };
        crate::pnp::RansacParams { seed, ..base }
    }
}
