//! Estimation of the IMU error model from step means (thesis section 5.1.5), with the uncertainty of every
//! parameter, model selection for the optional terms, and per-step diagnostics.
//!
//! Two estimators, both linear in the step means:
//!
//! - **OLS**, the thesis method, kept exactly so that it stays reproducible:
//!   - accelerometers, per sensor row k, over the static steps: `ã_k = K_k · f + b_k` (4 unknowns);
//!   - gyroscopes in two stages: over the rate steps, per row, `w̃_k = K_k · ω + b_k + G_k f_k` (5 unknowns)
//!     for K = I + S + M; then with K fixed, `w̃_k − K_k · ω = b_k + G_k f_k` over the static steps and the
//!     rate steps about axis k itself, whose reference for sensor k is exact.
//! - **GLS** (the default): per sensor row, one fit over every step, each step mean weighted by the full
//!   covariance of all the step means under the noise model (white noise plus Gauss-Markov bias, from each
//!   step's real first sample and length; see [`crate::estimate::uncertainty`]). It is the best linear unbiased
//!   estimate, and its covariance `(AᵀC⁻¹A)⁻¹` is what [`predict`] gives before anything moves.
//!
//! A rate step's reference is the revolution average (see [`crate::procedure`]): the part of Earth rate
//! (and, about a tilted axis, of gravity) that turns with the table averages to zero over whole turns only.
//! GLS treats what remains over the dwell as noise of known variance, `R²/2 · sinc²(Δ/2)` for a turning
//! amplitude R seen by the sensor over an arc Δ with an unknown start phase, and leaves out of a sensor's
//! fit the rate steps whose specific force turns for it (they would bias it through the g-sensitivity).
//!
//! The covariance comes from the noise model when there is one (the IMU profile, or a noise analysis) and
//! is then checked by the residuals' χ²; without one it is estimated from the residuals. The result says
//! which.

use crate::estimate::dwell::{DwellStats, DWELL_BLOCKS};
use crate::estimate::run_noise::{self, ChannelEstimate, Dwell};
use crate::estimate::uncertainty::{assess, estimator, ChannelNoise, NoiseModel, Solution};
use crate::geometry::site::{Site, EARTH_RATE_RADPS};
use crate::model::{ErrorModel, Sigma};
use crate::procedure::StepKind;
use crate::{Error, Result, G0_MPS2};
use nalgebra::{DMatrix, DVector, Matrix3, RowVector3, Vector3};
use serde::Serialize;
use statrs::distribution::{ChiSquared, ContinuousCDF, FisherSnedecor};

/// One step's dwell, as the statistics of its samples, with its reference inputs.
#[derive(Debug, Clone, PartialEq)]
pub struct StepData {
    pub index: u32,
    pub kind: StepKind,
    pub specific_force_g: Vector3<f64>,
    pub angular_rate_dps: Vector3<f64>,
    /// Sample index of the dwell's first sample since the start of the run: the timing that correlates the
    /// step means.
    pub first_sample: u64,
    /// What the dwell's samples leave for the fit, its diagnostics and the verification.
    pub stats: DwellStats,
}

/// A step as the estimator sees it before its data: references and timing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepRef {
    pub index: u32,
    pub kind: StepKind,
    pub specific_force_g: Vector3<f64>,
    pub angular_rate_dps: Vector3<f64>,
    pub first_sample: u64,
    pub samples: u64,
}

impl StepData {
    pub fn mean_gyro_dps(&self) -> Vector3<f64> {
        self.stats.mean_gyro_dps()
    }
    pub fn mean_accel_g(&self) -> Vector3<f64> {
        self.stats.mean_accel_g()
    }
    /// Samples in the dwell.
    pub fn samples(&self) -> u64 {
        self.stats.len()
    }
    pub fn reference(&self) -> StepRef {
        StepRef {
            index: self.index,
            kind: self.kind,
            specific_force_g: self.specific_force_g,
            angular_rate_dps: self.angular_rate_dps,
            first_sample: self.first_sample,
            samples: self.samples(),
        }
    }
}

impl StepRef {
    fn block(&self) -> (u64, u64) {
        (self.first_sample, self.first_sample + self.samples)
    }
}

/// Which estimator.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Estimator {
    /// The thesis method: equal weights, two gyro stages.
    Ols,
    /// Generalised least squares under the noise model.
    #[default]
    Gls,
}

impl std::str::FromStr for Estimator {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "ols" => Ok(Estimator::Ols),
            "gls" => Ok(Estimator::Gls),
            _ => Err(format!("unknown estimator '{s}': use ols or gls")),
        }
    }
}

/// An optional term of the model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Term {
    Asymmetry,
    Nonlinearity,
    LeverArm,
}

impl Term {
    pub const ALL: [Term; 3] = [Term::Asymmetry, Term::Nonlinearity, Term::LeverArm];
    pub fn name(self) -> &'static str {
        match self {
            Term::Asymmetry => "asymmetry",
            Term::Nonlinearity => "nonlinearity",
            Term::LeverArm => "lever-arm",
        }
    }
    /// Where the term lives in the calibration JSON.
    pub fn field(self) -> &'static str {
        match self {
            Term::Asymmetry => "gyroscope.scale_factor_asymmetry_ppm",
            Term::Nonlinearity => "gyroscope.nonlinearity_ppm_per_dps",
            Term::LeverArm => "accelerometer.lever_arm_mm",
        }
    }
    /// Parses a comma-separated list such as `asymmetry,lever-arm`.
    pub fn parse_list(s: &str) -> std::result::Result<Vec<Term>, String> {
        s.split(',')
            .filter(|t| !t.trim().is_empty())
            .map(|t| {
                Term::ALL
                    .into_iter()
                    .find(|k| k.name() == t.trim())
                    .ok_or_else(|| format!("unknown term '{}': use asymmetry, nonlinearity or lever-arm", t.trim()))
            })
            .collect()
    }
}

/// How to fit.
#[derive(Debug, Clone, PartialEq)]
pub struct FitOptions {
    pub estimator: Estimator,
    /// The noise model; without it, see `estimate_noise_at_hz`.
    pub noise: Option<NoiseModel>,
    /// Without a noise model: estimate one from the run itself, whose samples were taken at this rate (see
    /// [`crate::estimate::run_noise`]), and fit GLS with it. `None` as well: the thesis method, σ from the
    /// residuals as if the step means were white.
    pub estimate_noise_at_hz: Option<f64>,
    /// The optional terms adopted into the model. The others are tested and offered when the data support
    /// them.
    pub terms: Vec<Term>,
    /// For the turning part of Earth rate in rate steps.
    pub site: Site,
    /// On a table with fewer axes, the cube fixture's squareness: a stated uncertainty of the reference
    /// inputs, common to the steps of one placement (see [`FixtureTilt`]).
    pub fixture: Option<FixtureTilt>,
}

/// The cube fixture's squareness as the fit takes it: each placement of the cube tilts the IMU by an unknown
/// small rotation δ, 1σ `sigma_rad` about each axis, the same for every step of that placement. A step's
/// reference input u (specific force, angular rate) is then off by δ × u, so sensor k's step means share the
/// covariance `σ² (u_i × e_k)·(u_j × e_k)` within a placement. With one placement per gravity direction and
/// the table turning only about the vertical, δ cannot be told apart from the IMU's own misalignment, so it
/// is not a parameter: it enters C, which both weighs the steps and makes σ honest. Applied with a noise
/// model (without one, σ comes from the residuals).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FixtureTilt {
    pub sigma_rad: f64,
    /// Per step index, its placement (steps of one placement share δ).
    pub placement: std::collections::BTreeMap<u32, u32>,
}

impl FixtureTilt {
    /// The covariance of sensor `k`'s step means, for steps `steps` with reference inputs `u`.
    fn covariance(
        &self,
        refs: &[StepRef],
        steps: &[usize],
        k: usize,
        u: impl Fn(&StepRef) -> Vector3<f64>,
    ) -> DMatrix<f64> {
        let n = steps.len();
        let e = Vector3::ith(k, 1.0);
        let arms: Vec<Vector3<f64>> = steps.iter().map(|&i| u(&refs[i]).cross(&e)).collect();
        let place: Vec<Option<&u32>> = steps.iter().map(|&i| self.placement.get(&refs[i].index)).collect();
        let s2 = self.sigma_rad * self.sigma_rad;
        DMatrix::from_fn(n, n, |r, c| match (place[r], place[c]) {
            (Some(a), Some(b)) if a == b => s2 * arms[r].dot(&arms[c]),
            _ => 0.0,
        })
    }
}

