//! How a calibration is fitted from the command line: the estimator, the optional terms, and where the
//! noise model behind the uncertainties comes from (an IMU profile, a noise analysis, or the simulator's
//! profile recorded with a run).

use anyhow::{bail, Context as _, Result};
use ratectl_procedures::fit::{Estimator, FitOptions, Term};
use ratectl_procedures::site::Site;
use ratectl_procedures::uncertainty::{ChannelNoise, NoiseModel};
use ratectl_recordings::Recording;
use serde_json::Value;
use sim_table::ImuProfile;
use std::path::{Path, PathBuf};

#[derive(clap::Args, Debug, Clone, Default)]
pub struct FitArgs {
    /// `gls` (default: weighs the step means by their covariance under the noise model) or `ols` (the
    /// thesis method, equal weights).
    #[arg(long, default_value = "gls", value_parser = parse_estimator)]
    pub estimator: Estimator,
    /// Optional model terms to adopt, comma-separated: asymmetry, nonlinearity, lever-arm. The others are
    /// tested and offered when the data support them.
    #[arg(long, value_name = "LIST", value_parser = parse_terms, default_value = "")]
    pub terms: Terms,
    /// The noise model from an IMU profile (TOML, as sim-table takes).
    #[arg(long, value_name = "FILE", conflicts_with = "noise")]
    pub imu_profile: Option<PathBuf>,
    /// The noise model from a noise analysis (`ratectl allan --json` output).
    #[arg(long, value_name = "FILE")]
    pub noise: Option<PathBuf>,
}

/// The `--terms` list.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Terms(pub Vec<Term>);

fn parse_estimator(s: &str) -> std::result::Result<Estimator, String> {
    s.parse()
}

fn parse_terms(s: &str) -> std::result::Result<Terms, String> {
    Term::parse_list(s).map(Terms)
}

/// The noise model of an IMU profile: its white noise and Gauss-Markov bias per channel. `None` for a
/// profile without noise on some channel (a noise-free simulation): σ then comes from the residuals.
pub fn noise_from_profile(p: &ImuProfile, source: &str) -> Option<NoiseModel> {
    let g = &p.stochastic.gyro;
    let a = &p.stochastic.accel;
    let m = NoiseModel {
        sample_rate_hz: p.sample_rate_hz,
        gyro_dps: [0, 1, 2].map(|k| ChannelNoise {
            white_density: g.noise_density_dps_per_rthz[k],
            gm_sigma: g.bias_instability_dps[k],
            gm_tau_s: g.time_constant_s[k],
        }),
        accel_g: [0, 1, 2].map(|k| ChannelNoise {
            white_density: a.noise_density_g_per_rthz[k],
            gm_sigma: a.bias_instability_mg[k] * 1e-3,
            gm_tau_s: a.time_constant_s[k],
        }),
        source: source.to_string(),
    };
    m.validate().is_ok().then_some(m)
}

/// The noise model of a noise analysis (`allan --json`): each channel's white noise (`random_walk`, in
/// the channel's unit/√Hz) and, where the analysis kept one, its Gauss-Markov term.
pub fn noise_from_analysis(doc: &Value, rate_hz: f64, source: &str) -> Result<NoiseModel> {
    let channel = |name: &str| -> Result<ChannelNoise> {
        let p = doc
            .pointer(&format!("/channels/{name}/parameters"))
            .with_context(|| format!("{source}: no channels.{name}.parameters (not an `allan --json` document?)"))?;
        let white = p
            .pointer("/random_walk/value")
            .and_then(Value::as_f64)
            .with_context(|| format!("{source}: channel {name} has no white noise (random_walk) term"))?;
        let (sigma, tau) = match (
            p.pointer("/gauss_markov/sigma/value").and_then(Value::as_f64),
            p.pointer("/gauss_markov/tau_s/value").and_then(Value::as_f64),
        ) {
            (Some(s), Some(t)) => (s, t),
            _ => (0.0, 0.0),
        };
        Ok(ChannelNoise {
            white_density: white,
            gm_sigma: sigma,
            gm_tau_s: tau,
        })
    };
    let rate = doc
        .pointer("/channels/gx/parameters/rate_hz")
        .and_then(Value::as_f64)
        .unwrap_or(rate_hz);
    let m = NoiseModel {
        sample_rate_hz: rate,
        gyro_dps: [channel("gx")?, channel("gy")?, channel("gz")?],
        accel_g: [channel("ax")?, channel("ay")?, channel("az")?],
        source: source.to_string(),
    };
    m.validate()?;
    Ok(m)
}

fn read_json(path: &Path) -> Result<Value> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))
}

/// The noise model the arguments name, else the simulator profile a recording carries, else none.
pub fn noise_model(args: &FitArgs, rec: Option<&Recording>, rate_hz: f64) -> Result<Option<NoiseModel>> {
    if let Some(p) = &args.imu_profile {
        let profile = ImuProfile::from_file(p)?;
        let source = format!("IMU profile {}", p.display());
        return noise_from_profile(&profile, &source)
            .map(Some)
            .with_context(|| format!("{source} has a channel without noise: it gives no noise model"));
    }
    if let Some(p) = &args.noise {
        let doc = read_json(p)?;
        return noise_from_analysis(&doc, rate_hz, &format!("noise analysis {}", p.display())).map(Some);
    }
    if let Some(v) = rec.and_then(|r| r.attachments.get("sim_profile.json")) {
        let profile: ImuProfile =
            serde_json::from_value(v.clone()).context("the recording's sim_profile.json is not an IMU profile")?;
        return Ok(noise_from_profile(
            &profile,
            "the simulator's IMU profile (sim_profile.json)",
        ));
    }
    Ok(None)
}

pub fn options(args: &FitArgs, noise: Option<NoiseModel>, site: Site) -> Result<FitOptions> {
    if args.estimator == Estimator::Gls && noise.is_none() {
        tracing::warn!(
            "no noise model (--imu-profile or --noise): GLS cannot weigh the steps, so the fit is the thesis method (OLS) and σ comes from the residuals"
        );
    }
    let mut terms = args.terms.0.clone();
    terms.dedup();
    if terms.len() != args.terms.0.len() {
        bail!("--terms names a term twice");
    }
    Ok(FitOptions {
        estimator: args.estimator,
        noise,
        terms,
        site,
    })
}
