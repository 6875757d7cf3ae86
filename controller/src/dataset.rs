//! Rebuilds the data of a run from its recording: the dwell segments that the procedure events delimit, as
//! the fit's step data or as contiguous sample series for the noise analyses.
//!
//! A `dwell_start` event names the first sample of a dwell and a `dwell_end` its last; a dwell that was
//! measured again after a gap has several `dwell_start`s, and the last one before its `dwell_end` counts.

use anyhow::{bail, Result};
use ratectl_drivers::bridge::ImuSample;
use ratectl_procedures::fit::StepData;
use ratectl_procedures::procedure::StepKind;
use ratectl_recordings::Recording;
use std::collections::HashMap;

/// One complete dwell of a recording.
#[derive(Debug, Clone)]
pub struct Dwell<'a> {
    pub step: u32,
    pub kind: StepKind,
    pub specific_force_g: [f64; 3],
    pub angular_rate_dps: [f64; 3],
    /// IMU sample counter of the first sample.
    pub first_sample: u64,
    /// The samples, contiguous.
    pub samples: &'a [ImuSample],
}

/// Every complete dwell, in recording order.
pub fn dwells<'a>(rec: &'a Recording, name: &str) -> Result<Vec<Dwell<'a>>> {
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
                out.push(Dwell {
                    step: e.step,
                    kind,
                    specific_force_g: f,
                    angular_rate_dps: w,
                    first_sample: first,
                    samples: seg,
                });
            }
            _ => {}
        }
    }
    Ok(out)
}

pub fn steps_from_recording(rec: &Recording, name: &str) -> Result<Vec<StepData>> {
    let out: Vec<StepData> = dwells(rec, name)?
        .into_iter()
        .map(|d| StepData {
            index: d.step,
            kind: d.kind,
            specific_force_g: d.specific_force_g.into(),
            angular_rate_dps: d.angular_rate_dps.into(),
            gyro_dps: d.samples.iter().map(|s| s.gyro_dps).collect(),
            accel_g: d.samples.iter().map(|s| s.accel_g).collect(),
        })
        .collect();
    if out.is_empty() {
        bail!("{name}: the recording has no complete dwell (no dwell_start/dwell_end events on /procedure/events)");
    }
    Ok(out)
}
