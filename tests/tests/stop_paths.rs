//! Every path that can leave the table moving ends with the table at rest: Ctrl-C (SIGINT), SIGTERM, and a
//! controller that dies outright (the table's own host watchdog, armed by ratectl, stops it).

use ratectl_tests::{bin, Sim};
use std::io::{BufRead, BufReader, Write};
use std::net::TcpStream;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// Starts `ratectl run thesis` on the simulator and returns once it has reached a rate step.
fn start_run(sim: &Sim, rec: &std::path::Path) -> Child {
    let table = format!("acl+serial://{}", sim.acl_pty.as_ref().unwrap());
    let imu = format!("spibridge+serial://{}", sim.imu_pty.as_ref().unwrap());
    let mut child = Command::new(bin("ratectl"))
        .args([
            "run",
            "thesis",
            "--table",
            &table,
            "--imu",
            &imu,
            "--record",
            rec.to_str().unwrap(),
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let err = BufReader::new(child.stderr.take().unwrap());
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in err.lines().map_while(Result::ok) {
            eprintln!("ratectl: {line}");
            let _ = tx.send(line);
        }
    });
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let line = rx
            .recv_timeout(deadline.saturating_duration_since(Instant::now()))
            .expect("ratectl never reached step 34");
        if line.contains("step 34/87") {
            break;
        }
    }
    // Let the outer axis get up to speed (50 deg/s at step 34).
    std::thread::sleep(Duration::from_millis(100));
    child
}

fn acl(addr: &str, line: &str) -> String {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    s.write_all(format!("{line}\r\n").as_bytes()).unwrap();
    let mut r = BufReader::new(s);
    let mut reply = String::new();
    r.read_line(&mut reply).unwrap();
    reply.trim_end().to_string()
}

fn rates(addr: &str) -> Vec<f64> {
    (1..=3)
        .map(|a| acl(addr, &format!(":Read:Rate? {a}")).parse().unwrap())
        .collect()
}

fn signal(child: &Child, sig: &str) {
    let ok = Command::new("kill")
        .args([sig, &child.id().to_string()])
        .status()
        .unwrap()
        .success();
    assert!(ok, "kill {sig} failed");
}

fn assert_stopped_by_ratectl(sig: &str) {
    let dir = tempfile::tempdir().unwrap();
    let sim = Sim::start(&["--seed", "3", "--time-scale", "20", "--acl-tcp", "127.0.0.1:0"]);
    let rec = dir.path().join("r.mcap");
    let mut child = start_run(&sim, &rec);
    let tcp = sim.acl_tcp.clone().unwrap();
    let moving = rates(&tcp);
    assert!(
        moving.iter().any(|r| r.abs() > 1.0),
        "the table should be turning before the signal: {moving:?}"
    );
    signal(&child, sig);
    let status = child.wait().unwrap();
    assert_eq!(status.code(), Some(130), "exit status after {sig}");
    // ratectl waited for rest before exiting: no delay needed here.
    assert_eq!(rates(&tcp), vec![0.0, 0.0, 0.0]);
    for a in 1..=3 {
        assert_eq!(acl(&tcp, &format!(":Interlock? {a}")), "Open");
    }
    let r = ratectl_recordings::read(&rec).expect("the interrupted recording is readable");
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
    let mut child = start_run(&sim, &dir.path().join("r.mcap"));
    let tcp = sim.acl_tcp.clone().unwrap();
    signal(&child, "-KILL");
    child.wait().unwrap();
    // Do not talk to the table (that would feed the watchdog) until it has had time to expire and brake:
    // 500 ms of watchdog, then 50 deg/s at 100 deg/s² is 0.5 s of simulated time.
    std::thread::sleep(Duration::from_millis(1500));
    assert_eq!(rates(&tcp), vec![0.0, 0.0, 0.0]);
    let err = acl(&tcp, ":Query:Error?");
    assert!(err.starts_with("301,"), "{err}");
}
