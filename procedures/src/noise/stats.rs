//! The statistical tests of section 3.1 of the `static-mems-stochastic-analysis` seed, on one channel or one
//! segment of a static record: is the noise Gaussian (moments, Jarque–Bera, Q–Q summary), stationary (augmented
//! Dickey–Fuller), of one variance across segments (Bartlett) and white (Ljung–Box); [`analyse`] bundles them with
//! the PSD slope of [`super::psd`] for `ratectl stats`.
//!
//! Every test states its decision at the 5 % level; the p-values are there for anyone who wants another level.

use super::check_finite;
use super::psd::{self, PsdSlope};
use crate::{Error, Result};
use nalgebra::{DMatrix, DVector};
use serde::Serialize;
use statrs::distribution::{ChiSquared, ContinuousCDF, Normal};
use std::fmt::Write as _;

/// The probabilities of the Q–Q pairs in [`Normality::qq`]: the body and both tails.
pub const QQ_PROBABILITIES: [f64; 9] = [0.001, 0.01, 0.1, 0.25, 0.5, 0.75, 0.9, 0.99, 0.999];

/// Lag cap of the default ADF lag search: Schwert's rule gives 213 lags at 10^7 samples, each lag costs a pass
/// over the data, and a white or short-memory sensor record chooses a handful by AIC; so the default stays at
/// most this (an explicit `max_lags` is honoured as given).
pub const ADF_DEFAULT_LAG_CAP: usize = 32;

/// Lags of the Ljung–Box test in [`analyse`].
pub const LJUNG_BOX_LAGS: usize = 20;

fn standard_normal() -> Normal {
    Normal::new(0.0, 1.0).expect("N(0, 1) is a valid distribution")
}

/// Upper-tail probability of χ²_dof, the p-value of the χ² tests here.
fn chi2_sf(statistic: f64, dof: f64) -> f64 {
    ChiSquared::new(dof).map(|d| d.sf(statistic)).unwrap_or(f64::NAN)
}

fn mean(x: &[f64]) -> f64 {
    x.iter().sum::<f64>() / x.len() as f64
}

/// Unbiased sample variance.
fn variance(x: &[f64]) -> f64 {
    let m = mean(x);
    x.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / (x.len() - 1) as f64
}

/// One point of a Q–Q plot: the normal quantile μ̂ + σ̂·Φ⁻¹(p) against the sample quantile at p.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct QqPoint {
    pub probability: f64,
    pub theoretical: f64,
    pub sample: f64,
}

/// Gaussianity of a series (seed section 3.1.1), in the series' own unit.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Normality {
    pub n: usize,
    pub mean: f64,
    /// Sample standard deviation (n − 1), the σ̂ of the seed's eq. 3.
    pub std: f64,
    pub skewness: f64,
    /// Kurtosis minus 3: zero for a Gaussian.
    pub excess_kurtosis: f64,
    /// n/6·(S² + K²/4), χ²₂ under normality.
    pub jarque_bera: f64,
    pub jarque_bera_p: f64,
    /// Probability-plot correlation coefficient: the correlation of the sorted data with the normal quantiles at
    /// Blom's plotting positions (i − 3/8)/(n + 1/4); 1 for a perfectly straight Q–Q plot.
    pub qq_correlation: f64,
    /// Q–Q pairs at [`QQ_PROBABILITIES`], the sample quantile interpolated linearly between order statistics.
    pub qq: Vec<QqPoint>,
    /// Jarque–Bera does not reject normality at 5 %. On millions of samples it rejects even a slight departure
    /// (quantisation, a drift); the Q–Q correlation says how large the departure is.
    pub normal_at_5pct: bool,
}

/// Moments, Jarque–Bera and the Q–Q summary of `x`; needs 8 samples and a non-zero variance.
pub fn normality(x: &[f64]) -> Result<Normality> {
    check_finite("normality", x)?;
    let n = x.len();
    if n < 8 {
        return Err(Error::Analysis(format!(
            "normality: {n} samples are too few: need at least 8"
        )));
    }
    let mu = mean(x);
    let (mut m2, mut m3, mut m4) = (0.0, 0.0, 0.0);
    for v in x {
        let d = v - mu;
        let d2 = d * d;
        m2 += d2;
        m3 += d2 * d;
        m4 += d2 * d2;
    }
    let nf = n as f64;
    if m2 <= 0.0 {
        return Err(Error::Analysis(format!(
            "normality: all {n} samples equal {mu}: the variance is zero"
        )));
    }
    let (m2, m3, m4) = (m2 / nf, m3 / nf, m4 / nf);
    let skewness = m3 / m2.powf(1.5);
    let excess_kurtosis = m4 / (m2 * m2) - 3.0;
    let jarque_bera = nf / 6.0 * (skewness * skewness + excess_kurtosis * excess_kurtosis / 4.0);
    let std = (m2 * nf / (nf - 1.0)).sqrt();

    let mut sorted = x.to_vec();
    sorted.sort_unstable_by(f64::total_cmp);
    let normal = standard_normal();
    let quantile = |i: usize| normal.inverse_cdf((i as f64 + 1.0 - 0.375) / (nf + 0.25));
    // Blom's quantiles are symmetric, so their mean is zero (up to rounding) and the correlation needs only
    // two passes over the sorted data.
    let (mut sqq, mut sxq) = (0.0, 0.0);
    for (i, v) in sorted.iter().enumerate() {
        let q = quantile(i);
        sqq += q * q;
        sxq += (v - mu) * q;
    }
    let qq_correlation = sxq / (sqq * m2 * nf).sqrt();
    let qq = QQ_PROBABILITIES
        .iter()
        .map(|&p| QqPoint {
            probability: p,
            theoretical: mu + std * normal.inverse_cdf(p),
            sample: interpolated_quantile(&sorted, p),
        })
        .collect();
    let jarque_bera_p = chi2_sf(jarque_bera, 2.0);
    Ok(Normality {
        n,
        mean: mu,
        std,
        skewness,
        excess_kurtosis,
        jarque_bera,
        jarque_bera_p,
        qq_correlation,
        qq,
        normal_at_5pct: jarque_bera_p > 0.05,
    })
}

