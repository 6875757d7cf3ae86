//! The sequencer: runs a procedure step by step on a table while the IMU stream flows.
//!
//! For each step it commands the table, waits until the table reports the target, counts the settle samples,
//! then takes the dwell samples. Settle, dwell and every timeout are counted in IMU samples, never in wall
//! time, so a run behaves the same at any simulator time scale. The IMU stream arrives on a channel from its
//! own task; the table is polled between samples; every state read and event goes to the recorder.

//!
//! The step loop and the lead's settle and dwell are here; the fixture's followers are in `units`, the
//! temperature chamber in `chamber`, the re-measure of flagged steps in `remeasure`, and what "at target"
//! means in `target`.

mod chamber;
mod remeasure;
mod remount;
mod target;
#[cfg(test)]
mod tests;
mod units;

pub use remeasure::Judge;
pub use target::at_target;
pub use units::{SeqUnit, UnitOutcome};

use target::{describe, interlock_lost, off_target};
use units::{dwell_baseline, UnitState};

use crate::config::Config;
use crate::engine::recorder::RecorderHandle;
use crate::engine::settle::{channels, Baseline, Channels, SettleDetector};
use anyhow::{anyhow, Result};
use ratectl_drivers::bridge::ImuSample;
use ratectl_drivers::chamber::Chamber;
use ratectl_drivers::table::{AxisSel, AxisState, Mode, Table};
use ratectl_procedures::estimate::dwell::DwellStats;
use ratectl_procedures::estimate::fit::StepData;
use ratectl_procedures::geometry::frames::wrap_deg;
use ratectl_procedures::monitor::health::{dwell_variation, Alarm, ChannelSpec, HealthConfig, HealthMonitor};
use ratectl_procedures::procedure::{AxisDemand, Procedure, Step, StepKind};
use ratectl_recordings::{EventKind, ProcedureEvent};
use std::collections::BTreeMap;
use std::time::Duration;
use tokio::sync::{mpsc, watch};
use tokio_util::sync::CancellationToken;

/// What the IMU tasks send: a batch of samples of unit `usize` (0 for a single IMU), or why its stream ended.
pub enum ImuMsg {
    Samples(usize, Vec<ImuSample>),
    Failed(usize, String),
    /// The recorder cannot take the samples (it has failed, or the disk has fallen behind its bound): the
    /// run stops, whichever unit it was.
    Unrecorded(String),
}

/// The phase of a step, as reported to a progress observer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StepPhase {
    /// The table was commanded and moves (or the stream has not settled yet).
    Moving,
    /// The settle samples are being counted.
    Settling,
    /// The dwell samples are being taken.
    Dwelling,
}

/// Progress of a run, for an observer (the TUI); step indices are 0-based positions in the procedure.
#[derive(Debug, Clone, PartialEq)]
pub enum SeqEvent {
    /// The table is prepared and the baseline taken; the first step follows.
    Started,
    StepStarted(usize),
    Phase(usize, StepPhase),
    /// The step's dwell is complete, with its data.
    StepDone(usize, StepData),
    /// The step is measured again, with the reason.
    Flagged(usize, String),
    /// Paused: holding before step `usize`.
    Holding(usize),
    Resumed,
    /// The IMU health monitor raised an alarm during step `usize` (what, on which channel, at which sample).
    Alarm(usize, String),
    /// Before step `usize` the operator is asked to re-mount the IMU: the instruction, and why the previous
    /// confirmation was refused when it was.
    Operator(usize, String, Option<String>),
    /// The re-mount before step `usize` was checked and accepted.
    Remounted(usize),
}

/// How often the table is polled while it moves, and while it holds (wall time: this is link traffic,
/// and it also feeds the table's watchdog).
const POLL_MOVING: Duration = Duration::from_millis(1);
const POLL_HOLDING: Duration = Duration::from_millis(20);
/// How often the chamber is polled (wall time, like the table: link traffic). A chamber alarm or a chamber
/// that does not answer stops the run within about this, plus the driver's reply timeout.
const POLL_CHAMBER: Duration = Duration::from_millis(250);
/// Every this many chamber polls, its status goes into the recording's events.
const CHAMBER_RECORD_EVERY: u32 = 20;
/// If no IMU sample arrives for this long, the stream is lost.
const IMU_STALL: Duration = Duration::from_secs(3);
/// A dwell interrupted by a gap in the sample counter is measured again, this many times at most.
const MAX_DWELL_RESTARTS: u32 = 3;

