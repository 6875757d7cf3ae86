//! A run's memory does not grow with its length: the same procedure with ten times the dwell peaks at
//! nearly the same resident memory, since a run keeps each dwell's statistics and leaves its samples to the
//! recording. Kept samples (48 bytes each) would add about 29 MB to the long run and 3 MB to the short.

use ratectl_tests::Ratectl;
use std::process::{Child, ExitStatus, Stdio};
use std::time::{Duration, Instant};

/// A field of `/proc/<pid>/status`, kB; `None` once the process is gone.
fn status_kb(pid: u32, field: &str) -> Option<u64> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = text.lines().find(|l| l.starts_with(field))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

/// Waits for `child` to exit (failing after `limit`), calling `tick` every 10 ms meanwhile; returns its peak
/// resident memory (kB) and its exit status. The high-water mark is monotonic: its last reading before the
/// exit is the run's peak, to within the sampling interval.
fn peak_until_exit(child: &mut Child, limit: Duration, mut tick: impl FnMut()) -> (u64, ExitStatus) {
    let (pid, deadline, mut peak) = (child.id(), Instant::now() + limit, 0);
    while child.try_wait().unwrap().is_none() {
        assert!(Instant::now() < deadline, "the run did not end in {limit:?}");
        if let Some(kb) = status_kb(pid, "VmHWM:") {
            peak = peak.max(kb);
        }
        tick();
        std::thread::sleep(Duration::from_millis(10));
    }
    (peak, child.wait().unwrap())
}

/// Runs the six-position procedure on the simulator with `dwell_s` per step; returns the peak resident
/// memory (kB), sampled through the run, and the run's output document.
fn peak_rss_kb(dwell_s: &str) -> (u64, serde_json::Value) {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("r.mcap");
    let mut child = Ratectl::new([
        "run",
        "six-position",
        "--sim",
        "--time-scale",
        "50",
        "--dwell-s",
        dwell_s,
        "--record",
        rec.to_str().unwrap(),
        "--json",
    ])
    .command()
    .stdout(Stdio::piped())
    .stderr(Stdio::null())
    .spawn()
    .expect("spawn ratectl");
    // The stdout pipe is drained on its own thread, so that a full pipe never stalls the run.
    let mut stdout = child.stdout.take().unwrap();
    let reader = std::thread::spawn(move || {
        let mut s = String::new();
        std::io::Read::read_to_string(&mut stdout, &mut s).unwrap();
        s
    });
    let (peak, status) = peak_until_exit(&mut child, Duration::from_secs(600), || {});
    let out = reader.join().unwrap();
    assert!(status.success(), "the {dwell_s} s run failed: {status}");
    (peak, serde_json::from_str(&out).expect("run --json output"))
}

#[test]
fn ten_times_the_dwell_stays_within_a_fifth_more_memory() {
    let (short_kb, short) = peak_rss_kb("10");
    let (long_kb, long) = peak_rss_kb("100");
    // The runs are what they should be: ten times the samples, and calibrated.
    let samples = |doc: &serde_json::Value| doc["verification"]["samples"].as_u64().unwrap();
    assert_eq!(samples(&long), 10 * samples(&short), "{short:#} vs {long:#}");
    eprintln!(
        "peak resident memory: {} samples {short_kb} kB, {} samples {long_kb} kB",
        samples(&short),
        samples(&long)
    );
    assert!(
        long_kb as f64 <= 1.2 * short_kb as f64,
        "the run with 10× the dwell peaked at {long_kb} kB, the short one at {short_kb} kB"
    );
}

/// A disk that stalls mid-run (`--sim-disk-stall-s 3`: three seconds in, the recorder thread stops writing
/// and never resumes). The samples waiting for it are bounded, so the run stops once the bound is reached,
/// with the table brought to rest (read from the simulator's own ACL while ratectl waits on the recorder),
/// within the memory of a clean run plus the bound's samples. The file holds the chunks flushed before the
/// stall: `recover` copies them out as a gapless stream that the official readers open.
///
/// Without the bound the queue grows for the whole run (two minutes, about 5 MB a second here) and the run
/// goes on; without the finish timeout ratectl never exits.
#[test]
fn a_stalled_disk_stops_the_run_with_the_table_at_rest_in_bounded_memory() {
    let (clean_kb, _) = peak_rss_kb("10");
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("stalled.mcap");
    let log = dir.path().join("stderr.log");
    let mut child = Ratectl::new([
        "run",
        "six-position",
        "--sim",
        "--time-scale",
        "50",
        "--dwell-s",
        "1000",
        "--sim-acl-tcp",
        "127.0.0.1:0",
        "--sim-disk-stall-s",
        "3",
        "--record",
        rec.to_str().unwrap(),
    ])
    .command()
    .stdout(Stdio::null())
    .stderr(std::fs::File::create(&log).unwrap())
    .spawn()
    .expect("spawn ratectl");
    let acl = ratectl_tests::logged_address(&log, "simulator ACL also on acl+tcp://");
    let mut at_rest = false;
    let (peak, status) = peak_until_exit(&mut child, Duration::from_secs(300), || {
        let text = std::fs::read_to_string(&log).unwrap_or_default();
        // Logged the moment the recorder refuses the samples.
        if !at_rest && text.contains("keeping up with the recording: the run stops") {
            // ratectl waits on the recorder for 15 s before it gives up: the simulator still answers.
            ratectl_tests::at_rest_within(&acl, Instant::now(), Duration::from_secs(10));
            at_rest = true;
        }
    });
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(!status.success(), "{text}");
    assert!(at_rest, "the run ended before the test saw it stop:\n{text}");
    for needle in [
        "the IMU samples cannot be recorded",
        "samples behind (its bound is 524288)",
        "the table is at rest",
        "the recorder wrote nothing for 15 s",
        rec.to_str().unwrap(),
    ] {
        assert!(text.contains(needle), "`{needle}` not in:\n{text}");
    }
    // The recorder's bound (`engine::recorder::BACKLOG_SAMPLES`), in the samples' own size.
    let bound_kb = (524_288 * std::mem::size_of::<ratectl_drivers::bridge::ImuSample>() / 1024) as u64;
    eprintln!("peak resident memory: clean run {clean_kb} kB, stalled run {peak} kB, backlog bound {bound_kb} kB");
    assert!(
        peak <= clean_kb + 2 * bound_kb,
        "the stalled run peaked at {peak} kB: more than a clean run ({clean_kb} kB) and twice the bound"
    );

    let recovered = dir.path().join("recovered.mcap");
    let out = ratectl_tests::ratectl(&[
        "recover",
        rec.to_str().unwrap(),
        "-o",
        recovered.to_str().unwrap(),
        "--json",
    ]);
    let r = ratectl_tests::json_stdout(&out);
    // The file was never finished; it ends on a whole record, or inside one the writer's buffer had
    // begun to hand over (a chunk's message indexes) when the disk stalled: those bytes are lost.
    assert!(r["damage"].is_string(), "{r}");
    assert!(
        r["lost_bytes"].as_u64().unwrap() < r["file_bytes"].as_u64().unwrap(),
        "{r}"
    );
    let py = ratectl_tests::read_mcap_py(&recovered);
    assert_eq!(py["imu_count"], r["imu_samples"], "{py}");
    assert_eq!(py["gaps"], 0, "{py}");
    // At least the first flush's second: 50 000 samples at 50× real time.
    assert!(r["imu_samples"].as_u64().unwrap() >= 50_000, "{r}");
}
