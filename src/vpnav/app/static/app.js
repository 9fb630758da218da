// The tap-to-navigate page: plain JavaScript, no build step, nothing fetched from outside the server.
// Taps live in map pixels of their floor; the server snaps them (to viewpoints in the discrete setting, onto the
// walkable area in the continuous one), draws the prompt and runs the agent.
"use strict";

const STEP_MS = 250;        // animation pace of the agent's path: per move (discrete) ...
const ACTION_MS = 30;       // ... and per low-level action (continuous)
const TAP_SLOP = 6;         // screen px a pointer may move and still tap
const ARROW = "#3ccf6e";
const AGENT = "#ff9d2e";

const $ = (id) => document.getElementById(id);
const state = {
  info: null, scans: [], scan: null, floor: 0, scanInfo: null, images: {}, setting: "discrete",
  taps: [], route: null, promptSeq: 0,
  agentPath: [], navigating: false,
  scale: 1, ox: 0, oy: 0, pointers: new Map(), gesture: null,
};
const canvas = $("map");
const ctx = canvas.getContext("2d");

// --- server -----------------------------------------------------------------------------------------------

async function api(path, body) {
  const options = body === undefined ? {} : {
    method: "POST", headers: {"Content-Type": "application/json"}, body: JSON.stringify(body)};
  const response = await fetch(path, options);
  if (!response.ok) throw new Error(await errorText(response));
  return response;
}

async function errorText(response) {
  try { return (await response.json()).error || response.statusText; } catch { return response.statusText; }
}

function say(text, isError = false) {
  $("message").textContent = text;
  $("message").classList.toggle("error", isError);
}

function routeBody() {
  return {scan: state.scan, setting: state.setting, taps: state.taps};
}

const continuous = () => state.setting === "continuous";

// --- scans and floors -------------------------------------------------------------------------------------

async function start() {
  try {
    state.info = await (await api("/api/info")).json();
    state.scans = await (await api("/api/scans")).json();
  } catch (e) { say(e.message, true); return; }
  for (const name of state.info.known) {
    const pending = state.info.pending[name];
    const option = new Option(pending ? `${name} (not offered)` : name, name);
    option.disabled = Boolean(pending);
    if (pending) option.title = pending;
    $("setting").add(option);
  }
  for (const s of state.scans) $("scan").add(new Option(s.scan, s.scan));
  $("export").disabled = !state.info.collect;
  if (!state.info.collect) $("export").title = "start the server with --collect DIR to export routes";
  chooseSetting(state.info.setting, false);
  await whileLoading(() => chooseScan(state.scans[0].scan)).catch((e) => say(e.message, true));
}

// The body reads data-state=loading while a scan or floor is being shown (taps wait for it), ready after.
let loads = 0;
async function whileLoading(work) {
  loads++;
  document.body.dataset.state = "loading";
  try { await work(); } finally { if (--loads === 0) document.body.dataset.state = "ready"; }
}

const NOTES = {
  discrete: "Discrete setting: each tap snaps to the nearest viewpoint of its floor; the agent moves between them.",
  continuous: "Continuous setting: taps stay free points on the walkable area (a tap just beside it moves onto it); " +
    "the agent walks the meshes with 0.25 m steps and 15° turns.",
};

function chooseSetting(setting, reroute = true) {
  state.setting = setting;
  $("setting").value = setting;
  const pending = Object.entries(state.info.pending).map(([name, why]) => ` The ${name} setting is not offered: ${why}`);
  $("setting-note").textContent = NOTES[setting] + pending.join("");
  $("agent").replaceChildren(...state.info.agents[setting].map((name) => new Option(name, name)));
  $("prompt-size").textContent = `(${state.info.prompt_size[setting]} px, what the agent reads)`;
  if (reroute) { state.taps = []; updateRoute(); }
}

