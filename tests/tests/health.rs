//! The IMU health monitor end to end (`ratectl run --sim`, the simulator in ratectl's process over its own
//! pseudo-terminals): a clean seeded thesis run raises no health alarm, and a bias step injected mid-dwell on
//! the simulator is detected on every channel within the delay bound that the CUSUM's theory gives, recorded as
//! `health_alarm` events, and the step is measured again at the end of the run.
//!
//! The bias step is the simulator's `--sim-bump START,SAMPLES,ACCEL_MG,GYRO_DPS` (an offset of every channel
//! for SAMPLES samples): its START is a simulator sample index, found from a clean run of the same seed. The
//! six-position procedure's first rate step is used, with long dwells, so the timing jitter between the runs
//! cannot push the step out of the dwell.

use ratectl_procedures::monitor::health::CusumDesign;
use ratectl_recordings::Recording;
use ratectl_tests::{json_stdout, ratectl};
use std::path::Path;

const SEED: &str = "7";
/// The step with the injected bias step: six-position step 7, x up turning at +10 deg/s (a rate step, so the
/// monitor's handling of a turning table is exercised too).
const STEP: u32 = 7;
/// The bias step: 0.05 deg/s on every gyroscope and 10 mg on every accelerometer, about 1.05 σ and 1.2 σ of
/// the thesis's white noise at 1 kHz (0.0015 deg/s/√Hz, 0.27 mg/√Hz), for 1000 samples from mid-dwell.
const STEP_GYRO_DPS: f64 = 0.05;
const STEP_ACCEL_MG: f64 = 10.0;
const STEP_SAMPLES: u64 = 1000;
/// Long dwells, so that the bias step placed mid-dwell from the clean run stays inside the faulty run's dwell:
/// the two runs' timing differs by a few thousand samples on a loaded machine (the moves and settles take
/// wall-clock latencies, times the time scale).
const DWELL_S: &str = "20";

fn run(procedure: &str, rec: &Path, extra: &[&str]) -> serde_json::Value {
    let mut args = vec![
        "run",
        procedure,
        "--sim",
        "--time-scale",
        "50",
        "--seed",
        SEED,
        "--record",
        rec.to_str().unwrap(),
        "--json",
    ];
    args.extend_from_slice(extra);
    json_stdout(&ratectl(&args))
}

/// The `key=value` field `key` of a health alarm's message.
fn field<'a>(message: &'a str, key: &str) -> &'a str {
    let pat = format!("{key}=");
    let at = message.find(&pat).unwrap_or_else(|| panic!("no {key} in {message:?}"));
    message[at + pat.len()..].split_whitespace().next().unwrap()
}

fn num(message: &str, key: &str) -> f64 {
    field(message, key)
        .parse()
        .unwrap_or_else(|e| panic!("{key} in {message:?}: {e}"))
}

fn health_alarms(r: &Recording) -> Vec<(u32, String)> {
    r.events
        .iter()
        .filter(|(_, e)| e.event == "health_alarm")
        .map(|(_, e)| (e.step, e.message.clone().unwrap_or_default()))
        .collect()
}

/// The (first, last) samples of the first complete dwell of `step`.
fn first_dwell(r: &Recording, step: u32) -> (u64, u64) {
    let mut first = None;
    for (_, e) in &r.events {
        if e.step != step {
            continue;
        }
        match e.event.as_str() {
            "dwell_start" => first = Some(e.sample),
            "dwell_end" => return (first.expect("dwell_end without dwell_start"), e.sample),
            _ => {}
        }
    }
    panic!("step {step} has no complete dwell");
}

#[test]
fn a_clean_thesis_run_raises_no_health_alarm() {
    let dir = tempfile::tempdir().unwrap();
    // 87 dwells of 3000 samples on 6 channels: 1.6·10⁶ channel-samples, against a false-alarm run length of
    // 4·10⁹ per channel by Siegmund's approximation.
    let clean = dir.path().join("clean.mcap");
    run("thesis", &clean, &["--no-remeasure"]);
    let r = ratectl_tests::read_recording(&clean).unwrap();
    let alarms = health_alarms(&r);
    let dwells = r.events.iter().filter(|(_, e)| e.event == "dwell_end").count();
    eprintln!(
        "clean thesis run (seed {SEED}): {} health alarms over {dwells} dwells",
        alarms.len()
    );
    assert_eq!(dwells, 87);
    assert!(alarms.is_empty(), "false alarms in a clean run: {alarms:#?}");
}

