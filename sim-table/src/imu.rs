//! The simulated IMU: exact kinematics, the thesis error model, stochastic errors, quantisation.
//!
//! Per sample (thesis eq. 4.5 and 4.7 plus the stochastic terms of section 4):
//!
//! ```text
//! f, ω  = frames::imu_inputs(site, mount, angles, rates)          true inputs (at the rotation centre)
//! f    += ErrorModel::centripetal_g(ω)                             the lever arm, if the profile has one
//! out   = ErrorModel::{accel_output_g, gyro_output_dps}(f, ω)     deterministic errors
//!       + x_k    first-order Gauss-Markov bias, x_k = e^{−dt/T} x_{k−1} + w_k, σ_w = σ·sqrt(1 − e^{−2dt/T})
//!       + n_k    white noise, σ_n = noise density · sqrt(sample rate)
//! frame = Burst::from_si(out, temperature, counter = k mod 65536, diag 0).encode()
//! ```
//!
//! The defaults of [`ImuProfile`] are thesis Tables 6 and 7. Everything is deterministic for a given seed.

use crate::Error;
use nalgebra::Rotation3;
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use ratectl_drivers::bridge::{Burst, BurstFrame};
use ratectl_procedures::geometry::frames::{self, imu_inputs, AxisTriple, ImuInputs, Mount};
use ratectl_procedures::geometry::site::Site;
pub use ratectl_procedures::model::profile::{
    AccelNoise, GyroNoise, ImuProfile, Magnetometer, Stochastic, ThermalCoefficients,
};
use ratectl_procedures::model::{Calibration, ErrorModel};
use serde::{Deserialize, Serialize};

/// Other IMUs of the same type, for a simulated fixture of several units.
pub trait Varied {
    /// Another IMU of the same type: every deterministic error parameter (and the magnetometer's hard iron)
    /// is this profile's value times a factor drawn from U(0.5, 1.5) with a random sign, so the units of a
    /// fixture differ as real units of one type do; the noise model, thermal coefficients and soft iron stay.
    /// Deterministic in `seed`: the same seed gives the same unit.
    fn varied(&self, seed: u64) -> ImuProfile;
}

impl Varied for ImuProfile {
    fn varied(&self, seed: u64) -> ImuProfile {
        // Its own stream ("varied" in ASCII as salt), apart from the noise RNG a unit seeds with the same number.
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7661_7269_6564_0000);
        let mut factor = || {
            let f: f64 = rng.random_range(0.5..1.5);
            if rng.random_bool(0.5) {
                -f
            } else {
                f
            }
        };
        let mut p = self.clone();
        for (name, value) in self.deterministic.named_values() {
            p.deterministic
                .set_named(&name, value * factor())
                .expect("named_values names are set_named names");
        }
        if let Some(m) = &mut p.magnetometer {
            for v in &mut m.hard_iron_ut {
                *v *= factor();
            }
        }
        p
    }
}

/// One first-order Gauss-Markov process per channel.
#[derive(Debug, Clone)]
struct GaussMarkov {
    phi: [f64; 3],
    sigma_w: [f64; 3],
    x: [f64; 3],
}

impl GaussMarkov {
    fn new(tau_s: [f64; 3], sigma: [f64; 3], dt: f64, rng: &mut ChaCha8Rng) -> Self {
        let mut gm = GaussMarkov {
            phi: [0.0; 3],
            sigma_w: [0.0; 3],
            x: [0.0; 3],
        };
        for i in 0..3 {
            if sigma[i] > 0.0 {
                let phi = (-dt / tau_s[i]).exp();
                gm.phi[i] = phi;
                gm.sigma_w[i] = sigma[i] * (1.0 - phi * phi).sqrt();
                // Stationary from the start: x_0 ~ N(0, σ²).
                gm.x[i] = sigma[i] * normal(rng);
            }
        }
        gm
    }

    fn step(&mut self, rng: &mut ChaCha8Rng) -> Vector3<f64> {
        for i in 0..3 {
            if self.sigma_w[i] > 0.0 {
                self.x[i] = self.phi[i] * self.x[i] + self.sigma_w[i] * normal(rng);
            }
        }
        Vector3::from(self.x)
    }
}

fn normal(rng: &mut ChaCha8Rng) -> f64 {
    StandardNormal.sample(rng)
}

