//! Re-measuring the steps that the run's fit flags, and those with an IMU health alarm, at the end of the run.

use super::{SeqEvent, Sequencer, Stop, POLL_HOLDING};
use anyhow::anyhow;
use ratectl_procedures::estimate::fit::StepData;
use ratectl_recordings::EventKind;

/// Judges a run's step data (the fit's step diagnostics): the indices of the steps to measure again, each
/// with why. It runs on a blocking thread while the sequencer keeps the stream drained and the table polled.
pub type Judge = dyn FnOnce(Vec<StepData>) -> Vec<(u32, String)> + Send;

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

    pub(super) async fn remeasure_flagged(&mut self, data: &mut [StepData]) -> Result<(), Stop> {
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