async function chooseScan(scan) {
  state.scan = scan;
  state.taps = [];
  state.images = {};
  clearRun();
  state.scanInfo = await (await api(`/api/scans/${encodeURIComponent(scan)}`)).json();
  $("floor").replaceChildren(...state.scanInfo.floors.map((f) => new Option(`floor ${f.floor}`, f.floor)));
  await chooseFloor(state.scanInfo.floors[0].floor, true);
  showRoute(null);
  if (!state.scanInfo.settings.includes(state.setting)) {
    say(`Scene ${scan} offers only the ${state.scanInfo.settings.join(" and ")} setting.`, true);
  }
}

function floorInfo(floor) {
  return state.scanInfo.floors.find((f) => f.floor === floor);
}

function loadImage(floor) {
  if (!state.images[floor]) {
    state.images[floor] = new Promise((resolve, reject) => {
      const image = new Image();
      image.onload = () => resolve(image);
      image.onerror = () => reject(new Error(`floor map ${floor} cannot be loaded`));
      image.src = `/api/scans/${encodeURIComponent(state.scan)}/floors/${floor}/map.png`;
    });
  }
  return state.images[floor];
}

async function chooseFloor(floor, fit = false) {
  state.floor = floor;
  $("floor").value = String(floor);
  state.image = await loadImage(floor);
  if (fit) fitMap();
  draw();
}

// --- view transform: screen = map * scale + offset --------------------------------------------------------

function resize() {
  const ratio = window.devicePixelRatio || 1;
  canvas.width = Math.round(canvas.clientWidth * ratio);
  canvas.height = Math.round(canvas.clientHeight * ratio);
  draw();
}

function fitMap() {
  const f = floorInfo(state.floor);
  const w = canvas.clientWidth, h = canvas.clientHeight;
  state.scale = 0.95 * Math.min(w / f.width, h / f.height);
  state.ox = (w - f.width * state.scale) / 2;
  state.oy = (h - f.height * state.scale) / 2;
}

function toScreen(u, v) { return [u * state.scale + state.ox, v * state.scale + state.oy]; }
function toMap(x, y) { return [(x - state.ox) / state.scale, (y - state.oy) / state.scale]; }

function zoomAt(x, y, factor) {
  const scale = Math.min(Math.max(state.scale * factor, 0.05), 40);
  state.ox = x - (x - state.ox) * (scale / state.scale);
  state.oy = y - (y - state.oy) * (scale / state.scale);
  state.scale = scale;
}

// --- pointers: tap, drag to pan, pinch or wheel to zoom ---------------------------------------------------

function local(event) {
  const r = canvas.getBoundingClientRect();
  return [event.clientX - r.left, event.clientY - r.top];
}

canvas.addEventListener("pointerdown", (event) => {
  canvas.setPointerCapture(event.pointerId);
  state.pointers.set(event.pointerId, local(event));
  if (state.pointers.size === 1) state.gesture = {start: local(event), moved: false, pinched: false};
  else if (state.gesture) state.gesture.pinched = true;
});

canvas.addEventListener("pointermove", (event) => {
  if (!state.pointers.has(event.pointerId)) return;
  const before = [...state.pointers.values()];
  state.pointers.set(event.pointerId, local(event));
  const after = [...state.pointers.values()];
  const g = state.gesture;
  if (!g) return;
  if (after.length === 1) {
    const [x, y] = after[0];
    if (Math.hypot(x - g.start[0], y - g.start[1]) > TAP_SLOP) g.moved = true;
    if (g.moved) { state.ox += x - before[0][0]; state.oy += y - before[0][1]; }
  } else if (after.length === 2) {
    const mid = (p) => [(p[0][0] + p[1][0]) / 2, (p[0][1] + p[1][1]) / 2];
    const span = (p) => Math.hypot(p[0][0] - p[1][0], p[0][1] - p[1][1]) || 1;
    const [m0, m1] = [mid(before), mid(after)];
    zoomAt(m1[0], m1[1], span(after) / span(before));
    state.ox += m1[0] - m0[0]; state.oy += m1[1] - m0[1];
  }
  draw();
});

function pointerEnd(event) {
  if (!state.pointers.has(event.pointerId)) return;
  state.pointers.delete(event.pointerId);
  const g = state.gesture;
  if (state.pointers.size === 0) {
    state.gesture = null;
    if (g && !g.moved && !g.pinched && event.type === "pointerup") addTap(...local(event));
  }
}
canvas.addEventListener("pointerup", pointerEnd);
canvas.addEventListener("pointercancel", pointerEnd);