/// A transient disturbance of the IMU output, like a knock on the fixture: for `samples` samples from sample
/// index `start_sample` on, every accelerometer reads `accel_mg` more and every gyroscope `gyro_dps` more.
/// Written `START,SAMPLES,ACCEL_MG,GYRO_DPS` on the command line (`--bump 20000,1000,50,0.5`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Bump {
    pub start_sample: u64,
    pub samples: u64,
    pub accel_mg: f64,
    pub gyro_dps: f64,
}

impl Bump {
    fn covers(&self, index: u64) -> bool {
        index >= self.start_sample && index - self.start_sample < self.samples
    }
}

impl std::str::FromStr for Bump {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self, Error> {
        let bad = |why: &str| Error::Config(format!("bump `{s}`: {why}; expected START,SAMPLES,ACCEL_MG,GYRO_DPS"));
        let parts: Vec<&str> = s.split(',').map(str::trim).collect();
        let [start, samples, accel, gyro] = parts[..] else {
            return Err(bad(&format!("{} fields", parts.len())));
        };
        let int = |v: &str, name: &str| {
            v.parse::<u64>()
                .map_err(|_| bad(&format!("{name} `{v}` is not a sample count")))
        };
        let num = |v: &str, name: &str| match v.parse::<f64>() {
            Ok(x) if x.is_finite() => Ok(x),
            _ => Err(bad(&format!("{name} `{v}` is not a finite number"))),
        };
        Ok(Bump {
            start_sample: int(start, "START")?,
            samples: int(samples, "SAMPLES")?,
            accel_mg: num(accel, "ACCEL_MG")?,
            gyro_dps: num(gyro, "GYRO_DPS")?,
        })
    }
}

/// A permanent step in the sensor biases (`--fault bias-step:...`): from sample index `start_sample` on,
/// gyroscope x, y, z read `gyro_dps` more and accelerometer x, y, z read `accel_mg` more, for ever.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BiasStep {
    pub start_sample: u64,
    pub gyro_dps: [f64; 3],
    pub accel_mg: [f64; 3],
}

/// The site's part of the kinematics, fixed for a run, so that [`Platform::inputs`] costs only the table's.
#[derive(Debug, Clone, Copy)]
pub struct Platform {
    base_in_level: Rotation3<f64>,
    specific_force_enu_g: Vector3<f64>,
    earth_rate_enu_radps: Vector3<f64>,
    field_enu_ut: Vector3<f64>,
}

/// What every IMU on the inner platform sees at one instant, in platform coordinates: the same quantities
/// as [`imu_inputs`] before the mount's rotation (thesis eq. 4.5 and 4.7 with R_LI = R_LP · R_PI).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlatformInputs {
    pub specific_force_g: Vector3<f64>,
    /// Earth rate plus the table's rate, rad/s.
    pub angular_rate_radps: Vector3<f64>,
    /// The site's magnetic field, µT.
    pub field_ut: Vector3<f64>,
}

impl Platform {
    pub fn new(site: &Site) -> Self {
        Platform {
            base_in_level: frames::base_in_level(site),
            specific_force_enu_g: site.specific_force_enu_g(),
            earth_rate_enu_radps: site.earth_rate_enu_radps(),
            field_enu_ut: site.magnetic.enu_ut(),
        }
    }

    /// The platform's inputs with the table at `angles_deg` turning at `rates_dps`.
    pub fn inputs(&self, angles_deg: &AxisTriple, rates_dps: &AxisTriple) -> PlatformInputs {
        let r_pl = (self.base_in_level * frames::platform_in_base(angles_deg)).inverse();
        PlatformInputs {
            specific_force_g: r_pl * self.specific_force_enu_g,
            angular_rate_radps: r_pl * self.earth_rate_enu_radps + frames::platform_rate_radps(angles_deg, rates_dps),
            field_ut: r_pl * self.field_enu_ut,
        }
    }
}

/// The IMU: turns table kinematics into SPI-bridge frames, one per sample.
#[derive(Debug, Clone)]
pub struct Imu {
    site: Site,
    mount: Mount,
    /// R_PI transposed: platform coordinates to this IMU's, for [`Imu::sample_platform`].
    platform_to_imu: Rotation3<f64>,
    model: ErrorModel,
    /// The deterministic parameters at the thermal reference, and the coefficients that move them.
    base: Calibration,
    thermal: Option<ThermalCoefficients>,
    /// The temperature `model` was made for.
    model_temp_c: f64,
    magnetometer: Option<(Magnetometer, nalgebra::Matrix3<f64>)>,
    temperature_c: f64,
    rng: ChaCha8Rng,
    gyro_gm: GaussMarkov,
    accel_gm: GaussMarkov,
    gyro_white_dps: [f64; 3],
    accel_white_g: [f64; 3],
    index: u64,
    /// Injected disturbances, see [`Bump`].
    bumps: Vec<Bump>,
    /// Injected bias steps, see [`BiasStep`].
    bias_steps: Vec<BiasStep>,
}