impl Default for FitOptions {
    fn default() -> Self {
        FitOptions {
            estimator: Estimator::Gls,
            noise: None,
            terms: Vec::new(),
            site: Site::default(),
            fixture: None,
            estimate_noise_at_hz: None,
        }
    }
}

/// The outcome of testing an optional term.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TermTest {
    pub term: Term,
    pub field: &'static str,
    /// In the model because it was asked for.
    pub adopted: bool,
    /// Not adopted, but the data support it: F-test p < 0.001 and a lower BIC.
    pub offered: bool,
    /// The F statistic of adding the term, its degrees of freedom and p-value.
    pub f: f64,
    pub dof: (usize, usize),
    pub p_value: f64,
    /// BIC with the term minus without: negative favours the term.
    pub delta_bic: f64,
    /// Its estimate and 1σ, per axis, in the field's unit.
    pub value: [f64; 3],
    pub sigma: [f64; 3],
}

/// What the diagnostics found about one step.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StepDiagnostic {
    pub index: u32,
    /// The largest standardised residual of the step over its channels, and the channel.
    pub max_abs_z: f64,
    pub channel: &'static str,
    /// Why the step is flagged; empty when it is in family.
    pub flags: Vec<String>,
}

/// Per-step diagnostics.
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct Diagnostics {
    pub steps: Vec<StepDiagnostic>,
    /// The indices of flagged steps, for re-measuring.
    pub flagged: Vec<u32>,
    /// Whether the in-dwell tests ran (they need a noise model).
    pub in_dwell_tests: bool,
}

/// Where the covariance came from.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SigmaSource {
    /// "noise-model", "run" (estimated from this run) or "residuals".
    pub kind: &'static str,
    pub detail: String,
    /// With "run": each channel's estimate, gx … az, and the sample rate it is at.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub run_noise: Option<Vec<ChannelEstimate>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sample_rate_hz: Option<f64>,
}

/// The fit.
#[derive(Debug, Clone, PartialEq)]
pub struct FitResult {
    pub model: ErrorModel,
    /// 1σ of every parameter, in the calibration JSON's units.
    pub sigma: Sigma,
    pub estimator: Estimator,
    pub sigma_source: SigmaSource,
    /// χ² per degree of freedom of the residuals under the noise model, per sensor row (accel x y z, gyro
    /// x y z): near 1 when the model is honest.
    pub chi2_per_dof: [f64; 6],
    pub accel_residual_rms_g: Vector3<f64>,
    pub gyro_residual_rms_dps: Vector3<f64>,
    pub static_steps: usize,
    pub rate_steps: usize,
    pub terms: Vec<TermTest>,
    pub diagnostics: Diagnostics,
}

impl FitResult {
    /// The calibration JSON, σ included.
    pub fn calibration(&self) -> crate::model::Calibration {
        let mut c = self.model.calibration();
        c.sigma = Some(self.sigma);
        c
    }
}

/// Smallest reference rate about each IMU axis that counts as a rate step for the gyro scale factor.
pub const MIN_RATE_EXCITATION_DPS: f64 = 0.5;
/// A standardised residual beyond this flags its step.
pub const RESIDUAL_FLAG_SIGMA: f64 = 4.0;
/// The in-dwell tests flag at this p-value: the two-sided tail of 4σ.
pub const IN_DWELL_FLAG_P: f64 = 6.3e-5;
/// A sensor's rate steps whose specific force turns by more than this for it are left out of its gyro fit.
const TURNING_FORCE_LIMIT_G: f64 = 1e-4;
const DEG: f64 = std::f64::consts::PI / 180.0;
/// The names of the fit's channels, in the order of its rows: accelerometers first.
const CHANNELS: [&str; 6] = {
    let c = crate::noise::Channel::ACCEL_FIRST;
    [
        c[0].name(),
        c[1].name(),
        c[2].name(),
        c[3].name(),
        c[4].name(),
        c[5].name(),
    ]
};
const XYZ: [&str; 3] = ["x", "y", "z"];

/// True for a rate step whose reference rate lies along IMU axis `k`.
fn turns_about(w: &Vector3<f64>, k: usize) -> bool {
    w[k].abs() >= MIN_RATE_EXCITATION_DPS && (0..3).all(|j| j == k || w[j].abs() < 1e-6 * w[k].abs().max(1.0))
}

/// What turns with the table during a rate step, as each sensor sees it: amplitudes (deg/s of Earth rate,
/// g of specific force) and the arc of the dwell.
struct Turning {
    earth_dps: Vector3<f64>,
    force_g: Vector3<f64>,
    arc_rad: f64,
}

fn turning(s: &StepRef, site: &Site, rate_hz: f64) -> Turning {
    let w = s.angular_rate_dps;
    if s.kind != StepKind::Rate || w.norm() < MIN_RATE_EXCITATION_DPS {
        return Turning {
            earth_dps: Vector3::zeros(),
            force_g: Vector3::zeros(),
            arc_rad: 0.0,
        };
    }
    let u = w.normalize();
    let g_rel = site.gravity_mps2() / G0_MPS2;
    // The revolution-average force is gravity's part along the axis; what is left turns.
    let along = s.specific_force_g.dot(&u);
    let force = (g_rel * g_rel - along * along).max(0.0).sqrt();
    // Earth rate's part across the axis turns. Exact for a vertical axis; for a tilted one the axis's
    // azimuth is unknown here and the bound Ω (all of it) is used.
    let up = (along / g_rel).clamp(-1.0, 1.0);
    let lat = site.latitude_deg.to_radians();
    let earth = EARTH_RATE_RADPS / DEG * (1.0 - (lat.sin() * up).powi(2)).max(0.0).sqrt();
    let across = u.map(|uk| (1.0 - uk * uk).max(0.0).sqrt());
    Turning {
        earth_dps: across * earth,
        force_g: across * force,
        arc_rad: w.norm() * DEG * s.samples as f64 / rate_hz,
    }
}

/// Variance of the dwell mean of a sinusoid of amplitude `r` over an arc with a uniformly unknown phase.
fn turning_variance(r: f64, arc_rad: f64) -> f64 {
    let h = arc_rad / 2.0;
    let sinc = if h.abs() < 1e-9 { 1.0 } else { h.sin() / h };
    r * r / 2.0 * sinc * sinc
}

/// A sensor row's linear problem: which steps, the design, extra per-step variance, names of the unknowns.
struct Row {
    steps: Vec<usize>,
    a: DMatrix<f64>,
    extra_var: Vec<f64>,
    names: Vec<String>,
}

impl Row {
    /// The covariance of the row's step means: the noise model's, the per-step extra variance and the
    /// fixture's squareness (`channel` 0..3 accel, 3..6 gyro).
    fn covariance(&self, refs: &[StepRef], opts: &FitOptions, channel: usize) -> DMatrix<f64> {
        let noise = channel_noise(opts, channel);
        let n = self.steps.len();
        let mut c = match noise {
            Some((m, ch)) => m.covariance(ch, &self.steps.iter().map(|&i| refs[i].block()).collect::<Vec<_>>()),
            None => DMatrix::identity(n, n),
        };
        if noise.is_some() {
            for (i, v) in self.extra_var.iter().enumerate() {
                c[(i, i)] += v;
            }
            if let Some(f) = opts.fixture.as_ref().filter(|f| f.sigma_rad > 0.0) {
                c += if channel < 3 {
                    f.covariance(refs, &self.steps, channel, |s| s.specific_force_g)
                } else {
                    f.covariance(refs, &self.steps, channel - 3, |s| s.angular_rate_dps)
                };
            }
        }
        c
    }
}

fn accel_names(k: usize) -> Vec<String> {
    let mut v: Vec<String> = (0..3).map(|c| k_name("accelerometer", k, c)).collect();
    v.push(format!("accelerometer.bias_mg.{}", XYZ[k]));
    v
}

fn k_name(sensor: &str, k: usize, c: usize) -> String {
    if k == c {
        format!("{sensor}.scale_factor_ppm.{}", XYZ[k])
    } else {
        format!("{sensor}.misalignment_mrad.{}{}", XYZ[k], XYZ[c])
    }
}

fn accel_row(refs: &[StepRef], k: usize) -> Row {
    let steps: Vec<usize> = (0..refs.len()).filter(|&i| refs[i].kind == StepKind::Static).collect();
    let a = DMatrix::from_fn(steps.len(), 4, |r, c| {
        if c < 3 {
            refs[steps[r]].specific_force_g[c]
        } else {
            1.0
        }
    });
    Row {
        extra_var: vec![0.0; steps.len()],
        steps,
        a,
        names: accel_names(k),
    }
}

