//! The IMU error model of thesis eq. 4.5 and 4.7, and the calibration JSON that carries its parameters.
//!
//! ```text
//! a~ = (I + diag(S_a) + M_a) a + b_a                 accelerometer, g
//! w~ = (I + diag(S_g) + M_g) w + b_g + diag(G) a     gyroscope, deg/s; a in g
//! ```
//!
//! `M[x][y]` = `"xy"` is the part of true y that sensor x sees. The JSON carries S in ppm, M in mrad,
//! b_a in mg, b_g in deg/s and G in deg/s/g; [`ErrorModel`] holds the same in plain ratios.
//!
//! Optional terms, absent from the JSON unless a fit adopted them (or a simulator profile sets them):
//!
//! ```text
//! w~_k += ½·A_k·|w_k| + N_k·w_k²        gyroscope scale-factor asymmetry A (S+ − S−) and nonlinearity N
//! f    += ω × (ω × r) / g0              the accelerometers' offset r from the rotation centre (lever arm)
//! ```
//!
//! A is carried in ppm (`scale_factor_asymmetry_ppm`), N in ppm per deg/s (`nonlinearity_ppm_per_dps`:
//! the scale factor grows by N ppm for each deg/s of rate), r in mm in the IMU frame (`lever_arm_mm`).
//! `"sigma"`, when present, holds the 1σ uncertainty of every parameter in the same shape and units.

pub mod profile;

use nalgebra::{Matrix3, Matrix6, Vector3};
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
    /// The accelerometers' offset from the rotation centre, IMU frame, mm.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lever_arm_mm: Option<[f64; 3]>,
}

/// Gyroscope parameters as the calibration JSON carries them.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GyroParams {
    pub bias_dps: [f64; 3],
    pub scale_factor_ppm: [f64; 3],
    pub misalignment_mrad: Misalignment,
    pub g_sensitivity_dps_per_g: [f64; 3],
    /// S+ − S−: the scale factor for positive rates less that for negative ones, ppm.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scale_factor_asymmetry_ppm: Option<[f64; 3]>,
    /// The quadratic term: ppm of scale factor per deg/s of rate.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub nonlinearity_ppm_per_dps: Option<[f64; 3]>,
}

/// The 1σ uncertainties of a calibration, in its own shape and units.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sigma {
    pub accelerometer: AccelParams,
    pub gyroscope: GyroParams,
}

/// The calibration JSON: `{"accelerometer": {...}, "gyroscope": {...}}`, and `"sigma"` in the same shape
/// when the uncertainties are known.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Calibration {
    pub accelerometer: AccelParams,
    pub gyroscope: GyroParams,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sigma: Option<Sigma>,
}

