//! Welch power spectral density of a channel and its log-log slope, read as a noise type by Table 2 of the
//! `static-mems-stochastic-analysis` seed (section 3.1.6).
//!
//! Convention: the PSD is one-sided, S(f) for 0 ≤ f ≤ fs/2, such that the variance is ∫₀^{fs/2} S(f) df, in the
//! channel's unit²/Hz. White noise of standard deviation σ sampled at fs is flat at S = 2σ²/fs. A sensor's noise
//! density N in unit/√Hz as IEEE Std 952 and kalibr define it (σ = N·√fs, the Allan deviation N/√τ) is therefore
//! flat at S = 2N².

use super::check_finite;
use crate::{Error, Result};
use realfft::RealFftPlanner;
use serde::Serialize;

/// A one-sided PSD at the frequencies of one Welch segment, 0 … fs/2.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Psd {
    pub rate_hz: f64,
    pub segment_len: usize,
    /// Segments averaged (Hann window, 50 % overlap).
    pub segments: usize,
    pub freq_hz: Vec<f64>,
    /// unit²/Hz.
    pub psd: Vec<f64>,
}

/// Welch's estimate: segments of `segment_len` overlapping by half, each with its mean removed and a periodic
/// Hann window, the periodograms averaged. The tail that does not fill a segment is left out.
pub fn welch(x: &[f64], rate_hz: f64, segment_len: usize) -> Result<Psd> {
    check_finite("welch", x)?;
    if !(rate_hz.is_finite() && rate_hz > 0.0) {
        return Err(Error::Analysis(format!(
            "welch: the rate must be positive, not {rate_hz} Hz"
        )));
    }
    if segment_len < 8 {
        return Err(Error::Analysis(format!(
            "welch: a segment of {segment_len} samples is too short: need at least 8"
        )));
    }
    if x.len() < segment_len {
        return Err(Error::Analysis(format!(
            "welch: {} samples are too few for a segment of {segment_len}",
            x.len()
        )));
    }
    if x.iter().all(|v| *v == x[0]) {
        return Err(Error::Analysis(format!(
            "welch: all {} samples equal {}: the variance is zero",
            x.len(),
            x[0]
        )));
    }
    let len = segment_len;
    let window: Vec<f64> = (0..len)
        .map(|i| 0.5 - 0.5 * (2.0 * std::f64::consts::PI * i as f64 / len as f64).cos())
        .collect();
    let window_power: f64 = window.iter().map(|w| w * w).sum();
    let fft = RealFftPlanner::<f64>::new().plan_fft_forward(len);
    let mut input = fft.make_input_vec();
    let mut spectrum = fft.make_output_vec();
    let mut psd = vec![0.0; spectrum.len()];
    let step = len / 2;
    let segments = (x.len() - len) / step + 1;
    for s in 0..segments {
        let seg = &x[s * step..s * step + len];
        let m = seg.iter().sum::<f64>() / len as f64;
        for ((out, v), w) in input.iter_mut().zip(seg).zip(&window) {
            *out = (v - m) * w;
        }
        fft.process(&mut input, &mut spectrum)
            .map_err(|e| Error::Analysis(format!("welch: FFT of segment {s} failed: {e}")))?;
        for (p, c) in psd.iter_mut().zip(&spectrum) {
            *p += c.norm_sqr();
        }
    }
    // |X_k|²/(fs·Σw²) is the two-sided density; the one-sided one doubles every bin that has a negative twin.
    let scale = 1.0 / (rate_hz * window_power * segments as f64);
    let last = psd.len() - 1;
    for (k, p) in psd.iter_mut().enumerate() {
        let twin = k != 0 && !(len % 2 == 0 && k == last);
        *p *= if twin { 2.0 * scale } else { scale };
    }
    let freq_hz = (0..psd.len()).map(|k| k as f64 * rate_hz / len as f64).collect();
    Ok(Psd {
        rate_hz,
        segment_len,
        segments,
        freq_hz,
        psd,
    })
}

/// The noise types of the seed's Table 2, "Noise model identification from PSD slopes (log–log scale)".
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum NoiseType {
    /// κ = +1, "high-frequency dominance". (The seed's value: the angle quantisation of rate data in
    /// IEEE Std 952 rises as f², so read +1 … +2 as quantisation.)
    Quantization,
    /// κ ≈ 0, "no temporal correlation".
    White,
    /// κ = −1, "long-term correlation".
    Flicker,
    /// κ = −2, "integrated process".
    RandomWalk,
    /// κ = −3, "strong low-frequency drift".
    FlickerRandomWalk,
}

