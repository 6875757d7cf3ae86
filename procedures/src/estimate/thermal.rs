//! The thermal fit: every calibration parameter as a polynomial in IMU temperature, from one calibration
//! per temperature (a soak set point, or a temperature bin of a ramp), with its order chosen by the data.
//!
//! For each parameter `p` (by its [`Calibration::named_values`] name, so its unit is in its name):
//!
//! ```text
//! p(T) = Σ_{k=0..order} c_k · (T − T_ref)^k        c_k in unit/°C^k, T the IMU temperature in °C
//! ```
//!
//! - **Fit**: weighted least squares over the temperatures, weights 1/σ² from each calibration's `sigma`
//!   (the per-temperature fit's own 1σ). A calibration without `sigma`, or with no σ for one of its
//!   parameters, is an error: without σ there are no weights and no χ², so neither the order test nor
//!   the coefficients' σ would mean anything.
//! - **Order**: every order from 0 to 3 is fitted and scored by BIC = χ² + (order+1)·ln n (BIC with known
//!   variance). The polynomial carried is not the lowest-BIC order's alone but the average of all of them,
//!   each weighted by exp(−BIC/2) ([`average_orders`], which says why): where the data decide, the average
//!   is the winner; where they cannot tell a small term from none, both are in it and σ carries the
//!   difference. `order_choice` gives the most probable order, the weights, whether the data told the
//!   orders apart and the share of the variance that not knowing the order adds. An order needs at least
//!   order+2 temperatures, so that one degree of freedom is left to judge it by: with fewer the highest
//!   order considered is capped, and the parameter's `order_capped` says so.
//! - **Covariance** of each order's coefficients: `(AᵀWA)⁻¹`, multiplied by the most probable order's
//!   reduced χ² when that exceeds 1 (one estimate for all orders: they describe the same points, and the
//!   highest order's own χ² has one or two degrees of freedom). A reduced χ² above 1 says the points
//!   scatter more than their σ (thermal hysteresis, a bias that wandered between set points, a model order
//!   too low): the coefficients are then known only as well as the scatter allows. Below 1 the stated σ
//!   is kept: with a handful of degrees of freedom a small χ² is mostly luck, and shrinking σ by it would
//!   claim a precision the calibrations do not have. The average's covariance is the weighted mean of the
//!   orders' plus the weighted spread between them.
//! - **Fixed parameters**: a parameter with σ 0 and the same value at every temperature was held fixed by
//!   the per-temperature fits (a term the procedure does not estimate); it is carried as a constant,
//!   `fixed: true`. σ 0 anywhere else is an error (it would weight infinitely).
//! - **Range**: [`ThermalCalibration::at`] refuses a temperature outside the temperatures seen
//!   (`valid_range_c`): a cubic outside its data can go anywhere. [`ThermalCalibration::at_clamped`]
//!   accepts up to a stated margin beyond the range and evaluates at the range's end there, saying so.
//!
//! The polynomials are fitted in `(T − T_ref)/h` (h the largest |T − T_ref| seen), which keeps the design
//! matrix well conditioned, and converted back to per-°C^k coefficients exactly.

use crate::model::{Calibration, Sigma};
use crate::{Error, Result};
use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

/// The highest polynomial order the fit considers.
pub const MAX_ORDER: usize = 3;
/// The reference temperature when none is given and it lies within the temperatures seen, °C.
pub const DEFAULT_REFERENCE_TEMP_C: f64 = 25.0;
/// Two temperatures closer than this are the same temperature, °C.
pub const DUPLICATE_TOLERANCE_C: f64 = 1e-6;

/// How to fit.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ThermalOptions {
    /// T_ref, °C. Default: 25 °C when within the temperatures seen, else the middle of their range.
    #[serde(default)]
    pub reference_temp_c: Option<f64>,
    /// The highest order considered, 0..=3 (default 3).
    #[serde(default = "default_max_order")]
    pub max_order: usize,
}

fn default_max_order() -> usize {
    MAX_ORDER
}

impl Default for ThermalOptions {
    fn default() -> Self {
        ThermalOptions {
            reference_temp_c: None,
            max_order: MAX_ORDER,
        }
    }
}

/// One order the fit considered.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OrderScore {
    pub order: usize,
    /// χ² of the residuals under the calibrations' σ.
    pub chi2: f64,
    /// χ² + (order+1)·ln n.
    pub bic: f64,
}

/// How a parameter's orders were weighed against each other.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OrderChoice {
    /// The order of lowest BIC.
    pub most_probable: usize,
    /// Each order's weight in the average, exp(−BIC/2) normalised, order 0 first.
    pub weights: Vec<f64>,
    /// Whether the data tell the orders apart: the most probable order carries at least
    /// [`DISTINGUISHED_WEIGHT`] of the weight.
    pub distinguished: bool,
    /// The share of the variance, summed over the temperatures fitted, that comes from the spread between
    /// the orders rather than from within each: what not knowing the order costs (0 when the data decide).
    pub variance_share: f64,
}

/// The weight above which the most probable order counts as told apart from the others.
pub const DISTINGUISHED_WEIGHT: f64 = 0.95;

/// One parameter's polynomial.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ThermalParameter {
    /// The [`Calibration::named_values`] name, e.g. `accelerometer.bias_mg.x`.
    pub name: String,
    /// The order of the polynomial carried: the highest order considered, since every order the data
    /// cannot rule out is in the average (`order_choice`).
    pub order: usize,
    /// c_0..c_order: the parameter's unit per °C^k (`accelerometer.bias_mg.x`: mg, mg/°C, mg/°C², mg/°C³).
    /// The weighted average of the orders' polynomials; zero-padded above an order's own.
    pub coefficients: Vec<f64>,
    /// Their 1σ, the square roots of the covariance's diagonal.
    pub sigma: Vec<f64>,
    /// The coefficients' covariance, row by row, (order+1)²: within each order (each order's `(AᵀWA)⁻¹`
    /// scaled by `covariance_scale`) plus the spread between the orders, weighted.
    pub covariance: Vec<Vec<f64>>,
    /// χ² of the most probable order's residuals under the calibrations' σ, and its degrees of freedom.
    pub chi2: f64,
    pub dof: usize,
    /// χ²/dof of the most probable order (0 for a fixed parameter).
    pub reduced_chi2: f64,
    /// What every order's covariance was multiplied by: max(1, the most probable order's reduced χ²).
    pub covariance_scale: f64,
    /// The highest order considered.
    pub max_order: usize,
    /// Every order considered, with its χ² and BIC.
    pub orders: Vec<OrderScore>,
    /// How the orders were weighed; absent for a fixed parameter (and in files written before the orders
    /// were averaged, whose polynomial is the lowest-BIC order's alone).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub order_choice: Option<OrderChoice>,
    /// Why `max_order` is below the one asked for; absent when it is not.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub order_capped: Option<String>,
    /// Held fixed by every per-temperature fit (σ 0, one value): a constant, not fitted.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub fixed: bool,
}

impl ThermalParameter {
    /// The polynomial at `temp_c` (no range check), by Horner's rule.
    pub fn value_at(&self, reference_temp_c: f64, temp_c: f64) -> f64 {
        let d = temp_c - reference_temp_c;
        self.coefficients.iter().rev().fold(0.0, |acc, c| acc * d + c)
    }

    /// The 1σ of [`value_at`](Self::value_at) from the coefficients' covariance: √(pᵀ C p), p = (1, d, d², …).
    pub fn sigma_at(&self, reference_temp_c: f64, temp_c: f64) -> f64 {
        let d = temp_c - reference_temp_c;
        let p: Vec<f64> = (0..self.coefficients.len()).map(|k| d.powi(k as i32)).collect();
        let mut v = 0.0;
        for (i, row) in self.covariance.iter().enumerate() {
            for (j, c) in row.iter().enumerate() {
                v += p[i] * c * p[j];
            }
        }
        v.max(0.0).sqrt()
    }
}

