//! Human-readable tables of a calibration (against the truth, on the simulator) and of a verification.

use ratectl_procedures::fit::{Estimator, FitResult, StepDiagnostic};
use ratectl_procedures::model::Calibration;
use ratectl_procedures::verify::Verification;
use std::fmt::Write as _;
use std::path::Path;

/// The parameters, `± σ` when known, and with the truth the error, also in σ.
pub fn calibration_table(cal: &Calibration, truth: Option<&Calibration>) -> String {
    let mut s = String::new();
    let sigma: Option<Vec<(String, f64)>> = cal.sigma.map(|x| x.as_calibration().named_values());
    let truth_vals: Option<Vec<(String, f64)>> = truth.map(|t| t.named_values());
    let _ = write!(s, "{:<44} {:>14} {:>12}", "parameter", "estimated", "± 1σ");
    if truth.is_some() {
        let _ = write!(s, " {:>14} {:>12} {:>8}", "truth", "error", "error/σ");
    }
    let _ = writeln!(s);
    for (name, v) in cal.named_values() {
        let sd = sigma
            .as_ref()
            .and_then(|x| x.iter().find(|(n, _)| *n == name))
            .map(|(_, v)| *v);
        let sd_text = sd.map_or("".to_string(), |v| format!("{v:.6}"));
        let _ = write!(s, "{name:<44} {v:>14.6} {sd_text:>12}");
        if let Some(t) = &truth_vals {
            // A parameter the truth lacks (an optional term the simulator does not have) is zero there.
            let tv = t.iter().find(|(n, _)| *n == name).map_or(0.0, |(_, v)| *v);
            let in_sigma = sd
                .filter(|v| *v > 0.0)
                .map_or("".to_string(), |sd| format!("{:+.2}", (v - tv) / sd));
            let _ = write!(s, " {tv:>14.6} {:>12.6} {in_sigma:>8}", v - tv);
        }
        let _ = writeln!(s);
    }
    s
}

/// What the fit says about itself, for `fit --json` and `run --json`: the estimator, where σ came from,
/// the χ² check, the optional terms' tests and the per-step diagnostics.
pub fn fit_json(r: &FitResult) -> serde_json::Value {
    serde_json::json!({
        "warnings": fit_warnings(r),
        "estimator": r.estimator,
        "sigma_source": r.sigma_source,
        "chi2_per_dof": {
            "accelerometer": &r.chi2_per_dof[..3],
            "gyroscope": &r.chi2_per_dof[3..],
        },
        "terms": r.terms,
        "diagnostics": r.diagnostics,
    })
}

/// Above this χ²/dof the noise model does not explain the scatter of the step means: for the 23 to 80
/// degrees of freedom of a thesis fit's rows, an honest model exceeds it with a chance below 0.3 %.
const CHI2_WARN: f64 = 2.0;

/// What the reader of a fit must know: a noise model that under-predicts the scatter makes σ too small.
pub fn fit_warnings(r: &FitResult) -> Vec<String> {
    let names = ["ax", "ay", "az", "gx", "gy", "gz"];
    let high: Vec<String> = names
        .iter()
        .zip(r.chi2_per_dof)
        .filter(|(_, c)| *c > CHI2_WARN)
        .map(|(n, c)| format!("{n} {c:.1}"))
        .collect();
    if r.sigma_source.kind == "residuals" || high.is_empty() {
        return Vec::new();
    }
    vec![format!(
        "the noise model ({}) does not explain the scatter of the step means (χ²/dof {}): the σ are too \
         small. Take the noise model from a long static run (ratectl allan on a noise procedure) or the IMU profile",
        r.sigma_source.detail,
        high.join(", ")
    )]
}

/// The same, as text.
pub fn fit_text(r: &FitResult) -> String {
    let mut s = String::new();
    for w in fit_warnings(r) {
        let _ = writeln!(s, "WARNING: {w}");
    }
    let _ = writeln!(
        s,
        "estimator: {}; σ from the {} ({})",
        match r.estimator {
            Estimator::Ols => "OLS (thesis method)",
            Estimator::Gls => "GLS",
        },
        if r.sigma_source.kind == "residuals" {
            "residuals"
        } else {
            "noise model"
        },
        r.sigma_source.detail
    );
    if r.sigma_source.kind != "residuals" {
        let c = &r.chi2_per_dof;
        let _ = writeln!(
            s,
            "χ²/dof of the step means under the noise model (≈1 when it is honest): accel {:.2} {:.2} {:.2}, gyro {:.2} {:.2} {:.2}",
            c[0], c[1], c[2], c[3], c[4], c[5]
        );
    }
    for t in &r.terms {
        let state = if t.adopted {
            "adopted"
        } else if t.offered {
            "OFFERED: the data support it (adopt with --terms)"
        } else {
            "not supported by the data"
        };
        let _ = writeln!(
            s,
            "term {:<13} {state}; F = {:.2} (p = {:.2e}), ΔBIC = {:+.1}; estimate {:.4} {:.4} {:.4} ± {:.4} {:.4} {:.4} ({})",
            t.term.name(),
            t.f,
            t.p_value,
            t.delta_bic,
            t.value[0],
            t.value[1],
            t.value[2],
            t.sigma[0],
            t.sigma[1],
            t.sigma[2],
            t.field
        );
    }
    let flagged: Vec<&StepDiagnostic> = r.diagnostics.steps.iter().filter(|d| !d.flags.is_empty()).collect();
    if flagged.is_empty() {
        let _ = writeln!(
            s,
            "steps: none flagged (standardised residuals within {}σ{})",
            ratectl_procedures::fit::RESIDUAL_FLAG_SIGMA,
            if r.diagnostics.in_dwell_tests {
                ", in-dwell tests passed"
            } else {
                "; no noise model, so no in-dwell tests"
            }
        );
    }
    for d in flagged {
        let _ = writeln!(s, "step {} FLAGGED: {}", d.index, d.flags.join("; "));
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

/// The JSON document of a fit's result, `{"calibration", "truth"?, "verification", "fit", "recording"?}`, to
/// which `run` adds what it did besides.
pub fn result_json(
    fit: &FitResult,
    ver: &Verification,
    truth: Option<&Calibration>,
    recording: Option<&Path>,
) -> anyhow::Result<serde_json::Value> {
    let mut doc = serde_json::json!({"calibration": fit.calibration(), "verification": ver, "fit": fit_json(fit)});
    if let Some(t) = truth {
        doc["truth"] = serde_json::to_value(t)?;
    }
    if let Some(p) = recording {
        doc["recording"] = serde_json::to_value(p)?;
    }
    Ok(doc)
}

/// Prints a fit's result: the calibration (beside the truth when known) and the verification, as tables,
/// or as the JSON document `{"calibration", "truth"?, "verification", "fit", "recording"?}`.
pub fn print_result(
    fit: &FitResult,
    ver: &Verification,
    truth: Option<&Calibration>,
    recording: Option<&Path>,
    json: bool,
) -> anyhow::Result<()> {
    let cal = fit.calibration();
    if json {
        let doc = result_json(fit, ver, truth, recording)?;
        println!("{}", serde_json::to_string_pretty(&doc)?);
    } else {
        print!("{}", calibration_table(&cal, truth));
        println!();
        print!("{}", fit_text(fit));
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
