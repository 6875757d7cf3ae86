//! The temperature chamber as the controller sees it: its Modbus register map ([`RegisterMap`]), its limits
//! ([`ChamberLimits`]), the object-safe async [`Chamber`] trait, and [`ModbusChamber`], which speaks Modbus TCP
//! or Modbus RTU (serial) through tokio-modbus. [`open_chamber`] builds one from a URI:
//!
//! | URI | meaning |
//! | --- | --- |
//! | `modbus+tcp://HOST:PORT?unit=1` | Modbus TCP (port 502 when omitted) |
//! | `modbus+serial:///dev/ttyUSB1?baud=9600&unit=1` | Modbus RTU on a serial port, 8 data bits; `parity=none\|even\|odd` and `stop_bits=1\|2` optional (default 9600 8N1) |
//!
//! The default register map is modelled on the Watlow Series F4 ramping controller common on test chambers:
//! the set point is its "Set Point 1" (holding register 300) and the process value its "Input 1" (holding
//! register 100), both signed 16-bit in tenths of a degree. The F4 ramps and starts through profiles rather than
//! through single registers, so the ramp-rate, run/stop and alarm-word entries of the default map are this
//! map's own; every entry can be remapped per site (`[chamber.register_map]` in the station configuration).
//!
//! Safety: every command checks the value against the [`ChamberLimits`] before anything is written, and
//! [`Chamber::run`] checks the set point and ramp rate the controller holds before it starts it. Every request has
//! a timeout, so a chamber that does not answer gives [`ChamberError::Timeout`] rather than a hang; after a
//! timeout or a link error the next request opens the connection anew (a late reply to the abandoned request
//! would otherwise be taken for the next one's).

use std::fmt;
use std::time::Duration;

use async_trait::async_trait;
use serde::{Deserialize, Serialize};
#[cfg(feature = "modbus")]
use tokio::net::TcpStream;
#[cfg(feature = "modbus")]
use tokio_modbus::client::{Context, Reader, Writer};
#[cfg(feature = "modbus")]
use tokio_modbus::Slave;
use url::{Host, Url};

/// The baud rate of `modbus+serial` when the URI gives none.
pub const MODBUS_DEFAULT_BAUD: u32 = 9600;
/// The port of `modbus+tcp` when the URI gives none.
pub const MODBUS_TCP_DEFAULT_PORT: u16 = 502;
/// The baud rates a `modbus+serial` URI accepts (the usual Modbus RTU rates; anything else is taken for a typo).
pub const STANDARD_BAUDS: [u32; 12] = [
    300, 600, 1200, 2400, 4800, 9600, 14400, 19200, 38400, 57600, 115_200, 230_400,
];

/// What went wrong with the chamber: every message names the URI, register, value or limit concerned.
#[derive(Debug, thiserror::Error)]
pub enum ChamberError {
    /// A URI that cannot be used: unknown scheme, missing host or path, bad or unknown parameter.
    #[error("bad chamber URI `{uri}`: {reason}")]
    Uri { uri: String, reason: String },
    /// A register map or limits that cannot be used.
    #[error("chamber configuration: {0}")]
    Config(String),
    /// A command refused before anything was written: the value is outside the chamber's limits.
    #[error("chamber command refused: {0}")]
    Limit(String),
    /// No reply within the per-request timeout.
    #[error("chamber did not answer {what} within {timeout_ms} ms")]
    Timeout { what: String, timeout_ms: u128 },
    /// The connection failed or the reply was not Modbus.
    #[error("chamber link lost during {what}: {reason}")]
    Link { what: String, reason: String },
    /// The controller answered with a Modbus exception (it refused the request).
    #[error("chamber refused {what}: Modbus exception {code}")]
    Exception { what: String, code: String },
    /// A well-formed URI whose port or host could not be opened.
    #[error("cannot open chamber `{uri}`")]
    Open {
        uri: String,
        #[source]
        source: std::io::Error,
    },
}

pub type Result<T, E = ChamberError> = std::result::Result<T, E>;

/// The Modbus table a register lives in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RegisterKind {
    /// Holding register: 16 bits, read (function 3) and written (function 6).
    Holding,
    /// Input register: 16 bits, read-only (function 4).
    Input,
    /// Coil: one bit, read (function 1) and written (function 5).
    Coil,
}

impl fmt::Display for RegisterKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            RegisterKind::Holding => "holding",
            RegisterKind::Input => "input",
            RegisterKind::Coil => "coil",
        })
    }
}

/// One entry of the register map.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Register {
    /// The protocol address (the 0-based PDU address, what pymodbus and minimalmodbus call the address).
    pub address: u32,
    pub kind: RegisterKind,
    /// Engineering units per least significant bit (°C or °C/min per LSB): required for temperatures and
    /// the ramp rate, absent for the run flag and the alarm word.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scale: Option<f64>,
}

impl Register {
    /// A holding register with a scale.
    pub const fn holding(address: u16, scale: f64) -> Register {
        Register {
            address: address as u32,
            kind: RegisterKind::Holding,
            scale: Some(scale),
        }
    }

    /// A holding register without a scale (a flag or a bit field).
    pub const fn holding_word(address: u16) -> Register {
        Register {
            address: address as u32,
            kind: RegisterKind::Holding,
            scale: None,
        }
    }

    fn scale_or_one(&self) -> f64 {
        self.scale.unwrap_or(1.0)
    }

    /// The 16-bit address (valid once [`RegisterMap::validate`] has passed).
    pub fn addr(&self) -> u16 {
        u16::try_from(self.address).unwrap_or(u16::MAX)
    }

    /// The raw word for `value` in engineering units: `value / scale` rounded, as a signed 16-bit word; `None`
    /// when it does not fit.
    pub fn encode(&self, value: f64) -> Option<u16> {
        let raw = (value / self.scale_or_one()).round();
        if raw.is_finite() && raw >= f64::from(i16::MIN) && raw <= f64::from(i16::MAX) {
            Some(raw as i16 as u16)
        } else {
            None
        }
    }

