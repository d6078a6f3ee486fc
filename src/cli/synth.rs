//! `matr synth` (see CONTRACTS.md).

use super::CliError;

#[derive(clap::Args, Debug)]
pub struct SynthArgs {}

pub fn run(_args: &SynthArgs) -> Result<(), CliError> {
    Err("`matr synth` is not built yet".into())
}
