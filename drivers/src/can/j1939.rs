//! SAE J1939 IMUs: the 29-bit identifier, and the two J1939-71 parameter groups automotive IMUs send,
//! ARI (angular rate, PGN 0xF02A = 61482) and ACCS (acceleration, PGN 0xF02D = 61485), paired into
//! [`ImuSample`]s by [`J1939Decoder`], with ratectl's proprietary MAG (magnetic field, PGN 0xFF4D =
//! 65357) for a 9-axis unit. [`encode_ari`], [`encode_accs`] and [`encode_mag`] build the frames, for the
//! simulator and the tests.
//!
//! # Identifier
//!
//! ```text
//! bits 28..26 priority (0 = highest)   bit 25 EDP   bit 24 DP   bits 23..16 PF   bits 15..8 PS   bits 7..0 SA
//! ```
//!
//! PF < 240 is PDU1: PS is a destination address and not part of the PGN. PF ≥ 240 is PDU2: PS is the
//! group extension, part of the PGN. PGN = EDP, DP, PF and (PDU2 only) PS: 18 bits.
//!
//! # Layouts
//!
//! Bytes numbered from 1 as in J1939-71; 16-bit values little-endian (LSB first):
//!
//! ```text
//! ARI  61482  1-2 pitch rate   3-4 roll rate      5-6 yaw rate       1/128 deg/s per bit, offset -250 deg/s
//!             7   bits 1-2 pitch FOM, 3-4 roll FOM, 5-6 yaw FOM, 7-8 reserved
//!             8   measurement latency, 0.5 ms per bit
//! ACCS 61485  1-2 lateral      3-4 longitudinal   5-6 vertical       0.01 m/s² per bit, offset -320 m/s²
//!             7   bits 1-2 lateral FOM, 3-4 longitudinal FOM, 5-6 vertical FOM,
//!                 7-8 support variable transmission repetition rate
//!             8   not used (0xFF)
//! MAG  65357  1-2 lateral      3-4 longitudinal   5-6 vertical       0.01 µT per bit, offset -320 µT
//!             7   bits 1-2 lateral FOM, 3-4 longitudinal FOM, 5-6 vertical FOM, 7-8 reserved (ones)
//!             8   not used (0xFF)
//! ```
//!
//! J1939-71 has no magnetometer parameter group, so MAG is ratectl's own, in the proprietary B range
//! (PF 0xFF, group extension 0x4D = 'M'; PGNs 0xFF00..0xFFFF are each manufacturer's to define, so a real
//! unit's PGN and layout will differ). It copies ACCS: the same axis order, little-endian unsigned words
//! with an offset, and FOM byte. 0.01 µT per bit is the bridge frame's magnetometer LSB (0.1 mgauss); the
//! range, −320..+322.55 µT, covers the Earth's field (25..65 µT) with room for hard iron.
//!
//! Figures of merit: 0 fully functional, 1 degraded, 2 error, 3 not available. A 16-bit value of 0xFB00 and
//! above is no number: 0xFExx means error, 0xFFxx not available (0xFB00..0xFDFF are reserved).
//!
//! Sources (J1939-71 itself is not public): the LORD MicroStrain MV5-AR user manual's ACCS table (bytes 1-6
//! lateral, longitudinal, vertical; byte 7 the three FOMs; "right-handed axis system, Z axis points up"),
//! Honeywell's TARS user manual (ARI status byte pitch/roll/yaw, example frames `0CF02AE2#007D007D007D0005`
//! and `0CF02DE2#007D007DD5800005`, the latter +1 g vertical at rest), Aceinna's OpenRTK J1939 message
//! tables (PF 240, PS 42 and 45), and DBCs generated from the J1939 digital annex (ARI signal
//! start bits 0/16/32, FOMs at bits 48/50/52, latency at 56; ACCS FOMs at 48/50/52 and the repetition-rate
//! flag at 54). Some devices send ACCS with 7 bytes, so 7 and 8 are both accepted.
//!
//! # Axis convention (one place: [`GYRO_FROM_ARI`], [`ACCEL_FROM_ACCS`])
//!
//! ratectl's IMU axes are x = longitudinal (roll axis), y = lateral (pitch axis), z = vertical (yaw axis),
//! right-handed with z up, as the MV5-AR manual states for its J1939 output: an accelerometer at rest with
//! its vertical axis up reads +1 g, as in ratectl's frame conventions. Signs are passed through as sent;
//! J1939 does not flip any of them relative to that frame. Accelerations are converted to g with standard
//! gravity, 9.80665 m/s² (as the SPI bridge reports them), not local gravity.

use crate::bridge::{BridgeStats, ImuSample};
use crate::can::imu::FrameDecoder;
use crate::can::{CanId, Event, Frame};
use crate::error::{Error, Result};

/// PGN of Address Claimed (J1939-81): the sender's 64-bit NAME, to the global address.
pub const PGN_ADDRESS_CLAIMED: u32 = 0xEE00;
/// PGN of Request (J1939-21): three bytes, the PGN asked for.
pub const PGN_REQUEST: u32 = 0xEA00;
/// The null address: what a node without an address of its own sends from (J1939-81 allows a Request for
/// Address Claimed from it).
pub const NULL_ADDRESS: u8 = 0xFE;
/// The global (broadcast) destination.
pub const GLOBAL_ADDRESS: u8 = 0xFF;

/// A J1939-81 NAME: 64 bits, sent little-endian in Address Claimed. The fields a lab reads as the unit's
/// identity: the identity number (21 bits, the manufacturer's serial number), the manufacturer code (11
/// bits, assigned by SAE), and the function (8 bits) with its instance.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Name(pub u64);

impl Name {
    pub fn identity_number(self) -> u32 {
        (self.0 & 0x1F_FFFF) as u32
    }
    pub fn manufacturer_code(self) -> u16 {
        ((self.0 >> 21) & 0x7FF) as u16
    }
    pub fn ecu_instance(self) -> u8 {
        ((self.0 >> 32) & 0x7) as u8
    }
    pub fn function_instance(self) -> u8 {
        ((self.0 >> 35) & 0x1F) as u8
    }
    pub fn function(self) -> u8 {
        ((self.0 >> 40) & 0xFF) as u8
    }

    /// The NAME of these fields (the vehicle system, industry group and arbitrary-address bit zero).
    pub fn new(identity_number: u32, manufacturer_code: u16, function: u8) -> Name {
        Name(
            u64::from(identity_number & 0x1F_FFFF)
                | (u64::from(manufacturer_code & 0x7FF) << 21)
                | (u64::from(function) << 40),
        )
    }

