//! A DBC file and its ratectl mapping, both from outside (`dbc+can://…?dbc=F&map=M`). The input is split at
//! its first NUL byte into the DBC text and the mapping text (lossy UTF-8, as a file read would refuse
//! anything else). Compiling them must return a decoder or an error, never panic. When they compile, the
//! encoder built from the same texts encodes samples made from the input's bytes, and the decoder decodes
//! those frames and the input's bytes as frames, again without panicking, with finite values and increasing
//! counters.
#![no_main]

use libfuzzer_sys::fuzz_target;
use ratectl_drivers::bridge::ImuSample;
use ratectl_drivers::can::dbc::{DbcDecoder, DbcEncoder};
use ratectl_drivers::can::{CanId, Frame};

fuzz_target!(|data: &[u8]| {
    let (dbc, map) = match data.iter().position(|&b| b == 0) {
        Some(i) => (&data[..i], &data[i + 1..]),
        None => (data, &[][..]),
    };
    let (dbc, map) = (String::from_utf8_lossy(dbc), String::from_utf8_lossy(map));
    let Ok(mut d) = DbcDecoder::from_strs(&dbc, &map) else {
        return;
    };
    if data.is_empty() {
        return;
    }
    let mut frames = Vec::new();
    if let Ok(e) = DbcEncoder::from_strs(&dbc, &map) {
        for (k, c) in data.chunks(8).take(64).enumerate() {
            let v = |i: usize| f64::from(*c.get(i).unwrap_or(&0) as i8) * 0.5;
            let s = ImuSample {
                counter: k as u64,
                gyro_dps: [v(0), v(1), v(2)],
                accel_g: [v(3) / 100.0, v(4) / 100.0, v(5) / 100.0],
                temp_c: v(6),
                diag: u16::from(*c.get(7).unwrap_or(&0)),
                mag_ut: (k % 2 == 0).then(|| [v(0), v(1), v(2)]),
            };
            e.encode(&s, &mut frames);
        }
    }
    // The input's own bytes as frames too, on every id from the first byte on.
    for (k, c) in data.chunks(8).take(64).enumerate() {
        if let Ok(f) = Frame::new(CanId::Standard(((k as u16) + u16::from(data[0])) & 0x7FF), c) {
            frames.push(f);
        }
    }
    let mut out = Vec::new();
    for f in &frames {
        d.push_frame(f, &mut out);
    }
    for w in out.windows(2) {
        assert!(w[1].counter > w[0].counter, "counter went back: {w:?}");
    }
    for s in &out {
        assert!(s.gyro_dps.iter().chain(&s.accel_g).all(|v| v.is_finite()), "{s:?}");
    }
});
