//! What a noise or rotation-modulation procedure's run concludes: the Allan analysis of every static dwell,
//! or the modulation comparison of its static and turning dwells, computed as `ratectl allan` and
//! `ratectl modulation` compute them from a recording.

use crate::cli::analysis::{allan_channels, allan_document, allan_text, modulation_analysis, modulation_text, Data};
use anyhow::{bail, Context as _, Result};
use ratectl_procedures::estimate::fit::StepData;
use ratectl_procedures::noise::allan::TauSpec;
use ratectl_procedures::noise::document::{AllanDocument, NoiseRunDocument};
use ratectl_procedures::noise::Channel;
use ratectl_procedures::procedure::StepKind;
use serde_json::Value;

/// The noise report of a noise procedure's run, as JSON and as text: every static dwell's Allan analysis.
pub fn noise_report(steps: Vec<StepData>, rate_hz: f64, name: &str) -> Result<(Value, String)> {
    let analysed = steps
        .into_iter()
        .filter(|s| s.kind == StepKind::Static)
        .map(|st| {
            let index = st.index;
            let data = Data::from_step(st, rate_hz, name);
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
pub fn modulation_report(steps: Vec<StepData>, rate_hz: f64, name: &str) -> Result<(Value, String)> {
    let (mut still, mut turning) = (None, None);
    for s in steps {
        let slot = if s.kind == StepKind::Static {
            &mut still
        } else {
            &mut turning
        };
        if slot.is_none() {
            *slot = Some(Data::from_step(s, rate_hz, name));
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