/// Per-row gyro design columns: ω (3), 1, f_k, then the optional terms.
fn gyro_columns(w: &Vector3<f64>, f_k: f64, k: usize, terms: &[Term]) -> Vec<f64> {
    let mut v = vec![w[0], w[1], w[2], 1.0, f_k];
    if terms.contains(&Term::Asymmetry) {
        v.push(0.5 * w[k].abs());
    }
    if terms.contains(&Term::Nonlinearity) {
        v.push(w[k] * w[k]);
    }
    v
}

fn gyro_names(k: usize, terms: &[Term]) -> Vec<String> {
    let mut v: Vec<String> = (0..3).map(|c| k_name("gyroscope", k, c)).collect();
    v.push(format!("gyroscope.bias_dps.{}", XYZ[k]));
    v.push(format!("gyroscope.g_sensitivity_dps_per_g.{}", XYZ[k]));
    for t in [Term::Asymmetry, Term::Nonlinearity] {
        if terms.contains(&t) {
            v.push(format!("{}.{}", t.field(), XYZ[k]));
        }
    }
    v
}

/// The joint gyro row for GLS: every static step, and the rate steps whose force does not turn for sensor k.
fn gyro_row(refs: &[StepRef], turn: &[Turning], centripetal: &[Vector3<f64>], k: usize, terms: &[Term]) -> Row {
    let steps: Vec<usize> = (0..refs.len())
        .filter(|&i| turn[i].force_g[k] <= TURNING_FORCE_LIMIT_G)
        .collect();
    let rows: Vec<Vec<f64>> = steps
        .iter()
        .map(|&i| {
            let f_k = refs[i].specific_force_g[k] + centripetal[i][k];
            gyro_columns(&refs[i].angular_rate_dps, f_k, k, terms)
        })
        .collect();
    let p = rows.first().map_or(5, Vec::len);
    Row {
        a: DMatrix::from_fn(steps.len(), p, |r, c| rows[r][c]),
        extra_var: steps
            .iter()
            .map(|&i| turning_variance(turn[i].earth_dps[k], turn[i].arc_rad))
            .collect(),
        steps,
        names: gyro_names(k, terms),
    }
}

/// The thesis's two gyro stages as one linear map over all steps' means: `x = M y` for
/// `x = (K_k·, b_k, G_k, terms)`, with the joint design that predicts every step from x.
fn thesis_gyro_map(refs: &[StepRef], turn: &[Turning], k: usize, terms: &[Term]) -> Result<(Row, DMatrix<f64>)> {
    let n = refs.len();
    let rates: Vec<usize> = (0..n).filter(|&i| refs[i].kind == StepKind::Rate).collect();
    let exact: Vec<usize> = (0..n)
        .filter(|&i| refs[i].kind == StepKind::Static || turns_about(&refs[i].angular_rate_dps, k))
        .collect();
    let cols = |i: usize| gyro_columns(&refs[i].angular_rate_dps, refs[i].specific_force_g[k], k, terms);
    let p = cols(0).len();
    let names = gyro_names(k, terms);
    let a1 = DMatrix::from_fn(rates.len(), p, |r, c| cols(rates[r])[c]);
    let m1 = estimator(&a1, None, &names)
        .map_err(|e| Error::Fit(format!("gyroscope scale factors and misalignments: {e}")))?;
    // Stage 2: b, G (and the optional terms stay as stage 1 found them).
    let a2 = DMatrix::from_fn(exact.len(), 2, |r, c| {
        if c == 0 {
            1.0
        } else {
            refs[exact[r]].specific_force_g[k]
        }
    });
    let m2 =
        estimator(&a2, None, &names[3..5]).map_err(|e| Error::Fit(format!("gyroscope bias and g-sensitivity: {e}")))?;
    let mut m = DMatrix::zeros(p, n);
    for (c, &i) in rates.iter().enumerate() {
        for r in 0..p {
            if !(3..5).contains(&r) {
                m[(r, i)] = m1[(r, c)];
            }
        }
    }
    // [b, G] = M2 (y_E − W_E K − T_E t), K and t from stage 1.
    for (c, &i) in exact.iter().enumerate() {
        m[(3, i)] += m2[(0, c)];
        m[(4, i)] += m2[(1, c)];
        let row = cols(i);
        for (rc, &ri) in rates.iter().enumerate() {
            let mut through = 0.0;
            for j in (0..p).filter(|j| !(3..5).contains(j)) {
                through += row[j] * m1[(j, rc)];
            }
            m[(3, ri)] -= m2[(0, c)] * through;
            m[(4, ri)] -= m2[(1, c)] * through;
        }
    }
    let row = Row {
        steps: (0..n).collect(),
        a: DMatrix::from_fn(n, p, |r, c| cols(r)[c]),
        extra_var: (0..n)
            .map(|i| turning_variance(turn[i].earth_dps[k], turn[i].arc_rad))
            .collect(),
        names,
    };
    Ok((row, m))
}

/// The lever-arm stage: the rate steps' accelerometer means less the static fit's prediction are
/// `K_a ω×(ω×r)/g0`, linear in r.
fn lever_row(refs: &[StepRef], turn: &[Turning], accel_k: &Matrix3<f64>) -> Row {
    let steps: Vec<usize> = (0..refs.len())
        .filter(|&i| refs[i].kind == StepKind::Rate && turn[i].force_g.max() <= TURNING_FORCE_LIMIT_G)
        .collect();
    let mut a = DMatrix::zeros(3 * steps.len(), 3);
    for (r, &i) in steps.iter().enumerate() {
        let w = refs[i].angular_rate_dps * DEG;
        let wx = w.cross_matrix();
        let m = accel_k * (wx * wx) / G0_MPS2;
        for k in 0..3 {
            for c in 0..3 {
                a[(3 * r + k, c)] = m[(k, c)];
            }
        }
    }
    Row {
        extra_var: vec![0.0; 3 * steps.len()],
        steps,
        a,
        names: XYZ.iter().map(|x| format!("accelerometer.lever_arm_mm.{x}")).collect(),
    }
}

/// The parts of a fit that do not depend on the data: designs, maps and covariances per row.
struct Plan {
    accel: Vec<(Row, DMatrix<f64>, DMatrix<f64>)>,
    gyro: Vec<(Row, DMatrix<f64>, DMatrix<f64>)>,
}

fn check_steps(refs: &[StepRef]) -> Result<()> {
    let statics = refs.iter().filter(|s| s.kind == StepKind::Static).count();
    if statics < 4 {
        return Err(Error::Fit(format!(
            "{statics} static steps: the accelerometer fit needs at least 4"
        )));
    }
    // Earth rate alone makes the rate columns numerically full rank, but far too weak to fit scale factors.
    for (c, axis) in XYZ.iter().enumerate() {
        let max_dps = refs.iter().map(|s| s.angular_rate_dps[c].abs()).fold(0.0, f64::max);
        if max_dps < MIN_RATE_EXCITATION_DPS {
            return Err(Error::Fit(format!(
                "no step turns about IMU {axis} (largest reference rate {max_dps:.4} deg/s): the gyroscope \
                 scale factor and misalignment need rate steps about each axis"
            )));
        }
    }
    let rates = refs.len() - statics;
    if rates < 5 {
        return Err(Error::Fit(format!(
            "{rates} rate steps: the gyroscope scale-factor fit needs at least 5"
        )));
    }
    Ok(())
}

fn channel_noise(opts: &FitOptions, row: usize) -> Option<(&NoiseModel, &ChannelNoise)> {
    opts.noise.as_ref().map(|m| {
        let ch = if row < 3 { &m.accel_g[row] } else { &m.gyro_dps[row - 3] };
        (m, ch)
    })
}

fn map_for(opts: &FitOptions, row: &Row, c: &DMatrix<f64>) -> Result<DMatrix<f64>> {
    let weighted = opts.estimator == Estimator::Gls && opts.noise.is_some();
    estimator(&row.a, weighted.then_some(c), &row.names)
}

/// What turns with the table in each step (see [`turning`]).
fn turnings(refs: &[StepRef], opts: &FitOptions) -> Vec<Turning> {
    let rate_hz = opts.noise.as_ref().map_or(1000.0, |m| m.sample_rate_hz);
    refs.iter().map(|s| turning(s, &opts.site, rate_hz)).collect()
}

