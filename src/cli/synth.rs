//! `matr synth`: render a procedural indoor RGB-D sequence in the 7-Scenes layout.

use std::path::PathBuf;
use std::time::Instant;

use super::CliError;
use crate::geometry::Intrinsics;
use crate::synth::{write_sequence, SensorNoise, SynthConfig, SynthError};

#[derive(clap::Args, Debug)]
// Values may start with `-`, so `--frames -2` meets the range check instead of
// clap taking it for a flag (see the module doc of `cli`).
#[command(allow_hyphen_values = true)]
pub struct SynthArgs {
    /// Output folder; frames go to OUT/<scene>/seq-01, K to OUT/<scene>/camera-intrinsics.txt.
    #[arg(long)]
    pub out: PathBuf,
    /// Frames per sequence (30 Hz-like spacing).
    #[arg(long, value_name = "N", default_value_t = 100)]
    pub frames: usize,
    /// Sequences (seq-01, seq-02, ...), each along its own camera path through the same room.
    #[arg(long, value_name = "N", default_value_t = 1)]
    pub sequences: usize,
    /// Seed of the scene, camera path and noise.
    #[arg(long, value_name = "S", default_value_t = 0)]
    pub seed: u64,
    /// Image width; the 585 px focal length of 640 px scales with it.
    #[arg(long, value_name = "PX", default_value_t = 640)]
    pub width: u32,
    /// Image height.
    #[arg(long, value_name = "PX", default_value_t = 480)]
    pub height: u32,
    /// Scene folder name [default: synth-<seed>].
    #[arg(long)]
    pub scene: Option<String>,
    /// Render clean colour and depth (no sensor noise, no holes).
    #[arg(long)]
    pub no_noise: bool,
    /// Replace an existing scene folder.
    #[arg(long)]
    pub force: bool,
}

pub fn run(args: &SynthArgs) -> Result<(), CliError> {
    let mut config = SynthConfig::new(args.seed);
    config.frames = args.frames;
    config.sequences = args.sequences;
    config.width = args.width;
    config.height = args.height;
    config.intrinsics = Intrinsics::for_size(args.width, args.height)
        .map_err(|e| format!("--width {}: {e}", args.width))?;
    config.noise = (!args.no_noise).then(SensorNoise::default);
    if let Some(name) = &args.scene {
        config.scene_name = name.clone();
    }
    config.force = args.force;
    config.progress = true;
    let start = Instant::now();
    let out = write_sequence(&config, &args.out).map_err(|e| -> CliError {
        match e {
            SynthError::OutputExists(p) => format!(
                "{}: already exists (use --force to replace it)",
                p.display()
            )
            .into(),
            other => other.into(),
        }
    })?;
    eprintln!(
        "wrote {} × {} frames to {}/seq-* in {:.1} s",
        out.sequence_dirs.len(),
        out.frames,
        out.scene_dir.display(),
        start.elapsed().as_secs_f64()
    );
    Ok(())
}
