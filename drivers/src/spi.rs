//! The IMU on SPI directly, through Linux spidev: the ADIS1646x/ADIS1650x burst read, data-ready polled or
//! on a GPIO line, behind [`ImuSource`] like the SPI bridge.
//!
//! URI: `spidev:///dev/spidev0.1?hz=1000000&mode=3&burst=32&drdy=gpiochip0:17` (see [`parse_spidev_uri`]).
//!
//! **The burst.** The host clocks out the command word 0x6800 and keeps chip select low; the device answers
//! the command word with a word to ignore, then with the burst, every word big-endian:
//!
//! ```text
//! 32-bit burst (16 words)                           16-bit burst (10 words)
//! DIAG_STAT                                         DIAG_STAT
//! X_GYRO_LOW  X_GYRO_OUT  (Y, Z alike)              X/Y/Z_GYRO_OUT
//! X_ACCL_LOW  X_ACCL_OUT  (Y, Z alike)              X/Y/Z_ACCL_OUT
//! TEMP_OUT  DATA_CNTR  CHECKSUM                     TEMP_OUT  DATA_CNTR  CHECKSUM
//! ```
//!
//! CHECKSUM is the 16-bit sum of every byte before it. The 32-bit burst sends each LOW word before its
//! OUT word (the reverse of the bridge payload's `(OUT << 16) | LOW`); the 16-bit burst has no LOW words,
//! so their bits read as 0. The Linux kernel's `adis16475` driver enables the 32-bit burst only on the
//! ADIS1650x (register MSC_CTRL bit 9), not on the ADIS16465/67/70/75/77: use `burst=16` with those.
//! ratectl does not write device registers; configure the burst size, decimation and data-ready polarity
//! beforehand.
//!
//! After the checksum check, the words are laid out as the bridge payload and decoded by the one
//! [`Burst::decode_payload`], and counted by the bridge's [`Decoder`], so both paths share scaling, the
//! DATA_CNTR unwrapping and the gap counts ([`BridgeStats`]).
//!
//! **No magnetometer.** The ADIS1646x/1647x/1650x have none, and the 9-axis ADIS16488 is another device
//! (paged registers, a different burst command and word order), not a variant of this burst: spidev samples
//! are 6-axis, their `mag_ut` is `None`. A 9-axis unit reaches ratectl through the SPI bridge's 9-axis
//! frame ([`crate::bridge`]) or on CAN.
//!
//! **Data-ready.** Polled (`drdy=poll`, the default): bursts are read back to back, `poll_us` apart, and a
//! burst whose DATA_CNTR equals the previous one is the same sample again and is skipped. On a GPIO line
//! (`drdy=gpiochip0:17`, through the GPIO character device): one burst per edge.
//!
//! The spidev transfer blocks, so it runs on a thread of its own that feeds a tokio channel; that keeps
//! [`ImuSource::read_samples`] cancel safe. The protocol runs over the [`SpiTransfer`] and [`DataReady`]
//! traits, so the unit tests drive it with a simulated device and no hardware.

use std::io;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use async_trait::async_trait;
use tokio::sync::mpsc;
use url::Url;

use crate::bridge::{BridgeStats, Burst, Decoder, ImuSample, PAYLOAD_LEN};
use crate::error::{Error, Result};
use crate::imu::ImuSource;

/// The burst-read command word (GLOB_CMD address 0x68 as a read), sent MSB first.
pub const BURST_CMD: [u8; 2] = [0x68, 0x00];
/// The highest SCLK for a burst read on the ADIS1646x/1647x/1650x (the Linux `adis16475` driver caps
/// bursts at this); register reads may go faster, bursts may not.
pub const BURST_MAX_HZ: u32 = 1_000_000;
pub const DEFAULT_HZ: u32 = BURST_MAX_HZ;
/// ADIS devices use SPI mode 3 (CPOL = 1, CPHA = 1).
pub const DEFAULT_MODE: u8 = 3;
/// Pause between two polled bursts that found no new sample. At the ADIS default 2000 samples/s a burst
/// at 1 MHz takes ~0.3 ms, so this polls a few times per sample without hogging the bus.
pub const DEFAULT_POLL_INTERVAL: Duration = Duration::from_micros(100);
/// How long without a new sample counts as a dead device. The slowest ADIS output rate (DEC_RATE 1999)
/// is 1 sample/s, so this is twice its period.
pub const DEFAULT_TIMEOUT: Duration = Duration::from_secs(2);
/// Samples buffered between the SPI thread and the reader: 2 s at 2000 samples/s. When the reader falls
/// further behind, the thread waits, the device overwrites samples, and DATA_CNTR shows the loss as gaps.
pub const CHANNEL_LEN: usize = 4096;

/// Which burst the device sends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BurstFormat {
    /// 32-bit gyro and accel (LOW and OUT words): 32 bytes.
    Bits32,
    /// 16-bit gyro and accel (OUT words only): 20 bytes.
    Bits16,
}

impl BurstFormat {
    /// Burst length in bytes, from DIAG_STAT to CHECKSUM (the command word not included).
    pub const fn bytes(self) -> usize {
        match self {
            BurstFormat::Bits32 => 32,
            BurstFormat::Bits16 => 20,
        }
    }
}

/// Why a burst was rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum BurstError {
    #[error("checksum mismatch (bytes sum to {sum:#06x}, burst says {sent:#06x})")]
    Checksum { sum: u16, sent: u16 },
    /// Passes the checksum trivially; what a bus with nothing driving MISO (or MISO stuck low) reads.
    #[error("all bytes zero: is the device powered and MISO connected?")]
    AllZero,
    #[error("burst of {got} bytes, expected {want}")]
    Length { got: usize, want: usize },
}

