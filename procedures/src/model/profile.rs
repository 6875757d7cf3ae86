//! The description of an IMU: its sample rate and temperature, its deterministic errors (the thesis error
//! model), its stochastic errors (white noise and Gauss-Markov bias per channel, thesis Table 7), how its
//! biases and scale factors change with temperature, and its magnetometer. The simulator simulates one; the
//! fit takes its noise model from one (`--imu-profile`); the exports write its noise densities.
//!
//! A profile is a TOML file in which every field is optional (the defaults are thesis Tables 6 and 7) and
//! unknown keys are errors.

use crate::model::Calibration;
use crate::{Error, Result};
use nalgebra::Vector3;
use serde::{Deserialize, Deserializer, Serialize};
use std::path::Path;

/// Everything that describes an IMU. Every field is optional in TOML; unknown keys are errors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ImuProfile {
    pub sample_rate_hz: f64,
    pub temperature_c: f64,
    /// Thesis Table 6 by default. Keys given in TOML override the defaults one by one.
    #[serde(deserialize_with = "deserialize_calibration")]
    pub deterministic: Calibration,
    pub stochastic: Stochastic,
    /// How the biases and scale factors change with the IMU's temperature. Absent: they don't.
    pub thermal: Option<ThermalCoefficients>,
    /// A 3-axis magnetometer. Absent: the IMU is 6-axis.
    pub magnetometer: Option<Magnetometer>,
}

/// Temperature coefficients: each parameter is its `[deterministic]` value at `reference_c` plus
/// c1·ΔT + c2·ΔT² + c3·ΔT³, ΔT = T − reference_c, T the IMU's own temperature. Rows are the x, y, z axes,
/// columns c1, c2, c3 (per °C, °C², °C³, in the parameter's unit).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ThermalCoefficients {
    pub reference_c: f64,
    pub accel_bias_mg: [[f64; 3]; 3],
    pub accel_scale_factor_ppm: [[f64; 3]; 3],
    pub gyro_bias_dps: [[f64; 3]; 3],
    pub gyro_scale_factor_ppm: [[f64; 3]; 3],
}

impl Default for ThermalCoefficients {
    /// Of the order of a tactical MEMS IMU's: a few mg and a few hundred ppm over −40..85 °C, mostly linear.
    fn default() -> Self {
        ThermalCoefficients {
            reference_c: 25.0,
            accel_bias_mg: [[0.08, 4e-4, 0.0], [-0.06, 0.0, 0.0], [0.1, -5e-4, 2e-6]],
            accel_scale_factor_ppm: [[5.0, 0.0, 0.0], [-4.0, 0.02, 0.0], [6.0, 0.0, 0.0]],
            gyro_bias_dps: [[0.004, 0.0, 0.0], [-0.003, 2e-5, 0.0], [0.005, 0.0, -1e-7]],
            gyro_scale_factor_ppm: [[20.0, 0.0, 0.0], [-15.0, 0.1, 0.0], [25.0, 0.0, 0.0]],
        }
    }
}

impl ThermalCoefficients {
    fn poly(c: &[f64; 3], dt: f64) -> f64 {
        dt * (c[0] + dt * (c[1] + dt * c[2]))
    }

    /// The deterministic parameters at temperature `temp_c`: the truth a thermal fit is compared with.
    pub fn at(&self, base: &Calibration, temp_c: f64) -> Calibration {
        let dt = temp_c - self.reference_c;
        let mut c = *base;
        for i in 0..3 {
            c.accelerometer.bias_mg[i] += Self::poly(&self.accel_bias_mg[i], dt);
            c.accelerometer.scale_factor_ppm[i] += Self::poly(&self.accel_scale_factor_ppm[i], dt);
            c.gyroscope.bias_dps[i] += Self::poly(&self.gyro_bias_dps[i], dt);
            c.gyroscope.scale_factor_ppm[i] += Self::poly(&self.gyro_scale_factor_ppm[i], dt);
        }
        c
    }

    fn values(&self) -> impl Iterator<Item = f64> + '_ {
        [
            &self.accel_bias_mg,
            &self.accel_scale_factor_ppm,
            &self.gyro_bias_dps,
            &self.gyro_scale_factor_ppm,
        ]
        .into_iter()
        .flatten()
        .flatten()
        .copied()
        .chain([self.reference_c])
    }
}

/// The magnetometer: it reads m = S·C·h_I + b + n, with h_I the site's Earth field in the IMU (accelerometer)
/// frame, C the rotation of the magnetometer axes from that frame (`alignment_mrad`, a rotation vector), S the
/// soft iron (symmetric, scale included), b the hard iron and n white noise. The model of
/// `ratectl_procedures::estimate::mag`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Magnetometer {
    pub hard_iron_ut: [f64; 3],
    /// Row-major; must be symmetric and positive definite.
    pub soft_iron: [[f64; 3]; 3],
    pub alignment_mrad: [f64; 3],
    /// Standard deviation of the white noise per sample, µT.
    pub noise_ut: f64,
}

