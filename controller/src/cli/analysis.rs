//! The noise-analysis commands (`allan`, `stats`, `kalman`, `modulation`) and what `run` prints after a
//! noise or rotation-modulation procedure. They read a recording's dwells (or a CSV series), hand the
//! channels to `ratectl_procedures::noise`, and render JSON, text and plots.

use crate::engine::dataset;
use crate::output::formats::kalibr::{self, KalibrNoise};
use crate::output::plot::{self, Figure, Series, Style};
use anyhow::{bail, Context as _, Result};
use clap::Args;
use ratectl_procedures::noise::allan::{self, AllanCurve, Deviation, TauSpec};
use ratectl_procedures::noise::document::{AllanDocument, ChannelAnalysis};
use ratectl_procedures::noise::{kalman, stats, strapdown, terms, Channel};
use ratectl_procedures::procedure::StepKind;
use ratectl_recordings::Recording;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};

/// Where the samples come from.
#[derive(Args, Clone)]
pub struct Input {
    /// A recording made by `ratectl run` (or the TUI).
    #[arg(value_name = "REC.mcap", required_unless_present = "csv")]
    pub recording: Option<PathBuf>,
    /// CSV with the header t_s,step,gx_dps,gy_dps,gz_dps,ax_g,ay_g,az_g (the step column is ignored).
    #[arg(long, value_name = "FILE", conflicts_with = "recording", requires = "rate_hz")]
    pub csv: Option<PathBuf>,
    /// The CSV's sample rate.
    #[arg(long, value_name = "R", requires = "csv")]
    pub rate_hz: Option<f64>,
    /// Analyse this step's dwell; default: the longest static dwell (the whole stream if there are none).
    #[arg(long, value_name = "N", conflicts_with = "csv")]
    pub step: Option<u32>,
}

/// A contiguous, uniformly sampled stretch of IMU data.
pub struct Data {
    /// Where it came from, for messages and reports.
    pub source: String,
    pub rate_hz: f64,
    /// The IMU sample counter of the first sample.
    pub first_sample: u64,
    pub gyro_dps: Vec<[f64; 3]>,
    pub accel_g: Vec<[f64; 3]>,
    /// The reference inputs (specific force g, angular rate deg/s) when the data are a procedure's dwell.
    pub reference: Option<([f64; 3], [f64; 3])>,
}

impl Data {
    pub fn channel(&self, c: Channel) -> Vec<f64> {
        let a = c.axis();
        if c.is_gyro() {
            self.gyro_dps.iter().map(|v| v[a]).collect()
        } else {
            self.accel_g.iter().map(|v| v[a]).collect()
        }
    }

    /// A recording's dwell; `name` names where it came from.
    pub fn from_dwell(rec: &Recording, d: &dataset::Dwell, name: &str) -> Data {
        Data {
            source: format!("{name}, step {}", d.step),
            rate_hz: rec.sample_rate_hz,
            first_sample: d.first_sample,
            gyro_dps: d.samples.iter().map(|s| s.gyro_dps).collect(),
            accel_g: d.samples.iter().map(|s| s.accel_g).collect(),
            reference: Some((d.specific_force_g, d.angular_rate_dps)),
        }
    }
}

impl Input {
    /// The samples to analyse, and the recording they came from (if any).
    pub fn load(&self) -> Result<(Data, Option<Recording>)> {
        if let Some(csv) = &self.csv {
            let rate_hz = self.rate_hz.unwrap_or_default();
            let s = ratectl_procedures::procedure::csv::read_series(csv, rate_hz)?;
            return Ok((
                Data {
                    source: csv.display().to_string(),
                    rate_hz,
                    first_sample: 0,
                    gyro_dps: s.gyro_dps,
                    accel_g: s.accel_g,
                    reference: None,
                },
                None,
            ));
        }
        let path = self
            .recording
            .as_ref()
            .context("give a recording or --csv FILE --rate-hz R")?;
        let name = path.display().to_string();
        let rec = ratectl_recordings::read(path)?;
        let dwells = dataset::dwells(&rec, &name)?;
        let data = match self.step {
            Some(n) => {
                let Some(d) = dwells.iter().find(|d| d.step == n) else {
                    let have: Vec<String> = dwells.iter().map(|d| d.step.to_string()).collect();
                    bail!(
                        "{name}: step {n} has no complete dwell (complete dwells: {})",
                        if have.is_empty() {
                            "none".into()
                        } else {
                            have.join(", ")
                        }
                    );
                };
                Data::from_dwell(&rec, d, &name)
            }
            None => match dwells
                .iter()
                .filter(|d| d.kind == StepKind::Static)
                .max_by_key(|d| d.samples.len())
            {
                Some(d) => Data::from_dwell(&rec, d, &name),
                None if dwells.is_empty() => whole_stream(&rec, &name)?,
                None => bail!("{name}: no static dwell; pick a step with --step N"),
            },
        };
        Ok((data, Some(rec)))
    }
}

