//! Step diagnostics end to end: a bump injected into one step's dwell on the simulator (a knock on the
//! fixture) is flagged by the fit and the step measured again, so the calibration stays at the truth;
//! without the re-measure the same bump biases it far beyond its σ. And the controlled stop still works while
//! a step is being re-measured.

use ratectl_recordings::Recording;
use ratectl_tests::{
    assert_left_at_rest, flatten, group_rms_vs_thesis, json_stdout, ratectl, rms, Running, Sim, MAGNITUDE,
};
use serde_json::Value;
use std::path::Path;

/// The seed of every run here: the simulator's noise depends on the seed and the sample index only, so the
/// runs differ by the bump and by timing jitter of a few hundred samples. The jitter is wall-clock time
/// (the controller's polling) times the time scale: at 50 a loaded CI machine once moved step 2's dwell by
/// more than the bump's 1000-sample margin, so these runs go at [`TIME_SCALE`].
const SEED: &str = "5";
/// The bumped step: thesis step 2, static, the IMU turned 22.5° about z. Early, so that the jitter between
/// runs is small against the margins below.
const STEP: u64 = 2;
/// Half the other end-to-end tests' 50: half the jitter in samples.
const TIME_SCALE: &str = "25";
/// The bump: 1000 samples (a third of the 3000-sample dwell) in the middle of the dwell, 50 mg on every
/// accelerometer and 0.5 deg/s on every gyroscope. That moves the step's means by 17 mg and 0.17 deg/s,
/// a hundred times their noise.
const BUMP_SAMPLES: u64 = 1000;
const BUMP_ACCEL_MG: f64 = 50.0;
const BUMP_GYRO_DPS: f64 = 0.5;

fn run_thesis(rec: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "run",
        "thesis",
        "--sim",
        "--time-scale",
        TIME_SCALE,
        "--seed",
        SEED,
        "--record",
        rec.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    ratectl(&args)
}

/// The (first, last) samples of every complete dwell of `step`, in recording order.
fn dwells_of(r: &Recording, step: u64) -> Vec<(u64, u64)> {
    let mut out = Vec::new();
    let mut first = None;
    for (_, e) in &r.events {
        if u64::from(e.step) != step {
            continue;
        }
        match e.event.as_str() {
            "dwell_start" => first = Some(e.sample),
            "dwell_end" => out.push((first.take().expect("dwell_end without dwell_start"), e.sample)),
            _ => {}
        }
    }
    out
}

/// Parameter names with their errors in σ.
type Errors = Vec<(String, f64)>;

/// Every parameter's error against the truth in units of its own σ, accelerometer and gyroscope apart.
fn errors_in_sigma(cal: &Value, truth: &Value) -> (Errors, Errors) {
    let mut values = cal.clone();
    values.as_object_mut().unwrap().remove("sigma");
    let sigma = flatten(&cal["sigma"]);
    let truth = flatten(truth);
    let (mut accel, mut gyro) = (Vec::new(), Vec::new());
    for (name, v) in flatten(&values) {
        let s = sigma
            .iter()
            .find(|(n, _)| *n == name)
            .unwrap_or_else(|| panic!("no σ for {name}"))
            .1;
        // A parameter the truth lacks (an optional term the simulator does not have) is zero there.
        let t = truth.iter().find(|(n, _)| *n == name).map_or(0.0, |(_, t)| *t);
        let z = (v - t) / s;
        if name.starts_with("accelerometer") {
            accel.push((name, z));
        } else {
            gyro.push((name, z));
        }
    }
    (accel, gyro)
}

fn max_abs(v: &[(String, f64)]) -> (String, f64) {
    v.iter()
        .map(|(n, z)| (n.clone(), z.abs()))
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .unwrap()
}

fn rms_of(v: &[(String, f64)]) -> f64 {
    rms(v.iter().map(|(_, z)| *z))
}

fn flagged(fit: &Value) -> Vec<u64> {
    fit["diagnostics"]["flagged"]
        .as_array()
        .expect("fit.diagnostics.flagged")
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect()
}

