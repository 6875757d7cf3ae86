//! The Actidyn and Ideal Aerosmith tables end to end: `sim-table --table-protocol actidyn|aerosmith` as its
//! own process, ratectl (or its drivers) on the simulator's pty and TCP link. The tests read the simulated
//! table back with clients of their own, written from the protocols' descriptions, not with the drivers.

use ratectl_tests::{aerosmith, json_stdout, ratectl, Running, Sim};
use std::io::{Read, Write};
use std::time::{Duration, Instant};

/// One Actidyn exchange on a fresh TCP connection: `line` and, when it holds a query, the reply line.
fn actidyn(addr: &str, line: &str) -> std::io::Result<String> {
    let mut s = std::net::TcpStream::connect(addr)?;
    s.set_read_timeout(Some(Duration::from_secs(5)))?;
    s.write_all(format!("{line}\n").as_bytes())?;
    if !line.contains('?') {
        return Ok(String::new());
    }
    let mut reply = Vec::new();
    let mut b = [0u8; 1];
    while reply.last() != Some(&b'\n') {
        s.read_exact(&mut b)?;
        reply.push(b[0]);
    }
    Ok(String::from_utf8_lossy(&reply).trim().to_string())
}

/// The values of an Actidyn query reply (`" 3, a, b, c"`), checked against its count.
fn values(reply: &str) -> Vec<String> {
    let mut f = reply.split(',').map(|s| s.trim().to_string());
    let n: usize = f
        .next()
        .unwrap()
        .parse()
        .unwrap_or_else(|_| panic!("no count in `{reply}`"));
    let v: Vec<String> = f.collect();
    assert_eq!(v.len(), n, "{reply}");
    v
}

/// The rates of every axis, deg/s, read over Actidyn TCP once the link is free (the simulator serves one
/// client at a time; a connection waits in the backlog).
fn actidyn_rates(addr: &str) -> Vec<f64> {
    let v = values(&actidyn(addr, "PRV &,?").unwrap());
    v.chunks(3).map(|c| c[1].parse().unwrap()).collect()
}

