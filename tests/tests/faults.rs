//! Fault injection end to end: `sim-table --fault …` as its own process, `ratectl run` as its own process over
//! TCP, and for every fault what the controller does and what the recording holds afterwards.
//!
//! Every fault is placed at `at=close+N`: N IMU samples after ratectl first closes the interlocks, which lands
//! it on the same point of the run whatever the time scale and the machine's load. The procedure
//! (`tests/fixtures/fault-run.toml`) starts with a long rate step, so the faults land in its dwell (from about
//! close+2500 to close+22500 samples on an idle machine) while the table turns at 30 deg/s. A loaded machine
//! only delays the dwell (ratectl is late to command the step), so the faults sit late in it: close+16000
//! is still inside after 13000 samples (650 ms at time scale 20) of delay.

use ratectl_recordings::Recording;
use ratectl_tests::{assert_left_at_rest, read_mcap_py, table_rates, Sim};
use std::path::{Path, PathBuf};
use std::process::{Command, ExitStatus};
use std::time::{Duration, Instant};

/// Where the faults land: inside the first step's dwell.
const AT: &str = "close+16000";

fn procedure() -> String {
    concat!(env!("CARGO_MANIFEST_DIR"), "/fixtures/fault-run.toml").to_string()
}

fn fixture(name: &str) -> String {
    format!("{}/fixtures/{name}", env!("CARGO_MANIFEST_DIR"))
}

/// A simulator with `faults` (`--fault SPEC` each, or `--fault-script FILE` when one ends in `.toml`), both
/// links on TCP.
fn sim(faults: &[String]) -> Sim {
    let mut args = vec![
        "--seed",
        "11",
        "--time-scale",
        "20",
        "--no-pty",
        "--acl-tcp",
        "127.0.0.1:0",
        "--imu-tcp",
        "127.0.0.1:0",
    ];
    for f in faults {
        let opt = if f.ends_with(".toml") {
            "--fault-script"
        } else {
            "--fault"
        };
        args.extend([opt, f.as_str()]);
    }
    Sim::start(&args)
}

struct Outcome {
    status: ExitStatus,
    stderr: String,
    rec: PathBuf,
    _dir: tempfile::TempDir,
}

/// Runs the fault procedure on `sim` to the end.
fn run(sim: &Sim) -> Outcome {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("r.mcap");
    let procedure = procedure();
    let links = sim.tcp_links();
    let out = ratectl_tests::Ratectl::new(["run", &procedure, "--record", rec.to_str().unwrap()])
        .args(&links)
        .output();
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    Outcome {
        status: out.status,
        stderr,
        rec,
        _dir: dir,
    }
}

fn read(rec: &Path) -> Recording {
    let r = ratectl_tests::read_recording(rec).expect("the recording is readable");
    // The official Python readers too.
    read_mcap_py(rec);
    r
}

/// The events of `step` (0: run-level) as (event, sample, message).
fn events(r: &Recording, step: u32) -> Vec<(String, u64, String)> {
    r.events
        .iter()
        .filter(|(_, e)| e.step == step)
        .map(|(_, e)| (e.event.to_string(), e.sample, e.message.clone().unwrap_or_default()))
        .collect()
}

/// The gaps in the recorded IMU counters: (last sample before, first sample after).
fn counter_gaps(r: &Recording) -> Vec<(u64, u64)> {
    r.imu
        .windows(2)
        .filter(|w| w[1].counter != w[0].counter + 1)
        .map(|w| (w[0].counter, w[1].counter))
        .collect()
}

/// The `aborted` event's message; fails if there is none.
fn aborted(r: &Recording) -> String {
    r.events
        .iter()
        .find(|(_, e)| e.event == "aborted")
        .and_then(|(_, e)| e.message.clone())
        .expect("an `aborted` event in the recording")
}

/// One ACL exchange on a fresh connection, or `None` while the simulator refuses connections (an ACL drop).
fn try_acl(addr: &str, line: &str) -> Option<String> {
    ratectl_tests::try_acl(addr, line).ok()
}

/// The rate of axis 3 in the last table state recorded, deg/s.
fn last_recorded_rate3(r: &Recording) -> f64 {
    let (_, st) = r.table_states.last().expect("table states recorded");
    st["axes"][2]["rate_dps"]
        .as_f64()
        .unwrap_or_else(|| panic!("no rate in {st}"))
}

