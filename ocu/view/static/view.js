// nanonav live view: plain JS and canvas, no library, nothing fetched from elsewhere.
// The server sends "hello" once, then "state" messages (ocu/view/model.py's schema).
"use strict";

const CHARTS = [
  { key: "risk", label: "risk", min: 0, max: 1 },
  { key: "safety", label: "S (safety)", min: 0, max: 1 },
  { key: "v_rep", label: "v_rep", min: -1, max: 1 },
  { key: "v_forward", label: "v_d (m/s)", min: 0, max: 0.5 },
  { key: "yaw_rate", label: "yaw rate (deg/s)", min: -60, max: 60 },
];
const SERIES_S = 15;
const panels = new Map();
let hello = null;
let socket = null;
let replay = { t: 0, playing: false, waiting: false, lastSent: 0 };

function el(root, sel) { return root.querySelector(sel); }
function fmt(v, digits = 1, unit = "") { return v === null || v === undefined ? "n/a" : v.toFixed(digits) + unit; }

function connect() {
  const params = new URLSearchParams(location.search);
  const token = params.get("token");
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  const url = proto + "//" + location.host + "/ws" + (token ? "?token=" + encodeURIComponent(token) : "");
  socket = new WebSocket(url);
  socket.onopen = () => setConn(true);
  socket.onclose = () => { setConn(false); document.body.dataset.connected = "false"; };
  socket.onmessage = (ev) => {
    const msg = JSON.parse(ev.data);
    if (msg.type === "hello") onHello(msg);
    else if (msg.type === "state") onState(msg);
    else if (msg.type === "command_result") showResult(msg);
  };
}

function setConn(ok) {
  const c = document.getElementById("conn");
  c.textContent = ok ? "connected" : (hello && hello.mode === "live" ? "disconnected: the flight is over or the OCU stopped (nanonav view RUN_DIR replays it)" : "disconnected");
  c.className = ok ? "good" : "bad";
}

function send(obj) { if (socket && socket.readyState === WebSocket.OPEN) socket.send(JSON.stringify(obj)); }

function command(drone, name) { send({ type: "command", drone: drone, command: name }); }

function showResult(msg) {
  const r = document.getElementById("command-result");
  r.textContent = msg.message;
  r.className = msg.ok ? "good" : "bad";
}

function onHello(msg) {
  hello = msg;
  document.body.dataset.mode = msg.mode;
  document.getElementById("mode").textContent = msg.mode === "live" ? "live flight" : "replay of " + msg.folder;
  const root = document.getElementById("drones");
  root.innerHTML = "";
  panels.clear();
  for (const d of msg.drones) {
    const node = document.getElementById("drone-template").content.firstElementChild.cloneNode(true);
    node.dataset.drone = d.id;
    el(node, ".label").textContent = d.label + " - " + d.planner + " planner";
    const charts = el(node, ".charts");
    const canvases = {};
    for (const c of CHARTS) {
      const cv = document.createElement("canvas");
      cv.width = 520; cv.height = 70; cv.className = "chart"; cv.dataset.key = c.key;
      charts.appendChild(cv);
      canvases[c.key] = cv;
    }
    if (msg.control) {
      const controls = el(node, ".controls");
      controls.hidden = false;
      for (const b of controls.querySelectorAll("button")) b.onclick = () => command(d.id, b.dataset.command);
    }
    root.appendChild(node);
    panels.set(d.id, { node, charts: canvases, image: new Image(), imageSeq: null });
  }
  const em = document.getElementById("emergency");
  em.hidden = !msg.control;
  em.onclick = () => command(null, "emergency");
  if (msg.mode === "replay") setupReplay(msg);
}

document.addEventListener("keydown", (ev) => {
  if (ev.key === "Escape" && hello && hello.control) { command(null, "emergency"); ev.preventDefault(); }
});

function setupReplay(msg) {
  document.getElementById("replay").hidden = false;
  const scrub = document.getElementById("scrubber");
  const span = msg.t_end - msg.t_start;
  const at = parseFloat(new URLSearchParams(location.search).get("t"));  // ?t=s from the start
  replay.t = msg.t_start + (isFinite(at) ? Math.min(Math.max(at, 0), span) : 0);
  scrub.value = Math.round(1000 * (replay.t - msg.t_start) / Math.max(span, 1e-9));
  seek(true);
  scrub.oninput = () => { replay.t = msg.t_start + span * scrub.value / 1000; seek(true); };
  const play = document.getElementById("play");
  play.onclick = () => { replay.playing = !replay.playing; play.textContent = replay.playing ? "pause" : "play"; };
  let last = performance.now();
  setInterval(() => {
    const now = performance.now();
    if (replay.playing) {
      replay.t = Math.min(msg.t_end, replay.t + (now - last) / 1000 * parseFloat(document.getElementById("speed").value));
      scrub.value = Math.round(1000 * (replay.t - msg.t_start) / Math.max(span, 1e-9));
      if (replay.t >= msg.t_end) { replay.playing = false; play.textContent = "play"; }
      seek(false);
    }
    last = now;
  }, 100);
}

