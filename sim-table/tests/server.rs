//! The simulator through its real transports: ACL over TCP and ptys, the IMU stream over TCP and pty, and
//! the binary's start-up contract.

mod common;

use ratectl_drivers::bridge::{Burst, FRAME_LEN};
use ratectl_procedures::geometry::frames::{imu_inputs, Mount};
use ratectl_procedures::geometry::site::Site;
use sim_table::{start, ImuProfile, Interlock, Mode, ServeOptions, SimConfig, SimHandle, TableConfig};
use std::io::{BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::{Duration, Instant};

fn local() -> Option<SocketAddr> {
    Some("127.0.0.1:0".parse().unwrap())
}

fn sim(time_scale: f64) -> SimHandle {
    let config = SimConfig {
        time_scale,
        profile: ImuProfile::noise_free(),
        ..SimConfig::default()
    };
    start(
        config,
        ServeOptions {
            ptys: false,
            acl_tcp: local(),
            imu_tcp: None,
            ..Default::default()
        },
    )
    .unwrap()
}

struct Client {
    r: BufReader<TcpStream>,
    w: TcpStream,
}

impl Client {
    fn connect(addr: SocketAddr) -> Self {
        let w = TcpStream::connect(addr).unwrap();
        w.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        Client {
            r: BufReader::new(w.try_clone().unwrap()),
            w,
        }
    }

    /// Sends `line` + `end` and returns the reply, checking it ends in CRLF.
    fn ask_with(&mut self, line: &str, end: &str) -> String {
        self.w.write_all(format!("{line}{end}").as_bytes()).unwrap();
        self.read_reply()
    }

    /// Reads one reply frame (u32 LE error code, u32 LE length, text), decoded here from the manual's
    /// description rather than with the driver's code, and shows it as these tests compare it: `OK` for a
    /// success without data, the values of one with data, `ERR <code>,"<text>"` for an error.
    fn read_reply(&mut self) -> String {
        let mut header = [0u8; 8];
        self.r.read_exact(&mut header).unwrap();
        let code = u32::from_le_bytes(header[..4].try_into().unwrap());
        let len = u32::from_le_bytes(header[4..].try_into().unwrap()) as usize;
        let mut text = vec![0u8; len];
        self.r.read_exact(&mut text).unwrap();
        let text = String::from_utf8(text).unwrap();
        assert!(text.ends_with("\r\n"), "reply text {text:?} must end in CR/LF");
        let text = text.trim_end().to_string();
        match code {
            0 if text.is_empty() => "OK".into(),
            0 => text,
            c => format!("ERR {c},\"{text}\""),
        }
    }

    fn ask(&mut self, line: &str) -> String {
        self.ask_with(line, "\r\n")
    }

    fn code(&mut self, line: &str) -> u32 {
        let r = self.ask(line);
        let rest = r
            .strip_prefix("ERR ")
            .unwrap_or_else(|| panic!("{line}: expected ERR, got {r}"));
        let (code, text) = rest.split_once(',').unwrap();
        assert!(text.starts_with('"') && text.ends_with('"') && text.len() > 2, "{r}");
        code.parse().unwrap()
    }

    /// Asks `query` until it answers `want`.
    fn wait_for(&mut self, query: &str, want: &str, timeout: Duration) {
        let t0 = Instant::now();
        loop {
            let got = self.ask(query);
            if got == want {
                return;
            }
            assert!(t0.elapsed() < timeout, "{query} never answered {want} (last {got})");
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

#[test]
fn acl_short_forms_chaining_case_and_line_ends() {
    let sim = sim(20.0);
    let mut c = Client::connect(sim.acl_tcp().unwrap());
    assert_eq!(c.ask("*IDN?"), sim_table::acl::identification());
    assert_eq!(c.ask_with(":interlock:close ALL", "\r"), "OK");
    assert_eq!(c.ask_with(":I? 1;:i? 2;:INTERLOCK? 3", "\n"), "Close;Close;Close");
    assert_eq!(c.ask(":R:V? 1;:M? 2"), "0;0;0;Position");
    // Empty lines get no reply: the next reply belongs to the next command.
    assert_eq!(c.ask_with("\r\n\n:Mode? 1", "\r\n\r\n"), "Position");
    // The three spellings of one command.
    for cmd in [":D:P 1,10", ":DEM:POS 1,10", ":Demand:Position 1,10"] {
        assert_eq!(c.ask(cmd), "OK");
    }
    assert_eq!(c.ask(":d:p 1,-12.345678901234"), "OK");
    c.wait_for(":R:P? 1", "-12.345678901234", Duration::from_secs(10));
    // Exact static position with full precision.
    assert_eq!(c.ask(":Read:Position? 1;:R:R? 1;:R:A? 1"), "-12.345678901234;0;0");
    assert_eq!(sim.axes()[0].position_deg, -12.345678901234);
    // Mode words abbreviated, both forms of :Mode.
    assert_eq!(c.ask(":M 2,r;:mode:position 3;:M:RATE 1"), "OK");
    assert_eq!(c.ask(":M? 1;:M? 2;:M? 3"), "Rate;Rate;Position");
    assert_eq!(c.ask(":L:R R,ALL,200;:L:R? R,2;:Limit:Acceleration? p,3"), "200;100");
    assert_eq!(c.ask(":D:R 2,-25.5"), "OK");
    c.wait_for(":R:R? 2", "-25.5", Duration::from_secs(10));
    assert_eq!(c.ask(":R:R? 2"), "-25.5");
    assert_eq!(c.ask(":M:O 2;:M:O ALL"), "OK");
    // Several lines in one packet, mixed endings: one reply each, in order.
    c.w.write_all(b"*STB?\r:M? 3\n:Q:E?\r\n").unwrap();
    let _stb = c.read_reply();
    let _mode = c.read_reply();
    assert_eq!(c.read_reply(), "0,\"No error\"");
    // A new client after the previous one drops.
    drop(c);
    let mut c = Client::connect(sim.acl_tcp().unwrap());
    assert_eq!(c.ask(":I? 1"), "Close");
}

#[test]
fn acl_every_error_code() {
    let sim = sim(20.0);
    let mut c = Client::connect(sim.acl_tcp().unwrap());
    assert_eq!(c.code(":Bogus 1"), 100);
    assert_eq!(c.code(":Mode:Sideways 1"), 100);
    assert_eq!(c.code(":D:P 1"), 101);
    assert_eq!(c.code(":D:P 1,2,3"), 101);
    assert_eq!(c.code(":D:P 1,north"), 101);
    assert_eq!(c.code("*IDN? 1"), 101);
    assert_eq!(c.code(":M? 4"), 102);
    assert_eq!(c.code(":M? ALL"), 102);
    assert_eq!(c.code(":I:C 0"), 102);
    assert_eq!(c.code(":L:R P,1,-5"), 103);
    assert_eq!(c.code(":L:Acc R,1,NaN"), 103);
    assert_eq!(c.code(":L:R P,1,600"), 104);
    assert_eq!(c.code(":L:Acc P,ALL,1000.5"), 104);
    // Interlock open: not servoed (Position or Rate may be chosen first; Synthesis needs the servo).
    assert_eq!(c.code(":M 1,Synthesis"), 201);
    assert_eq!(c.ask(":I:C 1"), "OK");
    // Servoed, but in Position mode: a rate demand needs Rate mode.
    assert_eq!(c.code(":D:R 1,10"), 201);
    assert_eq!(c.ask(":M:R 1"), "OK");
    assert_eq!(c.code(":D:P 1,10"), 201);
    assert_eq!(c.code(":D:R 1,301"), 103);
    assert_eq!(c.code(":D:R 1,-501"), 104);
    // The failing command stops the line; what ran before it stays done.
    let r = c.ask(":D:R 1,5;:D:R 1,999;:D:R 1,7");
    assert!(r.starts_with("ERR 104,") && r.contains("999"), "{r}");
    // Error queue: oldest first, 16 deep: of the 19 errors so far the first three were dropped.
    let e = c.ask(":Q:E?");
    assert!(e.starts_with("101,") && e.contains("1,2,3"), "{e}");
    // Fault latched.
    sim.inject_fault(2);
    assert_eq!(c.ask(":I? 2"), "Fault");
    assert_eq!(c.code(":I:C 2"), 202);
    let stb: u8 = c.ask("*STB?").parse().unwrap();
    let (si, eq) = (sim_table::acl::stb::SI, sim_table::acl::stb::EQ);
    assert_eq!(stb & (si | eq), si | eq, "error queue and interlock bits in {stb}");
    assert_eq!(c.ask(":I:R;:I? 2;:I:C 2;:I? 2"), "Open;Close");
    // Watchdog, in wall time.
    assert_eq!(c.ask(":C:W 100"), "OK");
    std::thread::sleep(Duration::from_millis(400));
    assert_eq!(c.code(":D:R 1,5"), 301);
    let stb: u8 = c.ask("*STB?").parse().unwrap();
    assert_eq!(stb & si, si, "the watchdog's latch in {stb}");
    assert_eq!(c.ask(":C:W 0;:I:R"), "OK");
    assert_eq!(c.ask(":D:R 1,5"), "OK");
}

#[test]
fn watchdog_expiry_brings_motion_to_rest_and_latches() {
    let sim = sim(1.0);
    let mut c = Client::connect(sim.acl_tcp().unwrap());
    assert_eq!(c.ask(":I:C ALL;:M:R 3;:D:R 3,20;:M:R 1;:D:R 1,-10"), "OK");
    std::thread::sleep(Duration::from_millis(300));
    assert!(sim.axes()[2].rate_dps > 10.0);
    // Fed by this line; then the host goes quiet.
    assert_eq!(c.ask(":C:W 100"), "OK");
    std::thread::sleep(Duration::from_millis(600));
    // 20 deg/s at 100 deg/s² stops in 0.2 s.
    let axes = sim.axes();
    assert_eq!(axes.map(|a| a.rate_dps), [0.0; 3]);
    assert_eq!(axes[2].mode, Mode::Rate);
    assert_eq!(axes[2].interlock, Interlock::Close);
    let e = c.ask(":Q:E?");
    assert!(e.starts_with("301,"), "{e}");
    assert_eq!(c.code(":D:R 3,5"), 301);
    assert_eq!(c.code(":I:C 2"), 301);
}

#[test]
fn interlock_open_brings_an_axis_to_rest_then_off() {
    let sim = sim(1.0);
    let mut c = Client::connect(sim.acl_tcp().unwrap());
    assert_eq!(c.ask(":I:C 1;:M:R 1;:D:R 1,30"), "OK");
    std::thread::sleep(Duration::from_millis(500));
    assert_eq!(c.ask(":I:O 1;:I? 1"), "Open");
    std::thread::sleep(Duration::from_millis(600));
    assert_eq!(c.ask(":M? 1;:R:R? 1"), "Off;0");
}

fn read_frames(r: &mut impl Read, n: usize) -> Vec<Burst> {
    let mut buf = vec![0u8; n * FRAME_LEN];
    r.read_exact(&mut buf).unwrap();
    buf.chunks_exact(FRAME_LEN).map(|f| Burst::decode(f).unwrap()).collect()
}

#[test]
fn imu_stream_over_tcp_matches_the_model_at_a_static_position() {
    let site = Site {
        latitude_deg: 52.0,
        heading_deg: 33.0,
        height_m: 10.0,
        gravity_mps2: None,
        magnetic: Default::default(),
    };
    let mount = Mount {
        rpy_deg: [2.0, -1.0, 91.0],
    };
    let angles = [30.0, -20.0, 100.0];
    let profile = ImuProfile::noise_free();
    let config = SimConfig {
        site,
        mount,
        profile: profile.clone(),
        time_scale: 5.0,
        table: TableConfig {
            initial_position_deg: angles,
            ..TableConfig::default()
        },
        ..SimConfig::default()
    };
    let sim = start(
        config,
        ServeOptions {
            ptys: false,
            acl_tcp: None,
            imu_tcp: local(),
            ..Default::default()
        },
    )
    .unwrap();
    let mut s = TcpStream::connect(sim.imu_tcp().unwrap()).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let frames = read_frames(&mut s, 2000);
    for w in frames.windows(2) {
        assert_eq!(w[1].counter, w[0].counter.wrapping_add(1));
    }
    let i = imu_inputs(&site, &mount, &angles, &[0.0; 3]);
    let m = profile.deterministic.model();
    let gyro = m.gyro_output_dps(&i.angular_rate_dps, &i.specific_force_g);
    let accel = m.accel_output_g(&i.specific_force_g);
    let want = Burst::from_si(gyro.into(), accel.into(), 25.0, 0, 0);
    for f in &frames {
        assert_eq!((f.gyro, f.accel, f.temp, f.diag), (want.gyro, want.accel, want.temp, 0));
    }
    // A second client gets the stream too.
    let mut s2 = TcpStream::connect(sim.imu_tcp().unwrap()).unwrap();
    s2.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let f2 = read_frames(&mut s2, 10);
    assert_eq!(f2[9].counter, f2[0].counter.wrapping_add(9));
}

#[test]
fn a_stalled_imu_reader_does_not_stall_physics() {
    let config = SimConfig {
        time_scale: 20.0,
        ..SimConfig::default()
    };
    let sim = start(
        config,
        ServeOptions {
            ptys: false,
            acl_tcp: None,
            imu_tcp: local(),
            ..Default::default()
        },
    )
    .unwrap();
    let mut s = TcpStream::connect(sim.imu_tcp().unwrap()).unwrap();
    let n0 = sim.samples();
    std::thread::sleep(Duration::from_millis(3000));
    // 20 × 1000 samples/s for 3 s, with slack for a busy machine.
    assert!(sim.samples() - n0 > 30_000, "only {} samples", sim.samples() - n0);
    // The reader then sees frames, with a gap somewhere in the counter.
    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let frames = read_frames(&mut s, 100);
    assert!(frames.iter().all(|f| f.diag == 0));
}

#[test]
fn ptys_serve_acl_and_imu_and_survive_reconnects() {
    let config = SimConfig {
        profile: ImuProfile::noise_free(),
        ..SimConfig::default()
    };
    let sim = start(
        config,
        ServeOptions {
            ptys: true,
            acl_tcp: None,
            imu_tcp: None,
            ..Default::default()
        },
    )
    .unwrap();
    let path = sim.acl_pty().unwrap().to_path_buf();
    for _ in 0..2 {
        let mut f = std::fs::OpenOptions::new().read(true).write(true).open(&path).unwrap();
        f.write_all(b":I:C 1;:M? 1\r").unwrap();
        let mut reply = [0u8; 18];
        f.read_exact(&mut reply).unwrap();
        assert_eq!(&reply, b"\0\0\0\0\x0a\0\0\0Position\r\n");
    }
    let mut imu = std::fs::File::open(sim.imu_pty().unwrap()).unwrap();
    // Resynchronise on the sync bytes: the pty may hold part of a frame from before we opened it.
    let mut buf = vec![0u8; 40 * FRAME_LEN];
    imu.read_exact(&mut buf).unwrap();
    let start = (0..buf.len() - 2 * FRAME_LEN)
        .find(|&i| buf[i..i + 2] == [0xA5, 0x5A] && Burst::decode(buf[i..i + FRAME_LEN].try_into().unwrap()).is_ok())
        .unwrap();
    let a = Burst::decode(buf[start..start + FRAME_LEN].try_into().unwrap()).unwrap();
    let b = Burst::decode(buf[start + FRAME_LEN..start + 2 * FRAME_LEN].try_into().unwrap()).unwrap();
    assert_eq!(b.counter, a.counter.wrapping_add(1));
    sim.shutdown();
}

#[test]
fn binary_prints_its_endpoints_and_rejects_bad_arguments() {
    let (mut child, lines) = common::start_binary(&[
        "--no-pty",
        "--acl-tcp",
        "127.0.0.1:0",
        "--imu-tcp",
        "127.0.0.1:0",
        "--seed",
        "3",
    ]);
    assert_eq!(lines.len(), 4, "{lines:?}");
    let acl: SocketAddr = lines[0].strip_prefix("acl-tcp ").unwrap().parse().unwrap();
    assert_ne!(acl.port(), 0);
    assert!(lines[1].starts_with("imu-tcp 127.0.0.1:"));
    let truth: ratectl_procedures::model::Calibration =
        serde_json::from_str(lines[2].strip_prefix("truth ").unwrap()).unwrap();
    assert_eq!(truth, ratectl_procedures::model::Calibration::thesis_table6());
    let mut c = Client::connect(acl);
    assert_eq!(c.ask("*IDN?"), sim_table::acl::identification());
    child.kill().unwrap();
    child.wait().unwrap();

    let dir = std::env::temp_dir().join(format!("sim-table-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, "sample_rate_hz = 1000\n[stochastic.gyro]\nnoise = 3\n").unwrap();
    let cases: Vec<(Vec<String>, &str)> = vec![
        (vec!["--profile".into(), bad.display().to_string()], "noise"),
        (
            vec!["--profile".into(), dir.join("missing.toml").display().to_string()],
            "missing.toml",
        ),
        (vec!["--mount-rpy-deg".into(), "1,2".into()], "mount"),
        (vec!["--latitude-deg".into(), "95".into()], "latitude"),
        (vec!["--time-scale".into(), "-1".into()], "time scale"),
    ];
    for (args, needle) in cases {
        common::assert_refused(&args, needle);
    }
    let o = std::process::Command::new(common::EXE)
        .args(["--profile", &bad.display().to_string(), "--no-pty"])
        .output()
        .unwrap();
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("line 3"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let _ = std::fs::remove_dir_all(dir);
}

/// The controller's real drivers on the ptys, with the simulator started from inside a tokio runtime.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn real_drivers_over_the_ptys_inside_tokio() {
    use ratectl_drivers::table::{AxisSel, Mode as DMode};
    let config = SimConfig {
        time_scale: 10.0,
        profile: ImuProfile::noise_free(),
        ..SimConfig::default()
    };
    let sim = start(
        config,
        ServeOptions {
            ptys: true,
            acl_tcp: None,
            imu_tcp: None,
            ..Default::default()
        },
    )
    .unwrap();
    let acl_uri = format!("acl+serial://{}", sim.acl_pty().unwrap().display());
    let mut table = ratectl_drivers::open_table(&acl_uri, Duration::from_secs(2))
        .await
        .unwrap();
    assert_eq!(table.identify().await.unwrap(), sim_table::acl::identification());
    table.set_interlock(AxisSel::All, true).await.unwrap();
    table.set_mode(AxisSel::One(2), DMode::Position).await.unwrap();
    table.demand_position(2, 45.125).await.unwrap();
    let t0 = Instant::now();
    loop {
        let s = table.read_state().await.unwrap();
        if s[1].position_deg == 45.125 && s[1].rate_dps == 0.0 {
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(10), "{s:?}");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let e = table.demand_rate(2, 10.0).await.unwrap_err();
    assert!(e.to_string().contains("201"), "{e}");
    assert_eq!(table.pop_error().await.unwrap().map(|e| e.0), Some(201));
    let imu_uri = format!("spibridge+serial://{}", sim.imu_pty().unwrap().display());
    let mut imu = ratectl_drivers::open_imu(&imu_uri).await.unwrap();
    let mut samples = Vec::new();
    while samples.len() < 400 {
        imu.read_samples(&mut samples).await.unwrap();
    }
    // Frames written while nobody read the pty sit in its buffer; where it was full, frames were dropped:
    // one gap at most, then the live stream.
    let gaps = samples.windows(2).filter(|w| w[1].counter != w[0].counter + 1).count();
    assert!(gaps <= 1, "{gaps} gaps");
    drop(sim);
}
