//! `ratectl tui --sim` driven as a person would, under tmux: keys in with `send-keys`, the screen read back
//! with `capture-pane`, and the simulator's own state read over ACL on TCP (`--sim-acl-tcp`).
//!
//! These tests need tmux and FAIL without it (tests/run.sh installs it).

use ratectl_tests::{acl, bin, table_rates};
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

struct Tmux {
    session: String,
}

fn tmux(args: &[&str]) -> String {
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

impl Tmux {
    /// Starts `ratectl tui --sim` in a 160×48 tmux session; after it exits the shell prints its exit status
    /// and whether the terminal is back in canonical mode, then waits.
    fn start(name: &str, log: &Path) -> Tmux {
        let session = format!("ratectl-{name}-{}", std::process::id());
        let cmd = format!(
            "{} tui --sim --sim-acl-tcp 127.0.0.1:0 --log {}; echo EXIT=$?; stty -a | tr ' ;' '\\n\\n' | grep -x -- '-*icanon'; sleep 600",
            bin("ratectl").display(),
            log.display()
        );
        tmux(&["new-session", "-d", "-s", &session, "-x", "160", "-y", "48", &cmd]);
        Tmux { session }
    }

    fn keys(&self, keys: &[&str]) {
        for k in keys {
            tmux(&["send-keys", "-t", &self.session, k]);
        }
    }

    fn screen(&self) -> Vec<String> {
        tmux(&["capture-pane", "-p", "-t", &self.session])
            .lines()
            .map(str::to_string)
            .collect()
    }

    /// Waits (up to 20 s) until `pred` holds for the screen; returns that screen.
    fn wait(&self, what: &str, pred: impl Fn(&[String]) -> bool) -> Vec<String> {
        let deadline = Instant::now() + Duration::from_secs(20);
        loop {
            let s = self.screen();
            if pred(&s) {
                return s;
            }
            assert!(
                Instant::now() < deadline,
                "never saw {what}; the screen:\n{}",
                s.join("\n")
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// The pid of the program the shell in the pane runs.
    fn child_pid(&self) -> u32 {
        let shell = tmux(&["display-message", "-p", "-t", &self.session, "#{pane_pid}"]);
        let shell = shell.trim();
        let children = std::fs::read_to_string(format!("/proc/{shell}/task/{shell}/children")).unwrap();
        children
            .split_whitespace()
            .next()
            .expect("the shell runs nothing")
            .parse()
            .unwrap()
    }
}

impl Drop for Tmux {
    fn drop(&mut self) {
        let _ = Command::new("tmux")
            .args(["kill-session", "-t", &self.session])
            .output();
    }
}

fn squash(s: &str) -> String {
    s.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// The rate readout of an axis on screen (the row under its name row), deg/s.
fn screen_rate(screen: &[String], axis: u8) -> Option<f64> {
    let name = ["1 inner", "2 middle", "3 outer"][usize::from(axis) - 1];
    let i = screen.iter().position(|l| l.contains(name))?;
    let row = squash(screen.get(i + 1)?);
    let after = row.split("rate ").nth(1)?;
    after.split("°/s").next()?.trim().parse().ok()
}

fn axis_row(screen: &[String], name: &str) -> String {
    screen
        .iter()
        .find(|l| l.contains(name))
        .map(|l| squash(l))
        .unwrap_or_default()
}

/// The simulator's ACL address, from the TUI's log.
fn sim_addr(log: &Path) -> String {
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let text = std::fs::read_to_string(log).unwrap_or_default();
        if let Some(rest) = text.split("simulator ACL also on acl+tcp://").nth(1) {
            return rest.split_whitespace().next().unwrap().to_string();
        }
        assert!(
            Instant::now() < deadline,
            "the TUI never logged the simulator's address:\n{text}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn servo_axis_1_at_10_dps(t: &Tmux, addr: &str) {
    t.wait("the first table state and IMU samples", |s| {
        axis_row(s, "1 inner").contains("interlock Open") && s.iter().any(|l| l.contains("sample rate"))
    });
    t.keys(&["1", "s"]);
    t.wait("axis 1 servoed", |s| axis_row(s, "1 inner").contains("interlock Close"));
    assert_eq!(acl(addr, ":Interlock? 1"), "Close");
    t.keys(&["r", "1", "0", "Enter"]);
    t.wait("the confirmation", |s| {
        s.iter()
            .any(|l| l.contains("command axis 1 to 10 deg/s: start motion?"))
    });
    assert_eq!(acl(addr, ":Read:Rate? 1"), "0", "nothing moves before the confirmation");
    t.keys(&["y"]);
    t.wait("the rate readout at 10 deg/s", |s| screen_rate(s, 1) == Some(10.0));
    let r: f64 = acl(addr, ":Read:Rate? 1").parse().unwrap();
    assert!((r - 10.0).abs() < 1e-9, "the simulator turns at {r} deg/s");
}

#[test]
fn tui_servo_rate_estop_quit() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("tui.log");
    let t = Tmux::start("estop", &log);
    let addr = sim_addr(&log);
    servo_axis_1_at_10_dps(&t, &addr);

    t.keys(&["Space"]);
    let s = t.wait("every axis at rest after the E-stop", |s| {
        s.iter().any(|l| l.contains("E-STOP: at rest, interlocks open"))
    });
    for (axis, name) in [(1, "1 inner"), (2, "2 middle"), (3, "3 outer")] {
        assert_eq!(
            screen_rate(&s, axis),
            Some(0.0),
            "axis {axis} on screen:\n{}",
            s.join("\n")
        );
        assert!(axis_row(&s, name).contains("interlock Open"), "{}", axis_row(&s, name));
    }
    assert_eq!(table_rates(&addr), vec![0.0, 0.0, 0.0]);
    for a in 1..=3 {
        assert_eq!(acl(&addr, &format!(":Interlock? {a}")), "Open");
    }
    let text = std::fs::read_to_string(&log).unwrap();
    let ms: f64 = text
        .split("E-stop reached the table driver ")
        .nth(1)
        .and_then(|r| r.split(" ms").next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no E-stop latency in the log:\n{text}"));
    eprintln!("E-stop latency, key press to driver: {ms} ms");
    assert!(ms < 50.0, "{ms} ms");

    t.keys(&["q"]);
    let s = t.wait("the exit", |s| s.iter().any(|l| l.trim() == "EXIT=0"));
    let s = if s.iter().any(|l| l.contains("icanon")) {
        s
    } else {
        t.wait("stty", |s| s.iter().any(|l| l.contains("icanon")))
    };
    assert!(
        s.iter().any(|l| l.trim() == "icanon"),
        "the terminal is left raw:\n{}",
        s.join("\n")
    );
    assert!(
        !s.iter().any(|l| l.contains("[Space] E-STOP")),
        "the TUI is still on screen:\n{}",
        s.join("\n")
    );
}

#[test]
fn tui_sigterm_stops_the_table_and_restores_the_terminal() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("tui.log");
    let t = Tmux::start("sigterm", &log);
    let addr = sim_addr(&log);
    servo_axis_1_at_10_dps(&t, &addr);
    let pid = t.child_pid();
    let ok = Command::new("kill")
        .args(["-TERM", &pid.to_string()])
        .status()
        .unwrap()
        .success();
    assert!(ok);
    let s = t.wait("the exit", |s| s.iter().any(|l| l.trim().starts_with("EXIT=")));
    let s = if s.iter().any(|l| l.contains("icanon")) {
        s
    } else {
        t.wait("stty", |s| s.iter().any(|l| l.contains("icanon")))
    };
    let all = s.join("\n");
    assert!(s.iter().any(|l| l.trim() == "EXIT=130"), "{all}");
    assert!(all.contains("the table is at rest with its interlocks open"), "{all}");
    assert!(
        s.iter().any(|l| l.trim() == "icanon"),
        "the terminal is left raw:\n{all}"
    );
}
