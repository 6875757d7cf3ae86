//! What an unattended `ratectl run` tells the world while it runs and when it ends: a progress bar on a
//! terminal's stderr (step k of N, phase, ETA), `--events jsonl` (one JSON event per line on stdout, for lab
//! automation), and the run report written next to the recording whatever the outcome.
//!
//! The sequencer's [`SeqEvent`]s drive it: a task consumes them, draws the bar, writes the events and
//! keeps what the report needs (flagged steps, health alarms, dwells). `run` only tells it when the recording
//! opens, what the result was, and hands it the run's `Result` at the end ([`RunOutput::finish`]).

use crate::engine::recorder::RecorderHandle;
use crate::engine::sequencer::{SeqEvent, StepPhase, Stop};
use crate::output::report::{self, ReportFaults, ReportStepNote, RunReport};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use ratectl_drivers::bridge::BridgeStats;
use ratectl_procedures::procedure::Procedure;
use serde::Serialize;
use std::collections::BTreeSet;
use std::io::{IsTerminal as _, Write as _};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Mutex;
use std::time::{Duration, Instant, SystemTime};
use tokio::sync::mpsc;

/// `run --events FORMAT`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum EventsFormat {
    /// One JSON object per line on stdout, flushed per line.
    Jsonl,
}

/// One event of `--events jsonl`. Every line also carries `elapsed_s`, wall seconds since `ratectl run`
/// started. `k` is the step's 1-based position in the run's order, `n` the procedure's step count, `index`
/// the procedure's own step index (they differ with `--optimize-order`).
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum Event {
    RunStart {
        procedure: String,
        analysis: ratectl_procedures::procedure::Analysis,
        steps: usize,
        recording: PathBuf,
        /// The predicted duration in table time (`timing::schedule`, as `--dry-run` gives it), s.
        estimated_duration_s: Option<f64>,
        /// The same in wall time: divided by the simulator's time scale, s.
        estimated_wall_s: Option<f64>,
        /// UTC, RFC 3339.
        started: String,
    },
    StepStart {
        k: usize,
        n: usize,
        index: u32,
        label: String,
        /// A step measured once more at the end of the run because the fit flagged it.
        remeasure: bool,
    },
    Phase {
        k: usize,
        n: usize,
        index: u32,
        /// "moving", "settling" or "dwelling".
        phase: &'static str,
    },
    StepDone {
        k: usize,
        n: usize,
        index: u32,
        dwell_samples: u64,
        /// The dwell's first IMU sample counter.
        first_sample: u64,
    },
    Flagged {
        k: usize,
        n: usize,
        index: u32,
        reason: String,
    },
    Alarm {
        k: usize,
        n: usize,
        index: u32,
        message: String,
    },
    /// Paused before step k.
    Holding {
        k: usize,
        n: usize,
        index: u32,
    },
    Resumed,
    /// Before step k the operator is asked to re-mount the IMU; `refused` says why the previous confirmation
    /// was not accepted.
    Operator {
        k: usize,
        n: usize,
        index: u32,
        instruction: String,
        #[serde(skip_serializing_if = "Option::is_none")]
        refused: Option<String>,
    },
    /// The re-mount before step k was checked against gravity and accepted.
    Remounted {
        k: usize,
        n: usize,
        index: u32,
    },
    RunEnd {
        /// The exit status: 0, 130 (interrupted) or 1.
        status: u8,
        /// "ok", "interrupted" or "failed".
        result: &'static str,
        message: String,
        /// Null when the run ended before the recording was opened (and then there is no report).
        recording: Option<PathBuf>,
        report_json: Option<PathBuf>,
        report_txt: Option<PathBuf>,
        steps_done: usize,
        /// Wall time of the whole run, s.
        duration_s: f64,
    },
}

/// An event on its line: `{"event": …, "elapsed_s": …, …}`.
#[derive(Serialize)]
struct Line<'a> {
    #[serde(flatten)]
    event: &'a Event,
    elapsed_s: f64,
}

/// The event as its JSON line (without the newline).
pub fn event_line(e: &Event, elapsed: Duration) -> String {
    let line = Line {
        event: e,
        elapsed_s: (elapsed.as_secs_f64() * 1e3).round() / 1e3,
    };
    // These types always serialise (no map with non-string keys, no failing Serialize impl).
    serde_json::to_string(&line)
        .unwrap_or_else(|e| serde_json::json!({"event": "error", "message": e.to_string()}).to_string())
}

/// The bar being drawn, for the log writer: a log line clears it, prints, and has it redrawn.
static ACTIVE_BAR: Mutex<Option<ProgressBar>> = Mutex::new(None);

