//! Rebuilds the data of a run from its recording: the dwell segments that the procedure events delimit, as
//! the fit's step data or as contiguous sample series for the noise analyses.
//!
//! A `dwell_start` event names the first sample of a dwell and a `dwell_end` its last; a dwell that was
//! measured again after a gap has several `dwell_start`s, and the last one before its `dwell_end` counts.
//!
//! A step that the run re-measured after its fit flagged it (a `step_remeasure` event, then the step's
//! events again) has several complete dwells. The last one is the step's data, in the place of the step's
//! first dwell (procedure order); the earlier ones stay in the recording and are skipped here, so an offline
//! fit uses the same data as the run's own final fit did.

use anyhow::{bail, Result};
use ratectl_drivers::bridge::ImuSample;
use ratectl_procedures::estimate::dwell::DwellStats;
use ratectl_procedures::procedure::StepKind;
use ratectl_recordings::{EventKind, ProcedureEvent, Recording};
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

/// Where one step's last complete dwell lies in a recording's events.
#[derive(Debug, Clone, Copy)]
pub struct DwellSpan<'a> {
    pub step: u32,
    /// IMU sample counter of the dwell's first sample: the last `dwell_start` of the step before its
    /// `dwell_end`.
    pub first_sample: u64,
    /// The `dwell_end` event: its `sample` is the dwell's last sample, and it carries the step's kind and
    /// reference vectors.
    pub end: &'a ProcedureEvent,
    /// How many complete dwells the step has (more than one when it was re-measured); this is the last.
    pub complete: u32,
}

/// The segmentation of a run into dwells, from its events alone: every step's last complete dwell, in the
/// order of the steps' first complete dwells (procedure order). `name` names the recording in errors.
pub fn dwell_spans<'a>(events: &'a [(u64, ProcedureEvent)], name: &str) -> Result<Vec<DwellSpan<'a>>> {
    let mut starts: HashMap<u32, u64> = HashMap::new();
    // Where each step's dwell is in `out`.
    let mut slot: HashMap<u32, usize> = HashMap::new();
    let mut out: Vec<DwellSpan<'a>> = Vec::new();
    for (_, e) in events {
        match e.event {
            EventKind::DwellStart => {
                starts.insert(e.step, e.sample);
            }
            EventKind::DwellEnd => {
                let Some(&first) = starts.get(&e.step) else {
                    bail!("{name}: step {} has a dwell_end without a dwell_start", e.step);
                };
                if e.sample < first {
                    bail!(
                        "{name}: step {}'s dwell ends at sample {} before it starts ({first})",
                        e.step,
                        e.sample
                    );
                }
                let span = DwellSpan {
                    step: e.step,
                    first_sample: first,
                    end: e,
                    complete: 1,
                };
                match slot.get(&e.step) {
                    Some(&i) => {
                        let complete = out[i].complete + 1;
                        out[i] = DwellSpan { complete, ..span };
                    }
                    None => {
                        slot.insert(e.step, out.len());
                        out.push(span);
                    }
                }
            }
            _ => {}
        }
    }
    Ok(out)
}

/// The complete dwell of every step, in the order of the steps' first dwells; a step with several complete
/// dwells (re-measured) has its last.
pub fn dwells<'a>(rec: &'a Recording, name: &str) -> Result<Vec<Dwell<'a>>> {
    let index: HashMap<u64, usize> = rec.imu.iter().enumerate().map(|(i, s)| (s.counter, i)).collect();
    dwell_spans(&rec.events, name)?
        .into_iter()
        .map(|span| {
            let (e, first) = (span.end, span.first_sample);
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
            let Some(seg) = rec.imu.get(a..=b) else {
                bail!(
                    "{name}: the samples of step {}'s dwell are out of order in /imu",
                    e.step
                );
            };
            if seg.len() as u64 != e.sample - first + 1 {
                bail!(
                    "{name}: the dwell of step {} misses samples ({} of {})",
                    e.step,
                    seg.len(),
                    e.sample - first + 1
                );
            }
            Ok(Dwell {
                step: e.step,
                kind,
                specific_force_g: f,
                angular_rate_dps: w,
                first_sample: first,
                samples: seg,
            })
        })
        .collect()
}

