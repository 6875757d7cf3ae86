//! Write → read tests of recordings, in Rust and with the official Python MCAP readers.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use ratectl_drivers::bridge::ImuSample;
use ratectl_drivers::can::{CanId, Frame};
use ratectl_drivers::table::{AxisState, Interlock, Mode};
use ratectl_recordings::{read, Error, EventKind, ProcedureEvent, Recorder, RunMeta};

const RATE_HZ: f64 = 2000.0;
const N: u64 = 300;
/// Start beyond 2^32 so the reader has to recover the counter's high bits.
const FIRST: u64 = (1 << 32) + 65_530;

fn sample(i: u64) -> ImuSample {
    let x = i as f64;
    ImuSample {
        counter: FIRST + i,
        gyro_dps: [0.1 * x, -250.0 + x, 800.0 * (x / N as f64)],
        accel_g: [0.001 * x, -1.0, 1.0 - 0.002 * x],
        // Steps of the 0.1 °C word every 50 samples, and one DIAG_STAT flag: all must come back.
        temp_c: 25.0 + 0.1 * (i / 50) as f64,
        diag: if (150..153).contains(&i) { 0x0004 } else { 0 },
        mag_ut: None,
    }
}

/// The raw frames recorded beside the samples: classical standard and extended, and FD.
fn can_frames() -> Vec<Frame> {
    vec![
        Frame::new(CanId::standard(0x123).unwrap(), &[1, 2, 3]).unwrap(),
        Frame::new(CanId::extended(0x18F0_2A80).unwrap(), &[0xFF; 8]).unwrap(),
        Frame::new_fd(CanId::standard(0x7FF).unwrap(), &[7; 24]).unwrap(),
        Frame::new(CanId::extended(0x5).unwrap(), &[]).unwrap(),
    ]
}

fn states() -> [AxisState; 3] {
    [
        AxisState {
            position_deg: 10.5,
            rate_dps: 0.0,
            accel_dps2: 0.0,
            mode: Mode::Position,
            interlock: Interlock::Close,
        },
        AxisState {
            position_deg: -90.0,
            rate_dps: 100.0,
            accel_dps2: -2.5,
            mode: Mode::Rate,
            interlock: Interlock::Close,
        },
        AxisState {
            position_deg: 0.0,
            rate_dps: 0.0,
            accel_dps2: 0.0,
            mode: Mode::Off,
            interlock: Interlock::Open,
        },
    ]
}

fn event(event: EventKind, sample: u64) -> ProcedureEvent {
    ProcedureEvent {
        event,
        step: 3,
        kind: Some("rate".into()),
        specific_force_g: Some([0.0, 0.0, 1.0]),
        angular_rate_dps: Some([0.0, 100.0, 0.0]),
        sample,
        message: (event == EventKind::StepFlagged).then(|| "rate ripple 0.2%".to_string()),
    }
}

/// Writes the standard small recording and returns its path; `finish` false leaves it to Drop.
fn write_recording(dir: &Path, finish: bool) -> PathBuf {
    let path = dir.join("run.mcap");
    let meta = RunMeta {
        procedure: "six-position + rate".into(),
        sample_rate_hz: RATE_HZ,
        extra: BTreeMap::from([("imu".into(), "ADIS16465-2".into())]),
    };
    let mut rec = Recorder::create(&path, meta).unwrap();
    let t0 = rec.imu_time_ns(FIRST);
    rec.write_event(t0, &event(EventKind::RunStart, FIRST)).unwrap();
    for i in 0..N {
        rec.write_imu(&sample(i)).unwrap();
        if i % 100 == 0 {
            rec.write_table_state(rec.imu_time_ns(FIRST + i), &states()).unwrap();
        }
        if i == 10 {
            rec.write_can_frames(rec.imu_time_ns(FIRST + i), &can_frames()).unwrap();
        }
    }
    rec.write_event(
        rec.imu_time_ns(FIRST + N - 1),
        &event(EventKind::StepFlagged, FIRST + N - 1),
    )
    .unwrap();
    rec.attach_json("calibration.json", &serde_json::json!({"gyro_scale": [1.0, 1.0, 1.0]}))
        .unwrap();
    rec.write_metadata("ratectl.site", BTreeMap::from([("latitude_deg".into(), "48.1".into())]))
        .unwrap();
    if finish {
        rec.finish().unwrap();
    } else {
        drop(rec);
    }
    path
}

