//! The recorder thread: owns the MCAP writer so that file I/O never blocks the async tasks.
//!
//! Everything reaches it through one channel; the IMU task sends every sample straight here, so the
//! recording holds the whole stream, transitions included, not only the dwells. A 9-axis sample's
//! magnetometer goes to `/imu/mag` beside its `/imu` message (`Recorder::write_imu` writes both).

use anyhow::{anyhow, Context as _, Result};
use ratectl_drivers::bridge::ImuSample;
use ratectl_drivers::table::AxisState;
use ratectl_procedures::estimate::fit::{fit, FitOptions, FitResult, StepData};
use ratectl_procedures::estimate::verify::{verify, Verification};
use ratectl_procedures::model::Calibration;
use ratectl_recordings::{ProcedureEvent, Recorder, RunMeta};
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// The longest a recorded message waits in memory: every interval the current chunk is closed and written
/// out, so a controller killed outright loses at most this much of its recording (`ratectl recover`).
pub const FLUSH_INTERVAL: Duration = Duration::from_secs(1);

enum Msg {
    Imu(Vec<ImuSample>),
    /// A fixture unit's samples, for `/imu/<name>`.
    UnitImu(String, Vec<ImuSample>),
    /// Raw CAN frames, and the IMU counter of the last sample they carried.
    CanFrames(u64, Vec<ratectl_drivers::can::Frame>),
    Table(u64, [AxisState; 3]),
    Event(u64, ProcedureEvent),
    Json(String, serde_json::Value),
    /// Close the current chunk and flush the file, then say so (and how it went).
    Flush(mpsc::Sender<Result<(), String>>),
}

/// A cheap, clonable handle; sending never blocks.
#[derive(Clone)]
pub struct RecorderHandle {
    tx: mpsc::Sender<Msg>,
}

pub struct RecorderThread {
    handle: RecorderHandle,
    join: JoinHandle<Result<()>>,
    path: PathBuf,
}

impl RecorderThread {
    pub fn start(path: &Path, meta: RunMeta) -> Result<RecorderThread> {
        let mut rec =
            Recorder::create(path, meta).with_context(|| format!("cannot create recording {}", path.display()))?;
        let (tx, rx) = mpsc::channel::<Msg>();
        let join = std::thread::Builder::new()
            .name("recorder".into())
            .spawn(move || -> Result<()> {
                // Keep draining after a write error so that senders never see a closed channel mid-run;
                // the first error is reported when the recording is finished.
                let mut first_err: Option<anyhow::Error> = None;
                let mut next_flush = Instant::now() + FLUSH_INTERVAL;
                loop {
                    let wait = next_flush.saturating_duration_since(Instant::now());
                    let r = match rx.recv_timeout(wait) {
                        Ok(Msg::Imu(v)) => v.iter().try_for_each(|s| rec.write_imu(s)),
                        Ok(Msg::UnitImu(unit, v)) => v.iter().try_for_each(|s| rec.write_unit_imu(&unit, s)),
                        Ok(Msg::CanFrames(counter, f)) => rec.write_can_frames(rec.imu_time_ns(counter), &f),
                        Ok(Msg::Table(t, st)) => rec.write_table_state(t, &st),
                        Ok(Msg::Event(t, e)) => rec.write_event(t, &e),
                        Ok(Msg::Json(name, v)) => rec.attach_json(&name, &v),
                        Ok(Msg::Flush(done)) => {
                            let r = rec.flush();
                            let _ = done.send(r.as_ref().map(|_| ()).map_err(|e| e.to_string()));
                            r
                        }
                        Err(mpsc::RecvTimeoutError::Timeout) => {
                            next_flush = Instant::now() + FLUSH_INTERVAL;
                            rec.flush()
                        }
                        Err(mpsc::RecvTimeoutError::Disconnected) => break,
                    };
                    if Instant::now() >= next_flush {
                        next_flush = Instant::now() + FLUSH_INTERVAL;
                        if let (Err(e), None) = (rec.flush(), &first_err) {
                            first_err = Some(anyhow!(e));
                        }
                    }
                    if let (Err(e), None) = (r, &first_err) {
                        first_err = Some(anyhow!(e));
                    }
                }
                let fin = rec.finish().map_err(|e| anyhow!(e));
                match first_err {
                    Some(e) => Err(e),
                    None => fin,
                }
            })?;
        Ok(RecorderThread {
            handle: RecorderHandle { tx },
            join,
            path: path.to_path_buf(),
        })
    }

    pub fn handle(&self) -> RecorderHandle {
        self.handle.clone()
    }

    /// Closes the channel (every handle must be dropped too) and waits for the file to be finished.
    pub fn finish(self) -> Result<PathBuf> {
        drop(self.handle);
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
        self.tx
            .send(Msg::Flush(tx))
            .map_err(|_| anyhow!("the recorder has stopped"))?;
        match rx.recv() {
            Ok(r) => r.map_err(|e| anyhow!("cannot flush the recording: {e}")),
            Err(_) => Err(anyhow!("the recorder has stopped")),
        }
    }

    // A send fails only after the recorder thread has ended, which `finish` then reports.
    pub fn imu(&self, v: Vec<ImuSample>) {
        let _ = self.tx.send(Msg::Imu(v));
    }
    pub fn unit_imu(&self, unit: &str, v: Vec<ImuSample>) {
        let _ = self.tx.send(Msg::UnitImu(unit.to_string(), v));
    }
    pub fn can_frames(&self, counter: u64, frames: Vec<ratectl_drivers::can::Frame>) {
        let _ = self.tx.send(Msg::CanFrames(counter, frames));
    }
    pub fn table_state(&self, time_ns: u64, st: [AxisState; 3]) {
        let _ = self.tx.send(Msg::Table(time_ns, st));
    }
    pub fn event(&self, time_ns: u64, e: ProcedureEvent) {
        let _ = self.tx.send(Msg::Event(time_ns, e));
    }
    pub fn attach_json(&self, name: &str, v: serde_json::Value) {
        let _ = self.tx.send(Msg::Json(name.to_string(), v));
    }

    fn attach_value(&self, name: &str, v: serde_json::Result<serde_json::Value>) {
        match v {
            Ok(v) => self.attach_json(name, v),
            Err(e) => tracing::warn!("cannot attach {name}: {e}"),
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
        self.attach_value("calibration.json", serde_json::to_value(r.calibration()));
        self.attach_value("verification.json", serde_json::to_value(ver));
        self.attach_json("fit.json", crate::output::report::fit_json(&r));
        Ok((r, ver))
    }
}
