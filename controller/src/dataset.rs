//! Rebuilds the fit's step data from a recording: the dwell segments that the procedure events delimit.
//!
//! A `dwell_start` event names the first sample of a dwell and a `dwell_end` its last; a dwell that was
//! measured again after a gap has several `dwell_start`s, and the last one before its `dwell_end` counts.

use anyhow::{bail, Result};
use ratectl_procedures::fit::StepData;
use ratectl_procedures::procedure::StepKind;
use ratectl_recordings::Recording;
use std::collections::HashMap;

pub fn steps_from_recording(rec: &Recording, name: &str) -> Result<Vec<StepData>> {
    let index: HashMap<u64, usize> = rec.imu.iter().enumerate().map(|(i, s)| (s.counter, i)).collect();
    let mut starts: HashMap<u32, u64> = HashMap::new();
    let mut out = Vec::new();
    for (_, e) in &rec.events {
        match e.event.as_str() {
            "dwell_start" => {
                starts.insert(e.step, e.sample);
            }
            "dwell_end" => {
                let Some(&first) = starts.get(&e.step) else {
                    bail!("{name}: step {} has a dwell_end without a dwell_start", e.step);
                };
                let (Some(f), Some(w)) = (e.specific_force_g, e.angular_rate_dps) else {
                    bail!(
                        "{name}: the dwell_end event of step {} carries no reference vectors",
                        e.step
                    );
                };
                let kind = match e.kind.as_deref() {
                    Some("static") => StepKind::Static,
                    Some("rate") => StepKind::Rate,
                    other => bail!(
                        "{name}: step {} has kind {other:?}, expected \"static\" or \"rate\"",
                        e.step
                    ),
                };
                let (Some(&a), Some(&b)) = (index.get(&first), index.get(&e.sample)) else {
                    bail!(
                        "{name}: the samples {first}..={} of step {}'s dwell are not in /imu",
                        e.sample,
                        e.step
                    );
                };
                let seg = &rec.imu[a..=b];
                if seg.len() as u64 != e.sample - first + 1 {
                    bail!(
                        "{name}: the dwell of step {} misses samples ({} of {})",
                        e.step,
                        seg.len(),
                        e.sample - first + 1
                    );
                }
                out.push(StepData {
                    index: e.step,
                    kind,
                    specific_force_g: f.into(),
                    angular_rate_dps: w.into(),
                    gyro_dps: seg.iter().map(|s| s.gyro_dps).collect(),
                    accel_g: seg.iter().map(|s| s.accel_g).collect(),
                });
            }
            _ => {}
        }
    }
    if out.is_empty() {
        bail!("{name}: the recording has no complete dwell (no dwell_start/dwell_end events on /procedure/events)");
    }
    Ok(out)
}