impl Default for Magnetometer {
    /// Hard and soft iron of a unit on a steel-free fixture, a few mrad of axis misalignment.
    fn default() -> Self {
        Magnetometer {
            hard_iron_ut: [12.0, -7.5, 20.0],
            soft_iron: [[1.05, 0.02, -0.01], [0.02, 0.97, 0.015], [-0.01, 0.015, 1.02]],
            alignment_mrad: [8.0, -5.0, 12.0],
            noise_ut: 0.1,
        }
    }
}

impl Magnetometer {
    /// S·C: what multiplies the field in the IMU frame.
    pub fn gain(&self) -> nalgebra::Matrix3<f64> {
        let s = nalgebra::Matrix3::from_fn(|r, c| self.soft_iron[r][c]);
        let c = nalgebra::Rotation3::new(Vector3::from(self.alignment_mrad) * 1e-3);
        s * c.matrix()
    }

    /// Checks the magnetometer is physical: finite values, a symmetric positive-definite soft iron, a small
    /// misalignment.
    pub fn validate(&self) -> std::result::Result<(), String> {
        let s = nalgebra::Matrix3::from_fn(|r, c| self.soft_iron[r][c]);
        let finite = self
            .hard_iron_ut
            .iter()
            .chain(&self.alignment_mrad)
            .chain(s.iter())
            .all(|v| v.is_finite());
        if !finite || !self.noise_ut.is_finite() || self.noise_ut < 0.0 {
            return Err("magnetometer: values must be finite, noise_ut non-negative".into());
        }
        if (s - s.transpose()).amax() > 1e-12 {
            return Err("magnetometer.soft_iron must be symmetric".into());
        }
        if s.symmetric_eigenvalues().min() <= 0.0 {
            return Err("magnetometer.soft_iron must be positive definite".into());
        }
        if Vector3::from(self.alignment_mrad).norm() > 1000.0 {
            return Err("magnetometer.alignment_mrad: more than 1 rad is not a misalignment".into());
        }
        Ok(())
    }
}

