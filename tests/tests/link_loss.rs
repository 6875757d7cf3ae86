//! Losing a link mid-run leaves no table moving. Each link runs through a TCP proxy that the test cuts:
//! the IMU link (ratectl stops the table itself and exits non-zero) and the table link (ratectl cannot
//! reach the table any more; the table's host watchdog, which ratectl armed, stops it).

use ratectl_tests::{acl, table_rates, Running, Sim};
use std::io::{Read, Write};
use std::net::{Shutdown, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// A one-connection TCP proxy to `target` that can be cut.
struct Proxy {
    addr: String,
    cut: Arc<AtomicBool>,
    streams: Arc<Mutex<Vec<TcpStream>>>,
}

impl Proxy {
    fn start(target: String) -> Proxy {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = listener.local_addr().unwrap().to_string();
        let cut = Arc::new(AtomicBool::new(false));
        let streams = Arc::new(Mutex::new(Vec::new()));
        let (c, s) = (cut.clone(), streams.clone());
        std::thread::spawn(move || {
            let Ok((client, _)) = listener.accept() else { return };
            let server = TcpStream::connect(&target).unwrap();
            s.lock()
                .unwrap()
                .extend([client.try_clone().unwrap(), server.try_clone().unwrap()]);
            for (mut from, mut to) in [
                (client.try_clone().unwrap(), server.try_clone().unwrap()),
                (server, client),
            ] {
                let c = c.clone();
                std::thread::spawn(move || {
                    let mut buf = [0u8; 65536];
                    while let Ok(n) = from.read(&mut buf) {
                        if n == 0 || c.load(Ordering::SeqCst) || to.write_all(&buf[..n]).is_err() {
                            break;
                        }
                    }
                });
            }
        });
        Proxy { addr, cut, streams }
    }

    fn cut(&self) {
        self.cut.store(true, Ordering::SeqCst);
        for s in self.streams.lock().unwrap().iter() {
            let _ = s.shutdown(Shutdown::Both);
        }
    }
}

/// Runs the thesis with the table over `table` and the IMU over `imu`, cuts the proxy at step 34, and
/// returns ratectl's exit status and stderr.
fn run_and_cut(table: &str, imu: &str, cut: &Proxy) -> (std::process::ExitStatus, String) {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("r.mcap");
    let run = Running::spawn(&[
        "run",
        "thesis",
        "--table",
        table,
        "--imu",
        imu,
        "--record",
        rec.to_str().unwrap(),
    ]);
    run.wait_for("step 34/87");
    std::thread::sleep(Duration::from_millis(100));
    cut.cut();
    let out = run.finish();
    ratectl_tests::read_recording(&rec).expect("recording readable after the link loss");
    out
}

#[test]
fn imu_link_loss_stops_the_table_and_fails_the_run() {
    let sim = Sim::start(&[
        "--seed",
        "5",
        "--time-scale",
        "20",
        "--acl-tcp",
        "127.0.0.1:0",
        "--imu-tcp",
        "127.0.0.1:0",
    ]);
    let proxy = Proxy::start(sim.imu_tcp.clone().unwrap());
    let table = format!("acl+serial://{}", sim.acl_pty.as_ref().unwrap());
    let imu = format!("spibridge+tcp://{}", proxy.addr);
    let (status, log) = run_and_cut(&table, &imu, &proxy);
    assert_eq!(status.code(), Some(1), "{log}");
    assert!(log.contains("IMU stream"), "{log}");
    assert!(log.contains("the table is at rest with its interlocks open"), "{log}");
    let tcp = sim.acl_tcp.clone().unwrap();
    assert_eq!(table_rates(&tcp), vec![0.0, 0.0, 0.0]);
    assert_eq!(acl(&tcp, ":I? 3"), "Open");
}

#[test]
fn table_link_loss_is_caught_by_the_table_watchdog() {
    let sim = Sim::start(&["--seed", "5", "--time-scale", "20", "--acl-tcp", "127.0.0.1:0"]);
    let proxy = Proxy::start(sim.acl_tcp.clone().unwrap());
    let table = format!("acl+tcp://{}", proxy.addr);
    let imu = format!("spibridge+serial://{}", sim.imu_pty.as_ref().unwrap());
    let (status, log) = run_and_cut(&table, &imu, &proxy);
    assert_ne!(status.code(), Some(0), "{log}");
    assert!(
        log.contains("could NOT be brought to rest") && log.contains("host watchdog"),
        "{log}"
    );
    // Give the watchdog (500 ms) time to expire and the axes time to brake, without feeding it.
    std::thread::sleep(Duration::from_millis(1500));
    let tcp = sim.acl_tcp.clone().unwrap();
    assert_eq!(table_rates(&tcp), vec![0.0, 0.0, 0.0]);
    assert!(acl(&tcp, ":Query:Error?").starts_with("301,"));
}
