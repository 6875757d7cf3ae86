//! The recorder thread: owns the MCAP writer so that file I/O never blocks the async tasks.
//!
//! Everything reaches it through one channel; the IMU task sends every sample straight here, so the
//! recording holds the whole stream, transitions included, not only the dwells. A 9-axis sample's
//! magnetometer goes to `/imu/mag` beside its `/imu` message (`Recorder::write_imu` writes both).
//!
//! **The bound.** The IMU links cannot wait for the disk (a live unit's kernel buffer overflows), so sending
//! never blocks; instead the samples waiting for the recorder are counted, and once [`BACKLOG_SAMPLES`]
//! wait (a disk that stalls: full, a slow share, an fsync storm), or once a write has failed, the IMU
//! sends are refused with a message that says so. The IMU task then stops the run the way a lost link
//! does: the table brought to rest, the recording closed with what it holds. Memory stays bounded, and no
//! sample is dropped silently: everything before the refusal is in the queue, and reaches the file if the
//! disk comes back.

use crate::live::LiveView;
use anyhow::{anyhow, Context as _, Result};
use ratectl_drivers::bridge::ImuSample;
use ratectl_drivers::table::AxisState;
use ratectl_procedures::estimate::fit::{fit, FitOptions, FitResult, StepData};
use ratectl_procedures::estimate::verify::{verify, Verification};
use ratectl_procedures::model::Calibration;
use ratectl_procedures::model::ErrorModel;
use ratectl_procedures::procedure::StepKind;
use ratectl_recordings::{Fsync, ProcedureEvent, Recorder, RunMeta, StepResult};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{mpsc, Arc, OnceLock};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// The longest a recorded message waits in memory: every interval the current chunk is closed and written
/// out, so a controller killed outright loses at most this much of its recording (`ratectl recover`).
pub const FLUSH_INTERVAL: Duration = Duration::from_secs(1);

/// The most samples (and CAN frames) that may wait for the recorder: about 64 MiB of samples, 8.7 minutes
/// of one IMU at 1 kHz, a minute of a fixture of eight. Beyond it the disk has stopped keeping up.
pub const BACKLOG_SAMPLES: usize = 1 << 19;

/// How long [`RecorderThread::finish`] waits on a recorder that makes no progress before it gives up on it.
pub const STALL_TIMEOUT: Duration = Duration::from_secs(15);

/// How long the end of a recording waits for the live view's viewers to be sent what is queued for them.
const LIVE_DRAIN: Duration = Duration::from_secs(2);

/// How a recording is written.
#[derive(Clone, Default)]
pub struct RecordOptions {
    pub fsync: Fsync,
    /// Fault injection (`--sim-disk-stall-s`): the recorder stops writing this long after it started, as on
    /// a disk that stalls, and never resumes.
    pub stall_after: Option<Duration>,
    /// The live view (`--foxglove`), shown every message once it is in the file.
    pub live: Option<Arc<LiveView>>,
}

enum Msg {
    Imu(Vec<ImuSample>),
    /// A fixture unit's samples, for `/imu/<name>`.
    UnitImu(String, Vec<ImuSample>),
    /// Raw CAN frames, and the IMU counter of the last sample they carried.
    CanFrames(u64, Vec<ratectl_drivers::can::Frame>),
    Table(u64, [AxisState; 3]),
    Event(u64, ProcedureEvent),
    /// A step's result, at a time, or (`None`) at the latest time written: the residuals of a fit.
    Step(Option<u64>, StepResult),
    /// The fitted calibration, at the latest time written.
    Calibration(serde_json::Value),
    Json(String, serde_json::Value),
    /// Close the current chunk and flush the file, then say so (and how it went).
    Flush(mpsc::Sender<Result<(), String>>),
}

impl Msg {
    /// What the message counts against [`BACKLOG_SAMPLES`].
    fn weight(&self) -> usize {
        match self {
            Msg::Imu(v) | Msg::UnitImu(_, v) => v.len(),
            Msg::CanFrames(_, f) => f.len(),
            _ => 1,
        }
    }
}

