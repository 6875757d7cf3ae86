//! MCAP recordings of a ratectl run: one file per run, readable by Foxglove and by the official `mcap`
//! readers (with `mcap-ros2-support` for the IMU channel).
//!
//! # Layout
//!
//! | record | name / topic | encoding | schema | content |
//! | --- | --- | --- | --- | --- |
//! | Metadata | `ratectl.run` | | | `procedure`, `sample_rate_hz`, and the run's extra keys |
//! | Channel | `/imu` | `cdr` | `sensor_msgs/msg/Imu` (`ros2msg`) | every raw IMU sample |
//! | Channel | `/table/state` | `json` | `ratectl.TableState` (`jsonschema`) | polled table state |
//! | Channel | `/procedure/events` | `json` | `ratectl.ProcedureEvent` (`jsonschema`) | sequencer events |
//! | Channel | `/imu/status` | `json` | `ratectl.ImuStatus` (`jsonschema`) | temperature and DIAG_STAT, on change and at least once a second |
//! | Channel | `/imu/mag` | `cdr` | `sensor_msgs/msg/MagneticField` (`ros2msg`) | the magnetometer of every 9-axis sample (only in recordings of a 9-axis IMU) |
//! | Channel | `/procedure/steps` | `json` | `ratectl.StepResult` (`jsonschema`) | each step's means against its reference inputs as it ends; every step again, with its residual, once fitted |
//! | Channel | `/calibration` | `json` | `ratectl.Calibration` (`jsonschema`) | the fitted calibration, when it is made |
//! | Channel | `/can/frames` | `cdr` | `ratectl_msgs/msg/CanFrame` (`ros2msg`) | the raw frames of an IMU on CAN (only in recordings of one) |
//! | Attachment | e.g. `calibration.json` | | | results, media type `application/json` |
//! | Metadata | any | | | further string maps from [`Recorder::write_metadata`] |
//!
//! Time: every message's `log_time` and `publish_time` is on the IMU timeline, the unwrapped sample
//! counter divided by the sample rate, in nanoseconds. An `/imu` message's `header.stamp` is the same
//! time, its MCAP `sequence` the low 32 bits of the counter; [`read`] recovers the full counter from the
//! two. The `/imu` payload is raw and uncalibrated: `angular_velocity` in rad/s, `linear_acceleration`
//! in m/s² (1 g = 9.80665 m/s²), `orientation` all zero with `orientation_covariance[0] = -1`
//! (orientation unknown, REP 145), other covariances zero, `frame_id` `imu`. An `/imu/mag` message has
//! the same `header.stamp`, `sequence`, times and `frame_id` as the `/imu` message of its sample: the raw
//! field in tesla (1 µT = 1e-6 T), `magnetic_field_covariance` all zero (unknown, as the message defines).
//!
//! A [`Tap`] given to [`Recorder::with_tap`] sees every channel and every message as written: the live view
//! (`--foxglove`) serves the recording's own bytes.
//!
//! Chunks are zstd-compressed. A [`Recorder`] dropped without [`Recorder::finish`] still writes the
//! summary and footer, so a run cut short by Ctrl-C leaves a readable file.

// Library code reports bad input as an error, never by panicking; tests may unwrap.
#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used))]

pub mod ros2;
pub mod schemas;
mod tap;

pub use tap::{ChannelInfo, Tap};

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use mcap::records::{MessageHeader, Metadata, Record};
use ratectl_drivers::bridge::ImuSample;
use ratectl_drivers::table::{AxisState, AXIS_NAMES};
use serde::{Deserialize, Serialize};

pub const IMU_TOPIC: &str = "/imu";
pub const TABLE_STATE_TOPIC: &str = "/table/state";
pub const EVENTS_TOPIC: &str = "/procedure/events";
pub const IMU_STATUS_TOPIC: &str = "/imu/status";
/// The raw frames of an IMU on CAN, beside their decoding on `/imu`.
pub const CAN_FRAMES_TOPIC: &str = "/can/frames";
/// The magnetometer of a 9-axis IMU, one message per sample beside its `/imu` message.
pub const MAG_TOPIC: &str = "/imu/mag";
/// Each step's result as it ends (means against reference inputs), and again with its residual once fitted.
pub const STEPS_TOPIC: &str = "/procedure/steps";
/// The fitted calibration, when it is made (the same document as the `calibration.json` attachment).
pub const CALIBRATION_TOPIC: &str = "/calibration";
pub const RUN_METADATA_NAME: &str = "ratectl.run";
pub const IMU_FRAME_ID: &str = "imu";
/// Standard gravity, used to turn g into m/s².
pub use ratectl_drivers::imu::STANDARD_GRAVITY_MPS2;

/// Errors of writing or reading a recording; each names the file, and the I/O or MCAP error is the source.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("cannot create recording {}", path.display())]
    Create {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot read recording {}", path.display())]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("writing recording {}", path.display())]
    Write {
        path: PathBuf,
        #[source]
        source: mcap::McapError,
    },
    /// `fsync` of the file or its directory failed: what was written may not survive a power cut.
    #[error("cannot make recording {} durable (fsync)", path.display())]
    Sync {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The file is not MCAP, is corrupt, or lacks what a ratectl recording must have.
    #[error("{} is not a valid ratectl recording: {reason}", path.display())]
    Format { path: PathBuf, reason: String },
    /// The file has no MCAP footer: a run cut short, whose complete chunks [`recover`] copies out.
    #[error(
        "{} is not a valid ratectl recording: truncated: the file does not end with the MCAP footer magic (a run \
         cut short? `ratectl recover` copies out everything it had recorded)",
        path.display()
    )]
    Truncated { path: PathBuf },
    /// A value that cannot be recorded (bad sample rate, time out of range, colliding metadata key).
    #[error("recording {}: {reason}", path.display())]
    Invalid { path: PathBuf, reason: String },
}

pub type Result<T> = std::result::Result<T, Error>;

/// What a run was: stored as the `ratectl.run` metadata record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunMeta {
    pub procedure: String,
    pub sample_rate_hz: f64,
    pub extra: BTreeMap<String, String>,
}