fn assert_close(a: f64, b: f64, tol: f64, what: &str) {
    assert!((a - b).abs() <= tol, "{what}: {a} vs {b}");
}

#[test]
fn round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let rec = read(&write_recording(dir.path(), true)).unwrap();

    assert_eq!(rec.meta["ratectl.run"]["procedure"], "six-position + rate");
    assert_eq!(rec.meta["ratectl.run"]["sample_rate_hz"], "2000");
    assert_eq!(rec.sample_rate_hz, RATE_HZ);
    assert_eq!(rec.meta["ratectl.run"]["imu"], "ADIS16465-2");
    assert_eq!(rec.meta["ratectl.site"]["latitude_deg"], "48.1");

    assert_eq!(rec.imu.len(), N as usize);
    for (i, s) in rec.imu.iter().enumerate() {
        let want = sample(i as u64);
        assert_eq!(s.counter, want.counter, "counter of sample {i}");
        for k in 0..3 {
            assert_close(s.gyro_dps[k], want.gyro_dps[k], 1e-9, "gyro");
            assert_close(s.accel_g[k], want.accel_g[k], 1e-12, "accel");
            assert_eq!((s.temp_c, s.diag), (want.temp_c, want.diag), "status of sample {i}");
        }
    }

    assert_eq!(rec.table_states.len(), 3);
    let (t, v) = &rec.table_states[1];
    assert_eq!(*t, ((FIRST + 100) as f64 / RATE_HZ * 1e9).round() as u64);
    assert_eq!(v["axes"][1]["axis"], 2);
    assert_eq!(v["axes"][1]["name"], "middle");
    assert_eq!(v["axes"][1]["rate_dps"], 100.0);
    assert_eq!(v["axes"][1]["acceleration_dps2"], -2.5);
    assert_eq!(v["axes"][1]["mode"], "Rate");
    assert_eq!(v["axes"][2]["interlock"], "Open");
    assert_eq!(v["axes"][0]["position_deg"], 10.5);

    assert_eq!(rec.events.len(), 2);
    assert_eq!(rec.events[0].1, event(EventKind::RunStart, FIRST));
    assert_eq!(rec.events[1].1, event(EventKind::StepFlagged, FIRST + N - 1));
    assert_eq!(rec.attachments["calibration.json"]["gyro_scale"][2], 1.0);
    assert_eq!(rec.can_frames, can_frames());
}

#[test]
fn a_copy_with_a_derived_channel_keeps_everything_and_adds_the_rows() {
    let dir = tempfile::tempdir().unwrap();
    let src = write_recording(dir.path(), true);
    let dst = dir.path().join("copy.mcap");
    let rows = (0..5u64).map(|i| (FIRST + 10 * i, serde_json::json!({"i": i})));
    ratectl_recordings::copy_with_json_channel(&src, &dst, "/kalman/bias", "ratectl.KalmanBias", RATE_HZ, rows)
        .unwrap();
    let (a, b) = (read(&src).unwrap(), read(&dst).unwrap());
    assert_eq!(
        a, b,
        "the copy holds the same samples, states, events, metadata and attachments"
    );
    let bytes = std::fs::read(&dst).unwrap();
    let added: Vec<_> = mcap::MessageStream::new(&bytes)
        .unwrap()
        .map(Result::unwrap)
        .filter(|m| m.channel.topic == "/kalman/bias")
        .collect();
    assert_eq!(added.len(), 5);
    assert_eq!(added[3].log_time, ((FIRST + 30) as f64 / RATE_HZ * 1e9).round() as u64);
    let v: serde_json::Value = serde_json::from_slice(&added[3].data).unwrap();
    assert_eq!(v["i"], 3);
    let e = ratectl_recordings::copy_with_json_channel(
        &dir.path().join("missing.mcap"),
        &dst,
        "/x",
        "x",
        RATE_HZ,
        std::iter::empty(),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("missing.mcap"), "{e}");
}

