// Gamepad teleoperation (the browser Gamepad API, "standard" mapping): the same drive and
// jog commands as the keys and buttons (teleop.js), sent the same way: at once on a change,
// every STREAM_MS while the sticks are out of centre, all zero when they return or the
// deadman is let go. Nothing moves unless the deadman (LB) is held.
//   LB (4)  deadman: hold to move; releasing it stops at once
//   Y (3)   mode: base (left stick x forward / y left, right stick x turns)
//                 or tool (left stick tool x / y in the base frame, right stick y: z)
//   A (0)   close the gripper    B (1) open it
"use strict";

const PAD = { deadman: 4, mode: 3, close: 0, open: 1 };
const PAD_DEADZONE = 0.15;
const pad = { mode: "base", index: null, active: false, pressed: new Set(), drive: null, jog: null };
teleop.pad = pad;

function padAxis(value) { // deadzone, then rescaled so motion starts from zero at its edge
  const v = Number(value) || 0;
  return Math.abs(v) < PAD_DEADZONE ? 0 : Math.sign(v) * (Math.abs(v) - PAD_DEADZONE) / (1 - PAD_DEADZONE);
}

function firstPad() {
  const pads = navigator.getGamepads ? Array.from(navigator.getGamepads()) : [];
  return pads.find((p) => p && p.connected && p.mapping === "standard") || null;
}

function padDrive(gp) { // the left stick up is axes[1] < 0
  const lim = teleop.limits || { max_linear_m_s: 0, max_angular_rad_s: 0 };
  let x = -padAxis(gp.axes[1]), y = -padAxis(gp.axes[0]);
  const norm = Math.max(1, Math.hypot(x, y)); // a diagonal is no faster than straight
  x /= norm; y /= norm;
  const linear = speedScale() * lim.max_linear_m_s;
  return { type: "drive", vx: x * linear, vy: y * linear, wz: -padAxis(gp.axes[2]) * speedScale() * lim.max_angular_rad_s };
}

function padJog(gp) {
  const s = speedScale();
  return { type: "jog", frame: "base", velocity: [-padAxis(gp.axes[1]) * s, -padAxis(gp.axes[0]) * s, -padAxis(gp.axes[3]) * s] };
}

function moving(cmd) { return cmd.type === "drive" ? Boolean(cmd.vx || cmd.vy || cmd.wz) : cmd.velocity.some((v) => v); }

function padStop() { // what letting go of the deadman or the sticks does: zero, once
  if (pad.drive) sendTeleop({ type: "drive", vx: 0, vy: 0, wz: 0 });
  if (pad.jog) sendTeleop({ type: "jog", frame: "base", velocity: [0, 0, 0] });
  pad.drive = pad.jog = null;
}

function pollPad() {
  const gp = firstPad();
  $("gamepad-status").textContent = gp ? `gamepad: ${gp.id} · mode ${pad.mode} · ` +
    (gp.buttons[PAD.deadman] && gp.buttons[PAD.deadman].pressed ? "deadman held" : "hold LB to move") : "no gamepad";
  if (!gp || document.visibilityState !== "visible") { padStop(); pad.active = false; return; }
  const down = (b) => Boolean(gp.buttons[b] && gp.buttons[b].pressed);
  const edge = (b) => { const was = pad.pressed.has(b); (down(b) ? pad.pressed.add(b) : pad.pressed.delete(b)); return down(b) && !was; };
  if (edge(PAD.mode)) { padStop(); pad.mode = pad.mode === "base" ? "tool" : "base"; }
  if (edge(PAD.close)) send({ type: "gripper", command: "close" });
  if (edge(PAD.open)) send({ type: "gripper", command: "open" });
  pad.active = down(PAD.deadman);
  if (!pad.active) { padStop(); return; }
  const cmd = pad.mode === "base" ? padDrive(gp) : padJog(gp);
  const held = pad.mode === "base" ? "drive" : "jog";
  if (moving(cmd)) {
    pad[held] = cmd;
    sendTeleop(cmd); // every poll (STREAM_MS) while out of centre: the stream the console expects
  } else {
    padStop();
  }
}

setInterval(pollPad, STREAM_MS);
window.addEventListener("blur", padStop);
