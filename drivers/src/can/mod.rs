//! CAN: the frame type every CAN protocol of ratectl works on, the object-safe bus halves ([`CanTx`],
//! [`CanRx`]), an in-memory bus for tests ([`mem`]), and SocketCAN on Linux ([`socket`]).
//!
//! The protocols ([`cia402`], [`j1939`], [`dbc`]) only see [`Frame`]s and [`Event`]s, so their unit tests
//! feed them plain frames and run without any kernel CAN.

pub mod cia402;
#[cfg(feature = "dbc")]
pub mod dbc;
pub mod imu;
pub mod j1939;
pub mod mem;
#[cfg(all(target_os = "linux", feature = "can"))]
pub mod socket;

use async_trait::async_trait;
use std::fmt;

use crate::error::{Error, Result};

/// Largest payload of a CAN FD frame.
pub const MAX_FD_LEN: usize = 64;
/// Largest payload of a classical CAN frame.
pub const MAX_CLASSIC_LEN: usize = 8;
/// The payload lengths a CAN FD frame can have (its DLC codes 0..=15).
pub const FD_LENS: [usize; 16] = [0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64];

/// An 11-bit (standard) or 29-bit (extended) identifier.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum CanId {
    Standard(u16),
    Extended(u32),
}

impl CanId {
    /// Checked constructor for an 11-bit identifier.
    pub fn standard(id: u16) -> Result<Self> {
        if id <= 0x7FF {
            Ok(CanId::Standard(id))
        } else {
            Err(Error::InvalidArgument(format!(
                "CAN id {id:#x} does not fit in 11 bits"
            )))
        }
    }

    /// Checked constructor for a 29-bit identifier.
    pub fn extended(id: u32) -> Result<Self> {
        if id <= 0x1FFF_FFFF {
            Ok(CanId::Extended(id))
        } else {
            Err(Error::InvalidArgument(format!(
                "CAN id {id:#x} does not fit in 29 bits"
            )))
        }
    }

    /// The identifier's value, without the frame-format flag.
    pub fn raw(self) -> u32 {
        match self {
            CanId::Standard(id) => u32::from(id),
            CanId::Extended(id) => id,
        }
    }

    pub fn is_extended(self) -> bool {
        matches!(self, CanId::Extended(_))
    }
}

impl fmt::Display for CanId {
    /// As candump prints it: three hex digits for standard, eight for extended identifiers.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            CanId::Standard(id) => write!(f, "{id:03X}"),
            CanId::Extended(id) => write!(f, "{id:08X}"),
        }
    }
}

/// A CAN data frame, classical (≤ 8 bytes) or FD (one of [`FD_LENS`]).
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct Frame {
    id: CanId,
    fd: bool,
    len: u8,
    data: [u8; MAX_FD_LEN],
}

impl Frame {
    /// A classical frame; fails for more than 8 bytes.
    pub fn new(id: CanId, data: &[u8]) -> Result<Self> {
        if data.len() > MAX_CLASSIC_LEN {
            return Err(Error::InvalidArgument(format!(
                "a classical CAN frame carries at most 8 bytes, got {} for id {id}",
                data.len()
            )));
        }
        Ok(Self::raw(id, false, data))
    }

    /// A CAN FD frame; the length must be one of [`FD_LENS`].
    pub fn new_fd(id: CanId, data: &[u8]) -> Result<Self> {
        if !FD_LENS.contains(&data.len()) {
            return Err(Error::InvalidArgument(format!(
                "a CAN FD frame carries 0..=8, 12, 16, 20, 24, 32, 48 or 64 bytes, got {} for id {id}",
                data.len()
            )));
        }
        Ok(Self::raw(id, true, data))
    }

    fn raw(id: CanId, fd: bool, data: &[u8]) -> Self {
        let mut buf = [0u8; MAX_FD_LEN];
        buf[..data.len()].copy_from_slice(data);
        Frame {
            id,
            fd,
            len: data.len() as u8,
            data: buf,
        }
    }

    pub fn id(&self) -> CanId {
        self.id
    }

    pub fn is_fd(&self) -> bool {
        self.fd
    }

    pub fn data(&self) -> &[u8] {
        &self.data[..usize::from(self.len)]
    }
}

impl fmt::Debug for Frame {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{self}")
    }
}

impl fmt::Display for Frame {
    /// candump's compact notation: `123#DEADBEEF`, and `123##0DEADBEEF` for FD (flags nibble 0).
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}#", self.id)?;
        if self.fd {
            f.write_str("#0")?;
        }
        for b in self.data() {
            write!(f, "{b:02X}")?;
        }
        Ok(())
    }
}

impl std::str::FromStr for Frame {
    type Err = Error;
    /// candump's compact notation, as `cansend` takes it and `candump -l` logs it: `123#DEADBEEF`
    /// (three hex digits: standard id), `18F02A80#...` (eight: extended), `123##<flags><data>` (FD).
    fn from_str(s: &str) -> Result<Self> {
        let bad = |what: &str| Error::InvalidArgument(format!("CAN frame `{s}`: {what}"));
        let (id, rest) = s
            .trim()
            .split_once('#')
            .ok_or_else(|| bad("no `#` between id and data"))?;
        let raw = u32::from_str_radix(id, 16).map_err(|_| bad("the id is not hexadecimal"))?;
        let id = match id.len() {
            3 => CanId::standard(raw as u16)?,
            8 => CanId::extended(raw)?,
            _ => return Err(bad("the id must have 3 (standard) or 8 (extended) hex digits")),
        };
        let (fd, hex) = match rest.strip_prefix('#') {
            Some(r) => (
                true,
                r.get(1..).ok_or_else(|| bad("an FD frame needs its flags digit"))?,
            ),
            None => (false, rest),
        };
        let hex: String = hex.chars().filter(|c| *c != '.').collect();
        if !hex.len().is_multiple_of(2) {
            return Err(bad("odd number of hex digits in the data"));
        }
        let data = (0..hex.len())
            .step_by(2)
            .map(|i| u8::from_str_radix(&hex[i..i + 2], 16))
            .collect::<std::result::Result<Vec<u8>, _>>()
            .map_err(|_| bad("the data is not hexadecimal"))?;
        if fd {
            Frame::new_fd(id, &data)
        } else {
            Frame::new(id, &data)
        }
    }
}

