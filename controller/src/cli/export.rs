//! `ratectl export`: a calibration in the formats other tools load.
//!
//! - `json`: the project's own calibration JSON, pretty-printed.
//! - `toml`: the same data as TOML tables (what `load_calibration` reads back from a `.toml` file).
//! - `kalibr`: kalibr's `imu.yaml` (its IMU noise model, SI units) with the deterministic calibration added in
//!   the shape of kalibr's `scale-misalignment` result, plus what that model has no place for.
//! - `c-header`: a self-contained C99 header that compensates one sample exactly as [`ErrorModel`] does.
//!
//! A thermal calibration ([`ThermalCalibration`], every parameter a polynomial in IMU temperature) goes out
//! as `json`, `toml` or a `c-header` with its coefficients, reference temperature, valid range and an
//! evaluation function ([`thermal_text`], [`export_thermal`]); kalibr's model has no temperature.

use anyhow::{bail, Context as _, Result};
use nalgebra::{Matrix3, Vector3};
use ratectl_procedures::estimate::thermal::ThermalCalibration;
use ratectl_procedures::model::{Calibration, ErrorModel};
use ratectl_procedures::G0_MPS2;
use serde_json::Value;
use std::fmt::Write as _;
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
    /// kalibr: the noise from `ratectl allan --json`, a noise run's `noise.json` or its `run --json` output.
    #[arg(long, value_name = "FILE", conflicts_with = "recording")]
    pub noise: Option<PathBuf>,
    /// kalibr: the noise from a recording's `sim_profile.json` attachment, else its `noise.json`.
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
            kalibr_yaml(&cal, &noise, &args.rostopic, &source)
        }
        Format::CHeader => c_header(&cal, &source)?,
    };
    match &args.output {
        Some(path) => std::fs::write(path, text).with_context(|| format!("cannot write {}", path.display()))?,
        None => print!("{text}"),
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------------------
// kalibr

/// kalibr's four noise numbers, SI, and the rate they are discretised at.
#[derive(Debug, Clone, PartialEq)]
pub struct KalibrNoise {
    /// m/s²/√Hz.
    pub accelerometer_noise_density: f64,
    /// m/s³/√Hz.
    pub accelerometer_random_walk: f64,
    /// rad/s/√Hz.
    pub gyroscope_noise_density: f64,
    /// rad/s²/√Hz.
    pub gyroscope_random_walk: f64,
    pub update_rate_hz: f64,
    /// Where the numbers came from, for the file's comment.
    pub source: String,
}

fn kalibr_noise(args: &ExportArgs) -> Result<KalibrNoise> {
    if let Some(p) = &args.imu_profile {
        let profile = ratectl_procedures::model::profile::ImuProfile::from_file(p)?;
        return Ok(noise_from_profile(
            &profile,
            &format!("the IMU profile {}", p.display()),
        ));
    }
    if let Some(p) = &args.noise {
        return noise_from_json(&crate::cli::fit::read_json(p)?, &p.display().to_string());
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
        bail!("{name} has neither a sim_profile.json nor a noise.json attachment to take the noise from");
    }
    bail!(
        "--format kalibr needs the IMU noise: give --imu-profile FILE.toml, --noise noise.json (from `ratectl allan \
         --json` or a noise run) or --recording FILE.mcap"
    )
}

/// The kalibr numbers a simulator profile implies, the largest over the three axes (kalibr has one value
/// per sensor type). White noise: the density itself. Bias random walk: the density of the white noise that
/// drives the first-order Gauss-Markov bias, σ·√(2/τ) (over times short against τ the bias is that random
/// walk; kalibr's bias model has no correlation time).
pub fn noise_from_profile(p: &ratectl_procedures::model::profile::ImuProfile, source: &str) -> KalibrNoise {
    let g = &p.stochastic.gyro;
    let a = &p.stochastic.accel;
    let drive = |sigma: f64, tau_s: f64| if sigma > 0.0 { sigma * (2.0 / tau_s).sqrt() } else { 0.0 };
    let max3 = |f: &dyn Fn(usize) -> f64| (0..3).map(f).fold(0.0, f64::max);
    let deg = std::f64::consts::PI / 180.0;
    KalibrNoise {
        accelerometer_noise_density: max3(&|i| a.noise_density_g_per_rthz[i]) * G0_MPS2,
        accelerometer_random_walk: max3(&|i| drive(a.bias_instability_mg[i] * 1e-3, a.time_constant_s[i])) * G0_MPS2,
        gyroscope_noise_density: max3(&|i| g.noise_density_dps_per_rthz[i]) * deg,
        gyroscope_random_walk: max3(&|i| drive(g.bias_instability_dps[i], g.time_constant_s[i])) * deg,
        update_rate_hz: p.sample_rate_hz,
        source: format!("{source}: white noise density; random walk σ·√(2/τ) of the Gauss-Markov bias"),
    }
}

/// The kalibr numbers of an Allan analysis: each channel's `parameters.kalibr` block (already SI), the
/// largest over the axes and, for a noise run with several static steps, over the steps.
pub fn noise_from_json(v: &Value, source: &str) -> Result<KalibrNoise> {
    let mut out = [0.0f64; 4];
    let mut rate_hz = None;
    let analyses = crate::cli::fit::analysis_parameters(v, source)?;
    for (k, (rate, params)) in analyses.iter().enumerate() {
        let at = if analyses.len() > 1 {
            format!("steps[{k}].")
        } else {
            String::new()
        };
        for (p, ch) in params.iter().zip(crate::cli::fit::CHANNELS) {
            let num = |key: &str| {
                p.pointer(&format!("/kalibr/{key}/value")).and_then(Value::as_f64).with_context(|| {
                    let from = p.pointer("/kalibr/random_walk_from").and_then(Value::as_str).unwrap_or("?");
                    format!(
                        "{source}: `{at}channels.{ch}.parameters.kalibr.{key}.value` is missing (random walk from: {from})"
                    )
                })
            };
            let (n, w) = (num("noise_density")?, num("random_walk")?);
            let base = if ch.starts_with('g') { 2 } else { 0 };
            out[base] = out[base].max(n);
            out[base + 1] = out[base + 1].max(w);
        }
        rate_hz = rate_hz.or(*rate);
    }
    Ok(KalibrNoise {
        accelerometer_noise_density: out[0],
        accelerometer_random_walk: out[1],
        gyroscope_noise_density: out[2],
        gyroscope_random_walk: out[3],
        update_rate_hz: rate_hz.with_context(|| format!("{source}: no `rate_hz`"))?,
        source: format!("{source}: the Allan fit's kalibr block"),
    })
}

/// A float as YAML 1.1 (PyYAML, which kalibr uses) reads it: a dot and a signed exponent, shortest digits
/// that round-trip.
fn yaml_f64(v: f64) -> String {
    let s = format!("{v:e}");
    let (mantissa, exp) = s.split_once('e').unwrap_or((&s, "0"));
    let mantissa = if mantissa.contains('.') {
        mantissa.to_string()
    } else {
        format!("{mantissa}.0")
    };
    let exp = if exp.starts_with('-') {
        exp.to_string()
    } else {
        format!("+{exp}")
    };
    format!("{mantissa}e{exp}")
}

fn yaml_matrix(m: &Matrix3<f64>) -> String {
    let rows: Vec<String> = (0..3)
        .map(|r| {
            format!(
                "[{}]",
                (0..3).map(|c| yaml_f64(m[(r, c)])).collect::<Vec<_>>().join(", ")
            )
        })
        .collect();
    format!("[{}]", rows.join(", "))
}

fn yaml_vector(v: &Vector3<f64>) -> String {
    format!("[{}, {}, {}]", yaml_f64(v.x), yaml_f64(v.y), yaml_f64(v.z))
}

/// K = L·Q with L lower triangular (positive diagonal) and Q a rotation: kalibr's intrinsics are lower
/// triangular, the rest of K is a rotation of the frame. From the QR decomposition of Kᵀ = Qᵀ·Lᵀ.
pub fn lq(k: &Matrix3<f64>) -> (Matrix3<f64>, Matrix3<f64>) {
    let qr = k.transpose().qr();
    let (q, r) = (qr.q(), qr.r());
    let d = Matrix3::from_diagonal(&r.diagonal().map(|x| if x < 0.0 { -1.0 } else { 1.0 }));
    // (Q·D)(D·R) = Q·R, with D·R's diagonal positive.
    ((d * r).transpose(), (q * d).transpose())
}

/// kalibr's scale-misalignment model of the same calibration (kalibr's frame i, rad/s and m/s²):
///
/// ```text
/// a~ = M_a · f_i + b_a                              f_i = C_i_r · f_r (r: ratectl's IMU frame)
/// w~ = M_g · C_gyro_i · w_i + A · C_gyro_i · f_i + b_g
/// ```
///
/// With K_a = M_a·C_i_r and K_g·C_i_rᵀ = M_g·C_gyro_i (both LQ), ratectl's model is reproduced exactly:
/// A·C_gyro_i·C_i_r = diag(G), in (rad/s)/(m/s²).
pub struct KalibrIntrinsics {
    pub accel_m: Matrix3<f64>,
    pub c_i_r: Matrix3<f64>,
    pub gyro_m: Matrix3<f64>,
    pub c_gyro_i: Matrix3<f64>,
    pub gyro_a: Matrix3<f64>,
}

pub fn kalibr_intrinsics(m: &ErrorModel) -> KalibrIntrinsics {
    let (accel_m, c_i_r) = lq(&m.accel_k);
    let (gyro_m, c_gyro_i) = lq(&(m.gyro_k * c_i_r.transpose()));
    let g_si = Matrix3::from_diagonal(&m.gyro_g_sens_dps_per_g) * (std::f64::consts::PI / 180.0 / G0_MPS2);
    let gyro_a = g_si * c_i_r.transpose() * c_gyro_i.transpose();
    KalibrIntrinsics {
        accel_m,
        c_i_r,
        gyro_m,
        c_gyro_i,
        gyro_a,
    }
}

fn kalibr_yaml(cal: &Calibration, n: &KalibrNoise, rostopic: &str, source: &str) -> String {
    let m = cal.model();
    let k = kalibr_intrinsics(&m);
    let deg = std::f64::consts::PI / 180.0;
    let mut s = String::new();
    let _ = write!(
        s,
        "# kalibr IMU configuration (imu.yaml), written by ratectl export from {source}.\n\
         # Noise from {}.\n\
         # The largest value over the three axes (kalibr has one per sensor type); continuous-time densities,\n\
         # which kalibr discretises with update_rate.\n\
         rostopic: {rostopic}\n\
         update_rate: {}  # Hz\n\
         accelerometer_noise_density: {}  # m/s^2/sqrt(Hz)\n\
         accelerometer_random_walk: {}  # m/s^3/sqrt(Hz)\n\
         gyroscope_noise_density: {}  # rad/s/sqrt(Hz)\n\
         gyroscope_random_walk: {}  # rad/s^2/sqrt(Hz)\n",
        n.source,
        yaml_f64(n.update_rate_hz),
        yaml_f64(n.accelerometer_noise_density),
        yaml_f64(n.accelerometer_random_walk),
        yaml_f64(n.gyroscope_noise_density),
        yaml_f64(n.gyroscope_random_walk),
    );
    let _ = write!(
        s,
        "\n# The deterministic calibration in kalibr's scale-misalignment IMU model, in the shape of kalibr's result\n\
         # file (kalibr_calibrate_imu_camera takes no intrinsics as input; these are for tools that read its results):\n\
         #   a~ = M_a f_i + b_a,   w~ = M_g C_gyro_i w_i + A C_gyro_i f_i + b_g   (rad/s, m/s^2; frame i)\n\
         # M lower triangular. Frame i is ratectl's IMU frame turned by ratectl.C_i_imu (f_i = C_i_imu f_imu):\n\
         # kalibr's accelerometer M has no upper triangle, so that part of ratectl's K_a is a rotation here.\n\
         model: scale-misalignment\n\
         accelerometers:\n  M: {}\n\
         gyroscopes:\n  M: {}\n  A: {}  # (rad/s)/(m/s^2)\n  C_gyro_i: {}\n",
        yaml_matrix(&k.accel_m),
        yaml_matrix(&k.gyro_m),
        yaml_matrix(&k.gyro_a),
        yaml_matrix(&k.c_gyro_i),
    );
    let _ = write!(
        s,
        "\n# What kalibr's model has no place for: its biases are estimated states, not intrinsics, and it has no\n\
         # scale-factor asymmetry or nonlinearity. ratectl's own parameters (calibration JSON units) are kept here.\n\
         ratectl:\n  C_i_imu: {}\n  accelerometer_bias_mps2: {}\n  gyroscope_bias_radps: {}\n  \
         accelerometer_k: {}  # I + diag(S_a) + M_a\n  gyroscope_k: {}  # I + diag(S_g) + M_g\n  \
         gyroscope_g_sensitivity_dps_per_g: {}\n",
        yaml_matrix(&k.c_i_r),
        yaml_vector(&(m.accel_bias_g * G0_MPS2)),
        yaml_vector(&(m.gyro_bias_dps * deg)),
        yaml_matrix(&m.accel_k),
        yaml_matrix(&m.gyro_k),
        yaml_vector(&m.gyro_g_sens_dps_per_g),
    );
    let optional = [
        (
            "gyroscope_scale_factor_asymmetry_ppm",
            cal.gyroscope.scale_factor_asymmetry_ppm,
        ),
        (
            "gyroscope_nonlinearity_ppm_per_dps",
            cal.gyroscope.nonlinearity_ppm_per_dps,
        ),
        // kalibr's r_b is the offset of a second IMU from the reference one, not of the accelerometers.
        ("accelerometer_lever_arm_mm", cal.accelerometer.lever_arm_mm),
    ];
    for (name, v) in optional {
        if let Some(v) = v {
            let _ = writeln!(s, "  {name}: {}", yaml_vector(&Vector3::from(v)));
        }
    }
    s
}

// ---------------------------------------------------------------------------------------------------------
// C header

/// A C double literal that reads back as exactly `v`.
fn c_f64(v: f64) -> String {
    // C accepts "1e0" and "-2.5e-3" as they are; the shortest round-trip digits keep the value exact.
    format!("{v:e}")
}

fn c_vector(v: &Vector3<f64>) -> String {
    format!("{{{}, {}, {}}}", c_f64(v.x), c_f64(v.y), c_f64(v.z))
}

fn c_matrix(m: &Matrix3<f64>) -> String {
    let rows: Vec<String> = (0..3)
        .map(|r| format!("{{{}, {}, {}}}", c_f64(m[(r, 0)]), c_f64(m[(r, 1)]), c_f64(m[(r, 2)])))
        .collect();
    format!("{{{}}}", rows.join(", "))
}

fn c_header(cal: &Calibration, source: &str) -> Result<String> {
    let m = cal.model();
    let inv = |k: &Matrix3<f64>, what: &str| {
        k.try_inverse()
            .with_context(|| format!("{source}: the {what} matrix I + diag(S) + M is singular"))
    };
    let (ka_inv, kg_inv) = (inv(&m.accel_k, "accelerometer")?, inv(&m.gyro_k, "gyroscope")?);
    let rate_terms = m.gyro_sf_asymmetry != Vector3::zeros() || m.gyro_nonlinearity_per_dps != Vector3::zeros();
    let json = serde_json::to_string(cal)?;
    // A file name with "*/" in it would end the comment.
    let source = source.replace("*/", "*\\/");
    let mut s = String::new();
    let _ = write!(
        s,
        r#"/* ratectl IMU compensation, written by `ratectl export --format c-header` from {source}.
 *
 * Self-contained C99. Include it in one or more translation units; everything is static.
 *
 * Units and frame. Input: one raw sample as the IMU outputs it, accelerometers in g (1 g = 9.80665 m/s^2)
 * and gyroscopes in deg/s, on the IMU's own sensor axes (ratectl's IMU frame I: the frame the calibration
 * was fitted in). Output: specific force in g and angular rate in deg/s in the same frame.
 *
 * Model (thesis eq. 4.5, 4.7; calibration JSON units converted to plain ratios):
 *   a~ = K_a f + b_a
 *   w~ = K_g w + b_g + G .* f + 0.5 A .* |w| + N .* w .* w      (K = I + diag(S) + M)
 * Compensation (thesis eq. 5.17, 5.18), exactly as ratectl's ErrorModel does it:
 *   f = K_a^-1 (a~ - b_a)
 *   w = K_g^-1 (w~ - b_g - G .* f), then, when A or N is non-zero, 6 fixed-point passes
 *   w = K_g^-1 (w~ - b_g - G .* f - 0.5 A .* |w| - N .* w .* w).
 * The accelerometer lever arm is carried for reference only: ErrorModel does not remove the centripetal
 * term (it needs the rate about the rotation centre, not the IMU's).
 *
 * The calibration: {json}
 */
#ifndef RATECTL_CALIBRATION_H
#define RATECTL_CALIBRATION_H

#include <math.h>

typedef struct {{
    /* (I + diag(S_a) + M_a)^-1, dimensionless, row-major: f = accel_k_inv (a~ - b_a). */
    double accel_k_inv[3][3];
    double accel_bias_g[3];
    /* (I + diag(S_g) + M_g)^-1, dimensionless, row-major. */
    double gyro_k_inv[3][3];
    double gyro_bias_dps[3];
    double gyro_g_sensitivity_dps_per_g[3];
    /* S+ - S-, a ratio (ppm * 1e-6); 0 when not calibrated. */
    double gyro_sf_asymmetry[3];
    /* The quadratic term, per deg/s (ppm per deg/s * 1e-6); 0 when not calibrated. */
    double gyro_nonlinearity_per_dps[3];
    /* The accelerometers' offset from the rotation centre, IMU frame, m (not used by the compensation). */
    double accel_lever_arm_m[3];
    /* Non-zero when the asymmetry or nonlinearity is: the gyro compensation iterates. */
    int gyro_rate_terms;
}} ratectl_calibration_t;

static const ratectl_calibration_t RATECTL_CALIBRATION = {{
    {ka_inv},
    {ba},
    {kg_inv},
    {bg},
    {gs},
    {asym},
    {nl},
    {lever},
    {rate_terms},
}};

static inline void ratectl_mul3(const double k[3][3], const double v[3], double out[3])
{{
    int i;
    for (i = 0; i < 3; i++) {{
        out[i] = k[i][0] * v[0] + k[i][1] * v[1] + k[i][2] * v[2];
    }}
}}

/* Compensates one sample: accel_raw_g, gyro_raw_dps in; accel_g, gyro_dps out (IMU frame). The outputs may
 * not alias the inputs. */
static inline void ratectl_compensate(const ratectl_calibration_t *c, const double accel_raw_g[3],
                                      const double gyro_raw_dps[3], double accel_g[3], double gyro_dps[3])
{{
    double d[3], linear[3], y[3];
    int i, pass;
    for (i = 0; i < 3; i++) {{
        d[i] = accel_raw_g[i] - c->accel_bias_g[i];
    }}
    ratectl_mul3(c->accel_k_inv, d, accel_g);
    for (i = 0; i < 3; i++) {{
        linear[i] = gyro_raw_dps[i] - c->gyro_bias_dps[i] - c->gyro_g_sensitivity_dps_per_g[i] * accel_g[i];
    }}
    ratectl_mul3(c->gyro_k_inv, linear, gyro_dps);
    if (c->gyro_rate_terms) {{
        /* The rate terms are below 1e-3 of the rate: each pass gains three digits. */
        for (pass = 0; pass < 6; pass++) {{
            for (i = 0; i < 3; i++) {{
                y[i] = linear[i] - 0.5 * c->gyro_sf_asymmetry[i] * fabs(gyro_dps[i])
                       - c->gyro_nonlinearity_per_dps[i] * gyro_dps[i] * gyro_dps[i];
            }}
            ratectl_mul3(c->gyro_k_inv, y, gyro_dps);
        }}
    }}
}}

#endif /* RATECTL_CALIBRATION_H */
"#,
        ka_inv = c_matrix(&ka_inv),
        ba = c_vector(&m.accel_bias_g),
        kg_inv = c_matrix(&kg_inv),
        bg = c_vector(&m.gyro_bias_dps),
        gs = c_vector(&m.gyro_g_sens_dps_per_g),
        asym = c_vector(&m.gyro_sf_asymmetry),
        nl = c_vector(&m.gyro_nonlinearity_per_dps),
        lever = c_vector(&m.lever_arm_m),
        rate_terms = i32::from(rate_terms),
    );
    Ok(s)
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
        Format::CHeader => thermal_c_header(th, source),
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

/// `accelerometer.bias_mg.x` as a C identifier: `ACCELEROMETER_BIAS_MG_X`.
fn c_identifier(name: &str) -> String {
    name.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() {
                c.to_ascii_uppercase()
            } else {
                '_'
            }
        })
        .collect()
}