fn active_bar() -> Option<ProgressBar> {
    ACTIVE_BAR.lock().unwrap_or_else(|e| e.into_inner()).clone()
}

fn set_active_bar(bar: Option<ProgressBar>) {
    *ACTIVE_BAR.lock().unwrap_or_else(|e| e.into_inner()) = bar;
}

/// The tracing writer of every command but `tui`: stderr, around the progress bar while one is drawn, so
/// that log lines never garble it.
pub struct LogWriter;

pub fn log_writer() -> LogWriter {
    LogWriter
}

impl std::io::Write for LogWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.write_all(buf).map(|_| buf.len())
    }

    fn write_all(&mut self, buf: &[u8]) -> std::io::Result<()> {
        match active_bar() {
            Some(b) => b.suspend(|| std::io::stderr().write_all(buf)),
            None => std::io::stderr().write_all(buf),
        }
    }

    fn flush(&mut self) -> std::io::Result<()> {
        std::io::stderr().flush()
    }
}

/// Where events go: stdout as JSON lines (with `--events jsonl`), around the bar.
struct Sink {
    jsonl: bool,
    t0: Instant,
    /// Stdout failed once (a closed pipe): no more events, the run goes on.
    broken: bool,
}

impl Sink {
    fn emit(&mut self, e: &Event) {
        if !self.jsonl || self.broken {
            return;
        }
        let mut line = event_line(e, self.t0.elapsed());
        line.push('\n');
        let write = || {
            let mut out = std::io::stdout().lock();
            out.write_all(line.as_bytes()).and_then(|_| out.flush())
        };
        let r = match active_bar() {
            Some(b) => b.suspend(write),
            None => write(),
        };
        if let Err(err) = r {
            self.broken = true;
            tracing::warn!("--events: cannot write to stdout ({err}); no more events are written, the run goes on");
        }
    }
}

/// The predicted remaining time of a run, from its schedule, corrected by how fast the run keeps to it.
#[derive(Debug, Clone)]
pub struct Eta {
    /// Predicted (dwell start, dwell end) of each step in run order, table seconds from the first sample.
    steps: Vec<(f64, f64)>,
    total_s: f64,
    /// Table seconds per wall second until the run has shown its own: the simulator's time scale, else 1.
    scale: f64,
    /// Where this run's pace is measured from: the predicted table time and the wall time of its first
    /// step's start (a resumed run starts mid-schedule), or of the sequencer's `Started` before that.
    base: Option<(f64, Instant)>,
    /// A step has started.
    stepped: bool,
    /// The last milestone: predicted table time, reached at this wall time.
    at: (f64, Instant),
    /// The next milestone's table time: between milestones the prediction advances up to it, no further.
    next_s: f64,
}

impl Eta {
    pub fn new(steps: Vec<(f64, f64)>, total_s: f64, scale: f64, now: Instant) -> Eta {
        let next_s = steps.first().map_or(total_s, |s| s.0);
        Eta {
            steps,
            total_s,
            scale: if scale.is_finite() && scale > 0.0 { scale } else { 1.0 },
            base: None,
            stepped: false,
            at: (0.0, now),
            next_s,
        }
    }

    /// A milestone; one behind the last (a step measured again at the end) is not one.
    fn mark(&mut self, at_s: f64, next_s: f64, now: Instant) {
        if at_s < self.at.0 {
            return;
        }
        self.at = (at_s, now);
        self.next_s = next_s.max(at_s);
    }

    /// Takes a sequencer event as a milestone.
    pub fn observe(&mut self, e: &SeqEvent, now: Instant) {
        let dwell = |i: usize| self.steps.get(i).copied();
        match e {
            SeqEvent::Started => {
                self.base = Some((0.0, now));
                let next = dwell(0).map_or(self.total_s, |d| d.0);
                self.mark(0.0, next, now);
            }
            SeqEvent::StepStarted(i) => {
                let from = if *i == 0 { Some(0.0) } else { dwell(i - 1).map(|d| d.1) };
                if let (Some(from), Some(d)) = (from, dwell(*i)) {
                    if !self.stepped {
                        self.stepped = true;
                        self.base = Some((from, now));
                        self.at = (from, now);
                    }
                    self.mark(from, d.0, now);
                }
            }
            SeqEvent::Phase(i, StepPhase::Dwelling) => {
                if let Some(d) = dwell(*i) {
                    self.mark(d.0, d.1, now);
                }
            }
            SeqEvent::StepDone(i, _) => {
                if let Some(d) = dwell(*i) {
                    let next = dwell(i + 1).map_or(self.total_s, |n| n.0);
                    self.mark(d.1, next, now);
                }
            }
            _ => {}
        }
    }