/// What a `/procedure/events` message reports. The JSON Schema embedded in every recording lists exactly
/// these ([`EventKind::ALL`], as the schema's `event` enum), so that a recording conforms to its own schema.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EventKind {
    /// The run begins; the message is the procedure's name.
    RunStart,
    /// A step begins: its table command is sent; the message is the step's label.
    StepStart,
    /// The table is at the step's target and its settling time has passed.
    Settled,
    /// The first sample of a step's dwell (its `sample`); again after a gap restarted the dwell.
    DwellStart,
    /// The last sample of a complete dwell.
    DwellEnd,
    /// The dwell was interrupted (a gap in the IMU stream, the table off target) and is measured again at
    /// once; the message says why.
    StepFlagged,
    /// A fixture's lead unit was lost in the step: another unit leads and the step runs again.
    StepRestart,
    /// After the run, a step that the fit or the health monitor flagged is measured again; the message
    /// says why.
    StepRemeasure,
    /// The health monitor raised an alarm in a dwell, at the sample of detection (its `sample`).
    HealthAlarm,
    /// A fixture unit's IMU stream was lost: the unit is given up and the run goes on with the others.
    UnitFailed,
    /// A fixture follower unit's dwell of the step, at its first sample; the message names the unit.
    UnitDwell,
    /// The temperature chamber's polled state, recorded every few polls; the message describes it.
    ChamberStatus,
    /// A step's chamber command was sent: the message gives the set point and ramp rate.
    ChamberSetPoint,
    /// A thermal soak begins, the table held still at the step's position.
    SoakStart,
    /// The IMU temperature is stable: the soak is done; the message gives the temperature and time.
    SoakEnd,
    /// The operator paused the run; it holds before the next step.
    Paused,
    /// The operator resumed the paused run.
    Resumed,
    /// The run's procedure is complete.
    RunEnd,
    /// The run stopped on an error or a cancellation; the message is the cause.
    Aborted,
    /// A table with fewer axes: the table is at rest with its servo off and the operator is asked to
    /// re-mount the IMU for the step; the message is the instruction.
    OperatorStep,
    /// The operator's re-mount was checked against gravity and accepted; the message says what the IMU saw.
    Remounted,
    /// The operator's re-mount was refused (the IMU is not as the step needs); the message says why, and the
    /// operator is asked again. Nothing of that mount is in any dwell.
    RemountRefused,
}

impl EventKind {
    /// Every kind, in the order of the embedded schema's list.
    pub const ALL: [EventKind; 22] = [
        EventKind::RunStart,
        EventKind::StepStart,
        EventKind::Settled,
        EventKind::DwellStart,
        EventKind::DwellEnd,
        EventKind::StepFlagged,
        EventKind::StepRestart,
        EventKind::StepRemeasure,
        EventKind::HealthAlarm,
        EventKind::UnitFailed,
        EventKind::UnitDwell,
        EventKind::ChamberStatus,
        EventKind::ChamberSetPoint,
        EventKind::SoakStart,
        EventKind::SoakEnd,
        EventKind::Paused,
        EventKind::Resumed,
        EventKind::RunEnd,
        EventKind::Aborted,
        EventKind::OperatorStep,
        EventKind::Remounted,
        EventKind::RemountRefused,
    ];

    /// The name as recorded (serde's spelling).
    pub fn as_str(self) -> &'static str {
        match self {
            EventKind::RunStart => "run_start",
            EventKind::StepStart => "step_start",
            EventKind::Settled => "settled",
            EventKind::DwellStart => "dwell_start",
            EventKind::DwellEnd => "dwell_end",
            EventKind::StepFlagged => "step_flagged",
            EventKind::StepRestart => "step_restart",
            EventKind::StepRemeasure => "step_remeasure",
            EventKind::HealthAlarm => "health_alarm",
            EventKind::UnitFailed => "unit_failed",
            EventKind::UnitDwell => "unit_dwell",
            EventKind::ChamberStatus => "chamber_status",
            EventKind::ChamberSetPoint => "chamber_set_point",
            EventKind::SoakStart => "soak_start",
            EventKind::SoakEnd => "soak_end",
            EventKind::Paused => "paused",
            EventKind::Resumed => "resumed",
            EventKind::RunEnd => "run_end",
            EventKind::Aborted => "aborted",
            EventKind::OperatorStep => "operator_step",
            EventKind::Remounted => "remounted",
            EventKind::RemountRefused => "remount_refused",
        }
    }
}

impl std::fmt::Display for EventKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// So that a reader can write `e.event == "dwell_end"`.
impl PartialEq<&str> for EventKind {
    fn eq(&self, other: &&str) -> bool {
        self.as_str() == *other
    }
}

/// One sequencer event on `/procedure/events`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProcedureEvent {
    pub event: EventKind,
    pub step: u32,
    /// `static` or `rate`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kind: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub specific_force_g: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub angular_rate_dps: Option<[f64; 3]>,
    /// Unwrapped IMU sample counter at the event.
    pub sample: u64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub message: Option<String>,
}

/// One step's result on `/procedure/steps`: the dwell's means against the step's reference inputs. A step's
/// last message is the one to read: once the calibration is fitted every step is written again with its
/// residual.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepResult {
    pub step: u32,
    /// The fixture unit; absent for a single IMU.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub unit: Option<String>,
    /// `static` or `rate`.
    pub kind: String,
    /// Unwrapped IMU sample counter of the dwell's first sample.
    pub sample: u64,
    /// Samples in the dwell.
    pub samples: u64,
    pub specific_force_g: [f64; 3],
    pub angular_rate_dps: [f64; 3],
    pub mean_accel_g: [f64; 3],
    pub mean_gyro_dps: [f64; 3],
    /// The raw mean less the reference.
    pub error_accel_mg: [f64; 3],
    pub error_gyro_dps: [f64; 3],
    /// The compensated mean less the reference, once a calibration is fitted.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub residual_accel_mg: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub residual_gyro_dps: Option<[f64; 3]>,
}

#[derive(Serialize)]
struct TableStateJson<'a> {
    axes: Vec<AxisJson<'a>>,
}

#[derive(Serialize)]
struct AxisJson<'a> {
    axis: u8,
    name: &'a str,
    position_deg: f64,
    rate_dps: f64,
    acceleration_dps2: f64,
    mode: String,
    interlock: String,
}

/// When a [`Recorder`] asks the operating system to put what it wrote on the disk (`fsync`). Whatever the
/// policy, every flush hands the data to the operating system, so a killed process loses nothing flushed;
/// the policy is about a power cut or a kernel crash.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Fsync {
    /// At every flush (a chunk closed, at least once a second while recording) and at the end: a power cut
    /// loses at most the last flush interval.
    #[default]
    Flush,
    /// At the end only: a finished recording is durable, one cut short may lose anything the operating
    /// system had not yet written back (often 30 s).
    Finish,
    /// Never: the operating system writes back when it will.
    Never,
}

/// `fsync` of the directory holding `path`, so that a new file's name is as durable as its data.
fn sync_parent_dir(path: &Path) -> Result<()> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(|source| Error::Sync {
            path: path.to_path_buf(),
            source,
        })
}

/// Writes one run to one MCAP file.
pub struct Recorder {
    path: PathBuf,
    writer: Option<mcap::Writer<BufWriter<File>>>,
    /// The same open file, for `fsync` (the MCAP writer does not lend its file out).
    sync_file: File,
    fsync: Fsync,
    sample_rate_hz: f64,
    /// The IMU streams: index 0 is `/imu` (with `/imu/status`, `/imu/mag`); a fixture's units follow, each on
    /// `/imu/<name>` (with `/imu/<name>/status`, `/imu/<name>/mag`), added with the unit's first sample.
    streams: Vec<ImuStream>,
    table_channel: u16,
    events_channel: u16,
    steps_channel: u16,
    calibration_channel: u16,
    /// Every channel added so far, for a [`Tap`] installed later.
    channels: Vec<ChannelInfo>,
    /// Sees every channel and message as it is written (the live view).
    tap: Option<Box<dyn Tap>>,
    /// Latest message time, used as the log time of attachments.
    last_time_ns: u64,
    /// `/can/frames`, added with the first raw frame so recordings of other links do not have it.
    can_channel: Option<u16>,
    can_sequence: u32,
}

