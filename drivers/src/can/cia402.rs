//! The table as three CiA 402 servo drives on CAN, one CANopen node per gimbal axis (axis 1 = inner,
//! 2 = middle, 3 = outer): the protocol pieces both ends share (identifiers, object indices, the SDO,
//! PDO, heartbeat and EMCY codecs, statusword and controlword decoding, unit scaling) and
//! [`Cia402Table`], the controller's [`Table`] over them. The simulated nodes (the drive's state
//! machine) live in the simulator, `sim_table::cia402`.
//!
//! # What goes on the bus
//!
//! | COB-ID | direction | content |
//! |---|---|---|
//! | 0x000 | host → nodes | NMT: `[command, node]`, start 0x01, stop 0x02, pre-operational 0x80, reset 0x81 |
//! | 0x600 + node | host → node | SDO request, expedited only (≤ 4 bytes) |
//! | 0x580 + node | node → host | SDO response, or abort `0x80` with a 32-bit abort code |
//! | 0x180 + node | node → host | TPDO1: statusword u16, position actual 0x6064 i32, modes display 0x6061 i8 (7 bytes) |
//! | 0x280 + node | node → host | TPDO2: velocity actual 0x606C i32, acceleration actual 0x2001 i32 (8 bytes; a drive without 0x2001 sends 4 and the host differentiates the velocity) |
//! | 0x080 + node | node → host | EMCY: error code u16, error register 0x1001 u8, 5 manufacturer bytes (byte 3 = axis) |
//! | 0x700 + node | node → host | heartbeat: NMT state (0x00 boot-up, 0x04 stopped, 0x05 operational, 0x7F pre-operational) |
//! | 0x700 + host | host → nodes | the host's heartbeat, which the nodes consume (0x1016) |
//!
//! All multi-byte values are little-endian, as CANopen has them. Both TPDOs are sent by the node
//! every TPDO event time (0x1800:05, 0x1801:05, ms) while it is NMT operational.
//!
//! # Units
//!
//! Positions are increments (`counts_per_deg` per degree, per axis, default 10 000, so 1 increment
//! = 0.0001°), velocities increments per second, accelerations increments per second². With the
//! default a position fits an i32 many times over and 500 °/s is 5 000 000 inc/s. The position is
//! reported wrapped to (−180°, 180°], like the ACL table.
//!
//! # The Table mapping
//!
//! - interlock close: writes 0x6060 = 1 (profile position, holding its position) and walks the
//!   state machine to Operation enabled (shutdown 0x06, switch on 0x07, enable operation 0x0F);
//!   interlock open: shutdown (the drive brakes to rest) or, from Quick stop active, disable voltage.
//! - mode Position/Rate: 0x6060 = 1/3 with that mode's limits (0x6081 profile velocity, 0x6083/0x6084
//!   acceleration/deceleration), then enable operation; mode Off: disable operation (0x07, the drive
//!   brakes and stays Switched on). The rate-mode limits are kept by the driver and written when Rate
//!   mode is entered.
//! - position demand: 0x607A, then the new-set-point handshake (controlword bit 4 with bit 5 "change
//!   set immediately", wait for statusword bit 12, clear bit 4); rate demand: 0x60FF.
//! - watchdog: the nodes' consumer heartbeat time 0x1016:01 = host id << 16 | ms; a node that misses
//!   the host's heartbeat that long quick-stops to zero velocity and sends EMCY 0x8130.
//! - read state: from the latest TPDOs; interlock Close in Switched on and Operation enabled, Fault in
//!   Fault / Fault reaction active or when the node's heartbeat is lost (3 heartbeat periods without
//!   one, or a heartbeat that is not "operational"), else Open; mode from 0x6061 in Operation enabled,
//!   else Off.
//! - errors: EMCY messages, lost heartbeats and bus-off, each naming node and axis.

use std::collections::VecDeque;
use std::fmt;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use async_trait::async_trait;
use tokio::sync::oneshot;

use super::{Bus, CanId, CanRx, CanTx, Event, Frame};
use crate::error::{CanError, Error, Result};
use crate::table::{AxisSel, AxisState, Interlock, LimitMode, Mode, Table, AXIS_NAMES};

/// Function codes: the COB-ID of a node's message is the code plus the node id.
pub mod cob {
    pub const NMT: u16 = 0x000;
    pub const EMCY: u16 = 0x080;
    pub const TPDO1: u16 = 0x180;
    pub const TPDO2: u16 = 0x280;
    /// SDO server → client (responses).
    pub const SDO_TX: u16 = 0x580;
    /// SDO client → server (requests).
    pub const SDO_RX: u16 = 0x600;
    pub const HEARTBEAT: u16 = 0x700;
}

/// NMT command specifiers.
pub mod nmt {
    pub const START: u8 = 0x01;
    pub const STOP: u8 = 0x02;
    pub const PRE_OPERATIONAL: u8 = 0x80;
    pub const RESET_NODE: u8 = 0x81;
    pub const RESET_COMMUNICATION: u8 = 0x82;
}

/// Heartbeat state bytes.
pub mod hb {
    pub const BOOT_UP: u8 = 0x00;
    pub const STOPPED: u8 = 0x04;
    pub const OPERATIONAL: u8 = 0x05;
    pub const PRE_OPERATIONAL: u8 = 0x7F;

    pub fn name(state: u8) -> &'static str {
        match state {
            BOOT_UP => "boot-up",
            STOPPED => "stopped",
            OPERATIONAL => "operational",
            PRE_OPERATIONAL => "pre-operational",
            _ => "unknown",
        }
    }
}

/// Object dictionary indices (all at sub-index 0 unless noted).
pub mod obj {
    pub const DEVICE_TYPE: u16 = 0x1000;
    pub const ERROR_REGISTER: u16 = 0x1001;
    /// Sub 1: host node id << 16 | timeout ms.
    pub const CONSUMER_HEARTBEAT: u16 = 0x1016;
    pub const PRODUCER_HEARTBEAT: u16 = 0x1017;
    pub const TPDO1_COMM: u16 = 0x1800;
    pub const TPDO2_COMM: u16 = 0x1801;
    /// Sub-index of the TPDO event timer (ms) in 0x1800/0x1801.
    pub const EVENT_TIMER_SUB: u8 = 5;
    /// Manufacturer specific: acceleration actual, i32 inc/s².
    pub const ACCELERATION_ACTUAL: u16 = 0x2001;
    pub const ERROR_CODE: u16 = 0x603F;
    pub const CONTROLWORD: u16 = 0x6040;
    pub const STATUSWORD: u16 = 0x6041;
    pub const MODES_OF_OPERATION: u16 = 0x6060;
    pub const MODES_DISPLAY: u16 = 0x6061;
    pub const POSITION_ACTUAL: u16 = 0x6064;
    pub const VELOCITY_ACTUAL: u16 = 0x606C;
    pub const TARGET_POSITION: u16 = 0x607A;
    pub const PROFILE_VELOCITY: u16 = 0x6081;
    pub const PROFILE_ACCELERATION: u16 = 0x6083;
    pub const PROFILE_DECELERATION: u16 = 0x6084;
    pub const QUICK_STOP_DECELERATION: u16 = 0x6085;
    pub const TARGET_VELOCITY: u16 = 0x60FF;
}

/// 0x1000 of a CiA 402 servo drive: profile 402 in the low word, "servo drive" (bit 1) in the high word.
pub const DEVICE_TYPE_402: u32 = 0x0002_0192;

/// Modes of operation (0x6060).
pub mod op_mode {
    pub const PROFILE_POSITION: i8 = 1;
    pub const PROFILE_VELOCITY: i8 = 3;
}

/// Controlword (0x6040) commands and bits.
pub mod cw {
    pub const SHUTDOWN: u16 = 0x06;
    pub const SWITCH_ON: u16 = 0x07;
    pub const DISABLE_OPERATION: u16 = 0x07;
    pub const ENABLE_OPERATION: u16 = 0x0F;
    pub const DISABLE_VOLTAGE: u16 = 0x00;
    pub const QUICK_STOP: u16 = 0x02;
    /// Fault reset acts on the rising edge of this bit.
    pub const FAULT_RESET: u16 = 0x80;
    /// Profile position: a rising edge takes the target position 0x607A.
    pub const NEW_SET_POINT: u16 = 0x10;
    /// Profile position: the new set point replaces the current one at once.
    pub const CHANGE_SET_IMMEDIATELY: u16 = 0x20;
    pub const HALT: u16 = 0x100;
}

/// Statusword (0x6041) bits.
pub mod sw {
    pub const READY_TO_SWITCH_ON: u16 = 0x01;
    pub const SWITCHED_ON: u16 = 0x02;
    pub const OPERATION_ENABLED: u16 = 0x04;
    pub const FAULT: u16 = 0x08;
    pub const VOLTAGE_ENABLED: u16 = 0x10;
    /// Set while quick stop is NOT active.
    pub const QUICK_STOP: u16 = 0x20;
    pub const SWITCH_ON_DISABLED: u16 = 0x40;
    pub const WARNING: u16 = 0x80;
    pub const REMOTE: u16 = 0x200;
    /// Position reached (profile position), velocity reached (profile velocity), or halted.
    pub const TARGET_REACHED: u16 = 0x400;
    /// Profile position: set-point acknowledge. Profile velocity: speed is zero.
    pub const SET_POINT_ACK: u16 = 0x1000;
}

/// EMCY error codes used here.
pub mod emcy {
    pub const NO_ERROR: u16 = 0x0000;
    /// The drive's enable chain opened under it (the simulator's interlock fault).
    pub const ENABLE_LOST: u16 = 0x5400;
    pub const COMMUNICATION: u16 = 0x8100;
    /// Heartbeat (or life guard) error.
    pub const HEARTBEAT: u16 = 0x8130;
    pub const BUS_OFF: u16 = 0x8140;
    /// Following error: the axis could not track its demand (the simulator's axis trip).
    pub const FOLLOWING_ERROR: u16 = 0x8611;

