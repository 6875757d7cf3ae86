//! The terminal UI's state, [`App`], and its transitions.
//!
//! Everything the screen shows lives here, and it changes only through [`App::on_key`] (a key press) and the
//! `on_*` data events (table state, IMU batches, log lines). Key handling never talks to the table: it
//! returns [`Effect`]s that the event loop hands to the table task, so the state machine is tested without a
//! terminal or a table. Every demand typed into a form is checked against the configured limits here,
//! before any effect is produced; the table task checks it again through [`crate::engine::safety::Supervised`].

use super::procedure::{FitView, ProcView, RunState};
use crate::config::Limits;
use crate::engine::operator::{Prompt, Reply};
use crate::engine::sequencer::SeqEvent;
use nalgebra::Vector3;
use ratatui::crossterm::event::{KeyCode, KeyEvent, KeyEventKind, KeyModifiers};
use ratectl_drivers::bridge::{BridgeStats, ImuSample};
use ratectl_drivers::table::{AxisState, Interlock, Mode};
use ratectl_procedures::model::{Calibration, ErrorModel};
use ratectl_procedures::noise::allan::{self, AllanCurve, TauSpec};
use ratectl_procedures::noise::Channel;
use std::collections::VecDeque;
use std::sync::Arc;

/// An axis rate below this (deg/s) counts as at rest.
pub const REST_DPS: f64 = 1e-6;
/// Largest position demand the form accepts, degrees (the table wraps positions; beyond a turn is a typo).
pub const MAX_POSITION_DEG: f64 = 360.0;
/// Jog steps: a small and a large one, in degrees (position mode) or deg/s (rate mode).
pub const JOG_SMALL: f64 = 1.0;
pub const JOG_LARGE: f64 = 10.0;
/// Log lines kept for the log panel.
pub const LOG_LINES: usize = 500;
/// IMU chart window bounds, seconds.
pub const WINDOW_MIN_S: f64 = 1.0;
pub const WINDOW_MAX_S: f64 = 60.0;

/// The Allan deviation view keeps at most this much static data, seconds of IMU time.
pub const ADEV_BUFFER_S: f64 = 600.0;
/// It is recomputed at most this often, seconds of wall time.
pub const ADEV_PERIOD_S: f64 = 1.0;
/// Fewest static samples before a curve is computed (a few octaves of τ).
pub const ADEV_MIN_SAMPLES: usize = 64;

/// Why the run stops when the operator gives up a re-mount in the TUI (`a` in the re-mount panel).
pub const OPERATOR_ABORT: &str = "the operator aborted in the TUI";

/// IMU channel names, in [`ImuPoint::values`] order.
pub const CHANNELS: [&str; 6] = ratectl_procedures::noise::Channel::NAMES;

/// A command for the table task. Built only from values already checked against the limits.
#[derive(Debug, Clone, PartialEq)]
pub enum TableCmd {
    /// Close (`true`) or open the interlock of one axis: servo on or off.
    Servo {
        axis: u8,
        on: bool,
    },
    SetMode {
        axis: u8,
        mode: Mode,
    },
    Position {
        axis: u8,
        position_deg: f64,
    },
    Rate {
        axis: u8,
        rate_dps: f64,
    },
    ResetFaults,
}

impl std::fmt::Display for TableCmd {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            TableCmd::Servo { axis, on } => write!(f, "servo {} axis {axis}", if *on { "on" } else { "off" }),
            TableCmd::SetMode { axis, mode } => write!(f, "mode {mode} on axis {axis}"),
            TableCmd::Position { axis, position_deg } => write!(f, "position {position_deg}° on axis {axis}"),
            TableCmd::Rate { axis, rate_dps } => write!(f, "rate {rate_dps} deg/s on axis {axis}"),
            TableCmd::ResetFaults => f.write_str("reset faults"),
        }
    }
}

/// What a key press asks the event loop to do.
#[derive(Debug, Clone, PartialEq)]
pub enum Effect {
    /// Send these commands to the table task, in order.
    Send(Vec<TableCmd>),
    /// The priority stop path: every axis to rest, interlocks open. Cancels whatever is pending, and a
    /// running procedure.
    EStop,
    /// Start the procedure (confirmed): lend the table to the sequencer.
    StartProcedure,
    /// Pause (`true`: hold before the next step) or resume the procedure.
    Pause(bool),
    /// Answer the sequencer's re-mount prompt: done (it checks the mount against gravity) or abort.
    Operator(Reply),
}

/// What the table task reports back.
#[derive(Debug, Clone, PartialEq)]
pub enum TableEvent {
    State([AxisState; 3]),
    /// A command was carried out.
    Done(String),
    /// A command failed, or was refused by the safety layer, with the reason.
    Failed {
        what: String,
        error: String,
    },
    /// A queued or running command was cancelled by the E-stop.
    Cancelled(String),
    /// The table link fails (state could not be read).
    LinkError(String),
    /// An entry popped from the table's error queue.
    TableError {
        code: u32,
        text: String,
    },
    /// The E-stop reached the driver `latency_ms` after the key press (interlocks opened).
    EStopSent {
        latency_ms: f64,
    },
    EStopFailed(String),
}

/// The panels Tab moves between.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Panel {
    Axes,
    Imu,
    Procedure,
    Results,
    Log,
}

impl Panel {
    const ALL: [Panel; 5] = [Panel::Axes, Panel::Imu, Panel::Procedure, Panel::Results, Panel::Log];
}

/// Which demand a form asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FormKind {
    Position,
    Rate,
}

/// The small input form for a position or rate demand.
#[derive(Debug, Clone, PartialEq)]
pub struct Form {
    pub kind: FormKind,
    pub axis: u8,
    pub input: String,
    /// Why the last value entered was refused.
    pub error: Option<String>,
}

/// A question on top of everything else.
#[derive(Debug, Clone, PartialEq)]
pub enum Overlay {
    None,
    Help,
    Form(Form),
    /// "Start this motion?": the commands are sent only on `y`.
    Confirm {
        question: String,
        cmds: Vec<TableCmd>,
    },
    /// "The table moves: stop it and quit?"
    ConfirmQuit,
    /// "Start the procedure? It moves the table": started only on `y`.
    ConfirmStart(String),
}

/// E-stop progress.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum EStop {
    Idle,
    /// Asked for; not yet acknowledged by the driver.
    Requested,
    /// Interlocks opened; the axes decelerate.
    Braking {
        latency_ms: f64,
    },
    /// Every axis reports rest after an E-stop.
    AtRest {
        latency_ms: f64,
    },
    Failed,
}

/// One chart point: the mean of one IMU batch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuPoint {
    pub t_s: f64,
    /// gx, gy, gz (deg/s), ax, ay, az (g).
    pub values: [f64; 6],
}

/// The IMU panel's state.
#[derive(Debug, Clone, PartialEq)]
pub struct ImuView {
    pub history: VecDeque<ImuPoint>,
    pub window_s: f64,
    pub shown: [bool; 6],
    pub last: Option<ImuSample>,
    /// The mean of the latest batch, in [`CHANNELS`] order: the readouts (raw and calibrated) show it.
    pub mean: Option<[f64; 6]>,
    pub stats: BridgeStats,
    /// Measured from the frame counter over about one second of wall time.
    pub sample_rate_hz: Option<f64>,
    rate_mark: Option<(f64, u64)>,
    /// Set when the IMU stream ended, with the reason.
    pub failed: Option<String>,
}

impl Default for ImuView {
    fn default() -> Self {
        ImuView {
            history: VecDeque::new(),
            window_s: 10.0,
            shown: [true, true, true, false, false, false],
            last: None,
            mean: None,
            stats: BridgeStats::default(),
            sample_rate_hz: None,
            rate_mark: None,
            failed: None,
        }
    }
}

/// The overlapping Allan deviation of the latest static data (`v` shows it in place of the IMU chart).
///
/// IMU batches are kept (shared, not copied) while the table is known to be at rest, up to
/// [`ADEV_BUFFER_S`] of samples; any motion clears them, since the Allan deviation describes static noise.
/// The curves are computed off the render path: [`App::adev_job`] hands out the data at most once per
/// [`ADEV_PERIOD_S`] while the view is shown, the event loop runs [`AdevJob::run`] on a blocking thread and
/// gives the result back through [`App::on_adev`]; a result for data cleared meanwhile is dropped.
#[derive(Debug, Clone)]
pub struct AdevView {
    pub shown: bool,
    /// The IMU's nominal sample rate: τ = m / rate.
    pub rate_hz: f64,
    batches: VecDeque<Arc<[[f64; 6]]>>,
    /// Samples in `batches`.
    samples: usize,
    /// Bumped by every reset, so a job started before it is recognised.
    generation: u64,
    in_flight: bool,
    last_start_s: Option<f64>,
    /// The latest curves, gx … az, and how many samples they came from.
    pub curves: Option<(Vec<AllanCurve>, usize)>,
    /// Why the static record was last cleared.
    pub reset_reason: Option<String>,
    pub error: Option<String>,
}

impl AdevView {
    pub fn new(rate_hz: f64) -> AdevView {
        AdevView {
            shown: false,
            rate_hz,
            batches: VecDeque::new(),
            samples: 0,
            generation: 0,
            in_flight: false,
            last_start_s: None,
            curves: None,
            reset_reason: None,
            error: None,
        }
    }

    /// Samples of static data kept.
    pub fn samples(&self) -> usize {
        self.samples.min(self.capacity())
    }

    /// The most samples kept: [`ADEV_BUFFER_S`] at the sample rate.
    pub fn capacity(&self) -> usize {
        (ADEV_BUFFER_S * self.rate_hz).max(1.0) as usize
    }

    fn push(&mut self, batch: &[ImuSample]) {
        if batch.is_empty() {
            return;
        }
        let values: Arc<[[f64; 6]]> = batch
            .iter()
            .map(|s| {
                let (g, a) = (s.gyro_dps, s.accel_g);
                [g[0], g[1], g[2], a[0], a[1], a[2]]
            })
            .collect();
        self.samples += values.len();
        self.batches.push_back(values);
        // Whole batches go once the rest still fills the buffer; the job skips the few extra samples.
        let cap = self.capacity();
        while self.batches.front().is_some_and(|b| self.samples - b.len() >= cap) {
            if let Some(b) = self.batches.pop_front() {
                self.samples -= b.len();
            }
        }
    }

