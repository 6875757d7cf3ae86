//! The sequencer: runs a procedure step by step on a table while the IMU stream flows.
//!
//! For each step it commands the table, waits until the table reports the target, counts the settle samples,
//! then takes the dwell samples. Settle, dwell and every timeout are counted in IMU samples, never in wall
//! time, so a run behaves the same at any simulator time scale. The IMU stream arrives on a channel from its
//! own task; the table is polled between samples; every state read and event goes to the recorder.

use crate::config::{Config, TableConfig};
use crate::engine::recorder::RecorderHandle;
use crate::engine::settle::{channels, Baseline, Channels, SettleDetector};
use anyhow::{anyhow, Result};
use ratectl_drivers::bridge::ImuSample;
use ratectl_drivers::chamber::{Chamber, ChamberStatus};
use ratectl_drivers::table::{AxisSel, AxisState, Interlock, Mode, Table};
use ratectl_procedures::estimate::fit::StepData;
use ratectl_procedures::geometry::frames::wrap_deg;
use ratectl_procedures::monitor::health::{dwell_variation, Alarm, ChannelSpec, HealthConfig, HealthMonitor};
use ratectl_procedures::procedure::{AxisDemand, ChamberCommand, Procedure, Soak, Step, StepKind};
use ratectl_recordings::{EventKind, ProcedureEvent};
use std::collections::{BTreeMap, VecDeque};
use std::time::Duration;
use tokio::sync::{mpsc, watch};
use tokio_util::sync::CancellationToken;

/// What the IMU tasks send: a batch of samples of unit `usize` (0 for a single IMU), or why its stream ended.
pub enum ImuMsg {
    Samples(usize, Vec<ImuSample>),
    Failed(usize, String),
}

/// A unit of a fixture as the sequencer sees it: its name, its mounting, and the procedure with the
/// reference inputs in its own frame (the same steps as every other unit's).
pub struct SeqUnit<'a> {
    pub name: String,
    pub mount: ratectl_procedures::geometry::frames::Mount,
    pub procedure: &'a Procedure,
}

/// What became of one unit of a fixture: its dwell data per step, or why it failed.
#[derive(Debug, Clone, Default)]
pub struct UnitOutcome {
    pub name: String,
    /// Why the unit was given up (its link failed, it stalled, its dwells kept breaking); the run went on.
    pub failed: Option<String>,
    /// Its dwells, one per step completed while it was alive, in the order run.
    pub steps: Vec<StepData>,
}

/// A unit's state during the run.
struct UnitState {
    outcome: UnitOutcome,
    mount: ratectl_procedures::geometry::frames::Mount,
    /// When its last batch arrived: a unit silent for `IMU_STALL` has failed.
    last_rx: std::time::Instant,
    /// Its own stream on the previous step (or at rest before the first): its settle detector's start.
    baseline: Option<Baseline>,
    /// The counter of its latest sample.
    last: u64,
    /// A follower's own settle and dwell on the step under way (the lead's are the sequencer's phase).
    phase: UnitPhase,
}

/// A follower on the step under way: it settles on its own stream (its link may lag the lead's), counts the
/// step's settle samples in its own counter, then takes its own dwell.
enum UnitPhase {
    /// Between steps; before the first, gathering its baseline at rest (reference inputs there).
    Idle(Option<(Vec<Channels>, Channels)>),
    Settling {
        detector: Box<SettleDetector>,
        /// Its counter when the table was first seen at target: the departure wait counts from it.
        at_target_since: Option<u64>,
    },
    Counting {
        until: u64,
    },
    Dwelling {
        data: StepData,
        want: u64,
        expected: Option<u64>,
        restarts: u32,
    },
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
    pub flagged_steps: Vec<(u32, String)>,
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
    pub remeasured: Vec<(u32, String)>,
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
    pub health_flagged: Vec<(u32, String)>,
    /// Every health alarm of the run: (step index, alarm).
    pub health_alarms: Vec<(u32, Alarm)>,
    /// The temperature chamber, for a thermal procedure (see [`Sequencer::with_chamber`]).
    chamber: Option<&'a mut dyn Chamber>,
    chamber_next_poll: tokio::time::Instant,
    chamber_polls: u32,
    /// Per step index: the mean IMU temperature of its (last) dwell, °C.
    pub step_temp_c: BTreeMap<u32, f64>,
    /// Per step index: the mean magnetometer reading of its (last) dwell, µT, where the IMU has one.
    pub step_mag_ut: BTreeMap<u32, [f64; 3]>,
    /// The units of a fixture (one for a single IMU), each with its procedure.
    units: Vec<UnitState>,
    unit_procedures: Vec<&'a Procedure>,
    /// The unit whose stream paces the steps (settle, dwell count): the first unit still alive.
    lead: usize,
    /// Set when the lead failed and another took over: the step under way is run again.
    lead_changed: bool,
    /// The lead's counters when the run started (its first sample) and when it ended: the table's time of
    /// the run, in samples.
    pub span: (u64, u64),
}