/// A recording without procedure dwells (the TUI's): the whole /imu stream, which must be gap-free.
fn whole_stream(rec: &Recording, name: &str) -> Result<Data> {
    if let Some(w) = rec.imu.windows(2).find(|w| w[1].counter != w[0].counter + 1) {
        bail!(
            "{name}: /imu jumps from sample {} to {}: the analysis needs contiguous samples; pick a dwell with --step N",
            w[0].counter,
            w[1].counter
        );
    }
    Ok(Data {
        source: format!("{name}, whole /imu stream"),
        rate_hz: rec.sample_rate_hz,
        first_sample: rec.imu.first().map(|s| s.counter).unwrap_or(0),
        gyro_dps: rec.imu.iter().map(|s| s.gyro_dps).collect(),
        accel_g: rec.imu.iter().map(|s| s.accel_g).collect(),
        reference: None,
    })
}

// ---------------------------------------------------------------------------------------------------------
// allan

#[derive(Args)]
pub struct AllanArgs {
    #[command(flatten)]
    pub input: Input,
    /// Channels to analyse.
    #[arg(long, default_value = "gx,gy,gz,ax,ay,az")]
    pub channels: String,
    /// Averaging times: octave, decade, or a comma list of seconds.
    #[arg(long, default_value = "octave")]
    pub taus: String,
    /// Also the modified and Hadamard deviations (JSON key "other").
    #[arg(long)]
    pub all_deviations: bool,
    #[arg(long)]
    pub json: bool,
    /// Log-log plot of the curves with their confidence bands and fitted terms (.svg or .png).
    #[arg(long, value_name = "FILE")]
    pub plot: Option<PathBuf>,
    /// Write the noise parameters as kalibr's imu.yaml (needs gyro and accel channels).
    #[arg(long, value_name = "FILE")]
    pub kalibr: Option<PathBuf>,
    /// The IMU topic named in the kalibr file.
    #[arg(long, default_value = "/imu", requires = "kalibr")]
    pub rostopic: String,
}

/// One channel's Allan analysis.
pub struct ChannelNoise {
    pub channel: Channel,
    pub curve: AllanCurve,
    pub parameters: std::result::Result<terms::NoiseParameters, String>,
    pub other: Vec<AllanCurve>,
}

/// Overlapping ADEV and the noise-term fit of each channel (in parallel), plus the other deviations if asked.
pub fn allan_channels(
    data: &Data,
    channels: &[Channel],
    taus: &TauSpec,
    all_deviations: bool,
) -> Result<Vec<ChannelNoise>> {
    let series: Vec<Vec<f64>> = channels.iter().map(|c| data.channel(*c)).collect();
    let refs: Vec<(&str, &[f64])> = channels
        .iter()
        .map(|c| c.name())
        .zip(series.iter().map(Vec::as_slice))
        .collect();
    let curves = allan::oadev_channels(&refs, data.rate_hz, taus).with_context(|| data.source.clone())?;
    let mut out = Vec::new();
    for ((c, curve), s) in channels.iter().zip(curves).zip(&series) {
        let parameters = terms::fit(&curve, *c).map_err(|e| e.to_string());
        let mut other = Vec::new();
        if all_deviations {
            for kind in [Deviation::Adev, Deviation::Mdev, Deviation::Hdev, Deviation::Ohdev] {
                other.push(allan::deviation(s, data.rate_hz, taus, kind)?);
            }
        }
        out.push(ChannelNoise {
            channel: *c,
            curve,
            parameters,
            other,
        });
    }
    Ok(out)
}

/// The `allan --json` document of an analysis (a noise run's `noise.json` has one per static step).
pub fn allan_document<'a>(data: &Data, result: &'a [ChannelNoise]) -> AllanDocument<&'a terms::NoiseParameters> {
    AllanDocument {
        source: data.source.clone(),
        rate_hz: data.rate_hz,
        samples: data.gyro_dps.len(),
        channels: result
            .iter()
            .map(|r| {
                let parameters = r.parameters.as_ref().map_err(Clone::clone);
                (
                    r.channel,
                    ChannelAnalysis::new(r.channel, &r.curve, parameters, &r.other),
                )
            })
            .collect(),
        step: None,
    }
}

/// The human-readable report: each channel's curve and parameters.
pub fn allan_text(data: &Data, result: &[ChannelNoise]) -> String {
    use std::fmt::Write as _;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{}: {} samples at {} Hz ({:.0} s)",
        data.source,
        data.gyro_dps.len(),
        data.rate_hz,
        data.gyro_dps.len() as f64 / data.rate_hz
    );
    for r in result {
        let u = r.channel.unit();
        let _ = writeln!(s, "\n{} ({u}): overlapping Allan deviation", r.channel.name());
        let _ = writeln!(
            s,
            "{:>12} {:>14} {:>14} {:>14} {:>8}",
            "tau (s)", "adev", "lo (1σ)", "hi (1σ)", "edf"
        );
        for p in &r.curve.points {
            let _ = writeln!(
                s,
                "{:>12.4} {:>14.6e} {:>14.6e} {:>14.6e} {:>8.1}",
                p.tau_s, p.dev, p.lo, p.hi, p.edf
            );
        }
        match &r.parameters {
            Ok(p) => s.push_str(&parameters_text(p)),
            Err(e) => {
                let _ = writeln!(s, "noise parameters: not fitted ({e})");
            }
        }
    }
    s
}

fn term_name(t: terms::TermKind) -> String {
    t.name().replace('_', " ")
}

