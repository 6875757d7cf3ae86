//! IMUs described by a DBC file: [`DbcDecoder`] turns frames into samples and [`DbcEncoder`] samples into
//! frames, both driven by the DBC's signal definitions (parsed by the `can-dbc` crate) and a short TOML
//! mapping of signals to IMU axes and units, so that another CAN IMU needs a DBC and a mapping, no code.
//!
//! A signal is read and written by one generic routine ([`SignalLayout`]) from its start bit, size, byte
//! order (Intel = little endian `@1`, Motorola = big endian `@0`), signedness, IEEE float type
//! (`SIG_VALTYPE_`), factor and offset.
//!
//! A sample is complete when every mapped message arrived with the same counter value; a counter that
//! changes before that drops the partial sample (`incomplete_samples`), and counter steps other than one
//! between complete samples are gaps (`gaps`, `samples_missing`). The counter signal's width sets where it
//! wraps; it is unwrapped into [`ImuSample::counter`]. An optional CRC-8 signal (byte aligned) is checked
//! over every other byte of its frame, in order; a mismatch drops the frame (`crc_errors`).
//!
//! A magnetometer (`[mag]` in the mapping) is optional when its signals have messages of their own: a
//! 6-axis unit never sends those, and its samples complete without them (`mag_ut` `None`). Once such a
//! message has been seen, a sample waits for it too; a sample whose motion messages all came but whose
//! magnetometer message did not (the counter moved on) is kept without magnetometer. A magnetometer message
//! that arrives after its sample went out (the stream's first, before the decoder knew of it) is dropped.
//! Magnetometer signals in a message with motion signals make that message required like any other.
//!
//! The shipped message set, `drivers/dbc/ratectl-imu.dbc` ([`SHIPPED_DBC`]), with the mappings
//! [`SHIPPED_MAP`] (three classical frames) and [`SHIPPED_MAP_FD`] (one CAN FD frame): gyro 24 bits signed
//! at 2⁻¹² deg/s (±2048 deg/s), accelerometer 24 bits signed at 1 µg (±8.39 g), an 8-bit counter and a
//! CRC-8/SAE-J1850 (poly 0x1D, init 0xFF, xorout 0xFF, not reflected) in the last byte of every frame.
//! Both mappings add the classical frame `IMU_Mag` (0x7A3) of a 9-axis unit: magnetometer x, y, z as 16
//! bits signed at 0.01 µT (±327.67 µT, the bridge frame's scale), with the counter and CRC; the encoder
//! sends it first in its sample, only for samples that have a magnetometer.
//! Identifiers 0x7A0..0x7A3 and 0x7A8 are outside CANopen's predefined connection set, so the IMU can
//! share a bus with CiA 402 drives, whose heartbeats and PDOs win arbitration over it.

use std::path::Path;

use can_dbc::{ByteOrder, Dbc, MessageId, MultiplexIndicator, SignalExtendedValueType, ValueType};
use serde::Deserialize;

use crate::bridge::{BridgeStats, ImuSample};
use crate::can::imu::FrameDecoder;
use crate::can::{CanId, Event, Frame, FD_LENS, MAX_CLASSIC_LEN};
use crate::error::{Error, Result};

/// The DBC file shipped in `drivers/dbc/`, embedded so the simulator needs no file at run time.
pub const SHIPPED_DBC: &str = include_str!("../../dbc/ratectl-imu.dbc");
/// The mapping of the shipped DBC's three classical frames.
pub const SHIPPED_MAP: &str = include_str!("../../dbc/ratectl-imu.toml");
/// The mapping of the shipped DBC's CAN FD frame.
pub const SHIPPED_MAP_FD: &str = include_str!("../../dbc/ratectl-imu-fd.toml");

use crate::imu::STANDARD_GRAVITY_MPS2;

/// How a signal's raw bits are interpreted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RawKind {
    Unsigned,
    Signed,
    F32,
    F64,
}

/// Where a signal sits in a frame and how its raw value becomes a physical one, from its DBC definition.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SignalLayout {
    /// First byte of the frame the signal touches.
    first_byte: usize,
    /// Number of bytes it touches (1..=9).
    n_bytes: usize,
    /// Right shift of the assembled bytes that puts the signal's LSB at bit 0.
    shift: u32,
    size: u32,
    big_endian: bool,
    kind: RawKind,
    factor: f64,
    offset: f64,
}

impl SignalLayout {
    /// The layout of a signal as a DBC `SG_` line gives it: `start_bit|size@order±`. For Intel (little
    /// endian) the start bit is the LSB, counted from bit 0 of byte 0 upwards; for Motorola (big endian)
    /// it is the MSB in the DBC's sawtooth numbering (bit 7 of byte 0 is 7, bit 0 of byte 1 is 8). Fails
    /// when the signal does not fit in `frame_len` bytes or has a size of 0 or above 64.
    pub fn new(
        start_bit: u64,
        size: u64,
        order: ByteOrder,
        kind: RawKind,
        factor: f64,
        offset: f64,
        frame_len: usize,
    ) -> std::result::Result<Self, String> {
        if size == 0 || size > 64 {
            return Err(format!("size {size} bits (1..=64 supported)"));
        }
        match kind {
            RawKind::F32 if size != 32 => return Err(format!("an IEEE float signal has 32 bits, not {size}")),
            RawKind::F64 if size != 64 => return Err(format!("an IEEE double signal has 64 bits, not {size}")),
            _ => {}
        }
        if !(factor.is_finite() && offset.is_finite()) || factor == 0.0 {
            return Err(format!(
                "factor {factor} and offset {offset}: a finite, non-zero factor is needed"
            ));
        }
        let bits = 8 * frame_len as u64;
        // Both byte orders in one linear numbering: Intel counts bits LSB-first within little-endian bytes,
        // Motorola MSB-first within big-endian bytes.
        let (lo, hi) = match order {
            ByteOrder::LittleEndian => (start_bit, start_bit + size - 1),
            ByteOrder::BigEndian => {
                let msb = (start_bit / 8) * 8 + (7 - start_bit % 8);
                (msb, msb + size - 1)
            }
        };
        if hi >= bits {
            return Err(format!(
                "start bit {start_bit} and size {size} do not fit in the message's {frame_len} bytes"
            ));
        }
        let (first_byte, last_byte) = ((lo / 8) as usize, (hi / 8) as usize);
        let shift = match order {
            ByteOrder::LittleEndian => (lo % 8) as u32,
            ByteOrder::BigEndian => (7 - hi % 8) as u32,
        };
        Ok(SignalLayout {
            first_byte,
            n_bytes: last_byte - first_byte + 1,
            shift,
            size: size as u32,
            big_endian: order == ByteOrder::BigEndian,
            kind,
            factor,
            offset,
        })
    }

    fn mask(&self) -> u128 {
        (1u128 << self.size) - 1
    }

    /// The signal's bytes as one integer, in its byte order.
    fn window(&self, data: &[u8]) -> u128 {
        let bytes = &data[self.first_byte..self.first_byte + self.n_bytes];
        if self.big_endian {
            bytes.iter().fold(0u128, |acc, &b| (acc << 8) | u128::from(b))
        } else {
            bytes.iter().rev().fold(0u128, |acc, &b| (acc << 8) | u128::from(b))
        }
    }

    fn store(&self, data: &mut [u8], window: u128) {
        let bytes = &mut data[self.first_byte..self.first_byte + self.n_bytes];
        let n = bytes.len();
        for (i, b) in bytes.iter_mut().enumerate() {
            let k = if self.big_endian { n - 1 - i } else { i };
            *b = (window >> (8 * k)) as u8;
        }
    }

    /// The raw bits, right-aligned. `data` must be at least the message's length.
    pub fn raw(&self, data: &[u8]) -> u64 {
        ((self.window(data) >> self.shift) & self.mask()) as u64
    }

