//! The simulator's Actidyn and Ideal Aerosmith servers, fed a byte stream the way its serial and TCP
//! servers split it (lines at CR, LF or CRLF, empty lines skipped, lossy UTF-8). The first byte chooses the
//! protocol and the table's axis count; the table is stepped 10 ms between lines.
//!
//! Invariants beyond "no panic": an Actidyn reply is nothing, one `ALM` line, or one LF-ended ASCII line
//! that the driver's own parser (`actidyn::parse_reply`) reads back with as many values as it announces;
//! an Ideal Aerosmith reply is one line and the prompt, which the driver's `aerosmith::parse_reply` reads
//! as a refusal exactly when it starts with `?`; the alarms stay bounded; and whatever the commands, every
//! axis stays finite, wrapped to (-180, 180] and within the table's absolute rate and acceleration limits.
#![no_main]

use libfuzzer_sys::fuzz_target;
use ratectl_drivers::{actidyn, aerosmith};
use sim_table::actidyn::{ActidynServer, MAX_ALARMS};
use sim_table::aerosmith::AerosmithServer;
use sim_table::table::Table;
use sim_table::TableConfig;

const DT_S: f64 = 0.01;
/// Rounding slack on the absolute limits: the integrator may land a few ulps past them.
const SLACK: f64 = 1e-9;
const MAX_LINE: usize = 4096;

fuzz_target!(|data: &[u8]| {
    let Some((&head, data)) = data.split_first() else {
        return;
    };
    let is_actidyn = head & 1 == 0;
    let axes = if is_actidyn { 1 + (head >> 1) % 3 } else { 1 };
    let config = TableConfig {
        axes,
        ..TableConfig::default()
    };
    let mut table = Table::new(&config);
    let mut actidyn_server = ActidynServer::new();
    let mut aerosmith_server = AerosmithServer::new();
    let mut lines: Vec<Vec<u8>> = Vec::new();
    let mut cur = Vec::new();
    for &b in data {
        if b == b'\r' || b == b'\n' {
            if !cur.is_empty() {
                lines.push(std::mem::take(&mut cur));
            }
        } else if cur.len() <= MAX_LINE {
            cur.push(b);
        }
    }
    for raw in lines {
        let line = String::from_utf8_lossy(&raw);
        if is_actidyn {
            let reply = actidyn_server.handle_line(&mut table, &line);
            if !reply.is_empty() {
                let body = reply
                    .strip_suffix('\n')
                    .unwrap_or_else(|| panic!("{line:?}: {reply:?} not LF-ended"));
                assert!(body.is_ascii() && !body.contains(['\r', '\n']), "{line:?}: {reply:?}");
                if !body.starts_with("ALM ") {
                    let count: usize = body.split(',').next().unwrap().trim().parse().unwrap();
                    let values = actidyn::parse_reply(body, actidyn::Expect::Exactly(count));
                    assert_eq!(values.map(|v| v.len()), Some(count), "{line:?}: {reply:?}");
                }
            }
            assert!(actidyn_server.alarms().len() <= MAX_ALARMS);
        } else {
            let reply = aerosmith_server.handle_line(&mut table, &line);
            let body = reply
                .strip_suffix("\r\n>\r\n")
                .unwrap_or_else(|| panic!("{line:?}: {reply:?} without the prompt"));
            assert!(
                body.is_ascii() && !body.contains(['\r', '\n', '>']),
                "{line:?}: {reply:?}"
            );
            assert_eq!(
                aerosmith::parse_reply(body).is_err(),
                body.starts_with('?'),
                "{line:?}: {reply:?}"
            );
        }
        table.step(DT_S);
        for (a, s) in table.snapshot().iter().enumerate() {
            let abs = config.absolute[a];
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
