//! `ratectl run --events jsonl` and the run report, end to end on the simulator: the events are one JSON
//! object per line and well formed against the procedure, and the report beside the recording tells what the
//! recording itself holds, for a run that finishes and for one interrupted by SIGINT.

use ratectl_tests::{bin, json_stdout, ratectl, tmux, with_links, Sim};
use serde_json::Value;
use std::collections::BTreeSet;
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Every stdout line as JSON; fails the test on a line that is not.
fn events(stdout: &[u8]) -> Vec<Value> {
    String::from_utf8_lossy(stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("stdout line is not JSON ({e}): {l:?}")))
        .collect()
}

fn named<'a>(ev: &'a [Value], name: &str) -> Vec<&'a Value> {
    ev.iter().filter(|e| e["event"] == name).collect()
}

/// The step indices of a procedure in run order, from `procedure show --json`.
fn step_indices(args: &[&str]) -> Vec<u64> {
    let mut a = vec!["procedure", "show"];
    a.extend_from_slice(args);
    a.push("--json");
    let doc = json_stdout(&ratectl(&a));
    doc["steps"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["index"].as_u64().unwrap())
        .collect()
}

/// Gaps in the recorded sample counter: places where it does not advance by one.
fn recorded_gaps(rec: &ratectl_recordings::Recording) -> (u64, u64) {
    let mut gaps = 0;
    let mut missing = 0;
    for w in rec.imu.windows(2) {
        let d = w[1].counter.wrapping_sub(w[0].counter);
        if d != 1 {
            gaps += 1;
            missing += d.saturating_sub(1);
        }
    }
    (gaps, missing)
}

/// The structure every complete event stream has: run_start first, run_end last, and for the steps in run
/// order a step_start, its phases, and its step_done before the next step starts; re-measures after them.
fn assert_well_formed(ev: &[Value], indices: &[u64], complete: bool) {
    let n = indices.len() as u64;
    assert!(ev.len() >= 2, "too few events: {ev:?}");
    assert_eq!(ev[0]["event"], "run_start", "first event");
    assert_eq!(ev.last().unwrap()["event"], "run_end", "last event");
    assert_eq!(named(ev, "run_start").len(), 1);
    assert_eq!(named(ev, "run_end").len(), 1);
    assert_eq!(ev[0]["steps"], n);
    // Every elapsed_s is a number and they never go back.
    let t: Vec<f64> = ev.iter().map(|e| e["elapsed_s"].as_f64().expect("elapsed_s")).collect();
    assert!(t.windows(2).all(|w| w[0] <= w[1]), "elapsed_s goes back: {t:?}");
    let mut current: Option<u64> = None;
    let mut next_k = 1;
    let mut done = Vec::new();
    for e in &ev[1..ev.len() - 1] {
        let name = e["event"].as_str().unwrap();
        if let Some(en) = e.get("n") {
            assert_eq!(*en, n, "{e}");
        }
        let k = e["k"].as_u64();
        if let Some(k) = k {
            assert_eq!(
                e["index"].as_u64().unwrap(),
                indices[(k - 1) as usize],
                "index of k={k}: {e}"
            );
        }
        match name {
            "step_start" => {
                assert_eq!(current, None, "step_start before the previous step_done: {e}");
                if e["remeasure"] == false {
                    assert_eq!(k, Some(next_k), "step_start out of order: {e}");
                    next_k += 1;
                } else {
                    assert_eq!(next_k, n + 1, "a re-measure before the last step: {e}");
                    assert!(done.contains(&k.unwrap()), "re-measure of a step not yet done: {e}");
                }
                current = k;
            }
            "phase" => {
                assert_eq!(k, current, "phase outside its step: {e}");
                assert!(["moving", "settling", "dwelling"].contains(&e["phase"].as_str().unwrap()));
            }
            "step_done" => {
                assert_eq!(k, current, "step_done without its step_start: {e}");
                current = None;
                done.push(k.unwrap());
            }
            "flagged" | "alarm" | "holding" | "resumed" => {}
            other => panic!("unknown event {other}: {e}"),
        }
    }
    if complete {
        assert_eq!(next_k, n + 1, "not every step started");
        assert_eq!(current, None, "the last step never finished");
    }
}