    /// Writes the raw bits, leaving the frame's other bits as they are.
    pub fn set_raw(&self, data: &mut [u8], raw: u64) {
        let m = self.mask() << self.shift;
        let w = (self.window(data) & !m) | ((u128::from(raw) << self.shift) & m);
        self.store(data, w);
    }

    /// The physical value: raw × factor + offset, the raw value read as its type.
    pub fn value(&self, data: &[u8]) -> f64 {
        let raw = self.raw(data);
        let v = match self.kind {
            RawKind::Unsigned => raw as f64,
            RawKind::Signed => {
                // Sign-extend from `size` bits.
                let unused = 64 - self.size;
                (((raw << unused) as i64) >> unused) as f64
            }
            RawKind::F32 => f64::from(f32::from_bits(raw as u32)),
            RawKind::F64 => f64::from_bits(raw),
        };
        v * self.factor + self.offset
    }

    /// Writes a physical value: rounded to the nearest raw value, saturating at the type's range.
    pub fn set_value(&self, data: &mut [u8], v: f64) {
        let x = (v - self.offset) / self.factor;
        let raw = match self.kind {
            RawKind::Unsigned => {
                let max = if self.size == 64 {
                    u64::MAX as f64
                } else {
                    ((1u64 << self.size) - 1) as f64
                };
                x.round().clamp(0.0, max) as u64
            }
            RawKind::Signed => {
                let half = (1u64 << (self.size - 1)) as f64;
                (x.round().clamp(-half, half - 1.0) as i64) as u64
            }
            RawKind::F32 => u64::from((x as f32).to_bits()),
            RawKind::F64 => x.to_bits(),
        };
        self.set_raw(data, raw);
    }
}

// ---------------------------------------------------------------------------------------------------
// The mapping file.

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct MapFile {
    gyro: AxesMap,
    accel: AxesMap,
    counter: SignalsMap,
    crc: Option<CrcMap>,
    temperature: Option<OneMap>,
    diag: Option<OneMap>,
    mag: Option<AxesMap>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct AxesMap {
    unit: Option<String>,
    x: String,
    y: String,
    z: String,
}

/// `signal = "Name"` (that signal in every mapped message, or one "MESSAGE.SIGNAL"), or
/// `signals = ["MESSAGE.SIGNAL", …]`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct SignalsMap {
    signal: Option<String>,
    signals: Option<Vec<String>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct CrcMap {
    algorithm: String,
    signal: Option<String>,
    signals: Option<Vec<String>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct OneMap {
    signal: String,
    unit: Option<String>,
}

/// What a mapped signal feeds.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Target {
    Gyro(usize),
    Accel(usize),
    Temp,
    Diag,
    Mag(usize),
}

/// A mapped signal: ratectl value = physical × scale + bias.
#[derive(Debug, Clone, Copy)]
struct Field {
    layout: SignalLayout,
    target: Target,
    scale: f64,
    bias: f64,
}

/// The CRC-8 algorithms a mapping can name, from the CRC catalogue.
const CRC8_ALGORITHMS: [(&str, &crc::Algorithm<u8>); 9] = [
    ("CRC-8/SAE-J1850", &crc::CRC_8_SAE_J1850),
    ("CRC-8/AUTOSAR", &crc::CRC_8_AUTOSAR),
    ("CRC-8/SMBUS", &crc::CRC_8_SMBUS),
    ("CRC-8/MAXIM-DOW", &crc::CRC_8_MAXIM_DOW),
    ("CRC-8/ROHC", &crc::CRC_8_ROHC),
    ("CRC-8/CDMA2000", &crc::CRC_8_CDMA2000),
    ("CRC-8/BLUETOOTH", &crc::CRC_8_BLUETOOTH),
    ("CRC-8/NRSC-5", &crc::CRC_8_NRSC_5),
    ("CRC-8/OPENSAFETY", &crc::CRC_8_OPENSAFETY),
];

struct Message {
    id: CanId,
    name: String,
    /// The DBC's message size in bytes.
    len: usize,
    counter: SignalLayout,
    /// Byte index of the CRC, if the message has one.
    crc_byte: Option<usize>,
    fields: Vec<Field>,
}

impl Message {
    /// The payload length on the wire: the DBC size for a classical frame, the next FD length above it.
    fn wire_len(&self) -> usize {
        if self.len <= MAX_CLASSIC_LEN {
            self.len
        } else {
            FD_LENS.iter().copied().find(|&l| l >= self.len).unwrap_or(self.len)
        }
    }
}

/// A DBC and its mapping, compiled: what both the decoder and the encoder work from.
struct Compiled {
    messages: Vec<Message>,
    crc: Option<crc::Crc<u8>>,
    /// Counter width in bits (the same in every message).
    counter_bits: u32,
    has_temp: bool,
    has_diag: bool,
    /// Messages with a signal other than the magnetometer's: every sample has them.
    required: u32,
    /// Messages with a magnetometer signal.
    mag: u32,
}

fn dbc_err(file: &str, reason: impl Into<String>) -> Error {
    Error::Dbc {
        file: file.to_string(),
        reason: reason.into(),
    }
}

fn read(path: &Path) -> Result<(String, String)> {
    let name = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|e| dbc_err(&name, format!("cannot read: {e}")))?;
    // DBC files are often Windows-1252; only the ASCII part matters for the definitions.
    Ok((name, String::from_utf8_lossy(&bytes).into_owned()))
}

fn gyro_unit(u: &str) -> Option<f64> {
    Some(match u.trim().to_ascii_lowercase().as_str() {
        "deg/s" | "°/s" | "dps" | "deg/sec" | "degree/s" => 1.0,
        "mdeg/s" => 1e-3,
        "rad/s" | "rad/sec" => 180.0 / std::f64::consts::PI,
        "mrad/s" => 0.18 / std::f64::consts::PI,
        _ => return None,
    })
}

fn accel_unit(u: &str) -> Option<f64> {
    Some(match u.trim().to_ascii_lowercase().as_str() {
        "g" => 1.0,
        "mg" => 1e-3,
        "ug" | "µg" | "μg" => 1e-6,
        "m/s^2" | "m/s2" | "m/s²" | "m/s/s" | "mps2" => 1.0 / STANDARD_GRAVITY_MPS2,
        "mm/s^2" | "mm/s2" | "mm/s²" => 1e-3 / STANDARD_GRAVITY_MPS2,
        _ => return None,
    })
}

fn mag_unit(u: &str) -> Option<f64> {
    // Lower-cased: "mt" is millitesla, "mg" milligauss.
    Some(match u.trim().to_ascii_lowercase().as_str() {
        "ut" | "µt" | "μt" | "microtesla" => 1.0,
        "nt" | "nanotesla" => 1e-3,
        "mt" | "millitesla" => 1e3,
        "t" | "tesla" => 1e6,
        "g" | "gauss" => 100.0,
        "mg" | "mgauss" | "milligauss" => 0.1,
        _ => return None,
    })
}

/// Scale and bias to °C.
fn temp_unit(u: &str) -> Option<(f64, f64)> {
    Some(match u.trim().to_ascii_lowercase().as_str() {
        "degc" | "°c" | "c" | "deg c" | "celsius" => (1.0, 0.0),
        "k" | "kelvin" => (1.0, -273.15),
        _ => return None,
    })
}