fn thermal_c_header(th: &ThermalCalibration, source: &str) -> String {
    use ratectl_procedures::estimate::thermal::MAX_ORDER;
    let n = th.parameters.len();
    let [lo, hi] = th.valid_range_c;
    // A file name with "*/" in it would end the comment.
    let source = source.replace("*/", "*\\/");
    let mut s = String::new();
    let _ = write!(
        s,
        r#"/* ratectl thermal calibration, written by `ratectl export --format c-header` from {source}.
 *
 * Self-contained C99. Include it in one or more translation units; everything is static.
 *
 * Every calibration parameter p (named as in ratectl's calibration JSON, its unit in its name:
 * accelerometer.bias_mg.x is in mg) is a polynomial in the IMU temperature T, deg C:
 *   p(T) = sum_k c_k (T - RATECTL_THERMAL_REFERENCE_TEMP_C)^k,   c_k in the parameter's unit per degC^k.
 * The polynomials hold from RATECTL_THERMAL_MIN_TEMP_C to RATECTL_THERMAL_MAX_TEMP_C, the temperatures
 * they were fitted over. Outside, ratectl_thermal_eval refuses (returns -1, writes nothing): do not
 * compensate there, a polynomial outside its data can go anywhere.
 * The parameters at T are the calibration at T: compensate as ratectl's ErrorModel does (the
 * calibration header of `ratectl export --format c-header` of a plain calibration).
 */
#ifndef RATECTL_THERMAL_CALIBRATION_H
#define RATECTL_THERMAL_CALIBRATION_H

#define RATECTL_THERMAL_REFERENCE_TEMP_C ({t_ref})
#define RATECTL_THERMAL_MIN_TEMP_C ({lo})
#define RATECTL_THERMAL_MAX_TEMP_C ({hi})
#define RATECTL_THERMAL_MAX_ORDER {MAX_ORDER}
#define RATECTL_THERMAL_PARAMETER_COUNT {n}

/* The parameters' indices into the tables below. */
enum {{
"#,
        t_ref = c_f64(th.reference_temp_c),
        lo = c_f64(lo),
        hi = c_f64(hi),
    );
    for (i, p) in th.parameters.iter().enumerate() {
        let _ = writeln!(s, "    RATECTL_THERMAL_{} = {i},", c_identifier(&p.name));
    }
    s.push_str("};\n\n/* The parameters' names, as ratectl's calibration JSON has them. */\n");
    let _ = writeln!(
        s,
        "static const char *const ratectl_thermal_names[RATECTL_THERMAL_PARAMETER_COUNT] = {{"
    );
    for p in &th.parameters {
        let _ = writeln!(s, "    \"{}\",", p.name);
    }
    s.push_str("};\n\n/* The order of each polynomial. */\n");
    let _ = writeln!(
        s,
        "static const int ratectl_thermal_order[RATECTL_THERMAL_PARAMETER_COUNT] = {{"
    );
    for p in &th.parameters {
        let _ = writeln!(s, "    {}, /* {} */", p.order, p.name);
    }
    s.push_str("};\n\n/* c_0 .. c_3 of each parameter, its unit per degC^k; zero above its order. */\n");
    let _ = writeln!(
        s,
        "static const double ratectl_thermal_coefficients[RATECTL_THERMAL_PARAMETER_COUNT][RATECTL_THERMAL_MAX_ORDER + 1] = {{"
    );
    for p in &th.parameters {
        let c: Vec<String> = (0..=MAX_ORDER)
            .map(|k| c_f64(p.coefficients.get(k).copied().unwrap_or(0.0)))
            .collect();
        let _ = writeln!(s, "    {{{}}}, /* {} */", c.join(", "), p.name);
    }
    s.push_str(
        r#"};

/* One parameter (a RATECTL_THERMAL_... index) at temp_c, deg C, into *value, in the parameter's unit.
 * Returns 0; -1, writing nothing, when temp_c is outside the valid range (or NaN); -2 for a bad index. */
static inline int ratectl_thermal_eval(int parameter, double temp_c, double *value)
{
    double d, v = 0.0;
    int k;
    if (parameter < 0 || parameter >= RATECTL_THERMAL_PARAMETER_COUNT) {
        return -2;
    }
    if (!(temp_c >= RATECTL_THERMAL_MIN_TEMP_C && temp_c <= RATECTL_THERMAL_MAX_TEMP_C)) {
        return -1;
    }
    d = temp_c - RATECTL_THERMAL_REFERENCE_TEMP_C;
    /* Horner's rule, as ratectl evaluates it. */
    for (k = ratectl_thermal_order[parameter]; k >= 0; k--) {
        v = v * d + ratectl_thermal_coefficients[parameter][k];
    }
    *value = v;
    return 0;
}

/* Every parameter at temp_c into values[RATECTL_THERMAL_PARAMETER_COUNT], by index. Returns 0; -1, writing
 * nothing, outside the valid range. */
static inline int ratectl_thermal_eval_all(double temp_c, double values[RATECTL_THERMAL_PARAMETER_COUNT])
{
    int i;
    if (!(temp_c >= RATECTL_THERMAL_MIN_TEMP_C && temp_c <= RATECTL_THERMAL_MAX_TEMP_C)) {
        return -1;
    }
    for (i = 0; i < RATECTL_THERMAL_PARAMETER_COUNT; i++) {
        (void)ratectl_thermal_eval(i, temp_c, &values[i]);
    }
    return 0;
}

#endif /* RATECTL_THERMAL_CALIBRATION_H */
"#,
    );
    s
}

#[cfg(test)]
mod tests {
    use super::*;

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
        let th = thermal();
        assert_eq!(th.parameters.len(), 30);
        assert!(th.parameters.iter().any(|p| p.order == 3) && th.parameters.iter().any(|p| p.order == 0));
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

    #[test]
    fn yaml_floats_have_a_dot_and_a_signed_exponent_and_round_trip() {
        for v in [1.0, -2.5e-3, 1.0039, 0.0, 123456.789, 7.5879e-3] {
            let s = yaml_f64(v);
            let (m, e) = s.split_once('e').unwrap();
            assert!(m.contains('.') && (e.starts_with('+') || e.starts_with('-')), "{s}");
            assert_eq!(s.parse::<f64>().unwrap(), v);
        }
    }

    #[test]
    fn lq_gives_a_lower_triangle_times_a_rotation() {
        let k = Calibration::thesis_table6().model().gyro_k;
        let (l, q) = lq(&k);
        assert!(l[(0, 1)] == 0.0 && l[(0, 2)] == 0.0 && l[(1, 2)].abs() < 1e-15);
        assert!((0..3).all(|i| l[(i, i)] > 0.0));
        assert!((q * q.transpose() - Matrix3::identity()).norm() < 1e-14 && (q.determinant() - 1.0).abs() < 1e-14);
        assert!((l * q - k).norm() < 1e-14);
    }
}
