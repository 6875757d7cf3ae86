//! `ratectl bench record`: what the recorder's fsync policy costs. The same synthetic IMU stream is recorded
//! through the run's own recorder thread once per policy, flushed once per second of IMU time as a run is;
//! each policy's time is reported beside `never`'s, measured in the same run on the same disk.

use crate::engine::recorder::{RecordOptions, RecorderThread};
use anyhow::{bail, Context as _, Result};
use clap::Args;
use rand::{Rng as _, SeedableRng as _};
use rand_chacha::ChaCha8Rng;
use ratectl_drivers::bridge::ImuSample;
use ratectl_recordings::{Fsync, RunMeta};
use std::path::PathBuf;
use std::time::Instant;

#[derive(Args)]
pub struct RecordBench {
    /// Seconds of IMU data recorded per policy.
    #[arg(long, default_value_t = 300)]
    pub seconds: u64,
    #[arg(long, default_value_t = 1000)]
    pub rate_hz: u64,
    /// The directory the recordings go to (the disk being measured); they are removed afterwards.
    #[arg(long, value_name = "DIR", default_value = ".")]
    pub dir: PathBuf,
    /// Timed repetitions of each policy, interleaved; the best is reported.
    #[arg(long, default_value_t = 3)]
    pub repeat: usize,
    #[arg(long)]
    pub json: bool,
}

/// Noisy samples, so that the compression has real work to do, as on a real unit.
fn samples(rng: &mut ChaCha8Rng, first: u64, n: u64) -> Vec<ImuSample> {
    (first..first + n)
        .map(|counter| {
            let mut noise = |scale: f64| scale * rng.random_range(-0.5..0.5);
            ImuSample {
                counter,
                gyro_dps: [noise(0.01), noise(0.01), noise(0.01)],
                accel_g: [noise(1e-3), noise(1e-3), 1.0 + noise(1e-3)],
                temp_c: 25.0,
                diag: 0,
                mag_ut: None,
            }
        })
        .collect()
}

/// One policy's recording: (name, total s, mean flush s, p99 flush s, file bytes).
type Row = (&'static str, f64, f64, f64, u64);

fn record_once(a: &RecordBench, name: &'static str, fsync: Fsync) -> Result<Row> {
    let path = a
        .dir
        .join(format!("ratectl-bench-record-{name}-{}.mcap", std::process::id()));
    let meta = RunMeta {
        procedure: "bench record".into(),
        sample_rate_hz: a.rate_hz as f64,
        extra: Default::default(),
    };
    let opts = RecordOptions {
        fsync,
        ..Default::default()
    };
    let start = Instant::now();
    let recorder = RecorderThread::start(&path, meta, opts)?;
    let rec = recorder.handle();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut flush_s = Vec::with_capacity(a.seconds as usize);
    let batch = (a.rate_hz / 100).max(1);
    for s in 0..a.seconds {
        let mut sent = 0;
        while sent < a.rate_hz {
            let n = batch.min(a.rate_hz - sent);
            rec.imu(samples(&mut rng, s * a.rate_hz + sent, n))
                .map_err(anyhow::Error::msg)?;
            sent += n;
        }
        let t = Instant::now();
        rec.flush()?;
        flush_s.push(t.elapsed().as_secs_f64());
    }
    drop(rec);
    recorder.finish()?;
    let total_s = start.elapsed().as_secs_f64();
    let bytes = std::fs::metadata(&path)
        .with_context(|| path.display().to_string())?
        .len();
    std::fs::remove_file(&path).with_context(|| format!("cannot remove {}", path.display()))?;
    flush_s.sort_by(f64::total_cmp);
    let mean = flush_s.iter().sum::<f64>() / flush_s.len() as f64;
    let p99 = flush_s[((flush_s.len() as f64 * 0.99) as usize).min(flush_s.len() - 1)];
    Ok((name, total_s, mean, p99, bytes))
}

pub fn record_bench(a: RecordBench) -> Result<()> {
    if a.seconds == 0 || a.rate_hz == 0 {
        bail!("--seconds and --rate-hz must be at least 1");
    }
    if a.repeat == 0 {
        bail!("--repeat must be at least 1");
    }
    let policies = [
        ("never", Fsync::Never),
        ("finish", Fsync::Finish),
        ("flush", Fsync::Flush),
    ];
    let mut rows: Vec<Option<Row>> = vec![None; policies.len()];
    // Interleaved, so that a disk's slow moment does not fall on one policy only.
    for _ in 0..a.repeat {
        for (k, &(name, fsync)) in policies.iter().enumerate() {
            let r = record_once(&a, name, fsync)?;
            if rows[k].as_ref().is_none_or(|b| r.1 < b.1) {
                rows[k] = Some(r);
            }
        }
    }
    let rows: Vec<Row> = rows.into_iter().flatten().collect();
    let never_s = rows[0].1;
    if a.json {
        let doc: Vec<_> = rows
            .iter()
            .map(|(name, total_s, mean, p99, bytes)| {
                serde_json::json!({
                    "fsync": name, "total_s": total_s, "vs_never": total_s / never_s,
                    "flush_mean_ms": mean * 1e3, "flush_p99_ms": p99 * 1e3, "bytes": bytes,
                })
            })
            .collect();
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({
                "seconds": a.seconds, "rate_hz": a.rate_hz, "dir": a.dir, "policies": doc,
            }))?
        );
        return Ok(());
    }
    println!(
        "{} s of one IMU at {} Hz, flushed every second of IMU time, into {}:",
        a.seconds,
        a.rate_hz,
        a.dir.display()
    );
    println!("fsync    total      vs never  flush mean  flush p99   file");
    for (name, total_s, mean, p99, bytes) in &rows {
        println!(
            "{name:<8} {total_s:>7.3} s  {:>7.2}×  {:>8.3} ms  {:>8.3} ms  {:.1} MB",
            total_s / never_s,
            mean * 1e3,
            p99 * 1e3,
            *bytes as f64 / 1e6
        );
    }
    Ok(())
}
