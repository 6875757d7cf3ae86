//! Noise parameters from an overlapping Allan deviation curve, by a weighted fit of the standard terms of
//! IEEE Std 952 Annex C rather than by reading single points off the curve.
//!
//! The Allan variance is modelled as σ²(τ) = Σ c_k f_k(τ) with
//!
//! | term | f_k(τ) | c_k |
//! |---|---|---|
//! | quantisation Q | 3/τ² | Q² |
//! | random walk N (ARW, VRW) | 1/τ | N² |
//! | bias instability B (flicker floor) | 2 ln 2/π | B² (so the ADEV floor is 0.664·B) |
//! | rate random walk K | τ/3 | K² |
//! | rate ramp R | τ²/2 | R² |
//! | first-order Gauss–Markov (σ, T) | [`gauss_markov_avar`]`(τ, T)` | σ² |
//!
//! For a fixed T the model is linear in the non-negative c_k, so each candidate set of terms is a
//! non-negative least-squares problem; T is found on a log grid and refined by golden section on the
//! profile χ²(T). The weights are var(σ̂²) ≈ 2σ⁴/edf, re-weighted with the model's σ² (the data's own σ̂²
//! would bias the fit low), and the octave points of an overlapping ADEV are correlated, so the fit is a
//! generalised least squares with the correlation the estimator has for white frequency noise
//! (`point_correlation`). A term is kept only if it lowers the Bayesian information criterion
//! BIC = χ² + p ln n over all subsets of terms, and is then also significant by the honest covariance
//! below (Wald z² = c²/var(c) above ln n per parameter; weaker terms are dropped one at a time), because
//! the fit's approximate weights alone let BIC admit spurious terms in about a third of pure white-noise runs.
//!
//! Flicker (B) and a Gauss–Markov bump can be near-degenerate over a short τ range. When the two fit about
//! equally well (ΔBIC < 2) and the curve visibly rises and then falls again, the Gauss–Markov model is
//! preferred, because a flicker floor cannot turn down.
//!
//! Uncertainties are for the kept coefficients and ln T jointly (so σ of the GM σ includes its correlation
//! with T), linearised: the sandwich H⁻¹JᵀWΣWJH⁻¹ of the weighted fit, with Σ the exact covariance the kept
//! model gives the overlapping estimates (`model_covariance`: all pairs of overlapping second differences,
//! for Gaussian noise), scaled by max(1, χ²/dof) of the residuals under Σ when the model misfits. The
//! same linearisation gives T's σ, in place of a Δχ² = 1 profile; the seeded coverage tests check both.

use super::allan::{AllanCurve, Deviation};
use super::Channel;
use crate::{Error, Result, G0_MPS2};
use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::f64::consts::{LN_2, PI};

/// f(τ) of the flicker (bias instability) term: σ²(τ) = (2 ln 2/π) B².
pub const FLICKER_AVAR: f64 = 2.0 * LN_2 / PI;

/// ΔBIC below which a flicker model and a Gauss–Markov model count as equally good (Kass and Raftery:
/// "not worth more than a bare mention").
const BIC_TIE: f64 = 2.0;

/// Fewest curve points a fit is attempted on: one term plus one degree of freedom left to judge it by, and
/// one more so that a second term can be tested at all.
pub const MIN_POINTS: usize = 3;

/// One of the standard terms.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TermKind {
    Quantization,
    RandomWalk,
    BiasInstability,
    RateRandomWalk,
    RateRamp,
    GaussMarkov,
}

impl TermKind {
    pub const ALL: [TermKind; 6] = [
        TermKind::Quantization,
        TermKind::RandomWalk,
        TermKind::BiasInstability,
        TermKind::RateRandomWalk,
        TermKind::RateRamp,
        TermKind::GaussMarkov,
    ];

    /// `quantization` … `gauss_markov`, as in JSON.
    pub fn name(self) -> &'static str {
        match self {
            TermKind::Quantization => "quantization",
            TermKind::RandomWalk => "random_walk",
            TermKind::BiasInstability => "bias_instability",
            TermKind::RateRandomWalk => "rate_random_walk",
            TermKind::RateRamp => "rate_ramp",
            TermKind::GaussMarkov => "gauss_markov",
        }
    }

    /// f_k(τ): the term's Allan variance per unit coefficient; `gm_tau_s` is used by the Gauss–Markov term.
    pub fn unit_avar(self, tau_s: f64, gm_tau_s: f64) -> f64 {
        match self {
            TermKind::Quantization => 3.0 / (tau_s * tau_s),
            TermKind::RandomWalk => 1.0 / tau_s,
            TermKind::BiasInstability => FLICKER_AVAR,
            TermKind::RateRandomWalk => tau_s / 3.0,
            TermKind::RateRamp => tau_s * tau_s / 2.0,
            TermKind::GaussMarkov => gauss_markov_avar(tau_s, gm_tau_s),
        }
    }
}

/// Allan variance at averaging time τ of a stationary first-order Gauss–Markov process of unit variance and
/// correlation time T, i.e. of autocovariance R(u) = e^{−|u|/T}.
///
/// With ȳ₁, ȳ₂ adjacent τ-averages, σ²(τ) = ½E(ȳ₂ − ȳ₁)² = V − C, where
/// V = (2/τ²)∫₀^τ (τ−u) R(u) du = (2/τ²)(Tτ − T²(1 − e^{−x})) and
/// C = (1/τ²)∫₀^{2τ} (τ − |u−τ|) R(u) du = (T²/τ²)(1 − e^{−x})², x = τ/T, so
///
/// σ²(τ) = (1/x²)(2x − 3 + 4e^{−x} − e^{−2x}).
///
/// Asymptotes: for τ ≪ T, σ² = 2x/3 − x²/2 + 7x³/30 − … (the rate random walk 2τ/(3T), i.e. K² = 2σ²/T);
/// for τ ≫ T, σ² = 2/x − 3/x² + … (white noise of density² 2σ²T).
pub fn gauss_markov_avar(tau_s: f64, t_s: f64) -> f64 {
    let x = tau_s / t_s;
    if x < 1e-2 {
        // The closed form cancels to O(x³) here; the series is exact to ~x⁶.
        x * (2.0 / 3.0 + x * (-0.5 + x * (7.0 / 30.0 + x * (-1.0 / 12.0 + x * 31.0 / 1260.0))))
    } else {
        (2.0 * x - 3.0 + 4.0 * (-x).exp() - (-2.0 * x).exp()) / (x * x)
    }
}

/// A value with its 1σ uncertainty and unit. A σ that is not finite is written `null` (JSON has no NaN) and
/// read back as NaN.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Estimate {
    pub value: f64,
    #[serde(deserialize_with = "super::document::null_as_nan")]
    pub sigma: f64,
    pub unit: String,
}

impl Estimate {
    fn new(value: f64, sigma: f64, unit: &str) -> Estimate {
        Estimate {
            value,
            sigma,
            unit: unit.to_string(),
        }
    }

    fn scaled(&self, factor: f64, unit: &str) -> Estimate {
        Estimate::new(self.value * factor, self.sigma * factor, unit)
    }
}

/// One noise term: the continuous form in the channel's units, and the same quantity in the other forms
/// users meet (`si`, `per_hour`, `per_sample`, …), each with its unit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Term {
    #[serde(flatten)]
    pub estimate: Estimate,
    pub forms: BTreeMap<String, Estimate>,
    /// How the value was obtained, where there is more than one way.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub method: Option<String>,
}

/// The first-order Gauss–Markov term.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GaussMarkov {
    /// Standard deviation of the process.
    pub sigma: Term,
    /// Correlation time.
    pub tau_s: Estimate,
    /// Density of the white noise driving it, σ·√(2/T).
    pub driving_density: Term,
}

/// The noise parameters in kalibr's imu.yaml convention (SI).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Kalibr {
    /// rad/s/√Hz or m/s²/√Hz.
    pub noise_density: Option<Estimate>,
    /// rad/s²/√Hz or m/s³/√Hz.
    pub random_walk: Option<Estimate>,
    /// `rate_random_walk` (K fitted), `gauss_markov` (its driving density σ·√(2/T)) or `none`.
    pub random_walk_from: String,
}

/// One candidate set of terms, as judged.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Candidate {
    pub terms: Vec<TermKind>,
    pub chi2: f64,
    pub dof: usize,
    pub bic: f64,
}

