//! The stochastic characterisation end to end, against the simulator's truth: a noise run recovers the
//! simulated noise parameters, the Kalman filter tracks the true Gauss-Markov bias with honest σ, the
//! rotation-modulation experiment shows time-correlated errors averaging out and white noise not, and the
//! analyses read CSV and refuse bad input with messages that say where.

use ratectl_tests::{fails_with, json_stdout, ratectl, read_mcap_py, rms};
use serde_json::Value;
use std::path::Path;

const CHANNELS: [&str; 6] = ["gx", "gy", "gz", "ax", "ay", "az"];

/// The thesis IMU's noise (Table 7, the simulator's default profile) per channel, in the channel's units:
/// (white noise density /√Hz, Gauss-Markov σ, Gauss-Markov τ s).
fn profile_truth(profile: &Value, ch: usize) -> (f64, f64, f64) {
    let (grp, k) = if ch < 3 { ("gyro", ch) } else { ("accel", ch - 3) };
    let g = &profile["stochastic"][grp];
    let density = if ch < 3 {
        g["noise_density_dps_per_rthz"][k].as_f64().unwrap()
    } else {
        g["noise_density_g_per_rthz"][k].as_f64().unwrap()
    };
    let sigma = if ch < 3 {
        g["bias_instability_dps"][k].as_f64().unwrap()
    } else {
        g["bias_instability_mg"][k].as_f64().unwrap() * 1e-3
    };
    (density, sigma, g["time_constant_s"][k].as_f64().unwrap())
}

fn num(v: &Value, what: &str) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("{what} is not a number: {v}"))
}

/// Equal to 1e-9 relative: a recording keeps SI values, so deg/s and g come back with their last bits moved.
fn assert_close_arrays(a: &Value, b: &Value, what: &str) {
    let (a, b) = (a.as_array().unwrap(), b.as_array().unwrap());
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    for (x, y) in a.iter().zip(b) {
        let (x, y) = (num(x, what), num(y, what));
        assert!(((x - y) / y).abs() < 1e-9, "{what}: {x} vs {y}");
    }
}