/// One IMU's channels.
struct ImuStream {
    /// The unit's name; empty for `/imu`.
    unit: String,
    imu_channel: u16,
    status_channel: u16,
    /// The last status written: (counter, temperature, diag).
    last_status: Option<(u64, f64, u16)>,
    /// The magnetometer channel, added with the first sample that has a magnetometer.
    mag_channel: Option<u16>,
}

impl ImuStream {
    fn topic(&self, suffix: &str) -> String {
        match (self.unit.is_empty(), suffix.is_empty()) {
            (true, true) => IMU_TOPIC.to_string(),
            (true, false) => format!("{IMU_TOPIC}/{suffix}"),
            (false, true) => unit_topic(&self.unit),
            (false, false) => format!("{}/{suffix}", unit_topic(&self.unit)),
        }
    }
}

/// The topic of a fixture unit's IMU stream: `/imu/<name>`.
pub fn unit_topic(unit: &str) -> String {
    format!("{IMU_TOPIC}/{unit}")
}

/// Whether `name` can name a unit's channel: letters, digits, `-` and `_`, and not a sub-topic of `/imu`.
pub fn valid_unit_name(name: &str) -> bool {
    !name.is_empty()
        && name.len() <= 64
        && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
        && !matches!(name, "status" | "mag")
}

/// `/imu/status`: what `sensor_msgs/msg/Imu` has no field for. It holds from `sample` on.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ImuStatus {
    pub sample: u64,
    pub temperature_c: f64,
    pub diag: u16,
}

impl std::fmt::Debug for Recorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recorder")
            .field("path", &self.path)
            .field("sample_rate_hz", &self.sample_rate_hz)
            .field("finished", &self.writer.is_none())
            .finish_non_exhaustive()
    }
}

impl Recorder {
    /// Creates (or truncates) `path` and writes the run metadata and the channel definitions.
    pub fn create(path: &Path, meta: RunMeta) -> Result<Recorder> {
        let invalid = |reason: String| Error::Invalid {
            path: path.to_path_buf(),
            reason,
        };
        if !(meta.sample_rate_hz.is_finite() && meta.sample_rate_hz > 0.0) {
            return Err(invalid(format!(
                "sample_rate_hz must be positive, got {}",
                meta.sample_rate_hz
            )));
        }
        for key in ["procedure", "sample_rate_hz"] {
            if meta.extra.contains_key(key) {
                return Err(invalid(format!(
                    "extra metadata key `{key}` collides with a RunMeta field"
                )));
            }
        }
        let wr = |source| Error::Write {
            path: path.to_path_buf(),
            source,
        };
        let mut writer = create_writer(path)?;
        let sync_file = File::options().write(true).open(path).map_err(|source| Error::Create {
            path: path.to_path_buf(),
            source,
        })?;

        let mut run = meta.extra.clone();
        run.insert("procedure".into(), meta.procedure.clone());
        run.insert("sample_rate_hz".into(), meta.sample_rate_hz.to_string());
        writer
            .write_metadata(&Metadata {
                name: RUN_METADATA_NAME.into(),
                metadata: run,
            })
            .map_err(wr)?;

        let mut rec = Recorder {
            path: path.to_path_buf(),
            writer: Some(writer),
            sync_file,
            fsync: Fsync::default(),
            sample_rate_hz: meta.sample_rate_hz,
            streams: Vec::new(),
            table_channel: 0,
            events_channel: 0,
            steps_channel: 0,
            calibration_channel: 0,
            channels: Vec::new(),
            tap: None,
            last_time_ns: 0,
            can_channel: None,
            can_sequence: 0,
        };
        let imu_channel = rec.add_ros2_channel(ros2::IMU_SCHEMA_NAME, ros2::IMU_SCHEMA, IMU_TOPIC)?;
        rec.table_channel = rec.add_json_channel(
            schemas::TABLE_STATE_SCHEMA_NAME,
            schemas::TABLE_STATE_SCHEMA,
            TABLE_STATE_TOPIC,
        )?;
        rec.events_channel = rec.add_json_channel(
            schemas::PROCEDURE_EVENT_SCHEMA_NAME,
            schemas::PROCEDURE_EVENT_SCHEMA,
            EVENTS_TOPIC,
        )?;
        let status_channel = rec.add_json_channel(
            schemas::IMU_STATUS_SCHEMA_NAME,
            schemas::IMU_STATUS_SCHEMA,
            IMU_STATUS_TOPIC,
        )?;
        rec.steps_channel = rec.add_json_channel(
            schemas::STEP_RESULT_SCHEMA_NAME,
            schemas::STEP_RESULT_SCHEMA,
            STEPS_TOPIC,
        )?;
        rec.calibration_channel = rec.add_json_channel(
            schemas::CALIBRATION_SCHEMA_NAME,
            schemas::CALIBRATION_SCHEMA,
            CALIBRATION_TOPIC,
        )?;
        rec.streams.push(ImuStream {
            unit: String::new(),
            imu_channel,
            status_channel,
            last_status: None,
            mag_channel: None,
        });
        Ok(rec)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// When the recording is made durable; [`Fsync::Flush`] unless set.
    pub fn with_fsync(mut self, fsync: Fsync) -> Recorder {
        self.fsync = fsync;
        self
    }

    fn sync(&self) -> Result<()> {
        self.sync_file.sync_data().map_err(|source| Error::Sync {
            path: self.path.clone(),
            source,
        })
    }

    /// The latest log time written, in ns: the time of what belongs to no sample (attachments, the fit).
    pub fn latest_time_ns(&self) -> u64 {
        self.last_time_ns
    }

    /// IMU time of a sample counter, in ns.
    pub fn imu_time_ns(&self, counter: u64) -> u64 {
        counter_to_ns(counter, self.sample_rate_hz)
    }

    fn writer(&mut self) -> Result<&mut mcap::Writer<BufWriter<File>>> {
        self.writer.as_mut().ok_or_else(|| Error::Invalid {
            path: self.path.clone(),
            reason: "recorder already finished".into(),
        })
    }

    fn wr(&self) -> impl FnOnce(mcap::McapError) -> Error + '_ {
        |source| Error::Write {
            path: self.path.clone(),
            source,
        }
    }

    fn write_message(&mut self, channel_id: u16, sequence: u32, time_ns: u64, data: &[u8]) -> Result<()> {
        self.last_time_ns = self.last_time_ns.max(time_ns);
        let header = MessageHeader {
            channel_id,
            sequence,
            log_time: time_ns,
            publish_time: time_ns,
        };
        let result = self.writer()?.write_to_known_channel(&header, data);
        result.map_err(self.wr())?;
        if let Some(t) = self.tap.as_mut() {
            t.message(channel_id, time_ns, data);
        }
        Ok(())
    }

