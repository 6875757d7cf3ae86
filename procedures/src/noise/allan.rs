//! Allan-family deviations of rate data: the overlapping and non-overlapping Allan deviation, the modified
//! Allan deviation and the (overlapping) Hadamard deviation, by the definitions of IEEE Std 952 and
//! NIST SP 1065, each with a confidence interval from its equivalent degrees of freedom.
//!
//! Conventions follow allantools (frequency data integrated to phase with a leading zero; averaging factors
//! from `octave`, `decade` or explicit τ), so results can be compared one to one.

use crate::Result;
use serde::{Deserialize, Serialize};

/// Which deviation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Deviation {
    /// Non-overlapping Allan deviation.
    Adev,
    /// Overlapping Allan deviation.
    Oadev,
    /// Modified Allan deviation.
    Mdev,
    /// Non-overlapping Hadamard deviation.
    Hdev,
    /// Overlapping Hadamard deviation.
    Ohdev,
}

/// Which averaging times.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum TauSpec {
    /// m = 1, 2, 4, 8, …
    Octave,
    /// m = 1, 2, 4, 10, 20, 40, 100, …
    Decade,
    /// Explicit τ in seconds, rounded to whole samples.
    List(Vec<f64>),
}

/// One averaging time of a curve.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AllanPoint {
    /// τ = m / rate, s.
    pub tau_s: f64,
    /// Averaging factor, samples.
    pub m: usize,
    /// The deviation, in the channel's units.
    pub dev: f64,
    /// Number of terms summed.
    pub n: usize,
    /// Equivalent degrees of freedom.
    pub edf: f64,
    /// 68.3 % (1σ) confidence interval of `dev`.
    pub lo: f64,
    pub hi: f64,
}

/// A deviation over averaging times.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AllanCurve {
    pub kind: Deviation,
    pub rate_hz: f64,
    /// Samples of rate data the curve came from.
    pub samples: usize,
    pub points: Vec<AllanPoint>,
}

/// The deviation `kind` of the rate data `y` sampled at `rate_hz`.
pub fn deviation(y: &[f64], rate_hz: f64, taus: &TauSpec, kind: Deviation) -> Result<AllanCurve> {
    let _ = (y, rate_hz, taus, kind);
    Err(crate::Error::Analysis("allan: not implemented yet".into()))
}