/// Builds every row's design, map and covariance. `centripetal[i]` is the lever arm's specific force in
/// step i (zero without the term).
fn plan(
    refs: &[StepRef],
    turn: &[Turning],
    opts: &FitOptions,
    terms: &[Term],
    centripetal: &[Vector3<f64>],
) -> Result<Plan> {
    let mut accel = Vec::new();
    for k in 0..3 {
        let row = accel_row(refs, k);
        let c = row.covariance(refs, opts, k);
        let m = map_for(opts, &row, &c)?;
        accel.push((row, m, c));
    }
    let mut gyro = Vec::new();
    for k in 0..3 {
        let (row, m, c) = if effective(opts) == Estimator::Ols {
            let (row, m) = thesis_gyro_map(refs, turn, k, terms)?;
            let c = row.covariance(refs, opts, 3 + k);
            (row, m, c)
        } else {
            let row = gyro_row(refs, turn, centripetal, k, terms);
            let c = row.covariance(refs, opts, 3 + k);
            let m = map_for(opts, &row, &c)?;
            (row, m, c)
        };
        gyro.push((row, m, c));
    }
    Ok(Plan { accel, gyro })
}

/// The adopted gyro terms in the order of their design columns.
/// GLS needs the noise model to weigh the steps; without one the thesis method is the better estimate (its
/// bias and g-sensitivity stage uses only steps whose references are exact), so it is used.
pub fn effective(opts: &FitOptions) -> Estimator {
    if opts.noise.is_none() {
        Estimator::Ols
    } else {
        opts.estimator
    }
}

fn gyro_terms(terms: &[Term]) -> Vec<Term> {
    [Term::Asymmetry, Term::Nonlinearity]
        .into_iter()
        .filter(|t| terms.contains(t))
        .collect()
}

/// Puts row solutions into the model and σ.
fn assemble(accel: &[Solution], gyro: &[Solution], terms: &[Term], lever: Option<&Solution>) -> (ErrorModel, Sigma) {
    let mut m = ErrorModel::identity();
    let mut s = ErrorModel::identity();
    s.accel_k = Matrix3::zeros();
    s.gyro_k = Matrix3::zeros();
    let sd = |sol: &Solution, j: usize| sol.cov[(j, j)].max(0.0).sqrt();
    for k in 0..3 {
        let (a, g) = (&accel[k], &gyro[k]);
        m.accel_k.set_row(k, &RowVector3::new(a.x[0], a.x[1], a.x[2]));
        s.accel_k.set_row(k, &RowVector3::new(sd(a, 0), sd(a, 1), sd(a, 2)));
        m.accel_bias_g[k] = a.x[3];
        s.accel_bias_g[k] = sd(a, 3);
        m.gyro_k.set_row(k, &RowVector3::new(g.x[0], g.x[1], g.x[2]));
        s.gyro_k.set_row(k, &RowVector3::new(sd(g, 0), sd(g, 1), sd(g, 2)));
        m.gyro_bias_dps[k] = g.x[3];
        s.gyro_bias_dps[k] = sd(g, 3);
        m.gyro_g_sens_dps_per_g[k] = g.x[4];
        s.gyro_g_sens_dps_per_g[k] = sd(g, 4);
        for (j, t) in (5..).zip(gyro_terms(terms)) {
            let (target, sigma) = match t {
                Term::Asymmetry => (&mut m.gyro_sf_asymmetry, &mut s.gyro_sf_asymmetry),
                _ => (&mut m.gyro_nonlinearity_per_dps, &mut s.gyro_nonlinearity_per_dps),
            };
            target[k] = g.x[j];
            sigma[k] = sd(g, j);
        }
    }
    if let Some(l) = lever {
        for k in 0..3 {
            m.lever_arm_m[k] = l.x[k];
            s.lever_arm_m[k] = sd(l, k);
        }
    }
    // σ of K's diagonal is that of S; ErrorModel::calibration subtracts 1 from the diagonal.
    for k in 0..3 {
        s.accel_k[(k, k)] += 1.0;
        s.gyro_k[(k, k)] += 1.0;
    }
    let mut sigma = s.calibration();
    // An adopted term's σ belongs in the JSON even where it is zero.
    let asym = terms.contains(&Term::Asymmetry);
    let nonlin = terms.contains(&Term::Nonlinearity);
    fill(
        &mut sigma.gyroscope.scale_factor_asymmetry_ppm,
        asym,
        s.gyro_sf_asymmetry * 1e6,
    );
    fill(
        &mut sigma.gyroscope.nonlinearity_ppm_per_dps,
        nonlin,
        s.gyro_nonlinearity_per_dps * 1e6,
    );
    fill(
        &mut sigma.accelerometer.lever_arm_mm,
        lever.is_some(),
        s.lever_arm_m * 1e3,
    );
    (
        m,
        Sigma {
            accelerometer: sigma.accelerometer,
            gyroscope: sigma.gyroscope,
        },
    )
}

fn fill(slot: &mut Option<[f64; 3]>, present: bool, v: Vector3<f64>) {
    *slot = present.then(|| v.into());
}

/// Step means per sensor row: accel x y z, gyro x y z.
fn means(steps: &[StepData]) -> Vec<[f64; 6]> {
    steps
        .iter()
        .map(|s| {
            let (a, g) = (s.mean_accel_g(), s.mean_gyro_dps());
            [a[0], a[1], a[2], g[0], g[1], g[2]]
        })
        .collect()
}

fn row_data(row: &Row, y: &[[f64; 6]], channel: usize) -> DVector<f64> {
    DVector::from_iterator(row.steps.len(), row.steps.iter().map(|&i| y[i][channel]))
}

/// Degrees of freedom of a row's residuals.
fn dof(row: &Row) -> f64 {
    (row.a.nrows() as f64 - row.a.ncols() as f64).max(1.0)
}

/// Assesses a row; without a noise model, scales the covariance by the residual variance. Also returns the
/// residuals' χ² under the unscaled C, for the model tests.
fn solve_row(row: &Row, m: &DMatrix<f64>, c: &DMatrix<f64>, y: &DVector<f64>, noise: bool) -> (Solution, f64) {
    let sol = assess(&row.a, m, c, y);
    let chi2 = sol.chi2;
    if noise {
        (sol, chi2)
    } else {
        let s2 = sol.residuals.norm_squared() / dof(row);
        (assess(&row.a, m, &(c * s2), y), chi2)
    }
}

/// χ²/dof of a row under the noise model; 1 by construction when σ comes from the residuals.
fn chi2_per_dof(row: &Row, chi2: f64, noise: bool) -> f64 {
    if noise {
        chi2 / dof(row)
    } else {
        1.0
    }
}