    /// Writes one raw sample to `/imu` as `sensor_msgs/msg/Imu`, and its magnetometer, if it has one, to
    /// `/imu/mag` as `sensor_msgs/msg/MagneticField`.
    pub fn write_imu(&mut self, s: &ImuSample) -> Result<()> {
        self.write_stream_imu(0, s)
    }

    /// Writes one raw sample of the fixture unit `unit` to `/imu/<unit>` as [`Recorder::write_imu`] does to
    /// `/imu` (status and magnetometer beside it); the unit's channels are added with its first sample.
    pub fn write_unit_imu(&mut self, unit: &str, s: &ImuSample) -> Result<()> {
        let k = match self.streams.iter().position(|st| st.unit == unit) {
            Some(k) => k,
            None => self.add_unit(unit)?,
        };
        self.write_stream_imu(k, s)
    }

    fn add_unit(&mut self, unit: &str) -> Result<usize> {
        if !valid_unit_name(unit) {
            return Err(Error::Invalid {
                path: self.path.clone(),
                reason: format!("`{unit}` cannot name a unit's channel (letters, digits, - and _; not status or mag)"),
            });
        }
        let topic = unit_topic(unit);
        let imu_channel = self.add_ros2_channel(ros2::IMU_SCHEMA_NAME, ros2::IMU_SCHEMA, &topic)?;
        let status_channel = self.add_json_channel(
            schemas::IMU_STATUS_SCHEMA_NAME,
            schemas::IMU_STATUS_SCHEMA,
            &format!("{topic}/status"),
        )?;
        self.streams.push(ImuStream {
            unit: unit.to_string(),
            imu_channel,
            status_channel,
            last_status: None,
            mag_channel: None,
        });
        Ok(self.streams.len() - 1)
    }

    fn write_stream_imu(&mut self, k: usize, s: &ImuSample) -> Result<()> {
        let time_ns = self.imu_time_ns(s.counter);
        let sec = i32::try_from(time_ns / 1_000_000_000).map_err(|_| Error::Invalid {
            path: self.path.clone(),
            reason: format!("IMU time of counter {} does not fit a ROS 2 stamp", s.counter),
        })?;
        let header = ros2::Header {
            stamp: ros2::Time {
                sec,
                nanosec: (time_ns % 1_000_000_000) as u32,
            },
            frame_id: IMU_FRAME_ID.into(),
        };
        if let Some(mag_ut) = s.mag_ut {
            self.write_mag(k, s.counter, time_ns, header.clone(), mag_ut)?;
        }
        let msg = ros2::Imu {
            header,
            orientation: ros2::Quaternion {
                x: 0.0,
                y: 0.0,
                z: 0.0,
                w: 0.0,
            },
            orientation_covariance: {
                let mut c = [0.0; 9];
                c[0] = -1.0;
                c
            },
            angular_velocity: s.gyro_dps.map(f64::to_radians).into(),
            angular_velocity_covariance: [0.0; 9],
            linear_acceleration: s.accel_g.map(|g| g * STANDARD_GRAVITY_MPS2).into(),
            linear_acceleration_covariance: [0.0; 9],
        };
        let data = cdr::serialize::<_, _, cdr::CdrLe>(&msg, cdr::Infinite).map_err(|e| Error::Invalid {
            path: self.path.clone(),
            reason: format!("CDR encoding of an IMU sample failed: {e}"),
        })?;
        // The MCAP sequence is 32 bits; the reader restores the high bits from the stamp.
        self.write_message(self.streams[k].imu_channel, s.counter as u32, time_ns, &data)?;
        self.write_status_if_due(k, s, time_ns)
    }

    /// Adds a CDR channel of a ros2msg schema.
    fn add_ros2_channel(&mut self, schema_name: &str, schema: &'static str, topic: &str) -> Result<u16> {
        self.add_channel(schema_name, "ros2msg", schema, topic, "cdr")
    }

    /// Adds a JSON channel of a JSON Schema.
    fn add_json_channel(&mut self, schema_name: &str, schema: &'static str, topic: &str) -> Result<u16> {
        self.add_channel(schema_name, "jsonschema", schema, topic, "json")
    }

    /// The one place a channel is added: to the file, and to the tap.
    fn add_channel(
        &mut self,
        schema_name: &str,
        schema_encoding: &'static str,
        schema: &'static str,
        topic: &str,
        encoding: &'static str,
    ) -> Result<u16> {
        let path = self.path.clone();
        let wr = |source| Error::Write {
            path: path.clone(),
            source,
        };
        let w = self.writer()?;
        let schema_id = w
            .add_schema(schema_name, schema_encoding, schema.as_bytes())
            .map_err(wr)?;
        let id = w
            .add_channel(schema_id, topic, encoding, &BTreeMap::new())
            .map_err(wr)?;
        let info = ChannelInfo {
            id,
            topic: topic.to_string(),
            encoding,
            schema_name: schema_name.to_string(),
            schema_encoding,
            schema,
        };
        if let Some(t) = self.tap.as_mut() {
            t.channel(&info);
        }
        self.channels.push(info);
        Ok(id)
    }

    /// Hands every channel, and every message from now on, to `tap` as well as to the file: the live view
    /// shows the recording's own bytes. The tap must not block (the recorder thread calls it).
    pub fn with_tap(mut self, mut tap: Box<dyn Tap>) -> Recorder {
        for c in &self.channels {
            tap.channel(c);
        }
        self.tap = Some(tap);
        self
    }

    /// `/imu/mag` (of stream `k`): one sample's field, µT in, tesla out. The channel is added with the first one.
    fn write_mag(
        &mut self,
        k: usize,
        counter: u64,
        time_ns: u64,
        header: ros2::Header,
        mag_ut: [f64; 3],
    ) -> Result<()> {
        let channel = match self.streams[k].mag_channel {
            Some(c) => c,
            None => {
                let topic = self.streams[k].topic("mag");
                let c = self.add_ros2_channel(ros2::MAGNETIC_FIELD_SCHEMA_NAME, ros2::MAGNETIC_FIELD_SCHEMA, &topic)?;
                *self.streams[k].mag_channel.insert(c)
            }
        };
        let msg = ros2::MagneticField {
            header,
            magnetic_field: mag_ut.map(|b| b * 1e-6).into(),
            magnetic_field_covariance: [0.0; 9],
        };
        let data = cdr::serialize::<_, _, cdr::CdrLe>(&msg, cdr::Infinite).map_err(|e| Error::Invalid {
            path: self.path.clone(),
            reason: format!("CDR encoding of a magnetometer sample failed: {e}"),
        })?;
        self.write_message(channel, counter as u32, time_ns, &data)
    }

    /// Writes `/imu/status` when the temperature or DIAG_STAT changed, and at least once a second, so
    /// that every sample's values can be read back.
    fn write_status_if_due(&mut self, k: usize, s: &ImuSample, time_ns: u64) -> Result<()> {
        let due = match self.streams[k].last_status {
            None => true,
            Some((c, t, d)) => {
                t != s.temp_c || d != s.diag || s.counter < c || (s.counter - c) as f64 >= self.sample_rate_hz
            }
        };
        if !due {
            return Ok(());
        }
        self.streams[k].last_status = Some((s.counter, s.temp_c, s.diag));
        let status = ImuStatus {
            sample: s.counter,
            temperature_c: s.temp_c,
            diag: s.diag,
        };
        let data = self.to_json("IMU status", &status)?;
        self.write_message(self.streams[k].status_channel, s.counter as u32, time_ns, &data)
    }

