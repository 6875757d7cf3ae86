//! Kalman estimation of the Gauss-Markov bias instability of the six IMU channels (thesis chapter 6,
//! section 7.4).
//!
//! The input is the compensated IMU data (eq. 5.17/5.18) minus the reference input: what is left is the
//! bias instability plus white noise. The model is the thesis's:
//!
//! ```text
//! x_k = A x_{k−1} + w_k,   A = diag(e^{−dt/τ_i})             eq. 6.1 (first-order Gauss-Markov, eq. 4.1)
//! z_k = C x_k + v_k,       C = I                              eq. 6.2
//! P0 = diag(σ_bias²),  R = diag(σ_white²),  Q = diag(σ_bias² (1 − e^{−2dt/τ_i}))   eq. 6.5–6.7, 4.3
//! ```
//!
//! with the time and measurement updates of eq. 3.5–3.9 at every sample, starting from x̂ = 0.
//!
//! A, C, Q, R and P0 are all diagonal, so the 6-state filter is exactly six independent scalar filters: P
//! stays diagonal and the gain is diagonal. That is how it is computed here (O(1) per sample and channel, no
//! matrix inverse); a test checks it against the general matrix form.
//!
//! Two tunings ([`Tuning`]):
//! - [`Tuning::Consistent`] (the default) uses the 1σ values. With the right noise parameters it is the
//!   statistically consistent filter: the reported σ is the RMS of the actual estimation error.
//! - [`Tuning::Thesis`] uses (3σ)² for P0, R and Q, exactly as eq. 6.5–6.7. Scaling all three by 9 leaves Q/R
//!   and P0/R unchanged, so the gain and the estimate are the same as the consistent filter's, but P is 9× too
//!   large: the reported σ is 3× the actual error (what the thesis reads as the ±3σ envelope is the 9σ one).
//!
//! Note on the thesis's numbers: eq. 7.1 and 7.4 do not follow from Table 13 for every channel (e^{−dt/T}
//! is 0.99900 for the 1 s accelerometers, not 0.9999; eq. 4.3 gives 3σ_w = 1.732e-4 deg/s for the 15 s
//! gyroscopes, not 2.999e-5). This module computes A and Q from the stated τ and σ.

use super::Channel;
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::io::Write as _;

/// The noise parameters of one channel, in the channel's units (deg/s or g).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GmChannel {
    /// Correlation time of the Gauss-Markov bias, s.
    pub tau_s: f64,
    /// Bias instability: the Gauss-Markov process's 1σ.
    pub sigma_bias: f64,
    /// Per-sample white noise 1σ: the noise density times √(rate).
    pub sigma_white: f64,
}

impl GmChannel {
    /// From a white noise density (deg/s/√Hz or g/√Hz), as IMU data sheets, the simulator's profile and the
    /// ADEV fit give it.
    pub fn from_density(tau_s: f64, sigma_bias: f64, density_per_rthz: f64, rate_hz: f64) -> Self {
        GmChannel {
            tau_s,
            sigma_bias,
            sigma_white: density_per_rthz * rate_hz.sqrt(),
        }
    }
}

/// How P0, R and Q are scaled from the noise parameters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Tuning {
    /// 1σ values: the statistically consistent filter.
    #[default]
    Consistent,
    /// (3σ)² values, as thesis eq. 6.5–6.7: the same estimate, σ reported 3× too large.
    Thesis,
}

/// Per-channel overrides. R and Q are the diagonal entries themselves (variances, in the channel's units
/// squared), used as given whatever the [`Tuning`]; τ replaces the channel's correlation time in A and, where
/// Q is not overridden, in Q.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Overrides {
    pub r: [Option<f64>; 6],
    pub tau_s: [Option<f64>; 6],
    pub q: [Option<f64>; 6],
}

/// Everything the filter needs besides the data.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct KalmanTuning {
    /// In the order of [`Channel::ALL`].
    pub channels: [GmChannel; 6],
    pub tuning: Tuning,
    pub overrides: Overrides,
}