    /// What an error code means, by the CiA 301/402 tables (the specific codes above, else the class).
    pub fn text(code: u16) -> &'static str {
        match code {
            NO_ERROR => "error reset or no error",
            ENABLE_LOST => "device hardware: power section enable lost",
            COMMUNICATION => "communication error",
            HEARTBEAT => "heartbeat error",
            BUS_OFF => "CAN bus-off",
            FOLLOWING_ERROR => "following error",
            _ => match code >> 12 {
                0x1 => "generic error",
                0x2 => "current",
                0x3 => "voltage",
                0x4 => "temperature",
                0x5 => "device hardware",
                0x6 => "device software",
                0x7 => "additional modules",
                0x8 => "monitoring",
                0x9 => "external error",
                _ if code >> 8 == 0xFF => "device specific",
                _ => "additional functions",
            },
        }
    }
}

/// SDO abort codes (CiA 301).
pub mod abort {
    pub const TIMEOUT: u32 = 0x0504_0000;
    pub const COMMAND_SPECIFIER: u32 = 0x0504_0001;
    pub const READ_ONLY: u32 = 0x0601_0002;
    pub const NO_OBJECT: u32 = 0x0602_0000;
    pub const LENGTH_MISMATCH: u32 = 0x0607_0010;
    pub const NO_SUBINDEX: u32 = 0x0609_0011;
    pub const VALUE_RANGE: u32 = 0x0609_0030;
    pub const VALUE_TOO_HIGH: u32 = 0x0609_0031;
    pub const GENERAL: u32 = 0x0800_0000;
    pub const DEVICE_STATE: u32 = 0x0800_0022;

    pub fn text(code: u32) -> &'static str {
        match code {
            TIMEOUT => "SDO protocol timed out",
            COMMAND_SPECIFIER => "command specifier not valid or unknown (only expedited transfers are served)",
            READ_ONLY => "attempt to write a read-only object",
            NO_OBJECT => "object does not exist in the object dictionary",
            LENGTH_MISMATCH => "data type does not match, length of service parameter does not match",
            NO_SUBINDEX => "sub-index does not exist",
            VALUE_RANGE => "value range of parameter exceeded",
            VALUE_TOO_HIGH => "value of parameter written too high",
            GENERAL => "general error",
            DEVICE_STATE => "data cannot be transferred or stored because of the present device state",
            _ => "unknown abort code",
        }
    }
}

/// The CiA 402 drive states, as the statusword shows them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DriveState {
    NotReadyToSwitchOn,
    SwitchOnDisabled,
    ReadyToSwitchOn,
    SwitchedOn,
    OperationEnabled,
    QuickStopActive,
    FaultReactionActive,
    Fault,
}

impl DriveState {
    /// Decodes the state bits (0–3, 5, 6) of a statusword by the CiA 402 table.
    pub fn from_statusword(s: u16) -> Self {
        match (s & 0x4F, s & 0x6F) {
            (_, 0x21) => DriveState::ReadyToSwitchOn,
            (_, 0x23) => DriveState::SwitchedOn,
            (_, 0x27) => DriveState::OperationEnabled,
            (_, 0x07) => DriveState::QuickStopActive,
            (0x40, _) => DriveState::SwitchOnDisabled,
            (0x0F, _) => DriveState::FaultReactionActive,
            (0x08, _) => DriveState::Fault,
            // 0x00 and the combinations the table leaves undefined.
            _ => DriveState::NotReadyToSwitchOn,
        }
    }

    /// The state bits of the statusword for this state (bits 0–3, 5, 6).
    pub fn statusword_bits(self) -> u16 {
        match self {
            DriveState::NotReadyToSwitchOn => 0x00,
            DriveState::SwitchOnDisabled => 0x40,
            DriveState::ReadyToSwitchOn => 0x21,
            DriveState::SwitchedOn => 0x23,
            DriveState::OperationEnabled => 0x27,
            DriveState::QuickStopActive => 0x07,
            DriveState::FaultReactionActive => 0x0F,
            DriveState::Fault => 0x08,
        }
    }
}

impl fmt::Display for DriveState {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            DriveState::NotReadyToSwitchOn => "Not ready to switch on",
            DriveState::SwitchOnDisabled => "Switch on disabled",
            DriveState::ReadyToSwitchOn => "Ready to switch on",
            DriveState::SwitchedOn => "Switched on",
            DriveState::OperationEnabled => "Operation enabled",
            DriveState::QuickStopActive => "Quick stop active",
            DriveState::FaultReactionActive => "Fault reaction active",
            DriveState::Fault => "Fault",
        })
    }
}

/// The device control command in controlword bits 0–3 (fault reset, the edge of bit 7, is separate).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Command {
    Shutdown,
    /// Switch on, which is also disable operation.
    SwitchOn,
    EnableOperation,
    DisableVoltage,
    QuickStop,
}

impl Command {
    /// Decodes bits 0–3 by the CiA 402 command table; every value is one command.
    pub fn decode(controlword: u16) -> Self {
        if controlword & 0x02 == 0 {
            Command::DisableVoltage
        } else if controlword & 0x04 == 0 {
            Command::QuickStop
        } else if controlword & 0x01 == 0 {
            Command::Shutdown
        } else if controlword & 0x08 == 0 {
            Command::SwitchOn
        } else {
            Command::EnableOperation
        }
    }
}

/// 1 to 4 data bytes of an expedited SDO transfer.
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct SdoData {
    bytes: [u8; 4],
    len: u8,
}

impl fmt::Debug for SdoData {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:02X?}", self.as_slice())
    }
}

impl SdoData {
    /// `None` unless 1 to 4 bytes.
    pub fn new(data: &[u8]) -> Option<Self> {
        if !(1..=4).contains(&data.len()) {
            return None;
        }
        let mut bytes = [0; 4];
        bytes[..data.len()].copy_from_slice(data);
        Some(SdoData {
            bytes,
            len: data.len() as u8,
        })
    }
    pub fn u8(v: u8) -> Self {
        SdoData {
            bytes: [v, 0, 0, 0],
            len: 1,
        }
    }
    pub fn i8(v: i8) -> Self {
        Self::u8(v as u8)
    }
    pub fn u16(v: u16) -> Self {
        let b = v.to_le_bytes();
        SdoData {
            bytes: [b[0], b[1], 0, 0],
            len: 2,
        }
    }
    pub fn u32(v: u32) -> Self {
        SdoData {
            bytes: v.to_le_bytes(),
            len: 4,
        }
    }
    pub fn i32(v: i32) -> Self {
        Self::u32(v as u32)
    }
    pub fn as_slice(&self) -> &[u8] {
        &self.bytes[..usize::from(self.len)]
    }
    pub fn len(&self) -> usize {
        usize::from(self.len)
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    /// The value zero-extended.
    pub fn to_u32(&self) -> u32 {
        u32::from_le_bytes(self.bytes)
    }
    /// The value sign-extended from its length.
    pub fn to_i32(&self) -> i32 {
        let shift = 32 - 8 * u32::from(self.len);
        ((self.to_u32() << shift) as i32) >> shift
    }
}

/// An SDO request (client → server), expedited transfers only.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SdoRequest {
    Upload { index: u16, sub: u8 },
    Download { index: u16, sub: u8, data: SdoData },
}

/// An SDO response (server → client).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SdoResponse {
    Uploaded { index: u16, sub: u8, data: SdoData },
    Downloaded { index: u16, sub: u8 },
    Abort { index: u16, sub: u8, code: u32 },
}

/// A request a server refuses: answer with [`SdoResponse::Abort`] carrying these.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SdoReject {
    pub index: u16,
    pub sub: u8,
    pub code: u32,
}

fn sdo_frame(base: u16, node: u8, cmd: u8, index: u16, sub: u8, data: [u8; 4]) -> Frame {
    let i = index.to_le_bytes();
    let d = [cmd, i[0], i[1], sub, data[0], data[1], data[2], data[3]];
    Frame::new(CanId::Standard(base + u16::from(node)), &d).expect("8 bytes fit a classical frame")
}

fn address(d: &[u8]) -> (u16, u8) {
    (u16::from_le_bytes([d[1], d[2]]), d[3])
}

/// Expedited download/upload-response command byte: `base` with n (bytes unused) and e = s = 1.
fn expedited_cmd(base: u8, data: &SdoData) -> u8 {
    base | ((4 - data.len) << 2) | 0x03
}

/// The data of an expedited transfer's 8-byte frame: its size from n when s is set, else all 4 bytes.
fn expedited_data(d: &[u8]) -> SdoData {
    let len = if d[0] & 0x01 != 0 {
        4 - usize::from((d[0] >> 2) & 0x03)
    } else {
        4
    };
    SdoData::new(&d[4..4 + len]).expect("1..=4 bytes")
}

impl SdoRequest {
    pub fn address(&self) -> (u16, u8) {
        match *self {
            SdoRequest::Upload { index, sub } | SdoRequest::Download { index, sub, .. } => (index, sub),
        }
    }

    /// The frame to node `node` (COB-ID 0x600 + node).
    pub fn encode(&self, node: u8) -> Frame {
        match *self {
            SdoRequest::Upload { index, sub } => sdo_frame(cob::SDO_RX, node, 0x40, index, sub, [0; 4]),
            SdoRequest::Download { index, sub, data } => {
                sdo_frame(cob::SDO_RX, node, expedited_cmd(0x20, &data), index, sub, data.bytes)
            }
        }
    }

    /// Decodes a request's 8 data bytes; what a server cannot serve comes back as the abort to send.
    pub fn decode(d: &[u8]) -> std::result::Result<Self, SdoReject> {
        let reject = |code| {
            let (index, sub) = if d.len() >= 4 { address(d) } else { (0, 0) };
            SdoReject { index, sub, code }
        };
        if d.len() != 8 {
            return Err(reject(abort::COMMAND_SPECIFIER));
        }
        let (index, sub) = address(d);
        match d[0] >> 5 {
            // Initiate download: only expedited (e = 1).
            1 if d[0] & 0x02 != 0 => Ok(SdoRequest::Download {
                index,
                sub,
                data: expedited_data(d),
            }),
            2 => Ok(SdoRequest::Upload { index, sub }),
            _ => Err(reject(abort::COMMAND_SPECIFIER)),
        }
    }
}

impl SdoResponse {
    pub fn address(&self) -> (u16, u8) {
        match *self {
            SdoResponse::Uploaded { index, sub, .. }
            | SdoResponse::Downloaded { index, sub }
            | SdoResponse::Abort { index, sub, .. } => (index, sub),
        }
    }