impl Compiled {
    fn new(dbc_text: &str, dbc_name: &str, map_text: &str, map_name: &str) -> Result<Self> {
        let dbc = Dbc::try_from(dbc_text).map_err(|e| dbc_err(dbc_name, format!("not a valid DBC file: {e}")))?;
        let map: MapFile = toml::from_str(map_text).map_err(|e| dbc_err(map_name, format!("bad mapping: {e}")))?;
        let merr = |reason: String| dbc_err(map_name, reason);

        // Every "MESSAGE.SIGNAL" the mapping names, with its target and unit conversion.
        let mut wanted: Vec<(String, Target, f64, f64)> = Vec::new();
        for (group, axes, conv, what) in [
            (
                "gyro",
                &map.gyro,
                gyro_unit as fn(&str) -> Option<f64>,
                "deg/s, mdeg/s, rad/s, mrad/s",
            ),
            ("accel", &map.accel, accel_unit, "g, mg, ug, m/s^2, mm/s^2"),
        ] {
            for (i, s) in [&axes.x, &axes.y, &axes.z].into_iter().enumerate() {
                let target = if group == "gyro" {
                    Target::Gyro(i)
                } else {
                    Target::Accel(i)
                };
                let (neg, name) = match s.trim().strip_prefix('-') {
                    Some(rest) => (true, rest.trim()),
                    None => (false, s.trim()),
                };
                let sig = find_signal(&dbc, name).map_err(|e| merr(format!("{group}.{}: {e}", ["x", "y", "z"][i])))?;
                let unit = axes.unit.clone().unwrap_or_else(|| sig.1.unit.clone());
                let scale = conv(&unit).ok_or_else(|| {
                    merr(format!(
                        "{group}.{}: unknown unit `{unit}` (known: {what}; set `unit` in [{group}] if the DBC's is \
                         not one of them)",
                        ["x", "y", "z"][i]
                    ))
                })?;
                wanted.push((name.to_string(), target, if neg { -scale } else { scale }, 0.0));
            }
        }
        if let Some(t) = &map.temperature {
            let sig = find_signal(&dbc, &t.signal).map_err(|e| merr(format!("temperature: {e}")))?;
            let unit = t.unit.clone().unwrap_or_else(|| sig.1.unit.clone());
            let (scale, bias) =
                temp_unit(&unit).ok_or_else(|| merr(format!("temperature: unknown unit `{unit}` (known: degC, K)")))?;
            wanted.push((t.signal.trim().to_string(), Target::Temp, scale, bias));
        }
        if let Some(d) = &map.diag {
            find_signal(&dbc, &d.signal).map_err(|e| merr(format!("diag: {e}")))?;
            wanted.push((d.signal.trim().to_string(), Target::Diag, 1.0, 0.0));
        }
        if let Some(axes) = &map.mag {
            for (i, s) in [&axes.x, &axes.y, &axes.z].into_iter().enumerate() {
                let (neg, name) = match s.trim().strip_prefix('-') {
                    Some(rest) => (true, rest.trim()),
                    None => (false, s.trim()),
                };
                let axis = ["x", "y", "z"][i];
                let sig = find_signal(&dbc, name).map_err(|e| merr(format!("mag.{axis}: {e}")))?;
                let unit = axes.unit.clone().unwrap_or_else(|| sig.1.unit.clone());
                let scale = mag_unit(&unit).ok_or_else(|| {
                    merr(format!(
                        "mag.{axis}: unknown unit `{unit}` (known: uT, nT, mT, T, G, mG; set `unit` in [mag] if the \
                         DBC's is not one of them)"
                    ))
                })?;
                wanted.push((name.to_string(), Target::Mag(i), if neg { -scale } else { scale }, 0.0));
            }
        }

        // The messages involved, in the order first named.
        let mut messages: Vec<Message> = Vec::new();
        for (name, target, scale, bias) in &wanted {
            let (msg, sig) = find_signal(&dbc, name).map_err(merr)?;
            let layout = layout_of(&dbc, msg, sig).map_err(|e| dbc_err(dbc_name, e))?;
            let idx = match messages.iter().position(|m| m.name == msg.name) {
                Some(i) => i,
                None => {
                    messages.push(Message {
                        id: can_id(msg.id).map_err(|e| dbc_err(dbc_name, format!("message {}: {e}", msg.name)))?,
                        name: msg.name.clone(),
                        len: msg.size as usize,
                        // Filled in below; every mapped message must have one.
                        counter: layout,
                        crc_byte: None,
                        fields: Vec::new(),
                    });
                    messages.len() - 1
                }
            };
            messages[idx].fields.push(Field {
                layout,
                target: *target,
                scale: *scale,
                bias: *bias,
            });
        }
        if messages.len() > 32 {
            return Err(merr(format!(
                "{} messages make one sample; at most 32 are supported",
                messages.len()
            )));
        }

        // Counters: one per message, all of one width.
        let counters = per_message(&dbc, &messages, &map.counter, "counter").map_err(merr)?;
        let mut counter_bits = None;
        for (i, c) in counters.into_iter().enumerate() {
            let Some((msg, sig)) = c else {
                return Err(merr(format!(
                    "counter: message {} has no counter signal; every message of a sample needs one",
                    messages[i].name
                )));
            };
            let layout = layout_of(&dbc, msg, sig).map_err(|e| dbc_err(dbc_name, e))?;
            if layout.kind != RawKind::Unsigned || layout.size > 32 {
                return Err(dbc_err(
                    dbc_name,
                    format!(
                        "counter {}.{}: an unsigned signal of at most 32 bits is needed",
                        msg.name, sig.name
                    ),
                ));
            }
            if *counter_bits.get_or_insert(layout.size) != layout.size {
                return Err(merr(format!(
                    "counter {}.{} has {} bits, the others {}: the counters of one sample must have one width",
                    msg.name,
                    sig.name,
                    layout.size,
                    counter_bits.unwrap_or(0)
                )));
            }
            messages[i].counter = layout;
        }

        let crc = match &map.crc {
            None => None,
            Some(c) => {
                let alg = CRC8_ALGORITHMS
                    .iter()
                    .find(|(n, _)| n.eq_ignore_ascii_case(c.algorithm.trim()))
                    .map(|(_, a)| *a)
                    .ok_or_else(|| {
                        let known: Vec<&str> = CRC8_ALGORITHMS.iter().map(|(n, _)| *n).collect();
                        merr(format!(
                            "crc: unknown algorithm `{}` (known: {})",
                            c.algorithm,
                            known.join(", ")
                        ))
                    })?;
                let sel = SignalsMap {
                    signal: c.signal.clone(),
                    signals: c.signals.clone(),
                };
                let crcs = per_message(&dbc, &messages, &sel, "crc").map_err(merr)?;
                for (i, s) in crcs.into_iter().enumerate() {
                    let Some((msg, sig)) = s else { continue };
                    let aligned = match sig.byte_order {
                        ByteOrder::LittleEndian => sig.start_bit % 8 == 0,
                        ByteOrder::BigEndian => sig.start_bit % 8 == 7,
                    };
                    if sig.size != 8 || !aligned {
                        return Err(dbc_err(
                            dbc_name,
                            format!(
                                "CRC signal {}.{} ({}|{}): a CRC-8 must be one whole byte (8 bits starting at a byte \
                                 boundary)",
                                msg.name, sig.name, sig.start_bit, sig.size
                            ),
                        ));
                    }
                    let byte = (sig.start_bit / 8) as usize;
                    if byte >= messages[i].len {
                        return Err(dbc_err(
                            dbc_name,
                            format!("CRC signal {}.{} lies outside its message", msg.name, sig.name),
                        ));
                    }
                    messages[i].crc_byte = Some(byte);
                }
                Some(crc::Crc::<u8>::new(alg))
            }
        };

        let mask = |pred: &dyn Fn(&Field) -> bool| {
            messages
                .iter()
                .enumerate()
                .filter(|(_, m)| m.fields.iter().any(pred))
                .fold(0u32, |acc, (i, _)| acc | (1 << i))
        };
        let required = mask(&|f| !matches!(f.target, Target::Mag(_)));
        let mag = mask(&|f| matches!(f.target, Target::Mag(_)));
        Ok(Compiled {
            messages,
            crc,
            counter_bits: counter_bits.unwrap_or(8),
            has_temp: map.temperature.is_some(),
            has_diag: map.diag.is_some(),
            required,
            mag,
        })
    }