/// What the recorder thread and its handles share.
#[derive(Default)]
struct Shared {
    /// Samples (and frames, and other messages, one each) sent and not yet written.
    backlog: AtomicUsize,
    /// Messages written: moves while the recorder makes progress.
    written: AtomicU64,
    /// The first write error, in words.
    failed: OnceLock<String>,
}

/// A cheap, clonable handle; sending never blocks.
#[derive(Clone)]
pub struct RecorderHandle {
    tx: mpsc::Sender<Msg>,
    shared: Arc<Shared>,
}

pub struct RecorderThread {
    handle: RecorderHandle,
    join: JoinHandle<Result<()>>,
    path: PathBuf,
    live: Option<Arc<LiveView>>,
}

impl RecorderThread {
    pub fn start(path: &Path, meta: RunMeta, opts: RecordOptions) -> Result<RecorderThread> {
        let mut rec = Recorder::create(path, meta)
            .with_context(|| format!("cannot create recording {}", path.display()))?
            .with_fsync(opts.fsync);
        if let Some(live) = &opts.live {
            rec = rec.with_tap(Box::new(live.tap()));
        }
        let (tx, rx) = mpsc::channel::<Msg>();
        let shared = Arc::new(Shared::default());
        let stall_at = opts.stall_after.map(|d| Instant::now() + d);
        let thread_shared = shared.clone();
        let join = std::thread::Builder::new()
            .name("recorder".into())
            .spawn(move || -> Result<()> {
                let shared = thread_shared;
                // Keep draining after a write error so that senders never see a closed channel mid-run;
                // the first error refuses IMU sends from now on, and is reported when the recording is
                // finished.
                let note = |e: ratectl_recordings::Error| {
                    let _ = shared.failed.set(ratectl_drivers::chain(&e));
                };
                let mut next_flush = Instant::now() + FLUSH_INTERVAL;
                loop {
                    if stall_at.is_some_and(|at| Instant::now() >= at) {
                        tracing::warn!("--sim-disk-stall-s: the recorder stops writing, as on a stalled disk");
                        loop {
                            std::thread::park();
                        }
                    }
                    let wait = next_flush.saturating_duration_since(Instant::now());
                    let msg = rx.recv_timeout(wait);
                    let weight = msg.as_ref().map_or(0, Msg::weight);
                    let r = match msg {
                        Ok(Msg::Imu(v)) => v.iter().try_for_each(|s| rec.write_imu(s)),
                        Ok(Msg::UnitImu(unit, v)) => v.iter().try_for_each(|s| rec.write_unit_imu(&unit, s)),
                        Ok(Msg::CanFrames(counter, f)) => rec.write_can_frames(rec.imu_time_ns(counter), &f),
                        Ok(Msg::Table(t, st)) => rec.write_table_state(t, &st),
                        Ok(Msg::Event(t, e)) => rec.write_event(t, &e),
                        Ok(Msg::Step(t, r)) => rec.write_step_result(t.unwrap_or(rec.latest_time_ns()), &r),
                        Ok(Msg::Calibration(v)) => rec.write_calibration(rec.latest_time_ns(), &v),
                        Ok(Msg::Json(name, v)) => rec.attach_json(&name, &v),
                        Ok(Msg::Flush(done)) => {
                            let r = rec.flush();
                            let _ = done.send(r.as_ref().map(|_| ()).map_err(|e| ratectl_drivers::chain(e)));
                            r
                        }
                        Err(mpsc::RecvTimeoutError::Timeout) => {
                            next_flush = Instant::now() + FLUSH_INTERVAL;
                            rec.flush()
                        }
                        Err(mpsc::RecvTimeoutError::Disconnected) => break,
                    };
                    shared.backlog.fetch_sub(weight, Ordering::Relaxed);
                    shared.written.fetch_add(1, Ordering::Relaxed);
                    if Instant::now() >= next_flush {
                        next_flush = Instant::now() + FLUSH_INTERVAL;
                        if let Err(e) = rec.flush() {
                            note(e);
                        }
                    }
                    if let Err(e) = r {
                        note(e);
                    }
                }
                let fin = rec.finish().map_err(|e| anyhow!(e));
                match shared.failed.get() {
                    Some(e) => Err(anyhow!("{e}")),
                    None => fin,
                }
            })?;
        Ok(RecorderThread {
            handle: RecorderHandle { tx, shared },
            join,
            path: path.to_path_buf(),
            live: opts.live,
        })
    }