    /// The frame from node `node` (COB-ID 0x580 + node).
    pub fn encode(&self, node: u8) -> Frame {
        match *self {
            SdoResponse::Uploaded { index, sub, data } => {
                sdo_frame(cob::SDO_TX, node, expedited_cmd(0x40, &data), index, sub, data.bytes)
            }
            SdoResponse::Downloaded { index, sub } => sdo_frame(cob::SDO_TX, node, 0x60, index, sub, [0; 4]),
            SdoResponse::Abort { index, sub, code } => {
                sdo_frame(cob::SDO_TX, node, 0x80, index, sub, code.to_le_bytes())
            }
        }
    }

    /// Decodes a response's 8 data bytes.
    pub fn decode(d: &[u8]) -> std::result::Result<Self, String> {
        if d.len() != 8 {
            return Err(format!("an SDO response has 8 bytes, got {}", d.len()));
        }
        let (index, sub) = address(d);
        match d[0] {
            0x80 => Ok(SdoResponse::Abort {
                index,
                sub,
                code: u32::from_le_bytes([d[4], d[5], d[6], d[7]]),
            }),
            0x60 => Ok(SdoResponse::Downloaded { index, sub }),
            c if c >> 5 == 2 && c & 0x02 != 0 => Ok(SdoResponse::Uploaded {
                index,
                sub,
                data: expedited_data(d),
            }),
            c if c >> 5 == 2 => Err(format!(
                "segmented SDO upload of {index:04X}:{sub:02X} is not supported (only expedited)"
            )),
            c => Err(format!(
                "unknown SDO response command byte {c:#04x} for {index:04X}:{sub:02X}"
            )),
        }
    }
}

/// TPDO1: statusword, position actual (inc), modes of operation display.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tpdo1 {
    pub statusword: u16,
    pub position_inc: i32,
    pub mode_display: i8,
}

impl Tpdo1 {
    pub const LEN: usize = 7;

    pub fn encode(&self, node: u8) -> Frame {
        let mut d = [0u8; Self::LEN];
        d[..2].copy_from_slice(&self.statusword.to_le_bytes());
        d[2..6].copy_from_slice(&self.position_inc.to_le_bytes());
        d[6] = self.mode_display as u8;
        Frame::new(CanId::Standard(cob::TPDO1 + u16::from(node)), &d).expect("7 bytes")
    }

    pub fn decode(d: &[u8]) -> Option<Self> {
        (d.len() == Self::LEN).then(|| Tpdo1 {
            statusword: u16::from_le_bytes([d[0], d[1]]),
            position_inc: i32::from_le_bytes([d[2], d[3], d[4], d[5]]),
            mode_display: d[6] as i8,
        })
    }
}

/// TPDO2: velocity actual (inc/s) and, where the drive has it, acceleration actual (inc/s²).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tpdo2 {
    pub velocity_inc_s: i32,
    pub accel_inc_s2: Option<i32>,
}

impl Tpdo2 {
    pub fn encode(&self, node: u8) -> Frame {
        let mut d = [0u8; 8];
        d[..4].copy_from_slice(&self.velocity_inc_s.to_le_bytes());
        let len = match self.accel_inc_s2 {
            Some(a) => {
                d[4..].copy_from_slice(&a.to_le_bytes());
                8
            }
            None => 4,
        };
        Frame::new(CanId::Standard(cob::TPDO2 + u16::from(node)), &d[..len]).expect("8 bytes")
    }

    pub fn decode(d: &[u8]) -> Option<Self> {
        let i = |k: usize| i32::from_le_bytes([d[k], d[k + 1], d[k + 2], d[k + 3]]);
        match d.len() {
            4 => Some(Tpdo2 {
                velocity_inc_s: i(0),
                accel_inc_s2: None,
            }),
            8 => Some(Tpdo2 {
                velocity_inc_s: i(0),
                accel_inc_s2: Some(i(4)),
            }),
            _ => None,
        }
    }
}

/// An emergency message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Emcy {
    pub code: u16,
    pub register: u8,
    pub data: [u8; 5],
}

impl Emcy {
    pub fn encode(&self, node: u8) -> Frame {
        let c = self.code.to_le_bytes();
        let d = self.data;
        Frame::new(
            CanId::Standard(cob::EMCY + u16::from(node)),
            &[c[0], c[1], self.register, d[0], d[1], d[2], d[3], d[4]],
        )
        .expect("8 bytes")
    }

    pub fn decode(d: &[u8]) -> Option<Self> {
        (d.len() == 8).then(|| Emcy {
            code: u16::from_le_bytes([d[0], d[1]]),
            register: d[2],
            data: [d[3], d[4], d[5], d[6], d[7]],
        })
    }
}

/// A heartbeat (or boot-up, state 0) of node `node`.
pub fn heartbeat_frame(node: u8, state: u8) -> Frame {
    Frame::new(CanId::Standard(cob::HEARTBEAT + u16::from(node)), &[state]).expect("1 byte")
}

/// An NMT command to `node` (0 = all nodes).
pub fn nmt_frame(command: u8, node: u8) -> Frame {
    Frame::new(CanId::Standard(cob::NMT), &[command, node]).expect("2 bytes")
}

/// What the controller receives from its drives: their EMCY, TPDO1, TPDO2, SDO replies and heartbeats.
pub fn host_filters(config: &Cia402Config) -> Vec<crate::can::Filter> {
    config
        .nodes
        .iter()
        .flat_map(|&n| {
            [cob::EMCY, cob::TPDO1, cob::TPDO2, cob::SDO_TX, cob::HEARTBEAT]
                .map(|f| crate::can::Filter::exact(CanId::Standard(f + u16::from(n))))
        })
        .collect()
}

/// What a drive (the simulator's) receives: NMT, its SDO requests, and every heartbeat (the host's id is
/// only known once 0x1016 is written).
pub fn node_filters(nodes: &[u8; 3]) -> Vec<crate::can::Filter> {
    let mut f = vec![crate::can::Filter::exact(CanId::Standard(cob::NMT))];
    f.extend(
        nodes
            .iter()
            .map(|&n| crate::can::Filter::exact(CanId::Standard(cob::SDO_RX + u16::from(n)))),
    );
    f.push(crate::can::Filter {
        id: CanId::Standard(cob::HEARTBEAT),
        mask: 0x780,
    });
    f
}

/// Splits a standard identifier into (function code, node id) for the node-addressed messages.
pub fn split_cob_id(id: CanId) -> Option<(u16, u8)> {
    match id {
        CanId::Standard(raw) if raw != cob::NMT => Some((raw & 0x780, (raw & 0x7F) as u8)),
        _ => None,
    }
}

/// A value in increments: `counts_per_deg · value`, rounded, checked to fit an i32.
pub fn to_inc(what: &str, value: f64, counts_per_deg: f64) -> Result<i32> {
    let inc = (value * counts_per_deg).round();
    if inc.is_finite() && inc >= f64::from(i32::MIN) && inc <= f64::from(i32::MAX) {
        Ok(inc as i32)
    } else {
        Err(Error::InvalidArgument(format!(
            "{what} {value} is {inc} increments at {counts_per_deg} inc/deg, beyond the 32-bit range"
        )))
    }
}

/// A non-negative value (a speed or acceleration limit) in increments, checked to fit a u32.
pub fn to_inc_u32(what: &str, value: f64, counts_per_deg: f64) -> Result<u32> {
    let inc = (value * counts_per_deg).round();
    if inc.is_finite() && inc >= 0.0 && inc <= f64::from(u32::MAX) {
        Ok(inc as u32)
    } else {
        Err(Error::InvalidArgument(format!(
            "{what} {value} is {inc} increments at {counts_per_deg} inc/deg, outside 0..=u32::MAX"
        )))
    }
}

/// Settings of the CiA 402 table, from the query parameters of `cia402+can://IFACE?...`.
#[derive(Debug, Clone, PartialEq)]
pub struct Cia402Config {
    /// Node ids of axis 1 (inner), 2 (middle), 3 (outer): `nodes=1,2,3`.
    pub nodes: [u8; 3],
    /// Increments per degree of each axis: `counts_per_deg=10000` (all) or `=10000,10000,36000`.
    pub counts_per_deg: [f64; 3],
    /// The host's own node id, which its heartbeat (0x700 + id) carries: `host=127`.
    pub host_node_id: u8,
    /// Host heartbeat period: `heartbeat_ms=100`.
    pub heartbeat_ms: u16,
    /// How long the nodes wait for the host's heartbeat before quick-stopping (0x1016), until the
    /// controller sets its watchdog: `heartbeat_timeout_ms=`; `None` is 3 × `heartbeat_ms`.
    pub heartbeat_timeout_ms: Option<u16>,
    /// The nodes' heartbeat period (0x1017); 3 periods without one is a lost node: `node_heartbeat_ms=100`.
    pub node_heartbeat_ms: u16,
    /// The nodes' TPDO period (0x1800:05, 0x1801:05): `tpdo_ms=10`.
    pub tpdo_period_ms: u16,
    /// How long an SDO request waits for its answer: `sdo_timeout_ms=500`.
    pub sdo_timeout: Duration,
}

impl Default for Cia402Config {
    fn default() -> Self {
        Cia402Config {
            nodes: [1, 2, 3],
            counts_per_deg: [10_000.0; 3],
            // The highest node id, so the drives can take the low ones.
            host_node_id: 0x7F,
            heartbeat_ms: 100,
            heartbeat_timeout_ms: None,
            node_heartbeat_ms: 100,
            tpdo_period_ms: 10,
            sdo_timeout: Duration::from_millis(500),
        }
    }
}

fn parse_int<T: TryFrom<u64>>(
    key: &str,
    s: &str,
    range: std::ops::RangeInclusive<u64>,
) -> std::result::Result<T, String> {
    let s = s.trim();
    let v = match s.strip_prefix("0x").or_else(|| s.strip_prefix("0X")) {
        Some(h) => u64::from_str_radix(h, 16),
        None => s.parse(),
    }
    .map_err(|_| format!("{key}: `{s}` is not a whole number"))?;
    if !range.contains(&v) {
        return Err(format!("{key}: {v} is outside {}..={}", range.start(), range.end()));
    }
    T::try_from(v).map_err(|_| format!("{key}: {v} out of range"))
}

impl Cia402Config {
    /// The consumer heartbeat time the nodes get at open.
    pub fn consumer_timeout_ms(&self) -> u16 {
        self.heartbeat_timeout_ms
            .unwrap_or_else(|| self.heartbeat_ms.saturating_mul(3))
    }

