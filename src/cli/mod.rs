//! The `matr` command line: one file per command, each with its clap arguments and a `run`.

pub mod info;
mod pnp;
mod prepare;
mod synth;

use clap::{Parser, Subcommand};

/// A command failed; the message names the file or argument and the problem.
pub type CliError = Box<dyn std::error::Error + Send + Sync>;

#[derive(Parser, Debug)]
#[command(
    name = "matr",
    version,
    about = "Detection-free image-to-point-cloud registration (2D3D-MATR)"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// A model's configuration and parameter table, or a check of a weights file.
    Info(info::InfoArgs),
    /// PnP-RANSAC on an (M, 5) correspondence array: row, col, x, y, z.
    Pnp(pnp::PnpArgs),
    /// Build a benchmark folder (metadata.jsonl, images, depths, fragments) from RGB-D sequences.
    Prepare(prepare::PrepareArgs),
    /// Render a procedural indoor RGB-D sequence in the 7-Scenes layout.
    Synth(synth::SynthArgs),
}

pub fn run(cli: Cli) -> Result<(), CliError> {
    match cli.command {
        Command::Info(args) => info::run(&args),
        Command::Pnp(args) => pnp::run(&args),
        Command::Prepare(args) => prepare::run(&args),
        Command::Synth(args) => synth::run(&args),
    }
}