canvas.addEventListener("wheel", (event) => {
  event.preventDefault();
  zoomAt(...local(event), Math.exp(-event.deltaY * 0.0015));
  draw();
}, {passive: false});

// --- the route ----------------------------------------------------------------------------------------------

function addTap(x, y) {
  if (state.navigating) return;
  if (loads > 0) { say("The map is still loading: tap again in a moment."); return; }
  const [u, v] = toMap(x, y);
  const f = floorInfo(state.floor);
  if (u < 0 || v < 0 || u > f.width - 1 || v > f.height - 1) { say("That tap is off the map."); return; }
  if (state.taps.length >= state.info.limits.taps) { say(`A route has at most ${state.info.limits.taps} taps.`, true); return; }
  const tap = {floor: state.floor, u, v};
  state.taps.push(tap);
  updateRoute(tap);
}

// Ask the server for the route of the taps; a tap it refuses (off the walkable area, not reachable from the one
// before) is taken back, and the refusal shown.
async function updateRoute(added = null) {
  clearRun();
  const seq = ++state.promptSeq;
  if (state.taps.length === 0) { showRoute(null); return; }
  try {
    const route = await (await api("/api/prompt", routeBody())).json();
    if (seq === state.promptSeq) showRoute(route);
  } catch (e) {
    const k = added ? state.taps.indexOf(added) : -1;
    if (k >= 0) {
      state.taps.splice(k, 1);
      await updateRoute();
    }
    if (k >= 0 || seq === state.promptSeq) say(e.message + (k >= 0 ? " (the tap was taken back)" : ""), true);
  }
}

function showRoute(route) {
  state.route = route;
  const box = $("prompts");
  if (!route || route.prompts.length === 0) {
    box.replaceChildren(Object.assign(document.createElement("p"), {
      className: "empty", textContent: !route ? "Tap two or more places on the map." : continuous() ?
        "Tap a second place: a prompt joins two places or more." :
        "Tap a second place: a prompt joins two viewpoints or more."}));
  } else {
    box.replaceChildren(...route.prompts.map((p, k) => {
      const figure = document.createElement("figure");
      const image = Object.assign(new Image(), {src: p.image, alt: `prompt image ${k + 1}`});
      const caption = Object.assign(document.createElement("figcaption"), {textContent: `${k + 1}: floor ${p.floor}`});
      figure.append(image, caption);
      return figure;
    }));
  }
  const n = route ? route.snapped.length : 0;
  const moved = route ? route.snapped.filter((p) => p.moved > 0)
    .map((p) => ` Tap ${p.tap + 1} moved ${p.moved.toFixed(2)} m onto the walkable area.`) : [];
  say(n ? `${n} waypoint${n > 1 ? "s" : ""} (${state.taps.length} tap${state.taps.length > 1 ? "s" : ""}).` +
    moved.join("") : "");
  updateButtons();
  draw();
}

function updateButtons() {
  const ready = state.route && state.route.complete && !state.navigating;
  $("navigate").disabled = !ready;
  $("export").disabled = !ready || !state.info.collect;
  $("undo").disabled = state.navigating || state.taps.length === 0;
  $("clear").disabled = state.navigating || state.taps.length === 0;
  $("setting").disabled = state.navigating;
}

// --- navigation -----------------------------------------------------------------------------------------

function clearRun() {
  state.agentPath = [];
  for (const id of ["steps", "path-count", "ne", "sr", "tl", "collisions"]) $(id).textContent = "–";
  $("view").removeAttribute("src");
}

const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));

