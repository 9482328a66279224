// The farside console page: one websocket to the console service. It receives the state
// (JSON text, a few times a second) and the watched image (binary: 4-byte header length,
// JSON header, JPEG), and sends the operator's requests as JSON. Every answer is shown.
// Driving and jogging live in teleop.js.
"use strict";

const $ = (id) => document.getElementById(id);
const HIT_RADIUS_PX = 10; // image pixels around a taught point that grab it
const DRAG_MIN_PX = 3; // a press that moves less is a click
const console_ = { state: null, framesShown: 0, lastFrame: null, events: [], sent: [], ws: null };
window.farsideConsole = console_; // for people debugging (and the browser test) to read

let nextId = 1;
let drag = null; // {index, u, v} while a point is being dragged
let press = null; // {u, v} where the pointer went down

function send(request) {
  request.id = String(nextId++);
  if (request.type !== "frame_ack") {
    console_.sent.push(request);
    if (console_.sent.length > 100) console_.sent.shift();
  }
  if (console_.ws && console_.ws.readyState === WebSocket.OPEN) {
    console_.ws.send(JSON.stringify(request));
  } else {
    showEvent({ kind: request.type, ok: false, replies: [{ ok: false, reason: "not connected to the console service" }] });
  }
  return request.id;
}

function camera() { return $("camera").value; }
function layer() { return $("layer").value; }
function watch() { if (camera()) send({ type: "view", camera: camera(), layer: layer() }); }

// --- answers and errors ----------------------------------------------------------------

function showEvent(reply) {
  const li = document.createElement("li");
  const reasons = reply.replies.map((r) => r.reason).join(" | ");
  li.textContent = `${new Date().toLocaleTimeString()} ${reply.kind}: ${reply.ok ? "ok" : "refused"}: ${reasons}`;
  li.className = reply.ok ? "ok" : "err";
  li.dataset.kind = reply.kind;
  $("events").prepend(li);
  console_.events.push(reply);
  const banner = $("error");
  if (!reply.ok) {
    banner.textContent = `${reply.kind} refused: ${reasons}`;
    banner.hidden = false;
  } else if (reply.kind !== "view") {
    banner.hidden = true;
  }
}

// --- the image -------------------------------------------------------------------------

async function onFrame(buffer) {
  const view = new DataView(buffer);
  const headerLength = view.getUint32(0);
  const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buffer, 4, headerLength)));
  const bitmap = await createImageBitmap(new Blob([new Uint8Array(buffer, 4 + headerLength)], { type: "image/jpeg" }));
  const canvas = $("image");
  if (canvas.width !== bitmap.width || canvas.height !== bitmap.height) {
    canvas.width = $("overlay").width = bitmap.width;
    canvas.height = $("overlay").height = bitmap.height;
  }
  canvas.getContext("2d").drawImage(bitmap, 0, 0);
  bitmap.close();
  const shownMs = performance.timeOrigin + performance.now();
  send({ type: "frame_ack", frame_index: header.frame_index, capture_ns: header.capture_ns, shown_ms: shownMs });
  console_.framesShown += 1;
  console_.lastFrame = header;
  $("frame-info").textContent = `${header.camera} ${header.layer} frame ${header.frame_index}`;
  drawOverlay();
}

function imagePixel(event) {
  // The pixel grid's centres are integers: the left edge of pixel 0 is u = -0.5.
  const canvas = $("overlay");
  const rect = canvas.getBoundingClientRect();
  return {
    u: ((event.clientX - rect.left) * canvas.width) / rect.width - 0.5,
    v: ((event.clientY - rect.top) * canvas.height) / rect.height - 0.5,
  };
}

function pointPixels() {
  const path = console_.state && console_.state.path;
  if (!path) return [];
  return path.points.map((p) => p.pixels[camera()]).map((px, i) => (px ? { index: i, u: px[0], v: px[1] } : null))
    .filter((p) => p !== null);
}

function hit(u, v) {
  let best = null;
  for (const p of pointPixels()) {
    const d = Math.hypot(p.u - u, p.v - v);
    if (d <= HIT_RADIUS_PX && (best === null || d < best.d)) best = { index: p.index, d };
  }
  return best ? best.index : null;
}

function drawOverlay() {
  const canvas = $("overlay");
  const ctx = canvas.getContext("2d");
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  if (!$("show-points").checked) return;
  drawObjects(ctx);
  drawPrediction(ctx);
  const points = pointPixels();
  ctx.lineWidth = 2;
  ctx.font = "12px sans-serif";
  if (points.length > 1) {
    ctx.strokeStyle = "rgba(255, 220, 80, 0.7)";
    ctx.beginPath();
    points.forEach((p, i) => (i ? ctx.lineTo(p.u + 0.5, p.v + 0.5) : ctx.moveTo(p.u + 0.5, p.v + 0.5)));
    ctx.stroke();
  }
  for (const p of points) {
    ctx.strokeStyle = ctx.fillStyle = "rgb(80, 220, 255)";
    ctx.beginPath();
    ctx.arc(p.u + 0.5, p.v + 0.5, 7, 0, 2 * Math.PI);
    ctx.stroke();
    ctx.fillText(String(p.index), p.u + 10, p.v - 8);
  }
  if (drag) {
    ctx.strokeStyle = "rgb(255, 255, 255)";
    ctx.setLineDash([3, 3]);
    ctx.beginPath();
    ctx.arc(drag.u + 0.5, drag.v + 0.5, 7, 0, 2 * Math.PI);
    ctx.stroke();
    ctx.setLineDash([]);
  }
}