#[test]
fn a_noise_run_recovers_the_simulated_noise_and_the_kalman_filter_tracks_the_true_bias() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("noise.mcap");
    let rec_s = rec.to_str().unwrap();
    // 20 minutes at 1 kHz: 80 correlation times of the gyro's 15 s Gauss-Markov bias.
    let doc = json_stdout(&ratectl(&[
        "run",
        "noise",
        "--sim",
        "--seed",
        "3",
        "--time-scale",
        "100",
        "--dwell-s",
        "1200",
        "--record",
        rec_s,
        "--json",
    ]));
    let step = &doc["noise"]["steps"][0];
    assert_eq!(step["samples"], 1_200_000);
    let mut normalised = Vec::new();
    eprintln!(
        "{:<3} {:>12} {:>12} {:>11} {:>11} {:>9} {:>9}",
        "ch", "density", "truth", "GM σ", "truth", "GM τ", "truth"
    );
    for (i, ch) in CHANNELS.iter().enumerate() {
        let (density, sigma, tau) = profile_truth(&doc["sim_profile"], i);
        let p = &step["channels"][ch]["parameters"];
        let n_est = num(&p["random_walk"]["value"], "random walk");
        let gm = &p["gauss_markov"];
        let (s_est, s_sig) = (
            num(&gm["sigma"]["value"], "GM σ"),
            num(&gm["sigma"]["sigma"], "σ of GM σ"),
        );
        let (t_est, t_sig) = (
            num(&gm["tau_s"]["value"], "GM τ"),
            num(&gm["tau_s"]["sigma"], "σ of GM τ"),
        );
        eprintln!("{ch:<3} {n_est:>12.4e} {density:>12.4e} {s_est:>11.3e} {sigma:>11.3e} {t_est:>9.2} {tau:>9.2}");
        // The figure: white noise density within 5 %.
        assert!(
            (n_est / density - 1.0).abs() < 0.05,
            "{ch}: density {n_est} vs {density}"
        );
        // Gauss-Markov σ and τ within their stated uncertainty: each within 3.5σ (all twelve pass together
        // with probability > 99 % if the σ are honest), and their normalised errors of about unit size.
        for (what, est, sig, truth) in [("σ", s_est, s_sig, sigma), ("τ", t_est, t_sig, tau)] {
            let z = (est - truth) / sig;
            assert!(
                z.abs() < 3.5,
                "{ch}: GM {what} {est} ± {sig} vs truth {truth} ({z:.1}σ)"
            );
            normalised.push(z);
        }
    }
    let z_rms = rms(normalised.iter().copied());
    eprintln!("RMS of the normalised GM errors: {z_rms:.2}");
    assert!(z_rms < 1.8, "GM uncertainties are not honest: RMS(error/σ) = {z_rms}");

    // `allan` on the recording gives the same curve as the run's report, and kalibr's imu.yaml in SI.
    let yaml = dir.path().join("imu.yaml");
    let a = json_stdout(&ratectl(&[
        "allan",
        rec_s,
        "--channels",
        "gx,gy,gz,ax,ay,az",
        "--json",
        "--kalibr",
        yaml.to_str().unwrap(),
    ]));
    assert_close_arrays(
        &a["channels"]["gx"]["adev"],
        &step["channels"]["gx"]["adev"],
        "allan against the run",
    );
    assert_eq!(a["channels"]["gx"]["tau_s"][0], 0.001);
    let y = std::fs::read_to_string(&yaml).unwrap();
    let field = |k: &str| -> f64 {
        let line = y
            .lines()
            .find(|l| l.starts_with(k))
            .unwrap_or_else(|| panic!("{k} in\n{y}"));
        line.split(':')
            .nth(1)
            .unwrap()
            .split('#')
            .next()
            .unwrap()
            .trim()
            .parse()
            .unwrap()
    };
    let gyro_density_rad = 0.0015f64.to_radians();
    let accel_density_si = 0.00027 * 9.80665;
    assert!(
        (field("gyroscope_noise_density") / gyro_density_rad - 1.0).abs() < 0.05,
        "{y}"
    );
    assert!(
        (field("accelerometer_noise_density") / accel_density_si - 1.0).abs() < 0.05,
        "{y}"
    );
    assert!(
        field("gyroscope_random_walk") > 0.0 && field("accelerometer_random_walk") > 0.0,
        "{y}"
    );
    assert_eq!(field("update_rate"), 1000.0);

    // The Kalman filter on the data compensated with the true calibration, against the true bias.
    let truth = dir.path().join("truth.json");
    std::fs::write(&truth, doc["truth"].to_string()).unwrap();
    let csv = dir.path().join("bias.csv");
    let out_rec = dir.path().join("with-bias.mcap");
    let k = json_stdout(&ratectl(&[
        "kalman",
        rec_s,
        "--calibration",
        truth.to_str().unwrap(),
        "--noise",
        "profile",
        "--csv-out",
        csv.to_str().unwrap(),
        "--output",
        out_rec.to_str().unwrap(),
        "--json",
    ]));
    for ch in CHANNELS {
        let c = &k["truth_comparison"][ch];
        let (z, inside) = (
            num(&c["rms_normalised"], "rms_normalised"),
            num(&c["within_3sigma"], "within"),
        );
        eprintln!(
            "kalman {ch}: RMS error {}, RMS(error/σ) {z:.2}, inside ±3σ {inside:.4}",
            c["rms_error"]
        );
        assert!((0.7..=1.4).contains(&z), "{ch}: RMS of error/σ {z} outside [0.7, 1.4]");
        assert!(inside > 0.98, "{ch}: only {inside} inside ±3σ");
    }
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next().unwrap(),
        "t_s,gx_bias_dps,gy_bias_dps,gz_bias_dps,ax_bias_g,ay_bias_g,az_bias_g,gx_sigma_dps,gy_sigma_dps,\
         gz_sigma_dps,ax_sigma_g,ay_sigma_g,az_sigma_g"
    );
    assert_eq!(lines.count(), 1_200_000);
    // The copy holds the original data and the estimate, readable by the official Python reader.
    let pyv = read_mcap_py(&out_rec);
    assert_eq!(
        pyv["imu_count"].as_u64().unwrap(),
        ratectl_tests::read_recording(&rec).unwrap().imu.len() as u64
    );
    assert_eq!(pyv["json_counts"]["/kalman/bias"], 120_000, "100 Hz over 1200 s");

    // The thesis's (3σ)² tuning has the same gain but reports σ three times too large.
    let thesis = json_stdout(&ratectl(&[
        "kalman",
        rec_s,
        "--calibration",
        truth.to_str().unwrap(),
        "--noise",
        "profile",
        "--tuning",
        "thesis",
        "--json",
    ]));
    for ch in CHANNELS {
        let z = num(&thesis["truth_comparison"][ch]["rms_normalised"], "rms_normalised");
        assert!(z < 0.5, "{ch}: thesis tuning RMS(error/σ) {z}");
    }
    // Tuned from the noise analysis of the same data instead of the profile: still consistent.
    let adev = json_stdout(&ratectl(&[
        "kalman",
        rec_s,
        "--calibration",
        truth.to_str().unwrap(),
        "--json",
    ]));
    for ch in CHANNELS {
        let z = num(&adev["truth_comparison"][ch]["rms_normalised"], "rms_normalised");
        assert!((0.7..=1.4).contains(&z), "{ch}: ADEV-tuned RMS of error/σ {z}");
    }
}

