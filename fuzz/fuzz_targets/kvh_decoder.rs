//! The KVH output-message decoder, fed an arbitrary byte stream in arbitrary chunks. The first input byte
//! seeds the chunk sizes (1 to 64 bytes); the rest is the stream. The decoder reads the stream as rates in
//! degrees, acceleration in g, °C, so that its values are the message's floats unscaled.
//!
//! Invariants beyond "no panic":
//! - the chunking does not matter: samples and statistics equal those of one push of the whole stream;
//! - the decoder agrees with a naive reference written here from the ICD's layout alone (its own bitwise
//!   CRC-32/MPEG-2 and BIT byte sum; scan byte by byte; take a format A/B/C message or a BIT message where
//!   the header, length and check hold, else move one byte; stop at a header whose message has not all
//!   come): same samples (compared bit for bit, NaN included), counters unwrapped the same way, same frame,
//!   CRC-error (only after a message that ended where the bad one starts), gap and missing-sample counts;
//!   so no message with a bad CRC is ever yielded and no valid one is missed;
//! - the bytes accounted for (messages + dropped) never exceed the bytes pushed.
#![no_main]

use libfuzzer_sys::fuzz_target;
use ratectl_drivers::bridge::ImuSample;
use ratectl_drivers::serial_imu::kvh::{Decoder, Output, RotUnits, Setup};

/// CRC-32/MPEG-2, bit by bit: poly 0x04C11DB7, init 0xFFFFFFFF, no reflection, no final XOR.
fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = 0xFFFF_FFFFu32;
    for &b in bytes {
        crc ^= u32::from(b) << 24;
        for _ in 0..8 {
            crc = if crc & 0x8000_0000 != 0 {
                (crc << 1) ^ 0x04C1_1DB7
            } else {
                crc << 1
            };
        }
    }
    crc
}

#[derive(Debug, Default)]
struct Reference {
    samples: Vec<ImuSample>,
    frames: u64,
    crc_errors: u64,
    gaps: u64,
    samples_missing: u64,
}

fn reference(stream: &[u8]) -> Reference {
    let mut r = Reference::default();
    let mut last: Option<(u8, u64)> = None;
    let mut slots = [None::<f64>; 4];
    let mut synced = false;
    let mut i = 0;
    while i + 4 <= stream.len() {
        let h = &stream[i..i + 4];
        // (length, is a data message, offset of status)
        let kind = match h {
            [0xFE, 0x81, 0xFF, 0x55] => Some((36, true, 28)),
            [0xFE, 0x81, 0xFF, 0x56] => Some((40, true, 32)),
            [0xFE, 0x81, 0xFF, 0x57] => Some((38, true, 32)),
            [0xFE, 0x81, 0x00, 0xAA] => Some((11, false, 0)),
            [0xFE, 0x81, 0x00, 0xAB] => Some((13, false, 0)),
            _ => None,
        };
        let Some((len, data, at)) = kind else {
            i += 1;
            synced = false;
            continue;
        };
        if i + len > stream.len() {
            break;
        }
        let f = &stream[i..i + len];
        let ok = if data {
            crc32(&f[..len - 4]) == u32::from_be_bytes([f[len - 4], f[len - 3], f[len - 2], f[len - 1]])
        } else {
            f[..len - 1].iter().map(|&b| u32::from(b)).sum::<u32>() % 256 == u32::from(f[len - 1])
        };
        if !ok {
            if synced {
                r.crc_errors += 1;
            }
            synced = false;
            i += 1;
            continue;
        }
        synced = true;
        i += len;
        if !data {
            continue;
        }
        let fl = |o: usize| f64::from(f32::from_be_bytes([f[o], f[o + 1], f[o + 2], f[o + 3]]));
        let seq = f[at + 1] & 0x7F;
        let counter = match last {
            None => 0,
            Some((prev, unwrapped)) => {
                let delta = seq.wrapping_sub(prev) & 0x7F;
                if delta != 1 {
                    r.gaps += 1;
                    r.samples_missing += u64::from(delta.saturating_sub(1));
                }
                unwrapped + u64::from(delta.max(1))
            }
        };
        last = Some((seq, counter));
        let (temp_c, mag_ut) = if len == 38 {
            let k = usize::from(seq % 4);
            slots[k] = Some(if k == 0 { fl(28) } else { fl(28) * 100.0 });
            let mag = match slots {
                [_, Some(x), Some(y), Some(z)] => Some([x, y, z]),
                _ => None,
            };
            (slots[0].unwrap_or(f64::NAN), mag)
        } else {
            (f64::from(i16::from_be_bytes([f[at + 2], f[at + 3]])), None)
        };
        r.samples.push(ImuSample {
            counter,
            gyro_dps: [4, 8, 12].map(fl),
            accel_g: [16, 20, 24].map(fl),
            temp_c,
            diag: u16::from(f[at] ^ 0x77),
            mag_ut,
        });
        r.frames += 1;
    }
    r
}

/// A sample as bits, so that NaNs compare equal to themselves.
type Key = (u64, [u64; 3], [u64; 3], u64, u16, Option<[u64; 3]>);

fn key(s: &ImuSample) -> Key {
    (
        s.counter,
        s.gyro_dps.map(f64::to_bits),
        s.accel_g.map(f64::to_bits),
        s.temp_c.to_bits(),
        s.diag,
        s.mag_ut.map(|m| m.map(f64::to_bits)),
    )
}

fn keys(samples: &[ImuSample]) -> Vec<Key> {
    samples.iter().map(key).collect()
}

const SETUP: Setup = Setup {
    rot: Output::Rate,
    rot_units: RotUnits::Deg,
    ..Setup::FACTORY
};

fuzz_target!(|data: &[u8]| {
    let Some((&seed, stream)) = data.split_first() else {
        return;
    };

    let mut whole = Decoder::with_setup(SETUP);
    let mut want = Vec::new();
    whole.push(stream, &mut want);

    let mut chunked = Decoder::with_setup(SETUP);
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
    assert_eq!(keys(&got), keys(&want), "chunking changed the samples");
    assert_eq!(chunked.stats(), whole.stats(), "chunking changed the statistics");

    let st = whole.stats();
    let r = reference(stream);
    assert_eq!(
        keys(&want),
        keys(&r.samples),
        "decoder and reference disagree on the samples"
    );
    assert_eq!(
        (st.frames, st.crc_errors, st.gaps, st.samples_missing),
        (r.frames, r.crc_errors, r.gaps, r.samples_missing),
        "decoder and reference disagree on the statistics"
    );
    assert!(st.frames * 36 + st.bytes_dropped <= stream.len() as u64, "{st:?}");
});
