//! `ratectl fit`, and how a calibration is fitted from the command line everywhere (`run`, `tui`, `bench
//! accuracy`, `procedure plan`): the estimator, the optional terms, and where the
//! noise model behind the uncertainties comes from (an IMU profile, a noise analysis, or the simulator's
//! profile recorded with a run).

use anyhow::{bail, Context as _, Result};
use ratectl_procedures::estimate::fit::{Estimator, FitOptions, FixtureTilt, Term};
use ratectl_procedures::estimate::uncertainty::{ChannelNoise, NoiseModel};
use ratectl_procedures::geometry::site::Site;
use ratectl_procedures::model::profile::ImuProfile;
use ratectl_procedures::model::Calibration;
use ratectl_procedures::noise::document::{AllanDocument, NoiseRunDocument, ParameterTerms};
use ratectl_procedures::noise::Channel;
use ratectl_procedures::procedure::Procedure;
use ratectl_recordings::Recording;
use serde_json::Value;
use std::path::{Path, PathBuf};

/// `ratectl fit`: a recording (or its parts), or a CSV that follows a procedure.
#[derive(clap::Args)]
pub struct FitCommand {
    /// A recording made by `ratectl run`; several are the parts of one run (`run --resume`), oldest first.
    pub recordings: Vec<PathBuf>,
    /// The procedure the CSV data follow (with --csv).
    #[arg(long, requires = "csv")]
    pub procedure: Option<String>,
    /// CSV with the header t_s,step,gx_dps,gy_dps,gz_dps,ax_g,ay_g,az_g.
    #[arg(long, value_name = "FILE", requires = "procedure", conflicts_with = "recordings")]
    pub csv: Option<PathBuf>,
    /// Also write the calibration JSON to this file.
    #[arg(long, short, value_name = "FILE")]
    pub output: Option<PathBuf>,
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub fit: FitArgs,
}

/// `ratectl fit`: fits, verifies and prints the calibration; `--output` writes its JSON too.
pub fn fit_cmd(args: FitCommand, cfg: &crate::config::Config) -> Result<std::process::ExitCode> {
    let mut recs_read = Vec::new();
    let (steps, truth, noise, rate_hz) = match (args.recordings.is_empty(), args.csv) {
        (false, None) => {
            let (recs, steps) = crate::engine::resume::read_parts(&args.recordings)?;
            // The run's results are attached to the part that finished it.
            let attached = |name: &str| recs.iter().rev().find(|r| r.attachments.contains_key(name));
            let truth = attached("truth.json")
                .and_then(|r| r.attachments.get("truth.json"))
                .map(|v| serde_json::from_value::<Calibration>(v.clone()))
                .transpose()?;
            let rec = attached("sim_profile.json").or(recs.last());
            let rate_hz = recs.first().map_or(0.0, |r| r.sample_rate_hz);
            if let Some(r) = recs.iter().find(|r| r.sample_rate_hz != rate_hz) {
                bail!(
                    "the parts differ in sample rate ({} Hz and {} Hz): not one run",
                    rate_hz,
                    r.sample_rate_hz
                );
            }
            let noise = noise_model(&args.fit, rec)?;
            recs_read = recs;
            (steps, truth, noise, rate_hz)
        }
        (true, Some(csv)) => {
            let name = args.procedure.unwrap_or_default();
            let p = Procedure::load(&name, &cfg.context())?;
            let noise = noise_model(&args.fit, None)?;
            // A CSV carries no timing: its dwells are taken as the procedure's, at its sample rate.
            (
                ratectl_procedures::procedure::csv::read(&csv, &p)?,
                None,
                noise,
                p.sample_rate_hz,
            )
        }
        _ => bail!("give a recording, or --procedure P --csv FILE"),
    };
    let mut opts = options(&args.fit, noise, cfg.site, rate_hz)?;
    if let [rec] = recs_read.as_slice() {
        opts.fixture = fixture_from_recording(rec)?;
    }
    let result = ratectl_procedures::estimate::fit::fit(&steps, &opts)?;
    let ver = ratectl_procedures::estimate::verify::verify(&steps, &result.model);
    if let Some(out) = args.output {
        std::fs::write(&out, serde_json::to_string_pretty(&result.calibration())? + "\n")
            .with_context(|| format!("cannot write {}", out.display()))?;
    }
    crate::output::report::print_result(&result, &ver, truth.as_ref(), None, args.json)?;
    Ok(std::process::ExitCode::SUCCESS)
}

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
    /// Where the fit's noise model comes from: `run` (estimated from this run's own dwells and step means),
    /// `profile` (the IMU profile: --imu-profile, or the simulator's), `none` (the thesis method, σ from the
    /// residuals as if the step means were white), or a FILE (an IMU profile .toml or a noise analysis
    /// .json). Default: --imu-profile or --noise when given, else the simulator's profile, else `run`.
    #[arg(long, value_name = "none|run|profile|FILE", value_parser = parse_noise_choice)]
    pub noise_model: Option<NoiseChoice>,
}