/// The diagonal entries of one channel's scalar filter.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Scalar {
    phi: f64,
    p0: f64,
    q: f64,
    r: f64,
}

impl KalmanTuning {
    /// Consistent tuning, no overrides.
    pub fn new(channels: [GmChannel; 6]) -> Self {
        KalmanTuning {
            channels,
            tuning: Tuning::Consistent,
            overrides: Overrides::default(),
        }
    }

    /// From per-channel correlation times (s), bias instabilities (1σ) and white noise densities (per √Hz), in
    /// the order of [`Channel::ALL`] and the channels' units: the simulator's IMU profile or the ADEV fit.
    pub fn from_densities(tau_s: [f64; 6], sigma_bias: [f64; 6], density_per_rthz: [f64; 6], rate_hz: f64) -> Self {
        Self::new(std::array::from_fn(|i| {
            GmChannel::from_density(tau_s[i], sigma_bias[i], density_per_rthz[i], rate_hz)
        }))
    }

    /// The scalar filter of each channel at sample interval `dt`, checked.
    fn scalars(&self, dt: f64) -> Result<[Scalar; 6]> {
        let scale = match self.tuning {
            Tuning::Consistent => 1.0,
            Tuning::Thesis => 9.0,
        };
        let mut out = [Scalar {
            phi: 0.0,
            p0: 0.0,
            q: 0.0,
            r: 0.0,
        }; 6];
        for c in Channel::ALL {
            let i = c.index();
            let ch = &self.channels[i];
            let bad = |what: &str, v: f64| {
                Err(Error::Analysis(format!(
                    "kalman: channel {}: {what} is {v}, must be a positive finite number",
                    c.name()
                )))
            };
            let positive = |v: f64| v.is_finite() && v > 0.0;
            let tau = self.overrides.tau_s[i].unwrap_or(ch.tau_s);
            if !positive(tau) {
                return bad("tau_s", tau);
            }
            if !positive(ch.sigma_bias) {
                return bad("sigma_bias", ch.sigma_bias);
            }
            let r = match self.overrides.r[i] {
                Some(r) if !positive(r) => return bad("the R override", r),
                Some(r) => r,
                None if !positive(ch.sigma_white) => return bad("sigma_white", ch.sigma_white),
                None => scale * ch.sigma_white * ch.sigma_white,
            };
            let q = match self.overrides.q[i] {
                // Q = 0 is a legitimate choice (a random constant), so only negative values are refused.
                Some(q) if !(q.is_finite() && q >= 0.0) => {
                    return Err(Error::Analysis(format!(
                        "kalman: channel {}: the Q override is {q}, must be a finite number ≥ 0",
                        c.name()
                    )))
                }
                Some(q) => q,
                // Eq. 4.3; −expm1 keeps its precision when dt ≪ τ.
                None => scale * ch.sigma_bias * ch.sigma_bias * -(-2.0 * dt / tau).exp_m1(),
            };
            out[i] = Scalar {
                phi: (-dt / tau).exp(),
                p0: scale * ch.sigma_bias * ch.sigma_bias,
                q,
                r,
            };
        }
        Ok(out)
    }
}

/// The filter's output, one row per input sample, in the order of [`Channel::ALL`] and the channels' units.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KalmanEstimate {
    /// The a posteriori bias-instability estimate x̂_k.
    pub estimate: Vec<[f64; 6]>,
    /// Its 1σ, √P_k (as the tuning reports it: 3× the actual error with [`Tuning::Thesis`]).
    pub sigma: Vec<[f64; 6]>,
}

/// How an estimate compares with the true bias of one channel (on the simulator).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TruthStats {
    pub channel: Channel,
    /// Samples compared.
    pub samples: usize,
    /// RMS of estimate − truth, in the channel's units.
    pub rms_error: f64,
    /// Mean reported σ over the samples compared.
    pub mean_sigma: f64,
    /// Fraction of samples with |estimate − truth| ≤ 3σ (0.9973 for a consistent filter).
    pub within_3sigma: f64,
    /// RMS of (estimate − truth)/σ (1 for a consistent filter).
    pub rms_normalised: f64,
}