/// Why a run stopped early.
#[derive(Debug, thiserror::Error)]
pub enum Stop {
    #[error("interrupted")]
    Interrupted,
    #[error(transparent)]
    Failed(#[from] anyhow::Error),
}

impl From<ratectl_drivers::Error> for Stop {
    fn from(e: ratectl_drivers::Error) -> Self {
        Stop::Failed(anyhow!("table: {}", ratectl_drivers::chain(&e)))
    }
}

pub struct Sequencer<'a> {
    pub table: &'a mut dyn Table,
    pub imu: mpsc::UnboundedReceiver<ImuMsg>,
    pub recorder: RecorderHandle,
    pub procedure: &'a Procedure,
    pub config: &'a Config,
    pub cancel: CancellationToken,
    /// Counter of the latest IMU sample seen.
    last: u64,
    /// Sample waiting to be handled (the batch is consumed one sample at a time).
    pending: std::collections::VecDeque<ImuSample>,
    /// The steps whose dwell was measured again at once after a gap in the counter, each with why.
    flagged_steps: Vec<(u32, String)>,
    /// The stream on the previous step (or at rest before the first), for the settle detector.
    baseline: Option<Baseline>,
    /// Optional progress observer; `ratectl run` has none.
    progress: Option<mpsc::UnboundedSender<SeqEvent>>,
    /// Optional pause control: while it reads `true`, the run holds between steps.
    pause: Option<watch::Receiver<bool>>,
    /// Position of the step being run.
    current: usize,
    /// Optional judge of the run's data: the steps to measure again, each with why (see
    /// [`Sequencer::with_remeasure`]).
    judge: Option<Box<Judge>>,
    /// The steps measured again after the judge flagged them, each with why.
    remeasured: Vec<(u32, String)>,
    /// The data of the procedure's first steps, measured by an earlier part of the run (see
    /// [`Sequencer::with_done`]).
    done: Vec<StepData>,
    /// Added to the first sample of every dwell this run takes: when the stream's counters restarted since
    /// the `done` dwells (a new IMU session), this puts the new dwells beyond them, as the fit's noise model
    /// needs (see [`crate::engine::resume::PART_GAP_SAMPLES`]).
    sample_offset: u64,
    /// The IMU health monitor of the dwells (`ratectl_procedures::monitor::health`).
    health: HealthMonitor,
    /// The steps with a health alarm in their dwell, each with the first alarm: measured again at the end of
    /// the run with the steps the fit flags (see [`Sequencer::with_remeasure`]).
    health_flagged: Vec<(u32, String)>,
    /// Every health alarm of the run: (step index, alarm).
    health_alarms: Vec<(u32, Alarm)>,
    /// The temperature chamber, for a thermal procedure (see [`Sequencer::with_chamber`]).
    chamber: Option<&'a mut dyn Chamber>,
    chamber_next_poll: tokio::time::Instant,
    chamber_polls: u32,
    /// Per step index: the mean IMU temperature of its (last) dwell, °C.
    step_temp_c: BTreeMap<u32, f64>,
    /// Per step index: the mean magnetometer reading of its (last) dwell, µT, where the IMU has one.
    step_mag_ut: BTreeMap<u32, [f64; 3]>,
    /// The units of a fixture (one for a single IMU), each with its procedure.
    units: Vec<UnitState>,
    unit_procedures: Vec<&'a Procedure>,
    /// The unit whose stream paces the steps (settle, dwell count): the first unit still alive.
    lead: usize,
    /// Set when the lead failed and another took over: the step under way is run again.
    lead_changed: bool,
    /// Who re-mounts the IMU on a table with fewer axes (see `remount`).
    operator: Option<crate::engine::operator::OperatorLink>,
    /// The accelerometers' offset from their reference at rest, as last seen (the baseline, a static dwell):
    /// what the re-mount's gravity check removes, so that a large bias does not read as a tilted mount.
    accel_offset_g: Option<nalgebra::Vector3<f64>>,
    /// Re-mounts accepted so far, and per step index the count before its (last) dwell.
    remounts_done: u32,
    placements: BTreeMap<u32, u32>,
}

/// What a completed run hands back ([`Sequencer::run`]): the dwells, and what the conclusions need besides.
#[derive(Debug, Default)]
pub struct RunOutcome {
    /// The dwell data of every step in the order run (a resumed run's earlier steps first), each step's last
    /// dwell where it was measured again.
    pub steps: Vec<StepData>,
    /// The steps measured again at the end of the run after the judge or a health alarm flagged them, each
    /// with why.
    pub remeasured: Vec<(u32, String)>,
    /// Per step index: the mean IMU temperature of its (last) dwell, °C.
    pub step_temp_c: BTreeMap<u32, f64>,
    /// Per step index: the mean magnetometer reading of its (last) dwell, µT, where the IMU has one.
    pub step_mag_ut: BTreeMap<u32, [f64; 3]>,
    /// Every unit's outcome, in fixture order (one, `imu`, for a single IMU).
    pub units: Vec<UnitOutcome>,
    /// The table's time of the run in samples of the lead: from its first sample to the end of the run.
    pub span_samples: u64,
    /// A run with re-mounts: per step index, the placement of its (last) dwell: how many re-mounts had
    /// been accepted before it (what the fit's `FixtureTilt` takes, and the recording's events give again).
    pub placements: BTreeMap<u32, u32>,
}

