//! The noise model of a run, estimated from the run itself, for a fit that was given none.
//!
//! Without a noise model the step means used to be taken as white, with the residuals' variance. They are
//! not: the bias wanders (Gauss-Markov) from step to step, so the residuals' scatter understates what the
//! correlated part does to the parameters, and σ came out about 1.5× too small. Every run holds what is
//! needed to do better, per sensor channel:
//!
//! - **White part**, from inside the dwells: the pooled variance of the static dwells' samples about their
//!   own means is `density²·rate + σ²·g(τ)`, where `g` is the share of the Gauss-Markov variance a dwell of
//!   its length sees inside it ([`ChannelNoise::in_block_variance`] with unit σ). Given (σ, τ) this fixes
//!   the density, so the thousands of samples per dwell pin it down.
//! - **Slow part**, from between the steps: the step means `y = A x + e` of the fit's own row, with
//!   `Cov e = C(density, σ, τ)` the closed-form covariance of block means that GLS uses. (σ, τ) maximise the
//!   restricted (REML) likelihood `−½ (log|C| + log|AᵀC⁻¹A| + rᵀC⁻¹r)`, which counts the degrees of freedom
//!   the fitted parameters take, unlike the plain likelihood. The search is a grid: τ log-spaced from a few
//!   samples to the run's length (beyond that a Gauss-Markov bias cannot be told from the constant bias
//!   the fit estimates), σ² log-spaced around the residuals' scale, and σ = 0 (white only).
//!
//! **The model's own uncertainty.** A model estimated from one run is not known exactly. Its 68 % region is
//! the grid's models whose twice log-likelihood is within 2.30 of the maximum (χ² with two degrees of
//! freedom). For every parameter of the row, its GLS σ under each model of the region is averaged, weighted
//! by the model's likelihood, and the fit's σ under the best model is widened by that average over the best
//! model's own σ (never narrowed). So a wide region (short dwells, few steps, a τ the data do not fix)
//! widens the σ instead of leaving them at the best model's. A wider region (3σ), or averaging σ² instead
//! of σ, over-weights the tail of large Gauss-Markov σ at long τ that the data cannot exclude (a slow
//! wander looks like the constant bias the fit estimates): in the Monte Carlo (`ratectl bench accuracy
//! --noise-model run`) either made the gyro bias σ 1.3–1.4× too large for a 15 s bias. The estimate itself
//! is the GLS under the best model.
//!
//! **Where it falls short.** A Gauss-Markov bias whose τ is a large fraction of the run (100 s in a
//! 323 s thesis run) shows only a few independent values in the step means; its σ, and with it the bias's σ,
//! is then often underestimated (the figures are in the manual, *The fit*, "The noise model from the run").

use crate::estimate::uncertainty::ChannelNoise;
use nalgebra::{DMatrix, DVector};
use serde::Serialize;

/// One channel's estimate.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ChannelEstimate {
    /// "gx" … "az".
    pub channel: &'static str,
    /// The best model.
    pub noise: ChannelNoise,
    /// 1σ of the white density, from the χ² of the pooled in-dwell variance.
    pub white_density_sigma: f64,
    /// The 68 % region's range of the Gauss-Markov σ (0 when a white-only model is in the region).
    pub gm_sigma_range: [f64; 2],
    /// The 68 % region's range of τ among its models with a Gauss-Markov part, s; `None` when the region
    /// holds no such model.
    pub gm_tau_range_s: Option<[f64; 2]>,
    /// Whether the data determine τ: the region's τ range stays inside the searched one.
    pub tau_determined: bool,
    /// Degrees of freedom behind each part: samples inside the static dwells, and step means left after
    /// the fit's parameters.
    pub within_dof: u64,
    pub between_dof: usize,
    /// What the data could not tell, in words (empty when all was determined).
    pub notes: Vec<String>,
    /// Per parameter of the fit's row (in its design's column order), what its σ under the best model is
    /// multiplied by: the square root of its variance averaged over the models the data allow, over its
    /// variance under the best model (at least 1).
    #[serde(skip)]
    pub sigma_factor: Vec<f64>,
}