    /// The value in engineering units of a raw word read as signed 16-bit.
    pub fn decode(&self, raw: u16) -> f64 {
        let raw = f64::from(raw as i16);
        let scale = self.scale_or_one();
        // A scale of 1/N (0.1, 0.01): dividing by N is correctly rounded, so 453 tenths read 45.3, not
        // 45.300000000000004.
        let per_unit = (1.0 / scale).round();
        if per_unit >= 1.0 && (per_unit * scale - 1.0).abs() < 1e-12 {
            raw / per_unit
        } else {
            raw * scale
        }
    }
}

impl fmt::Display for Register {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.kind {
            RegisterKind::Coil => write!(f, "coil {}", self.address),
            k => write!(f, "{k} register {}", self.address),
        }
    }
}

/// Where the chamber controller keeps each quantity. The default is the Watlow Series F4-style map of the
/// module docs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RegisterMap {
    /// The set point, °C (written): holding.
    pub set_point: Register,
    /// The process value: the air temperature, °C (read): holding or input.
    pub process_value: Register,
    /// The ramp rate of the set point, °C/min (written): holding.
    pub ramp_rate: Register,
    /// Run (nonzero / on) or stop (0 / off): holding or coil.
    pub run: Register,
    /// The alarm word, a bit field: nonzero means an alarm is active. Holding or input.
    pub alarm: Register,
    /// The product (part) temperature probe, °C (read), if the chamber has one: holding or input.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub part: Option<Register>,
}

impl Default for RegisterMap {
    fn default() -> Self {
        RegisterMap {
            set_point: Register::holding(300, 0.1),
            process_value: Register::holding(100, 0.1),
            ramp_rate: Register::holding(302, 0.1),
            run: Register::holding_word(2000),
            alarm: Register::holding_word(102),
            part: None,
        }
    }
}

impl RegisterMap {
    /// The entries with their TOML names, the kinds each may have, and whether it carries a scale.
    fn entries(&self) -> Vec<(&'static str, Register, &'static [RegisterKind], bool)> {
        use RegisterKind::*;
        let mut v = vec![
            ("set_point", self.set_point, &[Holding][..], true),
            ("process_value", self.process_value, &[Holding, Input][..], true),
            ("ramp_rate", self.ramp_rate, &[Holding][..], true),
            ("run", self.run, &[Holding, Coil][..], false),
            ("alarm", self.alarm, &[Holding, Input][..], false),
        ];
        if let Some(p) = self.part {
            v.push(("part", p, &[Holding, Input][..], true));
        }
        v
    }

    /// Checks that the map can be used: addresses within 16 bits and not shared, kinds that can do what the
    /// entry needs, scales present and positive where they apply.
    pub fn validate(&self) -> Result<()> {
        let bad = |name: &str, reason: String| Err(ChamberError::Config(format!("register_map.{name}: {reason}")));
        let entries = self.entries();
        for (name, r, kinds, scaled) in &entries {
            if r.address > u32::from(u16::MAX) {
                return bad(
                    name,
                    format!(
                        "address {} does not fit Modbus's 16-bit address space (0..=65535)",
                        r.address
                    ),
                );
            }
            if !kinds.contains(&r.kind) {
                let allowed: Vec<String> = kinds.iter().map(|k| format!("`{k}`")).collect();
                return bad(
                    name,
                    format!(
                        "kind `{}` cannot be used here: expected {}",
                        r.kind,
                        allowed.join(" or ")
                    ),
                );
            }
            match (scaled, r.scale) {
                (true, None) => return bad(name, "scale missing (engineering units per LSB, e.g. 0.1)".into()),
                (true, Some(s)) if !(s.is_finite() && s > 0.0) => {
                    return bad(name, format!("scale {s} must be a positive number of units per LSB"))
                }
                (false, Some(s)) if s != 1.0 => {
                    return bad(
                        name,
                        format!("scale {s} given, but this entry is a flag or bit field and has no scale"),
                    )
                }
                _ => {}
            }
        }
        for (i, (a_name, a, _, _)) in entries.iter().enumerate() {
            for (b_name, b, _, _) in &entries[i + 1..] {
                if a.kind == b.kind && a.address == b.address {
                    return Err(ChamberError::Config(format!(
                        "register_map.{a_name} and register_map.{b_name} overlap: both are {a}"
                    )));
                }
            }
        }
        Ok(())
    }
}

/// What the chamber may be asked for. A command outside them is refused before anything is written.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ChamberLimits {
    /// The lowest set point, °C.
    pub min_c: f64,
    /// The highest set point, °C.
    pub max_c: f64,
    /// The fastest ramp, °C/min.
    pub max_ramp_c_per_min: f64,
}

impl Default for ChamberLimits {
    fn default() -> Self {
        ChamberLimits {
            min_c: -70.0,
            max_c: 180.0,
            max_ramp_c_per_min: 10.0,
        }
    }
}

impl ChamberLimits {
    pub fn validate(&self) -> Result<()> {
        let ChamberLimits {
            min_c,
            max_c,
            max_ramp_c_per_min,
        } = *self;
        if !(min_c.is_finite() && max_c.is_finite() && min_c < max_c) {
            return Err(ChamberError::Config(format!(
                "limits: min_c {min_c} and max_c {max_c} must be finite with min_c < max_c"
            )));
        }
        if !(max_ramp_c_per_min.is_finite() && max_ramp_c_per_min > 0.0) {
            return Err(ChamberError::Config(format!(
                "limits: max_ramp_c_per_min {max_ramp_c_per_min} must be a positive number"
            )));
        }
        Ok(())
    }

    /// Refuses a set point outside `min_c..=max_c` (or not a number).
    pub fn check_set_point(&self, t_c: f64) -> Result<()> {
        if t_c.is_finite() && t_c >= self.min_c && t_c <= self.max_c {
            Ok(())
        } else {
            Err(ChamberError::Limit(format!(
                "set point {t_c} °C is outside the chamber's limits {} ..= {} °C",
                self.min_c, self.max_c
            )))
        }
    }