/// How the fit went.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FitSummary {
    pub terms_kept: Vec<TermKind>,
    /// c_k of the Allan variance model, channel units² · s^k.
    pub coefficients: BTreeMap<TermKind, f64>,
    pub gm_tau_s: Option<f64>,
    /// Generalised χ² of the kept model with the fit's weights (model σ², EDF, white-noise correlation);
    /// the BIC is built on it.
    pub chi2: f64,
    /// χ² of the residuals under the covariance the kept model gives the estimates (`None` if singular).
    pub chi2_model_covariance: Option<f64>,
    pub dof: usize,
    pub criterion: String,
    pub bic: f64,
    /// max(1, χ²/dof) with `chi2_model_covariance`: the factor the covariance was scaled by.
    pub uncertainty_scale: f64,
    /// Why the kept model was chosen, when it was not simply the lowest BIC.
    pub notes: Vec<String>,
    /// The best candidates by BIC, best first.
    pub candidates: Vec<Candidate>,
}

/// Noise parameters of one channel.
#[derive(Debug, Clone, Serialize)]
pub struct NoiseParameters {
    pub channel: Channel,
    /// The data rate the per-sample forms refer to.
    pub rate_hz: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub quantization: Option<Term>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub random_walk: Option<Term>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bias_instability: Option<Term>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rate_random_walk: Option<Term>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rate_ramp: Option<Term>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gauss_markov: Option<GaussMarkov>,
    pub kalibr: Kalibr,
    pub fit: FitSummary,
    /// Covariance of θ = (kept c_k in `TermKind` order, then ln T when GM is kept).
    #[serde(skip)]
    cov: DMatrix<f64>,
}

impl NoiseParameters {
    /// The fitted model's Allan deviation at τ, in the channel's units.
    pub fn model_adev(&self, tau_s: f64) -> f64 {
        self.model_avar(tau_s).sqrt()
    }

    /// One kept term's Allan deviation at τ, or `None` when the term was not kept.
    pub fn term_adev(&self, term: TermKind, tau_s: f64) -> Option<f64> {
        let c = self.fit.coefficients.get(&term)?;
        Some((c * term.unit_avar(tau_s, self.gm_tau())).sqrt())
    }

    fn model_avar(&self, tau_s: f64) -> f64 {
        self.fit
            .coefficients
            .iter()
            .map(|(k, c)| c * k.unit_avar(tau_s, self.gm_tau()))
            .sum()
    }

    fn gm_tau(&self) -> f64 {
        self.fit.gm_tau_s.unwrap_or(1.0)
    }

    /// ∂σ²(τ)/∂θ.
    fn avar_gradient(&self, tau_s: f64) -> Vec<f64> {
        let t = self.gm_tau();
        let mut g: Vec<f64> = self.fit.coefficients.keys().map(|k| k.unit_avar(tau_s, t)).collect();
        if let Some(c) = self.fit.coefficients.get(&TermKind::GaussMarkov) {
            g.push(c * gm_dlnt(tau_s, t));
        }
        g
    }

    /// 1σ of a function of θ with gradient `grad`.
    fn sd(&self, grad: &[f64]) -> f64 {
        let g = DVector::from_column_slice(grad);
        (g.transpose() * &self.cov * &g)[0].max(0.0).sqrt()
    }

    /// √c_k of a kept term with its 1σ, in the channel's units.
    fn amplitude(&self, term: TermKind) -> Option<(f64, f64)> {
        let i = self.fit.coefficients.keys().position(|k| *k == term)?;
        let c = self.fit.coefficients[&term];
        let v = c.sqrt();
        let mut grad = vec![0.0; self.cov.nrows()];
        grad[i] = 0.5 / v;
        Some((v, self.sd(&grad)))
    }
}

/// ∂f_GM/∂ln T at τ, by a central difference (f is smooth in ln T).
fn gm_dlnt(tau_s: f64, t_s: f64) -> f64 {
    let h: f64 = 1e-4;
    (gauss_markov_avar(tau_s, t_s * h.exp()) - gauss_markov_avar(tau_s, t_s * (-h).exp())) / (2.0 * h)
}

/// ∫ c_ab(s)² ds, where c_ab is the cross-correlation of the Allan kernels h_a (−1 on [0, a), +1 on [a, 2a))
/// and h_b: the covariance, for white frequency noise, of second differences at τ = a and τ = b summed over
/// all relative lags. c_ab is piecewise linear between the 9 differences of the kernels' breakpoints, so
/// the integral of its square is exact segment by segment.
fn kernel_overlap_sq(a: f64, b: f64) -> f64 {
    let pieces = |w: f64| [(0.0, w, -1.0), (w, 2.0 * w, 1.0)];
    let c = |s: f64| -> f64 {
        let mut sum = 0.0;
        for (p0, p1, u) in pieces(a) {
            for (q0, q1, v) in pieces(b) {
                sum += u * v * (p1.min(q1 + s) - p0.max(q0 + s)).max(0.0);
            }
        }
        sum
    };
    let mut knots: Vec<f64> = [0.0, a, 2.0 * a]
        .iter()
        .flat_map(|p| [0.0, b, 2.0 * b].map(|q| p - q))
        .collect();
    knots.sort_by(f64::total_cmp);
    knots
        .windows(2)
        .map(|w| {
            let (c0, c1) = (c(w[0]), c(w[1]));
            (w[1] - w[0]) * (c0 * c0 + c0 * c1 + c1 * c1) / 3.0
        })
        .sum()
}

/// Correlation between the overlapping Allan variance estimates at the curve's τ, as for white frequency
/// noise: √(n_min/n_max)·I_ab/√(I_aa I_bb) with I from [`kernel_overlap_sq`] and n the terms summed
/// (the double sum over start times counts each lag about min(n_a, n_b) times). For white noise the
/// estimates one octave apart are correlated by about 0.6, so treating them as independent would overstate
/// what the curve knows.
fn point_correlation(curve: &AllanCurve) -> DMatrix<f64> {
    let p = &curve.points;
    let self_sq: Vec<f64> = p.iter().map(|q| kernel_overlap_sq(q.tau_s, q.tau_s)).collect();
    DMatrix::from_fn(p.len(), p.len(), |i, j| {
        if i == j {
            return 1.0;
        }
        let (na, nb) = (p[i].n.max(1) as f64, p[j].n.max(1) as f64);
        (na.min(nb) / na.max(nb)).sqrt() * kernel_overlap_sq(p[i].tau_s, p[j].tau_s) / (self_sq[i] * self_sq[j]).sqrt()
    })
}

/// Allan weights (1, −2, 1) of the phase at 0, τ, 2τ: d_τ = x(2τ) − 2x(τ) + x(0) = τ(ȳ₂ − ȳ₁).
const ALLAN_WEIGHTS: [f64; 3] = [1.0, -2.0, 1.0];

/// Generalised autocovariance G(u) of the phase x (time integral of the rate) for one term of coefficient
/// `c`: Cov(Σ w_p x(t_p), Σ v_q x(s_q)) = Σ Σ w_p v_q G(t_p − s_q) for weights that, like the Allan ones,
/// annihilate constants and lines, so G only matters up to such terms. Each is fixed by Σ w_p w_q G = 2τ² f_k(τ)
/// (checked in the tests): white rate −c|u|/2, flicker c u² ln|u|/(2π), rate random walk c|u|³/12,
/// Gauss–Markov −c(T|u| − T²(1 − e^{−|u|/T})) (from D(u) = 2∫₀^u (u−v) R(v) dv), quantisation (white phase of
/// variance Q²) c at u = 0. A rate ramp is deterministic: it adds no variance and is left out.
fn phase_gcov(term: TermKind, c: f64, t_gm: f64, u: f64, dt: f64) -> f64 {
    let a = u.abs();
    match term {
        TermKind::Quantization => {
            if a < 0.5 * dt {
                c
            } else {
                0.0
            }
        }
        TermKind::RandomWalk => -0.5 * c * a,
        TermKind::BiasInstability if a > 0.0 => c * a * a * a.ln() / (2.0 * PI),
        TermKind::BiasInstability | TermKind::RateRamp => 0.0,
        TermKind::RateRandomWalk => c * a * a * a / 12.0,
        TermKind::GaussMarkov => -c * (t_gm * a + t_gm * t_gm * (-a / t_gm).exp_m1()),
    }
}

