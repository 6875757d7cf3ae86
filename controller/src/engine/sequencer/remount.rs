//! A re-mount by hand on a table with fewer axes: before a step whose mount ([`Step::mount`]) the IMU is not
//! in, the table goes to rest at 0° on every axis and its servo is switched off; the operator is asked; and
//! the confirmation is checked against gravity before anything is measured.
//!
//! The check: the IMU's mean specific force over half a second, less the accelerometers' offset from their
//! reference as last seen at rest (a low-cost IMU's bias of 0.35 g would otherwise tilt it by 20°), points
//! within the cube's `check_deg` of where the step's mount puts it. Otherwise the operator is told what the IMU sees ("+x is up, expected
//! +y") and asked again, so a wrong mount never becomes a step: its samples are in the recording's stream but
//! in no dwell (the `remount_refused` event marks them).

use super::target::{at_target, describe, interlock_lost};
use super::{SeqEvent, Sequencer, Stop, PIPELINE_ALLOWANCE_S, POLL_HOLDING, POLL_MOVING};
use crate::engine::operator::{Prompt, Reply};
use anyhow::anyhow;
use nalgebra::Vector3;
use ratectl_drivers::table::AxisSel;
use ratectl_procedures::geometry::cube::{self, Cube, SignedAxis};
use ratectl_procedures::geometry::frames::{self, Mount};
use ratectl_procedures::procedure::{AxisDemand, Step};
use ratectl_recordings::EventKind;

/// The gravity check averages this long of the stream, seconds,
const CHECK_S: f64 = 0.5;
/// after letting this much go by from the confirmation: samples on their way from before it, and the hands
/// leaving the table.
const HANDS_OFF_S: f64 = 0.25;

