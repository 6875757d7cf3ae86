//! The noise model behind every uncertainty the fit and the planner report, and the least-squares solver
//! that uses it.
//!
//! Each sensor channel is white noise plus a first-order Gauss-Markov bias (thesis chapter 4.2, Table 7):
//!
//! ```text
//! y_t = x_t + n_t,   x_t = φ·x_{t−1} + w_t,   φ = e^{−1/(τ·rate)},   Var x = σ²,   Var n = density²·rate
//! ```
//!
//! A step contributes the mean of its dwell's samples, so the fit needs the covariance of the means of two
//! sample blocks, which has a closed form ([`ChannelNoise::block_cov`]). With it, generalised least squares
//! over the step means is the best linear unbiased estimate, and its covariance `(AᵀC⁻¹A)⁻¹` is what the
//! planner predicts before anything moves and what the Monte Carlo measures.

use crate::{Error, Result};
use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

/// The stochastic errors of one channel, in the channel's unit (deg/s or g).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChannelNoise {
    /// White noise density, unit/√Hz.
    pub white_density: f64,
    /// Standard deviation of the Gauss-Markov bias, unit.
    pub gm_sigma: f64,
    /// Its correlation time, s.
    pub gm_tau_s: f64,
}

impl ChannelNoise {
    /// Covariance of the means of the samples `[a.0, a.1)` and `[b.0, b.1)` at `rate_hz`. The blocks are the
    /// same block or do not overlap (dwells never do).
    pub fn block_cov(&self, rate_hz: f64, a: (u64, u64), b: (u64, u64)) -> f64 {
        let (a, b) = if a.0 <= b.0 { (a, b) } else { (b, a) };
        let (na, nb) = ((a.1 - a.0) as f64, (b.1 - b.0) as f64);
        if na == 0.0 || nb == 0.0 {
            return 0.0;
        }
        let same = a == b;
        let white = if same {
            self.white_density.powi(2) * rate_hz / na
        } else {
            0.0
        };
        if self.gm_sigma <= 0.0 || self.gm_tau_s <= 0.0 {
            return white;
        }
        // φ = e^{−α}; 1 − φ^N written with expm1 so that τ·rate of 10⁵ keeps its digits.
        let alpha = 1.0 / (self.gm_tau_s * rate_hz);
        let one_minus = |n: f64| -(-alpha * n).exp_m1();
        let phi = (-alpha).exp();
        let q = one_minus(1.0);
        let gm = if same {
            // Σ_{t,s} φ^|t−s| over one block of N.
            let n = na;
            n * (1.0 + phi) / q - 2.0 * phi * one_minus(n) / (q * q)
        } else {
            debug_assert!(a.1 <= b.0, "blocks overlap");
            let gap = (b.0 - a.1) as f64 + 1.0;
            (one_minus(na) / q) * (-alpha * gap).exp() * (one_minus(nb) / q)
        };
        white + self.gm_sigma.powi(2) * gm / (na * nb)
    }

    /// Expected variance of the samples of one block of `n` about their own mean.
    pub fn in_block_variance(&self, rate_hz: f64, n: u64) -> f64 {
        let total = self.white_density.powi(2) * rate_hz + self.gm_sigma.powi(2);
        let nf = n as f64;
        (total - self.block_cov(rate_hz, (0, n), (0, n))) * nf / (nf - 1.0).max(1.0)
    }
}

/// The noise of all six channels, and where it came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NoiseModel {
    pub sample_rate_hz: f64,
    pub gyro_dps: [ChannelNoise; 3],
    pub accel_g: [ChannelNoise; 3],
    /// Said in reports: e.g. "imu-profile", "noise analysis noise.json".
    pub source: String,
}

impl NoiseModel {
    pub fn validate(&self) -> Result<()> {
        let ok = |c: &ChannelNoise| {
            [c.white_density, c.gm_sigma, c.gm_tau_s]
                .iter()
                .all(|v| v.is_finite() && *v >= 0.0)
                && (c.white_density > 0.0 || c.gm_sigma > 0.0)
        };
        if !(self.sample_rate_hz.is_finite() && self.sample_rate_hz > 0.0) {
            return Err(Error::Fit(format!(
                "noise model ({}): sample rate {} Hz is not positive",
                self.source, self.sample_rate_hz
            )));
        }
        for (name, c) in ["gx", "gy", "gz"]
            .iter()
            .zip(&self.gyro_dps)
            .chain(["ax", "ay", "az"].iter().zip(&self.accel_g))
        {
            if !ok(c) {
                return Err(Error::Fit(format!(
                    "noise model ({}): channel {name} needs finite, non-negative values and some noise, got {c:?}",
                    self.source
                )));
            }
        }
        Ok(())
    }

