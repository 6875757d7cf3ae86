//! Verification: compensate the raw samples (thesis eq. 5.17, 5.18) and compare them with the references.
//!
//! Per axis, over every dwell sample of every step, the residual `output − reference` is summarised by its
//! RMS and by its repeatability (1σ standard deviation), before compensation and after, as in thesis
//! Tables 12, 16 and 17. Gyro residuals are in deg/h, accelerometer residuals in mg, as the thesis gives them.

use crate::estimate::fit::StepData;
use crate::model::ErrorModel;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// RMS and repeatability of one sensor triad's residuals.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GyroStats {
    pub rms_dph: [f64; 3],
    pub repeatability_dph: [f64; 3],
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AccelStats {
    pub rms_mg: [f64; 3],
    pub repeatability_mg: [f64; 3],
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BeforeAfter<T> {
    pub before: T,
    pub after: T,
}

/// The verification JSON.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Verification {
    pub steps: usize,
    pub samples: u64,
    pub gyroscope: BeforeAfter<GyroStats>,
    pub accelerometer: BeforeAfter<AccelStats>,
}

/// Running mean and variance (Welford), per axis.
#[derive(Debug, Default, Clone, Copy)]
struct Running {
    n: u64,
    mean: Vector3<f64>,
    m2: Vector3<f64>,
    sum_sq: Vector3<f64>,
}

impl Running {
    fn push(&mut self, x: Vector3<f64>) {
        self.n += 1;
        let d = x - self.mean;
        self.mean += d / self.n as f64;
        self.m2 += d.component_mul(&(x - self.mean));
        self.sum_sq += x.component_mul(&x);
    }
    fn rms(&self) -> [f64; 3] {
        (self.sum_sq / self.n.max(1) as f64).map(f64::sqrt).into()
    }
    fn std(&self) -> [f64; 3] {
        (self.m2 / (self.n.max(2) - 1) as f64).map(f64::sqrt).into()
    }
}

/// Compensates every sample with `model` and summarises the residuals before and after.
pub fn verify(steps: &[StepData], model: &ErrorModel) -> Verification {
    verify_each(steps, |_| model)
}

/// [`verify`] with each step compensated by its own model: a thermal calibration at the step's temperature.
pub fn verify_each<'m>(steps: &[StepData], model_of: impl Fn(&StepData) -> &'m ErrorModel) -> Verification {
    let (mut g0, mut g1, mut a0, mut a1) = Default::default();
    let (g0, g1, a0, a1): (&mut Running, &mut Running, &mut Running, &mut Running) =
        (&mut g0, &mut g1, &mut a0, &mut a1);
    for s in steps {
        let model = model_of(s);
        for (w, f) in s.gyro_dps.iter().zip(&s.accel_g) {
            let (w, f) = (Vector3::from(*w), Vector3::from(*f));
            let fc = model.compensate_accel_g(&f);
            let wc = model.compensate_gyro_dps(&w, &fc);
            g0.push((w - s.angular_rate_dps) * 3600.0);
            g1.push((wc - s.angular_rate_dps) * 3600.0);
            a0.push((f - s.specific_force_g) * 1e3);
            a1.push((fc - s.specific_force_g) * 1e3);
        }
    }
    Verification {
        steps: steps.len(),
        samples: g0.n,
        gyroscope: BeforeAfter {
            before: GyroStats {
                rms_dph: g0.rms(),
                repeatability_dph: g0.std(),
            },
            after: GyroStats {
                rms_dph: g1.rms(),
                repeatability_dph: g1.std(),
            },
        },
        accelerometer: BeforeAfter {
            before: AccelStats {
                rms_mg: a0.rms(),
                repeatability_mg: a0.std(),
            },
            after: AccelStats {
                rms_mg: a1.rms(),
                repeatability_mg: a1.std(),
            },
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::procedure::StepKind;

    #[test]
    fn statistics_match_a_direct_computation() {
        // One step, reference zero, identity model: residuals are the samples themselves.
        let xs = [1.0, -2.0, 4.0, 0.5];
        let step = StepData {
            index: 1,
            kind: StepKind::Static,
            specific_force_g: Vector3::zeros(),
            angular_rate_dps: Vector3::zeros(),
            first_sample: 0,
            gyro_dps: xs.iter().map(|&x| [x, 0.0, 0.0]).collect(),
            accel_g: xs.iter().map(|&x| [0.0, x, 0.0]).collect(),
        };
        let v = verify(&[step], &ErrorModel::identity());
        let n = xs.len() as f64;
        let mean = xs.iter().sum::<f64>() / n;
        let rms = (xs.iter().map(|x| x * x).sum::<f64>() / n).sqrt();
        let std = (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
        assert!((v.gyroscope.before.rms_dph[0] - rms * 3600.0).abs() < 1e-9);
        assert!((v.gyroscope.after.repeatability_dph[0] - std * 3600.0).abs() < 1e-9);
        assert!((v.accelerometer.before.rms_mg[1] - rms * 1e3).abs() < 1e-9);
        assert!((v.accelerometer.after.repeatability_mg[1] - std * 1e3).abs() < 1e-9);
        assert_eq!(v.samples, 4);
    }

    #[test]
    fn the_true_model_removes_deterministic_errors() {
        let m = crate::model::Calibration::thesis_table6().model();
        let f = Vector3::new(0.0, 0.0, 1.0);
        let w = Vector3::new(0.0, 0.0, 100.0);
        let step = StepData {
            index: 1,
            kind: StepKind::Rate,
            specific_force_g: f,
            angular_rate_dps: w,
            first_sample: 0,
            gyro_dps: vec![m.gyro_output_dps(&w, &f).into(); 10],
            accel_g: vec![m.accel_output_g(&f).into(); 10],
        };
        let v = verify(&[step], &m);
        assert!(v.gyroscope.before.rms_dph[2] > 1000.0);
        assert!(v.gyroscope.after.rms_dph.iter().all(|x| *x < 1e-9));
        assert!(v.accelerometer.after.rms_mg.iter().all(|x| *x < 1e-9));
    }
}