/// Sample quantile of sorted data at probability p, linear between order statistics (Hyndman–Fan type 7).
fn interpolated_quantile(sorted: &[f64], p: f64) -> f64 {
    let h = (sorted.len() - 1) as f64 * p;
    let lo = h.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    sorted[lo] + (h - lo as f64) * (sorted[hi] - sorted[lo])
}

/// Augmented Dickey–Fuller test with a constant (seed section 3.1.2 without the trend term):
/// Δy_t = a + b·y_{t−1} + Σ_{i=1}^{p} c_i·Δy_{t−i} + e_t, H₀: b = 0 (a unit root).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Adf {
    pub n: usize,
    /// The lag order p chosen by AIC.
    pub lags: usize,
    /// The largest lag order tried.
    pub max_lags: usize,
    /// Observations in the final regression: n − p − 1.
    pub nobs: usize,
    /// The estimate of b; negative for a mean-reverting series.
    pub gamma: f64,
    /// The t-ratio of b, the τ statistic.
    pub statistic: f64,
    /// MacKinnon (1994) approximate p-value of τ.
    pub p_value: f64,
    /// MacKinnon (2010) finite-sample critical values at 1, 5 and 10 % for `nobs`.
    pub critical_1pct: f64,
    pub critical_5pct: f64,
    pub critical_10pct: f64,
    /// The unit root is rejected at 5 % (τ below the 5 % critical value): the series is stationary.
    pub stationary_at_5pct: bool,
}

/// MacKinnon (2010), "Critical Values for Cointegration Tests", Queen's Economics Department Working Paper
/// 1227, Table 2, τ_c for N = 1 (ADF with a constant): C(T) = β∞ + β₁/T + β₂/T² + β₃/T³, rows 1, 5, 10 %.
/// (The same coefficients are statsmodels' `tau_c_2010[0]`.)
const MACKINNON_2010_TAU_C: [[f64; 4]; 3] = [
    [-3.43035, -6.5393, -16.786, -79.433],
    [-2.86154, -2.8903, -4.234, -40.040],
    [-2.56677, -1.5384, -2.809, 0.0],
];

/// MacKinnon (1994), "Approximate asymptotic distribution functions for unit-root and cointegration tests",
/// J. Business & Economic Statistics 12(2), Tables 3 and 4 for τ_c, N = 1: p = Φ(Σ γ_k τ^k), with the small-p
/// polynomial at and below τ* = −1.61 and the large-p one above; p is 0 below −18.83 and 1 above 2.74.
const MACKINNON_1994_TAU_C_SMALL_P: [f64; 3] = [2.1659, 1.4412, 0.038269];
const MACKINNON_1994_TAU_C_LARGE_P: [f64; 4] = [1.7339, 0.93202, -0.12745, -0.010368];

fn mackinnon_critical(row: usize, nobs: usize) -> f64 {
    let inv = 1.0 / nobs as f64;
    let b = MACKINNON_2010_TAU_C[row];
    b[0] + inv * (b[1] + inv * (b[2] + inv * b[3]))
}

/// MacKinnon's (1994) approximate p-value of an ADF τ with a constant.
pub fn adf_p_value(tau: f64) -> f64 {
    if tau > 2.74 {
        return 1.0;
    }
    if tau < -18.83 {
        return 0.0;
    }
    let coefficients: &[f64] = if tau <= -1.61 {
        &MACKINNON_1994_TAU_C_SMALL_P
    } else {
        &MACKINNON_1994_TAU_C_LARGE_P
    };
    let z = coefficients.iter().rev().fold(0.0, |acc, c| acc * tau + c);
    standard_normal().cdf(z)
}

/// Normal equations of the ADF regression over rows t = t0 … n−1: regressors (1, y_{t−1}, Δy_{t−1} … Δy_{t−p}),
/// response Δy_t. Returns (XᵀX, Xᵀy, yᵀy, rows).
///
/// O(n·p), not O(n·p²): with e = Δy indexed by u = t − 1, the lagged products Σ_u e[u−i]·e[u−j] depend on
/// i and j through the lag j − i and a window that slides by one sample per step in i, so each one follows from
/// its neighbour by one term out and one in. Only the lag-0 row and the products with y need full passes.
/// Requires t0 ≥ p + 1.
fn adf_moments(y: &[f64], dy: &[f64], p: usize, t0: usize) -> (DMatrix<f64>, DVector<f64>, f64, usize) {
    let e = dy; // e[u] = y[u + 1] − y[u]
    let (u0, u1) = (t0 - 1, y.len() - 2); // rows u = u0 ..= u1, regressor i is e[u − i], response e[u]
    let rows = u1 + 1 - u0;
    // lagged[i][j − i] = Σ_u e[u − i]·e[u − j] for 0 ≤ i ≤ j ≤ p.
    let mut lagged = vec![vec![0.0; p + 1]; p + 1];
    for lag in 0..=p {
        lagged[0][lag] = (u0..=u1).map(|u| e[u] * e[u - lag]).sum();
    }
    for i in 1..=p {
        for lag in 0..=p - i {
            let (out, inn) = (u1 + 1 - i, u0 - i); // the window moves from u0−i+1 ..= u1−i+1 to u0−i ..= u1−i
            lagged[i][lag] = lagged[i - 1][lag] - e[out] * e[out - lag] + e[inn] * e[inn - lag];
        }
    }
    let mut e_sum = vec![0.0; p + 1]; // Σ_u e[u − i]
    e_sum[0] = e[u0..=u1].iter().sum();
    for i in 1..=p {
        e_sum[i] = e_sum[i - 1] - e[u1 + 1 - i] + e[u0 - i];
    }
    // Σ_u y[u]·e[u − i]; y[u] is y_{t−1}.
    let y_e: Vec<f64> = (0..=p).map(|i| (u0..=u1).map(|u| y[u] * e[u - i]).sum()).collect();
    let y_sum: f64 = y[u0..=u1].iter().sum();
    let y_sq: f64 = y[u0..=u1].iter().map(|v| v * v).sum();

    let m = p + 2;
    let xtx = DMatrix::from_fn(m, m, |a, b| {
        let (a, b) = (a.min(b), a.max(b));
        match (a, b) {
            (0, 0) => rows as f64,
            (0, 1) => y_sum,
            (0, _) => e_sum[b - 1],
            (1, 1) => y_sq,
            (1, _) => y_e[b - 1],
            _ => lagged[a - 1][b - a],
        }
    });
    let xty = DVector::from_fn(m, |a, _| match a {
        0 => e_sum[0],
        1 => y_e[0],
        _ => lagged[0][a - 1],
    });
    (xtx, xty, lagged[0][0], rows)
}

