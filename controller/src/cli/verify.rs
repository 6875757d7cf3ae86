//! `ratectl verify`: applies a calibration (plain or thermal) to a recording and reports the residuals before
//! and after, optionally plotted per step.

use crate::cli::export;
use crate::cli::load_calibration;
use crate::conclude::thermal;
use crate::engine::resume;
use crate::output::{plot, report};
use anyhow::{bail, Result};
use ratectl_procedures::estimate::verify::verify;
use std::path::PathBuf;

/// `ratectl verify RECORDING… --calibration FILE`.
#[derive(clap::Args)]
pub struct VerifyArgs {
    /// A recording; several are the parts of one run, oldest first.
    #[arg(required = true)]
    pub recordings: Vec<PathBuf>,
    #[arg(long, value_name = "FILE")]
    pub calibration: PathBuf,
    #[arg(long)]
    pub json: bool,
    /// Plot each step's residual against its reference input, per axis, before and after (.svg or .png).
    #[arg(long, value_name = "FILE")]
    pub plot: Option<PathBuf>,
}

pub fn verify_cmd(args: VerifyArgs) -> Result<()> {
    let (recs, steps) = resume::read_parts(&args.recordings)?;
    let ver = match export::read_thermal(&args.calibration)? {
        Some(th) => {
            if args.plot.is_some() {
                bail!("--plot takes a plain calibration; a thermal run plots its residuals itself");
            }
            thermal::verify_recording(&recs, &steps, &th)?
        }
        None => {
            let cal = load_calibration(&args.calibration)?;
            if let Some(path) = &args.plot {
                plot::draw_panels(&report::residual_figures(&steps, &cal.model()), 3, path)?;
            }
            verify(&steps, &cal.model())
        }
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&ver)?);
    } else {
        print!("{}", report::verification_table(&ver));
    }
    Ok(())
}