/// The burst checksum: the sum of the bytes, modulo 2^16.
pub fn checksum(bytes: &[u8]) -> u16 {
    bytes.iter().fold(0u16, |s, &b| s.wrapping_add(u16::from(b)))
}

/// Checks one burst (the bytes after the command word, DIAG_STAT first) and decodes it through the bridge
/// payload layout.
pub fn decode_burst(format: BurstFormat, b: &[u8]) -> std::result::Result<Burst, BurstError> {
    let n = format.bytes();
    if b.len() != n {
        return Err(BurstError::Length { got: b.len(), want: n });
    }
    if b.iter().all(|&x| x == 0) {
        return Err(BurstError::AllZero);
    }
    let sent = u16::from_be_bytes([b[n - 2], b[n - 1]]);
    let sum = checksum(&b[..n - 2]);
    if sum != sent {
        return Err(BurstError::Checksum { sum, sent });
    }
    // The bridge payload: DIAG_STAT, six i32 as OUT then LOW, TEMP_OUT, DATA_CNTR.
    let mut p = [0u8; PAYLOAD_LEN];
    p[..2].copy_from_slice(&b[..2]);
    let tail = match format {
        BurstFormat::Bits32 => {
            for i in 0..6 {
                let low = 2 + 4 * i;
                p[2 + 4 * i..4 + 4 * i].copy_from_slice(&b[low + 2..low + 4]);
                p[4 + 4 * i..6 + 4 * i].copy_from_slice(&b[low..low + 2]);
            }
            26
        }
        BurstFormat::Bits16 => {
            for i in 0..6 {
                p[2 + 4 * i..4 + 4 * i].copy_from_slice(&b[2 + 2 * i..4 + 2 * i]);
            }
            14
        }
    };
    p[26..30].copy_from_slice(&b[tail..tail + 4]);
    Ok(Burst::decode_payload(&p))
}

/// One full-duplex SPI transfer with chip select held low throughout: `rx` gets what the device clocked
/// out while `tx` went in (`tx.len() == rx.len()`).
pub trait SpiTransfer: Send {
    fn transfer(&mut self, tx: &[u8], rx: &mut [u8]) -> io::Result<()>;
}

/// The data-ready signal.
pub trait DataReady: Send {
    /// Blocks until the device signals a new sample (`true`) or `timeout` passes (`false`).
    fn wait(&mut self, timeout: Duration) -> io::Result<bool>;
}

/// The burst protocol over a transfer: one [`BurstReader::next_sample`] per new sample, blocking.
pub struct BurstReader<T> {
    spi: T,
    /// The data-ready line and how to name it in errors; `None` polls.
    drdy: Option<(Box<dyn DataReady>, String)>,
    format: BurstFormat,
    /// The device path, for error messages.
    device: String,
    poll_interval: Duration,
    timeout: Duration,
    decoder: Decoder,
    last_cntr: Option<u16>,
    tx: Vec<u8>,
    rx: Vec<u8>,
}

impl<T: SpiTransfer> BurstReader<T> {
    /// A polling reader with the default poll interval and timeout.
    pub fn new(spi: T, device: &str, format: BurstFormat) -> Self {
        let len = BURST_CMD.len() + format.bytes();
        let mut tx = vec![0u8; len];
        tx[..2].copy_from_slice(&BURST_CMD);
        BurstReader {
            spi,
            drdy: None,
            format,
            device: device.to_string(),
            poll_interval: DEFAULT_POLL_INTERVAL,
            timeout: DEFAULT_TIMEOUT,
            decoder: Decoder::new(),
            last_cntr: None,
            tx,
            rx: vec![0u8; len],
        }
    }

    /// Waits on `drdy` before each burst instead of polling; `label` names the line in errors.
    pub fn with_data_ready(mut self, drdy: Box<dyn DataReady>, label: &str) -> Self {
        self.drdy = Some((drdy, label.to_string()));
        self
    }

    pub fn with_poll_interval(mut self, interval: Duration) -> Self {
        self.poll_interval = interval;
        self
    }

    pub fn with_timeout(mut self, timeout: Duration) -> Self {
        self.timeout = timeout;
        self
    }

    pub fn stats(&self) -> BridgeStats {
        self.decoder.stats()
    }

    /// Blocks until a burst with a new DATA_CNTR arrives and returns its sample. Fails with
    /// [`io::ErrorKind::TimedOut`] when none arrives within the timeout, naming the device.
    pub fn next_sample(&mut self) -> Result<ImuSample> {
        let deadline = Instant::now() + self.timeout;
        let mut rejected = None;
        let mut edges = 0u64;
        loop {
            if let Some((drdy, label)) = &mut self.drdy {
                let left = deadline.saturating_duration_since(Instant::now());
                let ready = drdy
                    .wait(left)
                    .map_err(|e| io_err(&self.device, &format!("data-ready on {label}"), e))?;
                if !ready {
                    return Err(self.timeout_error(edges, rejected));
                }
                edges += 1;
            }
            self.spi
                .transfer(&self.tx, &mut self.rx)
                .map_err(|e| io_err(&self.device, "SPI transfer", e))?;
            match decode_burst(self.format, &self.rx[BURST_CMD.len()..]) {
                // The same sample read again: polled faster than the output rate.
                Ok(b) if Some(b.counter) == self.last_cntr => {}
                Ok(b) => {
                    self.last_cntr = Some(b.counter);
                    return Ok(self.decoder.accept(&b));
                }
                Err(e) => {
                    if matches!(e, BurstError::Checksum { .. }) {
                        self.decoder.count_crc_error();
                    }
                    tracing::debug!(device = %self.device, error = %e, "SPI burst rejected");
                    rejected = Some(e);
                }
            }
            if Instant::now() >= deadline {
                return Err(self.timeout_error(edges, rejected));
            }
            if self.drdy.is_none() {
                std::thread::sleep(self.poll_interval);
            }
        }
    }