#[test]
fn dropped_recorder_still_leaves_a_readable_file() {
    let dir = tempfile::tempdir().unwrap();
    let rec = read(&write_recording(dir.path(), false)).unwrap();
    assert_eq!(rec.imu.len(), N as usize);
    assert_eq!(rec.events.len(), 2);
}

/// A file cut inside a chunk (a recorder killed or stalled while writing it): `recover` keeps the chunks
/// flushed before, and counts as lost exactly the bytes after the last whole record. The flush boundaries
/// come from the file's size on disk after each flush.
#[test]
fn recover_keeps_the_flushed_chunks_and_says_how_many_bytes_were_lost() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("flushed.mcap");
    let meta = RunMeta {
        procedure: "six-position".into(),
        sample_rate_hz: RATE_HZ,
        extra: BTreeMap::new(),
    };
    let mut rec = Recorder::create(&path, meta).unwrap();
    let mut boundaries = Vec::new();
    for i in 0..1000 {
        rec.write_imu(&sample(i)).unwrap();
        if (i + 1) % 200 == 0 {
            rec.flush().unwrap();
            boundaries.push((i + 1, std::fs::metadata(&path).unwrap().len()));
        }
    }
    rec.finish().unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let (kept_samples, at) = boundaries[2];
    let next = boundaries[3].1;
    for lost in [1, 9, (next - at) / 2] {
        let cut = dir.path().join(format!("cut{lost}.mcap"));
        std::fs::write(&cut, &bytes[..(at + lost) as usize]).unwrap();
        let out = dir.path().join(format!("rec{lost}.mcap"));
        let r = ratectl_recordings::recover(&cut, &out).unwrap();
        assert!(r.damage.is_some(), "{r:?}");
        assert_eq!((r.file_bytes, r.lost_bytes), (at + lost, lost), "{r:?}");
        assert_eq!(read(&out).unwrap().imu.len() as u64, kept_samples);
    }
    let whole = ratectl_recordings::recover(&path, &dir.path().join("whole.mcap")).unwrap();
    assert_eq!((whole.damage, whole.lost_bytes), (None, 0));
}

#[test]
fn truncated_and_foreign_files_are_errors_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_recording(dir.path(), true);
    let bytes = std::fs::read(&path).unwrap();
    for cut in [bytes.len() - 1, bytes.len() / 2, 12] {
        let short = dir.path().join(format!("cut{cut}.mcap"));
        std::fs::write(&short, &bytes[..cut]).unwrap();
        let e = read(&short).unwrap_err();
        assert!(matches!(e, Error::Truncated { .. }), "{e:?}");
        let msg = e.to_string();
        assert!(
            msg.contains(&format!("cut{cut}.mcap")) && msg.contains("truncated"),
            "{msg}"
        );
    }
    let junk = dir.path().join("junk.mcap");
    std::fs::write(&junk, b"hello, not an mcap file at all").unwrap();
    let msg = read(&junk).unwrap_err().to_string();
    assert!(msg.contains("junk.mcap") && msg.contains("not an MCAP file"), "{msg}");
    let missing = dir.path().join("missing.mcap");
    let msg = read(&missing).unwrap_err().to_string();
    assert!(msg.contains("missing.mcap"), "{msg}");
}

#[test]
fn file_without_imu_channel_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("other.mcap");
    let mut w = mcap::Writer::new(std::io::BufWriter::new(std::fs::File::create(&path).unwrap())).unwrap();
    w.add_channel(0, "/other", "json", &BTreeMap::new()).unwrap();
    w.finish().unwrap();
    drop(w);
    let msg = read(&path).unwrap_err().to_string();
    assert!(msg.contains("other.mcap") && msg.contains("no /imu channel"), "{msg}");
}

