//! The procedure and results panels' state: the steps, their states, and the fit as it fills in.
//!
//! It changes only through [`ProcView::on_seq`] (the sequencer's [`SeqEvent`]s), [`ProcView::on_finished`]
//! (the run's outcome) and the transitions that [`super::app::App`] makes on keys. No I/O.

use crate::engine::sequencer::{SeqEvent, StepPhase};
use ratectl_procedures::estimate::fit::{fit, FitOptions, StepData};
use ratectl_procedures::estimate::verify::{verify, Verification};
use ratectl_procedures::model::Calibration;
use ratectl_procedures::procedure::{Procedure, StepKind};

/// The fit needs at least this many static and rate steps (see `ratectl_procedures::estimate::fit::fit`).
pub const MIN_STATIC_STEPS: usize = 4;
pub const MIN_RATE_STEPS: usize = 5;

/// What a step is doing.
#[derive(Debug, Clone, PartialEq)]
pub enum StepState {
    Pending,
    Moving,
    Settling,
    Dwelling,
    /// The table at rest with its servo off: the operator re-mounts the IMU by hand before the step.
    Remounting,
    Done,
    /// Flagged and being measured again, with the reason.
    Flagged(String),
}

impl StepState {
    pub fn label(&self) -> &'static str {
        match self {
            StepState::Pending => "pending",
            StepState::Moving => "moving",
            StepState::Settling => "settling",
            StepState::Dwelling => "dwelling",
            StepState::Remounting => "re-mount",
            StepState::Done => "done",
            StepState::Flagged(_) => "flagged",
        }
    }
}

/// The run as a whole.
#[derive(Debug, Clone, PartialEq)]
pub enum RunState {
    /// Loaded, not started.
    Ready,
    /// Asked for the table; preparing it and taking the baseline.
    Starting,
    Running,
    /// Pause asked for: the current step finishes, then the run holds.
    Pausing,
    /// Holding before the next step.
    Paused,
    Finished,
    /// Stopped by the E-stop or the abort key; the table was brought to rest.
    Aborted(String),
    Failed(String),
}

