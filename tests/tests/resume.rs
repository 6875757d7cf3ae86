//! A run killed outright in its fastest step: the table's watchdog stops the table, `ratectl recover` rescues
//! the recording, `run --resume` finishes the procedure into a second part, and the fit over both parts
//! agrees with a run that was never interrupted.

use ratectl_tests::{
    acl, assert_same_numbers, flatten_params, group_rms_vs_thesis, json_stdout, ratectl, read_mcap_py, table_rates,
    with_links, Running, Sim, MAGNITUDE,
};
use std::time::{Duration, Instant};

const TIME_SCALE: f64 = 20.0;
/// The configured host watchdog (the default configuration) and the rate limit's deceleration.
const WATCHDOG_S: f64 = 0.5;
const DECEL_DPS2: f64 = 100.0;

/// Each parameter group of `est` is within `runs` × the thesis's error magnitude of `reference`: 1 against
/// the truth, √2 against another run (the difference of two runs has twice the variance of one's error).
fn assert_within_thesis_magnitude(what: &str, est: &serde_json::Value, reference: &serde_json::Value, runs: f64) {
    for (g, ours, theirs) in group_rms_vs_thesis(&[(flatten_params(est), flatten_params(reference))]) {
        eprintln!("{what:<18} {g:<36} RMS difference {ours:>10.5}, thesis error {theirs:>10.5}");
        let bound = runs * MAGNITUDE * theirs;
        assert!(
            ours <= bound,
            "{what}, {g}: RMS difference {ours} is more than {runs:.2} × {MAGNITUDE} × the thesis's error {theirs}"
        );
    }
}

