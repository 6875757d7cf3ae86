//! `ratectl bench`: speed measurements that `scripts/bench-*.sh` compare with peer tools in the same run,
//! and the accuracy Monte Carlo. Benchmarks, not tests: they measure and report; nothing here asserts.

#[cfg(feature = "sim")]
pub mod accuracy;
pub mod can;
#[cfg(feature = "sim")]
pub mod decode;
pub mod record;

use anyhow::{bail, Context as _, Result};
use clap::{Args, Subcommand};
use ratectl_procedures::noise::allan::{self, Deviation, TauSpec};
use serde_json::json;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Subcommand)]
pub enum BenchCommand {
    /// Overlapping ADEV of every channel of a raw file, timed.
    Allan(AllanBench),
    /// Monte Carlo of the calibration's accuracy: OLS and GLS errors against the predicted σ.
    #[cfg(feature = "sim")]
    Accuracy(crate::cli::bench::accuracy::AccuracyBench),
    /// Procedure time: a simulator run's measured duration against the schedule model and the physical
    /// minimum, in simulated time (see scripts/bench-procedure-time.sh).
    ProcedureTime(ProcedureTimeBench),
    /// An IMU on CAN recorded into MCAP for a while, its losses counted, beside a `candump -l` log of the same
    /// interface (see scripts/bench-can.sh).
    CanRecord(crate::cli::bench::can::CanRecordBench),
    /// Each serial IMU protocol's decoder on one core, as a multiple of the unit's highest output rate, beside
    /// the SPI bridge's decoder on the same samples (see scripts/bench-decode.sh).
    #[cfg(feature = "sim")]
    Decode(crate::cli::bench::decode::DecodeBench),
    /// A `candump -l` log's losses over a `bench can-record` recording's window, beside the recording's.
    CanCompare(crate::cli::bench::can::CanCompareBench),
    /// The recorder's fsync policies on one disk: the same IMU stream recorded under each, beside `never`.
    Record(crate::cli::bench::record::RecordBench),
}

#[derive(Args)]
pub struct ProcedureTimeBench {
    /// A recording of `ratectl run <procedure> --sim --time-scale K --record FILE.mcap`.
    #[arg(long, value_name = "FILE.mcap")]
    pub recording: PathBuf,
    /// The procedure the run used; default: the name in the recording's metadata (a built-in).
    #[arg(long, value_name = "NAME|FILE")]
    pub procedure: Option<String>,
    /// Table angles at the start of the run [inner, middle, outer], degrees (the simulator starts at 0).
    #[arg(long, value_name = "DEG", num_args = 3, allow_negative_numbers = true, default_values_t = [0.0, 0.0, 0.0])]
    pub start_deg: Vec<f64>,
    /// The simulator time scale of the run; default: from the recording's metadata (1 without).
    #[arg(long, value_name = "K")]
    pub time_scale: Option<f64>,
    /// Also print every step: measured and predicted dwell start, and the step interval error.
    #[arg(long)]
    pub steps: bool,
    #[arg(long)]
    pub json: bool,
}

#[derive(Args)]
pub struct AllanBench {
    /// Little-endian f64 samples, channel after channel (channels × samples values).
    #[arg(long, value_name = "FILE")]
    pub input: PathBuf,
    #[arg(long, default_value_t = 6)]
    pub channels: usize,
    #[arg(long, default_value_t = 1000.0)]
    pub rate_hz: f64,
    #[arg(long, default_value = "octave")]
    pub taus: String,
    /// Timed repetitions; the best is reported.
    #[arg(long, default_value_t = 3)]
    pub repeat: usize,
    /// The deviation: oadev (all channels in parallel), or adev, mdev, hdev, ohdev (one channel after another).
    #[arg(long, default_value = "oadev")]
    pub kind: String,
}

pub fn run(cmd: BenchCommand, cfg: &crate::config::Config) -> Result<()> {
    match cmd {
        BenchCommand::Allan(a) => allan_bench(a),
        #[cfg(feature = "sim")]
        BenchCommand::Accuracy(a) => crate::cli::bench::accuracy::accuracy_bench(a, cfg),
        BenchCommand::ProcedureTime(a) => procedure_time_bench(a, cfg),
        BenchCommand::CanRecord(a) => crate::cli::bench::can::can_record_bench(a),
        BenchCommand::CanCompare(a) => crate::cli::bench::can::can_compare_bench(a),
        BenchCommand::Record(a) => crate::cli::bench::record::record_bench(a),
        #[cfg(feature = "sim")]
        BenchCommand::Decode(a) => crate::cli::bench::decode::decode_bench(a),
    }
}