    /// Clears the static record (the table moved): the curves go with it.
    pub fn reset(&mut self, why: &str) {
        if self.samples > 0 || self.curves.is_some() {
            self.reset_reason = Some(why.to_string());
        }
        self.batches.clear();
        self.samples = 0;
        self.generation += 1;
        self.curves = None;
        self.error = None;
    }
}

/// The data of one Allan deviation computation: the buffer's batches, shared.
#[derive(Debug)]
pub struct AdevJob {
    generation: u64,
    batches: Vec<Arc<[[f64; 6]]>>,
    /// Leading samples beyond the capacity, left out.
    skip: usize,
    rate_hz: f64,
}

/// What [`AdevJob::run`] gives back to [`App::on_adev`].
#[derive(Debug)]
pub struct AdevResult {
    generation: u64,
    samples: usize,
    outcome: Result<Vec<AllanCurve>, String>,
}

impl AdevJob {
    /// The overlapping Allan deviation (octave τ) of the six channels. Heavy: run it off the UI loop.
    pub fn run(self) -> AdevResult {
        let n: usize = self.batches.iter().map(|b| b.len()).sum::<usize>() - self.skip;
        let mut channels: Vec<Vec<f64>> = (0..6).map(|_| Vec::with_capacity(n)).collect();
        for v in self.batches.iter().flat_map(|b| b.iter()).skip(self.skip) {
            for (c, x) in channels.iter_mut().zip(v) {
                c.push(*x);
            }
        }
        let refs: Vec<(&str, &[f64])> = Channel::ALL
            .iter()
            .map(|c| c.name())
            .zip(channels.iter().map(Vec::as_slice))
            .collect();
        AdevResult {
            generation: self.generation,
            samples: n,
            outcome: allan::oadev_channels(&refs, self.rate_hz, &TauSpec::Octave).map_err(|e| e.to_string()),
        }
    }
}

/// A calibration applied to the live IMU readouts (thesis eq. 5.17/5.18).
#[derive(Debug, Clone, PartialEq)]
pub struct LiveCal {
    /// Where it comes from: the `--calibration` file, or the procedure run that fitted it.
    pub source: String,
    pub model: ErrorModel,
}

/// The compensated readouts: gyro (deg/s) and accel (g).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Calibrated {
    pub gyro_dps: [f64; 3],
    pub accel_g: [f64; 3],
}

/// The whole UI state.
#[derive(Debug, Clone)]
pub struct App {
    pub limits: Limits,
    /// Where the table is connected, for the title.
    pub table_name: String,
    /// The last state read; `None` until the first read.
    pub axes: Option<[AxisState; 3]>,
    /// The table link's last error; cleared by the next good read.
    pub link_error: Option<String>,
    /// Entries popped from the table's error queue, newest last.
    pub faults: VecDeque<String>,
    /// The axis manual control acts on, 1..=3.
    pub axis: u8,
    pub focus: Panel,
    pub overlay: Overlay,
    pub estop: EStop,
    pub imu: ImuView,
    pub log: VecDeque<String>,
    /// The last outcome or refusal, shown above the footer.
    pub status: Option<String>,
    /// Commands sent and not yet answered.
    pub pending: usize,
    pub quit: bool,
    /// The procedure and its results, with `--procedure`.
    pub proc: Option<ProcView>,
    /// The focused panel fills the middle of the screen.
    pub zoom: bool,
    /// Seconds since the UI started (for the ETA).
    pub now_s: f64,
    /// With `--calibration`, or once `u` applied a finished run's fit: the IMU panel shows calibrated values.
    pub calibration: Option<LiveCal>,
    pub adev: AdevView,
    /// The re-mount the sequencer waits for (a table with fewer axes): its panel shows over the screen
    /// whenever no other question does, until Enter (done) or `a` (abort) answers it, or the run ends.
    pub remount: Option<Prompt>,
}

fn is_at_rest(st: &[AxisState; 3]) -> bool {
    st.iter().all(|a| a.rate_dps.abs() < REST_DPS)
}

/// Parses a form value: a finite number, with the reason when it is not one.
pub fn parse_value(input: &str) -> Result<f64, String> {
    let t = input.trim();
    if t.is_empty() {
        return Err("no value entered".into());
    }
    match t.parse::<f64>() {
        Ok(v) if v.is_finite() => Ok(v),
        Ok(v) => Err(format!("{v} is not a finite number")),
        Err(_) => Err(format!("`{t}` is not a number")),
    }
}

impl App {
    pub fn new(limits: Limits, table_name: impl Into<String>) -> App {
        App {
            limits,
            table_name: table_name.into(),
            axes: None,
            link_error: None,
            faults: VecDeque::new(),
            axis: 1,
            focus: Panel::Axes,
            overlay: Overlay::None,
            estop: EStop::Idle,
            imu: ImuView::default(),
            log: VecDeque::new(),
            status: None,
            pending: 0,
            quit: false,
            proc: None,
            zoom: false,
            now_s: 0.0,
            calibration: None,
            adev: AdevView::new(ratectl_procedures::procedure::DEFAULT_SAMPLE_RATE_HZ),
            remount: None,
        }
    }

    /// The IMU's nominal sample rate, for the τ of the Allan deviation view.
    pub fn with_sample_rate(mut self, rate_hz: f64) -> App {
        self.adev = AdevView::new(rate_hz);
        self
    }

    /// The data for the next Allan deviation computation, when one is due at `now_s`: the view is shown,
    /// no computation runs, [`ADEV_PERIOD_S`] has passed since the last one began, and enough static
    /// samples are kept.
    pub fn adev_job(&mut self, now_s: f64) -> Option<AdevJob> {
        let v = &mut self.adev;
        let due = v.last_start_s.is_none_or(|t| now_s - t >= ADEV_PERIOD_S);
        if !v.shown || v.in_flight || !due || v.samples() < ADEV_MIN_SAMPLES {
            return None;
        }
        v.in_flight = true;
        v.last_start_s = Some(now_s);
        Some(AdevJob {
            generation: v.generation,
            batches: v.batches.iter().cloned().collect(),
            skip: v.samples - v.samples(),
            rate_hz: v.rate_hz,
        })
    }

    /// A finished Allan deviation computation.
    pub fn on_adev(&mut self, r: AdevResult) {
        let v = &mut self.adev;
        v.in_flight = false;
        if r.generation != v.generation {
            return;
        }
        match r.outcome {
            Ok(curves) => {
                v.curves = Some((curves, r.samples));
                v.error = None;
            }
            Err(e) => v.error = Some(e),
        }
    }

    /// With a procedure loaded: the procedure and results panels appear.
    pub fn with_procedure(mut self, p: ProcView) -> App {
        self.proc = Some(p);
        self
    }

    /// With a calibration (from `source`, e.g. its file): the IMU panel shows calibrated values too.
    pub fn with_calibration(mut self, cal: &Calibration, source: impl Into<String>) -> App {
        self.calibration = Some(LiveCal {
            source: source.into(),
            model: cal.model(),
        });
        self
    }

    /// The latest batch mean compensated with the calibration in use (eq. 5.17, then 5.18 with the
    /// compensated accel); `None` without a calibration or before the first samples.
    pub fn calibrated(&self) -> Option<Calibrated> {
        let m = &self.calibration.as_ref()?.model;
        let v = self.imu.mean?;
        let accel = m.compensate_accel_g(&Vector3::new(v[3], v[4], v[5]));
        let gyro = m.compensate_gyro_dps(&Vector3::new(v[0], v[1], v[2]), &accel);
        Some(Calibrated {
            gyro_dps: gyro.into(),
            accel_g: accel.into(),
        })
    }

    /// The fit of the finished run, when there is one to apply.
    fn finished_fit(&self) -> Option<(&str, &Calibration)> {
        let p = self.proc.as_ref()?;
        match (&p.run, &p.fit) {
            (RunState::Finished, FitView::Fitted(cal)) => Some((&p.name, cal)),
            _ => None,
        }
    }

    /// `u`: the finished run's fit becomes the calibration of the live readouts.
    fn apply_fit(&mut self) {
        let Some((name, cal)) = self.finished_fit() else {
            self.status = Some("no fit to apply: u applies the fit of a procedure run that finished".into());
            return;
        };
        let source = format!("the fit of this {name} run");
        let model = cal.model();
        self.status = Some(format!("IMU panel: calibrated with {source}"));
        self.calibration = Some(LiveCal { source, model });
    }

    /// True while a procedure holds the table.
    pub fn procedure_active(&self) -> bool {
        self.proc.as_ref().is_some_and(|p| p.run.active())
    }

    pub fn tick(&mut self, now_s: f64) {
        self.now_s = now_s;
    }

    fn panels(&self) -> Vec<Panel> {
        Panel::ALL
            .into_iter()
            .filter(|p| self.proc.is_some() || !matches!(p, Panel::Procedure | Panel::Results))
            .collect()
    }

    fn cycle_focus(&mut self, forward: bool) {
        let ps = self.panels();
        let i = ps.iter().position(|p| *p == self.focus).unwrap_or(0);
        let n = ps.len();
        self.focus = ps[if forward { (i + 1) % n } else { (i + n - 1) % n }];
    }

    /// Why a manual command is refused now, if it is.
    fn manual_refused(&mut self) -> bool {
        if self.procedure_active() {
            self.status = Some("refused: the procedure drives the table (h pauses, a or Space aborts it)".into());
            return true;
        }
        false
    }

    /// A progress event from the sequencer.
    pub fn on_seq(&mut self, ev: SeqEvent) {
        let now = self.now_s;
        if let Some(p) = self.proc.as_mut() {
            match &ev {
                SeqEvent::Flagged(i, why) => {
                    self.status = Some(format!("step {} flagged: {why}; measuring it again", i + 1));
                }
                SeqEvent::Remounted(i) => {
                    self.status = Some(format!(
                        "step {}: re-mount accepted (the IMU sees gravity where the step needs it); the run goes on",
                        i + 1
                    ));
                }
                _ => {}
            }
            p.on_seq(ev, now);
        }
    }