    fn timeout_error(&self, edges: u64, rejected: Option<BurstError>) -> Error {
        let t = self.timeout;
        let mut msg = match &self.drdy {
            Some((_, label)) if edges == 0 => format!("no data-ready edge on {label} within {t:?}"),
            Some(_) => format!("no new sample within {t:?} after {edges} data-ready edges"),
            None => format!("no new sample within {t:?} (data-ready polled: DATA_CNTR did not advance)"),
        };
        if let Some(e) = rejected {
            msg += &format!("; last burst rejected: {e}");
        }
        Error::Io(io::Error::new(
            io::ErrorKind::TimedOut,
            format!("{}: {msg}", self.device),
        ))
    }
}

fn io_err(device: &str, what: &str, e: io::Error) -> Error {
    Error::Io(io::Error::new(e.kind(), format!("{device}: {what} failed: {e}")))
}

/// [`ImuSource`] fed by a [`BurstReader`] on its own thread.
pub struct SpidevImu {
    rx: mpsc::Receiver<Result<ImuSample>>,
    stats: Arc<Mutex<BridgeStats>>,
    /// An error that arrived behind samples already handed out; returned by the next call.
    pending: Option<Error>,
}

impl SpidevImu {
    /// Starts the reader thread. It stops after the first error (which the next read returns) or once
    /// this is dropped and its current wait ends.
    pub fn spawn<T: SpiTransfer + 'static>(mut reader: BurstReader<T>) -> Result<Self> {
        let (tx, rx) = mpsc::channel(CHANNEL_LEN);
        let stats = Arc::new(Mutex::new(BridgeStats::default()));
        let shared = Arc::clone(&stats);
        std::thread::Builder::new()
            .name("spidev-imu".into())
            .spawn(move || loop {
                let r = reader.next_sample();
                *shared.lock().unwrap_or_else(|p| p.into_inner()) = reader.stats();
                let fatal = r.is_err();
                // A closed channel means the SpidevImu is gone: nobody wants more samples.
                if tx.blocking_send(r).is_err() || fatal {
                    return;
                }
            })?;
        Ok(SpidevImu {
            rx,
            stats,
            pending: None,
        })
    }
}

#[async_trait]
impl ImuSource for SpidevImu {
    async fn read_samples(&mut self, out: &mut Vec<ImuSample>) -> Result<()> {
        if let Some(e) = self.pending.take() {
            return Err(e);
        }
        // `recv` is cancel safe; everything after it is synchronous.
        match self.rx.recv().await {
            None => return Err(Error::Disconnected),
            Some(Err(e)) => return Err(e),
            Some(Ok(s)) => out.push(s),
        }
        while let Ok(m) = self.rx.try_recv() {
            match m {
                Ok(s) => out.push(s),
                Err(e) => {
                    self.pending = Some(e);
                    break;
                }
            }
        }
        Ok(())
    }

    fn stats(&self) -> BridgeStats {
        *self.stats.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// Which edge of the data-ready line means a new sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Edge {
    Rising,
    Falling,
}

/// How the reader learns of a new sample.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Drdy {
    Poll,
    /// `chip` is a path such as `/dev/gpiochip0`; `line` the offset on it.
    Gpio {
        chip: String,
        line: u32,
        edge: Edge,
    },
}

impl Drdy {
    // What the open spidev IMU logs and names in its errors; a build without spidev opens none.
    #[cfg_attr(not(feature = "spidev"), allow(dead_code))]
    fn label(&self) -> String {
        match self {
            Drdy::Poll => "poll".into(),
            Drdy::Gpio { chip, line, .. } => format!("{}:{line}", chip.trim_start_matches("/dev/")),
        }
    }
}

/// A parsed `spidev://` URI.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SpidevConfig {
    pub path: String,
    pub hz: u32,
    pub mode: u8,
    pub burst: BurstFormat,
    pub drdy: Drdy,
    pub poll_interval: Duration,
    pub timeout: Duration,
}

