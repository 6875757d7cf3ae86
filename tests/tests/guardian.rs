//! The guardian stops the table when ratectl dies (`kill -9`) or hangs (`kill -STOP`), with no host watchdog
//! anywhere (ACL has none; `[table] watchdog_ms = 0` leaves the simulator's own off): `sim-table` runs as
//! its own process, ratectl drives it through the +200 deg/s step of the thesis, and a fresh client reads
//! the table. Without the guardian the table is still turning, which shows these tests can fail.

use ratectl_tests::{table_rates, Running, Sim};
use std::time::{Duration, Instant};

/// Step 37 of the thesis: +200 deg/s about x. At time scale 20, braking from 200 deg/s at 100 deg/s² is 2 s
/// of table time, 0.1 s here.
const STEP: &str = "step 37/87";
const TIME_SCALE: &str = "20";
const BRAKING: Duration = Duration::from_millis(100);

fn config(dir: &std::path::Path, guardian: bool) -> std::path::PathBuf {
    let p = dir.join("station.toml");
    std::fs::write(&p, format!("[table]\nwatchdog_ms = 0\nguardian = {guardian}\n")).unwrap();
    p
}

/// The simulator these tests run, as its own process, and its ACL address on TCP.
fn turning_sim() -> (Sim, String) {
    let sim = Sim::start(&["--seed", "3", "--time-scale", TIME_SCALE, "--acl-tcp", "127.0.0.1:0"]);
    let tcp = sim.acl_tcp.clone().expect("the simulator serves ACL on TCP");
    (sim, tcp)
}

/// ratectl on the simulator, `table` the table link (`pty` or `tcp`), in the 200 deg/s step.
fn start(sim: &Sim, dir: &std::path::Path, guardian: bool, table: &str) -> Running {
    let cfg = config(dir, guardian);
    let rec = dir.join("r.mcap");
    let links = sim.pty_links();
    let table_uri = match table {
        "pty" => links[1].clone(),
        _ => format!("acl+tcp://{}", sim.acl_tcp.as_ref().unwrap()),
    };
    let run = Running::spawn(&[
        "--config",
        cfg.to_str().unwrap(),
        "run",
        "thesis",
        "--record",
        rec.to_str().unwrap(),
        "--table",
        &table_uri,
        "--imu",
        &links[3],
    ]);
    run.wait_for(STEP);
    run
}