/// One static dwell, for the white part: its samples and the variance of its samples about their mean.
#[derive(Debug, Clone, Copy)]
pub struct Dwell {
    pub samples: u64,
    pub variance: f64,
}

/// The between-step problem of one channel: the fit's design and data, the blocks of its steps, and the
/// covariance that does not depend on the noise model (turning parts, the fixture).
pub struct Between<'a> {
    pub a: &'a DMatrix<f64>,
    pub y: &'a DVector<f64>,
    pub blocks: &'a [(u64, u64)],
    pub base: &'a DMatrix<f64>,
}

/// Twice the log-likelihood drop that bounds the 68 % region of two parameters.
const REGION_2DL: f64 = 2.30;
/// Models further than this (twice the log-likelihood) from the best carry no weight: the 68 % region.
const WEIGHT_2DL: f64 = REGION_2DL;
const TAU_POINTS: usize = 22;
const SIGMA_POINTS: usize = 28;

/// Estimates one channel's noise. `Err` says why the run cannot give it.
pub fn estimate_channel(
    channel: &'static str,
    rate_hz: f64,
    dwells: &[Dwell],
    between: &Between,
) -> std::result::Result<ChannelEstimate, String> {
    let within_dof: u64 = dwells.iter().map(|d| d.samples.saturating_sub(1)).sum();
    if within_dof < 2 {
        return Err(format!(
            "{channel}: the static dwells hold {within_dof} degrees of freedom: the white noise cannot be estimated"
        ));
    }
    let pooled = dwells
        .iter()
        .map(|d| d.samples.saturating_sub(1) as f64 * d.variance)
        .sum::<f64>()
        / within_dof as f64;
    if !(pooled.is_finite() && pooled > 0.0) {
        return Err(format!(
            "{channel}: the static dwells' samples do not vary (variance {pooled}): a quantised or constant \
             stream gives no noise to estimate"
        ));
    }
    let (m, p) = between.a.shape();
    let between_dof = m.saturating_sub(p);
    let white_only_density = (pooled / rate_hz).sqrt();
    // The white density's relative σ is half the pooled variance's, √(2/dof).
    let white_rel_sigma = 0.5 * (2.0 / within_dof as f64).sqrt();

    // The share g(τ) of a Gauss-Markov variance seen inside the dwells, pooled as the variance is.
    let inside = |tau: f64| -> f64 {
        let unit = ChannelNoise {
            white_density: 0.0,
            gm_sigma: 1.0,
            gm_tau_s: tau,
        };
        dwells
            .iter()
            .map(|d| d.samples.saturating_sub(1) as f64 * unit.in_block_variance(rate_hz, d.samples))
            .sum::<f64>()
            / within_dof as f64
    };
    let white_block: Vec<f64> = between
        .blocks
        .iter()
        .map(|b| rate_hz / (b.1 - b.0).max(1) as f64)
        .collect();
    // REML log-likelihood ×2 of the step means under C = base + w²·rate/n (diagonal) + σ²·G.
    let reml = |w2_rate: f64, s2: f64, g: Option<&DMatrix<f64>>| -> Option<(f64, DVector<f64>)> {
        let mut c = between.base.clone();
        for (i, wb) in white_block.iter().enumerate() {
            c[(i, i)] += w2_rate / rate_hz * wb;
        }
        if let Some(g) = g {
            c += g * s2;
        }
        let l = c.cholesky()?;
        let log_det_c: f64 = 2.0 * l.l_dirty().diagonal().iter().map(|v| v.ln()).sum::<f64>();
        let aw = l.l().solve_lower_triangular(between.a)?;
        let yw = l.l().solve_lower_triangular(between.y)?;
        let info = aw.transpose() * &aw;
        let info_l = info.clone().cholesky()?;
        let log_det_info: f64 = 2.0 * info_l.l_dirty().diagonal().iter().map(|v| v.ln()).sum::<f64>();
        let x = info_l.solve(&(aw.transpose() * &yw));
        let r = &yw - &aw * x;
        let v = -(log_det_c + log_det_info + r.norm_squared());
        let var = info_l.inverse().diagonal();
        (v.is_finite() && var.iter().all(|d| d.is_finite() && *d > 0.0)).then_some((v, var))
    };

    // The scale of σ²: the residuals' variance of an unweighted fit of the step means.
    let ols_resid = {
        let ata = between.a.transpose() * between.a;
        let x = ata.cholesky().map(|c| c.solve(&(between.a.transpose() * between.y)));
        match x {
            Some(x) => (between.y - between.a * x).norm_squared() / between_dof.max(1) as f64,
            None => return Err(format!("{channel}: the fit's design does not determine its parameters")),
        }
    };
    let scale = ols_resid.max(pooled / rate_hz * 1e-3).max(f64::MIN_POSITIVE);
    let run_s = between.blocks.iter().map(|b| b.1).max().unwrap_or(0) as f64 / rate_hz;
    let min_dwell_s = dwells.iter().map(|d| d.samples).min().unwrap_or(1) as f64 / rate_hz;
    let tau_lo = (5.0 / rate_hz).max(min_dwell_s * 0.02);
    let tau_hi = run_s.max(tau_lo * 10.0);
    let taus: Vec<f64> = (0..TAU_POINTS)
        .map(|k| tau_lo * (tau_hi / tau_lo).powf(k as f64 / (TAU_POINTS - 1) as f64))
        .collect();
    let (s2_lo, s2_hi) = (scale * 1e-4, scale * 1e3);
    let s2s: Vec<f64> = (0..SIGMA_POINTS)
        .map(|k| s2_lo * (s2_hi / s2_lo).powf(k as f64 / (SIGMA_POINTS - 1) as f64))
        .collect();

    // Every model evaluated: (white density, σ, τ), 2·log L, and the GLS variances of the row's parameters.
    let mut models: Vec<(ChannelNoise, f64)> = Vec::new();
    let mut variances: Vec<DVector<f64>> = Vec::new();
    if let Some((v, var)) = reml(pooled, 0.0, None) {
        variances.push(var);
        models.push((
            ChannelNoise {
                white_density: white_only_density,
                gm_sigma: 0.0,
                gm_tau_s: 0.0,
            },
            v,
        ));
    }
    for &tau in &taus {
        let g_in = inside(tau);
        let unit = ChannelNoise {
            white_density: 0.0,
            gm_sigma: 1.0,
            gm_tau_s: tau,
        };
        let n = between.blocks.len();
        let g = DMatrix::from_fn(n, n, |i, j| {
            unit.block_cov(rate_hz, between.blocks[i], between.blocks[j])
        });
        for &s2 in &s2s {
            // The white part takes what the Gauss-Markov part leaves of the in-dwell variance; at least a
            // thousandth of it, so that C stays positive definite.
            let w2_rate = pooled - s2 * g_in;
            if w2_rate < pooled * 1e-3 {
                break;
            }
            if let Some((v, var)) = reml(w2_rate, s2, Some(&g)) {
                variances.push(var);
                models.push((
                    ChannelNoise {
                        white_density: (w2_rate / rate_hz).sqrt(),
                        gm_sigma: s2.sqrt(),
                        gm_tau_s: tau,
                    },
                    v,
                ));
            }
        }
    }
    let Some(&(best, best_v)) = models.iter().max_by(|a, b| a.1.total_cmp(&b.1)) else {
        return Err(format!(
            "{channel}: no noise model makes the step means' covariance positive definite"
        ));
    };
    let region: Vec<ChannelNoise> = models
        .iter()
        .filter(|(_, v)| best_v - v <= REGION_2DL)
        .map(|(c, _)| *c)
        .collect();
    let gm: Vec<&ChannelNoise> = region.iter().filter(|c| c.gm_sigma > 0.0).collect();
    let white_in_region = gm.len() < region.len();
    let gm_sigma_range = [
        if white_in_region {
            0.0
        } else {
            gm.iter().map(|c| c.gm_sigma).fold(f64::INFINITY, f64::min)
        },
        gm.iter().map(|c| c.gm_sigma).fold(0.0, f64::max),
    ];
    let gm_tau_range_s = (!gm.is_empty()).then(|| {
        [
            gm.iter().map(|c| c.gm_tau_s).fold(f64::INFINITY, f64::min),
            gm.iter().map(|c| c.gm_tau_s).fold(0.0, f64::max),
        ]
    });
    let edge = |t: f64| t <= taus[0] * 1.0001 || t >= taus[TAU_POINTS - 1] * 0.9999;
    let tau_determined = !white_in_region && gm_tau_range_s.is_some_and(|[lo, hi]| !edge(lo) && !edge(hi));
    let mut notes = Vec::new();
    if between_dof < 3 {
        notes.push(format!(
            "{channel}: {between_dof} step means left after the fit's parameters: the slow part is barely \
             constrained"
        ));
    }
    if best.gm_sigma > 0.0 && !tau_determined {
        let [lo, hi] = gm_tau_range_s.unwrap_or([tau_lo, tau_hi]);
        notes.push(format!(
            "{channel}: the data do not determine the Gauss-Markov time constant (τ anywhere in {lo:.3}–{hi:.0} s \
             fits{}): the parameters' σ average over that range",
            if white_in_region {
                ", and so does white noise alone"
            } else {
                ""
            }
        ));
    }
    if (best.gm_sigma - s2s[SIGMA_POINTS - 1].sqrt()).abs() <= 1e-12 * best.gm_sigma {
        notes.push(format!(
            "{channel}: the Gauss-Markov σ is at the top of the searched range ({:.3e}): the step means scatter \
             far beyond their noise; look for unmodelled errors",
            best.gm_sigma
        ));
    }
    // The parameters' σ averaged over the models of the 68 % region, weighted by their likelihood, against
    // the best model's: the factor each parameter's σ takes.
    let best_at = models.iter().position(|m| m.1 == best_v).unwrap_or(0);
    let mut total = 0.0;
    let mut averaged = DVector::zeros(p);
    for ((_, v), var) in models.iter().zip(&variances) {
        if best_v - v <= WEIGHT_2DL {
            let w = (0.5 * (v - best_v)).exp();
            total += w;
            averaged += var.map(f64::sqrt) * w;
        }
    }
    let sigma_factor: Vec<f64> = averaged
        .iter()
        .zip(variances[best_at].iter())
        .map(|(a, b)| (a / total / b.sqrt()).max(1.0))
        .collect();
    Ok(ChannelEstimate {
        channel,
        noise: best,
        white_density_sigma: best.white_density * white_rel_sigma,
        gm_sigma_range,
        gm_tau_range_s,
        tau_determined,
        within_dof,
        between_dof,
        notes,
        sigma_factor,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::StandardNormal;

    /// A channel sampled at `rate` over dwells of `dwell` samples with `gap` samples between them: white
    /// noise plus a first-order Gauss-Markov process, generated sample by sample (not from the closed form
    /// the estimator uses). Returns the dwells' statistics, the step means and their blocks.
    fn sample(
        truth: &ChannelNoise,
        rate: f64,
        steps: usize,
        dwell: u64,
        gap: u64,
        seed: u64,
    ) -> (Vec<Dwell>, Vec<f64>, Vec<(u64, u64)>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let phi = if truth.gm_tau_s > 0.0 {
            (-1.0 / (truth.gm_tau_s * rate)).exp()
        } else {
            0.0
        };
        let drive = truth.gm_sigma * (1.0 - phi * phi).sqrt();
        let white = truth.white_density * rate.sqrt();
        let mut x = truth.gm_sigma * rng.sample::<f64, _>(StandardNormal);
        let mut t = 0u64;
        let (mut dwells, mut means, mut blocks) = (Vec::new(), Vec::new(), Vec::new());
        for _ in 0..steps {
            for _ in 0..gap {
                x = phi * x + drive * rng.sample::<f64, _>(StandardNormal);
                t += 1;
            }
            let (mut s, mut s2) = (0.0, 0.0);
            for _ in 0..dwell {
                x = phi * x + drive * rng.sample::<f64, _>(StandardNormal);
                let v = x + white * rng.sample::<f64, _>(StandardNormal);
                s += v;
                s2 += v * v;
            }
            let n = dwell as f64;
            let mean = s / n;
            dwells.push(Dwell {
                samples: dwell,
                variance: (s2 - n * mean * mean) / (n - 1.0),
            });
            means.push(mean);
            blocks.push((t, t + dwell));
            t += dwell;
        }
        (dwells, means, blocks)
    }

    fn run(truth: &ChannelNoise, dwell: u64, seed: u64) -> ChannelEstimate {
        let steps = 60;
        let (dwells, means, blocks) = sample(truth, 100.0, steps, dwell, 200, seed);
        // A bias-only design: the estimator must count the parameter's degree of freedom.
        let a = DMatrix::from_element(steps, 1, 1.0);
        let y = DVector::from_vec(means);
        let base = DMatrix::zeros(steps, steps);
        let between = Between {
            a: &a,
            y: &y,
            blocks: &blocks,
            base: &base,
        };
        estimate_channel("gx", 100.0, &dwells, &between).unwrap()
    }

    #[test]
    fn the_white_density_and_the_gauss_markov_part_are_recovered_from_the_run() {
        let truth = ChannelNoise {
            white_density: 0.01,
            gm_sigma: 0.02,
            gm_tau_s: 5.0,
        };
        let e = run(&truth, 300, 3);
        let w = e.noise.white_density;
        assert!(
            (w - truth.white_density).abs() < 4.0 * e.white_density_sigma.max(1e-4),
            "{e:?}"
        );
        assert!(
            e.gm_sigma_range[0] <= truth.gm_sigma * 1.25 && e.gm_sigma_range[1] >= truth.gm_sigma * 0.8,
            "σ range {:?} misses the truth {}",
            e.gm_sigma_range,
            truth.gm_sigma
        );
        let [lo, hi] = e.gm_tau_range_s.expect("a Gauss-Markov part");
        assert!(
            lo <= truth.gm_tau_s * 1.5 && hi >= truth.gm_tau_s / 1.5,
            "τ range {lo}–{hi}"
        );
        assert!(e.between_dof == 59 && e.within_dof == 60 * 299);
    }

    #[test]
    fn white_noise_alone_keeps_a_white_only_model_in_the_region() {
        let truth = ChannelNoise {
            white_density: 0.01,
            gm_sigma: 0.0,
            gm_tau_s: 0.0,
        };
        let e = run(&truth, 300, 5);
        assert_eq!(e.gm_sigma_range[0], 0.0, "{e:?}");
        assert!(!e.tau_determined);
        // What the region may not do is blow the bias's σ up: the data show a white stream, and a slow
        // wander they cannot exclude widens it by little.
        assert!(e.sigma_factor[0] < 1.5, "{e:?}");
    }

    #[test]
    fn ten_sample_dwells_say_what_is_not_determined_and_never_give_zero() {
        let truth = ChannelNoise {
            white_density: 0.01,
            gm_sigma: 0.02,
            gm_tau_s: 5.0,
        };
        let e = run(&truth, 10, 7);
        assert!(e.noise.white_density > 0.0 && e.noise.white_density.is_finite());
        assert!(e.sigma_factor.iter().all(|f| f.is_finite() && *f >= 1.0), "{e:?}");
    }

    #[test]
    fn a_constant_stream_is_refused_naming_the_channel() {
        let a = DMatrix::from_element(3, 1, 1.0);
        let y = DVector::from_vec(vec![1.0, 1.0, 1.0]);
        let base = DMatrix::zeros(3, 3);
        let blocks = [(0, 10), (20, 30), (40, 50)];
        let dwells = [Dwell {
            samples: 10,
            variance: 0.0,
        }; 3];
        let between = Between {
            a: &a,
            y: &y,
            blocks: &blocks,
            base: &base,
        };
        let e = estimate_channel("az", 100.0, &dwells, &between).unwrap_err();
        assert!(e.contains("az") && e.contains("do not vary"), "{e}");
    }
}
