//! Helpers for the end-to-end tests in `tests/tests/`: find the built binaries, start `sim-table`, run
//! `ratectl`. The tests themselves run the real binaries over pseudo-terminals and TCP.

pub mod html;
pub mod schema_check;

use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

/// A built binary of the workspace (`cargo build --release --workspace --bins --tests` must have run: the
/// test command, `./tests/run.sh`, does it).
pub fn bin(name: &str) -> PathBuf {
    // The test executable lives in target/<profile>/deps/.
    let exe = std::env::current_exe().expect("current_exe");
    let dir = exe.parent().and_then(Path::parent).expect("target dir");
    let p = dir.join(name);
    assert!(
        p.exists(),
        "{} is not built: run `cargo build --release --workspace --bins --tests` before the tests (./tests/run.sh does)",
        p.display()
    );
    p
}

/// A running `sim-table` process and what it printed at start.
pub struct Sim {
    pub child: Child,
    pub acl_pty: Option<String>,
    pub imu_pty: Option<String>,
    pub acl_tcp: Option<String>,
    pub imu_tcp: Option<String>,
    /// The simulated chamber's URI (`--chamber ADDR`).
    pub chamber: Option<String>,
    /// The control port (`--control-tcp ADDR`): the hands that re-mount the IMU.
    pub control_tcp: Option<String>,
    /// libiio's server (`--iiod ADDR`): the IMU as an ADIS16505-2 over IIO.
    pub iiod: Option<String>,
    pub truth: serde_json::Value,
    /// A fixture's units (`--units N`): (name, URI, truth), in order.
    pub units: Vec<(String, String, serde_json::Value)>,
}

impl Sim {
    pub fn start(args: &[&str]) -> Sim {
        let mut child = Command::new(bin("sim-table"))
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("spawn sim-table");
        let out = child.stdout.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        let mut sim = Sim {
            child,
            acl_pty: None,
            imu_pty: None,
            acl_tcp: None,
            imu_tcp: None,
            chamber: None,
            control_tcp: None,
            iiod: None,
            truth: serde_json::Value::Null,
            units: Vec::new(),
        };
        let deadline = Instant::now() + Duration::from_secs(20);
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let line = rx.recv_timeout(left).expect("sim-table did not print `ready`");
            let (key, val) = line.split_once(' ').unwrap_or((line.as_str(), ""));
            match key {
                "acl-pty" => sim.acl_pty = Some(val.to_string()),
                "imu-pty" => sim.imu_pty = Some(val.to_string()),
                "acl-tcp" => sim.acl_tcp = Some(val.to_string()),
                "imu-tcp" => sim.imu_tcp = Some(val.to_string()),
                "chamber" => sim.chamber = Some(val.to_string()),
                "control-tcp" => sim.control_tcp = Some(val.to_string()),
                "iiod" => sim.iiod = Some(val.to_string()),
                "truth" => sim.truth = serde_json::from_str(val).expect("truth JSON"),
                "unit" => {
                    let (name, uri) = val.split_once(' ').expect("unit NAME URI");
                    sim.units.push((name.into(), uri.into(), serde_json::Value::Null));
                }
                "unit-truth" => {
                    let (name, json) = val.split_once(' ').expect("unit-truth NAME JSON");
                    let u = sim
                        .units
                        .iter_mut()
                        .find(|u| u.0 == name)
                        .expect("unit-truth of a unit");
                    u.2 = serde_json::from_str(json).expect("unit truth JSON");
                }
                "ready" => break,
                _ => {}
            }
        }
        // Keep draining stdout so the simulator never blocks on a full pipe.
        std::thread::spawn(move || for _ in rx {});
        sim
    }
}

impl Sim {
    /// `--table URI --imu URI` for ratectl: the simulator's TCP servers (`--acl-tcp`, `--imu-tcp`).
    pub fn tcp_links(&self) -> [String; 4] {
        [
            "--table".into(),
            format!(
                "acl+tcp://{}",
                self.acl_tcp.as_ref().expect("the simulator serves ACL on TCP")
            ),
            "--imu".into(),
            format!(
                "spibridge+tcp://{}",
                self.imu_tcp.as_ref().expect("the simulator serves the IMU on TCP")
            ),
        ]
    }

