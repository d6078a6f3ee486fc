//! `matr prepare` (see CONTRACTS.md): RGB-D sequences → a prepared benchmark folder.

use super::CliError;
use crate::data::prepare::{prepare, DatasetKind, PrepareOptions};
use crate::data::sequence::{find_rgbd_v2_sequences, find_seven_scenes_sequences};
use std::path::PathBuf;
use std::time::Instant;

#[derive(clap::ValueEnum, Clone, Copy, Debug)]
pub enum DatasetArg {
    /// 7-Scenes-style sequences (also SUN3D / 3DMatch RGB-D frames with --no-rescale).
    #[value(name = "7scenes")]
    SevenScenes,
    /// RGB-D Scenes V2 (imgs/scene_XX, pc/XX.pose).
    #[value(name = "rgbdv2")]
    RgbdV2,
}

#[derive(clap::Args, Debug)]
pub struct PrepareArgs {
    /// Dataset layout of --root.
    #[arg(long, value_enum)]
    pub dataset: DatasetArg,
    /// A sequence folder, a scene folder of sequences or a dataset folder of scenes (7scenes);
    /// the folder holding imgs/ and pc/ (rgbdv2).
    #[arg(long)]
    pub root: PathBuf,
    /// Output folder (must not exist unless --force).
    #[arg(long)]
    pub out: PathBuf,
    /// Take every N-th frame as an image (default: the first frame of every 25-frame fragment).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..))]
    pub image_stride: Option<u32>,
    /// Keep pairs with at least this overlap (default 0.5 for 7scenes, 0.3 for rgbdv2).
    #[arg(long)]
    pub min_overlap: Option<f64>,
    /// Do not apply the 7-Scenes 585/525 colour zoom (colour already registered to depth).
    #[arg(long)]
    pub no_rescale: bool,
    /// Replace an existing output folder.
    #[arg(long)]
    pub force: bool,
}

pub fn run(args: &PrepareArgs) -> Result<(), CliError> {
    let start = Instant::now();
    let dataset = match args.dataset {
        DatasetArg::SevenScenes => DatasetKind::SevenScenes,
        DatasetArg::RgbdV2 => DatasetKind::RgbdV2,
    };
    if args.out.exists() && !args.force {
        return Err(format!(
            "{}: already exists (use --force to replace it)",
            args.out.display()
        )
        .into());
    }
    let sequences = match dataset {
        DatasetKind::SevenScenes => find_seven_scenes_sequences(&args.root)?,
        DatasetKind::RgbdV2 => find_rgbd_v2_sequences(&args.root)?,
    };
    let options = PrepareOptions {
        dataset,
        image_stride: args.image_stride.map(|n| n as usize),
        min_overlap: args.min_overlap.unwrap_or(dataset.default_min_overlap()),
        // RGB-D Scenes V2 frames are registered already.
        rescale_colour: dataset == DatasetKind::SevenScenes && !args.no_rescale,
        force: args.force,
    };
    let summary = prepare(&sequences, &args.out, &options)?;
    let splits: Vec<String> = summary
        .pairs_per_split
        .iter()
        .map(|(name, n)| format!("{name} {n}"))
        .collect();
    println!(
        "prepared {}: {} sequences, {} fragments, {} images, {} of {} pairs kept at overlap >= {} ({}) in {:.1} s",
        args.out.display(),
        summary.sequences,
        summary.fragments,
        summary.images,
        summary.pairs,
        summary.pairs_considered,
        options.min_overlap,
        splits.join(", "),
        start.elapsed().as_secs_f64()
    );
    Ok(())
}
