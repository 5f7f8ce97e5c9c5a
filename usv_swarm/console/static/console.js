// usv-swarm console: draws the server's snapshots on a canvas and sends a person's commands.
// Plain JS, no build step. NED throughout: x north, y east [m], psi from north towards east;
// the map has north up and east to the right. `window.usvConsole` exposes the view and what
// is drawn, for tests and for a person's own scripts in the browser's console.
"use strict";

const token = new URLSearchParams(location.search).get("token") || "";
const canvas = document.getElementById("map");
const ctx = canvas.getContext("2d");
const $ = (id) => document.getElementById(id);
const TRAIL_POINTS = 600;     // per USV: about a minute of a live run at the page's 10 Hz
const HULL_M = 13;            // drawn hull length [m] (the paper's USV); never below 10 px
const SEND_EVERY_MS = 250;    // while dragging, at most this often a command to the operator

// view: the world point at the canvas centre and the scale [CSS px per m]
const view = { north0: 0, east0: 0, scale: 1, fitted: false };
let snap = null;              // live: the latest snapshot; replay: the document
let frame = 0;                // replay: the frame shown
const trails = new Map();     // live: USV id -> [[north, east], ...]
let sigmaTouched = false;

function worldToScreen(north, east) {
  const w = canvas.clientWidth, h = canvas.clientHeight;
  return [w / 2 + (east - view.east0) * view.scale, h / 2 - (north - view.north0) * view.scale];
}

function screenToWorld(px, py) {
  const w = canvas.clientWidth, h = canvas.clientHeight;
  return [view.north0 - (py - h / 2) / view.scale, view.east0 + (px - w / 2) / view.scale];
}

function publishView() {
  canvas.dataset.north0 = view.north0;
  canvas.dataset.east0 = view.east0;
  canvas.dataset.scale = view.scale;
}

// --- what is on the map now -------------------------------------------------------------

function usvsNow() {
  if (!snap) return [];
  if (snap.kind === "live") return snap.usv.filter((u) => u.x !== null);
  return snap.usv.filter((u) => u.x[frame] !== null)
    .map((u) => ({ id: u.id, x: u.x[frame], y: u.y[frame], psi: u.psi[frame] }));
}

function obstaclesNow() {
  if (!snap) return [];
  if (snap.kind === "live") return snap.obstacles;
  return snap.obstacles.filter((o) => o.x[frame] !== null).map((o) => ({
    id: o.id, x: o.x[frame], y: o.y[frame], r_o: o.radius_safe_m[frame], R_o: o.radius_avoid_m[frame] }));
}

function targetNow() {
  if (!snap) return null;
  if (snap.kind === "live") return snap.command;
  if (!snap.target || snap.target.x[frame] === null) return null;
  return { x: snap.target.x[frame], y: snap.target.y[frame], spread_m: null };
}

function trailOf(id) {
  if (snap.kind === "live") return trails.get(id) || [];
  const u = snap.usv.find((v) => v.id === id);
  const step = Math.max(1, Math.ceil(frame / TRAIL_POINTS));
  const points = [];
  for (let i = frame % step; i <= frame; i += step) if (u.x[i] !== null) points.push([u.x[i], u.y[i]]);
  return points;
}

// --- drawing ------------------------------------------------------------------------------

function fit() {
  const points = [];
  for (const u of usvsNow()) points.push([u.x, u.y, 20]);
  for (const o of obstaclesNow()) points.push([o.x, o.y, o.R_o]);
  const t = targetNow();
  if (t) points.push([t.x, t.y, t.spread_m || 20]);
  if (snap && snap.kind === "replay") {  // the whole run, not just the first frame
    for (const u of snap.usv) u.x.forEach((x, i) => { if (x !== null) points.push([x, u.y[i], 20]); });
  }
  if (!points.length) return;
  const n0 = Math.min(...points.map((p) => p[0] - p[2])), n1 = Math.max(...points.map((p) => p[0] + p[2]));
  const e0 = Math.min(...points.map((p) => p[1] - p[2])), e1 = Math.max(...points.map((p) => p[1] + p[2]));
  view.north0 = (n0 + n1) / 2;
  view.east0 = (e0 + e1) / 2;
  view.scale = 0.9 * Math.min(canvas.clientWidth / Math.max(e1 - e0, 1), canvas.clientHeight / Math.max(n1 - n0, 1));
  view.fitted = usvsNow().length > 0;   // until the USVs are heard from, fit again on each snapshot
  publishView();
}

