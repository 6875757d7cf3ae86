//! `ratectl procedure plan`: what a procedure will achieve and how long it takes, before anything moves.

use crate::cli::fit::{self as fitting, FitArgs};
use crate::config::Config;
use anyhow::{bail, Context as _, Result};
use ratectl_procedures::estimate::fit::{FitOptions, FixtureTilt};
use ratectl_procedures::estimate::uncertainty::NoiseModel;
use ratectl_procedures::geometry::cube::Cube;
use ratectl_procedures::model::profile::ImuProfile;
use ratectl_procedures::procedure::plan::{self, Plan, Table};
use ratectl_procedures::procedure::timing::SettleModel;
use ratectl_procedures::procedure::Procedure;
use std::fmt::Write as _;

#[derive(clap::Args, Debug)]
pub struct PlanArgs {
    /// A built-in name (thesis, six-position, ...) or a TOML file.
    pub name: String,
    /// Dwell this long at every step instead of the procedure's own dwell.
    #[arg(long, value_name = "S", conflicts_with = "target")]
    pub dwell_s: Option<f64>,
    /// Reorder the steps to lower the predicted σ, within the table limits.
    #[arg(long)]
    pub optimize_order: bool,
    /// With --optimize-order: the reordered procedure may take at most this many times as long.
    #[arg(long, value_name = "RATIO", default_value_t = 1.5, requires = "optimize_order")]
    pub max_time_ratio: f64,
    /// Find the dwell at which a parameter (or a group) reaches this σ, e.g. `gyroscope.scale_factor_ppm=5`.
    #[arg(long, value_name = "NAME=SIGMA")]
    pub target: Option<String>,
    /// Plan for a table of this many axes (1, 2 or 3): what it cannot reach becomes a re-mount by hand.
    #[arg(long, value_name = "N", default_value_t = 3, value_parser = clap::value_parser!(u8).range(1..=3))]
    pub table_axes: u8,
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub fit: FitArgs,
}

/// The noise model for a plan: the one given, else [`default_noise`].
pub fn plan_noise(args: &FitArgs) -> Result<NoiseModel> {
    Ok(fitting::noise_model(args, None)?.unwrap_or_else(default_noise))
}

/// The default simulated IMU's noise (thesis Table 7), for plans made without one.
pub fn default_noise() -> NoiseModel {
    fitting::noise_from_profile(
        &ImuProfile::default(),
        "the default IMU profile (thesis Table 7); give --imu-profile or --noise for yours",
    )
    .expect("the default profile has noise")
}

pub fn table(cfg: &Config) -> Table {
    Table {
        limits: cfg.limits,
        start_deg: [0.0; 3],
        settle: SettleModel::default(),
    }
}

pub fn plan_cmd(args: PlanArgs, cfg: &Config) -> Result<()> {
    let p = crate::cli::procedure::load(&args.name, args.dwell_s, args.table_axes, cfg)?;
    let remounts = p.remounts(&cfg.context()).len();
    if remounts > 0 && args.optimize_order {
        bail!(
            "--optimize-order: procedure '{}' on a {}-axis table re-mounts the IMU by hand {remounts} time(s), \
             grouped by placement; reordering would undo that",
            p.name,
            args.table_axes
        );
    }
    let noise = plan_noise(&args.fit)?;
    let source = noise.source.clone();
    let mut opts = fitting::options(&args.fit, Some(noise), cfg.site, p.sample_rate_hz)?;
    opts.fixture = fixture_tilt(&p, cfg);
    let t = table(cfg);
    let mut dwell_s = p
        .steps
        .first()
        .map_or(0.0, |s| s.dwell_samples as f64 / p.sample_rate_hz);
    let base = plan::plan(&p, &t, &opts).with_context(|| format!("procedure '{}'", p.name))?;
    let mut result = if args.optimize_order {
        plan::optimize_order(&p, &t, &opts, args.max_time_ratio)?
    } else {
        base.clone()
    };
    if let Some(target) = &args.target {
        let (name, value) = target
            .split_once('=')
            .with_context(|| format!("--target '{target}': expected NAME=SIGMA, e.g. gyroscope.scale_factor_ppm=5"))?;
        let value: f64 = value
            .trim()
            .parse()
            .with_context(|| format!("--target '{target}': '{value}' is not a number"))?;
        let q = plan::reordered(&p, &result.order)?;
        let (d, pl) = plan::dwell_for_target(&q, &t, &opts, name.trim(), value)?;
        dwell_s = d;
        result = pl;
    }
    if result
        .sigma
        .as_calibration()
        .named_values()
        .iter()
        .any(|(_, v)| !v.is_finite())
    {
        bail!("the prediction is not finite: check the noise model ({source})");
    }
    if args.json {
        let doc = serde_json::json!({
            "sigma": result.sigma,
            "duration_s": result.schedule.duration_s,
            "minimum_s": result.schedule.minimum_s,
            "dwell_s": dwell_s,
            "steps": result.order,
            "table_axes": args.table_axes,
            "remounts": remounts,
            "squareness_arcsec": opts.fixture.as_ref().map(|_| cfg.cube.unwrap_or(Cube::NOMINAL).squareness_arcsec),
            "estimator": opts.estimator,
            "noise_model": source,
        });
        println!("{}", serde_json::to_string_pretty(&doc)?);
    } else {
        print!(
            "{}",
            text(
                &p.name,
                &result,
                (args.optimize_order).then_some(&base),
                dwell_s,
                &source,
                &opts
            )
        );
        if remounts > 0 {
            let cube = cfg.cube.unwrap_or(Cube::NOMINAL);
            println!(
                "{remounts} operator step(s): the IMU re-mounted by hand in its cube (the duration leaves out the \
                 operator's time); cube squareness {} arcsec 1σ{} in σ",
                cube.squareness_arcsec,
                if cfg.cube.is_none() {
                    " (no [cube] in the station configuration)"
                } else {
                    ""
                }
            );
        }
    }
    Ok(())
}

/// The cube's squareness for the fit of procedure `p`, where it re-mounts the IMU.
pub fn fixture_tilt(p: &Procedure, cfg: &Config) -> Option<FixtureTilt> {
    ratectl_procedures::procedure::adapt::fixture_tilt(p, &cfg.cube.unwrap_or(Cube::NOMINAL))
}

fn text(name: &str, r: &Plan, base: Option<&Plan>, dwell_s: f64, source: &str, opts: &FitOptions) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "procedure '{name}': {} steps, {dwell_s:.3} s dwell; {:?} estimator; noise model: {source}",
        r.order.len(),
        opts.estimator
    );
    let _ = writeln!(
        s,
        "duration {:.1} s predicted; physical minimum {:.1} s (dwells plus time-optimal moves), ratio {:.3}",
        r.schedule.duration_s,
        r.schedule.minimum_s,
        r.schedule.duration_s / r.schedule.minimum_s
    );
    let _ = writeln!(
        s,
        "{:<44} {:>14}{}",
        "parameter",
        "predicted 1σ",
        if base.is_some() { "   given order" } else { "" }
    );
    let base_vals = base.map(|b| b.sigma.as_calibration().named_values());
    for (i, (n, v)) in r.sigma.as_calibration().named_values().into_iter().enumerate() {
        match &base_vals {
            Some(b) => {
                let _ = writeln!(s, "{n:<44} {v:>14.6} {:>14.6}", b[i].1);
            }
            None => {
                let _ = writeln!(s, "{n:<44} {v:>14.6}");
            }
        }
    }
    let order: Vec<String> = r.order.iter().map(u32::to_string).collect();
    let _ = writeln!(s, "step order: {}", order.join(" "));
    s
}
