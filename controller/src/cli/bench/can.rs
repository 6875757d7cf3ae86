//! `ratectl bench can-record`: records an IMU on CAN into MCAP for a while and counts what the file lost;
//! `ratectl bench can-compare`: decodes a `candump -l` log of the same interface over the same time with
//! the same decoder and counts its losses over the recording's window, so that scripts/bench-can.sh puts
//! ratectl's losses beside candump's.

use anyhow::{bail, Context as _, Result};
use clap::Args;
use ratectl_drivers::can::{Event, Frame};
use ratectl_recordings::RunMeta;
use serde_json::json;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

#[derive(Args)]
pub struct CanRecordBench {
    /// The IMU link, e.g. `dbc+can://vcan0` or `j1939+can://vcan0?sa=0x80`.
    #[arg(long, value_name = "URI")]
    pub imu: String,
    /// How long to record, from the first sample on.
    #[arg(long, value_name = "S", default_value_t = 10.0)]
    pub seconds: f64,
    /// The IMU's sample rate (for the recording's time stamps).
    #[arg(long, value_name = "HZ", default_value_t = 1000.0)]
    pub sample_rate_hz: f64,
    /// The MCAP file to record into.
    #[arg(long, value_name = "FILE.mcap")]
    pub record: PathBuf,
    #[arg(long)]
    pub json: bool,
}

#[derive(Args)]
pub struct CanCompareBench {
    /// A recording of `ratectl bench can-record`.
    #[arg(long, value_name = "FILE.mcap")]
    pub recording: PathBuf,
    /// A `candump -l` log of the same interface, taken over (at least) the recording's time.
    #[arg(long, value_name = "FILE.log")]
    pub candump_log: PathBuf,
    /// The IMU URI the recording was made with (its decoder decodes the log); default: from the recording.
    #[arg(long, value_name = "URI")]
    pub imu: Option<String>,
    #[arg(long)]
    pub json: bool,
}

/// Counter gaps and missing samples in a sequence of sample counters.
fn gaps(counters: impl Iterator<Item = u64>) -> (u64, u64, u64) {
    let (mut n, mut gaps, mut missing) = (0u64, 0u64, 0u64);
    let mut last: Option<u64> = None;
    for c in counters {
        n += 1;
        if let Some(l) = last {
            if c != l + 1 {
                gaps += 1;
                missing += c.saturating_sub(l + 1);
            }
        }
        last = Some(c);
    }
    (n, gaps, missing)
}

/// The frames of a `candump -l` log: lines `(time) iface FRAME`.
pub fn read_candump_log(path: &Path) -> Result<Vec<Frame>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let Some(frame) = line.split_whitespace().nth(2) else {
            if line.trim().is_empty() {
                continue;
            }
            bail!("{}:{}: not a candump -l line: `{line}`", path.display(), i + 1);
        };
        out.push(
            frame
                .parse::<Frame>()
                .with_context(|| format!("{}:{}", path.display(), i + 1))?,
        );
    }
    Ok(out)
}

pub fn can_record_bench(a: CanRecordBench) -> Result<()> {
    if !(a.seconds.is_finite() && a.seconds > 0.0) {
        bail!("--seconds must be positive, got {}", a.seconds);
    }
    let meta = RunMeta {
        procedure: "bench can-record".into(),
        sample_rate_hz: a.sample_rate_hz,
        extra: [("imu_uri".to_string(), a.imu.clone())].into(),
    };
    let recorder = crate::engine::recorder::RecorderThread::start(&a.record, meta, Default::default())?;
    let rec = recorder.handle();
    let rt = tokio::runtime::Runtime::new()?;
    let (frames_rx, elapsed_s, stats) = rt.block_on(async {
        let mut imu = ratectl_drivers::open_imu(&a.imu).await?;
        let mut buf = Vec::with_capacity(4096);
        let mut raw = Vec::new();
        let mut frames = 0u64;
        let mut t0: Option<Instant> = None;
        let limit = Duration::from_secs_f64(a.seconds);
        loop {
            let wait = match t0 {
                Some(t) => limit.saturating_sub(t.elapsed()),
                // The first sample may take a while: the sender may start after us.
                None => Duration::from_secs(30),
            };
            match tokio::time::timeout(wait, imu.read_samples(&mut buf)).await {
                Err(_) if t0.is_none() => bail!("{}: no sample within 30 s", a.imu),
                Err(_) => break,
                Ok(r) => r.with_context(|| a.imu.clone())?,
            }
            t0.get_or_insert_with(Instant::now);
            let batch = std::mem::take(&mut buf);
            imu.take_raw_frames(&mut raw);
            frames += raw.len() as u64;
            if let (false, Some(s)) = (raw.is_empty(), batch.last()) {
                rec.can_frames(s.counter, std::mem::take(&mut raw))
                    .map_err(anyhow::Error::msg)?;
            }
            rec.imu(batch).map_err(anyhow::Error::msg)?;
        }
        let elapsed = t0.map_or(0.0, |t| t.elapsed().as_secs_f64());
        anyhow::Ok((frames, elapsed, imu.stats()))
    })?;
    drop(rec);
    let path = recorder.finish()?;
    // What the file holds, read back: the zero-loss claim is about the recording, not about memory.
    let back = ratectl_recordings::read(&path)?;
    let (samples, gap_count, missing) = gaps(back.imu.iter().map(|s| s.counter));
    let ours = json!({
        "samples": samples,
        "frames": back.can_frames.len(),
        "frames_received": frames_rx,
        "counter_gaps": gap_count,
        "samples_missing": missing,
        "seconds": elapsed_s,
        "frames_per_s": back.can_frames.len() as f64 / elapsed_s.max(1e-9),
        "decoder": serde_json::to_value(stats)?,
    });
    let doc = json!({ "imu": a.imu, "ratectl": ours });
    if a.json {
        println!("{}", serde_json::to_string_pretty(&doc)?);
    } else {
        println!(
            "ratectl: {} samples, {} frames in {:.2} s ({:.0} frames/s), {} counter gaps ({} samples missing)",
            samples,
            back.can_frames.len(),
            elapsed_s,
            ours["frames_per_s"].as_f64().unwrap_or(0.0),
            gap_count,
            missing
        );
    }
    Ok(())
}

