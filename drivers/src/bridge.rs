//! The SPI-bridge frame: how a microcontroller forwards each IMU burst over USB serial (or TCP).
//!
//! The payload is modelled on the ADIS1646x 32-bit burst read. Every multi-byte field is big-endian, as the
//! words come off SPI.
//!
//! ```text
//! offset size field
//!  0     2    sync            0xA5 0x5A
//!  2     1    payload length  30
//!  3     2    DIAG_STAT       u16, 0 = healthy (bit meanings as ADIS1646x)
//!  5     12   X/Y/Z_GYRO      i32 each, (OUT << 16) | LOW, GYRO_LSB_DPS per bit
//! 17     12   X/Y/Z_ACCL      i32 each, (OUT << 16) | LOW, ACCEL_LSB_G per bit
//! 29     2    TEMP_OUT        i16, TEMP_LSB_C per bit, 0 = 0 °C
//! 31     2    DATA_CNTR       u16, +1 per sample, wraps at 65536
//! 33     2    CRC-16          CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) over bytes 2..33
//! ```
//!
//! LSB scales are those of the ADIS16465-2 in 32-bit mode: 0.025 deg/s and 0.25 mg per 16-bit LSB, divided
//! by 2^16 for the low word. Full scale is ±32768 × 0.025 = ±819 deg/s and ±8.19 g.

use serde::{Deserialize, Serialize};

pub const SYNC: [u8; 2] = [0xA5, 0x5A];
pub const PAYLOAD_LEN: usize = 30;
pub const FRAME_LEN: usize = 2 + 1 + PAYLOAD_LEN + 2;
pub const GYRO_LSB_DPS: f64 = 0.025 / 65536.0;
pub const ACCEL_LSB_G: f64 = 0.25e-3 / 65536.0;
pub const TEMP_LSB_C: f64 = 0.1;

const CRC16: crc::Crc<u16> = crc::Crc::<u16>::new(&crc::CRC_16_IBM_3740);

/// One burst as it travels: raw output words.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Burst {
    pub diag: u16,
    pub gyro: [i32; 3],
    pub accel: [i32; 3],
    pub temp: i16,
    pub counter: u16,
}

/// One decoded sample in engineering units, raw (uncalibrated).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct ImuSample {
    /// DATA_CNTR unwrapped: counts every sample since the stream started, gaps included.
    pub counter: u64,
    pub gyro_dps: [f64; 3],
    pub accel_g: [f64; 3],
    pub temp_c: f64,
    pub diag: u16,
}

fn quantize(v: f64, lsb: f64) -> i32 {
    // Saturates like the sensor does at full scale.
    (v / lsb).round().clamp(i32::MIN as f64, i32::MAX as f64) as i32
}

impl Burst {
    /// Quantises engineering values to output words (round to nearest, saturating).
    pub fn from_si(gyro_dps: [f64; 3], accel_g: [f64; 3], temp_c: f64, counter: u16, diag: u16) -> Self {
        Burst {
            diag,
            gyro: gyro_dps.map(|v| quantize(v, GYRO_LSB_DPS)),
            accel: accel_g.map(|v| quantize(v, ACCEL_LSB_G)),
            temp: (temp_c / TEMP_LSB_C).round().clamp(i16::MIN as f64, i16::MAX as f64) as i16,
            counter,
        }
    }

    pub fn encode(&self) -> [u8; FRAME_LEN] {
        let mut f = [0u8; FRAME_LEN];
        f[..2].copy_from_slice(&SYNC);
        f[2] = PAYLOAD_LEN as u8;
        f[3..5].copy_from_slice(&self.diag.to_be_bytes());
        for i in 0..3 {
            f[5 + 4 * i..9 + 4 * i].copy_from_slice(&self.gyro[i].to_be_bytes());
            f[17 + 4 * i..21 + 4 * i].copy_from_slice(&self.accel[i].to_be_bytes());
        }
        f[29..31].copy_from_slice(&self.temp.to_be_bytes());
        f[31..33].copy_from_slice(&self.counter.to_be_bytes());
        let crc = CRC16.checksum(&f[2..33]);
        f[33..35].copy_from_slice(&crc.to_be_bytes());
        f
    }

    /// Parses one complete frame, checking sync, length and CRC.
    pub fn decode(f: &[u8; FRAME_LEN]) -> Result<Self, FrameError> {
        if f[..2] != SYNC {
            return Err(FrameError::Sync);
        }
        if f[2] as usize != PAYLOAD_LEN {
            return Err(FrameError::Length(f[2]));
        }
        let crc = u16::from_be_bytes([f[33], f[34]]);
        if CRC16.checksum(&f[2..33]) != crc {
            return Err(FrameError::Crc);
        }
        let i32_at = |o: usize| i32::from_be_bytes([f[o], f[o + 1], f[o + 2], f[o + 3]]);
        Ok(Burst {
            diag: u16::from_be_bytes([f[3], f[4]]),
            gyro: [i32_at(5), i32_at(9), i32_at(13)],
            accel: [i32_at(17), i32_at(21), i32_at(25)],
            temp: i16::from_be_bytes([f[29], f[30]]),
            counter: u16::from_be_bytes([f[31], f[32]]),
        })
    }
}

/// Why a candidate frame was rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    #[error("no sync bytes")]
    Sync,
    #[error("payload length {0}, expected 30")]
    Length(u8),
    #[error("CRC mismatch")]
    Crc,
}