    /// Writes raw CAN frames to `/can/frames` as `ratectl_msgs/msg/CanFrame`, all stamped `time_ns` (the
    /// IMU time of the samples they carried).
    pub fn write_can_frames(&mut self, time_ns: u64, frames: &[ratectl_drivers::can::Frame]) -> Result<()> {
        let channel = match self.can_channel {
            Some(c) => c,
            None => {
                let c = self.add_ros2_channel(ros2::CAN_FRAME_SCHEMA_NAME, ros2::CAN_FRAME_SCHEMA, CAN_FRAMES_TOPIC)?;
                *self.can_channel.insert(c)
            }
        };
        let stamp = ros2::Time {
            sec: i32::try_from(time_ns / 1_000_000_000).unwrap_or(i32::MAX),
            nanosec: (time_ns % 1_000_000_000) as u32,
        };
        for f in frames {
            let msg = ros2::CanFrame {
                header: ros2::Header {
                    stamp: stamp.clone(),
                    frame_id: IMU_FRAME_ID.into(),
                },
                id: f.id().raw(),
                is_extended: f.id().is_extended(),
                is_fd: f.is_fd(),
                data: f.data().to_vec(),
            };
            let data = cdr::serialize::<_, _, cdr::CdrLe>(&msg, cdr::Infinite).map_err(|e| Error::Invalid {
                path: self.path.clone(),
                reason: format!("CDR encoding of a CAN frame failed: {e}"),
            })?;
            let seq = self.can_sequence;
            self.can_sequence = seq.wrapping_add(1);
            self.write_message(channel, seq, time_ns, &data)?;
        }
        Ok(())
    }

    /// Writes the state of the three axes to `/table/state`.
    pub fn write_table_state(&mut self, time_ns: u64, axes: &[AxisState; 3]) -> Result<()> {
        let json = TableStateJson {
            axes: axes
                .iter()
                .zip(AXIS_NAMES)
                .enumerate()
                .map(|(i, (a, name))| AxisJson {
                    axis: i as u8 + 1,
                    name,
                    position_deg: a.position_deg,
                    rate_dps: a.rate_dps,
                    acceleration_dps2: a.accel_dps2,
                    mode: a.mode.to_string(),
                    interlock: a.interlock.to_string(),
                })
                .collect(),
        };
        let data = self.to_json("table state", &json)?;
        self.write_message(self.table_channel, 0, time_ns, &data)
    }

    /// Writes one sequencer event to `/procedure/events`.
    pub fn write_event(&mut self, time_ns: u64, e: &ProcedureEvent) -> Result<()> {
        let data = self.to_json("procedure event", e)?;
        self.write_message(self.events_channel, 0, time_ns, &data)
    }

    /// Writes one step's result to `/procedure/steps`.
    pub fn write_step_result(&mut self, time_ns: u64, r: &StepResult) -> Result<()> {
        let data = self.to_json("step result", r)?;
        self.write_message(self.steps_channel, r.step, time_ns, &data)
    }

    /// Writes the fitted calibration to `/calibration` (as in `calibration.json`).
    pub fn write_calibration(&mut self, time_ns: u64, calibration: &serde_json::Value) -> Result<()> {
        let data = self.to_json("calibration", calibration)?;
        self.write_message(self.calibration_channel, 0, time_ns, &data)
    }

    /// Attaches a JSON document (e.g. `calibration.json`), media type `application/json`.
    pub fn attach_json(&mut self, name: &str, json: &serde_json::Value) -> Result<()> {
        let data = serde_json::to_vec_pretty(json).map_err(|e| Error::Invalid {
            path: self.path.clone(),
            reason: format!("attachment {name}: {e}"),
        })?;
        let time = self.last_time_ns;
        let attachment = mcap::Attachment {
            log_time: time,
            create_time: time,
            name: name.to_string(),
            media_type: "application/json".into(),
            data: data.into(),
        };
        let result = self.writer()?.attach(&attachment);
        result.map_err(self.wr())
    }

    /// Writes a further Metadata record.
    pub fn write_metadata(&mut self, name: &str, metadata: BTreeMap<String, String>) -> Result<()> {
        let record = Metadata {
            name: name.to_string(),
            metadata,
        };
        let result = self.writer()?.write_metadata(&record);
        result.map_err(self.wr())
    }

    /// Closes the current chunk and hands everything to the operating system: what is written survives the
    /// process being killed ([`recover`] reads it back), and with [`Fsync::Flush`] a power cut too.
    pub fn flush(&mut self) -> Result<()> {
        let result = self.writer()?.flush();
        result.map_err(self.wr())?;
        if self.fsync == Fsync::Flush {
            self.sync()?;
        }
        Ok(())
    }

    /// Writes the summary and footer, flushes the file and (unless [`Fsync::Never`]) makes it and its
    /// directory entry durable: a caller may refer to the file once this returns.
    pub fn finish(mut self) -> Result<()> {
        self.finish_inner()
    }

    fn finish_inner(&mut self) -> Result<()> {
        let Some(writer) = self.writer.take() else {
            return Ok(());
        };
        finish_writer(writer, &self.path, self.fsync != Fsync::Never)
    }

    fn to_json<T: Serialize>(&self, what: &str, v: &T) -> Result<Vec<u8>> {
        serde_json::to_vec(v).map_err(|e| Error::Invalid {
            path: self.path.clone(),
            reason: format!("{what}: {e}"),
        })
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        if self.writer.is_some() {
            tracing::warn!(path = %self.path.display(), "recorder dropped without finish; finishing now");
            if let Err(e) = self.finish_inner() {
                tracing::error!(error = %e, "could not finish recording");
            }
        }
    }
}

/// IMU time in ns; exact integer arithmetic when the rate is a whole number of hertz.
fn counter_to_ns(counter: u64, sample_rate_hz: f64) -> u64 {
    if sample_rate_hz.fract() == 0.0 && sample_rate_hz <= u64::MAX as f64 {
        let rate = sample_rate_hz as u128;
        ((u128::from(counter) * 1_000_000_000 + rate / 2) / rate) as u64
    } else {
        (counter as f64 * 1e9 / sample_rate_hz).round() as u64
    }
}

/// Everything in a recording, decoded.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Recording {
    /// The IMU sample rate, from the `ratectl.run` metadata.
    pub sample_rate_hz: f64,
    /// Metadata records by name, `ratectl.run` among them.
    pub meta: BTreeMap<String, BTreeMap<String, String>>,
    /// `/imu` samples in file order, back in deg/s and g; `mag_ut` from the `/imu/mag` message of the
    /// same sample, in µT (`None` when there is none).
    pub imu: Vec<ImuSample>,
    /// `/table/state` messages: (log time ns, JSON).
    pub table_states: Vec<(u64, serde_json::Value)>,
    /// `/procedure/events` messages: (log time ns, event).
    pub events: Vec<(u64, ProcedureEvent)>,
    /// JSON attachments by name.
    pub attachments: BTreeMap<String, serde_json::Value>,
    /// `/can/frames`: the raw frames of an IMU on CAN, in file order.
    pub can_frames: Vec<ratectl_drivers::can::Frame>,
    /// A fixture's units by name: each `/imu/<name>` stream as `imu` is for `/imu` (status and magnetometer
    /// joined).
    pub units: BTreeMap<String, Vec<ImuSample>>,
}

