// The mobile pick-and-place on the console page: tracked objects (selectable in the image
// and in the list), the place target, and the planned base route on a top-down map whose
// via points can be dragged. Requests go out as TaskRequest messages (type "task").
"use strict";

const OBJECT_HIT_PX = 14; // image pixels around an object's centre that select it
const VIA_HIT_PX = 9; // map canvas pixels around a via point that grab it
const selectedObjects = new Set();
let mapView = null; // {toCanvas, toWorld}, frozen while a via point is dragged
let viaDrag = null; // {index, x, y} in canvas pixels

function task() { return (console_.state && console_.state.task) || { objects: [], route: null, status: null, base: null }; }

// --- objects in the image --------------------------------------------------------------

function objectPixels() {
  return task().objects.map((o) => ({ o, px: o.pixels[camera()] })).filter((x) => x.px);
}

function selectObjectAt(u, v) {
  let best = null;
  for (const { o, px } of objectPixels()) {
    const d = Math.hypot(px[0] - u, px[1] - v);
    if (d <= OBJECT_HIT_PX && (best === null || d < best.d)) best = { id: o.id, d };
  }
  if (best === null) {
    showEvent({ kind: "select", ok: false, replies: [{ ok: false, reason: "no tracked object there" }] });
    return;
  }
  toggleObject(best.id);
}

function toggleObject(id) {
  if (selectedObjects.has(id)) selectedObjects.delete(id); else selectedObjects.add(id);
  showTask(task());
  drawOverlay();
}

function drawObjects(ctx) {
  ctx.font = "12px sans-serif";
  for (const { o, px } of objectPixels()) {
    const on = selectedObjects.has(o.id);
    ctx.strokeStyle = ctx.fillStyle = on ? "rgb(120, 255, 120)" : "rgb(255, 170, 60)";
    ctx.lineWidth = on ? 3 : 1.5;
    ctx.strokeRect(px[0] - 9, px[1] - 9, 19, 19);
    ctx.fillText(`${o.id} ${o.label}`, px[0] + 12, px[1] + 14);
  }
}

// --- the panel -------------------------------------------------------------------------

function showTask(t) {
  if (!viaDrag) drawMap();
  if (!changed("task", [t.objects.map((o) => [o.id, o.label, o.world_xy_m]), t.status, [...selectedObjects]])) return;
  const body = $("objects").tBodies[0];
  body.replaceChildren();
  for (const o of t.objects) {
    const row = body.insertRow();
    row.dataset.id = o.id;
    const box = document.createElement("input");
    box.type = "checkbox";
    box.checked = selectedObjects.has(o.id);
    box.addEventListener("change", () => toggleObject(o.id));
    row.insertCell().append(box);
    cell(row, o.id);
    cell(row, o.label);
    cell(row, o.world_xy_m.map((c) => c.toFixed(2)).join(", "));
  }
  const select = $("box");
  const current = select.value;
  select.replaceChildren(new Option("–", "-1"), ...t.objects.map((o) => new Option(`${o.id} ${o.label}`, String(o.id))));
  const boxes = t.objects.filter((o) => o.label.includes("box"));
  select.value = [...select.options].some((opt) => opt.value === current) && current !== "-1" ? current
    : boxes.length ? String(boxes[0].id) : "-1";
  const s = t.status;
  $("task-status").textContent = s ? `${s.state}: ${s.objects_placed}/${s.objects_total} placed` +
    (s.replans ? `, ${s.replans} replans` : "") + (s.reason ? ` (${s.reason})` : "")
    : "no task status: is the mobile-manipulation planner running?";
  $("task-status").className = !s ? "slot" : s.state === "failed" ? "err" : "ok";
}

function sendTask(fields) {
  const r = task().route;
  return send({ type: "task", algorithm: $("algorithm").value, plan_id: r ? r.plan_id : "", ...fields });
}

$("task-plan").addEventListener("click", () =>
  sendTask({ op: "plan", object_ids: [...selectedObjects].sort((a, b) => a - b), box_id: Number($("box").value) }));
$("task-confirm").addEventListener("click", () => sendTask({ op: "confirm" }));
$("task-cancel").addEventListener("click", () => sendTask({ op: "cancel" }));

// --- the map (world frame, x right, y up) ----------------------------------------------

function buildMapView(t) {
  const canvas = $("map");
  const pts = [];
  if (t.base) pts.push([t.base[0], t.base[1]]);
  t.objects.forEach((o) => pts.push(o.world_xy_m));
  if (t.route) pts.push(...t.route.waypoints_xy_m, ...t.route.via_xy_m, t.route.stand_xy_m);
  if (!pts.length) pts.push([0, 0]);
  const xs = pts.map((p) => p[0]), ys = pts.map((p) => p[1]);
  const margin = 0.5;
  const [x0, x1, y0, y1] = [Math.min(...xs) - margin, Math.max(...xs) + margin, Math.min(...ys) - margin, Math.max(...ys) + margin];
  const scale = Math.min(canvas.width / (x1 - x0), canvas.height / (y1 - y0));
  const cx = (x0 + x1) / 2, cy = (y0 + y1) / 2;
  return {
    toCanvas: (x, y) => [canvas.width / 2 + (x - cx) * scale, canvas.height / 2 - (y - cy) * scale],
    toWorld: (u, v) => [cx + (u - canvas.width / 2) / scale, cy - (v - canvas.height / 2) / scale],
  };
}