$("overlay").addEventListener("pointerdown", (event) => {
  if (event.button !== 0) return;
  const { u, v } = imagePixel(event);
  press = { u, v };
  const index = $("click-mode").value === "teach" ? hit(u, v) : null;
  drag = index === null ? null : { index, u, v };
  $("overlay").setPointerCapture(event.pointerId);
});

$("overlay").addEventListener("pointermove", (event) => {
  if (!drag) return;
  Object.assign(drag, imagePixel(event));
  drawOverlay();
});

$("overlay").addEventListener("pointerup", (event) => {
  if (event.button !== 0 || !press) return;
  const { u, v } = imagePixel(event);
  const moved = Math.hypot(u - press.u, v - press.v) >= DRAG_MIN_PX;
  if (drag && moved) {
    send({ type: "edit", op: "move", index: drag.index, camera: camera(), u, v });
  } else if (!drag && $("click-mode").value === "select") {
    selectObjectAt(u, v);
  } else if (!drag) {
    send({ type: "edit", op: "add", camera: camera(), u, v });
  }
  drag = press = null;
  drawOverlay();
});

$("overlay").addEventListener("contextmenu", (event) => {
  event.preventDefault();
  const { u, v } = imagePixel(event);
  const index = hit(u, v);
  if (index !== null) send({ type: "edit", op: "delete", index });
});

// --- the state -------------------------------------------------------------------------

function cell(row, text, cls) {
  const td = row.insertCell();
  td.textContent = text;
  if (cls) td.className = cls;
  return td;
}

// Tables are rebuilt only when what they show changed, so a button is never replaced under the pointer.
const shown = {};
function changed(key, value) {
  const text = JSON.stringify(value);
  if (shown[key] === text) return false;
  shown[key] = text;
  return true;
}

function fmt(x, digits = 1) { return x === null || x === undefined || Number.isNaN(x) ? "–" : Number(x).toFixed(digits); }

let shownRevision = -1; // the path revision on screen: simulate/execute name it, so what runs is what was shown
function showPath(path) {
  if (!changed("path", path && [path.revision, path.status, path.speed_scale, path.points.map((p) => [p.xyz_mm, p.residual_deg])])) return;
  const body = $("points").tBodies[0];
  body.replaceChildren();
  if (!path) { $("path-status").textContent = "no taught path: is the teaching service running?"; return; }
  $("path-status").textContent = path.status || "–";
  $("speed").textContent = fmt(path.speed_scale, 2);
  $("revision").textContent = path.revision;
  shownRevision = path.revision;
  for (const p of path.points) {
    const row = body.insertRow();
    row.dataset.index = p.index;
    cell(row, p.index);
    p.xyz_mm.forEach((c) => cell(row, fmt(c)));
    cell(row, fmt(p.residual_deg));
    const del = document.createElement("button");
    del.textContent = "delete";
    del.className = "delete";
    del.addEventListener("click", () => send({ type: "edit", op: "delete", index: p.index }));
    row.insertCell().append(del);
  }
}

function showRegistration(cameras) {
  const box = $("registration");
  box.replaceChildren();
  for (const [cam, info] of Object.entries(cameras)) {
    const div = document.createElement("div");
    div.dataset.camera = cam;
    const r = info.registration;
    if (!r) {
      div.textContent = `${cam}: not registered`;
      div.className = "stale";
    } else {
      div.textContent = `${cam}: ${r.ok ? "registered" : "refused"}: ${r.reason}; RMS ${fmt(r.rms_mm, 2)} mm; ` +
        `t = [${r.translation_m.join(", ")}] m`;
      div.className = r.ok ? "ok" : "err";
    }
    box.append(div);
  }
}

function showLink(state) {
  const body = $("link").tBodies[0];
  body.replaceChildren();
  const row = (name, value, cls) => { const r = body.insertRow(); cell(r, name); cell(r, value, cls); r.dataset.name = name; };
  for (const [cam, s] of Object.entries(state.link.cameras)) {
    row(`${cam} fps`, fmt(s.fps));
    row(`${cam} latency p50 / p99 ms`, `${fmt(s.latency_p50_ms)} / ${fmt(s.latency_p99_ms)}`);
    row(`${cam} frames lost`, fmt(s.frames_skipped, 0));
    row(`${cam} stream`, s.stale ? `STALE (${fmt(s.age_ms, 0)} ms)` : s.fps !== undefined ? "fresh" : "no figures",
      s.stale ? "bad" : "ok");
  }
  if (!state.link.monitor) row("monitor", "not reporting: no link figures", "bad");
  row("arm state Hz", fmt(state.link.arm_state_hz));
  const c = state.console || {};
  row("console fps", fmt(c.shown_fps));
  row("console latency p50 ms", fmt(c.shown_latency_p50_ms));
  row("console behind raw p50 ms", fmt(c.behind_raw_p50_ms));
}

