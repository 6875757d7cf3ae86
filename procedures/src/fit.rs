//! Least-squares estimation of the IMU error model from step means (thesis section 5.1.5).
//!
//! - Accelerometers, per sensor row k, over the static steps: `ã_k = K_k · f + b_k` (4 unknowns).
//! - Gyroscopes in two stages, as the thesis does:
//!   1. over the rate steps, per row: `w̃_k = K_k · ω + b_k + G_k f_k` (5 unknowns), for K = I + S + M;
//!   2. with K fixed, `w̃_k − K_k · ω = b_k + G_k f_k` (2 unknowns), for b and G, over the static steps
//!      and the rate steps about axis k itself.
//!
//!   Those are the steps whose reference for sensor k is exact: the static steps' references are exact
//!   (Earth rate included), and the horizontal Earth rate that a rate step's reference leaves out turns
//!   in the plane of the other two axes, reaching sensor k only through its misalignment (≤ 1 %). Adding
//!   those 20 rate steps to the thesis's 27 static ones cuts the g-sensitivity error by a third.
//!
//! Each step mean has equal weight, as in the thesis.

use crate::model::ErrorModel;
use crate::procedure::StepKind;
use crate::{Error, Result};
use nalgebra::{DMatrix, DVector, Matrix3, Vector3};

/// The samples of one step's dwell with its reference inputs.
#[derive(Debug, Clone, PartialEq)]
pub struct StepData {
    pub index: u32,
    pub kind: StepKind,
    pub specific_force_g: Vector3<f64>,
    pub angular_rate_dps: Vector3<f64>,
    pub gyro_dps: Vec<[f64; 3]>,
    pub accel_g: Vec<[f64; 3]>,
}

impl StepData {
    pub fn mean_gyro_dps(&self) -> Vector3<f64> {
        mean(&self.gyro_dps)
    }
    pub fn mean_accel_g(&self) -> Vector3<f64> {
        mean(&self.accel_g)
    }
}

fn mean(v: &[[f64; 3]]) -> Vector3<f64> {
    let s = v.iter().fold(Vector3::zeros(), |acc, x| acc + Vector3::from(*x));
    s / v.len().max(1) as f64
}

/// The fit: the estimated model and the RMS of the step-mean residuals per sensor.
#[derive(Debug, Clone, PartialEq)]
pub struct FitResult {
    pub model: ErrorModel,
    pub accel_residual_rms_g: Vector3<f64>,
    pub gyro_residual_rms_dps: Vector3<f64>,
    pub static_steps: usize,
    pub rate_steps: usize,
}

/// True for a rate step whose reference rate lies along IMU axis `k`.
fn turns_about(s: &StepData, k: usize) -> bool {
    let w = s.angular_rate_dps;
    w[k].abs() >= MIN_RATE_EXCITATION_DPS && (0..3).all(|j| j == k || w[j].abs() < 1e-6 * w[k].abs().max(1.0))
}

/// Smallest reference rate about each IMU axis that counts as a rate step for the gyro scale factor.
pub const MIN_RATE_EXCITATION_DPS: f64 = 0.5;

/// Solves `A x = y` in the least-squares sense; errors when A does not determine x.
fn lstsq(a: &DMatrix<f64>, y: &DVector<f64>, what: &str) -> Result<(DVector<f64>, f64)> {
    let svd = a.clone().svd(true, true);
    let s_max = svd.singular_values.max();
    let s_min = svd.singular_values.min();
    // Written so that NaN singular values also count as rank deficient.
    if s_min.is_nan() || s_min <= s_max * 1e-10 {
        return Err(Error::Fit(format!(
            "the steps do not determine the {what} (the design matrix is rank deficient): \
             the procedure needs static positions that turn each axis through gravity and rate steps about each axis"
        )));
    }
    let x = svd.solve(y, 0.0).map_err(|e| Error::Fit(e.to_string()))?;
    let r = a * &x - y;
    Ok((x, (r.norm_squared() / r.len() as f64).sqrt()))
}