impl NoiseType {
    pub const ALL: [NoiseType; 5] = [
        NoiseType::Quantization,
        NoiseType::White,
        NoiseType::Flicker,
        NoiseType::RandomWalk,
        NoiseType::FlickerRandomWalk,
    ];

    /// The characteristic slope κ of Table 2.
    pub fn slope(self) -> f64 {
        match self {
            NoiseType::Quantization => 1.0,
            NoiseType::White => 0.0,
            NoiseType::Flicker => -1.0,
            NoiseType::RandomWalk => -2.0,
            NoiseType::FlickerRandomWalk => -3.0,
        }
    }

    /// The name as Table 2 writes it.
    pub fn name(self) -> &'static str {
        match self {
            NoiseType::Quantization => "quantization noise",
            NoiseType::White => "white noise",
            NoiseType::Flicker => "flicker noise (1/f)",
            NoiseType::RandomWalk => "random walk noise",
            NoiseType::FlickerRandomWalk => "flicker random walk",
        }
    }

    /// The type whose characteristic slope is nearest `kappa`.
    pub fn nearest(kappa: f64) -> NoiseType {
        NoiseType::ALL
            .into_iter()
            .min_by(|a, b| (a.slope() - kappa).abs().total_cmp(&(b.slope() - kappa).abs()))
            .unwrap_or(NoiseType::White)
    }
}

/// The least-squares line log10 S = κ·log10 f + C₀ over a band, and the noise type it points to.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PsdSlope {
    pub kappa: f64,
    /// Standard error of κ: the OLS one, inflated for the correlation of neighbouring Welch bins (a Hann window
    /// correlates adjacent bins by about 0.44 in power) as estimated from the residuals at lags 1 and 2.
    pub sigma: f64,
    /// C₀, log10 of the PSD at 1 Hz on the fitted line.
    pub intercept: f64,
    pub f_lo_hz: f64,
    pub f_hi_hz: f64,
    /// Frequency bins in the fit.
    pub bins: usize,
    pub noise_type: NoiseType,
}

/// Fits the log-log slope of `psd` over the bins with f_lo ≤ f ≤ f_hi (DC excluded); needs 4 bins, all positive.
pub fn slope(psd: &Psd, f_lo_hz: f64, f_hi_hz: f64) -> Result<PsdSlope> {
    if !(f_lo_hz.is_finite() && f_hi_hz.is_finite() && f_lo_hz < f_hi_hz) {
        return Err(Error::Analysis(format!(
            "psd slope: the band {f_lo_hz}–{f_hi_hz} Hz is not an interval"
        )));
    }
    let mut pts = Vec::new();
    for (f, s) in psd.freq_hz.iter().zip(&psd.psd) {
        if *f > 0.0 && *f >= f_lo_hz && *f <= f_hi_hz {
            if !(s.is_finite() && *s > 0.0) {
                return Err(Error::Analysis(format!(
                    "psd slope: the PSD at {f} Hz is {s}: its log is undefined"
                )));
            }
            pts.push((f.log10(), s.log10()));
        }
    }
    let m = pts.len();
    if m < 4 {
        return Err(Error::Analysis(format!(
            "psd slope: {m} frequency bins in {f_lo_hz}–{f_hi_hz} Hz: need at least 4 (longer Welch segments or a wider band)"
        )));
    }
    let mx = pts.iter().map(|p| p.0).sum::<f64>() / m as f64;
    let my = pts.iter().map(|p| p.1).sum::<f64>() / m as f64;
    let sxx: f64 = pts.iter().map(|p| (p.0 - mx).powi(2)).sum();
    let sxy: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    let kappa = sxy / sxx;
    let intercept = my - kappa * mx;
    let resid: Vec<f64> = pts.iter().map(|p| p.1 - intercept - kappa * p.0).collect();
    let rss: f64 = resid.iter().map(|r| r * r).sum();
    let acf = |k: usize| resid[k..].iter().zip(&resid).map(|(a, b)| a * b).sum::<f64>() / rss;
    // Var(κ) for residuals correlated over short lags, with a regressor that varies slowly from bin to bin:
    // multiplied by 1 + 2Σρ_k.
    let inflation = if rss > 0.0 {
        (1.0 + 2.0 * (acf(1) + acf(2))).max(1.0)
    } else {
        1.0
    };
    let sigma = (rss / (m - 2) as f64 / sxx * inflation).sqrt();
    Ok(PsdSlope {
        kappa,
        sigma,
        intercept,
        f_lo_hz,
        f_hi_hz,
        bins: m,
        noise_type: NoiseType::nearest(kappa),
    })
}