    /// Sets one URI query parameter; the error names the parameter and what is wrong with it.
    /// Call [`Cia402Config::validate`] once all are set.
    pub fn set(&mut self, key: &str, value: &str) -> std::result::Result<(), String> {
        let ms = |v: &str| parse_int::<u16>(key, v, 1..=65_535);
        match key {
            "nodes" => {
                let ids: Vec<u8> = value
                    .split(',')
                    .map(|s| parse_int::<u8>(key, s, 1..=127))
                    .collect::<std::result::Result<_, _>>()?;
                self.nodes = ids
                    .try_into()
                    .map_err(|v: Vec<u8>| format!("nodes: expected 3 node ids (axes 1,2,3), got {}", v.len()))?;
            }
            "counts_per_deg" => {
                let v: Vec<f64> = value
                    .split(',')
                    .map(|s| {
                        s.trim()
                            .parse::<f64>()
                            .ok()
                            .filter(|c| c.is_finite() && *c > 0.0)
                            .ok_or_else(|| format!("counts_per_deg: `{}` is not a positive number", s.trim()))
                    })
                    .collect::<std::result::Result<_, _>>()?;
                self.counts_per_deg = match v[..] {
                    [c] => [c; 3],
                    [a, b, c] => [a, b, c],
                    _ => return Err(format!("counts_per_deg: expected 1 or 3 values, got {}", v.len())),
                };
            }
            "host" | "host_node_id" => self.host_node_id = parse_int(key, value, 1..=127)?,
            "heartbeat_ms" => self.heartbeat_ms = ms(value)?,
            "heartbeat_timeout_ms" => self.heartbeat_timeout_ms = Some(ms(value)?),
            "node_heartbeat_ms" => self.node_heartbeat_ms = ms(value)?,
            "tpdo_ms" | "tpdo_period_ms" => self.tpdo_period_ms = ms(value)?,
            "sdo_timeout_ms" => self.sdo_timeout = Duration::from_millis(parse_int(key, value, 1..=60_000)?),
            _ => {
                return Err(format!(
                    "unknown parameter `{key}` (expected nodes, counts_per_deg, host, heartbeat_ms, \
                     heartbeat_timeout_ms, node_heartbeat_ms, tpdo_ms or sdo_timeout_ms)"
                ))
            }
        }
        // The settings as a whole are checked by `validate` (open calls it): one parameter may only make
        // sense with a later one, such as `host=1&nodes=2,3,4`.
        Ok(())
    }

    /// Checks the settings fit together: distinct node ids, the host's not among them, a position of
    /// 180° fitting an i32, the consumer timeout above the host heartbeat period.
    pub fn validate(&self) -> std::result::Result<(), String> {
        for (i, &n) in self.nodes.iter().enumerate() {
            if !(1..=127).contains(&n) {
                return Err(format!("nodes: node id {n} of axis {} is outside 1..=127", i + 1));
            }
            if self.nodes[..i].contains(&n) {
                return Err(format!("nodes: node id {n} is given twice"));
            }
            if n == self.host_node_id {
                return Err(format!("nodes: node id {n} is the host's own id (host={n})"));
            }
        }
        for (i, &c) in self.counts_per_deg.iter().enumerate() {
            if !(c.is_finite() && c > 0.0 && c * 360.0 <= f64::from(i32::MAX)) {
                return Err(format!(
                    "counts_per_deg: {c} for axis {} must be positive and at most {} (360° in an i32)",
                    i + 1,
                    f64::from(i32::MAX) / 360.0
                ));
            }
        }
        if self.consumer_timeout_ms() <= self.heartbeat_ms {
            return Err(format!(
                "heartbeat_timeout_ms {} must be longer than heartbeat_ms {}",
                self.consumer_timeout_ms(),
                self.heartbeat_ms
            ));
        }
        Ok(())
    }
}

/// What the receive task knows of one node.
#[derive(Debug, Default)]
struct NodeView {
    tpdo1: Option<Tpdo1>,
    velocity_inc_s: i32,
    accel_inc_s2: f64,
    /// The previous TPDO2 without acceleration, to differentiate.
    prev_velocity: Option<(Instant, i32)>,
    /// Heartbeat monitoring starts once open has configured the node.
    monitored: bool,
    last_heartbeat: Option<Instant>,
    heartbeat_state: Option<u8>,
    /// Latched: heartbeat lost, or the node left operational; cleared by reset_faults.
    lost: Option<String>,
}

struct Pending {
    node: u8,
    index: u16,
    sub: u8,
    reply: oneshot::Sender<SdoResponse>,
}

#[derive(Default)]
struct Shared {
    nodes: [NodeView; 3],
    errors: VecDeque<(u16, String)>,
    pending: Option<Pending>,
    bus_off: Option<String>,
    /// The receive error that ended the receive task: the cause of every later failure.
    closed: Option<Arc<Error>>,
    counters: Cia402Counters,
    /// When heartbeats were last checked: a longer gap is this task not running (a starved machine),
    /// not the nodes' silence, whose heartbeats waited in the socket meanwhile.
    last_check: Option<Instant>,
}

/// How many frames and events the receive task could not use.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Cia402Counters {
    /// Error frames the bus reported (bus-off included).
    pub error_frames: u64,
    /// Frames from our nodes with the wrong length or an undecodable SDO response.
    pub bad_frames: u64,
    /// Frames of other nodes or unknown identifiers.
    pub other_frames: u64,
}

/// How many errors the queue keeps; older ones are dropped (the newest matter).
const ERROR_QUEUE_LEN: usize = 32;
/// Node heartbeat periods without a heartbeat before the node counts as lost.
const LOST_AFTER_PERIODS: u32 = 3;

fn lock(m: &Mutex<Shared>) -> MutexGuard<'_, Shared> {
    // A panic elsewhere cannot leave these plain values inconsistent: keep going.
    m.lock().unwrap_or_else(|e| e.into_inner())
}

fn who(nodes: &[u8; 3], i: usize) -> String {
    format!("node {} (axis {}, {})", nodes[i], i + 1, AXIS_NAMES[i])
}

impl Shared {
    fn push_error(&mut self, code: u16, text: String) {
        tracing::warn!(code, %text, "CiA 402");
        if self.errors.len() == ERROR_QUEUE_LEN {
            self.errors.pop_front();
        }
        self.errors.push_back((code, text));
    }

    fn handle(&mut self, ev: Event, nodes: &[u8; 3], tpdo_period_s: f64, now: Instant) {
        let f = match ev {
            Event::Frame(f) => f,
            Event::Error { description, bus_off } => {
                self.counters.error_frames += 1;
                if bus_off && self.bus_off.is_none() {
                    self.push_error(emcy::BUS_OFF, format!("CAN bus-off: {description}"));
                    self.bus_off = Some(description);
                }
                return;
            }
            Event::Ignored => return,
        };
        // A frame arrived: the controller is back on the bus.
        self.bus_off = None;
        let Some((func, node)) = split_cob_id(f.id()) else {
            self.counters.other_frames += 1;
            return;
        };
        let Some(i) = nodes.iter().position(|&n| n == node) else {
            self.counters.other_frames += 1;
            return;
        };
        let d = f.data();
        match func {
            cob::SDO_TX => match SdoResponse::decode(d) {
                Ok(r) => {
                    let addr = r.address();
                    let matches = self.pending.as_ref().is_some_and(|p| {
                        p.node == node && ((p.index, p.sub) == addr || matches!(r, SdoResponse::Abort { .. }))
                    });
                    if matches {
                        if let Some(p) = self.pending.take() {
                            let _ = p.reply.send(r);
                        }
                    } else {
                        self.counters.other_frames += 1;
                    }
                }
                Err(e) => {
                    self.counters.bad_frames += 1;
                    tracing::debug!("{}: {e}", who(nodes, i));
                }
            },
            cob::TPDO1 => match Tpdo1::decode(d) {
                Some(t) => self.nodes[i].tpdo1 = Some(t),
                None => self.counters.bad_frames += 1,
            },
            cob::TPDO2 => match Tpdo2::decode(d) {
                Some(t) => {
                    let n = &mut self.nodes[i];
                    n.accel_inc_s2 = match t.accel_inc_s2 {
                        Some(a) => f64::from(a),
                        None => n.prev_velocity.map_or(0.0, |(_, v)| {
                            (f64::from(t.velocity_inc_s) - f64::from(v)) / tpdo_period_s
                        }),
                    };
                    n.prev_velocity = Some((now, t.velocity_inc_s));
                    n.velocity_inc_s = t.velocity_inc_s;
                }
                None => self.counters.bad_frames += 1,
            },
            cob::HEARTBEAT if d.len() == 1 => {
                let n = &mut self.nodes[i];
                n.last_heartbeat = Some(now);
                n.heartbeat_state = Some(d[0]);
                if n.monitored && d[0] != hb::OPERATIONAL && n.lost.is_none() {
                    let why = if d[0] == hb::BOOT_UP {
                        format!("{} rebooted (boot-up message)", who(nodes, i))
                    } else {
                        format!(
                            "{} left NMT operational (heartbeat says {})",
                            who(nodes, i),
                            hb::name(d[0])
                        )
                    };
                    n.lost = Some(why.clone());
                    self.push_error(emcy::COMMUNICATION, why);
                }
            }
            cob::EMCY => match Emcy::decode(d) {
                Some(e) if e.code != emcy::NO_ERROR => self.push_error(
                    e.code,
                    format!(
                        "{}: EMCY {:#06x} {}, error register {:#04x}",
                        who(nodes, i),
                        e.code,
                        emcy::text(e.code),
                        e.register
                    ),
                ),
                Some(_) => {}
                None => self.counters.bad_frames += 1,
            },
            cob::HEARTBEAT => self.counters.bad_frames += 1,
            _ => self.counters.other_frames += 1,
        }
    }