/// Samples of the table at rest taken before the first step, as its baseline.
const BASELINE_SAMPLES: usize = 200;
/// After the table reports its target, how long to wait for the move to show in the data before assuming
/// it was too small to show, in seconds of samples.
const DEPARTURE_WAIT_S: f64 = 2.0;
/// How far the IMU data may trail the table's replies, in seconds of samples. Every sample-counted timeout
/// that starts from a table event gets this on top: over a pseudo-terminal, at a high simulator time scale
/// on a loaded machine, the stream can hold ten thousand samples and more.
const PIPELINE_ALLOWANCE_S: f64 = 60.0;
/// The least wall time a sample-counted deadline gives before it gives up. A simulator far above real time
/// that stalls for half a second (a loaded machine) runs the stream on for a minute of table time and more
/// before it reads the command that came meanwhile: counted in samples alone, such a move would be over
/// budget before it began. At real time every budget is longer than this, so it changes nothing there.
const DEADLINE_WALL_FLOOR: Duration = Duration::from_secs(10);

/// A timeout counted in samples, from a table event, that has also lasted [`DEADLINE_WALL_FLOOR`] of wall
/// time: a table that never gets there is caught by the sample count, a stalled host is not mistaken for it.
#[derive(Debug, Clone, Copy)]
struct Deadline {
    sample: u64,
    not_before: tokio::time::Instant,
}

impl Deadline {
    fn after(sample: u64) -> Self {
        Deadline {
            sample,
            not_before: tokio::time::Instant::now() + DEADLINE_WALL_FLOOR,
        }
    }

    fn passed(&self, counter: u64) -> bool {
        counter > self.sample && tokio::time::Instant::now() >= self.not_before
    }
}

fn step_channels(step: &Step) -> Channels {
    let (w, f) = (step.angular_rate_dps, step.specific_force_g);
    [w[0], w[1], w[2], f[0], f[1], f[2]]
}

enum Phase {
    Moving {
        deadline: Deadline,
        settle: Box<SettleDetector>,
        at_target_since: Option<u64>,
    },
    Settling {
        until: u64,
    },
    Dwelling {
        first: u64,
        restarts: u32,
    },
}

impl<'a> Sequencer<'a> {
    pub fn new(
        table: &'a mut dyn Table,
        imu: mpsc::UnboundedReceiver<ImuMsg>,
        recorder: RecorderHandle,
        procedure: &'a Procedure,
        config: &'a Config,
        cancel: CancellationToken,
    ) -> Self {
        Sequencer {
            table,
            imu,
            recorder,
            procedure,
            config,
            cancel,
            last: 0,
            pending: Default::default(),
            flagged_steps: Vec::new(),
            baseline: None,
            progress: None,
            pause: None,
            current: 0,
            judge: None,
            remeasured: Vec::new(),
            done: Vec::new(),
            sample_offset: 0,
            health: HealthMonitor::new(health_config()),
            health_flagged: Vec::new(),
            health_alarms: Vec::new(),
            chamber: None,
            chamber_next_poll: tokio::time::Instant::now(),
            chamber_polls: 0,
            step_temp_c: BTreeMap::new(),
            step_mag_ut: BTreeMap::new(),
            units: vec![UnitState::new("imu", config.context().mount)],
            unit_procedures: vec![procedure],
            lead: 0,
            lead_changed: false,
            operator: None,
            accel_offset_g: None,
            remounts_done: 0,
            placements: BTreeMap::new(),
        }
    }

    /// Has `operator` re-mount the IMU wherever a step's mount asks for it (a table with fewer axes).
    pub fn with_operator(mut self, operator: crate::engine::operator::OperatorLink) -> Self {
        self.operator = Some(operator);
        self
    }

    /// Runs a fixture of several units: unit `k`'s stream is `ImuMsg` unit `k`. The first unit still alive
    /// paces the steps; every other takes its own dwell of the step's length from its own stream, beginning
    /// after the lead's settle; the step ends when every unit alive has its dwell. A unit whose link fails
    /// (or that falls silent, or whose dwells keep breaking) is given up and the run goes on with the others;
    /// if it was the lead, the next takes over and the step under way is run again.
    pub fn with_units(mut self, units: Vec<SeqUnit<'a>>) -> Self {
        if let Some(first) = units.first() {
            self.procedure = first.procedure;
            self.unit_procedures = units.iter().map(|u| u.procedure).collect();
            self.units = units.iter().map(|u| UnitState::new(&u.name, u.mount)).collect();
        }
        self
    }

