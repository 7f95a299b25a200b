//! `adacrop demo` (being written).

/// Arguments.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Run the subcommand.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`adacrop demo` is not implemented yet")
}