pub fn can_compare_bench(a: CanCompareBench) -> Result<()> {
    let doc = compare(&a)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&doc)?);
    } else {
        println!(
            "over {} samples: ratectl {} missing ({} gaps), candump {} missing ({} gaps)",
            doc["window_samples"],
            doc["ratectl"]["samples_missing"],
            doc["ratectl"]["counter_gaps"],
            doc["candump"]["samples_missing"],
            doc["candump"]["counter_gaps"]
        );
    }
    Ok(())
}

/// candump's losses over the window of a recording: its log decoded with the recording's decoder.
fn compare(a: &CanCompareBench) -> Result<serde_json::Value> {
    let back = ratectl_recordings::read(&a.recording)?;
    let uri = match (
        &a.imu,
        back.meta
            .get(ratectl_recordings::RUN_METADATA_NAME)
            .and_then(|m| m.get("imu_uri")),
    ) {
        (Some(u), _) | (None, Some(u)) => u.clone(),
        (None, None) => bail!("{}: no imu_uri in the metadata; give --imu", a.recording.display()),
    };
    let (Some(first), Some(last)) = (back.imu.first(), back.imu.last()) else {
        bail!("{}: no /imu samples", a.recording.display());
    };
    let (first, last) = (first.counter, last.counter);
    let (n, g, m) = gaps(back.imu.iter().map(|s| s.counter));
    let frames = read_candump_log(&a.candump_log)?;
    let mut dec = ratectl_drivers::transport::can_frame_decoder(&uri)?;
    let mut decoded = Vec::new();
    for f in &frames {
        dec.push(&Event::Frame(*f), &mut decoded);
    }
    // Counters are the decoder's own, unwrapped from the first frame it saw, so the two numberings differ
    // by an offset. Find it from the samples' contents: the first recorded sample that candump also has
    // (candump may have lost the very first ones).
    let key = |s: &ratectl_drivers::bridge::ImuSample| (s.gyro_dps.map(f64::to_bits), s.accel_g.map(f64::to_bits));
    let index: std::collections::HashMap<_, usize> =
        decoded.iter().enumerate().rev().map(|(i, s)| (key(s), i)).collect();
    let (rec_i, start) = back
        .imu
        .iter()
        .enumerate()
        .take(10_000)
        .find_map(|(i, s)| index.get(&key(s)).map(|&j| (i, j)))
        .with_context(|| {
            format!(
                "{}: none of the recording's first samples is in the candump log (was it taken at the same time?)",
                a.candump_log.display()
            )
        })?;
    // The candump sample at `start` is recorded sample `rec_i`: shift candump's numbering onto the recording's.
    let offset = decoded[start].counter as i128 - back.imu[rec_i].counter as i128;
    let window: Vec<u64> = decoded
        .iter()
        .map(|s| (s.counter as i128 - offset) as u64)
        .filter(|c| (first..=last).contains(c))
        .collect();
    let (cn, cg, cm) = gaps(window.iter().copied());
    let head_missing = window.first().map_or(0, |c| c - first);
    let tail_missing = window.last().map_or(last - first + 1, |c| last - c);
    let doc = json!({
        "imu": uri,
        "window_samples": last - first + 1,
        "ratectl": { "samples": n, "counter_gaps": g, "samples_missing": m, "frames": back.can_frames.len() },
        "candump": { "frames": frames.len(), "samples": cn,
                     "counter_gaps": cg + u64::from(head_missing > 0) + u64::from(tail_missing > 0),
                     "samples_missing": cm + head_missing + tail_missing },
    });
    Ok(doc)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gaps_count_jumps_and_the_samples_they_skip() {
        assert_eq!(gaps([5u64, 6, 7].into_iter()), (3, 0, 0));
        assert_eq!(gaps([1u64, 2, 5, 6, 8].into_iter()), (5, 2, 3));
        assert_eq!(gaps(std::iter::empty()), (0, 0, 0));
    }

    #[test]
    fn candump_logs_parse_and_bad_lines_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("c.log");
        std::fs::write(
            &p,
            "(1.000000) vcan0 123#0102\n\n(1.000100) vcan0 18F02A80##0AABBCCDDEEFF0011223344\n",
        )
        .unwrap();
        let err = read_candump_log(&p).unwrap_err();
        assert!(format!("{err:#}").contains("c.log:3"), "{err:#}");
        std::fs::write(&p, "(1.000000) vcan0 123#0102\n(1.000100) vcan0 18F02A80##0AABBCCDD\n").unwrap();
        let f = read_candump_log(&p).unwrap();
        assert_eq!(f.len(), 2);
        assert!(f[1].is_fd() && f[1].id().is_extended());
        std::fs::write(&p, "garbage\n").unwrap();
        assert!(format!("{:#}", read_candump_log(&p).unwrap_err()).contains("not a candump -l line"));
    }

    /// The bench's own DBC decodes cangen's counting payload (`-I 7A0 -L 8 -D i`), one sample a frame.
    #[test]
    fn the_bench_dbc_decodes_cangen_frames() {
        use ratectl_drivers::can::imu::FrameDecoder as _;
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scripts/bench-can");
        let mut dec =
            ratectl_drivers::can::dbc::DbcDecoder::from_files(&dir.join("cangen.dbc"), &dir.join("cangen.toml"))
                .unwrap();
        let mut out = Vec::new();
        for n in (1u64..=600).filter(|n| *n != 300) {
            let f = Frame::new(ratectl_drivers::can::CanId::Standard(0x7A0), &n.to_le_bytes()).unwrap();
            dec.push(&Event::Frame(f), &mut out);
        }
        assert_eq!(out.len(), 599);
        assert_eq!(out[0].gyro_dps, [1.0; 3]);
        assert_eq!(out[598].accel_g, [600.0; 3]);
        assert_eq!(out[598].counter - out[0].counter, 599, "the counter unwraps past 255");
        assert_eq!(dec.stats().samples_missing, 1);
    }

    #[test]
    fn compare_finds_the_window_in_a_log_that_lost_the_first_frame() {
        let dir = tempfile::tempdir().unwrap();
        let bench = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scripts/bench-can");
        let uri = format!(
            "dbc+can://vcan0?dbc={}&map={}",
            bench.join("cangen.dbc").display(),
            bench.join("cangen.toml").display()
        );
        let frame = |n: u64| Frame::new(ratectl_drivers::can::CanId::Standard(0x7A0), &n.to_le_bytes()).unwrap();
        // The recording: samples 10..=400 of the stream, decoded as ratectl would.
        let mut dec = ratectl_drivers::transport::can_frame_decoder(&uri).unwrap();
        let mut samples = Vec::new();
        for n in 10..=400 {
            dec.push(&Event::Frame(frame(n)), &mut samples);
        }
        let rec_path = dir.path().join("r.mcap");
        let meta = RunMeta {
            procedure: "bench can-record".into(),
            sample_rate_hz: 1000.0,
            extra: [("imu_uri".to_string(), uri.clone())].into(),
        };
        let mut rec = ratectl_recordings::Recorder::create(&rec_path, meta).unwrap();
        for s in &samples {
            rec.write_imu(s).unwrap();
        }
        rec.finish().unwrap();
        // candump's log: from 1 on, without 10 (the recording's first) and without 200 and 201.
        let log: String = (1..=450)
            .filter(|n| ![10, 200, 201].contains(n))
            .map(|n| format!("(1.{n:06}) vcan0 {}\n", frame(n)))
            .collect();
        let log_path = dir.path().join("candump.log");
        std::fs::write(&log_path, log).unwrap();
        let doc = compare(&CanCompareBench {
            recording: rec_path,
            candump_log: log_path,
            imu: None,
            json: true,
        })
        .unwrap();
        assert_eq!(doc["window_samples"], 391);
        assert_eq!(doc["ratectl"]["samples_missing"], 0);
        assert_eq!(doc["candump"]["samples_missing"], 3, "{doc}");
        assert_eq!(doc["candump"]["counter_gaps"], 2, "{doc}");
    }
}
