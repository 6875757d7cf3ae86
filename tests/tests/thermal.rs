//! Thermal calibration on the simulator: a soak procedure over five set points with the simulated chamber
//! (Modbus TCP) driving the IMU's temperature. The temperature coefficients of the simulated biases and scale
//! factors are recovered within their σ, and the spread across temperature after the thermal model is what
//! measurement noise leaves, down from what the coefficients predict for one room-temperature calibration.
//! A chamber alarm and a lost chamber link each stop the run with the table at rest; set points beyond the
//! chamber's limits are refused before anything starts.

use ratectl_tests::{assert_left_at_rest, fails_with, json_stdout, ratectl, Running, Sim};

const SOAK: &str = r#"
name = "soak-test"
[thermal]
mode = "soak"
set_points_c = [-40.0, -10.0, 25.0, 55.0, 85.0]
ramp_c_per_min = 10.0
stable_c_per_min = 0.1
stable_window_s = 30
"#;

/// The default thermal coefficients (`[thermal]` empty), so the truth is the simulator's own.
const PROFILE: &str = "[thermal]\n";

/// Fast chamber and IMU time constants: a set point is stable in minutes of simulated time.
const FAST: [&str; 4] = ["--sim-chamber-tau-air-s", "30", "--sim-chamber-tau-imu-s", "60"];

fn files(dir: &std::path::Path, procedure: &str) -> (String, String) {
    let p = dir.join("soak.toml");
    std::fs::write(&p, procedure).unwrap();
    let prof = dir.join("imu.toml");
    std::fs::write(&prof, PROFILE).unwrap();
    (p.to_str().unwrap().to_string(), prof.to_str().unwrap().to_string())
}

/// `ratectl run PROCEDURE --sim` at time scale 50 with the fast chamber, recording to `rec`: its JSON.
fn run_sim(procedure: &str, profile: &str, rec: &std::path::Path, extra: &[&str]) -> serde_json::Value {
    let mut args = vec![
        "run",
        procedure,
        "--sim",
        "--time-scale",
        "50",
        "--sim-profile",
        profile,
        "--record",
        rec.to_str().unwrap(),
        "--no-progress",
        "--json",
    ];
    args.extend(FAST);
    args.extend(extra);
    json_stdout(&ratectl(&args))
}

/// The mean IMU temperature of each block of a thermal run's JSON.
fn block_temps(t: &serde_json::Value) -> Vec<f64> {
    t["blocks"]
        .as_array()
        .unwrap()
        .iter()
        .map(|b| b["temp_c"].as_f64().unwrap())
        .collect()
}