    /// As ratectl's records carry a unit's identity: the identity number as its serial number, the
    /// manufacturer code and function as its product, the whole NAME as its model.
    pub fn identity(self) -> crate::imu::ImuIdentity {
        crate::imu::ImuIdentity {
            model: Some(format!("J1939 NAME {:#018x}", self.0)),
            serial: Some(self.identity_number().to_string()),
            product_id: Some(format!(
                "manufacturer {}, function {} instance {}, ECU {}",
                self.manufacturer_code(),
                self.function(),
                self.function_instance(),
                self.ecu_instance()
            )),
            firmware: None,
        }
    }
}

/// A PDU1 frame (priority 6) of `pgn` from `sa` to `da`.
fn frame_to(pgn: u32, sa: u8, da: u8, data: &[u8]) -> Result<Frame> {
    let id = J1939Id {
        priority: 6,
        pgn,
        sa,
        da: Some(da),
    }
    .to_raw()?;
    Frame::new(CanId::extended(id)?, data)
}

/// Address Claimed of `name` from `sa` (to the global address, as J1939-81 sends it).
pub fn encode_address_claimed(name: Name, sa: u8) -> Result<Frame> {
    frame_to(PGN_ADDRESS_CLAIMED, sa, GLOBAL_ADDRESS, &name.0.to_le_bytes())
}

/// A Request for `pgn` to `da`, from `sa`.
pub fn encode_request(pgn: u32, da: u8, sa: u8) -> Result<Frame> {
    frame_to(PGN_REQUEST, sa, da, &pgn.to_le_bytes()[..3])
}

/// The PGN a Request frame asks for, if `f` is one addressed to `to` (or to everyone).
pub fn requested_pgn(f: &Frame, to: u8) -> Option<u32> {
    let id = J1939Id::from_can(f.id())?;
    let d = f.data();
    (id.pgn == PGN_REQUEST && matches!(id.da, Some(da) if da == to || da == GLOBAL_ADDRESS) && d.len() >= 3)
        .then(|| u32::from_le_bytes([d[0], d[1], d[2], 0]))
}

/// PGN of Angular Rate Information.
pub const PGN_ARI: u32 = 0xF02A;
/// PGN of Acceleration Sensor.
pub const PGN_ACCS: u32 = 0xF02D;
/// ARI resolution, deg/s per bit.
pub const ARI_LSB_DPS: f64 = 1.0 / 128.0;
/// ARI offset, deg/s.
pub const ARI_OFFSET_DPS: f64 = -250.0;
/// ACCS resolution, m/s² per bit.
pub const ACCS_LSB_MPS2: f64 = 0.01;
/// ACCS offset, m/s².
pub const ACCS_OFFSET_MPS2: f64 = -320.0;
/// Measurement latency resolution, ms per bit.
pub const LATENCY_LSB_MS: f64 = 0.5;
/// Standard gravity, for m/s² → g.
pub use crate::imu::STANDARD_GRAVITY_MPS2;
/// The default priority of ARI and ACCS (as the example frames in the TARS manual carry).
pub const DEFAULT_PRIORITY: u8 = 3;

/// PGN of ratectl's magnetic field message (proprietary B).
pub const PGN_MAG: u32 = 0xFF4D;
/// MAG resolution, µT per bit.
pub const MAG_LSB_UT: f64 = 0.01;
/// MAG offset, µT.
pub const MAG_OFFSET_UT: f64 = -320.0;

/// ratectl gyro axis x, y, z ← index into ARI's (pitch, roll, yaw): x = roll, y = pitch, z = yaw.
pub const GYRO_FROM_ARI: [usize; 3] = [1, 0, 2];
/// ratectl accelerometer axis x, y, z ← index into ACCS's (lateral, longitudinal, vertical):
/// x = longitudinal, y = lateral, z = vertical.
pub const ACCEL_FROM_ACCS: [usize; 3] = [1, 0, 2];
/// ratectl magnetometer axis x, y, z ← index into MAG's (lateral, longitudinal, vertical), as ACCS.
pub const MAG_FROM_MAG: [usize; 3] = ACCEL_FROM_ACCS;

/// The fields of a 29-bit J1939 identifier.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct J1939Id {
    /// 0 (highest) ..= 7.
    pub priority: u8,
    /// Parameter group number, 18 bits (EDP, DP, PF and, for PDU2, PS).
    pub pgn: u32,
    /// Source address.
    pub sa: u8,
    /// Destination address: `Some` for PDU1 (PF < 240), `None` for PDU2 broadcasts.
    pub da: Option<u8>,
}

impl J1939Id {
    /// Splits a 29-bit identifier into its fields.
    pub fn from_raw(id: u32) -> Self {
        let priority = ((id >> 26) & 0x7) as u8;
        let edp_dp = (id >> 24) & 0x3;
        let pf = (id >> 16) & 0xFF;
        let ps = ((id >> 8) & 0xFF) as u8;
        let sa = (id & 0xFF) as u8;
        if pf < 240 {
            J1939Id {
                priority,
                pgn: (edp_dp << 16) | (pf << 8),
                sa,
                da: Some(ps),
            }
        } else {
            J1939Id {
                priority,
                pgn: (edp_dp << 16) | (pf << 8) | u32::from(ps),
                sa,
                da: None,
            }
        }
    }

    /// The identifier of a frame, if it is an extended one.
    pub fn from_can(id: CanId) -> Option<Self> {
        match id {
            CanId::Extended(raw) => Some(Self::from_raw(raw)),
            CanId::Standard(_) => None,
        }
    }

    /// The 29-bit identifier. Fails for a priority above 7, a PGN wider than 18 bits, a PDU1 PGN with a
    /// non-zero low byte or without a destination, or a PDU2 PGN with one.
    pub fn to_raw(&self) -> Result<u32> {
        let bad = |why: &str| Err(Error::InvalidArgument(format!("J1939 identifier {self:?}: {why}")));
        if self.priority > 7 {
            return bad("priority is 0..=7");
        }
        if self.pgn > 0x3FFFF {
            return bad("a PGN has 18 bits");
        }
        let pf = (self.pgn >> 8) & 0xFF;
        let ps = match (pf < 240, self.da) {
            (true, Some(da)) if self.pgn & 0xFF == 0 => u32::from(da),
            (true, Some(_)) => return bad("a PDU1 PGN (PF < 240) has a zero low byte"),
            (true, None) => return bad("a PDU1 PGN (PF < 240) needs a destination address"),
            (false, None) => self.pgn & 0xFF,
            (false, Some(_)) => return bad("a PDU2 PGN (PF >= 240) is broadcast, without a destination"),
        };
        Ok((u32::from(self.priority) << 26) | ((self.pgn >> 16) << 24) | (pf << 16) | (ps << 8) | u32::from(self.sa))
    }
}