/// Covariance of the overlapping Allan variance estimates of `curve` if the data were Gaussian noise of the
/// model `coefs`: with σ̂²_a = Σ_i d_a(i)²/(2a²n_a), Cov(σ̂²_a, σ̂²_b) = 2 Σ_i Σ_j c_ab(j − i)²/(4a²b²n_a n_b),
/// c_ab(s) = Cov(d_a(t), d_b(t + s)) from [`phase_gcov`]. The sum over lags is exact (step of one sample)
/// near the nine kinks of c_ab (where a kernel point meets another) and takes steps growing with the
/// distance from them elsewhere, where c_ab is smooth.
fn model_covariance(curve: &AllanCurve, coefs: &[(TermKind, f64)], t_gm: f64) -> DMatrix<f64> {
    let dt = 1.0 / curve.rate_hz;
    let p = &curve.points;
    let has_gm = coefs.iter().any(|(k, _)| *k == TermKind::GaussMarkov);
    let g = |u: f64| -> f64 { coefs.iter().map(|(k, c)| phase_gcov(*k, *c, t_gm, u, dt)).sum() };
    let mut out = DMatrix::zeros(p.len(), p.len());
    for i in 0..p.len() {
        for j in i..p.len() {
            let (a, b) = (p[i].tau_s, p[j].tau_s);
            let (na, nb) = (p[i].n.max(1) as f64, p[j].n.max(1) as f64);
            let cab = |s: f64| -> f64 {
                let mut sum = 0.0;
                for (pa, wp) in ALLAN_WEIGHTS.iter().enumerate() {
                    for (qb, wq) in ALLAN_WEIGHTS.iter().enumerate() {
                        sum += wp * wq * g(pa as f64 * a - qb as f64 * b - s);
                    }
                }
                sum
            };
            let knots: Vec<f64> = (0..3)
                .flat_map(|pa| (0..3).map(move |qb| pa as f64 * a - qb as f64 * b))
                .collect();
            let reach = 2.0 * (a + b) + if has_gm { 10.0 * t_gm } else { 0.0 };
            let lag_lo = ((-2.0 * b - reach) / dt).floor().max(1.0 - na);
            let lag_hi = ((2.0 * a + reach) / dt).ceil().min(nb - 1.0);
            let cap = if has_gm {
                // Whole samples: the lags must stay on the integer grid the kinks sit on.
                (t_gm / (8.0 * dt)).floor().max(1.0)
            } else {
                f64::INFINITY
            };
            let mut sum = 0.0;
            let mut lag = lag_lo;
            while lag <= lag_hi {
                let s = lag * dt;
                let near = knots.iter().map(|k| (k - s).abs()).fold(f64::INFINITY, f64::min);
                // The Gauss–Markov exponential varies on the scale T, but only within a few T of a kink;
                // further out its G is a line, which the kernels annihilate.
                let cap = if near < 12.0 * t_gm { cap } else { f64::INFINITY };
                let step = (near / (8.0 * dt)).floor().clamp(1.0, cap).min(lag_hi - lag + 1.0);
                let mid = lag + (step - 1.0) / 2.0;
                let pairs = (na.min(nb - mid) - (-mid).max(0.0)).max(0.0);
                let c = cab(mid * dt);
                sum += step * pairs * c * c;
                lag += step;
            }
            let v = 2.0 * sum / (4.0 * a * a * b * b * na * nb);
            out[(i, j)] = v;
            out[(j, i)] = v;
        }
    }
    out
}

/// Lawson–Hanson active-set non-negative least squares: argmin ‖Ax − b‖ subject to x ≥ 0.
fn nnls(a: &DMatrix<f64>, b: &DVector<f64>) -> DVector<f64> {
    let n = a.ncols();
    let mut x = DVector::zeros(n);
    let mut passive = vec![false; n];
    let tol = 1e-12 * a.norm() * b.norm().max(f64::MIN_POSITIVE);
    let ls = |passive: &[bool]| -> DVector<f64> {
        let idx: Vec<usize> = (0..n).filter(|&j| passive[j]).collect();
        let sub = a.select_columns(&idx);
        let sol = sub
            .svd(true, true)
            .solve(b, 1e-14)
            .unwrap_or_else(|_| DVector::zeros(idx.len()));
        let mut z = DVector::zeros(n);
        for (k, &j) in idx.iter().enumerate() {
            z[j] = sol[k];
        }
        z
    };
    for _ in 0..3 * n + 3 {
        let w = a.transpose() * (b - a * &x);
        let Some(j) = (0..n)
            .filter(|&j| !passive[j] && w[j] > tol)
            .max_by(|&i, &k| w[i].total_cmp(&w[k]))
        else {
            break;
        };
        passive[j] = true;
        loop {
            let z = ls(&passive);
            if (0..n).all(|j| !passive[j] || z[j] > 0.0) {
                x = z;
                break;
            }
            let alpha = (0..n)
                .filter(|&j| passive[j] && z[j] <= 0.0)
                .map(|j| x[j] / (x[j] - z[j]))
                .fold(f64::INFINITY, f64::min);
            x += (z - &x) * alpha;
            for j in 0..n {
                if passive[j] && x[j] <= tol.max(0.0) {
                    passive[j] = false;
                    x[j] = 0.0;
                }
            }
        }
    }
    x
}

/// The data of a fit: τ, σ̂², edf, and the Cholesky factor of the points' correlation.
struct Problem {
    tau: Vec<f64>,
    y: Vec<f64>,
    edf: Vec<f64>,
    chol_l: DMatrix<f64>,
}

/// A fitted set of terms.
#[derive(Clone)]
struct SubsetFit {
    terms: Vec<TermKind>,
    coef: Vec<f64>,
    gm_tau_s: Option<f64>,
    chi2: f64,
    /// The standard deviations of σ̂² the last weights used.
    scale: Vec<f64>,
}

impl Problem {
    /// L⁻¹(v ./ s): whitens residuals of σ̂² whose standard deviations are `s`.
    fn whiten(&self, v: &DVector<f64>, s: &[f64]) -> DVector<f64> {
        let scaled = DVector::from_iterator(v.len(), v.iter().zip(s).map(|(v, s)| v / s));
        self.chol_l.solve_lower_triangular(&scaled).unwrap_or(scaled)
    }

    fn design(&self, terms: &[TermKind], t: f64) -> DMatrix<f64> {
        DMatrix::from_fn(self.tau.len(), terms.len(), |i, k| terms[k].unit_avar(self.tau[i], t))
    }

    /// Iteratively re-weighted GLS/NNLS of `terms` at Gauss–Markov time `t`: the weights come from the
    /// model's σ², starting from the data's.
    fn irls(&self, terms: &[TermKind], t: f64) -> SubsetFit {
        let a = self.design(terms, t);
        let y = DVector::from_column_slice(&self.y);
        let mut model = self.y.clone();
        let mut coef = DVector::zeros(terms.len());
        let mut chi2 = f64::INFINITY;
        let mut scale = Vec::new();
        for _ in 0..12 {
            // A model that vanishes at a point would give it infinite weight; floor it well below the data.
            scale = model
                .iter()
                .zip(&self.y)
                .zip(&self.edf)
                .map(|((m, y), e)| m.max(1e-3 * y) * (2.0 / e).sqrt())
                .collect();
            let mut aw = DMatrix::zeros(a.nrows(), a.ncols());
            // Columns to unit norm: the terms' f_k differ by many decades over τ.
            let mut norms = Vec::with_capacity(a.ncols());
            for (k, col) in a.column_iter().enumerate() {
                let col = self.whiten(&col.into_owned(), &scale);
                let norm = col.norm().max(f64::MIN_POSITIVE);
                aw.set_column(k, &(col / norm));
                norms.push(norm);
            }
            let bw = self.whiten(&y, &scale);
            let x = nnls(&aw, &bw);
            coef = DVector::from_iterator(x.len(), x.iter().zip(&norms).map(|(x, n)| x / n));
            let new_model: Vec<f64> = (a.clone() * &coef).iter().copied().collect();
            let change = new_model
                .iter()
                .zip(&model)
                .map(|(n, o)| ((n - o) / o.max(f64::MIN_POSITIVE)).abs())
                .fold(0.0, f64::max);
            model = new_model;
            chi2 = (aw * x - bw).norm_squared();
            if change < 1e-7 {
                break;
            }
        }
        SubsetFit {
            terms: terms.to_vec(),
            coef: coef.iter().copied().collect(),
            gm_tau_s: terms.contains(&TermKind::GaussMarkov).then_some(t),
            chi2,
            scale,
        }
    }

    /// The best fit of `terms`, profiling χ² over T when the Gauss–Markov term is among them.
    fn fit_terms(&self, terms: &[TermKind]) -> SubsetFit {
        if !terms.contains(&TermKind::GaussMarkov) {
            return self.irls(terms, 1.0);
        }
        let lo = self.tau[0].ln() - 1.0;
        let hi = self.tau[self.tau.len() - 1].ln() + 1.0;
        let steps = ((hi - lo) * 4.0).ceil() as usize;
        let grid: Vec<f64> = (0..=steps).map(|i| lo + (hi - lo) * i as f64 / steps as f64).collect();
        let chi = |lt: f64| self.irls(terms, lt.exp()).chi2;
        let values: Vec<f64> = grid.iter().map(|&lt| chi(lt)).collect();
        let best = (0..grid.len())
            .min_by(|&i, &j| values[i].total_cmp(&values[j]))
            .unwrap_or(0);
        let (mut a, mut b) = (grid[best.saturating_sub(1)], grid[(best + 1).min(steps)]);
        // Golden section on the bracket around the best grid point.
        let r = (5f64.sqrt() - 1.0) / 2.0;
        let (mut c, mut d) = (b - r * (b - a), a + r * (b - a));
        let (mut fc, mut fd) = (chi(c), chi(d));
        while b - a > 1e-5 {
            if fc < fd {
                (b, d, fd) = (d, c, fc);
                c = b - r * (b - a);
                fc = chi(c);
            } else {
                (a, c, fc) = (c, d, fd);
                d = a + r * (b - a);
                fd = chi(d);
            }
        }
        let refined = self.irls(terms, ((a + b) / 2.0).exp());
        if refined.chi2 <= values[best] {
            refined
        } else {
            self.irls(terms, grid[best].exp())
        }
    }
}