/// Reads a whole recording.
pub fn read(path: &Path) -> Result<Recording> {
    read_from(path, true)
}

/// Reads a recording that is still being written: everything in the chunks its recorder has flushed, with
/// no summary or footer yet. The run reads its own dwells back this way before it closes the recording.
pub fn read_unfinished(path: &Path) -> Result<Recording> {
    read_from(path, false)
}

fn read_from(path: &Path, whole: bool) -> Result<Recording> {
    let format = |reason: String| Error::Format {
        path: path.to_path_buf(),
        reason,
    };
    let bytes = std::fs::read(path).map_err(|source| Error::Read {
        path: path.to_path_buf(),
        source,
    })?;
    if !bytes.starts_with(mcap::MAGIC) {
        return Err(format("not an MCAP file (no MCAP magic at the start)".into()));
    }
    if whole && (!bytes.ends_with(mcap::MAGIC) || bytes.len() < 2 * mcap::MAGIC.len()) {
        return Err(Error::Truncated {
            path: path.to_path_buf(),
        });
    }
    let options = if whole {
        Default::default()
    } else {
        mcap::read::Options::IgnoreEndMagic.into()
    };

    let mut out = Recording::default();
    let mut topics: BTreeMap<u16, String> = BTreeMap::new();
    // (sequence, stamp ns, message) for /imu, decoded once the sample rate is known.
    let mut imu_raw: Vec<(u32, ros2::Imu)> = Vec::new();
    let mut statuses: Vec<ImuStatus> = Vec::new();
    // (sequence, message) for /imu/mag, joined to the samples by counter.
    let mut mag_raw: Vec<(u32, ros2::MagneticField)> = Vec::new();
    // The same for each fixture unit's `/imu/<name>` streams, by name.
    let mut units: BTreeMap<String, UnitRaw> = BTreeMap::new();
    let records = mcap::read::ChunkFlattener::new_with_options(&bytes, options).map_err(|e| format(e.to_string()))?;
    for record in records {
        let record = record.map_err(|e| format(format!("corrupt or truncated ({e})")))?;
        match record {
            Record::Channel(c) => {
                topics.insert(c.id, c.topic);
            }
            Record::Message { header, data } => {
                let topic = topics.get(&header.channel_id).map(String::as_str).unwrap_or("");
                match topic {
                    IMU_TOPIC => {
                        let msg: ros2::Imu = cdr::deserialize(&data)
                            .map_err(|e| format(format!("/imu message {} is not a CDR Imu ({e})", header.sequence)))?;
                        imu_raw.push((header.sequence, msg));
                    }
                    MAG_TOPIC => {
                        let msg: ros2::MagneticField = cdr::deserialize(&data).map_err(|e| {
                            format(format!(
                                "/imu/mag message {} is not a CDR MagneticField ({e})",
                                header.sequence
                            ))
                        })?;
                        mag_raw.push((header.sequence, msg));
                    }
                    TABLE_STATE_TOPIC => {
                        let v = serde_json::from_slice(&data)
                            .map_err(|e| format(format!("/table/state message is not JSON ({e})")))?;
                        out.table_states.push((header.log_time, v));
                    }
                    IMU_STATUS_TOPIC => {
                        let st = serde_json::from_slice(&data)
                            .map_err(|e| format(format!("/imu/status message is not an ImuStatus ({e})")))?;
                        statuses.push(st);
                    }
                    EVENTS_TOPIC => {
                        let e = serde_json::from_slice(&data)
                            .map_err(|e| format(format!("/procedure/events message is not a ProcedureEvent ({e})")))?;
                        out.events.push((header.log_time, e));
                    }
                    CAN_FRAMES_TOPIC => {
                        let bad = |what: String| format(format!("/can/frames message {}: {what}", header.sequence));
                        let m: ros2::CanFrame =
                            cdr::deserialize(&data).map_err(|e| bad(format!("not a CDR CanFrame ({e})")))?;
                        let id = if m.is_extended {
                            ratectl_drivers::can::CanId::extended(m.id)
                        } else {
                            u16::try_from(m.id)
                                .map_err(|_| ratectl_drivers::Error::InvalidArgument(format!("id {:#x}", m.id)))
                                .and_then(ratectl_drivers::can::CanId::standard)
                        }
                        .map_err(|e| bad(e.to_string()))?;
                        let f = if m.is_fd {
                            ratectl_drivers::can::Frame::new_fd(id, &m.data)
                        } else {
                            ratectl_drivers::can::Frame::new(id, &m.data)
                        }
                        .map_err(|e| bad(e.to_string()))?;
                        out.can_frames.push(f);
                    }
                    t => {
                        let Some((unit, sub)) = unit_of_topic(t) else { continue };
                        let u = units.entry(unit.to_string()).or_default();
                        let bad = |what: &str, e: String| {
                            format(format!("{t} message {}: not {what} ({e})", header.sequence))
                        };
                        match sub {
                            "" => u.imu.push((
                                header.sequence,
                                cdr::deserialize(&data).map_err(|e| bad("a CDR Imu", e.to_string()))?,
                            )),
                            "status" => u
                                .statuses
                                .push(serde_json::from_slice(&data).map_err(|e| bad("an ImuStatus", e.to_string()))?),
                            _ => u.mag.push((
                                header.sequence,
                                cdr::deserialize(&data).map_err(|e| bad("a CDR MagneticField", e.to_string()))?,
                            )),
                        }
                    }
                }
            }
            Record::Metadata(m) => {
                out.meta.insert(m.name, m.metadata);
            }
            Record::Attachment { header, data, .. } if header.media_type == "application/json" => {
                let v = serde_json::from_slice(&data)
                    .map_err(|e| format(format!("attachment {} is not JSON ({e})", header.name)))?;
                out.attachments.insert(header.name, v);
            }
            _ => {}
        }
    }
    if !topics.values().any(|t| t == IMU_TOPIC) {
        return Err(format("no /imu channel".into()));
    }
    let rate = out
        .meta
        .get(RUN_METADATA_NAME)
        .and_then(|m| m.get("sample_rate_hz"))
        .ok_or_else(|| format("no ratectl.run metadata with sample_rate_hz".into()))?;
    let rate: f64 = rate
        .parse()
        .ok()
        .filter(|r: &f64| r.is_finite() && *r > 0.0)
        .ok_or_else(|| format(format!("ratectl.run sample_rate_hz `{rate}` is not a positive number")))?;
    out.sample_rate_hz = rate;
    out.imu = imu_raw.into_iter().map(|(seq, m)| imu_sample(seq, &m, rate)).collect();
    apply_statuses(&mut out.imu, statuses);
    apply_mag(&mut out.imu, mag_raw, rate);
    for (name, u) in units {
        let mut imu: Vec<ImuSample> = u.imu.into_iter().map(|(seq, m)| imu_sample(seq, &m, rate)).collect();
        apply_statuses(&mut imu, u.statuses);
        apply_mag(&mut imu, u.mag, rate);
        out.units.insert(name, imu);
    }
    Ok(out)
}

