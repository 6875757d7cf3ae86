//! Where the table and the IMU are: URI parsing, opening serial ports and TCP connections, and the
//! [`open_table`] / [`open_imu`] factories.
//!
//! | URI | meaning |
//! | --- | --- |
//! | `acl+serial:///dev/ttyUSB0?baud=9600` | an ACUTROL3000 through an RS-232/Ethernet converter (default 9600 8N1, no flow control) |
//! | `acl+tcp://HOST[:PORT]` | an ACUTROL3000 on TCP (default port 9878) |
//! | `actidyn+tcp://HOST[:PORT]?user=1&code=1234` | an Actidyn controller on TCP (default port 62000; the login of `USR`) |
//! | `actidyn+serial:///dev/ttyUSB0?baud=9600` | the same bytes on a serial line (default 9600) |
//! | `aerosmith+serial:///dev/ttyUSB0?baud=9600` | an Ideal Aerosmith single-axis controller (default 9600 8N1) |
//! | `aerosmith+tcp://HOST:PORT` | the same bytes through a serial-to-Ethernet converter |
//! | `spibridge+serial:///dev/ttyACM0?baud=921600` | SPI-bridge IMU frames on a serial port (default baud 921600) |
//! | `spibridge+tcp://HOST:PORT` | SPI-bridge IMU frames on a TCP connection |
//! | `cia402+can://can0?nodes=1,2,3` | the table as three CiA 402 drives on a SocketCAN interface (Linux) |
//! | `j1939+can://can0?sa=0x80` | an IMU sending J1939-71 ARI and ACCS from source address `sa` (Linux) |
//! | `dbc+can://can0?dbc=FILE&map=FILE` | an IMU whose frames a DBC file and a signal mapping describe (Linux) |
//! | `spidev:///dev/spidev0.1?hz=2000000` | an ADIS1646x-style IMU on Linux spidev |
//!
//! Serial ports include Linux pseudo-terminals, which is how the simulator serves both streams.

use std::fmt;
use std::time::Duration;

use tokio::net::TcpStream;
#[cfg(feature = "serial")]
use tokio_serial::{SerialPort, SerialPortBuilderExt, SerialStream};
use url::{Host, Url};

use crate::acl::AclClient;
use crate::actidyn::{ActidynConfig, ActidynTable};
use crate::aerosmith::AerosmithTable;
use crate::can::cia402::{self, Cia402Config, Cia402Table};
#[cfg(feature = "dbc")]
use crate::can::dbc::DbcDecoder;
use crate::can::imu::{CanImu, FrameDecoder};
use crate::can::j1939::{self, J1939Decoder};
use crate::error::{Error, Result};
use crate::imu::{BridgeImu, ImuSource};
use crate::table::{AclTable, Table};

/// TM-9411 sets the ACUTROL3000's RS-232/Ethernet converter to 9600 8N1, no flow control: the serial
/// line carries the TCP byte stream, binary reply headers and all.
pub const ACL_DEFAULT_BAUD: u32 = 9600;
pub const SPIBRIDGE_DEFAULT_BAUD: u32 = 921_600;
/// No public source gives an Actidyn controller's serial settings: 9600, as the other tables.
pub const ACTIDYN_DEFAULT_BAUD: u32 = 9600;
/// The rate-table services: what [`open_table`] opens.
pub const TABLE_SERVICES: [Service; 4] = [Service::Acl, Service::Actidyn, Service::Aerosmith, Service::Cia402];
/// How long a TCP connect may take before the host counts as unreachable.
pub const CONNECT_TIMEOUT: Duration = Duration::from_secs(5);

/// What protocol a URI asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Service {
    /// ACUTROL Command Language: the rate table.
    Acl,
    /// The Actidyn controller's protocol: the rate table.
    Actidyn,
    /// The Ideal Aerosmith controller's protocol: a single-axis rate table.
    Aerosmith,
    /// SPI-bridge frames: the IMU.
    SpiBridge,
    /// A unit's own serial protocol (STIM300, Xsens, …): the IMU.
    SerialImu(crate::serial_imu::Protocol),
    /// CiA 402 drives on CAN: the table.
    Cia402,
    /// J1939-71 angular rate and acceleration messages on CAN: the IMU.
    J1939,
    /// DBC-described IMU frames on CAN.
    Dbc,
}

impl Service {
    fn transports(self) -> &'static str {
        match self {
            Service::Acl | Service::Actidyn | Service::Aerosmith | Service::SpiBridge | Service::SerialImu(_) => {
                "serial or tcp"
            }
            Service::Cia402 | Service::J1939 | Service::Dbc => "can",
        }
    }
}

/// Where to connect.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Endpoint {
    Serial {
        path: String,
        baud: u32,
    },
    Tcp {
        host: String,
        port: u16,
    },
    /// A SocketCAN interface such as `can0` or `vcan0`.
    Can {
        iface: String,
    },
}

