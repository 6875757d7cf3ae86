//! What a noise or rotation-modulation procedure's run concludes: the Allan analysis of every static dwell,
//! or the modulation comparison of its static and turning dwells, computed as `ratectl allan` and
//! `ratectl modulation` compute them from a recording.

use crate::cli::analysis::{allan_channels, allan_document, allan_text, modulation_analysis, modulation_text, Data};
use crate::engine::dataset;
use anyhow::{bail, Context as _, Result};
use ratectl_procedures::estimate::fit::StepData;
use ratectl_procedures::noise::allan::TauSpec;
use ratectl_procedures::noise::document::{AllanDocument, NoiseRunDocument};
use ratectl_procedures::noise::Channel;
use ratectl_procedures::procedure::StepKind;
use serde_json::Value;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// A dwell's samples as a series, with its step's kind.
pub struct DwellSeries {
    pub step: u32,
    pub kind: StepKind,
    pub data: Data,
}

/// The dwells of `steps` as sample series, read back from the recordings: a run keeps only each dwell's
/// statistics, and its recording every sample. `earlier` are a resumed run's earlier parts (closed), oldest
/// first; `current` is this run's recording, which the recorder must have flushed (it is still open). A step
/// takes its dwell from the last part that has one, as the run's own step data did. `name` is the procedure's.
pub fn read_dwells(earlier: &[PathBuf], current: &Path, steps: &[StepData], name: &str) -> Result<Vec<DwellSeries>> {
    let mut found: HashMap<u32, DwellSeries> = HashMap::new();
    for (path, whole) in earlier.iter().map(|p| (p.as_path(), true)).chain([(current, false)]) {
        let rec = if whole {
            ratectl_recordings::read(path)
        } else {
            ratectl_recordings::read_unfinished(path)
        }
        .with_context(|| format!("reading the run's dwells back from {}", path.display()))?;
        for d in dataset::dwells(&rec, &path.display().to_string())? {
            let series = DwellSeries {
                step: d.step,
                kind: d.kind,
                data: Data::from_dwell(&rec, &d, name),
            };
            found.insert(d.step, series);
        }
    }
    steps
        .iter()
        .map(|s| {
            let d = found
                .remove(&s.index)
                .with_context(|| format!("{name}: step {}'s dwell is not in the recording", s.index))?;
            if d.data.gyro_dps.len() as u64 != s.samples() {
                bail!(
                    "{name}: step {}'s dwell has {} samples in the recording, the run took {}",
                    s.index,
                    d.data.gyro_dps.len(),
                    s.samples()
                );
            }
            Ok(d)
        })
        .collect()
}

/// The noise report of a noise procedure's run, as JSON and as text: every static dwell's Allan analysis.
pub fn noise_report(dwells: Vec<DwellSeries>, name: &str) -> Result<(Value, String)> {
    let analysed = dwells
        .into_iter()
        .filter(|d| d.kind == StepKind::Static)
        .map(|DwellSeries { step: index, data, .. }| {
            let result = allan_channels(&data, &Channel::ALL, &TauSpec::Octave, false)?;
            Ok((index, data, result))
        })
        .collect::<Result<Vec<_>>>()?;
    if analysed.is_empty() {
        bail!("{name}: no complete static dwell to analyse");
    }
    let steps = analysed
        .iter()
        .map(|(index, data, result)| AllanDocument {
            step: Some(*index),
            ..allan_document(data, result)
        })
        .collect();
    let text = analysed
        .iter()
        .map(|(_, data, result)| allan_text(data, result))
        .collect();
    Ok((serde_json::to_value(NoiseRunDocument { steps })?, text))
}

/// The modulation report of a rotation-modulation run: its first static and first turning dwell.
pub fn modulation_report(dwells: Vec<DwellSeries>, name: &str) -> Result<(Value, String)> {
    let (mut still, mut turning) = (None, None);
    for d in dwells {
        let slot = if d.kind == StepKind::Static {
            &mut still
        } else {
            &mut turning
        };
        if slot.is_none() {
            *slot = Some(d.data);
        }
    }
    let missing = |k: &str| format!("{name}: no complete {k} dwell");
    let doc = modulation_analysis(
        &still.with_context(|| missing("static"))?,
        &turning.with_context(|| missing("rate"))?,
    )?;
    let text = modulation_text(&doc);
    Ok((doc, text))
}
