//! Allan-family deviations of rate data: the overlapping and non-overlapping Allan deviation, the modified
//! Allan deviation and the (overlapping) Hadamard deviation, by the definitions of IEEE Std 952 and
//! NIST SP 1065, each with a confidence interval from its equivalent degrees of freedom.
//!
//! Conventions follow allantools (frequency data integrated to phase with a leading zero; averaging factors
//! from `octave`, `decade` or explicit τ), so results can be compared one to one.
//!
//! Each τ costs O(N): the overlapping sums of all τ come from one blocked sweep over the phase, the modified
//! deviation keeps a running sum of its inner sum instead of re-adding m terms. A call holds one phase
//! array of N + 1 values; [`oadev_channels`] one per thread.
//!
//! The confidence interval assumes the power-law noise type read off the curve's local slope (see
//! `noise_alpha`) and takes the EDF from NIST SP 1065 Table 5 for the overlapping ADEV and from Greenhall's
//! algorithm for the others; both are approximations (tested against the exact EDF of white FM).

use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use statrs::distribution::{ChiSquared, Continuous, ContinuousCDF, Normal};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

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

impl Deviation {
    pub const ALL: [Deviation; 5] = [
        Deviation::Adev,
        Deviation::Oadev,
        Deviation::Mdev,
        Deviation::Hdev,
        Deviation::Ohdev,
    ];

    /// `adev` … `ohdev`, as in allantools and in JSON.
    pub fn name(self) -> &'static str {
        match self {
            Deviation::Adev => "adev",
            Deviation::Oadev => "oadev",
            Deviation::Mdev => "mdev",
            Deviation::Hdev => "hdev",
            Deviation::Ohdev => "ohdev",
        }
    }

    /// Number of terms the estimator sums at averaging factor `m` over `samples` rate samples (allantools'
    /// `n`; phase has `samples + 1` points). Negative when the data are too short.
    fn terms(self, m: usize, samples: usize) -> i64 {
        let (m, n) = (m as i64, samples as i64);
        match self {
            Deviation::Oadev => n + 1 - 2 * m,
            Deviation::Adev => n / m - 1,
            Deviation::Mdev => n + 2 - 3 * m,
            Deviation::Hdev => n / m - 2,
            Deviation::Ohdev => n + 1 - 3 * m,
        }
    }

    /// The fewest rate samples that give two terms at averaging factor `m` (allantools drops a point with
    /// one term).
    fn samples_needed(self, m: f64) -> f64 {
        match self {
            Deviation::Oadev => 2.0 * m + 1.0,
            Deviation::Adev | Deviation::Mdev => 3.0 * m,
            Deviation::Hdev => 4.0 * m,
            Deviation::Ohdev => 3.0 * m + 1.0,
        }
    }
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
    /// Power-law noise type the EDF assumes: the exponent α of the frequency PSD S_y(f) ∝ f^α
    /// (2 white PM, 1 flicker PM, 0 white FM, −1 flicker FM, −2 random-walk FM, −3, −4 for Hadamard).
    pub alpha: i8,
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

/// Parses `octave`, `decade` or a comma-separated list of positive τ in seconds (`0.01,0.1,1,10`).
pub fn parse_taus(s: &str) -> Result<TauSpec> {
    match s.trim() {
        "octave" => return Ok(TauSpec::Octave),
        "decade" => return Ok(TauSpec::Decade),
        _ => {}
    }
    let mut taus = Vec::new();
    for item in s.split(',').map(str::trim) {
        match item.parse::<f64>() {
            Ok(t) if t.is_finite() && t > 0.0 => taus.push(t),
            _ => {
                return Err(Error::Analysis(format!(
                    "averaging time '{item}' is not a positive number of seconds: expected octave, decade or a \
                     list such as 0.01,0.1,1"
                )))
            }
        }
    }
    Ok(TauSpec::List(taus))
}

/// The deviation `kind` of the rate data `y` sampled at `rate_hz`.
pub fn deviation(y: &[f64], rate_hz: f64, taus: &TauSpec, kind: Deviation) -> Result<AllanCurve> {
    let mut phase = Vec::new();
    deviation_into("rate data", y, rate_hz, taus, kind, &mut phase)
}

/// The overlapping Allan deviation of several named channels, computed in parallel (one phase array per
/// thread). An error names the channel.
pub fn oadev_channels(channels: &[(&str, &[f64])], rate_hz: f64, taus: &TauSpec) -> Result<Vec<AllanCurve>> {
    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(channels.len())
        .max(1);
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<Result<AllanCurve>>>> = Mutex::new((0..channels.len()).map(|_| None).collect());
    std::thread::scope(|scope| {
        for _ in 0..threads {
            scope.spawn(|| {
                let mut phase = Vec::new();
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    let Some((name, y)) = channels.get(i) else { break };
                    let r = deviation_into(name, y, rate_hz, taus, Deviation::Oadev, &mut phase);
                    if let Ok(mut all) = results.lock() {
                        all[i] = Some(r);
                    }
                }
            });
        }
    });
    let all = results
        .into_inner()
        .map_err(|_| Error::Analysis("oadev: a worker thread failed".into()))?;
    all.into_iter()
        .enumerate()
        .map(|(i, r)| r.unwrap_or_else(|| Err(Error::Analysis(format!("{}: not computed", channels[i].0)))))
        .collect()
}

fn deviation_into(
    name: &str,
    y: &[f64],
    rate_hz: f64,
    taus: &TauSpec,
    kind: Deviation,
    phase: &mut Vec<f64>,
) -> Result<AllanCurve> {
    if !(rate_hz.is_finite() && rate_hz > 0.0) {
        return Err(Error::Analysis(format!(
            "{}: sample rate {rate_hz} Hz is not a positive finite number",
            kind.name()
        )));
    }
    if y.len() < 3 {
        return Err(Error::Analysis(format!(
            "{name}: {} needs at least 3 samples, have {}",
            kind.name(),
            y.len()
        )));
    }
    super::check_finite(name, y)?;
    let ms = averaging_factors(y.len(), rate_hz, taus, kind)?;
    to_phase(y, rate_hz, phase);
    let mut points: Vec<AllanPoint> = ms
        .iter()
        .zip(sums(phase, &ms, kind))
        .map(|(&m, (sum, n))| {
            let mf = m as f64;
            let dev = match kind {
                Deviation::Oadev | Deviation::Adev => (sum / (2.0 * n as f64)).sqrt() / mf * rate_hz,
                Deviation::Ohdev | Deviation::Hdev => (sum / 6.0 / n as f64).sqrt() / mf * rate_hz,
                Deviation::Mdev => {
                    let tau = mf / rate_hz;
                    (sum / (2.0 * mf * mf * tau * tau * n as f64)).sqrt()
                }
            };
            AllanPoint {
                tau_s: mf / rate_hz,
                m,
                dev,
                n,
                edf: f64::NAN,
                lo: f64::NAN,
                hi: f64::NAN,
                alpha: 0,
            }
        })
        .collect();
    add_confidence(&mut points, kind, phase.len());
    Ok(AllanCurve {
        kind,
        rate_hz,
        samples: y.len(),
        points,
    })
}

