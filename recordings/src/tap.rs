//! What a recording shows to a live viewer: its channels, and each message as it is written.

/// A channel of the recording, as [`crate::Recorder`] added it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChannelInfo {
    /// The MCAP channel id, which is also the id the live view advertises.
    pub id: u16,
    pub topic: String,
    /// `cdr` or `json`.
    pub encoding: &'static str,
    pub schema_name: String,
    /// `ros2msg` or `jsonschema`.
    pub schema_encoding: &'static str,
    /// The schema's text.
    pub schema: &'static str,
}

/// Sees every channel and message a [`crate::Recorder`] writes, after the file has them. It runs on the
/// recorder's thread, so it must never block: a tap that cannot keep up drops, and counts what it dropped.
pub trait Tap: Send {
    fn channel(&mut self, channel: &ChannelInfo);
    /// One message: its channel, its log time (ns on the IMU timeline) and its bytes.
    fn message(&mut self, channel: u16, log_time_ns: u64, data: &[u8]);
}
