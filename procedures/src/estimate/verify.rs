//! Verification: compensate the raw samples (thesis eq. 5.17, 5.18) and compare them with the references.
//!
//! Per axis, over every dwell sample of every step, the residual `output − reference` is summarised by its
//! RMS and by its repeatability (1σ standard deviation), before compensation and after, as in thesis
//! Tables 12, 16 and 17. Gyro residuals are in deg/h, accelerometer residuals in mg, as the thesis gives them.
//!
//! A run keeps no samples, only each dwell's [`DwellStats`]. The compensation is affine in the raw outputs,
//! so a dwell's compensated residuals have the mean `c(x̄) − ref` and the co-moment `J C Jᵀ` (C the raw
//! co-moment, J the compensation's derivative): their sum of squares and spread are exactly those of the
//! samples compensated one by one. With the optional rate terms the compensation is affine only near the
//! dwell's mean: the nonlinearity's curvature over a dwell's noise is negligible, but the asymmetry's kink at
//! zero rate is not linear over noise about zero. It moves a static dwell's mean residual by at most half the
//! asymmetry times the noise, so the figures by less than half the asymmetry (1e-4 for 200 ppm) of
//! themselves.

use crate::estimate::dwell::{ACCEL, GYRO};
use crate::estimate::fit::StepData;
use crate::model::ErrorModel;
use nalgebra::{Matrix6, Vector3, Vector6};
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

/// Residuals pooled over dwells, per axis: count, mean, co-moment about the mean and sum of squares.
#[derive(Debug, Default, Clone, Copy)]
struct Pooled {
    n: u64,
    mean: Vector3<f64>,
    m2: Vector3<f64>,
    sum_sq: Vector3<f64>,
}

impl Pooled {
    /// Adds a dwell of `n` residuals with mean `mean` and per-axis co-moment `m2` (Chan et al.'s pairwise
    /// update: the pooled spread is the dwells' own plus that of their means).
    fn add(&mut self, n: u64, mean: Vector3<f64>, m2: Vector3<f64>) {
        if n == 0 {
            return;
        }
        let total = self.n + n;
        let d = mean - self.mean;
        self.m2 += m2 + d.component_mul(&d) * (self.n as f64 * n as f64 / total as f64);
        self.mean += d * (n as f64 / total as f64);
        self.sum_sq += m2 + mean.component_mul(&mean) * n as f64;
        self.n = total;
    }
    fn rms(&self) -> [f64; 3] {
        (self.sum_sq / self.n.max(1) as f64).map(f64::sqrt).into()
    }
    fn std(&self) -> [f64; 3] {
        (self.m2 / (self.n.max(2) - 1) as f64).map(|v| v.max(0.0).sqrt()).into()
    }
}

/// Compensates every sample with `model` and summarises the residuals before and after.
pub fn verify(steps: &[StepData], model: &ErrorModel) -> Verification {
    verify_each(steps, |_| model)
}

/// The residuals of a dwell under an affine map with value `at_mean` at the dwell's mean and derivative
/// `j`: (mean, per-axis co-moment) of the gyro rows in deg/h and of the accelerometer rows in mg.
fn residuals(s: &StepData, at_mean: Vector6<f64>, j: &Matrix6<f64>) -> [(Vector3<f64>, Vector3<f64>); 2] {
    let c = j * s.stats.comoment() * j.transpose();
    let m2 = Vector6::from_fn(|k, _| c[(k, k)].max(0.0));
    let part = |rows: std::ops::Range<usize>, reference: &Vector3<f64>, unit: f64| {
        let mean: Vector3<f64> = at_mean.fixed_rows::<3>(rows.start).into();
        let m2: Vector3<f64> = m2.fixed_rows::<3>(rows.start).into();
        ((mean - reference) * unit, m2 * unit * unit)
    };
    [
        part(GYRO, &s.angular_rate_dps, 3600.0),
        part(ACCEL, &s.specific_force_g, 1e3),
    ]
}

