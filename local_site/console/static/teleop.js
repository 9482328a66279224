// Direct teleoperation on the console page: hold keys to drive the base, hold buttons to jog
// the arm, one page in control at a time. The page sends its input state: at once on every
// change, then every STREAM_MS while something is held, and all zero on release. Losing
// focus, being hidden or closing releases everything (the console then stops the base at
// once; the base's own 250 ms cmd_vel timeout stays the last line).
"use strict";

const STREAM_MS = 50; // 20 Hz while a key or button is held
const HEARTBEAT_MS = 250; // keeps the control lease while this page is visible
const DRIVE_KEYS = { // key code -> [vx, vy, wz] direction (base frame: x forward, y left, z up)
  KeyW: [1, 0, 0], ArrowUp: [1, 0, 0], KeyS: [-1, 0, 0], ArrowDown: [-1, 0, 0],
  KeyA: [0, 1, 0], ArrowLeft: [0, 1, 0], KeyD: [0, -1, 0], ArrowRight: [0, -1, 0],
  KeyQ: [0, 0, 1], KeyE: [0, 0, -1],
};
const JOG_AXES = { joint: 5, base: 5, tool: 5 }; // the tool: x, y, z, tilt (in the arm plane), roll
const JOYSTICK_DEADZONE = 0.1; // of the joystick's radius
const teleop = { held: new Set(), jog: null, limits: null, wsRttMs: null, driving: false };
console_.teleop = teleop;

function sendTeleop(request) { // streamed: never queued or reported when not connected, not kept in `sent`
  if (console_.ws && console_.ws.readyState === WebSocket.OPEN) {
    request.id = String(nextId++);
    console_.ws.send(JSON.stringify(request));
  }
}

function speedScale() { return Number($("speed-scale").value) / 100; }

function driveCommand() {
  const sum = [0, 0, 0];
  for (const code of teleop.held) DRIVE_KEYS[code].forEach((d, i) => { sum[i] += d; });
  const lim = teleop.limits || { max_linear_m_s: 0, max_angular_rad_s: 0 };
  const norm = Math.max(1, Math.hypot(sum[0], sum[1])); // diagonal: the same speed, not 1.4 times it
  const linear = speedScale() * lim.max_linear_m_s;
  return { type: "drive", vx: (sum[0] / norm) * linear, vy: (sum[1] / norm) * linear,
    wz: Math.sign(sum[2]) * speedScale() * lim.max_angular_rad_s };
}

function sendDrive() {
  const cmd = driveCommand();
  if (cmd.vx || cmd.vy || cmd.wz || teleop.driving) sendTeleop(cmd);
  teleop.driving = Boolean(cmd.vx || cmd.vy || cmd.wz);
}

function jogCommand(jog) {
  const velocity = new Array(JOG_AXES[jog.frame]).fill(0);
  velocity[jog.axis] = jog.direction * speedScale();
  return { type: "jog", frame: jog.frame, velocity };
}

function endJog() {
  if (!teleop.jog) return;
  sendTeleop({ type: "jog", frame: teleop.jog.frame, velocity: new Array(JOG_AXES[teleop.jog.frame]).fill(0) });
  teleop.jog = null;
}

function releaseAll() { // what a lost focus, a hidden page, a STOP or a refused "halted" does
  teleop.held.clear();
  sendDrive();
  endJog();
  stickEnd();
}

function typing(event) { return ["INPUT", "SELECT", "TEXTAREA"].includes(event.target.tagName) && event.target.type !== "range"; }

window.addEventListener("keydown", (event) => {
  if (!(event.code in DRIVE_KEYS) || typing(event)) return;
  event.preventDefault(); // arrows would scroll the page (or move the speed slider)
  if (event.repeat || teleop.held.has(event.code)) return;
  teleop.held.add(event.code);
  sendDrive();
});
window.addEventListener("keyup", (event) => {
  if (!teleop.held.delete(event.code)) return;
  event.preventDefault();
  sendDrive();
});
window.addEventListener("blur", releaseAll);
window.addEventListener("pagehide", releaseAll);
document.addEventListener("visibilitychange", () => { if (document.visibilityState !== "visible") releaseAll(); });