function drawMap() {
  const t = task();
  if (!viaDrag) mapView = buildMapView(t);
  const canvas = $("map");
  const ctx = canvas.getContext("2d");
  const at = (p) => mapView.toCanvas(p[0], p[1]);
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  ctx.font = "11px sans-serif";
  if (t.route && t.route.waypoints_xy_m.length > 1) {
    ctx.strokeStyle = "rgb(255, 220, 80)";
    ctx.lineWidth = 2;
    ctx.beginPath();
    t.route.waypoints_xy_m.forEach((p, i) => (i ? ctx.lineTo(...at(p)) : ctx.moveTo(...at(p))));
    ctx.stroke();
    ctx.fillStyle = "rgb(120, 255, 120)";
    const [sx, sy] = at(t.route.stand_xy_m);
    ctx.fillRect(sx - 4, sy - 4, 8, 8);
    t.route.via_xy_m.forEach((p, i) => {
      const [u, v] = viaDrag && viaDrag.index === i ? [viaDrag.x, viaDrag.y] : at(p);
      ctx.strokeStyle = "rgb(80, 220, 255)";
      ctx.beginPath();
      ctx.arc(u, v, 6, 0, 2 * Math.PI);
      ctx.stroke();
      ctx.fillStyle = "rgb(80, 220, 255)";
      ctx.fillText(String(i), u + 8, v - 6);
    });
  }
  for (const o of t.objects) {
    const [u, v] = at(o.world_xy_m);
    ctx.fillStyle = selectedObjects.has(o.id) ? "rgb(120, 255, 120)" : "rgb(255, 170, 60)";
    ctx.fillRect(u - 3, v - 3, 6, 6);
    ctx.fillText(`${o.id}`, u + 5, v + 12);
  }
  if (t.base) drawPose(ctx, at(t.base), t.base[2], "rgb(230, 230, 230)");
  const p = console_.teleop && console_.teleop.prediction; // where the commands sent will put it (teleop.js)
  if (p) drawPose(ctx, at(p.predicted), p.predicted[2], "rgb(120, 255, 120)");
}

function drawPose(ctx, [u, v], yaw, colour) { // a base on the map: a circle and its heading
  ctx.strokeStyle = colour;
  ctx.beginPath();
  ctx.arc(u, v, 8, 0, 2 * Math.PI);
  ctx.moveTo(u, v);
  ctx.lineTo(u + 14 * Math.cos(yaw), v - 14 * Math.sin(yaw));
  ctx.stroke();
}

function mapPoint(event) {
  const canvas = $("map");
  const rect = canvas.getBoundingClientRect();
  return [((event.clientX - rect.left) * canvas.width) / rect.width, ((event.clientY - rect.top) * canvas.height) / rect.height];
}

function viaAt(u, v) {
  const r = task().route;
  if (!r || !mapView) return null;
  let best = null;
  r.via_xy_m.forEach((p, i) => {
    const [pu, pv] = mapView.toCanvas(p[0], p[1]);
    const d = Math.hypot(pu - u, pv - v);
    if (d <= VIA_HIT_PX && (best === null || d < best.d)) best = { i, d };
  });
  return best ? best.i : null;
}

$("map").addEventListener("pointerdown", (event) => {
  if (event.button !== 0) return;
  const [u, v] = mapPoint(event);
  const index = viaAt(u, v);
  if (index === null) {
    const hitObject = task().objects.find((o) => Math.hypot(...mapView.toCanvas(...o.world_xy_m).map((c, k) => c - [u, v][k])) <= VIA_HIT_PX);
    if (hitObject) toggleObject(hitObject.id); // objects can be picked on the map too (e.g. seen only overhead)
    return;
  }
  viaDrag = { index, x: u, y: v, moved: false };
  $("map").setPointerCapture(event.pointerId);
});

$("map").addEventListener("pointermove", (event) => {
  if (!viaDrag) return;
  [viaDrag.x, viaDrag.y] = mapPoint(event);
  viaDrag.moved = true;
  drawMap();
});

$("map").addEventListener("pointerup", () => {
  if (!viaDrag) return;
  const { index, x, y, moved } = viaDrag;
  if (moved) sendTask({ op: "edit", edit_op: "move", index, xy_m: mapView.toWorld(x, y) });
  viaDrag = null;
  drawMap();
});

$("map").addEventListener("dblclick", (event) => {
  const r = task().route;
  if (!r || !mapView) return;
  const p = mapView.toWorld(...mapPoint(event));
  // Insert where the detour is shortest: between the two route points the new one is nearest to.
  const chain = [r.waypoints_xy_m[0], ...r.via_xy_m, r.waypoints_xy_m[r.waypoints_xy_m.length - 1]];
  const d = (a, b) => Math.hypot(a[0] - b[0], a[1] - b[1]);
  let index = 0, best = Infinity;
  for (let i = 0; i + 1 < chain.length; i++) {
    const extra = d(chain[i], p) + d(p, chain[i + 1]) - d(chain[i], chain[i + 1]);
    if (extra < best) { best = extra; index = i; }
  }
  sendTask({ op: "edit", edit_op: "insert", index, xy_m: p });
});

$("map").addEventListener("contextmenu", (event) => {
  event.preventDefault();
  const index = viaAt(...mapPoint(event));
  if (index !== null) sendTask({ op: "edit", edit_op: "delete", index, xy_m: [] });
});

// Where a world point is on the page (CSS pixels): for people checking the map, and the browser test.
console_.mapPixel = (x, y) => {
  const canvas = $("map");
  const rect = canvas.getBoundingClientRect();
  const [u, v] = mapView.toCanvas(x, y);
  return [rect.left + (u * rect.width) / canvas.width, rect.top + (v * rect.height) / canvas.height];
};