/// Phase x = cumsum(y − ȳ)/rate with a leading zero (allantools `frequency2phase`). Removing the mean first
/// keeps x near zero, so the differences below do not cancel a large ramp (an accelerometer sits at 1 g).
fn to_phase(y: &[f64], rate_hz: f64, phase: &mut Vec<f64>) {
    let mean = y.iter().sum::<f64>() / y.len() as f64;
    let dt = 1.0 / rate_hz;
    phase.clear();
    phase.reserve_exact(y.len() + 1);
    phase.push(0.0);
    let mut s = 0.0;
    phase.extend(y.iter().map(|v| {
        s += v - mean;
        s * dt
    }));
}

/// allantools `tau_generator` on the phase array (length `samples + 1`), then `remove_small_ns`. An
/// explicit τ that rounds to no sample or leaves fewer than two terms is an error; the generated grids are
/// cut to what the data support.
fn averaging_factors(samples: usize, rate_hz: f64, taus: &TauSpec, kind: Deviation) -> Result<Vec<usize>> {
    let phase_len = samples + 1;
    let mut ms: Vec<usize> = match taus {
        TauSpec::Octave => (0..=phase_len.ilog2()).map(|k| 1usize << k).collect(),
        TauSpec::Decade => (0..=phase_len.ilog10())
            .flat_map(|k| [1, 2, 4].map(|f| f * 10usize.pow(k)))
            .collect(),
        TauSpec::List(list) => {
            if list.is_empty() {
                return Err(Error::Analysis(format!("{}: no averaging times given", kind.name())));
            }
            let mut ms = Vec::with_capacity(list.len());
            for &tau in list {
                if !(tau.is_finite() && tau > 0.0) {
                    return Err(Error::Analysis(format!(
                        "{}: tau {tau} s is not a positive number of seconds",
                        kind.name()
                    )));
                }
                // numpy's round: half to even.
                let m = (tau * rate_hz).round_ties_even();
                if m < 1.0 {
                    return Err(Error::Analysis(format!(
                        "{}: tau {tau} s is shorter than one sample at {rate_hz} Hz",
                        kind.name()
                    )));
                }
                let need = kind.samples_needed(m);
                if need > samples as f64 {
                    return Err(Error::Analysis(format!(
                        "tau {tau} s needs at least {need:.0} samples for {}, have {samples}",
                        kind.name()
                    )));
                }
                ms.push(m as usize);
            }
            ms
        }
    };
    ms.retain(|&m| m > 0 && m < phase_len && kind.terms(m, samples) > 1);
    ms.sort_unstable();
    ms.dedup();
    if ms.is_empty() {
        return Err(Error::Analysis(format!(
            "{}: no averaging time leaves two terms with {samples} samples",
            kind.name()
        )));
    }
    Ok(ms)
}

fn second(x0: f64, x1: f64, x2: f64, _: f64) -> f64 {
    x2 - 2.0 * x1 + x0
}

fn third(x0: f64, x1: f64, x2: f64, x3: f64) -> f64 {
    x3 - 3.0 * x2 + 3.0 * x1 - x0
}

/// For each averaging factor, the sum of squares the deviation `kind` divides by its normalisation, and
/// its number of terms.
fn sums(x: &[f64], ms: &[usize], kind: Deviation) -> Vec<(f64, usize)> {
    match kind {
        Deviation::Oadev => overlapping_sums(x, ms, second, 2),
        Deviation::Ohdev => overlapping_sums(x, ms, third, 3),
        Deviation::Adev => ms.iter().map(|&m| sum_sq(x, m, m, second, 2)).collect(),
        Deviation::Hdev => ms.iter().map(|&m| sum_sq(x, m, m, third, 3)).collect(),
        Deviation::Mdev => ms.iter().map(|&m| mdev_sum(x, m)).collect(),
    }
}

/// The overlapping sums for every m in one sweep over the phase, block by block: a block's phase values
/// serve every τ while they are in cache (the octave offsets 2m and m of consecutive τ coincide), so the
/// array streams from memory about once instead of once per τ, the limit for long records.
fn overlapping_sums(
    x: &[f64],
    ms: &[usize],
    d: impl Fn(f64, f64, f64, f64) -> f64 + Copy,
    order: usize,
) -> Vec<(f64, usize)> {
    const BLOCK: usize = 2048;
    let terms: Vec<usize> = ms.iter().map(|&m| x.len().saturating_sub(order * m)).collect();
    let mut out: Vec<(f64, usize)> = terms.iter().map(|&n| (0.0, n)).collect();
    let longest = terms.iter().copied().max().unwrap_or(0);
    for i0 in (0..longest).step_by(BLOCK) {
        for ((&m, &n), acc) in ms.iter().zip(&terms).zip(out.iter_mut()) {
            let end = (i0 + BLOCK).min(n);
            if end > i0 {
                acc.0 += sum_sq(&x[i0..end + order * m], m, 1, d, order).0;
            }
        }
    }
    out
}

/// v_j = Σ_{i=j}^{j+m−1} (x_{i+2m} − 2x_{i+m} + x_i), updated by one third difference per step; Σ v_j².
fn mdev_sum(x: &[f64], m: usize) -> (f64, usize) {
    let v0: f64 = (0..m).map(|i| second(x[i], x[i + m], x[i + 2 * m], 0.0)).sum();
    let e = x.len() - 3 * m;
    let mut s = v0 * v0;
    let mut c = 0.0;
    for (((x0, x1), x2), x3) in x[..e]
        .iter()
        .zip(&x[m..m + e])
        .zip(&x[2 * m..2 * m + e])
        .zip(&x[3 * m..])
    {
        c += third(*x0, *x1, *x2, *x3);
        let v = v0 + c;
        s += v * v;
    }
    (s, e + 1)
}