/// One step of a recording: where its (last complete) dwell lies, in samples from the first /imu sample.
struct MeasuredStep {
    index: u32,
    dwell_start: u64,
    dwell_end: u64,
    dwells: u32,
}

/// Samples a gyro must stay at rest for the table to count as at rest at the end of a run.
const REST_SAMPLES: usize = 20;
/// A gyro within this of its value at rest before the run is not turning (g-sensitivity and Earth rate
/// change it by a few 0.01 deg/s between orientations; the noise is ~0.05 deg/s per sample).
const REST_TOL_DPS: f64 = 1.0;

fn procedure_time_bench(a: ProcedureTimeBench, cfg: &crate::config::Config) -> Result<()> {
    use ratectl_procedures::procedure::timing::{schedule, SettleModel};
    use ratectl_procedures::procedure::Procedure;
    let path = a.recording.display().to_string();
    let rec = ratectl_recordings::read(&a.recording)?;
    let run = rec.meta.get("ratectl.run");
    let name = match (&a.procedure, run.and_then(|m| m.get("procedure"))) {
        (Some(p), _) | (None, Some(p)) => p.clone(),
        (None, None) => bail!("{path}: no procedure name in the metadata; give --procedure"),
    };
    let time_scale = match (a.time_scale, run.and_then(|m| m.get("sim_time_scale"))) {
        (Some(k), _) => k,
        (None, Some(k)) => k
            .parse()
            .with_context(|| format!("{path}: sim_time_scale '{k}' is not a number"))?,
        (None, None) => 1.0,
    };
    if !(time_scale.is_finite() && time_scale > 0.0) {
        bail!("--time-scale must be positive, got {time_scale}");
    }
    let p = Procedure::load(&name, &cfg.context())?;
    if (p.sample_rate_hz - rec.sample_rate_hz).abs() > 1e-9 * p.sample_rate_hz {
        bail!(
            "{path}: recorded at {} Hz, but procedure '{name}' runs at {} Hz",
            rec.sample_rate_hz,
            p.sample_rate_hz
        );
    }
    let (Some(first), Some(last)) = (rec.imu.first(), rec.imu.last()) else {
        bail!("{path}: no /imu samples");
    };
    let c0 = first.counter;
    // Every step's last complete dwell, in the order of the steps' first dwell_end.
    let mut measured: Vec<MeasuredStep> = Vec::new();
    for span in crate::engine::dataset::dwell_spans(&rec.events, &path)? {
        if span.first_sample < c0 {
            bail!(
                "{path}: step {}'s dwell starts at sample {}, before the first /imu sample {c0}",
                span.step,
                span.first_sample
            );
        }
        measured.push(MeasuredStep {
            index: span.step,
            dwell_start: span.first_sample - c0,
            dwell_end: span.end.sample + 1 - c0,
            dwells: span.complete,
        });
    }
    let order: Vec<u32> = measured.iter().map(|m| m.index).collect();
    let planned: Vec<u32> = p.steps.iter().map(|s| s.index).collect();
    if order != planned {
        bail!(
            "{path}: the recording's dwells (steps {}) are not procedure '{name}' ({} steps); give --procedure",
            summarise(&order),
            planned.len()
        );
    }
    for (m, s) in measured.iter().zip(&p.steps) {
        if m.dwell_end - m.dwell_start != s.dwell_samples {
            bail!(
                "{path}: step {} dwelt {} samples, procedure '{name}' says {} (was the run's --dwell-s different?)",
                m.index,
                m.dwell_end - m.dwell_start,
                s.dwell_samples
            );
        }
    }
    let model = SettleModel::simulator(time_scale, p.sample_rate_hz);
    let start_deg = [a.start_deg[0], a.start_deg[1], a.start_deg[2]];
    let sch = schedule(&p, &cfg.limits, start_deg, &model)?;
    // The run ends when the table is at rest after the last dwell: every gyro back at its value at rest
    // before the run, for REST_SAMPLES samples.
    let rest_n = rec.imu.len().min(200);
    let rest: [f64; 3] =
        std::array::from_fn(|k| rec.imu[..rest_n].iter().map(|s| s.gyro_dps[k]).sum::<f64>() / rest_n as f64);
    let last_end = measured.last().map_or(0, |m| m.dwell_end);
    let after = rec.imu.partition_point(|s| s.counter - c0 < last_end);
    let at_rest =
        |s: &ratectl_drivers::bridge::ImuSample| (0..3).all(|k| (s.gyro_dps[k] - rest[k]).abs() < REST_TOL_DPS);
    let mut run_len = 0usize;
    let mut end_sample = None;
    for s in &rec.imu[after..] {
        run_len = if at_rest(s) { run_len + 1 } else { 0 };
        if run_len == REST_SAMPLES {
            end_sample = Some(s.counter + 1 - REST_SAMPLES as u64 - c0);
            break;
        }
    }
    let (end_sample, end_note) = match end_sample {
        Some(e) => (e, "the table at rest after the last dwell"),
        None => (
            last.counter + 1 - c0,
            "the last /imu sample: the recording ends before the table is at rest",
        ),
    };
    let fs = p.sample_rate_hz;
    let measured_s = end_sample as f64 / fs;
    // Per step: the error of the predicted dwell start, and of the interval from the previous dwell's end
    // (or the run's start) to this one's end.
    let mut rows = Vec::with_capacity(measured.len());
    let (mut prev_m, mut prev_p) = (0u64, 0u64);
    for (m, t) in measured.iter().zip(&sch.steps) {
        let (im, ip) = (m.dwell_end - prev_m, t.dwell_end_sample - prev_p);
        rows.push(json!({
            "step": m.index,
            "dwells": m.dwells,
            "measured_dwell_start_sample": m.dwell_start,
            "predicted_dwell_start_sample": t.dwell_start_sample,
            "measured_interval_s": im as f64 / fs,
            "predicted_interval_s": ip as f64 / fs,
            "interval_error_pct": 100.0 * (ip as f64 - im as f64) / im as f64,
        }));
        (prev_m, prev_p) = (m.dwell_end, t.dwell_end_sample);
    }
    let errs: Vec<f64> = rows
        .iter()
        .map(|r| r["interval_error_pct"].as_f64().unwrap_or(0.0))
        .collect();
    let rms_pct = (errs.iter().map(|e| e * e).sum::<f64>() / errs.len().max(1) as f64).sqrt();
    let mean_pct = errs.iter().sum::<f64>() / errs.len().max(1) as f64;
    let remeasured = measured.iter().filter(|m| m.dwells > 1).count();
    let doc = json!({
        "procedure": p.name,
        "steps": measured.len(),
        "time_scale": time_scale,
        "measured_s": measured_s,
        "measured_end": end_note,
        "predicted_s": sch.duration_s,
        "minimum_s": sch.minimum_s,
        "measured_over_minimum": measured_s / sch.minimum_s,
        "predicted_over_measured": sch.duration_s / measured_s,
        "step_interval_error_pct": { "mean": mean_pct, "rms": rms_pct },
        "remeasured_steps": remeasured,
        "settle_model": model,
        "per_step": if a.steps { serde_json::Value::Array(rows.clone()) } else { serde_json::Value::Null },
    });
    if a.json {
        println!("{}", serde_json::to_string_pretty(&doc)?);
        return Ok(());
    }
    println!(
        "procedure {}: {} steps, simulator time scale {time_scale}, simulated time",
        p.name,
        measured.len()
    );
    println!("measured            {measured_s:10.3} s   (first /imu sample to {end_note})");
    println!(
        "predicted           {:10.3} s   (timing::schedule; command latency {} samples, detection {} samples)",
        sch.duration_s, model.command_latency_samples, model.detect_samples
    );
    println!(
        "minimum             {:10.3} s   (dwells and time-optimal moves)",
        sch.minimum_s
    );
    println!("measured / minimum  {:10.4}", measured_s / sch.minimum_s);
    println!("predicted / measured{:10.4}", sch.duration_s / measured_s);
    println!("step interval error mean {mean_pct:+.2} %, RMS {rms_pct:.2} % (predicted − measured, per step)");
    if remeasured > 0 {
        println!("{remeasured} step(s) measured more than once: the model has no re-measurements");
    }
    if a.steps {
        println!(
            "{:>5} {:>14} {:>14} {:>12} {:>12} {:>8}",
            "step", "meas. start", "pred. start", "meas. int s", "pred. int s", "err %"
        );
        for r in &rows {
            println!(
                "{:>5} {:>14} {:>14} {:>12.3} {:>12.3} {:>+8.2}",
                r["step"].as_u64().unwrap_or(0),
                r["measured_dwell_start_sample"].as_u64().unwrap_or(0),
                r["predicted_dwell_start_sample"].as_u64().unwrap_or(0),
                r["measured_interval_s"].as_f64().unwrap_or(f64::NAN),
                r["predicted_interval_s"].as_f64().unwrap_or(f64::NAN),
                r["interval_error_pct"].as_f64().unwrap_or(f64::NAN)
            );
        }
    }
    Ok(())
}

