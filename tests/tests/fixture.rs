//! Production runs on the simulator: a fixture of several units on mixed mounts and mixed links (pseudo-
//! terminals and TCP), each with its own error parameters, calibrated by one run of the procedure. Every
//! unit's fit recovers its own truth as a single-unit run does, with no lost samples; a unit whose link fails
//! mid-run is given up while the others complete; a unit built to violate one acceptance limit fails on
//! exactly that limit while the others pass; results land in the database and on certificates.

use ratectl_tests::{assert_recovers_truth, fails_with, json_stdout, ratectl, Sim};
use std::path::Path;
use std::sync::Mutex;

/// One fixture run at a time: each streams tens of thousands of samples a second through eight links, and two
/// at once on two cores starve a link past its stall timeout.
static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner())
}

/// The 8-unit thesis run's speed: 8 × 1 kHz × 10 = 80 000 samples/s through eight links.
const TIME_SCALE: &str = "10";

fn run_units(procedure: &str, n: &str, dir: &Path, name: &str, extra: &[&str]) -> std::process::Output {
    let rec = dir.join(format!("{name}.mcap"));
    let mut args = vec![
        "run",
        procedure,
        "--sim",
        "--sim-units",
        n,
        "--time-scale",
        TIME_SCALE,
        "--record",
        rec.to_str().unwrap(),
        "--no-progress",
        "--json",
    ];
    args.extend(extra);
    ratectl(&args)
}

fn units(doc: &serde_json::Value) -> &Vec<serde_json::Value> {
    doc["units"].as_array().unwrap()
}

#[test]
fn eight_units_on_mixed_mounts_each_recover_their_own_truth_without_a_lost_sample() {
    let _one = one_at_a_time();
    let dir = tempfile::tempdir().unwrap();
    let db = format!("sqlite://{}", dir.path().join("results.db").display());
    let doc = json_stdout(&run_units("thesis", "8", dir.path(), "eight", &["--database", &db]));
    let us = units(&doc);
    assert_eq!(us.len(), 8);
    let mut mounts: Vec<String> = Vec::new();
    for u in us {
        let name = u["name"].as_str().unwrap();
        assert_eq!(u["status"], "calibrated", "{name}: {u}");
        mounts.push(u["mount_rpy_deg"].to_string());
        // Its own truth, within σ parameter by parameter, as the single-unit thesis tests demand.
        eprintln!("unit {name} (mount {}):", u["mount_rpy_deg"]);
        assert_recovers_truth(u, &u["truth"]);
        // Every frame arrived: no gaps, no CRC errors, and a full dwell at every one of the 87 steps.
        let link = &u["link"];
        assert_eq!(
            (&link["gaps"], &link["samples_missing"], &link["crc_errors"]),
            (&0.into(), &0.into(), &0.into()),
            "{name}: {link}"
        );
        assert_eq!(u["steps"], 87, "{name}");
        assert_eq!(u["samples"], 261_000, "{name}");
    }
    mounts.sort();
    mounts.dedup();
    assert_eq!(mounts.len(), 8, "eight different mounts");
    // Each unit is its own IMU: no two share an accelerometer bias.
    let biases: Vec<f64> = us
        .iter()
        .map(|u| u["truth"]["accelerometer"]["bias_mg"][0].as_f64().unwrap())
        .collect();
    for (i, a) in biases.iter().enumerate() {
        assert!(biases[..i].iter().all(|b| (a - b).abs() > 1e-6), "{biases:?}");
    }

    // The recording holds each unit's whole stream on its own channel, gap-free.
    let rec = ratectl_tests::read_recording(Path::new(doc["recording"].as_str().unwrap())).unwrap();
    assert!(rec.imu.is_empty(), "a fixture records nothing on /imu");
    assert_eq!(rec.units.len(), 8);
    for (name, samples) in &rec.units {
        assert!(samples.len() > 300_000, "{name}: {} samples", samples.len());
        let gaps = samples.windows(2).filter(|w| w[1].counter != w[0].counter + 1).count();
        assert_eq!(gaps, 0, "{name}: gaps in /imu/{name}");
    }

    // The figures the issue asks for: throughput and CPU (ratectl and the in-process simulator together).
    let t = &doc["throughput"];
    eprintln!(
        "8 units at 1 kHz, time scale {TIME_SCALE}: {} samples in {:.1} s wall = {:.0} samples/s sustained; CPU {:.1} s \
         = {:.0} % of one core",
        t["samples"],
        t["wall_s"].as_f64().unwrap(),
        t["samples_per_s"].as_f64().unwrap(),
        t["cpu_s"].as_f64().unwrap(),
        100.0 * t["cpu_per_wall"].as_f64().unwrap()
    );
    assert!(t["samples"].as_u64().unwrap() >= 8 * 261_000);

    // Units per table-hour, from simulated time: the same procedure with one unit, at the same time scale (the
    // links' wall-clock latencies, a poll or a reply, are that many times longer in simulated time).
    let one = json_stdout(&run_units("thesis", "1", dir.path(), "one", &[]));
    assert_eq!(units(&one)[0]["status"], "calibrated");
    let (n8, n1) = (
        doc["units_per_table_hour"].as_f64().unwrap(),
        one["units_per_table_hour"].as_f64().unwrap(),
    );
    eprintln!(
        "units per table-hour, thesis procedure: 8 units {n8:.1} ({:.0} s of table time), 1 unit {n1:.1} ({:.0} s): {:.2}×",
        doc["table_time_s"].as_f64().unwrap(),
        one["table_time_s"].as_f64().unwrap(),
        n8 / n1
    );
    // The table moves once for all: eight units cost little more table time than one.
    assert!(n8 / n1 > 7.0, "{n8} vs {n1}");

    // Every completed calibration is in the database, one record per unit with its serial.
    let listed = json_stdout(&ratectl(&["db", "list", "--database", &db, "--json"]));
    let mut serials: Vec<&str> = listed
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["record"]["serial"].as_str().unwrap())
        .collect();
    serials.sort();
    assert_eq!(serials, (1..=8).map(|k| format!("SIM-{k:04}")).collect::<Vec<_>>());
    for r in listed.as_array().unwrap() {
        assert_eq!(r["record"]["result"], "NONE", "no spec, no verdict");
        assert_eq!(r["record"]["recording_path"], doc["recording"]);
    }
}