/// The run's IMU link counters as `ratectl run` logs them: (CRC errors, gaps, samples missing).
fn link_stats(stderr: &str) -> (u64, u64, u64) {
    let line = stderr
        .lines()
        .find(|l| l.contains("IMU link:"))
        .unwrap_or_else(|| panic!("no IMU link line:\n{stderr}"));
    let num_before = |what: &str| -> u64 {
        let i = line.find(what).unwrap_or_else(|| panic!("{what} in {line}"));
        line[..i]
            .split_whitespace()
            .last()
            .unwrap()
            .trim_start_matches('(')
            .parse()
            .unwrap()
    };
    (
        num_before(" CRC errors"),
        num_before(" gaps"),
        num_before(" samples missing"),
    )
}

/// An IMU burst in the dwell: the step is flagged and measured again, the run completes, and the recording
/// holds the flag, the gap where the frames were lost and a complete dwell after it.
fn assert_remeasured(fault: &str, missing: u64, crc_errors: u64) {
    let sim = sim(&[fault.to_string()]);
    let o = run(&sim);
    assert!(o.status.success(), "{}", o.stderr);
    assert_eq!(link_stats(&o.stderr), (crc_errors, 1, missing), "{}", o.stderr);
    let r = read(&o.rec);
    let gaps = counter_gaps(&r);
    assert_eq!(gaps.len(), 1, "{gaps:?}");
    let (before, after) = gaps[0];
    assert_eq!(after - before - 1, missing);
    let ev = events(&r, 1);
    let kinds: Vec<&str> = ev.iter().map(|e| e.0.as_str()).collect();
    let flag = ev
        .iter()
        .find(|e| e.0 == "step_flagged")
        .unwrap_or_else(|| panic!("step 1 not flagged: {kinds:?}"));
    assert!(flag.2.contains("IMU gap in the dwell"), "{flag:?}");
    assert_eq!(flag.1, after, "flagged at the first sample after the gap");
    // Two dwell starts: the one the gap cut short, and the re-measure after the gap, which completed.
    let starts: Vec<u64> = ev.iter().filter(|e| e.0 == "dwell_start").map(|e| e.1).collect();
    let ends: Vec<u64> = ev.iter().filter(|e| e.0 == "dwell_end").map(|e| e.1).collect();
    assert_eq!(starts.len(), 2, "{kinds:?}");
    assert!(starts[0] <= before && starts[1] > after, "{starts:?} around {gaps:?}");
    assert_eq!(ends.len(), 1);
    assert_eq!(ends[0] - starts[1] + 1, 20_000, "a whole dwell after the gap");
    // The other steps are untouched, and the run report counts the link's errors.
    for step in [2, 3] {
        assert!(!events(&r, step).iter().any(|e| e.0 == "step_flagged"), "step {step}");
    }
    let report = &r.attachments["run_report.json"];
    let s = report.to_string();
    assert!(
        s.contains(&format!("\"crc_errors\":{crc_errors}")) && s.contains(&format!("\"samples_missing\":{missing}")),
        "{s}"
    );
}

#[test]
fn imu_crc_burst_mid_dwell_is_flagged_and_the_step_measured_again() {
    assert_remeasured(&format!("imu-crc:at={AT},samples=25"), 25, 25);
}

#[test]
fn imu_frame_loss_mid_dwell_is_flagged_and_the_step_measured_again() {
    // From a fault script: the same spec, in a file.
    assert_remeasured(&fixture("faults-imu-drop.toml"), 40, 0);
}

