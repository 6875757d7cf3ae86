//! The spine end to end: `sim-table` as its own process, `ratectl run thesis` talking to it over two
//! pseudo-terminals, the MCAP read back by our reader, by the official Python readers, and by
//! `ratectl fit` / `ratectl verify` offline.

use ratectl_tests::{flatten, group, json_stdout, ratectl, Sim};
use std::process::Command;

/// Thesis Tables 8 and 9: (real, estimated) per parameter group. The thesis's own error is their difference.
const THESIS: [(&str, &[(f64, f64)]); 7] = [
    ("gyroscope.bias_dps", &[(1.1464, 1.1457), (1.1241, 1.1210), (1.6820, 1.6756)]),
    ("gyroscope.g_sensitivity_dps_per_g", &[(0.05, 0.0522), (0.05, 0.0488), (0.05, 0.0526)]),
    ("gyroscope.scale_factor_ppm", &[(10817.0, 10802.0), (9124.0, 9079.0), (15529.0, 15584.0)]),
    (
        "gyroscope.misalignment_mrad",
        &[(7.5879, 7.5812), (5.6617, 5.6634), (7.5009, 7.5156), (3.3769, 3.3749), (6.3705, 6.3827), (3.8084, 3.7935)],
    ),
    ("accelerometer.bias_mg", &[(349.66, 349.6557), (346.36, 346.2070), (250.18, 249.9346)]),
    ("accelerometer.scale_factor_ppm", &[(3916.0, 4003.0), (3284.0, 3106.0), (4733.0, 4964.0)]),
    (
        "accelerometer.misalignment_mrad",
        &[(3.9824, 3.8995), (0.6601, 0.5115), (1.6875, 1.4454), (0.8487, 0.9496), (2.5776, 2.5641), (2.7814, 2.7139)],
    ),
];

fn rms(v: impl Iterator<Item = f64>) -> f64 {
    let (n, s) = v.fold((0.0, 0.0), |(n, s), x| (n + 1.0, s + x * x));
    (s / n).sqrt()
}

#[test]
fn thesis_over_ptys_recovers_the_truth_within_the_thesis_errors_and_records_it() {
    let dir = tempfile::tempdir().unwrap();
    let sim = Sim::start(&["--seed", "11", "--time-scale", "100"]);
    let rec = dir.path().join("thesis.mcap");
    let table = format!("acl+serial://{}", sim.acl_pty.as_ref().unwrap());
    let imu = format!("spibridge+serial://{}", sim.imu_pty.as_ref().unwrap());
    let out = ratectl(&["run", "thesis", "--table", &table, "--imu", &imu, "--record", rec.to_str().unwrap(), "--json"]);
    let doc = json_stdout(&out);

    // Against the simulator's truth, group by group.
    let est = flatten(&doc["calibration"]);
    let truth = flatten(&sim.truth);
    assert_eq!(est.iter().map(|e| &e.0).collect::<Vec<_>>(), truth.iter().map(|e| &e.0).collect::<Vec<_>>());
    // The thesis's errors are one run's draw from the same noise, over three or six parameters a group, so
    // "within the thesis's error magnitudes" is taken as: our RMS error over the group is at most twice the
    // thesis's RMS error over the same group.
    for (g, pairs) in THESIS {
        let theirs = rms(pairs.iter().map(|(r, e)| r - e));
        let ours = rms(est.iter().zip(&truth).filter(|((n, _), _)| group(n) == g).map(|((_, e), (_, t))| e - t));
        eprintln!("{g:<36} RMS error: ours {ours:>10.5}, thesis {theirs:>10.5}");
        assert!(ours <= 2.0 * theirs, "{g}: RMS error {ours} is more than twice the thesis's {theirs}");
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
    let r = ratectl_recordings::read(&rec).unwrap();
    assert!(r.imu.len() >= 87 * 3500, "{} IMU samples", r.imu.len());
    assert!(r.imu.windows(2).all(|w| w[1].counter == w[0].counter + 1), "the recorded stream has gaps");
    let ends = r.events.iter().filter(|(_, e)| e.event == "dwell_end").count();
    assert_eq!(ends, 87);
    assert!(r.events.iter().any(|(_, e)| e.event == "run_end"));
    assert!(r.table_states.len() > 87);
    assert_eq!(r.attachments["calibration.json"], doc["calibration"]);

    // Offline fit of the recording gives the same calibration as the run did.
    let fit = json_stdout(&ratectl(&["fit", rec.to_str().unwrap(), "--json"]));
    assert_eq!(fit["calibration"], doc["calibration"]);
    let cal_path = dir.path().join("cal.json");
    std::fs::write(&cal_path, serde_json::to_string(&doc["calibration"]).unwrap()).unwrap();
    let ver = json_stdout(&ratectl(&["verify", rec.to_str().unwrap(), "--calibration", cal_path.to_str().unwrap(), "--json"]));
    assert_eq!(ver, doc["verification"]);

    // The official Python readers decode every /imu message.
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../recordings/tests/read_back.py");
    let py = Command::new("python3").arg(script).arg(&rec).output().expect("python3");
    assert!(py.status.success(), "python mcap readers failed:\n{}", String::from_utf8_lossy(&py.stderr));
    let pyv: serde_json::Value = serde_json::from_slice(&py.stdout).unwrap();
    eprintln!("python read-back: {pyv}");
    assert_eq!(pyv["imu_count"].as_u64().unwrap() as usize, r.imu.len());
}