/// Parses `spidev:///dev/spidevB.C?PARAMS`. Parameters, all optional:
///
/// | parameter | meaning | default |
/// | --- | --- | --- |
/// | `hz` | SCLK in Hz; above 1 MHz the ADIS burst is out of spec and a warning is logged | 1000000 |
/// | `mode` | SPI mode 0..3 | 3 |
/// | `burst` | `32` or `16` (bits per gyro/accel value) | 32 |
/// | `drdy` | `poll`, or `CHIP:LINE[:rising/falling]` with CHIP `gpiochip0` or `/dev/gpiochip0` | poll |
/// | `poll_us` | pause between polled bursts that found no new sample (`drdy=poll` only) | 100 |
/// | `timeout_ms` | how long without a new sample is an error | 2000 |
pub fn parse_spidev_uri(uri: &str) -> Result<SpidevConfig> {
    let bad = |reason: String| Error::Uri {
        uri: uri.to_string(),
        reason,
    };
    let url = Url::parse(uri).map_err(|e| bad(format!("not a URI ({e})")))?;
    if url.scheme() != "spidev" {
        return Err(bad(format!("scheme `{}`, expected spidev", url.scheme())));
    }
    if url.host_str().is_some_and(|h| !h.is_empty()) {
        return Err(bad(
            "spidev URIs take a device path and no host: write `spidev:///dev/spidev0.1` with three slashes".into(),
        ));
    }
    let path = url.path();
    if path.is_empty() || path == "/" {
        return Err(bad("missing spidev device path, e.g. /dev/spidev0.1".into()));
    }
    let mut cfg = SpidevConfig {
        path: path.to_string(),
        hz: DEFAULT_HZ,
        mode: DEFAULT_MODE,
        burst: BurstFormat::Bits32,
        drdy: Drdy::Poll,
        poll_interval: DEFAULT_POLL_INTERVAL,
        timeout: DEFAULT_TIMEOUT,
    };
    let mut poll_given = false;
    for (key, value) in url.query_pairs() {
        let int = |what: &str, min: u64, max: u64| -> Result<u64> {
            value
                .parse::<u64>()
                .ok()
                .filter(|v| (min..=max).contains(v))
                .ok_or_else(|| bad(format!("{what} `{value}` is not an integer in {min}..={max}")))
        };
        match &*key {
            "hz" => cfg.hz = int("hz", 1, u64::from(u32::MAX))? as u32,
            "mode" => cfg.mode = int("mode", 0, 3)? as u8,
            "burst" => {
                cfg.burst = match &*value {
                    "32" => BurstFormat::Bits32,
                    "16" => BurstFormat::Bits16,
                    _ => return Err(bad(format!("burst `{value}`, expected 32 or 16"))),
                }
            }
            "drdy" => cfg.drdy = parse_drdy(&value).map_err(bad)?,
            "poll_us" => {
                cfg.poll_interval = Duration::from_micros(int("poll_us", 0, 1_000_000)?);
                poll_given = true;
            }
            "timeout_ms" => cfg.timeout = Duration::from_millis(int("timeout_ms", 1, 3_600_000)?),
            _ => {
                return Err(bad(format!(
                    "unknown parameter `{key}` (known: hz, mode, burst, drdy, poll_us, timeout_ms)"
                )))
            }
        }
    }
    if poll_given && cfg.drdy != Drdy::Poll {
        return Err(bad("`poll_us` applies only to drdy=poll".into()));
    }
    Ok(cfg)
}

fn parse_drdy(value: &str) -> std::result::Result<Drdy, String> {
    if value == "poll" {
        return Ok(Drdy::Poll);
    }
    let usage = || format!("drdy `{value}`, expected `poll` or CHIP:LINE such as gpiochip0:17 (optionally :falling)");
    let mut parts = value.split(':');
    let (Some(chip), Some(line)) = (parts.next(), parts.next()) else {
        return Err(usage());
    };
    let edge = match parts.next() {
        None | Some("rising") => Edge::Rising,
        Some("falling") => Edge::Falling,
        Some(_) => return Err(usage()),
    };
    if parts.next().is_some() || chip.is_empty() {
        return Err(usage());
    }
    let line = line.parse::<u32>().map_err(|_| usage())?;
    let chip = if chip.starts_with('/') {
        chip.to_string()
    } else {
        format!("/dev/{chip}")
    };
    Ok(Drdy::Gpio { chip, line, edge })
}

/// Opens the IMU at a `spidev://` URI (Linux only) and starts reading.
pub fn open_spidev(uri: &str) -> Result<Box<dyn ImuSource>> {
    let cfg = parse_spidev_uri(uri)?;
    if cfg.hz > BURST_MAX_HZ {
        tracing::warn!(
            uri,
            hz = cfg.hz,
            max_hz = BURST_MAX_HZ,
            "SPI clock above the ADIS burst-read maximum: expect checksum errors"
        );
    }
    open_platform(uri, &cfg)
}

#[cfg(not(feature = "spidev"))]
fn open_platform(uri: &str, _cfg: &SpidevConfig) -> Result<Box<dyn ImuSource>> {
    Err(crate::error::not_built(uri, "spidev"))
}

#[cfg(all(not(target_os = "linux"), feature = "spidev"))]
fn open_platform(uri: &str, _cfg: &SpidevConfig) -> Result<Box<dyn ImuSource>> {
    Err(Error::Uri {
        uri: uri.to_string(),
        reason: "spidev is available on Linux only".into(),
    })
}

#[cfg(all(target_os = "linux", feature = "spidev"))]
fn open_platform(uri: &str, cfg: &SpidevConfig) -> Result<Box<dyn ImuSource>> {
    use spidev::{SpiModeFlags, Spidev, SpidevOptions};

    let open_err = |what: &str, e: io::Error| Error::Open {
        uri: uri.to_string(),
        source: io::Error::new(e.kind(), format!("{what}: {e}")),
    };
    let mut dev = Spidev::open(&cfg.path).map_err(|e| open_err(&cfg.path, e))?;
    let mode = match cfg.mode {
        0 => SpiModeFlags::SPI_MODE_0,
        1 => SpiModeFlags::SPI_MODE_1,
        2 => SpiModeFlags::SPI_MODE_2,
        _ => SpiModeFlags::SPI_MODE_3,
    };
    let opts = SpidevOptions::new()
        .bits_per_word(8)
        .max_speed_hz(cfg.hz)
        .mode(mode)
        .build();
    dev.configure(&opts).map_err(|e| {
        open_err(
            &format!("configuring {} (mode {}, {} Hz)", cfg.path, cfg.mode, cfg.hz),
            e,
        )
    })?;
    let mut reader = BurstReader::new(SpidevBus(dev), &cfg.path, cfg.burst)
        .with_poll_interval(cfg.poll_interval)
        .with_timeout(cfg.timeout);
    if let Drdy::Gpio { chip, line, edge } = &cfg.drdy {
        let label = cfg.drdy.label();
        let drdy = GpioDrdy::request(chip, *line, *edge).map_err(|e| open_err(&format!("GPIO line {label}"), e))?;
        reader = reader.with_data_ready(Box::new(drdy), &label);
    }
    tracing::info!(uri, path = %cfg.path, hz = cfg.hz, mode = cfg.mode, drdy = %cfg.drdy.label(), "opened spidev IMU");
    Ok(Box::new(SpidevImu::spawn(reader)?))
}

