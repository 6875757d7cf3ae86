//! Re-mounting by hand on a single-axis table, end to end: `sim-table --table-protocol aerosmith` as its
//! own process, `ratectl run --operator stdin`, and the test as the operator. It reads each instruction
//! ratectl prints, works out from its words alone how the IMU must sit in the cube, turns the simulated IMU
//! that way through the simulator's control port (as a person's hands would), and presses Enter.
//!
//! The simulator's IMU then sits where the words said, so a wrong instruction fails the gravity check and the
//! run; a wrong mount, on purpose, must be refused with what the IMU sees.

use nalgebra::Vector3;
use ratectl_recordings::EventKind;
use ratectl_tests::{control, json_stdout, mount_asked, read_recording, Ratectl, Sim};
use std::io::{BufRead, BufReader, Write};
use std::process::Stdio;
use std::time::Duration;

/// What the test does at each prompt: `Some(mount)` to mount this instead of what was asked (once).
type Mistake = Option<[f64; 3]>;

/// Runs `ratectl run <procedure> --operator stdin` on a single-axis Aerosmith simulator, playing the
/// operator; returns ratectl's output, what the operator saw, and the simulator.
fn run_with_operator(
    procedure: &str,
    link: &str,
    mut mistake: Mistake,
    extra: &[&str],
) -> (std::process::Output, Vec<String>, Sim, tempfile::TempDir) {
    let dir = tempfile::tempdir().unwrap();
    let sim = Sim::start(&[
        "--table-protocol",
        "aerosmith",
        "--seed",
        "19",
        "--time-scale",
        "50",
        "--acl-tcp",
        "127.0.0.1:0",
        "--imu-tcp",
        "127.0.0.1:0",
        "--control-tcp",
        "127.0.0.1:0",
    ]);
    let config = dir.path().join("station.toml");
    std::fs::write(&config, "[cube]\nsquareness_arcsec = 5\n").unwrap();
    let rec = dir.path().join("run.mcap");
    let (table, imu) = match link {
        "pty" => (
            format!("aerosmith+serial://{}", sim.acl_pty.as_ref().unwrap()),
            format!("spibridge+serial://{}", sim.imu_pty.as_ref().unwrap()),
        ),
        _ => (
            format!("aerosmith+tcp://{}", sim.acl_tcp.as_ref().unwrap()),
            format!("spibridge+tcp://{}", sim.imu_tcp.as_ref().unwrap()),
        ),
    };
    let mut cmd = Ratectl::new([
        "--config",
        config.to_str().unwrap(),
        "run",
        procedure,
        "--operator",
        "stdin",
        "--json",
        "--no-progress",
        "--record",
        rec.to_str().unwrap(),
        "--table",
        &table,
        "--imu",
        &imu,
    ])
    .args(extra)
    .command();
    let mut child = cmd
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stdin = child.stdin.take().unwrap();
    let stderr = child.stderr.take().unwrap();
    let control_addr = sim.control_tcp.clone().unwrap();
    let operator = std::thread::spawn(move || {
        let mut seen = Vec::new();
        let mut refusals = 0;
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            eprintln!("ratectl: {line}");
            seen.push(line.clone());
            if line.starts_with("operator: ") && line.contains("refused:") {
                refusals += 1;
                if refusals > 3 {
                    // A re-mount that keeps failing would wait for ever: give up, and the run fails.
                    let _ = stdin.write_all(b"abort\n");
                    continue;
                }
            }
            let Some(rest) = line
                .strip_prefix("operator: ")
                .and_then(|l| l.split_once(" Please "))
                .map(|(_, r)| r)
            else {
                continue;
            };
            let instruction = rest.split(". Then press Enter").next().unwrap();
            let mount = match mistake.take() {
                Some(wrong) => wrong,
                None => mount_asked(instruction),
            };
            let m = format!("mount {},{},{}", mount[0], mount[1], mount[2]);
            assert_eq!(control(&control_addr, &m), "ok", "{m}");
            // Hands off before the confirmation, as a person's are: the samples on their way were measured
            // before the turn (at 50× time, 0.2 s of wall time is 10 s of the IMU's).
            std::thread::sleep(Duration::from_millis(200));
            if stdin.write_all(b"\n").is_err() {
                break;
            }
        }
        seen
    });
    let out = child.wait_with_output().unwrap();
    let seen = operator.join().unwrap();
    let stderr_text = seen.join("\n");
    assert!(!stderr_text.contains("panicked"), "{stderr_text}");
    ratectl_tests::schema_check::assert_conforms(&rec);
    (
        std::process::Output {
            stderr: stderr_text.into_bytes(),
            ..out
        },
        seen,
        sim,
        dir,
    )
}

/// Every dwell of the recording measured what the simulated IMU (`truth`, its errors) outputs for its step's
/// reference specific force (within 0.01 g), and none lies between an operator step and its accepted
/// re-mount.
fn assert_dwells_match_their_steps(rec: &std::path::Path, truth: &serde_json::Value) {
    let model = serde_json::from_value::<ratectl_procedures::model::Calibration>(truth.clone())
        .unwrap()
        .model();
    let r = read_recording(rec).unwrap();
    let mut open: Option<(u64, [f64; 3])> = None;
    let mut remounting: Option<u64> = None;
    let mut dwells = 0;
    for (_, e) in &r.events {
        match e.event {
            EventKind::OperatorStep => remounting = Some(e.sample),
            EventKind::Remounted => remounting = None,
            EventKind::DwellStart => {
                assert!(remounting.is_none(), "a dwell began during a re-mount: {e:?}");
                open = Some((e.sample, e.specific_force_g.unwrap()));
            }
            EventKind::DwellEnd => {
                let (first, f) = open.take().expect("dwell_end without dwell_start");
                let xs: Vec<_> = r
                    .imu
                    .iter()
                    .filter(|s| s.counter >= first && s.counter <= e.sample)
                    .collect();
                assert!(!xs.is_empty());
                let mean: Vector3<f64> =
                    xs.iter().map(|s| Vector3::from(s.accel_g)).sum::<Vector3<f64>>() / xs.len() as f64;
                let want = model.accel_output_g(&Vector3::from(f));
                assert!(
                    (mean - want).amax() < 0.01,
                    "step {}: the dwell's accelerometers read {mean}, the IMU gives {want} for its reference",
                    e.step
                );
                dwells += 1;
            }
            _ => {}
        }
    }
    assert!(dwells > 0);
}