    fn crc_of(&self, m: &Message, data: &[u8]) -> Option<u8> {
        let (Some(crc), Some(i)) = (&self.crc, m.crc_byte) else {
            return None;
        };
        let mut d = crc.digest();
        d.update(&data[..i]);
        d.update(&data[i + 1..m.len]);
        Some(d.finalize())
    }
}

fn can_id(id: MessageId) -> std::result::Result<CanId, String> {
    match id {
        MessageId::Standard(i) => CanId::standard(i).map_err(|e| e.to_string()),
        MessageId::Extended(i) => CanId::extended(i).map_err(|e| e.to_string()),
    }
}

/// "MESSAGE.SIGNAL" → its definitions, or a message naming what is missing.
fn find_signal<'a>(
    dbc: &'a Dbc,
    qualified: &str,
) -> std::result::Result<(&'a can_dbc::Message, &'a can_dbc::Signal), String> {
    let q = qualified.trim();
    let Some((m, s)) = q.split_once('.') else {
        return Err(format!("`{q}` is not MESSAGE.SIGNAL"));
    };
    let msg = dbc
        .messages
        .iter()
        .find(|x| x.name == m)
        .ok_or_else(|| format!("`{q}`: the DBC has no message `{m}`"))?;
    let sig = msg
        .signals
        .iter()
        .find(|x| x.name == s)
        .ok_or_else(|| format!("`{q}`: message `{m}` has no signal `{s}`"))?;
    Ok((msg, sig))
}

fn layout_of(dbc: &Dbc, msg: &can_dbc::Message, sig: &can_dbc::Signal) -> std::result::Result<SignalLayout, String> {
    if sig.multiplexer_indicator != MultiplexIndicator::Plain {
        return Err(format!(
            "signal {}.{}: multiplexed signals are not supported",
            msg.name, sig.name
        ));
    }
    if msg.size as usize > crate::can::MAX_FD_LEN {
        return Err(format!(
            "message {}: {} bytes, more than a CAN FD frame's 64",
            msg.name, msg.size
        ));
    }
    let kind = match dbc.extended_value_type_for_signal(msg.id, &sig.name) {
        Some(SignalExtendedValueType::IEEEfloat32Bit) => RawKind::F32,
        Some(SignalExtendedValueType::IEEEdouble64bit) => RawKind::F64,
        _ if sig.value_type == ValueType::Signed => RawKind::Signed,
        _ => RawKind::Unsigned,
    };
    SignalLayout::new(
        sig.start_bit,
        sig.size,
        sig.byte_order,
        kind,
        sig.factor,
        sig.offset,
        msg.size as usize,
    )
    .map_err(|e| format!("signal {}.{}: {e}", msg.name, sig.name))
}

/// For each mapped message, the signal a `[counter]`/`[crc]` table names for it (or none).
fn per_message<'a>(
    dbc: &'a Dbc,
    messages: &[Message],
    m: &SignalsMap,
    what: &str,
) -> std::result::Result<Vec<Option<(&'a can_dbc::Message, &'a can_dbc::Signal)>>, String> {
    let mut out = vec![None; messages.len()];
    let mut qualified: Vec<&str> = m.signals.iter().flatten().map(|s| s.as_str()).collect();
    match &m.signal {
        Some(s) if !s.contains('.') => {
            for (i, msg) in messages.iter().enumerate() {
                let q = format!("{}.{}", msg.name, s.trim());
                out[i] = Some(find_signal(dbc, &q).map_err(|e| format!("{what}: {e}"))?);
            }
        }
        Some(s) => qualified.push(s),
        None if qualified.is_empty() => return Err(format!("[{what}] needs `signal` or `signals`")),
        None => {}
    }
    for q in qualified {
        let (msg, sig) = find_signal(dbc, q).map_err(|e| format!("{what}: {e}"))?;
        let i = messages.iter().position(|x| x.name == msg.name).ok_or_else(|| {
            format!(
                "{what}: `{q}` is in message {}, which no gyro/accel/temperature/diag/mag signal uses",
                msg.name
            )
        })?;
        out[i] = Some((msg, sig));
    }
    Ok(out)
}

// ---------------------------------------------------------------------------------------------------
// The decoder.

/// Samples from the frames a DBC and its mapping describe.
pub struct DbcDecoder {
    c: Compiled,
    /// Messages a sample needs: the required ones, and once one has been seen the magnetometer's.
    full: u32,
    /// The sample being assembled: its raw counter, the messages seen, the values so far.
    pending: Option<(u64, u32)>,
    /// Gyro x, y, z, accel x, y, z, temperature, diag, mag x, y, z.
    values: [f64; 11],
    last_raw: Option<u64>,
    counter: u64,
    stats: BridgeStats,
}

impl std::fmt::Debug for DbcDecoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DbcDecoder")
            .field("messages", &self.c.messages.len())
            .finish()
    }
}

impl DbcDecoder {
    /// From a DBC file and a mapping file; errors name the file and what is wrong in it.
    pub fn from_files(dbc: &Path, map: &Path) -> Result<Self> {
        let (dn, d) = read(dbc)?;
        let (mn, m) = read(map)?;
        Self::build(Compiled::new(&d, &dn, &m, &mn)?)
    }

    /// From the texts of a DBC and a mapping (errors name them "DBC" and "mapping").
    pub fn from_strs(dbc: &str, map: &str) -> Result<Self> {
        Self::build(Compiled::new(dbc, "DBC", map, "mapping")?)
    }

    /// The shipped message set: three classical frames, or with `fd` the one CAN FD frame.
    pub fn shipped(fd: bool) -> Result<Self> {
        Self::build(Compiled::new(
            SHIPPED_DBC,
            "ratectl-imu.dbc",
            shipped_map(fd),
            shipped_map_name(fd),
        )?)
    }

    fn build(c: Compiled) -> Result<Self> {
        Ok(DbcDecoder {
            full: c.required,
            c,
            pending: None,
            values: [0.0; 11],
            last_raw: None,
            counter: 0,
            stats: BridgeStats::default(),
        })
    }

    /// Takes one frame; appends a sample to `out` when it completes one.
    pub fn push_frame(&mut self, f: &Frame, out: &mut Vec<ImuSample>) {
        let Some(i) = self.c.messages.iter().position(|m| m.id == f.id()) else {
            self.stats.unknown_frames += 1;
            return;
        };
        let m = &self.c.messages[i];
        let data = f.data();
        if data.len() != m.wire_len() {
            self.stats.bad_frames += 1;
            return;
        }
        if let (Some(want), Some(b)) = (self.c.crc_of(m, data), m.crc_byte) {
            if data[b] != want {
                self.stats.crc_errors += 1;
                return;
            }
        }
        self.stats.frames += 1;
        let raw = m.counter.raw(data);
        let bit = 1u32 << i;
        let optional = bit & self.c.required == 0;
        if optional {
            // The unit has a magnetometer: from now on a sample waits for its messages too.
            self.full = self.c.required | self.c.mag;
            if self.pending.is_none_or(|(c, _)| c != raw) && self.last_raw == Some(raw) {
                // Its sample already went out (before the decoder knew to wait for it).
                return;
            }
        }
        match self.pending {
            Some((c, _)) if c == raw => {}
            Some((c, seen)) => {
                if seen & self.c.required == self.c.required {
                    // Every motion message came, only the magnetometer's did not: still a sample.
                    self.pending = None;
                    let s = self.sample(c, seen);
                    out.push(s);
                } else {
                    self.stats.incomplete_samples += 1;
                }
                self.pending = Some((raw, 0));
                self.values = [0.0; 11];
            }
            None => {
                self.pending = Some((raw, 0));
                self.values = [0.0; 11];
            }
        }
        let m = &self.c.messages[i];
        for fld in &m.fields {
            let v = fld.layout.value(data) * fld.scale + fld.bias;
            let slot = match fld.target {
                Target::Gyro(k) => k,
                Target::Accel(k) => 3 + k,
                Target::Temp => 6,
                Target::Diag => 7,
                Target::Mag(k) => 8 + k,
            };
            self.values[slot] = v;
        }
        let Some((c, seen)) = self.pending.as_mut() else { return };
        *seen |= bit;
        if *seen & self.full == self.full {
            let (c, seen) = (*c, *seen);
            self.pending = None;
            out.push(self.sample(c, seen));
        }
    }