/// Whether the curve rises significantly and then falls significantly again (points i < j < k with
/// lo_j > hi_i and hi_k < lo_j): the shape of a Gauss–Markov bump, which a flicker floor cannot make.
fn turns_down(curve: &AllanCurve) -> bool {
    let p = &curve.points;
    (1..p.len()).any(|j| p[..j].iter().any(|a| p[j].lo > a.hi) && p[j + 1..].iter().any(|c| c.hi < p[j].lo))
}

/// Units and conversions of a channel.
struct Units {
    gyro: bool,
    /// Channel unit → SI.
    si: f64,
}

impl Units {
    fn rate(&self) -> &'static str {
        if self.gyro {
            "deg/s"
        } else {
            "g"
        }
    }
}

/// Fits the standard noise terms to an overlapping Allan deviation curve of `channel`.
pub fn fit(curve: &AllanCurve, channel: Channel) -> Result<NoiseParameters> {
    let name = channel.name();
    if curve.kind != Deviation::Oadev {
        return Err(Error::Analysis(format!(
            "noise fit ({name}): the curve is {}; the terms are fitted to the overlapping Allan deviation (oadev)",
            curve.kind.name()
        )));
    }
    let n = curve.points.len();
    if n < MIN_POINTS {
        return Err(Error::Analysis(format!(
            "noise fit ({name}): the curve has {n} points, need at least {MIN_POINTS} (a longer record or more τ)"
        )));
    }
    if !(curve.rate_hz.is_finite() && curve.rate_hz > 0.0) {
        return Err(Error::Analysis(format!(
            "noise fit ({name}): rate {} Hz is not positive",
            curve.rate_hz
        )));
    }
    for (i, p) in curve.points.iter().enumerate() {
        if !(p.tau_s.is_finite() && p.tau_s > 0.0) {
            return Err(Error::Analysis(format!(
                "noise fit ({name}): point {i} has τ = {} s, need > 0",
                p.tau_s
            )));
        }
        if !(p.dev.is_finite() && p.dev > 0.0) {
            return Err(Error::Analysis(format!(
                "noise fit ({name}): deviation {} at τ = {} s (point {i}) is not positive",
                p.dev, p.tau_s
            )));
        }
        if !(p.edf.is_finite() && p.edf > 0.0) {
            return Err(Error::Analysis(format!(
                "noise fit ({name}): edf {} at τ = {} s (point {i}) is not positive",
                p.edf, p.tau_s
            )));
        }
        if i > 0 && p.tau_s <= curve.points[i - 1].tau_s {
            return Err(Error::Analysis(format!(
                "noise fit ({name}): τ = {} s (point {i}) does not increase from {} s",
                p.tau_s,
                curve.points[i - 1].tau_s
            )));
        }
    }
    let corr = point_correlation(curve);
    let chol_l = corr
        .cholesky()
        .map(|c| c.l())
        .unwrap_or_else(|| DMatrix::identity(n, n));
    let problem = Problem {
        tau: curve.points.iter().map(|p| p.tau_s).collect(),
        y: curve.points.iter().map(|p| p.dev * p.dev).collect(),
        edf: curve.points.iter().map(|p| p.edf).collect(),
        chol_l,
    };

    let ln_n = (n as f64).ln();
    let mut judged: Vec<(SubsetFit, f64)> = Vec::new();
    for mask in 1u32..(1 << TermKind::ALL.len()) {
        let terms: Vec<TermKind> = TermKind::ALL
            .iter()
            .enumerate()
            .filter(|(i, _)| mask & (1 << i) != 0)
            .map(|(_, k)| *k)
            .collect();
        let params = terms.len() + usize::from(terms.contains(&TermKind::GaussMarkov));
        if params >= n {
            continue;
        }
        let f = problem.fit_terms(&terms);
        // A term driven to zero means this set is really a smaller one, judged on its own.
        if f.chi2.is_finite() && f.coef.iter().all(|&c| c > 0.0) {
            let bic = f.chi2 + params as f64 * ln_n;
            judged.push((f, bic));
        }
    }
    judged.sort_by(|a, b| a.1.total_cmp(&b.1));
    let Some((mut best, mut best_bic)) = judged.first().cloned() else {
        return Err(Error::Analysis(format!(
            "noise fit ({name}): no set of terms fits the curve"
        )));
    };
    let mut notes = Vec::new();
    let has = |f: &SubsetFit, k: TermKind| f.terms.contains(&k);
    if has(&best, TermKind::BiasInstability) && !has(&best, TermKind::GaussMarkov) && turns_down(curve) {
        if let Some((g, b)) = judged.iter().find(|(f, b)| {
            has(f, TermKind::GaussMarkov) && !has(f, TermKind::BiasInstability) && *b < best_bic + BIC_TIE
        }) {
            notes.push(format!(
                "Gauss–Markov preferred to a flicker floor (ΔBIC {:.2} < {BIC_TIE}): the curve turns down after its bump",
                b - best_bic
            ));
            (best, best_bic) = (g.clone(), *b);
        }
    }
    // BIC's χ² uses approximate weights and so over-selects on correlated points; a kept term must also be
    // significant by the honest covariance: Wald z² = c²/var(c) above the same ln n per parameter.
    let mut dropped = Vec::new();
    let (cov, chi2_model, uncertainty_scale) = loop {
        let (cov, chi2_model, scale) = covariance(&problem, curve, &best);
        let weakest = best
            .terms
            .iter()
            .enumerate()
            .map(|(i, k)| {
                let params = if *k == TermKind::GaussMarkov { 2.0 } else { 1.0 };
                (*k, best.coef[i] * best.coef[i] / cov[(i, i)] / (params * ln_n))
            })
            .min_by(|a, b| a.1.total_cmp(&b.1));
        match weakest {
            Some((k, ratio)) if ratio < 1.0 && best.terms.len() > 1 => {
                let smaller: Vec<TermKind> = best.terms.iter().copied().filter(|t| *t != k).collect();
                let Some((f, b)) = judged.iter().find(|(f, _)| f.terms == smaller) else {
                    break (cov, chi2_model, scale);
                };
                dropped.push(format!(
                    "{} dropped: Wald z² = {:.2} < {} ln n with the model covariance",
                    k.name(),
                    ratio * ln_n * if k == TermKind::GaussMarkov { 2.0 } else { 1.0 },
                    if k == TermKind::GaussMarkov { 2 } else { 1 }
                ));
                (best, best_bic) = (f.clone(), *b);
            }
            _ => break (cov, chi2_model, scale),
        }
    };
    notes.extend(dropped);
    let dof = n - best.terms.len() - usize::from(best.gm_tau_s.is_some());

    let summary = FitSummary {
        terms_kept: best.terms.clone(),
        coefficients: best.terms.iter().copied().zip(best.coef.iter().copied()).collect(),
        gm_tau_s: best.gm_tau_s,
        chi2: best.chi2,
        chi2_model_covariance: chi2_model,
        dof,
        criterion: "BIC = χ² + p ln n over all subsets of terms".into(),
        bic: best_bic,
        uncertainty_scale,
        notes,
        candidates: judged
            .iter()
            .take(8)
            .map(|(f, bic)| Candidate {
                terms: f.terms.clone(),
                chi2: f.chi2,
                dof: n - f.terms.len() - usize::from(f.gm_tau_s.is_some()),
                bic: *bic,
            })
            .collect(),
    };
    let mut out = NoiseParameters {
        channel,
        rate_hz: curve.rate_hz,
        quantization: None,
        random_walk: None,
        bias_instability: None,
        rate_random_walk: None,
        rate_ramp: None,
        gauss_markov: None,
        kalibr: Kalibr {
            noise_density: None,
            random_walk: None,
            random_walk_from: "none".into(),
        },
        fit: summary,
        cov,
    };
    fill_terms(&mut out, &problem.tau);
    Ok(out)
}