/// After ratectl: every axis at rest and servo off, and remote control handed back (`LOC 0`, which a
/// guardian sends last, on a link the simulator reads every few milliseconds: within a second).
fn assert_actidyn_left_at_rest(addr: &str) {
    assert_eq!(actidyn_rates(addr), vec![0.0; 3]);
    assert_eq!(values(&actidyn(addr, "MOD &,?").unwrap()), ["OFF", "OFF", "OFF"]);
    let t0 = Instant::now();
    while values(&actidyn(addr, "RMT 0,?").unwrap()) != ["0"] {
        assert!(
            t0.elapsed() < Duration::from_secs(1),
            "remote control was not handed back"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn actidyn_sim(seed: &str, time_scale: &str) -> Sim {
    Sim::start(&[
        "--table-protocol",
        "actidyn",
        "--seed",
        seed,
        "--time-scale",
        time_scale,
        "--acl-tcp",
        "127.0.0.1:0",
        "--imu-tcp",
        "127.0.0.1:0",
    ])
}

/// `ratectl run thesis` on an Actidyn simulator, its links chosen by `links` from the simulator's: the fit
/// recovers the truth, the table identified itself, and it is left at rest.
fn thesis_on_actidyn(links: impl Fn(&Sim) -> (String, String)) {
    let dir = tempfile::tempdir().unwrap();
    let sim = actidyn_sim("11", "100");
    let rec = dir.path().join("thesis.mcap");
    let (table, imu) = links(&sim);
    let out = ratectl(&[
        "run",
        "thesis",
        "--record",
        rec.to_str().unwrap(),
        "--json",
        "--table",
        &table,
        "--imu",
        &imu,
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(
        stderr.contains("Actidyn controller, 3 axis(es)"),
        "the table's identification:\n{stderr}"
    );
    ratectl_tests::assert_recovers_truth(&json_stdout(&out), &sim.truth);
    assert_actidyn_left_at_rest(sim.acl_tcp.as_ref().unwrap());
}

/// The thesis on an Actidyn table over its pty: the same fit as on the ACUTROL (the seed is the ACL pty
/// test's).
#[test]
fn thesis_on_actidyn_over_pty_recovers_the_truth() {
    thesis_on_actidyn(|sim| {
        (
            format!("actidyn+serial://{}", sim.acl_pty.as_ref().unwrap()),
            format!("spibridge+serial://{}", sim.imu_pty.as_ref().unwrap()),
        )
    });
}

/// The thesis on an Actidyn table over TCP, the login in the URI.
#[test]
fn thesis_on_actidyn_over_tcp_recovers_the_truth() {
    thesis_on_actidyn(|sim| {
        (
            format!("actidyn+tcp://{}?user=2&code=4321", sim.acl_tcp.as_ref().unwrap()),
            format!("spibridge+tcp://{}", sim.imu_tcp.as_ref().unwrap()),
        )
    });
}

/// A wrong login is refused before anything moves, naming the table and what is wrong.
#[test]
fn a_wrong_actidyn_login_is_refused_by_name() {
    let sim = actidyn_sim("3", "20");
    let table = format!("actidyn+tcp://{}?code=9999", sim.acl_tcp.as_ref().unwrap());
    let imu = format!("spibridge+serial://{}", sim.imu_pty.as_ref().unwrap());
    let out = ratectl(&["run", "six-position", "--table", &table, "--imu", &imu]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains("did not log in user level 1"), "{stderr}");
    assert_eq!(
        values(&actidyn(sim.acl_tcp.as_ref().unwrap(), "MOD &,?").unwrap()),
        ["OFF", "OFF", "OFF"]
    );
}

/// Step 37 of the thesis turns the outer axis at +200 deg/s.
const STEP: &str = "step 37/87";

/// ratectl on an Actidyn simulator's pty (or TCP), in the 200 deg/s step, with or without its guardian.
fn start_turning(sim: &Sim, dir: &std::path::Path, guardian: bool, tcp: bool) -> Running {
    let cfg = dir.join("station.toml");
    std::fs::write(&cfg, format!("[table]\nwatchdog_ms = 0\nguardian = {guardian}\n")).unwrap();
    let rec = dir.join("r.mcap");
    let table = if tcp {
        format!("actidyn+tcp://{}", sim.acl_tcp.as_ref().unwrap())
    } else {
        format!("actidyn+serial://{}", sim.acl_pty.as_ref().unwrap())
    };
    let imu = format!("spibridge+serial://{}", sim.imu_pty.as_ref().unwrap());
    let run = Running::spawn(&[
        "--config",
        cfg.to_str().unwrap(),
        "run",
        "thesis",
        "--record",
        rec.to_str().unwrap(),
        "--table",
        &table,
        "--imu",
        &imu,
    ]);
    run.wait_for(STEP);
    run
}

fn wait_turning(addr: &str) {
    let t0 = Instant::now();
    while actidyn_rates(addr)[2].abs() < 199.0 {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "the table never reached 200 deg/s"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Polls until every axis reads rest; returns how long that took since `from`.
fn at_rest_within(addr: &str, from: Instant, within: Duration) -> Duration {
    loop {
        if let Ok(r) = actidyn(addr, "PRV &,?") {
            if values(&r).chunks(3).all(|c| c[1] == "0") {
                return from.elapsed();
            }
        }
        assert!(
            from.elapsed() < within,
            "the table still turns {:?} after",
            from.elapsed()
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Actidyn has no host watchdog that ratectl knows of: a killed ratectl is stopped by its guardian, which
/// speaks Actidyn on the pty it shares. Without the guardian the table keeps turning.
#[test]
fn a_killed_controller_on_an_actidyn_table_is_stopped_by_its_guardian() {
    let dir = tempfile::tempdir().unwrap();
    let sim = actidyn_sim("3", "20");
    let tcp = sim.acl_tcp.clone().unwrap();
    let run = start_turning(&sim, dir.path(), true, false);
    wait_turning(&tcp);
    let killed = Instant::now();
    run.signal("-KILL");
    let took = at_rest_within(&tcp, killed, Duration::from_secs(2));
    eprintln!("Actidyn, kill -9 on the pty: at rest {took:?} after");
    let (_, stderr) = run.finish();
    assert!(stderr.contains("exited without dismissing its guardian"), "{stderr}");
    assert_actidyn_left_at_rest(&tcp);

    let sim = actidyn_sim("3", "20");
    let tcp = sim.acl_tcp.clone().unwrap();
    let run = start_turning(&sim, dir.path(), false, false);
    wait_turning(&tcp);
    run.signal("-KILL");
    run.finish();
    std::thread::sleep(Duration::from_secs(1));
    let rates = actidyn_rates(&tcp);
    assert!(rates[2].abs() > 199.0, "nothing should have stopped it: {rates:?}");
}

/// Over TCP the guardian holds the connection: the test's client gets the simulator once it let go.
#[test]
fn a_killed_controller_on_an_actidyn_tcp_link_is_stopped_by_its_guardian() {
    let dir = tempfile::tempdir().unwrap();
    let sim = actidyn_sim("3", "20");
    let tcp = sim.acl_tcp.clone().unwrap();
    let run = start_turning(&sim, dir.path(), true, true);
    std::thread::sleep(Duration::from_millis(300));
    let killed = Instant::now();
    run.signal("-KILL");
    let took = at_rest_within(&tcp, killed, Duration::from_secs(3));
    eprintln!("Actidyn, kill -9 on TCP: at rest {took:?} after");
    let (_, stderr) = run.finish();
    assert!(stderr.contains("exited without dismissing its guardian"), "{stderr}");
    assert_actidyn_left_at_rest(&tcp);
}

/// The simulator refuses what it cannot be: an Ideal Aerosmith table of three axes, an unknown controller.
#[test]
fn aerosmith_with_more_axes_is_refused_by_the_simulator() {
    let out = std::process::Command::new(ratectl_tests::bin("sim-table"))
        .args(["--table-protocol", "aerosmith", "--axes", "3", "--no-pty"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("drives one axis"), "{stderr}");
    let out = std::process::Command::new(ratectl_tests::bin("sim-table"))
        .args(["--table-protocol", "heidenhain", "--no-pty"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && stderr.contains("unknown table protocol `heidenhain`"),
        "{stderr}"
    );
}

/// The Ideal Aerosmith driver on the simulator's pty and TCP link, through the URI factory: a jog and a
/// move reach the table (read back with the test's own client), and the stop brings it to rest.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_aerosmith_driver_jogs_moves_and_stops_the_simulated_table() {
    use ratectl_drivers::table::{AxisSel, LimitMode, Mode};
    let sim = Sim::start(&[
        "--table-protocol",
        "aerosmith",
        "--time-scale",
        "10",
        "--acl-tcp",
        "127.0.0.1:0",
    ]);
    let tcp = sim.acl_tcp.clone().unwrap();
    for uri in [
        format!("aerosmith+serial://{}", sim.acl_pty.as_ref().unwrap()),
        format!("aerosmith+tcp://{tcp}"),
    ] {
        let over_tcp = uri.starts_with("aerosmith+tcp");
        let mut t = ratectl_drivers::open_table(&uri, Duration::from_secs(2)).await.unwrap();
        assert!(t
            .identify()
            .await
            .unwrap()
            .starts_with("Ideal Aerosmith controller, 1 axis"));
        t.set_rate_limit(LimitMode::Position, AxisSel::All, 90.0).await.unwrap();
        t.set_accel_limit(LimitMode::Position, AxisSel::All, 180.0)
            .await
            .unwrap();
        t.set_accel_limit(LimitMode::Rate, AxisSel::All, 60.0).await.unwrap();
        t.set_interlock(AxisSel::All, true).await.unwrap();
        t.set_mode(AxisSel::One(1), Mode::Rate).await.unwrap();
        t.demand_rate(1, 30.0).await.unwrap();
        let t0 = Instant::now();
        loop {
            let st = t.read_state().await.unwrap();
            if st[0].rate_dps == 30.0 {
                assert_eq!(st[0].mode, Mode::Rate);
                break;
            }
            assert!(t0.elapsed() < Duration::from_secs(5), "never reached 30 deg/s: {st:?}");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        if !over_tcp {
            assert_eq!(aerosmith(&tcp, "PVE"), "30", "the simulator's own reading");
        }
        t.set_mode(AxisSel::One(1), Mode::Position).await.unwrap();
        t.demand_position(1, -90.0).await.unwrap();
        let t0 = Instant::now();
        loop {
            let st = t.read_state().await.unwrap();
            if st[0].position_deg == -90.0 && st[0].rate_dps == 0.0 {
                break;
            }
            assert!(t0.elapsed() < Duration::from_secs(10), "never reached -90 deg: {st:?}");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        t.demand_rate(1, -45.0).await.unwrap();
        t.set_interlock(AxisSel::All, false).await.unwrap();
        wait_at_rest(t.as_mut()).await;
        // An axis the table has not is refused, naming it.
        let e = t.demand_rate(2, 1.0).await.unwrap_err().to_string();
        assert!(e.contains("one axis, axis 1"), "{e}");
        drop(t);
        assert_eq!(aerosmith(&tcp, "PVE"), "0");
        let sta: u32 = aerosmith(&tcp, "STA").parse().unwrap();
        assert_eq!(sta & 2, 0, "not moving: status {sta}");
    }
}

/// Polls the driver until the axis is at rest (the stop brakes it), at most 5 s.
async fn wait_at_rest(t: &mut dyn ratectl_drivers::Table) {
    let t0 = Instant::now();
    while t.read_state().await.unwrap()[0].rate_dps != 0.0 {
        assert!(
            t0.elapsed() < Duration::from_secs(5),
            "the stop did not bring the axis to rest"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// Bad input on the Ideal Aerosmith link: a refused command is an error naming the command and the reply;
/// a link that closes is said so, not a hang.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_aerosmith_driver_names_refusals_and_a_closed_link() {
    let mut sim = Sim::start(&["--table-protocol", "aerosmith", "--no-pty", "--acl-tcp", "127.0.0.1:0"]);
    let uri = format!("aerosmith+tcp://{}", sim.acl_tcp.as_ref().unwrap());
    let mut t = ratectl_drivers::open_table(&uri, Duration::from_secs(2)).await.unwrap();
    // Beyond the simulated table's absolute rate limit (500 deg/s): its own refusal.
    let e = t.demand_rate(1, 900.0).await.unwrap_err().to_string();
    assert!(e.contains("refused `JOG900`") && e.contains("BEYOND ABSOLUTE"), "{e}");
    sim.child.kill().unwrap();
    sim.child.wait().unwrap();
    let e = t.read_state().await.unwrap_err().to_string();
    assert!(e.contains("closed") || e.contains("I/O"), "{e}");
    let e = ratectl_drivers::open_table("aerosmith+tcp://127.0.0.1", Duration::from_secs(1))
        .await
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("missing port"), "{e}");
}

/// A procedure a single-axis table can do: positions and a 200 deg/s rate on the outer (vertical) gimbal
/// axis, which is the table's one axis; the inner axes stay at 0°.
const SINGLE_AXIS: &str = r#"
name = "single-axis-check"
sample_rate_hz = 1000
dwell_samples = 2000
analysis = "noise"

[[step]]
label = "home"
position_deg = [0, 0, 0]

[[step]]
label = "quarter turn"
position_deg = [0, 0, 90]

[[step]]
label = "spin +200"
position_deg = [0, 0, 0]
rate_dps = 200
rate_axis = 3
dwell_samples = 40000

[[step]]
label = "half turn"
position_deg = [0, 0, 180]
"#;

fn aerosmith_sim() -> Sim {
    Sim::start(&[
        "--table-protocol",
        "aerosmith",
        "--seed",
        "5",
        "--time-scale",
        "20",
        "--acl-tcp",
        "127.0.0.1:0",
    ])
}

/// The Ideal Aerosmith table at rest, servo holding, read with the test's own client.
fn assert_aerosmith_at_rest(addr: &str) {
    assert_eq!(aerosmith(addr, "PVE"), "0");
    let sta: u32 = aerosmith(addr, "STA").parse().unwrap();
    assert_eq!(sta & 2, 0, "moving: status {sta}");
}

/// A single-axis procedure runs end to end on the Ideal Aerosmith simulator, over its pty and over TCP:
/// every step in the recording, the table where the last step put it, and at rest.
#[test]
fn a_single_axis_procedure_runs_on_the_aerosmith_table() {
    let dir = tempfile::tempdir().unwrap();
    let proc_path = dir.path().join("single-axis.toml");
    std::fs::write(&proc_path, SINGLE_AXIS).unwrap();
    for tcp in [false, true] {
        let sim = aerosmith_sim();
        let addr = sim.acl_tcp.clone().unwrap();
        let table = if tcp {
            format!("aerosmith+tcp://{addr}")
        } else {
            format!("aerosmith+serial://{}", sim.acl_pty.as_ref().unwrap())
        };
        let rec = dir.path().join(format!("r-{tcp}.mcap"));
        let imu = format!("spibridge+serial://{}", sim.imu_pty.as_ref().unwrap());
        let out = ratectl(&[
            "run",
            proc_path.to_str().unwrap(),
            "--record",
            rec.to_str().unwrap(),
            "--table",
            &table,
            "--imu",
            &imu,
        ]);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{stderr}");
        assert!(
            stderr.contains("the table has 1 axis(es)") && stderr.contains("step 4/4: half turn"),
            "{stderr}"
        );
        let r = ratectl_tests::read_recording(&rec).unwrap();
        let dwells = r
            .events
            .iter()
            .filter(|(_, e)| e.event == ratectl_recordings::EventKind::DwellEnd)
            .count();
        assert_eq!(dwells, 4, "every step's dwell recorded");
        assert_eq!(aerosmith(&addr, "PPO"), "180", "where the last step put the table");
        assert_aerosmith_at_rest(&addr);
    }
}

/// A procedure that needs axes a single-axis table has not, on a station without a cube fixture, is refused
/// before anything moves, naming the re-mounts it would need.
#[test]
fn six_position_on_a_single_axis_table_is_refused_before_anything_moves() {
    let sim = aerosmith_sim();
    let addr = sim.acl_tcp.clone().unwrap();
    let table = format!("aerosmith+serial://{}", sim.acl_pty.as_ref().unwrap());
    let imu = format!("spibridge+serial://{}", sim.imu_pty.as_ref().unwrap());
    let out = ratectl(&["run", "six-position", "--table", &table, "--imu", &imu]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains("'six-position' on this 1-axis table re-mounts the IMU by hand 5 time(s), first before step 4")
            && stderr.contains("[cube]"),
        "{stderr}"
    );
    assert!(!stderr.contains("guardian started"), "{stderr}");
    assert_eq!(aerosmith(&addr, "STA"), "0", "the servo was never turned on");
    assert_eq!(aerosmith(&addr, "PPO"), "0");
}

/// The Ideal Aerosmith has no host watchdog ratectl knows of: a killed ratectl is stopped by its guardian
/// in the table's 200 deg/s step. Without the guardian the table keeps turning.
#[test]
fn a_killed_controller_on_an_aerosmith_table_is_stopped_by_its_guardian() {
    let dir = tempfile::tempdir().unwrap();
    let proc_path = dir.path().join("single-axis.toml");
    std::fs::write(&proc_path, SINGLE_AXIS).unwrap();
    for guardian in [true, false] {
        let sim = aerosmith_sim();
        let addr = sim.acl_tcp.clone().unwrap();
        let cfg = dir.path().join("station.toml");
        std::fs::write(&cfg, format!("[table]\nwatchdog_ms = 0\nguardian = {guardian}\n")).unwrap();
        let rec = dir.path().join(format!("k-{guardian}.mcap"));
        let table = format!("aerosmith+serial://{}", sim.acl_pty.as_ref().unwrap());
        let imu = format!("spibridge+serial://{}", sim.imu_pty.as_ref().unwrap());
        let run = Running::spawn(&[
            "--config",
            cfg.to_str().unwrap(),
            "run",
            proc_path.to_str().unwrap(),
            "--record",
            rec.to_str().unwrap(),
            "--table",
            &table,
            "--imu",
            &imu,
        ]);
        run.wait_for("step 3/4: spin +200");
        let t0 = Instant::now();
        while aerosmith(&addr, "PVE") != "200" {
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "the table never reached 200 deg/s"
            );
            std::thread::sleep(Duration::from_millis(5));
        }
        let killed = Instant::now();
        run.signal("-KILL");
        let (_, stderr) = run.finish();
        if guardian {
            while aerosmith(&addr, "PVE") != "0" {
                assert!(killed.elapsed() < Duration::from_secs(2), "the table still turns");
                std::thread::sleep(Duration::from_millis(10));
            }
            eprintln!("Aerosmith, kill -9 on the pty: at rest {:?} after", killed.elapsed());
            assert!(stderr.contains("exited without dismissing its guardian"), "{stderr}");
            assert_aerosmith_at_rest(&addr);
        } else {
            std::thread::sleep(Duration::from_secs(1));
            assert_eq!(aerosmith(&addr, "PVE"), "200", "nothing should have stopped it");
        }
    }
}

/// The same single-axis procedure on an ACUTROL of one axis (`sim-table --axes 1`): ratectl learns the count
/// from `:Query:System?` and reads only the axis the table has.
#[test]
fn a_single_axis_procedure_runs_on_a_one_axis_acutrol() {
    let dir = tempfile::tempdir().unwrap();
    let proc_path = dir.path().join("single-axis.toml");
    std::fs::write(&proc_path, SINGLE_AXIS).unwrap();
    let sim = Sim::start(&[
        "--axes",
        "1",
        "--seed",
        "5",
        "--time-scale",
        "20",
        "--acl-tcp",
        "127.0.0.1:0",
    ]);
    let addr = sim.acl_tcp.clone().unwrap();
    assert_eq!(ratectl_tests::acl(&addr, ":Query:System?"), "1,1,1");
    let out = ratectl(&ratectl_tests::with_links(
        &[
            "run",
            proc_path.to_str().unwrap(),
            "--record",
            dir.path().join("r.mcap").to_str().unwrap(),
        ],
        &sim.pty_links(),
    ));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("the table has 1 axis(es)"), "{stderr}");
    assert_eq!(ratectl_tests::acl(&addr, ":Read:Position? 1"), "180");
    assert!(
        ratectl_tests::acl(&addr, ":Read:Position? 2").starts_with("ERR 102"),
        "axis 2 is not there"
    );
    assert_eq!(ratectl_tests::acl(&addr, ":Read:Rate? 1"), "0");
    assert_eq!(ratectl_tests::acl(&addr, ":Interlock? 1"), "Open");
}

/// `run --sim` takes the simulator's controller and axis count too: the single-axis procedure on an
/// in-process Ideal Aerosmith, and an Actidyn of two axes refusing what it cannot turn.
#[test]
fn the_in_process_simulator_is_any_of_the_controllers() {
    let dir = tempfile::tempdir().unwrap();
    let proc_path = dir.path().join("single-axis.toml");
    std::fs::write(
        &proc_path,
        SINGLE_AXIS.replace("dwell_samples = 40000", "dwell_samples = 4000"),
    )
    .unwrap();
    let rec = dir.path().join("r.mcap");
    let out = ratectl(&[
        "run",
        proc_path.to_str().unwrap(),
        "--sim",
        "--sim-table-protocol",
        "aerosmith",
        "--time-scale",
        "20",
        "--record",
        rec.to_str().unwrap(),
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("table: Ideal Aerosmith controller, 1 axis"), "{stderr}");
    let out = ratectl(&[
        "run",
        "six-position",
        "--sim",
        "--sim-table-protocol",
        "actidyn",
        "--sim-axes",
        "2",
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(
        stderr.contains("on this 2-axis table re-mounts the IMU by hand") && stderr.contains("[cube]"),
        "{stderr}"
    );
}
