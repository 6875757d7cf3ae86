//! `ratectl apply`: a compensated copy of a recording or CSV. (Being written.)

use crate::config::Config;
use anyhow::{bail, Result};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct ApplyArgs {
    /// A recording or CSV file.
    pub input: PathBuf,
}

pub fn apply(_args: ApplyArgs, _cfg: &Config) -> Result<()> {
    bail!("apply is not built yet")
}
