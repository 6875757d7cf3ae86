//! A run's memory does not grow with its length: the same procedure with ten times the dwell peaks at
//! nearly the same resident memory, since a run keeps each dwell's statistics and leaves its samples to the
//! recording. Kept samples (48 bytes each) would add about 29 MB to the long run and 3 MB to the short.

use ratectl_tests::Ratectl;
use std::process::Stdio;
use std::time::{Duration, Instant};

/// A field of `/proc/<pid>/status`, kB; `None` once the process is gone.
fn status_kb(pid: u32, field: &str) -> Option<u64> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = text.lines().find(|l| l.starts_with(field))?;
    line.split_whitespace().nth(1)?.parse().ok()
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
    let pid = child.id();
    // The stdout pipe is drained on its own thread, so that a full pipe never stalls the run.
    let mut stdout = child.stdout.take().unwrap();
    let reader = std::thread::spawn(move || {
        let mut s = String::new();
        std::io::Read::read_to_string(&mut stdout, &mut s).unwrap();
        s
    });
    // The high-water mark is monotonic: its last reading before the exit is the run's peak, to within the
    // sampling interval.
    let (mut peak, deadline) = (0, Instant::now() + Duration::from_secs(600));
    while child.try_wait().unwrap().is_none() {
        assert!(Instant::now() < deadline, "the run did not end in 10 min");
        if let Some(kb) = status_kb(pid, "VmHWM:") {
            peak = peak.max(kb);
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let status = child.wait().unwrap();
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