    /// The site and the lead unit's mounting: the frame of the reference inputs the sequencer predicts with.
    fn context(&self) -> ratectl_procedures::procedure::Context {
        ratectl_procedures::procedure::Context {
            mount: self.units[self.lead].mount,
            ..self.config.context()
        }
    }

    /// Runs with a temperature chamber: the procedure's chamber commands go to it, its soaks wait on the IMU
    /// temperature, and it is polled throughout; an alarm or a lost link stops the run like a table fault.
    pub fn with_chamber(mut self, chamber: &'a mut dyn Chamber) -> Self {
        self.chamber = Some(chamber);
        self
    }

    /// Continues a run (`run --resume`): `done` holds the data of the procedure's first `done.len()` steps,
    /// which are not run again; the run starts at the step after them and returns their data with its own (the
    /// re-measure judges them all).
    pub fn with_done(mut self, done: Vec<StepData>) -> Self {
        self.done = done;
        self
    }

    /// Reports progress as [`SeqEvent`]s on `tx` (a closed channel is ignored).
    pub fn with_progress(mut self, tx: mpsc::UnboundedSender<SeqEvent>) -> Self {
        self.progress = Some(tx);
        self
    }

    /// Holds between steps while `pause` reads `true`: the current step finishes, the next waits.
    pub fn with_pause(mut self, pause: watch::Receiver<bool>) -> Self {
        self.pause = Some(pause);
        self
    }

    fn report(&self, e: SeqEvent) {
        if let Some(tx) = &self.progress {
            let _ = tx.send(e);
        }
    }

    fn paused(&self) -> bool {
        self.pause.as_ref().is_some_and(|p| *p.borrow())
    }

    /// While paused, holds before step `next`: keeps the stream drained and the table polled (which also
    /// feeds its watchdog) until resumed or cancelled.
    async fn hold(&mut self, next: usize) -> Result<(), Stop> {
        if !self.paused() {
            return Ok(());
        }
        let Some(mut pause) = self.pause.take() else {
            return Ok(());
        };
        self.event(EventKind::Paused, None, None);
        self.report(SeqEvent::Holding(next));
        let r = self.hold_until_resumed(&mut pause).await;
        self.pause = Some(pause);
        r?;
        self.event(EventKind::Resumed, None, None);
        self.report(SeqEvent::Resumed);
        Ok(())
    }

    async fn hold_until_resumed(&mut self, pause: &mut watch::Receiver<bool>) -> Result<(), Stop> {
        let mut next_poll = tokio::time::Instant::now();
        // Without a sender the pause can no longer change: hold until cancelled.
        let mut open = true;
        while *pause.borrow_and_update() {
            if tokio::time::Instant::now() >= next_poll {
                let st = self.table.read_state().await?;
                self.recorder.table_state(self.time_ns(), st);
                self.check_chamber(None).await?;
                next_poll = tokio::time::Instant::now() + POLL_HOLDING;
            }
            tokio::select! {
                s = self.next_sample() => { s?; }
                r = pause.changed(), if open => open = r.is_ok(),
                _ = tokio::time::sleep_until(next_poll), if self.pending.is_empty() => {}
            }
        }
        Ok(())
    }

    fn time_ns(&self) -> u64 {
        (self.last as f64 / self.procedure.sample_rate_hz * 1e9) as u64
    }

    fn event(&self, event: EventKind, step: Option<&Step>, message: Option<String>) {
        self.event_at(event, step, message, self.last);
    }

    /// An event about sample `sample` (a dwell_start names the first sample of its dwell).
    fn event_at(&self, event: EventKind, step: Option<&Step>, message: Option<String>, sample: u64) {
        let e = ProcedureEvent {
            event,
            step: step.map_or(0, |s| s.index),
            kind: step.map(|s| match s.kind {
                StepKind::Static => "static".to_string(),
                StepKind::Rate => "rate".to_string(),
            }),
            specific_force_g: step.map(|s| s.specific_force_g.into()),
            angular_rate_dps: step.map(|s| s.angular_rate_dps.into()),
            sample,
            message,
        };
        self.recorder.event(self.time_ns(), e);
    }

