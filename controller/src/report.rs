//! Human-readable tables of a calibration (against the truth, on the simulator) and of a verification.

use ratectl_procedures::model::Calibration;
use ratectl_procedures::verify::Verification;
use std::fmt::Write as _;
use std::path::Path;

pub fn calibration_table(cal: &Calibration, truth: Option<&Calibration>) -> String {
    let mut s = String::new();
    match truth {
        Some(_) => {
            let _ = writeln!(
                s,
                "{:<42} {:>14} {:>14} {:>12}",
                "parameter", "estimated", "truth", "error"
            );
        }
        None => {
            let _ = writeln!(s, "{:<42} {:>14}", "parameter", "estimated");
        }
    }
    let truth_vals = truth.map(|t| t.named_values());
    for (i, (name, v)) in cal.named_values().into_iter().enumerate() {
        match &truth_vals {
            Some(t) => {
                let tv = t[i].1;
                let _ = writeln!(s, "{name:<42} {v:>14.6} {tv:>14.6} {:>12.6}", v - tv);
            }
            None => {
                let _ = writeln!(s, "{name:<42} {v:>14.6}");
            }
        }
    }
    s
}

pub fn verification_table(v: &Verification) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "verification over {} steps, {} samples (residual = output − reference)",
        v.steps, v.samples
    );
    let _ = writeln!(s, "{:<34} {:>12} {:>12} {:>12}", "", "x", "y", "z");
    let row = |s: &mut String, name: &str, x: [f64; 3]| {
        let _ = writeln!(s, "{name:<34} {:>12.4} {:>12.4} {:>12.4}", x[0], x[1], x[2]);
    };
    let g = &v.gyroscope;
    let a = &v.accelerometer;
    row(&mut s, "gyro RMS before (deg/h)", g.before.rms_dph);
    row(&mut s, "gyro RMS after (deg/h)", g.after.rms_dph);
    row(&mut s, "gyro repeatability before (deg/h)", g.before.repeatability_dph);
    row(&mut s, "gyro repeatability after (deg/h)", g.after.repeatability_dph);
    row(&mut s, "accel RMS before (mg)", a.before.rms_mg);
    row(&mut s, "accel RMS after (mg)", a.after.rms_mg);
    row(&mut s, "accel repeatability before (mg)", a.before.repeatability_mg);
    row(&mut s, "accel repeatability after (mg)", a.after.repeatability_mg);
    s
}

/// Prints a fit's result: the calibration (beside the truth when known) and the verification, as tables,
/// or as the JSON document `{"calibration", "truth"?, "verification", "recording"?}`.
pub fn print_result(
    cal: &Calibration,
    ver: &Verification,
    truth: Option<&Calibration>,
    recording: Option<&Path>,
    json: bool,
) -> anyhow::Result<()> {
    if json {
        let mut doc = serde_json::json!({"calibration": cal, "verification": ver});
        if let Some(t) = truth {
            doc["truth"] = serde_json::to_value(t)?;
        }
        if let Some(p) = recording {
            doc["recording"] = serde_json::to_value(p)?;
        }
        println!("{}", serde_json::to_string_pretty(&doc)?);
    } else {
        print!("{}", calibration_table(cal, truth));
        println!();
        print!("{}", verification_table(ver));
        if let Some(p) = recording {
            println!("\nrecording: {}", p.display());
        }
    }
    Ok(())
}

/// The fit residuals of every step against its reference input, per axis (thesis Figures 48–53): the step
/// means before and after compensation, less the reference, over the reference input on that axis.
pub fn residual_figures(
    steps: &[ratectl_procedures::fit::StepData],
    model: &ratectl_procedures::model::ErrorModel,
) -> Vec<crate::plot::Figure> {
    use crate::plot::{Figure, Series, Style};
    let mut figs = Vec::new();
    for gyro in [true, false] {
        for axis in 0..3 {
            let (mut x, mut before, mut after) = (Vec::new(), Vec::new(), Vec::new());
            for s in steps {
                let (raw_w, raw_f) = (s.mean_gyro_dps(), s.mean_accel_g());
                let f = model.compensate_accel_g(&raw_f);
                let w = model.compensate_gyro_dps(&raw_w, &f);
                if gyro {
                    x.push(s.angular_rate_dps[axis]);
                    before.push(raw_w[axis] - s.angular_rate_dps[axis]);
                    after.push(w[axis] - s.angular_rate_dps[axis]);
                } else {
                    // In mg, the unit of the thesis's accelerometer tables.
                    x.push(s.specific_force_g[axis]);
                    before.push(1e3 * (raw_f[axis] - s.specific_force_g[axis]));
                    after.push(1e3 * (f[axis] - s.specific_force_g[axis]));
                }
            }
            let name = ["x", "y", "z"][axis];
            let points = |label: &str, y: Vec<f64>| Series {
                label: label.into(),
                x: x.clone(),
                y,
                band: None,
                style: Style::Points,
            };
            figs.push(Figure {
                title: format!("{} {name}: residual per step", if gyro { "gyro" } else { "accel" }),
                x_label: if gyro {
                    format!("reference rate ω{name} (deg/s)")
                } else {
                    format!("reference specific force f{name} (g)")
                },
                y_label: if gyro {
                    "residual (deg/s)".into()
                } else {
                    "residual (mg)".into()
                },
                log_x: false,
                log_y: false,
                series: vec![
                    points("raw − reference", before),
                    points("compensated − reference", after),
                ],
            });
        }
    }
    figs
}