/// Runs the filter over `residuals` (compensated data minus reference input; gx, gy, gz in deg/s, ax, ay, az
/// in g) sampled at `rate_hz`.
pub fn estimate(residuals: &[[f64; 6]], rate_hz: f64, tuning: &KalmanTuning) -> Result<KalmanEstimate> {
    if residuals.is_empty() {
        return Err(Error::Analysis("kalman: no samples".into()));
    }
    if !(rate_hz.is_finite() && rate_hz > 0.0) {
        return Err(Error::Analysis(format!(
            "kalman: rate_hz is {rate_hz}, must be a positive finite number"
        )));
    }
    let scalars = tuning.scalars(1.0 / rate_hz)?;
    let n = residuals.len();
    let mut out = KalmanEstimate {
        estimate: vec![[0.0; 6]; n],
        sigma: vec![[0.0; 6]; n],
    };
    let mut column = vec![0.0; n];
    for c in Channel::ALL {
        let i = c.index();
        for (z, row) in column.iter_mut().zip(residuals) {
            *z = row[i];
        }
        super::check_finite(&format!("kalman: channel {}", c.name()), &column)?;
        let s = scalars[i];
        let (mut x, mut p) = (0.0, s.p0);
        for (k, &z) in column.iter().enumerate() {
            // Eq. 3.5, 3.6.
            x *= s.phi;
            p = s.phi * s.phi * p + s.q;
            // Eq. 3.7–3.9 with C = 1. 0 < K < 1, so P stays positive without the Joseph form.
            let gain = p / (p + s.r);
            x += gain * (z - x);
            p *= 1.0 - gain;
            out.estimate[k][i] = x;
            out.sigma[k][i] = p.sqrt();
        }
    }
    Ok(out)
}

impl KalmanEstimate {
    /// Writes the series as CSV: `t_s` = (`first_sample` + row) / `rate_hz`, then the six estimates and the
    /// six σ.
    pub fn write_csv(&self, w: impl std::io::Write, rate_hz: f64, first_sample: u64) -> std::io::Result<()> {
        let mut w = std::io::BufWriter::new(w);
        writeln!(
            w,
            "t_s,gx_bias_dps,gy_bias_dps,gz_bias_dps,ax_bias_g,ay_bias_g,az_bias_g,\
             gx_sigma_dps,gy_sigma_dps,gz_sigma_dps,ax_sigma_g,ay_sigma_g,az_sigma_g"
        )?;
        for (k, (x, s)) in self.estimate.iter().zip(&self.sigma).enumerate() {
            write!(w, "{}", (first_sample + k as u64) as f64 / rate_hz)?;
            for v in x.iter().chain(s) {
                write!(w, ",{v}")?;
            }
            writeln!(w)?;
        }
        w.flush()
    }