#[test]
fn a_unit_whose_link_fails_mid_run_is_given_up_and_the_other_seven_complete() {
    let _one = one_at_a_time();
    // The lead (whose stream paces the steps) on a pseudo-terminal, and a follower on TCP: 30 000 samples is
    // about half way through the six-position procedure.
    for failing in ["u1", "u4"] {
        let dir = tempfile::tempdir().unwrap();
        let down = format!("{failing}:30000");
        let out = run_units(
            "six-position",
            "8",
            dir.path(),
            failing,
            &["--sim-unit-link-down", &down],
        );
        assert_eq!(out.status.code(), Some(1), "a unit failed: exit 1");
        let doc: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let us = units(&doc);
        for u in us {
            let name = u["name"].as_str().unwrap();
            if name == failing {
                assert_eq!(u["status"], "failed", "{u}");
                let why = u["failure"].as_str().unwrap();
                assert!(why.contains("IMU stream lost") || why.contains("stalled"), "{why}");
                assert!(u.get("calibration").is_none());
            } else {
                assert_eq!(u["status"], "calibrated", "{name}: {u}");
                assert_eq!(u["steps"], 12, "{name}");
                assert_eq!(u["link"]["gaps"], 0, "{name}");
            }
        }
        assert_eq!(us.iter().filter(|u| u["status"] == "calibrated").count(), 7);
        let rec = ratectl_tests::read_recording(Path::new(doc["recording"].as_str().unwrap())).unwrap();
        let failed: Vec<&str> = rec
            .events
            .iter()
            .filter(|(_, e)| e.event == "unit_failed")
            .filter_map(|(_, e)| e.message.as_deref())
            .collect();
        assert_eq!(failed.len(), 1, "{failed:?}");
        assert!(failed[0].starts_with(&format!("unit {failing}:")), "{failed:?}");
        // Its stream ends in the recording about where its link went down.
        let last = rec.units[failing].last().unwrap().counter;
        assert!((29_000..=30_000).contains(&last), "{failing}'s last sample {last}");
        if failing == "u1" {
            let restarts = rec.events.iter().filter(|(_, e)| e.event == "step_restart").count();
            assert_eq!(
                restarts, 1,
                "the step under way when the lead failed is run again under the next"
            );
        }
    }
}

/// A spec the simulated thesis IMU meets with room, whatever its mount: parameter limits at about 1.4× the
/// largest of thesis Table 6 in each group, σ limits at a few times what the thesis run gives, residual limits
/// at 1.5× the white noise of one sample (the verification is over raw samples: 0.0015 °/s/√Hz at 1 kHz is
/// 171 °/h; 0.27 mg/√Hz is 8.5 mg).
const SPEC: &str = r#"
product = "IMU-100"
[parameters]
"accelerometer.bias_mg" = { max_abs = 500.0 }
"accelerometer.scale_factor_ppm" = { max_abs = 7000.0 }
"accelerometer.misalignment_mrad" = { max_abs = 6.0 }
"gyroscope.bias_dps" = { max_abs = 2.5 }
"gyroscope.scale_factor_ppm" = { max_abs = 22000.0 }
"gyroscope.misalignment_mrad" = { max_abs = 11.0 }
"gyroscope.g_sensitivity_dps_per_g" = { max_abs = 0.1 }
[sigma]
"accelerometer.bias_mg" = { max = 0.5 }
"gyroscope.scale_factor_ppm" = { max = 50.0 }
[residuals]
"accelerometer.rms_mg" = { max = 13.0 }
"gyroscope.rms_dph" = { max = 260.0 }
"gyroscope.repeatability_dph" = { max = 260.0 }
"#;