    /// The sample of counter `raw` from the messages `seen`.
    fn sample(&mut self, raw: u64, seen: u32) -> ImuSample {
        let modulus = 1u64 << self.c.counter_bits;
        match self.last_raw {
            None => self.counter = raw,
            Some(prev) => {
                let delta = raw.wrapping_sub(prev) & (modulus - 1);
                if delta != 1 {
                    self.stats.gaps += 1;
                    // A delta of 0 is a repeated sample, not a whole wrap of lost ones.
                    self.stats.samples_missing += delta.saturating_sub(1);
                    tracing::debug!(prev, raw, "DBC IMU sample counter gap");
                }
                self.counter += delta;
            }
        }
        self.last_raw = Some(raw);
        let v = &self.values;
        ImuSample {
            counter: self.counter,
            gyro_dps: [v[0], v[1], v[2]],
            accel_g: [v[3], v[4], v[5]],
            temp_c: if self.c.has_temp { v[6] } else { 0.0 },
            diag: if self.c.has_diag {
                v[7].round().clamp(0.0, 65535.0) as u16
            } else {
                0
            },
            mag_ut: (self.c.mag != 0 && seen & self.c.mag == self.c.mag).then(|| [v[8], v[9], v[10]]),
        }
    }

    pub fn stats(&self) -> BridgeStats {
        self.stats
    }
}

impl FrameDecoder for DbcDecoder {
    fn push(&mut self, ev: &Event, out: &mut Vec<ImuSample>) {
        if let Event::Frame(f) = ev {
            self.push_frame(f, out);
        }
    }

    fn stats(&self) -> BridgeStats {
        self.stats
    }

    /// The mapped messages' identifiers.
    fn filters(&self) -> Vec<crate::can::Filter> {
        self.c
            .messages
            .iter()
            .map(|m| crate::can::Filter::exact(m.id))
            .collect()
    }
}

fn shipped_map(fd: bool) -> &'static str {
    if fd {
        SHIPPED_MAP_FD
    } else {
        SHIPPED_MAP
    }
}

fn shipped_map_name(fd: bool) -> &'static str {
    if fd {
        "ratectl-imu-fd.toml"
    } else {
        "ratectl-imu.toml"
    }
}

// ---------------------------------------------------------------------------------------------------
// The encoder.

/// Frames from samples, for the simulator and the tests: the inverse of [`DbcDecoder`] for the same
/// DBC and mapping. Signals the mapping does not name are sent as raw 0.
pub struct DbcEncoder {
    c: Compiled,
}

impl std::fmt::Debug for DbcEncoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DbcEncoder")
            .field("messages", &self.c.messages.len())
            .finish()
    }
}

impl DbcEncoder {
    pub fn from_files(dbc: &Path, map: &Path) -> Result<Self> {
        let (dn, d) = read(dbc)?;
        let (mn, m) = read(map)?;
        Ok(DbcEncoder {
            c: Compiled::new(&d, &dn, &m, &mn)?,
        })
    }

    pub fn from_strs(dbc: &str, map: &str) -> Result<Self> {
        Ok(DbcEncoder {
            c: Compiled::new(dbc, "DBC", map, "mapping")?,
        })
    }

    /// The shipped message set: three classical frames, or with `fd` the one CAN FD frame.
    pub fn shipped(fd: bool) -> Result<Self> {
        Ok(DbcEncoder {
            c: Compiled::new(SHIPPED_DBC, "ratectl-imu.dbc", shipped_map(fd), shipped_map_name(fd))?,
        })
    }

    /// How many frames one sample takes, without or with a magnetometer.
    pub fn frames_per_sample(&self, with_mag: bool) -> usize {
        let sent = if with_mag {
            self.c.required | self.c.mag
        } else {
            self.c.required
        };
        sent.count_ones() as usize
    }