#[test]
fn turning_about_z_averages_out_the_correlated_errors_of_x_and_y_but_not_their_white_noise() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("mod.mcap");
    let doc = json_stdout(&ratectl(&[
        "run",
        "rotation-modulation",
        "--sim",
        "--seed",
        "5",
        // Half the noise run's scale: this run moves after a long dwell, and runs beside the noise run, so
        // its pipeline lag must stay well inside the sequencer's allowance on a loaded machine.
        "--time-scale",
        "50",
        "--dwell-s",
        "600",
        "--record",
        rec.to_str().unwrap(),
        "--json",
    ]));
    let m = &doc["modulation"];
    assert!((num(&m["rate_dps"], "rate") - 30.0).abs() < 0.01);
    for ch in ["gx", "gy", "ax", "ay"] {
        let c = &m["channels"][ch];
        let white = num(&c["white_ratio"], "white ratio");
        eprintln!(
            "{ch}: white ratio {white:.3} at {} s, correlated ratio {:.3} at {} s",
            c["white_tau_s"], c["correlated_ratio"], c["correlated_tau_s"]
        );
        // ADEV at 0.128 s from 600 s of data has about 0.3 % relative uncertainty; 10 % is far outside it.
        assert!(
            (0.9..1.1).contains(&white),
            "{ch}: white noise changed by rotation: ratio {white}"
        );
    }
    // The gyros' 15 s Gauss-Markov bias turns at 30 deg/s (12 s a turn) and averages out.
    for ch in ["gx", "gy"] {
        let r = num(&m["channels"][ch]["correlated_ratio"], "correlated ratio");
        assert!(r < 0.5, "{ch}: the correlated error did not drop: ratio {r}");
    }
    // The same comparison offline, from the recording (whose f64 → SI → f64 round trip moves the last bits).
    let off = json_stdout(&ratectl(&["modulation", rec.to_str().unwrap(), "--json"]));
    assert_close_arrays(
        &off["channels"]["gx"]["ratio"],
        &m["channels"]["gx"]["ratio"],
        "offline against the run",
    );
}

/// The textbook overlapping Allan deviation at averaging factor m, from block averages of the rate data.
fn oadev_reference(y: &[f64], m: usize) -> f64 {
    let avg: Vec<f64> = (0..=y.len() - m)
        .map(|i| y[i..i + m].iter().sum::<f64>() / m as f64)
        .collect();
    let d: Vec<f64> = (0..avg.len() - m).map(|i| avg[i + m] - avg[i]).collect();
    (d.iter().map(|x| x * x).sum::<f64>() / (2.0 * d.len() as f64)).sqrt()
}

/// Uniform pseudo-random numbers in [-0.5, 0.5) (xorshift64).
fn uniform(mut state: u64) -> impl FnMut() -> f64 {
    move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    }
}

fn write_csv(path: &Path, rows: impl Iterator<Item = (f64, [f64; 6])>) {
    let mut s = String::from("t_s,step,gx_dps,gy_dps,gz_dps,ax_g,ay_g,az_g\n");
    for (t, v) in rows {
        s.push_str(&format!(
            "{t:.6},0,{},{},{},{},{},{}\n",
            v[0], v[1], v[2], v[3], v[4], v[5]
        ));
    }
    std::fs::write(path, s).unwrap();
}