    /// The next IMU sample, waiting for it; cancellation and a stalled stream end the wait.
    async fn next_sample(&mut self) -> Result<ImuSample, Stop> {
        loop {
            if let Some(s) = self.pending.pop_front() {
                self.last = s.counter;
                return Ok(s);
            }
            // The stall counts from the lead's last batch, not from this call: the step loops call again at every
            // table poll, and a wait that started over each time never ended when a link fell silent.
            let stall_at = tokio::time::Instant::from_std(self.units[self.lead].last_rx + IMU_STALL);
            let lost = tokio::select! {
                _ = self.cancel.cancelled() => return Err(Stop::Interrupted),
                m = tokio::time::timeout_at(stall_at, self.imu.recv()) => match m {
                    Err(_) => Some((self.lead, format!("IMU stream stalled: no sample for {} s", IMU_STALL.as_secs()))),
                    Ok(None) => return Err(anyhow!("IMU stream ended").into()),
                    Ok(Some(ImuMsg::Failed(k, why))) => Some((k, format!("IMU stream lost: {why}"))),
                    Ok(Some(ImuMsg::Unrecorded(why))) => {
                        return Err(anyhow!("the IMU samples cannot be recorded: {why}").into())
                    }
                    Ok(Some(ImuMsg::Samples(k, v))) => {
                        if let Some(u) = self.units.get_mut(k) {
                            u.last_rx = std::time::Instant::now();
                        }
                        if k == self.lead {
                            self.pending.extend(v);
                        } else {
                            self.follower_samples(k, v);
                        }
                        self.stalled_unit()
                    }
                }
            };
            if let Some((k, why)) = lost {
                self.unit_lost(k, why)?;
            }
        }
    }

    /// Runs every step; returns the dwell data of each, with what the run measured besides.
    pub async fn run(&mut self) -> Result<RunOutcome, Stop> {
        // Wait for the stream before moving anything: no IMU, no run.
        self.next_sample().await?;
        let first = self.last;
        self.prepare().await?;
        self.baseline = Some(self.take_baseline().await?);
        self.event(EventKind::RunStart, None, Some(self.procedure.name.clone()));
        self.report(SeqEvent::Started);
        let mut out = Vec::with_capacity(self.procedure.steps.len());
        let done_end = self.done.iter().map(|d| d.first_sample + d.samples()).max();
        if let Some(end) = done_end.filter(|&end| self.last < end) {
            self.sample_offset = end + crate::engine::resume::PART_GAP_SAMPLES;
        }
        out.append(&mut self.done);
        for i in out.len()..self.procedure.steps.len() {
            let mut step = &self.unit_procedures[self.lead].steps[i];
            self.hold(i).await?;
            self.current = i;
            self.report(SeqEvent::StepStarted(i));
            if let Some(c) = step.chamber_command() {
                self.chamber_command(step, &c).await?;
            }
            let data = loop {
                match self.run_step(step).await {
                    Err(Stop::Failed(e)) if std::mem::take(&mut self.lead_changed) => {
                        let lead = &self.units[self.lead].outcome.name;
                        tracing::warn!(
                            "step {}: {e:#}; unit {lead} leads now, the step is run again",
                            step.index
                        );
                        self.event(
                            EventKind::StepRestart,
                            Some(step),
                            Some(format!("{e:#}; unit {lead} leads now")),
                        );
                        // The lead's procedure may be another (its mounting): the step is the same.
                        self.procedure = self.unit_procedures[self.lead];
                        step = &self.procedure.steps[i];
                    }
                    r => break r?,
                }
            };
            if self.progress.is_some() {
                self.report(SeqEvent::StepDone(i, data.clone()));
            }
            self.finish_unit_dwells(step, &data).await?;
            out.push(data);
        }
        self.remeasure_flagged(&mut out).await?;
        self.event(EventKind::RunEnd, None, None);
        Ok(RunOutcome {
            steps: out,
            remeasured: std::mem::take(&mut self.remeasured),
            step_temp_c: std::mem::take(&mut self.step_temp_c),
            step_mag_ut: std::mem::take(&mut self.step_mag_ut),
            units: self.units.iter_mut().map(|u| std::mem::take(&mut u.outcome)).collect(),
            span_samples: self.last.saturating_sub(first),
            placements: std::mem::take(&mut self.placements),
        })
    }

    async fn prepare(&mut self) -> Result<(), Stop> {
        let idn = self.table.identify().await?;
        tracing::info!("table: {idn}");
        // The operator panel stays out of the run; `run_safely` releases it on every way out.
        self.table.set_lockout(true).await?;
        self.table.reset_faults().await?;
        crate::engine::safety::apply_limits(self.table, &self.config.limits).await?;
        if self.config.table.watchdog_ms > 0 {
            self.table.set_watchdog_ms(self.config.table.watchdog_ms).await?;
        }
        self.table.set_interlock(AxisSel::All, true).await?;
        Ok(())
    }