/// One 16-bit (or 8-bit) J1939 parameter: a number or one of the indicators J1939-71 reserves.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Param {
    Value(f64),
    /// 0xFExx (8-bit: 0xFE): the sender reports an error for this parameter.
    Error,
    /// 0xFFxx (8-bit: 0xFF): the sender does not have this parameter.
    NotAvailable,
    /// 0xFB00..=0xFDFF (8-bit: 0xFB..=0xFD): reserved, no number.
    Reserved,
}

impl Param {
    fn from_u16(raw: u16, lsb: f64, offset: f64) -> Self {
        match raw >> 8 {
            0xFF => Param::NotAvailable,
            0xFE => Param::Error,
            0xFB..=0xFD => Param::Reserved,
            _ => Param::Value(f64::from(raw) * lsb + offset),
        }
    }

    fn from_u8(raw: u8, lsb: f64) -> Self {
        match raw {
            0xFF => Param::NotAvailable,
            0xFE => Param::Error,
            0xFB..=0xFD => Param::Reserved,
            _ => Param::Value(f64::from(raw) * lsb),
        }
    }

    pub fn value(self) -> Option<f64> {
        match self {
            Param::Value(v) => Some(v),
            _ => None,
        }
    }
}

/// Physical value → raw u16 (round to nearest), saturating at the largest valid value 0xFAFF; an
/// indicator is sent as such.
fn raw_u16(p: Param, lsb: f64, offset: f64) -> u16 {
    match p {
        Param::Value(v) => ((v - offset) / lsb).round().clamp(0.0, f64::from(0xFAFFu16)) as u16,
        Param::Error => 0xFE00,
        Param::NotAvailable => 0xFFFF,
        Param::Reserved => 0xFB00,
    }
}

fn raw_u8(p: Param, lsb: f64) -> u8 {
    match p {
        Param::Value(v) => (v / lsb).round().clamp(0.0, 250.0) as u8,
        Param::Error => 0xFE,
        Param::NotAvailable => 0xFF,
        Param::Reserved => 0xFB,
    }
}

/// Angular Rate Information, decoded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ari {
    /// Pitch, roll, yaw rate in deg/s, in the order of the frame.
    pub rates_dps: [Param; 3],
    /// Figures of merit of pitch, roll, yaw (0 = fully functional).
    pub fom: [u8; 3],
    /// Measurement latency in ms.
    pub latency_ms: Param,
}

/// Acceleration Sensor, decoded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Accs {
    /// Lateral, longitudinal, vertical acceleration in m/s², in the order of the frame.
    pub accel_mps2: [Param; 3],
    /// Figures of merit of lateral, longitudinal, vertical (0 = fully functional).
    pub fom: [u8; 3],
    /// Support for a variable transmission repetition rate (2 bits, as sent).
    pub variable_rate: u8,
}

/// ratectl's magnetic field message, decoded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mag {
    /// Lateral, longitudinal, vertical field in µT, in the order of the frame.
    pub field_ut: [Param; 3],
    /// Figures of merit of lateral, longitudinal, vertical (0 = fully functional).
    pub fom: [u8; 3],
}

/// Why an ARI, ACCS or MAG payload was not decoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum PayloadError {
    #[error("{pgn} carries {expected} bytes, got {got}")]
    Length {
        pgn: &'static str,
        expected: &'static str,
        got: usize,
    },
}

fn u16_at(d: &[u8], i: usize) -> u16 {
    u16::from_le_bytes([d[i], d[i + 1]])
}

fn foms(b: u8) -> [u8; 3] {
    [b & 3, (b >> 2) & 3, (b >> 4) & 3]
}

impl Ari {
    /// Decodes an ARI payload (exactly 8 bytes).
    pub fn decode(d: &[u8]) -> std::result::Result<Self, PayloadError> {
        if d.len() != 8 {
            return Err(PayloadError::Length {
                pgn: "ARI",
                expected: "8",
                got: d.len(),
            });
        }
        Ok(Ari {
            rates_dps: [0, 2, 4].map(|i| Param::from_u16(u16_at(d, i), ARI_LSB_DPS, ARI_OFFSET_DPS)),
            fom: foms(d[6]),
            latency_ms: Param::from_u8(d[7], LATENCY_LSB_MS),
        })
    }

    pub fn encode(&self) -> [u8; 8] {
        let mut d = [0u8; 8];
        for (i, p) in self.rates_dps.iter().enumerate() {
            d[2 * i..2 * i + 2].copy_from_slice(&raw_u16(*p, ARI_LSB_DPS, ARI_OFFSET_DPS).to_le_bytes());
        }
        // The reserved bits 7-8 are sent as ones, as J1939 asks of unused bits.
        d[6] = 0xC0 | (self.fom[0] & 3) | ((self.fom[1] & 3) << 2) | ((self.fom[2] & 3) << 4);
        d[7] = raw_u8(self.latency_ms, LATENCY_LSB_MS);
        d
    }
}

impl Accs {
    /// Decodes an ACCS payload (7 or 8 bytes; the eighth is unused).
    pub fn decode(d: &[u8]) -> std::result::Result<Self, PayloadError> {
        if !(7..=8).contains(&d.len()) {
            return Err(PayloadError::Length {
                pgn: "ACCS",
                expected: "7 or 8",
                got: d.len(),
            });
        }
        Ok(Accs {
            accel_mps2: [0, 2, 4].map(|i| Param::from_u16(u16_at(d, i), ACCS_LSB_MPS2, ACCS_OFFSET_MPS2)),
            fom: foms(d[6]),
            variable_rate: d[6] >> 6,
        })
    }

    pub fn encode(&self) -> [u8; 8] {
        let mut d = [0xFFu8; 8];
        for (i, p) in self.accel_mps2.iter().enumerate() {
            d[2 * i..2 * i + 2].copy_from_slice(&raw_u16(*p, ACCS_LSB_MPS2, ACCS_OFFSET_MPS2).to_le_bytes());
        }
        d[6] =
            ((self.variable_rate & 3) << 6) | (self.fom[0] & 3) | ((self.fom[1] & 3) << 2) | ((self.fom[2] & 3) << 4);
        d
    }
}

