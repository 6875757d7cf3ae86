//! The Foxglove WebSocket protocol, v1 (subprotocol `foxglove.websocket.v1`), as far as a read-only server
//! speaks it: what the server sends, and the client requests it reads. Bytes and JSON in and out, no I/O, so
//! the tests feed it what they like.
//!
//! The reference is the protocol's specification (`docs/spec.md` of github.com/foxglove/ws-protocol). The
//! server declares no capabilities: no client publishing, parameters, services, assets or time. Whatever a
//! client asks beyond subscribing is answered with an error status and otherwise ignored.

use ratectl_recordings::ChannelInfo;
use serde::Deserialize;
use serde_json::json;

/// The subprotocol a client must offer in its handshake.
pub const SUBPROTOCOL: &str = "foxglove.websocket.v1";

/// Opcode of a binary Message Data frame (server to client).
const MESSAGE_DATA: u8 = 0x01;

/// Status levels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Level {
    Info = 0,
    Warning = 1,
    Error = 2,
}

/// `serverInfo`: the first message of every connection. `capabilities` is empty: the server is read-only.
pub fn server_info(name: &str, session_id: &str) -> String {
    json!({
        "op": "serverInfo",
        "name": name,
        "capabilities": [],
        "supportedEncodings": [],
        "metadata": {},
        "sessionId": session_id,
    })
    .to_string()
}

/// `advertise`: channels that clients may subscribe to; the id is the recording's channel id.
pub fn advertise(channels: &[ChannelInfo]) -> String {
    let channels: Vec<_> = channels
        .iter()
        .map(|c| {
            json!({
                "id": c.id,
                "topic": c.topic,
                "encoding": c.encoding,
                "schemaName": c.schema_name,
                "schema": c.schema,
                "schemaEncoding": c.schema_encoding,
            })
        })
        .collect();
    json!({ "op": "advertise", "channels": channels }).to_string()
}

/// `status`: something the viewer should be told (a refused request, messages it lost).
pub fn status(level: Level, message: &str) -> String {
    json!({ "op": "status", "level": level as u8, "message": message }).to_string()
}

/// A binary Message Data frame: opcode, subscription id (u32 LE), timestamp in ns (u64 LE), payload.
pub fn message_data(subscription: u32, time_ns: u64, payload: &[u8]) -> Vec<u8> {
    let mut frame = Vec::with_capacity(13 + payload.len());
    frame.push(MESSAGE_DATA);
    frame.extend_from_slice(&subscription.to_le_bytes());
    frame.extend_from_slice(&time_ns.to_le_bytes());
    frame.extend_from_slice(payload);
    frame
}

/// A client's subscription: its own id for it, and the channel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "camelCase")]
pub struct Subscription {
    pub id: u32,
    pub channel_id: u16,
}

/// What a client's text message asks.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Request {
    Subscribe(Vec<Subscription>),
    Unsubscribe(Vec<u32>),
    /// A known operation the server does not offer (publishing, parameters, services, …): named, for the
    /// status that refuses it.
    Refused(String),
}

/// Parses a client's text message; the error says what is wrong with it, for a status message.
pub fn parse_request(text: &str) -> Result<Request, String> {
    #[derive(Deserialize)]
    #[serde(tag = "op", rename_all = "camelCase")]
    enum Op {
        Subscribe {
            subscriptions: Vec<Subscription>,
        },
        #[serde(rename_all = "camelCase")]
        Unsubscribe {
            subscription_ids: Vec<u32>,
        },
    }
    let v: serde_json::Value = serde_json::from_str(text).map_err(|e| format!("not JSON: {e}"))?;
    let op = v
        .get("op")
        .and_then(|o| o.as_str())
        .ok_or("no \"op\" field")?
        .to_string();
    match op.as_str() {
        "subscribe" | "unsubscribe" => match serde_json::from_value::<Op>(v) {
            Ok(Op::Subscribe { subscriptions }) => Ok(Request::Subscribe(subscriptions)),
            Ok(Op::Unsubscribe { subscription_ids }) => Ok(Request::Unsubscribe(subscription_ids)),
            Err(e) => Err(format!("{op}: {e}")),
        },
        _ => Ok(Request::Refused(op)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn channel() -> ChannelInfo {
        ChannelInfo {
            id: 3,
            topic: "/table/state".into(),
            encoding: "json",
            schema_name: "ratectl.TableState".into(),
            schema_encoding: "jsonschema",
            schema: "{}",
        }
    }

    #[test]
    fn message_data_is_laid_out_as_the_spec_table() {
        let f = message_data(0x0403_0201, 0x0c0b_0a09_0807_0605, b"xy");
        assert_eq!(f, [1, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, b'x', b'y']);
    }

    #[test]
    fn server_info_offers_no_capabilities() {
        let v: serde_json::Value = serde_json::from_str(&server_info("ratectl", "s1")).unwrap();
        assert_eq!(v["op"], "serverInfo");
        assert_eq!(v["capabilities"], json!([]));
        assert_eq!(v["sessionId"], "s1");
    }

    #[test]
    fn advertise_names_every_field_the_client_reads() {
        let v: serde_json::Value = serde_json::from_str(&advertise(&[channel()])).unwrap();
        assert_eq!(
            v["channels"][0],
            json!({"id": 3, "topic": "/table/state", "encoding": "json", "schemaName": "ratectl.TableState",
                   "schema": "{}", "schemaEncoding": "jsonschema"})
        );
    }

    #[test]
    fn requests_parse_and_the_rest_is_refused_by_name() {
        assert_eq!(
            parse_request(r#"{"op":"subscribe","subscriptions":[{"id":7,"channelId":1}]}"#),
            Ok(Request::Subscribe(vec![Subscription { id: 7, channel_id: 1 }]))
        );
        assert_eq!(
            parse_request(r#"{"op":"unsubscribe","subscriptionIds":[7,8]}"#),
            Ok(Request::Unsubscribe(vec![7, 8]))
        );
        for op in ["advertise", "setParameters", "subscribeConnectionGraph"] {
            assert_eq!(
                parse_request(&format!(r#"{{"op":"{op}","channels":[]}}"#)),
                Ok(Request::Refused(op.into()))
            );
        }
        assert!(parse_request("[").unwrap_err().starts_with("not JSON"));
        assert_eq!(parse_request("{}").unwrap_err(), "no \"op\" field");
        let e = parse_request(r#"{"op":"subscribe","subscriptions":[{"id":-1,"channelId":1}]}"#).unwrap_err();
        assert!(e.starts_with("subscribe: "), "{e}");
    }
}