/// A parsed URI.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Target {
    pub service: Service,
    pub endpoint: Endpoint,
    /// The query parameters of a CAN service, in order, for its driver to check (`nodes`, `sa`, `dbc`, …).
    pub params: Vec<(String, String)>,
}

impl fmt::Display for Service {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Service::Acl => "acl",
            Service::Actidyn => "actidyn",
            Service::Aerosmith => "aerosmith",
            Service::SpiBridge => "spibridge",
            Service::SerialImu(p) => p.name(),
            Service::Cia402 => "cia402",
            Service::J1939 => "j1939",
            Service::Dbc => "dbc",
        })
    }
}

/// Parses a table or IMU URI (see the module docs for the forms).
pub fn parse_uri(uri: &str) -> Result<Target> {
    let bad = |reason: String| Error::Uri {
        uri: uri.to_string(),
        reason,
    };
    let url = Url::parse(uri).map_err(|e| bad(format!("not a URI ({e})")))?;
    let (service, transport) = url
        .scheme()
        .split_once('+')
        .ok_or_else(|| bad(format!("unknown scheme `{}`, expected {SCHEMES}", url.scheme())))?;
    let service = match service {
        "acl" => Service::Acl,
        "actidyn" => Service::Actidyn,
        "aerosmith" => Service::Aerosmith,
        "spibridge" => Service::SpiBridge,
        "cia402" => Service::Cia402,
        "j1939" => Service::J1939,
        "dbc" => Service::Dbc,
        other => match other.parse() {
            Ok(p) => Service::SerialImu(p),
            Err(_) => return Err(bad(format!("unknown scheme `{}`, expected {SCHEMES}", url.scheme()))),
        },
    };
    let on_can = transport == "can";
    if on_can != (service.transports() == "can") {
        return Err(bad(format!(
            "`{service}` runs over {}, not `{transport}`",
            service.transports()
        )));
    }
    let mut baud = None;
    let mut params = Vec::new();
    for (key, value) in url.query_pairs() {
        if on_can {
            params.push((key.into_owned(), value.into_owned()));
            continue;
        }
        match (&*key, transport) {
            ("baud", "serial") => {
                let b: u32 = value
                    .parse()
                    .ok()
                    .filter(|&b| b > 0)
                    .ok_or_else(|| bad(format!("baud `{value}` is not a positive integer")))?;
                baud = Some(b);
            }
            ("baud", _) => return Err(bad("`baud` applies only to serial ports".into())),
            // The driver checks its own parameters.
            ("user" | "code", _) if service == Service::Actidyn => params.push((key.into_owned(), value.into_owned())),
            (_, _) if matches!(service, Service::SerialImu(_)) => params.push((key.into_owned(), value.into_owned())),
            _ => return Err(bad(format!("unknown parameter `{key}`"))),
        }
    }
    let endpoint = match transport {
        "serial" => {
            if url.host_str().is_some_and(|h| !h.is_empty()) {
                return Err(bad(format!(
                    "serial URIs take a device path and no host: write `{service}+serial:///dev/...` with three slashes"
                )));
            }
            let path = url.path();
            if path.is_empty() || path == "/" {
                return Err(bad("missing serial device path, e.g. /dev/ttyUSB0".into()));
            }
            let default = match service {
                Service::Acl => ACL_DEFAULT_BAUD,
                Service::Actidyn => ACTIDYN_DEFAULT_BAUD,
                Service::Aerosmith => crate::aerosmith::DEFAULT_BAUD,
                Service::SerialImu(p) => p.default_baud(),
                _ => SPIBRIDGE_DEFAULT_BAUD,
            };
            Endpoint::Serial {
                path: path.to_string(),
                baud: baud.unwrap_or(default),
            }
        }
        "tcp" => {
            let host = match url.host() {
                Some(Host::Domain("")) | None => return Err(bad("missing host".into())),
                Some(Host::Domain(d)) => d.to_string(),
                Some(Host::Ipv4(a)) => a.to_string(),
                Some(Host::Ipv6(a)) => a.to_string(),
            };
            let port = match service {
                Service::Acl => url.port().unwrap_or(crate::acl::DEFAULT_TCP_PORT),
                Service::Actidyn => url.port().unwrap_or(crate::actidyn::DEFAULT_TCP_PORT),
                _ => url.port().ok_or_else(|| bad("missing port: write HOST:PORT".into()))?,
            };
            if !matches!(url.path(), "" | "/") {
                return Err(bad(format!("unexpected path `{}` after HOST:PORT", url.path())));
            }
            Endpoint::Tcp { host, port }
        }
        "can" => {
            let iface = url.host_str().unwrap_or("");
            if iface.is_empty() {
                return Err(bad(format!(
                    "missing CAN interface: write `{service}+can://can0` (or vcan0)"
                )));
            }
            if !matches!(url.path(), "" | "/") || url.port().is_some() {
                return Err(bad("a CAN URI names only the interface, e.g. `can0`".into()));
            }
            Endpoint::Can {
                iface: iface.to_string(),
            }
        }
        _ => return Err(bad(format!("unknown scheme `{}`, expected {SCHEMES}", url.scheme()))),
    };
    Ok(Target {
        service,
        endpoint,
        params,
    })
}