/// Σ d(x_i, x_{i+m}, x_{i+2m}, x_{i+3m})² over i = 0, stride, 2·stride, … while x_{i+order·m} exists, and the
/// number of terms. Four accumulators let the stride-1 loop vectorise and keep the rounding error small.
#[inline(always)]
fn sum_sq(x: &[f64], m: usize, stride: usize, d: impl Fn(f64, f64, f64, f64) -> f64, order: usize) -> (f64, usize) {
    let span = order * m;
    if x.len() <= span {
        return (0.0, 0);
    }
    let n = (x.len() - span).div_ceil(stride);
    if stride != 1 {
        let s = (0..n)
            .map(|k| {
                let i = k * stride;
                let x3 = if order == 3 { x[i + 3 * m] } else { 0.0 };
                let v = d(x[i], x[i + m], x[i + 2 * m], x3);
                v * v
            })
            .sum();
        return (s, n);
    }
    let a = &x[..n];
    let b = &x[m..m + n];
    let c = &x[2 * m..2 * m + n];
    // For second differences the fourth slice is unused; reuse `c` so the zip stays in bounds.
    let e = if order == 3 { &x[3 * m..3 * m + n] } else { c };
    let mut acc = [0.0f64; 4];
    let quads = a
        .chunks_exact(4)
        .zip(b.chunks_exact(4))
        .zip(c.chunks_exact(4))
        .zip(e.chunks_exact(4));
    for (((a4, b4), c4), e4) in quads {
        for l in 0..4 {
            let v = d(a4[l], b4[l], c4[l], e4[l]);
            acc[l] += v * v;
        }
    }
    let mut s = (acc[0] + acc[1]) + (acc[2] + acc[3]);
    let tail = n / 4 * 4;
    for k in tail..n {
        let v = d(a[k], b[k], c[k], e[k]);
        s += v * v;
    }
    (s, n)
}

/// Two-sided 68.27 % (±1σ) interval: the χ² quantiles at (1 ∓ 0.6827)/2.
const CI_LOW_P: f64 = 0.158_655_253_931_457_05;

/// Fills `alpha`, `edf`, `lo` and `hi` of each point. `phase_len` is the number of phase points (N + 1).
fn add_confidence(points: &mut [AllanPoint], kind: Deviation, phase_len: usize) {
    // The slope's own scatter decides whether it identifies a noise type: first the relative 1σ error of
    // each deviation under white FM, ≈ 1/√(2·edf).
    let rel_sd: Vec<f64> = points
        .iter()
        .map(|p| (2.0 * edf_for(kind, 0, p, phase_len)).sqrt().recip())
        .collect();
    let alphas: Vec<i8> = (0..points.len())
        .map(|i| noise_alpha(points, &rel_sd, i, kind))
        .collect();
    for (p, alpha) in points.iter_mut().zip(alphas) {
        let edf = edf_for(kind, alpha, p, phase_len);
        p.alpha = alpha;
        p.edf = edf;
        p.lo = p.dev * (edf / chi2_inv(1.0 - CI_LOW_P, edf)).sqrt();
        p.hi = p.dev * (edf / chi2_inv(CI_LOW_P, edf)).sqrt();
    }
}

fn edf_for(kind: Deviation, alpha: i8, p: &AllanPoint, phase_len: usize) -> f64 {
    let edf = match kind {
        Deviation::Oadev => edf_oadev(phase_len as f64, p.m as f64, alpha),
        Deviation::Adev => edf_greenhall(alpha, 2, p.m, phase_len, false, false),
        Deviation::Mdev => edf_greenhall(alpha, 2, p.m, phase_len, true, true),
        Deviation::Hdev => edf_greenhall(alpha, 3, p.m, phase_len, false, false),
        Deviation::Ohdev => edf_greenhall(alpha, 3, p.m, phase_len, true, false),
    };
    // A formula outside its range (tiny data) falls back to one degree of freedom per term.
    if edf.is_finite() && edf > 0.0 {
        edf
    } else {
        (p.n as f64 - 1.0).max(1.0)
    }
}

/// The noise type at point `i` from the local log-log slope μ of the variance (σ² ∝ τ^μ), taken across the
/// neighbouring points. For the Allan and Hadamard variances μ = −α − 1 (down to α = −2 resp. −4), and
/// μ = −2 for both white and flicker PM; that case is taken as white PM (angle quantisation, the usual
/// IMU case). For the modified variance μ = −α − 1 over the whole range α = 2 … −2.
///
/// The slope is ambiguous, and white FM (α = 0) is assumed, where it cannot be formed (one point, zero
/// deviations) or where its 1σ scatter from the two deviations' own errors (`rel_sd`) exceeds ¼: only then
/// does rounding to the nearest α pick the right type ≥ 95 % of the time. This keeps the few-term points at
/// the end of a curve from being taken for white PM, whose EDF is far larger.
fn noise_alpha(points: &[AllanPoint], rel_sd: &[f64], i: usize, kind: Deviation) -> i8 {
    if points.len() < 2 {
        return 0;
    }
    let (a, b) = if i == 0 {
        (0, 1)
    } else if i + 1 == points.len() {
        (i - 1, i)
    } else {
        (i - 1, i + 1)
    };
    let (pa, pb) = (&points[a], &points[b]);
    let log_tau = pb.tau_s.ln() - pa.tau_s.ln();
    let mu = 2.0 * (pb.dev.ln() - pa.dev.ln()) / log_tau;
    let mu_sd = 2.0 * rel_sd[a].hypot(rel_sd[b]) / log_tau;
    if !(mu.is_finite() && mu_sd <= 0.25) {
        return 0;
    }
    let alpha = (-mu - 1.0).round();
    let lowest = match kind {
        Deviation::Hdev | Deviation::Ohdev => -4.0,
        _ => -2.0,
    };
    let alpha = alpha.clamp(lowest, 2.0);
    if kind != Deviation::Mdev && alpha >= 1.0 {
        2
    } else {
        alpha as i8
    }
}