impl Mag {
    /// Decodes a MAG payload (exactly 8 bytes).
    pub fn decode(d: &[u8]) -> std::result::Result<Self, PayloadError> {
        if d.len() != 8 {
            return Err(PayloadError::Length {
                pgn: "MAG",
                expected: "8",
                got: d.len(),
            });
        }
        Ok(Mag {
            field_ut: [0, 2, 4].map(|i| Param::from_u16(u16_at(d, i), MAG_LSB_UT, MAG_OFFSET_UT)),
            fom: foms(d[6]),
        })
    }

    pub fn encode(&self) -> [u8; 8] {
        let mut d = [0xFFu8; 8];
        for (i, p) in self.field_ut.iter().enumerate() {
            d[2 * i..2 * i + 2].copy_from_slice(&raw_u16(*p, MAG_LSB_UT, MAG_OFFSET_UT).to_le_bytes());
        }
        d[6] = 0xC0 | (self.fom[0] & 3) | ((self.fom[1] & 3) << 2) | ((self.fom[2] & 3) << 4);
        d
    }
}

fn frame(pgn: u32, priority: u8, sa: u8, data: &[u8; 8]) -> Result<Frame> {
    let id = J1939Id {
        priority,
        pgn,
        sa,
        da: None,
    }
    .to_raw()?;
    Frame::new(CanId::extended(id)?, data)
}

/// The ARI frame for a sample's gyro (ratectl axes, deg/s), figures of merit 0, latency 0. Fails only
/// for a priority above 7.
pub fn encode_ari(gyro_dps: [f64; 3], priority: u8, sa: u8) -> Result<Frame> {
    let mut rates = [Param::Value(0.0); 3];
    for (axis, &i) in GYRO_FROM_ARI.iter().enumerate() {
        rates[i] = Param::Value(gyro_dps[axis]);
    }
    let ari = Ari {
        rates_dps: rates,
        fom: [0; 3],
        latency_ms: Param::Value(0.0),
    };
    frame(PGN_ARI, priority, sa, &ari.encode())
}

/// The ACCS frame for a sample's accelerometer (ratectl axes, g at standard gravity). Fails only for a
/// priority above 7.
pub fn encode_accs(accel_g: [f64; 3], priority: u8, sa: u8) -> Result<Frame> {
    let mut acc = [Param::Value(0.0); 3];
    for (axis, &i) in ACCEL_FROM_ACCS.iter().enumerate() {
        acc[i] = Param::Value(accel_g[axis] * STANDARD_GRAVITY_MPS2);
    }
    let accs = Accs {
        accel_mps2: acc,
        fom: [0; 3],
        variable_rate: 0,
    };
    frame(PGN_ACCS, priority, sa, &accs.encode())
}

/// The MAG frame for a sample's magnetometer (ratectl axes, µT), figures of merit 0. Fails only for a
/// priority above 7.
pub fn encode_mag(mag_ut: [f64; 3], priority: u8, sa: u8) -> Result<Frame> {
    let mut field = [Param::Value(0.0); 3];
    for (axis, &i) in MAG_FROM_MAG.iter().enumerate() {
        field[i] = Param::Value(mag_ut[axis]);
    }
    let mag = Mag {
        field_ut: field,
        fom: [0; 3],
    };
    frame(PGN_MAG, priority, sa, &mag.encode())
}

/// A source address as a URI gives it (`sa=0x80` or `sa=128`): 0..=253, since 254 is the null address
/// and 255 the global one, which no IMU sends from.
pub fn parse_address(text: &str) -> std::result::Result<u8, String> {
    let t = text.trim();
    let v = match t.strip_prefix("0x").or_else(|| t.strip_prefix("0X")) {
        Some(hex) => u32::from_str_radix(hex, 16),
        None => t.parse::<u32>(),
    }
    .map_err(|_| format!("source address `{t}` is not a number (e.g. 0x80 or 128)"))?;
    match u8::try_from(v) {
        Ok(a) if a <= 253 => Ok(a),
        _ => Err(format!(
            "source address `{t}`: 0..=253 (0xFE is the null address, 0xFF the global one)"
        )),
    }
}

/// Pairs the ARI and ACCS frames of one source address into samples.
///
/// J1939 has no sample counter, so pairing is by arrival: an ARI and an ACCS, in either order, make one
/// sample. A second frame of the same kind before its partner means the partner was lost: the older
/// frame is dropped and counted in `incomplete_samples`. The counter is synthesized: it advances by one
/// for every sample period seen, complete or not, so that a dropped sample (one half lost, or a value
/// that is "error"/"not available") shows as a counter gap, as on the SPI bridge.
///
/// A 9-axis unit adds MAG, sent after the period's ARI and ACCS (in either order): MAG closes the period.
/// Once the decoder has seen a MAG frame, a pair waits for its MAG, which completes the sample; a MAG
/// with half a pair pending means the other half was lost (`incomplete_samples`), which also realigns
/// pairing that lost track of the periods; a MAG with nothing pending is dropped. A MAG lost (the next
/// period's ARI or ACCS arrives while the pair waits) leaves the sample without magnetometer (`mag_ut`
/// `None`) rather than dropping it, and so does a MAG value that is "error" or "not available". The
/// decoder learns that the unit is 9-axis from its first MAG, so the stream's first sample has none.
///
/// `diag` carries the figures of merit in ratectl axis order: bits 0-1, 2-3, 4-5 gyro x, y, z; bits 8-9,
/// 10-11, 12-13 accelerometer x, y, z; bits 14-15 the worst of the magnetometer's three (0 = fully
/// functional). `temp_c` is 0: J1939 IMUs send none here.
#[derive(Debug)]
pub struct J1939Decoder {
    sa: u8,
    ari: Option<Ari>,
    accs: Option<Accs>,
    /// A MAG frame has been seen: the unit is 9-axis, samples wait for their MAG.
    mag_seen: bool,
    /// Sample periods seen, complete or not.
    periods: u64,
    /// `periods` at the last emitted sample.
    last_emitted: Option<u64>,
    stats: BridgeStats,
    /// The unit's NAME, once it has claimed its address.
    name: Option<Name>,
}

impl J1939Decoder {
    pub fn new(sa: u8) -> Self {
        J1939Decoder {
            sa,
            ari: None,
            accs: None,
            mag_seen: false,
            periods: 0,
            last_emitted: None,
            stats: BridgeStats::default(),
            name: None,
        }
    }

    /// The NAME the unit claimed its address with, if it has been seen.
    pub fn name(&self) -> Option<Name> {
        self.name
    }