    /// `--table URI --imu URI` for ratectl: the simulator's pseudo-terminals.
    pub fn pty_links(&self) -> [String; 4] {
        [
            "--table".into(),
            format!(
                "acl+serial://{}",
                self.acl_pty.as_ref().expect("the simulator serves ACL on a pty")
            ),
            "--imu".into(),
            format!(
                "spibridge+serial://{}",
                self.imu_pty.as_ref().expect("the simulator serves the IMU on a pty")
            ),
        ]
    }
}

/// `head` followed by `links` (from [`Sim::pty_links`] or [`Sim::tcp_links`]), as ratectl's arguments.
pub fn with_links<'a>(head: &[&'a str], links: &'a [String]) -> Vec<&'a str> {
    head.iter().copied().chain(links.iter().map(String::as_str)).collect()
}

/// Runs tmux with `args` and returns its stdout; fails the test when tmux is missing or fails.
pub fn tmux(args: &[&str]) -> String {
    let out = Command::new("tmux")
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("cannot run tmux ({e}): install it (tests/run.sh does: apt-get install -y tmux)"));
    assert!(
        out.status.success(),
        "tmux {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Two JSON documents (calibrations, verifications) equal in every number up to rounding: the same data
/// through the same computation, on another path (online and offline, recording and CSV).
pub fn assert_same_numbers(a: &serde_json::Value, b: &serde_json::Value) {
    let (a, b) = (flatten(a), flatten(b));
    assert_eq!(a.len(), b.len());
    for ((na, va), (nb, vb)) in a.iter().zip(&b) {
        assert_eq!(na, nb);
        // 1e-6: a noise model the fit estimates from its run has long-τ models whose nearly singular
        // covariance carries the input's last digits (the recording's deg→rad→deg) up to ~1e-8; still a
        // millionth of any σ, where a different fit differs by a good part of one.
        assert!((va - vb).abs() <= 1e-6 * va.abs().max(1e-3), "{na}: {va} vs {vb}");
    }
}

impl Drop for Sim {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A `ratectl` command line for the end-to-end tests: every test starts ratectl through this one builder,
/// so that each run has no stdin, is checked for a panic, and finds the binary the same way.
pub struct Ratectl {
    cmd: Command,
}

impl Ratectl {
    pub fn new<S: AsRef<std::ffi::OsStr>>(args: impl IntoIterator<Item = S>) -> Ratectl {
        let mut cmd = Command::new(bin("ratectl"));
        cmd.args(args).stdin(Stdio::null());
        Ratectl { cmd }
    }

    /// More arguments: the links of [`Sim::pty_links`] or [`Sim::tcp_links`], or any others.
    pub fn args<S: AsRef<std::ffi::OsStr>>(mut self, args: impl IntoIterator<Item = S>) -> Ratectl {
        self.cmd.args(args);
        self
    }

    pub fn env(mut self, key: &str, value: impl AsRef<std::ffi::OsStr>) -> Ratectl {
        self.cmd.env(key, value);
        self
    }

    /// The command itself, for a test that wires its pipes itself (reads stdout as it comes, say).
    pub fn command(self) -> Command {
        self.cmd
    }

    /// Runs to completion; fails the test if ratectl panicked, or if the recording it was told to make
    /// (`--record FILE`) has a message that does not conform to its channel's schema ([`schema_check`]).
    pub fn output(mut self) -> Output {
        let out = self.cmd.output().expect("spawn ratectl");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!stderr.contains("panicked"), "ratectl panicked:\n{stderr}");
        if let Some(rec) = self.recording().filter(|p| p.exists()) {
            schema_check::assert_conforms(&rec);
        }
        out
    }

    /// The file of `--record FILE` (or `--record=FILE`), relative to the command's directory.
    fn recording(&self) -> Option<PathBuf> {
        let mut args = self.cmd.get_args().map(|a| a.to_string_lossy().into_owned());
        let file = loop {
            let a = args.next()?;
            if a == "--record" {
                break args.next()?;
            }
            if let Some(f) = a.strip_prefix("--record=") {
                break f.to_string();
            }
        };
        Some(match self.cmd.get_current_dir() {
            Some(dir) => dir.join(file),
            None => PathBuf::from(file),
        })
    }

    /// Starts in the background, with stderr forwarded line by line (see [`Running`]).
    pub fn spawn(mut self) -> Running {
        let mut child = self
            .cmd
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn ratectl");
        let err = BufReader::new(child.stderr.take().expect("piped stderr"));
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in err.lines().map_while(Result::ok) {
                eprintln!("ratectl: {line}");
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        Running { child, stderr: rx }
    }
}

/// Runs `ratectl` to completion.
pub fn ratectl(args: &[&str]) -> Output {
    Ratectl::new(args).output()
}

/// Runs `ratectl`, which must fail with a message containing every one of `needles`.
pub fn fails_with(args: &[&str], needles: &[&str]) {
    let out = ratectl(args);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{args:?} succeeded");
    for n in needles {
        assert!(stderr.contains(n), "{args:?}: stderr lacks {n:?}:\n{stderr}");
    }
}

/// What the official Python `mcap` readers make of a recording (`tests/read_mcap.py`: counts, gaps,
/// attachments, the last sample). Fails the test when they cannot read it, or when a JSON message does not
/// conform to the schema embedded with its channel ([`schema_check`]).
pub fn read_mcap_py(path: &Path) -> serde_json::Value {
    schema_check::assert_conforms(path);
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/read_mcap.py");
    let py = Command::new("python3").arg(script).arg(path).output().expect("python3");
    assert!(
        py.status.success(),
        "python mcap readers failed on {} (run ./tests/run.sh, which installs them):\n{}",
        path.display(),
        String::from_utf8_lossy(&py.stderr)
    );
    serde_json::from_slice(&py.stdout).expect("read_mcap.py prints JSON")
}

/// A recording read back as ratectl reads it, once every JSON message in it is checked against the schema
/// embedded with its channel ([`schema_check`]; that failing fails the test). The end-to-end tests read
/// every recording through here, so that each one they make is checked.
pub fn read_recording(path: &Path) -> ratectl_recordings::Result<ratectl_recordings::Recording> {
    let r = ratectl_recordings::read(path)?;
    schema_check::assert_conforms(path);
    Ok(r)
}

/// A calibration flattened to (name, value) pairs.
pub type Flat = Vec<(String, f64)>;

/// Flattens a calibration JSON into (name, value) pairs in a fixed order.
pub fn flatten(v: &serde_json::Value) -> Flat {
    let mut out = Vec::new();
    fn walk(prefix: &str, v: &serde_json::Value, out: &mut Vec<(String, f64)>) {
        match v {
            serde_json::Value::Object(m) => m.iter().for_each(|(k, v)| walk(&format!("{prefix}.{k}"), v, out)),
            serde_json::Value::Array(a) => a
                .iter()
                .enumerate()
                .for_each(|(i, v)| walk(&format!("{prefix}[{i}]"), v, out)),
            serde_json::Value::Number(n) => out.push((prefix.trim_start_matches('.').to_string(), n.as_f64().unwrap())),
            _ => {}
        }
    }
    walk("", v, &mut out);
    out
}

/// A calibration's parameters flattened, without its `sigma` block.
pub fn flatten_params(v: &serde_json::Value) -> Flat {
    let mut v = v.clone();
    if let Some(o) = v.as_object_mut() {
        o.remove("sigma");
    }
    flatten(&v)
}

/// The parameter group of a flattened name: "gyroscope.scale_factor_ppm[0]" → "gyroscope.scale_factor_ppm".
pub fn group(name: &str) -> &str {
    let end = name.find('[').unwrap_or(name.len());
    let base = &name[..end];
    match base.rsplit_once('.') {
        Some((g, k)) if k.len() == 2 && base.contains("misalignment") => g,
        _ => base,
    }
}

pub fn json_stdout(out: &Output) -> serde_json::Value {
    assert!(
        out.status.success(),
        "ratectl failed ({:?}):\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("stdout is not JSON ({e}):\n{}", String::from_utf8_lossy(&out.stdout)))
}

/// Thesis Tables 8 and 9: (real, estimated) per parameter group. The thesis's own error is their difference.
pub const THESIS: [(&str, &[(f64, f64)]); 7] = [
    (
        "gyroscope.bias_dps",
        &[(1.1464, 1.1457), (1.1241, 1.1210), (1.6820, 1.6756)],
    ),
    (
        "gyroscope.g_sensitivity_dps_per_g",
        &[(0.05, 0.0522), (0.05, 0.0488), (0.05, 0.0526)],
    ),
    (
        "gyroscope.scale_factor_ppm",
        &[(10817.0, 10802.0), (9124.0, 9079.0), (15529.0, 15584.0)],
    ),
    (
        "gyroscope.misalignment_mrad",
        &[
            (7.5879, 7.5812),
            (5.6617, 5.6634),
            (7.5009, 7.5156),
            (3.3769, 3.3749),
            (6.3705, 6.3827),
            (3.8084, 3.7935),
        ],
    ),
    (
        "accelerometer.bias_mg",
        &[(349.66, 349.6557), (346.36, 346.2070), (250.18, 249.9346)],
    ),
    (
        "accelerometer.scale_factor_ppm",
        &[(3916.0, 4003.0), (3284.0, 3106.0), (4733.0, 4964.0)],
    ),
    (
        "accelerometer.misalignment_mrad",
        &[
            (3.9824, 3.8995),
            (0.6601, 0.5115),
            (1.6875, 1.4454),
            (0.8487, 0.9496),
            (2.5776, 2.5641),
            (2.7814, 2.7139),
        ],
    ),
];

pub fn rms(v: impl Iterator<Item = f64>) -> f64 {
    let (n, s) = v.fold((0.0, 0.0), |(n, s), x| (n + 1.0, s + x * x));
    (s / n).sqrt()
}

/// "Within the thesis's error magnitude": the thesis's errors are one run's draw over three or six
/// parameters a group, so ours count as of the same magnitude when their RMS is within this factor.
pub const MAGNITUDE: f64 = 3.0;

/// Per thesis parameter group: (group, our RMS error pooled over the runs, the thesis's RMS error).
/// Each run is (estimated, truth), flattened.
pub fn group_rms_vs_thesis(runs: &[(Flat, Flat)]) -> Vec<(&'static str, f64, f64)> {
    THESIS
        .iter()
        .map(|(g, pairs)| {
            let theirs = rms(pairs.iter().map(|(r, e)| r - e));
            let ours = rms(runs.iter().flat_map(|(est, truth)| {
                est.iter()
                    .zip(truth)
                    .filter(|((n, _), _)| group(n) == *g)
                    .map(|((_, e), (_, t))| e - t)
            }));
            (*g, ours, theirs)
        })
        .collect()
}

/// `ratectl` started in the background, its stderr forwarded line by line.
pub struct Running {
    pub child: Child,
    pub stderr: std::sync::mpsc::Receiver<String>,
}

impl Running {
    pub fn spawn(args: &[&str]) -> Running {
        Ratectl::new(args).spawn()
    }

    /// Waits (up to 60 s) for a stderr line containing `needle`.
    pub fn wait_for(&self, needle: &str) {
        self.wait_for_line(needle);
    }

    /// [`Running::wait_for`], returning the line.
    pub fn wait_for_line(&self, needle: &str) -> String {
        let deadline = Instant::now() + Duration::from_secs(60);
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let line = self
                .stderr
                .recv_timeout(left)
                .unwrap_or_else(|_| panic!("ratectl never logged {needle:?}"));
            if line.contains(needle) {
                return line;
            }
        }
    }

    /// Sends a signal (`-INT`, `-TERM`, `-KILL`) to the process.
    pub fn signal(&self, sig: &str) {
        let ok = Command::new("kill")
            .args([sig, &self.child.id().to_string()])
            .status()
            .unwrap()
            .success();
        assert!(ok, "kill {sig} failed");
    }

    /// Waits for the exit; returns the status and the rest of stderr.
    pub fn finish(mut self) -> (std::process::ExitStatus, String) {
        let status = self.child.wait().unwrap();
        let rest: String = self.stderr.iter().map(|l| l + "\n").collect();
        assert!(!rest.contains("panicked"), "ratectl panicked:\n{rest}");
        (status, rest)
    }
}

/// One ACL exchange on a fresh TCP connection to the simulator: the reply's text without its terminator, or
/// `ERR <code>,"<text>"` for a non-zero error code. The frame (u32 LE error code, u32 LE length, text) is
/// decoded here from TM-8004's description, not with the driver's code.
pub fn try_acl(addr: &str, line: &str) -> std::io::Result<String> {
    let mut s = std::net::TcpStream::connect(addr)?;
    s.set_read_timeout(Some(Duration::from_secs(5)))?;
    s.write_all(format!("{line}\r\n").as_bytes())?;
    let mut header = [0u8; 8];
    s.read_exact(&mut header)?;
    let code = u32::from_le_bytes(header[..4].try_into().expect("4 bytes"));
    let len = u32::from_le_bytes(header[4..].try_into().expect("4 bytes")) as usize;
    let mut text = vec![0u8; len];
    s.read_exact(&mut text)?;
    let text = String::from_utf8_lossy(&text).trim_end().to_string();
    Ok(match code {
        0 => text,
        c => format!("ERR {c},\"{text}\""),
    })
}

/// One Ideal Aerosmith exchange on a fresh TCP connection to the simulator: the command ended by CR, and the
/// reply line before the `>` prompt (trimmed), read from the protocol's description, not with the driver.
pub fn aerosmith(addr: &str, command: &str) -> String {
    let mut s = std::net::TcpStream::connect(addr).unwrap_or_else(|e| panic!("Aerosmith link {addr}: {e}"));
    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    s.write_all(format!("{command}\r").as_bytes()).unwrap();
    let mut reply = Vec::new();
    let mut b = [0u8; 1];
    while b[0] != b'>' {
        s.read_exact(&mut b)
            .unwrap_or_else(|e| panic!("Aerosmith `{command}` to {addr}: {e}"));
        reply.push(b[0]);
    }
    String::from_utf8_lossy(&reply[..reply.len() - 1]).trim().to_string()
}

/// Waits (up to 20 s) for ratectl's log to name a link after `prefix` (such as `simulator ACL also on
/// acl+tcp://`), and returns what follows it: the in-process simulator's address.
pub fn logged_address(log: &Path, prefix: &str) -> String {
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let text = std::fs::read_to_string(log).unwrap_or_default();
        if let Some(rest) = text.split(prefix).nth(1) {
            return rest.split_whitespace().next().unwrap().to_string();
        }
        assert!(Instant::now() < deadline, "the log never named `{prefix}`:\n{text}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// [`try_acl`], failing the test if the exchange fails.
pub fn acl(addr: &str, line: &str) -> String {
    try_acl(addr, line).unwrap_or_else(|e| panic!("ACL `{line}` to {addr}: {e}"))
}

/// The three axis rates, deg/s, as the simulator reports them over ACL.
pub fn table_rates(addr: &str) -> Vec<f64> {
    (1..=3)
        .map(|a| acl(addr, &format!(":Read:Rate? {a}")).parse().unwrap())
        .collect()
}

/// Polls a fresh ACL client until every axis reads rest; returns how long that took since `from`, or fails
/// once `within` has passed.
pub fn at_rest_within(addr: &str, from: Instant, within: Duration) -> Duration {
    loop {
        // A connection the simulator cannot serve yet (another client holds it) waits in its backlog.
        let reply = try_acl(addr, ":Read:Rate? 1;Rate? 2;Rate? 3");
        if let Ok(r) = &reply {
            if r.split(';').all(|v| v.trim().parse::<f64>() == Ok(0.0)) {
                return from.elapsed();
            }
        }
        assert!(
            from.elapsed() < within,
            "the table still turns {:?} after (rates: {reply:?})",
            from.elapsed()
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Asserts, through the simulator's own ACL on TCP, that every axis is at rest with its interlock open.
pub fn assert_at_rest_and_open(addr: &str) {
    assert_eq!(table_rates(addr), vec![0.0, 0.0, 0.0]);
    for a in 1..=3 {
        assert_eq!(acl(addr, &format!(":Interlock? {a}")), "Open", "axis {a}");
    }
}

/// After ratectl exited: [`assert_at_rest_and_open`], and the operator panel no longer locked out (ratectl
/// releases its lockout on every way out it lives through).
pub fn assert_left_at_rest(addr: &str) {
    assert_at_rest_and_open(addr);
    assert_eq!(acl(addr, ":Utility:Lockout?"), "OFF", "the panel lockout was left on");
}

/// The fit of a run against the simulator's truth: within 5 σ parameter by parameter, and the RMS per group
/// within a few times the thesis's.
pub fn assert_recovers_truth(doc: &serde_json::Value, truth: &serde_json::Value) {
    assert_within_5_sigma(doc, truth);
    let est = flatten_params(&doc["calibration"]);
    let truth = flatten(truth);
    for (g, ours, theirs) in group_rms_vs_thesis(&[(est, truth)]) {
        eprintln!("{g:<36} RMS error: ours {ours:>10.5}, thesis {theirs:>10.5}");
        assert!(
            ours <= MAGNITUDE * theirs,
            "{g}: RMS error {ours} is more than {}× the thesis's {theirs}",
            MAGNITUDE
        );
    }
}

/// The fit of a run against the simulator's truth, within 5 σ parameter by parameter: for a procedure of
/// fewer steps than the thesis, whose σ are larger.
pub fn assert_within_5_sigma(doc: &serde_json::Value, truth: &serde_json::Value) {
    let est = flatten_params(&doc["calibration"]);
    let truth = flatten(truth);
    let sigma = flatten(&doc["calibration"]["sigma"]);
    assert_eq!(est.len(), truth.len());
    for ((name, e), ((_, t), (_, s))) in est.iter().zip(truth.iter().zip(&sigma)) {
        assert!(*s > 0.0 && (e - t).abs() < 5.0 * s, "{name}: {e} vs truth {t}, σ {s}");
    }
}

/// One line to the simulator's control port (`--control-tcp`: the operator's hands), and its reply.
pub fn control(addr: &str, line: &str) -> String {
    let mut s = std::net::TcpStream::connect(addr).unwrap_or_else(|e| panic!("control port {addr}: {e}"));
    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    s.write_all(format!("{line}\n").as_bytes()).unwrap();
    let mut reply = String::new();
    BufReader::new(s).read_line(&mut reply).unwrap();
    reply.trim().to_string()
}

/// The IMU's mount (roll, pitch, yaw) a re-mount instruction asks for, from its words alone: "… the IMU's
/// +x axis points up and its -z axis towards the platter's 0° mark". The mount R_PI takes the IMU axis named
/// up to platform +z and the one named at the 0° mark to platform +x: its rows are the IMU axes that land on
/// platform x (the mark), y (up × mark) and z (up). A test that mounts the simulated IMU so checks the words.
pub fn mount_asked(instruction: &str) -> [f64; 3] {
    use nalgebra::{Matrix3, Rotation3, Vector3};
    use ratectl_procedures::geometry::cube::{mount_of, SignedAxis};
    let axis_after = |key: &str| -> Vector3<f64> {
        let at = instruction
            .find(key)
            .unwrap_or_else(|| panic!("no `{key}` in `{instruction}`"));
        let word = instruction[at + key.len()..].split_whitespace().next().unwrap();
        word.parse::<SignedAxis>().unwrap().vector()
    };
    let up = axis_after("the IMU's ");
    let mark = axis_after("and its ");
    assert!(instruction.contains("towards the platter's 0° mark"), "{instruction}");
    let r = Matrix3::from_rows(&[mark.transpose(), up.cross(&mark).transpose(), up.transpose()]);
    mount_of(&Rotation3::from_matrix_unchecked(r)).rpy_deg
}