/// "1..87" for a contiguous run of step numbers, else the first few.
fn summarise(steps: &[u32]) -> String {
    match (steps.first(), steps.last()) {
        (None, _) | (_, None) => "none".into(),
        (Some(a), Some(b)) if steps.windows(2).all(|w| w[1] == w[0] + 1) => format!("{a}..{b}"),
        _ => format!("{:?}…", &steps[..steps.len().min(5)]),
    }
}

fn allan_bench(a: AllanBench) -> Result<()> {
    let taus = allan::parse_taus(&a.taus)?;
    let kind = Deviation::ALL
        .into_iter()
        .find(|k| k.name() == a.kind)
        .with_context(|| format!("--kind '{}': expected oadev, adev, mdev, hdev or ohdev", a.kind))?;
    let values = read_f64s(&a.input)?;
    if a.channels == 0 || values.is_empty() || values.len() % a.channels != 0 {
        bail!(
            "{}: {} values is not {} channels of f64 samples",
            a.input.display(),
            values.len(),
            a.channels
        );
    }
    let n = values.len() / a.channels;
    let input_bytes = values.len() * 8;
    let names: Vec<String> = (0..a.channels).map(|i| format!("channel {i}")).collect();
    let channels: Vec<(&str, &[f64])> = names.iter().map(String::as_str).zip(values.chunks_exact(n)).collect();
    let mut best = f64::INFINITY;
    let mut curves = Vec::new();
    for _ in 0..a.repeat.max(1) {
        let t0 = Instant::now();
        curves = match kind {
            Deviation::Oadev => allan::oadev_channels(&channels, a.rate_hz, &taus)?,
            k => channels
                .iter()
                .map(|(_, y)| allan::deviation(y, a.rate_hz, &taus, k))
                .collect::<std::result::Result<_, _>>()?,
        };
        best = best.min(t0.elapsed().as_secs_f64());
    }
    let peak = peak_rss_bytes();
    let doc = json!({
        "samples_per_channel": n,
        "channels": a.channels,
        "kind": kind.name(),
        "taus": match taus { TauSpec::Octave => "octave".to_string(), TauSpec::Decade => "decade".into(), TauSpec::List(_) => a.taus.clone() },
        "threads": std::thread::available_parallelism().map(|p| p.get()).unwrap_or(1),
        "best_s": best,
        "repeat": a.repeat.max(1),
        "input_bytes": input_bytes,
        "peak_rss_bytes": peak,
        "peak_over_input": peak.map(|p| p as f64 / input_bytes as f64),
        "adev": curves.iter().map(|c| c.points.iter().map(|p| p.dev).collect::<Vec<_>>()).collect::<Vec<_>>(),
        "tau_s": curves.first().map(|c| c.points.iter().map(|p| p.tau_s).collect::<Vec<_>>()),
    });
    println!("{}", serde_json::to_string(&doc)?);
    Ok(())
}

/// Reads little-endian f64s in blocks, so the file is held once in memory (the benchmark reports the peak).
fn read_f64s(path: &std::path::Path) -> Result<Vec<f64>> {
    use std::io::Read as _;
    let mut f = std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let len = f.metadata()?.len();
    if len % 8 != 0 {
        bail!("{}: {len} bytes is not a whole number of f64 values", path.display());
    }
    let mut out = Vec::with_capacity((len / 8) as usize);
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let k = f
            .read(&mut buf)
            .with_context(|| format!("cannot read {}", path.display()))?;
        if k == 0 {
            break;
        }
        // Blocks are read whole or the tail carries over, so no value is split.
        let whole = k - k % 8;
        out.extend(
            buf[..whole]
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes"))),
        );
        if whole < k {
            let rest = k - whole;
            let mut tail = [0u8; 8];
            tail[..rest].copy_from_slice(&buf[whole..k]);
            f.read_exact(&mut tail[rest..])
                .with_context(|| format!("cannot read {}", path.display()))?;
            out.push(f64::from_le_bytes(tail));
        }
    }
    Ok(out)
}

/// The process's peak resident set (VmHWM), where /proc tells it.
fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}