/// Every parameter as a polynomial in IMU temperature: the thermal calibration JSON.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ThermalCalibration {
    /// T_ref, °C: the coefficients are per °C^k of T − T_ref.
    pub reference_temp_c: f64,
    /// The lowest and highest temperature seen, °C: where the polynomials hold.
    pub valid_range_c: [f64; 2],
    /// The temperatures of the calibrations fitted, °C, as given.
    pub temperatures_c: Vec<f64>,
    pub parameters: Vec<ThermalParameter>,
}

/// A polynomial fitted at one order.
#[derive(Debug, Clone, PartialEq)]
pub struct PolynomialFit {
    /// c_k per °C^k of T − T_ref.
    pub coefficients: Vec<f64>,
    /// `(AᵀWA)⁻¹` times `covariance_scale`.
    pub covariance: DMatrix<f64>,
    pub chi2: f64,
    pub dof: usize,
    /// max(1, χ²/dof); 1 when dof is 0.
    pub covariance_scale: f64,
}

/// Weighted least squares of `values` (1σ `sigmas`, all positive) against a polynomial of `order` in
/// `T − reference_temp_c`. Needs more distinct temperatures than `order`.
pub fn fit_polynomial(
    temps_c: &[f64],
    values: &[f64],
    sigmas: &[f64],
    reference_temp_c: f64,
    order: usize,
) -> Result<PolynomialFit> {
    let n = temps_c.len();
    let p = order + 1;
    if values.len() != n || sigmas.len() != n {
        return Err(Error::Fit(format!(
            "thermal: {n} temperatures, {} values and {} σ: they must be as many",
            values.len(),
            sigmas.len()
        )));
    }
    if n < p {
        return Err(Error::Fit(format!(
            "thermal: order {order} needs at least {p} temperatures, got {n}"
        )));
    }
    if let Some(i) = sigmas.iter().position(|s| !(s.is_finite() && *s > 0.0)) {
        return Err(Error::Fit(format!(
            "thermal: σ {} at {} °C is not a positive number",
            sigmas[i], temps_c[i]
        )));
    }
    let h = temps_c
        .iter()
        .map(|t| (t - reference_temp_c).abs())
        .fold(0.0, f64::max)
        .max(1.0);
    let a = DMatrix::from_fn(n, p, |i, k| {
        ((temps_c[i] - reference_temp_c) / h).powi(k as i32) / sigmas[i]
    });
    let b = DVector::from_fn(n, |i, _| values[i] / sigmas[i]);
    let svd = a.clone().svd(true, true);
    let s = &svd.singular_values;
    let (s_max, s_min) = (s.max(), s.min());
    if s_min.is_nan() || s_min <= 1e-12 * s_max {
        return Err(Error::Fit(format!(
            "thermal: order {order} is not determined by the temperatures {temps_c:?} (the design is singular)"
        )));
    }
    let x = svd
        .solve(&b, 0.0)
        .map_err(|e| Error::Fit(format!("thermal: least squares failed: {e}")))?;
    let v_t = svd
        .v_t
        .as_ref()
        .ok_or_else(|| Error::Fit("thermal: SVD without V".into()))?;
    let inv_s2 = DMatrix::from_diagonal(&s.map(|v| 1.0 / (v * v)));
    let cov_u = v_t.transpose() * inv_s2 * v_t;
    let chi2 = (&a * &x - &b).norm_squared();
    let dof = n - p;
    let covariance_scale = if dof > 0 { (chi2 / dof as f64).max(1.0) } else { 1.0 };
    let hk = |k: usize| h.powi(k as i32);
    Ok(PolynomialFit {
        coefficients: (0..p).map(|k| x[k] / hk(k)).collect(),
        covariance: DMatrix::from_fn(p, p, |i, j| cov_u[(i, j)] / (hk(i) * hk(j)) * covariance_scale),
        chi2,
        dof,
        covariance_scale,
    })
}

/// One parameter's polynomial averaged over the orders 0..=`max_order`, each weighted by exp(−BIC/2): the
/// coefficients are the weighted mean (orders zero-padded to `max_order`), and the covariance is the
/// weighted mean of the orders' own plus the weighted spread of their coefficients about the mean, so
/// that σ at any temperature is √(Σ w_k (σ_k(T)² + (p_k(T) − p̄(T))²)). `name` and `order_capped` are
/// left empty for the caller.
///
/// Why average rather than keep the lowest BIC: a term the data cannot tell from zero but that is really
/// there is dropped by the selection, and the selected polynomial is then biased by it while its σ says
/// nothing of it. Over single terms of every order hidden at 0.5 to 6σ at the range's end, five
/// temperatures, the selected order's errors reach 1.45σ RMS with 5 % beyond 3σ; the average's stay within
/// 0.87–1.06σ RMS with at most 0.7 % beyond 3σ (`tests::sigma_covers_a_term_the_data_can_hardly_see`).
/// Fitting always at the highest order would be as honest but needlessly wide where the data are simple:
/// σ 1.04 of one point's against the average's 0.75 for a constant parameter.
pub fn average_orders(
    temps_c: &[f64],
    values: &[f64],
    sigmas: &[f64],
    reference_temp_c: f64,
    max_order: usize,
) -> Result<ThermalParameter> {
    let fits: Vec<PolynomialFit> = (0..=max_order)
        .map(|k| fit_polynomial(temps_c, values, sigmas, reference_temp_c, k))
        .collect::<Result<_>>()?;
    let ln_n = (temps_c.len() as f64).ln();
    let orders: Vec<OrderScore> = fits
        .iter()
        .enumerate()
        .map(|(k, f)| OrderScore {
            order: k,
            chi2: f.chi2,
            bic: f.chi2 + (k + 1) as f64 * ln_n,
        })
        .collect();
    // The first minimum: a tie goes to the lower order.
    let best = orders
        .iter()
        .enumerate()
        .fold(0, |b, (k, o)| if o.bic < orders[b].bic { k } else { b });
    let raw: Vec<f64> = orders
        .iter()
        .map(|o| (-(o.bic - orders[best].bic) / 2.0).exp())
        .collect();
    let total: f64 = raw.iter().sum();
    let weights: Vec<f64> = raw.iter().map(|w| w / total).collect();
    let p = max_order + 1;
    let padded = |f: &PolynomialFit| DVector::from_fn(p, |k, _| f.coefficients.get(k).copied().unwrap_or(0.0));
    let mean = fits
        .iter()
        .zip(&weights)
        .fold(DVector::zeros(p), |m, (f, w)| m + padded(f) * *w);
    // One estimate of how much the points scatter beyond their σ, the most probable order's max(1, χ²/dof),
    // scales every order's (AᵀWA)⁻¹: the orders describe the same points, and the highest order's own
    // reduced χ² rests on one or two degrees of freedom, which is mostly noise.
    let likeliest = &fits[best];
    let scale = likeliest.covariance_scale;
    let (mut within, mut between) = (DMatrix::zeros(p, p), DMatrix::zeros(p, p));
    for (f, w) in fits.iter().zip(&weights) {
        let q = f.covariance.nrows();
        let mut own = within.view_mut((0, 0), (q, q));
        own += &f.covariance * (*w * scale / f.covariance_scale);
        let d = padded(f) - &mean;
        between += &d * d.transpose() * *w;
    }
    let covariance = &within + &between;
    // The share of the variance the order choice adds, over the temperatures fitted.
    let at = |c: &DMatrix<f64>| -> f64 {
        temps_c
            .iter()
            .map(|t| {
                let v = DVector::from_fn(p, |k, _| (t - reference_temp_c).powi(k as i32));
                (v.transpose() * c * &v)[0]
            })
            .sum()
    };
    let total_var = at(&covariance);
    let variance_share = if total_var > 0.0 {
        (at(&between) / total_var).clamp(0.0, 1.0)
    } else {
        0.0
    };
    Ok(ThermalParameter {
        name: String::new(),
        order: max_order,
        coefficients: mean.iter().copied().collect(),
        sigma: (0..p).map(|k| covariance[(k, k)].max(0.0).sqrt()).collect(),
        covariance: (0..p).map(|i| (0..p).map(|j| covariance[(i, j)]).collect()).collect(),
        chi2: likeliest.chi2,
        dof: likeliest.dof,
        reduced_chi2: likeliest.chi2 / likeliest.dof as f64,
        covariance_scale: scale,
        max_order,
        orders,
        order_choice: Some(OrderChoice {
            most_probable: best,
            distinguished: weights[best] >= DISTINGUISHED_WEIGHT,
            weights,
            variance_share,
        }),
        order_capped: None,
        fixed: false,
    })
}

