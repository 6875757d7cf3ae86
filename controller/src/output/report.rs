//! Human-readable tables of a calibration (against the truth, on the simulator) and of a verification.

use ratectl_procedures::estimate::fit::{Estimator, FitResult, StepDiagnostic};
use ratectl_procedures::estimate::verify::Verification;
use ratectl_procedures::model::Calibration;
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

/// Below this p-value an optional term's test is evidence for it, if not the proof that offers it (p < 0.001
/// and a lower BIC): an IMU without the term gives such a p in one fit in a hundred.
const TERM_EVIDENCE_P: f64 = 0.01;

/// What the reader of a fit must know: a noise model that under-predicts the scatter makes σ too small,
/// and an optional term the fit left out although the data show it, or hint at it: the σ of a model
/// without the term do not carry what the term would change, so it is said here, with how to carry it.
pub fn fit_warnings(r: &FitResult) -> Vec<String> {
    let mut out = noise_warnings(r);
    for t in r.terms.iter().filter(|t| !t.adopted) {
        let how = format!(
            "the calibration is fitted without it, and the σ of its other parameters do not carry what it \
             would change; fit with --terms {} to estimate it with its σ",
            t.term.name()
        );
        if t.offered {
            out.push(format!(
                "the data show the optional {} term (F-test p = {:.1e}, ΔBIC {:+.1}): {how}",
                t.term.name(),
                t.p_value,
                t.delta_bic
            ));
        } else if t.p_value < TERM_EVIDENCE_P {
            out.push(format!(
                "the data hint at the optional {} term (F-test p = {:.1e}, too weak to offer it): {how} if the IMU may have it",
                t.term.name(),
                t.p_value
            ));
        }
    }
    out
}