#[test]
fn allan_reads_csv_and_equals_the_textbook_definition() {
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("white.csv");
    // A deterministic pseudo-random series, offset like an accelerometer at 1 g.
    let mut next = uniform(0x9E37_79B9_7F4A_7C15);
    let n = 20_000;
    let data: Vec<[f64; 6]> = (0..n)
        .map(|_| {
            [
                next(),
                next(),
                next(),
                next() * 1e-3,
                next() * 1e-3,
                1.0 + next() * 1e-3,
            ]
        })
        .collect();
    write_csv(&csv, data.iter().enumerate().map(|(i, v)| (i as f64 / 100.0, *v)));
    let a = json_stdout(&ratectl(&[
        "allan",
        "--csv",
        csv.to_str().unwrap(),
        "--rate-hz",
        "100",
        "--channels",
        "gx,az",
        "--taus",
        "0.01,0.1,1,10",
        "--json",
    ]));
    assert_eq!(a["samples"], n);
    for (ch, col) in [("gx", 0usize), ("az", 5)] {
        let y: Vec<f64> = data.iter().map(|v| v[col]).collect();
        let c = &a["channels"][ch];
        for (i, m) in [1usize, 10, 100, 1000].iter().enumerate() {
            assert_eq!(num(&c["tau_s"][i], "tau"), *m as f64 / 100.0);
            let want = oadev_reference(&y, *m);
            let got = num(&c["adev"][i], "adev");
            assert!(((got - want) / want).abs() < 1e-9, "{ch} m={m}: {got} vs {want}");
            assert!(num(&c["adev_lo"][i], "lo") < got && got < num(&c["adev_hi"][i], "hi"));
        }
    }
    assert!(a["channels"].get("gy").is_none());

    // The plot: one panel per channel, with its band and the fitted model.
    let svg = dir.path().join("adev.svg");
    json_stdout(&ratectl(&[
        "allan",
        "--csv",
        csv.to_str().unwrap(),
        "--rate-hz",
        "100",
        "--json",
        "--plot",
        svg.to_str().unwrap(),
    ]));
    let svg = std::fs::read_to_string(svg).unwrap();
    for label in [
        "gx Allan deviation",
        "az Allan deviation",
        "overlapping ADEV (1σ band)",
        "fitted model",
    ] {
        assert!(svg.contains(label), "the ADEV plot lacks '{label}'");
    }

    // The statistical tests on the same data: uniform white noise is white and stationary but not normal.
    let png = dir.path().join("psd.png");
    let st = json_stdout(&ratectl(&[
        "stats",
        "--csv",
        csv.to_str().unwrap(),
        "--rate-hz",
        "100",
        "--json",
        "--plot",
        png.to_str().unwrap(),
    ]));
    for ch in CHANNELS {
        let c = &st["channels"][ch];
        assert_eq!(
            c["normality"]["normal_at_5pct"], false,
            "{ch}: uniform data passed as normal"
        );
        assert_eq!(c["adf"]["stationary_at_5pct"], true, "{ch}");
        assert_eq!(c["ljung_box"]["white_at_5pct"], true, "{ch}");
        assert_eq!(c["psd_slope"]["noise_type"], "white", "{ch}");
    }
    // Velocity error of white accelerometer noise spreads as N√t over the segments (within sampling error
    // of a 10-segment standard deviation, about 25 %).
    let g = &st["strapdown"];
    for k in 0..3 {
        let (m, e) = (
            num(&g["velocity_std_mps"][k], "v"),
            num(&g["expected_velocity_std_mps"][k], "expected v"),
        );
        assert!((m / e - 1.0).abs() < 0.6, "axis {k}: velocity spread {m} vs {e}");
    }
    let bytes = std::fs::read(&png).unwrap();
    assert!(
        bytes.starts_with(b"\x89PNG\r\n\x1a\n") && bytes.len() > 10_000,
        "psd.png is not a drawn PNG"
    );
}

#[test]
fn noise_analyses_refuse_bad_input_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    let ok_rows = |n: usize| {
        let mut r = uniform(7);
        (0..n).map(move |i| (i as f64 / 100.0, [r(), r(), r(), r(), r(), 1.0 + r()]))
    };

    let nan = p("nan.csv");
    std::fs::write(
        &nan,
        "t_s,step,gx_dps,gy_dps,gz_dps,ax_g,ay_g,az_g\n0,0,1,2,3,4,5,6\n0.01,0,1,inf,3,4,5,6\n",
    )
    .unwrap();
    fails_with(
        &["allan", "--csv", &nan, "--rate-hz", "100"],
        &["nan.csv:3", "gy_dps", "inf"],
    );

    let back = p("back.csv");
    write_csv(Path::new(&back), ok_rows(5).chain([(0.02, [0.0; 6])]));
    fails_with(
        &["allan", "--csv", &back, "--rate-hz", "100"],
        &["back.csv:7", "not increasing"],
    );

    let short = p("short.csv");
    write_csv(Path::new(&short), ok_rows(1000));
    fails_with(
        &["allan", "--csv", &short, "--rate-hz", "100", "--taus", "100"],
        &["tau 100"],
    );
    fails_with(
        &["allan", "--csv", &short, "--rate-hz", "100", "--channels", "gx,mz"],
        &["'mz'"],
    );
    fails_with(
        &["allan", "--csv", &short, "--rate-hz", "100", "--taus", "1,fast"],
        &["fast"],
    );
    fails_with(
        &["allan", "--csv", &short, "--rate-hz", "100", "--taus", "0.001"],
        &["shorter than one sample"],
    );
    fails_with(&["allan", "--csv", &short], &["--rate-hz"]);
    fails_with(
        &["stats", "--csv", &short, "--rate-hz", "100", "--segments", "1"],
        &["segment"],
    );
    fails_with(
        &["kalman", "--csv", &short, "--rate-hz", "100", "--calibration", &short],
        &["needs a procedure's dwell"],
    );
    fails_with(&["allan", &p("missing.mcap")], &["missing.mcap"]);
}