impl Sigma {
    /// The uncertainties as a calibration, to flatten or print them like one.
    pub fn as_calibration(&self) -> Calibration {
        Calibration {
            accelerometer: self.accelerometer,
            gyroscope: self.gyroscope,
            sigma: None,
        }
    }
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
                lever_arm_mm: None,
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
                scale_factor_asymmetry_ppm: None,
                nonlinearity_ppm_per_dps: None,
            },
            sigma: None,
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
            gyro_sf_asymmetry: Vector3::from(g.scale_factor_asymmetry_ppm.unwrap_or_default()) * 1e-6,
            gyro_nonlinearity_per_dps: Vector3::from(g.nonlinearity_ppm_per_dps.unwrap_or_default()) * 1e-6,
            lever_arm_m: Vector3::from(a.lever_arm_mm.unwrap_or_default()) * 1e-3,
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
        let optional = [
            ("gyroscope.scale_factor_asymmetry_ppm", g.scale_factor_asymmetry_ppm),
            ("gyroscope.nonlinearity_ppm_per_dps", g.nonlinearity_ppm_per_dps),
            ("accelerometer.lever_arm_mm", a.lever_arm_mm),
        ];
        for (group, v) in optional {
            if let Some(v) = v {
                for (i, n) in xyz.iter().enumerate() {
                    out.push((format!("{group}.{n}"), v[i]));
                }
            }
        }
        out
    }

    /// Sets one parameter by its [`named_values`](Self::named_values) name (`accelerometer.bias_mg.x`,
    /// `gyroscope.misalignment_mrad.zy`, ...), in the JSON's units. An optional group that is absent
    /// (`gyroscope.scale_factor_asymmetry_ppm`, `gyroscope.nonlinearity_ppm_per_dps`,
    /// `accelerometer.lever_arm_mm`) is created with zeros first, so that setting every name of a calibration
    /// on a default one rebuilds it. `sigma` is not touched: set σ through [`Sigma::as_calibration`].
    pub fn set_named(&mut self, name: &str, value: f64) -> Result<(), String> {
        let unknown = || {
            format!(
                "unknown parameter '{name}': expected a name as Calibration::named_values gives it, e.g. \
                 accelerometer.bias_mg.x or gyroscope.misalignment_mrad.zy"
            )
        };
        let (group, component) = name.rsplit_once('.').ok_or_else(unknown)?;
        let a = &mut self.accelerometer;
        let g = &mut self.gyroscope;
        let misalignment = match group {
            "accelerometer.misalignment_mrad" => Some(&mut a.misalignment_mrad),
            "gyroscope.misalignment_mrad" => Some(&mut g.misalignment_mrad),
            _ => None,
        };
        if let Some(m) = misalignment {
            let slot = match component {
                "xy" => &mut m.xy,
                "xz" => &mut m.xz,
                "yx" => &mut m.yx,
                "yz" => &mut m.yz,
                "zx" => &mut m.zx,
                "zy" => &mut m.zy,
                _ => return Err(unknown()),
            };
            *slot = value;
            return Ok(());
        }
        let i = match component {
            "x" => 0,
            "y" => 1,
            "z" => 2,
            _ => return Err(unknown()),
        };
        let v = match group {
            "accelerometer.bias_mg" => &mut a.bias_mg,
            "accelerometer.scale_factor_ppm" => &mut a.scale_factor_ppm,
            "accelerometer.lever_arm_mm" => a.lever_arm_mm.get_or_insert([0.0; 3]),
            "gyroscope.bias_dps" => &mut g.bias_dps,
            "gyroscope.scale_factor_ppm" => &mut g.scale_factor_ppm,
            "gyroscope.g_sensitivity_dps_per_g" => &mut g.g_sensitivity_dps_per_g,
            "gyroscope.scale_factor_asymmetry_ppm" => g.scale_factor_asymmetry_ppm.get_or_insert([0.0; 3]),
            "gyroscope.nonlinearity_ppm_per_dps" => g.nonlinearity_ppm_per_dps.get_or_insert([0.0; 3]),
            _ => return Err(unknown()),
        };
        v[i] = value;
        Ok(())
    }
}

