//! The one error type of the drivers crate: every failure names the command, URI or reply it concerns.
//!
//! An underlying error (the I/O error of an open, the receive error that closed a bus) is the `source()` of
//! the variant and is not repeated in its message: print the chain (`{:#}` of an `anyhow::Error`, or
//! [`chain`]) to see it.

use std::sync::Arc;

/// What went wrong talking to the table or the IMU bridge.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The table answered with a non-zero error code in the reply header.
    #[error("ACL command `{command}` rejected: error {code}: {text}")]
    Acl { code: u32, text: String, command: String },
    /// No whole reply arrived within the reply timeout; `arrived` says what did.
    #[error("no whole reply to `{command}` within the reply timeout ({arrived})")]
    Timeout { command: String, arrived: String },
    /// The table answered a command with a refusal (an Ideal Aerosmith `?` reply).
    #[error("the table refused `{command}`: `{reply}`")]
    Refused { command: String, reply: String },
    /// The peer closed the connection (EOF, or a hung-up pseudo-terminal).
    #[error("connection closed by the peer")]
    Disconnected,
    /// A reply that does not have the shape the command calls for.
    #[error("malformed reply to `{command}`: {what} (reply was `{reply}`)")]
    Protocol {
        command: String,
        reply: String,
        what: String,
    },
    /// A reply with a byte that is not ASCII: one corrupted on the line, so the request is worth sending again.
    #[error("malformed reply to `{command}`: reply not ASCII (corrupted on the line?) (reply was `{reply}`)")]
    NotAscii { command: String, reply: String },
    /// A byte stream that carries bytes and not one valid frame: the link's bit rate or the protocol is wrong.
    #[error(
        "{bytes} bytes in {seconds:.1} s and not one valid frame: a wrong baud rate, or a unit speaking another \
         protocol or output format than the URI says"
    )]
    Noise { bytes: u64, seconds: f64 },
    /// A unit whose messages check but lack what ratectl needs: it is configured for other output.
    #[error(
        "{frames} messages in {seconds:.1} s with a valid check and not one with the fields ratectl needs: the \
         unit's output configuration is not the one the URI says ({needs})"
    )]
    Unusable { frames: u64, seconds: f64, needs: String },
    /// A URI that cannot be used: unknown scheme, missing host/port/path, bad parameter.
    #[error("bad URI `{uri}`: {reason}")]
    Uri { uri: String, reason: String },
    /// A ROS 2 topic that does not give what an IMU source needs.
    #[error("ROS 2 topic `{topic}` (domain {domain}): {reason}")]
    Ros2 { topic: String, domain: u16, reason: String },
    /// A well-formed URI whose port or host could not be opened.
    #[error("cannot open `{uri}`")]
    Open {
        uri: String,
        #[source]
        source: std::io::Error,
    },
    /// A caller-supplied value the table protocol cannot carry (axis out of range, NaN, newline, ...).
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    /// A CAN bus or a CANopen drive failed: bus-off, a closed bus, a node that does not answer or is not ready.
    #[error(transparent)]
    Can(#[from] CanError),
    /// A DBC file or its signal mapping that cannot be used; `file` names the file (or `<string>`).
    #[error("{file}: {reason}")]
    Dbc { file: String, reason: String },
    /// A CANopen node refused an SDO request (CiA 301 abort code).
    #[error("SDO abort from node {node} (axis {axis}) for {index:04X}:{sub:02X}: {code:#010x} {reason}")]
    Sdo {
        node: u8,
        axis: u8,
        index: u16,
        sub: u8,
        code: u32,
        reason: &'static str,
    },
    /// An IIO device that cannot be used: `what` names the attribute, channel or file.
    #[error("IIO device `{device}`, {what}: {reason}")]
    Iio {
        device: String,
        what: String,
        reason: String,
    },
    /// Any other I/O failure on an open connection.
    #[error("I/O error")]
    Io(#[from] std::io::Error),
}

/// What went wrong on a CAN bus or with a CiA 402 drive on it. `drive` names the node and its axis, as in
/// `node 3 (axis 3, outer)`. Every message starts with `CAN: `, the prefix of every CAN failure.
#[derive(Debug, thiserror::Error)]
pub enum CanError {
    /// The controller went bus-off while the IMU was being read.
    #[error(
        "CAN: the controller went bus-off ({description}); it receives nothing until the interface is restarted \
         (e.g. `ip link set can0 type can restart-ms 100`)"
    )]
    BusOff { description: String },
    /// The interface is bus-off: a request to a drive cannot be sent.
    #[error("CAN: CAN interface is bus-off ({description}): nothing can be sent")]
    BusOffNoSend { description: String },
    /// The bus's receive task stopped on this receive error.
    #[error("CAN: CAN bus closed")]
    Closed {
        #[source]
        source: Arc<Error>,
    },
    /// The receive task ended while a request waited for its reply (on the receive error, when there was one).
    #[error("CAN: CAN receive task ended")]
    ReceiveTaskEnded {
        #[source]
        source: Option<Arc<Error>>,
    },
    /// No SDO reply within the SDO timeout.
    #[error("CAN: {drive} did not answer SDO {kind} of {index:04X}:{sub:02X} within {timeout_ms} ms")]
    SdoTimeout {
        drive: String,
        kind: &'static str,
        index: u16,
        sub: u8,
        timeout_ms: u128,
    },
    /// The first SDO request to a drive got no reply: the node is absent rather than slow.
    #[error(
        "CAN: {drive} does not answer (no SDO reply within {timeout_ms} ms): is it powered, on this bus, with this id?"
    )]
    NoAnswer { drive: String, timeout_ms: u128 },
    /// The node's device type (0x1000) is not CiA 402.
    #[error("CAN: {drive} is not a CiA 402 drive (device type {device_type:#010x})")]
    NotCia402 { drive: String, device_type: u32 },
    /// No TPDO from the node after it was started.
    #[error("CAN: {drive} sends no TPDO after NMT start (expected COB-ID {cob_id:#05x})")]
    NoTpdoAfterStart { drive: String, cob_id: u16 },
    /// No TPDO1 yet, so there is no state to report.
    #[error("CAN: no TPDO1 received from {drive}")]
    NoTpdo1 { drive: String },
    /// An SDO reply of the wrong kind (`reply` is its debug form).
    #[error("CAN: {drive} answered {kind} of {index:04X}:{sub:02X} with {reply}")]
    UnexpectedSdoReply {
        drive: String,
        kind: &'static str,
        index: u16,
        sub: u8,
        reply: String,
    },
    /// The node's heartbeat was lost or it left operational (`why` says which); latched until faults are reset.
    #[error("CAN: {why}; reset faults once it is back")]
    NodeLost { why: String },
    /// The drive is in Fault or Fault reaction active.
    #[error("CAN: {drive}: fault latched ({state}), reset faults first")]
    FaultLatched { drive: String, state: String },
    /// The drive cannot be enabled from its state (Not ready to switch on).
    #[error("CAN: {drive}: {state}")]
    CannotEnable { drive: String, state: String },
    /// The state machine did not reach Operation enabled.
    #[error("CAN: {drive} did not reach Operation enabled (stays in {state})")]
    NotEnabled { drive: String, state: String },
    /// A demand to a drive that is not enabled.
    #[error("CAN: {drive} not ready: {state} (interlock open)")]
    InterlockOpen { drive: String, state: String },
    /// A demand to a drive in another mode of operation.
    #[error("CAN: {drive} not ready: not in {mode} mode")]
    WrongMode { drive: String, mode: String },
    /// A position set point the drive did not acknowledge.
    #[error("CAN: {drive} did not acknowledge the set point {position_deg}° (statusword bit 12)")]
    SetPointNotAcknowledged { drive: String, position_deg: f64 },
}