function circle(north, east, radius) {
  const [px, py] = worldToScreen(north, east);
  ctx.beginPath();
  ctx.arc(px, py, Math.max(radius * view.scale, 1), 0, 2 * Math.PI);
}

function draw() {
  const dpr = window.devicePixelRatio || 1;
  const w = canvas.clientWidth, h = canvas.clientHeight;
  if (canvas.width !== Math.round(w * dpr) || canvas.height !== Math.round(h * dpr)) {
    canvas.width = Math.round(w * dpr);
    canvas.height = Math.round(h * dpr);
  }
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.clearRect(0, 0, w, h);
  if (!snap) return;
  if (!view.fitted) fit();
  for (const o of obstaclesNow()) {
    circle(o.x, o.y, o.R_o);
    ctx.setLineDash([6, 4]); ctx.strokeStyle = "#d9534f"; ctx.lineWidth = 1; ctx.stroke(); ctx.setLineDash([]);
    circle(o.x, o.y, o.r_o);
    ctx.fillStyle = "rgba(217, 83, 79, 0.45)"; ctx.fill();
  }
  const t = targetNow();
  if (t) {
    if (t.spread_m) {
      circle(t.x, t.y, t.spread_m);
      ctx.setLineDash([4, 4]); ctx.strokeStyle = "#2a8c3c"; ctx.lineWidth = 1.5; ctx.stroke(); ctx.setLineDash([]);
    }
    const [px, py] = worldToScreen(t.x, t.y);
    ctx.strokeStyle = "#2a8c3c"; ctx.lineWidth = 2;
    ctx.beginPath(); ctx.moveTo(px - 8, py); ctx.lineTo(px + 8, py); ctx.moveTo(px, py - 8); ctx.lineTo(px, py + 8);
    ctx.stroke();
  }
  const length = Math.max(HULL_M * view.scale, 10);
  for (const u of usvsNow()) {
    const trail = trailOf(u.id);
    if (trail.length > 1) {
      ctx.beginPath();
      trail.forEach(([n, e], i) => { const [px, py] = worldToScreen(n, e); i ? ctx.lineTo(px, py) : ctx.moveTo(px, py); });
      ctx.strokeStyle = "rgba(29, 79, 145, 0.4)"; ctx.lineWidth = 1; ctx.stroke();
    }
    const [px, py] = worldToScreen(u.x, u.y);
    const fx = Math.sin(u.psi), fy = -Math.cos(u.psi);   // forward on screen (east right, north up)
    ctx.beginPath();
    ctx.moveTo(px + fx * length * 0.6, py + fy * length * 0.6);
    ctx.lineTo(px - fx * length * 0.4 - fy * length * 0.25, py - fy * length * 0.4 + fx * length * 0.25);
    ctx.lineTo(px - fx * length * 0.4 + fy * length * 0.25, py - fy * length * 0.4 - fx * length * 0.25);
    ctx.closePath();
    ctx.fillStyle = u.safe_stop || u.stopped ? "#c0262d" : u.zero_thrust ? "#e69a00" : "#1d4f91";
    ctx.fill();
    ctx.fillStyle = "#223"; ctx.font = "11px sans-serif"; ctx.fillText(String(u.id), px + 8, py - 8);
  }
  drawScaleBar(w, h);
}

function drawScaleBar(w, h) {
  const metres = 10 ** Math.floor(Math.log10(120 / view.scale));
  const px = metres * view.scale;
  ctx.strokeStyle = "#223"; ctx.lineWidth = 2;
  ctx.beginPath(); ctx.moveTo(12, h - 14); ctx.lineTo(12 + px, h - 14); ctx.stroke();
  ctx.fillStyle = "#223"; ctx.fillText(`${metres} m`, 12, h - 20);
  ctx.fillText("N \u2191", w - 30, 18);
}