/// The group of a [`Calibration::named_values`] name: the name without its axis or component
/// (`accelerometer.bias_mg.x` → `accelerometer.bias_mg`), which carries the unit.
pub fn parameter_group(name: &str) -> &str {
    name.rsplit_once('.').map_or(name, |(g, _)| g)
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
    /// S+ − S− of the gyroscopes, a ratio.
    pub gyro_sf_asymmetry: Vector3<f64>,
    /// The quadratic gyro term, per deg/s.
    pub gyro_nonlinearity_per_dps: Vector3<f64>,
    /// The accelerometers' offset from the rotation centre, IMU frame, m.
    pub lever_arm_m: Vector3<f64>,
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
        let nonzero = |v: Vector3<f64>, k: f64| (v != Vector3::zeros()).then(|| (v * k).into());
        Calibration {
            accelerometer: AccelParams {
                bias_mg: (self.accel_bias_g * 1e3).into(),
                scale_factor_ppm: sa,
                misalignment_mrad: ma,
                lever_arm_mm: nonzero(self.lever_arm_m, 1e3),
            },
            gyroscope: GyroParams {
                bias_dps: self.gyro_bias_dps.into(),
                scale_factor_ppm: sg,
                misalignment_mrad: mg,
                g_sensitivity_dps_per_g: self.gyro_g_sens_dps_per_g.into(),
                scale_factor_asymmetry_ppm: nonzero(self.gyro_sf_asymmetry, 1e6),
                nonlinearity_ppm_per_dps: nonzero(self.gyro_nonlinearity_per_dps, 1e6),
            },
            sigma: None,
        }
    }

    /// The centripetal specific force at the accelerometers for a rate in the IMU frame, g. Zero at rest and
    /// without a lever arm.
    pub fn centripetal_g(&self, w_dps: &Vector3<f64>) -> Vector3<f64> {
        let w = w_dps * (std::f64::consts::PI / 180.0);
        w.cross(&w.cross(&self.lever_arm_m)) / crate::G0_MPS2
    }

    /// The optional gyro terms: asymmetry and nonlinearity, for a true rate.
    fn gyro_rate_terms_dps(&self, w_dps: &Vector3<f64>) -> Vector3<f64> {
        let abs = w_dps.abs();
        self.gyro_sf_asymmetry.component_mul(&abs) * 0.5
            + self
                .gyro_nonlinearity_per_dps
                .component_mul(&w_dps.component_mul(w_dps))
    }

    /// What the accelerometers output for a true specific force (g), before noise.
    pub fn accel_output_g(&self, f_g: &Vector3<f64>) -> Vector3<f64> {
        self.accel_k * f_g + self.accel_bias_g
    }

    /// What the gyroscopes output for a true rate (deg/s) under a true specific force (g), before noise.
    pub fn gyro_output_dps(&self, w_dps: &Vector3<f64>, f_g: &Vector3<f64>) -> Vector3<f64> {
        self.gyro_k * w_dps
            + self.gyro_bias_dps
            + self.gyro_g_sens_dps_per_g.component_mul(f_g)
            + self.gyro_rate_terms_dps(w_dps)
    }

    /// Thesis eq. 5.17: the compensated specific force from an accelerometer output.
    pub fn compensate_accel_g(&self, raw_g: &Vector3<f64>) -> Vector3<f64> {
        solve(&self.accel_k, &(raw_g - self.accel_bias_g))
    }

    /// Thesis eq. 5.18, the exact inverse of eq. 4.7: g-sensitivity is removed with the compensated accel.
    /// The optional rate terms are removed by fixed-point iteration: they are below 1e-3 of the rate, so each
    /// pass gains three digits and four reach double precision.
    pub fn compensate_gyro_dps(&self, raw_dps: &Vector3<f64>, accel_comp_g: &Vector3<f64>) -> Vector3<f64> {
        let g_term = self.gyro_g_sens_dps_per_g.component_mul(accel_comp_g);
        let linear = raw_dps - self.gyro_bias_dps - g_term;
        let mut w = solve(&self.gyro_k, &linear);
        if self.gyro_sf_asymmetry != Vector3::zeros() || self.gyro_nonlinearity_per_dps != Vector3::zeros() {
            for _ in 0..6 {
                w = solve(&self.gyro_k, &(linear - self.gyro_rate_terms_dps(&w)));
            }
        }
        w
    }

    /// The derivative of the compensation (eqs. 5.17, 5.18) with respect to the raw outputs, at the raw
    /// outputs `raw_dps`, `raw_g`: rows and columns in the order gyro x, y, z then accelerometer x, y, z.
    /// Constant for the linear model; with the optional rate terms, taken at the compensated rate by the
    /// implicit function theorem on `K ω + r(ω) = ω̃ − b − G f`.
    pub fn compensation_jacobian(&self, raw_dps: &Vector3<f64>, raw_g: &Vector3<f64>) -> Matrix6<f64> {
        let inv = |k: &Matrix3<f64>| k.try_inverse().unwrap_or_else(Matrix3::identity);
        let d_accel = inv(&self.accel_k);
        let w = self.compensate_gyro_dps(raw_dps, &self.compensate_accel_g(raw_g));
        let rate_terms = Matrix3::from_diagonal(
            &(self.gyro_sf_asymmetry.component_mul(&w.map(f64::signum)) * 0.5
                + self.gyro_nonlinearity_per_dps.component_mul(&w) * 2.0),
        );
        let d_gyro = inv(&(self.gyro_k + rate_terms));
        let mut j = Matrix6::zeros();
        j.fixed_view_mut::<3, 3>(0, 0).copy_from(&d_gyro);
        j.fixed_view_mut::<3, 3>(0, 3)
            .copy_from(&(-d_gyro * Matrix3::from_diagonal(&self.gyro_g_sens_dps_per_g) * d_accel));
        j.fixed_view_mut::<3, 3>(3, 3).copy_from(&d_accel);
        j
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

    #[test]
    fn optional_terms_round_trip_and_invert() {
        let mut c = Calibration::thesis_table6();
        c.gyroscope.scale_factor_asymmetry_ppm = Some([200.0, -150.0, 80.0]);
        c.gyroscope.nonlinearity_ppm_per_dps = Some([1.5, -0.7, 2.0]);
        c.accelerometer.lever_arm_mm = Some([30.0, -20.0, 10.0]);
        let m = c.model();
        assert_eq!(m.calibration().named_values().len(), 27 + 9);
        for ((na, a), (nb, b)) in c.named_values().iter().zip(m.calibration().named_values()) {
            assert_eq!(na, &nb);
            assert!((a - b).abs() < 1e-9 * a.abs().max(1.0), "{na}: {a} vs {b}");
        }
        // The apparent scale factors at +r and −r differ by the asymmetry plus 2·N·r: both terms are even.
        let (f, r) = (Vector3::zeros(), 100.0);
        let up = m.gyro_output_dps(&Vector3::new(r, 0.0, 0.0), &f) - m.gyro_bias_dps;
        let down = m.gyro_output_dps(&Vector3::new(-r, 0.0, 0.0), &f) - m.gyro_bias_dps;
        let s_up = up.x / r - 1.0;
        let s_down = down.x / -r - 1.0;
        assert!(
            (s_up - s_down - (200e-6 + 2.0 * 1.5e-6 * r)).abs() < 1e-12,
            "{s_up} {s_down}"
        );
        assert!(((up.x + down.x) - 2.0 * 1.5e-6 * r * r - 200e-6 * r).abs() < 1e-12);
        for w in [Vector3::new(200.0, -150.0, 3.0), Vector3::new(-1.0, 0.5, -200.0)] {
            let back = m.compensate_gyro_dps(&m.gyro_output_dps(&w, &f), &f);
            assert!((back - w).norm() < 1e-11, "{back} vs {w}");
        }
        // 90 deg/s about z with the IMU 30 mm along x: 0.03·(π/2)² m/s² towards the centre.
        let c_g = m.centripetal_g(&Vector3::new(0.0, 0.0, 90.0));
        let expect = -0.03 * std::f64::consts::FRAC_PI_2.powi(2) / crate::G0_MPS2;
        assert!(
            (c_g.x - expect).abs() < 1e-15
                && (c_g.y - 0.02 * std::f64::consts::FRAC_PI_2.powi(2) / crate::G0_MPS2).abs() < 1e-15
                && c_g.z == 0.0
        );
    }

    #[test]
    fn set_named_round_trips_every_name_of_named_values() {
        let mut full = Calibration::thesis_table6();
        full.gyroscope.scale_factor_asymmetry_ppm = Some([200.0, -150.0, 80.0]);
        full.gyroscope.nonlinearity_ppm_per_dps = Some([1.5, -0.7, 2.0]);
        full.accelerometer.lever_arm_mm = Some([30.0, -20.0, 10.0]);
        let names = full.named_values();
        assert_eq!(names.len(), 36);
        let mut rebuilt = Calibration::default();
        for (name, v) in &names {
            rebuilt.set_named(name, *v).unwrap();
        }
        assert_eq!(rebuilt, full);
        // Each name sets its own slot and no other: one distinct value at a time on a zero calibration.
        for (k, (name, _)) in names.iter().enumerate() {
            let mut c = Calibration::default();
            for (n, _) in &names {
                c.set_named(n, 0.0).unwrap();
            }
            c.set_named(name, 7.0).unwrap();
            for (j, (n, v)) in c.named_values().iter().enumerate() {
                assert_eq!(*v, if j == k { 7.0 } else { 0.0 }, "setting {name} changed {n}");
            }
        }
        // A name of the table 6 calibration (no optional groups) leaves the optional groups absent.
        let mut plain = Calibration::default();
        plain.set_named("gyroscope.bias_dps.z", 1.0).unwrap();
        assert_eq!(plain.named_values().len(), 27);
    }

    #[test]
    fn set_named_refuses_unknown_names() {
        let mut c = Calibration::default();
        for bad in [
            "",
            "gyroscope",
            "gyroscope.bias_dps",
            "gyroscope.bias_dps.w",
            "gyroscope.misalignment_mrad.xx",
            "accelerometer.g_sensitivity_dps_per_g.x",
            "magnetometer.bias_ut.x",
        ] {
            let e = c.set_named(bad, 1.0).unwrap_err();
            assert!(e.contains(&format!("'{bad}'")) && e.contains("named_values"), "{e}");
        }
        assert_eq!(c, Calibration::default());
    }

    #[test]
    fn sigma_has_the_parameters_shape_and_is_absent_unless_known() {
        let mut c = Calibration::thesis_table6();
        assert!(serde_json::to_value(c).unwrap().get("sigma").is_none());
        let mut s = Calibration::default();
        s.gyroscope.bias_dps = [0.001; 3];
        c.sigma = Some(Sigma {
            accelerometer: s.accelerometer,
            gyroscope: s.gyroscope,
        });
        let v = serde_json::to_value(c).unwrap();
        assert_eq!(v["sigma"]["gyroscope"]["bias_dps"][2], 0.001);
        assert_eq!(v["sigma"]["accelerometer"]["misalignment_mrad"]["zy"], 0.0);
        let back: Calibration = serde_json::from_value(v).unwrap();
        assert_eq!(back, c);
    }
}