/// Judges a run's step data (the fit's step diagnostics): the indices of the steps to measure again, each
/// with why. It runs on a blocking thread while the sequencer keeps the stream drained and the table polled.
pub type Judge = dyn FnOnce(Vec<StepData>) -> Vec<(u32, String)> + Send;

/// Samples of the table at rest taken before the first step, as its baseline.
const BASELINE_SAMPLES: usize = 200;
/// After the table reports its target, how long to wait for the move to show in the data before assuming
/// it was too small to show, in seconds of samples.
const DEPARTURE_WAIT_S: f64 = 2.0;
/// How far the IMU data may trail the table's replies, in seconds of samples. Every sample-counted timeout
/// that starts from a table event gets this on top: over a pseudo-terminal, at a high simulator time scale
/// on a loaded machine, the stream can hold ten thousand samples and more.
const PIPELINE_ALLOWANCE_S: f64 = 60.0;

fn step_channels(step: &Step) -> Channels {
    let (w, f) = (step.angular_rate_dps, step.specific_force_g);
    [w[0], w[1], w[2], f[0], f[1], f[2]]
}

enum Phase {
    Moving {
        deadline: u64,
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
            span: (0, 0),
        }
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

    /// Every unit's outcome, in fixture order (after the run).
    pub fn unit_outcomes(&mut self) -> Vec<UnitOutcome> {
        self.units.iter_mut().map(|u| std::mem::take(&mut u.outcome)).collect()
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
            let lost = tokio::select! {
                _ = self.cancel.cancelled() => return Err(Stop::Interrupted),
                m = tokio::time::timeout(IMU_STALL, self.imu.recv()) => match m {
                    Err(_) => Some((self.lead, format!("IMU stream stalled: no sample for {} s", IMU_STALL.as_secs()))),
                    Ok(None) => return Err(anyhow!("IMU stream ended").into()),
                    Ok(Some(ImuMsg::Failed(k, why))) => Some((k, format!("IMU stream lost: {why}"))),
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

    /// Runs every step; returns the dwell data of each.
    pub async fn run(&mut self) -> Result<Vec<StepData>, Stop> {
        // Wait for the stream before moving anything: no IMU, no run.
        self.next_sample().await?;
        self.span = (self.last, self.last);
        self.prepare().await?;
        self.baseline = Some(self.take_baseline().await?);
        self.event(EventKind::RunStart, None, Some(self.procedure.name.clone()));
        self.report(SeqEvent::Started);
        let mut out = Vec::with_capacity(self.procedure.steps.len());
        let done_end = self.done.iter().map(|d| d.first_sample + d.gyro_dps.len() as u64).max();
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
        self.span.1 = self.last;
        self.event(EventKind::RunEnd, None, None);
        Ok(out)
    }

    async fn prepare(&mut self) -> Result<(), Stop> {
        let idn = self.table.identify().await?;
        tracing::info!("table: {idn}");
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
            deadline: this.last + this.move_budget_samples(step, st) + allowance,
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
            gyro_dps: Vec::with_capacity(step.dwell_samples as usize),
            accel_g: Vec::with_capacity(step.dwell_samples as usize),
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
                        data.gyro_dps.clear();
                        data.accel_g.clear();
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
                    if s.counter > *deadline {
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
                    let expected = *first + data.gyro_dps.len() as u64;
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
                        data.gyro_dps.clear();
                        data.accel_g.clear();
                        (temp_sum, mag_sum) = (0.0, ([0.0; 3], 0));
                        *first = s.counter + 1;
                        self.event_at(EventKind::DwellStart, Some(step), None, s.counter + 1);
                        self.health.start_dwell(dwell_variation(&self.context(), &step.demand));
                        continue;
                    }
                    data.gyro_dps.push(s.gyro_dps);
                    data.accel_g.push(s.accel_g);
                    temp_sum += s.temp_c;
                    if let Some(m) = s.mag_ut {
                        (0..3).for_each(|k| mag_sum.0[k] += m[k]);
                        mag_sum.1 += 1;
                    }
                    for alarm in self.health.push(s.counter, channels(&s)) {
                        self.health_alarm(step, alarm);
                    }
                    if data.gyro_dps.len() as u64 == step.dwell_samples {
                        data.first_sample = *first + self.sample_offset;
                        let n = data.gyro_dps.len() as f64;
                        self.step_temp_c.insert(step.index, temp_sum / n);
                        // Only a dwell whose every sample has a magnetometer reading has a mean of it.
                        if mag_sum.1 == data.gyro_dps.len() as u64 {
                            self.step_mag_ut.insert(step.index, mag_sum.0.map(|v| v / n));
                        }
                        self.event(EventKind::DwellEnd, Some(step), None);
                        self.baseline = Some(dwell_baseline(&data));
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

impl UnitState {
    fn new(name: &str, mount: ratectl_procedures::geometry::frames::Mount) -> Self {
        UnitState {
            outcome: UnitOutcome {
                name: name.to_string(),
                ..Default::default()
            },
            mount,
            last_rx: std::time::Instant::now(),
            baseline: None,
            last: 0,
            phase: UnitPhase::Idle(None),
        }
    }

    fn alive(&self) -> bool {
        self.outcome.failed.is_none()
    }
}

/// The baseline of a dwell: its mean and spread, with its reference inputs.
fn dwell_baseline(d: &StepData) -> Baseline {
    let xs = d
        .gyro_dps
        .iter()
        .zip(&d.accel_g)
        .map(|(w, f)| [w[0], w[1], w[2], f[0], f[1], f[2]]);
    let (w, f) = (d.angular_rate_dps, d.specific_force_g);
    Baseline::from_samples(xs, [w[0], w[1], w[2], f[0], f[1], f[2]])
}

/// The units of a fixture: the followers' settles and dwells, and units lost.
impl<'a> Sequencer<'a> {
    /// Before the first step, with the table at rest at `demand`: every follower gathers its baseline there.
    fn start_unit_baselines(&mut self, demand: &[AxisDemand; 3]) {
        for k in 0..self.units.len() {
            if k == self.lead {
                continue;
            }
            let ctx = ratectl_procedures::procedure::Context {
                mount: self.units[k].mount,
                ..self.config.context()
            };
            let (f, w) = ratectl_procedures::procedure::reference_inputs(&ctx, demand);
            let reference = [w[0], w[1], w[2], f[0], f[1], f[2]];
            self.units[k].phase = UnitPhase::Idle(Some((Vec::with_capacity(BASELINE_SAMPLES), reference)));
        }
    }

    /// The step's demand is sent: every follower alive starts settling on it (`departure`: the table moves).
    fn start_unit_settles(&mut self, departure: bool) {
        let pos = self.current;
        for k in 0..self.units.len() {
            let u = &mut self.units[k];
            if k == self.lead || !u.alive() {
                u.phase = UnitPhase::Idle(None);
                continue;
            }
            // Every unit alive has one since the run's baseline, and from each step it completed.
            let Some(baseline) = &u.baseline else { continue };
            let own = &self.unit_procedures[k].steps[pos];
            u.phase = UnitPhase::Settling {
                detector: Box::new(SettleDetector::new(baseline, step_channels(own), departure)),
                at_target_since: None,
            };
        }
    }

    /// The latest table poll, for the followers' settle detectors.
    fn units_table_at_target(&mut self, at: bool) {
        let wait = (DEPARTURE_WAIT_S * self.procedure.sample_rate_hz) as u64
            + (PIPELINE_ALLOWANCE_S * self.procedure.sample_rate_hz) as u64;
        for u in &mut self.units {
            if let UnitPhase::Settling {
                detector,
                at_target_since,
            } = &mut u.phase
            {
                detector.table_at_target(at);
                match (at, *at_target_since) {
                    (true, None) => *at_target_since = Some(u.last),
                    (false, _) => *at_target_since = None,
                    (true, Some(since)) if !detector.departed() && u.last > since + wait => detector.assume_departed(),
                    _ => {}
                }
            }
        }
    }

    /// A follower's batch, through its phase. A gap in its counter during its dwell starts the dwell again;
    /// after `MAX_DWELL_RESTARTS` the unit is given up.
    fn follower_samples(&mut self, k: usize, v: Vec<ImuSample>) {
        let procedure: &'a Procedure = self.unit_procedures[k];
        let own = &procedure.steps[self.current];
        let Some(u) = self.units.get_mut(k) else { return };
        if !u.alive() {
            return;
        }
        let mut broken = None;
        for s in v {
            u.last = s.counter;
            match &mut u.phase {
                UnitPhase::Idle(None) => {}
                UnitPhase::Idle(Some((xs, reference))) => {
                    xs.push(channels(&s));
                    if xs.len() >= BASELINE_SAMPLES {
                        u.baseline = Some(Baseline::from_samples(xs.drain(..), *reference));
                        u.phase = UnitPhase::Idle(None);
                    }
                }
                UnitPhase::Settling { detector, .. } => {
                    if detector.push(&channels(&s)) {
                        u.phase = UnitPhase::Counting {
                            until: s.counter + own.settle_samples,
                        };
                    }
                }
                UnitPhase::Counting { until } => {
                    if s.counter >= *until {
                        u.phase = UnitPhase::Dwelling {
                            data: StepData {
                                index: own.index,
                                kind: own.kind,
                                specific_force_g: own.specific_force_g,
                                angular_rate_dps: own.angular_rate_dps,
                                first_sample: 0,
                                gyro_dps: Vec::with_capacity(own.dwell_samples as usize),
                                accel_g: Vec::with_capacity(own.dwell_samples as usize),
                            },
                            want: own.dwell_samples,
                            expected: None,
                            restarts: 0,
                        };
                    }
                }
                UnitPhase::Dwelling {
                    data,
                    want,
                    expected,
                    restarts,
                } => {
                    if data.gyro_dps.len() as u64 >= *want {
                        continue;
                    }
                    if expected.is_some_and(|e| e != s.counter) {
                        *restarts += 1;
                        let why = format!(
                            "IMU gap in the dwell of step {}: sample {} after {}",
                            data.index,
                            s.counter,
                            expected.unwrap_or(0).wrapping_sub(1)
                        );
                        tracing::warn!("unit {}: {why}; its dwell starts again", u.outcome.name);
                        if *restarts > MAX_DWELL_RESTARTS {
                            broken = Some(format!("{why}; gave up after {MAX_DWELL_RESTARTS} re-measurements"));
                            break;
                        }
                        data.gyro_dps.clear();
                        data.accel_g.clear();
                    }
                    if data.gyro_dps.is_empty() {
                        data.first_sample = s.counter;
                    }
                    data.gyro_dps.push(s.gyro_dps);
                    data.accel_g.push(s.accel_g);
                    *expected = Some(s.counter + 1);
                }
            }
        }
        if let Some(why) = broken {
            // A follower is never the lead, and others are alive: this cannot end the run.
            let _ = self.unit_lost(k, why);
        }
    }

    /// The first unit alive that has been silent for `IMU_STALL` (its link task may still be blocked).
    fn stalled_unit(&self) -> Option<(usize, String)> {
        if self.units.len() < 2 {
            return None;
        }
        let now = std::time::Instant::now();
        self.units
            .iter()
            .position(|u| u.alive() && now.duration_since(u.last_rx) > IMU_STALL)
            .map(|k| {
                (
                    k,
                    format!("IMU stream stalled: no sample for {} s", IMU_STALL.as_secs()),
                )
            })
    }

    /// Unit `k`'s stream is lost: with a single IMU the run stops; in a fixture the unit is given up (recorded,
    /// reported) and the run goes on with the others: when it led, the next unit alive leads and the step under
    /// way is run again (the error returned says so). With no unit left the run stops.
    fn unit_lost(&mut self, k: usize, why: String) -> Result<(), Stop> {
        if self.units.len() < 2 {
            return Err(anyhow!(why).into());
        }
        let Some(u) = self.units.get_mut(k) else {
            return Ok(());
        };
        if !u.alive() {
            return Ok(());
        }
        let name = u.outcome.name.clone();
        u.outcome.failed = Some(why.clone());
        u.phase = UnitPhase::Idle(None);
        tracing::error!("unit {name}: {why}; it is given up, the run goes on with the others");
        self.event(EventKind::UnitFailed, None, Some(format!("unit {name}: {why}")));
        self.report(SeqEvent::Alarm(self.current, format!("unit {name} failed: {why}")));
        if k != self.lead {
            return Ok(());
        }
        let Some(next) = self.units.iter().position(UnitState::alive) else {
            return Err(anyhow!("every unit's IMU stream is lost (the last, {name}: {why})").into());
        };
        let Some(baseline) = self.units[next].baseline else {
            return Err(anyhow!(
                "the lead unit {name} failed ({why}) before unit {} had a baseline",
                next + 1
            )
            .into());
        };
        self.baseline = Some(baseline);
        self.lead = next;
        self.last = self.units[next].last;
        self.units[next].phase = UnitPhase::Idle(None);
        self.pending.clear();
        self.lead_changed = true;
        Err(anyhow!("the lead unit {name} failed ({why})").into())
    }

    /// The lead's dwell is complete: waits until every follower alive has its own (the table holds), then
    /// keeps every unit's data. A follower that has not settled and dwelt within the lead's move budget of
    /// samples after the lead's dwell is given up.
    async fn finish_unit_dwells(&mut self, step: &Step, lead_data: &StepData) -> Result<(), Stop> {
        self.units[self.lead].outcome.steps.push(lead_data.clone());
        self.units[self.lead].baseline = self.baseline;
        if self.units.len() < 2 {
            return Ok(());
        }
        let allowance = (PIPELINE_ALLOWANCE_S * self.procedure.sample_rate_hz) as u64;
        let deadline = self.last + allowance + step.settle_samples + step.dwell_samples;
        let mut next_poll = tokio::time::Instant::now();
        loop {
            let done = |u: &UnitState| match &u.phase {
                UnitPhase::Dwelling { data, want, .. } => data.gyro_dps.len() as u64 >= *want,
                _ => false,
            };
            let waiting: Vec<usize> = (0..self.units.len())
                .filter(|&k| k != self.lead && self.units[k].alive() && !done(&self.units[k]))
                .collect();
            if waiting.is_empty() {
                break;
            }
            if self.last > deadline {
                for k in waiting {
                    let why = format!(
                        "its stream did not settle and dwell on step {} ({})",
                        step.index, step.label
                    );
                    self.unit_lost(k, why)?;
                }
                break;
            }
            if tokio::time::Instant::now() >= next_poll {
                let st = self.table.read_state().await?;
                self.recorder.table_state(self.time_ns(), st);
                if let Some(why) = interlock_lost(&st) {
                    return Err(anyhow!("step {} ({}): {why}: {}", step.index, step.label, describe(&st)).into());
                }
                self.units_table_at_target(at_target(step, &st, &self.config.table));
                next_poll = tokio::time::Instant::now() + POLL_HOLDING;
            }
            tokio::select! {
                s = self.next_sample() => { s?; }
                _ = tokio::time::sleep_until(next_poll), if self.pending.is_empty() => {}
            }
        }
        let lead = self.lead;
        for (k, u) in self.units.iter_mut().enumerate() {
            if k == lead || !u.alive() {
                continue;
            }
            if let UnitPhase::Dwelling { data, .. } = std::mem::replace(&mut u.phase, UnitPhase::Idle(None)) {
                u.baseline = Some(dwell_baseline(&data));
                u.outcome.steps.push(data);
            }
        }
        for u in &self.units {
            if let (Some(d), true) = (u.outcome.steps.last(), u.alive()) {
                self.event_at(
                    EventKind::UnitDwell,
                    Some(step),
                    Some(u.outcome.name.clone()),
                    d.first_sample,
                );
            }
        }
        Ok(())
    }
}

/// The temperature chamber: commands, soaks, and the watch on its alarms and link.
impl<'a> Sequencer<'a> {
    /// Polls the chamber when due: an alarm, or no answer, stops the run (the caller's `run_safely` then
    /// brings the table to rest and stops the chamber). Returns the status when it polled.
    async fn check_chamber(&mut self, step: Option<&Step>) -> Result<Option<ChamberStatus>, Stop> {
        let now = tokio::time::Instant::now();
        let Some(chamber) = self.chamber.as_deref_mut() else {
            return Ok(None);
        };
        if now < self.chamber_next_poll {
            return Ok(None);
        }
        self.chamber_next_poll = now + POLL_CHAMBER;
        let at = step.map_or(String::new(), |s| format!("step {} ({}): ", s.index, s.label));
        let status = chamber
            .read_status()
            .await
            .map_err(|e| anyhow!("{at}the temperature chamber is lost: {e}"))?;
        if status.alarm != 0 {
            return Err(anyhow!(
                "{at}temperature chamber alarm 0x{:04x} (air {:.1} °C, set point {:.1} °C)",
                status.alarm,
                status.air_c,
                status.set_point_c
            )
            .into());
        }
        self.chamber_polls += 1;
        if self.chamber_polls % CHAMBER_RECORD_EVERY == 1 {
            self.event(EventKind::ChamberStatus, step, Some(describe_chamber(&status)));
        }
        Ok(Some(status))
    }

    /// Sends a step's chamber command; for a soak, holds the table at the step's first position until the IMU
    /// temperature is stable.
    async fn chamber_command(&mut self, step: &Step, c: &ChamberCommand) -> Result<(), Stop> {
        let at = format!("step {} ({})", step.index, step.label);
        let Some(chamber) = self.chamber.as_deref_mut() else {
            return Err(anyhow!("{at} commands a temperature chamber, but none is connected (--chamber URI)").into());
        };
        let lost = |e: ratectl_drivers::chamber::ChamberError| anyhow!("{at}: the temperature chamber: {e}");
        chamber.set_ramp_rate_c_per_min(c.ramp_c_per_min).await.map_err(lost)?;
        chamber.set_set_point_c(c.set_point_c).await.map_err(lost)?;
        chamber.run(true).await.map_err(lost)?;
        self.event(
            EventKind::ChamberSetPoint,
            Some(step),
            Some(format!("{} °C at {} °C/min", c.set_point_c, c.ramp_c_per_min)),
        );
        tracing::info!("{at}: chamber set point {} °C", c.set_point_c);
        let Some(soak) = c.soak else { return Ok(()) };
        // Hold the table still at the step's own position (not turning at the last rate) for the soak.
        let hold: [AxisDemand; 3] = step.demand.map(|d| match d {
            AxisDemand::RateDps(_) => AxisDemand::PositionDeg(0.0),
            p => p,
        });
        let held = Step {
            demand: hold,
            ..step.clone()
        };
        self.command(&held).await?;
        self.soak(step, c.set_point_c, &soak).await
    }

    async fn soak(&mut self, step: &Step, set_point_c: f64, soak: &Soak) -> Result<(), Stop> {
        self.event(EventKind::SoakStart, Some(step), Some(format!("{set_point_c} °C")));
        let rate_hz = self.procedure.sample_rate_hz;
        let start = self.last;
        let mut window = StabilityWindow::new(soak.window_samples as usize);
        let mut air_c = f64::NAN;
        let mut next_poll = tokio::time::Instant::now();
        loop {
            if tokio::time::Instant::now() >= next_poll {
                let st = self.table.read_state().await?;
                self.recorder.table_state(self.time_ns(), st);
                if let Some(why) = interlock_lost(&st) {
                    return Err(anyhow!("step {}: {why} during the soak: {}", step.index, describe(&st)).into());
                }
                next_poll = tokio::time::Instant::now() + POLL_HOLDING;
            }
            if let Some(status) = self.check_chamber(Some(step)).await? {
                air_c = status.air_c;
            }
            let s = tokio::select! {
                s = self.next_sample() => s?,
                _ = tokio::time::sleep_until(next_poll), if self.pending.is_empty() => continue,
            };
            window.push(s.counter, s.temp_c);
            // The slope costs a pass over the window: judged a hundred times per window, not every sample.
            if !(s.counter - start).is_multiple_of((soak.window_samples / 100).max(1)) {
                continue;
            }
            let slope_c_per_min = window.slope_per_sample().map(|k| k * rate_hz * 60.0);
            let near = (air_c - set_point_c).abs() <= soak.tolerance_c;
            if let (Some(k), true) = (slope_c_per_min, near) {
                if k.abs() <= soak.stable_c_per_min {
                    let msg = format!(
                        "{set_point_c} °C: IMU {:.2} °C, changing {k:+.3} °C/min, after {:.0} s",
                        s.temp_c,
                        (s.counter - start) as f64 / rate_hz
                    );
                    tracing::info!("soak done at {msg}");
                    self.event(EventKind::SoakEnd, Some(step), Some(msg));
                    return Ok(());
                }
            }
            if s.counter.saturating_sub(start) > soak.max_samples {
                return Err(anyhow!(
                    "step {}: the soak at {set_point_c} °C is not stable after {:.0} s: IMU {:.2} °C changing \
                     {} °C/min (limit {}), air {air_c:.2} °C",
                    step.index,
                    soak.max_samples as f64 / rate_hz,
                    s.temp_c,
                    slope_c_per_min.map_or("?".into(), |k| format!("{k:+.3}")),
                    soak.stable_c_per_min
                )
                .into());
            }
        }
    }

    /// After the run, whatever its outcome: the chamber is stopped (best effort; a lost chamber is logged).
    pub async fn stop_chamber(&mut self) {
        if let Some(c) = self.chamber.as_deref_mut() {
            match c.run(false).await {
                Ok(()) => tracing::info!("temperature chamber stopped"),
                Err(e) => tracing::error!("could not stop the temperature chamber: {e}"),
            }
        }
    }
}

fn describe_chamber(s: &ChamberStatus) -> String {
    format!(
        "air {:.2} °C, set point {:.2} °C, {}, alarm 0x{:04x}",
        s.air_c,
        s.set_point_c,
        if s.running { "running" } else { "stopped" },
        s.alarm
    )
}

/// The last `len` IMU temperatures and the slope of their least-squares line, per sample.
struct StabilityWindow {
    len: usize,
    xs: VecDeque<(u64, f64)>,
}

impl StabilityWindow {
    fn new(len: usize) -> Self {
        StabilityWindow {
            len: len.max(2),
            xs: VecDeque::with_capacity(len.max(2)),
        }
    }

    fn push(&mut self, counter: u64, temp_c: f64) {
        if self.xs.len() == self.len {
            self.xs.pop_front();
        }
        self.xs.push_back((counter, temp_c));
    }

    /// `None` until the window is full.
    fn slope_per_sample(&self) -> Option<f64> {
        if self.xs.len() < self.len {
            return None;
        }
        let n = self.xs.len() as f64;
        let t0 = self.xs[0].0;
        let mx = self.xs.iter().map(|p| (p.0 - t0) as f64).sum::<f64>() / n;
        let my = self.xs.iter().map(|p| p.1).sum::<f64>() / n;
        let (sxy, sxx) = self.xs.iter().fold((0.0, 0.0), |(a, b), p| {
            let dx = (p.0 - t0) as f64 - mx;
            (a + dx * (p.1 - my), b + dx * dx)
        });
        (sxx > 0.0).then(|| sxy / sxx)
    }
}

/// Re-measuring the steps that the run's fit flags (`ratectl run` without `--no-remeasure`).
impl<'a> Sequencer<'a> {
    /// After the last step, judges the data with `judge` and measures each step it names once more, in
    /// procedure order, before the run ends: a `step_remeasure` event with the reason, then the step as ever
    /// (move, settle, dwell, the same events). The new dwell replaces the step's data. A step is measured
    /// again once at most: the caller's final fit reports one that is still flagged. The steps with an IMU
    /// health alarm in their dwell ([`Sequencer::health_flagged`]) are measured again with them.
    pub fn with_remeasure(mut self, judge: Box<Judge>) -> Self {
        self.judge = Some(judge);
        self
    }

    async fn remeasure_flagged(&mut self, data: &mut [StepData]) -> Result<(), Stop> {
        let Some(judge) = self.judge.take() else {
            return Ok(());
        };
        let mut flagged: Vec<(u32, String, &str)> = self
            .judging(judge, data.to_vec())
            .await?
            .into_iter()
            .map(|(i, why)| (i, why, "the fit"))
            .collect();
        for (index, why) in &self.health_flagged {
            match flagged.iter_mut().find(|(i, _, _)| i == index) {
                Some(f) => f.1 = format!("{}; {why}", f.1),
                None => flagged.push((*index, why.clone(), "an IMU health alarm")),
            }
        }
        let procedure = self.procedure;
        flagged.sort_by_key(|(i, _, _)| procedure.steps.iter().position(|s| s.index == *i));
        for (index, why, after) in flagged {
            let (Some(pos), Some(slot)) = (
                procedure.steps.iter().position(|s| s.index == index),
                data.iter().position(|d| d.index == index),
            ) else {
                tracing::warn!("the fit flagged step {index}, which the procedure does not have: not re-measured");
                continue;
            };
            if self.remeasured.iter().any(|(i, _)| *i == index) {
                continue;
            }
            let step = &procedure.steps[pos];
            self.hold(pos).await?;
            self.current = pos;
            tracing::warn!("step {index} ({}): {why}; re-measuring it", step.label);
            self.event(
                EventKind::StepRemeasure,
                Some(step),
                Some(format!("re-measure after {after}: {why}")),
            );
            self.report(SeqEvent::Flagged(pos, why.clone()));
            self.report(SeqEvent::StepStarted(pos));
            let new = self.run_step(step).await?;
            if self.progress.is_some() {
                self.report(SeqEvent::StepDone(pos, new.clone()));
            }
            data[slot] = new;
            self.remeasured.push((index, why));
        }
        Ok(())
    }

    /// Runs the judge on a blocking thread (a fit takes a while) and meanwhile keeps the table polled, which
    /// feeds its host watchdog and records its state, and the stream drained; cancellation still stops.
    async fn judging(&mut self, judge: Box<Judge>, data: Vec<StepData>) -> Result<Vec<(u32, String)>, Stop> {
        let mut task = tokio::task::spawn_blocking(move || judge(data));
        let mut next_poll = tokio::time::Instant::now();
        loop {
            if tokio::time::Instant::now() >= next_poll {
                let st = self.table.read_state().await?;
                self.recorder.table_state(self.time_ns(), st);
                next_poll = tokio::time::Instant::now() + POLL_HOLDING;
            }
            tokio::select! {
                r = &mut task => {
                    return r.map_err(|e| Stop::Failed(anyhow!("the fit that decides what to re-measure failed: {e}")));
                }
                s = self.next_sample() => { s?; }
                _ = tokio::time::sleep_until(next_poll), if self.pending.is_empty() => {}
            }
        }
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

/// True when every axis does what the step asks, within the configured tolerances.
pub fn at_target(step: &Step, st: &[AxisState; 3], tol: &TableConfig) -> bool {
    step.demand.iter().zip(st).all(|(d, a)| axis_at_target(d, a, tol))
}

fn axis_at_target(d: &AxisDemand, a: &AxisState, tol: &TableConfig) -> bool {
    match *d {
        AxisDemand::PositionDeg(p) => {
            a.mode == Mode::Position
                && wrap_deg(a.position_deg - p).abs() <= tol.position_tolerance_deg
                && a.rate_dps.abs() <= tol.rate_tolerance_dps
        }
        AxisDemand::RateDps(r) => a.mode == Mode::Rate && (a.rate_dps - r).abs() <= tol.rate_tolerance_dps,
    }
}

/// Names the axes that are not where the step wants them, with their demands ("axis 2 did not reach
/// -90 deg"), so a stuck axis is named.
fn off_target(step: &Step, st: &[AxisState; 3], tol: &TableConfig) -> String {
    let off: Vec<String> = step
        .demand
        .iter()
        .zip(st)
        .enumerate()
        .filter(|(_, (d, a))| !axis_at_target(d, a, tol))
        .map(|(i, (d, _))| match *d {
            AxisDemand::PositionDeg(p) => format!("axis {} did not reach {p} deg", i + 1),
            AxisDemand::RateDps(r) => format!("axis {} did not reach {r} deg/s", i + 1),
        })
        .collect();
    if off.is_empty() {
        // On target at the last poll, but the data never settled.
        "the IMU data did not settle".to_string()
    } else {
        off.join(", ")
    }
}

/// Axes whose interlock is no longer closed (the run closed them all): the table opened them itself (a
/// safety interlock) or latched a fault (a tracking-error trip, a drive fault).
fn interlock_lost(st: &[AxisState; 3]) -> Option<String> {
    let lost: Vec<String> = st
        .iter()
        .enumerate()
        .filter_map(|(i, a)| match a.interlock {
            Interlock::Close => None,
            Interlock::Open => Some(format!("axis {} interlock opened by the table", i + 1)),
            Interlock::Fault => Some(format!(
                "axis {} faulted (interlock Fault: a tracking-error trip or drive fault)",
                i + 1
            )),
        })
        .collect();
    (!lost.is_empty()).then(|| lost.join(", "))
}

fn describe(st: &[AxisState; 3]) -> String {
    st.iter()
        .enumerate()
        .map(|(i, a)| {
            format!(
                "axis {} {:?}/{:?} at {:.4} deg, {:.4} deg/s",
                i + 1,
                a.mode,
                a.interlock,
                a.position_deg,
                a.rate_dps
            )
        })
        .collect::<Vec<_>>()
        .join("; ")
}

/// Runs the sequencer and, whatever happens, brings the table to rest afterwards. Returns the run's result
/// and whether the table came to rest; only then is the table's host watchdog disarmed.
pub async fn run_safely(seq: &mut Sequencer<'_>) -> (Result<Vec<StepData>, Stop>, anyhow::Result<()>) {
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
    if let Err(e) = &result {
        seq.event(EventKind::Aborted, None, Some(e.to_string()));
    }
    (result, rest)
}
