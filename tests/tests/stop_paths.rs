//! Every path that can leave the table moving ends with the table at rest: Ctrl-C (SIGINT), SIGTERM, and a
//! controller that dies outright (the table's own host watchdog, armed by ratectl, stops it).

use ratectl_tests::{acl, assert_left_at_rest, table_rates, Running, Sim};
use std::time::Duration;

/// Starts `ratectl run thesis` on the simulator and returns once it is in a rate step (50 deg/s, step 34).
fn start_run(sim: &Sim, rec: &std::path::Path) -> Running {
    let links = sim.pty_links();
    let run = Running::spawn(&ratectl_tests::with_links(
        &["run", "thesis", "--record", rec.to_str().unwrap()],
        &links,
    ));
    run.wait_for("step 34/87");
    std::thread::sleep(Duration::from_millis(100));
    run
}

fn assert_stopped_by_ratectl(sig: &str) {
    let dir = tempfile::tempdir().unwrap();
    let sim = Sim::start(&["--seed", "3", "--time-scale", "20", "--acl-tcp", "127.0.0.1:0"]);
    let rec = dir.path().join("r.mcap");
    let run = start_run(&sim, &rec);
    let tcp = sim.acl_tcp.clone().unwrap();
    let moving = table_rates(&tcp);
    assert!(
        moving.iter().any(|r| r.abs() > 1.0),
        "the table should be turning before the signal: {moving:?}"
    );
    let signalled = std::time::Instant::now();
    run.signal(sig);
    let (status, _) = run.finish();
    let took = signalled.elapsed();
    assert_eq!(status.code(), Some(130), "exit status after {sig}");
    assert!(
        took < Duration::from_secs(2),
        "ratectl took {took:?} to stop after {sig}"
    );
    // ratectl waited for rest before exiting: no delay needed here.
    assert_left_at_rest(&tcp);
    let r = ratectl_tests::read_recording(&rec).expect("the interrupted recording is readable");
    assert!(r.events.iter().any(|(_, e)| e.event == "aborted"));
    assert!(!r.imu.is_empty());
}

#[test]
fn sigint_brings_the_table_to_rest_and_closes_the_recording() {
    assert_stopped_by_ratectl("-INT");
}

#[test]
fn sigterm_brings_the_table_to_rest_and_closes_the_recording() {
    assert_stopped_by_ratectl("-TERM");
}

#[test]
fn a_killed_controller_is_caught_by_the_table_watchdog() {
    let dir = tempfile::tempdir().unwrap();
    let sim = Sim::start(&["--seed", "3", "--time-scale", "20", "--acl-tcp", "127.0.0.1:0"]);
    let run = start_run(&sim, &dir.path().join("r.mcap"));
    let tcp = sim.acl_tcp.clone().unwrap();
    run.signal("-KILL");
    run.finish();
    // Do not talk to the table (that would feed the watchdog) until it has had time to expire and brake:
    // 500 ms of watchdog, then 50 deg/s at 100 deg/s² is 0.5 s of simulated time.
    std::thread::sleep(Duration::from_millis(1500));
    assert_eq!(table_rates(&tcp), vec![0.0, 0.0, 0.0]);
    let err = acl(&tcp, ":Query:Error?");
    assert!(err.starts_with("301,"), "{err}");
}