    pub fn handle(&self) -> RecorderHandle {
        self.handle.clone()
    }

    /// Closes the channel (every handle must be dropped too) and waits for the file to be finished and
    /// durable. A recorder that makes no progress for [`STALL_TIMEOUT`] is given up on (its thread is left
    /// behind, blocked in the disk): the error says so, and what the file holds is what it flushed before.
    pub fn finish(mut self) -> Result<PathBuf> {
        let live = self.live.take();
        let r = self.finish_file();
        if let Some(l) = live {
            l.drain(LIVE_DRAIN);
            tracing::info!("{}", l.summary());
        }
        r
    }

    fn finish_file(self) -> Result<PathBuf> {
        let shared = self.handle.shared.clone();
        drop(self.handle);
        let mut seen = (shared.written.load(Ordering::Relaxed), Instant::now());
        while !self.join.is_finished() {
            std::thread::sleep(Duration::from_millis(20));
            let written = shared.written.load(Ordering::Relaxed);
            if written != seen.0 {
                seen = (written, Instant::now());
            } else if seen.1.elapsed() >= STALL_TIMEOUT {
                return Err(anyhow!(
                    "the recorder wrote nothing for {} s with {} samples still to write: the disk has stalled; \
                     {} holds what was flushed before (`ratectl recover` copies it out)",
                    STALL_TIMEOUT.as_secs(),
                    shared.backlog.load(Ordering::Relaxed),
                    self.path.display()
                ));
            }
        }
        self.join
            .join()
            .map_err(|_| anyhow!("the recorder thread panicked"))?
            .with_context(|| format!("recording {}", self.path.display()))?;
        Ok(self.path)
    }
}

impl RecorderHandle {
    /// Waits until everything sent so far is in the file, readable by
    /// [`ratectl_recordings::read_unfinished`]. Blocks the calling thread (the recorder has its own).
    pub fn flush(&self) -> Result<()> {
        let (tx, rx) = mpsc::channel();
        if !self.send(Msg::Flush(tx)) {
            return Err(anyhow!("the recorder has stopped"));
        }
        match rx.recv() {
            Ok(r) => r.map_err(|e| anyhow!("cannot flush the recording: {e}")),
            Err(_) => Err(anyhow!("the recorder has stopped")),
        }
    }

    /// Queues a message; false once the recorder thread has ended (which `finish` reports).
    fn send(&self, m: Msg) -> bool {
        self.shared.backlog.fetch_add(m.weight(), Ordering::Relaxed);
        self.tx.send(m).is_ok()
    }

    /// Queues IMU-rate data, unless the recorder has failed or fallen [`BACKLOG_SAMPLES`] behind: then
    /// nothing is queued and the error says why, for the caller to stop the run.
    fn send_bounded(&self, m: Msg) -> Result<(), String> {
        if let Some(e) = self.shared.failed.get() {
            return Err(format!("the recording failed: {e}"));
        }
        let backlog = self.shared.backlog.load(Ordering::Relaxed);
        if backlog + m.weight() > BACKLOG_SAMPLES {
            return Err(format!(
                "the recorder is {backlog} samples behind (its bound is {BACKLOG_SAMPLES}): the disk is not \
                 keeping up with the recording"
            ));
        }
        let _ = self.send(m);
        Ok(())
    }

