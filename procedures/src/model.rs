//! The IMU error model of thesis eq. 4.5 and 4.7, and the calibration JSON that carries its parameters.
//!
//! ```text
//! a~ = (I + diag(S_a) + M_a) a + b_a                 accelerometer, g
//! w~ = (I + diag(S_g) + M_g) w + b_g + diag(G) a     gyroscope, deg/s; a in g
//! ```
//!
//! `M[x][y]` = `"xy"` is the part of true y that sensor x sees. The JSON carries S in ppm, M in mrad,
//! b_a in mg, b_g in deg/s and G in deg/s/g; [`ErrorModel`] holds the same in plain ratios.

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

/// The six off-diagonal terms of a misalignment matrix, named row-then-column.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Misalignment {
    pub xy: f64,
    pub xz: f64,
    pub yx: f64,
    pub yz: f64,
    pub zx: f64,
    pub zy: f64,
}

impl Misalignment {
    /// The matrix with these off-diagonal terms and a zero diagonal.
    pub fn matrix(&self) -> Matrix3<f64> {
        Matrix3::new(0.0, self.xy, self.xz, self.yx, 0.0, self.yz, self.zx, self.zy, 0.0)
    }
    pub fn from_matrix(m: &Matrix3<f64>) -> Self {
        Misalignment {
            xy: m[(0, 1)],
            xz: m[(0, 2)],
            yx: m[(1, 0)],
            yz: m[(1, 2)],
            zx: m[(2, 0)],
            zy: m[(2, 1)],
        }
    }
    pub fn scaled(&self, k: f64) -> Self {
        Self::from_matrix(&(self.matrix() * k))
    }
    pub fn values(&self) -> [f64; 6] {
        [self.xy, self.xz, self.yx, self.yz, self.zx, self.zy]
    }
}

/// Accelerometer parameters as the calibration JSON carries them.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AccelParams {
    pub bias_mg: [f64; 3],
    pub scale_factor_ppm: [f64; 3],
    pub misalignment_mrad: Misalignment,
}

/// Gyroscope parameters as the calibration JSON carries them.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GyroParams {
    pub bias_dps: [f64; 3],
    pub scale_factor_ppm: [f64; 3],
    pub misalignment_mrad: Misalignment,
    pub g_sensitivity_dps_per_g: [f64; 3],
}

/// The calibration JSON: `{"accelerometer": {...}, "gyroscope": {...}}`, exactly.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Calibration {
    pub accelerometer: AccelParams,
    pub gyroscope: GyroParams,
}

impl Calibration {
    /// Thesis Table 6: the simulated IMU's deterministic error parameters.
    pub fn thesis_table6() -> Self {
        Calibration {
            accelerometer: AccelParams {
                bias_mg: [349.66, 346.36, 250.18],
                scale_factor_ppm: [3916.0, 3284.0, 4733.0],
                misalignment_mrad: Misalignment {
                    xy: 3.9824,
                    xz: 0.6601,
                    yx: 1.6875,
                    yz: 0.8487,
                    zx: 2.5776,
                    zy: 2.7814,
                },
            },
            gyroscope: GyroParams {
                bias_dps: [1.1464, 1.1241, 1.6820],
                scale_factor_ppm: [10817.0, 9124.0, 15529.0],
                misalignment_mrad: Misalignment {
                    xy: 7.5879,
                    xz: 3.3769,
                    yx: 5.6617,
                    yz: 6.3705,
                    zx: 7.5009,
                    zy: 3.8084,
                },
                g_sensitivity_dps_per_g: [0.05, 0.05, 0.05],
            },
        }
    }

    pub fn model(&self) -> ErrorModel {
        let a = &self.accelerometer;
        let g = &self.gyroscope;
        let k = |s: &[f64; 3], m: &Misalignment| {
            Matrix3::identity() + Matrix3::from_diagonal(&Vector3::from(*s).scale(1e-6)) + m.matrix() * 1e-3
        };
        ErrorModel {
            accel_k: k(&a.scale_factor_ppm, &a.misalignment_mrad),
            accel_bias_g: Vector3::from(a.bias_mg) * 1e-3,
            gyro_k: k(&g.scale_factor_ppm, &g.misalignment_mrad),
            gyro_bias_dps: Vector3::from(g.bias_dps),
            gyro_g_sens_dps_per_g: Vector3::from(g.g_sensitivity_dps_per_g),
        }
    }

    /// Flattened `(name, value)` pairs, for tables and comparisons.
    pub fn named_values(&self) -> Vec<(String, f64)> {
        let mut out = Vec::with_capacity(33);
        let xyz = ["x", "y", "z"];
        let mis = ["xy", "xz", "yx", "yz", "zx", "zy"];
        let a = &self.accelerometer;
        let g = &self.gyroscope;
        for (i, n) in xyz.iter().enumerate() {
            out.push((format!("accelerometer.bias_mg.{n}"), a.bias_mg[i]));
        }
        for (i, n) in xyz.iter().enumerate() {
            out.push((format!("accelerometer.scale_factor_ppm.{n}"), a.scale_factor_ppm[i]));
        }
        for (n, v) in mis.iter().zip(a.misalignment_mrad.values()) {
            out.push((format!("accelerometer.misalignment_mrad.{n}"), v));
        }
        for (i, n) in xyz.iter().enumerate() {
            out.push((format!("gyroscope.bias_dps.{n}"), g.bias_dps[i]));
        }
        for (i, n) in xyz.iter().enumerate() {
            out.push((format!("gyroscope.scale_factor_ppm.{n}"), g.scale_factor_ppm[i]));
        }
        for (n, v) in mis.iter().zip(g.misalignment_mrad.values()) {
            out.push((format!("gyroscope.misalignment_mrad.{n}"), v));
        }
        for (i, n) in xyz.iter().enumerate() {
            out.push((
                format!("gyroscope.g_sensitivity_dps_per_g.{n}"),
                g.g_sensitivity_dps_per_g[i],
            ));
        }
        out
    }
}