    /// Appends the frames of one sample: the magnetometer's own messages first, when the sample has a
    /// magnetometer (so a decoder has them before the sample completes), then the others, each group in
    /// the order the mapping names their messages. The counter signal carries `sample.counter` modulo its
    /// width. A magnetometer signal in a required message is sent as 0 for a sample without one.
    pub fn encode(&self, sample: &ImuSample, out: &mut Vec<Frame>) {
        let modulus_mask = if self.c.counter_bits >= 64 {
            u64::MAX
        } else {
            (1u64 << self.c.counter_bits) - 1
        };
        let optional = |i: usize| self.c.required & (1 << i) == 0;
        let order = (0..self.c.messages.len())
            .filter(|&i| optional(i) && sample.mag_ut.is_some())
            .chain((0..self.c.messages.len()).filter(|&i| !optional(i)));
        for m in order.map(|i| &self.c.messages[i]) {
            let mut data = [0u8; crate::can::MAX_FD_LEN];
            for fld in &m.fields {
                let v = match fld.target {
                    Target::Gyro(k) => sample.gyro_dps[k],
                    Target::Accel(k) => sample.accel_g[k],
                    Target::Temp => sample.temp_c,
                    Target::Diag => f64::from(sample.diag),
                    Target::Mag(k) => sample.mag_ut.map_or(0.0, |m| m[k]),
                };
                fld.layout.set_value(&mut data, (v - fld.bias) / fld.scale);
            }
            m.counter.set_raw(&mut data, sample.counter & modulus_mask);
            if let (Some(c), Some(b)) = (self.c.crc_of(m, &data), m.crc_byte) {
                data[b] = c;
            }
            let len = m.wire_len();
            let frame = if len <= MAX_CLASSIC_LEN {
                Frame::new(m.id, &data[..len])
            } else {
                Frame::new_fd(m.id, &data[..len])
            };
            match frame {
                Ok(f) => out.push(f),
                // Unreachable: the lengths were checked when the DBC was compiled.
                Err(e) => tracing::error!(error = %e, message = %m.name, "DBC frame not encodable"),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lay(start: u64, size: u64, order: ByteOrder, kind: RawKind) -> SignalLayout {
        SignalLayout::new(start, size, order, kind, 1.0, 0.0, 8).unwrap()
    }

    #[test]
    fn intel_signals_by_hand() {
        // 12 bits from bit 4: byte 0 bits 4..7 are the low nibble, byte 1 the high byte.
        // Raw 0xABC: byte 0 = 0xC0, byte 1 = 0xAB.
        let data = [0xC0, 0xAB, 0, 0, 0, 0, 0, 0];
        let l = lay(4, 12, ByteOrder::LittleEndian, RawKind::Unsigned);
        assert_eq!(l.raw(&data), 0xABC);
        // Signed: 0xABC has its top bit set: 0xABC − 4096 = −1348.
        let s = lay(4, 12, ByteOrder::LittleEndian, RawKind::Signed);
        assert_eq!(s.value(&data), -1348.0);
        // 24 bits at 24: bytes 3,4,5 little-endian.
        let data = [0, 0, 0, 0x56, 0x34, 0x12, 0, 0];
        assert_eq!(
            lay(24, 24, ByteOrder::LittleEndian, RawKind::Unsigned).raw(&data),
            0x12_3456
        );
        // One bit in the middle of a byte.
        assert_eq!(
            lay(13, 1, ByteOrder::LittleEndian, RawKind::Unsigned).raw(&[0, 0x20, 0, 0, 0, 0, 0, 0]),
            1
        );
        // A whole 64-bit frame.
        let data = 0x0123_4567_89AB_CDEFu64.to_le_bytes();
        assert_eq!(
            lay(0, 64, ByteOrder::LittleEndian, RawKind::Unsigned).raw(&data),
            0x0123_4567_89AB_CDEF
        );
        let data = (-2i64).to_le_bytes();
        assert_eq!(lay(0, 64, ByteOrder::LittleEndian, RawKind::Signed).value(&data), -2.0);
    }

    #[test]
    fn motorola_signals_by_hand() {
        // Motorola 16 bits with start bit 7 (MSB of byte 0): bytes 0,1 big-endian.
        let data = [0x12, 0x34, 0, 0, 0, 0, 0, 0];
        assert_eq!(lay(7, 16, ByteOrder::BigEndian, RawKind::Unsigned).raw(&data), 0x1234);
        // 12 bits with MSB at bit 3 of byte 0 (start bit 3): byte 0 bits 3..0, then byte 1 bits 7..0.
        // Raw 0x9A5: byte 0 = 0x09, byte 1 = 0xA5.
        let data = [0x09, 0xA5, 0, 0, 0, 0, 0, 0];
        let l = lay(3, 12, ByteOrder::BigEndian, RawKind::Unsigned);
        assert_eq!(l.raw(&data), 0x9A5);
        assert_eq!(
            lay(3, 12, ByteOrder::BigEndian, RawKind::Signed).value(&data),
            f64::from(0x9A5 - 4096)
        );
        // 10 bits, MSB at bit 5 of byte 2 (start 21): byte 2 bits 5..0 then byte 3 bits 7..4.
        // Raw 0b10_1100_1101 = 0x2CD: byte 2 = 0b0010_1100 = 0x2C, byte 3 = 0b1101_0000 = 0xD0.
        let data = [0, 0, 0x2C, 0xD0, 0, 0, 0, 0];
        assert_eq!(lay(21, 10, ByteOrder::BigEndian, RawKind::Unsigned).raw(&data), 0x2CD);
        // Writing leaves the neighbouring bits alone.
        let mut d = [0xFFu8; 8];
        lay(21, 10, ByteOrder::BigEndian, RawKind::Unsigned).set_raw(&mut d, 0);
        assert_eq!(d, [0xFF, 0xFF, 0xC0, 0x0F, 0xFF, 0xFF, 0xFF, 0xFF]);
        let mut d = [0xFFu8; 8];
        lay(4, 12, ByteOrder::LittleEndian, RawKind::Unsigned).set_raw(&mut d, 0);
        assert_eq!(d, [0x0F, 0x00, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF]);
        // Out of the frame: refused.
        assert!(SignalLayout::new(7, 65, ByteOrder::BigEndian, RawKind::Unsigned, 1.0, 0.0, 8).is_err());
        // Motorola MSB at byte 7 bit 4 (start 60): 5 bits left in the frame, not 8.
        assert!(SignalLayout::new(60, 8, ByteOrder::BigEndian, RawKind::Unsigned, 1.0, 0.0, 8).is_err());
        assert!(SignalLayout::new(60, 5, ByteOrder::BigEndian, RawKind::Unsigned, 1.0, 0.0, 8).is_ok());
        assert!(SignalLayout::new(56, 9, ByteOrder::LittleEndian, RawKind::Unsigned, 1.0, 0.0, 8).is_err());
    }

    #[test]
    fn factor_offset_float_and_saturation() {
        let l = SignalLayout::new(0, 16, ByteOrder::LittleEndian, RawKind::Unsigned, 0.5, -10.0, 2).unwrap();
        assert_eq!(l.value(&[0x64, 0x00]), 40.0); // 100 × 0.5 − 10
        let mut d = [0u8; 2];
        l.set_value(&mut d, 1e9);
        assert_eq!(d, [0xFF, 0xFF]);
        l.set_value(&mut d, -1e9);
        assert_eq!(d, [0, 0]);
        let f = SignalLayout::new(0, 32, ByteOrder::LittleEndian, RawKind::F32, 1.0, 0.0, 4).unwrap();
        assert_eq!(f.value(&1.5f32.to_le_bytes()), 1.5);
        let s = SignalLayout::new(8, 8, ByteOrder::LittleEndian, RawKind::Signed, 1.0, 0.0, 2).unwrap();
        let mut d = [0u8; 2];
        s.set_value(&mut d, -500.0);
        assert_eq!(d, [0, 0x80]);
    }

    #[test]
    fn crc8_sae_j1850_check_value() {
        // The catalogue's check value of CRC-8/SAE-J1850 over "123456789".
        assert_eq!(crc::Crc::<u8>::new(&crc::CRC_8_SAE_J1850).checksum(b"123456789"), 0x4B);
    }

    fn sample(counter: u64, k: f64) -> ImuSample {
        ImuSample {
            counter,
            gyro_dps: [1.0 + k, -2.5 * k, 2000.0 - k],
            accel_g: [0.001 * k, -1.0, 8.0 - k * 1e-3],
            temp_c: 25.5 + k,
            diag: 0x10 + counter as u16,
            mag_ut: None,
        }
    }

    #[test]
    fn shipped_dbc_round_trips_at_full_resolution() {
        for fd in [false, true] {
            let enc = DbcEncoder::shipped(fd).unwrap();
            let mut dec = DbcDecoder::shipped(fd).unwrap();
            assert_eq!(enc.frames_per_sample(false), if fd { 1 } else { 3 });
            assert_eq!(enc.frames_per_sample(true), if fd { 2 } else { 4 });
            let mut frames = Vec::new();
            // Through the 8-bit counter's wrap.
            for c in 250..262u64 {
                enc.encode(&sample(c, (c % 7) as f64), &mut frames);
            }
            let mut out = Vec::new();
            for f in &frames {
                assert_eq!(f.is_fd(), fd);
                dec.push_frame(f, &mut out);
            }
            assert_eq!(out.len(), 12);
            for (s, c) in out.iter().zip(250..) {
                let want = sample(c, (c % 7) as f64);
                assert_eq!(s.counter, c);
                for k in 0..3 {
                    assert!((s.gyro_dps[k] - want.gyro_dps[k]).abs() <= 2f64.powi(-13) + 1e-12);
                    assert!((s.accel_g[k] - want.accel_g[k]).abs() <= 0.5e-6 + 1e-12);
                }
                if fd {
                    assert!((s.temp_c - want.temp_c).abs() <= 0.005 + 1e-9);
                    assert_eq!(s.diag, want.diag);
                }
            }
            // And frames → sample → frames reproduces every bit.
            let mut again = Vec::new();
            for s in &out {
                enc.encode(s, &mut again);
            }
            assert_eq!(again, frames);
            let st = dec.stats();
            assert_eq!(
                (st.frames as usize, st.crc_errors, st.gaps, st.incomplete_samples),
                (frames.len(), 0, 0, 0)
            );
        }
    }

    #[test]
    fn shipped_classic_frame_by_hand() {
        // GyroX = 1 deg/s = 4096 LSB = 0x001000, GyroY = −1 deg/s = 0xFFF000 (24-bit two's complement),
        // counter 5, CRC-8/SAE-J1850 over the first 7 bytes.
        let enc = DbcEncoder::shipped(false).unwrap();
        let mut frames = Vec::new();
        let s = ImuSample {
            counter: 5,
            gyro_dps: [1.0, -1.0, 0.0],
            ..Default::default()
        };
        enc.encode(&s, &mut frames);
        let head = [0x00, 0x10, 0x00, 0x00, 0xF0, 0xFF, 0x05];
        let crc = crc::Crc::<u8>::new(&crc::CRC_8_SAE_J1850).checksum(&head);
        assert_eq!(frames[0].id(), CanId::Standard(0x7A0));
        assert_eq!(frames[0].data()[..7], head);
        assert_eq!(frames[0].data()[7], crc);
    }

    fn mag_of(counter: u64) -> [f64; 3] {
        let k = counter as f64;
        [21.5 + 0.37 * (k % 100.0), -3.2 * (k % 50.0), -43.07]
    }

    #[test]
    fn shipped_mag_frame_by_hand() {
        // MagX 1 µT = 100 LSB = 0x0064, MagY −1 µT = 0xFF9C, MagZ 327.67 µT = 0x7FFF (little-endian),
        // counter 5, CRC-8/SAE-J1850 over the first 7 bytes. It goes first, then the three motion frames.
        let enc = DbcEncoder::shipped(false).unwrap();
        let mut frames = Vec::new();
        let s = ImuSample {
            counter: 5,
            mag_ut: Some([1.0, -1.0, 327.67]),
            ..Default::default()
        };
        enc.encode(&s, &mut frames);
        let ids: Vec<CanId> = frames.iter().map(|f| f.id()).collect();
        assert_eq!(ids, [0x7A3, 0x7A0, 0x7A1, 0x7A2].map(CanId::Standard));
        let head = [0x64, 0x00, 0x9C, 0xFF, 0xFF, 0x7F, 0x05];
        let crc = crc::Crc::<u8>::new(&crc::CRC_8_SAE_J1850).checksum(&head);
        assert_eq!(frames[0].data()[..7], head);
        assert_eq!(frames[0].data()[7], crc);
        // Without a magnetometer, no 0x7A3.
        frames.clear();
        enc.encode(&ImuSample { mag_ut: None, ..s }, &mut frames);
        assert_eq!(frames.len(), 3);
        assert!(frames.iter().all(|f| f.id() != CanId::Standard(0x7A3)));
        // The decoder listens for it.
        let dec = DbcDecoder::shipped(false).unwrap();
        assert!(dec.filters().iter().any(|f| f.id == CanId::Standard(0x7A3)));
    }

    #[test]
    fn nine_axis_samples_round_trip_and_a_sample_without_mag_frame_has_none() {
        // Samples 7 and 8 have no magnetometer (no 0x7A3 frame): they still decode, with mag_ut None.
        let has_mag = |c: u64| !(7..=8).contains(&c);
        for fd in [false, true] {
            let enc = DbcEncoder::shipped(fd).unwrap();
            let mut dec = DbcDecoder::shipped(fd).unwrap();
            let mut frames = Vec::new();
            for c in 250..275u64 {
                let s = ImuSample {
                    mag_ut: has_mag(c % 256).then(|| mag_of(c)),
                    ..sample(c, 1.0)
                };
                enc.encode(&s, &mut frames);
            }
            let mut out = Vec::new();
            for f in &frames {
                dec.push_frame(f, &mut out);
            }
            assert_eq!(
                out.iter().map(|s| s.counter).collect::<Vec<_>>(),
                (250..275).collect::<Vec<_>>()
            );
            for s in &out {
                match (s.mag_ut, has_mag(s.counter % 256)) {
                    (Some(m), true) => {
                        let want = mag_of(s.counter);
                        assert!(
                            (0..3).all(|k| (m[k] - want[k]).abs() <= 0.005 + 1e-9),
                            "{m:?} vs {want:?}"
                        );
                    }
                    (None, false) => {}
                    (m, _) => panic!("fd {fd}: sample {} has mag {m:?}", s.counter),
                }
                assert!((s.gyro_dps[0] - 2.0).abs() < 1e-3);
            }
            let st = dec.stats();
            assert_eq!((st.incomplete_samples, st.gaps, st.crc_errors), (0, 0, 0), "fd {fd}");
        }
    }

    #[test]
    fn mag_frame_sent_last_or_corrupted() {
        // A unit that sends 0x7A3 after the motion frames: the first sample went out before the decoder
        // knew of a magnetometer, every later one waits for it.
        let enc = DbcEncoder::shipped(false).unwrap();
        let mut frames = Vec::new();
        for c in 0..6u64 {
            let mut f = Vec::new();
            let s = ImuSample {
                mag_ut: Some(mag_of(c)),
                ..sample(c, 0.5)
            };
            enc.encode(&s, &mut f);
            f.rotate_left(1);
            frames.extend(f);
        }
        // Sample 3's magnetometer frame corrupted: it is still a sample, without magnetometer.
        let mut bad = frames[3 * 4 + 3].data().to_vec();
        bad[0] ^= 0x01;
        frames[3 * 4 + 3] = Frame::new(frames[3 * 4 + 3].id(), &bad).unwrap();
        let mut dec = DbcDecoder::shipped(false).unwrap();
        let mut out = Vec::new();
        for f in &frames {
            dec.push_frame(f, &mut out);
        }
        assert_eq!(out.iter().map(|s| s.counter).collect::<Vec<_>>(), [0, 1, 2, 3, 4, 5]);
        let with: Vec<bool> = out.iter().map(|s| s.mag_ut.is_some()).collect();
        assert_eq!(with, [false, true, true, false, true, true]);
        assert!((out[4].mag_ut.unwrap()[1] - mag_of(4)[1]).abs() <= 0.005 + 1e-9);
        let st = dec.stats();
        assert_eq!((st.crc_errors, st.incomplete_samples, st.gaps), (1, 0, 0));
    }

    #[test]
    fn crc_mismatch_counter_gap_and_incomplete_samples_are_counted() {
        let enc = DbcEncoder::shipped(false).unwrap();
        let mut dec = DbcDecoder::shipped(false).unwrap();
        let mut frames = Vec::new();
        for c in 0..6 {
            enc.encode(&sample(c, 1.0), &mut frames);
        }
        // Sample 2: corrupt a payload bit of its second frame. Sample 4: drop all three frames.
        let mut bad = frames[7].data().to_vec();
        bad[1] ^= 0x04;
        frames[7] = Frame::new(frames[7].id(), &bad).unwrap();
        frames.drain(12..15);
        let mut out = Vec::new();
        for f in &frames {
            dec.push_frame(f, &mut out);
        }
        assert_eq!(out.iter().map(|s| s.counter).collect::<Vec<_>>(), [0, 1, 3, 5]);
        let st = dec.stats();
        assert_eq!(st.crc_errors, 1);
        assert_eq!(st.incomplete_samples, 1, "sample 2 lost a frame");
        assert_eq!((st.gaps, st.samples_missing), (2, 2));
        // Unknown ids and wrong lengths.
        dec.push_frame(&Frame::new(CanId::Standard(0x123), &[0; 8]).unwrap(), &mut out);
        dec.push_frame(&Frame::new(CanId::Standard(0x7A0), &[0; 7]).unwrap(), &mut out);
        dec.push_frame(&Frame::new(CanId::Extended(0x7A0), &[0; 8]).unwrap(), &mut out);
        let st = dec.stats();
        assert_eq!((st.unknown_frames, st.bad_frames), (2, 1));
    }

    #[test]
    fn thirty_thousand_samples_decode_back_in_order() {
        // Speed is measured by `ratectl bench can-record` (scripts/bench-can.sh), not in a unit test.
        let enc = DbcEncoder::shipped(false).unwrap();
        let mut frames = Vec::new();
        for c in 0..30_000 {
            enc.encode(&sample(c, 0.5), &mut frames);
        }
        let mut dec = DbcDecoder::shipped(false).unwrap();
        let mut out = Vec::with_capacity(30_000);
        for f in &frames {
            dec.push_frame(f, &mut out);
        }
        assert_eq!(
            out.iter().map(|s| s.counter).collect::<Vec<_>>(),
            (0..30_000).collect::<Vec<_>>()
        );
    }

    const TEST_DBC: &str = r#"VERSION ""

NS_ :

BS_:

BU_: X

BO_ 2147484160 Motion: 8 X
 SG_ Rate : 7|16@0- (0.01,0) [-327.68|327.67] "rad/s" X
 SG_ Acc : 23|16@0- (1,0) [-32768|32767] "mg" X
 SG_ Seq : 35|4@0+ (1,0) [0|15] "" X
 SG_ Odd : 36|3@1+ (1,0) [0|7] "" X
 SG_ Chk : 63|8@0+ (1,0) [0|255] "" X
"#;

    const TEST_MAP: &str = r#"
[gyro]
x = "Motion.Rate"
y = "-Motion.Rate"
z = "Motion.Rate"
[accel]
x = "Motion.Acc"
y = "Motion.Acc"
z = "Motion.Acc"
[counter]
signals = ["Motion.Seq"]
[crc]
algorithm = "CRC-8/AUTOSAR"
signal = "Motion.Chk"
"#;

    #[test]
    fn a_users_motorola_dbc_with_units_and_a_4_bit_counter() {
        // Extended id 0x200 (DBC ids carry bit 31 for extended); Rate 0x0064 = 100 × 0.01 rad/s = 1 rad/s;
        // Acc 0xFC18 = −1000 mg; Seq (MSB at bit 35 = byte 4 bit 3, 4 bits) = 9.
        let mut data = [0x00, 0x64, 0xFC, 0x18, 0x09, 0, 0, 0];
        data[7] = crc::Crc::<u8>::new(&crc::CRC_8_AUTOSAR).checksum(&data[..7]);
        let mut dec = DbcDecoder::from_strs(TEST_DBC, TEST_MAP).unwrap();
        let mut out = Vec::new();
        dec.push_frame(&Frame::new(CanId::Extended(0x200), &data).unwrap(), &mut out);
        let s = out[0];
        let dps = 180.0 / std::f64::consts::PI;
        assert!((s.gyro_dps[0] - dps).abs() < 1e-9 && (s.gyro_dps[1] + dps).abs() < 1e-9);
        assert!((s.accel_g[2] + 1.0).abs() < 1e-12);
        assert_eq!(s.counter, 9);
        // The 4-bit counter wraps at 16: 15 → 0 is no gap.
        let enc = DbcEncoder::from_strs(TEST_DBC, TEST_MAP).unwrap();
        let mut frames = Vec::new();
        for c in [10u64, 11, 12, 13, 14, 15, 16, 17] {
            enc.encode(&ImuSample { counter: c, ..s }, &mut frames);
        }
        for f in &frames {
            dec.push_frame(f, &mut out);
        }
        assert_eq!(
            out.iter().map(|s| s.counter).collect::<Vec<_>>(),
            [9, 10, 11, 12, 13, 14, 15, 16, 17]
        );
        assert_eq!(dec.stats().gaps, 0);
        // The encoder leaves the unmapped Odd bits (36..38, Intel) at zero and keeps the Seq nibble.
        assert_eq!(frames[0].data()[4], 10 & 0x0F);
    }

    fn err(dbc: &str, map: &str) -> String {
        DbcDecoder::from_strs(dbc, map).unwrap_err().to_string()
    }

    #[test]
    fn bad_dbc_and_bad_mappings_are_reported_by_name() {
        let e = err("BO_ 12 Broken: 8 X\n SG_ A : 0|8@1+ (1,0 [0|1] \"\" X\n", TEST_MAP);
        assert!(e.starts_with("DBC: not a valid DBC file"), "{e}");
        let e = err(TEST_DBC, &TEST_MAP.replace("Motion.Acc\"\ny", "Motion.Accel\"\ny"));
        assert!(
            e.starts_with("mapping: accel.x: `Motion.Accel`: message `Motion` has no signal `Accel`"),
            "{e}"
        );
        let e = err(TEST_DBC, &TEST_MAP.replace("-Motion.Rate", "Motor.Rate"));
        assert!(e.contains("gyro.y") && e.contains("no message `Motor`"), "{e}");
        let e = err(TEST_DBC, &TEST_MAP.replace("[gyro]", "[gyro]\nunit = \"furlong/s\""));
        assert!(e.contains("unknown unit `furlong/s`"), "{e}");
        let e = err(TEST_DBC, &TEST_MAP.replace("CRC-8/AUTOSAR", "CRC-9/NOPE"));
        assert!(
            e.contains("unknown algorithm `CRC-9/NOPE`") && e.contains("CRC-8/SAE-J1850"),
            "{e}"
        );
        let e = err(TEST_DBC, &TEST_MAP.replace("Motion.Chk", "Motion.Seq"));
        assert!(
            e.starts_with("DBC: CRC signal Motion.Seq") && e.contains("one whole byte"),
            "{e}"
        );
        let e = err(
            TEST_DBC,
            &TEST_MAP.replace("[counter]\nsignals = [\"Motion.Seq\"]", "[counter]\n"),
        );
        assert!(e.contains("[counter] needs `signal` or `signals`"), "{e}");
        let e = err(
            TEST_DBC,
            &format!(
                "{TEST_MAP}[mag]\nunit = \"furlong\"\nx = \"Motion.Acc\"\ny = \"Motion.Acc\"\nz = \"Motion.Acc\"\n"
            ),
        );
        assert!(e.contains("mag.x: unknown unit `furlong`") && e.contains("uT"), "{e}");
        let e = err(
            TEST_DBC,
            &format!("{TEST_MAP}[mag]\nx = \"Motion.Acc\"\ny = \"Motion.Mag\"\nz = \"Motion.Acc\"\n"),
        );
        assert!(e.contains("mag.y") && e.contains("no signal `Mag`"), "{e}");
        let e = err(TEST_DBC, &TEST_MAP.replace("[crc]", "[crc]\nbogus = 1"));
        assert!(e.starts_with("mapping: bad mapping") && e.contains("bogus"), "{e}");
    }

    #[test]
    fn files_are_named_in_errors() {
        let dir = tempfile::tempdir().unwrap();
        let dbc = dir.path().join("imu.dbc");
        let map = dir.path().join("imu.toml");
        std::fs::write(&dbc, TEST_DBC).unwrap();
        std::fs::write(&map, TEST_MAP.replace("Motion.Chk", "Motion.Crc")).unwrap();
        let e = DbcDecoder::from_files(&dbc, &map).unwrap_err().to_string();
        assert!(e.starts_with(&format!("{}: crc: `Motion.Crc`", map.display())), "{e}");
        let e = DbcDecoder::from_files(&dir.path().join("none.dbc"), &map)
            .unwrap_err()
            .to_string();
        assert!(e.contains("none.dbc: cannot read"), "{e}");
        std::fs::write(&map, TEST_MAP).unwrap();
        assert!(DbcDecoder::from_files(&dbc, &map).is_ok());
        // The shipped files on disk are the embedded ones.
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("dbc");
        assert!(DbcDecoder::from_files(&root.join("ratectl-imu.dbc"), &root.join("ratectl-imu.toml")).is_ok());
        assert!(DbcEncoder::from_files(&root.join("ratectl-imu.dbc"), &root.join("ratectl-imu-fd.toml")).is_ok());
    }
}
