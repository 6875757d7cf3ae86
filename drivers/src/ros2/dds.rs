//! The DDS side of the `ros2://` source, on RustDDS.

use super::stamps::{estimate_rate_hz, stamp_ns, Stamps, RATE_WARMUP};
use super::{msg, Ros2Uri, IMU_DDS_TYPE};
use crate::bridge::{BridgeStats, ImuSample};
use crate::error::{Error, Result};
use crate::imu::ImuSource;
use async_trait::async_trait;
use futures_util::{FutureExt, StreamExt};
use rustdds::no_key::DataReaderStream;
use rustdds::policy::{Durability, History, Reliability};
use rustdds::{CDRDeserializerAdapter, DomainParticipant, QosPolicyBuilder, TopicKind};
use std::time::Duration;

type Stream = DataReaderStream<msg::Imu, CDRDeserializerAdapter<msg::Imu>>;

struct Ros2Imu {
    stream: Stream,
    stamps: Stamps,
    /// The messages the open waited for, not yet handed out.
    first: Vec<msg::Imu>,
    // Last: the participant outlives its reader.
    _participant: DomainParticipant,
}

/// `sensor_msgs::msg::dds_::Imu_` → `sensor_msgs/msg/Imu`.
fn ros_type(dds: &str) -> String {
    dds.replace("::dds_::", "::").trim_end_matches('_').replace("::", "/")
}

pub(super) async fn open(u: Ros2Uri) -> Result<Box<dyn ImuSource>> {
    let err = |reason: String| Error::Ros2 {
        topic: u.topic.clone(),
        domain: u.domain,
        reason,
    };
    let participant = DomainParticipant::new(u.domain).map_err(|e| err(format!("cannot join the DDS domain: {e}")))?;
    let reliability = if u.reliable {
        Reliability::Reliable {
            max_blocking_time: rustdds::Duration::ZERO,
        }
    } else {
        Reliability::BestEffort
    };
    let qos = QosPolicyBuilder::new()
        .reliability(reliability)
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth: u.depth })
        .build();
    let topic = participant
        .create_topic(u.dds_topic(), IMU_DDS_TYPE.to_string(), &qos, TopicKind::NoKey)
        .map_err(|e| err(format!("cannot create the topic: {e}")))?;
    let subscriber = participant
        .create_subscriber(&qos)
        .map_err(|e| err(format!("cannot create a subscriber: {e}")))?;
    let reader = subscriber
        .create_datareader_no_key::<msg::Imu, CDRDeserializerAdapter<msg::Imu>>(&topic, None)
        .map_err(|e| err(format!("cannot create a reader: {e}")))?;
    let mut stream = reader.async_sample_stream();

    // The first messages: proof that a publisher of the right type is there, and the rate's estimate.
    let deadline = tokio::time::Instant::now() + u.wait;
    let mut first = Vec::new();
    let mut undecodable = 0u64;
    let want = if u.rate_hz.is_some() { 1 } else { RATE_WARMUP };
    while first.len() < want {
        tokio::select! {
            item = stream.next() => match item {
                Some(Ok(s)) => first.push(s.into_value()),
                Some(Err(_)) => undecodable += 1,
                None => return Err(Error::Disconnected),
            },
            _ = tokio::time::sleep_until(deadline) => break,
            _ = tokio::time::sleep(Duration::from_millis(200)) => {
                if let Some(t) = other_type(&participant, &u) {
                    return Err(err(format!("it carries {t}, not sensor_msgs/msg/Imu")));
                }
            }
        }
    }
    if first.is_empty() {
        if let Some(t) = other_type(&participant, &u) {
            return Err(err(format!("it carries {t}, not sensor_msgs/msg/Imu")));
        }
        let why = if undecodable > 0 {
            format!("{undecodable} messages came, none of them a sensor_msgs/msg/Imu")
        } else {
            "no publisher: is the driver running, on this domain (domain=, ROS_DOMAIN_ID), and with a QoS a \
             best-effort reader matches?"
                .to_string()
        };
        return Err(err(format!("no message within {:.1} s: {why}", u.wait.as_secs_f64())));
    }
    let rate_hz = match u.rate_hz {
        Some(r) => r,
        None => {
            let stamps: Vec<i64> = first.iter().map(stamp_ns).collect();
            let r = estimate_rate_hz(&stamps).ok_or_else(|| {
                err(format!(
                    "the rate cannot be told from the stamps of the first {} messages (they do not advance): \
                     give rate_hz=",
                    first.len()
                ))
            })?;
            tracing::info!(topic = %u.topic, "rate {r} Hz, from the stamps of the first {} messages", first.len());
            r
        }
    };
    let mut stamps = Stamps::new(rate_hz);
    stamps.stats.bad_frames = undecodable;
    Ok(Box::new(Ros2Imu {
        stream,
        stamps,
        first,
        _participant: participant,
    }))
}

/// The type another publisher gives this topic, if one is discovered with another type.
fn other_type(p: &DomainParticipant, u: &Ros2Uri) -> Option<String> {
    let topic = u.dds_topic();
    p.discovered_writers()
        .iter()
        .map(|w| &w.publication_topic_data)
        .find(|t| *t.topic_name() == topic && t.type_name != IMU_DDS_TYPE)
        .map(|t| ros_type(&t.type_name))
}

#[async_trait]
impl ImuSource for Ros2Imu {
    async fn read_samples(&mut self, out: &mut Vec<ImuSample>) -> Result<()> {
        let before = out.len();
        for m in std::mem::take(&mut self.first) {
            out.extend(self.stamps.accept(&m));
        }
        loop {
            // Wait for one message unless some are out already, then take what is there without waiting.
            let item = if out.len() > before {
                match self.stream.next().now_or_never() {
                    Some(item) => item,
                    None => return Ok(()),
                }
            } else {
                self.stream.next().await
            };
            match item {
                Some(Ok(s)) => out.extend(self.stamps.accept(s.value())),
                Some(Err(_)) => self.stamps.stats.bad_frames += 1,
                None => return Err(Error::Disconnected),
            }
        }
    }

    fn stats(&self) -> BridgeStats {
        self.stamps.stats
    }

    fn sample_rate_hz(&self) -> Option<f64> {
        Some(self.stamps.rate_hz)
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn dds_type_names_read_as_ros_ones() {
        assert_eq!(super::ros_type("sensor_msgs::msg::dds_::Imu_"), "sensor_msgs/msg/Imu");
        assert_eq!(super::ros_type("std_msgs::msg::dds_::Float64_"), "std_msgs/msg/Float64");
    }
}