/// Fits the error model to the step data.
pub fn fit(steps: &[StepData], opts: &FitOptions) -> Result<FitResult> {
    let empty: Vec<_> = steps.iter().filter(|s| s.stats.is_empty()).map(|s| s.index).collect();
    if !empty.is_empty() {
        return Err(Error::Fit(format!("steps {empty:?} have no samples")));
    }
    if let Some(n) = &opts.noise {
        n.validate()?;
    }
    let refs: Vec<StepRef> = steps.iter().map(StepData::reference).collect();
    check_steps(&refs)?;
    if let (None, Some(rate_hz)) = (&opts.noise, opts.estimate_noise_at_hz) {
        return fit_with_run_noise(steps, &refs, opts, rate_hz);
    }
    let y = means(steps);
    let has_noise = opts.noise.is_some();
    let lever_adopted = opts.terms.contains(&Term::LeverArm);
    let zero = vec![Vector3::zeros(); refs.len()];

    let turn = turnings(&refs, opts);
    let base = plan(&refs, &turn, opts, &gyro_terms(&opts.terms), &zero)?;
    let mut chi2 = [0.0; 6];
    let mut accel = Vec::new();
    for (k, (row, m, c)) in base.accel.iter().enumerate() {
        let (sol, chi) = solve_row(row, m, c, &row_data(row, &y, k), has_noise);
        chi2[k] = chi2_per_dof(row, chi, has_noise);
        accel.push(sol);
    }
    let accel_k = Matrix3::from_fn(|r, c| accel[r].x[c]);
    let accel_b = Vector3::new(accel[0].x[3], accel[1].x[3], accel[2].x[3]);

    // Lever arm: always estimated to be tested; used only when adopted.
    let lever = lever_fit(&refs, &turn, &y, &accel_k, &accel_b, &accel, opts);
    let centripetal: Vec<Vector3<f64>> = match (&lever, lever_adopted) {
        (Some((sol, _)), true) => {
            let r = Vector3::new(sol.x[0], sol.x[1], sol.x[2]);
            refs.iter()
                .map(|s| {
                    let w = s.angular_rate_dps * DEG;
                    w.cross(&w.cross(&r)) / G0_MPS2
                })
                .collect()
        }
        _ => zero.clone(),
    };
    let final_plan = if lever_adopted {
        plan(&refs, &turn, opts, &gyro_terms(&opts.terms), &centripetal)?
    } else {
        base
    };
    let mut gyro = Vec::new();
    for (k, (row, m, c)) in final_plan.gyro.iter().enumerate() {
        let (sol, chi) = solve_row(row, m, c, &row_data(row, &y, 3 + k), has_noise);
        chi2[3 + k] = chi2_per_dof(row, chi, has_noise);
        gyro.push(sol);
    }
    let lever_sol = lever.as_ref().filter(|_| lever_adopted).map(|(s, _)| s);
    let (model, sigma) = assemble(&accel, &gyro, &opts.terms, lever_sol);

    let mut terms = Vec::new();
    for t in Term::ALL {
        let test = if t == Term::LeverArm {
            lever.as_ref().map(|(sol, test)| TermTest {
                adopted: lever_adopted,
                value: [0, 1, 2].map(|k| sol.x[k] * 1e3),
                sigma: [0, 1, 2].map(|k| sol.cov[(k, k)].max(0.0).sqrt() * 1e3),
                ..test.clone()
            })
        } else {
            Some(gyro_term_test(&refs, &turn, opts, &y, &centripetal, t, &gyro)?)
        };
        terms.extend(test);
    }

    let diagnostics = diagnose(steps, opts, &accel, &final_plan, &gyro, &turn);
    let rms = |s: &Solution| (s.residuals.norm_squared() / s.residuals.len().max(1) as f64).sqrt();
    let statics = refs.iter().filter(|s| s.kind == StepKind::Static).count();
    Ok(FitResult {
        model,
        sigma,
        estimator: effective(opts),
        sigma_source: match &opts.noise {
            Some(n) => SigmaSource {
                kind: "noise-model",
                detail: n.source.clone(),
                run_noise: None,
                sample_rate_hz: None,
            },
            None => SigmaSource {
                kind: "residuals",
                detail: "no noise model: the thesis method, its step means taken as white with the residuals' \
                         variance"
                    .into(),
                run_noise: None,
                sample_rate_hz: None,
            },
        },
        chi2_per_dof: chi2,
        accel_residual_rms_g: Vector3::new(rms(&accel[0]), rms(&accel[1]), rms(&accel[2])),
        gyro_residual_rms_dps: Vector3::new(rms(&gyro[0]), rms(&gyro[1]), rms(&gyro[2])),
        static_steps: statics,
        rate_steps: refs.len() - statics,
        terms,
        diagnostics,
    })
}

/// What [`NoiseModel::source`] says of a model estimated from the run, and what the result's σ source says.
pub const RUN_NOISE_SOURCE: &str = "estimated from this run";

/// The fit without a given noise model: the noise estimated per channel from the run's own dwells and step
/// means (see [`run_noise`]), then GLS under the best model, each parameter's σ widened by its
/// likelihood-weighted mean over the models of the 68 % region. Where a channel gives no estimate, the thesis method with σ from the residuals, saying why.
fn fit_with_run_noise(steps: &[StepData], refs: &[StepRef], opts: &FitOptions, rate_hz: f64) -> Result<FitResult> {
    if !(rate_hz.is_finite() && rate_hz > 0.0) {
        return Err(Error::Fit(format!(
            "the sample rate {rate_hz} Hz is not positive: the noise cannot be estimated from the run"
        )));
    }
    let silent = ChannelNoise::default();
    let model = |ch: [ChannelNoise; 6]| NoiseModel {
        sample_rate_hz: rate_hz,
        accel_g: [ch[0], ch[1], ch[2]],
        gyro_dps: [ch[3], ch[4], ch[5]],
        source: RUN_NOISE_SOURCE.to_string(),
    };
    // The covariance every model shares (turning parts, the fixture): the row's with a silent noise model.
    let shared = FitOptions {
        noise: Some(model([silent; 6])),
        estimate_noise_at_hz: None,
        ..opts.clone()
    };
    let turn = turnings(refs, &shared);
    let zero = vec![Vector3::zeros(); refs.len()];
    let y = means(steps);
    let statics: Vec<usize> = (0..refs.len()).filter(|&i| refs[i].kind == StepKind::Static).collect();
    let mut estimates: Vec<ChannelEstimate> = Vec::new();
    let mut failures = Vec::new();
    for row_k in 0..6 {
        let row = if row_k < 3 {
            accel_row(refs, row_k)
        } else {
            gyro_row(refs, &turn, &zero, row_k - 3, &gyro_terms(&opts.terms))
        };
        // DwellStats keeps gyro x y z, then accel x y z.
        let stats_ch = if row_k < 3 { row_k + 3 } else { row_k - 3 };
        let dwells: Vec<Dwell> = statics
            .iter()
            .map(|&i| Dwell {
                samples: steps[i].samples(),
                variance: steps[i].stats.variance(stats_ch),
            })
            .collect();
        let blocks: Vec<(u64, u64)> = row.steps.iter().map(|&i| refs[i].block()).collect();
        let base = row.covariance(refs, &shared, row_k);
        let data = row_data(&row, &y, row_k);
        let between = run_noise::Between {
            a: &row.a,
            y: &data,
            blocks: &blocks,
            base: &base,
        };
        let name = crate::noise::Channel::ACCEL_FIRST[row_k].name();
        match run_noise::estimate_channel(name, rate_hz, &dwells, &between) {
            Ok(e) => estimates.push(e),
            Err(why) => failures.push(why),
        }
    }
    if !failures.is_empty() {
        let mut r = fit(
            steps,
            &FitOptions {
                estimate_noise_at_hz: None,
                ..opts.clone()
            },
        )?;
        r.sigma_source.detail = format!(
            "the noise could not be estimated from this run ({}): the thesis method, its step means taken as \
             white with the residuals' variance, which understates the σ of an IMU whose bias wanders",
            failures.join("; ")
        );
        return Ok(r);
    }
    let best = model(std::array::from_fn(|k| estimates[k].noise));
    let with = |m: NoiseModel| FitOptions {
        noise: Some(m),
        estimate_noise_at_hz: None,
        ..opts.clone()
    };
    let mut result = fit(steps, &with(best))?;
    // Each parameter's σ widened by its row's factor: its variance averaged over the models the data allow.
    let mut factor = std::collections::HashMap::new();
    for (row_k, e) in estimates.iter().enumerate() {
        let names = if row_k < 3 {
            accel_names(row_k)
        } else {
            gyro_names(row_k - 3, &gyro_terms(&opts.terms))
        };
        factor.extend(names.into_iter().zip(e.sigma_factor.iter().copied()));
    }
    result.sigma = widened(&result.sigma, &factor)?;
    let notes: Vec<String> = estimates.iter().flat_map(|e| e.notes.clone()).collect();
    // gx … az, as the noise analyses list them.
    estimates.rotate_left(3);
    result.sigma_source = SigmaSource {
        kind: "run",
        detail: if notes.is_empty() {
            format!("{RUN_NOISE_SOURCE}: white noise inside the dwells, Gauss-Markov bias between the steps (REML); σ widened by their mean over the models within 1σ")
        } else {
            format!("{RUN_NOISE_SOURCE}; {}", notes.join("; "))
        },
        run_noise: Some(estimates),
        sample_rate_hz: Some(rate_hz),
    };
    Ok(result)
}

/// `sigma` with each parameter named in `factor` (as the rows name them: `gyroscope.bias_dps.x`) multiplied
/// by its factor.
fn widened(sigma: &Sigma, factor: &std::collections::HashMap<String, f64>) -> Result<Sigma> {
    use serde_json::Value;
    fn walk(v: &mut Value, name: &str, factor: &std::collections::HashMap<String, f64>) {
        match v {
            Value::Number(n) => {
                if let (Some(f), Some(x)) = (factor.get(name), n.as_f64()) {
                    if let Some(m) = serde_json::Number::from_f64(x * f) {
                        *n = m;
                    }
                }
            }
            Value::Array(xs) => {
                for (k, x) in xs.iter_mut().enumerate() {
                    walk(x, &format!("{name}.{}", XYZ[k.min(2)]), factor);
                }
            }
            Value::Object(m) => {
                for (key, x) in m.iter_mut() {
                    let path = if name.is_empty() {
                        key.clone()
                    } else {
                        format!("{name}.{key}")
                    };
                    walk(x, &path, factor);
                }
            }
            _ => {}
        }
    }
    let fail = |e: serde_json::Error| Error::Fit(format!("σ: {e}"));
    let mut v = serde_json::to_value(sigma).map_err(fail)?;
    walk(&mut v, "", factor);
    serde_json::from_value(v).map_err(fail)
}