#[cfg(all(target_os = "linux", feature = "spidev"))]
struct SpidevBus(spidev::Spidev);

#[cfg(all(target_os = "linux", feature = "spidev"))]
impl SpiTransfer for SpidevBus {
    fn transfer(&mut self, tx: &[u8], rx: &mut [u8]) -> io::Result<()> {
        let mut t = spidev::SpidevTransfer::read_write(tx, rx);
        self.0.transfer(&mut t)
    }
}

/// The data-ready line through the GPIO character device (uAPI v2).
#[cfg(all(target_os = "linux", feature = "spidev"))]
struct GpioDrdy(gpiocdev::Request);

#[cfg(all(target_os = "linux", feature = "spidev"))]
impl GpioDrdy {
    fn request(chip: &str, line: u32, edge: Edge) -> io::Result<Self> {
        use gpiocdev::line::EdgeDetection;
        let edge = match edge {
            Edge::Rising => EdgeDetection::RisingEdge,
            Edge::Falling => EdgeDetection::FallingEdge,
        };
        gpiocdev::Request::builder()
            .on_chip(chip)
            .with_consumer("ratectl-imu-drdy")
            .with_line(line)
            .as_input()
            .with_edge_detection(edge)
            .request()
            .map(GpioDrdy)
            .map_err(io::Error::other)
    }
}

