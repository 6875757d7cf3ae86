//! `ratectl export`: a calibration in the formats other tools load.
//!
//! - `json`: the project's own calibration JSON, pretty-printed.
//! - `toml`: the same data as TOML tables (what `load_calibration` reads back from a `.toml` file).
//! - `kalibr`: kalibr's `imu.yaml` (its IMU noise model, SI units) with the deterministic calibration added in
//!   the shape of kalibr's `scale-misalignment` result, plus what that model has no place for.
//! - `c-header`: a self-contained C99 header that compensates one sample exactly as `ErrorModel` does
//!   ([`crate::output::formats::c_header`]).
//!
//! A thermal calibration ([`ThermalCalibration`], every parameter a polynomial in IMU temperature) goes out
//! as `json`, `toml` or a `c-header` with its coefficients, reference temperature, valid range and an
//! evaluation function ([`thermal_text`], [`export_thermal`]); kalibr's model has no temperature.

use crate::output::formats::c_header;
use crate::output::formats::kalibr::{self, noise_from_profile, KalibrNoise};
use anyhow::{bail, Context as _, Result};
use ratectl_procedures::estimate::thermal::ThermalCalibration;
use ratectl_procedures::noise::terms::Estimate;
use ratectl_procedures::noise::Channel;
use serde_json::Value;
use std::path::{Path, PathBuf};

#[derive(Clone, Copy, PartialEq, Eq, Debug, clap::ValueEnum)]
pub enum Format {
    Json,
    Toml,
    Kalibr,
    CHeader,
}

#[derive(clap::Args)]
pub struct ExportArgs {
    /// The calibration: its JSON, a `fit --json`/`run --json` document, or the TOML `--format toml` writes.
    pub calibration: PathBuf,
    #[arg(long, value_enum)]
    pub format: Format,
    /// Write here instead of to stdout.
    #[arg(long, short, value_name = "FILE")]
    pub output: Option<PathBuf>,
    /// kalibr: the noise from a simulator IMU profile (TOML): white density and Gauss-Markov σ, τ.
    #[arg(long, value_name = "FILE", conflicts_with_all = ["noise", "recording"])]
    pub imu_profile: Option<PathBuf>,
    /// kalibr: the noise from `ratectl allan --json`, a noise run's `noise.json` or its `run --json` output,
    /// or the noise a fit estimated from its run (`fit --json` or `run --json` of a calibration).
    #[arg(long, value_name = "FILE", conflicts_with = "recording")]
    pub noise: Option<PathBuf>,
    /// kalibr: the noise from a recording's `sim_profile.json` attachment, else its `noise.json`, else the
    /// noise its fit estimated from the run itself.
    #[arg(long, value_name = "FILE.mcap")]
    pub recording: Option<PathBuf>,
    /// kalibr: the IMU topic.
    #[arg(long, default_value = "/imu")]
    pub rostopic: String,
    /// kalibr: the update rate, Hz (default: the noise source's sample rate).
    #[arg(long, value_name = "HZ")]
    pub update_rate_hz: Option<f64>,
}