/// F-test and BIC of adding the term `t` to the adopted gyro terms (or, when adopted, of removing it).
fn gyro_term_test(
    refs: &[StepRef],
    turn: &[Turning],
    opts: &FitOptions,
    y: &[[f64; 6]],
    centripetal: &[Vector3<f64>],
    t: Term,
    adopted_sol: &[Solution],
) -> Result<TermTest> {
    let adopted = opts.terms.contains(&t);
    let mut asked = opts.terms.clone();
    asked.push(t);
    let with = gyro_terms(&asked);
    let without: Vec<Term> = with.iter().copied().filter(|x| *x != t).collect();
    let gls = FitOptions {
        estimator: Estimator::Gls,
        ..opts.clone()
    };
    let chi = |terms: &[Term]| -> Result<(f64, usize, usize, Vec<Solution>)> {
        let p = plan(refs, turn, &gls, terms, centripetal)?;
        let (mut chi2, mut n, mut params, mut sols) = (0.0, 0, 0, Vec::new());
        for (k, (row, m, c)) in p.gyro.iter().enumerate() {
            let sol = assess(&row.a, m, c, &row_data(row, y, 3 + k));
            chi2 += sol.chi2;
            n += row.a.nrows();
            params += row.a.ncols();
            sols.push(sol);
        }
        Ok((chi2, n, params, sols))
    };
    let (chi1, n, p1, sols) = match chi(&with) {
        Ok(v) => v,
        // A term the procedure cannot determine is simply not supported.
        Err(_) => return Ok(untestable(t, adopted)),
    };
    let (chi0, _, _, _) = chi(&without)?;
    let q = 3usize;
    let (f, dof2, p_value, delta_bic) = nested_test(chi0, chi1, n, p1, q, opts.noise.is_some());
    let j = 5 + with.iter().position(|x| *x == t).unwrap_or(0);
    let source = if adopted { adopted_sol } else { &sols };
    Ok(TermTest {
        term: t,
        field: t.field(),
        adopted,
        offered: !adopted && p_value < 1e-3 && delta_bic < 0.0,
        f,
        dof: (q, dof2),
        p_value,
        delta_bic,
        value: [0, 1, 2].map(|k| source[k].x[j] * 1e6),
        sigma: [0, 1, 2].map(|k| source[k].cov[(j, j)].max(0.0).sqrt() * 1e6),
    })
}

/// Adding `q` unknowns took the residuals' χ² from `chi0` to `chi1` with `n` observations and `p1` unknowns:
/// the F statistic, its second degrees of freedom, its p-value, and the change in BIC (known variance with a
/// noise model; otherwise the residual-variance form).
fn nested_test(chi0: f64, chi1: f64, n: usize, p1: usize, q: usize, noise: bool) -> (f64, usize, f64, f64) {
    let dof2 = n.saturating_sub(p1).max(1);
    let f = ((chi0 - chi1) / q as f64) / (chi1 / dof2 as f64);
    let p_value = FisherSnedecor::new(q as f64, dof2 as f64)
        .map(|d| 1.0 - d.cdf(f.max(0.0)))
        .unwrap_or(f64::NAN);
    let penalty = q as f64 * (n as f64).ln();
    let delta_bic = if noise {
        chi1 - chi0 + penalty
    } else {
        n as f64 * (chi1 / chi0).ln() + penalty
    };
    (f, dof2, p_value, delta_bic)
}

fn untestable(t: Term, adopted: bool) -> TermTest {
    TermTest {
        term: t,
        field: t.field(),
        adopted,
        offered: false,
        f: f64::NAN,
        dof: (3, 0),
        p_value: f64::NAN,
        delta_bic: f64::NAN,
        value: [f64::NAN; 3],
        sigma: [f64::NAN; 3],
    }
}

/// The lever-arm stage and its test against r = 0. `None` when no rate step has a steady specific force.
#[allow(clippy::too_many_arguments)]
fn lever_fit(
    refs: &[StepRef],
    turn: &[Turning],
    y: &[[f64; 6]],
    accel_k: &Matrix3<f64>,
    accel_b: &Vector3<f64>,
    accel: &[Solution],
    opts: &FitOptions,
) -> Option<(Solution, TermTest)> {
    let row = lever_row(refs, turn, accel_k);
    if row.steps.len() < 2 {
        return None;
    }
    let n = row.a.nrows();
    // Observations: the residual of each rate step's accel mean from the static fit.
    let mut obs = DVector::zeros(n);
    for k in 0..3 {
        for (r, &i) in row.steps.iter().enumerate() {
            let pred = (accel_k.row(k) * refs[i].specific_force_g)[0] + accel_b[k];
            obs[3 * r + k] = y[i][k] - pred;
        }
    }
    let c = lever_covariance(refs, &row, opts, accel);
    let m = map_for(opts, &row, &c).ok()?;
    let (sol, chi1) = solve_row(&row, &m, &c, &obs, opts.noise.is_some());
    let chi0 = {
        c.clone()
            .cholesky()
            .and_then(|ch| ch.l().solve_lower_triangular(&obs))
            .map_or(f64::NAN, |r| r.norm_squared())
    };
    let q = 3usize;
    let (f, dof2, p_value, delta_bic) = nested_test(chi0, chi1, n, q, q, opts.noise.is_some());
    let adopted = opts.terms.contains(&Term::LeverArm);
    let test = TermTest {
        term: Term::LeverArm,
        field: Term::LeverArm.field(),
        adopted,
        offered: !adopted && p_value < 1e-3 && delta_bic < 0.0,
        f,
        dof: (q, dof2),
        p_value,
        delta_bic,
        value: [0.0; 3],
        sigma: [0.0; 3],
    };
    Some((sol, test))
}

/// The covariance of the lever-arm stage's observations, sensor after sensor: the rate steps' accel means
/// under the noise model, plus the static fit's error `a_iᵀ Cov a_j` (`accel`, the static rows), which is
/// common to every rate step of one orientation and must be in C for σ to be honest. Without a noise model,
/// unit variance.
fn lever_covariance(refs: &[StepRef], row: &Row, opts: &FitOptions, accel: &[Solution]) -> DMatrix<f64> {
    let n = row.a.nrows();
    let mut c = DMatrix::zeros(n, n);
    let blocks: Vec<(u64, u64)> = row.steps.iter().map(|&i| refs[i].block()).collect();
    let design: Vec<DVector<f64>> = row
        .steps
        .iter()
        .map(|&i| {
            let f = refs[i].specific_force_g;
            DVector::from_vec(vec![f[0], f[1], f[2], 1.0])
        })
        .collect();
    for k in 0..3 {
        let ck = match channel_noise(opts, k) {
            Some((m, ch)) => m.covariance(ch, &blocks),
            None => DMatrix::identity(blocks.len(), blocks.len()),
        };
        for r in 0..blocks.len() {
            for r2 in 0..blocks.len() {
                let static_fit = if opts.noise.is_some() {
                    (design[r].transpose() * &accel[k].cov * &design[r2])[(0, 0)]
                } else {
                    0.0
                };
                c[(3 * r + k, 3 * r2 + k)] = ck[(r, r2)] + static_fit;
            }
        }
    }
    c
}

