//! The spine end to end: `sim-table` as its own process, `ratectl run thesis` talking to it over two
//! pseudo-terminals, the MCAP read back by our reader, by the official Python readers, and by
//! `ratectl fit` / `ratectl verify` offline.

use ratectl_tests::{
    assert_same_numbers, flatten, flatten_params, group_rms_vs_thesis, json_stdout, ratectl, read_mcap_py, with_links,
    Sim, MAGNITUDE,
};

#[test]
fn thesis_over_ptys_recovers_the_truth_within_the_thesis_errors_and_records_it() {
    let dir = tempfile::tempdir().unwrap();
    let sim = Sim::start(&["--seed", "11", "--time-scale", "100"]);
    let rec = dir.path().join("thesis.mcap");
    let links = sim.pty_links();
    let out = ratectl(&with_links(
        &["run", "thesis", "--record", rec.to_str().unwrap(), "--json"],
        &links,
    ));
    let doc = json_stdout(&out);

    // Against the simulator's truth, group by group.
    let est = flatten_params(&doc["calibration"]);
    let truth = flatten(&sim.truth);
    assert_eq!(
        est.iter().map(|e| &e.0).collect::<Vec<_>>(),
        truth.iter().map(|e| &e.0).collect::<Vec<_>>()
    );
    // Every parameter has its σ, in the same shape. This simulator runs as its own process, so the run is
    // given no noise model: it estimates one from its own dwells and step means, fits GLS under it and says
    // so, with each channel's estimate; each error is within a few σ.
    let sigma = flatten(&doc["calibration"]["sigma"]);
    assert_eq!(
        sigma.iter().map(|e| &e.0).collect::<Vec<_>>(),
        truth.iter().map(|e| &e.0).collect::<Vec<_>>()
    );
    assert_eq!(doc["fit"]["estimator"], "gls");
    assert_eq!(doc["fit"]["sigma_source"]["kind"], "run");
    let detail = doc["fit"]["sigma_source"]["detail"].as_str().unwrap_or_default();
    assert!(detail.starts_with("estimated from this run"), "{detail}");
    let channels = doc["fit"]["sigma_source"]["run_noise"]
        .as_array()
        .expect("the run's noise estimate");
    let names: Vec<&str> = channels.iter().filter_map(|c| c["channel"].as_str()).collect();
    assert_eq!(names, ["gx", "gy", "gz", "ax", "ay", "az"]);
    for c in channels {
        let w = c["noise"]["white_density"].as_f64().unwrap_or(0.0);
        assert!(w > 0.0 && c["white_density_sigma"].as_f64().unwrap_or(0.0) > 0.0, "{c}");
    }
    for ((name, e), ((_, t), (_, s))) in est.iter().zip(truth.iter().zip(&sigma)) {
        assert!(*s > 0.0 && (e - t).abs() < 5.0 * s, "{name}: {e} vs truth {t}, σ {s}");
    }
    // One run, so a loose bound: a fit broken by stale or misaligned data is off by orders of magnitude.
    // The statistical comparison with the thesis is `noise_figures.rs`.
    for (g, ours, theirs) in group_rms_vs_thesis(&[(est.clone(), truth.clone())]) {
        eprintln!("{g:<36} RMS error: ours {ours:>10.5}, thesis {theirs:>10.5}");
        assert!(
            ours <= MAGNITUDE * theirs,
            "{g}: RMS error {ours} is more than {MAGNITUDE}× the thesis's {theirs}"
        );
    }

    // The verification improves every axis.
    let v = &doc["verification"];
    for (sensor, key) in [("gyroscope", "rms_dph"), ("accelerometer", "rms_mg")] {
        for k in 0..3 {
            let before = v[sensor]["before"][key][k].as_f64().unwrap();
            let after = v[sensor]["after"][key][k].as_f64().unwrap();
            assert!(after < before / 10.0, "{sensor} axis {k}: RMS {before} → {after}");
        }
    }

    // Our reader: the whole stream, the events, the table states, the attachments.
    let r = ratectl_tests::read_recording(&rec).unwrap();
    assert!(r.imu.len() >= 87 * 3500, "{} IMU samples", r.imu.len());
    assert!(
        r.imu.windows(2).all(|w| w[1].counter == w[0].counter + 1),
        "the recorded stream has gaps"
    );
    // Every step's dwell, and one more for each step the fit flagged and the run measured again.
    let ends = r.events.iter().filter(|(_, e)| e.event == "dwell_end").count();
    let again = doc["remeasured"].as_array().map_or(0, Vec::len);
    assert_eq!(ends, 87 + again, "remeasured: {}", doc["remeasured"]);
    assert!(r.events.iter().any(|(_, e)| e.event == "run_end"));
    assert!(r.table_states.len() > 87);
    assert_eq!(r.attachments["calibration.json"], doc["calibration"]);

    // Offline fit of the recording gives the same calibration as the run did.
    // (The recording holds SI units, so the values come back through a deg→rad→deg round trip.)
    let fit = json_stdout(&ratectl(&["fit", rec.to_str().unwrap(), "--json"]));
    assert_same_numbers(&fit["calibration"], &doc["calibration"]);
    let cal_path = dir.path().join("cal.json");
    std::fs::write(&cal_path, serde_json::to_string(&doc["calibration"]).unwrap()).unwrap();
    let ver = json_stdout(&ratectl(&[
        "verify",
        rec.to_str().unwrap(),
        "--calibration",
        cal_path.to_str().unwrap(),
        "--json",
        "--plot",
        dir.path().join("residuals.svg").to_str().unwrap(),
    ]));
    assert_same_numbers(&ver, &doc["verification"]);
    // The residual plot (thesis Figures 48–53): a panel per sensor axis, raw and compensated.
    let svg = std::fs::read_to_string(dir.path().join("residuals.svg")).unwrap();
    for label in [
        "gyro x: residual per step",
        "accel z: residual per step",
        "compensated − reference",
    ] {
        assert!(svg.contains(label), "the residual plot lacks '{label}'");
    }

    // The same data as CSV, the format for data recorded by other systems, give the same calibration.
    let mut dwell_of = std::collections::HashMap::new();
    let mut start = 0;
    for (_, e) in &r.events {
        match e.event.as_str() {
            "dwell_start" => start = e.sample,
            "dwell_end" => (start..=e.sample).for_each(|c| {
                dwell_of.insert(c, e.step);
            }),
            _ => {}
        }
    }
    let mut csv = String::from("t_s,step,gx_dps,gy_dps,gz_dps,ax_g,ay_g,az_g\n");
    for s in &r.imu {
        let (g, a) = (s.gyro_dps, s.accel_g);
        let step = dwell_of.get(&s.counter).copied().unwrap_or(0);
        csv += &format!(
            "{},{step},{},{},{},{},{},{}\n",
            s.counter as f64 / 1000.0,
            g[0],
            g[1],
            g[2],
            a[0],
            a[1],
            a[2]
        );
    }
    let csv_path = dir.path().join("thesis.csv");
    std::fs::write(&csv_path, csv).unwrap();
    let from_csv = json_stdout(&ratectl(&[
        "fit",
        "--procedure",
        "thesis",
        "--csv",
        csv_path.to_str().unwrap(),
        "--json",
    ]));
    assert_same_numbers(&from_csv["calibration"], &doc["calibration"]);

    // The official Python readers decode every /imu message as sensor_msgs/msg/Imu.
    let pyv = read_mcap_py(&rec);
    assert_eq!(pyv["imu_count"].as_u64().unwrap() as usize, r.imu.len());
    assert_eq!(pyv["gaps"], 0);
    assert_eq!(pyv["frame_ids"], serde_json::json!(["imu"]));
    assert_eq!(
        pyv["json_counts"]["/procedure/events"].as_u64().unwrap() as usize,
        r.events.len()
    );
    assert_eq!(
        pyv["json_counts"]["/table/state"].as_u64().unwrap() as usize,
        r.table_states.len()
    );
    assert_eq!(
        pyv["attachments"],
        serde_json::json!(["calibration.json", "fit.json", "run_report.json", "verification.json"])
    );
    let last = r.imu.last().unwrap();
    let w = &pyv["last"]["angular_velocity"];
    let a = &pyv["last"]["linear_acceleration"];
    for k in 0..3 {
        assert!((w[k].as_f64().unwrap() - last.gyro_dps[k].to_radians()).abs() < 1e-12);
        assert!((a[k].as_f64().unwrap() - last.accel_g[k] * 9.80665).abs() < 1e-12);
    }
    assert_eq!(pyv["last"]["stamp_ns"].as_u64().unwrap(), last.counter * 1_000_000);
}

/// The same procedure over TCP: the ACUTROL3000's framing on `acl+tcp://` and the bridge on
/// `spibridge+tcp://`, with the recording written; the fit recovers the truth as over the ptys. The seed is
/// the pty test's, so that the two differ in the transport alone. (Other seeds can miss a gyro bias by 6–8 σ
/// on either transport: with no noise model the fit is OLS with σ from the residuals, which the
/// Gauss-Markov bias makes too small. Issue 23 is that.)
#[test]
fn thesis_over_tcp_recovers_the_truth() {
    let dir = tempfile::tempdir().unwrap();
    let sim = Sim::start(&[
        "--no-pty",
        "--seed",
        "11",
        "--time-scale",
        "100",
        "--acl-tcp",
        "127.0.0.1:0",
        "--imu-tcp",
        "127.0.0.1:0",
    ]);
    let rec = dir.path().join("thesis.mcap");
    let links = sim.tcp_links();
    let out = ratectl(&with_links(
        &["run", "thesis", "--record", rec.to_str().unwrap(), "--json"],
        &links,
    ));
    ratectl_tests::assert_recovers_truth(&json_stdout(&out), &sim.truth);
    assert!(rec.metadata().unwrap().len() > 0);
}