    /// Compares the estimate with the true bias `truth` (one row per sample, as the input), from sample
    /// `from_sample` on (to leave out the initial convergence).
    pub fn against_truth(&self, truth: &[[f64; 6]], from_sample: usize) -> Result<[TruthStats; 6]> {
        if truth.len() != self.estimate.len() {
            return Err(Error::Analysis(format!(
                "kalman: {} truth samples for {} estimates",
                truth.len(),
                self.estimate.len()
            )));
        }
        if from_sample >= truth.len() {
            return Err(Error::Analysis(format!(
                "kalman: from_sample {from_sample} leaves nothing of {} samples",
                truth.len()
            )));
        }
        let rows = from_sample..truth.len();
        let n = rows.len();
        Ok(Channel::ALL.map(|c| {
            let i = c.index();
            let (mut e2, mut s_sum, mut z2, mut inside) = (0.0, 0.0, 0.0, 0usize);
            for k in rows.clone() {
                let e = self.estimate[k][i] - truth[k][i];
                let s = self.sigma[k][i];
                e2 += e * e;
                s_sum += s;
                z2 += (e / s).powi(2);
                inside += usize::from(e.abs() <= 3.0 * s);
            }
            let n_f = n as f64;
            TruthStats {
                channel: c,
                samples: n,
                rms_error: (e2 / n_f).sqrt(),
                mean_sigma: s_sum / n_f,
                within_3sigma: inside as f64 / n_f,
                rms_normalised: (z2 / n_f).sqrt(),
            }
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{SMatrix, SVector};

    type M6 = SMatrix<f64, 6, 6>;
    type V6 = SVector<f64, 6>;

    /// Arbitrary but reproducible data in [−1, 1): the filter's algebra does not depend on the data being random.
    fn hash(k: usize, c: usize) -> f64 {
        let v = ((k as f64) * 12.9898 + (c as f64) * 78.233).sin() * 43758.5453;
        2.0 * (v - v.floor()) - 1.0
    }

    fn thesis_table13() -> KalmanTuning {
        KalmanTuning::from_densities(
            [15.0, 15.0, 15.0, 1.0, 1.0, 1.0],
            [0.005, 0.005, 0.005, 0.5e-3, 0.5e-3, 0.5e-3],
            [0.0015, 0.0015, 0.0015, 0.00027, 0.00027, 0.00027],
            1000.0,
        )
    }

    fn data(n: usize, tuning: &KalmanTuning) -> Vec<[f64; 6]> {
        (0..n)
            .map(|k| {
                std::array::from_fn(|c| {
                    let ch = &tuning.channels[c];
                    ch.sigma_bias * (k as f64 * 1e-3 / ch.tau_s).sin() + 2.0 * ch.sigma_white * hash(k, c)
                })
            })
            .collect()
    }

    /// Eq. 3.5–3.9 with full 6×6 matrices and a matrix inverse, written from the equations.
    fn matrix_filter(z: &[[f64; 6]], rate_hz: f64, t: &KalmanTuning) -> KalmanEstimate {
        let dt = 1.0 / rate_hz;
        let scale = if t.tuning == Tuning::Thesis { 9.0 } else { 1.0 };
        let mut a = M6::zeros();
        let mut q = M6::zeros();
        let mut r = M6::zeros();
        let mut p = M6::zeros();
        for i in 0..6 {
            let ch = &t.channels[i];
            let tau = t.overrides.tau_s[i].unwrap_or(ch.tau_s);
            a[(i, i)] = (-dt / tau).exp();
            q[(i, i)] = t.overrides.q[i].unwrap_or(scale * ch.sigma_bias.powi(2) * (1.0 - (-2.0 * dt / tau).exp()));
            r[(i, i)] = t.overrides.r[i].unwrap_or(scale * ch.sigma_white.powi(2));
            p[(i, i)] = scale * ch.sigma_bias.powi(2);
        }
        let c = M6::identity();
        let mut x = V6::zeros();
        let mut out = KalmanEstimate {
            estimate: vec![],
            sigma: vec![],
        };
        for zk in z {
            x = a * x;
            p = a * p * a.transpose() + q;
            let k = p * c.transpose() * (c * p * c.transpose() + r).try_inverse().unwrap();
            x += k * (V6::from(*zk) - c * x);
            p = (M6::identity() - k * c) * p;
            out.estimate.push(x.into());
            out.sigma.push(std::array::from_fn(|i| p[(i, i)].sqrt()));
        }
        out
    }

    /// Largest difference between two series, relative to the largest magnitude in its channel (values near
    /// zero differ relatively a lot by rounding alone).
    fn max_rel_diff(a: &[[f64; 6]], b: &[[f64; 6]]) -> f64 {
        (0..6)
            .map(|i| {
                let scale = a.iter().map(|r| r[i].abs()).fold(0.0, f64::max);
                a.iter()
                    .zip(b)
                    .map(|(x, y)| (x[i] - y[i]).abs() / scale)
                    .fold(0.0, f64::max)
            })
            .fold(0.0, f64::max)
    }

    #[test]
    fn scalar_filters_equal_the_6x6_matrix_filter() {
        let mut t = thesis_table13();
        // Different parameters per channel, and every kind of override, so no channel is a copy of another.
        t.channels[1].tau_s = 7.0;
        t.channels[4].sigma_white *= 3.0;
        t.overrides.r[2] = Some(1e-3);
        t.overrides.tau_s[3] = Some(0.3);
        t.overrides.q[5] = Some(1e-11);
        let z = data(20_000, &t);
        for tuning in [Tuning::Consistent, Tuning::Thesis] {
            t.tuning = tuning;
            let fast = estimate(&z, 1000.0, &t).unwrap();
            let slow = matrix_filter(&z, 1000.0, &t);
            // Only rounding differs between the two: the matrix form does the same arithmetic through zeros.
            assert!(max_rel_diff(&fast.estimate, &slow.estimate) < 1e-9, "{tuning:?}");
            assert!(max_rel_diff(&fast.sigma, &slow.sigma) < 1e-9, "{tuning:?}");
        }
    }

    #[test]
    fn thesis_tuning_has_the_same_estimate_and_three_times_the_sigma() {
        let mut t = thesis_table13();
        let z = data(5_000, &t);
        let consistent = estimate(&z, 1000.0, &t).unwrap();
        t.tuning = Tuning::Thesis;
        let thesis = estimate(&z, 1000.0, &t).unwrap();
        assert!(max_rel_diff(&consistent.estimate, &thesis.estimate) < 1e-12);
        for (a, b) in consistent.sigma.iter().flatten().zip(thesis.sigma.iter().flatten()) {
            assert!((b / a - 3.0).abs() < 1e-12, "{b} / {a}");
        }
    }

    #[test]
    fn sigma_converges_to_the_riccati_steady_state() {
        // The scalar discrete algebraic Riccati equation for the a priori variance M,
        // M = φ² M R / (M + R) + Q, solved in closed form; the a posteriori P = M R / (M + R).
        let t = thesis_table13();
        let z = vec![[0.0; 6]; 200_000];
        let out = estimate(&z, 1000.0, &t).unwrap();
        for c in Channel::ALL {
            let ch = &t.channels[c.index()];
            let phi = (-1e-3 / ch.tau_s).exp();
            let q = ch.sigma_bias.powi(2) * (1.0 - phi * phi);
            let r = ch.sigma_white.powi(2);
            let b = r * (1.0 - phi * phi) - q;
            let m = (-b + (b * b + 4.0 * q * r).sqrt()) / 2.0;
            let p = m * r / (m + r);
            let got = out.sigma.last().unwrap()[c.index()];
            assert!((got / p.sqrt() - 1.0).abs() < 1e-6, "{c:?}: {got} vs {}", p.sqrt());
            // The filter does reduce the uncertainty below the prior σ.
            assert!(got < ch.sigma_bias, "{c:?}");
        }
    }

    #[test]
    fn constant_bias_is_the_bayesian_mean() {
        // A random constant (Q = 0, φ = 1) seen n times without noise: the posterior mean is
        // z · nP0 / (nP0 + R) and the posterior variance P0 R / (nP0 + R).
        let mut t = thesis_table13();
        t.overrides.q = [Some(0.0); 6];
        t.overrides.tau_s = [Some(1e15); 6];
        let n = 20_000;
        let z = vec![[0.004, -0.003, 0.002, 4e-4, -3e-4, 2e-4]; n];
        let out = estimate(&z, 1000.0, &t).unwrap();
        for (i, ch) in t.channels.iter().enumerate() {
            let (p0, r) = (ch.sigma_bias.powi(2), ch.sigma_white.powi(2));
            let nf = n as f64;
            let want = z[0][i] * nf * p0 / (nf * p0 + r);
            let got = out.estimate[n - 1][i];
            assert!((got / want - 1.0).abs() < 1e-9, "{i}: {got} vs {want}");
            let want_sigma = (p0 * r / (nf * p0 + r)).sqrt();
            assert!((out.sigma[n - 1][i] / want_sigma - 1.0).abs() < 1e-9, "{i}");
        }
    }

    #[test]
    fn csv_has_the_header_and_one_row_per_sample() {
        let out = KalmanEstimate {
            estimate: vec![[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]; 2],
            sigma: vec![[0.5; 6]; 2],
        };
        let mut buf = Vec::new();
        out.write_csv(&mut buf, 100.0, 10).unwrap();
        let text = String::from_utf8(buf).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(
            lines[0],
            "t_s,gx_bias_dps,gy_bias_dps,gz_bias_dps,ax_bias_g,ay_bias_g,az_bias_g,\
             gx_sigma_dps,gy_sigma_dps,gz_sigma_dps,ax_sigma_g,ay_sigma_g,az_sigma_g"
        );
        assert_eq!(lines[1], "0.1,1,2,3,4,5,6,0.5,0.5,0.5,0.5,0.5,0.5");
        assert!(lines[2].starts_with("0.11,"));
        assert_eq!(lines.len(), 3);
    }

    #[test]
    fn truth_statistics_follow_their_definitions() {
        let out = KalmanEstimate {
            estimate: vec![[1.0; 6], [2.0; 6], [0.0; 6]],
            sigma: vec![[1.0; 6], [1.0; 6], [0.5; 6]],
        };
        let truth = vec![[0.0; 6], [0.0; 6], [2.0; 6]];
        let s = out.against_truth(&truth, 1).unwrap();
        // Errors 2 (σ 1) and −2 (σ 0.5): normalised 2 and −4; only the first is within 3σ.
        assert_eq!(s[3].samples, 2);
        assert!((s[3].rms_error - 2.0).abs() < 1e-12);
        assert!((s[3].rms_normalised - 10f64.sqrt()).abs() < 1e-12);
        assert_eq!(s[3].within_3sigma, 0.5);
        assert_eq!(s[3].mean_sigma, 0.75);
        assert!(out.against_truth(&truth[..2], 0).is_err());
        assert!(out.against_truth(&truth, 3).is_err());
    }

    #[test]
    fn bad_input_is_named() {
        let t = thesis_table13();
        let msg = |r: Result<KalmanEstimate>| r.unwrap_err().to_string();
        let mut z = vec![[0.0; 6]; 10];
        z[7][4] = f64::NAN;
        let e = msg(estimate(&z, 1000.0, &t));
        assert!(
            e.contains("channel ay") && e.contains("sample 7") && e.contains("NaN"),
            "{e}"
        );
        z[7][4] = 0.0;
        z[3][0] = f64::INFINITY;
        let e = msg(estimate(&z, 1000.0, &t));
        assert!(
            e.contains("channel gx") && e.contains("sample 3") && e.contains("inf"),
            "{e}"
        );
        assert!(msg(estimate(&[], 1000.0, &t)).contains("no samples"));
        let ok = vec![[0.0; 6]; 10];
        assert!(msg(estimate(&ok, 0.0, &t)).contains("rate_hz"));
        type Spoil = fn(&mut KalmanTuning);
        let cases: [(Spoil, &str); 6] = [
            (|t| t.channels[2].tau_s = 0.0, "channel gz: tau_s is 0"),
            (|t| t.channels[1].sigma_bias = -1.0, "channel gy: sigma_bias is -1"),
            (|t| t.channels[5].sigma_white = 0.0, "channel az: sigma_white is 0"),
            (|t| t.overrides.tau_s[3] = Some(f64::NAN), "channel ax: tau_s is NaN"),
            (|t| t.overrides.r[0] = Some(0.0), "channel gx: the R override is 0"),
            (
                |t| t.overrides.q[4] = Some(-1e-9),
                "channel ay: the Q override is -0.000000001",
            ),
        ];
        for (spoil, want) in cases {
            let mut bad = t;
            spoil(&mut bad);
            let e = msg(estimate(&ok, 1000.0, &bad));
            assert!(e.contains(want), "{e}");
        }
        // An R override stands in for a zero white noise.
        let mut t2 = t;
        t2.channels[5].sigma_white = 0.0;
        t2.overrides.r[5] = Some(1e-4);
        assert!(estimate(&ok, 1000.0, &t2).is_ok());
    }
}