/// The fit's statistics of a dwell's samples.
pub fn dwell_stats(samples: &[ImuSample]) -> DwellStats {
    let mut stats = DwellStats::new(samples.len() as u64);
    samples.iter().for_each(|s| stats.push(s.gyro_dps, s.accel_g));
    stats
}

/// Recordings for the tests of what reads them back (here and in `resume`).
#[cfg(test)]
pub(crate) mod fixture {
    use ratectl_drivers::bridge::ImuSample;
    use ratectl_recordings::{EventKind, ProcedureEvent, Recording};

    /// Samples `counters`, at rest, with gyro x reading the counter: a dwell's samples say which they are.
    pub fn counted_samples(counters: std::ops::Range<u64>) -> Vec<ImuSample> {
        counters
            .map(|k| ImuSample {
                counter: k,
                gyro_dps: [k as f64, 0.0, 0.0],
                accel_g: [0.0, 0.0, 1.0],
                temp_c: 25.0,
                diag: 0,
                mag_ut: None,
            })
            .collect()
    }

    /// A static step's event at `sample`, keyed by its sample as a recording keeps it.
    pub fn event(event: EventKind, step: u32, sample: u64) -> (u64, ProcedureEvent) {
        let e = ProcedureEvent {
            event,
            step,
            kind: Some("static".into()),
            specific_force_g: Some([0.0, 0.0, 1.0]),
            angular_rate_dps: Some([0.0; 3]),
            sample,
            message: None,
        };
        (sample, e)
    }

    /// A 1 kHz recording of these samples and events.
    pub fn recording(imu: Vec<ImuSample>, events: Vec<(u64, ProcedureEvent)>) -> Recording {
        Recording {
            sample_rate_hz: 1000.0,
            imu,
            events,
            ..Default::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::fixture::{counted_samples, event, recording};
    use super::*;

    #[test]
    fn a_re_measured_step_keeps_its_place_and_takes_its_last_dwell() {
        let imu = counted_samples(0..100);
        let events = vec![
            event(EventKind::DwellStart, 1, 10),
            event(EventKind::DwellEnd, 1, 19),
            event(EventKind::DwellStart, 2, 30),
            event(EventKind::DwellEnd, 2, 39),
            // Step 1 re-measured after the fit; an interrupted dwell first, then a complete one.
            event(EventKind::StepRemeasure, 1, 50),
            event(EventKind::DwellStart, 1, 60),
            event(EventKind::DwellStart, 1, 70),
            event(EventKind::DwellEnd, 1, 74),
        ];
        let rec = recording(imu, events);
        let spans = dwell_spans(&rec.events, "test").unwrap();
        assert_eq!(
            spans
                .iter()
                .map(|s| (s.step, s.first_sample, s.end.sample, s.complete))
                .collect::<Vec<_>>(),
            [(1, 70, 74, 2), (2, 30, 39, 1)]
        );
        let d = dwells(&rec, "test").unwrap();
        assert_eq!(d.iter().map(|d| d.step).collect::<Vec<_>>(), [1, 2]);
        assert_eq!((d[0].first_sample, d[0].samples.len()), (70, 5));
        assert_eq!((d[1].first_sample, d[1].samples.len()), (30, 10));
        let steps = crate::engine::resume::steps_from_parts(&[("test".into(), &rec)]).unwrap();
        // The samples 70 to 74, by their mean and spread.
        assert_eq!((steps[0].samples(), steps[0].mean_gyro_dps()[0]), (5, 72.0));
        assert_eq!(steps[0].stats.variance(0), 2.5);
    }
}
