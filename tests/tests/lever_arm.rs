//! An IMU mounted off the rotation centre, end to end on the simulator: the run settles on every rate step
//! although no reference carries the centripetal acceleration, the lever-arm term is offered by the model
//! selection and, adopted, recovered within its σ.

use ratectl_tests::{json_stdout, ratectl};

#[test]
fn an_imu_50_mm_off_centre_is_run_offered_and_recovered() {
    let dir = tempfile::tempdir().unwrap();
    let profile = dir.path().join("lever.toml");
    std::fs::write(&profile, "[deterministic.accelerometer]\nlever_arm_mm = [50, -30, 0]\n").unwrap();
    let rec = dir.path().join("r.mcap");
    let rec_s = rec.to_str().unwrap();
    let out = ratectl(&[
        "run",
        "thesis",
        "--sim",
        "--seed",
        "3",
        "--time-scale",
        "100",
        "--sim-profile",
        profile.to_str().unwrap(),
        "--terms",
        "lever-arm",
        "--record",
        rec_s,
        "--json",
    ]);
    let doc = json_stdout(&out);
    let est = doc["calibration"]["accelerometer"]["lever_arm_mm"]
        .as_array()
        .unwrap()
        .clone();
    let sigma = doc["calibration"]["sigma"]["accelerometer"]["lever_arm_mm"]
        .as_array()
        .unwrap()
        .clone();
    let truth = &doc["truth"]["accelerometer"]["lever_arm_mm"];
    for k in 0..3 {
        let (e, s, t) = (
            est[k].as_f64().unwrap(),
            sigma[k].as_f64().unwrap(),
            truth[k].as_f64().unwrap(),
        );
        assert!(s > 0.0 && s < 1.0, "axis {k}: σ {s} mm");
        assert!((e - t).abs() < 4.0 * s, "axis {k}: {e} ± {s} mm vs truth {t}");
    }
    // Offline, without the term: the data ask for it.
    let plain = json_stdout(&ratectl(&["fit", rec_s, "--json"]));
    let terms = plain["fit"]["terms"].as_array().unwrap();
    let lever = terms.iter().find(|t| t["term"] == "lever-arm").unwrap();
    assert_eq!(lever["offered"], true, "{lever}");
    for t in terms.iter().filter(|t| t["term"] != "lever-arm") {
        assert_eq!(t["offered"], false, "{t}");
    }
    assert!(plain["calibration"]["accelerometer"].get("lever_arm_mm").is_none());
    // The recording's own noise model explains the scatter; one without the correlated bias does not, and
    // the fit says its σ are then too small.
    // The term the fit left out is a warning: the σ of a model without it do not carry it.
    let w = plain["fit"]["warnings"].as_array().unwrap();
    assert!(
        w.len() == 1
            && w[0]
                .as_str()
                .unwrap()
                .contains("the data show the optional lever-arm term")
            && w[0].as_str().unwrap().contains("--terms lever-arm"),
        "{w:?}"
    );
    let white = dir.path().join("white.toml");
    std::fs::write(
        &white,
        "[stochastic.gyro]\nbias_instability_dps = [0, 0, 0]\n[stochastic.accel]\nbias_instability_mg = [0, 0, 0]\n",
    )
    .unwrap();
    let optimistic = json_stdout(&ratectl(&[
        "fit",
        rec_s,
        "--imu-profile",
        white.to_str().unwrap(),
        "--json",
    ]));
    let w = optimistic["fit"]["warnings"].as_array().unwrap();
    // Too optimistic a noise model also makes the terms' tests look significant: the first warning says why.
    assert!(w[0].as_str().unwrap().contains("σ are too small"), "{w:?}");
    assert!(
        w.iter()
            .any(|w| w.as_str().unwrap().contains("optional lever-arm term")),
        "{w:?}"
    );
}