/// OLS from normal equations of the leading `k` regressors: (coefficients, residual sum of squares, (XᵀX)⁻¹).
fn ols(xtx: &DMatrix<f64>, xty: &DVector<f64>, yty: f64, k: usize) -> Option<(DVector<f64>, f64, DMatrix<f64>)> {
    let a = xtx.view((0, 0), (k, k)).into_owned();
    let b = xty.rows(0, k).into_owned();
    let chol = a.cholesky()?;
    let coef = chol.solve(&b);
    let rss = yty - coef.dot(&b);
    Some((coef, rss, chol.inverse()))
}

/// The ADF test of `x`, the lag order chosen by AIC over 0 … `max_lags` on a common sample, then refitted on
/// every usable row. `None` takes Schwert's 12·(n/100)^¼, capped at [`ADF_DEFAULT_LAG_CAP`]. O(n·p) time
/// (about 2 s for 10^7 samples at 32 lags) and O(n) extra memory; the whole record is used, never decimated.
pub fn adf(x: &[f64], max_lags: Option<usize>) -> Result<Adf> {
    check_finite("adf", x)?;
    let n = x.len();
    let max_lags =
        max_lags.unwrap_or_else(|| ((12.0 * (n as f64 / 100.0).powf(0.25)).floor() as usize).min(ADF_DEFAULT_LAG_CAP));
    // The selection regression has n − max_lags − 1 rows and max_lags + 2 coefficients; ask for ten degrees of
    // freedom on top so that σ̂ means something.
    let needed = 2 * max_lags + 13;
    if n < needed {
        return Err(Error::Analysis(format!(
            "adf: {n} samples are too few for {max_lags} lags: need at least {needed}"
        )));
    }
    // τ is invariant to an affine change of y (the constant absorbs the offset); standardising conditions XᵀX.
    let mu = mean(x);
    let sd = variance(x).sqrt();
    if sd == 0.0 {
        return Err(Error::Analysis(format!(
            "adf: all {n} samples equal {mu}: the variance is zero"
        )));
    }
    let y: Vec<f64> = x.iter().map(|v| (v - mu) / sd).collect();
    let dy: Vec<f64> = y.windows(2).map(|w| w[1] - w[0]).collect();
    let singular =
        || Error::Analysis("adf: the regression is singular (is the series exactly linear or periodic?)".into());

    let (xtx, xty, yty, rows) = adf_moments(&y, &dy, max_lags, max_lags + 1);
    let mut best: Option<(f64, usize)> = None;
    for p in 0..=max_lags {
        let (_, rss, _) = ols(&xtx, &xty, yty, p + 2).ok_or_else(singular)?;
        if rss <= 1e-12 * yty {
            return Err(singular());
        }
        let aic = rows as f64 * (rss / rows as f64).ln() + 2.0 * (p + 2) as f64;
        if best.is_none_or(|(a, _)| aic < a) {
            best = Some((aic, p));
        }
    }
    let lags = best.map_or(0, |(_, p)| p);

    let (xtx, xty, yty, nobs) = adf_moments(&y, &dy, lags, lags + 1);
    let k = lags + 2;
    let (coef, rss, inv) = ols(&xtx, &xty, yty, k).ok_or_else(singular)?;
    if rss <= 1e-12 * yty {
        return Err(singular());
    }
    let s2 = rss / (nobs - k) as f64;
    let statistic = coef[1] / (s2 * inv[(1, 1)]).sqrt();
    let critical_5pct = mackinnon_critical(1, nobs);
    Ok(Adf {
        n,
        lags,
        max_lags,
        nobs,
        gamma: coef[1],
        statistic,
        p_value: adf_p_value(statistic),
        critical_1pct: mackinnon_critical(0, nobs),
        critical_5pct,
        critical_10pct: mackinnon_critical(2, nobs),
        stationary_at_5pct: statistic < critical_5pct,
    })
}

/// `x` cut into `k` equal, non-overlapping segments of ⌊n/k⌋ samples; the last n mod k samples are left out.
pub fn split(x: &[f64], k: usize) -> Result<Vec<&[f64]>> {
    if k == 0 {
        return Err(Error::Analysis(
            "split: the number of segments must be at least 1".into(),
        ));
    }
    let len = x.len() / k;
    if len < 2 {
        return Err(Error::Analysis(format!(
            "split: {} samples are too few for {k} segments: need at least 2 per segment",
            x.len()
        )));
    }
    Ok(x.chunks_exact(len).take(k).collect())
}