async function navigate() {
  clearRun();
  state.navigating = true;
  document.body.dataset.state = "navigating";
  updateButtons();
  say("The agent is reading the prompt…");
  try {
    const body = {...routeBody(), agent: $("agent").value};
    if (!continuous()) body.max_steps = 15;  // the continuous setting's limit is the server's (low-level actions)
    const response = await api("/api/navigate", body);
    const reader = response.body.getReader();
    const decoder = new TextDecoder();
    let buffer = "";
    for (;;) {
      const {value, done} = await reader.read();
      if (value) buffer += decoder.decode(value, {stream: true});
      let cut;
      while ((cut = buffer.indexOf("\n")) >= 0) {
        const line = buffer.slice(0, cut);
        buffer = buffer.slice(cut + 1);
        if (line.trim()) await show(JSON.parse(line));
      }
      if (done) break;
    }
  } catch (e) {
    say(e.message, true);
  } finally {
    state.navigating = false;
    document.body.dataset.state = "done";
    updateButtons();
  }
}

async function show(event) {
  if (event.event === "error") { say(event.error, true); return; }
  if (event.event === "start" || event.event === "step") {
    const points = event.event === "start" ? [event.point] : event.points;
    if (event.view) $("view").src = event.view;
    $("steps").textContent = event.event === "start" ? "0" : String(event.step);
    if (event.collisions !== undefined) $("collisions").textContent = String(event.collisions);
    const action = event.move !== undefined ? `Move ${event.move}, action` : "Action";  // VPNet-CE: its move
    say(event.event === "start" ? "Navigating…" : event.viewpoint ? `Step ${event.step} at ${event.viewpoint}` :
      `${action} ${event.step} at (${event.position[0].toFixed(2)}, ${event.position[1].toFixed(2)}) m`);
    for (const p of points) {
      if (!p) continue;
      state.agentPath.push(p);
      if (p[0] !== state.floor) await chooseFloor(p[0]);
      $("path-count").textContent = `${state.agentPath.length} ${continuous() ? "positions" : "viewpoints"}`;
      if (continuous()) { draw(); await sleep(ACTION_MS); }
    }
    if (!continuous()) { draw(); await sleep(STEP_MS); }
  } else if (event.event === "end") {
    $("steps").textContent = String(event.steps);
    $("ne").textContent = `${event.NE.toFixed(2)} m`;
    $("sr").textContent = event.SR >= 50 ? "success (within 3 m)" : "failure";
    $("tl").textContent = `${event.path_length.toFixed(2)} m`;
    if (event.collisions !== undefined) $("collisions").textContent = String(event.collisions);
    const why = {stop: "the agent stopped", max_steps: "the step limit was reached", time: "the time limit was reached",
      moves: "the move limit was reached"};
    const unit = continuous() ? "low-level action" : "step";
    const moves = event.moves !== undefined ? ` in ${event.moves} move${event.moves === 1 ? "" : "s"}` : "";
    say(`Done: ${why[event.reason] || event.reason} after ${event.steps} ${unit}${event.steps === 1 ? "" : "s"}` +
      `${moves}.`);
  }
}

async function exportRoute() {
  try {
    const saved = await (await api("/api/export", routeBody())).json();
    say(`Saved as ${saved.setting} episode ${saved.path_id} of split ${saved.split} (${saved.episodes_file}).`);
  } catch (e) { say(e.message, true); }
}

// --- drawing --------------------------------------------------------------------------------------------

function arrow(x0, y0, x1, y1) {
  const d = Math.hypot(x1 - x0, y1 - y0);
  if (d < 1) return;
  const ux = (x1 - x0) / d, uy = (y1 - y0) / d, pull = Math.min(10, d / 4);
  const [ax, ay, bx, by] = [x0 + ux * pull, y0 + uy * pull, x1 - ux * pull, y1 - uy * pull];
  ctx.beginPath(); ctx.moveTo(ax, ay); ctx.lineTo(bx, by); ctx.stroke();
  const head = Math.min(12, d / 3);
  ctx.beginPath();
  ctx.moveTo(bx, by);
  ctx.lineTo(bx - head * (ux - 0.5 * uy), by - head * (uy + 0.5 * ux));
  ctx.lineTo(bx - head * (ux + 0.5 * uy), by - head * (uy - 0.5 * ux));
  ctx.closePath(); ctx.fill();
}

