//! Calibration certificates end to end: a simulated fixture of two units calibrated by `ratectl run` against a
//! spec that one unit's truth violates, and each certificate it writes parsed and checked against the run's JSON,
//! the simulator's truth and the recording's own hash.

use ratectl_procedures::model::Calibration;
use ratectl_tests::html::{one, sel, Html};
use ratectl_tests::ratectl;
use std::process::Command;

#[test]
fn a_fixture_run_certifies_each_unit_with_its_own_verdict_parameters_and_hash() {
    let dir = tempfile::tempdir().unwrap();
    let spec = dir.path().join("spec.toml");
    // The simulated units' gyro z biases are ±0.5..3 deg/s (σ of the fit ≈ 0.003): the sign decides the verdict.
    std::fs::write(
        &spec,
        "product = \"IMU-T\"\n[parameters]\n\"gyroscope.bias_dps.z\" = { min = 0.0 }\n\
         [residuals]\n\"accelerometer.rms_mg\" = { max = 1000.0 }\n",
    )
    .unwrap();
    let rec = dir.path().join("run.mcap");
    let certs = dir.path().join("certs");
    let operator = "Kim <i>x</i> & co";
    let (spec_s, rec_s, certs_s) = (
        spec.display().to_string(),
        rec.display().to_string(),
        certs.display().to_string(),
    );
    // Seed 2: u1's truth has a negative gyro z bias, u2's a positive one.
    let out = ratectl(&[
        "run",
        "six-position",
        "--sim",
        "--sim-units",
        "2",
        "--seed",
        "2",
        "--time-scale",
        "50",
        "--record",
        &rec_s,
        "--spec",
        &spec_s,
        "--certificates",
        &certs_s,
        "--operator",
        operator,
        "--json",
    ]);
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "stdout is not JSON ({e}); stderr:\n{}",
            String::from_utf8_lossy(&out.stderr)
        )
    });
    // The recording's hash, by coreutils.
    let sha = Command::new("sha256sum").arg(&rec).output().expect("sha256sum");
    let sha = String::from_utf8(sha.stdout).unwrap();
    let sha = sha.split_whitespace().next().unwrap().to_string();
    assert_eq!(sha.len(), 64);

    let units = doc["units"].as_array().expect("units");
    assert_eq!(units.len(), 2);
    let mut verdicts = Vec::new();
    for u in units {
        let serial = u["serial"].as_str().unwrap();
        let path = certs.join(format!("{serial}.certificate.html"));
        assert_eq!(u["certificate"].as_str(), Some(path.to_str().unwrap()));
        let html = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let cert = Html::parse_document(&html);
        assert!(cert.errors.is_empty(), "{serial}: {:?}", cert.errors);

        assert_eq!(one(&cert, "td.serial"), serial);
        assert_eq!(one(&cert, "td.unit-name"), u["name"].as_str().unwrap());
        assert_eq!(one(&cert, "td.product"), "IMU-T");
        assert_eq!(one(&cert, "td.procedure"), "six-position");
        assert_eq!(one(&cert, "td.operator"), operator);
        assert_eq!(
            cert.select(&sel("i, script")).count(),
            0,
            "the operator's markup is text"
        );
        assert_eq!(one(&cert, "td.recording-sha256"), sha);
        assert_eq!(one(&cert, "td.recording-path"), rec_s);
        let yaw = u["mount_rpy_deg"][2].as_f64().unwrap();
        assert_eq!(one(&cert, "td.mount-yaw"), format!("{yaw:.3}°"));

        // The verdict follows from the simulator's truth, not from the fit.
        let truth_bz = u["truth"]["gyroscope"]["bias_dps"][2].as_f64().unwrap();
        assert!(
            truth_bz.abs() > 0.3,
            "{serial}: truth gyro z bias {truth_bz} too near the limit for this test"
        );
        let fails = truth_bz < 0.0;
        verdicts.push(fails);
        assert_eq!(
            one(&cert, "#verdict-badge"),
            if fails { "FAIL" } else { "PASS" },
            "{serial}"
        );
        assert!(one(&cert, "#verdict").contains("4 checks"), "{serial}");
        let violated: Vec<&str> = cert
            .select(&sel("#violations li"))
            .map(|e| e.value().attr("data-check").unwrap())
            .collect();
        let expected: &[&str] = if fails {
            &["parameter:gyroscope.bias_dps.z"]
        } else {
            &[]
        };
        assert_eq!(violated, expected, "{serial}");
        if fails {
            let line = one(&cert, "#violations li");
            assert!(
                line.starts_with("gyroscope.bias_dps.z = -") && line.ends_with("limit ≥ 0 deg/s"),
                "{line}"
            );
        }

        // One row per fitted parameter, each value the run's own to the digits printed, with its σ.
        let cal: Calibration = serde_json::from_value(u["calibration"].clone()).unwrap();
        let sigma = cal.sigma.expect("σ").as_calibration().named_values();
        let values = cal.named_values();
        assert_eq!(cert.select(&sel("table.params tbody tr")).count(), values.len());
        for ((name, v), (_, s)) in values.iter().zip(&sigma) {
            let row = format!("table.params tr[data-name=\"{name}\"]");
            let shown = one(&cert, &format!("{row} td.value"));
            let decimals = shown.split_once('.').map_or(0, |(_, d)| d.len()) as i32;
            let parsed: f64 = shown.parse().unwrap();
            assert!(
                (parsed - v).abs() <= 0.5 * 10f64.powi(-decimals) * (1.0 + 1e-9),
                "{serial} {name}: shown {shown}, fitted {v}"
            );
            let shown_sigma: f64 = one(&cert, &format!("{row} td.sigma")).parse().unwrap();
            assert!(
                (shown_sigma - s).abs() <= 0.05 * s,
                "{serial} {name}: σ shown {shown_sigma}, fitted {s}"
            );
        }
        assert_eq!(cert.select(&sel("#residuals figure svg")).count(), 6, "{serial}");
        assert_eq!(cert.select(&sel("link, img, script, iframe, [src], [href]")).count(), 0);
    }
    assert_eq!(verdicts, [true, false], "seed 2 gives one unit of each sign");
}