/// Thesis Table 7: the stochastic errors.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Stochastic {
    pub gyro: GyroNoise,
    pub accel: AccelNoise,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GyroNoise {
    /// Correlation time of the Gauss-Markov bias, s.
    pub time_constant_s: [f64; 3],
    /// Standard deviation of the Gauss-Markov bias, deg/s.
    pub bias_instability_dps: [f64; 3],
    /// White noise density, deg/s/√Hz.
    pub noise_density_dps_per_rthz: [f64; 3],
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AccelNoise {
    pub time_constant_s: [f64; 3],
    /// Standard deviation of the Gauss-Markov bias, mg.
    pub bias_instability_mg: [f64; 3],
    /// White noise density, g/√Hz.
    pub noise_density_g_per_rthz: [f64; 3],
}

impl Default for GyroNoise {
    fn default() -> Self {
        GyroNoise {
            time_constant_s: [15.0; 3],
            bias_instability_dps: [0.005; 3],
            noise_density_dps_per_rthz: [0.0015; 3],
        }
    }
}

impl Default for AccelNoise {
    fn default() -> Self {
        AccelNoise {
            time_constant_s: [1.0; 3],
            bias_instability_mg: [0.5; 3],
            noise_density_g_per_rthz: [0.00027; 3],
        }
    }
}

impl Default for ImuProfile {
    fn default() -> Self {
        ImuProfile {
            sample_rate_hz: 1000.0,
            temperature_c: 25.0,
            deterministic: Calibration::thesis_table6(),
            stochastic: Stochastic::default(),
            thermal: None,
            magnetometer: None,
        }
    }
}

/// Deep-merges the TOML given for `[deterministic]` over thesis Table 6, so partial tables work and an
/// unknown key anywhere is an error naming it. The optional terms (scale-factor asymmetry, nonlinearity,
/// lever arm) are absent from Table 6 but may be given; `sigma` may not (a simulated IMU has no uncertainty).
fn deserialize_calibration<'de, D: Deserializer<'de>>(d: D) -> std::result::Result<Calibration, D::Error> {
    use serde::de::Error as _;
    let given = toml::Value::deserialize(d)?;
    let mut base = toml::Value::try_from(Calibration::thesis_table6()).map_err(D::Error::custom)?;
    let mut full = Calibration::thesis_table6();
    full.accelerometer.lever_arm_mm = Some([0.0; 3]);
    full.gyroscope.scale_factor_asymmetry_ppm = Some([0.0; 3]);
    full.gyroscope.nonlinearity_ppm_per_dps = Some([0.0; 3]);
    let known = toml::Value::try_from(full).map_err(D::Error::custom)?;
    merge(&mut base, given, &known, "deterministic").map_err(D::Error::custom)?;
    Calibration::deserialize(base).map_err(D::Error::custom)
}

/// Merges `given` into `base`; `known` has every key that may be given.
fn merge(
    base: &mut toml::Value,
    given: toml::Value,
    known: &toml::Value,
    path: &str,
) -> std::result::Result<(), String> {
    match (base, given) {
        (toml::Value::Table(b), toml::Value::Table(g)) => {
            for (k, v) in g {
                let here = format!("{path}.{k}");
                let Some(known) = known.get(&k) else {
                    return Err(format!("unknown key `{here}`"));
                };
                match b.get_mut(&k) {
                    Some(slot) => merge(slot, v, known, &here)?,
                    None => {
                        b.insert(k, v);
                    }
                }
            }
            Ok(())
        }
        (toml::Value::Table(_), _) => Err(format!("`{path}` must be a table")),
        (b, g) => {
            *b = g;
            Ok(())
        }
    }
}

impl ImuProfile {
    /// The default IMU with every stochastic error zero: outputs are the deterministic model exactly.
    pub fn noise_free() -> Self {
        let zero = [0.0; 3];
        ImuProfile {
            stochastic: Stochastic {
                gyro: GyroNoise {
                    time_constant_s: [15.0; 3],
                    bias_instability_dps: zero,
                    noise_density_dps_per_rthz: zero,
                },
                accel: AccelNoise {
                    time_constant_s: [1.0; 3],
                    bias_instability_mg: zero,
                    noise_density_g_per_rthz: zero,
                },
            },
            ..ImuProfile::default()
        }
    }

    /// Parses a TOML profile; errors carry the TOML error text (with its line).
    pub fn from_toml(text: &str) -> Result<Self> {
        let p: ImuProfile = toml::from_str(text).map_err(|e| Error::Profile(e.to_string()))?;
        p.validate()?;
        Ok(p)
    }

    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::Io(path.display().to_string(), e))?;
        Self::from_toml(&text).map_err(|e| match e {
            Error::Profile(m) => Error::Profile(format!("{}: {m}", path.display())),
            other => other,
        })
    }

    /// Checks the values are usable: a positive rate, finite non-negative noise, positive time constants.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Profile(m));
        if !(self.sample_rate_hz.is_finite() && self.sample_rate_hz > 0.0 && self.sample_rate_hz <= 1e6) {
            return bad(format!("sample_rate_hz {} must be in (0, 1e6]", self.sample_rate_hz));
        }
        if !self.temperature_c.is_finite() {
            return bad("temperature_c must be finite".into());
        }
        if self.deterministic.named_values().iter().any(|(_, v)| !v.is_finite()) {
            return bad("deterministic parameters must be finite".into());
        }
        if self.thermal.is_some_and(|t| t.values().any(|v| !v.is_finite())) {
            return bad("thermal coefficients must be finite".into());
        }
        if let Some(m) = &self.magnetometer {
            m.validate().map_err(Error::Profile)?;
        }
        let g = &self.stochastic.gyro;
        let a = &self.stochastic.accel;
        let groups = [
            (
                "stochastic.gyro",
                g.time_constant_s,
                g.bias_instability_dps,
                g.noise_density_dps_per_rthz,
            ),
            (
                "stochastic.accel",
                a.time_constant_s,
                a.bias_instability_mg,
                a.noise_density_g_per_rthz,
            ),
        ];
        for (name, tau, sigma, density) in groups {
            for i in 0..3 {
                if !(sigma[i].is_finite() && sigma[i] >= 0.0 && density[i].is_finite() && density[i] >= 0.0) {
                    return bad(format!("{name}: noise parameters must be finite and non-negative"));
                }
                if sigma[i] > 0.0 && !(tau[i].is_finite() && tau[i] > 0.0) {
                    return bad(format!(
                        "{name}.time_constant_s must be positive where the bias instability is not 0"
                    ));
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn profile_toml_defaults_overrides_and_unknown_keys() {
        assert_eq!(ImuProfile::from_toml("").unwrap(), ImuProfile::default());
        let p = ImuProfile::from_toml(
            "sample_rate_hz = 2000\n[deterministic.gyroscope]\nbias_dps = [1, 2, 3]\n[stochastic.accel]\ntime_constant_s = [2, 2, 2]\n",
        )
        .unwrap();
        assert_eq!(p.sample_rate_hz, 2000.0);
        assert_eq!(p.deterministic.gyroscope.bias_dps, [1.0, 2.0, 3.0]);
        assert_eq!(
            p.deterministic.gyroscope.scale_factor_ppm,
            Calibration::thesis_table6().gyroscope.scale_factor_ppm
        );
        assert_eq!(p.stochastic.accel.time_constant_s, [2.0; 3]);
        assert_eq!(p.stochastic.gyro, GyroNoise::default());
        for (text, key) in [
            ("sample_rat_hz = 1", "sample_rat_hz"),
            ("[stochastic.gyro]\nnoise = 1", "noise"),
            ("[deterministic]\nfoo = 1", "deterministic.foo"),
            (
                "[deterministic.accelerometer]\nbias = [1,2,3]",
                "deterministic.accelerometer.bias",
            ),
        ] {
            let e = ImuProfile::from_toml(text).unwrap_err().to_string();
            assert!(e.contains(key), "{text:?}: {e}");
        }
        let e = ImuProfile::from_toml("temperature_c = 25\nsample_rate_hz = \"fast\"\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("line 2"), "{e}");
        assert!(ImuProfile::from_toml("sample_rate_hz = -5").is_err());
    }
}