impl Sequencer<'_> {
    /// Whether `step` needs the IMU re-mounted first.
    pub(super) fn needs_remount(&self, step: &Step) -> Option<Mount> {
        step.mount.filter(|m| !cube::same(m, &self.units[self.lead].mount))
    }

    /// Has the operator put the IMU into `mount` for `step`, and checks it (see the module).
    pub(super) async fn remount(&mut self, step: &Step, mount: Mount) -> Result<(), Stop> {
        let cube = self.config.cube.unwrap_or(Cube::NOMINAL);
        let instruction = crate::cli::procedure::instruction(&mount, self.config);
        let Some(mut op) = self.operator.take() else {
            return Err(anyhow!(
                "step {}: the IMU must be re-mounted by hand ({instruction}), and this run has no operator \
                 (run --operator stdin, or the TUI)",
                step.index
            )
            .into());
        };
        let r = self.remount_with(&mut op, step, mount, &cube, &instruction).await;
        self.operator = Some(op);
        r
    }

    async fn remount_with(
        &mut self,
        op: &mut crate::engine::operator::OperatorLink,
        step: &Step,
        mount: Mount,
        cube: &Cube,
        instruction: &str,
    ) -> Result<(), Stop> {
        self.rest_at_zero(step).await?;
        // Hands on the table: no axis may move while they are.
        self.table.set_interlock(AxisSel::All, false).await?;
        tracing::info!("step {}: operator: {instruction}", step.index);
        self.event(EventKind::OperatorStep, Some(step), Some(instruction.to_string()));
        let mut refused: Option<String> = None;
        loop {
            let prompt = Prompt {
                step: step.index,
                instruction: instruction.to_string(),
                refused: refused.clone(),
            };
            op.prompts
                .send(prompt)
                .map_err(|_| anyhow!("step {}: nobody is there to re-mount the IMU", step.index))?;
            self.report(SeqEvent::Operator(
                self.current,
                instruction.to_string(),
                refused.clone(),
            ));
            match self.wait_for(op).await? {
                Reply::Done => {}
                Reply::Abort(why) => {
                    return Err(anyhow!("step {}: the re-mount was not confirmed: {why}", step.index).into())
                }
            }
            let (angle, seen, expected) = self.check_gravity(&mount).await?;
            if angle <= cube.check_deg {
                let msg = format!("{seen} is up as expected ({angle:.2}° from the expected direction)");
                tracing::info!("step {}: re-mounted: {msg}", step.index);
                self.event(EventKind::Remounted, Some(step), Some(msg));
                break;
            }
            let why = format!(
                "{seen} is up, expected {expected} ({angle:.1}° from the expected direction, more than {}°)",
                cube.check_deg
            );
            tracing::warn!("step {}: re-mount refused: {why}", step.index);
            self.event(EventKind::RemountRefused, Some(step), Some(why.clone()));
            refused = Some(why);
        }
        let lead = self.lead;
        self.units[lead].mount = mount;
        self.remounts_done += 1;
        self.report(SeqEvent::Remounted(self.current));
        self.table.set_interlock(AxisSel::All, true).await?;
        self.baseline = Some(self.take_baseline().await?);
        Ok(())
    }

    /// Brings every axis to rest at 0° (the platter level, its 0° mark at the base's).
    async fn rest_at_zero(&mut self, step: &Step) -> Result<(), Stop> {
        let load = Step {
            demand: [AxisDemand::PositionDeg(0.0); 3],
            mount: None,
            ..step.clone()
        };
        self.command(&load).await?;
        let st = self.table.read_state().await?;
        let allowance = (PIPELINE_ALLOWANCE_S * self.procedure.sample_rate_hz) as u64;
        let deadline = self.last + self.move_budget_samples(&load, &st) + allowance;
        let mut next_poll = tokio::time::Instant::now();
        loop {
            if tokio::time::Instant::now() >= next_poll {
                let st = self.table.read_state().await?;
                self.recorder.table_state(self.time_ns(), st);
                if let Some(why) = interlock_lost(&st) {
                    return Err(anyhow!("before step {}: {why}: {}", step.index, describe(&st)).into());
                }
                if at_target(&load, &st, &self.config.table) {
                    return Ok(());
                }
                if self.last > deadline {
                    return Err(anyhow!(
                        "before step {}: the table did not come to rest at 0° for the re-mount: {}",
                        step.index,
                        describe(&st)
                    )
                    .into());
                }
                next_poll = tokio::time::Instant::now() + POLL_MOVING;
            }
            tokio::select! {
                s = self.next_sample() => { s?; }
                _ = tokio::time::sleep_until(next_poll), if self.pending.is_empty() => {}
            }
        }
    }

    /// Waits for the operator, the stream drained and the table polled meanwhile (which feeds its watchdog).
    async fn wait_for(&mut self, op: &mut crate::engine::operator::OperatorLink) -> Result<Reply, Stop> {
        let mut next_poll = tokio::time::Instant::now();
        loop {
            if tokio::time::Instant::now() >= next_poll {
                let st = self.table.read_state().await?;
                self.recorder.table_state(self.time_ns(), st);
                self.check_chamber(None).await?;
                next_poll = tokio::time::Instant::now() + POLL_HOLDING;
            }
            tokio::select! {
                s = self.next_sample() => { s?; }
                r = op.replies.recv() => {
                    return Ok(r.unwrap_or_else(|| Reply::Abort("the operator's front end is gone".into())));
                }
                _ = tokio::time::sleep_until(next_poll), if self.pending.is_empty() => {}
            }
        }
    }

    /// The angle between the gravity direction the IMU measures now and the one `mount` gives at the table's
    /// present angles, degrees; with the IMU axes nearest to each (what it sees up, what was expected).
    async fn check_gravity(&mut self, mount: &Mount) -> Result<(f64, SignedAxis, SignedAxis), Stop> {
        let st = self.table.read_state().await?;
        let angles = st.map(|a| a.position_deg);
        let expected = frames::imu_inputs(&self.config.site, mount, &angles, &[0.0; 3]).specific_force_g;
        // Samples from now on: the ones queued may be from before the confirmation.
        self.pending.clear();
        let skip = (HANDS_OFF_S * self.procedure.sample_rate_hz).ceil() as u64;
        let from = self.last + skip;
        while self.next_sample().await?.counter < from {}
        let n = ((CHECK_S * self.procedure.sample_rate_hz).ceil() as usize).max(10);
        let mut sum = Vector3::zeros();
        for _ in 0..n {
            sum += Vector3::from(self.next_sample().await?.accel_g);
        }
        let seen = sum / n as f64 - self.accel_offset_g.unwrap_or_else(Vector3::zeros);
        if seen.norm() < 0.1 {
            return Err(anyhow!(
                "the IMU measures {:.3} g at rest: no gravity to check the re-mount against",
                seen.norm()
            )
            .into());
        }
        let angle = seen.angle(&expected).to_degrees();
        Ok((angle, SignedAxis::nearest(&seen), SignedAxis::nearest(&expected)))
    }
}