    fn check_heartbeats(&mut self, nodes: &[u8; 3], timeout: Duration, now: Instant) {
        if let Some(prev) = self.last_check.replace(now) {
            let gap = now.saturating_duration_since(prev);
            if gap > (timeout / 6).max(Duration::from_millis(50)) {
                for t in self.nodes.iter_mut().filter_map(|n| n.last_heartbeat.as_mut()) {
                    *t = (*t + gap).min(now);
                }
            }
        }
        for i in 0..3 {
            let n = &mut self.nodes[i];
            let silent = n
                .last_heartbeat
                .is_none_or(|t| now.saturating_duration_since(t) > timeout);
            if n.monitored && n.lost.is_none() && silent {
                let why = format!(
                    "{}: heartbeat lost (none for {} ms)",
                    who(nodes, i),
                    timeout.as_millis()
                );
                n.lost = Some(why.clone());
                self.push_error(emcy::HEARTBEAT, why);
            }
        }
    }
}

/// The table as three CiA 402 drives. [`Cia402Table::open`] configures them and starts a task that
/// receives their frames and sends the host heartbeat; dropping the table stops that task, so the
/// nodes quick-stop once their heartbeat consumer times out.
pub struct Cia402Table {
    tx: Arc<dyn CanTx>,
    shared: Arc<Mutex<Shared>>,
    task: tokio::task::JoinHandle<()>,
    config: Cia402Config,
    /// Last controlword written per node, for the fault-reset edge.
    controlword: [u16; 3],
    /// Last 0x6060 written (or read at open) per node.
    op_mode: [i8; 3],
    /// Limits the controller set, per limit set (0 position, 1 rate) and axis: (rate dps, accel dps²).
    limits: [[(Option<f64>, Option<f64>); 3]; 2],
}

impl fmt::Debug for Cia402Table {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Cia402Table").field("config", &self.config).finish()
    }
}

impl Drop for Cia402Table {
    fn drop(&mut self) {
        self.task.abort();
    }
}

fn axes_of(sel: AxisSel) -> Result<std::ops::Range<usize>> {
    match sel {
        AxisSel::All => Ok(0..3),
        AxisSel::One(a) if (1..=3).contains(&a) => Ok(usize::from(a - 1)..usize::from(a)),
        AxisSel::One(a) => Err(Error::InvalidArgument(format!("axis {a} out of range, expected 1..=3"))),
    }
}

fn axis_index(axis: u8) -> Result<usize> {
    axes_of(AxisSel::One(axis)).map(|r| r.start)
}

fn finite(what: &str, v: f64) -> Result<()> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(Error::InvalidArgument(format!("{what} must be finite, got {v}")))
    }
}

fn positive(what: &str, v: f64) -> Result<()> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(Error::InvalidArgument(format!(
            "{what} must be positive and finite, got {v}"
        )))
    }
}

fn set_index(mode: LimitMode) -> usize {
    match mode {
        LimitMode::Position => 0,
        LimitMode::Rate => 1,
    }
}

impl Cia402Table {
    /// Configures the three nodes (heartbeats, TPDO timers), NMT-starts them and waits for their first
    /// TPDOs. Fails naming the node and axis that does not answer or is not a CiA 402 drive.
    pub async fn open(bus: Bus, config: Cia402Config) -> Result<Self> {
        config.validate().map_err(Error::InvalidArgument)?;
        let Bus { tx, rx } = bus;
        let shared = Arc::new(Mutex::new(Shared::default()));
        let task = tokio::spawn(run(rx, tx.clone(), shared.clone(), config.clone()));
        let mut t = Cia402Table {
            tx,
            shared,
            task,
            controlword: [0; 3],
            op_mode: [0; 3],
            limits: [[(None, None); 3]; 2],
            config,
        };
        let c = t.config.clone();
        for i in 0..3 {
            // The first request: no reply here is a node that is not there, which says more than a timeout.
            let device_type = t.read(i, obj::DEVICE_TYPE, 0).await.map_err(|e| match e {
                Error::Can(CanError::SdoTimeout { drive, timeout_ms, .. }) => {
                    CanError::NoAnswer { drive, timeout_ms }.into()
                }
                e => e,
            })?;
            if device_type.to_u32() & 0xFFFF != 402 {
                return Err(CanError::NotCia402 {
                    drive: t.who(i),
                    device_type: device_type.to_u32(),
                }
                .into());
            }
            t.write(i, obj::PRODUCER_HEARTBEAT, 0, SdoData::u16(c.node_heartbeat_ms))
                .await?;
            for pdo in [obj::TPDO1_COMM, obj::TPDO2_COMM] {
                t.write(i, pdo, obj::EVENT_TIMER_SUB, SdoData::u16(c.tpdo_period_ms))
                    .await?;
            }
            t.write_consumer(i, u32::from(c.consumer_timeout_ms())).await?;
            t.op_mode[i] = t.read(i, obj::MODES_OF_OPERATION, 0).await?.to_i32() as i8;
            t.controlword[i] = t.read(i, obj::CONTROLWORD, 0).await?.to_u32() as u16;
        }
        for i in 0..3 {
            t.tx.send(&nmt_frame(nmt::START, c.nodes[i])).await?;
        }
        // The first TPDOs: read_state works from the start.
        let deadline = Instant::now()
            + c.sdo_timeout
            + Duration::from_millis(u64::from(c.tpdo_period_ms.max(c.node_heartbeat_ms)) * 3);
        loop {
            let missing = {
                let now = Instant::now();
                let mut s = lock(&t.shared);
                let missing = (0..3).find(|&i| s.nodes[i].tpdo1.is_none());
                // Watched from its first TPDO on: the heartbeats before it may still say pre-operational.
                for n in s.nodes.iter_mut().filter(|n| n.tpdo1.is_some() && !n.monitored) {
                    n.monitored = true;
                    n.last_heartbeat = Some(now);
                }
                missing
            };
            match missing {
                None => break,
                Some(i) if Instant::now() >= deadline => {
                    return Err(CanError::NoTpdoAfterStart {
                        drive: t.who(i),
                        cob_id: cob::TPDO1 + u16::from(c.nodes[i]),
                    }
                    .into())
                }
                Some(_) => tokio::time::sleep(Duration::from_millis(5)).await,
            }
        }
        Ok(t)
    }

    fn who(&self, i: usize) -> String {
        who(&self.config.nodes, i)
    }

    /// The latest statusword of an axis (1..=3) from its TPDO1.
    pub fn statusword(&self, axis: u8) -> Option<u16> {
        let i = axis_index(axis).ok()?;
        lock(&self.shared).nodes[i].tpdo1.map(|t| t.statusword)
    }

    pub fn counters(&self) -> Cia402Counters {
        lock(&self.shared).counters
    }

    pub fn config(&self) -> &Cia402Config {
        &self.config
    }

    fn check_bus(&self) -> Result<()> {
        let s = lock(&self.shared);
        if let Some(source) = &s.closed {
            return Err(CanError::Closed { source: source.clone() }.into());
        }
        if let Some(description) = &s.bus_off {
            return Err(CanError::BusOffNoSend {
                description: description.clone(),
            }
            .into());
        }
        Ok(())
    }

    async fn sdo(&self, i: usize, req: SdoRequest) -> Result<SdoResponse> {
        self.check_bus()?;
        let node = self.config.nodes[i];
        let (index, sub) = req.address();
        let kind = match req {
            SdoRequest::Upload { .. } => "upload",
            SdoRequest::Download { .. } => "download",
        };
        let (reply, rx) = oneshot::channel();
        lock(&self.shared).pending = Some(Pending {
            node,
            index,
            sub,
            reply,
        });
        self.tx.send(&req.encode(node)).await?;
        match tokio::time::timeout(self.config.sdo_timeout, rx).await {
            Ok(Ok(SdoResponse::Abort { code, .. })) => Err(Error::Sdo {
                node,
                axis: i as u8 + 1,
                index,
                sub,
                code,
                reason: abort::text(code),
            }),
            Ok(Ok(r)) => Ok(r),
            Ok(Err(_)) => Err(CanError::ReceiveTaskEnded {
                source: lock(&self.shared).closed.clone(),
            }
            .into()),
            Err(_) => {
                lock(&self.shared).pending = None;
                self.check_bus()?;
                Err(CanError::SdoTimeout {
                    drive: self.who(i),
                    kind,
                    index,
                    sub,
                    timeout_ms: self.config.sdo_timeout.as_millis(),
                }
                .into())
            }
        }
    }

    async fn read(&self, i: usize, index: u16, sub: u8) -> Result<SdoData> {
        match self.sdo(i, SdoRequest::Upload { index, sub }).await? {
            SdoResponse::Uploaded { data, .. } => Ok(data),
            r => Err(CanError::UnexpectedSdoReply {
                drive: self.who(i),
                kind: "an upload",
                index,
                sub,
                reply: format!("{r:?}"),
            }
            .into()),
        }
    }

    async fn write(&self, i: usize, index: u16, sub: u8, data: SdoData) -> Result<()> {
        match self.sdo(i, SdoRequest::Download { index, sub, data }).await? {
            SdoResponse::Downloaded { .. } => Ok(()),
            r => Err(CanError::UnexpectedSdoReply {
                drive: self.who(i),
                kind: "a download",
                index,
                sub,
                reply: format!("{r:?}"),
            }
            .into()),
        }
    }

    async fn write_consumer(&self, i: usize, ms: u32) -> Result<()> {
        let v = u32::from(self.config.host_node_id) << 16 | ms;
        self.write(i, obj::CONSUMER_HEARTBEAT, 1, SdoData::u32(v)).await
    }

    /// Writes the controlword and reads the statusword back, so that read_state shows the new state
    /// at once rather than a TPDO period later.
    async fn write_controlword(&mut self, i: usize, value: u16) -> Result<()> {
        self.write(i, obj::CONTROLWORD, 0, SdoData::u16(value)).await?;
        self.controlword[i] = value;
        self.state(i).await?;
        Ok(())
    }

    /// The drive state, read fresh by SDO (the TPDO may be a period old); updates the cached one.
    async fn state(&self, i: usize) -> Result<(DriveState, u16)> {
        let s = self.read(i, obj::STATUSWORD, 0).await?.to_u32() as u16;
        if let Some(t) = lock(&self.shared).nodes[i].tpdo1.as_mut() {
            t.statusword = s;
        }
        Ok((DriveState::from_statusword(s), s))
    }

    fn lost(&self, i: usize) -> Option<String> {
        lock(&self.shared).nodes[i].lost.clone()
    }

    fn check_alive(&self, i: usize) -> Result<()> {
        match self.lost(i) {
            Some(why) => Err(CanError::NodeLost { why }.into()),
            None => Ok(()),
        }
    }

