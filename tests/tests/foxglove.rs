//! The live view (`--foxglove`) during a simulated thesis run, read by Foxglove's own client library
//! (`@foxglove/ws-protocol` with `@foxglove/cdr`, in Node: tests/foxglove/live-client.mjs) beside a viewer that
//! subscribes to everything and never reads; and refused from another host.
//!
//! What must hold: the client's messages are the recording's, value for value; the stalled viewer costs the
//! recording nothing and its losses are counted; a viewer cannot publish or set anything; and by default no
//! other host can connect.

use ratectl_tests::{read_recording, Ratectl};
use serde_json::Value;
use std::collections::BTreeMap;
use std::net::{IpAddr, TcpStream, UdpSocket};
use std::path::Path;
use std::process::Command;
use std::time::Duration;

fn client_dir() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("foxglove")
}

/// Numbers equal as f64 (JSON from JavaScript writes 90 where Rust writes 90.0), the rest structurally.
fn same_json(a: &Value, b: &Value) -> bool {
    match (a, b) {
        (Value::Number(x), Value::Number(y)) => x.as_f64() == y.as_f64(),
        (Value::Array(x), Value::Array(y)) => x.len() == y.len() && x.iter().zip(y).all(|(p, q)| same_json(p, q)),
        (Value::Object(x), Value::Object(y)) => {
            x.len() == y.len() && x.iter().all(|(k, v)| y.get(k).is_some_and(|w| same_json(v, w)))
        }
        _ => a == b,
    }
}

/// This machine's address on its default route: another host's view of it.
fn non_loopback_ip() -> IpAddr {
    let s = UdpSocket::bind("0.0.0.0:0").unwrap();
    // A UDP connect sends nothing: it only picks the route, and with it the source address.
    s.connect("192.0.2.1:9")
        .expect("this machine has no route off loopback to test with");
    let ip = s.local_addr().unwrap().ip();
    assert!(!ip.is_loopback() && !ip.is_unspecified(), "{ip}");
    ip
}

/// A viewer that subscribes to every channel advertised and then never reads again.
fn stalled_viewer(url: &str) -> tungstenite::WebSocket<TcpStream> {
    use tungstenite::client::IntoClientRequest;
    let mut req = url.into_client_request().unwrap();
    req.headers_mut()
        .insert("Sec-WebSocket-Protocol", "foxglove.websocket.v1".parse().unwrap());
    let stream = TcpStream::connect(url.trim_start_matches("ws://")).unwrap();
    let (mut ws, resp) = tungstenite::client(req, stream).expect("the live view's handshake");
    assert_eq!(resp.headers()["Sec-WebSocket-Protocol"], "foxglove.websocket.v1");
    loop {
        let m = ws.read().expect("the live view's first messages");
        let Ok(v) = serde_json::from_str::<Value>(m.to_text().unwrap_or("")) else {
            continue;
        };
        if v["op"] == "advertise" {
            let subs: Vec<Value> = v["channels"]
                .as_array()
                .unwrap()
                .iter()
                .enumerate()
                .map(|(i, c)| serde_json::json!({"id": i, "channelId": c["id"]}))
                .collect();
            ws.send(tungstenite::Message::text(
                serde_json::json!({"op": "subscribe", "subscriptions": subs}).to_string(),
            ))
            .unwrap();
            return ws;
        }
    }
}

/// The recording's messages, raw: topic → (log time, bytes), in order.
fn recorded(path: &Path) -> BTreeMap<String, Vec<(u64, Vec<u8>)>> {
    let bytes = std::fs::read(path).unwrap();
    let mut out: BTreeMap<String, Vec<(u64, Vec<u8>)>> = BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        out.entry(m.channel.topic.clone())
            .or_default()
            .push((m.log_time, m.data.to_vec()));
    }
    out
}

/// An `/imu` payload decoded by our own reader's types, as the Node client writes it.
fn imu_json(data: &[u8]) -> Value {
    let m: ratectl_recordings::ros2::Imu = cdr::deserialize(data).unwrap();
    let v = |x: &ratectl_recordings::ros2::Vector3| serde_json::json!([x.x, x.y, x.z]);
    let q = &m.orientation;
    serde_json::json!({
        "stamp": {"sec": m.header.stamp.sec, "nanosec": m.header.stamp.nanosec},
        "frame_id": m.header.frame_id,
        "orientation": [q.x, q.y, q.z, q.w],
        "orientation_covariance": m.orientation_covariance,
        "angular_velocity": v(&m.angular_velocity),
        "angular_velocity_covariance": m.angular_velocity_covariance,
        "linear_acceleration": v(&m.linear_acceleration),
        "linear_acceleration_covariance": m.linear_acceleration_covariance,
    })
}