    /// The sequencer asks the operator to re-mount the IMU (again, with the reason, when the last
    /// confirmation was refused): the re-mount panel shows.
    pub fn on_prompt(&mut self, p: Prompt) {
        self.status = Some(match &p.refused {
            Some(why) => format!("step {}: re-mount refused: {why}", p.step),
            None => format!(
                "step {}: re-mount the IMU by hand; the table is at rest with its servo off",
                p.step
            ),
        });
        self.remount = Some(p);
    }

    /// The procedure run has ended (`Err((interrupted, why))` when it stopped early).
    pub fn on_proc_finished(&mut self, outcome: Result<(), (bool, String)>, recording: Option<String>) {
        let now = self.now_s;
        // Nobody waits for an answer any more.
        self.remount = None;
        let Some(p) = self.proc.as_mut() else { return };
        self.status = Some(match &outcome {
            Ok(()) => format!("procedure {} finished: every step done, the table at rest", p.name),
            Err((true, why)) => format!("procedure {} aborted: {why}", p.name),
            Err((false, why)) => format!("procedure {} failed: {why}", p.name),
        });
        let ok = outcome.is_ok();
        p.on_finished(outcome, recording, now);
        if ok {
            self.focus = Panel::Results;
        }
    }

    fn start_procedure(&mut self) -> Vec<Effect> {
        let Some(p) = self.proc.as_ref() else {
            self.status = Some("no procedure loaded: start the TUI with --procedure".into());
            return Vec::new();
        };
        if let Some(why) = &p.refused {
            self.status = Some(format!("refused: {why}"));
            return Vec::new();
        }
        match &p.run {
            RunState::Pausing | RunState::Paused => {
                let p = self.proc.as_mut().map(|p| {
                    p.run = RunState::Running;
                    p.name.clone()
                });
                self.status = Some(format!("resuming {}", p.unwrap_or_default()));
                return vec![Effect::Pause(false)];
            }
            RunState::Starting | RunState::Running => {
                self.status = Some("the procedure is running already".into());
                return Vec::new();
            }
            _ => {}
        }
        if self.pending > 0 {
            self.status = Some("refused: manual commands are still pending".into());
            return Vec::new();
        }
        let mut q = format!(
            "start procedure {} ({} steps)? It servos every axis and moves the table.",
            p.name,
            p.steps.len()
        );
        if p.remounts > 0 {
            q += &format!(
                " It stops {} time(s) at rest, servo off, for the IMU to be re-mounted by hand.",
                p.remounts
            );
        }
        self.overlay = Overlay::ConfirmStart(q);
        Vec::new()
    }

    fn pause_procedure(&mut self) -> Vec<Effect> {
        match self.proc.as_mut() {
            Some(p) if matches!(p.run, RunState::Running | RunState::Starting) => {
                p.run = RunState::Pausing;
                self.status = Some("pausing: the current step finishes, then the run holds (g resumes)".into());
                vec![Effect::Pause(true)]
            }
            _ => {
                self.status = Some("nothing to pause: no procedure runs".into());
                Vec::new()
            }
        }
    }

    /// True while any axis moves (or nothing is known yet about a table that was seen moving).
    pub fn moving(&self) -> bool {
        self.axes.as_ref().is_some_and(|st| !is_at_rest(st))
    }

    fn axis_state(&self, axis: u8) -> Option<&AxisState> {
        self.axes
            .as_ref()
            .and_then(|s| s.get(usize::from(axis).wrapping_sub(1)))
    }

    /// Checks a demand against the limits and the axis state; the error says why it is refused.
    pub fn check_demand(&self, kind: FormKind, axis: u8, value: f64) -> Result<Vec<TableCmd>, String> {
        let i = usize::from(axis).wrapping_sub(1);
        if i >= 3 {
            return Err(format!("axis {axis} does not exist (1..=3)"));
        }
        if !value.is_finite() {
            return Err(format!("{value} is not a finite number"));
        }
        let st = self
            .axis_state(axis)
            .ok_or_else(|| "the table state is not known yet".to_string())?;
        if st.interlock != Interlock::Close {
            return Err(format!(
                "axis {axis} is not servoed (interlock {}): press s first",
                st.interlock
            ));
        }
        let mut cmds = Vec::new();
        match kind {
            FormKind::Rate => {
                let max = self.limits.rate_dps[i];
                if value.abs() > max {
                    return Err(format!(
                        "rate {value} deg/s on axis {axis} exceeds the configured limit ±{max} deg/s"
                    ));
                }
                if st.mode != Mode::Rate {
                    cmds.push(TableCmd::SetMode { axis, mode: Mode::Rate });
                }
                cmds.push(TableCmd::Rate { axis, rate_dps: value });
            }
            FormKind::Position => {
                if value.abs() > MAX_POSITION_DEG {
                    return Err(format!(
                        "position {value}° on axis {axis} is beyond ±{MAX_POSITION_DEG}°"
                    ));
                }
                if st.mode != Mode::Position {
                    cmds.push(TableCmd::SetMode {
                        axis,
                        mode: Mode::Position,
                    });
                }
                cmds.push(TableCmd::Position {
                    axis,
                    position_deg: value,
                });
            }
        }
        Ok(cmds)
    }

    /// Handles one key press. Returns what the event loop must do.
    pub fn on_key(&mut self, key: KeyEvent) -> Vec<Effect> {
        if key.kind == KeyEventKind::Release {
            return Vec::new();
        }
        // The E-stop works from every screen, form and question.
        if key.code == KeyCode::Char(' ') {
            return self.request_estop();
        }
        if key.code == KeyCode::Char('c') && key.modifiers.contains(KeyModifiers::CONTROL) {
            return self.request_quit();
        }
        if self.overlay == Overlay::None && self.remount.is_some() {
            return self.on_remount_key(key);
        }
        match std::mem::replace(&mut self.overlay, Overlay::None) {
            Overlay::Help => {
                // Any key closes the help; only `?`, Esc and q are swallowed.
                if !matches!(key.code, KeyCode::Char('?') | KeyCode::Esc | KeyCode::Char('q')) {
                    return self.on_main_key(key);
                }
                Vec::new()
            }
            Overlay::Form(form) => self.on_form_key(form, key),
            Overlay::Confirm { question, cmds } => match key.code {
                KeyCode::Char('y') | KeyCode::Char('Y') => {
                    self.status = Some(format!("sent: {question}"));
                    self.send(cmds)
                }
                KeyCode::Char('n') | KeyCode::Char('N') | KeyCode::Esc => {
                    self.status = Some("cancelled: nothing sent".into());
                    Vec::new()
                }
                _ => {
                    self.overlay = Overlay::Confirm { question, cmds };
                    Vec::new()
                }
            },
            Overlay::ConfirmStart(q) => match key.code {
                KeyCode::Char('y') | KeyCode::Char('Y') => {
                    if let Some(p) = self.proc.as_mut() {
                        p.reset();
                        p.run = RunState::Starting;
                    }
                    self.estop = EStop::Idle;
                    self.focus = Panel::Procedure;
                    self.status = Some("starting: preparing the table, then the baseline at rest".into());
                    vec![Effect::StartProcedure]
                }
                KeyCode::Char('n') | KeyCode::Char('N') | KeyCode::Esc => {
                    self.status = Some("cancelled: the procedure was not started".into());
                    Vec::new()
                }
                _ => {
                    self.overlay = Overlay::ConfirmStart(q);
                    Vec::new()
                }
            },
            Overlay::ConfirmQuit => match key.code {
                KeyCode::Char('y') | KeyCode::Char('Y') => {
                    self.quit = true;
                    self.request_estop()
                }
                _ => {
                    self.status = Some("quit cancelled".into());
                    Vec::new()
                }
            },
            Overlay::None => self.on_main_key(key),
        }
    }

    /// A key while the re-mount panel shows: Enter confirms, `a` aborts the run; help and quit still work
    /// (the panel comes back when their question closes), and the E-stop is handled before this.
    fn on_remount_key(&mut self, key: KeyEvent) -> Vec<Effect> {
        let step = self.remount.as_ref().map_or(0, |p| p.step);
        match key.code {
            KeyCode::Enter => {
                self.remount = None;
                self.status = Some(format!(
                    "step {step}: re-mount confirmed; checking the IMU against gravity"
                ));
                vec![Effect::Operator(Reply::Done)]
            }
            KeyCode::Char('a') | KeyCode::Char('A') => {
                self.remount = None;
                self.status = Some(format!(
                    "step {step}: re-mount aborted: the run stops, the table stays at rest"
                ));
                vec![Effect::Operator(Reply::Abort(OPERATOR_ABORT.into()))]
            }
            KeyCode::Char('?') => {
                self.overlay = Overlay::Help;
                Vec::new()
            }
            KeyCode::Char('q') => self.request_quit(),
            _ => {
                self.status = Some(format!(
                    "step {step}: the run waits for the re-mount: Enter when it is done, a aborts, Space E-stop"
                ));
                Vec::new()
            }
        }
    }

    fn send(&mut self, cmds: Vec<TableCmd>) -> Vec<Effect> {
        if cmds.is_empty() {
            return Vec::new();
        }
        self.pending += cmds.len();
        vec![Effect::Send(cmds)]
    }

    fn request_estop(&mut self) -> Vec<Effect> {
        self.overlay = Overlay::None;
        // The E-stop ends the run: the re-mount it waited for is moot.
        self.remount = None;
        self.estop = EStop::Requested;
        self.status = Some("E-STOP: bringing every axis to rest, interlocks opening".into());
        vec![Effect::EStop]
    }

    fn request_quit(&mut self) -> Vec<Effect> {
        if self.moving() || self.procedure_active() {
            self.overlay = Overlay::ConfirmQuit;
        } else {
            self.quit = true;
        }
        Vec::new()
    }