#[test]
fn bad_sample_rate_is_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let meta = RunMeta {
        procedure: "x".into(),
        sample_rate_hz: 0.0,
        extra: BTreeMap::new(),
    };
    let e = Recorder::create(&dir.path().join("r.mcap"), meta).unwrap_err();
    assert!(e.to_string().contains("sample_rate_hz"), "{e}");
}

/// What `tests/read_back.py` (the official Python readers, `pip install mcap mcap-ros2-support`) makes of
/// a recording.
fn read_back_py(path: &Path) -> serde_json::Value {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/read_back.py");
    let run = Command::new("python3")
        .arg(&script)
        .arg(path)
        .output()
        .unwrap_or_else(|e| {
            panic!("cannot run python3 ({e}): install Python 3 and `pip install mcap mcap-ros2-support`")
        });
    assert!(
        run.status.success(),
        "read_back.py failed (needs `pip install mcap mcap-ros2-support`):\n{}",
        String::from_utf8_lossy(&run.stderr)
    );
    serde_json::from_slice(&run.stdout).unwrap()
}

/// The field of sample `i` of the 9-axis recording, in µT; samples 100..110 have none (a lost
/// magnetometer frame on CAN, say).
fn mag_ut(i: u64) -> Option<[f64; 3]> {
    let x = i as f64;
    (!(100..110).contains(&i)).then(|| [21.5 + 0.01 * x, -1.25 * (x / N as f64), -43.07 + x * 1e-3])
}

/// A recording of a 9-axis IMU: the standard samples with a magnetometer.
fn write_mag_recording(dir: &Path) -> PathBuf {
    let path = dir.join("mag.mcap");
    let meta = RunMeta {
        procedure: "mag".into(),
        sample_rate_hz: RATE_HZ,
        extra: BTreeMap::new(),
    };
    let mut rec = Recorder::create(&path, meta).unwrap();
    for i in 0..N {
        rec.write_imu(&ImuSample {
            mag_ut: mag_ut(i),
            ..sample(i)
        })
        .unwrap();
    }
    rec.finish().unwrap();
    path
}

#[test]
fn magnetometer_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let rec = read(&write_mag_recording(dir.path())).unwrap();
    assert_eq!(rec.imu.len(), N as usize);
    for (i, s) in rec.imu.iter().enumerate() {
        let want = mag_ut(i as u64);
        assert_eq!(s.counter, sample(i as u64).counter);
        match (s.mag_ut, want) {
            (None, None) => {}
            (Some(got), Some(want)) => {
                for k in 0..3 {
                    // µT → T → µT in f64: a few ulps.
                    assert_close(got[k], want[k], 1e-12, "mag µT");
                }
            }
            (got, want) => panic!("sample {i}: mag {got:?}, want {want:?}"),
        }
    }
    // The 6-axis recording reads back without.
    let plain = read(&write_recording(dir.path(), true)).unwrap();
    assert!(plain.imu.iter().all(|s| s.mag_ut.is_none()));
}

/// `/imu/mag` decoded by mcap-ros2-support as `sensor_msgs/msg/MagneticField`: tesla, zero (unknown)
/// covariance, the `/imu` message's stamp and sequence.
#[test]
fn python_mcap_ros2_reads_the_magnetic_field() {
    let dir = tempfile::tempdir().unwrap();
    let out = read_back_py(&write_mag_recording(dir.path()));
    let topic = &out["topics"]["/imu/mag"];
    assert_eq!(topic["schema"], "sensor_msgs/msg/MagneticField");
    assert_eq!(topic["schema_encoding"], "ros2msg");
    assert_eq!(topic["message_encoding"], "cdr");
    let with_mag: Vec<u64> = (0..N).filter(|&i| mag_ut(i).is_some()).collect();
    assert_eq!(topic["count"], with_mag.len());
    let mags = out["mag"].as_array().unwrap();
    assert_eq!(mags.len(), with_mag.len());
    let imu = out["imu"].as_array().unwrap();
    for (m, &i) in mags.iter().zip(&with_mag) {
        let want = mag_ut(i).unwrap();
        let counter = sample(i).counter;
        let ns = (counter as f64 / RATE_HZ * 1e9).round() as u64;
        assert_eq!(m["sequence"], counter as u32, "sample {i}");
        assert_eq!(m["log_time"], ns);
        let im = &imu[i as usize];
        assert_eq!(
            (&m["sec"], &m["nanosec"]),
            (&im["sec"], &im["nanosec"]),
            "stamp of sample {i}"
        );
        assert_eq!(m["frame_id"], "imu");
        assert_eq!(m["magnetic_field_covariance"], serde_json::json!(vec![0.0; 9]));
        for k in 0..3 {
            let t = m["magnetic_field"][k].as_f64().unwrap();
            assert_close(t, want[k] * 1e-6, 1e-18, "tesla");
        }
    }
}