/// The fitted parameters, each with its σ and the other forms of it.
fn parameters_text(p: &terms::NoiseParameters) -> String {
    use std::fmt::Write as _;
    let mut s = String::from("noise parameters (1σ):\n");
    let mut term = |name: &str, t: Option<&terms::Term>| {
        if let Some(t) = t {
            let e = &t.estimate;
            let _ = write!(s, "  {name:<18} {:.4e} ± {:.1e} {}", e.value, e.sigma, e.unit);
            for f in t.forms.values() {
                let _ = write!(s, "  = {:.4e} {}", f.value, f.unit);
            }
            if let Some(m) = &t.method {
                let _ = write!(s, "  ({m})");
            }
            s.push('\n');
        }
    };
    term("quantization", p.quantization.as_ref());
    term("random walk", p.random_walk.as_ref());
    term("bias instability", p.bias_instability.as_ref());
    term("rate random walk", p.rate_random_walk.as_ref());
    term("rate ramp", p.rate_ramp.as_ref());
    if let Some(gm) = &p.gauss_markov {
        term("Gauss-Markov σ", Some(&gm.sigma));
        let _ = writeln!(
            s,
            "  {:<18} {:.4e} ± {:.1e} {}",
            "Gauss-Markov τ", gm.tau_s.value, gm.tau_s.sigma, gm.tau_s.unit
        );
    }
    let _ = writeln!(
        s,
        "  fit: terms {}, {}",
        p.fit
            .terms_kept
            .iter()
            .map(|t| term_name(*t))
            .collect::<Vec<_>>()
            .join(", "),
        p.fit.criterion
    );
    s
}

fn allan_figures(result: &[ChannelNoise]) -> Vec<Figure> {
    result
        .iter()
        .map(|r| {
            let x: Vec<f64> = r.curve.points.iter().map(|p| p.tau_s).collect();
            let mut series = vec![Series {
                label: "overlapping ADEV (1σ band)".into(),
                x: x.clone(),
                y: r.curve.points.iter().map(|p| p.dev).collect(),
                band: Some((
                    r.curve.points.iter().map(|p| p.lo).collect(),
                    r.curve.points.iter().map(|p| p.hi).collect(),
                )),
                style: Style::Points,
            }];
            if let Ok(p) = &r.parameters {
                let dense = log_grid(x[0], x[x.len() - 1], 100);
                series.push(Series {
                    label: "fitted model".into(),
                    y: dense.iter().map(|t| p.model_adev(*t)).collect(),
                    x: dense.clone(),
                    band: None,
                    style: Style::Line,
                });
                for term in &p.fit.terms_kept {
                    series.push(Series {
                        label: term_name(*term),
                        y: dense
                            .iter()
                            .map(|t| p.term_adev(*term, *t).unwrap_or(f64::NAN))
                            .collect(),
                        x: dense.clone(),
                        band: None,
                        style: Style::Dashed,
                    });
                }
            }
            Figure {
                title: format!("{} Allan deviation", r.channel.name()),
                x_label: "τ (s)".into(),
                y_label: format!("ADEV ({})", r.channel.unit()),
                log_x: true,
                log_y: true,
                series,
            }
        })
        .collect()
}

fn log_grid(a: f64, b: f64, n: usize) -> Vec<f64> {
    let (la, lb) = (a.ln(), b.ln());
    (0..n)
        .map(|i| (la + (lb - la) * i as f64 / (n - 1) as f64).exp())
        .collect()
}

/// kalibr's noise numbers of an analysis: one noise density and random walk per sensor type, the largest
/// over the axes (kalibr has one value for all three), from each channel's kalibr block (SI already).
fn kalibr_noise(data: &Data, result: &[ChannelNoise]) -> Result<KalibrNoise> {
    let worst = |gyro: bool| -> Result<(f64, f64)> {
        let mut out = (0.0f64, 0.0f64);
        let mut found = false;
        for r in result.iter().filter(|r| r.channel.is_gyro() == gyro) {
            let p = r
                .parameters
                .as_ref()
                .map_err(|e| anyhow::anyhow!("{}: no noise parameters for kalibr ({e})", r.channel.name()))?;
            let (Some(n), Some(w)) = (&p.kalibr.noise_density, &p.kalibr.random_walk) else {
                bail!(
                    "{}: the fit has no noise density or random walk for kalibr ({})",
                    r.channel.name(),
                    p.kalibr.random_walk_from
                );
            };
            out = (out.0.max(n.value), out.1.max(w.value));
            found = true;
        }
        if !found {
            bail!(
                "--kalibr needs the {} channels",
                if gyro { "gyro (gx,gy,gz)" } else { "accel (ax,ay,az)" }
            );
        }
        Ok(out)
    };
    let (gn, gw) = worst(true)?;
    let (an, aw) = worst(false)?;
    Ok(KalibrNoise {
        accelerometer_noise_density: an,
        accelerometer_random_walk: aw,
        gyroscope_noise_density: gn,
        gyroscope_random_walk: gw,
        update_rate_hz: data.rate_hz,
        source: "the Allan fit's kalibr block".into(),
    })
}