/// Bartlett's test of equal variances across segments (seed section 3.1.3, eq. for Π).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Bartlett {
    pub segments: usize,
    pub statistic: f64,
    /// k − 1.
    pub dof: usize,
    pub p_value: f64,
    /// The sample variance (n_k − 1) of each segment, in the series' unit squared.
    pub variances: Vec<f64>,
    pub pooled_variance: f64,
    pub equal_variances_at_5pct: bool,
}

/// Bartlett's test over `segments` (at least 2, each of at least 2 samples and a non-zero variance).
pub fn bartlett(segments: &[&[f64]]) -> Result<Bartlett> {
    let k = segments.len();
    if k < 2 {
        return Err(Error::Analysis(format!(
            "bartlett: {k} segment(s) given: need at least 2"
        )));
    }
    let mut variances = Vec::with_capacity(k);
    for (i, s) in segments.iter().enumerate() {
        check_finite(&format!("bartlett: segment {i}"), s)?;
        if s.len() < 2 {
            return Err(Error::Analysis(format!(
                "bartlett: segment {i} has {} sample(s): need at least 2",
                s.len()
            )));
        }
        let v = variance(s);
        if v <= 0.0 {
            return Err(Error::Analysis(format!("bartlett: segment {i} has zero variance")));
        }
        variances.push(v);
    }
    let total: usize = segments.iter().map(|s| s.len()).sum();
    let nk = (total - k) as f64;
    let pooled_variance = segments
        .iter()
        .zip(&variances)
        .map(|(s, v)| (s.len() - 1) as f64 * v)
        .sum::<f64>()
        / nk;
    let log_sum: f64 = segments
        .iter()
        .zip(&variances)
        .map(|(s, v)| (s.len() - 1) as f64 * v.ln())
        .sum();
    let inverse_sum: f64 = segments.iter().map(|s| 1.0 / (s.len() - 1) as f64).sum();
    let correction = 1.0 + (inverse_sum - 1.0 / nk) / (3.0 * (k - 1) as f64);
    let statistic = (nk * pooled_variance.ln() - log_sum) / correction;
    let p_value = chi2_sf(statistic, (k - 1) as f64);
    Ok(Bartlett {
        segments: k,
        statistic,
        dof: k - 1,
        p_value,
        variances,
        pooled_variance,
        equal_variances_at_5pct: p_value > 0.05,
    })
}

/// Ljung–Box test of whiteness (seed section 3.1.5).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LjungBox {
    pub n: usize,
    pub lags: usize,
    /// Parameters of the model whose residuals these are (p + q of an ARMA), taken off the degrees of freedom.
    pub fitted_params: usize,
    /// Sample autocorrelation at lags 1 … `lags`.
    pub acf: Vec<f64>,
    /// n(n + 2)·Σ ρ_k²/(n − k).
    pub statistic: f64,
    /// lags − fitted_params.
    pub dof: usize,
    pub p_value: f64,
    pub white_at_5pct: bool,
}

/// Ljung–Box over lags 1 … `lags` of the mean-removed `x` (the residuals of a white-noise model with a mean;
/// pass the residuals of a fitted model with its `fitted_params` otherwise).
pub fn ljung_box(x: &[f64], lags: usize, fitted_params: usize) -> Result<LjungBox> {
    check_finite("ljung_box", x)?;
    let n = x.len();
    if lags <= fitted_params {
        return Err(Error::Analysis(format!(
            "ljung_box: {lags} lags leave no degrees of freedom after {fitted_params} fitted parameters"
        )));
    }
    if n < lags + 2 {
        return Err(Error::Analysis(format!(
            "ljung_box: {n} samples are too few for {lags} lags: need at least {}",
            lags + 2
        )));
    }
    let mu = mean(x);
    let d: Vec<f64> = x.iter().map(|v| v - mu).collect();
    let c0: f64 = d.iter().map(|v| v * v).sum();
    if c0 <= 0.0 {
        return Err(Error::Analysis(format!(
            "ljung_box: all {n} samples equal {mu}: the variance is zero"
        )));
    }
    let acf: Vec<f64> = (1..=lags)
        .map(|k| d[k..].iter().zip(&d[..n - k]).map(|(a, b)| a * b).sum::<f64>() / c0)
        .collect();
    let nf = n as f64;
    let statistic = nf
        * (nf + 2.0)
        * acf
            .iter()
            .enumerate()
            .map(|(i, r)| r * r / (nf - (i + 1) as f64))
            .sum::<f64>();
    let dof = lags - fitted_params;
    let p_value = chi2_sf(statistic, dof as f64);
    Ok(LjungBox {
        n,
        lags,
        fitted_params,
        acf,
        statistic,
        dof,
        p_value,
        white_at_5pct: p_value > 0.05,
    })
}

/// All the tests of one channel or segment, for `ratectl stats`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SegmentReport {
    pub n: usize,
    pub rate_hz: f64,
    pub duration_s: f64,
    pub normality: Normality,
    pub adf: Adf,
    pub bartlett: Bartlett,
    pub ljung_box: LjungBox,
    /// Welch PSD slope from the fourth frequency bin up to Nyquist (segments of a power of two near n/8, at most
    /// 2^16 samples).
    pub psd_slope: PsdSlope,
    /// The Welch PSD the slope was fitted to (for plots; left out of the JSON, which has the slope).
    #[serde(skip)]
    pub psd: psd::Psd,
}