#[test]
fn a_bumped_step_is_flagged_and_re_measured_and_without_the_re_measure_it_biases_the_fit() {
    let dir = tempfile::tempdir().unwrap();

    // 1. A clean run shows where step 2's dwell lies in the sample stream.
    let clean = dir.path().join("clean.mcap");
    let out = run_thesis(&clean, &["--no-remeasure", "--json"]);
    json_stdout(&out);
    let clean_rec = ratectl_tests::read_recording(&clean).unwrap();
    let (first, last) = dwells_of(&clean_rec, STEP)[0];
    assert_eq!(last - first + 1, 3000);
    let start = first + (last - first + 1 - BUMP_SAMPLES) / 2;
    let bump = format!("{start},{BUMP_SAMPLES},{BUMP_ACCEL_MG},{BUMP_GYRO_DPS}");

    // 2. The same run with the bump: the step is flagged and measured again.
    let fixed = dir.path().join("remeasured.mcap");
    let out = run_thesis(&fixed, &["--sim-bump", &bump, "--json"]);
    // Exit status 0: the run ended with the table at rest and its interlocks open (run fails otherwise).
    let doc = json_stdout(&out);
    let r = ratectl_tests::read_recording(&fixed).unwrap();
    let dwells = dwells_of(&r, STEP);
    assert_eq!(
        dwells.len(),
        2,
        "step {STEP} has its first dwell and the re-measured one: {dwells:?}"
    );
    let (d0, d1) = dwells[0];
    assert!(
        d0 <= start && start + BUMP_SAMPLES - 1 <= d1,
        "the bump {start}..{} must lie inside step {STEP}'s first dwell {d0}..={d1} (timing jitter between runs?)",
        start + BUMP_SAMPLES
    );
    // The bump is in the data as injected: against the clean run's samples at the same counters while both
    // runs dwell on the step (same seed, same table position), every channel is off by the bump inside it
    // and equal outside.
    let (lo, hi) = (d0.max(first), d1.min(last));
    assert!(
        lo < start && start + BUMP_SAMPLES <= hi,
        "the runs' dwells {d0}..={d1} and {first}..={last}"
    );
    let sample = |rec: &Recording, k: u64| *rec.imu.iter().find(|s| s.counter == k).unwrap();
    for k in [
        lo,
        start - 1,
        start,
        start + BUMP_SAMPLES / 2,
        start + BUMP_SAMPLES - 1,
        start + BUMP_SAMPLES,
        hi,
    ] {
        let (a, b) = (sample(&r, k), sample(&clean_rec, k));
        let inside = (start..start + BUMP_SAMPLES).contains(&k);
        for i in 0..3 {
            let (da_mg, dg_dps) = (1e3 * (a.accel_g[i] - b.accel_g[i]), a.gyro_dps[i] - b.gyro_dps[i]);
            let (want_a, want_g) = if inside {
                (BUMP_ACCEL_MG, BUMP_GYRO_DPS)
            } else {
                (0.0, 0.0)
            };
            // The frames quantise to 0.25 mg / 2^16 and 0.025 deg/s / 2^16: a difference is a few of those.
            assert!(
                (da_mg - want_a).abs() < 1e-3 && (dg_dps - want_g).abs() < 1e-5,
                "sample {k}: accel off by {da_mg} mg, gyro by {dg_dps} deg/s (want {want_a}, {want_g})"
            );
        }
    }
    let remeasured = doc["remeasured"].as_array().expect("run --json has \"remeasured\"");
    let ours = remeasured
        .iter()
        .find(|m| m["step"] == STEP)
        .unwrap_or_else(|| panic!("step {STEP} was not re-measured: {remeasured:?}"));
    let reason = ours["reason"].as_str().unwrap();
    assert!(reason.contains('σ'), "the reason names the residual: {reason}");
    assert_eq!(ours["flagged_again"], false);
    // The other steps beside the bump are not re-measured with it; at most a chance 4σ flag or two.
    assert!(remeasured.len() <= 3, "re-measured: {remeasured:?}");
    assert!(
        !flagged(&doc["fit"]).contains(&STEP),
        "the re-measured step is in family"
    );
    let event = r
        .events
        .iter()
        .find(|(_, e)| e.event == "step_remeasure" && u64::from(e.step) == STEP)
        .expect("a step_remeasure event");
    assert!(event.1.message.as_deref().unwrap_or("").contains(reason));
    let re_start = r.events.iter().position(|(_, e)| e.event == "step_remeasure").unwrap();
    let run_end = r.events.iter().position(|(_, e)| e.event == "run_end").unwrap();
    assert!(re_start < run_end, "the re-measure is part of the run");

    // The final fit is at the truth: every parameter within 4.5σ (over 27 parameters an honest σ exceeds
    // that with probability 2e-4), and each group within the thesis's own error magnitude.
    let (accel, gyro) = errors_in_sigma(&doc["calibration"], &doc["truth"]);
    let all: Errors = accel.iter().chain(&gyro).cloned().collect();
    let (fixed_accel_rms, worst) = (rms_of(&accel), max_abs(&all));
    eprintln!(
        "re-measured: accel RMS error {fixed_accel_rms:.2}σ, gyro {:.2}σ, worst {} {:.2}σ",
        rms_of(&gyro),
        worst.0,
        worst.1
    );
    assert!(worst.1 < 4.5, "{} is {:.2}σ off the truth", worst.0, worst.1);
    let mut values = doc["calibration"].clone();
    values.as_object_mut().unwrap().remove("sigma");
    for (g, ours, theirs) in group_rms_vs_thesis(&[(flatten(&values), flatten(&doc["truth"]))]) {
        assert!(
            ours <= MAGNITUDE * theirs,
            "{g}: RMS error {ours} vs the thesis's {theirs}"
        );
    }
    // An offline fit of the recording uses the re-measured dwell too, and gives the run's calibration.
    let offline = json_stdout(&ratectl(&["fit", fixed.to_str().unwrap(), "--json"]));
    for ((n, a), (_, b)) in flatten(&offline["calibration"])
        .iter()
        .zip(flatten(&doc["calibration"]))
    {
        assert!((a - b).abs() <= 1e-9 * a.abs().max(1e-3), "offline fit {n}: {a} vs {b}");
    }

    // 3. The same bump with --no-remeasure: flagged and reported, and the calibration biased.
    let biased = dir.path().join("biased.mcap");
    let out = run_thesis(&biased, &["--sim-bump", &bump, "--no-remeasure"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains(&format!("step {STEP} FLAGGED")), "{text}");
    let line = text
        .lines()
        .find(|l| l.starts_with("flagged steps not re-measured (--no-remeasure):"))
        .unwrap_or_else(|| panic!("no not-re-measured line:\n{text}"));
    assert!(line.split([':', ',']).any(|w| w.trim() == STEP.to_string()), "{line}");
    let r = ratectl_tests::read_recording(&biased).unwrap();
    assert_eq!(dwells_of(&r, STEP).len(), 1);
    assert!(!r.events.iter().any(|(_, e)| e.event == "step_remeasure"));
    assert!(flagged(&r.attachments["fit.json"]).contains(&STEP));
    let (accel, gyro) = errors_in_sigma(&r.attachments["calibration.json"], &r.attachments["truth.json"]);
    let (biased_accel_rms, worst) = (rms_of(&accel), max_abs(&accel));
    eprintln!(
        "not re-measured: accel RMS error {biased_accel_rms:.2}σ, gyro {:.2}σ, worst {} {:.2}σ",
        rms_of(&gyro),
        worst.0,
        worst.1
    );
    // Biased: the accelerometer errors are several σ where an honest σ gives an RMS of about 1.
    assert!(
        biased_accel_rms > 3.0 && biased_accel_rms > 2.0 * fixed_accel_rms,
        "without the re-measure the accel RMS error is {biased_accel_rms:.2}σ, with it {fixed_accel_rms:.2}σ"
    );
    assert!(
        worst.1 > 6.0,
        "the worst accel error is only {:.2}σ ({})",
        worst.1,
        worst.0
    );
}

#[test]
fn ctrl_c_during_a_re_measure_brings_the_table_to_rest() {
    let dir = tempfile::tempdir().unwrap();
    // The six-position procedure on a separate simulator, whose ACL on TCP shows the table afterwards. The
    // bump (6000 samples, longer than a step's move and settle, small enough not to hold up settling) starts
    // after ratectl has connected and so lies across at least one step's dwell, whichever.
    let sim = Sim::start(&[
        "--seed",
        "3",
        "--time-scale",
        "10",
        "--acl-tcp",
        "127.0.0.1:0",
        "--bump",
        "20000,6000,30,0.2",
    ]);
    // The default IMU profile as the noise model, as the simulator has it.
    let profile = dir.path().join("imu.toml");
    std::fs::write(&profile, "").unwrap();
    let rec = dir.path().join("r.mcap");
    let links = sim.pty_links();
    let run = Running::spawn(&ratectl_tests::with_links(
        &[
            "run",
            "six-position",
            "--imu-profile",
            profile.to_str().unwrap(),
            "--record",
            rec.to_str().unwrap(),
        ],
        &links,
    ));
    run.wait_for("re-measuring it");
    run.signal("-INT");
    let (status, _) = run.finish();
    assert_eq!(status.code(), Some(130));
    assert_left_at_rest(sim.acl_tcp.as_ref().unwrap());
    let r = ratectl_tests::read_recording(&rec).expect("the interrupted recording is readable");
    let events: Vec<&str> = r.events.iter().map(|(_, e)| e.event.as_str()).collect();
    let re = events
        .iter()
        .position(|e| *e == "step_remeasure")
        .expect("a step_remeasure event");
    assert!(events[re..].contains(&"aborted"), "{events:?}");
    assert!(!events.contains(&"run_end"));
}