    /// Table seconds per wall second: as the run has gone so far, once it has got somewhere.
    fn rate(&self) -> f64 {
        match self.base {
            Some((p0, t0)) if self.at.0 > p0 && self.at.1 > t0 => {
                let r = (self.at.0 - p0) / (self.at.1 - t0).as_secs_f64();
                if r.is_finite() && r > 0.0 {
                    r
                } else {
                    self.scale
                }
            }
            _ => self.scale,
        }
    }

    /// The wall time still to go at `now`.
    pub fn remaining(&self, now: Instant) -> Duration {
        let rate = self.rate();
        let since = now.saturating_duration_since(self.at.1).as_secs_f64();
        let now_s = (self.at.0 + since * rate).min(self.next_s);
        Duration::from_secs_f64(((self.total_s - now_s) / rate).max(0.0))
    }
}

/// `1:05`, `1:02:03`.
pub fn hms(d: Duration) -> String {
    let s = d.as_secs_f64().round() as u64;
    if s >= 3600 {
        format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
    } else {
        format!("{}:{:02}", s / 60, s % 60)
    }
}

/// The phase's name in events and on the bar.
pub fn phase_name(p: StepPhase) -> &'static str {
    match p {
        StepPhase::Moving => "moving",
        StepPhase::Settling => "settling",
        StepPhase::Dwelling => "dwelling",
    }
}

/// Where the run is, for the bar's message.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Status {
    /// 1-based position of the current step; 0 before the first.
    pub k: usize,
    pub n: usize,
    pub index: u32,
    pub label: String,
    pub phase: Option<&'static str>,
    pub remeasure: bool,
    pub holding: bool,
}

/// The bar's message: `step 3/6 #3 "+Z up": dwelling · ETA 0:45`.
pub fn status_text(s: &Status, eta: Option<Duration>) -> String {
    if s.k == 0 {
        return format!("preparing the table ({} steps)", s.n);
    }
    let what = if s.remeasure { "re-measuring step" } else { "step" };
    let mut t = format!("{what} {}/{} #{} \"{}\"", s.k, s.n, s.index, s.label);
    if s.holding {
        t += ": HOLDING (paused)";
    } else if let Some(p) = s.phase {
        t += ": ";
        t += p;
    }
    match eta {
        Some(d) if !s.remeasure => t += &format!(" · ETA {}", hms(d)),
        _ => {}
    }
    t
}

/// What the observer saw, for the report.
#[derive(Debug, Default)]
struct Observed {
    flagged: Vec<ReportStepNote>,
    alarms: Vec<ReportStepNote>,
    /// Positions whose dwell completed.
    done: BTreeSet<usize>,
    dwells: usize,
}

