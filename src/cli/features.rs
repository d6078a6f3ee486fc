//! `matr features`: runs the network on one pair and writes one `.npz` with the exact inputs it
//! saw and every output, so anyone can hold matr against another implementation. The arrays are
//! listed in the README ("`matr features` output").

use super::CliError;
use crate::data::sequence::read_pose_txt;
use crate::model::dump::pair_arrays;
use crate::model::input::prepare;
use crate::model::npz;
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
#[command(allow_hyphen_values = true)]
pub struct FeaturesArgs {
    /// A weights file (.npz); its own preset unless --preset is given.
    #[arg(long)]
    pub weights: PathBuf,
    /// A built-in preset or a preset file (needed for weights without `matr_config`).
    #[arg(long)]
    pub preset: Option<String>,
    /// The image (PNG or JPEG, any colour type); resized to the preset's size when it differs.
    #[arg(long)]
    pub image: PathBuf,
    /// Its depth (16-bit PNG, mm, same size). Without it every image patch counts as valid for
    /// matching (the reference always masks patches by depth) and no overlaps or losses exist.
    #[arg(long)]
    pub depth: Option<PathBuf>,
    /// The point cloud (.ply, .npy or .pcd), metres.
    #[arg(long)]
    pub cloud: PathBuf,
    /// Intrinsics of the image as given, "fx,fy,cx,cy" (scaled with any resize).
    #[arg(long)]
    pub intrinsics: String,
    /// Ground truth cloud → camera, a 4×4 text matrix: adds overlaps and both losses.
    #[arg(long)]
    pub pose: Option<PathBuf>,
    /// Neighbour limits "a,b,c,d" (for weights without calibrated ones; default: the weights',
    /// else the preset's).
    #[arg(long)]
    pub limits: Option<String>,
    /// Seed of the fine loss's sampling of ground-truth pairs.
    #[arg(long, default_value_t = 7351)]
    pub seed: u64,
    /// Output `.npz` (written atomically).
    #[arg(long)]
    pub out: PathBuf,
}

fn parse_limits(text: &str) -> Result<Vec<usize>, CliError> {
    let bad = || format!("--limits {text:?}: expected four positive integers a,b,c,d");
    let v: Vec<usize> = text
        .split(',')
        .map(|s| s.trim().parse())
        .collect::<Result<_, _>>()
        .map_err(|_| bad())?;
    if v.len() != 4 || v.contains(&0) {
        return Err(bad().into());
    }
    Ok(v)
}

pub fn run(args: &FeaturesArgs) -> Result<(), CliError> {
    let k = super::parse_intrinsics(&args.intrinsics)?;
    let limits = args.limits.as_deref().map(parse_limits).transpose()?;
    let model = super::load_model(&args.weights, args.preset.as_deref())?;
    let limits = limits.unwrap_or_else(|| model.limits().to_vec());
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
    let pose = args
        .pose
        .as_ref()
        .map(|p| read_pose_txt(p).map_err(|e| e.to_string()))
        .transpose()?;
    let prepared = prepare(&model.preset, &image, depth.as_ref(), &k, &cloud, &limits)
        .map_err(|e| format!("{}: {e}", args.image.display()))?;
    if let Some(note) = prepared.image.resize_note() {
        eprintln!("{note}");
    }
    let dump = pair_arrays(&model, &prepared, &limits, pose, args.seed)?;
    eprintln!(
        "{} coarse pairs, {} fine correspondences",
        dump.coarse_pairs, dump.correspondences
    );
    match dump.losses {
        Some(Some((coarse, fine))) => eprintln!("coarse loss {coarse:.6}, fine loss {fine:.6}"),
        Some(None) => eprintln!(
            "no loss: a circle loss has no row or column with both a positive and a negative"
        ),
        None => {}
    }
    npz::write(&args.out, &dump.arrays)?;
    eprintln!(
        "wrote {} arrays to {}",
        dump.arrays.len(),
        args.out.display()
    );
    Ok(())
}