    /// Covariance matrix of the step means of one channel, blocks given as sample ranges.
    pub fn covariance(&self, channel: &ChannelNoise, blocks: &[(u64, u64)]) -> DMatrix<f64> {
        let n = blocks.len();
        let mut c = DMatrix::zeros(n, n);
        for i in 0..n {
            for j in i..n {
                let v = channel.block_cov(self.sample_rate_hz, blocks[i], blocks[j]);
                c[(i, j)] = v;
                c[(j, i)] = v;
            }
        }
        c
    }
}

/// A linear estimate `x = M y` assessed under the noise covariance `C`.
#[derive(Debug, Clone)]
pub struct Solution {
    pub x: DVector<f64>,
    /// `M C Mᵀ`.
    pub cov: DMatrix<f64>,
    /// The residuals `y − A x`.
    pub residuals: DVector<f64>,
    /// The residuals' χ² under C, `rᵀ C⁻¹ r`.
    pub chi2: f64,
    /// Standardised residuals: each residual over its own standard deviation, from `(I − AM) C (I − AM)ᵀ`.
    pub z: DVector<f64>,
}

/// Names of the unknowns a null space involves, for the rank-deficiency message.
fn unobservable(v_t: &DMatrix<f64>, null: &[usize], names: &[String]) -> String {
    let mut out: Vec<String> = Vec::new();
    for &k in null {
        for (j, name) in names.iter().enumerate() {
            if v_t[(k, j)].abs() > 0.1 && !out.contains(name) {
                out.push(name.clone());
            }
        }
    }
    out.join(", ")
}

/// The least-squares map `M` with `x = M y` for `y = A x + e`: weighted by `C⁻¹` (GLS, the best linear
/// unbiased estimate under C) or unweighted with `c = None` (OLS). Errors name the unknowns the design cannot
/// tell apart.
pub fn estimator(a: &DMatrix<f64>, c: Option<&DMatrix<f64>>, names: &[String]) -> Result<DMatrix<f64>> {
    let (n, p) = a.shape();
    if n < p {
        return Err(Error::Fit(format!(
            "{n} observations for {p} unknowns ({}): the procedure does not determine them",
            names.join(", ")
        )));
    }
    // Whitening by the Cholesky factor of C turns GLS into OLS.
    let l = match c {
        Some(c) => Some(
            c.clone()
                .cholesky()
                .ok_or_else(|| Error::Fit("the step-mean covariance is not positive definite".into()))?
                .l(),
        ),
        None => None,
    };
    let whiten = |m: &DMatrix<f64>| match &l {
        Some(l) => l
            .solve_lower_triangular(m)
            .unwrap_or_else(|| DMatrix::from_element(m.nrows(), m.ncols(), f64::NAN)),
        None => m.clone(),
    };
    let svd = whiten(a).svd(true, true);
    let s = &svd.singular_values;
    let s_max = s.max();
    let v_t = svd.v_t.as_ref().expect("computed");
    let null: Vec<usize> = (0..p).filter(|&k| s[k].is_nan() || s[k] <= s_max * 1e-9).collect();
    if !null.is_empty() {
        return Err(Error::Fit(format!(
            "the design matrix is rank deficient: the steps cannot tell apart {} (add steps that excite them)",
            unobservable(v_t, &null, names)
        )));
    }
    let u = svd.u.as_ref().expect("computed");
    let s_inv = DMatrix::from_diagonal(&s.map(|v| 1.0 / v));
    let m_whitened = v_t.transpose() * s_inv * u.transpose();
    Ok(match &l {
        // M = M_w L⁻¹, i.e. (L⁻ᵀ M_wᵀ)ᵀ.
        Some(l) => l
            .transpose()
            .solve_upper_triangular(&m_whitened.transpose())
            .map(|m| m.transpose())
            .unwrap_or_else(|| DMatrix::from_element(p, n, f64::NAN)),
        None => m_whitened,
    })
}