/// Waits for the table to turn at 200 deg/s (read over TCP: `table` must then not be `tcp`). The step turns
/// the outer axis, 3.
fn wait_turning(addr: &str) {
    let t0 = Instant::now();
    while table_rates(addr)[2].abs() < 199.0 {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "the table never reached 200 deg/s"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[test]
fn a_killed_controller_is_stopped_by_its_guardian() {
    let dir = tempfile::tempdir().unwrap();
    let (sim, tcp) = turning_sim();
    let run = start(&sim, dir.path(), true, "pty");
    wait_turning(&tcp);
    let killed = Instant::now();
    run.signal("-KILL");
    let took = ratectl_tests::at_rest_within(&tcp, killed, BRAKING + Duration::from_secs(1));
    eprintln!("kill -9: at rest {took:?} after");
    let (_, stderr) = run.finish();
    assert!(stderr.contains("exited without dismissing its guardian"), "{stderr}");
    ratectl_tests::assert_left_at_rest(&tcp);
}

#[test]
fn a_stopped_controller_is_killed_and_the_table_stopped_by_its_guardian() {
    let dir = tempfile::tempdir().unwrap();
    let (sim, tcp) = turning_sim();
    let mut run = start(&sim, dir.path(), true, "pty");
    wait_turning(&tcp);
    let stopped = Instant::now();
    run.signal("-STOP");
    // 500 ms of silence, then the guardian kills ratectl and stops the table.
    let took = ratectl_tests::at_rest_within(
        &tcp,
        stopped,
        Duration::from_millis(500) + BRAKING + Duration::from_secs(1),
    );
    eprintln!("kill -STOP: at rest {took:?} after");
    let status = run.child.wait().unwrap();
    assert_eq!(
        std::os::unix::process::ExitStatusExt::signal(&status),
        Some(9),
        "the guardian kills the hung controller: {status:?}"
    );
    let (_, stderr) = run.finish();
    assert!(stderr.contains("fell silent"), "{stderr}");
    ratectl_tests::assert_left_at_rest(&tcp);
}

/// Over TCP the guardian holds the connection itself: the fresh client gets the simulator (which serves one
/// client at a time) only once the guardian has stopped the table and let go.
#[test]
fn a_killed_controller_on_tcp_is_stopped_by_its_guardian() {
    let dir = tempfile::tempdir().unwrap();
    let (sim, tcp) = turning_sim();
    let run = start(&sim, dir.path(), true, "tcp");
    // The table's rate cannot be read while ratectl holds the connection: wait out the acceleration.
    std::thread::sleep(Duration::from_millis(300));
    let killed = Instant::now();
    run.signal("-KILL");
    let took = ratectl_tests::at_rest_within(&tcp, killed, BRAKING + Duration::from_secs(1));
    eprintln!("kill -9 on TCP: at rest {took:?} after");
    let (_, stderr) = run.finish();
    assert!(stderr.contains("exited without dismissing its guardian"), "{stderr}");
    ratectl_tests::assert_left_at_rest(&tcp);
}

#[test]
fn without_the_guardian_a_killed_controller_leaves_the_table_turning() {
    let dir = tempfile::tempdir().unwrap();
    let (sim, tcp) = turning_sim();
    let run = start(&sim, dir.path(), false, "pty");
    wait_turning(&tcp);
    run.signal("-KILL");
    run.finish();
    std::thread::sleep(BRAKING + Duration::from_secs(1));
    let rates = table_rates(&tcp);
    assert!(rates[2].abs() > 199.0, "nothing should have stopped it: {rates:?}");
}

/// A run that ends normally dismisses its guardian, which leaves without a word.
#[test]
fn a_normal_end_dismisses_the_guardian() {
    let dir = tempfile::tempdir().unwrap();
    let sim = Sim::start(&["--seed", "3", "--time-scale", "50", "--acl-tcp", "127.0.0.1:0"]);
    let cfg = config(dir.path(), true);
    let links = sim.pty_links();
    let rec = dir.path().join("r.mcap");
    let run = Running::spawn(&ratectl_tests::with_links(
        &[
            "--config",
            cfg.to_str().unwrap(),
            "run",
            "six-position",
            "--record",
            rec.to_str().unwrap(),
        ],
        &links,
    ));
    let (status, stderr) = run.finish();
    assert!(status.success(), "{stderr}");
    assert!(stderr.contains("guardian started"), "{stderr}");
    assert!(
        !stderr.contains("guardian:"),
        "the guardian acted on a normal end:\n{stderr}"
    );
}

/// A run refused at set-up (here: the IMU cannot be opened) starts no guardian, so none stops a table at rest
/// and reports a death that was an error message. Once, the guardian started with the table link and acted
/// on every such exit.
#[test]
fn a_run_refused_at_set_up_starts_no_guardian() {
    let dir = tempfile::tempdir().unwrap();
    let sim = Sim::start(&["--seed", "3", "--acl-tcp", "127.0.0.1:0"]);
    let cfg = config(dir.path(), true);
    let links = sim.pty_links();
    let rec = dir.path().join("r.mcap");
    let out = ratectl_tests::ratectl(&[
        "--config",
        cfg.to_str().unwrap(),
        "run",
        "six-position",
        "--record",
        rec.to_str().unwrap(),
        "--table",
        &links[1],
        "--imu",
        "spibridge+tcp://127.0.0.1:1",
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(
        stderr.contains("127.0.0.1:1"),
        "the error names the IMU link:\n{stderr}"
    );
    // A guardian shares ratectl's stderr, so its words would be in what was read to the end here.
    assert!(
        !stderr.contains("guardian"),
        "a guardian was started for a run that never began:\n{stderr}"
    );
}
