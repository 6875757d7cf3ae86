//! The documents a noise analysis is written as, and read back from: `ratectl allan --json` is one
//! [`AllanDocument`], a noise run's `noise.json` is a [`NoiseRunDocument`] (one analysis per static step), and
//! a noise run's `run --json` carries that under `noise`.
//!
//! The types are generic over a channel's noise parameters, because writing and reading do not hold the same
//! thing: the writer has the fit's [`NoiseParameters`], whose covariance stays in the process that made it;
//! a reader gets back [`ParameterTerms`], the part of the parameters the document carries that the fit's
//! noise model and the kalibr export take. Unknown fields are ignored, so that a newer writer's additions do
//! not break an older reader.
//!
//! JSON has no NaN: serde_json writes a non-finite number as `null`, and the curves and σ read it back as NaN.

use super::allan::{AllanCurve, AllanPoint};
use super::terms::{GaussMarkov, Kalibr, NoiseParameters, Term};
use super::Channel;
use serde::{Deserialize, Deserializer, Serialize};
use std::collections::BTreeMap;

/// One analysis of a stretch of data: every analysed channel's Allan curve and noise parameters.
///
/// A reader needs only `rate_hz` and each channel's `parameters`: the rest defaults when missing, so that a
/// document written by hand (or by another tool) with just the numbers reads.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct AllanDocument<P> {
    /// Where the data came from (a recording and step, or a CSV file).
    #[serde(default)]
    pub source: String,
    pub rate_hz: f64,
    /// Samples per channel.
    #[serde(default)]
    pub samples: usize,
    /// The channels analysed (all six, or those `--channels` named).
    pub channels: BTreeMap<Channel, ChannelAnalysis<P>>,
    /// The procedure step whose dwell this is, in a noise run's document.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub step: Option<u32>,
}

/// One channel's overlapping Allan deviation and the noise-term fit to it.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ChannelAnalysis<P> {
    /// The channel's unit (deg/s or g), which the deviations are in.
    #[serde(default)]
    pub unit: String,
    #[serde(default, deserialize_with = "nulls_as_nan")]
    pub tau_s: Vec<f64>,
    #[serde(default, deserialize_with = "nulls_as_nan")]
    pub adev: Vec<f64>,
    /// The confidence interval of each point (IEEE Std 952, from its equivalent degrees of freedom).
    #[serde(default, deserialize_with = "nulls_as_nan")]
    pub adev_lo: Vec<f64>,
    #[serde(default, deserialize_with = "nulls_as_nan")]
    pub adev_hi: Vec<f64>,
    #[serde(default, deserialize_with = "nulls_as_nan")]
    pub edf: Vec<f64>,
    /// The fitted noise parameters; `null` when the fit failed, and then `parameters_error` says why.
    pub parameters: Option<P>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub parameters_error: Option<String>,
    /// The other deviations (`allan --all-deviations`), by [`Deviation`](super::allan::Deviation) name.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub other: BTreeMap<String, DeviationCurve>,
}

/// A deviation curve with its confidence interval.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DeviationCurve {
    #[serde(deserialize_with = "nulls_as_nan")]
    pub tau_s: Vec<f64>,
    #[serde(deserialize_with = "nulls_as_nan")]
    pub dev: Vec<f64>,
    #[serde(deserialize_with = "nulls_as_nan")]
    pub lo: Vec<f64>,
    #[serde(deserialize_with = "nulls_as_nan")]
    pub hi: Vec<f64>,
}

/// A noise run's analyses: one per complete static dwell, in step order.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct NoiseRunDocument<P> {
    pub steps: Vec<AllanDocument<P>>,
}

/// What a reader takes back from a channel's `parameters`: the white noise and Gauss-Markov terms (the fit's
/// noise model) and the kalibr block (the kalibr export). Each may be missing; the reader that needs it says
/// so.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ParameterTerms {
    pub random_walk: Option<Term>,
    pub gauss_markov: Option<GaussMarkov>,
    #[serde(default)]
    pub kalibr: Kalibr,
}

impl From<&NoiseParameters> for ParameterTerms {
    fn from(p: &NoiseParameters) -> ParameterTerms {
        ParameterTerms {
            random_walk: p.random_walk.clone(),
            gauss_markov: p.gauss_markov.clone(),
            kalibr: p.kalibr.clone(),
        }
    }
}

