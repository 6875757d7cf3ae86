//! The Epson UART burst decoder, fed an arbitrary byte stream in arbitrary chunks. The first input byte
//! seeds the chunk sizes (1 to 64 bytes) and, by its top bit, the configuration (rate output at 100 Hz, or
//! increments at 125 Hz); the rest is the stream.
//!
//! Invariants beyond "no panic":
//! - the chunking does not matter: samples and statistics equal those of one push of the whole stream;
//! - every yielded sample is that of a burst in the stream whose header, delimiter and 16-bit word-sum
//!   checksum (computed here, from the layout alone) hold, in stream order: no burst with a bad checksum
//!   is ever yielded;
//! - the counter never goes backwards, and frames equals the samples yielded;
//! - the bytes accounted for (frames + dropped) never exceed the bytes pushed.
#![no_main]

use libfuzzer_sys::fuzz_target;
use ratectl_drivers::bridge::ImuSample;
use ratectl_drivers::serial_imu::epson::{Config, Decoder, Output};

/// ratectl's bursts: 0x80, 34 data bytes (the last two the checksum), 0x0D.
const LEN: usize = 36;

fn valid(f: &[u8]) -> bool {
    if f.len() != LEN || f[0] != 0x80 || f[LEN - 1] != 0x0D {
        return false;
    }
    let sum = f[1..LEN - 3]
        .chunks(2)
        .map(|w| u16::from_be_bytes([w[0], w[1]]))
        .fold(0u16, u16::wrapping_add);
    sum == u16::from_be_bytes([f[LEN - 3], f[LEN - 2]])
}

fn same_values(a: &ImuSample, b: &ImuSample) -> bool {
    let bits = |s: &ImuSample| {
        (
            s.gyro_dps.map(f64::to_bits),
            s.accel_g.map(f64::to_bits),
            s.temp_c.to_bits(),
            s.diag,
        )
    };
    bits(a) == bits(b)
}

fuzz_target!(|data: &[u8]| {
    let Some((&seed, stream)) = data.split_first() else {
        return;
    };
    let cfg = if seed & 0x80 == 0 {
        Config {
            rate_hz: Some(100.0),
            ..Config::default()
        }
    } else {
        Config {
            rate_hz: Some(125.0),
            output: Output::Increment,
            ..Config::default()
        }
    };

    let mut whole = Decoder::new(&cfg);
    let mut want = Vec::new();
    whole.push(stream, &mut want);

    let mut chunked = Decoder::new(&cfg);
    let mut got = Vec::new();
    let mut state = u32::from(seed) | 0x100;
    let mut rest = stream;
    while !rest.is_empty() {
        state ^= state << 13;
        state ^= state >> 17;
        state ^= state << 5;
        let n = (1 + state as usize % 64).min(rest.len());
        chunked.push(&rest[..n], &mut got);
        rest = &rest[n..];
    }
    assert_eq!(got, want, "chunking changed the samples");
    assert_eq!(chunked.stats(), whole.stats(), "chunking changed the statistics");

    let st = whole.stats();
    assert_eq!(st.frames, want.len() as u64);
    assert!(
        st.frames * LEN as u64 + st.bytes_dropped <= stream.len() as u64,
        "{st:?}"
    );
    assert!(
        want.windows(2).all(|w| w[1].counter > w[0].counter),
        "counter went backwards"
    );

    // Each sample is the decoding of a valid burst, in order.
    let mut from = 0;
    for s in &want {
        let at = (from..stream.len().saturating_sub(LEN - 1))
            .find(|&p| {
                let f = &stream[p..p + LEN];
                if !valid(f) {
                    return false;
                }
                let mut one = Vec::new();
                Decoder::new(&cfg).push(f, &mut one);
                one.len() == 1 && same_values(&one[0], s)
            })
            .unwrap_or_else(|| panic!("sample {s:?} is no valid burst in the stream after byte {from}"));
        from = at + LEN;
    }
});