/// The official Python readers (`pip install mcap mcap-ros2-support`) must decode the file.
#[test]
fn python_mcap_ros2_reads_the_recording() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_recording(dir.path(), true);
    let out = read_back_py(&path);
    assert!(
        out["topics"].get("/imu/mag").is_none(),
        "a 6-axis recording has no /imu/mag channel"
    );
    assert_eq!(out["mag"], serde_json::json!([]));

    let imu_topic = &out["topics"]["/imu"];
    assert_eq!(imu_topic["message_encoding"], "cdr");
    assert_eq!(imu_topic["schema"], "sensor_msgs/msg/Imu");
    assert_eq!(imu_topic["schema_encoding"], "ros2msg");
    assert_eq!(imu_topic["count"], N);
    assert_eq!(out["topics"]["/table/state"]["schema"], "ratectl.TableState");
    assert_eq!(out["topics"]["/table/state"]["schema_encoding"], "jsonschema");
    assert_eq!(out["topics"]["/procedure/events"]["schema"], "ratectl.ProcedureEvent");
    assert_eq!(out["topics"]["/procedure/events"]["message_encoding"], "json");

    let imu = out["imu"].as_array().unwrap();
    assert_eq!(imu.len(), N as usize);
    for (i, m) in imu.iter().enumerate() {
        let want = sample(i as u64);
        let ns = (want.counter as f64 / RATE_HZ * 1e9).round() as u64;
        assert_eq!(m["sequence"], want.counter as u32, "sequence {i}");
        assert_eq!(m["log_time"], ns);
        assert_eq!(m["publish_time"], ns);
        assert_eq!(m["sec"], ns / 1_000_000_000);
        assert_eq!(m["nanosec"], ns % 1_000_000_000);
        assert_eq!(m["frame_id"], "imu");
        assert_eq!(m["orientation"], serde_json::json!([0.0, 0.0, 0.0, 0.0]));
        assert_eq!(m["orientation_covariance"][0], -1.0);
        assert_eq!(m["orientation_covariance"][4], 0.0);
        assert_eq!(m["angular_velocity_covariance"][0], 0.0);
        for k in 0..3 {
            let w = m["angular_velocity"][k].as_f64().unwrap();
            assert_close(w, want.gyro_dps[k].to_radians(), 1e-12, "rad/s");
            let a = m["linear_acceleration"][k].as_f64().unwrap();
            assert_close(a, want.accel_g[k] * 9.80665, 1e-12, "m/s²");
        }
    }
    assert_eq!(out["json"]["/table/state"][0]["value"]["axes"][0]["name"], "inner");
    assert_eq!(out["json"]["/procedure/events"][1]["value"]["event"], "step_flagged");
    assert_eq!(out["metadata"]["ratectl.run"]["sample_rate_hz"], "2000");
    assert_eq!(out["attachments"]["calibration.json"]["media_type"], "application/json");
    assert_eq!(out["attachments"]["calibration.json"]["value"]["gyro_scale"][0], 1.0);

    let can_topic = &out["topics"]["/can/frames"];
    assert_eq!(can_topic["schema"], "ratectl_msgs/msg/CanFrame");
    assert_eq!(can_topic["message_encoding"], "cdr");
    let frames = out["can"].as_array().unwrap();
    assert_eq!(frames.len(), can_frames().len());
    for (m, f) in frames.iter().zip(can_frames()) {
        assert_eq!(m["id"], f.id().raw());
        assert_eq!(m["is_extended"], f.id().is_extended());
        assert_eq!(m["is_fd"], f.is_fd());
        assert_eq!(m["data"], serde_json::json!(f.data()));
        assert_eq!(m["log_time"], ((FIRST + 10) as f64 / RATE_HZ * 1e9).round() as u64);
    }
}