    /// Refuses a ramp rate outside `(0, max_ramp_c_per_min]` (0 would mean a step on many controllers).
    pub fn check_ramp_rate(&self, rate_c_per_min: f64) -> Result<()> {
        if rate_c_per_min.is_finite() && rate_c_per_min > 0.0 && rate_c_per_min <= self.max_ramp_c_per_min {
            Ok(())
        } else {
            Err(ChamberError::Limit(format!(
                "ramp rate {rate_c_per_min} °C/min is outside the chamber's limits (0, {}] °C/min",
                self.max_ramp_c_per_min
            )))
        }
    }
}

/// The station configuration's `[chamber]` section: where the controller keeps things and what it may be
/// asked for.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ChamberConfig {
    pub register_map: RegisterMap,
    pub limits: ChamberLimits,
}

impl ChamberConfig {
    /// The map and the limits each, then that the limits can be written through the map's scales: every set
    /// point and ramp rate within the limits must fit a signed 16-bit register.
    pub fn validate(&self) -> Result<()> {
        self.register_map.validate()?;
        self.limits.validate()?;
        let fits = |name: &str, r: &Register, lo: f64, hi: f64, unit: &str| -> Result<()> {
            if r.encode(lo).is_some() && r.encode(hi).is_some() {
                return Ok(());
            }
            let s = r.scale_or_one();
            Err(ChamberError::Config(format!(
                "register_map.{name}: with scale {s} {unit} per LSB the limits {lo} ..= {hi} {unit} need raw values \
                 {:.0} ..= {:.0}, beyond a signed 16-bit register (-32768 ..= 32767): use a coarser scale or \
                 narrower limits",
                lo / s,
                hi / s
            )))
        };
        let l = &self.limits;
        fits("set_point", &self.register_map.set_point, l.min_c, l.max_c, "°C")?;
        fits(
            "ramp_rate",
            &self.register_map.ramp_rate,
            0.0,
            l.max_ramp_c_per_min,
            "°C/min",
        )?;
        Ok(())
    }
}

/// One reading of the chamber.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ChamberStatus {
    /// The process value: the air temperature, °C.
    pub air_c: f64,
    /// The set point the controller holds, °C.
    pub set_point_c: f64,
    /// The product probe, °C, where the map has one.
    pub part_c: Option<f64>,
    pub running: bool,
    /// The alarm word; nonzero means an alarm is active.
    pub alarm: u16,
}

impl ChamberStatus {
    pub fn alarm_active(&self) -> bool {
        self.alarm != 0
    }
}

/// A temperature chamber. Object safe: a run holds a `Box<dyn Chamber>` from [`open_chamber`].
#[async_trait]
pub trait Chamber: Send {
    /// Who answers: a one-line description, after a read that proves the controller answers.
    async fn identify(&mut self) -> Result<String>;
    /// Writes the set point, °C, after checking it against the limits.
    async fn set_set_point_c(&mut self, t_c: f64) -> Result<()>;
    /// Writes the ramp rate, °C/min, after checking it against the limits.
    async fn set_ramp_rate_c_per_min(&mut self, rate_c_per_min: f64) -> Result<()>;
    /// Starts (`true`) or stops the chamber. Starting first checks the set point and ramp rate the controller
    /// holds against the limits (someone may have changed them at the front panel).
    async fn run(&mut self, on: bool) -> Result<()>;
    async fn read_status(&mut self) -> Result<ChamberStatus>;
    /// The limits every command is checked against.
    fn limits(&self) -> ChamberLimits;
}

/// Serial parity of a `modbus+serial` URI.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Parity {
    None,
    Even,
    Odd,
}

/// Where a Modbus chamber is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ModbusEndpoint {
    Tcp {
        host: String,
        port: u16,
    },
    Serial {
        path: String,
        baud: u32,
        parity: Parity,
        stop_bits: u8,
    },
}

/// A parsed chamber URI.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ModbusTarget {
    pub endpoint: ModbusEndpoint,
    /// The Modbus unit (slave) id, 1..=247.
    pub unit: u8,
}

/// Parses `modbus+tcp://HOST[:PORT]?unit=N` or `modbus+serial:///dev/PATH?baud=B&unit=N[&parity=P][&stop_bits=S]`,
/// checking every parameter.
pub fn parse_chamber_uri(uri: &str) -> Result<ModbusTarget> {
    let bad = |reason: String| ChamberError::Uri {
        uri: uri.to_string(),
        reason,
    };
    let url = Url::parse(uri).map_err(|e| bad(format!("not a URI ({e})")))?;
    let serial = match url.scheme() {
        "modbus+tcp" => false,
        "modbus+serial" => true,
        s => {
            return Err(bad(format!(
                "unknown scheme `{s}`, expected modbus+tcp or modbus+serial"
            )))
        }
    };
    let (mut unit, mut baud, mut parity, mut stop_bits) = (None, None, None, None);
    let mut seen: Vec<String> = Vec::new();
    for (key, value) in url.query_pairs() {
        if seen.iter().any(|k| *k == key) {
            return Err(bad(format!("parameter `{key}` given twice")));
        }
        seen.push(key.to_string());
        match &*key {
            "unit" => {
                let u = value
                    .parse::<u8>()
                    .ok()
                    .filter(|u| (1..=247).contains(u))
                    .ok_or_else(|| bad(format!("unit `{value}` must be a Modbus unit id 1..=247")))?;
                unit = Some(u);
            }
            "baud" | "parity" | "stop_bits" if !serial => {
                return Err(bad(format!("`{key}` applies only to modbus+serial")));
            }
            "baud" => {
                let b = value
                    .parse::<u32>()
                    .ok()
                    .filter(|b| STANDARD_BAUDS.contains(b))
                    .ok_or_else(|| {
                        let list: Vec<String> = STANDARD_BAUDS.iter().map(u32::to_string).collect();
                        bad(format!(
                            "baud `{value}` is not a serial rate: expected one of {}",
                            list.join(", ")
                        ))
                    })?;
                baud = Some(b);
            }
            "parity" => {
                parity = Some(match value.to_ascii_lowercase().as_str() {
                    "none" | "n" => Parity::None,
                    "even" | "e" => Parity::Even,
                    "odd" | "o" => Parity::Odd,
                    _ => return Err(bad(format!("parity `{value}` must be none, even or odd"))),
                });
            }
            "stop_bits" => {
                stop_bits = Some(match &*value {
                    "1" => 1,
                    "2" => 2,
                    _ => return Err(bad(format!("stop_bits `{value}` must be 1 or 2"))),
                });
            }
            _ => {
                let known = if serial {
                    "unit, baud, parity, stop_bits"
                } else {
                    "unit"
                };
                return Err(bad(format!("unknown parameter `{key}` (expected {known})")));
            }
        }
    }
    let unit = unit.unwrap_or(1);
    let endpoint = if serial {
        if url.host_str().is_some_and(|h| !h.is_empty()) {
            return Err(bad(
                "serial URIs take a device path and no host: write `modbus+serial:///dev/...` with three slashes"
                    .into(),
            ));
        }
        let path = url.path();
        if path.is_empty() || path == "/" {
            return Err(bad("missing serial device path, e.g. /dev/ttyUSB1".into()));
        }
        ModbusEndpoint::Serial {
            path: path.to_string(),
            baud: baud.unwrap_or(MODBUS_DEFAULT_BAUD),
            parity: parity.unwrap_or(Parity::None),
            stop_bits: stop_bits.unwrap_or(1),
        }
    } else {
        let host = match url.host() {
            Some(Host::Domain("")) | None => return Err(bad("missing host: write modbus+tcp://HOST:PORT".into())),
            Some(Host::Domain(d)) => d.to_string(),
            Some(Host::Ipv4(a)) => a.to_string(),
            Some(Host::Ipv6(a)) => a.to_string(),
        };
        if !matches!(url.path(), "" | "/") {
            return Err(bad(format!("unexpected path `{}` after HOST:PORT", url.path())));
        }
        ModbusEndpoint::Tcp {
            host,
            port: url.port().unwrap_or(MODBUS_TCP_DEFAULT_PORT),
        }
    };
    Ok(ModbusTarget { endpoint, unit })
}

