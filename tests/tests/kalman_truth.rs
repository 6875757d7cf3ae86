//! The Kalman bias-instability estimate (thesis chapter 6) against the simulator's true Gauss-Markov state.
//!
//! The simulated IMU (thesis profile: Tables 6 and 7, 1 kHz) sits still at a fixed, tilted table attitude for
//! 300 s. Each sample goes through the SPI-bridge quantisation, is compensated with the true calibration
//! (eq. 5.17/5.18) and has the true reference input subtracted; the filter runs on that with the profile's
//! true noise parameters and is compared with the bias state the simulator put into each sample.
//!
//! What the measurement holds besides bias + white noise, all negligible against the filter's σ:
//! - quantisation, 3.8e-7 deg/s and 3.8e-9 g per LSB (σ = LSB/√12), against white noise of 0.047 deg/s and
//!   0.0085 g per sample;
//! - compensation maps the output errors through (I + S + M)⁻¹, so the measured bias is the true one times
//!   1 − 1.6 % at most plus a few mrad of the other axes': about 1e-4 deg/s and 1e-5 g, against a posterior σ
//!   of 1.6e-3 deg/s and 3.6e-4 g;
//! - the gyroscopes' g-sensitivity (0.05 deg/s/g) removed with the compensated, noisy accelerometer
//!   carries 0.05 × the accelerometer error into them: 4e-4 deg/s white, against 0.047.

use ratectl_procedures::geometry::frames::{imu_inputs, Mount};
use ratectl_procedures::geometry::site::Site;
use ratectl_procedures::noise::kalman::{estimate, KalmanTuning, TruthStats, Tuning};
use ratectl_procedures::Vector3;
use sim_table::imu::Imu;
use sim_table::ImuProfile;

const SECONDS: usize = 300;
/// Left out of the statistics: the first seconds, while P moves from P0 to its steady state.
const SKIP_S: usize = 10;

struct Run {
    rate_hz: f64,
    residuals: Vec<[f64; 6]>,
    truth: Vec<[f64; 6]>,
    tuning: KalmanTuning,
}

fn simulate() -> Run {
    let profile = ImuProfile::default();
    let site = Site::default();
    let mount = Mount {
        rpy_deg: [1.0, 2.0, 3.0],
    };
    let angles = [30.0, -60.0, 100.0];
    let rates = [0.0; 3];
    let mut imu = Imu::new(site, mount, &profile, 2026);
    let model = profile.deterministic.model();
    let reference = imu_inputs(&site, &mount, &angles, &rates);
    let n = SECONDS * profile.sample_rate_hz as usize;
    let mut residuals = Vec::with_capacity(n);
    let mut truth = Vec::with_capacity(n);
    for _ in 0..n {
        let raw = imu.sample(&angles, &rates);
        let q = ratectl_drivers::bridge::Burst::decode(&imu.frame(&raw))
            .unwrap()
            .to_sample(raw.index);
        let accel = model.compensate_accel_g(&Vector3::from(q.accel_g));
        let gyro = model.compensate_gyro_dps(&Vector3::from(q.gyro_dps), &accel);
        let dg = gyro - reference.angular_rate_dps;
        let da = accel - reference.specific_force_g;
        residuals.push([dg.x, dg.y, dg.z, da.x, da.y, da.z]);
        let (g, a) = imu.bias_state();
        truth.push([g[0], g[1], g[2], a[0], a[1], a[2]]);
    }
    let g = &profile.stochastic.gyro;
    let a = &profile.stochastic.accel;
    let cat = |x: [f64; 3], y: [f64; 3]| [x[0], x[1], x[2], y[0], y[1], y[2]];
    let tuning = KalmanTuning::from_densities(
        cat(g.time_constant_s, a.time_constant_s),
        cat(g.bias_instability_dps, a.bias_instability_mg.map(|v| v * 1e-3)),
        cat(g.noise_density_dps_per_rthz, a.noise_density_g_per_rthz),
        profile.sample_rate_hz,
    );
    Run {
        rate_hz: profile.sample_rate_hz,
        residuals,
        truth,
        tuning,
    }
}

fn stats(run: &Run, tuning: Tuning) -> [TruthStats; 6] {
    let mut t = run.tuning;
    t.tuning = tuning;
    let out = estimate(&run.residuals, run.rate_hz, &t).unwrap();
    let s = out.against_truth(&run.truth, SKIP_S * run.rate_hz as usize).unwrap();
    eprintln!(
        "{tuning:?} tuning, {SECONDS} s at {} Hz, first {SKIP_S} s left out:",
        run.rate_hz
    );
    eprintln!(
        "{:<4} {:>12} {:>12} {:>10} {:>10}",
        "ch", "rms error", "mean σ", "in ±3σ", "rms(e/σ)"
    );
    for c in &s {
        eprintln!(
            "{:<4} {:>12.4e} {:>12.4e} {:>10.5} {:>10.4}",
            c.channel.name(),
            c.rms_error,
            c.mean_sigma,
            c.within_3sigma,
            c.rms_normalised
        );
    }
    s
}

#[test]
fn consistent_tuning_matches_the_true_gauss_markov_state() {
    let run = simulate();
    for c in stats(&run, Tuning::Consistent) {
        let name = c.channel.name();
        // The normalised error e/σ is N(0, 1) at every sample if the filter is consistent. It is correlated
        // over the filter's closed-loop time constant (0.8 s for the gyroscopes, 0.4 s for the
        // accelerometers), so 290 s hold about 350 independent values of e² for the gyroscopes: the RMS has a
        // relative standard error of about 1/√(2·350) ≈ 4 %, and the issue's [0.7, 1.4] is more than 7 of
        // those either way. The bound 0.15 is about 4 standard errors.
        assert!(
            (0.7..=1.4).contains(&c.rms_normalised),
            "{name}: RMS of error/σ {}",
            c.rms_normalised
        );
        assert!(
            (c.rms_normalised - 1.0).abs() < 0.15,
            "{name}: RMS of error/σ {}",
            c.rms_normalised
        );
        // 0.9973 expected; with ~350 independent values the fraction outside (0.0027) has a standard error
        // of about 0.003, so 0.98 is more than 5 standard errors below.
        assert!(
            c.within_3sigma > 0.98,
            "{name}: {} of the samples within ±3σ",
            c.within_3sigma
        );
        // The estimate is better than knowing nothing (the prior σ_bias) and its error is what σ says.
        let prior = run.tuning.channels[c.channel.index()].sigma_bias;
        assert!(
            c.rms_error < 0.8 * prior,
            "{name}: RMS error {} vs σ_bias {prior}",
            c.rms_error
        );
    }
}

#[test]
fn thesis_tuning_reports_three_times_the_actual_error() {
    let run = simulate();
    for c in stats(&run, Tuning::Thesis) {
        let name = c.channel.name();
        // Same gain as the consistent filter, σ scaled by 3: the RMS of error/σ is about 1/3.
        assert!(c.rms_normalised < 0.5, "{name}: RMS of error/σ {}", c.rms_normalised);
        assert!(c.rms_normalised > 0.25, "{name}: RMS of error/σ {}", c.rms_normalised);
        assert!(c.within_3sigma > 0.999, "{name}: {}", c.within_3sigma);
    }
}