/// `--noise-model`.
#[derive(Debug, Clone, PartialEq)]
pub enum NoiseChoice {
    None,
    Run,
    Profile,
    File(PathBuf),
}

fn parse_noise_choice(s: &str) -> std::result::Result<NoiseChoice, String> {
    Ok(match s {
        "none" => NoiseChoice::None,
        "run" => NoiseChoice::Run,
        "profile" => NoiseChoice::Profile,
        "" => return Err("give none, run, profile or a file".into()),
        path => NoiseChoice::File(PathBuf::from(path)),
    })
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

/// One analysis of a noise-analysis document, as the fit and the kalibr export take it.
pub struct Analysis {
    /// `steps[k].` in a document of several analyses (a noise run's), else empty: where in the document the
    /// analysis is, for messages.
    pub at: String,
    pub rate_hz: f64,
    /// Every channel's noise parameters, in [`Channel::ALL`] order.
    pub channels: Vec<ParameterTerms>,
}

/// Every analysis in a noise-analysis document: `allan --json` itself, a noise run's `noise.json` (one
/// analysis per static step, under `steps`) or the `run --json` of a noise run (that, under `noise`). Each
/// must have all six channels with their parameters; the errors name what is missing or wrong where.
pub fn read_analyses(v: &Value, source: &str) -> Result<Vec<Analysis>> {
    fn typed<T: serde::de::DeserializeOwned>(v: &Value, source: &str) -> Result<T> {
        serde_path_to_error::deserialize(v).map_err(|e| anyhow::anyhow!("{source}: `{}`: {}", e.path(), e.inner()))
    }
    let v = v.get("noise").unwrap_or(v);
    let docs: Vec<AllanDocument<ParameterTerms>> = match (v.get("channels"), v.get("steps")) {
        (Some(_), _) => vec![typed(v, source)?],
        (None, Some(Value::Array(steps))) if !steps.is_empty() => {
            typed::<NoiseRunDocument<ParameterTerms>>(v, source)?.steps
        }
        _ => bail!("{source}: not an Allan analysis: expected `channels` (allan --json) or `steps` (noise.json)"),
    };
    let several = docs.len() > 1;
    docs.into_iter()
        .enumerate()
        .map(|(k, mut doc)| {
            let at = if several { format!("steps[{k}].") } else { String::new() };
            let channels = Channel::ALL
                .iter()
                .map(|ch| {
                    let name = ch.name();
                    let c = doc
                        .channels
                        .remove(ch)
                        .with_context(|| format!("{source}: no channel `{at}channels.{name}`"))?;
                    let why = c.parameters_error.as_deref().unwrap_or("no parameters");
                    let why = format!("{source}: `{at}channels.{name}` has no noise parameters ({why})");
                    c.parameters.context(why)
                })
                .collect::<Result<_>>()?;
            Ok(Analysis {
                at,
                rate_hz: doc.rate_hz,
                channels,
            })
        })
        .collect()
}

/// The noise model of a noise analysis: each channel's white noise (`random_walk`, in the channel's
/// unit/√Hz) and, where the analysis kept one, its Gauss-Markov term. Over several analyses (a noise run's
/// static steps) the largest of each, so that σ is not too small.
pub fn noise_from_analysis(doc: &Value, source: &str) -> Result<NoiseModel> {
    let analyses = read_analyses(doc, source)?;
    let mut channels = [ChannelNoise::default(); 6];
    for a in &analyses {
        for ((out, p), ch) in channels.iter_mut().zip(&a.channels).zip(Channel::ALL) {
            let white = p
                .random_walk
                .as_ref()
                .with_context(|| format!("{source}: channel {} has no white noise (random_walk) term", ch.name()))?;
            out.white_density = out.white_density.max(white.estimate.value);
            if let Some(gm) = &p.gauss_markov {
                if gm.sigma.estimate.value > out.gm_sigma {
                    (out.gm_sigma, out.gm_tau_s) = (gm.sigma.estimate.value, gm.tau_s.value);
                }
            }
        }
    }
    let m = NoiseModel {
        sample_rate_hz: analyses.first().map_or(0.0, |a| a.rate_hz),
        gyro_dps: [channels[0], channels[1], channels[2]],
        accel_g: [channels[3], channels[4], channels[5]],
        source: source.to_string(),
    };
    m.validate()?;
    Ok(m)
}

pub fn read_json(path: &Path) -> Result<Value> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))
}

