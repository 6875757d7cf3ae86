//! `ratectl procedure show`: a procedure's steps, table demands and reference inputs, as a table or JSON.
//! (`procedure plan` is in `plan.rs`.)

use crate::config::Config;
use anyhow::Result;
use ratectl_procedures::geometry::cube::Cube;
use ratectl_procedures::geometry::frames::Mount;
use ratectl_procedures::procedure::{AxisDemand, Procedure};

/// `ratectl procedure show NAME`.
#[derive(clap::Args)]
pub struct ShowArgs {
    /// A built-in name (thesis, six-position, noise, rotation-modulation) or a TOML file.
    pub name: String,
    /// Dwell this long at every step instead of the procedure's own dwell.
    #[arg(long, value_name = "S")]
    pub dwell_s: Option<f64>,
    /// The procedure as a table of this many axes runs it (1, 2 or 3): what it cannot reach becomes a
    /// re-mount of the IMU in the station's `[cube]`, by hand.
    #[arg(long, value_name = "N", default_value_t = 3, value_parser = clap::value_parser!(u8).range(1..=3))]
    pub table_axes: u8,
    #[arg(long)]
    pub json: bool,
}

/// The procedure `name` as a table of `axes` axes runs it, with `dwell_s` replacing its dwells.
pub fn load(name: &str, dwell_s: Option<f64>, axes: u8, cfg: &Config) -> Result<Procedure> {
    let mut p = Procedure::load_for(name, &cfg.context(), &cfg.reach(axes))?;
    if let Some(d) = dwell_s {
        p.set_dwell_s(d)?;
    }
    Ok(p)
}

pub fn show_cmd(args: ShowArgs, cfg: &Config) -> Result<()> {
    let p = load(&args.name, args.dwell_s, args.table_axes, cfg)?;
    if args.json {
        let mut doc = p.to_json();
        doc["table_axes"] = args.table_axes.into();
        doc["remounts"] = remounts_json(&p, cfg);
        println!("{}", serde_json::to_string_pretty(&doc)?);
    } else {
        print_plan(&p, cfg);
    }
    Ok(())
}

/// What the operator is asked before a step, on a table with fewer axes.
pub fn instruction(mount: &Mount, cfg: &Config) -> String {
    let cube = cfg.cube.unwrap_or(Cube::NOMINAL);
    cube.instruction(mount)
        .unwrap_or_else(|| format!("mount the IMU at roll, pitch, yaw {:?}°", mount.rpy_deg))
}

/// The re-mounts as `procedure show --json` lists them: before which step, the mount and the instruction.
fn remounts_json(p: &Procedure, cfg: &Config) -> serde_json::Value {
    p.remounts(&cfg.context())
        .iter()
        .map(|s| {
            let m = s.mount.expect("a re-mount step carries its mount");
            serde_json::json!({"before_step": s.index, "mount_rpy_deg": m.rpy_deg, "instruction": instruction(&m, cfg)})
        })
        .collect()
}

/// Prints the steps of a procedure as a table (also `run --dry-run`), with its operator steps.
pub fn print_plan(p: &Procedure, cfg: &Config) {
    let remounts: Vec<u32> = p.remounts(&cfg.context()).iter().map(|s| s.index).collect();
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
        if let (true, Some(m)) = (remounts.contains(&s.index), s.mount) {
            println!("     operator: {}", instruction(&m, cfg));
        }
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
    if !remounts.is_empty() {
        println!(
            "{} operator step(s): the IMU re-mounted by hand in its cube, each checked against gravity",
            remounts.len()
        );
    }
}
