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