#[test]
fn events_follow_the_procedure_and_the_report_tells_what_the_recording_holds() {
    let dir = tempfile::tempdir().unwrap();
    let rec_path = dir.path().join("six.mcap");
    let rec = rec_path.to_str().unwrap();
    let out = ratectl(&[
        "run",
        "six-position",
        "--sim",
        "--seed",
        "5",
        "--time-scale",
        "50",
        "--dwell-s",
        "2",
        "--record",
        rec,
        "--events",
        "jsonl",
    ]);
    assert!(
        out.status.success(),
        "run failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let ev = events(&out.stdout);
    let indices = step_indices(&["six-position", "--dwell-s", "2"]);
    assert_eq!(indices.len(), 12);
    assert_well_formed(&ev, &indices, true);

    // run_start: the procedure, the recording, and the dry run's estimate.
    let dry = json_stdout(&ratectl(&[
        "run",
        "six-position",
        "--dwell-s",
        "2",
        "--dry-run",
        "--json",
    ]));
    let start = &ev[0];
    assert_eq!(start["procedure"], "six-position");
    assert_eq!(start["analysis"], "calibration");
    assert_eq!(start["recording"], rec);
    assert_eq!(start["estimated_duration_s"], dry["duration_s"]);
    let wall = start["estimated_wall_s"].as_f64().unwrap();
    assert!((wall - dry["duration_s"].as_f64().unwrap() / 50.0).abs() < 1e-9);

    // Every dwell is the procedure's 2000 samples, and starts where the recording's dwell_start says.
    let r = ratectl_tests::read_recording(&rec_path).unwrap();
    let done = named(&ev, "step_done");
    assert_eq!(
        done.len(),
        12 + named(&ev, "step_start")
            .iter()
            .filter(|e| e["remeasure"] == true)
            .count()
    );
    for d in &done {
        assert_eq!(d["dwell_samples"], 2000, "{d}");
        let index = d["index"].as_u64().unwrap() as u32;
        let first = d["first_sample"].as_u64().unwrap();
        assert!(
            r.events
                .iter()
                .any(|(_, e)| e.event == "dwell_start" && e.step == index && e.sample == first),
            "no dwell_start event of step {index} at sample {first} in the recording"
        );
    }

    // run_end names the report files, which are there.
    let end = ev.last().unwrap();
    assert_eq!(end["status"], 0);
    assert_eq!(end["result"], "ok");
    assert_eq!(end["recording"], rec);
    assert_eq!(end["steps_done"], 12);
    let json_path = dir.path().join("six.report.json");
    let txt_path = dir.path().join("six.report.txt");
    assert_eq!(end["report_json"], json_path.to_str().unwrap());
    assert_eq!(end["report_txt"], txt_path.to_str().unwrap());

    let report: Value = serde_json::from_slice(&std::fs::read(&json_path).unwrap()).unwrap();
    assert_eq!(report["procedure"]["name"], "six-position");
    assert_eq!(report["procedure"]["steps"], 12);
    assert_eq!(report["links"]["simulator"]["seed"], 5);
    assert_eq!(report["outcome"]["result"], "ok");
    assert_eq!(report["outcome"]["exit_status"], 0);
    assert_eq!(report["steps_done"], 12);
    assert_eq!(report["dwells"], done.len());
    assert!(report["duration_s"].as_f64().unwrap() > 0.0);
    assert!(report["started"].as_str().unwrap() <= report["ended"].as_str().unwrap());
    // The fit and verification are the ones the recording holds.
    let result = &report["result"];
    assert_eq!(result["calibration"], r.attachments["calibration.json"]);
    assert_eq!(result["verification"], r.attachments["verification.json"]);
    assert_eq!(result["fit"], r.attachments["fit.json"]);
    assert_eq!(result["recording"], rec);
    // The IMU link's counters: every frame decoded is a sample in the recording, and the gaps are the
    // recording's.
    let link = &report["faults"]["imu_link"];
    assert_eq!(link["frames"], r.imu.len() as u64);
    let (gaps, missing) = recorded_gaps(&r);
    assert_eq!(link["gaps"], gaps);
    assert_eq!(link["samples_missing"], missing);
    assert_eq!(link["crc_errors"], 0);
    // Flagged steps in the report are the flagged events, and the recording's step_flagged events.
    let flagged_events = named(&ev, "flagged").len();
    assert_eq!(report["faults"]["flagged"].as_array().unwrap().len(), flagged_events);
    // The files, with their sizes on disk.
    let files = report["files"].as_array().unwrap();
    assert_eq!(files.len(), 3, "{files:?}");
    for f in files {
        let path = Path::new(f["path"].as_str().unwrap());
        let size = std::fs::metadata(path).unwrap().len();
        assert_eq!(f["bytes"], size, "{f}");
    }
    assert_eq!(files[0]["role"], "recording");
    // The copy inside the recording, taken before it closed.
    let inside = &r.attachments["run_report.json"];
    assert_eq!(inside["outcome"]["result"], "ok");
    assert_eq!(inside["procedure"], report["procedure"]);
    assert_eq!(inside["result"]["calibration"], result["calibration"]);

    let text = std::fs::read_to_string(&txt_path).unwrap();
    assert!(text.contains("outcome: ok (exit status 0)"), "{text}");
    assert!(text.contains(&format!("IMU link: {} frames", r.imu.len())), "{text}");
    assert!(text.contains("verification over 12 steps"), "{text}");
    assert!(text.contains(rec), "{text}");
}

#[test]
fn events_are_refused_with_json_and_with_a_dry_run() {
    for other in ["--json", "--dry-run"] {
        let out = ratectl(&["run", "six-position", "--sim", "--events", "jsonl", other]);
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("--events") && err.contains(other), "{err}");
        assert!(out.stdout.is_empty());
    }
}

