//! `matr prepare` (see CONTRACTS.md).

use super::CliError;

#[derive(clap::Args, Debug)]
pub struct PrepareArgs {}

pub fn run(_args: &PrepareArgs) -> Result<(), CliError> {
    Err("`matr prepare` is not built yet".into())
}
