// A viewer of ratectl's live view through Foxglove's own client library (@foxglove/ws-protocol) and CDR
// decoder (@foxglove/cdr): what the Foxglove app does when it connects. tests/tests/foxglove.rs runs it.
//
//   node live-client.mjs ws://127.0.0.1:PORT OUT.jsonl TOPIC...
//
// Writes one JSON line per event to OUT.jsonl: its own local port first, then the server info, the channels
// advertised, each status, and every message on TOPIC... decoded (sensor_msgs/msg/Imu field by field, JSON
// channels parsed). It also tries what a read-only server must refuse (publishing a channel, setting a
// parameter, sending a message) and records the answers. It exits when the server closes the connection.
import wsProtocol from "@foxglove/ws-protocol";
import { CdrReader } from "@foxglove/cdr";
const { FoxgloveClient } = wsProtocol;
import WebSocket from "ws";
import fs from "node:fs";

const [url, outPath, ...topics] = process.argv.slice(2);
const out = fs.createWriteStream(outPath);
const line = (obj) =>
  out.write(JSON.stringify(obj, (_, v) => (typeof v === "bigint" ? v.toString() : v)) + "\n");

const ws = new WebSocket(url, [FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
const client = new FoxgloveClient({ ws });
const subscribed = new Map(); // subscription id -> channel
let tried = false;

function decodeImu(view) {
  const r = new CdrReader(view);
  const stamp = { sec: r.int32(), nanosec: r.uint32() };
  const frame_id = r.string();
  const vec = (n) => Array.from(r.float64Array(n));
  return {
    stamp,
    frame_id,
    orientation: vec(4),
    orientation_covariance: vec(9),
    angular_velocity: vec(3),
    angular_velocity_covariance: vec(9),
    linear_acceleration: vec(3),
    linear_acceleration_covariance: vec(9),
  };
}

ws.on("open", () => line({ kind: "local_port", port: ws._socket.localPort }));
client.on("serverInfo", (info) => line({ kind: "serverInfo", info }));
client.on("status", (s) => line({ kind: "status", level: s.level, message: s.message }));
client.on("advertise", (channels) => {
  line({ kind: "advertise", channels: channels.map((c) => ({ id: c.id, topic: c.topic, encoding: c.encoding, schemaName: c.schemaName })) });
  for (const c of channels) {
    if (topics.includes(c.topic)) {
      subscribed.set(client.subscribe(c.id), c);
    }
  }
  if (!tried) {
    tried = true;
    // What a viewer must not be able to do to a run: publish to it, or set its parameters.
    client.advertise({ topic: "/table/command", encoding: "json", schemaName: "x" });
    client.setParameters([{ name: "rate_dps", value: 100 }], "p1");
    client.sendMessage(1, new Uint8Array([1, 2, 3]));
  }
});
client.on("message", ({ subscriptionId, timestamp, data }) => {
  const c = subscribed.get(subscriptionId);
  if (!c) return;
  let decoded;
  if (c.encoding === "cdr") {
    decoded = decodeImu(data);
  } else {
    decoded = JSON.parse(new TextDecoder().decode(data));
  }
  line({ kind: "message", topic: c.topic, time_ns: timestamp, decoded });
});
client.on("error", (e) => line({ kind: "error", message: String(e && e.message ? e.message : e) }));
client.on("close", () => {
  line({ kind: "closed" });
  out.end(() => process.exit(0));
});
