//! `ratectl bench`: speed measurements that `scripts/bench-*.sh` compare with peer tools in the same run,
//! and the accuracy Monte Carlo. Benchmarks, not tests: they measure and report; nothing here asserts.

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
    Accuracy(crate::accuracy::AccuracyBench),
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
        BenchCommand::Accuracy(a) => crate::accuracy::accuracy_bench(a, cfg),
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