/// [`verify`] with each step compensated by its own model: a thermal calibration at the step's temperature.
pub fn verify_each<'m>(steps: &[StepData], model_of: impl Fn(&StepData) -> &'m ErrorModel) -> Verification {
    let [mut g0, mut g1, mut a0, mut a1] = [Pooled::default(); 4];
    for s in steps {
        let model = model_of(s);
        let stats = &s.stats;
        let n = stats.len();
        let raw = stats.mean();
        let [(gm, gv), (am, av)] = residuals(s, raw, &Matrix6::identity());
        g0.add(n, gm, gv);
        a0.add(n, am, av);
        let (w, f) = (stats.mean_gyro_dps(), stats.mean_accel_g());
        let fc = model.compensate_accel_g(&f);
        let wc = model.compensate_gyro_dps(&w, &fc);
        let compensated = Vector6::new(wc[0], wc[1], wc[2], fc[0], fc[1], fc[2]);
        let j = model.compensation_jacobian(&w, &f);
        let [(gm, gv), (am, av)] = residuals(s, compensated, &j);
        g1.add(n, gm, gv);
        a1.add(n, am, av);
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
    use crate::estimate::dwell::DwellStats;
    use crate::model::Calibration;
    use crate::procedure::{thesis, Context, StepKind};
    use rand::{Rng, SeedableRng};

    fn step(f: Vector3<f64>, w: Vector3<f64>, gyro: &[[f64; 3]], accel: &[[f64; 3]]) -> StepData {
        StepData {
            index: 1,
            kind: StepKind::Static,
            specific_force_g: f,
            angular_rate_dps: w,
            first_sample: 0,
            stats: DwellStats::from_samples(gyro, accel),
        }
    }

    /// A step with its samples.
    type Sampled = (StepData, Vec<[f64; 3]>, Vec<[f64; 3]>);

    /// The definition, sample by sample: each sample compensated, the residuals' RMS and standard deviation
    /// over every sample of every step, as the verification computed them when runs kept their samples.
    fn per_sample(steps: &[Sampled], model: &ErrorModel) -> [[f64; 3]; 8] {
        let mut cols: [Vec<Vector3<f64>>; 4] = Default::default();
        for (s, gyro, accel) in steps {
            for (w, f) in gyro.iter().zip(accel) {
                let (w, f) = (Vector3::from(*w), Vector3::from(*f));
                let fc = model.compensate_accel_g(&f);
                let wc = model.compensate_gyro_dps(&w, &fc);
                cols[0].push((w - s.angular_rate_dps) * 3600.0);
                cols[1].push((wc - s.angular_rate_dps) * 3600.0);
                cols[2].push((f - s.specific_force_g) * 1e3);
                cols[3].push((fc - s.specific_force_g) * 1e3);
            }
        }
        let mut out = [[0.0; 3]; 8];
        for (k, c) in cols.iter().enumerate() {
            let n = c.len() as f64;
            let mean = c.iter().sum::<Vector3<f64>>() / n;
            for a in 0..3 {
                out[2 * k][a] = (c.iter().map(|v| v[a] * v[a]).sum::<f64>() / n).sqrt();
                out[2 * k + 1][a] = (c.iter().map(|v| (v[a] - mean[a]).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
            }
        }
        out
    }

    fn figures(v: &Verification) -> [[f64; 3]; 8] {
        let (g, a) = (&v.gyroscope, &v.accelerometer);
        [
            g.before.rms_dph,
            g.before.repeatability_dph,
            g.after.rms_dph,
            g.after.repeatability_dph,
            a.before.rms_mg,
            a.before.repeatability_mg,
            a.after.rms_mg,
            a.after.repeatability_mg,
        ]
    }

    /// Noisy dwells of the thesis procedure, as the model outputs them.
    fn noisy_thesis(model: &ErrorModel, n: usize) -> Vec<Sampled> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let mut u = move || rng.random::<f64>() - 0.5;
        thesis(&Context::default())
            .steps
            .iter()
            .map(|s| {
                let w0 = model.gyro_output_dps(&s.angular_rate_dps, &s.specific_force_g);
                let f0 = model.accel_output_g(&s.specific_force_g);
                let gyro: Vec<[f64; 3]> = (0..n)
                    .map(|_| (w0 + Vector3::new(u(), u(), u()) * 0.3).into())
                    .collect();
                let accel: Vec<[f64; 3]> = (0..n)
                    .map(|_| (f0 + Vector3::new(u(), u(), u()) * 2e-3).into())
                    .collect();
                let mut d = step(s.specific_force_g, s.angular_rate_dps, &gyro, &accel);
                (d.index, d.kind) = (s.index, s.kind);
                (d, gyro, accel)
            })
            .collect()
    }

    fn assert_close(got: [[f64; 3]; 8], want: [[f64; 3]; 8], rel: f64) {
        for (k, (g, w)) in got.iter().zip(&want).enumerate() {
            for a in 0..3 {
                assert!(
                    (g[a] - w[a]).abs() <= rel * w[a].abs().max(1e-9),
                    "figure {k} axis {a}: {} vs {}",
                    g[a],
                    w[a]
                );
            }
        }
    }

    #[test]
    fn statistics_match_a_direct_computation() {
        // One step, reference zero, identity model: residuals are the samples themselves.
        let xs = [1.0, -2.0, 4.0, 0.5];
        let g: Vec<[f64; 3]> = xs.iter().map(|&x| [x, 0.0, 0.0]).collect();
        let a: Vec<[f64; 3]> = xs.iter().map(|&x| [0.0, x, 0.0]).collect();
        let v = verify(
            &[step(Vector3::zeros(), Vector3::zeros(), &g, &a)],
            &ErrorModel::identity(),
        );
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
    fn the_dwell_statistics_give_what_compensating_every_sample_gives() {
        let model = Calibration::thesis_table6().model();
        let steps = noisy_thesis(&model, 400);
        let data: Vec<StepData> = steps.iter().map(|(s, ..)| s.clone()).collect();
        let want = per_sample(&steps, &model);
        assert_close(figures(&verify(&data, &model)), want, 1e-9);
        // A model that is not the data's leaves systematic residuals: the pooling over steps must carry them.
        let other = Calibration::default().model();
        assert_close(figures(&verify(&data, &other)), per_sample(&steps, &other), 1e-9);
    }

    #[test]
    fn with_the_rate_terms_the_linearised_compensation_stays_within_rounding() {
        let mut cal = Calibration::thesis_table6();
        cal.gyroscope.scale_factor_asymmetry_ppm = Some([150.0, -80.0, 60.0]);
        cal.gyroscope.nonlinearity_ppm_per_dps = Some([0.5, -0.3, 0.2]);
        let model = cal.model();
        let steps = noisy_thesis(&model, 400);
        let data: Vec<StepData> = steps.iter().map(|(s, ..)| s.clone()).collect();
        // The documented bound: half the largest asymmetry, relative.
        assert_close(figures(&verify(&data, &model)), per_sample(&steps, &model), 75e-6);
    }

    #[test]
    fn the_jacobian_is_the_compensations_derivative() {
        let mut cal = Calibration::thesis_table6();
        cal.gyroscope.scale_factor_asymmetry_ppm = Some([150.0, -80.0, 60.0]);
        cal.gyroscope.nonlinearity_ppm_per_dps = Some([0.5, -0.3, 0.2]);
        let m = cal.model();
        let comp = |x: &Vector6<f64>| {
            let (w, f) = (Vector3::new(x[0], x[1], x[2]), Vector3::new(x[3], x[4], x[5]));
            let fc = m.compensate_accel_g(&f);
            let wc = m.compensate_gyro_dps(&w, &fc);
            Vector6::new(wc[0], wc[1], wc[2], fc[0], fc[1], fc[2])
        };
        let x = Vector6::new(120.0, -35.0, 8.0, 0.3, -0.5, 0.8);
        let j = m.compensation_jacobian(&Vector3::new(x[0], x[1], x[2]), &Vector3::new(x[3], x[4], x[5]));
        for c in 0..6 {
            let h = 1e-4;
            let mut e = Vector6::zeros();
            e[c] = h;
            let d = (comp(&(x + e)) - comp(&(x - e))) / (2.0 * h);
            for r in 0..6 {
                assert!((j[(r, c)] - d[r]).abs() < 1e-8, "({r},{c}): {} vs {}", j[(r, c)], d[r]);
            }
        }
    }

    #[test]
    fn the_true_model_removes_deterministic_errors() {
        let m = Calibration::thesis_table6().model();
        let f = Vector3::new(0.0, 0.0, 1.0);
        let w = Vector3::new(0.0, 0.0, 100.0);
        let s = step(
            f,
            w,
            &[m.gyro_output_dps(&w, &f).into(); 10],
            &[m.accel_output_g(&f).into(); 10],
        );
        let v = verify(&[s], &m);
        assert!(v.gyroscope.before.rms_dph[2] > 1000.0);
        assert!(v.gyroscope.after.rms_dph.iter().all(|x| *x < 1e-9));
        assert!(v.accelerometer.after.rms_mg.iter().all(|x| *x < 1e-9));
    }
}
