//! `matr map` (docs/commands.md): every frame of RGB-D sequences (read by any reader of
//! `matr prepare`) fused into one coloured world cloud and cut into crops ([`crate::map`]); writes the map file `--out MAP`
//! and, beside it, the cloud as a binary PLY with colour (`MAP` with the extension `.ply`), both
//! atomically and only once the whole map is built. stdout gets nothing; stderr the progress and
//! one summary line.

use super::prepare::{read_sequences, DatasetArg, ReaderArgs};
use super::CliError;
use crate::data::prepare::refuse_zoom_of_registered_colour;
use crate::map::build::{build_map, BuildOptions};
use crate::map::file::write_map;
use crate::map::{DEFAULT_CROP_SIZE, DEFAULT_VOXEL};
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(clap::Args, Debug)]
#[command(allow_hyphen_values = true)]
pub struct MapArgs {
    /// The sequences, laid out as --dataset says (7scenes: a sequence folder, a scene folder of
    /// sequences or a dataset folder of scenes; the other layouts as `matr prepare --root`).
    #[arg(long)]
    pub data: PathBuf,
    /// Dataset layout of --data, with the flags of its reader as `matr prepare` takes them.
    #[arg(long, value_enum, default_value = "7scenes")]
    pub dataset: DatasetArg,
    #[command(flatten)]
    pub reader: ReaderArgs,
    /// The map file to write; the coloured PLY goes beside it (same name, extension .ply).
    #[arg(long)]
    pub out: PathBuf,
    /// Voxel size of the map, metres.
    #[arg(long, default_value_t = DEFAULT_VOXEL)]
    pub voxel: f64,
    /// Side of the crops (cubes on a grid of half that step), metres.
    #[arg(long, default_value_t = DEFAULT_CROP_SIZE)]
    pub crop_size: f64,
    /// Leave the last fraction F of every sequence's frames out of the map (to localise them
    /// with `matr eval-localize`).
    #[arg(long, value_name = "F")]
    pub hold_out_last: Option<f64>,
    /// Replace existing output files.
    #[arg(long)]
    pub force: bool,
}

/// Where `matr map --out MAP` writes the PLY: MAP with the extension `.ply`.
pub fn ply_path(out: &Path) -> PathBuf {
    out.with_extension("ply")
}

pub fn run(args: &MapArgs) -> Result<(), CliError> {
    let start = Instant::now();
    let ply = ply_path(&args.out);
    if ply == args.out {
        return Err(format!(
            "--out {}: the PLY is written beside the map as MAP.ply; name the map otherwise \
             (e.g. room.map)",
            args.out.display()
        )
        .into());
    }
    for path in [&args.out, &ply] {
        if path.exists() && !args.force {
            return Err(format!(
                "{}: already exists (use --force to replace it)",
                path.display()
            )
            .into());
        }
    }
    let sequences = read_sequences(args.dataset, &args.data, &args.reader)?;
    let rescale_colour = args.reader.rescale_colour(args.dataset);
    if rescale_colour {
        refuse_zoom_of_registered_colour(&sequences)?;
    }
    let options = BuildOptions {
        voxel: args.voxel,
        crop_size: args.crop_size,
        rescale_colour,
        hold_out_last: args.hold_out_last,
    };
    let map = build_map(&sequences, &options)?;
    let fused = Instant::now();
    crate::geometry::cloud_io::write_ply_coloured(&ply, &map.points, &map.colours)?;
    write_map(&args.out, &map)?;
    let mut sizes: Vec<usize> = map.crops.iter().map(|c| c.points.len()).collect();
    sizes.sort_unstable();
    let median = sizes.get(sizes.len() / 2).copied().unwrap_or(0);
    eprintln!(
        "mapped {}: {} sequences, {} frames, {} points at {} m, {} crops of {} m (median {} \
         points) in {:.1} s (writing {:.1} s); wrote {} and {}",
        args.data.display(),
        sequences.len(),
        map.frames.len(),
        map.points.len(),
        map.voxel,
        map.crops.len(),
        map.crop_size,
        median,
        start.elapsed().as_secs_f64(),
        fused.elapsed().as_secs_f64(),
        args.out.display(),
        ply.display()
    );
    Ok(())
}