    /// Waits until the table reports rest, then takes the stream's mean there as the first baseline.
    async fn take_baseline(&mut self) -> Result<Baseline, Stop> {
        let budget = self.last + (30.0 * self.procedure.sample_rate_hz) as u64;
        let state = loop {
            let st = self.table.read_state().await?;
            if st.iter().all(|a| a.rate_dps == 0.0) {
                break st;
            }
            if self.next_sample().await?.counter > budget {
                return Err(anyhow!("the table does not come to rest before the run: {}", describe(&st)).into());
            }
        };
        let demand = state.map(|a| AxisDemand::PositionDeg(a.position_deg));
        let (f, w) = ratectl_procedures::procedure::reference_inputs(&self.context(), &demand);
        self.start_unit_baselines(&demand);
        let mut xs = Vec::with_capacity(BASELINE_SAMPLES);
        while xs.len() < BASELINE_SAMPLES {
            xs.push(channels(&self.next_sample().await?));
        }
        let mean_accel: nalgebra::Vector3<f64> = xs
            .iter()
            .map(|c| nalgebra::Vector3::new(c[3], c[4], c[5]))
            .sum::<nalgebra::Vector3<f64>>()
            / xs.len() as f64;
        self.accel_offset_g = Some(mean_accel - f);
        // Every follower's too, from its own link (which may lag): a unit without one by the lead's budget
        // is given up.
        let budget = self.last + (PIPELINE_ALLOWANCE_S * self.procedure.sample_rate_hz) as u64;
        while let Some(k) =
            (0..self.units.len()).find(|&k| k != self.lead && self.units[k].alive() && self.units[k].baseline.is_none())
        {
            if self.next_sample().await?.counter > budget {
                self.unit_lost(k, "its stream gave no baseline at rest before the run".into())?;
            }
        }
        Ok(Baseline::from_samples(
            xs.into_iter(),
            [w[0], w[1], w[2], f[0], f[1], f[2]],
        ))
    }

    /// Sends the step's demands, changing modes only where they differ.
    async fn command(&mut self, step: &Step) -> Result<(), Stop> {
        let state = self.table.read_state().await?;
        for (i, d) in step.demand.iter().enumerate() {
            let axis = i as u8 + 1;
            let want = match d {
                AxisDemand::PositionDeg(_) => Mode::Position,
                AxisDemand::RateDps(_) => Mode::Rate,
            };
            if state[i].mode != want {
                self.table.set_mode(AxisSel::One(axis), want).await?;
            }
            match *d {
                AxisDemand::PositionDeg(p) => self.table.demand_position(axis, p).await?,
                AxisDemand::RateDps(r) => self.table.demand_rate(axis, r).await?,
            }
        }
        Ok(())
    }

    /// Samples allowed for a move: three times a trapezoid estimate, plus 10 s.
    fn move_budget_samples(&self, step: &Step, state: &[AxisState; 3]) -> u64 {
        let l = &self.config.limits;
        let mut t_s: f64 = 0.0;
        for (i, d) in step.demand.iter().enumerate() {
            let t = match *d {
                AxisDemand::PositionDeg(p) => {
                    let dist = wrap_deg(p - state[i].position_deg).abs();
                    let brake = state[i].rate_dps.abs() / l.position_accel_dps2[i];
                    dist / l.position_rate_dps[i] + l.position_rate_dps[i] / l.position_accel_dps2[i] + brake
                }
                AxisDemand::RateDps(r) => (r - state[i].rate_dps).abs() / l.rate_accel_dps2[i],
            };
            t_s = t_s.max(t);
        }
        ((3.0 * t_s + 10.0) * self.procedure.sample_rate_hz) as u64
    }