#[test]
fn a_unit_built_to_violate_one_limit_fails_on_exactly_that_limit_and_the_others_pass() {
    let _one = one_at_a_time();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(d.join("spec.toml"), SPEC).unwrap();
    // Thesis Table 6, and the same IMU with its x accelerometer bias at 700 mg (limit 500).
    let good = sim_table::ImuProfile::default();
    let mut bad = good.clone();
    bad.deterministic.accelerometer.bias_mg[0] = 700.0;
    std::fs::write(d.join("good.toml"), toml::to_string(&good).unwrap()).unwrap();
    std::fs::write(d.join("bad.toml"), toml::to_string(&bad).unwrap()).unwrap();
    std::fs::write(
        d.join("fixture.toml"),
        r#"
[[unit]]
name = "bay1"
serial = "SN-1001"
[unit.sim]
profile = "good.toml"
[[unit]]
name = "bay2"
serial = "SN-1002"
mount_rpy_deg = [0.0, 0.0, 90.0]
[unit.sim]
profile = "bad.toml"
link = "tcp"
[[unit]]
name = "bay3"
serial = "SN-1003"
mount = [[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]
[unit.sim]
profile = "good.toml"
"#,
    )
    .unwrap();
    let db = format!("sqlite://{}", d.join("results.db").display());
    let certs = d.join("certificates");
    let rec = d.join("spec.mcap");
    let out = ratectl(&[
        "run",
        "thesis",
        "--sim",
        "--fixture",
        d.join("fixture.toml").to_str().unwrap(),
        "--time-scale",
        "20",
        "--spec",
        d.join("spec.toml").to_str().unwrap(),
        "--database",
        &db,
        "--certificates",
        certs.to_str().unwrap(),
        "--operator",
        "test-operator",
        "--record",
        rec.to_str().unwrap(),
        "--no-progress",
        "--json",
    ]);
    assert_eq!(
        out.status.code(),
        Some(2),
        "a unit failed its spec: exit 2\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for u in units(&doc) {
        let serial = u["serial"].as_str().unwrap();
        let checks = u["acceptance"]["checks"].as_array().unwrap();
        let violated: Vec<&str> = checks
            .iter()
            .filter(|c| c["passed"] == false)
            .map(|c| c["name"].as_str().unwrap())
            .collect();
        if serial == "SN-1002" {
            assert_eq!(u["result"], "FAIL");
            assert_eq!(violated, ["accelerometer.bias_mg.x"], "{serial}");
            let c = checks.iter().find(|c| c["passed"] == false).unwrap();
            assert!((c["value"].as_f64().unwrap() - 700.0).abs() < 1.0, "{c}");
            assert!(c["limit"].as_str().unwrap().contains("500"), "{c}");
        } else {
            assert_eq!(u["result"], "PASS", "{serial}: violated {violated:?}");
        }
        // Every limit of the spec was checked, per axis: 3 + 3 + 6 + 3 + 3 + 6 + 3 values, 6 σ, 9 residuals.
        assert_eq!(checks.len(), 27 + 6 + 9, "{serial}");
    }

    // The database answers by result; the failing record names its violation with value and limit.
    let failed = json_stdout(&ratectl(&[
        "db",
        "list",
        "--database",
        &db,
        "--result",
        "FAIL",
        "--json",
    ]));
    let failed = failed.as_array().unwrap();
    assert_eq!(failed.len(), 1);
    let r = &failed[0]["record"];
    assert_eq!(r["serial"], "SN-1002");
    assert_eq!(r["product"], "IMU-100");
    assert_eq!(r["operator"], "test-operator");
    assert_eq!(r["unit"], "bay2");
    let v = r["violations"].as_array().unwrap();
    assert_eq!(v.len(), 1);
    assert!(
        v[0].as_str().unwrap().starts_with("accelerometer.bias_mg.x = "),
        "{v:?}"
    );
    let passed = json_stdout(&ratectl(&[
        "db",
        "list",
        "--database",
        &db,
        "--result",
        "PASS",
        "--json",
    ]));
    assert_eq!(passed.as_array().unwrap().len(), 2);
    // The recording's hash on the record is the file's.
    let hash = ratectl_results::sha256_file(&rec).unwrap();
    assert_eq!(r["recording_sha256"], hash.as_str());

    // Each unit's certificate: its serial, its verdict and the recording's hash.
    for (serial, verdict) in [("SN-1001", "PASS"), ("SN-1002", "FAIL"), ("SN-1003", "PASS")] {
        let html = std::fs::read_to_string(certs.join(format!("{serial}.certificate.html"))).unwrap();
        assert!(
            html.contains(serial) && html.contains(verdict) && html.contains(&hash),
            "{serial}"
        );
    }
}

#[test]
fn bad_fixtures_specs_and_databases_are_named() {
    let _one = one_at_a_time();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let fixture = d.join("dup.toml");
    std::fs::write(
        &fixture,
        "[[unit]]\nname = \"a\"\n[[unit]]\nname = \"b\"\n[[unit]]\nname = \"a\"\n",
    )
    .unwrap();
    let f = fixture.to_str().unwrap();
    fails_with(
        &["run", "six-position", "--sim", "--fixture", f],
        &[f, "duplicate unit name `a`: units 1 and 3"],
    );
    // A mirror image is not a rotation.
    fails_with(
        &[
            "run",
            "six-position",
            "--table",
            "acl+tcp://127.0.0.1:1",
            "--imu",
            "a=spibridge+tcp://127.0.0.1:1 mount=1,0,0,0,1,0,0,0,-1",
            "--imu",
            "b=spibridge+tcp://127.0.0.1:2",
        ],
        &[
            "--imu `a=spibridge+tcp://127.0.0.1:1 mount=1,0,0,0,1,0,0,0,-1`",
            "not a rotation",
            "determinant",
        ],
    );
    fails_with(
        &["run", "six-position", "--sim", "--imu", "a=spibridge+tcp://127.0.0.1:1"],
        &["--imu"],
    );
    let spec = d.join("spec.toml");
    std::fs::write(
        &spec,
        "product = \"P\"\n[parameters]\n\"accelerometer.bias_mgg\" = { max_abs = 1.0 }\n",
    )
    .unwrap();
    let s = spec.to_str().unwrap();
    fails_with(
        &["run", "six-position", "--sim", "--sim-units", "2", "--spec", s],
        &[s, "accelerometer.bias_mgg", "accelerometer.bias_mg"],
    );

    // A database that does not answer: the run completes, keeps its recording, says where, and exits 1.
    let rec = d.join("nodb.mcap");
    let out = ratectl(&[
        "run",
        "six-position",
        "--sim",
        "--sim-units",
        "2",
        "--time-scale",
        "20",
        "--database",
        "postgres://ratectl:secret@127.0.0.1:1/results",
        "--record",
        rec.to_str().unwrap(),
        "--no-progress",
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("127.0.0.1:1") && !stderr.contains("secret"), "{stderr}");
    assert!(
        stderr.contains(&format!("the recording {} is kept", rec.display())),
        "{stderr}"
    );
    let r = ratectl_tests::read_recording(&rec).unwrap();
    assert_eq!(r.units.len(), 2);
    assert!(r.attachments.contains_key("units.json"));
}

/// Real links to a separate simulator process, as to a real fixture: `sim-table --units 3 --units-tcp` (two
/// units on TCP, one on a pty), ratectl given each unit's link and mount with `--imu NAME=URI mount=…`. Every
/// unit's fit finds the simulator's truth for it.
#[test]
fn units_given_as_imu_options_on_real_links_recover_the_simulators_truths() {
    let _one = one_at_a_time();
    let sim = Sim::start(&["--units", "3", "--units-tcp", "--time-scale", "20", "--seed", "4"]);
    let acl = format!("acl+serial://{}", sim.acl_pty.as_ref().expect("the ACL pty"));
    assert_eq!(sim.units.len(), 3);
    // The simulator's built-in mounts of u1, u2, u3 (docs/src/guide/simulator.md, "Simulated fixture of several
    // IMUs"), the third given as its rotation matrix.
    let mounts = ["mount=0,0,0", "mount=0,0,90", "mount=-1,0,0,0,-1,0,0,0,1"];
    let specs: Vec<String> = sim
        .units
        .iter()
        .zip(mounts)
        .map(|((name, uri, _), m)| format!("{name}={uri} {m} serial=SN-{name}"))
        .collect();
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("links.mcap");
    let mut args = vec!["run", "thesis", "--table", &acl];
    for s in &specs {
        args.extend(["--imu", s.as_str()]);
    }
    args.extend(["--record", rec.to_str().unwrap(), "--no-progress", "--json"]);
    let doc = json_stdout(&ratectl(&args));
    for (u, (name, _, truth)) in units(&doc).iter().zip(&sim.units) {
        assert_eq!(u["name"], name.as_str());
        assert_eq!(u["serial"], format!("SN-{name}"));
        assert_eq!(u["status"], "calibrated", "{u}");
        eprintln!("unit {name}:");
        assert_recovers_truth(u, truth);
    }
}