const SCHEMES: &str = "acl+serial, acl+tcp, actidyn+tcp, actidyn+serial, aerosmith+serial, aerosmith+tcp, spibridge+serial, spibridge+tcp, stim300+serial, stim300+tcp, xsens+serial, xsens+tcp, vectornav+serial, vectornav+tcp, kvh+serial, kvh+tcp, epson+serial, epson+tcp, cia402+can, j1939+can, dbc+can or spidev";

fn open_err(uri: &str) -> impl FnOnce(std::io::Error) -> Error + '_ {
    move |source| Error::Open {
        uri: uri.to_string(),
        source,
    }
}

fn parse_for(uri: &str, want: &[Service]) -> Result<Target> {
    let target = parse_uri(uri)?;
    if !want.contains(&target.service) {
        let names: Vec<String> = want.iter().map(|s| format!("{s}+{}", s.transports())).collect();
        return Err(Error::Uri {
            uri: uri.to_string(),
            reason: format!("this is a {} URI, expected {}", target.service, names.join(", ")),
        });
    }
    Ok(target)
}

/// Opens a serial port: `exclusive` as ratectl opens the table's port alone, shared (a shared lock) as it
/// and its guardian both hold it.
#[cfg(feature = "serial")]
pub(crate) fn open_serial(uri: &str, path: &str, baud: u32, exclusive: bool) -> Result<SerialStream> {
    let port = tokio_serial::new(path, baud)
        .exclusive(exclusive)
        .open_native_async()
        .map_err(|e| open_err(uri)(e.into()))?;
    tracing::info!(uri, path, baud, exclusive, "opened serial port");
    Ok(port)
}

pub(crate) async fn connect_tcp(uri: &str, host: &str, port: u16) -> Result<TcpStream> {
    let stream = match tokio::time::timeout(CONNECT_TIMEOUT, TcpStream::connect((host, port))).await {
        Ok(r) => r.map_err(open_err(uri))?,
        Err(_) => {
            return Err(open_err(uri)(std::io::Error::new(
                std::io::ErrorKind::TimedOut,
                format!("no connection within {CONNECT_TIMEOUT:?}"),
            )))
        }
    };
    // Requests are one short line each; Nagle would only add latency.
    stream.set_nodelay(true).map_err(open_err(uri))?;
    tracing::info!(uri, "connected");
    Ok(stream)
}

/// What a guardian process (the controller's, which stops the table if the controller dies) holds of the
/// link of a table opened by [`open_table_guardable`].
#[derive(Debug)]
pub enum GuardHold {
    /// A duplicate of the TCP connection.
    Tcp(std::os::fd::OwnedFd),
    /// The serial port, which the guardian opens too ([`open_serial_shared`]).
    Serial { path: String, baud: u32 },
    /// A CAN table: a bus any process can reach, so the guardian opens the table itself from its URI when it
    /// has to act (the drives' own heartbeat applies too).
    Can,
    /// Nothing: the table was opened without a guardian in mind.
    None,
}

/// Opens a serial port with a shared lock: the table's port as the controller and its guardian both hold
/// it. A program that asks for the port exclusively (as ratectl does without a guardian) is still kept out.
#[cfg(feature = "serial")]
pub fn open_serial_shared(uri: &str, path: &str, baud: u32) -> Result<SerialStream> {
    open_serial(uri, path, baud, false)
}

/// [`open_table`], and what a guardian needs to hold the same link: for TCP a duplicate of the connection;
/// for serial the port's path, the port being opened shared ([`open_serial_shared`]).
pub async fn open_table_guardable(uri: &str, reply_timeout: Duration) -> Result<(Box<dyn Table>, GuardHold)> {
    open_table_with(uri, reply_timeout, true).await
}

/// The table driver of `uri`'s protocol on a link that is already open: the factory's last step, and how
/// the guardian drives the link it shares with the controller.
pub async fn table_on<S>(uri: &str, io: S, reply_timeout: Duration) -> Result<Box<dyn Table>>
where
    S: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin + Send + 'static,
{
    let target = parse_for(uri, &TABLE_SERVICES[..3])?;
    Ok(match target.service {
        Service::Actidyn => Box::new(ActidynTable::open(io, reply_timeout, &actidyn_config(uri, &target)?).await?),
        Service::Aerosmith => Box::new(AerosmithTable::open(io, reply_timeout).await?),
        _ => Box::new(AclTable::new(AclClient::new(io, reply_timeout))),
    })
}