/// Consumes the sequencer's events until every sender is gone: draws the bar, writes the events.
async fn observe(
    mut rx: mpsc::UnboundedReceiver<SeqEvent>,
    mut sink: Sink,
    steps: Vec<(u32, String)>,
    mut eta: Option<Eta>,
    bar: Option<ProgressBar>,
) -> (Sink, Observed) {
    let n = steps.len();
    let mut seen = Observed::default();
    let mut furthest: Option<usize> = None;
    let mut status = Status {
        n,
        ..Default::default()
    };
    let mut tick = tokio::time::interval(Duration::from_millis(250));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let at = |pos: usize| steps.get(pos).map_or((pos as u32 + 1, String::new()), |s| s.clone());
    loop {
        let e = tokio::select! {
            e = rx.recv() => match e {
                Some(e) => e,
                None => break,
            },
            _ = tick.tick(), if bar.is_some() => {
                if let Some(b) = &bar {
                    b.set_message(status_text(&status, eta.as_ref().map(|e| e.remaining(Instant::now()))));
                }
                continue;
            }
        };
        let now = Instant::now();
        if let Some(eta) = &mut eta {
            eta.observe(&e, now);
        }
        match &e {
            SeqEvent::Started => {}
            SeqEvent::StepStarted(pos) => {
                let (index, label) = at(*pos);
                // Steps run in order: one started again, or before the furthest (a resumed run's
                // re-measure of a step of the earlier part), is a re-measure.
                let remeasure = seen.done.contains(pos) || furthest.is_some_and(|f| *pos < f);
                furthest = furthest.max(Some(*pos));
                status = Status {
                    k: pos + 1,
                    n,
                    index,
                    label: label.clone(),
                    phase: None,
                    remeasure,
                    holding: false,
                };
                sink.emit(&Event::StepStart {
                    k: pos + 1,
                    n,
                    index,
                    label,
                    remeasure,
                });
            }
            SeqEvent::Phase(pos, p) => {
                status.phase = Some(phase_name(*p));
                sink.emit(&Event::Phase {
                    k: pos + 1,
                    n,
                    index: at(*pos).0,
                    phase: phase_name(*p),
                });
            }
            SeqEvent::StepDone(pos, data) => {
                seen.done.insert(*pos);
                seen.dwells += 1;
                if let Some(b) = &bar {
                    b.set_position(seen.done.len() as u64);
                }
                sink.emit(&Event::StepDone {
                    k: pos + 1,
                    n,
                    index: at(*pos).0,
                    dwell_samples: data.samples(),
                    first_sample: data.first_sample,
                });
            }
            SeqEvent::Flagged(pos, why) => {
                let index = at(*pos).0;
                seen.flagged.push(ReportStepNote {
                    step: index,
                    message: why.clone(),
                });
                sink.emit(&Event::Flagged {
                    k: pos + 1,
                    n,
                    index,
                    reason: why.clone(),
                });
            }
            SeqEvent::Alarm(pos, what) => {
                let index = at(*pos).0;
                seen.alarms.push(ReportStepNote {
                    step: index,
                    message: what.clone(),
                });
                sink.emit(&Event::Alarm {
                    k: pos + 1,
                    n,
                    index,
                    message: what.clone(),
                });
            }
            SeqEvent::Holding(pos) => {
                let (index, label) = at(*pos);
                status = Status {
                    k: pos + 1,
                    n,
                    index,
                    label,
                    phase: None,
                    remeasure: seen.done.contains(pos) || furthest.is_some_and(|f| *pos < f),
                    holding: true,
                };
                sink.emit(&Event::Holding { k: pos + 1, n, index });
            }
            SeqEvent::Resumed => {
                status.holding = false;
                sink.emit(&Event::Resumed);
            }
            SeqEvent::Operator(pos, instruction, refused) => {
                let index = at(*pos).0;
                sink.emit(&Event::Operator {
                    k: pos + 1,
                    n,
                    index,
                    instruction: instruction.clone(),
                    refused: refused.clone(),
                });
            }
            SeqEvent::Remounted(pos) => {
                let index = at(*pos).0;
                sink.emit(&Event::Remounted { k: pos + 1, n, index });
            }
        }
        if let Some(b) = &bar {
            b.set_message(status_text(&status, eta.as_ref().map(|e| e.remaining(now))));
        }
    }
    if let Some(b) = &bar {
        set_active_bar(None);
        b.finish_and_clear();
    }
    (sink, seen)
}

/// The run's result, what its report says about it in text, and its warnings.
struct RunResult {
    doc: Option<serde_json::Value>,
    text: Option<String>,
    warnings: Vec<String>,
    /// The analysis or the fit failed, with why (the run fails with it).
    failed: Option<String>,
}

/// The progress, the events and the report of one `ratectl run`; see the module doc.
pub struct RunOutput {
    jsonl: bool,
    bar_wanted: bool,
    t0: Instant,
    started: SystemTime,
    source: String,
    sim: Option<report::ReportSim>,
    /// Owned here except while the observer runs.
    sink: Option<Sink>,
    tx: Option<mpsc::UnboundedSender<SeqEvent>>,
    task: Option<tokio::task::JoinHandle<(Sink, Observed)>>,
    /// From the moment the recording is open.
    report: Option<RunReport>,
    recording: Option<PathBuf>,
    seen: Observed,
    result: Option<RunResult>,
    remeasured_raw: Vec<(u32, String)>,
    /// A message for an interrupted run (the table's state and the recording's).
    message: Option<String>,
}

impl RunOutput {
    /// `procedure` as given on the command line; `sim` the simulator's seed and time scale with `--sim`.
    pub fn new(events: Option<EventsFormat>, progress: bool, procedure: &str, sim: Option<(u64, f64)>) -> Self {
        let t0 = Instant::now();
        RunOutput {
            jsonl: events == Some(EventsFormat::Jsonl),
            bar_wanted: progress && std::io::stderr().is_terminal(),
            t0,
            started: SystemTime::now(),
            source: procedure.to_string(),
            sim: sim.map(|(seed, time_scale)| report::ReportSim { seed, time_scale }),
            sink: Some(Sink {
                jsonl: events == Some(EventsFormat::Jsonl),
                t0,
                broken: false,
            }),
            tx: None,
            task: None,
            report: None,
            recording: None,
            seen: Observed::default(),
            result: None,
            remeasured_raw: Vec::new(),
            message: None,
        }
    }

    /// The human result text belongs on stdout only without `--events`.
    pub fn events(&self) -> bool {
        self.jsonl
    }

