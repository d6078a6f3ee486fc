//! `matr prepare` (see docs/commands.md): RGB-D sequences → a prepared benchmark folder.

use super::CliError;
use crate::data::poses::{
    read_poses_sequence, Matching, PoseDirection, PoseFormat, PosesOptions, PosesSequence,
    POSES_DEPTH_SCALE,
};
use crate::data::prepare::{prepare, DatasetKind, PrepareOptions};
use crate::data::sequence::AxisMirror;
use crate::data::sequence::{find_rgbd_v2_sequences, find_seven_scenes_sequences, Sequence};
use crate::data::tum::{
    find_tum_sequences, TumOptions, TumSequence, GROUND_TRUTH, MAX_GROUND_TRUTH_GAP,
    TUM_DEPTH_SCALE,
};
use std::path::{Path, PathBuf};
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
    /// A capture of your own: an image folder, a depth folder, a pose per line and a K file.
    #[value(name = "poses")]
    Poses,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug)]
pub enum MatchArg {
    /// images/NAME.* with depth/NAME.png.
    Stem,
    /// The n-th image with the n-th depth file (name order, digit runs as numbers).
    Order,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug)]
pub enum PosesFormatArg {
    /// 16 numbers (row-major 4x4) or 12 (3x4) per line.
    Matrix,
    /// `timestamp tx ty tz qx qy qz qw` per line.
    Tum,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug)]
pub enum PoseDirectionArg {
    CameraToWorld,
    WorldToCamera,
}

/// How RGB-D sequences are read: the flags of each reader of `matr prepare`, shared by the
/// commands that read raw sequences (`matr map`, `matr eval-localize`).
#[derive(clap::Args, Debug)]
pub struct ReaderArgs {
    /// Do not apply the 7-Scenes 585/525 colour zoom (colour already registered to depth).
    #[arg(long)]
    pub no_rescale: bool,
    /// tum, poses: intrinsics "fx,fy,cx,cy"; a negative focal length mirrors that axis (tum
    /// default: a camera-intrinsics.txt in the sequence folder or its parent, else
    /// 525,525,319.5,239.5; poses default: the --intrinsics-file).
    #[arg(long)]
    pub intrinsics: Option<String>,
    /// tum, poses: depth PNG units per metre (default 5000 for tum, 1000 for poses).
    #[arg(long)]
    pub depth_scale: Option<f64>,
    /// tum: the ground-truth file of each sequence folder.
    #[arg(long, value_name = "NAME")]
    pub ground_truth: Option<String>,
    /// poses: the image folder, relative to the root folder.
    #[arg(long, value_name = "DIR")]
    pub images: Option<PathBuf>,
    /// poses: the depth folder, relative to the root folder.
    #[arg(long, value_name = "DIR")]
    pub depths: Option<PathBuf>,
    /// poses: the pose file (one pose per image, in name order), relative to the root folder.
    #[arg(long, value_name = "FILE")]
    pub poses: Option<PathBuf>,
    /// poses: the 3x3 K file, relative to the root folder (read without --intrinsics).
    #[arg(long, value_name = "FILE")]
    pub intrinsics_file: Option<PathBuf>,
    /// poses: pair depth files with images by file stem or by rank (default stem).
    #[arg(long = "match", value_enum)]
    pub matching: Option<MatchArg>,
    /// poses: the layout of a pose line (default matrix).
    #[arg(long, value_enum)]
    pub poses_format: Option<PosesFormatArg>,
    /// poses: which way the poses map (default camera-to-world).
    #[arg(long, value_enum)]
    pub pose_direction: Option<PoseDirectionArg>,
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
    #[command(flatten)]
    pub reader: ReaderArgs,
    /// Replace an existing output folder.
    #[arg(long)]
    pub force: bool,
}

impl DatasetArg {
    pub fn kind(self) -> DatasetKind {
        match self {
            DatasetArg::SevenScenes => DatasetKind::SevenScenes,
            DatasetArg::RgbdV2 => DatasetKind::RgbdV2,
            DatasetArg::Tum => DatasetKind::Tum,
            DatasetArg::Poses => DatasetKind::Poses,
        }
    }
}