/// The login of an `actidyn+…` URI's parameters.
fn actidyn_config(uri: &str, target: &Target) -> Result<ActidynConfig> {
    let mut config = ActidynConfig::default();
    for (k, v) in &target.params {
        config.set(k, v).map_err(|reason| Error::Uri {
            uri: uri.to_string(),
            reason,
        })?;
    }
    Ok(config)
}

/// Opens the rate table at `uri` (any of [`TABLE_SERVICES`], see the module's table).
pub async fn open_table(uri: &str, reply_timeout: Duration) -> Result<Box<dyn Table>> {
    Ok(open_table_with(uri, reply_timeout, false).await?.0)
}

/// The one way a table is opened; `guardable` shares a serial port and duplicates a TCP connection.
async fn open_table_with(uri: &str, reply_timeout: Duration, guardable: bool) -> Result<(Box<dyn Table>, GuardHold)> {
    let target = parse_for(uri, &TABLE_SERVICES)?;
    if target.service == Service::Actidyn {
        // Bad parameters are the URI's fault: said before anything is opened.
        actidyn_config(uri, &target)?;
    }
    if let Endpoint::Can { iface } = &target.endpoint {
        let mut config = Cia402Config::default();
        for (k, v) in &target.params {
            config.set(k, v).map_err(|reason| Error::Uri {
                uri: uri.to_string(),
                reason,
            })?;
        }
        let bus = open_can(uri, iface, &cia402::host_filters(&config))?;
        let hold = if guardable { GuardHold::Can } else { GuardHold::None };
        return Ok((Box::new(Cia402Table::open(bus, config).await?), hold));
    }
    match target.endpoint {
        #[cfg(not(feature = "serial"))]
        Endpoint::Serial { .. } => Err(crate::error::not_built(uri, "serial")),
        #[cfg(feature = "serial")]
        Endpoint::Serial { path, baud } => {
            let port = open_serial(uri, &path, baud, !guardable)?;
            // Drop whatever the table sent before we were listening, so the first reply is ours.
            if let Err(e) = port.clear(tokio_serial::ClearBuffer::Input) {
                tracing::warn!(uri, error = %e, "could not flush serial input");
            }
            let hold = if guardable {
                GuardHold::Serial { path, baud }
            } else {
                GuardHold::None
            };
            Ok((table_on(uri, port, reply_timeout).await?, hold))
        }
        Endpoint::Tcp { host, port } => {
            let stream = connect_tcp(uri, &host, port).await?;
            let hold = if guardable {
                GuardHold::Tcp(
                    std::os::fd::AsFd::as_fd(&stream)
                        .try_clone_to_owned()
                        .map_err(open_err(uri))?,
                )
            } else {
                GuardHold::None
            };
            Ok((table_on(uri, stream, reply_timeout).await?, hold))
        }
        Endpoint::Can { .. } => unreachable!("handled above"),
    }
}

/// How long a J1939 IMU has to answer the request for its NAME at open.
const J1939_NAME_WAIT: Duration = Duration::from_millis(300);

/// Opens the IMU bridge at `uri` (`spibridge+serial://...` or `spibridge+tcp://...`).
pub async fn open_imu(uri: &str) -> Result<Box<dyn ImuSource>> {
    if uri.starts_with("spidev:") {
        return crate::spi::open_spidev(uri);
    }
    if uri.starts_with("iio:") || uri.starts_with("iio+") {
        return crate::iio::open(uri).await;
    }
    if uri.starts_with("ros2:") {
        return crate::ros2::open(uri).await;
    }
    let target = parse_for(
        uri,
        &[Service::SpiBridge, Service::J1939, Service::Dbc]
            .into_iter()
            .chain(crate::serial_imu::Protocol::ALL.map(Service::SerialImu))
            .collect::<Vec<_>>(),
    )?;
    if let Endpoint::Can { iface } = &target.endpoint {
        return open_can_imu(uri, iface, &target).await;
    }
    // The unit's configuration is checked before anything is opened.
    let unit = match target.service {
        Service::SerialImu(p) => Some(p.config(uri, &target.params)?),
        _ => None,
    };
    let stream: Box<dyn ByteStream> = match target.endpoint {
        #[cfg(not(feature = "serial"))]
        Endpoint::Serial { .. } => return Err(crate::error::not_built(uri, "serial")),
        #[cfg(feature = "serial")]
        Endpoint::Serial { path, baud } => {
            let port = open_serial(uri, &path, baud, true)?;
            // Drop what the IMU sent while nobody listened (a controller that was killed, say): those
            // samples are of another time, and a run that took them for now would baseline the table at
            // rest on a table that was still braking.
            if let Err(e) = port.clear(tokio_serial::ClearBuffer::Input) {
                tracing::warn!(uri, error = %e, "could not flush serial input");
            }
            Box::new(port)
        }
        Endpoint::Tcp { host, port } => Box::new(connect_tcp(uri, &host, port).await?),
        Endpoint::Can { .. } => unreachable!("handled above"),
    };
    match unit {
        Some(cfg) => cfg.open(uri, stream).await,
        None => Ok(Box::new(BridgeImu::new(stream))),
    }
}

