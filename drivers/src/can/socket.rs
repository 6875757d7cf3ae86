//! SocketCAN (Linux): a raw CAN socket on an interface such as `can0` or `vcan0`, through the `socketcan`
//! crate, as a [`Bus`]. Classical and FD frames both pass; error frames arrive as [`Event::Error`].
//!
//! The conversions [`to_socketcan`] and [`from_socketcan`] are public so that the simulator's blocking
//! threads use the same mapping on their own sockets.

use std::sync::Arc;

use async_trait::async_trait;
use socketcan::{
    CanAnyFrame, CanDataFrame, CanFdFrame, EmbeddedFrame, ExtendedId, Frame as _, Id, SocketOptions, StandardId,
};
use tokio::io::unix::AsyncFd;
use tokio::io::Interest;

use super::{Bus, CanId, CanRx, CanTx, Event, Filter, Frame};
use crate::error::{Error, Result};

// Linux's socket ABI numbers (linux/can.h, linux/can/raw.h, asm/socket.h).
const AF_CAN: i32 = 29;
const CAN_RAW: i32 = 1;
const SOL_CAN_RAW: i32 = 101;
const CAN_RAW_FD_FRAMES: i32 = 5;
const SOL_SOCKET: i32 = 1;
const SO_RCVBUF: i32 = 8;
const SO_RCVBUFFORCE: i32 = 33;
/// The receive buffer asked for: 8 MiB, some 16,000 frames (the kernel caps SO_RCVBUF at rmem_max).
const RCVBUF_BYTES: i32 = 8 << 20;
/// Opens a raw socket on `iface` that sends and receives classical and FD frames and reports error frames.
pub fn open(iface: &str) -> Result<Bus> {
    open_filtered(iface, &[])
}

/// The kernel's form of our filters; none means every frame.
pub fn socketcan_filters(filters: &[Filter]) -> Vec<socketcan::CanFilter> {
    const EFF_FLAG: u32 = 0x8000_0000;
    filters
        .iter()
        .map(|f| {
            let flag = if f.id.is_extended() { EFF_FLAG } else { 0 };
            // The flag in the mask makes the frame format part of the match.
            socketcan::CanFilter::new(f.id.raw() | flag, f.mask | EFF_FLAG)
        })
        .collect()
}

/// As [`open`], receiving only the frames that pass one of `filters` (all frames when it is empty). The
/// kernel does the filtering, so the frames of other nodes on a busy bus cost the reader nothing.
///
/// The socket is made by hand, its options set before it is bound to the interface: a socket bound first
/// (as `socketcan`'s `open` does) queues whatever the bus carries until the filter is set, and no drain
/// afterwards can tell those frames from the ones the kernel is still delivering.
pub fn open_filtered(iface: &str, filters: &[Filter]) -> Result<Bus> {
    let open_err = |e: std::io::Error| Error::Open {
        uri: iface.to_string(),
        source: e,
    };
    let addr = socketcan::CanAddr::from_iface(iface).map_err(open_err)?;
    let raw = socket2::Socket::new_raw(
        socket2::Domain::from(AF_CAN),
        socket2::Type::RAW,
        Some(socket2::Protocol::from(CAN_RAW)),
    )
    .map_err(open_err)?;
    let sock = socketcan::CanFdSocket::from(std::os::fd::OwnedFd::from(raw));
    sock.set_socket_option_int(SOL_CAN_RAW, CAN_RAW_FD_FRAMES, 1)
        .map_err(open_err)?;
    sock.set_error_filter_accept_all().map_err(open_err)?;
    if !filters.is_empty() {
        sock.set_filters(&socketcan_filters(filters)).map_err(open_err)?;
    }
    // An IMU at several thousand frames/s fills the default receive buffer (about 200 kB, some 400 frames
    // after the kernel's overhead per frame) in a tenth of a second of scheduling delay; a bigger one rides
    // out what a loaded machine does to a reader. FORCE goes past net.core.rmem_max, for root only.
    if sock
        .set_socket_option_int(SOL_SOCKET, SO_RCVBUFFORCE, RCVBUF_BYTES)
        .is_err()
    {
        if let Err(e) = sock.set_socket_option_int(SOL_SOCKET, SO_RCVBUF, RCVBUF_BYTES) {
            tracing::warn!(iface, error = %e, "cannot enlarge the CAN receive buffer");
        }
    }
    socketcan::Socket::as_raw_socket(&sock)
        .bind(&socket2::SockAddr::from(addr))
        .map_err(open_err)?;
    socketcan::Socket::set_nonblocking(&sock, true).map_err(open_err)?;
    // `AsyncFd::new` is deprecated because it cannot know that its value owns the descriptor it reports for
    // as long as it lives; a `CanFdSocket` does (an `OwnedFd` inside, the same one every call), which is
    // what `socketcan`'s own tokio socket relies on too.
    #[allow(deprecated)]
    let sock = Arc::new(AsyncFd::new(sock).map_err(open_err)?);
    Ok(Bus {
        tx: Arc::new(SocketTx(sock.clone())),
        rx: Box::new(SocketRx(sock)),
    })
}

