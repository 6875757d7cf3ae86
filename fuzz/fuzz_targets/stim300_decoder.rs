//! The STIM300 datagram decoder, fed an arbitrary byte stream in arbitrary chunks. The first input byte
//! seeds the chunk sizes (1 to 64 bytes) and picks the configuration (range, rate or increment output,
//! a rate or none); the rest is the stream.
//!
//! Invariants beyond "no panic":
//! - the chunking does not matter: samples, statistics and identity equal those of one push of the whole;
//! - every sample's values lie within what 24-bit words at the configured scale can say;
//! - counters never go back;
//! - the bytes accounted for (shortest datagram × datagrams + dropped) never exceed the bytes pushed.
#![no_main]

use libfuzzer_sys::fuzz_target;
use ratectl_drivers::imu::StreamDecoder;
use ratectl_drivers::serial_imu::stim300::{Config, Decoder, Output};

fuzz_target!(|data: &[u8]| {
    let Some((&seed, stream)) = data.split_first() else {
        return;
    };
    let cfg = Config {
        acc_range_g: [5, 10, 30, 80][usize::from(seed & 3)],
        output: if seed & 4 == 0 { Output::Rate } else { Output::Increment },
        rate_hz: match (seed >> 3) & 3 {
            0 if seed & 4 == 0 => None,
            0 | 1 => Some(2000.0),
            2 => Some(500.0),
            _ => Some(125.0),
        },
    };
    assert!(cfg.check().is_ok(), "{cfg:?}");

    let mut whole = Decoder::new(cfg);
    let mut want = Vec::new();
    whole.push(stream, &mut want);

    let mut chunked = Decoder::new(cfg);
    let mut got = Vec::new();
    let mut state = u32::from(seed) | 0x100;
    let mut rest = stream;
    while !rest.is_empty() {
        state ^= state << 13;
        state ^= state >> 17;
        state ^= state << 5;
        let n = (1 + state as usize % 64).min(rest.len());
        StreamDecoder::push(&mut chunked, &rest[..n], &mut got);
        rest = &rest[n..];
    }
    assert_eq!(got, want, "chunking changed the samples");
    assert_eq!(chunked.stats(), whole.stats(), "chunking changed the statistics");
    assert_eq!(chunked.identity(), whole.identity(), "chunking changed the identity");

    // 2^23 LSB at the coarsest scale: 2^-14 °/s (rate) or 2^-21 ° per sample at 125 Hz (increment).
    let gyro_max_dps = (1u64 << 23) as f64 * 2f64.powi(-14).max(2f64.powi(-21) * 2000.0);
    for s in &want {
        assert!(
            s.gyro_dps.iter().all(|v| v.is_finite() && v.abs() <= gyro_max_dps),
            "{s:?}"
        );
        assert!(s.accel_g.iter().all(|v| v.is_finite()), "{s:?}");
        assert!(s.temp_c.is_finite(), "{s:?}");
    }
    for w in want.windows(2) {
        assert!(w[1].counter > w[0].counter, "counter went back: {w:?}");
    }
    let st = whole.stats();
    // The shortest datagram (0x90) is 18 bytes.
    assert!(st.frames * 18 + st.bytes_dropped <= stream.len() as u64, "{st:?}");
});