    async fn run_step(&mut self, step: &Step) -> Result<StepData, Stop> {
        if let Some(mount) = self.needs_remount(step) {
            self.remount(step, mount).await?;
        }
        self.event(EventKind::StepStart, Some(step), Some(step.label.clone()));
        tracing::info!("step {}/{}: {}", step.index, self.procedure.steps.len(), step.label);
        self.command(step).await?;
        let state = self.table.read_state().await?;
        let needs_departure = !at_target(step, &state, &self.config.table);
        let baseline = self
            .baseline
            .ok_or_else(|| anyhow!("internal: no baseline before step {}", step.index))?;
        let allowance = (PIPELINE_ALLOWANCE_S * self.procedure.sample_rate_hz) as u64;
        let new_moving = |this: &Self, st: &[AxisState; 3], departure: bool| Phase::Moving {
            deadline: Deadline::after(this.last + this.move_budget_samples(step, st) + allowance),
            settle: Box::new(SettleDetector::new(&baseline, step_channels(step), departure)),
            at_target_since: None,
        };
        let mut phase = new_moving(self, &state, needs_departure);
        self.start_unit_settles(needs_departure);
        self.report(SeqEvent::Phase(self.current, StepPhase::Moving));
        let mut data = StepData {
            index: step.index,
            kind: step.kind,
            specific_force_g: step.specific_force_g,
            angular_rate_dps: step.angular_rate_dps,
            first_sample: 0,
            stats: DwellStats::new(step.dwell_samples),
        };
        // Sums over the dwell: IMU temperature, and magnetometer (with its sample count).
        let mut temp_sum = 0.0;
        let mut mag_sum = ([0.0; 3], 0u64);
        let mut next_poll = tokio::time::Instant::now();
        loop {
            // Poll the table when due; otherwise handle one IMU sample.
            if tokio::time::Instant::now() >= next_poll {
                let st = self.table.read_state().await?;
                self.recorder.table_state(self.time_ns(), st);
                self.check_chamber(Some(step)).await?;
                // An interlock that opened or faulted by itself has stopped the table, which will not move
                // again until reset: waiting out the move budget would only hide why.
                if let Some(why) = interlock_lost(&st) {
                    return Err(anyhow!(
                        "step {} ({}): {why}: the table stopped the run: {}",
                        step.index,
                        step.label,
                        describe(&st)
                    )
                    .into());
                }
                let at = at_target(step, &st, &self.config.table);
                self.units_table_at_target(at);
                match &mut phase {
                    Phase::Moving {
                        settle,
                        at_target_since,
                        ..
                    } => {
                        settle.table_at_target(at);
                        match (at, *at_target_since) {
                            (true, None) => *at_target_since = Some(self.last),
                            (false, _) => *at_target_since = None,
                            _ => {}
                        }
                    }
                    Phase::Settling { .. } | Phase::Dwelling { .. } if !at => {
                        let why = format!("the table left the target: {}", describe(&st));
                        self.flag(step, why);
                        data.stats.clear();
                        (temp_sum, mag_sum) = (0.0, ([0.0; 3], 0));
                        phase = new_moving(self, &st, true);
                        self.start_unit_settles(true);
                        self.report(SeqEvent::Phase(self.current, StepPhase::Moving));
                    }
                    _ => {}
                }
                let period = if matches!(phase, Phase::Moving { .. }) {
                    POLL_MOVING
                } else {
                    POLL_HOLDING
                };
                next_poll = tokio::time::Instant::now() + period;
            }
            let s = tokio::select! {
                s = self.next_sample() => s?,
                _ = tokio::time::sleep_until(next_poll), if self.pending.is_empty() => continue,
            };
            match &mut phase {
                Phase::Moving {
                    deadline,
                    settle,
                    at_target_since,
                } => {
                    if let Some(since) = *at_target_since {
                        let wait = (DEPARTURE_WAIT_S * self.procedure.sample_rate_hz) as u64 + allowance;
                        if !settle.departed() && s.counter > since + wait {
                            tracing::debug!("step {}: the move never showed in the IMU data", step.index);
                            settle.assume_departed();
                        }
                    }
                    if settle.push(&channels(&s)) {
                        phase = Phase::Settling {
                            until: s.counter + step.settle_samples,
                        };
                        self.report(SeqEvent::Phase(self.current, StepPhase::Settling));
                        continue;
                    }
                    if deadline.passed(s.counter) {
                        let st = self.table.read_state().await?;
                        return Err(anyhow!(
                            "step {} ({}): {} within the move budget: {}",
                            step.index,
                            step.label,
                            off_target(step, &st, &self.config.table),
                            describe(&st)
                        )
                        .into());
                    }
                }
                Phase::Settling { until } => {
                    if s.counter >= *until {
                        self.event(EventKind::Settled, Some(step), None);
                        phase = Phase::Dwelling {
                            first: s.counter + 1,
                            restarts: 0,
                        };
                        self.event_at(EventKind::DwellStart, Some(step), None, s.counter + 1);
                        self.health.start_dwell(dwell_variation(&self.context(), &step.demand));
                        self.report(SeqEvent::Phase(self.current, StepPhase::Dwelling));
                    }
                }
                Phase::Dwelling { first, restarts } => {
                    let expected = *first + data.samples();
                    if s.counter != expected {
                        *restarts += 1;
                        let why = format!(
                            "IMU gap in the dwell: sample {} after {}",
                            s.counter,
                            expected.wrapping_sub(1)
                        );
                        if *restarts > MAX_DWELL_RESTARTS {
                            return Err(anyhow!(
                                "step {}: {why}; gave up after {MAX_DWELL_RESTARTS} re-measurements",
                                step.index
                            )
                            .into());
                        }
                        self.flag(step, why);
                        data.stats.clear();
                        (temp_sum, mag_sum) = (0.0, ([0.0; 3], 0));
                        *first = s.counter + 1;
                        self.event_at(EventKind::DwellStart, Some(step), None, s.counter + 1);
                        self.health.start_dwell(dwell_variation(&self.context(), &step.demand));
                        continue;
                    }
                    data.stats.push(s.gyro_dps, s.accel_g);
                    temp_sum += s.temp_c;
                    if let Some(m) = s.mag_ut {
                        (0..3).for_each(|k| mag_sum.0[k] += m[k]);
                        mag_sum.1 += 1;
                    }
                    for alarm in self.health.push(s.counter, channels(&s)) {
                        self.health_alarm(step, alarm);
                    }
                    if data.samples() == step.dwell_samples {
                        data.first_sample = *first + self.sample_offset;
                        let n = data.samples() as f64;
                        self.step_temp_c.insert(step.index, temp_sum / n);
                        // Only a dwell whose every sample has a magnetometer reading has a mean of it.
                        if mag_sum.1 == data.samples() {
                            self.step_mag_ut.insert(step.index, mag_sum.0.map(|v| v / n));
                        }
                        self.event(EventKind::DwellEnd, Some(step), None);
                        self.baseline = Some(dwell_baseline(&data));
                        if step.kind == StepKind::Static {
                            self.accel_offset_g = Some(data.mean_accel_g() - step.specific_force_g);
                        }
                        self.placements.insert(step.index, self.remounts_done);
                        return Ok(data);
                    }
                }
            }
        }
    }

