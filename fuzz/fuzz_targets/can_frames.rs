//! The CAN frames ratectl reads from outside: an IMU's J1939 (ARI, ACCS, magnetometer, address claim) and
//! DBC streams, and the CiA 402 drives' SDO responses, TPDOs and EMCY. The input is a stream of frames:
//! per frame a header byte (bit 0: extended id, bit 1: CAN FD, bits 2–7: data length, clipped), four id bytes
//! (little-endian, masked to the id's width), then the data. The first input byte picks the J1939 source
//! address.
//!
//! Invariants beyond "no panic":
//! - every frame is accounted for once by each decoder's statistics (frames, unknown, bad);
//! - samples' counters strictly increase, and their values are finite;
//! - a CiA 402 message that decodes encodes back to bytes that decode to the same message.
#![no_main]

use libfuzzer_sys::fuzz_target;
use ratectl_drivers::bridge::ImuSample;
use ratectl_drivers::can::cia402::{Emcy, SdoRequest, SdoResponse, Tpdo1, Tpdo2};
use ratectl_drivers::can::dbc::DbcDecoder;
use ratectl_drivers::can::j1939::J1939Decoder;
use ratectl_drivers::can::{CanId, Frame};

fn frames(mut d: &[u8]) -> Vec<Frame> {
    let mut out = Vec::new();
    while d.len() >= 5 {
        let h = d[0];
        let raw = u32::from_le_bytes([d[1], d[2], d[3], d[4]]);
        d = &d[5..];
        let fd = h & 2 != 0;
        let len = usize::from(h >> 2).min(if fd { 64 } else { 8 }).min(d.len());
        let id = if h & 1 != 0 {
            CanId::Extended(raw & 0x1FFF_FFFF)
        } else {
            CanId::Standard((raw & 0x7FF) as u16)
        };
        let f = if fd {
            Frame::new_fd(id, &d[..len])
        } else {
            Frame::new(id, &d[..len])
        };
        if let Ok(f) = f {
            out.push(f);
        }
        d = &d[len..];
    }
    out
}

fn check_samples(who: &str, s: &[ImuSample]) {
    for w in s.windows(2) {
        assert!(w[1].counter > w[0].counter, "{who}: counter went back: {w:?}");
    }
    for x in s {
        assert!(
            x.gyro_dps.iter().chain(&x.accel_g).all(|v| v.is_finite()) && x.temp_c.is_finite(),
            "{who}: {x:?}"
        );
    }
}

fuzz_target!(|data: &[u8]| {
    let Some((&sa, rest)) = data.split_first() else {
        return;
    };
    let fs = frames(rest);
    let n = fs.len() as u64;

    let mut j = J1939Decoder::new(sa);
    let mut out = Vec::new();
    for f in &fs {
        j.push_frame(f, &mut out);
    }
    check_samples("j1939", &out);
    let st = j.stats();
    assert!(
        st.frames + st.unknown_frames + st.bad_frames <= n,
        "j1939 {st:?} of {n}"
    );

    for fd in [false, true] {
        let mut d = DbcDecoder::shipped(fd).expect("the shipped DBC compiles");
        let mut out = Vec::new();
        for f in &fs {
            d.push_frame(f, &mut out);
        }
        check_samples("dbc", &out);
        let st = d.stats();
        assert!(st.unknown_frames + st.bad_frames <= n, "dbc {st:?} of {n}");
    }

    for f in &fs {
        let b = f.data();
        if let Ok(r) = SdoResponse::decode(b) {
            assert_eq!(SdoResponse::decode(r.encode(1).data()), Ok(r));
        }
        if let Ok(r) = SdoRequest::decode(b) {
            assert_eq!(SdoRequest::decode(r.encode(1).data()), Ok(r));
        }
        if let Some(t) = Tpdo1::decode(b) {
            assert_eq!(Tpdo1::decode(t.encode(1).data()), Some(t));
        }
        if let Some(t) = Tpdo2::decode(b) {
            assert_eq!(Tpdo2::decode(t.encode(1).data()), Some(t));
        }
        if let Some(e) = Emcy::decode(b) {
            assert_eq!(Emcy::decode(e.encode(1).data()), Some(e));
        }
    }
});
