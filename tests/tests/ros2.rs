//! The IMU from a ROS 2 topic (`--imu ros2:///imu?domain=D`), published by Eclipse Cyclone DDS (the
//! `cyclonedds` Python package, tests/ros2/relay.py): the simulator's samples re-published as
//! `sensor_msgs/msg/Imu`, the table on the simulator's ACL. The thesis procedure recovers the truth, every
//! message published while ratectl listened is recorded with its values, and what a publisher can get wrong
//! gives a clear error or a count.

use ratectl_tests::{assert_at_rest_and_open, assert_within_5_sigma, json_stdout, read_recording, Ratectl, Sim};
use serde_json::Value;
use std::path::Path;
use std::process::{Child, Command};

/// The simulated IMU's rate: a quarter of the thesis IMU's, so that a Python publisher keeps up with the
/// simulator at ten times real time on a loaded machine.
const RATE_HZ: f64 = 250.0;

fn relay_script() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("ros2/relay.py")
}

/// A DDS domain of this test's own, so that tests running at once do not hear each other.
fn domain(k: u32) -> u32 {
    20 + (std::process::id() % 50) * 4 + k
}

fn sim(dir: &Path, time_scale: &str) -> Sim {
    let profile = dir.join("imu-250hz.toml");
    std::fs::write(&profile, format!("sample_rate_hz = {RATE_HZ}\n")).unwrap();
    Sim::start(&[
        "--seed",
        "3",
        "--profile",
        profile.to_str().unwrap(),
        "--time-scale",
        time_scale,
        "--acl-tcp",
        "127.0.0.1:0",
        "--imu-tcp",
        "127.0.0.1:0",
        "--no-pty",
    ])
}

/// Starts the Cyclone DDS publisher on `sim`'s IMU stream.
fn relay(sim: &Sim, domain: u32, log: &Path, faults: &[&str]) -> Child {
    let ok = Command::new("python3")
        .args(["-c", "import cyclonedds.domain"])
        .status()
        .is_ok_and(|s| s.success());
    assert!(
        ok,
        "the cyclonedds Python package is missing (tests/run.sh installs it)"
    );
    Command::new("python3")
        .arg(relay_script())
        .args(["--imu-tcp", sim.imu_tcp.as_deref().unwrap()])
        .args(["--domain", &domain.to_string(), "--rate-hz", &RATE_HZ.to_string()])
        .args(["--log", log.to_str().unwrap()])
        .args(faults)
        .spawn()
        .expect("python3")
}

fn table(sim: &Sim) -> String {
    format!("acl+tcp://{}", sim.acl_tcp.as_deref().unwrap())
}

/// The published messages, in the order sent: (stamp ns, rad/s, m/s²).
fn published(log: &Path) -> Vec<(i64, [f64; 3], [f64; 3])> {
    std::fs::read_to_string(log)
        .unwrap()
        .lines()
        .map(|l| {
            let v: Value = serde_json::from_str(l).unwrap();
            let three = |k: &str| -> [f64; 3] {
                let a = v[k].as_array().unwrap();
                [0, 1, 2].map(|i| a[i].as_f64().unwrap())
            };
            let t = v["sec"].as_i64().unwrap() * 1_000_000_000 + v["nanosec"].as_i64().unwrap();
            (t, three("w"), three("a"))
        })
        .collect()
}