impl ReaderArgs {
    /// Whether colour gets the 7-Scenes zoom: 7-Scenes without `--no-rescale` (the other
    /// datasets' colour is registered to depth already).
    pub fn rescale_colour(&self, dataset: DatasetArg) -> bool {
        dataset.kind() == DatasetKind::SevenScenes && !self.no_rescale
    }
}

/// The sequences under `root` as `dataset` lays them out, read with `reader`'s flags (a flag
/// of another reader is refused); the TUM and own-capture readers say on stderr what they found.
pub fn read_sequences(
    dataset: DatasetArg,
    root: &Path,
    reader: &ReaderArgs,
) -> Result<Vec<Sequence>, CliError> {
    let kind = dataset.kind();
    let args = reader;
    let reader_flags = [
        (args.intrinsics.is_some(), "--intrinsics", "tum or poses"),
        (args.depth_scale.is_some(), "--depth-scale", "tum or poses"),
        (args.ground_truth.is_some(), "--ground-truth", "tum"),
        (args.images.is_some(), "--images", "poses"),
        (args.depths.is_some(), "--depths", "poses"),
        (args.poses.is_some(), "--poses", "poses"),
        (args.intrinsics_file.is_some(), "--intrinsics-file", "poses"),
        (args.matching.is_some(), "--match", "poses"),
        (args.poses_format.is_some(), "--poses-format", "poses"),
        (args.pose_direction.is_some(), "--pose-direction", "poses"),
    ];
    for (given, flag, datasets) in reader_flags {
        let applies = match kind {
            DatasetKind::Tum => datasets.contains("tum"),
            DatasetKind::Poses => datasets.contains("poses"),
            DatasetKind::SevenScenes | DatasetKind::RgbdV2 => false,
        };
        if given && !applies {
            return Err(format!("{flag} applies to --dataset {datasets} only").into());
        }
    }
    Ok(match kind {
        DatasetKind::SevenScenes => find_seven_scenes_sequences(root)?,
        DatasetKind::RgbdV2 => find_rgbd_v2_sequences(root)?,
        DatasetKind::Tum => read_tum(root, args)?,
        DatasetKind::Poses => read_poses(root, args)?,
    })
}