    /// Selects a mode of operation and writes that mode's limits: the drive applies 0x6081/0x6083/0x6084
    /// to the mode it is in, and a limit of the current mode was written when it was set.
    async fn set_op_mode(&mut self, i: usize, mode: i8) -> Result<()> {
        if self.op_mode[i] == mode {
            return Ok(());
        }
        self.write(i, obj::MODES_OF_OPERATION, 0, SdoData::i8(mode)).await?;
        self.op_mode[i] = mode;
        if let Some(t) = lock(&self.shared).nodes[i].tpdo1.as_mut() {
            t.mode_display = mode;
        }
        let set = usize::from(mode == op_mode::PROFILE_VELOCITY);
        let (rate, accel) = self.limits[set][i];
        let cpd = self.config.counts_per_deg[i];
        if let Some(r) = rate {
            let v = to_inc_u32("rate limit", r, cpd)?;
            self.write(i, obj::PROFILE_VELOCITY, 0, SdoData::u32(v)).await?;
        }
        if let Some(a) = accel {
            let v = to_inc_u32("acceleration limit", a, cpd)?;
            self.write(i, obj::PROFILE_ACCELERATION, 0, SdoData::u32(v)).await?;
            self.write(i, obj::PROFILE_DECELERATION, 0, SdoData::u32(v)).await?;
        }
        Ok(())
    }

    /// Walks the state machine to Operation enabled.
    async fn enable(&mut self, i: usize) -> Result<()> {
        for _ in 0..5 {
            let (state, _) = self.state(i).await?;
            let next = match state {
                DriveState::OperationEnabled => return Ok(()),
                DriveState::Fault | DriveState::FaultReactionActive => {
                    return Err(CanError::FaultLatched {
                        drive: self.who(i),
                        state: state.to_string(),
                    }
                    .into())
                }
                DriveState::NotReadyToSwitchOn => {
                    return Err(CanError::CannotEnable {
                        drive: self.who(i),
                        state: state.to_string(),
                    }
                    .into())
                }
                DriveState::SwitchOnDisabled => cw::SHUTDOWN,
                DriveState::ReadyToSwitchOn => cw::SWITCH_ON,
                DriveState::SwitchedOn => cw::ENABLE_OPERATION,
                DriveState::QuickStopActive => cw::DISABLE_VOLTAGE,
            };
            self.write_controlword(i, next).await?;
        }
        let (state, _) = self.state(i).await?;
        Err(CanError::NotEnabled {
            drive: self.who(i),
            state: state.to_string(),
        }
        .into())
    }

    /// The axis must be enabled in `mode` for a demand.
    async fn ready_for(&self, i: usize, mode: i8, what: &str) -> Result<()> {
        self.check_alive(i)?;
        let (state, _) = self.state(i).await?;
        if state != DriveState::OperationEnabled {
            return Err(CanError::InterlockOpen {
                drive: self.who(i),
                state: state.to_string(),
            }
            .into());
        }
        if self.op_mode[i] != mode {
            return Err(CanError::WrongMode {
                drive: self.who(i),
                mode: what.to_string(),
            }
            .into());
        }
        Ok(())
    }
}

async fn run(mut rx: Box<dyn CanRx>, tx: Arc<dyn CanTx>, shared: Arc<Mutex<Shared>>, config: Cia402Config) {
    let period = Duration::from_millis(u64::from(config.heartbeat_ms));
    let lost_after = Duration::from_millis(u64::from(config.node_heartbeat_ms)) * LOST_AFTER_PERIODS;
    // Often enough that a lost node is noticed within a few percent of the timeout.
    let check_every = (lost_after / 20).max(Duration::from_millis(1));
    let tpdo_period_s = f64::from(config.tpdo_period_ms) * 1e-3;
    let beat = heartbeat_frame(config.host_node_id, hb::OPERATIONAL);
    let mut next_beat = Instant::now();
    let mut next_check = next_beat;
    loop {
        let wake = tokio::time::Instant::from_std(next_beat.min(next_check));
        tokio::select! {
            ev = rx.recv() => match ev {
                Ok(ev) => lock(&shared).handle(ev, &config.nodes, tpdo_period_s, Instant::now()),
                Err(e) => {
                    let mut s = lock(&shared);
                    s.push_error(emcy::COMMUNICATION, format!("CAN bus closed: {}", crate::error::chain(&e)));
                    s.closed = Some(Arc::new(e));
                    s.pending = None;
                    return;
                }
            },
            _ = tokio::time::sleep_until(wake) => {
                let now = Instant::now();
                if now >= next_beat {
                    if let Err(e) = tx.send(&beat).await {
                        tracing::warn!(error = %e, "host heartbeat not sent");
                    }
                    // On schedule, without a burst after a stall.
                    next_beat = (next_beat + period).max(now);
                }
                if now >= next_check {
                    lock(&shared).check_heartbeats(&config.nodes, lost_after, now);
                    next_check = now + check_every;
                }
            }
        }
    }
}

#[async_trait]
impl Table for Cia402Table {
    async fn identify(&mut self) -> Result<String> {
        let mut types = Vec::new();
        for i in 0..3 {
            types.push(format!("{:#010x}", self.read(i, obj::DEVICE_TYPE, 0).await?.to_u32()));
        }
        let n = self.config.nodes;
        Ok(format!(
            "CiA402 over CAN,nodes {},{},{},device types {}",
            n[0],
            n[1],
            n[2],
            types.join(",")
        ))
    }

    async fn reset_faults(&mut self) -> Result<()> {
        for i in 0..3 {
            let hb_state = lock(&self.shared).nodes[i].heartbeat_state;
            if hb_state.is_some_and(|s| s != hb::OPERATIONAL) {
                self.tx.send(&nmt_frame(nmt::START, self.config.nodes[i])).await?;
            }
            {
                let mut s = lock(&self.shared);
                let n = &mut s.nodes[i];
                if n.lost.take().is_some() {
                    // Judged afresh from now on.
                    n.last_heartbeat = Some(Instant::now());
                }
            }
            let (state, _) = self.state(i).await?;
            match state {
                DriveState::Fault | DriveState::FaultReactionActive => {
                    // The reset acts on the rising edge of bit 7.
                    self.write_controlword(i, cw::DISABLE_VOLTAGE).await?;
                    self.write_controlword(i, cw::FAULT_RESET).await?;
                }
                // The analogue of the ACL watchdog latch: a quick stop ends by disabling voltage.
                DriveState::QuickStopActive => self.write_controlword(i, cw::DISABLE_VOLTAGE).await?,
                _ => {}
            }
        }
        Ok(())
    }

    async fn set_interlock(&mut self, axis: AxisSel, closed: bool) -> Result<()> {
        for i in axes_of(axis)? {
            if closed {
                self.check_alive(i)?;
                let (state, _) = self.state(i).await?;
                if state != DriveState::OperationEnabled {
                    // Closing from Off holds the position, as the ACL table does.
                    self.set_op_mode(i, op_mode::PROFILE_POSITION).await?;
                    self.enable(i).await?;
                }
            } else {
                let (state, _) = self.state(i).await?;
                match state {
                    DriveState::OperationEnabled | DriveState::SwitchedOn => {
                        self.write_controlword(i, cw::SHUTDOWN).await?
                    }
                    DriveState::QuickStopActive => self.write_controlword(i, cw::DISABLE_VOLTAGE).await?,
                    _ => {}
                }
            }
        }
        Ok(())
    }

    async fn set_mode(&mut self, axis: AxisSel, mode: Mode) -> Result<()> {
        for i in axes_of(axis)? {
            let (state, _) = self.state(i).await?;
            match mode {
                Mode::Off => {
                    if state == DriveState::OperationEnabled {
                        self.write_controlword(i, cw::DISABLE_OPERATION).await?;
                    }
                }
                Mode::Synthesis => {
                    return Err(Error::InvalidArgument(
                        "CiA 402 drives have no Synthesis mode (it is an ACUTROL profile)".into(),
                    ))
                }
                Mode::Position | Mode::Rate => {
                    self.check_alive(i)?;
                    if !matches!(state, DriveState::OperationEnabled | DriveState::SwitchedOn) {
                        return Err(CanError::InterlockOpen {
                            drive: self.who(i),
                            state: state.to_string(),
                        }
                        .into());
                    }
                    let m = if mode == Mode::Rate {
                        // A stale target velocity must not start the axis.
                        if self.op_mode[i] != op_mode::PROFILE_VELOCITY {
                            self.write(i, obj::TARGET_VELOCITY, 0, SdoData::i32(0)).await?;
                        }
                        op_mode::PROFILE_VELOCITY
                    } else {
                        op_mode::PROFILE_POSITION
                    };
                    self.set_op_mode(i, m).await?;
                    if state == DriveState::SwitchedOn {
                        self.write_controlword(i, cw::ENABLE_OPERATION).await?;
                    }
                }
            }
        }
        Ok(())
    }

    async fn demand_position(&mut self, axis: u8, position_deg: f64) -> Result<()> {
        let i = axis_index(axis)?;
        finite("position demand", position_deg)?;
        // Wrapped to (−180, 180] as the table reports it; values inside are kept bit for bit.
        let wrapped = position_deg - 360.0 * ((position_deg - 180.0) / 360.0).ceil();
        let target = to_inc("position demand", wrapped, self.config.counts_per_deg[i])?;
        self.ready_for(i, op_mode::PROFILE_POSITION, "Position").await?;
        self.write(i, obj::TARGET_POSITION, 0, SdoData::i32(target)).await?;
        let set = cw::ENABLE_OPERATION | cw::NEW_SET_POINT | cw::CHANGE_SET_IMMEDIATELY;
        self.write_controlword(i, set).await?;
        let deadline = Instant::now() + self.config.sdo_timeout;
        let acked = loop {
            let (_, s) = self.state(i).await?;
            if s & sw::SET_POINT_ACK != 0 {
                break true;
            }
            if Instant::now() >= deadline {
                break false;
            }
            tokio::time::sleep(Duration::from_millis(1)).await;
        };
        self.write_controlword(i, cw::ENABLE_OPERATION).await?;
        if acked {
            Ok(())
        } else {
            Err(CanError::SetPointNotAcknowledged {
                drive: self.who(i),
                position_deg,
            }
            .into())
        }
    }