    fn confirm(&mut self, question: String, cmds: Vec<TableCmd>) -> Vec<Effect> {
        self.overlay = Overlay::Confirm { question, cmds };
        Vec::new()
    }

    fn on_main_key(&mut self, key: KeyEvent) -> Vec<Effect> {
        match key.code {
            KeyCode::Char('?') => self.overlay = Overlay::Help,
            KeyCode::Char('q') => return self.request_quit(),
            KeyCode::Tab => self.cycle_focus(true),
            KeyCode::BackTab => self.cycle_focus(false),
            KeyCode::Char('z') => self.zoom = !self.zoom,
            KeyCode::Char('g') => return self.start_procedure(),
            KeyCode::Char('h') => return self.pause_procedure(),
            KeyCode::Char('u') => self.apply_fit(),
            KeyCode::Char('v') => {
                self.adev.shown = !self.adev.shown;
                if self.adev.shown {
                    self.focus = Panel::Imu;
                }
            }
            KeyCode::Char('a') if self.proc.is_some() => {
                if self.procedure_active() {
                    return self.request_estop();
                }
                self.status = Some("nothing to abort: no procedure runs".into());
            }
            KeyCode::Up if self.focus == Panel::Results => {
                if let Some(p) = self.proc.as_mut() {
                    p.scroll = p.scroll.saturating_sub(1);
                }
            }
            KeyCode::Down if self.focus == Panel::Results => {
                if let Some(p) = self.proc.as_mut() {
                    p.scroll = (p.scroll + 1).min(40);
                }
            }
            KeyCode::Char('s' | 'm' | 'p' | 'r' | '[' | ']' | '{' | '}' | 'c') if self.manual_refused() => {}
            KeyCode::Char(c @ '1'..='6') if self.focus == Panel::Imu => {
                let i = usize::from(c as u8 - b'1');
                self.imu.shown[i] = !self.imu.shown[i];
            }
            KeyCode::Char('+') | KeyCode::Char('=') if self.focus == Panel::Imu => {
                self.imu.window_s = (self.imu.window_s * 2.0).min(WINDOW_MAX_S);
            }
            KeyCode::Char('-') if self.focus == Panel::Imu => {
                self.imu.window_s = (self.imu.window_s / 2.0).max(WINDOW_MIN_S);
            }
            KeyCode::Char(c @ '1'..='3') => self.axis = c as u8 - b'0',
            KeyCode::Up if self.focus == Panel::Axes => self.axis = if self.axis <= 1 { 3 } else { self.axis - 1 },
            KeyCode::Down if self.focus == Panel::Axes => self.axis = self.axis % 3 + 1,
            KeyCode::Char('s') => return self.toggle_servo(),
            KeyCode::Char('m') => return self.cycle_mode(),
            KeyCode::Char('p') => self.open_form(FormKind::Position),
            KeyCode::Char('r') => self.open_form(FormKind::Rate),
            KeyCode::Char('[') => return self.jog(-JOG_SMALL),
            KeyCode::Char(']') => return self.jog(JOG_SMALL),
            KeyCode::Char('{') => return self.jog(-JOG_LARGE),
            KeyCode::Char('}') => return self.jog(JOG_LARGE),
            KeyCode::Char('c') => return self.send(vec![TableCmd::ResetFaults]),
            _ => {}
        }
        Vec::new()
    }

    fn toggle_servo(&mut self) -> Vec<Effect> {
        let axis = self.axis;
        let Some(st) = self.axis_state(axis) else {
            self.status = Some("refused: the table state is not known yet".into());
            return Vec::new();
        };
        let on = st.interlock != Interlock::Close;
        if on {
            // Servoing on holds the axis where it is: no motion starts, and the E-stop state is left.
            self.estop = EStop::Idle;
        }
        self.send(vec![TableCmd::Servo { axis, on }])
    }

    fn cycle_mode(&mut self) -> Vec<Effect> {
        let axis = self.axis;
        let Some(st) = self.axis_state(axis) else {
            self.status = Some("refused: the table state is not known yet".into());
            return Vec::new();
        };
        if st.interlock != Interlock::Close {
            self.status = Some(format!("refused: axis {axis} is not servoed: press s first"));
            return Vec::new();
        }
        // Entering Position brakes and holds; entering Rate starts at 0 deg/s; Off brakes: none starts motion.
        let mode = match st.mode {
            Mode::Off => Mode::Position,
            Mode::Position => Mode::Rate,
            Mode::Rate => Mode::Off,
            // A table left oscillating (by another program): Position brakes and holds.
            Mode::Synthesis => Mode::Position,
        };
        self.send(vec![TableCmd::SetMode { axis, mode }])
    }

    fn open_form(&mut self, kind: FormKind) {
        self.overlay = Overlay::Form(Form {
            kind,
            axis: self.axis,
            input: String::new(),
            error: None,
        });
    }

    fn jog(&mut self, step: f64) -> Vec<Effect> {
        let axis = self.axis;
        let Some(st) = self.axis_state(axis).copied() else {
            self.status = Some("refused: the table state is not known yet".into());
            return Vec::new();
        };
        let (kind, value) = match st.mode {
            Mode::Rate => (FormKind::Rate, st.rate_dps + step),
            Mode::Position => (FormKind::Position, st.position_deg + step),
            Mode::Off | Mode::Synthesis => {
                self.status = Some(format!("refused: jog needs axis {axis} in Position or Rate mode (m)"));
                return Vec::new();
            }
        };
        let value = (value * 1e6).round() / 1e6;
        match self.check_demand(kind, axis, value) {
            Ok(cmds) if st.rate_dps.abs() < REST_DPS => self.confirm(
                format!("jog axis {axis} to {}: start motion?", describe(kind, value)),
                cmds,
            ),
            Ok(cmds) => {
                self.status = Some(format!("jog axis {axis} to {}", describe(kind, value)));
                self.send(cmds)
            }
            Err(e) => {
                self.status = Some(format!("refused: {e}"));
                Vec::new()
            }
        }
    }

    fn on_form_key(&mut self, mut form: Form, key: KeyEvent) -> Vec<Effect> {
        match key.code {
            KeyCode::Esc => {
                self.status = Some("form cancelled: nothing sent".into());
                return Vec::new();
            }
            KeyCode::Enter => {
                let checked =
                    parse_value(&form.input).and_then(|v| self.check_demand(form.kind, form.axis, v).map(|c| (v, c)));
                match checked {
                    Ok((v, cmds)) => {
                        let q = format!(
                            "command axis {} to {}: start motion?",
                            form.axis,
                            describe(form.kind, v)
                        );
                        return self.confirm(q, cmds);
                    }
                    Err(e) => form.error = Some(e),
                }
            }
            KeyCode::Backspace => {
                form.input.pop();
                form.error = None;
            }
            KeyCode::Char(c) if (c.is_ascii_digit() || "+-.eE".contains(c)) && form.input.len() < 24 => {
                form.input.push(c);
                form.error = None;
            }
            _ => {}
        }
        self.overlay = Overlay::Form(form);
        Vec::new()
    }

    /// A report from the table task.
    pub fn on_table(&mut self, ev: TableEvent) {
        match ev {
            TableEvent::State(st) => {
                self.link_error = None;
                if let EStop::Braking { latency_ms } = self.estop {
                    if is_at_rest(&st) && st.iter().all(|a| a.interlock != Interlock::Close) {
                        self.estop = EStop::AtRest { latency_ms };
                        self.status = Some("E-STOP: every axis at rest, interlocks open".into());
                    }
                }
                if !is_at_rest(&st) {
                    self.adev.reset("the table moved");
                }
                self.axes = Some(st);
            }
            TableEvent::Done(what) => {
                self.pending = self.pending.saturating_sub(1);
                tracing::info!("done: {what}");
            }
            TableEvent::Failed { what, error } => {
                self.pending = self.pending.saturating_sub(1);
                self.status = Some(format!("{what} failed: {error}"));
                tracing::warn!("{what} failed: {error}");
            }
            TableEvent::Cancelled(what) => {
                self.pending = self.pending.saturating_sub(1);
                tracing::warn!("cancelled by the E-stop: {what}");
            }
            TableEvent::LinkError(e) => self.link_error = Some(e),
            TableEvent::TableError { code, text } => {
                let line = format!("table error {code}: {text}");
                tracing::warn!("{line}");
                self.faults.push_back(line);
                while self.faults.len() > 5 {
                    self.faults.pop_front();
                }
            }
            TableEvent::EStopSent { latency_ms } => {
                self.estop = EStop::Braking { latency_ms };
                tracing::warn!("E-stop reached the table driver {latency_ms:.1} ms after the key press");
            }
            TableEvent::EStopFailed(e) => {
                self.estop = EStop::Failed;
                self.status = Some(format!("E-STOP FAILED: {e}; the table's watchdog must stop it"));
            }
        }
    }

    /// A batch of IMU samples arrived at `now_s` (seconds since the UI started).
    pub fn on_imu(&mut self, batch: &[ImuSample], stats: BridgeStats, now_s: f64) {
        self.imu.stats = stats;
        let Some(last) = batch.last() else { return };
        let mut mean = [0.0; 6];
        for s in batch {
            for k in 0..3 {
                mean[k] += s.gyro_dps[k];
                mean[k + 3] += s.accel_g[k];
            }
        }
        let n = batch.len() as f64;
        mean.iter_mut().for_each(|v| *v /= n);
        self.imu.history.push_back(ImuPoint {
            t_s: now_s,
            values: mean,
        });
        while self.imu.history.front().is_some_and(|p| p.t_s < now_s - WINDOW_MAX_S) {
            self.imu.history.pop_front();
        }
        match self.imu.rate_mark {
            None => self.imu.rate_mark = Some((now_s, last.counter)),
            Some((t0, c0)) if now_s - t0 >= 1.0 => {
                self.imu.sample_rate_hz = Some(last.counter.saturating_sub(c0) as f64 / (now_s - t0));
                self.imu.rate_mark = Some((now_s, last.counter));
            }
            Some(_) => {}
        }
        self.imu.last = Some(*last);
        self.imu.mean = Some(mean);
        // Only data known to be static: the table state read and at rest.
        if self.axes.as_ref().is_some_and(is_at_rest) {
            self.adev.push(batch);
        }
    }