    /// Takes one frame; appends a sample to `out` when it completes a pair.
    pub fn push_frame(&mut self, f: &Frame, out: &mut Vec<ImuSample>) {
        let Some(id) = J1939Id::from_can(f.id()) else {
            self.stats.unknown_frames += 1;
            return;
        };
        if id.sa == self.sa && id.pgn == PGN_ADDRESS_CLAIMED && f.data().len() == 8 && !f.is_fd() {
            let mut b = [0u8; 8];
            b.copy_from_slice(f.data());
            self.name = Some(Name(u64::from_le_bytes(b)));
            return;
        }
        if id.sa != self.sa || ![PGN_ARI, PGN_ACCS, PGN_MAG].contains(&id.pgn) {
            self.stats.unknown_frames += 1;
            return;
        }
        if f.is_fd() {
            // J1939-71 parameter groups travel in classical frames; an FD frame with this id is not ours.
            self.stats.bad_frames += 1;
            return;
        }
        if id.pgn == PGN_MAG {
            match Mag::decode(f.data()) {
                Ok(mag) => {
                    self.stats.frames += 1;
                    if mag.fom != [0; 3] {
                        self.stats.fom_flagged += 1;
                    }
                    self.mag_seen = true;
                    // MAG closes its period: it completes the pending pair, or the pair is a period lost.
                    if self.ari.is_some() && self.accs.is_some() {
                        self.emit(Some(&mag), out);
                    } else if self.ari.is_some() || self.accs.is_some() {
                        self.lose_period();
                    }
                    return;
                }
                Err(e) => {
                    tracing::trace!(error = %e, "J1939 frame rejected");
                    self.stats.bad_frames += 1;
                    return;
                }
            }
        } else if id.pgn == PGN_ARI {
            match Ari::decode(f.data()) {
                Ok(ari) => {
                    self.stats.frames += 1;
                    if ari.fom != [0; 3] {
                        self.stats.fom_flagged += 1;
                    }
                    if self.ari.is_some() {
                        self.new_period(out);
                    }
                    self.ari = Some(ari);
                }
                Err(e) => {
                    tracing::trace!(error = %e, "J1939 frame rejected");
                    self.stats.bad_frames += 1;
                    return;
                }
            }
        } else {
            match Accs::decode(f.data()) {
                Ok(accs) => {
                    self.stats.frames += 1;
                    if accs.fom != [0; 3] {
                        self.stats.fom_flagged += 1;
                    }
                    if self.accs.is_some() {
                        self.new_period(out);
                    }
                    self.accs = Some(accs);
                }
                Err(e) => {
                    tracing::trace!(error = %e, "J1939 frame rejected");
                    self.stats.bad_frames += 1;
                    return;
                }
            }
        }
        // A 9-axis unit's pair waits for its MAG.
        if self.ari.is_some() && self.accs.is_some() && !self.mag_seen {
            self.emit(None, out);
        }
    }

    /// A frame of a kind already pending starts the next period: the pending frames are a period whose
    /// other frames never came. With ARI and ACCS it is still a sample, without magnetometer; without
    /// them, a sample period lost.
    fn new_period(&mut self, out: &mut Vec<ImuSample>) {
        if self.ari.is_some() && self.accs.is_some() {
            self.emit(None, out);
        } else {
            self.lose_period();
        }
    }

    /// Drops the pending frames: one sample period without a sample.
    fn lose_period(&mut self) {
        self.ari = None;
        self.accs = None;
        self.stats.incomplete_samples += 1;
        self.periods += 1;
    }

    /// Emits the pending pair, with `mag` if it came, as one sample period.
    fn emit(&mut self, mag: Option<&Mag>, out: &mut Vec<ImuSample>) {
        let (Some(ari), Some(accs)) = (self.ari.take(), self.accs.take()) else {
            return;
        };
        self.periods += 1;
        if let Some(s) = self.sample(&ari, &accs, mag) {
            out.push(s);
        }
    }

    fn sample(&mut self, ari: &Ari, accs: &Accs, mag: Option<&Mag>) -> Option<ImuSample> {
        let mut gyro_dps = [0.0; 3];
        let mut accel_g = [0.0; 3];
        for axis in 0..3 {
            let (Some(w), Some(a)) = (
                ari.rates_dps[GYRO_FROM_ARI[axis]].value(),
                accs.accel_mps2[ACCEL_FROM_ACCS[axis]].value(),
            ) else {
                self.stats.not_available += 1;
                return None;
            };
            gyro_dps[axis] = w;
            accel_g[axis] = a / STANDARD_GRAVITY_MPS2;
        }
        let counter = self.periods - 1;
        if let Some(last) = self.last_emitted {
            let delta = counter - last;
            if delta != 1 {
                self.stats.gaps += 1;
                self.stats.samples_missing += delta - 1;
            }
        }
        self.last_emitted = Some(counter);
        let mut diag = 0u16;
        for axis in 0..3 {
            diag |= u16::from(ari.fom[GYRO_FROM_ARI[axis]]) << (2 * axis);
            diag |= u16::from(accs.fom[ACCEL_FROM_ACCS[axis]]) << (8 + 2 * axis);
        }
        let mut mag_ut = None;
        if let Some(m) = mag {
            diag |= u16::from(m.fom.iter().copied().max().unwrap_or(0)) << 14;
            let v = MAG_FROM_MAG.map(|i| m.field_ut[i].value());
            mag_ut = match v {
                [Some(x), Some(y), Some(z)] => Some([x, y, z]),
                _ => None,
            };
        }
        Some(ImuSample {
            counter,
            gyro_dps,
            accel_g,
            temp_c: 0.0,
            diag,
            mag_ut,
        })
    }

    pub fn stats(&self) -> BridgeStats {
        self.stats
    }
}

impl FrameDecoder for J1939Decoder {
    fn push(&mut self, ev: &Event, out: &mut Vec<ImuSample>) {
        if let Event::Frame(f) = ev {
            self.push_frame(f, out);
        }
    }

    fn stats(&self) -> BridgeStats {
        self.stats
    }

    fn identity(&self) -> Option<crate::imu::ImuIdentity> {
        self.name.map(Name::identity)
    }