/// A noise model that under-predicts the scatter of the step means.
fn noise_warnings(r: &FitResult) -> Vec<String> {
    let high: Vec<String> = ratectl_procedures::noise::Channel::ACCEL_FIRST
        .iter()
        .map(|c| c.name())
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
    for c in r.sigma_source.run_noise.iter().flatten() {
        let unit = if c.channel.starts_with('g') { "deg/s" } else { "g" };
        let gm = match c.gm_tau_range_s {
            Some([lo, hi]) if c.noise.gm_sigma > 0.0 => format!(
                "Gauss-Markov σ {:.3e} {unit} (68 %: {:.3e}–{:.3e}), τ {:.3} s ({lo:.3}–{hi:.3} s{})",
                c.noise.gm_sigma,
                c.gm_sigma_range[0],
                c.gm_sigma_range[1],
                c.noise.gm_tau_s,
                if c.tau_determined { "" } else { ", not determined" }
            ),
            _ => format!(
                "no Gauss-Markov part needed (68 %: σ up to {:.3e} {unit})",
                c.gm_sigma_range[1]
            ),
        };
        let _ = writeln!(
            s,
            "  {}: white {:.4e} ± {:.1e} {unit}/√Hz; {gm}",
            c.channel, c.noise.white_density, c.white_density_sigma
        );
    }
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
        } else if t.p_value < TERM_EVIDENCE_P {
            "hinted at by the data, not adopted (see the warning)"
        } else {
            "not shown by the data (one of the estimate's size could still hide in them)"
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
            ratectl_procedures::estimate::fit::RESIDUAL_FLAG_SIGMA,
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
    steps: &[ratectl_procedures::estimate::fit::StepData],
    model: &ratectl_procedures::model::ErrorModel,
) -> Vec<crate::output::plot::Figure> {
    use crate::output::plot::{Figure, Series, Style};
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

/// The account of one `ratectl run`, written next to its recording as `<stem>.report.json` and
/// `<stem>.report.txt` whatever the outcome, once the recording was opened (see `crate::output::progress`).
#[derive(Debug, Clone, serde::Serialize)]
pub struct RunReport {
    pub procedure: ReportProcedure,
    pub links: ReportLinks,
    /// UTC, RFC 3339, to the millisecond.
    pub started: String,
    pub ended: String,
    /// Wall time from the start of `ratectl run` to the report, s.
    pub duration_s: f64,
    pub outcome: ReportOutcome,
    /// Steps of the procedure whose dwell was completed, of `procedure.steps`.
    pub steps_done: usize,
    /// Dwells completed, re-measures included.
    pub dwells: usize,
    /// The run's result, the document `run --json` prints: for a calibration `{"calibration",
    /// "verification", "fit", "truth"?, "recording", "remeasured"}`, for a noise or rotation-modulation run
    /// `{"noise"|"modulation", "recording"}`; null when the run ended before it (or the fit failed: see
    /// `outcome`).
    pub result: Option<serde_json::Value>,
    /// What the reader must know: the fit's warnings, IMU link errors, steps still flagged.
    pub warnings: Vec<String>,
    pub faults: ReportFaults,
    /// The steps measured again at the end of the run because the fit flagged them.
    pub remeasured: Vec<ReportRemeasured>,
    /// The files this run wrote, with their sizes (the copy of this report inside the recording is taken
    /// before the recording closes: the sizes there are null).
    pub files: Vec<ReportFile>,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct ReportProcedure {
    pub name: String,
    /// As given to `ratectl run`: a built-in name or a file.
    pub source: String,
    pub analysis: ratectl_procedures::procedure::Analysis,
    pub steps: usize,
    pub sample_rate_hz: f64,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct ReportLinks {
    pub table: String,
    pub imu: String,
    /// With `--sim`: the simulator's seed and time scale.
    pub simulator: Option<ReportSim>,
}

#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct ReportSim {
    pub seed: u64,
    pub time_scale: f64,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct ReportOutcome {
    /// "ok", "interrupted" or "failed".
    pub result: String,
    /// The exit status of `ratectl run`: 0, 130 (SIGINT or SIGTERM) or 1.
    pub exit_status: u8,
    pub message: String,
}

#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct ReportFaults {
    /// Steps flagged while they ran (a dwell broken by an IMU gap, the table leaving the target) or by the
    /// fit, each time, with why: the step is measured again.
    pub flagged: Vec<ReportStepNote>,
    /// The IMU health monitor's alarms.
    pub alarms: Vec<ReportStepNote>,
    /// The IMU link's decoder counters over the run; null when the IMU task ended without them.
    pub imu_link: Option<ratectl_drivers::bridge::BridgeStats>,
}

#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ReportStepNote {
    /// The procedure's step index (1-based, as in the recording's events).
    pub step: u32,
    pub message: String,
}

#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ReportRemeasured {
    pub step: u32,
    pub reason: String,
    /// The final fit flags it again.
    pub flagged_again: bool,
}

#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ReportFile {
    /// "recording", "report_json" or "report_txt".
    pub role: String,
    pub path: std::path::PathBuf,
    pub bytes: Option<u64>,
}

/// `<stem>.report.json` and `<stem>.report.txt` beside the recording `rec`.
pub fn run_report_paths(rec: &Path) -> (std::path::PathBuf, std::path::PathBuf) {
    let stem = rec
        .file_stem()
        .map_or_else(|| "run".into(), |s| s.to_string_lossy().into_owned());
    let dir = rec.parent().unwrap_or(Path::new(""));
    (
        dir.join(format!("{stem}.report.json")),
        dir.join(format!("{stem}.report.txt")),
    )
}

/// A wall-clock time as UTC RFC 3339 with milliseconds (`2026-12-15T05:00:00.000Z`).
pub fn utc_rfc3339(t: std::time::SystemTime) -> String {
    let d = t.duration_since(std::time::UNIX_EPOCH).unwrap_or_default();
    let secs = d.as_secs();
    let (days, rem) = ((secs / 86_400) as i64, secs % 86_400);
    // Civil date from days since 1970-01-01 (H. Hinnant's algorithm, proleptic Gregorian).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}.{:03}Z",
        rem / 3600,
        rem / 60 % 60,
        rem % 60,
        d.subsec_millis()
    )
}

