//! The simulator's ACL command parser and executor, fed a byte stream the way its serial and TCP servers
//! split it: lines at CR, LF or CRLF, empty lines skipped, lossy UTF-8, overlong lines cut to
//! `MAX_LINE_LEN + 1` bytes. The table is stepped 10 ms between lines, and the host watchdog checked.
//!
//! Invariants beyond "no panic": every reply is one frame the controller's `frame::check` reads back whole,
//! with the same code and a text of one ASCII line ended by CR/LF; an error's code is one of ours (100 and
//! up) and its text is not empty; the error queue stays bounded; and whatever the commands, every axis stays finite, wrapped to (-180, 180] and
//! within the table's absolute rate and acceleration limits.
#![no_main]

use std::time::{Duration, Instant};

use libfuzzer_sys::fuzz_target;
use ratectl_drivers::acl::frame;
use sim_table::acl::{AclServer, ERROR_QUEUE_LEN, MAX_LINE_LEN};
use sim_table::table::Table;
use sim_table::TableConfig;

const DT_S: f64 = 0.01;
/// Rounding slack on the absolute limits: the integrator may land a few ulps past them.
const SLACK: f64 = 1e-9;

fuzz_target!(|data: &[u8]| {
    let config = TableConfig::default();
    let mut table = Table::new(&config);
    let mut acl = AclServer::new();
    let mut now = Instant::now();
    let mut lines: Vec<Vec<u8>> = Vec::new();
    let mut cur = Vec::new();
    for &b in data {
        if b == b'\r' || b == b'\n' {
            if !cur.is_empty() {
                lines.push(std::mem::take(&mut cur));
            }
        } else if cur.len() <= MAX_LINE_LEN {
            cur.push(b);
        }
    }
    for raw in lines {
        let line = String::from_utf8_lossy(&raw);
        let reply = acl.handle_line(&mut table, &line, now);
        let bytes = reply.encode();
        assert_eq!(frame::check(&bytes), Ok(Some(bytes.len())), "{line:?}: {reply:?}");
        let f = frame::parse(&bytes);
        assert_eq!(f.code, reply.code);
        assert!(f.raw.ends_with(b"\r\n"), "{line:?}: {reply:?}");
        assert!(
            f.text().is_ascii() && !f.text().contains(&b'\r') && !f.text().contains(&b'\n'),
            "{line:?}: reply {reply:?}"
        );
        if reply.code != 0 {
            assert!(reply.code >= 100 && !reply.text.is_empty(), "{line:?}: {reply:?}");
        }
        assert!(acl.error_queue_len() <= ERROR_QUEUE_LEN);
        now += Duration::from_millis(10);
        table.step(DT_S);
        acl.check_watchdog(&mut table, now);
        for a in 1..=3u8 {
            let s = table.axis(a).expect("axes 1..=3 exist");
            let abs = config.absolute[usize::from(a - 1)];
            assert!(
                s.position_deg > -180.0 && s.position_deg <= 180.0,
                "{line:?}: axis {a} at {} deg",
                s.position_deg
            );
            assert!(
                s.rate_dps.abs() <= abs.rate_dps + SLACK,
                "{line:?}: axis {a} at {} deg/s",
                s.rate_dps
            );
            assert!(
                s.accel_dps2.abs() <= abs.accel_dps2 + SLACK,
                "{line:?}: axis {a} at {} deg/s²",
                s.accel_dps2
            );
        }
    }
});