/// Opens the chamber at `uri` with the register map and limits of `config`; `timeout` bounds every request
/// (and the TCP connect). The configuration and the URI are checked before anything is opened.
pub async fn open_chamber(uri: &str, config: &ChamberConfig, timeout: Duration) -> Result<Box<dyn Chamber>> {
    config.validate()?;
    let target = parse_chamber_uri(uri)?;
    if timeout.is_zero() {
        return Err(ChamberError::Config(
            "the chamber's request timeout must be positive".into(),
        ));
    }
    connect_modbus(uri, target, config, timeout).await
}

#[cfg(not(feature = "modbus"))]
async fn connect_modbus(
    uri: &str,
    _target: ModbusTarget,
    _config: &ChamberConfig,
    _timeout: Duration,
) -> Result<Box<dyn Chamber>> {
    Err(ChamberError::Uri {
        uri: uri.to_string(),
        reason: "this build of ratectl-drivers has no `modbus` transport (cargo feature `modbus`)".into(),
    })
}

#[cfg(feature = "modbus")]
async fn connect_modbus(
    uri: &str,
    target: ModbusTarget,
    config: &ChamberConfig,
    timeout: Duration,
) -> Result<Box<dyn Chamber>> {
    let mut c = ModbusChamber {
        uri: uri.to_string(),
        target,
        config: *config,
        timeout,
        ctx: None,
    };
    let ctx = ModbusChamber::connect(&c.target, c.timeout)
        .await
        .map_err(|source| ChamberError::Open {
            uri: uri.to_string(),
            source,
        })?;
    c.ctx = Some(ctx);
    tracing::info!(uri, "chamber connected");
    Ok(Box::new(c))
}

/// A chamber controller on Modbus TCP or RTU (see the module docs).
#[cfg(feature = "modbus")]
pub struct ModbusChamber {
    uri: String,
    target: ModbusTarget,
    config: ChamberConfig,
    timeout: Duration,
    /// `None` after a timeout or link error: the next request connects anew.
    ctx: Option<Context>,
}

#[cfg(feature = "modbus")]
impl fmt::Debug for ModbusChamber {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("ModbusChamber")
            .field("uri", &self.uri)
            .field("connected", &self.ctx.is_some())
            .finish()
    }
}

/// One Modbus request of the driver.
#[cfg(feature = "modbus")]
#[derive(Debug, Clone, Copy)]
enum Op {
    Read(Register),
    Write(Register, u16),
}

#[cfg(feature = "modbus")]
impl ModbusChamber {
    /// Opens the link. Takes the fields, not `&self`: the connection in `self` is `Send` but not `Sync`.
    async fn connect(target: &ModbusTarget, timeout: Duration) -> std::io::Result<Context> {
        let slave = Slave(target.unit);
        match &target.endpoint {
            ModbusEndpoint::Tcp { host, port } => {
                let stream = tokio::time::timeout(timeout, TcpStream::connect((host.as_str(), *port)))
                    .await
                    .map_err(|_| {
                        std::io::Error::new(
                            std::io::ErrorKind::TimedOut,
                            format!("no connection within {} ms", timeout.as_millis()),
                        )
                    })??;
                // One short request at a time: Nagle would only add latency.
                stream.set_nodelay(true)?;
                Ok(tokio_modbus::client::tcp::attach_slave(stream, slave))
            }
            #[cfg(not(feature = "serial"))]
            ModbusEndpoint::Serial { .. } => Err(std::io::Error::new(
                std::io::ErrorKind::Unsupported,
                "this build of ratectl-drivers has no `serial` transport (cargo feature `serial`)",
            )),
            #[cfg(feature = "serial")]
            ModbusEndpoint::Serial {
                path,
                baud,
                parity,
                stop_bits,
            } => {
                use tokio_serial::SerialPortBuilderExt;
                let port = tokio_serial::new(path, *baud)
                    .data_bits(tokio_serial::DataBits::Eight)
                    .parity(match parity {
                        Parity::None => tokio_serial::Parity::None,
                        Parity::Even => tokio_serial::Parity::Even,
                        Parity::Odd => tokio_serial::Parity::Odd,
                    })
                    .stop_bits(if *stop_bits == 2 {
                        tokio_serial::StopBits::Two
                    } else {
                        tokio_serial::StopBits::One
                    })
                    .open_native_async()
                    .map_err(std::io::Error::from)?;
                Ok(tokio_modbus::client::rtu::attach_slave(port, slave))
            }
        }
    }