#[test]
fn an_injected_bias_step_is_detected_on_every_channel_within_the_theoretical_delay() {
    let dir = tempfile::tempdir().unwrap();
    // 1. A clean run shows where step 7's dwell lies in the sample stream, and has no alarm.
    let clean = dir.path().join("clean.mcap");
    run("six-position", &clean, &["--no-remeasure", "--dwell-s", DWELL_S]);
    let r = ratectl_tests::read_recording(&clean).unwrap();
    assert!(health_alarms(&r).is_empty(), "{:#?}", health_alarms(&r));

    // 2. The same run with a bias step from the middle of the step's dwell.
    let (first, last) = first_dwell(&r, STEP);
    let start = first + (last - first) / 2;
    let bump = format!("{start},{STEP_SAMPLES},{STEP_ACCEL_MG},{STEP_GYRO_DPS}");
    eprintln!("--sim-bump {bump} (step {STEP}'s dwell {first}..={last} in the clean run)");
    let faulty = dir.path().join("bias-step.mcap");
    let doc = run("six-position", &faulty, &["--sim-bump", &bump, "--dwell-s", DWELL_S]);
    let r = ratectl_tests::read_recording(&faulty).unwrap();
    let (d0, d1) = first_dwell(&r, STEP);
    assert!(
        d0 + 500 <= start && start + 200 <= d1,
        "the step at {start} must lie well inside step {STEP}'s first dwell {d0}..={d1} (timing jitter between runs?)"
    );
    let alarms = health_alarms(&r);
    // Nothing before the injection, nothing on other steps' first dwells.
    for (step, m) in &alarms {
        assert_eq!(*step, STEP, "an alarm on another step: {m}");
        assert!(num(m, "sample") as u64 >= start, "an alarm before the step: {m}");
    }
    let design = CusumDesign::DEFAULT;
    let mut delays = Vec::new();
    for channel in ["gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z"] {
        let m = alarms
            .iter()
            .map(|(_, m)| m)
            .find(|m| field(m, "channel") == channel && field(m, "kind") == "bias_step_up")
            .unwrap_or_else(|| panic!("no bias_step_up alarm on {channel}: {alarms:#?}"));
        let (sample, change, magnitude, sigma) = (
            num(m, "sample") as u64,
            num(m, "change_sample") as u64,
            num(m, "magnitude"),
            num(m, "sigma"),
        );
        let step = if channel.starts_with("gyro") {
            STEP_GYRO_DPS
        } else {
            STEP_ACCEL_MG * 1e-3
        };
        // The step in units of the σ the monitor estimated, and the theory's bound on the delay: Siegmund's
        // mean delay plus 6 standard deviations of the first-passage time.
        let shift_sigma = step / sigma;
        assert!(shift_sigma > 0.8, "{channel}: σ {sigma} is far above the thesis noise");
        let bound = design.delay_bound_samples(shift_sigma, 6.0);
        let delay = sample - start;
        eprintln!(
            "{channel}: step {shift_sigma:.2} σ, detected after {delay} samples (mean by theory {:.0}, bound {bound:.0}), \
             change estimated at {:+} samples, magnitude {:.2} of the step",
            design.run_length_samples(shift_sigma),
            change as i64 - start as i64,
            magnitude / step
        );
        assert!(
            (delay as f64) <= bound,
            "{channel}: detected after {delay} samples, bound {bound:.0}: {m}"
        );
        assert!(
            (change.abs_diff(start) as f64) <= bound,
            "{channel}: change estimated at {change}, injected at {start}"
        );
        assert!(magnitude > 0.5 * step && magnitude < 3.0 * step, "{channel}: {m}");
        delays.push(delay);
    }
    eprintln!("detection delays (samples): {delays:?}");
    // The end of the 1000-sample step is a step down, seen too.
    assert!(
        alarms.iter().any(|(_, m)| field(m, "kind") == "bias_step_down"
            && num(m, "change_sample") as u64 >= start + STEP_SAMPLES - 100),
        "{alarms:#?}"
    );
    // The step is measured again at the end of the run, once, and the new dwell is clean.
    let remeasure = r
        .events
        .iter()
        .find(|(_, e)| e.event == "step_remeasure" && e.step == STEP)
        .expect("a step_remeasure event for the step");
    let why = remeasure.1.message.as_deref().unwrap_or("");
    assert!(why.contains("health alarm"), "{why}");
    let ours = doc["remeasured"]
        .as_array()
        .unwrap()
        .iter()
        .find(|m| m["step"] == STEP)
        .expect("the step in run --json's remeasured");
    assert!(ours["reason"].as_str().unwrap().contains("health alarm"));
    assert_eq!(
        r.events
            .iter()
            .filter(|(_, e)| e.event == "dwell_end" && e.step == STEP)
            .count(),
        2
    );
}