pub fn allan(args: AllanArgs) -> Result<()> {
    let channels = Channel::parse_list(&args.channels)?;
    let taus = allan::parse_taus(&args.taus)?;
    let (data, _) = args.input.load()?;
    let result = allan_channels(&data, &channels, &taus, args.all_deviations)?;
    if let Some(path) = &args.plot {
        plot::draw_panels(&allan_figures(&result), 3, path)?;
    }
    if let Some(path) = &args.kalibr {
        let yaml = kalibr::noise_yaml(&kalibr_noise(&data, &result)?, &args.rostopic, "allan", &data.source);
        std::fs::write(path, yaml).with_context(|| format!("cannot write {}", path.display()))?;
    }
    if args.json {
        // Through a Value, whose map sorts the keys, as `allan --json` has always written them.
        let doc = serde_json::to_value(allan_document(&data, &result))?;
        println!("{}", serde_json::to_string_pretty(&doc)?);
    } else {
        print!("{}", allan_text(&data, &result));
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------------------
// stats

#[derive(Args)]
pub struct StatsArgs {
    #[command(flatten)]
    pub input: Input,
    #[arg(long, default_value = "gx,gy,gz,ax,ay,az")]
    pub channels: String,
    /// Segments for Bartlett's test and for the strapdown error growth.
    #[arg(long, default_value_t = 10)]
    pub segments: usize,
    #[arg(long)]
    pub json: bool,
    /// Plot of the power spectral densities (.svg or .png).
    #[arg(long, value_name = "FILE")]
    pub plot: Option<PathBuf>,
}

pub fn stats(args: StatsArgs) -> Result<()> {
    let channels = Channel::parse_list(&args.channels)?;
    let (data, _) = args.input.load()?;
    let mut reports = serde_json::Map::new();
    let mut text = String::new();
    let mut figures = Vec::new();
    for c in &channels {
        let x = data.channel(*c);
        let r = stats::analyse(&x, data.rate_hz, args.segments)
            .with_context(|| format!("{}: {}", data.source, c.name()))?;
        text.push_str(&format!("\n{} ({}):\n{}", c.name(), c.unit(), r.text()));
        figures.push(Figure {
            title: format!("{} power spectral density", c.name()),
            x_label: "f (Hz)".into(),
            y_label: format!("PSD ({}²/Hz)", c.unit()),
            log_x: true,
            log_y: true,
            series: vec![Series {
                label: format!("Welch PSD, slope {:.2}", r.psd_slope.kappa),
                x: r.psd.freq_hz.clone(),
                y: r.psd.psd.clone(),
                band: None,
                style: Style::Line,
            }],
        });
        reports.insert(c.name().to_string(), serde_json::to_value(&r)?);
    }
    // Static strapdown error growth: against the dwell's reference inputs, or the data's own mean
    // (which removes the biases and leaves the noise) when there is none.
    let reference = data.reference.unwrap_or_else(|| {
        let n = data.gyro_dps.len().max(1) as f64;
        let mean = |v: &[[f64; 3]]| {
            let mut m = [0.0; 3];
            for s in v {
                for i in 0..3 {
                    m[i] += s[i] / n;
                }
            }
            m
        };
        (mean(&data.accel_g), mean(&data.gyro_dps))
    });
    let growth = strapdown::over_segments(
        &data.gyro_dps,
        &data.accel_g,
        reference.0,
        reference.1,
        data.rate_hz,
        args.segments,
    )?;
    if let Some(path) = &args.plot {
        plot::draw_panels(&figures, 3, path)?;
    }
    let doc = json!({
        "source": data.source,
        "rate_hz": data.rate_hz,
        "samples": data.gyro_dps.len(),
        "reference": if data.reference.is_some() { "procedure step" } else { "data mean" },
        "channels": reports,
        "strapdown": growth,
    });
    if args.json {
        println!("{}", serde_json::to_string_pretty(&doc)?);
    } else {
        println!(
            "{}: {} samples at {} Hz",
            data.source,
            data.gyro_dps.len(),
            data.rate_hz
        );
        print!("{text}");
        println!("\n{}", growth_text(&growth));
    }
    Ok(())
}

fn growth_text(g: &strapdown::SegmentsGrowth) -> String {
    let v = |x: [f64; 3]| format!("{:>11.3e} {:>11.3e} {:>11.3e}", x[0], x[1], x[2]);
    format!(
        "strapdown error growth: {} segments of {:.1} s, spread of the final errors (x y z), measured and what white \
         noise predicts\n  attitude (deg)  {}   predicted {}\n  velocity (m/s)  {}   predicted {}\n  position (m)    {}   \
         predicted {}\n",
        g.segments,
        g.duration_s,
        v(g.attitude_std_deg),
        v(g.expected_attitude_std_deg),
        v(g.velocity_std_mps),
        v(g.expected_velocity_std_mps),
        v(g.position_std_m),
        v(g.expected_position_std_m)
    )
}

// ---------------------------------------------------------------------------------------------------------
// kalman

#[derive(Args)]
pub struct KalmanArgs {
    #[command(flatten)]
    pub input: Input,
    /// The calibration that compensates the data (eq. 5.17, 5.18) before the filter.
    #[arg(long, value_name = "FILE")]
    pub calibration: PathBuf,
    /// Where P0, Q and R come from: `adev` (the noise-term fit of these data), `profile` (the simulator's IMU
    /// profile attached to a simulated recording), or a simulator profile TOML file.
    #[arg(long, default_value = "adev", value_name = "adev|profile|FILE")]
    pub noise: String,
    /// consistent (1σ values: the statistically consistent filter) or thesis ((3σ)², eq. 6.5–6.7).
    #[arg(long, default_value = "consistent")]
    pub tuning: String,
    /// Overrides: one value for every channel, or a list like gx=15,ax=1.
    #[arg(long, value_name = "S")]
    pub tau_s: Option<String>,
    /// Measurement noise variance R override (channel units²).
    #[arg(long, value_name = "VAR")]
    pub r: Option<String>,
    /// Process noise variance Q override per sample (channel units²).
    #[arg(long, value_name = "VAR")]
    pub q: Option<String>,
    /// Write the estimate and its σ per sample as CSV.
    #[arg(long, value_name = "FILE")]
    pub csv_out: Option<PathBuf>,
    /// Write a copy of the recording with the estimate on /kalman/bias.
    #[arg(long, value_name = "FILE.mcap")]
    pub output: Option<PathBuf>,
    /// Plot the estimate with its ±3σ band (and the truth, on the simulator).
    #[arg(long, value_name = "FILE")]
    pub plot: Option<PathBuf>,
    #[arg(long)]
    pub json: bool,
}

/// Parses `15` (all channels) or `gx=15,ax=1`.
fn per_channel(arg: &str, what: &str) -> Result<[Option<f64>; 6]> {
    let num = |v: &str| -> Result<f64> {
        v.trim()
            .parse::<f64>()
            .ok()
            .filter(|x| x.is_finite())
            .with_context(|| format!("--{what}: '{v}' is not a number"))
    };
    if !arg.contains('=') {
        return Ok([Some(num(arg)?); 6]);
    }
    let mut out = [None; 6];
    for item in arg.split(',') {
        let (k, v) = item
            .split_once('=')
            .with_context(|| format!("--{what}: '{item}' is not CHANNEL=VALUE"))?;
        let c = Channel::parse_list(k)?;
        out[c[0].index()] = Some(num(v)?);
    }
    Ok(out)
}

fn kalman_tuning(args: &KalmanArgs, data: &Data, rec: Option<&Recording>) -> Result<kalman::KalmanTuning> {
    let mut t = match args.noise.as_str() {
        "adev" => {
            let result = allan_channels(data, &Channel::ALL, &TauSpec::Octave, false)?;
            let mut ch = Vec::new();
            for r in &result {
                let p = r.parameters.as_ref().map_err(|e| {
                    anyhow::anyhow!(
                        "{}: the noise-term fit found no parameters for the filter ({e}); use --noise profile|FILE",
                        r.channel.name()
                    )
                })?;
                let gm = p.gauss_markov.as_ref().with_context(|| {
                    format!(
                        "{}: the Allan curve shows no Gauss-Markov bias (too short a run?); use --noise profile|FILE \
                         or --tau-s",
                        r.channel.name()
                    )
                })?;
                let white = p.random_walk.as_ref().with_context(|| {
                    format!(
                        "{}: no white noise term in the fit (too short a run?); use --noise profile|FILE",
                        r.channel.name()
                    )
                })?;
                ch.push(kalman::GmChannel::from_density(
                    gm.tau_s.value,
                    gm.sigma.estimate.value,
                    white.estimate.value,
                    data.rate_hz,
                ));
            }
            kalman::KalmanTuning::new(ch.try_into().expect("six channels"))
        }
        other => {
            let profile = if other == "profile" {
                let rec = rec.context("--noise profile needs a simulated recording")?;
                let v = rec
                    .attachments
                    .get("sim_profile.json")
                    .context("the recording has no sim_profile.json (not made on the simulator?)")?;
                serde_json::from_value::<ratectl_procedures::model::profile::ImuProfile>(v.clone())?
            } else {
                ratectl_procedures::model::profile::ImuProfile::from_file(Path::new(other))?
            };
            profile_tuning(&profile, data.rate_hz)
        }
    };
    t.tuning = match args.tuning.as_str() {
        "consistent" => kalman::Tuning::Consistent,
        "thesis" => kalman::Tuning::Thesis,
        other => bail!("--tuning '{other}': expected consistent or thesis"),
    };
    if let Some(a) = &args.tau_s {
        t.overrides.tau_s = per_channel(a, "tau-s")?;
    }
    if let Some(a) = &args.r {
        t.overrides.r = per_channel(a, "r")?;
    }
    if let Some(a) = &args.q {
        t.overrides.q = per_channel(a, "q")?;
    }
    Ok(t)
}

/// The filter's model from a simulator profile (thesis Table 7 by default).
pub fn profile_tuning(p: &ratectl_procedures::model::profile::ImuProfile, rate_hz: f64) -> kalman::KalmanTuning {
    let g = &p.stochastic.gyro;
    let a = &p.stochastic.accel;
    let cat = |x: [f64; 3], y: [f64; 3]| [x[0], x[1], x[2], y[0], y[1], y[2]];
    kalman::KalmanTuning::from_densities(
        cat(g.time_constant_s, a.time_constant_s),
        cat(g.bias_instability_dps, a.bias_instability_mg.map(|v| v * 1e-3)),
        cat(g.noise_density_dps_per_rthz, a.noise_density_g_per_rthz),
        rate_hz,
    )
}

/// The simulator's true Gauss-Markov states, as attached to a simulated noise recording.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct BiasTruth {
    /// IMU sample counters of the rows.
    pub sample: Vec<u64>,
    /// gx, gy, gz (deg/s), ax, ay, az (g).
    pub bias: Vec<[f64; 6]>,
}

pub fn kalman_cmd(args: KalmanArgs) -> Result<()> {
    let (data, rec) = args.input.load()?;
    let Some(reference) = data.reference else {
        bail!(
            "{}: the Kalman filter works on compensated data minus the reference inputs, so it needs a procedure's \
             dwell from a recording",
            data.source
        );
    };
    let cal = crate::cli::load_calibration(&args.calibration)?;
    let model = cal.model();
    let (f_ref, w_ref) = (
        nalgebra::Vector3::from(reference.0),
        nalgebra::Vector3::from(reference.1),
    );
    let residuals: Vec<[f64; 6]> = data
        .gyro_dps
        .iter()
        .zip(&data.accel_g)
        .map(|(g, a)| {
            let f = model.compensate_accel_g(&(*a).into());
            let w = model.compensate_gyro_dps(&(*g).into(), &f);
            let (dw, df) = (w - w_ref, f - f_ref);
            [dw.x, dw.y, dw.z, df.x, df.y, df.z]
        })
        .collect();
    let tuning = kalman_tuning(&args, &data, rec.as_ref())?;
    let est = kalman::estimate(&residuals, data.rate_hz, &tuning)?;

    if let Some(path) = &args.csv_out {
        let f = std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
        let mut w = std::io::BufWriter::new(f);
        est.write_csv(&mut w, data.rate_hz, data.first_sample)
            .and_then(|_| std::io::Write::flush(&mut w))
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    let truth: Option<BiasTruth> = rec
        .as_ref()
        .and_then(|r| r.attachments.get("truth_bias.json"))
        .map(|v| serde_json::from_value(v.clone()))
        .transpose()
        .context("truth_bias.json is not a bias truth")?;
    // Truth rows inside this dwell, as (index into the estimate, state).
    let aligned: Vec<(usize, [f64; 6])> = truth
        .iter()
        .flat_map(|t| t.sample.iter().zip(&t.bias))
        .filter_map(|(s, b)| {
            let i = s.checked_sub(data.first_sample)? as usize;
            (i < est.estimate.len()).then_some((i, *b))
        })
        .collect();
    let comparison = if aligned.is_empty() {
        None
    } else {
        // Skip the first 5 correlation times of the slowest channel: the filter starts from zero.
        let settle = (5.0 * tuning.channels.iter().map(|c| c.tau_s).fold(0.0, f64::max) * data.rate_hz) as usize;
        let sub = kalman::KalmanEstimate {
            estimate: aligned.iter().map(|(i, _)| est.estimate[*i]).collect(),
            sigma: aligned.iter().map(|(i, _)| est.sigma[*i]).collect(),
        };
        let from = aligned.iter().position(|(i, _)| *i >= settle).unwrap_or(aligned.len());
        let truth_rows: Vec<[f64; 6]> = aligned.iter().map(|(_, b)| *b).collect();
        Some(sub.against_truth(&truth_rows, from)?)
    };
    if let Some(path) = &args.output {
        let src = args
            .input
            .recording
            .as_ref()
            .context("--output copies a recording; the input is a CSV")?;
        write_estimate_recording(src, path, &data, &est)?;
    }
    if let Some(path) = &args.plot {
        plot::draw_panels(&kalman_figures(&data, &est, &aligned), 3, path)?;
    }
    let last = est.estimate.len() - 1;
    let doc = json!({
        "source": data.source,
        "rate_hz": data.rate_hz,
        "samples": est.estimate.len(),
        "tuning": tuning,
        "final": Channel::ALL.iter().map(|c| (c.name().to_string(), json!({
            "bias": est.estimate[last][c.index()],
            "sigma": est.sigma[last][c.index()],
            "unit": c.unit(),
        }))).collect::<serde_json::Map<_, _>>(),
        "truth_comparison": comparison.as_ref().map(|c| Channel::ALL.iter().map(|ch| (ch.name().to_string(),
            serde_json::to_value(c[ch.index()]).unwrap_or(Value::Null))).collect::<serde_json::Map<_, _>>()),
    });
    if args.json {
        println!("{}", serde_json::to_string_pretty(&doc)?);
    } else {
        println!("{}: {} samples at {} Hz", data.source, est.estimate.len(), data.rate_hz);
        println!("{:<4} {:>14} {:>14} {:<6}", "ch", "final bias", "σ", "unit");
        for c in Channel::ALL {
            println!(
                "{:<4} {:>14.6e} {:>14.6e} {:<6}",
                c.name(),
                est.estimate[last][c.index()],
                est.sigma[last][c.index()],
                c.unit()
            );
        }
        if let Some(c) = &comparison {
            println!("\nagainst the simulator's true Gauss-Markov state:");
            for ch in Channel::ALL {
                let s = &c[ch.index()];
                println!(
                    "{:<4} RMS error {:.3e} {}, inside ±3σ {:.1} %, RMS(error/σ) {:.2}",
                    ch.name(),
                    s.rms_error,
                    ch.unit(),
                    100.0 * s.within_3sigma,
                    s.rms_normalised
                );
            }
        }
    }
    Ok(())
}

/// The estimate with its ±3σ band, over the truth where known; the plot module reduces long series.
fn kalman_figures(data: &Data, est: &kalman::KalmanEstimate, truth: &[(usize, [f64; 6])]) -> Vec<Figure> {
    let t = |i: usize| i as f64 / data.rate_hz;
    let n = est.estimate.len();
    Channel::ALL
        .iter()
        .map(|c| {
            let k = c.index();
            let bound = |sign: f64| {
                (0..n)
                    .map(|i| est.estimate[i][k] + sign * 3.0 * est.sigma[i][k])
                    .collect()
            };
            let mut series = vec![Series {
                label: "estimate (±3σ)".into(),
                x: (0..n).map(t).collect(),
                y: est.estimate.iter().map(|e| e[k]).collect(),
                band: Some((bound(-1.0), bound(1.0))),
                style: Style::Line,
            }];
            if !truth.is_empty() {
                series.push(Series {
                    label: "truth".into(),
                    x: truth.iter().map(|(i, _)| t(*i)).collect(),
                    y: truth.iter().map(|(_, b)| b[k]).collect(),
                    band: None,
                    style: Style::Dashed,
                });
            }
            Figure {
                title: format!("{} bias instability", c.name()),
                x_label: "t (s)".into(),
                y_label: format!("bias ({})", c.unit()),
                log_x: false,
                log_y: false,
                series,
            }
        })
        .collect()
}

/// Copies `src` to `dst` and adds the estimate on `/kalman/bias`, decimated to at most 100 Hz.
fn write_estimate_recording(src: &Path, dst: &Path, data: &Data, est: &kalman::KalmanEstimate) -> Result<()> {
    if src.canonicalize().ok() == dst.canonicalize().ok() {
        bail!(
            "--output {} is the input recording: write the copy to another file",
            dst.display()
        );
    }
    let every = ((data.rate_hz / 100.0).round() as usize).max(1);
    let rows = (0..est.estimate.len()).step_by(every).map(|i| {
        let counter = data.first_sample + i as u64;
        let mut m = serde_json::Map::new();
        m.insert("sample".into(), json!(counter));
        for c in Channel::ALL {
            m.insert(format!("{}_bias", c.name()), json!(est.estimate[i][c.index()]));
            m.insert(format!("{}_sigma", c.name()), json!(est.sigma[i][c.index()]));
        }
        (counter, Value::Object(m))
    });
    ratectl_recordings::copy_with_json_channel(src, dst, "/kalman/bias", "ratectl.KalmanBias", data.rate_hz, rows)?;
    Ok(())
}

// ---------------------------------------------------------------------------------------------------------
// modulation

#[derive(Args)]
pub struct ModulationArgs {
    /// A recording of the rotation-modulation procedure.
    #[arg(value_name = "REC.mcap")]
    pub recording: PathBuf,
    /// The static step (default: the first static dwell).
    #[arg(long, value_name = "N")]
    pub static_step: Option<u32>,
    /// The turning step (default: the first rate dwell).
    #[arg(long, value_name = "N")]
    pub rate_step: Option<u32>,
    #[arg(long)]
    pub json: bool,
    /// Plot both ADEV curves of x and y (.svg or .png).
    #[arg(long, value_name = "FILE")]
    pub plot: Option<PathBuf>,
}

/// The x and y channels seen from the table base, each first less its mean in the IMU frame: what is constant
/// in the IMU frame (the biases at the start, misalignment times the turn rate, gravity through
/// misalignment) is removed as in the seed, and the body-fixed random errors that remain turn with the IMU
/// and average out over each turn. A phase error of the angle only turns the base frame by a constant.
fn base_frame_xy(d: &Data, rate_dps: f64, gyro: bool) -> [Vec<f64>; 2] {
    let src = if gyro { &d.gyro_dps } else { &d.accel_g };
    let n = src.len().max(1) as f64;
    let mx = src.iter().map(|v| v[0]).sum::<f64>() / n;
    let my = src.iter().map(|v| v[1]).sum::<f64>() / n;
    let mut x = Vec::with_capacity(src.len());
    let mut y = Vec::with_capacity(src.len());
    for (i, v) in src.iter().enumerate() {
        let th = (rate_dps * i as f64 / d.rate_hz).to_radians();
        let (s, c) = th.sin_cos();
        let (bx, by) = (v[0] - mx, v[1] - my);
        x.push(c * bx - s * by);
        y.push(s * bx + c * by);
    }
    [x, y]
}

/// Picks the static and the turning dwell of a recording (the first of each, or the steps asked for).
fn modulation_dwells(
    rec: &Recording,
    name: &str,
    static_step: Option<u32>,
    rate_step: Option<u32>,
) -> Result<(Data, Data)> {
    let dwells = dataset::dwells(rec, name)?;
    let pick = |want: Option<u32>, kind: StepKind| -> Result<Data> {
        let d = match want {
            Some(n) => dwells.iter().find(|d| d.step == n),
            None => dwells.iter().find(|d| d.kind == kind),
        };
        let d = d.with_context(|| {
            format!(
                "{name}: no complete {} dwell{}",
                if kind == StepKind::Static { "static" } else { "rate" },
                want.map(|n| format!(" for step {n}")).unwrap_or_default()
            )
        })?;
        if d.kind != kind {
            bail!("{name}: step {} is not a {kind:?} step", d.step);
        }
        Ok(Data::from_dwell(rec, d, name))
    };
    Ok((pick(static_step, StepKind::Static)?, pick(rate_step, StepKind::Rate)?))
}

/// The rotation-modulation comparison of a static and a turning dwell (`modulation --json`).
pub fn modulation_analysis(still: &Data, turning: &Data) -> Result<Value> {
    // The IMU turns about its z at the reference rate (the table's rate plus Earth's vertical part).
    let rate_dps = turning.reference.map(|r| r.1[2]).unwrap_or_default();
    if rate_dps.abs() < 1.0 {
        bail!(
            "{}: the reference rate about IMU z is {rate_dps:.3} deg/s: the turning step must turn about IMU z",
            turning.source
        );
    }
    let mut channels = serde_json::Map::new();
    for (gyro, names) in [(true, [Channel::Gx, Channel::Gy]), (false, [Channel::Ax, Channel::Ay])] {
        let a = base_frame_xy(still, 0.0, gyro);
        let b = base_frame_xy(turning, rate_dps, gyro);
        for k in 0..2 {
            let ca = allan::deviation(&a[k], still.rate_hz, &TauSpec::Octave, Deviation::Oadev)?;
            let cb = allan::deviation(&b[k], turning.rate_hz, &TauSpec::Octave, Deviation::Oadev)?;
            let n = ca.points.len().min(cb.points.len());
            let ratio: Vec<f64> = (0..n).map(|i| cb.points[i].dev / ca.points[i].dev).collect();
            // White noise dominates the shortest averaging times; the time-correlated terms show where the
            // static curve stands highest above a white τ^-½ line.
            let white_i = (0..n).min_by(|&i, &j| {
                (ca.points[i].tau_s.ln() - 0.1f64.ln())
                    .abs()
                    .total_cmp(&(ca.points[j].tau_s.ln() - 0.1f64.ln()).abs())
            });
            let corr_i = (0..n).max_by(|&i, &j| {
                (ca.points[i].dev * ca.points[i].tau_s.sqrt())
                    .total_cmp(&(ca.points[j].dev * ca.points[j].tau_s.sqrt()))
            });
            channels.insert(
                names[k].name().to_string(),
                json!({
                    "unit": if gyro { "deg/s" } else { "g" },
                    "tau_s": ca.points[..n].iter().map(|p| p.tau_s).collect::<Vec<_>>(),
                    "static_adev": ca.points[..n].iter().map(|p| p.dev).collect::<Vec<_>>(),
                    "rotating_adev": cb.points[..n].iter().map(|p| p.dev).collect::<Vec<_>>(),
                    "ratio": ratio,
                    "white_tau_s": white_i.map(|i| ca.points[i].tau_s),
                    "white_ratio": white_i.map(|i| ratio[i]),
                    "correlated_tau_s": corr_i.map(|i| ca.points[i].tau_s),
                    "correlated_ratio": corr_i.map(|i| ratio[i]),
                }),
            );
        }
    }
    Ok(json!({
        "static_step": still.source,
        "rotating_step": turning.source,
        "rate_dps": rate_dps,
        "channels": channels,
    }))
}

pub fn modulation_text(doc: &Value) -> String {
    use std::fmt::Write as _;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "rotation modulation: {} against {}, turning at {:.2} deg/s; x and y seen from the table base",
        doc["rotating_step"].as_str().unwrap_or(""),
        doc["static_step"].as_str().unwrap_or(""),
        doc["rate_dps"].as_f64().unwrap_or(f64::NAN)
    );
    let _ = writeln!(
        s,
        "{:<4} {:>22} {:>28}",
        "ch", "white (τ, rot/static)", "correlated (τ, rot/static)"
    );
    if let Some(ch) = doc["channels"].as_object() {
        for (name, c) in ch {
            let f = |k: &str| c[k].as_f64().unwrap_or(f64::NAN);
            let _ = writeln!(
                s,
                "{:<4} {:>10.3} s {:>9.3} {:>14.3} s {:>11.3}",
                name,
                f("white_tau_s"),
                f("white_ratio"),
                f("correlated_tau_s"),
                f("correlated_ratio")
            );
        }
    }
    s
}

pub fn modulation(args: ModulationArgs) -> Result<()> {
    let name = args.recording.display().to_string();
    let rec = ratectl_recordings::read(&args.recording)?;
    let (still, turning) = modulation_dwells(&rec, &name, args.static_step, args.rate_step)?;
    let doc = modulation_analysis(&still, &turning)?;
    if let Some(path) = &args.plot {
        let figs: Vec<Figure> = doc["channels"]
            .as_object()
            .into_iter()
            .flatten()
            .map(|(n, c)| {
                let col = |k: &str| -> Vec<f64> {
                    c[k].as_array()
                        .into_iter()
                        .flatten()
                        .filter_map(Value::as_f64)
                        .collect()
                };
                Figure {
                    title: format!("{n}, seen from the table base"),
                    x_label: "τ (s)".into(),
                    y_label: format!("ADEV ({})", c["unit"].as_str().unwrap_or("")),
                    log_x: true,
                    log_y: true,
                    series: vec![
                        Series {
                            label: "static".into(),
                            x: col("tau_s"),
                            y: col("static_adev"),
                            band: None,
                            style: Style::Line,
                        },
                        Series {
                            label: "rotating".into(),
                            x: col("tau_s"),
                            y: col("rotating_adev"),
                            band: None,
                            style: Style::Dashed,
                        },
                    ],
                }
            })
            .collect();
        plot::draw_panels(&figs, 2, path)?;
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&doc)?);
    } else {
        print!("{}", modulation_text(&doc));
    }
    Ok(())
}
