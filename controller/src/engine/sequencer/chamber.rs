//! The temperature chamber of a thermal procedure: its commands, its soaks, and the watch on its alarms and
//! link.

use super::{describe, interlock_lost, Sequencer, Stop, CHAMBER_RECORD_EVERY, POLL_CHAMBER, POLL_HOLDING};
use anyhow::anyhow;
use ratectl_drivers::chamber::ChamberStatus;
use ratectl_procedures::procedure::{AxisDemand, ChamberCommand, Soak, Step};
use ratectl_recordings::EventKind;
use std::collections::VecDeque;

/// The temperature chamber: commands, soaks, and the watch on its alarms and link.
impl<'a> Sequencer<'a> {
    /// Polls the chamber when due: an alarm, or no answer, stops the run (the caller's `run_safely` then
    /// brings the table to rest and stops the chamber). Returns the status when it polled.
    pub(super) async fn check_chamber(&mut self, step: Option<&Step>) -> Result<Option<ChamberStatus>, Stop> {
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
    pub(super) async fn chamber_command(&mut self, step: &Step, c: &ChamberCommand) -> Result<(), Stop> {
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