/// A unit's raw messages while reading.
#[derive(Default)]
struct UnitRaw {
    imu: Vec<(u32, ros2::Imu)>,
    statuses: Vec<ImuStatus>,
    mag: Vec<(u32, ros2::MagneticField)>,
}

/// `/imu/<name>` → (name, ""), `/imu/<name>/status` → (name, "status"), `/imu/<name>/mag` → (name, "mag").
fn unit_of_topic(topic: &str) -> Option<(&str, &str)> {
    let rest = topic.strip_prefix("/imu/")?;
    let (name, sub) = rest.split_once('/').unwrap_or((rest, ""));
    (valid_unit_name(name) && matches!(sub, "" | "status" | "mag")).then_some((name, sub))
}

/// Gives every sample the field of the `/imu/mag` message with its counter (sequence and stamp, as for
/// `/imu`); a message without its `/imu` sample has nothing to join and is left out.
fn apply_mag(imu: &mut [ImuSample], mag: Vec<(u32, ros2::MagneticField)>, sample_rate_hz: f64) {
    if mag.is_empty() {
        return;
    }
    let by_counter: std::collections::HashMap<u64, [f64; 3]> = mag
        .iter()
        .map(|(seq, m)| {
            let t: [f64; 3] = (&m.magnetic_field).into();
            (counter_of(*seq, &m.header.stamp, sample_rate_hz), t.map(|b| b * 1e6))
        })
        .collect();
    for s in imu.iter_mut() {
        s.mag_ut = by_counter.get(&s.counter).copied();
    }
}

/// Gives every sample the temperature and DIAG_STAT of the latest status at or before it.
fn apply_statuses(imu: &mut [ImuSample], mut statuses: Vec<ImuStatus>) {
    statuses.sort_by_key(|s| s.sample);
    let mut next = statuses.iter().peekable();
    let mut current: Option<&ImuStatus> = None;
    for s in imu.iter_mut() {
        while let Some(st) = next.next_if(|st| st.sample <= s.counter) {
            current = Some(st);
        }
        if let Some(st) = current {
            s.temp_c = st.temperature_c;
            s.diag = st.diag;
        }
    }
}

/// The unwrapped sample counter of a message from its MCAP sequence and header stamp.
fn counter_of(sequence: u32, stamp: &ros2::Time, sample_rate_hz: f64) -> u64 {
    let stamp_s = f64::from(stamp.sec) + f64::from(stamp.nanosec) * 1e-9;
    // The stamp gives the counter to well within 2^31; the sequence gives its exact low 32 bits.
    let approx = stamp_s * sample_rate_hz;
    let wraps = ((approx - f64::from(sequence)) / 4_294_967_296.0).round().max(0.0) as u64;
    (wraps << 32) | u64::from(sequence)
}

fn imu_sample(sequence: u32, m: &ros2::Imu, sample_rate_hz: f64) -> ImuSample {
    let counter = counter_of(sequence, &m.header.stamp, sample_rate_hz);
    let gyro: [f64; 3] = (&m.angular_velocity).into();
    let accel: [f64; 3] = (&m.linear_acceleration).into();
    ImuSample {
        counter,
        gyro_dps: gyro.map(f64::to_degrees),
        accel_g: accel.map(|a| a / STANDARD_GRAVITY_MPS2),
        // The ROS Imu message has no temperature or status: they are not recorded.
        temp_c: 0.0,
        diag: 0,
        mag_ut: None,
    }
}

/// Uncompressed bytes per chunk. The writer keeps every chunk's index (some 650 bytes) for the summary until
/// the file is finished: the one part of a run's memory that grows with its length. An 8-unit fixture at
/// time scale 20 writes 56 MB/s, and the default 1 MiB chunks would add 8 MB an hour of table time; chunks
/// of 4 MiB take a quarter of that, for 3 MiB more of buffer. (The recorder's flush every second closes a
/// chunk too, so at real time a chunk a second is the floor: 56 MB a day.)
const CHUNK_BYTES: u64 = 4 << 20;

/// A new MCAP file at `path`: zstd chunks, the ros2 profile.
fn create_writer(path: &Path) -> Result<mcap::Writer<BufWriter<File>>> {
    let file = File::create(path).map_err(|source| Error::Create {
        path: path.to_path_buf(),
        source,
    })?;
    mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .chunk_size(Some(CHUNK_BYTES))
        .profile("ros2")
        .library(concat!("ratectl-recordings ", env!("CARGO_PKG_VERSION")))
        .create(BufWriter::new(file))
        .map_err(|source| Error::Write {
            path: path.to_path_buf(),
            source,
        })
}

/// Copies the records of the MCAP file `bytes` (named `src` in errors) into `writer`: every metadata record,
/// attachment and message. Strict, it fails on the first damaged record; lenient, it stops there and says
/// what it found, keeping everything before: the complete chunks of a file cut short.
fn copy_records<W: Write + std::io::Seek>(
    bytes: &[u8],
    src: &Path,
    writer: &mut mcap::Writer<W>,
    dst: &Path,
    lenient: bool,
) -> Result<Recovered> {
    let format = |reason: String| Error::Format {
        path: src.to_path_buf(),
        reason,
    };
    let wr = |source| Error::Write {
        path: dst.to_path_buf(),
        source,
    };
    let options = if lenient {
        mcap::read::Options::IgnoreEndMagic | mcap::read::Options::ValidateChunkCrcs
    } else {
        mcap::read::Options::ValidateChunkCrcs.into()
    };
    let mut out = Recovered::default();
    let damaged = |e: mcap::McapError, out: &mut Recovered| -> Result<()> {
        if !lenient {
            return Err(format(format!("corrupt or truncated ({e})")));
        }
        out.damage.get_or_insert_with(|| e.to_string());
        Ok(())
    };
    for record in mcap::read::ChunkFlattener::new_with_options(bytes, options).map_err(|e| format(e.to_string()))? {
        match record {
            Ok(Record::Metadata(m)) => {
                writer.write_metadata(&m).map_err(wr)?;
                out.metadata += 1;
            }
            Ok(Record::Attachment { header, data, .. }) => {
                writer
                    .attach(&mcap::Attachment {
                        log_time: header.log_time,
                        create_time: header.create_time,
                        name: header.name,
                        media_type: header.media_type,
                        data,
                    })
                    .map_err(wr)?;
                out.attachments += 1;
            }
            Ok(_) => {}
            Err(e) => {
                damaged(e, &mut out)?;
                break;
            }
        }
    }
    for m in mcap::MessageStream::new_with_options(bytes, options).map_err(|e| format(e.to_string()))? {
        match m {
            Ok(m) => {
                writer.write(&m).map_err(wr)?;
                out.messages += 1;
            }
            Err(e) => {
                damaged(e, &mut out)?;
                break;
            }
        }
    }
    Ok(out)
}