    pub fn on_imu_failed(&mut self, why: String) {
        tracing::error!("IMU stream: {why}");
        self.imu.failed = Some(why);
    }

    pub fn on_log(&mut self, line: String) {
        self.log.push_back(line);
        while self.log.len() > LOG_LINES {
            self.log.pop_front();
        }
    }

    /// The keys that apply now, for the footer.
    pub fn context_keys(&self) -> Vec<(&'static str, &'static str)> {
        if self.overlay == Overlay::None && self.remount.is_some() {
            return vec![
                ("Enter", "re-mounted: check it"),
                ("a", "abort the run"),
                ("?", "help"),
                ("q", "quit"),
            ];
        }
        match &self.overlay {
            Overlay::Help => vec![("?/Esc", "close help")],
            Overlay::Form(_) => vec![("0-9 . -", "type value"), ("Enter", "check"), ("Esc", "cancel")],
            Overlay::Confirm { .. } | Overlay::ConfirmQuit | Overlay::ConfirmStart(_) => {
                vec![("y", "yes"), ("n/Esc", "no")]
            }
            Overlay::None => match self.focus {
                Panel::Axes => vec![
                    ("1-3/↑↓", "axis"),
                    ("s", "servo"),
                    ("m", "mode"),
                    ("p", "position"),
                    ("r", "rate"),
                    ("[ ] { }", "jog"),
                    ("c", "clear faults"),
                    ("Tab", "panel"),
                    ("?", "help"),
                    ("q", "quit"),
                ],
                Panel::Imu => {
                    let mut v = if self.adev.shown {
                        vec![("v", "live chart"), ("z", "zoom")]
                    } else {
                        vec![("1-6", "channels"), ("+/-", "window"), ("v", "Allan deviation")]
                    };
                    if self.finished_fit().is_some() {
                        v.push(("u", "apply fit"));
                    }
                    v.extend([("Tab", "panel"), ("?", "help"), ("q", "quit")]);
                    v
                }
                Panel::Procedure | Panel::Results => {
                    let mut v = match self.proc.as_ref().map(|p| &p.run) {
                        Some(RunState::Running | RunState::Starting) => vec![("h", "pause"), ("a", "abort")],
                        Some(RunState::Pausing | RunState::Paused) => vec![("g", "resume"), ("a", "abort")],
                        _ => vec![("g", "start")],
                    };
                    if self.finished_fit().is_some() {
                        v.push(("u", "apply fit to IMU"));
                    }
                    if self.focus == Panel::Results {
                        v.push(("↑↓", "scroll"));
                    }
                    v.extend([("z", "zoom"), ("Tab", "panel"), ("?", "help"), ("q", "quit")]);
                    v
                }
                Panel::Log => vec![("Tab", "panel"), ("?", "help"), ("q", "quit")],
            },
        }
    }
}

/// Every key, for the help overlay.
pub const HELP: &[(&str, &str)] = &[
    (
        "Space",
        "E-STOP: every axis to rest, interlocks open (always, from anywhere)",
    ),
    ("?", "this help"),
    (
        "q / Ctrl-C",
        "quit (asks first while anything moves; stops the table on the way out)",
    ),
    ("Tab / Shift-Tab", "next / previous panel"),
    ("1 2 3, ↑ ↓", "select the axis (axes panel)"),
    ("s", "servo on/off the selected axis (closes/opens its interlock)"),
    ("m", "cycle the mode: Off → Position → Rate → Off"),
    ("p", "position demand form (degrees), checked, then confirmed"),
    (
        "r",
        "rate demand form (deg/s), checked against the limits, then confirmed",
    ),
    (
        "[ ]",
        "jog the selected axis by ∓1° or ∓1 deg/s (confirmed when it starts from rest)",
    ),
    ("{ }", "jog by ∓10"),
    ("g", "start the procedure (confirmed: it moves the table), or resume it"),
    ("h", "pause the procedure: the current step finishes, then it holds"),
    ("a", "abort the procedure: E-stop, every axis to rest"),
    (
        "Enter / a",
        "re-mount panel: done (the mount is checked against gravity) / abort the run",
    ),
    (
        "u",
        "apply the finished run's fit to the live IMU readouts (calibrated row)",
    ),
    ("z", "zoom the focused panel"),
    ("↑ ↓", "results panel: scroll the fit table"),
    ("c", "clear latched table faults"),
    ("1-6", "IMU panel: show/hide gx gy gz ax ay az"),
    ("+ -", "IMU panel: longer / shorter chart window"),
    ("v", "IMU panel: Allan deviation of the static data / live chart"),
    ("Enter / Esc", "form: check and confirm / cancel"),
    ("y / n", "answer a question"),
];