/// Applies the map `m` to the data `y` and assesses it under `C`.
pub fn assess(a: &DMatrix<f64>, m: &DMatrix<f64>, c: &DMatrix<f64>, y: &DVector<f64>) -> Solution {
    let n = a.nrows();
    let x = m * y;
    let cov = m * c * m.transpose();
    let residuals = y - a * &x;
    let chi2 = c
        .clone()
        .cholesky()
        .map(|ch| {
            ch.l()
                .solve_lower_triangular(&residuals)
                .map(|r| r.norm_squared())
                .unwrap_or(f64::NAN)
        })
        .unwrap_or(f64::NAN);
    let h = DMatrix::identity(n, n) - a * m;
    let cov_r = &h * c * h.transpose();
    let z = DVector::from_fn(n, |i, _| {
        let v = cov_r[(i, i)];
        if v > 0.0 {
            residuals[i] / v.sqrt()
        } else {
            0.0
        }
    });
    Solution {
        x,
        cov,
        residuals,
        chi2,
        z,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The definition, summed sample by sample.
    fn brute(c: &ChannelNoise, rate: f64, a: (u64, u64), b: (u64, u64)) -> f64 {
        let phi = (-1.0 / (c.gm_tau_s * rate)).exp();
        let mut s = 0.0;
        for t in a.0..a.1 {
            for u in b.0..b.1 {
                let d = (t as i64 - u as i64).unsigned_abs() as i32;
                s += c.gm_sigma.powi(2) * phi.powi(d);
                if t == u {
                    s += c.white_density.powi(2) * rate;
                }
            }
        }
        s / ((a.1 - a.0) * (b.1 - b.0)) as f64
    }

    #[test]
    fn block_covariance_matches_the_definition() {
        let c = ChannelNoise {
            white_density: 0.0015,
            gm_sigma: 0.005,
            gm_tau_s: 0.15,
        };
        for (a, b) in [
            ((0, 300), (0, 300)),
            ((0, 300), (450, 700)),
            ((10, 11), (11, 40)),
            ((500, 800), (0, 200)),
        ] {
            let got = c.block_cov(1000.0, a, b);
            let want = brute(&c, 1000.0, a, b);
            assert!(
                (got - want).abs() <= 1e-12 * want.abs().max(1e-12),
                "{a:?} {b:?}: {got} vs {want}"
            );
        }
        // Long correlation times keep their digits.
        let slow = ChannelNoise { gm_tau_s: 1e5, ..c };
        let got = slow.block_cov(1000.0, (0, 3000), (0, 3000));
        let want = brute(&slow, 1000.0, (0, 3000), (0, 3000));
        assert!((got - want).abs() < 1e-9 * want, "{got} vs {want}");
    }

    #[test]
    fn in_block_variance_is_white_plus_the_drift_inside() {
        let c = ChannelNoise {
            white_density: 0.001,
            gm_sigma: 0.0,
            gm_tau_s: 1.0,
        };
        assert!((c.in_block_variance(1000.0, 1000) - 1e-3).abs() < 1e-12);
    }

    #[test]
    fn gls_covariance_is_the_inverse_information_and_ols_the_sandwich() {
        let a = DMatrix::from_row_slice(4, 2, &[1.0, 0.0, 1.0, 1.0, 1.0, 2.0, 1.0, 3.0]);
        let c = DMatrix::from_row_slice(
            4,
            4,
            &[
                2.0, 0.5, 0.0, 0.0, 0.5, 1.0, 0.2, 0.0, 0.0, 0.2, 1.5, 0.1, 0.0, 0.0, 0.1, 1.0,
            ],
        );
        let y = DVector::from_vec(vec![1.0, 2.0, 2.5, 4.0]);
        let names = ["a".to_string(), "b".to_string()];
        let g = assess(&a, &estimator(&a, Some(&c), &names).unwrap(), &c, &y);
        let ci = c.clone().try_inverse().unwrap();
        let info = a.transpose() * &ci * &a;
        let cov = info.clone().try_inverse().unwrap();
        let x = &cov * a.transpose() * &ci * &y;
        assert!((&g.x - &x).norm() < 1e-12 && (&g.cov - &cov).norm() < 1e-12);
        let o = assess(&a, &estimator(&a, None, &names).unwrap(), &c, &y);
        let l = (a.transpose() * &a).try_inverse().unwrap() * a.transpose();
        assert!((&o.x - &l * &y).norm() < 1e-12);
        assert!((&o.cov - &l * &c * l.transpose()).norm() < 1e-12);
        let r = &y - &a * &x;
        assert!((g.chi2 - (r.transpose() * &ci * &r)[(0, 0)]).abs() < 1e-12);
    }

    #[test]
    fn rank_deficiency_names_the_unknowns() {
        let a = DMatrix::from_row_slice(3, 3, &[1.0, 2.0, 0.0, 1.0, 2.0, 1.0, 1.0, 2.0, 3.0]);
        let names: Vec<String> = ["bias", "scale", "other"].iter().map(|s| s.to_string()).collect();
        let e = estimator(&a, None, &names).unwrap_err().to_string();
        assert!(e.contains("bias") && e.contains("scale") && !e.contains("other"), "{e}");
    }
}