/// The error model in plain ratios, ready to apply or invert.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ErrorModel {
    /// I + diag(S) + M of the accelerometers.
    pub accel_k: Matrix3<f64>,
    pub accel_bias_g: Vector3<f64>,
    /// I + diag(S) + M of the gyroscopes.
    pub gyro_k: Matrix3<f64>,
    pub gyro_bias_dps: Vector3<f64>,
    pub gyro_g_sens_dps_per_g: Vector3<f64>,
}

impl ErrorModel {
    pub fn identity() -> Self {
        Calibration::default().model()
    }

    pub fn calibration(&self) -> Calibration {
        let split = |k: &Matrix3<f64>| {
            let s = [k[(0, 0)] - 1.0, k[(1, 1)] - 1.0, k[(2, 2)] - 1.0].map(|v| v * 1e6);
            let mut off = *k;
            off.fill_diagonal(0.0);
            (s, Misalignment::from_matrix(&off).scaled(1e3))
        };
        let (sa, ma) = split(&self.accel_k);
        let (sg, mg) = split(&self.gyro_k);
        Calibration {
            accelerometer: AccelParams {
                bias_mg: (self.accel_bias_g * 1e3).into(),
                scale_factor_ppm: sa,
                misalignment_mrad: ma,
            },
            gyroscope: GyroParams {
                bias_dps: self.gyro_bias_dps.into(),
                scale_factor_ppm: sg,
                misalignment_mrad: mg,
                g_sensitivity_dps_per_g: self.gyro_g_sens_dps_per_g.into(),
            },
        }
    }

    /// What the accelerometers output for a true specific force (g), before noise.
    pub fn accel_output_g(&self, f_g: &Vector3<f64>) -> Vector3<f64> {
        self.accel_k * f_g + self.accel_bias_g
    }

    /// What the gyroscopes output for a true rate (deg/s) under a true specific force (g), before noise.
    pub fn gyro_output_dps(&self, w_dps: &Vector3<f64>, f_g: &Vector3<f64>) -> Vector3<f64> {
        self.gyro_k * w_dps + self.gyro_bias_dps + self.gyro_g_sens_dps_per_g.component_mul(f_g)
    }

    /// Thesis eq. 5.17: the compensated specific force from an accelerometer output.
    pub fn compensate_accel_g(&self, raw_g: &Vector3<f64>) -> Vector3<f64> {
        solve(&self.accel_k, &(raw_g - self.accel_bias_g))
    }

    /// Thesis eq. 5.18, the exact inverse of eq. 4.7: g-sensitivity is removed with the compensated accel.
    pub fn compensate_gyro_dps(&self, raw_dps: &Vector3<f64>, accel_comp_g: &Vector3<f64>) -> Vector3<f64> {
        let g_term = self.gyro_g_sens_dps_per_g.component_mul(accel_comp_g);
        solve(&self.gyro_k, &(raw_dps - self.gyro_bias_dps - g_term))
    }
}

fn solve(k: &Matrix3<f64>, y: &Vector3<f64>) -> Vector3<f64> {
    // K is I plus terms of 1e-2 at most, so it is always well conditioned.
    k.lu().solve(y).unwrap_or(*y)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn json_has_exactly_the_documented_shape() {
        let v = serde_json::to_value(Calibration::thesis_table6()).unwrap();
        let keys = |o: &serde_json::Value| o.as_object().unwrap().keys().cloned().collect::<Vec<_>>();
        assert_eq!(keys(&v), ["accelerometer", "gyroscope"]);
        assert_eq!(
            keys(&v["accelerometer"]),
            ["bias_mg", "misalignment_mrad", "scale_factor_ppm"]
        );
        assert_eq!(
            keys(&v["gyroscope"]),
            [
                "bias_dps",
                "g_sensitivity_dps_per_g",
                "misalignment_mrad",
                "scale_factor_ppm"
            ]
        );
        assert_eq!(
            keys(&v["gyroscope"]["misalignment_mrad"]),
            ["xy", "xz", "yx", "yz", "zx", "zy"]
        );
        assert_eq!(v["gyroscope"]["misalignment_mrad"]["xy"], 7.5879);
    }

    #[test]
    fn misalignment_xy_is_true_y_seen_by_sensor_x() {
        let mut c = Calibration::default();
        c.accelerometer.misalignment_mrad.xy = 2.0;
        let out = c.model().accel_output_g(&Vector3::new(0.0, 1.0, 0.0));
        assert!((out.x - 2e-3).abs() < 1e-15 && out.z == 0.0);
    }

    #[test]
    fn model_round_trips_and_compensation_inverts_it() {
        let c = Calibration::thesis_table6();
        let m = c.model();
        for ((na, a), (nb, b)) in c.named_values().iter().zip(m.calibration().named_values()) {
            assert_eq!(na, &nb);
            assert!((a - b).abs() < 1e-9 * a.abs().max(1.0), "{na}: {a} vs {b}");
        }
        let f = Vector3::new(0.3, -0.5, 0.81);
        let w = Vector3::new(150.0, -3.0, 20.0);
        let fa = m.compensate_accel_g(&m.accel_output_g(&f));
        let wg = m.compensate_gyro_dps(&m.gyro_output_dps(&w, &f), &fa);
        assert!((fa - f).norm() < 1e-14 && (wg - w).norm() < 1e-12);
    }
}