function dot(x, y, r, fill, stroke) {
  ctx.beginPath(); ctx.arc(x, y, r, 0, 2 * Math.PI);
  if (fill) { ctx.fillStyle = fill; ctx.fill(); }
  if (stroke) { ctx.strokeStyle = stroke; ctx.stroke(); }
}

function draw() {
  const ratio = window.devicePixelRatio || 1;
  ctx.setTransform(1, 0, 0, 1, 0, 0);
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  if (!state.image || !state.scanInfo) return;
  ctx.setTransform(ratio * state.scale, 0, 0, ratio * state.scale, ratio * state.ox, ratio * state.oy);
  ctx.imageSmoothingEnabled = state.scale < 2;
  ctx.drawImage(state.image, 0, 0);
  ctx.setTransform(ratio, 0, 0, ratio, 0, 0);  // markers in screen px from here on
  if (!continuous()) {
    for (const [, u, v] of floorInfo(state.floor).viewpoints) dot(...toScreen(u, v), 2, "rgba(255,255,255,0.35)");
  }
  ctx.lineWidth = 1.5;
  for (const t of state.taps) if (t.floor === state.floor) dot(...toScreen(t.u, t.v), 4, null, "rgba(255,255,255,0.8)");
  const snapped = state.route ? state.route.snapped : [];
  ctx.strokeStyle = ARROW; ctx.fillStyle = ARROW; ctx.lineWidth = 3;
  for (let k = 1; k < snapped.length; k++) {
    const [a, b] = [snapped[k - 1], snapped[k]];
    if (a.floor === state.floor && b.floor === state.floor) arrow(...toScreen(a.u, a.v), ...toScreen(b.u, b.v));
  }
  drawAgent();
  ctx.font = "bold 11px system-ui, sans-serif"; ctx.textAlign = "center"; ctx.textBaseline = "middle";
  snapped.forEach((p, k) => {
    if (p.floor !== state.floor) return;
    const [x, y] = toScreen(p.u, p.v);
    ctx.lineWidth = 2;
    dot(x, y, 9, ARROW, "#0b3a1c");
    ctx.fillStyle = "#0b1f12"; ctx.fillText(String(k + 1), x, y + 0.5);
    const next = snapped[k + 1];
    if (next && next.floor !== p.floor) {
      ctx.fillStyle = "#fff"; ctx.fillText(`→ floor ${next.floor}`, x, y - 18);
    }
  });
}

function drawAgent() {
  const path = state.agentPath;
  if (path.length === 0) return;
  ctx.strokeStyle = AGENT; ctx.lineWidth = 3; ctx.lineJoin = "round";
  ctx.beginPath();
  let open = false;
  for (const [floor, u, v] of path) {
    if (floor !== state.floor) { open = false; continue; }
    const [x, y] = toScreen(u, v);
    if (open) ctx.lineTo(x, y); else ctx.moveTo(x, y);
    open = true;
  }
  ctx.stroke();
  const [floor, u, v] = path[path.length - 1];
  if (floor === state.floor) { ctx.lineWidth = 2; dot(...toScreen(u, v), 7, AGENT, "#000"); }
}

// --- wiring -------------------------------------------------------------------------------------------------

$("setting").addEventListener("change", (e) => chooseSetting(e.target.value));
$("scan").addEventListener("change", (e) => whileLoading(() => chooseScan(e.target.value))
  .catch((err) => say(err.message, true)));
$("floor").addEventListener("change", (e) => whileLoading(() => chooseFloor(Number(e.target.value), true))
  .catch((err) => say(err.message, true)));
$("undo").addEventListener("click", () => { state.taps.pop(); updateRoute(); });
$("clear").addEventListener("click", () => { state.taps = []; updateRoute(); });
$("navigate").addEventListener("click", navigate);
$("export").addEventListener("click", exportRoute);
window.addEventListener("resize", resize);

// For scripted use (the browser test): map pixel -> position in the page.
window.tapToNavigate = {
  clientPoint(u, v) {
    const r = canvas.getBoundingClientRect();
    const [x, y] = toScreen(u, v);
    return [r.left + x, r.top + y];
  },
  get floor() { return state.floor; },
  get setting() { return state.setting; },
};

resize();
start();