pub fn export(args: ExportArgs) -> Result<()> {
    // A thermal calibration (every parameter a polynomial in temperature) has its own writers.
    if let Some(th) = read_thermal(&args.calibration)? {
        return export_thermal(&args, &th);
    }
    let cal = crate::cli::load_calibration(&args.calibration)?;
    let source = args.calibration.display().to_string();
    let noise_given = args.imu_profile.is_some() || args.noise.is_some() || args.recording.is_some();
    if noise_given && args.format != Format::Kalibr {
        bail!("--imu-profile, --noise and --recording are for --format kalibr only");
    }
    let text = match args.format {
        Format::Json => serde_json::to_string_pretty(&cal)? + "\n",
        Format::Toml => toml::to_string_pretty(&cal).context("the calibration as TOML")?,
        Format::Kalibr => {
            let mut noise = kalibr_noise(&args)?;
            if let Some(r) = args.update_rate_hz {
                if !(r.is_finite() && r > 0.0) {
                    bail!("--update-rate-hz must be a positive number, got {r}");
                }
                noise.update_rate_hz = r;
            }
            kalibr::calibration_yaml(&cal, &noise, &args.rostopic, &source)
        }
        Format::CHeader => c_header::calibration_header(&cal, &source)?,
    };
    match &args.output {
        Some(path) => std::fs::write(path, text).with_context(|| format!("cannot write {}", path.display()))?,
        None => print!("{text}"),
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------------------
// kalibr

fn kalibr_noise(args: &ExportArgs) -> Result<KalibrNoise> {
    if let Some(p) = &args.imu_profile {
        let profile = ratectl_procedures::model::profile::ImuProfile::from_file(p)?;
        return Ok(noise_from_profile(
            &profile,
            &format!("the IMU profile {}", p.display()),
        ));
    }
    if let Some(p) = &args.noise {
        let v = crate::cli::fit::read_json(p)?;
        let name = p.display().to_string();
        if let Some(n) = kalibr::noise_from_run(&v, &name) {
            return Ok(n);
        }
        return noise_from_json(&v, &name);
    }
    if let Some(p) = &args.recording {
        let rec = ratectl_recordings::read(p)?;
        let name = p.display().to_string();
        if let Some(v) = rec.attachments.get("sim_profile.json") {
            let profile: ratectl_procedures::model::profile::ImuProfile = serde_json::from_value(v.clone())
                .with_context(|| format!("{name}: the sim_profile.json attachment is not an IMU profile"))?;
            return Ok(noise_from_profile(&profile, &format!("sim_profile.json of {name}")));
        }
        if let Some(v) = rec.attachments.get("noise.json") {
            return noise_from_json(v, &format!("noise.json of {name}"));
        }
        let run = rec.attachments.get("fit.json");
        if let Some(n) = run.and_then(|v| kalibr::noise_from_run(v, &format!("fit.json of {name}"))) {
            return Ok(n);
        }
        bail!(
            "{name} has no sim_profile.json or noise.json attachment, nor a fit that estimated the noise from the \
             run, to take the noise from"
        );
    }
    bail!(
        "--format kalibr needs the IMU noise: give --imu-profile FILE.toml, --noise noise.json (from `ratectl allan \
         --json` or a noise run) or --recording FILE.mcap"
    )
}

/// The kalibr numbers of an Allan analysis: each channel's `parameters.kalibr` block (already SI), the
/// largest over the axes and, for a noise run with several static steps, over the steps.
pub fn noise_from_json(v: &Value, source: &str) -> Result<KalibrNoise> {
    let mut out = [0.0f64; 4];
    let analyses = crate::cli::fit::read_analyses(v, source)?;
    for a in &analyses {
        for (p, ch) in a.channels.iter().zip(Channel::ALL) {
            let num = |e: &Option<Estimate>, key: &str| {
                e.as_ref().map(|e| e.value).with_context(|| {
                    format!(
                        "{source}: `{}channels.{}.parameters.kalibr.{key}.value` is missing (random walk from: {})",
                        a.at,
                        ch.name(),
                        p.kalibr.random_walk_from
                    )
                })
            };
            let (n, w) = (
                num(&p.kalibr.noise_density, "noise_density")?,
                num(&p.kalibr.random_walk, "random_walk")?,
            );
            let base = if ch.is_gyro() { 2 } else { 0 };
            out[base] = out[base].max(n);
            out[base + 1] = out[base + 1].max(w);
        }
    }
    Ok(KalibrNoise {
        accelerometer_noise_density: out[0],
        accelerometer_random_walk: out[1],
        gyroscope_noise_density: out[2],
        gyroscope_random_walk: out[3],
        update_rate_hz: analyses.first().map_or(0.0, |a| a.rate_hz),
        source: format!("{source}: the Allan fit's kalibr block"),
    })
}

// ---------------------------------------------------------------------------------------------------------
// Thermal calibration

/// The thermal calibration in a document: the document itself, or its `"thermal"` member (as a `run --json`
/// carries it). `None` when the document is not one (a plain calibration, say).
pub fn thermal_document(v: &Value) -> Option<&Value> {
    let is = |v: &Value| v.get("reference_temp_c").is_some() && v.get("parameters").is_some();
    match v.get("thermal") {
        Some(t) if is(t) => Some(t),
        _ => is(v).then_some(v),
    }
}

/// Reads a thermal calibration from JSON or (by the `.toml` extension) the TOML `--format toml` writes.
/// `Ok(None)` when the file is readable but not a thermal calibration, so that the caller can try it as a
/// plain calibration; a thermal document that does not parse or validate is an error naming the field.
pub fn read_thermal(path: &Path) -> Result<Option<ThermalCalibration>> {
    let name = path.display();
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {name}"))?;
    let v: Value = if path.extension().is_some_and(|e| e == "toml") {
        let t: toml::Table = toml::from_str(&text).with_context(|| format!("{name}: not TOML"))?;
        serde_json::to_value(t)?
    } else {
        serde_json::from_str(&text).with_context(|| format!("{name}: not JSON"))?
    };
    let Some(doc) = thermal_document(&v) else {
        return Ok(None);
    };
    let th: ThermalCalibration = serde_path_to_error::deserialize(doc.clone()).map_err(|e| {
        let at = e.path().to_string();
        let at = if at == "." {
            String::new()
        } else {
            format!(" at `{at}`")
        };
        anyhow::anyhow!("{name}: not a thermal calibration JSON{at}: {}", e.inner())
    })?;
    th.validate().with_context(|| format!("{name}"))?;
    Ok(Some(th))
}

/// A thermal calibration in `format`; `source` names the input in the C header's comment.
pub fn thermal_text(th: &ThermalCalibration, format: Format, source: &str) -> Result<String> {
    Ok(match format {
        Format::Json => serde_json::to_string_pretty(th)? + "\n",
        Format::Toml => toml::to_string_pretty(th).context("the thermal calibration as TOML")?,
        Format::Kalibr => bail!(
            "{source} is a thermal calibration: kalibr's IMU model has no temperature dependence; export it as \
             json, toml or c-header"
        ),
        Format::CHeader => c_header::thermal_header(th, source),
    })
}

/// `ratectl export` of a thermal calibration (read with [`read_thermal`]): the same arguments as
/// [`export`]; the kalibr-only options are refused.
pub fn export_thermal(args: &ExportArgs, th: &ThermalCalibration) -> Result<()> {
    if args.imu_profile.is_some() || args.noise.is_some() || args.recording.is_some() {
        bail!(
            "--imu-profile, --noise and --recording are for --format kalibr only, which a thermal calibration has not"
        );
    }
    let text = thermal_text(th, args.format, &args.calibration.display().to_string())?;
    match &args.output {
        Some(path) => std::fs::write(path, text).with_context(|| format!("cannot write {}", path.display()))?,
        None => print!("{text}"),
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use ratectl_procedures::model::Calibration;

    /// A thermal calibration fitted to exact polynomials (constant, linear, quadratic, cubic over the
    /// parameters) at seven temperatures, lever arm included.
    fn thermal() -> ThermalCalibration {
        use ratectl_procedures::estimate::thermal::{fit_thermal, ThermalOptions};
        use ratectl_procedures::model::Sigma;
        let mut base = Calibration::thesis_table6();
        base.accelerometer.lever_arm_mm = Some([30.0, -20.0, 10.0]);
        let points: Vec<(f64, Calibration)> = [-40.0, -20.0, 0.0, 20.0, 45.0, 65.0, 85.0]
            .iter()
            .map(|&t: &f64| {
                let mut cal = Calibration::default();
                let mut sigma = Calibration::default();
                for (k, (name, v)) in base.named_values().iter().enumerate() {
                    let d: f64 = t - 25.0;
                    let poly = match k % 4 {
                        0 => 0.0,
                        1 => 0.01 * d,
                        2 => 0.01 * d - 2e-4 * d * d,
                        _ => 0.01 * d - 2e-4 * d * d + 3e-6 * d * d * d,
                    };
                    cal.set_named(name, v + poly * v.abs().max(1.0)).unwrap();
                    sigma.set_named(name, 1e-4 * v.abs().max(1.0)).unwrap();
                }
                cal.sigma = Some(Sigma {
                    accelerometer: sigma.accelerometer,
                    gyroscope: sigma.gyroscope,
                });
                (t, cal)
            })
            .collect();
        fit_thermal(&points, &ThermalOptions::default()).unwrap()
    }

    #[test]
    fn the_thermal_c_header_compiles_and_evaluates_as_at() {
        let cc_ok = std::process::Command::new("cc")
            .arg("--version")
            .output()
            .map(|o| o.status.success());
        assert!(
            matches!(cc_ok, Ok(true)),
            "this test compiles C: no working `cc` on PATH (install gcc or clang)"
        );
        let mut th = thermal();
        assert_eq!(th.parameters.len(), 30);
        let most_probable = |k: usize| {
            th.parameters
                .iter()
                .any(|p| p.order_choice.as_ref().is_some_and(|c| c.most_probable == k))
        };
        assert!(most_probable(3) && most_probable(0));
        // The fit carries every order; a file of lower orders (an older one, or one cut by hand) mixes
        // them, and the header pads each with zeros above its own.
        let p = &mut th.parameters[1];
        assert_eq!(p.order, 3);
        p.order = 1;
        p.coefficients.truncate(2);
        p.sigma.truncate(2);
        p.covariance.truncate(2);
        p.covariance.iter_mut().for_each(|r| r.truncate(2));
        th.validate().unwrap();
        let dir = tempfile::tempdir().unwrap();
        let header = thermal_text(&th, Format::CHeader, "thermal */ test.json").unwrap();
        assert!(header.contains("#define RATECTL_THERMAL_REFERENCE_TEMP_C (2.5e1)"));
        assert!(header.contains("#define RATECTL_THERMAL_MIN_TEMP_C (-4e1)"));
        assert!(header.contains("RATECTL_THERMAL_ACCELEROMETER_LEVER_ARM_MM_Z = 29,"));
        std::fs::write(dir.path().join("ratectl_thermal.h"), &header).unwrap();
        let program = r#"#include <stdio.h>
#include <stdlib.h>
#include "ratectl_thermal.h"
int main(int argc, char **argv)
{
    double values[RATECTL_THERMAL_PARAMETER_COUNT], v;
    int a, i;
    for (a = 1; a < argc; a++) {
        double t = strtod(argv[a], NULL);
        if (ratectl_thermal_eval_all(t, values) != 0) {
            printf("refused %d\n", ratectl_thermal_eval(0, t, &v));
            continue;
        }
        for (i = 0; i < RATECTL_THERMAL_PARAMETER_COUNT; i++) {
            printf("%s %.17g\n", ratectl_thermal_names[i], values[i]);
        }
    }
    printf("bad index %d\n", ratectl_thermal_eval(RATECTL_THERMAL_PARAMETER_COUNT, 0.0, &v));
    return 0;
}
"#;
        let src = dir.path().join("thermal_test.c");
        std::fs::write(&src, program).unwrap();
        let exe = dir.path().join("thermal_test");
        let build = std::process::Command::new("cc")
            .args(["-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-pedantic", "-I"])
            .arg(dir.path())
            .arg(&src)
            .arg("-o")
            .arg(&exe)
            .output()
            .unwrap();
        assert!(
            build.status.success(),
            "the thermal header does not compile:\n{}",
            String::from_utf8_lossy(&build.stderr)
        );
        let temps = [-40.0, -12.5, 25.0, 61.3, 85.0];
        let out = std::process::Command::new(&exe)
            .args(temps.iter().map(|t| t.to_string()))
            .args(["-40.01", "85.5", "nan"])
            .output()
            .unwrap();
        assert!(out.status.success());
        let text = String::from_utf8(out.stdout).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), temps.len() * 30 + 4, "{text}");
        for (j, &t) in temps.iter().enumerate() {
            let rust = th.at(t).unwrap().named_values();
            for (k, (name, v)) in rust.iter().enumerate() {
                let (cname, cv) = lines[j * 30 + k].split_once(' ').unwrap();
                assert_eq!(cname, name);
                let cv: f64 = cv.parse().unwrap();
                assert!(
                    (cv - v).abs() <= 1e-12 * v.abs().max(1.0),
                    "{name} at {t} °C: C {cv}, at() {v}"
                );
            }
        }
        assert_eq!(
            lines[temps.len() * 30..],
            ["refused -1", "refused -1", "refused -1", "bad index -2"]
        );
    }

    /// The same document to the last digit or two: serde_json's float parsing is not always the
    /// shortest-round-trip inverse of its printing.
    fn same(a: &Value, b: &Value) -> bool {
        match (a, b) {
            (Value::Number(x), Value::Number(y)) => {
                let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
                (x - y).abs() <= 1e-15 * x.abs().max(y.abs())
            }
            (Value::Array(x), Value::Array(y)) => x.len() == y.len() && x.iter().zip(y).all(|(x, y)| same(x, y)),
            (Value::Object(x), Value::Object(y)) => {
                x.len() == y.len() && x.iter().all(|(k, v)| y.get(k).is_some_and(|w| same(v, w)))
            }
            _ => a == b,
        }
    }

    #[test]
    fn a_thermal_calibration_reads_back_from_its_json_and_toml() {
        let th = thermal();
        let dir = tempfile::tempdir().unwrap();
        for (format, file) in [(Format::Json, "thermal.json"), (Format::Toml, "thermal.toml")] {
            let path = dir.path().join(file);
            std::fs::write(&path, thermal_text(&th, format, file).unwrap()).unwrap();
            let back = read_thermal(&path).unwrap().unwrap();
            let (a, b) = (serde_json::to_value(&back).unwrap(), serde_json::to_value(&th).unwrap());
            assert!(same(&a, &b), "{file} does not read back as written");
        }
        // Inside a document under "thermal"; a plain calibration is not one.
        let wrapped = dir.path().join("run.json");
        let doc = serde_json::json!({"thermal": th, "calibration": Calibration::thesis_table6()});
        std::fs::write(&wrapped, doc.to_string()).unwrap();
        let back = serde_json::to_value(read_thermal(&wrapped).unwrap().unwrap()).unwrap();
        assert!(same(&back, &serde_json::to_value(&th).unwrap()));
        let plain = dir.path().join("cal.json");
        std::fs::write(&plain, serde_json::to_string(&Calibration::thesis_table6()).unwrap()).unwrap();
        assert!(read_thermal(&plain).unwrap().is_none());
        // A damaged one is named.
        let mut v = serde_json::to_value(&th).unwrap();
        v["parameters"][2]["order"] = "two".into();
        std::fs::write(&wrapped, v.to_string()).unwrap();
        let e = format!("{:#}", read_thermal(&wrapped).unwrap_err());
        assert!(
            e.contains("not a thermal calibration JSON at `parameters[2].order`"),
            "{e}"
        );
        let mut v = serde_json::to_value(&th).unwrap();
        v["parameters"][2]["coefficients"] = serde_json::json!([1.0]);
        std::fs::write(&wrapped, v.to_string()).unwrap();
        let e = format!("{:#}", read_thermal(&wrapped).unwrap_err());
        assert!(e.contains("parameters[2] (accelerometer.bias_mg.z)"), "{e}");
        let e = thermal_text(&th, Format::Kalibr, "t.json").unwrap_err().to_string();
        assert!(e.contains("no temperature dependence"), "{e}");
    }
}