    /// Every extended frame from the IMU's source address: the PGNs it should not send are still counted.
    fn filters(&self) -> Vec<crate::can::Filter> {
        vec![crate::can::Filter {
            id: CanId::Extended(u32::from(self.sa)),
            mask: 0xFF,
        }]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ext(id: u32, data: &[u8]) -> Frame {
        Frame::new(CanId::extended(id).unwrap(), data).unwrap()
    }

    #[test]
    fn name_fields_address_claimed_and_the_request_for_it() {
        let n = Name::new(0x1_2345, 0x7AB, 0x3C);
        assert_eq!(
            (n.identity_number(), n.manufacturer_code(), n.function()),
            (0x1_2345, 0x7AB, 0x3C)
        );
        let f = encode_address_claimed(n, 0x80).unwrap();
        // PGN 0xEE00 to the global address, priority 6: 18EEFF80, the NAME little-endian.
        assert_eq!(f.id().raw(), 0x18EE_FF80);
        assert_eq!(f.data(), n.0.to_le_bytes());
        let r = encode_request(PGN_ADDRESS_CLAIMED, 0x80, NULL_ADDRESS).unwrap();
        assert_eq!((r.id().raw(), r.data()), (0x18EA_80FE, &[0x00, 0xEE, 0x00][..]));
        assert_eq!(requested_pgn(&r, 0x80), Some(PGN_ADDRESS_CLAIMED));
        assert_eq!(requested_pgn(&r, 0x81), None);
        let global = encode_request(PGN_ADDRESS_CLAIMED, GLOBAL_ADDRESS, NULL_ADDRESS).unwrap();
        assert_eq!(requested_pgn(&global, 0x81), Some(PGN_ADDRESS_CLAIMED));
        let mut d = J1939Decoder::new(0x80);
        d.push_frame(&f, &mut Vec::new());
        assert_eq!(d.name(), Some(n));
        assert_eq!(d.stats().unknown_frames, 0);
    }

    #[test]
    fn identifier_fields_pdu1_and_pdu2() {
        // 0x18F02A80: priority 6 (0x18 >> 2), EDP 0, DP 0, PF 0xF0, PS 0x2A, SA 0x80.
        let id = J1939Id::from_raw(0x18F0_2A80);
        assert_eq!(
            id,
            J1939Id {
                priority: 6,
                pgn: 61482,
                sa: 0x80,
                da: None
            }
        );
        assert_eq!(id.to_raw().unwrap(), 0x18F0_2A80);
        // PDU1: 0x0CEA0017 is a Request (PGN 59904 = 0xEA00) from 0x17 to 0x00; DP set: 0x0DEA0017 is 0x1EA00.
        let id = J1939Id::from_raw(0x0CEA_0017);
        assert_eq!((id.priority, id.pgn, id.da, id.sa), (3, 0xEA00, Some(0x00), 0x17));
        assert_eq!(id.to_raw().unwrap(), 0x0CEA_0017);
        assert_eq!(J1939Id::from_raw(0x0DEA_FF17).pgn, 0x1EA00);
        // EDP (bit 25) is part of the PGN too.
        assert_eq!(J1939Id::from_raw(0x02F0_2A00).pgn, 0x2F02A);
        // Inconsistent fields are refused, not silently mangled.
        let bad = |priority, pgn, da| {
            J1939Id {
                priority,
                pgn,
                sa: 0,
                da,
            }
            .to_raw()
            .is_err()
        };
        assert!(bad(8, PGN_ARI, None));
        assert!(bad(3, 0x4_0000, None));
        assert!(bad(3, 0xEA01, Some(0)));
        assert!(bad(3, 0xEA00, None));
        assert!(bad(3, PGN_ARI, Some(5)));
    }

    #[test]
    fn source_addresses_parse_in_hex_and_decimal() {
        assert_eq!(parse_address("0x80"), Ok(0x80));
        assert_eq!(parse_address("128"), Ok(128));
        assert_eq!(parse_address(" 0XE2 "), Ok(0xE2));
        assert!(parse_address("0xFE").unwrap_err().contains("null address"));
        assert!(parse_address("300").is_err());
        assert!(parse_address("eighty").unwrap_err().contains("not a number"));
    }

    #[test]
    fn thirty_thousand_pairs_decode_to_as_many_samples() {
        let mut frames = Vec::new();
        for i in 0..30_000 {
            frames.push(encode_ari([f64::from(i % 100), 0.0, 0.0], 3, 0x80).unwrap());
            frames.push(encode_accs([0.0, 0.0, 1.0], 3, 0x80).unwrap());
        }
        let mut d = J1939Decoder::new(0x80);
        let mut out = Vec::with_capacity(30_000);
        for f in &frames {
            d.push_frame(f, &mut out);
        }
        assert_eq!(out.len(), 30_000);
        assert!(out.iter().enumerate().all(|(i, s)| s.counter == i as u64));
    }

    #[test]
    fn tars_manual_example_frames_by_hand() {
        // The TARS manual's frames: 0x7D00 = 32000 → 32000/128 − 250 = 0 deg/s; latency 5 × 0.5 ms.
        let f = ext(0x0CF0_2AE2, &[0x00, 0x7D, 0x00, 0x7D, 0x00, 0x7D, 0x00, 0x05]);
        let id = J1939Id::from_can(f.id()).unwrap();
        assert_eq!((id.priority, id.pgn, id.sa), (3, PGN_ARI, 0xE2));
        let ari = Ari::decode(f.data()).unwrap();
        assert_eq!(ari.rates_dps, [Param::Value(0.0); 3]);
        assert_eq!(ari.fom, [0; 3]);
        assert_eq!(ari.latency_ms, Param::Value(2.5));
        // Vertical 0x80D5 = 32981 → 32981 × 0.01 − 320 = 9.81 m/s².
        let f = ext(0x0CF0_2DE2, &[0x00, 0x7D, 0x00, 0x7D, 0xD5, 0x80, 0x00, 0x05]);
        let accs = Accs::decode(f.data()).unwrap();
        let v: Vec<f64> = accs.accel_mps2.iter().map(|p| p.value().unwrap()).collect();
        assert!(
            v[0].abs() < 1e-12 && v[1].abs() < 1e-12 && (v[2] - 9.81).abs() < 1e-9,
            "{v:?}"
        );
        // Paired: x = longitudinal, y = lateral, z = vertical; +1 g up at rest.
        let mut d = J1939Decoder::new(0xE2);
        let mut out = Vec::new();
        d.push_frame(
            &ext(0x0CF0_2AE2, &[0x00, 0x7D, 0x00, 0x7D, 0x00, 0x7D, 0x00, 0x05]),
            &mut out,
        );
        d.push_frame(&f, &mut out);
        assert_eq!(out.len(), 1);
        assert!((out[0].accel_g[2] - 9.81 / 9.80665).abs() < 1e-12);
        assert_eq!(out[0].gyro_dps, [0.0; 3]);
    }

    #[test]
    fn ari_and_accs_by_hand_from_the_resolutions() {
        // pitch 0x7D80 = 32128 → 32128/128 − 250 = +1 deg/s; roll 0x7C00 = 31744 → −2 deg/s;
        // yaw 0x8340 = 33600 → +12.5 deg/s. FOMs pitch 1, roll 2, yaw 0: 0b00_10_01 = 0x09 (+ reserved ones).
        let ari = ext(0x0CF0_2A80, &[0x80, 0x7D, 0x00, 0x7C, 0x40, 0x83, 0xC9, 0xFF]);
        // lateral 0x7D64 = 32100 → 1.00 m/s²; longitudinal 0x7C9C = 31900 → −1.00; vertical 0x80D5 → 9.81.
        // FOMs lateral 0, longitudinal 3, vertical 0: 0b00_11_00 = 0x0C.
        let accs = ext(0x0CF0_2D80, &[0x64, 0x7D, 0x9C, 0x7C, 0xD5, 0x80, 0x0C, 0xFF]);
        let mut d = J1939Decoder::new(0x80);
        let mut out = Vec::new();
        d.push_frame(&ari, &mut out);
        assert!(out.is_empty());
        d.push_frame(&accs, &mut out);
        let s = out[0];
        // x = roll, y = pitch, z = yaw.
        assert_eq!(s.gyro_dps, [-2.0, 1.0, 12.5]);
        let g = 9.80665;
        for (got, want) in s.accel_g.iter().zip([-1.0 / g, 1.0 / g, 9.81 / g]) {
            assert!((got - want).abs() < 1e-12, "{got} vs {want}");
        }
        // diag: gyro x (roll) FOM 2, y (pitch) 1, z 0; accel x (longitudinal) 3, y 0, z 0.
        assert_eq!(s.diag, 2 | (1 << 2) | (3 << 8));
        assert_eq!(s.counter, 0);
        let st = d.stats();
        assert_eq!((st.frames, st.fom_flagged, st.gaps), (2, 2, 0));
        // Unsaturated "latency": 0xFF means not available.
        assert_eq!(Ari::decode(ari.data()).unwrap().latency_ms, Param::NotAvailable);
    }

    #[test]
    fn encoders_round_trip_within_half_a_bit_and_carry_priority_and_sa() {
        let gyro = [10.3, -200.01, 0.004];
        let accel = [0.5, -1.25, 3.0];
        let a = encode_ari(gyro, 6, 0x42).unwrap();
        let b = encode_accs(accel, 2, 0x42).unwrap();
        assert_eq!(a.id(), CanId::Extended(0x18F0_2A42));
        assert_eq!(b.id(), CanId::Extended(0x08F0_2D42));
        let mut d = J1939Decoder::new(0x42);
        let mut out = Vec::new();
        for i in 0..3u32 {
            // Either order pairs.
            if i % 2 == 0 {
                d.push_frame(&a, &mut out);
                d.push_frame(&b, &mut out);
            } else {
                d.push_frame(&b, &mut out);
                d.push_frame(&a, &mut out);
            }
        }
        assert_eq!(out.iter().map(|s| s.counter).collect::<Vec<_>>(), [0, 1, 2]);
        for s in &out {
            for k in 0..3 {
                assert!((s.gyro_dps[k] - gyro[k]).abs() <= ARI_LSB_DPS / 2.0);
                assert!((s.accel_g[k] - accel[k]).abs() <= ACCS_LSB_MPS2 / 2.0 / 9.80665 + 1e-12);
            }
            assert_eq!(s.diag, 0);
        }
        // Out of range saturates at the largest valid value instead of producing an indicator.
        let f = encode_ari([1000.0, -1000.0, 0.0], 3, 1).unwrap();
        let ari = Ari::decode(f.data()).unwrap();
        assert_eq!(ari.rates_dps[1], Param::Value(f64::from(0xFAFFu16) / 128.0 - 250.0));
        assert_eq!(ari.rates_dps[0], Param::Value(-250.0));
        assert!(encode_ari([0.0; 3], 8, 1).is_err());
    }

    #[test]
    fn not_available_and_error_values_drop_the_sample_and_show_as_a_gap() {
        let mut d = J1939Decoder::new(0x80);
        let mut out = Vec::new();
        let good_b = encode_accs([0.0, 0.0, 1.0], 3, 0x80).unwrap();
        let good_a = encode_ari([1.0; 3], 3, 0x80).unwrap();
        d.push_frame(&good_a, &mut out);
        d.push_frame(&good_b, &mut out);
        // Yaw not available (0xFFxx), then lateral error (0xFExx).
        let mut na = good_a.data().to_vec();
        na[4..6].copy_from_slice(&[0x00, 0xFF]);
        d.push_frame(&ext(0x0CF0_2A80, &na), &mut out);
        d.push_frame(&good_b, &mut out);
        let mut err = good_b.data().to_vec();
        err[0..2].copy_from_slice(&[0x12, 0xFE]);
        d.push_frame(&good_a, &mut out);
        d.push_frame(&ext(0x0CF0_2D80, &err), &mut out);
        d.push_frame(&good_a, &mut out);
        d.push_frame(&good_b, &mut out);
        assert_eq!(out.iter().map(|s| s.counter).collect::<Vec<_>>(), [0, 3]);
        let st = d.stats();
        assert_eq!((st.not_available, st.gaps, st.samples_missing), (2, 1, 2));
        assert!(matches!(Ari::decode(&na).unwrap().rates_dps[2], Param::NotAvailable));
        assert!(matches!(Accs::decode(&err).unwrap().accel_mps2[0], Param::Error));
    }

    #[test]
    fn other_sources_pgns_dlcs_and_lost_halves_are_counted() {
        let mut d = J1939Decoder::new(0x80);
        let mut out = Vec::new();
        let a = encode_ari([0.0; 3], 3, 0x80).unwrap();
        let b = encode_accs([0.0; 3], 3, 0x80).unwrap();
        d.push_frame(&encode_ari([0.0; 3], 3, 0x81).unwrap(), &mut out); // other SA
        d.push_frame(&ext(0x18FE_F180, &[0; 8]), &mut out); // other PGN (CCVS)
        d.push_frame(&Frame::new(CanId::Standard(0x123), &[0; 8]).unwrap(), &mut out); // 11-bit
        d.push_frame(&ext(0x0CF0_2A80, &[0; 5]), &mut out); // short ARI
        d.push_frame(&ext(0x0CF0_2D80, &[0; 6]), &mut out); // short ACCS
        d.push_frame(&Frame::new_fd(a.id(), &[0; 12]).unwrap(), &mut out); // FD
        let st = d.stats();
        assert_eq!((st.unknown_frames, st.bad_frames, st.frames), (3, 3, 0));
        // ARI, ARI (first lost its ACCS), ACCS: one sample, one incomplete, counter shows the gap.
        d.push_frame(&a, &mut out);
        d.push_frame(&b, &mut out);
        d.push_frame(&a, &mut out);
        d.push_frame(&a, &mut out);
        d.push_frame(&b, &mut out);
        assert_eq!(out.iter().map(|s| s.counter).collect::<Vec<_>>(), [0, 2]);
        let st = d.stats();
        assert_eq!((st.incomplete_samples, st.gaps, st.samples_missing), (1, 1, 1));
        // 7-byte ACCS is accepted.
        d.push_frame(&a, &mut out);
        d.push_frame(&ext(0x0CF0_2D80, &b.data()[..7]), &mut out);
        assert_eq!(out.len(), 3);
    }

    #[test]
    fn mag_by_hand_from_the_resolution() {
        // lateral 0x7EF4 = 32500 → 32500 × 0.01 − 320 = 5.00 µT; longitudinal 0x8561 = 34145 → 21.45 µT;
        // vertical 0x6C20 = 27680 → −43.20 µT. FOMs lateral 0, longitudinal 1, vertical 0: 0x04, reserved ones.
        let data = [0xF4, 0x7E, 0x61, 0x85, 0x20, 0x6C, 0xC4, 0xFF];
        let mag = ext(0x0CFF_4D80, &data);
        let id = J1939Id::from_can(mag.id()).unwrap();
        assert_eq!((id.pgn, id.da, id.sa), (65357, None, 0x80));
        let m = Mag::decode(&data).unwrap();
        assert_eq!(m.fom, [0, 1, 0]);
        let a = encode_ari([0.0; 3], 3, 0x80).unwrap();
        let b = encode_accs([0.0, 0.0, 1.0], 3, 0x80).unwrap();
        let mut d = J1939Decoder::new(0x80);
        let mut out = Vec::new();
        for f in [&a, &b, &mag, &a, &b] {
            d.push_frame(f, &mut out);
        }
        // The first pair went out before the decoder knew of a magnetometer; the second waits for its MAG.
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].mag_ut, None);
        d.push_frame(&mag, &mut out);
        assert_eq!(out.len(), 2);
        let got = out[1].mag_ut.unwrap();
        // x = longitudinal, y = lateral, z = vertical.
        for (g, w) in got.iter().zip([21.45, 5.0, -43.2]) {
            assert!((g - w).abs() < 1e-9, "{got:?}");
        }
        // The worst magnetometer FOM in diag bits 14-15.
        assert_eq!(out[1].diag, 1 << 14);
        assert_eq!(out.iter().map(|s| s.counter).collect::<Vec<_>>(), [0, 1]);
        let st = d.stats();
        assert_eq!(
            (st.frames, st.fom_flagged, st.incomplete_samples, st.gaps),
            (6, 2, 0, 0)
        );
        // The encoder writes the same bytes from the physical values.
        assert_eq!(encode_mag([21.45, 5.0, -43.2], 3, 0x80).unwrap().data()[..6], data[..6]);
        assert_eq!(
            encode_mag([0.0; 3], 6, 0x42).unwrap().id(),
            CanId::Extended(0x18FF_4D42)
        );
        assert!(Mag::decode(&data[..7]).is_err());
    }

    #[test]
    fn nine_axis_periods_with_lost_frames_stay_aligned() {
        // Period i: gyro x = i deg/s, mag x = i/10 µT, so a sample made of two periods' frames shows.
        let period = |i: u32| {
            let v = f64::from(i);
            [
                encode_ari([v, 0.0, 0.0], 3, 0x80).unwrap(),
                encode_accs([0.0, 0.0, 1.0], 3, 0x80).unwrap(),
                encode_mag([v / 10.0, 20.0, -40.0], 3, 0x80).unwrap(),
            ]
        };
        let mut frames = Vec::new();
        for i in 0..200u32 {
            for (k, f) in period(i).into_iter().enumerate() {
                // Period 50 loses its MAG, 80 its ACCS, 120 its ARI.
                if (i, k) == (50, 2) || (i, k) == (80, 1) || (i, k) == (120, 0) {
                    continue;
                }
                frames.push(f);
            }
        }
        let mut d = J1939Decoder::new(0x80);
        let mut out = Vec::new();
        for f in &frames {
            d.push_frame(f, &mut out);
        }
        let counters: Vec<u64> = out.iter().map(|s| s.counter).collect();
        let want: Vec<u64> = (0..200).filter(|&i| i != 80 && i != 120).collect();
        assert_eq!(counters, want);
        for s in &out {
            let i = s.counter as f64;
            assert!((s.gyro_dps[0] - i).abs() <= ARI_LSB_DPS / 2.0, "{s:?}");
            match s.counter {
                0 | 50 => assert_eq!(s.mag_ut, None, "{s:?}"),
                _ => {
                    let m = s.mag_ut.unwrap();
                    assert!((m[0] - i / 10.0).abs() <= MAG_LSB_UT / 2.0 + 1e-9, "{s:?}");
                    assert!((m[1] - 20.0).abs() < 1e-9 && (m[2] + 40.0).abs() < 1e-9, "{s:?}");
                }
            }
        }
        let st = d.stats();
        assert_eq!((st.incomplete_samples, st.gaps, st.samples_missing), (2, 2, 2));
    }

    #[test]
    fn not_available_mag_keeps_the_sample_without_it() {
        let mut d = J1939Decoder::new(0x80);
        let mut out = Vec::new();
        let a = encode_ari([1.0; 3], 3, 0x80).unwrap();
        let b = encode_accs([0.0, 0.0, 1.0], 3, 0x80).unwrap();
        let good = encode_mag([1.0, 2.0, 3.0], 3, 0x80).unwrap();
        let mut na = good.data().to_vec();
        na[2..4].copy_from_slice(&[0xFF, 0xFF]);
        for f in [&a, &b, &good, &a, &b, &ext(0x0CFF_4D80, &na), &a, &b, &good] {
            d.push_frame(f, &mut out);
        }
        assert_eq!(out.iter().map(|s| s.counter).collect::<Vec<_>>(), [0, 1, 2]);
        assert_eq!(out[1].mag_ut, None);
        assert!(out[2].mag_ut.is_some());
        assert_eq!(d.stats().not_available, 0, "the motion values were all there");
        // A MAG of the wrong length is a bad frame; the pair keeps waiting.
        d.push_frame(&a, &mut out);
        d.push_frame(&b, &mut out);
        d.push_frame(&ext(0x0CFF_4D80, &[0; 6]), &mut out);
        assert_eq!((out.len(), d.stats().bad_frames), (3, 1));
    }
}