fn describe(kind: FormKind, v: f64) -> String {
    match kind {
        FormKind::Position => format!("{v}°"),
        FormKind::Rate => format!("{v} deg/s"),
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::engine::sequencer::StepPhase;
    use crate::tui::procedure::{FitView, StepState};
    use ratectl_procedures::model::Calibration;

    pub fn key(c: KeyCode) -> KeyEvent {
        KeyEvent::new(c, KeyModifiers::NONE)
    }

    pub fn ch(c: char) -> KeyEvent {
        key(KeyCode::Char(c))
    }

    pub fn axis(mode: Mode, interlock: Interlock, position_deg: f64, rate_dps: f64) -> AxisState {
        AxisState {
            position_deg,
            rate_dps,
            accel_dps2: 0.0,
            mode,
            interlock,
        }
    }

    pub fn idle() -> [AxisState; 3] {
        [axis(Mode::Off, Interlock::Open, 0.0, 0.0); 3]
    }

    pub fn app() -> App {
        let mut a = App::new(Limits::default(), "sim");
        a.on_table(TableEvent::State(idle()));
        a
    }

    fn type_str(a: &mut App, s: &str) -> Vec<Effect> {
        s.chars().flat_map(|c| a.on_key(ch(c))).collect()
    }

    #[test]
    fn rate_beyond_the_limit_is_refused_with_its_reason_and_nothing_is_sent() {
        let mut a = app();
        let mut st = idle();
        st[0] = axis(Mode::Rate, Interlock::Close, 0.0, 0.0);
        a.on_table(TableEvent::State(st));
        assert!(a.on_key(ch('r')).is_empty());
        assert!(type_str(&mut a, "400").is_empty());
        let fx = a.on_key(key(KeyCode::Enter));
        assert!(fx.is_empty(), "{fx:?}");
        let Overlay::Form(f) = &a.overlay else {
            panic!("{:?}", a.overlay)
        };
        let e = f.error.as_deref().unwrap();
        assert!(e.contains("exceeds the configured limit ±300 deg/s"), "{e}");
        assert_eq!(a.pending, 0);
        // Not a number, and not servoed, are refused too.
        a.on_key(key(KeyCode::Backspace));
        a.on_key(key(KeyCode::Backspace));
        a.on_key(key(KeyCode::Backspace));
        type_str(&mut a, "1-");
        assert!(a.on_key(key(KeyCode::Enter)).is_empty());
        let Overlay::Form(f) = &a.overlay else { panic!() };
        assert!(f.error.as_deref().unwrap().contains("`1-` is not a number"), "{f:?}");
        a.on_key(key(KeyCode::Esc));
        a.axis = 2;
        a.on_key(ch('r'));
        type_str(&mut a, "5");
        assert!(a.on_key(key(KeyCode::Enter)).is_empty());
        let Overlay::Form(f) = &a.overlay else { panic!() };
        assert!(f.error.as_deref().unwrap().contains("axis 2 is not servoed"), "{f:?}");
    }

    #[test]
    fn a_rate_demand_is_confirmed_before_it_is_sent() {
        let mut a = app();
        let mut st = idle();
        st[0] = axis(Mode::Off, Interlock::Close, 0.0, 0.0);
        a.on_table(TableEvent::State(st));
        a.on_key(ch('r'));
        type_str(&mut a, "10");
        assert!(a.on_key(key(KeyCode::Enter)).is_empty());
        assert!(matches!(a.overlay, Overlay::Confirm { .. }), "{:?}", a.overlay);
        // Unrelated keys leave the question open; `n` cancels with nothing sent.
        assert!(a.on_key(ch('x')).is_empty());
        assert!(a.on_key(ch('n')).is_empty());
        assert_eq!(a.overlay, Overlay::None);
        a.on_key(ch('r'));
        type_str(&mut a, "10");
        a.on_key(key(KeyCode::Enter));
        let fx = a.on_key(ch('y'));
        assert_eq!(
            fx,
            vec![Effect::Send(vec![
                TableCmd::SetMode {
                    axis: 1,
                    mode: Mode::Rate
                },
                TableCmd::Rate {
                    axis: 1,
                    rate_dps: 10.0
                }
            ])]
        );
        assert_eq!(a.pending, 2);
    }

    #[test]
    fn estop_works_from_every_overlay_and_ends_at_rest() {
        let mut a = app();
        for open in [ch('?'), ch('r'), ch('p')] {
            a.on_key(open);
            assert_ne!(a.overlay, Overlay::None);
            assert_eq!(a.on_key(ch(' ')), vec![Effect::EStop]);
            assert_eq!(a.overlay, Overlay::None);
        }
        assert_eq!(a.estop, EStop::Requested);
        a.on_table(TableEvent::EStopSent { latency_ms: 3.0 });
        let mut st = idle();
        st[0] = axis(Mode::Rate, Interlock::Open, 0.0, 4.0);
        a.on_table(TableEvent::State(st));
        assert_eq!(a.estop, EStop::Braking { latency_ms: 3.0 });
        a.on_table(TableEvent::State(idle()));
        assert_eq!(a.estop, EStop::AtRest { latency_ms: 3.0 });
    }

    #[test]
    fn quitting_asks_first_while_anything_moves() {
        let mut a = app();
        a.on_key(ch('q'));
        assert!(a.quit, "nothing moves: quit at once");
        let mut a = app();
        let mut st = idle();
        st[2] = axis(Mode::Rate, Interlock::Close, 0.0, 20.0);
        a.on_table(TableEvent::State(st));
        a.on_key(ch('q'));
        assert!(!a.quit);
        assert_eq!(a.overlay, Overlay::ConfirmQuit);
        a.on_key(ch('n'));
        assert!(!a.quit);
        a.on_key(ch('q'));
        assert_eq!(
            a.on_key(ch('y')),
            vec![Effect::EStop],
            "quitting while moving stops the table"
        );
        assert!(a.quit);
    }

    #[test]
    fn servo_mode_jog_and_panels() {
        let mut a = app();
        a.on_key(ch('2'));
        assert_eq!(
            a.on_key(ch('s')),
            vec![Effect::Send(vec![TableCmd::Servo { axis: 2, on: true }])]
        );
        // Mode and jog are refused on an axis that is not servoed.
        assert!(a.on_key(ch('m')).is_empty());
        assert!(a.status.as_deref().unwrap().contains("not servoed"));
        let mut st = idle();
        st[1] = axis(Mode::Position, Interlock::Close, 10.0, 0.0);
        a.on_table(TableEvent::State(st));
        assert_eq!(
            a.on_key(ch('m')),
            vec![Effect::Send(vec![TableCmd::SetMode {
                axis: 2,
                mode: Mode::Rate
            }])]
        );
        // A jog from rest asks first; while moving it is sent at once.
        assert!(a.on_key(ch(']')).is_empty());
        let Overlay::Confirm { cmds, .. } = &a.overlay else {
            panic!("{:?}", a.overlay)
        };
        assert_eq!(
            cmds,
            &vec![TableCmd::Position {
                axis: 2,
                position_deg: 11.0
            }]
        );
        a.on_key(ch('n'));
        st[1] = axis(Mode::Rate, Interlock::Close, 10.0, 5.0);
        a.on_table(TableEvent::State(st));
        assert_eq!(
            a.on_key(ch('}')),
            vec![Effect::Send(vec![TableCmd::Rate {
                axis: 2,
                rate_dps: 15.0
            }])]
        );
        st[1].rate_dps = 295.0;
        a.on_table(TableEvent::State(st));
        assert!(a.on_key(ch('}')).is_empty(), "jog beyond the limit");
        assert!(a.status.as_deref().unwrap().contains("exceeds the configured limit"));
        // Tab cycles panels; digits toggle IMU channels only in the IMU panel.
        a.on_key(key(KeyCode::Tab));
        assert_eq!(a.focus, Panel::Imu);
        a.on_key(ch('4'));
        assert!(a.imu.shown[3]);
        assert_eq!(a.axis, 2);
        a.on_key(ch('-'));
        assert_eq!(a.imu.window_s, 5.0);
        a.on_key(key(KeyCode::Tab));
        a.on_key(key(KeyCode::Tab));
        assert_eq!(a.focus, Panel::Axes);
        a.on_key(key(KeyCode::BackTab));
        assert_eq!(a.focus, Panel::Log);
    }

    #[test]
    fn imu_batches_fill_the_chart_and_measure_the_rate() {
        let mut a = app();
        let sample = |counter| ImuSample {
            counter,
            gyro_dps: [1.0, 2.0, 3.0],
            accel_g: [0.0, 0.0, 1.0],
            temp_c: 20.0,
            diag: 0,
            mag_ut: None,
        };
        for i in 0..=200u64 {
            let batch: Vec<_> = (0..10).map(|k| sample(i * 10 + k)).collect();
            a.on_imu(&batch, BridgeStats::default(), i as f64 * 0.01);
        }
        let rate = a.imu.sample_rate_hz.unwrap();
        assert!((rate - 1000.0).abs() < 20.0, "{rate}");
        assert_eq!(a.imu.history.len(), 201);
        assert_eq!(a.imu.history.back().unwrap().values, [1.0, 2.0, 3.0, 0.0, 0.0, 1.0]);
        // Points older than the longest window are dropped.
        a.on_imu(&[sample(5000)], BridgeStats::default(), 100.0);
        assert_eq!(a.imu.history.len(), 1);
    }

    /// A procedure of 6 static steps (±x, ±y, ±z up) and 6 rate steps (±50 deg/s about each IMU axis).
    pub fn twelve_steps() -> ratectl_procedures::procedure::Procedure {
        let mut t = String::from("name = \"twelve\"\ndwell_samples = 50\n");
        for up in [
            "[1, 0, 0]",
            "[-1, 0, 0]",
            "[0, 1, 0]",
            "[0, -1, 0]",
            "[0, 0, 1]",
            "[0, 0, -1]",
        ] {
            t += &format!("[[step]]\nimu_up = {up}\n");
        }
        for up in ["[1, 0, 0]", "[0, 1, 0]", "[0, 0, 1]"] {
            for r in [50, -50] {
                t += &format!("[[step]]\nimu_up = {up}\nrate_dps = {r}\n");
            }
        }
        let ctx = crate::config::Config::default().context();
        ratectl_procedures::procedure::Procedure::from_toml(&t, "twelve.toml", &ctx).unwrap()
    }

    /// Exact dwell data of step `i` for `cal`: what a noise-free IMU with that calibration reads.
    pub fn step_data(
        p: &ratectl_procedures::procedure::Procedure,
        i: usize,
        cal: &ratectl_procedures::model::Calibration,
    ) -> ratectl_procedures::estimate::fit::StepData {
        let s = &p.steps[i];
        let m = cal.model();
        let f = m.accel_output_g(&s.specific_force_g);
        let w = m.gyro_output_dps(&s.angular_rate_dps, &s.specific_force_g);
        ratectl_procedures::estimate::fit::StepData {
            index: s.index,
            kind: s.kind,
            specific_force_g: s.specific_force_g,
            angular_rate_dps: s.angular_rate_dps,
            first_sample: 1000 * i as u64,
            stats: ratectl_procedures::estimate::dwell::DwellStats::constant(w.into(), f.into(), 10),
        }
    }

    pub fn proc_app() -> App {
        let p = twelve_steps();
        let truth = ratectl_procedures::model::Calibration::thesis_table6();
        let mut a = app().with_procedure(ProcView::new(&p, Some(truth)));
        a.focus = Panel::Procedure;
        a
    }

    #[test]
    fn starting_a_procedure_needs_confirmation() {
        let mut a = proc_app();
        assert!(a.on_key(ch('g')).is_empty(), "g only asks");
        assert!(matches!(&a.overlay, Overlay::ConfirmStart(q) if q.contains("start procedure twelve (12 steps)")));
        // Other keys leave the question open; n cancels with nothing started.
        assert!(a.on_key(ch('x')).is_empty());
        assert!(matches!(a.overlay, Overlay::ConfirmStart(_)));
        assert!(a.on_key(ch('n')).is_empty());
        assert_eq!(a.overlay, Overlay::None);
        assert_eq!(a.proc.as_ref().unwrap().run, RunState::Ready);
        a.on_key(ch('g'));
        assert_eq!(a.on_key(ch('y')), vec![Effect::StartProcedure]);
        assert_eq!(a.proc.as_ref().unwrap().run, RunState::Starting);
        assert!(a.procedure_active());
        // Not while commands are pending.
        let mut b = proc_app();
        b.pending = 1;
        assert!(b.on_key(ch('g')).is_empty());
        assert_eq!(b.overlay, Overlay::None);
        assert!(b.status.as_deref().unwrap().contains("pending"));
        // Without --procedure, g explains.
        let mut c = app();
        assert!(c.on_key(ch('g')).is_empty());
        assert!(c.status.as_deref().unwrap().contains("--procedure"));
    }

    /// The first re-mount of six-position on a single-axis table, as the sequencer asks it.
    pub fn remount_prompt(refused: Option<&str>) -> Prompt {
        Prompt {
            step: 4,
            instruction: "turn the cube so that the IMU's +x axis points up and its -z axis towards the platter's \
                          0° mark"
                .into(),
            refused: refused.map(str::to_string),
        }
    }

    /// A run started and waiting, before step 4, for the operator to re-mount the IMU.
    pub fn app_waiting_for_a_remount() -> App {
        let mut a = proc_app();
        a.proc.as_mut().unwrap().remounts = 5;
        a.on_key(ch('g'));
        let Overlay::ConfirmStart(q) = &a.overlay else {
            panic!("{:?}", a.overlay)
        };
        assert!(
            q.contains("It stops 5 time(s) at rest, servo off, for the IMU to be re-mounted by hand"),
            "{q}"
        );
        assert_eq!(a.on_key(ch('y')), vec![Effect::StartProcedure]);
        a.on_seq(SeqEvent::Started);
        a.on_seq(SeqEvent::StepStarted(3));
        let p = remount_prompt(None);
        a.on_seq(SeqEvent::Operator(3, p.instruction.clone(), None));
        a.on_prompt(p);
        a
    }

    #[test]
    fn a_remount_prompt_shows_its_panel_and_enter_answers_done() {
        let mut a = app_waiting_for_a_remount();
        assert_eq!(a.remount, Some(remount_prompt(None)));
        assert_eq!(a.proc.as_ref().unwrap().steps[3].state, StepState::Remounting);
        let st = a.status.clone().unwrap();
        assert!(st.contains("step 4: re-mount the IMU by hand"), "{st}");
        assert_eq!(a.context_keys()[0], ("Enter", "re-mounted: check it"));
        // Other keys answer nothing, and no manual command gets through: the panel stays.
        for k in ['s', 'r', 'g', 'h', 'x'] {
            assert!(a.on_key(ch(k)).is_empty(), "{k}");
        }
        assert_eq!(a.overlay, Overlay::None);
        assert_eq!(a.remount, Some(remount_prompt(None)));
        assert!(a.status.as_deref().unwrap().contains("Enter when it is done"));
        assert_eq!(a.on_key(key(KeyCode::Enter)), vec![Effect::Operator(Reply::Done)]);
        assert_eq!(a.remount, None);
        assert!(a
            .status
            .as_deref()
            .unwrap()
            .contains("checking the IMU against gravity"));
        // A second Enter is a main-screen key again: it answers nothing.
        assert!(a.on_key(key(KeyCode::Enter)).is_empty());
        // Accepted: the step goes on.
        a.on_seq(SeqEvent::Remounted(3));
        assert_eq!(a.proc.as_ref().unwrap().steps[3].state, StepState::Moving);
        assert!(a.status.as_deref().unwrap().contains("step 4: re-mount accepted"));
    }

    #[test]
    fn a_refused_remount_is_asked_again_with_the_reason_and_a_aborts_the_run() {
        let mut a = app_waiting_for_a_remount();
        assert_eq!(a.on_key(key(KeyCode::Enter)), vec![Effect::Operator(Reply::Done)]);
        let why = "+y is up, expected +x (90.0° from the expected direction, more than 1°)";
        a.on_prompt(remount_prompt(Some(why)));
        assert_eq!(a.remount.as_ref().and_then(|p| p.refused.as_deref()), Some(why));
        assert_eq!(
            a.status.as_deref(),
            Some(format!("step 4: re-mount refused: {why}").as_str())
        );
        assert_eq!(
            a.on_key(ch('a')),
            vec![Effect::Operator(Reply::Abort(OPERATOR_ABORT.into()))]
        );
        assert_eq!(OPERATOR_ABORT, "the operator aborted in the TUI");
        assert_eq!(a.remount, None);
        assert!(a.procedure_active(), "the sequencer ends the run");
        a.on_proc_finished(
            Err((
                false,
                "step 4: the re-mount was not confirmed: the operator aborted in the TUI".into(),
            )),
            None,
        );
        assert!(matches!(&a.proc.as_ref().unwrap().run, RunState::Failed(w) if w.contains("aborted in the TUI")));
        assert_eq!(a.proc.as_ref().unwrap().steps[3].state, StepState::Pending);
    }

    #[test]
    fn the_estop_works_while_the_remount_panel_shows_and_quit_asks_over_it() {
        let mut a = app_waiting_for_a_remount();
        // Quitting asks first (a run holds the table); staying brings the panel back.
        assert!(a.on_key(ch('q')).is_empty());
        assert_eq!(a.overlay, Overlay::ConfirmQuit);
        assert!(a.on_key(ch('n')).is_empty());
        assert_eq!(a.overlay, Overlay::None);
        assert!(a.remount.is_some());
        // Help too, and Enter there does not answer the prompt.
        a.on_key(ch('?'));
        assert_eq!(a.overlay, Overlay::Help);
        assert!(a.on_key(key(KeyCode::Esc)).is_empty());
        assert!(a.remount.is_some());
        assert_eq!(a.on_key(ch(' ')), vec![Effect::EStop]);
        assert_eq!(a.remount, None, "the E-stop ends the run: nothing to answer");
        assert_eq!(a.estop, EStop::Requested);
        // A run that ends while the panel shows takes it away.
        let mut b = app_waiting_for_a_remount();
        b.on_proc_finished(Err((true, "E-stop".into())), None);
        assert_eq!(b.remount, None);
    }

    #[test]
    fn a_procedure_this_table_cannot_run_is_refused_with_the_reason() {
        let why = "procedure 'six-position' on this 1-axis table re-mounts the IMU by hand 5 time(s), first before \
                   step 4: describe the cube fixture in the station configuration's [cube]";
        let mut a = proc_app();
        a.proc = a.proc.map(|p| p.with_refusal(Some(why.into())));
        assert!(a.on_key(ch('g')).is_empty());
        assert_eq!(a.overlay, Overlay::None, "no start question");
        assert_eq!(a.status, Some(format!("refused: {why}")));
        assert_eq!(a.proc.as_ref().unwrap().run, RunState::Ready);
    }

    #[test]
    fn manual_commands_are_refused_while_the_procedure_runs() {
        let mut a = proc_app();
        let mut st = idle();
        st[0] = axis(Mode::Rate, Interlock::Close, 0.0, 5.0);
        a.on_table(TableEvent::State(st));
        a.on_key(ch('g'));
        a.on_key(ch('y'));
        a.on_seq(SeqEvent::Started);
        for k in ['s', 'm', 'p', 'r', '[', ']', '{', '}', 'c'] {
            a.status = None;
            assert!(a.on_key(ch(k)).is_empty(), "{k} sent something");
            assert_eq!(a.overlay, Overlay::None, "{k} opened {:?}", a.overlay);
            assert!(
                a.status
                    .as_deref()
                    .unwrap()
                    .contains("refused: the procedure drives the table"),
                "{k}: {:?}",
                a.status
            );
        }
        assert_eq!(a.pending, 0);
        // The E-stop always works, and so does abort (the same path).
        assert_eq!(a.on_key(ch('a')), vec![Effect::EStop]);
        assert_eq!(a.on_key(ch(' ')), vec![Effect::EStop]);
        // Quitting asks first while the procedure runs.
        a.on_key(ch('q'));
        assert_eq!(a.overlay, Overlay::ConfirmQuit);
        a.on_key(ch('n'));
        // Once it ended, manual control is back.
        a.on_proc_finished(Err((true, "E-stop".into())), None);
        assert!(matches!(a.proc.as_ref().unwrap().run, RunState::Aborted(_)));
        assert!(!a.procedure_active());
        assert_eq!(
            a.on_key(ch('s')),
            vec![Effect::Send(vec![TableCmd::Servo { axis: 1, on: false }])]
        );
    }

    #[test]
    fn pause_and_resume() {
        let mut a = proc_app();
        assert!(a.on_key(ch('h')).is_empty(), "nothing to pause before the start");
        a.on_key(ch('g'));
        a.on_key(ch('y'));
        a.on_seq(SeqEvent::Started);
        a.on_seq(SeqEvent::StepStarted(0));
        assert_eq!(a.on_key(ch('h')), vec![Effect::Pause(true)]);
        let p = a.proc.as_ref().unwrap();
        assert_eq!(p.run, RunState::Pausing, "the current step finishes first");
        assert_eq!(p.steps[0].state, StepState::Moving);
        a.on_seq(SeqEvent::StepDone(
            0,
            step_data(&twelve_steps(), 0, &Calibration::thesis_table6()),
        ));
        a.on_seq(SeqEvent::Holding(1));
        let p = a.proc.as_ref().unwrap();
        assert_eq!(p.run, RunState::Paused);
        assert_eq!(p.steps[0].state, StepState::Done);
        assert_eq!(p.steps[1].state, StepState::Pending);
        assert!(a.procedure_active(), "paused still holds the table");
        assert!(a.on_key(ch('r')).is_empty(), "manual commands are refused while paused");
        assert_eq!(a.on_key(ch('g')), vec![Effect::Pause(false)]);
        assert_eq!(a.proc.as_ref().unwrap().run, RunState::Running);
        a.on_seq(SeqEvent::Resumed);
        assert_eq!(a.proc.as_ref().unwrap().run, RunState::Running);
        assert!(a.on_key(ch('g')).is_empty(), "running already");
    }

    #[test]
    fn step_states_follow_the_sequencer_and_the_fit_fills_in() {
        let p = twelve_steps();
        let truth = Calibration::thesis_table6();
        let mut a = proc_app();
        a.on_key(ch('g'));
        a.on_key(ch('y'));
        a.tick(10.0);
        a.on_seq(SeqEvent::Started);
        let state = |a: &App, i: usize| a.proc.as_ref().unwrap().steps[i].state.clone();
        a.on_seq(SeqEvent::StepStarted(0));
        assert_eq!(state(&a, 0), StepState::Moving);
        assert_eq!(a.proc.as_ref().unwrap().current, Some(0));
        a.on_seq(SeqEvent::Phase(0, StepPhase::Settling));
        assert_eq!(state(&a, 0), StepState::Settling);
        a.on_seq(SeqEvent::Phase(0, StepPhase::Dwelling));
        assert_eq!(state(&a, 0), StepState::Dwelling);
        // A flagged step stays flagged until its new dwell starts.
        a.on_seq(SeqEvent::Flagged(0, "the table left the target".into()));
        assert_eq!(state(&a, 0), StepState::Flagged("the table left the target".into()));
        assert!(a.status.as_deref().unwrap().contains("step 1 flagged"));
        a.on_seq(SeqEvent::Phase(0, StepPhase::Moving));
        a.on_seq(SeqEvent::Phase(0, StepPhase::Settling));
        assert!(matches!(state(&a, 0), StepState::Flagged(_)));
        a.on_seq(SeqEvent::Phase(0, StepPhase::Dwelling));
        assert_eq!(state(&a, 0), StepState::Dwelling);
        a.tick(12.0);
        a.on_seq(SeqEvent::StepDone(0, step_data(&p, 0, &truth)));
        let v = a.proc.as_ref().unwrap();
        assert_eq!((v.steps[0].state.clone(), v.steps[0].flags), (StepState::Done, 1));
        assert_eq!(v.fit, FitView::Needs { statics: 3, rates: 5 });
        assert_eq!(v.eta_s(12.0), Some(2.0 * 11.0), "2 s per step, 11 to go");
        for i in 1..12 {
            a.on_seq(SeqEvent::StepStarted(i));
            a.on_seq(SeqEvent::StepDone(i, step_data(&p, i, &truth)));
            let v = a.proc.as_ref().unwrap();
            let need = match i + 1 {
                n if n < 6 => Some((4usize.saturating_sub(n), 5)),
                n if n < 11 => Some((0, 5 - (n - 6))),
                _ => None,
            };
            match (need, &v.fit) {
                // 5 rate steps, but only one about z: enough by count, still rank deficient, and said so.
                (None, FitView::Failed(why)) if i + 1 == 11 => assert!(why.contains("rank deficient"), "{why}"),
                (Some((s, r)), FitView::Needs { statics, rates }) => assert_eq!((*statics, *rates), (s, r), "{i}"),
                (None, FitView::Fitted(cal)) => {
                    for ((n, e), (_, t)) in cal.named_values().iter().zip(truth.named_values()) {
                        assert!((e - t).abs() <= 1e-6 * t.abs().max(1.0), "{n}: {e} vs {t}");
                    }
                }
                (need, fit) => panic!("after {} steps: expected {need:?}, got {fit:?}", i + 1),
            }
        }
        a.on_proc_finished(Ok(()), Some("r.mcap (closed, readable)".into()));
        let v = a.proc.as_ref().unwrap();
        assert_eq!(v.run, RunState::Finished);
        let ver = v.verification.expect("the verification after the run");
        assert_eq!(ver.steps, 12);
        assert!(ver.accelerometer.after.rms_mg.iter().all(|x| *x < 1e-6), "{ver:?}");
        assert_eq!(a.focus, Panel::Results, "the results come to the front");
        assert!(!a.procedure_active());
    }

    fn sample(gyro_dps: [f64; 3], accel_g: [f64; 3]) -> ImuSample {
        ImuSample {
            counter: 0,
            gyro_dps,
            accel_g,
            temp_c: 25.0,
            diag: 0,
            mag_ut: None,
        }
    }

    #[test]
    fn calibrated_readouts_are_the_compensated_means_of_the_latest_batch() {
        let cal = Calibration::thesis_table6();
        let mut a = app().with_calibration(&cal, "cal.json");
        assert_eq!(a.calibrated(), None, "no samples yet");
        let batch = [
            sample([1.5, 2.0, 3.0], [0.1, 0.2, 1.0]),
            sample([3.5, -2.0, 5.0], [0.3, 0.0, 1.1]),
        ];
        a.on_imu(&batch[..1], BridgeStats::default(), 0.0);
        a.on_imu(&batch, BridgeStats::default(), 0.1);
        // The raw means of the latest batch, compensated here from the model: eq. 5.17, then 5.18.
        let m = cal.model();
        let raw_g = Vector3::new(2.5, 0.0, 4.0);
        let raw_a = Vector3::new(0.2, 0.1, 1.05);
        let acc = m.compensate_accel_g(&raw_a);
        let gyro = m.compensate_gyro_dps(&raw_g, &acc);
        let c = a.calibrated().unwrap();
        for k in 0..3 {
            assert!((c.accel_g[k] - acc[k]).abs() < 1e-12, "accel {k}: {c:?} vs {acc}");
            assert!((c.gyro_dps[k] - gyro[k]).abs() < 1e-12, "gyro {k}: {c:?} vs {gyro}");
        }
        // Not the identity: the thesis biases (about 1 deg/s, 0.35 g) come off.
        assert!((c.gyro_dps[0] - raw_g[0]).abs() > 0.5 && (c.accel_g[0] - raw_a[0]).abs() > 0.3);
        let mean = a.imu.mean.unwrap();
        assert!(
            (mean[0] - 2.5).abs() < 1e-12 && (mean[5] - 1.05).abs() < 1e-12,
            "{mean:?}"
        );
        // Without a calibration there is nothing calibrated to show.
        let mut b = app();
        b.on_imu(&batch, BridgeStats::default(), 0.0);
        assert_eq!(b.calibrated(), None);
    }

    #[test]
    fn u_applies_the_fit_of_a_finished_run_to_the_live_readouts() {
        let p = twelve_steps();
        let truth = Calibration::thesis_table6();
        let mut a = proc_app();
        assert!(a.on_key(ch('u')).is_empty());
        assert!(a.calibration.is_none());
        assert!(
            a.status.as_deref().unwrap().starts_with("no fit to apply"),
            "{:?}",
            a.status
        );
        a.on_key(ch('g'));
        a.on_key(ch('y'));
        a.on_seq(SeqEvent::Started);
        for i in 0..12 {
            a.on_seq(SeqEvent::StepStarted(i));
            a.on_seq(SeqEvent::StepDone(i, step_data(&p, i, &truth)));
        }
        // Fitted, but the run has not finished: not yet.
        a.on_key(ch('u'));
        assert!(a.calibration.is_none());
        assert!(!a.context_keys().contains(&("u", "apply fit to IMU")));
        a.on_proc_finished(Ok(()), None);
        assert!(a.context_keys().contains(&("u", "apply fit to IMU")));
        assert!(a.on_key(ch('u')).is_empty(), "no table command");
        let c = a.calibration.as_ref().expect("the fit applied");
        assert_eq!(c.source, "the fit of this twelve run");
        for ((n, e), (_, t)) in c.model.calibration().named_values().iter().zip(truth.named_values()) {
            assert!((e - t).abs() <= 1e-6 * t.abs().max(1.0), "{n}: {e} vs {t}");
        }
        a.on_imu(&[sample([1.0, 2.0, 3.0], [0.0, 0.0, 1.0])], BridgeStats::default(), 0.0);
        assert!(a.calibrated().is_some());
    }

    /// `n` samples from counter `start` of deterministic white noise (a 64-bit LCG, uniform ±0.5·scale)
    /// about gyro 0 deg/s and accel (0, 0, 1) g.
    pub fn noise(start: u64, n: usize, gyro_scale: f64, accel_scale: f64) -> Vec<ImuSample> {
        let mut state = start
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let mut u = move || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        (0..n as u64)
            .map(|i| ImuSample {
                counter: start + i,
                gyro_dps: [u() * gyro_scale, u() * gyro_scale, u() * gyro_scale],
                accel_g: [u() * accel_scale, u() * accel_scale, 1.0 + u() * accel_scale],
                temp_c: 25.0,
                diag: 0,
                mag_ut: None,
            })
            .collect()
    }

    /// Feeds `batches` batches of `n` noise samples at rest.
    pub fn feed(a: &mut App, batches: usize, n: usize) {
        for b in 0..batches {
            let t = b as f64 * 0.1;
            a.on_imu(&noise((b * n) as u64, n, 0.01, 0.001), BridgeStats::default(), t);
        }
    }

    #[test]
    fn the_static_record_is_cleared_when_the_table_moves() {
        let mut a = app().with_sample_rate(100.0);
        a.on_table(TableEvent::State(idle()));
        feed(&mut a, 5, 20);
        assert_eq!(a.adev.samples(), 100);
        assert_eq!(a.adev.reset_reason, None);
        // Any axis turning clears it, and nothing is kept while it turns.
        let mut st = idle();
        st[2] = axis(Mode::Rate, Interlock::Close, 0.0, 5.0);
        a.on_table(TableEvent::State(st));
        assert_eq!(a.adev.samples(), 0);
        assert_eq!(a.adev.reset_reason.as_deref(), Some("the table moved"));
        feed(&mut a, 2, 20);
        assert_eq!(a.adev.samples(), 0);
        // At rest again it starts over.
        a.on_table(TableEvent::State(idle()));
        feed(&mut a, 3, 20);
        assert_eq!(a.adev.samples(), 60);
        // Before the table state is known nothing counts as static.
        let mut b = App::new(Limits::default(), "sim");
        feed(&mut b, 3, 20);
        assert_eq!(b.adev.samples(), 0);
    }

    #[test]
    fn a_result_for_data_cleared_meanwhile_is_dropped() {
        let mut a = app().with_sample_rate(100.0);
        a.on_table(TableEvent::State(idle()));
        a.on_key(ch('v'));
        feed(&mut a, 5, 20);
        let job = a.adev_job(0.0).expect("due");
        let mut st = idle();
        st[0] = axis(Mode::Rate, Interlock::Close, 0.0, 1.0);
        a.on_table(TableEvent::State(st));
        a.on_adev(job.run());
        assert!(a.adev.curves.is_none());
        // The next job is handed out once there is data again.
        a.on_table(TableEvent::State(idle()));
        feed(&mut a, 5, 20);
        assert!(a.adev_job(1.0).is_some());
    }

    #[test]
    fn the_allan_deviation_is_computed_at_most_once_a_second_and_only_while_shown() {
        let mut a = app().with_sample_rate(100.0);
        a.on_table(TableEvent::State(idle()));
        feed(&mut a, 2, 20);
        assert!(a.adev_job(0.0).is_none(), "hidden");
        a.on_key(ch('v'));
        assert!(a.adev.shown && a.focus == Panel::Imu);
        assert!(a.adev_job(0.0).is_none(), "40 samples are too few");
        feed(&mut a, 3, 20);
        let job = a.adev_job(0.0).expect("due");
        assert!(a.adev_job(0.5).is_none(), "one at a time");
        a.on_adev(job.run());
        assert!(a.adev_job(0.9).is_none(), "not before a second has passed");
        let (curves, n) = a.adev.curves.clone().unwrap();
        assert_eq!(n, 100);
        assert_eq!(curves.len(), 6);
        // Octave τ at 100 Hz: m = 1, 2, 4, … while 2m ≤ N − 1.
        let ms: Vec<usize> = curves[0].points.iter().map(|p| p.m).collect();
        assert_eq!(ms, [1, 2, 4, 8, 16, 32]);
        assert_eq!(curves[0].points[0].tau_s, 0.01);
        assert!(a.adev_job(1.0).is_some());
        a.on_key(ch('v'));
        assert!(!a.adev.shown);
    }

    #[test]
    fn the_record_keeps_the_latest_ten_minutes() {
        // At 1 Hz the record holds 600 samples: the job takes exactly the latest 600.
        let mut a = app().with_sample_rate(1.0);
        a.on_table(TableEvent::State(idle()));
        a.on_key(ch('v'));
        feed(&mut a, 13, 50);
        assert_eq!(a.adev.samples(), 600);
        let r = a.adev_job(0.0).unwrap().run();
        a.on_adev(r);
        let (curves, n) = a.adev.curves.clone().unwrap();
        assert_eq!(n, 600);
        let latest: Vec<f64> = (0..13)
            .flat_map(|b| noise(b * 50, 50, 0.01, 0.001))
            .skip(650 - 600)
            .map(|s| s.gyro_dps[1])
            .collect();
        let expected = allan::deviation(&latest, 1.0, &TauSpec::Octave, allan::Deviation::Oadev).unwrap();
        assert_eq!(curves[1], expected);
    }
}