#[test]
fn foxglove_client_reads_the_run_as_recorded_while_a_stalled_viewer_costs_the_recording_nothing() {
    let modules = client_dir().join("node_modules");
    assert!(
        modules.join("@foxglove/ws-protocol").exists(),
        "{} is missing: run `npm ci --prefix tests/foxglove` (tests/run.sh does)",
        modules.display()
    );
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("live.mcap");
    // A 250 Hz IMU at 20 times real time: the thesis in about 17 s, 5000 IMU messages a second.
    let profile = dir.path().join("imu-250hz.toml");
    std::fs::write(&profile, "sample_rate_hz = 250\n").unwrap();
    let run = Ratectl::new([
        "run",
        "thesis",
        "--sim",
        "--sim-profile",
        profile.to_str().unwrap(),
        "--seed",
        "5",
        "--time-scale",
        "20",
        "--foxglove",
        "127.0.0.1:0",
        "--record",
        rec.to_str().unwrap(),
        "--no-progress",
    ])
    .spawn();
    let line = run.wait_for_line("live view (Foxglove WebSocket) on ws://");
    let url = line
        .split_whitespace()
        .find(|w| w.starts_with("ws://"))
        .unwrap()
        .to_string();
    let port: u16 = url.rsplit(':').next().unwrap().parse().unwrap();
    assert!(line.contains("this machine only"), "{line}");

    // Another host cannot reach it: the default address is loopback, so the kernel refuses the connection.
    let other = (non_loopback_ip(), port);
    match TcpStream::connect_timeout(&other.into(), Duration::from_secs(5)) {
        Err(e) => assert_eq!(e.kind(), std::io::ErrorKind::ConnectionRefused, "{e}"),
        Ok(_) => panic!("the live view accepted a connection on {other:?}"),
    }

    let stalled = stalled_viewer(&url);
    let out = dir.path().join("client.jsonl");
    let mut node = Command::new("node")
        .arg(client_dir().join("live-client.mjs"))
        .args([
            url.as_str(),
            out.to_str().unwrap(),
            "/imu",
            "/table/state",
            "/procedure/steps",
            "/calibration",
        ])
        .spawn()
        .expect("node (tests/run.sh installs it)");
    let (status, log) = run.finish();
    assert!(status.success(), "the run failed:\n{log}");
    drop(stalled);
    assert!(node.wait().unwrap().success(), "the Foxglove client failed");

    // The recording is whole: every sample, the stalled viewer notwithstanding.
    let r = read_recording(&rec).unwrap();
    assert!(r.imu.len() >= 87 * 3 * 250, "{} IMU samples", r.imu.len());
    assert!(
        r.imu.windows(2).all(|w| w[1].counter == w[0].counter + 1),
        "the recording has gaps"
    );

    // What the client saw.
    let lines: Vec<Value> = std::fs::read_to_string(&out)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let of = |kind: &'static str| lines.iter().filter(move |l| l["kind"] == kind);
    let info = &of("serverInfo").next().expect("serverInfo")["info"];
    assert_eq!(info["capabilities"], serde_json::json!([]), "{info}");
    // Each thing it tried is refused by name; none of it reached the run (which ended as it would have).
    let statuses: Vec<&str> = of("status")
        .filter(|s| s["level"] == 2)
        .map(|s| s["message"].as_str().unwrap())
        .collect();
    for refused in [
        "`advertise` is refused",
        "`setParameters` is refused",
        "takes no client messages",
    ] {
        assert!(statuses.iter().any(|s| s.contains(refused)), "{refused}: {statuses:?}");
    }
    let local_port = of("local_port").next().expect("local port")["port"].as_u64().unwrap();

    // The server's figures: the client kept up (or its losses are counted), the stalled viewer lost messages
    // and they were counted, never recorded ones.
    let viewer_line = |port: u64| {
        log.lines()
            .find(|l| l.contains("  viewer ") && l.contains(&format!(":{port}:")))
            .unwrap_or_else(|| panic!("no figures for viewer :{port} in\n{log}"))
            .to_string()
    };
    let figure = |l: &str, what: &str| -> u64 {
        let before = l.split(what).next().unwrap();
        before.split_whitespace().last().unwrap().parse().unwrap()
    };
    let client_line = viewer_line(local_port);
    let client_dropped = figure(&client_line, " dropped");
    let summary = log
        .lines()
        .find(|l| l.contains("viewer(s),"))
        .expect("the live view's summary");
    assert!(summary.contains("2 viewer(s)"), "{summary}");
    let total_dropped = figure(summary, " dropped");
    assert!(
        total_dropped > client_dropped,
        "the stalled viewer lost nothing, so the test proves nothing: {summary}"
    );

    let recorded = recorded(&rec);
    let msgs = |topic: &str| -> Vec<(u64, &Value)> {
        of("message")
            .filter(|m| m["topic"] == topic)
            .map(|m| (m["time_ns"].as_str().unwrap().parse().unwrap(), &m["decoded"]))
            .collect()
    };

    // /imu: every message the client decoded is the recorded one at its time, value for value; over the
    // client's window, it got every recorded message but those counted as dropped for it.
    let imu = msgs("/imu");
    let rec_imu = &recorded["/imu"];
    assert!(
        imu.len() >= rec_imu.len() / 2,
        "{} of {} /imu messages",
        imu.len(),
        rec_imu.len()
    );
    let by_time: BTreeMap<u64, &Vec<u8>> = rec_imu.iter().map(|(t, d)| (*t, d)).collect();
    for (t, v) in &imu {
        let data = by_time
            .get(t)
            .unwrap_or_else(|| panic!("/imu at {t} ns is not in the recording"));
        assert!(
            same_json(v, &imu_json(data)),
            "/imu at {t} ns: client {v} vs recorded {}",
            imu_json(data)
        );
    }
    let (first, last) = (imu[0].0, imu[imu.len() - 1].0);
    let in_window = rec_imu.iter().filter(|(t, _)| (first..=last).contains(t)).count() as u64;
    let got = imu.len() as u64;
    assert!(
        got <= in_window && in_window - got <= client_dropped,
        "/imu over the client's window: {got} received, {in_window} recorded, {client_dropped} dropped for it"
    );
    assert!(
        imu.windows(2).all(|w| w[0].0 < w[1].0),
        "the client's /imu is out of order"
    );

    // /table/state, each step's result, and the fit: the recorded documents.
    for topic in ["/table/state", "/procedure/steps", "/calibration"] {
        let got = msgs(topic);
        let recorded = &recorded[topic];
        assert!(!got.is_empty(), "{topic}: nothing received");
        for (t, v) in &got {
            let same = recorded
                .iter()
                .filter(|(rt, _)| rt == t)
                .any(|(_, d)| same_json(v, &serde_json::from_slice(d).unwrap()));
            assert!(same, "{topic} at {t} ns: {v} is not in the recording");
        }
    }
    // The fit arrived, and with it each step's residual.
    let steps = msgs("/procedure/steps");
    let with_residual = steps
        .iter()
        .filter(|(_, v)| v.get("residual_gyro_dps").is_some())
        .count();
    assert!(with_residual >= 87, "{with_residual} steps with their residual");
    let cal = msgs("/calibration");
    assert!(
        same_json(cal[cal.len() - 1].1, &r.attachments["calibration.json"]),
        "/calibration is not calibration.json"
    );
}