/// One parameter across the temperatures, checked.
struct Series {
    name: String,
    values: Vec<f64>,
    sigmas: Vec<f64>,
}

fn point_label(points: &[(f64, Calibration)], i: usize) -> String {
    format!("calibration {i} ({} °C)", points[i].0)
}

/// The σ of every named parameter of a calibration, by name.
fn sigma_values(s: &Sigma) -> Vec<(String, f64)> {
    s.as_calibration().named_values()
}

/// Checks the points and lays them out per parameter.
fn series(points: &[(f64, Calibration)]) -> Result<Vec<Series>> {
    if points.len() < 2 {
        return Err(Error::Fit(format!(
            "thermal: {} calibration(s) given: a temperature dependence needs calibrations at two temperatures at \
             least (four or more to test up to a cubic)",
            points.len()
        )));
    }
    for (i, (t, _)) in points.iter().enumerate() {
        if !t.is_finite() {
            return Err(Error::Fit(format!(
                "thermal: calibration {i} has temperature {t}: it must be a finite number of °C"
            )));
        }
    }
    let mut order: Vec<usize> = (0..points.len()).collect();
    order.sort_by(|&a, &b| points[a].0.total_cmp(&points[b].0));
    for w in order.windows(2) {
        if (points[w[1]].0 - points[w[0]].0).abs() < DUPLICATE_TOLERANCE_C {
            let (a, b) = (w[0].min(w[1]), w[0].max(w[1]));
            return Err(Error::Fit(format!(
                "thermal: calibrations {a} and {b} are both at {} °C: give one calibration per temperature (a set point \
                 visited twice has two measured mean temperatures; the same data passed twice would halve its σ)",
                points[a].0
            )));
        }
    }
    let names: Vec<String> = points[0].1.named_values().into_iter().map(|(n, _)| n).collect();
    let mut out: Vec<Series> = names
        .iter()
        .map(|n| Series {
            name: n.clone(),
            values: Vec::with_capacity(points.len()),
            sigmas: Vec::with_capacity(points.len()),
        })
        .collect();
    for (i, (_, cal)) in points.iter().enumerate() {
        let nv = cal.named_values();
        let these: Vec<&String> = nv.iter().map(|(n, _)| n).collect();
        if these.len() != names.len() || these.iter().zip(&names).any(|(a, b)| *a != b) {
            let extra = these.iter().find(|n| !names.contains(n));
            let missing = names.iter().find(|n| !these.contains(n));
            let what = match (extra, missing) {
                (Some(e), _) => format!("has {e}, which calibration 0 has not"),
                (None, Some(m)) => format!("has no {m}, which calibration 0 has"),
                (None, None) => "has its parameters in another order".to_string(),
            };
            return Err(Error::Fit(format!(
                "thermal: {} {what} ({} parameters against {}): every calibration must carry the same parameters \
                 (fit them with the same --terms)",
                point_label(points, i),
                these.len(),
                names.len()
            )));
        }
        let sigma = cal.sigma.as_ref().ok_or_else(|| {
            Error::Fit(format!(
                "thermal: {} has no \"sigma\": the thermal fit weights each temperature by 1/σ² and needs every \
                 calibration's uncertainties",
                point_label(points, i)
            ))
        })?;
        let sv = sigma_values(sigma);
        for (k, (name, v)) in nv.iter().enumerate() {
            let s = sv.iter().find(|(n, _)| n == name).map(|(_, s)| *s).ok_or_else(|| {
                Error::Fit(format!(
                    "thermal: {} has {name} but no σ for it in its \"sigma\"",
                    point_label(points, i)
                ))
            })?;
            if !v.is_finite() {
                return Err(Error::Fit(format!(
                    "thermal: {} has {name} = {v}",
                    point_label(points, i)
                )));
            }
            if !(s.is_finite() && s >= 0.0) {
                return Err(Error::Fit(format!(
                    "thermal: {} has σ {s} for {name}: it must be a non-negative number",
                    point_label(points, i)
                )));
            }
            out[k].values.push(*v);
            out[k].sigmas.push(s);
        }
    }
    Ok(out)
}

/// Fits every parameter of `points` (temperature in °C, the calibration there with its σ) as a polynomial
/// in temperature; see the module documentation.
pub fn fit_thermal(points: &[(f64, Calibration)], opts: &ThermalOptions) -> Result<ThermalCalibration> {
    if opts.max_order > MAX_ORDER {
        return Err(Error::Fit(format!(
            "thermal: max_order {} asked for: the fit considers orders 0..={MAX_ORDER}",
            opts.max_order
        )));
    }
    let data = series(points)?;
    let temps: Vec<f64> = points.iter().map(|(t, _)| *t).collect();
    let lo = temps.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = temps.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let t_ref = match opts.reference_temp_c {
        Some(t) if !t.is_finite() => {
            return Err(Error::Fit(format!(
                "thermal: reference temperature {t} °C is not a number"
            )))
        }
        Some(t) => t,
        None if (lo..=hi).contains(&DEFAULT_REFERENCE_TEMP_C) => DEFAULT_REFERENCE_TEMP_C,
        None => 0.5 * (lo + hi),
    };
    let n = temps.len();
    // An order needs order+2 temperatures: one degree of freedom left to judge it by.
    let max_order = opts.max_order.min(n - 2);
    let order_capped = (max_order < opts.max_order).then(|| {
        format!(
            "{n} temperatures: order {} needs {} (order + 2, one degree of freedom to judge it), so orders up to \
             {max_order} were considered",
            max_order + 1,
            max_order + 3
        )
    });
    let mut parameters = Vec::with_capacity(data.len());
    for s in &data {
        let zero = s.sigmas.iter().filter(|v| **v == 0.0).count();
        if zero == n {
            if let Some(i) = s.values.iter().position(|v| *v != s.values[0]) {
                return Err(Error::Fit(format!(
                    "thermal: {} has σ 0 at every temperature but changes from {} to {} at {}: a parameter held \
                     fixed must have one value, a fitted one needs its σ",
                    s.name,
                    s.values[0],
                    s.values[i],
                    point_label(points, i)
                )));
            }
            parameters.push(ThermalParameter {
                name: s.name.clone(),
                order: 0,
                coefficients: vec![s.values[0]],
                sigma: vec![0.0],
                covariance: vec![vec![0.0]],
                chi2: 0.0,
                dof: 0,
                reduced_chi2: 0.0,
                covariance_scale: 1.0,
                max_order: 0,
                orders: Vec::new(),
                order_choice: None,
                order_capped: None,
                fixed: true,
            });
            continue;
        }
        if zero > 0 {
            let i = s.sigmas.iter().position(|v| *v == 0.0).unwrap_or(0);
            return Err(Error::Fit(format!(
                "thermal: {} has σ 0 for {} but not at every temperature: a zero σ would weight that point \
                 infinitely",
                point_label(points, i),
                s.name
            )));
        }
        let fitted = average_orders(&temps, &s.values, &s.sigmas, t_ref, max_order)
            .map_err(|e| Error::Fit(format!("thermal: {}: {e}", s.name)))?;
        parameters.push(ThermalParameter {
            name: s.name.clone(),
            order_capped: order_capped.clone(),
            ..fitted
        });
    }
    Ok(ThermalCalibration {
        reference_temp_c: t_ref,
        valid_range_c: [lo, hi],
        temperatures_c: temps,
        parameters,
    })
}