    async fn demand_rate(&mut self, axis: u8, rate_dps: f64) -> Result<()> {
        let i = axis_index(axis)?;
        finite("rate demand", rate_dps)?;
        let v = to_inc("rate demand", rate_dps, self.config.counts_per_deg[i])?;
        self.ready_for(i, op_mode::PROFILE_VELOCITY, "Rate").await?;
        self.write(i, obj::TARGET_VELOCITY, 0, SdoData::i32(v)).await
    }

    async fn set_rate_limit(&mut self, mode: LimitMode, axis: AxisSel, rate_dps: f64) -> Result<()> {
        positive("rate limit", rate_dps)?;
        let set = set_index(mode);
        for i in axes_of(axis)? {
            let v = to_inc_u32("rate limit", rate_dps, self.config.counts_per_deg[i])?;
            if usize::from(self.op_mode[i] == op_mode::PROFILE_VELOCITY) == set {
                self.write(i, obj::PROFILE_VELOCITY, 0, SdoData::u32(v)).await?;
            }
            self.limits[set][i].0 = Some(rate_dps);
        }
        Ok(())
    }

    async fn set_accel_limit(&mut self, mode: LimitMode, axis: AxisSel, accel_dps2: f64) -> Result<()> {
        positive("acceleration limit", accel_dps2)?;
        let set = set_index(mode);
        for i in axes_of(axis)? {
            let v = to_inc_u32("acceleration limit", accel_dps2, self.config.counts_per_deg[i])?;
            if usize::from(self.op_mode[i] == op_mode::PROFILE_VELOCITY) == set {
                self.write(i, obj::PROFILE_ACCELERATION, 0, SdoData::u32(v)).await?;
                self.write(i, obj::PROFILE_DECELERATION, 0, SdoData::u32(v)).await?;
            }
            self.limits[set][i].1 = Some(accel_dps2);
        }
        Ok(())
    }

    async fn set_watchdog_ms(&mut self, ms: u32) -> Result<()> {
        let hb = u32::from(self.config.heartbeat_ms);
        if ms > 65_535 || (ms != 0 && ms < 2 * hb) {
            return Err(Error::InvalidArgument(format!(
                "watchdog {ms} ms: the nodes' heartbeat consumer takes 0 (off) or {}..=65535 ms \
                 (twice the host heartbeat period heartbeat_ms={hb} at least)",
                2 * hb
            )));
        }
        for i in 0..3 {
            self.write_consumer(i, ms).await?;
        }
        Ok(())
    }

    async fn read_state(&mut self) -> Result<[AxisState; 3]> {
        self.check_bus()?;
        let s = lock(&self.shared);
        let mut out = [AxisState::AT_REST_OPEN; 3];
        for (i, st) in out.iter_mut().enumerate() {
            let n = &s.nodes[i];
            let t = n.tpdo1.ok_or_else(|| CanError::NoTpdo1 { drive: self.who(i) })?;
            let cpd = self.config.counts_per_deg[i];
            st.position_deg = f64::from(t.position_inc) / cpd;
            st.rate_dps = f64::from(n.velocity_inc_s) / cpd;
            st.accel_dps2 = n.accel_inc_s2 / cpd;
            let state = DriveState::from_statusword(t.statusword);
            st.interlock = match state {
                _ if n.lost.is_some() => Interlock::Fault,
                DriveState::Fault | DriveState::FaultReactionActive => Interlock::Fault,
                DriveState::OperationEnabled | DriveState::SwitchedOn => Interlock::Close,
                _ => Interlock::Open,
            };
            st.mode = match (state, t.mode_display) {
                (DriveState::OperationEnabled, op_mode::PROFILE_VELOCITY) => Mode::Rate,
                (DriveState::OperationEnabled, _) => Mode::Position,
                _ => Mode::Off,
            };
        }
        Ok(out)
    }

    async fn pop_error(&mut self) -> Result<Option<(u32, String)>> {
        Ok(lock(&self.shared).errors.pop_front().map(|(c, t)| (u32::from(c), t)))
    }

    /// CiA 402 has no factory limits object that every drive carries: the station's limits are the limits.
    async fn factory_limits(&mut self) -> Result<Option<[crate::table::FactoryLimits; 3]>> {
        Ok(None)
    }

