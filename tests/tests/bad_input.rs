//! Bad input gets a clear message naming what is wrong and a non-zero exit, never a panic.

use ratectl_tests::fails_with;

#[test]
fn unknown_procedure() {
    fails_with(
        &["procedure", "show", "thesiss"],
        &["unknown procedure 'thesiss'", "thesis, six-position"],
    );
    fails_with(&["run", "nope", "--sim"], &["unknown procedure 'nope'"]);
}

#[test]
fn malformed_procedure_file_names_file_line_and_column() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("p.toml");
    std::fs::write(
        &p,
        "[[step]]\nposition_deg = [0, 0, 0]\n[[step]]\nposition_deg = [0, 0,\n",
    )
    .unwrap();
    fails_with(
        &["procedure", "show", p.to_str().unwrap()],
        &["p.toml", "line 4", "column"],
    );
}

#[test]
fn malformed_csv_names_its_line() {
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("d.csv");
    std::fs::write(
        &csv,
        "t_s,step,gx_dps,gy_dps,gz_dps,ax_g,ay_g,az_g\n0,1,0,0,0,0,0,1\n0.001,1,0,0,zero,0,0,1\n",
    )
    .unwrap();
    fails_with(
        &["fit", "--procedure", "thesis", "--csv", csv.to_str().unwrap()],
        &["d.csv:3", "gz_dps", "zero"],
    );
    std::fs::write(&csv, "t,step\n").unwrap();
    fails_with(
        &["fit", "--procedure", "thesis", "--csv", csv.to_str().unwrap()],
        &["d.csv:1", "header"],
    );
    fails_with(
        &["fit", "--procedure", "thesis", "--csv", "/nonexistent/x.csv"],
        &["/nonexistent/x.csv"],
    );
}

#[test]
fn unreachable_ports() {
    fails_with(
        &[
            "run",
            "thesis",
            "--table",
            "acl+serial:///dev/ratectl-no-such-port",
            "--imu",
            "spibridge+tcp://127.0.0.1:9",
        ],
        &["/dev/ratectl-no-such-port"],
    );
    fails_with(
        &[
            "run",
            "thesis",
            "--table",
            "acl+tcp://127.0.0.1:9",
            "--imu",
            "spibridge+tcp://127.0.0.1:9",
        ],
        &["127.0.0.1:9"],
    );
    fails_with(
        &[
            "run",
            "thesis",
            "--table",
            "carrier-pigeon://x",
            "--imu",
            "spibridge+tcp://127.0.0.1:9",
        ],
        &["carrier-pigeon://x"],
    );
}

#[test]
fn not_a_recording() {
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("x.mcap");
    std::fs::write(&f, b"definitely not mcap").unwrap();
    fails_with(&["fit", f.to_str().unwrap()], &["x.mcap"]);
    fails_with(
        &["verify", f.to_str().unwrap(), "--calibration", "/nonexistent/cal.json"],
        &["x.mcap"],
    );
}

#[test]
fn bad_config_names_the_key() {
    let dir = tempfile::tempdir().unwrap();
    let c = dir.path().join("c.toml");
    std::fs::write(&c, "[site]\nlatitude = 45\n").unwrap();
    fails_with(
        &["--config", c.to_str().unwrap(), "procedure", "show", "thesis"],
        &["c.toml", "latitude"],
    );
    std::fs::write(&c, "[limits]\nrate_dps = [300, 300, 100]\n").unwrap();
    fails_with(
        &["--config", c.to_str().unwrap(), "run", "thesis", "--sim"],
        &["step 36", "exceeds the limit 100"],
    );
    std::fs::write(&c, "[recording]\nfsync = \"sometimes\"\n").unwrap();
    fails_with(
        &["--config", c.to_str().unwrap(), "run", "six-position", "--sim"],
        &["c.toml", "fsync", "sometimes", "flush", "finish", "never"],
    );
    fails_with(
        &["run", "six-position", "--sim", "--sim-disk-stall-s", "-1"],
        &["--sim-disk-stall-s", "-1"],
    );
}

#[test]
fn tui_refuses_a_bad_procedure_before_it_takes_the_screen() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("tui.log");
    let log = log.to_str().unwrap();
    fails_with(
        &["tui", "--sim", "--log", log, "--procedure", "nope"],
        &["unknown procedure 'nope'"],
    );
    let p = dir.path().join("fast.toml");
    std::fs::write(&p, "[[step]]\nimu_up = [0, 0, 1]\nrate_dps = 9999\n").unwrap();
    fails_with(
        &["tui", "--sim", "--log", log, "--procedure", p.to_str().unwrap()],
        &[
            "violates the table limits",
            "rate 9999 deg/s exceeds the limit 300 deg/s",
        ],
    );
    fails_with(&["tui", "--sim", "--log", log, "--record", "x.mcap"], &["--procedure"]);
}

#[test]
fn tui_refuses_a_missing_calibration_before_it_takes_the_screen() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("tui.log");
    let log = log.to_str().unwrap();
    // stdin is not a terminal (`ratectl` gives it /dev/null) and stdout is a pipe: had it tried to take the
    // screen, it would fail otherwise.
    let out = ratectl_tests::ratectl(&["tui", "--calibration", "/nonexistent.json", "--sim", "--log", log]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "succeeded:\n{stderr}");
    assert!(stderr.contains("cannot read /nonexistent.json"), "{stderr}");
    assert!(!stderr.contains("terminal"), "it tried the terminal:\n{stderr}");
    assert!(
        !String::from_utf8_lossy(&out.stdout).contains('\x1b'),
        "escape codes on stdout"
    );
    let bad = dir.path().join("bad.json");
    std::fs::write(&bad, "{\"accelerometer\": 1}").unwrap();
    fails_with(
        &["tui", "--sim", "--log", log, "--calibration", bad.to_str().unwrap()],
        &["bad.json: not a calibration JSON"],
    );
}

#[test]
fn a_missing_file_is_named_once_with_its_reason_once() {
    for args in [
        &["fit", "/nonexistent.mcap"][..],
        &["allan", "--csv", "/nonexistent.csv", "--rate-hz", "100"],
        &["run", "thesis", "--sim", "--sim-profile", "/nonexistent.toml"],
    ] {
        let out = ratectl_tests::ratectl(args);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?} succeeded");
        assert!(stderr.contains("/nonexistent."), "{args:?}: {stderr}");
        assert_eq!(
            stderr.matches("No such file or directory").count(),
            1,
            "{args:?}: {stderr}"
        );
    }
}

#[test]
fn a_live_view_address_that_cannot_serve_is_named_before_anything_moves() {
    fails_with(
        &["run", "thesis", "--sim", "--foxglove", "nonsense"],
        &["--foxglove `nonsense`: not an address to listen on (HOST:PORT"],
    );
    // A port another program holds.
    let held = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = held.local_addr().unwrap().to_string();
    fails_with(
        &["run", "thesis", "--sim", "--foxglove", &addr],
        &[&format!("--foxglove {addr}: cannot listen"), "in use"],
    );
}