impl ThermalCalibration {
    /// Checks a thermal calibration read from a file: shapes, numbers, names, range.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Analysis(format!("thermal calibration: {m}")));
        let [lo, hi] = self.valid_range_c;
        if !(self.reference_temp_c.is_finite() && lo.is_finite() && hi.is_finite() && lo <= hi) {
            return bad(format!(
                "reference_temp_c {} and valid_range_c [{lo}, {hi}] must be finite with the range's low end first",
                self.reference_temp_c
            ));
        }
        if self.parameters.is_empty() {
            return bad("no parameters".into());
        }
        let mut probe = Calibration::default();
        for (i, p) in self.parameters.iter().enumerate() {
            let here = format!("parameters[{i}] ({})", p.name);
            probe
                .set_named(&p.name, 0.0)
                .or_else(|e| bad(format!("parameters[{i}]: {e}")))?;
            if self.parameters[..i].iter().any(|q| q.name == p.name) {
                return bad(format!("{here} appears twice"));
            }
            let n = p.order + 1;
            if p.order > MAX_ORDER || p.coefficients.len() != n || p.sigma.len() != n {
                return bad(format!(
                    "{here}: order {} needs {n} coefficients and σ (order ≤ {MAX_ORDER}), got {} and {}",
                    p.order,
                    p.coefficients.len(),
                    p.sigma.len()
                ));
            }
            if p.covariance.len() != n || p.covariance.iter().any(|r| r.len() != n) {
                return bad(format!("{here}: the covariance must be {n}×{n}"));
            }
            let finite = p
                .coefficients
                .iter()
                .chain(&p.sigma)
                .chain(p.covariance.iter().flatten())
                .all(|v| v.is_finite());
            if !finite {
                return bad(format!("{here}: a coefficient, σ or covariance is not a finite number"));
            }
        }
        Ok(())
    }

    /// The parameter named `name`.
    pub fn parameter(&self, name: &str) -> Option<&ThermalParameter> {
        self.parameters.iter().find(|p| p.name == name)
    }

    /// The calibration at `temp_c`, with σ from the coefficients' covariance. A temperature outside
    /// `valid_range_c` is an error: the polynomials are not known to hold there.
    pub fn at(&self, temp_c: f64) -> Result<Calibration> {
        let [lo, hi] = self.valid_range_c;
        if !(temp_c >= lo && temp_c <= hi) {
            return Err(Error::Analysis(format!(
                "thermal calibration: {temp_c} °C is outside its valid range {lo} .. {hi} °C (the temperatures it was \
                 fitted over); compensating there would extrapolate the polynomials"
            )));
        }
        self.evaluate(temp_c)
    }

    /// [`at`](Self::at), but a temperature up to `margin_c` beyond the range is evaluated at the range's
    /// nearer end. Returns the calibration and the temperature it was evaluated at when that was clamped.
    pub fn at_clamped(&self, temp_c: f64, margin_c: f64) -> Result<(Calibration, Option<f64>)> {
        let [lo, hi] = self.valid_range_c;
        if !(margin_c.is_finite() && margin_c >= 0.0) {
            return Err(Error::Analysis(format!(
                "thermal calibration: margin {margin_c} °C must be a non-negative number"
            )));
        }
        if !(temp_c >= lo - margin_c && temp_c <= hi + margin_c) {
            return Err(Error::Analysis(format!(
                "thermal calibration: {temp_c} °C is more than {margin_c} °C outside its valid range {lo} .. {hi} °C"
            )));
        }
        let t = temp_c.clamp(lo, hi);
        Ok((self.evaluate(t)?, (t != temp_c).then_some(t)))
    }

    fn evaluate(&self, temp_c: f64) -> Result<Calibration> {
        let mut cal = Calibration::default();
        let mut sigma = Calibration::default();
        for p in &self.parameters {
            let named = |c: &mut Calibration, v: f64| {
                c.set_named(&p.name, v)
                    .map_err(|e| Error::Analysis(format!("thermal calibration: {e}")))
            };
            named(&mut cal, p.value_at(self.reference_temp_c, temp_c))?;
            named(&mut sigma, p.sigma_at(self.reference_temp_c, temp_c))?;
        }
        cal.sigma = Some(Sigma {
            accelerometer: sigma.accelerometer,
            gyroscope: sigma.gyroscope,
        });
        Ok(cal)
    }
}

/// What a single, temperature-independent calibration is taken to be in the before/after comparison.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Baseline {
    /// Per parameter, the σ-weighted mean over the temperatures (unweighted where σ is 0).
    WeightedMean,
    /// The calibration at the temperature nearest the thermal calibration's T_ref: one room-temperature
    /// calibration, as without a chamber.
    NearestToReference,
}

/// One parameter's spread about the baseline (before) and about its polynomial (after), over the
/// temperatures, in its own unit.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ParameterSpread {
    pub name: String,
    pub rms_before: f64,
    pub rms_after: f64,
    pub max_abs_before: f64,
    pub max_abs_after: f64,
}

/// The same over a group of parameters (`accelerometer.bias_mg`: x, y, z).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GroupSpread {
    /// The parameters' name without the axis: its unit is in it.
    pub group: String,
    pub parameters: usize,
    pub rms_before: f64,
    pub rms_after: f64,
    /// rms_before / rms_after; absent when rms_after is 0.
    pub reduction: Option<f64>,
}

/// The spread of each parameter across temperature before and after the thermal model.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TemperatureResiduals {
    pub baseline: Baseline,
    /// The temperature of the baseline calibration (for [`Baseline::NearestToReference`]).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub baseline_temp_c: Option<f64>,
    pub temperatures_c: Vec<f64>,
    pub parameters: Vec<ParameterSpread>,
    pub groups: Vec<GroupSpread>,
}