impl<P> ChannelAnalysis<P> {
    /// The analysis of one channel's curve: its points, the fit's parameters (or why there are none) and the
    /// other deviations.
    pub fn new(channel: Channel, curve: &AllanCurve, parameters: Result<P, String>, other: &[AllanCurve]) -> Self {
        let col = |f| column(curve, f);
        let (parameters, parameters_error) = match parameters {
            Ok(p) => (Some(p), None),
            Err(e) => (None, Some(e)),
        };
        ChannelAnalysis {
            unit: channel.unit().to_string(),
            tau_s: col(|p| p.tau_s),
            adev: col(|p| p.dev),
            adev_lo: col(|p| p.lo),
            adev_hi: col(|p| p.hi),
            edf: col(|p| p.edf),
            parameters,
            parameters_error,
            other: other
                .iter()
                .map(|c| {
                    let curve = DeviationCurve {
                        tau_s: column(c, |p| p.tau_s),
                        dev: column(c, |p| p.dev),
                        lo: column(c, |p| p.lo),
                        hi: column(c, |p| p.hi),
                    };
                    (c.kind.name().to_string(), curve)
                })
                .collect(),
        }
    }
}

/// One field of every point of a curve, as a document's column.
fn column(curve: &AllanCurve, field: fn(&AllanPoint) -> f64) -> Vec<f64> {
    curve.points.iter().map(field).collect()
}

/// A number, with `null` (what serde_json writes for NaN and ±∞) read as NaN.
pub(crate) fn null_as_nan<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// [`null_as_nan`] for a list of numbers.
fn nulls_as_nan<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
    let v = Vec::<Option<f64>>::deserialize(d)?;
    Ok(v.into_iter().map(|x| x.unwrap_or(f64::NAN)).collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::noise::allan::{deviation, Deviation, TauSpec};
    use crate::noise::terms::fit;
    use rand::{Rng, SeedableRng};

    fn white(n: usize, seed: u64) -> Vec<f64> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| (0..12).map(|_| rng.random::<f64>()).sum::<f64>() - 6.0)
            .collect()
    }

    /// What is written reads back: the terms the readers take equal the fit's, to the last bit, and a curve
    /// point that is not a number comes back as one that is not either.
    #[test]
    fn a_written_analysis_reads_back_with_the_fits_terms() {
        let x: Vec<f64> = white(200_000, 7).iter().map(|v| 0.01 * v).collect();
        let curve = deviation(&x, 100.0, &TauSpec::Octave, Deviation::Oadev).unwrap();
        let params = fit(&curve, Channel::Gy).unwrap();
        let mut analysis = ChannelAnalysis::new(Channel::Gy, &curve, Ok(params.clone()), &[]);
        analysis.adev_hi[0] = f64::NAN;
        let written = AllanDocument {
            source: "white noise".into(),
            rate_hz: 100.0,
            samples: x.len(),
            channels: BTreeMap::from([(Channel::Gy, analysis)]),
            step: Some(3),
        };
        let json = serde_json::to_string(&NoiseRunDocument { steps: vec![written] }).unwrap();
        let read: NoiseRunDocument<ParameterTerms> = serde_json::from_str(&json).unwrap();
        let doc = &read.steps[0];
        assert_eq!((doc.step, doc.samples, doc.rate_hz), (Some(3), x.len(), 100.0));
        let gy = &doc.channels[&Channel::Gy];
        assert_eq!(gy.parameters.as_ref(), Some(&ParameterTerms::from(&params)));
        assert!(params.random_walk.is_some(), "white noise has a random walk term");
        assert!(gy.adev_hi[0].is_nan());
        assert_eq!(
            gy.adev[1..],
            curve.points[1..].iter().map(|p| p.dev).collect::<Vec<_>>()[..]
        );
    }

    /// A failed fit is written as `null` parameters with the reason, and the other deviations by name.
    #[test]
    fn a_failed_fit_and_the_other_deviations_are_named() {
        let x = white(4_000, 8);
        let curve = deviation(&x, 100.0, &TauSpec::Octave, Deviation::Oadev).unwrap();
        let mdev = deviation(&x, 100.0, &TauSpec::Octave, Deviation::Mdev).unwrap();
        let a = ChannelAnalysis::<NoiseParameters>::new(Channel::Az, &curve, Err("too short".into()), &[mdev]);
        let v = serde_json::to_value(&a).unwrap();
        assert!(v["parameters"].is_null());
        assert_eq!(v["parameters_error"], "too short");
        assert_eq!(v["unit"], "g");
        let len = |k: &str| v["other"]["mdev"][k].as_array().map_or(0, Vec::len);
        assert!(len("dev") > 3 && len("dev") == len("tau_s"), "{}", v["other"]);
    }
}