document.querySelectorAll("[data-jog]").forEach((b) => {
  const [kind, axis, direction] = b.dataset.jog.split(":");
  b.addEventListener("pointerdown", (event) => {
    if (event.button !== 0) return;
    b.setPointerCapture(event.pointerId);
    const frame = kind === "cart" ? $("tool-frame").value : kind; // the tool's axes: in the base or the tool frame
    teleop.jog = { frame, axis: Number(axis), direction: Number(direction) };
    sendTeleop(jogCommand(teleop.jog));
  });
  for (const end of ["pointerup", "pointercancel", "lostpointercapture"]) b.addEventListener(end, endJog);
});
document.querySelectorAll("[data-gripper]").forEach((b) => b.addEventListener("click", () => send({ type: "gripper", command: b.dataset.gripper })));
// The on-screen joystick (touch, or a mouse): drag from the centre to drive, up = forward,
// left = left, the distance from the centre the share of the speed; letting go stops.
const stick = { pointer: null, x: 0, y: 0 };
teleop.stick = stick;

function stickDrive() {
  const lim = teleop.limits || { max_linear_m_s: 0, max_angular_rad_s: 0 };
  const linear = speedScale() * lim.max_linear_m_s;
  return { type: "drive", vx: stick.x * linear, vy: stick.y * linear, wz: 0 };
}

function stickMove(event) {
  const pad = $("joystick").getBoundingClientRect();
  const r = pad.width / 2;
  let dx = (event.clientX - pad.left - r) / r, dy = (event.clientY - pad.top - r) / r;
  const n = Math.hypot(dx, dy);
  if (n > 1) { dx /= n; dy /= n; }
  [stick.x, stick.y] = n < JOYSTICK_DEADZONE ? [0, 0] : [-dy, -dx]; // screen up = base x, screen left = base y
  $("joystick-knob").style.transform = `translate(${dx * (r - 20)}px, ${dy * (r - 20)}px)`;
}

function stickEnd() {
  if (stick.pointer === null) return;
  stick.pointer = null;
  stick.x = stick.y = 0;
  $("joystick-knob").style.transform = "";
  sendTeleop({ type: "drive", vx: 0, vy: 0, wz: 0 });
}

$("joystick").addEventListener("pointerdown", (event) => {
  $("joystick").setPointerCapture(event.pointerId);
  stick.pointer = event.pointerId;
  stickMove(event);
  sendTeleop(stickDrive());
});
$("joystick").addEventListener("pointermove", (event) => { if (event.pointerId === stick.pointer) stickMove(event); });
for (const end of ["pointerup", "pointercancel", "lostpointercapture"]) $("joystick").addEventListener(end, stickEnd);

$("take-control").addEventListener("click", () => sendTeleop({ type: "control", op: "take" }));
$("release-control").addEventListener("click", () => { releaseAll(); sendTeleop({ type: "control", op: "release" }); });
$("stop").addEventListener("click", releaseAll);
$("speed-scale").addEventListener("input", () => { $("speed-scale-value").textContent = `${$("speed-scale").value} %`; });

setInterval(() => {
  if (teleop.held.size) sendDrive();
  if (teleop.jog) sendTeleop(jogCommand(teleop.jog));
  if (stick.pointer !== null) sendTeleop(stickDrive()); // zero in the deadzone: the base waits, the lease is kept
}, STREAM_MS);
setInterval(() => {
  if (document.visibilityState === "visible") sendTeleop({ type: "control", op: "heartbeat", sent_ms: performance.now() });
}, HEARTBEAT_MS);

// --- what the console says --------------------------------------------------------------

function onTeleopHello(msg) {
  teleop.limits = msg.teleop;
  $("page-name").textContent = msg.page;
}

function onHeartbeat(msg) {
  teleop.wsRttMs = performance.now() - msg.sent_ms;
  teleop.heartbeats = (teleop.heartbeats || 0) + 1;
  teleop.holding = msg.held;
}

function onTeleopReply(msg) { // drive, jog and control answers: refusals are shown as every refusal is
  const reason = msg.replies.map((r) => r.reason).join(" | ");
  $("teleop-answer").textContent = `${msg.kind}: ${msg.ok ? "ok" : "refused"}: ${reason}`;
  $("teleop-answer").className = msg.ok ? "ok" : "err";
  $("teleop-answer").dataset.kind = msg.kind;
  if (!msg.ok || msg.kind === "control") showEvent(msg);
  if (!msg.ok && reason.startsWith("STOP was pressed")) releaseAll(); // a held key must be pressed again
}

