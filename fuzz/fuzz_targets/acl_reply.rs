//! The controller's side of ACL: one reply line, as `AclClient::read_line` hands it on (bytes up to LF,
//! lossy UTF-8, trailing CR/LF cut), through every parser the driver applies to replies.
//!
//! Invariants beyond "no panic": an `ERR` reply that parses re-formats to the same code and text; a
//! `<code>,"<text>"` pair and a `:R:V?...` state reply re-format to text that parses back to the same
//! values; the reply words (mode, interlock, axis) round-trip through their `Display`.
#![no_main]

use libfuzzer_sys::fuzz_target;
use ratectl_drivers::acl::{parse_code_text, parse_err};
use ratectl_drivers::table::{parse_state_reply, AxisSel, Interlock, Mode};
use ratectl_drivers::Error;

const CMD: &str = ":R:P? 1";

fuzz_target!(|data: &[u8]| {
    let line = data.split(|&b| b == b'\n').next().unwrap_or_default();
    let reply = String::from_utf8_lossy(line);
    let reply = reply.trim_end_matches(['\r', '\n']);

    match parse_err(CMD, reply) {
        Ok(Some(Error::Acl { code, text, command })) => {
            assert_eq!(command, CMD);
            let again = format!("ERR {code},\"{text}\"");
            match parse_err(CMD, &again) {
                Ok(Some(Error::Acl { code: c2, text: t2, .. })) => {
                    assert_eq!((c2, &t2), (code, &text), "{reply:?} re-formatted as {again:?}")
                }
                other => panic!("{reply:?} re-formatted as {again:?} parses as {other:?}"),
            }
        }
        Ok(Some(other)) => panic!("parse_err returned a non-ACL error {other:?}"),
        // Only a reply that does not start with `ERR` counts as a value.
        Ok(None) => assert!(
            !reply.get(..3).is_some_and(|p| p.eq_ignore_ascii_case("ERR")) || reply.as_bytes().get(3) != Some(&b' '),
            "{reply:?} looks like ERR but was taken as a value"
        ),
        Err(Error::Protocol { reply: r, command, .. }) => {
            assert_eq!((r.as_str(), command.as_str()), (reply, CMD));
        }
        Err(other) => panic!("parse_err failed with a non-protocol error {other:?}"),
    }

    if let Some((code, text)) = parse_code_text(reply) {
        let again = format!("{code},\"{text}\"");
        assert_eq!(parse_code_text(&again), Some((code, text)), "{reply:?} vs {again:?}");
    }

    if let Ok(states) = parse_state_reply(reply) {
        let mut fields: Vec<String> = Vec::new();
        for s in &states {
            assert!(s.position_deg.is_finite() && s.rate_dps.is_finite() && s.accel_dps2.is_finite());
            fields.extend([s.position_deg, s.rate_dps, s.accel_dps2].map(|v| format!("{v}")));
        }
        fields.extend(states.iter().map(|s| s.mode.to_string()));
        fields.extend(states.iter().map(|s| s.interlock.to_string()));
        let again = fields.join(";");
        let back = parse_state_reply(&again).unwrap_or_else(|e| panic!("{reply:?} re-formatted as {again:?}: {e}"));
        assert_eq!(back, states, "{reply:?} vs {again:?}");
    }

    if let Ok(m) = reply.parse::<Mode>() {
        assert_eq!(m.to_string().parse::<Mode>().ok(), Some(m));
    }
    if let Ok(i) = reply.parse::<Interlock>() {
        assert_eq!(i.to_string().parse::<Interlock>().ok(), Some(i));
    }
    if let Ok(a) = reply.parse::<AxisSel>() {
        assert_eq!(a.to_string().parse::<AxisSel>().ok(), Some(a));
    }
});
