//! `matr train`: trains a preset on prepared folders (docs/commands.md), resumable.

use super::CliError;
use crate::model::Preset;
use crate::train::{train, TrainOptions};
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
#[command(allow_hyphen_values = true)]
pub struct TrainArgs {
    /// A folder made by `matr prepare` (repeat for several: 7-Scenes, TUM, generated scenes).
    #[arg(long, required = true)]
    pub data: Vec<PathBuf>,
    /// A built-in preset or a preset file.
    #[arg(long)]
    pub preset: String,
    /// Output folder: log.jsonl, checkpoint/, weights.npz.
    #[arg(long)]
    pub out: PathBuf,
    /// Epochs in all (default: the preset's).
    #[arg(long)]
    pub epochs: Option<usize>,
    /// Continue the run in --out from its last checkpoint.
    #[arg(long)]
    pub resume: bool,
    /// Seed of initialisation, order, augmentation and sampling (default: the preset's).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Write a checkpoint at least every this many minutes (and after every epoch).
    #[arg(long, default_value_t = 20.0)]
    pub checkpoint_minutes: f64,
    /// At most this many training pairs per epoch.
    #[arg(long)]
    pub max_pairs: Option<usize>,
    /// Validation pairs evaluated after each epoch.
    #[arg(long, default_value_t = 50)]
    pub val_pairs: usize,
    /// Validate on the last this fraction of every sequence's frames (pairs straddling the cut are
    /// dropped) instead of the prepared splits; e.g. 0.154 holds out redkitchen frames 550–649.
    #[arg(long)]
    pub val_last: Option<f64>,
    /// A prepared folder used only for validation, of scenes never trained on (repeat for
    /// several); validated after every epoch beside the seen-scene split, `best.npz` keeps the
    /// snapshot with the best unseen-scene RR (then IR).
    #[arg(long)]
    pub val_data: Vec<PathBuf>,
    /// Stop with a checkpoint after this many pairs (resume later with --resume).
    #[arg(long)]
    pub stop_after: Option<usize>,
    /// Start a new run from these weights instead of a random initialisation; the optimiser
    /// starts fresh. Their preset may differ in settings that shape no array (input size, point
    /// caps); arrays whose shape changed start from the initialisation (named on stderr); their
    /// neighbour limits are kept unless a point setting differs.
    #[arg(long, conflicts_with = "resume")]
    pub init: Option<PathBuf>,
}

pub fn run(args: &TrainArgs) -> Result<(), CliError> {
    if !(args.checkpoint_minutes.is_finite() && args.checkpoint_minutes >= 0.0) {
        return Err(format!(
            "--checkpoint-minutes {}: expected a non-negative number",
            args.checkpoint_minutes
        )
        .into());
    }
    if let Some(f) = args.val_last {
        if !(f > 0.0 && f < 1.0) {
            return Err(format!("--val-last {f}: expected a fraction between 0 and 1").into());
        }
    }
    let preset = Preset::load(&args.preset)?;
    let opts = TrainOptions {
        data: args.data.clone(),
        epochs: args.epochs.unwrap_or(preset.train.epochs),
        seed: args.seed.unwrap_or(preset.train.seed),
        preset,
        out: args.out.clone(),
        resume: args.resume,
        checkpoint_minutes: args.checkpoint_minutes,
        max_pairs: args.max_pairs,
        val_pairs: args.val_pairs,
        val_last: args.val_last,
        val_data: args.val_data.clone(),
        stop_after: args.stop_after,
        init: args.init.clone(),
    };
    let summary = train(&opts)?;
    eprintln!(
        "{} epochs done: {} steps, {} skipped; weights in {}",
        summary.epochs,
        summary.steps,
        summary.skipped,
        args.out.join("weights.npz").display()
    );
    Ok(())
}