    /// A health alarm in the dwell of `step`: recorded (`health_alarm`, at the sample of detection), reported,
    /// and the step queued to be measured again at the end of the run. The dwell is not restarted: a
    /// transient is better re-measured later than at once, and a permanent step would be seen again at once.
    fn health_alarm(&mut self, step: &Step, alarm: Alarm) {
        let message = alarm.message();
        tracing::warn!("step {}: {message}", step.index);
        self.event_at(EventKind::HealthAlarm, Some(step), Some(message.clone()), alarm.sample);
        self.report(SeqEvent::Alarm(self.current, message.clone()));
        if !self.health_flagged.iter().any(|(i, _)| *i == step.index) {
            self.health_flagged.push((step.index, message));
        }
        self.health_alarms.push((step.index, alarm));
    }

    fn flag(&mut self, step: &Step, why: String) {
        tracing::warn!("step {}: {why}; measuring it again", step.index);
        self.event(EventKind::StepFlagged, Some(step), Some(why.clone()));
        self.report(SeqEvent::Flagged(self.current, why.clone()));
        self.flagged_steps.push((step.index, why));
    }
}

/// The health monitor's configuration for the SPI bridge's output words (full scale ±2³¹ LSB).
fn health_config() -> HealthConfig {
    use ratectl_drivers::bridge::{ACCEL_LSB_G, GYRO_LSB_DPS};
    let spec = |lsb: f64| ChannelSpec {
        lsb,
        full_scale: lsb * 2f64.powi(31),
    };
    let (g, a) = (spec(GYRO_LSB_DPS), spec(ACCEL_LSB_G));
    HealthConfig::new([g, g, g, a, a, a])
}

/// Runs the sequencer and, whatever happens, brings the table to rest afterwards. Returns the run's result
/// and whether the table came to rest; only then is the table's host watchdog disarmed.
pub async fn run_safely(seq: &mut Sequencer<'_>) -> (Result<RunOutcome, Stop>, anyhow::Result<()>) {
    let result = seq.run().await;
    let rest = crate::engine::safety::bring_to_rest(seq.table, Duration::from_secs(30))
        .await
        .map(|_| ());
    seq.stop_chamber().await;
    match &rest {
        Ok(()) => {
            if let Err(e) = seq.table.set_watchdog_ms(0).await {
                tracing::warn!("could not disarm the table watchdog: {}", ratectl_drivers::chain(&e));
            }
        }
        Err(e) => tracing::error!("could not bring the table to rest: {e:#}"),
    }
    if let Err(e) = seq.table.set_lockout(false).await {
        tracing::warn!(
            "could not release the table's panel lockout: {}",
            ratectl_drivers::chain(&e)
        );
    }
    if let Err(e) = &result {
        seq.event(EventKind::Aborted, None, Some(e.to_string()));
    }
    (result, rest)
}
