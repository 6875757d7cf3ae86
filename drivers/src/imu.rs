//! The IMU as the controller sees it: an object-safe async [`ImuSource`] trait and [`BridgeImu`], which
//! decodes a byte stream from any `AsyncRead` with a [`StreamDecoder`]: the SPI bridge's frames by
//! default, or a unit's own protocol ([`crate::serial_imu`]).

use async_trait::async_trait;
use tokio::io::{AsyncRead, AsyncReadExt};

use crate::bridge::{BridgeStats, Decoder, ImuSample};
use crate::error::{io_error, Error, Result};

/// Standard gravity, m/s² per g: every conversion between g (ratectl's unit) and m/s² (the links' and ROS's)
/// uses this one.
pub const STANDARD_GRAVITY_MPS2: f64 = 9.80665;

/// A stream of IMU samples.
#[async_trait]
pub trait ImuSource: Send {
    /// Waits until at least one sample is decoded, then appends every sample available to `out`.
    ///
    /// Cancel safe: if the future is dropped, no decoded sample is lost (bytes already read stay in
    /// the decoder). Returns [`Error::Disconnected`] when the stream ends.
    async fn read_samples(&mut self, out: &mut Vec<ImuSample>) -> Result<()>;
    /// Decoder counters so far.
    fn stats(&self) -> BridgeStats;
    /// Moves the raw CAN frames received since the last call into `out`, for the recording's raw-frame
    /// channel. Sources that are not on CAN have none.
    fn take_raw_frames(&mut self, _out: &mut Vec<crate::can::Frame>) {}
    /// Who the unit says it is, where its protocol carries that (an IIO ADIS's serial number, a J1939
    /// NAME); `None` for a link that carries no identity.
    fn identity(&self) -> Option<ImuIdentity> {
        None
    }
    /// The rate the unit outputs at, where the link knows it (set at connect, or read from the unit): the
    /// run's sample rate. `None`: the procedure's.
    fn sample_rate_hz(&self) -> Option<f64> {
        None
    }
}

/// What a unit says about itself. Every field is what the device reported, as text.
#[derive(Debug, Clone, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub struct ImuIdentity {
    /// The model as the device names itself (`adis16505-2`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub serial: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub product_id: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub firmware: Option<String>,
}

/// Read buffer size. At 100k samples/s of 35-byte frames the stream carries 3.5 MB/s; 64 KiB per read
/// keeps the syscall rate under ~60/s.
pub const READ_BUF_LEN: usize = 64 * 1024;

/// How long a stream may carry bytes without one valid frame, from its first byte, before it is taken for
/// noise: a wrong baud rate, or another protocol. A right one syncs within a few frames.
pub const NOISE_WINDOW: std::time::Duration = std::time::Duration::from_millis(1500);

/// Turns a byte stream into samples: the SPI bridge's frames, or a unit's own datagrams.
pub trait StreamDecoder: Send {
    /// Decodes every whole frame of the bytes seen so far (these and the ones kept from before) into `out`.
    fn push(&mut self, bytes: &[u8], out: &mut Vec<ImuSample>);
    fn stats(&self) -> BridgeStats;
    /// Who the unit said it is, once its stream has carried that.
    fn identity(&self) -> Option<ImuIdentity> {
        None
    }
    /// What a message must carry to make a sample, for the error when none does (counted in
    /// [`BridgeStats::bad_frames`]).
    fn needs(&self) -> &'static str {
        "angular rate and acceleration"
    }
    /// The output rate, where the configuration or the stream says it.
    fn sample_rate_hz(&self) -> Option<f64> {
        None
    }
}

impl StreamDecoder for Decoder {
    fn push(&mut self, bytes: &[u8], out: &mut Vec<ImuSample>) {
        Decoder::push(self, bytes, out)
    }
    fn stats(&self) -> BridgeStats {
        Decoder::stats(self)
    }
}

/// [`ImuSource`] over a byte stream: SPI-bridge frames unless given another [`StreamDecoder`].
#[derive(Debug)]
pub struct BridgeImu<R, D = Decoder> {
    reader: R,
    decoder: D,
    buf: Box<[u8]>,
    /// Samples decoded while waiting for the unit's identity, handed out first.
    early: Vec<ImuSample>,
    /// Until the first valid frame: when the first byte came, and how many have come.
    unsynced: Option<(tokio::time::Instant, u64)>,
}

impl<R: AsyncRead + Unpin + Send> BridgeImu<R> {
    pub fn new(reader: R) -> Self {
        BridgeImu::with_decoder(reader, Decoder::new())
    }
}

impl<R: AsyncRead + Unpin + Send, D: StreamDecoder> BridgeImu<R, D> {
    pub fn with_decoder(reader: R, decoder: D) -> Self {
        BridgeImu {
            reader,
            decoder,
            buf: vec![0u8; READ_BUF_LEN].into_boxed_slice(),
            early: Vec::new(),
            unsynced: None,
        }
    }

    /// Fails once the stream has carried bytes for [`NOISE_WINDOW`] without one sample. An identity read at
    /// open does not count: the stream after it may still be another output configuration's.
    fn check_noise(&mut self, n: usize) -> Result<()> {
        let stats = self.decoder.stats();
        if stats.frames > 0 {
            self.unsynced = None;
            return Ok(());
        }
        let now = tokio::time::Instant::now();
        let (first, bytes) = self.unsynced.get_or_insert((now, 0));
        *bytes += n as u64;
        let seconds = now.duration_since(*first);
        if seconds >= NOISE_WINDOW && stats.bad_frames > 0 {
            return Err(Error::Unusable {
                frames: stats.bad_frames,
                seconds: seconds.as_secs_f64(),
                needs: self.decoder.needs().to_string(),
            });
        }
        if seconds >= NOISE_WINDOW {
            return Err(Error::Noise {
                bytes: *bytes,
                seconds: seconds.as_secs_f64(),
            });
        }
        Ok(())
    }