/// What [`recover`] kept of a recording.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Recovered {
    pub messages: u64,
    pub metadata: u64,
    pub attachments: u64,
    /// Where the readable part ended and why; `None` when the file was whole.
    pub damage: Option<String>,
    /// The damaged file's size, and the bytes at its end that are not whole records (0 when it was whole):
    /// what was lost. A chunk that is whole but fails its CRC is counted as kept here, and said in `damage`.
    pub file_bytes: u64,
    pub lost_bytes: u64,
}

/// Writes to `dst` a well-formed copy of the recording `src` with everything readable in it: a run killed
/// mid-way (no summary, no footer, perhaps a half-written chunk at the end) keeps every chunk the recorder
/// had flushed, which it does at a bounded interval. The copy opens in every MCAP reader.
pub fn recover(src: &Path, dst: &Path) -> Result<Recovered> {
    let bytes = std::fs::read(src).map_err(|source| Error::Read {
        path: src.to_path_buf(),
        source,
    })?;
    if !bytes.starts_with(mcap::MAGIC) {
        return Err(Error::Format {
            path: src.to_path_buf(),
            reason: "not an MCAP file (no MCAP magic at the start): nothing to recover".into(),
        });
    }
    if src
        .canonicalize()
        .ok()
        .is_some_and(|a| dst.canonicalize().ok() == Some(a))
    {
        return Err(Error::Invalid {
            path: dst.to_path_buf(),
            reason: "the recovered copy must not overwrite the damaged file".into(),
        });
    }
    let mut writer = create_writer(dst)?;
    let mut out = copy_records(&bytes, src, &mut writer, dst, true)?;
    finish_writer(writer, dst, true)?;
    out.file_bytes = bytes.len() as u64;
    let end = whole_records_end(&bytes);
    let footer_magic = bytes.len() as u64 == end + mcap::MAGIC.len() as u64 && bytes.ends_with(mcap::MAGIC);
    out.lost_bytes = if footer_magic { 0 } else { bytes.len() as u64 - end };
    if !footer_magic && out.damage.is_none() {
        out.damage = Some(if out.lost_bytes > 0 {
            format!("a record cut short at byte {end}")
        } else {
            "it ends after a whole record, with no summary or footer: the recording was never finished".into()
        });
    }
    Ok(out)
}

/// Where the file's last whole top-level record ends: the MCAP magic, then records of an opcode byte, a
/// u64 LE length and that many bytes (the MCAP specification's record framing). What follows is a record
/// cut short: the bytes a killed or stalled recorder never finished writing.
fn whole_records_end(bytes: &[u8]) -> u64 {
    let mut at = mcap::MAGIC.len();
    while let Some(len) = bytes
        .get(at + 1..at + 9)
        .and_then(|b| <[u8; 8]>::try_from(b).ok())
        .map(u64::from_le_bytes)
    {
        match (at as u64 + 9).checked_add(len) {
            Some(end) if end <= bytes.len() as u64 => at = end as usize,
            _ => break,
        }
    }
    at as u64
}

/// Writes the summary and footer, flushes the file and, when `durable`, makes it and its directory entry
/// durable (`fsync`), so that a caller may refer to the file once this returns.
fn finish_writer(mut writer: mcap::Writer<BufWriter<File>>, dst: &Path, durable: bool) -> Result<()> {
    let wr = |source| Error::Write {
        path: dst.to_path_buf(),
        source,
    };
    writer.finish().map_err(wr)?;
    let file = writer
        .into_inner()
        .into_inner()
        .map_err(|e| wr(e.into_error().into()))?;
    if durable {
        file.sync_all().map_err(|source| Error::Sync {
            path: dst.to_path_buf(),
            source,
        })?;
        sync_parent_dir(dst)?;
    }
    Ok(())
}

/// Copies the recording `src` to `dst` (every message, metadata record and attachment) and adds `rows` as
/// JSON messages on a new channel `topic`, each logged at its IMU sample counter's time: derived data (a
/// Kalman estimate, say) kept with the data it came from, without touching the original.
pub fn copy_with_json_channel(
    src: &Path,
    dst: &Path,
    topic: &str,
    schema_name: &str,
    sample_rate_hz: f64,
    rows: impl IntoIterator<Item = (u64, serde_json::Value)>,
) -> Result<()> {
    let bytes = std::fs::read(src).map_err(|source| Error::Read {
        path: src.to_path_buf(),
        source,
    })?;
    let wr = |source| Error::Write {
        path: dst.to_path_buf(),
        source,
    };
    let mut writer = create_writer(dst)?;
    copy_records(&bytes, src, &mut writer, dst, false)?;
    let schema = writer
        .add_schema(schema_name, "jsonschema", br#"{"type":"object"}"#)
        .map_err(wr)?;
    let channel = writer
        .add_channel(schema, topic, "json", &BTreeMap::new())
        .map_err(wr)?;
    for (sequence, (counter, v)) in rows.into_iter().enumerate() {
        let t = counter_to_ns(counter, sample_rate_hz);
        let data = serde_json::to_vec(&v).map_err(|e| Error::Invalid {
            path: dst.to_path_buf(),
            reason: format!("{topic}: {e}"),
        })?;
        let header = MessageHeader {
            channel_id: channel,
            sequence: sequence as u32,
            log_time: t,
            publish_time: t,
        };
        writer.write_to_known_channel(&header, &data).map_err(wr)?;
    }
    finish_writer(writer, dst, true)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counter_to_ns_exact_for_integer_rates() {
        assert_eq!(counter_to_ns(0, 1000.0), 0);
        assert_eq!(counter_to_ns(1, 1000.0), 1_000_000);
        assert_eq!(counter_to_ns(3, 3.0), 1_000_000_000);
        assert_eq!(counter_to_ns(1, 3.0), 333_333_333);
        assert_eq!(counter_to_ns(2, 2.5), 800_000_000);
    }

    #[test]
    fn counter_recovered_beyond_32_bits() {
        let rate = 2000.0;
        for counter in [0u64, 1, (1 << 32) - 1, 1 << 32, (5 << 32) + 12345] {
            let ns = counter_to_ns(counter, rate);
            let m = ros2::Imu {
                header: ros2::Header {
                    stamp: ros2::Time {
                        sec: (ns / 1_000_000_000) as i32,
                        nanosec: (ns % 1_000_000_000) as u32,
                    },
                    frame_id: "imu".into(),
                },
                orientation: ros2::Quaternion {
                    x: 0.0,
                    y: 0.0,
                    z: 0.0,
                    w: 0.0,
                },
                orientation_covariance: [0.0; 9],
                angular_velocity: [0.0; 3].into(),
                angular_velocity_covariance: [0.0; 9],
                linear_acceleration: [0.0; 3].into(),
                linear_acceleration_covariance: [0.0; 9],
            };
            assert_eq!(imu_sample(counter as u32, &m, rate).counter, counter);
        }
    }
}