#[test]
fn a_run_that_cannot_start_still_ends_with_run_end() {
    let dir = tempfile::tempdir().unwrap();
    // A table link that does not exist: nothing opens, no recording, no report; the event says why.
    let out = ratectl(&[
        "run",
        "six-position",
        "--table",
        "acl+serial:///nonexistent/tty",
        "--imu",
        "spibridge+serial:///nonexistent/tty2",
        "--record",
        dir.path().join("x.mcap").to_str().unwrap(),
        "--events",
        "jsonl",
    ]);
    assert_eq!(out.status.code(), Some(1));
    let ev = events(&out.stdout);
    assert_eq!(ev.len(), 1, "{ev:?}");
    assert_eq!(ev[0]["event"], "run_end");
    assert_eq!(ev[0]["result"], "failed");
    assert_eq!(ev[0]["status"], 1);
    assert!(ev[0]["recording"].is_null());
    assert!(
        ev[0]["message"].as_str().unwrap().contains("/nonexistent/tty"),
        "{}",
        ev[0]
    );
    assert!(!dir.path().join("x.report.json").exists());
}

#[test]
fn an_interrupted_run_writes_its_report_and_run_end() {
    let dir = tempfile::tempdir().unwrap();
    let rec_path = dir.path().join("int.mcap");
    let mut child = ratectl_tests::Ratectl::new([
        "run",
        "thesis",
        "--sim",
        "--time-scale",
        "20",
        "--record",
        rec_path.to_str().unwrap(),
        "--events",
        "jsonl",
    ])
    .command()
    .stdout(Stdio::piped())
    .stderr(Stdio::piped())
    .spawn()
    .unwrap();
    let stderr = child.stderr.take().unwrap();
    let err_thread = std::thread::spawn(move || {
        let mut s = String::new();
        for l in BufReader::new(stderr).lines().map_while(Result::ok) {
            s += &l;
            s.push('\n');
        }
        s
    });
    let (tx, rx) = std::sync::mpsc::channel::<String>();
    let stdout = child.stdout.take().unwrap();
    let out_thread = std::thread::spawn(move || {
        for l in BufReader::new(stdout).lines().map_while(Result::ok) {
            let _ = tx.send(l);
        }
    });
    // Interrupt once three steps are done: in the fourth step.
    let mut lines = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let l = rx
            .recv_timeout(deadline.saturating_duration_since(Instant::now()))
            .expect("three step_done events within 120 s");
        let v: Value = serde_json::from_str(&l).unwrap_or_else(|e| panic!("not JSON ({e}): {l}"));
        lines.push(v.clone());
        if v["event"] == "step_done" && v["k"] == 3 {
            break;
        }
    }
    let ok = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap()
        .success();
    assert!(ok);
    let status = child.wait().unwrap();
    out_thread.join().unwrap();
    lines.extend(rx.try_iter().map(|l| serde_json::from_str::<Value>(&l).unwrap()));
    let stderr = err_thread.join().unwrap();
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert_eq!(status.code(), Some(130), "{stderr}");

    let indices = step_indices(&["thesis"]);
    assert_well_formed(&lines, &indices, false);
    let end = lines.last().unwrap();
    assert_eq!(end["status"], 130);
    assert_eq!(end["result"], "interrupted");
    assert!(end["message"].as_str().unwrap().contains("at rest"), "{end}");
    let done = named(&lines, "step_done").len() as u64;
    assert!(done >= 3);
    assert_eq!(end["steps_done"], done);

    let json_path = dir.path().join("int.report.json");
    assert_eq!(end["report_json"], json_path.to_str().unwrap());
    let report: Value = serde_json::from_slice(&std::fs::read(&json_path).unwrap()).unwrap();
    assert_eq!(report["outcome"]["result"], "interrupted");
    assert_eq!(report["outcome"]["exit_status"], 130);
    assert_eq!(report["steps_done"], done);
    assert!(report["result"].is_null(), "no fit after an interrupt");
    let r = ratectl_tests::read_recording(&rec_path).expect("the interrupted recording is readable");
    assert_eq!(report["faults"]["imu_link"]["frames"], r.imu.len() as u64);
    // The recording's completed dwells are the steps the events and the report count.
    let dwells = r.events.iter().filter(|(_, e)| e.event == "dwell_end").count() as u64;
    assert_eq!(dwells, done);
    assert_eq!(r.attachments["run_report.json"]["outcome"]["result"], "interrupted");
    let text = std::fs::read_to_string(dir.path().join("int.report.txt")).unwrap();
    assert!(text.contains("outcome: interrupted (exit status 130)"), "{text}");
}