function showControl(state) {
  const c = state.control;
  if (!c) return;
  const status = $("control-status");
  status.textContent = c.mine ? `you have control${c.halted ? " (halted by STOP: release and press again)" : ""}`
    : c.holder ? `${c.holder} has control: watching` : "nobody has control: a key or jog takes it";
  status.className = c.mine ? "ok" : c.holder ? "stale" : "";
  status.dataset.holder = c.holder || "";
  status.dataset.mine = c.mine;
  $("imu-status").textContent = c.imu || "handheld device: –";
  const cam = Object.values(state.link.cameras)[0] || {};
  const k = state.console || {};
  $("delay").textContent = `video delay (capture → on this screen) p50 ${fmt(k.shown_latency_p50_ms, 0)} ms, ` +
    `to the console p50 / p99 ${fmt(cam.latency_p50_ms, 0)} / ${fmt(cam.latency_p99_ms, 0)} ms · ` +
    `command round trip (console → applied at the remote → back) p50 / p99 ${fmt(c.command_rtt_p50_ms, 0)} / ` +
    `${fmt(c.command_rtt_p99_ms, 0)} ms (${c.command_rtt_n} starts) · page ↔ console ${fmt(teleop.wsRttMs, 0)} ms`;
  const odom = state.task && state.task.base;
  $("base-pose").textContent = odom ? `base x ${fmt(odom[0], 3)} m, y ${fmt(odom[1], 3)} m, yaw ${fmt(odom[2], 3)} rad` : "base: no odometry";
  const q = state.arm.position_rad;
  $("joints").textContent = q ? `joints ${q.map((x) => fmt(x, 3)).join(", ")} rad · gripper ${fmt(1000 * state.arm.gripper_width_m, 0)} mm` : "arm: no state";
}

// --- the predictive display -------------------------------------------------------------
// Over the delayed video: where the base (its footprint on the floor) and the arm (its chain
// to the tool point) will be once the commands already sent take effect. The console does
// the maths (predictive.py) and sends pixels per registered camera; the page only draws.

function onPrediction(msg) {
  teleop.prediction = msg;
  const [x, y, yaw] = msg.predicted;
  $("prediction").textContent = `predicted base x ${fmt(x, 3)} m, y ${fmt(y, 3)} m, yaw ${fmt(yaw, 3)} rad ` +
    `(${fmt(msg.horizon_ms, 0)} ms ahead of the odometry: state ${fmt(msg.seen_age_ms, 0)} ms old + command ` +
    `${fmt(msg.command_delay_ms, 0)} ms one way, ${msg.pending} commands on the way)` +
    (msg.tool_in_base_mm ? ` · tool ${msg.tool_in_base_mm.map((c) => fmt(c, 0)).join(", ")} mm` +
      (msg.arm_target ? " (target)" : "") : "");
  if (!drag) drawOverlay();
}

function polyline(ctx, pixels, closed) {
  if (!pixels || pixels.some((p) => !p)) return false; // a point behind the camera: nothing to draw
  ctx.beginPath();
  pixels.forEach((p, i) => (i ? ctx.lineTo(p[0] + 0.5, p[1] + 0.5) : ctx.moveTo(p[0] + 0.5, p[1] + 0.5)));
  if (closed) ctx.closePath();
  ctx.stroke();
  return true;
}

function drawPrediction(ctx) {
  const msg = teleop.prediction;
  const px = msg && msg.pixels[camera()];
  if (!px || layer() !== "color") return;
  ctx.lineWidth = 1;
  ctx.setLineDash([4, 4]);
  ctx.strokeStyle = "rgba(230, 230, 230, 0.8)"; // the newest odometry: as late as the link
  polyline(ctx, px.footprint_seen, true);
  ctx.setLineDash([]);
  ctx.lineWidth = 2;
  ctx.strokeStyle = "rgba(120, 255, 120, 0.6)"; // where it stops if let go now
  ctx.setLineDash([2, 3]);
  polyline(ctx, px.footprint_rest, true);
  ctx.setLineDash([]);
  ctx.strokeStyle = "rgb(120, 255, 120)"; // where the commands sent will put it
  polyline(ctx, px.footprint, true);
  if (px.arm && polyline(ctx, px.arm, false)) {
    const tool = px.arm[px.arm.length - 1];
    ctx.beginPath();
    ctx.arc(tool[0] + 0.5, tool[1] + 0.5, 5, 0, 2 * Math.PI);
    ctx.stroke();
  }
}