#[test]
fn table_link_drop_fails_the_run_and_the_table_watchdog_stops_the_table() {
    // Connections are refused for 60000 samples (3 s at time scale 20) after the drop.
    let sim = sim(&[format!("acl-drop:at={AT},samples=60000")]);
    let t0 = Instant::now();
    let o = run(&sim);
    assert_eq!(o.status.code(), Some(1), "{}", o.stderr);
    assert!(
        o.stderr.contains("could NOT be brought to rest") && o.stderr.contains("host watchdog"),
        "{}",
        o.stderr
    );
    let r = read(&o.rec);
    assert!(aborted(&r).contains("table"), "{}", aborted(&r));
    assert!(
        (last_recorded_rate3(&r) - 30.0).abs() < 0.1,
        "the table was turning when the link dropped"
    );
    // A fresh client, once the simulator accepts again: the watchdog stopped the table.
    let tcp = sim.acl_tcp.clone().unwrap();
    let err = loop {
        if let Some(e) = try_acl(&tcp, ":Query:Error?") {
            break e;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "the simulator never accepted again"
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    assert!(err.starts_with("301,"), "{err}");
    assert_eq!(table_rates(&tcp), vec![0.0, 0.0, 0.0]);
}

#[test]
fn table_link_stall_shorter_than_the_reply_timeout_is_ridden_out() {
    // 2000 samples: 100 ms at time scale 20, within the 1 s reply timeout and the 500 ms watchdog.
    let sim = sim(&[format!("acl-stall:at={AT},samples=2000")]);
    let o = run(&sim);
    assert!(o.status.success(), "{}", o.stderr);
    let r = read(&o.rec);
    assert!(r.events.iter().any(|(_, e)| e.event == "run_end"));
    assert_left_at_rest(sim.acl_tcp.as_ref().unwrap());
}

#[test]
fn acl_corruption_both_ways_is_sent_again_and_nothing_corrupted_runs() {
    // The first request after AT is corrupted on its way to the table and its reply on the way back, twice:
    // the third attempt goes through.
    let sim = sim(&[
        format!("acl-garbage:at={AT},dir=command,count=2"),
        format!("acl-flip:at={AT},dir=reply,count=2"),
    ]);
    let o = run(&sim);
    assert!(o.status.success(), "{}", o.stderr);
    let retries = o.stderr.matches("ACL line corrupted: sending again").count();
    assert_eq!(retries, 2, "{}", o.stderr);
    read(&o.rec);
    // The table refused both corrupted requests without running them (the 101 errors are queued), and
    // nothing else went wrong.
    let tcp = sim.acl_tcp.clone().unwrap();
    let mut queued = Vec::new();
    loop {
        let e = ratectl_tests::acl(&tcp, ":Query:Error?");
        if e.starts_with("0,") {
            break;
        }
        queued.push(e);
    }
    assert_eq!(queued.len(), 2, "{queued:?}");
    assert!(
        queued.iter().all(|e| e.starts_with("101,") && e.contains("not ASCII")),
        "{queued:?}"
    );
    assert_left_at_rest(&tcp);
}

/// A fault that must end the run at once (exit status 1): the fault spec without its `at` (placed at [`AT`]), what the operator must be
/// told on stderr, and what the recording's `aborted` event must say. Each row of [`abort_tests!`] is its own
/// test, with its own simulator, so that they run in parallel.
struct Abort {
    fault: &'static str,
    told: &'static [&'static str],
    aborted: &'static str,
}

/// Runs `row`'s fault to its abort and checks what every abort must show; returns the simulator (to read the
/// table's state), the recording and the run's wall time for the row's own checks.
fn assert_aborts(row: &Abort) -> (Sim, Recording, Duration) {
    let sep = if row.fault.contains(':') { ',' } else { ':' };
    let sim = sim(&[format!("{}{sep}at={AT}", row.fault)]);
    let t0 = Instant::now();
    let o = run(&sim);
    let took = t0.elapsed();
    assert_eq!(o.status.code(), Some(1), "{}: {}", row.fault, o.stderr);
    for needle in row.told {
        assert!(
            o.stderr.contains(needle),
            "{}: stderr lacks {needle:?}:\n{}",
            row.fault,
            o.stderr
        );
    }
    let r = read(&o.rec);
    let why = aborted(&r);
    assert!(why.contains(row.aborted), "{}: aborted with {why:?}", row.fault);
    (sim, r, took)
}

/// One test per row: `name => Abort { … }, then |sim, recording, took| { the row's own checks };`.
macro_rules! abort_tests {
    ($($name:ident => $row:expr, then $then:expr;)+) => {$(
        #[test]
        fn $name() {
            let (sim, r, took) = assert_aborts(&$row);
            let then: fn(&Sim, &Recording, Duration) = $then;
            then(&sim, &r, took);
        }
    )+};
}

abort_tests! {
    acl_corruption_beyond_the_retries_fails_clearly_with_the_table_at_rest => Abort {
        fault: "acl-flip:dir=reply,count=3",
        told: &["not ASCII", "the table is at rest with its interlocks open"],
        aborted: "not ASCII",
    }, then |sim, _, _| assert_left_at_rest(sim.acl_tcp.as_ref().unwrap());

    tracking_error_trip_aborts_naming_the_axis_with_the_table_at_rest => Abort {
        fault: "axis-trip:axis=3",
        told: &["step 1", "axis 3 faulted", "the table is at rest with its interlocks open"],
        aborted: "axis 3 faulted",
    }, then |sim, r, took| {
        assert!(
            !r.events.iter().any(|(_, e)| e.event == "step_flagged"),
            "aborted, not re-measured"
        );
        let tcp = sim.acl_tcp.clone().unwrap();
        assert_eq!(table_rates(&tcp), vec![0.0, 0.0, 0.0]);
        // The fault stays latched for the operator to see; the other axes are open.
        assert_eq!(ratectl_tests::acl(&tcp, ":Interlock? 3"), "Fault");
        for a in [1, 2] {
            assert_eq!(ratectl_tests::acl(&tcp, &format!(":Interlock? {a}")), "Open");
        }
        // At once, not after the move budget (80 s of samples, 4 s here).
        assert!(took < Duration::from_secs(30), "{took:?}");
    };

    interlock_fault_aborts_clearly_with_the_table_at_rest => Abort {
        fault: "interlock",
        told: &["axis 1 interlock opened by the table", "axis 3 interlock opened"],
        aborted: "interlock opened by the table",
    }, then |sim, _, _| assert_left_at_rest(sim.acl_tcp.as_ref().unwrap());

    // Axis 2 seizes during step 1 (where it holds 0 deg); step 2 needs it at -90 deg.
    stuck_axis_aborts_naming_the_axis_with_the_table_at_rest => Abort {
        fault: "axis-stuck:axis=2",
        told: &["step 2", "axis 2 did not reach -90 deg"],
        aborted: "axis 2 did not reach",
    }, then |sim, r, _| {
        let complete: Vec<u32> = r
            .events
            .iter()
            .filter(|(_, e)| e.event == "dwell_end")
            .map(|(_, e)| e.step)
            .collect();
        assert_eq!(complete, [1], "step 1 measured, step 2 never reached");
        assert_left_at_rest(sim.acl_tcp.as_ref().unwrap());
    };
}

#[test]
fn bias_step_is_in_the_recording_from_its_sample_on() {
    // 0.05 deg/s on gz and 2 mg on ax: ten times the Gauss-Markov bias instability of the profile.
    let sim = sim(&[format!("bias-step:at={AT},gz_dps=0.05,ax_mg=2")]);
    let o = run(&sim);
    assert!(o.status.success(), "{}", o.stderr);
    let r = read(&o.rec);
    // Step 1's dwell, turning at 30 deg/s: the step is where the means before and after differ most.
    let ev = events(&r, 1);
    let first = ev.iter().find(|e| e.0 == "dwell_start").unwrap().1;
    let last = ev.iter().find(|e| e.0 == "dwell_end").unwrap().1;
    let xs: Vec<[f64; 6]> = r
        .imu
        .iter()
        .filter(|s| (first..=last).contains(&s.counter))
        .map(|s| {
            let (g, a) = (s.gyro_dps, s.accel_g);
            [g[0], g[1], g[2], a[0], a[1], a[2]]
        })
        .collect();
    assert_eq!(xs.len(), 20_000);
    let mean = |v: &[[f64; 6]], c: usize| v.iter().map(|x| x[c]).sum::<f64>() / v.len() as f64;
    let margin = 2_000;
    let split = (margin..xs.len() - margin)
        .step_by(50)
        .max_by(|&a, &b| {
            let d = |k: usize| (mean(&xs[k..], 2) - mean(&xs[..k], 2)).abs();
            d(a).total_cmp(&d(b))
        })
        .unwrap();
    let (before, after) = (&xs[..split], &xs[split..]);
    let step: Vec<f64> = (0..6).map(|c| mean(after, c) - mean(before, c)).collect();
    // Noise on a mean of thousands of samples: 1e-3 deg/s and 0.01 mg; the Gauss-Markov bias wanders by
    // its instability (0.005 deg/s, 0.5 mg) at most.
    assert!((step[2] - 0.05).abs() < 0.01, "gz {step:?}");
    assert!((step[3] - 0.002).abs() < 0.001, "ax {step:?}");
    for c in [0, 1] {
        assert!(step[c].abs() < 0.01, "gyro {c} {step:?}");
    }
    for c in [4, 5] {
        assert!(step[c].abs() < 0.001, "accel {c} {step:?}");
    }
}

#[test]
fn table_link_stall_beyond_the_reply_timeout_fails_and_the_table_watchdog_stops_the_table() {
    // 100000 samples: 5 s at time scale 20, beyond the 1 s reply timeout and the 500 ms watchdog.
    let sim = sim(&[format!("acl-stall:at={AT},samples=100000")]);
    let t0 = Instant::now();
    let o = run(&sim);
    assert_eq!(o.status.code(), Some(1), "{}", o.stderr);
    assert!(
        o.stderr.contains("within the reply timeout") && o.stderr.contains("host watchdog"),
        "{}",
        o.stderr
    );
    let r = read(&o.rec);
    assert!(aborted(&r).contains("reply timeout"), "{}", aborted(&r));
    // Once the table answers again: its watchdog stopped it while nobody could reach it.
    let tcp = sim.acl_tcp.clone().unwrap();
    let err = loop {
        if let Some(e) = try_acl(&tcp, ":Query:Error?") {
            break e;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "the simulator never answered again"
        );
    };
    assert!(err.starts_with("301,"), "{err}");
    assert_eq!(table_rates(&tcp), vec![0.0, 0.0, 0.0]);
}

#[test]
fn imu_bit_flips_and_garbage_mid_dwell_cost_frames_not_the_run() {
    // Ten frames with a flipped bit (each fails its CRC or its sync, and is lost) and garbage before a
    // hundred frames (skipped by the decoder), both in step 1's dwell.
    let sim = sim(&[
        format!("imu-flip:at={AT},samples=10"),
        "imu-garbage:at=close+19000,samples=100".to_string(),
    ]);
    let o = run(&sim);
    assert!(o.status.success(), "{}", o.stderr);
    let (crc, gaps, missing) = link_stats(&o.stderr);
    assert!(
        crc <= 10 + 100 && gaps >= 1 && (10..=110).contains(&missing),
        "{}",
        o.stderr
    );
    let r = read(&o.rec);
    let recorded_gaps = counter_gaps(&r);
    assert_eq!(recorded_gaps.len() as u64, gaps);
    assert_eq!(
        recorded_gaps[0].1 - recorded_gaps[0].0 - 1,
        10,
        "the ten flipped frames are lost together"
    );
    let ev = events(&r, 1);
    assert!(ev.iter().any(|e| e.0 == "step_flagged"));
    assert!(ev.iter().any(|e| e.0 == "dwell_end"), "step 1 measured in the end");
    let report = r.attachments["run_report.json"].to_string();
    let dropped: u64 = report
        .split("\"bytes_dropped\":")
        .nth(1)
        .and_then(|s| s.split(|c: char| !c.is_ascii_digit()).next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no bytes_dropped in {report}"));
    assert!(dropped >= 100, "the garbage was skipped: {dropped} bytes");
}

#[test]
fn bad_fault_specs_are_refused_naming_the_spec_and_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    let script = dir.path().join("bad.toml");
    std::fs::write(&script, "faults = [\"imu-crc:at=close+10\", \"axis-trip:axis=5\"]\n").unwrap();
    for (args, needles) in [
        (
            vec!["--fault", "imu-lost:at=5"],
            vec!["fault `imu-lost:at=5`", "unknown kind `imu-lost`"],
        ),
        (
            vec!["--fault", "acl-stall:at=close+x"],
            vec!["fault `acl-stall:at=close+x`", "`x` is not a sample count"],
        ),
        (
            vec!["--fault", "interlock:at=1,samples=3"],
            vec!["interlock takes no key `samples`"],
        ),
        (
            vec!["--fault-script", script.to_str().unwrap()],
            vec!["bad.toml: faults[1]", "axis `5` is not 1, 2 or 3"],
        ),
    ] {
        let out = Command::new(ratectl_tests::bin("sim-table"))
            .args(["--no-pty"])
            .args(&args)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
        assert!(!err.contains("panicked"), "{err}");
        for n in needles {
            assert!(err.contains(n), "{args:?}: {err} lacks {n}");
        }
        assert!(out.stdout.is_empty(), "nothing served");
    }
}