function showServices(services) {
  const list = $("services");
  list.replaceChildren();
  for (const s of services) {
    const li = document.createElement("li");
    const rejected = Object.values(s.rejected).reduce((a, b) => a + b, 0);
    li.textContent = `${s.name}${s.alive ? "" : " (gone)"}${s.stale && s.alive ? " (no health)" : ""}` +
      (rejected ? ` · ${rejected} rejected` : "");
    li.title = Object.entries(s.rejected).map(([k, n]) => `${k}: ${n}`).join("\n");
    li.className = !s.alive ? "bad" : s.stale ? "stale" : "ok";
    const journal = (s.notes || {}).journal || "ok";  // a full disk, a read-only or corrupt journal: with its reason
    if (journal !== "ok" && !journal.startsWith("off")) { li.textContent += ` · journal: ${journal}`; li.className = "bad"; }
    if ((s.notes || {}).task) li.textContent += ` · ${s.notes.task}`;  // a restored task waiting for the operator's confirm
    li.dataset.name = s.name;
    li.dataset.alive = s.alive;
    list.append(li);
  }
}

function showArm(arm) {
  const program = arm.program ? ` · program ${arm.program.id}: ${arm.program.state} ${fmt(100 * arm.program.progress, 0)} %` +
    (arm.program.reason ? ` (${arm.program.reason})` : "") : "";
  $("arm-mode").textContent = arm.mode ? `arm: ${arm.mode}, |q̇| ${fmt(arm.speed_rad_s, 3)} rad/s${program}` : "arm: no state";
  $("arm-mode").dataset.mode = arm.mode || "";
}

function onState(state) {
  console_.state = state;
  showPath(state.path);
  showRegistration(state.cameras);
  showLink(state);
  showServices(state.services);
  showArm(state.arm);
  showTask(state.task);
  if (!drag) drawOverlay();
}

// --- buttons and the connection --------------------------------------------------------

document.querySelectorAll("[data-teach]").forEach((b) => b.addEventListener("click", () => send({ type: "teach", command: b.dataset.teach, revision: shownRevision })));
document.querySelectorAll("[data-button]").forEach((b) => b.addEventListener("click", () => send({ type: "button", name: b.dataset.button })));
$("stop").addEventListener("click", () => send({ type: "stop", reason: "operator stop from the console" }));
$("clear").addEventListener("click", () => send({ type: "edit", op: "clear" }));
$("register").addEventListener("click", () => send({ type: "register", cameras: [] }));
$("camera").addEventListener("change", watch);
$("layer").addEventListener("change", watch);
$("show-points").addEventListener("change", drawOverlay);

function connect() {
  // the session cookie goes with it; the console refuses the upgrade without one
  const ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`);
  ws.binaryType = "arraybuffer";
  console_.ws = ws;
  let opened = false;
  ws.onopen = () => { opened = true; $("connection").textContent = "connected"; $("connection").className = "ok"; };
  ws.onclose = () => {
    // Never opened: the console is down, or refused this page (a restart forgets every
    // session): log in again with the URL it printed.
    $("connection").textContent = opened ? "disconnected: retrying" : "not connected: retrying (if the console restarted, log in again)";
    $("connection").className = "bad";
    setTimeout(connect, opened ? 1000 : 3000);
  };
  ws.onmessage = (event) => {
    if (typeof event.data !== "string") { onFrame(event.data); return; }
    const msg = JSON.parse(event.data);
    if (msg.type === "hello") {
      const select = $("camera");
      const current = select.value;
      select.replaceChildren(...msg.cameras.map((c) => new Option(c, c)));
      if (msg.cameras.includes(current)) select.value = current;
      onTeleopHello(msg);
      watch();
    } else if (msg.type === "state") {
      onState(msg);
      showControl(msg);
    } else if (msg.type === "predict") {
      onPrediction(msg);
    } else if (msg.type === "heartbeat") {
      onHeartbeat(msg);
    } else if (msg.type === "reply" && ["drive", "jog", "control"].includes(msg.kind)) {
      onTeleopReply(msg);
    } else if (msg.type === "reply") {
      if (msg.kind !== "view" || !msg.ok) showEvent(msg);
    }
  };
}

// Once every script of the page has run: a message arriving while a later script still
// loads would otherwise find its handler (task.js, teleop.js) missing.
document.addEventListener("DOMContentLoaded", connect);