/// Covariance of θ = (c_k, ln T) of a fit, the χ² of its residuals under the model covariance of the
/// estimates, and the factor max(1, χ²/dof) the covariance has been scaled by.
fn covariance(problem: &Problem, curve: &AllanCurve, best: &SubsetFit) -> (DMatrix<f64>, Option<f64>, f64) {
    let n = problem.tau.len();
    let params = best.terms.len() + usize::from(best.gm_tau_s.is_some());
    let dof = n - params;
    let t = best.gm_tau_s.unwrap_or(1.0);
    let coefs: Vec<(TermKind, f64)> = best.terms.iter().copied().zip(best.coef.iter().copied()).collect();

    // Linearised sensitivity of θ = (c_k, ln T) to the data, from the whitened Jacobian at the final weights.
    let mut jac = problem.design(&best.terms, t);
    let model = &jac * DVector::from_column_slice(&best.coef);
    if let Some(k) = best.terms.iter().position(|k| *k == TermKind::GaussMarkov) {
        let c = best.coef[k];
        let col = DVector::from_iterator(n, problem.tau.iter().map(|&tau| c * gm_dlnt(tau, t)));
        let cols = jac.ncols();
        jac = jac.insert_column(cols, 0.0);
        jac.set_column(cols, &col);
    }
    let whiten_cols = |m: &DMatrix<f64>| {
        let mut w = DMatrix::zeros(n, m.ncols());
        for (k, col) in m.column_iter().enumerate() {
            w.set_column(k, &problem.whiten(&col.into_owned(), &best.scale));
        }
        w
    };
    let jw = whiten_cols(&jac);
    let info = jw.transpose() * &jw;
    let h_inv = info
        .clone()
        .try_inverse()
        .unwrap_or_else(|| info.clone().pseudo_inverse(1e-300).unwrap_or_else(|_| info * 0.0));
    // The weights above are an approximation (white-noise correlation, EDF variances), so the covariance is
    // the sandwich H⁻¹ Jᵀ W Σ W J H⁻¹ with Σ the covariance the kept model itself gives the estimates.
    let sigma = model_covariance(curve, &coefs, t);
    let m = whiten_cols(&whiten_cols(&sigma).transpose());
    let resid = DVector::from_column_slice(&problem.y) - model;
    let chi2_model = sigma.clone().cholesky().map(|c| resid.dot(&c.solve(&resid)));
    let uncertainty_scale = (chi2_model.unwrap_or(best.chi2) / dof as f64).max(1.0);
    let cov = &h_inv * jw.transpose() * m * &jw * &h_inv * uncertainty_scale;

    (cov, chi2_model, uncertainty_scale)
}

/// Seconds per hour, and its square root for the 1/√h forms.
const HOUR_S: f64 = 3600.0;
const SQRT_HOUR: f64 = 60.0;

fn term(est: Estimate, forms: &[(&str, f64, &str)]) -> Term {
    Term {
        forms: forms
            .iter()
            .map(|(k, f, u)| (k.to_string(), est.scaled(*f, u)))
            .collect(),
        estimate: est,
        method: None,
    }
}

/// Fills the per-term blocks and the kalibr block from the fitted coefficients and their covariance.
fn fill_terms(p: &mut NoiseParameters, tau: &[f64]) {
    let u = Units {
        gyro: p.channel.is_gyro(),
        si: if p.channel.is_gyro() { PI / 180.0 } else { G0_MPS2 },
    };
    let rate = u.rate();
    let g = u.gyro;
    if let Some((v, s)) = p.amplitude(TermKind::Quantization) {
        let (unit, si) = if g { ("deg", "rad") } else { ("g·s", "m/s") };
        p.quantization = Some(term(Estimate::new(v, s, unit), &[("si", u.si, si)]));
    }
    if let Some((v, s)) = p.amplitude(TermKind::RandomWalk) {
        let per_sample = p.rate_hz.sqrt();
        let est = Estimate::new(v, s, &format!("{rate}/√Hz"));
        p.random_walk = Some(if g {
            term(
                est,
                &[
                    ("si", u.si, "rad/s/√Hz"),
                    ("per_hour", SQRT_HOUR, "deg/√h"),
                    ("per_sample", per_sample, "deg/s"),
                ],
            )
        } else {
            term(
                est,
                &[
                    ("si", u.si, "m/s²/√Hz"),
                    ("per_hour", u.si * SQRT_HOUR, "m/s/√h"),
                    ("per_sample", per_sample, "g"),
                ],
            )
        });
        p.kalibr.noise_density = Some(Estimate::new(
            v * u.si,
            s * u.si,
            if g { "rad/s/√Hz" } else { "m/s²/√Hz" },
        ));
    }
    let bi_forms: Vec<(&str, f64, &str)> = if g {
        vec![("si", u.si, "rad/s"), ("per_hour", HOUR_S, "deg/h")]
    } else {
        vec![("si", u.si, "m/s²")]
    };
    if let Some((v, s)) = p.amplitude(TermKind::BiasInstability) {
        let mut t = term(Estimate::new(v, s, rate), &bi_forms);
        t.method = Some("flicker term of the fit".into());
        p.bias_instability = Some(t);
    } else if let Some(tau_min) = model_minimum(p, tau) {
        // The conventional reading: the curve's minimum divided by 0.664 = √(2 ln 2/π).
        let avar = p.model_avar(tau_min);
        let grad: Vec<f64> = p
            .avar_gradient(tau_min)
            .iter()
            .map(|d| d / (2.0 * avar.sqrt()))
            .collect();
        let k = FLICKER_AVAR.sqrt();
        let mut t = term(Estimate::new(avar.sqrt() / k, p.sd(&grad) / k, rate), &bi_forms);
        t.method = Some(format!(
            "minimum of the fitted curve (at τ = {tau_min:.3} s) / 0.664; no flicker term fitted"
        ));
        p.bias_instability = Some(t);
    }
    let rrw_si = if g { "rad/s²/√Hz" } else { "m/s³/√Hz" };
    if let Some((v, s)) = p.amplitude(TermKind::RateRandomWalk) {
        let hour = HOUR_S * SQRT_HOUR;
        p.rate_random_walk = Some(if g {
            term(
                Estimate::new(v, s, "deg/s/√s"),
                &[("si", u.si, rrw_si), ("per_hour", hour, "deg/h/√h")],
            )
        } else {
            term(
                Estimate::new(v, s, "g/√s"),
                &[("si", u.si, rrw_si), ("per_hour", u.si * hour, "m/s/h/√h")],
            )
        });
        p.kalibr.random_walk = Some(Estimate::new(v * u.si, s * u.si, rrw_si));
        p.kalibr.random_walk_from = "rate_random_walk".into();
    }
    if let Some((v, s)) = p.amplitude(TermKind::RateRamp) {
        p.rate_ramp = Some(if g {
            term(
                Estimate::new(v, s, "deg/s²"),
                &[("si", u.si, "rad/s²"), ("per_hour", HOUR_S * HOUR_S, "deg/h²")],
            )
        } else {
            term(Estimate::new(v, s, "g/s"), &[("si", u.si, "m/s³")])
        });
    }
    if let (Some((v, s)), Some(t)) = (p.amplitude(TermKind::GaussMarkov), p.fit.gm_tau_s) {
        let nt = p.cov.nrows() - 1;
        let mut grad = vec![0.0; p.cov.nrows()];
        grad[nt] = t;
        let tau_est = Estimate::new(t, p.sd(&grad), "s");
        // q = √(2c/T): ∂q/∂c = q/(2c), ∂q/∂ln T = −q/2.
        let c = v * v;
        let q = (2.0 * c / t).sqrt();
        let ic = p
            .fit
            .coefficients
            .keys()
            .position(|k| *k == TermKind::GaussMarkov)
            .unwrap_or(0);
        let mut grad = vec![0.0; p.cov.nrows()];
        grad[ic] = q / (2.0 * c);
        grad[nt] = -q / 2.0;
        let qs = p.sd(&grad);
        let (sigma_forms, q_unit): (Vec<(&str, f64, &str)>, &str) = if g {
            (vec![("si", u.si, "rad/s"), ("per_hour", HOUR_S, "deg/h")], "deg/s/√s")
        } else {
            (vec![("si", u.si, "m/s²")], "g/√s")
        };
        p.gauss_markov = Some(GaussMarkov {
            sigma: term(Estimate::new(v, s, rate), &sigma_forms),
            tau_s: tau_est,
            driving_density: term(Estimate::new(q, qs, q_unit), &[("si", u.si, rrw_si)]),
        });
        if p.kalibr.random_walk.is_none() {
            p.kalibr.random_walk = Some(Estimate::new(q * u.si, qs * u.si, rrw_si));
            p.kalibr.random_walk_from = "gauss_markov".into();
        }
    }
}