/// With IMU frames lost and corrupted by the simulator (`sim-table --fault`), the report's link counters
/// are the driver's, and the gaps and missing samples are those of the recording.
#[test]
fn the_report_counts_the_imu_link_faults_the_recording_shows() {
    let dir = tempfile::tempdir().unwrap();
    let rec_path = dir.path().join("faulty.mcap");
    let sim = Sim::start(&[
        "--seed",
        "4",
        "--time-scale",
        "50",
        // Each burst is one gap: a dwell it falls in is measured again once, far below the three restarts
        // after which a step fails. (Forty samples dropped at random made a dozen gaps, and failed the run
        // whenever table-poll timing put them inside a dwell.)
        "--fault",
        "imu-drop:at=3000,samples=40",
        "--fault",
        "imu-crc:at=20000,samples=30",
    ]);
    let links = sim.pty_links();
    let out = ratectl(&with_links(
        &[
            "run",
            "six-position",
            "--dwell-s",
            "2",
            "--record",
            rec_path.to_str().unwrap(),
            "--events",
            "jsonl",
        ],
        &links,
    ));
    let ev = events(&out.stdout);
    let end = ev.last().unwrap();
    assert_eq!(end["event"], "run_end");
    let report: Value = serde_json::from_slice(&std::fs::read(dir.path().join("faulty.report.json")).unwrap()).unwrap();
    assert_eq!(report["outcome"]["result"], end["result"]);
    let r = ratectl_tests::read_recording(&rec_path).unwrap();
    let link = &report["faults"]["imu_link"];
    assert_eq!(link["frames"], r.imu.len() as u64);
    let (gaps, missing) = recorded_gaps(&r);
    assert!(gaps > 0, "the injected faults left no gap in the recording");
    assert_eq!(link["gaps"], gaps);
    assert_eq!(link["samples_missing"], missing);
    assert_eq!(link["crc_errors"], 30, "{link}");
    assert!(
        report["warnings"]
            .as_array()
            .unwrap()
            .iter()
            .any(|w| w.as_str().unwrap().contains("the IMU link had errors")),
        "{report}"
    );
}