/// Before/after: the spread of each parameter of `points` about a single calibration (`baseline`) and
/// about `thermal`'s polynomial, RMS and largest, per parameter and per group. The points are usually the
/// ones `thermal` was fitted to; they must lie within its valid range and carry its parameters.
pub fn residuals_across_temperature(
    points: &[(f64, Calibration)],
    thermal: &ThermalCalibration,
    baseline: Baseline,
) -> Result<TemperatureResiduals> {
    if points.is_empty() {
        return Err(Error::Analysis("thermal residuals: no calibrations given".into()));
    }
    let mut at_t = Vec::with_capacity(points.len());
    for (i, (t, cal)) in points.iter().enumerate() {
        let model = thermal
            .at(*t)
            .map_err(|e| Error::Analysis(format!("thermal residuals: calibration {i}: {e}")))?;
        let names: Vec<String> = cal.named_values().into_iter().map(|(n, _)| n).collect();
        for p in &thermal.parameters {
            if !names.contains(&p.name) {
                return Err(Error::Analysis(format!(
                    "thermal residuals: {} has no {}, which the thermal calibration has",
                    point_label(points, i),
                    p.name
                )));
            }
        }
        if let Some(n) = names.iter().find(|n| thermal.parameter(n).is_none()) {
            return Err(Error::Analysis(format!(
                "thermal residuals: {} has {n}, which the thermal calibration has not",
                point_label(points, i)
            )));
        }
        at_t.push(model);
    }
    let nearest = points
        .iter()
        .enumerate()
        .min_by(|a, b| {
            let d = |t: f64| (t - thermal.reference_temp_c).abs();
            d(a.1 .0).total_cmp(&d(b.1 .0))
        })
        .map(|(i, _)| i)
        .unwrap_or(0);
    let value = |c: &Calibration, name: &str| {
        c.named_values()
            .into_iter()
            .find(|(n, _)| n == name)
            .map_or(f64::NAN, |(_, v)| v)
    };
    let sigma_of = |c: &Calibration, name: &str| c.sigma.map_or(0.0, |s| value(&s.as_calibration(), name));
    let mut parameters = Vec::with_capacity(thermal.parameters.len());
    for p in &thermal.parameters {
        let values: Vec<f64> = points.iter().map(|(_, c)| value(c, &p.name)).collect();
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(Error::Analysis(format!(
                "thermal residuals: {} has {} = {}",
                point_label(points, i),
                p.name,
                values[i]
            )));
        }
        let base = match baseline {
            Baseline::NearestToReference => values[nearest],
            Baseline::WeightedMean => {
                let w: Vec<f64> = points.iter().map(|(_, c)| sigma_of(c, &p.name)).collect();
                if w.iter().all(|s| s.is_finite() && *s > 0.0) {
                    let (num, den) = values
                        .iter()
                        .zip(&w)
                        .fold((0.0, 0.0), |(a, b), (v, s)| (a + v / (s * s), b + 1.0 / (s * s)));
                    num / den
                } else {
                    values.iter().sum::<f64>() / values.len() as f64
                }
            }
        };
        let before: Vec<f64> = values.iter().map(|v| v - base).collect();
        let after: Vec<f64> = values.iter().zip(&at_t).map(|(v, m)| v - value(m, &p.name)).collect();
        let rms = |d: &[f64]| (d.iter().map(|x| x * x).sum::<f64>() / d.len() as f64).sqrt();
        let max_abs = |d: &[f64]| d.iter().fold(0.0f64, |m, x| m.max(x.abs()));
        parameters.push((
            ParameterSpread {
                name: p.name.clone(),
                rms_before: rms(&before),
                rms_after: rms(&after),
                max_abs_before: max_abs(&before),
                max_abs_after: max_abs(&after),
            },
            before,
            after,
        ));
    }
    let mut groups: Vec<(String, Vec<usize>)> = Vec::new();
    for (k, (s, _, _)) in parameters.iter().enumerate() {
        let group = crate::model::parameter_group(&s.name).to_string();
        match groups.iter_mut().find(|(g, _)| *g == group) {
            Some((_, members)) => members.push(k),
            None => groups.push((group, vec![k])),
        }
    }
    let groups = groups
        .into_iter()
        .map(|(group, members)| {
            let pooled = |which: usize| {
                let all: Vec<f64> = members
                    .iter()
                    .flat_map(|&k| if which == 0 { &parameters[k].1 } else { &parameters[k].2 })
                    .copied()
                    .collect();
                (all.iter().map(|x| x * x).sum::<f64>() / all.len() as f64).sqrt()
            };
            let (rms_before, rms_after) = (pooled(0), pooled(1));
            GroupSpread {
                group,
                parameters: members.len(),
                rms_before,
                rms_after,
                reduction: (rms_after > 0.0).then(|| rms_before / rms_after),
            }
        })
        .collect();
    Ok(TemperatureResiduals {
        baseline,
        baseline_temp_c: (baseline == Baseline::NearestToReference).then(|| points[nearest].0),
        temperatures_c: points.iter().map(|(t, _)| *t).collect(),
        parameters: parameters.into_iter().map(|(s, _, _)| s).collect(),
        groups,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::StandardNormal;

    const T_REF: f64 = 25.0;

    /// A known polynomial per parameter: the constant term from thesis Table 6, the true order cycling
    /// 0, 1, 2, 3 over the parameters, the highest term worth 12σ at the range's end (60 °C from T_ref), and
    /// the σ of a typical per-temperature calibration.
    struct Truth {
        name: String,
        coefficients: Vec<f64>,
        sigma: f64,
    }

    fn sigma_for(name: &str) -> f64 {
        match name.rsplit_once('.').map_or(name, |(g, _)| g) {
            "accelerometer.bias_mg" => 0.05,
            "accelerometer.scale_factor_ppm" => 30.0,
            "gyroscope.bias_dps" => 0.002,
            "gyroscope.scale_factor_ppm" => 50.0,
            "gyroscope.g_sensitivity_dps_per_g" => 0.002,
            _ => 0.05, // misalignment, mrad
        }
    }

    fn truths() -> Vec<Truth> {
        Calibration::thesis_table6()
            .named_values()
            .into_iter()
            .enumerate()
            .map(|(k, (name, c0))| {
                let order = k % 4;
                let sigma = sigma_for(&name);
                let sign = if k % 3 == 0 { -1.0 } else { 1.0 };
                let mut coefficients = vec![c0];
                for j in 1..=order {
                    let size = if j == order { 12.0 } else { 8.0 };
                    coefficients.push(sign * size * sigma / 60f64.powi(j as i32));
                }
                Truth {
                    name,
                    coefficients,
                    sigma,
                }
            })
            .collect()
    }

    /// The truth at a temperature, summed term by term.
    fn truth_at(t: &Truth, temp_c: f64) -> f64 {
        t.coefficients
            .iter()
            .enumerate()
            .map(|(k, c)| c * (temp_c - T_REF).powi(k as i32))
            .sum()
    }

    /// Soak set points −40 .. 85 °C in steps of 12.5, the inner ones measured up to 0.25 °C off.
    fn temperatures(rng: &mut ChaCha8Rng) -> Vec<f64> {
        (0..=10)
            .map(|i| {
                let t = -40.0 + 12.5 * i as f64;
                if i == 0 || i == 10 {
                    t
                } else {
                    t + rng.random_range(-0.25..0.25)
                }
            })
            .collect()
    }

    /// One calibration per temperature: the truth plus Gaussian noise of the stated σ, σ attached.
    fn points(truths: &[Truth], temps: &[f64], rng: &mut ChaCha8Rng) -> Vec<(f64, Calibration)> {
        temps
            .iter()
            .map(|&t| {
                let mut cal = Calibration::default();
                let mut sigma = Calibration::default();
                for tr in truths {
                    let noise: f64 = rng.sample(StandardNormal);
                    cal.set_named(&tr.name, truth_at(tr, t) + tr.sigma * noise).unwrap();
                    sigma.set_named(&tr.name, tr.sigma).unwrap();
                }
                cal.sigma = Some(Sigma {
                    accelerometer: sigma.accelerometer,
                    gyroscope: sigma.gyroscope,
                });
                (t, cal)
            })
            .collect()
    }

    fn rms(v: &[f64]) -> f64 {
        (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt()
    }

    #[test]
    fn coefficients_are_recovered_within_3_sigma_and_bic_finds_the_true_order() {
        let truths = truths();
        let seeds = 400;
        let (mut inside, mut total) = (0usize, 0usize);
        let mut right = [0usize; 4];
        let mut tried = [0usize; 4];
        for seed in 0..seeds {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let temps = temperatures(&mut rng);
            let th = fit_thermal(&points(&truths, &temps, &mut rng), &ThermalOptions::default()).unwrap();
            assert_eq!(th.reference_temp_c, T_REF);
            assert_eq!(th.valid_range_c, [-40.0, 85.0]);
            for tr in &truths {
                let p = th.parameter(&tr.name).unwrap();
                let true_order = tr.coefficients.len() - 1;
                tried[true_order] += 1;
                let choice = p.order_choice.as_ref().unwrap();
                let best = choice.most_probable;
                right[true_order] += usize::from(best == true_order);
                assert_eq!(p.orders.len(), 4);
                assert_eq!(p.order, 3, "the average carries every order considered");
                assert!(p.orders.iter().all(|o| o.bic >= p.orders[best].bic));
                assert!((choice.weights.iter().sum::<f64>() - 1.0).abs() < 1e-12);
                assert!(choice.weights.iter().all(|w| *w <= choice.weights[best]));
                for k in 0..=3 {
                    total += 1;
                    let truth = tr.coefficients.get(k).copied().unwrap_or(0.0);
                    if (p.coefficients[k] - truth).abs() <= 3.0 * p.sigma[k] {
                        inside += 1;
                    }
                }
            }
        }
        let within = inside as f64 / total as f64;
        let rates: Vec<f64> = (0..4).map(|k| right[k] as f64 / tried[k] as f64).collect();
        println!("{seeds} seeds: {within:.4} of {total} coefficients within 3σ; BIC's most probable order is the true 0/1/2/3 in {rates:.3?}");
        assert!(within > 0.99, "{within}");
        for (k, r) in rates.iter().enumerate() {
            // BIC's penalty ln 11 = 2.4 per term: an extra term's Δχ² (χ²₁) exceeds it in about 12% of
            // seeds, so a true order below 3 is over-fitted now and then.
            assert!(*r > 0.78, "true order {k}: BIC right in {r} only");
        }
        // A cubic cannot be over-fitted (3 is the highest order) and its 12σ term is always seen.
        assert!(rates[3] > 0.99, "{rates:?}");
    }

    /// The polynomial's errors at five soak temperatures, in its own σ there, for one parameter whose truth is
    /// a single term of `order` worth `size_sigma` of one point's σ at the range's end: (RMS, share beyond 3).
    fn coverage(order: usize, size_sigma: f64, reps: u64) -> (f64, f64) {
        let temps = [-40.0, -10.0, 25.0, 55.0, 85.0];
        let mut z = Vec::new();
        for rep in 0..reps {
            let mut rng = ChaCha8Rng::seed_from_u64(rep * 31 + order as u64 * 7 + (size_sigma * 100.0) as u64);
            let truth = |t: f64| size_sigma * ((t - T_REF) / 60.0).powi(order as i32);
            let values: Vec<f64> = temps
                .iter()
                .map(|&t| truth(t) + rng.sample::<f64, _>(StandardNormal))
                .collect();
            let p = average_orders(&temps, &values, &[1.0; 5], T_REF, 3).unwrap();
            for &t in &temps {
                z.push((p.value_at(T_REF, t) - truth(t)) / p.sigma_at(T_REF, t));
            }
        }
        let beyond = z.iter().filter(|v| v.abs() > 3.0).count() as f64 / z.len() as f64;
        (rms(&z), beyond)
    }

    #[test]
    fn sigma_covers_a_term_the_data_can_hardly_see() {
        // A term of every order, from too small to matter to plain to see. The lowest-BIC order alone (the
        // fit before the average) gave up to 1.45 RMS and 5 % beyond 3σ here, worst for terms of 1 to 3σ:
        // those it dropped, biased by them, with a σ that did not say so.
        let mut worst: (f64, f64) = (0.0, 0.0);
        for order in 1..=3 {
            for size in [0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0] {
                let (r, beyond) = coverage(order, size, 1500);
                println!(
                    "true order {order}, term {size}σ at the range's end: RMS z {r:.3}, {:.2} % beyond 3",
                    100.0 * beyond
                );
                assert!(r > 0.75 && r < 1.12, "order {order} size {size}: RMS z {r}");
                assert!(beyond < 0.012, "order {order} size {size}: {beyond} beyond 3σ");
                worst = (worst.0.max(r), worst.1.max(beyond));
            }
        }
        // And no term at all: the average is not made wider than it need be.
        let (r, beyond) = coverage(0, 0.0, 1500);
        println!(
            "no term: RMS z {r:.3}, {:.2} % beyond 3; worst with a term {worst:.3?}",
            100.0 * beyond
        );
        assert!(r > 0.75 && r < 1.0 && beyond < 0.005, "{r} {beyond}");
    }

    #[test]
    fn the_order_choice_says_whether_the_data_decided_and_what_it_cost() {
        let temps = [-40.0, -10.0, 25.0, 55.0, 85.0];
        // A slope of 40σ over the range: order 1 carries the weight, the choice costs little.
        let line: Vec<f64> = temps.iter().map(|t| 2.0 + 0.3 * (t - T_REF)).collect();
        let p = average_orders(&temps, &line, &[0.5; 5], T_REF, 3).unwrap();
        let c = p.order_choice.as_ref().unwrap();
        assert_eq!(c.most_probable, 1);
        assert!(c.weights[0] < 1e-12, "{c:?}");
        // Orders 2 and 3 fit as well (χ² 0 for all), so only their BIC penalty separates them.
        let ln5 = 5f64.ln();
        let expect = [1.0, (-ln5 / 2.0).exp(), (-ln5).exp()];
        let sum: f64 = expect.iter().sum();
        for k in 1..=3 {
            assert!((c.weights[k] - expect[k - 1] / sum).abs() < 1e-9, "{c:?}");
        }
        assert!(
            !c.distinguished,
            "weight {} is not ≥ {DISTINGUISHED_WEIGHT}",
            c.weights[1]
        );
        // Every order reproduces the line exactly, so there is no spread between them.
        assert!(c.variance_share < 1e-9, "{c:?}");
        assert!((p.coefficients[1] - 0.3).abs() < 1e-12 && p.coefficients[2].abs() < 1e-12);
        // Points that could be a step or a slope: the orders disagree, and σ says so.
        let vague = [0.0, 0.0, 0.0, 1.4, 1.4];
        let p = average_orders(&temps, &vague, &[1.0; 5], T_REF, 3).unwrap();
        let c = p.order_choice.as_ref().unwrap();
        assert!(!c.distinguished && c.variance_share > 0.05, "{c:?}");
        let one = average_orders(&temps, &vague, &[1.0; 5], T_REF, 0).unwrap();
        assert_eq!(one.order_choice.as_ref().unwrap().weights, [1.0]);
        assert_eq!(one.order_choice.as_ref().unwrap().variance_share, 0.0);
        // A quadratic far above the noise: decided.
        let bowl: Vec<f64> = temps.iter().map(|t| 0.01 * (t - T_REF).powi(2)).collect();
        let noisy: Vec<f64> = bowl
            .iter()
            .zip([0.3, -0.2, 0.1, -0.3, 0.2])
            .map(|(v, e)| v + e * 0.05)
            .collect();
        let c = average_orders(&temps, &noisy, &[0.05; 5], T_REF, 2)
            .unwrap()
            .order_choice
            .unwrap();
        assert_eq!(c.most_probable, 2);
        assert!(c.distinguished && c.weights[2] > 0.999, "{c:?}");
    }

    #[test]
    fn normalised_errors_have_rms_near_one_over_many_seeds() {
        let truths = truths();
        let (mut scaled, mut unscaled) = (Vec::new(), Vec::new());
        for seed in 0..400 {
            let mut rng = ChaCha8Rng::seed_from_u64(1000 + seed);
            let temps = temperatures(&mut rng);
            let pts = points(&truths, &temps, &mut rng);
            for tr in &truths {
                let values: Vec<f64> = pts
                    .iter()
                    .map(|(_, c)| c.named_values().into_iter().find(|(n, _)| *n == tr.name).unwrap().1)
                    .collect();
                let order = tr.coefficients.len() - 1;
                let f = fit_polynomial(&temps, &values, &vec![tr.sigma; temps.len()], T_REF, order).unwrap();
                assert_eq!(f.dof, temps.len() - order - 1);
                for k in 0..=order {
                    let e = f.coefficients[k] - tr.coefficients[k];
                    let var = f.covariance[(k, k)];
                    scaled.push(e / var.sqrt());
                    unscaled.push(e / (var / f.covariance_scale).sqrt());
                }
            }
        }
        let (s, u) = (rms(&scaled), rms(&unscaled));
        println!("{} normalised coefficient errors: RMS {u:.4} under (AᵀWA)⁻¹, {s:.4} as reported (scaled by max(1, χ²/dof))", scaled.len());
        // Under the true σ the errors are exactly N(0, 1); the reported σ is never smaller, so slightly below 1.
        assert!((u - 1.0).abs() < 0.03, "{u}");
        assert!(s > 0.85 && s <= u, "{s} {u}");
    }

    #[test]
    fn the_calibration_at_a_temperature_reproduces_the_truth_within_its_sigma() {
        let truths = truths();
        let probes = [-40.0, -31.7, -3.2, 0.0, 25.0, 51.2, 77.7, 85.0];
        let mut z = Vec::new();
        for seed in 0..200 {
            let mut rng = ChaCha8Rng::seed_from_u64(5000 + seed);
            let temps = temperatures(&mut rng);
            let th = fit_thermal(&points(&truths, &temps, &mut rng), &ThermalOptions::default()).unwrap();
            for &t in &probes {
                let cal = th.at(t).unwrap();
                let sigma = cal.sigma.unwrap().as_calibration().named_values();
                for ((name, v), (sname, s)) in cal.named_values().iter().zip(&sigma) {
                    assert_eq!(name, sname);
                    let tr = truths.iter().find(|tr| tr.name == *name).unwrap();
                    // The polynomial averages the points: its σ is about one point's, a little more at
                    // the range's ends (a cubic's leverage there) and after a χ² scaling.
                    assert!(
                        *s > 0.0 && *s < 2.0 * tr.sigma,
                        "{name} at {t} °C: σ {s} (one point's is {})",
                        tr.sigma
                    );
                    z.push((v - truth_at(tr, t)) / s);
                }
            }
        }
        let within_1 = z.iter().filter(|v| v.abs() <= 1.0).count() as f64 / z.len() as f64;
        let worst = z.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        println!(
            "at(): {} values, RMS z {:.3}, {within_1:.3} within 1σ, largest |z| {worst:.2}",
            z.len(),
            rms(&z)
        );
        assert!(rms(&z) > 0.8 && rms(&z) < 1.1, "{}", rms(&z));
        assert!(within_1 > 0.6 && within_1 < 0.8, "{within_1}");
        assert!(worst < 5.5, "{worst}");
    }

    #[test]
    fn outside_the_range_at_refuses_and_at_clamped_says_it_clamped() {
        let truths = truths();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let temps = temperatures(&mut rng);
        let th = fit_thermal(&points(&truths, &temps, &mut rng), &ThermalOptions::default()).unwrap();
        for t in [-40.5, 85.001, f64::NAN, f64::INFINITY] {
            let e = th.at(t).unwrap_err().to_string();
            assert!(e.contains("outside its valid range -40 .. 85 °C"), "{e}");
        }
        let (c, clamped) = th.at_clamped(87.0, 5.0).unwrap();
        assert_eq!(clamped, Some(85.0));
        assert_eq!(c, th.at(85.0).unwrap());
        assert_eq!(th.at_clamped(30.0, 5.0).unwrap(), (th.at(30.0).unwrap(), None));
        let e = th.at_clamped(91.0, 5.0).unwrap_err().to_string();
        assert!(e.contains("more than 5 °C outside"), "{e}");
    }

    #[test]
    fn residuals_across_temperature_fall_to_the_noise_after_the_polynomial() {
        let truths = truths();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let temps = temperatures(&mut rng);
        let pts = points(&truths, &temps, &mut rng);
        let th = fit_thermal(&pts, &ThermalOptions::default()).unwrap();
        let r = residuals_across_temperature(&pts, &th, Baseline::WeightedMean).unwrap();
        assert_eq!(r.parameters.len(), 27);
        assert_eq!(r.groups.len(), 7);
        for p in &r.parameters {
            let tr = truths.iter().find(|tr| tr.name == p.name).unwrap();
            // After: the noise less what the fit absorbed, σ·√(dof/n) on average.
            assert!(p.rms_after < 1.6 * tr.sigma && p.rms_after > 0.3 * tr.sigma, "{p:?}");
            // Before: the truth's own spread about its mean, plus the noise.
            let truth_values: Vec<f64> = temps.iter().map(|&t| truth_at(tr, t)).collect();
            let mean = truth_values.iter().sum::<f64>() / truth_values.len() as f64;
            let spread = rms(&truth_values.iter().map(|v| v - mean).collect::<Vec<_>>());
            let expect = (spread * spread + tr.sigma * tr.sigma).sqrt();
            assert!(
                (p.rms_before - expect).abs() < 0.5 * tr.sigma + 0.1 * expect,
                "{}: before {} expected {expect}",
                p.name,
                p.rms_before
            );
        }
        let bias = r.groups.iter().find(|g| g.group == "accelerometer.bias_mg").unwrap();
        assert_eq!(bias.parameters, 3);
        assert!(bias.reduction.unwrap() > 5.0, "{bias:?}");
        let near = residuals_across_temperature(&pts, &th, Baseline::NearestToReference).unwrap();
        assert_eq!(near.baseline_temp_c, Some(temps[5]));
        assert!((22.0..23.0).contains(&temps[5]));
        assert_eq!(near.parameters[0].rms_after, r.parameters[0].rms_after);
        // The other baseline leaves a point with zero deviation: the reference one.
        let p0 = &near.parameters[1];
        assert!(p0.rms_before > p0.rms_after, "{p0:?}");
        let mut other = pts.clone();
        other[3].1.gyroscope.nonlinearity_ppm_per_dps = Some([0.0; 3]);
        let e = residuals_across_temperature(&other, &th, Baseline::WeightedMean).unwrap_err();
        assert!(e.to_string().contains("which the thermal calibration has not"), "{e}");
    }

    #[test]
    fn a_parameter_held_fixed_is_carried_as_a_constant() {
        let truths = truths();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let temps = temperatures(&mut rng);
        let mut pts = points(&truths, &temps, &mut rng);
        for (_, c) in &mut pts {
            c.gyroscope.g_sensitivity_dps_per_g = [0.05; 3];
            c.sigma.as_mut().unwrap().gyroscope.g_sensitivity_dps_per_g = [0.0; 3];
        }
        let th = fit_thermal(&pts, &ThermalOptions::default()).unwrap();
        let g = th.parameter("gyroscope.g_sensitivity_dps_per_g.y").unwrap();
        assert!(g.fixed && g.order == 0 && g.coefficients == [0.05] && g.sigma == [0.0]);
        let cal = th.at(60.0).unwrap();
        assert_eq!(cal.gyroscope.g_sensitivity_dps_per_g, [0.05; 3]);
        assert_eq!(cal.sigma.unwrap().gyroscope.g_sensitivity_dps_per_g, [0.0; 3]);
        // σ 0 with a changing value, or at one temperature only, is an error.
        pts[4].1.gyroscope.g_sensitivity_dps_per_g[1] = 0.06;
        let e = fit_thermal(&pts, &ThermalOptions::default()).unwrap_err().to_string();
        assert!(
            e.contains("gyroscope.g_sensitivity_dps_per_g.y has σ 0 at every temperature but changes"),
            "{e}"
        );
        let mut pts = points(&truths, &temps, &mut rng);
        pts[2].1.sigma.as_mut().unwrap().accelerometer.bias_mg[0] = 0.0;
        let e = fit_thermal(&pts, &ThermalOptions::default()).unwrap_err().to_string();
        assert!(
            e.contains("calibration 2") && e.contains("σ 0 for accelerometer.bias_mg.x but not at every"),
            "{e}"
        );
    }

    #[test]
    fn few_temperatures_cap_the_order_and_say_so() {
        let truths = truths();
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let temps = [-20.0, 25.0, 70.0];
        let th = fit_thermal(&points(&truths, &temps, &mut rng), &ThermalOptions::default()).unwrap();
        for p in &th.parameters {
            assert_eq!(p.max_order, 1);
            assert_eq!(p.orders.len(), 2);
            assert!(p
                .order_capped
                .as_deref()
                .unwrap()
                .starts_with("3 temperatures: order 2 needs 4"));
        }
        let th = fit_thermal(&points(&truths, &[0.0, 50.0], &mut rng), &ThermalOptions::default()).unwrap();
        assert!(th
            .parameters
            .iter()
            .all(|p| p.order == 0 && p.dof == 1 && p.max_order == 0));
        // Asked for at most linear: no cap note when the data would allow more.
        let opts = ThermalOptions {
            max_order: 1,
            reference_temp_c: Some(0.0),
        };
        let temps: Vec<f64> = (0..8).map(|i| -40.0 + 15.0 * i as f64).collect();
        let th = fit_thermal(&points(&truths, &temps, &mut rng), &opts).unwrap();
        assert_eq!(th.reference_temp_c, 0.0);
        assert!(th
            .parameters
            .iter()
            .all(|p| p.order_capped.is_none() && p.orders.len() == 2));
        // Without 25 °C in the range, T_ref is its middle.
        let th = fit_thermal(
            &points(&truths, &[40.0, 50.0, 60.0], &mut rng),
            &ThermalOptions::default(),
        )
        .unwrap();
        assert_eq!(th.reference_temp_c, 50.0);
    }

    #[test]
    fn bad_input_gets_clear_errors() {
        let truths = truths();
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let temps = [-40.0, 0.0, 40.0, 80.0];
        let good = points(&truths, &temps, &mut rng);
        let fit = |p: &[(f64, Calibration)]| fit_thermal(p, &ThermalOptions::default()).unwrap_err().to_string();
        let check = |e: String, want: &[&str]| {
            for w in want {
                assert!(e.contains(w), "'{w}' not in: {e}");
            }
        };
        check(
            fit(&good[..1]),
            &["1 calibration(s) given", "two temperatures at least"],
        );
        check(fit(&[]), &["0 calibration(s) given"]);
        let mut p = good.clone();
        p[2].0 = f64::NAN;
        check(fit(&p), &["calibration 2 has temperature NaN"]);
        let mut p = good.clone();
        p[3].0 = 0.0;
        check(
            fit(&p),
            &[
                "calibrations 1 and 3 are both at 0 °C",
                "one calibration per temperature",
            ],
        );
        let mut p = good.clone();
        p[1].1.gyroscope.bias_dps[2] = f64::NAN;
        check(fit(&p), &["calibration 1 (0 °C) has gyroscope.bias_dps.z = NaN"]);
        let mut p = good.clone();
        p[2].1.sigma.as_mut().unwrap().gyroscope.scale_factor_ppm[0] = -1.0;
        check(
            fit(&p),
            &["calibration 2 (40 °C) has σ -1 for gyroscope.scale_factor_ppm.x"],
        );
        let mut p = good.clone();
        p[3].1.sigma = None;
        check(fit(&p), &["calibration 3 (80 °C) has no \"sigma\"", "1/σ²"]);
        // Inconsistent parameter sets: one calibration fitted with an optional term, or without σ for it.
        let mut p = good.clone();
        p[2].1.gyroscope.scale_factor_asymmetry_ppm = Some([1.0; 3]);
        check(
            fit(&p),
            &[
                "calibration 2 (40 °C) has gyroscope.scale_factor_asymmetry_ppm.x, which calibration 0 has not",
                "30 parameters against 27",
                "same --terms",
            ],
        );
        let mut p = good.clone();
        for (_, c) in &mut p {
            c.accelerometer.lever_arm_mm = Some([1.0; 3]);
            c.sigma.as_mut().unwrap().accelerometer.lever_arm_mm = Some([0.1; 3]);
        }
        p[0].1.accelerometer.lever_arm_mm = None;
        check(
            fit(&p),
            &["calibration 1 (0 °C) has accelerometer.lever_arm_mm.x, which calibration 0 has not"],
        );
        p[0].1.accelerometer.lever_arm_mm = Some([1.0; 3]);
        p[1].1.accelerometer.lever_arm_mm = None;
        check(
            fit(&p),
            &["calibration 1 (0 °C) has no accelerometer.lever_arm_mm.x, which calibration 0 has"],
        );
        p[1].1.accelerometer.lever_arm_mm = Some([1.0; 3]);
        p[1].1.sigma.as_mut().unwrap().accelerometer.lever_arm_mm = None;
        check(
            fit(&p),
            &["calibration 1 (0 °C) has accelerometer.lever_arm_mm.x but no σ for it"],
        );
        let opts = ThermalOptions {
            max_order: 4,
            reference_temp_c: None,
        };
        check(
            fit_thermal(&good, &opts).unwrap_err().to_string(),
            &["max_order 4", "0..=3"],
        );
        let opts = ThermalOptions {
            max_order: 3,
            reference_temp_c: Some(f64::NAN),
        };
        check(
            fit_thermal(&good, &opts).unwrap_err().to_string(),
            &["reference temperature NaN"],
        );
    }

    #[test]
    fn the_json_round_trips_and_a_damaged_one_is_refused() {
        let truths = truths();
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let temps = temperatures(&mut rng);
        let th = fit_thermal(&points(&truths, &temps, &mut rng), &ThermalOptions::default()).unwrap();
        th.validate().unwrap();
        let v = serde_json::to_value(&th).unwrap();
        let keys: Vec<&String> = v.as_object().unwrap().keys().collect();
        assert_eq!(
            keys,
            ["parameters", "reference_temp_c", "temperatures_c", "valid_range_c"]
        );
        assert_eq!(v["parameters"][0]["name"], "accelerometer.bias_mg.x");
        let back: ThermalCalibration = serde_json::from_value(v.clone()).unwrap();
        assert_eq!(back, th);
        let mut bad = th.clone();
        bad.parameters[3].coefficients.pop();
        let e = bad.validate().unwrap_err().to_string();
        assert!(
            e.contains("parameters[3] (accelerometer.scale_factor_ppm.x)") && e.contains("coefficients"),
            "{e}"
        );
        let mut bad = th.clone();
        bad.parameters[0].name = "accelerometer.bias_g.x".into();
        assert!(bad
            .validate()
            .unwrap_err()
            .to_string()
            .contains("unknown parameter 'accelerometer.bias_g.x'"));
        let mut bad = th.clone();
        bad.valid_range_c = [85.0, -40.0];
        assert!(bad.validate().unwrap_err().to_string().contains("valid_range_c"));
        let mut extra = v;
        extra["parameters"][0]["slope"] = 1.0.into();
        assert!(serde_json::from_value::<ThermalCalibration>(extra).is_err());
    }
}