struct SocketTx(Arc<AsyncFd<socketcan::CanFdSocket>>);
struct SocketRx(Arc<AsyncFd<socketcan::CanFdSocket>>);

#[async_trait]
impl CanTx for SocketTx {
    async fn send(&self, frame: &Frame) -> Result<()> {
        let f = to_socketcan(frame);
        self.0
            .async_io(Interest::WRITABLE, |s| socketcan::Socket::write_frame(s, &f))
            .await
            .map_err(Error::Io)
    }
}

#[async_trait]
impl CanRx for SocketRx {
    async fn recv(&mut self) -> Result<Event> {
        let f = self
            .0
            .async_io(Interest::READABLE, socketcan::Socket::read_frame)
            .await
            .map_err(Error::Io)?;
        Ok(from_socketcan(f))
    }
}

/// Our frame as the socketcan crate's.
pub fn to_socketcan(frame: &Frame) -> CanAnyFrame {
    let id: Id = match frame.id() {
        // The constructors of `CanId` keep identifiers in range, so these cannot fail.
        CanId::Standard(i) => StandardId::new(i).unwrap_or(StandardId::ZERO).into(),
        CanId::Extended(i) => ExtendedId::new(i).unwrap_or(ExtendedId::ZERO).into(),
    };
    if frame.is_fd() {
        CanAnyFrame::Fd(CanFdFrame::new(id, frame.data()).expect("an FD length checked by Frame::new_fd"))
    } else {
        CanAnyFrame::Normal(CanDataFrame::new(id, frame.data()).expect("8 bytes at most, checked by Frame::new"))
    }
}

/// A frame from the socketcan crate as an [`Event`].
pub fn from_socketcan(f: CanAnyFrame) -> Event {
    let id = |extended: bool, raw: u32| {
        if extended {
            CanId::Extended(raw)
        } else {
            CanId::Standard(raw as u16)
        }
    };
    match f {
        CanAnyFrame::Normal(f) => match Frame::new(id(f.is_extended(), f.raw_id()), f.data()) {
            Ok(fr) => Event::Frame(fr),
            Err(_) => Event::Ignored,
        },
        CanAnyFrame::Fd(f) => match Frame::new_fd(id(f.is_extended(), f.raw_id()), f.data()) {
            Ok(fr) => Event::Frame(fr),
            Err(_) => Event::Ignored,
        },
        CanAnyFrame::Remote(_) => Event::Ignored,
        CanAnyFrame::Error(e) => {
            let err = e.into_error();
            let bus_off = err.causes().any(|c| matches!(c, socketcan::errors::ErrorCause::BusOff));
            Event::Error {
                description: err.to_string(),
                bus_off,
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_round_trip_through_the_socketcan_types() {
        for f in [
            Frame::new(CanId::Standard(0x7FF), &[1, 2, 3]).unwrap(),
            Frame::new(CanId::Extended(0x18F02A80), &[0; 8]).unwrap(),
            Frame::new_fd(CanId::Standard(0x100), &[9; 24]).unwrap(),
            Frame::new(CanId::Extended(0x5), &[]).unwrap(),
        ] {
            assert_eq!(from_socketcan(to_socketcan(&f)), Event::Frame(f));
        }
    }

    #[test]
    fn a_bus_off_error_frame_says_so() {
        // CAN_ERR_BUSOFF is class bit 0x40.
        let e = socketcan::CanErrorFrame::new_error(0x40, &[]).unwrap();
        match from_socketcan(CanAnyFrame::Error(e)) {
            Event::Error { bus_off, description } => {
                assert!(bus_off, "{description}");
                assert!(description.contains("bus off"), "{description}");
            }
            other => panic!("{other:?}"),
        }
    }
}