function seek(force) {
  const now = performance.now();
  if (replay.waiting && !force && now - replay.lastSent < 1000) return;  // one seek in flight
  replay.waiting = true; replay.lastSent = now;
  send({ type: "seek", t: replay.t });
}

function onState(msg) {
  replay.waiting = false;
  if (hello && hello.mode === "replay") {
    document.getElementById("replay-time").textContent = (msg.t - hello.t_start).toFixed(1) + " / " + (hello.t_end - hello.t_start).toFixed(1) + " s";
  }
  document.getElementById("clock").textContent = hello && hello.mode === "live" ? "updated " + new Date().toLocaleTimeString() : "";
  for (const d of msg.drones) {
    const p = panels.get(d.id);
    if (!p) continue;
    const st = el(p.node, ".state");
    st.textContent = d.state || "-";
    st.dataset.state = d.state || "";
    el(p.node, ".waypoint").textContent = d.waypoint_index === null ? "" : "to waypoint " + (d.waypoint_index + 1) + " of " + d.top.waypoints.length;
    drawCamera(p, d);
    drawTop(el(p.node, "canvas.top"), d.top);
    drawCharts(p, d);
    drawLink(el(p.node, "table.link"), d.link);
    drawEvents(el(p.node, "ol.events"), d.events);
  }
  document.body.dataset.updates = String((parseInt(document.body.dataset.updates || "0", 10)) + 1);
}

function drawCamera(p, d) {
  const cv = el(p.node, "canvas.camera");
  const cap = el(p.node, ".camera-caption");
  const f = d.frame;
  if (!f) { cap.textContent = "no frame processed yet"; return; }
  const draw = (img) => {
    const ctx = cv.getContext("2d");
    const sx = cv.width / f.width, sy = cv.height / f.height;
    ctx.fillStyle = "#000"; ctx.fillRect(0, 0, cv.width, cv.height);
    if (img) ctx.drawImage(img, 0, 0, cv.width, cv.height);
    if (f.window) {  // the critical window: the 2 x margin band at the image's centre
      ctx.fillStyle = "rgba(255, 220, 0, 0.12)";
      ctx.fillRect(f.window.x0 * sx, 0, (f.window.x1 - f.window.x0) * sx, cv.height);
      ctx.strokeStyle = "rgba(255, 220, 0, 0.6)"; ctx.setLineDash([4, 4]);
      ctx.strokeRect(f.window.x0 * sx, 0, (f.window.x1 - f.window.x0) * sx, cv.height);
      ctx.setLineDash([]);
    }
    ctx.lineWidth = 1; ctx.strokeStyle = "rgba(120, 200, 255, 0.45)"; ctx.font = "12px sans-serif";
    for (const b of f.candidates) {  // every candidate above the threshold, faintly
      ctx.strokeRect(b.xm * sx, b.ym * sy, (b.xM - b.xm) * sx, (b.yM - b.ym) * sy);
    }
    if (f.inflated) {
      ctx.strokeStyle = "rgba(255, 140, 0, 0.9)"; ctx.setLineDash([6, 4]); ctx.lineWidth = 2;
      const b = f.inflated;
      ctx.strokeRect(b.xm * sx, b.ym * sy, (b.xM - b.xm) * sx, (b.yM - b.ym) * sy);
      ctx.setLineDash([]);
    }
    if (f.chosen) {
      const b = f.chosen;
      ctx.strokeStyle = "#0f0"; ctx.lineWidth = 3;
      ctx.strokeRect(b.xm * sx, b.ym * sy, (b.xM - b.xm) * sx, (b.yM - b.ym) * sy);
      const text = b.class + " " + b.score.toFixed(2);
      ctx.font = "bold 16px sans-serif";
      const w = ctx.measureText(text).width + 8;
      const y = Math.max(b.ym * sy - 20, 0);
      const x = Math.max(Math.min(b.xm * sx, cv.width - w), 0);  // the label stays in view
      ctx.fillStyle = "#0f0"; ctx.fillRect(x, y, w, 20);
      ctx.fillStyle = "#000"; ctx.fillText(text, x + 4, y + 15);
    }
    cv.dataset.frameSeq = String(f.seq);
    cv.dataset.boxes = String(f.candidates.length);
    cv.dataset.chosen = f.chosen ? f.chosen.class : "";
    cv.dataset.image = img ? "yes" : "no";
  };
  let text = "frame " + f.seq + ": " + (f.chosen ? f.chosen.class + " " + f.chosen.score.toFixed(2) + " sent" : "no obstacle sent") +
    ", " + f.candidates.length + " above " + f.threshold;
  if (f.margin_px === null) text += "; no pixel inflation or critical window (" + (d.planner === "guard" ? "the guard planner inflates in metres" : "margin not known") + ")";
  else text += "; margin " + f.margin_px + " px (orange: inflated box, yellow: critical window)";
  if (!f.jpeg) text += "; frame not recorded";
  cap.textContent = text;
  if (f.jpeg) {
    const img = new Image();
    img.onload = () => draw(img);
    img.src = "data:image/jpeg;base64," + f.jpeg;
  } else draw(null);
}