    /// The recording is open: writes `run_start`, starts the bar and the observer. From here on the run
    /// ends with a report.
    pub fn opened(
        &mut self,
        procedure: &Procedure,
        table_uri: &str,
        imu_uri: &str,
        recording: &Path,
        cfg: &crate::config::Config,
    ) {
        let table = crate::cli::plan::table(cfg);
        let schedule =
            ratectl_procedures::procedure::timing::schedule(procedure, &table.limits, table.start_deg, &table.settle)
                .ok();
        let scale = self.sim.map_or(1.0, |s| s.time_scale);
        let n = procedure.steps.len();
        let started = report::utc_rfc3339(self.started);
        let mut sink = self.sink.take().unwrap_or(Sink {
            jsonl: self.jsonl,
            t0: self.t0,
            broken: false,
        });
        sink.emit(&Event::RunStart {
            procedure: procedure.name.clone(),
            analysis: procedure.analysis,
            steps: n,
            recording: recording.to_path_buf(),
            estimated_duration_s: schedule.as_ref().map(|s| s.duration_s),
            estimated_wall_s: schedule.as_ref().map(|s| s.duration_s / scale),
            started: started.clone(),
        });
        let eta = schedule.as_ref().map(|s| {
            let steps = s.steps.iter().map(|t| (t.dwell_start_s, t.dwell_end_s)).collect();
            Eta::new(steps, s.duration_s, scale, Instant::now())
        });
        let bar = self.bar_wanted.then(|| {
            let style = ProgressStyle::with_template("{elapsed_precise} [{bar:24.cyan/blue}] {msg}")
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> ");
            let b = ProgressBar::with_draw_target(Some(n as u64), ProgressDrawTarget::stderr()).with_style(style);
            b.set_message(status_text(
                &Status {
                    n,
                    ..Default::default()
                },
                None,
            ));
            set_active_bar(Some(b.clone()));
            b
        });
        let steps = procedure.steps.iter().map(|s| (s.index, s.label.clone())).collect();
        let (tx, rx) = mpsc::unbounded_channel();
        self.tx = Some(tx);
        self.task = Some(tokio::spawn(observe(rx, sink, steps, eta, bar)));
        self.recording = Some(recording.to_path_buf());
        self.report = Some(RunReport {
            procedure: report::ReportProcedure {
                name: procedure.name.clone(),
                source: self.source.clone(),
                analysis: procedure.analysis,
                steps: n,
                sample_rate_hz: procedure.sample_rate_hz,
            },
            links: report::ReportLinks {
                table: table_uri.to_string(),
                imu: imu_uri.to_string(),
                simulator: self.sim,
            },
            started,
            ended: String::new(),
            duration_s: 0.0,
            outcome: report::ReportOutcome {
                result: "running".into(),
                exit_status: 0,
                message: String::new(),
            },
            steps_done: 0,
            dwells: 0,
            result: None,
            warnings: Vec::new(),
            faults: ReportFaults::default(),
            remeasured: Vec::new(),
            files: vec![report::ReportFile {
                role: "recording".into(),
                path: recording.to_path_buf(),
                bytes: None,
            }],
        });
    }

    /// The sender for [`crate::engine::sequencer::Sequencer::with_progress`] (a closed one before [`Self::opened`]).
    pub fn sender(&self) -> mpsc::UnboundedSender<SeqEvent> {
        self.tx.clone().unwrap_or_else(|| mpsc::unbounded_channel().0)
    }

    /// The sequencer is gone: waits for the observer to take its last events, clears the bar, and keeps the
    /// IMU link's counters for the report.
    pub async fn sequenced(&mut self, imu: Option<&BridgeStats>) {
        self.tx = None;
        if let Some(task) = self.task.take() {
            match task.await {
                Ok((sink, seen)) => {
                    self.sink = Some(sink);
                    self.seen = seen;
                }
                Err(e) => tracing::warn!("the progress task failed: {e}"),
            }
        }
        set_active_bar(None);
        if let (Some(r), Some(s)) = (&mut self.report, imu) {
            r.faults.imu_link = Some(*s);
        }
    }