/// Every message path of the shipped Foxglove layout (docs/foxglove/ratectl-live.json) names a channel of the
/// recording and a field its schema has: a renamed field would leave a panel silently empty.
#[test]
fn the_shipped_layout_plots_fields_the_channels_have() {
    use ratectl_recordings::{schemas, *};
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/foxglove/ratectl-live.json");
    let layout: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let json_schemas = [
        (TABLE_STATE_TOPIC, schemas::TABLE_STATE_SCHEMA),
        (EVENTS_TOPIC, schemas::PROCEDURE_EVENT_SCHEMA),
        (STEPS_TOPIC, schemas::STEP_RESULT_SCHEMA),
        (CALIBRATION_TOPIC, schemas::CALIBRATION_SCHEMA),
    ];
    let mut paths = Vec::new();
    fn collect(v: &Value, out: &mut Vec<String>) {
        match v {
            Value::Object(m) => {
                for (k, x) in m {
                    match (k.as_str(), x) {
                        ("value" | "topicPath", Value::String(s)) if s.starts_with('/') => out.push(s.clone()),
                        _ => collect(x, out),
                    }
                }
            }
            Value::Array(a) => a.iter().for_each(|x| collect(x, out)),
            _ => {}
        }
    }
    collect(&layout["configById"], &mut paths);
    assert!(paths.len() >= 20, "{paths:?}");
    for p in &paths {
        let (topic, fields) = p.split_once('.').unwrap_or((p, ""));
        let fields: Vec<&str> = fields.split('.').filter(|f| !f.is_empty()).collect();
        if topic == IMU_TOPIC {
            // sensor_msgs/msg/Imu: a Vector3 field, then x, y or z.
            assert!(
                fields.len() == 2
                    && ros2::IMU_SCHEMA.contains(&format!("Vector3 {}", fields[0]))
                    && ["x", "y", "z"].contains(&fields[1]),
                "{p}"
            );
            continue;
        }
        let (_, schema) = json_schemas
            .iter()
            .find(|(t, _)| *t == topic)
            .unwrap_or_else(|| panic!("{p}: {topic} is not a channel of the recording"));
        let mut node: Value = serde_json::from_str(schema).unwrap();
        for f in fields {
            let (name, index) = match f.split_once('[') {
                Some((n, _)) => (n, true),
                None => (f, false),
            };
            node = node["properties"][name].clone();
            assert!(!node.is_null(), "{p}: {topic}'s schema has no field {name}");
            if index {
                node = node["items"].clone();
                assert!(!node.is_null(), "{p}: {name} is not an array");
            }
        }
    }
}