    pub fn imu(&self, v: Vec<ImuSample>) -> Result<(), String> {
        self.send_bounded(Msg::Imu(v))
    }
    pub fn unit_imu(&self, unit: &str, v: Vec<ImuSample>) -> Result<(), String> {
        self.send_bounded(Msg::UnitImu(unit.to_string(), v))
    }
    pub fn can_frames(&self, counter: u64, frames: Vec<ratectl_drivers::can::Frame>) -> Result<(), String> {
        self.send_bounded(Msg::CanFrames(counter, frames))
    }
    pub fn table_state(&self, time_ns: u64, st: [AxisState; 3]) {
        let _ = self.send(Msg::Table(time_ns, st));
    }
    pub fn event(&self, time_ns: u64, e: ProcedureEvent) {
        let _ = self.send(Msg::Event(time_ns, e));
    }
    /// A step just measured, on `/procedure/steps` (`unit` for a fixture's units).
    pub fn step_result(&self, time_ns: u64, data: &StepData, unit: Option<&str>) {
        let _ = self.send(Msg::Step(Some(time_ns), step_result(data, unit, None)));
    }
    pub fn attach_json(&self, name: &str, v: serde_json::Value) {
        let _ = self.send(Msg::Json(name.to_string(), v));
    }

    fn attach_value(&self, name: &str, v: serde_json::Result<serde_json::Value>) {
        match v {
            Ok(v) => self.attach_json(name, v),
            Err(e) => tracing::warn!("cannot attach {name}: {e}"),
        }
    }

    /// A fit just made (of fixture unit `unit`): every step again on `/procedure/steps` with its residual, and
    /// the calibration on `/calibration` (with `unit` for a fixture's).
    pub fn fitted(&self, steps: &[StepData], unit: Option<&str>, r: &FitResult) {
        for d in steps {
            let _ = self.send(Msg::Step(None, step_result(d, unit, Some(&r.model))));
        }
        match serde_json::to_value(r.calibration()) {
            Ok(mut v) => {
                if let (Some(u), Some(doc)) = (unit, v.as_object_mut()) {
                    doc.insert("unit".into(), u.into());
                }
                let _ = self.send(Msg::Calibration(v));
            }
            Err(e) => tracing::warn!("cannot write /calibration: {e}"),
        }
    }

    /// On the simulator: attaches its truth as `truth.json`, for comparison offline.
    pub fn attach_truth(&self, truth: Option<&Calibration>) {
        if let Some(t) = truth {
            self.attach_value("truth.json", serde_json::to_value(t));
        }
    }

    /// Fits the steps, verifies the fit on them, and attaches `calibration.json` (σ included),
    /// `verification.json` and `fit.json` (estimator, terms, diagnostics): the results of a run, kept with
    /// its data.
    pub fn fit_and_attach(
        &self,
        steps: &[StepData],
        opts: &FitOptions,
    ) -> ratectl_procedures::Result<(FitResult, Verification)> {
        let r = fit(steps, opts)?;
        let ver = verify(steps, &r.model);
        self.fitted(steps, None, &r);
        self.attach_value("calibration.json", serde_json::to_value(r.calibration()));
        self.attach_value("verification.json", serde_json::to_value(ver));
        self.attach_json("fit.json", crate::output::report::fit_json(&r));
        Ok((r, ver))
    }
}

/// A step's `/procedure/steps` message: its means against its references, and with a model its residuals
/// (compensated − reference, as report.rs's residual figures plot them).
pub fn step_result(d: &StepData, unit: Option<&str>, model: Option<&ErrorModel>) -> StepResult {
    let (w, f) = (d.mean_gyro_dps(), d.mean_accel_g());
    let mg = |v: nalgebra::Vector3<f64>| (v * 1e3).into();
    let residual = model.map(|m| {
        let fc = m.compensate_accel_g(&f);
        let wc = m.compensate_gyro_dps(&w, &fc);
        (mg(fc - d.specific_force_g), (wc - d.angular_rate_dps).into())
    });
    StepResult {
        step: d.index,
        unit: unit.map(str::to_string),
        kind: match d.kind {
            StepKind::Static => "static",
            StepKind::Rate => "rate",
        }
        .to_string(),
        sample: d.first_sample,
        samples: d.samples(),
        specific_force_g: d.specific_force_g.into(),
        angular_rate_dps: d.angular_rate_dps.into(),
        mean_accel_g: f.into(),
        mean_gyro_dps: w.into(),
        error_accel_mg: mg(f - d.specific_force_g),
        error_gyro_dps: (w - d.angular_rate_dps).into(),
        residual_accel_mg: residual.map(|r| r.0),
        residual_gyro_dps: residual.map(|r| r.1),
    }
}