    /// A calibration run's fit and verification (or why the fit failed), with the steps re-measured.
    pub fn calibration<E: std::fmt::Display>(
        &mut self,
        result: &Result<
            (
                ratectl_procedures::estimate::fit::FitResult,
                ratectl_procedures::estimate::verify::Verification,
            ),
            E,
        >,
        truth: Option<&ratectl_procedures::model::Calibration>,
        remeasured: &[(u32, String)],
    ) {
        self.remeasured_raw = remeasured.to_vec();
        let (fit, ver) = match result {
            Ok(r) => r,
            Err(e) => {
                self.result = Some(RunResult {
                    doc: None,
                    text: None,
                    warnings: Vec::new(),
                    failed: Some(format!("the fit failed: {e}")),
                });
                return;
            }
        };
        let list: Vec<report::ReportRemeasured> = remeasured
            .iter()
            .map(|(step, reason)| report::ReportRemeasured {
                step: *step,
                reason: reason.clone(),
                flagged_again: fit.diagnostics.flagged.contains(step),
            })
            .collect();
        let mut warnings = report::fit_warnings(fit);
        for m in list.iter().filter(|m| m.flagged_again) {
            warnings.push(format!(
                "step {} is flagged again after its re-measure ({})",
                m.step, m.reason
            ));
        }
        let not_remeasured: Vec<String> = fit
            .diagnostics
            .flagged
            .iter()
            .filter(|i| !remeasured.iter().any(|(r, _)| r == *i))
            .map(u32::to_string)
            .collect();
        if !not_remeasured.is_empty() {
            warnings.push(format!(
                "the fit flags steps that were not re-measured: {}",
                not_remeasured.join(", ")
            ));
        }
        let doc = report::result_json(fit, ver, truth, self.recording.as_deref()).map(|mut d| {
            d["remeasured"] = serde_json::to_value(&list).unwrap_or_default();
            d
        });
        let text = format!(
            "{}\n{}\n{}",
            report::calibration_table(&fit.calibration(), truth),
            report::fit_text(fit),
            report::verification_table(ver)
        );
        if let Some(r) = &mut self.report {
            r.remeasured = list;
        }
        self.result = Some(RunResult {
            doc: doc.ok(),
            text: Some(text),
            warnings,
            failed: None,
        });
    }

    /// A noise or rotation-modulation run's analysis (`name` is "noise" or "modulation"), or why it failed.
    pub fn analysis(&mut self, name: &str, result: &anyhow::Result<(serde_json::Value, String)>) {
        self.result = Some(match result {
            Ok((v, text)) => RunResult {
                doc: Some(serde_json::json!({ name: v, "recording": self.recording })),
                text: Some(text.clone()),
                warnings: Vec::new(),
                failed: None,
            },
            Err(e) => RunResult {
                doc: None,
                text: None,
                warnings: Vec::new(),
                failed: Some(format!("the analysis failed: {e:#}")),
            },
        });
    }

    /// The message of an interrupted run: what became of the table and the recording.
    pub fn set_message(&mut self, message: String) {
        self.message = Some(message);
    }

    /// Attaches the report as it stands (`stop`: why the run stopped early) to the recording as
    /// `run_report.json`, before it closes.
    pub fn attach(&mut self, rec: &RecorderHandle, stop: Option<&Stop>) {
        let (result, status, message) = match (stop, self.result.as_ref().and_then(|r| r.failed.clone())) {
            (Some(Stop::Interrupted), _) => ("interrupted", 130, "interrupted (SIGINT or SIGTERM)".to_string()),
            (Some(Stop::Failed(e)), _) => ("failed", 1, format!("run aborted: {e:#}")),
            (None, Some(why)) => ("failed", 1, why),
            (None, None) => ("ok", 0, self.ok_message()),
        };
        if let Some(r) = self.snapshot(result, status, message) {
            match serde_json::to_value(&r) {
                Ok(v) => rec.attach_json("run_report.json", v),
                Err(e) => tracing::warn!("cannot attach the run report: {e}"),
            }
        }
    }

    fn ok_message(&self) -> String {
        let n = self.report.as_ref().map_or(0, |r| r.procedure.steps);
        let mut m = format!("{} of {n} steps measured", self.seen.done.len());
        if !self.remeasured_raw.is_empty() {
            m += &format!(", {} re-measured", self.remeasured_raw.len());
        }
        if self.result.as_ref().is_some_and(|r| r.doc.is_some()) {
            m += "; the result is in the report";
        }
        m
    }

