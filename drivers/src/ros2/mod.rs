//! IMUs whose driver publishes `sensor_msgs/msg/Imu` under ROS 2, read off DDS with no ROS install:
//! `ros2:///TOPIC[?domain=D][&rate_hz=R][&reliability=best_effort|reliable][&depth=N][&wait_s=S]`.
//!
//! - **Time.** The messages' `header.stamp` is the IMU time: the first message is sample 0, and each later one
//!   is sample `round((stamp − first stamp) × rate)`. A stamp that does not advance (reordered, repeated) is
//!   counted in `bad_frames` and dropped; one that skips is a gap, as a counter's is on the other links. So
//!   the stamps must be the sensor's own time (a hardware or counter-derived stamp), not the moment a driver
//!   happened to receive the sample: a stamp jittering by half a period is read as gaps.
//! - **Rate.** `rate_hz`, or, without it, told from the stamps of the first 32 messages (their span over the
//!   number of periods their median interval says it holds), rounded to 1 Hz.
//! - **Frame and units.** REP 103 and REP 145: the message's axes are the IMU's own, in rad/s and m/s²;
//!   converted here to ratectl's deg/s and g (1 g = 9.80665 m/s²). The message carries no temperature: the
//!   samples' temperature is 0.
//! - **Bad messages.** A message with a NaN or infinite rate or acceleration, or one that cannot be decoded,
//!   is counted in `bad_frames` and dropped.
//! - **QoS.** A best-effort reader by default (it matches reliable and best-effort publishers alike, as the
//!   sensor-data profile of ROS 2 drivers is), keeping the last `depth` (1000) messages; `reliability=reliable`
//!   takes reliable publishers only. `domain` defaults to `ROS_DOMAIN_ID`, else 0.
//!
//! The DDS side is behind the `ros2` cargo feature; the messages ([`msg`]) are always built, for the
//! recording.

pub mod msg;

#[cfg(feature = "ros2")]
mod dds;
#[cfg(feature = "ros2")]
mod stamps;

use crate::error::{Error, Result};
use crate::imu::ImuSource;
use std::time::Duration;

/// The DDS type name of `sensor_msgs/msg/Imu` (ROS 2's mapping: `pkg::msg::dds_::Name_`).
pub const IMU_DDS_TYPE: &str = "sensor_msgs::msg::dds_::Imu_";

/// What a `ros2://` URI asks for.
#[derive(Debug, Clone, PartialEq)]
pub struct Ros2Uri {
    /// The ROS 2 topic name, `/imu`.
    pub topic: String,
    pub domain: u16,
    pub rate_hz: Option<f64>,
    pub reliable: bool,
    pub depth: i32,
    /// How long the open waits for the first messages.
    pub wait: Duration,
}

impl Ros2Uri {
    pub fn parse(uri: &str) -> Result<Ros2Uri> {
        let bad = |reason: String| Error::Uri {
            uri: uri.to_string(),
            reason,
        };
        let rest = uri
            .strip_prefix("ros2://")
            .ok_or_else(|| bad("expected ros2:///TOPIC".into()))?;
        let (path, query) = rest.split_once('?').unwrap_or((rest, ""));
        if !path.starts_with('/') {
            return Err(bad(format!(
                "`{path}`: a ros2 URI has no host (ros2:///TOPIC; the domain is `domain=`)"
            )));
        }
        let topic = path.trim_end_matches('/').to_string();
        let valid = |seg: &str| {
            !seg.is_empty()
                && !seg.starts_with(|c: char| c.is_ascii_digit())
                && seg.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
        };
        if topic.len() < 2 || !topic[1..].split('/').all(valid) {
            return Err(bad(format!(
                "`{topic}` is not a ROS 2 topic name (/NAME[/NAME…], letters, digits and _)"
            )));
        }
        let env_domain = std::env::var("ROS_DOMAIN_ID").ok().and_then(|d| d.parse().ok());
        let mut u = Ros2Uri {
            topic,
            domain: env_domain.unwrap_or(0),
            rate_hz: None,
            reliable: false,
            depth: 1000,
            wait: Duration::from_secs(5),
        };
        for kv in query.split('&').filter(|s| !s.is_empty()) {
            let (k, v) = kv.split_once('=').unwrap_or((kv, ""));
            let num = |what: &str| -> Result<f64> {
                v.parse::<f64>()
                    .ok()
                    .filter(|x| x.is_finite() && *x > 0.0)
                    .ok_or_else(|| bad(format!("{k} `{v}`: expected a positive {what}")))
            };
            match k {
                "domain" => {
                    u.domain = v
                        .parse()
                        .ok()
                        .filter(|d| *d <= 232)
                        .ok_or_else(|| bad(format!("domain `{v}`: expected a DDS domain id, 0 to 232")))?
                }
                "rate_hz" => u.rate_hz = Some(num("rate in Hz")?),
                "reliability" => {
                    u.reliable = match v {
                        "best_effort" => false,
                        "reliable" => true,
                        _ => return Err(bad(format!("reliability `{v}`: expected best_effort or reliable"))),
                    }
                }
                "depth" => {
                    u.depth = v
                        .parse()
                        .ok()
                        .filter(|d| (1..=1_000_000).contains(d))
                        .ok_or_else(|| bad(format!("depth `{v}`: expected 1 to 1000000 messages")))?
                }
                "wait_s" => u.wait = Duration::from_secs_f64(num("time in s")?),
                _ => {
                    return Err(bad(format!(
                        "unknown parameter `{k}` (domain, rate_hz, reliability, depth, wait_s)"
                    )))
                }
            }
        }
        Ok(u)
    }

    /// The DDS topic: ROS 2 prefixes a topic's name with `rt`.
    pub fn dds_topic(&self) -> String {
        format!("rt{}", self.topic)
    }
}

/// Opens `ros2:///TOPIC…`: waits for the first messages (up to `wait_s`), and fails with why when none come.
pub async fn open(uri: &str) -> Result<Box<dyn ImuSource>> {
    let u = Ros2Uri::parse(uri)?;
    #[cfg(feature = "ros2")]
    return dds::open(u).await;
    #[cfg(not(feature = "ros2"))]
    {
        let _ = u;
        Err(crate::error::not_built(uri, "ros2"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uris_parse_and_bad_ones_are_named() {
        let u =
            Ros2Uri::parse("ros2:///imu/data_raw?domain=7&rate_hz=400&reliability=reliable&depth=50&wait_s=2").unwrap();
        assert_eq!(u.topic, "/imu/data_raw");
        assert_eq!(u.dds_topic(), "rt/imu/data_raw");
        assert_eq!((u.domain, u.rate_hz, u.reliable, u.depth), (7, Some(400.0), true, 50));
        assert_eq!(u.wait, Duration::from_secs(2));
        for (bad, says) in [
            ("ros2://host/imu", "has no host"),
            ("ros2:///", "not a ROS 2 topic name"),
            ("ros2:///imu-x", "not a ROS 2 topic name"),
            ("ros2:///imu?domain=300", "domain `300`"),
            ("ros2:///imu?rate_hz=-1", "rate_hz `-1`"),
            ("ros2:///imu?reliability=maybe", "reliability `maybe`"),
            ("ros2:///imu?qos=x", "unknown parameter `qos`"),
        ] {
            let e = Ros2Uri::parse(bad).unwrap_err().to_string();
            assert!(e.contains(says) && e.contains(bad), "{bad}: {e}");
        }
    }
}