/// Fits the error model to the step data.
pub fn fit(steps: &[StepData]) -> Result<FitResult> {
    let empty: Vec<_> = steps
        .iter()
        .filter(|s| s.gyro_dps.is_empty())
        .map(|s| s.index)
        .collect();
    if !empty.is_empty() {
        return Err(Error::Fit(format!("steps {empty:?} have no samples")));
    }
    let statics: Vec<&StepData> = steps.iter().filter(|s| s.kind == StepKind::Static).collect();
    let rate_steps = steps.len() - statics.len();
    if statics.len() < 4 {
        return Err(Error::Fit(format!(
            "{} static steps: the accelerometer fit needs at least 4",
            statics.len()
        )));
    }
    if steps.len() < 5 {
        return Err(Error::Fit(format!(
            "{} steps: the gyroscope fit needs at least 5",
            steps.len()
        )));
    }

    // Earth rate alone makes the rate columns numerically full rank, but far too weak to fit scale factors.
    for (c, axis) in ["x", "y", "z"].iter().enumerate() {
        let max_dps = steps.iter().map(|s| s.angular_rate_dps[c].abs()).fold(0.0, f64::max);
        if max_dps < MIN_RATE_EXCITATION_DPS {
            return Err(Error::Fit(format!(
                "no step turns about IMU {axis} (largest reference rate {max_dps:.4} deg/s): the gyroscope \
                 scale factor and misalignment need rate steps about each axis"
            )));
        }
    }

    let mut accel_k = Matrix3::zeros();
    let mut accel_b = Vector3::zeros();
    let mut accel_rms = Vector3::zeros();
    let a = DMatrix::from_fn(statics.len(), 4, |r, c| {
        if c < 3 {
            statics[r].specific_force_g[c]
        } else {
            1.0
        }
    });
    for k in 0..3 {
        let y = DVector::from_iterator(statics.len(), statics.iter().map(|s| s.mean_accel_g()[k]));
        let (x, rms) = lstsq(&a, &y, "accelerometer parameters")?;
        for c in 0..3 {
            accel_k[(k, c)] = x[c];
        }
        accel_b[k] = x[3];
        accel_rms[k] = rms;
    }

    let rates: Vec<&StepData> = steps.iter().filter(|s| s.kind == StepKind::Rate).collect();
    if rates.len() < 5 {
        return Err(Error::Fit(format!(
            "{} rate steps: the gyroscope scale-factor fit needs at least 5",
            rates.len()
        )));
    }
    let mut gyro_k = Matrix3::zeros();
    let mut gyro_b = Vector3::zeros();
    let mut gyro_g = Vector3::zeros();
    let mut gyro_rms = Vector3::zeros();
    for k in 0..3 {
        let a = DMatrix::from_fn(rates.len(), 5, |r, c| match c {
            0..=2 => rates[r].angular_rate_dps[c],
            3 => 1.0,
            _ => rates[r].specific_force_g[k],
        });
        let y = DVector::from_iterator(rates.len(), rates.iter().map(|s| s.mean_gyro_dps()[k]));
        let (x, rms_rate) = lstsq(&a, &y, "gyroscope scale factors and misalignments")?;
        let row = nalgebra::RowVector3::new(x[0], x[1], x[2]);
        gyro_k.set_row(k, &row);

        // The static steps, and the rate steps about axis k itself: the horizontal Earth rate left out of
        // the rate references turns in the plane of the other two axes, so sensor k's reference is exact.
        let exact: Vec<&StepData> = statics
            .iter()
            .copied()
            .chain(rates.iter().copied().filter(|s| turns_about(s, k)))
            .collect();
        let a = DMatrix::from_fn(
            exact.len(),
            2,
            |r, c| if c == 0 { 1.0 } else { exact[r].specific_force_g[k] },
        );
        let y = DVector::from_iterator(
            exact.len(),
            exact
                .iter()
                .map(|s| s.mean_gyro_dps()[k] - (row * s.angular_rate_dps)[0]),
        );
        let (x, rms_static) = lstsq(&a, &y, "gyroscope bias and g-sensitivity")?;
        gyro_b[k] = x[0];
        gyro_g[k] = x[1];
        let n = (rates.len() + statics.len()) as f64;
        gyro_rms[k] = ((rms_rate.powi(2) * rates.len() as f64 + rms_static.powi(2) * statics.len() as f64) / n).sqrt();
    }

    Ok(FitResult {
        model: ErrorModel {
            accel_k,
            accel_bias_g: accel_b,
            gyro_k,
            gyro_bias_dps: gyro_b,
            gyro_g_sens_dps_per_g: gyro_g,
            ..ErrorModel::identity()
        },
        accel_residual_rms_g: accel_rms,
        gyro_residual_rms_dps: gyro_rms,
        static_steps: statics.len(),
        rate_steps,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::Calibration;
    use crate::procedure::{thesis, Context};

    /// Step data that the model produces exactly from the references, with `n` identical samples.
    fn synthetic(model: &ErrorModel, n: usize) -> Vec<StepData> {
        thesis(&Context::default())
            .steps
            .iter()
            .map(|s| StepData {
                index: s.index,
                kind: s.kind,
                specific_force_g: s.specific_force_g,
                angular_rate_dps: s.angular_rate_dps,
                gyro_dps: vec![model.gyro_output_dps(&s.angular_rate_dps, &s.specific_force_g).into(); n],
                accel_g: vec![model.accel_output_g(&s.specific_force_g).into(); n],
            })
            .collect()
    }

    #[test]
    fn exact_data_gives_the_exact_model() {
        let truth = Calibration::thesis_table6();
        let r = fit(&synthetic(&truth.model(), 3)).unwrap();
        for ((name, t), (_, e)) in truth.named_values().iter().zip(r.model.calibration().named_values()) {
            assert!((t - e).abs() <= 1e-9 * t.abs().max(1.0), "{name}: {t} vs {e}");
        }
        assert_eq!((r.static_steps, r.rate_steps), (27, 60));
    }

    #[test]
    fn missing_rate_steps_are_reported_not_solved() {
        let data = synthetic(&Calibration::thesis_table6().model(), 1);
        let e = fit(&data[..27]).unwrap_err().to_string();
        assert!(
            e.contains("no step turns about IMU x") && e.contains("rate steps"),
            "{e}"
        );
    }

    #[test]
    fn empty_steps_are_named() {
        let mut data = synthetic(&Calibration::thesis_table6().model(), 1);
        data[4].gyro_dps.clear();
        assert!(fit(&data).unwrap_err().to_string().contains("[5]"));
    }
}