    /// The report with the outcome given and everything seen so far; None before the recording opened.
    fn snapshot(&self, result: &str, status: u8, message: String) -> Option<RunReport> {
        let mut r = self.report.clone()?;
        r.ended = report::utc_rfc3339(SystemTime::now());
        r.duration_s = (self.t0.elapsed().as_secs_f64() * 1e3).round() / 1e3;
        r.outcome = report::ReportOutcome {
            result: result.into(),
            exit_status: status,
            message,
        };
        r.steps_done = self.seen.done.len();
        r.dwells = self.seen.dwells;
        r.faults.flagged = self.seen.flagged.clone();
        r.faults.alarms = self.seen.alarms.clone();
        if let Some(l) = r.faults.imu_link {
            if l.crc_errors + l.gaps + l.bytes_dropped > 0 {
                r.warnings.push(format!(
                    "the IMU link had errors: {} CRC errors, {} bytes dropped, {} gaps ({} samples missing)",
                    l.crc_errors, l.bytes_dropped, l.gaps, l.samples_missing
                ));
            }
        }
        if !r.faults.alarms.is_empty() {
            let n = r.faults.alarms.len();
            let s = if n == 1 { "" } else { "s" };
            r.warnings.push(format!(
                "the IMU health monitor raised {n} alarm{s} (see faults.alarms)"
            ));
        }
        if let Some(res) = &self.result {
            r.result = res.doc.clone();
            r.warnings.extend(res.warnings.iter().cloned());
        }
        Some(r)
    }