function drawTop(cv, top) {
  const ctx = cv.getContext("2d");
  const pts = [top.start, ...top.waypoints, ...top.path, ...(top.truth || [])];
  for (const o of top.obstacles || []) pts.push(...o);
  let x0 = Math.min(...pts.map(p => p[0])) - 0.5, x1 = Math.max(...pts.map(p => p[0])) + 0.5;
  let y0 = Math.min(...pts.map(p => p[1])) - 0.5, y1 = Math.max(...pts.map(p => p[1])) + 0.5;
  const span = Math.max(x1 - x0, y1 - y0);
  const cx = (x0 + x1) / 2, cy = (y0 + y1) / 2;
  const s = cv.width / span;
  // x forward is up the page, y (left) to the left: the drone's own view from above
  const X = (x, y) => cv.width / 2 - (y - cy) * s;
  const Y = (x, y) => cv.height / 2 - (x - cx) * s;
  ctx.fillStyle = "#0d0d12"; ctx.fillRect(0, 0, cv.width, cv.height);
  ctx.strokeStyle = "#222"; ctx.lineWidth = 1;
  for (let g = Math.floor(cx - span); g <= cx + span; g++) { ctx.beginPath(); ctx.moveTo(0, Y(g, 0)); ctx.lineTo(cv.width, Y(g, 0)); ctx.stroke(); }
  for (let g = Math.floor(cy - span); g <= cy + span; g++) { ctx.beginPath(); ctx.moveTo(X(0, g), 0); ctx.lineTo(X(0, g), cv.height); ctx.stroke(); }
  ctx.fillStyle = "rgba(160, 100, 60, 0.8)";
  for (const o of top.obstacles || []) {
    ctx.beginPath(); o.forEach((c, i) => i ? ctx.lineTo(X(c[0], c[1]), Y(c[0], c[1])) : ctx.moveTo(X(c[0], c[1]), Y(c[0], c[1]))); ctx.closePath(); ctx.fill();
  }
  const line = (path, color, dash) => {
    if (!path || path.length < 2) return;
    ctx.strokeStyle = color; ctx.lineWidth = 2; ctx.setLineDash(dash);
    ctx.beginPath(); path.forEach((c, i) => i ? ctx.lineTo(X(c[0], c[1]), Y(c[0], c[1])) : ctx.moveTo(X(c[0], c[1]), Y(c[0], c[1]))); ctx.stroke();
    ctx.setLineDash([]);
  };
  line([top.start, ...top.waypoints], "#555", [3, 5]);
  line(top.truth, "#4af", []);
  line(top.path, "#fa3", [6, 3]);
  ctx.fillStyle = "#eee"; ctx.font = "12px sans-serif";
  top.waypoints.forEach((w, i) => { ctx.beginPath(); ctx.arc(X(w[0], w[1]), Y(w[0], w[1]), 5, 0, 7); ctx.fill(); ctx.fillText("W" + (i + 1), X(w[0], w[1]) + 7, Y(w[0], w[1]) - 7); });
  if (top.pose) {
    const a = top.pose.yaw_deg * Math.PI / 180, px = X(top.pose.x, top.pose.y), py = Y(top.pose.x, top.pose.y);
    ctx.fillStyle = "#fa3"; ctx.beginPath();
    ctx.moveTo(px - Math.sin(a) * 12, py - Math.cos(a) * 12);
    ctx.lineTo(px - Math.sin(a + 2.5) * 7, py - Math.cos(a + 2.5) * 7);
    ctx.lineTo(px - Math.sin(a - 2.5) * 7, py - Math.cos(a - 2.5) * 7);
    ctx.closePath(); ctx.fill();
  }
  ctx.fillStyle = "#777"; ctx.fillText("1 m grid, x forward (up)", 6, cv.height - 6);
}

