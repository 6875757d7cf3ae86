//! `ratectl procedure show`: a procedure's steps, table demands and reference inputs, as a table or JSON.
//! (`procedure plan` is in `plan.rs`.)

use crate::config::Config;
use anyhow::Result;
use ratectl_procedures::procedure::{AxisDemand, Procedure};

/// `ratectl procedure show NAME`.
#[derive(clap::Args)]
pub struct ShowArgs {
    /// A built-in name (thesis, six-position, noise, rotation-modulation) or a TOML file.
    pub name: String,
    /// Dwell this long at every step instead of the procedure's own dwell.
    #[arg(long, value_name = "S")]
    pub dwell_s: Option<f64>,
    #[arg(long)]
    pub json: bool,
}

pub fn show_cmd(args: ShowArgs, cfg: &Config) -> Result<()> {
    let mut p = Procedure::load(&args.name, &cfg.context())?;
    if let Some(d) = args.dwell_s {
        p.set_dwell_s(d)?;
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&p.to_json())?);
    } else {
        print_plan(&p);
    }
    Ok(())
}

/// Prints the steps of a procedure as a table (also `run --dry-run`).
pub fn print_plan(p: &Procedure) {
    println!(
        "procedure '{}': {} steps at {} Hz",
        p.name,
        p.steps.len(),
        p.sample_rate_hz
    );
    println!(
        "{:>4} {:<6} {:<30} {:>26} {:>26} {:>28}",
        "step", "kind", "label", "table inner/middle/outer", "specific force (g)", "angular rate (deg/s)"
    );
    for s in &p.steps {
        if let Some(c) = s.chamber_command() {
            let wait = match c.soak {
                Some(k) => format!(
                    "then soak until the IMU changes < {} °C/min over {:.0} s (air within {} °C; at most {:.0} s)",
                    k.stable_c_per_min,
                    k.window_samples as f64 / p.sample_rate_hz,
                    k.tolerance_c,
                    k.max_samples as f64 / p.sample_rate_hz
                ),
                None => "and go on while it ramps".into(),
            };
            println!(
                "     chamber: set point {} °C at {} °C/min, {wait}",
                c.set_point_c, c.ramp_c_per_min
            );
        }
        let table: Vec<String> = s
            .demand
            .iter()
            .map(|d| match d {
                AxisDemand::PositionDeg(v) => format!("{v:.2}°"),
                AxisDemand::RateDps(r) => format!("{r:+}/s"),
            })
            .collect();
        let v = |x: &nalgebra::Vector3<f64>| format!("{:+.4} {:+.4} {:+.4}", x[0], x[1], x[2]);
        println!(
            "{:>4} {:<6} {:<30} {:>26} {:>26} {:>28}",
            s.index,
            format!("{:?}", s.kind).to_lowercase(),
            s.label,
            table.join(" "),
            v(&s.specific_force_g),
            v(&s.angular_rate_dps)
        );
    }
    let samples: u64 = p.steps.iter().map(|s| s.settle_samples + s.dwell_samples).sum();
    println!(
        "settle + dwell: {samples} samples = {:.0} s at {} Hz, plus the moves",
        samples as f64 / p.sample_rate_hz,
        p.sample_rate_hz
    );
}