/// On a terminal (tmux), the bar shows "step k/N", the phase and the ETA on one line below the log lines,
/// which it never garbles, and it is gone once the run ends; stdout (a file here) gets the result only. The
/// pane is wide enough that no log line wraps.
#[test]
fn the_progress_bar_shows_step_k_of_n_below_intact_log_lines() {
    let dir = tempfile::tempdir().unwrap();
    let out_path = dir.path().join("stdout.txt");
    let session = format!("ratectl-bar-{}", std::process::id());
    let cmd = format!(
        "{} run six-position --sim --time-scale 5 --dwell-s 2 --record {} > {}; echo EXIT=$?; sleep 600",
        bin("ratectl").display(),
        dir.path().join("bar.mcap").display(),
        out_path.display()
    );
    tmux(&["new-session", "-d", "-s", &session, "-x", "400", "-y", "40", &cmd]);
    struct Kill(String);
    impl Drop for Kill {
        fn drop(&mut self) {
            let _ = Command::new("tmux").args(["kill-session", "-t", &self.0]).status();
        }
    }
    let _kill = Kill(session.clone());
    let is_bar = |l: &str| l.contains(" · ETA ") || l.contains("] step ") || l.contains("] preparing");
    let deadline = Instant::now() + Duration::from_secs(120);
    let mut ks = BTreeSet::new();
    let exit_screen = loop {
        let screen: Vec<String> = tmux(&["capture-pane", "-p", "-t", &session])
            .lines()
            .map(str::to_string)
            .filter(|l| !l.trim().is_empty())
            .collect();
        if screen.iter().any(|l| l.starts_with("EXIT=")) {
            break screen;
        }
        assert!(
            Instant::now() < deadline,
            "the run did not end; screen:\n{}",
            screen.join("\n")
        );
        let bars: Vec<&String> = screen.iter().filter(|l| is_bar(l)).collect();
        assert!(
            bars.len() <= 1,
            "more than one bar line on the screen:\n{}",
            screen.join("\n")
        );
        if let Some(bar) = bars.first() {
            assert_eq!(
                Some(*bar),
                screen.last(),
                "the bar is not the last line:\n{}",
                screen.join("\n")
            );
            // `step k/12 #index "label": phase · ETA m:ss`
            if let Some(rest) = bar.split("] step ").nth(1) {
                let (k, tail) = rest.split_once("/12 #").unwrap_or_else(|| panic!("bar: {bar}"));
                let k: u32 = k.parse().unwrap_or_else(|_| panic!("bar: {bar}"));
                assert!((1..=12).contains(&k), "{bar}");
                assert!(tail.starts_with(&format!("{k} \"")), "{bar}");
                if tail.contains(" · ETA ") {
                    ks.insert(k);
                }
            }
        }
        // Log lines stay whole: a timestamp, a level, the message; never a piece of the bar inside.
        for l in screen.iter().filter(|l| !is_bar(l)) {
            assert!(
                l.starts_with("20") && (l.contains(" INFO ") || l.contains(" WARN ")),
                "a garbled line:\n{l}\nscreen:\n{}",
                screen.join("\n")
            );
        }
        std::thread::sleep(Duration::from_millis(150));
    };
    assert!(exit_screen.iter().any(|l| l == "EXIT=0"), "{}", exit_screen.join("\n"));
    assert!(
        !exit_screen.iter().any(|l| is_bar(l)),
        "the bar was left behind:\n{}",
        exit_screen.join("\n")
    );
    assert!(ks.len() >= 3, "saw the bar at steps {ks:?} only");
    let stdout = std::fs::read_to_string(&out_path).unwrap();
    assert!(stdout.contains("verification over 12 steps"), "{stdout}");
    assert!(!stdout.contains("ETA"), "{stdout}");
}

/// A run that fails mid-way (the table link goes silent: `sim-table --fault acl-drop`) still ends with its
/// report and a run_end event saying why.
#[test]
fn a_failed_run_writes_its_report_and_run_end() {
    let dir = tempfile::tempdir().unwrap();
    let rec_path = dir.path().join("failed.mcap");
    // 100000 samples at 20× are 5 s after the simulator starts: inside the thesis run (18 s at 20×).
    let sim = Sim::start(&["--seed", "2", "--time-scale", "20", "--fault", "acl-drop:at=100000"]);
    let links = sim.pty_links();
    let out = ratectl(&with_links(
        &[
            "run",
            "thesis",
            "--record",
            rec_path.to_str().unwrap(),
            "--events",
            "jsonl",
        ],
        &links,
    ));
    assert_eq!(out.status.code(), Some(1), "{}", String::from_utf8_lossy(&out.stderr));
    let ev = events(&out.stdout);
    assert_well_formed(&ev, &step_indices(&["thesis"]), false);
    let end = ev.last().unwrap();
    assert_eq!(end["status"], 1);
    assert_eq!(end["result"], "failed");
    let message = end["message"].as_str().unwrap();
    assert!(
        message.contains("run aborted") && message.contains("no whole reply"),
        "{end}"
    );
    let done = named(&ev, "step_done").len() as u64;
    assert!(done >= 1, "the link went silent before the first step: {end}");
    let report: Value = serde_json::from_slice(&std::fs::read(dir.path().join("failed.report.json")).unwrap()).unwrap();
    assert_eq!(report["outcome"]["result"], "failed");
    assert_eq!(report["outcome"]["exit_status"], 1);
    assert_eq!(report["outcome"]["message"], end["message"]);
    assert_eq!(report["steps_done"], done);
    assert!(report["result"].is_null());
    let r = ratectl_tests::read_recording(&rec_path).expect("the recording of a failed run is readable");
    assert_eq!(r.attachments["run_report.json"]["outcome"]["result"], "failed");
    assert_eq!(report["faults"]["imu_link"]["frames"], r.imu.len() as u64);
}

