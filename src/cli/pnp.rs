//! `matr pnp` (see CONTRACTS.md).

use super::CliError;

#[derive(clap::Args, Debug)]
pub struct PnpArgs {}

pub fn run(_args: &PnpArgs) -> Result<(), CliError> {
    Err("`matr pnp` is not built yet".into())
}
