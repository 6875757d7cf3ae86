//! A noise-free simulated run, fitted, recovers the simulator's truth: exactly at the pole, where every
//! reference input is exact; within the bound of the one approximation (the horizontal Earth rate left
//! out of the rate steps' references) elsewhere.

use ratectl_tests::{flatten, flatten_params, group, json_stdout, ratectl, Flat};
use std::collections::BTreeMap;

const NOISE_FREE: &str =
    "[stochastic.gyro]\nbias_instability_dps = [0, 0, 0]\nnoise_density_dps_per_rthz = [0, 0, 0]\n\
[stochastic.accel]\nbias_instability_mg = [0, 0, 0]\nnoise_density_g_per_rthz = [0, 0, 0]\n";

fn run(latitude_deg: f64) -> (Flat, Flat) {
    let dir = tempfile::tempdir().unwrap();
    let profile = dir.path().join("noise-free.toml");
    std::fs::write(&profile, NOISE_FREE).unwrap();
    let config = dir.path().join("site.toml");
    std::fs::write(
        &config,
        format!("[site]\nlatitude_deg = {latitude_deg}\nheading_deg = 30\n"),
    )
    .unwrap();
    let rec = dir.path().join("r.mcap");
    let out = ratectl(&[
        "--config",
        config.to_str().unwrap(),
        "run",
        "thesis",
        "--sim",
        "--time-scale",
        "100",
        "--sim-profile",
        profile.to_str().unwrap(),
        "--record",
        rec.to_str().unwrap(),
        "--json",
    ]);
    let doc = json_stdout(&out);
    (flatten_params(&doc["calibration"]), flatten(&doc["truth"]))
}

/// The scale of each parameter group: its largest magnitude in the truth.
fn scales(truth: &[(String, f64)]) -> BTreeMap<String, f64> {
    let mut m: BTreeMap<String, f64> = BTreeMap::new();
    for (n, v) in truth {
        let e = m.entry(group(n).to_string()).or_default();
        *e = e.max(v.abs());
    }
    m
}

/// What the output words can resolve at all: a step mean is exact only to half an LSB, since a noise-free
/// sample is the same word 3000 times. One LSB bounds what that leaves in the bias and, across the ±1 g
/// the static steps span, in the g-sensitivity (0.05 deg/s/g × 1e-6 is below a gyro word).
fn quantisation_floor(group: &str) -> f64 {
    match group {
        "gyroscope.bias_dps" | "gyroscope.g_sensitivity_dps_per_g" => ratectl_drivers::bridge::GYRO_LSB_DPS,
        "accelerometer.bias_mg" => ratectl_drivers::bridge::ACCEL_LSB_G * 1e3,
        _ => 0.0,
    }
}

#[test]
fn at_the_pole_the_fit_is_exact_to_1e6_of_each_parameters_scale() {
    let (est, truth) = run(90.0);
    let scale = scales(&truth);
    for ((n, e), (_, t)) in est.iter().zip(&truth) {
        let tol = (1e-6 * scale[group(n)]).max(quantisation_floor(group(n)));
        assert!((e - t).abs() <= tol, "{n}: estimated {e}, truth {t}, tolerance {tol}");
    }
}

#[test]
fn at_mid_latitude_only_the_gyro_parameters_feel_the_horizontal_earth_rate_within_its_bound() {
    let (est, truth) = run(45.0);
    let scale = scales(&truth);
    // The rate steps' references leave out Ω cos φ, which turns in the plane of the non-tested axes. In the
    // per-row fit K_kj = Σ r·w̃ / Σ r², an input error of at most Ω cos φ per step moves K by at most
    // Ω cos φ · Σ|r| / Σ r²: fully into the misalignments, and through them (≤ 0.01) into the scale factors.
    let rates = [1.0, 5.0, 10.0, 15.0, 20.0, 50.0, 75.0, 100.0, 150.0, 200.0];
    let sum_abs: f64 = 2.0 * rates.iter().sum::<f64>();
    let sum_sq: f64 = 2.0 * rates.iter().map(|r| r * r).sum::<f64>();
    let horizontal_dps = 7.292_115e-5f64.to_degrees() * 45f64.to_radians().cos();
    let bound = horizontal_dps * sum_abs / sum_sq;
    for ((n, e), (_, t)) in est.iter().zip(&truth) {
        let g = group(n);
        // Bias and g-sensitivity also use the rate steps about each sensor's own axis, where the left-out
        // rate reaches the sensor only through its misalignments (≤ 0.01): at most 0.01 · Ω cos φ.
        let tol = match g {
            "gyroscope.misalignment_mrad" => bound * 1e3,
            "gyroscope.scale_factor_ppm" => 0.01 * bound * 1e6,
            "gyroscope.bias_dps" | "gyroscope.g_sensitivity_dps_per_g" => 0.01 * horizontal_dps,
            _ => 1e-6 * scale[g],
        };
        if g.starts_with("gyroscope.") {
            eprintln!("{n}: error {:.3e} (tolerance {tol:.3e})", e - t);
        }
        assert!(
            (e - t).abs() <= tol.max(1e-6 * scale[g]),
            "{n}: estimated {e}, truth {t}, tolerance {tol}"
        );
    }
}
