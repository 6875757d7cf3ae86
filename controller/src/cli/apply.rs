//! `ratectl apply`: a compensated copy of a recording or CSV, the calibration applied sample by sample with
//! [`ErrorModel`] (thesis eq. 5.17, 5.18).
//!
//! - An MCAP recording is copied record for record, with every `/imu` message replaced by the compensated
//!   sample (same topic, schema, sequence, stamps and units), so that every command that reads a recording
//!   reads the compensated data. The attachments that describe the raw data are kept under a `raw_` name
//!   (`raw_calibration.json`, `raw_verification.json`, `raw_truth.json`), so that `fit` does not compare the
//!   compensated data with the raw IMU's truth; the calibration applied is attached as
//!   `applied_calibration.json` and a `ratectl.apply` metadata record names the files.
//! - A fit CSV (`t_s,step,gx_dps,…,az_g`) is written with the same columns, `t_s` and `step` as they were.

use crate::config::Config;
use anyhow::{bail, Context as _, Result};
use nalgebra::Vector3;
use ratectl_procedures::estimate::thermal::ThermalCalibration;
use ratectl_procedures::model::{Calibration, ErrorModel};
use ratectl_recordings::{ros2, IMU_STATUS_TOPIC, IMU_TOPIC, STANDARD_GRAVITY_MPS2};
use std::borrow::Cow;
use std::collections::BTreeMap;
use std::io::Write as _;
use std::path::{Path, PathBuf};

#[derive(clap::Args)]
pub struct ApplyArgs {
    /// A recording (.mcap) or a fit CSV (.csv).
    pub input: PathBuf,
    /// The calibration to apply (JSON, a `fit --json` document, or TOML).
    #[arg(long, value_name = "FILE")]
    pub calibration: PathBuf,
    /// The compensated copy; default `<input>-compensated.<ext>` beside the input.
    #[arg(long, short, value_name = "FILE")]
    pub output: Option<PathBuf>,
}

impl ApplyArgs {
    fn output(&self) -> PathBuf {
        self.output.clone().unwrap_or_else(|| {
            let stem = self.input.file_stem().map_or("data".into(), |s| s.to_string_lossy());
            let ext = self.input.extension().map_or("mcap".into(), |e| e.to_string_lossy());
            self.input.with_file_name(format!("{stem}-compensated.{ext}"))
        })
    }
}

/// The recording's attachments that describe the raw `/imu` data, and their names in the copy.
const RAW_ATTACHMENTS: [(&str, &str); 3] = [
    ("calibration.json", "raw_calibration.json"),
    ("verification.json", "raw_verification.json"),
    ("truth.json", "raw_truth.json"),
];

/// What is applied: one calibration, or a thermal calibration evaluated at each sample's IMU temperature.
enum Applied {
    Fixed(Box<Calibration>),
    Thermal {
        th: ThermalCalibration,
        /// The temperature `model` was made for.
        at: Option<Box<(f64, ErrorModel)>>,
    },
}

/// How far beyond its valid range a thermal calibration is applied (at the range's end), °C.
const THERMAL_MARGIN_C: f64 = 2.0;

impl Applied {
    fn json(&self) -> Result<Vec<u8>> {
        Ok(match self {
            Applied::Fixed(c) => serde_json::to_vec_pretty(c)?,
            Applied::Thermal { th, .. } => serde_json::to_vec_pretty(th)?,
        })
    }

    /// The model for a sample at `temp_c` (the IMU temperature of the latest `/imu/status`).
    fn model(&mut self, temp_c: Option<f64>, sample: u32) -> Result<ErrorModel> {
        match self {
            Applied::Fixed(c) => Ok(c.model()),
            Applied::Thermal { th, at } => {
                let t = temp_c.with_context(|| {
                    format!("/imu message {sample} has no IMU temperature before it (no /imu/status): a thermal calibration cannot be applied")
                })?;
                if let Some(cached) = at {
                    if cached.0 == t {
                        return Ok(cached.1);
                    }
                }
                let (cal, _) = th
                    .at_clamped(t, THERMAL_MARGIN_C)
                    .with_context(|| format!("/imu message {sample} at {t} °C"))?;
                let m = cal.model();
                *at = Some(Box::new((t, m)));
                Ok(m)
            }
        }
    }
}