/// EDF of the overlapping Allan variance: the simple approximations of NIST SP 1065 Table 5 (Howe, Allan
/// and Barnes), with `n` phase points and averaging factor `m`.
fn edf_oadev(n: f64, m: f64, alpha: i8) -> f64 {
    match alpha {
        2 => (n + 1.0) * (n - 2.0 * m) / (2.0 * (n - m)),
        1 => (((n - 1.0) / (2.0 * m)).ln() * ((2.0 * m + 1.0) * (n - 1.0) / 4.0).ln())
            .sqrt()
            .exp(),
        0 => (3.0 * (n - 1.0) / (2.0 * m) - 2.0 * (n - 2.0) / n) * (4.0 * m * m / (4.0 * m * m + 5.0)),
        -1 if m < 2.0 => 2.0 * (n - 2.0) / (2.3 * n - 4.9),
        -1 => 5.0 * n * n / (4.0 * m * (n + 3.0 * m)),
        _ => (n - 2.0) / (m * (n - 3.0).powi(2)) * ((n - 1.0).powi(2) - 3.0 * m * (n - 1.0) + 4.0 * m * m),
    }
}

/// Greenhall's EDF algorithm (C. A. Greenhall and W. J. Riley, "Uncertainty of stability variances based on
/// finite differences", PTTI 2003; Greenhall, "Recipes for degrees of freedom of frequency stability
/// estimators", IEEE Trans. IM 2004) for the variance of `d`-th differences (2 Allan, 3 Hadamard) at
/// averaging factor `m` over `n` phase points, overlapping or not, modified or not. It models the estimator
/// as a quadratic form in power-law noise α and matches the first two moments to a χ².
///
/// One extension: for white PM (α = 2) with r = M/S ≤ d, a case the paper leaves to a separate formula,
/// the basic sum (exact for that short length) is used.
fn edf_greenhall(alpha: i8, d: usize, m: usize, n: usize, overlapping: bool, modified: bool) -> f64 {
    const J_MAX: f64 = 100.0;
    let alpha = i32::from(alpha);
    let (mf, nf, df) = (m as f64, n as f64, d as f64);
    // Filter factor F (1 modified, m unmodified; None stands for F = ∞) and stride factor S.
    let f = if modified { 1.0 } else { mf };
    let s = if overlapping { mf } else { 1.0 };
    let l = mf / f + mf * df;
    let big_m = 1.0 + (s * (nf - l) / mf).floor();
    if big_m < 1.0 {
        return f64::NAN;
    }
    let j = big_m.min((df + 1.0) * s);
    let r = big_m / s;
    let direct = |f: Option<f64>| 1.0 / (sz(0.0, f, alpha, d).powi(2) * big_m) * basic_sum(j, big_m, s, f, alpha, d);
    let inv = if modified {
        if j <= J_MAX {
            direct(Some(1.0))
        } else if r > df + 1.0 {
            let (a0, a1) = greenhall_table(1, alpha, d);
            (a0 - a1 / r) / r
        } else {
            let mp = J_MAX / r;
            basic_sum(J_MAX, J_MAX, mp, Some(1.0), alpha, d) / (sz(0.0, Some(1.0), alpha, d).powi(2) * J_MAX)
        }
    } else if alpha <= 0 {
        if j <= J_MAX {
            direct(if mf * (df + 1.0) <= J_MAX { Some(mf) } else { None })
        } else if r > df + 1.0 {
            let (a0, a1) = greenhall_table(2, alpha, d);
            (a0 - a1 / r) / r
        } else {
            let mp = J_MAX / r;
            basic_sum(J_MAX, J_MAX, mp, None, alpha, d) / (sz(0.0, None, alpha, d).powi(2) * J_MAX)
        }
    } else if alpha == 1 {
        let (b0, b1) = match d {
            2 => (15.23, 12.0),
            _ => (47.8, 40.0),
        };
        if j <= J_MAX {
            direct(Some(mf))
        } else if r > df + 1.0 {
            let (a0, a1) = greenhall_table(2, alpha, d);
            (a0 - a1 / r) / ((b0 + b1 * mf.ln()).powi(2) * r)
        } else {
            let mp = J_MAX / r;
            basic_sum(J_MAX, J_MAX, mp, Some(mp), 1, d) / ((b0 + b1 * mf.ln()).powi(2) * J_MAX)
        }
    } else if r.ceil() <= df && j <= J_MAX {
        direct(Some(mf))
    } else {
        let a0 = binomial(4 * d, 2 * d) / binomial(2 * d, d).powi(2);
        let a1 = df / 2.0;
        (a0 - a1 / r) / big_m
    };
    1.0 / inv
}

/// Greenhall 2004 eq. 10.
fn basic_sum(j: f64, big_m: f64, s: f64, f: Option<f64>, alpha: i32, d: usize) -> f64 {
    let mut sum = sz(0.0, f, alpha, d).powi(2) + (1.0 - j / big_m) * sz(j / s, f, alpha, d).powi(2);
    for k in 1..j as usize {
        let k = k as f64;
        sum += 2.0 * (1.0 - k / big_m) * sz(k / s, f, alpha, d).powi(2);
    }
    sum
}

/// Eq. 9: the d-th central difference of sx.
fn sz(t: f64, f: Option<f64>, alpha: i32, d: usize) -> f64 {
    let di = d as i32;
    (-di..=di)
        .map(|k| {
            let sign = if k % 2 == 0 { 1.0 } else { -1.0 };
            sign * binomial(2 * d, (di + k) as usize) * sx(t + f64::from(k), f, alpha)
        })
        .sum()
}

/// Eq. 8; `None` is F = ∞.
fn sx(t: f64, f: Option<f64>, alpha: i32) -> f64 {
    match f {
        None => sw(t, alpha + 2),
        Some(f) => f * f * (2.0 * sw(t, alpha) - sw(t - 1.0 / f, alpha) - sw(t + 1.0 / f, alpha)),
    }
}

/// Eq. 7: the generalised autocovariance of power-law noise α.
fn sw(t: f64, alpha: i32) -> f64 {
    let a = t.abs();
    let tlog = |p: i32| if a == 0.0 { 0.0 } else { t.powi(p) * a.ln() };
    match alpha {
        2 => -a,
        1 => tlog(2),
        0 => a.powi(3),
        -1 => tlog(4),
        -2 => a.powi(5),
        -3 => tlog(6),
        _ => a.powi(7),
    }
}