// --- status ---------------------------------------------------------------------------------

function row(name, value, bad) {
  return `<tr><td>${name}</td><td${bad ? ' class="bad"' : ""}>${value}</td></tr>`;
}

function fmt(value, digits) {
  return value === null || value === undefined ? "-" : Number(value).toFixed(digits);
}

function showStatus() {
  if (snap.kind === "replay") {
    const t = snap.t[frame];
    $("time-value").textContent = fmt(t, 2);
    canvas.dataset.t = t;
    canvas.dataset.frame = frame;
    $("status").innerHTML = row("frame", `${frame + 1} of ${snap.t.length}`) + row("t [s]", fmt(t, 2)) +
      row("USVs", snap.usv.length) + row("every k-th step", snap.stride);
    return;
  }
  const s = snap.status;
  canvas.dataset.step = s.step === null ? "" : s.step;
  const c = snap.command;
  if (c) {
    canvas.dataset.targetNorth = c.x; canvas.dataset.targetEast = c.y;
    $("spread-value").textContent = fmt(c.spread_m, 1);
    if (!sigmaTouched) {
      const sigma = $("sigma");
      sigma.max = Math.max(1000, 4 * c.sigma);
      sigma.value = c.sigma;
      $("sigma-value").textContent = fmt(c.sigma, 0);
    }
  }
  $("status").innerHTML = row("run", `${snap.swarm} / ${snap.run_id}${s.mode ? ` (${s.mode})` : ""}`) +
    row("phase", s.phase + (s.reason ? `: ${s.reason}` : ""), s.phase === "stopped") +
    row("step", s.step === null ? "-" : `${s.step}${s.n_steps ? ` of ${s.n_steps}` : ""}`) +
    row("t [s]", fmt(s.t_s, 2)) + row("real-time factor", fmt(s.rtf, 2)) +
    row("recorded steps", s.recorded) +
    row("messages dropped", s.dropped, s.dropped > 0) + row("steps missed", s.steps_missed, s.steps_missed > 0) +
    row("zero-thrust events", s.zero_thrust_events, s.zero_thrust_events > 0) +
    row("stale inputs", s.stale_input_events, s.stale_input_events > 0) +
    row(`steps with d &lt; r_r = ${snap.r_r} m`, s.separation_violations, s.separation_violations > 0) +
    row("steps inside an r_o", s.clearance_violations, s.clearance_violations > 0) +
    row("closest USVs [m]", fmt(s.min_separation_m, 1)) +
    row("teleop", s.teleop ? `X_h = ${s.teleop.X_h.map((v) => v.toFixed(1)).join(", ")} from step ${s.teleop.step}` : "-");
}

function message(text, error) {
  $("message").textContent = text;
  $("message").className = error ? "error" : "";
}

// --- commands to the operator -----------------------------------------------------------------

async function post(path, body) {
  const response = await fetch(path, { method: "POST", headers: { "X-Console-Token": token,
    "Content-Type": "application/json" }, body: JSON.stringify(body) });
  const reply = await response.json();
  if (!response.ok) throw new Error(reply.reason || reply.error || response.statusText);
  return reply;
}

function sendTarget(north, east) {
  const sigma = Number($("sigma").value);
  canvas.dataset.sentNorth = north; canvas.dataset.sentEast = east;
  return post("/api/target", { x: north, y: east, sigma })
    .then((ack) => message(`target (${ack.X_h[0].toFixed(1)}, ${ack.X_h[1].toFixed(1)}) m, sigma ${ack.X_h[2]} m\u00b2 from step ${ack.step}`))
    .catch((err) => message(`not sent: ${err.message}`, true));
}