fn thesis_on_one_axis(link: &str) {
    let (out, seen, sim, dir) = run_with_operator("thesis", link, None, &[]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    // The six faces up: five re-mounts from the start (z up), each accepted at once.
    let asked = seen
        .iter()
        .filter(|l| l.starts_with("operator: ") && l.contains(" Please "))
        .count();
    assert!(asked >= 5, "{asked} operator steps:\n{stderr}");
    assert!(!stderr.contains("re-mount refused"), "{stderr}");
    let doc = json_stdout(&out);
    ratectl_tests::assert_recovers_truth(&doc, &sim.truth);
    let rec = dir.path().join("run.mcap");
    assert_dwells_match_their_steps(&rec, &sim.truth);
    // The recording alone gives the same fit, the cube's squareness in its σ (placements from its events).
    let offline = json_stdout(&ratectl_tests::ratectl(&["fit", rec.to_str().unwrap(), "--json"]));
    ratectl_tests::assert_same_numbers(&doc["calibration"], &offline["calibration"]);

    // Left at rest, servo off.
    assert_eq!(ratectl_tests::aerosmith(sim.acl_tcp.as_ref().unwrap(), "PVE"), "0");
}

/// The thesis as a cube on a single axis allows it, the test turning the cube at every prompt: the fit
/// recovers the truth within its σ, over the table's serial line.
#[test]
fn single_axis_thesis_with_the_test_as_operator_recovers_the_truth_over_pty() {
    thesis_on_one_axis("pty");
}

/// The same over TCP (a serial-to-Ethernet converter).
#[test]
fn single_axis_thesis_with_the_test_as_operator_recovers_the_truth_over_tcp() {
    thesis_on_one_axis("tcp");
}

/// The operator puts the wrong face up: ratectl says what the IMU sees and asks again; the right mount is
/// then accepted, and nothing of the wrong one is in any dwell.
#[test]
fn a_wrong_face_is_refused_with_what_the_imu_sees_and_never_recorded() {
    // six-position starts z up; its first re-mount asks for +x up. The operator puts +y up instead (roll +90
    // takes IMU y to platform z).
    let (out, seen, sim, dir) = run_with_operator("six-position", "pty", Some([90.0, 0.0, 0.0]), &["--dwell-s", "1"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let refused: Vec<&String> = seen
        .iter()
        .filter(|l| l.starts_with("operator: ") && l.contains("refused:"))
        .collect();
    assert_eq!(refused.len(), 1, "{stderr}");
    assert!(
        refused[0].contains("+y is up, expected +x"),
        "the refusal says what the IMU sees: {}",
        refused[0]
    );
    let r = read_recording(&dir.path().join("run.mcap")).unwrap();
    let kinds: Vec<EventKind> = r.events.iter().map(|(_, e)| e.event).collect();
    assert_eq!(kinds.iter().filter(|k| **k == EventKind::RemountRefused).count(), 1);
    assert_eq!(kinds.iter().filter(|k| **k == EventKind::Remounted).count(), 5);
    assert_dwells_match_their_steps(&dir.path().join("run.mcap"), &sim.truth);
}

/// Without an operator, a procedure that needs a re-mount is refused before anything moves, with the first
/// instruction; a run that needs none goes ahead.
#[test]
fn a_re_mount_without_an_operator_is_refused_before_anything_moves() {
    let dir = tempfile::tempdir().unwrap();
    let sim = Sim::start(&[
        "--table-protocol",
        "aerosmith",
        "--time-scale",
        "20",
        "--acl-tcp",
        "127.0.0.1:0",
    ]);
    let config = dir.path().join("station.toml");
    std::fs::write(&config, "[cube]\nsquareness_arcsec = 5\n").unwrap();
    let table = format!("aerosmith+tcp://{}", sim.acl_tcp.as_ref().unwrap());
    let imu = format!("spibridge+serial://{}", sim.imu_pty.as_ref().unwrap());
    for operator in [None, Some("fail")] {
        let mut args = vec![
            "--config",
            config.to_str().unwrap(),
            "run",
            "six-position",
            "--table",
            &table,
            "--imu",
            &imu,
        ];
        if let Some(o) = operator {
            args.extend(["--operator", o]);
        }
        let out = Ratectl::new(&args).output();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success());
        assert!(
            stderr.contains("re-mounts the IMU by hand 5 time(s), first before step 4")
                && stderr.contains("turn the cube so that the IMU's +x axis points up")
                && stderr.contains("--operator stdin"),
            "{stderr}"
        );
        assert_eq!(ratectl_tests::aerosmith(sim.acl_tcp.as_ref().unwrap(), "PVE"), "0");
    }
    // Without [cube]: the station must describe it.
    let out = Ratectl::new([
        "run",
        "six-position",
        "--operator",
        "stdin",
        "--table",
        &table,
        "--imu",
        &imu,
    ])
    .output();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains("[cube]"), "{stderr}");
}
