//! `matr prepare` (see docs/commands.md): RGB-D sequences → a prepared benchmark folder.

use super::CliError;
use crate::data::prepare::{prepare, DatasetKind, PrepareOptions};
use crate::data::sequence::{find_rgbd_v2_sequences, find_seven_scenes_sequences, Sequence};
use crate::data::tum::{
    find_tum_sequences, TumOptions, TumSequence, MAX_GROUND_TRUTH_GAP, TUM_DEPTH_SCALE,
};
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
    /// TUM RGB-D (rgb.txt, depth.txt, groundtruth.txt; colour registered to depth).
    #[value(name = "tum")]
    Tum,
}

#[derive(clap::Args, Debug)]
// Values may start with `-`, so `--min-overlap -0.5` meets the range check instead of
// clap taking it for a flag (see the module doc of `cli`).
#[command(allow_hyphen_values = true)]
pub struct PrepareArgs {
    /// Dataset layout of --root.
    #[arg(long, value_enum)]
    pub dataset: DatasetArg,
    /// A sequence folder, a scene folder of sequences or a dataset folder of scenes (7scenes);
    /// the folder holding imgs/ and pc/ (rgbdv2); a sequence folder or a folder of sequences
    /// (tum).
    #[arg(long)]
    pub root: PathBuf,
    /// Output folder (must not exist unless --force).
    #[arg(long)]
    pub out: PathBuf,
    /// Take every N-th frame as an image (default: the first frame of every 25-frame fragment).
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u32).range(1..))]
    pub image_stride: Option<u32>,
    /// Keep pairs with at least this overlap (default 0.5 for 7scenes and tum, 0.3 for rgbdv2).
    #[arg(long, value_name = "F")]
    pub min_overlap: Option<f64>,
    /// Do not apply the 7-Scenes 585/525 colour zoom (colour already registered to depth).
    #[arg(long)]
    pub no_rescale: bool,
    /// tum: intrinsics "fx,fy,cx,cy" of every sequence (default: a camera-intrinsics.txt in the
    /// sequence folder or its parent, else the dataset's 525,525,319.5,239.5).
    #[arg(long)]
    pub intrinsics: Option<String>,
    /// tum: depth PNG units per metre (default 5000, the Kinect sequences of TUM RGB-D).
    #[arg(long)]
    pub depth_scale: Option<f64>,
    /// Replace an existing output folder.
    #[arg(long)]
    pub force: bool,
}

pub fn run(args: &PrepareArgs) -> Result<(), CliError> {
    let start = Instant::now();
    let dataset = match args.dataset {
        DatasetArg::SevenScenes => DatasetKind::SevenScenes,
        DatasetArg::RgbdV2 => DatasetKind::RgbdV2,
        DatasetArg::Tum => DatasetKind::Tum,
    };
    let min_overlap = args.min_overlap.unwrap_or(dataset.default_min_overlap());
    if !(0.0..=1.0).contains(&min_overlap) {
        return Err(format!("--min-overlap {min_overlap}: must be within [0, 1]").into());
    }
    if args.out.exists() && !args.force {
        return Err(format!(
            "{}: already exists (use --force to replace it)",
            args.out.display()
        )
        .into());
    }
    if dataset != DatasetKind::Tum {
        for (given, flag) in [
            (args.intrinsics.is_some(), "--intrinsics"),
            (args.depth_scale.is_some(), "--depth-scale"),
        ] {
            if given {
                return Err(format!("{flag} applies to --dataset tum only").into());
            }
        }
    }
    let sequences = match dataset {
        DatasetKind::SevenScenes => find_seven_scenes_sequences(&args.root)?,
        DatasetKind::RgbdV2 => find_rgbd_v2_sequences(&args.root)?,
        DatasetKind::Tum => read_tum(args)?,
    };
    let options = PrepareOptions {
        dataset,
        image_stride: args.image_stride.map(|n| n as usize),
        min_overlap,
        // RGB-D Scenes V2 and TUM RGB-D frames are registered already.
        rescale_colour: dataset == DatasetKind::SevenScenes && !args.no_rescale,
        force: args.force,
    };
    let summary = prepare(&sequences, &args.out, &options)?;
    let splits: Vec<String> = summary
        .pairs_per_split
        .iter()
        .map(|(name, n)| format!("{name} {n}"))
        .collect();
    eprintln!(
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

/// Reads the TUM sequences of `--root` and says on stderr, per sequence, how its frames were
/// found and which intrinsics it uses.
fn read_tum(args: &PrepareArgs) -> Result<Vec<Sequence>, CliError> {
    let depth_scale = args.depth_scale.unwrap_or(TUM_DEPTH_SCALE);
    if !(depth_scale.is_finite() && depth_scale > 0.0) {
        return Err(format!("--depth-scale {depth_scale}: expected a positive number").into());
    }
    let options = TumOptions {
        intrinsics: args
            .intrinsics
            .as_deref()
            .map(super::parse_intrinsics)
            .transpose()?,
        depth_scale,
    };
    let sequences = find_tum_sequences(&args.root, &options)?;
    for s in &sequences {
        eprintln!("{}", describe(s));
    }
    Ok(sequences.into_iter().map(|s| s.sequence).collect())
}

fn describe(s: &TumSequence) -> String {
    let seq = &s.sequence;
    let found = if s.from_associations_file {
        format!("{} pairs listed in associations.txt", s.associated)
    } else {
        format!(
            "{} of {} colour and {} depth images associated by timestamp",
            s.associated, s.colour_listed, s.depth_listed
        )
    };
    let k = seq.intrinsics;
    format!(
        "{}: {} frames ({found}; {} dropped: no ground truth within {} ms); depth scale {} per \
         metre; intrinsics {}, {}, {}, {} ({})",
        seq.dir.display(),
        seq.frames.len(),
        s.dropped,
        MAX_GROUND_TRUTH_GAP * 1000.0,
        seq.depth_scale,
        k.fx(),
        k.fy(),
        k.cx(),
        k.cy(),
        s.intrinsics_source
    )
}