impl RunState {
    /// True while the sequencer holds the table: manual commands are refused.
    pub fn active(&self) -> bool {
        matches!(
            self,
            RunState::Starting | RunState::Running | RunState::Pausing | RunState::Paused
        )
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct StepRow {
    pub label: String,
    pub kind: StepKind,
    pub state: StepState,
    /// How often the step was flagged (and measured again).
    pub flags: u32,
}

/// The fit so far.
#[derive(Debug, Clone, PartialEq)]
pub enum FitView {
    /// Not enough steps yet.
    Needs {
        statics: usize,
        rates: usize,
    },
    /// Enough steps, but the fit fails, with the reason.
    Failed(String),
    Fitted(Box<Calibration>),
}

#[derive(Debug, Clone, PartialEq)]
pub struct ProcView {
    pub name: String,
    pub steps: Vec<StepRow>,
    pub run: RunState,
    pub current: Option<usize>,
    /// Seconds (UI clock) at the start and at the end of the run.
    pub started_s: Option<f64>,
    pub ended_s: Option<f64>,
    /// The dwell data of the steps done, in order.
    pub data: Vec<StepData>,
    pub fit: FitView,
    /// The simulator's truth, with `--sim`.
    pub truth: Option<Calibration>,
    /// Before and after, once the run has finished and the fit succeeded.
    pub verification: Option<Verification>,
    /// Where the run is recorded, and the outcome of closing it.
    pub recording: Option<String>,
    /// First row of the fit table shown (the results panel scrolls).
    pub scroll: usize,
    /// How the steps are fitted as they come in.
    pub fit_options: FitOptions,
    /// How often the run stops for the operator to re-mount the IMU by hand (a table with fewer axes).
    pub remounts: usize,
    /// Why this procedure cannot run on this table, when it cannot: it is shown, and never started.
    pub refused: Option<String>,
}

impl ProcView {
    pub fn with_fit_options(mut self, opts: FitOptions) -> ProcView {
        self.fit_options = opts;
        self
    }

    /// The run stops `n` times for a re-mount by hand.
    pub fn with_remounts(mut self, n: usize) -> ProcView {
        self.remounts = n;
        self
    }

    /// The procedure cannot run on this table, for this reason: `g` says so and starts nothing.
    pub fn with_refusal(mut self, why: Option<String>) -> ProcView {
        self.refused = why;
        self
    }

    pub fn new(p: &Procedure, truth: Option<Calibration>) -> ProcView {
        ProcView {
            name: p.name.clone(),
            steps: p
                .steps
                .iter()
                .map(|s| StepRow {
                    label: s.label.clone(),
                    kind: s.kind,
                    state: StepState::Pending,
                    flags: 0,
                })
                .collect(),
            run: RunState::Ready,
            current: None,
            started_s: None,
            ended_s: None,
            data: Vec::new(),
            fit: FitView::Needs {
                statics: MIN_STATIC_STEPS,
                rates: MIN_RATE_STEPS,
            },
            truth,
            verification: None,
            recording: None,
            scroll: 0,
            fit_options: FitOptions::default(),
            remounts: 0,
            refused: None,
        }
    }

    /// Back to the start, for another run.
    pub fn reset(&mut self) {
        for s in &mut self.steps {
            s.state = StepState::Pending;
            s.flags = 0;
        }
        self.run = RunState::Ready;
        self.current = None;
        self.started_s = None;
        self.ended_s = None;
        self.data.clear();
        self.fit = FitView::Needs {
            statics: MIN_STATIC_STEPS,
            rates: MIN_RATE_STEPS,
        };
        self.verification = None;
        self.recording = None;
        self.scroll = 0;
    }

    pub fn done(&self) -> usize {
        self.steps.iter().filter(|s| s.state == StepState::Done).count()
    }

    /// Estimated seconds left: the mean wall time of the steps done so far times the steps left.
    pub fn eta_s(&self, now_s: f64) -> Option<f64> {
        let done = self.done();
        let start = self.started_s?;
        if done == 0 || !self.run.active() {
            return None;
        }
        Some((now_s - start) / done as f64 * (self.steps.len() - done) as f64)
    }

    fn set_state(&mut self, i: usize, st: StepState) {
        if let Some(s) = self.steps.get_mut(i) {
            s.state = st;
        }
    }

    /// A progress event from the sequencer, at `now_s` on the UI clock.
    pub fn on_seq(&mut self, ev: SeqEvent, now_s: f64) {
        match ev {
            SeqEvent::Started => {
                self.started_s = Some(now_s);
                if self.run == RunState::Starting {
                    self.run = RunState::Running;
                }
            }
            SeqEvent::StepStarted(i) => {
                self.current = Some(i);
                self.set_state(i, StepState::Moving);
            }
            SeqEvent::Phase(i, phase) => {
                let flagged = matches!(self.steps.get(i).map(|s| &s.state), Some(StepState::Flagged(_)));
                // A flagged step shows as flagged until its new dwell starts.
                if !flagged || phase == StepPhase::Dwelling {
                    self.set_state(
                        i,
                        match phase {
                            StepPhase::Moving => StepState::Moving,
                            StepPhase::Settling => StepState::Settling,
                            StepPhase::Dwelling => StepState::Dwelling,
                        },
                    );
                }
            }
            SeqEvent::Flagged(i, why) => {
                if let Some(s) = self.steps.get_mut(i) {
                    s.flags += 1;
                    s.state = StepState::Flagged(why);
                }
            }
            SeqEvent::StepDone(i, data) => {
                self.set_state(i, StepState::Done);
                self.data.push(data);
                self.refit();
            }
            SeqEvent::Holding(_) => {
                if self.run.active() {
                    self.run = RunState::Paused;
                }
            }
            SeqEvent::Resumed => {
                if self.run.active() {
                    self.run = RunState::Running;
                }
            }
            // The operator's panel comes with the prompt (`App::on_prompt`); the row shows the wait.
            SeqEvent::Operator(i, ..) => self.set_state(i, StepState::Remounting),
            // The step goes on: its phases follow.
            SeqEvent::Remounted(i) => self.set_state(i, StepState::Moving),
            // The alarm is in the recording and the log; the step's own data decide its state.
            SeqEvent::Alarm(..) => {}
        }
    }

    /// Fits the steps done so far when they can determine the model; otherwise says what is missing.
    pub fn refit(&mut self) {
        let statics = self.data.iter().filter(|s| s.kind == StepKind::Static).count();
        let rates = self.data.len() - statics;
        let need = (
            MIN_STATIC_STEPS.saturating_sub(statics),
            MIN_RATE_STEPS.saturating_sub(rates),
        );
        self.fit = if need != (0, 0) {
            FitView::Needs {
                statics: need.0,
                rates: need.1,
            }
        } else {
            match fit(&self.data, &self.fit_options) {
                Ok(r) => FitView::Fitted(Box::new(r.calibration())),
                Err(e) => FitView::Failed(e.to_string()),
            }
        };
    }

    /// The run has ended: `Ok` when every step was done, `Err((interrupted, why))` otherwise.
    pub fn on_finished(&mut self, outcome: Result<(), (bool, String)>, recording: Option<String>, now_s: f64) {
        self.ended_s = Some(now_s);
        self.recording = recording;
        self.current = None;
        for s in &mut self.steps {
            if matches!(
                s.state,
                StepState::Moving
                    | StepState::Settling
                    | StepState::Dwelling
                    | StepState::Remounting
                    | StepState::Flagged(_)
            ) {
                s.state = StepState::Pending;
            }
        }
        self.run = match outcome {
            Ok(()) => {
                if let Ok(r) = fit(&self.data, &self.fit_options) {
                    self.verification = Some(verify(&self.data, &r.model));
                }
                RunState::Finished
            }
            Err((true, why)) => RunState::Aborted(why),
            Err((false, why)) => RunState::Failed(why),
        };
    }
}