/// A knock inside step 3's dwell (`--sim-bump`, placed from a clean run's step_done events with the same
/// seed): the health monitor's alarms come as alarm events within the step, and the report lists the same
/// alarms as the recording's health_alarm events, and warns of them.
#[test]
fn health_alarms_reach_the_events_and_the_report() {
    let dir = tempfile::tempdir().unwrap();
    let run = |name: &str, extra: &[&str]| {
        let rec = dir.path().join(format!("{name}.mcap"));
        let mut args = vec![
            "run",
            "six-position",
            "--sim",
            "--seed",
            "9",
            "--time-scale",
            "50",
            "--record",
            rec.to_str().unwrap(),
            "--events",
            "jsonl",
        ];
        args.extend_from_slice(extra);
        let out = ratectl(&args);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        (events(&out.stdout), rec)
    };
    let (clean, _) = run("clean", &["--no-remeasure"]);
    assert!(
        named(&clean, "alarm").is_empty(),
        "alarms on a clean run: {:?}",
        named(&clean, "alarm")
    );
    // The samples a step's dwell spans shift a little from run to run with the host's load (the
    // sequencer reads the table in wall time). So the knock is placed from the clean run, and
    // placed again from the knock run itself in the rare case it fell outside that run's dwell.
    let dwell_of_step3 = |events: &[Value]| {
        let step3 = named(events, "step_done")
            .into_iter()
            .find(|e| e["k"] == 3)
            .cloned()
            .expect("a step_done for step 3");
        let first = step3["first_sample"].as_u64().unwrap();
        (first, first + step3["dwell_samples"].as_u64().unwrap())
    };
    const KNOCK_SAMPLES: u64 = 300;
    let mut dwell = dwell_of_step3(&clean);
    let mut attempt = 0;
    let (ev, rec, start) = loop {
        attempt += 1;
        let start = (dwell.0 + dwell.1) / 2 - KNOCK_SAMPLES / 2;
        let bump = format!("{start},{KNOCK_SAMPLES},50,0.5");
        let (ev, rec) = run("knock", &["--sim-bump", &bump]);
        dwell = dwell_of_step3(&ev);
        if dwell.0 <= start && start + KNOCK_SAMPLES <= dwell.1 {
            break (ev, rec, start);
        }
        assert!(
            attempt < 3,
            "the knock at samples {start}.. fell outside step 3's dwell {dwell:?} three times"
        );
    };
    assert_well_formed(&ev, &step_indices(&["six-position"]), true);
    let alarms = named(&ev, "alarm");
    assert!(!alarms.is_empty(), "no alarm for a knock at sample {start}");
    for a in &alarms {
        assert_eq!(a["k"], 3, "{a}");
        assert_eq!(a["index"], 3, "{a}");
    }
    let report: Value = serde_json::from_slice(&std::fs::read(dir.path().join("knock.report.json")).unwrap()).unwrap();
    let r = ratectl_tests::read_recording(&rec).unwrap();
    let recorded: Vec<(u64, String)> = r
        .events
        .iter()
        .filter(|(_, e)| e.event == "health_alarm")
        .map(|(_, e)| (u64::from(e.step), e.message.clone().unwrap_or_default()))
        .collect();
    let reported: Vec<(u64, String)> = report["faults"]["alarms"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| (a["step"].as_u64().unwrap(), a["message"].as_str().unwrap().to_string()))
        .collect();
    assert_eq!(reported, recorded);
    let from_events: Vec<(u64, String)> = alarms
        .iter()
        .map(|a| (a["index"].as_u64().unwrap(), a["message"].as_str().unwrap().to_string()))
        .collect();
    assert_eq!(from_events, recorded);
    let n = recorded.len();
    let warned = format!(
        "the IMU health monitor raised {n} alarm{}",
        if n == 1 { "" } else { "s" }
    );
    assert!(
        report["warnings"]
            .as_array()
            .unwrap()
            .iter()
            .any(|w| w.as_str().unwrap().starts_with(&warned)),
        "{report}"
    );
    let text = std::fs::read_to_string(dir.path().join("knock.report.txt")).unwrap();
    assert!(text.contains("step 3 ALARM: "), "{text}");
}