    /// Drives on CAN have no other interface to lock out.
    async fn set_lockout(&mut self, _on: bool) -> Result<()> {
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(id: u16, d: &[u8]) -> Frame {
        Frame::new(CanId::Standard(id), d).unwrap()
    }

    #[test]
    fn sdo_frames_match_the_cia301_byte_layout() {
        // Download of 0x6040:00 = 0x000F (2 bytes) to node 2: ccs 1, n = 2, e = s = 1 → 0x2B.
        let f = SdoRequest::Download {
            index: 0x6040,
            sub: 0,
            data: SdoData::u16(0x000F),
        }
        .encode(2);
        assert_eq!(f.to_string(), "602#2B4060000F000000");
        // 4-byte download → 0x23, 1-byte → 0x2F; upload request → 0x40.
        let f = SdoRequest::Download {
            index: 0x1016,
            sub: 1,
            data: SdoData::u32(0x007F_01F4),
        }
        .encode(1);
        assert_eq!(f.to_string(), "601#23161001F4017F00");
        let f = SdoRequest::Download {
            index: 0x6060,
            sub: 0,
            data: SdoData::i8(3),
        }
        .encode(3);
        assert_eq!(f.to_string(), "603#2F60600003000000");
        assert_eq!(
            SdoRequest::Upload { index: 0x6041, sub: 0 }.encode(1).to_string(),
            "601#4041600000000000"
        );
        // Responses: upload of a u16 → 0x4B, download ack 0x60, abort 0x80 with the code little-endian.
        let r = SdoResponse::Uploaded {
            index: 0x6041,
            sub: 0,
            data: SdoData::u16(0x0237),
        };
        assert_eq!(r.encode(1).to_string(), "581#4B41600037020000");
        let a = SdoResponse::Abort {
            index: 0x2000,
            sub: 0,
            code: abort::NO_OBJECT,
        };
        assert_eq!(a.encode(1).to_string(), "581#8000200000000206");
        // And back.
        for req in [
            SdoRequest::Upload { index: 0x6064, sub: 0 },
            SdoRequest::Download {
                index: 0x607A,
                sub: 0,
                data: SdoData::i32(-450_000),
            },
            SdoRequest::Download {
                index: 0x1017,
                sub: 0,
                data: SdoData::u16(100),
            },
        ] {
            assert_eq!(SdoRequest::decode(req.encode(5).data()), Ok(req));
        }
        for resp in [r, a, SdoResponse::Downloaded { index: 0x6040, sub: 0 }] {
            assert_eq!(SdoResponse::decode(resp.encode(5).data()), Ok(resp));
        }
    }

    #[test]
    fn sdo_decoding_refuses_what_it_cannot_serve() {
        // Segmented download initiate (e = 0): abort with "command specifier", naming the object.
        let seg = [0x21, 0x08, 0x10, 0x00, 20, 0, 0, 0];
        assert_eq!(
            SdoRequest::decode(&seg),
            Err(SdoReject {
                index: 0x1008,
                sub: 0,
                code: abort::COMMAND_SPECIFIER
            })
        );
        assert!(SdoRequest::decode(&[0x40, 0x41, 0x60]).is_err());
        // Expedited without size: all four bytes.
        let r = SdoRequest::decode(&[0x22, 0x7A, 0x60, 0, 1, 2, 3, 4]).unwrap();
        assert!(matches!(r, SdoRequest::Download { data, .. } if data.as_slice() == [1, 2, 3, 4]));
        assert!(SdoResponse::decode(&[0x41, 0x08, 0x10, 0, 20, 0, 0, 0])
            .unwrap_err()
            .contains("segmented"));
        assert!(SdoResponse::decode(&[0x60, 0, 0]).is_err());
        // Sign extension by length.
        assert_eq!(SdoData::new(&[0xFE]).unwrap().to_i32(), -2);
        assert_eq!(SdoData::new(&[0xFE, 0xFF]).unwrap().to_i32(), -2);
        assert_eq!(SdoData::new(&[0xFE]).unwrap().to_u32(), 0xFE);
        assert_eq!(
            abort::text(0x0607_0010),
            "data type does not match, length of service parameter does not match"
        );
    }

    #[test]
    fn statuswords_decode_by_the_cia402_table() {
        // Values from the CiA 402 statusword table, with unrelated bits (remote, target reached,
        // voltage enabled, warning) set to show they are ignored.
        let cases = [
            (0x0000, DriveState::NotReadyToSwitchOn),
            (0x0250, DriveState::SwitchOnDisabled),
            (0x0270, DriveState::SwitchOnDisabled),
            (0x0231, DriveState::ReadyToSwitchOn),
            (0x0233, DriveState::SwitchedOn),
            (0x0637, DriveState::OperationEnabled),
            (0x1637, DriveState::OperationEnabled),
            (0x0217, DriveState::QuickStopActive),
            (0x021F, DriveState::FaultReactionActive),
            (0x0218, DriveState::Fault),
            (0x0238, DriveState::Fault),
            (0x02B8, DriveState::Fault),
        ];
        for (s, want) in cases {
            assert_eq!(DriveState::from_statusword(s), want, "{s:#06x}");
        }
        for st in [
            DriveState::NotReadyToSwitchOn,
            DriveState::SwitchOnDisabled,
            DriveState::ReadyToSwitchOn,
            DriveState::SwitchedOn,
            DriveState::OperationEnabled,
            DriveState::QuickStopActive,
            DriveState::FaultReactionActive,
            DriveState::Fault,
        ] {
            assert_eq!(DriveState::from_statusword(st.statusword_bits() | 0x0610), st);
        }
    }

    #[test]
    fn controlword_commands_decode_by_the_cia402_table() {
        assert_eq!(Command::decode(0x0006), Command::Shutdown);
        assert_eq!(Command::decode(0x000E), Command::Shutdown);
        assert_eq!(Command::decode(0x0007), Command::SwitchOn);
        assert_eq!(Command::decode(0x000F), Command::EnableOperation);
        assert_eq!(Command::decode(0x003F), Command::EnableOperation);
        assert_eq!(Command::decode(0x0000), Command::DisableVoltage);
        assert_eq!(Command::decode(0x000D), Command::DisableVoltage);
        assert_eq!(Command::decode(0x0002), Command::QuickStop);
        assert_eq!(Command::decode(0x000B), Command::QuickStop);
        assert_eq!(Command::decode(0x0080), Command::DisableVoltage);
    }

    #[test]
    fn pdo_emcy_heartbeat_and_nmt_layouts() {
        let t = Tpdo1 {
            statusword: 0x0637,
            position_inc: -450_000,
            mode_display: 1,
        };
        // -450000 = 0xFFF92230, little-endian.
        assert_eq!(t.encode(1).to_string(), "181#37063022F9FF01");
        assert_eq!(Tpdo1::decode(t.encode(1).data()), Some(t));
        assert_eq!(Tpdo1::decode(&[0; 6]), None);
        let t2 = Tpdo2 {
            velocity_inc_s: 1_000_000,
            accel_inc_s2: Some(-1),
        };
        assert_eq!(t2.encode(3).to_string(), "283#40420F00FFFFFFFF");
        assert_eq!(Tpdo2::decode(t2.encode(3).data()), Some(t2));
        assert_eq!(
            Tpdo2::decode(&[1, 0, 0, 0]),
            Some(Tpdo2 {
                velocity_inc_s: 1,
                accel_inc_s2: None
            })
        );
        assert_eq!(Tpdo2::decode(&[0; 5]), None);
        let e = Emcy {
            code: emcy::HEARTBEAT,
            register: 0x11,
            data: [2, 0, 0, 0, 0],
        };
        assert_eq!(e.encode(2).to_string(), "082#3081110200000000");
        assert_eq!(Emcy::decode(e.encode(2).data()), Some(e));
        assert_eq!(heartbeat_frame(0x7F, hb::OPERATIONAL).to_string(), "77F#05");
        assert_eq!(nmt_frame(nmt::START, 3).to_string(), "000#0103");
        assert_eq!(split_cob_id(CanId::Standard(0x583)), Some((cob::SDO_TX, 3)));
        assert_eq!(split_cob_id(CanId::Standard(0x000)), None);
        assert_eq!(split_cob_id(CanId::Extended(0x583)), None);
        assert_eq!(emcy::text(0x8611), "following error");
        assert_eq!(emcy::text(0x4210), "temperature");
    }

    #[test]
    fn scaling_rounds_and_checks_the_range() {
        assert_eq!(to_inc("p", 45.0, 10_000.0).unwrap(), 450_000);
        assert_eq!(to_inc("p", -0.00004, 10_000.0).unwrap(), 0);
        assert_eq!(to_inc("p", 12.34567, 10_000.0).unwrap(), 123_457);
        assert_eq!(f64::from(450_000) / 10_000.0, 45.0);
        let e = to_inc("rate demand", 1e6, 10_000.0).unwrap_err().to_string();
        assert!(e.contains("rate demand 1000000") && e.contains("32-bit"), "{e}");
        assert!(to_inc_u32("rate limit", -1.0, 1.0).is_err());
        assert_eq!(to_inc_u32("a", 1000.0, 10_000.0).unwrap(), 10_000_000);
    }

    #[test]
    fn config_takes_uri_parameters() {
        let mut c = Cia402Config::default();
        assert_eq!(c.consumer_timeout_ms(), 300);
        // Order does not matter: the host may take id 1 once the nodes moved away from it.
        let mut d = Cia402Config::default();
        d.set("host", "1").unwrap();
        d.set("nodes", "2,3,4").unwrap();
        d.validate().unwrap();
        c.set("nodes", "0x10, 17,18").unwrap();
        assert_eq!(c.nodes, [16, 17, 18]);
        c.set("counts_per_deg", "36000").unwrap();
        assert_eq!(c.counts_per_deg, [36_000.0; 3]);
        c.set("counts_per_deg", "1000,2000,3000").unwrap();
        assert_eq!(c.counts_per_deg, [1000.0, 2000.0, 3000.0]);
        c.set("heartbeat_ms", "50").unwrap();
        c.set("tpdo_ms", "5").unwrap();
        c.set("sdo_timeout_ms", "250").unwrap();
        assert_eq!(
            (c.heartbeat_ms, c.tpdo_period_ms, c.sdo_timeout),
            (50, 5, Duration::from_millis(250))
        );
        assert_eq!(c.consumer_timeout_ms(), 150);
        for (k, v, want) in [
            ("nodes", "1,2", "expected 3 node ids"),
            ("nodes", "1,2,200", "200 is outside 1..=127"),
            ("nodes", "1,1,2", "given twice"),
            ("nodes", "1,2,x", "`x` is not a whole number"),
            ("counts_per_deg", "0", "not a positive number"),
            ("counts_per_deg", "1e9", "360°"),
            ("heartbeat_ms", "0", "outside 1..=65535"),
            ("heartbeat_timeout_ms", "10", "must be longer than heartbeat_ms"),
            ("host", "16", "host's own id"),
            ("speed", "1", "unknown parameter `speed`"),
        ] {
            let mut c2 = c.clone();
            c2.set("nodes", "16,17,18").unwrap();
            let e = c2.set(k, v).and_then(|()| c2.validate()).unwrap_err();
            assert!(e.contains(want), "{k}={v}: {e}");
        }
    }

    #[test]
    fn the_receive_side_routes_frames_and_latches_lost_nodes() {
        let nodes = [1, 2, 3];
        let mut s = Shared::default();
        let t0 = Instant::now();
        s.nodes.iter_mut().for_each(|n| {
            n.monitored = true;
            n.last_heartbeat = Some(t0);
        });
        let ev = |id, d: &[u8]| Event::Frame(frame(id, d));
        // Wrong DLC, other nodes, unknown ids: counted, never a panic.
        s.handle(ev(0x181, &[1, 2, 3]), &nodes, 0.01, t0);
        s.handle(ev(0x185, &[0; 7]), &nodes, 0.01, t0);
        s.handle(ev(0x081, &[0; 3]), &nodes, 0.01, t0);
        s.handle(ev(0x701, &[]), &nodes, 0.01, t0);
        s.handle(
            Event::Frame(Frame::new(CanId::Extended(0x181), &[0; 7]).unwrap()),
            &nodes,
            0.01,
            t0,
        );
        assert_eq!(s.counters.bad_frames, 3);
        assert_eq!(s.counters.other_frames, 2);
        // TPDO2 without acceleration: differentiated over the TPDO period.
        s.handle(ev(0x282, &100i32.to_le_bytes()), &nodes, 0.01, t0);
        s.handle(ev(0x282, &200i32.to_le_bytes()), &nodes, 0.01, t0);
        assert_eq!(s.nodes[1].accel_inc_s2, 10_000.0);
        // EMCY is queued naming node and axis; the error-reset EMCY is not.
        s.handle(ev(0x083, &[0x11, 0x86, 0x01, 3, 0, 0, 0, 0]), &nodes, 0.01, t0);
        s.handle(ev(0x083, &[0, 0, 0, 0, 0, 0, 0, 0]), &nodes, 0.01, t0);
        let (code, text) = s.errors.pop_front().unwrap();
        assert_eq!(code, 0x8611);
        assert!(
            text.contains("node 3 (axis 3, outer)") && text.contains("following error"),
            "{text}"
        );
        assert!(s.errors.is_empty());
        // Heartbeats: node 1 keeps beating, node 2 falls silent, node 3 reboots.
        let later = t0 + Duration::from_millis(250);
        s.handle(ev(0x701, &[hb::OPERATIONAL]), &nodes, 0.01, later);
        s.handle(ev(0x703, &[hb::BOOT_UP]), &nodes, 0.01, later);
        s.check_heartbeats(&nodes, Duration::from_millis(300), t0 + Duration::from_millis(260));
        // The task itself stalled 2 s: not the nodes' fault, they are judged from its end.
        s.check_heartbeats(&nodes, Duration::from_millis(300), t0 + Duration::from_millis(2260));
        assert!(s.nodes[..2].iter().all(|n| n.lost.is_none()));
        s.check_heartbeats(&nodes, Duration::from_millis(300), t0 + Duration::from_millis(2300));
        s.check_heartbeats(&nodes, Duration::from_millis(300), t0 + Duration::from_millis(2340));
        assert!(s.nodes[1].lost.is_some() && s.nodes[0].lost.is_none());
        let texts: Vec<String> = s.errors.drain(..).map(|e| e.1).collect();
        assert!(texts[0].contains("node 3 (axis 3, outer) rebooted"), "{texts:?}");
        assert!(
            texts[1].contains("node 2 (axis 2, middle): heartbeat lost"),
            "{texts:?}"
        );
        // Bus-off is reported once and blocks until a frame arrives again.
        let off = Event::Error {
            description: "controller bus-off".into(),
            bus_off: true,
        };
        s.handle(off.clone(), &nodes, 0.01, later);
        s.handle(off, &nodes, 0.01, later);
        assert_eq!(s.counters.error_frames, 2);
        assert_eq!(s.errors.len(), 1);
        assert!(s.bus_off.is_some());
        s.handle(ev(0x701, &[hb::OPERATIONAL]), &nodes, 0.01, later);
        assert!(s.bus_off.is_none());
    }

    #[test]
    fn random_frames_never_panic() {
        let nodes = [1, 2, 3];
        let mut s = Shared::default();
        let t0 = Instant::now();
        // xorshift: reproducible without a dependency.
        let mut x: u64 = 0x9E37_79B9_7F4A_7C15;
        let mut next = || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x
        };
        for k in 0..200_000u32 {
            let r = next();
            // Mostly our nodes' identifiers, some anything.
            let id = if r & 1 == 0 {
                [0x080, 0x180, 0x280, 0x580, 0x700][(r >> 1) as usize % 5] + 1 + (r >> 8) as u16 % 3
            } else {
                (r >> 8) as u16 & 0x7FF
            };
            let len = (r >> 20) as usize % 9;
            let d = next().to_le_bytes();
            s.handle(
                Event::Frame(frame(id, &d[..len])),
                &nodes,
                0.01,
                t0 + Duration::from_micros(u64::from(k)),
            );
        }
        assert!(s.counters.bad_frames > 0 && s.counters.other_frames > 0);
        assert!(s.errors.len() <= ERROR_QUEUE_LEN);
        assert!(s.nodes.iter().all(|n| n.accel_inc_s2.is_finite()));
    }
}
