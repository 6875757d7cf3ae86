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
        let twin = k != 0 && !(len.is_multiple_of(2) && k == last);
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
///
/// Every bin weighs the same, so the many high-frequency bins dominate a wide band. For a steep (red) spectrum
/// start a few bins above DC: the Hann main lobe spreads ±2 bins and lifts the lowest ones, steepening a
/// random walk's −2 by about 0.03 when the band starts at the first bin.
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

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::StandardNormal;

    fn gauss(seed: u64, n: usize, sigma: f64) -> Vec<f64> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n).map(|_| sigma * rng.sample::<f64, _>(StandardNormal)).collect()
    }

    #[test]
    fn one_segment_equals_a_direct_dft_periodogram() {
        // O(L²) DFT of the windowed, mean-removed data, one-sided by doubling the interior bins.
        let (fs, len) = (50.0, 64);
        let x: Vec<f64> = gauss(1, len, 1.0)
            .iter()
            .enumerate()
            .map(|(i, v)| v + 0.01 * i as f64)
            .collect();
        let p = welch(&x, fs, len).unwrap();
        assert_eq!((p.segments, p.psd.len()), (1, len / 2 + 1));
        let m = x.iter().sum::<f64>() / len as f64;
        let w: Vec<f64> = (0..len)
            .map(|i| (std::f64::consts::PI * i as f64 / len as f64).sin().powi(2))
            .collect();
        let u: f64 = w.iter().map(|v| v * v).sum();
        for k in 0..=len / 2 {
            let (mut re, mut im) = (0.0, 0.0);
            for (i, (xi, wi)) in x.iter().zip(&w).enumerate() {
                let a = -2.0 * std::f64::consts::PI * (k * i) as f64 / len as f64;
                re += (xi - m) * wi * a.cos();
                im += (xi - m) * wi * a.sin();
            }
            let two_sided = (re * re + im * im) / (fs * u);
            let want = if k == 0 || k == len / 2 {
                two_sided
            } else {
                2.0 * two_sided
            };
            assert!(
                (p.psd[k] - want).abs() <= 1e-10 * want.max(1e-12),
                "bin {k}: {} vs {want}",
                p.psd[k]
            );
            assert!((p.freq_hz[k] - k as f64 * fs / len as f64).abs() < 1e-12);
        }
    }

    #[test]
    fn white_noise_is_flat_at_two_sigma_squared_over_fs_and_integrates_to_its_variance() {
        let (fs, sigma, n, len) = (200.0, 0.3, 1 << 17, 512);
        let x = gauss(2, n, sigma);
        let p = welch(&x, fs, len).unwrap();
        let df = fs / len as f64;
        // Parseval: the rectangle sum over every bin (DC and Nyquist included) is the windowed variance; both
        // estimate σ² from the same data, so they agree far better than either's own 2/√n ≈ 0.4 % scatter.
        let var = x.iter().map(|v| v * v).sum::<f64>() / n as f64 - (x.iter().sum::<f64>() / n as f64).powi(2);
        let integral: f64 = p.psd.iter().sum::<f64>() * df;
        assert!((integral / var - 1.0).abs() < 0.01, "{integral} vs {var}");
        // The mean level over the interior bins: each bin averages ~511 periodograms (≈ 256 independent), so the
        // mean of 255 bins has a relative scatter near 1/√(256·255/2) ≈ 0.5 %; 3 % is generous.
        let level = 2.0 * sigma * sigma / fs;
        let interior = &p.psd[1..len / 2];
        let mean = interior.iter().sum::<f64>() / interior.len() as f64;
        assert!((mean / level - 1.0).abs() < 0.03, "{mean} vs {level}");
        let s = slope(&p, df, fs / 2.0).unwrap();
        assert!(s.kappa.abs() < 3.0 * s.sigma, "{s:?}");
        assert_eq!(s.noise_type, NoiseType::White);
    }

    #[test]
    fn slope_sigma_is_honest_over_many_white_records() {
        // If σ is a standard error, κ/σ over independent white-noise records has RMS 1; 100 records estimate it
        // to about ±7 %, and a σ ignoring the Hann correlation of neighbouring bins comes out near 1.3.
        let mut sum2 = 0.0;
        for seed in 0..100 {
            let p = welch(&gauss(100 + seed, 8192, 1.0), 100.0, 256).unwrap();
            let s = slope(&p, p.freq_hz[1], 50.0).unwrap();
            sum2 += (s.kappa / s.sigma).powi(2);
        }
        let rms = (sum2 / 100.0).sqrt();
        assert!((0.75..1.25).contains(&rms), "RMS of κ/σ is {rms}");
    }

    #[test]
    fn a_random_walk_has_slope_minus_two() {
        // The discrete random walk's PSD is ∝ 1/sin²(πf/fs), within 1 % of f⁻² below fs/20. The band starts at
        // bin 8: below, the Hann main lobe lifts the steep spectrum's lowest bins (κ −2.026 on average from bin 1
        // over 20 seeds, −2.001 from bin 8).
        let mut y = 0.0;
        let x: Vec<f64> = gauss(3, 1 << 16, 1.0)
            .into_iter()
            .map(|e| {
                y += e;
                y
            })
            .collect();
        let (fs, len) = (100.0, 2048);
        let p = welch(&x, fs, len).unwrap();
        let s = slope(&p, 8.0 * fs / len as f64, fs / 20.0).unwrap();
        assert!((s.kappa + 2.0).abs() < 3.0 * s.sigma, "{s:?}");
        assert_eq!(s.noise_type, NoiseType::RandomWalk);
    }

    #[test]
    fn a_sinusoid_peaks_at_its_frequency_with_its_power() {
        // 12.5 Hz falls on bin 32 at fs = 100, L = 256; the Hann main lobe spreads A²/2 over bins 31–33.
        let (fs, len, f0, amp) = (100.0, 256, 12.5, 2.0);
        let noise = gauss(4, 8192, 0.01);
        let x: Vec<f64> = noise
            .iter()
            .enumerate()
            .map(|(i, e)| amp * (2.0 * std::f64::consts::PI * f0 * i as f64 / fs).sin() + e)
            .collect();
        let p = welch(&x, fs, len).unwrap();
        let peak = (0..p.psd.len()).max_by(|&a, &b| p.psd[a].total_cmp(&p.psd[b])).unwrap();
        assert_eq!(p.freq_hz[peak], f0);
        let power: f64 = p.psd[peak - 2..=peak + 2].iter().sum::<f64>() * fs / len as f64;
        assert!((power / (amp * amp / 2.0) - 1.0).abs() < 0.01, "{power}");
    }

    #[test]
    fn table_2_names_the_nearest_slope() {
        assert_eq!(NoiseType::nearest(0.3), NoiseType::White);
        assert_eq!(NoiseType::nearest(-0.8), NoiseType::Flicker);
        assert_eq!(NoiseType::nearest(-2.4), NoiseType::RandomWalk);
        assert_eq!(NoiseType::nearest(-5.0), NoiseType::FlickerRandomWalk);
        assert_eq!(NoiseType::nearest(1.7), NoiseType::Quantization);
        assert_eq!(
            serde_json::to_value(NoiseType::FlickerRandomWalk).unwrap(),
            "flicker_random_walk"
        );
    }

    #[test]
    fn bad_input_is_named() {
        let x = gauss(5, 100, 1.0);
        assert!(welch(&x, 10.0, 200).unwrap_err().to_string().contains("100 samples"));
        assert!(welch(&x, -1.0, 16).unwrap_err().to_string().contains("rate"));
        assert!(welch(&x, 10.0, 4).unwrap_err().to_string().contains("too short"));
        assert!(welch(&[2.0; 64], 10.0, 16)
            .unwrap_err()
            .to_string()
            .contains("variance is zero"));
        let mut y = x.clone();
        y[42] = f64::NAN;
        assert!(welch(&y, 10.0, 16).unwrap_err().to_string().contains("sample 42"));
        let p = welch(&x, 10.0, 16).unwrap();
        assert!(slope(&p, 3.0, 2.0).unwrap_err().to_string().contains("not an interval"));
        assert!(slope(&p, 0.1, 1.0).unwrap_err().to_string().contains("need at least 4"));
    }
}