#[test]
fn a_run_killed_at_200_dps_stops_the_table_and_resumes_to_the_same_fit() {
    let dir = tempfile::tempdir().unwrap();
    let sim = Sim::start(&[
        "--seed",
        "11",
        "--time-scale",
        &TIME_SCALE.to_string(),
        "--acl-tcp",
        "127.0.0.1:0",
    ]);
    let tcp = sim.acl_tcp.clone().unwrap();
    let links = sim.pty_links();
    let crashed = dir.path().join("run.mcap");

    // Step 37 turns IMU x at +200 deg/s; kill ratectl once the table turns at that rate (a query before the
    // kill feeds the watchdog, which is harmless then).
    let run = Running::spawn(&with_links(
        &["run", "thesis", "--record", crashed.to_str().unwrap()],
        &links,
    ));
    run.wait_for("step 37/87");
    let deadline = Instant::now() + Duration::from_secs(10);
    while table_rates(&tcp)[2] < 199.0 {
        assert!(Instant::now() < deadline, "the table never reached 200 deg/s");
    }
    run.signal("-KILL");
    let killed = Instant::now();
    run.finish();
    // Nothing may talk to the table until the bound has passed (a query would feed its watchdog): the
    // watchdog, then braking from 200 deg/s, plus 0.3 s for the simulator's wall-clock scheduling.
    let bound_s = WATCHDOG_S + 200.0 / DECEL_DPS2 / TIME_SCALE + 0.3;
    std::thread::sleep(Duration::from_secs_f64(bound_s).saturating_sub(killed.elapsed()));
    assert_eq!(
        table_rates(&tcp),
        vec![0.0, 0.0, 0.0],
        "at rest {bound_s:.2} s after kill -9"
    );
    let err = acl(&tcp, ":Query:Error?");
    assert!(err.starts_with("301,"), "the watchdog stopped it: {err}");

    // The killed run's file has no footer; the recovered copy opens in the official reader.
    assert!(
        ratectl_tests::read_recording(&crashed).is_err(),
        "a killed run's file is not finished"
    );
    let recovered = dir.path().join("rec.mcap");
    let r = json_stdout(&ratectl(&[
        "recover",
        crashed.to_str().unwrap(),
        "-o",
        recovered.to_str().unwrap(),
        "--json",
    ]));
    let complete: Vec<u64> = r["complete_steps"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect();
    // A prefix of the steps has its dwell: all but what the last second before the kill held (the recorder
    // flushes every second, 20 s of the simulator's time here), and not the step it was killed in.
    let done = complete.len() as u64;
    assert!((25..=36).contains(&done), "{r}");
    assert_eq!(complete, (1..=done).collect::<Vec<_>>(), "{r}");
    let py = read_mcap_py(&recovered);
    assert_eq!(py["imu_count"], r["imu_samples"], "{py}");
    assert_eq!(py["gaps"], 0, "{py}");

    // Resume: steps 37.. into a second part, then the fit of both parts.
    let resumed = json_stdout(&ratectl(&with_links(
        &["run", "thesis", "--resume", recovered.to_str().unwrap(), "--json"],
        &links,
    )));
    let part2 = dir.path().join("rec.part2.mcap");
    assert_eq!(resumed["recording"].as_str().unwrap(), part2.to_str().unwrap());
    let rec2 = ratectl_tests::read_recording(&part2).unwrap();
    let meta = &rec2.meta["ratectl.run"];
    assert!(meta["resumes"].ends_with("rec.mcap"), "{meta:?}");
    let first_step = rec2.events.iter().find(|(_, e)| e.event == "step_start").unwrap();
    assert_eq!(
        first_step.1.step as u64,
        done + 1,
        "the second part starts at the first step without a dwell"
    );

    let offline = json_stdout(&ratectl(&[
        "fit",
        recovered.to_str().unwrap(),
        part2.to_str().unwrap(),
        "--json",
    ]));
    assert_same_numbers(&resumed["calibration"], &offline["calibration"]);

    // The same procedure without a crash, on the same simulated unit. Both runs fit without a noise model
    // (the simulator is its own process), so their σ come from the residuals, which the bias wander that
    // correlates neighbouring steps makes too small: the comparison is by the thesis's error magnitudes,
    // of each run with the truth and of the two runs with each other.
    let clean = json_stdout(&ratectl(&with_links(
        &[
            "run",
            "thesis",
            "--record",
            dir.path().join("clean.mcap").to_str().unwrap(),
            "--json",
        ],
        &links,
    )));
    assert_within_thesis_magnitude("resumed vs truth", &resumed["calibration"], &sim.truth, 1.0);
    assert_within_thesis_magnitude("clean vs truth", &clean["calibration"], &sim.truth, 1.0);
    let two = std::f64::consts::SQRT_2;
    assert_within_thesis_magnitude("resumed vs clean", &resumed["calibration"], &clean["calibration"], two);
}

#[test]
fn an_interrupted_run_resumes_on_a_new_simulator_and_bad_resumes_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("six.mcap");
    let sim = ["--sim", "--time-scale", "5", "--dwell-s", "1"];
    let run = Running::spawn(
        &[
            &["run", "six-position", "--record", rec.to_str().unwrap()][..],
            &sim[..],
        ]
        .concat(),
    );
    run.wait_for("step 4/12");
    run.signal("-INT");
    let (status, _) = run.finish();
    assert_eq!(status.code(), Some(130));

    ratectl_tests::fails_with(
        &["run", "thesis", "--sim", "--resume", rec.to_str().unwrap()],
        &["--resume", "six.mcap", "procedure 'six-position', not 'thesis'"],
    );
    ratectl_tests::fails_with(
        &[
            "run",
            "six-position",
            "--sim",
            "--dwell-s",
            "2",
            "--resume",
            rec.to_str().unwrap(),
        ],
        &["step 1 dwelt 1000 samples", "asks 2000", "--dwell-s"],
    );
    // A new simulator process: the second part's sample counters start again from zero.
    let resumed = json_stdout(&ratectl(
        &[
            &["run", "six-position", "--resume", rec.to_str().unwrap(), "--json"][..],
            &sim[..],
        ]
        .concat(),
    ));
    let part2 = dir.path().join("six.part2.mcap");
    let fit = json_stdout(&ratectl(&[
        "fit",
        rec.to_str().unwrap(),
        part2.to_str().unwrap(),
        "--json",
    ]));
    assert_same_numbers(&fit["calibration"], &resumed["calibration"]);
    // Six positions determine the accelerometer: its biases are those of the simulated unit.
    let truth = &resumed["truth"]["accelerometer"]["bias_mg"];
    for i in 0..3 {
        let (got, want) = (
            fit["calibration"]["accelerometer"]["bias_mg"][i].as_f64().unwrap(),
            truth[i].as_f64().unwrap(),
        );
        assert!((got - want).abs() < 1.0, "accel bias {i}: {got} mg, truth {want} mg");
    }
    ratectl_tests::fails_with(
        &[
            "run",
            "six-position",
            "--sim",
            "--dwell-s",
            "1",
            "--resume",
            part2.to_str().unwrap(),
        ],
        &["every step of 'six-position' has a complete dwell", "ratectl fit"],
    );
    ratectl_tests::fails_with(&["recover", "/nonexistent/x.mcap"], &["/nonexistent/x.mcap"]);
}