function drawCharts(p, d) {
  for (const c of CHARTS) {
    const cv = p.charts[c.key];
    const ctx = cv.getContext("2d");
    ctx.fillStyle = "#0d0d0d"; ctx.fillRect(0, 0, cv.width, cv.height);
    ctx.fillStyle = "#aaa"; ctx.font = "12px sans-serif";
    if (!d.plan_available) {
      ctx.fillText(c.label + ": no PLAN telemetry from this drone yet", 6, 16);
      continue;
    }
    const ts = d.series.t, vs = d.series[c.key];
    let lo = c.min, hi = c.max;
    for (const v of vs) if (v !== null) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
    const X = (t) => (t + SERIES_S) / SERIES_S * cv.width;
    const Y = (v) => cv.height - 4 - (v - lo) / ((hi - lo) || 1) * (cv.height - 8);
    ctx.strokeStyle = "#333"; ctx.beginPath(); ctx.moveTo(0, Y(0)); ctx.lineTo(cv.width, Y(0)); ctx.stroke();
    ctx.strokeStyle = "#6cf"; ctx.lineWidth = 1.5; ctx.beginPath();
    let started = false;
    for (let i = 0; i < ts.length; i++) {
      if (vs[i] === null) continue;
      if (started) ctx.lineTo(X(ts[i]), Y(vs[i])); else { ctx.moveTo(X(ts[i]), Y(vs[i])); started = true; }
    }
    ctx.stroke();
    const last = vs.length ? vs[vs.length - 1] : null;
    ctx.fillText(c.label + "  " + fmt(last, 2) + "   [" + lo.toFixed(2) + ", " + hi.toFixed(2) + "], last " + SERIES_S + " s", 6, 14);
  }
}

function drawLink(table, l) {
  const rows = [
    ["frames/s received", fmt(l.fps_received)],
    ["frames/s processed", fmt(l.fps_processed)],
    ["frames/s dropped (stale)", fmt(l.fps_dropped)],
    ["capture to send p50 / p99", fmt(l.capture_to_send_p50_ms, 1, " ms") + " / " + fmt(l.capture_to_send_p99_ms, 1, " ms")],
    ["arrival to send p50 / p99", fmt(l.arrival_to_send_p50_ms, 1, " ms") + " / " + fmt(l.arrival_to_send_p99_ms, 1, " ms")],
    ["POSEs missing (radio loss, or late drone ticks)", l.downlink_loss === null ? "n/a" : (100 * l.downlink_loss).toFixed(1) + " %"],
    ["uplink packets the drone rejected", l.uplink_rejected === null ? "n/a" : String(l.uplink_rejected)],
    ["radio send errors", l.radio_send_errors === null ? "n/a" : String(l.radio_send_errors)],
    ["deck reconnects", l.deck_reconnects === null ? "n/a (not logged)" : String(l.deck_reconnects)],
    ["since last POSE", fmt(l.since_pose_s, 2, " s")],
  ];
  if (table.rows.length !== rows.length) {  // built once; then only changed text is set
    table.innerHTML = "";
    for (const [k] of rows) { const tr = table.insertRow(); tr.insertCell().textContent = k; tr.insertCell(); }
  }
  rows.forEach(([, v], i) => { const cell = table.rows[i].cells[1]; if (cell.textContent !== v) cell.textContent = v; });
}

function drawEvents(ol, events) {
  const key = events.length ? events.length + ":" + events[events.length - 1].message + ":" + Math.round(events[events.length - 1].t) : "";
  if (ol.dataset.key === key) return;  // redrawn when an event comes, or each second
  ol.dataset.key = key;
  ol.innerHTML = "";
  for (const e of events.slice().reverse()) {
    const li = document.createElement("li");
    li.textContent = e.t.toFixed(1) + " s  " + e.kind + ": " + e.message;
    if (e.kind === "error") li.className = "bad";
    ol.appendChild(li);
  }
}

connect();