#[test]
fn a_soak_run_recovers_the_temperature_coefficients_within_sigma() {
    let dir = tempfile::tempdir().unwrap();
    let (procedure, profile) = files(dir.path(), SOAK);
    let rec = dir.path().join("soak.mcap");
    let doc = run_sim(&procedure, &profile, &rec, &["--seed", "5"]);
    let t = &doc["thermal"];
    let temps = block_temps(t);
    eprintln!("block temperatures: {temps:?}");
    assert_eq!(temps.len(), 5);
    for (got, want) in temps.iter().zip([-40.0, -10.0, 25.0, 55.0, 85.0]) {
        // The IMU is at the set point once stable (no self-heating in the simulator by default).
        assert!((got - want).abs() < 1.5, "block at {got} °C for set point {want} °C");
    }

    let mut reached = 0;
    let mut worst = 0.0f64;
    for c in t["truth_comparison"].as_array().unwrap() {
        let name = c["name"].as_str().unwrap();
        let likeliest = c["most_probable_order"].as_u64().unwrap();
        let true_order = c["true_order"].as_u64().unwrap();
        // The polynomial (the average over the orders) against the truth at every temperature of the run,
        // in its own σ there. One bound for every parameter, whichever order the data favoured: a term they
        // could not tell from zero is in σ, not a bias beside it.
        for z in c["z_at_temperatures"].as_array().unwrap() {
            let z = z.as_f64().unwrap();
            worst = worst.max(z.abs());
            assert!(
                z.abs() < 4.5,
                "{name}: the thermal model (likeliest order {likeliest}, truth's {true_order}) is {z:.2}σ off the truth"
            );
        }
        // The coefficients themselves, every one of them (the truth's are 0 above its order).
        for (k, z) in c["z"].as_array().unwrap().iter().enumerate() {
            let z = z.as_f64().unwrap();
            assert!(z.abs() < 4.5, "{name}: c{k} is {z:.2}σ off the truth {}", c["truth"][k]);
        }
        reached += usize::from(likeliest >= true_order);
    }
    eprintln!("{reached} parameters' likeliest order reaches the truth's; largest |z| at a temperature {worst:.2}");
    // BIC favours a term only where the data show it: the weak cubic and quadratic terms of the default
    // coefficients may be given little weight, but the constant parameters and most others reach their
    // true order.
    assert!(
        reached >= 12,
        "only {reached} parameters' likeliest order reached the truth's"
    );
    // The strong linear terms are always seen: every bias is likeliest with at least a slope, and the data
    // tell that apart from a constant.
    let thermal_file: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(t["thermal_calibration_file"].as_str().unwrap()).unwrap())
            .unwrap();
    for c in t["truth_comparison"].as_array().unwrap() {
        if c["name"].as_str().unwrap().contains(".bias_") {
            assert!(c["most_probable_order"].as_u64().unwrap() >= 1, "{}", c);
            let p = thermal_file["parameters"]
                .as_array()
                .unwrap()
                .iter()
                .find(|p| p["name"] == c["name"])
                .unwrap();
            let w0 = p["order_choice"]["weights"][0].as_f64().unwrap();
            assert!(w0 < 1e-3, "{}: a constant still weighs {w0}", c["name"]);
        }
    }

    // Before and after: one room-temperature calibration leaves the spread the coefficients predict; the
    // thermal model leaves no more than the noise floor.
    let groups = t["residuals"]["groups"].as_array().unwrap();
    for g in ["accelerometer.bias_mg", "gyroscope.bias_dps"] {
        let row = groups.iter().find(|r| r["group"] == g).unwrap();
        let before = row["rms_before"].as_f64().unwrap();
        let after = row["rms_after"].as_f64().unwrap();
        let predicted = t["predicted_before"][g].as_f64().unwrap();
        let floor = t["noise_floor"][g].as_f64().unwrap();
        eprintln!("{g}: before {before:.5} (predicted {predicted:.5}), after {after:.5}, noise floor {floor:.5}");
        assert!(
            (before - predicted).abs() < 0.2 * predicted + 3.0 * floor,
            "{g}: before {before} vs predicted {predicted}"
        );
        assert!(after < 1.5 * floor, "{g}: after {after} above the noise floor {floor}");
        assert!(before / after > 5.0, "{g}: reduced only {:.1}×", before / after);
    }
    let file = t["thermal_calibration_file"].as_str().unwrap();
    let th: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(file).unwrap()).unwrap();
    assert_eq!(th["parameters"].as_array().unwrap().len(), 27);

    // Verification applies the thermal model at each step's temperature: the gyro residual falls to the white
    // noise (0.0015 °/s/√Hz at 1 kHz is 170 °/h per sample), where the 25 °C calibration alone leaves the
    // bias's drift over temperature on top.
    let room = t["blocks"]
        .as_array()
        .unwrap()
        .iter()
        .find(|b| b["block"] == 3)
        .unwrap();
    let room_file = dir.path().join("room.json");
    std::fs::write(&room_file, room["calibration"].to_string()).unwrap();
    let rms = |cal: &str| -> f64 {
        let v = json_stdout(&ratectl(&[
            "verify",
            rec.to_str().unwrap(),
            "--calibration",
            cal,
            "--json",
        ]));
        let r = &v["gyroscope"]["after"]["rms_dph"];
        (0..3).map(|k| r[k].as_f64().unwrap().powi(2)).sum::<f64>().sqrt() / 3f64.sqrt()
    };
    let (thermal, single) = (rms(file), rms(room_file.to_str().unwrap()));
    eprintln!("gyro RMS after: thermal model {thermal:.1} °/h, the 25 °C calibration {single:.1} °/h");
    assert!(thermal < 200.0, "{thermal}");
    assert!(thermal < 0.5 * single, "{thermal} vs {single}");

    // `apply` compensates every sample at its own temperature; the copy verifies as compensated data.
    let comp = dir.path().join("comp.mcap");
    let out = ratectl(&[
        "apply",
        rec.to_str().unwrap(),
        "--calibration",
        file,
        "-o",
        comp.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let identity = dir.path().join("identity.json");
    std::fs::write(&identity, serde_json::json!({"accelerometer": {"bias_mg": [0.0, 0.0, 0.0], "scale_factor_ppm": [0.0, 0.0, 0.0], "misalignment_mrad": {"xy": 0.0, "xz": 0.0, "yx": 0.0, "yz": 0.0, "zx": 0.0, "zy": 0.0}}, "gyroscope": {"bias_dps": [0.0, 0.0, 0.0], "scale_factor_ppm": [0.0, 0.0, 0.0], "misalignment_mrad": {"xy": 0.0, "xz": 0.0, "yx": 0.0, "yz": 0.0, "zx": 0.0, "zy": 0.0}, "g_sensitivity_dps_per_g": [0.0, 0.0, 0.0]}}).to_string()).unwrap();
    let v = json_stdout(&ratectl(&[
        "verify",
        comp.to_str().unwrap(),
        "--calibration",
        identity.to_str().unwrap(),
        "--json",
    ]));
    let before = &v["gyroscope"]["before"]["rms_dph"];
    let applied = (0..3).map(|k| before[k].as_f64().unwrap().powi(2)).sum::<f64>().sqrt() / 3f64.sqrt();
    assert!(
        (applied - thermal).abs() < 0.01 * thermal,
        "applied copy {applied} vs verify {thermal}"
    );
}

/// A short soak at ambient, then the six-position steps: the fault strikes while they run.
const AMBIENT: &str = r#"
[thermal]
mode = "soak"
set_points_c = [25.0, 30.0]
stable_c_per_min = 0.1
stable_window_s = 10
"#;

/// Runs the ambient soak against a `sim-table` process whose chamber gets `fault`; checks through the
/// simulator's own ACL on TCP that the table is at rest with its interlocks open once ratectl has stopped.
fn stopped_by(fault: &str, needle: &str) {
    let dir = tempfile::tempdir().unwrap();
    let (procedure, profile) = files(dir.path(), AMBIENT);
    let sim = Sim::start(&[
        "--time-scale",
        "20",
        "--acl-tcp",
        "127.0.0.1:0",
        "--profile",
        &profile,
        "--chamber",
        "127.0.0.1:0",
        "--chamber-tau-air-s",
        "30",
        "--chamber-tau-imu-s",
        "60",
        "--chamber-fault",
        fault,
    ]);
    let chamber = sim.chamber.clone().expect("the simulator serves a chamber");
    let rec = dir.path().join("r.mcap");
    let links = sim.pty_links();
    let mut args = vec![
        "run",
        &procedure,
        "--record",
        rec.to_str().unwrap(),
        "--chamber",
        &chamber,
    ];
    args.extend(links.iter().map(String::as_str));
    let run = Running::spawn(&args);
    let (status, stderr) = run.finish();
    assert!(!status.success(), "the run went on after {fault}");
    assert!(stderr.contains(needle), "stderr lacks {needle:?}:\n{stderr}");
    assert_left_at_rest(sim.acl_tcp.as_ref().unwrap());
    let r = ratectl_tests::read_recording(&rec).expect("the recording is closed and readable");
    let aborted = r
        .events
        .iter()
        .find(|(_, e)| e.event == "aborted")
        .expect("an aborted event");
    assert!(
        aborted.1.message.as_deref().unwrap_or("").contains(needle),
        "{:?}",
        aborted.1
    );
    // The fault struck while the steps ran, after the first soak.
    assert!(
        r.events.iter().any(|(_, e)| e.event == "soak_end"),
        "the first soak never ended"
    );
}

#[test]
fn a_chamber_alarm_stops_the_run_with_the_table_at_rest() {
    stopped_by("alarm:at_s=45,code=0x4", "temperature chamber alarm 0x0004");
}

#[test]
fn a_lost_chamber_link_stops_the_run_with_the_table_at_rest() {
    stopped_by("link-down:at_s=45", "the temperature chamber is lost");
}

#[test]
fn set_points_beyond_the_chamber_limits_are_refused_before_anything_starts() {
    let dir = tempfile::tempdir().unwrap();
    let (procedure, _) = files(
        dir.path(),
        "[thermal]\nmode = \"soak\"\nset_points_c = [-20.0, 25.0, 100.0]\n",
    );
    let cfg = dir.path().join("station.toml");
    let rec = dir.path().join("never.mcap");
    let refused = |config: &str, needles: &[&str]| {
        std::fs::write(&cfg, config).unwrap();
        let args = [
            "--config",
            cfg.to_str().unwrap(),
            "run",
            &procedure,
            "--sim",
            "--record",
            rec.to_str().unwrap(),
        ];
        fails_with(&args, needles);
        assert!(!rec.exists(), "nothing should have started");
    };
    refused(
        "[chamber.limits]\nmin_c = -40.0\nmax_c = 85.0\nmax_ramp_c_per_min = 5.0\n",
        &["violates the chamber limits", "100 °C", "-40", "85"],
    );
    // A register map that cannot carry the limits is refused when the configuration is read.
    refused(
        "[chamber.register_map]\nset_point = { address = 300, kind = \"holding\", scale = 0.001 }\n",
        &["[chamber]", "register_map.set_point", "16-bit"],
    );
    // And the script itself is validated like any other.
    let (bad, _) = files(dir.path(), "[thermal]\nmode = \"soak\"\nset_points_c = [25.0]\n");
    fails_with(&["procedure", "show", &bad], &["set_points_c", "at least 2"]);
    let (bad, _) = files(dir.path(), "[thermal]\nmode = \"ramp\"\nfrom_c = 0.0\nto_c = 50.0\n");
    fails_with(&["procedure", "show", &bad], &["needs from_c, to_c and cycles"]);
    let (bad, _) = files(
        dir.path(),
        "[thermal]\nmode = \"soak\"\nset_points_c = [0.0, 50.0]\nsoak_s = 3\n",
    );
    fails_with(&["procedure", "show", &bad], &["soak_s"]);
}

/// The ramp: a soak at the start, then the six-position procedure cycled while the chamber ramps; each cycle
/// is a temperature block, and the thermal model removes the drift of the biases across them.
#[test]
fn a_ramp_run_spans_the_ramp_and_its_model_removes_the_bias_drift() {
    let dir = tempfile::tempdir().unwrap();
    let ramp = "[thermal]\nmode = \"ramp\"\nfrom_c = 0.0\nto_c = 40.0\nramp_c_per_min = 5.0\ncycles = 9\n\
                stable_window_s = 30\n";
    let (procedure, profile) = files(dir.path(), ramp);
    let rec = dir.path().join("ramp.mcap");
    let doc = run_sim(&procedure, &profile, &rec, &[]);
    let t = &doc["thermal"];
    let temps = block_temps(t);
    eprintln!("cycle temperatures: {temps:?}");
    assert_eq!(temps.len(), 9);
    assert!(temps.windows(2).all(|w| w[1] >= w[0] - 0.2), "{temps:?}");
    assert!(temps[8] - temps[0] > 25.0, "the cycles span only {temps:?}");
    let groups = t["residuals"]["groups"].as_array().unwrap();
    let row = groups.iter().find(|r| r["group"] == "gyroscope.bias_dps").unwrap();
    let (before, after) = (row["rms_before"].as_f64().unwrap(), row["rms_after"].as_f64().unwrap());
    assert!(before / after > 5.0, "gyro bias spread {before} → {after}");
    // Too few cycles for the ramp is refused before anything starts, with the count that would do.
    let (short, _) = files(dir.path(), &ramp.replace("cycles = 9", "cycles = 3"));
    fails_with(&["run", &short, "--dry-run"], &["use cycles = "]);
}