pub type Result<T> = std::result::Result<T, Error>;

/// An error and its sources, `: `-separated (what `{:#}` prints for an `anyhow::Error`), for the places that
/// keep an error as text: a fault queue, an event, a log line.
pub fn chain(e: &(dyn std::error::Error + 'static)) -> String {
    let mut out = e.to_string();
    let mut cause = e.source();
    while let Some(c) = cause {
        out.push_str(": ");
        out.push_str(&c.to_string());
        cause = c.source();
    }
    out
}

/// Maps the ways a connection reports that the other side went away onto [`Error::Disconnected`].
///
/// A pseudo-terminal whose master side closed answers reads with EIO rather than EOF, which is what
/// the simulator's ptys do when it exits.
pub(crate) fn io_error(e: std::io::Error) -> Error {
    use std::io::ErrorKind;
    const EIO: i32 = 5;
    match e.kind() {
        ErrorKind::UnexpectedEof
        | ErrorKind::BrokenPipe
        | ErrorKind::ConnectionReset
        | ErrorKind::ConnectionAborted => Error::Disconnected,
        _ if cfg!(unix) && e.raw_os_error() == Some(EIO) => Error::Disconnected,
        _ => Error::Io(e),
    }
}

/// The error for a URI whose transport this build of the crate leaves out (a cargo feature that is off).
#[allow(dead_code)] // Used only by builds with some transport feature off.
pub(crate) fn not_built(uri: &str, feature: &str) -> Error {
    Error::Uri {
        uri: uri.to_string(),
        reason: format!("this build of ratectl-drivers has no `{feature}` transport (cargo feature `{feature}`)"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cause_is_the_source_and_not_repeated_in_the_message() {
        let e = Error::Open {
            uri: "acl+serial:///dev/ttyX".into(),
            source: std::io::Error::new(std::io::ErrorKind::NotFound, "no such device"),
        };
        assert_eq!(e.to_string(), "cannot open `acl+serial:///dev/ttyX`");
        assert_eq!(chain(&e), "cannot open `acl+serial:///dev/ttyX`: no such device");

        // The receive error that closed a bus stays reachable from every later failure.
        let closed: Error = CanError::Closed {
            source: Arc::new(Error::Io(std::io::Error::other("interface went down"))),
        }
        .into();
        assert_eq!(closed.to_string(), "CAN: CAN bus closed");
        assert_eq!(chain(&closed), "CAN: CAN bus closed: I/O error: interface went down");
        let ended: Error = CanError::ReceiveTaskEnded { source: None }.into();
        assert_eq!(chain(&ended), "CAN: CAN receive task ended");
    }
}
