//! `ratectl export`: a calibration in the formats other tools load. (Being written.)

use anyhow::{bail, Result};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct ExportArgs {
    /// The calibration JSON.
    pub calibration: PathBuf,
}

pub fn export(_args: ExportArgs) -> Result<()> {
    bail!("export is not built yet")
}