#[test]
fn thesis_from_a_cyclone_dds_publisher_recovers_the_truth_and_records_every_message() {
    let dir = tempfile::tempdir().unwrap();
    let sim = sim(dir.path(), "10");
    let d = domain(0);
    let log = dir.path().join("published.jsonl");
    let mut relay = relay(&sim, d, &log, &[]);
    let rec = dir.path().join("ros2.mcap");
    let imu = format!("ros2:///imu?domain={d}&rate_hz={RATE_HZ}");
    let out = Ratectl::new(["run", "thesis", "--table", &table(&sim), "--imu", &imu])
        .args(["--record", rec.to_str().unwrap(), "--json", "--no-progress"])
        .output();
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "the run failed:\n{stderr}");
    let doc = json_stdout(&out);
    assert_within_5_sigma(&doc, &sim.truth);
    assert!(stderr.contains(", 0 gaps (0 samples missing)"), "{stderr}");
    assert_at_rest_and_open(sim.acl_tcp.as_deref().unwrap());
    // The relay ends with the simulator's stream, its log complete.
    drop(sim);
    assert!(relay.wait().unwrap().success(), "the relay failed");

    let r = read_recording(&rec).unwrap();
    let published = published(&log);
    // ratectl's sample 0 is the first message it heard: find it among those published.
    let first = &r.imu[0];
    let k0 = published
        .iter()
        .position(|(_, w, a)| {
            // The one edge conversion: rad/s in, deg/s inside (and back to rad/s in the recording).
            w.map(f64::to_degrees) == first.gyro_dps && a.map(|x| x / 9.80665) == first.accel_g
        })
        .expect("the first recorded sample is none of the published ones");
    assert!(r.imu.len() as f64 >= 87.0 * 3.0 * RATE_HZ, "{} samples", r.imu.len());
    assert!(k0 + r.imu.len() <= published.len(), "more recorded than published");
    let t0 = published[k0].0;
    for (k, s) in r.imu.iter().enumerate() {
        let (t, w, a) = &published[k0 + k];
        // Every message in order, none lost: its counter is its stamp's, its values its own.
        assert_eq!(s.counter as usize, k, "sample {k}");
        assert_eq!(
            ((t - t0) as f64 * RATE_HZ / 1e9).round() as u64,
            s.counter,
            "sample {k}'s stamp"
        );
        assert_eq!(s.gyro_dps, w.map(f64::to_degrees), "sample {k}'s rates");
        assert_eq!(s.accel_g, a.map(|x| x / 9.80665), "sample {k}'s accelerations");
    }
    // Those published after ratectl stopped listening are the only ones missing.
    let after = published.len() - k0 - r.imu.len();
    assert!(
        (after as f64) < 20.0 * RATE_HZ,
        "{after} published messages after the run's last"
    );
}

#[test]
fn what_a_publisher_gets_wrong_is_named_or_counted() {
    let dir = tempfile::tempdir().unwrap();
    let sim = sim(dir.path(), "5");
    let table = table(&sim);
    let rec = dir.path().join("run.mcap");
    let run = |imu: &str, procedure: &str| {
        Ratectl::new(["run", procedure, "--table", &table, "--imu", imu, "--no-progress"])
            .args(["--record", rec.to_str().unwrap()])
            .output()
    };
    let fails = |out: &std::process::Output, needles: &[&str]| {
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "it succeeded:\n{stderr}");
        for n in needles {
            assert!(stderr.contains(n), "stderr lacks {n:?}:\n{stderr}");
        }
    };

    // No publisher at all.
    let d = domain(1);
    fails(
        &run(&format!("ros2:///imu?domain={d}&wait_s=2"), "six-position"),
        &[&format!(
            "ROS 2 topic `/imu` (domain {d}): no message within 2.0 s: no publisher"
        )],
    );

    // A publisher of another type on the topic.
    let log = dir.path().join("wrong.jsonl");
    let mut wrong = relay(&sim, d, &log, &["--wrong-type"]);
    fails(
        &run(&format!("ros2:///imu?domain={d}&wait_s=8"), "six-position"),
        &["it carries std_msgs/msg/Float64, not sensor_msgs/msg/Imu"],
    );
    let _ = wrong.kill();
    let _ = wrong.wait();
    assert_at_rest_and_open(sim.acl_tcp.as_deref().unwrap());

    // Stamps that go back and NaN rates: dropped, counted, and the run goes on.
    let d = domain(2);
    let log = dir.path().join("faulty.jsonl");
    let mut faulty = relay(&sim, d, &log, &["--swap-every", "1500", "--nan-every", "2101"]);
    let out = run(&format!("ros2:///imu?domain={d}&rate_hz={RATE_HZ}"), "six-position");
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{stderr}");
    let figure = |what: &str| -> u64 {
        let line = stderr
            .lines()
            .find(|l| l.contains(what))
            .unwrap_or_else(|| panic!("{what}: {stderr}"));
        let before = line.split(what).next().unwrap();
        before.split_whitespace().last().unwrap().parse().unwrap()
    };
    let dropped = figure(" frames dropped as unusable");
    let gaps = figure(" gaps (");
    // Each swap is a gap (the later message first) and a stamp that went back; each NaN a message dropped,
    // a gap where it was.
    assert!(dropped >= 2 && gaps >= 2, "{dropped} dropped, {gaps} gaps:\n{stderr}");
    let _ = faulty.kill();
    let _ = faulty.wait();

    // The publisher goes away mid-run: a lost link, the table brought to rest.
    let d = domain(3);
    let log = dir.path().join("stops.jsonl");
    let mut stops = relay(&sim, d, &log, &["--stop-after", "10000"]);
    let out = run(&format!("ros2:///imu?domain={d}&rate_hz={RATE_HZ}"), "thesis");
    let _ = stops.wait();
    fails(&out, &["the table is at rest", "IMU"]);
    assert_at_rest_and_open(sim.acl_tcp.as_deref().unwrap());
}
