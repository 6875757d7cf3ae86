//! `ratectl mag-fit`: the ellipsoid fit of magnetometer readings without attitude (hard and soft iron from the
//! field norm), from a CSV.

use anyhow::Result;
use ratectl_procedures::estimate::mag::fit_ellipsoid;

#[derive(clap::Args)]
pub struct MagFitArgs {
    /// CSV of readings, µT, with the header columns mx_ut,my_ut,mz_ut (others are ignored).
    #[arg(long, value_name = "FILE")]
    pub csv: std::path::PathBuf,
    /// The field intensity to scale to, µT; default the station's site field ([site.magnetic]). `mean`: the
    /// mean norm of the readings less the hard iron.
    #[arg(long, value_name = "UT|mean")]
    pub field_ut: Option<String>,
    /// Also write the calibration JSON to this file.
    #[arg(long, short, value_name = "FILE")]
    pub output: Option<std::path::PathBuf>,
    #[arg(long)]
    pub json: bool,
}

/// `ratectl mag-fit --csv FILE`.
pub fn mag_fit_cmd(args: MagFitArgs, cfg: &crate::config::Config) -> Result<()> {
    use anyhow::Context as _;
    let text = std::fs::read_to_string(&args.csv).with_context(|| format!("cannot read {}", args.csv.display()))?;
    let points =
        ratectl_procedures::estimate::mag::read_mag_csv(&text).with_context(|| args.csv.display().to_string())?;
    let field = match args.field_ut.as_deref() {
        None => Some(cfg.site.magnetic.intensity_ut),
        Some("mean") => None,
        Some(v) => match v.parse::<f64>() {
            Ok(f) if f.is_finite() && f > 0.0 => Some(f),
            _ => anyhow::bail!("--field-ut `{v}`: give a positive intensity in µT, or `mean`"),
        },
    };
    let fit = fit_ellipsoid(&points, field).with_context(|| args.csv.display().to_string())?;
    if let Some(out) = &args.output {
        std::fs::write(out, serde_json::to_string_pretty(&fit.calibration)?)
            .with_context(|| format!("cannot write {}", out.display()))?;
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&fit)?);
    } else {
        let c = &fit.calibration;
        println!(
            "ellipsoid fit of {} readings (field {:.3} µT, {}):",
            fit.points, fit.field_ut, fit.field_source
        );
        println!(
            "  hard iron µT  {:>10.4} {:>10.4} {:>10.4}",
            c.hard_iron_ut[0], c.hard_iron_ut[1], c.hard_iron_ut[2]
        );
        for (r, row) in c.soft_iron.iter().enumerate() {
            println!(
                "  soft iron {}   {:>10.6} {:>10.6} {:>10.6}",
                r + 1,
                row[0],
                row[1],
                row[2]
            );
        }
        println!(
            "  norm residual RMS {:.4} µT, max {:.4} µT; the alignment to the accelerometers is not observable \
             without attitude",
            fit.norm_residual_rms_ut, fit.norm_residual_max_ut
        );
    }
    Ok(())
}