/// Runs every test on `x` sampled at `rate_hz`, Bartlett over `segments` equal pieces, Ljung–Box over
/// [`LJUNG_BOX_LAGS`] lags.
pub fn analyse(x: &[f64], rate_hz: f64, segments: usize) -> Result<SegmentReport> {
    check_finite("analyse", x)?;
    if !(rate_hz.is_finite() && rate_hz > 0.0) {
        return Err(Error::Analysis(format!(
            "analyse: the rate must be positive, not {rate_hz} Hz"
        )));
    }
    let n = x.len();
    if n < 128 {
        return Err(Error::Analysis(format!(
            "analyse: {n} samples are too few: need at least 128"
        )));
    }
    let normality = normality(x)?;
    let adf = adf(x, None)?;
    let bartlett = bartlett(&split(x, segments)?)?;
    let ljung_box = ljung_box(x, LJUNG_BOX_LAGS, 0)?;
    let segment_len = (1usize << (n / 8).ilog2()).min(1 << 16);
    let spectrum = psd::welch(x, rate_hz, segment_len)?;
    // From bin 4 up: the lowest bins of a red spectrum are lifted by the window's main lobe (see psd::slope).
    let psd_slope = psd::slope(&spectrum, spectrum.freq_hz[4], rate_hz / 2.0)?;
    Ok(SegmentReport {
        n,
        rate_hz,
        duration_s: n as f64 / rate_hz,
        normality,
        adf,
        bartlett,
        ljung_box,
        psd_slope,
        psd: spectrum,
    })
}