/// One sample in engineering units before quantisation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RawSample {
    pub index: u64,
    pub gyro_dps: Vector3<f64>,
    pub accel_g: Vector3<f64>,
    /// The IMU's own temperature, °C.
    pub temp_c: f64,
    /// The magnetometer's reading, µT, if the IMU has one.
    pub mag_ut: Option<Vector3<f64>>,
}

impl Imu {
    /// Re-mounts the IMU on the platform (a person turning its cube): from the next sample on.
    pub fn set_mount(&mut self, mount: Mount) {
        self.mount = mount;
        self.platform_to_imu = mount.rotation().inverse();
    }

    pub fn mount(&self) -> Mount {
        self.mount
    }

    pub fn new(site: Site, mount: Mount, profile: &ImuProfile, seed: u64) -> Self {
        let dt = 1.0 / profile.sample_rate_hz;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let g = &profile.stochastic.gyro;
        let a = &profile.stochastic.accel;
        let gyro_gm = GaussMarkov::new(g.time_constant_s, g.bias_instability_dps, dt, &mut rng);
        let accel_gm = GaussMarkov::new(a.time_constant_s, a.bias_instability_mg.map(|v| v * 1e-3), dt, &mut rng);
        let rt = profile.sample_rate_hz.sqrt();
        let thermal = profile.thermal;
        let base = profile.deterministic;
        let model = match &thermal {
            Some(t) => t.at(&base, profile.temperature_c).model(),
            None => base.model(),
        };
        Imu {
            site,
            mount,
            platform_to_imu: mount.rotation().inverse(),
            model,
            base,
            thermal,
            model_temp_c: profile.temperature_c,
            magnetometer: profile.magnetometer.map(|m| (m, m.gain())),
            temperature_c: profile.temperature_c,
            rng,
            gyro_gm,
            accel_gm,
            gyro_white_dps: g.noise_density_dps_per_rthz.map(|d| d * rt),
            accel_white_g: a.noise_density_g_per_rthz.map(|d| d * rt),
            index: 0,
            bumps: Vec::new(),
            bias_steps: Vec::new(),
        }
    }

    /// Adds a permanent bias step from its start sample on (samples already made stay).
    pub fn add_bias_step(&mut self, step: BiasStep) {
        self.bias_steps.push(step);
    }

    /// Adds a disturbance to the output (one already over is harmless).
    pub fn add_bump(&mut self, bump: Bump) {
        self.bumps.push(bump);
    }

    /// The IMU's own temperature from now on, °C (the simulated chamber drives it; without one the
    /// profile's `temperature_c` stays).
    pub fn set_temperature_c(&mut self, temp_c: f64) {
        self.temperature_c = temp_c;
    }

    pub fn temperature_c(&self) -> f64 {
        self.temperature_c
    }

    /// Index of the next sample.
    pub fn index(&self) -> u64 {
        self.index
    }

    /// The Gauss-Markov bias states (gyroscopes deg/s, accelerometers g): after [`Imu::sample`], the ones that
    /// sample contains. The truth a bias estimator is compared with.
    pub fn bias_state(&self) -> ([f64; 3], [f64; 3]) {
        (self.gyro_gm.x, self.accel_gm.x)
    }

    /// The next sample for the table at `angles_deg` turning at `rates_dps`, in engineering units.
    pub fn sample(&mut self, angles_deg: &AxisTriple, rates_dps: &AxisTriple) -> RawSample {
        let inputs = imu_inputs(&self.site, &self.mount, angles_deg, rates_dps);
        let field_ut = self.magnetometer.is_some().then(|| {
            let r_li = frames::imu_in_level(&self.site, &self.mount, angles_deg);
            r_li.inverse() * self.site.magnetic.enu_ut()
        });
        self.sample_inputs(inputs, field_ut)
    }