/// τ of the fitted curve's lowest interior local minimum, the "flat region" a bias instability is read from.
/// A Gauss–Markov curve falls again after its bump and may end lower than this minimum; that end is not one.
fn model_minimum(p: &NoiseParameters, tau: &[f64]) -> Option<f64> {
    let (lo, hi) = (tau[0].ln(), tau[tau.len() - 1].ln());
    let steps = 400;
    let grid: Vec<f64> = (0..=steps)
        .map(|i| (lo + (hi - lo) * i as f64 / steps as f64).exp())
        .collect();
    let v: Vec<f64> = grid.iter().map(|&t| p.model_avar(t)).collect();
    (1..steps)
        .filter(|&i| v[i] < v[i - 1] && v[i] <= v[i + 1])
        .min_by(|&i, &j| v[i].total_cmp(&v[j]))
        .map(|i| grid[i])
}

#[cfg(test)]
mod tests {
    use super::super::allan::{self, AllanPoint, TauSpec};
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::StandardNormal;

    /// An exact curve of Allan variance `avar` at octave τ, with the point counts and white-FM EDF a
    /// record of `samples` at `rate_hz` would have.
    fn exact_curve(rate_hz: f64, samples: usize, avar: impl Fn(f64) -> f64) -> AllanCurve {
        let points = std::iter::successors(Some(1usize), |m| Some(m * 2))
            .take_while(|m| 2 * m < samples / 4)
            .map(|m| {
                let tau_s = m as f64 / rate_hz;
                let dev = avar(tau_s).sqrt();
                let n = samples + 1 - 2 * m;
                AllanPoint {
                    tau_s,
                    m,
                    dev,
                    n,
                    edf: 1.5 * n as f64 / m as f64,
                    lo: dev * 0.9,
                    hi: dev * 1.1,
                    alpha: 0,
                }
            })
            .collect();
        AllanCurve {
            kind: Deviation::Oadev,
            rate_hz,
            samples,
            points,
        }
    }

    fn rel(a: f64, b: f64) -> f64 {
        (a - b).abs() / b.abs()
    }

    /// Composite Simpson of `f` on [a, b] with `n` (even) intervals.
    fn simpson(f: impl Fn(f64) -> f64, a: f64, b: f64, n: usize) -> f64 {
        let h = (b - a) / n as f64;
        let inner: f64 = (1..n)
            .map(|i| f(a + i as f64 * h) * if i % 2 == 1 { 4.0 } else { 2.0 })
            .sum();
        (f(a) + f(b) + inner) * h / 3.0
    }

    #[test]
    fn gauss_markov_avar_matches_the_definition_from_its_autocovariance() {
        // σ²(τ) = V − C straight from the double integrals of R(u) = e^{−u/T} over adjacent τ windows, written
        // as the triangular-kernel integrals (the kernel's kink at u = τ is a Simpson node).
        let t = 15.0;
        let r = |u: f64| (-u / t).exp();
        for x in [0.02, 0.3, 1.0, 1.89, 5.0, 50.0] {
            let tau = x * t;
            let v = 2.0 / (tau * tau) * simpson(|u| (tau - u) * r(u), 0.0, tau, 2000);
            let c = (simpson(|u| u * r(u), 0.0, tau, 2000) + simpson(|u| (2.0 * tau - u) * r(u), tau, 2.0 * tau, 2000))
                / (tau * tau);
            let direct = v - c;
            assert!(
                rel(gauss_markov_avar(tau, t), direct) < 1e-7,
                "x = {x}: {} vs {direct}",
                gauss_markov_avar(tau, t)
            );
        }
        // The series branch joins the closed form.
        let (below, above) = (
            gauss_markov_avar(0.01 * t * (1.0 - 1e-12), t),
            gauss_markov_avar(0.01 * t, t),
        );
        assert!(rel(below, above) < 1e-9);
    }

    #[test]
    fn gauss_markov_avar_asymptotes() {
        // τ ≪ T: σ² = 2x/3 − x²/2 + O(x³), so σ²/(2x/3) = 1 − 3x/4 + O(x²) (derived in the function's doc).
        for x in [1e-4, 1e-3, 3e-2] {
            let ratio = gauss_markov_avar(x, 1.0) / (2.0 * x / 3.0);
            assert!((ratio - (1.0 - 0.75 * x)).abs() < x * x, "x = {x}: {ratio}");
        }
        // τ ≫ T: σ² = 2/x − 3/x² + O(e^{−x}/x²), so σ²/(2/x) = 1 − 3/(2x).
        for x in [30.0, 300.0, 3000.0] {
            let ratio = gauss_markov_avar(x, 1.0) / (2.0 / x);
            assert!((ratio - (1.0 - 1.5 / x)).abs() < 1e-12, "x = {x}: {ratio}");
        }
    }

    #[test]
    fn white_noise_correlation_of_points_matches_the_discrete_double_sum() {
        // Exact Cov(S_a, S_b) of S_m = Σ_i d_m(i)² for unit white noise: 2 Σ_i Σ_j Cov(d_a(i), d_b(j))²,
        // with Cov(d_a(i), d_b(j)) the discrete cross-correlation of the ±1 kernels at lag j − i.
        let samples = 20_000usize;
        let kernel = |m: usize| -> Vec<f64> { (0..2 * m).map(|t| if t < m { -1.0 } else { 1.0 }).collect() };
        let count = |m: usize| samples + 1 - 2 * m;
        let cov = |a: usize, b: usize| -> f64 {
            let (ha, hb) = (kernel(a), kernel(b));
            let (na, nb) = (count(a) as i64, count(b) as i64);
            let mut sum = 0.0;
            for lag in -(2 * b as i64)..=(2 * a as i64) {
                // c(lag) = Σ_t h_a(t) h_b(t − lag)
                let c: f64 = (0..ha.len() as i64)
                    .filter(|t| (0..hb.len() as i64).contains(&(t - lag)))
                    .map(|t| ha[t as usize] * hb[(t - lag) as usize])
                    .sum();
                // pairs (i, j) with j − i = lag, i < na, j < nb
                let pairs = (na.min(nb - lag) - (-lag).max(0)).max(0) as f64;
                sum += 2.0 * c * c * pairs;
            }
            sum / (na as f64 * nb as f64)
        };
        let curve = exact_curve(1.0, samples, |tau| 1.0 / tau);
        let corr = point_correlation(&curve);
        let ms: Vec<usize> = curve.points.iter().map(|p| p.m).collect();
        for (i, j) in [(4, 5), (4, 6), (5, 7), (6, 7)] {
            let exact = cov(ms[i], ms[j]) / (cov(ms[i], ms[i]) * cov(ms[j], ms[j])).sqrt();
            assert!(
                (corr[(i, j)] - exact).abs() < 0.02,
                "m = {}, {}: {} vs {exact}",
                ms[i],
                ms[j],
                corr[(i, j)]
            );
        }
        // The model covariance of a white-noise curve (unit density at 1 Hz) is the same double sum.
        let cov_model = model_covariance(&curve, &[(TermKind::RandomWalk, 1.0)], 1.0);
        for (i, j) in [(0, 0), (1, 1), (1, 2), (2, 2), (4, 4), (4, 5), (5, 7), (7, 7)] {
            let (a, b) = (ms[i] as f64, ms[j] as f64);
            let exact = cov(ms[i], ms[j]) / (4.0 * a * a * b * b);
            assert!(
                rel(cov_model[(i, j)], exact) < 0.02,
                "m = {a}, {b}: {} vs {exact}",
                cov_model[(i, j)]
            );
        }
        // One octave apart the correlation is large, which is why the fit cannot treat points as independent.
        assert!(corr[(4, 5)] > 0.5, "{}", corr[(4, 5)]);
        // I_aa = 8a³/3, from integrating the triangle-shaped autocorrelation of the kernel by hand.
        assert!(rel(kernel_overlap_sq(3.0, 3.0), 8.0 * 27.0 / 3.0) < 1e-12);
    }

    #[test]
    fn phase_covariances_give_each_terms_allan_variance() {
        // Σ_pq w_p w_q G(pτ − qτ) = E d_τ² = 2τ² f_k(τ) for every stochastic term.
        let (dt, t_gm) = (0.01, 7.0);
        for k in TermKind::ALL.into_iter().filter(|k| *k != TermKind::RateRamp) {
            for tau in [0.05, 1.0, 20.0] {
                let mut e = 0.0;
                for (p, wp) in ALLAN_WEIGHTS.iter().enumerate() {
                    for (q, wq) in ALLAN_WEIGHTS.iter().enumerate() {
                        e += wp * wq * phase_gcov(k, 1.0, t_gm, (p as f64 - q as f64) * tau, dt);
                    }
                }
                let want = 2.0 * tau * tau * k.unit_avar(tau, t_gm);
                assert!(rel(e, want) < 1e-9, "{k:?} at τ = {tau}: {e} vs {want}");
            }
        }
    }

    #[test]
    fn a_bump_that_falls_again_is_told_from_a_floor() {
        let bump = exact_curve(100.0, 150_000, |tau| 1e-6 / tau + 2.5e-5 * gauss_markov_avar(tau, 15.0));
        let floor = exact_curve(100.0, 150_000, |tau| 1e-6 / tau + 1e-7);
        assert!(turns_down(&bump) && !turns_down(&floor));
    }