impl SegmentReport {
    /// A readable summary, one test per paragraph, each ending with its decision.
    pub fn text(&self) -> String {
        let yes_no = |b: bool, yes: &str, no: &str| if b { yes.to_string() } else { no.to_string() };
        let (nm, a, b, lb, s) = (
            &self.normality,
            &self.adf,
            &self.bartlett,
            &self.ljung_box,
            &self.psd_slope,
        );
        let mut t = String::new();
        let _ = writeln!(
            t,
            "{} samples at {} Hz ({:.1} s)",
            self.n, self.rate_hz, self.duration_s
        );
        let _ = writeln!(
            t,
            "normality: mean {:.6e}, std {:.6e}, skewness {:.4}, excess kurtosis {:.4}",
            nm.mean, nm.std, nm.skewness, nm.excess_kurtosis
        );
        let _ = writeln!(
            t,
            "  Jarque-Bera {:.3} (p = {:.4}), Q-Q correlation {:.6}: {}",
            nm.jarque_bera,
            nm.jarque_bera_p,
            nm.qq_correlation,
            yes_no(nm.normal_at_5pct, "normal at 5 %", "normality rejected at 5 %")
        );
        let pairs: Vec<String> = nm
            .qq
            .iter()
            .map(|q| format!("{}: {:.4e}/{:.4e}", q.probability, q.theoretical, q.sample))
            .collect();
        let _ = writeln!(t, "  Q-Q (p: normal/sample) {}", pairs.join(", "));
        let _ = writeln!(
            t,
            "ADF (constant, {} of at most {} lags by AIC, {} rows): tau = {:.3}, p = {:.4}; critical 1/5/10 % {:.3}/{:.3}/{:.3}: {}",
            a.lags,
            a.max_lags,
            a.nobs,
            a.statistic,
            a.p_value,
            a.critical_1pct,
            a.critical_5pct,
            a.critical_10pct,
            yes_no(a.stationary_at_5pct, "unit root rejected, stationary at 5 %", "unit root not rejected at 5 %")
        );
        let _ = writeln!(
            t,
            "Bartlett over {} segments: statistic {:.3}, dof {}, p = {:.4}: {}",
            b.segments,
            b.statistic,
            b.dof,
            b.p_value,
            yes_no(
                b.equal_variances_at_5pct,
                "equal variances at 5 %",
                "equal variances rejected at 5 %"
            )
        );
        let _ = writeln!(
            t,
            "Ljung-Box over {} lags: Q = {:.3}, dof {}, p = {:.4}: {}",
            lb.lags,
            lb.statistic,
            lb.dof,
            lb.p_value,
            yes_no(lb.white_at_5pct, "white at 5 %", "whiteness rejected at 5 %")
        );
        let _ = write!(
            t,
            "PSD slope {:.3} ± {:.3} over {:.4}–{:.4} Hz: nearest {} (κ = {})",
            s.kappa,
            s.sigma,
            s.f_lo_hz,
            s.f_hi_hz,
            s.noise_type.name(),
            s.noise_type.slope()
        );
        t
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{DMatrix, DVector};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::StandardNormal;

    fn gauss(seed: u64, n: usize) -> Vec<f64> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n).map(|_| rng.sample::<f64, _>(StandardNormal)).collect()
    }

    fn ar1(seed: u64, n: usize, phi: f64) -> Vec<f64> {
        let mut y = 0.0;
        gauss(seed, n)
            .into_iter()
            .map(|e| {
                y = phi * y + e;
                y
            })
            .collect()
    }

    fn random_walk(seed: u64, n: usize) -> Vec<f64> {
        ar1(seed, n, 1.0)
    }

    fn close(a: f64, b: f64, rel: f64) -> bool {
        (a - b).abs() <= rel * a.abs().max(b.abs()).max(1e-300)
    }

    #[test]
    fn normality_moments_and_qq_correlation_match_direct_formulas() {
        let x: Vec<f64> = gauss(1, 1001).iter().map(|v| 3.0 + 0.2 * v + 0.05 * v * v).collect();
        let r = normality(&x).unwrap();
        let n = x.len() as f64;
        // Raw-moment forms, a different route from the code's central sums.
        let s1: f64 = x.iter().sum::<f64>() / n;
        let s2: f64 = x.iter().map(|v| v.powi(2)).sum::<f64>() / n;
        let s3: f64 = x.iter().map(|v| v.powi(3)).sum::<f64>() / n;
        let s4: f64 = x.iter().map(|v| v.powi(4)).sum::<f64>() / n;
        let m2 = s2 - s1 * s1;
        let m3 = s3 - 3.0 * s1 * s2 + 2.0 * s1.powi(3);
        let m4 = s4 - 4.0 * s1 * s3 + 6.0 * s1 * s1 * s2 - 3.0 * s1.powi(4);
        assert!(close(r.mean, s1, 1e-12));
        assert!(close(r.std, (m2 * n / (n - 1.0)).sqrt(), 1e-9));
        assert!(
            close(r.skewness, m3 / m2.powf(1.5), 1e-6),
            "{} {}",
            r.skewness,
            m3 / m2.powf(1.5)
        );
        assert!(close(r.excess_kurtosis, m4 / (m2 * m2) - 3.0, 1e-6));
        let s = r.skewness;
        let k = r.excess_kurtosis;
        assert!(close(r.jarque_bera, n / 6.0 * (s * s + k * k / 4.0), 1e-12));
        assert!(
            close(r.jarque_bera_p, (-r.jarque_bera / 2.0).exp(), 1e-9),
            "χ²₂ survival is exp(−x/2)"
        );

        // Pearson correlation of the order statistics with Blom quantiles, both centred explicitly.
        let mut sorted = x.clone();
        sorted.sort_by(|a, b| a.partial_cmp(b).unwrap());
        let normal = Normal::new(0.0, 1.0).unwrap();
        let q: Vec<f64> = (1..=x.len())
            .map(|i| normal.inverse_cdf((i as f64 - 0.375) / (n + 0.25)))
            .collect();
        let mq = q.iter().sum::<f64>() / n;
        let ms = sorted.iter().sum::<f64>() / n;
        let cov: f64 = q.iter().zip(&sorted).map(|(a, b)| (a - mq) * (b - ms)).sum();
        let vq: f64 = q.iter().map(|a| (a - mq).powi(2)).sum();
        let vs: f64 = sorted.iter().map(|b| (b - ms).powi(2)).sum();
        assert!(close(r.qq_correlation, cov / (vq * vs).sqrt(), 1e-9));

        // With n = 1001 the median is order statistic 500, and the 0.5 normal quantile is the mean.
        let mid = r.qq.iter().find(|p| p.probability == 0.5).unwrap();
        assert_eq!(mid.sample, sorted[500]);
        assert!(close(mid.theoretical, r.mean, 1e-12));
        assert_eq!(r.qq.len(), QQ_PROBABILITIES.len());
    }

    #[test]
    fn normality_accepts_gaussian_data_and_rejects_uniform_and_exponential() {
        // Under H₀ the seeded draw passes with probability 0.95; the alternatives have JB in the hundreds at
        // n = 5000 (uniform: K = −1.2 gives n/6·0.36 = 300), far past the 5 % point 5.99.
        let g = normality(&gauss(2, 5000)).unwrap();
        assert!(g.normal_at_5pct, "{g:?}");
        assert!(g.qq_correlation > 0.999, "{}", g.qq_correlation);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let u: Vec<f64> = (0..5000).map(|_| rng.random::<f64>()).collect();
        let ru = normality(&u).unwrap();
        assert!(!ru.normal_at_5pct && (ru.excess_kurtosis + 1.2).abs() < 0.1, "{ru:?}");
        let e: Vec<f64> = u.iter().map(|v| -(1.0 - v).ln()).collect();
        let re = normality(&e).unwrap();
        assert!(!re.normal_at_5pct && re.qq_correlation < 0.99, "{re:?}");
        // The Q–Q tails show the exponential's long right tail.
        assert!(re.qq.last().unwrap().sample > re.qq.last().unwrap().theoretical);
    }

    /// ADF regression built row by row as a matrix and solved by SVD (no normal equations), on the raw data.
    fn direct_adf(x: &[f64], p: usize, t0: usize) -> (f64, f64, usize) {
        let rows: Vec<usize> = (t0..x.len()).collect();
        let k = p + 2;
        let dy = |t: usize| x[t] - x[t - 1];
        let xm = DMatrix::from_fn(rows.len(), k, |r, c| {
            let t = rows[r];
            match c {
                0 => 1.0,
                1 => x[t - 1],
                _ => dy(t - (c - 1)),
            }
        });
        let yv = DVector::from_iterator(rows.len(), rows.iter().map(|&t| dy(t)));
        let svd = xm.clone().svd(true, true);
        let coef = svd.solve(&yv, 1e-14).unwrap();
        let resid = &yv - &xm * &coef;
        let rss = resid.norm_squared();
        // (XᵀX)⁻¹ = V Σ⁻² Vᵀ.
        let v = svd.v_t.as_ref().unwrap().transpose();
        let var_b1: f64 = (0..k).map(|j| v[(1, j)].powi(2) / svd.singular_values[j].powi(2)).sum();
        let s2 = rss / (rows.len() - k) as f64;
        (coef[1] / (s2 * var_b1).sqrt(), rss, rows.len())
    }

    #[test]
    fn adf_statistic_and_lag_choice_match_a_direct_regression() {
        // An AR(2) around an offset, so that lags matter and AIC has something to choose.
        let e = gauss(4, 600);
        let mut x = vec![10.0, 10.0];
        for t in 2..600 {
            x.push(10.0 + 0.5 * (x[t - 1] - 10.0) + 0.3 * (x[t - 2] - 10.0) + 0.1 * e[t]);
        }
        let max = 6;
        let r = adf(&x, Some(max)).unwrap();
        let aics: Vec<f64> = (0..=max)
            .map(|p| {
                let (_, rss, m) = direct_adf(&x, p, max + 1);
                m as f64 * (rss / m as f64).ln() + 2.0 * (p + 2) as f64
            })
            .collect();
        let best = (0..=max).min_by(|&a, &b| aics[a].total_cmp(&aics[b])).unwrap();
        assert_eq!(r.lags, best, "{aics:?}");
        let (tau, _, nobs) = direct_adf(&x, r.lags, r.lags + 1);
        assert_eq!(r.nobs, nobs);
        assert!(close(r.statistic, tau, 1e-8), "{} vs {tau}", r.statistic);
        // Every lag order, forced, to cover more than the chosen one.
        for p in 0..=3 {
            let forced = adf(&x, Some(p)).unwrap();
            let (tau, _, _) = direct_adf(&x, forced.lags, forced.lags + 1);
            assert!(close(forced.statistic, tau, 1e-8));
        }
    }

    #[test]
    fn adf_sliding_moments_equal_the_explicit_cross_products() {
        // XᵀX and Xᵀy of the explicit regressor matrix, for a lag order and start row that exercise every slide.
        let y = ar1(15, 300, 0.7);
        let dy: Vec<f64> = y.windows(2).map(|w| w[1] - w[0]).collect();
        for (p, t0) in [(0, 1), (7, 8), (7, 12), (20, 21)] {
            let (xtx, xty, yty, rows) = adf_moments(&y, &dy, p, t0);
            let ts: Vec<usize> = (t0..y.len()).collect();
            let xm = DMatrix::from_fn(ts.len(), p + 2, |r, c| match c {
                0 => 1.0,
                1 => y[ts[r] - 1],
                _ => y[ts[r] - c + 1] - y[ts[r] - c],
            });
            let resp = DVector::from_iterator(ts.len(), ts.iter().map(|&t| y[t] - y[t - 1]));
            assert_eq!(rows, ts.len());
            assert!(
                (&xtx - xm.transpose() * &xm).abs().max() < 1e-9 * xtx.abs().max(),
                "p {p}, t0 {t0}"
            );
            assert!((&xty - xm.transpose() * &resp).abs().max() < 1e-9 * xty.abs().max());
            assert!((yty - resp.norm_squared()).abs() < 1e-9 * yty);
        }
    }

    #[test]
    fn adf_rejects_a_unit_root_for_white_noise_and_not_for_a_random_walk() {
        // White noise: τ ≈ −√n-ish, far below −2.86. A random walk is H₀ itself: the seeded draw is not rejected
        // with probability 0.95.
        let w = adf(&gauss(5, 2000), None).unwrap();
        assert!(w.stationary_at_5pct && w.p_value < 0.001, "{w:?}");
        let rw = adf(&random_walk(6, 2000), None).unwrap();
        assert!(!rw.stationary_at_5pct && rw.p_value > 0.05, "{rw:?}");
        assert_eq!(w.max_lags, (12.0 * 20f64.powf(0.25)) as usize);
        assert!(w.critical_1pct < w.critical_5pct && w.critical_5pct < w.critical_10pct);
    }

    #[test]
    fn mackinnon_p_values_agree_with_the_2010_critical_values() {
        // Two independent publications: the 1994 p-value surface at the 2010 asymptotic quantiles must give
        // back their levels (to the approximation's accuracy, a few thousandths).
        let asymptotic = |row: usize| MACKINNON_2010_TAU_C[row][0];
        assert!((adf_p_value(asymptotic(0)) - 0.01).abs() < 0.002);
        assert!((adf_p_value(asymptotic(1)) - 0.05).abs() < 0.003);
        assert!((adf_p_value(asymptotic(2)) - 0.10).abs() < 0.005);
        // Continuous where the two polynomials meet, and monotone.
        assert!((adf_p_value(-1.61 - 1e-9) - adf_p_value(-1.61 + 1e-9)).abs() < 0.01);
        let mut last = 0.0;
        for i in 0..200 {
            let p = adf_p_value(-18.0 + 0.1 * i as f64);
            assert!(p >= last - 1e-12);
            last = p;
        }
        // Finite-sample critical values at T = 100: the familiar −3.50, −2.89, −2.58.
        assert!((mackinnon_critical(0, 100) + 3.498).abs() < 0.002);
        assert!((mackinnon_critical(1, 100) + 2.891).abs() < 0.002);
        assert!((mackinnon_critical(2, 100) + 2.582).abs() < 0.002);
    }

    #[test]
    fn adf_bad_input_is_named() {
        let e = adf(&gauss(7, 30), Some(10)).unwrap_err().to_string();
        assert!(e.contains("30 samples") && e.contains("10 lags"), "{e}");
        let mut x = gauss(7, 300);
        x[17] = f64::INFINITY;
        assert!(adf(&x, None).unwrap_err().to_string().contains("sample 17"));
        assert!(adf(&[1.0; 300], None)
            .unwrap_err()
            .to_string()
            .contains("variance is zero"));
    }

    #[test]
    fn bartlett_matches_the_formula_on_hand_made_segments() {
        let a = [1.0, 2.0, 3.0, 4.0];
        let b = [2.0, 4.0, 6.0, 8.0, 10.0];
        let c = [1.0, 1.0, 2.0];
        // Variances by hand: 5/3, 10, 1/3.
        let (v, n) = ([5.0 / 3.0, 10.0, 1.0 / 3.0], [4.0, 5.0, 3.0]);
        let (k, total) = (3.0, 12.0);
        let sp = (3.0 * v[0] + 4.0 * v[1] + 2.0 * v[2]) / (total - k);
        let num = (total - k) * f64::ln(sp) - (0..3).map(|i| (n[i] - 1.0) * v[i].ln()).sum::<f64>();
        let den = 1.0 + ((0..3).map(|i| 1.0 / (n[i] - 1.0)).sum::<f64>() - 1.0 / (total - k)) / (3.0 * (k - 1.0));
        let r = bartlett(&[&a, &b, &c]).unwrap();
        assert!(close(r.statistic, num / den, 1e-12));
        for (got, want) in r.variances.iter().zip(v) {
            assert!(close(*got, want, 1e-12));
        }
        assert_eq!(r.dof, 2);
        assert!(
            close(r.p_value, (-r.statistic / 2.0).exp(), 1e-9),
            "χ²₂ survival is exp(−x/2)"
        );
    }

    #[test]
    fn bartlett_rejects_a_doubled_variance_and_accepts_equal_ones() {
        // With 10 segments of 2000, doubling one variance gives Π ≈ 2000·(ln 2)²/2·0.9 ≈ 430 ≫ 16.9 (χ²₉ 5 %).
        // Equal variances pass with probability 0.95 for the seeded draw.
        let x = gauss(8, 20_000);
        let equal = bartlett(&split(&x, 10).unwrap()).unwrap();
        assert!(equal.equal_variances_at_5pct, "{equal:?}");
        let mut y = x.clone();
        y[4000..6000].iter_mut().for_each(|v| *v *= 2f64.sqrt());
        let doubled = bartlett(&split(&y, 10).unwrap()).unwrap();
        assert!(
            !doubled.equal_variances_at_5pct && doubled.p_value < 1e-10,
            "{doubled:?}"
        );
    }

    #[test]
    fn bartlett_and_split_bad_input_is_named() {
        let x = gauss(9, 10);
        assert!(bartlett(&[&x]).unwrap_err().to_string().contains("need at least 2"));
        assert!(bartlett(&[&x, &[1.0]]).unwrap_err().to_string().contains("segment 1"));
        assert!(bartlett(&[&x, &[1.0, 1.0]])
            .unwrap_err()
            .to_string()
            .contains("segment 1 has zero variance"));
        assert!(bartlett(&[&x, &[1.0, f64::NAN]])
            .unwrap_err()
            .to_string()
            .contains("segment 1: sample 1"));
        let parts = split(&x, 3).unwrap();
        assert_eq!(parts.len(), 3);
        assert!(parts.iter().all(|p| p.len() == 3));
        assert_eq!(parts[2], &x[6..9]);
        assert!(split(&x, 6).is_err() && split(&x, 0).is_err());
    }

    #[test]
    fn ljung_box_matches_a_direct_autocorrelation_sum() {
        let x: Vec<f64> = ar1(10, 500, 0.2).iter().map(|v| v + 5.0).collect();
        let r = ljung_box(&x, 10, 2).unwrap();
        let n = x.len();
        let m = x.iter().sum::<f64>() / n as f64;
        let c0: f64 = (0..n).map(|t| (x[t] - m) * (x[t] - m)).sum();
        let mut q = 0.0;
        for k in 1..=10 {
            let ck: f64 = (0..n - k).map(|t| (x[t] - m) * (x[t + k] - m)).sum();
            q += (ck / c0).powi(2) / (n - k) as f64;
        }
        q *= (n * (n + 2)) as f64;
        assert!(close(r.statistic, q, 1e-10));
        assert_eq!(r.dof, 8);
        let chi = ChiSquared::new(8.0).unwrap();
        assert!(close(r.p_value, 1.0 - chi.cdf(q), 1e-9));
    }

    #[test]
    fn ljung_box_accepts_white_noise_and_rejects_an_ar1() {
        // White: accepted with probability 0.95 for the seeded draw. AR(1), φ = 0.5, n = 2000: ρ₁ = 0.5 alone
        // gives Q ≈ 2000·0.25 = 500 against the χ²₂₀ 5 % point 31.4.
        let w = ljung_box(&gauss(11, 2000), 20, 0).unwrap();
        assert!(w.white_at_5pct, "{w:?}");
        let a = ljung_box(&ar1(12, 2000, 0.5), 20, 0).unwrap();
        assert!(!a.white_at_5pct && a.p_value < 1e-10, "{a:?}");
        assert!((a.acf[0] - 0.5).abs() < 0.1);
        assert!(ljung_box(&gauss(13, 15), 20, 0)
            .unwrap_err()
            .to_string()
            .contains("too few"));
        assert!(ljung_box(&gauss(11, 100), 3, 3)
            .unwrap_err()
            .to_string()
            .contains("no degrees of freedom"));
    }

    #[test]
    fn analyse_bundles_every_test_with_a_readable_summary() {
        let x: Vec<f64> = gauss(14, 8192).iter().map(|v| 0.01 * v).collect();
        let r = analyse(&x, 100.0, 4).unwrap();
        assert!(r.adf.stationary_at_5pct && r.bartlett.segments == 4);
        assert_eq!(r.psd_slope.noise_type, psd::NoiseType::White);
        let t = r.text();
        for key in [
            "8192 samples at 100 Hz",
            "Jarque-Bera",
            "ADF",
            "Bartlett over 4 segments",
            "Ljung-Box",
            "white noise",
        ] {
            assert!(t.contains(key), "{key} missing from\n{t}");
        }
        let json = serde_json::to_value(&r).unwrap();
        assert!(json["adf"]["statistic"].is_number() && json["psd_slope"]["noise_type"] == "white");
        assert!(analyse(&x[..100], 100.0, 4).is_err());
        assert!(analyse(&x, 0.0, 4).unwrap_err().to_string().contains("rate"));
    }
}