let dragging = false, lastSent = 0, pendingMove = null;
canvas.addEventListener("pointerdown", (ev) => {
  if (!snap || snap.kind !== "live") return;
  dragging = true;
  canvas.setPointerCapture(ev.pointerId);
  lastSent = performance.now();
  sendTarget(...screenToWorld(ev.offsetX, ev.offsetY));
});
canvas.addEventListener("pointermove", (ev) => {
  if (!dragging) return;
  pendingMove = screenToWorld(ev.offsetX, ev.offsetY);
  if (performance.now() - lastSent >= SEND_EVERY_MS) {
    lastSent = performance.now();
    sendTarget(...pendingMove);
    pendingMove = null;
  }
});
canvas.addEventListener("pointerup", (ev) => {
  if (!dragging) return;
  dragging = false;
  if (pendingMove) sendTarget(...screenToWorld(ev.offsetX, ev.offsetY));
  pendingMove = null;
});
canvas.addEventListener("wheel", (ev) => {
  ev.preventDefault();
  const [n, e] = screenToWorld(ev.offsetX, ev.offsetY);
  view.scale *= Math.exp(-ev.deltaY / 500);
  const [n2, e2] = screenToWorld(ev.offsetX, ev.offsetY);   // zoom about the pointer
  view.north0 += n - n2; view.east0 += e - e2;
  publishView(); draw();
}, { passive: false });

$("sigma").addEventListener("input", () => {
  sigmaTouched = true;
  $("sigma-value").textContent = $("sigma").value;
});
$("sigma").addEventListener("change", () => {
  const c = snap && snap.command;
  if (c) sendTarget(c.x, c.y);
});
$("stop").addEventListener("click", () => {
  post("/api/stop", {}).then((ack) => message(`safe stop: operator '${ack.node}' ends the run at step ${ack.step}`))
    .catch((err) => message(`safe stop refused: ${err.message}`, true));
});
$("fit").addEventListener("click", () => { fit(); draw(); });
window.addEventListener("resize", draw);

// --- live and replay ------------------------------------------------------------------------

function onLive(doc) {
  snap = doc;
  for (const u of usvsNow()) {
    const trail = trails.get(u.id) || [];
    const last = trail[trail.length - 1];
    if (!last || last[0] !== u.x || last[1] !== u.y) trail.push([u.x, u.y]);
    if (trail.length > TRAIL_POINTS) trail.shift();
    trails.set(u.id, trail);
  }
  $("where").textContent = doc.where;
  showStatus();
  draw();
}

function showFrame(i) {
  frame = Math.max(0, Math.min(i, snap.t.length - 1));
  $("time").value = frame;
  showStatus();
  draw();
}

let playing = null;
function play() {
  if (playing) { clearInterval(playing); playing = null; $("play").textContent = "Play"; return; }
  $("play").textContent = "Pause";
  const started = performance.now(), t0 = snap.t[frame];
  playing = setInterval(() => {   // at the run's own pace
    const t = t0 + (performance.now() - started) / 1000;
    let i = frame;
    while (i + 1 < snap.t.length && snap.t[i + 1] <= t) i += 1;
    showFrame(i);
    if (i === snap.t.length - 1) play();
  }, 50);
}

async function start() {
  const response = await fetch(`/api/snapshot?token=${encodeURIComponent(token)}`);
  const doc = await response.json();
  if (!response.ok) { message(doc.error, true); return; }
  if (doc.kind === "replay") {
    snap = doc;
    $("title").textContent = "usv-swarm console: replay";
    $("where").textContent = doc.folder;
    $("replay-controls").hidden = false;
    $("time").max = doc.t.length - 1;
    $("time").addEventListener("input", () => showFrame(Number($("time").value)));
    $("play").addEventListener("click", play);
    showFrame(0);
  } else {
    $("live-controls").hidden = false;
    onLive(doc);
    const events = new EventSource(`/api/events?token=${encodeURIComponent(token)}`);
    events.onmessage = (ev) => onLive(JSON.parse(ev.data));
  }
  canvas.dataset.ready = doc.kind;
}

window.usvConsole = {
  view: () => ({ ...view }), worldToScreen, screenToWorld, fit,
  positions: () => usvsNow().map((u) => ({ id: u.id, x: u.x, y: u.y, psi: u.psi })),
  time: () => (snap && snap.kind === "replay" ? snap.t[frame] : snap && snap.status.t_s),
  snapshot: () => snap, showFrame,
};
publishView();
start();