    /// The next sample from the table's state in platform coordinates (see [`Platform`]): the same model as
    /// [`Imu::sample`], with the table's part of the kinematics computed once for every IMU on it. The
    /// inputs equal [`imu_inputs`]' to rounding (1e-16 relative); `platform` must be of this IMU's site.
    pub fn sample_platform(&mut self, platform: &PlatformInputs) -> RawSample {
        let r = &self.platform_to_imu;
        let inputs = ImuInputs {
            specific_force_g: r * platform.specific_force_g,
            angular_rate_dps: (r * platform.angular_rate_radps).map(f64::to_degrees),
        };
        let field_ut = self.magnetometer.is_some().then(|| r * platform.field_ut);
        self.sample_inputs(inputs, field_ut)
    }

    /// The sample for these true inputs; `field_ut` is the Earth field in the IMU frame (with a magnetometer).
    fn sample_inputs(&mut self, inputs: ImuInputs, field_ut: Option<Vector3<f64>>) -> RawSample {
        // The model is remade only when the temperature has moved enough to matter (0.1 mK), not per sample.
        if let Some(t) = &self.thermal {
            if (self.temperature_c - self.model_temp_c).abs() > 1e-4 {
                self.model = t.at(&self.base, self.temperature_c).model();
                self.model_temp_c = self.temperature_c;
            }
        }
        // Off the rotation centre the accelerometers also feel the centripetal acceleration (the gyroscopes'
        // g-sensitivity sees the same specific force).
        let f = inputs.specific_force_g + self.model.centripetal_g(&inputs.angular_rate_dps);
        let mut gyro = self.model.gyro_output_dps(&inputs.angular_rate_dps, &f) + self.gyro_gm.step(&mut self.rng);
        let mut accel = self.model.accel_output_g(&f) + self.accel_gm.step(&mut self.rng);
        for i in 0..3 {
            if self.gyro_white_dps[i] > 0.0 {
                gyro[i] += self.gyro_white_dps[i] * normal(&mut self.rng);
            }
            if self.accel_white_g[i] > 0.0 {
                accel[i] += self.accel_white_g[i] * normal(&mut self.rng);
            }
        }
        for b in self.bumps.iter().filter(|b| b.covers(self.index)) {
            gyro.add_scalar_mut(b.gyro_dps);
            accel.add_scalar_mut(b.accel_mg * 1e-3);
        }
        for b in self.bias_steps.iter().filter(|b| self.index >= b.start_sample) {
            gyro += Vector3::from(b.gyro_dps);
            accel += Vector3::from(b.accel_mg) * 1e-3;
        }
        let mag_ut = self.magnetometer.zip(field_ut).map(|((m, gain), h_imu)| {
            let mut out = gain * h_imu + Vector3::from(m.hard_iron_ut);
            if m.noise_ut > 0.0 {
                for v in out.iter_mut() {
                    *v += m.noise_ut * normal(&mut self.rng);
                }
            }
            out
        });
        let s = RawSample {
            index: self.index,
            gyro_dps: gyro,
            accel_g: accel,
            temp_c: self.temperature_c,
            mag_ut,
        };
        self.index += 1;
        s
    }