    /// The run is over (`r` is what `run` returns): writes the report when the recording was opened, and
    /// the `run_end` event; returns `r`.
    pub async fn finish(mut self, r: anyhow::Result<ExitCode>) -> anyhow::Result<ExitCode> {
        if self.task.is_some() {
            self.sequenced(None).await;
        }
        let (result, status, message) = match &r {
            Ok(c) if *c == ExitCode::SUCCESS => ("ok", 0u8, self.ok_message()),
            Ok(c) if *c == ExitCode::from(130) => (
                "interrupted",
                130,
                match &self.message {
                    Some(m) => format!("interrupted: {m}"),
                    None => "interrupted".into(),
                },
            ),
            Ok(_) => ("failed", 1, "the run failed".into()),
            Err(e) => ("failed", 1, format!("{e:#}")),
        };
        let mut paths = None;
        if let (Some(mut report), Some(rec)) = (self.snapshot(result, status, message.clone()), &self.recording) {
            if let Some(f) = report.files.iter_mut().find(|f| f.role == "recording") {
                f.bytes = std::fs::metadata(&f.path).ok().map(|m| m.len());
            }
            let (json, txt) = report::run_report_paths(rec);
            let details = self.result.as_ref().and_then(|r| r.text.clone());
            match report::write_run_report(&mut report, details.as_deref(), &json, &txt) {
                Ok(()) => {
                    tracing::info!("run report: {} and {}", txt.display(), json.display());
                    paths = Some((json, txt));
                }
                Err(e) => tracing::error!("{e:#}"),
            }
        }
        let mut sink = self.sink.take().unwrap_or(Sink {
            jsonl: self.jsonl,
            t0: self.t0,
            broken: false,
        });
        let (report_json, report_txt) = paths.unzip();
        sink.emit(&Event::RunEnd {
            status,
            result,
            message,
            recording: self.recording.clone(),
            report_json,
            report_txt,
            steps_done: self.seen.done.len(),
            duration_s: (self.t0.elapsed().as_secs_f64() * 1e3).round() / 1e3,
        });
        r
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ratectl_procedures::estimate::fit::StepData;

    #[test]
    fn events_serialise_to_the_documented_lines() {
        let e = Event::StepStart {
            k: 2,
            n: 6,
            index: 5,
            label: "+Z up".into(),
            remeasure: false,
        };
        let v: serde_json::Value = serde_json::from_str(&event_line(&e, Duration::from_millis(1234))).unwrap();
        assert_eq!(
            v,
            serde_json::json!({"event": "step_start", "elapsed_s": 1.234, "k": 2, "n": 6, "index": 5,
                               "label": "+Z up", "remeasure": false})
        );
        let line = event_line(&Event::Resumed, Duration::ZERO);
        assert_eq!(line, r#"{"event":"resumed","elapsed_s":0.0}"#);
        assert!(!line.contains('\n'));
        let end = Event::RunEnd {
            status: 130,
            result: "interrupted",
            message: "interrupted: at rest".into(),
            recording: Some("r.mcap".into()),
            report_json: None,
            report_txt: None,
            steps_done: 3,
            duration_s: 2.5,
        };
        let v: serde_json::Value = serde_json::from_str(&event_line(&end, Duration::from_secs(2))).unwrap();
        assert_eq!(v["event"], "run_end");
        assert_eq!(v["status"], 130);
        assert_eq!(v["result"], "interrupted");
        assert_eq!(v["recording"], "r.mcap");
        assert!(v["report_json"].is_null());
        let p = Event::Phase {
            k: 1,
            n: 1,
            index: 1,
            phase: phase_name(StepPhase::Settling),
        };
        assert_eq!(
            serde_json::to_value(&p).unwrap(),
            serde_json::json!({"event": "phase", "k": 1, "n": 1, "index": 1, "phase": "settling"})
        );
    }

    #[test]
    fn the_bar_names_the_step_the_phase_and_the_time_left() {
        let s = Status {
            k: 3,
            n: 6,
            index: 5,
            label: "+Z up".into(),
            phase: Some("dwelling"),
            remeasure: false,
            holding: false,
        };
        assert_eq!(
            status_text(&s, Some(Duration::from_secs(65))),
            "step 3/6 #5 \"+Z up\": dwelling · ETA 1:05"
        );
        assert_eq!(
            status_text(
                &Status {
                    remeasure: true,
                    ..s.clone()
                },
                Some(Duration::from_secs(5))
            ),
            "re-measuring step 3/6 #5 \"+Z up\": dwelling"
        );
        assert_eq!(
            status_text(
                &Status {
                    holding: true,
                    ..s.clone()
                },
                None
            ),
            "step 3/6 #5 \"+Z up\": HOLDING (paused)"
        );
        assert_eq!(
            status_text(
                &Status {
                    n: 6,
                    ..Default::default()
                },
                None
            ),
            "preparing the table (6 steps)"
        );
        assert_eq!(hms(Duration::from_secs(3723)), "1:02:03");
        assert_eq!(hms(Duration::from_secs(59)), "0:59");
    }

    #[test]
    fn the_eta_follows_the_schedule_at_the_pace_the_run_keeps() {
        // Two steps: dwells 10–20 s and 30–40 s of table time, at rest at 45 s; simulator 10× real time.
        let t0 = Instant::now();
        let at = |s: f64| t0 + Duration::from_secs_f64(s);
        let mut eta = Eta::new(vec![(10.0, 20.0), (30.0, 40.0)], 45.0, 10.0, t0);
        eta.observe(&SeqEvent::Started, t0);
        eta.observe(&SeqEvent::StepStarted(0), t0);
        // Before the run shows its pace: the time scale, 45 s / 10.
        assert!((eta.remaining(t0).as_secs_f64() - 4.5).abs() < 1e-9);
        // It cannot run ahead of the first dwell's start (10 s) until that is seen.
        assert!((eta.remaining(at(5.0)).as_secs_f64() - 3.5).abs() < 1e-9);
        // The first dwell starts after 2 s of wall time, not 1: 5 table seconds per second from now on.
        eta.observe(&SeqEvent::Phase(0, StepPhase::Dwelling), at(2.0));
        assert!((eta.remaining(at(2.0)).as_secs_f64() - 35.0 / 5.0).abs() < 1e-9);
        assert!((eta.remaining(at(3.0)).as_secs_f64() - 30.0 / 5.0).abs() < 1e-9);
        let data = StepData {
            index: 1,
            kind: ratectl_procedures::procedure::StepKind::Static,
            specific_force_g: Default::default(),
            angular_rate_dps: Default::default(),
            first_sample: 0,
            stats: ratectl_procedures::estimate::dwell::DwellStats::new(0),
        };
        // The first dwell ends at 20 s of table time after 4 s: the pace stays 5×.
        eta.observe(&SeqEvent::StepDone(0, data), at(4.0));
        assert!((eta.remaining(at(4.0)).as_secs_f64() - 25.0 / 5.0).abs() < 1e-9);
        // Late: never below zero.
        // Late: the prediction waits at the next milestone, the second dwell's start (30 s).
        assert!((eta.remaining(at(100.0)).as_secs_f64() - 15.0 / 5.0).abs() < 1e-9);
        // A step measured again at the end does not take the prediction back.
        eta.observe(&SeqEvent::StepStarted(0), at(101.0));
        assert!((eta.remaining(at(101.0)).as_secs_f64() - 15.0 / 5.0).abs() < 1e-9);
    }

    #[test]
    fn a_resumed_run_is_paced_from_its_first_step() {
        // `run --resume` after step 1: the run starts at the first dwell's end (20 s of table time).
        let t0 = Instant::now();
        let at = |s: f64| t0 + Duration::from_secs_f64(s);
        let mut eta = Eta::new(vec![(10.0, 20.0), (30.0, 40.0)], 45.0, 10.0, t0);
        eta.observe(&SeqEvent::Started, t0);
        eta.observe(&SeqEvent::StepStarted(1), at(1.0));
        assert!((eta.remaining(at(1.0)).as_secs_f64() - 25.0 / 10.0).abs() < 1e-9);
        // 10 s of table time in 2 s of wall time: 5× from here.
        eta.observe(&SeqEvent::Phase(1, StepPhase::Dwelling), at(3.0));
        assert!((eta.remaining(at(3.0)).as_secs_f64() - 15.0 / 5.0).abs() < 1e-9);
    }
}