/// The least-squares change point of `xs` (a step in the mean), found independently of the monitor: the split
/// that minimises the two segments' squared residuals, searched within `lo..hi`.
fn offline_change_point(xs: &[f64], lo: usize, hi: usize) -> usize {
    let total: f64 = xs.iter().sum();
    let n = xs.len() as f64;
    let mut left = xs[..lo].iter().sum::<f64>();
    let mut best = (f64::NEG_INFINITY, lo);
    for (k, x) in xs.iter().enumerate().take(hi).skip(lo) {
        // Minimising the residuals is maximising k·m₁² + (n−k)·m₂².
        let (a, b) = (k as f64, n - k as f64);
        let score = left * left / a + (total - left) * (total - left) / b;
        if score > best.0 {
            best = (score, k);
        }
        left += x;
    }
    best.1
}

#[test]
fn sim_tables_bias_step_fault_is_detected_on_its_channels_only() {
    // sim-table as its own process over TCP, with its bias-step fault (permanent, from close+16000 samples:
    // late in the 20000-sample first dwell of the fixture, a turn at 30 deg/s about the vertical; see
    // tests/tests/faults.rs) on gyro z and accelerometer x only.
    let sim = ratectl_tests::Sim::start(&[
        "--seed",
        "11",
        "--time-scale",
        "20",
        "--no-pty",
        "--acl-tcp",
        "127.0.0.1:0",
        "--imu-tcp",
        "127.0.0.1:0",
        "--fault",
        "bias-step:at=close+16000,gz_dps=0.05,ax_mg=10",
    ]);
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("r.mcap");
    let procedure = concat!(env!("CARGO_MANIFEST_DIR"), "/fixtures/fault-run.toml");
    let links = sim.tcp_links();
    let out = ratectl(&ratectl_tests::with_links(
        &["run", procedure, "--record", rec.to_str().unwrap()],
        &links,
    ));
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let r = ratectl_tests::read_recording(&rec).unwrap();
    let alarms = health_alarms(&r);
    let mut channels: Vec<&str> = alarms.iter().map(|(_, m)| field(m, "channel")).collect();
    channels.sort();
    assert_eq!(channels, ["accel_x", "gyro_z"], "{alarms:#?}");
    assert!(
        alarms
            .iter()
            .all(|(s, m)| *s == 1 && field(m, "kind") == "bias_step_up"),
        "{alarms:#?}"
    );
    // Where the step is in the recorded data, by an offline least-squares change point over the dwell.
    let (first, last) = first_dwell(&r, 1);
    let dwell: Vec<_> = r.imu.iter().filter(|s| (first..=last).contains(&s.counter)).collect();
    assert_eq!(dwell.len(), 20_000);
    let design = CusumDesign::DEFAULT;
    for (name, step, value) in [
        (
            "gyro_z",
            0.05,
            Box::new(|s: &ratectl_drivers::bridge::ImuSample| s.gyro_dps[2]) as Box<dyn Fn(&_) -> f64>,
        ),
        (
            "accel_x",
            0.010,
            Box::new(|s: &ratectl_drivers::bridge::ImuSample| s.accel_g[0]),
        ),
    ] {
        let xs: Vec<f64> = dwell.iter().map(|s| value(s)).collect();
        let change = first + offline_change_point(&xs, 1000, xs.len() - 200) as u64;
        let m = &alarms.iter().find(|(_, m)| field(m, "channel") == name).unwrap().1;
        let (sample, sigma) = (num(m, "sample") as u64, num(m, "sigma"));
        let bound = design.delay_bound_samples(step / sigma, 6.0);
        // The offline change point is itself uncertain by a few samples.
        let delay = sample as i64 - change as i64;
        eprintln!(
            "sim-table bias-step: {name} step {:.2} σ at sample {change} (offline), detected after {delay} samples \
             (bound {bound:.0}), change estimated at {}",
            step / sigma,
            num(m, "change_sample")
        );
        assert!(
            delay >= -20 && (delay as f64) <= bound + 20.0,
            "{name}: delay {delay}, bound {bound:.0}: {m}"
        );
    }
}