/// The readable run report. `details` are the result's own tables (the calibration, fit and verification,
/// or the noise analysis), as `ratectl run` prints them.
pub fn run_report_text(r: &RunReport, details: Option<&str>) -> String {
    let mut s = String::new();
    let p = &r.procedure;
    let _ = writeln!(s, "ratectl run report");
    let analysis = serde_json::to_value(p.analysis).unwrap_or_default();
    let _ = writeln!(
        s,
        "procedure: {} ({}; {} analysis, {} steps at {} Hz)",
        p.name,
        p.source,
        analysis.as_str().unwrap_or("?"),
        p.steps,
        p.sample_rate_hz
    );
    let _ = writeln!(s, "table link: {}", r.links.table);
    let _ = writeln!(s, "IMU link: {}", r.links.imu);
    if let Some(sim) = r.links.simulator {
        let _ = writeln!(s, "simulator: seed {}, time scale {}", sim.seed, sim.time_scale);
    }
    let _ = writeln!(s, "started: {}", r.started);
    let _ = writeln!(s, "ended: {} ({:.1} s)", r.ended, r.duration_s);
    let o = &r.outcome;
    let _ = writeln!(
        s,
        "outcome: {} (exit status {}): {}",
        o.result, o.exit_status, o.message
    );
    let _ = writeln!(
        s,
        "steps: {} of {} measured, {} dwells in all",
        r.steps_done, p.steps, r.dwells
    );
    for w in &r.warnings {
        let _ = writeln!(s, "WARNING: {w}");
    }
    let _ = writeln!(s, "\nfaults seen");
    let f = &r.faults;
    match &f.imu_link {
        Some(l) => {
            let _ = writeln!(
                s,
                "  IMU link: {} frames, {} CRC errors, {} bytes dropped, {} gaps ({} samples missing)",
                l.frames, l.crc_errors, l.bytes_dropped, l.gaps, l.samples_missing
            );
        }
        None => {
            let _ = writeln!(s, "  IMU link: no counters (the IMU task ended without them)");
        }
    }
    if f.flagged.is_empty() {
        let _ = writeln!(s, "  flagged steps: none");
    }
    for n in &f.flagged {
        let _ = writeln!(s, "  step {} flagged: {}", n.step, n.message);
    }
    if f.alarms.is_empty() {
        let _ = writeln!(s, "  health alarms: none");
    }
    for n in &f.alarms {
        let _ = writeln!(s, "  step {} ALARM: {}", n.step, n.message);
    }
    if !r.remeasured.is_empty() {
        let _ = writeln!(s, "\nre-measured steps");
        for m in &r.remeasured {
            let now = if m.flagged_again {
                "flagged again by the final fit"
            } else {
                "in family now"
            };
            let _ = writeln!(s, "  step {} ({}): {now}", m.step, m.reason);
        }
    }
    if let Some(d) = details {
        let _ = writeln!(s, "\nresult");
        s += d;
        if !d.ends_with('\n') {
            s.push('\n');
        }
    }
    let _ = writeln!(s, "\nfiles written");
    for file in &r.files {
        let size = file.bytes.map_or("size unknown".to_string(), |b| format!("{b} bytes"));
        let _ = writeln!(s, "  {:<12} {} ({size})", file.role, file.path.display());
    }
    s
}