pub fn run(args: &PrepareArgs) -> Result<(), CliError> {
    let start = Instant::now();
    let dataset = args.dataset.kind();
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
    let sequences = read_sequences(args.dataset, &args.root, &args.reader)?;
    let options = PrepareOptions {
        dataset,
        image_stride: args.image_stride.map(|n| n as usize),
        min_overlap,
        // RGB-D Scenes V2 and TUM RGB-D frames are registered already.
        rescale_colour: args.reader.rescale_colour(args.dataset),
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

/// `--depth-scale`, or `default`; a positive number.
fn depth_scale(args: &ReaderArgs, default: f64) -> Result<f64, CliError> {
    let depth_scale = args.depth_scale.unwrap_or(default);
    if !(depth_scale.is_finite() && depth_scale > 0.0) {
        return Err(format!("--depth-scale {depth_scale}: expected a positive number").into());
    }
    Ok(depth_scale)
}

/// `--intrinsics` as four numbers, signs unchecked.
fn intrinsics_values(args: &ReaderArgs) -> Result<Option<[f64; 4]>, CliError> {
    Ok(args
        .intrinsics
        .as_deref()
        .map(super::parse_intrinsics_values)
        .transpose()?)
}

/// ", y axis mirrored (fy < 0)" and the like, or nothing.
fn describe_mirror(mirror: &AxisMirror) -> String {
    match (mirror.x, mirror.y) {
        (false, false) => String::new(),
        (true, false) => "; fx < 0: x axis mirrored".into(),
        (false, true) => "; fy < 0: y axis mirrored".into(),
        (true, true) => "; fx, fy < 0: x and y axes mirrored".into(),
    }
}

/// Reads the capture of `root` and says on stderr what was found.
fn read_poses(root: &Path, args: &ReaderArgs) -> Result<Vec<Sequence>, CliError> {
    let options = PosesOptions {
        images: args.images.clone().unwrap_or_else(|| "images".into()),
        depths: args.depths.clone().unwrap_or_else(|| "depth".into()),
        poses: args.poses.clone().unwrap_or_else(|| "poses.txt".into()),
        intrinsics_file: args
            .intrinsics_file
            .clone()
            .unwrap_or_else(|| "K.txt".into()),
        intrinsics: intrinsics_values(args)?,
        depth_scale: depth_scale(args, POSES_DEPTH_SCALE)?,
        matching: match args.matching.unwrap_or(MatchArg::Stem) {
            MatchArg::Stem => Matching::Stem,
            MatchArg::Order => Matching::Order,
        },
        format: match args.poses_format.unwrap_or(PosesFormatArg::Matrix) {
            PosesFormatArg::Matrix => PoseFormat::Matrix,
            PosesFormatArg::Tum => PoseFormat::Tum,
        },
        direction: match args
            .pose_direction
            .unwrap_or(PoseDirectionArg::CameraToWorld)
        {
            PoseDirectionArg::CameraToWorld => PoseDirection::CameraToWorld,
            PoseDirectionArg::WorldToCamera => PoseDirection::WorldToCamera,
        },
    };
    let capture = read_poses_sequence(root, &options)?;
    eprintln!("{}", describe_poses(&capture, &options));
    Ok(vec![capture.sequence])
}

fn describe_poses(s: &PosesSequence, options: &PosesOptions) -> String {
    let seq = &s.sequence;
    let k = seq.intrinsics;
    let source = match &s.intrinsics_file {
        Some(path) => format!("from {}", path.display()),
        None => "from --intrinsics".into(),
    };
    let unmatched = match s.unmatched_depths {
        0 => String::new(),
        n => format!(" ({n} depth files without an image)"),
    };
    format!(
        "{}: {} frames{unmatched}, depth matched by {}, poses {} {}; depth scale {} per \
         metre; intrinsics {}, {}, {}, {} ({source}){}",
        seq.dir.display(),
        seq.frames.len(),
        match options.matching {
            Matching::Stem => "file stem",
            Matching::Order => "order",
        },
        match options.format {
            PoseFormat::Matrix => "as matrices",
            PoseFormat::Tum => "as TUM lines",
        },
        match options.direction {
            PoseDirection::CameraToWorld => "camera-to-world",
            PoseDirection::WorldToCamera => "world-to-camera",
        },
        seq.depth_scale,
        k.fx(),
        k.fy(),
        k.cx(),
        k.cy(),
        describe_mirror(&s.mirror)
    )
}

/// Reads the TUM sequences of `root` and says on stderr, per sequence, how its frames were
/// found and which intrinsics it uses.
fn read_tum(root: &Path, args: &ReaderArgs) -> Result<Vec<Sequence>, CliError> {
    let options = TumOptions {
        intrinsics: intrinsics_values(args)?,
        depth_scale: depth_scale(args, TUM_DEPTH_SCALE)?,
        ground_truth: args
            .ground_truth
            .clone()
            .unwrap_or_else(|| GROUND_TRUTH.into()),
    };
    let sequences = find_tum_sequences(root, &options)?;
    for s in &sequences {
        eprintln!("{}", describe(s));
    }
    Ok(sequences.into_iter().map(|s| s.sequence).collect())
}

fn describe(s: &TumSequence) -> String {
    let seq = &s.sequence;
    let found = if s.from_associations_file {
        let order = if s.associations_swapped {
            ", depth first"
        } else {
            ""
        };
        format!("{} pairs listed in associations.txt{order}", s.associated)
    } else {
        format!(
            "{} of {} colour and {} depth images associated by timestamp",
            s.associated, s.colour_listed, s.depth_listed
        )
    };
    let k = seq.intrinsics;
    format!(
        "{}: {} frames ({found}; {} dropped: no ground truth within {} ms); depth scale {} per \
         metre; intrinsics {}, {}, {}, {} ({}){}",
        seq.dir.display(),
        seq.frames.len(),
        s.dropped,
        MAX_GROUND_TRUTH_GAP * 1000.0,
        seq.depth_scale,
        k.fx(),
        k.fy(),
        k.cx(),
        k.cy(),
        s.intrinsics_source,
        describe_mirror(&s.mirror)
    )
}