/// Standardised residuals per step, and with a noise model the in-dwell tests: the means of six blocks of
/// the dwell against their covariance (a bump, a drift, a table not settled), and the in-dwell variance
/// against the model's (vibration, a noisy channel).
fn diagnose(
    steps: &[StepData],
    opts: &FitOptions,
    accel: &[Solution],
    plan: &Plan,
    gyro: &[Solution],
    turn: &[Turning],
) -> Diagnostics {
    let mut worst: Vec<(f64, &'static str)> = vec![(0.0, CHANNELS[0]); steps.len()];
    let mut flags: Vec<Vec<String>> = vec![Vec::new(); steps.len()];
    let rows = plan
        .accel
        .iter()
        .zip(accel)
        .chain(plan.gyro.iter().zip(gyro))
        .enumerate();
    for (ch, ((row, _, _), sol)) in rows {
        for (r, &i) in row.steps.iter().enumerate() {
            let z = sol.z[r];
            if z.abs() > worst[i].0 {
                worst[i] = (z.abs(), CHANNELS[ch]);
            }
            if z.abs() > RESIDUAL_FLAG_SIGMA {
                flags[i].push(format!("residual {z:+.1}σ on {}", CHANNELS[ch]));
            }
        }
    }
    let in_dwell = opts.noise.is_some();
    if let Some(noise) = &opts.noise {
        for (i, s) in steps.iter().enumerate() {
            for (ch, name) in CHANNELS.iter().enumerate() {
                let model = if ch < 3 {
                    &noise.accel_g[ch]
                } else {
                    &noise.gyro_dps[ch - 3]
                };
                // The fit's channels are accelerometers first; the dwell statistics', gyros first.
                let col = if ch < 3 { ch + 3 } else { ch - 3 };
                let turning = if ch < 3 {
                    turn[i].force_g[ch] > TURNING_FORCE_LIMIT_G
                } else {
                    turn[i].earth_dps[ch - 3] > 0.0
                };
                flags[i].extend(in_dwell_flags(
                    &s.stats,
                    col,
                    s.first_sample,
                    noise,
                    model,
                    turning,
                    name,
                ));
            }
        }
    }
    let steps_out: Vec<StepDiagnostic> = steps
        .iter()
        .zip(worst.iter().zip(flags))
        .map(|(s, ((z, ch), f))| StepDiagnostic {
            index: s.index,
            max_abs_z: *z,
            channel: ch,
            flags: f,
        })
        .collect();
    Diagnostics {
        flagged: steps_out
            .iter()
            .filter(|d| !d.flags.is_empty())
            .map(|d| d.index)
            .collect(),
        steps: steps_out,
        in_dwell_tests: in_dwell,
    }
}

/// The in-dwell tests of channel `col` of a dwell whose first sample is `first`.
fn in_dwell_flags(
    stats: &DwellStats,
    col: usize,
    first: u64,
    noise: &NoiseModel,
    model: &ChannelNoise,
    turning: bool,
    name: &str,
) -> Vec<String> {
    let mut out = Vec::new();
    let n = stats.len();
    if n < 10 * DWELL_BLOCKS as u64 {
        return out;
    }
    let var = stats.variance(col);
    let expect = model.in_block_variance(noise.sample_rate_hz, n);
    let z_var = (var / expect - 1.0) / (2.0 / (n - 1) as f64).sqrt();
    if z_var > RESIDUAL_FLAG_SIGMA {
        out.push(format!(
            "in-dwell variance {:.2}× the noise model's on {name}",
            var / expect
        ));
    }
    if turning {
        // What turns with the table moves the block means by design.
        return out;
    }
    let Some((means, len)) = stats.block_means(col) else {
        return out;
    };
    let blocks: Vec<(u64, u64)> = (0..DWELL_BLOCKS as u64)
        .map(|b| (first + b * len, first + (b + 1) * len))
        .collect();
    let m = DVector::from_row_slice(&means);
    let c = noise.covariance(model, &blocks);
    let ones = DMatrix::from_element(blocks.len(), 1, 1.0);
    let Ok(est) = estimator(&ones, Some(&c), &["mean".to_string()]) else {
        return out;
    };
    let chi2 = assess(&ones, &est, &c, &m).chi2;
    let p = ChiSquared::new((DWELL_BLOCKS - 1) as f64)
        .map(|d| 1.0 - d.cdf(chi2))
        .unwrap_or(f64::NAN);
    if p < IN_DWELL_FLAG_P {
        out.push(format!(
            "in-dwell mean moves on {name} (χ² {chi2:.0} for {} dof, p {p:.1e})",
            DWELL_BLOCKS - 1
        ));
    }
    out
}

/// The covariance the estimator will have for steps with these references and timings, before any data:
/// the procedure planner's prediction. Needs a noise model.
pub fn predict(refs: &[StepRef], opts: &FitOptions) -> Result<Sigma> {
    let Some(noise) = &opts.noise else {
        return Err(Error::Fit(
            "a prediction needs a noise model (an IMU profile or a noise analysis)".into(),
        ));
    };
    noise.validate()?;
    check_steps(refs)?;
    let zero = vec![Vector3::zeros(); refs.len()];
    let turn = turnings(refs, opts);
    let p = plan(refs, &turn, opts, &gyro_terms(&opts.terms), &zero)?;
    let cov = |row: &Row, m: &DMatrix<f64>, c: &DMatrix<f64>| Solution {
        x: DVector::zeros(row.a.ncols()),
        cov: m * c * m.transpose(),
        residuals: DVector::zeros(0),
        chi2: 0.0,
        z: DVector::zeros(0),
    };
    let accel: Vec<Solution> = p.accel.iter().map(|(r, m, c)| cov(r, m, c)).collect();
    let gyro: Vec<Solution> = p.gyro.iter().map(|(r, m, c)| cov(r, m, c)).collect();
    let lever = if opts.terms.contains(&Term::LeverArm) {
        let row = lever_row(refs, &turn, &Matrix3::identity());
        let c = lever_covariance(refs, &row, opts, &accel);
        let m = map_for(opts, &row, &c)?;
        Some(cov(&row, &m, &c))
    } else {
        None
    };
    Ok(assemble(&accel, &gyro, &opts.terms, lever.as_ref()).1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::Calibration;
    use crate::procedure::{thesis, Context};

    /// Step data that the model produces exactly from the references, with `n` identical samples, the
    /// steps 5000 samples apart.
    fn synthetic(model: &ErrorModel, n: usize) -> Vec<StepData> {
        thesis(&Context::default())
            .steps
            .iter()
            .enumerate()
            .map(|(i, s)| StepData {
                index: s.index,
                kind: s.kind,
                specific_force_g: s.specific_force_g,
                angular_rate_dps: s.angular_rate_dps,
                first_sample: 5000 * i as u64,
                stats: DwellStats::constant(
                    model.gyro_output_dps(&s.angular_rate_dps, &s.specific_force_g).into(),
                    model.accel_output_g(&s.specific_force_g).into(),
                    n as u64,
                ),
            })
            .collect()
    }

    /// Thesis Table 7.
    fn table7() -> Option<NoiseModel> {
        let ch = |white, sigma, tau| ChannelNoise {
            white_density: white,
            gm_sigma: sigma,
            gm_tau_s: tau,
        };
        Some(NoiseModel {
            sample_rate_hz: 1000.0,
            gyro_dps: [ch(0.0015, 0.005, 15.0); 3],
            accel_g: [ch(0.00027, 0.0005, 1.0); 3],
            source: "Table 7".into(),
        })
    }

    #[test]
    fn exact_data_gives_the_exact_model_with_either_estimator() {
        let truth = Calibration::thesis_table6();
        for estimator in [Estimator::Ols, Estimator::Gls] {
            let opts = FitOptions {
                estimator,
                noise: table7(),
                ..FitOptions::default()
            };
            let r = fit(&synthetic(&truth.model(), 3), &opts).unwrap();
            for ((name, t), (_, e)) in truth.named_values().iter().zip(r.model.calibration().named_values()) {
                assert!(
                    (t - e).abs() <= 1e-9 * t.abs().max(1.0),
                    "{estimator:?} {name}: {t} vs {e}"
                );
            }
            assert_eq!((r.static_steps, r.rate_steps), (27, 60));
            assert_eq!(r.estimator, estimator);
        }
        let no_noise = fit(&synthetic(&truth.model(), 3), &FitOptions::default()).unwrap();
        assert_eq!(
            (no_noise.estimator, no_noise.sigma_source.kind),
            (Estimator::Ols, "residuals")
        );
    }

    /// The cube's squareness as stated uncertainty: over many runs of the single-axis thesis in which each
    /// placement tilts the IMU by a random δ of the stated σ (and the sensors are otherwise ideal and
    /// noiseless), the misalignments scatter as the fit's σ says; without the fixture in the fit, its σ is
    /// far too small.
    #[test]
    fn fixture_squareness_enters_sigma_as_the_misalignment_it_causes() {
        use crate::geometry::cube::Cube;
        use rand::{Rng, SeedableRng};
        // At the pole Earth rate is vertical: no turning part for the rate steps' variance, which these
        // noiseless data would not have.
        let site = Site {
            latitude_deg: 90.0,
            ..Site::default()
        };
        let ctx = Context {
            site,
            ..Context::default()
        };
        let p = crate::procedure::adapt::thesis_on_one_axis(&ctx, &Cube::NOMINAL).unwrap();
        let sigma_rad = (60.0f64 / 3600.0).to_radians();
        let cube = Cube {
            squareness_arcsec: 60.0,
            ..Cube::NOMINAL
        };
        let tilt = crate::procedure::adapt::fixture_tilt(&p, &cube).unwrap();
        assert!((tilt.sigma_rad - sigma_rad).abs() < 1e-15);
        assert_eq!(tilt.placement.values().max(), Some(&5));
        let ch = |white| ChannelNoise {
            white_density: white,
            gm_sigma: 0.0,
            gm_tau_s: 1.0,
        };
        let quiet = NoiseModel {
            sample_rate_hz: 1000.0,
            gyro_dps: [ch(1e-7); 3],
            accel_g: [ch(1e-9); 3],
            source: "nearly none".into(),
        };
        let with = FitOptions {
            noise: Some(quiet.clone()),
            fixture: Some(tilt),
            site,
            ..FitOptions::default()
        };
        let without = FitOptions {
            noise: Some(quiet),
            site,
            ..FitOptions::default()
        };
        let ideal = ErrorModel::identity();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(19);
        let trials = 300;
        let mut values: Vec<Vec<(String, f64)>> = Vec::new();
        let mut predicted = Vec::new();
        for t in 0..trials {
            let tilts: Vec<Vector3<f64>> = (0..6)
                .map(|_| Vector3::from_fn(|_, _| sigma_rad * rng.sample::<f64, _>(rand_distr::StandardNormal)))
                .collect();
            let steps: Vec<StepData> = p
                .steps
                .iter()
                .enumerate()
                .map(|(i, s)| {
                    let d = tilts[with.fixture.as_ref().unwrap().placement[&s.index] as usize];
                    // The IMU turned by δ sees its inputs turned back by it.
                    let r = nalgebra::Rotation3::new(d).inverse();
                    let (f, w) = (r * s.specific_force_g, r * s.angular_rate_dps);
                    StepData {
                        index: s.index,
                        kind: s.kind,
                        specific_force_g: s.specific_force_g,
                        angular_rate_dps: s.angular_rate_dps,
                        first_sample: 5000 * i as u64,
                        stats: DwellStats::constant(
                            ideal.gyro_output_dps(&w, &f).into(),
                            ideal.accel_output_g(&f).into(),
                            3,
                        ),
                    }
                })
                .collect();
            let r = fit(&steps, &with).unwrap();
            values.push(r.model.calibration().named_values());
            if t == 0 {
                predicted = r.sigma.as_calibration().named_values();
                let bare = fit(&steps, &without).unwrap().sigma.as_calibration().named_values();
                for ((n, a), (_, b)) in predicted.iter().zip(&bare) {
                    if n.contains("misalignment") {
                        eprintln!("{n}: σ {a:.4} with the fixture, {b:.4} without");
                        assert!(*b < 0.1 * a, "{n}: without the fixture σ {b} against {a}");
                    }
                }
            }
        }
        let mut ratios = Vec::new();
        for (j, (name, sigma)) in predicted.iter().enumerate() {
            if !name.contains("misalignment") {
                continue;
            }
            let xs: Vec<f64> = values.iter().map(|v| v[j].1).collect();
            let mean = xs.iter().sum::<f64>() / xs.len() as f64;
            let sd = (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (xs.len() - 1) as f64).sqrt();
            assert!(
                mean.abs() < 4.0 * sd / (xs.len() as f64).sqrt() + 1e-9,
                "{name}: mean {mean}, sd {sd}"
            );
            ratios.push(sd / sigma);
        }
        assert_eq!(ratios.len(), 12);
        eprintln!("empirical/predicted σ of the 12 misalignments: {ratios:.3?}");
        let mean_ratio = ratios.iter().sum::<f64>() / ratios.len() as f64;
        assert!((0.9..1.1).contains(&mean_ratio), "empirical/predicted σ: {ratios:?}");
        for r in &ratios {
            assert!((0.75..1.3).contains(r), "empirical/predicted σ: {ratios:?}");
        }
    }

    #[test]
    fn missing_rate_steps_are_reported_not_solved() {
        let data = synthetic(&Calibration::thesis_table6().model(), 1);
        let e = fit(&data[..27], &FitOptions::default()).unwrap_err().to_string();
        assert!(
            e.contains("no step turns about IMU x") && e.contains("rate steps"),
            "{e}"
        );
    }

    #[test]
    fn empty_steps_are_named() {
        let mut data = synthetic(&Calibration::thesis_table6().model(), 1);
        data[4].stats.clear();
        assert!(fit(&data, &FitOptions::default())
            .unwrap_err()
            .to_string()
            .contains("[5]"));
    }

    #[test]
    fn optional_terms_are_recovered_exactly_from_exact_data() {
        let mut truth = Calibration::thesis_table6();
        truth.gyroscope.scale_factor_asymmetry_ppm = Some([300.0, -200.0, 150.0]);
        truth.gyroscope.nonlinearity_ppm_per_dps = Some([0.8, -0.5, 1.2]);
        for noise in [None, table7()] {
            let opts = FitOptions {
                terms: vec![Term::Asymmetry, Term::Nonlinearity],
                noise,
                ..FitOptions::default()
            };
            let r = fit(&synthetic(&truth.model(), 2), &opts).unwrap();
            let got = r.model.calibration();
            for ((name, t), (n2, e)) in truth.named_values().iter().zip(got.named_values()) {
                assert_eq!(name, &n2);
                assert!((t - e).abs() <= 1e-7 * t.abs().max(1.0), "{name}: {t} vs {e}");
            }
        }
    }

    #[test]
    fn a_procedure_without_the_excitation_names_what_is_not_observable() {
        // Only rate steps about z and statics: x and y scale factors cannot be told from the rest.
        let mut data = synthetic(&Calibration::thesis_table6().model(), 1);
        for s in data.iter_mut().filter(|s| s.kind == StepKind::Rate) {
            s.angular_rate_dps = Vector3::new(0.0, 0.0, s.angular_rate_dps.norm() * 0.1 + 0.6);
        }
        let e = fit(&data, &FitOptions::default()).unwrap_err().to_string();
        assert!(e.contains("no step turns about IMU x"), "{e}");
    }

    #[test]
    fn earth_rate_in_the_references_keeps_gyro_bias_and_g_sensitivity_right() {
        let truth = Calibration::thesis_table6().model();
        let exact = synthetic(&truth, 2);
        let p = thesis(&Context::default());
        // The thesis's references: commanded rates only, no Earth rate.
        let mut without = exact.clone();
        for (s, step) in without.iter_mut().zip(&p.steps) {
            s.angular_rate_dps = match step.demand.iter().find_map(|d| match d {
                crate::procedure::AxisDemand::RateDps(r) => Some(*r),
                _ => None,
            }) {
                Some(r) => {
                    s.angular_rate_dps.normalize()
                        * r.abs()
                        * s.angular_rate_dps.normalize().dot(&s.angular_rate_dps).signum()
                }
                None => Vector3::zeros(),
            };
        }
        let earth_dps = EARTH_RATE_RADPS / DEG;
        let opts = FitOptions {
            noise: table7(),
            ..FitOptions::default()
        };
        let good = fit(&exact, &opts).unwrap();
        let bad = fit(&without, &opts).unwrap();
        let err = |r: &FitResult| r.model.gyro_bias_dps - truth.gyro_bias_dps;
        assert!(err(&good).norm() < 1e-9, "{}", err(&good));
        // Left out, Earth rate lands in the bias: of its size, and above the bias's σ (~0.0014 deg/s).
        // Left out, Earth rate's vertical part Ω·sin φ rides on gravity: it lands in the g-sensitivity, at
        // well above its σ (~0.0015 deg/s/g), and what is left of it in the bias.
        let vertical = earth_dps * Site::default().latitude_deg.to_radians().sin();
        let g_err = bad.model.gyro_g_sens_dps_per_g - truth.gyro_g_sens_dps_per_g;
        for k in 0..3 {
            assert!(
                (g_err[k] - vertical).abs() < 0.25 * vertical,
                "G error {g_err} vs Ω sin φ {vertical}"
            );
        }
        assert!(err(&bad).norm() > 3e-4, "bias error {}", err(&bad));
    }

    #[test]
    fn a_rank_deficient_design_names_the_parameters_it_cannot_see() {
        let mut data = synthetic(&Calibration::thesis_table6().model(), 1);
        // Every static step the same way up: scale factor and bias of the accelerometers are inseparable.
        for s in data.iter_mut().filter(|s| s.kind == StepKind::Static) {
            s.specific_force_g = Vector3::new(0.0, 0.0, 1.0);
        }
        let e = fit(&data, &FitOptions::default()).unwrap_err().to_string();
        assert!(
            e.contains("rank deficient")
                && e.contains("accelerometer.scale_factor_ppm.x")
                && e.contains("accelerometer.bias_mg.x"),
            "{e}"
        );
    }
}