pub fn apply(args: ApplyArgs, _cfg: &Config) -> Result<()> {
    let mut applied = match crate::cli::export::read_thermal(&args.calibration)? {
        Some(th) => Applied::Thermal { th, at: None },
        None => Applied::Fixed(Box::new(crate::cli::load_calibration(&args.calibration)?)),
    };
    let output = args.output();
    if same_file(&args.input, &output) {
        bail!(
            "-o {} is the input itself: write the compensated copy to another file",
            output.display()
        );
    }
    let is_csv = args.input.extension().is_some_and(|e| e.eq_ignore_ascii_case("csv"));
    let n = match (&applied, is_csv) {
        (Applied::Fixed(cal), true) => apply_csv(&args.input, &output, &cal.model())?,
        (Applied::Thermal { .. }, true) => bail!(
            "{} is a thermal calibration, which needs each sample's IMU temperature: a fit CSV has none; apply it \
             to the recording",
            args.calibration.display()
        ),
        (_, false) => apply_mcap(&args, &output, &mut applied)?,
    };
    eprintln!(
        "{}: {n} samples compensated with {} into {}",
        args.input.display(),
        args.calibration.display(),
        output.display()
    );
    Ok(())
}

fn same_file(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => false,
    }
}

/// One sample compensated: (gyro deg/s, accel g).
fn compensate(m: &ErrorModel, gyro_dps: [f64; 3], accel_g: [f64; 3]) -> ([f64; 3], [f64; 3]) {
    let f = m.compensate_accel_g(&Vector3::from(accel_g));
    let w = m.compensate_gyro_dps(&Vector3::from(gyro_dps), &f);
    (w.into(), f.into())
}

fn apply_csv(input: &Path, output: &Path, m: &ErrorModel) -> Result<usize> {
    use ratectl_procedures::procedure::csv::HEADER;
    let name = input.display().to_string();
    let file = std::fs::File::open(input).with_context(|| format!("cannot read {name}"))?;
    let mut reader = csv::ReaderBuilder::new()
        .has_headers(true)
        .trim(csv::Trim::All)
        .from_reader(std::io::BufReader::new(file));
    let header = reader.headers().with_context(|| format!("{name}:1"))?.clone();
    if header.iter().collect::<Vec<_>>() != HEADER {
        bail!(
            "{name}:1: header is '{}', expected '{}'",
            header.iter().collect::<Vec<_>>().join(","),
            HEADER.join(",")
        );
    }
    let out = std::fs::File::create(output).with_context(|| format!("cannot create {}", output.display()))?;
    let mut out = std::io::BufWriter::new(out);
    let wr = |e: std::io::Error| anyhow::Error::new(e).context(format!("writing {}", output.display()));
    writeln!(out, "{}", HEADER.join(",")).map_err(wr)?;
    let mut n = 0;
    for record in reader.records() {
        let record = record.map_err(|e| {
            let line = e.position().map(|p| p.line()).unwrap_or(0);
            anyhow::anyhow!("{name}:{line}: {e}")
        })?;
        let line = record.position().map(|p| p.line()).unwrap_or(0);
        let num = |i: usize| -> Result<f64> {
            let v = &record[i];
            v.parse::<f64>().ok().filter(|x| x.is_finite()).with_context(|| {
                format!(
                    "{name}:{line}: column {} ({}) is '{v}', not a finite number",
                    i + 1,
                    HEADER[i]
                )
            })
        };
        num(0)?;
        if record[1].parse::<u32>().is_err() {
            bail!("{name}:{line}: column 2 (step) is '{}', not a step index", &record[1]);
        }
        let v: Vec<f64> = (2..8).map(num).collect::<Result<_>>()?;
        let (w, f) = compensate(m, [v[0], v[1], v[2]], [v[3], v[4], v[5]]);
        writeln!(
            out,
            "{},{},{},{},{},{},{},{}",
            &record[0], &record[1], w[0], w[1], w[2], f[0], f[1], f[2]
        )
        .map_err(wr)?;
        n += 1;
    }
    out.flush().map_err(wr)?;
    Ok(n)
}