    pub fn into_inner(self) -> R {
        self.reader
    }

    /// Reads for up to `within` until the decoder knows the unit's identity (after a request for it).
    /// `false`: none in time, and the samples that came meanwhile are kept. Once it has come they are
    /// dropped: the answer may have taken a sample's place (a STIM300's does), and the run then starts on
    /// an unbroken stream after it.
    pub async fn await_identity(&mut self, within: std::time::Duration) -> Result<bool> {
        let deadline = tokio::time::Instant::now() + within;
        while self.decoder.identity().is_none() {
            let n = match tokio::time::timeout_at(deadline, self.reader.read(&mut self.buf)).await {
                Ok(r) => r.map_err(io_error)?,
                Err(_) => return Ok(false),
            };
            if n == 0 {
                return Err(Error::Disconnected);
            }
            self.decoder.push(&self.buf[..n], &mut self.early);
            self.check_noise(n)?;
        }
        self.early.clear();
        Ok(true)
    }
}

#[async_trait]
impl<R: AsyncRead + Unpin + Send, D: StreamDecoder> ImuSource for BridgeImu<R, D> {
    async fn read_samples(&mut self, out: &mut Vec<ImuSample>) -> Result<()> {
        if !self.early.is_empty() {
            out.append(&mut self.early);
            return Ok(());
        }
        let before = out.len();
        while out.len() == before {
            // `read` is cancel safe, and decoding happens synchronously after it returns.
            let n = self.reader.read(&mut self.buf).await.map_err(io_error)?;
            if n == 0 {
                return Err(Error::Disconnected);
            }
            self.decoder.push(&self.buf[..n], out);
            self.check_noise(n)?;
        }
        Ok(())
    }

    fn stats(&self) -> BridgeStats {
        self.decoder.stats()
    }

    fn identity(&self) -> Option<ImuIdentity> {
        self.decoder.identity()
    }

    fn sample_rate_hz(&self) -> Option<f64> {
        self.decoder.sample_rate_hz()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bridge::Burst;
    use tokio::io::AsyncWriteExt;

    #[tokio::test]
    async fn reads_until_a_sample_then_reports_eof() {
        let (mut tx, rx) = tokio::io::duplex(64);
        let mut imu = BridgeImu::new(rx);
        let writer = tokio::spawn(async move {
            let frame = Burst::from_si([1.0, 2.0, 3.0], [0.0, 0.0, 1.0], 20.0, 7, 0).encode();
            // Dribble the frame so read_samples has to wait across several reads.
            for chunk in frame.chunks(4) {
                tx.write_all(chunk).await.unwrap();
                tokio::task::yield_now().await;
            }
            let more: Vec<u8> = (8..11u16)
                .flat_map(|c| Burst::from_si([0.0; 3], [0.0; 3], 0.0, c, 0).encode())
                .collect();
            tx.write_all(&more).await.unwrap();
        });
        let mut out = Vec::new();
        imu.read_samples(&mut out).await.unwrap();
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].counter, 7);
        assert!((out[0].gyro_dps[2] - 3.0).abs() < 1e-6);
        // The pipe holds 64 bytes, so the rest only arrives as we keep reading.
        while out.len() < 4 {
            imu.read_samples(&mut out).await.unwrap();
        }
        writer.await.unwrap();
        assert_eq!(out.iter().map(|s| s.counter).collect::<Vec<_>>(), vec![7, 8, 9, 10]);
        assert_eq!(imu.stats().frames, 4);
        assert!(matches!(imu.read_samples(&mut out).await, Err(Error::Disconnected)));
    }

    /// Bytes that never make a frame (a unit at another baud rate) fail within the noise window, naming
    /// the likely cause; garbage before a good stream does not.
    #[tokio::test(start_paused = true)]
    async fn noise_without_a_frame_fails_within_the_window_and_garbage_then_frames_does_not() {
        let (mut tx, rx) = tokio::io::duplex(4096);
        let mut imu = BridgeImu::new(rx);
        let writer = tokio::spawn(async move {
            // A frame's bytes scrambled as a UART at the wrong rate would: plenty of bytes, no sync.
            let mut x = 0x1234_5678u64;
            for _ in 0..40 {
                let chunk = crate::bridge::garbage(&mut x, 300);
                if tx.write_all(&chunk).await.is_err() {
                    return;
                }
                tokio::time::sleep(std::time::Duration::from_millis(100)).await;
            }
        });
        let t0 = tokio::time::Instant::now();
        let mut out = Vec::new();
        let err = imu.read_samples(&mut out).await.unwrap_err();
        let waited = t0.elapsed();
        assert!(matches!(err, Error::Noise { .. }), "{err}");
        assert!(err.to_string().contains("wrong baud rate"), "{err}");
        assert!(waited >= NOISE_WINDOW && waited < NOISE_WINDOW + std::time::Duration::from_millis(200));
        assert!(out.is_empty());
        writer.abort();

        let (mut tx, rx) = tokio::io::duplex(1 << 16);
        let mut imu = BridgeImu::new(rx);
        let mut bytes = vec![0x55u8; 5000];
        bytes.extend(Burst::from_si([0.0; 3], [0.0, 0.0, 1.0], 20.0, 1, 0).encode());
        tx.write_all(&bytes).await.unwrap();
        imu.read_samples(&mut out).await.unwrap();
        assert_eq!(out.len(), 1);
    }
}