#[cfg(all(target_os = "linux", feature = "spidev"))]
impl DataReady for GpioDrdy {
    fn wait(&mut self, timeout: Duration) -> io::Result<bool> {
        if !self.0.wait_edge_event(timeout).map_err(io::Error::other)? {
            return Ok(false);
        }
        // Only the latest edge matters: older ones are samples already overwritten, which DATA_CNTR
        // reports as a gap.
        while self.0.has_edge_event().map_err(io::Error::other)? {
            self.0.read_edge_event().map_err(io::Error::other)?;
        }
        Ok(true)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::VecDeque;

    const GYRO_DPS_PER_OUT_LSB: f64 = 0.025;
    const ACCEL_G_PER_OUT_LSB: f64 = 0.25e-3;

    /// Builds a burst word by word as the datasheet lays it out, independently of [`decode_burst`].
    fn adis_burst(format: BurstFormat, diag: u16, gyro: [i32; 3], accel: [i32; 3], temp: i16, cntr: u16) -> Vec<u8> {
        let mut words: Vec<u16> = vec![diag];
        for v in gyro.iter().chain(&accel) {
            let (out, low) = ((*v >> 16) as u16, *v as u16);
            match format {
                BurstFormat::Bits32 => words.extend([low, out]),
                BurstFormat::Bits16 => words.push(out),
            }
        }
        words.extend([temp as u16, cntr]);
        let mut bytes: Vec<u8> = words.iter().flat_map(|w| w.to_be_bytes()).collect();
        let sum: u32 = bytes.iter().map(|&b| u32::from(b)).sum();
        bytes.extend(((sum & 0xFFFF) as u16).to_be_bytes());
        bytes
    }

    /// What the simulated device outputs for sample `c`.
    fn raw(c: u16) -> ([i32; 3], [i32; 3]) {
        let c = i32::from(c);
        (
            // Wraps past i32 near the counter's wrap, as the device's 32-bit registers would.
            [c * 1000 + 7, c.wrapping_mul(-65536), 40 << 16],
            [4000 << 16, c - 500, -(4000 << 16)],
        )
    }

    /// A simulated ADIS device on the far side of the transfer.
    struct Device {
        format: BurstFormat,
        counter: u16,
        /// Polled mode: the device produces a new sample every this many bursts.
        bursts_per_sample: Option<u32>,
        bursts: u32,
        /// DATA_CNTR increments for the coming data-ready edges; when none are left the line stays quiet.
        edges: VecDeque<u16>,
        edge_period: Duration,
        /// Counters whose next burst goes out with one bit flipped.
        corrupt: Vec<u16>,
        zeros: bool,
        fail: bool,
        commands: Vec<[u8; 2]>,
    }

    impl Device {
        fn new(format: BurstFormat, counter: u16) -> Arc<Mutex<Device>> {
            Arc::new(Mutex::new(Device {
                format,
                counter,
                bursts_per_sample: None,
                bursts: 0,
                edges: VecDeque::new(),
                edge_period: Duration::ZERO,
                corrupt: Vec::new(),
                zeros: false,
                fail: false,
                commands: Vec::new(),
            }))
        }
    }

    struct FakeSpi(Arc<Mutex<Device>>);

    impl SpiTransfer for FakeSpi {
        fn transfer(&mut self, tx: &[u8], rx: &mut [u8]) -> io::Result<()> {
            let mut d = self.0.lock().unwrap();
            if d.fail {
                return Err(io::Error::from_raw_os_error(5));
            }
            assert_eq!(tx.len(), rx.len());
            d.commands.push([tx[0], tx[1]]);
            // The word clocked out during the command is left over from the previous transaction.
            rx[..2].copy_from_slice(&[0xDE, 0xAD]);
            let c = d.counter;
            let (gyro, accel) = raw(c);
            let mut burst = adis_burst(d.format, 0x0010 * (c % 2), gyro, accel, 251, c);
            if tx[..2] != BURST_CMD {
                burst.fill(0xFF);
            }
            if d.zeros {
                burst.fill(0);
            }
            if let Some(i) = d.corrupt.iter().position(|&k| k == c) {
                d.corrupt.remove(i);
                burst[5] ^= 0x04;
            }
            rx[2..].copy_from_slice(&burst);
            d.bursts += 1;
            if let Some(n) = d.bursts_per_sample {
                if d.bursts.is_multiple_of(n) {
                    d.counter = d.counter.wrapping_add(1);
                }
            }
            Ok(())
        }
    }

    struct FakeDrdy(Arc<Mutex<Device>>);

    impl DataReady for FakeDrdy {
        fn wait(&mut self, timeout: Duration) -> io::Result<bool> {
            let (step, period) = {
                let mut d = self.0.lock().unwrap();
                (d.edges.pop_front(), d.edge_period)
            };
            match step {
                Some(step) => {
                    std::thread::sleep(period);
                    let mut d = self.0.lock().unwrap();
                    d.counter = d.counter.wrapping_add(step);
                    Ok(true)
                }
                None => {
                    std::thread::sleep(timeout);
                    Ok(false)
                }
            }
        }
    }

    fn polled(dev: &Arc<Mutex<Device>>) -> BurstReader<FakeSpi> {
        BurstReader::new(FakeSpi(dev.clone()), "/dev/spidev9.9", dev.lock().unwrap().format)
            .with_poll_interval(Duration::ZERO)
            .with_timeout(Duration::from_millis(100))
    }

    fn on_gpio(dev: &Arc<Mutex<Device>>) -> BurstReader<FakeSpi> {
        polled(dev).with_data_ready(Box::new(FakeDrdy(dev.clone())), "gpiochip3:17")
    }

    fn counters(r: &mut BurstReader<FakeSpi>, n: usize) -> Vec<u64> {
        (0..n).map(|_| r.next_sample().unwrap().counter).collect()
    }

    fn timed_out(r: Result<ImuSample>) -> String {
        match r {
            Err(Error::Io(e)) if e.kind() == io::ErrorKind::TimedOut => e.to_string(),
            other => panic!("expected a timeout, got {other:?}"),
        }
    }

    #[test]
    fn checksum_is_the_byte_sum_before_it() {
        // DIAG_STAT 0x0001, X_GYRO_OUT 0x0203, DATA_CNTR 0x00FF: bytes sum to 1 + 2 + 3 + 0xFF = 0x105.
        let mut b = [0u8; 20];
        b[1] = 0x01;
        b[2] = 0x02;
        b[3] = 0x03;
        b[17] = 0xFF;
        b[18..].copy_from_slice(&[0x01, 0x05]);
        let burst = decode_burst(BurstFormat::Bits16, &b).unwrap();
        assert_eq!((burst.diag, burst.gyro[0], burst.counter), (1, 0x0203 << 16, 0xFF));
        b[19] = 0x06;
        assert_eq!(
            decode_burst(BurstFormat::Bits16, &b),
            Err(BurstError::Checksum {
                sum: 0x105,
                sent: 0x106
            })
        );
        assert_eq!(decode_burst(BurstFormat::Bits16, &[0; 20]), Err(BurstError::AllZero));
        assert_eq!(
            decode_burst(BurstFormat::Bits32, &b),
            Err(BurstError::Length { got: 20, want: 32 })
        );
    }

    #[test]
    fn decodes_32_bit_burst_low_word_first() {
        // Words as the datasheet lists them: DIAG, then LOW before OUT for each axis.
        let words: [u16; 15] = [
            0x0010, // DIAG_STAT
            0x8000, 40, // X gyro: 40.5 OUT LSB
            0x0000, 0xFFFF, // Y gyro: -1 OUT LSB
            0x0000, 0x8000, // Z gyro: -32768 OUT LSB, the negative full scale
            0x0000, 4000, // X accel: 4000 OUT LSB
            0x4000, 0x0000, // Y accel: a quarter of an OUT LSB
            0xC000, 0xFFFF, // Z accel: -0.25 OUT LSB
            251,    // TEMP_OUT
            0x1234, // DATA_CNTR
        ];
        let mut b: Vec<u8> = words.iter().flat_map(|w| w.to_be_bytes()).collect();
        let sum = b.iter().fold(0u16, |s, &x| s.wrapping_add(x.into()));
        b.extend(sum.to_be_bytes());
        let mut d = Decoder::new();
        let s = d.accept(&decode_burst(BurstFormat::Bits32, &b).unwrap());
        let want_gyro = [40.5 * GYRO_DPS_PER_OUT_LSB, -GYRO_DPS_PER_OUT_LSB, -819.2];
        let want_accel = [1.0, 0.25 * ACCEL_G_PER_OUT_LSB, -0.25 * ACCEL_G_PER_OUT_LSB];
        for i in 0..3 {
            assert!((s.gyro_dps[i] - want_gyro[i]).abs() < 1e-12, "{:?}", s.gyro_dps);
            assert!((s.accel_g[i] - want_accel[i]).abs() < 1e-12, "{:?}", s.accel_g);
        }
        assert!((s.temp_c - 25.1).abs() < 1e-9);
        assert_eq!((s.diag, s.counter), (0x0010, 0x1234));
    }

    #[test]
    fn sixteen_bit_burst_has_zero_low_words() {
        let b = adis_burst(
            BurstFormat::Bits16,
            0,
            [-400 << 16, 1 << 16, 0],
            [4000 << 16, 0, 0],
            -55,
            9,
        );
        assert_eq!(b.len(), 20);
        let s = Decoder::new().accept(&decode_burst(BurstFormat::Bits16, &b).unwrap());
        assert!((s.gyro_dps[0] + 10.0).abs() < 1e-12);
        assert!((s.gyro_dps[1] - GYRO_DPS_PER_OUT_LSB).abs() < 1e-12);
        assert!((s.accel_g[0] - 1.0).abs() < 1e-12);
        assert!((s.temp_c + 5.5).abs() < 1e-9);
    }

    #[test]
    fn polled_reads_skip_repeats_and_deliver_every_sample() {
        for format in [BurstFormat::Bits32, BurstFormat::Bits16] {
            let dev = Device::new(format, 100);
            dev.lock().unwrap().bursts_per_sample = Some(3);
            let mut r = polled(&dev);
            let mut got = Vec::new();
            for _ in 0..20 {
                got.push(r.next_sample().unwrap());
            }
            assert_eq!(
                got.iter().map(|s| s.counter).collect::<Vec<_>>(),
                (100..120).collect::<Vec<_>>()
            );
            let (gyro, accel) = raw(107);
            let keep = |v: i32| match format {
                BurstFormat::Bits32 => v,
                BurstFormat::Bits16 => v & !0xFFFF,
            };
            for i in 0..3 {
                let want = f64::from(keep(gyro[i])) / 65536.0 * GYRO_DPS_PER_OUT_LSB;
                assert!((got[7].gyro_dps[i] - want).abs() < 1e-12, "{format:?} {i}");
                let want = f64::from(keep(accel[i])) / 65536.0 * ACCEL_G_PER_OUT_LSB;
                assert!((got[7].accel_g[i] - want).abs() < 1e-12, "{format:?} {i}");
            }
            assert_eq!(got[7].diag, 0x0010);
            let stats = r.stats();
            assert_eq!((stats.frames, stats.gaps, stats.crc_errors), (20, 0, 0));
            let d = dev.lock().unwrap();
            // Each sample was seen on three bursts (the first one read twice less), all with the command.
            assert!(d.commands.len() >= 20 * 3 - 2, "{}", d.commands.len());
            assert!(d.commands.iter().all(|c| *c == [0x68, 0x00]));
        }
    }

    #[test]
    fn data_ready_line_counts_gaps_across_the_wrap() {
        let dev = Device::new(BurstFormat::Bits32, 65533);
        dev.lock().unwrap().edges = VecDeque::from([0, 1, 1, 3, 1, 1]);
        let mut r = on_gpio(&dev);
        assert_eq!(counters(&mut r, 6), vec![65533, 65534, 65535, 65538, 65539, 65540]);
        let stats = r.stats();
        assert_eq!((stats.frames, stats.gaps, stats.samples_missing), (6, 1, 2));
        // One burst per edge: data-ready means no polling.
        assert_eq!(dev.lock().unwrap().commands.len(), 6);
    }

    #[test]
    fn checksum_errors_are_counted_retried_when_polled_lost_on_data_ready() {
        let dev = Device::new(BurstFormat::Bits32, 0);
        {
            let mut d = dev.lock().unwrap();
            d.bursts_per_sample = Some(2);
            d.corrupt = vec![5];
        }
        let mut r = polled(&dev);
        // The corrupted read of sample 5 is polled again before the device moves on.
        assert_eq!(counters(&mut r, 10), (0..10).collect::<Vec<_>>());
        let stats = r.stats();
        assert_eq!((stats.crc_errors, stats.gaps, stats.frames), (1, 0, 10));

        let dev = Device::new(BurstFormat::Bits16, 0);
        {
            let mut d = dev.lock().unwrap();
            d.edges = std::iter::once(0).chain([1; 9]).collect();
            d.corrupt = vec![5];
        }
        let mut r = on_gpio(&dev);
        // On data-ready the corrupted sample is gone: its neighbours show the gap.
        assert_eq!(counters(&mut r, 9), vec![0, 1, 2, 3, 4, 6, 7, 8, 9]);
        let stats = r.stats();
        assert_eq!((stats.crc_errors, stats.gaps, stats.samples_missing), (1, 1, 1));
    }

    #[test]
    fn silent_data_ready_times_out_naming_the_device_and_line() {
        let dev = Device::new(BurstFormat::Bits32, 0);
        let mut r = on_gpio(&dev);
        let t0 = Instant::now();
        let e = timed_out(r.next_sample());
        assert!(t0.elapsed() >= Duration::from_millis(100));
        assert!(
            e.contains("/dev/spidev9.9") && e.contains("no data-ready edge on gpiochip3:17"),
            "{e}"
        );
        assert!(dev.lock().unwrap().commands.is_empty());
    }

    #[test]
    fn polled_device_that_stops_counting_times_out() {
        let dev = Device::new(BurstFormat::Bits32, 42);
        let mut r = polled(&dev);
        assert_eq!(r.next_sample().unwrap().counter, 42);
        let e = timed_out(r.next_sample());
        assert!(
            e.contains("/dev/spidev9.9") && e.contains("DATA_CNTR did not advance"),
            "{e}"
        );

        let dev = Device::new(BurstFormat::Bits32, 0);
        dev.lock().unwrap().zeros = true;
        let e = timed_out(polled(&dev).next_sample());
        assert!(e.contains("all bytes zero"), "{e}");
    }

    #[test]
    fn transfer_errors_name_the_device() {
        let dev = Device::new(BurstFormat::Bits32, 0);
        dev.lock().unwrap().fail = true;
        match polled(&dev).next_sample() {
            Err(Error::Io(e)) => assert!(e.to_string().contains("/dev/spidev9.9: SPI transfer failed"), "{e}"),
            other => panic!("{other:?}"),
        }
    }

    #[tokio::test]
    async fn spidev_imu_is_cancel_safe_then_reports_the_timeout() {
        let dev = Device::new(BurstFormat::Bits32, 0);
        {
            let mut d = dev.lock().unwrap();
            d.edges = std::iter::once(0).chain(std::iter::repeat_n(1, 199)).collect();
            d.edge_period = Duration::from_micros(200);
        }
        let mut imu = SpidevImu::spawn(on_gpio(&dev)).unwrap();
        let mut out = Vec::new();
        let mut cancelled = 0;
        let err = loop {
            // A deadline shorter than the sample period drops many reads mid-wait.
            match tokio::time::timeout(Duration::from_micros(50), imu.read_samples(&mut out)).await {
                Err(_) => cancelled += 1,
                Ok(Ok(())) => {}
                Ok(Err(e)) => break e,
            }
        };
        assert!(cancelled > 0);
        assert_eq!(
            out.iter().map(|s| s.counter).collect::<Vec<_>>(),
            (0..200).collect::<Vec<_>>()
        );
        assert!(
            matches!(&err, Error::Io(e) if e.kind() == io::ErrorKind::TimedOut),
            "{err:?}"
        );
        // The timeout's words are in the I/O error, the source.
        assert!(crate::error::chain(&err).contains("gpiochip3:17"), "{err:?}");
        assert_eq!(imu.stats().frames, 200);
        assert!(matches!(imu.read_samples(&mut out).await, Err(Error::Disconnected)));
    }

    fn uri_err(uri: &str) -> String {
        match parse_spidev_uri(uri) {
            Err(e @ Error::Uri { .. }) => e.to_string(),
            other => panic!("{uri}: expected Error::Uri, got {other:?}"),
        }
    }

    #[test]
    fn parses_spidev_uris_with_defaults() {
        assert_eq!(
            parse_spidev_uri("spidev:///dev/spidev0.1").unwrap(),
            SpidevConfig {
                path: "/dev/spidev0.1".into(),
                hz: 1_000_000,
                mode: 3,
                burst: BurstFormat::Bits32,
                drdy: Drdy::Poll,
                poll_interval: Duration::from_micros(100),
                timeout: Duration::from_secs(2),
            }
        );
        let c = parse_spidev_uri("spidev:///dev/spidev1.0?hz=2000000&mode=0&burst=16&drdy=gpiochip0:17&timeout_ms=50")
            .unwrap();
        assert_eq!((c.hz, c.mode, c.burst), (2_000_000, 0, BurstFormat::Bits16));
        assert_eq!(
            c.drdy,
            Drdy::Gpio {
                chip: "/dev/gpiochip0".into(),
                line: 17,
                edge: Edge::Rising
            }
        );
        assert_eq!(c.timeout, Duration::from_millis(50));
        let c = parse_spidev_uri("spidev:///dev/spidev0.0?drdy=/dev/gpiochip2:5:falling").unwrap();
        assert_eq!(
            c.drdy,
            Drdy::Gpio {
                chip: "/dev/gpiochip2".into(),
                line: 5,
                edge: Edge::Falling
            }
        );
        assert_eq!(c.drdy.label(), "gpiochip2:5");
        let c = parse_spidev_uri("spidev:///dev/spidev0.0?drdy=poll&poll_us=0").unwrap();
        assert_eq!(c.poll_interval, Duration::ZERO);
    }

    #[test]
    fn bad_spidev_uris_name_the_problem() {
        let e = uri_err("spidev:///dev/spidev0.1?hz=fast");
        assert!(
            e.contains("spidev:///dev/spidev0.1?hz=fast") && e.contains("hz `fast`"),
            "{e}"
        );
        assert!(uri_err("spidev:///dev/spidev0.1?hz=0").contains("hz `0`"));
        assert!(uri_err("spidev:///dev/spidev0.1?hz=99999999999").contains("hz `99999999999`"));
        assert!(uri_err("spidev:///dev/spidev0.1?baud=9600").contains("unknown parameter `baud`"));
        assert!(uri_err("spidev://").contains("missing spidev device path"));
        assert!(uri_err("spidev:///").contains("missing spidev device path"));
        assert!(uri_err("spidev://dev/spidev0.1").contains("three slashes"));
        assert!(uri_err("spidev:///dev/spidev0.1?mode=4").contains("mode `4`"));
        assert!(uri_err("spidev:///dev/spidev0.1?burst=24").contains("burst `24`"));
        for drdy in [
            "gpio",
            "gpiochip0",
            "gpiochip0:x",
            ":3",
            "gpiochip0:3:up",
            "gpiochip0:3:rising:x",
        ] {
            let e = uri_err(&format!("spidev:///dev/spidev0.1?drdy={drdy}"));
            assert!(e.contains(&format!("drdy `{drdy}`")), "{e}");
        }
        assert!(uri_err("spidev:///dev/spidev0.1?drdy=gpiochip0:3&poll_us=10").contains("only to drdy=poll"));
        assert!(uri_err("spidev:///dev/spidev0.1?timeout_ms=0").contains("timeout_ms `0`"));
        assert!(uri_err("spibridge+serial:///dev/ttyACM0").contains("expected spidev"));
    }

    #[cfg(all(target_os = "linux", feature = "spidev"))]
    #[test]
    fn missing_spidev_device_is_an_open_error() {
        match open_spidev("spidev:///dev/spidev-does-not-exist?hz=500000") {
            Err(e @ Error::Open { .. }) => assert!(e.to_string().contains("/dev/spidev-does-not-exist"), "{e}"),
            Err(e) => panic!("expected Error::Open, got {e:?}"),
            Ok(_) => panic!("opened a device that does not exist"),
        }
    }
}