/// Sample `i` of fixture unit `k`: the standard sample, offset per unit so the streams cannot be confused.
fn unit_sample(k: u64, i: u64) -> ImuSample {
    let s = sample(i);
    ImuSample {
        gyro_dps: s.gyro_dps.map(|w| w + 10.0 * k as f64),
        accel_g: s.accel_g.map(|a| a - 0.1 * k as f64),
        temp_c: s.temp_c + k as f64,
        ..s
    }
}

/// A fixture's units on `/imu/<name>`, each with its own status: read back per unit by our reader, and
/// listed with the right schema and message count by the official reader.
#[test]
fn fixture_units_round_trip_on_their_own_channels() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("fixture.mcap");
    let meta = RunMeta {
        procedure: "thesis".into(),
        sample_rate_hz: RATE_HZ,
        extra: BTreeMap::new(),
    };
    let names = ["u1", "bay-2", "u_3"];
    let mut rec = Recorder::create(&path, meta).unwrap();
    for i in 0..N {
        for (k, name) in names.iter().enumerate() {
            // The third unit's link fails half way: its stream just ends.
            if k == 2 && i >= N / 2 {
                continue;
            }
            rec.write_unit_imu(name, &unit_sample(k as u64, i)).unwrap();
        }
    }
    assert!(
        rec.write_unit_imu("status", &sample(0)).is_err(),
        "a unit may not be called status"
    );
    assert!(rec.write_unit_imu("a/b", &sample(0)).is_err());
    rec.finish().unwrap();

    let r = read(&path).unwrap();
    assert!(r.imu.is_empty());
    assert_eq!(r.units.keys().collect::<Vec<_>>(), ["bay-2", "u1", "u_3"]);
    for (k, name) in names.iter().enumerate() {
        let got = &r.units[*name];
        let n = if k == 2 { N / 2 } else { N };
        assert_eq!(got.len() as u64, n, "{name}");
        for (i, s) in got.iter().enumerate() {
            let want = unit_sample(k as u64, i as u64);
            assert_eq!(s.counter, want.counter);
            for a in 0..3 {
                assert_close(s.gyro_dps[a], want.gyro_dps[a], 1e-9, "gyro");
                assert_close(s.accel_g[a], want.accel_g[a], 1e-12, "accel");
            }
            assert_close(s.temp_c, want.temp_c, 1e-9, "temperature");
            assert_eq!(s.diag, want.diag);
        }
    }
    let out = read_back_py(&path);
    for (k, name) in names.iter().enumerate() {
        let topic = &out["topics"][format!("/imu/{name}")];
        assert_eq!(topic["schema"], "sensor_msgs/msg/Imu", "{name}");
        assert_eq!(topic["count"], if k == 2 { N / 2 } else { N }, "{name}");
        assert!(out["topics"][format!("/imu/{name}/status")]["count"].as_u64().unwrap() > 0);
        let decoded = out["units"][format!("/imu/{name}")].as_array().unwrap();
        assert_eq!(decoded.len(), r.units[*name].len());
        for (m, s) in decoded.iter().zip(&r.units[*name]) {
            assert_eq!(m[0].as_u64().unwrap(), s.counter & 0xFFFF_FFFF);
            assert_close(m[1].as_f64().unwrap(), s.accel_g[0] * 9.80665, 1e-9, "accel x m/s²");
        }
    }
}