    #[test]
    fn nnls_matches_the_best_non_negative_subset_solution() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for _ in 0..50 {
            let a = DMatrix::from_fn(9, 4, |_, _| rng.sample::<f64, _>(StandardNormal));
            let b = DVector::from_fn(9, |_, _| rng.sample::<f64, _>(StandardNormal));
            let x = nnls(&a, &b);
            assert!(x.iter().all(|&v| v >= 0.0));
            // The brute force: unconstrained LS on every column subset, kept when all its coefficients are ≥ 0.
            let mut best = b.norm();
            for mask in 1u32..16 {
                let idx: Vec<usize> = (0..4).filter(|j| mask & (1 << j) != 0).collect();
                let sub = a.select_columns(&idx);
                let sol = sub.clone().svd(true, true).solve(&b, 1e-14).unwrap();
                if sol.iter().all(|&v| v >= 0.0) {
                    best = best.min((sub * sol - &b).norm());
                }
            }
            assert!(((&a * &x - &b).norm() - best).abs() < 1e-9 * best.max(1.0));
        }
    }

    #[test]
    fn exact_bathtub_curve_gives_its_terms_back() {
        let (n2, b2, k2) = (1e-6, 4e-8, 1e-10);
        let curve = exact_curve(100.0, 2_000_000, |t| n2 / t + FLICKER_AVAR * b2 + k2 * t / 3.0);
        let p = fit(&curve, Channel::Gx).unwrap();
        assert_eq!(
            p.fit.terms_kept,
            vec![
                TermKind::RandomWalk,
                TermKind::BiasInstability,
                TermKind::RateRandomWalk
            ],
            "{:#?}",
            p.fit
        );
        assert_eq!(
            p.fit.terms_kept,
            vec![
                TermKind::RandomWalk,
                TermKind::BiasInstability,
                TermKind::RateRandomWalk
            ]
        );
        assert!(rel(p.random_walk.as_ref().unwrap().estimate.value, n2.sqrt()) < 1e-6);
        let bi = p.bias_instability.as_ref().unwrap();
        assert!(rel(bi.estimate.value, b2.sqrt()) < 1e-6);
        assert_eq!(bi.method.as_deref(), Some("flicker term of the fit"));
        assert!(rel(p.rate_random_walk.as_ref().unwrap().estimate.value, k2.sqrt()) < 1e-6);
        assert_eq!(p.kalibr.random_walk_from, "rate_random_walk");
        for tau in [0.01, 1.0, 300.0] {
            let want = (n2 / tau + FLICKER_AVAR * b2 + k2 * tau / 3.0).sqrt();
            assert!(rel(p.model_adev(tau), want) < 1e-6);
            let parts: f64 = TermKind::ALL
                .iter()
                .filter_map(|k| p.term_adev(*k, tau))
                .map(|d| d * d)
                .sum();
            assert!(rel(parts, want * want) < 1e-9);
        }
        assert_eq!(p.term_adev(TermKind::GaussMarkov, 1.0), None);
    }

    #[test]
    fn exact_quantisation_white_and_ramp_curve_gives_its_terms_back() {
        let (q2, n2, r2) = (1e-8, 1e-6, 1e-12);
        let curve = exact_curve(200.0, 4_000_000, |t| 3.0 * q2 / (t * t) + n2 / t + r2 * t * t / 2.0);
        let p = fit(&curve, Channel::Ax).unwrap();
        assert_eq!(
            p.fit.terms_kept,
            vec![TermKind::Quantization, TermKind::RandomWalk, TermKind::RateRamp]
        );
        assert!(rel(p.quantization.as_ref().unwrap().estimate.value, q2.sqrt()) < 1e-6);
        assert!(rel(p.rate_ramp.as_ref().unwrap().estimate.value, r2.sqrt()) < 1e-6);
        assert_eq!(p.rate_ramp.as_ref().unwrap().estimate.unit, "g/s");
    }

    #[test]
    fn exact_white_and_gauss_markov_curve_gives_sigma_and_tau_back() {
        let (n2, s2, t) = (2.25e-6, 2.5e-5, 15.0);
        // Long enough that the curve ends below its minimum at ~1.4 s: that end is not the flat region.
        let curve = exact_curve(100.0, 1_000_000, |tau| n2 / tau + s2 * gauss_markov_avar(tau, t));
        let last = curve.points.last().unwrap();
        assert!(last.dev < (n2 / 1.4 + s2 * gauss_markov_avar(1.4, t)).sqrt());
        let p = fit(&curve, Channel::Gz).unwrap();
        assert_eq!(p.fit.terms_kept, vec![TermKind::RandomWalk, TermKind::GaussMarkov]);
        let gm = p.gauss_markov.as_ref().unwrap();
        assert!(rel(gm.sigma.estimate.value, s2.sqrt()) < 1e-4, "{:?}", gm.sigma);
        assert!(rel(gm.tau_s.value, t) < 1e-4, "{:?}", gm.tau_s);
        // No flicker term: the bias instability is the conventional reading of the curve's minimum, which
        // for N²/τ + 2σ²τ/(3T) (τ ≪ T) lies near τ = √(3T N²/(2σ²)) ≈ 1.4 s.
        let bi = p.bias_instability.as_ref().unwrap();
        assert!(bi.method.as_deref().unwrap().starts_with("minimum of the fitted curve"));
        let true_adev = |tau: f64| (n2 / tau + s2 * gauss_markov_avar(tau, t)).sqrt();
        let tau_min = (3.0 * t * n2 / (2.0 * s2)).sqrt();
        let min = (0..=2000)
            .map(|i| true_adev(tau_min * (0.5 + i as f64 / 1000.0)))
            .fold(f64::INFINITY, f64::min);
        assert!(
            rel(bi.estimate.value, min / FLICKER_AVAR.sqrt()) < 1e-4,
            "{} vs {min}",
            bi.estimate.value
        );
        // kalibr's random walk from the GM driving density σ·√(2/T), in rad/s²/√Hz.
        assert_eq!(p.kalibr.random_walk_from, "gauss_markov");
        let rw = p.kalibr.random_walk.as_ref().unwrap();
        assert!(rel(rw.value, (2.0 * s2 / t).sqrt() * PI / 180.0) < 1e-4);
        assert_eq!(rw.unit, "rad/s²/√Hz");
    }

    #[test]
    fn unit_forms_follow_hand_derived_conversions() {
        // Gyro: N = 1/60 deg/√s is 1 deg/√h (√3600 s = 60 √s); K = 1/216000 deg/s/√s is 1 deg/h/√h
        // (deg/s = 3600 deg/h, 1/√s = 60/√h); B = 1/3600 deg/s is 1 deg/h.
        let (n, b, k) = (1.0 / 60.0, 1.0 / 3600.0, 1.0 / 216_000.0);
        let curve = exact_curve(100.0, 40_000_000, |t| {
            n * n / t + FLICKER_AVAR * b * b + k * k * t / 3.0
        });
        let p = fit(&curve, Channel::Gy).unwrap();
        let rw = p.random_walk.as_ref().unwrap();
        assert_eq!(rw.estimate.unit, "deg/s/√Hz");
        assert!(rel(rw.forms["per_hour"].value, 1.0) < 1e-6);
        assert_eq!(rw.forms["per_hour"].unit, "deg/√h");
        // Per sample at 100 Hz: σ = density·√rate = 10 N deg/s.
        assert!(rel(rw.forms["per_sample"].value, 10.0 * n) < 1e-6);
        assert!(rel(p.kalibr.noise_density.as_ref().unwrap().value, n * PI / 180.0) < 1e-6);
        assert!(rel(p.bias_instability.as_ref().unwrap().forms["per_hour"].value, 1.0) < 1e-6);
        assert!(rel(p.rate_random_walk.as_ref().unwrap().forms["per_hour"].value, 1.0) < 1e-6);
        // Accel: 1e-4 g/√Hz = 9.80665e-4 m/s²/√Hz = 60 × that in m/s/√h.
        let curve = exact_curve(100.0, 2_000_000, |t| 1e-8 / t);
        let p = fit(&curve, Channel::Az).unwrap();
        let rw = p.random_walk.as_ref().unwrap();
        assert_eq!(rw.estimate.unit, "g/√Hz");
        assert!(rel(rw.forms["si"].value, 9.80665e-4) < 1e-6);
        assert!(rel(rw.forms["per_hour"].value, 9.80665e-4 * 60.0) < 1e-6);
        assert_eq!(rw.forms["per_hour"].unit, "m/s/√h");
        let json = serde_json::to_value(&p).unwrap();
        assert!(json["random_walk"]["value"].is_number() && json["fit"]["terms_kept"][0] == "random_walk");
        assert!(json.get("gauss_markov").is_none());
    }

    #[test]
    fn bad_curves_are_refused_with_the_reason() {
        let good = exact_curve(100.0, 100_000, |t| 1e-6 / t);
        let mut c = good.clone();
        c.kind = Deviation::Mdev;
        assert!(fit(&c, Channel::Gx)
            .unwrap_err()
            .to_string()
            .contains("overlapping Allan deviation"));
        let mut c = good.clone();
        c.points.truncate(2);
        let e = fit(&c, Channel::Gx).unwrap_err().to_string();
        assert!(e.contains("2 points") && e.contains("at least 3"), "{e}");
        let mut c = good.clone();
        c.points[3].dev = 0.0;
        let e = fit(&c, Channel::Ay).unwrap_err().to_string();
        assert!(
            e.contains("ay") && e.contains("τ = 0.08 s") && e.contains("not positive"),
            "{e}"
        );
    }

    /// White noise of density `density` plus a first-order Gauss–Markov process (AR(1) with φ = e^{−dt/T},
    /// started in its stationary distribution).
    fn white_plus_gm(seed: u64, rate_hz: f64, samples: usize, density: f64, sigma: f64, t_s: f64) -> Vec<f64> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let phi = (-1.0 / (rate_hz * t_s)).exp();
        let drive = sigma * (1.0 - phi * phi).sqrt();
        let white = density * rate_hz.sqrt();
        let mut x = sigma * rng.sample::<f64, _>(StandardNormal);
        (0..samples)
            .map(|_| {
                x = phi * x + drive * rng.sample::<f64, _>(StandardNormal);
                x + white * rng.sample::<f64, _>(StandardNormal)
            })
            .collect()
    }

    // The case: 100 Hz, T = 15 s, σ_GM = 0.005 deg/s, white 0.0015 deg/s/√Hz, 100 T = 1500 s.
    const RATE_HZ: f64 = 100.0;
    const T_S: f64 = 15.0;
    const SIGMA_GM: f64 = 0.005;
    const DENSITY: f64 = 0.0015;
    const SAMPLES: usize = (100.0 * T_S * RATE_HZ) as usize;

    /// Normalised errors (est − true)/σ of N, σ_GM and T for one seed.
    fn normalised_errors(seed: u64) -> [f64; 3] {
        let y = white_plus_gm(seed, RATE_HZ, SAMPLES, DENSITY, SIGMA_GM, T_S);
        let curve = allan::deviation(&y, RATE_HZ, &TauSpec::Octave, Deviation::Oadev).unwrap();
        let p = fit(&curve, Channel::Gx).unwrap();
        let rw = p.random_walk.as_ref().expect("white noise found").estimate.clone();
        let gm = p
            .gauss_markov
            .as_ref()
            .unwrap_or_else(|| panic!("seed {seed}: no GM in {:?}", p.fit));
        [
            (rw.value - DENSITY) / rw.sigma,
            (gm.sigma.estimate.value - SIGMA_GM) / gm.sigma.estimate.sigma,
            (gm.tau_s.value - T_S) / gm.tau_s.sigma,
        ]
    }

    #[test]
    fn white_and_gauss_markov_are_recovered_from_a_run_of_100_t() {
        for seed in [1, 2] {
            let y = white_plus_gm(seed, RATE_HZ, SAMPLES, DENSITY, SIGMA_GM, T_S);
            let curve = allan::deviation(&y, RATE_HZ, &TauSpec::Octave, Deviation::Oadev).unwrap();
            let p = fit(&curve, Channel::Gx).unwrap();
            assert!(p
                .bias_instability
                .as_ref()
                .unwrap()
                .method
                .as_deref()
                .unwrap()
                .starts_with("minimum"));
            // The requirement: the white noise density within 5 %.
            assert!(
                rel(p.random_walk.as_ref().unwrap().estimate.value, DENSITY) < 0.05,
                "{:?}",
                p.random_walk
            );
            // And each parameter within 3 of its stated σ.
            let z = normalised_errors(seed);
            assert!(z.iter().all(|z| z.abs() < 3.0), "seed {seed}: {z:?}, {:?}", p.fit);
        }
    }

    #[test]
    fn model_covariance_matches_monte_carlo_for_white_plus_gauss_markov() {
        // 400 seeded records: the sample covariance of σ̂² across them against the model's. The relative
        // standard error of a sample variance of 400 near-χ² values is ≈ √(2/400)·√(1 + κ/2) < 0.12 here,
        // and of a correlation ≈ (1 − ρ²)/√400 < 0.05; the tolerances are about three of those.
        let (rate, samples, density, sigma, t) = (10.0, 20_000, 0.01, 0.02, 5.0);
        let reps = 400;
        let curves: Vec<AllanCurve> = (0..reps)
            .map(|seed| {
                let y = white_plus_gm(1000 + seed, rate, samples, density, sigma, t);
                allan::deviation(&y, rate, &TauSpec::Octave, Deviation::Oadev).unwrap()
            })
            .collect();
        let k = curves[0].points.len();
        let coefs = [
            (TermKind::RandomWalk, density * density),
            (TermKind::GaussMarkov, sigma * sigma),
        ];
        let model = model_covariance(&curves[0], &coefs, t);
        let v: Vec<Vec<f64>> = curves
            .iter()
            .map(|c| c.points.iter().map(|p| p.dev * p.dev).collect())
            .collect();
        let mean: Vec<f64> = (0..k)
            .map(|i| v.iter().map(|r| r[i]).sum::<f64>() / reps as f64)
            .collect();
        let cov = |i: usize, j: usize| {
            v.iter().map(|r| (r[i] - mean[i]) * (r[j] - mean[j])).sum::<f64>() / (reps as f64 - 1.0)
        };
        for i in 0..k - 3 {
            let mc = cov(i, i);
            assert!(
                rel(model[(i, i)], mc) < 0.35,
                "τ = {}: var {} vs MC {mc}",
                curves[0].points[i].tau_s,
                model[(i, i)]
            );
            let rho_model = model[(i, i + 1)] / (model[(i, i)] * model[(i + 1, i + 1)]).sqrt();
            let rho_mc = cov(i, i + 1) / (mc * cov(i + 1, i + 1)).sqrt();
            assert!(
                (rho_model - rho_mc).abs() < 0.15,
                "τ = {}: ρ {rho_model} vs MC {rho_mc}",
                curves[0].points[i].tau_s
            );
        }
    }

    #[test]
    #[ignore = "60 seeded runs (~5 s); run with --ignored"]
    fn white_noise_alone_is_mostly_fitted_by_one_term_with_an_honest_sigma() {
        // Term selection should rarely invent terms in pure white noise, and N's σ should be honest.
        let mut z = Vec::new();
        let mut extra = 0;
        for seed in 300..360 {
            let y = white_plus_gm(seed, RATE_HZ, SAMPLES, DENSITY, 0.0, T_S);
            let curve = allan::deviation(&y, RATE_HZ, &TauSpec::Octave, Deviation::Oadev).unwrap();
            let p = fit(&curve, Channel::Gx).unwrap();
            let rw = p.random_walk.as_ref().unwrap().estimate.clone();
            z.push((rw.value - DENSITY) / rw.sigma);
            extra += usize::from(p.fit.terms_kept.len() > 1);
        }
        let rms = (z.iter().map(|z| z * z).sum::<f64>() / z.len() as f64).sqrt();
        eprintln!("white only: RMS of N's normalised errors {rms:.3}, extra terms in {extra} of 60");
        assert!((0.6..=1.6).contains(&rms), "RMS {rms}");
        // A BIC-level selection admits a spurious term now and then (each test at ln n ≈ 2.8 on χ²₁ is
        // ~5–10 %, over five candidate terms); a fifth of the runs would mean a miscalibrated criterion.
        assert!(extra <= 12, "{extra} of 60 runs kept a spurious term");
    }

    #[test]
    #[ignore = "60 seeded runs (~8 s); run with --ignored"]
    fn stated_uncertainties_are_honest_over_seeds() {
        // If the σ are honest, each normalised error is ~N(0, 1): over 60 seeds the RMS has a sampling
        // spread of about 1/√120 ≈ 0.09, so [0.6, 1.6] fails only for a real mis-statement.
        let z: Vec<[f64; 3]> = (100..160).map(normalised_errors).collect();
        for (k, name) in ["N", "σ_GM", "T"].iter().enumerate() {
            let rms = (z.iter().map(|z| z[k] * z[k]).sum::<f64>() / z.len() as f64).sqrt();
            let mean = z.iter().map(|z| z[k]).sum::<f64>() / z.len() as f64;
            eprintln!("{name}: RMS of normalised errors {rms:.3}, mean {mean:.3}");
            assert!((0.6..=1.6).contains(&rms), "{name}: RMS {rms}");
        }
    }
}