/// A receive filter: a frame passes when its identifier has the format of `id` and equals `id` in the bits
/// set in `mask`. A socket with filters receives only what passes one of them (error frames always pass).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Filter {
    pub id: CanId,
    pub mask: u32,
}

impl Filter {
    /// Exactly this identifier.
    pub fn exact(id: CanId) -> Self {
        let mask = if id.is_extended() { 0x1FFF_FFFF } else { 0x7FF };
        Filter { id, mask }
    }

    pub fn matches(&self, id: CanId) -> bool {
        id.is_extended() == self.id.is_extended() && (id.raw() ^ self.id.raw()) & self.mask == 0
    }
}

/// What a bus delivers: a data frame, or an error frame the controller reported.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    Frame(Frame),
    /// An error frame: what the kernel said, and whether the controller went bus-off (it then sends
    /// and receives nothing until restarted).
    Error {
        description: String,
        bus_off: bool,
    },
    /// A frame the protocols have no use for (remote frames).
    Ignored,
}

/// The sending half of a bus. Shared (`&self`), so that a driver's background task and its caller
/// can both send.
#[async_trait]
pub trait CanTx: Send + Sync {
    async fn send(&self, frame: &Frame) -> Result<()>;
}

/// The receiving half of a bus. Cancel safe: a dropped `recv` future loses no frame.
#[async_trait]
pub trait CanRx: Send {
    async fn recv(&mut self) -> Result<Event>;
}

/// Both halves of one bus connection.
pub struct Bus {
    pub tx: std::sync::Arc<dyn CanTx>,
    pub rx: Box<dyn CanRx>,
}

impl fmt::Debug for Bus {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("Bus")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_check_their_length_and_print_like_candump() {
        let f = Frame::new(CanId::standard(0x123).unwrap(), &[0xDE, 0xAD]).unwrap();
        assert_eq!(f.to_string(), "123#DEAD");
        let f = Frame::new_fd(CanId::extended(0x18F02A80).unwrap(), &[1; 12]).unwrap();
        assert_eq!(f.to_string(), "18F02A80##0010101010101010101010101");
        assert!(Frame::new(CanId::Standard(1), &[0; 9]).is_err());
        assert!(Frame::new_fd(CanId::Standard(1), &[0; 9]).is_err());
        assert!(CanId::standard(0x800).is_err());
        assert!(CanId::extended(0x2000_0000).is_err());
    }

    #[test]
    fn filters_match_the_format_and_the_masked_bits() {
        let sa = Filter {
            id: CanId::Extended(0x80),
            mask: 0xFF,
        };
        assert!(sa.matches(CanId::Extended(0x0CF0_2A80)));
        assert!(!sa.matches(CanId::Extended(0x0CF0_2A81)));
        assert!(!sa.matches(CanId::Standard(0x080)), "a standard id is another format");
        let one = Filter::exact(CanId::Standard(0x181));
        assert!(one.matches(CanId::Standard(0x181)) && !one.matches(CanId::Standard(0x182)));
        let host = cia402::host_filters(&cia402::Cia402Config::default());
        for id in [0x081, 0x182, 0x283, 0x581, 0x703] {
            assert!(host.iter().any(|f| f.matches(CanId::Standard(id))), "{id:#x}");
        }
        for id in [0x000, 0x601, 0x704, 0x7A0] {
            assert!(!host.iter().any(|f| f.matches(CanId::Standard(id))), "{id:#x}");
        }
        let node = cia402::node_filters(&[1, 2, 3]);
        for id in [0x000, 0x601, 0x603, 0x77F] {
            assert!(node.iter().any(|f| f.matches(CanId::Standard(id))), "{id:#x}");
        }
        assert!(
            !node.iter().any(|f| f.matches(CanId::Standard(0x7A0))),
            "the IMU's frames"
        );
    }

    #[test]
    fn candump_notation_parses_back() {
        for text in [
            "123#DEADBEEF",
            "18F02A80#0102030405060708",
            "7FF##0",
            "100##1AABBCCDDEEFF001122334455",
        ] {
            let f: Frame = text.parse().unwrap();
            if text.starts_with("100") {
                // The flags digit (BRS here) is not kept.
                assert_eq!(f.to_string(), "100##0AABBCCDDEEFF001122334455");
            } else {
                assert_eq!(f.to_string(), text);
            }
        }
        let f: Frame = "123#DE.AD".parse().unwrap();
        assert_eq!(f.data(), [0xDE, 0xAD]);
        for bad in ["123", "12#00", "123#0", "123#GG", "800#00", "123#001122334455667788"] {
            assert!(bad.parse::<Frame>().is_err(), "{bad}");
        }
    }
}
