//! `ratectl run --dry-run`: the whole procedure validated and planned before anything is opened or moves.

use ratectl_tests::{fails_with, json_stdout, ratectl};

#[test]
fn a_dry_run_plans_without_links_and_without_motion() {
    // No --table, --imu or --sim: nothing can be opened, so a dry run that tried would fail.
    let doc = json_stdout(&ratectl(&["run", "thesis", "--dry-run", "--json"]));
    assert_eq!(doc["valid"], true);
    assert_eq!(doc["steps"].as_array().unwrap().len(), 87);
    let (d, m) = (doc["duration_s"].as_f64().unwrap(), doc["minimum_s"].as_f64().unwrap());
    // The thesis dwells alone take 261 s; the plan agrees with `procedure plan`.
    assert!(m > 261.0 && d >= m, "duration {d}, minimum {m}");
    let plan = json_stdout(&ratectl(&["procedure", "plan", "thesis", "--json"]));
    assert_eq!(plan["duration_s"], doc["duration_s"]);
    let text = ratectl(&["run", "thesis", "--dry-run"]);
    assert!(text.status.success());
    let out = String::from_utf8_lossy(&text.stdout);
    assert!(
        out.contains("valid: every step within the limits") && out.contains("nothing moved"),
        "{out}"
    );
}

#[test]
fn a_script_beyond_a_limit_is_refused_naming_step_axis_and_limit() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("fast.toml");
    std::fs::write(
        &p,
        "name = \"fast\"\n[[step]]\nimu_up = [0, 0, 1]\n[[step]]\nimu_up = [0, 0, 1]\nrate_dps = 450\n",
    )
    .unwrap();
    fails_with(
        &["run", p.to_str().unwrap(), "--dry-run"],
        &["step 2", "axis 3", "450 deg/s", "limit 300 deg/s"],
    );
    fails_with(&["run", "thesis"], &["--table URI and --imu URI, or --sim"]);
}

/// A real run of a script beyond a limit, against the simulator as its own process: refused before anything
/// is sent, naming the step, the axis and the limit, and the table never moved (its position is where it
/// started and no command reached it: its error queue is empty and its watchdog was never armed).
#[test]
fn a_run_beyond_a_limit_is_refused_and_the_table_never_moves() {
    let dir = tempfile::tempdir().unwrap();
    let sim = ratectl_tests::Sim::start(&["--seed", "1", "--acl-tcp", "127.0.0.1:0"]);
    let tcp = sim.acl_tcp.clone().unwrap();
    let links = [
        "--table".to_string(),
        format!("acl+tcp://{tcp}"),
        "--imu".to_string(),
        format!("spibridge+serial://{}", sim.imu_pty.as_ref().unwrap()),
    ];
    let run = |script: &str, config: Option<&str>, needles: &[&str]| {
        let p = dir.path().join("script.toml");
        std::fs::write(&p, script).unwrap();
        let c = dir.path().join("station.toml");
        std::fs::write(&c, config.unwrap_or("")).unwrap();
        let mut args = vec!["--config", c.to_str().unwrap(), "run", p.to_str().unwrap()];
        args.extend(links.iter().map(String::as_str));
        fails_with(&args, needles);
    };
    let before: Vec<String> = (1..=3)
        .map(|a| ratectl_tests::acl(&tcp, &format!(":Read:Position? {a}")))
        .collect();

    // A rate beyond the station's limit.
    run(
        "name = \"fast\"\n[[step]]\nimu_up = [0, 0, 1]\n[[step]]\nimu_up = [0, 0, 1]\nrate_dps = 450\n",
        None,
        &["step 2", "axis 3", "450 deg/s", "limit 300 deg/s"],
    );
    // A script that tries to raise a limit.
    run(
        "name = \"bold\"\n[limits]\nrate_accel_dps2 = [100, 100, 1000]\n[[step]]\nimu_up = [0, 0, 1]\n",
        None,
        &[
            "procedure 'bold'",
            "rate_accel_dps2",
            "axis 3 asks 1000",
            "absolute limit is 100",
        ],
    );
    // A script's own lower limit holds: 50 deg/s is within the station's 300 but not the script's 20.
    run(
        "name = \"gentle\"\n[limits]\nrate_dps = [300, 300, 20]\n[[step]]\nimu_up = [0, 0, 1]\nrate_dps = 50\n",
        None,
        &["step 1", "axis 3", "50 deg/s", "limit 20 deg/s"],
    );
    // A position beyond an axis's end stops, and a rate on it.
    run(
        "name = \"far\"\n[[step]]\nposition_deg = [0, 120, 0]\n[[step]]\nposition_deg = [0, 0, 0]\nrate_dps = 5\nrate_axis = 2\n",
        Some("[limits]\nposition_min_deg = [-inf, -95, -inf]\nposition_max_deg = [inf, 95, inf]\n"),
        &["step 1", "axis 2: position 120 deg is outside its travel [-95, 95]", "step 2", "axis 2: a rate of 5"],
    );

    let after: Vec<String> = (1..=3)
        .map(|a| ratectl_tests::acl(&tcp, &format!(":Read:Position? {a}")))
        .collect();
    assert_eq!(before, after, "the table moved");
    assert_eq!(ratectl_tests::table_rates(&tcp), vec![0.0, 0.0, 0.0]);
    // No command of a refused run reached the table: it has no watchdog armed and no error queued.
    std::thread::sleep(std::time::Duration::from_millis(800));
    assert_eq!(ratectl_tests::acl(&tcp, ":Query:Error?"), "0,\"No error\"");
}