/// Writes the report as JSON and as text (`details` as in [`run_report_text`]) to `json` and `txt`, each
/// listed in `r.files` with its own final size: the sizes are settled by rendering until they hold (a size
/// changes only the count of its digits, so this ends within a few rounds).
pub fn write_run_report(r: &mut RunReport, details: Option<&str>, json: &Path, txt: &Path) -> anyhow::Result<()> {
    use anyhow::Context as _;
    r.files.retain(|f| f.role != "report_json" && f.role != "report_txt");
    let mut sizes: (u64, u64) = (0, 0);
    let (mut json_text, mut txt_text) = (String::new(), String::new());
    let mut with = r.clone();
    for _ in 0..8 {
        with = r.clone();
        with.files.push(ReportFile {
            role: "report_json".into(),
            path: json.to_path_buf(),
            bytes: Some(sizes.0),
        });
        with.files.push(ReportFile {
            role: "report_txt".into(),
            path: txt.to_path_buf(),
            bytes: Some(sizes.1),
        });
        json_text = serde_json::to_string_pretty(&with)? + "\n";
        txt_text = run_report_text(&with, details);
        let now = (json_text.len() as u64, txt_text.len() as u64);
        if now == sizes {
            break;
        }
        sizes = now;
    }
    *r = with;
    std::fs::write(json, &json_text).with_context(|| format!("cannot write the run report {}", json.display()))?;
    std::fs::write(txt, &txt_text).with_context(|| format!("cannot write the run report {}", txt.display()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::{Duration, UNIX_EPOCH};

    #[test]
    fn times_are_utc_rfc3339() {
        // The truth from `date -u -d @SECONDS`.
        let t = |s: u64, ms: u64| utc_rfc3339(UNIX_EPOCH + Duration::from_millis(s * 1000 + ms));
        assert_eq!(t(1_797_309_118, 250), "2026-12-15T04:31:58.250Z");
        assert_eq!(t(951_782_400, 0), "2000-02-29T00:00:00.000Z");
        assert_eq!(t(4_107_542_399, 999), "2100-02-28T23:59:59.999Z");
        assert_eq!(t(0, 0), "1970-01-01T00:00:00.000Z");
    }

    #[test]
    fn report_paths_sit_beside_the_recording() {
        let (j, t) = run_report_paths(Path::new("/data/run7.mcap"));
        assert_eq!(j, Path::new("/data/run7.report.json"));
        assert_eq!(t, Path::new("/data/run7.report.txt"));
        assert_eq!(run_report_paths(Path::new("r.mcap")).0, Path::new("r.report.json"));
    }

    #[test]
    fn the_written_report_lists_its_own_files_with_their_sizes() {
        let dir = tempfile::tempdir().unwrap();
        let rec = dir.path().join("r.mcap");
        std::fs::write(&rec, [0u8; 1234]).unwrap();
        let mut r = RunReport {
            procedure: ReportProcedure {
                name: "six-position".into(),
                source: "six-position".into(),
                analysis: ratectl_procedures::procedure::Analysis::Calibration,
                steps: 12,
                sample_rate_hz: 1000.0,
            },
            links: ReportLinks {
                table: "acl+tcp://127.0.0.1:5000".into(),
                imu: "spibridge+tcp://127.0.0.1:5001".into(),
                simulator: None,
            },
            started: utc_rfc3339(UNIX_EPOCH),
            ended: utc_rfc3339(UNIX_EPOCH + Duration::from_secs(90)),
            duration_s: 90.0,
            outcome: ReportOutcome {
                result: "interrupted".into(),
                exit_status: 130,
                message: "interrupted: at rest".into(),
            },
            steps_done: 4,
            dwells: 5,
            result: None,
            warnings: vec!["w".into()],
            faults: ReportFaults {
                flagged: vec![ReportStepNote {
                    step: 3,
                    message: "IMU gap in the dwell".into(),
                }],
                alarms: Vec::new(),
                imu_link: Some(Default::default()),
            },
            remeasured: Vec::new(),
            files: vec![ReportFile {
                role: "recording".into(),
                path: rec.clone(),
                bytes: Some(1234),
            }],
        };
        let (j, t) = run_report_paths(&rec);
        write_run_report(&mut r, Some("details\n"), &j, &t).unwrap();
        let doc: serde_json::Value = serde_json::from_slice(&std::fs::read(&j).unwrap()).unwrap();
        let files = doc["files"].as_array().unwrap();
        assert_eq!(files.len(), 3);
        for f in files {
            let on_disk = std::fs::metadata(f["path"].as_str().unwrap()).unwrap().len();
            assert_eq!(f["bytes"], on_disk, "{f}");
        }
        let text = std::fs::read_to_string(&t).unwrap();
        assert!(text.contains("outcome: interrupted (exit status 130): interrupted: at rest"));
        assert!(text.contains("step 3 flagged: IMU gap in the dwell"));
        assert!(text.contains("\nresult\ndetails\n"));
        assert!(text.contains(&format!("report_txt   {} ({} bytes)", t.display(), text.len())));
        assert_eq!(doc["outcome"]["exit_status"], 130);
        assert_eq!(doc["procedure"]["analysis"], "calibration");
    }
}