/// The noise model the arguments name, else the simulator profile a recording carries, else none.
pub fn noise_model(args: &FitArgs, rec: Option<&Recording>) -> Result<Option<NoiseModel>> {
    let explicit = args.imu_profile.is_some() || args.noise.is_some();
    match &args.noise_model {
        Some(c @ (NoiseChoice::None | NoiseChoice::Run | NoiseChoice::File(_))) if explicit => {
            let name = match c {
                NoiseChoice::None => "none".to_string(),
                NoiseChoice::Run => "run".to_string(),
                NoiseChoice::File(p) => p.display().to_string(),
                NoiseChoice::Profile => unreachable!(),
            };
            bail!("--noise-model {name} and --imu-profile/--noise name two noise models: give one")
        }
        Some(NoiseChoice::None | NoiseChoice::Run) => return Ok(None),
        Some(NoiseChoice::File(p)) => {
            let is_toml = p.extension().is_some_and(|e| e.eq_ignore_ascii_case("toml"));
            let as_args = FitArgs {
                imu_profile: is_toml.then(|| p.clone()),
                noise: (!is_toml).then(|| p.clone()),
                noise_model: None,
                ..args.clone()
            };
            return noise_model(&as_args, None);
        }
        Some(NoiseChoice::Profile) if args.noise.is_some() => {
            bail!("--noise-model profile takes the IMU profile, not --noise: give --imu-profile FILE")
        }
        Some(NoiseChoice::Profile) | None => {}
    }
    if let Some(p) = &args.imu_profile {
        let profile = ImuProfile::from_file(p)?;
        let source = format!("IMU profile {}", p.display());
        return noise_from_profile(&profile, &source)
            .map(Some)
            .with_context(|| format!("{source} has a channel without noise: it gives no noise model"));
    }
    if let Some(p) = &args.noise {
        let doc = read_json(p)?;
        return noise_from_analysis(&doc, &format!("noise analysis {}", p.display())).map(Some);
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

/// The cube's squareness of a run with re-mounts, from its recording: its stated σ (run metadata) and each
/// step's placement, the number of re-mounts accepted before its last complete dwell, as the run counted.
/// `None` for a run without re-mounts.
pub fn fixture_from_recording(rec: &ratectl_recordings::Recording) -> Result<Option<FixtureTilt>> {
    let key = crate::engine::session::CUBE_SQUARENESS_KEY;
    let Some(v) = rec
        .meta
        .get(ratectl_recordings::RUN_METADATA_NAME)
        .and_then(|m| m.get(key))
    else {
        return Ok(None);
    };
    let arcsec: f64 = v
        .parse()
        .ok()
        .filter(|a: &f64| a.is_finite() && *a >= 0.0)
        .with_context(|| format!("the recording's {key} `{v}` is not a number of arcseconds"))?;
    let mut placement = std::collections::BTreeMap::new();
    let mut remounts = 0;
    for (_, e) in &rec.events {
        match e.event {
            ratectl_recordings::EventKind::Remounted => remounts += 1,
            ratectl_recordings::EventKind::DwellEnd => {
                placement.insert(e.step, remounts);
            }
            _ => {}
        }
    }
    Ok(Some(FixtureTilt {
        sigma_rad: (arcsec / 3600.0).to_radians(),
        placement,
    }))
}

/// The fit's options. `noise` is the model [`noise_model`] found (or the simulator's); without one, the
/// noise is estimated from the run, whose samples come at `rate_hz`, unless `--noise-model none`.
pub fn options(args: &FitArgs, noise: Option<NoiseModel>, site: Site, rate_hz: f64) -> Result<FitOptions> {
    let estimate = noise.is_none() && args.noise_model != Some(NoiseChoice::None);
    if noise.is_none() && args.noise_model == Some(NoiseChoice::Profile) {
        bail!(
            "--noise-model profile: there is no IMU profile: give --imu-profile FILE (the simulator's is taken \
             when the run is on it or the recording carries it)"
        );
    }
    if args.estimator == Estimator::Gls && noise.is_none() && !estimate {
        tracing::warn!(
            "--noise-model none: GLS cannot weigh the steps, so the fit is the thesis method (OLS) and σ comes from the residuals"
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
        fixture: None,
        estimate_noise_at_hz: estimate.then_some(rate_hz),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One analysis as `allan --json` writes it (curves left empty), with the same noise on every channel.
    fn analysis(white: f64, gm: Option<(f64, f64)>) -> Value {
        let est = |value: f64| serde_json::json!({"value": value, "sigma": null, "unit": "u", "forms": {}});
        let mut p = serde_json::json!({
            "random_walk": est(white),
            "kalibr": {"noise_density": null, "random_walk": null, "random_walk_from": "none"},
        });
        if let Some((sigma, tau)) = gm {
            p["gauss_markov"] =
                serde_json::json!({"sigma": est(sigma), "tau_s": est(tau), "driving_density": est(0.0)});
        }
        let curve = serde_json::json!([]);
        let channels: serde_json::Map<String, Value> = Channel::NAMES
            .iter()
            .map(|c| {
                let c_json = serde_json::json!({"unit": "u", "tau_s": curve, "adev": curve, "adev_lo": curve,
                    "adev_hi": curve, "edf": curve, "parameters": p});
                (c.to_string(), c_json)
            })
            .collect();
        serde_json::json!({"source": "t", "rate_hz": 500.0, "samples": 10, "channels": channels})
    }

    fn args(choice: Option<&str>, imu_profile: Option<&str>) -> FitArgs {
        FitArgs {
            noise_model: choice.map(|c| parse_noise_choice(c).unwrap()),
            imu_profile: imu_profile.map(PathBuf::from),
            ..FitArgs::default()
        }
    }

    #[test]
    fn the_noise_model_switch_chooses_and_refuses_two_sources() {
        let site = Site::default();
        // Nothing given: the noise is estimated from the run, at its rate.
        let o = options(&args(None, None), None, site, 250.0).unwrap();
        assert_eq!((o.noise.is_none(), o.estimate_noise_at_hz), (true, Some(250.0)));
        let o = options(&args(Some("run"), None), None, site, 250.0).unwrap();
        assert_eq!(o.estimate_noise_at_hz, Some(250.0));
        // `none`: the thesis method, σ from the residuals.
        let o = options(&args(Some("none"), None), None, site, 250.0).unwrap();
        assert_eq!(o.estimate_noise_at_hz, None);
        // `profile` with no profile anywhere says what to give.
        let e = options(&args(Some("profile"), None), None, site, 250.0)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("--noise-model profile") && e.contains("--imu-profile"),
            "{e}"
        );
        // Two sources named at once.
        for c in ["run", "none", "n.json"] {
            let e = noise_model(&args(Some(c), Some("p.toml")), None)
                .unwrap_err()
                .to_string();
            assert!(
                e.contains(&format!("--noise-model {c}")) && e.contains("give one"),
                "{e}"
            );
        }
        // A file by its extension: a TOML is an IMU profile, read (here: missing, so its error names it).
        let e = noise_model(&args(Some("/nonexistent/imu.toml"), None), None).unwrap_err();
        assert!(format!("{e:#}").contains("/nonexistent/imu.toml"), "{e:#}");
        assert_eq!(parse_noise_choice("").unwrap_err(), "give none, run, profile or a file");
    }

    #[test]
    fn a_noise_run_gives_the_largest_noise_of_its_steps() {
        let one = noise_from_analysis(&analysis(0.002, Some((0.004, 12.0))), "t").unwrap();
        assert_eq!(one.sample_rate_hz, 500.0);
        assert_eq!((one.gyro_dps[0].white_density, one.accel_g[2].gm_tau_s), (0.002, 12.0));
        let run =
            serde_json::json!({"noise": {"steps": [analysis(0.001, Some((0.006, 20.0))), analysis(0.003, None)]}});
        let m = noise_from_analysis(&run, "t").unwrap();
        for c in m.gyro_dps.iter().chain(&m.accel_g) {
            assert_eq!((c.white_density, c.gm_sigma, c.gm_tau_s), (0.003, 0.006, 20.0));
        }
        let mut broken = analysis(0.001, None);
        broken["channels"]["ay"]["parameters"] = Value::Null;
        broken["channels"]["ay"]["parameters_error"] = "too short".into();
        let e = noise_from_analysis(&broken, "n.json").unwrap_err().to_string();
        assert!(
            e.contains("n.json") && e.contains("channels.ay") && e.contains("too short"),
            "{e}"
        );
        // A wrong type is named where it is (to the term: its value is flattened into it).
        let mut wrong = analysis(0.001, None);
        wrong["channels"]["gz"]["parameters"]["random_walk"]["value"] = "fast".into();
        let e = noise_from_analysis(&wrong, "n.json").unwrap_err().to_string();
        assert!(
            e.contains("n.json") && e.contains("`channels.gz.parameters.random_walk`") && e.contains("fast"),
            "{e}"
        );
    }
}