/// A byte-stream IMU link: a serial port or a TCP connection.
pub(crate) trait ByteStream: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin + Send {}
impl<T: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin + Send> ByteStream for T {}

/// The frame decoder a `j1939+can://` or `dbc+can://` URI asks for, and whether to keep the raw frames
/// (`raw=0` turns them off). Also decodes logs of other tools (`ratectl bench can-record --candump-log`).
fn can_decoder(uri: &str, target: &Target) -> Result<(Box<dyn FrameDecoder>, bool)> {
    let bad = |reason: String| Error::Uri {
        uri: uri.to_string(),
        reason,
    };
    let mut keep_raw = true;
    let (mut sa, mut dbc, mut map, mut fd) = (None, None, None, false);
    for (k, v) in &target.params {
        match (target.service, k.as_str()) {
            (_, "raw") => {
                keep_raw = match v.as_str() {
                    "1" | "true" => true,
                    "0" | "false" => false,
                    _ => return Err(bad(format!("raw `{v}`: expected 0 or 1"))),
                }
            }
            (Service::J1939, "sa") => sa = Some(j1939::parse_address(v).map_err(|e| bad(format!("sa: {e}")))?),
            (Service::Dbc, "dbc") => dbc = Some(v.clone()),
            (Service::Dbc, "map") => map = Some(v.clone()),
            (Service::Dbc, "fd") => {
                fd = match v.as_str() {
                    "1" | "true" => true,
                    "0" | "false" => false,
                    _ => return Err(bad(format!("fd `{v}`: expected 0 or 1"))),
                }
            }
            _ => return Err(bad(format!("unknown parameter `{k}` for {}", target.service))),
        }
    }
    let decoder: Box<dyn FrameDecoder> = match target.service {
        Service::J1939 => {
            Box::new(J1939Decoder::new(sa.ok_or_else(|| {
                bad("missing sa=, the IMU's source address (e.g. sa=0x80)".into())
            })?))
        }
        #[cfg(not(feature = "dbc"))]
        Service::Dbc => {
            // The parameters were checked above, so that a URI's mistakes show on any build.
            let _ = (dbc, map, fd);
            return Err(crate::error::not_built(uri, "dbc"));
        }
        #[cfg(feature = "dbc")]
        Service::Dbc => match (dbc, map) {
            (None, None) => Box::new(DbcDecoder::shipped(fd)?),
            (Some(d), Some(m)) if !fd => Box::new(DbcDecoder::from_files(
                std::path::Path::new(&d),
                std::path::Path::new(&m),
            )?),
            (Some(_), Some(_)) => {
                return Err(bad(
                    "fd= selects the shipped DBC's FD frame; a DBC of yours says itself".into(),
                ))
            }
            _ => {
                return Err(bad(
                    "give both dbc=FILE and map=FILE, or neither for ratectl's own IMU messages".into(),
                ))
            }
        },
        other => return Err(bad(format!("{other} is not an IMU on CAN"))),
    };
    Ok((decoder, keep_raw))
}

/// The decoder of a CAN IMU URI on its own, without opening the interface.
pub fn can_frame_decoder(uri: &str) -> Result<Box<dyn FrameDecoder>> {
    let target = parse_for(uri, &[Service::J1939, Service::Dbc])?;
    Ok(can_decoder(uri, &target)?.0)
}

async fn open_can_imu(uri: &str, iface: &str, target: &Target) -> Result<Box<dyn ImuSource>> {
    let (decoder, keep_raw) = can_decoder(uri, target)?;
    let bus = open_can(uri, iface, &decoder.filters())?;
    tracing::info!(uri, "listening for IMU frames");
    let mut imu = CanImu::new(bus.rx, decoder, keep_raw);
    let sa = target
        .params
        .iter()
        .find(|(k, _)| k == "sa")
        .and_then(|(_, v)| j1939::parse_address(v).ok());
    if let (Service::J1939, Some(sa)) = (target.service, sa) {
        // The unit's NAME is its identity: ask for it (a Request for Address Claimed, from the null address,
        // as J1939-81 allows a node without an address to), and wait briefly for the answer.
        let request = j1939::encode_request(j1939::PGN_ADDRESS_CLAIMED, sa, j1939::NULL_ADDRESS)?;
        match bus.tx.send(&request).await {
            Ok(()) => {
                if !imu.await_identity(J1939_NAME_WAIT).await? {
                    tracing::info!(uri, "the IMU did not claim its address: no identity from its NAME");
                }
            }
            Err(e) => tracing::warn!(uri, error = %crate::chain(&e), "cannot ask the IMU for its NAME"),
        }
    }
    Ok(Box::new(imu))
}