/// Greenhall 2004 tables 1 (modified, F = 1) and 2 (unmodified): (a0, a1) by α (row 2 − α) and d (column
/// d − 1). Entries the algorithm never reaches (α + 2d ≤ 1) are NaN.
fn greenhall_table(table: u8, alpha: i32, d: usize) -> (f64, f64) {
    const X: (f64, f64) = (f64::NAN, f64::NAN);
    const T1: [[(f64, f64); 3]; 7] = [
        [(2.0 / 3.0, 1.0 / 3.0), (7.0 / 9.0, 1.0 / 2.0), (22.0 / 25.0, 2.0 / 3.0)],
        [(0.840, 0.345), (0.997, 0.616), (1.141, 0.843)],
        [(1.079, 0.368), (1.033, 0.607), (1.184, 0.848)],
        [X, (1.048, 0.534), (1.180, 0.816)],
        [X, (1.302, 0.535), (1.175, 0.777)],
        [X, X, (1.194, 0.703)],
        [X, X, (1.489, 0.702)],
    ];
    const T2: [[(f64, f64); 3]; 7] = [
        [(3.0 / 2.0, 1.0 / 2.0), (35.0 / 18.0, 1.0), (231.0 / 100.0, 3.0 / 2.0)],
        [(78.6, 25.2), (790.0, 410.0), (9950.0, 6520.0)],
        [(2.0 / 3.0, 1.0 / 6.0), (2.0 / 3.0, 1.0 / 3.0), (7.0 / 9.0, 1.0 / 2.0)],
        [X, (0.852, 0.375), (0.997, 0.617)],
        [X, (1.079, 0.368), (1.033, 0.607)],
        [X, X, (1.053, 0.553)],
        [X, X, (1.302, 0.535)],
    ];
    let row = (2 - alpha).clamp(0, 6) as usize;
    let col = (d - 1).min(2);
    if table == 1 {
        T1[row][col]
    } else {
        T2[row][col]
    }
}

fn binomial(n: usize, k: usize) -> f64 {
    (0..k).fold(1.0, |acc, i| acc * (n - i) as f64 / (i + 1) as f64)
}

