//! `matr synth`: render a procedural indoor RGB-D sequence in the 7-Scenes layout, or with
//! `--rooms N` a dataset folder of N varied rooms (training data).

use std::path::PathBuf;
use std::time::Instant;

use super::CliError;
use crate::geometry::Intrinsics;
use crate::synth::{write_rooms, write_sequence, SensorNoise, SynthConfig, SynthError};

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
    /// Seed of the scene, camera path and noise (with --rooms: of the first room).
    #[arg(long, value_name = "S", default_value_t = 0)]
    pub seed: u64,
    /// Render N varied rooms (seeds S, S+1, ...) into OUT/room-<seed>/, each with its own size,
    /// layout, materials, lighting, camera paths, resolution and focal length.
    #[arg(long, value_name = "N")]
    pub rooms: Option<usize>,
    /// Image width [default: 640; with --rooms, each room's own]; the 585 px focal length of
    /// 640 px scales with it (with --rooms, each room's focal length does).
    #[arg(long, value_name = "PX")]
    pub width: Option<u32>,
    /// Image height [default: 480; with --rooms, each room's own].
    #[arg(long, value_name = "PX")]
    pub height: Option<u32>,
    /// Scene folder name [default: synth-<seed>; not with --rooms].
    #[arg(long)]
    pub scene: Option<String>,
    /// Render clean colour and depth (no sensor noise, no holes, no motion blur).
    #[arg(long)]
    pub no_noise: bool,
    /// Replace existing scene folders.
    #[arg(long)]
    pub force: bool,
}

fn overwrite_hint(e: SynthError) -> CliError {
    match e {
        SynthError::OutputExists(p) => format!(
            "{}: already exists (use --force to replace it)",
            p.display()
        )
        .into(),
        other => other.into(),
    }
}

pub fn run(args: &SynthArgs) -> Result<(), CliError> {
    let start = Instant::now();
    if let Some(rooms) = args.rooms {
        return run_rooms(args, rooms, start);
    }
    let (width, height) = (args.width.unwrap_or(640), args.height.unwrap_or(480));
    let mut config = SynthConfig::new(args.seed);
    config.frames = args.frames;
    config.sequences = args.sequences;
    config.width = width;
    config.height = height;
    config.intrinsics =
        Intrinsics::for_size(width, height).map_err(|e| format!("--width {width}: {e}"))?;
    config.noise = (!args.no_noise).then(SensorNoise::default);
    if let Some(name) = &args.scene {
        config.scene_name = name.clone();
    }
    config.force = args.force;
    config.progress = true;
    let out = write_sequence(&config, &args.out).map_err(overwrite_hint)?;
    eprintln!(
        "wrote {} × {} frames to {}/seq-* in {:.1} s",
        out.sequence_dirs.len(),
        out.frames,
        out.scene_dir.display(),
        start.elapsed().as_secs_f64()
    );
    Ok(())
}

fn run_rooms(args: &SynthArgs, rooms: usize, start: Instant) -> Result<(), CliError> {
    if rooms == 0 {
        return Err("--rooms 0: must be at least 1".into());
    }
    if args.scene.is_some() {
        return Err("--scene cannot be used with --rooms (rooms are named room-<seed>)".into());
    }
    let size = match (args.width, args.height) {
        (None, None) => None,
        (Some(w), Some(h)) => Some((w, h)),
        _ => return Err("--width and --height go together with --rooms".into()),
    };
    let mut template = SynthConfig::new(args.seed);
    template.frames = args.frames;
    template.sequences = args.sequences;
    template.noise = (!args.no_noise).then(SensorNoise::default);
    template.force = args.force;
    template.progress = true;
    let mut count = 0;
    let written = write_rooms(&template, rooms, size, &args.out, |out| {
        count += 1;
        eprintln!(
            "room {count}/{rooms}: {} × {} frames in {} ({:.1} s so far)",
            out.sequence_dirs.len(),
            out.frames,
            out.scene_dir.display(),
            start.elapsed().as_secs_f64()
        );
    })
    .map_err(overwrite_hint)?;
    eprintln!(
        "wrote {} rooms to {} in {:.1} s (prepare with: matr prepare --dataset 7scenes \
         --no-rescale --root {})",
        written.len(),
        args.out.display(),
        start.elapsed().as_secs_f64(),
        args.out.display()
    );
    Ok(())
}