#[cfg(all(target_os = "linux", feature = "can"))]
fn open_can(uri: &str, iface: &str, filters: &[crate::can::Filter]) -> Result<crate::can::Bus> {
    crate::can::socket::open_filtered(iface, filters).map_err(|e| match e {
        Error::Open { source, .. } => Error::Open {
            uri: uri.to_string(),
            source,
        },
        e => e,
    })
}

#[cfg(all(not(target_os = "linux"), feature = "can"))]
fn open_can(uri: &str, _iface: &str, _filters: &[crate::can::Filter]) -> Result<crate::can::Bus> {
    Err(Error::Uri {
        uri: uri.to_string(),
        reason: "CAN needs Linux (SocketCAN)".into(),
    })
}

#[cfg(not(feature = "can"))]
fn open_can(uri: &str, _iface: &str, _filters: &[crate::can::Filter]) -> Result<crate::can::Bus> {
    Err(crate::error::not_built(uri, "can"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bridge::Burst;
    use tokio::io::{AsyncBufReadExt, AsyncReadExt, AsyncWriteExt, BufReader};

    fn uri_err(uri: &str) -> String {
        match parse_uri(uri) {
            Err(e @ Error::Uri { .. }) => e.to_string(),
            other => panic!("{uri}: expected Error::Uri, got {other:?}"),
        }
    }

    #[test]
    fn parses_the_four_forms_with_defaults() {
        assert_eq!(
            parse_uri("acl+serial:///dev/ttyUSB0").unwrap(),
            Target {
                service: Service::Acl,
                endpoint: Endpoint::Serial {
                    path: "/dev/ttyUSB0".into(),
                    baud: 9600
                },
                params: vec![],
            }
        );
        assert_eq!(
            parse_uri("spibridge+serial:///dev/ttyACM0").unwrap().endpoint,
            Endpoint::Serial {
                path: "/dev/ttyACM0".into(),
                baud: 921_600
            }
        );
        assert_eq!(
            parse_uri("acl+serial:///dev/pts/7?baud=115200").unwrap().endpoint,
            Endpoint::Serial {
                path: "/dev/pts/7".into(),
                baud: 115_200
            }
        );
        assert_eq!(
            parse_uri("acl+tcp://192.168.53.1").unwrap().endpoint,
            Endpoint::Tcp {
                host: "192.168.53.1".into(),
                port: 9878
            }
        );
        assert_eq!(
            parse_uri("acl+tcp://127.0.0.1:5025").unwrap().endpoint,
            Endpoint::Tcp {
                host: "127.0.0.1".into(),
                port: 5025
            }
        );
        let t = parse_uri("spibridge+tcp://[::1]:6000").unwrap();
        assert_eq!(t.service, Service::SpiBridge);
        assert_eq!(
            t.endpoint,
            Endpoint::Tcp {
                host: "::1".into(),
                port: 6000
            }
        );
    }

    #[test]
    fn vendor_table_uris_take_their_defaults_and_parameters() {
        let t = parse_uri("actidyn+tcp://192.168.100.11?user=2&code=4321").unwrap();
        assert_eq!(t.service, Service::Actidyn);
        assert_eq!(
            t.endpoint,
            Endpoint::Tcp {
                host: "192.168.100.11".into(),
                port: 62000
            }
        );
        assert_eq!(t.params, [("user".into(), "2".into()), ("code".into(), "4321".into())]);
        let t = parse_uri("actidyn+serial:///dev/ttyS0").unwrap();
        assert_eq!(
            t.endpoint,
            Endpoint::Serial {
                path: "/dev/ttyS0".into(),
                baud: 9600
            }
        );
        let t = parse_uri("aerosmith+serial:///dev/ttyUSB0?baud=19200").unwrap();
        assert_eq!(
            (t.service, t.endpoint),
            (
                Service::Aerosmith,
                Endpoint::Serial {
                    path: "/dev/ttyUSB0".into(),
                    baud: 19200
                }
            )
        );
        let t = parse_uri("aerosmith+tcp://10.0.0.5:4001").unwrap();
        assert_eq!(
            t.endpoint,
            Endpoint::Tcp {
                host: "10.0.0.5".into(),
                port: 4001
            }
        );
        assert!(uri_err("aerosmith+tcp://10.0.0.5").contains("missing port"));
        assert!(uri_err("aerosmith+serial:///dev/x?code=1").contains("unknown parameter `code`"));
        assert!(uri_err("actidyn+can://can0").contains("runs over serial or tcp"));
    }

    #[tokio::test]
    async fn a_bad_actidyn_login_is_refused_before_connecting() {
        // Port 1 would refuse the connection: the parameter error comes first.
        for (uri, says) in [
            (
                "actidyn+tcp://127.0.0.1:1?code=12%2034",
                "code `12 34` must be letters and digits",
            ),
            ("actidyn+tcp://127.0.0.1:1?user=0", "user `0` is not a user level"),
            ("actidyn+tcp://127.0.0.1:1?level=1", "unknown parameter `level`"),
        ] {
            let e = open_table(uri, Duration::from_secs(1)).await.err().unwrap().to_string();
            assert!(e.contains(says), "{uri}: {e}");
        }
    }

    #[test]
    fn can_uris_keep_their_parameters_for_the_driver() {
        let t = parse_uri("cia402+can://vcan0?nodes=1,2,3&counts_per_deg=1000,1000,2000").unwrap();
        assert_eq!(t.service, Service::Cia402);
        assert_eq!(t.endpoint, Endpoint::Can { iface: "vcan0".into() });
        assert_eq!(
            t.params,
            vec![
                ("nodes".to_string(), "1,2,3".to_string()),
                ("counts_per_deg".to_string(), "1000,1000,2000".to_string())
            ]
        );
        let t = parse_uri("dbc+can://can0?dbc=/etc/imu.dbc&map=imu.toml").unwrap();
        assert_eq!(t.service, Service::Dbc);
        assert_eq!(t.params[0], ("dbc".to_string(), "/etc/imu.dbc".to_string()));
        assert_eq!(parse_uri("j1939+can://can1?sa=0x80").unwrap().service, Service::J1939);
        assert!(uri_err("j1939+can://?sa=1").contains("missing CAN interface"));
        assert!(uri_err("cia402+tcp://h:1").contains("runs over can"));
        assert!(uri_err("acl+can://can0").contains("runs over serial or tcp"));
        assert!(uri_err("dbc+can://can0/x").contains("names only the interface"));
    }

    #[test]
    fn can_imu_parameters_are_checked_before_the_interface_is_opened() {
        let err = |uri: &str| can_frame_decoder(uri).err().expect(uri).to_string();
        assert!(can_frame_decoder("j1939+can://can0?sa=0x80").is_ok());
        assert!(can_frame_decoder("dbc+can://can0").is_ok());
        assert!(can_frame_decoder("dbc+can://can0?fd=1&raw=0").is_ok());
        assert!(err("j1939+can://can0").contains("missing sa="));
        assert!(err("j1939+can://can0?sa=0x1FF").contains("sa:"));
        assert!(err("j1939+can://can0?sa=1&dbc=x").contains("unknown parameter `dbc`"));
        assert!(err("dbc+can://can0?map=m.toml").contains("give both dbc=FILE and map=FILE"));
        assert!(err("dbc+can://can0?raw=maybe").contains("raw `maybe`"));
        assert!(err("dbc+can://can0?dbc=/no/such.dbc&map=/no/such.toml").contains("/no/such.dbc"));
        assert!(err("cia402+can://can0").contains("expected j1939+can, dbc+can"));
    }

    #[tokio::test]
    async fn cia402_parameters_are_checked_before_the_interface_is_opened() {
        let t = Duration::from_secs(1);
        let e = open_table("cia402+can://can0?nodes=1,2", t).await.err().unwrap();
        assert!(e.to_string().contains("expected 3 node ids"), "{e}");
        let e = open_table("cia402+can://can0?speed=1", t).await.err().unwrap();
        assert!(e.to_string().contains("unknown parameter `speed`"), "{e}");
        let e = open_table("cia402+can://nosuchcan9", t).await.err().unwrap();
        assert!(
            matches!(&e, Error::Open { uri, .. } if uri.contains("nosuchcan9")),
            "{e:?}"
        );
    }

    #[tokio::test]
    async fn a_can_interface_that_does_not_exist_is_an_open_error_naming_the_uri() {
        let e = open_imu("j1939+can://nosuchcan9?sa=0x80").await.err().unwrap();
        assert!(
            matches!(&e, Error::Open { uri, .. } if uri.contains("nosuchcan9")),
            "{e:?}"
        );
    }

    #[test]
    fn bad_uris_name_the_problem() {
        let e = uri_err("http://host:1");
        assert!(
            e.contains("http://host:1") && e.contains("unknown scheme `http`"),
            "{e}"
        );
        assert!(uri_err("acl+udp://h:1").contains("unknown scheme `acl+udp`"));
        assert!(uri_err("imu+tcp://h:1").contains("unknown scheme"));
        assert!(uri_err("spibridge+tcp://localhost").contains("missing port"));
        assert!(
            uri_err("acl+tcp://:5025").contains("not a URI") || uri_err("acl+tcp://:5025").contains("missing host")
        );
        assert!(uri_err("acl+serial://").contains("missing serial device path"));
        assert!(uri_err("acl+serial://dev/ttyUSB0").contains("three slashes"));
        assert!(uri_err("acl+serial:///dev/ttyUSB0?baud=fast").contains("baud `fast`"));
        assert!(uri_err("acl+serial:///dev/ttyUSB0?baud=0").contains("baud `0`"));
        assert!(uri_err("acl+tcp://h:1?baud=9600").contains("only to serial"));
        assert!(uri_err("acl+serial:///dev/x?parity=odd").contains("unknown parameter `parity`"));
        assert!(uri_err("/dev/ttyUSB0").contains("not a URI"));
    }

    #[tokio::test]
    async fn wrong_service_and_unreachable_targets() {
        let e = open_table("spibridge+tcp://127.0.0.1:1", Duration::from_secs(1))
            .await
            .err()
            .unwrap();
        assert!(e.to_string().contains("spibridge URI"), "{e}");
        let e = open_imu("spibridge+serial:///dev/does-not-exist").await.err().unwrap();
        assert!(
            matches!(&e, Error::Open { uri, .. } if uri.contains("does-not-exist")),
            "{e:?}"
        );
        // A port nobody listens on: bind one, learn its number, close it.
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let uri = format!("acl+tcp://127.0.0.1:{port}");
        let e = open_table(&uri, Duration::from_secs(1)).await.err().unwrap();
        assert!(matches!(&e, Error::Open { .. }), "{e:?}");
        assert!(e.to_string().contains(&uri), "{e}");
    }

    #[tokio::test]
    async fn table_and_imu_over_tcp() {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let server = tokio::spawn(async move {
            let (sock, _) = listener.accept().await.unwrap();
            let mut sock = BufReader::new(sock);
            let mut line = String::new();
            sock.read_line(&mut line).await.unwrap();
            assert_eq!(line, "*IDN?\n");
            sock.get_mut()
                .write_all(&crate::acl::frame::encode(0, b"SIM\r\n"))
                .await
                .unwrap();
            // Second connection: the IMU stream.
            let (mut imu, _) = listener.accept().await.unwrap();
            for c in [65535u16, 0] {
                imu.write_all(&Burst::from_si([0.5; 3], [1.0; 3], 30.0, c, 0).encode())
                    .await
                    .unwrap();
            }
        });
        let mut table = open_table(&format!("acl+tcp://{addr}"), Duration::from_secs(2))
            .await
            .unwrap();
        assert_eq!(table.identify().await.unwrap(), "SIM");
        let mut imu = open_imu(&format!("spibridge+tcp://{addr}")).await.unwrap();
        let mut out = Vec::new();
        while out.len() < 2 {
            imu.read_samples(&mut out).await.unwrap();
        }
        assert_eq!(out.iter().map(|s| s.counter).collect::<Vec<_>>(), vec![65535, 65536]);
        server.await.unwrap();
        assert!(matches!(imu.read_samples(&mut out).await, Err(Error::Disconnected)));
    }

    #[tokio::test]
    async fn imu_over_pty() {
        let (mut master, slave) = SerialStream::pair().expect("pty pair");
        let path = slave.name().expect("pty slave has a path");
        let mut imu = open_imu(&format!("spibridge+serial://{path}")).await.unwrap();
        let frames: Vec<u8> = (10..20u16)
            .flat_map(|c| Burst::from_si([c as f64, 0.0, 0.0], [0.0, 0.0, 1.0], 25.0, c, 0).encode())
            .collect();
        master.write_all(&frames).await.unwrap();
        let mut out = Vec::new();
        while out.len() < 10 {
            tokio::time::timeout(Duration::from_secs(5), imu.read_samples(&mut out))
                .await
                .expect("samples through the pty")
                .unwrap();
        }
        assert_eq!(
            out.iter().map(|s| s.counter).collect::<Vec<_>>(),
            (10..20).collect::<Vec<_>>()
        );
        assert!((out[3].gyro_dps[0] - 13.0).abs() < 1e-6);
        // Raw mode: bytes such as 0x0D, 0x11 or 0x03 must arrive untouched, so no frame was lost.
        assert_eq!(imu.stats().bytes_dropped, 0);
        assert_eq!(imu.stats().crc_errors, 0);
        drop(slave);
    }

    #[tokio::test]
    async fn table_over_pty_ignores_stale_input() {
        let (mut master, slave) = SerialStream::pair().expect("pty pair");
        let path = slave.name().expect("pty slave has a path");
        // Noise queued before the client opens the port must not be taken as a reply.
        master
            .write_all(&crate::acl::frame::encode(301, b"stale\r\n"))
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(50)).await;
        let mut table = open_table(&format!("acl+serial://{path}?baud=115200"), Duration::from_secs(5))
            .await
            .unwrap();
        let server = tokio::spawn(async move {
            let mut got = Vec::new();
            let mut b = [0u8];
            while !got.ends_with(b"\n") {
                master.read_exact(&mut b).await.unwrap();
                got.push(b[0]);
            }
            assert_eq!(got, b":Mode ALL,Off\n");
            master.write_all(&crate::acl::frame::encode(0, b"\r\n")).await.unwrap();
            master
        });
        table
            .set_mode(crate::table::AxisSel::All, crate::table::Mode::Off)
            .await
            .unwrap();
        let _master = server.await.unwrap();
        drop(slave);
    }
}
