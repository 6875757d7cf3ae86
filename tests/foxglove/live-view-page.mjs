// Renders what a viewer of ratectl's live view receives, as an HTML page of plots, for the README's picture
// (scripts/live-view-screenshot.sh). It connects with Foxglove's own client library, as live-client.mjs does,
// and lays the panels out as docs/foxglove/ratectl-live.json does in Foxglove.
//
//   node live-view-page.mjs ws://127.0.0.1:PORT OUT.html
import wsProtocol from "@foxglove/ws-protocol";
import { CdrReader } from "@foxglove/cdr";
import WebSocket from "ws";
import fs from "node:fs";

const { FoxgloveClient } = wsProtocol;
const [url, outPath] = process.argv.slice(2);
const client = new FoxgloveClient({ ws: new WebSocket(url, [FoxgloveClient.SUPPORTED_SUBPROTOCOL]) });
const topics = ["/imu", "/table/state", "/procedure/events", "/procedure/steps"];
const subs = new Map();
const data = { imu: [], table: [], events: [], steps: new Map(), received: 0 };

client.on("advertise", (channels) => {
  for (const c of channels) if (topics.includes(c.topic)) subs.set(client.subscribe(c.id), c.topic);
});
client.on("message", ({ subscriptionId, timestamp, data: view }) => {
  const topic = subs.get(subscriptionId);
  const t = Number(timestamp) / 1e9;
  data.received++;
  if (topic === "/imu") {
    if (data.received % 25 !== 0) return; // a point every few ms of IMU time is plenty for a picture
    const r = new CdrReader(view);
    r.int32(); r.uint32(); r.string(); r.float64Array(4); r.float64Array(9);
    const w = Array.from(r.float64Array(3)); r.float64Array(9);
    const a = Array.from(r.float64Array(3));
    data.imu.push([t, w, a]);
    return;
  }
  const doc = JSON.parse(new TextDecoder().decode(view));
  if (topic === "/table/state") data.table.push([t, doc.axes.map((x) => x.rate_dps), doc.axes.map((x) => x.position_deg)]);
  if (topic === "/procedure/events") data.events.push([t, doc.event, doc.step]);
  if (topic === "/procedure/steps") data.steps.set(doc.step, doc);
});
client.on("close", () => {
  fs.writeFileSync(outPath, page());
  process.exit(0);
});

const COLORS = ["#e5534b", "#57ab5a", "#539bf5"];

function svgPlot(title, series, { w = 640, h = 185, xLabel = "IMU time (s)", points = false } = {}) {
  const all = series.flatMap((s) => s.pts);
  if (all.length === 0) return `<div class="panel"><h3>${title}</h3><p>no data</p></div>`;
  const xs = all.map((p) => p[0]), ys = all.map((p) => p[1]);
  const [x0, x1] = [Math.min(...xs), Math.max(...xs)];
  let [y0, y1] = [Math.min(...ys), Math.max(...ys)];
  if (y0 === y1) { y0 -= 1; y1 += 1; }
  const pad = { l: 58, r: 10, t: 8, b: 30 };
  const X = (x) => pad.l + ((x - x0) / (x1 - x0 || 1)) * (w - pad.l - pad.r);
  const Y = (y) => h - pad.b - ((y - y0) / (y1 - y0)) * (h - pad.t - pad.b);
  const ticks = (a, b, n) => Array.from({ length: n + 1 }, (_, i) => a + ((b - a) * i) / n);
  let s = `<svg width="${w}" height="${h}" viewBox="0 0 ${w} ${h}">`;
  for (const y of ticks(y0, y1, 4)) {
    s += `<line x1="${pad.l}" x2="${w - pad.r}" y1="${Y(y)}" y2="${Y(y)}" class="grid"/>`;
    s += `<text x="${pad.l - 6}" y="${Y(y) + 4}" text-anchor="end">${+y.toPrecision(3)}</text>`;
  }
  for (const x of ticks(x0, x1, 6)) s += `<text x="${X(x)}" y="${h - 10}" text-anchor="middle">${+x.toPrecision(4)}</text>`;
  series.forEach((se, i) => {
    const c = se.color || COLORS[i % 3];
    if (points) for (const [x, y] of se.pts) s += `<circle cx="${X(x)}" cy="${Y(y)}" r="2.2" fill="${c}"/>`;
    else s += `<polyline fill="none" stroke="${c}" stroke-width="1.3" points="${se.pts.map(([x, y]) => `${X(x).toFixed(1)},${Y(y).toFixed(1)}`).join(" ")}"/>`;
  });
  s += `</svg>`;
  const legend = series.map((se, i) => `<span style="color:${se.color || COLORS[i % 3]}">■ ${se.label}</span>`).join(" ");
  return `<div class="panel"><h3>${title} <small>${legend}</small></h3>${s}<div class="xl">${xLabel}</div></div>`;
}

function page() {
  const axes = ["x", "y", "z"], gimbals = ["inner", "middle", "outer"];
  const col = (rows, k, j) => rows.map((r) => [r[0], r[k][j]]);
  const steps = [...data.steps.values()].filter((s) => s.residual_gyro_dps);
  const resid = (key, j, scale = 1) => steps.map((s) => [s.step, s[key][j] * scale]);
  const timeline = data.events.filter((e) => e[1] === "step_start").map((e) => [e[0], e[2]]);
  const left = [
    svgPlot("/imu angular_velocity (rad/s)", axes.map((a, j) => ({ label: a, pts: col(data.imu, 1, j) }))),
    svgPlot("/imu linear_acceleration (m/s²)", axes.map((a, j) => ({ label: a, pts: col(data.imu, 2, j) }))),
    svgPlot("/table/state rate_dps (deg/s)", gimbals.map((g, j) => ({ label: g, pts: col(data.table, 1, j) }))),
    svgPlot("/procedure/events: the step under way", [{ label: "step", pts: timeline.flatMap(([t, s], i) => [[t, s], [timeline[i + 1]?.[0] ?? t, s]]), color: "#c69026" }]),
  ];
  const right = [
    svgPlot("/procedure/steps residual_gyro_dps (deg/s)", axes.map((a, j) => ({ label: a, pts: resid("residual_gyro_dps", j) })), { xLabel: "step", points: true }),
    svgPlot("/procedure/steps residual_accel_mg (mg)", axes.map((a, j) => ({ label: a, pts: resid("residual_accel_mg", j) })), { xLabel: "step", points: true }),
    svgPlot("/table/state position_deg (deg)", gimbals.map((g, j) => ({ label: g, pts: col(data.table, 2, j) }))),
  ];
  return `<!doctype html><meta charset="utf-8"><title>ratectl live view</title>
<style>
body{margin:0;background:#1c2128;color:#cdd9e5;font:13px system-ui,sans-serif}
header{padding:8px 14px;background:#2d333b;border-bottom:1px solid #444c56}
main{display:flex;gap:8px;padding:8px}.c{display:flex;flex-direction:column;gap:8px}
.panel{background:#22272e;border:1px solid #444c56;border-radius:4px;padding:4px 6px}
h3{margin:2px 0 4px;font-size:13px;font-weight:600}small{font-weight:400;margin-left:8px}
text{fill:#adbac7;font-size:11px}.grid{stroke:#373e47}.xl{text-align:center;font-size:11px;color:#768390}
</style>
<header><b>ratectl live view</b> · ws://… · the thesis procedure on the simulator, as received through
Foxglove's client library (${data.received} messages) · the panels of docs/foxglove/ratectl-live.json</header>
<main><div class="c">${left.join("")}</div><div class="c">${right.join("")}</div></main>`;
}