    /// Runs one request with the timeout; a timeout or link error drops the connection.
    async fn exec(&mut self, what: &str, op: Op) -> Result<u16> {
        let timeout_ms = self.timeout.as_millis();
        if self.ctx.is_none() {
            let ctx = Self::connect(&self.target, self.timeout)
                .await
                .map_err(|e| ChamberError::Link {
                    what: what.to_string(),
                    reason: format!("reconnecting to {}: {e}", self.uri),
                })?;
            self.ctx = Some(ctx);
        }
        let ctx = self.ctx.as_mut().expect("connected above");
        let request = async {
            match op {
                Op::Read(r) => {
                    let words = match r.kind {
                        RegisterKind::Holding => ctx.read_holding_registers(r.addr(), 1).await,
                        RegisterKind::Input => ctx.read_input_registers(r.addr(), 1).await,
                        RegisterKind::Coil => ctx
                            .read_coils(r.addr(), 1)
                            .await
                            .map(|x| x.map(|bits| bits.iter().map(|&b| u16::from(b)).collect())),
                    };
                    words.map(|x| x.map(|w| w.first().copied()))
                }
                Op::Write(r, raw) => match r.kind {
                    RegisterKind::Holding => ctx
                        .write_single_register(r.addr(), raw)
                        .await
                        .map(|x| x.map(|()| Some(raw))),
                    RegisterKind::Coil => ctx
                        .write_single_coil(r.addr(), raw != 0)
                        .await
                        .map(|x| x.map(|()| Some(raw))),
                    // The map's validation keeps written entries off input registers.
                    RegisterKind::Input => Ok(Err(tokio_modbus::ExceptionCode::IllegalFunction)),
                },
            }
        };
        let result = tokio::time::timeout(self.timeout, request).await;
        match result {
            Err(_) => {
                self.ctx = None;
                Err(ChamberError::Timeout {
                    what: what.to_string(),
                    timeout_ms,
                })
            }
            Ok(Err(e)) => {
                self.ctx = None;
                Err(ChamberError::Link {
                    what: what.to_string(),
                    reason: e.to_string(),
                })
            }
            Ok(Ok(Err(code))) => Err(ChamberError::Exception {
                what: what.to_string(),
                code: format!("{code:?} ({:#04x})", u8::from(code)),
            }),
            Ok(Ok(Ok(None))) => {
                self.ctx = None;
                Err(ChamberError::Link {
                    what: what.to_string(),
                    reason: "empty reply".into(),
                })
            }
            Ok(Ok(Ok(Some(w)))) => Ok(w),
        }
    }

    async fn read(&mut self, name: &str, r: Register) -> Result<u16> {
        self.exec(&format!("the read of {name} ({r})"), Op::Read(r)).await
    }

    async fn write(&mut self, name: &str, r: Register, raw: u16) -> Result<()> {
        self.exec(&format!("the write of {name} ({r}, raw {raw})"), Op::Write(r, raw))
            .await
            .map(|_| ())
    }

    fn encode(name: &str, r: &Register, value: f64, unit: &str) -> Result<u16> {
        r.encode(value).ok_or_else(|| {
            ChamberError::Limit(format!(
                "{name} {value} {unit} does not fit {r} with scale {:?}",
                r.scale
            ))
        })
    }
}

#[cfg(feature = "modbus")]
#[async_trait]
impl Chamber for ModbusChamber {
    async fn identify(&mut self) -> Result<String> {
        let pv = self.config.register_map.process_value;
        let raw = self.read("process_value", pv).await?;
        Ok(format!(
            "Modbus chamber at {} (unit {}): process value {} °C",
            self.uri,
            self.target.unit,
            pv.decode(raw)
        ))
    }

    async fn set_set_point_c(&mut self, t_c: f64) -> Result<()> {
        self.config.limits.check_set_point(t_c)?;
        let r = self.config.register_map.set_point;
        let raw = Self::encode("set point", &r, t_c, "°C")?;
        self.write("set_point", r, raw).await
    }

    async fn set_ramp_rate_c_per_min(&mut self, rate_c_per_min: f64) -> Result<()> {
        self.config.limits.check_ramp_rate(rate_c_per_min)?;
        let r = self.config.register_map.ramp_rate;
        let raw = Self::encode("ramp rate", &r, rate_c_per_min, "°C/min")?;
        self.write("ramp_rate", r, raw).await
    }

    async fn run(&mut self, on: bool) -> Result<()> {
        let map = self.config.register_map;
        if on {
            let sp = map.set_point.decode(self.read("set_point", map.set_point).await?);
            let ramp = map.ramp_rate.decode(self.read("ramp_rate", map.ramp_rate).await?);
            let refused = |e: ChamberError| match e {
                ChamberError::Limit(m) => {
                    ChamberError::Limit(format!("not started: the controller holds a {m}; set it first"))
                }
                e => e,
            };
            self.config.limits.check_set_point(sp).map_err(refused)?;
            self.config.limits.check_ramp_rate(ramp).map_err(refused)?;
        }
        self.write("run", map.run, u16::from(on)).await
    }

    async fn read_status(&mut self) -> Result<ChamberStatus> {
        let map = self.config.register_map;
        let air_c = map
            .process_value
            .decode(self.read("process_value", map.process_value).await?);
        let set_point_c = map.set_point.decode(self.read("set_point", map.set_point).await?);
        let part_c = match map.part {
            Some(p) => Some(p.decode(self.read("part", p).await?)),
            None => None,
        };
        let running = self.read("run", map.run).await? != 0;
        let alarm = self.read("alarm", map.alarm).await?;
        Ok(ChamberStatus {
            air_c,
            set_point_c,
            part_c,
            running,
            alarm,
        })
    }

    fn limits(&self) -> ChamberLimits {
        self.config.limits
    }
}

#[cfg(all(test, feature = "modbus"))]
mod tests {
    use super::*;
    use tokio::io::AsyncReadExt;