/// The χ² quantile at probability `p` for `k` degrees of freedom: Newton on statrs' χ² CDF, started at the
/// Wilson–Hilferty approximation and kept inside a bracket (statrs' own inverse can stop short for large k).
fn chi2_inv(p: f64, k: f64) -> f64 {
    let (Ok(chi2), Ok(normal)) = (ChiSquared::new(k), Normal::new(0.0, 1.0)) else {
        return f64::NAN;
    };
    let z = normal.inverse_cdf(p);
    let h = 2.0 / (9.0 * k);
    let mut x = (k * (1.0 - h + z * h.sqrt()).powi(3)).max(f64::MIN_POSITIVE);
    let (mut lo, mut hi) = (0.0, f64::INFINITY);
    for _ in 0..200 {
        let f = chi2.cdf(x) - p;
        if f == 0.0 {
            return x;
        }
        if f > 0.0 {
            hi = x;
        } else {
            lo = x;
        }
        let mut next = x - f / chi2.pdf(x);
        if !(next > lo && next < hi) {
            next = if hi.is_finite() { 0.5 * (lo + hi) } else { 2.0 * x };
        }
        if (next - x).abs() <= 1e-13 * x {
            return next;
        }
        x = next;
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal as NormalDist};

    fn white(n: usize, sigma: f64, seed: u64) -> Vec<f64> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let d = NormalDist::new(0.0, sigma).unwrap();
        (0..n).map(|_| d.sample(&mut rng)).collect()
    }

    fn mean(y: &[f64]) -> f64 {
        y.iter().sum::<f64>() / y.len() as f64
    }

    /// SP 1065 on the rate data: block averages ȳ of m samples and their differences (eqs. 10, 11, 15, 18,
    /// 20); `None` where fewer than two terms exist. Straightforward O(N·m) (O(N·m²) for mdev).
    fn reference(y: &[f64], m: usize, kind: Deviation) -> Option<(f64, usize)> {
        let n = y.len();
        let avg = |k: usize| mean(&y[k..k + m]);
        let (sum, terms, div) = match kind {
            Deviation::Oadev if n + 1 >= 2 * m => {
                let t = n + 1 - 2 * m;
                ((0..t).map(|j| (avg(j + m) - avg(j)).powi(2)).sum::<f64>(), t, 2.0)
            }
            Deviation::Ohdev if n + 1 >= 3 * m => {
                let t = n + 1 - 3 * m;
                let s = (0..t)
                    .map(|j| (avg(j + 2 * m) - 2.0 * avg(j + m) + avg(j)).powi(2))
                    .sum::<f64>();
                (s, t, 6.0)
            }
            Deviation::Adev | Deviation::Hdev => {
                let blocks: Vec<f64> = (0..n / m).map(|k| avg(k * m)).collect();
                let s: Vec<f64> = if kind == Deviation::Adev {
                    blocks.windows(2).map(|w| (w[1] - w[0]).powi(2)).collect()
                } else {
                    blocks.windows(3).map(|w| (w[2] - 2.0 * w[1] + w[0]).powi(2)).collect()
                };
                let div = if kind == Deviation::Adev { 2.0 } else { 6.0 };
                (s.iter().sum(), s.len(), div)
            }
            Deviation::Mdev if n + 2 >= 3 * m => {
                let t = n + 2 - 3 * m;
                let mut s = 0.0;
                for j in 0..t {
                    let mut outer = 0.0;
                    for i in j..j + m {
                        outer += (i..i + m).map(|k| y[k + m] - y[k]).sum::<f64>();
                    }
                    s += outer * outer;
                }
                (s, t, 2.0 * (m as f64).powi(4))
            }
            _ => return None,
        };
        (terms >= 2).then(|| ((sum / (div * terms as f64)).sqrt(), terms))
    }

    fn assert_close(a: f64, b: f64, tol: f64, what: &str) {
        assert!((a - b).abs() <= tol * a.abs().max(b.abs()), "{what}: {a} vs {b}");
    }

    /// Every point equals the reference to 1e-9 relative, and the points are exactly the octave m with a
    /// reference value.
    fn check_against_reference(y: &[f64], rate_hz: f64, label: &str) {
        for kind in Deviation::ALL {
            let curve = deviation(y, rate_hz, &TauSpec::Octave, kind).unwrap();
            let expected: Vec<usize> = (0..=((y.len() + 1) as f64).log2().floor() as u32)
                .map(|k| 1usize << k)
                .filter(|&m| m < y.len() + 1 && reference(y, m, kind).is_some())
                .collect();
            let got: Vec<usize> = curve.points.iter().map(|p| p.m).collect();
            assert_eq!(got, expected, "{label} {kind:?}");
            for p in &curve.points {
                let (dev, n) = reference(y, p.m, kind).unwrap();
                assert_eq!(p.n, n, "{label} {kind:?} m={}", p.m);
                assert_close(p.dev, dev, 1e-9, &format!("{label} {kind:?} m={}", p.m));
                assert_close(p.tau_s, p.m as f64 / rate_hz, 1e-15, "tau");
                assert!(p.lo <= p.dev && p.dev <= p.hi && p.edf > 0.0, "{label} {kind:?} {p:?}");
            }
        }
    }

    #[test]
    fn all_kinds_match_the_block_average_definitions() {
        let n = 300;
        let w = white(n, 0.02, 1);
        check_against_reference(&w, 100.0, "white");
        let mut walk = white(n, 0.01, 2);
        for i in 1..n {
            walk[i] += walk[i - 1];
        }
        check_against_reference(&walk, 100.0, "random walk");
        let sine: Vec<f64> = (0..n)
            .map(|i| (2.0 * std::f64::consts::PI * i as f64 / 37.0).sin())
            .collect();
        check_against_reference(&sine, 50.0, "sinusoid");
        // 1 g plus a drift and 1 mg of noise: the Hadamard deviations see only the noise, far below 1 g.
        let drift: Vec<f64> = white(n, 1e-3, 3)
            .iter()
            .enumerate()
            .map(|(i, e)| 1.0 + 1e-6 * i as f64 + e)
            .collect();
        check_against_reference(&drift, 200.0, "drift on 1 g");
    }

    #[test]
    fn tau_grids_follow_allantools() {
        let ms = |n: usize, spec: &TauSpec, kind| -> Vec<usize> {
            deviation(&white(n, 1.0, 4), 10.0, spec, kind)
                .unwrap()
                .points
                .iter()
                .map(|p| p.m)
                .collect()
        };
        // N = 1000: octave up to 512 < 1001, oadev keeps 2m ≤ N − 1.
        assert_eq!(
            ms(1000, &TauSpec::Octave, Deviation::Oadev),
            [1, 2, 4, 8, 16, 32, 64, 128, 256]
        );
        // N = 1023: the phase has 1024 points, so m = 1024 is a candidate but not < len; 512 leaves no terms.
        assert_eq!(
            ms(1023, &TauSpec::Octave, Deviation::Oadev),
            [1, 2, 4, 8, 16, 32, 64, 128, 256]
        );
        // hdev: floor(1023/256) − 2 = 1 term at m = 256, dropped.
        assert_eq!(
            ms(1023, &TauSpec::Octave, Deviation::Hdev),
            [1, 2, 4, 8, 16, 32, 64, 128]
        );
        assert_eq!(
            ms(1000, &TauSpec::Octave, Deviation::Hdev),
            [1, 2, 4, 8, 16, 32, 64, 128]
        );
        // Decade: 1, 2, 4 × 10^k for k ≤ log10(N + 1).
        assert_eq!(
            ms(1000, &TauSpec::Decade, Deviation::Oadev),
            [1, 2, 4, 10, 20, 40, 100, 200, 400]
        );
        assert_eq!(
            ms(1000, &TauSpec::Decade, Deviation::Hdev),
            [1, 2, 4, 10, 20, 40, 100, 200]
        );
        assert_eq!(ms(99, &TauSpec::Decade, Deviation::Oadev), [1, 2, 4, 10, 20, 40]);
        assert_eq!(ms(99, &TauSpec::Decade, Deviation::Mdev), [1, 2, 4, 10, 20]);
        // Explicit τ at 4 Hz: 0.3 s → 1.2 → 1, 0.375 s → 1.5 → 2 and 0.625 s → 2.5 → 2 (half to even, as
        // numpy), 1 s → 4; duplicates go and the order is sorted.
        let list = TauSpec::List(vec![1.0, 0.375, 0.3, 0.625]);
        let c = deviation(&white(100, 1.0, 5), 4.0, &list, Deviation::Oadev).unwrap();
        assert_eq!(c.points.iter().map(|p| p.m).collect::<Vec<_>>(), [1, 2, 4]);
        assert_eq!(c.points.iter().map(|p| p.tau_s).collect::<Vec<_>>(), [0.25, 0.5, 1.0]);
    }

    #[test]
    fn terms_and_samples_needed_agree() {
        for kind in Deviation::ALL {
            for m in [1, 2, 3, 7, 64] {
                let need = kind.samples_needed(m as f64) as usize;
                assert!(
                    kind.terms(m, need) >= 2 && kind.terms(m, need - 1) < 2,
                    "{kind:?} m={m}"
                );
                let y = white(need, 1.0, 6);
                assert_eq!(reference(&y, m, kind).map(|r| r.1 as i64), Some(kind.terms(m, need)));
                assert!(reference(&y[..need - 1], m, kind).is_none(), "{kind:?} m={m}");
            }
        }
    }

    #[test]
    fn taus_parse() {
        assert_eq!(parse_taus("octave").unwrap(), TauSpec::Octave);
        assert_eq!(parse_taus(" decade ").unwrap(), TauSpec::Decade);
        assert_eq!(
            parse_taus("0.01, 0.1,1,10").unwrap(),
            TauSpec::List(vec![0.01, 0.1, 1.0, 10.0])
        );
        for (bad, item) in [
            ("0.1,abc", "'abc'"),
            ("1,-2", "'-2'"),
            ("0", "'0'"),
            ("1,,2", "''"),
            ("inf", "'inf'"),
        ] {
            let e = parse_taus(bad).unwrap_err().to_string();
            assert!(e.contains(item), "{bad}: {e}");
        }
    }

    /// White FM of variance σ² per sample has AVAR = HVAR = σ²/m exactly (ȳ of m samples has variance
    /// σ²/m), so ADEV falls as τ^−½. Each point must sit within 4 of its own 1σ half-widths of σ/√m (a
    /// 4σ check over ~15 points fails by chance with probability ~1e-3).
    #[test]
    fn white_noise_falls_as_inverse_root_tau_within_its_interval() {
        let sigma = 0.05;
        let y = white(1 << 16, sigma, 7);
        for kind in [Deviation::Oadev, Deviation::Ohdev] {
            let c = deviation(&y, 100.0, &TauSpec::Octave, kind).unwrap();
            for p in &c.points {
                let truth = sigma / (p.m as f64).sqrt();
                let half = if truth > p.dev { p.hi - p.dev } else { p.dev - p.lo };
                assert!(
                    (p.dev - truth).abs() <= 4.0 * half,
                    "{kind:?} m={}: {} vs {truth} ({p:?})",
                    p.m,
                    p.dev
                );
                if p.m <= 256 {
                    assert_eq!(p.alpha, 0, "{kind:?} m={}", p.m);
                }
            }
        }
        // The slope over the well-determined part is −½.
        let c = deviation(&y, 100.0, &TauSpec::Octave, Deviation::Oadev).unwrap();
        let (a, b) = (&c.points[0], &c.points[10]);
        let slope = (b.dev / a.dev).ln() / (b.tau_s / a.tau_s).ln();
        assert!((slope + 0.5).abs() < 0.03, "{slope}");
    }

    #[test]
    fn noise_type_follows_the_slope() {
        // Differenced white noise is white PM (ADEV ∝ τ^−1); a random walk is random-walk FM (τ^+½).
        let w = white(1 << 14, 1.0, 8);
        let pm: Vec<f64> = w.windows(2).map(|p| p[1] - p[0]).collect();
        let mut rw = w.clone();
        for i in 1..rw.len() {
            rw[i] += rw[i - 1];
        }
        for kind in [Deviation::Oadev, Deviation::Adev, Deviation::Ohdev] {
            let c = deviation(&pm, 1.0, &TauSpec::Octave, kind).unwrap();
            assert!(c.points[..6].iter().all(|p| p.alpha == 2), "{kind:?} {:?}", c.points);
            let c = deviation(&rw, 1.0, &TauSpec::Octave, kind).unwrap();
            assert!(c.points[1..6].iter().all(|p| p.alpha == -2), "{kind:?} {:?}", c.points);
        }
        // The modified deviation tells white PM (τ^−3/2) from flicker and white FM.
        let c = deviation(&pm, 1.0, &TauSpec::Octave, Deviation::Mdev).unwrap();
        assert!(c.points[2..7].iter().all(|p| p.alpha == 2), "{:?}", c.points);
        // One point has no slope: white FM.
        let c = deviation(&w[..4], 1.0, &TauSpec::Octave, Deviation::Oadev).unwrap();
        assert_eq!((c.points.len(), c.points[0].alpha), (1, 0));
    }

    /// Exact modified Allan variance of white FM: m·Σ_i(ȳ_{i+m} − ȳ_i) is Σ_u c_u y_{j+u} with integer
    /// weights c_u, so Mod σ² = σ² Σ c_u² / (2 m⁴).
    fn mvar_white(m: usize, sigma: f64) -> f64 {
        let mut c = vec![0i64; 3 * m];
        for i in 0..m {
            c[i + m..i + 2 * m].iter_mut().for_each(|v| *v += 1);
            c[i..i + m].iter_mut().for_each(|v| *v -= 1);
        }
        sigma * sigma * c.iter().map(|v| (v * v) as f64).sum::<f64>() / (2.0 * (m as f64).powi(4))
    }

    /// Over 1000 seeded white-noise records the 68.27 % interval must cover the true deviation at about the
    /// nominal rate. Binomial: sd of the count is √(1000·0.683·0.317) ≈ 14.7, so ±60 (4 sd) bounds chance;
    /// a wrong EDF by a factor of two moves the coverage by ~15 points and fails.
    #[test]
    fn confidence_intervals_cover_at_the_nominal_rate() {
        let reps = 1000;
        let sigma = 1.0;
        let ms = [4usize, 16, 64];
        let mut hits = [[0usize; 3]; 5];
        for rep in 0..reps {
            let y = white(1024, sigma, 1000 + rep);
            for (k, kind) in Deviation::ALL.into_iter().enumerate() {
                let c = deviation(&y, 1.0, &TauSpec::Octave, kind).unwrap();
                for (im, &m) in ms.iter().enumerate() {
                    let p = c.points.iter().find(|p| p.m == m).unwrap();
                    let truth = if kind == Deviation::Mdev {
                        mvar_white(m, sigma).sqrt()
                    } else {
                        sigma / (m as f64).sqrt()
                    };
                    hits[k][im] += usize::from(p.lo <= truth && truth <= p.hi);
                }
            }
        }
        for (k, kind) in Deviation::ALL.into_iter().enumerate() {
            for (im, &m) in ms.iter().enumerate() {
                let h = hits[k][im];
                assert!((623..=743).contains(&h), "{kind:?} m={m}: {h} of {reps} covered");
            }
        }
    }

    /// Each estimator is Σ u_j² over n terms u_j = Σ_k w_k y_{j·stride+k} (w from its definition on rate
    /// data). For Gaussian white FM, 2(E S)²/Var S is exactly n² c(0)² / Σ_{|k|<n} (n − |k|) c(k)², with c the
    /// autocovariance of u: the EDF the approximations aim at.
    fn exact_white_edf(kind: Deviation, m: usize, samples: usize) -> f64 {
        let mf = m as f64;
        let block = |sign: f64, at: usize, w: &mut Vec<f64>| {
            for v in &mut w[at..at + m] {
                *v += sign / mf;
            }
        };
        let mut w = vec![0.0; 3 * m];
        match kind {
            Deviation::Adev | Deviation::Oadev => {
                block(-1.0, 0, &mut w);
                block(1.0, m, &mut w);
            }
            Deviation::Hdev | Deviation::Ohdev => {
                block(1.0, 0, &mut w);
                block(-2.0, m, &mut w);
                block(1.0, 2 * m, &mut w);
            }
            Deviation::Mdev => {
                for i in 0..m {
                    let mut one = vec![0.0; 3 * m];
                    block(-1.0, i, &mut one);
                    block(1.0, i + m, &mut one);
                    w.iter_mut().zip(one).for_each(|(a, b)| *a += b / mf);
                }
            }
        }
        let stride = if matches!(kind, Deviation::Adev | Deviation::Hdev) {
            m
        } else {
            1
        };
        let n = kind.terms(m, samples) as usize;
        let c = |lag: usize| -> f64 { w.iter().zip(w.iter().skip(lag)).map(|(a, b)| a * b).sum() };
        let mut denom = c(0).powi(2) * n as f64;
        for k in 1..n.min(w.len() / stride + 1) {
            denom += 2.0 * (n - k) as f64 * c(k * stride).powi(2);
        }
        (n as f64 * c(0)).powi(2) / denom
    }

    #[test]
    fn edf_approximations_follow_the_exact_white_fm_value() {
        // SP 1065 Table 5 (oadev) and Greenhall's algorithm (the others) against the exact EDF of each
        // estimator under white FM, N = 1024 rate samples. Both approximate; Greenhall's model of the phase
        // sampling (F = m) differs from discrete white noise most at small m.
        let samples = 1024;
        for kind in Deviation::ALL {
            for m in [1usize, 2, 4, 8, 16, 32, 64] {
                if kind.terms(m, samples) < 2 {
                    continue;
                }
                let p = AllanPoint {
                    tau_s: m as f64,
                    m,
                    dev: 1.0,
                    n: kind.terms(m, samples) as usize,
                    edf: 0.0,
                    lo: 0.0,
                    hi: 0.0,
                    alpha: 0,
                };
                let got = edf_for(kind, 0, &p, samples + 1);
                let exact = exact_white_edf(kind, m, samples);
                // Table 5 is within 1 % here; Greenhall within 6 % from m = 8 (12 % for ohdev at m = 4–16,
                // where it uses its short-filter model) and within 20 % at m = 1, 2.
                let tol = match (kind, m) {
                    (Deviation::Oadev, _) => 0.015,
                    (_, 1 | 2) => 0.2,
                    (Deviation::Ohdev, _) => 0.13,
                    (_, 4) => 0.05,
                    _ => 0.02,
                };
                assert!(
                    (got / exact - 1.0).abs() <= tol,
                    "{kind:?} m={m}: {got} vs exact {exact}"
                );
            }
        }
    }

    #[test]
    fn chi2_quantiles_invert_the_cdf() {
        for k in [0.8, 1.0, 3.0, 30.0, 1e3, 1e6, 1.5e7] {
            let d = ChiSquared::new(k).unwrap();
            for p in [CI_LOW_P, 1.0 - CI_LOW_P] {
                let x = chi2_inv(p, k);
                // statrs' CDF itself carries ~1e-9 at k ~ 1e7 (a·ln x − x − lnΓ(a) cancels).
                assert!((d.cdf(x) - p).abs() < 1e-8, "k={k} p={p}: x={x} cdf={}", d.cdf(x));
            }
        }
    }

    #[test]
    fn channels_in_parallel_equal_one_by_one() {
        let chans: Vec<Vec<f64>> = (0..5).map(|s| white(2000 + 100 * s as usize, 0.1, 20 + s)).collect();
        let names: Vec<String> = (0..chans.len()).map(|i| format!("channel {i}")).collect();
        let refs: Vec<(&str, &[f64])> = names
            .iter()
            .map(String::as_str)
            .zip(chans.iter().map(Vec::as_slice))
            .collect();
        let all = oadev_channels(&refs, 50.0, &TauSpec::Decade).unwrap();
        for (c, y) in all.iter().zip(&chans) {
            assert_eq!(c, &deviation(y, 50.0, &TauSpec::Decade, Deviation::Oadev).unwrap());
        }
        let mut bad = chans.clone();
        bad[2][3] = f64::NAN;
        let refs: Vec<(&str, &[f64])> = names
            .iter()
            .map(String::as_str)
            .zip(bad.iter().map(Vec::as_slice))
            .collect();
        let e = oadev_channels(&refs, 50.0, &TauSpec::Decade).unwrap_err().to_string();
        assert!(e.contains("channel 2") && e.contains("sample 3"), "{e}");
    }

    #[test]
    fn bad_input_is_named() {
        let y = white(1000, 1.0, 9);
        let err = |y: &[f64], rate: f64, taus: TauSpec, kind| deviation(y, rate, &taus, kind).unwrap_err().to_string();
        let mut nan = y.clone();
        nan[5] = f64::NAN;
        assert!(err(&nan, 1000.0, TauSpec::Octave, Deviation::Oadev).contains("sample 5"));
        nan[5] = f64::INFINITY;
        assert!(err(&nan, 1000.0, TauSpec::Octave, Deviation::Oadev).contains("sample 5"));
        for rate in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert!(
                err(&y, rate, TauSpec::Octave, Deviation::Mdev).contains("sample rate"),
                "{rate}"
            );
        }
        let e = err(&y[..2], 1000.0, TauSpec::Octave, Deviation::Adev);
        assert!(e.contains("at least 3 samples, have 2"), "{e}");
        let e = err(&y, 1000.0, TauSpec::List(vec![0.01, 0.0001]), Deviation::Oadev);
        assert!(e.contains("tau 0.0001 s is shorter than one sample at 1000 Hz"), "{e}");
        let e = err(&y, 1000.0, TauSpec::List(vec![100.0]), Deviation::Oadev);
        assert!(
            e.contains("tau 100 s needs at least 200001 samples for oadev, have 1000"),
            "{e}"
        );
        let e = err(&y, 1000.0, TauSpec::List(vec![0.3]), Deviation::Hdev);
        assert!(
            e.contains("tau 0.3 s needs at least 1200 samples for hdev, have 1000"),
            "{e}"
        );
        let e = err(&y, 1000.0, TauSpec::List(vec![]), Deviation::Oadev);
        assert!(e.contains("no averaging times"), "{e}");
        let e = err(&y, 1000.0, TauSpec::List(vec![f64::NAN]), Deviation::Oadev);
        assert!(e.contains("tau NaN s"), "{e}");
        let e = err(&y[..3], 1000.0, TauSpec::Octave, Deviation::Hdev);
        assert!(e.contains("no averaging time") && e.contains("3 samples"), "{e}");
        // Constant data are valid: zero deviation, no slope.
        let c = deviation(&[1.0; 50], 10.0, &TauSpec::Octave, Deviation::Oadev).unwrap();
        assert!(c.points.iter().all(|p| p.dev == 0.0 && p.lo == 0.0 && p.alpha == 0));
    }
}
