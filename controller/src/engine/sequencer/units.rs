//! The units of a fixture: the followers' settles and dwells, and units lost. The lead's settle and dwell
//! are the step loop's (`mod.rs`); a follower runs its own on its own stream, which may lag the lead's.

use super::at_target;
use super::{
    channels, describe, interlock_lost, step_channels, Baseline, Channels, Deadline, SeqEvent, Sequencer,
    SettleDetector, Stop, BASELINE_SAMPLES, DEPARTURE_WAIT_S, IMU_STALL, MAX_DWELL_RESTARTS, PIPELINE_ALLOWANCE_S,
    POLL_HOLDING,
};
use anyhow::anyhow;
use ratectl_drivers::bridge::ImuSample;
use ratectl_procedures::estimate::dwell::DwellStats;
use ratectl_procedures::estimate::fit::StepData;
use ratectl_procedures::procedure::{AxisDemand, Procedure, Step};
use ratectl_recordings::EventKind;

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
pub(super) struct UnitState {
    pub(super) outcome: UnitOutcome,
    pub(super) mount: ratectl_procedures::geometry::frames::Mount,
    /// When its last batch arrived: a unit silent for `IMU_STALL` has failed.
    pub(super) last_rx: std::time::Instant,
    /// Its own stream on the previous step (or at rest before the first): its settle detector's start.
    pub(super) baseline: Option<Baseline>,
    /// The counter of its latest sample.
    pub(super) last: u64,
    /// A follower's own settle and dwell on the step under way (the lead's are the sequencer's phase).
    pub(super) phase: UnitPhase,
}

/// A follower on the step under way: it settles on its own stream (its link may lag the lead's), counts the
/// step's settle samples in its own counter, then takes its own dwell.
pub(super) enum UnitPhase {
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

impl UnitState {
    pub(super) fn new(name: &str, mount: ratectl_procedures::geometry::frames::Mount) -> Self {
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

    pub(super) fn alive(&self) -> bool {
        self.outcome.failed.is_none()
    }
}

/// The baseline of a dwell: its mean and spread, with its reference inputs.
pub(super) fn dwell_baseline(d: &StepData) -> Baseline {
    let (w, f) = (d.angular_rate_dps, d.specific_force_g);
    Baseline::from_stats(&d.stats, [w[0], w[1], w[2], f[0], f[1], f[2]])
}

/// The units of a fixture: the followers' settles and dwells, and units lost.
impl<'a> Sequencer<'a> {
    /// Before the first step, with the table at rest at `demand`: every follower gathers its baseline there.
    pub(super) fn start_unit_baselines(&mut self, demand: &[AxisDemand; 3]) {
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
    pub(super) fn start_unit_settles(&mut self, departure: bool) {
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
    pub(super) fn units_table_at_target(&mut self, at: bool) {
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
    pub(super) fn follower_samples(&mut self, k: usize, v: Vec<ImuSample>) {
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
                                stats: DwellStats::new(own.dwell_samples),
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
                    if data.samples() >= *want {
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
                        data.stats.clear();
                    }
                    if data.stats.is_empty() {
                        data.first_sample = s.counter;
                    }
                    data.stats.push(s.gyro_dps, s.accel_g);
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
    pub(super) fn stalled_unit(&self) -> Option<(usize, String)> {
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
    pub(super) fn unit_lost(&mut self, k: usize, why: String) -> Result<(), Stop> {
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
    pub(super) async fn finish_unit_dwells(&mut self, step: &Step, lead_data: &StepData) -> Result<(), Stop> {
        self.units[self.lead].outcome.steps.push(lead_data.clone());
        self.units[self.lead].baseline = self.baseline;
        if self.units.len() < 2 {
            self.recorder.step_result(self.time_ns(), lead_data, None);
            return Ok(());
        }
        let allowance = (PIPELINE_ALLOWANCE_S * self.procedure.sample_rate_hz) as u64;
        let deadline = Deadline::after(self.last + allowance + step.settle_samples + step.dwell_samples);
        let mut next_poll = tokio::time::Instant::now();
        loop {
            let done = |u: &UnitState| match &u.phase {
                UnitPhase::Dwelling { data, want, .. } => data.samples() >= *want,
                _ => false,
            };
            let waiting: Vec<usize> = (0..self.units.len())
                .filter(|&k| k != self.lead && self.units[k].alive() && !done(&self.units[k]))
                .collect();
            if waiting.is_empty() {
                break;
            }
            if deadline.passed(self.last) {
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
                if d.index == step.index {
                    self.recorder.step_result(self.time_ns(), d, Some(&u.outcome.name));
                }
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