    fn uri_err(uri: &str) -> String {
        match parse_chamber_uri(uri) {
            Err(e @ ChamberError::Uri { .. }) => e.to_string(),
            other => panic!("{uri}: expected a URI error, got {other:?}"),
        }
    }

    fn config_err(c: &ChamberConfig) -> String {
        match c.validate() {
            Err(ChamberError::Config(m)) => m,
            other => panic!("expected a configuration error, got {other:?}"),
        }
    }

    #[test]
    fn good_uris() {
        assert_eq!(
            parse_chamber_uri("modbus+tcp://127.0.0.1:5020?unit=1").unwrap(),
            ModbusTarget {
                endpoint: ModbusEndpoint::Tcp {
                    host: "127.0.0.1".into(),
                    port: 5020
                },
                unit: 1
            }
        );
        assert_eq!(
            parse_chamber_uri("modbus+tcp://chamber.lab").unwrap(),
            ModbusTarget {
                endpoint: ModbusEndpoint::Tcp {
                    host: "chamber.lab".into(),
                    port: 502
                },
                unit: 1
            }
        );
        assert_eq!(
            parse_chamber_uri("modbus+tcp://[::1]:1502?unit=247").unwrap().endpoint,
            ModbusEndpoint::Tcp {
                host: "::1".into(),
                port: 1502
            }
        );
        assert_eq!(
            parse_chamber_uri("modbus+serial:///dev/ttyUSB1?baud=9600&unit=1").unwrap(),
            ModbusTarget {
                endpoint: ModbusEndpoint::Serial {
                    path: "/dev/ttyUSB1".into(),
                    baud: 9600,
                    parity: Parity::None,
                    stop_bits: 1
                },
                unit: 1
            }
        );
        assert_eq!(
            parse_chamber_uri("modbus+serial:///dev/ttyS0?unit=17&baud=19200&parity=even&stop_bits=2").unwrap(),
            ModbusTarget {
                endpoint: ModbusEndpoint::Serial {
                    path: "/dev/ttyS0".into(),
                    baud: 19200,
                    parity: Parity::Even,
                    stop_bits: 2
                },
                unit: 17
            }
        );
        assert_eq!(
            parse_chamber_uri("modbus+serial:///dev/ttyS0").unwrap().endpoint,
            ModbusEndpoint::Serial {
                path: "/dev/ttyS0".into(),
                baud: MODBUS_DEFAULT_BAUD,
                parity: Parity::None,
                stop_bits: 1
            }
        );
    }

    #[test]
    fn bad_uris_name_what_is_wrong() {
        for (uri, needle) in [
            ("modbus+udp://h:1", "unknown scheme `modbus+udp`"),
            ("acl+tcp://h:1", "unknown scheme `acl+tcp`"),
            ("modbus+tcp://h:1?unit=0", "unit `0` must be a Modbus unit id 1..=247"),
            ("modbus+tcp://h:1?unit=248", "unit `248`"),
            ("modbus+tcp://h:1?unit=x", "unit `x`"),
            ("modbus+tcp://h:1?unit=1&unit=2", "parameter `unit` given twice"),
            ("modbus+tcp://h:1?baud=9600", "`baud` applies only to modbus+serial"),
            ("modbus+tcp://h:1?unti=1", "unknown parameter `unti` (expected unit)"),
            ("modbus+tcp://:1", "empty host"),
            ("modbus+tcp:///x", "missing host"),
            ("modbus+tcp://h:1/x", "unexpected path `/x`"),
            ("modbus+tcp://h:99999", "not a URI"),
            (
                "modbus+serial:///dev/ttyUSB1?baud=96000",
                "baud `96000` is not a serial rate",
            ),
            ("modbus+serial:///dev/ttyUSB1?baud=-1", "baud `-1`"),
            (
                "modbus+serial:///dev/ttyUSB1?parity=mark",
                "parity `mark` must be none, even or odd",
            ),
            (
                "modbus+serial:///dev/ttyUSB1?stop_bits=3",
                "stop_bits `3` must be 1 or 2",
            ),
            (
                "modbus+serial:///dev/ttyUSB1?speed=9600",
                "unknown parameter `speed` (expected unit, baud",
            ),
            ("modbus+serial://dev/ttyUSB1", "three slashes"),
            ("modbus+serial:///", "missing serial device path"),
        ] {
            let e = uri_err(uri);
            assert!(e.contains(needle), "{uri}: `{e}` does not contain `{needle}`");
            assert!(e.contains(uri), "{uri}: `{e}` does not name the URI");
        }
    }

    #[test]
    fn the_default_map_is_valid_and_fits_the_default_limits() {
        ChamberConfig::default().validate().unwrap();
    }

    #[test]
    fn map_errors_name_the_field() {
        let mut c = ChamberConfig::default();
        c.register_map.ramp_rate.address = 300;
        let e = config_err(&c);
        assert!(
            e.contains("register_map.set_point and register_map.ramp_rate overlap: both are holding register 300"),
            "{e}"
        );

        // The same address in different tables is no overlap.
        let mut c = ChamberConfig::default();
        c.register_map.process_value = Register {
            address: 300,
            kind: RegisterKind::Input,
            scale: Some(0.1),
        };
        c.validate().unwrap();

        let mut c = ChamberConfig::default();
        c.register_map.part = Some(Register {
            address: 70_000,
            kind: RegisterKind::Input,
            scale: Some(0.1),
        });
        let e = config_err(&c);
        assert!(
            e.contains("register_map.part: address 70000 does not fit Modbus's 16-bit address space"),
            "{e}"
        );

        let mut c = ChamberConfig::default();
        c.register_map.set_point.scale = Some(0.0);
        assert!(config_err(&c).contains("register_map.set_point: scale 0 must be a positive"));
        c.register_map.set_point.scale = Some(-0.1);
        assert!(config_err(&c).contains("register_map.set_point: scale -0.1 must be a positive"));
        c.register_map.set_point.scale = None;
        assert!(config_err(&c).contains("register_map.set_point: scale missing"));

        let mut c = ChamberConfig::default();
        c.register_map.set_point.kind = RegisterKind::Input;
        let e = config_err(&c);
        assert!(
            e.contains("register_map.set_point: kind `input` cannot be used here: expected `holding`"),
            "{e}"
        );

        let mut c = ChamberConfig::default();
        c.register_map.alarm.scale = Some(0.1);
        assert!(config_err(&c).contains("register_map.alarm: scale 0.1 given, but this entry is a flag or bit field"));

        // 0.001 °C/LSB: 180 °C would be raw 180000, beyond i16.
        let mut c = ChamberConfig::default();
        c.register_map.set_point.scale = Some(0.001);
        let e = config_err(&c);
        assert!(
            e.contains("register_map.set_point: with scale 0.001 °C per LSB the limits -70 ..= 180 °C need raw values -70000 ..= 180000"),
            "{e}"
        );
        // Narrower limits make the same scale fit: -30 ..= 30 °C is raw -30000 ..= 30000.
        c.limits.min_c = -30.0;
        c.limits.max_c = 30.0;
        c.validate().unwrap();

        let mut c = ChamberConfig::default();
        c.register_map.ramp_rate.scale = Some(0.0001);
        assert!(config_err(&c).contains("register_map.ramp_rate: with scale 0.0001 °C/min per LSB"));

        let mut c = ChamberConfig::default();
        c.limits.min_c = 50.0;
        c.limits.max_c = 20.0;
        assert!(config_err(&c).contains("limits: min_c 50 and max_c 20 must be finite with min_c < max_c"));
        let mut c = ChamberConfig::default();
        c.limits.max_ramp_c_per_min = 0.0;
        assert!(config_err(&c).contains("limits: max_ramp_c_per_min 0 must be a positive number"));
    }