fn apply_mcap(args: &ApplyArgs, output: &std::path::Path, cal: &mut Applied) -> Result<usize> {
    let input = &args.input;
    let name = input.display().to_string();
    let bad = |reason: String| anyhow::anyhow!("{name} is not a valid ratectl recording: {reason}");
    let bytes = std::fs::read(input).with_context(|| format!("cannot read recording {name}"))?;
    if !bytes.starts_with(mcap::MAGIC) {
        bail!("{name} is neither a recording (no MCAP magic at the start) nor a .csv file");
    }
    let wr = |e: mcap::McapError| anyhow::Error::new(e).context(format!("writing {}", output.display()));
    let file = std::fs::File::create(output).with_context(|| format!("cannot create {}", output.display()))?;
    // As the recorder writes its files: zstd chunks, the ros2 profile.
    let mut writer = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .profile("ros2")
        .library(concat!("ratectl apply ", env!("CARGO_PKG_VERSION")))
        .create(std::io::BufWriter::new(file))
        .map_err(wr)?;
    let mut last_time_ns = 0;
    let records = mcap::read::ChunkFlattener::new(&bytes).map_err(|e| bad(e.to_string()))?;
    for record in records {
        match record.map_err(|e| bad(format!("corrupt or truncated ({e})")))? {
            mcap::records::Record::Metadata(md) => writer.write_metadata(&md).map_err(wr)?,
            mcap::records::Record::Attachment { header, data, .. } => {
                let renamed = RAW_ATTACHMENTS.iter().find(|(from, _)| *from == header.name);
                last_time_ns = last_time_ns.max(header.log_time);
                writer
                    .attach(&mcap::Attachment {
                        log_time: header.log_time,
                        create_time: header.create_time,
                        name: renamed.map_or(header.name, |(_, to)| to.to_string()),
                        media_type: header.media_type,
                        data,
                    })
                    .map_err(wr)?
            }
            _ => {}
        }
    }
    writer
        .write_metadata(&mcap::records::Metadata {
            name: "ratectl.apply".into(),
            metadata: BTreeMap::from([
                ("source".to_string(), name.clone()),
                ("calibration".to_string(), args.calibration.display().to_string()),
                (
                    "imu".to_string(),
                    "/imu holds the compensated samples (thesis eq. 5.17, 5.18)".to_string(),
                ),
            ]),
        })
        .map_err(wr)?;
    writer
        .attach(&mcap::Attachment {
            log_time: last_time_ns,
            create_time: last_time_ns,
            name: "applied_calibration.json".into(),
            media_type: "application/json".into(),
            data: cal.json()?.into(),
        })
        .map_err(wr)?;
    let mut n = 0;
    // The IMU temperatures of /imu/status by sample counter (its sequence): a sample has the temperature of the
    // latest status at or before it. Only a thermal calibration needs them.
    let mut statuses: Vec<(u32, f64)> = Vec::new();
    if matches!(cal, Applied::Thermal { .. }) {
        for msg in mcap::MessageStream::new(&bytes).map_err(|e| bad(e.to_string()))? {
            let msg = msg.map_err(|e| bad(format!("corrupt or truncated ({e})")))?;
            if msg.channel.topic == IMU_STATUS_TOPIC {
                let v: serde_json::Value = serde_json::from_slice(&msg.data)
                    .map_err(|e| bad(format!("/imu/status message {} is not JSON ({e})", msg.sequence)))?;
                if let Some(t) = v["temperature_c"].as_f64() {
                    statuses.push((msg.sequence, t));
                }
            }
        }
        statuses.sort_by_key(|s| s.0);
    }
    for msg in mcap::MessageStream::new(&bytes).map_err(|e| bad(e.to_string()))? {
        let msg = msg.map_err(|e| bad(format!("corrupt or truncated ({e})")))?;
        if msg.channel.topic != IMU_TOPIC {
            writer.write(&msg).map_err(wr)?;
            continue;
        }
        let k = statuses.partition_point(|s| s.0 <= msg.sequence);
        let temp_c = k.checked_sub(1).map(|i| statuses[i].1);
        let m = cal.model(temp_c, msg.sequence)?;
        let mut imu: ros2::Imu = cdr::deserialize(&msg.data)
            .map_err(|e| bad(format!("/imu message {} is not a CDR Imu ({e})", msg.sequence)))?;
        let gyro: [f64; 3] = (&imu.angular_velocity).into();
        let accel: [f64; 3] = (&imu.linear_acceleration).into();
        let (w, f) = compensate(&m, gyro.map(f64::to_degrees), accel.map(|a| a / STANDARD_GRAVITY_MPS2));
        imu.angular_velocity = w.map(f64::to_radians).into();
        imu.linear_acceleration = f.map(|g| g * STANDARD_GRAVITY_MPS2).into();
        let data = cdr::serialize::<_, _, cdr::CdrLe>(&imu, cdr::Infinite)
            .with_context(|| format!("CDR encoding of /imu message {}", msg.sequence))?;
        writer
            .write(&mcap::Message {
                data: Cow::Owned(data),
                ..msg
            })
            .map_err(wr)?;
        n += 1;
    }
    if n == 0 {
        bail!("{name} has no /imu samples to compensate");
    }
    writer.finish().map_err(wr)?;
    writer
        .into_inner()
        .flush()
        .with_context(|| format!("writing {}", output.display()))?;
    Ok(n)
}
