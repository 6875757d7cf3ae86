//! The controller's side of ACL: a byte stream of reply frames (u32 LE error code, u32 LE length, text), as
//! `AclClient` takes it apart with `frame::check` and `frame::parse`, and each frame's text through every
//! parser the driver applies to replies.
//!
//! Invariants beyond "no panic": `check` finds a frame exactly when its header and announced text are in,
//! refuses a length over `MAX_TEXT_LEN` from the header alone, and a parsed frame encodes back to its
//! bytes; a `<code>,"<text>"` pair and a `:R:V?...` state reply re-format to text that parses back to the
//! same values; the reply words (mode, interlock, axis) round-trip through their `Display`.
#![no_main]

use libfuzzer_sys::fuzz_target;
use ratectl_drivers::acl::frame::{self, FrameError, HEADER_LEN, MAX_TEXT_LEN};
use ratectl_drivers::acl::parse_code_text;
use ratectl_drivers::table::{parse_state_reply, AxisSel, Interlock, Mode};

fuzz_target!(|data: &[u8]| {
    let mut rest = data;
    loop {
        match frame::check(rest) {
            Ok(None) => {
                let whole = rest.len() >= HEADER_LEN
                    && rest.len() >= HEADER_LEN + u32::from_le_bytes(rest[4..8].try_into().unwrap()) as usize;
                assert!(!whole, "a whole frame reported incomplete");
                break;
            }
            Err(FrameError::TooLong { length, .. }) => {
                assert!(length as usize > MAX_TEXT_LEN);
                break;
            }
            Ok(Some(n)) => {
                let f = frame::parse(&rest[..n]);
                assert_eq!(n, HEADER_LEN + f.raw.len());
                assert_eq!(frame::encode(f.code, f.raw), rest[..n]);
                let reply = String::from_utf8_lossy(f.text()).trim().to_string();
                texts(&reply);
                rest = &rest[n..];
            }
        }
    }
});

fn texts(reply: &str) {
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
}