    #[test]
    fn toml_config_with_a_custom_map() {
        let c: ChamberConfig = toml::from_str(
            r#"
            [limits]
            min_c = -40.0
            max_c = 85.0
            [register_map]
            set_point = { address = 10, kind = "holding", scale = 0.01 }
            process_value = { address = 0, kind = "input", scale = 0.01 }
            run = { address = 5, kind = "coil" }
            part = { address = 1, kind = "input", scale = 0.01 }
            "#,
        )
        .unwrap();
        assert_eq!(c.limits.max_ramp_c_per_min, ChamberLimits::default().max_ramp_c_per_min);
        assert_eq!(c.register_map.ramp_rate, RegisterMap::default().ramp_rate);
        assert_eq!(
            c.register_map.run,
            Register {
                address: 5,
                kind: RegisterKind::Coil,
                scale: None
            }
        );
        c.validate().unwrap();

        let e = toml::from_str::<ChamberConfig>("[register_map]\nsetpoint = { address = 1, kind = \"holding\" }")
            .unwrap_err()
            .to_string();
        assert!(e.contains("unknown field `setpoint`"), "{e}");
        let e = toml::from_str::<ChamberConfig>(
            "[register_map]\nset_point = { address = 1, kind = \"discrete\", scale = 0.1 }",
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("unknown variant `discrete`"), "{e}");
    }

    #[test]
    fn limit_checks() {
        let l = ChamberLimits::default();
        l.check_set_point(-70.0).unwrap();
        l.check_set_point(180.0).unwrap();
        l.check_set_point(25.0).unwrap();
        let e = l.check_set_point(180.5).unwrap_err().to_string();
        assert!(
            e.contains("set point 180.5 °C is outside the chamber's limits -70 ..= 180 °C"),
            "{e}"
        );
        assert!(l.check_set_point(-70.1).is_err());
        assert!(l.check_set_point(f64::NAN).is_err());
        l.check_ramp_rate(10.0).unwrap();
        l.check_ramp_rate(0.5).unwrap();
        let e = l.check_ramp_rate(12.0).unwrap_err().to_string();
        assert!(
            e.contains("ramp rate 12 °C/min is outside the chamber's limits (0, 10] °C/min"),
            "{e}"
        );
        assert!(l.check_ramp_rate(0.0).is_err());
        assert!(l.check_ramp_rate(-1.0).is_err());
    }

    #[test]
    fn scaling_round_trips() {
        let r = Register::holding(300, 0.1);
        // Two's complement by hand: -40.0 °C is -400 tenths, 0x10000 - 400 = 0xFE70.
        assert_eq!(r.encode(-40.0), Some(0xFE70));
        assert_eq!(r.decode(0xFE70), -40.0);
        assert_eq!(r.encode(85.0), Some(850));
        assert_eq!(r.decode(453), 45.3);
        assert_eq!(Register::holding(0, 0.01).decode(2537), 25.37);
        assert_eq!(Register::holding(0, 0.5).decode(7), 3.5);
        assert_eq!(r.encode(3276.7), Some(0x7FFF));
        assert_eq!(r.encode(-3276.8), Some(0x8000));
        assert_eq!(r.encode(3276.8), None);
        assert_eq!(r.encode(f64::NAN), None);
        // Every raw word decodes and encodes back to itself.
        for raw in (0..=u16::MAX).step_by(7) {
            assert_eq!(r.encode(r.decode(raw)), Some(raw), "raw {raw:#06x}");
        }
        // A value comes back within half an LSB.
        for k in -700..=1800 {
            let t = f64::from(k) * 0.1037;
            let back = r.decode(r.encode(t).unwrap());
            assert!((back - t).abs() <= 0.05 + 1e-12, "{t} -> {back}");
        }
    }