    /// Quantises a sample into the SPI-bridge frame: 35 bytes, or 41 with a magnetometer.
    pub fn frame(&self, s: &RawSample) -> BurstFrame {
        let b = Burst::from_si(
            s.gyro_dps.into(),
            s.accel_g.into(),
            s.temp_c,
            (s.index % 65536) as u16,
            0,
        );
        match s.mag_ut {
            Some(m) => b.with_mag_ut(m.into()),
            None => b,
        }
        .encode_frame()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Sample mean, variance and lag-1 autocorrelation.
    fn stats(x: &[f64]) -> (f64, f64, f64) {
        let n = x.len() as f64;
        let m = x.iter().sum::<f64>() / n;
        let v = x.iter().map(|a| (a - m).powi(2)).sum::<f64>() / (n - 1.0);
        let c = x.windows(2).map(|w| (w[0] - m) * (w[1] - m)).sum::<f64>() / ((n - 1.0) * v);
        (m, v, c)
    }

    fn white_only() -> ImuProfile {
        let mut p = ImuProfile::noise_free();
        p.stochastic.gyro.noise_density_dps_per_rthz = [0.0015; 3];
        p.stochastic.accel.noise_density_g_per_rthz = [0.00027; 3];
        p
    }

    #[test]
    fn noise_free_outputs_are_the_error_model_of_the_exact_inputs() {
        let site = Site::default();
        let mount = Mount {
            rpy_deg: [1.0, 2.0, 3.0],
        };
        let p = ImuProfile::noise_free();
        let mut imu = Imu::new(site, mount, &p, 7);
        let angles = [30.0, -60.0, 100.0];
        let rates = [0.0, 0.0, 45.0];
        let s = imu.sample(&angles, &rates);
        let i = imu_inputs(&site, &mount, &angles, &rates);
        let m = p.deterministic.model();
        assert_eq!(s.gyro_dps, m.gyro_output_dps(&i.angular_rate_dps, &i.specific_force_g));
        assert_eq!(s.accel_g, m.accel_output_g(&i.specific_force_g));
        let b = Burst::decode(&imu.frame(&s)).unwrap();
        assert_eq!(b.counter, 0);
        assert_eq!(b.temp, 250);
        assert_eq!(imu.sample(&angles, &rates).index, 1);
    }

    #[test]
    fn sampling_through_the_platform_is_sampling_through_imu_inputs() {
        // The fixture's path (the table's kinematics once, then each unit's mount) against frames.rs, with
        // every error term and the noise on, for the same seed: equal to rounding, noise draws in step.
        let site = Site {
            latitude_deg: -33.0,
            heading_deg: 200.0,
            ..Site::default()
        };
        let p = ImuProfile {
            magnetometer: Some(Magnetometer::default()),
            ..ImuProfile::default()
        };
        let platform = Platform::new(&site);
        for rpy_deg in [[0.0, 0.0, 0.0], [0.0, 90.0, -90.0], [30.0, 45.0, 60.0]] {
            let mount = Mount { rpy_deg };
            let mut a = Imu::new(site, mount, &p, 9);
            let mut b = a.clone();
            for (angles, rates) in [
                ([10.0, -70.0, 135.0], [0.0, 0.0, 0.0]),
                ([5.0, 20.0, -3.0], [30.0, -5.0, 100.0]),
            ] {
                let sa = a.sample(&angles, &rates);
                let sb = b.sample_platform(&platform.inputs(&angles, &rates));
                assert_eq!(sa.index, sb.index);
                assert!(
                    (sa.gyro_dps - sb.gyro_dps).amax() < 1e-12,
                    "{mount:?}: {sa:?} vs {sb:?}"
                );
                assert!((sa.accel_g - sb.accel_g).amax() < 1e-14, "{mount:?}: {sa:?} vs {sb:?}");
                assert!((sa.mag_ut.unwrap() - sb.mag_ut.unwrap()).amax() < 1e-11);
            }
        }
    }

    #[test]
    fn varied_profiles_scale_each_parameter_by_half_to_one_and_a_half_with_a_sign() {
        let p = ImuProfile {
            magnetometer: Some(Magnetometer::default()),
            ..ImuProfile::default()
        };
        let a = p.varied(1);
        assert_eq!(a, p.varied(1), "deterministic in the seed");
        let b = p.varied(2);
        let base = p.deterministic.named_values();
        let mut negative = 0;
        for v in [&a, &b] {
            for ((name, x0), (_, x)) in base.iter().zip(v.deterministic.named_values()) {
                let k = x / x0;
                assert!((0.5..1.5).contains(&k.abs()), "{name}: {x} from {x0}");
                negative += usize::from(k < 0.0);
            }
            let m = v.magnetometer.unwrap();
            for (h, h0) in m.hard_iron_ut.iter().zip(Magnetometer::default().hard_iron_ut) {
                assert!((0.5..1.5).contains(&(h / h0).abs()));
            }
            assert_eq!(m.soft_iron, Magnetometer::default().soft_iron);
            assert_eq!(v.stochastic, p.stochastic);
            assert_eq!(v.sample_rate_hz, p.sample_rate_hz);
        }
        // 2 × 27 coin flips: both signs occur (P(not) ≈ 1e-16).
        assert!(negative > 0 && negative < 2 * base.len(), "{negative}");
        assert_ne!(a.deterministic, b.deterministic);
        a.validate().unwrap();
    }

    #[test]
    fn thermal_coefficients_move_bias_and_scale_factor_by_their_polynomial() {
        // An ideal IMU but for the temperature terms: at rest with z up, the z accelerometer reads
        // (1 + S(T))·f + b(T); at 10 °C and 60 °C the change from 25 °C is the polynomial in ΔT.
        let mut p = ImuProfile::noise_free();
        p.deterministic = Calibration::default();
        let t = ThermalCoefficients {
            reference_c: 25.0,
            accel_bias_mg: [[0.0; 3], [0.0; 3], [0.1, 0.002, 1e-5]],
            accel_scale_factor_ppm: [[0.0; 3], [0.0; 3], [20.0, 0.0, 0.0]],
            gyro_bias_dps: [[0.01, 0.0, 0.0], [0.0; 3], [0.0; 3]],
            gyro_scale_factor_ppm: [[0.0; 3]; 3],
        };
        p.thermal = Some(t);
        let site = Site::default();
        let mut imu = Imu::new(site, Mount::default(), &p, 1);
        let f = imu_inputs(&site, &Mount::default(), &[0.0; 3], &[0.0; 3]).specific_force_g;
        for temp in [10.0, 25.0, 60.0] {
            imu.set_temperature_c(temp);
            let s = imu.sample(&[0.0; 3], &[0.0; 3]);
            let d: f64 = temp - 25.0;
            let bias_g = (0.1 * d + 0.002 * d * d + 1e-5 * d.powi(3)) * 1e-3;
            let want = (1.0 + 20.0e-6 * d) * f.z + bias_g;
            assert!(
                (s.accel_g.z - want).abs() < 1e-12,
                "{temp} °C: {} vs {want}",
                s.accel_g.z
            );
            let w = imu_inputs(&site, &Mount::default(), &[0.0; 3], &[0.0; 3]).angular_rate_dps;
            assert!((s.gyro_dps.x - (w.x + 0.01 * d)).abs() < 1e-12);
            assert_eq!(s.temp_c, temp);
            assert_eq!(Burst::decode(&imu.frame(&s)).unwrap().temp, (temp * 10.0) as i16);
        }
    }

    #[test]
    fn the_magnetometer_reads_soft_and_hard_iron_of_the_rotated_field() {
        let mut p = ImuProfile::noise_free();
        let m = Magnetometer {
            noise_ut: 0.0,
            ..Magnetometer::default()
        };
        p.magnetometer = Some(m);
        let site = Site::default();
        let mount = Mount {
            rpy_deg: [0.0, 0.0, 90.0],
        };
        let mut imu = Imu::new(site, mount, &p, 3);
        // At heading 0 the base x points North and y West (frames.rs); the 90° yaw mount turns the IMU x to
        // West and its y to South, so by hand h_I = (−h_E, −h_N, h_U).
        let h_l = site.magnetic.enu_ut();
        let h_i = Vector3::new(-h_l.x, -h_l.y, h_l.z);
        let s = imu.sample(&[0.0; 3], &[0.0; 3]);
        let c = nalgebra::Rotation3::new(Vector3::from(m.alignment_mrad) * 1e-3);
        let sm = nalgebra::Matrix3::from_fn(|r, k| m.soft_iron[r][k]);
        let want = sm * (c * h_i) + Vector3::from(m.hard_iron_ut);
        assert!((s.mag_ut.unwrap() - want).norm() < 1e-9, "{:?} vs {want:?}", s.mag_ut);
        let b = Burst::decode(&imu.frame(&s)).unwrap();
        let mag = b.mag.expect("a 9-axis frame");
        for k in 0..3 {
            assert!((f64::from(mag[k]) * 0.01 - want[k]).abs() <= 0.005 + 1e-9);
        }
        let mut bad = Magnetometer::default();
        bad.soft_iron[0][1] = 0.5;
        assert!(bad.validate().unwrap_err().contains("symmetric"));
    }

    #[test]
    fn an_imu_off_centre_feels_the_centripetal_acceleration() {
        // An ideal IMU (identity error model, no noise) 50 mm along its x axis from the rotation centre.
        let mut p = ImuProfile::noise_free();
        p.deterministic = Calibration::default();
        p.deterministic.accelerometer.lever_arm_mm = Some([50.0, 0.0, 0.0]);
        let site = Site::default();
        let mut imu = Imu::new(site, Mount::default(), &p, 1);
        let rates = [0.0, 0.0, 200.0];
        let centred = imu_inputs(&site, &Mount::default(), &[0.0; 3], &rates);
        assert!(
            (centred.angular_rate_dps.z - 200.0).abs() < 0.01,
            "the inner axis is IMU z"
        );
        let s = imu.sample(&[0.0; 3], &rates);
        // a = ω² r towards the centre: (200 · π/180 rad/s)² · 0.05 m = 0.609 m/s² = 0.0621 g along −x. Earth
        // rate adds 2 ω Ω r ≈ 3e-6 g at most.
        let w_rad_s = 200.0 * std::f64::consts::PI / 180.0;
        let expect_g = -w_rad_s * w_rad_s * 0.05 / 9.80665;
        let d = s.accel_g - centred.specific_force_g;
        assert!((d.x - expect_g).abs() < 1e-5, "{} g vs {expect_g} g", d.x);
        assert!(d.y.abs() < 1e-5 && d.z.abs() < 1e-5, "{d}");
        // At rest the lever arm changes nothing (Earth rate's own centripetal term is ~3e-11 g).
        let still = imu.sample(&[0.0; 3], &[0.0; 3]);
        let rest = imu_inputs(&site, &Mount::default(), &[0.0; 3], &[0.0; 3]);
        assert!((still.accel_g - rest.specific_force_g).norm() < 1e-9);
    }

    #[test]
    fn profile_lever_arm_and_optional_terms_reach_the_truth() {
        let p = ImuProfile::from_toml(
            "[deterministic.accelerometer]\nlever_arm_mm = [50, 0, -10]\n[deterministic.gyroscope]\nnonlinearity_ppm_per_dps = [1, 2, 3]\n",
        )
        .unwrap();
        assert_eq!(p.deterministic.accelerometer.lever_arm_mm, Some([50.0, 0.0, -10.0]));
        assert_eq!(
            p.deterministic.gyroscope.nonlinearity_ppm_per_dps,
            Some([1.0, 2.0, 3.0])
        );
        assert_eq!(p.deterministic.gyroscope.scale_factor_asymmetry_ppm, None);
        assert_eq!(
            p.deterministic.accelerometer.bias_mg,
            Calibration::thesis_table6().accelerometer.bias_mg
        );
        // The simulator's truth is the profile's deterministic block, serialised as truth.json is.
        let truth = serde_json::to_value(p.deterministic).unwrap();
        assert_eq!(
            truth["accelerometer"]["lever_arm_mm"],
            serde_json::json!([50.0, 0.0, -10.0])
        );
        for (text, key) in [
            (
                "[deterministic.accelerometer]\nlever_arm = [1,2,3]",
                "deterministic.accelerometer.lever_arm",
            ),
            (
                "[deterministic.sigma.gyroscope]\nbias_dps = [1,2,3]",
                "deterministic.sigma",
            ),
        ] {
            let e = ImuProfile::from_toml(text).unwrap_err().to_string();
            assert!(e.contains(key), "{text:?}: {e}");
        }
    }

    #[test]
    fn a_bias_step_offsets_each_channel_from_its_sample_on() {
        let p = ImuProfile::noise_free();
        let mut plain = Imu::new(Site::default(), Mount::default(), &p, 1);
        let mut stepped = plain.clone();
        stepped.add_bias_step(BiasStep {
            start_sample: 4,
            gyro_dps: [0.0, 0.0, 0.05],
            accel_mg: [-2.0, 0.0, 0.0],
        });
        for k in 0..10u64 {
            let (a, b) = (plain.sample(&[0.0; 3], &[0.0; 3]), stepped.sample(&[0.0; 3], &[0.0; 3]));
            let on = if k >= 4 { 1.0 } else { 0.0 };
            let (dg, da) = (b.gyro_dps - a.gyro_dps, b.accel_g - a.accel_g);
            let want = [0.0, 0.0, 0.05 * on, -0.002 * on, 0.0, 0.0];
            let got = [dg[0], dg[1], dg[2], da[0], da[1], da[2]];
            assert!(
                got.iter().zip(want).all(|(g, w)| (g - w).abs() < 1e-12),
                "sample {k}: {got:?}"
            );
        }
    }

    #[test]
    fn a_bump_offsets_every_output_for_its_samples_only() {
        let p = ImuProfile::noise_free();
        let mut plain = Imu::new(Site::default(), Mount::default(), &p, 1);
        let mut bumped = plain.clone();
        bumped.add_bump("3, 2, 50, -0.5".parse().unwrap());
        for k in 0..8u64 {
            let (a, b) = (plain.sample(&[0.0; 3], &[0.0; 3]), bumped.sample(&[0.0; 3], &[0.0; 3]));
            let (dg, da) = (b.gyro_dps - a.gyro_dps, b.accel_g - a.accel_g);
            let (want_g, want_a) = if (3..5).contains(&k) { (-0.5, 0.050) } else { (0.0, 0.0) };
            for i in 0..3 {
                assert!(
                    (dg[i] - want_g).abs() < 1e-12 && (da[i] - want_a).abs() < 1e-12,
                    "sample {k}: {dg} {da}"
                );
            }
        }
        for (text, needle) in [
            ("1,2,3", "3 fields"),
            ("x,2,3,4", "START `x`"),
            ("1,-2,3,4", "SAMPLES `-2`"),
            ("1,2,nan,4", "ACCEL_MG `nan`"),
            ("1,2,3,inf", "GYRO_DPS `inf`"),
        ] {
            let e = text.parse::<Bump>().unwrap_err().to_string();
            assert!(
                e.contains(needle) && e.contains("START,SAMPLES,ACCEL_MG,GYRO_DPS"),
                "{text}: {e}"
            );
        }
    }

    #[test]
    fn white_noise_std_is_density_times_root_rate() {
        let p = white_only();
        let mut imu = Imu::new(Site::default(), Mount::default(), &p, 1);
        let n = 200_000;
        let mut gx = Vec::with_capacity(n);
        let mut az = Vec::with_capacity(n);
        for _ in 0..n {
            let s = imu.sample(&[0.0; 3], &[0.0; 3]);
            gx.push(s.gyro_dps.x);
            az.push(s.accel_g.z);
        }
        for (x, density) in [(&gx, 0.0015), (&az, 0.00027)] {
            let (_, v, c) = stats(x);
            let sigma = density * 1000f64.sqrt();
            // The sample std of n normals has relative standard error 1/sqrt(2n); allow 5 of those.
            let rel = 5.0 / (2.0 * n as f64).sqrt();
            assert!((v.sqrt() / sigma - 1.0).abs() < rel, "std {} vs {sigma}", v.sqrt());
            // White: lag-1 autocorrelation is 0 within 5/sqrt(n).
            assert!(c.abs() < 5.0 / (n as f64).sqrt(), "autocorrelation {c}");
        }
    }

    #[test]
    fn gauss_markov_variance_and_correlation() {
        // A short time constant so a long run holds many correlation times: T = 0.05 s = 50 samples.
        let mut p = ImuProfile::noise_free();
        p.stochastic.accel.time_constant_s = [0.05; 3];
        p.stochastic.accel.bias_instability_mg = [0.5; 3];
        let mut imu = Imu::new(Site::default(), Mount::default(), &p, 3);
        let n = 400_000;
        let base = imu.sample(&[0.0; 3], &[0.0; 3]).accel_g.x - imu.accel_gm.x[0];
        let x: Vec<f64> = (0..n)
            .map(|_| imu.sample(&[0.0; 3], &[0.0; 3]).accel_g.x - base)
            .collect();
        let (m, v, c) = stats(&x);
        let sigma = 0.5e-3;
        let phi = (-1e-3f64 / 0.05).exp();
        // Effective sample count of an AR(1) series: n (1 − φ)/(1 + φ).
        let n_eff = n as f64 * (1.0 - phi) / (1.0 + phi);
        assert!(m.abs() < 5.0 * sigma / n_eff.sqrt(), "mean {m}");
        assert!(
            (v / (sigma * sigma) - 1.0).abs() < 5.0 * (2.0 / n_eff).sqrt(),
            "variance {v}"
        );
        // Lag-1 estimate: standard error about sqrt((1 − φ²)/n).
        assert!(
            (c - phi).abs() < 5.0 * ((1.0 - phi * phi) / n as f64).sqrt() + 2.0 / n_eff,
            "lag-1 {c} vs {phi}"
        );
    }

    #[test]
    fn same_seed_same_stream() {
        let p = ImuProfile::default();
        let mut a = Imu::new(Site::default(), Mount::default(), &p, 42);
        let mut b = Imu::new(Site::default(), Mount::default(), &p, 42);
        let mut c = Imu::new(Site::default(), Mount::default(), &p, 43);
        let sa = a.sample(&[0.0; 3], &[0.0; 3]);
        assert_eq!(sa, b.sample(&[0.0; 3], &[0.0; 3]));
        assert_ne!(sa, c.sample(&[0.0; 3], &[0.0; 3]));
    }
}