    /// A server that accepts and reads but never answers: the driver must give a timeout, quickly.
    #[tokio::test]
    async fn a_silent_chamber_times_out() {
        let l = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let port = l.local_addr().unwrap().port();
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<usize>();
        tokio::spawn(async move {
            loop {
                let Ok((mut s, _)) = l.accept().await else { return };
                let tx = tx.clone();
                tokio::spawn(async move {
                    let mut buf = [0u8; 256];
                    while let Ok(n) = s.read(&mut buf).await {
                        if n == 0 || tx.send(n).is_err() {
                            return;
                        }
                    }
                });
            }
        });
        let uri = format!("modbus+tcp://127.0.0.1:{port}?unit=1");
        let timeout = Duration::from_millis(200);
        let mut c = open_chamber(&uri, &ChamberConfig::default(), timeout).await.unwrap();

        // Out of limits: refused, and nothing at all reaches the wire.
        let e = c.set_set_point_c(500.0).await.unwrap_err();
        assert!(matches!(e, ChamberError::Limit(_)), "{e}");
        let e = c.set_ramp_rate_c_per_min(50.0).await.unwrap_err();
        assert!(matches!(e, ChamberError::Limit(_)), "{e}");
        tokio::time::sleep(Duration::from_millis(50)).await;
        assert!(rx.try_recv().is_err(), "a refused command sent bytes");

        let t0 = std::time::Instant::now();
        let e = c.read_status().await.unwrap_err();
        let took = t0.elapsed();
        assert!(matches!(e, ChamberError::Timeout { .. }), "{e}");
        assert!(
            e.to_string()
                .contains("did not answer the read of process_value (holding register 100)"),
            "{e}"
        );
        assert!(took >= timeout && took < timeout * 10, "took {took:?}");
        // A Modbus TCP read request is 12 bytes: the request did go out.
        assert_eq!(rx.recv().await, Some(12));
        // The next request reconnects and times out the same way.
        let e = c.set_set_point_c(40.0).await.unwrap_err();
        assert!(matches!(e, ChamberError::Timeout { .. }), "{e}");
    }

    #[tokio::test]
    async fn open_checks_before_connecting() {
        let e = open_chamber(
            "modbus+tcp://127.0.0.1:1?unit=300",
            &ChamberConfig::default(),
            Duration::from_secs(1),
        )
        .await
        .err()
        .expect("open should fail");
        assert!(e.to_string().contains("unit `300`"), "{e}");
        let mut c = ChamberConfig::default();
        c.register_map.run.address = 300;
        let e = open_chamber("modbus+tcp://127.0.0.1:1", &c, Duration::from_secs(1))
            .await
            .err()
            .expect("open should fail");
        assert!(e.to_string().contains("overlap"), "{e}");
        // Nobody listens on port 1: an open error naming the URI.
        let e = open_chamber(
            "modbus+tcp://127.0.0.1:1",
            &ChamberConfig::default(),
            Duration::from_secs(1),
        )
        .await
        .err()
        .expect("open should fail");
        assert!(matches!(e, ChamberError::Open { .. }), "{e}");
        assert!(e.to_string().contains("modbus+tcp://127.0.0.1:1"), "{e}");
    }
}

/// Modbus RTU end to end: ratectl's driver on one side of a pseudo-terminal pair, tokio-modbus's RTU server on
/// the other with a plain register table (no chamber logic), so the RTU framing, the unit id and the scaling
/// on the wire are checked against the words the server holds.
#[cfg(all(test, unix, feature = "modbus", feature = "serial"))]
mod rtu_tests {
    use super::*;
    use std::collections::HashMap;
    use std::sync::{Arc, Mutex};
    use tokio_modbus::{ExceptionCode, Request, Response, SlaveRequest};

    #[derive(Clone)]
    struct Table {
        unit: u8,
        words: Arc<Mutex<HashMap<u16, u16>>>,
    }

    impl tokio_modbus::server::Service for Table {
        type Request = SlaveRequest<'static>;
        type Response = Option<Response>;
        type Exception = ExceptionCode;
        type Future = std::future::Ready<Result<Option<Response>, ExceptionCode>>;

        fn call(&self, req: Self::Request) -> Self::Future {
            // On a serial bus a request for another unit is not answered at all.
            if req.slave != self.unit {
                return std::future::ready(Ok(None));
            }
            let mut w = self.words.lock().unwrap();
            let r = match req.request {
                Request::ReadHoldingRegisters(a, 1) => match w.get(&a) {
                    Some(v) => Ok(Some(Response::ReadHoldingRegisters(vec![*v]))),
                    None => Err(ExceptionCode::IllegalDataAddress),
                },
                Request::WriteSingleRegister(a, v) if w.contains_key(&a) => {
                    w.insert(a, v);
                    Ok(Some(Response::WriteSingleRegister(a, v)))
                }
                _ => Err(ExceptionCode::IllegalFunction),
            };
            std::future::ready(r)
        }
    }

    #[tokio::test]
    async fn rtu_on_a_pseudo_terminal() {
        use tokio_serial::SerialPort;
        let (server_end, client_end) = tokio_serial::SerialStream::pair().unwrap();
        let path = client_end.name().expect("the pty has a name");
        let words = Arc::new(Mutex::new(HashMap::from([
            (300, 250u16), // set point 25.0 °C
            (100, 0xFF38), // process value -20.0 °C: 0x10000 - 200
            (302, 10),     // ramp 1.0 °C/min
            (2000, 0),     // stopped
            (102, 0),      // no alarm
        ])));
        let table = Table {
            unit: 7,
            words: words.clone(),
        };
        tokio::spawn(tokio_modbus::server::rtu::Server::new(server_end).serve_forever(table));
        // The driver opens the port by its path (the pair's own handle stays open, so the pty lives).
        let uri = format!("modbus+serial://{path}?baud=19200&unit=7&parity=none&stop_bits=1");
        let timeout = Duration::from_millis(500);
        let mut c = open_chamber(&uri, &ChamberConfig::default(), timeout)
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        let s = c.read_status().await.unwrap();
        assert_eq!(
            (s.air_c, s.set_point_c, s.running, s.alarm),
            (-20.0, 25.0, false, 0),
            "{s:?}"
        );
        c.set_set_point_c(-40.0).await.unwrap();
        assert_eq!(words.lock().unwrap()[&300], 0xFE70, "-400 tenths in two's complement");
        c.set_ramp_rate_c_per_min(2.5).await.unwrap();
        assert_eq!(words.lock().unwrap()[&302], 25);
        c.run(true).await.unwrap();
        assert_eq!(words.lock().unwrap()[&2000], 1);

        // Another unit id on the same line: nobody answers, a timeout.
        let other = format!("modbus+serial://{path}?baud=19200&unit=8");
        drop(c);
        let mut c = open_chamber(&other, &ChamberConfig::default(), timeout)
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        let e = c.read_status().await.unwrap_err();
        assert!(matches!(e, ChamberError::Timeout { .. }), "{e}");
        drop(client_end);
    }
}
